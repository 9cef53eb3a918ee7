"""``siamdepth export-ply OUT_DIR --frames 0,150,299``: coloured point clouds (binary PLY, mm) of frames of an infer
output written with ``--save-raw``.

For each frame: its left map from ``disparity_raw/`` (network pixels) upsampled to the output's size as infer's
maps are (``infer_stream.upsample_disparity``), the rectified left view at that size decoded again from the input
``summary.json`` names (the same decode -> rectify -> resize as infer's), the points of the rectified left camera
(``pipeline.points.to_points`` with the calibration's ``Q``), leaving out the pixels the left-right check rejects
(``models.occlusion.lr_check`` of the two raw maps, at the network size: occluded or unreliable). Writes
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
    """``({source frame: (h, w, 3) uint8 rectified left view at ``size``}, rectification)``, decoded again from the
    input the summary names."""
    inp = summary["input"]
    if inp.get("calibration") is None:
        raise SiamdepthError("point clouds need the calibration (focal length and baseline): this output was made "
                             "from a --rectified input without one")
    fr = tuple(inp["frame_range"]) if inp.get("frame_range") else None
    source = stereo_io.open_source(Path(inp["video"]), inp["layout"], right=inp.get("right"), frame_range=fr)
    try:
        rect = stereo_io.load_rectification(Path(inp["calibration"]), source.view_size, layout=inp["layout"])
        want, views = set(frames), {}
        net = tuple(summary["network_size"])
        for pairs, numbers, left in infer_stream.sized_batches(source, rect, net, 8, size):
            for b, n in zip(pairs[:, 0] if left is None else left, numbers, strict=True):
                if int(n) in want:
                    views[int(n)] = np.array(b)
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
    size = tuple(summary.get("output_size", summary["network_size"]))
    views, rect = left_views(summary, frames, size)
    folder = out_dir / POINTS_DIR
    folder.mkdir(exist_ok=True)
    written = []
    for f in sorted(set(frames)):
        if f not in views:
            raise SiamdepthError(f"frame {f} could not be decoded again from {summary['input']['video']}", out_dir)
        d_l, d_r = (torch.from_numpy(m) for m in maps[f])
        ok, _ = lr_check(d_l, d_r)
        d_out = infer_stream.upsample_disparity(d_l[None, None], size)[0, 0].numpy()
        ok_out = torch.nn.functional.interpolate(ok[None, None].float(), size=size[::-1], mode="nearest")[0, 0] > 0.5
        xyz, rgb = points.to_points(d_out, views[f], rect, valid=ok_out.numpy())
        written.append(points.write_ply(folder / f"{f:06d}.ply", xyz, rgb))
        log(f"{written[-1]}: {len(xyz)} points (of {d_out.size}; the rest failed the left-right check)")
    return written


__all__ = ["export_ply", "raw_maps", "left_views", "POINTS_DIR"]
