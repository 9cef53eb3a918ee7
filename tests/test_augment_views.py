"""The augmentations a two-view network needs: the disparity shift (against a hand-shifted image) and the
per-view photometric jitter (identity when neutral, blur against OpenCV's, one view's change independent of
the other's, deterministic per pair)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from pipeline import augment
from pipeline.config import AugmentConfig


def test_shift_moves_the_right_view_left_by_whole_pixels_and_grows_every_disparity():
    left, right = torch.rand(4, 3, 8, 50), torch.rand(4, 3, 8, 50)
    cfg = AugmentConfig(shift=True, p_shift=1.0, shift_range=0.2)
    l2, r2 = augment.shift_disparity(left, right, [0, 1, 2, 3], 0, 0, cfg)
    assert l2 is left
    for b in range(4):  # right'(x) = right(x + s), the border column repeated: find s by hand
        s = next(k for k in range(11) if torch.equal(r2[b, :, :, :50 - k], right[b, :, :, k:]))
        assert 0 <= s <= 10 and torch.equal(r2[b, :, :, 50 - s:], right[b, :, :, -1:].expand(-1, -1, s))
    # a pair with disparity d (left(x) = right(x - d)) has disparity d + s after the shift
    tex = torch.rand(1, 3, 4, 80)
    left, right = tex[..., 0:50], tex[..., 3:53]  # right(x - 3) = tex(x) = left(x): d = 3
    _, r2 = augment.shift_disparity(left, right, [5], 0, 0, cfg)
    s = next(k for k in range(11) if torch.equal(r2[..., :50 - k], right[..., k:]))
    d = 3 + s
    assert torch.equal(left[..., d:50 - s], r2[..., :50 - s - d])  # left(x) = right'(x - d)


def test_shift_is_off_by_default_and_deterministic_per_pair():
    left, right = torch.rand(3, 3, 8, 40), torch.rand(3, 3, 8, 40)
    assert augment.shift_disparity(left, right, [0, 1, 2], 0, 0, AugmentConfig())[1] is right
    cfg = AugmentConfig(shift=True, p_shift=1.0, shift_range=0.25)
    a = augment.shift_disparity(left, right, [0, 1, 2], 4, 7, cfg)[1]
    b = augment.shift_disparity(left[[2]], right[[2]], [2], 4, 7, cfg)[1]
    assert torch.equal(a[2:], b)  # the same pair gets the same shift whatever batch it is in


def test_neutral_view_jitter_is_the_identity_and_off_by_default():
    left, right = torch.rand(3, 3, 16, 20), torch.rand(3, 3, 16, 20)
    assert augment.jitter_views(left, right, [0, 1, 2], 0, 0, AugmentConfig())[0] is left
    neutral = AugmentConfig(views=True, p_views=1.0, view_gain=(1, 1), view_gamma=(1, 1), view_colour=(1, 1),
                            vignette=0.0, noise=0.0, blur=0.0)
    a, b = augment.jitter_views(left, right, [0, 1, 2], 0, 0, neutral)
    assert torch.equal(a, left) and torch.equal(b, right)


def test_blur_equals_opencv_gaussian_blur():
    x = torch.rand(3, 3, 16, 20)
    sigma = torch.tensor([0.5, 1.0, 2.0])
    y = augment._gaussian_blur(x, sigma)
    for i in range(3):
        want = cv2.GaussianBlur(x[i].permute(1, 2, 0).numpy(), (5, 5), float(sigma[i]),
                                borderType=cv2.BORDER_REPLICATE)
        np.testing.assert_allclose(y[i].permute(1, 2, 0).numpy(), want, atol=1e-6)


def test_each_view_gets_its_own_gain_and_the_draw_is_deterministic():
    grey = torch.full((8, 3, 16, 20), 0.5)
    gain_only = AugmentConfig(views=True, p_views=1.0, view_gain=(0.5, 1.5), view_gamma=(1, 1), view_colour=(1, 1),
                              vignette=0.0, noise=0.0, blur=0.0)
    a, b = augment.jitter_views(grey, grey, range(8), 0, 0, gain_only)
    ratio = a.mean(dim=(1, 2, 3)) / b.mean(dim=(1, 2, 3))
    assert float((ratio - 1).abs().max()) > 0.1  # the two views differ
    assert float(a.min()) >= 0.25 - 1e-6 and float(a.max()) <= 0.75 + 1e-6
    a2, _ = augment.jitter_views(grey, grey, range(8), 0, 0, gain_only)
    assert torch.equal(a, a2)
    full = AugmentConfig(views=True, p_views=1.0)
    x = torch.rand(2, 3, 16, 20)
    a, b = augment.jitter_views(x, x, [3, 4], 1, 0, full)
    assert float(a.min()) >= 0 and float(a.max()) <= 1 and not torch.equal(a, b)


@pytest.mark.parametrize("step", ["views", "shift"])
def test_training_sees_the_augmentations_only_where_asked(step):
    """The train loop feeds jitter to the network only and the shifted pair to both network and loss."""
    from pipeline.stages import train_loop

    seen = {}

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.p = torch.nn.Parameter(torch.tensor(1.0))

        def forward(self, left, right):
            seen["net"] = (left.clone(), right.clone())
            d = torch.full_like(left[:, :1], 2.0) * self.p
            from models.stereo import StereoOutput
            return StereoOutput(d, d)

    def fake_loss(left, right, out, cfg, arch):
        seen["loss"] = (left.clone(), right.clone())
        from models.losses import LossTerms
        z = out.disp_left.mean() * 0
        return LossTerms(z + out.disp_left.mean(), z, z, z, z)

    monkey = pytest.MonkeyPatch()
    import models.losses
    monkey.setattr(models.losses, "stereo_loss", fake_loss)
    try:
        x = (torch.rand(2, 2, 3, 8, 16) * 255).to(torch.uint8)
        loader = [(torch.arange(2), x[:, 0], x[:, 1])]
        cfg = AugmentConfig(flip=False, colour=False, views=step == "views", p_views=1.0, shift=step == "shift",
                            p_shift=1.0, shift_range=0.5)
        net = Net()
        train_loop.train_one_epoch(net, loader, torch.optim.SGD(net.parameters(), lr=0.0), torch.device("cpu"),
                                   train_loop.StepSettings(None, "siamese", cfg, 0), epoch=0, progress=False)
    finally:
        monkey.undo()
    (nl, nr), (ll, lr) = seen["net"], seen["loss"]
    clean_l, clean_r = x[:, 0].float() / 255, x[:, 1].float() / 255
    torch.testing.assert_close(ll, clean_l)
    if step == "views":
        torch.testing.assert_close(lr, clean_r)
        assert not torch.equal(nl, ll)
    else:
        assert not torch.equal(lr, clean_r)
        torch.testing.assert_close(nr, lr)


def _labels_hold(left, right, labels):
    """Every finite label matches by hand: left(x) = right(x - L(x)), right(x) = left(x + R(x)); the count."""
    n = 0
    for b in range(left.shape[0]):
        for view, (ref, tgt, sign) in enumerate(((left, right, -1), (right, left, +1))):
            lab = labels[b, view]
            ys, xs = torch.nonzero(torch.isfinite(lab), as_tuple=True)
            cols = xs + sign * lab[ys, xs].round().long()
            assert lab[ys, xs].eq(lab[ys, xs].round()).all() and ((cols >= 0) & (cols < lab.shape[1])).all()
            assert torch.equal(ref[b][:, ys, xs], tgt[b][:, ys, cols])
            n += len(xs)
    return n


def test_proxy_labels_follow_the_flip_and_the_shift_of_their_pairs():
    b, h, w = 8, 4, 40
    tex = torch.rand(b, 3, h, w + 12)
    d = torch.arange(3, 3 + b)  # pair k has disparity d[k]: left(x) = tex(x) = right(x - d)
    left = tex[..., :w].clone()
    right = torch.stack([tex[k, :, :, d[k]:d[k] + w] for k in range(b)])
    x = torch.arange(w).view(1, w).expand(h, w)
    labels = torch.stack([torch.stack([torch.where(x - d[k] >= 0, d[k] * 1.0, torch.nan),
                                       torch.where(x + d[k] <= w - 1, d[k] * 1.0, torch.nan)]) for k in range(b)])
    assert _labels_hold(left, right, labels) > 0
    cfg = AugmentConfig(flip=True, colour=False, shift=True, p_shift=1.0, shift_range=0.2)
    idx = list(range(b))
    flipped = augment.sample_params(idx, 0, 3, cfg).flip
    assert 0 < int(flipped.sum()) < b  # both cases present
    l2, r2 = augment.augment_batch(left, right, idx, 0, 3, cfg)
    l2, r2 = augment.shift_disparity(l2, r2, idx, 0, 3, cfg)
    lab2 = augment.augment_labels(labels, idx, 0, 3, cfg)
    assert _labels_hold(l2, r2, lab2) > 0.8 * torch.isfinite(labels).sum()  # the border lost, the rest kept
    s = torch.from_numpy(augment.shifts(idx, 0, 3, cfg, w))
    assert s.gt(0).sum() >= b // 2
    assert torch.equal(torch.nanmean(lab2[:, 0].flatten(1), 1), d + s.float())  # every disparity grew by s
    assert augment.augment_labels(labels, idx, 0, 3, AugmentConfig(flip=False)) is labels
    with pytest.raises(ValueError, match="labels must be"):
        augment.augment_labels(labels[:, :1], idx, 0, 3, cfg)


def test_zoom_crops_one_window_of_both_views_and_scales_every_disparity():
    w, h, d = 64, 32, 4
    noise = np.random.default_rng(0).random((h, w + 16, 3)).astype(np.float32)
    tex = torch.from_numpy(cv2.GaussianBlur(noise, (0, 0), 2.0)).permute(2, 0, 1)[None]  # smooth: bilinear is exact
    left, right = tex[..., 0:w], tex[..., d:d + w]  # right(x - d) = left(x)
    cfg = AugmentConfig(zoom=True, p_zoom=1.0, zoom_range=(1.5, 2.0))
    l2, r2 = augment.zoom(left, right, [3], 1, 0, cfg)
    s, ox, oy = (float(a[0]) for a in augment.zooms([3], 1, 0, cfg))
    assert 1.5 <= s <= 2.0
    # independent reference: OpenCV's inverse affine map, output pixel u -> input (u + 0.5) / s + x0 - 0.5
    x0 = w / 2 * (1 + ox * (1 - 1 / s)) - w / (2 * s)
    y0 = h / 2 * (1 + oy * (1 - 1 / s)) - h / (2 * s)
    m = np.array([[1 / s, 0, 0.5 / s + x0 - 0.5], [0, 1 / s, 0.5 / s + y0 - 0.5]])
    ref = cv2.warpAffine(left[0].permute(1, 2, 0).numpy(), m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REPLICATE)
    assert np.abs(l2[0].permute(1, 2, 0).numpy() - ref).max() < 0.01
    # the zoomed pair's disparity is s * d: the right view warped by it gives the left view back
    from models.warp import reconstruct_left
    inner = (..., slice(4, -4), slice(int(s * d) + 4, -4))

    def err(disp):
        return (reconstruct_left(r2, torch.full((1, 1, h, w), float(disp))) - l2)[inner].abs().mean().item()

    assert err(s * d) < 0.1 * err(d) and err(s * d) < 2e-3


def test_zoom_is_off_by_default_out_of_the_training_key_and_not_with_proxy_labels():
    from pipeline.config import TrainConfig
    from pipeline.errors import SiamdepthError
    left, right = torch.rand(2, 3, 8, 16), torch.rand(2, 3, 8, 16)
    assert augment.zoom(left, right, [0, 1], 0, 0, AugmentConfig())[0] is left
    assert "zoom" not in TrainConfig().key_params()["augment"]
    on = TrainConfig(augment=AugmentConfig(zoom=True))
    assert on.key_params()["augment"]["zoom_range"] == [1.0, 2.0]
    with pytest.raises(SiamdepthError, match="proxy"):
        TrainConfig(augment=AugmentConfig(zoom=True), proxy="SGBM").validate()
    with pytest.raises(SiamdepthError, match="zoom_range"):
        TrainConfig(augment=AugmentConfig(zoom=True, zoom_range=(0.5, 2.0))).validate()
