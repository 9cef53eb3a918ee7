"""Proxy labels (Tonioni et al., "Unsupervised Adaptation for Deep Stereo", ICCV 2017): a classical matcher's
confident disparities of stored stereo pairs, computed once into a run's work folder, for training and
adaptation (``models.losses.proxy_loss``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import baselines

#: where proxy labels come from: "none", or a classical matcher of ``pipeline.baselines`` (always available)
PROXIES = ("none", "SGBM")
#: the proxy labels of a run in progress and the rows they are of, in its work folder (removed when the run is done)
PROXY_FILE, PROXY_ROWS_FILE = "proxy.npy", "proxy_rows.npy"


class StoredPairs:
    """A pair dataset (``pair(i) -> (2, H, W, 3)`` uint8, ``size`` (W, H), ``len``) as the frame array
    ``proxy_labels`` reads: ``shape`` (N, 2, H, W, 3) and ``[i]`` / ``[i, view]``."""

    def __init__(self, dataset):
        w, h = dataset.size
        self.dataset, self.shape = dataset, (len(dataset), 2, h, w, 3)

    def __getitem__(self, i) -> np.ndarray:
        i, *rest = i if isinstance(i, tuple) else (i,)
        return self.dataset.pair(int(i))[tuple(rest)]


def proxy_labels(frames: np.ndarray, rows: np.ndarray, matcher_name: str, folder: Path, *, progress: bool = True,
                 desc: str = "proxy labels") -> tuple[np.ndarray, np.ndarray]:
    """The classical matcher ``matcher_name``'s confident disparities (``Matcher.confident``: matched, left-right
    checked, not filled) of the rows ``rows`` of ``frames`` (F, 2, H, W, 3) uint8 (an array, or ``StoredPairs``): ``(sorted unique
    rows (N,) int64, labels (N, 2, H, W) float16 px)``, channel 0 the left view's, 1 the right view's, NaN where
    the matcher gave no label; the labels memory-mapped from ``folder / PROXY_FILE``. The rows are written
    first, the labels to a temporary file renamed last, so existing files of the same rows are complete and are
    reused (a resumed run); others are replaced."""
    rows = np.unique(np.asarray(rows, np.int64))
    _, _, h, w, _ = frames.shape
    lab_path, rows_path = folder / PROXY_FILE, folder / PROXY_ROWS_FILE
    if lab_path.is_file() and rows_path.is_file():
        labels = np.load(lab_path, mmap_mode="r")
        if np.array_equal(np.load(rows_path), rows) and labels.shape == (len(rows), 2, h, w):
            return rows, labels
        del labels
    lab_path.unlink(missing_ok=True)
    np.save(rows_path, rows)
    matcher = baselines.make_matcher(matcher_name, (w, h))
    tmp = lab_path.with_name(lab_path.name + ".tmp")
    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float16, shape=(len(rows), 2, h, w))
    for i, r in enumerate(tqdm(rows, desc=desc, unit="frame", disable=not progress, leave=False)):
        d_l, v_l, d_r, v_r = matcher.confident(np.asarray(frames[r, 0]), np.asarray(frames[r, 1]))
        out[i, 0] = np.where(v_l, d_l, np.nan)
        out[i, 1] = np.where(v_r, d_r, np.nan)
    out.flush()
    del out
    tmp.replace(lab_path)
    return rows, np.load(lab_path, mmap_mode="r")


__all__ = ["PROXIES", "PROXY_FILE", "PROXY_ROWS_FILE", "StoredPairs", "proxy_labels"]
