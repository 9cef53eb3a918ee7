"""What the infer stage writes, and how an infer output folder is recognised as ours.

Files of one recording (a cache entry ``<cache root>/infer/<key>/``, exported to ``--out``)
------------------------------------------------------------------------------------------
Every map is written at the OUTPUT SIZE (``output_size``: ``--output-size native``, the default, is the rectified
view's size, at most ``MAX_OUTPUT_WIDTH`` wide; or WxH): the network runs at its own size and its left map is
upsampled to the output size (``infer_stream.upsample_disparity``), disparities in output pixels.
- ``disparity.mp4``: H.264, the input's frame rate and frame count, frame k showing source frame
  ``frame_range start + k``, so it stays in sync with the input: a source frame that could not be decoded
  (a damaged recording, see ``summary.json``'s ``damaged_frames``) repeats the previous output frame, and one
  before the first decoded frame is black. Each frame = the rectified left view at the
  output size | its colour-mapped left disparity (``magma``, bright = high disparity = near, as the
  paper's Fig. 2). ONE colour scale for the whole video, chosen from the first frame
  (``plots.auto_disparity_range``: its 1st..99th percentile widened by ``COLOUR_MARGIN`` of the span on each
  side, clipped to the model's range) and frozen; ``summary.json`` records it (``colour_scale``). The encoder is
  single-threaded: its bytes are then identical across machines.
- ``ssim.csv``: one row per decoded frame: ``frame`` (index in the source video, frame_range included; a frame
  that could not be decoded has no row), ``time_s``
  (= frame / fps), ``ssim_left`` (I_l vs I_l*), ``ssim_right`` (I_r vs I_r*), ``ssim_mean``,
  ``disp_mean_px``, ``disp_p5_px``, ``disp_p95_px`` (of D_l; nearest-rank percentiles), ``lr_consistency_px``
  and, when a calibration gives focal length and baseline, ``depth_median_mm`` (median of f B / d over the left
  map). Disparities are in pixels of the RECTIFIED INPUT resolution (network pixels x ``in_w / net_w``); SSIM and
  the statistics are computed at the network resolution, as in the paper (192x96).
- ``summary.json``: frames, mean/std of each CSV column, and ``table2``: the recording's mean SSIM as the
  paper's Table 2 pools it (``metrics.pooled_ssim``: mean and population std over all 2N per-image SSIMs, the N
  left and N right ones together); ``damaged_frames`` (``pipeline.io.damage.Damage.to_json()``: ``count``, ``expected``
  and the inclusive ``ranges`` of source frames that could not be decoded); seconds, frames/s, checkpoint path
  + sha256, model config, input identity, colour scale, the cache ``key``.
- ``report.html``: one self-contained page of all of it (``pipeline.io.report``).
- ``ssim.png`` (SSIM over time, the legend beside the axes), ``preview.png`` (a few frames: input, disparity,
  reconstruction, error, at the output size; its colour bar in rectified-input pixels, as the CSV and
  ``colour_scale.*_input_px``).
- with ``--save-frames N|all`` (N frames evenly spaced, or every frame), per frame ``NNNNNN`` (source frame number),
  at the output size: ``disparity/NNNNNN.png`` 16-bit, left disparity in the PNG's pixels x 256 (0 =
  invalid: KITTI / Middlebury; a disparity of 256 px or more, beyond the format, is written 0), ``depth/NNNNNN.tiff`` float32 depth in mm (0 = invalid: SCARED; only with a
  calibration), ``confidence/NNNNNN.png`` 8-bit, 255 x (passes the left-right check) x max(0, 1 - |I_l - I_l*| /
  ``CONFIDENCE_ERROR``) (0 = occluded or unreliable; computed at the network size, resized bilinearly).
  ``load_frame`` reads them back.
- with ``--save-raw``, the network's own maps at the NETWORK size: ``disparity_raw/chunk_NNNNN.npz (``frames`` int64 (n,), ``disp_left``,
  ``disp_right`` float16 (n, h, w) in NETWORK pixels, ``depth_mm`` float32 (n, h, w) when calibrated) and
  ``disparity_raw/index.json`` documenting the scale (``disp_scale_to_input_px``: multiply to get
  rectified-input pixels; ``depth_mm = focal_px * baseline_mm / (disp * scale)``). ``load_raw`` reads them.

Ownership of ``--out``: an exported folder holds these files and the marker ``MARKER`` (naming the cache key);
a folder holding anything else is a user's and is never replaced (``owned``, ``cache.check_replaceable``).
"""
from __future__ import annotations

import array
import csv
import json
import shutil
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from models.occlusion import lr_check
from models.warp import reconstruct_left
from pipeline import plots
from pipeline.errors import SiamdepthError
from pipeline.io import cache
from pipeline.io.damage import Damage
from pipeline.io.video import VideoWriter
from pipeline.metrics import pooled_ssim

MARKER = ".siamdepth-infer.json"
WHAT = "a siamdepth infer output"
VIDEO = "disparity.mp4"
CSV_NAME = "ssim.csv"
SUMMARY = "summary.json"
SSIM_PNG = "ssim.png"
PREVIEW_PNG = "preview.png"
RAW_DIR = "disparity_raw"
#: ``--save-frames``: one file per chosen frame in each folder (``FrameFiles``)
DISPARITY_DIR, DEPTH_DIR, CONFIDENCE_DIR = "disparity", "depth", "confidence"
#: the KITTI / Middlebury 16-bit PNG convention: disparity x 256, 0 = invalid
PNG_DISPARITY_SCALE = 256.0
#: channel-mean |I_l - I_l*| (intensities in [0, 1]) at which a pixel's confidence reaches 0
CONFIDENCE_ERROR = 0.1
REPORT_HTML = "report.html"  # pipeline.io.report
#: ``--output-size native``: the rectified view's size, scaled down (aspect kept) to at most this width
MAX_OUTPUT_WIDTH = 1280
OUTPUT_FILES = (VIDEO, CSV_NAME, SUMMARY, SSIM_PNG, PREVIEW_PNG, REPORT_HTML)
CSV_COLUMNS = ("frame", "time_s", "ssim_left", "ssim_right", "ssim_mean", "disp_mean_px", "disp_p5_px",
               "disp_p95_px", "lr_consistency_px")
DEPTH_COLUMN = "depth_median_mm"
RAW_CHUNK = 128  # frames per raw npz chunk
COLOUR_MARGIN = 0.5  # the first frame's 1..99th percentile span, widened by this fraction on each side


def output_size(spec, view_size: tuple[int, int], where=None) -> tuple[int, int]:
    """The size ``(W, H)`` the maps are written at, for ``--output-size``: ``"native"`` (or None) the rectified
    view's ``view_size``, scaled down to ``MAX_OUTPUT_WIDTH`` wide (the height in proportion, rounded, at least
    1) where it is wider; or ``(W, H)`` as given, which may not be larger than the view (``SiamdepthError``)."""
    vw, vh = int(view_size[0]), int(view_size[1])
    if spec is None or spec == "native":
        if vw <= MAX_OUTPUT_WIDTH:
            return vw, vh
        return MAX_OUTPUT_WIDTH, max(1, round(vh * MAX_OUTPUT_WIDTH / vw))
    w, h = int(spec[0]), int(spec[1])
    if w < 1 or h < 1:
        raise SiamdepthError(f"--output-size {w}x{h}: width and height must be positive", where)
    if w > vw or h > vh:
        raise SiamdepthError(f"--output-size {w}x{h} is larger than the rectified view ({vw}x{vh}); give at most "
                             "that, or native", where)
    return w, h


def size_estimate(frames: int, size: tuple[int, int], save_raw: bool, save_frames: int, calibrated: bool,
                  out_size: tuple[int, int] | None = None) -> int:
    """Bytes an infer entry of ``frames`` frames at the network ``size`` and the output size ``out_size``
    (default: ``size``) writes, about (the disk-space check): the video (~1/20 of its raw RGB), the raw maps
    (two float16 maps, float32 depth, at the network size) and the per-frame files (at the output size)."""
    px = size[0] * size[1]
    out_px = px if out_size is None else out_size[0] * out_size[1]
    n_frames = frames if save_frames < 0 else min(save_frames, frames)
    return (frames * 2 * out_px * 3 // 20 + (frames * px * (4 + (4 if calibrated else 0)) if save_raw else 0)
            + n_frames * out_px * (3 + (4 if calibrated else 0)))


def depth_mm(disp_net: np.ndarray, disp_scale: float, focal_baseline: float) -> np.ndarray:
    """Depth (mm) of a map's disparities: ``f B / (d * disp_scale)`` (``disp_scale``: its pixels -> input pixels,
    ``f B`` of the input resolution); inf where d <= 0."""
    d = np.asarray(disp_net, np.float32) * np.float32(disp_scale)
    with np.errstate(divide="ignore"):
        return np.where(d > 0, np.float32(focal_baseline) / np.maximum(d, 1e-12), np.inf).astype(np.float32)


def confidence(left: np.ndarray, right: np.ndarray, disp_left: np.ndarray, disp_right: np.ndarray) -> np.ndarray:
    """Per-pixel confidence in [0, 1] of a left map (module doc): the left-right check
    (``models.occlusion.lr_check``) times ``max(0, 1 - e / CONFIDENCE_ERROR)``, ``e`` the channel mean of
    ``|I_l - I_r(x - D_l)|``. left, right: (h, w, 3) uint8; disparities (h, w) float px. Returns (h, w) float32."""
    d_l, d_r = torch.from_numpy(np.asarray(disp_left, np.float32)), torch.from_numpy(np.asarray(disp_right, np.float32))
    ok, _ = lr_check(d_l, d_r)
    i_l, i_r = (torch.from_numpy(np.asarray(x, np.float32) / 255.0).permute(2, 0, 1)[None] for x in (left, right))
    err = (i_l - reconstruct_left(i_r, d_l[None, None])).abs().mean(1)[0]
    return (ok.float() * (1.0 - err / CONFIDENCE_ERROR).clamp(0.0, 1.0)).numpy().astype(np.float32)


def load_frame(out_dir: str | Path, frame: int) -> dict[str, np.ndarray]:
    """The ``--save-frames`` files of source frame ``frame`` of an infer output: ``disparity`` (h, w) float32 px of
    the files' size (NaN = invalid), ``confidence`` (h, w) float32 in [0, 1], ``depth_mm`` (h, w) float32 (NaN =
    invalid) where written."""
    out_dir, name = Path(out_dir), f"{int(frame):06d}"
    png = out_dir / DISPARITY_DIR / f"{name}.png"
    if not png.is_file():
        raise SiamdepthError(f"no per-frame files of frame {frame} here (infer --save-frames)", out_dir)
    d = cv2.imread(str(png), cv2.IMREAD_UNCHANGED).astype(np.float32)
    out = {"disparity": np.where(d > 0, d / PNG_DISPARITY_SCALE, np.nan).astype(np.float32),
           "confidence": cv2.imread(str(out_dir / CONFIDENCE_DIR / f"{name}.png"), cv2.IMREAD_UNCHANGED)
           .astype(np.float32) / 255.0}
    tiff = out_dir / DEPTH_DIR / f"{name}.tiff"
    if tiff.is_file():
        z = cv2.imread(str(tiff), cv2.IMREAD_UNCHANGED)
        out["depth_mm"] = np.where(z > 0, z, np.nan).astype(np.float32)
    return out


# ----------------------------------------------------------------------------------------------
# the writer (encode thread)


@dataclass
class WriteItem:
    """One batch's results on the CPU."""

    first: int  # index of the batch's first frame in the output (0-based)
    frames: np.ndarray  # (n, 2, h, w, 3) uint8, rectified + resized
    disp_left: np.ndarray  # (n, h, w) float32 network px
    disp_right: np.ndarray
    recon_left: np.ndarray | None  # (n, h, w, 3) uint8, only for batches holding a preview frame
    stats: dict[str, np.ndarray]
    numbers: np.ndarray  # (n,) int64: the source frame number of each frame
    views: np.ndarray | None = None  # (n, H, W, 3) uint8 left views at the output size (None: the network size)
    out_left: np.ndarray | None = None  # (n, H, W) float32 left maps at the output size, output px (with views)

    def shown(self) -> tuple[np.ndarray, np.ndarray]:
        """The left views and left maps at the output size: ``(n, H, W, 3)`` uint8, ``(n, H, W)`` output px."""
        if self.out_left is None:
            return self.frames[:, 0], self.disp_left
        return self.views, self.out_left


class OutputWriter:
    """Consumes model results: video frames, CSV rows, raw chunks, preview frames. ``frame_offset``: the source
    frame number of the video's first frame (the range's start); gaps in the numbers are filled (module doc)."""

    def __init__(self, folder: Path, *, fps: float, frame_offset: int, colour_limit: tuple[float, float] | None,
                 preview_at: list[int], save_raw: bool, disp_scale: float, focal_baseline: float | None,
                 frames_at=None, raw_scale: float | None = None):
        self.folder = folder
        # the CSV's columns: the depth column only with a calibration's focal length and baseline
        columns = CSV_COLUMNS + ((DEPTH_COLUMN,) if focal_baseline is not None else ())
        self.fps, self.columns = fps, columns
        self.colour_limit = colour_limit
        self.colour: tuple[float, float] | None = None
        self.preview_at = set(preview_at)
        self.previews: list[tuple[int, list[np.ndarray]]] = []
        # disp_scale: output px -> input px (the video's, the per-frame files'); raw_scale: network px -> input px
        self.save_raw, self.disp_scale, self.fb = save_raw, disp_scale, focal_baseline
        self.raw_scale = disp_scale if raw_scale is None else raw_scale
        # per-frame values for the summary's mean/std and ssim.png: 8 bytes per value (~80 bytes per frame)
        self.values: dict[str, array.array] = {c: array.array("d") for c in columns}
        self.frames = 0
        self.video = VideoWriter(folder / VIDEO, fps, threads=1, large_threads=2)
        self._shown: np.ndarray | None = None  # the video's last frame
        self._next = frame_offset  # the source frame number the video's next frame shows
        self._csv_fh = open(folder / CSV_NAME, "w", newline="")
        self._csv = csv.writer(self._csv_fh)
        self._csv.writerow(columns)
        self._raw: dict[str, list[np.ndarray]] = {"frames": [], "disp_left": [], "disp_right": []}
        self.raw_chunks: list[dict] = []
        if save_raw:
            (folder / RAW_DIR).mkdir()
        self.frames_at = frames_at  # output indices whose per-frame files are written (None: none)
        self.frame_dirs: tuple[str, ...] = ()
        if frames_at is not None:
            self.frame_dirs = (DISPARITY_DIR, CONFIDENCE_DIR) + ((DEPTH_DIR,) if focal_baseline is not None else ())
            for d in self.frame_dirs:
                (folder / d).mkdir()

    def write(self, item: WriteItem) -> None:
        views, maps = item.shown()
        if self.colour is None:  # frozen from the first frame for the whole video
            self.colour = plots.auto_disparity_range(maps[0], margin=COLOUR_MARGIN, limit=self.colour_limit)
        colour = plots.colorize_disparity(maps, *self.colour)  # (n, H, W, 3)
        n = item.frames.shape[0]
        for i in range(n):
            shown = plots.side_by_side(views[i], colour[i])
            self._fill(int(item.numbers[i]), np.zeros_like(shown) if self._shown is None else self._shown)
            self.video.write(shown)
            self._shown, self._next = shown, int(item.numbers[i]) + 1
        for i in range(n):
            self._row(item, i, colour[i])
            if self.frames_at is not None and item.first + i in self.frames_at:
                self._frame_files(item, i)
        if self.save_raw:
            self._raw["frames"].append(np.asarray(item.numbers, np.int64))
            self._raw["disp_left"].append(item.disp_left.astype(np.float16))
            self._raw["disp_right"].append(item.disp_right.astype(np.float16))
            if sum(len(a) for a in self._raw["frames"]) >= RAW_CHUNK:
                self._flush_raw()
        self.frames += n

    def _fill(self, until: int, frame: np.ndarray) -> None:
        """Video frames for the source frames ``[next, until)`` that were not decoded: ``frame`` repeated."""
        for _ in range(until - self._next):
            self.video.write(frame)
        self._next = max(self._next, until)

    def _row(self, item: WriteItem, i: int, colour: np.ndarray) -> None:
        k = item.first + i
        frame = int(item.numbers[i])
        row = {"frame": frame, "time_s": frame / self.fps}
        row.update({c: float(v[i]) for c, v in item.stats.items()})
        self._csv.writerow([row["frame"], f"{row['time_s']:.6f}"] + [f"{row[c]:.6f}" for c in self.columns[2:]])
        for c in self.columns:
            self.values[c].append(row[c])
        if k in self.preview_at and item.recon_left is not None:
            left = item.frames[i, 0]
            err = np.clip(np.abs(left.astype(np.int16) - item.recon_left[i]).astype(np.uint16) * 4, 0, 255)
            panels = [item.recon_left[i], err.astype(np.uint8)]
            view = item.shown()[0][i]
            if view.shape != left.shape:  # the network-size reconstruction and error shown at the output size
                panels = [cv2.resize(p, view.shape[1::-1], interpolation=cv2.INTER_LINEAR) for p in panels]
            self.previews.append((frame, [view.copy(), colour.copy(), *panels]))

    def _frame_files(self, item: WriteItem, i: int) -> None:
        name = f"{int(item.numbers[i]):06d}"
        d_out = item.shown()[1][i]
        png = np.round(d_out * PNG_DISPARITY_SCALE)
        png = np.where(png <= 65535, np.maximum(png, 0), 0).astype(np.uint16)  # >= 256 px: not storable, invalid
        cv2.imwrite(str(self.folder / DISPARITY_DIR / f"{name}.png"), png)
        conf = confidence(item.frames[i, 0], item.frames[i, 1], item.disp_left[i], item.disp_right[i])
        if conf.shape != d_out.shape:  # computed at the network size, shown at the output size
            conf = cv2.resize(conf, d_out.shape[::-1], interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(str(self.folder / CONFIDENCE_DIR / f"{name}.png"), np.round(conf * 255).astype(np.uint8))
        if self.fb is not None:
            depth = depth_mm(d_out, self.disp_scale, self.fb)
            cv2.imwrite(str(self.folder / DEPTH_DIR / f"{name}.tiff"), np.where(np.isfinite(depth), depth, 0)
                        .astype(np.float32))

    def _flush_raw(self) -> None:
        if not self._raw["frames"]:
            return
        arrays = {k: np.concatenate(v) for k, v in self._raw.items()}
        if self.fb is not None:
            arrays["depth_mm"] = depth_mm(arrays["disp_left"], self.raw_scale, self.fb)
        name = f"chunk_{len(self.raw_chunks):05d}.npz"
        np.savez_compressed(self.folder / RAW_DIR / name, **arrays)
        self.raw_chunks.append({"file": name, "first_frame": int(arrays["frames"][0]),
                                "frames": int(len(arrays["frames"]))})
        self._raw = {k: [] for k in self._raw}

    def close(self, until: int | None = None) -> None:
        """Flush everything; ``until``: the source frame number after the range's last, for a lost tail."""
        if until is not None and self._shown is not None:
            self._fill(until, self._shown)
        self.video.close()
        self._csv_fh.close()
        if self.save_raw:
            self._flush_raw()

    def abort(self) -> None:
        for close in (self.video.close, self._csv_fh.close):
            try:
                close()
            except Exception:  # noqa: BLE001 - already failing; the folder is deleted
                pass


# ----------------------------------------------------------------------------------------------
# summary, raw index, plots


def output_scale(summary: dict) -> float:
    """Output pixels -> rectified-input pixels of a summary (or its head): ``view width / output width`` (a summary
    of maps at the network size has only ``disp_scale_to_input_px``)."""
    return summary.get("disp_scale_output_to_input_px", summary["disp_scale_to_input_px"])


def column_stats(values) -> dict:
    a = np.asarray(values, np.float64)
    a = a[np.isfinite(a)]
    return {"mean": float(a.mean()) if a.size else None, "std": float(a.std()) if a.size else None}


#: a left map whose 5th-95th percentile spread is under this fraction of its mean, on the median frame, is "flat"
FLAT_SPREAD = 0.08


def flat_map_warning(values: dict) -> str | None:
    """The warning for a (nearly) constant map (``FLAT_SPREAD``), from the per-frame CSV columns ``values``
    (``disp_mean_px``, ``disp_p5_px``, ``disp_p95_px``); None for a map that varies."""
    mean, p5, p95 = (np.asarray(values[c], float) for c in ("disp_mean_px", "disp_p5_px", "disp_p95_px"))
    ok = np.isfinite(mean) & np.isfinite(p5) & np.isfinite(p95) & (mean > 0)
    if not ok.any():
        return None
    rel = float(np.median((p95[ok] - p5[ok]) / mean[ok]))
    if rel >= FLAT_SPREAD:
        return None
    return (f"the disparity map is nearly constant: its 5th-95th percentile spread is {rel:.1%} of its mean "
            f"({float(np.median(p5[ok])):.1f}-{float(np.median(p95[ok])):.1f} px on the median frame); unless the "
            "scene is one flat surface facing the camera, the network is not matching this recording: adapt it "
            "(--adapt) or use the two-view match network (--checkpoint of a cpu-match run)")


def write_summary(folder: Path, head: dict, res, warnings: tuple[str, ...] = ()) -> dict:
    """``summary.json`` = ``head`` (what was run on what) + the stream's figures (``res``: a ``StreamResult``);
    ``warnings``: said on every run of it besides the flat-map one (``flat_map_warning``)."""
    scale = output_scale(head)
    vmin, vmax = res.colour
    left, right = np.frombuffer(res.values["ssim_left"]), np.frombuffer(res.values["ssim_right"])
    mean, std = pooled_ssim(left, right)
    summary = {
        **head, "frames": res.frames, "damaged_frames": (res.damage or Damage(res.frames)).to_json(),
        "table2": {"mean_ssim": mean, "std_ssim": std, "n": int(left.size + right.size),
                   "pooling": "metrics.pooled_ssim: mean and population std over every per-image SSIM, the left "
                              "(I_l vs I_l*) and right (I_r vs I_r*) ones together, as the paper's Table 2"},
        **{c: column_stats(res.values[c]) for c in res.values if c not in ("frame", "time_s")},
        "seconds": res.seconds, "frames_per_s": res.frames / res.seconds if res.seconds > 0 else None,
        "colour_scale": {"colormap": "magma", "high": "near (large disparity = bright)",
                         "vmin_px": vmin, "vmax_px": vmax, "units": "output pixels (video resolution)",
                         "vmin_input_px": vmin * scale, "vmax_input_px": vmax * scale,
                         "chosen": f"1st..99th percentile of the first frame's left disparity, widened by "
                                   f"{COLOUR_MARGIN:.0%} of its span on each side (clipped to 0..max_disp * W), "
                                   "then fixed for the whole video"},
        "video_layout": "rectified left view | colour-mapped left disparity, at the output size",
        "files": list(OUTPUT_FILES) + ([RAW_DIR] if res.raw_chunks else []) + list(res.frame_dirs),
        "csv_units": "disparities in pixels of the rectified input resolution; depth_median_mm = median of "
                     "focal_px * baseline_mm / disparity; SSIM and the statistics of the network-size maps",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "warnings": [w for w in (flat_map_warning(res.values), *warnings) if w],
    }
    if res.raw_chunks:
        _write_raw_index(folder, summary, res)
        summary["raw"] = {"folder": RAW_DIR, "chunks": len(res.raw_chunks),
                          "disp_scale_to_input_px": head["disp_scale_to_input_px"]}
    cache.write_json_atomic(folder / SUMMARY, summary)
    return summary


def _write_raw_index(folder: Path, summary: dict, res) -> None:
    calibrated = summary["focal_px"] is not None
    index = {"chunks": res.raw_chunks, "frames": res.frames, "network_size": summary["network_size"],
             "disp_scale_to_input_px": summary["disp_scale_to_input_px"], "dtype": "float16",
             "arrays": {"frames": "int64 (n,): source frame index",
                        "disp_left": "float16 (n, h, w): left disparity in NETWORK pixels",
                        "disp_right": "float16 (n, h, w): right disparity in NETWORK pixels",
                        **({"depth_mm": "float32 (n, h, w): depth of the left map in mm = focal_px * "
                                        "baseline_mm / (disp_left * disp_scale_to_input_px)"} if calibrated else {})},
             "focal_px": summary["focal_px"], "baseline_mm": summary["baseline_mm"],
             "convention": "a left pixel (x, y) with disparity d is seen in the right view at (x - d, y)"}
    cache.write_json_atomic(folder / RAW_DIR / "index.json", index)


def plot_ssim(folder: Path, name: str, values: dict) -> None:
    """``ssim.png`` from the per-frame columns ``values`` (``time_s``, ``ssim_left``, ``ssim_right``, ``ssim_mean``)."""
    plots.plot_ssim_over_time(folder / SSIM_PNG, values["time_s"],
                        {"left": values["ssim_left"], "right": values["ssim_right"], "mean": values["ssim_mean"]},
                        title=f"{name}: SSIM of reconstructions (I_l vs I_l*, I_r vs I_r*)")


def read_columns(folder: Path) -> dict[str, np.ndarray]:
    """The columns of ``folder/ssim.csv`` as float arrays."""
    with open(Path(folder) / CSV_NAME, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {c: np.array([float(r[c]) for r in rows]) for c in (rows[0].keys() if rows else CSV_COLUMNS)}


def write_plots(folder: Path, name: str, res, summary: dict) -> None:
    """``ssim.png`` and ``preview.png`` of a stream (``res``: a ``StreamResult``); the preview does not name the
    recording (the same video under another id shares it: ``pipeline.stages.infer``)."""
    plot_ssim(folder, name, res.values)
    rows = [imgs for _, imgs in res.previews] or [[np.zeros((32, 32, 3), np.uint8)]]
    scale = output_scale(summary)  # the bar in the CSV's and summary's unit
    vmin, vmax = res.colour
    plots.save_preview_grid(folder / PREVIEW_PNG, rows,
                      ["rectified left I_l", "left disparity D_l", "reconstruction I_l*", "|I_l - I_l*| x4"],
                      row_titles=[f"frame {f}" for f, _ in res.previews],
                      title=f"SSIM mean {summary['table2']['mean_ssim']:.3f}",
                      colorbar=(vmin * scale, vmax * scale, "disparity (input px), bright = near"))


def load_raw(out_dir: str | Path) -> Iterator[dict[str, np.ndarray]]:
    """Iterate the ``--save-raw`` chunks of an infer output: dicts ``frames, disp_left, disp_right[, depth_mm]``
    (one chunk in memory at a time). The scale to input pixels is in ``disparity_raw/index.json``."""
    folder = Path(out_dir) / RAW_DIR
    index = folder / "index.json"
    if not index.is_file():
        raise SiamdepthError("no raw disparity here (run infer with --save-raw)", out_dir)
    for chunk in json.loads(index.read_text())["chunks"]:
        with np.load(folder / chunk["file"]) as z:
            yield {k: z[k] for k in z.files}


# ----------------------------------------------------------------------------------------------
# ownership of the user's --out folder


def read_marker(folder: Path) -> dict | None:
    try:
        m = json.loads((folder / MARKER).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return m if isinstance(m, dict) and m.get("stage") == "infer" else None


def owned(p: Path) -> bool:
    """Whether ``p``, an entry of an output folder, is one that an infer output holds."""
    if p.name == MARKER:
        return p.is_file() and read_marker(p.parent) is not None
    if p.name == RAW_DIR:
        return p.is_dir() and all(q.is_file() and (q.name == "index.json" or
                                                   (q.name.startswith("chunk_") and q.suffix == ".npz"))
                                  for q in p.iterdir())
    if p.name in FRAME_FILE_SUFFIX:  # --save-frames folders, export-ply's points/: NNNNNN.<suffix> files only
        return p.is_dir() and all(q.is_file() and ((q.stem.isdigit() and q.suffix == FRAME_FILE_SUFFIX[p.name])
                                                   or (q.name.startswith(".") and q.suffix == ".tmp"))
                                  for q in p.iterdir())
    return p.name in OUTPUT_FILES and not p.is_dir()


#: the per-frame folders an infer output may hold, and their files' suffix
FRAME_FILE_SUFFIX = {DISPARITY_DIR: ".png", CONFIDENCE_DIR: ".png", DEPTH_DIR: ".tiff", "points": ".ply"}


def check_out(out: Path) -> None:
    """SiamdepthError when ``out`` exists and holds anything that is not an infer output of ours."""
    cache.check_replaceable(out, owned, WHAT, marker=MARKER)


def other_result(out: Path, key: str) -> str | None:
    """What ``out`` holds when it is our export of ANOTHER cache key (another checkpoint or settings): its
    checkpoint and network size, else its key; None when it holds an export of ``key`` itself or none."""
    marker = read_marker(out) if out.is_dir() else None
    if marker is None or marker.get("key") == key:
        return None
    try:
        there = json.loads((out / SUMMARY).read_text())
        path = there["checkpoint"]["path"]
        return (f"{there.get('method', 'network')}{'' if path is None else f', checkpoint {path}'}, network size "
                f"{'x'.join(map(str, there['network_size']))}")
    except (OSError, ValueError, KeyError, TypeError):
        return f"cache key {marker.get('key')}"


def check_same_result(out: Path, key: str) -> None:
    """SiamdepthError when ``out`` holds our export of ANOTHER cache key (``other_result``), naming what is
    there: such a result is replaced only with ``--overwrite``."""
    what = other_result(out, key)
    if what:
        raise SiamdepthError(f"holds the infer result of another checkpoint or settings ({what}); pass "
                             "--overwrite to replace it, or another --out", out)


def check_adapted_result(out: Path, recording: str, adapt_cfg) -> None:
    """Before an ``--adapt`` run: SiamdepthError when ``out`` holds our export of a result that this run cannot
    reproduce, i.e. one not adapted to ``recording`` with these adaptation settings (``adapt_cfg``, an
    ``AdaptConfig``). The same adaptation of another base network is left to ``check_same_result`` once the
    adapted network's hash is known."""
    if not out.is_dir() or read_marker(out) is None:
        return
    try:
        there = json.loads((out / SUMMARY).read_text()).get("adapted_from") or {}
    except (OSError, ValueError):
        there = {}
    if there.get("recording") == recording and there.get("adapt") == json.loads(json.dumps(asdict(adapt_cfg))):
        return
    what = "not adapted" if not there else f"adapted to {there.get('recording')} with other settings"
    raise SiamdepthError(f"holds an infer result {what}; pass --overwrite to replace it, or another --out", out)


def _signature(folder: Path) -> dict[str, tuple[int, int]]:
    """The exported files' sizes and times (export-ply's ``points/``, written after the export, left out)."""
    return {p.relative_to(folder).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in folder.rglob("*") if p.is_file() and p.name not in (cache.MANIFEST, MARKER)
            and p.relative_to(folder).parts[0] != "points"}


def holds_export(out: Path, src: Path, key: str) -> bool:
    """Whether ``out`` already is the export of cache entry ``src`` (key ``key``): its marker names the key and
    it holds the same files with the same sizes and modification times (the export copies them with theirs)."""
    marker = read_marker(out) if out.is_dir() else None
    return marker is not None and marker.get("key") == key and _signature(out) == _signature(src)


def clean_leftovers(out: Path) -> None:
    """Remove what a killed export left beside ``out`` (its temporary and set-aside folders)."""
    for pattern in (f".{out.name}.tmp-*", f".{out.name}.old-*"):
        for stale in out.parent.glob(pattern):
            shutil.rmtree(stale, ignore_errors=True)


__all__ = ["OUTPUT_FILES", "CSV_COLUMNS", "DEPTH_COLUMN", "RAW_DIR", "MARKER", "WriteItem", "OutputWriter",
           "write_summary", "write_plots", "load_raw", "load_frame", "confidence", "owned", "check_out", "check_same_result", "check_adapted_result",
           "holds_export",
           "depth_mm", "output_size", "output_scale", "MAX_OUTPUT_WIDTH", "size_estimate"]
