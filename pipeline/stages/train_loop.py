"""The training stage's loop, torchvision-references style: batches of pairs, one epoch, the per-epoch evaluation.

``train_one_epoch(model, loader, optimizer, loss_cfg, device, ...) -> EpochStats`` runs the optimiser steps
(also used by ``adapt``); ``evaluate(model, left, right, device, precision) -> EvalResult`` is the paper's
measure through ``models.scoring`` (network under the run's precision, warps and SSIM in float32), the same
path ``infer`` and ``eval`` take. The stage around them (cache entry, checkpoints, resume) is
``pipeline.stages.train``.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from models import losses
from models.scoring import predict_disparity, reconstruction_ssim
from models.stereo import TWO_MAPS, StereoOutput
from pipeline import augment as aug
from pipeline.config import TrainConfig
from pipeline.distributed import DistInfo, all_reduce_mean, make_sampler, unwrap
from pipeline.errors import SiamdepthError
from pipeline.io import shards
from pipeline.metrics import GTAccumulator

LOSS_TERMS = ("loss", "l_l", "l_r", "l_c", "smooth")
#: the terms averaged over an epoch's steps: the loss terms and the proxy-label term (0 without labels)
STEP_TERMS = (*LOSS_TERMS, "proxy")
#: below this mean spatial std of D_l (pixels) the disparity maps count as constant (a collapsed network).
COLLAPSE_STD_PX = 0.05


# ------------------------------------------------------------------------------------------------
# data


class IndexedPairs(Dataset):
    """``(index, left, right)`` items of a pair dataset (the index keys the augmentation); with ``labels``
    ((N, 2, H, W) px, NaN unlabelled: ``pipeline.proxy.proxy_labels`` of every pair) ``(index, left, right,
    labels[index])``, the labels a float32 tensor."""

    def __init__(self, base, labels: np.ndarray | None = None):
        self.base, self.labels = base, labels

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int):
        left, right = self.base[i]
        if self.labels is None:
            return i, left, right
        return i, left, right, torch.from_numpy(np.asarray(self.labels[i], np.float32))


def make_loader(dataset, cfg: TrainConfig, info: DistInfo, device: torch.device, labels: np.ndarray | None = None):
    """DataLoader of uint8 ``(idx, left, right)`` batches of ``batch_size // world_size`` pairs per rank (with
    ``labels``, also their proxy labels: ``IndexedPairs``), ordered by ``distributed.make_sampler`` seeded with
    ``cfg.seed`` (call ``sampler.set_epoch``)."""
    if cfg.batch_size % info.world_size:
        raise SiamdepthError(f"batch_size {cfg.batch_size} is not divisible by the {info.world_size} ranks")
    per_rank = cfg.batch_size // info.world_size
    ds = IndexedPairs(dataset, labels)
    if len(ds) < cfg.batch_size:
        raise SiamdepthError(f"the train split has {len(ds)} pairs, fewer than one batch ({cfg.batch_size})")
    sampler = make_sampler(ds, info, cfg.seed)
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


@dataclass
class EvalSet:
    """Frames scored every epoch: ``left``, ``right`` uint8 ``(N, 3, H, W)`` CPU tensors; ``gt_left`` float32
    ``(N, H, W)`` px (NaN = invalid) where the frames' recordings have ground truth, else None."""

    left: torch.Tensor
    right: torch.Tensor
    gt_left: torch.Tensor | None = None


def load_eval_sets(dataset_dir: Path, cfg: TrainConfig) -> tuple[EvalSet | None, EvalSet | None]:
    """The val pairs and the test slice as ``EvalSet`` (with ground truth where every recording of the set has
    it), or None where absent."""
    val = None
    try:
        ds = shards.PairDataset(dataset_dir, split="val")
        n = len(ds) if cfg.eval.val_max_pairs is None else min(len(ds), cfg.eval.val_max_pairs)
        if n:  # evenly spaced over the (sorted) val pairs: every validation recording, not a prefix
            rows = np.unique(np.linspace(0, len(ds) - 1, n).round().astype(np.int64))
            items = [ds[int(i)] for i in rows]
            val = EvalSet(torch.stack([a for a, _ in items]), torch.stack([b for _, b in items]),
                          shards.load_val_gt(dataset_dir, rows))
    except (FileNotFoundError, KeyError):
        val = None
    test = None
    try:
        kw = {"max_frames": cfg.eval.test_max_frames, "stride": cfg.eval.test_stride}
        left, right = shards.load_test_frames(dataset_dir, **kw)
        if len(left):
            gt = shards.load_test_gt(dataset_dir, **kw)
            test = EvalSet(left, right, None if gt is None else gt.disp_left)
    except (FileNotFoundError, KeyError):
        test = None
    return val, test


# ------------------------------------------------------------------------------------------------
# one epoch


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
    proxy: float = 0.0  # the proxy-label term (``models.losses.proxy_loss``), before its weight


def _terms_vector(terms, total: torch.Tensor, proxy: torch.Tensor) -> torch.Tensor:
    vals = [total.detach().float().reshape(())]
    for name in ("l_l", "l_r", "l_c", "smooth"):
        v = getattr(terms, name, None)
        vals.append(torch.zeros((), device=total.device) if v is None else v.detach().float().reshape(()))
    vals.append(proxy.detach().float().reshape(()))
    return torch.stack(vals)


@dataclass(frozen=True)
class StepSettings:
    """How each optimiser step of ``train_one_epoch`` runs, the same for every epoch of a run: the loss
    (``loss_cfg``, a ``LossConfig``; ``arch`` picks its form), the augmentation (``augment_cfg``, drawn from
    ``seed``), bf16 autocast (``amp``), at most ``max_steps`` steps per epoch, the DDP ``world_size``, the proxy
    term's weight and the gradient-norm clip (module doc of ``train_one_epoch``)."""

    loss_cfg: object
    arch: str
    augment_cfg: object
    seed: int
    amp: bool = False
    max_steps: int | None = None
    world_size: int = 1
    proxy_weight: float = 0.0
    clip_grad_norm: float | None = None


def train_one_epoch(model: nn.Module, loader, optimizer, device: torch.device, st: StepSettings, *, epoch: int,
                    progress: bool = True, desc: str = "", bar=None) -> EpochStats:
    """One pass over ``loader`` (at most ``st.max_steps`` steps), in the model's float dtype, the network under
    bf16 autocast when ``st.amp``, the losses in float32. ``epoch`` is 0-based (messages say ``epoch+1``). A
    non-finite loss raises SiamdepthError naming the epoch and step, BEFORE the optimiser step (the weights
    stay those of the last good step). ``proxy_weight > 0``: the loader's batches are ``(idx, left, right,
    proxy)`` with proxy labels of the stored pairs (``models.losses.proxy_loss``; (B, 2, H, W) px, NaN
    unlabelled), augmented as the pairs are (``augment.augment_labels``), and the total gains ``proxy_weight *
    proxy_loss``. ``clip_grad_norm``:
    the gradient's global norm clipped to it before each step (``torch.nn.utils.clip_grad_norm_``; None: not).
    ``bar``: a tqdm bar of the caller's (one over several calls, e.g. adapt's) that each step advances, instead
    of a bar of this epoch's own."""
    loss_cfg, arch, augment_cfg, seed, amp = st.loss_cfg, st.arch, st.augment_cfg, st.seed, st.amp
    max_steps, world_size, proxy_weight, clip_grad_norm = st.max_steps, st.world_size, st.proxy_weight, st.clip_grad_norm
    model.train()
    dtype = next(model.parameters()).dtype
    n_steps = len(loader) if max_steps is None else min(len(loader), max_steps)
    sums = torch.zeros(len(STEP_TERMS), dtype=torch.float64)
    lr = optimizer.param_groups[0]["lr"]
    pairs = 0
    t0 = time.perf_counter()
    own_bar = bar is None
    if own_bar:
        bar = tqdm(total=n_steps, desc=desc or f"epoch {epoch + 1}", disable=not progress, leave=False,
                   file=sys.stderr, dynamic_ncols=True)
    for step, batch in enumerate(loader):
        if step >= n_steps:
            break
        idx, left_u8, right_u8 = batch[:3]
        left, right = to_float(left_u8, device, dtype, amp), to_float(right_u8, device, dtype, amp)
        left, right = aug.augment_batch(left, right, idx, epoch, seed, augment_cfg)
        left, right = aug.zoom(left, right, idx, epoch, seed, augment_cfg)
        left, right = aug.shift_disparity(left, right, idx, epoch, seed, augment_cfg)
        net_left, net_right = aug.jitter_views(left, right, idx, epoch, seed, augment_cfg)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            out = model(net_left, net_right)
        out = StereoOutput(out.disp_left.to(dtype), None if out.disp_right is None else out.disp_right.to(dtype))
        terms = losses.stereo_loss(left, right, out, loss_cfg, arch)
        total, proxy = terms.total, terms.total.new_zeros(())
        if proxy_weight > 0:
            labels = aug.augment_labels(batch[3].to(device, non_blocking=True), idx, epoch, seed, augment_cfg)
            proxy = losses.proxy_loss(out.disp_left, out.disp_right if arch in TWO_MAPS else None, labels)
            total = total + proxy_weight * proxy
        vec = all_reduce_mean(_terms_vector(terms, total, proxy), world_size).cpu().double()
        if not torch.isfinite(vec).all():
            bad = [n for n, v in zip(STEP_TERMS, vec.tolist(), strict=True) if not math.isfinite(v)]
            raise SiamdepthError(f"non-finite loss ({', '.join(bad)} = {vec[STEP_TERMS.index(bad[0])].item()}) "
                                 f"at epoch {epoch + 1}, step {step + 1}; training stopped")
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        if clip_grad_norm is not None:
            nn.utils.clip_grad_norm_(model.parameters(), clip_grad_norm)
        optimizer.step()
        sums += vec
        pairs += left.shape[0] * world_size
        bar.update(1)
        bar.set_postfix(loss=f"{vec[0].item():.4f}")
    if own_bar:
        bar.close()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    seconds = time.perf_counter() - t0
    mean = (sums / max(n_steps, 1)).tolist()
    return EpochStats(epoch + 1, *mean[:len(LOSS_TERMS)], lr=lr, seconds=seconds,
                      pairs_per_s=pairs / max(seconds, 1e-9), steps=n_steps, proxy=mean[-1])


# ------------------------------------------------------------------------------------------------
# evaluation


@dataclass
class EvalResult:
    """ssim: mean SSIM of I_l vs I_l* and I_r vs I_r* over all pairs; disp_std_px: mean over the pairs of the
    spatial standard deviation of D_l in pixels (~0 means the network predicts one constant disparity);
    epe_px: pixel-pooled end-point error of D_l against ground truth (None without it)."""

    ssim: float
    disp_std_px: float
    epe_px: float | None = None


@torch.no_grad()
def evaluate(model: nn.Module, left: torch.Tensor, right: torch.Tensor, device: torch.device,
             precision: str = "fp32", batch_size: int = 32, gt_left: torch.Tensor | None = None) -> EvalResult:
    """SSIM of the reconstructions (pooled over both views and all pairs), the spatial spread of D_l and, with
    ``gt_left`` (float32 (N, H, W) px, NaN = invalid), the pixel-pooled EPE of D_l (``metrics.GTAccumulator``,
    as ``eval`` computes it). Both disparity maps from ``models.scoring.predict_disparity`` in eval mode under
    ``precision`` ("bf16" | "fp32"), SSIM by ``reconstruction_ssim``. left, right: uint8 (N, 3, H, W)."""
    net = unwrap(model)
    dtype = next(net.parameters()).dtype
    was_training = net.training
    net.eval()
    total, count, std_sum = 0.0, 0, 0.0
    acc = GTAccumulator()
    try:
        for i in range(0, len(left), batch_size):
            lf, rf = to_float(left[i:i + batch_size], device, dtype), to_float(right[i:i + batch_size], device, dtype)
            d_l, d_r = predict_disparity(net, lf, rf, precision)
            s_l, s_r = reconstruction_ssim(lf, rf, d_l, d_r)
            total += float(s_l.double().sum() + s_r.double().sum())
            count += s_l.numel() + s_r.numel()
            std_sum += float(d_l.double().flatten(1).std(dim=1).sum())
            if gt_left is not None:
                for d, g in zip(d_l[:, 0].float().cpu().numpy(), gt_left[i:i + batch_size].numpy(), strict=True):
                    acc.add(d, g)
    finally:
        net.train(was_training)
    epe = acc.totals().epe_px if gt_left is not None else None
    return EvalResult(total / max(count, 1), std_sum / max(len(left), 1), epe)


def evaluate_sets(model: nn.Module, val: EvalSet | None, test: EvalSet | None, device: torch.device,
                  precision: str, batch_size: int) -> dict:
    """metrics.csv's evaluation columns for the val pairs and the test slice (None where a set or its ground
    truth is absent)."""
    row = {}
    for name, s in (("val", val), ("test", test)):
        r = None if s is None else evaluate(model, s.left, s.right, device, precision, batch_size, s.gt_left)
        row[f"{name}_ssim"] = None if r is None else r.ssim
        row[f"{name}_disp_std_px"] = None if r is None else r.disp_std_px
        row[f"{name}_epe_px"] = None if r is None else r.epe_px
    return row


def smoothed_val_ssim(rows: list[dict], window: int) -> float | None:
    """Mean ``val_ssim`` of the last ``window`` trained epochs of ``rows`` (fewer at the start); None when the
    last row has no val SSIM. The value ``best.pt`` is chosen by."""
    trained = [r for r in rows if r["epoch"] > 0]
    if not trained or trained[-1].get("val_ssim") is None:
        return None
    vals = [r["val_ssim"] for r in trained[-window:] if r.get("val_ssim") is not None]
    return float(np.mean(vals))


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
