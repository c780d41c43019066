"""Tests for recon.evaluate: analytic cases and an independent trimesh.proximity reference."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from recon.evaluate import EvaluationSettings, directional_distances, evaluate_reconstruction


def sphere(radius: float) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=5, radius=radius)


def test_sphere_against_sphere_1mm_larger_is_1mm():
    m = evaluate_reconstruction(sphere(0.05), sphere(0.051), EvaluationSettings(n_samples=5000))
    for key in ("hausdorff_mean_mm", "hausdorff_max_mm", "reverse_hausdorff_mean_mm",
                "reverse_hausdorff_max_mm", "chamfer_mm"):
        assert m[key] == pytest.approx(1.0, abs=0.02), key
    assert m["hausdorff_std_mm"] < 0.02
    assert m["completeness_5mm"] == 1.0


def test_vertex_sampling_gives_the_same_on_spheres():
    m = evaluate_reconstruction(sphere(0.05), sphere(0.051), EvaluationSettings(sampling="vertex"))
    assert m["hausdorff_mean_mm"] == pytest.approx(1.0, abs=0.02)


def test_completeness_threshold():
    m = evaluate_reconstruction(sphere(0.05), sphere(0.057),
                                EvaluationSettings(n_samples=3000, threshold_mm=8.0))
    assert m["completeness_5mm"] == 0.0
    assert m["completeness"] == 1.0


def _trimesh_distances_mm(sampled: trimesh.Trimesh, target: trimesh.Trimesh,
                          n: int) -> np.ndarray:
    """The reference: trimesh's closest points from the very samples the evaluation draws
    (area-uniform, its fixed seed) to ``target``, mm."""
    from recon.evaluate import _SAMPLE_SEED

    points = trimesh.sample.sample_surface(sampled, n, seed=_SAMPLE_SEED)[0]
    return trimesh.proximity.closest_point(target, points)[1] * 1e3


def test_agrees_with_trimesh_proximity_on_box_vs_sphere():
    """On the very samples, every distance is trimesh's closest point's or shorter (trimesh
    searches candidate triangles near the nearest vertices, so for ~3 % of the samples it
    returns a farther one; ours equal a brute force, see below), both directions; the
    metrics are the statistics of those distances (5000 samples: trimesh is the slow part)."""
    rec = trimesh.creation.box((0.12, 0.07, 0.05))
    gt = sphere(0.05)
    n = 5000
    m = evaluate_reconstruction(rec, gt, EvaluationSettings(n_samples=n))
    ref_fwd, ref_bwd = _trimesh_distances_mm(rec, gt, n), _trimesh_distances_mm(gt, rec, n)
    d_fwd = directional_distances(rec, gt, n) * 1e3
    d_bwd = directional_distances(gt, rec, n) * 1e3
    for ours, ref in ((d_fwd, ref_fwd), (d_bwd, ref_bwd)):
        assert np.all(ours <= ref + 1e-9)
        assert np.mean(np.isclose(ours, ref, rtol=0, atol=1e-9)) > 0.95
        assert ours.mean() == pytest.approx(ref.mean(), rel=2e-3)
    # the metrics are the documented statistics of the per-sample distances (checked against
    # trimesh just above): mean, std, max, chamfer (the aggregation, not the distances again)
    assert m["hausdorff_mean_mm"] == pytest.approx(d_fwd.mean(), rel=1e-12)
    assert m["hausdorff_std_mm"] == pytest.approx(d_fwd.std(), rel=1e-12)
    assert m["hausdorff_max_mm"] == pytest.approx(d_fwd.max(), rel=1e-12)
    assert m["reverse_hausdorff_mean_mm"] == pytest.approx(d_bwd.mean(), rel=1e-12)
    assert m["chamfer_mm"] == pytest.approx(0.5 * (d_fwd.mean() + d_bwd.mean()), rel=1e-12)
    assert m["completeness_5mm"] == pytest.approx(np.mean(ref_bwd <= 5.0), abs=0.005)
    assert d_fwd.max() > 10.0 and 0.0 < m["completeness_5mm"] < 1.0  # a case with spread


def test_half_reconstruction_completeness_matches_reference():
    gt = sphere(0.05)
    half = gt.submesh([np.nonzero(gt.triangles_center[:, 2] > 0)[0]], append=True)
    n = 5000
    m = evaluate_reconstruction(half, gt, EvaluationSettings(n_samples=n))
    assert m["hausdorff_mean_mm"] < 0.05  # every reconstructed point lies on the GT
    d = _trimesh_distances_mm(gt, half, n)
    assert m["completeness_5mm"] == pytest.approx(np.mean(d <= 5.0), abs=0.005)
    assert 0.5 < m["completeness_5mm"] < 0.6


def test_directional_distances_shape_and_units():
    d = directional_distances(sphere(0.05), sphere(0.052), n_samples=1000)
    assert d.shape == (1000,)
    np.testing.assert_allclose(d, 0.002, atol=5e-5)


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="reconstruction"):
        evaluate_reconstruction(trimesh.Trimesh(), sphere(0.05))
    with pytest.raises(ValueError, match="ground_truth"):
        evaluate_reconstruction(sphere(0.05), "not a mesh")
    with pytest.raises(ValueError, match="threshold_mm"):
        evaluate_reconstruction(sphere(0.05), sphere(0.05), EvaluationSettings(threshold_mm=-1.0))
    with pytest.raises(ValueError, match="sampling"):
        directional_distances(sphere(0.05), sphere(0.05), sampling="edges")


def test_fscore_analytic_concentric_spheres():
    """Spheres 3 mm apart: nothing lies within 2 mm of the other surface, everything within 5."""
    m = evaluate_reconstruction(sphere(0.05), sphere(0.053), EvaluationSettings(n_samples=4000))
    assert m["precision_2mm"] == m["recall_2mm"] == m["fscore_2mm"] == 0.0
    assert m["precision_5mm"] == m["recall_5mm"] == m["fscore_5mm"] == 1.0
    assert m["fscore_10mm"] == 1.0


def test_fscore_matches_an_independent_kdtree_computation():
    """A cap of a sphere against the whole sphere shifted 3 mm, against dense samples and a
    KD-tree (point-to-point on 200k samples approximates point-to-surface to ~0.2 mm)."""
    from scipy.spatial import cKDTree

    gt = sphere(0.05)
    cap = sphere(0.05)
    cap.update_faces(cap.triangles_center[:, 2] > 0.01)
    cap.remove_unreferenced_vertices()
    cap.apply_translation([0.003, 0.0, 0.0])
    m = evaluate_reconstruction(cap, gt, EvaluationSettings(n_samples=20000))
    dense_gt = trimesh.sample.sample_surface(gt, 200000, seed=3)[0]
    dense_rec = trimesh.sample.sample_surface(cap, 200000, seed=4)[0]
    fwd = cKDTree(dense_gt).query(trimesh.sample.sample_surface(cap, 20000, seed=5)[0])[0]
    bwd = cKDTree(dense_rec).query(trimesh.sample.sample_surface(gt, 20000, seed=6)[0])[0]
    for t in (2.0, 5.0, 10.0):
        p, r = np.mean(fwd * 1e3 <= t), np.mean(bwd * 1e3 <= t)
        f = 0.0 if p + r == 0 else 2 * p * r / (p + r)
        assert m[f"precision_{t:g}mm"] == pytest.approx(p, abs=0.03), t
        assert m[f"recall_{t:g}mm"] == pytest.approx(r, abs=0.03), t
        assert m[f"fscore_{t:g}mm"] == pytest.approx(f, abs=0.03), t
    assert 0.1 < m["recall_5mm"] < 0.6  # the cap covers a part of the sphere only


def test_alignment_removes_a_rigid_offset():
    from scipy.spatial.transform import Rotation

    from recon.evaluate import align_to_ground_truth

    box = trimesh.creation.box((0.10, 0.07, 0.05))
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("z", 2.0, degrees=True).as_matrix()
    offset[:3, 3] = [0.004, -0.003, 0.002]
    moved = box.copy().apply_transform(offset)
    settings = EvaluationSettings(n_samples=5000)
    aligned, correction = align_to_ground_truth(moved, box, settings)
    assert np.allclose(correction @ offset, np.eye(4), atol=3e-4)
    before = evaluate_reconstruction(moved, box, settings)
    after = evaluate_reconstruction(aligned, box, settings)
    assert before["fscore_2mm"] < 0.8 and after["fscore_2mm"] > 0.99
    assert after["hausdorff_mean_mm"] < 0.3 < before["hausdorff_mean_mm"]


@pytest.mark.parametrize("sampling", ["face", "vertex"])
def test_bvh_distances_equal_meshlabs_hausdorff_filter(sampling):
    """The BVH's closest points are exact (a brute force over all triangles agrees) and give
    MeshLab's distances but for the few samples where MeshLab's grid search returns a farther
    triangle, on a YCB mesh and a noisy, partial, rotated copy of it (both directions)."""
    from recon.evaluate import _meshlab_distances
    from recon.sim.assets import object_mesh

    gt = object_mesh("003_cracker_box")
    rng = np.random.default_rng(0)
    rec = trimesh.Trimesh(gt.vertices + rng.normal(0.0, 2e-3, gt.vertices.shape),
                          gt.faces[gt.triangles_center[:, 2] > 0.02], process=False)
    rec.apply_transform(trimesh.transformations.rotation_matrix(0.1, [1, 2, 3], [0, 0, 0.1]))
    for a, b in ((rec, gt), (gt, rec)):
        ours = directional_distances(a, b, 5000, sampling)
        ref = _meshlab_distances(a, b, 5000, sampling)
        assert ours.shape == ref.shape
        same = np.isclose(ours, ref, rtol=1e-9, atol=1e-12)
        assert same.mean() > 0.99 and np.all(ours <= ref + 1e-12)
        points = (a.vertices if sampling == "vertex" else
                  trimesh.sample.sample_surface(a, 5000, seed=20170710)[0])
        check = np.concatenate([np.flatnonzero(~same)[:20], np.arange(0, len(ours), 500)])
        for i in check:
            nearest = trimesh.triangles.closest_point(
                b.triangles, np.repeat(points[i][None], len(b.faces), axis=0))
            exact = np.linalg.norm(nearest - points[i], axis=1).min()
            assert ours[i] == pytest.approx(exact, rel=1e-12, abs=1e-15)
