"""Tests for recon.backends: sweeps on a real Ray (issue 15, items 1, 2 and 7; issue 16, item 7).

Every test that starts Ray runs its driver in a network namespace of its own where loopback is
the only interface (tests/netns.py), so Ray, which picks the machine's primary address by
itself, can only ever talk to 127.0.0.1. Each is bounded in time and shuts its Ray down.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
from netns import isolated_env, require_netns, run_isolated

from recon.backends import RaySettings, _host_port
from recon.experiment import run_sweep

pytestmark = pytest.mark.slow

OBJECTS = ["003_cracker_box", "055_baseball"]
PLANNERS = ["recon-aware", "direct"]
KILLED = "055_baseball__direct__seed0"


def kill_once_run(config, object_name, planner, seed, out_dir):
    """fake_run, logging the node it ran on; the first attempt of KILLED writes its pid to
    RECON_TEST_MARKER and waits to be killed (the driver script SIGKILLs that worker)."""
    import ray
    from test_experiment import fake_run

    run_id = f"{object_name}__{planner}__seed{seed}"
    node = ray.get_runtime_context().get_node_id()
    with open(os.environ["RECON_TEST_NODES"], "a") as fh:
        fh.write(f"{run_id} {node} {os.getpid()}\n")
    marker = Path(os.environ["RECON_TEST_MARKER"])
    if run_id == KILLED and not marker.exists():
        marker.write_text(str(os.getpid()))
        time.sleep(120)
    return fake_run(config, object_name, planner, seed, out_dir)


def slow_run(config, object_name, planner, seed, out_dir):
    """fake_run after 1.5 s. With RECON_TEST_GATE set, every run after the first two also waits
    (up to 60 s) for that file, which the driver creates once the interrupted sweep has
    returned, so the last runs cannot all finish before the interruption (in two full CI runs
    they did) and none is finishing while it is cancelled."""
    from test_experiment import fake_run

    time.sleep(1.5)
    gate = os.environ.get("RECON_TEST_GATE")
    if gate:
        started = Path(gate + ".started")
        started.mkdir(exist_ok=True)
        (started / f"{object_name}__{planner}__seed{seed}").touch()
        if len(list(started.iterdir())) > 2:
            t0 = time.time()
            while not Path(gate).exists() and time.time() - t0 < 60:
                time.sleep(0.05)
    return fake_run(config, object_name, planner, seed, out_dir)


def _without_timings(rows):
    return [{k: v for k, v in r.items() if k not in ("timings_s", "run_dir")} for r in rows]


def _summary(result) -> dict:
    return {"rows": _without_timings(result.rows), "executed": len(result.executed),
            "skipped": len(result.skipped)}


LOCAL_RAY = """
import json, sys, time
from recon.config import Config
from recon.experiment import run_sweep
from test_experiment import fake_run
from test_backends import OBJECTS, PLANNERS, _summary
out = sys.argv[1]
kw = dict(objects=OBJECTS, planners=PLANNERS, seeds=2, run_fn=fake_run, progress=False,
          report=False)
t0 = time.time()
ray_result = run_sweep(Config(), out + "/ray", backend="ray", **kw)
t_ray = time.time() - t0
local = run_sweep(Config(), out + "/local", jobs=2, **kw)
print(json.dumps({"ray": _summary(ray_result), "local": _summary(local), "t_ray": t_ray}))
"""


def test_local_ray_sweep_gives_the_local_backends_metrics(tmp_path):
    """A local Ray started by the backend (127.0.0.1, no dashboard) runs the sweep; its run
    folders and metrics equal those of the local process pool, timings aside."""
    require_netns()
    pytest.importorskip("ray")
    proc = run_isolated(LOCAL_RAY, str(tmp_path), timeout=240)
    assert proc.returncode == 0, proc.stderr[-4000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["ray"]["executed"] == res["local"]["executed"] == 8
    assert res["ray"]["rows"] == res["local"]["rows"]
    assert sum(r["success"] for r in res["ray"]["rows"]) == 6  # fake_run fails direct seed1
    for run in (tmp_path / "ray" / "runs").iterdir():
        local = tmp_path / "local" / "runs" / run.name
        assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in local.iterdir())
        if (run / "reconstruction.ply").exists():
            assert (run / "reconstruction.ply").read_bytes() == (
                local / "reconstruction.ply").read_bytes()
    assert not list((tmp_path / "ray" / "runs").glob(".tmp-*"))


CLUSTER = """
import json, os, signal, sys, threading, time
from pathlib import Path
from ray.cluster_utils import Cluster
from recon.cli import main
from test_backends import OBJECTS, PLANNERS, kill_once_run, slow_run
# Ctrl-C semantics even when started from a shell that ignores SIGINT (background jobs)
signal.signal(signal.SIGINT, signal.default_int_handler)
out = sys.argv[1]
marker = Path(os.environ["RECON_TEST_MARKER"])
killed = {}

def killer():
    while not marker.exists():
        time.sleep(0.1)
    time.sleep(0.5)
    pid = int(marker.read_text())
    os.kill(pid, signal.SIGKILL)
    killed["pid"] = pid

node_args = dict(num_cpus=1, object_store_memory=80 * 2**20)
t0 = time.time()
cluster = Cluster(initialize_head=True,
                  head_node_args=dict(include_dashboard=False, **node_args))
try:
    cluster.add_node(**node_args)
    cluster.wait_for_nodes()
    t_up = time.time() - t0
    threading.Thread(target=killer, daemon=True).start()
    argv = ["experiment", "--backend", "ray", "--address", cluster.address, "--objects",
            *OBJECTS, "--planners", *PLANNERS, "--seeds", "2", "--no-progress",
            "--set", "ray.max_retries=2"]
    first = main([*argv, "--out", out + "/sweep"], run_fn=kill_once_run)
    stamps = {p.parent.name: p.stat().st_mtime_ns
              for p in Path(out, "sweep", "runs").glob("*/metrics.json")}
    t_resume = time.time()
    again = main([*argv, "--out", out + "/sweep"], run_fn=kill_once_run)
    t_resume = time.time() - t_resume
    after = {p.parent.name: p.stat().st_mtime_ns
             for p in Path(out, "sweep", "runs").glob("*/metrics.json")}
    shared = main([*argv, "--out", out + "/shared", "--shared-output"], run_fn=kill_once_run)
    # Ctrl-C once two runs are written: the pending tasks are cancelled, the written runs stay
    runs = Path(out, "stopped", "runs")
    def interrupt():
        while len(list(runs.glob("*/metrics.json"))) < 2:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)
    threading.Thread(target=interrupt, daemon=True).start()
    try:
        main([*argv, "--out", out + "/stopped"], run_fn=slow_run)
        interrupted = False
    except KeyboardInterrupt:
        interrupted = True
    # the held runs were cancelled at the gate, not while finishing: Ray 2.60 can abort the
    # driver when a cancel races a task's reply (task_manager.cc "not pending", seen in CI)
    Path(os.environ["RECON_TEST_GATE"]).touch()  # the resumed runs pass the gate
    stopped = sorted(p.name for p in runs.iterdir())
    complete = sorted(p.parent.name for p in runs.glob("*/metrics.json"))
    resumed = main([*argv, "--out", out + "/stopped"], run_fn=slow_run)
finally:
    cluster.shutdown()
print(json.dumps({"first": first, "again": again, "shared": shared, "killed": killed,
                  "interrupted": interrupted, "stopped": stopped, "complete": complete,
                  "resumed": resumed,
                  "untouched": stamps == after, "t_up": t_up, "t_resume": t_resume}))
"""


def test_two_node_cluster_retries_a_killed_worker_and_loses_nothing(tmp_path):
    """A two-node Ray cluster on loopback; a sweep through ``--address``. One run's worker is
    killed (SIGKILL) mid-task: Ray re-executes it, every run is written exactly once, both
    nodes ran runs, a second start redoes nothing; then the same with ``--shared-output``;
    then a sweep interrupted (SIGINT, as Ctrl-C) leaves only complete runs and resumes."""
    require_netns()
    pytest.importorskip("ray")
    log, marker = tmp_path / "log.txt", tmp_path / "marker"
    env = isolated_env(RECON_TEST_NODES=str(log), RECON_TEST_MARKER=str(marker),
                       RECON_TEST_GATE=str(tmp_path / "sigint_sent"))
    proc = run_isolated(CLUSTER, str(tmp_path), timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-4000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["first"] == res["again"] == res["shared"] == 0
    assert res["killed"]["pid"] == int(marker.read_text())
    assert res["untouched"]
    lines = [line.split() for line in log.read_text().splitlines()]
    runs = [run_id for run_id, _, _ in lines]
    specs = {f"{o}__{p}__seed{s}" for o in OBJECTS for p in PLANNERS for s in (0, 1)}
    # first sweep: KILLED twice (killed, retried), the others once; resume: none;
    # shared-output sweep: each once (the marker is there now)
    assert sorted(runs) == sorted([*specs, KILLED, *specs])
    assert len({node for _, node, _ in lines}) == 2
    for folder in ("sweep", "shared"):
        runs_dir = tmp_path / folder / "runs"
        assert {p.name for p in runs_dir.iterdir()} == specs  # no .tmp-* left over
        killed = json.loads((runs_dir / KILLED / "metrics.json").read_text())
        assert killed["success"] and killed["hausdorff_mean_mm"] is not None
        assert (tmp_path / folder / "results_runs.csv").read_text().count("\n") == 1 + 8
    # interrupted: only complete run folders, fewer than all; a restart completes the rest
    assert res["interrupted"] and res["resumed"] == 0, res
    assert res["stopped"] == res["complete"] and 2 <= len(res["complete"]) < 8
    assert {p.name for p in (tmp_path / "stopped" / "runs").iterdir()} == specs


BAD_ADDRESS = """
import json, socket, sys, time
import ray  # imported before the clock starts: the bound is on failing to connect, not on a
            # first import that compiles Ray's bytecode (slow on a fresh install, as in CI)
from recon.cli import main
closed = socket.socket(); closed.bind(("127.0.0.1", 0)); port = closed.getsockname()[1]
closed.close()                         # nothing listens here
mute = socket.socket(); mute.bind(("127.0.0.1", 0)); mute.listen(8)   # accepts, never answers
out = {}
for name, address in (("refused", f"127.0.0.1:{port}"),
                      ("mute", f"127.0.0.1:{mute.getsockname()[1]}"),
                      ("malformed", "no-port-here")):
    t0 = time.time()
    status = main(["experiment", "--backend", "ray", "--address", address, "--objects",
                   "003_cracker_box", "--planners", "direct", "--seeds", "1", "--no-progress",
                   "--out", sys.argv[1] + "/" + name, "--set", "ray.connect_timeout_s=5"])
    out[name] = [status, time.time() - t0]
print(json.dumps(out))
"""


def test_an_address_that_does_not_answer_fails_fast_with_a_message(tmp_path):
    require_netns()
    pytest.importorskip("ray")
    proc = run_isolated(BAD_ADDRESS, str(tmp_path), timeout=120)
    assert proc.returncode == 0, proc.stderr[-4000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    for name, (status, seconds) in res.items():
        assert status == 2, name
        assert seconds < 30, (name, seconds)
    assert "no Ray cluster answers at '127.0.0.1:" in proc.stderr
    assert "did not complete the handshake within 5 s" in proc.stderr
    assert "invalid argument `address`" in proc.stderr
    assert not list((tmp_path / "refused" / "runs").glob("*/metrics.json"))


# --------------------------------------------------------------------- without Ray
def test_address_parsing_and_settings_validation():
    assert _host_port("ray://10.0.0.5:10001") == ("10.0.0.5", 10001)
    assert _host_port("127.0.0.1:6379") == ("127.0.0.1", 6379)
    assert _host_port("[::1]:6379") == ("::1", 6379)
    with pytest.raises(ValueError, match="invalid argument `address`"):
        _host_port("localhost")
    with pytest.raises(ValueError, match="max_retries"):
        RaySettings(max_retries=-1)
    with pytest.raises(ValueError, match="num_cpus"):
        RaySettings(num_cpus=0)


def test_unknown_backend_and_ray_flags_without_ray_backend_are_refused(tmp_path, capsys):
    from recon.cli import main
    from recon.config import Config

    with pytest.raises(ValueError, match="invalid argument `backend`"):
        run_sweep(Config(), tmp_path, objects=["003_cracker_box"], planners=["direct"],
                  seeds=1, backend="dask")
    status = main(["experiment", "--objects", "003_cracker_box", "--planners", "direct",
                   "--seeds", "1", "--out", str(tmp_path / "x"), "--address", "auto"])
    assert status == 2
    assert "--address and --shared-output need --backend ray" in capsys.readouterr().err
