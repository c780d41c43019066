"""Object points from one RGB-D frame, as the paper's PCL steps (Section IV-A).

1. RANSAC fit of the table plane (:func:`fit_plane_ransac`),
2. keep the points standing above it,
3. Euclidean clustering with a KD-tree (:func:`euclidean_clusters`),
4. the object is the cluster resting on the table nearest the work area
   (:func:`segment_object`).

During transport, :func:`object_points_in_hand` keeps the points of a frame that lie in a box
around the (believed) gripper. No simulator mask is used. (Robot pixels may be dropped
beforehand with the frame's ``robot_mask``; that stands in for the paper's DART arm tracker.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from recon.settings import check_non_negative, check_positive
from recon.spatial import transform_points
from recon.validation import as_array, as_points, invalid

__all__ = [
    "PerceptionSettings",
    "Plane",
    "Segmentation",
    "euclidean_clusters",
    "fit_plane_ransac",
    "depth_edges",
    "gripper_box_window",
    "object_pixels_in_hand",
    "object_points_in_hand",
    "table_cut",
    "segment_object",
    "away_from_gripper",
]


@dataclass(frozen=True)
class PerceptionSettings:
    """Segmentation of the first view and point selection in hand (config ``[perception]``).

    Attributes
    ----------
    plane_threshold : float, metres
        RANSAC inlier distance of the table plane.
    min_height, max_height : float, metres
        Points kept above the plane (``min_height`` None = ``plane_threshold``).
    cluster_tolerance : float, metres
        Euclidean clustering tolerance.
    min_cluster_size : int
        Smallest accepted object cluster, points.
    support_tolerance : float, metres
        A candidate cluster must come within this height of the table (it rests on it). 3 cm:
        the structured-light sensor loses a sphere's lower limb to grazing-angle dropouts, and
        the baseball's lowest measured point then sits 2-3 cm up (realistic seeds 1 and 4).
    merge_distance : float, metres
        Smaller supported clusters within this distance of the chosen one are merged into it
        (surfaces seen at grazing angles break into sparse fragments).
    table_margin : float, metres
        In hand: points closer than this to the table top (or below it) are dropped; more
        where the frame's table is noisier (``table_noise_k``).
    table_noise_k, table_band : float, -, metres
        In hand: the table cut is at least ``table_noise_k`` times the measured spread (half
        the 16-84 % range) above the median of the frame's points within ``table_band`` of the table
        plane and inside the gripper box. A small object is carried with the table inside
        the box; the structured-light sensor's table there is ~+-4 mm thick (disparity steps
        at 1.3 m), and its tail above a fixed 6 mm cut was 10-30 % of a peach's model
        (0 disables).
    gripper_box_half_extents, gripper_box_centre : (3,) float, metres, gripper frame
        In hand: the box around the gripper that keeps object points (the object hangs beyond
        the jaw tips, +z).
    robot_mask_dilation : int
        Pixels dilated around the robot mask before dropping them (mask edges are mixed).
    max_object_extent : float, metres
        A segmented object whose bounding-box diagonal is longer is a typed failure of the
        segmentation (merged with its surroundings), not a GPIS over a metre-sized cloud
        (which took over 10 minutes at error scale 4). The paper's and the generalisation
        set's objects span 0.08-0.35 m.
    first_view_noise_k : float
        When the cluster found is longer than ``max_object_extent`` because the measured table
        is thicker than ``plane_threshold`` (a noisy sensor: at twice the realistic sensor
        noise every first view's table tail above 5 mm formed a 1.6 m cluster), the height
        threshold rises to this many robust standard deviations of the table's measured
        heights above their median (:func:`table_cut`'s rule) and the object is segmented
        again; a cluster still too long is then the failure (0 disables the retry).
    edge_jump : float
        In the in-hand frames, pixels whose depth differs from one of their 8 neighbours' by
        more than this share of their own depth are dropped before anything else
        (:func:`depth_edges`): the flying pixels a structured-light sensor produces between a
        silhouette and the background (0 disables). Not in the first view: there the object's
        rim against the table is such an edge, and the segmentation needs it.
    """

    plane_threshold: float = 0.005
    min_height: float | None = None
    max_height: float = 0.45
    cluster_tolerance: float = 0.01
    min_cluster_size: int = 50
    support_tolerance: float = 0.03
    merge_distance: float = 0.03
    table_margin: float = 0.006
    table_noise_k: float = 6.0
    table_band: float = 0.03
    gripper_box_half_extents: tuple[float, float, float] = (0.16, 0.16, 0.20)
    gripper_box_centre: tuple[float, float, float] = (0.0, 0.0, 0.08)
    robot_mask_dilation: int = 2
    max_object_extent: float = 0.5
    first_view_noise_k: float = 3.0
    edge_jump: float = 0.02

    def __post_init__(self) -> None:
        check_positive(self, "plane_threshold", "max_height", "cluster_tolerance",
                       "min_cluster_size", "max_object_extent")
        check_non_negative(self, "support_tolerance", "merge_distance", "robot_mask_dilation",
                           "edge_jump", "table_noise_k", "table_band", "first_view_noise_k")


@dataclass
class Plane:
    """Plane ``normal . x + offset = 0`` (unit ``normal``; metres).

    Attributes
    ----------
    normal : (3,) float64, unit length
    offset : float, metres
    inliers : (n,) bool, inlier mask over the fitted points (may be empty)
    """

    normal: np.ndarray
    offset: float
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distances (n,) in metres of points (n, 3) (positive on the normal's side)."""
        return as_points(points, "points") @ self.normal + self.offset


def _plane_from_points(pts: np.ndarray) -> tuple[np.ndarray, float]:
    centroid = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - centroid, full_matrices=False)
    normal = vt[-1]
    return normal, float(-normal @ centroid)


def fit_plane_ransac(
    points: np.ndarray,
    distance_threshold: float = 0.005,
    iterations: int = 300,
    seed: int = 0,
    normal_hint: np.ndarray | None = None,
    max_angle_deg: float = 15.0,
    score_samples: int = 20000,
) -> Plane:
    """Fit the dominant plane by RANSAC, refined by least squares on its inliers.

    Parameters
    ----------
    points : (n, 3) float64, metres, n >= 3
    distance_threshold : float, metres
        Inlier distance.
    iterations : int
        Random 3-point hypotheses.
    seed : int
    normal_hint : (3,) float64 or None
        If given, hypotheses whose normal is more than ``max_angle_deg`` from it are rejected
        (PCL's perpendicular-plane model) and the returned normal points along it.
    max_angle_deg : float
    score_samples : int
        Hypotheses are scored on at most this many random points (all points for the final
        inlier set).

    Returns
    -------
    Plane
        With ``inliers`` over all ``points``.
    """
    points = as_points(points, "points", min_count=3)
    if not (np.isfinite(distance_threshold) and distance_threshold > 0):
        raise ValueError(f"distance_threshold must be positive, got {distance_threshold}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    rng = np.random.default_rng(seed)
    hint = None
    if normal_hint is not None:
        hint = np.asarray(normal_hint, dtype=np.float64)
        if hint.shape != (3,) or not np.all(np.isfinite(hint)) or np.linalg.norm(hint) == 0:
            raise ValueError("normal_hint must be a finite non-zero (3,) vector")
        hint = hint / np.linalg.norm(hint)
    n = len(points)
    score_pts = points if n <= score_samples else points[rng.choice(n, score_samples, False)]
    tri = points[rng.integers(0, n, size=(iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    normals[ok] /= norms[ok, None]
    if hint is not None:
        ok &= np.abs(normals @ hint) >= np.cos(np.radians(max_angle_deg))
    if not np.any(ok):
        raise ValueError("fit_plane_ransac found no valid plane hypothesis in points")
    normals, tri = normals[ok], tri[ok]
    offsets = -np.einsum("ij,ij->i", normals, tri[:, 0])
    best, best_count = 0, -1
    for start in range(0, len(normals), 64):
        dist = np.abs(score_pts @ normals[start : start + 64].T + offsets[start : start + 64])
        counts = (dist <= distance_threshold).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best, best_count = start + k, int(counts[k])
    normal, offset = normals[best], float(offsets[best])
    inliers = np.abs(points @ normal + offset) <= distance_threshold
    for _ in range(2):  # least-squares refinement on the inliers
        if inliers.sum() < 3:
            break
        normal, offset = _plane_from_points(points[inliers])
        inliers = np.abs(points @ normal + offset) <= distance_threshold
    if hint is not None and normal @ hint < 0:
        normal, offset = -normal, -offset
    return Plane(normal=normal, offset=offset, inliers=inliers)


def euclidean_clusters(
    points: np.ndarray,
    tolerance: float = 0.01,
    min_size: int = 30,
    max_size: int | None = None,
) -> list[np.ndarray]:
    """Euclidean cluster extraction (PCL's ``EuclideanClusterExtraction``) on a KD-tree.

    Two points belong to one cluster when a chain of points with gaps <= ``tolerance``
    connects them.

    Parameters
    ----------
    points : (n, 3) float64, metres
    tolerance : float, metres
    min_size, max_size : int
        Clusters outside ``[min_size, max_size]`` points are dropped.

    Returns
    -------
    list of (k,) int64 index arrays into ``points``, largest cluster first.
    """
    points = as_points(points, "points")
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be positive, got {tolerance}")
    n = len(points)
    if n == 0:
        return []
    pairs = cKDTree(points).query_pairs(tolerance, output_type="ndarray")
    graph = coo_matrix(
        (np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n)
    )
    count, labels = connected_components(graph, directed=False)
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(count + 1))
    clusters = [order[bounds[i] : bounds[i + 1]] for i in range(count)]
    hi = n if max_size is None else int(max_size)
    clusters = [c for c in clusters if int(min_size) <= len(c) <= hi]
    clusters.sort(key=len, reverse=True)
    return clusters


@dataclass
class Segmentation:
    """Result of :func:`segment_object`.

    Attributes
    ----------
    object_points : (k, 3) float64, metres, world frame (the training set S_t)
    object_indices : (k,) int64, indices into the input points
    table_plane : Plane (normal pointing up)
    clusters : list of (m,) int64 index arrays into the input points (all candidate clusters)
    """

    object_points: np.ndarray
    object_indices: np.ndarray
    table_plane: Plane
    clusters: list[np.ndarray]


def _inside_table_prism(points: np.ndarray, plane: Plane, above: np.ndarray,
                        seed: int) -> np.ndarray:
    """``above`` restricted to points over the table's convex hull (PCL's
    ExtractPolygonalPrismData), which drops e.g. the robot's body behind the table edge."""
    u = np.cross(plane.normal, [1.0, 0.0, 0.0])
    if np.linalg.norm(u) < 0.1:
        u = np.cross(plane.normal, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(plane.normal, u)
    flat = np.column_stack([points @ u, points @ v])
    table_2d = flat[plane.inliers]
    if len(table_2d) > 4000:  # the table is the largest connected patch of inliers
        rng = np.random.default_rng(seed)
        table_2d = table_2d[rng.choice(len(table_2d), 4000, replace=False)]
    if len(table_2d) >= 3:
        patches = euclidean_clusters(
            np.column_stack([table_2d, np.zeros(len(table_2d))]), 0.05, min_size=1
        )
        table_2d = table_2d[patches[0]]
    if len(table_2d) >= 3:
        from scipy.spatial import ConvexHull, Delaunay, QhullError

        try:
            hull = ConvexHull(table_2d)
            tri = Delaunay(table_2d[hull.vertices])
        except QhullError:  # the table's inliers are collinear: no area to stand on
            return above
        idx = np.nonzero(above)[0]
        above[idx] = tri.find_simplex(flat[idx]) >= 0
    return above


def _pick_cluster(points: np.ndarray, supported: list[np.ndarray],
                  work_area_centre: np.ndarray | None, merge_distance: float) -> np.ndarray:
    """The supported cluster nearest ``work_area_centre`` (default: the largest), with the
    smaller supported clusters within ``merge_distance`` of it merged in."""
    if work_area_centre is None:
        k = 0  # clusters are sorted by size: the largest supported one
    else:
        centre = as_array(work_area_centre, "work_area_centre", (3,))
        k = int(np.argmin([np.linalg.norm(points[c].mean(axis=0) - centre) for c in supported]))
    chosen = [supported[k]]
    tree = cKDTree(points[supported[k]])
    for j, c in enumerate(supported):
        if j != k and np.min(tree.query(points[c], k=1)[0]) <= merge_distance:
            chosen.append(c)
    return np.sort(np.concatenate(chosen))


def segment_object(
    points_in_world: np.ndarray,
    settings: PerceptionSettings | None = None,
    *,
    work_area_centre: np.ndarray | None = None,
    up: npt.ArrayLike = (0.0, 0.0, 1.0),
    seed: int = 0,
) -> Segmentation:
    """Segment the single object resting on the table from a world-frame point cloud.

    Parameters
    ----------
    points_in_world : (n, 3) float64, metres
    settings : PerceptionSettings, optional
        RANSAC threshold, height band, clustering tolerance and size, support and merge
        distances (defaults: the paper's PCL values).
    work_area_centre : (3,) float64 or None, metres
        The object is the supported cluster whose centroid is nearest this point (default:
        the largest supported cluster, as there is one object on the table).
    up : (3,) float64
        Approximate table normal (world up).
    seed : int
        RANSAC seed.

    Returns
    -------
    Segmentation

    Raises
    ------
    ValueError
        On bad input or when no object cluster is found.
    """
    s = settings or PerceptionSettings()
    points = as_points(points_in_world, "points_in_world", min_count=3)
    plane = fit_plane_ransac(points, s.plane_threshold, seed=seed,
                             normal_hint=np.asarray(up, float))
    height = plane.signed_distance(points)
    lo = s.plane_threshold if s.min_height is None else float(s.min_height)
    chosen, clusters = _object_cluster(points, plane, height, lo, s, work_area_centre, seed)
    if (s.first_view_noise_k > 0
            and np.linalg.norm(np.ptp(points[chosen], axis=0)) > s.max_object_extent):
        # the table's noise tail above `lo` is one table-sized cluster: cut at its measured
        # noise instead (the object still has to rest on the table, within the new cut)
        noisy = max(lo, table_cut(height, PerceptionSettings(
            table_margin=lo, table_noise_k=s.first_view_noise_k, table_band=s.table_band)))
        chosen, clusters = _object_cluster(points, plane, height, noisy, s, work_area_centre,
                                           seed, support=s.support_tolerance + noisy - lo)
    return Segmentation(points[chosen], chosen, plane, clusters)


def _object_cluster(points: np.ndarray, plane: Plane, height: np.ndarray, lo: float,
                    s: PerceptionSettings, work_area_centre: np.ndarray | None, seed: int,
                    support: float | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """The object's cluster among the points between ``lo`` and ``max_height`` above the
    plane that rest on it (lowest point within ``support``, default ``support_tolerance``),
    and all the clusters."""
    above = _inside_table_prism(points, plane, (height > lo) & (height < s.max_height), seed)
    above = np.nonzero(above)[0]
    clusters = [above[c] for c in euclidean_clusters(points[above], s.cluster_tolerance,
                                                      s.min_cluster_size)]
    reach = s.support_tolerance if support is None else support
    supported = [c for c in clusters if height[c].min() <= reach]
    if not supported:
        raise ValueError("segment_object found no cluster resting on the table plane")
    return _pick_cluster(points, supported, work_area_centre, s.merge_distance), clusters


def object_points_in_hand(
    points_in_world: np.ndarray,
    table: Any | None,
    gripper_from_world: np.ndarray,
    settings: PerceptionSettings | None = None,
) -> np.ndarray:
    """The points of a frame that belong to the object held in the gripper, gripper frame.

    Keeps points more than ``table_margin`` above the table and inside the box
    ``gripper_box_centre +- gripper_box_half_extents`` of the gripper frame.

    Parameters
    ----------
    points_in_world : (n, 3) float64, metres (robot pixels already removed)
    table : object with ``signed_distance((n, 3)) -> (n,)`` (the believed table box), or None
        for points that are already segmented (no table test)
    gripper_from_world : (4, 4) float64, the believed gripper pose, inverted

    Returns
    -------
    points_in_gripper : (k, 3) float64, metres
    """
    s = settings or PerceptionSettings()
    pts = as_points(points_in_world, "points_in_world")
    in_gripper = transform_points(gripper_from_world, pts)
    return in_gripper[_in_hand(pts, in_gripper, table, s)]


def _in_hand(points_in_world: np.ndarray, points_in_gripper: np.ndarray, table: Any | None,
             s: PerceptionSettings) -> np.ndarray:
    """(n,) bool: inside the gripper box and above the frame's table cut
    (:func:`table_cut`)."""
    offset = np.abs(points_in_gripper - np.asarray(s.gripper_box_centre))
    ok = np.all(offset <= np.asarray(s.gripper_box_half_extents), axis=1)
    if table is not None and ok.any():
        height = np.asarray(table.signed_distance(points_in_world[ok]))
        ok[np.flatnonzero(ok)] = height > table_cut(height, s)
    return ok


def table_cut(height: np.ndarray, settings: PerceptionSettings | None = None) -> float:
    """Height (m) above the table plane below which a frame's in-hand points are table:
    ``table_margin``, or ``table_noise_k`` robust standard deviations (half the 16-84 %
    interquantile range) above the median of the points within ``table_band`` of the plane
    when that is higher (at least 50 of them).

    Parameters
    ----------
    height : (n,) float64, metres: signed distances of the frame's points in the gripper box
        to the believed table plane (positive above)
    """
    s = settings or PerceptionSettings()
    h = as_array(height, "height", (None,))
    band = h[np.abs(h) < s.table_band]
    if s.table_noise_k == 0 or len(band) < 50:
        return float(s.table_margin)
    low, centre, high = np.percentile(band, [15.865, 50.0, 84.135])
    spread = float(high - low) / 2.0  # one sigma for Gaussian noise, robust to the object
    return max(float(s.table_margin), float(centre) + s.table_noise_k * spread)


def away_from_gripper(points_in_gripper: np.ndarray, gripper_mesh: Any,
                      margin: float) -> np.ndarray:
    """(n,) bool: the points farther than ``margin`` from the gripper's own model.

    The robot self-filter renders the robot at the believed camera pose; with a calibration
    error of ~1 cm a sliver of each finger survives it in every frame. The object is rigid
    in the hand, so in the object (gripper) frame those slivers pile up next to the believed
    fingers, and this test removes them from the fused model. ``margin`` must cover the
    calibration error; object surface within it of the fingers is lost with them.

    Parameters
    ----------
    points_in_gripper : (n, 3) float64, metres, gripper frame
    gripper_mesh : trimesh.Trimesh in the gripper frame (``Kinematics.gripper_mesh``)
    margin : float >= 0, metres; 0 keeps every point
    """
    from recon.raycast import Mesh

    pts = as_points(points_in_gripper, "points_in_gripper")
    if not (np.isfinite(margin) and margin >= 0):
        raise invalid("margin", f"must be a finite number >= 0, got {margin!r}")
    if margin == 0 or len(pts) == 0:
        return np.ones(len(pts), dtype=bool)
    return np.asarray(Mesh.from_trimesh(gripper_mesh).distance(pts) > margin)


def depth_edges(depth: np.ndarray, jump: float) -> np.ndarray:
    """(H, W) bool: valid pixels at a depth discontinuity, to be dropped.

    A pixel is marked when the depth of one of its 8 valid neighbours differs from its own by
    more than ``jump * depth``: the "veil" or "shadow" points of range sensors (PCL's
    ``ShadowPoints`` filter does the same with normals). Flying pixels lie between the
    foreground and the background, so they differ from both; the object's own one-pixel rim
    goes too. Invalid pixels (0, NaN, inf) are never neighbours.

    Parameters
    ----------
    depth : (H, W) float, metres
    jump : float >= 0, relative; 0 marks nothing
    """
    from scipy.ndimage import maximum_filter, minimum_filter

    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise invalid("depth", f"must be a 2-D image, got shape {d.shape}")
    if not (np.isfinite(jump) and jump >= 0):
        raise invalid("jump", f"must be a finite number >= 0, got {jump}")
    valid = np.isfinite(d) & (d > 0)
    if jump == 0 or not valid.any():
        return np.zeros(d.shape, dtype=bool)
    high = maximum_filter(np.where(valid, d, -np.inf), size=3, mode="constant", cval=-np.inf)
    low = minimum_filter(np.where(valid, d, np.inf), size=3, mode="constant", cval=np.inf)
    z = np.where(valid, d, 0.0)
    with np.errstate(invalid="ignore"):
        return valid & (((high - z) > jump * z) | ((z - low) > jump * z))


def gripper_box_window(intrinsics: Any, camera_from_gripper: np.ndarray, shape: tuple[int, ...],
                       settings: PerceptionSettings | None = None) -> tuple[slice, slice]:
    """The smallest window of pixels ``(rows, cols)`` holding the projection of the in-hand
    box (``gripper_box_centre +- gripper_box_half_extents``): every pixel whose point can be
    in the box lies inside, since a box in front of the camera projects into the convex hull
    of its projected corners. The whole image if a corner is not in front of the camera.

    Parameters
    ----------
    intrinsics : object with fx, fy, cx, cy
    camera_from_gripper : (4, 4) float64, the believed gripper pose in the camera frame
    shape : (H, W) of the image
    """
    from itertools import product

    from recon.spatial import intrinsics_tuple

    s = settings or PerceptionSettings()
    h, w = int(shape[0]), int(shape[1])
    corners = np.asarray(s.gripper_box_centre) + np.array(list(product((-1, 1), repeat=3))) \
        * np.asarray(s.gripper_box_half_extents)
    c = transform_points(as_array(camera_from_gripper, "camera_from_gripper", (4, 4)), corners)
    if not (np.all(np.isfinite(c)) and np.all(c[:, 2] > 1e-6)):
        return slice(0, h), slice(0, w)
    fx, fy, cx, cy = intrinsics_tuple(intrinsics)
    u, v = fx * c[:, 0] / c[:, 2] + cx, fy * c[:, 1] / c[:, 2] + cy
    # pixel (row, col) back-projects through (u, v) = (col, row): one pixel of slack for rounding
    c0, c1 = int(np.clip(np.floor(u.min()) - 1, 0, w)), int(np.clip(np.ceil(u.max()) + 2, 0, w))
    r0, r1 = int(np.clip(np.floor(v.min()) - 1, 0, h)), int(np.clip(np.ceil(v.max()) + 2, 0, h))
    return slice(r0, r1), slice(c0, c1)


def object_pixels_in_hand(
    depth: np.ndarray,
    intrinsics: Any,
    keep: np.ndarray,
    world_from_camera: np.ndarray,
    table: Any,
    gripper_from_world: np.ndarray,
    settings: PerceptionSettings | None = None,
) -> np.ndarray:
    """(H, W) bool: the pixels whose points :func:`object_points_in_hand` keeps.

    Parameters
    ----------
    depth : (H, W) float64, metres (inf / NaN / <= 0 invalid)
    intrinsics : object with fx, fy, cx, cy
    keep : (H, W) bool, pixels allowed at all (e.g. not the robot)
    world_from_camera, gripper_from_world : (4, 4) float64, believed poses
    table : the believed table box, or None
    """
    from recon.spatial import backproject

    s = settings or PerceptionSettings()
    # only the pixels that can see the box are back-projected (the same mask, ~6x cheaper)
    window = gripper_box_window(intrinsics, np.linalg.inv(np.asarray(world_from_camera))
                                @ np.linalg.inv(np.asarray(gripper_from_world)),
                                np.shape(depth), s)
    valid = np.zeros(np.shape(depth), dtype=bool)
    valid[window] = (np.isfinite(depth[window]) & (depth[window] > 0)
                     & np.asarray(keep, dtype=bool)[window])
    rows, cols = np.nonzero(valid)
    points = transform_points(world_from_camera, backproject(depth, intrinsics, valid))
    ok = _in_hand(points, transform_points(gripper_from_world, points), table, s)
    mask = np.zeros(np.shape(depth), dtype=bool)
    mask[rows[ok], cols[ok]] = True
    return mask
