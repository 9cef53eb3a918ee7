"""The ``adapt`` stage: a trained network fine-tuned on one recording by the paper's own self-supervised loss.

The paper's loss needs no labels, so every new recording can train the network on itself before it is processed.
Frames come from the recording's ingest entry (``frames.npy``, memory-mapped: memory does not grow with the
recording's length); a background thread reads the next batches out of it while the optimiser works
(``pipeline.io.threads.Prefetched``, ``PREFETCH_BATCHES`` queued). ``holdout = F`` keeps a trailing contiguous
block of ``round(F * frames)`` frames out of adaptation, for measurement only; ``holdout = 0`` adapts on every
frame (what ``infer --adapt`` does).

Proxy labels (``AdaptConfig.proxy = "SGBM"``, off by default; Tonioni et al., ICCV 2017): a classical matcher's
left-right-checked disparities of the frames the run draws, computed once per run into its work folder and removed
when it is done (``proxy_labels``; the matcher at the run's CPU thread count), and
``proxy_weight * models.losses.proxy_loss`` added to the loss; measured on the validation recordings and not
adopted (docs/experiments.md).

Declaration (``Stage``): name ``adapt``; deps: the ingest entry's key and the base checkpoint's sha256; params:
``AdaptConfig`` (steps, lr, loss preset, batch size, seed, holdout, evaluation cadence, proxy labels), the
resolved precision and,
on a CPU, the thread count (``resolved_threads``: the weights depend on it).
Outs: ``config.json`` (the settings and the base checkpoint), ``metrics.csv`` (every ``eval_every`` steps: loss
terms, and SSIM -- with ground truth also EPE -- on the adapted frames and on the held-out block), ``loss.png``,
``best.pt`` (highest SSIM on the adapted frames: a self-supervised criterion, the held-out block never chooses)
and ``last.pt``. Resumable: a killed run continues from its last ``last.pt`` in the stage's work folder.

The optimiser steps are ``pipeline.stages.train.train_one_epoch`` (the training stage's own loop: NaN stop,
autocast, tqdm), one call per ``eval_every`` steps; the measurements are ``models.scoring``'s, like everywhere.
"""
from __future__ import annotations

import contextlib
import json
import math
import sys
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import RandomSampler
from tqdm import tqdm

from models.losses import LossConfig
from models.scoring import score_network
from pipeline.checkpoint import load_checkpoint, load_model, save_checkpoint, set_rng_state
from pipeline.config import AugmentConfig
from pipeline.errors import SiamdepthError
from pipeline.io import cache
from pipeline.io.threads import Prefetched
from pipeline.plots import save_figure
from pipeline.precision import pick_device, pick_precision
from pipeline.proxy import PROXIES, PROXY_FILE, PROXY_ROWS_FILE, proxy_labels
from pipeline.stages import ingest, train

STAGE = "adapt"
VERSION = 3  # bumped when the same inputs and settings would give other weights
LOSS_PRESETS = ("plus", "paper")
OUTS = ("config.json", "metrics.csv", "loss.png", "best.pt", "last.pt")
METRIC_FIELDS = ("step", "loss", "l_l", "l_r", "l_c", "smooth", "proxy", "lr", "seconds", "adapted_ssim",
                 "adapted_epe_px", "heldout_ssim", "heldout_epe_px")
MAX_HOLDOUT = 0.5
#: batches read ahead of the optimiser by a background thread (bounded: ~0.44 MB each at 192x96, batch 4; ~1 MB
#: with proxy labels).
PREFETCH_BATCHES = 4


@dataclass(frozen=True)
class AdaptConfig:
    """Settings of one adaptation (defaults chosen on the validation recordings: docs/experiments.md).
    ``eval_frames``: evenly spaced frames of each block measured every ``eval_every`` steps. ``threads``: torch's
    CPU threads while adapting (None: ``CPU_THREADS``); the weights depend on it in their last bits, so the key
    holds the count resolved (``resolved_threads``)."""

    steps: int = 800
    lr: float = 1e-3
    schedule: str = "constant"  # or "cosine": lr_at_chunk
    loss: str = "plus"
    batch_size: int = 4
    seed: int = 0
    precision: str = "auto"
    holdout: float = 0.0
    eval_every: int = 50
    eval_frames: int = 32
    threads: int | None = None
    proxy: str = "none"
    proxy_weight: float = 1.0

    def validate(self, where: str | Path | None = None) -> AdaptConfig:
        if self.steps < 1:
            raise SiamdepthError(f"--steps must be at least 1, got {self.steps}", where)
        if not self.lr > 0:
            raise SiamdepthError(f"--lr must be positive, got {self.lr}", where)
        if self.schedule not in SCHEDULES:
            raise SiamdepthError(f"unknown lr schedule '{self.schedule}' (one of {', '.join(SCHEDULES)})", where)
        if self.loss not in LOSS_PRESETS:
            raise SiamdepthError(f"unknown loss preset '{self.loss}' (one of {', '.join(LOSS_PRESETS)})", where)
        if self.batch_size < 1 or self.eval_every < 1 or self.eval_frames < 1:
            raise SiamdepthError("batch size, eval_every and eval_frames must be at least 1", where)
        if self.proxy not in PROXIES:
            raise SiamdepthError(f"unknown proxy '{self.proxy}' (one of {', '.join(PROXIES)})", where)
        if not (math.isfinite(self.proxy_weight) and self.proxy_weight >= 0):
            raise SiamdepthError(f"the proxy weight must be finite and >= 0, got {self.proxy_weight}", where)
        if self.threads is not None and self.threads < 1:
            raise SiamdepthError(f"threads must be at least 1, got {self.threads}", where)
        if self.holdout != 0 and not 0 < self.holdout <= MAX_HOLDOUT:
            raise SiamdepthError(f"--holdout must be in (0, {MAX_HOLDOUT}] (or 0: adapt on every frame), "
                                 f"got {self.holdout}", where)
        return self

    def uses_proxy(self) -> bool:
        return self.proxy != "none" and self.proxy_weight > 0

    def key_params(self) -> dict:
        """The settings as cache keys hold them: every field, the proxy's only where proxy labels are used (a
        setting that changes nothing changes no key; an adaptation without them keeps its earlier key)."""
        params = asdict(self)
        if not self.uses_proxy():
            del params["proxy"], params["proxy_weight"]
        return params

    def loss_config(self):
        """The ``models.losses.LossConfig`` of the ``loss`` preset."""
        return getattr(LossConfig, self.loss)()


SCHEDULES = ("constant", "cosine")


def lr_at_chunk(cfg: AdaptConfig, chunk: int) -> float:
    """The learning rate of chunk ``chunk`` (steps ``chunk * eval_every`` on): ``lr`` throughout (``constant``),
    or ``lr`` times a half cosine from 1 to 0 over the run, taken at the chunk's middle step (of a shorter last
    chunk too) and held for the chunk (``cosine``). A function of the chunk alone, so a resumed run picks the same rates up."""
    if cfg.schedule == "constant":
        return cfg.lr
    start = chunk * cfg.eval_every
    mid = start + min(cfg.eval_every, cfg.steps - start) / 2
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * mid / cfg.steps))


def split_frames(n: int, holdout: float) -> tuple[np.ndarray, np.ndarray]:
    """``(adapt_rows, held_rows)`` of a recording of ``n`` frames: the held-out block is the trailing
    ``round(holdout * n)`` frames (none for ``holdout = 0``), the rest is adapted on. int64 arrays."""
    n_held = int(round(holdout * n))
    rows = np.arange(n, dtype=np.int64)
    return rows[: n - n_held], rows[n - n_held:]


def spaced(rows: np.ndarray, k: int) -> np.ndarray:
    """At most ``k`` evenly spaced entries of ``rows`` (all of them when there are fewer)."""
    if len(rows) <= k:
        return rows
    return rows[np.unique(np.linspace(0, len(rows) - 1, k).round().astype(np.int64))]


def batch_rows(rows: np.ndarray, cfg: AdaptConfig, chunk: int) -> np.ndarray:
    """The recording rows of chunk ``chunk``'s ``eval_every`` batches, (eval_every, batch_size) int64, drawn with
    replacement from ``rows`` by ``RandomSampler``; a function of ``(seed, chunk)`` only, so a resumed run draws
    what an uninterrupted one would."""
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + chunk)
    n = cfg.eval_every * cfg.batch_size
    picks = np.fromiter(RandomSampler(range(len(rows)), replacement=True, num_samples=n, generator=g), np.int64, n)
    return np.asarray(rows, np.int64)[picks].reshape(cfg.eval_every, cfg.batch_size)


class FrameBatches:
    """The batches ``(rows, left, right)`` of an ingest memmap ``frames`` (F, 2, H, W, 3) uint8 at the row numbers
    ``batches`` (N, B): ``rows`` an int64 tensor (B,), left and right contiguous (B, 3, H, W) uint8 tensors (the
    training loader's format). Read by numpy alone (one copy out of the memmap), so that a prefetch thread
    reading them takes no share of torch's OpenMP threads. With ``proxy = (rows, labels)`` (``proxy_labels``:
    sorted recording rows and their (N, 2, H, W) labels) each batch also carries its rows' labels, a float32
    (B, 2, H, W) tensor."""

    def __init__(self, frames: np.ndarray, batches: np.ndarray, proxy: tuple[np.ndarray, np.ndarray] | None = None):
        self.frames, self.batches, self.proxy = frames, np.asarray(batches, np.int64), proxy

    def __len__(self) -> int:
        return len(self.batches)

    def __iter__(self):
        _, _, h, w, c = self.frames.shape
        for rows in self.batches:
            pair = np.empty((2, len(rows), c, h, w), np.uint8)
            for j, r in enumerate(rows):
                pair[:, j] = self.frames[r].transpose(0, 3, 1, 2)
            both = torch.from_numpy(pair)
            if self.proxy is None:
                yield torch.from_numpy(rows.copy()), both[0], both[1]
            else:
                have, labels = self.proxy
                at = np.searchsorted(have, rows)
                if not np.array_equal(have[np.minimum(at, len(have) - 1)], rows):
                    raise ValueError(f"no proxy labels for rows {sorted(set(rows.tolist()) - set(have.tolist()))}")
                lab = np.stack([np.asarray(labels[i], np.float32) for i in at])
                yield torch.from_numpy(rows.copy()), both[0], both[1], torch.from_numpy(lab)


def cv2_threads(n: int | None):
    """``with cv2_threads(n):`` OpenCV's threads set to ``n`` (None: left alone), restored after."""
    return _threads(cv2.getNumThreads, cv2.setNumThreads, n)


@torch.no_grad()
def measure(model: torch.nn.Module, frames: np.ndarray, rows: np.ndarray, gt: np.ndarray | None,
            device: torch.device, precision: str, batch_size: int = 8) -> dict:
    """Pooled SSIM of both reconstructions (``models.scoring``) over ``rows``, and the EPE (px) of D_l against
    ``gt`` (F, H, W) float32 px (NaN invalid) where given. ``{"ssim": nan, "epe_px": nan}`` for no rows."""
    if len(rows) == 0:
        return {"ssim": float("nan"), "epe_px": float("nan")}
    was = model.training
    model.eval()
    s_all, err, n_px = [], 0.0, 0
    try:
        for i in range(0, len(rows), batch_size):
            idx = rows[i:i + batch_size]
            pair = torch.from_numpy(np.array(frames[idx])).to(device)
            x = pair.permute(1, 0, 4, 2, 3).float().div_(255.0)  # (2, B, 3, H, W)
            d_l, _, s_l, s_r = score_network(model, x[0], x[1], precision)
            s_all += [s_l.double().cpu(), s_r.double().cpu()]
            if gt is not None:
                pred = d_l[:, 0].float().cpu().numpy()
                for j, r in enumerate(idx):
                    valid = np.isfinite(gt[r]) & (gt[r] > 0)
                    err += float(np.abs(pred[j] - gt[r])[valid].sum())
                    n_px += int(valid.sum())
    finally:
        model.train(was)
    ssim = float(torch.cat(s_all).mean())
    return {"ssim": ssim, "epe_px": err / n_px if n_px else float("nan")}


def open_gt_left(path: Path) -> np.ndarray:
    """The ``left`` ground-truth array of an ingest ``gt.npz`` memory-mapped read-only, (F, H, W) float32 px:
    ingest stores its members uncompressed, so each ``.npy`` is a contiguous run of the file."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("left.npy")
        if info.compress_type != zipfile.ZIP_STORED:
            raise SiamdepthError("ground truth is compressed; expected the ingest stage's stored gt.npz", path)
    with open(path, "rb") as fh:
        fh.seek(info.header_offset)
        local = fh.read(30)  # the local file header: name and extra-field lengths at bytes 26..29
        start = info.header_offset + 30 + int.from_bytes(local[26:28], "little") + int.from_bytes(local[28:30],
                                                                                                  "little")
        fh.seek(start)
        version = np.lib.format.read_magic(fh)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(fh)
        offset = fh.tell()
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")


#: torch's CPU threads of an adaptation unless ``AdaptConfig.threads`` says otherwise. The small network at batch
#: 4 does not fill two cores (two one-thread adaptations side by side: 1.54x the steps per second of one
#: two-thread run, docs/experiments.md), and the weights depend on the thread count in their last bits, which
#: compound over the steps: one fixed count makes an adaptation the same on every machine and in every command
#: (``adapt``, ``infer --adapt``, ``eval --adapt``, bulk), which then share their cache entries.
CPU_THREADS = 1


def resolved_threads(cfg: AdaptConfig, device: torch.device) -> int | None:
    """The CPU threads an adaptation on ``device`` runs with (None on a GPU, where the count does not matter)."""
    if device.type != "cpu":
        return None
    return cfg.threads or CPU_THREADS


def adapt_stage(ingest_key: str, checkpoint_sha256: str, cfg: AdaptConfig, precision: str,
                threads: int | None = None, store: cache.Cache | None = None) -> cache.Stage:
    """The stage declaration of adapting the checkpoint ``checkpoint_sha256`` to the ingest entry ``ingest_key``
    (``precision``: the resolved "bf16" | "fp32"; ``threads``: ``resolved_threads``)."""
    params = {**cfg.key_params(), "precision": precision, "threads": threads}
    deps = {"ingest": ingest_key, "checkpoint": checkpoint_sha256}
    return cache.Stage(STAGE, VERSION, params, deps, OUTS, cache=store)


def _nan_to_none(row: dict) -> dict:
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in row.items()}


def write_metrics(path: Path, rows: list[dict]) -> None:
    cache.write_csv_atomic(path, rows, METRIC_FIELDS)


def plot_adaptation(path: Path, rows: list[dict], title: str) -> None:
    """loss.png: the loss over steps (left); SSIM and, where measured, EPE of both blocks (right)."""
    # lazy: matplotlib takes about a second to import; loaded only when a figure is drawn
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    pts = [(r["step"], r["loss"]) for r in rows if r.get("loss") is not None]
    if pts:
        a1.plot(*zip(*pts, strict=True), marker="o", label="loss")
    a1.set_xlabel("step")
    a1.set_ylabel("training loss (mean over the steps since the last row)")
    a2e = None
    for i, block in enumerate(("adapted", "heldout")):
        for metric, style in (("ssim", "-"), ("epe_px", "--")):
            pts = [(r["step"], r[f"{block}_{metric}"]) for r in rows if r.get(f"{block}_{metric}") is not None]
            if not pts:
                continue
            ax = a2
            if metric == "epe_px":
                ax = a2e = a2e or a2.twinx()
                ax.set_ylabel("EPE (px, dashed)")
            ax.plot(*zip(*pts, strict=True), style, marker="o", color=f"C{i}", label=f"{block} {metric}")
    a2.set_xlabel("step (0 = base network)")
    a2.set_ylabel("mean SSIM of reconstructions (solid)")
    handles = [h for ax in (a2, a2e) if ax is not None for h in ax.get_legend_handles_labels()[0]]
    if handles:
        a2.legend(handles=handles, fontsize=8)
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)


@dataclass
class AdaptInput:
    """What the work needs: the opened ingest entry, the base checkpoint, the device."""

    frames: np.ndarray
    gt: np.ndarray | None
    checkpoint: Path
    device: torch.device
    precision: str
    name: str


def _resume_state(work: Path, model, optimizer) -> tuple[int, list[dict]]:
    """(steps done, metric rows) from ``work/last.pt`` of a killed run, else (0, [])."""
    last = work / "last.pt"
    if not last.is_file():
        return 0, []
    ck = load_checkpoint(last)
    model.load_state_dict(ck["model"])
    optimizer.load_state_dict(ck["optimizer"])
    set_rng_state(ck["rng"])
    return int(ck["epoch"]), list(ck["metrics"])


def run_adaptation(inp: AdaptInput, cfg: AdaptConfig, work: Path, manifest: dict, *, progress: bool = True,
                   log: Callable[[str], None] = print) -> None:
    """The stage's work: adapt, measuring every ``eval_every`` steps, checkpointing into ``work``."""
    lm = load_model(inp.checkpoint, inp.device)
    model, arch = lm.model, lm.arch
    loss_cfg = cfg.loss_config()
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    adapt_rows, held_rows = split_frames(len(inp.frames), cfg.holdout)
    if len(adapt_rows) < cfg.batch_size:
        raise SiamdepthError(f"{len(adapt_rows)} frames to adapt on, fewer than one batch ({cfg.batch_size})",
                             inp.name)
    probe = {"adapted": spaced(adapt_rows, cfg.eval_frames), "heldout": spaced(held_rows, cfg.eval_frames)}
    config = {"base_checkpoint": str(inp.checkpoint), "base_sha256": lm.sha256, "base_config": lm.config,
              "adapt": asdict(cfg), "precision": inp.precision, "recording": inp.name,
              "threads": resolved_threads(cfg, inp.device),
              "adapted_frames": [int(adapt_rows[0]), int(adapt_rows[-1]) + 1],
              "heldout_frames": [int(held_rows[0]), int(held_rows[-1]) + 1] if len(held_rows) else None}
    cache.write_json_atomic(work / "config.json", config)
    ck_config = {**lm.config, "adapted_from": {"checkpoint": str(inp.checkpoint), "sha256": lm.sha256,
                                               "recording": inp.name, "adapt": asdict(cfg)}}
    done, rows = _resume_state(work, model, optimizer)

    def measure_row(step: int, stats=None) -> dict:
        row = {"step": step}
        if stats is not None:
            row.update(loss=stats.loss, l_l=stats.l_l, l_r=stats.l_r, l_c=stats.l_c, smooth=stats.smooth,
                       proxy=stats.proxy, lr=stats.lr, seconds=stats.seconds)
        for block, rws in probe.items():
            m = measure(model, inp.frames, rws, inp.gt, inp.device, inp.precision, cfg.batch_size)
            row[f"{block}_ssim"], row[f"{block}_epe_px"] = m["ssim"], m["epe_px"]
        return _nan_to_none(row)

    if not rows:
        rows = [measure_row(0)]
        save_checkpoint(work / "best.pt", model=model, epoch=0, config=ck_config, metrics=rows)
    n_chunks = -(-cfg.steps // cfg.eval_every)

    def chunk_batches(chunk: int) -> np.ndarray:
        return batch_rows(adapt_rows, cfg, chunk)[:min(cfg.eval_every, cfg.steps - chunk * cfg.eval_every)]

    proxy = None
    if cfg.uses_proxy() and done < cfg.steps:  # labels of the rows the run draws (a function of seed and chunk)
        drawn = np.concatenate([chunk_batches(c).ravel() for c in range(n_chunks)])
        with cv2_threads(resolved_threads(cfg, inp.device)):
            proxy = proxy_labels(inp.frames, drawn, cfg.proxy, work, progress=progress,
                                 desc=f"adapt {inp.name}: {cfg.proxy} proxy labels")
    no_aug = AugmentConfig(flip=False, colour=False)
    amp = inp.precision == "bf16"
    if 0 < done < cfg.steps:
        log(f"adapt {inp.name}: resuming at step {done} of {cfg.steps}")
    bar = tqdm(total=cfg.steps, initial=done, desc=f"adapt {inp.name}", disable=not progress, leave=False,
               file=sys.stderr, dynamic_ncols=True)  # one bar over every step: its ETA is the run's
    for chunk in range(done // cfg.eval_every, n_chunks):
        steps = min(cfg.eval_every, cfg.steps - chunk * cfg.eval_every)
        for group in optimizer.param_groups:
            group["lr"] = lr_at_chunk(cfg, chunk)
        reader = FrameBatches(inp.frames, chunk_batches(chunk), proxy)
        with Prefetched(reader, PREFETCH_BATCHES, "siamdepth-adapt-batches") as batches:
            st = train.StepSettings(loss_cfg, arch, no_aug, cfg.seed, amp=amp, max_steps=steps,
                              proxy_weight=cfg.proxy_weight if proxy is not None else 0.0)
            stats = train.train_one_epoch(model, batches, optimizer, inp.device, st, epoch=chunk, progress=progress, bar=bar)
        done = chunk * cfg.eval_every + steps
        rows.append(measure_row(done, stats))
        best = max(rows, key=lambda r: -1.0 if r["adapted_ssim"] is None else r["adapted_ssim"])
        if best is rows[-1]:
            save_checkpoint(work / "best.pt", model=model, epoch=done, config=ck_config, metrics=rows)
        save_checkpoint(work / "last.pt", model=model, optimizer=optimizer, epoch=done, config=ck_config,
                        metrics=rows)
        write_metrics(work / "metrics.csv", rows)
    bar.close()
    write_metrics(work / "metrics.csv", rows)
    del proxy
    for name in (PROXY_FILE, PROXY_ROWS_FILE):  # not outputs: re-made from the ingest entry if ever needed
        (work / name).unlink(missing_ok=True)
    plot_adaptation(work / "loss.png", rows, f"adapt {inp.name} ({arch}, {cfg.loss} loss, lr {cfg.lr:g})")
    best = max(rows, key=lambda r: -1.0 if r["adapted_ssim"] is None else r["adapted_ssim"])
    manifest.update(recording=inp.name, base_checkpoint=str(inp.checkpoint), base_sha256=lm.sha256,
                    steps=done, best_step=best["step"], first=rows[0], final=rows[-1], best=best)


def read_base(checkpoint: str | Path) -> tuple[Path, tuple[int, int], str]:
    """The base checkpoint's path, training size and sha256 (refuses non-checkpoints and pickle payloads)."""
    checkpoint = Path(checkpoint)
    ck = load_checkpoint(checkpoint)
    size = tuple(int(v) for v in ck["config"].get("size") or ingest.DEFAULT_SIZE)
    return checkpoint, size, cache.file_identity(checkpoint)["sha256"]


def declare(rec, base: tuple[Path, tuple[int, int], str], cfg: AdaptConfig, dev: torch.device, progress: bool,
             log: Callable[[str], None], store: cache.Cache) -> tuple[cache.Stage, Path, str]:
    """The stage declaration of adapting ``base`` (``read_base``) to ``rec`` (ingested first, cached) in ``store``,
    the ingest folder and the resolved precision."""
    cfg.validate(rec.video)
    prec = pick_precision(dev, cfg.precision)
    folder = ingest.ingest_recording(rec, base[1], progress=progress, log=log, store=store)
    return adapt_stage(folder.name, base[2], cfg, prec, resolved_threads(cfg, dev), store), folder, prec


def _prepare(rec, checkpoint: str | Path, cfg: AdaptConfig, device, progress: bool, log: Callable[[str], None],
             store: cache.Cache) -> tuple[cache.Stage, AdaptInput]:
    """The stage declaration and inputs of adapting ``checkpoint`` to ``rec``."""
    cfg.validate(rec.video)
    base = read_base(checkpoint)  # before any work
    dev = pick_device(device)
    stage, folder, prec = declare(rec, base, cfg, dev, progress, log, store)
    gt = open_gt_left(folder / "gt.npz") if (folder / "gt.npz").is_file() else None
    return stage, AdaptInput(ingest.open_frames(folder), gt, base[0], dev, prec, rec.id)


def adapt_recording(rec, checkpoint: str | Path, cfg: AdaptConfig = AdaptConfig(), *, device=None,
                    progress: bool = True, log: Callable[[str], None] = print,
                    store: cache.Cache | None = None) -> cache.StageResult:
    """Adapt ``checkpoint`` to the manifest ``Recording`` ``rec`` (ingested at the checkpoint's training size
    first, cached) in the cache ``store`` (None: ``Cache.resolve()``). Returns the stage result; ``result.folder /
    "best.pt"`` is the adapted network."""
    stage, inp = _prepare(rec, checkpoint, cfg, device, progress, log, store or cache.Cache.resolve())
    with torch_threads(resolved_threads(cfg, inp.device)):
        res = cache.run_stage(stage, lambda work, m: run_adaptation(inp, cfg, work, m, progress=progress, log=log),
                              resume=True)
    m = res.manifest
    log(f"adapt {rec.id}: {'reused' if res.reused else 'adapted'} {res.folder} "
        f"(SSIM {_fmt(m['first'].get('adapted_ssim'))} -> {_fmt(m['best'].get('adapted_ssim'))} on the adapted frames"
        + (f", held-out {_fmt(m['first'].get('heldout_ssim'))} -> {_fmt(m['best'].get('heldout_ssim'))}"
           if m["best"].get("heldout_ssim") is not None else "") + ")")
    return res


def torch_threads(n: int | None):
    """``with torch_threads(n):`` torch's intra-op threads set to ``n`` (None: left alone), restored after."""
    return _threads(torch.get_num_threads, torch.set_num_threads, n)


@contextlib.contextmanager
def _threads(get: Callable[[], int], set_to: Callable[[int], None], n: int | None):
    before = get()
    if n is not None:
        set_to(n)
    try:
        yield
    finally:
        set_to(before)


def adapted_model(rec, base, cfg: AdaptConfig, device: torch.device, *, progress: bool = True,
                  log: Callable[[str], None] = print, store: cache.Cache | None = None):
    """``base`` (a ``LoadedModel`` of a checkpoint file) adapted to ``rec``: the adapted ``best.pt`` loaded
    (its config's ``adapted_from`` names the base checkpoint)."""
    if base.path is None:
        raise SiamdepthError("adaptation needs a base checkpoint file")
    res = adapt_recording(rec, base.path, cfg, device=device, progress=progress, log=log, store=store)
    return load_model(res.folder / "best.pt", device, expect_arch=base.arch)


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.4f}"


def read_config(folder: Path) -> dict:
    return json.loads((Path(folder) / "config.json").read_text())


__all__ = ["AdaptConfig", "adapt_recording", "resolved_threads", "torch_threads", "cv2_threads", "CPU_THREADS",
           "adapted_model", "adapt_stage", "declare", "read_base", "split_frames", "measure", "run_adaptation", "proxy_labels", "FrameBatches"]
