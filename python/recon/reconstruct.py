"""Fuse depth frames of a manipulated object into one cloud and mesh it (screened Poisson).

Data flow (issue 6, item 1; the paper's Section V uses Co-Fusion + Poisson, we use the known
gripper pose instead of tracking, optionally refined by ICP)::

    depth frames + masks ──backproject──> points_in_camera
        ──object_from_camera──> points_in_object (one cloud per frame)
        ──point-to-plane ICP (frame to model, optional)──> aligned clouds
        ──voxel downsampling──> ──statistical outlier removal──>
        ──PCA normals (kNN), oriented towards the camera that saw each point──>
        ──screened Poisson (pymeshlab)──> ──trim low-support surface──> trimesh.Trimesh

All lengths are metres. Camera frames follow OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

__all__ = [
    "FusedCloud",
    "backproject",
    "estimate_normals",
    "fuse_clouds",
    "fuse_frames",
    "icp_point_to_plane",
    "orient_normals",
    "point_to_plane_residual",
    "poisson_reconstruct",
    "statistical_outlier_mask",
    "transform_points",
    "trim_surface",
    "voxel_downsample",
]


# ----------------------------------------------------------------------------- validation


def _as_points(points: Any, name: str, allow_empty: bool = False) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {arr.shape}")
    if not allow_empty and arr.shape[0] == 0:
        raise ValueError(f"{name} must not be empty")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _as_transform(matrix: Any, name: str) -> np.ndarray:
    arr = np.asarray(matrix, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    rot = arr[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-5) or not np.allclose(
        arr[3], [0, 0, 0, 1]
    ):
        raise ValueError(f"{name} is not a rigid transform")
    return arr


def _intrinsics(intrinsics: Any, name: str = "intrinsics") -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from an object with those attributes or a (3, 3) matrix K."""
    if all(hasattr(intrinsics, a) for a in ("fx", "fy", "cx", "cy")):
        values = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
    else:
        k = np.asarray(intrinsics, dtype=np.float64)
        if k.shape != (3, 3):
            raise ValueError(
                f"{name} must have attributes fx, fy, cx, cy or be a (3, 3) matrix, "
                f"got {type(intrinsics).__name__} {getattr(k, 'shape', '')}"
            )
        values = (k[0, 0], k[1, 1], k[0, 2], k[1, 2])
    fx, fy, cx, cy = (float(v) for v in values)
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise ValueError(f"{name}: focal lengths must be positive and finite")
    return fx, fy, cx, cy


def transform_points(target_from_source: np.ndarray, points_in_source: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (n, 3) points; returns (n, 3)."""
    t = np.asarray(target_from_source, dtype=np.float64)
    p = np.asarray(points_in_source, dtype=np.float64)
    return p @ t[:3, :3].T + t[:3, 3]


# ----------------------------------------------------------------------------- geometry steps


def backproject(
    depth: np.ndarray,
    intrinsics: Any,
    mask: np.ndarray | None = None,
    max_depth: float = np.inf,
) -> np.ndarray:
    """Back-project a depth image to points in the camera frame (OpenCV pinhole model).

    Parameters
    ----------
    depth : (H, W) float, metres along the optical axis; 0, NaN or inf mark invalid pixels
    intrinsics : object with fx, fy, cx, cy (pixels) or (3, 3) matrix K
    mask : (H, W) bool, optional
        Pixels to keep (e.g. the object's pixels); invalid depth is always dropped.
    max_depth : float
        Depths beyond this are dropped, metres.

    Returns
    -------
    points_in_camera : (n, 3) float64, metres, in row-major pixel order
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"depth must be a non-empty (H, W) array, got shape {d.shape}")
    fx, fy, cx, cy = _intrinsics(intrinsics)
    valid = np.isfinite(d) & (d > 0) & (d <= max_depth)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != d.shape:
            raise ValueError(f"mask must have the depth's shape {d.shape}, got {m.shape}")
        valid &= m.astype(bool)
    v, u = np.nonzero(valid)
    z = d[v, u]
    x = (u - cx) * z / fx
    y = (v - cy) * z / fy
    return np.column_stack([x, y, z])


def voxel_downsample(
    points: np.ndarray, voxel_size: float, *attributes: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Replace the points of each occupied voxel by their mean.

    Parameters
    ----------
    points : (n, 3) float, metres
    voxel_size : float, metres (> 0)
    *attributes : (n, ...) arrays averaged the same way (e.g. view directions)

    Returns
    -------
    (points_down (m, 3), *attributes_down) ; m = number of occupied voxels
    """
    p = _as_points(points, "points", allow_empty=True)
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    for i, a in enumerate(attributes):
        if len(a) != len(p):
            raise ValueError(f"attribute {i} has {len(a)} rows, points have {len(p)}")
    if len(p) == 0:
        return (p, *(np.asarray(a, dtype=np.float64) for a in attributes))
    keys = np.floor(p / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    out = []
    for arr in (p, *attributes):
        a = np.asarray(arr, dtype=np.float64)
        flat = a.reshape(len(a), -1)
        sums = np.zeros((len(counts), flat.shape[1]))
        np.add.at(sums, inverse, flat)
        out.append((sums / counts[:, None]).reshape((len(counts), *a.shape[1:])))
    return tuple(out)


def statistical_outlier_mask(points: np.ndarray, k: int = 20, std_ratio: float = 2.0) -> np.ndarray:
    """Inlier mask of statistical outlier removal (as PCL / Open3D).

    A point is an outlier when its mean distance to its ``k`` nearest neighbours exceeds the
    mean of that statistic over all points by more than ``std_ratio`` standard deviations.

    Parameters
    ----------
    points : (n, 3) float, metres
    k : int, neighbours (excluding the point itself)
    std_ratio : float

    Returns
    -------
    inliers : (n,) bool
    """
    p = _as_points(points, "points", allow_empty=True)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if len(p) <= k:
        return np.ones(len(p), dtype=bool)
    dist, _ = cKDTree(p).query(p, k=k + 1)
    mean_dist = dist[:, 1:].mean(axis=1)
    return mean_dist <= mean_dist.mean() + std_ratio * mean_dist.std()


def estimate_normals(points: np.ndarray, k: int = 20) -> np.ndarray:
    """Unoriented unit normals by PCA of each point's ``k`` nearest neighbours (incl. itself).

    Parameters
    ----------
    points : (n, 3) float, metres, n >= 3

    Returns
    -------
    normals : (n, 3) float64, unit length, eigenvector of the smallest covariance eigenvalue
    """
    p = _as_points(points, "points")
    if len(p) < 3:
        raise ValueError(f"points must hold at least 3 points for normals, got {len(p)}")
    k = int(min(max(k, 3), len(p)))
    _, idx = cKDTree(p).query(p, k=k)
    nbrs = p[idx]  # (n, k, 3)
    centred = nbrs - nbrs.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / k
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def orient_normals(normals: np.ndarray, view_directions: np.ndarray) -> np.ndarray:
    """Flip normals so that ``dot(normal, view_direction) >= 0`` (towards the camera).

    Parameters
    ----------
    normals : (n, 3)
    view_directions : (n, 3), from each point towards the camera that saw it
    """
    n = _as_points(normals, "normals", allow_empty=True)
    v = _as_points(view_directions, "view_directions", allow_empty=True)
    if n.shape != v.shape:
        raise ValueError(f"normals {n.shape} and view_directions {v.shape} differ in shape")
    sign = np.where(np.einsum("ij,ij->i", n, v) < 0, -1.0, 1.0)
    return n * sign[:, None]


def _rotation_from_vector(omega: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(omega))
    if theta < 1e-12:
        return np.eye(3)
    k = omega / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def point_to_plane_residual(
    source: np.ndarray,
    target_tree: cKDTree,
    target_normals: np.ndarray,
    target_from_source: np.ndarray,
    max_distance: float,
) -> tuple[float, float]:
    """RMS point-to-plane residual (m) and inlier share of ``source`` moved onto the target.

    Correspondences are nearest neighbours closer than ``max_distance``; returns (inf, 0) when
    there are none.
    """
    moved = transform_points(target_from_source, source)
    dist, idx = target_tree.query(moved, distance_upper_bound=max_distance)
    ok = np.isfinite(dist)
    if not ok.any():
        return float("inf"), 0.0
    q = target_tree.data[idx[ok]]
    r = np.einsum("ij,ij->i", moved[ok] - q, target_normals[idx[ok]])
    return float(np.sqrt(np.mean(r**2))), float(ok.mean())


@dataclass
class ICPResult:
    """Outcome of :func:`icp_point_to_plane`."""

    #: (4, 4) correction mapping source points onto the target
    target_from_source: np.ndarray
    #: point-to-plane RMS residual of the final inliers, metres
    rmse: float
    #: share of source points with a correspondence within max_distance
    inlier_fraction: float
    iterations: int
    converged: bool


def icp_point_to_plane(
    source: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    init: np.ndarray | None = None,
    max_iterations: int = 20,
    max_distance: float = 0.01,
    tolerance: float = 1e-7,
    damping: float = 1e-3,
    degeneracy_ratio: float = 1e-2,
    source_normals: np.ndarray | None = None,
    max_normal_angle: float = np.deg2rad(30.0),
) -> ICPResult:
    """Rigid point-to-plane ICP (Chen & Medioni; linearised Gauss-Newton, Low 2004).

    Minimises sum_i ((R p_i + t - q_i) . n_i)^2 over nearest-neighbour correspondences
    (p_i source, q_i target point with normal n_i) closer than ``max_distance``.

    Parameters
    ----------
    source : (n, 3) float, metres
    target : (m, 3) float, metres
    target_normals : (m, 3) unit normals of target
    init : (4, 4), optional, initial target_from_source
    max_iterations : int
    max_distance : float, metres
    tolerance : float, stop when the update's translation + rotation (m + rad) is below it
    damping : float, Levenberg damping relative to the largest eigenvalue of the normal
        equations
    degeneracy_ratio : float
        Directions whose eigenvalue is below this share of the largest are not updated.
    source_normals : (n, 3), optional
        Unoriented normals of source; when given, pairs whose normals differ by more than
        ``max_normal_angle`` (radians) are rejected. This keeps source points outside the
        overlap from pulling towards the target's boundary (partial overlap).

    Returns
    -------
    ICPResult
    """
    src = _as_points(source, "source")
    tgt = _as_points(target, "target")
    nrm = _as_points(target_normals, "target_normals")
    if nrm.shape != tgt.shape:
        raise ValueError("target_normals must have the shape of target")
    transform = np.eye(4) if init is None else _as_transform(init, "init").copy()
    src_n = None
    if source_normals is not None:
        src_n = _as_points(source_normals, "source_normals")
        if src_n.shape != src.shape:
            raise ValueError("source_normals must have the shape of source")
    cos_max = float(np.cos(max_normal_angle))
    tree = cKDTree(tgt)
    rmse, inlier_fraction, converged, it = float("inf"), 0.0, False, 0
    for it in range(1, max_iterations + 1):  # noqa: B007
        moved = transform_points(transform, src)
        dist, idx = tree.query(moved, distance_upper_bound=max_distance)
        ok = np.isfinite(dist)
        if src_n is not None:
            rotated_n = src_n @ transform[:3, :3].T
            cos = np.abs(np.einsum("ij,ij->i", rotated_n, nrm[np.minimum(idx, len(tgt) - 1)]))
            ok &= cos >= cos_max
        inlier_fraction = float(ok.mean())
        if ok.sum() < 6:
            break
        p, q, n = moved[ok], tgt[idx[ok]], nrm[idx[ok]]
        # linearise about the centroid, rotation scaled by the cloud's radius, so that the six
        # unknowns share units (metres) and their eigenvalues are comparable
        centre = p.mean(axis=0)
        radius = float(np.sqrt(np.mean(np.sum((p - centre) ** 2, axis=1)))) + 1e-9
        a = np.hstack([np.cross(p - centre, n) / radius, n])  # (k, 6)
        b = -np.einsum("ij,ij->i", p - q, n)
        rmse = float(np.sqrt(np.mean(b**2)))
        # degeneracy-aware solve (Zhang et al. 2016): no update along directions the overlap
        # does not constrain (sliding along a plane, turning a cylinder), plus damping
        evals, evecs = np.linalg.eigh(a.T @ a)
        keep = evals > degeneracy_ratio * evals[-1]
        inv = np.where(keep, 1.0 / (evals + damping * evals[-1]), 0.0)
        x = evecs @ (inv * (evecs.T @ (a.T @ b)))
        omega, t = x[:3] / radius, x[3:]
        step = np.eye(4)
        step[:3, :3] = _rotation_from_vector(omega)
        step[:3, 3] = centre - step[:3, :3] @ centre + t
        transform = step @ transform
        if np.linalg.norm(omega) + np.linalg.norm(t) < tolerance:
            converged = True
            break
    return ICPResult(transform, rmse, inlier_fraction, it, converged)


# ----------------------------------------------------------------------------- fusion


@dataclass
class FusedCloud:
    """Result of :func:`fuse_clouds` / :func:`fuse_frames` (all in the object frame)."""

    #: (n, 3) fused, downsampled, outlier-free points, metres
    points_in_object: np.ndarray
    #: (n, 3) unit normals oriented towards the cameras that saw the points
    normals_in_object: np.ndarray
    #: (F, 4, 4) per-frame corrections applied by ICP (identity without ICP)
    icp_corrections: np.ndarray
    #: (F,) points each frame contributed before downsampling
    points_per_frame: np.ndarray
    #: per-frame ICP diagnostics (empty without ICP)
    icp: list[dict[str, float]] = field(default_factory=list)
    #: points before downsampling / after downsampling / after outlier removal
    counts: dict[str, int] = field(default_factory=dict)
    #: frames left out by the ICP gate
    dropped_frames: list[int] = field(default_factory=list)


def _rotation_angle(rot: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1.0, 1.0)))


def fuse_clouds(
    clouds_in_object: Sequence[np.ndarray],
    camera_centres_in_object: np.ndarray,
    *,
    voxel_size: float = 0.002,
    icp: bool = False,
    icp_iterations: int = 20,
    icp_max_distance: float = 0.01,
    icp_max_translation: float = 0.02,
    icp_max_rotation: float = 0.2,
    icp_min_improvement: float = 0.2,
    icp_frames: Sequence[int] | None = None,
    icp_gate_distance: float | None = None,
    icp_gate_share: float = 0.3,
    outlier_k: int = 20,
    outlier_std_ratio: float = 2.0,
    normal_k: int = 20,
) -> FusedCloud:
    """Fuse per-frame clouds already expressed in the object frame.

    Parameters
    ----------
    clouds_in_object : sequence of F arrays (n_i, 3), metres (empty frames allowed)
    camera_centres_in_object : (F, 3), optical centre of the camera of each frame, metres
    voxel_size : float, metres
    icp : bool
        Refine each frame against the model fused so far (frame 0 is the reference), with
        point-to-plane ICP. A correction is kept only when it lowers the point-to-plane RMS
        residual by at least ``icp_min_improvement`` (share), stays within
        ``icp_max_translation`` (m) and ``icp_max_rotation`` (rad) and has >= 30 % inliers:
        with exact poses ICP can only slide along weakly constrained directions.
    icp_frames : indices of the frames to refine (default: all but the first)
    icp_gate_distance : float, optional, metres
    icp_gate_share : float
        A refined frame of which less than ``icp_gate_share`` of the points lie within
        ``icp_gate_distance`` of the model after ICP is left out (``FusedCloud.dropped_frames``):
        e.g. a view taken before the object moved. (A share, not the median: the frame may
        also see parts the model lacks.)
    outlier_k, outlier_std_ratio : statistical outlier removal (see statistical_outlier_mask)
    normal_k : neighbours for PCA normals

    Returns
    -------
    FusedCloud
    """
    clouds = [_as_points(c, f"clouds_in_object[{i}]", True) for i, c in enumerate(clouds_in_object)]
    centres = np.asarray(camera_centres_in_object, dtype=np.float64)
    if centres.shape != (len(clouds), 3):
        raise ValueError(
            f"camera_centres_in_object must have shape ({len(clouds)}, 3), got {centres.shape}"
        )
    if not np.all(np.isfinite(centres)):
        raise ValueError("camera_centres_in_object contains NaN or inf")
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    counts = np.array([len(c) for c in clouds], dtype=np.int64)
    if counts.sum() < 3:
        raise ValueError(f"clouds_in_object hold {counts.sum()} points in total; need >= 3")

    corrections = np.repeat(np.eye(4)[None], len(clouds), axis=0)
    icp_log: list[dict[str, float]] = []
    aligned: list[np.ndarray] = []
    view_dirs: list[np.ndarray] = []
    model: np.ndarray | None = None
    model_normals: np.ndarray | None = None
    dropped: list[int] = []
    for i, cloud in enumerate(clouds):
        if len(cloud) == 0:
            continue
        refine = icp_frames is None or i in set(icp_frames)
        if icp and refine and model is not None and len(model) >= 20 and len(cloud) >= 20:
            src = voxel_downsample(cloud, voxel_size)[0]
            res = icp_point_to_plane(
                src,
                model,
                model_normals,
                source_normals=estimate_normals(src, normal_k),
                max_iterations=icp_iterations,
                max_distance=icp_max_distance,
            )
            t = res.target_from_source
            tree = cKDTree(model)
            rmse_before, _ = point_to_plane_residual(src, tree, model_normals, np.eye(4),
                                                     icp_max_distance)
            rmse_after, inliers_after = point_to_plane_residual(src, tree, model_normals, t,
                                                                icp_max_distance)
            accept = (
                rmse_after <= (1.0 - icp_min_improvement) * rmse_before
                and np.linalg.norm(t[:3, 3]) <= icp_max_translation
                and _rotation_angle(t[:3, :3]) <= icp_max_rotation
                and res.inlier_fraction >= 0.3
            )
            icp_log.append(
                {
                    "frame": float(i),
                    "accepted": float(accept),
                    "rmse_before_m": rmse_before,
                    "rmse_after_m": rmse_after,
                    "inlier_fraction": inliers_after,
                    "translation_m": float(np.linalg.norm(t[:3, 3])),
                    "rotation_rad": _rotation_angle(t[:3, :3]),
                }
            )
            if accept:
                corrections[i] = t
                cloud = transform_points(t, cloud)
            if icp_gate_distance is not None:
                near = float(np.mean(cKDTree(model).query(cloud)[0] <= icp_gate_distance))
                icp_log[-1]["share_near_model"] = near
                if near < icp_gate_share:
                    icp_log[-1]["dropped"] = 1.0
                    dropped.append(i)
                    continue
        centre = transform_points(corrections[i], centres[i][None])[0]
        d = centre - cloud
        view_dirs.append(d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12))
        aligned.append(cloud)
        if icp:
            model = voxel_downsample(np.concatenate(aligned), voxel_size)[0]
            model_normals = estimate_normals(model, normal_k) if len(model) >= 3 else None

    points = np.concatenate(aligned)
    views = np.concatenate(view_dirs)
    n_raw = len(points)
    points, views = voxel_downsample(points, voxel_size, views)
    n_down = len(points)
    keep = statistical_outlier_mask(points, outlier_k, outlier_std_ratio)
    points, views = points[keep], views[keep]
    if len(points) < 3:
        raise ValueError("fewer than 3 points survive downsampling and outlier removal")
    views /= np.maximum(np.linalg.norm(views, axis=1, keepdims=True), 1e-12)
    normals = orient_normals(estimate_normals(points, normal_k), views)
    return FusedCloud(
        points_in_object=points,
        normals_in_object=normals,
        icp_corrections=corrections,
        points_per_frame=counts,
        icp=icp_log,
        counts={"raw": int(n_raw), "downsampled": int(n_down), "inliers": int(len(points))},
        dropped_frames=dropped,
    )


def fuse_frames(
    depths: Sequence[np.ndarray],
    intrinsics: Any,
    object_from_camera: Sequence[np.ndarray] | np.ndarray,
    masks: Sequence[np.ndarray | None] | None = None,
    *,
    max_depth: float = np.inf,
    **fuse_options: Any,
) -> FusedCloud:
    """Fuse depth images taken by cameras at known poses in the object frame.

    Parameters
    ----------
    depths : sequence of F (H, W) depth images, metres (0/NaN/inf invalid)
    intrinsics : one intrinsics (fx, fy, cx, cy attributes or (3, 3) K) or a sequence of F
    object_from_camera : (F, 4, 4) camera poses in the object frame
    masks : sequence of F (H, W) bool (True = object pixel) or None entries, optional
    max_depth : float, metres
    **fuse_options
        Passed to :func:`fuse_clouds` (voxel_size, icp, outlier_k, ...).

    Returns
    -------
    FusedCloud
    """
    depths = list(depths)
    poses = np.asarray(object_from_camera, dtype=np.float64)
    if poses.shape != (len(depths), 4, 4):
        raise ValueError(
            f"object_from_camera must have shape ({len(depths)}, 4, 4), got {poses.shape}"
        )
    if len(depths) == 0:
        raise ValueError("depths must hold at least one frame")
    if masks is None:
        masks = [None] * len(depths)
    masks = list(masks)
    if len(masks) != len(depths):
        raise ValueError(f"masks has {len(masks)} entries, depths has {len(depths)}")
    if isinstance(intrinsics, list | tuple) and len(intrinsics) == len(depths):
        intr = list(intrinsics)
    else:
        intr = [intrinsics] * len(depths)
    clouds, centres = [], []
    for i, (depth, mask) in enumerate(zip(depths, masks, strict=True)):
        pose = _as_transform(poses[i], f"object_from_camera[{i}]")
        clouds.append(transform_points(pose, backproject(depth, intr[i], mask, max_depth)))
        centres.append(pose[:3, 3])
    return fuse_clouds(clouds, np.array(centres), **fuse_options)


# ----------------------------------------------------------------------------- meshing


def trim_surface(
    mesh: trimesh.Trimesh,
    points: np.ndarray,
    trim: str = "distance",
    *,
    trim_distance: float = 0.02,
    trim_density_quantile: float = 0.02,
    keep_largest_component: bool = True,
) -> trimesh.Trimesh:
    """Remove low-support surface from a Poisson mesh (see :func:`poisson_reconstruct`).

    Parameters
    ----------
    mesh : trimesh.Trimesh; for "density", ``vertex_attributes["density"]`` is required
    points : (n, 3) the input points, metres
    trim : {"distance", "density", "none"}
    trim_distance : metres; faces whose vertices all lie farther from every point are removed
    trim_density_quantile : share; faces touching a vertex below this density quantile go
    keep_largest_component : keep only the connected component of largest area

    Returns
    -------
    trimesh.Trimesh, a new mesh (``mesh`` is not modified)
    """
    p = _as_points(points, "points")
    if trim not in ("distance", "density", "none"):
        raise ValueError(f"trim must be 'distance', 'density' or 'none', got {trim!r}")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    density = mesh.vertex_attributes.get("density")
    if trim == "distance":
        dist, _ = cKDTree(p).query(vertices)
        far = dist > trim_distance
        faces = faces[~far[faces].all(axis=1)]
    elif trim == "density":
        if density is None:
            raise ValueError("mesh has no vertex_attributes['density'] for trim='density'")
        density = np.asarray(density, dtype=np.float64)
        low = density < np.quantile(density, trim_density_quantile)
        faces = faces[~low[faces].any(axis=1)]
    attrs = {} if density is None else {"density": np.asarray(density, dtype=np.float64)}
    out = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_attributes=attrs,
                          process=False)
    out.remove_unreferenced_vertices()
    if keep_largest_component and len(out.faces):
        parts = out.split(only_watertight=False)
        if len(parts) > 1:
            out = max(parts, key=lambda m: m.area)
    if len(out.faces) == 0:
        raise ValueError("trimming removed the whole Poisson surface")
    out.metadata.update(mesh.metadata)
    return out


def poisson_reconstruct(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    depth: int = 8,
    scale: float = 1.1,
    samples_per_node: float = 1.5,
    point_weight: float = 4.0,
    trim: str = "distance",
    trim_distance: float = 0.02,
    trim_density_quantile: float = 0.02,
    keep_largest_component: bool = True,
    threads: int = 1,
) -> trimesh.Trimesh:
    """Screened Poisson surface reconstruction (Kazhdan & Hoppe 2013) via pymeshlab.

    Parameters
    ----------
    points : (n, 3) float, metres
    normals : (n, 3) float, outward (towards the observing camera) normals
    depth : int, octree depth (cell ~ scale * extent / 2**depth)
    scale, samples_per_node, point_weight : MeshLab's ``scale``, ``samplespernode``,
        ``pointweight`` (screening weight)
    trim : {"distance", "density", "none"}
        Low-support surface removal: "distance" drops faces whose vertices are all farther than
        ``trim_distance`` (m) from every input point; "density" drops vertices whose Poisson
        density (MeshLab stores it in the vertex quality) is below the
        ``trim_density_quantile`` quantile; "none" keeps the closed surface.
    keep_largest_component : bool
        Keep only the connected component with the largest area after trimming.
    threads : int, Poisson solver threads

    Returns
    -------
    trimesh.Trimesh
        Reconstruction in the points' frame; ``vertex_attributes["density"]`` holds the
        Poisson density and ``metadata["poisson"]`` the parameters used.
    """
    import pymeshlab

    p = _as_points(points, "points")
    n = _as_points(normals, "normals")
    if p.shape != n.shape:
        raise ValueError(f"points {p.shape} and normals {n.shape} differ in shape")
    if len(p) < 10:
        raise ValueError(f"points must hold at least 10 points for Poisson, got {len(p)}")
    norm = np.linalg.norm(n, axis=1)
    if np.any(norm < 1e-9):
        raise ValueError("normals contains zero vectors")
    if trim not in ("distance", "density", "none"):
        raise ValueError(f"trim must be 'distance', 'density' or 'none', got {trim!r}")
    if not 1 <= int(depth) <= 14:
        raise ValueError(f"depth must be in [1, 14], got {depth}")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=p, v_normals_matrix=n / norm[:, None]))
    ms.generate_surface_reconstruction_screened_poisson(
        depth=int(depth),
        scale=float(scale),
        samplespernode=float(samples_per_node),
        pointweight=float(point_weight),
        preclean=False,
        threads=int(threads),
    )
    out = ms.current_mesh()
    vertices = np.asarray(out.vertex_matrix(), dtype=np.float64)
    faces = np.asarray(out.face_matrix(), dtype=np.int64)
    density = (
        np.asarray(out.vertex_scalar_array(), dtype=np.float64)
        if out.has_vertex_scalar()
        else np.zeros(len(vertices))
    )
    if len(faces) == 0:
        raise ValueError("Poisson reconstruction produced an empty mesh")
    mesh = trimesh.Trimesh(
        vertices=vertices,
        faces=faces,
        vertex_attributes={"density": density},
        process=False,
    )
    mesh = trim_surface(mesh, p, trim, trim_distance=trim_distance,
                        trim_density_quantile=trim_density_quantile,
                        keep_largest_component=keep_largest_component)
    mesh.metadata["poisson"] = {
        "depth": int(depth),
        "scale": float(scale),
        "samples_per_node": float(samples_per_node),
        "point_weight": float(point_weight),
        "trim": trim,
    }
    return mesh
