"""Reading a finished ingest entry (``<cache root>/ingest/<key>/``, written by ``pipeline.stages.ingest``): its
manifest, its frames and the source frame number of each row. Here, below the stages, so that the readers of
ingested data (``pipeline.io.shards``, the stages) need not import the stage that writes it."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import SiamdepthError
from pipeline.io import cache

#: only for a damaged recording: int64 (F,) source frame number of each row of ``frames.npy``
FRAME_INDEX = "frame_index.npy"


def read_ingest(folder: str | Path) -> dict:
    """The manifest of a done ingest folder (raises ``SiamdepthError`` when it is not done)."""
    folder = Path(folder)
    if not cache.usable(folder):
        raise SiamdepthError("not a finished, undamaged ingest folder; run the stage that reads it again (it "
                             "ingests the recording again)", folder)
    return cache.read_manifest(folder)


def frame_numbers(folder: str | Path) -> np.ndarray:
    """int64 (F,): the source frame number of each row of ``frames.npy`` (module doc)."""
    folder = Path(folder)
    if (folder / FRAME_INDEX).exists():
        return np.load(folder / FRAME_INDEX)
    m = read_ingest(folder)
    return np.arange(m["frame_start"], m["frame_start"] + m["frames"], dtype=np.int64)


def open_frames(folder: str | Path) -> np.ndarray:
    """``frames.npy`` of an ingest folder, memory-mapped read-only: uint8 (F, 2, H, W, 3)."""
    return np.load(Path(folder) / "frames.npy", mmap_mode="r")


__all__ = ["FRAME_INDEX", "read_ingest", "frame_numbers", "open_frames"]
