"""Evaluation metrics: the pooling of the paper's Table 2 SSIMs and ground-truth disparity / depth errors.

Pure functions on numpy arrays; no file I/O. The per-image SSIM of the reconstructions is
``models.scoring.reconstruction_ssim`` (the one scoring path of train, infer and eval).

Conventions (see ``models.warp``): disparities are positive, in pixels of the image they belong to;
``I_l*(x, y) = I_r(x - D_l(x, y), y)`` and ``I_r*(x, y) = I_l(x + D_r(x, y), y)``. Ground truth is float
disparity with NaN = invalid. Depth is ``Z = focal_px * baseline_mm / d`` (mm) with the focal length in pixels
of the same image size as the disparity.

* ``epe``: end-point error, mean ``|d - gt|`` (px) over valid-GT pixels.
* ``epe_scaled``: EPE after scaling each frame's prediction by ``median(gt) / median(pred)`` over its
  valid-GT pixels (the median scaling of monocular depth evaluation): what remains is the error of the map's
  SHAPE, without its global scale. A network that sees one image at test time has to guess an unseen scene's
  absolute scale; a stereo matcher measures it, so for matchers the two EPEs are close.
* ``bad_pct``: % of valid-GT pixels with ``|d - gt| > threshold`` px (bad-1, bad-3).
* ``depth_errors``: abs-rel ``mean(|Z - Z_gt| / Z_gt)`` and RMSE ``sqrt(mean((Z - Z_gt)^2))`` (mm) over
  valid-GT pixels with positive GT disparity; predicted disparities are clamped to ``MIN_DISP`` first (a zero
  disparity would be an infinite depth). ``GTAccumulator``'s depth figures (abs-rel, RMSE and
  ``δ < 1.25``: % of pixels with ``max(Z / Z_gt, Z_gt / Z) < 1.25``) are over the pixels whose GT depth is at most
  ``DEPTH_CAP_MM`` (SCARED's evaluation cap, 150 mm).
* ``density``: fraction of valid-GT pixels where the method had an estimate of its own (before filling).
* ``pooled_ssim``: the paper's pooling, mean and std over ALL per-image SSIMs, both views together.

``GTAccumulator`` sums the per-pixel terms over many frames so that the totals are pixel-pooled (every
valid-GT pixel of the test set weighs the same), and also returns each frame's own values.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_DISP = 1.0 / 16  # px; predicted disparities are clamped to this before depth = f * b / d (SGBM's step)
DEPTH_CAP_MM = 150.0  # GT depths beyond this are left out of the depth figures (SCARED's convention)
DELTA = 1.25  # the depth-ratio threshold of the delta accuracy


def _valid_gt(gt: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    m = np.isfinite(gt)
    if valid is not None:
        m &= np.asarray(valid, bool)
    return m


def _check(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction and ground truth differ in shape: {pred.shape} vs {gt.shape}")
    return pred, gt


def epe(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Mean absolute disparity error (px) over pixels where ``gt`` is finite (and ``valid``); NaN if none."""
    pred, gt = _check(pred, gt)
    m = _valid_gt(gt, valid)
    return float(np.abs(pred[m] - gt[m]).mean()) if m.any() else float("nan")


def median_scale(pred: np.ndarray, gt: np.ndarray) -> float:
    """``median(gt) / median(pred)`` over pixels where both are finite (1.0 when the prediction's median is
    not positive). pred, gt: arrays of one shape."""
    ok = np.isfinite(pred) & np.isfinite(gt)
    if not ok.any():
        return 1.0
    mp = float(np.median(pred[ok]))
    return float(np.median(gt[ok])) / mp if mp > 0 else 1.0


def epe_scaled(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """EPE of ``pred * median_scale(pred, gt)`` over valid-GT pixels (px)."""
    pred, gt = _check(pred, gt)
    m = _valid_gt(gt, valid)
    if not m.any():
        return float("nan")
    return float(np.abs(pred[m] * median_scale(pred[m], gt[m]) - gt[m]).mean())


def bad_pct(pred: np.ndarray, gt: np.ndarray, threshold: float, valid: np.ndarray | None = None) -> float:
    """% of valid-GT pixels whose error exceeds ``threshold`` px (strictly greater); NaN if none."""
    pred, gt = _check(pred, gt)
    m = _valid_gt(gt, valid)
    return float(100.0 * (np.abs(pred[m] - gt[m]) > threshold).mean()) if m.any() else float("nan")


def disparity_to_depth(disp: np.ndarray, focal_px: float, baseline_mm: float,
                       min_disp: float = MIN_DISP) -> np.ndarray:
    """``Z = focal_px * baseline_mm / max(d, min_disp)`` in mm (NaN stays NaN)."""
    d = np.asarray(disp, np.float64)
    return focal_px * baseline_mm / np.maximum(d, min_disp)


def _depths(pred: np.ndarray, gt: np.ndarray, m: np.ndarray, focal_px: float, baseline_mm: float,
            cap_mm: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(Z, Z_gt)`` (mm) over the pixels ``m`` with positive GT disparity (and GT depth <= ``cap_mm``)."""
    md = m & (np.nan_to_num(gt, nan=0.0) > 0)
    zg = focal_px * baseline_mm / gt[md]
    keep = slice(None) if cap_mm is None else zg <= cap_mm
    return disparity_to_depth(pred[md][keep], focal_px, baseline_mm), zg[keep]


def depth_errors(pred: np.ndarray, gt: np.ndarray, focal_px: float, baseline_mm: float,
                 valid: np.ndarray | None = None) -> tuple[float, float]:
    """(abs-rel, RMSE in mm) of the depths of ``pred`` vs those of ``gt`` over valid-GT pixels (gt > 0)."""
    pred, gt = _check(pred, gt)
    z, zg = _depths(pred, gt, _valid_gt(gt, valid), focal_px, baseline_mm)
    if not zg.size:
        return float("nan"), float("nan")
    return float((np.abs(z - zg) / zg).mean()), float(np.sqrt(((z - zg) ** 2).mean()))


def density(pred_valid: np.ndarray, gt: np.ndarray | None = None) -> float:
    """Fraction of pixels (of the valid-GT pixels when ``gt`` is given) where ``pred_valid`` is True."""
    v = np.asarray(pred_valid, bool)
    if gt is None:
        return float(v.mean()) if v.size else float("nan")
    m = _valid_gt(np.asarray(gt))
    return float(v[m].mean()) if m.any() else float("nan")


@dataclass
class FrameGT:
    """GT metrics of one frame (NaN where not computable)."""

    epe_px: float
    epe_scaled_px: float
    bad1_pct: float
    bad3_pct: float
    absrel: float
    rmse_mm: float
    density_pct: float
    n_valid: int
    delta125_pct: float = float("nan")  # % of capped-depth pixels with max(Z / Z_gt, Z_gt / Z) < DELTA


class GTAccumulator:
    """Pixel-pooled GT metrics over many frames: ``add(...)`` per frame (returns that frame's ``FrameGT``),
    ``totals()`` for the whole set."""

    def __init__(self):
        self.n = 0  # valid-GT pixels
        self.n_depth = 0
        self.abs_err = 0.0
        self.abs_err_scaled = 0.0
        self.bad1 = 0
        self.bad3 = 0
        self.absrel = 0.0
        self.sq_depth = 0.0
        self.delta = 0
        self.dense = 0

    def add(self, pred: np.ndarray, gt: np.ndarray, pred_valid: np.ndarray | None = None,
            focal_px: float | None = None, baseline_mm: float | None = None) -> FrameGT:
        pred, gt = _check(pred, gt)
        m = _valid_gt(gt)
        n = int(m.sum())
        err = np.abs(pred[m] - gt[m])
        err_s = np.abs(pred[m] * median_scale(pred[m], gt[m]) - gt[m]) if n else err
        dens = np.asarray(pred_valid, bool)[m] if pred_valid is not None else np.ones(n, bool)
        self.n += n
        self.abs_err += float(err.sum())
        self.abs_err_scaled += float(err_s.sum())
        self.bad1 += int((err > 1).sum())
        self.bad3 += int((err > 3).sum())
        self.dense += int(dens.sum())
        absrel = rmse = delta = float("nan")
        if focal_px is not None and baseline_mm is not None:
            z, zg = _depths(pred, gt, m, focal_px, baseline_mm, DEPTH_CAP_MM)
            nd = int(zg.size)
            if nd:
                rel, sq = np.abs(z - zg) / zg, (z - zg) ** 2
                good = int((np.maximum(z / zg, zg / z) < DELTA).sum())
                self.n_depth += nd
                self.absrel += float(rel.sum())
                self.sq_depth += float(sq.sum())
                self.delta += good
                absrel, rmse, delta = float(rel.mean()), float(np.sqrt(sq.mean())), 100.0 * good / nd
        if n == 0:
            return FrameGT(*(float("nan"),) * 7, 0)
        return FrameGT(float(err.mean()), float(err_s.mean()), 100.0 * float((err > 1).mean()), 100.0 * float((err > 3).mean()),
                       absrel, rmse, 100.0 * float(dens.mean()), n, delta)

    def totals(self) -> FrameGT:
        nan = float("nan")
        if self.n == 0:
            return FrameGT(nan, nan, nan, nan, nan, nan, nan, 0)
        absrel = self.absrel / self.n_depth if self.n_depth else nan
        rmse = float(np.sqrt(self.sq_depth / self.n_depth)) if self.n_depth else nan
        delta = 100.0 * self.delta / self.n_depth if self.n_depth else nan
        return FrameGT(self.abs_err / self.n, self.abs_err_scaled / self.n, 100.0 * self.bad1 / self.n, 100.0 * self.bad3 / self.n,
                       absrel, rmse, 100.0 * self.dense / self.n, self.n, delta)


def pooled_ssim(ssim_left: np.ndarray, ssim_right: np.ndarray) -> tuple[float, float]:
    """The paper's pooling: mean and (population) std over every per-image SSIM, left and right views
    together (``2N`` values for ``N`` frames)."""
    v = np.concatenate([np.asarray(ssim_left, np.float64).ravel(), np.asarray(ssim_right, np.float64).ravel()])
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std())


__all__ = ["MIN_DISP", "DEPTH_CAP_MM", "DELTA", "epe", "epe_scaled", "median_scale", "bad_pct", "disparity_to_depth", "depth_errors",
           "density", "FrameGT", "GTAccumulator", "pooled_ssim"]
