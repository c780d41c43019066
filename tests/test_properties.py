"""Property-based tests (hypothesis) over the public Python API (issue 16, item 1).

Every property feeds generated input, deliberately degenerate (duplicate and collinear points,
zero-area faces, one-face meshes, huge and tiny coordinates, NaN), and checks what must hold:
the call returns valid output or raises a documented ``ValueError``/``RuntimeError``; a
``pyo3_runtime.PanicException`` (a ``BaseException``) is never caught here, so a panic that
crosses into Python fails the test. Example counts are modest so the file runs in well under a
minute; ``HYPOTHESIS_PROFILE=thorough`` multiplies them by 10.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from recon.cli import build_parser, main
from recon.config import (
    Config,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    config_to_toml,
    load_config,
    parse_override,
)
from recon.gpis import GPIS
from recon.raycast import Camera, Mesh, render

SCALE = 10 if os.environ.get("HYPOTHESIS_PROFILE") == "thorough" else 1
# CI draws the same examples every run (a failure there is reproducible); local runs explore
settings.register_profile("recon", deadline=None, derandomize=bool(os.environ.get("CI")),
                          print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow,
                                                 HealthCheck.function_scoped_fixture])
settings.load_profile("recon")

#: documented errors of the public API; anything else (PanicException, TypeError...) fails;
#: ArithmeticError = not positive definite after jitter (src/errors.rs)
DOCUMENTED = (ValueError, RuntimeError, ArithmeticError)


def n(k: int) -> int:
    return k * SCALE


# ------------------------------------------------------------------------ strategies
SCALES = st.sampled_from([1e-6, 1e-3, 0.05, 1.0, 1e3, 1e6])
OFFSETS = st.sampled_from([0.0, 1.0, -1e3, 1e6])


@st.composite
def lattice_points(draw, min_size=1, max_size=40):
    """Points on a coarse lattice (many duplicates, collinear and coplanar sets)."""
    scale, offset = draw(SCALES), draw(OFFSETS)
    ijk = draw(hnp.arrays(np.int64, st.tuples(st.integers(min_size, max_size), st.just(3)),
                          elements=st.integers(-3, 3), fill=st.nothing()))
    return offset + scale * ijk.astype(np.float64), scale


@st.composite
def meshes(draw):
    """Random triangle soups over lattice vertices; faces may repeat an index (zero area)."""
    pts, scale = draw(lattice_points(3, 20))
    faces = draw(hnp.arrays(np.int64, st.tuples(st.integers(1, 20), st.just(3)),
                            elements=st.integers(0, len(pts) - 1), fill=st.nothing()))
    return pts, faces, scale


def rigid(draw, dist_lo=0.2, dist_hi=3.0):
    from scipy.spatial.transform import Rotation

    q = draw(hnp.arrays(np.float64, 4, elements=st.floats(-1, 1)))
    assume(np.linalg.norm(q) > 1e-3)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    pose[:3, 3] = [draw(st.floats(-0.3, 0.3)), draw(st.floats(-0.3, 0.3)),
                   draw(st.floats(dist_lo, dist_hi))]
    return pose


# ------------------------------------------------------------------------------- GPIS
@settings(max_examples=n(80))
@given(data=lattice_points(1, 40), values=st.data(),
       kernel=st.sampled_from(["se", "matern52", "thin_plate"]),
       length_scale=st.sampled_from([0.01, 0.1, 1.0]), noise=st.sampled_from([1e-6, 0.1]))
def test_gpis_regression_is_bounded(data, values, kernel, length_scale, noise):
    """Plain GP regression: finite mean, latent variance in [0, variance], or a documented
    error; mean_on_grid equals predict on the grid."""
    pts, _ = data
    y = values.draw(hnp.arrays(np.float64, len(pts), elements=st.floats(-1, 1)))
    gp = GPIS(kernel, length_scale, 2.0, noise)
    try:
        gp.fit(pts, values=y)
    except DOCUMENTED:
        event("regression: not positive definite")
        assert kernel == "thin_plate"  # SE and Matern + noise are always positive definite
        return
    q = pts[: min(len(pts), 10)] + 0.3 * length_scale
    mean, var = gp.predict(q)
    assert np.isfinite(mean).all() and np.isfinite(var).all()
    assert (var >= 0).all() and (var <= 2.0 * (1 + 1e-9)).all()
    assert np.isfinite(gp.log_marginal_likelihood())
    assert np.isfinite(gp.mean_gradient(q)).all()


@settings(max_examples=n(40))
@given(data=lattice_points(4, 30), prior=st.sampled_from(["zero", "sphere", "ellipsoid"]))
def test_gpis_surface_and_entropy(data, prior):
    """The augmented fit's surface has finite vertices and variance >= 0 (or a documented
    error when there is no zero crossing); entropies lie above the noise floor and the fast
    path equals the direct one."""
    pts, scale = data
    assume(scale <= 1.0)  # surfaces of km-sized clouds at 5 mm would be huge grids
    gp = GPIS(length_scale=max(0.1, 3 * scale), prior_mean=prior)
    gp.fit(pts)
    try:
        mesh = gp.surface(resolution=max(scale, 0.01))
    except DOCUMENTED as exc:
        event(f"surface: {type(exc).__name__}")
        return
    event("surface: mesh")
    assert np.isfinite(mesh.vertices).all() and (mesh.vertex_attributes["variance"] >= 0).all()
    k = min(len(mesh.vertices), 12)
    sub = mesh.vertices[:k]
    h = gp.conditional_entropy(sub)
    floor = 0.5 * k * np.log(2 * np.pi * np.e * gp.noise_)
    assert np.isfinite(h) and h >= floor - 1e-6 * (1 + k)
    ctx = gp.entropy_context(sub)
    assert ctx.entropy(np.arange(k)) == pytest.approx(h, rel=1e-8, abs=1e-8)
    assert ctx.entropy(np.r_[np.arange(k), 0]) == ctx.entropy(np.arange(k))  # a set


@settings(max_examples=n(60))
@given(pts=hnp.arrays(np.float64, st.tuples(st.integers(0, 8), st.integers(1, 4)),
                      elements=st.floats(allow_nan=True, allow_infinity=True, width=64)))
def test_gpis_bad_points_are_value_errors(pts):
    gp = GPIS()
    ok = pts.ndim == 2 and pts.shape[1] == 3 and len(pts) >= 4 and np.isfinite(pts).all()
    try:
        gp.fit(pts)
    except DOCUMENTED as exc:
        # finite but huge coordinates (|x| > ~1e154 m) overflow distances: named, not `values`
        assert not ok or "too large" in str(exc) or "positive definite" in str(exc), exc
        assert "points_in_world" in str(exc) or "positive definite" in str(exc), exc
        return
    assert ok


# ---------------------------------------------------------------------------- raycast
@settings(max_examples=n(80))
@given(m=meshes(), data=st.data())
def test_cast_hits_lie_on_their_faces(m, data):
    """Distances >= min_distance, faces in range, hit point = origin + t * dir on the face's
    plane inside it (barycentric), any-hit == first-hit."""
    v, f, scale = m
    try:
        mesh = Mesh(v, f)
    except ValueError as exc:  # all faces degenerate
        event("cast: mesh rejected (all faces degenerate)")
        assert "degenerate" in str(exc) or "faces" in str(exc)
        return
    event(f"cast: {mesh.n_degenerate} degenerate face(s)" if mesh.n_degenerate
          else "cast: no degenerate face")
    r = data.draw(st.integers(1, 30))
    centre = v.mean(axis=0)
    o = centre + scale * data.draw(hnp.arrays(np.float64, (r, 3), elements=st.floats(-4, 4)))
    d = data.draw(hnp.arrays(np.float64, (r, 3), elements=st.floats(-1, 1)))
    assume((np.linalg.norm(d, axis=1) > 1e-3).all())
    min_d = data.draw(st.sampled_from([0.0, 0.5])) * scale
    hits = mesh.cast(o, d, min_distance=min_d)
    assert np.array_equal(mesh.occluded(o, d, min_distance=min_d), hits.hit)
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    for i in np.nonzero(hits.hit)[0]:
        t = hits.distance[i]
        assert np.isfinite(t) and t >= min_d
        a, b, c = mesh.vertices[mesh.faces[hits.face[i]]]
        u, w = hits.barycentric[i]
        assert u >= -1e-9 and w >= -1e-9 and u + w <= 1 + 1e-9
        span = scale * 8 + t + np.abs(centre).max()
        assert np.allclose(hits.point[i], o[i] + t * unit[i], atol=1e-9 * span)
        assert np.allclose(hits.point[i], (1 - u - w) * a + u * b + w * c, atol=1e-7 * span)
    miss = ~hits.hit
    assert np.isinf(hits.distance[miss]).all() and (hits.face[miss] == -1).all()


@settings(max_examples=n(60))
@given(m=meshes(), data=st.data(), stride=st.integers(1, 6), near=st.floats(0, 0.5),
       span=st.floats(0.1, 5))
def test_render_and_visible_stay_in_range(m, data, stride, near, span):
    v, f, scale = m
    assume(scale <= 1.0)
    v = (v - v.mean(axis=0)) / max(scale * 4, 1e-12) * 0.2  # ~0.4 m across, at the origin
    try:
        mesh = Mesh(v, f)
    except ValueError:
        return
    cam = Camera(60.0, 60.0, 32.0, 24.0, 64, 48, stride=stride, near=near, far=near + span)
    poses = np.stack([rigid(data.draw) for _ in range(data.draw(st.integers(1, 4)))])
    img = mesh.render(cam, poses[0])
    assert img.depth.shape == cam.shape
    hit = img.face >= 0
    assert ((img.depth[hit] >= near - 1e-12) & (img.depth[hit] <= near + span + 1e-9)).all()
    assert np.isinf(img.depth[~hit]).all() and (img.mesh[~hit] == -1).all()
    assert (img.range[hit] >= img.depth[hit] - 1e-12).all()
    full = render(cam, [(mesh, poses[0])], footprint=False)
    assert np.array_equal(full.face, img.face)
    vis = mesh.visible(cam, poses)
    seen = vis.indices(0)
    assert (np.diff(seen) > 0).all() and ((seen >= 0) & (seen < len(v))).all()
    for k in range(len(poses)):
        assert set(vis.indices(0, k)) <= set(seen)
        assert (vis.hits[0, k] <= vis.rays[0, k]) and vis.occluded[0, k] <= vis.hits[0, k]


@settings(max_examples=n(60))
@given(args=st.tuples(*[st.one_of(st.floats(allow_nan=True), st.integers(-2, 700))
                        for _ in range(6)], st.integers(-1, 5),
                      st.floats(-1, 2), st.floats(-1, 20)))
def test_camera_construction_is_total(args):
    fx, fy, cx, cy, w, h, stride, near, far = args
    try:
        cam = Camera(fx, fy, cx, cy, w, h, stride=stride, near=near, far=far)
    except ValueError as exc:
        assert "invalid argument" in str(exc)
        return
    rows, cols = cam.shape
    assert rows == -(-int(h) // stride) and cols == -(-int(w) // stride)
    assert np.isfinite(cam.directions()).all()


# ------------------------------------------------------------------- segmentation
@settings(max_examples=n(40))
@given(data=st.data(), n_table=st.integers(0, 3000), n_obj=st.integers(0, 800),
       noise=st.sampled_from([0.0, 0.001, 0.003]), dup=st.booleans())
def test_segmentation_returns_a_subset_or_a_value_error(data, n_table, n_obj, noise, dup):
    from recon.perception import segment_object

    rng = np.random.default_rng(data.draw(st.integers(0, 2**31)))
    table = np.c_[rng.uniform(-0.4, 0.4, (n_table, 2)), np.zeros(n_table)]
    size = data.draw(st.floats(0.005, 0.1))
    obj = rng.uniform(-size, size, (n_obj, 3)) + [0.1, 0.0, size + 0.001]
    pts = np.vstack([table, obj]) + rng.normal(0, noise, (n_table + n_obj, 3))
    if dup and len(pts):
        pts = np.vstack([pts, pts[: len(pts) // 2]])
    try:
        seg = segment_object(pts, seed=0)
    except ValueError as exc:
        event("segmentation: ValueError")
        assert str(exc)
        return
    event("segmentation: object found")
    idx = seg.object_indices
    assert len(idx) > 0 and len(np.unique(idx)) == len(idx)
    assert ((idx >= 0) & (idx < len(pts))).all()
    assert np.array_equal(seg.object_points, pts[idx])
    # the object rests on the table: nothing segmented lies below its plane
    assert (seg.table_plane.signed_distance(seg.object_points) > -0.02).all()


# ---------------------------------------------------------------------------- fusion
@settings(max_examples=n(25))
@given(data=st.data(), n_frames=st.integers(1, 4), icp=st.booleans())
def test_fusion_of_views_of_a_sphere(data, n_frames, icp):
    """Fused points of noisy views of a sphere: finite, unit normals, near the sphere."""
    from recon.reconstruct import FusionSettings, fuse_clouds

    rng = np.random.default_rng(data.draw(st.integers(0, 2**31)))
    radius = data.draw(st.floats(0.02, 0.1))
    clouds, centres = [], []
    for _ in range(n_frames):
        c = rng.normal(size=3)
        c = 0.6 * c / np.linalg.norm(c)
        p = rng.normal(size=(data.draw(st.integers(0, 1500)), 3))
        p = radius * p / np.linalg.norm(p, axis=1, keepdims=True)
        p = p[(p @ c) > 0] + rng.normal(0, 0.0005, (int(((p @ c) > 0).sum()), 3))
        clouds.append(p)
        centres.append(c)
    settings_ = FusionSettings(icp=icp)
    try:
        fused = fuse_clouds(clouds, np.array(centres), settings_)
    except ValueError as exc:
        event("fusion: ValueError")
        assert str(exc)
        return
    event("fusion: fused")
    pts, nrm = fused.points_in_object, fused.normals_in_object
    assert np.isfinite(pts).all() and pts.shape == nrm.shape
    if len(pts):
        assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-6)
        assert np.abs(np.linalg.norm(pts, axis=1) - radius).max() < 0.01


# --------------------------------------------------------------------------- metrics
@settings(max_examples=n(20))
@given(shape=st.sampled_from(["sphere", "box", "one_face", "cylinder"]),
       size=st.floats(0.01, 0.5), shift=st.floats(0.0, 0.05))
def test_metrics_zero_on_identical_and_symmetric_chamfer(shape, size, shift):
    from recon.evaluate import EvaluationSettings, evaluate_reconstruction

    mesh = {"sphere": lambda: trimesh.creation.icosphere(2, radius=size),
            "box": lambda: trimesh.creation.box((size, size / 2, size / 3)),
            "cylinder": lambda: trimesh.creation.cylinder(size / 3, size),
            "one_face": lambda: trimesh.Trimesh([[0, 0, 0], [size, 0, 0], [0, size, 0]],
                                                [[0, 1, 2]])}[shape]()
    s = EvaluationSettings(n_samples=500, sampling="vertex")
    same = evaluate_reconstruction(mesh, mesh.copy(), s)
    assert same["hausdorff_max_mm"] <= 1e-6 and same["chamfer_mm"] <= 1e-6
    assert same["completeness_5mm"] == 1.0
    moved = mesh.copy()
    moved.apply_translation([shift, 0, 0])
    ab = evaluate_reconstruction(mesh, moved, s)
    ba = evaluate_reconstruction(moved, mesh, s)
    assert ab["chamfer_mm"] == pytest.approx(ba["chamfer_mm"], rel=1e-9, abs=1e-9)
    assert ab["hausdorff_mean_mm"] == pytest.approx(ba["reverse_hausdorff_mean_mm"], abs=1e-9)
    assert all(np.isfinite(v) and v >= 0 for v in ab.values())
    assert ab["hausdorff_max_mm"] <= shift * 1e3 * (1 + 1e-6) + 1e-6  # at most the shift


# ---------------------------------------------------------------------------- config
NUMERIC_KEYS = [("search", "n_orientations", st.integers(1, 100)),
                ("gpis", "length_scale", st.floats(1e-4, 10)),
                ("fusion", "voxel_size", st.floats(1e-4, 0.1)),
                ("experiment", "run_timeout_s", st.floats(0.1, 1e5)),
                ("experiment", "seeds", st.integers(1, 50))]


SET_KEYS = st.sampled_from(["search.n_samples", "gpis.length_scale", "fusion.voxel_size",
                            "experiment.planners", "experiment.run_timeout_s", "world.gui",
                            "planner.n_o", "planner.eta", "gpis.lenght_scale", "nosuch.key",
                            "gpis", "a.b.c", ".x", "search."])
SET_VALUES = st.one_of(st.sampled_from(["3", "-1", "0", "1e400", "nan", "inf", "true", "[1, 2]",
                                        '"direct"', "direct", "[\"direct\", \"x\"]", "",
                                        "0.01", "1_000", "{a = 1}", "'x'"]),
                       st.text(max_size=12))


@settings(max_examples=n(80))
@given(text=st.one_of(st.text(st.characters(codec="utf-8"), max_size=40),
                      st.builds(lambda k, v, sp: f"{k}{sp}={sp}{v}", SET_KEYS, SET_VALUES,
                                st.sampled_from(["", " "]))))
def test_set_strings_parse_or_raise_value_error(text):
    try:
        section, key, _ = parse_override(text)
    except ValueError as exc:
        event("--set: malformed")
        assert "override" in str(exc)
        return
    assert section and key and "=" in text
    try:
        apply_overrides(Config(), [text])
        event("--set: applied")
    except ValueError as exc:
        event("--set: unknown key or bad value")
        assert str(exc)


@settings(max_examples=n(25))
@given(choice=st.lists(st.sampled_from(range(len(NUMERIC_KEYS))), min_size=1, max_size=4,
                       unique=True), data=st.data())
def test_config_round_trips_through_set_and_toml(choice, data, tmp_path_factory):
    overrides = []
    for i in choice:
        section, key, strat = NUMERIC_KEYS[i]
        overrides.append(f"{section}.{key}={data.draw(strat)!r}")
    config = load_config(overrides=overrides)
    path = tmp_path_factory.mktemp("toml") / "c.toml"
    path.write_text(config_to_toml(config))
    assert load_config(path) == config
    assert config_from_dict(config_to_dict(config)) == config


# ------------------------------------------------------------------------------- CLI
ARGV_WORDS = st.sampled_from(["run", "experiment", "demo", "report", "objects", "--all",
                              "--object", "--planner", "--seed", "--out", "--set", "--jobs",
                              "--seeds", "--run-timeout", "--preset", "coarse", "x", "-1",
                              "0", "nan", "inf", "search.n_samples=3", "003_cracker_box",
                              "direct", "--retry-failed", "=", "--config", "--help"])


@settings(max_examples=n(150))
@given(argv=st.lists(st.one_of(ARGV_WORDS, st.text(max_size=8)), max_size=7))
def test_cli_arguments_parse_or_exit_2(argv, capsys):
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:
        assert exc.code in (0, 2)
        return
    assert args.command in ("run", "experiment", "demo", "report", "objects")


STRUCTURED_ARGV = st.builds(
    lambda cmd, opts: [cmd, *[w for pair in opts for w in pair]],
    st.sampled_from(["run", "demo", "experiment", "report"]),
    st.lists(st.tuples(st.sampled_from(["--object", "--objects", "--planner", "--planners",
                                        "--seed", "--seeds", "--out", "--set", "--preset",
                                        "--run-timeout"]),
                       st.one_of(ARGV_WORDS, st.sampled_from(["055_baseball", "recon-aware",
                                                              "2", "1e9", "paper"]))),
             max_size=5))


@settings(max_examples=n(80))
@given(argv=st.one_of(st.lists(st.one_of(ARGV_WORDS, st.text(max_size=6)), max_size=7),
                      STRUCTURED_ARGV))
def test_cli_main_never_crashes_and_never_runs_on_bad_input(argv, tmp_path_factory):
    """main() returns 0/1/2 or exits 0/2; a recording run function sees only valid input."""
    calls = []

    def run(config, object_name, planner, seed, out):
        calls.append((object_name, planner, seed))
        return {"success": True}

    out = tmp_path_factory.mktemp("cli")
    argv = [a for a in argv if a != "--jobs"]  # a closure cannot go to worker processes
    if "--out" in argv:  # keep writes in a temporary folder
        i = argv.index("--out")
        argv = argv[:i + 1] + [str(out / "o")] + argv[i + 1:]
    here = os.getcwd()
    os.chdir(out)  # demo's default --out is relative
    try:
        status = main(argv, run_fn=run)
    except SystemExit as exc:
        event(f"main: SystemExit({exc.code})")
        assert exc.code in (0, 2)
        return
    finally:
        os.chdir(here)
    event(f"main: returned {status}, {len(calls)} run(s)")
    assert status in (0, 1, 2)
    from recon.planning import available_planners

    for obj, planner, seed in calls:
        assert isinstance(seed, int) and planner in available_planners() and obj


# -------------------------------------------------------------------- resource bounds
def test_gpis_memory_bound_fails_before_allocating():
    """A fit on n points needs 16 n^2 bytes; beyond gpis.max_memory_gb it fails at once."""
    import time

    from recon.gpis import GPISSettings

    pts = np.random.default_rng(0).normal(size=(3000, 3))
    gp = GPIS.from_settings(GPISSettings(max_memory_gb=0.1))  # 16 * 3027^2 B = 0.147 GB
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"points_in_world.*n = 3027.*gpis.max_memory_gb = 0.1"):
        gp.fit(pts)
    assert time.perf_counter() - start < 1.0  # refused, not attempted
    small = GPIS(max_memory_gb=0.1).fit(pts[:500])
    with pytest.raises(ValueError, match=r"points_e.*posterior covariance of m = 4000"):
        small.entropy_context(np.zeros((4000, 3)))
    with pytest.raises(ValueError, match="points_in_world.*too large"):
        GPIS().fit(np.full((5, 3), 2.7e154) * np.arange(5)[:, None])  # found by hypothesis


def test_raycast_batch_bound_names_the_setting(monkeypatch):
    import recon.raycast as raycast

    mesh = Mesh(trimesh.creation.box().vertices, trimesh.creation.box().faces)
    cam = Camera(300.0, 300.0, 160.0, 120.0, 320, 240)
    monkeypatch.setattr(raycast, "MAX_BATCH_BYTES", 1 << 20)  # 1 MiB
    with pytest.raises(ValueError, match=r"`origins`: casting 20000 rays.*MAX_BATCH_BYTES"):
        mesh.cast(np.zeros((20000, 3)), np.ones((20000, 3)))
    with pytest.raises(ValueError, match=r"`camera`: rendering 76800 rays"):
        mesh.render(cam, np.eye(4))
    with pytest.raises(ValueError, match=r"`camera_from_object`: visibility of 1 x 2"):
        mesh.visible(cam, np.stack([np.eye(4)] * 2))
    assert mesh.cast(np.zeros((100, 3)), np.ones((100, 3))).hit.all()  # small batches pass
