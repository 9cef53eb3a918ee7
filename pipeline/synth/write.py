"""Writing recordings and sets: ``write_recording`` renders one recording's files, ``generate`` a set.

Each recording is a cache entry of the stage ``synth`` (``recording_stage``: params = everything its files
depend on, no deps), built by ``cache.run_stage`` (one lock per recording, a temporary folder, ``manifest.json``
last, renamed into place, reused when done). The set folder (``--out``, ``data/synthetic`` by default) is an
export of those entries: ``<out>/<id>/`` hardlinks the entry's files (``cache.export_folder(link=True)``, so
the recordings are on disk once), then ``<out>/synthetic.toml`` and, last, ``<out>/synth.json`` (the set is
complete) are written. An identical rerun finds ``synth.json`` and the recordings in place and does nothing;
a changed setting renders only the recordings whose entry it changes.

Determinism: everything derives from ``(seed, recording index)``; the H.264 encoder runs with one thread,
the npz entries carry a fixed timestamp, ``scene.json`` holds no time: the same seed gives byte-identical
files (on the same machine and library versions).
"""
from __future__ import annotations

import hashlib
import io
import json
import multiprocessing as mp
import os
import queue as queue_mod
import shutil
import zipfile
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from pipeline.io import cache, calib
from pipeline.io.video import VideoWriter
from pipeline.synth.params import (
    GT_SCALE,
    VERSION,
    RecordingSpec,
    SynthConfig,
    frames_of,
    manifest_text,
    recording_specs,
)
from pipeline.synth.render import _crop, _gt, _raw_from_canvas, _render_canvas, draw_scene_params, observe
from pipeline.synth.scene import build_scene

STAGE = "synth"
MANIFEST_NAME = "synthetic.toml"
DONE_NAME = "synth.json"  # written last: the set is complete


def recording_files(spec: RecordingSpec) -> list[str]:
    """The files of one recording, ``scene.json`` (written last) at the end."""
    return [*spec.videos, "calib.yaml", "gt_disparity.npz", "scene.json"]


def recording_stage(cfg: SynthConfig, spec: RecordingSpec, store: cache.Cache | None = None) -> cache.Stage:
    """The cache entry of one recording: its files depend on the set's seed, frames, size and fps and on the
    recording's spec (id, index, layout, split, instrument), and read nothing."""
    params = {"seed": cfg.seed, "frames": frames_of(cfg, spec), "size": list(cfg.size), "fps": cfg.fps,
              "spec": asdict(spec)}
    return cache.Stage(STAGE, VERSION, params, {}, tuple(recording_files(spec)), cache=store)


_CRF = 18  # H.264 quality of recordings without phenomena (nearly lossless)


def save_npz(path: Path, arrays: dict) -> None:
    """``np.savez_compressed`` layout with fixed zip timestamps (byte-identical for identical arrays); deflate
    level 6: on the disparity maps about a fifth smaller than level 3 for twice its CPU time (about 1 s more
    per 300-frame recording; figures in docs/synthetic.md)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=False)
            zf.writestr(info, buf.getvalue(), compresslevel=6)


def write_recording(cfg: SynthConfig, spec: RecordingSpec, folder: Path, on_frame=None, noise: bool = True,
                    vignette: bool = True) -> dict:
    """Render one recording into ``folder`` (which must exist and be empty): video(s), ``calib.yaml``,
    ``gt_disparity.npz`` and, last, ``scene.json``. ``on_frame(1)`` is called after every frame (progress).
    ``noise`` / ``vignette`` switch the sensor effects (tests). Returns the scene.json content."""
    params = draw_scene_params(cfg, spec)
    scene = build_scene(params)
    w, h = cfg.size
    n = params.frames  # frames_of(cfg, spec): this recording's length
    calib.write_calibration_yaml(folder / "calib.yaml", scene.calib)
    crf = params.phenomena["h264"]["crf"] if params.phenomena is not None else _CRF
    writers = [VideoWriter(folder / v, cfg.fps, crf=crf, threads=1) for v in spec.videos]
    gt = {k: np.zeros((n, h, w), np.uint16 if k in ("left", "right") else bool)
          for k in ("left", "right", "occ_left", "occ_right")}
    zmin, zmax, dmin, dmax, occ_frac, ins_frac = np.inf, -np.inf, np.inf, -np.inf, 0.0, 0.0
    try:
        for i in range(n):
            rgb, depth, obj = _render_canvas(scene, i / cfg.fps)
            rgb = observe(scene, i / cfg.fps, rgb, depth, obj)
            left, right = _raw_from_canvas(scene, rgb, i, noise=noise, vignette=vignette)
            if spec.layout == "side-by-side":
                writers[0].write(np.concatenate([left, right], 1))
            elif spec.layout == "top-bottom":
                writers[0].write(np.concatenate([left, right], 0))
            else:
                writers[0].write(left)
                writers[1].write(right)
            g = _gt(scene, depth)
            d = np.clip(np.round(g["disp"] * GT_SCALE), 1, 65535).astype(np.uint16)
            gt["left"][i], gt["right"][i] = d
            gt["occ_left"][i], gt["occ_right"][i] = g["occ"]
            zmin, zmax = min(zmin, float(g["depth"].min())), max(zmax, float(g["depth"].max()))
            dmin, dmax = min(dmin, float(g["disp"].min())), max(dmax, float(g["disp"].max()))
            occ_frac += float(g["occ"][0].mean()) / n
            if obj is not None:
                ins_frac += float((_crop(scene, obj)[0] > 0).mean()) / n
            if on_frame is not None:
                on_frame(1)
    finally:
        for wr in writers:
            wr.close()
    save_npz(folder / "gt_disparity.npz", {**gt, "scale": np.array(GT_SCALE, np.int32)})
    info = {
        "key": recording_stage(cfg, spec).key, "version": VERSION, "id": spec.id, "split": spec.split,
        "layout": spec.layout, "files": spec.videos + ["calib.yaml", "gt_disparity.npz"],
        "frames": n, "fps": cfg.fps, "view_size": list(cfg.size),
        "rectified": {"focal_px": scene.f, "baseline_mm": scene.baseline, "cx": scene.cx, "cy": scene.cy},
        "depth_range_mm": [zmin, zmax], "disparity_range_px": [dmin, dmax], "max_disparity_frac": dmax / w,
        "phenomena": spec.phenomena, "h264": {"crf": crf, "kbit_s": _kbit_s(folder, spec, n / cfg.fps)},
        "occluded_fraction_left": occ_frac, "instrument_fraction_left": ins_frac,
        "gt": {"file": "gt_disparity.npz", "scale": GT_SCALE, "invalid": 0,
               "convention": "left (x,y) seen in right at (x-d,y); right (x,y) seen in left at (x+d,y)"},
        "params": asdict(params),
    }
    (folder / "scene.json").write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
    return info


def _kbit_s(folder: Path, spec: RecordingSpec, seconds: float) -> float:
    """The video's mean bitrate over its ``seconds`` (both views, kbit/s)."""
    return round(sum((folder / v).stat().st_size for v in spec.videos) * 8 / 1000 / seconds, 1)


def render_recording(cfg: SynthConfig, spec: RecordingSpec, on_frame, store: cache.Cache) -> cache.StageResult:
    """The recording's entry in ``store``: rendered (``write_recording``) through ``cache.run_stage``, or reused."""
    def work(folder: Path, manifest: dict) -> None:
        manifest["recording"] = spec.id
        write_recording(cfg, spec, folder, on_frame=on_frame)

    return cache.run_stage(recording_stage(cfg, spec, store), work)


def _set_record(cfg: SynthConfig) -> dict:
    specs = recording_specs(cfg)
    return {"version": VERSION, "config": {**asdict(cfg), "size": list(cfg.size)},
            "recordings": {s.id: recording_stage(cfg, s).key for s in specs},
            "manifest_sha256": hashlib.sha256(manifest_text(cfg).encode()).hexdigest()}


def _recording_done(cfg: SynthConfig, spec: RecordingSpec, out: Path) -> bool:
    """``out/<id>`` holds the recording's files, exported from its current cache entry."""
    folder = out / spec.id
    try:
        key = json.loads((folder / "scene.json").read_text()).get("key")
    except (OSError, ValueError, AttributeError):
        return False
    return key == recording_stage(cfg, spec).key and all((folder / f).is_file() for f in recording_files(spec))


def is_complete(cfg: SynthConfig, out: Path) -> bool:
    """The set in ``out`` is complete and made with ``cfg`` (done marker written last, and every recording)."""
    out = Path(out)
    try:
        if json.loads((out / DONE_NAME).read_text()) != _set_record(cfg):
            return False
    except (OSError, ValueError):
        return False
    return (out / MANIFEST_NAME).is_file() and all(_recording_done(cfg, s, out) for s in recording_specs(cfg))


def default_jobs() -> int:
    """Recordings rendered in parallel by default: one per CPU core, at most 8."""
    return max(1, min(8, os.cpu_count() or 1))


def _export(cfg: SynthConfig, spec: RecordingSpec, out: Path, store: cache.Cache) -> None:
    """``out/<id>`` = hardlinks of the recording's cache entry (refused where it holds other files)."""
    names = set(recording_files(spec))
    cache.export_folder(recording_stage(cfg, spec, store).folder, out / spec.id, lambda p: p.name in names,
                        "a siamdepth synth recording", link=True)


def generate(cfg: SynthConfig, out: str | Path, progress: bool = True, jobs: int = 1,
             store: cache.Cache | None = None) -> tuple[Path, bool]:
    """Write the set into ``out`` (see the module doc): ``out/<id>/...`` per recording, ``out/synthetic.toml``
    (paths relative to it) and, last, ``out/synth.json``. Recordings missing from the cache are rendered,
    ``jobs`` in parallel processes (the files do not depend on it), and each is exported as soon as it is done,
    so a killed run keeps what it finished. Returns ``(manifest path, made)``; ``made`` is False when the set
    was already complete. ``store``: the cache the recordings are rendered into (None: ``Cache.resolve()``)."""
    store = store or cache.Cache.resolve()
    out = cache.output_folder(out)
    with cache.file_lock(out / ".synth.lock"):
        if is_complete(cfg, out):
            return out / MANIFEST_NAME, False
        (out / DONE_NAME).unlink(missing_ok=True)
        for stale in [*out.glob(".synth*.tmp-*"), *out.glob(".synth*.old-*")]:  # a killed export's leftovers
            shutil.rmtree(stale, ignore_errors=True)
        specs = [s for s in recording_specs(cfg) if not _recording_done(cfg, s, out)]
        todo = [s for s in specs if not store.usable(recording_stage(cfg, s, store).folder)]
        for spec in specs:
            if spec not in todo:
                _export(cfg, spec, out, store)
        bar = tqdm(total=sum(frames_of(cfg, s) for s in todo), desc=f"synth {len(todo)} recordings", unit="frame",
                   disable=not progress or not todo, smoothing=0.05)
        try:
            if jobs <= 1 or len(todo) <= 1:
                for spec in todo:
                    render_recording(cfg, spec, bar.update, store)
                    _export(cfg, spec, out, store)
            else:
                _render_parallel(cfg, todo, min(jobs, len(todo)), bar, lambda spec: _export(cfg, spec, out, store),
                                 store)
        finally:
            bar.close()
        cache.write_text_atomic(out / MANIFEST_NAME, manifest_text(cfg))
        cache.write_text_atomic(out / DONE_NAME, json.dumps(_set_record(cfg), indent=1, sort_keys=True) + "\n")
    return out / MANIFEST_NAME, True


def _worker(cfg: SynthConfig, spec: RecordingSpec, store: cache.Cache, queue) -> RecordingSpec:
    cv2.setNumThreads(1)  # one process per core already
    render_recording(cfg, spec, lambda n=1: queue.put(n), store)
    return spec


def _render_parallel(cfg: SynthConfig, todo: list, jobs: int, bar, on_done, store: cache.Cache) -> None:
    """Render ``todo`` in ``jobs`` spawned processes into ``store``; ``on_done(spec)`` here as each finishes."""
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager, ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
        q = manager.Queue()
        pending = {pool.submit(_worker, cfg, spec, store, q) for spec in todo}
        try:
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                for fut in done:
                    on_done(fut.result())  # re-raises a worker's error
                try:
                    while True:
                        bar.update(q.get_nowait())
                except queue_mod.Empty:
                    pass
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise
