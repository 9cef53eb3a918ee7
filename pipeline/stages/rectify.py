"""The ``siamdepth rectify`` stage: decode + rectify one recording into lossless videos a user can check.

Pure functions (also used by ingest):

* ``resize_pair(left, right, size)``: both views to ``size = (w, h)`` with ``cv2.INTER_AREA``.
* ``scale_rectification(rect, size)``: a ``calib.Rectification`` for rectified images resized to ``size``
  (``P1, P2`` scaled with the pixel-centre convention of ``cv2.resize``, ``Q`` rebuilt, ROIs scaled).
* ``rectification_record(rect, size, view_size)``: the ``rectification.json`` dict at the output size
  (``focal_px, focal_px_y, baseline_mm, cx, cy, Q, P1, P2, valid_roi_*``) plus ``full_size`` values.
* ``draw_preview(left, right)``: the pair side by side with horizontal lines every ~20 px.

``run_rectify(...)`` is the wrapper that reads and writes ``OUT/left.mkv``, ``OUT/right.mkv`` (FFV1, every
frame), ``OUT/rectification.json`` and ``OUT/preview.png``, atomically: everything is written into a
temporary folder beside ``OUT`` and renamed into place. An existing ``OUT`` is replaced only when it holds
nothing but a previous rectify output; a folder with other files is refused (never deleted).
"""
from __future__ import annotations

import itertools
import json
import shutil
import uuid
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from pipeline.errors import SiamdepthError
from pipeline.inputs import RECTIFIED_CHECK_FRAMES
from pipeline.io import cache
from pipeline.io.calib import Rectification, check_rectified, rectify_pair, scale_intrinsics
from pipeline.io.stereo_io import load_rectification, open_source
from pipeline.io.video import VideoWriter

OUTPUT_FILES = ("left.mkv", "right.mkv", "rectification.json", "preview.png")
LINE_STEP = 20


# ----------------------------------------------------------------------------------------------
# pure functions


def resize_pair(left: np.ndarray, right: np.ndarray, size: tuple[int, int] | None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Resize both ``(H, W, C)`` views to ``size = (w, h)`` with ``cv2.INTER_AREA`` (no-op if same/None)."""
    if size is None or (left.shape[1], left.shape[0]) == tuple(size) == (right.shape[1], right.shape[0]):
        return left, right
    w, h = int(size[0]), int(size[1])
    return (cv2.resize(left, (w, h), interpolation=cv2.INTER_AREA),
            cv2.resize(right, (w, h), interpolation=cv2.INTER_AREA))


def rectification_q(P1: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """Reprojection matrix ``Q`` (4x4) of rectified projections ``P1, P2``: ``[X Y Z W]^T = Q [x y d 1]^T``.

    Equals OpenCV's ``stereoRectify`` ``Q`` when ``fx == fy``; for anisotropically resized images the ``Y`` row
    carries ``fx / fy`` so that ``Y / W`` stays metric. ``d`` is the (positive) left disparity in pixels.
    """
    fx, fy, cx1, cy = P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2]
    cx2 = P2[0, 2]
    tx = P2[0, 3] / P2[0, 0]  # -baseline (mm)
    a = fx / fy
    return np.array([[1.0, 0.0, 0.0, -cx1],
                     [0.0, a, 0.0, -cy * a],
                     [0.0, 0.0, 0.0, fx],
                     [0.0, 0.0, -1.0 / tx, (cx1 - cx2) / tx]], np.float64)


def _scale_roi(roi, sx: float, sy: float, size: tuple[int, int]) -> tuple[int, int, int, int]:
    x, y, w, h = roi
    x0, y0 = int(np.ceil(x * sx)), int(np.ceil(y * sy))
    x1, y1 = int(np.floor((x + w) * sx)), int(np.floor((y + h) * sy))
    x1, y1 = min(x1, size[0]), min(y1, size[1])
    return x0, y0, max(x1 - x0, 0), max(y1 - y0, 0)


def scale_rectification(rect: Rectification, size: tuple[int, int]) -> Rectification:
    """The rectification of images resized from ``rect.image_size`` to ``size = (w, h)``.

    ``P1, P2`` scaled per axis (``x' = (x + 0.5) * sx - 0.5``; the baseline term scales with ``fx``, so
    ``baseline_mm`` is unchanged), ``Q`` rebuilt, ROIs scaled inward. ``maps`` is empty: remap at full size,
    then resize. Disparities scale by ``sx = w / W``.
    """
    size = (int(size[0]), int(size[1]))
    if size == tuple(rect.image_size):
        return rect
    sx, sy = size[0] / rect.image_size[0], size[1] / rect.image_size[1]
    P1, P2 = np.array(rect.P1, np.float64), np.array(rect.P2, np.float64)
    for P in (P1, P2):
        P[:, :3] = scale_intrinsics(P[:, :3], sx, sy)
        P[0, 3] *= sx
        P[1, 3] *= sy
    return Rectification(size, rect.R1, rect.R2, P1, P2, rectification_q(P1, P2),
                         _scale_roi(rect.roi1, sx, sy, size), _scale_roi(rect.roi2, sx, sy, size), ())


def rectification_record(rect: Rectification | None, size: tuple[int, int] | None,
                         view_size: tuple[int, int] | None = None) -> dict:
    """``rectification.json`` contents at the output ``size`` (None: the rectified size).

    With a calibration: ``scale_rectification(rect, size).to_json()`` plus ``focal_px_y``, ``scale [sx, sy]``,
    ``full_size`` (the full-resolution ``to_json()``) and ``rectified_input: false``. Depth in mm is
    ``focal_px * baseline_mm / disparity_px`` at either size. For an already-rectified input (``rect`` None)
    the geometry is unknown: ``focal_px``, ``baseline_mm``, ``Q`` ... are None and ``rectified_input`` true.
    """
    if rect is None:
        if view_size is None:
            raise ValueError("view_size is required when rect is None")
        out = tuple(size) if size is not None else tuple(view_size)
        return {"rectified_input": True, "image_size": list(out),
                "scale": [out[0] / view_size[0], out[1] / view_size[1]],
                "focal_px": None, "focal_px_y": None, "baseline_mm": None, "cx": None, "cy": None,
                "Q": None, "P1": None, "P2": None, "valid_roi_left": [0, 0, *out], "valid_roi_right": [0, 0, *out],
                "full_size": {"image_size": list(view_size)}}
    out = tuple(size) if size is not None else tuple(rect.image_size)
    small = scale_rectification(rect, out)
    rec = small.to_json()
    rec.update({"rectified_input": False, "focal_px_y": float(small.P1[1, 1]),
                "scale": [out[0] / rect.image_size[0], out[1] / rect.image_size[1]],
                "full_size": rect.to_json()})
    return rec


def draw_preview(left: np.ndarray, right: np.ndarray, step: int = LINE_STEP) -> np.ndarray:
    """``(H, 2W, 3)`` RGB: the pair side by side with horizontal lines every ``step`` px (alternating colours),
    so that rows can be compared across the two views."""
    im = np.ascontiguousarray(np.concatenate([left, right], axis=1))
    colours = ((0, 255, 0), (255, 0, 255), (0, 255, 255))
    for k, y in enumerate(range(step // 2, im.shape[0], step)):
        cv2.line(im, (0, y), (im.shape[1] - 1, y), colours[k % len(colours)], 1, lineType=cv2.LINE_8)
    cv2.line(im, (left.shape[1], 0), (left.shape[1], im.shape[0] - 1), (255, 255, 255), 1)
    return im


# ----------------------------------------------------------------------------------------------
# the stage wrapper


def _check_out_dir(out: Path) -> None:
    cache.check_replaceable(out, lambda p: p.name in OUTPUT_FILES, "a siamdepth rectify output")


def run_rectify(video: str | Path, right: str | Path | None, layout: str, calib_path: str | Path | None,
                rectified: bool, size: tuple[int, int] | None, out_dir: str | Path,
                frame_range: tuple[int, int] | None = None, progress: bool = True) -> Path:
    """Rectify every frame of a recording into ``out_dir`` (see the module doc). Returns ``out_dir``."""

    out = Path(out_dir)
    if rectified and calib_path is not None:
        raise SiamdepthError("give either a calibration or rectified = true, not both", calib_path)
    if not rectified and calib_path is None:
        raise SiamdepthError("a calibration (--calib) is required unless the video is already rectified "
                             "(--rectified)", video)
    _check_out_dir(out)
    src = open_source(video, layout, right=right, frame_range=frame_range)
    rect = load_rectification(calib_path, src.view_size, rectified=rectified, layout=layout)
    if rectified:  # a cheap look at a few frames: is it really? (the check infer makes too)

        with open_source(video, layout, right=right, frame_range=frame_range) as probe:
            check_rectified(itertools.islice(probe, RECTIFIED_CHECK_FRAMES), video)
    out_size = tuple(size) if size is not None else src.view_size
    record = rectification_record(rect, out_size, src.view_size)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        preview_at = src.num_frames // 2 if src.num_frames else 0
        preview = None
        n = 0
        with (src, VideoWriter(tmp / "left.mkv", src.fps, lossless=True) as wl,
              VideoWriter(tmp / "right.mkv", src.fps, lossless=True) as wr):
            bar = tqdm(src, total=src.num_frames or None, desc="rectify", unit="frame", disable=not progress,
                       leave=False)
            for left, right_ in bar:
                if rect is not None:
                    left, right_ = rectify_pair(left, right_, rect)
                left, right_ = resize_pair(left, right_, out_size)
                wl.write(left)
                wr.write(right_)
                if n == preview_at or preview is None:
                    preview = (left.copy(), right_.copy())
                n += 1
            bar.close()
        if n == 0:
            raise SiamdepthError("no frames decoded", video)
        record.update({"frames": n, "fps": src.fps, "layout": layout, "video": str(video),
                       "right": None if right is None else str(right),
                       "frame_range": None if frame_range is None else list(frame_range),
                       "calibration": None if calib_path is None else str(calib_path),
                       "preview_frame": min(preview_at, n - 1)})
        (tmp / "rectification.json").write_text(json.dumps(record, indent=2))
        im = draw_preview(*preview)
        if not cv2.imwrite(str(tmp / "preview.png"), cv2.cvtColor(im, cv2.COLOR_RGB2BGR)):
            raise SiamdepthError("cannot write preview.png", tmp)
        # swap into place: the old output (only our own files, checked above) goes last
        _check_out_dir(out)
        cache.publish_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
