"""Simulated Baxter workcell in PyBullet: the *true* world (robot, table, object, camera).

Public names: :class:`Workcell`, :class:`CameraIntrinsics`, :class:`ViewCone`,
:class:`TableBox`, :class:`BaxterKinematics`, :class:`Frame`, :class:`GraspResult`,
:class:`ExecutionResult`, :class:`WorldSettings`, and the adapters
:class:`SimRobot`, :class:`SimCamera` (what the pipeline sees) and :class:`SimTruth` (what only
the simulator and evaluation see). Names are imported on first use, so ``import recon.sim``
(and :mod:`recon.config`) does not load PyBullet.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "PAPER_OBJECTS": "assets",
    "available_objects": "assets",
    "CameraIntrinsics": "camera",
    "depth_to_points": "camera",
    "project_points": "camera",
    "transform_points": "camera",
    "TableBox": "geometry",
    "ViewCone": "geometry",
    "BaxterKinematics": "kinematics",
    "ExecutionResult": "workcell",
    "Frame": "workcell",
    "GraspResult": "workcell",
    "Workcell": "workcell",
    "WorldSettings": "settings",
    "SimCamera": "adapters",
    "SimRobot": "adapters",
    "SimTruth": "adapters",
    "SimWorld": "adapters",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'recon.sim' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"recon.sim.{_WHERE[name]}"), name)
    globals()[name] = value
    return value
