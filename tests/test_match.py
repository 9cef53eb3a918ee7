"""The two-view matching network (models.match): its volume against direct loops, the matching core on shifted
textures, mirroring, shapes, parameter count, gradients, the error paths and a tiny training run."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from models import match
from models.losses import LossConfig, appearance_loss, stereo_loss
from models.match import (
    MatchConfig,
    MatchNet,
    group_correlation,
    levels,
    local_correlation,
    soft_argmin,
)
from models.occlusion import lr_check, right_from_left
from models.stereo import StereoNet, StereoNetConfig, num_params
from models.warp import reconstruct_left


def _texture(h: int, w: int, seed: int, c: int = 3, blur: float = 1.5) -> np.ndarray:
    """(c, h, w) float32 smooth random texture in [0, 1]."""
    noise = np.random.default_rng(seed).random((h, w, c)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), blur)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return tex.reshape(h, w, c).transpose(2, 0, 1).copy()


def _shifted(tex: np.ndarray, d: float, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """left(x) = T(x + 16), right(x) = T(x + 16 + d) sampled linearly: left(x) = right(x - d). (1, C, H, w)."""
    xs = np.arange(w, dtype=np.float64) + 16
    cols = np.arange(tex.shape[-1])

    def sample(x):
        return np.stack([[np.interp(x, cols, row) for row in ch] for ch in tex]).astype(np.float32)

    return torch.from_numpy(sample(xs))[None], torch.from_numpy(sample(xs + d))[None]


def test_group_correlation_equals_a_direct_loop():
    rng = np.random.default_rng(0)
    ref, tgt = rng.standard_normal((2, 2, 8, 3, 10)).astype(np.float32)
    got = group_correlation(torch.from_numpy(ref), torch.from_numpy(tgt), 4, groups=2).numpy()
    want = np.zeros((2, 2, 4, 3, 10), np.float32)
    for b in range(2):
        for g in range(2):
            for k in range(4):
                for y in range(3):
                    for x in range(k, 10):
                        want[b, g, k, y, x] = np.mean(ref[b, 4 * g:4 * g + 4, y, x] * tgt[b, 4 * g:4 * g + 4, y, x - k])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_local_correlation_equals_a_direct_loop():
    rng = np.random.default_rng(1)
    ref, tgt = rng.standard_normal((2, 1, 4, 2, 12)).astype(np.float32)
    disp = np.full((1, 1, 2, 12), 2.5, np.float32)
    got = local_correlation(torch.from_numpy(ref), torch.from_numpy(tgt), torch.from_numpy(disp), radius=1,
                            groups=2).numpy()
    want = np.zeros((1, 6, 2, 12), np.float32)
    for i, o in enumerate((-1, 0, 1)):
        for y in range(2):
            for x in range(12):
                s = np.clip(x - 2.5 - o, 0, 11)  # models.warp: linear along x, border clamped
                x0 = int(np.floor(s))
                x1, a = min(x0 + 1, 11), s - x0
                t = (1 - a) * tgt[0, :, y, x0] + a * tgt[0, :, y, x1]
                for g in range(2):
                    want[0, 2 * i + g, y, x] = np.mean(ref[0, 2 * g:2 * g + 2, y, x] * t[2 * g:2 * g + 2])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_soft_argmin_of_a_one_hot_and_of_two_equal_levels():
    logits = torch.full((1, 6, 1, 2), -1e4)
    logits[0, 3, 0, 0] = 0.0
    logits[0, 1, 0, 1] = logits[0, 2, 0, 1] = 0.0
    np.testing.assert_allclose(soft_argmin(logits)[0, 0, 0].numpy(), [3.0, 1.5], atol=1e-6)


def _unit(x: torch.Tensor) -> torch.Tensor:
    """Per-pixel unit feature vectors (centred over the channels): the correlation is then a cosine."""
    x = x - x.mean(dim=1, keepdim=True)
    return x / x.norm(dim=1, keepdim=True).clamp_min(1e-6) * x.shape[1] ** 0.5


@pytest.mark.parametrize("d", [3.0, 5.0, 2.5, 4.25])
def test_the_matching_core_finds_the_shift_of_a_texture(d):
    """Correlation volume + soft-argmin on the images themselves (unit vectors per pixel): the known shift,
    integer and sub-pixel, within 0.1 px away from the left border."""
    tex = _texture(16, 120, seed=int(d * 4), c=8, blur=1.2)
    left, right = _shifted(tex, d, 80)
    f_l, f_r = _unit(left), _unit(right)
    vol = group_correlation(f_l, f_r, 10, groups=1)[:, 0]  # (1, 10, H, W)
    vol = torch.nn.functional.avg_pool2d(vol, 5, 1, 2, count_include_pad=False)  # a 5x5 aggregation
    est = soft_argmin(vol * 10.0)[0, 0, 2:-2, 12:]
    assert abs(float(est.mean()) - d) < 0.05
    assert float((est - d).abs().quantile(0.9)) < 0.15


def test_mirroring_gives_the_right_map_of_a_known_pair():
    """The right view's volume is the mirrored pair's left volume: correlating the mirrored right view with the
    mirrored left view finds the right pixels' disparity (right pixel x sees the left view at x + d)."""
    d = 4.0
    left, right = _shifted(_texture(16, 120, seed=3, c=8, blur=1.2), d, 80)
    f_l, f_r = _unit(left), _unit(right)
    vol = group_correlation(f_r.flip(-1), f_l.flip(-1), 10, groups=1)[:, 0]
    d_r = soft_argmin(vol * 10.0).flip(-1)[0, 0, :, :-12]
    assert abs(float(d_r.mean()) - d) < 0.1
    # and the network's right map in training is its left map of the mirrored pair, by construction
    net = StereoNet(StereoNetConfig("match", 0.5, 0.3)).eval()
    a, b = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    with torch.no_grad():
        out = net(a, b)
        mirrored = net(b.flip(-1), a.flip(-1))
    torch.testing.assert_close(out.disp_right, mirrored.disp_left.flip(-1), rtol=1e-3, atol=3e-3)


def test_right_from_left_of_two_planes_by_hand():
    """A background at 2 px and a foreground strip at 6 px (left columns 10-19): the strip lands on right columns
    4-13 and hides the background there; right columns 14-17 (and the last two, whose matches lie outside the
    left view) are seen by the right camera only and take the background's 2 px."""
    w = 32
    d_l = torch.full((1, 1, 3, w), 2.0)
    d_l[..., 10:20] = 6.0
    want = torch.full((1, 1, 3, w), 2.0)
    want[..., 4:14] = 6.0
    got = right_from_left(d_l)
    assert torch.equal(got, want)
    # consistent by construction: the left-right check fails only where the strip hides the background (left
    # columns 6-9) and where the match falls outside the right view (columns 0, 1)
    v_l, _ = lr_check(d_l, got)
    x = torch.arange(w)
    assert torch.equal(~v_l[0, 0, 0], (x < 2) | ((x >= 6) & (x < 10)))
    sub = right_from_left(torch.full((2, 1, 4, 16), 3.25))  # sub-pixel values are handed on as they are
    assert torch.equal(sub, torch.full_like(sub, 3.25))
    with pytest.raises(ValueError, match="disp_left must be"):
        right_from_left(d_l[0])


def test_predict_is_the_left_map_and_the_right_map_made_from_it():
    """``predict``: the left map of ``forward`` (one computation, the left half alone) and ``right_from_left`` of it."""
    torch.manual_seed(0)
    net = StereoNet(StereoNetConfig("match", 0.5, 0.3)).eval()
    a, b = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    with torch.no_grad():
        out, both = net.predict(a, b), net(a, b)
    torch.testing.assert_close(out.disp_left, both.disp_left, rtol=0, atol=1e-4)
    assert torch.equal(out.disp_right, right_from_left(out.disp_left))


def test_shapes_bounds_and_parameter_count():
    net = StereoNet(StereoNetConfig("match", 1.0, 0.3))
    assert num_params(net) == 102_922
    assert num_params(StereoNet(StereoNetConfig("match", 0.5, 0.3))) < 60_000
    net.eval()
    for w, h in ((192, 96), (96, 48), (384, 192), (200, 104)):
        out = net.predict(torch.rand(2, 3, h, w), torch.rand(2, 3, h, w))
        for d in (out.disp_left, out.disp_right):
            assert d.shape == (2, 1, h, w) and d.dtype == torch.float32
            assert float(d.min()) >= 0 and float(d.max()) <= 0.3 * w + 1e-4
    assert levels(192, 0.3) == 15 and levels(384, 0.3) == 29  # the volume covers the same fraction of the width


def test_every_parameter_gets_a_gradient_and_nothing_is_nan():
    torch.manual_seed(0)
    net = StereoNet(StereoNetConfig("match", 0.5, 0.3)).train()
    left, right = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    out = net(left, right)
    loss = stereo_loss(left, right, out, LossConfig.plus(), "match").total
    assert torch.isfinite(loss)
    loss.backward()
    # the zero-initialised output layers give their inputs no gradient at step 0: take one step first
    torch.optim.SGD(net.parameters(), lr=0.1).step()
    net.zero_grad()
    stereo_loss(left, right, net(left, right), LossConfig.plus(), "match").total.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()
               or float(p.grad.abs().sum()) < 1e-9]
    assert not missing


@pytest.mark.parametrize("shape, words", [((1, 3, 30, 64), "multiples of 4"), ((1, 3, 32, 34), "multiples of 4"),
                                          ((1, 3, 32, 12), "fewer than 2 volume levels"),
                                          ((1, 1, 32, 64), "(B, 3, H, W)")])
def test_bad_input_shapes_are_named(shape, words):
    net = MatchNet(MatchConfig(0.5, 0.3))
    x = torch.rand(*shape)
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")):
        net(x, x)


def test_config_checks_and_divisor():
    with pytest.raises(ValueError, match="width"):
        MatchConfig(width=0)
    with pytest.raises(ValueError, match="max_disp"):
        StereoNetConfig("match", 1.0, 1.5)
    assert StereoNetConfig("match").divisor == match.DIVISOR == 4
    assert StereoNetConfig("siamese").divisor == 32


def _pairs(n: int, seed: int, w: int = 64, h: int = 32):
    """n pairs of smooth textures, each shifted by its own integer disparity in 2..6: (n, 3, h, w) each."""
    rng = np.random.default_rng(seed)
    ls, rs = [], []
    for i in range(n):
        d = int(rng.integers(2, 7))
        tex = _texture(h, w + 8, seed=seed * 1000 + i)
        ls.append(tex[:, :, :w])
        rs.append(tex[:, :, d:d + w])
    return torch.from_numpy(np.stack(ls)), torch.from_numpy(np.stack(rs))


def test_a_tiny_training_run_lowers_the_photometric_loss_on_a_held_out_pair():
    torch.manual_seed(0)
    net = StereoNet(StereoNetConfig("match", 0.5, 0.3))
    train_l, train_r = _pairs(16, seed=1)
    test_l, test_r = _pairs(4, seed=2)
    cfg = LossConfig.plus()

    def held_out():
        net.eval()
        with torch.no_grad():
            out = net.predict(test_l, test_r)
            return float(appearance_loss(test_l, reconstruct_left(test_r, out.disp_left), 0.0))

    before = held_out()
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    net.train()
    for step in range(40):
        i = torch.arange(4) + 4 * (step % 4)
        opt.zero_grad()
        stereo_loss(train_l[i], train_r[i], net(train_l[i], train_r[i]), cfg, "match").total.backward()
        opt.step()
        net.train()
    after = held_out()
    assert after < 0.7 * before, (before, after)
