"""One method scored on one test set: a cache entry of its own (stage ``score``), so that evals share rows.

An eval (``pipeline.stages.evaluate``) is a table of methods on one test set. Many evals hold the same rows: the
matchers and the unadapted networks of every ``eval --adapt-seeds`` seed, of ``make eval`` and ``make eval
ADAPT=1``, of a table that gains one method. Each row is therefore its own cache entry
``<cache_root>/score/<key>/``: ``result.json`` (the per-frame rows, the pixel-pooled ground-truth totals, density,
speed) and ``arrays.npz`` (the per-image SSIMs of both views and the qualitative frames' D_l), written through
``cache.run_stage`` like every stage. An eval scores only the rows no earlier eval scored.

The key holds what the row's numbers depend on and nothing else:
- the method's identity, ``identity(method)``: its class and ``settings()`` without file paths (a network is
  its weights' sha256 and how its maps are post-processed; an adapted row, each recording's adapted weights;
  a matcher, its parameters), never its name in the table (a repeated network is named ``-2`` there);
- the test set: each recording's ingest key (video, calibration, ingest settings) and the frames selected of it,
  the evaluation size, and the qualitative frames;
- the precision and device type the networks run under (not the batch size: like the eval's key, it changes the
  speed measured, not the result), and the version of the code that measures a row (``evaluate.VERSION``);
  ``VERSION`` here is bumped when what an entry holds changes.
A reused row keeps the speed measured when it was scored (its ``seconds`` and ``fps``).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from pipeline import metrics
from pipeline.io import cache
from pipeline.stages.eval_report import MethodResult

STAGE = "score"
VERSION = 3  # bumped when the same inputs would give another row
RESULT, ARRAYS = "result.json", "arrays.npz"
OUTS = (RESULT, ARRAYS)
#: the settings' keys that name a file, not what the row measures (the sha256 beside them does)
_PATH_KEYS = ("checkpoint",)


def _without_paths(value):
    if isinstance(value, dict):
        return {k: _without_paths(v) for k, v in value.items() if k not in _PATH_KEYS}
    if isinstance(value, (list, tuple)):
        return [_without_paths(v) for v in value]
    return value


def identity(method, settings: dict | None = None) -> dict:
    """What a method's row depends on: its class (a matcher's too), source and ``settings()`` (or the given
    ``settings``) without file paths, JSON-able."""
    settings = method.settings() if settings is None else settings
    kind = type(method).__name__
    if hasattr(method, "matcher"):
        kind += f":{type(method.matcher).__name__}"
    return {"kind": kind, "source": getattr(method, "source", "measured"),
            "settings": json.loads(json.dumps(_without_paths(settings), sort_keys=True, default=str))}


def test_set_identity(test_set, size: tuple[int, int], qualitative: tuple[int, ...]) -> dict:
    """The frames a row is measured on: per recording its id, ingest key and a hash of the selected frame
    numbers; the evaluation size and the qualitative frames (global numbers)."""
    recs = [{"id": r.id, "ingest": r.folder.name, "frames": len(r.indices),
             "indices_sha256": hashlib.sha256(np.asarray(r.indices, np.int64).tobytes()).hexdigest()}
            for r in test_set]
    return {"recordings": recs, "size": list(size), "qualitative": list(qualitative)}


def declare(method, test_set, *, size: tuple[int, int], qualitative: tuple[int, ...], precision: str,
            device_type: str, measure_version: int, settings: dict | None = None,
            store: cache.Cache | None = None) -> cache.Stage:
    """The ``score`` stage of ``method`` on ``test_set`` (module doc). ``measure_version``: the version of the
    code that measures a row (``evaluate.VERSION``), so that bumping it re-measures every row as well."""
    params = {"method": identity(method, settings), "precision": precision, "device": device_type,
              "measure_version": measure_version}
    deps = {"test_set": test_set_identity(test_set, size, qualitative)}
    return cache.Stage(STAGE, VERSION, params, deps, OUTS, cache=store)


def _plain(value):
    """A numpy scalar as the Python number it is (anything else is an error, as json's)."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def save(res: MethodResult, folder: Path) -> None:
    """``res`` (without its name and settings, which the eval gives it) into ``folder``."""
    doc = {"source": res.source, "note": res.note, "frames": res.frames,
           "gt": None if res.gt is None else asdict(res.gt), "gt_frames": res.gt_frames,
           "density_all_pct": res.density_all_pct, "fps": res.fps, "seconds": res.seconds,
           "qualitative": sorted(int(g) for g in res.qualitative)}
    (folder / RESULT).write_text(json.dumps(doc, indent=1, default=_plain))  # NaN as NaN: json reads it back
    arrays = {"ssim_left": res.ssim_left, "ssim_right": res.ssim_right,
              **{f"q{g}": d for g, d in res.qualitative.items()}}
    np.savez(folder / ARRAYS, **arrays)


def load(folder: Path, name: str, settings: dict) -> MethodResult:
    """The ``MethodResult`` saved in ``folder``, named ``name`` with ``settings``."""
    doc = json.loads((folder / RESULT).read_text())
    with np.load(folder / ARRAYS, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return MethodResult(name, source=doc["source"], note=doc["note"], frames=doc["frames"],
                        ssim_left=arrays["ssim_left"], ssim_right=arrays["ssim_right"],
                        gt=None if doc["gt"] is None else metrics.FrameGT(**doc["gt"]), gt_frames=doc["gt_frames"],
                        density_all_pct=doc["density_all_pct"], fps=doc["fps"], seconds=doc["seconds"],
                        settings=settings, qualitative={g: arrays[f"q{g}"] for g in doc["qualitative"]})


def provenance(done: cache.StageResult) -> dict:
    """What eval.json says of a row: its score entry, whether this eval reused it, when and on which CPU it
    was measured."""
    m = done.manifest
    cpu = (m.get("environment") or {}).get("cpu") or {}
    return {"score": done.folder.name, "reused": done.reused, "measured": m.get("created"),
            "cpu": cpu.get("model")}


def scored(method, test_set, score, *, size: tuple[int, int], qualitative: tuple[int, ...], precision: str,
           device_type: str, measure_version: int, store: cache.Cache) -> tuple[MethodResult, dict]:
    """``method``'s row on ``test_set``: ``score()`` (which measures it) run once through the ``score`` stage,
    else the earlier entry's. The method's settings are read once, before it runs (an adapted row's name the
    recording it starts on). Returns ``(result, provenance)``."""
    settings = method.settings()
    stage = declare(method, test_set, size=size, qualitative=qualitative, precision=precision,
                    device_type=device_type, measure_version=measure_version, settings=settings, store=store)

    def work(folder: Path, manifest: dict) -> None:
        save(score(), folder)
        manifest["method"] = method.name

    done = cache.run_stage(stage, work)
    return load(done.folder, method.name, settings), provenance(done)


__all__ = ["identity", "test_set_identity", "declare", "save", "load", "scored", "provenance", "STAGE", "VERSION"]
