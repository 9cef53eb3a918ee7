"""Image-space phenomena: small pure functions on linear RGB images ``(H, W, 3)`` float32.

They act on what the camera records, never on the geometry: the ground truth stays the disparity of the sharp,
haze-free rectified frame (``render.render_ideal_pair``). Strengths come from ``SceneParams.phenomena``
(``phenomena.py``); the numbers and why: ``docs/synthetic.md``.
"""
from __future__ import annotations

import cv2
import numpy as np

DEFOCUS_LEVELS = (0.0, 0.6, 1.2, 2.4, 4.8)  # Gaussian sigmas (px) the defocus blends between
MAX_MOTION_SAMPLES = 9
SMOKE_RAMP = 1.5  # noise standard deviations from no smoke to the densest: soft, wispy edges


def haze(rgb: np.ndarray, density: np.ndarray, strength: float, colour) -> np.ndarray:
    """Smoke / haze: ``rgb * (1 - a) + colour * a`` with ``a = strength * density``.

    ``density (H, W)`` in [0, 1]; where it is 1, contrast (the standard deviation of the image) drops by the
    factor ``1 - strength`` and the image moves toward the smoke's radiance ``colour`` (linear RGB)."""
    a = (np.float32(strength) * density.astype(np.float32))[..., None]
    return rgb * (1 - a) + np.asarray(colour, np.float32) * a


def periodic_noise(rng: np.random.Generator, size: int, cell: float) -> np.ndarray:
    """Zero-mean, unit-std smooth noise ``(size, size)`` float32 that tiles (Gaussian-filtered in Fourier
    space), features about ``cell`` px wide: sampled with ``cv2.BORDER_WRAP`` it drifts without edges."""
    f = np.fft.fftfreq(size)
    k2 = f[:, None] ** 2 + f[None, :] ** 2
    spec = np.fft.fft2(rng.standard_normal((size, size))) * np.exp(-2 * (np.pi * cell / 2.5) ** 2 * k2)
    n = np.fft.ifft2(spec).real
    return ((n - n.mean()) / (n.std() + 1e-12)).astype(np.float32)


def smoke_density(tiles: np.ndarray, offsets, threshold: float, shape: tuple[int, int], sub: int = 4) -> np.ndarray:
    """Smoke density ``(H, W)`` in [0, 1]: the mean of the drifting noise ``tiles (2, N, N)`` sampled at
    pixel ``+ offsets[i]`` (px, wrapped), soft-thresholded at ``threshold`` (a higher one: less smoke).
    Computed on a grid ``sub`` times coarser and resized (the smoke is smooth: 16x fewer samples)."""
    h, w = shape
    hs, ws = -(-h // sub), -(-w // sub)
    sx, sy = w / ws, h / hs  # coarse pixel j covers canvas (j + 0.5) s - 0.5, as cv2.resize maps it back
    n = sum(cv2.warpAffine(t, np.float32([[sx, 0, 0.5 * sx - 0.5 + o[0]], [0, sy, 0.5 * sy - 0.5 + o[1]]]),
                           (ws, hs), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_WRAP)
            for t, o in zip(tiles, offsets, strict=True)) / np.sqrt(len(tiles))
    coarse = np.clip((n - np.float32(threshold)) / np.float32(SMOKE_RAMP), 0, 1)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)


def blur_circle(depth: np.ndarray, aperture_mm: float, focus_mm: float, focal_px: float) -> np.ndarray:
    """Thin-lens blur-circle diameter (px) of points at ``depth`` (mm) with the lens focused at ``focus_mm``:
    ``aperture * f * |1 / Z - 1 / focus|``; 0 at the focal depth, growing with the distance from it."""
    return np.float32(aperture_mm * focal_px) * np.abs(1 / depth - np.float32(1 / focus_mm))


def defocus(rgb: np.ndarray, diameter: np.ndarray) -> np.ndarray:
    """Depth-dependent blur: each pixel takes the image blurred by a Gaussian of sigma ``diameter / 4`` (the
    standard deviation of a uniform disk of that diameter), interpolated between ``DEFOCUS_LEVELS``."""
    sigma = np.clip(diameter / 4, 0, DEFOCUS_LEVELS[-1])
    out = rgb.copy()
    lower = rgb
    for lo, hi in zip(DEFOCUS_LEVELS[:-1], DEFOCUS_LEVELS[1:], strict=True):
        band = sigma > lo
        if not band.any():
            break
        upper = _gaussian(rgb, hi)
        w = np.clip((sigma - lo) / (hi - lo), 0, 1)[..., None]
        np.copyto(out, lower + w * (upper - lower), where=band[..., None])
        lower = upper
    return out


def _gaussian(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur; from sigma 2 on at half the resolution (4x fewer pixels, the result is smooth anyway)."""
    if sigma < 2:
        return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    h, w = img.shape[:2]
    small = cv2.resize(img, ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), np.sqrt(sigma ** 2 - 0.25) / 2, borderType=cv2.BORDER_REPLICATE)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def motion_blur(rgb: np.ndarray, vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    """Blur along each pixel's image motion during the exposure: the mean of ``rgb`` sampled at
    ``(x + s vx, y + s vy)`` for ``s`` evenly over [-1/2, 1/2] (``vx, vy (H, W)``: px moved while the shutter
    is open). Sharp where the motion is under half a pixel."""
    length = float(np.sqrt(vx * vx + vy * vy).max()) if vx.size else 0.0
    if length < 0.5:
        return rgb
    n = int(min(MAX_MOTION_SAMPLES, np.ceil(length) + 1))
    h, w = vx.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    acc = np.zeros_like(rgb)
    for s in np.linspace(-0.5, 0.5, n, dtype=np.float32):
        acc += cv2.remap(rgb, xs + s * vx, ys + s * vy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return acc / np.float32(n)


def flare(rgb: np.ndarray, halo: float, halo_px: float, threshold: float = 1.0) -> np.ndarray:
    """Veiling glare around highlights: the radiance above ``threshold`` (linear; the tone curve saturates
    from about 1.7), blurred ``halo_px`` wide and scaled by ``halo``, added in white. Computed at a quarter
    of the resolution (the halo is smooth)."""
    h, w = rgb.shape[:2]
    lum = cv2.transform(rgb, np.full((1, 3), 1 / 3, np.float32))  # (H, W) mean of the channels
    excess = cv2.max(cv2.subtract(lum, float(threshold)), 0.0)
    if halo <= 0 or not excess.any():
        return rgb
    small = cv2.resize(excess, (max(1, w // 4), max(1, h // 4)), interpolation=cv2.INTER_AREA)  # keeps the energy
    glow = cv2.GaussianBlur(small, (0, 0), max(halo_px / 4, 0.5), borderType=cv2.BORDER_REPLICATE)
    glow = cv2.resize(glow, (w, h), interpolation=cv2.INTER_LINEAR)
    return rgb + (np.float32(halo) * glow)[..., None]
