"""Training stage: the Basic / Siamese autoencoder on dataset shards (torchvision-references style).

``main(cfg, dataset_dir, resume=False) -> Path`` trains and publishes a run folder, the cache entry of the stage
``Stage("train", VERSION, params = TrainConfig.key_params() with the resolved precision, deps = {"dataset":
<the dataset's key>})`` run through ``cache.run_stage``, at ``<cache root>/train/<key>/``::

    config.json    the TrainConfig (load it back with ``config.load_config(path)``)
    metrics.csv    one row per epoch: epoch, loss, l_l, l_r, l_c, smooth, (proxy: with proxy labels), lr, val_ssim, val_ssim_smooth (the
                   mean over ``eval.select_window`` epochs that picks best.pt), test_ssim, val_epe_px,
                   test_epe_px (EPE of D_l where the recordings have ground truth: reported, never used to
                   choose), val_disp_std_px, test_disp_std_px (mean spatial std of D_l: ~0 = a constant map),
                   seconds, pairs_per_s, eval_seconds. Row ``epoch = 0`` is the UNTRAINED network (evaluation only).
    loss.png       loss terms and SSIMs per epoch
    last.pt        checkpoint after the last epoch; best.pt: the epoch with the best val_ssim_smooth (both hold the
                   config: ``checkpoint.load_model`` rebuilds the network from the file alone)
    manifest.json  written last: the declaration, untrained / best / final SSIMs, ``collapsed``, timings

Work in progress lives in the stage's work folder ``<cache root>/train/.<key>.work/`` (``last.pt`` written
after every epoch); the runner renames it into place with ``manifest.json`` inside, so a killed run never
looks finished, and ``resume=True`` continues it from its ``last.pt``. Data order (a seeded
``DistributedSampler``, also with one process) and augmentation (a function of seed, epoch and sample index,
see ``augment.py``) do not depend on any RNG stream, so a resumed run ends with the same weights as an
uninterrupted one (bitwise on CPU).

"Latest": every run (built or reused) sets the pointer ``latest-<arch>`` (``Cache.read_latest("train",
"latest-siamese")``), which a bare ``siamdepth infer`` reads; the runs an evaluation trains (``eval-seeds``)
leave it where it was (``set_latest=False``).

Evaluation = the paper's measure: mean SSIM of I_l vs I_l* and I_r vs I_r*, pooled, through ``models.scoring``
under the run's precision (``train_loop.evaluate``). ``val_ssim`` on the val shard, smoothed over ``eval.select_window`` epochs, picks ``best.pt``;
``test_ssim`` on a fixed slice of the held-out test recording is reported only. A run whose final disparity
maps are spatially constant warns and is marked ``"collapsed": true`` in its manifest.

Distributed: under ``torchrun --nproc_per_node=N`` the same entry uses DistributedDataParallel
(``pipeline.distributed``); ``batch_size`` stays the GLOBAL batch (each rank gets ``batch_size // N``) and
BatchNorm is synchronised across ranks. Rank 0 alone evaluates, writes and publishes; the others wait at
barriers.

Device: ``precision.pick_device()`` (CUDA, ``cuda:LOCAL_RANK`` under torchrun, else CPU). ``cfg.precision``
"auto": bf16 autocast for the network where the device has bf16 (``pipeline.precision``), with channels_last;
the losses stay float32. On CUDA also pinned memory and non-blocking copies of uint8 batches. The cache key and
the manifest hold the resolved precision; the manifest also the device that ran.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from models.stereo import StereoNet
from pipeline.checkpoint import load_checkpoint, save_checkpoint, set_rng_state
from pipeline.config import TrainConfig
from pipeline.distributed import (
    DistInfo,
    barrier,
    broadcast_object,
    cleanup,
    init_distributed,
    wrap_model,
)
from pipeline.errors import SiamdepthError, warn
from pipeline.io import cache, shards
from pipeline.plots import save_figure
from pipeline.precision import pick_device, pick_precision
from pipeline.proxy import PROXY_FILE, PROXY_ROWS_FILE, StoredPairs, proxy_labels
from pipeline.stages.train_loop import (
    LOSS_TERMS,
    EpochStats,
    StepSettings,
    collapse_message,
    evaluate_sets,
    load_eval_sets,
    make_loader,
    smoothed_val_ssim,
    train_one_epoch,
)

STAGE = "train"
VERSION = 4  # 4: the match network's right map made from its left one at inference (the epochs' scores, best.pt)
OUTS = ("config.json", "metrics.csv", "loss.png", "best.pt", "last.pt")
METRIC_FIELDS = ("epoch", *LOSS_TERMS, "lr", "val_ssim", "val_ssim_smooth", "test_ssim", "val_epe_px", "test_epe_px",
                 "val_disp_std_px", "test_disp_std_px",
                 "seconds", "pairs_per_s", "eval_seconds")


# ------------------------------------------------------------------------------------------------
# declaration, latest pointers


def dataset_key(dataset_dir: str | Path) -> str:
    """The dataset stage's key (its manifest's ``key``), else a hash of its manifest file."""
    mf = Path(dataset_dir) / cache.MANIFEST
    if not mf.is_file():
        raise SiamdepthError("not a dataset folder (no manifest.json; run `siamdepth dataset`)", dataset_dir)
    try:
        m = json.loads(mf.read_text())
    except json.JSONDecodeError as e:
        raise SiamdepthError(f"unreadable dataset manifest ({e})", mf) from None
    return str(m.get("key") or cache.file_identity(mf)["sha256"][:20])


def resolved_precision(cfg: TrainConfig, device: torch.device | None = None) -> str:
    """``cfg.precision`` as it runs on ``device`` (default: ``pick_device()``): "bf16" or "fp32"."""
    return pick_precision(device or pick_device(), cfg.precision)


def declare(cfg: TrainConfig, dataset_dir: str | Path, device: torch.device | None = None,
            store: cache.Cache | None = None) -> cache.Stage:
    """The run's stage declaration in ``store``: every result-changing field, "auto" precision resolved for
    ``device`` (the same computation has one key; the same config on a machine without bf16 another)."""
    return cache.Stage(STAGE, VERSION, params={**cfg.key_params(), "precision": resolved_precision(cfg, device)},
                       deps={"dataset": dataset_key(dataset_dir)}, outs=OUTS, cache=store)


def latest_name(arch: str) -> str:
    """The name of the ``latest`` pointer a run of ``arch`` sets: ``latest-siamese`` / ``latest-basic``."""
    return f"latest-{arch}"


def latest_dataset(store: cache.Cache) -> Path | None:
    """The dataset the last ``siamdepth dataset`` returned (the dataset stage's ``latest`` pointer), else None."""
    return store.read_latest("dataset")


# ------------------------------------------------------------------------------------------------
# model, optimiser, run state


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def build_model(cfg: TrainConfig) -> nn.Module:
    """The untrained network of ``cfg.model`` (its initialisation draws from torch's RNG: seed it first)."""
    return StereoNet(cfg.model)


def build_optimizer(cfg: TrainConfig, model: nn.Module):
    """Adam and its StepLR schedule (``cfg.optim``) -> (optimizer, scheduler)."""
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.optim.lr_step, gamma=cfg.optim.lr_gamma)
    return optimizer, scheduler


@dataclass
class Run:
    """One run's fixed settings, as the steps of ``main`` share them."""

    cfg: TrainConfig
    dataset_dir: Path
    stage: cache.Stage
    device: torch.device
    precision: str
    info: DistInfo
    progress: bool

    @property
    def amp(self) -> bool:
        return self.precision == "bf16"

    def checkpoint_extra(self) -> dict:
        return {"version": VERSION, "key": self.stage.key, "dataset_key": self.stage.deps["dataset"],
                "precision": self.precision, "device": self.device.type}


@dataclass
class RunState:
    """What changes from epoch to epoch (and what ``last.pt`` stores)."""

    model: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    rows: list[dict] = field(default_factory=list)
    best_val: float = -math.inf
    epochs_done: int = 0
    collapse: str | None = None  # the collapse warning of the finished run, if any

    def restore(self, ckpt: dict) -> None:
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.epochs_done = int(ckpt["epoch"])
        self.rows = list(ckpt.get("metrics", []))
        self.best_val = float(ckpt.get("best_val_ssim", -math.inf))
        set_rng_state(ckpt["rng"])


# ------------------------------------------------------------------------------------------------
# the stage


def main(cfg: TrainConfig, dataset_dir: str | Path, resume: bool = False, *, progress: bool = True,
         set_latest: bool = True, store: cache.Cache | None = None) -> Path:
    """Train (or find already trained) into the cache ``store`` (None: ``Cache.resolve()``) and return the run
    folder. ``resume``: continue an unfinished run of this configuration from its ``last.pt`` (without it, such a
    run is an error). ``set_latest=False``: leave the ``latest-<arch>`` pointer as it is (the runs ``eval-seeds``
    trains). See the module docstring."""
    cfg = cfg.validate()
    store = store or cache.Cache.resolve()
    dataset_dir = Path(dataset_dir)
    info, owned = init_distributed()
    try:
        device = pick_device()
        if device.type == "cuda":
            torch.backends.cudnn.benchmark = True
        run = Run(cfg, dataset_dir, declare(cfg, dataset_dir, device, store), device, resolved_precision(cfg, device),
                  info, progress)
        finished: list[RunState] = []
        result = cache.run_stage(run.stage, lambda folder, manifest: finished.append(
            _train(run, resume, folder, manifest)), resume=True,
            latest=latest_name(cfg.model.arch) if set_latest else None,
            lead=info.is_main)
        barrier(info)
        if info.is_main and result.reused:
            print(f"already trained: {result.folder}")
        if info.is_main and finished and finished[0].collapse:
            warn(finished[0].collapse, result.folder)
        return result.folder
    finally:
        cleanup(owned)


def run(cfg: TrainConfig, store: cache.Cache, *, dataset: str | Path | None = None, resume: bool = False) -> Path:
    """``siamdepth train``: ``main`` on ``dataset`` (None: the latest ``siamdepth dataset`` result of ``store``, an
    error naming the cache root when there is none). Returns the run folder."""
    if dataset is None:
        dataset = latest_dataset(store)
        if dataset is None:
            root = store.root.resolve()
            raise SiamdepthError(f"no dataset found in the cache root {root} (run `siamdepth dataset` there, point "
                                 f"--cache-dir or ${cache.ENV_CACHE} at the cache that holds it, or pass --dataset "
                                 "DIR)", root / "dataset")
    return main(cfg, dataset, resume=resume, store=store)


def _train(run: Run, resume: bool, folder: Path, manifest: dict) -> RunState:
    """The stage's work, on every rank: data, model, the (resumed) state, the epochs. Rank 0 writes the outs
    into ``folder`` (the stage's work folder) and the summary into ``manifest``."""
    cfg, info = run.cfg, run.info
    _check_size(run)
    ckpt = _start(folder, resume, info)  # (empties the work folder of a run without a checkpoint)
    pairs = shards.PairDataset(run.dataset_dir, split="train")
    loader, sampler = make_loader(pairs, cfg, info, run.device, _labels(run, pairs, folder))
    evalsets = load_eval_sets(run.dataset_dir, cfg) if info.is_main else (None, None)
    state = _build_state(run, ckpt)
    if info.is_main and ckpt is not None:
        print(f"resuming {folder} after epoch {state.epochs_done}/{cfg.epochs}")
    elif info.is_main:
        cache.write_json_atomic(folder / "config.json", cfg.to_dict())
        state.rows.append({"epoch": 0, "lr": None, **dict.fromkeys(LOSS_TERMS), "seconds": 0.0,
                           "pairs_per_s": None, "val_ssim_smooth": None, **_evaluated(run, state, evalsets)})
    del ckpt
    try:
        for epoch in range(state.epochs_done, cfg.epochs):
            _one_epoch(run, state, loader, sampler, epoch, evalsets, folder)
    except KeyboardInterrupt:
        if info.is_main:
            print(f"interrupted after epoch {state.epochs_done}/{cfg.epochs}; continue with --resume: {folder}",
                  file=sys.stderr)
        raise
    barrier(info)
    if info.is_main:
        for name in (PROXY_FILE, PROXY_ROWS_FILE):  # work files, made again from the dataset if ever needed
            (folder / name).unlink(missing_ok=True)
        manifest.update(_summary(run, state.rows))
        state.collapse = collapse_message(state.rows)
    return state


def _labels(run: Run, pairs, folder: Path) -> np.ndarray | None:
    """The proxy labels of every train pair (``cfg.proxy``'s confident disparities, (N, 2, H, W) px, NaN
    unlabelled) in the work folder, made once by rank 0 (a resumed run reuses them); None without proxy."""
    if not run.cfg.uses_proxy():
        return None
    rows, stored = np.arange(len(pairs)), StoredPairs(pairs)
    made = proxy_labels(stored, rows, run.cfg.proxy, folder, progress=run.progress) if run.info.is_main else None
    barrier(run.info)  # the other ranks read what rank 0 wrote
    return (made or proxy_labels(stored, rows, run.cfg.proxy, folder, progress=False))[1]


def _check_size(run: Run) -> None:
    mf = run.dataset_dir / cache.MANIFEST
    ds_size = tuple(json.loads(mf.read_text()).get("size", run.cfg.size))
    if tuple(run.cfg.size) != ds_size:
        raise SiamdepthError(f"dataset pairs are {ds_size[0]}x{ds_size[1]} but the config says "
                             f"{run.cfg.size[0]}x{run.cfg.size[1]} (set size in the config)", mf)


def _start(folder: Path, resume: bool, info: DistInfo) -> dict | None:
    """The checkpoint to continue from (``resume`` and a ``last.pt`` in the work folder), else None with the
    work folder emptied. Rank 0 decides; every rank gets the same answer or raises the same error."""
    ckpt, error = None, None
    if info.is_main:
        last = folder / "last.pt"
        try:
            if last.exists() and not resume:
                raise SiamdepthError("an unfinished run of this configuration is here; continue it with "
                                     "--resume (or delete the folder to start over)", folder)
            if last.exists():
                ckpt = load_checkpoint(last, "cpu")
            else:  # a run killed before its first checkpoint: start over
                for p in folder.iterdir():
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
        except SiamdepthError as e:
            error = str(e)
    ckpt, error = broadcast_object((ckpt, error), info)
    if error is not None:
        raise SiamdepthError(error)
    return ckpt


def _build_state(run: Run, ckpt: dict | None) -> RunState:
    """Seeded network (with ``ckpt``'s weights), on the device (DDP-wrapped when distributed), its optimiser
    and schedule (restored from ``ckpt``, RNG states too)."""
    seed_everything(run.cfg.seed)
    net = build_model(run.cfg)
    if ckpt is not None:
        net.load_state_dict(ckpt["model"])
    model = wrap_model(net, run.device, run.info, sync_bn=run.cfg.sync_bn, channels_last=run.amp)
    state = RunState(model, *build_optimizer(run.cfg, model))
    if ckpt is not None:
        state.restore(ckpt)
    return state


def _evaluated(run: Run, state: RunState, evalsets) -> dict:
    t0 = time.perf_counter()
    row = evaluate_sets(state.model, *evalsets, run.device, run.precision, run.cfg.eval.batch_size)
    row["eval_seconds"] = time.perf_counter() - t0
    return row


def _one_epoch(run: Run, state: RunState, loader, sampler, epoch: int, evalsets, folder: Path) -> None:
    cfg = run.cfg
    sampler.set_epoch(epoch)
    try:
        st = StepSettings(cfg.loss, cfg.model.arch, cfg.augment, cfg.seed, amp=run.amp, max_steps=cfg.steps_per_epoch,
                          world_size=run.info.world_size, clip_grad_norm=cfg.optim.clip_grad_norm,
                          proxy_weight=cfg.proxy_weight if cfg.uses_proxy() else 0.0)
        stats = train_one_epoch(state.model, loader, state.optimizer, run.device, st, epoch=epoch,
                                progress=run.progress and run.info.is_main, desc=f"epoch {epoch + 1}/{cfg.epochs}")
    except SiamdepthError as e:
        last = folder / "last.pt"
        kept = f"the last good checkpoint (epoch {epoch}) is kept: {last}" if last.exists() else \
            "no checkpoint was written yet"
        raise SiamdepthError(f"{e}; {kept}", folder) from None
    state.scheduler.step()
    state.epochs_done = epoch + 1
    if run.info.is_main:
        _record_epoch(run, state, stats, evalsets, folder)


def _record_epoch(run: Run, state: RunState, stats: EpochStats, evalsets, folder: Path) -> None:
    """Rank 0 after an epoch: evaluate, then last.pt (best.pt when val improved), metrics.csv, loss.png."""
    cfg = run.cfg
    row = {k: v for k, v in dataclasses.asdict(stats).items() if k != "steps"}
    row.update(_evaluated(run, state, evalsets))
    state.rows.append(row)
    row["val_ssim_smooth"] = smoothed_val_ssim(state.rows, cfg.eval.select_window)
    improved = row["val_ssim_smooth"] is not None and row["val_ssim_smooth"] > state.best_val
    if improved:
        state.best_val = row["val_ssim_smooth"]
    last = folder / "last.pt"
    save_checkpoint(last, model=state.model, optimizer=state.optimizer, scheduler=state.scheduler,
                    epoch=state.epochs_done, config=cfg.to_dict(), metrics=state.rows, best_val_ssim=state.best_val,
                    **run.checkpoint_extra())
    if improved or (evalsets[0] is None and state.epochs_done == cfg.epochs):
        tmp = folder / ".best.pt.tmp"
        shutil.copyfile(last, tmp)
        os.replace(tmp, folder / "best.pt")
    write_metrics_csv(folder / "metrics.csv", state.rows, cfg.uses_proxy())
    plot_curves(folder / "loss.png", state.rows, title=f"{cfg.name}: {cfg.model.arch}, width {cfg.model.width}")
    tqdm.write(f"epoch {state.epochs_done}/{cfg.epochs}: loss {stats.loss:.4f}  val_ssim {_fmt(row['val_ssim'])}  "
               f"(smoothed {_fmt(row['val_ssim_smooth'])})  val_epe {_fmt(row['val_epe_px'])}  "
               f"test_ssim {_fmt(row['test_ssim'])}  {stats.pairs_per_s:.1f} pairs/s", file=sys.stderr)


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.4f}"


def _summary(run: Run, rows: list[dict]) -> dict:
    """The manifest's entries beside the declaration: what ran, and the untrained / best / final figures."""
    cfg = run.cfg
    trained = [r for r in rows if r["epoch"] > 0]
    with_val = [r for r in trained if r.get("val_ssim_smooth") is not None]
    best = max(with_val, key=lambda r: r["val_ssim_smooth"]) if with_val else trained[-1]
    untrained = rows[0] if rows[0]["epoch"] == 0 else {}
    return {
        "dataset_dir": str(run.dataset_dir.resolve()), "precision": run.precision, "device": run.device.type,
        "config": cfg.name, "arch": cfg.model.arch, "width": cfg.model.width, "epochs": cfg.epochs,
        "untrained_val_ssim": untrained.get("val_ssim"), "untrained_test_ssim": untrained.get("test_ssim"),
        "best_epoch": best["epoch"], "best_val_ssim": best.get("val_ssim"),
        "best_val_ssim_smooth": best.get("val_ssim_smooth"), "best_test_ssim": best.get("test_ssim"),
        "best_val_epe_px": best.get("val_epe_px"), "best_test_epe_px": best.get("test_epe_px"),
        "final_val_ssim": trained[-1].get("val_ssim"), "final_test_ssim": trained[-1].get("test_ssim"),
        "final_val_disp_std_px": trained[-1].get("val_disp_std_px"),
        "final_test_disp_std_px": trained[-1].get("test_disp_std_px"),
        "collapsed": collapse_message(rows) is not None,
        "train_seconds": sum(r["seconds"] for r in trained),
    }


# ------------------------------------------------------------------------------------------------
# outputs


def write_metrics_csv(path: Path, rows: list[dict], proxy: bool = False) -> None:
    """``metrics.csv``: ``METRIC_FIELDS``, with the proxy term after the loss terms where the run has one."""
    fields = (*METRIC_FIELDS[:1 + len(LOSS_TERMS)], "proxy", *METRIC_FIELDS[1 + len(LOSS_TERMS):]) if proxy \
        else METRIC_FIELDS
    cache.write_csv_atomic(path, rows, fields)


def plot_curves(path: Path, rows: list[dict], title: str = "") -> None:
    # lazy: matplotlib takes about a second to import; loaded only when a figure is drawn
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    trained = [r for r in rows if r["epoch"] > 0]
    a1c = None
    for i, term in enumerate(LOSS_TERMS):
        ys = [r[term] for r in trained]
        if ys and (term == "loss" or any(abs(y) > 0 for y in ys)):
            ax = a1
            if term == "l_c":  # pixels, not the photometric terms' intensity units: its own axis
                ax = a1c = a1.twinx()
                ax.set_ylabel("l_c (px)")
            ax.plot([r["epoch"] for r in trained], ys, marker="o", label=term, color=f"C{i}")
    a1.set_xlabel("epoch")
    a1.set_ylabel("training loss (epoch mean)")
    handles = [h for ax in (a1, a1c) if ax is not None for h in ax.get_legend_handles_labels()[0]]
    if handles:
        a1.legend(handles=handles)
    a1.grid(alpha=0.3)
    for key in ("val_ssim", "val_ssim_smooth", "test_ssim"):
        pts = [(r["epoch"], r[key]) for r in rows if r.get(key) is not None]
        if pts:
            a2.plot(*zip(*pts, strict=True), marker="o", label=key)
    a2.set_xlabel("epoch (0 = untrained)")
    a2.set_ylabel("mean SSIM of reconstructions")
    a2.legend()
    a2.grid(alpha=0.3)
    from matplotlib.ticker import MaxNLocator

    for ax in (a1, a2):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)
