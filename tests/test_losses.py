"""Eq. 1-3 losses and the plus terms, against hand-built stereo pairs, hand-computed values and skimage."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from models.losses import (
    LossConfig,
    appearance_loss,
    box_mean3,
    edge_aware_smoothness,
    lr_consistency,
    lr_consistency_right,
    proxy_loss,
    ssim_dissimilarity,
    stereo_loss,
)
from models.stereo import StereoOutput
from models.warp import reconstruct_left, reconstruct_right


def _shifted_pair(d=2, b=2, h=8, w=32, seed=0, band=None):
    """A left texture and its right view for a constant integer disparity d: right[x - d] = left[x].
    Both image borders are a constant 0.5 band (default d + 1 wide), so border-clamped samples are exact too."""
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(b, 3, h, w, generator=g)
    band = d + 1 if band is None else band
    left[..., :band] = 0.5
    left[..., w - band :] = 0.5
    right = torch.roll(left, shifts=-d, dims=-1)
    return left, right


def _const(value, b=2, h=8, w=32):
    return torch.full((b, 1, h, w), float(value))


def _random_case(seed=1, b=2, h=16, w=32):
    g = torch.Generator().manual_seed(seed)
    left, right = torch.rand(b, 3, h, w, generator=g), torch.rand(b, 3, h, w, generator=g)
    out = StereoOutput(1 + 4 * torch.rand(b, 1, h, w, generator=g), 1 + 4 * torch.rand(b, 1, h, w, generator=g))
    return left, right, out


def test_paper_loss_is_zero_for_the_true_disparity_of_a_shifted_pair():
    left, right = _shifted_pair(d=2)
    terms = stereo_loss(left, right, StereoOutput(_const(2), _const(2)), LossConfig.paper(), "siamese")
    assert terms.l_l.item() == 0 and terms.l_r.item() == 0 and terms.l_c.item() == 0
    assert terms.total.item() == 0
    # a wrong disparity (or the wrong sign) is penalised
    wrong = stereo_loss(left, right, StereoOutput(_const(3), _const(3)), LossConfig.paper(), "siamese")
    assert wrong.l_l.item() > 0.05 and wrong.l_r.item() > 0.05
    flipped_sign = appearance_loss(left, reconstruct_right(right, _const(2)))
    assert flipped_sign.item() > 0.05


def test_l1_hand_computed_tiny_case():
    left = torch.tensor([0.1, 0.2, 0.3, 0.4]).view(1, 1, 1, 4).expand(1, 1, 2, 4)
    right = torch.tensor([0.5, 0.0, 0.9, 0.3]).view(1, 1, 1, 4).expand(1, 1, 2, 4)
    # I_l*(x) = I_r(x - 0.5): [r0 (clamped), (r0+r1)/2, (r1+r2)/2, (r2+r3)/2] = [0.5, 0.25, 0.45, 0.6]
    # |I_l - I_l*| = [0.4, 0.05, 0.15, 0.2] -> mean 0.2
    terms = stereo_loss(left, right, StereoOutput(torch.full((1, 1, 2, 4), 0.5)), LossConfig.paper(), "basic")
    assert terms.l_l.item() == pytest.approx(0.2, abs=1e-6)
    assert terms.total.item() == pytest.approx(0.2, abs=1e-6)
    assert terms.l_r.item() == 0 and terms.l_c.item() == 0 and terms.smooth.item() == 0


def test_consistency_zero_on_consistent_maps_and_positive_otherwise():
    # constant (fronto-parallel) disparity, same in both views
    assert lr_consistency(_const(3), _const(3)).item() == 0
    # slanted plane D_l(x) = b x; the right pixel x_r = (1 - b) x sees it with D_r(x_r) = b x_r / (1 - b)
    w, b = 32, 0.1
    x = torch.arange(w, dtype=torch.float32).view(1, 1, 1, w).expand(2, 1, 8, w)
    d_l, d_r = b * x, b * x / (1 - b)
    assert lr_consistency(d_l, d_r).item() < 1e-5
    # inconsistent pairs
    assert lr_consistency(_const(3), _const(5)).item() == pytest.approx(2.0)
    assert lr_consistency(d_l, d_l).item() > 0.1  # D_r = D_l is not consistent for a slanted plane
    assert lr_consistency(d_l, b * x / (1 + b)).item() > 0.1  # the opposite sign convention's D_r
    # the mirrored term is the same measure with the views swapped by a horizontal flip
    torch.testing.assert_close(
        lr_consistency_right(d_l, d_r + 0.3 * torch.sin(x)), lr_consistency((d_r + 0.3 * torch.sin(x)).flip(-1),
                                                                             d_l.flip(-1))
    )


def test_eq2_weights_compose_the_terms():
    left, right, out = _random_case()
    t = stereo_loss(left, right, out, LossConfig.paper(), "siamese")
    l_l = (left - reconstruct_left(right, out.disp_left)).abs().mean()
    l_r = (right - reconstruct_right(left, out.disp_right)).abs().mean()
    torch.testing.assert_close(t.l_l, l_l)
    torch.testing.assert_close(t.l_r, l_r)
    torch.testing.assert_close(t.l_c, lr_consistency(out.disp_left, out.disp_right))
    w = left.shape[-1]
    # l_c is reported in pixels and enters the total as a fraction of the width (lc_units="width")
    torch.testing.assert_close(t.total, 0.5 * l_l + 0.5 * l_r + 1.0 * t.l_c / w)
    assert t.l_c.item() > 0 and t.smooth.item() == 0
    custom = stereo_loss(left, right, out, LossConfig(alpha_l=2.0, alpha_r=0.0, alpha_c=0.25), "siamese")
    torch.testing.assert_close(custom.total, 2.0 * l_l + 0.25 * t.l_c / w)
    px = stereo_loss(left, right, out, LossConfig(lc_units="pixels"), "siamese")
    torch.testing.assert_close(px.l_c, t.l_c)
    torch.testing.assert_close(px.total, 0.5 * l_l + 0.5 * l_r + 1.0 * t.l_c)
    with pytest.raises(ValueError, match="lc_units"):
        LossConfig(lc_units="mm")
    # basic: Eq. 1 only, D_r ignored even if given
    basic = stereo_loss(left, right, out, LossConfig.paper(), "basic")
    torch.testing.assert_close(basic.total, l_l)
    assert basic.l_r.item() == 0 and basic.l_c.item() == 0
    d = t.to_dict()
    assert set(d) == {"total", "l_l", "l_r", "l_c", "smooth"} and isinstance(d["total"], float)


def test_plus_terms_are_switchable():
    left, right, out = _random_case(seed=2)
    paper = stereo_loss(left, right, out, LossConfig.paper(), "siamese")
    off = LossConfig.plus(ssim_alpha=0.0, smooth_weight=0.0, scales=1, lr_symmetric=False)
    assert off == LossConfig.paper()
    plus = LossConfig.plus()
    assert (plus.ssim_alpha, plus.smooth_weight, plus.scales, plus.lr_symmetric) == (0.85, 0.1, 4, True)
    # SSIM on: appearance = 0.85 * SSIM term + 0.15 * L1
    t = stereo_loss(left, right, out, LossConfig(ssim_alpha=0.85), "siamese")
    rec = reconstruct_left(right, out.disp_left)
    expect = 0.85 * ssim_dissimilarity(left, rec).mean() + 0.15 * (left - rec).abs().mean()
    torch.testing.assert_close(t.l_l, expect)
    torch.testing.assert_close(t.l_c, paper.l_c)
    # smoothness: reported, and added with its weight; weight 0 -> no effect on the total
    s1 = stereo_loss(left, right, out, LossConfig(smooth_weight=0.1), "siamese")
    expect_smooth = 0.5 * (edge_aware_smoothness(out.disp_left, left) + edge_aware_smoothness(out.disp_right, right))
    torch.testing.assert_close(s1.smooth, expect_smooth)
    torch.testing.assert_close(s1.total, paper.total + 0.1 * s1.smooth)
    s0 = stereo_loss(left, right, out, LossConfig(smooth_weight=0.0), "siamese")
    assert s0.smooth.item() == 0 and s0.total.item() == paper.total.item()
    # basic + smoothness: l_l + w * smooth(D_l)
    b = stereo_loss(left, right, out, LossConfig(smooth_weight=0.5), "basic")
    torch.testing.assert_close(b.total, paper.l_l + 0.5 * edge_aware_smoothness(out.disp_left, left))
    # symmetric consistency
    sym = stereo_loss(left, right, out, LossConfig(lr_symmetric=True), "siamese")
    torch.testing.assert_close(
        sym.l_c, 0.5 * (paper.l_c + lr_consistency_right(out.disp_left, out.disp_right))
    )


def test_multiscale_rescales_disparity_to_each_scale():
    left, right = _shifted_pair(d=4, h=16, w=64, band=8)  # band >= d + coarsest factor
    out = StereoOutput(_const(4, h=16, w=64), _const(4, h=16, w=64))
    t = stereo_loss(left, right, out, LossConfig(scales=3), "siamese")
    assert t.l_l.item() < 1e-6 and t.l_r.item() < 1e-6  # true disparity at 1/1, 1/2, 1/4 size
    wrong = stereo_loss(left, right, StereoOutput(_const(8, h=16, w=64), _const(8, h=16, w=64)),
                        LossConfig(scales=3), "siamese")
    assert wrong.l_l.item() > 0.02
    # consistency is reported in full-resolution pixels at every scale
    inc = stereo_loss(left, right, StereoOutput(_const(3, h=16, w=64), _const(5, h=16, w=64)),
                      LossConfig(scales=3), "siamese")
    assert inc.l_c.item() == pytest.approx(2.0, abs=1e-5)
    with pytest.raises(ValueError, match="scales=4"):
        stereo_loss(left[..., :12, :], right[..., :12, :], StereoOutput(_const(1, h=12, w=64), _const(1, h=12, w=64)),
                    LossConfig(scales=4), "siamese")


def test_training_ssim_term_matches_skimage_3x3_uniform_in_the_interior():
    g = torch.Generator().manual_seed(3)
    x = torch.rand(1, 3, 12, 16, generator=g, dtype=torch.float64)
    y = (x + 0.2 * torch.rand(1, 3, 12, 16, generator=g, dtype=torch.float64)).clamp(0, 1)
    ours = ssim_dissimilarity(x, y)[0].numpy()
    _, s = structural_similarity(x[0].numpy(), y[0].numpy(), win_size=3, gaussian_weights=False,
                                 use_sample_covariance=False, data_range=1.0, channel_axis=0, full=True)
    ref = np.clip((1 - s) / 2, 0, 1)
    np.testing.assert_allclose(ours[:, 1:-1, 1:-1], ref[:, 1:-1, 1:-1], atol=1e-6)  # padding differs at borders
    assert ssim_dissimilarity(x, x).abs().max().item() < 1e-6


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("channels_last", [False, True])
def test_box_mean3_equals_avg_pool_bit_for_bit_values_and_gradients(dtype, channels_last):
    g = torch.Generator().manual_seed(5)
    x = torch.rand(2, 5, 17, 30, generator=g, dtype=dtype)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    grad = torch.randn(2, 5, 15, 28, generator=g, dtype=dtype)
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    ref, ours = torch.nn.functional.avg_pool2d(a, 3, 1), box_mean3(b)
    assert torch.equal(ours, ref)  # the same sums in the same order, not merely close
    ref.backward(grad)
    ours.backward(grad)
    assert torch.equal(b.grad, a.grad)
    assert ours[0, 0, 0, 0].item() == pytest.approx(x[0, 0, :3, :3].mean().item(), rel=1e-6)
    assert torch.autograd.gradcheck(box_mean3, (torch.rand(1, 2, 4, 5, dtype=torch.float64, requires_grad=True),))
    with pytest.raises(ValueError, match="H, W >= 3"):
        box_mean3(torch.zeros(1, 1, 2, 8))


def test_one_plus_adaptation_step_is_unchanged_by_the_box_filter(monkeypatch):
    """The plus loss's SSIM with ``box_mean3`` trains exactly as it did with ``F.avg_pool2d``: the same weights
    after several Adam steps, bit for bit (no adapted figure or cache key moves)."""
    import models.losses as losses
    from models.stereo import StereoNet, StereoNetConfig

    g = torch.Generator().manual_seed(6)
    left = torch.rand(2, 3, 32, 64, generator=g)
    right = torch.roll(left, -2, dims=-1)

    def weights_after_steps() -> list[torch.Tensor]:
        torch.manual_seed(0)
        net = StereoNet(StereoNetConfig(arch="siamese", width=0.125)).train()
        opt = torch.optim.Adam(net.parameters(), 1e-3)
        for _ in range(3):
            total = stereo_loss(left, right, net(left, right), LossConfig.plus(), "siamese").total
            opt.zero_grad()
            total.backward()
            opt.step()
        return [p.detach().clone() for p in net.parameters()]

    ours = weights_after_steps()
    monkeypatch.setattr(losses, "box_mean3", lambda x: torch.nn.functional.avg_pool2d(x, 3, 1))
    ref = weights_after_steps()
    assert all(torch.equal(p, q) for p, q in zip(ours, ref, strict=True))


def test_smoothness_is_scale_free_and_edge_aware():
    g = torch.Generator().manual_seed(4)
    d = 1 + torch.rand(2, 1, 8, 16, generator=g)
    img = torch.rand(2, 3, 8, 16, generator=g)
    assert edge_aware_smoothness(_const(3, h=8, w=16), img).item() == 0
    torch.testing.assert_close(edge_aware_smoothness(5 * d, img), edge_aware_smoothness(d, img))
    step = torch.ones(1, 1, 8, 16)
    step[..., 8:] = 2.0
    flat = torch.full((1, 3, 8, 16), 0.5)
    edge = flat.clone()
    edge[..., 8:] = 1.0  # an image edge where the disparity steps
    assert edge_aware_smoothness(step, edge).item() < 0.7 * edge_aware_smoothness(step, flat).item()


def test_loss_runs_in_float32_under_bf16_autocast():
    left, right, out = _random_case(seed=5)
    ref = stereo_loss(left, right, out, LossConfig.plus(), "siamese")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = stereo_loss(left, right, out, LossConfig.plus(), "siamese")
    assert got.total.dtype == torch.float32
    torch.testing.assert_close(got.total, ref.total)


def test_bad_inputs_and_configs():
    left, right, out = _random_case()
    with pytest.raises(ValueError, match="arch"):
        stereo_loss(left, right, out, LossConfig(), "mono")
    with pytest.raises(ValueError, match="disp_right"):
        stereo_loss(left, right, StereoOutput(out.disp_left, None), LossConfig(), "siamese")
    with pytest.raises(ValueError, match=r"\(2, 1, 16, 31\)"):
        stereo_loss(left, right, StereoOutput(out.disp_left[..., :31], None), LossConfig(), "basic")
    with pytest.raises(ValueError, match="one shape"):
        stereo_loss(left, right[..., :16], out, LossConfig(), "basic")
    for bad in (dict(alpha_l=-1), dict(ssim_alpha=1.5), dict(scales=0), dict(scales=1.5), dict(smooth_weight=-0.1)):
        with pytest.raises(ValueError):
            LossConfig(**bad)


def test_proxy_loss_is_the_mean_l1_over_labelled_pixels_as_a_fraction_of_the_width():
    b, h, w = 2, 4, 8
    d_l, d_r = _const(3.0, b, h, w), _const(10.0, b, h, w)
    proxy = torch.full((b, 2, h, w), float("nan"))
    proxy[0, 0, 0, :2] = 5.0  # |3 - 5| = 2 at two pixels
    proxy[1, 0, 3, 7] = 2.0  # |3 - 2| = 1 at one: left mean (2 + 2 + 1) / 3
    proxy[:, 1] = 10.0  # the right map matches its labels everywhere
    left_mean = 5.0 / 3.0
    assert proxy_loss(d_l, d_r, proxy).item() == pytest.approx((left_mean + 0.0) / 2 / w)
    assert proxy_loss(d_l, None, proxy).item() == pytest.approx(left_mean / w)  # basic: the left map alone
    none = torch.full((b, 2, h, w), float("nan"))
    assert proxy_loss(d_l, d_r, none).item() == 0.0  # no labels: no term, not NaN


def test_proxy_loss_pulls_only_labelled_pixels_towards_their_labels():
    b, h, w = 1, 4, 8
    d_l = _const(3.0, b, h, w).requires_grad_()
    proxy = torch.full((b, 2, h, w), float("nan"))
    proxy[0, 0, 1, 2], proxy[0, 0, 2, 5] = 6.0, 1.0
    proxy_loss(d_l, None, proxy).backward()
    g = d_l.grad[0, 0]
    assert g[1, 2] < 0 < g[2, 5]  # descent raises the first towards 6, lowers the second towards 1
    assert torch.count_nonzero(g) == 2 and torch.isfinite(g).all()
    with pytest.raises(ValueError, match="proxy must be"):
        proxy_loss(d_l, None, torch.zeros(b, 1, h, w))


def test_the_occlusion_mask_leaves_out_what_the_other_view_cannot_see():
    """A random texture shifted by 3 px, at the true maps: the left view's 3 leftmost columns (their match is out
    of view) and the right view's 3 rightmost are masked; the masked appearance loss is the mean over the rest,
    and the loss with the mask on is the plain loss over the visible pixels only (0 here: the true maps)."""
    from models.losses import LossConfig, appearance_loss, stereo_loss, visible_masks
    from models.stereo import StereoOutput

    torch.manual_seed(0)
    base = torch.rand(1, 3, 8, 35)
    left, right = base[..., :32], base[..., 3:35]  # left(x) = base(x) = right(x - 3): disparity 3
    d = torch.full((1, 1, 8, 32), 3.0)
    m_l, m_r = visible_masks(d, d)
    assert (m_l[..., :3] == 0).all() and (m_l[..., 3:] == 1).all()
    assert (m_r[..., -3:] == 0).all() and (m_r[..., :-3] == 1).all()
    err = torch.rand(1, 3, 8, 32)
    want = err[..., 3:].mean()
    assert torch.allclose(appearance_loss(err, torch.zeros_like(err), 0.0, m_l), want)
    cfg = LossConfig.plus(occlusion_mask=True, scales=1, smooth_weight=0.0, ssim_alpha=0.0)  # L1: exact zeros
    on = stereo_loss(left, right, StereoOutput(d, d), cfg, "match")
    off = stereo_loss(left, right, StereoOutput(d, d), LossConfig.plus(scales=1, smooth_weight=0.0, ssim_alpha=0.0),
                      "match")
    assert on.l_l < 1e-6 and on.l_r < 1e-6 and off.l_l > 1e-3  # the border columns cost only without the mask


def test_the_mask_switch_changes_no_training_key_while_off():
    from pipeline.config import load_config

    assert "occlusion_mask" not in load_config("cpu-match").key_params()["loss"]
    on = load_config("cpu-match", sets={"loss.occlusion_mask": True}).key_params()["loss"]
    assert on["occlusion_mask"] is True


def test_census_transform_against_a_direct_loop_and_its_distance():
    from models.losses import census_distance, census_transform

    rng = np.random.default_rng(0)
    img = torch.from_numpy(rng.random((1, 3, 6, 7))).float()
    t = census_transform(img, radius=1).numpy()[0]
    grey = (0.299 * img[0, 0] + 0.587 * img[0, 1] + 0.114 * img[0, 2]).numpy() * 255
    pad = np.pad(grey, 1, mode="edge")
    for y in range(6):
        for x in range(7):
            for k, (dy, dx) in enumerate((i, j) for i in range(3) for j in range(3)):
                d = pad[y + dy, x + dx] - grey[y, x]
                assert t[k, y, x] == pytest.approx(d / np.sqrt(0.81 + d * d), rel=1e-4, abs=1e-5)
    big = torch.from_numpy(rng.random((2, 3, 16, 20))).float()
    assert census_distance(big, big).abs().max() == 0
    shifted = (big * 0.8 + 0.1).clamp(0, 1)  # a gain and an offset of one view: nearly the same pattern ...
    other = torch.from_numpy(rng.random((2, 3, 16, 20))).float()  # ... unlike another texture
    assert census_distance(big, shifted).mean() < 0.2 * census_distance(big, other).mean()
    assert census_distance(big, other).shape == (2, 1, 16, 20)


def test_census_share_of_the_appearance_term_and_the_key():
    import dataclasses

    from models.losses import appearance_loss, census_distance
    from pipeline.config import load_config

    rng = np.random.default_rng(1)
    a, b = (torch.from_numpy(rng.random((1, 3, 8, 8))).float() for _ in range(2))
    base = appearance_loss(a, b, 0.85)
    mixed = appearance_loss(a, b, 0.85, census=0.25)
    assert mixed.item() == pytest.approx(0.25 * census_distance(a, b).mean().item() + 0.75 * base.item(), rel=1e-6)
    with pytest.raises(ValueError, match="census"):
        LossConfig(census=1.5)
    cfg = load_config("cpu-match")
    assert "census" not in cfg.key_params()["loss"]  # off: the runs made before it keep their keys
    on = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, census=0.5))
    assert on.key_params()["loss"]["census"] == 0.5
