"""``siamdepth bench infer``: the infer stage's cost per stage, end to end, and its peak memory.

For two models, in one run on the same machine: the ``cpu-default`` preset's network (``config.load_config``)
and the same at width 1.0 (the paper's 31.8 M parameters), random-initialised weights (the speed does not
depend on them), saved as a checkpoint so that the real ``infer`` path loads it. Input: generated side-by-side
H.264 clips (``bench.clips.write_clip``: a moving texture, 1280x512 by default, with a calibration so that the
remap runs) of ``--frames`` frames and of 4x as many.

Per stereo frame, in milliseconds, each stage ALONE (best of ``ROUNDS`` passes; the machine may be shared):

* ``decode``: ``stereo_io.open_source`` iteration (PyAV decode + rgb24 + split into views);
* ``rectify_resize``: ``ingest.PairProcessor`` (what ``infer`` runs: remaps onto a 2x-output grid + INTER_AREA
  2x2 means) on decoded frames;
* ``network``: uint8 batch -> float tensors + ``infer.forward_disparity`` (both views, the device's precision:
  bf16 autocast + channels_last on CPUs with bf16), batches of ``--batch-size``, after a warm-up batch;
* ``warp_ssim``: ``infer.score_batch`` (both reconstructions, both SSIMs, statistics) + the copy to the CPU;
* ``encode_csv``: ``infer.OutputWriter.write`` (colour map, H.264 of left | disparity, CSV rows) + close.

End to end: ``infer.infer_recording`` in a fresh subprocess per clip (model loaded and one batch run
before, as the network timing does); ``end_to_end_ms`` = streaming seconds per frame (decode to the last
encoded frame), the best of the short and long clip. ``network_fps``: the network alone, timed in each child
right before it streams over as many frames as the short clip (a window as long as the end-to-end run's), the
best of the two children: best against best over windows of like length, so that a shared machine's quiet
moments favour neither side (on a noisy 2-core VM the best few-batch stretch is several % faster than any
~10 s window, and the e2e run cannot pick its stretches). ``network_fps_best_short`` and
``ratio_vs_network_best_short`` keep the stricter reference (the best 4-batch stretch of the children and
the isolated timing). OpenMP workers sleep when idle (``OMP_WAIT_POLICY=PASSIVE``, set by the CLI as for
``infer``), since the pipeline's decode/encode threads share the cores with them. Targets: ``end_to_end_ms <= 1.1 x stage_sum_ms``
(``ratio_vs_stage_sum = stage_sum_ms / end_to_end_ms >= 0.91``), and for width 1.0 ``end_to_end_fps >=
0.85 x network_fps`` (``ratio_vs_network``). Peak memory: ``VmHWM`` of each subprocess (reset after the model
is loaded and warmed up, so that it covers the streaming), short vs 4x long clip within 10 %.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from pipeline.bench.procmem import peak_mb, reset_peak, vm_mb
from pipeline.io import cache
from pipeline.stages import infer as inf
from pipeline.stages.ingest import PairProcessor

ROUNDS = 3
STAGES = ("decode", "rectify_resize", "network", "warp_ssim", "encode_csv")
CLIP_SIZE = (1280, 512)


def model_configs() -> list[tuple[str, dict, tuple[int, int]]]:
    """``[(name, model config dict, network size)]``: cpu-default and the same at width 1.0."""
    from pipeline.config import load_config

    cfg = load_config("cpu-default")
    m = asdict(cfg.model)
    size = tuple(cfg.size)
    return [(f"cpu-default (width {m['width']:g})", m, size), ("width 1.0", {**m, "width": 1.0}, size)]


def make_checkpoint(path: Path, model_cfg: dict, size: tuple[int, int]) -> Path:
    from models.stereo import StereoNet, StereoNetConfig
    from pipeline.checkpoint import save_checkpoint

    torch.manual_seed(0)
    net = StereoNet(StereoNetConfig(**model_cfg))
    return save_checkpoint(path, model=net, epoch=0, config={"name": "bench", "model": model_cfg, "size": list(size)})


def _best(fn, rounds: int = ROUNDS) -> float:
    return min(fn() for _ in range(rounds))


# ----------------------------------------------------------------------------------------------
# isolated stages


def stage_costs(clip: Path, calib: Path, lm: inf.LoadedModel, size: tuple[int, int], batch_size: int,
                device: torch.device, precision: str, workdir: Path, net_frames: int = 64) -> dict[str, float]:
    """Milliseconds per stereo frame of each stage alone (see the module doc)."""
    from pipeline.io import stereo_io

    src = stereo_io.open_source(clip, "side-by-side")
    rect = stereo_io.load_rectification(calib, src.view_size)
    fb = rect.focal_px * rect.baseline_mm
    scale = src.view_size[0] / size[0]

    def decode() -> float:
        t0 = time.perf_counter()
        n = sum(1 for _ in src)
        return (time.perf_counter() - t0) / n

    raw = []
    for i, pair in enumerate(src):
        raw.append((pair[0].copy(), pair[1].copy()))
        if i + 1 == 32:
            break
    src.close()
    buf = np.empty((len(raw), 2, size[1], size[0], 3), np.uint8)

    proc = PairProcessor(rect, src.view_size, size)

    def rectify() -> float:
        t0 = time.perf_counter()
        for i, (left, right) in enumerate(raw):
            proc(left, right, buf[i])
        return (time.perf_counter() - t0) / len(raw)

    reps = -(-net_frames // len(raw))
    frames = np.concatenate([buf] * reps)[:max(net_frames, batch_size)]
    batches = [frames[i:i + batch_size] for i in range(0, len(frames) - batch_size + 1, batch_size)]
    model = lm.model
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    outs = []

    def network() -> float:
        outs.clear()
        sync()
        t0 = time.perf_counter()
        with torch.inference_mode():
            for b in batches:
                left, right = inf.frames_to_tensors(torch.from_numpy(b).to(device))
                outs.append((left, right, *inf.forward_disparity(model, left, right, precision)))
        sync()
        return (time.perf_counter() - t0) / (len(batches) * batch_size)

    network()  # warm-up (kernel selection, oneDNN primitive caches)
    items = []

    def warp_ssim() -> float:
        items.clear()
        sync()
        t0 = time.perf_counter()
        with torch.inference_mode():
            for k, (left, right, d_l, d_r) in enumerate(outs):
                res = inf.score_batch(left, right, d_l, d_r, disp_scale=scale, focal_baseline=fb)
                items.append(inf.to_item(res, batches[k], k * batch_size, k == 0))
        return (time.perf_counter() - t0) / (len(outs) * batch_size)

    def encode() -> float:
        folder = Path(tempfile.mkdtemp(prefix="enc-", dir=workdir))
        columns = inf.CSV_COLUMNS + (inf.DEPTH_COLUMN,)
        t0 = time.perf_counter()
        w = inf.OutputWriter(folder, fps=25.0, frame_offset=0, columns=columns, colour_limit=(0, 0.3 * size[0]),
                             preview_at=[0], save_raw=False, disp_scale=scale, focal_baseline=fb)
        for it in items:
            w.write(it)
        w.close()
        return (time.perf_counter() - t0) / (len(items) * batch_size)

    costs = {"decode": _best(decode), "rectify_resize": _best(rectify), "network": _best(network),
             "warp_ssim": _best(warp_ssim)}
    costs["encode_csv"] = _best(encode)
    return {k: v * 1000.0 for k, v in costs.items()}


# ----------------------------------------------------------------------------------------------
# end to end, in a subprocess


def run_child(clip: Path, calib: Path, ckpt: Path, workdir: Path, batch_size: int, net_frames: int) -> dict:
    out = subprocess.run([sys.executable, "-m", "pipeline.bench.infer", "--child", str(clip), str(calib), str(ckpt),
                          str(workdir), str(batch_size), str(net_frames)], capture_output=True, text=True,
                         check=False)
    if out.returncode != 0:
        raise RuntimeError(f"infer subprocess failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _child(argv: list[str]) -> None:
    """``python -m pipeline.bench.infer --child CLIP CALIB CKPT WORKDIR BATCH NET_FRAMES``: the network alone over
    NET_FRAMES frames, then infer; print timings + peak RSS."""
    clip, calib, ckpt, workdir, batch, net_frames = argv
    workdir = Path(workdir)
    cache.set_cache_root(Path(tempfile.mkdtemp(prefix="cache-", dir=workdir)))
    device = inf.pick_device()
    precision = inf.pick_precision(device)
    lm = inf.load_model(ckpt, device)
    w, h = lm.size
    batch = int(batch)
    x = torch.rand(batch, 3, h, w, device=device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    with torch.inference_mode():  # warm-up, as for the isolated network timing
        inf.forward_disparity(lm.model, x, x, precision)
        # the network alone, right before streaming (same process, same moment's machine load), over as many
        # frames as the short clip: a window as long as the end-to-end run's, so that a noisy machine's quiet
        # moments favour neither side of the ratio. Its best 4-batch stretch is kept too (short windows).
        groups = max(1, -(-int(net_frames) // (4 * batch)))
        short_s = []
        sync()
        t_all = time.perf_counter()
        for _ in range(groups):
            t0 = time.perf_counter()
            for _ in range(4):
                inf.forward_disparity(lm.model, x, x, precision)
            sync()
            short_s.append((time.perf_counter() - t0) / (4 * batch))
        net_window = (time.perf_counter() - t_all) / (groups * 4 * batch)
    imports = vm_mb("VmRSS")
    hwm = reset_peak()
    out = Path(tempfile.mkdtemp(prefix="out-", dir=workdir)) / "rec"
    t0 = time.perf_counter()
    r = inf.infer_recording(inf.InferInput(Path(clip), "side-by-side", "bench", calibration=Path(calib)), lm,
                            out=out, batch_size=int(batch), device=device, precision=precision, progress=False)
    wall = time.perf_counter() - t0
    peak = peak_mb(hwm)
    print(json.dumps({"frames": r.summary["frames"], "stream_s": r.summary["seconds"], "wall_s": wall,
                      "network_ms": net_window * 1000.0, "network_ms_best_short": min(short_s) * 1000.0,
                      "peak_rss_mb": peak, "before_rss_mb": imports, "device": str(device), "precision": precision}))


# ----------------------------------------------------------------------------------------------


def run_bench(frames: int = 200, batch_size: int = inf.DEFAULT_BATCH, clip_size: tuple[int, int] = CLIP_SIZE,
              log=print, wide: bool = True) -> list[dict]:
    """The figures of both models (``wide=False``: cpu-default only, for a quick check)."""
    from pipeline.bench.clips import demo_calibration, write_clip
    from pipeline.io.calib import write_calibration_yaml

    device = inf.pick_device()
    precision = inf.pick_precision(device)
    results = []
    with tempfile.TemporaryDirectory(prefix="siamdepth-bench-infer-") as tmp:
        tmp = Path(tmp)
        log(f"generating clips: {frames} and {4 * frames} frames of {clip_size[0]}x{clip_size[1]} side-by-side")
        short = write_clip(tmp / "short.mp4", frames, clip_size)
        long = write_clip(tmp / "long.mp4", 4 * frames, clip_size)
        calib = tmp / "calib.yaml"
        write_calibration_yaml(calib, demo_calibration((clip_size[0] // 2, clip_size[1])))
        for name, mcfg, size in model_configs()[:None if wide else 1]:
            log(f"{name}: isolated stages ...")
            ckpt = make_checkpoint(tmp / f"{mcfg['width']:g}.pt", mcfg, size)
            lm = inf.load_model(ckpt, device)
            stages = stage_costs(short, calib, lm, size, batch_size, device, precision, tmp)
            del lm
            log(f"{name}: end to end, {frames} frames ...")
            rs = run_child(short, calib, ckpt, tmp, batch_size, frames)
            log(f"{name}: end to end, {4 * frames} frames ...")
            rl = run_child(long, calib, ckpt, tmp, batch_size, frames)
            e2e = min(rs["stream_s"] / rs["frames"], rl["stream_s"] / rl["frames"]) * 1000.0
            stage_sum = sum(stages.values())
            # network alone: the best of the children's windows (each as long as the short clip, right before
            # streaming); end to end: the best of the two clips. Best against best over windows of like length.
            net_fps = 1000.0 / min(rs["network_ms"], rl["network_ms"])
            # the stricter reference (the old one): the best of all short stretches, isolated timing included
            net_fps_short = 1000.0 / min(stages["network"], rs["network_ms_best_short"], rl["network_ms_best_short"])
            results.append({
                "model": name, "model_config": mcfg, "network_size": list(size), "device": str(device),
                "precision": precision, "batch_size": batch_size, "clip_size": list(clip_size),
                "frames_short": rs["frames"], "frames_long": rl["frames"],
                "network_fps": net_fps, "end_to_end_fps": 1000.0 / e2e, "stage_ms": stages,
                "stage_sum_ms": stage_sum, "end_to_end_ms": e2e,
                "end_to_end_ms_short": rs["stream_s"] / rs["frames"] * 1000.0,
                "end_to_end_ms_long": rl["stream_s"] / rl["frames"] * 1000.0,
                "ratio_vs_network": (1000.0 / e2e) / net_fps, "ratio_vs_stage_sum": stage_sum / e2e,
                "network_fps_best_short": net_fps_short, "ratio_vs_network_best_short": (1000.0 / e2e) / net_fps_short,
                "peak_rss_mb_short": rs["peak_rss_mb"], "peak_rss_mb_long": rl["peak_rss_mb"],
                "rss_before_mb": rs["before_rss_mb"], "torch_threads": torch.get_num_threads(),
            })
    return results


def format_table(results: list[dict]) -> str:
    lines = []
    for r in results:
        lines.append(f"{r['model']}: network {r['network_size'][0]}x{r['network_size'][1]}, {r['device']} "
                     f"{r['precision']}, batch {r['batch_size']}, {r['torch_threads']} torch threads, clip "
                     f"{r['clip_size'][0]}x{r['clip_size'][1]}")
        for k in STAGES:
            lines.append(f"  {k:<28} {r['stage_ms'][k]:9.2f} ms/frame")
        lines += [
            f"  {'sum of stages':<28} {r['stage_sum_ms']:9.2f} ms/frame",
            f"  {'end to end (infer)':<28} {r['end_to_end_ms']:9.2f} ms/frame  ({r['end_to_end_fps']:.1f} frames/s; "
            f"{r['frames_short']} frames {r['end_to_end_ms_short']:.2f}, {r['frames_long']} frames "
            f"{r['end_to_end_ms_long']:.2f})",
            f"  {'network only':<28} {1000.0 / r['network_fps']:9.2f} ms/frame  ({r['network_fps']:.1f} "
            f"frames/s; best 4-batch stretch {1000.0 / r['network_fps_best_short']:.2f})",
            f"  stage sum / end to end = {r['ratio_vs_stage_sum']:.3f} (target >= {1 / 1.1:.3f})",
            f"  end-to-end fps / network fps = {r['ratio_vs_network']:.3f}"
            + (" (target >= 0.85)" if r["model_config"]["width"] == 1.0 else "")
            + f"; against the best 4-batch stretch {r['ratio_vs_network_best_short']:.3f}",
            f"  peak RSS {r['frames_short']} frames {r['peak_rss_mb_short']:.0f} MiB, {r['frames_long']} frames "
            f"{r['peak_rss_mb_long']:.0f} MiB: ratio {r['peak_rss_mb_long'] / r['peak_rss_mb_short']:.3f} "
            f"(target within 10%; resident before streaming {r['rss_before_mb']:.0f} MiB)",
        ]
    return "\n".join(lines)


def main(frames: int = 200, batch_size: int = inf.DEFAULT_BATCH, clip_size: tuple[int, int] = CLIP_SIZE,
         json_path: Path | None = None) -> list[dict]:
    import click

    results = run_bench(frames, batch_size, clip_size, log=lambda m: click.echo(m, err=True))
    click.echo(format_table(results))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(results, indent=2) + "\n")
    return results


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _child(sys.argv[2:])
    else:
        main()
