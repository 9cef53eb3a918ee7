"""Horizontal warp: sign convention on shifted images, OpenCV remap agreement, gradcheck, error paths."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from models.warp import out_of_view_mask, reconstruct_left, reconstruct_right, warp_horizontal


def _texture(b=2, c=3, h=6, w=24, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, c, h, w, generator=g, dtype=dtype)


@pytest.mark.parametrize("sign", [1, -1])
def test_zero_disparity_returns_input_exactly(sign):
    src = _texture()
    out = warp_horizontal(src, torch.zeros(2, 1, 6, 24), sign)
    assert torch.equal(out, src)


def test_integer_disparity_matches_a_shifted_stereo_pair():
    d = 3
    left = _texture(w=30)
    # left pixel x is seen in the right view at x - d  =>  right[..., x - d] = left[..., x]
    right = torch.roll(left, shifts=-d, dims=-1)
    disp = torch.full((2, 1, 6, 30), float(d))
    rec_l = reconstruct_left(right, disp)  # I_r(x - d)
    assert torch.equal(rec_l[..., d:], left[..., d:])
    assert torch.equal(rec_l[..., :d], right[..., :1].expand(-1, -1, -1, d))  # border column replicated
    rec_r = reconstruct_right(left, disp)  # I_l(x + d)
    assert torch.equal(rec_r[..., :-d], right[..., :-d])
    assert torch.equal(rec_r[..., -d:], left[..., -1:].expand(-1, -1, -1, d))


def test_per_pixel_integer_disparity_against_numpy_indexing():
    src = _texture(b=1, c=2, h=5, w=16, seed=1)
    g = torch.Generator().manual_seed(2)
    disp = torch.randint(0, 5, (1, 1, 5, 16), generator=g).float()
    out = warp_horizontal(src, disp, -1).numpy()
    s, dd = src.numpy(), disp.numpy()[0, 0].astype(int)
    for y in range(5):
        for x in range(16):
            np.testing.assert_array_equal(out[0, :, y, x], s[0, :, y, max(x - dd[y, x], 0)])


@pytest.mark.parametrize("sign", [1, -1])
def test_matches_cv2_remap_at_fractional_disparities(sign):
    # cv2.remap quantises map coordinates to 1/32 px, so use disparities on that grid (non-integer).
    src = _texture(b=2, c=3, h=9, w=40, seed=3)
    g = torch.Generator().manual_seed(4)
    disp = torch.randint(1, 32 * 6, (2, 1, 9, 40), generator=g).float() / 32  # k/32 px, mostly non-integer
    disp[0, 0, :, :4] = 7.40625  # some samples fall outside the image: border replicate
    out = warp_horizontal(src, disp, sign).numpy()
    ys, xs = np.mgrid[0:9, 0:40].astype(np.float32)
    for i in range(2):
        map_x = xs + sign * disp[i, 0].numpy()
        ref = cv2.remap(
            np.ascontiguousarray(src[i].permute(1, 2, 0).numpy()), map_x, ys, cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        np.testing.assert_allclose(out[i].transpose(1, 2, 0), ref, atol=1e-5, rtol=0)


def test_matches_grid_sample_border_bilinear():
    src = _texture(b=2, c=3, h=8, w=20, seed=5)
    disp = torch.rand(2, 1, 8, 20, generator=torch.Generator().manual_seed(6)) * 6
    xs = torch.arange(20.0) - disp[:, 0]
    ys = torch.arange(8.0).view(1, 8, 1).expand_as(xs)
    grid = torch.stack([2 * xs / 19 - 1, 2 * ys / 7 - 1], -1)
    ref = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=True)
    torch.testing.assert_close(reconstruct_left(src, disp), ref, atol=1e-5, rtol=0)


def test_gradcheck_float64_at_fractional_disparities():
    g = torch.Generator().manual_seed(7)
    src = torch.rand(2, 2, 3, 8, generator=g, dtype=torch.float64, requires_grad=True)
    # integer part 0..3, fractional part in [0.2, 0.8]: never at a kink (integer sample positions)
    disp = torch.randint(0, 4, (2, 1, 3, 8), generator=g).double() + 0.2 + 0.6 * torch.rand(
        2, 1, 3, 8, generator=g, dtype=torch.float64
    )
    disp.requires_grad_(True)
    for sign in (1, -1):
        assert torch.autograd.gradcheck(lambda s, d, sg=sign: warp_horizontal(s, d, sg), (src, disp))
    # the disparity gradient is the horizontal image slope
    out = reconstruct_left(src, disp)
    (gd,) = torch.autograd.grad(out[0, 0, 1, 6], disp)
    x0 = int(np.floor(6 - disp[0, 0, 1, 6].item()))
    assert gd[0, 0, 1, 6].item() == pytest.approx(-(src[0, 0, 1, x0 + 1] - src[0, 0, 1, x0]).item())


def test_dtype_promotion_and_nan_propagates():
    src = _texture()
    disp = torch.full((2, 1, 6, 24), 1.5, dtype=torch.float64)
    assert warp_horizontal(src, disp, 1).dtype == torch.float64
    disp = torch.zeros(2, 1, 6, 24)
    disp[1, 0, 2, 5] = float("nan")
    out = warp_horizontal(src, disp, 1)
    assert out[1, :, 2, 5].isnan().all() and out.isnan().sum() == 3


def test_out_of_view_mask():
    disp = torch.full((1, 1, 4, 10), 3.0)
    m_left = out_of_view_mask(disp, -1)  # x - 3 < 0 for x < 3
    assert m_left.shape == (1, 1, 4, 10) and m_left.dtype == torch.bool
    assert m_left[..., :3].all() and not m_left[..., 3:].any()
    m_right = out_of_view_mask(disp, 1)  # x + 3 > 9 for x > 6
    assert m_right[..., 7:].all() and not m_right[..., :7].any()
    with pytest.raises(ValueError, match="sign"):
        out_of_view_mask(disp, 0)
    with pytest.raises(ValueError, match=r"\(4, 10\)"):
        out_of_view_mask(disp[0, 0], 1)


@pytest.mark.parametrize(
    "src_shape, disp_shape, match",
    [
        ((2, 3, 6, 24), (2, 6, 24), r"\(2, 6, 24\)"),
        ((2, 3, 6, 24), (2, 2, 6, 24), r"\(2, 2, 6, 24\)"),
        ((2, 3, 6, 24), (1, 1, 6, 24), r"\(1, 1, 6, 24\)"),
        ((2, 3, 6, 24), (2, 1, 6, 23), r"\(2, 1, 6, 23\)"),
        ((3, 6, 24), (1, 6, 24), r"\(3, 6, 24\)"),
        ((2, 3, 6, 1), (2, 1, 6, 1), r"\(2, 3, 6, 1\)"),
    ],
)
def test_rejects_bad_shapes(src_shape, disp_shape, match):
    with pytest.raises(ValueError, match=match):
        warp_horizontal(torch.rand(src_shape), torch.rand(disp_shape), -1)


@pytest.mark.parametrize("sign", [0, 2, True, -1.5])
def test_rejects_bad_sign(sign):
    with pytest.raises(ValueError, match="sign"):
        warp_horizontal(_texture(), torch.zeros(2, 1, 6, 24), sign)


def test_rejects_integer_tensors():
    with pytest.raises(ValueError, match="floating"):
        warp_horizontal(torch.zeros(1, 3, 4, 4, dtype=torch.uint8), torch.zeros(1, 1, 4, 4), 1)
