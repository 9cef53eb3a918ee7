"""Engines that run a per-recording stage over many recordings (``--manifest`` runs), one ``bulk.BulkRow`` each.

- ``local`` (the default): one recording after another, in this process (``bulk.run_recordings``).
- ``ray``: one Ray task per recording on a Ray cluster, a local one sized to this machine or an existing one
  (``--address``, see the README's "Bulk processing"). Every task runs the caller's ``run_one`` (pickled once into
  the object store), that is the same stage code under the same stage protocol (``cache.run_stage``: key, lock,
  temporary folder, manifest last, rename), so what a worker writes is byte for byte what the local engine writes.

A Ray task runs in the driver's working directory with the driver's cache (``run_one`` carries its ``Cache``), so
the cache and the outputs must be on a filesystem every node shares, at the same path. The driver writes a marker file into the cache
root; a task that cannot read it fails its recording with a line naming the cache root instead of writing a cache
nobody else sees. A task whose worker process dies is retried (``max_retries``): a killed run leaves only a
temporary folder, which the retry's ``run_stage`` deletes. A recording whose stage raises becomes a ``failed`` row
and the others go on; the rows come back in the order of the recordings, whichever finished first.
"""
from __future__ import annotations

import logging
import os
import socket
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from tqdm import tqdm

from pipeline import bulk
from pipeline.errors import SiamdepthError, install_warning_format
from pipeline.io import cache

ENGINES = ("local", "ray")
INSTALL_RAY = "pip install 'siamdepth[ray]' (or pip install ray)"
MARKER_PREFIX = ".engine-marker-"
RunOne = Callable[[object], bulk.BulkRow]


class Engine(Protocol):
    #: whether a recording's own progress bars belong on this terminal (the Ray engine shows one bar over recordings)
    inner_progress: bool

    def run(self, recs: list, run_one: RunOne, log: Callable[[str], None] = print, *, store: cache.Cache,
            stop_on_failure: bool = False) -> list[bulk.BulkRow]:
        """``run_one(rec)`` for every recording, ``run_one`` writing into the cache ``store`` (it carries it).
        ``stop_on_failure`` (a stage that needs every recording, e.g. the dataset): the first failure raises instead
        of becoming a row."""


@dataclass(frozen=True)
class LocalEngine:
    """One recording after another, in this process."""

    inner_progress = True

    def run(self, recs: list, run_one: RunOne, log: Callable[[str], None] = print, *, store: cache.Cache,
            stop_on_failure: bool = False) -> list[bulk.BulkRow]:
        if stop_on_failure:
            return [run_one(rec) for rec in recs]  # the stage's own exception, traceback and all
        return bulk.run_recordings(recs, run_one, log)


def import_ray():
    """The ``ray`` module, or a ``SiamdepthError`` saying how to install it."""
    try:
        # lazy: Ray is an optional extra, loaded only by the Ray engine
        import ray
    except ImportError as e:
        raise SiamdepthError(f"--engine ray needs Ray, which is not installed here ({e}): {INSTALL_RAY}") from None
    return ray


@dataclass(frozen=True)
class TaskContext:
    """What a Ray task needs from the driver: its working directory, cache root and the marker it wrote there."""

    cwd: str
    cache_root: str
    marker: str
    token: str


def check_shared(ctx: TaskContext) -> str | None:
    """None when this process sees the driver's cache root (its marker file) and working directory, else why not."""
    host = socket.gethostname()
    try:
        seen = (Path(ctx.cache_root) / ctx.marker).read_text() == ctx.token
    except OSError:
        seen = False
    if not seen:
        return (f"{ctx.cache_root}: the Ray worker on {host} cannot see the driver's cache root (no {ctx.marker} "
                "there): put the cache and the outputs on a filesystem every node shares, at the same path")
    if not Path(ctx.cwd).is_dir():
        return (f"{ctx.cwd}: the Ray worker on {host} has no such folder (the driver's working directory): run from "
                "a folder every node shares, at the same path")
    return None


def _task(run_one: RunOne, rec, ctx: TaskContext) -> bulk.BulkRow:
    """One recording on a Ray worker: the shared-filesystem check, then ``run_one`` as the local engine runs it."""
    install_warning_format()  # a warning on the worker reads as on the driver: one line, no source line
    why = check_shared(ctx)
    if why is not None:
        return bulk.BulkRow(rec.id, "failed", error=why)
    os.chdir(ctx.cwd)  # relative paths (outputs/, a manifest's) mean on the worker what they mean on the driver
    return bulk.run_row(rec, run_one)


def _reachable(address: str, timeout: float = 5.0) -> bool:
    """Whether something listens at ``HOST:PORT`` (``ray://HOST:PORT``; port 6379 when left out). Ray itself retries
    an unreachable address for minutes before it gives up."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host:
        host, port = port, "6379"
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            return True
    except (OSError, ValueError):
        return False


@dataclass(frozen=True)
class RayEngine:
    """One Ray task per recording; ``address`` None: a local cluster sized to this machine, started and stopped
    by ``run`` (a Ray already initialised in this process is used as it is)."""

    address: str | None = None
    cpus_per_task: float = 1.0
    gpus_per_task: float = 0.0
    max_retries: int = 3

    inner_progress = False

    def connect(self, ray) -> bool:
        """Initialise Ray (True) unless this process already has (False)."""
        if ray.is_initialized():
            return False
        # a user's OpenMP wait policy holds in the workers too
        env = {k: os.environ[k] for k in ("OMP_WAIT_POLICY",) if k in os.environ}
        kw = dict(logging_level=logging.WARNING, runtime_env={"env_vars": env} if env else None)
        if self.address is None:
            ray.init(num_cpus=len(os.sched_getaffinity(0)), include_dashboard=False, **kw)
        else:
            try:
                ray.init(address=self.address, **kw)
            except ConnectionError as e:
                raise SiamdepthError(f"--address {self.address}: cannot join the Ray cluster: {e}") from None
        return True

    def run(self, recs: list, run_one: RunOne, log: Callable[[str], None] = print, *, store: cache.Cache,
            stop_on_failure: bool = False) -> list[bulk.BulkRow]:
        ray = import_ray()
        started = self.connect(ray)
        root = store.root.resolve()
        root.mkdir(parents=True, exist_ok=True)
        ctx = TaskContext(str(Path.cwd()), str(root), f"{MARKER_PREFIX}{uuid.uuid4().hex[:12]}", uuid.uuid4().hex)
        marker = root / ctx.marker
        marker.write_text(ctx.token)
        try:
            rows = self._run(ray, recs, run_one, ctx, log)
        finally:
            marker.unlink(missing_ok=True)
            if started:
                ray.shutdown()
        failed = [r for r in rows if r.status == "failed"]
        if stop_on_failure and failed:
            raise SiamdepthError(failed[0].error if len(failed) == 1 else
                                 f"{len(failed)} of {len(rows)} recordings failed "
                                 f"({', '.join(r.name for r in failed)}); {failed[0].name}: {failed[0].error}")
        return rows

    def _run(self, ray, recs: list, run_one: RunOne, ctx: TaskContext, log: Callable[[str], None]
             ) -> list[bulk.BulkRow]:
        task = ray.remote(_task).options(num_cpus=self.cpus_per_task, num_gpus=self.gpus_per_task,
                                         max_retries=self.max_retries, retry_exceptions=False)
        fn = ray.put(run_one)
        pending = {task.remote(fn, rec, ctx): i for i, rec in enumerate(recs)}
        rows: list[bulk.BulkRow | None] = [None] * len(recs)
        try:
            with tqdm(total=len(recs), desc="recordings", unit="recording") as bar:
                while pending:
                    ready, _ = ray.wait(list(pending), num_returns=1)
                    i = pending.pop(ready[0])
                    rows[i] = self._result(ray, ready[0], recs[i])
                    log(bulk.row_line(rows[i]))
                    bar.update(1)
        finally:
            for ref in pending:  # interrupted: nothing keeps running for a driver that is gone
                ray.cancel(ref, force=True)
        return rows

    def _result(self, ray, ref, rec) -> bulk.BulkRow:
        try:
            return ray.get(ref)
        except ray.exceptions.RayError as e:  # the worker died more than max_retries times, or Ray itself failed
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            return bulk.BulkRow(rec.id, "failed", error=f"Ray task failed after {self.max_retries} retries: "
                                                        f"{type(e).__name__}: {first}")


def make_engine(name: str = "local", *, address: str | None = None, cpus_per_task: float | None = None,
                gpus_per_task: float | None = None) -> Engine:
    """The engine of the CLI's ``--engine`` and its options, checked before any work: Ray installed, something
    listening at ``address``."""
    if name == "local":
        if address is not None or cpus_per_task is not None or gpus_per_task is not None:
            raise SiamdepthError("--address, --cpus-per-task and --gpus-per-task apply to --engine ray")
        return LocalEngine()
    if name != "ray":
        raise SiamdepthError(f"--engine must be one of {', '.join(ENGINES)}, got {name!r}")
    import_ray()
    if address not in (None, "auto") and not _reachable(address):
        raise SiamdepthError(f"--address {address}: no Ray cluster answers there (start one with `ray start --head` "
                             "on the head node, or leave --address out for a local cluster)")
    for flag, v in (("--cpus-per-task", cpus_per_task), ("--gpus-per-task", gpus_per_task)):
        if v is not None and v < 0:
            raise SiamdepthError(f"{flag} must be >= 0, got {v:g}")
    return RayEngine(address, 1.0 if cpus_per_task is None else cpus_per_task,
                     0.0 if gpus_per_task is None else gpus_per_task)


__all__ = ["ENGINES", "Engine", "LocalEngine", "RayEngine", "TaskContext", "check_shared", "import_ray",
           "make_engine"]
