"""``siamdepth bench adapt``: does the adaptation loop keep the model busy, and does its memory stay flat?

Measured in one run on generated side-by-side clips (``pipeline.bench.clips``: a texture under a slow camera
motion, with a calibration) and a base network of the ``cpu-default`` architecture:

* ``adapt_steps_per_s``: the adapt stage's own optimiser loop (``train_one_epoch`` over batches that a
  background thread reads out of the ingest memmap), from its ``metrics.csv``: the loop's seconds of the second
  chunk of ``STEPS`` steps, the first being the warm-up (kernel and allocator set-up of a fresh process), as
  model-only's; the measurements between chunks are not the loop's;
* ``model_only_steps_per_s``: forward + loss + backward + Adam on random tensors already on the device
  (``bench.train.model_only`` with the same batch, size, loss, precision and CPU thread count as the stage,
  ``adapt.resolved_threads``; best of two trials after a warm-up);
* ``ratio`` = adapt / model-only (target >= 0.9);
* ``peak_rss_mb_short`` / ``peak_rss_mb_long``: peak resident memory of an adapt subprocess on a clip and on one
  4x longer (``VmHWM`` after the imports, as ``bench ingest`` measures it). Target: within 10 %.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import click
import torch

from pipeline.bench import train as bench_train
from pipeline.bench.clips import demo_calibration, write_clip
from pipeline.bench.procmem import peak_mb, reset_peak, vm_mb
from pipeline.checkpoint import save_checkpoint
from pipeline.config import load_config
from pipeline.io import cache
from pipeline.io.calib import write_calibration_yaml
from pipeline.io.manifest import Recording
from pipeline.precision import pick_device
from pipeline.stages import adapt
from pipeline.stages.adapt import AdaptConfig
from pipeline.stages.train import build_model

STEPS = 20


def _recording(video: Path, calib: Path):
    return Recording(id=video.stem, layout="side-by-side", video=video, calibration=calib, split="test")


def _base_checkpoint(path: Path, config: str) -> tuple[Path, object]:
    cfg = load_config(config)
    torch.manual_seed(0)
    model = build_model(cfg)
    save_checkpoint(path, model=model, epoch=0, config={"name": cfg.name, "model": dataclasses.asdict(cfg.model),
                                                        "size": list(cfg.size)})
    return path, cfg


def adapt_cfg(steps: int = STEPS):
    """The adapt defaults but two chunks of ``steps`` (warm-up, timed) and 8 measured frames."""

    return AdaptConfig(steps=2 * steps, eval_every=steps, eval_frames=8)


def loop_steps_per_s(folder: Path) -> float:
    """Steps per second of the optimiser loop in the last chunk of a run (``metrics.csv``'s last two rows: its
    steps, and the loop's seconds)."""
    with open(folder / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    if len(rows) < 2 or not rows[-1]["seconds"]:
        raise ValueError(f"{folder / 'metrics.csv'} has no timed chunk")
    return (int(rows[-1]["step"]) - int(rows[-2]["step"])) / float(rows[-1]["seconds"])


def model_only_steps_per_s(train_cfg, ad, steps: int) -> float:
    cfg = dataclasses.replace(train_cfg, batch_size=ad.batch_size, loss=ad.loss_config())
    device = pick_device()
    model, opt = bench_train._setup(cfg, device)
    bench_train.model_only(cfg, device, 2, model, opt)  # warm-up
    return max(bench_train.model_only(cfg, device, steps, model, opt) for _ in range(2)) / ad.batch_size


def run_child(video: Path, calib: Path, ckpt: Path, cache_dir: Path) -> dict:
    out = subprocess.run([sys.executable, "-m", "pipeline.bench.adapt", "--child", str(video), str(calib),
                          str(ckpt), str(cache_dir)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_bench(frames: int = 120, config: str = "cpu-default", clip_size: tuple[int, int] = (768, 192),
              log=print) -> dict:
    with tempfile.TemporaryDirectory(prefix="siamdepth-bench-adapt-") as tmp:
        tmp = Path(tmp)
        short = write_clip(tmp / "short.mp4", frames, clip_size, motion="camera")
        long = write_clip(tmp / "long.mp4", 4 * frames, clip_size, motion="camera")
        calib = tmp / "calib.yaml"
        write_calibration_yaml(calib, demo_calibration((clip_size[0] // 2, clip_size[1])))
        ckpt, train_cfg = _base_checkpoint(tmp / "base.pt", config)
        threads = adapt.resolved_threads(adapt_cfg(), pick_device(None))  # what the adapt stage runs with
        log(f"bench adapt: {frames} and {4 * frames} frames, {STEPS} warm-up + {STEPS} timed steps each, "
            f"{threads or torch.get_num_threads()} threads")
        res = {k: run_child(v, calib, ckpt, tmp / f"cache-{k}") for k, v in (("short", short), ("long", long))}
        with adapt.torch_threads(threads):  # model-only at the adaptation's thread count
            mo = model_only_steps_per_s(train_cfg, adapt_cfg(), STEPS)
    loop = max(r["steps_per_s"] for r in res.values())
    ps, pl = res["short"]["peak_rss_mb"], res["long"]["peak_rss_mb"]
    return {"config": config, "steps": STEPS, "frames_short": frames, "frames_long": 4 * frames,
            "batch_size": adapt_cfg().batch_size, "adapt_steps_per_s": loop, "model_only_steps_per_s": mo,
            "ratio": loop / mo, "peak_rss_mb_short": ps, "peak_rss_mb_long": pl, "rss_ratio": pl / ps,
            "steps_per_s_short": res["short"]["steps_per_s"], "steps_per_s_long": res["long"]["steps_per_s"]}


def format_table(r: dict) -> str:
    return "\n".join([
        f"adapt loop      {r['adapt_steps_per_s']:8.2f} steps/s (batch {r['batch_size']})",
        f"model only      {r['model_only_steps_per_s']:8.2f} steps/s",
        f"ratio           {r['ratio']:8.3f}{'' if r['ratio'] >= 0.9 else '  (< 0.9 target)'}",
        f"peak RSS        {r['peak_rss_mb_short']:8.1f} MiB ({r['frames_short']} frames), "
        f"{r['peak_rss_mb_long']:.1f} MiB ({r['frames_long']} frames): x{r['rss_ratio']:.3f}"
        f"{'' if r['rss_ratio'] <= 1.1 else '  (> 1.1 target)'}"])


def main(frames: int = 120, json_path: Path | None = None) -> dict:
    r = run_bench(frames, log=lambda m: click.echo(m, err=True))
    click.echo(format_table(r))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(r, indent=2) + "\n")
    return r


def _child(argv: list[str]) -> None:
    """``python -m pipeline.bench.adapt --child VIDEO CALIB CKPT CACHE``: ingest and adapt (both streaming from
    disk), print the peak RSS and the loop's steps/s."""
    video, calib, ckpt, cache_dir = argv
    rec = _recording(Path(video), Path(calib))
    before = vm_mb("VmRSS")
    hwm = reset_peak()
    res = adapt.adapt_recording(rec, Path(ckpt), adapt_cfg(), progress=False, log=lambda m: None,
                                store=cache.Cache(cache_dir))
    print(json.dumps({"peak_rss_mb": peak_mb(hwm), "imports_rss_mb": before,
                      "steps_per_s": loop_steps_per_s(res.folder)}))


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--child":
        _child(sys.argv[2:])
    else:
        sys.exit("usage: python -m pipeline.bench.adapt --child VIDEO CALIB CKPT CACHE (use `siamdepth bench adapt`)")
