"""Monodepth-style augmentation of stereo batches, done on the device, in batch.

Random parameters are a pure function of ``(seed, epoch, sample index)`` (not of a global RNG stream):
the same pair gets the same augmentation in epoch e whatever the batch it lands in, the number of
DataLoader workers, the number of DDP ranks, or whether the run was resumed.

* flip (probability ``p_flip``): both views mirrored horizontally AND swapped, i.e.
  ``left' = fliplr(right)``, ``right' = fliplr(left)``. A left pixel (x, y) with disparity d is seen in the
  right view at (x - d, y); after mirroring (width W) the right view's pixel W-1-(x-d) sees the left
  view's W-1-x, which lies d pixels to its RIGHT, so the mirrored right view is a valid new left view
  with the same positive disparity (and the mirrored left a valid new right view).
* colour (probability ``p_colour``): ``clip(x ** gamma * brightness * colour[c], 0, 1)`` with the SAME
  gamma, brightness and per-channel colour factors for both views of a pair (Godard et al. 2017).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pipeline.config import AugmentConfig


@dataclass
class AugmentParams:
    """Per-pair parameters, all on the CPU: flip (B,) bool, colour (B,) bool, gamma (B,),
    brightness (B,), colour_factors (B, 3)."""

    flip: torch.Tensor
    colour: torch.Tensor
    gamma: torch.Tensor
    brightness: torch.Tensor
    colour_factors: torch.Tensor


def sample_params(indices, epoch: int, seed: int, cfg: AugmentConfig) -> AugmentParams:
    """Parameters for the pairs with dataset ``indices`` (B,) in ``epoch``."""
    idx = [int(i) for i in indices]
    u = np.empty((len(idx), 7), dtype=np.float64)
    for k, i in enumerate(idx):
        u[k] = np.random.default_rng((seed, epoch, i)).random(7)

    def span(col, lo_hi):
        lo, hi = lo_hi
        return lo + (hi - lo) * col

    return AugmentParams(
        flip=torch.from_numpy(cfg.flip & (u[:, 0] < cfg.p_flip)),
        colour=torch.from_numpy(cfg.colour & (u[:, 1] < cfg.p_colour)),
        gamma=torch.from_numpy(span(u[:, 2], cfg.gamma)).float(),
        brightness=torch.from_numpy(span(u[:, 3], cfg.brightness)).float(),
        colour_factors=torch.from_numpy(span(u[:, 4:7], cfg.colour_range)).float(),
    )


def flip_swap(left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror both views and swap them: ``(fliplr(right), fliplr(left))``. (B, 3, H, W) each."""
    return right.flip(-1), left.flip(-1)


def apply(left: torch.Tensor, right: torch.Tensor, p: AugmentParams) -> tuple[torch.Tensor, torch.Tensor]:
    """Augment a float batch ``left, right``: (B, 3, H, W) in [0, 1], any device. Returns new tensors."""
    if left.shape != right.shape or left.dim() != 4:
        raise ValueError(f"expected two (B, 3, H, W) batches, got {tuple(left.shape)} and {tuple(right.shape)}")
    b = left.shape[0]
    dev = left.device
    if bool(p.flip.any()):
        m = p.flip.to(dev, non_blocking=True).view(b, 1, 1, 1)
        fl, fr = flip_swap(left, right)
        left, right = torch.where(m, fl, left), torch.where(m, fr, right)
    if bool(p.colour.any()):
        m = p.colour.to(dev, non_blocking=True).view(b, 1, 1, 1)
        g = p.gamma.to(dev, non_blocking=True).view(b, 1, 1, 1)
        f = (p.brightness.view(b, 1) * p.colour_factors).to(dev, non_blocking=True).view(b, 3, 1, 1)

        def col(x):
            return (x.clamp_min(0) ** g * f).clamp(0, 1)

        left, right = torch.where(m, col(left), left), torch.where(m, col(right), right)
    return left, right


def augment_batch(left, right, indices, epoch: int, seed: int, cfg: AugmentConfig):
    """``apply(left, right, sample_params(indices, epoch, seed, cfg))`` (a no-op when both are off)."""
    if not (cfg.flip or cfg.colour):
        return left, right
    return apply(left, right, sample_params(indices, epoch, seed, cfg))
