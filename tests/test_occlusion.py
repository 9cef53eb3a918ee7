"""models.occlusion: the left-right check and background fill, on a hand-built scene with known occlusions."""
import pytest
import torch

from models.occlusion import LR_TOLERANCE, fill_background, fill_occlusions, lr_check

W = 32
BG, FG = 2.0, 6.0  # background / foreground disparity (px)


def _scene():
    """A fronto-parallel background (D = 2) and a foreground block (D = 6) over left columns 10-19.

    In the right view the block covers columns 4-13. Left pixels 6-9 are background hidden behind the block in
    the right view (their match x - 2 lies in 4-13), right pixels 14-17 are background hidden in the left view
    (x + 2 lies in 10-19); left pixels 0-1 and right pixels 30-31 see their match outside the image.
    Returns the true maps and the expected validity of each view."""
    d_l = torch.full((W,), BG)
    d_l[10:20] = FG
    d_r = torch.full((W,), BG)
    d_r[4:14] = FG
    ok_l = torch.ones(W, dtype=torch.bool)
    ok_l[[0, 1, 6, 7, 8, 9]] = False
    ok_r = torch.ones(W, dtype=torch.bool)
    ok_r[[14, 15, 16, 17, 30, 31]] = False
    return d_l, d_r, ok_l, ok_r


def _network_like(d_l, d_r):
    """What a dense network outputs: some in-between value where the view has no match."""
    n_l, n_r = d_l.clone(), d_r.clone()
    n_l[6:10] = 4.5
    n_r[14:18] = 4.5
    return n_l, n_r


def test_lr_check_finds_exactly_the_occluded_pixels():
    d_l, d_r, ok_l, ok_r = _scene()
    n_l, n_r = _network_like(d_l, d_r)
    v_l, v_r = lr_check(n_l[None], n_r[None])
    assert torch.equal(v_l[0], ok_l)
    assert torch.equal(v_r[0], ok_r)


def test_fill_gives_occluded_pixels_the_background():
    d_l, d_r, _, _ = _scene()
    n_l, n_r = _network_like(d_l, d_r)
    f_l, f_r = fill_occlusions(n_l.expand(2, 1, 3, W), n_r.expand(2, 1, 3, W))  # (B, 1, H, W)
    assert f_l.shape == (2, 1, 3, W)
    torch.testing.assert_close(f_l, d_l.expand(2, 1, 3, W), rtol=0, atol=0)
    torch.testing.assert_close(f_r, d_r.expand(2, 1, 3, W), rtol=0, atol=0)


def test_true_maps_fail_at_the_same_pixels_and_fill_to_themselves():
    d_l, d_r, ok_l, ok_r = _scene()
    v_l, v_r = lr_check(d_l[None], d_r[None])  # occlusion is the scene's, not the estimate's
    assert torch.equal(v_l[0], ok_l) and torch.equal(v_r[0], ok_r)
    f_l, f_r = fill_occlusions(d_l[None], d_r[None])
    assert torch.equal(f_l[0], d_l) and torch.equal(f_r[0], d_r)


def test_tolerance():
    d = torch.full((1, 8), 3.0)
    assert lr_check(d, d + LR_TOLERANCE)[0][0, 4:].all()  # |D_r - D_l| = tol is accepted
    assert not lr_check(d, d + 1.01)[0][0, 4:].any()
    assert lr_check(d, d + 1.5, tol=2.0)[0][0, 4:].all()


def test_given_validity_is_kept_and_nan_is_never_valid():
    d = torch.full((1, 8), 1.0)
    v = torch.ones(1, 8, dtype=torch.bool)
    v[0, 5] = False
    v_l, v_r = lr_check(d, d, v, None)
    assert not v_l[0, 5] and not v_r[0, 4]  # right pixel 4 lands on the invalid left pixel 5
    d_nan = d.clone()
    d_nan[0, 3] = float("nan")
    assert not lr_check(d_nan, d)[0][0, 3]


def test_fill_background_row_column_and_empty():
    d = torch.tensor([[1.0, 9.0, 9.0, 3.0], [5.0, 5.0, 5.0, 5.0], [7.0, 7.0, 7.0, 7.0]])
    v = torch.tensor([[True, False, False, True], [False] * 4, [True, True, True, True]])
    out = fill_background(d, v)
    torch.testing.assert_close(out[0], torch.tensor([1.0, 1.0, 1.0, 3.0]))  # min of both neighbours
    torch.testing.assert_close(out[1], torch.tensor([1.0, 1.0, 1.0, 3.0]))  # no valid pixel: along columns
    torch.testing.assert_close(out[2], d[2])
    assert fill_background(torch.full((2, 3), float("nan")), torch.ones(2, 3, dtype=torch.bool)).eq(0).all()
    one_side = fill_background(torch.tensor([[4.0, 0.0, 0.0]]), torch.tensor([[True, False, False]]))
    torch.testing.assert_close(one_side, torch.tensor([[4.0, 4.0, 4.0]]))


def test_error_paths():
    with pytest.raises(ValueError, match="one shape"):
        lr_check(torch.zeros(2, 4), torch.zeros(2, 5))
    with pytest.raises(ValueError, match="tol"):
        lr_check(torch.zeros(2, 4), torch.zeros(2, 4), tol=-1)
    with pytest.raises(ValueError, match="one shape"):
        fill_background(torch.zeros(2, 4), torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="one shape"):
        lr_check(torch.zeros(2, 4), torch.zeros(2, 4), torch.ones(2, 3, dtype=torch.bool))
