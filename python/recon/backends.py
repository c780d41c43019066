"""Run a sweep's runs on a Ray cluster (``recon experiment --backend ray``, issue 15).

Each run is one Ray task (``num_cpus`` per task, retried ``max_retries`` times when its worker
process dies). By default the task executes the run into a folder local to its worker and sends
the folder's files back; the driver then writes the run folder atomically (temporary folder +
``os.replace``), exactly as the local backend does, so the cluster needs no shared filesystem.
With ``shared_output`` the workers write into the sweep folder themselves (it must be the same
path on every node); :func:`recon.experiment.execute_run` does that atomically too.

What stays with :func:`recon.experiment.run_sweep` for every backend: the sweep folder, the
skip-finished resume, the progress bar and the report. Ctrl-C cancels the pending tasks; the
runs already written stay intact and are skipped on the next start.

Services: a local Ray started here binds to 127.0.0.1 with no dashboard. Connecting to a
cluster (``address``) first checks, within ``connect_timeout_s``, that something answers
there, so a wrong address fails at once with a message instead of hanging.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from recon.records import RunSpec, failure_metrics, jsonable
from recon.settings import check_positive

if TYPE_CHECKING:
    from recon.config import Config

__all__ = ["RaySettings", "connect_ray", "run_on_ray"]

#: ``execute(spec, config, runs_dir, run_fn) -> metrics``: one run into ``runs_dir/<run_id>``,
#: atomically (:func:`recon.experiment.execute_run`).
Execute = Callable[..., dict[str, Any]]
#: ``run_fn(config, object_name, planner, seed, out_dir) -> metrics`` (as in recon.experiment).
RunFunction = Callable[..., dict[str, Any]]


@dataclass(frozen=True)
class RaySettings:
    """The Ray backend (config section ``[ray]``).

    Attributes
    ----------
    address : str
        ``""`` starts a local Ray on 127.0.0.1 (no dashboard); ``"auto"`` joins the cluster
        started on this machine by ``ray start``; ``"host:port"`` (the head's GCS port) or
        ``"ray://host:port"`` (Ray Client) joins that cluster.
    num_cpus : float, CPUs reserved per run (task)
    max_retries : int, re-executions of a run whose worker process died
    shared_output : bool, workers write run folders directly (shared filesystem)
    connect_timeout_s : float, seconds to wait for ``address`` to answer
    """

    address: str = ""
    num_cpus: float = 1.0
    max_retries: int = 3
    shared_output: bool = False
    connect_timeout_s: float = 20.0

    def __post_init__(self) -> None:
        check_positive(self, "num_cpus", "connect_timeout_s")
        if self.max_retries < 0:
            raise ValueError(f"invalid setting `max_retries`: must be >= 0, got "
                             f"{self.max_retries}")
        if self.address not in ("", "auto"):
            _host_port(self.address)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError('the Ray backend needs Ray: pip install "recon-trajopt[ray]"') from exc
    return ray


def _host_port(address: str) -> tuple[str, int]:
    """``(host, port)`` of ``host:port`` or ``ray://host:port``."""
    bare = address.removeprefix("ray://").rstrip("/")
    host, sep, port = bare.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"invalid argument `address`: {address!r}; expected 'auto', "
                         "'host:port' or 'ray://host:port'")
    return host.strip("[]"), int(port)


def _check_answers(address: str, timeout: float) -> None:
    """Raise ConnectionError unless a TCP connection to ``address`` opens within ``timeout``."""
    host, port = _host_port(address)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as exc:
        raise ConnectionError(
            f"no Ray cluster answers at {address!r} within {timeout:g} s ({exc}); start one "
            "with `ray start --head` (see the README) or leave --address out for a local Ray"
        ) from exc


def connect_ray(settings: RaySettings) -> bool:
    """Connect to (or start) Ray as ``settings.address`` says, in bounded time.

    Returns
    -------
    started : bool
        True when this call initialised Ray (the caller shuts it down), False when Ray was
        already initialised in this process.

    Raises
    ------
    ConnectionError
        When the address does not answer within ``settings.connect_timeout_s``.
    """
    ray = _import_ray()
    if ray.is_initialized():
        return False
    address, timeout = settings.address, settings.connect_timeout_s
    if address in ("", "auto"):
        # in the main thread: Ray ties the processes it starts to the starting thread's life
        # (PR_SET_PDEATHSIG), and "auto" fails at once when no cluster runs on this machine
        try:
            if address:
                ray.init(address="auto", log_to_driver=False)
            else:
                ray.init(include_dashboard=False, _node_ip_address="127.0.0.1",
                         log_to_driver=False)
        except ConnectionError as exc:
            raise ConnectionError(f"cannot connect to Ray at 'auto': {exc}") from exc
        return True
    _check_answers(address, timeout)
    outcome: dict[str, BaseException] = {}

    def init() -> None:
        try:
            ray.init(address=address, log_to_driver=False)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            outcome["error"] = exc

    # ray.init can wait long on something that accepts connections but is no Ray head
    thread = threading.Thread(target=init, daemon=True)
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        raise ConnectionError(f"Ray at {address!r} did not complete the handshake within "
                              f"{timeout:g} s; is it a Ray head (GCS port, default 6379)?")
    if "error" in outcome:
        error = outcome["error"]
        raise ConnectionError(f"cannot connect to Ray at {address!r}: "
                              f"{type(error).__name__}: {error}") from error
    return True


# ------------------------------------------------------------------------------- tasks
def _run_task(spec: RunSpec, config: Config, run_fn: RunFunction | None,
              shared_runs_dir: str | None,
              execute: Execute) -> tuple[dict[str, Any], dict[str, bytes]]:
    """A run on a worker: metrics and, unless the output is shared, the folder's files."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    if shared_runs_dir is not None:
        return execute(spec, config, shared_runs_dir, run_fn), {}
    scratch = Path(tempfile.mkdtemp(prefix="recon-ray-"))
    try:
        metrics = execute(spec, config, scratch, run_fn)
        folder = scratch / spec.run_id
        files = {str(p.relative_to(folder)): p.read_bytes()
                 for p in sorted(folder.rglob("*")) if p.is_file()}
        return metrics, files
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _write_run_folder(runs_dir: Path, spec: RunSpec, files: dict[str, bytes]) -> None:
    """Write a run's files into a temporary folder, then rename it to ``runs_dir/<run_id>``.

    ``metrics.json`` is written last; a finished folder already in place is kept.
    """
    final = runs_dir / spec.run_id
    if (final / "metrics.json").exists():
        return
    tmp = Path(tempfile.mkdtemp(dir=runs_dir, prefix=f".tmp-{spec.run_id}-"))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)
    for name in sorted(files, key=lambda n: n == "metrics.json"):
        path = tmp / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(files[name])
    shutil.rmtree(final, ignore_errors=True)  # a stale folder without metrics.json
    os.replace(tmp, final)


def _drop_in_flight(runs_dir: Path, spec: RunSpec) -> None:
    """Remove the in-flight folders a killed worker left for ``spec`` (shared output)."""
    for tmp in runs_dir.glob(f".tmp-{spec.run_id}-*"):
        shutil.rmtree(tmp, ignore_errors=True)


def run_on_ray(todo: list[RunSpec], config: Config, runs_dir: Path,
               run_fn: RunFunction | None, bar: Any, *, execute: Execute,
               settings: RaySettings | None = None) -> list[RunSpec]:
    """Execute ``todo`` as Ray tasks; write each result as it arrives.

    Parameters
    ----------
    todo : runs to execute (the finished ones are already skipped)
    config : Config of every run
    runs_dir : ``<sweep>/runs``
    run_fn : as for :func:`recon.experiment.run_sweep`; must be importable on the workers
    bar : tqdm progress bar (``update()`` per finished run)
    execute : :func:`recon.experiment.execute_run` (passed in: this module does not import
        recon.experiment)
    settings : RaySettings, default ``config.ray``

    Returns
    -------
    executed : the runs written (all of ``todo`` unless interrupted)
    """
    s = settings if settings is not None else config.ray  # type: ignore[attr-defined]
    ray = _import_ray()
    started = connect_ray(s)
    task = ray.remote(num_cpus=s.num_cpus, max_retries=s.max_retries)(_run_task)
    shared = str(runs_dir.resolve()) if s.shared_output else None
    config_ref = ray.put(config)
    refs = {task.remote(spec, config_ref, run_fn, shared, execute): spec for spec in todo}
    executed: list[RunSpec] = []
    try:
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            spec = refs[done[0]]
            try:
                _, files = ray.get(done[0])
            except Exception as exc:  # noqa: BLE001 - the worker died max_retries + 1 times
                _drop_in_flight(runs_dir, spec)
                lost = failure_metrics(spec, f"worker process failed: {type(exc).__name__}: {exc}")
                _write_run_folder(runs_dir, spec, {
                    "metrics.json": json.dumps(jsonable(lost), indent=2).encode()})
            else:
                if shared is None:
                    _write_run_folder(runs_dir, spec, files)
                else:
                    _drop_in_flight(runs_dir, spec)
            executed.append(spec)
            bar.update()
    except BaseException:  # Ctrl-C: cancel what has not finished, keep what has
        written = {spec.run_id for spec in executed}
        for ref, spec in refs.items():
            if spec.run_id not in written:
                ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
    return executed

