"""Depth frames of the workcell: recon's scene renderer and sensor model vs PyBullet TinyRenderer.

Same 640x480 camera, one run, side by side; the machine load from ``uptime`` is printed with
the ratios. Three frames: the depth pass alone (z-depth, instance and face ids: what
TinyRenderer's depth and segmentation buffers hold, and what the robot self-filter renders),
the full render (plus normals, incidence, range), and the structured-light frame. Two scenes,
each rendered by both: Baxter's visual meshes as PyBullet loads them (plus the table and the
cracker box), and the decimated scene the realistic world renders (``max_faces=5000``), which
TinyRenderer draws from a second PyBullet world holding exactly those meshes at the same poses.
Run: ``python benches/bench_sensor.py [--repeat N] [--threads N]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import time


def _best(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def bench_args(description: str, repeat: int, **counts: int) -> argparse.Namespace:
    """``--repeat``, ``--threads`` (rayon; numpy's BLAS kept at 1) and the integer options
    ``counts`` (name -> default), parsed; the thread variables set before numpy loads."""
    ap = argparse.ArgumentParser(description=description)
    for name, default in counts.items():
        ap.add_argument(f"--{name}", type=int, default=default)
    ap.add_argument("--repeat", type=int, default=repeat)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    os.environ["RAYON_NUM_THREADS"] = str(args.threads)
    return args


def _tiny(wc, client: int):
    import pybullet as p

    intr = wc.camera_intrinsics
    p.getCameraImage(intr.width, intr.height, viewMatrix=wc._view, projectionMatrix=wc._proj,
                     renderer=p.ER_TINY_RENDERER, shadow=0, physicsClientId=client)


def _same_scene_world(ws) -> int:
    """A PyBullet world holding exactly the meshes of ``ws`` at their true poses (static)."""
    import numpy as np
    import pybullet as p
    from scipy.spatial.transform import Rotation

    cid = p.connect(p.DIRECT)
    for mesh, pose in zip(ws.scene.meshes, ws.true_poses(), strict=True):
        vis = p.createVisualShape(p.GEOM_MESH, vertices=np.asarray(mesh.vertices).tolist(),
                                  indices=np.asarray(mesh.faces).ravel().tolist(),
                                  physicsClientId=cid)
        p.createMultiBody(0, -1, vis, pose[:3, 3].tolist(),
                          Rotation.from_matrix(pose[:3, :3]).as_quat().tolist(),
                          physicsClientId=cid)
    return cid


def main() -> None:
    args = bench_args(__doc__, repeat=5)

    from recon.raycast import Camera
    from recon.sensor import SensorModel
    from recon.sim import Workcell
    from recon.sim.scene import WorkcellScene

    wc = Workcell("003_cracker_box", seed=0)
    cam = Camera.from_intrinsics(wc.camera_intrinsics)

    def tiny_full():
        _tiny(wc, wc.client_id)

    rows = []
    for max_faces in (None, 5000):
        t = time.perf_counter()
        ws = WorkcellScene(wc, max_faces=max_faces)
        build = time.perf_counter() - t
        faces = sum(len(m.faces) for m in ws.scene.meshes)
        kinect = SensorModel("kinect-v1", seed=0)
        # TinyRenderer of the same meshes: PyBullet's own world draws the full ones
        same = wc.client_id if max_faces is None else _same_scene_world(ws)

        def tiny_same(same=same):
            _tiny(wc, same)

        def ideal(ws=ws):
            ws.scene.render(cam, wc.world_from_camera, ws.true_poses())

        def depth(ws=ws):
            ws.scene.render_depth(cam, wc.world_from_camera, ws.true_poses())

        def sensor(ws=ws, kinect=kinect):
            kinect.capture(ws.scene, cam, wc.world_from_camera, ws.true_poses())

        for name, fn in (("depth frame (depth, ids)", depth),
                         ("render (depth, normal, ids)", ideal), ("kinect-v1 frame", sensor)):
            ideal()  # warm
            t_same = _best(tiny_same, args.repeat)
            t_full = _best(tiny_full, args.repeat)
            t_ours = _best(fn, args.repeat)
            rows.append((f"{name}, {faces} faces", t_ours, t_same, t_full, build))
        ws.close()
        if same != wc.client_id:
            import pybullet as p

            p.disconnect(same)
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"threads: {args.threads} (rayon); best of {args.repeat}; uptime: {load}")
    print("| frame | recon | TinyRenderer, same meshes | ratio | TinyRenderer, full meshes "
          "| ratio | scene build |")
    print("|---|---|---|---|---|---|---|")
    for name, ours, same, full, build in rows:
        print(f"| {name} | {ours * 1e3:.1f} ms | {same * 1e3:.1f} ms | {same / ours:.1f}x | "
              f"{full * 1e3:.1f} ms | {full / ours:.1f}x | {build:.1f} s |")
    wc.close()


if __name__ == "__main__":
    main()
