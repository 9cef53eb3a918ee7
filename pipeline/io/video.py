"""Video I/O with PyAV: probing, threaded frame decoding, and H.264 / lossless encoding.

Frames are ``(H, W, 3) uint8`` RGB arrays throughout the pipeline.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from pipeline.errors import SiamdepthError


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    width: int
    height: int
    fps: float
    frames: int  # from the container; may be 0 when unknown


def probe(path: str | Path) -> VideoInfo:
    """Open a video and read its size, frame rate and frame count. Bad files raise ``SiamdepthError``."""
    path = Path(path)
    if not path.exists():
        raise SiamdepthError("file not found", path)
    if path.is_dir():
        raise SiamdepthError("is a folder, expected a video file", path)
    if path.stat().st_size == 0:
        raise SiamdepthError("file is empty", path)
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise SiamdepthError("has no video stream (not a video, or truncated before its index was written)",
                                     path)
            s = c.streams.video[0]
            fps = float(s.average_rate or s.guessed_rate or 25)
            return VideoInfo(path, s.codec_context.width, s.codec_context.height, fps, int(s.frames or 0))
    except av.error.FFmpegError as e:
        raise SiamdepthError(f"not a readable video ({e.strerror or type(e).__name__})", path) from None


def iter_frames(path: str | Path, threads: int = 0, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
    """Decode frames ``[start, stop)`` as RGB arrays, streaming (one frame in memory at a time).

    ``threads=0`` lets FFmpeg pick (``thread_type="AUTO"``); use 1 inside DataLoader workers.
    A stream that fails mid-way raises ``SiamdepthError`` naming the file and the frame.
    """
    path = Path(path)
    probe(path)
    i = 0
    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            s.thread_type = "AUTO"
            s.thread_count = threads
            for frame in c.decode(s):
                if stop is not None and i >= stop:
                    break
                if i >= start:
                    yield frame.to_ndarray(format="rgb24")
                i += 1
    except av.error.FFmpegError as e:
        raise SiamdepthError(f"decoding failed at frame {i} ({e.strerror or type(e).__name__})", path) from None


class VideoWriter:
    """Encode RGB frames to a file. ``lossless=True`` uses FFV1 (for ``.mkv``), else H.264 (libx264).

    H.264 needs even sizes; frames are padded by one replicated row/column where needed.
    ``close()`` flushes the encoder so that every frame written lands in the file.
    """

    def __init__(self, path: str | Path, fps: float, lossless: bool = False, crf: int = 18,
                 preset: str = "veryfast", threads: int = 0):
        self.path = Path(path)
        # threads=0: FFmpeg picks (output then depends on the CPU count); a fixed count such as 1
        # makes libx264's output byte-identical across machines.
        self.threads = threads
        self.fps = Fraction(fps).limit_denominator(1001)
        self.lossless, self.crf, self.preset = lossless, crf, preset
        self._c = av.open(str(self.path), mode="w")
        self._s = None
        self.frames = 0

    def _open_stream(self, w: int, h: int) -> None:
        if self.lossless:
            s = self._c.add_stream("ffv1", rate=self.fps)
            s.pix_fmt = "bgr0"
        else:
            s = self._c.add_stream("libx264", rate=self.fps)
            s.pix_fmt = "yuv420p"
            s.options = {"crf": str(self.crf), "preset": self.preset}
        s.width, s.height = w, h
        s.thread_type = "AUTO"
        if self.threads:
            s.thread_count = self.threads
        self._s = s

    def write(self, frame: np.ndarray) -> None:
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"expected (H, W, 3) uint8 frame, got {frame.shape} {frame.dtype}")
        if not self.lossless and (frame.shape[0] % 2 or frame.shape[1] % 2):
            frame = np.pad(frame, ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0)), mode="edge")
        if self._s is None:
            self._open_stream(frame.shape[1], frame.shape[0])
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        for packet in self._s.encode(vf):
            self._c.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._c is None:
            return
        if self._s is not None:
            for packet in self._s.encode(None):  # flush delayed frames
                self._c.mux(packet)
        self._c.close()
        self._c = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
