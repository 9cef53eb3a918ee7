"""Reading stereo recordings: decode, split by layout, stream ``(left, right)`` views.

``open_source(video, layout, right=None, frame_range=None, threads=0) -> StereoSource`` opens one recording;
``open_recording(rec)`` does the same from a manifest ``Recording``. Iterating a ``StereoSource`` yields raw
(unrectified) views ``(left, right)``, each ``(H, W, 3) uint8`` RGB at ``.view_size = (W, H)``. Decoding is
streamed with PyAV (``thread_type="AUTO"``; ``threads=1`` inside DataLoader workers): memory holds a few
frames whatever the length of the recording. A source can be iterated more than once (each pass decodes
again from the start of ``frame_range``).

Layouts (``manifest.LAYOUTS``):

* ``side-by-side``  left half | right half. The total width must be even: an odd width cannot be split into
  two equal views and is rejected (``SiamdepthError`` naming the file).
* ``top-bottom``    left on top (SCARED's stacked video). The total height must be even (same rule).
* ``interleaved``   even rows (0, 2, ...) left, odd rows right. The total height must be even (same rule).
* ``separate``      two video files; they must hold the same number of frames (else an error naming both).
* ``frames``        two folders of images (png/jpg/bmp/tif/ppm), sorted by file name, read with
  ``cv2.imread`` and converted to RGB; both folders must hold the same number of images, all of one size.
  Frame rate: 25 fps (image folders carry none).

Per-view sizes may be odd (a 202x75 side-by-side frame gives two 101x75 views; a 101x150 top-bottom frame
gives two 101x75 views); only the split dimension of the TOTAL frame must be even.

Bad input raises one ``SiamdepthError`` naming the file: missing, empty, a folder where a file is expected,
not a video (no decodable video stream), an unknown layout, an odd split dimension, separate files or frame
folders of different lengths or sizes, a ``frame_range`` past the end.

Damaged and truncated recordings are read past their damage (decision): every reader numbers what it
delivers with its SOURCE frame index (``StereoSource.indexed()`` yields ``(index, left, right)``; videos number
frames by timestamp, see ``pipeline.io.video``; image folders by position in the sorted list), so a frame that
cannot be decoded leaves a gap and never shifts a later frame, nor one view against the other: separate files are
paired by index and a frame lost on one side drops that pair; an unreadable image drops its pair. A file that
ends early (truncated: it stops before the frame count its container declares, ``nb_frames`` or duration x fps)
has its readable part delivered and its lost tail counted as missing (a shortfall of one frame with no decoder
error is tolerated: some containers count one frame more than they hold). After a complete pass
``StereoSource.damage`` is a ``Damage`` (``pipeline.io.damage``: the missing indices of ``frame_range``);
consumers record it and ``check_damage`` it: one warning line with the count and the ranges, or, above ``max_damaged``
(``refuse_damage``) (default
``DEFAULT_MAX_DAMAGED`` = 5 % of the frames; ``--max-damaged``), one ``SiamdepthError`` with the figure and how
to override. A recording with no decodable frame raises one ``SiamdepthError`` naming the file at the end of
the pass.
"""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import av
import cv2
import numpy as np

from pipeline.errors import SiamdepthError, SiamdepthWarning
from pipeline.io import cache
from pipeline.io import calib as calib_mod
from pipeline.io.damage import DEFAULT_MAX_DAMAGED, Damage, check_damage, refuse_damage
from pipeline.io.manifest import LAYOUTS, check_files
from pipeline.io.video import DecodeTally, decode_indexed

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")
FRAMES_FPS = 25.0
TRUNCATION_TOLERANCE = 1  # frames a container may over-count before a stream counts as truncated


# ----------------------------------------------------------------------------------------------
# pure splitting


def split_views(frame: np.ndarray, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """Split one decoded frame ``(H, W, C)`` into ``(left, right)`` views (views of the same memory).

    ``side-by-side``: ``(H, W/2)`` each; ``top-bottom`` and ``interleaved``: ``(H/2, W)`` each.
    Raises ``ValueError`` when the split dimension is odd (callers turn it into a ``SiamdepthError``).
    """
    h, w = frame.shape[:2]
    if layout == "side-by-side":
        if w % 2:
            raise ValueError(f"side-by-side frame has odd total width {w}: cannot split into two equal views")
        return frame[:, : w // 2], frame[:, w // 2:]
    if layout == "top-bottom":
        if h % 2:
            raise ValueError(f"top-bottom frame has odd total height {h}: cannot split into two equal views")
        return frame[: h // 2], frame[h // 2:]
    if layout == "interleaved":
        if h % 2:
            raise ValueError(f"interleaved frame has odd total height {h}: cannot split into two equal views")
        return frame[0::2], frame[1::2]
    raise ValueError(f"layout '{layout}' is not a single-frame layout")


def view_size_of(frame_size: tuple[int, int], layout: str) -> tuple[int, int]:
    """Per-view ``(w, h)`` of a ``frame_size = (W, H)`` frame in ``layout`` (no parity check)."""
    w, h = frame_size
    if layout == "side-by-side":
        return w // 2, h
    if layout in ("top-bottom", "interleaved"):
        return w, h // 2
    return w, h


#: ``halves_match`` below this for the given layout, and this much higher for another: the layout is warned about
LAYOUT_MATCH_MIN, LAYOUT_MATCH_MARGIN = 0.5, 0.25
_PACKED = {"side-by-side": 1, "top-bottom": 0}  # the axis along which the two views are packed


def halves_match(left: np.ndarray, right: np.ndarray) -> float:
    """How well two views show one scene: the best normalised cross-correlation (``cv2.TM_CCOEFF_NORMED``) of the
    left view's central part (the middle 60 % of each side, grey, at most 320 px wide) over the right view, which
    allows any horizontal or small vertical shift between them. ~1 for a stereo pair, low for two different
    pictures."""
    def grey(v):
        g = cv2.cvtColor(np.ascontiguousarray(v), cv2.COLOR_RGB2GRAY).astype(np.float32)
        f = min(1.0, 320.0 / g.shape[1])
        return cv2.resize(g, (max(8, round(g.shape[1] * f)), max(8, round(g.shape[0] * f))), interpolation=cv2.INTER_AREA)

    a, b = grey(left), grey(right)
    h, w = a.shape
    t = a[h // 5: h - h // 5, w // 5: w - w // 5]
    if t.std() < 1e-3 or b.shape[0] < t.shape[0] or b.shape[1] < t.shape[1]:
        return 0.0
    return float(cv2.matchTemplate(b, t, cv2.TM_CCOEFF_NORMED).max())


def layout_hint(left: np.ndarray, right: np.ndarray, layout: str) -> str | None:
    """A one-line warning when a side-by-side / top-bottom frame split as ``layout`` gives two views that do not
    show one scene while the other packing does (``halves_match``, ``LAYOUT_MATCH_*``); None otherwise."""
    if layout not in _PACKED:
        return None
    frame = np.concatenate([left, right], axis=_PACKED[layout])
    other = next(k for k in _PACKED if k != layout)
    try:
        given, alt = halves_match(left, right), halves_match(*split_views(frame, other))
    except ValueError:  # the other split has an odd side: no hint
        return None
    if given < LAYOUT_MATCH_MIN and alt > given + LAYOUT_MATCH_MARGIN:
        return (f"split as {layout}, the first frame's two views do not look like one scene (match {given:.2f}); "
                f"split as {other} they do ({alt:.2f}): --layout {other}?")
    return None


# ----------------------------------------------------------------------------------------------
# video files


class _VideoFile:
    """One video file: validated at construction, decoded on demand (streamed)."""

    def __init__(self, path: Path, threads: int):
        self.path = Path(path)
        self.threads = threads
        if not self.path.exists():
            raise SiamdepthError("file not found", self.path)
        if self.path.is_dir():
            raise SiamdepthError("is a folder, expected a video file", self.path)
        if self.path.stat().st_size == 0:
            raise SiamdepthError("file is empty", self.path)
        try:
            with av.open(str(self.path)) as c:
                if not c.streams.video:
                    raise SiamdepthError("no video stream found (not a video file, or truncated before its "
                                         "index was written)", self.path)
                s = c.streams.video[0]
                self.width, self.height = s.codec_context.width, s.codec_context.height
                rate = s.average_rate or s.guessed_rate
                self.fps = float(rate) if rate else 25.0
                self.exact = bool(s.frames)
                if s.frames:
                    self.frames = int(s.frames)
                elif s.duration is not None and s.time_base is not None:
                    self.frames = int(round(float(s.duration * s.time_base) * self.fps))
                elif c.duration:
                    self.frames = int(round(c.duration / av.time_base * self.fps))
                else:
                    self.frames = 0  # unknown
        except av.error.FFmpegError as e:
            raise SiamdepthError(f"not a readable video ({e.strerror or type(e).__name__})", self.path) from None
        if not self.width or not self.height:
            raise SiamdepthError("video stream has no frame size (not a video, or damaged)", self.path)

    def decode(self, start: int = 0, stop: int | None = None, tally: DecodeTally | None = None
               ) -> Iterator[tuple[int, np.ndarray]]:
        """``(source index, frame)`` of the decodable frames of ``[start, stop)`` (``decode_indexed``)."""
        try:
            yield from decode_indexed(self.path, self.threads, start, stop, tally)
        except av.error.FFmpegError as e:
            raise SiamdepthError(f"not a readable video ({e.strerror or type(e).__name__})", self.path) from None

    def length(self, tally: DecodeTally) -> int:
        """Frames the video holds after a pass: the container's count when the stream ended short of it
        (truncated: the tail is lost), else what was decoded (module doc)."""
        n = tally.last + 1
        if tally.stopped or not self.frames or self.frames <= n:
            return n
        if tally.rejected or self.frames - n > TRUNCATION_TOLERANCE:
            return self.frames
        return n


def _check_split(vf: _VideoFile, layout: str) -> None:
    try:
        split_views(np.empty((vf.height, vf.width, 0), np.uint8), layout)
    except ValueError as e:
        raise SiamdepthError(str(e), vf.path) from None


# ----------------------------------------------------------------------------------------------
# image folders


def list_images(folder: Path) -> list[Path]:
    """The images (``IMAGE_EXTS``) of ``folder``, sorted by name; SiamdepthError for none or no folder."""
    if not folder.exists():
        raise SiamdepthError("folder not found", folder)
    if not folder.is_dir():
        raise SiamdepthError("layout 'frames' expects a folder of images", folder)
    files = sorted(p for p in folder.iterdir()
                   if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise SiamdepthError(f"no images ({', '.join(IMAGE_EXTS)}) in folder", folder)
    return files


def read_image(path: Path) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3); SiamdepthError naming it when it cannot be read."""
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if im is None:
        raise SiamdepthError("cannot read image (empty, damaged or not an image)", path)
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def _first_readable(lf: list[Path], rf: list[Path]) -> tuple[int, np.ndarray, np.ndarray]:
    """The first pair of images that both read (its position, left, right); none: the first error."""
    first_error = None
    for k, (lp, rp) in enumerate(zip(lf, rf, strict=True)):
        try:
            return k, read_image(lp), read_image(rp)
        except SiamdepthError as e:
            first_error = first_error or e
    raise first_error


def check_image_pairs(lf: list[Path], rf: list[Path], left, right) -> tuple[int, int]:
    """Left and right images paired by sorted name (``left`` / ``right``: how the user named the two lists):
    as many on each side, and the first pair that reads of one size, which is returned as ``(w, h)``."""
    if len(lf) != len(rf):
        raise SiamdepthError(f"{len(lf)} left images but {len(rf)} right images ({right}); left and right "
                             "images are paired by sorted name", left)
    k, l0, r0 = _first_readable(lf, rf)
    if l0.shape != r0.shape:
        raise SiamdepthError(f"left image is {l0.shape[1]}x{l0.shape[0]} but right image {rf[k]} is "
                             f"{r0.shape[1]}x{r0.shape[0]}", lf[k])
    return l0.shape[1], l0.shape[0]


# ----------------------------------------------------------------------------------------------
# the source


def _checked_args(video: Path, layout: str, right, frame_range) -> tuple[int, int] | None:
    """The layout names a known one and has a right view exactly where it needs one; ``frame_range`` is
    ``[start, stop)`` with ``0 <= start < stop`` (returned as ints). Else one clear error naming the file."""
    if layout not in LAYOUTS:
        raise SiamdepthError(f"unknown layout '{layout}' (one of {', '.join(LAYOUTS)})", video)
    needs_right = layout in ("separate", "frames")
    if needs_right and right is None:
        raise SiamdepthError(f"layout '{layout}' needs a right view (--right / key 'right')", video)
    if not needs_right and right is not None:
        raise SiamdepthError(f"a right file is only for layouts 'separate' and 'frames', not '{layout}'", right)
    if frame_range is None:
        return None
    start, stop = int(frame_range[0]), int(frame_range[1])
    if not 0 <= start < stop:
        raise SiamdepthError(f"frame_range {list(frame_range)} must be [start, stop) with 0 <= start < stop", video)
    return start, stop


class StereoSource:
    """An opened stereo recording. Iterate for raw ``(left, right)`` RGB uint8 views (``indexed()``: with their
    source frame indices).

    Attributes: ``view_size (w, h)``, ``fps``, ``num_frames`` (source frames in the range: exact for image
    folders and containers with a frame count, else estimated from the duration; damaged ones are not
    delivered), ``damage`` (after a complete pass: ``Damage``), ``identity``
    (dict for cache keys: file identities + layout + frame range), ``layout``, ``paths``.
    """

    def __init__(self, video: str | Path, layout: str, right: str | Path | None = None,
                 frame_range: tuple[int, int] | None = None, threads: int = 0):
        video = Path(video)
        frame_range = _checked_args(video, layout, right, frame_range)
        self.layout, self.frame_range, self.threads = layout, frame_range, threads
        self.paths = (video,) if right is None else (video, Path(right))
        self._videos: list[_VideoFile] = []
        self._images: tuple[list[Path], list[Path]] | None = None
        self._gen = None
        self.damage: Damage | None = None  # set by each complete pass (module doc)
        total, exact = self._open_frames() if layout == "frames" else self._open_videos()
        self.total_frames = total  # frames in the whole recording (estimate unless exact)
        if frame_range is not None:
            start, stop = frame_range
            if total and exact and start >= total:
                raise SiamdepthError(f"frame_range starts at {start} but the recording has only {total} frames",
                                     video)
            self.num_frames = (min(stop, total) - start) if total else (stop - start)
        else:
            self.num_frames = total
        self._identity: dict | None = None

    def _open_frames(self) -> tuple[int, bool]:
        """Two image folders: their lists, view size and fps; ``(frames, exact)``."""
        video, right = self.paths
        lf, rf = list_images(video), list_images(right)
        self.view_size = check_image_pairs(lf, rf, video, right)
        self._images = (lf, rf)
        self.fps = FRAMES_FPS
        return len(lf), True

    def _open_videos(self) -> tuple[int, bool]:
        """One or two video files: opened, checked against the layout; view size, fps; ``(frames, exact)``."""
        self._videos = [_VideoFile(p, self.threads) for p in self.paths]
        v0 = self._videos[0]
        if self.layout == "separate":
            v1 = self._videos[1]
            if (v0.width, v0.height) != (v1.width, v1.height):
                raise SiamdepthError(f"left video is {v0.width}x{v0.height} but right video {v1.path} is "
                                     f"{v1.width}x{v1.height}", v0.path)
            if v0.frames and v1.frames and abs(v0.frames - v1.frames) > TRUNCATION_TOLERANCE:
                raise SiamdepthError(f"left video has {v0.frames} frames but right video {v1.path} has "
                                     f"{v1.frames}: separate views must have the same length", v0.path)
            self.view_size = (v0.width, v0.height)
        else:
            _check_split(v0, self.layout)
            self.view_size = view_size_of((v0.width, v0.height), self.layout)
        self.fps = v0.fps
        return min(v.frames for v in self._videos), all(v.exact for v in self._videos)

    # -- identity ------------------------------------------------------------------------------
    @property
    def identity(self) -> dict:
        """``{"layout", "frame_range", "video": {size, sha256}, "right": ... | None}`` (hashed once)."""
        if self._identity is None:
            self._identity = {
                "layout": self.layout,
                "frame_range": None if self.frame_range is None else list(self.frame_range),
                "video": cache.file_identity(self.paths[0]),
                "right": cache.file_identity(self.paths[1]) if len(self.paths) > 1 else None,
            }
        return self._identity

    # -- iteration -----------------------------------------------------------------------------
    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The ``(left, right)`` views of ``indexed()`` (without their indices)."""
        self.close()
        self._gen = (pair for _, *pair in self._frames())
        return self._gen

    def indexed(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        """``(source frame index, left, right)`` for every deliverable frame of the range, in order;
        ``damage`` is set when the pass completes (module doc)."""
        self.close()
        self._gen = self._frames()
        return self._gen

    def _range(self) -> tuple[int, int | None]:
        return self.frame_range if self.frame_range is not None else (0, None)

    def _frames(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        start, stop = self._range()
        self.damage = None
        delivered: list[int] = []
        if self._images is not None:
            pairs, end = self._image_pairs(start, stop), len(self._images[0])
        elif self.layout == "separate":
            tallies = (DecodeTally(), DecodeTally())
            pairs = self._separate_pairs(start, stop, tallies)
        else:
            tallies = (DecodeTally(),)
            pairs = ((i, *split_views(f, self.layout)) for i, f in self._videos[0].decode(start, stop, tallies[0]))
        try:
            for item in pairs:
                delivered.append(item[0])
                yield item
        finally:
            pairs.close()
        if self._images is None:
            end = max(v.length(t) for v, t in zip(self._videos, tallies, strict=True))
        if stop is not None and stop > end:
            raise SiamdepthError(f"frame_range stops at {stop} but the recording has only {end} frames",
                                 self.paths[0])
        end = end if stop is None else stop
        if not delivered:
            raise SiamdepthError("no decodable frame" + (f" in frame_range [{start}, {end})" if self.frame_range
                                                         else " (every packet was rejected by the decoder)"),
                                 self.paths[0])
        have = np.zeros(max(end - start, 0), bool)
        have[np.asarray(delivered, np.int64) - start] = True
        self.damage = Damage.of(end - start, np.flatnonzero(~have) + start)

    def _image_pairs(self, start: int, stop: int | None) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        """Image folders: an image that cannot be read drops its pair; one of another size is an error."""
        lf, rf = self._images
        h, w = self.view_size[1], self.view_size[0]
        for i in range(start, len(lf) if stop is None else min(stop, len(lf))):
            try:
                pair = read_image(lf[i]), read_image(rf[i])
            except SiamdepthError:
                continue
            for p, im in zip((lf[i], rf[i]), pair, strict=True):
                if im.shape[:2] != (h, w):
                    raise SiamdepthError(f"image is {im.shape[1]}x{im.shape[0]}, the others are {w}x{h}", p)
            yield i, *pair

    def _separate_pairs(self, start: int, stop: int | None, tallies) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        """Two files paired by source index: a frame lost on either side drops that pair."""
        gl, gr = (v.decode(start, stop, t) for v, t in zip(self._videos, tallies, strict=True))
        try:
            right = next(gr, None)
            for i, left in gl:
                while right is not None and right[0] < i:
                    right = next(gr, None)
                if right is not None and right[0] == i:
                    yield i, left, right[1]
            for _ in gr:  # both files are read to their end: their lengths tell a lost tail
                pass
        finally:
            gl.close()
            gr.close()

    def close(self) -> None:
        """Stop a running iteration and release its decoder."""
        if self._gen is not None:
            self._gen.close()
            self._gen = None

    def __enter__(self) -> StereoSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"StereoSource({', '.join(str(p) for p in self.paths)}, layout={self.layout!r}, "
                f"view_size={self.view_size}, num_frames={self.num_frames}, fps={self.fps:g})")


def open_source(video: str | Path, layout: str, right: str | Path | None = None,
                frame_range: tuple[int, int] | None = None, threads: int = 0) -> StereoSource:
    """Open a stereo recording (see the module doc for layouts and errors)."""
    return StereoSource(video, layout, right=right, frame_range=frame_range, threads=threads)


def open_recording(rec, threads: int = 0) -> StereoSource:
    """Open a manifest ``Recording`` (``pipeline.io.manifest.Recording``); a missing file is named with its
    recording id (``manifest.check_files``)."""
    check_files(rec)
    return open_source(rec.video, rec.layout, right=rec.right, frame_range=rec.frame_range, threads=threads)


# ----------------------------------------------------------------------------------------------
# calibration -> rectification


def load_rectification(rec_or_calib_path, view_size: tuple[int, int], rectified: bool = False,
                       layout: str | None = None):
    """Read, check and compute the rectification of a recording.

    ``rec_or_calib_path``: a manifest ``Recording`` (its ``calibration`` / ``rectified`` are used) or a
    calibration path (YAML/XML FileStorage, or a Hamlyn text-file folder/file; see ``calib.load_calibration``).
    ``view_size``: the video's per-view ``(w, h)``. Returns ``None`` when the input is already rectified,
    else ``calib.Rectification`` at ``view_size`` (``alpha=0``: only valid pixels, as the synthetic ground
    truth assumes). Raises ``SiamdepthError`` for bad files, bad orientation (views swapped, vertical
    baseline) and a calibration made for another image size (a same-aspect-ratio size is rescaled with
    a ``SiamdepthWarning``; see ``calib.fit_to_size``, whose size-mismatch hint names the other stacked layout:
    ``layout`` is the one the views were split by, a ``Recording``'s own by default).
    """
    if hasattr(rec_or_calib_path, "layout") and hasattr(rec_or_calib_path, "rectified"):
        rec = rec_or_calib_path
        rectified = rec.rectified
        path = rec.calibration
        layout = layout or rec.layout
    else:
        path = rec_or_calib_path
    if rectified:
        return None
    if path is None:
        raise SiamdepthError("no calibration given and the recording is not marked rectified")
    c = calib_mod.load_calibration(path)
    c = calib_mod.fit_to_size(c, tuple(view_size), path, layout=layout)
    return calib_mod.compute_rectification(c, tuple(view_size), alpha=0.0)


__all__ = ["StereoSource", "Damage", "check_damage", "refuse_damage", "DEFAULT_MAX_DAMAGED", "open_source", "open_recording", "load_rectification", "split_views",
           "view_size_of", "SiamdepthWarning", "IMAGE_EXTS"]
