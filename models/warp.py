"""Differentiable horizontal warping (the spatial transformer of Ye et al.) for rectified stereo.

Convention (used everywhere in siamdepth)
-----------------------------------------
Disparity is **positive, in pixels** of the image it belongs to. A left pixel (x, y) with disparity D_l(x, y) is
seen in the right view at (x - D_l, y); a right pixel (x, y) with disparity D_r(x, y) is seen in the left view at
(x + D_r, y). Hence the reconstructions

    I_l*(x, y) = I_r(x - D_l(x, y), y)        ``reconstruct_left(right, disp_left)``  = warp_horizontal(.., -1)
    I_r*(x, y) = I_l(x + D_r(x, y), y)        ``reconstruct_right(left, disp_right)`` = warp_horizontal(.., +1)

Sampling is linear along x between the two neighbouring columns (pixel centres at integer coordinates
0 .. W-1), rows are never mixed; positions outside [0, W-1] are clamped to the border column, where the gradient
w.r.t. the disparity is zero. This is exactly ``F.grid_sample(mode="bilinear", padding_mode="border",
align_corners=True)`` with a purely horizontal grid, implemented with two ``gather`` calls instead: grid_sample's
[-1, 1] grid normalisation costs ~eps * size pixels of coordinate error (1e-5 px at 96 rows in float32, and a
matching leak from the neighbouring rows), whereas here integer disparities reproduce shifted images bit-exactly.
``out_of_view_mask`` says which pixels were sampled outside the source image.
"""
from __future__ import annotations

import torch


def _check(src: torch.Tensor, disp: torch.Tensor, sign: int) -> None:
    if sign not in (1, -1) or isinstance(sign, bool):
        raise ValueError(f"sign must be +1 or -1, got {sign!r}")
    if src.ndim != 4:
        raise ValueError(f"src must be (B, C, H, W), got shape {tuple(src.shape)}")
    b, _, h, w = src.shape
    if disp.ndim != 4 or disp.shape[1] != 1 or disp.shape[0] != b or disp.shape[-2:] != src.shape[-2:]:
        raise ValueError(
            f"disp must be (B, 1, H, W) = ({b}, 1, {h}, {w}) to match src, got shape {tuple(disp.shape)}"
        )
    if h < 2 or w < 2:
        raise ValueError(f"src must be at least 2x2 pixels, got shape {tuple(src.shape)}")
    if not (src.is_floating_point() and disp.is_floating_point()):
        raise ValueError(f"src and disp must be floating point, got {src.dtype} and {disp.dtype}")


def sample_x(disp: torch.Tensor, sign: int) -> torch.Tensor:
    """Source x coordinate ``x + sign * disp``: (B, 1, H, W) -> (B, H, W), in pixels (unclamped)."""
    w = disp.shape[-1]
    xs = torch.arange(w, device=disp.device, dtype=disp.dtype)
    return xs + sign * disp[:, 0]  # (B, H, W)


def warp_horizontal(src: torch.Tensor, disp: torch.Tensor, sign: int) -> torch.Tensor:
    """Sample ``src`` at ``(x + sign * disp(x, y), y)``, bilinearly.

    Args:
        src: (B, C, H, W) float image (or any per-pixel map, e.g. a disparity map).
        disp: (B, 1, H, W) float disparity in pixels.
        sign: +1 or -1 (``-1``: left from right, ``+1``: right from left; see the module docstring).
    Returns:
        (B, C, H, W) in the common float dtype of ``src`` and ``disp``.
    """
    _check(src, disp, sign)
    dtype = torch.promote_types(src.dtype, disp.dtype)
    src, disp = src.to(dtype), disp.to(dtype)
    b, c, h, w = src.shape
    x = sample_x(disp, sign).clamp(0, w - 1)  # (B, H, W) source column, border-clamped (zero grad outside)
    # left neighbour; max w - 2 so that x = W-1 puts weight 1 on x0 + 1. NaN disparities give valid indices
    # here and NaN outputs (via frac), so a diverging loss shows up as NaN rather than an indexing error.
    x0 = torch.nan_to_num(x.detach(), nan=0.0).floor().clamp(0, w - 2)
    frac = (x - x0).unsqueeze(1)  # (B, 1, H, W) in [0, 1]; carries the gradient w.r.t. disp
    i0 = x0.long().unsqueeze(1).expand(b, c, h, w)  # (B, C, H, W) view, no copy
    i1 = (x0 + 1).long().unsqueeze(1).expand(b, c, h, w)
    # (1 - f) * v0 + f * v1 (not v0 + f * (v1 - v0)): exact at f = 0 and f = 1
    return (1 - frac) * src.gather(-1, i0) + frac * src.gather(-1, i1)


def reconstruct_left(right: torch.Tensor, disp_left: torch.Tensor) -> torch.Tensor:
    """I_l*(x, y) = I_r(x - D_l(x, y), y). right: (B, C, H, W); disp_left: (B, 1, H, W) px -> (B, C, H, W)."""
    return warp_horizontal(right, disp_left, -1)


def reconstruct_right(left: torch.Tensor, disp_right: torch.Tensor) -> torch.Tensor:
    """I_r*(x, y) = I_l(x + D_r(x, y), y). left: (B, C, H, W); disp_right: (B, 1, H, W) px -> (B, C, H, W)."""
    return warp_horizontal(left, disp_right, +1)


def out_of_view_mask(disp: torch.Tensor, sign: int) -> torch.Tensor:
    """(B, 1, H, W) bool: True where ``x + sign * disp`` falls outside [0, W-1], i.e. where ``warp_horizontal``
    sampled the (replicated) border instead of the source image. ``sign=-1`` for D_l, ``+1`` for D_r."""
    if sign not in (1, -1) or isinstance(sign, bool):
        raise ValueError(f"sign must be +1 or -1, got {sign!r}")
    if disp.ndim != 4 or disp.shape[1] != 1:
        raise ValueError(f"disp must be (B, 1, H, W), got shape {tuple(disp.shape)}")
    x = sample_x(disp, sign).unsqueeze(1)  # (B, 1, H, W)
    return (x < 0) | (x > disp.shape[-1] - 1)


__all__ = ["warp_horizontal", "reconstruct_left", "reconstruct_right", "out_of_view_mask", "sample_x"]
