"""Classical matchers: fill and LR check on hand-built maps, SGBM/BM/ELAS on synthetic pairs of known disparity."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import two_plane_scene

from pipeline import baselines
from pipeline.baselines import fill_invalid, lr_consistency

# ----------------------------------------------------------------------------------------------
# pure helpers


def test_default_num_disparities_multiple_of_16():
    assert baselines.default_num_disparities(192) == 64  # 0.3 * 192 = 57.6 -> 64
    assert baselines.default_num_disparities(64) == 32  # 19.2 -> 32
    assert baselines.default_num_disparities(10) == 16
    with pytest.raises(ValueError, match="multiple of 16"):
        baselines.SGBM(24, (64, 32))


def test_fill_takes_background_side_and_leaves_nothing_invalid():
    d = np.array([[5, 0, 0, 2, 0],  # gap between 5 and 2 -> the background (smaller) 2; trailing -> 2
                  [0, 0, 7, 0, 3],  # leading -> 7 (only side), middle -> min(7, 3)
                  [0, 0, 0, 0, 0],  # no valid pixel on the row -> from the column (min of rows above/below)
                  [1, 1, 1, 1, 1]], np.float32)
    v = d > 0
    out = fill_invalid(d, v)
    np.testing.assert_array_equal(out[0], [5, 2, 2, 2, 2])
    np.testing.assert_array_equal(out[1], [7, 7, 7, 3, 3])
    np.testing.assert_array_equal(out[2], np.minimum(out[1], out[3]))
    assert out.dtype == np.float32 and np.isfinite(out).all()
    np.testing.assert_array_equal(fill_invalid(np.full((3, 4), np.nan), np.zeros((3, 4), bool)), 0)
    # NaN values are never kept even if marked valid
    assert np.isfinite(fill_invalid(np.array([[np.nan, 2.0]]), np.array([[True, True]]))).all()


def test_lr_consistency_hand_built():
    d_l = np.array([[0, 0, 2, 2, 2, 9]], np.float32)  # x=5: lands at -4 (outside)
    d_r = np.array([[2, 2, 2, 0, 5, 0]], np.float32)
    v = np.ones_like(d_l, bool)
    vl, vr = lr_consistency(d_l, d_r, v, v)
    # left x=0, 1 -> right 0, 1 (d_r=2, |2-0|>1) bad; x=2 -> right 0 (2) ok; x=3 -> 1 ok; x=4 -> 2 ok; x=5 outside
    np.testing.assert_array_equal(vl[0], [False, False, True, True, True, False])
    # right x=0 -> left 2 (2) ok; x=3 (0) -> left 3 (2): bad; x=4 (5) -> left 9 outside; x=5 (0) -> left 5 (9) bad
    np.testing.assert_array_equal(vr[0], [True, True, True, False, False, False])


def test_input_validation():
    m = baselines.make_matcher("SGBM", (64, 32))
    with pytest.raises(ValueError, match="uint8"):
        m(np.zeros((32, 64, 3), np.float32), np.zeros((32, 64, 3), np.float32))
    with pytest.raises(ValueError, match="differ in shape"):
        m(np.zeros((32, 64, 3), np.uint8), np.zeros((32, 48, 3), np.uint8))
    with pytest.raises(ValueError, match="unknown matcher"):
        baselines.make_matcher("SPS", (64, 32))


# ----------------------------------------------------------------------------------------------
# matchers on synthetic pairs


@pytest.mark.parametrize("name,max_epe,min_density", [("SGBM", 0.1, 0.95), ("BM", 0.3, 0.7)])
def test_matcher_finds_two_plane_disparity_and_fills_everything(name, max_epe, min_density):
    left, right, gt_l, gt_r, occ_l, occ_r = two_plane_scene()
    m = baselines.make_matcher(name, (96, 48))
    r = m.compute(left, right)
    for d, v, gt, occ in ((r.disp_left, r.valid_left, gt_l, occ_l), (r.disp_right, r.valid_right, gt_r, occ_r)):
        assert d.shape == (48, 96) and d.dtype == np.float32
        assert np.isfinite(d).all()  # nothing left unfilled: every pixel can be reconstructed
        seen = np.isfinite(gt) & ~occ
        assert np.abs(d - gt)[seen & v].mean() < max_epe  # its own estimates are right
        assert v[seen].mean() > min_density
        # occluded pixels are filled from the background side
        assert np.abs(d - gt)[occ].mean() < 1.0, np.abs(d - gt)[occ].mean()
        assert not v[occ].all()  # the LR check did find the occlusions
    # __call__ gives the filled maps
    d_l, d_r = m(left, right)
    np.testing.assert_array_equal(d_l, r.disp_left)
    np.testing.assert_array_equal(d_r, r.disp_right)


def test_sgbm_left_border_matched_thanks_to_padding():
    left, right, gt_l, *_ = two_plane_scene(d_fg=6, fg=(60, 80))
    r = baselines.make_matcher("SGBM", (96, 48)).compute(left, right)
    # columns inside the numDisparities band (32) whose match is in view are estimated, not left invalid
    band = np.isfinite(gt_l[:, :32])
    assert r.valid_left[:, :32][band].mean() > 0.8
    assert np.abs(r.disp_left[:, :32] - gt_l[:, :32])[band].mean() < 0.5


def test_elas_absent_is_reported_not_raised(monkeypatch):
    def missing():
        raise ImportError("No module named 'elas'")

    monkeypatch.setattr(baselines, "_import_elas", missing)
    assert "pyelas is not installed" in baselines.elas_status()
    with pytest.raises(baselines.BaselineUnavailable, match="pyelas"):
        baselines.make_matcher("ELAS", (64, 32))


@pytest.mark.skipif(baselines.elas_status() is not None, reason="pyelas not installed")
def test_elas_finds_two_plane_disparity():
    left, right, gt_l, gt_r, occ_l, occ_r = two_plane_scene()
    r = baselines.make_matcher("ELAS", (96, 48)).compute(left, right)
    assert baselines.elas_status() is None
    for d, v, gt, occ in ((r.disp_left, r.valid_left, gt_l, occ_l), (r.disp_right, r.valid_right, gt_r, occ_r)):
        assert np.isfinite(d).all()
        seen = np.isfinite(gt) & ~occ
        assert np.abs(d - gt)[seen & v].mean() < 0.5
        assert v[seen].mean() > 0.5


@pytest.mark.skipif(baselines.elas_status() is not None, reason="pyelas not installed")
def test_elas_small_images_do_not_crash():
    # libelas overruns its support grid when ceil(side / grid_size) < 3 (side <= 40 px at grid_size 20)
    left, right, gt_l, *_ = two_plane_scene(w=64, h=32, d_bg=3, d_fg=6, fg=(24, 40))
    m = baselines.make_matcher("ELAS", (64, 32))
    assert m.grid_size == 15
    d_l, d_r = m(left, right)
    assert np.isfinite(d_l).all() and np.isfinite(d_r).all()
    with pytest.raises(ValueError, match="set up for 64x32"):
        m(left[:, :48].copy(), right[:, :48].copy())
