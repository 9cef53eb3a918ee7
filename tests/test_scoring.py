"""The one scoring path (models/scoring.py): shifted images, scikit-image SSIM, the precision rule, shapes."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from models import scoring
from models.stereo import StereoNet, StereoNetConfig


def _pair(d: int, b: int = 2, h: int = 32, w: int = 64, seed: int = 0):
    """Left = T[:, :w], right = T[:, d:d + w] of a smooth random texture: I_l(x) = I_r(x - d) for x >= d."""
    g = torch.Generator().manual_seed(seed)
    t = torch.nn.functional.avg_pool2d(torch.rand(b, 3, h, w + d + 8, generator=g), 5, 1, 2)
    t = (t - t.amin()) / (t.amax() - t.amin())
    return t[..., :w].contiguous(), t[..., d:d + w].contiguous()


def test_reconstruct_with_the_true_disparity_reproduces_the_shifted_image():
    d = 3
    left, right = _pair(d)
    disp = torch.full((2, 1, 32, 64), float(d))
    rec_l, rec_r = scoring.reconstruct(left, right, disp, disp)
    assert torch.equal(rec_l[..., d:], left[..., d:])  # I_l*(x) = I_r(x - d): exact at integer d
    assert torch.equal(rec_r[..., :-d], right[..., :-d])  # I_r*(x) = I_l(x + d)
    zero = torch.zeros_like(disp)
    assert torch.equal(scoring.reconstruct(left, right, zero, zero)[0], right)  # zero disparity: the other view


def test_reconstruction_ssim_matches_skimage_and_rewards_the_true_disparity():
    d = 4
    left, right = _pair(d, b=1, seed=1)
    good = torch.full((1, 1, 32, 64), float(d))
    bad = torch.full((1, 1, 32, 64), float(d + 2))
    s_good_l, s_good_r = scoring.reconstruction_ssim(left, right, good, good)
    s_bad_l, _ = scoring.reconstruction_ssim(left, right, bad, bad)
    assert s_good_l.shape == (1,) and s_good_l.dtype == torch.float32
    assert float(s_good_l) > 0.95 and float(s_good_r) > 0.95 and float(s_bad_l) < float(s_good_l) - 0.1
    rec_l, _ = scoring.reconstruct(left, right, bad, bad)
    ref = structural_similarity(left[0].double().numpy(), rec_l[0].double().numpy(), gaussian_weights=True,
                                sigma=1.5, use_sample_covariance=False, data_range=1.0, channel_axis=0)
    assert abs(float(s_bad_l) - ref) < 1e-4


def test_inputs_are_checked():
    left, right = _pair(2)
    disp = torch.zeros(2, 1, 32, 64)
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        scoring.reconstruction_ssim(left[:, :2], right[:, :2], disp, disp)
    with pytest.raises(ValueError, match="one shape"):
        scoring.reconstruct(left, right[:1], disp, disp)
    with pytest.raises(ValueError, match="precision"):
        scoring.autocast(torch.device("cpu"), "fp16")


@pytest.fixture(scope="module")
def tiny_net():
    torch.manual_seed(0)
    return StereoNet(StereoNetConfig(arch="siamese", width=0.125)).eval()


def test_predict_disparity_shapes_dtype_and_the_precision_rule(tiny_net):
    left, right = _pair(2)
    with torch.no_grad():
        d_l, d_r = scoring.predict_disparity(tiny_net, left, right, "fp32")
        ref = tiny_net.predict(left, right)
        b_l, _ = scoring.predict_disparity(tiny_net, left, right, "bf16")
    assert d_l.shape == d_r.shape == (2, 1, 32, 64) and d_l.dtype == torch.float32 and d_l.is_contiguous()
    torch.testing.assert_close(d_l, ref.disp_left, rtol=1e-5, atol=1e-5)  # fp32: the network as it is
    assert b_l.dtype == torch.float32  # bf16 network, float32 disparity out
    assert (b_l - d_l).abs().max() < 0.05 * 64 * 0.3  # same network, lower precision: close, not equal
    with torch.no_grad():
        d64, _ = scoring.predict_disparity(tiny_net.double(), left.double(), right.double())
    tiny_net.float()
    assert d64.dtype == torch.float64  # float64 models stay float64 (gradient checks)


def test_score_network_is_predict_then_reconstruction_ssim(tiny_net):
    left, right = _pair(3, seed=2)
    with torch.no_grad():
        d_l, d_r, s_l, s_r = scoring.score_network(tiny_net, left, right, "fp32")
        e_l, e_r = scoring.reconstruction_ssim(left, right, *scoring.predict_disparity(tiny_net, left, right))
    assert s_l.shape == s_r.shape == (2,)
    assert torch.equal(s_l, e_l) and torch.equal(s_r, e_r)
    assert np.all(np.isfinite(s_l.numpy())) and d_l.shape == d_r.shape == (2, 1, 32, 64)
