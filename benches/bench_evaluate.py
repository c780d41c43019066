"""The evaluation stage (recon.pipeline.stage_evaluation's metric calls) before and after issue 14.

What the stage computes for one run: ``evaluate_reconstruction`` of the trimmed and the closed
mesh against the YCB ground truth, ``align_to_ground_truth`` (two point-to-plane ICP stages,
20000 samples onto 40000, 50 iterations each), the aligned trimmed and closed meshes again, and
the GPIS surface: 10 directional-distance calls of 20000 samples and one ICP alignment.

Two implementations in the same run, on the same meshes:

- **before**: MeshLab's Hausdorff filter (``pymeshlab.get_hausdorff_distance``, kept as
  ``recon.evaluate._meshlab_distances``) for every directional distance, and ICP with a full
  KD-tree query of all source points at every iteration (the previous ``icp_point_to_plane``,
  copied below);
- **after**: the BVH closest-point distances of ``recon.raycast.Mesh.distance`` (Rust, exact in
  double precision) and ``icp_point_to_plane``'s cached correspondences (a point is re-queried
  only when it moved far enough that its nearest neighbour could change).

Both must give the same metrics: the script prints the largest relative difference over all of
them. Inputs: ``--from DIR`` takes a demo's output folder (``reconstruction.ply``,
``reconstruction_closed.ply``, ``gpis_surface.ply``, in the ycb frame); by default a synthetic
stand-in is built from the cracker box (subdivided to ~130k faces like a depth-8 Poisson mesh,
noisy, the bottom cut off, offset by 3 mm / 1 degree).

Prints times (best of ``--repeat``), ratios (before / after; > 1 = faster now) and the load.
Usage: ``python benches/bench_evaluate.py [--from DIR] [--repeat 3] [--threads 2]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def _args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--from", dest="source", default=None, help="a demo's output folder")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    return p.parse_args()


ARGS = _args()
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ[var] = str(ARGS.threads)

import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import recon.evaluate as ev  # noqa: E402
import recon.reconstruct as rc  # noqa: E402
from recon.sim.assets import object_mesh  # noqa: E402
from recon.spatial import transform_points  # noqa: E402

_DEG30 = np.deg2rad(30.0)  # icp_point_to_plane's default max_normal_angle


def icp_full_query(source, target, target_normals, init=None, max_iterations=20,
                   max_distance=0.01, tolerance=1e-7, damping=1e-3, degeneracy_ratio=1e-2,
                   source_normals=None, max_normal_angle=_DEG30, target_tree=None):
    """The previous ``icp_point_to_plane``: one KD-tree query of every point per iteration."""
    src, tgt, nrm = (np.asarray(a, np.float64) for a in (source, target, target_normals))
    transform = np.eye(4) if init is None else np.array(init, np.float64)
    cos_max = float(np.cos(max_normal_angle))
    tree = cKDTree(tgt)
    rmse, inlier_fraction, converged, it = float("inf"), 0.0, False, 0
    for it in range(1, max_iterations + 1):  # noqa: B007
        moved = transform_points(transform, src)
        dist, idx = tree.query(moved, distance_upper_bound=max_distance)
        ok = np.isfinite(dist)
        if source_normals is not None:
            rotated_n = source_normals @ transform[:3, :3].T
            cos = np.abs(np.einsum("ij,ij->i", rotated_n, nrm[np.minimum(idx, len(tgt) - 1)]))
            ok &= cos >= cos_max
        inlier_fraction = float(ok.mean())
        if ok.sum() < 6:
            break
        step, rmse, size = rc._point_to_plane_step(moved[ok], tgt[idx[ok]], nrm[idx[ok]],
                                                   damping, degeneracy_ratio)
        transform = step @ transform
        if size < tolerance:
            converged = True
            break
    return rc.ICPResult(transform, rmse, inlier_fraction, it, converged)


def inputs(gt: trimesh.Trimesh) -> tuple[trimesh.Trimesh, trimesh.Trimesh, trimesh.Trimesh]:
    """(trimmed, closed, gpis) meshes in the ycb frame."""
    if ARGS.source:
        load = lambda name: trimesh.load(os.path.join(ARGS.source, name), process=False)  # noqa: E731
        return (load("reconstruction.ply"), load("reconstruction_closed.ply"),
                load("gpis_surface.ply"))
    rng = np.random.default_rng(0)
    v, f = trimesh.remesh.subdivide_to_size(gt.vertices, gt.faces, max_edge=0.004)
    closed = trimesh.Trimesh(v + rng.normal(0.0, 1e-3, v.shape), f, process=False)
    offset = trimesh.transformations.rotation_matrix(np.radians(1.0), [1, 2, 0])
    offset[:3, 3] = [0.003, -0.002, 0.001]
    closed.apply_transform(offset)
    keep = closed.triangles_center[:, 2] > closed.bounds[0, 2] + 0.02
    trimmed = trimesh.Trimesh(closed.vertices, closed.faces[keep], process=False)
    gpis = trimesh.creation.box(gt.extents * 1.05)
    gpis.apply_translation(gt.bounds.mean(axis=0))
    gpis = gpis.subdivide().subdivide().subdivide()
    return trimmed, closed, gpis


def stage(trimmed, closed, gpis, gt) -> dict[str, float]:
    """The metric calls of ``stage_evaluation`` (tracking aside), as the pipeline makes them."""
    e, m = ev.EvaluationSettings(), {}
    m.update(ev.evaluate_reconstruction(trimmed, gt, e))
    m.update({f"closed_{k}": v for k, v in ev.evaluate_reconstruction(closed, gt, e).items()})
    aligned, correction = ev.align_to_ground_truth(trimmed, gt, e)
    m["alignment_translation_mm"] = float(np.linalg.norm(correction[:3, 3]) * 1e3)
    closed_aligned = closed.copy()
    closed_aligned.apply_transform(correction)
    m.update({f"aligned_{k}": v for k, v in ev.evaluate_reconstruction(aligned, gt, e).items()})
    m.update({f"aligned_closed_{k}": v
              for k, v in ev.evaluate_reconstruction(closed_aligned, gt, e).items()})
    m.update({f"gpis_{k}": v for k, v in ev.evaluate_reconstruction(gpis, gt, e).items()})
    return m


def timed(fn, repeat: int):
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    gt = object_mesh("003_cracker_box")
    trimmed, closed, gpis = inputs(gt)
    print(f"inputs: {'demo ' + ARGS.source if ARGS.source else 'synthetic'}; faces trimmed "
          f"{len(trimmed.faces)}, closed {len(closed.faces)}, gpis {len(gpis.faces)}, "
          f"ground truth {len(gt.faces)}; threads {ARGS.threads}, best of {ARGS.repeat}")
    new_dd, new_icp = ev.directional_distances, rc.icp_point_to_plane
    rows = []
    load0 = os.getloadavg()
    for name, dd, icp in (("before", ev._meshlab_distances, icp_full_query),
                          ("after", new_dd, new_icp)):
        ev.directional_distances, rc.icp_point_to_plane = dd, icp
        try:
            t_stage, metrics = timed(lambda: stage(trimmed, closed, gpis, gt), ARGS.repeat)
            t_dd, _ = timed(lambda: ev.directional_distances(trimmed, gt), ARGS.repeat)
            t_back, _ = timed(lambda: ev.directional_distances(gt, trimmed), ARGS.repeat)
            t_align, _ = timed(lambda: ev.align_to_ground_truth(trimmed, gt), ARGS.repeat)
        finally:
            ev.directional_distances, rc.icp_point_to_plane = new_dd, new_icp
        rows.append((name, t_stage, t_dd, t_back, t_align, metrics))
    (_, *before, m_before), (_, *after, m_after) = rows
    shares = ("precision_", "recall_", "fscore_", "completeness", "alignment_", "_area_m2",
              "watertight", "threshold")
    worst = {"distance statistics": 0.0, "thresholded shares, alignment, areas": 0.0}
    for k in m_before:
        rel = abs(m_before[k] - m_after[k]) / max(abs(m_before[k]), 1e-300)
        group = next(iter(worst)) if not any(x in k for x in shares) else list(worst)[1]
        worst[group] = max(worst[group], rel)
    print("\n| step | before | after | ratio |\n|---|---|---|---|")
    labels = ("evaluation stage (10 distance calls + 1 alignment)",
              "directional distances, 20000 samples on the trimmed mesh -> ground truth",
              "directional distances, 20000 samples on the ground truth -> trimmed mesh",
              "align_to_ground_truth (2 x 50 ICP iterations)")
    for label, b, a in zip(labels, before, after, strict=True):
        print(f"| {label} | {b:.3f} s | {a:.3f} s | {b / a:.1f}x |")
    print(f"\n{len(m_before)} metrics; largest relative difference before/after: "
          + ", ".join(f"{g} {w:.2g}" for g, w in worst.items()))
    print("(the distance statistics differ where MeshLab's grid search overestimates a few far "
          "samples; the BVH's distances equal a brute force)")
    load1 = os.getloadavg()
    print(f"load average (1 min) at start {load0[0]:.2f}, at end {load1[0]:.2f} "
          f"(cores: {os.cpu_count()})")
    d, t = worst.values()
    sys.exit(0 if d < 1e-4 and t < 1e-9 else 1)


if __name__ == "__main__":
    main()
