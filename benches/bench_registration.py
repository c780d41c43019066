"""Robot registration (``recon.selffilter.register_robot``): a render every 4 ICP iterations
against a render every iteration, on the same structured-light frames, in one run.

Scene: ``recon.sim.Workcell("003_cracker_box", seed=0)`` as the realistic world renders it
(robot meshes decimated to 5000 faces, kinect-v1 frames of seeds 0..F-1), the robot model at
the true joint angles, the believed camera off the true one by 5-15 mm and 0.3-1 degree in
random directions (one per frame). Printed per schedule: time per registration (best of
``--repeat``), the pose error left against the true camera, and the machine load. Run:
``python benches/bench_registration.py [--frames F] [--repeat N] [--threads N]``.
"""

from __future__ import annotations

import subprocess
import time

from bench_sensor import bench_args  # benches/ is on the path of a script run from it


def _offset(rng):
    import numpy as np

    from recon.spatial import rotation_from_vector

    axis, direction = rng.normal(size=3), rng.normal(size=3)
    out = np.eye(4)
    out[:3, :3] = rotation_from_vector(axis / np.linalg.norm(axis)
                                       * np.radians(rng.uniform(0.3, 1.0)))
    out[:3, 3] = direction / np.linalg.norm(direction) * rng.uniform(0.005, 0.015)
    return out


def main() -> None:
    args = bench_args(__doc__, repeat=3, frames=4)  # before numpy loads its BLAS
    import numpy as np

    from recon.raycast import Camera
    from recon.selffilter import register_robot
    from recon.sensor import SensorModel
    from recon.sim import Workcell
    from recon.sim.kinematics import ARM_JOINTS
    from recon.sim.scene import WorkcellScene
    from recon.spatial import rotation_vector

    wc = Workcell("003_cracker_box", seed=0)
    ws = WorkcellScene(wc, max_faces=5000)
    cam, cam2 = (Camera.from_intrinsics(wc.camera_intrinsics, stride=s) for s in (1, 2))
    robot = ws.scene.subset([int(i) for i in ws.robot])
    poses = ws.robot_poses(dict(zip(ARM_JOINTS, wc.measured_q(), strict=True)))
    rng = np.random.default_rng(0)
    frames = [(SensorModel("kinect-v1", seed=f).capture(ws.scene, cam, wc.world_from_camera,
                                                         ws.true_poses()).depth,
               wc.world_from_camera @ _offset(rng)) for f in range(args.frames)]
    renders = 0

    def render(w_c: np.ndarray):
        nonlocal renders
        renders += 1
        return robot.render(cam2, w_c, poses)

    rows = []
    for every in (1, 4):
        best, errors, renders = np.inf, [], 0
        for rep in range(args.repeat):
            t = time.perf_counter()
            regs = [register_robot(depth, render, wc.camera_intrinsics, believed,
                                   rerender_every=every) for depth, believed in frames]
            best = min(best, (time.perf_counter() - t) / len(frames))
            if rep == 0:
                for reg in regs:
                    err = np.linalg.inv(wc.world_from_camera) @ reg.world_from_camera
                    errors.append((np.linalg.norm(err[:3, 3]) * 1e3,
                                   np.degrees(np.linalg.norm(rotation_vector(err[:3, :3]))),
                                   reg.accepted))
        e = np.array(errors)
        rows.append((every, best, renders / (args.repeat * len(frames)), e))
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"threads: {args.threads} (rayon); {args.frames} frames; best of {args.repeat}; "
          f"uptime: {load}")
    print("| render every | time / frame | renders / frame | error left, mm (max) | "
          "deg (max) | accepted |")
    print("|---|---|---|---|---|---|")
    for every, t, n, e in rows:
        print(f"| {every} iteration{'s' if every > 1 else ''} | {t * 1e3:.0f} ms | {n:.0f} | "
              f"{np.median(e[:, 0]):.3f} ({e[:, 0].max():.3f}) | "
              f"{np.median(e[:, 1]):.4f} ({e[:, 1].max():.4f}) | "
              f"{int(e[:, 2].sum())}/{len(e)} |")
    print(f"speed-up: {rows[0][1] / rows[1][1]:.2f}x")
    ws.close()
    wc.close()


if __name__ == "__main__":
    main()
