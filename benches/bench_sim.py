"""Simulation benchmarks, each side by side with a peer in the same run (ratios printed).

    PYTHONPATH=python python benches/bench_sim.py [--repeats 10]

1. Capture frames per second at 640x480 and 320x240: ``Workcell.capture()`` (render + metric
   depth + masks + poses) vs the bare ``pybullet.getCameraImage`` call it wraps.
2. Euclidean clustering of a captured cloud: ``recon.perception.euclidean_clusters`` (cKDTree
   pairs + connected components) vs scikit-learn ``DBSCAN(min_samples=1)`` (same partition).
3. Gripper Jacobian: ``BaxterKinematics.jacobian`` (numpy FK) vs ``pybullet.calculateJacobian``
   (after resetting the joints, as a PyBullet-based implementation must).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pybullet as p  # noqa: E402
from sklearn.cluster import DBSCAN  # noqa: E402

from recon.perception import euclidean_clusters, fit_plane_ransac  # noqa: E402
from recon.sim import Workcell, depth_to_points, transform_points  # noqa: E402


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def bench_capture(repeats: int) -> None:
    print("capture (frames per second, best of repeats)")
    print(f"  {'resolution':>10} {'capture()':>10} {'getCameraImage':>15} {'ratio':>6}")
    for size in ((640, 480), (320, 240)):
        wc = Workcell("003_cracker_box", seed=0, image_size=size)
        wc.capture()  # warm-up

        def raw(wc=wc):
            p.getCameraImage(
                wc.camera_intrinsics.width,
                wc.camera_intrinsics.height,
                viewMatrix=wc._view,
                projectionMatrix=wc._proj,
                renderer=p.ER_TINY_RENDERER,
                shadow=0,
                physicsClientId=wc.client_id,
            )

        t_ours = _best(wc.capture, repeats)
        t_raw = _best(raw, repeats)
        print(
            f"  {size[0]:>4}x{size[1]:<5} {1 / t_ours:>10.2f} {1 / t_raw:>15.2f} "
            f"{t_ours / t_raw:>6.2f}"
        )
        wc.close()


def bench_clusters(repeats: int) -> None:
    wc = Workcell("003_cracker_box", seed=0)
    frame = wc.capture()
    wc.close()
    pts = transform_points(frame.world_from_camera, depth_to_points(frame.depth, frame.intrinsics))
    plane = fit_plane_ransac(pts, normal_hint=(0, 0, 1))
    above = pts[(plane.signed_distance(pts) > 0.005) & (plane.signed_distance(pts) < 0.45)]
    t_ours = _best(lambda: euclidean_clusters(above, 0.01, min_size=1), max(1, repeats // 3))
    t_ref = _best(lambda: DBSCAN(eps=0.01, min_samples=1).fit(above), max(1, repeats // 3))
    print(
        f"euclidean clusters on {len(above)} points above the table: ours {t_ours * 1e3:.0f} ms,"
        f" DBSCAN {t_ref * 1e3:.0f} ms, ratio ours/DBSCAN {t_ours / t_ref:.2f}"
    )


def bench_jacobian(repeats: int) -> None:
    from recon.sim import BaxterKinematics

    kin = BaxterKinematics()
    rng = np.random.default_rng(0)
    qs = rng.uniform(kin.lower, kin.upper, (200, 7))
    cid, rid = kin.client_id, kin.robot_id
    movable = kin._movable
    link = kin.gripper_base_link

    def ours():
        for q in qs:
            kin.jacobian(q)

    def pybullet_jac():
        for q in qs:
            for j, v in zip(kin.arm_joint_indices, q, strict=True):
                p.resetJointState(rid, int(j), float(v), physicsClientId=cid)
            full = [s[0] for s in p.getJointStates(rid, movable, physicsClientId=cid)]
            zero = [0.0] * len(full)
            p.calculateJacobian(
                rid, link, [0.0, 0.0, 0.1177], full, zero, zero, physicsClientId=cid
            )

    t_ours = _best(ours, repeats) / len(qs)
    t_ref = _best(pybullet_jac, repeats) / len(qs)
    print(
        f"gripper Jacobian: ours {t_ours * 1e6:.0f} us, pybullet {t_ref * 1e6:.0f} us, "
        f"ratio ours/pybullet {t_ours / t_ref:.2f}"
    )
    kin.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    bench_capture(args.repeats)
    bench_clusters(args.repeats)
    bench_jacobian(args.repeats)


if __name__ == "__main__":
    main()
