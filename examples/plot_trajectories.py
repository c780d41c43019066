"""Paper Fig. 3: initial SQP trajectories of the reconstruction-aware planner, the final one,
the camera's view cone and the table box, as a PNG.

Builds the workcell scene (cracker box, one RGB-D view, GPIS, Algorithm-1 grasp executed and
lifted), runs the three planners and plots the carried object's centroid along every
trajectory.

Run: ``python examples/plot_trajectories.py [out.png]`` (needs the compiled core).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402


def _load_scene_builder():
    path = Path(__file__).resolve().parents[1] / "benches" / "bench_planning.py"
    spec = importlib.util.spec_from_file_location("bench_planning", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.build_scene


def centroid_path(model, q_start: np.ndarray, trajectory: np.ndarray) -> np.ndarray:
    """(M + 1, 3) carried object centroid from q_start through every waypoint, metres."""
    qs = np.vstack([q_start[None], trajectory])
    return np.array([model.centroid(q) for q in qs])


def wrist_path(model, q_start: np.ndarray, trajectory: np.ndarray,
               offset: float = 0.15) -> np.ndarray:
    """(M + 1, 3) a point ``offset`` metres back along the approach axis (the wrist): unlike
    the centroid it shows how the object is turned along the trajectory."""
    qs = np.vstack([q_start[None], trajectory])
    poses = model.kin.poses_batch(qs)
    return poses[:, :3, 3] - offset * poses[:, :3, 2]


def draw_triads(ax, model, trajectory: np.ndarray, length: float = 0.05) -> None:
    """Object-frame axes (x red, y green, z blue) at every waypoint."""
    for q in trajectory:
        pose = model.world_from_object(q)
        c = model.centroid(q)
        for k, colour in enumerate(("r", "g", "b")):
            e = c + length * pose[:3, k]
            ax.plot([c[0], e[0]], [c[1], e[1]], [c[2], e[2]], color=colour, lw=1)


def draw_cone(ax, cone, n: int = 24) -> None:
    """Wireframe of the truncated view cone (cyan, as in the paper)."""
    t = np.tan(cone.half_angle)
    phi = np.linspace(0, 2 * np.pi, n)
    for z in np.linspace(cone.near, cone.far, 4):
        ring = np.stack([z * t * np.cos(phi), z * t * np.sin(phi), np.full(n, z)], axis=1)
        w = ring @ cone.world_from_camera[:3, :3].T + cone.world_from_camera[:3, 3]
        ax.plot(w[:, 0], w[:, 1], w[:, 2], color="c", lw=0.6, alpha=0.7)
    for a in phi[::3]:
        line = np.array([[z * t * np.cos(a), z * t * np.sin(a), z] for z in (cone.near, cone.far)])
        w = line @ cone.world_from_camera[:3, :3].T + cone.world_from_camera[:3, 3]
        ax.plot(w[:, 0], w[:, 1], w[:, 2], color="c", lw=0.6, alpha=0.7)


def draw_box(ax, table, top_only_depth: float = 0.1) -> None:
    """Semi-transparent purple table box (its top slab)."""
    c, h = table.centre, table.half_extents
    lo = np.array([c[0] - h[0], c[1] - h[1], c[2] + h[2] - top_only_depth])
    hi = c + h
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
    ax.add_collection3d(Poly3DCollection([corners[f] for f in faces], alpha=0.15,
                                         facecolor="purple", edgecolor="purple"))


def main(out: str = "fig3_trajectories.png") -> None:
    from recon.planning import get_planner
    from recon.planning.transition import TransitionModel, TransitionSettings

    sc = _load_scene_builder()()
    problem = sc["problem"]
    model = TransitionModel(problem, TransitionSettings())
    results = {name: get_planner(name).plan(problem, seed=0)
               for name in ("recon-aware", "rotate-180", "direct")}
    ra = results["recon-aware"]
    if not ra.success:
        raise SystemExit(f"recon-aware planning failed: {ra.reason}")
    fig = plt.figure(figsize=(13, 6))
    panels = [("initial SQP trajectories (wrist grey, centroid black)", "seeds"),
              ("final: wrist paths, recon-aware object axes", "final")]
    for k, (title, what) in enumerate(panels):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        draw_cone(ax, problem.cone)
        draw_box(ax, problem.table)
        if what == "seeds":
            for traj in ra.extras["seed_trajectories"]:
                p = wrist_path(model, problem.q_start, traj)
                ax.plot(p[:, 0], p[:, 1], p[:, 2], color="tab:gray", lw=0.8, alpha=0.7)
                c = centroid_path(model, problem.q_start, traj)
                ax.plot(c[:, 0], c[:, 1], c[:, 2], color="k", lw=0.5, alpha=0.5)
        else:
            colours = {"recon-aware": "tab:red", "rotate-180": "tab:blue", "direct": "tab:green"}
            for name, res in results.items():
                if res.success:
                    p = wrist_path(model, problem.q_start, res.trajectory)
                    ax.plot(p[:, 0], p[:, 1], p[:, 2], color=colours[name], lw=2,
                            label=f"{name} (H = {res.entropy:.1f} nats)")
            draw_triads(ax, model, ra.trajectory)
            ax.legend(loc="upper left", fontsize=8)
        ax.scatter(*problem.goal_position_in_world, color="k", marker="x", s=40)
        ax.set_title(title)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.set_xlim(0.3, 1.1)
        ax.set_ylim(-0.8, 0.0)
        ax.set_zlim(-0.2, 0.6)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")
    sc["wc"].close()


if __name__ == "__main__":
    main(*sys.argv[1:2])
