"""Fuse depth frames of a manipulated object into one cloud and mesh it (screened Poisson).

Data flow (the paper's Section V uses Co-Fusion + Poisson, we use the known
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

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from recon.settings import check_choice, check_fraction, check_non_negative, check_positive
from recon.spatial import backproject, rotation_from_vector, transform_points, voxel_downsample
from recon.validation import as_points, as_transform, invalid

__all__ = [
    "FusedCloud",
    "FusionSettings",
    "MeshingSettings",
    "estimate_normals",
    "most_supported_component",
    "fuse_clouds",
    "fuse_frames",
    "icp_point_to_plane",
    "mesh_surface",
    "orient_normals",
    "point_to_plane_residual",
    "poisson_reconstruct",
    "statistical_outlier_mask",
    "trim_surface",
]

#: Trimming modes of :func:`trim_surface`.
TRIM_MODES = ("distance", "density", "none")


@dataclass(frozen=True)
class FusionSettings:
    """Fusion of the frames in the object frame (config section ``[fusion]``).

    Attributes
    ----------
    pose_source : {"tracking", "kinematics"}
        Where each frame's object pose comes from: frame-to-model ICP against the object's own
        TSDF model, started from and held to the believed gripper motion by a motion prior
        (:mod:`recon.tracking`, settings in ``[tracking]``; the default), or the believed
        gripper pose alone (the object taken as rigid in the hand: the paper's control).
    use_first_view : bool
        Fuse the single view taken before grasping too.
    icp : bool
        ICP-refine every in-hand frame against the model fused so far (off: the simulated
        gripper pose is exact, and ICP then only slides along weakly constrained directions).
    icp_first_view : bool
        ICP-refine the first (pre-grasp) view, which the grasp itself may have displaced.
    icp_gate_distance : float, metres
        A refined frame with less than ``icp_gate_share`` of its points within this distance
        of the model is left out (the jaws often push the object while closing, so the first
        view no longer matches); ``inf`` disables the gate.
    icp_gate_share : float
    icp_drop_displaced : bool
        Leave out a refined frame whose ICP found a much better fit (``icp_min_improvement``,
        >= 30 % inliers) that lies beyond ``icp_max_translation`` / ``icp_max_rotation``: the
        frame is displaced by more than the correction may undo (in the realistic world the
        jaws push objects by 2-3 cm), and fusing it unregistered doubles the surface even when
        ``icp_gate_share`` of it happens to lie near the model.
    icp_iterations : int
    icp_max_distance : float, metres
        Correspondences farther apart than this are ignored.
    icp_max_translation : float, metres
        ICP corrections larger than this are rejected.
    icp_max_rotation : float, radians
        ICP corrections larger than this are rejected.
    icp_min_improvement : float
        An ICP correction must lower the point-to-plane RMS residual by this share.
    voxel_size : float, metres
    outlier_k, outlier_std_ratio : statistical outlier removal (:func:`statistical_outlier_mask`)
    normal_k : int, neighbours for PCA normals
    min_points : int
        Fewer fused points than this is a failed reconstruction.
    gripper_margin : float, metres
        Fused points (TSDF surface vertices with the TSDF mesher) within this distance of the
        hand's model (the box model of the gripper at the measured jaw position and the
        robot's visual meshes rigid to the hand, where it has them) are dropped before
        meshing; 0 keeps them. What the image-space self-filter leaves of the hand (slivers
        from a residual camera pose error) is rigid in the object frame, so it piles up
        there next to the believed hand.
    """

    pose_source: str = "tracking"
    use_first_view: bool = True
    icp: bool = False
    icp_first_view: bool = True
    icp_gate_distance: float = 0.004
    icp_gate_share: float = 0.3
    icp_drop_displaced: bool = True
    icp_iterations: int = 20
    icp_max_distance: float = 0.01
    icp_max_translation: float = 0.02
    icp_max_rotation: float = 0.2
    icp_min_improvement: float = 0.2
    voxel_size: float = 0.002
    outlier_k: int = 20
    outlier_std_ratio: float = 2.0
    normal_k: int = 20
    min_points: int = 200
    gripper_margin: float = 0.01

    def __post_init__(self) -> None:
        check_choice(self, "pose_source", ("kinematics", "tracking"))
        check_positive(self, "icp_gate_distance", "icp_max_distance", "voxel_size", "outlier_k",
                       "normal_k")
        check_non_negative(self, "icp_gate_share", "icp_iterations", "icp_max_translation",
                           "icp_max_rotation", "icp_min_improvement", "outlier_std_ratio",
                           "min_points", "gripper_margin")


@dataclass(frozen=True)
class MeshingSettings:
    """Screened Poisson meshing and trimming (config section ``[meshing]``).

    Attributes
    ----------
    method : {"poisson", "tsdf"}
        Screened Poisson of the fused points (the paper's mesher), or marching cubes on the
        TSDF model (only the observed surface; used with ``fusion.pose_source = "tracking"``,
        where Poisson meshes the TSDF surface's vertices instead).
    poisson_cell_size : float, metres
        The octree's finest cell. Poisson's cell is otherwise ``scale * extent / 2**depth``,
        i.e. relative to the points' box: a 7 cm peach was meshed at 0.6 mm and a 25 cm box
        at 2 mm, and a few stray points far off coarsened a whole model. With a cell size the
        depth is the smallest that reaches it at ``poisson_scale`` (at most
        ``poisson_depth``) and the scale is widened until the cell is exactly this size
        (:func:`poisson_octree`). 0: ``poisson_depth`` and ``poisson_scale`` as given.
    poisson_depth : int, octree depth, 1-14 (with ``poisson_cell_size``: the largest)
    poisson_scale : float
        Poisson's bounding cube relative to the points' box (with ``poisson_cell_size``: the
        smallest): MeshLab's 1.1 clips the surface grown over unseen regions (the jaws, the
        table contact), leaving it open; 2.0 closes it.
    poisson_samples_per_node, poisson_point_weight : float
        MeshLab's ``samplespernode`` and ``pointweight`` (screening weight).
    trim : {"distance", "density", "none"}
        "distance": faces far from every input point; "density": low Poisson density.
    trim_distance : float, metres
        1 cm keeps hole fills near the data and cuts Poisson's balloons over unseen regions.
    trim_density_quantile : float, share
    keep_largest_component : bool
        Keep only the connected component with the largest support after trimming: the one
        that the most input points lie nearest to (:func:`most_supported_component`). Not the
        largest area: Poisson wraps a few stray points (robot or table leftovers) in closed
        balloons larger than a small object.
    """

    method: str = "poisson"
    poisson_cell_size: float = 0.002
    poisson_depth: int = 9
    poisson_scale: float = 2.0
    poisson_samples_per_node: float = 1.5
    poisson_point_weight: float = 4.0
    trim: str = "distance"
    trim_distance: float = 0.01
    trim_density_quantile: float = 0.02
    keep_largest_component: bool = True

    def __post_init__(self) -> None:
        check_positive(self, "poisson_scale", "poisson_samples_per_node", "trim_distance")
        check_non_negative(self, "poisson_point_weight", "poisson_cell_size")
        check_choice(self, "trim", TRIM_MODES)
        check_choice(self, "method", ("poisson", "tsdf"))
        check_fraction(self, "trim_density_quantile", open_low=False)
        if not 1 <= self.poisson_depth <= 14:
            raise ValueError(
                f"invalid setting `poisson_depth`: must be in [1, 14], got {self.poisson_depth}")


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
    p = as_points(points, "points")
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
    p = as_points(points, "points")
    if len(p) < 3:
        raise ValueError(f"points must hold at least 3 points for normals, got {len(p)}")
    k = int(min(max(k, 3), len(p)))
    _, idx = cKDTree(p).query(p, k=k)
    nbrs = p[idx]  # (n, k, 3)
    centred = nbrs - nbrs.mean(axis=1, keepdims=True)
    # a batched matmul: the same sums as einsum("nki,nkj->nij") in ~2.5x less time
    cov = np.matmul(centred.transpose(0, 2, 1), centred) / k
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
    n = as_points(normals, "normals")
    v = as_points(view_directions, "view_directions")
    if n.shape != v.shape:
        raise ValueError(f"normals {n.shape} and view_directions {v.shape} differ in shape")
    sign = np.where(np.einsum("ij,ij->i", n, v) < 0, -1.0, 1.0)
    return n * sign[:, None]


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


def _point_to_plane_step(p: np.ndarray, q: np.ndarray, n: np.ndarray, damping: float,
                         degeneracy_ratio: float) -> tuple[np.ndarray, float, float]:
    """One Gauss-Newton step of point-to-plane ICP on pairs (p_i, q_i, n_i).

    Returns the (4, 4) step, the RMS residual before it and the step's size (m + rad).
    """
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
    step[:3, :3] = rotation_from_vector(omega)
    step[:3, 3] = centre - step[:3, :3] @ centre + t
    return step, rmse, float(np.linalg.norm(omega) + np.linalg.norm(t))


class _NearestCache:
    """Nearest neighbours within ``max_distance`` of points that move a little per query.

    Equal to ``tree.query(points, distance_upper_bound=max_distance)`` for every call (ties of
    exactly equal distances aside), at the cost of a full query only for the points whose
    neighbour could have changed. Each point keeps the anchor where it was last queried, with
    its nearest and second-nearest distances ``d1 <= d2`` within a wider radius ``reach``
    (``d2 = reach`` when there is no second). A point moved by ``delta`` from its anchor is
    closer to its old neighbour (<= d1 + delta) than to any other target point
    (>= d2 - delta) when ``d1 + delta < d2 - delta`` (triangle inequality), so its neighbour
    is unchanged; one without a neighbour within ``reach`` still has none within
    ``max_distance`` while ``reach - delta > max_distance``. Only the other points are
    queried again. ICP moves its points by ever smaller steps, so after the first iterations
    few are.
    """

    #: metres of slack in the reuse tests, far above the rounding error of the distances
    _SLACK = 1e-12

    def __init__(self, tree: cKDTree, max_distance: float) -> None:
        self.tree, self.radius = tree, float(max_distance)
        self.reach = 2.0 * self.radius
        self.anchor: np.ndarray | None = None

    def _requery(self, points: np.ndarray, rows: np.ndarray | slice) -> None:
        assert self.anchor is not None
        dist, idx = self.tree.query(points[rows], k=2, distance_upper_bound=self.reach)
        self.anchor[rows] = points[rows]
        self.d1[rows], self.idx[rows] = dist[:, 0], idx[:, 0]
        self.d2[rows] = np.minimum(dist[:, 1], self.reach)

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) bool: a neighbour lies within ``max_distance``; (n,) int: its index (any
        value where there is none)."""
        if self.anchor is None or len(self.anchor) != len(points):
            n = len(points)
            self.anchor = np.empty((n, 3))
            self.d1, self.d2 = np.empty(n), np.empty(n)
            self.idx = np.empty(n, dtype=np.intp)
            self._requery(points, slice(None))
        else:
            delta = np.sqrt(np.einsum("ij,ij->i", points - self.anchor, points - self.anchor))
            found = np.isfinite(self.d1)
            keep = np.where(found, self.d1 + delta + self._SLACK < self.d2 - delta,
                            self.reach - delta > self.radius + self._SLACK)
            stale = np.flatnonzero(~keep)
            if len(stale):
                self._requery(points, stale)
        found = np.isfinite(self.d1)
        idx = np.where(found, self.idx, 0)
        diff = points - self.tree.data[idx]
        # the tree's own test: squared distance, summed over x, y, z in order, below r^2
        d_sq = (diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]) + diff[:, 2] * diff[:, 2]
        return found & (d_sq < self.radius * self.radius), idx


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
    target_tree: cKDTree | None = None,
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
    target_tree : cKDTree, optional
        A KD-tree of ``target`` already built by the caller (reused, not rebuilt).

    Returns
    -------
    ICPResult, the same as with a full KD-tree query per iteration (:class:`_NearestCache`)
    """
    src = as_points(source, "source", min_count=1)
    tgt = as_points(target, "target", min_count=1)
    nrm = as_points(target_normals, "target_normals", min_count=1)
    if nrm.shape != tgt.shape:
        raise ValueError("target_normals must have the shape of target")
    transform = np.eye(4) if init is None else as_transform(init, "init").copy()
    src_n = None
    if source_normals is not None:
        src_n = as_points(source_normals, "source_normals")
        if src_n.shape != src.shape:
            raise ValueError("source_normals must have the shape of source")
    cos_max = float(np.cos(max_normal_angle))
    if target_tree is not None and target_tree.n != len(tgt):
        raise invalid("target_tree", f"holds {target_tree.n} points, target {len(tgt)}")
    nearest = _NearestCache(cKDTree(tgt) if target_tree is None else target_tree, max_distance)
    rmse, inlier_fraction, converged, it = float("inf"), 0.0, False, 0
    for it in range(1, max_iterations + 1):  # noqa: B007
        moved = transform_points(transform, src)
        ok, idx = nearest.query(moved)
        if src_n is not None:
            rotated_n = src_n @ transform[:3, :3].T
            cos = np.abs(np.einsum("ij,ij->i", rotated_n, nrm[np.minimum(idx, len(tgt) - 1)]))
            ok &= cos >= cos_max
        inlier_fraction = float(ok.mean())
        if ok.sum() < 6:
            break
        step, rmse, size = _point_to_plane_step(moved[ok], tgt[idx[ok]], nrm[idx[ok]],
                                                damping, degeneracy_ratio)
        transform = step @ transform
        if size < tolerance:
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


def _icp_refine(cloud: np.ndarray, model: np.ndarray, model_normals: np.ndarray,
                s: FusionSettings) -> tuple[np.ndarray, bool, dict[str, float]]:
    """ICP of one frame's cloud onto the model; returns (correction, accepted, log entry).

    A correction is accepted only when it lowers the point-to-plane RMS residual by at least
    ``icp_min_improvement``, stays within ``icp_max_translation`` and ``icp_max_rotation`` and
    has >= 30 % inliers: with exact poses ICP can only slide along weakly constrained
    directions.
    """
    src = voxel_downsample(cloud, s.voxel_size)[0]
    res = icp_point_to_plane(src, model, model_normals,
                             source_normals=estimate_normals(src, s.normal_k),
                             max_iterations=s.icp_iterations, max_distance=s.icp_max_distance)
    t = res.target_from_source
    tree = cKDTree(model)
    rmse_before, _ = point_to_plane_residual(src, tree, model_normals, np.eye(4),
                                             s.icp_max_distance)
    rmse_after, inliers_after = point_to_plane_residual(src, tree, model_normals, t,
                                                        s.icp_max_distance)
    accept = (rmse_after <= (1.0 - s.icp_min_improvement) * rmse_before
              and np.linalg.norm(t[:3, 3]) <= s.icp_max_translation
              and _rotation_angle(t[:3, :3]) <= s.icp_max_rotation
              and res.inlier_fraction >= 0.3)
    log = {"accepted": float(accept), "rmse_before_m": rmse_before,
           "rmse_after_m": rmse_after, "inlier_fraction": inliers_after,
           "translation_m": float(np.linalg.norm(t[:3, 3])),
           "rotation_rad": _rotation_angle(t[:3, :3])}
    return t, bool(accept), log


def _check_fusion_input(clouds_in_object: Sequence[np.ndarray],
                        camera_centres_in_object: np.ndarray) -> tuple[list[np.ndarray],
                                                                       np.ndarray]:
    clouds = [as_points(c, f"clouds_in_object[{i}]") for i, c in enumerate(clouds_in_object)]
    centres = np.asarray(camera_centres_in_object, dtype=np.float64)
    if centres.shape != (len(clouds), 3):
        raise invalid("camera_centres_in_object",
                      f"must have shape ({len(clouds)}, 3), got {centres.shape}")
    if not np.all(np.isfinite(centres)):
        raise invalid("camera_centres_in_object", "contains NaN or inf")
    total = sum(len(c) for c in clouds)
    if total < 3:
        raise invalid("clouds_in_object", f"hold {total} points in total; need >= 3")
    return clouds, centres


def _finish_fusion(aligned: list[np.ndarray], view_dirs: list[np.ndarray],
                   s: FusionSettings) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Downsample, drop outliers and orient normals of the aligned clouds."""
    points = np.concatenate(aligned)
    views = np.concatenate(view_dirs)
    n_raw = len(points)
    points, views = voxel_downsample(points, s.voxel_size, views)
    n_down = len(points)
    keep = statistical_outlier_mask(points, s.outlier_k, s.outlier_std_ratio)
    points, views = points[keep], views[keep]
    if len(points) < 3:
        raise ValueError("fewer than 3 points survive downsampling and outlier removal")
    views /= np.maximum(np.linalg.norm(views, axis=1, keepdims=True), 1e-12)
    normals = orient_normals(estimate_normals(points, s.normal_k), views)
    return points, normals, {"raw": int(n_raw), "downsampled": int(n_down),
                             "inliers": int(len(points))}


def fuse_clouds(
    clouds_in_object: Sequence[np.ndarray],
    camera_centres_in_object: np.ndarray,
    settings: FusionSettings | None = None,
    *,
    icp_frames: Sequence[int] | None = None,
) -> FusedCloud:
    """Fuse per-frame clouds already expressed in the object frame.

    Parameters
    ----------
    clouds_in_object : sequence of F arrays (n_i, 3), metres (empty frames allowed)
    camera_centres_in_object : (F, 3), optical centre of the camera of each frame, metres
    settings : FusionSettings
        Each frame in ``icp_frames`` is refined against the model fused so far
        (frame 0 is the reference) by point-to-plane ICP (see :func:`_icp_refine`); a refined
        frame of which less than ``icp_gate_share`` of the points lie within
        ``icp_gate_distance`` of the model afterwards is left out
        (``FusedCloud.dropped_frames``): e.g. a view taken before the object moved. (A share,
        not the median: the frame may also see parts the model lacks.)
    icp_frames : indices of the frames to refine by ICP (default: every frame when
        ``settings.icp``, else none; the first frame with points is the reference)

    Returns
    -------
    FusedCloud
    """
    s = settings or FusionSettings()
    clouds, centres = _check_fusion_input(clouds_in_object, camera_centres_in_object)
    if icp_frames is None:
        icp_frames = range(len(clouds)) if s.icp else ()
    refine = {int(i) for i in icp_frames}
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
        if i in refine and aligned:
            # the model of the frames fused so far, built only for a frame to refine (the
            # first view alone, by default: rebuilding it after every frame cost ~0.5 s each)
            model = voxel_downsample(np.concatenate(aligned), s.voxel_size)[0]
            model_normals = estimate_normals(model, s.normal_k) if len(model) >= 3 else None
        if (i in refine and model is not None and model_normals is not None
                and len(model) >= 20 and len(cloud) >= 20):
            t, accept, log = _icp_refine(cloud, model, model_normals, s)
            icp_log.append({"frame": float(i), **log})
            if accept:
                corrections[i] = t
                cloud = transform_points(t, cloud)
            displaced = (not accept and log["inlier_fraction"] >= 0.3
                         and log["rmse_after_m"]
                         <= (1.0 - s.icp_min_improvement) * log["rmse_before_m"])
            near = float(np.mean(cKDTree(model).query(cloud)[0] <= s.icp_gate_distance))
            icp_log[-1]["share_near_model"] = near
            icp_log[-1]["displaced"] = float(displaced)
            if near < s.icp_gate_share or (displaced and s.icp_drop_displaced):
                icp_log[-1]["dropped"] = 1.0
                dropped.append(i)
                continue
        centre = transform_points(corrections[i], centres[i][None])[0]
        d = centre - cloud
        view_dirs.append(d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12))
        aligned.append(cloud)
    points, normals, counts = _finish_fusion(aligned, view_dirs, s)
    return FusedCloud(points_in_object=points, normals_in_object=normals,
                      icp_corrections=corrections,
                      points_per_frame=np.array([len(c) for c in clouds], dtype=np.int64),
                      icp=icp_log, counts=counts, dropped_frames=dropped)


def fuse_frames(
    depths: Sequence[np.ndarray],
    intrinsics: Any,
    object_from_camera: Sequence[np.ndarray] | np.ndarray,
    masks: Sequence[np.ndarray | None] | None = None,
    settings: FusionSettings | None = None,
    *,
    max_depth: float = np.inf,
) -> FusedCloud:
    """Fuse depth images taken by cameras at known poses in the object frame.

    Parameters
    ----------
    depths : sequence of F (H, W) depth images, metres (0/NaN/inf invalid)
    intrinsics : one intrinsics (fx, fy, cx, cy attributes or (3, 3) K) or a sequence of F
    object_from_camera : (F, 4, 4) camera poses in the object frame
    masks : sequence of F (H, W) bool (True = object pixel) or None entries, optional
    settings : FusionSettings, passed to :func:`fuse_clouds`
    max_depth : float, metres

    Returns
    -------
    FusedCloud
    """
    depths = list(depths)
    poses = np.asarray(object_from_camera, dtype=np.float64)
    if poses.shape != (len(depths), 4, 4):
        raise invalid("object_from_camera",
                      f"must have shape ({len(depths)}, 4, 4), got {poses.shape}")
    if len(depths) == 0:
        raise invalid("depths", "must hold at least one frame")
    masks = [None] * len(depths) if masks is None else list(masks)
    if len(masks) != len(depths):
        raise invalid("masks", f"has {len(masks)} entries, depths has {len(depths)}")
    if isinstance(intrinsics, list | tuple) and len(intrinsics) == len(depths):
        intr = list(intrinsics)
    else:
        intr = [intrinsics] * len(depths)
    clouds, centres = [], []
    for i, (depth, mask) in enumerate(zip(depths, masks, strict=True)):
        pose = as_transform(poses[i], f"object_from_camera[{i}]")
        clouds.append(transform_points(pose, backproject(depth, intr[i], mask, max_depth)))
        centres.append(pose[:3, 3])
    return fuse_clouds(clouds, np.array(centres), settings)


# ----------------------------------------------------------------------------- meshing


def most_supported_component(mesh: trimesh.Trimesh, points: np.ndarray) -> trimesh.Trimesh:
    """The connected component of ``mesh`` that the most ``points`` lie nearest to.

    Each point votes for the component of its nearest vertex; ties go to the larger area. A
    mesh of one component comes back as it is.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    points : (n, 3) float, metres, n >= 1 (the points the mesh was reconstructed from)
    """
    p = as_points(points, "points", min_count=1)
    parts = mesh.split(only_watertight=False)
    if len(parts) <= 1:
        return mesh
    vertices = np.concatenate([np.asarray(part.vertices) for part in parts])
    labels = np.concatenate([np.full(len(part.vertices), i) for i, part in enumerate(parts)])
    _, nearest = cKDTree(vertices).query(p)
    votes = np.bincount(labels[nearest], minlength=len(parts))
    best = max(range(len(parts)), key=lambda i: (votes[i], parts[i].area))
    return parts[best]


def trim_surface(
    mesh: trimesh.Trimesh, points: np.ndarray, settings: MeshingSettings | None = None
) -> trimesh.Trimesh:
    """Remove low-support surface from a Poisson mesh (see :func:`poisson_reconstruct`).

    Parameters
    ----------
    mesh : trimesh.Trimesh; for ``trim="density"``, ``vertex_attributes["density"]`` is required
    points : (n, 3) the input points, metres
    settings : MeshingSettings
        ``trim`` ("distance": faces whose vertices all lie farther than ``trim_distance`` from
        every point go; "density": faces touching a vertex below the
        ``trim_density_quantile`` density quantile go; "none"), ``keep_largest_component``.

    Returns
    -------
    trimesh.Trimesh, a new mesh (``mesh`` is not modified)
    """
    s = settings or MeshingSettings()
    p = as_points(points, "points", min_count=1)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    density = mesh.vertex_attributes.get("density")
    if s.trim == "distance":
        dist, _ = cKDTree(p).query(vertices)
        faces = faces[~(dist > s.trim_distance)[faces].all(axis=1)]
    elif s.trim == "density":
        if density is None:
            raise invalid("mesh", "has no vertex_attributes['density'] for trim='density'")
        density = np.asarray(density, dtype=np.float64)
        low = density < np.quantile(density, s.trim_density_quantile)
        faces = faces[~low[faces].any(axis=1)]
    attrs: dict[str, Any] = {} if density is None else {
        "density": np.asarray(density, dtype=np.float64)}
    out = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_attributes=attrs,
                          process=False)
    out.remove_unreferenced_vertices()
    if s.keep_largest_component and len(out.faces):
        out = most_supported_component(out, p)
    if len(out.faces) == 0:
        raise ValueError("trimming removed the whole Poisson surface")
    out.metadata.update(mesh.metadata)
    return out


def poisson_octree(points: np.ndarray, settings: MeshingSettings | None = None
                   ) -> tuple[int, float]:
    """(depth, scale) of the screened Poisson octree for these points: with
    ``poisson_cell_size`` the smallest depth <= ``poisson_depth`` whose cell at
    ``poisson_scale`` is no larger than it, and the scale that makes the cell exactly it (or
    ``poisson_scale`` where the largest depth cannot reach it); else the settings' own."""
    s = settings or MeshingSettings()
    p = as_points(points, "points", min_count=1)
    if s.poisson_cell_size == 0:
        return int(s.poisson_depth), float(s.poisson_scale)
    extent = float(np.ptp(p, axis=0).max())
    if not extent > 0:
        return int(s.poisson_depth), float(s.poisson_scale)
    needed = int(np.ceil(np.log2(s.poisson_scale * extent / s.poisson_cell_size) - 1e-9))
    depth = int(np.clip(needed, 1, s.poisson_depth))
    return depth, max(float(s.poisson_scale), s.poisson_cell_size * 2 ** depth / extent)


def _screened_poisson(p: np.ndarray, unit_normals: np.ndarray, s: MeshingSettings,
                      threads: int) -> trimesh.Trimesh:
    """pymeshlab's screened Poisson on oriented points; density in the vertex attributes."""
    import pymeshlab

    depth, scale = poisson_octree(p, s)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=p, v_normals_matrix=unit_normals))
    ms.generate_surface_reconstruction_screened_poisson(
        depth=depth, scale=scale,
        samplespernode=float(s.poisson_samples_per_node),
        pointweight=float(s.poisson_point_weight), preclean=False, threads=int(threads))
    out = ms.current_mesh()
    vertices = np.asarray(out.vertex_matrix(), dtype=np.float64)
    faces = np.asarray(out.face_matrix(), dtype=np.int64)
    density = (np.asarray(out.vertex_scalar_array(), dtype=np.float64)
               if out.has_vertex_scalar() else np.zeros(len(vertices)))
    if len(faces) == 0:
        raise ValueError("Poisson reconstruction produced an empty mesh")
    return trimesh.Trimesh(vertices=vertices, faces=faces,
                           vertex_attributes={"density": density}, process=False)


def poisson_reconstruct(
    points: np.ndarray,
    normals: np.ndarray,
    settings: MeshingSettings | None = None,
    *,
    threads: int = 1,
) -> trimesh.Trimesh:
    """Screened Poisson surface reconstruction (Kazhdan & Hoppe 2013) via pymeshlab, trimmed.

    Parameters
    ----------
    points : (n, 3) float, metres, n >= 10
    normals : (n, 3) float, outward (towards the observing camera) normals
    settings : MeshingSettings
        Octree depth, scale, samples per node, screening weight, and the trimming of
        :func:`trim_surface` (``trim="none"`` keeps the closed surface).
    threads : int, Poisson solver threads

    Returns
    -------
    trimesh.Trimesh
        Reconstruction in the points' frame; ``vertex_attributes["density"]`` holds the
        Poisson density and ``metadata["poisson"]`` the parameters used.
    """
    s = settings or MeshingSettings()
    p = as_points(points, "points")
    n = as_points(normals, "normals")
    if p.shape != n.shape:
        raise invalid("normals", f"shape {n.shape} differs from the points' {p.shape}")
    if len(p) < 10:
        raise invalid("points", f"must hold at least 10 points for Poisson, got {len(p)}")
    norm = np.linalg.norm(n, axis=1)
    if np.any(norm < 1e-9):
        raise invalid("normals", "contains zero vectors")
    mesh = trim_surface(_screened_poisson(p, n / norm[:, None], s, threads), p, s)
    depth, scale = poisson_octree(p, s)
    mesh.metadata["poisson"] = {
        "depth": depth, "scale": scale, "cell_size": scale * float(np.ptp(p, axis=0).max())
        / 2 ** depth,
        "samples_per_node": float(s.poisson_samples_per_node),
        "point_weight": float(s.poisson_point_weight), "trim": s.trim,
    }
    return mesh


def mesh_surface(points: np.ndarray, normals: np.ndarray,
                 settings: MeshingSettings | None = None) -> tuple[trimesh.Trimesh,
                                                                   trimesh.Trimesh]:
    """The closed Poisson surface of fused points and the same surface trimmed.

    Returns
    -------
    closed, trimmed : trimesh.Trimesh, in the points' frame
    """
    s = settings or MeshingSettings()
    closed = poisson_reconstruct(points, normals, dataclasses.replace(s, trim="none"))
    return closed, trim_surface(closed, points, s)
