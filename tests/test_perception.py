"""Tests of recon.perception: RANSAC table plane, KD-tree Euclidean clusters, object segmentation.

Ground truth comes from the simulator (table geometry, segmentation mask) and scikit-learn's
DBSCAN (single-linkage clusters), never from the code under test.
"""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.cluster import DBSCAN

from recon.perception import (
    PerceptionSettings,
    Plane,
    away_from_gripper,
    euclidean_clusters,
    fit_plane_ransac,
    object_points_in_hand,
    segment_object,
    table_cut,
)
from recon.sim import PAPER_OBJECTS, Workcell, depth_to_points, transform_points
from recon.sim.camera import valid_depth_mask


@pytest.fixture(scope="module")
def wc():
    cell = Workcell("003_cracker_box", seed=0)
    yield cell
    cell.close()


def _cloud(frame):
    pts = transform_points(frame.world_from_camera, depth_to_points(frame.depth, frame.intrinsics))
    labels = frame.object_mask_true[valid_depth_mask(frame.depth, frame.intrinsics)]
    return pts, labels


def _plane_errors(plane: Plane, top_z: float) -> tuple[float, float]:
    angle = np.degrees(np.arccos(np.clip(plane.normal[2], -1.0, 1.0)))
    height = -plane.offset / plane.normal[2]
    return float(angle), float(abs(height - top_z))


def test_ransac_synthetic_plane_with_outliers():
    rng = np.random.default_rng(0)
    normal = np.array([0.1, -0.2, 1.0])
    normal /= np.linalg.norm(normal)
    base = rng.uniform(-1, 1, (3000, 3))
    on_plane = base - (base @ normal - 0.3)[:, None] * normal  # n.x = 0.3
    on_plane += rng.normal(scale=0.001, size=on_plane.shape)
    outliers = rng.uniform(-1, 1, (1500, 3))
    pts = np.vstack([on_plane, outliers])
    plane = fit_plane_ransac(pts, distance_threshold=0.004, seed=1, normal_hint=(0, 0, 1))
    assert np.degrees(np.arccos(plane.normal @ normal)) < 0.2
    assert plane.offset == pytest.approx(-0.3, abs=1e-3)
    assert plane.inliers[:3000].mean() > 0.99
    assert plane.inliers[3000:].mean() < 0.02
    np.testing.assert_allclose(plane.signed_distance(on_plane[:10]), 0.0, atol=0.005)


@pytest.mark.parametrize("noise", [False, True])
def test_ransac_recovers_table_plane(wc, noise):
    wc.depth_noise = noise
    try:
        wc.reset_object("021_bleach_cleanser", seed=4)
        pts, _ = _cloud(wc.capture())
    finally:
        wc.depth_noise = False
    plane = fit_plane_ransac(
        pts, distance_threshold=0.01 if noise else 0.005, normal_hint=(0, 0, 1)
    )
    angle, offset = _plane_errors(plane, wc.table.top_z)
    assert angle < 1.0
    assert offset < 0.005
    assert plane.normal[2] > 0


def test_euclidean_clusters_match_dbscan_single_linkage():
    rng = np.random.default_rng(2)
    centres = rng.uniform(-0.5, 0.5, (6, 3))
    pts = np.vstack([c + rng.normal(scale=0.01, size=(200, 3)) for c in centres])
    pts = np.vstack([pts, rng.uniform(-0.6, 0.6, (100, 3))])
    tol = 0.012
    clusters = euclidean_clusters(pts, tolerance=tol, min_size=1)
    labels = DBSCAN(eps=tol, min_samples=1).fit_predict(pts)
    ours = {frozenset(c.tolist()) for c in clusters}
    ref = {frozenset(np.nonzero(labels == k)[0].tolist()) for k in np.unique(labels)}
    assert ours == ref
    assert [len(c) for c in clusters] == sorted((len(c) for c in clusters), reverse=True)
    big = euclidean_clusters(pts, tolerance=tol, min_size=50)
    assert all(len(c) >= 50 for c in big) and len(big) >= 1
    assert euclidean_clusters(np.zeros((0, 3))) == []


@pytest.mark.parametrize("name", PAPER_OBJECTS)
def test_segmentation_precision_recall_against_sim_mask(wc, name):
    wc.reset_object(name, seed=5)
    pts, labels = _cloud(wc.capture())
    seg = segment_object(pts)
    pred = np.zeros(len(pts), dtype=bool)
    pred[seg.object_indices] = True
    tp = np.sum(pred & labels)
    precision, recall = tp / pred.sum(), tp / labels.sum()
    assert precision >= 0.95, precision
    assert recall >= 0.95, recall
    np.testing.assert_array_equal(seg.object_points, pts[seg.object_indices])
    angle, offset = _plane_errors(seg.table_plane, wc.table.top_z)
    assert angle < 1.0 and offset < 0.005


@pytest.mark.parametrize("name", ["007_tuna_fish_can", "003_cracker_box"])
def test_segmentation_with_kinect_noise(wc, name):
    wc.depth_noise = True
    try:
        wc.reset_object(name, seed=7)
        pts, labels = _cloud(wc.capture())
    finally:
        wc.depth_noise = False
    seg = segment_object(pts, PerceptionSettings(plane_threshold=0.005))
    pred = np.zeros(len(pts), dtype=bool)
    pred[seg.object_indices] = True
    tp = np.sum(pred & labels)
    assert tp / pred.sum() >= 0.95
    assert tp / labels.sum() >= 0.95


def test_segmentation_skips_the_hovering_arm(wc):
    """The arm above the table is a cluster too, but it does not rest on the table."""
    wc.reset_object("007_tuna_fish_can", seed=6)
    frame = wc.capture()
    pts, labels = _cloud(frame)
    robot = frame.robot_mask[valid_depth_mask(frame.depth, frame.intrinsics)]
    seg = segment_object(pts, work_area_centre=frame.world_from_gripper[:3, 3])
    assert not robot[seg.object_indices].any()
    assert labels[seg.object_indices].mean() > 0.95


def test_bad_input_raises_value_error_naming_argument():
    with pytest.raises(ValueError, match="points"):
        fit_plane_ransac(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="points"):
        fit_plane_ransac(np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match="distance_threshold"):
        fit_plane_ransac(np.random.default_rng(0).random((10, 3)), distance_threshold=-1)
    with pytest.raises(ValueError, match="tolerance"):
        euclidean_clusters(np.zeros((5, 3)), tolerance=0)
    with pytest.raises(ValueError, match="points_in_world"):
        segment_object(np.zeros((5, 2)))
    flat = np.column_stack([np.random.default_rng(1).random((500, 2)), np.zeros(500)])
    with pytest.raises(ValueError, match="no cluster"):
        segment_object(flat)


def test_depth_edges_mark_a_step_and_its_flying_pixel_not_a_slanted_plane():
    from recon.perception import depth_edges

    step = np.full((20, 20), 1.5)
    step[:, :10] = 1.0
    step[5, 10] = 1.25  # a flying pixel between foreground and background
    edges = depth_edges(step, 0.02)
    assert edges[5, 10] and edges[5, 9]  # the flying pixel and the rim next to it
    assert edges[:, 9].all() and edges[:, 10].all()  # both sides of the step
    assert not edges[:, :8].any() and not edges[:, 12:].any()
    # a plane at 80 degrees incidence: 1.1 % per pixel at 1 m (2 mm pixels) is no edge
    slanted = 1.0 + 0.011 * np.arange(20)[None, :].repeat(20, axis=0)
    assert not depth_edges(slanted, 0.02).any()
    holes = np.where(np.arange(20)[None, :] % 3 == 0, np.inf, 1.0).repeat(20, axis=0)
    assert not depth_edges(holes, 0.02).any()  # invalid pixels are never neighbours
    assert not depth_edges(step, 0.0).any()  # 0 disables
    with pytest.raises(ValueError, match="depth"):
        depth_edges(np.ones(5), 0.02)
    with pytest.raises(ValueError, match="jump"):
        depth_edges(step, float("nan"))


def test_depth_edges_remove_the_structured_light_sensors_flying_pixels():
    """The Kinect-v1 model with every discontinuity pixel flying: the filter finds them."""
    import trimesh

    from recon.perception import depth_edges
    from recon.raycast import Camera
    from recon.sensor import STATUS, Scene, SensorModel

    scene = Scene([trimesh.creation.box((2.0, 2.0, 0.01)), trimesh.creation.box((0.2, 0.2, 0.2))])
    cam = Camera(fx=580.0, fy=580.0, cx=159.5, cy=119.5, width=320, height=240, near=0.3)
    wall, box = np.eye(4), np.eye(4)
    wall[2, 3], box[2, 3] = 1.5, 1.0
    frame = SensorModel("kinect-v1", seed=3, edge_invalid=0.0, edge_mixed=1.0).capture(
        scene, cam, np.eye(4), np.stack([wall, box]))
    mixed = frame.status == STATUS["mixed"]
    assert mixed.sum() > 50  # the box's silhouette
    edges = depth_edges(frame.depth, 0.02)
    assert edges[mixed].mean() > 0.95
    plain = frame.valid & ~mixed
    assert edges[plain].mean() < 0.05  # mostly the rims next to them
    # what survives lies on the wall or the box, not between them
    z = frame.depth[frame.valid & ~edges]
    assert np.all((np.abs(z - 1.5) < 0.05) | (np.abs(z - 0.9) < 0.05))


def test_away_from_gripper_matches_trimesh_distance_and_drops_only_near_points():
    """The mask is exactly the points farther than the margin from the gripper model, with
    the distances of trimesh's closest-point query as the independent reference."""
    import trimesh

    from recon.sim.kinematics import BaxterKinematics

    mesh = BaxterKinematics().gripper_mesh(0.02)
    rng = np.random.default_rng(3)
    on, _ = trimesh.sample.sample_surface(mesh, 300, seed=1)
    points = np.vstack([on + rng.normal(0, 0.002, on.shape),
                        rng.uniform(-0.12, 0.12, (700, 3))])
    _, reference, _ = trimesh.proximity.closest_point(mesh, points)
    keep = away_from_gripper(points, mesh, 0.01)
    far_enough = reference > 0.01
    decided = np.abs(reference - 0.01) > 1e-6  # not on the boundary within float error
    np.testing.assert_array_equal(keep[decided], far_enough[decided])
    assert 0 < (~keep).sum() < len(points) and not keep[:300].any()
    assert away_from_gripper(points, mesh, 0.0).all()  # 0 = off
    assert away_from_gripper(np.empty((0, 3)), mesh, 0.01).shape == (0,)


@pytest.mark.parametrize("margin", [-0.001, float("nan"), float("inf")])
def test_away_from_gripper_rejects_a_bad_margin(margin):
    from recon.sim.kinematics import BaxterKinematics

    with pytest.raises(ValueError, match="margin"):
        away_from_gripper(np.zeros((3, 3)), BaxterKinematics().gripper_mesh(), margin)


class _FlatTable:
    """The table top z = 0 (signed distance = height)."""

    def signed_distance(self, points):
        return np.asarray(points)[:, 2]


def test_the_in_hand_table_cut_follows_the_frames_table_noise():
    """A frame with the table inside the gripper box, measured as a structured-light sensor
    does at ~1.3 m (noise 2.5 mm) and the held object 10 cm above it: the noise-aware cut
    drops every table point and keeps the object; the fixed 6 mm cut keeps the table's tail.
    The spread is checked against scipy's interquantile range."""
    from scipy.stats import iqr

    rng = np.random.default_rng(5)
    xy = rng.uniform(-0.15, 0.15, (20000, 2))
    z = rng.normal(0.0, 0.0025, 20000)
    table_pts = np.column_stack([xy, z])
    obj = rng.normal(0, 0.02, (2000, 3)) + [0.0, 0.0, 0.10]
    pts = np.vstack([table_pts, obj])
    s = PerceptionSettings()
    band = z[np.abs(z) < s.table_band]
    expected = np.median(band) + s.table_noise_k * iqr(band, rng=(15.865, 84.135)) / 2
    assert table_cut(z, s) == pytest.approx(max(s.table_margin, expected), rel=1e-9)
    assert 0.013 < table_cut(z, s) < 0.017  # 6 sigma
    gripper_from_world = np.eye(4)
    gripper_from_world[2, 3] = -0.1  # the box (centre z 0.08, +-0.2) spans the table
    kept = object_points_in_hand(pts, _FlatTable(), gripper_from_world, s)
    assert len(kept) == len(obj) - int((obj[:, 2] <= table_cut(z, s)).sum())
    assert (kept[:, 2] + 0.1 > 0.01).all()  # no table point (world height <= 1 cm)
    fixed = PerceptionSettings(table_noise_k=0.0)
    tail = object_points_in_hand(pts, _FlatTable(), gripper_from_world, fixed)
    assert int((tail[:, 2] + 0.1 < 0.02).sum()) > 20  # the 6 mm cut leaves table points
    quiet = np.column_stack([xy, rng.normal(0.0, 0.0005, 20000)])
    assert table_cut(quiet[:, 2], s) == s.table_margin  # a clean table: the fixed margin
    assert table_cut(np.array([0.001, 0.002]), s) == s.table_margin  # too few to measure
    with pytest.raises(ValueError, match="table_noise_k"):
        PerceptionSettings(table_noise_k=-1.0)
    for bad in (np.array([0.001, np.nan] * 40), np.zeros((40, 2))):
        with pytest.raises(ValueError, match="`height`"):
            table_cut(bad, s)


def test_the_box_window_holds_every_pixel_that_sees_the_box_and_the_window_filters_agree():
    """``gripper_box_window``: every point inside the in-hand box, at random poses in front of
    the camera, projects into the window; and the pipeline's usable pixels computed on the
    window alone are exactly the whole image's inside it (random depth with steps, random
    robot masks)."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from recon.perception import PerceptionSettings, gripper_box_window
    from recon.pipeline import _usable_pixels

    rng = np.random.default_rng(7)
    s = PerceptionSettings()
    intr = SimpleNamespace(fx=525.0, fy=525.0, cx=319.5, cy=239.5)
    lo = np.asarray(s.gripper_box_centre) - np.asarray(s.gripper_box_half_extents)
    hi = np.asarray(s.gripper_box_centre) + np.asarray(s.gripper_box_half_extents)
    for _ in range(50):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        pose[:3, 3] = rng.uniform([-0.5, -0.4, 0.8], [0.5, 0.4, 1.6])
        rows, cols = gripper_box_window(intr, pose, (480, 640), s)
        pts = transform_points(pose, rng.uniform(lo, hi, (2000, 3)))
        u = np.rint(intr.fx * pts[:, 0] / pts[:, 2] + intr.cx)
        v = np.rint(intr.fy * pts[:, 1] / pts[:, 2] + intr.cy)
        seen = (u >= 0) & (u < 640) & (v >= 0) & (v < 480)
        assert np.all((u[seen] >= cols.start) & (u[seen] < cols.stop))
        assert np.all((v[seen] >= rows.start) & (v[seen] < rows.stop))
    behind = np.eye(4)
    behind[2, 3] = 0.1  # the box reaches behind the camera: the whole image
    assert gripper_box_window(intr, behind, (480, 640), s) == (slice(0, 480), slice(0, 640))
    for bad in (np.full((4, 4), np.nan), np.eye(3)):  # NaN, wrong shape
        with pytest.raises(ValueError, match="camera_from_gripper"):
            gripper_box_window(intr, bad, (480, 640), s)
    for k in range(20):
        depth = 1.0 + 0.3 * (rng.random((48, 64)) < 0.2) + rng.normal(0, 0.002, (48, 64))
        depth[rng.random((48, 64)) < 0.05] = np.inf
        frame = SimpleNamespace(depth=depth, robot_mask=rng.random((48, 64)) < 0.02)
        r0, c0 = rng.integers(0, 40), rng.integers(0, 56)
        window = (slice(r0, r0 + rng.integers(1, 48 - r0)),
                  slice(c0, c0 + rng.integers(1, 64 - c0)))
        whole = _usable_pixels(frame, s, edges=bool(k % 2))
        part = _usable_pixels(frame, s, edges=bool(k % 2), window=window)
        np.testing.assert_array_equal(part[window], whole[window])
        assert not part.sum() > part[window].sum()


def test_a_table_noisier_than_the_plane_threshold_is_cut_at_its_measured_noise():
    """A first view whose table is measured +-8 mm thick (twice the realistic sensor noise):
    its tail above the 5 mm plane threshold is one table-sized cluster, which the segmentation
    recognises by its size (``max_object_extent``) and replaces by cutting at the table's
    measured noise (``first_view_noise_k`` robust sigmas): the 8 cm box on it comes out, its
    base lost only up to that cut. Without the retry the table-sized cluster is returned."""
    from recon.perception import PerceptionSettings

    rng = np.random.default_rng(5)
    n = 150000
    table = np.column_stack([rng.uniform(0.3, 1.3, n), rng.uniform(-0.6, 0.6, n),
                             rng.normal(0.0, 0.008, n)])
    g = np.stack(np.meshgrid(np.linspace(0.7, 0.78, 40), np.linspace(-0.04, 0.04, 40),
                             np.linspace(0.0, 0.08, 40), indexing="ij"), -1).reshape(-1, 3)
    box = g[(np.abs(g - [0.74, 0.0, 0.04]) > [0.039, 0.039, 0.039]).any(axis=1)]  # its shell
    pts = np.vstack([table, box + rng.normal(0.0, 0.002, box.shape)])
    seg = segment_object(pts, PerceptionSettings(), seed=0)
    extent = np.ptp(seg.object_points, axis=0)
    assert np.all(extent[:2] < 0.11) and 0.03 < extent[2] < 0.09, extent
    assert seg.object_points[:, 2].min() > 0.01  # cut above the table's noise
    raw = segment_object(pts, PerceptionSettings(first_view_noise_k=0.0), seed=0)
    assert np.linalg.norm(np.ptp(raw.object_points, axis=0)) > 0.5
    with pytest.raises(ValueError, match="first_view_noise_k"):
        PerceptionSettings(first_view_noise_k=-1.0)
