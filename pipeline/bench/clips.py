"""The generated clips the benchmarks measure on (and the tests reuse): moving textures, a calibration.

``texture_frame``: 4x4-pixel hashed blocks drifting one pixel per frame, a constant disparity (a pure function of
the frame index); ``camera_frames``: a smooth texture under a slow camera motion, about as many bits per pixel as
real endoscope video; ``write_clip`` writes either; ``demo_calibration`` is an endoscope-like stereo rig.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.io.calib import StereoCalibration
from pipeline.io.video import VideoWriter


def texture_frame(i: int, frame_size: tuple[int, int], layout: str = "side-by-side", shift: int = 4,
                  seed: int = 0) -> np.ndarray:
    """Frame ``i`` of a moving random texture, ``(H, W, 3)`` uint8 for ``frame_size = (W, H)``.

    Side-by-side: the right half is the left half's texture moved ``shift`` pixels to the left (a
    constant disparity ``shift``), both drifting one pixel per frame. A pure function of its arguments.
    """
    w, h = frame_size
    vw = w // 2 if layout == "side-by-side" else w
    # 4x4-pixel blocks (survive H.264 and resizing) whose colour hashes the block's texture coordinates
    bx = ((np.arange(vw + shift) + i) // 4).astype(np.uint32)
    by = (np.arange(h) // 4).astype(np.uint32)
    c = np.arange(3, dtype=np.uint32)
    v = (bx[None, :, None] * np.uint32(73856093)) ^ (by[:, None, None] * np.uint32(19349663)) \
        ^ (c * np.uint32(83492791) + np.uint32((seed * 2654435761) % 2**32))
    v ^= v >> np.uint32(13)
    v *= np.uint32(0x5BD1E995)
    v ^= v >> np.uint32(15)
    tex = (v & np.uint32(255)).astype(np.uint8)
    left = tex[:, :vw]
    if layout != "side-by-side":
        return np.ascontiguousarray(left)
    right = tex[:, shift: shift + vw]  # left pixel x is seen at x - shift in the right view
    out = np.concatenate([left, right], axis=1)
    if out.shape[1] < w:  # odd total width (bad-input tests)
        out = np.concatenate([out, out[:, -1:]], axis=1)
    return np.ascontiguousarray(out)


def camera_frames(frames: int, frame_size: tuple[int, int], shift: int = 6, seed: int = 0):
    """Side-by-side frames of a smooth random texture under a slow camera motion (sub-pixel translation,
    rotation and zoom per frame), the right view ``shift`` pixels of disparity away. Unlike the block
    texture's exact one-pixel translation, which H.264 predicts perfectly, this costs about as many bits
    per pixel as real endoscope video (~0.15 at the encoder's CRF 18), so decoding it costs what decoding
    a real recording does."""

    w, h = frame_size
    vw = w // 2
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (h // 4 + 64, (vw + shift) // 4 + 64, 3), dtype=np.uint8)
    base = cv2.GaussianBlur(cv2.resize(base, None, fx=4, fy=4, interpolation=cv2.INTER_CUBIC), (0, 0), 1.0)
    for i in range(frames):
        M = cv2.getRotationMatrix2D((vw / 2 + 32, h / 2), 0.05 * i, 1 + 5e-4 * i)
        M[:, 2] += (0.37 * i, 0.21 * i)
        t = cv2.warpAffine(base, M, (vw + shift, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        yield np.ascontiguousarray(np.concatenate([t[:, :vw], t[:, shift: shift + vw]], axis=1))


def write_clip(path: str | Path, frames: int, frame_size: tuple[int, int], layout: str = "side-by-side",
               lossless: bool = False, fps: float = 25.0, seed: int = 0, motion: str = "blocks") -> Path:
    """Write ``frames`` frames to ``path`` (H.264, or FFV1 when ``lossless``): ``motion="blocks"`` the
    ``texture_frame`` sequence (tests: a pure function of the frame index), ``"camera"`` the
    ``camera_frames`` sequence (side-by-side only; the benchmark)."""
    path = Path(path)
    if motion == "camera":
        if layout != "side-by-side":
            raise ValueError("camera motion clips are side-by-side")
        it = camera_frames(frames, frame_size, seed=seed)
    elif motion == "blocks":
        it = (texture_frame(i, frame_size, layout, seed=seed) for i in range(frames))
    else:
        raise ValueError(f"motion must be 'blocks' or 'camera', got {motion!r}")
    with VideoWriter(path, fps, lossless=lossless) as vw:
        for f in it:
            vw.write(f)
    return path


def demo_calibration(view_size: tuple[int, int], baseline_mm: float = 5.0, angle_deg: float = 1.0,
                     k1: float = -0.05) -> StereoCalibration:
    """A plausible endoscope-like calibration for ``view_size``: f = 0.9 W, a small rotation about y and
    x, mild radial distortion, the right camera ``baseline_mm`` to the right (``T[0] < 0``)."""

    w, h = view_size
    f = 0.9 * w
    K1 = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], np.float64)
    K2 = K1.copy()
    K2[0, 2] += 0.01 * w
    a = np.deg2rad(angle_deg)
    R, _ = cv2.Rodrigues(np.array([0.3 * a, a, 0.2 * a]))
    D = np.array([k1, 0.0, 0.0, 0.0, 0.0])
    T = np.array([-baseline_mm, 0.02 * baseline_mm, 0.0])
    return StereoCalibration(K1, D, K2, D.copy(), R, T, (w, h))
