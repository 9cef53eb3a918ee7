"""Evaluation SSIM (Wang et al. 2004), batched in torch, matching scikit-image.

``ssim(x, y)`` equals ``skimage.metrics.structural_similarity(x, y, gaussian_weights=True, sigma=1.5,
use_sample_covariance=False, data_range=1, channel_axis=0)`` per image: Gaussian window sigma 1.5 truncated at
3.5 sigma (11x11, normalised to sum 1), K1 = 0.01, K2 = 0.03, population (biased) covariances, one SSIM map per
channel, ``(win - 1) // 2 = 5`` pixels cropped from every border before averaging (so padding never matters:
the map is computed with "valid" filtering only), then the mean over channels and pixels.

This is the metric of the paper's Table 2. The training-loss SSIM (3x3 box windows) lives in ``models.losses``.
Computation is in float32 at least (float64 stays float64) with autocast disabled.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

SIGMA = 1.5
TRUNCATE = 3.5
K1, K2 = 0.01, 0.03


def gaussian_window(sigma: float = SIGMA, truncate: float = TRUNCATE, dtype=torch.float64, device=None):
    """1-D normalised Gaussian of radius ``int(truncate * sigma + 0.5)`` (scipy's rule): (2r + 1,)."""
    r = int(truncate * sigma + 0.5)
    x = torch.arange(-r, r + 1, dtype=torch.float64)
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    return (g / g.sum()).to(dtype=dtype, device=device)


def ssim_map(
    x: torch.Tensor, y: torch.Tensor, data_range: float = 1.0, sigma: float = SIGMA, truncate: float = TRUNCATE
) -> torch.Tensor:
    """Per-channel SSIM map, border-cropped. x, y: (B, C, H, W) in [0, data_range] -> (B, C, H - 2r, W - 2r),
    r = (win - 1) // 2 (5 for sigma 1.5)."""
    if x.ndim != 4 or x.shape != y.shape:
        raise ValueError(f"x and y must be (B, C, H, W) of one shape, got {tuple(x.shape)} and {tuple(y.shape)}")
    win = 2 * int(truncate * sigma + 0.5) + 1
    if min(x.shape[-2:]) < win:
        raise ValueError(f"images must be at least {win}x{win} pixels for SSIM, got shape {tuple(x.shape)}")
    if not (x.is_floating_point() and y.is_floating_point()):
        raise ValueError(f"x and y must be floating point, got {x.dtype} and {y.dtype}")
    dtype = torch.float64 if torch.float64 in (x.dtype, y.dtype) else torch.float32
    with torch.autocast(device_type=x.device.type, enabled=False):
        x, y = x.to(dtype), y.to(dtype)
        c = x.shape[1]
        g = gaussian_window(sigma, truncate, dtype, x.device)
        # (B, 5C, H, W) built in channels_last memory (the cat writes NHWC; the permutes are views): the
        # depthwise convs below run several times faster on CPU in that layout (measured: SSIM 2x faster)
        xh, yh = x.permute(0, 2, 3, 1), y.permute(0, 2, 3, 1)
        stack = torch.cat([xh, yh, xh * xh, yh * yh, xh * yh], dim=-1).permute(0, 3, 1, 2)
        n = stack.shape[1]
        # separable "valid" Gaussian filtering: rows then columns, one group per channel (contiguous weights:
        # an expanded, stride-0 weight tensor takes a slower path)
        f = F.conv2d(stack, g.view(1, 1, 1, win).repeat(n, 1, 1, 1), groups=n)
        f = F.conv2d(f, g.view(1, 1, win, 1).repeat(n, 1, 1, 1), groups=n)  # (B, 5C, H - 2r, W - 2r)
        mu_x, mu_y, e_xx, e_yy, e_xy = f.split(c, dim=1)
        c1, c2 = (K1 * data_range) ** 2, (K2 * data_range) ** 2
        # cov = e_xy - mu_xy, var_x + var_y = e_xx + e_yy - mu_sq; in-place where a temporary is ours
        # (the same operations in the same order: values unchanged, ~10 % fewer passes over memory)
        mu_xy = mu_x * mu_y
        mu_sq = mu_x.square().add_(mu_y.square())
        num = (mu_xy * 2 + c1).mul_((e_xy - mu_xy).mul_(2).add_(c2))
        den = (mu_sq + c1).mul_((e_xx + e_yy).sub_(mu_sq).add_(c2))
        return num.div_(den)


def ssim(x: torch.Tensor, y: torch.Tensor, data_range: float = 1.0) -> torch.Tensor:
    """Mean SSIM per image: (B, C, H, W) x2 -> (B,). See the module docstring for the exact definition."""
    return ssim_map(x, y, data_range).mean(dim=(1, 2, 3))


__all__ = ["ssim", "ssim_map", "gaussian_window", "SIGMA", "TRUNCATE", "K1", "K2"]
