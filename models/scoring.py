"""The one scoring path: network -> disparity -> reconstructions -> per-image SSIM (the paper's measure).

Training's per-epoch evaluation, ``infer`` and ``eval`` all call these functions, so one checkpoint on one set
of frames gives one mean SSIM everywhere. The precision rule, stated once:

- the network runs under ``precision``: ``"bf16"`` autocasts it (its bounded sigmoid output is float32),
  ``"fp32"`` runs it as it is (float64 models stay float64, for gradient checks);
- disparities, warps and SSIM are computed in float32 (float64 inputs stay float64) with autocast off.

Which precision a device gets is decided by ``pipeline.precision.pick_precision`` (``"auto"``: bf16 where the
hardware has it natively). Reconstructions follow ``models.warp``'s convention: ``I_l* = I_r(x - D_l)``,
``I_r* = I_l(x + D_r)``; border sampling keeps them within the inputs' range, so no clamp is needed.

``fill=True`` post-processes both maps as the matchers' are (``models.occlusion.fill_occlusions``: left-right
check, occluded pixels given the background's disparity). ``infer`` and ``eval`` do it by default
(``FILL_OCCLUSIONS``; ``--no-fill-occlusions`` for the raw maps); training's per-epoch evaluation and the adapt
stage's ``metrics.csv`` score the raw network, which is what their model selection is about.

``refine=True`` first moves both maps to the photometric optimum next to them (``models.refine``: OpenCV's
variational refinement on the pair itself, on the CPU), then fills; infer and eval do it by default too
(``REFINE``; ``--no-refine`` for the network's own maps).
"""
from __future__ import annotations

import torch

from models.occlusion import fill_occlusions
from models.refine import REFINE, calls, refine_maps
from models.ssim import ssim
from models.warp import reconstruct_left, reconstruct_right

PRECISIONS = ("bf16", "fp32")
#: infer's and eval's default for the networks' maps (module docstring).
FILL_OCCLUSIONS = True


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
                      fill: bool = False, refine: bool | int = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Both disparity maps of an eval-mode network (``model.predict``).

    Args:
        left, right: (B, 3, H, W) float in [0, 1], rectified, on the model's device.
        precision: "bf16" | "fp32" (module doc).
        fill: left-right check and background fill of both maps (``postprocess``).
        refine: both maps refined on the pair first (``postprocess``; True, or the solver calls: ``refine.calls``).
    Returns:
        ``D_l, D_r``: (B, 1, H, W) contiguous, positive pixels; float32 (float64 for a float64 model).
    """
    _check_pair(left, right)
    with autocast(left.device, precision):
        out = model.predict(left.contiguous(memory_format=torch.channels_last),
                            right.contiguous(memory_format=torch.channels_last))
    dtype = torch.float64 if left.dtype == torch.float64 else torch.float32
    return postprocess(out.disp_left.to(dtype).contiguous(), out.disp_right.to(dtype).contiguous(), fill,
                       (left, right) if refine else None, refine)


def postprocess(disp_left: torch.Tensor, disp_right: torch.Tensor, fill: bool,
                images: tuple[torch.Tensor, torch.Tensor] | None = None, refine: bool | int = REFINE
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """The maps as they are, or post-processed (autocast off): with ``images = (left, right)`` ((B, 3, H, W)
    float in [0, 1]) first refined on them (``models.refine.refine_maps``) with the solver calls ``refine``
    asks for (``models.refine.calls``: True the default count, N that many, False or 0 none), then with ``fill``
    left-right checked and background filled (``models.occlusion.fill_occlusions``). (B, 1, H, W) each."""
    warps = calls(refine) if images is not None else 0
    with torch.autocast(device_type=disp_left.device.type, enabled=False):
        if warps:
            disp_left, disp_right = refine_maps(images[0], images[1], disp_left, disp_right, warps)
        if fill:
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
                  fill: bool = False, refine: bool | int = False
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``predict_disparity`` then ``reconstruction_ssim``: ``(D_l, D_r, ssim_left, ssim_right)``, shapes
    (B, 1, H, W), (B, 1, H, W), (B,), (B,)."""
    d_l, d_r = predict_disparity(model, left, right, precision, fill, refine)
    s_l, s_r = reconstruction_ssim(left, right, d_l, d_r)
    return d_l, d_r, s_l, s_r


__all__ = ["PRECISIONS", "FILL_OCCLUSIONS", "REFINE", "autocast", "predict_disparity", "postprocess", "reconstruct", "reconstruction_ssim", "score_network"]
