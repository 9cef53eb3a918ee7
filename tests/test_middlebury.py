"""The real clip from scikit-image's Middlebury Motorcycle pair (pipeline/middlebury.py)."""
from __future__ import annotations

import csv
import json
from dataclasses import asdict

import numpy as np
import pytest
import torch

from models.ssim import ssim
from models.stereo import StereoNet, StereoNetConfig
from models.warp import reconstruct_left, reconstruct_right
from pipeline import middlebury as mb
from pipeline.checkpoint import save_checkpoint
from pipeline.errors import SiamdepthError
from pipeline.io import cache
from pipeline.io.manifest import load_manifest

NAN = np.nan


def test_right_from_left_carries_a_constant_disparity():
    d = np.full((1, 10), 3.0, np.float32)
    r = mb.right_from_left(d)
    np.testing.assert_array_equal(r[0, :7], 3.0)  # left x = 3..9 land on right 0..6
    assert np.isnan(r[0, 7:]).all()  # nothing lands there


def test_right_from_left_interpolates_a_subpixel_disparity():
    d = np.full((2, 12), 2.5, np.float32)
    r = mb.right_from_left(d)
    np.testing.assert_allclose(r[:, :9], 2.5)  # right x is between left x + 2 and x + 3
    assert np.isnan(r[:, 9:]).all()  # left x = 11 lands at 8.5


def test_right_from_left_on_a_slope_is_the_closed_form():
    # d(x) = 1 + x / 4: left x lands at 3x / 4 - 1, so the right pixel xr sees x = 4 (xr + 1) / 3
    w = 40
    d = np.tile(1 + np.arange(w, dtype=np.float32) / 4, (2, 1))
    r = mb.right_from_left(d)
    xr = np.arange(w)
    reached = xr <= 0.75 * (w - 1) - 1
    np.testing.assert_allclose(r[0, reached], 1 + (xr[reached] + 1) / 3, rtol=0, atol=1e-5)
    assert np.isnan(r[:, ~reached]).all()


def test_right_from_left_keeps_the_nearer_surface_and_the_masks_mark_occlusions():
    # background 2 px at x = 0..5, foreground 5 px at x = 6..11
    d = np.array([[2, 2, 2, 2, 2, 2, 5, 5, 5, 5, 5, 5]], np.float32)
    r = mb.right_from_left(d)
    expect = np.array([[2, 5, 5, 5, 5, 5, 5, NAN, NAN, NAN, NAN, NAN]], np.float32)
    np.testing.assert_array_equal(r, expect)
    occ_l, occ_r = mb.occlusion_masks(d, r)
    # x = 0, 1 land outside the right frame; x = 3, 4, 5 land behind the foreground
    assert occ_l[0].tolist() == [True, True, False, True, True, True] + [False] * 6
    assert not occ_r.any()  # every right pixel with ground truth is seen in the left view


def test_masks_leave_unknown_pixels_alone():
    d = np.array([[NAN, 3, 3, 3, 3, 3]], np.float32)
    occ_l, _ = mb.occlusion_masks(d, mb.right_from_left(d))
    assert occ_l[0].tolist() == [False, True, True, False, False, False]


def test_offsets_stay_inside_the_pair_and_error_paths():
    o = mb.offsets(60)
    assert o.shape == (60, 2) and o.min() >= 0
    assert o[:, 0].max() <= 741 - mb.CROP[0] and o[:, 1].max() <= 500 - mb.CROP[1]
    assert len({tuple(x) for x in o}) > 50  # a pan: frames differ
    with pytest.raises(ValueError, match="frames"):
        mb.offsets(0)
    with pytest.raises(ValueError, match="larger"):
        mb.offsets(3, (600, 500))


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    out = tmp_path_factory.mktemp("mb") / "clip"
    root = tmp_path_factory.mktemp("mbcache")
    path, made = mb.generate(out, frames=3, store=cache.Cache(root))
    assert made
    return out, path


def _views(out, k):
    import cv2

    imgs = [cv2.imread(str(out / mb.RECORDING / v / f"{k:06d}.png"))[:, :, ::-1] for v in ("left", "right")]
    return [torch.from_numpy(np.ascontiguousarray(i)).permute(2, 0, 1)[None].float() / 255 for i in imgs]


def test_the_clip_ground_truth_reconstructs_each_frame_best_at_zero_offset(clip):
    out, _ = clip
    gt = np.load(out / mb.RECORDING / "gt_disparity.npz")
    assert gt["left"].shape == (3, mb.CROP[1], mb.CROP[0]) and int(gt["scale"]) == mb.GT_SCALE
    for k in (0, 2):
        left, right = _views(out, k)
        dl = torch.from_numpy(gt["left"][k].astype(np.float32) / mb.GT_SCALE)[None, None]
        dr = torch.from_numpy(gt["right"][k].astype(np.float32) / mb.GT_SCALE)[None, None]
        s_l = {o: float(ssim(left, reconstruct_left(right, dl + o))) for o in (-1, 0, 1)}
        s_r = {o: float(ssim(right, reconstruct_right(left, dr + o))) for o in (-1, 0, 1)}
        assert s_l[0] > max(s_l[-1], s_l[1]) + 0.05, s_l
        assert s_r[0] > max(s_r[-1], s_r[1]) + 0.05, s_r


def test_the_clip_maps_agree_off_occlusions(clip):
    out, _ = clip
    gt = np.load(out / mb.RECORDING / "gt_disparity.npz")
    dl = np.where(gt["left"][1] > 0, gt["left"][1] / mb.GT_SCALE, np.nan)
    dr = np.where(gt["right"][1] > 0, gt["right"][1] / mb.GT_SCALE, np.nan)
    h, w = dl.shape
    xs = np.round(np.arange(w)[None, :] - np.nan_to_num(dl)).astype(int)
    seen = np.isfinite(dl) & ~gt["occ_left"][1] & (xs >= 0)
    there = dr[np.arange(h)[:, None], np.clip(xs, 0, w - 1)]
    ok = np.isfinite(there) & seen
    assert ok.sum() > 0.8 * seen.sum()
    assert np.mean(np.abs(there[ok] - dl[ok]) < 1) > 0.98


def test_generate_writes_a_test_recording_and_a_rerun_does_nothing(clip, tmp_path):
    out, path = clip
    recs = load_manifest(path)
    assert [(r.id, r.layout, r.split, r.rectified) for r in recs] == [("motorcycle", "frames", "test", True)]
    assert recs[0].ground_truth.is_file() and len(list(recs[0].video.iterdir())) == 3
    assert json.loads((out / mb.RECORDING / mb.MARKER).read_text())["key"] == mb.clip_stage(3).key
    assert mb.generate(out, frames=3) == (path, False)
    stranger = tmp_path / "mine"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    with pytest.raises(SiamdepthError, match="refusing"):
        mb.generate(stranger, frames=2)
    assert (stranger / "notes.txt").read_text() == "mine"
    assert not mb.clip_stage(2, cache.Cache.resolve()).folder.exists()  # refused before any work
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(SiamdepthError, match="cannot create the output folder"):
        mb.generate(afile / "sub", frames=2)


def test_a_killed_export_is_cleaned_up_and_the_clip_reused(tmp_path, isolated_cache):
    out = tmp_path / "mb"
    path, made = mb.generate(out, frames=2)
    entry = mb.clip_stage(2, cache.Cache.resolve()).folder
    stamp = (entry / "gt_disparity.npz").stat().st_mtime_ns
    # killed after the export, before the manifest; and an export's leftover beside it
    path.unlink()
    (out / f".{mb.RECORDING}.tmp-dead").mkdir()
    (out / f".{mb.MANIFEST_NAME}.dead.tmp").write_text("half")
    assert mb.generate(out, frames=2) == (path, True)
    assert sorted(p.name for p in out.iterdir() if p.name != mb.LOCK_NAME) == [mb.MANIFEST_NAME, mb.RECORDING]
    assert (entry / "gt_disparity.npz").stat().st_mtime_ns == stamp  # the cache entry reused, not rendered
    assert mb.generate(out, frames=2) == (path, False)


def test_cli_writes_the_clip_and_eval_scores_its_ground_truth(run_cli, tmp_path, isolated_cache):
    out = tmp_path / "mb"
    r = run_cli("middlebury", "--out", str(out), "--frames", "2")
    assert r.exit_code == 0, r.output
    assert r.stdout.strip().splitlines()[-1] == str(out / mb.MANIFEST_NAME)
    r = run_cli("middlebury", "--out", str(out), "--frames", "2")
    assert r.exit_code == 0 and "nothing to do" in r.stdout
    # the clip is an input infer and eval accept: rectified image folders with ground truth
    r = run_cli("eval", "--manifest", str(out / mb.MANIFEST_NAME), "--methods", "SGBM,GT", "--out", str(tmp_path / "ev"))
    assert r.exit_code == 0, r.output
    with open(tmp_path / "ev" / "table2.csv") as fh:
        rows = {row["method"]: row for row in csv.DictReader(fh)}
    assert float(rows["ground truth"]["epe_px"]) == pytest.approx(0.0, abs=1e-6)
    assert 0.0 < float(rows["SGBM"]["epe_px"]) < 3.0  # SGBM sees this scene (1.04 px on the 60-frame clip)
    # `make eval-middlebury`'s --latest: the latest training runs' best.pt
    run = isolated_cache / "train" / "somekey"
    run.mkdir(parents=True)
    net = StereoNet(StereoNetConfig(arch="siamese", width=0.125)).eval()
    save_checkpoint(run / "best.pt", model=net, epoch=1, config={"name": "tiny", "model": asdict(net.cfg),
                                                                  "size": [64, 32]})
    (run / "manifest.json").write_text(json.dumps({"stage": "train", "arch": "siamese"}))
    cache.Cache.resolve().write_latest("train", run, "latest-siamese")
    r = run_cli("eval", "--manifest", str(out / mb.MANIFEST_NAME), "--latest", "--methods", "nets",
                "--out", str(tmp_path / "ev2"))
    assert r.exit_code == 0, r.output
    with open(tmp_path / "ev2" / "table2.csv") as fh:
        assert [row["method"] for row in csv.DictReader(fh) if row["source"] == "measured"] == ["Siamese-w0.125"]


def test_a_missing_source_file_is_one_clear_error(tmp_path, monkeypatch, run_cli):
    monkeypatch.setattr(mb, "source_files", lambda: [tmp_path / "motorcycle_left.png"])
    r = run_cli("middlebury", "--out", str(tmp_path / "mb"))
    assert r.exit_code == 1 and "motorcycle_left.png" in r.output and "missing" in r.output
    assert "Traceback" not in r.output and not (tmp_path / "mb").exists()
