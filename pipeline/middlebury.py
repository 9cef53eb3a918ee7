"""A real stereo clip unlike the training scenes, with ground truth: ``siamdepth middlebury``.

The synthetic set is all surgical tissue; a new user's recordings may not be. This writes a rectified
image-folder recording (Hamlyn's ``frames`` layout) from the one real stereo pair with ground-truth disparity
that ships with scikit-image, a dependency: ``skimage.data.stereo_motorcycle()``, the Middlebury 2014
"Motorcycle" pair (741x500, left disparity 7-60 px, 7 % without ground truth), so that adaptation and the
matchers can be measured on a scene unlike the training scenes without downloading anything.

The clip is a slow pan over the pair: frame ``k`` is the ``CROP`` window of both views at the same offset
``offsets(frames)[k]`` (an ellipse over the spare 101 x 180 px). Cropping both views at one offset leaves every
disparity as it is, so each frame's ground truth is the crop of the pair's. The pair gives the left map only;
the right map (``right_from_left``) is the left one carried to the right view (each left pixel lands at
``x - d``; between two neighbouring left pixels of one surface, less than 1 px of disparity apart, it is
interpolated; where surfaces overlap the nearer one wins; unreached pixels are invalid). Occlusion masks
(``occlusion_masks``) mark the pixels the other view's crop does not see: carried outside it, or behind a
nearer surface there. Right-view pixels hidden from the left view have no ground truth at all (nothing lands
there), so ``occ_right`` marks only the crop's border; they are left out of every measure as invalid.

Files (``<out>/motorcycle/``): ``left/%06d.png``, ``right/%06d.png``, ``gt_disparity.npz`` (the synthetic set's
format: ``left``, ``right`` uint16 = round(d x 64), 0 = invalid; ``occ_left``, ``occ_right``; ``scale``), and
``<out>/middlebury.toml`` listing it as a ``test`` recording (``rectified = true``). The clip is a cache entry
of the stage ``middlebury`` (params: frames; deps: the three source files' identities); ``<out>`` holds
hardlinks to it, and a rerun with the same settings does nothing.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import SiamdepthError
from pipeline.io import cache, manifest
from pipeline.synth.write import save_npz

STAGE = "middlebury"
VERSION = 1
DEFAULT_OUT = Path("data/middlebury")
MANIFEST_NAME = "middlebury.toml"
MARKER = ".middlebury.json"  # in the exported recording folder: the cache key it holds
LOCK_NAME = ".middlebury.lock"
RECORDING = "motorcycle"
CROP = (640, 320)  #: (W, H) of every frame: 2:1 like the synthetic views
FRAMES = 60
GT_SCALE = 64
SOURCES = ("motorcycle_left.png", "motorcycle_right.png", "motorcycle_disp.npz")


def source_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(left, right, disp_left)``: (500, 741, 3) uint8 RGB x2 and (500, 741) float32 px, NaN = no ground
    truth (scikit-image's inf)."""
    # lazy: scikit-image's reader loads only when the clip is built from its source images
    from skimage import data

    left, right, disp = data.stereo_motorcycle()
    disp = np.where(np.isfinite(disp), disp, np.nan).astype(np.float32)
    return left, right, disp


def source_files() -> list[Path]:
    """The three files ``source_pair`` reads (scikit-image's data folder)."""
    # lazy: scikit-image's reader loads only when the clip is built from its source images
    from skimage import data

    root = Path(data.__file__).parent
    return [root / n for n in SOURCES]


def offsets(frames: int, size: tuple[int, int] = (741, 500), crop: tuple[int, int] = CROP) -> np.ndarray:
    """``(frames, 2)`` int ``(x0, y0)`` crop offsets: one turn of an ellipse over the spare margin."""
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    (w, h), (cw, ch) = size, crop
    if cw > w or ch > h:
        raise ValueError(f"crop {cw}x{ch} is larger than the pair ({w}x{h})")
    t = 2 * np.pi * np.arange(frames) / frames
    x = np.round((w - cw) / 2 * (1 - np.cos(t)))
    y = np.round((h - ch) / 2 * (1 - np.sin(t)))
    return np.stack([x, y], 1).astype(np.int64)


def right_from_left(disp_left: np.ndarray) -> np.ndarray:
    """The right view's disparity from the left one's.

    Args:
        disp_left: (H, W) float px, NaN = unknown; a left pixel ``(x, y)`` is seen in the right view at
            ``(x - d, y)``.
    Returns:
        (H, W) float32: at each right pixel the disparity of the nearest surface landing there (linear between
        neighbouring left pixels less than 1 px of disparity apart, i.e. one surface), NaN where none does.
    """
    h, w = disp_left.shape
    out = np.full((h, w), -np.inf, np.float32)
    d0, d1 = disp_left[:, :-1], disp_left[:, 1:]
    x0 = np.arange(w - 1, dtype=np.float32)[None, :] - d0  # where pixel x lands
    x1 = x0 + 1 - (d1 - d0)  # where pixel x + 1 lands
    ok = np.isfinite(d0) & np.isfinite(d1) & (np.abs(d1 - d0) < 1) & (x1 > x0)
    ys, xs = np.nonzero(ok)
    a, b, da, db = x0[ys, xs], x1[ys, xs], d0[ys, xs], d1[ys, xs]
    # every right pixel column xr with a <= xr <= b (at most 2 of them: b - a < 2)
    for k in (0, 1):
        xr = np.ceil(a) + k
        hit = (xr <= b) & (xr >= 0) & (xr <= w - 1)
        t = (xr[hit] - a[hit]) / (b[hit] - a[hit])
        d = da[hit] + t * (db[hit] - da[hit])
        np.maximum.at(out, (ys[hit], xr[hit].astype(np.int64)), d.astype(np.float32))
    # single valid pixels (no valid neighbour on one surface): rounded landing place
    lone = np.isfinite(disp_left)
    lone[:, :-1] &= ~ok
    lone[:, 1:] &= ~ok
    ys, xs = np.nonzero(lone)
    xr = np.round(xs - disp_left[ys, xs]).astype(np.int64)
    keep = (xr >= 0) & (xr < w)
    np.maximum.at(out, (ys[keep], xr[keep]), disp_left[ys[keep], xs[keep]])
    out[~np.isfinite(out)] = np.nan
    return out


def occlusion_masks(disp_left: np.ndarray, disp_right: np.ndarray, tol: float = 1.0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``(occ_left, occ_right)`` bool (H, W): True where the pixel lands outside the other view's frame, or
    where the other view's map at its landing place is more than ``tol`` px larger (a nearer surface hides
    it). Pixels without ground truth are False (they are left out of every measure anyway)."""
    def occluded(disp: np.ndarray, other: np.ndarray, sign: int) -> np.ndarray:
        h, w = disp.shape
        xs = np.arange(w)[None, :] + sign * np.nan_to_num(disp)
        xi = np.round(xs).astype(np.int64)
        inside = (xi >= 0) & (xi < w)
        there = other[np.arange(h)[:, None], np.clip(xi, 0, w - 1)]
        hidden = inside & np.isfinite(there) & (there > disp + tol)
        return np.isfinite(disp) & (~inside | hidden)

    return occluded(disp_left, disp_right, -1), occluded(disp_right, disp_left, +1)


def clip_gt(disp_left: np.ndarray, disp_right: np.ndarray, offs: np.ndarray, crop: tuple[int, int] = CROP
            ) -> dict:
    """The clip's ground truth, the synthetic set's arrays: ``left``, ``right`` (F, H, W) uint16 (0 =
    invalid), ``occ_left``, ``occ_right`` (F, H, W) bool (occlusion within each frame's crops)."""
    cw, ch = crop
    gt = {k: [] for k in ("left", "right", "occ_left", "occ_right")}
    for x0, y0 in offs:
        dl, dr = disp_left[y0:y0 + ch, x0:x0 + cw], disp_right[y0:y0 + ch, x0:x0 + cw]
        ol, orr = occlusion_masks(dl, dr)
        for k, d in (("left", dl), ("right", dr)):
            gt[k].append(np.where(np.isfinite(d), np.clip(np.round(np.nan_to_num(d) * GT_SCALE), 1, 65535), 0)
                         .astype(np.uint16))
        gt["occ_left"].append(ol)
        gt["occ_right"].append(orr)
    return {k: np.stack(v) for k, v in gt.items()}


def write_clip(folder: Path, frames: int = FRAMES) -> None:
    """Write the clip's files (module doc) into the existing, empty ``folder``."""
    left, right, disp = source_pair()
    offs = offsets(frames, (left.shape[1], left.shape[0]))
    cw, ch = CROP
    for view, img in (("left", left), ("right", right)):
        (folder / view).mkdir()
        bgr = img[:, :, ::-1]
        for k, (x0, y0) in enumerate(offs):
            if not cv2.imwrite(str(folder / view / f"{k:06d}.png"), np.ascontiguousarray(bgr[y0:y0 + ch, x0:x0 + cw])):
                raise SiamdepthError("cannot write an image", folder / view)
    gt = clip_gt(disp, right_from_left(disp), offs)
    save_npz(folder / "gt_disparity.npz", {**gt, "scale": np.array(GT_SCALE, np.int32)})


def clip_stage(frames: int = FRAMES, store: cache.Cache | None = None) -> cache.Stage:
    """The clip's cache entry: params the frames and the crop, deps the source files' identities (refused,
    naming the file, where this scikit-image install lacks one)."""
    files = source_files()
    for p in files:
        if not p.is_file():
            raise SiamdepthError("scikit-image's copy of the Middlebury Motorcycle pair is missing here (this "
                                 "version of scikit-image does not ship it)", p)
    deps = {p.name: cache.file_identity(p) for p in files}
    return cache.Stage(STAGE, VERSION, {"frames": int(frames), "crop": list(CROP)}, deps,
                       ("left", "right", "gt_disparity.npz"), cache=store)


def manifest_text(frames: int) -> str:
    head = (f"A real stereo clip unlike the training scenes: {frames} crops ({CROP[0]}x{CROP[1]}) panning over\n"
            "the Middlebury 2014 Motorcycle pair that scikit-image ships (`siamdepth middlebury`; pipeline/middlebury.py).\n"
            "Evaluate on it: siamdepth eval --manifest <this file> --adapt")
    entry = {"id": RECORDING, "layout": "frames", "video": f"{RECORDING}/left", "right": f"{RECORDING}/right",
             "rectified": True, "split": "test", "ground_truth": f"{RECORDING}/gt_disparity.npz"}
    return manifest.dump_manifest([entry], header=head)


def generate(out: str | Path = DEFAULT_OUT, frames: int = FRAMES, store: cache.Cache | None = None
             ) -> tuple[Path, bool]:
    """Write the clip into ``out`` through the cache ``store`` (None: ``Cache.resolve()``; module doc): returns
    ``(manifest path, made)``; ``made`` is False when ``out`` already held it with these settings. One run at a
    time per ``out`` (a lock, as ``synth``'s)."""
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    stage = clip_stage(frames, store or cache.Cache.resolve())
    text = manifest_text(frames)
    out = cache.output_folder(out)
    mpath, rec = out / MANIFEST_NAME, out / RECORDING
    with cache.file_lock(out / LOCK_NAME):
        if _is_complete(out, stage, text):
            return mpath, False
        what = "a siamdepth middlebury clip"
        ours = {"left", "right", "gt_disparity.npz", MARKER}
        # refused before any work: a folder of someone else's
        cache.check_replaceable(out, lambda p: p.name in (MANIFEST_NAME, RECORDING) or p.name.startswith("."),
                                what)
        cache.check_replaceable(rec, lambda p: p.name in ours, what)
        for stale in [*out.glob(f".{RECORDING}.tmp-*"), *out.glob(f".{RECORDING}.old-*"),
                      *out.glob(f".{MANIFEST_NAME}.*.tmp")]:  # a killed export's leftovers (we hold the lock)
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
        res = cache.run_stage(stage, lambda folder, m: write_clip(folder, frames))
        cache.export_folder(res.folder, rec, lambda p: p.name in ours, what, marker=MARKER,
                            marker_body={"key": stage.key}, link=True)
        cache.write_text_atomic(mpath, text)  # last: the clip is complete
    return mpath, True


def _is_complete(out: Path, stage: cache.Stage, text: str) -> bool:
    rec = out / RECORDING
    try:
        return ((out / MANIFEST_NAME).read_text() == text
                and json.loads((rec / MARKER).read_text()) == {"key": stage.key}
                and all((rec / n).exists() for n in stage.outs))
    except (OSError, ValueError):
        return False
