"""Ingest stage: decode -> split -> rectify -> resize -> ``frames.npy``, streamed and cached per recording.

``ingest_recording(rec, size=(192, 96)) -> Path`` writes ``<cache root>/ingest/<key>/``::

    frames.npy           uint8 (F, 2, H, W, 3): [:, 0] left, [:, 1] right, rectified, resized to ``size``:
                         the source frames that could be decoded, in order
    frame_index.npy      only for a damaged recording: int64 (F,) source frame number of each row of
                         ``frames.npy`` (absent: rows are frames ``frame_start, frame_start + 1, ...``);
                         ``frame_numbers(folder)`` reads either
    rectification.json   the rectified camera at the output size (focal_px, cx, cy, baseline_mm, Q, valid
                         rois) plus the full-size originals under "full" (see ``scale_rectification``)
    gt.npz               only when the recording has ground truth: ``left``, ``right`` float32 (F, H, W)
                         disparity in output-size pixels (NaN = invalid), ``occ_left``, ``occ_right`` bool,
                         row k the ground truth of source frame ``frame_numbers(folder)[k]``. The manifest's
                         ``ground_truth`` is an npz of disparity (``_check_gt``), or a FOLDER of per-frame
                         depth maps in mm, SCARED's convention (``depth_gt_files``): the left view's depth
                         ``Z`` as disparity ``f B / Z`` of the rectification (``right`` all NaN, no occlusion
                         masks); the manifest then says ``"gt_kind": "depth"``
    manifest.json        written last (``cache.run_stage``): the declaration (params, deps), frame count,
                         ``damaged_frames`` (``pipeline.io.damage.Damage.to_json()``: count, expected, ranges)

``declare`` is the stage: its deps are the recording's identity (video size + content hash), the calibration
file's content and the ground-truth file's content; its params the size, layout, frame range, rectified,
alpha, interpolation; with ``VERSION`` they make the key. Same inputs -> the folder is reused; any change ->
a new folder.

Streaming: a decode thread (PyAV, threaded decoding) feeds a bounded queue; the calling thread rectifies
(OpenCV fixed-point ``remap``, maps computed once per recording; see ``PairProcessor`` for the
2x2-supersampled rectification grid that makes it cheap), resizes (``INTER_AREA``) and appends to
``frames.npy`` through an open file (``NpyStreamWriter``), so memory holds a few frames whatever the
length of the video. The frame count is only known at the end (containers may lie), so the ``.npy``
header is rewritten when the file is closed.

Damaged recordings (``stereo_io``'s decision, shared here): frames that cannot be decoded are skipped, the
rows keep their source numbers (``frame_index.npy``) and the ground truth follows them. Above ``max_damaged``
the recording is refused (``SiamdepthError``, no entry left); the entry records the damage, and every use of
it (``ingest_recording``, built or reused) checks it with ``stereo_io.check_damage``: one warning line, or the
error for an entry built under a higher ``--max-damaged``. An undamaged recording's files are the same bytes as before
frame numbering existed (no ``frame_index.npy``), hence the unchanged ``VERSION``.
"""
from __future__ import annotations

import array
import hashlib
import io
import json
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import tifffile
from tqdm import tqdm

from pipeline.errors import SiamdepthError
from pipeline.io import cache, stereo_io
from pipeline.io.calib import Rectification
from pipeline.io.ingest_entry import FRAME_INDEX, frame_numbers, open_frames, read_ingest  # noqa: F401 (public here too)
from pipeline.io.threads import prefetch

STAGE = "ingest"
VERSION = 1
DEFAULT_SIZE = (192, 96)
ALPHA = 0.0  # stereoRectify alpha used by stereo_io.load_rectification (valid pixels only)
GT_SCALE = 256.0  # synthetic GT: uint16 = round(disparity_px * 256), 0 = invalid
PREFETCH = 4  # decoded pairs waiting in the queue (bounded memory)
GT_CHUNK_BYTES = 8 << 20  # ground truth is streamed in blocks of about this size

Log = Callable[[str], None]


# ----------------------------------------------------------------------------------------------
# .npy files written as a stream


class NpyStreamWriter:
    """Append rows to a ``.npy`` file whose leading dimension is only known at the end.

    The header is written with a leading dimension of ``expected_rows`` (0 when not known) and rewritten on
    ``close()`` with the number of rows appended where that differs; numpy pads headers so that the leading
    dimension can grow in place, so the bytes are exactly what ``np.save`` would write for the same array. The
    file's sha256 is computed as it is written and handed to ``cache.note_written`` (the cache then need not read
    it again) when the header did not have to change. Memory: one appended chunk.
    """

    def __init__(self, path: str | Path, row_shape: tuple[int, ...], dtype=np.uint8, expected_rows: int = 0):
        self.path = Path(path)
        self.row_shape = tuple(int(x) for x in row_shape)
        self.dtype = np.dtype(dtype)
        self.rows, self._header_rows = 0, int(expected_rows)
        self._fh = open(self.path, "wb")
        self._sha = hashlib.sha256()
        self._header_len = self._write_header(self._header_rows)

    def _write_header(self, rows: int) -> int:
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, {
            "descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False,
            "shape": (rows, *self.row_shape)})
        self._fh.seek(0)
        self._fh.write(buf.getvalue())
        if self._sha is not None and rows == self._header_rows:
            self._sha.update(buf.getvalue())
        return len(buf.getvalue())

    def append(self, rows: np.ndarray) -> None:
        """Append ``rows``: one row of ``row_shape`` or a chunk ``(n, *row_shape)``."""
        rows = np.asarray(rows)
        if rows.shape == self.row_shape:
            rows = rows[None]
        if rows.shape[1:] != self.row_shape or rows.dtype != self.dtype:
            raise ValueError(f"rows of shape {rows.shape[1:]} {rows.dtype}, writer expects "
                             f"{self.row_shape} {self.dtype}")
        data = np.ascontiguousarray(rows).data
        self._fh.write(data)
        self._sha.update(data)
        self.rows += rows.shape[0]

    def close(self, failed: bool = False) -> None:
        """Finish the file (``failed``: a write went wrong; the file is closed and its digest not noted)."""
        if self._fh is None:
            return
        if failed:
            self._sha = None
        if self.rows != self._header_rows:  # the header rewritten: the running digest is not the file's
            end, self._sha = self._fh.tell(), None
            if self._write_header(self.rows) != self._header_len:  # pragma: no cover - numpy reserves the digits
                raise RuntimeError(f"{self.path}: .npy header changed length")
            self._fh.seek(end)
        self._fh.close()
        self._fh = None
        if self._sha is not None:
            cache.note_written(self.path, self._sha.hexdigest())

    def __enter__(self) -> NpyStreamWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close(failed=exc[0] is not None)


def _npz_member_writer(zf: zipfile.ZipFile, name: str, shape: tuple[int, ...], dtype):
    """Open ``name.npy`` inside a zip for streaming: returns (file, header written). Fixed timestamp so
    that the bytes only depend on the content."""
    info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
    info.compress_type = zipfile.ZIP_STORED
    fh = zf.open(info, "w", force_zip64=True)
    np.lib.format.write_array_header_1_0(fh, {
        "descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": shape})
    return fh


def _npz_member_reader(npz_path: Path, zf: zipfile.ZipFile, name: str):
    """Open ``name.npy`` of an npz for streaming: returns (file positioned at the data, shape, dtype)."""
    try:
        fh = zf.open(f"{name}.npy")
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    except (KeyError, ValueError, zipfile.BadZipFile, OSError) as e:
        raise SiamdepthError(f"cannot read array '{name}' ({e})", npz_path) from None
    if fortran or dtype.hasobject:
        raise SiamdepthError(f"array '{name}' must be a C-ordered numeric array", npz_path)
    return fh, tuple(shape), dtype


def _read_frames(fh: io.IOBase, n: int, frame_shape: tuple[int, ...], dtype) -> np.ndarray:
    nbytes = int(np.prod(frame_shape)) * np.dtype(dtype).itemsize * n
    buf = fh.read(nbytes)
    if len(buf) != nbytes:
        raise ValueError("unexpected end of data")
    return np.frombuffer(buf, dtype=dtype).reshape((n, *frame_shape))


# ----------------------------------------------------------------------------------------------
# pure functions


def check_size(size) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in size)
    except (TypeError, ValueError):
        raise SiamdepthError(f"size {size!r} must be (width, height)") from None
    if w <= 0 or h <= 0:
        raise SiamdepthError(f"size {w}x{h}: width and height must be positive")
    return w, h


SUPERSAMPLE = 2  # rectification grid = SUPERSAMPLE x the output size (when the input is at least that big)


def rectify_grid(view_size: tuple[int, int], size: tuple[int, int], supersample: int = SUPERSAMPLE
                 ) -> tuple[int, int]:
    """Size of the grid the remap fills: ``supersample * size`` when the views are at least that big in
    both axes, else the full view size (then it is the plain full-size remap)."""
    gw, gh = supersample * size[0], supersample * size[1]
    if supersample >= 1 and view_size[0] >= gw and view_size[1] >= gh:
        return gw, gh
    return tuple(view_size)


def rectify_maps_at(rect: Rectification, grid: tuple[int, int]) -> tuple:
    """Fixed-point maps from a raw full-size view to the rectified frame sampled on ``grid = (gw, gh)``
    (the same rectified camera, scaled by ``grid / rect.image_size``).

    Pixel-centre convention for a resize by ``s``: ``x' = (x + 0.5) * s - 0.5``. The full-size maps
    (``rect.maps``: raw position of every full-size rectified pixel) are sampled bilinearly at the
    full-size position of each grid pixel, so the geometry is exactly that of ``rect``.
    """
    (w, h), (gw, gh) = rect.image_size, grid
    if (gw, gh) == (w, h):
        return rect.maps
    gx = ((np.arange(gw, dtype=np.float32) + 0.5) * np.float32(w / gw) - 0.5)[None, :].repeat(gh, 0)
    gy = ((np.arange(gh, dtype=np.float32) + 0.5) * np.float32(h / gh) - 0.5)[:, None].repeat(gw, 1)
    m1x, m1y, m2x, m2y = rect.maps
    out = []
    for mx_fixed, my_fixed in ((m1x, m1y), (m2x, m2y)):
        fx, fy = cv2.convertMaps(mx_fixed, my_fixed, cv2.CV_32FC1)  # raw (x, y) per full rectified pixel
        rx = cv2.remap(fx, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        ry = cv2.remap(fy, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out += list(cv2.convertMaps(rx, ry, cv2.CV_16SC2))
    return tuple(out)


class PairProcessor:
    """Rectify and resize raw pairs of one recording to ``size``; maps are computed once, here.

    ``rect=None`` (already rectified input): ``INTER_AREA`` resize only. Otherwise each view is
    remapped (fixed-point ``remap``, bilinear) onto the rectified frame sampled on
    ``rectify_grid(view_size, size)`` -- twice the output size, i.e. 2x2 supersampling, when the views
    are at least that big -- then ``INTER_AREA``-resized to ``size`` (exact 2x2 block means). The
    geometry is exactly the full-size rectification's (``rectify_maps_at``); the pixels match the
    full-size ``remap`` + ``INTER_AREA`` reference to about a grey level on average
    (``tests/test_ingest.py``) while the remap touches a fraction of the pixels (4x fewer than a
    640x512 view for 192x96). ``supersample=0`` forces the full-size reference path.
    """

    def __init__(self, rect: Rectification | None, view_size: tuple[int, int], size: tuple[int, int],
                 supersample: int = SUPERSAMPLE):
        self.rect, self.view_size, self.size = rect, tuple(view_size), tuple(size)
        self.grid = rectify_grid(self.view_size, self.size, supersample) if rect is not None else None
        self.maps = None
        if rect is not None:
            if tuple(rect.image_size) != self.view_size:
                raise ValueError(f"rectification is for {rect.image_size}, the views are {self.view_size}")
            self.maps = rectify_maps_at(rect, self.grid)

    def __call__(self, left: np.ndarray, right: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``left, right: (h, w, 3) uint8`` raw views -> ``(2, H, W, 3)`` uint8 (``out`` if given)."""
        w, h = self.size
        if out is None:
            out = np.empty((2, h, w, 3), np.uint8)
        elif out.shape != (2, h, w, 3):
            raise ValueError(f"out has shape {out.shape}, expected {(2, h, w, 3)}")
        for i, im in enumerate((left, right)):
            self.view(i, im, out[i])
        return out

    def view(self, i: int, im: np.ndarray, out: np.ndarray) -> np.ndarray:
        """One raw view (``i`` 0 left, 1 right; ``(h, w, 3)`` uint8) rectified and resized into ``out``
        ``(H, W, 3)``."""
        vw, vh = self.view_size
        w, h = self.size
        if im.shape[:2] != (vh, vw):
            raise ValueError(f"view {i} has shape {im.shape}, expected ({vh}, {vw}, 3)")
        if self.maps is not None:
            im = cv2.remap(im, self.maps[2 * i], self.maps[2 * i + 1], cv2.INTER_LINEAR)
        if im.shape[:2] == (h, w):
            out[...] = im
        else:
            cv2.resize(im, (w, h), dst=out, interpolation=cv2.INTER_AREA)
        return out


def _scale_roi(roi, sx: float, sy: float) -> list[int]:
    """Scale an (x, y, w, h) valid region, rounding inwards."""
    x, y, w, h = roi
    x0, y0 = int(np.ceil(x * sx - 1e-9)), int(np.ceil(y * sy - 1e-9))
    x1, y1 = int(np.floor((x + w) * sx + 1e-9)), int(np.floor((y + h) * sy + 1e-9))
    return [x0, y0, max(x1 - x0, 0), max(y1 - y0, 0)]


def scale_rectification(rect: Rectification | None, view_size: tuple[int, int],
                        size: tuple[int, int]) -> dict:
    """The rectified camera after resizing ``view_size -> size``, as the JSON written by the stage.

    With ``sx = W_out / W_in``, ``sy = H_out / H_in`` and OpenCV's resize convention (pixel centres:
    ``x_out = (x_in + 0.5) * sx - 0.5``): ``focal_px = f * sx`` (``focal_px_y = f * sy``), ``cx, cy``
    follow the pixel-centre mapping, a disparity scales by ``sx``, and ``Q`` is the full-size ``Q``
    composed with the map from output pixels ``(x, y, d, 1)`` to full-size ones (times ``sx`` so that
    ``Q[2, 3] = focal_px``). Hence ``depth_mm = focal_px * baseline_mm / disparity_out`` and
    ``Q @ (x, y, d, 1)`` triangulate output-size disparities directly. ``rect=None`` (an input that was
    already rectified, no calibration): the camera fields are ``None``.
    """
    (wi, hi), (wo, ho) = view_size, size
    sx, sy = wo / wi, ho / hi
    out = {"calibrated": rect is not None, "image_size": [wo, ho], "full_size": [wi, hi], "scale": [sx, sy]}
    if rect is None:
        out.update({"focal_px": None, "focal_px_y": None, "cx": None, "cy": None, "baseline_mm": None,
                    "Q": None, "valid_roi_left": [0, 0, wo, ho], "valid_roi_right": [0, 0, wo, ho],
                    "full": None})
        return out
    f, cx, cy = rect.focal_px, float(rect.P1[0, 2]), float(rect.P1[1, 2])
    # output pixel (x', y', d', 1) -> full-size pixel (x, y, d, 1)
    A = np.array([[1 / sx, 0, 0, 0.5 / sx - 0.5],
                  [0, 1 / sy, 0, 0.5 / sy - 0.5],
                  [0, 0, 1 / sx, 0],
                  [0, 0, 0, 1]])
    Q = sx * (np.asarray(rect.Q, np.float64) @ A)
    out.update({
        "focal_px": f * sx, "focal_px_y": f * sy,
        "cx": (cx + 0.5) * sx - 0.5, "cy": (cy + 0.5) * sy - 0.5,
        "baseline_mm": rect.baseline_mm, "Q": Q.tolist(),
        "valid_roi_left": _scale_roi(rect.roi1, sx, sy), "valid_roi_right": _scale_roi(rect.roi2, sx, sy),
        "full": rect.to_json(),
    })
    return out


def resize_disparity(disp: np.ndarray, size: tuple[int, int], scale: float = GT_SCALE) -> np.ndarray:
    """Encoded GT disparity ``(n, h, w)`` uint16 (``round(d * scale)``, 0 = invalid) -> float32
    ``(n, H, W)`` in output-size pixels (nearest neighbour, values times ``W / w``), NaN = invalid."""
    w, h = size
    n, hi, wi = disp.shape
    out = np.empty((n, h, w), np.float32)
    for i in range(n):
        d = cv2.resize(disp[i], (w, h), interpolation=cv2.INTER_NEAREST_EXACT) if (hi, wi) != (h, w) else disp[i]
        o = d.astype(np.float32) * np.float32((w / wi) / scale)
        o[d == 0] = np.nan
        out[i] = o
    return out


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bool ``(n, h, w)`` -> bool ``(n, H, W)``, nearest neighbour."""
    w, h = size
    m = mask.view(np.uint8) if mask.dtype == bool else (mask != 0).astype(np.uint8)
    return np.stack([cv2.resize(m[i], (w, h), interpolation=cv2.INTER_NEAREST_EXACT) for i in range(len(m))]
                    ).astype(bool) if len(m) else np.zeros((0, h, w), bool)


# ----------------------------------------------------------------------------------------------
# the stage

OUTS = ("frames.npy", "rectification.json")


def declare(rec, size: tuple[int, int], source: stereo_io.StereoSource, store: cache.Cache | None = None
            ) -> cache.Stage:
    """The ingest stage of one recording in ``store``: params (how it is processed) and deps (the identities of the
    files it reads: the opened ``source``, the calibration, the ground truth)."""
    params = {"size": list(size), "layout": rec.layout,
              "frame_range": None if rec.frame_range is None else list(rec.frame_range),
              "rectified": bool(rec.rectified), "alpha": ALPHA, "interpolation": "area",
              "rectify_grid": "supersample-2"}
    calib, gt = rec.calibration, rec.ground_truth
    if calib is not None and not Path(calib).exists():
        raise SiamdepthError("calibration file not found", calib)
    if gt is not None and not Path(gt).exists():
        raise SiamdepthError("ground-truth file not found", gt)
    deps = {"source": source.identity,
            "calibration": None if rec.rectified or calib is None else cache.file_identity(calib),
            "ground_truth": None if gt is None else cache.file_identity(gt)}
    frames = max(int(source.num_frames or 0), 0)  # frames.npy (+ the ground truth's two uint16 maps)
    hint = frames * size[0] * size[1] * (2 * 3 + (4 if gt is not None else 0))
    return cache.Stage(STAGE, VERSION, params, deps, OUTS, size_hint=hint, cache=store)


def ingest_key(rec, size=DEFAULT_SIZE) -> str:
    """The cache key ``ingest_recording`` would use (opens the recording, hashes its files)."""
    size = check_size(size)
    with stereo_io.open_recording(rec) as src:
        return declare(rec, size, src).key


def _check_gt(path: Path, view_size: tuple[int, int], need: int) -> dict:
    """Validate a GT npz's arrays (keys, shapes, frame count) without loading them."""
    w, h = view_size
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError):
        raise SiamdepthError("ground truth is not an .npz file", path) from None
    with zf:
        names = {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
        for k in ("left", "right"):
            if k not in names:
                raise SiamdepthError(f"ground truth has no array '{k}'", path)
        shapes = {}
        for k in ("left", "right", "occ_left", "occ_right"):
            if k not in names:
                continue
            fh, shape, dtype = _npz_member_reader(path, zf, k)
            fh.close()
            if len(shape) != 3 or shape[1:] != (h, w):
                raise SiamdepthError(f"ground-truth array '{k}' has shape {shape}, expected (F, {h}, {w}) "
                                     "for the video's view size", path)
            if shape[0] < need:
                raise SiamdepthError(f"ground-truth array '{k}' has {shape[0]} frames, the recording "
                                     f"needs {need}", path)
            if k in ("left", "right") and dtype != np.uint16:
                raise SiamdepthError(f"ground-truth array '{k}' is {dtype}, expected uint16 (disparity x its 'scale')",
                                     path)
            shapes[k] = (shape, dtype)
        scale = GT_SCALE
        if "scale" in names:
            scale = float(np.load(path)["scale"])
            if not np.isfinite(scale) or scale <= 0:
                raise SiamdepthError(f"ground-truth 'scale' {scale} must be positive", path)
    return {"scale": scale, "arrays": shapes}


def _fill_member(fo, n: int, frame: np.ndarray) -> None:
    """Write ``frame`` ``n`` times into the npz member ``fo`` (``_npz_member_writer``), then close it."""
    for _ in range(n):
        fo.write(frame.data)
    fo.close()


def _write_gt(src: Path, dst: Path, frames: np.ndarray, size: tuple[int, int], scale: float,
              chunk_bytes: int | None = None) -> None:
    """Stream the GT of source frames ``frames`` (sorted, int64) from ``src`` into ``dst`` at the output size,
    reading about ``chunk_bytes`` of input at a time."""
    w, h = size
    n, stop = len(frames), int(frames[-1]) + 1
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED, allowZip64=True) as zout:
        names = {x[:-4] for x in zin.namelist() if x.endswith(".npy")}
        for key in ("left", "right", "occ_left", "occ_right"):
            is_disp = key in ("left", "right")
            out_dtype = np.float32 if is_disp else np.bool_
            fo = _npz_member_writer(zout, key, (n, h, w), out_dtype)
            if key not in names:  # occlusion unknown: nothing marked occluded
                _fill_member(fo, n, np.zeros((h, w), bool))
                continue
            fi, shape, dtype = _npz_member_reader(src, zin, key)
            chunk = max(1, (chunk_bytes or GT_CHUNK_BYTES) // (int(np.prod(shape[1:])) * dtype.itemsize))
            try:
                for i in range(0, stop, chunk):  # read up to the last frame, keep the listed ones
                    block = _read_frames(fi, min(chunk, stop - i), shape[1:], dtype)
                    block = block[frames[(frames >= i) & (frames < i + len(block))] - i]
                    if not len(block):
                        continue
                    res = resize_disparity(block, size, scale) if is_disp else resize_mask(block != 0, size)
                    fo.write(np.ascontiguousarray(res).data)
            except (ValueError, EOFError, OSError, zipfile.BadZipFile, zlib.error) as e:
                raise SiamdepthError(f"ground-truth array '{key}' is damaged ({e})", src) from None
            finally:
                fi.close()
                fo.close()


#: per-frame depth files of a SCARED-style ground-truth folder
DEPTH_GT_SUFFIXES = (".tiff", ".tif")


def depth_gt_files(folder: Path, view_size: tuple[int, int], need: int) -> list[Path]:
    """The per-frame depth files of a ground-truth folder, sorted by name (file k: source frame k): TIFFs of
    ``(H, W)`` depth or ``(H, W, 3)`` points (Z the third channel), float, mm, 0 or NaN invalid, at the views'
    size. Checks the count and the first file's shape (``SiamdepthError`` naming the folder or file)."""
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in DEPTH_GT_SUFFIXES)
    if len(files) < need:
        raise SiamdepthError(f"ground-truth folder holds {len(files)} depth files ({'/'.join(DEPTH_GT_SUFFIXES)}), "
                             f"the recording needs {need}", folder)
    read_depth_gt(files[0], view_size)
    return files


def read_depth_gt(path: Path, view_size: tuple[int, int]) -> np.ndarray:
    """One depth file (``depth_gt_files``) -> ``(H, W)`` float32 depth in mm, NaN = invalid. Read by tifffile
    (scikit-image's reader), which keeps the stored channel order (OpenCV would give a point map's as BGR)."""
    try:
        z = tifffile.imread(path)
    except Exception as e:  # noqa: BLE001 - any unreadable file is one line naming it
        raise SiamdepthError(f"cannot be read as a depth image (TIFF): {e}", path) from None
    w, h = view_size
    if z.ndim == 3 and z.shape[2] >= 3:
        z = z[..., 2]
    if z.ndim != 2 or z.shape != (h, w) or not np.issubdtype(z.dtype, np.floating):
        raise SiamdepthError(f"depth ground truth must be float (H, W) or (H, W, 3) at the views' size {w}x{h}, got "
                             f"{z.dtype} {z.shape}", path)
    z = z.astype(np.float32)
    z[~(np.isfinite(z) & (z > 0))] = np.nan
    return z


def _write_depth_gt(files: list[Path], dst: Path, frames: np.ndarray, size: tuple[int, int],
                    view_size: tuple[int, int], focal_baseline: float) -> None:
    """gt.npz of the source frames ``frames`` from per-frame depth files: ``left`` = ``f B / Z`` at the view's
    size, resized to ``size`` as ``resize_disparity`` does (nearest, values x ``W / w``); ``right`` all NaN."""
    w, h = size
    n = len(frames)
    with zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED, allowZip64=True) as zout:
        fo = _npz_member_writer(zout, "left", (n, h, w), np.float32)
        for f in frames:
            d = np.float32(focal_baseline) / read_depth_gt(files[int(f)], view_size)
            d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST_EXACT) * np.float32(w / view_size[0])
            fo.write(np.ascontiguousarray(d, np.float32).data)
        fo.close()
        _fill_member(_npz_member_writer(zout, "right", (n, h, w), np.float32), n, np.full((h, w), np.nan, np.float32))
        for key in ("occ_left", "occ_right"):
            _fill_member(_npz_member_writer(zout, key, (n, h, w), np.bool_), n, np.zeros((h, w), bool))


def ingest_recording(rec, size=DEFAULT_SIZE, *, threads: int = 0, progress: bool = True,
                     log: Log | None = None, max_damaged: float = stereo_io.DEFAULT_MAX_DAMAGED,
                     store: cache.Cache | None = None) -> Path:
    """Decode, rectify and resize one manifest ``Recording`` into its cache folder (see module doc).

    ``size = (W, H)`` of the output views; ``store``: the cache (None: ``Cache.resolve()``). Returns the done
    folder. Bad input raises ``SiamdepthError``
    naming the file, and no cache entry is left; a recording with more than ``max_damaged`` (a fraction)
    of its frames lost raises one too (module doc).
    """
    size = check_size(size)
    with stereo_io.open_recording(rec, threads=threads) as src:
        result = cache.run_stage(declare(rec, size, src, store or cache.Cache.resolve()),
                                 lambda folder, manifest: _write_entry(folder, manifest, rec, src, size, progress,
                                                                       max_damaged))
    stereo_io.check_damage(damage_of(result.manifest), max_damaged, rec.video)
    if log:
        log(f"ingest {rec.id}: reused {result.folder}" if result.reused else
            f"ingest {rec.id}: wrote {result.manifest['frames']} frames to {result.folder}")
    return result.folder


def _write_entry(folder: Path, manifest: dict, rec, src: stereo_io.StereoSource, size: tuple[int, int],
                 progress: bool, max_damaged: float) -> None:
    """The work of the stage: stream the recording's pairs into ``folder``, then its rectification and GT."""
    rect = stereo_io.load_rectification(rec, src.view_size, rec.rectified)
    start = rec.frame_range[0] if rec.frame_range else 0
    gt_info = None
    depth_gt = rec.ground_truth is not None and Path(rec.ground_truth).is_dir()
    if depth_gt and rect is None:
        raise SiamdepthError("depth ground truth needs a calibration (focal length and baseline) to become "
                             "disparity; this recording is --rectified without one", rec.ground_truth)
    if rec.ground_truth is not None:
        # frame count checked exactly after decoding; here allow the container's one-frame slack
        need = start + max(src.num_frames - 1, 1)
        gt_info = ({"files": depth_gt_files(Path(rec.ground_truth), src.view_size, need)} if depth_gt else
                   _check_gt(Path(rec.ground_truth), src.view_size, need))
    numbers = array.array("q")
    manifest.update({"recording": rec.id, "view_size_in": list(src.view_size), "size": list(size),
                     "fps": src.fps, "frame_start": start})
    w, h = size
    proc = PairProcessor(rect, src.view_size, size)
    buf = np.empty((2, h, w, 3), np.uint8)
    bar = tqdm(total=src.num_frames or None, desc=f"ingest {rec.id}", unit="frame", disable=not progress,
               leave=False)
    with bar, NpyStreamWriter(folder / "frames.npy", (2, h, w, 3), expected_rows=src.num_frames or 0) as writer:
        for index, left, right in prefetch(src.indexed(), PREFETCH, "siamdepth-decode"):
            writer.append(proc(left, right, out=buf))
            numbers.append(index)
            bar.update(1)
    n = writer.rows  # at least one: the source raises when nothing decodes
    stereo_io.refuse_damage(src.damage, max_damaged, rec.video)
    frames = np.frombuffer(numbers, np.int64)
    if src.damage.count:
        np.save(folder / FRAME_INDEX, frames)
    (folder / "rectification.json").write_text(
        json.dumps(scale_rectification(rect, src.view_size, size), indent=2, sort_keys=True))
    if depth_gt:
        files = depth_gt_files(Path(rec.ground_truth), src.view_size, int(frames[-1]) + 1)
        _write_depth_gt(files, folder / "gt.npz", frames, size, src.view_size, rect.focal_px * rect.baseline_mm)
    elif gt_info is not None:
        _check_gt(Path(rec.ground_truth), src.view_size, int(frames[-1]) + 1)
        _write_gt(Path(rec.ground_truth), folder / "gt.npz", frames, size, gt_info["scale"])
    manifest.update({"frames": n, "has_gt": gt_info is not None, "damaged_frames": src.damage.to_json()})
    if gt_info is not None:
        manifest["gt_kind"] = "depth" if depth_gt else "disparity"


def damage_of(manifest: dict) -> stereo_io.Damage:
    """The ``stereo_io.Damage`` an ingest manifest records (none for entries written before it was)."""
    return stereo_io.Damage.from_json(manifest.get("damaged_frames"), manifest["frames"])
