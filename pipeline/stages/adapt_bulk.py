"""The ``siamdepth adapt`` entry point, and many adaptations at once: side by side on this machine's cores, and a
whole manifest adapted in bulk.

``run(AdaptJob, cache) -> Path`` adapts one recording or every recording of a manifest. ``adapt_in_parallel`` runs the adaptations a command needs (``pipeline.stages.adapt``: the same stage, the same
keys) in spawned one-thread processes, as many as the cores hold, before the command's sequential pass reuses
them; ``adapt_manifest`` is ``siamdepth adapt --manifest``: every recording, then the bulk table.
"""
from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from pipeline import bulk
from pipeline.engine import LocalEngine
from pipeline.errors import SiamdepthError
from pipeline.inputs import RecordingInput, check_input, resolve_checkpoint, resolve_input
from pipeline.io import cache
from pipeline.precision import pick_device
from pipeline.stages.adapt import STAGE, AdaptConfig, adapt_recording, declare, read_base, resolved_threads


def _adapt_in_worker(rec, checkpoint: str, cfg: AdaptConfig, store: cache.Cache) -> None:
    """One adaptation in a spawned process, into the parent's cache ``store``, no output."""
    adapt_recording(rec, checkpoint, cfg, device="cpu", progress=False, log=lambda s: None, store=store)


def adapt_in_parallel(jobs: list[tuple[object, AdaptConfig]], checkpoint: str | Path, device=None, *,
                      workers: int | None = None, keep_going: bool = False, progress: bool = True,
                      log: Callable[[str], None] = print, store: cache.Cache | None = None) -> set[Path]:
    """Run the adaptations of ``jobs`` (``(recording, AdaptConfig)`` pairs, one base ``checkpoint``) that the cache
    does not hold yet side by side in spawned processes, ``workers`` at a time (default: as many as the cores
    hold at ``CPU_THREADS`` each, at most one per job). Each runs exactly what ``adapt_recording`` runs here, with
    the same key (the thread count is the config's, not the process's). Only on a CPU and with more than one
    pending job; otherwise nothing runs here (``adapt_recording`` then adapts one after another). ``keep_going``
    (bulk runs): a job that fails is logged and left to that sequential pass, which reports it, instead of
    raising. ``store``: the cache (None: ``Cache.resolve()``). Returns the cache folders adapted here."""
    store = store or cache.Cache.resolve()
    dev = pick_device(device)
    if dev.type != "cpu":
        return set()
    pending = []
    try:
        base = read_base(checkpoint)  # read once for every job
    except Exception:  # noqa: BLE001 -- the sequential pass reports it
        if not keep_going:
            raise
        return set()
    for rec, cfg in jobs:
        try:
            folder = declare(rec, base, cfg, dev, progress, lambda m: None, store)[0].folder
        except Exception:  # noqa: BLE001 -- the sequential pass reports it (its own error, its own row)
            if not keep_going:
                raise
            continue
        if not store.usable(folder):
            pending.append((rec, cfg, folder))
    threads = max(resolved_threads(cfg, dev) for _, cfg, _ in pending) if pending else 1
    n = min(len(pending), workers or max(1, (os.cpu_count() or 1) // threads))
    if n < 2:
        return set()
    log(f"adapt: {len(pending)} adaptations, {n} at a time")
    done: set[Path] = set()
    pool = ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"))
    try:
        with tqdm(total=len(pending), desc="adapt", unit="recording", disable=not progress, leave=False) as bar:
            futures = {pool.submit(_adapt_in_worker, rec, str(checkpoint), cfg, store): (rec, folder)
                       for rec, cfg, folder in pending}
            for fut in as_completed(futures):
                rec, folder = futures[fut]
                err = fut.exception()
                if err is not None and not keep_going:
                    raise err
                if err is None:
                    done.add(folder)
                else:
                    log(f"adapt {getattr(rec, 'id', rec)}: failed side by side ({err}); tried again alone")
                bar.update(1)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)  # the queued ones never start; the error now
        raise
    pool.shutdown(wait=True)
    return done


def side_by_side_first(engine, recs: list, checkpoint: str | Path, cfg: AdaptConfig, device=None, *,
                       progress: bool = True, log: Callable[[str], None] = print,
                       store: cache.Cache | None = None) -> set[Path]:
    """Before a bulk run on the local engine (this machine's cores), ``adapt_in_parallel`` of every recording
    (failures left to the bulk table); nothing for another engine, whose tasks spread the work themselves.
    Returns the cache folders adapted here."""
    if not isinstance(engine, LocalEngine):
        return set()
    return adapt_in_parallel([(r, cfg) for r in recs], checkpoint, device, keep_going=True, progress=progress,
                             log=log, store=store)


def adapt_manifest(manifest_path: str | Path, checkpoint: str | Path, cfg: AdaptConfig = AdaptConfig(), *,
                   split: str | None = None, device=None, engine=None, log: Callable[[str], None] = print,
                   store: cache.Cache | None = None) -> list:
    """Adapt ``checkpoint`` to every recording of a manifest (of ``split``): one ``bulk.BulkRow`` each, its SSIM
    the best on the adapted frames; a failure is reported and the others go on. ``engine`` (``pipeline.engine``;
    default local): how the recordings are run."""
    engine = engine or LocalEngine()
    store = store or cache.Cache.resolve()
    recs = bulk.manifest_recordings(manifest_path, split)
    here = side_by_side_first(engine, recs, checkpoint, cfg, device, log=log, store=store)

    def run_one(rec) -> bulk.BulkRow:
        res = adapt_recording(rec, checkpoint, cfg, device=device, progress=engine.inner_progress, log=log,
                              store=store)
        return bulk.BulkRow(rec.id, "reused" if res.reused and res.folder not in here else "done", res.folder,
                            ssim=res.manifest["best"].get("adapted_ssim"))

    return engine.run(recs, run_one, log, store=store)


@dataclass(frozen=True)
class AdaptJob:
    """One ``siamdepth adapt`` run: ``input`` (one VIDEO, or every recording of a manifest's ``split``), the base
    ``checkpoint`` (None: the latest training run's, ``inputs.resolve_checkpoint``), the adaptation ``settings`` and
    the torch ``device``. Options that do not fit together fail here, naming the option, before any work."""

    input: RecordingInput
    settings: AdaptConfig = AdaptConfig()
    checkpoint: Path | None = None
    device: str | None = None

    def __post_init__(self):
        inp = self.input
        if inp.video is None and (inp.manifest_path is None or inp.rectified
                                  or any(x is not None for x in (inp.right, inp.layout, inp.calib))):
            raise SiamdepthError("give a VIDEO (file or recording id), or --manifest FILE alone to adapt to every "
                                 "recording of it")
        if inp.video is not None and inp.split is not None:
            raise SiamdepthError("--split applies to whole-manifest runs (no VIDEO)")
        if inp.shard is not None:
            raise SiamdepthError("adapt takes no --shard: with --engine ray its recordings spread over the cluster")
        self.settings.validate(inp.video if inp.video is not None else inp.manifest_path)


def run(job: AdaptJob, store: cache.Cache, *, engine=None, log: Callable[[str], None] = print) -> Path:
    """``siamdepth adapt``: the adapted network's cache folder (``best.pt``) of one recording; of a manifest, every
    recording adapted (``adapt_manifest``, then the bulk table; a failed one ends in a ``SiamdepthError`` after the
    others) and the adapt stage's folder of the cache returned."""
    inp = job.input
    if inp.video is None:
        ckpt, why, _ = resolve_checkpoint(job.checkpoint, store)
        log(f"checkpoint: {ckpt}{'' if why is None else f' ({why})'}")
        rows = adapt_manifest(inp.manifest_path, ckpt, job.settings, split=inp.split, device=job.device,
                              engine=engine, log=log, store=store)
        bulk.report(rows, inp.manifest_path, log)
        return store.stage_dir(STAGE)
    rec = resolve_input(inp.video, right=inp.right, layout=inp.layout, calib=inp.calib, rectified=inp.rectified,
                        manifest_path=inp.manifest_path)
    check_input(rec)
    ckpt, why, _ = resolve_checkpoint(job.checkpoint, store)
    if why is not None:
        log(f"checkpoint: {ckpt} ({why})")
    return adapt_recording(rec, ckpt, job.settings, device=job.device, log=log, store=store).folder


__all__ = ["AdaptJob", "run", "adapt_in_parallel", "side_by_side_first", "adapt_manifest"]
