"""Tests of recon.sim: kinematics, camera model, view cone / table SDFs, workcell execution.

One shared Workcell (one PyBullet client) for the module keeps the wall time small.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pybullet as p
import pytest
import trimesh

from recon.sim import (
    PAPER_OBJECTS,
    BaxterKinematics,
    CameraIntrinsics,
    TableBox,
    ViewCone,
    Workcell,
    available_objects,
    depth_to_points,
    project_points,
    transform_points,
)
from recon.sim.assets import example_robot_data_share
from recon.sim.camera import (
    add_kinect_noise,
    look_at,
    opengl_projection,
    opengl_view,
    pixels_to_points,
    valid_depth_mask,
)
from recon.sim.testing import scripted_top_grasp

RIGHT_ARM = ["right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2"]


@pytest.fixture(scope="module")
def wc():
    cell = Workcell("003_cracker_box", seed=0)
    yield cell
    cell.close()


@pytest.fixture(scope="module")
def kin():
    k = BaxterKinematics()
    yield k
    k.close()


def _random_q(kin, rng, n):
    margin = 0.1 * (kin.upper - kin.lower)
    return rng.uniform(kin.lower + margin, kin.upper - margin, size=(n, 7))


# ---------------------------------------------------------------- kinematics
def test_right_arm_has_seven_joints_with_baxter_limits(kin):
    urdf = example_robot_data_share() / (
        "example-robot-data/robots/baxter_description/urdf/baxter.urdf"
    )
    root = ET.parse(urdf).getroot()
    limits = {
        j.get("name"): (float(j.find("limit").get("lower")), float(j.find("limit").get("upper")))
        for j in root.findall("joint")
        if j.get("type") == "revolute"
    }
    assert list(kin.joint_names) == RIGHT_ARM
    assert kin.lower.shape == kin.upper.shape == kin.q_home.shape == (7,)
    np.testing.assert_allclose(kin.lower, [limits[n][0] for n in RIGHT_ARM])
    np.testing.assert_allclose(kin.upper, [limits[n][1] for n in RIGHT_ARM])
    assert kin.within_limits(kin.q_home)


def test_forward_kinematics_matches_pybullet(wc):
    rng = np.random.default_rng(0)
    kin = wc.kin
    link = wc._index["link:right_gripper_base_link"]
    for q in _random_q(kin, rng, 5):
        for j, v in zip(wc._arm, q, strict=True):
            p.resetJointState(wc.robot_id, j, v, physicsClientId=wc.client_id)
        s = p.getLinkState(
            wc.robot_id, link, computeForwardKinematics=True, physicsClientId=wc.client_id
        )
        rot = np.asarray(p.getMatrixFromQuaternion(s[5])).reshape(3, 3)
        world_from_base = np.eye(4)
        world_from_base[:3, :3], world_from_base[:3, 3] = rot, s[4]
        expected = world_from_base @ kin.base_from_gripper
        np.testing.assert_allclose(kin.gripper_pose(q), expected, atol=2e-5)
    wc._set_arm(wc._q_target)


def test_jacobian_matches_pybullet_calculate_jacobian(kin):
    rng = np.random.default_rng(1)
    cid, rid = kin.client_id, kin.robot_id
    movable = kin._movable
    for q in _random_q(kin, rng, 4):
        for j, v in zip(kin.arm_joint_indices, q, strict=True):
            p.resetJointState(rid, int(j), float(v), physicsClientId=cid)
        full = [p.getJointState(rid, j, physicsClientId=cid)[0] for j in movable]
        link = kin.gripper_base_link
        s = p.getLinkState(rid, link, computeForwardKinematics=True, physicsClientId=cid)
        com_rot = np.asarray(p.getMatrixFromQuaternion(s[1])).reshape(3, 3)
        point = kin.gripper_pose(q)[:3, 3]
        local = com_rot.T @ (point - np.asarray(s[0]))  # in the link's COM frame
        lin, ang = p.calculateJacobian(
            rid,
            link,
            local.tolist(),
            full,
            [0.0] * len(full),
            [0.0] * len(full),
            physicsClientId=cid,
        )
        cols = [movable.index(int(j)) for j in kin.arm_joint_indices]
        expected = np.vstack([np.asarray(lin)[:, cols], np.asarray(ang)[:, cols]])
        np.testing.assert_allclose(kin.jacobian(q), expected, atol=1e-4)


def test_point_jacobians_match_finite_differences(kin):
    rng = np.random.default_rng(2)
    q = _random_q(kin, rng, 1)[0]
    eps = 1e-6
    tips_j = kin.jaw_tip_jacobians(q)
    _, _, sph_j = kin.collision_spheres(q)
    rot_j = kin.jacobian(q)[3:]
    for k in range(7):
        dq = np.zeros(7)
        dq[k] = eps
        d_tips = (kin.jaw_tips(q + dq) - kin.jaw_tips(q - dq)) / (2 * eps)
        np.testing.assert_allclose(tips_j[:, :, k], d_tips, atol=1e-6)
        d_sph = (kin.collision_spheres(q + dq)[0] - kin.collision_spheres(q - dq)[0]) / (2 * eps)
        np.testing.assert_allclose(sph_j[:, :, k], d_sph, atol=1e-6)
        r_plus, r_minus = kin.gripper_pose(q + dq)[:3, :3], kin.gripper_pose(q - dq)[:3, :3]
        omega = (r_plus - r_minus) / (2 * eps) @ kin.gripper_pose(q)[:3, :3].T
        np.testing.assert_allclose(rot_j[:, k], [omega[2, 1], omega[0, 2], omega[1, 0]], atol=1e-6)


def test_jaw_tips_straddle_gripper_origin_along_x(kin):
    q = kin.q_home
    pose = kin.gripper_pose(q)
    for finger in (0.0, 0.02, kin.finger_travel):
        tips = kin.jaw_tips(q, finger)
        np.testing.assert_allclose(tips.mean(axis=0), pose[:3, 3], atol=1e-12)
        gap = tips[0] - tips[1]
        np.testing.assert_allclose(gap / np.linalg.norm(gap), pose[:3, 0], atol=1e-12)
        assert np.linalg.norm(gap) == pytest.approx(2 * kin.jaw_half_gap(finger))
    # the gripper approach axis points from the wrist towards the jaws
    wrist = kin.link_pose(q, "right_wrist")[:3, 3]
    assert (pose[:3, 3] - wrist) @ pose[:3, 2] > 0.2
    with pytest.raises(ValueError, match="finger_position"):
        kin.jaw_tips(q, 1.0)


def test_collision_spheres_cover_the_arm_links(kin):
    q = kin.q_home
    centres, radii, jacs = kin.collision_spheres(q)
    assert centres.shape[1] == 3 and radii.shape == (len(centres),)
    assert jacs.shape == (len(centres), 3, 7)
    assert np.all(radii > 0.03)
    for link in ("right_upper_elbow", "right_upper_forearm", "right_wrist"):
        origin = kin.link_pose(q, link)[:3, 3]
        assert np.min(np.linalg.norm(centres - origin, axis=1)) < 1e-9
    gripper = kin.gripper_pose(q)[:3, 3]
    assert np.min(np.linalg.norm(centres - gripper, axis=1)) > 0.1  # no gripper spheres


def test_gripper_mesh_has_pads_at_the_jaw_tips(kin):
    mesh = kin.gripper_mesh()
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 0
    h = kin.jaw_half_gap()
    # rays along the jaw axis from the centre hit the pads at +-h
    locs, _, _ = mesh.ray.intersects_location(
        np.zeros((2, 3)), np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    )
    assert np.min(np.abs(locs[:, 0])) == pytest.approx(h, abs=1e-3)
    # nothing of the gripper between the pads
    assert not mesh.contains(np.array([[0.0, 0.0, 0.0], [0.5 * h, 0.0, 0.0]])).any()
    assert mesh.bounds[0, 2] < -0.1  # extends back to the wrist


def test_ik_recovers_reachable_poses(kin):
    rng = np.random.default_rng(3)
    for q in _random_q(kin, rng, 3):
        target = kin.gripper_pose(q)
        q_ik, err = kin.ik(target, q_seed=kin.q_home)
        assert kin.within_limits(q_ik)
        assert err < 1e-3
        np.testing.assert_allclose(kin.gripper_pose(q_ik)[:3, 3], target[:3, 3], atol=1e-3)
        np.testing.assert_allclose(kin.gripper_pose(q_ik)[:3, :3], target[:3, :3], atol=1e-2)


def test_ik_unreachable_reports_error_not_exception(kin):
    target = np.eye(4)
    target[:3, 3] = (3.0, 0.0, 0.0)
    q, err = kin.ik(target, restarts=1)
    assert kin.within_limits(q)
    assert err > 1.0
    with pytest.raises(ValueError, match="world_from_gripper_target"):
        kin.ik(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="q"):
        kin.gripper_pose(np.zeros(6))


# ---------------------------------------------------------------- camera
def test_project_unproject_round_trip():
    intr = CameraIntrinsics.from_fov(640, 480, 58.0, 45.0)
    rng = np.random.default_rng(4)
    pts = np.column_stack(
        [rng.uniform(-0.5, 0.5, 200), rng.uniform(-0.4, 0.4, 200), rng.uniform(0.5, 3.0, 200)]
    )
    pixels, depth = project_points(pts, intr)
    np.testing.assert_allclose(pixels_to_points(pixels, depth, intr), pts, atol=1e-12)
    # the FOV is Kinect's
    hx, hy = intr.half_fov
    assert np.degrees(2 * hx) == pytest.approx(58.0) and np.degrees(2 * hy) == pytest.approx(45.0)
    # depth image -> points -> pixels: each point lands on its pixel centre
    depth_img = rng.uniform(0.5, 3.0, (480, 640))
    depth_img[rng.random((480, 640)) < 0.1] = np.inf
    cloud = depth_to_points(depth_img, intr)
    rows, cols = np.nonzero(valid_depth_mask(depth_img, intr))
    uv, z = project_points(cloud, intr)
    np.testing.assert_allclose(uv, np.column_stack([cols, rows]), atol=1e-9)
    np.testing.assert_allclose(z, depth_img[rows, cols])
    with pytest.raises(ValueError, match="depth"):
        depth_to_points(np.zeros((10, 10)), intr)


def test_renderer_matches_pinhole_model():
    """Spheres rendered at known places appear where the intrinsics project them."""
    cid = p.connect(p.DIRECT)
    try:
        intr = CameraIntrinsics.from_fov(320, 240, 58.0, 45.0, near=0.4, far=3.5)
        world_from_camera = look_at(np.array([1.6, -0.25, 0.5]), np.array([0.66, -0.25, 0.0]))
        centres = np.array([[0.7, -0.1, 0.0], [0.6, -0.5, -0.1], [0.9, 0.0, 0.2]])
        radius = 0.03
        ids = []
        for c in centres:
            vis = p.createVisualShape(p.GEOM_SPHERE, radius=radius, physicsClientId=cid)
            ids.append(p.createMultiBody(0, -1, vis, c.tolist(), physicsClientId=cid))
        _, _, _, zbuf, seg = p.getCameraImage(
            intr.width,
            intr.height,
            opengl_view(world_from_camera),
            opengl_projection(intr),
            renderer=p.ER_TINY_RENDERER,
            physicsClientId=cid,
        )
        from recon.sim.camera import depth_buffer_to_metres

        depth = depth_buffer_to_metres(np.reshape(zbuf, (intr.height, intr.width)), intr)
        seg = np.reshape(seg, (intr.height, intr.width))
        cloud = transform_points(world_from_camera, depth_to_points(depth, intr))
        labels = seg[valid_depth_mask(depth, intr)]
        for body, c in zip(ids, centres, strict=True):
            pts = cloud[labels == body]
            assert len(pts) > 20
            # every back-projected point lies on its sphere
            np.testing.assert_allclose(np.linalg.norm(pts - c, axis=1), radius, atol=2e-3)
    finally:
        p.disconnect(cid)


def test_kinect_noise_grows_with_distance_and_is_seeded():
    depth = np.concatenate([np.full((100, 100), 0.8), np.full((100, 100), 2.5)])
    depth[0, 0] = np.inf
    a = add_kinect_noise(depth, np.random.default_rng(5))
    b = add_kinect_noise(depth, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert np.isinf(a[0, 0])
    near_err = np.std(a[1:100] - 0.8)
    far_err = np.std(a[100:] - 2.5)
    assert far_err > 3 * near_err
    assert near_err == pytest.approx(0.0012 + 0.0019 * 0.4**2, rel=0.3)
    q = add_kinect_noise(depth, np.random.default_rng(5), axial=False)
    assert len(np.unique(q[100:])) == 1 and abs(q[150, 0] - 2.5) < 0.02


# ---------------------------------------------------------------- geometry
def test_table_box_signed_distance_matches_trimesh():
    box = TableBox(centre=np.array([0.8, -0.2, -0.5]), half_extents=np.array([0.4, 0.6, 0.3]))
    ref = trimesh.creation.box(extents=2 * box.half_extents)
    ref.apply_translation(box.centre)
    rng = np.random.default_rng(6)
    pts = box.centre + rng.uniform(-1.0, 1.0, (300, 3))
    sd = box.signed_distance(pts)
    # trimesh: positive inside
    np.testing.assert_allclose(sd, -trimesh.proximity.signed_distance(ref, pts), atol=1e-6)
    grad = box.gradient(pts)
    eps = 1e-6
    num = np.stack(
        [
            (box.signed_distance(pts + eps * e) - box.signed_distance(pts - eps * e)) / (2 * eps)
            for e in np.eye(3)
        ],
        axis=1,
    )
    np.testing.assert_allclose(grad, num, atol=1e-5)
    assert box.top_z == pytest.approx(-0.2)


def test_view_cone_signed_distance_and_gradient():
    pose = look_at(np.array([1.6, -0.25, 0.5]), np.array([0.66, -0.25, 0.0]))
    cone = ViewCone(pose, half_angle=np.radians(20.0), near=0.5, far=2.0)
    axis = pose[:3, 2]
    apex = pose[:3, 3]
    # on the axis: distance to the nearer cap or the slant
    mid = apex + 1.2 * axis
    expected = -min(1.2 - 0.5, 2.0 - 1.2, 1.2 * np.sin(np.radians(20.0)))
    assert cone.signed_distance(mid[None])[0] == pytest.approx(expected)
    rng = np.random.default_rng(7)
    pts = apex + rng.uniform(-2.5, 2.5, (400, 3))
    sd = cone.signed_distance(pts)
    local = transform_points(np.linalg.inv(pose), pts)
    r = np.linalg.norm(local[:, :2], axis=1)
    inside = (local[:, 2] >= 0.5) & (local[:, 2] <= 2.0) & (r <= local[:, 2] * np.tan(0.349066))
    np.testing.assert_array_equal(sd < 0, inside)
    grad = cone.gradient(pts)
    np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 1.0, atol=1e-9)
    eps = 1e-6
    num = np.stack(
        [
            (cone.signed_distance(pts + eps * e) - cone.signed_distance(pts - eps * e)) / (2 * eps)
            for e in np.eye(3)
        ],
        axis=1,
    )
    smooth = np.abs(sd) > 1e-3
    agree = np.all(np.abs(grad - num) < 1e-4, axis=1)
    assert agree[smooth].mean() > 0.97  # kinks only on medial surfaces
    # stepping against the gradient by the distance lands on the boundary
    out = sd > 0
    proj = pts[out] - sd[out, None] * grad[out]
    np.testing.assert_allclose(cone.signed_distance(proj), 0.0, atol=1e-6)


# ---------------------------------------------------------------- workcell
def test_unknown_object_lists_valid_names(wc):
    with pytest.raises(ValueError, match="003_cracker_box") as info:
        Workcell("not_an_object")
    assert "valid names" in str(info.value)
    assert set(PAPER_OBJECTS) <= set(available_objects())
    with pytest.raises(ValueError, match="object_pose"):
        wc.reset_object("003_cracker_box", object_pose=np.array([np.nan, 0.0, 0.0]))


def test_capture_fields_and_scene(wc):
    wc.reset_object("003_cracker_box", seed=0)
    f = wc.capture()
    h, w = wc.camera_intrinsics.height, wc.camera_intrinsics.width
    assert (h, w) == (480, 640)
    assert f.rgb.shape == (h, w, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (h, w) and f.robot_mask.shape == (h, w) and f.robot_mask.dtype == bool
    assert f.q.shape == (7,)
    np.testing.assert_allclose(f.world_from_gripper, wc.kin.gripper_pose(f.q))
    np.testing.assert_allclose(f.world_from_camera, wc.world_from_camera)
    assert f.robot_mask.any() and f.object_mask_true.any()
    assert not (f.robot_mask & f.object_mask_true).any()
    # object rests on the table inside the placement region and the view cone
    obj = f.world_from_object_true
    lowest = (wc.object_mesh_ycb.vertices @ obj[:3, :3].T + obj[:3, 3])[:, 2].min()
    assert lowest == pytest.approx(wc.table.top_z, abs=5e-3)
    assert wc.view_cone.signed_distance(obj[:3, 3][None])[0] < 0
    # table points are on the table plane
    cloud = transform_points(f.world_from_camera, depth_to_points(f.depth, f.intrinsics))
    labels = f.object_mask_true[valid_depth_mask(f.depth, f.intrinsics)]
    obj_pts = cloud[labels]
    d = trimesh.proximity.ProximityQuery(_posed_mesh(wc, obj)).signed_distance(obj_pts[::10])
    assert np.max(np.abs(d)) < 2e-3  # object pixels back-project onto the true mesh


def _posed_mesh(wc, world_from_ycb):
    m = wc.object_mesh_ycb.copy()
    m.apply_transform(world_from_ycb)
    return m


def test_bad_trajectories_give_failure_results(wc):
    wc.reset_object("004_sugar_box", seed=1)
    bad = np.tile(wc.kin.upper + 0.5, (3, 1))
    res = wc.execute_grasp(bad)
    assert not res.success and "joint limits" in res.reason
    with pytest.raises(ValueError, match="trajectory"):
        wc.execute_grasp(np.full((2, 7), np.nan))
    with pytest.raises(ValueError, match="trajectory"):
        wc.execute_grasp(np.zeros((2, 6)))
    res = wc.execute_transition(np.tile(wc.kin.q_home, (2, 1)))
    assert not res.success and "no object attached" in res.reason
    # a "grasp" that closes on thin air fails with a reason
    res = wc.execute_grasp(wc.kin.q_home[None])
    assert not res.success and "jaws" in res.reason


@pytest.mark.parametrize("name", PAPER_OBJECTS)
def test_scripted_top_grasp_lifts_each_paper_object(wc, name):
    wc.reset_object(name, seed=11)
    z0 = wc.world_from_object_true()[2, 3]
    traj, reason = scripted_top_grasp(wc)
    assert traj is not None, reason
    res = wc.execute_grasp(traj, lift_height=0.10)
    assert res.success, res.reason
    assert res.lift_m >= 0.05
    assert wc.world_from_object_true()[2, 3] - z0 >= 0.05
    assert 0.0 < res.finger_position < wc.kin.finger_travel
    np.testing.assert_allclose(res.world_from_gripper_at_grasp, wc.kin.gripper_pose(res.q_grasp))


def test_transition_captures_rigidly_carried_object_and_place(wc):
    wc.reset_object("006_mustard_bottle", seed=2)
    traj, reason = scripted_top_grasp(wc)
    assert traj is not None, reason
    grasp = wc.execute_grasp(traj)
    assert grasp.success, grasp.reason
    q0 = wc.measured_q()
    start = wc.kin.gripper_pose(q0)
    waypoints = [q0]
    for s in (0.5, 1.0):
        goal = start.copy()
        goal[:3, 3] += s * np.array([0.0, 0.2, 0.08])
        q, err = wc.kin.ik(goal, q_seed=waypoints[-1])
        assert err < 5e-3
        waypoints.append(q)
    res = wc.execute_transition(np.array(waypoints), steps_between=2)
    assert res.success, res.reason
    assert len(res.frames) == 3 + 2 * 2
    times = [f.time for f in res.frames]
    assert np.all(np.diff(times) > 0)
    for f in res.frames:
        np.testing.assert_allclose(
            f.world_from_object_true, f.world_from_gripper @ grasp.gripper_from_ycb_true, atol=1e-4
        )
        assert f.robot_mask.any() and f.object_mask_true.sum() > 500
    np.testing.assert_allclose(res.frames[-1].q, waypoints[-1], atol=1e-4)
    placed = wc.place()
    assert placed.success, placed.reason
    assert not wc.attached
    obj = wc.world_from_object_true()
    lowest = (wc.object_mesh_ycb.vertices @ obj[:3, :3].T + obj[:3, 3])[:, 2].min()
    assert lowest == pytest.approx(wc.table.top_z, abs=0.01)
    assert not wc.place().success


def test_link_clearance_against_brute_force(kin):
    rng = np.random.default_rng(8)
    q = _random_q(kin, rng, 1)[0]
    table = TableBox(
        centre=np.array([0.8, -0.25, -0.55]), half_extents=np.array([0.45, 0.75, 0.39])
    )
    cloud = rng.uniform([0.3, -0.8, -0.2], [1.0, 0.3, 0.5], (500, 3))
    clear, jac = kin.link_clearance(q, table=table, points=cloud)
    centres, radii, _ = kin.collision_spheres(q)
    brute_cloud = np.linalg.norm(centres[:, None] - cloud[None], axis=2).min(axis=1) - radii
    box = trimesh.creation.box(extents=2 * table.half_extents)
    box.apply_translation(table.centre)
    brute_table = -trimesh.proximity.signed_distance(box, centres) - radii
    np.testing.assert_allclose(clear, np.minimum(brute_cloud, brute_table), atol=1e-6)
    eps = 1e-6
    for k in range(7):
        dq = np.zeros(7)
        dq[k] = eps
        num = (
            kin.link_clearance(q + dq, table, cloud)[0]
            - kin.link_clearance(q - dq, table, cloud)[0]
        ) / (2 * eps)
        np.testing.assert_allclose(jac[:, k], num, atol=1e-5)
    with pytest.raises(ValueError, match="table"):
        kin.link_clearance(q)


def test_lift_follows_a_straight_vertical_line_from_a_near_singular_grasp(wc):
    # a grasp configuration the planner produced for the bleach cleanser (wrist near its
    # limit, Jacobian nearly singular) from which global IK of the lifted pose failed by 19 cm
    q = np.array([1.134, 0.151, 1.327, 0.213, -1.753, 1.904, -0.579])
    kin = wc.kin
    start = kin.gripper_pose(q)
    path, err = wc._cartesian_lift(q, 0.10)
    assert err < 0.005
    assert np.all(path >= kin.lower - 1e-9) and np.all(path <= kin.upper + 1e-9)
    poses = np.array([kin.gripper_pose(x) for x in path])
    rise = poses[:, 2, 3] - start[2, 3]
    assert rise[-1] == pytest.approx(0.10, abs=0.005)
    assert np.all(np.diff(rise) > 0.0)  # monotone ascent
    # straight up: no sideways drift, orientation kept
    assert np.max(np.linalg.norm(poses[:, :2, 3] - start[:2, 3], axis=1)) < 0.005
    cos = (np.einsum("nij,ij->n", poses[:, :3, :3], start[:3, :3]) - 1.0) / 2.0
    assert np.max(np.arccos(np.clip(cos, -1.0, 1.0))) < 0.02
