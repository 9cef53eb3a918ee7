"""Point clouds from disparity: the rectified camera's 3-D points in mm, and binary PLY files of them.

Geometry (``pipeline.io.calib.Rectification``): in the rectified left camera a pixel ``(x, y)`` of the INPUT
resolution with disparity ``d`` (input pixels) is the point ``Z = f B / d``, ``X = (x - cx) Z / f``,
``Y = (y - cy) Z / f`` (OpenCV's ``Q`` matrix: ``cv2.reprojectImageTo3D``). A map at a smaller network size is
read at the input pixel of each network pixel's centre (``x_in = (x + 0.5) s_x - 0.5``, ``s_x = W_in / w``, and
``y_in`` likewise with ``s_y = H_in / h``) with its disparity in input pixels (``d s_x``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

#: disparities below this (input pixels) are left out: points at (nearly) infinite depth
MIN_DISPARITY = 0.1


def to_points(disparity: np.ndarray, image: np.ndarray, rectification, *, input_width: int | None = None,
              valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The 3-D points of a left disparity map and their colours.

    Args:
        disparity: (h, w) float, left disparity in pixels of ITS OWN resolution (network pixels).
        image: (h, w, 3) uint8 RGB of the same size (the rectified left view at that size).
        rectification: a ``Rectification`` of the INPUT resolution (its ``Q`` and width), or its (4, 4) ``Q``.
        input_width: the rectified input width (default: the rectification's, else ``w``: a map at the input
            resolution); the height scale is the rectification's ``H_in / h`` (a bare ``Q``: the width's).
        valid: (h, w) bool, the pixels to keep (e.g. confident ones); disparities <= ``MIN_DISPARITY`` are dropped.
    Returns:
        ``xyz`` (N, 3) float32 in mm in the rectified left camera, ``rgb`` (N, 3) uint8.
    """
    d = np.asarray(disparity, np.float64)
    if d.ndim != 2 or image.shape[:2] != d.shape or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"disparity (h, w) and image (h, w, 3) of one size expected, got {d.shape}, {image.shape}")
    h, w = d.shape
    Q = getattr(rectification, "Q", rectification)
    if input_width is None and hasattr(rectification, "image_size"):
        input_width = rectification.image_size[0]
    s = (input_width or w) / w
    s_y = rectification.image_size[1] / h if hasattr(rectification, "image_size") else s
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    xin, yin, din = (xs + 0.5) * s - 0.5, (ys + 0.5) * s_y - 0.5, d * s
    hom = np.stack([xin, yin, din, np.ones_like(din)], -1) @ np.asarray(Q, np.float64).T  # (h, w, 4)
    keep = np.isfinite(din) & (din > MIN_DISPARITY)
    if valid is not None:
        keep &= np.asarray(valid, bool)
    xyz = hom[..., :3][keep] / hom[..., 3:][keep]
    return xyz.astype(np.float32), np.asarray(image, np.uint8)[keep]


def write_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    """A binary little-endian PLY of coloured points (x, y, z float32 in mm; red, green, blue uint8), the form
    MeshLab, Open3D and CloudCompare read. Written beside ``path`` and renamed into place."""
    path = Path(path)
    xyz, rgb = np.asarray(xyz, np.float32), np.asarray(rgb, np.uint8)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or rgb.shape != xyz.shape:
        raise ValueError(f"xyz and rgb must be (N, 3), got {xyz.shape}, {rgb.shape}")
    rows = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rows["x"], rows["y"], rows["z"] = xyz.T
    rows["r"], rows["g"], rows["b"] = rgb.T
    header = ("ply\nformat binary_little_endian 1.0\ncomment siamdepth: rectified left camera, mm\n"
              f"element vertex {len(xyz)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(rows.tobytes())
    tmp.replace(path)
    return path


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(xyz, rgb)`` of a PLY ``write_ply`` wrote (its exact layout only)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int(next(ln.split()[2] for ln in data[:end].decode("ascii").splitlines() if ln.startswith("element vertex")))
    rows = np.frombuffer(data[end:], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"),
                                            ("b", "u1")], count=n)
    return np.stack([rows["x"], rows["y"], rows["z"]], 1), np.stack([rows["r"], rows["g"], rows["b"]], 1)


__all__ = ["MIN_DISPARITY", "to_points", "write_ply", "read_ply"]
