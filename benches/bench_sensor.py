"""Depth frames of the workcell: recon's scene renderer and sensor model vs PyBullet TinyRenderer.

Same scene (Baxter's visual meshes as PyBullet loads them, the table, the cracker box), same
640x480 camera, one run, side by side; the machine load from ``uptime`` is printed with the
ratios. Run: ``python benches/bench_sensor.py [--repeat N] [--threads N]``.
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


def main() -> None:
    args = bench_args(__doc__, repeat=5)

    import pybullet as p

    from recon.raycast import Camera
    from recon.sensor import SensorModel
    from recon.sim import Workcell
    from recon.sim.scene import WorkcellScene

    wc = Workcell("003_cracker_box", seed=0)
    intr = wc.camera_intrinsics
    cam = Camera.from_intrinsics(intr)

    def tiny():
        p.getCameraImage(intr.width, intr.height, viewMatrix=wc._view,
                         projectionMatrix=wc._proj, renderer=p.ER_TINY_RENDERER, shadow=0,
                         physicsClientId=wc.client_id)

    rows = []
    for max_faces in (None, 5000):
        t = time.perf_counter()
        ws = WorkcellScene(wc, max_faces=max_faces)
        build = time.perf_counter() - t
        faces = sum(len(m.faces) for m in ws.scene.meshes)
        kinect = SensorModel("kinect-v1", seed=0)

        def ideal(ws=ws):
            ws.scene.render(cam, wc.world_from_camera, ws.true_poses())

        def sensor(ws=ws, kinect=kinect):
            kinect.capture(ws.scene, cam, wc.world_from_camera, ws.true_poses())

        for name, fn in (("render (depth, normal, ids)", ideal), ("kinect-v1 frame", sensor)):
            ideal()  # warm
            t_tiny = _best(tiny, args.repeat)
            t_ours = _best(fn, args.repeat)
            rows.append((f"{name}, {faces} faces", t_ours, t_tiny, build))
        ws.close()
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"threads: {args.threads} (rayon); best of {args.repeat}; uptime: {load}")
    print("| frame | recon | TinyRenderer | ratio | scene build |")
    print("|---|---|---|---|---|")
    for name, ours, peer, build in rows:
        print(f"| {name} | {ours * 1e3:.1f} ms | {peer * 1e3:.1f} ms | {peer / ours:.1f}x | "
              f"{build:.1f} s |")
    wc.close()


if __name__ == "__main__":
    main()
