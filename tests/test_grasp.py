"""Tests of Algorithm 1's candidates (recon.planning.grasp) and the antipodal sampler
(recon.planning.antipodal), issue 12.

Analytic cases without physics: a 20 cm cube (wider than the open jaws in every direction)
fails with a typed reason; antipodal candidates on a cylinder close across its diameter and
on a thin box across its thin side. End to end (slow, PyBullet): the pipeline's stages
"first_view" ... "grasp" (``examples/grasp_sweep.py``'s ``grasp_trial``) lift the power drill
at seeds 0-4 and the objects the principal axes alone could not grasp.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from recon.planning import GraspSettings, plan_grasp
from recon.planning.antipodal import AntipodalSettings, sample_antipodal
from recon.planning.grasp import _gripper_spheres
from recon.sim.geometry import TableBox

TOP = -0.16  # the workcell's table top (m)
TABLE = TableBox(centre=[0.85, -0.25, TOP - 0.385], half_extents=[0.45, 0.75, 0.385])
HALF_GAP = 0.06325  # open jaws: JAW_HALF_GAP_CLOSED + FINGER_TRAVEL
MAX_OPENING = 2 * HALF_GAP - 0.005


def _load_sweep():
    path = Path(__file__).resolve().parents[1] / "examples" / "grasp_sweep.py"
    spec = importlib.util.spec_from_file_location("grasp_sweep", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def kin():
    from recon.sim.kinematics import BaxterKinematics

    k = BaxterKinematics()
    yield k
    k.close()


def _surface(mesh: trimesh.Trimesh, variance: float = 0.0) -> trimesh.Trimesh:
    """A GPIS-like surface: subdivided mesh, outward vertex normals, a variance attribute."""
    verts, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, 0.006)
    out = trimesh.Trimesh(verts, faces, process=True)
    out.vertex_attributes["variance"] = np.full(len(out.vertices), variance)
    return out


def _resting(mesh: trimesh.Trimesh, x: float, y: float) -> trimesh.Trimesh:
    mesh = mesh.copy()
    mesh.apply_translation([x, y, TOP - mesh.bounds[0, 2] + 1e-3] - np.r_[mesh.centroid[:2], 0])
    return mesh


def _sample(surface: trimesh.Trimesh, **kw) -> list:
    return sample_antipodal(surface.vertices, surface.vertex_normals,
                            surface.vertex_attributes["variance"], surface.centroid,
                            _gripper_spheres(HALF_GAP), HALF_GAP, 0.0115, MAX_OPENING, TOP,
                            AntipodalSettings(**kw))


# ------------------------------------------------------------------------------------------
# analytic cases, no physics
# ------------------------------------------------------------------------------------------
def test_cube_wider_than_the_jaws_fails_with_a_typed_reason(kin):
    cube = _resting(trimesh.creation.box(extents=(0.2, 0.2, 0.2)), 0.68, -0.25)
    surface = _surface(cube)
    cloud = cube.sample(3000, seed=0)
    pose = np.eye(4)
    pose[:3, 3] = cube.centroid
    plan = plan_grasp(kin, pose, cloud, kin.q_home, TABLE, surface=surface)
    assert not plan.success
    assert len(plan.trajectory) == 0 and np.array_equal(plan.q_grasp, kin.q_home)
    assert plan.reason.startswith("no candidate fits the gripper")
    for f in range(3):  # every principal axis is named with its width
        assert f"axis {f}: object 0.2" in plan.reason
    assert "no antipodal pair" in plan.reason
    assert not any(a.get("success") for a in plan.attempts)


def test_antipodal_candidates_on_a_cylinder_close_across_its_diameter():
    can = _resting(trimesh.creation.cylinder(radius=0.033, height=0.10, sections=64), 0.66, -0.3)
    found = _sample(_surface(can))
    assert found
    axis_centre = can.centroid
    for c in found:
        assert abs(c.closing_axis[2]) < 0.1                       # horizontal closing
        assert c.width == pytest.approx(0.066, abs=0.004)          # the diameter
        off = c.centre - axis_centre
        assert np.linalg.norm(off[:2]) < 0.004                     # on the cylinder's axis
        assert c.centre[2] > TOP + 0.0185                          # the finger tips clear
        # both contacts within the friction cone of the closing line (outward normals)
        d = c.contacts[1] - c.contacts[0]
        radial = c.contacts - axis_centre
        radial[:, 2] = 0.0
        radial /= np.linalg.norm(radial, axis=1, keepdims=True)
        cos = np.cos(np.arctan(0.5))
        assert -radial[0] @ d / np.linalg.norm(d) >= cos
        assert radial[1] @ d / np.linalg.norm(d) >= cos
    costs = [c.cost for c in found]
    assert costs == sorted(costs)


def test_antipodal_candidates_on_a_thin_box_close_across_the_thin_side():
    box = _resting(trimesh.creation.box(extents=(0.04, 0.16, 0.10)), 0.66, -0.3)
    found = _sample(_surface(box, variance=0.2), n_candidates=5)
    assert found
    for c in found:
        assert abs(c.closing_axis[0]) > 0.95        # the 16 cm and the table-bound axes fail
        assert c.width == pytest.approx(0.04, abs=0.003)
        assert c.terms["variance"] == pytest.approx(1.0)
    # the best is the one nearest the centroid (all else equal)
    assert np.linalg.norm(found[0].centre[:2] - box.centroid[:2]) < 0.02


def test_antipodal_sampler_finds_nothing_on_a_cube_and_rejects_bad_normals():
    cube = _resting(trimesh.creation.box(extents=(0.2, 0.2, 0.2)), 0.68, -0.25)
    assert _sample(_surface(cube)) == []
    with pytest.raises(ValueError, match="normals"):
        sample_antipodal(np.zeros((4, 3)), np.zeros((3, 3)), None, np.zeros(3),
                         _gripper_spheres(HALF_GAP), HALF_GAP, 0.01, 0.1, None)


def test_grasp_rejects_bad_input(kin):
    can = _resting(trimesh.creation.cylinder(radius=0.033, height=0.10), 0.66, -0.3)
    pose = np.eye(4)
    pose[:3, 3] = can.centroid
    cloud = can.sample(500, seed=1)
    with pytest.raises(ValueError, match="q0"):
        plan_grasp(kin, pose, cloud, np.full(7, np.nan), TABLE)
    with pytest.raises(ValueError, match="world_from_object_est"):
        plan_grasp(kin, np.eye(3), cloud, kin.q_home, TABLE)
    with pytest.raises(ValueError, match="cloud_in_world"):
        plan_grasp(kin, pose, np.zeros((5, 2)), kin.q_home, TABLE)
    with pytest.raises(ValueError, match="surface"):
        plan_grasp(kin, pose, cloud, kin.q_home, TABLE, surface=np.zeros((3, 3)))
    far = pose.copy()
    far[:3, 3] = [3.0, 0.0, 0.0]  # out of reach -> typed failure naming the candidate
    out = plan_grasp(kin, far, np.zeros((0, 3)), kin.q_home, TABLE, GraspSettings(maxiter=20))
    assert not out.success
    assert out.reason.startswith("no feasible grasp for any candidate (cheapest: axis ")
    assert "grasp point" in out.reason


# ------------------------------------------------------------------------------------------
# end to end in the simulator (slow)
# ------------------------------------------------------------------------------------------
def _check_lifted(trial: dict) -> None:
    assert trial["plan"].success, trial["plan"].reason
    assert trial["success"], trial["reason"]
    assert trial["lift_m"] >= 0.05


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(5))
def test_power_drill_is_grasped_and_lifted(seed):
    trial = _load_sweep().grasp_trial("035_power_drill", seed)
    _check_lifted(trial)
    # the principal axes alone have no feasible candidate: an antipodal one won
    assert trial["plan"].axis_free == -1


@pytest.mark.slow
def test_standing_cracker_box_is_grasped_near_its_top():
    """Seed 2: 21 cm tall; the only axis that fits the jaws leaves the palm in its top."""
    trial = _load_sweep().grasp_trial("003_cracker_box", 2)
    _check_lifted(trial)


# ------------------------------------------------------------------------------------------
# a single view of a standing box: two faces whose PCA is degenerate (issue 12, realistic
# world, 003_cracker_box seeds 2 and 3)
# ------------------------------------------------------------------------------------------
BOX_DIMS = (0.072, 0.164, 0.213)   # a cracker box: thin, long, tall


def _standing_box_view(yaw: float, tilt: float, face: str = "end",
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What one view gives of a standing box: points of its top face and of one side face,
    the narrow ``"end"`` face (as the realistic world's camera saw 003_cracker_box at seeds
    2 and 3, ~4 times denser than the top) or the large ``"side"`` face (world frame); the
    box's true rotation; and an x_c* whose first two axes are rotated by ``tilt`` (rad) in
    the box's long-vertical plane (the PCA of the L-shaped cloud runs along its diagonal)."""
    rng = np.random.default_rng(0)
    t, length, h = BOX_DIMS
    top = np.column_stack([rng.uniform(-t / 2, t / 2, 800), rng.uniform(-length / 2,
                           length / 2, 800), np.full(800, h / 2)])
    height = rng.uniform(-h / 2 + 0.02, h / 2, 2800)              # the bottom edge occluded
    if face == "end":
        side = np.column_stack([rng.uniform(-t / 2, t / 2, 2800), np.full(2800, -length / 2),
                                height])
    else:
        side = np.column_stack([np.full(2800, -t / 2), rng.uniform(-length / 2, length / 2,
                                                                   2800), height])
    c, s = np.cos(yaw), np.sin(yaw)
    true_rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    origin = np.array([0.64, -0.33, TOP + h / 2])
    cloud = np.vstack([top, side]) @ true_rot.T + origin
    ct, st = np.cos(tilt), np.sin(tilt)
    # columns: the tilted "vertical", the tilted "long" axis, the thin axis (right-handed)
    est = np.column_stack([[0.0, st, ct], [0.0, ct, -st], [-1.0, 0.0, 0.0]])
    pose = np.eye(4)
    pose[:3, :3] = true_rot @ est
    pose[:3, 3] = cloud.mean(axis=0)
    return cloud, true_rot, pose


@pytest.mark.parametrize(("tilt", "face"), [(0.5, "end"), (0.6, "end"), (0.77, "end"),
                                             (0.5, "side")])
def test_box_axes_of_a_degenerate_two_face_view_are_upright(tilt, face):
    """x_c* tilted 29-44 degrees in the box's long-vertical plane (as the GPIS PCA of a
    standing cracker box came out in the realistic world): the box axes used for the
    closing axes are the upright box's, not x_c*'s; a frame that is already level is kept,
    and ``upright_box=False`` keeps x_c*'s."""
    from recon.planning.grasp import _box_axes

    cloud, true_rot, pose = _standing_box_view(yaw=0.4, tilt=tilt, face=face)
    axes = _box_axes(cloud, pose[:3, 3], pose[:3, :3], GraspSettings().level_angle)
    assert np.allclose(axes.T @ axes, np.eye(3), atol=1e-9) and np.linalg.det(axes) > 0
    for f in range(3):  # each box axis is one of the true box's, within 3 degrees
        assert np.max(np.abs(true_rot.T @ axes[:, f])) > np.cos(np.radians(3.0))
    level = _standing_box_view(yaw=0.4, tilt=0.0)[2][:3, :3]
    assert np.allclose(_box_axes(cloud, pose[:3, 3], level, 0.26), level, atol=1e-9)
    assert np.allclose(_box_axes(cloud, pose[:3, 3], pose[:3, :3], 0.26, upright=False),
                       pose[:3, :3], atol=1e-9)


def test_degenerate_view_of_a_standing_box_is_grasped_from_above_across_its_thin_side(kin):
    """x_c* tilted 29 degrees along the L of the top and end faces (003_cracker_box,
    realistic world, seed 2): the principal axis that climbed along the box (true width in
    the finger slab 0.20 m, the jaws open 0.126 m) won and the fingers landed on the box.
    The box is upright and stands on the table, so the plan closes horizontally across the
    thin side from above, with the palm clear of the top."""
    from recon.planning.grasp import _object_box

    cloud, true_rot, pose = _standing_box_view(yaw=0.4, tilt=0.5)
    centre, axes, half = _object_box(cloud, pose[:3, 3], pose[:3, :3], TABLE, GraspSettings())
    assert centre[2] - half[np.argmax(np.abs(axes[2]))] == pytest.approx(TOP, abs=1e-9)
    assert centre[2] + half[np.argmax(np.abs(axes[2]))] == pytest.approx(TOP + BOX_DIMS[2],
                                                                            abs=1e-3)
    plan = plan_grasp(kin, pose, cloud, kin.q_home, TABLE, GraspSettings(n_antipodal=0))
    assert plan.success, plan.reason
    won = [a for a in plan.attempts if a.get("success") and a["cost"] == plan.cost][0]
    closing = np.asarray(won["closing_axis"])
    assert abs(closing[2]) < 0.05                                     # horizontal
    assert abs(closing @ true_rot[:, 0]) > np.cos(np.radians(5.0))    # the thin axis
    assert won["approach"][2] < -0.99                                 # from above
    box_top = TOP + BOX_DIMS[2]
    assert box_top - won["grasp_point"][2] <= GraspSettings().palm_reach + 1e-6
