"""Show the simulated workcell: camera image with the segmented object cloud, then grasp and lift.

    PYTHONPATH=python python examples/sim_scene.py [--object 003_cracker_box] [--seed 0]
        [--out sim_scene.png] [--noise]

Writes a PNG with four panels: the RGB image with the object points found by perception
(RANSAC table plane + Euclidean clusters, no simulator mask) drawn over it, the depth image, the
point cloud seen from above, and the image after a scripted top grasp lifted the object. The
scripted grasp uses the true object mesh (a demo; the planners use the GPIS estimate instead).
"""

from __future__ import annotations

import argparse
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from recon.perception import PerceptionSettings, segment_object  # noqa: E402
from recon.sim import Workcell, depth_to_points, project_points, transform_points  # noqa: E402
from recon.sim.testing import scripted_top_grasp  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--object", default="003_cracker_box")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="sim_scene.png")
    parser.add_argument("--noise", action="store_true", help="Kinect-like depth noise")
    args = parser.parse_args()

    t0 = time.perf_counter()
    wc = Workcell(args.object, seed=args.seed, depth_noise=args.noise)
    print(f"scene built in {time.perf_counter() - t0:.1f} s: {args.object}, seed {args.seed}")
    frame = wc.capture()
    points_in_camera = depth_to_points(frame.depth, frame.intrinsics)
    points_in_world = transform_points(frame.world_from_camera, points_in_camera)
    seg = segment_object(points_in_world,
                         PerceptionSettings(plane_threshold=0.01 if args.noise else 0.005))
    n = len(seg.object_points)
    normal = seg.table_plane.normal
    print(
        f"perception: {len(points_in_world)} points, table normal {np.round(normal, 4)}, "
        f"{len(seg.clusters)} clusters, object cluster {n} points"
    )

    traj, reason = scripted_top_grasp(wc)
    if traj is None:
        raise SystemExit(f"no scripted grasp: {reason}")
    grasp = wc.execute_grasp(traj)
    print(
        f"grasp: success={grasp.success} ({grasp.reason}), lift {grasp.lift_m * 100:.1f} cm, "
        f"jaw opening {2 * wc.kin.jaw_half_gap(max(grasp.finger_position, 0.0)) * 100:.1f} cm"
    )
    lifted = wc.capture()

    fig, axes = plt.subplots(2, 2, figsize=(12, 9))
    ax = axes[0, 0]
    ax.imshow(frame.rgb)
    uv, _ = project_points(points_in_camera[seg.object_indices], frame.intrinsics)
    ax.scatter(uv[::3, 0], uv[::3, 1], s=0.3, c="magenta", alpha=0.6)
    ax.set_title(f"RGB + segmented object cloud ({n} points)")
    ax = axes[0, 1]
    depth = np.where(np.isfinite(frame.depth), frame.depth, np.nan)
    im = ax.imshow(depth, cmap="viridis")
    fig.colorbar(im, ax=ax, label="depth (m)")
    ax.set_title("metric depth")
    ax = axes[1, 0]
    rng = np.random.default_rng(0)
    sub = points_in_world[rng.choice(len(points_in_world), 8000, replace=False)]
    ax.scatter(sub[:, 0], sub[:, 1], s=0.2, c="0.6")
    ax.scatter(seg.object_points[:, 0], seg.object_points[:, 1], s=0.5, c="magenta")
    ax.set_xlim(0.2, 1.4)
    ax.set_ylim(-1.0, 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("world x (m)")
    ax.set_ylabel("world y (m)")
    ax.set_title("cloud from above (object in magenta)")
    ax = axes[1, 1]
    ax.imshow(lifted.rgb)
    ax.contour(lifted.robot_mask, levels=[0.5], colors="red", linewidths=0.5)
    ax.set_title(f"after grasp and lift ({grasp.lift_m * 100:.1f} cm); robot mask in red")
    for a in (axes[0, 0], axes[0, 1], axes[1, 1]):
        a.axis("off")
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")
    wc.close()


if __name__ == "__main__":
    main()
