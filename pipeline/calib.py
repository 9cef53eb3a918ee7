"""Stereo calibration: data types, OpenCV FileStorage I/O, and rectification maps.

Conventions (OpenCV's): ``R, T`` map a point from the left camera frame to the right one,
``X_r = R @ X_l + T``. For a correctly oriented pair the right camera sits at +x of the left one, so
``T[0] < 0`` and the rectified ``P2[0, 3] = -f * baseline``. Image sizes are ``(width, height)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import SiamdepthError


@dataclass(frozen=True)
class StereoCalibration:
    """Intrinsics ``K1, K2`` (3x3), distortion ``D1, D2`` (OpenCV order k1 k2 p1 p2 [k3 ...]),
    extrinsics ``R`` (3x3) and ``T`` (3,) in mm, and the image size it was made for."""

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int] | None = None  # (width, height) of one view

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))


@dataclass
class Rectification:
    """Output of ``compute_rectification``: OpenCV's ``R1 R2 P1 P2 Q``, valid regions and remap maps.

    In the rectified frame both views share focal length ``f`` and principal point; a left pixel
    ``(x, y)`` with disparity ``d > 0`` is seen in the right view at ``(x - d, y)``; depth is
    ``Z = f * baseline / d`` (mm).
    """

    image_size: tuple[int, int]  # (width, height), input and rectified
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    roi1: tuple[int, int, int, int]
    roi2: tuple[int, int, int, int]
    maps: tuple = field(default=(), repr=False)  # (m1x, m1y, m2x, m2y) fixed-point maps

    @property
    def focal_px(self) -> float:
        return float(self.P1[0, 0])

    @property
    def baseline_mm(self) -> float:
        return float(abs(self.P2[0, 3] / self.P2[0, 0]))

    def to_json(self) -> dict:
        return {
            "image_size": list(self.image_size),
            "focal_px": self.focal_px,
            "baseline_mm": self.baseline_mm,
            "cx": float(self.P1[0, 2]),
            "cy": float(self.P1[1, 2]),
            "P1": self.P1.tolist(),
            "P2": self.P2.tolist(),
            "R1": self.R1.tolist(),
            "R2": self.R2.tolist(),
            "Q": self.Q.tolist(),
            "valid_roi_left": list(self.roi1),
            "valid_roi_right": list(self.roi2),
        }


def compute_rectification(calib: StereoCalibration, image_size: tuple[int, int],
                          alpha: float = 0.0) -> Rectification:
    """Rectify with ``cv2.stereoRectify`` (``CALIB_ZERO_DISPARITY``) and build fixed-point maps once.

    ``alpha=0`` keeps only valid pixels (no black borders), the pipeline's default.
    """
    w, h = image_size
    R1, R2, P1, P2, Q, roi1, roi2 = cv2.stereoRectify(
        calib.K1, calib.D1, calib.K2, calib.D2, (w, h), calib.R, calib.T.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha, newImageSize=(w, h))
    m1 = cv2.initUndistortRectifyMap(calib.K1, calib.D1, R1, P1, (w, h), cv2.CV_16SC2)
    m2 = cv2.initUndistortRectifyMap(calib.K2, calib.D2, R2, P2, (w, h), cv2.CV_16SC2)
    return Rectification((w, h), R1, R2, P1, P2, Q, tuple(roi1), tuple(roi2), (m1[0], m1[1], m2[0], m2[1]))


def rectify_pair(left: np.ndarray, right: np.ndarray, rect: Rectification) -> tuple[np.ndarray, np.ndarray]:
    """Rectify one stereo pair. ``left, right: (H, W, C) uint8`` at ``rect.image_size``."""
    w, h = rect.image_size
    for name, im in (("left", left), ("right", right)):
        if im.shape[:2] != (h, w):
            raise ValueError(f"{name} view has shape {im.shape}, rectification is for (H, W) = ({h}, {w})")
    m1x, m1y, m2x, m2y = rect.maps
    return (cv2.remap(left, m1x, m1y, cv2.INTER_LINEAR),
            cv2.remap(right, m2x, m2y, cv2.INTER_LINEAR))


def write_calibration_yaml(path: str | Path, calib: StereoCalibration) -> None:
    """Write an OpenCV FileStorage YAML with ``M1 D1 M2 D2 R T`` and the image size (SCARED-style)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if calib.image_size is not None:
        fs.write("image_width", int(calib.image_size[0]))
        fs.write("image_height", int(calib.image_size[1]))
    fs.write("M1", np.asarray(calib.K1, np.float64))
    fs.write("D1", np.asarray(calib.D1, np.float64).reshape(1, -1))
    fs.write("M2", np.asarray(calib.K2, np.float64))
    fs.write("D2", np.asarray(calib.D2, np.float64).reshape(1, -1))
    fs.write("R", np.asarray(calib.R, np.float64))
    fs.write("T", np.asarray(calib.T, np.float64).reshape(3, 1))
    fs.release()


def read_calibration(path: str | Path) -> StereoCalibration:
    """Read an OpenCV FileStorage YAML/XML with ``M1 D1 M2 D2 R T`` (or ``K1 D1 K2 D2 R T``) names."""
    path = Path(path)
    if not path.exists():
        raise SiamdepthError("calibration file not found", path)
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error:
        raise SiamdepthError("not an OpenCV FileStorage YAML/XML calibration", path) from None
    if not fs.isOpened():
        raise SiamdepthError("not an OpenCV FileStorage YAML/XML calibration", path)

    def mat(*names: str) -> np.ndarray:
        for n in names:
            node = fs.getNode(n)
            if not node.empty():
                m = node.mat()
                if m is None:
                    raise SiamdepthError(f"key '{n}' is not a matrix", path)
                m = np.asarray(m, np.float64)
                if not np.all(np.isfinite(m)):
                    raise SiamdepthError(f"key '{n}' holds NaN or inf", path)
                return m
        raise SiamdepthError(f"missing key '{names[0]}'" + (f" (or '{names[1]}')" if len(names) > 1 else ""), path)

    K1, D1, K2, D2 = mat("M1", "K1"), mat("D1"), mat("M2", "K2"), mat("D2")
    R, T = mat("R"), mat("T")
    size = None
    wn, hn = fs.getNode("image_width"), fs.getNode("image_height")
    if not wn.empty() and not hn.empty():
        size = (int(wn.real()), int(hn.real()))
    fs.release()
    for n, m, shp in (("M1", K1, (3, 3)), ("M2", K2, (3, 3)), ("R", R, (3, 3))):
        if m.shape != shp:
            raise SiamdepthError(f"key '{n}' has shape {m.shape}, expected {shp}", path)
    if T.size != 3:
        raise SiamdepthError(f"key 'T' has {T.size} values, expected 3", path)
    return StereoCalibration(K1, D1.ravel(), K2, D2.ravel(), R, T.ravel(), size)
