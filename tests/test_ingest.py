"""Ingest stage: streamed decode -> rectify -> resize into a cached ``frames.npy``, checked against OpenCV
references computed independently from the frames that were written; GT resizing; cache keys; bad input."""
from __future__ import annotations

import io
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import demo_calibration, texture_frame, write_clip

from pipeline.errors import SiamdepthError
from pipeline.io import cache, calib, threads
from pipeline.io.manifest import Recording
from pipeline.io.video import VideoWriter
from pipeline.stages import ingest

VIEW = (64, 32)


def smooth_frames(n: int, view=VIEW, seed=0) -> list[np.ndarray]:
    """Side-by-side frames of blurred noise (no hard edges: interpolation differences stay small)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        v = [cv2.GaussianBlur(rng.integers(0, 256, (view[1], view[0], 3), dtype=np.uint8), (0, 0), 1.5)
             for _ in range(2)]
        v = [cv2.normalize(x, None, 0, 255, cv2.NORM_MINMAX) for x in v]
        out.append(np.concatenate(v, axis=1))
    return out


def write_frames(path: Path, frames: list[np.ndarray]) -> Path:
    with VideoWriter(path, 25, lossless=True) as w:
        for f in frames:
            w.write(f)
    return path


def sbs_rec(tmp_path, frames=12, view=VIEW, rid="a", calib_file=None, **kw) -> Recording:
    video = write_clip(tmp_path / f"{rid}.mkv", frames, (2 * view[0], view[1]), lossless=True)
    if calib_file is None and not kw.get("rectified"):
        calib_file = tmp_path / f"{rid}.yaml"
        calib.write_calibration_yaml(calib_file, demo_calibration(view))
    return Recording(id=rid, layout="side-by-side", video=video, calibration=calib_file, **kw)


def done_entries(root: Path, stage="ingest") -> list[Path]:
    d = root / stage
    return [p for p in d.iterdir() if p.is_dir() and not p.name.startswith(".")] if d.exists() else []


def leftovers(root: Path, stage="ingest") -> list[Path]:
    d = root / stage
    return [p for p in d.iterdir() if p.is_dir()] if d.exists() else []


# ----------------------------------------------------------------------------------------------


def test_npy_stream_writer_bytes_equal_np_save(tmp_path):
    a = np.random.default_rng(0).integers(0, 256, (7, 2, 3, 5, 3), dtype=np.uint8)
    with ingest.NpyStreamWriter(tmp_path / "a.npy", a.shape[1:]) as w:
        w.append(a[:3])
        w.append(a[3])
        w.append(a[4:])
    ref = io.BytesIO()
    np.save(ref, a)
    assert (tmp_path / "a.npy").read_bytes() == ref.getvalue()
    assert np.load(tmp_path / "a.npy", mmap_mode="r").shape == a.shape
    with ingest.NpyStreamWriter(tmp_path / "e.npy", (2, 3)) as w:
        with pytest.raises(ValueError, match="expects"):
            w.append(np.zeros((1, 3, 2), np.uint8))
    assert np.load(tmp_path / "e.npy").shape == (0, 2, 3)


def test_npy_stream_writer_hashes_while_writing_when_the_row_count_was_known(tmp_path, monkeypatch):
    """With the right ``expected_rows`` the header never changes: the digest computed while writing is the file's
    sha256 and ``cache.record_files`` takes it without reading the file; with a wrong count (or a failed write)
    nothing is noted and the file is read. The bytes equal ``np.save``'s either way."""
    import hashlib

    from pipeline.io import cache

    a = np.random.default_rng(1).integers(0, 256, (6, 2, 4, 3), dtype=np.uint8)
    ref = io.BytesIO()
    np.save(ref, a)
    for rows, noted in ((6, True), (4, False), (0, False)):
        d = tmp_path / f"e{rows}"
        d.mkdir()
        with ingest.NpyStreamWriter(d / "a.npy", a.shape[1:], expected_rows=rows) as w:
            w.append(a[:2])
            w.append(a[2:])
        assert (d / "a.npy").read_bytes() == ref.getvalue()
        reads = []
        real = cache.sha256_file
        monkeypatch.setattr(cache, "sha256_file", lambda p, reads=reads, real=real: reads.append(p) or real(p))
        assert cache.record_files(d) == {"a.npy": {"size": len(ref.getvalue()),
                                                   "sha256": hashlib.sha256(ref.getvalue()).hexdigest()}}
        assert (reads == []) is noted, rows
        monkeypatch.undo()
    d = tmp_path / "failed"
    d.mkdir()
    with pytest.raises(RuntimeError), ingest.NpyStreamWriter(d / "a.npy", a.shape[1:], expected_rows=6) as w:
        w.append(a)
        raise RuntimeError("disk full")
    assert str((d / "a.npy").resolve()) not in cache._WRITTEN


def test_ingest_records_the_frames_digest_it_computed_while_writing(tmp_path, monkeypatch):
    import hashlib

    from pipeline.io import cache

    frames = [texture_frame(i, (2 * VIEW[0], VIEW[1])) for i in range(8)]
    rec = Recording(id="h", layout="side-by-side", video=write_frames(tmp_path / "h.mkv", frames), rectified=True)
    reads = []
    real = cache.sha256_file
    monkeypatch.setattr(cache, "sha256_file", lambda p: reads.append(Path(p).name) or real(p))
    folder = ingest.ingest_recording(rec, (32, 16), progress=False)
    assert "frames.npy" not in reads
    recorded = cache.read_manifest(folder)["files"]["frames.npy"]
    assert recorded["sha256"] == hashlib.sha256((folder / "frames.npy").read_bytes()).hexdigest()


def test_rectified_recording_is_area_resized_exactly(tmp_path):
    frames = [texture_frame(i, (2 * VIEW[0], VIEW[1])) for i in range(12)]
    rec = Recording(id="r", layout="side-by-side", video=write_frames(tmp_path / "r.mkv", frames),
                    rectified=True, frame_range=(3, 10))
    folder = ingest.ingest_recording(rec, (32, 16), progress=False)
    got = np.load(folder / "frames.npy")
    assert got.shape == (7, 2, 16, 32, 3) and got.dtype == np.uint8
    for j, i in enumerate(range(3, 10)):
        for v, sl in enumerate((slice(0, VIEW[0]), slice(VIEW[0], None))):
            ref = cv2.resize(frames[i][:, sl], (32, 16), interpolation=cv2.INTER_AREA)
            np.testing.assert_array_equal(got[j, v], ref)
    m = cache.read_manifest(folder)
    assert m["frames"] == 7 and m["frame_start"] == 3 and m["has_gt"] is False
    rj = json.loads((folder / "rectification.json").read_text())
    assert rj["calibrated"] is False and rj["focal_px"] is None and rj["image_size"] == [32, 16]


@pytest.mark.parametrize("view,size,tol", [((64, 32), (32, 16), 0.5), ((128, 64), (32, 16), 2.5)])
def test_rectified_frames_match_opencv_reference(tmp_path, view, size, tol):
    """Against OpenCV from scratch: stereoRectify + float maps + remap at full size, then INTER_AREA.
    (64, 32) -> (32, 16) takes the full-size path, (128, 64) the 2x-supersampled grid."""
    frames = smooth_frames(6, view)
    c = demo_calibration(view, angle_deg=2.0, k1=-0.1)
    calib.write_calibration_yaml(tmp_path / "c.yaml", c)
    rec = Recording(id="c", layout="side-by-side", video=write_frames(tmp_path / "c.mkv", frames),
                    calibration=tmp_path / "c.yaml")
    got = np.load(ingest.ingest_recording(rec, size, progress=False) / "frames.npy")
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(c.K1, c.D1, c.K2, c.D2, view, c.R, c.T.reshape(3, 1),
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
    maps = [cv2.initUndistortRectifyMap(K, D, Rr, P, view, cv2.CV_32FC1)
            for K, D, Rr, P in ((c.K1, c.D1, R1, P1), (c.K2, c.D2, R2, P2))]
    err, err_unrect = [], []
    for f, g in zip(frames, got, strict=True):
        for v, raw in enumerate((f[:, : view[0]], f[:, view[0]:])):
            ref = cv2.resize(cv2.remap(raw, *maps[v], cv2.INTER_LINEAR), size, interpolation=cv2.INTER_AREA)
            unrect = cv2.resize(raw, size, interpolation=cv2.INTER_AREA)
            inner = (slice(2, -2), slice(2, -2))  # borders: constant-border handling differs
            err.append(np.abs(g[v].astype(int) - ref)[inner].mean())
            err_unrect.append(np.abs(unrect.astype(int) - ref)[inner].mean())
    assert np.mean(err) < tol, (np.mean(err), np.mean(err_unrect))
    assert np.mean(err_unrect) > 3 * max(np.mean(err), 1.0)  # the rectification really moved pixels


def test_rectification_json_triangulates_at_output_size(tmp_path):
    view, size = (128, 64), (32, 24)  # sx != sy on purpose
    c = demo_calibration(view, baseline_mm=4.0)
    rect = calib.compute_rectification(c, view)
    rj = ingest.scale_rectification(rect, view, size)
    sx, sy = size[0] / view[0], size[1] / view[1]
    # a 3D point in the rectified left camera, projected with OpenCV's rectified P1, P2 at full size
    X = np.array([3.0, -2.0, 40.0, 1.0])
    (xl, yl, wl), (xr, _, wr) = rect.P1 @ X, rect.P2 @ X
    xl, yl, xr = xl / wl, yl / wl, xr / wr
    d_full = xl - xr
    assert d_full > 0
    # the same point at the output size (pixel-centre convention), disparity scaled by sx
    xo, yo, do = (xl + 0.5) * sx - 0.5, (yl + 0.5) * sy - 0.5, d_full * sx
    h = np.asarray(rj["Q"]) @ [xo, yo, do, 1.0]
    np.testing.assert_allclose(h[:3] / h[3], X[:3], rtol=1e-6)
    assert rj["focal_px"] * rj["baseline_mm"] / do == pytest.approx(X[2], rel=1e-6)
    assert rj["baseline_mm"] == pytest.approx(np.linalg.norm(c.T), rel=1e-6)
    assert rj["full"]["focal_px"] == pytest.approx(rect.focal_px)
    x, y, w, hh = rj["valid_roi_left"]
    assert 0 <= x and 0 <= y and x + w <= size[0] and y + hh <= size[1] and w > 0 and hh > 0


def test_ground_truth_resized_nearest_and_scaled(tmp_path, monkeypatch):
    monkeypatch.setattr(ingest, "GT_CHUNK_BYTES", 20000)  # stream in blocks of 2 frames
    view, size, n = (96, 48), (32, 16), 10  # a 3x reduction: nearest pixel centres are 1, 4, 7, ...
    rng = np.random.default_rng(1)
    gt = {k: rng.integers(1, 60000, (n, view[1], view[0]), dtype=np.uint16) for k in ("left", "right")}
    for k in gt:
        gt[k][rng.random(gt[k].shape) < 0.2] = 0
    occ = rng.random((n, view[1], view[0])) < 0.3
    np.savez(tmp_path / "gt.npz", left=gt["left"], right=gt["right"], occ_left=occ, occ_right=~occ, scale=256)
    video = write_clip(tmp_path / "g.mkv", n, (2 * view[0], view[1]), lossless=True)
    rec = Recording(id="g", layout="side-by-side", video=video, rectified=True, frame_range=(2, 8),
                    ground_truth=tmp_path / "gt.npz")
    folder = ingest.ingest_recording(rec, size, progress=False)
    with np.load(folder / "gt.npz") as z:
        assert set(z.files) == {"left", "right", "occ_left", "occ_right"}
        for k in ("left", "right"):
            src = gt[k][2:8, 1::3, 1::3]
            exp = np.where(src == 0, np.nan, src / 256.0 * (32 / 96)).astype(np.float32)
            assert z[k].dtype == np.float32 and z[k].shape == (6, 16, 32)
            np.testing.assert_allclose(z[k], exp, rtol=1e-6)
        np.testing.assert_array_equal(z["occ_left"], occ[2:8, 1::3, 1::3])
        np.testing.assert_array_equal(z["occ_right"], ~occ[2:8, 1::3, 1::3])
    assert cache.read_manifest(folder)["has_gt"] is True


def test_depth_ground_truth_folder_becomes_disparity_f_b_over_z(tmp_path, isolated_cache):
    """A SCARED-style ground truth (a folder of per-frame float32 depth TIFFs in mm, or (H, W, 3) point maps X, Y,
    Z as tifffile stores them): gt.npz's left map is f B / Z of the rectification at the view size, resized nearest
    with the values scaled; invalid (0, NaN) depth is NaN; the right map is all NaN."""
    import tifffile

    view, size, n = (96, 48), (32, 16), 6
    rec = sbs_rec(tmp_path, frames=n, view=view, rid="d")
    rect = calib.compute_rectification(calib.load_calibration(rec.calibration), view, alpha=ingest.ALPHA)
    fb = rect.focal_px * rect.baseline_mm
    rng = np.random.default_rng(2)
    folder = tmp_path / "depth"
    folder.mkdir()
    depth = rng.uniform(40, 200, (n, view[1], view[0])).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0
    for k in range(n):
        xy = np.full_like(depth[k], 7.0)  # X, Y: anything but the depth
        tifffile.imwrite(folder / f"{k:06d}.tiff", depth[k] if k % 2 else np.dstack([xy, -xy, depth[k]]))
    entry = ingest.ingest_recording(replace(rec, ground_truth=folder), size, progress=False)
    with np.load(entry / "gt.npz") as z:
        src = depth[:, 1::3, 1::3]
        with np.errstate(divide="ignore"):
            exp = np.where(src > 0, fb / src * (32 / 96), np.nan).astype(np.float32)
        np.testing.assert_allclose(z["left"], exp, rtol=1e-5)
        assert np.isnan(z["right"]).all() and not z["occ_left"].any()
    assert cache.read_manifest(entry)["gt_kind"] == "depth"
    # too few files, and a file of another size: one error naming the folder / file, no entry
    (folder / "000005.tiff").unlink()
    with pytest.raises(SiamdepthError, match="holds 5 depth files") as e:
        ingest.ingest_recording(replace(rec, ground_truth=folder), (16, 8), progress=False)
    assert str(folder) in str(e.value)
    tifffile.imwrite(folder / "000005.tiff", np.zeros((4, 4), np.float32))
    tifffile.imwrite(folder / "000000.tiff", np.zeros((4, 4), np.float32))
    with pytest.raises(SiamdepthError, match="at the views' size 96x48") as e:
        ingest.ingest_recording(replace(rec, ground_truth=folder), (16, 8), progress=False)
    assert str(folder / "000000.tiff") in str(e.value)
    assert len(done_entries(isolated_cache)) == 1 and len(leftovers(isolated_cache)) == 1


def test_separate_layout_and_cache_keys(tmp_path, isolated_cache):
    frames = smooth_frames(8)
    left = write_frames(tmp_path / "l.mkv", [f[:, :64] for f in frames])
    right = write_frames(tmp_path / "r.mkv", [f[:, 64:] for f in frames])
    calib.write_calibration_yaml(tmp_path / "c.yaml", demo_calibration(VIEW))
    rec = Recording(id="s", layout="separate", video=left, right=right, calibration=tmp_path / "c.yaml")
    a = ingest.ingest_recording(rec, (32, 16), progress=False)
    logs = []
    assert ingest.ingest_recording(rec, (32, 16), progress=False, log=logs.append) == a
    assert "reused" in logs[0]
    assert a.name == ingest.ingest_key(rec, (32, 16))
    sbs = Recording(id="b", layout="side-by-side", video=write_frames(tmp_path / "b.mkv", frames),
                    calibration=tmp_path / "c.yaml")
    np.testing.assert_array_equal(np.load(a / "frames.npy"),
                                  np.load(ingest.ingest_recording(sbs, (32, 16), progress=False) / "frames.npy"))
    # any change of size, frame range or calibration content -> a new key
    keys = {a.name, ingest.ingest_recording(rec, (16, 8), progress=False).name}
    keys.add(ingest.ingest_recording(replace(rec, frame_range=(1, 5)), (32, 16),
                                     progress=False).name)
    calib.write_calibration_yaml(tmp_path / "c.yaml", demo_calibration(VIEW, baseline_mm=6.0))
    keys.add(ingest.ingest_recording(rec, (32, 16), progress=False).name)
    assert len(keys) == 4
    assert len(done_entries(isolated_cache)) == 5  # + the side-by-side one


# ----------------------------------------------------------------------------------------------
# bad input: one SiamdepthError naming the file, no cache entry


def _bad_inputs(tmp: Path):
    view = VIEW
    good_calib = tmp / "good.yaml"
    calib.write_calibration_yaml(good_calib, demo_calibration(view))

    def sbs(video, **kw):
        return Recording(id="x", layout="side-by-side", video=video, calibration=kw.pop("calibration", good_calib),
                         **kw)

    cases = {}
    cases["missing"] = (sbs(tmp / "nope.mkv"), tmp / "nope.mkv")
    (tmp / "empty.mkv").write_bytes(b"")
    cases["empty"] = (sbs(tmp / "empty.mkv"), tmp / "empty.mkv")
    (tmp / "text.mp4").write_text("this is not a video\n" * 50)
    cases["not-a-video"] = (sbs(tmp / "text.mp4"), tmp / "text.mp4")
    odd = write_clip(tmp / "odd.mkv", 4, (2 * view[0] + 1, view[1]), lossless=True)
    cases["odd-width"] = (sbs(odd), odd)
    full = write_clip(tmp / "full.mkv", 40, (2 * view[0], view[1]), lossless=True)
    data = full.read_bytes()
    (tmp / "trunc.mkv").write_bytes(data[: len(data) // 2])
    cases["truncated"] = (sbs(tmp / "trunc.mkv"), tmp / "trunc.mkv")
    l10 = write_clip(tmp / "l10.mkv", 10, view, layout="single", lossless=True)
    r14 = write_clip(tmp / "r14.mkv", 14, view, layout="single", lossless=True)
    cases["separate-lengths"] = (Recording(id="x", layout="separate", video=l10, right=r14, calibration=good_calib),
                                 l10)
    ok = write_clip(tmp / "ok.mkv", 6, (2 * view[0], view[1]), lossless=True)
    fs = cv2.FileStorage(str(tmp / "nokey.yaml"), cv2.FILE_STORAGE_WRITE)
    c = demo_calibration(view)
    for k, v in (("M1", c.K1), ("D1", c.D1.reshape(1, -1)), ("M2", c.K2), ("D2", c.D2.reshape(1, -1)),
                 ("R", c.R)):
        fs.write(k, v)
    fs.release()
    cases["calib-missing-key"] = (sbs(ok, calibration=tmp / "nokey.yaml"), tmp / "nokey.yaml")
    K = c.K1.copy()
    K[0, 0] = np.nan
    calib.write_calibration_yaml(tmp / "nan.yaml", calib.StereoCalibration(K, c.D1, c.K2, c.D2, c.R, c.T, view))
    cases["calib-nan"] = (sbs(ok, calibration=tmp / "nan.yaml"), tmp / "nan.yaml")
    np.savez(tmp / "badgt.npz", left=np.zeros((6, 5, 5), np.uint16), right=np.zeros((6, 5, 5), np.uint16))
    cases["gt-wrong-shape"] = (sbs(ok, ground_truth=tmp / "badgt.npz"), tmp / "badgt.npz")
    return cases


BAD = ["missing", "empty", "not-a-video", "odd-width", "truncated", "separate-lengths", "calib-missing-key",
       "calib-nan", "gt-wrong-shape"]


@pytest.mark.parametrize("case", BAD)
def test_bad_input_names_the_file_and_leaves_no_entry(tmp_path, isolated_cache, case):
    rec, path = _bad_inputs(tmp_path)[case]
    with pytest.raises(SiamdepthError) as e:
        ingest.ingest_recording(rec, (32, 16), progress=False)
    assert str(path) in str(e.value)
    assert not done_entries(isolated_cache) and not leftovers(isolated_cache)


def test_truncated_video_is_refused_above_max_damaged_and_ingested_below(tmp_path, isolated_cache):
    """Decision (shared with stereo_io): a truncated video's lost tail counts as damage; above --max-damaged the
    message gives the figure and the override, and the override ingests the readable part with true numbers."""
    rec, _ = _bad_inputs(tmp_path)["truncated"]
    with pytest.raises(SiamdepthError, match=r"(\d+) of 40 frames .* pass --max-damaged (0\.\d+)") as e:
        ingest.ingest_recording(rec, (32, 16), progress=False)
    need = float(e.value.args[0].rsplit("--max-damaged ", 1)[1].split()[0])
    with pytest.warns(UserWarning, match=r"of 40 frames .* could not be decoded"):
        ok = ingest.ingest_recording(rec, (32, 16), progress=False, max_damaged=need)
    m = cache.read_manifest(ok)
    n = m["frames"]
    assert m["damaged_frames"] == {"count": 40 - n, "expected": 40, "ranges": [[n, 39]]}
    np.testing.assert_array_equal(ingest.frame_numbers(ok), np.arange(n))
    with pytest.raises(SiamdepthError, match="more than --max-damaged 0.05"):  # the entry is checked on reuse
        ingest.ingest_recording(rec, (32, 16), progress=False)


def test_prefetch_forwards_errors_and_stops():
    def gen():
        yield 1
        yield 2
        raise SiamdepthError("boom", "f.mkv")

    it = threads.prefetch(gen(), depth=1)
    assert [next(it), next(it)] == [1, 2]
    with pytest.raises(SiamdepthError, match="boom"):
        next(it)
    endless = threads.prefetch(iter(range(10**9)), depth=2)
    assert next(endless) == 0
    endless.close()  # joins the producer thread without draining it


def _photometric_l1(pair: np.ndarray, disp: np.ndarray, occ: np.ndarray) -> float:
    """Mean |I_l - I_r(x - d, y)| over visible, in-frame pixels (the brief's reconstruction convention)."""
    L, R = pair[0].astype(np.float32), pair[1].astype(np.float32)
    h, w = disp.shape
    xs = (np.arange(w, dtype=np.float32)[None, :] - np.nan_to_num(disp)).astype(np.float32)
    ys = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)
    rec = cv2.remap(R, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    ok = ~occ & np.isfinite(disp) & (rec[..., 0] >= 0)
    ok[:2], ok[-2:], ok[:, :2], ok[:, -2:] = False, False, False, False
    return float(np.abs(rec - L)[ok].mean())


@pytest.mark.slow
def test_synthetic_ground_truth_aligns_with_ingested_frames(tmp_path):
    """End to end with the synthetic renderer (raw, distorted, unrectified videos with GT in the rectified
    frame): after rectify + resize, warping the right view by the resized GT reproduces the left view,
    better than with the GT shifted by half a pixel either way, and far better than with no disparity."""
    synth = pytest.importorskip("pipeline.synth")
    from pipeline.io.manifest import load_manifest

    m, _ = synth.generate(synth.SynthConfig(recordings=2, frames=3, size=(128, 64), seed=0), tmp_path / "s",
                          progress=False)
    for rec in load_manifest(m):
        folder = ingest.ingest_recording(rec, (64, 32), progress=False)
        frames = np.load(folder / "frames.npy")
        with np.load(folder / "gt.npz") as z:
            disp, occ = z["left"], z["occ_left"]
        err = {off: np.mean([_photometric_l1(frames[i], disp[i] + off, occ[i]) for i in range(len(frames))])
               for off in (-0.5, 0.0, 0.5)}
        zero = np.mean([_photometric_l1(frames[i], 0 * disp[i], occ[i]) for i in range(len(frames))])
        assert err[0.0] < min(err[-0.5], err[0.5]) and err[0.0] < 0.5 * zero, (rec.id, err, zero)


def test_image_folder_recording(tmp_path):
    """Hamlyn-style ``image01/`` + ``image02/`` folders, already rectified; odd per-view size."""
    rng = np.random.default_rng(2)
    views = rng.integers(0, 256, (2, 5, 31, 45, 3), dtype=np.uint8)
    for side, name in enumerate(("image01", "image02")):
        (tmp_path / name).mkdir()
        for i in range(5):
            cv2.imwrite(str(tmp_path / name / f"{i:010d}.png"), cv2.cvtColor(views[side, i], cv2.COLOR_RGB2BGR))
    rec = Recording(id="h", layout="frames", video=tmp_path / "image01", right=tmp_path / "image02", rectified=True)
    folder = ingest.ingest_recording(rec, (16, 8), progress=False)
    got = np.load(folder / "frames.npy")
    ref = np.stack([[cv2.resize(views[s, i], (16, 8), interpolation=cv2.INTER_AREA) for s in range(2)]
                    for i in range(5)])
    np.testing.assert_array_equal(got, ref)
    cv2.imwrite(str(tmp_path / "image02" / "0000000003.png"), cv2.cvtColor(views[0, 0], cv2.COLOR_RGB2BGR))
    assert ingest.ingest_recording(rec, (16, 8), progress=False) != folder  # content changed -> new key
