"""Reading a dataset folder (``pipeline.stages.sample``): training pairs and the held-out test recordings.

* ``PairDataset(dataset_dir, split="train" | "val")``: a map-style ``torch.utils.data.Dataset`` with
  random access over the memory-mapped shards. Items are ``(left, right)`` uint8 tensors ``(3, H, W)``.
  The memmaps are opened lazily in the process that reads them (and reopened after a fork), and are
  not pickled, so the dataset works with ``DataLoader(num_workers > 0)`` under fork or spawn.
* ``load_test_frames(dataset_dir, max_frames=None, stride=1) -> (left, right)`` uint8 ``(N, 3, H, W)``:
  the test recordings' frames, in manifest then frame order (frames ``0, stride, 2*stride, ...`` of each
  recording, then cut at ``max_frames`` in total).
* ``load_test_gt(...) -> TestGroundTruth | None``: their ground truth on the same frames, when every
  test recording has some (``disp_left``, ``disp_right`` float32 ``(N, H, W)`` in output pixels, NaN =
  invalid; ``occ_left``, ``occ_right`` bool).
* ``test_recordings(dataset_dir)``: the test recordings' entries with their ``rectification`` (the
  output-size camera: ``depth_mm = focal_px * baseline_mm / disparity``).
* ``latest_dataset(store)``: the dataset the last ``siamdepth dataset`` returned (for ``train``'s default).
"""
from __future__ import annotations

import bisect
import csv
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from pipeline.errors import SiamdepthError
from pipeline.io import cache
from pipeline.io.ingest_entry import frame_numbers

SPLITS = ("train", "val")


def read_dataset(dataset_dir: str | Path) -> dict:
    """The manifest of a done dataset folder (``SiamdepthError`` if it is not one)."""
    d = Path(dataset_dir)
    if not cache.usable(d):
        raise SiamdepthError("not a finished, undamaged dataset folder; run `siamdepth dataset` (it builds one "
                             "again)", d)
    m = cache.read_manifest(d)
    if m.get("stage") != "dataset":
        raise SiamdepthError(f"manifest.json is from stage '{m.get('stage')}', not a dataset", d)
    return m


def latest_dataset(store: cache.Cache) -> Path | None:
    """The dataset folder the last ``siamdepth dataset`` returned, built or reused (the stage's ``latest``
    pointer, ``<cache root>/dataset/latest.json``); ``None`` if there is none or it is gone."""
    return store.read_latest("dataset")


def _npy_rows(path: Path) -> int:
    """Leading dimension of a .npy file, from its header only."""
    with open(path, "rb") as fh:
        version = np.lib.format.read_magic(fh)
        shape, _, _ = (np.lib.format.read_array_header_1_0(fh) if version == (1, 0)
                       else np.lib.format.read_array_header_2_0(fh))
    return int(shape[0])


def _to_chw(im: np.ndarray) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, H, W) uint8 tensor (a copy: memmaps stay read-only)."""
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(im, -1, -3)))


class PairDataset(Dataset):
    """Training (``split="train"``) or validation (``"val"``) pairs of a dataset folder.

    ``dataset[i] -> (left, right)``: uint8 tensors ``(3, H, W)``. ``len(dataset)`` pairs.
    """

    def __init__(self, dataset_dir: str | Path, split: str = "train"):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        self.dir = Path(dataset_dir)
        m = read_dataset(self.dir)
        self.split = split
        self.size = tuple(m["size"])
        names = m["shards"] if split == "train" else [m["val_shard"]]
        self.files = [self.dir / n for n in names]
        for f in self.files:
            if not f.is_file():
                raise SiamdepthError("shard file missing from the dataset folder", f)
        counts = [_npy_rows(f) for f in self.files]
        self._starts = list(np.cumsum([0] + counts[:-1]).tolist())
        self._len = int(sum(counts))
        self._arrays: list[np.ndarray] | None = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return self._len

    def _open(self) -> list[np.ndarray]:
        if self._arrays is None or self._pid != os.getpid():
            self._arrays = [np.load(f, mmap_mode="r") for f in self.files]
            self._pid = os.getpid()
        return self._arrays

    def pair(self, i: int) -> np.ndarray:
        """Pair ``i`` as the stored ``(2, H, W, 3)`` uint8 array (read-only memmap view)."""
        if i < 0:
            i += self._len
        if not 0 <= i < self._len:
            raise IndexError(f"index {i} out of range for {self._len} pairs")
        s = bisect.bisect_right(self._starts, i) - 1
        return self._open()[s][i - self._starts[s]]

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        p = _to_chw(self.pair(int(i)))
        return p[0], p[1]

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_arrays"], state["_pid"] = None, None  # reopened in the worker
        return state


def _ingest_dir(entry: dict, dataset_dir: Path) -> Path:
    d = Path(entry["ingest_dir"])
    if not cache.usable(d):  # the cache was moved: ingest folders sit beside the dataset folders
        alt = dataset_dir.resolve().parent.parent / "ingest" / entry["ingest_key"]
        if cache.usable(alt):
            return alt
        raise SiamdepthError(f"ingest folder of test recording '{entry['id']}' is missing or damaged; run "
                             "`siamdepth dataset` again to rebuild it", d)
    return d


def test_recordings(dataset_dir: str | Path) -> list[dict]:
    """Test recordings' manifest entries (``id``, ``ingest_dir``, ``frames``, ``has_gt``, ...) with
    ``rectification``: the output-size camera read from ``rectification.json``."""
    d = Path(dataset_dir)
    out = []
    for e in read_dataset(d)["test_recordings"]:
        e = dict(e)
        e["ingest_dir"] = str(_ingest_dir(e, d))
        e["rectification"] = json.loads((Path(e["ingest_dir"]) / "rectification.json").read_text())
        out.append(e)
    return out


test_recordings.__test__ = False  # not a pytest test


def _frame_indices(recs: list[dict], max_frames: int | None, stride: int) -> list[np.ndarray]:
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if max_frames is not None and max_frames < 0:
        raise ValueError(f"max_frames must be >= 0, got {max_frames}")
    left = max_frames
    out = []
    for e in recs:
        idx = np.arange(0, e["frames"], stride)
        if left is not None:
            idx = idx[:left]
            left -= len(idx)
        out.append(idx)
    return out


def load_test_frames(dataset_dir: str | Path, max_frames: int | None = None,
                     stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """The held-out test recordings' rectified, resized frames: ``(left, right)`` uint8 ``(N, 3, H, W)``
    (``N = 0`` when the dataset has no test recording)."""
    d = Path(dataset_dir)
    m = read_dataset(d)
    recs = test_recordings(d)  # none (no split = "test" in the manifest): empty tensors
    w, h = m["size"]
    parts = []
    for e, idx in zip(recs, _frame_indices(recs, max_frames, stride), strict=True):
        if len(idx):
            parts.append(np.load(Path(e["ingest_dir"]) / "frames.npy", mmap_mode="r")[idx])
    arr = np.concatenate(parts) if parts else np.zeros((0, 2, h, w, 3), np.uint8)
    t = _to_chw(arr)
    return t[:, 0], t[:, 1]


@dataclass
class TestGroundTruth:
    """GT of the test frames: ``disp_left``, ``disp_right`` float32 ``(N, H, W)`` (output-size pixels,
    NaN = invalid), ``occ_left``, ``occ_right`` bool ``(N, H, W)``."""

    __test__ = False  # not a pytest test class

    disp_left: torch.Tensor
    disp_right: torch.Tensor
    occ_left: torch.Tensor
    occ_right: torch.Tensor


def load_test_gt(dataset_dir: str | Path, max_frames: int | None = None,
                 stride: int = 1) -> TestGroundTruth | None:
    """Ground truth for exactly the frames ``load_test_frames`` returns with the same arguments; ``None``
    when no test recording has ground truth (``SiamdepthError`` when only some have)."""
    d = Path(dataset_dir)
    recs = test_recordings(d)
    has = [e["has_gt"] for e in recs]
    if not recs or not any(has):
        return None
    if not all(has):
        missing = [e["id"] for e in recs if not e["has_gt"]]
        raise SiamdepthError(f"test recordings {missing} have no ground truth but others do", d)
    keys = ("left", "right", "occ_left", "occ_right")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for e, idx in zip(recs, _frame_indices(recs, max_frames, stride), strict=True):
        with np.load(Path(e["ingest_dir"]) / "gt.npz") as z:
            for k in keys:
                parts[k].append(z[k][idx])
    cat = {k: torch.from_numpy(np.ascontiguousarray(np.concatenate(v))) for k, v in parts.items()}
    return TestGroundTruth(cat["left"], cat["right"], cat["occ_left"], cat["occ_right"])


def load_val_gt(dataset_dir: str | Path, rows: np.ndarray) -> torch.Tensor | None:
    """Left ground truth of the val pairs ``rows`` (rows of ``val.npy``): float32 ``(N, H, W)`` output-size
    pixels, NaN = invalid; ``None`` unless the pairs come from validation recordings that all have ground truth
    (``val_source = "recordings"``). Each pair is found through ``index.csv`` (recording, source frame number)."""
    d = Path(dataset_dir)
    m = read_dataset(d)
    recs = {e["id"]: e for e in m.get("val_recordings", [])}
    if m.get("val_source") != "recordings" or not recs or not all(e["has_gt"] for e in recs.values()):
        return None
    with open(d / m.get("index", "index.csv"), newline="") as f:
        where = [(r["recording"], int(r["frame"])) for r in csv.DictReader(f) if r["split"] == "val"]
    out, gts, numbers = [], {}, {}
    for i in np.asarray(rows, np.int64):
        rec, frame = where[int(i)]
        if rec not in gts:
            folder = _ingest_dir(recs[rec], d)
            with np.load(folder / "gt.npz") as z:
                gts[rec] = z["left"]
            numbers[rec] = frame_numbers(folder)
        row = int(np.searchsorted(numbers[rec], frame))
        out.append(np.asarray(gts[rec][row], np.float32))
    return torch.from_numpy(np.stack(out)) if out else None
