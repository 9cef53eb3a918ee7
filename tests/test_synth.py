"""Synthetic recordings: ground-truth consistency, geometry, determinism, the stage (cache entries exported
into the set folder: reuse, killed runs, changed settings, hardlinks), manifest, CLI."""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline import synth
from pipeline.errors import SiamdepthError
from pipeline.io import cache, calib, manifest, video

REPO = Path(__file__).resolve().parents[1]
TINY = synth.SynthConfig(recordings=2, frames=3, size=(64, 32), seed=5)


def _scene(cfg: synth.SynthConfig, index: int) -> synth.Scene:
    spec = synth.recording_specs(cfg)[index]
    return synth.build_scene(synth.draw_scene_params(cfg, spec))


def _warp(src: np.ndarray, disp: np.ndarray, sign: float) -> np.ndarray:
    """Sample ``src`` at ``(x + sign * disp, y)`` (OpenCV, linear)."""
    h, w = disp.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(src.astype(np.float32), xs + sign * disp, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _files(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != ".synth.lock"}


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    with pytest.MonkeyPatch.context() as mp:  # built before the per-test cache root: give it its own
        mp.setenv(cache.ENV_CACHE, str(root / "cache"))
        synth.generate(TINY, root / "set", progress=False, jobs=1)
    return root / "set"


def _entries(root: Path) -> tuple[list[str], list[str]]:
    """Done entries and temporary folders of the synth stage under the cache ``root``."""
    d = root / synth.STAGE
    names = sorted(p.name for p in d.iterdir() if p.is_dir()) if d.is_dir() else []
    return [n for n in names if not n.startswith(".")], [n for n in names if n.startswith(".")]


# --- ground truth ---------------------------------------------------------------------------------
@pytest.mark.parametrize("index", [0, 1])  # 1 = the test recording, with the instrument
def test_gt_disparity_warps_right_view_onto_left(index):
    """Without specular (the only view-dependent shading) and noise, warping the ideal right view by the
    left GT disparity reproduces the ideal left view except at occlusions, and vice versa."""
    cfg = synth.SynthConfig(recordings=2, frames=4, size=(128, 64), seed=3)
    scene = _scene(cfg, index)
    for frame in (0, 3):
        r = synth.render_ideal_pair(scene, frame, specular=False)
        left, right = r["left"] / 255.0, r["right"] / 255.0
        for img, other, disp, occ, sign in ((left, right, r["disp_left"], r["occ_left"], -1.0),
                                            (right, left, r["disp_right"], r["occ_right"], 1.0)):
            err = np.abs(_warp(other, disp, sign) - img).mean(-1)
            assert err[~occ].mean() < 2 / 255, err[~occ].mean() * 255
            # a wrong disparity (shifted by one pixel) does not reproduce the view
            err_wrong = np.abs(_warp(other, disp + 1.0, sign) - img).mean(-1)
            assert err_wrong[~occ].mean() > 3 * err[~occ].mean()
            if index == 1:  # the instrument occludes tissue: there the warp shows something else
                inside = occ.copy()
                inside[:, :8] = inside[:, -8:] = False  # leave out the out-of-frame bands at the borders
                assert inside.sum() > 20
                assert err[inside].mean() > 5 * err[~occ].mean()
        assert np.all(r["disp_left"] > 0) and np.all(np.isfinite(r["disp_left"]))
        # disparity is f * B / Z
        np.testing.assert_allclose(r["disp_left"], scene.f * scene.baseline / r["depth_left"], rtol=1e-5)


def test_specular_is_view_dependent():
    scene = _scene(synth.SynthConfig(recordings=2, frames=2, size=(128, 64), seed=3), 1)
    spec = synth.render_ideal_pair(scene, 0, specular=True)
    flat = synth.render_ideal_pair(scene, 0, specular=False)
    assert (spec["left"].astype(int) - flat["left"]).max() > 40  # highlights exist
    assert np.array_equal(spec["disp_left"], flat["disp_left"])


def test_gt_file_matches_renderer(tiny_set):
    scene = _scene(TINY, 1)
    with np.load(tiny_set / "synth01" / "gt_disparity.npz") as z:
        assert set(z.files) == {"left", "right", "occ_left", "occ_right", "scale"}
        assert int(z["scale"]) == synth.GT_SCALE == 64
        w, h = TINY.size
        for k in ("left", "right"):
            assert z[k].dtype == np.uint16 and z[k].shape == (TINY.frames, h, w)
            assert z[k].min() > 0  # every pixel is valid
        assert z["occ_left"].dtype == bool and z["occ_left"].shape == (TINY.frames, h, w)
        r = synth.render_ideal_pair(scene, 2)
        np.testing.assert_array_equal(z["left"][2], np.round(r["disp_left"] * synth.GT_SCALE).astype(np.uint16))
        np.testing.assert_array_equal(z["occ_right"][2], r["occ_right"])


# --- geometry ---------------------------------------------------------------------------------------
def test_calibration_is_a_realistic_endoscope():
    for seed in range(40):
        c = synth.params._draw_camera(np.random.default_rng(seed), (384, 192))
        K1, K2, T, R = np.array(c["K1"]), np.array(c["K2"]), np.array(c["T"]), np.array(c["R"])
        assert 4.0 <= np.linalg.norm(T) <= 6.0 and T[0] < 0
        assert 300 <= K1[0, 0] <= 400 and 300 <= K2[0, 0] <= 400 and not np.allclose(K1, K2)
        angle = np.rad2deg(np.linalg.norm(cv2.Rodrigues(R)[0]))
        assert 0.5 <= angle <= 1.5
        assert -0.3 <= c["D1"][0] <= -0.1 and -0.3 <= c["D2"][0] <= -0.1
        calib.check_calibration(calib.StereoCalibration(K1, np.array(c["D1"]), K2, np.array(c["D2"]), R, T))


def test_written_calibration_and_depth_range(tiny_set):
    for spec in synth.recording_specs(TINY):
        folder = tiny_set / spec.id
        cal = calib.load_calibration(folder / "calib.yaml")
        assert cal.image_size == TINY.size and cal.T[0] < 0 and 4 <= cal.baseline_mm <= 6
        rect = calib.compute_rectification(cal, TINY.size, alpha=0.0)
        info = json.loads((folder / "scene.json").read_text())
        assert info["rectified"]["focal_px"] == pytest.approx(rect.focal_px)
        assert info["rectified"]["baseline_mm"] == pytest.approx(rect.baseline_mm)
        lo, hi = info["depth_range_mm"]
        assert synth.DEPTH_RANGE_MM[0] <= lo < hi <= synth.DEPTH_RANGE_MM[1]
        with np.load(folder / "gt_disparity.npz") as z:
            depth = rect.focal_px * rect.baseline_mm / (z["left"] / float(z["scale"]))
        assert synth.DEPTH_RANGE_MM[0] <= depth.min() and depth.max() <= synth.DEPTH_RANGE_MM[1]


def test_raw_video_is_not_rectified(tmp_path):
    """Rectifying the written (distorted, rotated) video with its calibration gives the ideal rectified
    render back; the raw frames themselves do not match it (phenomena off: the geometry of the file alone)."""
    cfg = synth.SynthConfig(recordings=2, frames=3, size=(160, 80), seed=11, levels=("off", "off"))
    spec = synth.recording_specs(cfg)[0]
    assert spec.layout == "side-by-side"
    synth.write_recording(cfg, spec, tmp_path, noise=False, vignette=False)
    cal = calib.read_calibration(tmp_path / "calib.yaml")
    rect = calib.compute_rectification(cal, cfg.size, alpha=0.0)
    frames = list(video.iter_frames(tmp_path / "stereo.mp4"))
    assert len(frames) == cfg.frames and frames[0].shape == (80, 320, 3)
    scene = _scene(cfg, 0)
    w = cfg.size[0]
    inner = (slice(6, -6), slice(6, -6))

    def band_ncc(a, b):  # correlation of band-passed grey images: sensitive to pixel shifts
        a, b = (cv2.GaussianBlur(g, (0, 0), 1.0) - cv2.GaussianBlur(g, (0, 0), 3.0)
                for g in (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float32) for x in (a, b)))
        a, b = a[inner] - a[inner].mean(), b[inner] - b[inner].mean()
        return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))

    for i in (0, 2):
        raw_l, raw_r = frames[i][:, :w], frames[i][:, w:]
        rl, rr = calib.rectify_pair(raw_l, raw_r, rect)
        ideal = synth.render_ideal_pair(scene, i)
        for got, raw, want in ((rl, raw_l, ideal["left"]), (rr, raw_r, ideal["right"])):
            err = np.abs(got.astype(float) - want)[inner].mean()
            err_raw = np.abs(raw.astype(float) - want)[inner].mean()
            psnr = cv2.PSNR(np.ascontiguousarray(got[inner]), np.ascontiguousarray(want[inner]))
            assert err < 4.0 and psnr > 30, (err, psnr)  # H.264 + two resamplings
            assert err_raw > 1.5 * err, (err_raw, err)
            assert band_ncc(got, want) > 0.93 and band_ncc(raw, want) < band_ncc(got, want) - 0.1


# --- determinism, atomic writes --------------------------------------------------------------------
@pytest.mark.slow  # parallel (spawned) processes
def test_same_seed_same_files_different_seed_differs(tiny_set, tmp_path):
    again = tmp_path / "again"
    synth.generate(TINY, again, progress=False, jobs=2)  # parallel processes: same bytes
    assert _files(again) == _files(tiny_set)
    other = synth.SynthConfig(recordings=2, frames=3, size=(64, 32), seed=6)
    synth.generate(other, tmp_path / "other", progress=False, jobs=1)
    a, b = _files(tiny_set), _files(tmp_path / "other")
    for name in ("synth00/stereo.mp4", "synth00/gt_disparity.npz", "synth00/calib.yaml"):
        assert a[name] != b[name]


def test_complete_set_is_kept_and_killed_run_resumes(tmp_path, monkeypatch, isolated_cache):
    out = tmp_path / "set"
    real = synth.write.write_recording
    rendered = []

    def dies_on_second(cfg, spec, folder, **kw):
        rendered.append(spec.id)
        if spec.index == 1:
            (folder / "stereo.mp4").write_bytes(b"half")
            raise KeyboardInterrupt  # as if killed mid-recording
        return real(cfg, spec, folder, **kw)

    monkeypatch.setattr(synth.write, "write_recording", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        synth.generate(TINY, out, progress=False)
    assert (out / "synth00" / "scene.json").is_file()  # finished and exported before the kill
    assert not (out / "synth01").exists() and not list(out.glob(".synth01.*"))
    assert not (out / synth.DONE_NAME).exists() and not (out / synth.MANIFEST_NAME).exists()
    assert not synth.is_complete(TINY, out)
    done, temporary = _entries(isolated_cache)
    assert done == [synth.recording_stage(TINY, synth.recording_specs(TINY)[0]).key] and not temporary
    first = (out / "synth00" / "stereo.mp4").stat().st_mtime_ns

    rendered.clear()
    monkeypatch.setattr(synth.write, "write_recording",
                        lambda cfg, spec, folder, **kw: rendered.append(spec.id) or real(cfg, spec, folder, **kw))
    _, made = synth.generate(TINY, out, progress=False)
    assert made and synth.is_complete(TINY, out) and rendered == ["synth01"]  # the finished one is reused
    assert (out / "synth00" / "stereo.mp4").stat().st_mtime_ns == first
    rendered.clear()
    _, made = synth.generate(TINY, out, progress=False)
    assert not made and not rendered  # an identical rerun does nothing
    # other settings: not complete any more
    assert not synth.is_complete(synth.SynthConfig(recordings=2, frames=4, size=(64, 32), seed=5), out)


def test_set_folder_hardlinks_the_cache_entries(tmp_path, monkeypatch, isolated_cache):
    out = tmp_path / "set"
    synth.generate(TINY, out, progress=False)
    spec = synth.recording_specs(TINY)[1]
    entry = synth.recording_stage(TINY, spec, cache.Cache.resolve()).folder
    assert cache.read_manifest(entry)["recording"] == spec.id
    for name in synth.write.recording_files(spec):
        linked, cached = (out / spec.id / name).stat(), (entry / name).stat()
        assert linked.st_ino == cached.st_ino and cached.st_nlink == 2  # one copy on disk
    assert not (out / spec.id / "manifest.json").exists()
    # the set folder deleted: exported again from the cache, nothing rendered
    rendered = []
    monkeypatch.setattr(synth.write, "write_recording", lambda *a, **k: rendered.append(a))
    import shutil
    shutil.rmtree(out)
    _, made = synth.generate(TINY, out, progress=False)
    assert made and not rendered and synth.is_complete(TINY, out)


def test_changed_setting_renders_only_what_depends_on_it(tmp_path, monkeypatch, isolated_cache):
    out = tmp_path / "set"
    synth.generate(TINY, out, progress=False)
    real, rendered = synth.write.write_recording, []
    monkeypatch.setattr(synth.write, "write_recording",
                        lambda cfg, spec, folder, **kw: rendered.append(spec.id) or real(cfg, spec, folder, **kw))
    more = synth.SynthConfig(recordings=3, frames=3, size=(64, 32), seed=5)  # synth00 keeps its spec
    assert synth.recording_specs(more)[0] == synth.recording_specs(TINY)[0]
    _, made = synth.generate(more, out, progress=False)
    assert made and rendered == ["synth01", "synth02"] and synth.is_complete(more, out)
    assert [r.split for r in manifest.load_manifest(out / "synthetic.toml")] == ["train", "train", "test"]
    rendered.clear()
    _, made = synth.generate(TINY, out, progress=False)  # back: both entries are in the cache
    assert made and not rendered and synth.is_complete(TINY, out)
    assert len(_entries(isolated_cache)[0]) == 4


def test_train_frames_shortens_only_the_training_recordings(tmp_path, monkeypatch, isolated_cache):
    """``train_frames`` renders the training recordings shorter and leaves the test recording (its files and
    cache key) as it was; unset, the keys are those of ``frames`` alone (the default set keeps its keys)."""
    out = tmp_path / "set"
    synth.generate(TINY, out, progress=False)
    real, rendered = synth.write.write_recording, []
    monkeypatch.setattr(synth.write, "write_recording",
                        lambda cfg, spec, folder, **kw: rendered.append(spec.id) or real(cfg, spec, folder, **kw))
    short = dataclasses.replace(TINY, train_frames=2)
    train, test = synth.recording_specs(short)
    assert synth.write.recording_stage(short, test).key == synth.write.recording_stage(TINY, test).key
    assert synth.write.recording_stage(short, train).key != synth.write.recording_stage(TINY, train).key
    _, made = synth.generate(short, out, progress=False)
    assert made and rendered == ["synth00"]
    frames = {r.id: sum(1 for _ in video.iter_frames(r.video)) for r in manifest.load_manifest(out / "synthetic.toml")}
    assert frames == {"synth00": 2, "synth01": 3}
    assert json.loads((out / "synth00" / "scene.json").read_text())["frames"] == 2
    with np.load(out / "synth00" / "gt_disparity.npz") as gt:
        assert gt["left"].shape[0] == 2
    assert "3 frames (2 per training recording)" in (out / "synthetic.toml").read_text()
    with pytest.raises(ValueError, match="train_frames must be >= 1"):
        dataclasses.replace(TINY, train_frames=0)


def test_recording_folder_holding_a_users_file_is_refused(tmp_path, isolated_cache):
    out = tmp_path / "set"
    (out / "synth00").mkdir(parents=True)
    (out / "synth00" / "notes.txt").write_text("mine")
    with pytest.raises(SiamdepthError, match="notes.txt"):
        synth.generate(TINY, out, progress=False)
    assert (out / "synth00" / "notes.txt").read_text() == "mine" and not (out / synth.DONE_NAME).exists()


# --- manifests ---------------------------------------------------------------------------------------
def test_committed_manifest_is_the_generators_default():
    committed = REPO / "data_manifests" / "synthetic.toml"
    assert committed.read_text() == synth.default_manifest_text()
    recs = manifest.load_manifest(committed)
    assert [r.id for r in recs] == [f"synth{i:02d}" for i in range(29)]
    # synth00-07 and 13-28 train, synth08 the clean test recording, synth10 the hard one, synth09, 11, 12 val
    assert [r.split for r in recs] == ["train"] * 8 + ["test", "val", "test", "val", "val"] + ["train"] * 16
    assert {r.layout for r in recs} == {"side-by-side", "top-bottom", "separate"}
    assert recs[0].video == (REPO / "data/synthetic/synth00/stereo.mp4").resolve()
    specs = synth.recording_specs(synth.DEFAULT)
    assert specs[8].instrument and specs[8].layout == "side-by-side" and specs[9].instrument


def test_default_keeps_the_13_recording_sets_test_and_validation_recordings():
    """The default set's test and validation recordings are those of the 13 x 300 set before it: the same
    specs, hence the same cache keys (every earlier test figure was measured on these files)."""
    before = synth.SynthConfig(recordings=13, val=1, splits=("train",) * 8 + ("test", "val", "test", "val", "val"),
                               levels=("moderate",) * 8 + ("off", "moderate", "strong", "moderate", "moderate"))
    old, new = synth.recording_specs(before), synth.recording_specs(synth.DEFAULT)
    for i in range(8, 13):
        assert new[i] == old[i]
        assert synth.recording_stage(synth.DEFAULT, new[i]).key == synth.recording_stage(before, old[i]).key
    assert synth.recording_stage(synth.DEFAULT, new[0]).key != synth.recording_stage(before, old[0]).key  # 100 frames


def test_validation_recordings_come_last_and_leave_the_others_alone():
    """Adding validation recordings keeps every other recording's spec (so their files and cache keys), and
    a set too small for them is refused."""
    plain = synth.recording_specs(synth.SynthConfig(recordings=4))
    with_val = synth.recording_specs(synth.SynthConfig(recordings=6, val=2))
    assert [s.split for s in plain] == ["train"] * 3 + ["test"]
    assert [s.split for s in with_val] == ["train"] * 3 + ["test", "val", "val"]
    assert with_val[:4] == plain
    with pytest.raises(ValueError, match="at least 4 recordings"):
        synth.SynthConfig(recordings=3, val=2)


def test_set_manifest_loads_and_points_at_files(tiny_set):
    recs = manifest.load_manifest(tiny_set / "synthetic.toml")
    assert [r.split for r in recs] == ["train", "test"]
    for r in recs:
        for path in (r.video, r.right, r.calibration, r.ground_truth):
            assert path is None or path.is_file()
        w, h = TINY.size
        info = video.probe(r.video)
        assert (info.width, info.height) == {"side-by-side": (2 * w, h), "top-bottom": (w, 2 * h),
                                             "separate": (w, h)}[r.layout]
        assert info.fps == pytest.approx(25)


# --- CLI ---------------------------------------------------------------------------------------------
def test_cli_synth(run_cli, tmp_path):
    res = run_cli("synth", "--help")
    assert res.exit_code == 0 and "--default" in res.output and "--size" in res.output
    out = tmp_path / "set"
    args = ("synth", "--out", str(out), "--recordings", "3", "--frames", "2", "--size", "64x32", "--jobs", "1")
    res = run_cli(*args)
    assert res.exit_code == 0, res.output
    assert str(out / "synthetic.toml") in res.output.splitlines()  # stdout's last line (stderr follows)
    recs = manifest.load_manifest(out / "synthetic.toml")
    # custom sets keep one validation recording (after the test one) where there is room for it
    assert [(r.layout, r.split) for r in recs] == [("side-by-side", "train"), ("side-by-side", "test"),
                                                   ("separate", "val")]
    assert recs[1].calibration.is_file()
    res = run_cli(*args)
    assert res.exit_code == 0 and "already complete" in res.output
    res = run_cli("synth", "--out", str(tmp_path / "plain"), "--recordings", "3", "--frames", "2", "--size", "64x32",
                  "--jobs", "1", "--val-recordings", "0")
    assert res.exit_code == 0, res.output
    recs = manifest.load_manifest(tmp_path / "plain" / "synthetic.toml")
    assert [r.split for r in recs] == ["train", "train", "test"]
    res = run_cli("synth", "--out", str(tmp_path / "bad"), "--recordings", "3", "--val-recordings", "2")
    assert res.exit_code != 0 and "at least 4 recordings" in res.output and not (tmp_path / "bad").exists()


def test_cli_synth_default_is_the_default_set(run_cli, tmp_path, monkeypatch):
    """``--default`` renders ``synth.DEFAULT`` itself (its explicit splits and phenomena levels)."""
    got = []
    monkeypatch.setattr(synth, "generate", lambda cfg, out, **kw: got.append(cfg) or (Path(out) / "m.toml", True))
    res = run_cli("synth", "--default", "--out", str(tmp_path / "set"))
    assert res.exit_code == 0, res.output
    assert got == [synth.DEFAULT]
    specs = synth.recording_specs(got[0])
    assert (specs[8].split, specs[8].phenomena, specs[10].split, specs[10].phenomena) == ("test", "off", "test", "strong")


@pytest.mark.parametrize("args, code, text", [
    (("--default", "--seed", "2"), 1, "--default fixes all settings"),
    (("--size", "65x32"), 1, "even"),
    (("--size", "abc"), 1, "WIDTHxHEIGHT"),
    (("--frames", "0"), 1, "--frames"),
])
def test_cli_synth_bad_options(run_cli, tmp_path, args, code, text):
    res = run_cli("synth", "--out", str(tmp_path / "x"), *args)
    assert res.exit_code == code and text in res.output
    assert not (tmp_path / "x").exists()


def test_cli_synth_out_is_a_file(run_cli, tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    res = run_cli("synth", "--out", str(f), "--recordings", "1", "--frames", "1", "--size", "64x32")
    assert res.exit_code == 1
    assert res.output.strip() == f"error: {f}: exists and is not a folder"


def test_remap_of_point_lists_matches_opencv_grid():
    img = np.random.default_rng(0).random((50, 70)).astype(np.float32)
    rng = np.random.default_rng(1)
    mx, my = rng.uniform(-2, 72, 40000).astype(np.float32), rng.uniform(-2, 52, 40000).astype(np.float32)
    flat = synth.render._remap(img, mx, my)  # a flat list of points (laid out in rows internally)
    ref = cv2.remap(img, mx.reshape(200, 200), my.reshape(200, 200), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE).ravel()
    np.testing.assert_array_equal(flat, ref)
