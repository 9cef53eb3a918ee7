"""Rectification against known geometry, resize/scale helpers, and the ``siamdepth rectify`` command."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipeline.io import calib
from pipeline.io.stereo_io import load_rectification
from pipeline.io.video import VideoWriter, iter_frames
from pipeline.stages.rectify import (
    draw_preview,
    rectification_q,
    rectification_record,
    resize_pair,
    scale_rectification,
)

W, H, DISP = 256, 192, 8.0


def texture(w: int, h: int, seed: int = 0) -> np.ndarray:
    """Multi-scale random blobs: plenty of SIFT features, no repeated structure."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w, 3), np.float32)
    for cell in (4, 8, 16, 32):
        small = rng.random((h // cell + 2, w // cell + 2, 3)).astype(np.float32)
        acc += cv2.resize(small, (w + 2 * cell, h + 2 * cell), interpolation=cv2.INTER_CUBIC)[cell:cell + h,
                                                                                            cell:cell + w]
    acc -= acc.min()
    return (255 * acc / acc.max()).astype(np.uint8)


def known_calibration(size=(W, H)) -> calib.StereoCalibration:
    K1 = np.array([[220.0, 0, 131.0], [0, 221.0, 94.0], [0, 0, 1]])
    K2 = np.array([[224.0, 0, 125.0], [0, 223.5, 90.0], [0, 0, 1]])
    D1 = np.array([-0.12, 0.03, 0.001, -0.0015, 0.0])
    D2 = np.array([-0.10, 0.02, -0.001, 0.001, 0.0])
    R = cv2.Rodrigues(np.array([0.03, 0.02, -0.015]))[0]  # ~2 degrees, mostly a tilt: rows move apart
    T = np.array([-5.0, 0.3, 0.2])
    return calib.StereoCalibration(K1, D1, K2, D2, R, T, size)


def unrectify(img: np.ndarray, K, D, Ri, Pi) -> np.ndarray:
    """What the raw (distorted, unrotated) camera sees of a rectified image: for every raw pixel, its
    rectified position via ``cv2.undistortPoints`` iterated to convergence (the inverse of
    ``initUndistortRectifyMap``)."""
    h, w = img.shape[:2]
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([xs, ys], -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-10)
    und = cv2.undistortPoints(pts, K, D, None, Ri, np.ascontiguousarray(Pi[:, :3]), crit)
    m = und.reshape(h, w, 2).astype(np.float32)
    return cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def synthetic_raw_pair(c: calib.StereoCalibration, seed: int = 0, shift: int = 0):
    """A rectified pair with constant disparity DISP (left x seen in the right view at x - DISP), taken back
    through the known calibration to raw camera images."""
    d = int(DISP)
    tex = texture(W + d + 8, H, seed)
    left_r, right_r = tex[:, shift:shift + W], tex[:, shift + d:shift + d + W]
    rect = calib.compute_rectification(c, (W, H), alpha=0.0)
    raw_l = unrectify(left_r, c.K1, c.D1, rect.R1, rect.P1)
    raw_r = unrectify(right_r, c.K2, c.D2, rect.R2, rect.P2)
    return (raw_l, raw_r), (left_r, right_r)


def matched_offsets(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(N, 2) array of ``right_xy - left_xy`` for ratio-tested, cross-checked SIFT matches."""
    sift = cv2.SIFT_create()
    kl, dl = sift.detectAndCompute(cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), None)
    kr, dr = sift.detectAndCompute(cv2.cvtColor(right, cv2.COLOR_RGB2GRAY), None)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    out = []
    for m, n in bf.knnMatch(dl, dr, k=2):
        if m.distance < 0.7 * n.distance:
            out.append(np.subtract(kr[m.trainIdx].pt, kl[m.queryIdx].pt))
    return np.array(out)


def test_known_geometry_rows_line_up(tmp_path):
    c = known_calibration()
    calib.write_calibration_yaml(tmp_path / "calib.yaml", c)
    (raw_l, raw_r), _ = synthetic_raw_pair(c)
    before = matched_offsets(raw_l, raw_r)
    rect = load_rectification(tmp_path / "calib.yaml", (W, H), rectified=False)
    left, right = calib.rectify_pair(raw_l, raw_r, rect)
    after = matched_offsets(left, right)
    assert len(before) > 50 and len(after) > 50
    dy_before, dy_after = np.median(np.abs(before[:, 1])), np.median(np.abs(after[:, 1]))
    assert dy_before > 3.0, dy_before
    assert dy_after < 0.25, dy_after
    # and the disparity has the contract's sign: left x seen in the right view at x - DISP
    assert np.median(-after[:, 0]) == pytest.approx(DISP, abs=0.3)


def test_q_matches_opencv_and_scaling_keeps_metric_geometry():
    c = known_calibration()
    rect = calib.compute_rectification(c, (W, H), alpha=0.0)
    np.testing.assert_allclose(rectification_q(rect.P1, rect.P2), rect.Q, rtol=1e-6, atol=1e-6)
    X = np.array([[3.0, -2.0, 60.0], [-10.0, 7.0, 45.0], [0.5, 0.5, 80.0]])  # mm, rectified left frame
    for size in ((W, H), (128, 96), (192, 96)):  # 192x96: anisotropic, as in the paper
        s = scale_rectification(rect, size)
        hom = np.hstack([X, np.ones((3, 1))])
        pl, pr = (s.P1 @ hom.T).T, (s.P2 @ hom.T).T
        xl, xr = pl[:, :2] / pl[:, 2:], pr[:, :2] / pr[:, 2:]
        np.testing.assert_allclose(xl[:, 1], xr[:, 1], atol=1e-9)  # still rectified
        d = xl[:, 0] - xr[:, 0]
        assert np.all(d > 0)
        back = cv2.perspectiveTransform(np.column_stack([xl, d]).reshape(-1, 1, 3), s.Q).reshape(-1, 3)
        np.testing.assert_allclose(back, X, rtol=1e-6)
        np.testing.assert_allclose(s.focal_px * s.baseline_mm / d, X[:, 2], rtol=1e-9)  # Z = f B / d
        # pixel-centre convention: a full-size pixel u maps to (u + 0.5) * sx - 0.5
        full = (rect.P1 @ hom.T).T
        u = full[:, 0] / full[:, 2]
        np.testing.assert_allclose(xl[:, 0], (u + 0.5) * size[0] / W - 0.5, atol=1e-9)


def test_resize_pair_is_area_average():
    rng = np.random.default_rng(1)
    left = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    sl, sr = resize_pair(left, right, (15, 10))
    block = left.reshape(10, 2, 15, 2, 3).astype(np.float64).mean(axis=(1, 3))
    assert sl.shape == (10, 15, 3) and sr.shape == (10, 15, 3)
    assert np.abs(sl - block).max() <= 1.0
    assert resize_pair(left, right, None)[0] is left
    assert resize_pair(left, right, (30, 20))[1] is right


def test_rectification_record():
    c = known_calibration()
    rect = calib.compute_rectification(c, (W, H), alpha=0.0)
    r = rectification_record(rect, (192, 96))
    assert r["image_size"] == [192, 96] and r["full_size"]["image_size"] == [W, H]
    assert r["focal_px"] == pytest.approx(rect.focal_px * 192 / W)
    assert r["focal_px_y"] == pytest.approx(rect.P1[1, 1] * 96 / H)
    assert r["baseline_mm"] == pytest.approx(rect.baseline_mm) and r["rectified_input"] is False
    json.dumps(r)
    n = rectification_record(None, (96, 48), view_size=(W, H))
    assert n["rectified_input"] is True and n["focal_px"] is None and n["scale"] == [96 / W, 48 / H]


def test_draw_preview_lines():
    left = np.zeros((60, 40, 3), np.uint8)
    im = draw_preview(left, left)
    assert im.shape == (60, 80, 3)
    rows = np.flatnonzero(im[:, 5].any(axis=1))
    np.testing.assert_array_equal(rows, [10, 30, 50])


# ---------------------------------------------------------------------------------------------- CLI


def make_recording(tmp_path, n=5):
    c = known_calibration()
    calib.write_calibration_yaml(tmp_path / "calib.yaml", c)
    raws = []
    with VideoWriter(tmp_path / "stereo.mkv", 25, lossless=True) as w:
        for i in range(n):
            (raw_l, raw_r), _ = synthetic_raw_pair(c, seed=0, shift=i)
            raws.append((raw_l, raw_r))
            w.write(np.concatenate([raw_l, raw_r], axis=0))  # top-bottom, SCARED-style
    return tmp_path / "stereo.mkv", tmp_path / "calib.yaml", raws


def test_rectify_cli_outputs(tmp_path, run_cli):
    video, cal, raws = make_recording(tmp_path)
    out = tmp_path / "rect"
    r = run_cli("rectify", str(video), "--layout", "top-bottom", "--calib", str(cal), "--out", str(out))
    assert r.exit_code == 0, r.output
    assert str(out) in r.output.splitlines()  # stdout's last line (run_cli appends stderr after it)
    assert sorted(p.name for p in out.iterdir()) == ["left.mkv", "preview.png", "rectification.json", "right.mkv"]
    left = list(iter_frames(out / "left.mkv"))
    right = list(iter_frames(out / "right.mkv"))
    assert len(left) == len(right) == len(raws)
    rect = load_rectification(cal, (W, H), rectified=False)
    for k in (0, len(raws) - 1):  # lossless: exactly the in-memory rectification
        el, er = calib.rectify_pair(*raws[k], rect)
        np.testing.assert_array_equal(left[k], el)
        np.testing.assert_array_equal(right[k], er)
    meta = json.loads((out / "rectification.json").read_text())
    assert meta["frames"] == len(raws) and meta["image_size"] == [W, H]
    assert meta["baseline_mm"] == pytest.approx(np.linalg.norm(known_calibration().T))
    np.testing.assert_allclose(meta["Q"], rect.Q)
    prev = cv2.imread(str(out / "preview.png"))
    assert prev.shape == (H, 2 * W, 3)
    # rerun with --size replaces its own previous output
    r = run_cli("rectify", str(video), "--layout", "top-bottom", "--calib", str(cal), "--size", "96x48",
                "--out", str(out))
    assert r.exit_code == 0, r.output
    small = list(iter_frames(out / "left.mkv"))
    assert len(small) == len(raws) and small[0].shape == (48, 96, 3)
    meta = json.loads((out / "rectification.json").read_text())
    assert meta["image_size"] == [96, 48] and meta["full_size"]["image_size"] == [W, H]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_rectify_cli_refuses_foreign_files_and_bad_input(tmp_path, run_cli):
    video, cal, _ = make_recording(tmp_path, n=2)
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.docx").write_text("precious")
    r = run_cli("rectify", str(video), "--layout", "top-bottom", "--calib", str(cal), "--out", str(out))
    assert r.exit_code == 1
    assert "thesis.docx" in r.output and "refusing" in r.output
    assert (out / "thesis.docx").read_text() == "precious"
    # bad calibration: one line, exit 1, no output folder, no temporary leftovers
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\nM1: 3\n")
    r = run_cli("rectify", str(video), "--layout", "top-bottom", "--calib", str(bad), "--out", str(tmp_path / "o"))
    assert r.exit_code == 1 and r.output.strip().startswith(f"error: {bad}:")
    assert len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
    # wrong layout for the calibration size
    r = run_cli("rectify", str(video), "--layout", "side-by-side", "--calib", str(cal), "--out", str(tmp_path / "o"))
    assert r.exit_code == 1 and "calibration is for 256x192" in r.output
    r = run_cli("rectify", str(video), "--layout", "top-bottom", "--out", str(tmp_path / "o"))
    assert r.exit_code != 0 and "exactly one of --calib FILE and --rectified" in r.output
    r = run_cli("rectify", str(tmp_path / "missing.mp4"), "--layout", "top-bottom", "--rectified",
                "--out", str(tmp_path / "o"))
    assert r.exit_code == 1 and "missing.mp4: file not found" in r.output
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
