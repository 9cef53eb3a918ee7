"""The one scoring path: network -> disparity -> reconstructions -> per-image SSIM (the paper's measure).

Training's per-epoch evaluation, ``infer`` and ``eval`` all call these functions, so one checkpoint on one set
of frames gives one mean SSIM everywhere. The precision rule, stated once:

- the network runs under ``precision``: ``"bf16"`` autocasts it (its bounded sigmoid output is float32),
  ``"fp32"`` runs it as it is (float64 models stay float64, for gradient checks);
- disparities, warps and SSIM are computed in float32 (float64 inputs stay float64) with autocast off.

Which precision a device gets is decided by ``pipeline.precision.pick_precision`` (``"auto"``: bf16 where the
hardware has it natively). Reconstructions follow ``models.warp``'s convention: ``I_l* = I_r(x - D_l)``,
``I_r* = I_l(x + D_r)``; border sampling keeps them within the inputs' range, so no clamp is needed.

A ``PostprocessConfig`` says what happens to both maps after the network: ``refine_calls`` solver calls of the
variational refinement on the pair itself (``models.refine``, on the CPU; 0: none), then, with ``propagate``,
one pass of neighbour propagation, then with ``fill`` the matchers' left-right check and background fill
(``models.occlusion.fill_occlusions``). ``infer`` and ``eval`` use ``POSTPROCESS`` (all three) by default;
training's per-epoch evaluation and the adapt stage's ``metrics.csv`` score the raw network (``RAW``), which is
what their model selection is about.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from models.occlusion import fill_occlusions
from models.refine import MAX_WARPS, WARPS, refine_maps, settings
from models.ssim import ssim
from models.warp import reconstruct_left, reconstruct_right

PRECISIONS = ("bf16", "fp32")


@dataclass(frozen=True)
class PostprocessConfig:
    """What follows the network (module doc): ``refine_calls`` solver calls (0 to ``models.refine.MAX_WARPS``),
    ``propagate`` the neighbour propagation after them (only where the maps are refined), ``fill`` the left-right
    check and background fill."""

    refine_calls: int = WARPS
    propagate: bool = True
    fill: bool = True

    def __post_init__(self):
        n = self.refine_calls
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_WARPS:
            raise ValueError(f"refinement calls must be a whole number in [0, {MAX_WARPS}], got {n!r}")
        if n == 0:  # the propagation is a step of the refinement: off with it
            object.__setattr__(self, "propagate", False)

    @property
    def refines(self) -> bool:
        return self.refine_calls > 0

    def refine_settings(self) -> dict | bool:
        """The refinement's settings for cache keys and reports (``models.refine.settings``), False when off."""
        out = settings(self.refine_calls)
        if out and not self.propagate:
            out["propagate"] = False
        return out


#: infer's and eval's default (refined, propagated, filled) and the network's own maps.
POSTPROCESS = PostprocessConfig()
RAW = PostprocessConfig(refine_calls=0, propagate=False, fill=False)


def _check_pair(left: torch.Tensor, right: torch.Tensor) -> None:
    if left.ndim != 4 or left.shape[1] != 3 or left.shape != right.shape:
        raise ValueError(f"left/right must be (B, 3, H, W) of one shape, got {tuple(left.shape)} and "
                         f"{tuple(right.shape)}")


def autocast(device: torch.device, precision: str):
    """The autocast context of ``precision`` ("bf16" | "fp32") on ``device``."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def predict_disparity(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor, precision: str = "fp32",
                      post: PostprocessConfig = RAW) -> tuple[torch.Tensor, torch.Tensor]:
    """Both disparity maps of an eval-mode network (``model.predict``).

    Args:
        left, right: (B, 3, H, W) float in [0, 1], rectified, on the model's device.
        precision: "bf16" | "fp32" (module doc).
        post: what follows the network (``postprocess``; ``RAW``: the network's own maps).
    Returns:
        ``D_l, D_r``: (B, 1, H, W) contiguous, positive pixels; float32 (float64 for a float64 model).
    """
    _check_pair(left, right)
    with autocast(left.device, precision):
        out = model.predict(left.contiguous(memory_format=torch.channels_last),
                            right.contiguous(memory_format=torch.channels_last))
    dtype = torch.float64 if left.dtype == torch.float64 else torch.float32
    return postprocess(out.disp_left.to(dtype).contiguous(), out.disp_right.to(dtype).contiguous(), (left, right),
                       post)


def postprocess(disp_left: torch.Tensor, disp_right: torch.Tensor, images: tuple[torch.Tensor, torch.Tensor],
                post: PostprocessConfig = POSTPROCESS) -> tuple[torch.Tensor, torch.Tensor]:
    """Both maps (B, 1, H, W) after ``post`` (autocast off): refined on ``images = (left, right)`` ((B, 3, H, W)
    float in [0, 1]; ``models.refine.refine_maps``) with ``post.refine_calls`` solver calls and, with
    ``post.propagate``, the propagation, then with ``post.fill`` left-right checked and background filled
    (``models.occlusion.fill_occlusions``)."""
    with torch.autocast(device_type=disp_left.device.type, enabled=False):
        if post.refines:
            disp_left, disp_right = refine_maps(images[0], images[1], disp_left, disp_right, post.refine_calls,
                                                propagation=post.propagate)
        if post.fill:
            disp_left, disp_right = fill_occlusions(disp_left, disp_right)
    return disp_left, disp_right


def reconstruct(left: torch.Tensor, right: torch.Tensor, disp_left: torch.Tensor, disp_right: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(I_l*, I_r*) = (I_r(x - D_l), I_l(x + D_r))``: (B, 3, H, W) each, in the inputs' float dtype (at
    least float32). disp_left, disp_right: (B, 1, H, W) pixels."""
    _check_pair(left, right)
    dtype = torch.float64 if left.dtype == torch.float64 else torch.float32
    left, right = left.to(dtype).contiguous(), right.to(dtype).contiguous()
    with torch.autocast(device_type=left.device.type, enabled=False):
        return (reconstruct_left(right, disp_left.to(dtype)), reconstruct_right(left, disp_right.to(dtype)))


def reconstruction_ssim(left: torch.Tensor, right: torch.Tensor, disp_left: torch.Tensor,
                        disp_right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-image SSIM of both reconstructions (``models.ssim``, the scikit-image-equal metric).

    Args:
        left, right: (B, 3, H, W) float images in [0, 1].
        disp_left, disp_right: (B, 1, H, W) float disparities in pixels (any method's, holes filled).
    Returns:
        ``(ssim(I_l, I_l*), ssim(I_r, I_r*))``, each (B,).
    """
    rec_l, rec_r = reconstruct(left, right, disp_left, disp_right)
    return ssim(left.to(rec_l.dtype), rec_l), ssim(right.to(rec_r.dtype), rec_r)


def score_network(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor, precision: str = "fp32",
                  post: PostprocessConfig = RAW) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``predict_disparity`` then ``reconstruction_ssim``: ``(D_l, D_r, ssim_left, ssim_right)``, shapes
    (B, 1, H, W), (B, 1, H, W), (B,), (B,)."""
    d_l, d_r = predict_disparity(model, left, right, precision, post)
    s_l, s_r = reconstruction_ssim(left, right, d_l, d_r)
    return d_l, d_r, s_l, s_r


__all__ = ["PRECISIONS", "PostprocessConfig", "POSTPROCESS", "RAW", "autocast", "predict_disparity", "postprocess", "reconstruct", "reconstruction_ssim", "score_network"]
