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

from pipeline.errors import SiamdepthError, warn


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
    if path.is_dir():
        raise SiamdepthError("is a folder, expected an OpenCV YAML/XML calibration file", path)
    if path.stat().st_size == 0:
        raise SiamdepthError("calibration file is empty", path)
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):  # OpenCV raises SystemError for malformed YAML
        raise SiamdepthError("not an OpenCV FileStorage YAML/XML calibration", path) from None
    if not fs.isOpened():
        raise SiamdepthError("not an OpenCV FileStorage YAML/XML calibration", path)

    def mat(*names: str) -> np.ndarray:
        for n in names:
            node = fs.getNode(n)
            if not node.empty():
                m = None
                if node.isSeq():  # a plain list of numbers (e.g. D1: [k1, k2, p1, p2, k3])
                    items = [node.at(i) for i in range(node.size())]
                    if items and all(it.isReal() or it.isInt() for it in items):
                        m = np.array([it.real() for it in items], np.float64)
                elif node.isMap():
                    try:
                        m = node.mat()
                    except cv2.error:
                        m = None
                if m is None:
                    raise SiamdepthError(f"key '{n}' is not a matrix", path)
                m = np.asarray(m, np.float64)
                if not np.all(np.isfinite(m)):
                    raise SiamdepthError(f"key '{n}' holds NaN or inf", path)
                return m
        raise SiamdepthError(f"missing key '{names[0]}'" + (f" (or '{names[1]}')" if len(names) > 1 else ""), path)

    K1, D1, K2, D2 = mat("M1", "K1"), mat("D1"), mat("M2", "K2"), mat("D2")
    R, T = mat("R"), mat("T")
    size = _fs_image_size(fs, path)
    fs.release()
    if R.size == 3:  # a Rodrigues rotation vector
        R = cv2.Rodrigues(R.reshape(3, 1))[0]
    K1, K2, R = (m.reshape(3, 3) if m.size == 9 else m for m in (K1, K2, R))  # plain 9-element lists
    for n, m, shp in (("M1", K1, (3, 3)), ("M2", K2, (3, 3)), ("R", R, (3, 3))):
        if m.shape != shp:
            raise SiamdepthError(f"key '{n}' has shape {m.shape}, expected {shp}", path)
    if T.size != 3:
        raise SiamdepthError(f"key 'T' has {T.size} values, expected 3", path)
    return StereoCalibration(K1, D1.ravel(), K2, D2.ravel(), R, T.ravel(), size)


# ---------------------------------------------------------------------------------------------
# more readers, checks and size handling (stereo-io)

_SIZE_KEYS = ("image_size", "imageSize", "ImageSize", "size", "Size", "image_resolution")


def _fs_image_size(fs, path: Path) -> tuple[int, int] | None:
    """Image size ``(w, h)`` from ``image_width``/``image_height`` or a 2-element size node, else None."""
    wn, hn = fs.getNode("image_width"), fs.getNode("image_height")
    if not wn.empty() and not hn.empty():
        w, h = wn.real(), hn.real()
    else:
        for key in _SIZE_KEYS:
            node = fs.getNode(key)
            if node.empty():
                continue
            if node.isSeq():
                vals = [node.at(i).real() for i in range(node.size())]
            else:
                m = node.mat()
                vals = [] if m is None else np.asarray(m, np.float64).ravel().tolist()
            if len(vals) != 2:
                raise SiamdepthError(f"key '{key}' must hold [width, height]", path)
            w, h = vals
            break
        else:
            return None
    if not (np.isfinite(w) and np.isfinite(h)) or w <= 0 or h <= 0 or w != int(w) or h != int(h):
        raise SiamdepthError(f"image size {w}x{h} is not a positive whole number of pixels", path)
    return int(w), int(h)


HAMLYN_LEFT = "Left_Camera_Calibration_Intrinsic.txt"
HAMLYN_RIGHT = "Right_Camera_Calibration_Intrinsic.txt"
HAMLYN_EXTRINSIC = "camera_extrinsic.txt"


def _numeric_rows(path: Path) -> list[list[float]]:
    """Rows of numbers of a whitespace/comma separated text file (blank lines skipped)."""
    if not path.is_file():
        raise SiamdepthError("calibration file not found", path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise SiamdepthError("not a text calibration file", path) from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.replace(",", " ").replace(";", " ").strip()
        if not line:
            continue
        try:
            rows.append([float(x) for x in line.split()])
        except ValueError:
            raise SiamdepthError(f"line {n} is not a row of numbers: '{line[:60]}'", path) from None
    if not rows:
        raise SiamdepthError("calibration file is empty", path)
    return rows


def _finite(m: np.ndarray, what: str, path: Path) -> np.ndarray:
    if not np.all(np.isfinite(m)):
        raise SiamdepthError(f"{what} holds NaN or inf", path)
    return m


def _read_hamlyn_intrinsic(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Hamlyn intrinsic file: 3 rows of the 3x3 ``K``, then one row of distortion coefficients
    (OpenCV order ``k1 k2 p1 p2 [k3]``)."""
    rows = _numeric_rows(path)
    if len(rows) < 4 or any(len(r) != 3 for r in rows[:3]):
        raise SiamdepthError("expected 3 rows of 3 numbers (K) then a row of distortion coefficients", path)
    K = _finite(np.array(rows[:3], np.float64), "K", path)
    D = _finite(np.array(rows[3], np.float64), "the distortion row", path)
    return K, D


def _read_hamlyn_extrinsic(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Hamlyn extrinsic file (left -> right, ``X_r = R X_l + T``, T in mm). Two shapes are accepted:
    3 rows of ``R`` then one row ``T`` (4x3, how the Hamlyn files are laid out and read by the published
    loaders), or 3 rows ``[R | T]`` (3x4)."""
    rows = _numeric_rows(path)
    if len(rows) >= 4 and all(len(r) == 3 for r in rows[:4]):
        R, T = np.array(rows[:3], np.float64), np.array(rows[3], np.float64)
    elif len(rows) >= 3 and all(len(r) == 4 for r in rows[:3]):
        m = np.array(rows[:3], np.float64)
        R, T = m[:, :3], m[:, 3]
    else:
        raise SiamdepthError("expected 3 rows of R then a row T (4x3), or 3 rows [R | T] (3x4)", path)
    return _finite(R, "R", path), _finite(T, "T", path)


def _find_ci(folder: Path, name: str) -> Path:
    exact = folder / name
    if exact.exists():
        return exact
    for p in folder.iterdir() if folder.is_dir() else ():
        if p.name.lower() == name.lower():
            return p
    raise SiamdepthError(f"Hamlyn calibration folder lacks '{name}'", folder)


def read_hamlyn_calibration(path: str | Path) -> StereoCalibration:
    """Read the raw Hamlyn text files ``Left_Camera_Calibration_Intrinsic.txt``,
    ``Right_Camera_Calibration_Intrinsic.txt`` and ``camera_extrinsic.txt``.

    ``path`` is their folder or any one of them (the others are looked up beside it). The files carry no
    image size (``image_size=None``)."""
    path = Path(path)
    if not path.exists():
        raise SiamdepthError("calibration not found", path)
    folder = path if path.is_dir() else path.parent
    K1, D1 = _read_hamlyn_intrinsic(_find_ci(folder, HAMLYN_LEFT))
    K2, D2 = _read_hamlyn_intrinsic(_find_ci(folder, HAMLYN_RIGHT))
    R, T = _read_hamlyn_extrinsic(_find_ci(folder, HAMLYN_EXTRINSIC))
    return StereoCalibration(K1, D1, K2, D2, R, T, None)


def check_calibration(calib: StereoCalibration, path: str | Path | None = None) -> StereoCalibration:
    """Validate values and orientation; raise ``SiamdepthError`` naming ``path``.

    Checks: finite values; ``K`` upper-triangular-ish with positive focal lengths and ``K[2] = [0 0 1]``;
    4, 5, 8, 12 or 14 distortion coefficients; ``R`` a rotation; a non-zero, mainly horizontal baseline
    with ``T[0] < 0`` (the right camera at +x of the left one). ``T[0] > 0`` means the views are swapped.
    """
    for name, m in (("K1/M1", calib.K1), ("D1", calib.D1), ("K2/M2", calib.K2), ("D2", calib.D2),
                    ("R", calib.R), ("T", calib.T)):
        if not np.all(np.isfinite(m)):
            raise SiamdepthError(f"{name} holds NaN or inf", path)
    for name, K in (("K1/M1", calib.K1), ("K2/M2", calib.K2)):
        if K.shape != (3, 3):
            raise SiamdepthError(f"{name} has shape {K.shape}, expected (3, 3)", path)
        if not np.allclose(K[2], [0, 0, 1], atol=1e-6) or K[1, 0] != 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise SiamdepthError(f"{name} is not a camera matrix [[fx 0 cx] [0 fy cy] [0 0 1]] with fx, fy > 0: "
                                 f"{np.round(K, 3).tolist()}", path)
    for name, D in (("D1", calib.D1), ("D2", calib.D2)):
        if D.size not in (4, 5, 8, 12, 14):
            raise SiamdepthError(f"{name} has {D.size} distortion coefficients (OpenCV takes 4, 5, 8, 12 or 14)",
                                 path)
    R = np.asarray(calib.R)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise SiamdepthError("R is not a rotation matrix (R R^T != I or det < 0)", path)
    T = np.asarray(calib.T).ravel()
    if T.size != 3:
        raise SiamdepthError(f"T has {T.size} values, expected 3", path)
    if np.linalg.norm(T) == 0:
        raise SiamdepthError("T is zero: no baseline between the cameras", path)
    if abs(T[0]) <= abs(T[1]):
        raise SiamdepthError(f"baseline T = {np.round(T, 3).tolist()} is mainly vertical; expected a horizontal "
                             "(left-right) stereo pair", path)
    if T[0] > 0:
        raise SiamdepthError(f"T[0] = {T[0]:.4g} > 0: the right camera sits LEFT of the left camera, so the views "
                             "look swapped (swap left/right, or check the layout and calibration); a left->right "
                             "calibration has T[0] < 0", path)
    return calib


def load_calibration(path: str | Path) -> StereoCalibration:
    """Read and check a calibration, dispatching on the path: a folder or a ``.txt`` file -> the Hamlyn text
    files; anything else -> OpenCV FileStorage YAML/XML (``M1 D1 M2 D2 R T`` or ``K1 D1 K2 D2 R T``)."""
    path = Path(path)
    if not path.exists():
        raise SiamdepthError("calibration not found", path)
    if path.is_dir() or path.suffix.lower() == ".txt":
        c = read_hamlyn_calibration(path)
    else:
        c = read_calibration(path)
    return check_calibration(c, path)


def scale_calibration(calib: StereoCalibration, size: tuple[int, int]) -> StereoCalibration:
    """Intrinsics for images resized from ``calib.image_size`` to ``size = (w, h)`` (pixel-centre convention:
    ``x' = (x + 0.5) * sx - 0.5``). Distortion and extrinsics do not change."""
    if calib.image_size is None:
        raise ValueError("calibration has no image size to scale from")
    sx, sy = size[0] / calib.image_size[0], size[1] / calib.image_size[1]
    return StereoCalibration(scale_intrinsics(calib.K1, sx, sy), calib.D1, scale_intrinsics(calib.K2, sx, sy),
                             calib.D2, calib.R, calib.T, tuple(size))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """``K`` (3x3, or the left 3 columns of a 3x4 ``P``) for an image scaled by ``(sx, sy)``."""
    K = np.array(K, np.float64)
    K[0, :3] *= sx
    K[1, :3] *= sy
    K[0, 2] += 0.5 * sx - 0.5
    K[1, 2] += 0.5 * sy - 0.5
    return K


ASPECT_TOL = 2e-3


#: a principal point further than this fraction of the image size from its centre means the declared image size
#: is probably not the one the intrinsics were calibrated at (a factor-2 mix-up puts it at 1/4 or at the edge)
CENTRE_TOL = 0.15
#: a layout and the one a factor-2 size mismatch suggests instead, with the view size that one would give
_OTHER_LAYOUT = {"side-by-side": ("top-bottom", lambda w, h: (2 * w, h / 2)),
                 "top-bottom": ("side-by-side", lambda w, h: (w / 2, 2 * h))}


def fit_to_size(calib: StereoCalibration, view_size: tuple[int, int], path: str | Path | None = None,
                layout: str | None = None) -> StereoCalibration:
    """Make ``calib`` apply to views of ``view_size = (w, h)``.

    Decision: no size in the calibration -> accepted as is (assumed to be the view size); the same size ->
    unchanged; another size with the same aspect ratio (within 0.2 %) -> intrinsics rescaled, with a
    ``SiamdepthWarning`` naming both sizes (e.g. a calibration made at 1920x1080 used on a 960x540 copy);
    a different aspect ratio -> ``SiamdepthError`` naming both sizes, with a hint when the sizes disagree by a
    factor of two: the calibration fits the views of the other stacked ``layout`` (the video's views as read
    under ``layout``), or is the size of both views together. Either way the principal points are checked
    against the declared size (``check_principal_points``).
    """
    vw, vh = view_size
    if calib.image_size is None:
        check_principal_points(calib, (vw, vh), path)
        return StereoCalibration(calib.K1, calib.D1, calib.K2, calib.D2, calib.R, calib.T, (vw, vh))
    cw, ch = calib.image_size
    check_principal_points(calib, (cw, ch), path)
    if (cw, ch) == (vw, vh):
        return calib
    sx, sy = vw / cw, vh / ch
    if abs(sx - sy) <= ASPECT_TOL * max(sx, sy):
        warn(f"calibration is for {cw}x{ch} images but the video's views are {vw}x{vh}: same aspect ratio, "
             f"intrinsics rescaled by {sx:.4g}", path)
        return scale_calibration(calib, (vw, vh))
    raise SiamdepthError(f"calibration is for {cw}x{ch} images but the video's views are {vw}x{vh}"
                         f"{_size_hint((cw, ch), (vw, vh), layout)}", path)


def _size_hint(calib_size: tuple[int, int], view_size: tuple[int, int], layout: str | None) -> str:
    """What a factor-2 size mismatch suggests (``fit_to_size``), or ``""``."""
    (cw, ch), (vw, vh) = calib_size, view_size
    if layout in _OTHER_LAYOUT:
        other, views = _OTHER_LAYOUT[layout]
        ow, oh = views(vw, vh)
        if abs(ow / oh - cw / ch) <= ASPECT_TOL * (cw / ch):
            return f" ({layout} assumed; try --layout {other})"
    if (cw, ch) in ((2 * vw, vh), (vw, 2 * vh)):
        return " (the calibration's size is that of both views together: check the layout)"
    if (cw, ch) in ((vw // 2, vh), (vw, vh // 2)):
        return " (the video's view is twice the calibration's: is the layout right?)"
    return ""


def check_principal_points(calib: StereoCalibration, size: tuple[int, int], path: str | Path | None = None) -> None:
    """Warn (one line) when a camera's principal point lies further than ``CENTRE_TOL`` of the image size from
    the centre of the ``size`` images the calibration declares: its intrinsics were then most likely made at
    another size (rescaling them to the video would give nonsense)."""
    w, h = size
    for name, K in (("left", calib.K1), ("right", calib.K2)):
        cx, cy = float(K[0, 2]), float(K[1, 2])
        if abs(cx - w / 2) > CENTRE_TOL * w or abs(cy - h / 2) > CENTRE_TOL * h:
            warn(f"the {name} camera's principal point ({cx:.1f}, {cy:.1f}) is far from the centre of the "
                 f"{w}x{h} images the calibration is declared for: were the intrinsics made at another size?",
                 path)
            return


#: ``--rectified`` inputs whose feature matches lie further apart vertically than this (median, px) are warned
RECTIFIED_TOL_PX = 1.0
#: fewer matches than this over the frames checked (too little texture) say nothing either way
MIN_MATCHES = 20


#: Lowe's ratio test: a match is kept when its descriptor distance is under this fraction of the second best's
RATIO = 0.75
#: RANSAC threshold (px) of the fundamental-matrix fit that keeps the matches of one rigid geometry
RANSAC_PX = 1.0


def vertical_offsets(left: np.ndarray, right: np.ndarray, features: int = 1000) -> np.ndarray:
    """``|y_r - y_l|`` (px) of the SIFT matches of one pair of views ``(H, W, 3)`` uint8 RGB that pass the ratio test
    (``RATIO``) and a RANSAC fundamental-matrix fit (``RANSAC_PX``); in a rectified pair a point lies on the same row
    in both views, so these are ~0. Each view is histogram-equalised first (one camera darker than the other
    changes nothing), the ratio test drops the ambiguous matches of repetitive texture, and the fit the outliers."""
    sift = cv2.SIFT_create(nfeatures=features)
    (k1, d1), (k2, d2) = (sift.detectAndCompute(cv2.equalizeHist(cv2.cvtColor(np.ascontiguousarray(v),
                                                                               cv2.COLOR_RGB2GRAY)), None)
                          for v in (left, right))
    if d1 is None or d2 is None or len(k1) < 2 or len(k2) < 2:
        return np.zeros(0)
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < RATIO * p[1].distance]
    p1 = np.float32([k1[m.queryIdx].pt for m in good]).reshape(-1, 2)
    p2 = np.float32([k2[m.trainIdx].pt for m in good]).reshape(-1, 2)
    if len(good) >= 8:
        _, mask = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, RANSAC_PX, 0.999)
        if mask is not None:
            keep = mask.ravel().astype(bool)
            p1, p2 = p1[keep], p2[keep]
    return np.abs(p2[:, 1] - p1[:, 1]).astype(np.float64)


def check_rectified(pairs, path: str | Path | None = None) -> float | None:
    """The median vertical offset (px) of the feature matches (``vertical_offsets``) over ``pairs`` (``(left, right)`` views; a handful of
    frames), warning in one line when it exceeds ``RECTIFIED_TOL_PX``: the input said to be rectified is not.
    None, and no warning, when fewer than ``MIN_MATCHES`` matches are found."""
    offsets = [o for left, right in pairs for o in vertical_offsets(left, right)]
    if len(offsets) < MIN_MATCHES:
        return None
    median = float(np.median(offsets))
    if median > RECTIFIED_TOL_PX:
        warn(f"marked rectified, but feature matches in its first frames lie {median:.1f} px apart vertically "
             f"(median of {len(offsets)}; a rectified pair has them on the same row): give its calibration "
             "(--calib) instead?", path)
    return median
