"""Tests of recon.planning: Algorithm 1 (grasp SQP), Eq. 13-16 (transition SQP), Algorithms 2-4
(CEM/GMM + ray-cast entropy) and the baselines.

The scene is the PyBullet workcell (potted meat can, one RGB-D view): the planners run on Baxter's
real kinematics and the workcell's view cone and table box. Analytic checks: the batched
kinematics against the BaxterKinematics interface, all SQP gradients against finite
differences, the GMM sampler's moments against the mixture's, the cone SDF's sign.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from sklearn.mixture import GaussianMixture

from recon.planning import (
    BUILTIN_PLANNERS,
    GraspSettings,
    PlanningSettings,
    SearchSettings,
    TransitionProblem,
    get_planner,
    plan_grasp,
)
from recon.planning.base import KinCache
from recon.planning.cem import (
    cross_entropy,
    fit_gmm,
    sample_gmm_constrained,
)
from recon.planning.cost import ReconstructionScorer, farthest_points, farthest_points_numpy
from recon.planning.transition import TransitionModel, TransitionSettings
from recon.spatial import voxel_downsample

OBJECT = "010_potted_meat_can"  # short enough for the jaw centre to reach its centroid
OBJECT_POSE = (0.66, -0.25, 0.3)  # (x, y, yaw) on the table
GOAL = np.array([0.62, -0.45, 0.05])  # object goal: to the side, above the table
N_O = 50  # the paper's N_o


# ------------------------------------------------------------------------------------------
# fixtures: one workcell scene shared by the module
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene():
    from recon.gpis import GPIS
    from recon.perception import segment_object
    from recon.sim import Workcell
    from recon.sim.camera import depth_to_points, transform_points

    wc = Workcell(OBJECT, seed=0, object_pose=OBJECT_POSE)
    frame = wc.capture()
    valid = np.isfinite(frame.depth) & ~frame.robot_mask
    depth = np.where(valid, frame.depth, np.inf)
    points = transform_points(frame.world_from_camera,
                              depth_to_points(depth, frame.intrinsics))
    cloud = segment_object(points).object_points
    cloud_gp = voxel_downsample(cloud, 0.01)[0]
    gp = GPIS(kernel="se", length_scale=0.1, variance=2.0, noise=0.1)
    gp.fit(cloud_gp)
    mesh = gp.surface(resolution=0.01)
    world_from_object_est = gp.centroid_pose(mesh)
    grasp = plan_grasp(wc.kin, world_from_object_est, cloud, wc.kin.q_home, wc.table)
    yield {"wc": wc, "frame": frame, "cloud": cloud, "gp": gp, "mesh": mesh,
           "pose": world_from_object_est, "grasp": grasp}
    wc.close()


@pytest.fixture(scope="module")
def lifted(scene):
    wc, grasp = scene["wc"], scene["grasp"]
    assert grasp.success, grasp.reason
    res = wc.execute_grasp(grasp.trajectory)
    assert res.success, res.reason
    return {"q_lift": wc.measured_q(), "world_from_gripper_at_grasp":
            res.world_from_gripper_at_grasp}


@pytest.fixture(scope="module")
def problem(scene, lifted):
    from recon.raycast import Camera

    wc, gp, mesh = scene["wc"], scene["gp"], scene["mesh"]
    intr = wc.camera_intrinsics
    camera = Camera(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, stride=8,
                    near=intr.near, far=intr.far)
    return TransitionProblem(
        wc.kin, lifted["q_lift"], GOAL, wc.world_from_camera, camera, wc.view_cone, wc.table,
        gpis=gp, surface_mesh=mesh, occluder=wc.kin.gripper_mesh(),
        world_from_gripper_at_grasp=lifted["world_from_gripper_at_grasp"],
    )


@pytest.fixture(scope="module")
def results(problem):
    return {name: get_planner(name).plan(problem, seed=0) for name in BUILTIN_PLANNERS}


# ------------------------------------------------------------------------------------------
# kinematics
# ------------------------------------------------------------------------------------------
def test_batched_kinematics_match_the_interface(scene):
    kin = scene["wc"].kin
    cache = KinCache(kin)
    assert cache.model is not None
    qs = np.random.default_rng(3).uniform(kin.lower, kin.upper, size=(6, 7))
    poses, jacs = cache.frames_batch(qs)
    centres, radii, sjacs = cache.spheres_batch(qs)
    for b, q in enumerate(qs):
        np.testing.assert_allclose(poses[b], kin.gripper_pose(q), atol=1e-9)
        np.testing.assert_allclose(jacs[b], kin.jacobian(q), atol=1e-9)
        c, r, j = kin.collision_spheres(q)
        np.testing.assert_allclose(centres[b], c, atol=1e-9)
        np.testing.assert_allclose(radii, r)
        np.testing.assert_allclose(sjacs[b], j, atol=1e-9)
        mid, jmid = cache.tips(q)
        np.testing.assert_allclose(mid, np.mean(kin.jaw_tips(q), axis=0), atol=1e-9)
        np.testing.assert_allclose(jmid, np.mean(kin.jaw_tip_jacobians(q), axis=0), atol=1e-9)


def test_direct_interface_fallback_agrees(scene):
    kin = scene["wc"].kin
    fast, slow = KinCache(kin), KinCache(kin, use_model=False)
    assert slow.model is None
    qs = np.random.default_rng(5).uniform(kin.lower, kin.upper, size=(3, 7))
    for a, b in zip(fast.frames_batch(qs), slow.frames_batch(qs), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)
    for a, b in zip(fast.spheres_batch(qs), slow.spheres_batch(qs), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)


def test_batched_ik_reaches_reachable_poses(scene):
    kin = scene["wc"].kin
    cache = KinCache(kin)
    rng = np.random.default_rng(4)
    q_true = rng.uniform(kin.lower * 0.6, kin.upper * 0.6, size=(8, 7))
    targets = cache.poses_batch(q_true)
    seeds = q_true + rng.normal(0.0, 0.2, size=q_true.shape)  # local IK from nearby seeds
    qs, err = cache.ik_batch(targets, seeds, iterations=100)
    reached = cache.poses_batch(qs)
    assert np.all(qs >= kin.lower) and np.all(qs <= kin.upper)
    assert np.all(err < 1e-3), err
    rot_err = Rotation.from_matrix(np.einsum("bij,bkj->bik", reached[:, :3, :3],
                                             targets[:, :3, :3])).magnitude()
    assert np.all(rot_err < 1e-2), rot_err
    np.testing.assert_allclose(err, np.linalg.norm(reached[:, :3, 3] - targets[:, :3, 3],
                                                   axis=1), atol=1e-12)


# ------------------------------------------------------------------------------------------
# Algorithm 1
# ------------------------------------------------------------------------------------------
def test_grasp_ends_at_centroid_within_limits_and_clear(scene):
    wc, grasp, cloud, pose = scene["wc"], scene["grasp"], scene["cloud"], scene["pose"]
    kin = wc.kin
    assert grasp.success, grasp.reason
    traj = grasp.trajectory
    assert traj.shape == (GraspSettings().n_waypoints, 7)
    np.testing.assert_array_equal(grasp.q_grasp, traj[-1])
    # Eq. 1: jaw-tip midpoint on x_c*
    mid = np.mean(kin.jaw_tips(grasp.q_grasp), axis=0)
    assert np.linalg.norm(mid - pose[:3, 3]) < 0.01
    # Eq. 2: jaws close along the chosen box axis (x_c*'s, levelled, or the upright box's)
    from recon.planning.grasp import _box_axes

    axes = _box_axes(cloud, pose[:3, 3], pose[:3, :3], GraspSettings().level_angle)
    closing = kin.gripper_pose(grasp.q_grasp)[:3, 0]
    assert abs(closing @ axes[:, grasp.axis_free]) > np.cos(0.05)
    # Eq. 3: joint limits at every waypoint
    assert np.all(traj >= kin.lower - 1e-9) and np.all(traj <= kin.upper + 1e-9)
    # Eq. 4 checked independently: arm spheres vs the table box and the full cloud
    tree = cKDTree(cloud)
    q0_c, q0_r, _ = kin.collision_spheres(kin.q_home)
    start_clear = np.minimum(wc.table.signed_distance(q0_c), tree.query(q0_c)[0]) - q0_r
    need = np.minimum(GraspSettings().collision_margin, start_clear - 0.002)
    for q in traj:
        c, r, _ = kin.collision_spheres(q)
        clear = np.minimum(wc.table.signed_distance(c), tree.query(c)[0]) - r
        # downsampled cloud in the SQP: allow the voxel's half diagonal
        assert np.all(clear >= need - 0.5 * np.sqrt(3) * GraspSettings().cloud_voxel - 1e-3)
    # cheapest feasible axis was kept
    feasible = [a for a in grasp.attempts if a.get("success")]
    assert grasp.cost == pytest.approx(min(a["cost"] for a in feasible))


def test_grasp_executes_in_simulation(scene, lifted):
    wc = scene["wc"]
    # the object went up with the gripper (GraspResult checked lift >= 5 cm)
    assert wc.attached
    assert np.allclose(lifted["world_from_gripper_at_grasp"],
                       wc.kin.gripper_pose(scene["grasp"].q_grasp), atol=0.02)


# ------------------------------------------------------------------------------------------
# Eq. 13-16 and the view cone
# ------------------------------------------------------------------------------------------
def test_view_cone_sign_and_constraint(scene, problem):
    cone = scene["wc"].view_cone
    apex, axis = cone.apex, cone.axis
    radial = np.cross(axis, [0.0, 0.0, 1.0])
    radial /= np.linalg.norm(radial)
    z = 0.5 * (cone.near + cone.far)
    inside = apex + z * axis
    outside = apex + z * axis + 2.0 * z * np.tan(cone.half_angle) * radial
    boundary = apex + z * axis + z * np.tan(cone.half_angle) * radial
    sd = cone.signed_distance(np.stack([inside, outside, boundary]))
    assert sd[0] < 0 < sd[1]
    assert abs(sd[2]) < 1e-9
    # the planner's use of it: the SQP trajectory keeps the carried centroid inside ...
    model = TransitionModel(problem, TransitionSettings())
    sol = model.solve()
    assert sol.success, sol.reason
    cents = np.array([model.centroid(q) for q in sol.trajectory])
    assert np.all(cone.signed_distance(cents) <= 1e-3)
    # ... and the checker rejects a trajectory whose centroid leaves the cone
    kin = problem.kin
    k = len(sol.trajectory) // 2
    # swing a shoulder or elbow joint to a limit until the object leaves the view
    candidates = []
    for j in (0, 1, 3):
        for limit in (kin.lower[j], kin.upper[j]):
            bad = sol.trajectory.copy()
            bad[k, j] = limit
            candidates.append((float(cone.signed_distance(model.centroid(bad[k])[None])[0]), bad))
    sd_bad, bad = max(candidates, key=lambda c: c[0])
    assert sd_bad > 0
    ok, reason = model.check(bad)
    assert not ok and "cone" in reason


def test_cone_is_checked_inside_segments_not_only_at_waypoints(scene, problem):
    """A segment whose two ends see the object but whose joint interpolation swings it out of
    the view cone (the bleach seed-4 failure) is rejected; with ``check_substeps = 0`` the
    waypoint-only check of before accepted it."""
    cone = scene["wc"].view_cone
    model = TransitionModel(problem, TransitionSettings())
    sol = model.solve()
    assert sol.success, sol.reason
    traj = sol.trajectory
    # densify: every (k + 1)-th configuration is a waypoint, the others lie on the segments
    dense = model.densify(traj[None])[0]
    k = model.settings.check_substeps
    assert dense.shape == (len(traj) * (k + 1), traj.shape[1])
    np.testing.assert_allclose(dense[k::k + 1], traj)
    np.testing.assert_allclose(dense[0], problem.q_start + (traj[0] - problem.q_start) / (k + 1))
    # a swing of two joints between two waypoints that both stay in view
    rng = np.random.default_rng(0)
    kin, m = problem.kin, len(traj) // 2
    found = None
    for _ in range(4000):
        j = rng.choice(7, size=2, replace=False)
        bad = traj.copy()
        bad[m, j], bad[m + 1, j] = rng.uniform(kin.lower[j], kin.upper[j], size=(2, 2))
        ends = cone.signed_distance(np.stack([model.centroid(bad[m]), model.centroid(bad[m + 1])]))
        mid = 0.5 * (bad[m] + bad[m + 1])
        if ends.max() < -0.02 and cone.signed_distance(model.centroid(mid)[None])[0] > 0.02:
            found = bad
            break
    assert found is not None
    ok, reason = model.check(found, check_goal=False)
    assert not ok and "cone" in reason
    waypoints_only = TransitionModel(problem, TransitionSettings(check_substeps=0))
    assert waypoints_only.violations(found)["cone"] <= 1e-3
    assert not model.feasible_batch(found[None])[0]
    for bad in (traj, np.zeros((1, len(traj), 6)), np.zeros((1, 0, 7)),
                np.where(np.arange(traj.size).reshape(traj.shape) == 3, np.nan, traj)[None]):
        for fn in (model.densify, model.violations_batch, model.feasible_batch):
            with pytest.raises(ValueError, match="`trajectories`"):
                fn(bad)
    with pytest.raises(ValueError, match="check_substeps"):
        TransitionSettings(check_substeps=-1)
    with pytest.raises(ValueError, match="check_substeps"):
        TransitionSettings(check_substeps=1.5)  # type: ignore[arg-type]


def test_transition_gradients_match_finite_differences(problem):
    model = TransitionModel(problem, TransitionSettings())
    rot = Rotation.from_rotvec([0.3, -0.5, 0.8]).as_matrix() @ model.start_pose[:3, :3]
    x = model.initial_guess(rot).ravel() + 0.01
    guides = model.guide_rotations(rot)
    vals, _ = model._constraint_values(model._kinematics(x.reshape(-1, 7)))
    active = np.ones_like(vals, dtype=bool)

    def ev(y):
        model._last_key = None
        return model._evaluate(y, rot, guides, active)

    ref = ev(x)
    grad, ji, je = ref["grad"].copy(), ref["ineq_jac"].copy(), ref["eq_jac"].copy()
    h = 1e-6
    for i in range(0, len(x), 5):
        d = np.zeros_like(x)
        d[i] = h
        a, b = ev(x + d), ev(x - d)
        assert (a["cost"] - b["cost"]) / (2 * h) == pytest.approx(grad[i], rel=1e-5, abs=1e-5)
        np.testing.assert_allclose((a["ineq"] - b["ineq"]) / (2 * h), ji[:, i], atol=1e-5)
        np.testing.assert_allclose((a["eq"] - b["eq"]) / (2 * h), je[:, i], atol=1e-5)


def test_rust_transition_kernel_equals_the_numpy_reference(problem):
    """The Rust kernel (recon._core.TransitionKernel) computes what the numpy code computes:
    every output of the SQP evaluation, with and without the rotation terms and for random
    active sets, the constraint values and the batched violations, to rounding."""
    fast = TransitionModel(problem, TransitionSettings())
    ref = TransitionModel(problem, TransitionSettings(), use_kernel=False)
    assert fast.kernel is not None and ref.kernel is None
    rng = np.random.default_rng(11)
    trajs = []
    for _ in range(6):
        rot = Rotation.from_rotvec(rng.normal(size=3)).as_matrix() @ fast.start_pose[:3, :3]
        x = fast.initial_guess(rot).ravel() + rng.normal(scale=0.05, size=9 * 7)
        trajs.append(x.reshape(9, 7))
        vals = ref.constraint_values(x)
        np.testing.assert_allclose(fast.constraint_values(x), vals, rtol=1e-10, atol=1e-9)
        active = rng.random(vals.shape) < 0.5
        no_mid = active.copy()
        no_mid[:, 1] = False  # no midpoint active: the branch without the midpoints' kinematics
        for act in (active, no_mid):
            for goal_rot, guides in ((rot, fast.guide_rotations(rot)), (None, None)):
                fast._last_key = ref._last_key = None
                a = fast._evaluate(x, goal_rot, guides, act)
                b = ref._evaluate(x, goal_rot, guides, act)
                assert a.keys() == b.keys()
                for key in b:
                    np.testing.assert_allclose(a[key], b[key], rtol=1e-10, atol=1e-9,
                                               err_msg=key)
        assert np.all(np.isinf(b["all_ineq"][:, 1]))  # the last was without midpoints
    trajs_arr = np.stack(trajs) + rng.normal(scale=0.2, size=(6, 9, 7))
    for inside in (False, True):
        a, b = fast.violations_batch(trajs_arr, inside), ref.violations_batch(trajs_arr, inside)
        for key in b:
            np.testing.assert_allclose(a[key], b[key], rtol=1e-10, atol=1e-12, err_msg=key)
    np.testing.assert_array_equal(fast.feasible_batch(trajs_arr), ref.feasible_batch(trajs_arr))
    # no trajectories in, none out, on both paths
    empty = np.zeros((0, 9, 7))
    for model in (fast, ref):
        v = model.violations_batch(empty)
        assert v.keys() == {"limits", "cone", "table", "goal"}
        assert all(a.shape == (0,) for a in v.values())
        assert model.feasible_batch(empty).shape == (0,)


def test_batched_seed_preparation_equals_the_one_at_a_time_code(problem):
    """The seeds' goal projection and slerp guides, batched, are bit-equal to the per-seed
    calls they replace (same numbers, so the same SQP seeds)."""
    from recon.planning.cem import random_rotations

    model = TransitionModel(problem, TransitionSettings())
    rots = np.einsum("bij,jk->bik", random_rotations(12, np.pi, np.random.default_rng(4)),
                     model.start_pose[:3, :3])
    np.testing.assert_array_equal(model.guide_rotations_batch(rots),
                                  np.stack([model.guide_rotations(r) for r in rots]))
    qs, _ = model.kin.ik_batch(np.stack([model.goal_pose_for(r) for r in rots]),
                               problem.q_start)
    batch, err = model.project_goal_batch(qs, independent=True)
    one = [model.project_goal(q) for q in qs]
    np.testing.assert_array_equal(batch, np.stack([q for q, _ in one]))
    np.testing.assert_array_equal(err, [e for _, e in one])


def test_rust_transition_kernel_rejects_bad_input_by_name(problem):
    kernel = TransitionModel(problem, TransitionSettings()).kernel
    c = kernel.n_columns
    good_x, active = np.zeros(63), np.ones((9, c), dtype=bool)
    for x, active_, name in ((np.zeros(62), active, "x"), (np.full(63, np.nan), active, "x"),
                             (good_x, np.ones((9, c - 1), dtype=bool), "active")):
        with pytest.raises(ValueError, match=f"`{name}`"):
            kernel.evaluate(x, None, active_)
    with pytest.raises(ValueError, match="`rot_targets`"):
        kernel.evaluate(good_x, np.zeros((8, 9)), active)
    with pytest.raises(ValueError, match="`trajectories`"):
        kernel.violations(np.zeros((2, 62)), 3)
    with pytest.raises(ValueError, match="`x`"):
        kernel.constraint_values(np.zeros(64))
    # shapes, not only total lengths
    with pytest.raises(ValueError, match="`rot_targets`"):
        kernel.evaluate(good_x, np.zeros((3, 27)), active)
    with pytest.raises(ValueError, match="`active`"):
        kernel.evaluate(good_x, None, np.ones((c, 9), dtype=bool))
    with pytest.raises(ValueError, match="`trajectories`"):
        kernel.violations(np.zeros((1, 126)), 3)  # 2 trajectories' worth in one row
    assert all(a.shape == (0,) for a in kernel.violations(np.zeros((0, 63)), 3))


def test_rust_transition_kernel_constructor_rejects_bad_input_by_name(problem):
    from recon import _core

    model = TransitionModel(problem, TransitionSettings())
    args = model._kernel_args()
    assert args is not None
    _core.TransitionKernel(*args)  # the unchanged arguments are accepted

    def with_(i, j, value):
        out = list(args)
        group = list(out[i])
        group[j] = value
        out[i] = tuple(group)
        return out

    weights, spheres, corners = args[3], args[8], args[9]
    n_spheres = len(args[0][5])
    cases = [
        (with_(3, 0, np.nan), "weights"),
        (with_(3, 4, np.nan), "cone_margin"),
        (with_(3, 4, np.inf), "cone_margin"),
        (with_(8, 0, [n_spheres] + list(spheres[0][1:])), "spheres"),
        (with_(9, 0, list(corners[0]) + [0.0]), "corners"),
        (with_(9, 0, [np.nan] + list(corners[0][1:])), "corners"),
    ]
    assert len(corners[0]) >= 3 and len(spheres[0]) >= 1 and weights[4] == 0.0
    for bad, name in cases:
        with pytest.raises(ValueError, match=f"`{name}`"):
            _core.TransitionKernel(*bad)


def test_transition_model_validates_x_and_guides_by_name(problem):
    fast = TransitionModel(problem, TransitionSettings())
    ref = TransitionModel(problem, TransitionSettings(), use_kernel=False)
    x = fast.initial_guess(None)
    for model in (fast, ref):
        # (M, n) and (M n,) are the same trajectory on both paths
        np.testing.assert_array_equal(model.constraint_values(x),
                                      model.constraint_values(x.ravel()))
        for bad in (np.zeros(62), np.zeros((7, 9)), np.zeros((9, 8)), np.full(63, np.nan)):
            with pytest.raises(ValueError, match="`x`"):
                model.constraint_values(bad)
    rot = fast.start_pose[:3, :3]
    for bad in (np.zeros((9, 3, 3)), np.zeros((8, 9)), np.full((8, 3, 3), np.nan)):
        with pytest.raises(ValueError, match="`guides`"):
            fast.solve(rot, guides=bad)


def test_evaluate_memo_depends_on_the_active_set_and_rotation_targets(problem):
    model = TransitionModel(problem, TransitionSettings())
    rot = Rotation.from_rotvec([0.3, -0.5, 0.8]).as_matrix() @ model.start_pose[:3, :3]
    x = model.initial_guess(rot).ravel()
    c = model.kernel.n_columns
    all_on, cone_only = np.ones((9, c), dtype=bool), np.zeros((9, c), dtype=bool)
    cone_only[:, 0] = True
    model._last_key = None
    a = model._evaluate(x, None, None, all_on)
    b = model._evaluate(x, None, None, cone_only)
    assert len(a["ineq"]) == 9 * c and len(b["ineq"]) == 9
    r = model._evaluate(x, rot, model.guide_rotations(rot), cone_only)
    assert r["cost"] != b["cost"]  # the rotation terms count


# ------------------------------------------------------------------------------------------
# Algorithms 2-4
# ------------------------------------------------------------------------------------------
def test_all_planners_reach_the_goal_within_constraints(problem, results):
    model = TransitionModel(problem, TransitionSettings())
    for name, res in results.items():
        assert res.success, f"{name}: {res.reason}"
        assert res.planner == name
        v = model.violations(res.trajectory)
        assert v["goal"] <= TransitionSettings().goal_tolerance, name
        assert v["limits"] <= 1e-6 and v["cone"] <= 1e-3 and v["table"] <= 1e-3, (name, v)


def test_rotate_180_turns_the_last_wrist_joint(problem, results):
    res = results["rotate-180"]
    q0, kin = problem.q_start, problem.kin
    turned = res.trajectory[3]  # last waypoint of the wrist turn (n_rotate = 4)
    turn = turned[6] - q0[6]
    assert turn == pytest.approx(res.extras["turn"])
    # a full half turn, or as far as the joint limit allows
    at_limit = min(abs(turned[6] - kin.lower[6]), abs(turned[6] - kin.upper[6])) < 1e-9
    assert abs(abs(turn) - np.pi) < 1e-9 or at_limit
    np.testing.assert_allclose(res.trajectory[:4, :6], np.tile(q0[:6], (4, 1)))


def test_cem_best_cost_never_gets_worse(results):
    hist = results["recon-aware"].history
    assert len(hist) >= 2
    best = np.array([h["best"] for h in hist])
    assert np.all(np.diff(best) <= 1e-12)
    assert all(h["n_rejected"] >= 0 for h in hist)
    # the returned entropy is the incumbent's
    assert results["recon-aware"].entropy == pytest.approx(-best[-1], rel=1e-9)


def test_recon_aware_sees_more_unseen_surface_than_baselines(problem, results):
    scorer = ReconstructionScorer(problem)
    ra = results["recon-aware"]
    hv = {name: scorer.high_variance_seen(r.visible_indices) for name, r in results.items()}
    for name in ("rotate-180", "direct"):
        assert ra.entropy > results[name].entropy, (name, ra.entropy, results[name].entropy)
        assert hv["recon-aware"] > hv[name], hv


def test_scores_match_an_independent_entropy(problem, results):
    """H of the seen candidate set equals gp.conditional_entropy of those points."""
    scorer = ReconstructionScorer(problem)
    traj = results["direct"].trajectory
    sc = scorer.score(traj[None])
    pts = scorer.vertices[scorer.candidates[sc.candidate_sets[0]]]
    assert sc.entropy[0] == pytest.approx(problem.gpis.conditional_entropy(pts), rel=1e-6)


def _search(**fields):
    return PlanningSettings(search=SearchSettings(**fields))


def test_recon_aware_is_deterministic_per_seed(problem):
    settings = _search(n_orientations=8, n_samples=8, max_iterations=2)
    a = get_planner("recon-aware", settings).plan(problem, seed=7)
    b = get_planner("recon-aware", settings).plan(problem, seed=7)
    assert a.success and b.success
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
    assert a.entropy == b.entropy


# ------------------------------------------------------------------------------------------
# bad input -> typed failures
# ------------------------------------------------------------------------------------------
def test_infeasible_goal_and_empty_surface_fail_with_reason(problem):
    import dataclasses

    import trimesh

    far_goal = dataclasses.replace(problem, goal_position_in_world=np.array([0.0, 0.0, 3.0]))
    for name in BUILTIN_PLANNERS:
        res = get_planner(name, _search(n_orientations=4)).plan(far_goal)
        assert not res.success and "infeasible goal" in res.reason, name
        assert res.trajectory.shape == (0, 7)
    empty = dataclasses.replace(problem, surface_mesh=trimesh.Trimesh())
    res = get_planner("recon-aware", _search(n_orientations=4)).plan(empty)
    assert not res.success and "empty GPIS surface" in res.reason


def test_sampler_exhaustion_is_a_typed_failure(problem):
    # a GMM so wide (10 rad std) that every draw leaves the joint limits
    planner = get_planner("recon-aware", _search(n_orientations=6, n_samples=6,
                                                 max_tries_factor=2, reg_covar=100.0))
    res = planner.plan(problem)
    assert not res.success and "no GMM sample" in res.reason
    assert res.history[-1]["n_rejected"] == 12


def test_problem_and_planner_validation(scene, problem):
    import dataclasses

    with pytest.raises(ValueError, match="unknown planner 'rrt'; available: recon-aware"):
        get_planner("rrt")
    with pytest.raises(TypeError, match="not_a_setting"):
        SearchSettings(not_a_setting=1)
    with pytest.raises(ValueError, match="q_start"):
        dataclasses.replace(problem, q_start=np.full(7, np.nan))
    with pytest.raises(ValueError, match="goal_position_in_world"):
        dataclasses.replace(problem, goal_position_in_world=np.zeros(2))
    with pytest.raises(ValueError, match="q_start"):
        dataclasses.replace(problem, q_start=scene["wc"].kin.upper + 0.5)


# ------------------------------------------------------------------------------------------
# CEM / GMM machinery on analytic cases
# ------------------------------------------------------------------------------------------
def test_gmm_sampler_matches_the_mixture_moments():
    rng = np.random.default_rng(0)
    data = np.vstack([rng.normal([0, 0, 0], 0.2, (200, 3)), rng.normal([2, 1, 0], 0.3, (200, 3))])
    gmm = fit_gmm(data, 2, 1e-6, np.random.default_rng(1))
    samples, rejected = sample_gmm_constrained(
        gmm, 4000, lambda z: (z, np.ones(len(z), bool)), rng, 10_000)
    assert rejected == 0 and samples.shape == (4000, 3)
    mean = gmm.weights_ @ gmm.means_
    np.testing.assert_allclose(samples.mean(axis=0), mean, atol=0.05)
    ref = GaussianMixture(2, random_state=0).fit(samples)  # EM on our samples recovers it
    np.testing.assert_allclose(np.sort(ref.means_[:, 0]), np.sort(gmm.means_[:, 0]), atol=0.1)


def test_rejection_sampling_is_bounded():
    gmm = fit_gmm(np.random.default_rng(0).normal(size=(20, 4)), 2, 1e-3,
                  np.random.default_rng(0))
    samples, rejected = sample_gmm_constrained(
        gmm, 10, lambda z: (z, np.zeros(len(z), bool)), np.random.default_rng(0), 50)
    assert samples.shape == (0, 4) and rejected == 50
    half, rej = sample_gmm_constrained(gmm, 10, lambda z: (z, z[:, 0] > 0),
                                       np.random.default_rng(0), 1000)
    assert len(half) == 10 and np.all(half[:, 0] > 0) and rej > 0


def test_cross_entropy_minimises_a_constrained_multimodal_function():
    # J(x) = min(|x - a|^2, |x - b|^2 + 0.5) on the half space x_0 >= -1: optimum at a
    a, b = np.array([1.5, -0.5, 0.7]), np.array([-0.5, 1.0, 0.0])

    def cost(x):
        return np.minimum(np.sum((x - a) ** 2, axis=1), np.sum((x - b) ** 2, axis=1) + 0.5)

    rng = np.random.default_rng(0)
    init = rng.uniform(-1, 1, size=(50, 3))
    settings = SearchSettings(max_iterations=30, eps_c=1e-6, reg_covar=1e-4)
    out = cross_entropy(init, cost, lambda z: (z, z[:, 0] >= -1), settings, rng)
    best = [h["best"] for h in out.history]
    assert np.all(np.diff(best) <= 0)
    assert out.best_cost < 0.01 and np.linalg.norm(out.best - a) < 0.1
    assert out.best_cost <= cost(init).min()
    # each iteration's elites (drawn by the recording): at iteration 1 (gamma = inf) the whole
    # initial population plus the incumbent; later the previous samples at or below gamma
    first = out.history[1]["elites"]
    assert first.shape == (len(init) + 1, 3) and np.allclose(first[:-1], init)
    assert cost(first[-1:])[0] == pytest.approx(cost(init).min())
    for prev, entry in zip(out.history[1:-1], out.history[2:], strict=True):
        elites = entry["elites"]
        assert len(elites) >= settings.min_elites
        assert np.all(cost(elites) <= prev["gamma"] + 1e-12)


def test_farthest_points_cover_the_set():
    pts = np.random.default_rng(0).uniform(size=(2000, 3))
    idx = farthest_points(pts, 64)
    assert len(np.unique(idx)) == 64
    d_fps = cKDTree(pts[idx]).query(pts)[0].max()
    d_rand = cKDTree(pts[np.random.default_rng(1).choice(2000, 64, replace=False)]).query(
        pts)[0].max()
    assert d_fps < d_rand  # farthest-point covering radius beats a random subset's
    # the Rust sample is the numpy reference's, on random points and on a grid full of ties
    grid = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    for p, k, start in ((pts, 64, 0), (pts, 300, 17), (grid, 40, 5), (grid[:10], 40, 3)):
        np.testing.assert_array_equal(farthest_points(p, k, start),
                                      farthest_points_numpy(p, k, start))
    for bad, name in ((np.zeros((5, 2)), "points"), (np.full((5, 3), np.nan), "points")):
        with pytest.raises(ValueError, match=f"`{name}`"):
            farthest_points(bad, 2)
    with pytest.raises(ValueError, match="`start`"):
        farthest_points(pts, 3, start=5000)
    # (4, 6) is not 8 points: the binding checks the columns itself, not only the wrapper
    from recon import _core

    with pytest.raises(ValueError, match="`points`"):
        _core.farthest_points(np.zeros((4, 6)), 2, 0)
    # min(k, n) for k = 0 is none, in both; k < 0 is named
    for fps in (farthest_points, farthest_points_numpy):
        for p in (pts, np.zeros((0, 3))):
            out = fps(p, 0)
            assert out.shape == (0,) and out.dtype == np.int64
        with pytest.raises(ValueError, match="`k`"):
            fps(pts, -1)


def test_tall_object_grasp_from_the_perception_cloud_lifts_it():
    """Alg. 1 on the bleach cleanser (25 cm tall), one noisy view, as the pipeline runs it.

    A top-down grasp at its centroid would put the palm 6 cm inside the object and the
    fingers swept through its top on the way in (it toppled); the planner must take it from
    the side or stop short, keep the finger path clear and give a liftable configuration.
    """
    from recon.gpis import GPIS
    from recon.perception import segment_object
    from recon.sim import Workcell
    from recon.sim.camera import depth_to_points, transform_points

    with Workcell("021_bleach_cleanser", seed=0, depth_noise=True) as wc:
        frame = wc.capture()
        depth = np.where(np.isfinite(frame.depth) & ~frame.robot_mask, frame.depth, np.inf)
        cloud = segment_object(transform_points(
            frame.world_from_camera, depth_to_points(depth, frame.intrinsics))).object_points
        gp = GPIS(kernel="se", length_scale=0.1, variance=2.0, noise=0.1)
        gp.fit(voxel_downsample(cloud, 0.01)[0])
        pose = gp.centroid_pose(gp.surface(resolution=0.01))
        grasp = plan_grasp(wc.kin, pose, cloud, frame.q, wc.table, GraspSettings(n_waypoints=10))
        assert grasp.success, grasp.reason
        # the palm (8 cm behind the pads) stays outside the true object at the grasp
        true = wc.object_mesh_ycb.copy()
        true.apply_transform(wc.world_from_object_true())
        g = wc.kin.gripper_pose(grasp.q_grasp)
        palm = g[:3, :3] @ np.array([[x, 0.0, -0.085] for x in (-0.04, 0.0, 0.04)]).T
        assert np.all(trimesh_signed_distance(true, palm.T + g[:3, 3]) < 0.0)
        z_before = wc.world_from_object_true()[2, 3]
        res = wc.execute_grasp(grasp.trajectory)
        assert res.success, res.reason
        assert res.lift_m >= 0.05
        assert wc.world_from_object_true()[2, 3] - z_before >= 0.05
        # the object was not knocked over on the way in: still upright in the gripper
        assert wc.world_from_object_true()[:3, 2] @ np.array([0.0, 0.0, 1.0]) > np.cos(0.35)


def trimesh_signed_distance(mesh, points):
    """trimesh's signed distance (> 0 inside) of (n, 3) points."""
    import trimesh

    return trimesh.proximity.signed_distance(mesh, np.asarray(points))


def test_box_sdf_matches_trimesh_and_its_gradient_finite_differences():
    import trimesh

    from recon.planning.grasp import _box_sdf

    rng = np.random.default_rng(3)
    rot = Rotation.random(random_state=4).as_matrix()
    centre, half = np.array([0.6, -0.2, 0.0]), np.array([0.05, 0.03, 0.12])
    pts = centre + rng.uniform(-0.25, 0.25, (300, 3))
    sd, grad = _box_sdf(pts, centre, rot, half)
    box = trimesh.creation.box(extents=2 * half)
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rot, centre
    box.apply_transform(transform)
    np.testing.assert_allclose(sd, -trimesh.proximity.signed_distance(box, pts), atol=1e-6)
    eps = 1e-6
    fd = np.stack([(_box_sdf(pts + eps * e, centre, rot, half)[0]
                    - _box_sdf(pts - eps * e, centre, rot, half)[0]) / (2 * eps)
                   for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(grad, fd, atol=1e-4)


def test_best_seed_is_the_cem_without_iterations(results):
    """The ablation starts from the same seeds under the same cost: the CEM keeps its
    incumbent, so recon-aware's entropy is never below best-seed's."""
    best, cem = results["best-seed"], results["recon-aware"]
    assert best.success and best.planner == "best-seed"
    assert len(best.history) == 1  # the seeds only, no CEM iteration
    assert cem.entropy >= best.entropy - 1e-9
    assert best.extras["n_seeds"] == cem.extras["n_seeds"]


def _ray_spacing_on_plane(stride: int, distance: float) -> float:
    """Distance between the two beam rays nearest the optical axis where they cross the plane
    z = distance (from the camera's own ray directions, not from the stride formula)."""
    from recon.raycast import Camera

    cam = Camera(525.0, 525.0, 320.0, 240.0, 640, 480, stride=stride)
    d = cam.directions()
    i, j = np.unravel_index(np.argmin(np.abs(d[..., 0]) + np.abs(d[..., 1])), d.shape[:2])
    a, b = d[i, j] * distance / d[i, j, 2], d[i, j + 1] * distance / d[i, j + 1, 2]
    return float(np.linalg.norm(a - b))


@pytest.mark.parametrize("radius, distance", [(0.035, 1.0), (0.035, 0.6), (0.12, 1.0)])
def test_beam_stride_puts_rays_denser_than_the_candidates(radius, distance):
    """A sphere's candidates (256 of its vertices) are about sqrt(area / 256) apart; the beam
    of the chosen stride is at least as dense there (rays_per_candidate = 1), one pixel more
    would not be (unless camera_stride caps it), and a large object keeps camera_stride."""
    from recon.planning.cost import CostSettings, beam_stride

    settings = CostSettings(camera_stride=8, rays_per_candidate=1.0, max_points=256)
    area = 4.0 * np.pi * radius**2
    spacing = np.sqrt(area / 256)
    stride = beam_stride(settings, 525.0, area, 5000, distance)
    assert 1 <= stride <= 8
    assert _ray_spacing_on_plane(stride, distance) <= spacing + 1e-12
    if stride < 8:
        assert _ray_spacing_on_plane(stride + 1, distance) > spacing
    if radius == 0.12:
        assert stride == 8  # 27 mm candidates: the default beam is already dense enough
    else:
        assert stride < 8  # a peach-sized object gets a finer beam
    # off: the fixed stride, whatever the object
    off = CostSettings(camera_stride=8, rays_per_candidate=0.0)
    assert beam_stride(off, 525.0, area, 5000, distance) == 8
    # fewer vertices than max_points: the candidates are the vertices, farther apart
    assert beam_stride(settings, 525.0, area, 64, distance) >= stride


@pytest.mark.parametrize("kwargs, name", [
    (dict(surface_area=float("nan")), "surface_area"), (dict(distance=0.0), "distance"),
    (dict(focal_px=-1.0), "focal_px"), (dict(n_vertices=0), "n_vertices")])
def test_beam_stride_rejects_bad_input_by_name(kwargs, name):
    from recon.planning.cost import CostSettings, beam_stride

    args = {**dict(focal_px=525.0, surface_area=0.01, n_vertices=100, distance=1.0), **kwargs}
    with pytest.raises(ValueError, match=name):
        beam_stride(CostSettings(), **args)
    with pytest.raises(ValueError, match="rays_per_candidate"):
        CostSettings(rays_per_candidate=-1.0)
