"""A small fake world that implements the pipeline's protocols (recon.interfaces) by
construction: a composite object (box + ball) in a gripper that turns it in front of a camera,
rendered by trimesh ray casting. The pipeline must fuse in the gripper frame and evaluate in
the ycb frame, so a frame mistake shows up as a large error.

``push`` (m) shifts the object in the jaws while they close, so that the first view no longer
matches the in-hand frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation
from test_reconstruct import look_at

from recon.interfaces import DepthFrame, GraspOutcome, MotionOutcome


@dataclass
class Intrinsics:
    fx: float = 300.0
    fy: float = 300.0
    cx: float = 100.0
    cy: float = 80.0
    width: int = 200
    height: int = 160
    near: float = 0.1
    far: float = 3.0


def composite_object() -> trimesh.Trimesh:
    box = trimesh.creation.box((0.07, 0.05, 0.10))
    ball = trimesh.creation.icosphere(3, radius=0.028)
    ball.apply_translation([0.03, 0.02, 0.03])
    obj = trimesh.util.concatenate([box, ball])
    obj.apply_translation([0, 0, -obj.bounds[0, 2]])  # ycb frame: resting on z = 0
    return obj


class Table:
    """The believed table; ``error`` (m) puts its top that far below the true one."""

    top_z = 0.0

    def __init__(self, error: float = 0.0) -> None:
        self.error = error

    def signed_distance(self, points):
        return np.asarray(points)[:, 2] + self.error


class FakeKinematics:
    """Just enough of an arm for the transition problem; the fake planner ignores it."""

    joint_names = tuple(f"right_j{i}" for i in range(7))
    lower = np.full(7, -3.0)
    upper = np.full(7, 3.0)

    def __init__(self, gripper_mesh: trimesh.Trimesh) -> None:
        self._gripper = gripper_mesh

    def gripper_mesh(self, finger_position=None):
        return self._gripper.copy()

    def gripper_pose(self, q):
        raise NotImplementedError("the fake arm has no kinematics")

    jacobian = collision_spheres = ik = gripper_pose


@dataclass
class FakeTruth:
    obj: trimesh.Trimesh
    world_from_ycb: dict[int, np.ndarray] = field(default_factory=dict)

    def ground_truth_mesh(self):
        return self.obj.copy()


class FakeScene:
    """The state shared by the fake robot and camera: gripper and object poses."""

    def __init__(self, push: float) -> None:
        self.obj = composite_object()
        self.gripper = trimesh.creation.box((0.03, 0.09, 0.07))
        self.gripper.apply_translation([0, 0, -0.036])  # behind the jaw tips (-z)
        self.table_mesh = trimesh.creation.box((1.5, 1.5, 0.02))
        self.table_mesh.apply_translation([0.7, -0.2, -0.01])
        self.world_from_ycb = np.eye(4)
        self.world_from_ycb[:3, :3] = Rotation.from_euler("z", 20, degrees=True).as_matrix()
        self.world_from_ycb[:3, 3] = [0.7, -0.2, 0.0]
        self.grasp_pose = np.eye(4)
        self.grasp_pose[:3, :3] = np.column_stack([[1, 0, 0], [0, -1, 0], [0, 0, -1]])
        self.grasp_pose[:3, 3] = [0.7, -0.2, 0.085]
        self.gripper_from_ycb = np.linalg.inv(self.grasp_pose) @ self.world_from_ycb
        self.gripper_from_ycb[1, 3] += push  # along the jaw fingers
        self.world_from_gripper = np.eye(4)
        self.world_from_gripper[:3, 3] = [0.5, -0.5, 0.6]
        self.camera_pose = look_at(np.array([1.25, -0.2, 0.32]), np.array([0.7, -0.2, 0.15]))


class FakeCamera:
    def __init__(self, scene: FakeScene, truth: FakeTruth) -> None:
        self._scene, self._truth, self._count = scene, truth, 0

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics()

    @property
    def world_from_camera(self) -> np.ndarray:
        return self._scene.camera_pose.copy()

    def capture(self, colour: bool = True) -> DepthFrame:
        sc, intr = self._scene, Intrinsics()
        u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
        d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy,
                      np.ones(u.shape)], -1).reshape(-1, 3)
        dirs = d / np.linalg.norm(d, axis=1, keepdims=True) @ sc.camera_pose[:3, :3].T
        parts = [sc.obj.copy().apply_transform(sc.world_from_ycb),
                 sc.gripper.copy().apply_transform(sc.world_from_gripper), sc.table_mesh]
        scene = trimesh.util.concatenate(parts)
        origins = np.repeat(sc.camera_pose[:3, 3][None], len(dirs), axis=0)
        locs, rays, tris = scene.ray.intersects_location(origins, dirs, multiple_hits=False)
        depth = np.full(len(dirs), np.inf)
        depth[rays] = (locs - sc.camera_pose[:3, 3]) @ sc.camera_pose[:3, 2]
        n_obj = len(parts[0].faces)
        robot = np.zeros(len(dirs), bool)
        robot[rays] = (tris >= n_obj) & (tris < n_obj + len(parts[1].faces))
        shape = (intr.height, intr.width)
        rgb = np.zeros((*shape, 3), np.uint8)
        rgb[..., 0] = np.where(np.isfinite(depth), 200, 20).reshape(shape)
        index, self._count = self._count, self._count + 1
        self._truth.world_from_ycb[index] = sc.world_from_ycb.copy()
        return DepthFrame(rgb, depth.reshape(shape), robot.reshape(shape),
                          sc.camera_pose.copy(), intr, sc.world_from_gripper.copy(),
                          np.zeros(7), 0.0, index)


class FakeRobot:
    lift = 0.25  # metres above the grasp pose after grasping

    def __init__(self, scene: FakeScene) -> None:
        self._scene = scene
        self.kinematics = FakeKinematics(scene.gripper)

    def joint_state(self):
        return np.zeros(7)

    def forward_kinematics(self, q):
        return self._scene.world_from_gripper.copy()

    def open_gripper(self):
        pass

    def close_gripper(self):
        return 0.02

    def execute_grasp(self, trajectory, lift_height):
        sc = self._scene
        lifted = sc.grasp_pose.copy()
        lifted[2, 3] += self.lift
        sc.world_from_gripper = lifted
        sc.world_from_ycb = lifted @ sc.gripper_from_ycb
        return GraspOutcome(True, "ok", np.zeros(7), sc.grasp_pose.copy(), 0.02)

    def execute(self, trajectory, camera, capture, colour=None):
        sc, frames = self._scene, []
        lifted = sc.world_from_gripper.copy()
        for k in np.nonzero(capture)[0]:
            turn = np.eye(4)
            turn[:3, :3] = Rotation.from_euler(
                "zx", [k * 45.0, 35.0 * np.sin(k)], degrees=True).as_matrix()
            sc.world_from_gripper = lifted @ turn
            sc.world_from_ycb = sc.world_from_gripper @ sc.gripper_from_ycb
            frames.append(camera.capture(colour=colour is None or bool(colour[k])))
        return MotionOutcome(True, "ok", frames)


@dataclass
class Workspace:
    table: Table
    view_cone: object


class FakeWorld:
    def __init__(self, push: float, closed: list[bool]) -> None:
        scene = FakeScene(push)
        self.truth = FakeTruth(scene.obj)
        self.robot = FakeRobot(scene)
        self.camera = FakeCamera(scene, self.truth)
        self.workspace = Workspace(Table(), object())
        self._closed = closed

    def close(self) -> None:
        self._closed.append(True)
