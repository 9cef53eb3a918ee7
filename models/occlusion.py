"""Left-right consistency check and background fill of disparity maps (pure functions, batched, any device).

The one implementation of the post-processing every Table 2 method gets: the classical matchers
(``pipeline.baselines``) and, by default, the networks (``fill_occlusions``; infer and eval).

Conventions as in ``models.warp``: disparities positive, in pixels; a left pixel x is seen in the right view at
``x - D_l(x)``, a right pixel x in the left view at ``x + D_r(x)``. Maps are ``(B, 1, H, W)`` (or ``(H, W)``:
any leading dimensions are allowed, the last two are rows and columns).

- ``lr_check``: a left pixel x lands on the right pixel ``round(x - D_l)``, which must be valid, inside the
  image, and have ``|D_r - D_l| <= tol``; likewise a right pixel x lands on the left pixel ``round(x + D_r)``.
  Pixels that fail are occluded in the other view (or mismatched).
- ``fill_background``: every invalid pixel takes the farther (smaller-disparity) of the two nearest valid
  values on its row, ``min(left neighbour, right neighbour)``, or the only one there is (an occluded pixel
  belongs to the surface behind the occluder; Hirschmueller 2008). Rows without a valid pixel are then filled
  the same way along their column; a map with no valid pixel at all becomes 0.
- ``right_from_left``: the right view's map made from the left one (each left pixel handed to the right pixel it
  lands on, the nearer surface winning, the rest from the background).

Why the networks get it too: a network outputs some disparity at every pixel, but where a pixel is occluded
in the other view the photometric loss has no true match and pulls the map to a wrong one; the check finds
those pixels (they disagree with the other view's map) and the fill gives them the background's disparity.
The reconstruction SSIM of a filled map is a little lower (the true disparity of an occluded pixel points at
the occluder in the other view), the disparity error lower; ``docs/experiments.md`` has the measurement.
"""
from __future__ import annotations

import torch

#: pixels; the tolerance of ``lr_check`` used everywhere (matchers and networks alike).
LR_TOLERANCE = 1.0


def _landing(disp: torch.Tensor, sign: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Column ``round(x + sign * disp)`` of every pixel, clamped into the row, and whether it was inside (a NaN
    disparity lands nowhere)."""
    w = disp.shape[-1]
    x = (torch.arange(w, device=disp.device, dtype=disp.dtype) + sign * disp).round_().nan_to_num_(nan=-1.0)
    inside = (x >= 0) & (x <= w - 1)
    return x.clamp_(0, w - 1).long(), inside


def _check_maps(name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor) -> None:
    if a.ndim < 2 or a.shape != b.shape:
        raise ValueError(f"{name_a} and {name_b} must be maps (..., H, W) of one shape, got {tuple(a.shape)} "
                         f"and {tuple(b.shape)}")


def lr_check(disp_left: torch.Tensor, disp_right: torch.Tensor, valid_left: torch.Tensor | None = None,
             valid_right: torch.Tensor | None = None, tol: float = LR_TOLERANCE
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """The pixels of each map that the other view's map confirms (module docstring).

    Args:
        disp_left, disp_right: (..., H, W) float disparities in pixels (a NaN pixel is never valid).
        valid_left, valid_right: (..., H, W) bool, the pixels each map estimated at all (None: every pixel).
        tol: largest accepted ``|D_r - D_l|`` in pixels.
    Returns:
        ``(valid_left, valid_right)``: (..., H, W) bool.
    """
    _check_maps("disp_left", disp_left, "disp_right", disp_right)
    if not tol >= 0:
        raise ValueError(f"tol must be >= 0, got {tol}")
    ones = torch.ones(disp_left.shape, dtype=torch.bool, device=disp_left.device)
    v_l = ones if valid_left is None else valid_left.to(torch.bool)
    v_r = ones if valid_right is None else valid_right.to(torch.bool)
    _check_maps("valid_left", v_l, "disp_left", disp_left)
    _check_maps("valid_right", v_r, "disp_right", disp_right)

    def check(d_src, v_src, d_dst, v_dst, sign):
        x, inside = _landing(d_src, sign)
        ok_dst = torch.gather(v_dst, -1, x)
        d_at = torch.gather(d_dst, -1, x)
        return v_src & inside & ok_dst & ((d_at - d_src).abs() <= tol)

    return check(disp_left, v_l, disp_right, v_r, -1), check(disp_right, v_r, disp_left, v_l, +1)


def _fill_rows(disp: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Along the last axis: invalid -> min(nearest valid on the left, nearest valid on the right); inf if none."""
    w = disp.shape[-1]
    cols = torch.arange(w, device=disp.device).expand(disp.shape)
    left_idx = torch.where(valid, cols, -1).cummax(-1).values
    right_idx = torch.where(valid, cols, w).flip(-1).cummin(-1).values.flip(-1)
    inf = torch.full_like(disp, float("inf"))
    left_val = torch.where(left_idx >= 0, torch.gather(disp, -1, left_idx.clamp(0, w - 1)), inf)
    right_val = torch.where(right_idx < w, torch.gather(disp, -1, right_idx.clamp(0, w - 1)), inf)
    return torch.where(valid, disp, torch.minimum(left_val, right_val))


def fill_background(disp: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Fill every invalid (or non-finite) pixel from the background side (module docstring).

    disp: (..., H, W) float; valid: (..., H, W) bool -> (..., H, W) of disp's dtype, all finite."""
    _check_maps("disp", disp, "valid", valid)
    v = valid.to(torch.bool) & torch.isfinite(disp)
    out = _fill_rows(torch.where(v, disp, torch.zeros_like(disp)), v)
    done = torch.isfinite(out)
    if not bool(done.all()):
        t = _fill_rows(torch.where(done, out, torch.zeros_like(out)).transpose(-1, -2), done.transpose(-1, -2))
        out = t.transpose(-1, -2)
        out = torch.where(torch.isfinite(out), out, torch.zeros_like(out))
    return out.contiguous()


def right_from_left(disp_left: torch.Tensor) -> torch.Tensor:
    """The right view's map made from the left one: every left pixel x lands on the right pixel
    ``round(x - D_l(x))`` (``_landing``) and hands it its disparity, the largest where several land on one pixel
    (the nearer surface hides the farther); right pixels nothing lands on (seen by the right camera only) take the
    background's disparity (``fill_background``). (B, 1, H, W) -> (B, 1, H, W) float32 px (float64 stays)."""
    if disp_left.ndim != 4 or disp_left.shape[1] != 1:
        raise ValueError(f"disp_left must be (B, 1, H, W), got {tuple(disp_left.shape)}")
    d = disp_left.to(torch.promote_types(disp_left.dtype, torch.float32)).clamp_min(0.0)
    x, inside = _landing(d, -1)
    landed = torch.where(inside, d, torch.full_like(d, -1.0))
    out = torch.full_like(d, -1.0).scatter_reduce(-1, x, landed, reduce="amax")
    return fill_background(out, out >= 0)


def check_and_fill(disp_left: torch.Tensor, disp_right: torch.Tensor, tol: float = LR_TOLERANCE
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``lr_check`` then ``fill_background`` of both maps, keeping the check's masks.

    disp_left, disp_right: (..., H, W) float pixels -> ``(filled_left, filled_right, valid_left, valid_right)``,
    the maps' shapes (masks bool)."""
    v_l, v_r = lr_check(disp_left, disp_right, tol=tol)
    return fill_background(disp_left, v_l), fill_background(disp_right, v_r), v_l, v_r


def fill_occlusions(disp_left: torch.Tensor, disp_right: torch.Tensor, tol: float = LR_TOLERANCE
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """``lr_check`` then ``fill_background`` of both maps: a dense network's post-processing.

    disp_left, disp_right: (B, 1, H, W) (or any (..., H, W)) float pixels -> the filled maps, same shapes."""
    return check_and_fill(disp_left, disp_right, tol)[:2]


__all__ = ["LR_TOLERANCE", "lr_check", "fill_background", "right_from_left", "check_and_fill", "fill_occlusions"]
