"""Damaged recordings (issue 16): readers decode past damaged packets, frame numbers stay true downstream.

Recordings are small H.264 files (a keyframe every ``GOP`` frames, as real recordings have) damaged by
overwriting the bytes of chosen packets; the expected frame indices come from a reference decode written
here with PyAV directly (packet by packet, a rejected packet skipped, frames numbered by timestamp).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import av
import numpy as np
import pytest
import torch
from helpers import texture_frame

from models.scoring import PostprocessConfig
from pipeline.errors import SiamdepthError
from pipeline.io.manifest import Recording
from pipeline.io.stereo_io import open_source

NO_REFINE = PostprocessConfig(refine_calls=0)  # filled, not refined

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


# ----------------------------------------------------------------------------------------------
# ingest, sample


def gt_for(path, n: int = FRAMES):
    """Ground truth whose every pixel codes its source frame: left = (i + 1) px, right = (i + 2) px."""
    w, h = VIEW
    left = np.repeat(((np.arange(n) + 1) * 256).astype(np.uint16)[:, None, None], h, 1).repeat(w, 2)
    occ = np.zeros((n, h, w), bool)
    occ[np.arange(n), 0, np.arange(n) % w] = True
    np.savez(path, left=left, right=left + 256, occ_left=occ, occ_right=occ)
    return path


def damaged_recording(tmp_path, where: str = "middle", n: int = FRAMES, **kw):
    bad = damage(write_h264(tmp_path / "v.mp4", n), where)
    return Recording(id="d", layout="side-by-side", video=bad, rectified=True,
                     ground_truth=gt_for(tmp_path / "gt.npz", n), **kw), sorted(reference_decode(bad))


def test_ingest_keeps_source_numbers_and_aligns_the_ground_truth(tmp_path, isolated_cache):
    from pipeline.stages import ingest

    rec, ref = damaged_recording(tmp_path)
    size = (32, 16)
    with pytest.warns(UserWarning, match=rf"{FRAMES - len(ref)} of {FRAMES} frames .*could not be decoded"):
        folder = ingest.ingest_recording(rec, size, progress=False)
    np.testing.assert_array_equal(ingest.frame_numbers(folder), ref)
    frames = ingest.open_frames(folder)
    proc = ingest.PairProcessor(None, VIEW, size)
    full = reference_decode(rec.video)
    for k, i in enumerate(ref):
        from pipeline.io.stereo_io import split_views

        np.testing.assert_array_equal(frames[k], proc(*split_views(full[i], "side-by-side")))
    gt = np.load(folder / "gt.npz")
    src = np.load(rec.ground_truth)
    assert len(gt["left"]) == len(ref)
    for key in ("left", "right"):  # EPE of the GT against the source's GT at the row's frame number: 0
        expect = ingest.resize_disparity(src[key][ref], size)
        assert np.abs(gt[key] - expect).max() == 0
    np.testing.assert_array_equal(gt["occ_left"], ingest.resize_mask(src["occ_left"][ref], size))
    m = ingest.read_ingest(folder)
    assert m["damaged_frames"]["count"] == FRAMES - len(ref) and m["frames"] == len(ref)


def test_sample_never_picks_a_missing_frame(tmp_path, isolated_cache):
    import csv

    from pipeline.stages import ingest, sample

    rec, ref = damaged_recording(tmp_path)
    manifest = tmp_path / "m.toml"
    manifest.write_text(f'[[recording]]\nid = "d"\nlayout = "side-by-side"\nvideo = "{rec.video}"\n'
                        f'rectified = true\nground_truth = "{rec.ground_truth}"\nsplit = "train"\n')
    with pytest.warns(UserWarning):
        folder = sample.build_dataset(manifest, pairs=200, size=(32, 16), val_pairs=4, progress=False)
    rows = list(csv.DictReader(open(folder / "index.csv")))
    picked = {int(r["frame"]) for r in rows}
    assert picked == set(ref)  # 200 draws from fewer frames: every delivered frame, never a missing one
    ing = ingest.ingest_recording(rec, (32, 16), progress=False)
    row_of = {int(f): k for k, f in enumerate(ingest.frame_numbers(ing))}
    shard = np.load(folder / sample.shard_name(0))
    for r in rows[:20]:
        if r["split"] == "train":
            np.testing.assert_array_equal(shard[int(r["row"])], ingest.open_frames(ing)[row_of[int(r["frame"])]])


def test_max_damaged_refuses_cleanly_and_the_cli_says_how_to_override(tmp_path, isolated_cache, run_cli):
    from pipeline.io import cache
    from pipeline.stages import ingest

    rec, ref = damaged_recording(tmp_path, "start")  # the first group of pictures lost
    lost = FRAMES - len(ref)
    assert lost / FRAMES > 0.05
    with pytest.raises(SiamdepthError, match=rf"{lost} of {FRAMES} frames .*more than --max-damaged 0.05") as e:
        ingest.ingest_recording(rec, (32, 16), progress=False)
    assert e.value.path == rec.video
    assert not list((isolated_cache / "ingest").glob("*/manifest.json"))  # refused: no cache entry
    manifest = tmp_path / "m.toml"
    manifest.write_text(f'[[recording]]\nid = "d"\nlayout = "side-by-side"\nvideo = "{rec.video}"\n'
                        'rectified = true\nsplit = "train"\n')
    args = ["--cache-dir", str(isolated_cache), "dataset", "--manifest", str(manifest), "--pairs", "20",
            "--size", "32x16", "--val-pairs", "2"]
    r = run_cli(*args)
    err = [ln for ln in r.stderr.splitlines() if "max-damaged" in ln]
    assert r.exit_code != 0 and len(err) == 1 and "pass --max-damaged 0.2" in err[0], r.output
    assert "Traceback" not in r.output
    r = run_cli(*args, "--max-damaged", "0.2")
    assert r.exit_code == 0, r.output
    warned = [ln for ln in r.stderr.splitlines() if "could not be decoded" in ln]
    assert len(warned) == 1 and f"{lost} of {FRAMES} frames" in warned[0] and "source frames 0-" in warned[0]
    assert cache.is_done(Path(r.stdout.strip().splitlines()[-1]))


def test_eval_rows_name_the_frame_numbers(tmp_path, isolated_cache):
    from pipeline import metrics
    from pipeline.stages import evaluate

    rec, ref = damaged_recording(tmp_path, n=100)  # 2 frames lost of 98: under the default 5 %
    manifest = tmp_path / "m.toml"
    manifest.write_text(f'[[recording]]\nid = "d"\nlayout = "side-by-side"\nvideo = "{rec.video}"\n'
                        f'rectified = true\nground_truth = "{rec.ground_truth}"\nsplit = "test"\n'
                        'frame_range = [2, 100]\n')
    with pytest.warns(UserWarning):
        (t,) = evaluate.load_test_set(manifest, "test", (32, 16), progress=False)
    want = [i - 2 for i in ref if i >= 2]
    np.testing.assert_array_equal(t.numbers, want)
    k = len(want) - 1  # a row after the gap: its number, and the GT of that row
    gt = t.gt_left[k:k + 1]
    out = evaluate.BatchOutput(gt, t.gt_right[k:k + 1], None, np.ones(1), np.ones(1), 0.0)
    row = evaluate.frame_row(t, k, out, 0, metrics.GTAccumulator())
    assert row["frame"] == want[k] and row["epe_px"] == 0  # GT against itself after the gap


# ----------------------------------------------------------------------------------------------
# infer


class ConstantStub(torch.nn.Module):
    """A 'network' predicting 2 px everywhere (both views)."""

    def predict(self, left, right):
        from models.stereo import StereoOutput

        d = torch.full_like(left[:, :1], 2.0)
        return StereoOutput(d, d.clone())


def stub_model(size=VIEW):
    from pipeline.checkpoint import LoadedModel

    return LoadedModel(ConstantStub(), {"model": {"arch": "stub", "max_disp": 0.3}, "size": list(size)}, None, "stub")


def read_video(path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]


@pytest.mark.slow
def test_infer_csv_keeps_source_numbers_and_the_video_its_timing(tmp_path, isolated_cache):
    import csv

    from pipeline.stages import infer

    bad = damage(write_h264(tmp_path / "v.mp4"), "middle")
    ref = sorted(reference_decode(bad))
    inp = Recording(id="d", layout="side-by-side", video=bad, rectified=True)
    with pytest.warns(UserWarning, match=rf"{FRAMES - len(ref)} of {FRAMES} frames"):
        r = infer.infer_recording(inp, stub_model(), infer.InferOptions(progress=False, device=torch.device("cpu")),
                                  out=tmp_path / "out")
    rows = list(csv.DictReader(open(r.out / "ssim.csv")))
    assert [int(x["frame"]) for x in rows] == ref  # missing frames have no row
    assert [float(x["time_s"]) for x in rows] == pytest.approx([i / 25 for i in ref])
    s = r.summary
    assert s["frames"] == len(ref)
    assert s["damaged_frames"]["count"] == FRAMES - len(ref) and s["damaged_frames"]["expected"] == FRAMES
    assert [i for a, b in s["damaged_frames"]["ranges"] for i in range(a, b + 1)] == missing_of(ref)
    video = read_video(r.out / "disparity.mp4")
    assert len(video) == FRAMES  # the input's timing: one output frame per source frame
    for i in missing_of(ref):  # a missing frame repeats the previous output frame
        assert np.abs(video[i].astype(int) - video[i - 1]).mean() < 2
    rows_end = damage(write_h264(tmp_path / "e.mp4"), "end")
    r = infer.infer_recording(Recording(id="e", layout="side-by-side", video=rows_end, rectified=True),
                              stub_model(), infer.InferOptions(progress=False, device=torch.device("cpu"), max_damaged=0.5),
                              out=tmp_path / "out-e")
    assert len(read_video(r.out / "disparity.mp4")) == FRAMES  # a lost tail is filled too


@pytest.mark.slow
def test_infer_threshold_and_the_bulk_table(tmp_path, isolated_cache, run_cli):
    from pipeline import bulk
    from pipeline.stages import infer

    bad = damage(write_h264(tmp_path / "v.mp4"), "start")
    lost = FRAMES - len(reference_decode(bad))
    inp = Recording(id="d", layout="side-by-side", video=bad, rectified=True)
    with pytest.raises(SiamdepthError, match=rf"{lost} of {FRAMES} frames .*pass --max-damaged 0\.2"):
        infer.infer_recording(inp, stub_model(), infer.InferOptions(progress=False, device=torch.device("cpu")), out=tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert not list((isolated_cache / "infer").glob("*/manifest.json"))
    manifest = tmp_path / "m.toml"
    manifest.write_text(f'[[recording]]\nid = "d"\nlayout = "side-by-side"\nvideo = "{bad}"\nrectified = true\n')
    kw = dict(out_root=tmp_path / "outs", log=lambda s: None)
    opts = infer.InferOptions(progress=False, device=torch.device("cpu"))
    (row,) = infer.infer_manifest(manifest, stub_model(), opts, **kw)
    assert row.status == "failed" and "--max-damaged" in row.error
    with pytest.warns(UserWarning):
        (row,) = infer.infer_manifest(manifest, stub_model(), dataclasses.replace(opts, max_damaged=0.25), **kw)
    assert row.status == "done" and row.damaged == lost and row.frames == FRAMES - lost
    table = bulk.format_table([row]).splitlines()
    assert table[0].split()[:4] == ["recording", "status", "frames", "damaged"]
    assert table[1].split()[:4] == ["d", "done", str(FRAMES - lost), str(lost)]


# ----------------------------------------------------------------------------------------------
# an undamaged recording: the same bytes as before frames were numbered

# sha256 of the outputs of a fixed undamaged clip, measured with the code of commit 2cfdd5b (before damaged
# recordings were read): frames.npy of ingest, ssim.csv and disparity.mp4 of infer with ConstantStub.
# disparity.mp4 re-pinned when the video writer became bitexact (no muxer version string): 2cfdd5b's file was
# 7f171ef03774e1c96969b637ce26423ea13029e90c78df2dc703ee814ad895e8, and both decode to the same 12 frames.
BEFORE = {"frames.npy": "ada37eacea5ef96a9fe9ba68fa597287c4b62d99daf6bef255d6d53ebd8d4203",
          "ssim.csv": "7cea6a3c7d467c49f0653ac33883ae879b4312a74e8d3c4d1e85142b96ad69f1",
          "disparity.mp4": "08cef78f2aefb7df438a6dc1cf34d76cce2d3f58c5a08b05b90b52269ba49708"}


@pytest.mark.slow
def test_an_undamaged_recording_gives_the_same_bytes_as_before(tmp_path, isolated_cache):
    import hashlib

    from helpers import demo_calibration, write_clip

    from pipeline.io import calib
    from pipeline.stages import infer, ingest

    def sha(p):
        return hashlib.sha256(p.read_bytes()).hexdigest()

    view = (128, 64)
    clip = write_clip(tmp_path / "c.mkv", 12, (2 * view[0], view[1]), lossless=True)
    cal = tmp_path / "c.yaml"
    calib.write_calibration_yaml(cal, demo_calibration(view))
    folder = ingest.ingest_recording(Recording(id="c", layout="side-by-side", video=clip, calibration=cal),
                                     (32, 16), progress=False)
    assert sha(folder / "frames.npy") == BEFORE["frames.npy"]
    assert not (folder / ingest.FRAME_INDEX).exists()
    np.testing.assert_array_equal(ingest.frame_numbers(folder), np.arange(12))
    r = infer.infer_recording(Recording(id="c", layout="side-by-side", video=clip, calibration=cal),
                              stub_model((64, 32)), infer.InferOptions(progress=False, device=torch.device("cpu"), post=NO_REFINE,
                                                                       output_size=(64, 32)),
                              out=tmp_path / "o")  # the pinned bytes are of the stub's own map, at its own size, as it was
    assert sha(r.out / "ssim.csv") == BEFORE["ssim.csv"]
    assert sha(r.out / "disparity.mp4") == BEFORE["disparity.mp4"]
    assert r.summary["damaged_frames"] == {"count": 0, "expected": 12, "ranges": []}
