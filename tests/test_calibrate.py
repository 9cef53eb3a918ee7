"""``siamdepth calibrate`` against checkerboards rendered from a known stereo rig.

The rig is ``demo_calibration`` (f = 0.9 W, k1 = -0.05, a 1 degree rotation, a 5 mm baseline) at 320x240 per
view; the board (9x6 inner corners, 2.5 mm squares: an endoscope-sized board) is rendered exactly: every pixel is
4x4 supersampled, each sample's ray undistorted (``cv2.undistortPoints`` to convergence) and intersected with the
board plane, so the corners lie where ``cv2.projectPoints`` puts them.
"""
from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest
from helpers import demo_calibration

from pipeline.errors import SiamdepthError
from pipeline.io import calib
from pipeline.io.checkerboard import Board, align_order, pose_descriptor, select_views
from pipeline.io.video import VideoWriter
from pipeline.stages import calibrate

W, H = 320, 240
BOARD = Board(9, 6, 2.5)
SS = 3  # supersamples per pixel side
RIG = demo_calibration((W, H), baseline_mm=5.0)


def camera_rays(K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """``(H * W * SS * SS, 2)`` undistorted normalised coordinates of every supersample."""
    o = (np.arange(SS) + 0.5) / SS - 0.5
    xs = np.broadcast_to(np.arange(W)[None, :, None, None] + o[None, None, None, :], (H, W, SS, SS))
    ys = np.broadcast_to(np.arange(H)[:, None, None, None] + o[None, None, :, None], (H, W, SS, SS))
    pts = np.stack([xs.ravel(), ys.ravel()], -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    return cv2.undistortPoints(pts, K, D, R=None, P=None, criteria=crit).reshape(-1, 2).astype(np.float32)


def render(rays: np.ndarray, R: np.ndarray, t: np.ndarray, board: Board = BOARD) -> np.ndarray:
    """``(H, W) uint8`` view of the board at pose ``X_cam = R X_board + t`` (mm): black/white squares with a
    one-square white margin on a grey background."""
    hom = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))  # normalised image -> board plane (mm)
    hom[:2] /= board.square_mm  # ... in squares
    x, y = rays[:, 0], rays[:, 1]
    w = hom[2, 0] * x + hom[2, 1] * y + hom[2, 2]
    u = (hom[0, 0] * x + hom[0, 1] * y + hom[0, 2]) / w
    v = (hom[1, 0] * x + hom[1, 1] * y + hom[1, 2]) / w
    i, j = np.floor(u), np.floor(v)
    squares = (i >= -1) & (i < board.cols) & (j >= -1) & (j < board.rows)
    margin = (u >= -2) & (u < board.cols + 1) & (v >= -2) & (v < board.rows + 1)
    val = np.where(squares, np.where((i + j) % 2 == 0, 30, 220), np.where(margin, 220, 110)).astype(np.float32)
    return np.clip(val.reshape(H, W, SS * SS).mean(-1) + 0.5, 0, 255).astype(np.uint8)


def board_poses(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` varied poses (tilts up to 30 degrees, 35-55 mm away, spread over the view) of the board centre."""
    rng = np.random.default_rng(seed)
    centre = np.array([(BOARD.cols - 1) * BOARD.square_mm / 2, (BOARD.rows - 1) * BOARD.square_mm / 2, 0])
    out = []
    for _ in range(n):
        R = cv2.Rodrigues(np.deg2rad([rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-15, 15)]))[0]
        z = rng.uniform(35, 55)
        out.append((R, np.array([rng.uniform(-0.15, 0.15) * z, rng.uniform(-0.12, 0.12) * z, z]) - R @ centre))
    return out


@pytest.fixture(scope="module")
def pairs() -> list[tuple[np.ndarray, np.ndarray]]:
    """20 rendered ``(left, right)`` RGB pairs of the rig."""
    rays_l, rays_r = camera_rays(RIG.K1, RIG.D1), camera_rays(RIG.K2, RIG.D2)
    out = []
    for R, t in board_poses(20):
        left = render(rays_l, R, t)
        right = render(rays_r, RIG.R @ R, RIG.R @ t + RIG.T)
        out.append(tuple(cv2.cvtColor(im, cv2.COLOR_GRAY2RGB) for im in (left, right)))
    return out


def write_sbs(path, pairs) -> None:
    with VideoWriter(path, 25, lossless=True) as w:
        for left, right in pairs:
            w.write(np.concatenate([left, right], axis=1))


def write_folders(root, pairs, prefix: str = "im"):
    for side in ("left", "right"):
        (root / side).mkdir(parents=True, exist_ok=True)
    for k, (left, right) in enumerate(pairs):
        cv2.imwrite(str(root / "left" / f"{prefix}{k:03d}.png"), left)
        cv2.imwrite(str(root / "right" / f"{prefix}{k:03d}.png"), right)
    return root / "left", root / "right"


def check_recovered(c: calib.StereoCalibration) -> None:
    for K_est, K_true in ((c.K1, RIG.K1), (c.K2, RIG.K2)):
        assert K_est[0, 0] == pytest.approx(K_true[0, 0], rel=5e-3)
        assert K_est[1, 1] == pytest.approx(K_true[1, 1], rel=5e-3)
    assert c.baseline_mm == pytest.approx(RIG.baseline_mm, rel=1e-2)
    assert c.T[0] < 0


CFG = calibrate.CalibrateConfig(BOARD, min_pairs=8)


def calibrate_args(out, *inputs, min_pairs: int = 8) -> list[str]:
    return ["calibrate", *map(str, inputs), "--board", "9x6", "--square-mm", "2.5", "--out", str(out),
            "--min-pairs", str(min_pairs)]


def assert_one_line_error(res, *words: str) -> None:
    assert res.exit_code == 1, res.output
    line = res.stderr.split("\r")[-1].strip()  # after the progress bar, which clears itself
    assert line.startswith("error: ") and "\n" not in line, res.stderr
    for w in words:
        assert w in line, line


def written(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


# ----------------------------------------------------------------------------------------------
# end to end on the rendered rig


def test_image_globs_recover_the_rig(tmp_path, pairs, run_cli):
    left, right = write_folders(tmp_path / "imgs", pairs)
    out = tmp_path / "out" / "rig.yaml"
    res = run_cli(*calibrate_args(out, "--left", left / "im*.png", "--right", right / "im*.png"))
    assert res.exit_code == 0, res.output
    assert res.stdout.strip().splitlines()[-1] == str(out)
    assert written(out.parent) == ["calibration_preview.png", "calibration_report.json", "rig.yaml"]
    c = calib.load_calibration(out)
    check_recovered(c)
    assert c.image_size == (W, H)
    rep = json.loads((out.parent / "calibration_report.json").read_text())
    assert rep["pairs_used"] == len(pairs) and rep["rejected"] == []
    assert rep["vertical_offset_px"]["median"] < 0.2
    assert rep["vertical_offset_px"]["p95"] >= rep["vertical_offset_px"]["median"]
    assert rep["baseline_mm"] == pytest.approx(c.baseline_mm)
    assert rep["rectified_focal_px"] == pytest.approx(RIG.K1[0, 0], rel=0.05)
    assert max(rep["rms_px"].values()) < 0.3
    assert {"error_left_px", "error_right_px", "vertical_offset_median_px"} <= set(rep["pairs"][0])
    assert rep["pairs"][0]["label"] == "frame 0 (im000.png | im000.png)"
    assert cv2.imread(str(out.parent / "calibration_preview.png")).shape == (2 * H, 2 * W, 3)

    again = run_cli(*calibrate_args(out, "--left", left, "--right", right))  # folders = the same images
    assert again.exit_code == 0, again.output  # a previous siamdepth calibration is replaced
    assert calib.load_calibration(out).baseline_mm == c.baseline_mm


def test_side_by_side_video_drops_bad_frames_and_feeds_rectify(tmp_path, pairs, run_cli):
    grey = np.full_like(pairs[0][0], 110)
    blurred = tuple(cv2.GaussianBlur(im, (0, 0), 2.0) for im in pairs[1])
    video = tmp_path / "board.mkv"
    write_sbs(video, [*pairs, pairs[0], blurred, (grey, grey)])  # frames 20, 21, 22
    out = tmp_path / "calib.yaml"
    res = run_cli(*calibrate_args(out, video))
    assert res.exit_code == 0, res.output
    check_recovered(calib.load_calibration(out))
    rep = json.loads((tmp_path / "calibration_report.json").read_text())
    why = {r["frame"]: r["reason"] for r in rep["rejected"]}
    assert why[20] == "near-duplicate of frame 0"
    assert why[21].startswith("blurred: edge width")
    assert why[22] == "no board in the left view"
    assert rep["pairs_used"] == len(pairs) and rep["layout"] == "side-by-side"
    assert rep["vertical_offset_px"]["median"] < 0.2

    rect = run_cli("rectify", str(video), "--layout", "side-by-side", "--calib", str(out),
                   "--out", str(tmp_path / "rect"))
    assert rect.exit_code == 0, rect.output
    rj = json.loads((tmp_path / "rect" / "rectification.json").read_text())
    assert rj["baseline_mm"] == pytest.approx(RIG.baseline_mm, rel=1e-2)
    assert rj["focal_px"] == pytest.approx(rep["rectified_focal_px"])


def test_rectify_through_clirunner(tmp_path, pairs, runner):
    from pipeline.cli import cli

    left, right = write_folders(tmp_path / "imgs", pairs[:12])
    out = tmp_path / "c.yaml"
    res = runner.invoke(cli, calibrate_args(out, "--left", left, "--right", right, min_pairs=10))
    assert res.exit_code == 0, res.output
    rect = runner.invoke(cli, ["rectify", str(left), "--right", str(right), "--layout", "frames",
                               "--calib", str(out), "--out", str(tmp_path / "rect")])
    assert rect.exit_code == 0, rect.output
    baseline = float(re.search(r"baseline ([0-9.]+) mm", rect.output).group(1))
    assert baseline == pytest.approx(RIG.baseline_mm, rel=1e-2)


def test_the_stage_reuses_its_cache_entry(tmp_path, pairs, run_cli):
    left, right = write_folders(tmp_path / "imgs", pairs[:10])
    first = calibrate.run_calibrate(CFG, tmp_path / "a.yaml", left=left, right=right, progress=False)
    second = calibrate.run_calibrate(CFG, tmp_path / "b" / "a.yaml", left=left, right=right, progress=False)
    assert not first.reused and second.reused
    assert (tmp_path / "a.yaml").read_bytes() == (tmp_path / "b" / "a.yaml").read_bytes()
    assert (tmp_path / "a.yaml").read_text().splitlines()[1] == calibrate.MARKER
    # the same images under another path: reused, said so, and the report names this run's input
    import shutil
    shutil.copytree(tmp_path / "imgs", tmp_path / "copy")
    cleft, cright = (str(p).replace(str(tmp_path / "imgs"), str(tmp_path / "copy")) for p in (left, right))
    r = run_cli(*calibrate_args(tmp_path / "c" / "a.yaml", "--left", cleft, "--right", cright))
    assert r.exit_code == 0, r.output
    assert f"reused the calibration of the same input and settings ({first.entry})" in r.output
    report = json.loads((tmp_path / "c" / calibrate.REPORT_FILE).read_text())
    assert report["input"] and all(str(tmp_path / "copy") in p for p in report["input"])


# ----------------------------------------------------------------------------------------------
# bad input: one line, exit 1, nothing written


def test_swapped_views_are_refused(tmp_path, pairs, run_cli):
    left, right = write_folders(tmp_path / "imgs", pairs[:10])
    out = tmp_path / "out" / "calib.yaml"
    res = run_cli(*calibrate_args(out, "--left", right, "--right", left))
    assert_one_line_error(res, "swapped", str(right))
    assert written(out.parent) == []


def test_no_board_in_any_frame(tmp_path, run_cli):
    grey = np.full((H, W, 3), 110, np.uint8)
    left, right = write_folders(tmp_path / "imgs", [(grey, grey)] * 4)
    out = tmp_path / "out" / "calib.yaml"
    res = run_cli(*calibrate_args(out, "--left", left, "--right", right))
    assert_one_line_error(res, "no 9x6 checkerboard found in any of the 4 frames", "INNER corners", str(left))
    assert written(out.parent) == []
    assert not any((tmp_path / "cache").rglob("manifest.json"))


def test_fewer_than_min_pairs(tmp_path, pairs, run_cli):
    left, right = write_folders(tmp_path / "imgs", [*pairs[:5], pairs[0]])
    out = tmp_path / "out" / "calib.yaml"
    res = run_cli(*calibrate_args(out, "--left", left, "--right", right, min_pairs=8))
    assert_one_line_error(res, "only 5 usable checkerboard pairs of 6 frames", "at least 8", "1 near-duplicate")
    assert written(out.parent) == []


def test_left_and_right_sizes_differ(tmp_path, pairs, run_cli):
    left, right = write_folders(tmp_path / "imgs", pairs[:3])
    small = cv2.resize(pairs[0][1], (W // 2, H // 2))
    for f in right.iterdir():
        cv2.imwrite(str(f), small)
    res = run_cli(*calibrate_args(tmp_path / "out" / "c.yaml", "--left", left, "--right", right))
    assert_one_line_error(res, f"{left / 'im000.png'}: left image is 320x240", "is 160x120")
    assert written(tmp_path / "out") == []


def test_unequal_image_counts(tmp_path, pairs, run_cli):
    left, right = write_folders(tmp_path / "imgs", pairs[:4])
    (right / "im003.png").unlink()
    res = run_cli(*calibrate_args(tmp_path / "out" / "c.yaml", "--left", left / "*.png", "--right", right))
    assert_one_line_error(res, "4 left images but 3 right images", str(left / "*.png"))
    assert written(tmp_path / "out") == []


def test_no_images_match_a_glob(tmp_path, run_cli):
    (tmp_path / "r").mkdir()
    res = run_cli(*calibrate_args(tmp_path / "c.yaml", "--left", tmp_path / "l_*.png", "--right", tmp_path / "r"))
    assert_one_line_error(res, "no images", "match", "l_*.png")


def test_foreign_files_are_not_replaced(tmp_path, pairs, run_cli):
    left, right = write_folders(tmp_path / "imgs", pairs[:10])
    out = tmp_path / "out" / "calib.yaml"
    out.parent.mkdir()
    out.write_text("%YAML:1.0\n---\nM1: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n")
    res = run_cli(*calibrate_args(out, "--left", left, "--right", right))
    assert_one_line_error(res, "not written by siamdepth calibrate", str(out))
    assert written(out.parent) == ["calib.yaml"] and out.read_text().startswith("%YAML:1.0\n---\nM1")

    out.unlink()
    (out.parent / "calibration_report.json").write_text('{"mine": 1}')
    res = run_cli(*calibrate_args(out, "--left", left, "--right", right))
    assert_one_line_error(res, "calibration_report.json: exists and was not written by siamdepth calibrate")
    assert written(out.parent) == ["calibration_report.json"]

    (out.parent / "calibration_report.json").unlink()
    (out.parent / "calibration_preview.png").write_bytes(b"not ours")  # a preview without our report
    res = run_cli(*calibrate_args(out, "--left", left, "--right", right))
    assert_one_line_error(res, "calibration_preview.png: exists and was not written")


@pytest.mark.parametrize("args, message", [
    ([], "give VIDEO"),
    (["v.mkv", "--left", "l"], "give VIDEO"),
    (["--left", "l"], "--left needs --right"),
    (["--left", "l", "--right", "r", "--layout", "frames"], "takes no --layout"),
    (["v.mkv", "--out", "c.txt"], "must end in .yaml"),
    (["v.mkv", "--min-pairs", "12", "--max-pairs", "11"], "more than --max-pairs"),
    (["v.mkv", "--board", "2x6"], "at least 3x3 inner corners"),
])
def test_cli_argument_checks(args, message, run_cli):
    base = ["calibrate", "--board", "9x6", "--square-mm", "2.5"]
    res = run_cli(*base, *args) if "--board" not in args else run_cli("calibrate", "--square-mm", "2", *args)
    assert res.exit_code == 1 and message in res.output, res.output


def test_cli_distortion_choices_are_the_stages():
    from pipeline import cli_calibrate

    assert cli_calibrate._DISTORTION_MODELS == tuple(calibrate.DISTORTION_MODELS)


# ----------------------------------------------------------------------------------------------
# the pure pieces


def test_align_order_undoes_a_reversed_labelling():
    obj = BOARD.object_points()[:, :2] * 10 + [40, 30]
    other = obj + [-12.0, 0.5]  # the right view: shifted by a disparity
    assert np.array_equal(align_order(obj, other[::-1], BOARD), other)
    assert np.array_equal(align_order(obj, other, BOARD), other)
    square = Board(5, 5, 1.0)
    pts = square.object_points()[:, :2] * 10
    rot = np.rot90(pts.reshape(5, 5, 2), 1).reshape(-1, 2)  # labelled from another corner
    assert np.array_equal(align_order(pts, rot, square), pts)


def test_pose_descriptor_ignores_the_labelling():
    pts = BOARD.object_points()[:, :2] * 10 + [40, 30]
    assert np.allclose(pose_descriptor(pts, BOARD, (W, H)), pose_descriptor(pts[::-1], BOARD, (W, H)))


def test_select_views_blur_duplicates_and_cap():
    descs = [np.full((4, 2), k * 0.1) for k in range(6)] + [np.full((4, 2), 0.001)]
    widths = [1.7, 1.8, 1.7, 6.0, 1.7, 1.7, 1.9]
    labels = [f"frame {k}" for k in range(7)]
    kept, why = select_views(descs, widths, cap=3, labels=labels)
    assert why[3].startswith("blurred: edge width 6.00 px")
    assert why[6] == "near-duplicate of frame 0"
    assert len(kept) == 3 and 0 in kept and 5 in kept  # the sharpest, then the farthest from it
    assert sum(r.startswith("over the cap of 3") for r in why.values()) == 2
    assert sorted([*kept, *why]) == list(range(7))


def test_board_and_config_checks():
    with pytest.raises(ValueError, match="at least 3x3"):
        Board(2, 6, 1.0)
    with pytest.raises(ValueError, match="positive"):
        Board(9, 6, 0.0)
    with pytest.raises(ValueError, match="distortion"):
        calibrate.CalibrateConfig(BOARD, distortion="fisheye")
    with pytest.raises(ValueError, match="min_pairs"):
        calibrate.CalibrateConfig(BOARD, min_pairs=50, max_pairs=40)


def test_vertical_offsets_of_a_perfect_rig_are_zero():
    rect = calib.compute_rectification(RIG, (W, H))
    R, t = board_poses(1, seed=3)[0]
    obj = BOARD.object_points().astype(np.float64)
    pl = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, RIG.K1, RIG.D1)[0].reshape(-1, 2)
    pr = cv2.projectPoints(obj, cv2.Rodrigues(RIG.R @ R)[0], RIG.R @ t + RIG.T, RIG.K2, RIG.D2)[0].reshape(-1, 2)
    assert np.abs(calibrate.vertical_offsets(RIG, rect, pl, pr)).max() < 1e-3
    assert np.abs(calibrate.vertical_offsets(RIG, rect, pl, pr + [0, 1.0])).mean() > 0.9


def test_fit_recovers_an_alternative_model(pairs):
    """--intrinsics fixed and the k3-free model also recover the rig (fitted on the detected corners)."""
    views = calibrate.scan(iter_source(pairs), BOARD, None, progress=False)
    cfg = calibrate.CalibrateConfig(BOARD, min_pairs=8, distortion="no-k3", refine_intrinsics=False)
    fit, kept = calibrate.calibrate_views(views, cfg, None)
    check_recovered(fit.calib)
    assert fit.calib.D1[4] == 0.0 and len(kept) == len(pairs)


def test_every_nth_frame_and_an_outlier_pair(pairs):
    views = calibrate.scan(iter_source(pairs), BOARD, 2, progress=False)
    assert views.examined == 10 and views.frames == list(range(0, 20, 2))
    views = calibrate.scan(iter_source(pairs), BOARD, None, progress=False)
    views.right[5] = views.right[5] + np.random.default_rng(0).normal(0, 1.5, views.right[5].shape).astype(np.float32)
    fit, kept = calibrate.calibrate_views(views, CFG, None)
    assert 5 not in kept and len(kept) == len(pairs) - 1
    assert [r["reason"].split(":")[0] for r in views.rejected] == ["outlier"] and views.rejected[0]["frame"] == 5
    check_recovered(fit.calib)


def test_check_out_tells_our_files_from_foreign_ones(tmp_path):
    calibrate.check_out(tmp_path / "y.yaml")  # nothing there: fine
    (tmp_path / "calibration_report.json").write_text("[1, 2]")  # JSON, but not our report
    with pytest.raises(SiamdepthError, match="calibration_report.json: exists and was not"):
        calibrate.check_out(tmp_path / "y.yaml")
    (tmp_path / "calibration_report.json").write_text(json.dumps({"written_by": calibrate.WRITTEN_BY}))
    (tmp_path / "x.yaml").write_text(f"%YAML:1.0\n{calibrate.MARKER}\n")
    calibrate.check_out(tmp_path / "x.yaml")  # ours
    (tmp_path / "x.yaml").write_text(f"%YAML:1.0\nM1: []\n{calibrate.MARKER}\n" + "a: 1\n" * 3)
    with pytest.raises(SiamdepthError, match="x.yaml: exists and was not"):  # the marker is the second line
        calibrate.check_out(tmp_path / "x.yaml")
    with pytest.raises(SiamdepthError, match="is a folder"):
        calibrate.check_out(tmp_path)


class iter_source:
    """A ``StereoSource`` stand-in over pairs held in memory."""

    def __init__(self, pairs):
        self.pairs, self.num_frames, self.view_size, self.paths = pairs, len(pairs), (W, H), (None,)

    def __iter__(self):
        return iter(self.pairs)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None
