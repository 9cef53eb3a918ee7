"""``siamdepth export-ply OUT_DIR --frames 0,150,299``: coloured point clouds (binary PLY, mm) of frames of an infer
output written with ``--save-raw``.

For each frame: its left map from ``disparity_raw/`` (network pixels), the rectified left view at the network size
decoded again from the input ``summary.json`` names (the same decode -> rectify -> resize as infer's), the points
of the rectified left camera (``pipeline.points.to_points`` with the calibration's ``Q``), leaving out the pixels
the left-right check rejects (``models.occlusion.lr_check`` of the two raw maps: occluded or unreliable). Writes
``OUT_DIR/points/NNNNNN.ply`` (the source frame number).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from models.occlusion import lr_check
from pipeline import points
from pipeline.errors import SiamdepthError
from pipeline.io import infer_outputs, stereo_io
from pipeline.stages import infer_stream

POINTS_DIR = "points"  # infer_outputs.FRAME_FILE_SUFFIX knows it: a folder of ours


def raw_maps(out_dir: Path, frames: list[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """``{source frame: (disp_left, disp_right)}`` float32 network pixels of the asked frames found in the raw chunks."""
    want, found = set(frames), {}
    for chunk in infer_outputs.load_raw(out_dir):
        for i, f in enumerate(chunk["frames"]):
            if int(f) in want:
                found[int(f)] = (chunk["disp_left"][i].astype(np.float32), chunk["disp_right"][i].astype(np.float32))
    missing = sorted(want - set(found))
    if missing:
        raise SiamdepthError(f"no frame {', '.join(map(str, missing[:5]))} in this output's raw maps", out_dir)
    return found


def left_views(summary: dict, frames: list[int], size: tuple[int, int]) -> tuple[dict[int, np.ndarray], object]:
    """``({source frame: (h, w, 3) uint8 rectified left view at the network size}, rectification)``, decoded again
    from the input the summary names."""
    inp = summary["input"]
    if inp.get("calibration") is None:
        raise SiamdepthError("point clouds need the calibration (focal length and baseline): this output was made "
                             "from a --rectified input without one")
    fr = tuple(inp["frame_range"]) if inp.get("frame_range") else None
    source = stereo_io.open_source(Path(inp["video"]), inp["layout"], right=inp.get("right"), frame_range=fr)
    try:
        rect = stereo_io.load_rectification(Path(inp["calibration"]), source.view_size, layout=inp["layout"])
        want, views = set(frames), {}
        for batch, numbers in infer_stream.indexed_batches(source, rect, size, 8):
            for b, n in zip(batch, numbers, strict=True):
                if int(n) in want:
                    views[int(n)] = np.array(b[0])
            if len(views) == len(want) or (len(numbers) and int(numbers[-1]) >= max(want)):
                break
    finally:
        source.close()
    return views, rect


def export_ply(out_dir: str | Path, frames: list[int], log=print) -> list[Path]:
    """Write ``OUT_DIR/points/NNNNNN.ply`` for each source frame of ``frames``; returns the files."""
    out_dir = Path(out_dir)
    try:
        summary = json.loads((out_dir / infer_outputs.SUMMARY).read_text())
    except (OSError, ValueError):
        raise SiamdepthError("not an infer output folder (no readable summary.json)", out_dir) from None
    if not frames:
        raise SiamdepthError("no frames asked for (--frames 0,150,299)")
    maps = raw_maps(out_dir, frames)
    w, h = summary["network_size"]
    views, rect = left_views(summary, frames, (w, h))
    folder = out_dir / POINTS_DIR
    folder.mkdir(exist_ok=True)
    written = []
    for f in sorted(set(frames)):
        if f not in views:
            raise SiamdepthError(f"frame {f} could not be decoded again from {summary['input']['video']}", out_dir)
        d_l, d_r = maps[f]
        ok, _ = lr_check(torch.from_numpy(d_l), torch.from_numpy(d_r))
        xyz, rgb = points.to_points(d_l, views[f], rect, valid=ok.numpy())
        written.append(points.write_ply(folder / f"{f:06d}.ply", xyz, rgb))
        log(f"{written[-1]}: {len(xyz)} points (of {d_l.size}; the rest failed the left-right check)")
    return written


__all__ = ["export_ply", "raw_maps", "left_views", "POINTS_DIR"]
