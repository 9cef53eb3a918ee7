"""Metrics against hand-computed cases."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models import scoring
from pipeline import metrics


def test_epe_self_zero_offset_one_nan_ignored():
    gt = np.arange(12, dtype=np.float32).reshape(3, 4)
    gt[0, 0] = np.nan
    assert metrics.epe(gt, gt) == 0.0
    assert metrics.epe(gt + 1, gt) == pytest.approx(1.0)
    assert metrics.epe(gt - 1, gt) == pytest.approx(1.0)
    pred = np.nan_to_num(gt) + 1
    pred[1, 1] += 10  # one pixel off by 11 of 11 valid: (10 * 1 + 11) / 11
    assert metrics.epe(pred, gt) == pytest.approx(21 / 11)
    assert math.isnan(metrics.epe(gt, np.full_like(gt, np.nan)))
    with pytest.raises(ValueError, match="shape"):
        metrics.epe(gt, gt[:2])


def test_bad_pixels_hand_built():
    gt = np.zeros((1, 9), np.float32)
    gt[0, 8] = np.nan
    pred = np.array([[0, 0.5, 1.0, 1.5, 2.9, 3.0, 3.5, 10, 99]], np.float32)
    # errors > 1: 1.5, 2.9, 3.0, 3.5, 10 -> 5 of 8; > 3: 3.5, 10 -> 2 of 8 (the NaN-GT pixel is ignored)
    assert metrics.bad_pct(pred, gt, 1.0) == pytest.approx(62.5)
    assert metrics.bad_pct(pred, gt, 3.0) == pytest.approx(25.0)
    assert metrics.bad_pct(gt, gt, 1.0) == 0.0
    valid = np.ones_like(gt, bool)
    valid[0, 7] = False  # an extra mask removes the 10 px pixel
    assert metrics.bad_pct(pred, gt, 3.0, valid) == pytest.approx(100 / 7)


def test_depth_errors_from_known_depth():
    f, b = 100.0, 5.0  # Z = 500 / d mm
    gt = np.full((2, 2), 10.0)  # Z_gt = 50 mm
    pred = np.array([[10.0, 10.0], [12.5, 12.5]])  # Z = 50, 50, 40, 40
    absrel, rmse = metrics.depth_errors(pred, gt, f, b)
    assert absrel == pytest.approx((0 + 0 + 0.2 + 0.2) / 4)
    assert rmse == pytest.approx(math.sqrt((0 + 0 + 100 + 100) / 4))
    np.testing.assert_allclose(metrics.disparity_to_depth(np.array([10.0, 20.0]), f, b), [50.0, 25.0])
    # zero predicted disparity: clamped to MIN_DISP, a finite (huge) depth
    assert metrics.disparity_to_depth(np.array([0.0]), f, b)[0] == pytest.approx(500.0 / metrics.MIN_DISP)
    # NaN and non-positive GT are excluded
    gt2 = np.array([[10.0, np.nan, 0.0]])
    assert metrics.depth_errors(np.array([[12.5, 1.0, 1.0]]), gt2, f, b)[0] == pytest.approx(0.2)


def test_density():
    valid = np.array([[True, False, True, True]])
    assert metrics.density(valid) == 0.75
    gt = np.array([[1.0, 1.0, np.nan, np.nan]])  # only the first two pixels count: one estimated
    assert metrics.density(valid, gt) == 0.5


def test_accumulator_pools_pixels_and_reports_frames():
    acc = metrics.GTAccumulator()
    gt1 = np.full((2, 2), 10.0)
    f1 = acc.add(gt1 + 2, gt1, np.array([[True, False], [True, True]]), 100.0, 5.0)  # 4 pixels off by 2
    gt2 = np.full((1, 4), 10.0)
    gt2[0, :3] = np.nan
    f2 = acc.add(gt2 + 4, gt2, None, 100.0, 5.0)  # 1 pixel off by 4
    assert (f1.epe_px, f1.bad1_pct, f1.bad3_pct, f1.density_pct, f1.n_valid) == (2.0, 100.0, 0.0, 75.0, 4)
    assert (f2.epe_px, f2.bad3_pct, f2.n_valid) == (4.0, 100.0, 1)
    assert f1.absrel == pytest.approx(1 - 10 / 12)  # Z = 500/12 vs 50
    tot = acc.totals()
    assert tot.epe_px == pytest.approx((4 * 2 + 4) / 5)  # pixel-pooled, not (2 + 4) / 2
    assert tot.bad3_pct == pytest.approx(20.0)
    assert tot.density_pct == pytest.approx(80.0)
    assert tot.absrel == pytest.approx((4 * (1 - 10 / 12) + (1 - 10 / 14)) / 5)
    z = np.array([500 / 12] * 4 + [500 / 14])
    assert tot.rmse_mm == pytest.approx(np.sqrt(((z - 50) ** 2).mean()))
    # frames without calibration: depth NaN, disparity metrics still there
    f3 = metrics.GTAccumulator().add(gt1, gt1)
    assert f3.epe_px == 0.0 and math.isnan(f3.absrel)
    assert math.isnan(metrics.GTAccumulator().totals().epe_px)


def test_delta_accuracy_and_the_depth_cap_against_a_direct_count():
    """delta < 1.25: the % of pixels with max(Z / Z_gt, Z_gt / Z) < 1.25, and every depth figure only over GT
    depths up to DEPTH_CAP_MM (SCARED's 150 mm): checked against numpy on the depths themselves."""
    rng = np.random.default_rng(3)
    f, b = 500.0, 5.0  # Z = 2500 / d: d = 10 -> 250 mm (beyond the cap), d = 25 -> 100 mm
    gt = rng.uniform(10, 60, (20, 30))
    gt[0, :5] = np.nan
    pred = gt * rng.uniform(0.7, 1.4, gt.shape)
    acc = metrics.GTAccumulator()
    fr = acc.add(pred, gt, None, f, b)
    zg, z = f * b / gt, f * b / pred
    keep = np.isfinite(zg) & (zg <= metrics.DEPTH_CAP_MM)
    assert 0 < keep.sum() < np.isfinite(zg).sum()  # the cap leaves some pixels out
    ratio = np.maximum(z / zg, zg / z)[keep]
    assert fr.delta125_pct == pytest.approx(100.0 * (ratio < 1.25).mean())
    assert fr.absrel == pytest.approx((np.abs(z - zg) / zg)[keep].mean())
    assert fr.rmse_mm == pytest.approx(np.sqrt(((z - zg) ** 2)[keep].mean()))
    assert 0 < fr.delta125_pct < 100
    acc.add(gt, gt, None, f, b)  # a perfect frame: every pooled pixel within the ratio
    n = keep.sum()
    assert acc.totals().delta125_pct == pytest.approx(100.0 * ((ratio < 1.25).sum() + n) / (2 * n))
    assert math.isnan(metrics.GTAccumulator().add(gt, gt).delta125_pct)  # no calibration: no depth


def test_median_scaled_epe_removes_the_global_scale_only():
    gt = np.array([[4.0, 6.0, np.nan], [8.0, 10.0, 12.0]])
    assert metrics.median_scale(1.5 * gt, gt) == pytest.approx(1 / 1.5)
    assert metrics.epe_scaled(1.5 * gt, gt) == pytest.approx(0.0, abs=1e-12)  # right shape, wrong scale
    assert metrics.epe(1.5 * gt, gt) == pytest.approx(0.5 * np.nanmean(gt))
    flat = np.full_like(gt, 3.0)  # a constant map at any scale: errors around the GT median (8)
    assert metrics.epe_scaled(flat, gt) == pytest.approx(np.mean([4, 2, 0, 2, 4]))
    assert metrics.median_scale(np.zeros_like(gt), gt) == 1.0  # no positive median: left unscaled
    assert math.isnan(metrics.epe_scaled(gt, np.full_like(gt, np.nan)))
    acc = metrics.GTAccumulator()
    f1 = acc.add(2 * gt, gt)
    f2 = acc.add(np.full((1, 2), 1.0), np.array([[1.0, 3.0]]))  # median 2 -> scale 2: |2 - 1|, |2 - 3|
    assert f1.epe_scaled_px == pytest.approx(0.0, abs=1e-12) and f1.epe_px == pytest.approx(8.0)
    assert f2.epe_scaled_px == pytest.approx(1.0)
    assert acc.totals().epe_scaled_px == pytest.approx(2 / 7)  # pixel-pooled: 5 + 2 pixels


def _shifted_pair(w=64, h=32, d=3, seed=0):
    """I_r = I_l shifted left by d (a left pixel x is seen in the right view at x - d), with flat bands at both
    ends so that the border columns (sampled outside the other view) are reproduced too."""
    rng = np.random.default_rng(seed)
    tex = rng.random((3, h, w + d))
    tex[:, :, : 2 * d + 1] = 0.5
    tex[:, :, -(2 * d + 1):] = 0.5
    left = torch.from_numpy(tex[:, :, :w].copy())[None].float()
    right = torch.from_numpy(tex[:, :, d:d + w].copy())[None].float()
    # check the convention directly: right[x - d] == left[x]
    assert torch.equal(right[..., : w - d], left[..., d:])
    return left, right


# Table 2 scores every method's disparities with models.scoring.reconstruction_ssim (tests/test_scoring.py
# covers models.scoring itself); these check it as Table 2's measure on hand-checkable shifted pairs.


def test_reconstruction_ssim_of_known_disparity_is_one():
    left, right = _shifted_pair(d=3)
    dl = torch.full((1, 1, 32, 64), 3.0)
    s_l, s_r = scoring.reconstruction_ssim(left, right, dl, dl.clone())
    assert s_l.shape == (1,) and s_r.shape == (1,)
    assert s_l.item() == pytest.approx(1.0, abs=1e-5) and s_r.item() == pytest.approx(1.0, abs=1e-5)
    # wrong disparities reconstruct worse (the measure discriminates), the sign matters
    for wrong in (0.0, 5.0, -3.0):
        w_l, w_r = scoring.reconstruction_ssim(left, right, torch.full_like(dl, wrong), torch.full_like(dl, wrong))
        assert w_l.item() < 0.5 and w_r.item() < 0.5


def test_reconstruction_ssim_matches_skimage():
    from skimage.metrics import structural_similarity

    left, right = _shifted_pair(d=3, seed=1)
    dl = torch.full((1, 1, 32, 64), 2.0)  # off by one: I_l*(x) = I_r(x - 2) = I_l(x + 1)
    s_l, _ = scoring.reconstruction_ssim(left, right, dl, dl)
    rec = torch.cat([right[..., :1].expand(-1, -1, -1, 2), right[..., :-2]], dim=-1)  # I_r(x - 2), clamped
    ref = structural_similarity(left[0].numpy(), rec[0].numpy(), gaussian_weights=True, sigma=1.5,
                                use_sample_covariance=False, data_range=1, channel_axis=0)
    assert s_l.item() == pytest.approx(ref, abs=1e-3)


def test_pooled_ssim_both_views_together():
    mean, std = metrics.pooled_ssim(np.array([0.5, 0.7]), np.array([0.9, 0.9]))
    assert mean == pytest.approx(0.75)
    assert std == pytest.approx(math.sqrt((0.25 ** 2 + 0.05 ** 2 + 2 * 0.15 ** 2) / 4))
    assert all(math.isnan(v) for v in metrics.pooled_ssim(np.array([]), np.array([])))
