"""stereo_io: layouts split exactly (lossless videos / PNG folders), streaming, identities, bad input."""
from __future__ import annotations

import re
import tracemalloc

import cv2
import numpy as np
import pytest

from pipeline.errors import SiamdepthError
from pipeline.io.stereo_io import open_recording, open_source, split_views
from pipeline.io.video import VideoWriter

W, H = 33, 21  # odd per-view sizes on purpose


def views(n: int, w: int = W, h: int = H, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
            for _ in range(n)]


def compose(left: np.ndarray, right: np.ndarray, layout: str) -> np.ndarray:
    """Build a full frame by hand (independent of split_views)."""
    if layout == "side-by-side":
        return np.concatenate([left, right], axis=1)
    if layout == "top-bottom":
        return np.concatenate([left, right], axis=0)
    full = np.empty((2 * left.shape[0], left.shape[1], 3), np.uint8)
    for y in range(left.shape[0]):
        full[2 * y], full[2 * y + 1] = left[y], right[y]
    return full


def write_video(path, frames, fps=25):
    with VideoWriter(path, fps, lossless=True) as w:
        for f in frames:
            w.write(f)
    return path


@pytest.mark.parametrize("layout", ["side-by-side", "top-bottom", "interleaved"])
def test_single_file_layouts_split_exactly(tmp_path, layout):
    pairs = views(4)
    video = write_video(tmp_path / "v.mkv", [compose(lv, rv, layout) for lv, rv in pairs])
    with open_source(video, layout) as src:
        assert src.view_size == (W, H)
        assert src.num_frames == 4 and src.fps == pytest.approx(25)
        got = list(src)
    assert len(got) == 4
    for (lv, rv), (lg, rg) in zip(pairs, got, strict=True):
        assert lg.dtype == np.uint8 and lg.shape == (H, W, 3)
        np.testing.assert_array_equal(lg, lv)
        np.testing.assert_array_equal(rg, rv)


def test_separate_videos(tmp_path):
    pairs = views(3, seed=1)
    lv = write_video(tmp_path / "l.mkv", [p[0] for p in pairs])
    rv = write_video(tmp_path / "r.mkv", [p[1] for p in pairs])
    src = open_source(lv, "separate", right=rv)
    assert src.view_size == (W, H) and src.num_frames == 3
    got = list(src)
    for (a, b), (c, d) in zip(pairs, got, strict=True):
        np.testing.assert_array_equal(a, c)
        np.testing.assert_array_equal(b, d)
    assert len(got) == 3


def write_folders(root, pairs, ext=".png"):
    ld, rd = root / "image01", root / "image02"
    ld.mkdir(parents=True)
    rd.mkdir(parents=True)
    for i, (lv, rv) in enumerate(pairs):
        # names whose sort order differs from creation order must still be read sorted
        cv2.imwrite(str(ld / f"{i:04d}{ext}"), cv2.cvtColor(lv, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(rd / f"{i:04d}{ext}"), cv2.cvtColor(rv, cv2.COLOR_RGB2BGR))
    (ld / "notes.txt").write_text("not an image, ignored")
    return ld, rd


def test_frames_folders_are_sorted_rgb(tmp_path):
    pairs = views(12, seed=2)
    ld, rd = write_folders(tmp_path, pairs)
    src = open_source(ld, "frames", right=rd)
    assert src.view_size == (W, H) and src.num_frames == 12
    got = list(src)
    assert len(got) == 12
    for (a, b), (c, d) in zip(pairs, got, strict=True):
        np.testing.assert_array_equal(a, c)  # RGB, not BGR
        np.testing.assert_array_equal(b, d)


def test_frame_range_and_reiteration(tmp_path):
    pairs = views(8, seed=3)
    video = write_video(tmp_path / "v.mkv", [compose(lv, rv, "top-bottom") for lv, rv in pairs])
    src = open_source(video, "top-bottom", frame_range=(2, 5))
    assert src.num_frames == 3
    first = [lv for lv, _ in src]
    second = [lv for lv, _ in src]
    assert len(first) == len(second) == 3
    for k, im in enumerate(first):
        np.testing.assert_array_equal(im, pairs[2 + k][0])
        np.testing.assert_array_equal(second[k], im)
    with pytest.raises(SiamdepthError, match="only 8 frames"):
        list(open_source(video, "top-bottom", frame_range=(5, 20)))


def test_open_recording_uses_manifest_entry(tmp_path):
    from pipeline.io.manifest import load_manifest

    pairs = views(3, seed=4)
    write_video(tmp_path / "v.mkv", [compose(lv, rv, "interleaved") for lv, rv in pairs])
    (tmp_path / "m.toml").write_text('[[recording]]\nid = "a"\nlayout = "interleaved"\nvideo = "v.mkv"\n'
                                     'rectified = true\nframe_range = [1, 3]\n')
    rec = load_manifest(tmp_path / "m.toml")[0]
    with open_recording(rec, threads=1) as src:
        got = list(src)
    assert len(got) == 2
    np.testing.assert_array_equal(got[0][1], pairs[1][1])


def test_identity_tracks_content_layout_and_range(tmp_path):
    pairs = views(4, seed=5)
    v = write_video(tmp_path / "v.mkv", [compose(lv, rv, "top-bottom") for lv, rv in pairs])
    a = open_source(v, "top-bottom").identity
    assert a == open_source(v, "top-bottom").identity
    assert a["video"]["size"] == v.stat().st_size and len(a["video"]["sha256"]) == 64
    assert open_source(v, "interleaved").identity != a
    assert open_source(v, "top-bottom", frame_range=(0, 2)).identity != a
    v2 = write_video(tmp_path / "v2.mkv", [compose(rv, lv, "top-bottom") for lv, rv in pairs])
    assert open_source(v2, "top-bottom").identity["video"] != a["video"]


def test_streaming_memory_is_bounded(tmp_path):
    """Decoding 150 frames keeps only a few of them alive at once (the source is a generator)."""
    n, w, h = 150, 64, 48
    rng = np.random.default_rng(6)
    with VideoWriter(tmp_path / "long.mkv", 25, lossless=True) as wr:
        base = rng.integers(0, 256, (2 * h, w, 3), dtype=np.uint8)
        for i in range(n):
            wr.write(np.roll(base, i, axis=1))
    frame_bytes = 2 * h * w * 3
    src = open_source(tmp_path / "long.mkv", "top-bottom")
    tracemalloc.start()
    count = 0
    for _lv, _rv in src:
        count += 1
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert count == n
    assert peak < 20 * frame_bytes, f"peak {peak} B = {peak / frame_bytes:.1f} frames"


def test_split_views_rejects_odd_dims():
    with pytest.raises(ValueError, match="odd total width 5"):
        split_views(np.zeros((4, 5, 3), np.uint8), "side-by-side")
    with pytest.raises(ValueError, match="odd total height"):
        split_views(np.zeros((5, 4, 3), np.uint8), "top-bottom")


# ---------------------------------------------------------------------------------------------- errors


def test_missing_empty_and_non_video(tmp_path):
    with pytest.raises(SiamdepthError, match="file not found") as e:
        open_source(tmp_path / "nope.mp4", "side-by-side")
    assert e.value.path == tmp_path / "nope.mp4"
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(SiamdepthError, match="empty"):
        open_source(tmp_path / "empty.mp4", "side-by-side")
    (tmp_path / "text.mp4").write_text("hello, I am not a video\n" * 50)
    with pytest.raises(SiamdepthError, match="not a readable video|no video stream") as e:
        open_source(tmp_path / "text.mp4", "side-by-side")
    assert str(tmp_path / "text.mp4") in str(e.value)
    with pytest.raises(SiamdepthError, match="folder"):
        open_source(tmp_path, "side-by-side")


def test_unknown_layout_and_misplaced_right(tmp_path):
    v = write_video(tmp_path / "v.mkv", [compose(*views(1)[0], "top-bottom")])
    with pytest.raises(SiamdepthError, match="unknown layout 'diagonal'"):
        open_source(v, "diagonal")
    with pytest.raises(SiamdepthError, match="only for layouts"):
        open_source(v, "top-bottom", right=v)
    with pytest.raises(SiamdepthError, match="needs a right view"):
        open_source(v, "separate")


def test_odd_side_by_side_width_names_file(tmp_path):
    v = write_video(tmp_path / "odd.mkv", [np.zeros((10, 31, 3), np.uint8)] * 2)
    with pytest.raises(SiamdepthError, match="odd total width 31") as e:
        open_source(v, "side-by-side")
    assert e.value.path == v
    with pytest.raises(SiamdepthError, match="odd total height"):
        open_source(write_video(tmp_path / "oddh.mkv", [np.zeros((11, 30, 3), np.uint8)]), "top-bottom")


def test_truncated_video_delivers_its_readable_part_and_counts_the_tail(tmp_path):
    """Decision (see module doc): a truncated file delivers its readable part with true indices; the tail
    the container declares is reported missing; check_damage refuses it above the threshold."""
    from pipeline.io.stereo_io import check_damage

    pairs = views(40, w=48, h=32, seed=7)
    full = write_video(tmp_path / "full.mkv", [compose(lv, rv, "top-bottom") for lv, rv in pairs])
    data = full.read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: len(data) // 2])
    src = open_source(cut, "top-bottom")
    assert src.num_frames == 40  # the header still claims the full duration
    got = list(src.indexed())
    n = len(got)
    assert 5 < n < 35
    assert [i for i, *_ in got] == list(range(n))
    for i, lg, rg in got[:-1]:  # the last decoded frame may be partly damaged
        np.testing.assert_array_equal(lg, pairs[i][0])
        np.testing.assert_array_equal(rg, pairs[i][1])
    assert src.damage.expected == 40 and src.damage.ranges == ((n, 39),)
    with pytest.raises(SiamdepthError, match=rf"{40 - n} of 40 frames .* \(source frames {n}-39\), more than "
                                             r"--max-damaged 0.05; .* pass --max-damaged") as e:
        check_damage(src.damage, 0.05, cut)
    assert e.value.path == cut
    with pytest.warns(UserWarning, match=rf"{40 - n} of 40 frames .*{n}-39"):
        check_damage(src.damage, 1.0, cut)
    # a frame_range inside the readable part is undamaged
    part = open_source(cut, "top-bottom", frame_range=(0, n - 1))
    assert len(list(part)) == n - 1 and part.damage.count == 0
    # an mp4 whose index (moov atom, written last) was cut off cannot be opened at all
    mp4 = tmp_path / "v.mp4"
    with VideoWriter(mp4, 25) as wr:
        for lv, rv in pairs[:10]:
            wr.write(compose(lv, rv, "top-bottom"))
    mp4.write_bytes(mp4.read_bytes()[: mp4.stat().st_size // 2])
    with pytest.raises(SiamdepthError, match="truncated|not a readable video"):
        open_source(mp4, "top-bottom")


def test_separate_files_of_different_lengths(tmp_path):
    pairs = views(6, seed=8)
    lv = write_video(tmp_path / "l.mkv", [p[0] for p in pairs])
    rv = write_video(tmp_path / "r.mkv", [p[1] for p in pairs[:3]])
    with pytest.raises(SiamdepthError, match="6 frames but right video .*r.mkv has 3") as e:
        open_source(lv, "separate", right=rv)
    assert e.value.path == lv
    rv2 = write_video(tmp_path / "r2.mkv", [np.zeros((H + 1, W, 3), np.uint8)] * 6)
    with pytest.raises(SiamdepthError, match="33x21 but right video"):
        open_source(lv, "separate", right=rv2)


def test_frames_folders_bad_counts_sizes_and_images(tmp_path):
    pairs = views(4, seed=9)
    ld, rd = write_folders(tmp_path / "a", pairs)
    (rd / "0003.png").unlink()
    with pytest.raises(SiamdepthError, match="4 left images but 3 right images"):
        open_source(ld, "frames", right=rd)
    ld, rd = write_folders(tmp_path / "b", pairs)
    cv2.imwrite(str(rd / "0002.png"), np.zeros((H, W + 2, 3), np.uint8))
    with pytest.raises(SiamdepthError, match="image is 35x21, the others are 33x21") as e:
        list(open_source(ld, "frames", right=rd))
    assert e.value.path == rd / "0002.png"
    ld, rd = write_folders(tmp_path / "c", pairs)
    (ld / "0001.png").write_bytes(b"broken")  # an unreadable image drops its pair, the others keep their index
    src = open_source(ld, "frames", right=rd)
    assert [i for i, *_ in src.indexed()] == [0, 2, 3] and src.damage.ranges == ((1, 1),)
    for name in ("0000.png", "0002.png", "0003.png"):
        (ld / name).write_bytes(b"broken")
    with pytest.raises(SiamdepthError, match="cannot read image") as e:
        open_source(ld, "frames", right=rd)
    assert e.value.path == ld / "0000.png"
    with pytest.raises(SiamdepthError, match="folder not found"):
        open_source(tmp_path / "none", "frames", right=rd)
    (tmp_path / "emptydir").mkdir()
    with pytest.raises(SiamdepthError, match="no images"):
        open_source(tmp_path / "emptydir", "frames", right=rd)


def test_example_manifests_parse(tmp_path):
    from pathlib import Path

    from pipeline.io.manifest import load_manifest

    ex = Path(__file__).resolve().parent.parent / "data_manifests" / "examples"
    ham = load_manifest(ex / "hamlyn_rectified.toml")
    assert {r.layout for r in ham} == {"frames"} and all(r.rectified and r.right for r in ham)
    assert {r.split for r in ham} == {"train", "test"}
    sc = load_manifest(ex / "scared_stacked.toml")
    assert {r.layout for r in sc} == {"top-bottom"} and all(r.calibration.suffix == ".yaml" for r in sc)
    # the commented raw-Hamlyn entry is valid once uncommented
    text = (ex / "hamlyn_rectified.toml").read_text()
    raw = text[text.index("# [[recording]]"):]
    body = "\n".join(ln[2:] for ln in raw.splitlines() if ln.startswith("# "))
    (tmp_path / "raw.toml").write_text(body)
    (rec,) = load_manifest(tmp_path / "raw.toml")
    assert rec.layout == "separate" and rec.calibration.name == "f7" and not rec.rectified


@pytest.mark.parametrize("lossless", [True, False])
def test_written_videos_carry_no_library_version(tmp_path, lossless):
    """The muxer's version string (``Lavf<major>.<minor>.<micro>``) would make every file, and every cache key
    hashed from it, change with a PyAV release; the writer asks for bitexact output. Two writes are identical."""
    frames = [f for pair in views(4, 32, 16) for f in pair]
    paths = [tmp_path / f"v{i}.{'mkv' if lossless else 'mp4'}" for i in range(2)]
    for p in paths:
        with VideoWriter(p, 25, lossless=lossless, crf=18, threads=1) as w:
            for f in frames:
                w.write(f)
    data = paths[0].read_bytes()
    assert re.search(rb"Lav[fc]\d", data) is None  # bitexact Matroska still names "Lavf", without a version
    assert data == paths[1].read_bytes()
    with open_source(paths[0], "side-by-side") as src:  # still a readable video of every frame
        assert sum(1 for _ in src) == len(frames)


def test_large_frames_are_encoded_with_their_own_fixed_thread_count(tmp_path):
    """``large_threads``: frames of at least ``LARGE_FRAME_PX`` pixels get that many encoder threads, smaller ones
    ``threads``; a fixed count writes the same bytes every time, and every frame lands in the file."""
    from pipeline.io import video

    rng = np.random.default_rng(0)
    big = [cv2.GaussianBlur(rng.integers(0, 255, (512, 1280, 3), np.uint8), (0, 0), 3) for _ in range(6)]
    small = [f[:64, :128].copy() for f in big]
    seen = []
    for frames, name in ((big, "b"), (big, "b2"), (small, "s")):
        with VideoWriter(tmp_path / f"{name}.mp4", 25, threads=1, large_threads=2) as w:
            for f in frames:
                w.write(f)
            seen.append(w._s.codec_context.thread_count)
    assert 512 * 1280 >= video.LARGE_FRAME_PX > 64 * 128 and seen == [2, 2, 1]
    assert (tmp_path / "b.mp4").read_bytes() == (tmp_path / "b2.mp4").read_bytes()
    import av

    with av.open(str(tmp_path / "b.mp4")) as c:
        decoded = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(decoded) == 6 and np.abs(decoded[3].astype(int) - big[3]).mean() < 3
