"""The infer stage's per-batch maths and its streaming loop (decode -> network -> score + encode threads).

Pipeline (streamed, memory bounded whatever the recording's length)::

    decode -> split -> rectify -> resize   (decode thread, bounded queue of batches; with an output size
                                            other than the network's, also the left view at that size)
      -> network forward, both views       (main thread: ``models.scoring.predict_disparity``)
      -> both maps refined on the pair, then left-right checked and background filled
         (``models.scoring.postprocess``, each unless off)      (refine thread, bounded queue)
      -> I_l* = I_r(x - D_l), I_r* = I_l(x + D_r) and their SSIM (``models.scoring.reconstruction_ssim``),
         per-frame disparity statistics, then the left map upsampled to the output size
         (``upsample_disparity``), colour map + H.264 + CSV rows   (encode thread, bounded queue)

The network runs under the precision ``pipeline.precision.pick_precision`` resolves; warps and SSIM run in
float32 (the one rule of ``models.scoring``, which train's evaluation and eval follow too). The main thread only
runs the network, so it never waits for scoring; the refinement (OpenCV, on the CPU, the costliest step after
the network) has a thread of its own, so that it overlaps the scoring and encoding of the batch before. Queues
hold at most ``QUEUE_DEPTH`` batches.

``StageClock`` is the loop's timer: the stream adds each stage's seconds and frames to it (``bench infer`` passes
one; the default ``NO_CLOCK`` drops them).
"""
from __future__ import annotations

import array
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models import scoring
from models.warp import warp_horizontal
from pipeline.io.damage import Damage
from pipeline.io.infer_outputs import DEPTH_COLUMN, OutputWriter, WriteItem
from pipeline.io.threads import Worker, prefetch
from pipeline.stages.ingest import PairProcessor

QUEUE_DEPTH = 3  # batches in flight between decode -> model and model -> encode
PREVIEW_FRAMES = 4
HEAD_FRAMES = 8  # network inputs kept for a look after the stream (``StreamResult.head``)
STAGES = ("decode", "rectify_resize", "network", "refine_fill", "warp_ssim", "encode_csv")


# ----------------------------------------------------------------------------------------------
# timing hooks


class StageClock:
    """Seconds and frames per stage of a stream (``STAGES``), each added by the thread that runs the stage.

    ``sync``: on CUDA, synchronise the device before the network's time is read (its kernels run
    asynchronously); this stalls the main thread once per batch, so only a timed run pays it."""

    sync = True

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(STAGES, 0.0)
        self.frames = dict.fromkeys(STAGES, 0)

    def add(self, stage: str, seconds: float, frames: int) -> None:
        self.seconds[stage] += seconds
        self.frames[stage] += frames

    def ms_per_frame(self) -> dict[str, float]:
        return {s: 1000.0 * self.seconds[s] / max(self.frames[s], 1) for s in STAGES}


class _NoClock(StageClock):
    sync = False

    def add(self, stage: str, seconds: float, frames: int) -> None:
        pass


NO_CLOCK = _NoClock()


# ----------------------------------------------------------------------------------------------
# the pure per-batch function


@dataclass
class BatchResult:
    """Per-batch outputs. Maps at the network resolution (h, w); ``stats`` per frame, disparities in
    rectified-INPUT pixels (network pixels x ``disp_scale``)."""

    disp_left: torch.Tensor  # (B, 1, h, w) float32, network pixels
    disp_right: torch.Tensor  # (B, 1, h, w) float32, network pixels
    stats: dict[str, torch.Tensor]  # name -> (B,) float32 (CSV columns without frame/time)
    recon_left: torch.Tensor | None = None  # (B, 3, h, w) float32 in [0, 1]: I_l* = I_r(x - D_l), when asked
    out_left: torch.Tensor | None = None  # (B, 1, H, W) float32: D_l at the output size, output pixels


def disparity_stats(d_l: torch.Tensor, d_r: torch.Tensor, *, disp_scale: float = 1.0,
                    focal_baseline: float | None = None) -> dict[str, torch.Tensor]:
    """Per-frame statistics of D_l (B, 1, h, w) network pixels, in rectified-input pixels: mean, nearest-rank
    5th / 95th percentiles, left-right consistency mean |D_l(x) - D_r(x - D_l(x))| (Eq. 3 in ``models.warp``'s
    sign convention) and, with ``focal_baseline`` (f B of the input resolution), the median depth (mm)."""
    lr = (d_l - warp_horizontal(d_r, d_l, -1)).abs().mean(dim=(1, 2, 3))
    flat = d_l.flatten(1)
    n = flat.shape[1]
    p5, p95 = (flat.kthvalue(int(round(q * (n - 1))) + 1, dim=1).values for q in (0.05, 0.95))
    stats = {"disp_mean_px": flat.mean(1) * disp_scale, "disp_p5_px": p5 * disp_scale,
             "disp_p95_px": p95 * disp_scale, "lr_consistency_px": lr * disp_scale}
    if focal_baseline is not None:
        depth = focal_baseline / (flat * disp_scale).clamp_min(1e-6)
        stats[DEPTH_COLUMN] = depth.median(dim=1).values
    return stats


def upsample_disparity(disp: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """A disparity map at another size ``size = (W, H)``: bilinear (pixel centres, ``align_corners=False``, as
    ``cv2.resize``'s ``INTER_LINEAR``), values scaled to the new pixels (``x W / w``). (B, 1, h, w) -> (B, 1, H, W)
    float32; the same tensor when the size is its own. (An edge-aware guided filter and the refinement at the output
    size were measured no better on the validation recordings: docs/experiments.md, "Output size".)"""
    w, h = int(size[0]), int(size[1])
    if tuple(disp.shape[-2:]) == (h, w):
        return disp
    with torch.autocast(device_type=disp.device.type, enabled=False):
        up = torch.nn.functional.interpolate(disp.float(), size=(h, w), mode="bilinear", align_corners=False)
    return up * (w / disp.shape[-1])


def score_batch(left: torch.Tensor, right: torch.Tensor, d_l: torch.Tensor, d_r: torch.Tensor, *,
                disp_scale: float = 1.0, focal_baseline: float | None = None, with_recon: bool = False,
                output_size: tuple[int, int] | None = None) -> BatchResult:
    """Per-frame SSIM of both reconstructions (``models.scoring.reconstruction_ssim``) and disparity statistics
    (``disparity_stats``), both of the network-size maps (``disp_scale``: network pixels -> input pixels);
    ``with_recon``: also I_l* (``models.scoring.reconstruct``), for previews; ``output_size``: also the left map at
    that size (``upsample_disparity``, ``BatchResult.out_left``)."""
    s_l, s_r = scoring.reconstruction_ssim(left, right, d_l, d_r)
    stats = {"ssim_left": s_l, "ssim_right": s_r, "ssim_mean": 0.5 * (s_l + s_r),
             **disparity_stats(d_l, d_r, disp_scale=disp_scale, focal_baseline=focal_baseline)}
    recon = scoring.reconstruct(left, right, d_l, d_r)[0] if with_recon else None
    out_left = d_l if output_size is None else upsample_disparity(d_l, output_size)
    return BatchResult(d_l, d_r, stats, recon, out_left)


def infer_batch(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor, *, precision: str = "fp32",
                disp_scale: float = 1.0, focal_baseline: float | None = None) -> BatchResult:
    """Network forward on both views -> reconstructions -> per-frame SSIM and disparity statistics.

    Args:
        model: eval-mode network with ``predict(left, right)`` (both disparity maps, positive pixels).
        left, right: (B, 3, h, w) float in [0, 1], rectified, at the network size, on the model's device.
        precision: "bf16" | "fp32" for the network (``models.scoring``); warp and SSIM run in float32.
        disp_scale: network pixels -> rectified-input pixels (``in_w / net_w``).
        focal_baseline: ``focal_px * baseline_mm`` of the rectified INPUT resolution, for depth (mm).
    Returns:
        ``BatchResult`` with ``recon_left``; ``stats`` holds ``ssim_left, ssim_right, ssim_mean, disp_mean_px,
        disp_p5_px, disp_p95_px, lr_consistency_px`` (+ ``depth_median_mm`` when ``focal_baseline`` is given).
    """
    d_l, d_r = scoring.predict_disparity(model, left, right, precision)
    return score_batch(left, right, d_l, d_r, disp_scale=disp_scale, focal_baseline=focal_baseline,
                       with_recon=True)


def frames_to_tensors(frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 2, h, w, 3) uint8 (view 0 left, 1 right) -> two (B, 3, h, w) float [0, 1] (channels_last strides)."""
    x = frames.permute(1, 0, 4, 2, 3).float().div_(255.0)
    return x[0], x[1]


def to_item(res: BatchResult, frames: np.ndarray, first: int, numbers: np.ndarray, views: np.ndarray | None = None
            ) -> WriteItem:
    """Move a batch's results to the CPU for the writer (the reconstruction as uint8 when it was computed);
    ``numbers``: the source frame number of each frame; ``views``: (n, H, W, 3) uint8 left views at the output
    size when it is not the network's (the maps at that size go with them)."""
    recon = None
    if res.recon_left is not None:
        recon = (res.recon_left.clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
    out_left = None if views is None else res.out_left[:, 0].cpu().numpy()
    return WriteItem(first, frames, res.disp_left[:, 0].cpu().numpy(), res.disp_right[:, 0].cpu().numpy(), recon,
                     {k: v.float().cpu().numpy() for k, v in res.stats.items()}, numbers, views, out_left)


def decode_batches(source, rect, size: tuple[int, int], batch_size: int, clock: StageClock = NO_CLOCK
                   ) -> Iterator[np.ndarray]:
    """Raw pairs from ``source`` -> rectified, resized ``(n, 2, h, w, 3) uint8`` batches (n <= batch_size).

    Rectify + resize is the ingest stage's ``PairProcessor`` (the same pixels as the training data: remap onto
    a 2x-output grid, then 2x2 means; ``rect=None``: resize only)."""
    for frames, _ in indexed_batches(source, rect, size, batch_size, clock):
        yield frames


def indexed_batches(source, rect, size: tuple[int, int], batch_size: int, clock: StageClock = NO_CLOCK
                    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``decode_batches`` with the source frame number of each frame: ``(frames, numbers int64 (n,))``."""
    for frames, numbers, _ in sized_batches(source, rect, size, batch_size, None, clock):
        yield frames, numbers


def sized_batches(source, rect, size: tuple[int, int], batch_size: int, output_size: tuple[int, int] | None,
                  clock: StageClock = NO_CLOCK) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """``indexed_batches`` plus the rectified LEFT views at ``output_size`` ((n, H, W, 3) uint8, the same
    rectification at that size; None when ``output_size`` is None or the network size)."""
    proc = PairProcessor(rect, source.view_size, size)
    out = None if output_size is None or tuple(output_size) == tuple(size) else tuple(output_size)
    proc_out = PairProcessor(rect, source.view_size, out) if out else None
    w, h = size
    buf, numbers = np.empty((batch_size, 2, h, w, 3), np.uint8), np.empty(batch_size, np.int64)
    views = np.empty((batch_size, out[1], out[0], 3), np.uint8) if out else None
    n = 0
    pairs = source.indexed()
    while True:
        t0 = time.perf_counter()
        pair = next(pairs, None)
        t1 = time.perf_counter()
        if pair is None:
            break
        numbers[n] = pair[0]
        proc(pair[1], pair[2], buf[n])
        if proc_out is not None:
            proc_out.view(0, pair[1], views[n])
        clock.add("decode", t1 - t0, 1)
        clock.add("rectify_resize", time.perf_counter() - t1, 1)
        n += 1
        if n == batch_size:
            yield buf, numbers, views
            buf, numbers, n = np.empty_like(buf), np.empty_like(numbers), 0
            views = None if views is None else np.empty_like(views)
    if n:
        yield buf[:n], numbers[:n], None if views is None else views[:n]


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
    damage: Damage | None = None  # the source frames that could not be decoded (None: all were)
    head: np.ndarray | None = None  # (n, 2, h, w, 3) uint8: the first HEAD_FRAMES network inputs (None: no frame)
    frame_dirs: tuple[str, ...] = ()  # the --save-frames folders written


@dataclass(frozen=True)
class StreamSettings:
    """How a recording is streamed: network size, batch, device + resolved precision, what is written."""

    size: tuple[int, int]
    batch_size: int
    device: torch.device
    precision: str
    save_raw: bool = False
    focal_baseline: float | None = None
    post: scoring.PostprocessConfig = scoring.POSTPROCESS  # what follows the network (refine, propagate, fill)
    save_frames: int = 0  # per-frame files (infer_outputs): 0 none, -1 every frame, N frames evenly spaced
    output_size: tuple[int, int] | None = None  # (W, H) of the maps written (None: the network size)

    @property
    def out_size(self) -> tuple[int, int]:
        """The size of the maps written: ``output_size``, else the network size."""
        return tuple(self.output_size or self.size)


def preview_frames(total: int, n: int = PREVIEW_FRAMES) -> list[int]:
    """Output indices of the preview frames: ``n`` evenly spaced over ``total`` frames."""
    return sorted({int(round(x)) for x in np.linspace(0, max(total - 1, 0), n)}) if total else [0]


class _Every:
    """Contains every output index (``--save-frames all``, whatever the frame count turns out to be)."""

    def __contains__(self, k) -> bool:
        return True


def saved_frames(total: int, save_frames: int):
    """Output indices whose per-frame files are written (``StreamSettings.save_frames``): None for none, every
    index for ``-1``, ``N`` evenly spaced over ``total`` (the first ``N`` when the total is not known)."""
    if save_frames == 0:
        return None
    if save_frames < 0:
        return _Every()
    return set(preview_frames(total, save_frames)) if total else set(range(save_frames))


def _writer(source, lm, folder: Path, st: StreamSettings, preview_at: list[int]) -> OutputWriter:
    out_w = st.out_size[0]
    max_disp = lm.max_disp
    return OutputWriter(folder, fps=source.fps, frame_offset=(source.frame_range or (0, 0))[0],
                        colour_limit=(0.0, max_disp * out_w) if max_disp else None, preview_at=preview_at,
                        save_raw=st.save_raw, disp_scale=source.view_size[0] / out_w,
                        raw_scale=source.view_size[0] / st.size[0], focal_baseline=st.focal_baseline,
                        frames_at=saved_frames(max(int(source.num_frames or 0), 0), st.save_frames))


def stream(source, rect, lm, folder: Path, st: StreamSettings, *, progress: bool = True, desc: str = "infer",
           clock: StageClock = NO_CLOCK) -> StreamResult:
    """Run the whole recording through decode -> model -> encode threads, writing into ``folder``."""
    total = max(int(source.num_frames or 0), 0)
    preview_at = preview_frames(total)
    writer = _writer(source, lm, folder, st, preview_at)
    out_size = None if st.out_size == tuple(st.size) else st.out_size
    disp_scale = source.view_size[0] / st.size[0]

    def score_and_write(job: tuple) -> None:  # the encode thread
        left, right, d_l, d_r, frames, first, numbers, with_recon, views = job
        t0 = time.perf_counter()
        with torch.inference_mode():
            res = score_batch(left, right, d_l, d_r, disp_scale=disp_scale, focal_baseline=st.focal_baseline,
                              with_recon=with_recon, output_size=out_size)
            item = to_item(res, frames, first, numbers, views)
        t1 = time.perf_counter()
        writer.write(item)
        clock.add("warp_ssim", t1 - t0, len(frames))
        clock.add("encode_csv", time.perf_counter() - t1, len(frames))

    encoder = Worker(score_and_write, QUEUE_DEPTH, "siamdepth-infer-encode")

    def refine_and_fill(job: tuple) -> None:  # the refine thread
        left, right, d_l, d_r, *rest = job
        t0 = time.perf_counter()
        with torch.inference_mode():
            d_l, d_r = scoring.postprocess(d_l, d_r, (left, right), st.post)
        clock.add("refine_fill", time.perf_counter() - t0, len(rest[0]))
        encoder.put((left, right, d_l, d_r, *rest))  # re-raises the encoder's error here

    worker = Worker(refine_and_fill, QUEUE_DEPTH, "siamdepth-infer-refine")
    bar = tqdm(total=total or None, desc=desc, unit="frame", file=sys.stderr, disable=not progress,
               dynamic_ncols=True, leave=False)
    batches = prefetch(sized_batches(source, rect, st.size, st.batch_size, out_size, clock), QUEUE_DEPTH,
                       "siamdepth-infer-decode")
    cuda = st.device.type == "cuda"
    t_start = time.perf_counter()
    done, ok, head = 0, False, None
    try:
        with torch.inference_mode():
            for frames, numbers, views in batches:
                n = frames.shape[0]
                if head is None:
                    head = frames[:HEAD_FRAMES].copy()
                t0 = time.perf_counter()
                t = torch.from_numpy(frames)
                left, right = frames_to_tensors((t.pin_memory() if cuda else t).to(st.device, non_blocking=True))
                d_l, d_r = scoring.predict_disparity(lm.model, left, right, st.precision)
                if cuda and clock.sync:
                    torch.cuda.synchronize(st.device)
                clock.add("network", time.perf_counter() - t0, n)
                worker.put((left, right, d_l, d_r, frames, done, numbers,
                            any(done <= k < done + n for k in preview_at), views))
                done += n
                bar.update(n)
        worker.close()
        encoder.close()
        t0 = time.perf_counter()
        start = (source.frame_range or (0, 0))[0]
        writer.close(until=start + source.damage.expected)
        clock.add("encode_csv", time.perf_counter() - t0, 0)
        ok = True
    finally:
        bar.close()
        batches.close()
        source.close()
        if not ok:
            worker.close(abort=True)
            encoder.close(abort=True)
            writer.abort()
    return StreamResult(writer.frames, time.perf_counter() - t_start, writer.values, writer.colour, writer.previews,
                        writer.raw_chunks, source.damage, head, writer.frame_dirs)


__all__ = ["StageClock", "NO_CLOCK", "STAGES", "BatchResult", "disparity_stats", "upsample_disparity", "score_batch",
           "infer_batch", "frames_to_tensors", "decode_batches", "indexed_batches", "sized_batches", "StreamSettings", "StreamResult", "stream"]
