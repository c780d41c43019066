"""What the pipeline needs from a robot, a depth camera and a planner (``typing.Protocol``).

The pipeline (:mod:`recon.pipeline`) talks to the world only through these protocols, so what
it sees is what a physical robot gives: encoder readings, believed camera extrinsics, depth
frames. The PyBullet workcell implements them in :mod:`recon.sim.adapters`
(:class:`~recon.sim.adapters.SimRobot`, :class:`~recon.sim.adapters.SimCamera`); what only a
simulator knows (the true object pose, segmentation masks, the object's mesh) lives in
:class:`~recon.sim.adapters.SimTruth`, which only the simulator, evaluation and test helpers
use. A real backend (e.g. ROS 2 with a physical arm and an RGB-D camera) implements the same
protocols: see ARCHITECTURE.md.

All poses are believed values: ``world_from_camera`` is the calibration the robot trusts,
``world_from_gripper`` is forward kinematics of the encoder readings.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    import trimesh

    from recon.planning.base import PlanResult, TransitionProblem

__all__ = [
    "DepthCamera",
    "DepthFrame",
    "GraspOutcome",
    "Kinematics",
    "MotionOutcome",
    "Planner",
    "Robot",
    "Workspace",
]


@dataclass
class DepthFrame:
    """One RGB-D capture as a robot system reports it (no simulator truth).

    Attributes
    ----------
    rgb : (H, W, 3) uint8, or None when the capture was asked for without colour (a
        simulator then skips its colour render; a real camera may fill it anyway)
    depth : (H, W) float64, metres along the optical axis; inf = no return
    robot_mask : (H, W) bool
        Pixels the robot's own tracker/self-filter attributes to the robot.
    world_from_camera : (4, 4) float64, believed camera pose (OpenCV frame)
    intrinsics : object with fx, fy, cx, cy, width, height, near, far
    world_from_gripper : (4, 4) float64, forward kinematics of the joint readings ``q``
    q : (7,) float64, radians, joint readings at capture time
    time : float, seconds since the world started
    index : int, capture counter (0, 1, ...), the key under which a simulator logs its truth
    """

    rgb: np.ndarray | None
    depth: np.ndarray
    robot_mask: np.ndarray
    world_from_camera: np.ndarray
    intrinsics: Any
    world_from_gripper: np.ndarray
    q: np.ndarray
    time: float
    index: int


@dataclass
class GraspOutcome:
    """What a robot reports after approaching, closing the gripper and lifting.

    Attributes
    ----------
    success : bool, the gripper holds the object after the lift
    reason : str, ``"ok"`` or why not
    q_grasp : (7,) float64 or None, joint readings when the gripper closed
    world_from_gripper_at_grasp : (4, 4) float64 or None, believed gripper pose then
    finger_position : float, metres per jaw after closing
    """

    success: bool
    reason: str
    q_grasp: np.ndarray | None = None
    world_from_gripper_at_grasp: np.ndarray | None = None
    finger_position: float = float("nan")


@dataclass
class MotionOutcome:
    """What a robot reports after executing a joint trajectory while the camera records."""

    success: bool
    reason: str
    frames: list[DepthFrame]


@runtime_checkable
class Kinematics(Protocol):
    """The arm model the planners use (``recon.sim.BaxterKinematics`` implements it)."""

    lower: np.ndarray
    upper: np.ndarray

    def gripper_pose(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) world_from_gripper at joint angles q (7,)."""
        ...

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, 7) gripper Jacobian (linear; angular) in the world frame."""
        ...

    def collision_spheres(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres (s, 3), radii (s,), Jacobians (s, 3, 7) of the arm's collision spheres."""
        ...

    def ik(self, world_from_gripper: np.ndarray, q_seed: np.ndarray | None = None
           ) -> tuple[np.ndarray, float]:
        """Joint angles reaching a gripper pose and the remaining position error (m)."""
        ...

    def gripper_mesh(self, finger_position: float | None = None) -> trimesh.Trimesh:
        """The gripper's mesh in the gripper frame (occluder of the ray casting)."""
        ...


@runtime_checkable
class Robot(Protocol):
    """An arm with a parallel gripper: joint readings, kinematics, motion, grasping."""

    @property
    def kinematics(self) -> Kinematics:
        """The arm model (forward kinematics, Jacobians, IK, collision spheres)."""
        ...

    def joint_state(self) -> np.ndarray:
        """(7,) float64, radians: the current joint readings (encoders)."""
        ...

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) believed world_from_gripper at joint angles q."""
        ...

    def open_gripper(self) -> None:
        """Open the jaws fully."""
        ...

    def close_gripper(self) -> float:
        """Close the jaws (until they meet resistance); returns the finger position (m)."""
        ...

    def execute_grasp(self, trajectory: np.ndarray, lift_height: float) -> GraspOutcome:
        """Open, follow ``trajectory`` (H, 7), close, lift ``lift_height`` m straight up."""
        ...

    def execute(self, trajectory: np.ndarray, camera: DepthCamera,
                capture: np.ndarray, colour: np.ndarray | None = None) -> MotionOutcome:
        """Follow ``trajectory`` (M, 7) carrying the object; ``camera`` records a frame after
        reaching waypoint m wherever ``capture[m]`` (M,) bool is set (see
        :func:`recon.capture.capture_schedule`), as ``camera.capture(colour=colour[m])``
        ((M,) bool; default colour everywhere)."""
        ...


@runtime_checkable
class DepthCamera(Protocol):
    """A calibrated RGB-D camera fixed in the workcell."""

    @property
    def intrinsics(self) -> Any:
        """Pinhole intrinsics (fx, fy, cx, cy, width, height, near, far)."""
        ...

    @property
    def world_from_camera(self) -> np.ndarray:
        """(4, 4) float64: the believed extrinsic calibration."""
        ...

    def capture(self, colour: bool = True) -> DepthFrame:
        """One frame now; ``colour=False``: the caller needs no colour image (``rgb`` may be
        None)."""
        ...


@runtime_checkable
class Workspace(Protocol):
    """What the robot system knows of its surroundings (believed geometry)."""

    @property
    def table(self) -> Any:
        """The table as a box (``signed_distance``, ``gradient``, ``top_z``)."""
        ...

    @property
    def view_cone(self) -> Any:
        """Region the camera sees (``signed_distance``, ``gradient``, ``contains``)."""
        ...


@runtime_checkable
class Planner(Protocol):
    """A transition planner (see :mod:`recon.planning.registry` for how to add one)."""

    name: str

    def plan(self, problem: TransitionProblem, seed: int = 0) -> PlanResult:
        """A joint trajectory from ``problem.q_start`` to the goal, deterministic per seed."""
        ...
