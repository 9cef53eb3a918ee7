"""``siamdepth bench bulk``: the Ray engine's overhead, as the wall time of a 4-recording manifest inferred with the
local engine (one after another) and with the Ray engine (one task per recording, a local cluster of this
machine's cores), each from an empty cache of its own.

Figures: both wall times, the Ray cluster's start-up apart, and ``ratio = local / ray`` (target >= 0.9 on 2 cores:
Ray costs at most a tenth; above 1, its parallel tasks beat the sequential loop); and OpenCV's SGBM over the same
manifest through the same infer path and local engine (``infer --method SGBM``), so that ``ratio_vs_sgbm`` (the
network's bulk frames/s over SGBM's) says what the learned path costs against the classical one.
"""
from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from pathlib import Path

import click

from pipeline.bench.clips import demo_calibration, write_clip
from pipeline.bench.infer import make_checkpoint, model_configs
from pipeline.checkpoint import load_matcher, load_model
from pipeline.engine import LocalEngine, RayEngine, import_ray
from pipeline.io import cache
from pipeline.io.calib import write_calibration_yaml
from pipeline.precision import pick_device
from pipeline.stages import infer

RECORDINGS = 4


def _inputs(tmp: Path, frames: int, clip_size: tuple[int, int], log) -> tuple[Path, Path]:
    """A manifest of ``RECORDINGS`` generated clips (one calibration) and a cpu-default checkpoint."""

    log(f"generating {RECORDINGS} clips of {frames} frames, {clip_size[0]}x{clip_size[1]} side-by-side")
    calib = tmp / "calib.yaml"
    write_calibration_yaml(calib, demo_calibration((clip_size[0] // 2, clip_size[1])))
    entries = []
    for i in range(RECORDINGS):
        clip = write_clip(tmp / f"rec{i}.mp4", frames, clip_size, seed=i, motion="camera")
        entries.append(f'[[recording]]\nid = "rec{i}"\nlayout = "side-by-side"\nvideo = "{clip}"\n'
                       f'calibration = "{calib}"\nsplit = "test"\n')
    manifest = tmp / "bulk.toml"
    manifest.write_text("\n".join(entries))
    _, mcfg, size, _ = model_configs()[0]
    return manifest, make_checkpoint(tmp / "ckpt.pt", mcfg, size)


def _timed_infer(manifest: Path, ckpt: Path | str, out: Path, engine, store: cache.Cache) -> tuple[float, list]:
    """Wall seconds and rows of inferring the manifest with the checkpoint ``ckpt`` (or ``"SGBM"``: the matcher)
    into the cache ``store``."""

    lm = load_matcher(ckpt) if ckpt == "SGBM" else load_model(ckpt, pick_device(None))
    t0 = time.perf_counter()
    rows = infer.infer_manifest(manifest, lm, infer.InferOptions(progress=False), out_root=out, engine=engine,
                                log=lambda m: None, store=store)
    return time.perf_counter() - t0, rows


def run_bench(frames: int = 100, clip_size: tuple[int, int] = (768, 192), log=print) -> dict:
    # lazy: Ray is an optional extra, loaded only by the Ray engine
    import ray


    cpus = len(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory(prefix="siamdepth-bench-bulk-") as tmp:
        tmp = Path(tmp)
        manifest, ckpt = _inputs(tmp, frames, clip_size, log)
        log("local engine ...")
        local_s, local_rows = _timed_infer(manifest, ckpt, tmp / "out-local", LocalEngine(),
                                           cache.Cache(tmp / "cache-local"))
        log("SGBM, local engine ...")
        sgbm_s, sgbm_rows = _timed_infer(manifest, "SGBM", tmp / "out-sgbm", LocalEngine(),
                                         cache.Cache(tmp / "cache-sgbm"))
        log(f"ray engine ({cpus} CPUs, 1 per task) ...")
        t0 = time.perf_counter()
        ray.init(num_cpus=cpus, include_dashboard=False, logging_level=logging.WARNING)
        start_s = time.perf_counter() - t0
        try:
            ray_s, ray_rows = _timed_infer(manifest, ckpt, tmp / "out-ray", RayEngine(), cache.Cache(tmp / "cache-ray"))
        finally:
            ray.shutdown()
        same = all((tmp / "out-local" / r.name / "ssim.csv").read_bytes() == (tmp / "out-ray" / r.name / "ssim.csv")
                   .read_bytes() for r in local_rows)
    frames_total = sum(r.frames or 0 for r in local_rows)
    return {"recordings": RECORDINGS, "frames_per_recording": frames, "clip_size": list(clip_size), "cpus": cpus,
            "statuses": {"local": [r.status for r in local_rows], "ray": [r.status for r in ray_rows]},
            "local_s": local_s, "ray_s": ray_s, "ray_start_s": start_s, "ratio": local_s / ray_s,
            "ratio_with_start": local_s / (ray_s + start_s), "local_frames_per_s": frames_total / local_s,
            "ray_frames_per_s": frames_total / ray_s, "ssim_csv_identical": same,
            "sgbm_s": sgbm_s, "sgbm_frames_per_s": sum(r.frames or 0 for r in sgbm_rows) / sgbm_s,
            "ratio_vs_sgbm": (frames_total / local_s) / (sum(r.frames or 0 for r in sgbm_rows) / sgbm_s)}


def format_table(r: dict) -> str:
    return "\n".join([
        f"infer, {r['recordings']} recordings x {r['frames_per_recording']} frames "
        f"({r['clip_size'][0]}x{r['clip_size'][1]}), {r['cpus']} CPUs",
        f"  local engine   {r['local_s']:7.2f} s  ({r['local_frames_per_s']:.1f} frames/s)",
        f"  ray engine     {r['ray_s']:7.2f} s  ({r['ray_frames_per_s']:.1f} frames/s; cluster start "
        f"{r['ray_start_s']:.2f} s more)",
        f"  local / ray = {r['ratio']:.3f} (target >= 0.9); with the cluster start {r['ratio_with_start']:.3f}",
        f"  ssim.csv identical: {r['ssim_csv_identical']}",
        f"  SGBM, local    {r['sgbm_s']:7.2f} s  ({r['sgbm_frames_per_s']:.1f} frames/s); network / SGBM frames/s = "
        f"{r['ratio_vs_sgbm']:.3f} (target >= 1)",
    ])


def main(frames: int = 100, clip_size: tuple[int, int] = (768, 192), json_path: Path | None = None) -> dict:


    import_ray()
    r = run_bench(frames, clip_size, log=lambda m: click.echo(m, err=True))
    click.echo(format_table(r))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(r, indent=2) + "\n")
    return r
