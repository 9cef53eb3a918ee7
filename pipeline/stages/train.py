"""Training stage: the Basic / Siamese autoencoder on dataset shards (torchvision-references style).

``main(cfg, dataset_dir, resume=False) -> Path`` trains and publishes a run folder, a cache entry
``cache_root()/train/<key>/`` with key = hash(dataset key, the full config (``TrainConfig.key_params``),
``VERSION``)::

    config.json    the TrainConfig (load it back with ``config.load_config(path)``)
    metrics.csv    one row per epoch: epoch, loss, l_l, l_r, l_c, smooth, lr, val_ssim, test_ssim,
                   val_disp_std_px, test_disp_std_px (mean spatial std of D_l: ~0 = a constant map),
                   seconds, pairs_per_s, eval_seconds. Row ``epoch = 0`` is the UNTRAINED network (evaluation only).
    loss.png       loss terms and SSIMs per epoch
    last.pt        checkpoint after the last epoch; best.pt: the epoch with the best val_ssim
    manifest.json  written last (key, dataset, untrained / best / final SSIMs, timings)

Work in progress lives in ``cache_root()/train/.work-<key>/`` (``last.pt`` written after every epoch);
the finished folder is renamed into place with ``manifest.json`` already inside, so a killed run never
looks finished, and ``resume=True`` continues it from its ``last.pt``. Data order (a seeded
``DistributedSampler``, also with one process) and augmentation (a function of seed, epoch and sample
index, see ``augment.py``) do not depend on any RNG stream, so a resumed run ends with the same weights
as an uninterrupted one (bitwise on CPU).

Evaluation = the paper's measure: mean SSIM (``models.ssim``) of I_l vs I_l* and I_r vs I_r*, pooled,
with both disparity maps from ``model.predict`` (Basic: D_r from the mirrored right image). ``val_ssim``
on the val shard (pairs of the training recordings held out of the train shards) picks ``best.pt``;
``test_ssim`` on a fixed slice of the held-out test recording is reported only.

Distributed: under ``torchrun --nproc_per_node=N`` (env ``WORLD_SIZE`` > 1) the same entry uses
DistributedDataParallel (gloo on CPU, nccl on CUDA) and a DistributedSampler; ``batch_size`` stays the
GLOBAL batch (each rank gets ``batch_size // N``). BatchNorm is synchronised across ranks (statistics of
the global batch; ``nn.SyncBatchNorm`` on CUDA, ``CPUSyncBatchNorm`` below on CPU), so N ranks compute
what one process with the same global batch computes (up to floating-point summation order). Rank 0
alone evaluates and writes; the others wait at barriers.

Device: CUDA if available, else CPU. ``cfg.precision`` "auto" (the default): bf16 autocast for the network
where the device has bf16 (CUDA; CPUs with AVX512-BF16/AMX, ``pipeline.precision``), with channels_last; the
losses stay float32. On CUDA also pinned memory and non-blocking copies of uint8 batches (converted to float
on the device). The run's manifest records the precision and device that ran; the cache key holds the
resolved precision.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.distributed import DistributedSampler
from tqdm import tqdm

from pipeline import augment as aug
from pipeline.checkpoint import load_checkpoint, save_checkpoint, set_rng_state
from pipeline.config import TrainConfig
from pipeline.errors import SiamdepthError, warn
from pipeline.io import cache
from pipeline.precision import pick_precision

STAGE = "train"
VERSION = 3
LOSS_TERMS = ("loss", "l_l", "l_r", "l_c", "smooth")
METRIC_FIELDS = ("epoch", *LOSS_TERMS, "lr", "val_ssim", "test_ssim", "val_disp_std_px", "test_disp_std_px",
                 "seconds", "pairs_per_s", "eval_seconds")
#: below this mean spatial std of D_l (pixels) the disparity maps count as constant (a collapsed network).
COLLAPSE_STD_PX = 0.05


# ------------------------------------------------------------------------------------------------
# paths


def train_root() -> Path:
    return cache.cache_root() / STAGE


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
    """``cfg.precision`` as it runs on ``device`` (default: the device ``main`` picks): "bf16" or "fp32"."""
    if device is None:
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return pick_precision(device, cfg.precision)


def run_key(cfg: TrainConfig, dataset_dir: str | Path, dtype: torch.dtype = torch.float32) -> str:
    """The run's cache key: every result-changing field, "auto" precision resolved for this machine (the
    same computation has one key; the same config on a machine without bf16 another). ``dtype`` (a test
    aid, see ``fit``) other than float32 never autocasts and is part of the key."""
    params = {**cfg.key_params(), "precision": resolved_precision(cfg) if dtype == torch.float32 else "fp32"}
    if dtype != torch.float32:
        params["dtype"] = str(dtype)
    return cache.stage_key(STAGE, VERSION, params, {"dataset": dataset_key(dataset_dir)})


def run_folder(cfg: TrainConfig, dataset_dir: str | Path, dtype: torch.dtype = torch.float32) -> Path:
    return train_root() / run_key(cfg, dataset_dir, dtype)


def work_folder(final: Path) -> Path:
    return final.parent / f".work-{final.name}"


def latest_run() -> Path | None:
    """The most recently finished run folder (by its manifest's time), or None."""
    root = train_root()
    if not root.is_dir():
        return None
    done = [p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and cache.is_done(p)]
    return max(done, key=lambda p: (p / cache.MANIFEST).stat().st_mtime_ns, default=None)


def latest_dataset() -> Path | None:
    """The newest finished dataset folder (the dataset stage's own helper when it has one)."""
    try:
        from pipeline.io import shards

        fn = getattr(shards, "latest_dataset", None)
        if fn is not None:
            return fn()
    except ImportError:
        pass
    root = cache.cache_root() / "dataset"
    if not root.is_dir():
        return None
    done = [p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and cache.is_done(p)]
    return max(done, key=lambda p: (p / cache.MANIFEST).stat().st_mtime_ns, default=None)


# ------------------------------------------------------------------------------------------------
# distributed plumbing


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed() -> tuple[DistInfo, bool]:
    """Join the torchrun process group if ``WORLD_SIZE`` > 1. Returns (info, whether we initialised it)."""
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0))), False
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo(), False
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
        dist.init_process_group("nccl", device_id=torch.device("cuda", local))
    else:
        dist.init_process_group("gloo")
    return DistInfo(rank, world, local), True


def pick_device(info: DistInfo) -> torch.device:
    if torch.cuda.is_available():
        return torch.device("cuda", info.local_rank if info.enabled else torch.cuda.current_device())
    return torch.device("cpu")


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def broadcast_object(obj, info: DistInfo):
    if not info.enabled:
        return obj
    box = [obj if info.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


class _AllReduceSum(torch.autograd.Function):
    """Differentiable all-reduce (sum): every rank's output depends on every rank's input, so the
    gradient is the all-reduced sum of the output gradients."""

    @staticmethod
    def forward(ctx, x):
        x = x.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(x)
        return x

    @staticmethod
    def backward(ctx, grad):
        return _AllReduceSum.apply(grad)


class CPUSyncBatchNorm(nn.BatchNorm2d):
    """BatchNorm2d whose training statistics are those of the GLOBAL batch across all ranks, for CPU
    (gloo) where ``nn.SyncBatchNorm`` is unsupported. Sums travel through a differentiable
    all-reduce, so gradients flow across ranks exactly as in one process.
    Two passes (mean, then centred sum of squares) for accuracy. Outside DDP training it is a plain
    BatchNorm2d (same state-dict keys)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        all_reduce = _AllReduceSum.apply
        if x.dtype in (torch.bfloat16, torch.float16):  # under autocast: statistics in float32, as BatchNorm2d
            x = x.float()
        c = x.shape[1]
        n_local = x.numel() // c
        s = all_reduce(torch.cat([x.sum(dim=(0, 2, 3)), x.new_tensor([float(n_local)])]))
        n = s[c].detach()
        mean = s[:c] / n
        xc = x - mean.view(1, c, 1, 1)
        var = all_reduce((xc * xc).sum(dim=(0, 2, 3))) / n
        y = xc * torch.rsqrt(var + self.eps).view(1, c, 1, 1)
        if self.affine:
            y = y * self.weight.view(1, c, 1, 1).to(y.dtype) + self.bias.view(1, c, 1, 1).to(y.dtype)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * (n / max(n - 1, 1)), alpha=m)
        return y


def convert_sync_bn(module: nn.Module, device: torch.device) -> nn.Module:
    """Replace every BatchNorm2d by a synchronised one (SyncBatchNorm on CUDA, CPUSyncBatchNorm on CPU)."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d) and not isinstance(child, CPUSyncBatchNorm):
            ref = child.running_mean if child.running_mean is not None else child.weight
            new = CPUSyncBatchNorm(child.num_features, child.eps, child.momentum, child.affine,
                                   child.track_running_stats, device=ref.device, dtype=ref.dtype)
            new.load_state_dict(child.state_dict())
            setattr(module, name, new)
        else:
            convert_sync_bn(child, device)
    return module


def wrap_model(model: nn.Module, cfg: TrainConfig, device: torch.device, info: DistInfo,
               channels_last: bool = False) -> nn.Module:
    """Move to ``device`` (channels_last on CUDA, and where asked: with bf16 on CPU) and wrap in DDP when
    distributed."""
    if info.enabled and cfg.sync_bn:
        model = convert_sync_bn(model, device)
    model = model.to(device)
    if device.type == "cuda" or channels_last:
        model = model.to(memory_format=torch.channels_last)
    if info.enabled:
        import inspect

        from torch.nn.parallel import DistributedDataParallel as DDP

        # with synchronised BN every rank holds the same BN statistics: no per-forward buffer broadcast
        sync = {("forward_sync_buffers" if "forward_sync_buffers" in inspect.signature(DDP).parameters
                 else "broadcast_buffers"): not cfg.sync_bn}
        model = DDP(model, device_ids=[device.index] if device.type == "cuda" else None, **sync)
    return model


def unwrap(model: nn.Module) -> nn.Module:
    return getattr(model, "module", model)


# ------------------------------------------------------------------------------------------------
# data


class IndexedPairs(Dataset):
    """``(index, left, right)`` items of a pair dataset (the index keys the augmentation)."""

    def __init__(self, base):
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int):
        left, right = self.base[i]
        return i, left, right


def make_loader(dataset, cfg: TrainConfig, info: DistInfo, device: torch.device):
    """DataLoader of uint8 ``(idx, left, right)`` batches of ``batch_size // world_size`` pairs per rank,
    ordered by a DistributedSampler seeded with ``cfg.seed`` (call ``sampler.set_epoch``)."""
    if cfg.batch_size % info.world_size:
        raise SiamdepthError(f"batch_size {cfg.batch_size} is not divisible by the {info.world_size} ranks")
    per_rank = cfg.batch_size // info.world_size
    ds = IndexedPairs(dataset)
    if len(ds) < cfg.batch_size:
        raise SiamdepthError(f"the train split has {len(ds)} pairs, fewer than one batch ({cfg.batch_size})")
    sampler = DistributedSampler(ds, num_replicas=info.world_size, rank=info.rank, shuffle=True,
                                 seed=cfg.seed, drop_last=True)
    loader = DataLoader(ds, batch_size=per_rank, sampler=sampler, drop_last=True,
                        num_workers=cfg.num_workers, pin_memory=device.type == "cuda",
                        persistent_workers=cfg.num_workers > 0,
                        prefetch_factor=4 if cfg.num_workers > 0 else None)
    return loader, sampler


def to_float(x: torch.Tensor, device: torch.device, dtype: torch.dtype = torch.float32,
             channels_last: bool = False) -> torch.Tensor:
    """uint8 (B, 3, H, W) -> float [0, 1] on ``device`` (copied as uint8; channels_last on CUDA and where
    asked)."""
    x = x.to(device, non_blocking=True).to(dtype).div_(255.0)
    if device.type == "cuda" or channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    return x


def load_eval_sets(dataset_dir: Path, cfg: TrainConfig):
    """(val_left, val_right), (test_left, test_right): uint8 (N, 3, H, W) CPU tensors, or None if absent."""
    from pipeline.io import shards

    val = None
    try:
        ds = shards.PairDataset(dataset_dir, split="val")
        n = len(ds) if cfg.eval.val_max_pairs is None else min(len(ds), cfg.eval.val_max_pairs)
        if n:  # evenly spaced over the (sorted) val pairs: every validation recording, not a prefix
            rows = np.unique(np.linspace(0, len(ds) - 1, n).round().astype(np.int64))
            items = [ds[int(i)] for i in rows]
            val = (torch.stack([a for a, _ in items]), torch.stack([b for _, b in items]))
    except (FileNotFoundError, KeyError):
        val = None
    test = None
    try:
        left, right = shards.load_test_frames(dataset_dir, max_frames=cfg.eval.test_max_frames,
                                              stride=cfg.eval.test_stride)
        if len(left):
            test = (left, right)
    except (FileNotFoundError, KeyError):
        test = None
    return val, test


# ------------------------------------------------------------------------------------------------
# one epoch, evaluation


@dataclass
class EpochStats:
    """Means over the epoch's steps (all ranks) of each loss term; lr used; wall time; pairs/s."""

    epoch: int
    loss: float
    l_l: float
    l_r: float
    l_c: float
    smooth: float
    lr: float
    seconds: float
    pairs_per_s: float
    steps: int


def _terms_vector(terms) -> torch.Tensor:
    vals = []
    for name in ("total", "l_l", "l_r", "l_c", "smooth"):
        v = getattr(terms, name, None)
        vals.append(torch.zeros((), device=terms.total.device) if v is None else v.detach().float().reshape(()))
    return torch.stack(vals)


def train_one_epoch(model: nn.Module, loader, optimizer, loss_cfg, device: torch.device, *, epoch: int,
                    arch: str, augment_cfg, seed: int, amp: bool = False, max_steps: int | None = None,
                    world_size: int = 1, progress: bool = True, desc: str = "",
                    on_batch: Callable | None = None, dtype: torch.dtype = torch.float32) -> EpochStats:
    """One pass over ``loader`` (at most ``max_steps`` steps). ``epoch`` is 0-based (messages say
    ``epoch+1``). A non-finite loss raises SiamdepthError naming the epoch and step, BEFORE the
    optimiser step (the weights stay those of the last good step)."""
    from models.losses import stereo_loss
    from models.stereo import StereoOutput

    model.train()
    n_steps = len(loader) if max_steps is None else min(len(loader), max_steps)
    sums = torch.zeros(5, dtype=torch.float64)
    lr = optimizer.param_groups[0]["lr"]
    pairs = 0
    t0 = time.perf_counter()
    bar = tqdm(total=n_steps, desc=desc or f"epoch {epoch + 1}", disable=not progress, leave=False,
               file=sys.stderr, dynamic_ncols=True)
    for step, (idx, left_u8, right_u8) in enumerate(loader):
        if step >= n_steps:
            break
        left, right = to_float(left_u8, device, dtype, amp), to_float(right_u8, device, dtype, amp)
        left, right = aug.augment_batch(left, right, idx, epoch, seed, augment_cfg)
        if on_batch is not None:  # test hook (e.g. inject a bad image)
            left, right = on_batch(epoch, step, left, right)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            out = model(left, right)
        out = StereoOutput(out.disp_left.to(dtype), None if out.disp_right is None else out.disp_right.to(dtype))
        terms = stereo_loss(left, right, out, loss_cfg, arch)
        vec = _terms_vector(terms)
        if world_size > 1:
            dist.all_reduce(vec)
            vec /= world_size
        vec = vec.cpu().double()
        if not torch.isfinite(vec).all():
            bad = [n for n, v in zip(LOSS_TERMS, vec.tolist(), strict=True) if not math.isfinite(v)]
            raise SiamdepthError(f"non-finite loss ({', '.join(bad)} = {vec[LOSS_TERMS.index(bad[0])].item()}) "
                                 f"at epoch {epoch + 1}, step {step + 1}; training stopped")
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        optimizer.step()
        sums += vec
        pairs += left.shape[0] * world_size
        bar.update(1)
        bar.set_postfix(loss=f"{vec[0].item():.4f}")
    bar.close()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    seconds = time.perf_counter() - t0
    steps = max(n_steps, 1)
    mean = (sums / steps).tolist()
    return EpochStats(epoch + 1, *mean, lr=lr, seconds=seconds, pairs_per_s=pairs / max(seconds, 1e-9),
                      steps=n_steps)


@dataclass
class EvalResult:
    """ssim: mean SSIM of I_l vs I_l* and I_r vs I_r* over all pairs; disp_std_px: mean over the pairs of the
    spatial standard deviation of D_l in pixels (~0 means the network predicts one constant disparity)."""

    ssim: float
    disp_std_px: float


@torch.no_grad()
def evaluate(model: nn.Module, left: torch.Tensor, right: torch.Tensor, device: torch.device,
             batch_size: int = 32, amp: bool = False) -> EvalResult:
    """SSIM of the reconstructions (pooled over both views and all pairs) and the spatial spread of D_l, with
    both disparity maps from ``model.predict`` in eval mode. left, right: uint8 (N, 3, H, W)."""
    from models.ssim import ssim
    from models.warp import reconstruct_left, reconstruct_right

    net = unwrap(model)
    dtype = next(net.parameters()).dtype
    was_training = net.training
    net.eval()
    total, count, std_sum = 0.0, 0, 0.0
    try:
        for i in range(0, len(left), batch_size):
            lf = to_float(left[i:i + batch_size], device, dtype, amp)
            rf = to_float(right[i:i + batch_size], device, dtype, amp)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                out = net.predict(lf, rf)
            dl, dr = out.disp_left.to(dtype), out.disp_right.to(dtype)
            s = torch.cat([ssim(lf, reconstruct_left(rf, dl)), ssim(rf, reconstruct_right(lf, dr))])
            total += float(s.double().sum())
            count += s.numel()
            std_sum += float(dl.double().flatten(1).std(dim=1).sum())
    finally:
        net.train(was_training)
    return EvalResult(total / max(count, 1), std_sum / max(len(left), 1))


def evaluate_sets(model: nn.Module, val, test, device: torch.device, batch_size: int, amp: bool) -> dict:
    """metrics.csv's evaluation columns for the val pairs and the test slice (None where a set is absent)."""
    row = {}
    for name, pair in (("val", val), ("test", test)):
        r = None if pair is None else evaluate(model, *pair, device, batch_size, amp)
        row[f"{name}_ssim"] = None if r is None else r.ssim
        row[f"{name}_disp_std_px"] = None if r is None else r.disp_std_px
    return row


def collapse_message(rows: list[dict]) -> str | None:
    """A warning when the last epoch's disparity maps are spatially constant (std below ``COLLAPSE_STD_PX`` on
    the val pairs, or the test slice without val), else None."""
    last = rows[-1]
    for name in ("val", "test"):
        std = last.get(f"{name}_disp_std_px")
        if std is not None:
            if std < COLLAPSE_STD_PX:
                return (f"the trained network predicts a spatially constant disparity (mean spatial std "
                        f"{std:.3f} px on the {name} pairs): its SSIM gain is a global shift, not depth structure")
            return None
    return None


# ------------------------------------------------------------------------------------------------
# outputs


def write_metrics_csv(path: Path, rows: list[dict]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=METRIC_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in METRIC_FIELDS})
    os.replace(tmp, path)


def plot_curves(path: Path, rows: list[dict], title: str = "") -> None:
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
    for key in ("val_ssim", "test_ssim"):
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
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------------------
# the stage


@dataclass
class FitResult:
    run_dir: Path          # the published run folder (or the work folder when stopped early)
    model: nn.Module       # the trained network (unwrapped), on its device
    finished: bool
    cached: bool


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def main(cfg: TrainConfig, dataset_dir: str | Path, resume: bool = False, *,
         stop_after_epoch: int | None = None, progress: bool = True) -> Path:
    """Train (or find already trained) and return the run folder. See the module docstring."""
    return fit(cfg, dataset_dir, resume, stop_after_epoch=stop_after_epoch, progress=progress).run_dir


def fit(cfg: TrainConfig, dataset_dir: str | Path, resume: bool = False, *, stop_after_epoch: int | None = None,
        progress: bool = True, on_batch: Callable | None = None, dtype: torch.dtype = torch.float32) -> FitResult:
    """``main`` returning the model too. ``stop_after_epoch=k`` stops (unpublished, resumable) after
    epoch k, as a kill would. Test aids: ``on_batch(epoch, step, left, right)`` may alter a batch;
    ``dtype=torch.float64`` compares runs without float32 rounding, which max-unpooling amplifies
    (a rounding-level change can move an argmax among ReLU ties, relocating an unpooled value)."""
    from models.stereo import StereoNet

    cfg = cfg.validate()
    dataset_dir = Path(dataset_dir)
    info, owns_group = setup_distributed()
    try:
        final = run_folder(cfg, dataset_dir, dtype)
        work = work_folder(final)
        lock = cache.file_lock(final.parent / f".{final.name}.lock") if info.is_main else _null()
        with lock:
            done = broadcast_object(cache.is_done(final), info)
            if done:
                if info.is_main:
                    print(f"already trained: {final}")
                return FitResult(final, None, True, True)
            return _fit_locked(cfg, dataset_dir, final, work, info, resume, stop_after_epoch, progress,
                               on_batch, StereoNet, dtype)
    finally:
        if owns_group:
            dist.destroy_process_group()


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def _fit_locked(cfg, dataset_dir, final, work, info, resume, stop_after_epoch, progress, on_batch, StereoNet,
                dtype):
    from pipeline.io import shards

    device = pick_device(info)
    # bf16 autocast for the network where the device has bf16 (cfg.precision "auto"), with channels_last;
    # the losses stay float32. Float64 runs (tests comparing trajectories) never autocast.
    precision = resolved_precision(cfg, device) if dtype == torch.float32 else "fp32"
    amp = precision == "bf16"
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    main_rank = info.is_main

    # data
    train_ds = shards.PairDataset(dataset_dir, split="train")
    ds_size = tuple(json.loads((dataset_dir / cache.MANIFEST).read_text()).get("size", cfg.size))
    if tuple(cfg.size) != ds_size:
        raise SiamdepthError(f"dataset pairs are {ds_size[0]}x{ds_size[1]} but the config says "
                             f"{cfg.size[0]}x{cfg.size[1]} (set size in the config)", dataset_dir / cache.MANIFEST)
    loader, sampler = make_loader(train_ds, cfg, info, device)
    val, test = load_eval_sets(dataset_dir, cfg) if main_rank else (None, None)

    # model, optimiser, schedule
    seed_everything(cfg.seed)
    net = StereoNet(cfg.model).to(dtype)
    ckpt = None
    last_pt = work / "last.pt"
    error = None
    if main_rank:  # rank 0 decides; every rank raises the same error (no rank left waiting)
        try:
            if last_pt.exists() and not resume:
                raise SiamdepthError("an unfinished run of this configuration is here; continue it with "
                                     "--resume (or delete the folder to start over)", work)
            if resume and last_pt.exists():
                ckpt = load_checkpoint(last_pt, "cpu")
            elif work.exists():
                shutil.rmtree(work)
            work.mkdir(parents=True, exist_ok=True)
        except SiamdepthError as e:
            error = str(e)
    ckpt, error = broadcast_object((ckpt, error), info)
    if error is not None:
        raise SiamdepthError(error)
    if ckpt is not None:
        net.load_state_dict(ckpt["model"])
    model = wrap_model(net, cfg, device, info, channels_last=amp)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.optim.lr_step, gamma=cfg.optim.lr_gamma)
    loss_cfg = cfg.loss

    rows: list[dict] = []
    start_epoch = 0
    best_val = -math.inf
    ck_config = cfg.to_dict()
    extra = {"version": VERSION, "key": final.name, "dataset_key": dataset_key(dataset_dir),
             "dataset_dir": str(dataset_dir.resolve()), "precision": precision, "device": device.type}
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        start_epoch = int(ckpt["epoch"])
        rows = list(ckpt.get("metrics", []))
        best_val = float(ckpt.get("best_val_ssim", -math.inf))
        set_rng_state(ckpt["rng"])
        if main_rank:
            print(f"resuming {work} after epoch {start_epoch}/{cfg.epochs}")
    elif main_rank:
        cache.write_json_atomic(work / "config.json", cfg.to_dict())
        t0 = time.perf_counter()
        rows.append({"epoch": 0, "lr": None, **dict.fromkeys(LOSS_TERMS),
                     **evaluate_sets(model, val, test, device, cfg.eval.batch_size, amp),
                     "seconds": 0.0, "pairs_per_s": None, "eval_seconds": time.perf_counter() - t0})
    del ckpt

    for epoch in range(start_epoch, cfg.epochs):
        sampler.set_epoch(epoch)
        try:
            stats = train_one_epoch(model, loader, optimizer, loss_cfg, device, epoch=epoch, arch=cfg.model.arch,
                                    augment_cfg=cfg.augment, seed=cfg.seed, amp=amp,
                                    max_steps=cfg.steps_per_epoch, world_size=info.world_size,
                                    progress=progress and main_rank, desc=f"epoch {epoch + 1}/{cfg.epochs}",
                                    on_batch=on_batch, dtype=dtype)
        except SiamdepthError as e:
            kept = (f"the last good checkpoint (epoch {epoch}) is kept: {last_pt}" if last_pt.exists()
                    else "no checkpoint was written yet")
            raise SiamdepthError(f"{e}; {kept}", work) from None
        scheduler.step()
        if main_rank:
            t0 = time.perf_counter()
            row = {k: v for k, v in dataclasses.asdict(stats).items() if k != "steps"}
            row.update(evaluate_sets(model, val, test, device, cfg.eval.batch_size, amp))
            row["eval_seconds"] = time.perf_counter() - t0
            val_ssim, test_ssim = row["val_ssim"], row["test_ssim"]
            rows.append(row)
            improved = val_ssim is not None and val_ssim > best_val
            if improved:
                best_val = val_ssim
            save_checkpoint(last_pt, model=model, optimizer=optimizer, scheduler=scheduler, epoch=epoch + 1,
                            config=ck_config, metrics=rows, best_val_ssim=best_val, **extra)
            if improved or (val is None and epoch + 1 == cfg.epochs):
                tmp = work / ".best.pt.tmp"
                shutil.copyfile(last_pt, tmp)
                os.replace(tmp, work / "best.pt")
            write_metrics_csv(work / "metrics.csv", rows)
            plot_curves(work / "loss.png", rows, title=f"{cfg.name}: {cfg.model.arch}, width {cfg.model.width}")
            msg = (f"epoch {epoch + 1}/{cfg.epochs}: loss {stats.loss:.4f}  val_ssim {_fmt(val_ssim)}  "
                   f"test_ssim {_fmt(test_ssim)}  {stats.pairs_per_s:.1f} pairs/s")
            tqdm.write(msg, file=sys.stderr)
        if stop_after_epoch is not None and epoch + 1 >= stop_after_epoch and epoch + 1 < cfg.epochs:
            barrier(info)
            if main_rank:
                print(f"stopped after epoch {epoch + 1}/{cfg.epochs}; continue with --resume: {work}")
            return FitResult(work, unwrap(model), False, False)

    barrier(info)
    if main_rank:
        _publish(final, work, rows, cfg, extra)
        msg = collapse_message(rows)
        if msg:
            warn(msg, final)
    barrier(info)
    return FitResult(final, unwrap(model), True, False)


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.4f}"


def _publish(final: Path, work: Path, rows: list[dict], cfg: TrainConfig, extra: dict) -> None:
    trained = [r for r in rows if r["epoch"] > 0]
    with_val = [r for r in trained if r.get("val_ssim") is not None]
    best = max(with_val, key=lambda r: r["val_ssim"]) if with_val else trained[-1]
    manifest = {
        "stage": STAGE, **extra, "config": cfg.name, "arch": cfg.model.arch, "width": cfg.model.width,
        "epochs": cfg.epochs, "untrained_val_ssim": rows[0].get("val_ssim") if rows[0]["epoch"] == 0 else None,
        "untrained_test_ssim": rows[0].get("test_ssim") if rows[0]["epoch"] == 0 else None,
        "best_epoch": best["epoch"], "best_val_ssim": best.get("val_ssim"), "best_test_ssim": best.get("test_ssim"),
        "final_val_ssim": trained[-1].get("val_ssim"), "final_test_ssim": trained[-1].get("test_ssim"),
        "final_val_disp_std_px": trained[-1].get("val_disp_std_px"),
        "final_test_disp_std_px": trained[-1].get("test_disp_std_px"),
        "collapsed": collapse_message(rows) is not None,
        "train_seconds": sum(r["seconds"] for r in trained),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    cache.write_json_atomic(work / cache.MANIFEST, manifest)
    if final.exists():  # an unfinished leftover without manifest
        shutil.rmtree(final)
    os.rename(work, final)
