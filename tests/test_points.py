"""Point clouds (pipeline/points.py) against OpenCV's reprojectImageTo3D and a plane of known depth."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline import to_points
from pipeline.io import calib as C
from pipeline.points import read_ply, write_ply


def rectification(size=(128, 64), focal=100.0, baseline=5.0):
    w, h = size
    K = np.array([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]])
    cal = C.StereoCalibration(K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-baseline, 0.0, 0.0]), size)
    return C.compute_rectification(cal, size, alpha=0.0)


def test_points_equal_opencvs_reprojection_at_the_input_size():
    rect = rectification()
    rng = np.random.default_rng(0)
    d = rng.uniform(2, 20, (64, 128)).astype(np.float32)
    img = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
    xyz, rgb = to_points(d, img, rect)
    np.testing.assert_array_equal(to_points(d, img, rect.Q)[0], xyz)  # the Q alone: a map at the input size
    want = cv2.reprojectImageTo3D(d, rect.Q).reshape(-1, 3)
    np.testing.assert_allclose(xyz, want, rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(rgb, img.reshape(-1, 3))


def test_a_fronto_parallel_plane_at_a_half_size_map_is_at_f_b_over_d():
    """A map at half the input size: disparity 5 network px = 10 input px -> Z = f B / 10 = 50 mm everywhere,
    X spanning the image's footprint; invalid and non-positive pixels are left out."""
    rect = rectification()
    d = np.full((32, 64), 5.0, np.float32)
    d[0, 0] = 0.0
    valid = np.ones_like(d, bool)
    valid[1, 1] = False
    xyz, rgb = to_points(d, np.zeros((32, 64, 3), np.uint8), rect.Q, input_width=128, valid=valid)
    assert len(xyz) == 32 * 64 - 2
    f, b = rect.focal_px, rect.baseline_mm
    np.testing.assert_allclose(xyz[:, 2], f * b / 10.0, rtol=1e-5)
    cx = -rect.Q[0, 3]
    x_last = ((63 + 0.5) * 2 - 0.5 - cx) * (f * b / 10.0) / f
    assert xyz[:, 0].max() == pytest.approx(x_last, rel=1e-5)


def test_ply_round_trip_and_header(tmp_path):
    rng = np.random.default_rng(1)
    xyz = rng.standard_normal((50, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    p = write_ply(tmp_path / "c.ply", xyz, rgb)
    head = p.read_bytes()[:300].split(b"end_header\n")[0].decode()
    assert head.startswith("ply\nformat binary_little_endian 1.0\n") and "element vertex 50" in head
    assert p.stat().st_size == len(head) + len("end_header\n") + 50 * 15
    got_xyz, got_rgb = read_ply(p)
    np.testing.assert_array_equal(got_xyz, xyz)
    np.testing.assert_array_equal(got_rgb, rgb)
    with pytest.raises(ValueError, match=r"must be \(N, 3\)"):
        write_ply(tmp_path / "bad.ply", xyz, rgb[:10])


def test_export_ply_of_an_infer_output(tmp_path, run_cli):
    """infer --save-raw of a clip shifted by 8 input px (focal 100 px, baseline 5 mm: Z = 62.5 mm), then
    export-ply: points at that depth, one per pixel of the output size (native: the 128x64 view; the network's
    64x32 maps upsampled), coloured by the rectified left view; bad frames / folders in one line."""
    from tests.test_infer import BASELINE, FOCAL, TRUE_D, write_calib, write_clip  # noqa: F401

    clip, calib = write_clip(tmp_path / "c.mkv", frames=6), write_calib(tmp_path / "c.yaml")
    out = tmp_path / "out"
    r = run_cli("infer", str(clip), "--calib", str(calib), "--method", "SGBM", "--size", "64x32", "--save-raw",
                "--out", str(out))
    assert r.exit_code == 0, r.output
    r = run_cli("export-ply", str(out), "--frames", "0,5")
    assert r.exit_code == 0, r.output
    for f in (0, 5):
        xyz, rgb = read_ply(out / "points" / f"{f:06d}.ply")
        assert 64 * 32 < len(xyz) <= 128 * 64 and len(xyz) > 0.5 * 128 * 64
        assert np.median(xyz[:, 2]) == pytest.approx(FOCAL * BASELINE / TRUE_D, rel=0.02)
        assert rgb.std() > 5  # the texture's colours, not a constant
    # the folder stays an infer output of ours: the same infer again reuses and leaves it, another replaces it
    r = run_cli("infer", str(clip), "--calib", str(calib), "--method", "SGBM", "--size", "64x32", "--save-raw",
                "--out", str(out))
    assert r.exit_code == 0 and "already holds it" in r.output, r.output
    r = run_cli("export-ply", str(out), "--frames", "9")
    assert r.exit_code == 1 and r.output.strip().endswith("no frame 9 in this output's raw maps")
    r = run_cli("export-ply", str(tmp_path), "--frames", "0")
    assert r.exit_code == 1 and "not an infer output folder" in r.output


def test_a_map_squashed_to_another_aspect_keeps_each_axis_scale():
    """A 128x64 input's map at 64x48 (x scale 2, y scale 4/3): Y is read at the input row of each map row."""
    rect = rectification()
    d = np.full((48, 64), 5.0, np.float32)
    xyz, _ = to_points(d, np.zeros((48, 64, 3), np.uint8), rect)
    f, z = rect.focal_px, rect.focal_px * rect.baseline_mm / 10.0
    cy = -rect.Q[1, 3]
    assert xyz[:, 1].max() == pytest.approx(((47 + 0.5) * 64 / 48 - 0.5 - cy) * z / f, rel=1e-5)
    assert xyz[:, 1].min() == pytest.approx(((0 + 0.5) * 64 / 48 - 0.5 - cy) * z / f, rel=1e-5)
