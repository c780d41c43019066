"""Tests for recon.reconstruct on synthetic depth images (analytic sphere, ray-cast box)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from sklearn.neighbors import NearestNeighbors

from recon.evaluate import EvaluationSettings, evaluate_reconstruction
from recon.reconstruct import (
    FusionSettings,
    MeshingSettings,
    estimate_normals,
    fuse_clouds,
    fuse_frames,
    icp_point_to_plane,
    most_supported_component,
    orient_normals,
    poisson_reconstruct,
    statistical_outlier_mask,
    trim_surface,
)
from recon.spatial import (
    backproject,
    rotation_from_vector,
    rotation_vector,
    transform_points,
    voxel_downsample,
)

#: ICP on every frame, no gate (the pipeline gates the first view only)
ICP = FusionSettings(voxel_size=0.002, icp=True, icp_gate_distance=np.inf)

K = np.array([[300.0, 0.0, 80.0], [0.0, 300.0, 60.0], [0.0, 0.0, 1.0]])
W, H = 160, 120


def look_at(eye: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
    """object_from_camera of an OpenCV camera at ``eye`` looking at ``target``."""
    target = np.zeros(3) if target is None else target
    z = target - eye
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, y, z])
    pose[:3, 3] = eye
    return pose


def pixel_rays(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True), d


def sphere_depth(pose: np.ndarray, radius: float) -> np.ndarray:
    """Analytic depth (z along the optical axis) of a sphere at the origin; inf = miss."""
    dn, _ = pixel_rays(pose)
    dirs = dn @ pose[:3, :3].T
    o = pose[:3, 3]
    b = dirs @ o
    disc = b * b - (o @ o - radius**2)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    t[disc < 0] = np.inf
    return t * dn[..., 2]


def mesh_depth(pose: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Depth of a trimesh by trimesh's ray casting (independent of our back-projection)."""
    dn, _ = pixel_rays(pose)
    dirs = (dn @ pose[:3, :3].T).reshape(-1, 3)
    origins = np.repeat(pose[:3, 3][None], len(dirs), axis=0)
    locs, ray_idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    depth = np.full(H * W, np.inf)
    depth[ray_idx] = (locs - pose[:3, 3]) @ pose[:3, 2]
    return depth.reshape(H, W)


SIX_EYES = [np.array(e, float) * 0.4 for e in
            [(1, 0, 0.1), (-1, 0, 0.1), (0.1, 1, 0), (0, -1, 0.1), (0.1, 0, 1), (0, 0.1, -1)]]


def test_backproject_reprojects_to_pixels():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 1.0, (H, W))
    depth[5, 7] = 0.0
    depth[9, 11] = np.nan
    mask = np.ones((H, W), bool)
    mask[0] = False
    pts = backproject(depth, K, mask)
    assert len(pts) == H * W - W - 2
    proj = pts @ K.T
    uv = proj[:, :2] / proj[:, 2:]
    v, u = np.nonzero(mask & np.isfinite(depth) & (depth > 0))
    np.testing.assert_allclose(uv, np.column_stack([u, v]), atol=1e-9)
    np.testing.assert_allclose(pts[:, 2], depth[v, u])


def test_rotation_vector_maps_agree_with_scipy_near_zero_and_near_pi():
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-13, 1e-7, 1e-4], rng.uniform(0, np.pi, 28),
                             np.pi - np.array([1e-2, 1e-3, 1e-4, 1e-6, 1e-9, 0.0, 0.0, 0.0])])
    for axis, angle in zip(axes, angles, strict=True):
        omega = axis * angle
        rot = rotation_from_vector(omega)
        assert np.abs(rot - Rotation.from_rotvec(omega).as_matrix()).max() < 1e-12
        back = rotation_vector(rot)
        # at exactly pi, +axis and -axis are the same rotation
        assert np.abs(rotation_from_vector(back) - rot).max() < 1e-9
        assert abs(np.linalg.norm(back) - angle) < 1e-9
        if angle < np.pi - 1e-3:
            assert np.abs(back - omega).max() < 1e-9
        assert np.abs(back - Rotation.from_matrix(rot).as_rotvec()).max() < 1e-6 or (
            angle > np.pi - 1e-6)
    for bad in (np.zeros(2), [0.0, np.nan, 0.0], np.zeros((3, 1))):
        with pytest.raises(ValueError, match="`omega`"):
            rotation_from_vector(bad)
    for bad in (np.eye(2), np.full((3, 3), np.inf), np.zeros(9)):
        with pytest.raises(ValueError, match="`rot`"):
            rotation_vector(bad)


def test_backproject_rejects_bad_input():
    with pytest.raises(ValueError, match="mask"):
        backproject(np.ones((4, 4)), K, np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="intrinsics"):
        backproject(np.ones((4, 4)), np.eye(2))
    with pytest.raises(ValueError, match="depth"):
        backproject(np.ones(4), K)


def test_voxel_downsample_matches_independent_grouping():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.05, 0.05, (3000, 3))
    attr = rng.normal(size=(3000, 2))
    size = 0.01
    down, attr_down = voxel_downsample(pts, size, attr)
    groups: dict[tuple, list[int]] = {}
    for i, key in enumerate(map(tuple, np.floor(pts / size).astype(int))):
        groups.setdefault(key, []).append(i)
    assert len(down) == len(groups)
    expected = {k: (pts[v].mean(0), attr[v].mean(0)) for k, v in groups.items()}
    for p, a in zip(down, attr_down, strict=True):
        key = tuple(np.floor(p / size).astype(int))  # the mean stays inside its voxel
        np.testing.assert_allclose(p, expected[key][0])
        np.testing.assert_allclose(a, expected[key][1])


@pytest.mark.parametrize("spread", [40, 2**40])  # a combined key, and the fallback's span
def test_voxel_keys_group_as_numpys_unique_rows(spread):
    from recon.spatial import _unique_rows

    rng = np.random.default_rng(4)
    keys = rng.integers(-spread, spread, (5000, 3))
    keys[100:200] = keys[:100]  # repeated rows
    rows, inverse, counts = _unique_rows(keys)
    want_rows, want_inverse, want_counts = np.unique(keys, axis=0, return_inverse=True,
                                                     return_counts=True)
    np.testing.assert_array_equal(rows, want_rows)  # sorted the same (lexicographic)
    np.testing.assert_array_equal(inverse, want_inverse.reshape(-1))
    np.testing.assert_array_equal(counts, want_counts)


def test_statistical_outlier_mask_matches_sklearn():
    rng = np.random.default_rng(2)
    pts = np.vstack([rng.normal(0, 0.01, (500, 3)), rng.uniform(0.2, 0.4, (10, 3))])
    mask = statistical_outlier_mask(pts, k=8, std_ratio=1.5)
    dist, _ = NearestNeighbors(n_neighbors=9).fit(pts).kneighbors(pts)
    md = dist[:, 1:].mean(1)
    np.testing.assert_array_equal(mask, md <= md.mean() + 1.5 * md.std())
    assert not mask[500:].any()


def test_normals_of_sphere_are_radial_and_oriented_to_camera():
    pts = trimesh.sample.sample_surface(trimesh.creation.icosphere(4, radius=0.05), 4000,
                                        seed=3)[0]
    normals = estimate_normals(pts, k=15)
    radial = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    assert np.all(np.abs(np.einsum("ij,ij->i", normals, radial)) > 0.98)
    eye = np.array([0.0, 0.0, 0.5])
    oriented = orient_normals(normals, eye - pts)
    assert np.all(np.einsum("ij,ij->i", oriented, eye - pts) >= 0)
    np.testing.assert_allclose(np.abs(oriented), np.abs(normals))


def test_normals_equal_the_smallest_singular_vector_of_scikit_learns_neighbourhoods():
    """PCA normals against an independent route: scikit-learn's k nearest neighbours and the
    SVD of each centred neighbourhood (its last right singular vector), up to sign."""
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(600, 3)) * [0.05, 0.03, 0.004]
    k = 12
    _, idx = NearestNeighbors(n_neighbors=k).fit(pts).kneighbors(pts)
    ref = np.array([np.linalg.svd(pts[i] - pts[i].mean(axis=0))[2][-1] for i in idx])
    dots = np.abs(np.einsum("ij,ij->i", estimate_normals(pts, k), ref))
    assert dots.min() > 1 - 1e-9


def test_icp_recovers_a_known_perturbation():
    box = trimesh.creation.box((0.12, 0.08, 0.05))
    target = trimesh.sample.sample_surface(box, 6000, seed=4)[0]
    normals = estimate_normals(target, 12)
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_rotvec([0.03, -0.04, 0.05]).as_matrix()
    truth[:3, 3] = [0.004, -0.003, 0.002]
    source = transform_points(np.linalg.inv(truth),
                              trimesh.sample.sample_surface(box, 3000, seed=5)[0])
    res = icp_point_to_plane(source, target, normals, max_iterations=40, max_distance=0.02)
    err = np.linalg.inv(truth) @ res.target_from_source
    assert np.linalg.norm(err[:3, 3]) < 5e-4
    assert Rotation.from_matrix(err[:3, :3]).magnitude() < np.deg2rad(0.3)
    assert res.inlier_fraction > 0.95


def test_icp_nearest_cache_equals_a_full_query_per_iteration():
    """The cached correspondences of ICP are those of a fresh KD-tree query at every step,
    for steps large and small and points on either side of the distance bound."""
    from recon.reconstruct import _NearestCache

    rng = np.random.default_rng(3)
    target = rng.uniform(-0.05, 0.05, (3000, 3))
    tree = cKDTree(target)
    points = rng.uniform(-0.07, 0.07, (2000, 3))
    cache = _NearestCache(tree, 0.004)
    for step in (3e-3, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 0.0, 2e-3, 1e-6):
        points = points + rng.normal(0.0, step, points.shape)
        ok, idx = cache.query(points)
        dist, ref = tree.query(points, distance_upper_bound=0.004)
        np.testing.assert_array_equal(ok, np.isfinite(dist))
        np.testing.assert_array_equal(idx[ok], ref[ok])


def test_icp_leaves_exact_poses_alone():
    """With exact poses a correction cannot lower the residual much: none is applied (ICP on
    a box would otherwise slide along its faces)."""
    box = trimesh.creation.box((0.10, 0.07, 0.05))
    angles = np.deg2rad([0, 50, 100, 150])
    poses = np.array([look_at(0.45 * np.array([np.cos(a), np.sin(a), 0.6])) for a in angles])
    fused = fuse_frames([mesh_depth(p, box) for p in poses], K, poses, settings=ICP)
    shifts = [np.linalg.norm(c[:3, 3]) for c in fused.icp_corrections]
    assert max(shifts) < 5e-4


def test_fuse_and_poisson_sphere_from_six_views():
    radius = 0.05
    poses = np.array([look_at(e) for e in SIX_EYES])
    rng = np.random.default_rng(6)
    depths = [sphere_depth(p, radius) + rng.normal(0, 5e-4, (H, W)) for p in poses]
    fused = fuse_frames(depths, K, poses, settings=ICP)
    radial_error = np.abs(np.linalg.norm(fused.points_in_object, axis=1) - radius)
    assert np.median(radial_error) < 1e-3
    outward = np.einsum("ij,ij->i", fused.normals_in_object,
                        fused.points_in_object / np.linalg.norm(fused.points_in_object, axis=1,
                                                                keepdims=True))
    assert np.mean(outward > 0.9) > 0.98
    mesh = poisson_reconstruct(fused.points_in_object, fused.normals_in_object,
                               MeshingSettings(poisson_depth=7, poisson_scale=1.1, trim="none"))
    assert mesh.is_watertight
    metrics = evaluate_reconstruction(mesh, trimesh.creation.icosphere(5, radius=radius),
                                      EvaluationSettings(n_samples=5000))
    assert metrics["hausdorff_mean_mm"] < 2.0
    assert metrics["completeness_5mm"] > 0.99


def test_fuse_frames_with_masks_and_pose_noise_icp_undoes_it():
    """An asymmetric object (box + ball + cylinder) seen from an arc of 6 cameras whose poses
    carry ~2 mm / ~1 deg errors: frame-to-model ICP undoes most of each error."""
    box = trimesh.creation.box((0.10, 0.07, 0.05))
    ball = trimesh.creation.icosphere(3, radius=0.03)
    ball.apply_translation([0.04, 0.03, 0.03])
    cyl = trimesh.creation.cylinder(0.015, 0.08)
    cyl.apply_translation([-0.03, -0.02, 0.04])
    obj = trimesh.util.concatenate([box, ball, cyl])
    angles = np.deg2rad([0, 40, 80, 120, 160, 200])
    eyes = [0.45 * np.array([np.cos(a), np.sin(a), 0.6]) for a in angles]
    poses = np.array([look_at(e) for e in eyes])
    depths = [mesh_depth(p, obj) for p in poses]
    masks = [np.isfinite(d) for d in depths]
    rng = np.random.default_rng(7)
    noisy = poses.copy()
    deltas = [np.eye(4)]
    for i in range(1, len(noisy)):
        delta = np.eye(4)
        delta[:3, :3] = Rotation.from_rotvec(rng.normal(0, 1, 3) * np.deg2rad(0.6)).as_matrix()
        delta[:3, 3] = rng.normal(0, 0.002, 3)
        noisy[i] = delta @ noisy[i]
        deltas.append(delta)
    dense = trimesh.sample.sample_surface(obj, 100000, seed=0)[0]
    surface = dense[::50]
    mean_dist = {}
    for icp in (False, True):
        settings = FusionSettings(voxel_size=0.002, icp=icp, icp_max_distance=0.008,
                                  icp_gate_distance=np.inf)
        fused = fuse_frames(depths, K, noisy, masks, settings)
        mean_dist[icp] = float(np.mean(cKDTree(dense).query(fused.points_in_object)[0]))
    before, after = [], []
    for i in range(1, len(poses)):
        # the correction should undo the pose error: corrections[i] @ deltas[i] ~ identity
        before.append(np.linalg.norm(transform_points(deltas[i], surface) - surface,
                                     axis=1).mean())
        residual = fused.icp_corrections[i] @ deltas[i]
        after.append(np.linalg.norm(transform_points(residual, surface) - surface,
                                    axis=1).mean())
    assert np.all(np.array(after) <= 1.05 * np.array(before))  # never made worse
    assert np.mean(after) < 0.4 * np.mean(before)
    assert mean_dist[True] < 0.5 * mean_dist[False]


def test_poisson_octree_cell_is_the_set_size_in_metres_whatever_the_extent():
    from recon.reconstruct import poisson_octree

    rng = np.random.default_rng(2)
    s = MeshingSettings(poisson_cell_size=0.002, poisson_depth=9, poisson_scale=2.0)
    for extent in (0.064, 0.073, 0.25, 0.5):
        pts = rng.uniform(0, 1, (500, 3)) * [extent, extent / 2, extent / 3]
        pts[0, 0], pts[1, 0] = 0.0, extent  # the x extent exactly
        depth, scale = poisson_octree(pts, s)
        cell = scale * extent / 2 ** depth
        assert scale >= 2.0 and 1 <= depth <= 9
        if 2.0 * extent / 2 ** 9 <= 0.002:  # reachable within the largest depth
            assert cell == pytest.approx(0.002, rel=1e-12)
            assert 2.0 * extent / 2 ** (depth - 1) > 0.002  # and the smallest such depth
        else:
            assert (depth, scale) == (9, 2.0)
    assert poisson_octree(rng.uniform(0, 0.1, (50, 3)), MeshingSettings(
        poisson_cell_size=0.0, poisson_depth=7, poisson_scale=1.1)) == (7, 1.1)
    with pytest.raises(ValueError, match="poisson_cell_size"):
        MeshingSettings(poisson_cell_size=-0.001)
    for bad in (np.empty((0, 3)), np.full((5, 3), np.nan), np.zeros((5, 2))):
        with pytest.raises(ValueError, match="`points`"):
            poisson_octree(bad, s)


def test_poisson_distance_trim_removes_unsupported_surface():
    """A hemisphere of points: the Poisson surface bulges over the open side (to the octree's
    bounding box); trimming by distance keeps only surface near the points."""
    sphere = trimesh.creation.icosphere(4, radius=0.05)
    pts, fi = trimesh.sample.sample_surface(sphere, 6000, seed=8)
    keep = pts[:, 2] > 0
    pts, normals = pts[keep], sphere.face_normals[fi][keep]
    mesh7 = MeshingSettings(poisson_depth=7, poisson_scale=1.1)
    closed = poisson_reconstruct(pts, normals, dataclasses.replace(mesh7, trim="none"))
    trimmed = poisson_reconstruct(pts, normals, dataclasses.replace(mesh7, trim_distance=0.005))
    assert trimmed.area < 0.8 * closed.area
    _, dist, _ = trimesh.proximity.closest_point(sphere, trimmed.vertices)
    assert np.max(dist) < 0.01
    dens = poisson_reconstruct(pts, normals, dataclasses.replace(
        mesh7, trim="density", trim_density_quantile=0.3))
    assert dens.area < closed.area
    assert "density" in closed.vertex_attributes


def test_the_kept_component_is_the_one_the_points_support_not_the_largest():
    """A small densely sampled sphere and a large balloon around a few stray points (what
    Poisson makes of robot leftovers next to a small object): the sphere is kept."""
    small = trimesh.creation.icosphere(3, radius=0.03)
    balloon = trimesh.creation.icosphere(3, radius=0.12)
    balloon.apply_translation([0.3, 0.0, 0.0])
    both = trimesh.util.concatenate([small, balloon])
    assert balloon.area > 10 * small.area
    pts = np.concatenate([trimesh.sample.sample_surface(small, 3000, seed=1)[0],
                          trimesh.sample.sample_surface(balloon, 40, seed=2)[0]])
    kept = most_supported_component(both, pts)
    assert kept.area == pytest.approx(small.area)
    assert np.allclose(kept.bounds, small.bounds)
    trimmed = trim_surface(both, pts, MeshingSettings(trim="none"))
    assert trimmed.area == pytest.approx(small.area)
    alone = most_supported_component(small, pts)
    assert alone is small  # one component: unchanged
    with pytest.raises(ValueError, match="points"):
        most_supported_component(both, np.zeros((0, 3)))


def test_fuse_clouds_and_poisson_reject_bad_input():
    with pytest.raises(ValueError, match="camera_centres_in_object"):
        fuse_clouds([np.zeros((5, 3))], np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"clouds_in_object\[0\]"):
        fuse_clouds([np.full((5, 3), np.nan)], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="points"):
        poisson_reconstruct(np.zeros((5, 2)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="trim"):
        MeshingSettings(trim="bogus")
    with pytest.raises(ValueError, match="object_from_camera"):
        fuse_frames([np.ones((4, 4))], K, np.eye(4)[None].repeat(2, 0))
