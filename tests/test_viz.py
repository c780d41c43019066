"""Tests for recon.viz: the Rerun recording of a run, read back with Rerun's own reader, and
``recon view`` (issue 15, items 4-6)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import urllib.request
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import trimesh
from test_pipeline import _grasp_plan_stub

from recon.cli import main
from recon.config import apply_overrides, load_config
from recon.pipeline import STAGES, replace_stage, run_pipeline

N_SEEDS, N_ITERATIONS, N_ELITES = 5, 3, 2


class _SeedPlanner:
    """A planner whose result holds seed trajectories and CEM elites, as recon-aware's does."""

    name = "viz-fake"

    def __init__(self, settings):
        pass

    def plan(self, problem, seed=0):
        from recon.planning import PlanResult

        rng = np.random.default_rng(seed)
        seeds = rng.normal(size=(N_SEEDS, 9 * 7))
        history = [{"iteration": i, "best": -10.0 - i, "mean": -9.0 - i,
                    "elites": seeds[:N_ELITES] * (1 + i)} for i in range(N_ITERATIONS)]
        return PlanResult(True, "", seeds[0].reshape(9, 7), entropy=-history[-1]["best"],
                          visible_indices=np.arange(30), history=history,
                          extras={"seed_trajectories": seeds})


def _gripper_pose(self, q):
    """A stand-in forward kinematics for the fake arm: the gripper at 0.1 q[:3] + offset."""
    pose = np.eye(4)
    pose[:3, 3] = 0.1 * np.asarray(q)[:3] + [0.6, -0.3, 0.4]
    return pose


def _recorded_run(out: Path) -> dict:
    from fakes import FakeWorld

    from recon.planning import register_planner

    register_planner("viz-fake", _SeedPlanner, replace=True)
    config = apply_overrides(load_config(), ["evaluation.n_samples=3000",
                                             "meshing.poisson_depth=6", "viz.record=true"])
    return run_pipeline(config, "003_cracker_box", "viz-fake", 0, out,
                        world_factory=lambda *_: FakeWorld(0.0, []),
                        stages=replace_stage(STAGES, "grasp_plan", _grasp_plan_stub))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    pytest.importorskip("rerun")
    from fakes import FakeKinematics

    out = tmp_path_factory.mktemp("viz") / "run"
    mp = pytest.MonkeyPatch()
    mp.setattr(FakeKinematics, "gripper_pose", _gripper_pose)
    try:
        metrics = _recorded_run(out)
    finally:
        mp.undo()
    return out, metrics
