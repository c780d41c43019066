"""Run a Python script in a network namespace of its own where loopback is the only interface
(``unshare -n``, then ``ip link set lo up``), bounded in time: how every test that starts Ray or
a Rerun viewer runs, so that nothing it starts can reach any address but 127.0.0.1.

Needs root (as CI runs) and the ``unshare`` and ``ip`` commands; :func:`require_netns` skips
the calling test otherwise.
"""

from __future__ import annotations

import functools
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).parent
PYTHON_DIR = TESTS.parent / "python"


@functools.cache
def _netns_works() -> str:
    """'' when an isolated namespace can be made here, else why not."""
    if os.geteuid() != 0:
        return "needs root for unshare -n"
    if not (shutil.which("unshare") and shutil.which("ip")):
        return "needs the unshare and ip commands"
    probe = subprocess.run(["unshare", "-n", "sh", "-c", "ip link set lo up && ip -o link"],
                           capture_output=True, text=True, timeout=30)
    if probe.returncode != 0:
        return f"unshare -n failed: {probe.stderr.strip()}"
    links = [line.split(":")[1].strip() for line in probe.stdout.splitlines()]
    if links != ["lo"]:
        return f"the namespace has more than loopback: {links}"
    return ""


def require_netns() -> None:
    reason = _netns_works()
    if reason:
        pytest.skip(reason)


def isolated_env(**extra: str) -> dict[str, str]:
    """The environment of the isolated script: this tree and tests/ first on the path, one
    thread per library, Ray's usage stats and Rerun's analytics off (they could not leave the
    namespace anyway)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(PYTHON_DIR), str(TESTS),
                                         env.get("PYTHONPATH", "")])
    env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", RAYON_NUM_THREADS="1",
               MPLBACKEND="Agg", RAY_USAGE_STATS_ENABLED="0", CI="true",
               RAY_DEDUP_LOGS="0")
    env.update(extra)
    return env


def run_isolated(script: str, *args: str, timeout: float, env: dict[str, str] | None = None,
                 cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run ``python -c script args`` in an isolated network namespace, at most ``timeout`` s.

    On timeout the whole process group is killed (SIGKILL) and the test fails.
    """
    command = ["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"',
               sys.executable, "-c", script, *args]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env or isolated_env(), cwd=cwd, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"isolated script timed out after {timeout} s\n{out[-3000:]}\n{err[-3000:]}")
    return subprocess.CompletedProcess(command, proc.returncode, out, err)
