"""``siamdepth bench ingest``: bare PyAV decode vs the ingest stage, and ingest's peak memory.

Two generated side-by-side clips (``camera_frames``: a texture under a slow camera motion, H.264,
1280x512 by default, about as many bits per pixel as real endoscope video): ``--frames`` frames and 4x as
many. Measured in one run:

* ``decode_fps``: PyAV alone (threaded decoding, ``to_ndarray("rgb24")``), frames/s;
* ``ingest_fps``: ``ingest.ingest_recording`` (decode + split + rectify + resize + write ``frames.npy``,
  with a calibration so the remap runs), frames/s, into a fresh cache folder;
* ``ratio = ingest_fps / decode_fps`` (target >= 0.7); both speeds on the longer clip, where the
  per-recording setup (probing, content hash, rectification maps: some tens of ms) is amortised. Also
  the CPU time per frame of each (all threads; ``cpu_ratio`` = decode / ingest) and the load average:
  on a machine whose cores are busy with other work the wall-clock ratio tends to the CPU ratio, on a
  free one the decode thread and the rectify/resize/write thread overlap and it is higher;
* ``peak_rss_mb_short`` / ``peak_rss_mb_long``: the peak resident memory of an ingest subprocess on the
  clip and on one 4x longer, reported by the child: ``VmHWM`` from ``/proc/self/status`` after resetting
  it once the libraries are imported (``/proc/self/clear_refs``), so that the import-time peak does not
  hide the ingest's own; ``ru_maxrss`` where that is unavailable. Target: within 10 %, i.e. memory does
  not grow with the video's length. ``imports_rss_mb`` is the resident size before the ingest.

Each speed is the best of ``ROUNDS`` alternated passes (the machine may be shared). The clips come from
``pipeline.bench.clips``.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av
import click

from pipeline.bench.clips import demo_calibration, write_clip
from pipeline.bench.procmem import peak_mb, reset_peak, vm_mb
from pipeline.io import cache
from pipeline.io.calib import write_calibration_yaml
from pipeline.io.manifest import Recording
from pipeline.stages import ingest

ROUNDS = 3  # decode / ingest passes, alternated; the best of each is reported

# ----------------------------------------------------------------------------------------------
# measurements


def decode_fps(video: Path) -> tuple[float, int, float]:
    """Bare PyAV: threaded decode + rgb24 conversion of every frame.
    Returns (frames/s, frames, CPU ms per frame over all threads)."""
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    with av.open(str(video)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        for frame in c.decode(s):
            frame.to_ndarray(format="rgb24")
            n += 1
    return n / (time.perf_counter() - t0), n, (time.process_time() - c0) * 1e3 / n


def _recording(video: Path, calib: Path):
    return Recording(id="bench", layout="side-by-side", video=video, calibration=calib)


def ingest_fps(video: Path, calib: Path, size: tuple[int, int], cache_dir: Path) -> tuple[float, int, float]:
    """``ingest_recording`` into a fresh cache folder.
    Returns (frames/s, frames, CPU ms per frame over all threads)."""

    t0, c0 = time.perf_counter(), time.process_time()
    folder = ingest.ingest_recording(_recording(video, calib), size, progress=False, store=cache.Cache(cache_dir))
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    n = ingest.read_ingest(folder)["frames"]
    return n / dt, n, dc * 1e3 / n


def peak_rss_mb(video: Path, calib: Path, size: tuple[int, int], cache_dir: Path) -> dict:
    """``{"peak_rss_mb", "imports_rss_mb"}`` of a fresh subprocess that ingests ``video`` (see the
    module doc)."""
    out = subprocess.run([sys.executable, "-m", "pipeline.bench.ingest", "--child", str(video), str(calib),
                          f"{size[0]}x{size[1]}", str(cache_dir)],
                         capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"ingest subprocess failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_bench(frames: int = 200, size: tuple[int, int] = (192, 96), clip_size: tuple[int, int] = (1280, 512),
              workdir: Path | None = None) -> dict:
    with tempfile.TemporaryDirectory(prefix="siamdepth-bench-", dir=workdir) as tmp:
        tmp = Path(tmp)
        short = write_clip(tmp / "short.mp4", frames, clip_size, motion="camera")
        long = write_clip(tmp / "long.mp4", 4 * frames, clip_size, motion="camera")
        bpp = long.stat().st_size * 8 / (4 * frames * clip_size[0] * clip_size[1])
        calib = tmp / "calib.yaml"
        write_calibration_yaml(calib, demo_calibration((clip_size[0] // 2, clip_size[1])))
        dec, ing = [], []
        for rep in range(ROUNDS):  # alternate, so that both see the same machine load
            dec.append(decode_fps(long))
            ing.append(ingest_fps(long, calib, size, tmp / f"cache-{rep}"))
            shutil.rmtree(tmp / f"cache-{rep}")
        rss_short = peak_rss_mb(short, calib, size, tmp / "cache-rss-short")
        rss_long = peak_rss_mb(long, calib, size, tmp / "cache-rss-long")
    # speeds on the long clip (per-recording setup amortised), the best pass of each
    d, i = max(x[0] for x in dec), max(x[0] for x in ing)
    dc, ic = min(x[2] for x in dec), min(x[2] for x in ing)
    return {"decode_fps": d, "ingest_fps": i, "ratio": i / d,
            "decode_cpu_ms_per_frame": dc, "ingest_cpu_ms_per_frame": ic, "cpu_ratio": dc / ic,
            "load_average": os.getloadavg()[0], "cpus": os.cpu_count(), "clip_bits_per_pixel": bpp, "peak_rss_mb_short": rss_short["peak_rss_mb"],
            "peak_rss_mb_long": rss_long["peak_rss_mb"], "imports_rss_mb": rss_short["imports_rss_mb"],
            "frames_short": frames, "frames_long": 4 * frames, "clip_size": list(clip_size), "size": list(size)}


def format_table(r: dict) -> str:
    w, h = r["clip_size"]
    rows = [
        (f"bare PyAV decode ({w}x{h} H.264, {r['frames_long']} frames, {r['clip_bits_per_pixel']:.2f} bit/px)",
         f"{r['decode_fps']:.1f} frames/s"),
        (f"ingest -> {r['size'][0]}x{r['size'][1]} (decode+split+rectify+resize+write)",
         f"{r['ingest_fps']:.1f} frames/s"),
        ("ratio ingest / decode (target >= 0.7)", f"{r['ratio']:.2f}"),
        ("CPU ms per frame, decode / ingest (all threads)",
         f"{r['decode_cpu_ms_per_frame']:.2f} / {r['ingest_cpu_ms_per_frame']:.2f}"),
        (f"machine: {r['cpus']} CPUs, load average", f"{r['load_average']:.1f}"),
        (f"peak RSS, {r['frames_short']} frames", f"{r['peak_rss_mb_short']:.1f} MiB"),
        (f"peak RSS, {r['frames_long']} frames", f"{r['peak_rss_mb_long']:.1f} MiB"),
        ("long / short (target within 10%)", f"{r['peak_rss_mb_long'] / r['peak_rss_mb_short']:.3f}"),
        ("resident before ingest (interpreter + libraries)", f"{r['imports_rss_mb']:.1f} MiB"),
    ]
    width = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{width}}  {b:>16}" for a, b in rows)


def main(frames: int = 200, size: tuple[int, int] = (192, 96), clip_size: tuple[int, int] = (1280, 512),
         json_path: Path | None = None) -> dict:

    r = run_bench(frames, size, clip_size)
    click.echo(format_table(r))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(r, indent=2) + "\n")
    return r


def _child(argv: list[str]) -> None:
    """``python -m pipeline.bench.ingest --child VIDEO CALIB WxH CACHE``: ingest, print peak RSS."""

    video, calib, size, cache_dir = argv
    w, h = (int(x) for x in size.split("x"))
    before = vm_mb("VmRSS")  # the interpreter and libraries
    hwm = reset_peak()  # so that the peak (VmHWM) covers the ingest only
    ingest.ingest_recording(_recording(Path(video), Path(calib)), (w, h), progress=False, store=cache.Cache(cache_dir))
    peak = peak_mb(hwm)
    print(json.dumps({"peak_rss_mb": peak, "imports_rss_mb": before}))


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--child":
        _child(sys.argv[2:])
    else:
        sys.exit("usage: python -m pipeline.bench.ingest --child VIDEO CALIB WxH CACHE "
                 "(use `siamdepth bench ingest`)")
