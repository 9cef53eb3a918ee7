"""The ``siamdepth calibrate`` stage: a stereo calibration from a recording of a checkerboard.

Input: a stereo recording in any layout (``stereo_io.open_source``), or two lists of images (``--left`` and
``--right``: folders or glob patterns, paired by sorted file name). The board is looked for on every
``every``-th frame (default: about ``MAX_EXAMINED`` frames spread over the recording); blurred pairs and
near-duplicate poses are dropped and at most ``max_pairs`` diverse ones kept (``checkerboard.select_views``).
Each camera is calibrated alone (``cv2.calibrateCamera``), then both together (``cv2.stereoCalibrate``,
intrinsics refined or fixed), once more without pairs whose error exceeds ``OUTLIER_RATIO`` x the median, and
rectified (``calib.compute_rectification``). The result must pass ``calib.check_calibration``: a recording with
its views swapped (the right camera left of the left one) is refused with that check's message.

Outputs (a cache entry of ``run_stage``, then copied beside the user's ``--out``):

* ``calib.yaml`` (named by ``--out``): OpenCV FileStorage ``M1 D1 M2 D2 R T`` and the image size, written by
  ``calib.write_calibration_yaml`` with the comment ``MARKER`` as its second line, and read back with
  ``calib.load_calibration`` before anything is published;
* ``calibration_report.json``: RMS reprojection errors (per view, stereo), per-pair errors, the pairs used and
  rejected with why, the baseline (mm), the rectified focal length (px) and the median and 95th percentile of
  the corners' vertical offset between the rectified views (px);
* ``calibration_preview.png``: one pair's detected corners (top) and the same pair rectified with horizontal
  lines (bottom).

Each file lands by ``os.replace`` of a finished temporary copy; a failure writes nothing. An existing file at
one of those paths is replaced only when ``siamdepth calibrate`` wrote it (the marker, the report's
``written_by``); anything else is refused in one line.
"""
from __future__ import annotations

import glob
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from pipeline.errors import SiamdepthError
from pipeline.io import cache
from pipeline.io import calib as calib_io
from pipeline.io.checkerboard import Board, align_order, detect, edge_width, pose_descriptor, select_views
from pipeline.io.stereo_io import IMAGE_EXTS, check_image_pairs, list_images, open_source, read_image
from pipeline.stages.rectify import draw_preview

NAME, VERSION = "calibrate", 1
CALIB_FILE, REPORT_FILE, PREVIEW_FILE = "calib.yaml", "calibration_report.json", "calibration_preview.png"
OUTS = (CALIB_FILE, REPORT_FILE, PREVIEW_FILE)
WRITTEN_BY = "siamdepth calibrate"
MARKER = f"# written by {WRITTEN_BY}"
MAX_EXAMINED = 200
OUTLIER_RATIO, OUTLIER_FLOOR_PX = 3.0, 0.5
DISTORTION_MODELS = {  # name -> cv2 flags of calibrateCamera / stereoCalibrate
    "standard": 0,  # k1 k2 p1 p2 k3
    "no-k3": cv2.CALIB_FIX_K3,  # k1 k2 p1 p2, k3 = 0: narrow lenses
    "radial": cv2.CALIB_ZERO_TANGENT_DIST,  # k1 k2 k3, p1 = p2 = 0
    "rational": cv2.CALIB_RATIONAL_MODEL,  # 8 coefficients: wide-angle lenses
}
STEREO_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-9)


@dataclass(frozen=True)
class CalibrateConfig:
    """What changes the result: the board, the frame subsample, the selection and the camera model."""

    board: Board
    every: int | None = None  # None: about MAX_EXAMINED frames spread over the recording
    max_pairs: int = 40
    min_pairs: int = 10
    distortion: str = "standard"
    refine_intrinsics: bool = True

    def __post_init__(self):
        if self.distortion not in DISTORTION_MODELS:
            raise ValueError(f"distortion '{self.distortion}' is not one of {', '.join(DISTORTION_MODELS)}")
        if not 3 <= self.min_pairs <= self.max_pairs:
            raise ValueError(f"need 3 <= min_pairs <= max_pairs, got {self.min_pairs} and {self.max_pairs}")

    def params(self) -> dict:
        return {"board": [self.board.cols, self.board.rows], "square_mm": self.board.square_mm,
                "every": self.every, "max_pairs": self.max_pairs, "min_pairs": self.min_pairs,
                "distortion": self.distortion, "intrinsics": "refine" if self.refine_intrinsics else "fixed"}


# ----------------------------------------------------------------------------------------------
# image lists (--left / --right)


def image_list(spec: str | Path) -> list[Path]:
    """The images of a folder (``stereo_io.list_images``), or the files a glob pattern matches, sorted by name
    (``IMAGE_EXTS`` only)."""
    p = Path(spec)
    if p.is_dir():
        return list_images(p)
    files = [f for f in sorted(Path(f) for f in glob.glob(str(spec)))
             if f.is_file() and not f.name.startswith(".") and f.suffix.lower() in IMAGE_EXTS]
    if not files:
        raise SiamdepthError(f"no images ({', '.join(IMAGE_EXTS)}) match", spec)
    return files


class ImagePairs:
    """Left and right image lists paired by sorted name; iterates ``(left, right)`` RGB uint8 like a
    ``StereoSource`` (``view_size``, ``num_frames``, ``identity``, ``paths``) and names its frames."""

    def __init__(self, left: str | Path, right: str | Path):
        self.left, self.right = image_list(left), image_list(right)
        self.paths = (Path(left), Path(right))
        self.view_size = check_image_pairs(self.left, self.right, left, right)
        self.num_frames = len(self.left)

    @property
    def identity(self) -> dict:
        return {side: [[f.name, cache.file_identity(f)["sha256"]] for f in files]
                for side, files in (("left", self.left), ("right", self.right))}

    def name(self, i: int) -> str:
        return f"{self.left[i].name} | {self.right[i].name}"

    def __iter__(self):
        w, h = self.view_size
        for lp, rp in zip(self.left, self.right, strict=True):
            pair = read_image(lp), read_image(rp)
            for p, im in zip((lp, rp), pair, strict=True):
                if im.shape[:2] != (h, w):
                    raise SiamdepthError(f"image is {im.shape[1]}x{im.shape[0]}, the first ones are {w}x{h}", p)
            yield pair

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None


def open_input(video: str | Path | None, layout: str | None = None, right: str | Path | None = None,
               left: str | Path | None = None):
    """A ``StereoSource`` for ``video`` (layout default as infer: side-by-side; with ``right``, frames for a
    folder, else separate), or ``ImagePairs(left, right)``."""
    if video is None:
        return ImagePairs(left, right)
    if layout is None:
        layout = "side-by-side" if right is None else ("frames" if Path(right).is_dir() else "separate")
    return open_source(video, layout, right=right)


# ----------------------------------------------------------------------------------------------
# finding the board


@dataclass
class Views:
    """What a scan found: per candidate pair its frame, label, corners (right ordered as left) and edge width;
    the frames rejected on the way (``{"frame", "reason"}``) and one pair kept for the preview."""

    image_size: tuple[int, int]
    frames: list[int] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)
    left: list[np.ndarray] = field(default_factory=list)
    right: list[np.ndarray] = field(default_factory=list)
    widths: list[float] = field(default_factory=list)
    rejected: list[dict] = field(default_factory=list)
    examined: int = 0
    preview: tuple | None = None  # (left RGB, right RGB, left corners, right corners)


def _label(source, i: int) -> str:
    return f"frame {i} ({source.name(i)})" if hasattr(source, "name") else f"frame {i}"


def scan(source, board: Board, every: int | None, progress: bool = True) -> Views:
    """Look for ``board`` in every ``every``-th pair of ``source`` (left view first), with a tqdm bar."""
    n = source.num_frames
    every = every or max(1, -(-n // MAX_EXAMINED) if n else 1)
    views = Views(tuple(source.view_size))
    centre, best_gap = np.array(views.image_size, np.float64) / 2, np.inf
    with source:
        bar = tqdm(source, total=n or None, desc="calibrate", unit="frame", disable=not progress, leave=False)
        for i, (left, right) in enumerate(bar):
            if i % every:
                continue
            views.examined += 1
            gl, gr = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
            cl = detect(gl, board)
            cr = None if cl is None else detect(gr, board)
            if cl is None or cr is None:
                views.rejected.append({"frame": i, "reason": f"no board in the {'left' if cl is None else 'right'} "
                                                             "view", "label": _label(source, i)})
                continue
            cr = align_order(cl, cr, board)
            views.frames.append(i)
            views.labels.append(_label(source, i))
            views.left.append(cl)
            views.right.append(cr)
            views.widths.append(max(edge_width(gl, board, cl), edge_width(gr, board, cr)))
            gap = float(np.linalg.norm(cl.mean(0) - centre))
            if gap < best_gap:  # the board nearest the image centre shows the rectification best
                views.preview, best_gap = (left.copy(), right.copy(), cl, cr), gap
        bar.close()
    return views


# ----------------------------------------------------------------------------------------------
# the calibration


@dataclass
class Fit:
    """A stereo calibration and its errors (RMS reprojection, px); ``pair_errors: (n, 2)`` left, right."""

    calib: calib_io.StereoCalibration
    rms_left: float
    rms_right: float
    rms_stereo: float
    pair_errors: np.ndarray


def fit_stereo(obj: np.ndarray, pts_l: list[np.ndarray], pts_r: list[np.ndarray], size: tuple[int, int],
               distortion: str, refine_intrinsics: bool) -> Fit:
    """Mono calibration of each view, then ``stereoCalibrateExtended``. ``obj: (N, 3)`` mm, points ``(N, 2)``
    px per pair; ``size = (w, h)``. T comes out in mm, ``X_r = R X_l + T`` (the ``calib`` convention)."""
    flags = DISTORTION_MODELS[distortion]
    objs = [obj] * len(pts_l)
    rms_l, K1, D1, _, _ = cv2.calibrateCamera(objs, pts_l, size, None, None, flags=flags)
    rms_r, K2, D2, _, _ = cv2.calibrateCamera(objs, pts_r, size, None, None, flags=flags)
    sflags = flags | (cv2.CALIB_USE_INTRINSIC_GUESS if refine_intrinsics else cv2.CALIB_FIX_INTRINSIC)
    rms, K1, D1, K2, D2, R, T, _, _, _, _, errs = cv2.stereoCalibrateExtended(
        objs, pts_l, pts_r, K1, D1, K2, D2, size, np.eye(3), np.zeros((3, 1)), flags=sflags,
        criteria=STEREO_CRITERIA)
    c = calib_io.StereoCalibration(K1, D1.ravel(), K2, D2.ravel(), R, T.ravel(), tuple(size))
    return Fit(c, float(rms_l), float(rms_r), float(rms), np.asarray(errs, np.float64).reshape(-1, 2))


def vertical_offsets(c: calib_io.StereoCalibration, rect: calib_io.Rectification, pts_l: np.ndarray,
                     pts_r: np.ndarray) -> np.ndarray:
    """``y_left - y_right`` (px) of corresponding corners ``(N, 2)`` once undistorted and rectified."""
    ul = cv2.undistortPoints(pts_l.reshape(-1, 1, 2), c.K1, c.D1, R=rect.R1, P=rect.P1).reshape(-1, 2)
    ur = cv2.undistortPoints(pts_r.reshape(-1, 1, 2), c.K2, c.D2, R=rect.R2, P=rect.P2).reshape(-1, 2)
    return ul[:, 1] - ur[:, 1]


def _reason_kind(reason: str) -> str:
    return reason.split(":")[0].split(" of ")[0]


def _too_few(views: Views, kept: int, cfg: CalibrateConfig, path: Path) -> SiamdepthError:
    if not views.frames:
        return SiamdepthError(f"no {cfg.board.cols}x{cfg.board.rows} checkerboard found in any of the "
                              f"{views.examined} frames examined (--board counts INNER corners: a board of 10x7 "
                              "squares is 9x6)", path)
    kinds: dict[str, int] = {}
    for r in views.rejected:
        kinds[_reason_kind(r["reason"])] = kinds.get(_reason_kind(r["reason"]), 0) + 1
    why = ", ".join(f"{v} {k}" for k, v in kinds.items())
    return SiamdepthError(f"only {kept} usable checkerboard pairs of {views.examined} frames examined, need at "
                          f"least {cfg.min_pairs} (--min-pairs); rejected: {why}", path)


def calibrate_views(views: Views, cfg: CalibrateConfig, path: Path) -> tuple[Fit, list[int]]:
    """Select, fit, drop outliers once and refit. Returns the fit and the used candidate indices; every other
    candidate is appended to ``views.rejected`` with why. Raises ``SiamdepthError`` below ``min_pairs``."""
    descs = [pose_descriptor(c, cfg.board, views.image_size) for c in views.left]
    kept, why = select_views(descs, views.widths, cfg.max_pairs, views.labels)
    if len(kept) < cfg.min_pairs:
        views.rejected += [{"frame": views.frames[i], "reason": r, "label": views.labels[i]} for i, r in why.items()]
        raise _too_few(views, len(kept), cfg, path)
    obj = cfg.board.object_points()

    def fit(idx: list[int]) -> Fit:
        return fit_stereo(obj, [views.left[i] for i in idx], [views.right[i] for i in idx], views.image_size,
                          cfg.distortion, cfg.refine_intrinsics)

    result = fit(kept)
    err = result.pair_errors.max(1)
    limit = max(OUTLIER_FLOOR_PX, OUTLIER_RATIO * float(np.median(err)))
    bad = [k for k, e in zip(kept, err, strict=True) if e > limit]
    if bad and len(kept) - len(bad) >= cfg.min_pairs:
        for k, e in zip(kept, err, strict=True):
            if e > limit:
                why[k] = f"outlier: reprojection error {e:.3f} px > {limit:.3f} px (3x the median)"
        kept = [k for k in kept if k not in bad]
        result = fit(kept)
    views.rejected += [{"frame": views.frames[i], "reason": r, "label": views.labels[i]} for i, r in why.items()]
    views.rejected.sort(key=lambda r: r["frame"])
    return result, kept


# ----------------------------------------------------------------------------------------------
# outputs


def build_report(views: Views, fit: Fit, kept: list[int], rect: calib_io.Rectification,
                 cfg: CalibrateConfig, source) -> dict:
    """The ``calibration_report.json`` contents (errors in px, lengths in mm)."""
    pairs, all_dy = [], []
    for k, i in enumerate(kept):
        dy = vertical_offsets(fit.calib, rect, views.left[i], views.right[i])
        all_dy.append(np.abs(dy))
        pairs.append({"frame": views.frames[i], "label": views.labels[i],
                      "error_left_px": float(fit.pair_errors[k, 0]), "error_right_px": float(fit.pair_errors[k, 1]),
                      "vertical_offset_median_px": float(np.median(np.abs(dy))), "edge_width_px": views.widths[i]})
    dy = np.concatenate(all_dy)
    c = fit.calib
    return {
        "written_by": WRITTEN_BY, "version": VERSION,
        "input": [str(p) for p in source.paths], "layout": getattr(source, "layout", "images"),
        "settings": cfg.params(), "image_size": list(views.image_size),
        "frames_examined": views.examined, "pairs_detected": len(views.frames), "pairs_used": len(kept),
        "rms_px": {"left": fit.rms_left, "right": fit.rms_right, "stereo": fit.rms_stereo},
        "baseline_mm": c.baseline_mm, "rectified_focal_px": rect.focal_px,
        "vertical_offset_px": {"median": float(np.median(dy)), "p95": float(np.percentile(dy, 95)),
                               "max": float(dy.max())},
        "focal_px": {"left": [float(c.K1[0, 0]), float(c.K1[1, 1])], "right": [float(c.K2[0, 0]), float(c.K2[1, 1])]},
        "T_mm": c.T.tolist(), "rectification": rect.to_json(),
        "pairs": pairs, "rejected": views.rejected,
    }


def draw_calibration_preview(views: Views, rect: calib_io.Rectification, board: Board) -> np.ndarray:
    """``(2H, 2W, 3)`` RGB: the preview pair with its detected corners (top), rectified with lines (bottom)."""
    left, right, cl, cr = views.preview
    top = []
    for im, c in ((left, cl), (right, cr)):
        im = np.ascontiguousarray(im.copy())
        cv2.drawChessboardCorners(im, board.pattern, c.reshape(-1, 1, 2), True)
        top.append(im)
    rl, rr = calib_io.rectify_pair(left, right, rect)
    return np.concatenate([np.concatenate(top, axis=1), draw_preview(rl, rr)], axis=0)


def write_calibration(path: Path, c: calib_io.StereoCalibration) -> None:
    """``calib.write_calibration_yaml`` plus ``MARKER`` as the second line (a YAML comment OpenCV skips), then
    read back with ``calib.load_calibration``: what is published is what ``--calib`` will read."""
    calib_io.write_calibration_yaml(path, c)
    head, rest = path.read_text().split("\n", 1)
    path.write_text(f"{head}\n{MARKER}\n{rest}")
    back = calib_io.load_calibration(path)
    for a, b in ((back.K1, c.K1), (back.D1, c.D1), (back.K2, c.K2), (back.D2, c.D2), (back.R, c.R), (back.T, c.T)):
        if not np.allclose(a, b, rtol=1e-9, atol=1e-12):
            raise RuntimeError(f"{path} does not read back as written")


def _is_ours(path: Path) -> bool:
    """Whether the existing ``path`` (calibration, report or preview) was written by ``siamdepth calibrate``."""
    if path.is_symlink() or not path.is_file():
        return False
    if path.name == PREVIEW_FILE:
        return _is_ours(path.with_name(REPORT_FILE))
    try:
        if path.name == REPORT_FILE:
            return json.loads(path.read_text()).get("written_by") == WRITTEN_BY
        with open(path, "rb") as fh:
            head = fh.read(512).decode("utf-8", "replace")
    except (OSError, ValueError, AttributeError):
        return False
    return head.splitlines()[1:2] == [MARKER]


def check_out(out: Path) -> None:
    """Refuse (one line) to replace anything at ``out`` or beside it that ``siamdepth calibrate`` did not write."""
    if out.is_dir():
        raise SiamdepthError("is a folder; --out names the calibration file to write, e.g. calib.yaml", out)
    for p in (out, out.with_name(REPORT_FILE), out.with_name(PREVIEW_FILE)):
        if (p.exists() or p.is_symlink()) and not _is_ours(p):
            raise SiamdepthError("exists and was not written by siamdepth calibrate; refusing to replace it "
                                 "(choose another --out, or move the file)", p)


def publish(folder: Path, out: Path, report: dict) -> None:
    """Copy the finished entry's files to ``out`` and beside it (the report as ``report``, this run's): every file
    written to a temporary name first, then each renamed into place (``os.replace``), the calibration last."""
    out.parent.mkdir(parents=True, exist_ok=True)
    targets = [(folder / PREVIEW_FILE, out.with_name(PREVIEW_FILE)), (None, out.with_name(REPORT_FILE)),
               (folder / CALIB_FILE, out)]
    tmps = [dst.with_name(f".{dst.name}.{uuid.uuid4().hex[:8]}.tmp") for _, dst in targets]
    try:
        for (src, _), tmp in zip(targets, tmps, strict=True):
            if src is None:
                tmp.write_text(json.dumps(report, indent=2))
            else:
                shutil.copyfile(src, tmp)
        check_out(out)
        for (_, dst), tmp in zip(targets, tmps, strict=True):
            os.replace(tmp, dst)
    finally:
        for tmp in tmps:
            tmp.unlink(missing_ok=True)


@dataclass
class CalibrationResult:
    out: Path
    report: dict
    reused: bool
    entry: Path | None = None  # the cache entry it came from


def run_calibrate(cfg: CalibrateConfig, out: str | Path, video: str | Path | None = None, *,
                  layout: str | None = None, right: str | Path | None = None, left: str | Path | None = None,
                  progress: bool = True, store: cache.Cache | None = None) -> CalibrationResult:
    """Calibrate from ``video`` (or ``left`` + ``right`` images) into ``out`` through the cache ``store`` (None:
    ``Cache.resolve()``; see the module doc)."""
    out = Path(out)
    check_out(out)
    source = open_input(video, layout, right, left)
    stage = cache.Stage(NAME, VERSION, cfg.params(), {"input": source.identity}, OUTS,
                        cache=store or cache.Cache.resolve())

    def work(tmp: Path, manifest: dict) -> None:
        views = scan(source, cfg.board, cfg.every, progress)
        fit, kept = calibrate_views(views, cfg, source.paths[0])
        calib_io.check_calibration(fit.calib, source.paths[0])
        rect = calib_io.compute_rectification(fit.calib, views.image_size, alpha=0.0)
        report = build_report(views, fit, kept, rect, cfg, source)
        write_calibration(tmp / CALIB_FILE, fit.calib)
        cache.write_json_atomic(tmp / REPORT_FILE, report)
        im = draw_calibration_preview(views, rect, cfg.board)
        if not cv2.imwrite(str(tmp / PREVIEW_FILE), cv2.cvtColor(im, cv2.COLOR_RGB2BGR)):
            raise SiamdepthError(f"cannot write {PREVIEW_FILE}", tmp)
        manifest["pairs_used"] = len(kept)

    result = cache.run_stage(stage, work)
    report = json.loads((result.folder / REPORT_FILE).read_text())
    # a reused entry may come from another path with the same content: the report names this run's input
    report["input"] = [str(p) for p in source.paths]
    publish(result.folder, out, report)
    return CalibrationResult(out, report, result.reused, result.folder)
