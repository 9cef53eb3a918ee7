"""Video I/O with PyAV: probing, threaded frame decoding past damaged packets, and H.264 / lossless encoding.

Frames are ``(H, W, 3) uint8`` RGB arrays throughout the pipeline.

Damaged files (``decode_indexed``): each packet is decoded on its own, and a packet the demuxer or decoder
rejects (``av.error.InvalidDataError`` and the other FFmpeg errors) is counted and skipped, as players do.
Every decoded frame is numbered by its timestamp, ``round((pts - start_time) * time_base * average_rate)``,
so a lost frame leaves a gap in the numbers instead of shifting every later frame onto the wrong index.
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


MAX_DEMUX_RETRIES = 64  # consecutive demuxer errors after which the rest of the file counts as lost


@dataclass
class DecodeTally:
    """What one pass of ``decode_indexed`` met: ``rejected`` packets (demuxer or decoder errors), the
    ``last`` source index decoded (-1: none) and its ``last_pts``, ``stopped``: the pass ended at ``stop``
    (not at the end of the file)."""

    rejected: int = 0
    last: int = -1
    last_pts: int | None = None
    stopped: bool = False


class _Restart(Exception):
    """A frame-threaded decoder met damage: decode on single-threaded from the last frame delivered."""


def _packets(c, s, tally: DecodeTally) -> Iterator:
    """The stream's packets; a demuxer error is counted and reading resumes after it (up to
    ``MAX_DEMUX_RETRIES`` in a row), then the decoder is drained."""
    retries = 0
    while retries <= MAX_DEMUX_RETRIES:
        try:
            for packet in c.demux(s):
                retries = 0
                yield packet
            return  # the end of the file (demux's last packet flushes the decoder)
        except av.error.FFmpegError:
            tally.rejected += 1
            retries += 1
    yield None  # gave up: drain the decoder


def decode_indexed(path: str | Path, threads: int = 0, start: int = 0, stop: int | None = None,
                   tally: DecodeTally | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """``(source index, RGB frame)`` for the decodable frames with index in ``[start, stop)``, in order,
    streaming (one frame in memory at a time), past damaged packets (module doc); ``tally`` is filled in.

    ``threads=0`` lets FFmpeg pick (``thread_type="AUTO"``: frame threading); use 1 inside DataLoader
    workers. Frame threading drops the frames in flight when a packet fails, so at the first damage the
    file is reopened and decoded on single-threaded from the keyframe before the last frame delivered:
    every decoder setting then delivers the frames a packet-by-packet single-threaded decode does. Only
    opening the file can raise (``av.error.FFmpegError``); damage inside it never does.
    """
    tally = DecodeTally() if tally is None else tally
    try:
        yield from _decode_pass(path, threads, start, stop, tally, restart=threads != 1)
    except _Restart:
        yield from _decode_pass(path, 1, start, stop, tally, restart=False)


def _decode_pass(path, threads: int, start: int, stop: int | None, tally: DecodeTally, restart: bool
                 ) -> Iterator[tuple[int, np.ndarray]]:
    """One opening of the file for ``decode_indexed``; ``restart``: raise ``_Restart`` at the first damage."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        s.thread_count = threads
        origin = s.start_time or 0
        step = s.time_base * (s.average_rate or s.guessed_rate or 25) if s.time_base else None
        if tally.last_pts is not None:
            try:
                c.seek(tally.last_pts, backward=True, stream=s)
            except av.error.FFmpegError:
                pass  # not seekable: decode from the start (frames up to ``last`` are skipped)
        for packet in _packets(c, s, tally):
            try:
                frames = s.decode(packet)
            except av.error.FFmpegError:
                if restart:
                    raise _Restart from None
                tally.rejected += 1
                continue
            for frame in frames:
                i = tally.last + 1 if frame.pts is None or step is None else round((frame.pts - origin) * step)
                if i <= tally.last:  # a repeated or out-of-order timestamp: the first frame keeps the index
                    continue
                tally.last, tally.last_pts = i, frame.pts
                if stop is not None and i >= stop:
                    tally.stopped = True
                    return
                if i >= start:
                    yield i, frame.to_ndarray(format="rgb24")


def iter_frames(path: str | Path, threads: int = 0, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
    """Decode frames ``[start, stop)`` (source indices) as RGB arrays, streaming, past damaged packets
    (``decode_indexed``; a lost frame is simply absent). ``threads=0`` lets FFmpeg pick."""
    path = Path(path)
    probe(path)
    try:
        for _, frame in decode_indexed(path, threads, start, stop):
            yield frame
    except av.error.FFmpegError as e:
        raise SiamdepthError(f"decoding failed ({e.strerror or type(e).__name__})", path) from None


def _flag_value(name: str) -> int:
    """A container flag's value: PyAV 14+ spells the members in lower case, earlier releases in upper case."""
    flags = av.container.Flags
    member = getattr(flags, name.lower(), None) or getattr(flags, name.upper())
    return int(getattr(member, "value", member))


_BITEXACT = _flag_value("bitexact")


#: frames of at least this many pixels are "large" for ``VideoWriter(large_threads=...)``: from 1280x512 (a 640x512
#: view beside its map), libx264 with 2 frame threads encodes 2560x1024 frames in 26 ms instead of 39
LARGE_FRAME_PX = 1280 * 512


class VideoWriter:
    """Encode RGB frames to a file. ``lossless=True`` uses FFV1 (for ``.mkv``), else H.264 (libx264).

    H.264 needs even sizes; frames are padded by one replicated row/column where needed.
    ``close()`` flushes the encoder so that every frame written lands in the file.
    """

    def __init__(self, path: str | Path, fps: float, lossless: bool = False, crf: int = 18,
                 preset: str = "veryfast", threads: int = 0, large_threads: int | None = None):
        self.path = Path(path)
        # threads=0: FFmpeg picks (output then depends on the CPU count); a fixed count such as 1
        # makes libx264's output byte-identical across machines. ``large_threads``: the count instead for frames
        # of at least ``LARGE_FRAME_PX`` pixels (a fixed count keeps the bytes the same on every machine).
        self.threads, self.large_threads = threads, large_threads
        self.fps = Fraction(fps).limit_denominator(1001)
        self.lossless, self.crf, self.preset = lossless, crf, preset
        self._c = av.open(str(self.path), mode="w")
        # bitexact: the muxer writes no version string of its own (``Lavf62.12.103``), so a PyAV release with
        # the same encoder leaves the file byte for byte as it was (and every cache key hashed from it); the
        # H.264 stream still names its x264 build, which a release bundling another x264 changes anyway
        self._c.flags = int(self._c.flags) | _BITEXACT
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
        threads = self.large_threads if self.large_threads is not None and w * h >= LARGE_FRAME_PX else self.threads
        if threads:
            s.thread_count = threads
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
