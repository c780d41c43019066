"""Tests for recon.viz: the Rerun recording of a run, read back with Rerun's own reader, and
``recon view`` (issue 15, items 4-6)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from netns import require_netns, run_isolated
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
    # the kinematic pose source: the fake world's poses are exact, so the recorded error is 0
    config = apply_overrides(load_config(), ["evaluation.n_samples=3000",
                                             "meshing.poisson_depth=6", "viz.record=true",
                                             "fusion.pose_source=kinematics"])
    return run_pipeline(config, "003_cracker_box", "viz-fake", 0, out,
                        world_factory=lambda *_: FakeWorld(0.0, []),
                        stages=replace_stage(STAGES, "grasp_plan", _grasp_plan_stub))


READ_BACK = """
import json, sys
from collections import defaultdict
from pathlib import Path
import rerun as rr
from fakes import FakeKinematics
import test_viz

FakeKinematics.gripper_pose = test_viz._gripper_pose
out = Path(sys.argv[1])
metrics = test_viz._recorded_run(out)
entities, steps, counts, scalars = set(), defaultdict(set), {}, defaultdict(list)
for chunk in rr.chunk.RrdReader(out / "recording.rrd").stream():
    batch = chunk.to_record_batch()
    entities.add(chunk.entity_path)
    for timeline in ("frame", "cem_iteration"):
        if timeline in batch.schema.names:
            steps[f"{chunk.entity_path} {timeline}"] |= set(batch.column(timeline).to_pylist())
    for column in ("Mesh3D:vertex_positions", "Points3D:positions"):
        if column in batch.schema.names and chunk.is_static:
            counts[chunk.entity_path] = len(batch.column(column)[0])
    if "Scalars:scalars" in batch.schema.names:
        scalars[chunk.entity_path] += [v[0] for v in batch.column("Scalars:scalars").to_pylist()]
print(json.dumps({"metrics": metrics, "entities": sorted(entities), "scalars": scalars,
                  "steps": {k: len(v) for k, v in steps.items()}, "counts": counts}))
"""

WEB = """
import json, socket, subprocess, sys, time, urllib.request
import psutil
with socket.socket() as s:
    s.bind(("127.0.0.1", 0)); port = s.getsockname()[1]
viewer = subprocess.Popen([sys.executable, "-m", "recon.cli", "view", sys.argv[1], "--web",
                           "--port", str(port)], stdout=subprocess.PIPE, text=True)
page, deadline = "", time.time() + 60
try:
    while time.time() < deadline and not page:
        try:
            page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5).read().decode()
        except OSError:
            time.sleep(0.5)
    procs = [viewer.pid, *(c.pid for c in psutil.Process(viewer.pid).children(recursive=True))]
    listening = set()
    for pid in procs:  # a short-lived helper process may be gone already
        try:
            conns = psutil.Process(pid).net_connections()
        except psutil.NoSuchProcess:
            continue
        listening |= {c.laddr.ip for c in conns if c.status == psutil.CONN_LISTEN}
    listening = sorted(listening)
finally:
    viewer.terminate()
    status = viewer.wait(timeout=20)
print(json.dumps({"page": page[:2000], "listening": listening, "status": status,
                  "banner": viewer.stdout.read()}))
"""


def _read_back(tmp_path):
    require_netns()
    pytest.importorskip("rerun")
    proc = run_isolated(READ_BACK, str(tmp_path / "run"), timeout=240)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return tmp_path / "run", json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return _read_back(tmp_path_factory.mktemp("viz"))


def test_recording_holds_the_runs_entities_and_timelines(recorded):
    out, res = recorded
    metrics = res["metrics"]
    assert metrics["success"], metrics["failure_reason"]
    assert "recording_errors" not in metrics
    expected = {"/world/table", "/world/first_view", "/world/object_points",
                "/world/gpis/surface", "/world/plan/chosen", "/world/plan/planned_visible",
                "/world/camera", "/world/camera/depth", "/world/camera/rgb", "/world/gripper",
                "/world/object_estimated", "/world/object_estimated/model",
                "/world/object_true", "/world/executed_path",
                "/plan/entropy", "/tracking/error_mm", "/ycb/ground_truth",
                "/ycb/reconstruction", "/ycb/reconstruction_closed", "/ycb/gpis_surface",
                "/ycb/fused_points"}
    expected |= {f"/world/plan/candidates/{i}" for i in range(N_SEEDS)}
    expected |= {f"/world/plan/elites/{i}" for i in range(N_ELITES)}
    assert expected <= set(res["entities"])
    steps = res["steps"]
    # the fake robot captures the first view, the lifted view and the transport frames of the
    # capture policy (equal frames by default)
    from recon.capture import CaptureSettings

    n_camera = 2 + CaptureSettings().n_frames
    for entity in ("/world/camera", "/world/camera/depth", "/world/camera/rgb"):
        assert steps[f"{entity} frame"] == n_camera
    for entity in ("/world/gripper", "/world/object_estimated", "/world/object_estimated/model",
                   "/tracking/error_mm"):
        assert steps[f"{entity} frame"] == n_camera - 1  # in the hand: all but the first
    assert steps["/plan/entropy cem_iteration"] == N_ITERATIONS
    assert steps["/world/plan/elites/0 cem_iteration"] == N_ITERATIONS
    assert res["scalars"]["/plan/entropy"] == [10.0, 11.0, 12.0]  # -best of the history
    # the fake object never slips: believed and true object poses agree at every frame
    assert max(res["scalars"]["/tracking/error_mm"]) < 1e-6


def test_recorded_meshes_match_the_runs_ply_files(recorded):
    out, res = recorded
    counts = res["counts"]
    for entity, ply in (("/ycb/reconstruction", "reconstruction.ply"),
                        ("/ycb/reconstruction_closed", "reconstruction_closed.ply"),
                        ("/ycb/gpis_surface", "gpis_surface.ply"),
                        ("/ycb/fused_points", "fused_points.ply")):
        loaded = trimesh.load(out / ply, process=False)
        assert counts[entity] == len(loaded.vertices) > 100, entity
    assert counts["/world/object_points"] == res["metrics"]["n_segmented_points"]


def test_web_viewer_answers_on_localhost_only(recorded):
    out, _ = recorded
    proc = run_isolated(WEB, str(out), timeout=120)
    assert proc.returncode == 0, proc.stderr[-4000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "Rerun" in res["page"] and "<html" in res["page"].lower()
    assert res["listening"] == ["127.0.0.1"]  # the web server and its gRPC proxy
    assert "http://127.0.0.1:" in res["banner"]


def test_view_without_a_recording_or_without_the_extra_says_what_to_do(tmp_path, capsys,
                                                                       monkeypatch):
    assert main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no recording.rrd" in err and "recon run --record" in err
    (tmp_path / "recording.rrd").write_bytes(b"")
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if the viz extra were absent
    assert main(["view", str(tmp_path)]) == 2
    assert 'pip install "recon-trajopt[viz]"' in capsys.readouterr().err
    status = main(["run", "--object", "003_cracker_box", "--planner", "direct", "--out",
                   str(tmp_path / "r"), "--record"], run_fn=lambda *a: {"success": True})
    assert status == 2
    assert "viz extra" in capsys.readouterr().err


def test_recording_is_off_by_default_and_a_failed_recorder_never_fails_the_run(tmp_path):
    from recon.pipeline import _record

    class Broken:
        def after_stage(self, stage, run):
            raise OSError("disk full")

        def close(self):
            raise OSError("disk full")

    from recon.pipeline import RunState

    run = RunState(load_config(), "x", "direct", 0, tmp_path)
    _record(Broken(), "gpis", run)
    _record(Broken(), None, run)
    assert run.metrics["recording_errors"] == ["gpis: OSError: disk full",
                                               "close: OSError: disk full"]
    assert load_config().viz.record is False
