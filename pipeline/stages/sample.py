"""Sample stage: random rectified pairs from the training recordings into memory-mappable shards.

``run(DatasetConfig(manifest, pairs, size, seed, val_pairs), store) -> Path`` (or ``build_dataset(manifest,
store, **settings)``) ingests every recording of a manifest (``pipeline.stages.ingest``), then writes
``<cache root>/dataset/<key>/``::

    train-0000.npy ...   uint8 (N, 2, H, W, 3) pairs, ``SHARD_SIZE`` per shard, in random order
    val.npy              uint8 (M, 2, H, W, 3) pairs for model selection (validation recordings, or
                         frames held out of the training recordings when the manifest has none)
    index.csv            split, shard, row, recording, frame: where every stored pair came from (``frame``:
                         its source frame number, ``ingest.frame_numbers``)
    manifest.json        size [w, h], pairs, shards, val_shard, val_pairs, val_source ("recordings" |
                         "frames"), train_recordings, val_recordings, test_recordings
                         [{id, ingest_dir, ingest_key, frames, has_gt}], params ...

Sampling (as the paper's 20,000 pairs from 11 videos), a pure function of the frame counts and the seed
(``plan_samples``):

* Only ``split = "train"`` recordings are sampled. Test recordings are ingested whole (their
  ``frame_range`` respected) and only listed in the manifest, for evaluation.
* Validation, when the manifest has ``split = "val"`` recordings (``val_source = "recordings"``): ``val_pairs``
  frames (default ``max(64, 5% of pairs)``, at most all of their frames) evenly spaced over those whole
  recordings, which are never trained on: model selection then measures generalisation to unseen scenes.
  Without them (``val_source = "frames"``): ``val_pairs`` frames (same default, at most a fifth of the
  frames) split over the training recordings in proportion to their length, as ONE contiguous block per
  recording at a seeded position. A block (rather than scattered frames) keeps the near-duplicate
  neighbours of a validation frame out of the training shards as far as possible; such a validation set
  still shows the training scenes, so it measures fit more than generalisation.
* Training: ``pairs`` frames drawn uniformly from the remaining frames, so each recording contributes in
  proportion to its length; without replacement while there are enough frames, else every frame the
  same number of times plus a random subset (never a frame twice more than another).
* Frames are the rows of each ingest entry, i.e. the source frames that could be decoded: a frame lost to
  damage is never drawn (``max_damaged``: see ``ingest``).

``declare`` is the stage: deps = the ingest keys (with each recording's id and split), params = pairs, size,
seed, resolved val_pairs and shard size; it runs through ``cache.run_stage`` with the pointer ``latest``:
``<cache root>/dataset/latest.json`` names the dataset the last call returned (built or reused), which
``shards.latest_dataset(store)`` (``siamdepth train``'s default) reads (``set_latest=False``: it stays as it was).
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import bulk
from pipeline.engine import LocalEngine
from pipeline.errors import SiamdepthError, warn
from pipeline.io import cache, stereo_io
from pipeline.io.manifest import DEFAULT_MANIFEST, Recording, check_files, load_manifest
from pipeline.stages import ingest

STAGE = "dataset"
VERSION = 1
SHARD_SIZE = 2048
CHUNK = 64  # pairs gathered per write (bounded memory)
DEFAULT_PAIRS = 4000  # the synthetic default set's ~2,400 training frames (the paper: 20,000 from 11 videos)
MAX_REPEATS = 20  # more pairs than this many per usable training frame: warn (heavy repetition)
DEFAULT_SEED = 0
VAL_FRACTION = 0.05
MIN_VAL = 64
MAX_VAL_FRACTION = 0.2


# ----------------------------------------------------------------------------------------------
# pure sampling


def default_val_pairs(pairs: int, limit: int) -> int:
    """``max(64, ceil(5% of pairs))``, capped at ``limit`` (a fifth of the training frames, or all the frames
    of the validation recordings)."""
    return min(max(MIN_VAL, math.ceil(VAL_FRACTION * pairs)), limit)


def _proportional(total: int, lengths: np.ndarray) -> np.ndarray:
    """Split ``total`` into integers proportional to ``lengths`` (largest remainder, ties by order)."""
    exact = total * lengths / lengths.sum()
    out = np.floor(exact).astype(np.int64)
    rest = total - int(out.sum())
    order = np.argsort(-(exact - out), kind="stable")
    out[order[:rest]] += 1
    return out


def plan_samples(lengths: list[int], pairs: int, val_pairs: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Choose training and validation frames.

    ``lengths``: frames per training recording. Returns ``(train, val)`` int64 arrays of shape
    ``(pairs, 2)`` and ``(val_pairs, 2)`` holding ``(recording index, frame index)``: train in random
    order, val sorted. Val frames never appear in train.
    """
    lens = np.asarray(lengths, np.int64)
    total = int(lens.sum())
    if pairs < 1:
        raise ValueError(f"pairs must be >= 1, got {pairs}")
    if not 0 <= val_pairs < total:
        raise ValueError(f"val_pairs must be in [0, {total}) for {total} frames, got {val_pairs}")
    rng = np.random.default_rng(seed)
    held = np.zeros(total, bool)
    offsets = np.concatenate([[0], np.cumsum(lens)[:-1]])
    val_per_rec = _proportional(val_pairs, lens) if val_pairs else np.zeros_like(lens)
    for i, (n, v) in enumerate(zip(lens, val_per_rec, strict=True)):
        if v:
            s = int(rng.integers(0, n - v + 1))
            held[offsets[i] + s: offsets[i] + s + v] = True
    pool = np.flatnonzero(~held)
    reps, extra = divmod(pairs, len(pool))
    chosen = np.concatenate([np.tile(pool, reps), rng.choice(pool, extra, replace=False)])
    chosen = chosen[rng.permutation(len(chosen))]
    rec_of = np.repeat(np.arange(len(lens)), lens)

    def pairs_of(flat: np.ndarray) -> np.ndarray:
        r = rec_of[flat]
        return np.stack([r, flat - offsets[r]], axis=1).astype(np.int64)

    return pairs_of(chosen), pairs_of(np.flatnonzero(held))


def plan_val_recordings(lengths: list[int], val_pairs: int) -> np.ndarray:
    """``val_pairs`` frames evenly spaced over whole validation recordings of ``lengths`` frames:
    ``(val_pairs, 2)`` int64 ``(recording index, frame index)``, sorted, no frame twice."""
    lens = np.asarray(lengths, np.int64)
    total = int(lens.sum())
    if not 0 <= val_pairs <= total:
        raise ValueError(f"val_pairs must be in [0, {total}] for {total} validation frames, got {val_pairs}")
    flat = np.floor((np.arange(val_pairs) + 0.5) * total / max(val_pairs, 1)).astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(lens)[:-1]])
    rec = np.repeat(np.arange(len(lens)), lens)[flat]
    return np.stack([rec, flat - offsets[rec]], axis=1).astype(np.int64)


# ----------------------------------------------------------------------------------------------
# the stage


def shard_name(i: int) -> str:
    return f"train-{i:04d}.npy"


def _write_split(dst: Path, plan: np.ndarray, frames: list[np.ndarray], size: tuple[int, int], bar: tqdm) -> None:
    w, h = size
    with ingest.NpyStreamWriter(dst, (2, h, w, 3), expected_rows=len(plan)) as writer:
        for i in range(0, len(plan), CHUNK):
            block = plan[i: i + CHUNK]
            writer.append(np.stack([frames[r][f] for r, f in block]) if len(block) else
                          np.zeros((0, 2, h, w, 3), np.uint8))
            bar.update(len(block))


def _resolve_val_pairs(pairs: int, val_pairs: int | None, lengths: list[int], val_lengths: list[int],
                       manifest_path: Path) -> int:
    """The validation pairs: ``val_pairs``, else the default capped by what the frames allow (all the frames
    of the validation recordings, else a fifth of the training frames); too many raise ``SiamdepthError``."""
    total = sum(lengths)
    if val_lengths:
        limit, why = sum(val_lengths), f"the validation recordings hold {sum(val_lengths)} frames"
    else:
        limit = int(total * MAX_VAL_FRACTION)
        why = f"at most a fifth of the {total} training frames is held out"
    if val_pairs is None:
        n_val, wanted = default_val_pairs(pairs, limit), max(MIN_VAL, math.ceil(VAL_FRACTION * pairs))
        if n_val < wanted:
            warn(f"{n_val} validation pairs, not the default {wanted} (max({MIN_VAL}, 5% of --pairs)): {why}",
                 manifest_path)
        return n_val
    if val_lengths and val_pairs > limit:
        raise SiamdepthError(f"--val-pairs {val_pairs} exceeds the {limit} frames of the validation "
                             "recordings", manifest_path)
    if not val_lengths and val_pairs >= total:
        raise SiamdepthError(f"--val-pairs {val_pairs} leaves no training frames: the training recordings hold "
                             f"{total} frames", manifest_path)
    return val_pairs


def _warn_repetition(pairs: int, n_val: int, usable: int, size: tuple[int, int], manifest_path: Path) -> None:
    """One line when ``pairs`` would repeat each of the ``usable`` training frames more than ``MAX_REPEATS``
    times: the figures, and that adapting a trained network suits so little footage better."""
    if pairs <= MAX_REPEATS * usable:
        return
    mb = (pairs + n_val) * 2 * size[0] * size[1] * 3 / 2**20
    warn(f"{pairs} pairs from {usable} usable training frames repeat each frame about {pairs / usable:.0f} times "
         f"({mb:.0f} MB of shards); for this little footage, adapt a network trained on more to it rather than "
         f"train on it (or lower --pairs)", manifest_path)


#: the hint a missing file of the default (synthetic) manifest gets
SYNTH_HINT = "run `make synth` first to generate the synthetic recordings"


def missing_hint(manifest_path: str | Path) -> str | None:
    """``SYNTH_HINT`` for the default manifest (its files are made by ``make synth``), else None."""
    return SYNTH_HINT if Path(manifest_path).resolve() == DEFAULT_MANIFEST.resolve() else None


@dataclass(frozen=True)
class DatasetConfig:
    """What the dataset stage samples: the manifest, ``pairs`` training pairs at ``size`` (w, h) drawn with
    ``seed``, ``val_pairs`` validation pairs (None: ``default_val_pairs``) and ``max_damaged``, the fraction
    of a recording's frames that may be lost to damage (``ingest.ingest_recording``). Bad values fail here,
    naming the option, before any work starts."""

    manifest: Path = DEFAULT_MANIFEST
    pairs: int = DEFAULT_PAIRS
    size: tuple[int, int] = ingest.DEFAULT_SIZE
    seed: int = DEFAULT_SEED
    val_pairs: int | None = None
    max_damaged: float = stereo_io.DEFAULT_MAX_DAMAGED

    def __post_init__(self):
        object.__setattr__(self, "manifest", Path(self.manifest))
        object.__setattr__(self, "size", ingest.check_size(self.size))
        if self.pairs < 1:
            raise SiamdepthError(f"--pairs must be >= 1, got {self.pairs}")
        if self.val_pairs is not None and self.val_pairs < 0:
            raise SiamdepthError(f"--val-pairs must be >= 0, got {self.val_pairs}")


def build_dataset(manifest_path: str | Path, store: cache.Cache | None = None, *, progress: bool = True,
                  log: ingest.Log | None = None, engine=None, set_latest: bool = True, **settings) -> Path:
    """``run(DatasetConfig(manifest_path, **settings), store)``; ``store`` None: ``Cache.resolve()``."""
    return run(DatasetConfig(manifest_path, **settings), store or cache.Cache.resolve(), progress=progress,
               log=log, engine=engine, set_latest=set_latest)


def run(cfg: DatasetConfig, store: cache.Cache, *, progress: bool = True, log: ingest.Log | None = None,
        engine=None, set_latest: bool = True) -> Path:
    """Ingest every recording of ``cfg.manifest`` and sample the training shards (see module doc).

    A listed file that is missing is one error (of the default manifest: saying to run ``make synth``,
    ``SYNTH_HINT``); ``engine`` (``pipeline.engine``; default local): how the recordings are ingested, the
    first failure stopping the dataset. Returns the done dataset folder.
    """
    manifest_path, pairs, size, seed = cfg.manifest, cfg.pairs, cfg.size, cfg.seed
    recs = load_manifest(manifest_path)
    train_recs = [r for r in recs if r.split == "train"]
    if not train_recs:
        raise SiamdepthError("no recording has split = \"train\": nothing to sample", manifest_path)
    for r in recs:
        check_files(r, missing_hint(manifest_path))

    ingested = _ingest_all(recs, size, engine, progress, log, cfg.max_damaged, store)
    val_recs = [r for r in recs if r.split == "val"]
    lengths = [ingested[r.id][1]["frames"] for r in train_recs]
    val_lengths = [ingested[r.id][1]["frames"] for r in val_recs]
    n_val = _resolve_val_pairs(pairs, cfg.val_pairs, lengths, val_lengths, manifest_path)
    _warn_repetition(pairs, n_val, sum(lengths) - (0 if val_recs else n_val), size, manifest_path)
    stage = declare(recs, ingested, pairs, size, seed, n_val, store)

    def work(folder: Path, manifest: dict) -> None:
        manifest.update(_dataset_record(manifest_path, recs, ingested, stage, pairs, size, n_val))
        if val_recs:
            train, _ = plan_samples(lengths, pairs, 0, seed)
            val = plan_val_recordings(val_lengths, n_val)
        else:
            train, val = plan_samples(lengths, pairs, n_val, seed)
        frames = [ingest.open_frames(ingested[r.id][0]) for r in train_recs]
        val_frames = [ingest.open_frames(ingested[r.id][0]) for r in val_recs] if val_recs else frames
        _write_pairs(folder, train, val, frames, val_frames, [r.id for r in train_recs],
                     [r.id for r in (val_recs or train_recs)],
                     {r: ingest.frame_numbers(d) for r, (d, _) in ingested.items()}, size, progress)

    result = cache.run_stage(stage, work, latest="latest" if set_latest else None)
    if log:
        src = f"{len(val_recs)} validation recording(s)" if val_recs else "held-out training frames"
        log(f"dataset: reused {result.folder}" if result.reused else
            f"dataset: wrote {pairs} train + {n_val} val pairs (from {src}) to {result.folder}")
    return result.folder


def _ingest_all(recs: list[Recording], size, engine, progress: bool, log, max_damaged: float,
                store: cache.Cache) -> dict:
    """Every recording ingested at ``size`` through ``engine`` (default local; the first failure stops):
    id -> (ingest folder, its manifest)."""
    engine = engine or LocalEngine()

    def ingest_one(r: Recording) -> bulk.BulkRow:
        return bulk.BulkRow(r.id, "done", ingest.ingest_recording(r, size, progress=progress and engine.inner_progress,
                                                                  log=log, max_damaged=max_damaged, store=store))

    rows = engine.run(recs, ingest_one, log or (lambda m: None), store=store, stop_on_failure=True)
    return {row.name: (row.out, ingest.read_ingest(row.out)) for row in rows}


def _dataset_record(manifest_path: Path, recs: list[Recording], ingested: dict, stage: cache.Stage, pairs: int,
                    size: tuple[int, int], n_val: int) -> dict:
    """What a dataset's manifest says about it: its source manifest, size, shards and recordings."""
    def rec_entry(r: Recording) -> dict:
        d, m = ingested[r.id]
        return {"id": r.id, "ingest_dir": str(d.resolve()), "ingest_key": d.name, "frames": m["frames"],
                "frame_start": m["frame_start"], "has_gt": m["has_gt"]}

    by_split = {split: [rec_entry(r) for r in recs if r.split == split] for split in ("train", "val", "test")}
    return {"manifest_path": str(manifest_path.resolve()), "size": list(size), "pairs": pairs,
            "shards": [o for o in stage.outs if o.startswith("train-")], "shard_size": SHARD_SIZE,
            "val_shard": "val.npy", "val_pairs": n_val, "index": "index.csv",
            "val_source": "recordings" if by_split["val"] else "frames",
            "train_recordings": by_split["train"], "val_recordings": by_split["val"],
            "test_recordings": by_split["test"]}


def declare(recs: list[Recording], ingested: dict, pairs: int, size: tuple[int, int], seed: int,
            val_pairs: int, store: cache.Cache | None = None) -> cache.Stage:
    """The dataset stage: deps = every recording's ingest key (with its id and split); params = how the pairs
    are sampled; outs = the shards, the validation shard and the index. ``ingested``: id -> (folder, manifest)."""
    params = {"pairs": pairs, "size": list(size), "seed": seed, "val_pairs": val_pairs, "shard_size": SHARD_SIZE}
    deps = {"recordings": [{"id": r.id, "split": r.split, "ingest": ingested[r.id][0].name} for r in recs]}
    shards = tuple(shard_name(i) for i in range(math.ceil(pairs / SHARD_SIZE)))
    hint = (pairs + val_pairs) * 2 * size[0] * size[1] * 3  # the shards and the validation shard, uint8 pairs
    return cache.Stage(STAGE, VERSION, params, deps, (*shards, "val.npy", "index.csv"), size_hint=hint, cache=store)


def _write_pairs(folder: Path, train: np.ndarray, val: np.ndarray, frames: list, val_frames: list,
                 train_ids: list[str], val_ids: list[str], numbers: dict, size: tuple[int, int],
                 progress: bool) -> None:
    """The training shards, ``val.npy`` and ``index.csv`` (where each pair came from) into ``folder``;
    ``numbers``: recording id -> source frame number of each ingested row."""
    index = io.StringIO()
    out = csv.writer(index, lineterminator="\n")
    out.writerow(["split", "shard", "row", "recording", "frame"])
    with tqdm(total=len(train) + len(val), desc="dataset", unit="pair", disable=not progress, leave=False) as bar:
        for s in range(math.ceil(len(train) / SHARD_SIZE)):
            block = train[s * SHARD_SIZE: (s + 1) * SHARD_SIZE]
            _write_split(folder / shard_name(s), block, frames, size, bar)
            for row, (r, f) in enumerate(block):
                out.writerow(["train", shard_name(s), row, train_ids[r], int(numbers[train_ids[r]][f])])
        _write_split(folder / "val.npy", val, val_frames, size, bar)
        for row, (r, f) in enumerate(val):
            out.writerow(["val", "val.npy", row, val_ids[r], int(numbers[val_ids[r]][f])])
    (folder / "index.csv").write_text(index.getvalue())
