"""The ``siamdepth infer`` stage: whole-sequence disparity, per-frame SSIM and summaries for recordings.

Pipeline (streamed, memory bounded whatever the recording's length)::

    decode -> split -> rectify -> resize   (decode thread, bounded queue of batches)
      -> network forward, both views       (main thread: ``StereoNet.predict``, ``torch.inference_mode``)
      -> I_l* = I_r(x - D_l), I_r* = I_l(x + D_r)   (``models.warp``), per-frame SSIM (``models.ssim``), stats
         -> colour map + H.264 + CSV rows   (both in the encode thread, bounded queue)

On a CPU the decoder and the H.264 encoder run single-threaded: the cores are the network's, and FFmpeg's
frame threads only add synchronisation there (the encoder is single-threaded everywhere: its frames are
small, and its output is then byte-identical across machines).

``infer_batch`` is the pure per-batch function (tensors in, tensors out; ``forward_disparity`` +
``score_batch``); ``infer_recording`` is the wrapper that reads and writes; ``infer_manifest`` runs it over a
manifest's recordings (sharded: ``--shard K/N`` or RANK/WORLD_SIZE, recordings sorted by id, every N-th).

Speed: device auto (CUDA, ``cuda:$LOCAL_RANK`` under torchrun, else CPU); precision auto = bf16 autocast for
the network (its sigmoid and everything after it stay float32) where the hardware has bf16, channels_last,
batches of 8. Queues hold at most ``QUEUE_DEPTH`` batches, so memory does not grow with the recording
(per-frame statistics are kept as 8-byte values for the summary and plot). The CLI sets
``OMP_WAIT_POLICY=PASSIVE`` before torch is imported: spinning OpenMP workers starve the decode and encode
threads on small machines (6x slower end to end on 2 shared cores without it).

Outputs (``--out``, default ``outputs/<recording>/``; <recording> = manifest id or the video's stem)
--------------------------------------------------------------------------------------------------
- ``disparity.mp4``: H.264, the input's frame rate and frame count; each frame = the rectified left view
  at the network resolution | its colour-mapped left disparity (``magma``, bright = high disparity = near,
  as the paper's Fig. 2). ONE colour scale for the whole video, chosen from the first frame
  (``plots.auto_disparity_range``: its 1st..99th percentile widened by 50 % of the span on each side,
  clipped to the model's range) and frozen; it is recorded in ``summary.json`` (``colour_scale``).
- ``ssim.csv``: one row per frame: ``frame`` (index in the source video, frame_range included), ``time_s``
  (= frame / fps), ``ssim_left`` (I_l vs I_l*), ``ssim_right`` (I_r vs I_r*), ``ssim_mean``,
  ``disp_mean_px``, ``disp_p5_px``, ``disp_p95_px`` (of D_l; nearest-rank percentiles), ``lr_consistency_px`` (mean
  |D_l(x) - D_r(x - D_l(x))|, Eq. 3 in our sign convention) and, when a calibration gives focal length and
  baseline, ``depth_median_mm`` (median of f B / d over the left map). Disparities are in pixels of the
  RECTIFIED INPUT resolution: network-size disparities times ``in_w / net_w``; SSIM is computed at the
  network resolution, as in the paper (192x96).
- ``summary.json``: frames, mean/std of the SSIM columns and ``table2`` (mean/std over all 2N left and
  right SSIMs: the paper's Table 2 figures for this recording), seconds, frames/s, checkpoint path +
  sha256, model config, input identity, colour scale, the cache ``key``.
- ``ssim.png`` (SSIM over time), ``preview.png`` (a few frames: input, disparity, reconstruction, error).
- with ``--save-raw``: ``disparity_raw/chunk_NNNNN.npz`` (``frames`` int64 (n,), ``disp_left``,
  ``disp_right`` float16 (n, h, w) in NETWORK pixels, ``depth_mm`` float32 (n, h, w) when calibrated) and
  ``disparity_raw/index.json`` documenting the scale (``disp_scale_to_input_px``: multiply to get
  rectified-input pixels; ``depth_mm = focal_px * baseline_mm / (disp * scale)``). ``load_raw`` reads them.

Atomicity and ownership: everything is written into ``.<name>.tmp-XXXX`` beside ``--out``; the marker
``.siamdepth-infer.json`` is written last, then the folder is renamed into place. An existing ``--out`` is
replaced only when it is empty or holds nothing but a previous infer output (the marker, and no other
file); anything else is refused with one error line and left untouched.

Cache: key = ``cache.stage_key("infer", VERSION, params, inputs)`` with inputs = the source identity
(file hashes, layout, frame range), the calibration file's identity and the checkpoint's sha256, and params =
network size, precision (bf16/fp32 change the numbers slightly), save_raw. The key is stored in the output's
marker and ``summary.json``; a small record ``cache_root()/infer/<key>/manifest.json`` lists the output
folders holding that result. Same key -> nothing is recomputed: an output already at ``--out`` is reused as
is, one elsewhere is copied. Batch size, device and thread counts do not enter the key.
"""
from __future__ import annotations

import array
import csv
import json
import os
import shutil
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.checkpoint import LoadedModel, load_model  # noqa: F401 (re-exported)
from pipeline.errors import SiamdepthError
from pipeline.io import cache
from pipeline.io.threads import Worker, prefetch
from pipeline.precision import PRECISIONS, cpu_has_bf16, pick_device, pick_precision  # noqa: F401 (re-exported)

STAGE = "infer"
VERSION = 2  # 2: encoder single-threaded (other mp4 bytes)
MARKER = ".siamdepth-infer.json"
VIDEO = "disparity.mp4"
CSV_NAME = "ssim.csv"
SUMMARY = "summary.json"
SSIM_PNG = "ssim.png"
PREVIEW_PNG = "preview.png"
RAW_DIR = "disparity_raw"
OUTPUT_FILES = (VIDEO, CSV_NAME, SUMMARY, SSIM_PNG, PREVIEW_PNG)
CSV_COLUMNS = ("frame", "time_s", "ssim_left", "ssim_right", "ssim_mean", "disp_mean_px", "disp_p5_px",
               "disp_p95_px", "lr_consistency_px")
DEPTH_COLUMN = "depth_median_mm"
DEFAULT_BATCH = 8
QUEUE_DEPTH = 3  # batches in flight between decode -> model and model -> encode
RAW_CHUNK = 128  # frames per raw npz chunk
PREVIEW_FRAMES = 4
COLOUR_MARGIN = 0.5  # the first frame's 1..99th percentile span, widened by this fraction on each side

DEFAULT_OUT_ROOT = Path("outputs")


# ----------------------------------------------------------------------------------------------
# device, precision, model


def resolve_checkpoint(path: str | Path | None) -> tuple[Path, bool]:
    """``(checkpoint, defaulted)``: ``path``, or the most recent trained run's ``best.pt``."""
    if path is not None:
        return Path(path), False
    from pipeline.stages.train import latest_run

    run = latest_run()
    if run is None:
        raise SiamdepthError("no trained model found (run `make train`, or pass --checkpoint FILE)",
                             cache.cache_root() / "train")
    best = run / "best.pt"
    if not best.is_file():
        raise SiamdepthError("the most recent training run has no best.pt (pass --checkpoint FILE)", run)
    return best, True


def check_net_size(size, where=None) -> tuple[int, int]:
    w, h = int(size[0]), int(size[1])
    if w <= 0 or h <= 0 or w % 32 or h % 32:
        raise SiamdepthError(f"network input size {w}x{h}: width and height must be positive multiples of 32",
                             where)
    return w, h


# ----------------------------------------------------------------------------------------------
# the pure per-batch function


@dataclass
class BatchResult:
    """Per-batch outputs. Maps at the network resolution (h, w); ``stats`` per frame, disparities in
    rectified-INPUT pixels (network pixels x ``disp_scale``)."""

    disp_left: torch.Tensor  # (B, 1, h, w) float32, network pixels
    disp_right: torch.Tensor  # (B, 1, h, w) float32, network pixels
    recon_left: torch.Tensor  # (B, 3, h, w) float32 in [0, 1]: I_l* = I_r(x - D_l)
    recon_right: torch.Tensor  # (B, 3, h, w): I_r* = I_l(x + D_r)
    stats: dict[str, torch.Tensor]  # name -> (B,) float32 (CSV columns without frame/time)


def autocast_context(device: torch.device, precision: str):
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def forward_disparity(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor, precision: str = "fp32"
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """The network on both views: (B, 3, h, w) float [0, 1] -> D_l, D_r (B, 1, h, w) float32 network pixels.
    Inputs go in channels_last; ``precision="bf16"`` autocasts the network (its sigmoid stays float32)."""
    with autocast_context(left.device, precision):
        out = model.predict(left.contiguous(memory_format=torch.channels_last),
                            right.contiguous(memory_format=torch.channels_last))
    return out.disp_left.float().contiguous(), out.disp_right.float().contiguous()


def score_batch(left: torch.Tensor, right: torch.Tensor, d_l: torch.Tensor, d_r: torch.Tensor, *,
                disp_scale: float = 1.0, focal_baseline: float | None = None) -> BatchResult:
    """Reconstructions I_l* = I_r(x - D_l), I_r* = I_l(x + D_r) (``models.warp``), their SSIM against the
    inputs (``models.ssim``, float32) and per-frame disparity statistics (see ``infer_batch``)."""
    from models.ssim import ssim
    from models.warp import reconstruct_left, reconstruct_right, warp_horizontal

    left, right = left.float(), right.float()
    rec_l = reconstruct_left(right.contiguous(), d_l)
    rec_r = reconstruct_right(left.contiguous(), d_r)
    s_l = ssim(left, rec_l)  # (models.ssim lays its stack out in NHWC memory itself)
    s_r = ssim(right, rec_r)
    lr = (d_l - warp_horizontal(d_r, d_l, -1)).abs().mean(dim=(1, 2, 3))  # Eq. 3, our sign convention
    flat = d_l.flatten(1)
    n = flat.shape[1]
    p5, p95 = (flat.kthvalue(int(round(q * (n - 1))) + 1, dim=1).values for q in (0.05, 0.95))  # nearest rank
    stats = {
        "ssim_left": s_l,
        "ssim_right": s_r,
        "ssim_mean": 0.5 * (s_l + s_r),
        "disp_mean_px": flat.mean(1) * disp_scale,
        "disp_p5_px": p5 * disp_scale,
        "disp_p95_px": p95 * disp_scale,
        "lr_consistency_px": lr * disp_scale,
    }
    if focal_baseline is not None:
        depth = focal_baseline / (flat * disp_scale).clamp_min(1e-6)
        stats[DEPTH_COLUMN] = depth.median(dim=1).values
    return BatchResult(d_l, d_r, rec_l, rec_r, stats)


def infer_batch(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor, *, precision: str = "fp32",
                disp_scale: float = 1.0, focal_baseline: float | None = None) -> BatchResult:
    """Network forward on both views -> reconstructions -> per-frame SSIM and disparity statistics.

    Args:
        model: eval-mode network with ``predict(left, right)`` (both disparity maps, positive pixels).
        left, right: (B, 3, h, w) float in [0, 1], rectified, at the network size, on the model's device.
        precision: "bf16" (autocast for the network only) or "fp32". Warp and SSIM always run in float32.
        disp_scale: network pixels -> rectified-input pixels (``in_w / net_w``).
        focal_baseline: ``focal_px * baseline_mm`` of the rectified INPUT resolution, for depth (mm).
    Returns:
        ``BatchResult``; ``stats`` holds ``ssim_left, ssim_right, ssim_mean, disp_mean_px, disp_p5_px,
        disp_p95_px, lr_consistency_px`` (+ ``depth_median_mm`` when ``focal_baseline`` is given).
    """
    if left.ndim != 4 or left.shape[1] != 3 or left.shape != right.shape:
        raise ValueError(f"left/right must be (B, 3, h, w) of one shape, got {tuple(left.shape)} and "
                         f"{tuple(right.shape)}")
    d_l, d_r = forward_disparity(model, left, right, precision)
    return score_batch(left, right, d_l, d_r, disp_scale=disp_scale, focal_baseline=focal_baseline)


def depth_mm(disp_net: np.ndarray, disp_scale: float, focal_baseline: float) -> np.ndarray:
    """Depth (mm) of network-size disparities: ``f B / (d * disp_scale)``; inf where d <= 0."""
    d = np.asarray(disp_net, np.float32) * np.float32(disp_scale)
    with np.errstate(divide="ignore"):
        return np.where(d > 0, np.float32(focal_baseline) / np.maximum(d, 1e-12), np.inf).astype(np.float32)


def frames_to_tensors(frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 2, h, w, 3) uint8 (view 0 left, 1 right) -> two (B, 3, h, w) float [0, 1] (channels_last strides)."""
    x = frames.permute(1, 0, 4, 2, 3).float().div_(255.0)
    return x[0], x[1]


def decode_batches(source, rect, size: tuple[int, int], batch_size: int) -> Iterator[np.ndarray]:
    """Raw pairs from ``source`` -> rectified, resized ``(n, 2, h, w, 3) uint8`` batches (n <= batch_size).

    Rectify + resize is the ingest stage's ``PairProcessor`` (the same pixels as the training data: remap onto
    a 2x-output grid, then 2x2 means; ``rect=None``: resize only)."""
    from pipeline.stages.ingest import PairProcessor

    proc = PairProcessor(rect, source.view_size, size)
    w, h = size
    buf = np.empty((batch_size, 2, h, w, 3), np.uint8)
    n = 0
    for left, right in source:
        proc(left, right, buf[n])
        n += 1
        if n == batch_size:
            yield buf
            buf, n = np.empty_like(buf), 0
    if n:
        yield buf[:n]


# ----------------------------------------------------------------------------------------------
# writing the outputs


@dataclass
class _Item:
    first: int  # index of the batch's first frame in the output (0-based)
    frames: np.ndarray  # (n, 2, h, w, 3) uint8, rectified + resized
    disp_left: np.ndarray  # (n, h, w) float32 network px
    disp_right: np.ndarray
    recon_left: np.ndarray | None  # (n, h, w, 3) uint8, only for batches holding a preview frame
    stats: dict[str, np.ndarray]


def to_item(res: BatchResult, frames: np.ndarray, first: int, with_recon: bool) -> _Item:
    """Move a batch's results to the CPU for the encode thread (reconstruction only when a preview needs it)."""
    recon = None
    if with_recon:
        recon = (res.recon_left.clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
    return _Item(first, frames, res.disp_left[:, 0].cpu().numpy(), res.disp_right[:, 0].cpu().numpy(), recon,
                 {k: v.float().cpu().numpy() for k, v in res.stats.items()})


class OutputWriter:
    """Consumes model results (encode thread): video frames, CSV rows, raw chunks, preview frames."""

    def __init__(self, folder: Path, *, fps: float, frame_offset: int, columns: tuple[str, ...],
                 colour_limit: tuple[float, float] | None, preview_at: list[int], save_raw: bool,
                 disp_scale: float, focal_baseline: float | None):
        from pipeline.io.video import VideoWriter

        self.folder = folder
        self.fps, self.offset, self.columns = fps, frame_offset, columns
        self.colour_limit = colour_limit
        self.colour: tuple[float, float] | None = None
        self.preview_at = set(preview_at)
        self.previews: list[tuple[int, list[np.ndarray]]] = []
        self.save_raw, self.disp_scale, self.fb = save_raw, disp_scale, focal_baseline
        # per-frame values for the summary's mean/std and ssim.png: 8 bytes per value (~80 bytes per frame)
        self.values: dict[str, array.array] = {c: array.array("d") for c in columns}
        self.frames = 0
        self.video = VideoWriter(folder / VIDEO, fps, threads=1)
        self._csv_fh = open(folder / CSV_NAME, "w", newline="")
        self._csv = csv.writer(self._csv_fh)
        self._csv.writerow(columns)
        self._raw: dict[str, list[np.ndarray]] = {"frames": [], "disp_left": [], "disp_right": []}
        self.raw_chunks: list[dict] = []
        if save_raw:
            (folder / RAW_DIR).mkdir()

    def write(self, item: _Item) -> None:
        from pipeline.plots import auto_disparity_range, colorize_disparity, side_by_side

        if self.colour is None:  # frozen from the first frame for the whole video
            self.colour = auto_disparity_range(item.disp_left[0], margin=COLOUR_MARGIN, limit=self.colour_limit)
        vmin, vmax = self.colour
        colour = colorize_disparity(item.disp_left, vmin, vmax)  # (n, h, w, 3)
        n = item.frames.shape[0]
        for i in range(n):
            self.video.write(side_by_side(item.frames[i, 0], colour[i]))
        for i in range(n):
            k = item.first + i
            frame = self.offset + k
            row = {"frame": frame, "time_s": frame / self.fps}
            row.update({c: float(v[i]) for c, v in item.stats.items()})
            self._csv.writerow([row["frame"], f"{row['time_s']:.6f}"]
                               + [f"{row[c]:.6f}" for c in self.columns[2:]])
            for c in self.columns:
                self.values[c].append(row[c])
            if k in self.preview_at and item.recon_left is not None:
                err = np.abs(item.frames[i, 0].astype(np.int16) - item.recon_left[i]).astype(np.uint8)
                self.previews.append((frame, [item.frames[i, 0].copy(), colour[i].copy(), item.recon_left[i].copy(),
                                              np.clip(err.astype(np.uint16) * 4, 0, 255).astype(np.uint8)]))
        if self.save_raw:
            self._raw["frames"].append(np.arange(self.offset + item.first, self.offset + item.first + n))
            self._raw["disp_left"].append(item.disp_left.astype(np.float16))
            self._raw["disp_right"].append(item.disp_right.astype(np.float16))
            if sum(len(a) for a in self._raw["frames"]) >= RAW_CHUNK:
                self._flush_raw()
        self.frames += n

    def _flush_raw(self) -> None:
        if not self._raw["frames"]:
            return
        arrays = {k: np.concatenate(v) for k, v in self._raw.items()}
        if self.fb is not None:
            arrays["depth_mm"] = depth_mm(arrays["disp_left"], self.disp_scale, self.fb)
        name = f"chunk_{len(self.raw_chunks):05d}.npz"
        np.savez_compressed(self.folder / RAW_DIR / name, **arrays)
        self.raw_chunks.append({"file": name, "first_frame": int(arrays["frames"][0]),
                                "frames": int(len(arrays["frames"]))})
        self._raw = {k: [] for k in self._raw}

    def close(self) -> None:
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
# streaming one recording


@dataclass
class StreamResult:
    frames: int
    seconds: float
    values: dict[str, array.array]
    colour: tuple[float, float]
    previews: list[tuple[int, list[np.ndarray]]]
    raw_chunks: list[dict]


def stream(source, rect, lm: LoadedModel, folder: Path, *, size: tuple[int, int], batch_size: int,
           device: torch.device, precision: str, save_raw: bool, focal_baseline: float | None,
           progress: bool = True, desc: str = "infer") -> StreamResult:
    """Run the whole recording through decode -> model -> encode threads, writing into ``folder``."""
    from tqdm import tqdm

    net_w, net_h = size
    disp_scale = source.view_size[0] / net_w
    columns = CSV_COLUMNS + ((DEPTH_COLUMN,) if focal_baseline is not None else ())
    total = max(int(source.num_frames or 0), 0)
    preview_at = sorted({int(round(x)) for x in np.linspace(0, max(total - 1, 0), PREVIEW_FRAMES)}) if total else [0]
    max_disp = lm.max_disp
    writer = OutputWriter(folder, fps=source.fps, frame_offset=(source.frame_range or (0, 0))[0], columns=columns,
                          colour_limit=(0.0, max_disp * net_w) if max_disp else None, preview_at=preview_at,
                          save_raw=save_raw, disp_scale=disp_scale, focal_baseline=focal_baseline)

    def score_and_write(job: tuple) -> None:
        # encode thread: warp + SSIM + statistics, then colour map + H.264 + CSV. The main thread only runs the
        # network, so it never waits for scoring (measured on 2 CPU cores: end-to-end / network-only fps
        # ~0.85 -> ~0.89 with the scoring moved here)
        left, right, d_l, d_r, frames, first, with_recon = job
        with torch.inference_mode():
            res = score_batch(left, right, d_l, d_r, disp_scale=disp_scale, focal_baseline=focal_baseline)
            item = to_item(res, frames, first, with_recon)
        writer.write(item)

    worker = Worker(score_and_write, QUEUE_DEPTH, "siamdepth-infer-encode")
    bar = tqdm(total=total or None, desc=desc, unit="frame", file=sys.stderr, disable=not progress,
               dynamic_ncols=True, leave=False)
    batches = prefetch(decode_batches(source, rect, size, batch_size), QUEUE_DEPTH, "siamdepth-infer-decode")
    model = lm.model
    pin = device.type == "cuda"
    t0 = time.perf_counter()
    done = 0
    ok = False
    try:
        with torch.inference_mode():
            for frames in batches:
                n = frames.shape[0]
                t = torch.from_numpy(frames)
                if pin:
                    t = t.pin_memory()
                left, right = frames_to_tensors(t.to(device, non_blocking=True))
                d_l, d_r = forward_disparity(model, left, right, precision)
                worker.put((left, right, d_l, d_r, frames, done, any(done <= k < done + n for k in preview_at)))
                done += n
                bar.update(n)
        worker.close()
        writer.close()
        ok = True
    finally:
        bar.close()
        batches.close()
        source.close()
        if not ok:
            worker.close(abort=True)
            writer.abort()
    seconds = time.perf_counter() - t0
    if writer.frames == 0:
        raise SiamdepthError("no frames decoded", source.paths[0])
    return StreamResult(writer.frames, seconds, writer.values, writer.colour, writer.previews, writer.raw_chunks)


# ----------------------------------------------------------------------------------------------
# output folders: ownership, atomic publication, cache records


def _marker(folder: Path) -> dict | None:
    try:
        m = json.loads((folder / MARKER).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return m if isinstance(m, dict) and m.get("stage") == STAGE else None


def _owned(p: Path) -> bool:
    """Whether ``p``, an entry of an output folder, is one that an infer output holds."""
    if p.name == MARKER:
        return p.is_file() and _marker(p.parent) is not None
    if p.name == RAW_DIR:
        return p.is_dir() and all(q.is_file() and (q.name == "index.json" or
                                                   (q.name.startswith("chunk_") and q.suffix == ".npz"))
                                  for q in p.iterdir())
    return p.name in OUTPUT_FILES and not p.is_dir()


def out_state(out: Path) -> tuple[str, dict | None]:
    """``("absent"|"empty"|"ours", marker)``; SiamdepthError when ``out`` holds anything of someone else's."""
    cache.check_replaceable(out, _owned, "a siamdepth infer output", marker=MARKER)
    if not out.exists():
        return "absent", None
    if not any(out.iterdir()):
        return "empty", None
    return "ours", _marker(out)


def _complete(out: Path, marker: dict | None) -> bool:
    return marker is not None and all((out / f).is_file() for f in marker.get("files", OUTPUT_FILES))


def _clean_leftovers(out: Path) -> None:
    for pattern in (f".{out.name}.tmp-*", f".{out.name}.old-*"):
        for stale in out.parent.glob(pattern):
            shutil.rmtree(stale, ignore_errors=True)


def record_dir(key: str) -> Path:
    return cache.cache_root() / STAGE / key


def _record_outputs(key: str) -> list[Path]:
    folder = record_dir(key)
    if not cache.is_done(folder):
        return []
    try:
        return [Path(p) for p in cache.read_manifest(folder).get("outputs", [])]
    except (json.JSONDecodeError, OSError):
        return []


def _add_record(key: str, out: Path, summary: dict) -> None:
    folder = record_dir(key)
    outs = [p for p in _record_outputs(key) if p != out.resolve()] + [out.resolve()]
    manifest = {"stage": STAGE, "version": VERSION, "key": key, "outputs": [str(p) for p in outs],
                "recording": summary.get("recording"), "frames": summary.get("frames"),
                "table2": summary.get("table2")}
    if cache.is_done(folder):
        cache.write_json_atomic(folder / cache.MANIFEST, manifest)
        return
    with cache.stage_output(folder, manifest):
        pass


def find_reusable(key: str, exclude: Path | None = None) -> Path | None:
    """A finished output folder holding result ``key`` (from the cache record), else None."""
    for p in _record_outputs(key):
        if exclude is not None and p == exclude.resolve():
            continue
        m = _marker(p) if p.is_dir() else None
        if m is not None and m.get("key") == key and _complete(p, m):
            return p
    return None


# ----------------------------------------------------------------------------------------------
# one recording


@dataclass(frozen=True)
class InferInput:
    """What to read: a video (+ right file), its layout, calibration or ``rectified``, and a name."""

    video: Path
    layout: str
    name: str
    right: Path | None = None
    calibration: Path | None = None
    rectified: bool = False
    frame_range: tuple[int, int] | None = None

    @classmethod
    def from_recording(cls, rec) -> InferInput:
        return cls(video=rec.video, layout=rec.layout, name=rec.id, right=rec.right, calibration=rec.calibration,
                   rectified=rec.rectified, frame_range=rec.frame_range)


@dataclass
class InferResult:
    name: str
    out: Path
    status: str  # "done" | "reused"
    summary: dict
    reused_from: Path | None = None


def default_out(name: str) -> Path:
    return DEFAULT_OUT_ROOT / name


def _stats(values: list[float]) -> dict:
    a = np.asarray(values, np.float64)
    a = a[np.isfinite(a)]
    return {"mean": float(a.mean()) if a.size else None, "std": float(a.std()) if a.size else None}


def infer_recording(inp: InferInput, lm: LoadedModel, *, out: Path | None = None, size: tuple[int, int] | None = None,
                    batch_size: int = DEFAULT_BATCH, save_raw: bool = False, device: torch.device | None = None,
                    precision: str = "auto", progress: bool = True, log: Callable[[str], None] | None = None
                    ) -> InferResult:
    """Infer one recording into ``out`` (default ``outputs/<name>``), reusing a cached identical result."""
    from pipeline.io import stereo_io

    device = pick_device(device)
    precision = pick_precision(device, precision)
    if batch_size < 1:
        raise SiamdepthError(f"batch size must be >= 1, got {batch_size}")
    size = check_net_size(size or lm.size or (192, 96), lm.path)
    out = Path(out) if out is not None else default_out(inp.name)
    if inp.calibration is None and not inp.rectified:
        raise SiamdepthError("no calibration given and the input is not marked rectified (--calib or --rectified)",
                             inp.video)
    source = stereo_io.open_source(inp.video, inp.layout, right=inp.right, frame_range=inp.frame_range,
                                   threads=1 if device.type == "cpu" else 0)
    try:
        rect = stereo_io.load_rectification(inp.calibration, source.view_size, rectified=inp.rectified)
        fb = None if rect is None else rect.focal_px * rect.baseline_mm
        identity = {"source": source.identity, "rectified": inp.rectified,
                    "calibration": None if inp.rectified else cache.file_identity(inp.calibration)}
        params = {"size": list(size), "precision": precision, "save_raw": bool(save_raw)}
        key = cache.stage_key(STAGE, VERSION, params, {"input": identity, "checkpoint": lm.sha256})
        out.parent.mkdir(parents=True, exist_ok=True)
        with cache.file_lock(out.parent / f".{out.name}.lock"):
            state, marker = out_state(out)
            _clean_leftovers(out)
            if state == "ours" and marker.get("key") == key and _complete(out, marker):
                summary = json.loads((out / SUMMARY).read_text())
                _add_record(key, out, summary)
                return InferResult(inp.name, out, "reused", summary)
            tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
            src = find_reusable(key, exclude=out)
            try:
                if src is not None:
                    shutil.copytree(src, tmp)
                    summary = json.loads((tmp / SUMMARY).read_text())
                    cache.publish_folder(tmp, out)
                    _add_record(key, out, summary)
                    return InferResult(inp.name, out, "reused", summary, reused_from=src)
                tmp.mkdir()
                res = stream(source, rect, lm, tmp, size=size, batch_size=batch_size, device=device,
                             precision=precision, save_raw=save_raw, focal_baseline=fb, progress=progress,
                             desc=inp.name)
                summary = _write_summary(tmp, inp, lm, res, key=key, identity=identity, params=params, size=size,
                                         view_size=source.view_size, fps=source.fps, rect=rect, device=device,
                                         batch_size=batch_size)
                _write_plots(tmp, inp.name, res, summary)
                files = list(OUTPUT_FILES)
                cache.write_json_atomic(tmp / MARKER, {"stage": STAGE, "version": VERSION, "key": key,
                                                       "files": files})
                cache.publish_folder(tmp, out)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
            _add_record(key, out, summary)
            return InferResult(inp.name, out, "done", summary)
    finally:
        source.close()


def _write_summary(folder: Path, inp: InferInput, lm: LoadedModel, res: StreamResult, *, key: str, identity: dict,
                   params: dict, size: tuple[int, int], view_size: tuple[int, int], fps: float, rect, device,
                   batch_size: int) -> dict:
    net_w = size[0]
    scale = view_size[0] / net_w
    vmin, vmax = res.colour
    both = np.concatenate([np.frombuffer(res.values["ssim_left"]), np.frombuffer(res.values["ssim_right"])])
    summary = {
        "stage": STAGE, "version": VERSION, "key": key, "recording": inp.name,
        "frames": res.frames, "fps": fps,
        "table2": {"mean_ssim": _stats(both)["mean"], "std_ssim": _stats(both)["std"], "n": len(both),
                   "note": "mean/std over every left (I_l vs I_l*) and right (I_r vs I_r*) SSIM, as the paper's "
                           "Table 2"},
        **{c: _stats(res.values[c]) for c in res.values if c not in ("frame", "time_s")},
        "seconds": res.seconds, "frames_per_s": res.frames / res.seconds if res.seconds > 0 else None,
        "checkpoint": {"path": None if lm.path is None else str(Path(lm.path).resolve()), "sha256": lm.sha256},
        "model": lm.model_config,
        "train_config": lm.config.get("name"),
        "input": {"video": str(Path(inp.video).resolve()), "right": None if inp.right is None else str(inp.right),
                  "layout": inp.layout, "frame_range": None if inp.frame_range is None else list(inp.frame_range),
                  "calibration": None if inp.calibration is None else str(Path(inp.calibration).resolve()),
                  "rectified": inp.rectified, "view_size": list(view_size), "identity": identity},
        "network_size": list(size), "disp_scale_to_input_px": scale,
        "focal_px": None if rect is None else rect.focal_px,
        "baseline_mm": None if rect is None else rect.baseline_mm,
        "colour_scale": {"colormap": "magma", "high": "near (large disparity = bright)",
                         "vmin_px": vmin, "vmax_px": vmax, "units": "network pixels (video resolution)",
                         "vmin_input_px": vmin * scale, "vmax_input_px": vmax * scale,
                         "chosen": f"1st..99th percentile of the first frame's left disparity, widened by "
                                   f"{COLOUR_MARGIN:.0%} of its span on each side (clipped to 0..max_disp * W), "
                                   "then fixed for the whole video"},
        "video_layout": "rectified left view | colour-mapped left disparity, at the network resolution",
        "params": params, "device": str(device), "batch_size": batch_size,
        "files": list(OUTPUT_FILES) + ([RAW_DIR] if params["save_raw"] else []),
        "csv_units": "disparities in pixels of the rectified input resolution; depth_median_mm = median of "
                     "focal_px * baseline_mm / disparity",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    if params["save_raw"]:
        fb = None if rect is None else rect.focal_px * rect.baseline_mm
        index = {"chunks": res.raw_chunks, "frames": res.frames, "network_size": list(size),
                 "disp_scale_to_input_px": scale, "dtype": "float16",
                 "arrays": {"frames": "int64 (n,): source frame index",
                            "disp_left": "float16 (n, h, w): left disparity in NETWORK pixels",
                            "disp_right": "float16 (n, h, w): right disparity in NETWORK pixels",
                            **({"depth_mm": "float32 (n, h, w): depth of the left map in mm = focal_px * "
                                            "baseline_mm / (disp_left * disp_scale_to_input_px)"} if fb else {})},
                 "focal_px": summary["focal_px"], "baseline_mm": summary["baseline_mm"],
                 "convention": "a left pixel (x, y) with disparity d is seen in the right view at (x - d, y)"}
        cache.write_json_atomic(folder / RAW_DIR / "index.json", index)
        summary["raw"] = {"folder": RAW_DIR, "chunks": len(res.raw_chunks), "disp_scale_to_input_px": scale}
    cache.write_json_atomic(folder / SUMMARY, summary)
    return summary


def _write_plots(folder: Path, name: str, res: StreamResult, summary: dict) -> None:
    from pipeline.plots import plot_ssim_over_time, save_preview_grid

    v = res.values
    plot_ssim_over_time(folder / SSIM_PNG, v["time_s"],
                        {"left": v["ssim_left"], "right": v["ssim_right"], "mean": v["ssim_mean"]},
                        title=f"{name}: SSIM of reconstructions (I_l vs I_l*, I_r vs I_r*)")
    rows = [imgs for _, imgs in res.previews] or [[np.zeros((32, 32, 3), np.uint8)]]
    vmin, vmax = res.colour
    save_preview_grid(folder / PREVIEW_PNG, rows,
                      ["rectified left I_l", "left disparity D_l", "reconstruction I_l*", "|I_l - I_l*| x4"],
                      row_titles=[f"frame {f}" for f, _ in res.previews],
                      title=f"{name} (SSIM mean {summary['ssim_mean']['mean']:.3f})",
                      colorbar=(vmin, vmax, "disparity (network px), bright = near"))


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
# bulk: manifests, shards


def parse_shard(spec: str | None, env: dict | None = None) -> tuple[int, int]:
    """``"K/N"`` (0-based K) -> ``(K, N)``; without a spec, ``RANK``/``WORLD_SIZE`` from the environment
    (torchrun, schedulers), else ``(0, 1)``."""
    env = os.environ if env is None else env
    if spec is None:
        if "WORLD_SIZE" not in env:
            return 0, 1
        try:
            k, n = int(env.get("RANK", 0)), int(env["WORLD_SIZE"])
        except ValueError:
            raise SiamdepthError(f"RANK={env.get('RANK')!r} / WORLD_SIZE={env.get('WORLD_SIZE')!r} are not "
                                 "integers") from None
        where = "RANK/WORLD_SIZE"
    else:
        where = f"--shard {spec}"
        try:
            k, n = (int(x) for x in spec.split("/"))
        except ValueError:
            raise SiamdepthError(f"{where}: expected K/N, e.g. 0/2 (K counts from 0)") from None
    if n < 1 or not 0 <= k < n:
        raise SiamdepthError(f"{where}: need N >= 1 and 0 <= K < N (K counts from 0), got K={k}, N={n}")
    return k, n


def shard_recordings(recs: list, k: int, n: int) -> list:
    """Recordings of shard ``k`` of ``n``: sorted by id, every n-th starting at k (deterministic, disjoint,
    together exactly the manifest)."""
    return [r for i, r in enumerate(sorted(recs, key=lambda r: r.id)) if i % n == k]


@dataclass
class BulkRow:
    name: str
    status: str  # done | reused | failed
    out: Path | None = None
    frames: int | None = None
    ssim: float | None = None
    error: str | None = None


def infer_manifest(manifest_path: str | Path, lm: LoadedModel, *, split: str | None = None,
                   shard: tuple[int, int] = (0, 1), out_root: Path | None = None,
                   log: Callable[[str], None] = print, **kw) -> list[BulkRow]:
    """Infer every recording of a manifest (this shard's share); failures are reported and skipped."""
    from pipeline.io.manifest import load_manifest, select

    recs = select(load_manifest(manifest_path), split)
    if not recs:
        raise SiamdepthError(f"no recordings{'' if split is None else f' in split {split!r}'}", manifest_path)
    mine = shard_recordings(recs, *shard)
    if shard[1] > 1:
        log(f"shard {shard[0]}/{shard[1]}: {len(mine)} of {len(recs)} recordings")
    root = DEFAULT_OUT_ROOT if out_root is None else Path(out_root)
    rows = []
    for rec in mine:
        try:
            r = infer_recording(InferInput.from_recording(rec), lm, out=root / rec.id, **kw)
            rows.append(BulkRow(rec.id, r.status, r.out, r.summary.get("frames"),
                                (r.summary.get("ssim_mean") or {}).get("mean")))
            log(f"{rec.id}: {r.status} -> {r.out}")
        except SiamdepthError as e:
            rows.append(BulkRow(rec.id, "failed", error=str(e)))
            log(f"{rec.id}: failed: {e}")
        except Exception as e:  # noqa: BLE001 - one bad recording must not stop the others
            rows.append(BulkRow(rec.id, "failed", error=f"{type(e).__name__}: {e}"))
            log(f"{rec.id}: failed: {type(e).__name__}: {e}")
    return rows


def format_table(rows: list[BulkRow]) -> str:
    """The done / reused / failed table printed at the end of a bulk run."""
    head = ("recording", "status", "frames", "ssim_mean", "output / error")
    body = [(r.name, r.status, "-" if r.frames is None else str(r.frames),
             "-" if r.ssim is None else f"{r.ssim:.4f}", str(r.out) if r.error is None else r.error)
            for r in rows]
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(4)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(x[:4], widths, strict=True)) + "  " + x[4] for x in [head, *body]]
    counts = {s: sum(r.status == s for r in rows) for s in ("done", "reused", "failed")}
    lines.append(f"done {counts['done']}, reused {counts['reused']}, failed {counts['failed']} "
                 f"(of {len(rows)})")
    return "\n".join(lines)


def describe(r: InferResult) -> str:
    s = r.summary
    if r.status == "reused":
        where = f" (copied from {r.reused_from})" if r.reused_from else ""
        head = f"{r.name}: reused the cached result{where}: same input, checkpoint and parameters"
    else:
        head = f"{r.name}: {s['frames']} frames in {s['seconds']:.1f} s ({s['frames_per_s']:.1f} frames/s)"
    t2 = s["table2"]
    return (f"{head}\n{r.name}: SSIM mean {t2['mean_ssim']:.4f}, std {t2['std_ssim']:.4f} "
            f"(left {s['ssim_left']['mean']:.4f}, right {s['ssim_right']['mean']:.4f}); "
            f"colour scale {s['colour_scale']['vmin_input_px']:.2f}..{s['colour_scale']['vmax_input_px']:.2f} "
            f"input px")


__all__ = ["infer_batch", "BatchResult", "infer_recording", "infer_manifest", "InferInput", "InferResult",
           "LoadedModel", "load_model", "resolve_checkpoint", "parse_shard", "shard_recordings", "format_table",
           "load_raw", "pick_device", "pick_precision", "CSV_COLUMNS", "DEPTH_COLUMN"]


# ----------------------------------------------------------------------------------------------
# the command


def resolve_input(video: str | None, *, right: Path | None, layout: str | None, calib: Path | None,
                  rectified: bool, manifest_path: Path | None) -> InferInput:
    """VIDEO as a file (layout/calibration from the options) or a recording id of ``manifest_path`` (or of
    the default manifest when VIDEO is no file)."""
    from pipeline.io.manifest import DEFAULT_MANIFEST, load_manifest

    path = Path(video)
    if manifest_path is not None or (not path.exists() and DEFAULT_MANIFEST.is_file() and "/" not in video):
        mpath = manifest_path or DEFAULT_MANIFEST
        recs = {r.id: r for r in load_manifest(mpath)}
        if video in recs:
            if layout is not None or calib is not None or rectified or right is not None:
                raise SiamdepthError(f"'{video}' is a recording of the manifest, which gives its layout and "
                                     "calibration: drop --layout/--right/--calib/--rectified", mpath)
            return InferInput.from_recording(recs[video])
        if not path.exists():
            raise SiamdepthError(f"no such file, and no recording '{video}' in the manifest", mpath)
    if not path.exists():
        raise SiamdepthError("file not found", path)
    if rectified == (calib is not None):
        raise SiamdepthError("give exactly one of --calib FILE and --rectified", path)
    if layout is None:
        layout = "side-by-side" if right is None else ("frames" if Path(right).is_dir() else "separate")
    return InferInput(video=path, layout=layout, name=path.stem if path.is_file() else path.name, right=right,
                      calibration=calib, rectified=rectified)


def check_input(inp: InferInput) -> None:
    """Open the recording and its calibration once (SiamdepthError for missing / non-video files, a wrong
    layout for the frame size, a calibration of another image size, ...)."""
    from pipeline.io import stereo_io

    if inp.calibration is None and not inp.rectified:
        raise SiamdepthError("no calibration given and the input is not marked rectified", inp.video)
    with stereo_io.open_source(inp.video, inp.layout, right=inp.right, frame_range=inp.frame_range) as src:
        stereo_io.load_rectification(inp.calibration, src.view_size, rectified=inp.rectified)


def main(video: str | None, *, right: Path | None = None, layout: str | None = None, calib: Path | None = None,
         rectified: bool = False, checkpoint: Path | None = None, out: Path | None = None,
         batch_size: int = DEFAULT_BATCH, save_raw: bool = False, size: tuple[int, int] | None = None,
         manifest_path: Path | None = None, split: str | None = None, shard: str | None = None,
         precision: str = "auto", device: str | None = None, progress: bool = True,
         log: Callable[[str], None] = print) -> int:
    """``siamdepth infer``: one recording (VIDEO) or every recording of ``manifest_path``. Returns the exit code."""
    if video is None and manifest_path is None:
        raise SiamdepthError("give a VIDEO (file or recording id) or --manifest FILE")
    if video is not None and (shard is not None or split is not None):
        raise SiamdepthError("--shard and --split apply to whole-manifest runs (no VIDEO)")
    inp = None
    if video is not None:  # validate the input before loading a model
        inp = resolve_input(video, right=right, layout=layout, calib=calib, rectified=rectified,
                            manifest_path=manifest_path)
        check_input(inp)  # bad input fails before a model is loaded
        out_state(Path(out) if out is not None else default_out(inp.name))  # refuse a foreign folder early
    elif any(x is not None for x in (right, layout, calib)) or rectified:
        raise SiamdepthError("--right/--layout/--calib/--rectified describe one VIDEO; a manifest gives them "
                             "per recording", manifest_path)
    shard_kn = parse_shard(shard) if video is None else (0, 1)
    ckpt, defaulted = resolve_checkpoint(checkpoint)
    dev = pick_device(device)
    prec = pick_precision(dev, precision)
    lm = load_model(ckpt, dev)
    cfg = lm.model_config
    log(f"checkpoint: {ckpt}{' (the most recent training run)' if defaulted else ''}: {cfg.get('arch')} "
        f"width {cfg.get('width')}; device {dev}, {prec}")
    kw = dict(size=size, batch_size=batch_size, save_raw=save_raw, device=dev, precision=prec, progress=progress)
    if inp is not None:
        r = infer_recording(inp, lm, out=out, **kw)
        log(describe(r))
        log(str(r.out))
        return 0
    rows = infer_manifest(manifest_path, lm, split=split, shard=shard_kn, out_root=out, log=log, **kw)
    log(format_table(rows))
    failed = [r for r in rows if r.status == "failed"]
    if failed:
        raise SiamdepthError(f"{len(failed)} of {len(rows)} recordings failed: {', '.join(r.name for r in failed)}",
                             manifest_path)
    return 0
