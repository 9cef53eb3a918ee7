"""Damaged recordings (issue 16): readers decode past damaged packets, frame numbers stay true downstream.

Recordings are small H.264 files (a keyframe every ``GOP`` frames, as real recordings have) damaged by
overwriting the bytes of chosen packets; the expected frame indices come from a reference decode written
here with PyAV directly (packet by packet, a rejected packet skipped, frames numbered by timestamp).
"""
from __future__ import annotations

import av
import numpy as np
import pytest
from helpers import texture_frame

from pipeline.errors import SiamdepthError
from pipeline.io.stereo_io import open_source

GOP = 8
FRAMES = 40
VIEW = (64, 32)
LAYOUT_SIZE = {"side-by-side": (2 * VIEW[0], VIEW[1]), "top-bottom": (VIEW[0], 2 * VIEW[1]),
               "interleaved": (VIEW[0], 2 * VIEW[1]), "single": VIEW}


def write_h264(path, n: int = FRAMES, layout: str = "side-by-side", seed: int = 0, fps: int = 25):
    """An H.264 file of ``texture_frame``s with a keyframe every ``GOP`` frames (single-threaded: same bytes
    on every machine)."""
    size = LAYOUT_SIZE[layout]
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = size[0], size[1], "yuv420p"
        s.options = {"crf": "18", "preset": "veryfast", "g": str(GOP), "keyint_min": str(GOP), "threads": "1"}
        for i in range(n):
            frame = texture_frame(i, size, "side-by-side" if layout == "side-by-side" else "single", seed=seed)
            for p in s.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)
    return path


def packets(path) -> list[tuple[int, int, int]]:
    """``(pos, size, pts)`` of every packet of the video stream, in file order."""
    with av.open(str(path)) as c:
        return [(p.pos, p.size, p.pts) for p in c.demux(c.streams.video[0]) if p.size]


def damage(path, which: str, out=None):
    """Overwrite packets of ``path`` (``which``: "start" = the first two, "middle" = two in the middle,
    "end" = the last two) with junk; returns the damaged copy."""
    data = bytearray(path.read_bytes())
    pk = packets(path)
    picks = {"start": pk[:2], "middle": pk[len(pk) // 2: len(pk) // 2 + 2], "end": pk[-2:]}[which]
    for pos, size, _ in picks:
        data[pos: pos + size] = bytes((7 * k + 101) % 256 for k in range(size))
    out = out or path.with_name(f"{path.stem}-{which}{path.suffix}")
    out.write_bytes(bytes(data))
    return out


def reference_decode(path) -> dict[int, np.ndarray]:
    """Source index -> RGB frame, decoding packet by packet and skipping a packet the decoder rejects."""
    out = {}
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        origin, tb, rate = s.start_time or 0, s.time_base, s.average_rate
        for packet in c.demux(s):
            try:
                frames = packet.decode()
            except av.error.FFmpegError:
                continue
            for f in frames:
                out.setdefault(round((f.pts - origin) * tb * rate), f.to_ndarray(format="rgb24"))
    return out


def missing_of(indices, n: int = FRAMES) -> list[int]:
    return sorted(set(range(n)) - set(indices))


# ----------------------------------------------------------------------------------------------
# readers


@pytest.mark.parametrize("where", ["start", "middle", "end"])
@pytest.mark.parametrize("layout", ["side-by-side", "top-bottom", "interleaved"])
def test_single_file_layouts_deliver_the_reference_indices(tmp_path, layout, where):
    clean = write_h264(tmp_path / "v.mp4", layout=layout)
    bad = damage(clean, where)
    ref = reference_decode(bad)
    assert 0 < len(ref) < FRAMES  # the damage costs frames, not the recording
    full = reference_decode(clean)
    src = open_source(bad, layout)
    got = list(src.indexed())
    assert [i for i, *_ in got] == sorted(ref)
    assert src.damage.expected == FRAMES and src.damage.count == FRAMES - len(ref)
    assert [i for a, b in src.damage.ranges for i in range(a, b + 1)] == missing_of(ref)
    for i, left, right in got:
        from pipeline.io.stereo_io import split_views

        np.testing.assert_array_equal(np.concatenate([left, right]), np.concatenate(split_views(ref[i], layout)))
        if i >= GOP * (max(missing_of(ref)) // GOP + 1):  # a later, intact group of pictures: the same frame
            np.testing.assert_array_equal(ref[i], full[i])


def test_separate_files_a_frame_lost_on_one_side_drops_that_pair(tmp_path):
    left = write_h264(tmp_path / "l.mp4", layout="single", seed=1)
    right = write_h264(tmp_path / "r.mp4", layout="single", seed=2)
    bad_right = damage(right, "middle")
    ref_l, ref_r = reference_decode(left), reference_decode(bad_right)
    assert len(ref_l) == FRAMES and 0 < len(ref_r) < FRAMES
    src = open_source(left, "separate", right=bad_right)
    got = list(src.indexed())
    assert [i for i, *_ in got] == sorted(ref_r)
    for i, lv, rv in got:  # never one view shifted against the other
        np.testing.assert_array_equal(lv, ref_l[i])
        np.testing.assert_array_equal(rv, ref_r[i])
    assert src.damage.count == FRAMES - len(ref_r)


@pytest.mark.parametrize("threads", [0, 1, 3])
def test_frame_range_counts_source_indices_for_any_decoder_threads(tmp_path, threads):
    bad = damage(write_h264(tmp_path / "v.mp4"), "middle")
    ref = sorted(reference_decode(bad))
    assert missing_of(ref) and 4 < min(missing_of(ref)) and max(missing_of(ref)) < 36
    src = open_source(bad, "side-by-side", frame_range=(4, 36), threads=threads)
    assert [i for i, *_ in src.indexed()] == [i for i in ref if 4 <= i < 36]
    assert src.damage.expected == 32 and src.damage.count == 32 - len([i for i in ref if 4 <= i < 36])


def test_a_file_with_no_decodable_frame_is_one_clear_error(tmp_path):
    clip = write_h264(tmp_path / "v.mp4", n=GOP)  # one group of pictures: its keyframe lost, nothing decodes
    bad = damage(clip, "start")
    assert not reference_decode(bad)
    with pytest.raises(SiamdepthError, match="no decodable frame") as e:
        list(open_source(bad, "side-by-side"))
    assert e.value.path == bad
