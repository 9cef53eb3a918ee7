"""``siamdepth bench infer``: the infer stage's cost per stage, end to end, and its peak memory.

For four networks and one matcher, in one run on the same machine: the ``cpu-default`` preset's network
(``config.load_config``), the same at width 1.0 (the paper's 31.8 M parameters) and the two-view ``cpu-match``
network at 192x96 and at 384x192, random-initialised weights (the speed does not depend on them), saved as a
checkpoint so that the real ``infer`` path loads it; and OpenCV's SGBM at both sizes through the same ``infer``
path (``infer --method SGBM``), so that each network row's ``ratio_vs_sgbm`` (end-to-end frames/s over SGBM's at
its size; target >= 1) is measured in the same run. Every row writes its maps at infer's default output size
(``--output-size native``: the 640x512 rectified view of the default clip); one more row runs ``cpu-match`` with
its maps written at the network size (``--output-size 192x96``), and ``post_ratio_native_vs_network`` is the
post-processing time (``refine_fill + warp_ssim + encode_csv``) at native output over that row's (target
<= 1.5). Input: generated side-by-side
H.264 clips (``bench.clips.write_clip``: a moving texture, 1280x512 by default, with a calibration so that the
remap runs) of ``--frames`` frames and of 4x as many.

Per stereo frame, in milliseconds, each stage as it runs in the real streaming loop (``infer_stream.stream``
with a ``StageClock``: each thread adds the time it spends in its stage), the better of the short and the long
clip's run:

* ``decode``: the source's iteration (PyAV decode + rgb24 + split into views), decode thread;
* ``rectify_resize``: ``ingest.PairProcessor`` (remaps onto a 2x-output grid + INTER_AREA 2x2 means), decode
  thread;
* ``network``: uint8 batch -> float tensors + ``models.scoring.predict_disparity`` (both views, the device's
  precision), main thread (on CUDA the device is synchronised before the time is read);
* ``refine_fill``: the refinement of both maps, the left-right check and occlusion fill
  (``models.scoring.postprocess``, infer's defaults), refine thread;
* ``warp_ssim``: ``models.scoring.reconstruction_ssim`` + the maps upsampled to the output size + the disparity
  statistics + the copy to the CPU, encode thread;
* ``encode_csv``: ``OutputWriter.write`` (colour map, H.264 of left | disparity at the output size, CSV rows) +
  close, encode thread.

The threads overlap and share the cores, so a stage's time includes the waits for a core the others hold, and
the sum of stages exceeds the end-to-end time when the overlap wins (``ratio_vs_stage_sum`` > 1); target
``ratio_vs_stage_sum >= 0.91`` (little end-to-end time is spent outside the six stages).

End to end: ``infer.infer_recording`` in a fresh subprocess per clip (model loaded and one batch run
before); ``end_to_end_ms`` = streaming seconds per frame (decode to the last encoded frame), the best of the
short and long clip. ``network_fps``: the network alone, timed in each child right before it streams, over as
many frames as the short clip (a window as long as the end-to-end run's), the best of the two children: best
against best over windows of like length, so that a shared machine's quiet moments favour neither side.
``network_fps_best_short`` and ``ratio_vs_network_best_short`` keep the stricter reference (the best 4-batch
stretch of the children). OpenMP runs with the environment's wait policy (libgomp's default unless
``OMP_WAIT_POLICY`` is set), as ``infer`` does. ``method_fps``: the same loop with the network's maps refined on
the pair (``models.refine.refine_maps``, what infer does to every frame by default): the estimator's own
compute. Target for width 1.0: ``end_to_end_fps >= 0.85 x method_fps`` (``ratio_vs_method``: the pipeline
around the estimator costs little); ``ratio_vs_network`` (against the network alone) is printed beside it. Peak memory: ``VmHWM`` of each subprocess
(reset after the model is loaded and warmed up, so that it covers the streaming), short vs 4x long clip within
10 %.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import click
import torch

from models.refine import refine_maps
from models.scoring import predict_disparity
from models.stereo import StereoNet, StereoNetConfig
from pipeline.bench.clips import demo_calibration, write_clip
from pipeline.bench.procmem import peak_mb, reset_peak, vm_mb
from pipeline.checkpoint import load_matcher, load_model, save_checkpoint
from pipeline.config import load_config
from pipeline.io import cache
from pipeline.io.calib import write_calibration_yaml
from pipeline.io.manifest import Recording
from pipeline.precision import pick_device, pick_precision
from pipeline.stages import infer as inf
from pipeline.stages.infer_stream import STAGES, StageClock

CLIP_SIZE = (1280, 512)
#: the post-processing stages (after the network)
POST = ("refine_fill", "warp_ssim", "encode_csv")


def model_configs() -> list[tuple[str, dict, tuple[int, int], str]]:
    """``[(name, model config dict, network size, output size)]``: cpu-default, the same at width 1.0, and the
    two-view ``cpu-match`` network at its training size (output native and at the network size) and at twice it;
    SGBM at both sizes."""

    cfg = load_config("cpu-default")
    m = asdict(cfg.model)
    size = tuple(cfg.size)
    match = load_config("cpu-match")
    mm, ms = asdict(match.model), tuple(match.size)
    big = (2 * ms[0], 2 * ms[1])
    n = "native"
    return [(f"cpu-default (width {m['width']:g})", m, size, n), ("width 1.0", {**m, "width": 1.0}, size, n),
            (f"cpu-match {ms[0]}x{ms[1]}", mm, ms, n),
            (f"cpu-match {ms[0]}x{ms[1]}, output {ms[0]}x{ms[1]}", mm, ms, f"{ms[0]}x{ms[1]}"),
            (f"cpu-match {big[0]}x{big[1]}", mm, big, n),
            (f"SGBM {size[0]}x{size[1]}", {"method": "SGBM"}, size, n),
            (f"SGBM {big[0]}x{big[1]}", {"method": "SGBM"}, big, n)]


def make_checkpoint(path: Path, model_cfg: dict, size: tuple[int, int]) -> Path | str:
    """A random-initialised checkpoint of ``model_cfg`` at ``size``; for a classical row (``{"method": M}``) the
    string ``method:M:WxH`` the child loads as ``checkpoint.load_matcher``."""

    if "method" in model_cfg:
        return f"method:{model_cfg['method']}:{size[0]}x{size[1]}"
    torch.manual_seed(0)
    net = StereoNet(StereoNetConfig(**model_cfg))
    return save_checkpoint(path, model=net, epoch=0, config={"name": "bench", "model": model_cfg, "size": list(size)})


# ----------------------------------------------------------------------------------------------
# one infer run, in a subprocess


def run_child(clip: Path, calib: Path, ckpt: Path, workdir: Path, batch_size: int, net_frames: int,
              output: str = "native") -> dict:
    out = subprocess.run([sys.executable, "-m", "pipeline.bench.infer", "--child", str(clip), str(calib), str(ckpt),
                          str(workdir), str(batch_size), str(net_frames), output], capture_output=True, text=True,
                         check=False)
    if out.returncode != 0:
        raise RuntimeError(f"infer subprocess failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _network_alone(lm, batch: int, net_frames: int, device: torch.device, precision: str,
                   refine: bool = False) -> tuple[float, float]:
    """Seconds per frame of the network alone on random input (``refine``: its maps refined too): over
    ``net_frames`` frames (a window as long as the short clip's run) and over its best 4-batch stretch."""
    w, h = lm.size
    x = torch.rand(batch, 3, h, w, device=device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def run():
        d_l, d_r = predict_disparity(lm.model, x, x, precision)
        if refine:
            refine_maps(x, x, d_l, d_r)

    with torch.inference_mode():
        run()  # warm-up (kernel selection, oneDNN primitive caches)
        groups = max(1, -(-net_frames // (4 * batch)))
        short_s = []
        sync()
        t_all = time.perf_counter()
        for _ in range(groups):
            t0 = time.perf_counter()
            for _ in range(4):
                run()
            sync()
            short_s.append((time.perf_counter() - t0) / (4 * batch))
    return (time.perf_counter() - t_all) / (groups * 4 * batch), min(short_s)


def _child(argv: list[str]) -> None:
    """``python -m pipeline.bench.infer --child CLIP CALIB CKPT WORKDIR BATCH NET_FRAMES OUTPUT``: the network alone
    over NET_FRAMES frames, then infer (maps written at OUTPUT: native or WxH) with a ``StageClock``; print timings +
    peak RSS."""
    clip, calib, ckpt, workdir, batch, net_frames, output = argv
    output_size = output if output == "native" else tuple(int(v) for v in output.split("x"))
    workdir = Path(workdir)
    store = cache.Cache(Path(tempfile.mkdtemp(prefix="cache-", dir=workdir)))
    device = pick_device()
    precision = pick_precision(device)
    classical = ckpt.startswith("method:")
    if classical:
        _, name, size = ckpt.split(":")
        lm = load_matcher(name, tuple(int(v) for v in size.split("x")))
    else:
        lm = load_model(ckpt, device)
    net_window, net_short = _network_alone(lm, int(batch), int(net_frames), device, precision)
    method_window, _ = _network_alone(lm, int(batch), int(net_frames), device, precision, refine=not classical)
    imports = vm_mb("VmRSS")
    hwm = reset_peak()
    out = Path(tempfile.mkdtemp(prefix="out-", dir=workdir)) / "rec"
    clock = StageClock()
    rec = Recording("bench", "side-by-side", Path(clip), calibration=Path(calib), split="test")
    t0 = time.perf_counter()
    r = inf.infer_recording(rec, lm, inf.InferOptions(batch_size=int(batch), device=device, precision=precision,
                                                      progress=False, output_size=output_size), out=out, clock=clock,
                            store=store)
    wall = time.perf_counter() - t0
    peak = peak_mb(hwm)
    print(json.dumps({"frames": r.summary["frames"], "stream_s": r.summary["seconds"], "wall_s": wall,
                      "stage_ms": clock.ms_per_frame(), "network_ms": net_window * 1000.0,
                      "network_ms_best_short": net_short * 1000.0,
                      "method_ms": method_window * 1000.0, "peak_rss_mb": peak, "before_rss_mb": imports,
                      "device": str(device), "precision": precision, "output_size": r.summary["output_size"]}))


# ----------------------------------------------------------------------------------------------


def _figures(name: str, mcfg: dict, size, rs: dict, rl: dict) -> dict:
    """One model's JSON row from its short (``rs``) and long (``rl``) child runs."""
    e2e = min(rs["stream_s"] / rs["frames"], rl["stream_s"] / rl["frames"]) * 1000.0
    stages = {k: min(rs["stage_ms"][k], rl["stage_ms"][k]) for k in STAGES}
    stage_sum = sum(stages.values())
    # network alone: the best of the children's windows (each as long as the short clip, right before
    # streaming); end to end: the best of the two clips. Best against best over windows of like length.
    net_fps = 1000.0 / min(rs["network_ms"], rl["network_ms"])
    net_fps_short = 1000.0 / min(rs["network_ms_best_short"], rl["network_ms_best_short"])
    method_fps = 1000.0 / min(rs["method_ms"], rl["method_ms"])
    return {
        "model": name, "model_config": mcfg, "network_size": list(size), "output_size": rs["output_size"],
        "post_ms": sum(stages[k] for k in POST), "device": rs["device"],
        "precision": rs["precision"], "frames_short": rs["frames"], "frames_long": rl["frames"],
        "network_fps": net_fps, "end_to_end_fps": 1000.0 / e2e, "stage_ms": stages,
        "stage_sum_ms": stage_sum, "end_to_end_ms": e2e,
        "end_to_end_ms_short": rs["stream_s"] / rs["frames"] * 1000.0,
        "end_to_end_ms_long": rl["stream_s"] / rl["frames"] * 1000.0,
        "ratio_vs_network": (1000.0 / e2e) / net_fps, "method_fps": method_fps,
        "ratio_vs_method": (1000.0 / e2e) / method_fps, "ratio_vs_stage_sum": stage_sum / e2e,
        "network_fps_best_short": net_fps_short, "ratio_vs_network_best_short": (1000.0 / e2e) / net_fps_short,
        "peak_rss_mb_short": rs["peak_rss_mb"], "peak_rss_mb_long": rl["peak_rss_mb"],
        "rss_before_mb": rs["before_rss_mb"],
    }


def run_bench(frames: int = 200, batch_size: int = inf.DEFAULT_BATCH, clip_size: tuple[int, int] = CLIP_SIZE,
              log=print, wide: bool = True) -> list[dict]:
    """The figures of every model (``wide=False``: cpu-default and SGBM only, for a quick check)."""

    results = []
    with tempfile.TemporaryDirectory(prefix="siamdepth-bench-infer-") as tmp:
        tmp = Path(tmp)
        log(f"generating clips: {frames} and {4 * frames} frames of {clip_size[0]}x{clip_size[1]} side-by-side")
        short = write_clip(tmp / "short.mp4", frames, clip_size)
        long = write_clip(tmp / "long.mp4", 4 * frames, clip_size)
        calib = tmp / "calib.yaml"
        write_calibration_yaml(calib, demo_calibration((clip_size[0] // 2, clip_size[1])))
        rows = model_configs()
        if not wide:  # cpu-default and SGBM at its size
            rows = [rows[0], *(r for r in rows if r[1].get("method") == "SGBM" and r[2] == rows[0][2])]
        for i, (name, mcfg, size, output) in enumerate(rows):
            ckpt = make_checkpoint(tmp / f"model{i}.pt", mcfg, size)
            log(f"{name}: end to end, {frames} frames ...")
            rs = run_child(short, calib, ckpt, tmp, batch_size, frames, output)
            log(f"{name}: end to end, {4 * frames} frames ...")
            rl = run_child(long, calib, ckpt, tmp, batch_size, frames, output)
            results.append({**_figures(name, mcfg, size, rs, rl), "batch_size": batch_size,
                            "clip_size": list(clip_size), "torch_threads": torch.get_num_threads()})
    return with_post_ratios(with_sgbm_ratios(results))


def with_post_ratios(results: list[dict]) -> list[dict]:
    """Each row's ``post_ratio_native_vs_network``: its post-processing ms per frame over that of the row of the
    same model config and network size whose maps are written at the network size (None where there is none, and
    for that row itself)."""
    at_net = {(json.dumps(r["model_config"], sort_keys=True), tuple(r["network_size"])): r["post_ms"]
              for r in results if tuple(r["output_size"]) == tuple(r["network_size"])}
    out = []
    for r in results:
        ref = at_net.get((json.dumps(r["model_config"], sort_keys=True), tuple(r["network_size"])))
        own = tuple(r["output_size"]) == tuple(r["network_size"])
        out.append({**r, "post_ratio_native_vs_network": None if ref is None or own else r["post_ms"] / ref})
    return out


def with_sgbm_ratios(results: list[dict]) -> list[dict]:
    """Each row's ``ratio_vs_sgbm``: its end-to-end frames/s over SGBM's at the same network size, in this run
    (None where no SGBM row has that size)."""
    sgbm = {tuple(r["network_size"]): r["end_to_end_fps"] for r in results
            if r["model_config"].get("method") == "SGBM" and tuple(r["output_size"]) != tuple(r["network_size"])}
    return [{**r, "ratio_vs_sgbm": (r["end_to_end_fps"] / sgbm[tuple(r["network_size"])]
                                    if tuple(r["network_size"]) in sgbm else None)} for r in results]


def format_table(results: list[dict]) -> str:
    lines = []
    for r in results:
        lines.append(f"{r['model']}: network {r['network_size'][0]}x{r['network_size'][1]}, output "
                     f"{r['output_size'][0]}x{r['output_size'][1]}, {r['device']} "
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
            f"  {'network + refinement only':<28} {1000.0 / r['method_fps']:9.2f} ms/frame  ({r['method_fps']:.1f} "
            "frames/s: the estimator infer runs)",
            f"  stage sum / end to end = {r['ratio_vs_stage_sum']:.3f} (target >= {1 / 1.1:.3f}: "
            "little time outside the stages; above 1: the threads overlap)",
            f"  end-to-end fps / (network + refinement) fps = {r['ratio_vs_method']:.3f}"
            + (" (target >= 0.85)" if r["model"] == "width 1.0" else ""),
            f"  end-to-end fps / network fps = {r['ratio_vs_network']:.3f}"
            + f"; against the best 4-batch stretch {r['ratio_vs_network_best_short']:.3f}",
            *([f"  end-to-end fps / SGBM's end-to-end fps at {r['network_size'][0]}x{r['network_size'][1]} = "
               f"{r['ratio_vs_sgbm']:.3f} (target >= 1)"] if r.get("ratio_vs_sgbm") is not None
              and r["model_config"].get("method") is None else []),
            *([f"  post-processing ({' + '.join(POST)}) {r['post_ms']:.2f} ms/frame = "
               f"{r['post_ratio_native_vs_network']:.3f} x that with the maps at the network size (target <= 1.5)"]
              if r.get("post_ratio_native_vs_network") is not None else []),
            f"  peak RSS {r['frames_short']} frames {r['peak_rss_mb_short']:.0f} MiB, {r['frames_long']} frames "
            f"{r['peak_rss_mb_long']:.0f} MiB: ratio {r['peak_rss_mb_long'] / r['peak_rss_mb_short']:.3f} "
            f"(target within 10%; resident before streaming {r['rss_before_mb']:.0f} MiB)",
        ]
    return "\n".join(lines)


def main(frames: int = 200, batch_size: int = inf.DEFAULT_BATCH, clip_size: tuple[int, int] = CLIP_SIZE,
         json_path: Path | None = None) -> list[dict]:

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
