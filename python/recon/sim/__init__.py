"""Simulated Baxter workcell in PyBullet (issue 4).

Public names (see CONTRACTS): :class:`Workcell`, :class:`CameraIntrinsics`, :class:`ViewCone`,
:class:`TableBox`, :class:`BaxterKinematics`, :class:`Frame`, :class:`GraspResult`,
:class:`ExecutionResult`, :func:`depth_to_points` (also in :mod:`recon.sim.camera`).
"""

from .assets import PAPER_OBJECTS, available_objects
from .camera import CameraIntrinsics, depth_to_points, project_points, transform_points
from .geometry import TableBox, ViewCone
from .kinematics import BaxterKinematics
from .workcell import ExecutionResult, Frame, GraspResult, Workcell

__all__ = [
    "PAPER_OBJECTS",
    "BaxterKinematics",
    "CameraIntrinsics",
    "ExecutionResult",
    "Frame",
    "GraspResult",
    "TableBox",
    "ViewCone",
    "Workcell",
    "available_objects",
    "depth_to_points",
    "project_points",
    "transform_points",
]
