"""Evaluation SSIM against skimage.metrics.structural_similarity (Gaussian sigma 1.5, population covariance)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from models.ssim import gaussian_window, ssim, ssim_map


def _textured_pairs(b=3, h=48, w=64, seed=0):
    """Realistic-ish pairs: a smooth multi-scale random texture, and a sub-pixel-shifted, noisy, darker version."""
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for _ in range(b):
        img = np.zeros((h, w, 3), np.float64)
        for sigma, amp in ((6.0, 0.6), (2.0, 0.3), (0.7, 0.1)):
            img += amp * cv2.GaussianBlur(rng.standard_normal((h, w, 3)), (0, 0), sigma)
        img = (img - img.min()) / (img.max() - img.min())
        shift = rng.uniform(0.5, 3.0)
        m = np.float32([[1, 0, shift], [0, 1, 0]])
        moved = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        other = np.clip(0.9 * moved + 0.03 * rng.standard_normal((h, w, 3)), 0, 1)
        xs.append(img.transpose(2, 0, 1))
        ys.append(other.transpose(2, 0, 1))
    return np.stack(xs), np.stack(ys)  # (B, 3, H, W) float64


def _skimage(a, b):
    return structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                 data_range=1.0, channel_axis=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_skimage_per_image_in_a_batch(dtype):
    x, y = _textured_pairs()
    got = ssim(torch.from_numpy(x).to(dtype), torch.from_numpy(y).to(dtype))
    assert got.shape == (3,) and got.dtype == dtype
    ref = np.array([_skimage(x[i], y[i]) for i in range(3)])
    assert 0.2 < ref.min() and ref.max() < 0.95  # a non-trivial range of similarities
    np.testing.assert_allclose(got.numpy(), ref, atol=1e-3 if dtype == torch.float32 else 1e-9)
    # batching does not mix images
    single = ssim(torch.from_numpy(x[1:2]).to(dtype), torch.from_numpy(y[1:2]).to(dtype))
    torch.testing.assert_close(single, got[1:2])


def test_map_matches_skimage_full_map_after_cropping():
    x, y = _textured_pairs(b=1, h=32, w=40, seed=1)
    m = ssim_map(torch.from_numpy(x), torch.from_numpy(y))
    assert m.shape == (1, 3, 22, 30)  # 5 px cropped per border (11x11 window)
    _, full = structural_similarity(x[0], y[0], gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                    data_range=1.0, channel_axis=0, full=True)
    np.testing.assert_allclose(m[0].numpy(), full[:, 5:-5, 5:-5], atol=1e-9)


def test_identical_images_and_window():
    x, _ = _textured_pairs(b=2, seed=2)
    t = torch.from_numpy(x).float()
    torch.testing.assert_close(ssim(t, t), torch.ones(2))
    g = gaussian_window()
    assert g.shape == (11,) and g.sum().item() == pytest.approx(1.0)
    assert g[5] / g[0] == pytest.approx(np.exp(0.5 * 25 / 1.5**2))


def test_bf16_autocast_and_inputs_are_handled_in_float32():
    x, y = _textured_pairs(b=2, seed=3)
    tx, ty = torch.from_numpy(x).float(), torch.from_numpy(y).float()
    ref = ssim(tx, ty)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = ssim(tx, ty)
    torch.testing.assert_close(got, ref)
    assert ssim(tx.bfloat16(), ty.bfloat16()).dtype == torch.float32


def test_bad_inputs():
    with pytest.raises(ValueError, match=r"\(1, 3, 10, 40\)"):
        ssim(torch.rand(1, 3, 10, 40), torch.rand(1, 3, 10, 40))
    with pytest.raises(ValueError, match="one shape"):
        ssim(torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 17))
    with pytest.raises(ValueError, match="one shape"):
        ssim(torch.rand(3, 16, 16), torch.rand(3, 16, 16))
    with pytest.raises(ValueError, match="floating"):
        ssim(torch.zeros(1, 3, 16, 16, dtype=torch.uint8), torch.zeros(1, 3, 16, 16, dtype=torch.uint8))
