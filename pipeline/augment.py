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
* shift (probability ``p_shift``, ``shift_disparity``): the right view moved left by a random whole number of
  pixels s (``right'(x) = right(x + s)``, the border column repeated), so every disparity of the pair grows by s:
  a left pixel x seen at x - d in the right view is seen at x - d - s in the shifted one.
* zoom (probability ``p_zoom``, ``zoom``): both views cropped to the same random window of 1/s of their size and
  resized back (bilinear), s in ``zoom_range``: every disparity grows by s (a left pixel x seen at x - d is, in
  the zoomed pair, at s (x - x0) seen at s (x - x0) - s d) and the texture grows coarser.
* views (probability ``p_views``, ``jitter_views``): each view its OWN gain, gamma, colour balance, vignette,
  noise and blur, as the two cameras of a stereo endoscope differ. Applied to the network's input only: the
  losses compare the pair as it was, so the network learns to match views that do not look alike.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from models.warp import warp_horizontal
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


def _gaussian_blur(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur of (B, C, H, W) with a per-image sigma (B,) px (sigma 0: unchanged); 5-tap."""
    b = x.shape[0]
    t = torch.arange(-2, 3, device=x.device, dtype=x.dtype).view(1, 5)
    s = sigma.to(x.device, x.dtype).clamp_min(1e-3).view(b, 1)
    k = torch.exp(-0.5 * (t / s) ** 2)
    k = k / k.sum(dim=1, keepdim=True)  # (B, 5)
    c = x.shape[1]
    xp = torch.nn.functional.pad(x, (2, 2, 2, 2), mode="replicate")
    w = k.repeat_interleave(c, dim=0)  # (B*C, 5)
    xp = xp.reshape(1, b * c, *xp.shape[-2:])
    y = torch.nn.functional.conv2d(xp, w.view(b * c, 1, 1, 5), groups=b * c)
    y = torch.nn.functional.conv2d(y, w.view(b * c, 1, 5, 1), groups=b * c)
    return y.view_as(x)


def jitter_views(left: torch.Tensor, right: torch.Tensor, indices, epoch: int, seed: int, cfg: AugmentConfig
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The network's input for a batch: each view of each pair (with probability ``p_views``) its own gain,
    gamma, colour balance, vignette, noise and blur (``AugmentConfig``); parameters a pure function of
    ``(seed, epoch, index)`` as ``sample_params``'. (B, 3, H, W) float in [0, 1] each -> new tensors in [0, 1];
    the inputs as they are when ``cfg.views`` is off."""
    if not cfg.views:
        return left, right
    if left.shape != right.shape or left.dim() != 4:
        raise ValueError(f"expected two (B, 3, H, W) batches, got {tuple(left.shape)} and {tuple(right.shape)}")
    b, _, h, w = left.shape
    dev, dt = left.device, left.dtype
    idx = [int(i) for i in indices]
    u = np.stack([np.random.default_rng((seed, epoch, i, 1)).random(2 * 8 + 1) for i in idx])  # (B, 17)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, h, device=dev, dtype=dt),
                            torch.linspace(-1, 1, w, device=dev, dtype=dt), indexing="ij")
    r2 = ((xx**2 + yy**2) / 2).view(1, 1, h, w)  # 0 at the centre, 1 at the corners
    on = torch.from_numpy(u[:, 0] < cfg.p_views).to(dev).view(b, 1, 1, 1)

    def span(col, lo_hi):
        lo, hi = lo_hi
        return torch.from_numpy(lo + (hi - lo) * col).to(dev, dt)

    out = []
    for v, x in enumerate((left, right)):
        c = u[:, 1 + 8 * v: 9 + 8 * v]
        gain = span(c[:, 0], cfg.view_gain).view(b, 1, 1, 1)
        gamma = span(c[:, 1], cfg.view_gamma).view(b, 1, 1, 1)
        colour = span(c[:, 2:5], cfg.view_colour).view(b, 3, 1, 1)
        vign = 1 - span(c[:, 5], (0.0, cfg.vignette)).view(b, 1, 1, 1) * r2
        y = (x.clamp_min(0) ** gamma) * gain * colour * vign
        sigma_blur = span(c[:, 6], (0.0, cfg.blur))
        if cfg.blur > 0:
            y = _gaussian_blur(y, sigma_blur)
        sigma_noise = span(c[:, 7], (0.0, cfg.noise)).view(b, 1, 1, 1)
        noise = torch.stack([torch.randn(x.shape[1:], dtype=dt, generator=torch.Generator().manual_seed(
            seed * 1_000_003 + epoch * 7919 + i * 2 + v)) for i in idx])
        y = y + sigma_noise * noise.to(dev)
        out.append(torch.where(on, y.clamp(0, 1), x))
    return out[0], out[1]


def shift_disparity(left: torch.Tensor, right: torch.Tensor, indices, epoch: int, seed: int, cfg: AugmentConfig
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(left, right')`` with ``right'(x) = right(x + s)`` (border column repeated) for a per-pair whole
    number ``s`` in ``[0, shift_range * W]`` (probability ``p_shift``, else 0), a pure function of ``(seed, epoch,
    index)``: every disparity grows by ``s``. (B, 3, H, W) each; the inputs as they are when ``cfg.shift`` is
    off."""
    if not cfg.shift:
        return left, right
    b, _, h, w = right.shape
    s = shifts(indices, epoch, seed, cfg, w)
    if not s.any():
        return left, right
    disp = torch.from_numpy(s).to(right.device, right.dtype).view(b, 1, 1, 1).expand(b, 1, h, w)
    return left, warp_horizontal(right, disp, +1)


def zoom(left: torch.Tensor, right: torch.Tensor, indices, epoch: int, seed: int, cfg: AugmentConfig
         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Both views of each pair (probability ``p_zoom``) cropped to one window ``(W / s, H / s)`` at a random
    origin and resized back to ``(W, H)`` bilinearly, s uniform in ``zoom_range``, a pure function of ``(seed,
    epoch, index)``: every disparity grows by s. (B, 3, H, W) each; the inputs as they are when ``cfg.zoom`` is
    off."""
    if not cfg.zoom:
        return left, right
    s, ox, oy = zooms(indices, epoch, seed, cfg)
    if not (s > 1).any():
        return left, right
    b = left.shape[0]
    theta = torch.zeros(b, 2, 3, dtype=torch.float64)
    theta[:, 0, 0] = torch.from_numpy(1 / s)
    theta[:, 1, 1] = torch.from_numpy(1 / s)
    theta[:, 0, 2] = torch.from_numpy(ox * (1 - 1 / s))  # the window's centre in [-1, 1] coordinates
    theta[:, 1, 2] = torch.from_numpy(oy * (1 - 1 / s))
    theta = theta.to(left.device, left.dtype)
    grid = torch.nn.functional.affine_grid(theta, list(left.shape), align_corners=False)

    def sample(x):
        return torch.nn.functional.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)

    return sample(left), sample(right)


def zooms(indices, epoch: int, seed: int, cfg: AugmentConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``zoom``'s per-pair factors s (B,) (1 where not zoomed) and window centres ``ox, oy`` (B,) in [-1, 1]
    (the window's centre at ``o * (1 - 1 / s)`` in grid coordinates, so it stays inside the image)."""
    u = np.stack([np.random.default_rng((seed, epoch, int(i), 3)).random(4) for i in indices])  # (B, 4)
    lo, hi = cfg.zoom_range
    s = np.where(u[:, 0] < cfg.p_zoom, lo + (hi - lo) * u[:, 1], 1.0)
    return s, 2 * u[:, 2] - 1, 2 * u[:, 3] - 1


def shifts(indices, epoch: int, seed: int, cfg: AugmentConfig, width: int) -> np.ndarray:
    """``shift_disparity``'s per-pair shifts (B,) float64 px for images ``width`` px wide (0 where not shifted)."""
    u = np.stack([np.random.default_rng((seed, epoch, int(i), 2)).random(2) for i in indices])  # (B, 2)
    return np.where(u[:, 0] < cfg.p_shift, np.floor(u[:, 1] * (cfg.shift_range * width + 1)), 0.0)


def augment_labels(labels: torch.Tensor, indices, epoch: int, seed: int, cfg: AugmentConfig) -> torch.Tensor:
    """Disparity labels (B, 2, H, W) px of the stored pairs (channel 0 the left view's, 1 the right view's; NaN
    = no label) as they are for the pairs ``augment_batch`` and then ``shift_disparity`` make of them: a
    flipped pair's left labels are its right labels mirrored and the other way round; a shift by ``s`` adds
    ``s`` to both views' labels and moves the right view's labels as ``shift_disparity`` moves the right image
    (whole pixels), NaN where the repeated border column stands and where a left label's match leaves the
    view. Colour and the views' jitter leave the labels as they are."""
    if labels.ndim != 4 or labels.shape[1] != 2:
        raise ValueError(f"labels must be (B, 2, H, W), got {tuple(labels.shape)}")
    b, _, h, w = labels.shape
    if cfg.flip:
        m = sample_params(indices, epoch, seed, cfg).flip.to(labels.device).view(b, 1, 1, 1)
        labels = torch.where(m, labels.flip(1).flip(-1), labels)
    if cfg.shift:
        s = shifts(indices, epoch, seed, cfg, w).astype(np.int64)
        cols = torch.arange(w).view(1, w) + torch.from_numpy(s).view(b, 1)  # right'(x) = right(x + s)
        beyond = (cols > w - 1).to(labels.device).view(b, 1, w).expand(b, h, w)
        cols = cols.clamp(max=w - 1).to(labels.device).view(b, 1, w).expand(b, h, w)
        right = torch.gather(labels[:, 1], 2, cols).masked_fill(beyond, float("nan"))
        add = torch.from_numpy(s).to(labels.device, labels.dtype).view(b, 1, 1, 1)
        labels = torch.cat([labels[:, :1], right[:, None]], dim=1) + add
        x = torch.arange(w, device=labels.device, dtype=labels.dtype).view(1, 1, 1, w)
        out = torch.zeros_like(labels, dtype=torch.bool)
        out[:, :1] = x - labels[:, :1] < 0  # the left pixel's match left of the shifted right view
        labels = labels.masked_fill(out, float("nan"))
    return labels
