"""Checkerboard corners and the choice of calibration views (pure functions on arrays, no file I/O).

Conventions: a ``Board`` counts INNER corners (a board of 10 x 7 squares has 9 x 6 inner corners). Its object
points lie on the plane z = 0, corner ``(i, j)`` at ``(i * square_mm, j * square_mm, 0)``, in OpenCV's order
(``i`` fastest). Detected corners are ``(N, 2) float32`` pixel positions in that order, ``N = cols * rows``.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
SB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY
BLUR_RATIO = 1.5  # a pair is blurred when its edge width exceeds BLUR_RATIO x the median of the recording ...
BLUR_FLOOR_PX = 2.5  # ... and this many pixels (a sharp printed board measures about 1.7 px)
DUPLICATE_FRACTION = 0.02  # poses closer than this fraction of the image diagonal are near-duplicates


@dataclass(frozen=True)
class Board:
    """A checkerboard: ``cols x rows`` inner corners, squares of ``square_mm``."""

    cols: int
    rows: int
    square_mm: float

    def __post_init__(self):
        if self.cols < 3 or self.rows < 3:
            raise ValueError(f"a board needs at least 3x3 inner corners, got {self.cols}x{self.rows}")
        if not self.square_mm > 0:
            raise ValueError(f"square size must be positive, got {self.square_mm} mm")

    @property
    def pattern(self) -> tuple[int, int]:
        return self.cols, self.rows

    def object_points(self) -> np.ndarray:
        """``(N, 3) float32`` corner positions in mm on the board plane."""
        grid = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2)
        return np.column_stack([grid * self.square_mm, np.zeros(len(grid))]).astype(np.float32)


def detect(gray: np.ndarray, board: Board) -> np.ndarray | None:
    """Inner corners of ``board`` in ``gray: (H, W) uint8``, or None when the whole board is not found.

    ``findChessboardCorners`` (with a fast rejection of frames without a board) refined by ``cornerSubPix``
    over a window of about 0.4 of the corner spacing; ``findChessboardCornersSB`` when that finds nothing.
    """
    ok, c = cv2.findChessboardCorners(gray, board.pattern, flags=CLASSIC_FLAGS)
    if ok:
        c = c.reshape(-1, 2)
        grid = c.reshape(board.rows, board.cols, 2)
        spacing = min(np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
                      np.linalg.norm(np.diff(grid, axis=0), axis=2).min())
        win = int(np.clip(0.4 * spacing, 2, 11))
        c = cv2.cornerSubPix(gray, c.reshape(-1, 1, 2).astype(np.float32), (win, win), (-1, -1), SUBPIX_CRITERIA)
        return c.reshape(-1, 2).astype(np.float32)
    ok, c = cv2.findChessboardCornersSB(gray, board.pattern, flags=SB_FLAGS)
    return c.reshape(-1, 2).astype(np.float32) if ok else None


def edge_width(gray: np.ndarray, board: Board, corners: np.ndarray) -> float:
    """Mean width in pixels of the board's black-white edges (``cv2.estimateChessboardSharpness``): about
    1.7 for a sharp board, growing with defocus and motion blur."""
    return float(cv2.estimateChessboardSharpness(gray, board.pattern, corners.reshape(-1, 1, 2))[0][0])


def _orderings(board: Board) -> list[np.ndarray]:
    """Index permutations that relabel a detected grid as the same physical board: identity and 180 degrees,
    plus 90 and 270 degrees for a square board (the detector may start from any of those corners)."""
    idx = np.arange(board.cols * board.rows).reshape(board.rows, board.cols)
    out = [idx.ravel(), idx[::-1, ::-1].ravel()]
    if board.cols == board.rows:
        out += [np.rot90(idx, 1).ravel(), np.rot90(idx, 3).ravel()]
    return out


def align_order(ref: np.ndarray, corners: np.ndarray, board: Board) -> np.ndarray:
    """``corners`` relabelled to correspond to ``ref`` (the other view of the same board): of the orderings that
    describe the same grid, the one whose shape, relative to its centroid, is closest to ``ref``'s."""
    rel = ref - ref.mean(0)
    best = min(_orderings(board), key=lambda p: float(np.abs(corners[p] - corners.mean(0) - rel).sum()))
    return corners[best]


def pose_descriptor(corners: np.ndarray, board: Board, image_size: tuple[int, int]) -> np.ndarray:
    """``(4, 2)``: the board's outer corners in units of the image diagonal, starting from the one nearest the
    image origin, so that two detections of one pose compare equal however the detector labelled them."""
    g = corners.reshape(board.rows, board.cols, 2)
    quad = np.array([g[0, 0], g[0, -1], g[-1, -1], g[-1, 0]], np.float64)
    start = int(np.argmin(quad.sum(1)))
    return np.roll(quad, -start, axis=0) / float(np.hypot(*image_size))


def pose_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance between the outer corners of two ``pose_descriptor``s (fractions of the diagonal)."""
    return float(np.linalg.norm(a - b, axis=1).mean())


def blur_limit(widths: list[float]) -> float:
    """Edge width in pixels above which a pair counts as blurred, relative to the recording's median."""
    return max(BLUR_FLOOR_PX, BLUR_RATIO * float(np.median(widths))) if widths else BLUR_FLOOR_PX


def select_views(descriptors: list[np.ndarray], widths: list[float], cap: int, labels: list[str],
                 duplicate: float = DUPLICATE_FRACTION) -> tuple[list[int], dict[int, str]]:
    """Choose a diverse set of at most ``cap`` views. Returns (kept indices, {rejected index: why}); ``labels``
    name the views in the reasons.

    Blurred views (``blur_limit``) go first; then, sharpest first, a view within ``duplicate`` (fraction of
    the diagonal, ``pose_distance``) of an accepted one is a near-duplicate; of what remains, farthest-point
    sampling from the sharpest keeps the ``cap`` views that spread most over positions, sizes and tilts.
    """
    limit = blur_limit(widths)
    rejected: dict[int, str] = {}
    sharp = []
    for i in np.argsort(widths, kind="stable"):
        i = int(i)
        if widths[i] > limit:
            rejected[i] = f"blurred: edge width {widths[i]:.2f} px > {limit:.2f} px"
            continue
        near = [(pose_distance(descriptors[i], descriptors[j]), j) for j in sharp]
        close = min(near, default=(np.inf, -1))
        if close[0] < duplicate:
            rejected[i] = f"near-duplicate of {labels[close[1]]}"
            continue
        sharp.append(i)
    kept = sharp[:1]
    gap = {i: pose_distance(descriptors[i], descriptors[kept[0]]) for i in sharp[1:]} if kept else {}
    while gap and len(kept) < cap:
        far = max(gap, key=gap.get)
        kept.append(far)
        del gap[far]
        for i in gap:
            gap[i] = min(gap[i], pose_distance(descriptors[i], descriptors[far]))
    for i in gap:
        rejected[i] = f"over the cap of {cap} pairs (a less distinct pose)"
    return sorted(kept), rejected
