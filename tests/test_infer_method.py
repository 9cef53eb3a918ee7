"""``infer --method`` (a classical matcher through the infer pipeline), the warning for a network far below the
matchers, and what an ``--adapt`` run refuses before it adapts (issue 31). Inputs: test_infer's tiny clip."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

from models import scoring
from pipeline import baselines
from pipeline.checkpoint import LoadedModel, load_matcher
from pipeline.errors import SiamdepthWarning
from pipeline.io import infer_outputs, stereo_io
from pipeline.io.manifest import Recording
from pipeline.stages import infer, infer_stream
from pipeline.stages.eval_methods import MatcherMethod
from tests.test_infer import NET, ShiftStub, data, infer_args, one_error_line, one_torch_thread, read_csv  # noqa: F401


def decoded_frames(data) -> np.ndarray:
    """(n, 2, h, w, 3) uint8: the clip's network inputs as infer makes them."""
    src = stereo_io.open_source(data["clip"], "side-by-side")
    rect = stereo_io.load_rectification(data["calib"], src.view_size)
    with src:
        return np.concatenate(list(infer_stream.decode_batches(src, rect, NET, batch_size=8)))


def test_infer_method_sgbm_gives_evals_sgbm_maps(data, tmp_path, run_cli):
    """``infer --method SGBM`` writes the maps eval's SGBM row computes on the same frames (bit for bit, through
    float16 raw files: SGBM's sixteenths are exact there) and their SSIM per frame in ssim.csv."""
    out = tmp_path / "sgbm"
    r = run_cli("infer", str(data["clip"]), "--calib", str(data["calib"]), "--method", "SGBM", "--size",
                f"{NET[0]}x{NET[1]}", "--save-raw", "--out", str(out))
    assert r.exit_code == 0, r.output
    assert "method: SGBM" in r.output
    frames = decoded_frames(data)
    d_l, d_r, _, _ = MatcherMethod(baselines.make_matcher("SGBM", NET)).predict(frames[:, 0], frames[:, 1])
    raw = list(infer_outputs.load_raw(out))
    got_l = np.concatenate([c["disp_left"] for c in raw]).astype(np.float32)
    got_r = np.concatenate([c["disp_right"] for c in raw]).astype(np.float32)
    np.testing.assert_array_equal(got_l, d_l)
    np.testing.assert_array_equal(got_r, d_r)
    left, right = infer_stream.frames_to_tensors(torch.from_numpy(frames))
    s_l, s_r = scoring.reconstruction_ssim(left, right, torch.from_numpy(d_l)[:, None], torch.from_numpy(d_r)[:, None])
    rows = read_csv(out / "ssim.csv")
    np.testing.assert_allclose([float(x["ssim_left"]) for x in rows], s_l.numpy(), atol=1e-6)
    np.testing.assert_allclose([float(x["ssim_right"]) for x in rows], s_r.numpy(), atol=1e-6)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "SGBM" and summary["params"]["refine"] is False and summary["params"]["fill_occlusions"] is False
    assert summary["table2"]["mean_ssim"] > 0.9  # the clip is a plain shift: SGBM finds it
    # another matcher is another result: refused in a folder the user named, unless --overwrite
    r = run_cli("infer", str(data["clip"]), "--calib", str(data["calib"]), "--method", "BM", "--size",
                f"{NET[0]}x{NET[1]}", "--out", str(out))
    assert r.exit_code == 1 and r.output.splitlines()[-1] == (
        f"error: {out}: holds the infer result of another checkpoint or settings (SGBM, network size 64x32); pass "
        "--overwrite to replace it, or another --out")


def test_method_takes_no_checkpoint_and_no_adapt(data, tmp_path, run_cli):
    for extra in (["--checkpoint", str(data["ckpt"])], ["--adapt"]):
        r = run_cli("infer", str(data["clip"]), "--calib", str(data["calib"]), "--method", "SGBM",
                    "--out", str(tmp_path / "x"), *extra)
        assert r.exit_code == 1
        assert one_error_line(r.output) == ("error: --method SGBM runs a classical matcher: it takes no "
                                            "--checkpoint and no --adapt")
    assert not (tmp_path / "x").exists()


def test_a_matcher_pickles_without_its_opencv_objects():
    """Ray ships the loaded method to its workers: the OpenCV matchers are remade there."""
    import pickle

    lm = load_matcher("SGBM")
    x = torch.rand(1, 3, 32, 64)
    lm.model.predict(x, x)
    again = pickle.loads(pickle.dumps(lm))
    np.testing.assert_array_equal(again.model.predict(x, x).disp_left, lm.model.predict(x, x).disp_left)


@pytest.mark.parametrize("d, warned", [(12.0, True), (4.0, False)])
def test_a_network_far_below_sgbm_on_its_first_frames_is_warned(data, tmp_path, d, warned):
    """A 'network' answering a wrong constant disparity (12 px where the clip shifts by 4) scores far below SGBM on
    the first frames: one warning with both figures and what to do, recorded in summary.json; the right constant
    (4 px) does not."""
    lm = LoadedModel(ShiftStub(d), {"model": {"arch": "stub", "max_disp": 0.3}, "size": list(NET)}, None, f"s{d}")
    rec = Recording(id="gap", layout="side-by-side", video=data["clip"], calibration=data["calib"], split="test")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        r = infer.infer_recording(rec, lm, infer.InferOptions(device="cpu", precision="fp32", progress=False,
                                                     post=scoring.RAW), out=tmp_path / "gap")
    lines = [str(x.message) for x in w if issubclass(x.category, SiamdepthWarning) and "far below" in str(x.message)]
    assert len(lines) == int(warned), lines
    recorded = [x for x in r.summary["warnings"] if "far below SGBM" in x]
    assert len(recorded) == int(warned)
    if warned:
        assert lines[0].startswith(f"{data['clip']}: the network's SSIM on the first 8 frames, 0.") and "--method SGBM" in lines[0]
        assert "--adapt" in lines[0]


def test_a_matcher_is_never_compared_with_itself():
    res = infer_stream.StreamResult(8, 1.0, {}, (0, 1), [], [], None, np.zeros((8, 2, 32, 64, 3), np.uint8))
    assert infer.matcher_gap_warning(load_matcher("BM"), res) is None


def test_an_adapt_run_refuses_a_foreign_result_in_out_before_adapting(data, tmp_path, run_cli, monkeypatch):
    """--out holding a result that is not this adaptation's: refused in one line before any adaptation runs."""
    out = tmp_path / "res"
    assert run_cli(*infer_args(data, out, "--no-refine")).exit_code == 0

    def no_adaptation(*a, **k):
        raise AssertionError("the adaptation ran")

    monkeypatch.setattr(infer, "adapted_model", no_adaptation)
    r = run_cli(*infer_args(data, out, "--no-refine", "--adapt", "--adapt-steps", "5"))
    assert r.exit_code == 1, r.output
    assert one_error_line(r.output) == (f"error: {out}: holds an infer result not adapted; pass --overwrite to "
                                        "replace it, or another --out")


def test_save_frames_writes_the_fields_formats_and_load_frame_reads_them(data, tmp_path, run_cli):
    """--save-frames 2: two evenly spaced frames (the first and the last), each as a 16-bit KITTI PNG (x256), a
    float32 TIFF of depth in mm and an 8-bit confidence PNG at the output size (native: the 128x64 rectified view;
    the network runs at 64x32): the PNG is the raw map upsampled bilinearly (cv2.resize's INTER_LINEAR, values x2),
    the TIFF is focal * baseline / that disparity; load_frame reads them back."""
    import cv2

    from tests.test_infer import BASELINE, FOCAL, FRAMES, TRUE_D

    out = tmp_path / "f"
    r = run_cli("infer", str(data["clip"]), "--calib", str(data["calib"]), "--method", "SGBM", "--size",
                f"{NET[0]}x{NET[1]}", "--save-raw", "--save-frames", "2", "--out", str(out))
    assert r.exit_code == 0, r.output
    names = sorted(p.name for p in (out / "disparity").iterdir())
    assert names == ["000000.png", f"{FRAMES - 1:06d}.png"]
    raw = {int(f): d for c in infer_outputs.load_raw(out) for f, d in zip(c["frames"], c["disp_left"], strict=True)}
    assert raw[0].shape == (NET[1], NET[0])  # the raw maps stay at the network size
    view = (128, 64)
    up = cv2.resize(raw[0].astype(np.float32), view, interpolation=cv2.INTER_LINEAR) * (view[0] / NET[0])
    png = cv2.imread(str(out / "disparity" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == (view[1], view[0])
    np.testing.assert_allclose(png.astype(np.float64), np.round(up.astype(np.float64) * 256), atol=1)
    got = infer_outputs.load_frame(out, 0)
    np.testing.assert_allclose(got["disparity"], up, atol=1 / 256)
    valid = np.isfinite(got["depth_mm"])
    np.testing.assert_allclose(np.median(got["depth_mm"][valid]), FOCAL * BASELINE / TRUE_D, rtol=0.02)
    np.testing.assert_allclose(got["depth_mm"][valid], FOCAL * BASELINE / got["disparity"][valid], rtol=1e-3)
    conf = got["confidence"]
    assert conf.shape == (view[1], view[0]) and 0 <= conf.min() and conf.max() <= 1 and np.median(conf) > 0.5
    summary = json.loads((out / "summary.json").read_text())
    assert {"disparity", "confidence", "depth"} <= set(summary["files"]) and summary["params"]["save_frames"] == 2
    assert summary["output_size"] == list(view) and summary["network_size"] == list(NET)
    r = run_cli("infer", str(data["clip"]), "--calib", str(data["calib"]), "--method", "SGBM", "--save-frames", "0")
    assert r.exit_code == 1 and "--save-frames takes a number of frames (>= 1) or 'all', got '0'" in r.output
    with pytest.raises(infer.SiamdepthError, match="no per-frame files of frame 3"):
        infer_outputs.load_frame(out, 3)


def test_output_size_at_the_network_size_writes_the_raw_maps_and_bad_sizes_are_refused(data, tmp_path, run_cli):
    """--output-size WxH: the maps at that size (at the network's own, the raw map itself, and the video's frames
    that size); a size larger than the rectified view or not WxH: one line, exit 1, nothing written."""
    import cv2

    from tests.test_damaged import read_video

    out = tmp_path / "n"
    args = ("infer", str(data["clip"]), "--calib", str(data["calib"]), "--method", "SGBM", "--size", f"{NET[0]}x{NET[1]}")
    r = run_cli(*args, "--output-size", f"{NET[0]}x{NET[1]}", "--save-raw", "--save-frames", "1", "--out", str(out))
    assert r.exit_code == 0, r.output
    raw = next(iter(infer_outputs.load_raw(out)))["disp_left"][0].astype(np.float32)
    png = cv2.imread(str(out / "disparity" / "000000.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(png, np.round(raw * 256).astype(np.uint16))
    assert read_video(out / "disparity.mp4")[0].shape == (NET[1], 2 * NET[0], 3)  # left view | disparity
    r = run_cli(*args, "--output-size", "96x48", "--out", str(tmp_path / "m"))
    assert r.exit_code == 0, r.output
    assert read_video(tmp_path / "m" / "disparity.mp4")[0].shape == (48, 192, 3)
    for bad, why in (("256x64", "--output-size 256x64 is larger than the rectified view (128x64)"),
                     ("big", "'big' is not WIDTHxHEIGHT")):
        r = run_cli(*args, "--output-size", bad, "--out", str(tmp_path / bad))
        assert r.exit_code != 0 and why in r.output.splitlines()[-1], r.output
        assert "Traceback" not in r.output and not (tmp_path / bad).exists()


def test_native_output_size_is_the_view_capped_in_width():
    assert infer_outputs.output_size("native", (640, 512)) == (640, 512)
    assert infer_outputs.output_size("native", (1920, 1080)) == (1280, 720)
    assert infer_outputs.output_size("native", (2560, 1023)) == (1280, 512)
    assert infer_outputs.output_size((320, 256), (640, 512)) == (320, 256)
    with pytest.raises(infer.SiamdepthError, match="larger than the rectified view"):
        infer_outputs.output_size((641, 512), (640, 512))


def test_upsample_disparity_matches_cv2_resize_and_scales_the_values():
    import cv2

    rng = np.random.default_rng(0)
    d = rng.uniform(0, 10, (2, 1, 12, 20)).astype(np.float32)
    up = infer_stream.upsample_disparity(torch.from_numpy(d), (50, 30)).numpy()
    for i in range(2):
        ref = cv2.resize(d[i, 0], (50, 30), interpolation=cv2.INTER_LINEAR) * (50 / 20)
        np.testing.assert_allclose(up[i, 0], ref, atol=1e-4)
    same = torch.from_numpy(d)
    assert infer_stream.upsample_disparity(same, (20, 12)) is same
    flat = infer_stream.upsample_disparity(torch.full((1, 1, 4, 8), 3.0), (32, 16))
    torch.testing.assert_close(flat, torch.full((1, 1, 16, 32), 12.0))


def test_confidence_is_zero_where_the_views_disagree():
    from pipeline.io.infer_outputs import confidence

    rng = np.random.default_rng(0)
    tex = rng.integers(0, 256, (8, 40, 3), dtype=np.uint8)
    left, right = tex[:, :32], tex[:, 4:36]  # left(x) = tex(x) = right(x - 4): disparity 4
    good = np.full((8, 32), 4.0, np.float32)
    c = confidence(left, right, good, good)
    assert np.median(c[:, 8:]) == pytest.approx(1.0)
    bad_r = good.copy()
    bad_r[:, 10:20] = 9.0  # the right map contradicts the left one there: the check fails at x = 14..23
    c2 = confidence(left, right, good, bad_r)
    assert (c2[:, 14:24] == 0).all() and np.median(c2[:, 26:]) == pytest.approx(1.0)


def _links(page: str) -> list[str]:
    from html.parser import HTMLParser

    found = []

    class P(HTMLParser):
        def handle_starttag(self, tag, attrs):
            a = dict(attrs)
            if tag == "a":
                found.append(a["href"])

    P().feed(page)
    return found


def test_report_html_is_self_contained_and_links_every_file(data, tmp_path, run_cli):
    """report.html: no external resource (every image and the video are data: URIs, no script), the summary's
    figures, and a working relative link to every file of the folder; a bulk run writes index.html with the
    recordings' status and links to their reports, and never replaces an index.html it did not write."""
    import base64
    import re

    out = tmp_path / "r"
    r = run_cli("infer", str(data["clip"]), "--calib", str(data["calib"]), "--method", "SGBM", "--size",
                f"{NET[0]}x{NET[1]}", "--save-frames", "1", "--out", str(out))
    assert r.exit_code == 0, r.output
    page = (out / "report.html").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert "<script" not in page and "http://" not in page and "https://" not in page
    srcs = re.findall(r'src="([^"]+)"', page)  # 2 plots, the saved frame's disparity and confidence, the video
    assert len(srcs) == 5 and all(s.startswith(("data:image/png;base64,", "data:video/mp4;base64,")) for s in srcs)
    assert base64.b64decode(srcs[0].split(",", 1)[1]) == (out / "ssim.png").read_bytes()
    assert f"{summary['table2']['mean_ssim']:.4f}" in page and "SGBM" in page
    links = _links(page)
    assert sorted(links) == sorted(p.relative_to(out).as_posix() for p in out.rglob("*")
                                   if p.is_file() and p.name != "report.html" and not p.name.startswith("."))
    assert "disparity/000000.png" in links and all((out / h).is_file() for h in links)


def test_a_bulk_run_writes_an_index_of_its_recordings(data, tmp_path, run_cli):
    m = tmp_path / "m.toml"
    m.write_text(f'[[recording]]\nid = "a"\nlayout = "side-by-side"\nvideo = "{data["clip"]}"\ncalibration = '
                 f'"{data["calib"]}"\nsplit = "test"\n[[recording]]\nid = "broken"\nlayout = "side-by-side"\n'
                 f'video = "{tmp_path / "nope.mkv"}"\nrectified = true\nsplit = "test"\n')
    (tmp_path / "nope.mkv").write_bytes(b"not a video")
    root = tmp_path / "all"
    r = run_cli("infer", "--manifest", str(m), "--method", "SGBM", "--out", str(root))
    assert r.exit_code == 1  # one recording failed
    page = (root / "index.html").read_text()
    assert _links(page) == ["a/report.html"] and (root / "a" / "report.html").is_file()
    assert "broken" in page and 'class="failed"' in page and "reused" not in page
    r = run_cli("infer", "--manifest", str(m), "--method", "SGBM", "--out", str(root))
    assert "reused" in (root / "index.html").read_text()
    (root / "index.html").write_text("<html>mine</html>")
    r = run_cli("infer", "--manifest", str(m), "--method", "SGBM", "--out", str(root))
    assert (root / "index.html").read_text() == "<html>mine</html>" and "not written by siamdepth" in r.output


@pytest.mark.slow
def test_report_renders_in_a_real_browser(data, tmp_path, run_cli):
    """Headless Chromium (Debian's chromium; .ci/run installs it) opens report.html from disk with no network:
    the DOM holds the summary table, and the screenshot shows the embedded plots (not a blank page)."""
    import shutil
    import subprocess

    import cv2

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    out = tmp_path / "r"
    assert run_cli("infer", str(data["clip"]), "--calib", str(data["calib"]), "--method", "SGBM", "--out",
                   str(out)).exit_code == 0
    page = (out / "report.html").resolve().as_uri()
    flags = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", f"--user-data-dir={tmp_path / 'p'}"]
    dom = subprocess.run([*flags, "--dump-dom", page], capture_output=True, text=True, timeout=120, check=True).stdout
    assert "Table 2 mean SSIM" in dom and "<video" in dom
    shot = tmp_path / "shot.png"
    subprocess.run([*flags, f"--screenshot={shot}", "--window-size=1100,1800", page], capture_output=True,
                   timeout=120, check=True)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (1800, 1100)
    coloured = (img.max(axis=2).astype(int) - img.min(axis=2)) > 40  # the plots' colours, not text on white
    assert coloured.mean() > 0.01, coloured.mean()
    from pipeline.bulk import BulkRow
    from pipeline.io import report

    index = report.write_index(tmp_path, [BulkRow("r", "done", out, 14, 0.9), BulkRow("x", "failed", error="no")])
    dom = subprocess.run([*flags, "--dump-dom", index.resolve().as_uri()], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    assert 'href="r/report.html"' in dom and "failed" in dom and (tmp_path / "r" / "report.html").is_file()


def test_the_same_video_under_another_id_is_not_inferred_again(data, tmp_path, run_cli, monkeypatch):
    """Two manifest ids for one video: the second reuses the first's maps, video and CSV (no stream runs), and gets
    its own summary, ssim.png and report naming it."""
    m = tmp_path / "m.toml"
    m.write_text("".join(f'[[recording]]\nid = "{i}"\nlayout = "side-by-side"\nvideo = "{data["clip"]}"\n'
                         f'calibration = "{data["calib"]}"\nsplit = "test"\n' for i in ("first", "again")))
    base = ("--manifest", str(m), "--method", "SGBM", "--size", f"{NET[0]}x{NET[1]}", "--save-raw")
    assert run_cli("infer", "first", *base, "--out", str(tmp_path / "first")).exit_code == 0
    monkeypatch.setattr(infer_stream, "stream", lambda *a, **k: pytest.fail("inferred again"))
    r = run_cli("infer", "again", *base, "--out", str(tmp_path / "again"))
    assert r.exit_code == 0, r.output
    a, b = tmp_path / "first", tmp_path / "again"
    for name in ("ssim.csv", "disparity.mp4", "preview.png", "disparity_raw/chunk_00000.npz"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert sb["recording"] == "again" and sa["recording"] == "first" and sb["key"] != sa["key"]
    assert sb["table2"] == sa["table2"] and sb["params"]["recording"] == "again"
    assert "again: depth by SGBM" in (b / "report.html").read_text()
    assert (a / "ssim.png").read_bytes() != (b / "ssim.png").read_bytes()  # titled by its own id


def test_saved_frames_without_a_known_total():
    assert 10**6 in infer_stream.saved_frames(0, -1) and 0 in infer_stream.saved_frames(300, -1)
    assert infer_stream.saved_frames(0, 3) == {0, 1, 2} and infer_stream.saved_frames(10, 2) == {0, 9}
    assert infer_stream.saved_frames(10, 0) is None


def test_a_twin_with_other_content_of_the_same_size_is_not_shared(data, tmp_path, run_cli):
    """The twin is re-hashed before its files are linked: a one-byte change sends it to the quarantine and the
    second id is inferred afresh (the right bytes, not the damaged ones)."""
    from pipeline.io import cache

    m = tmp_path / "m.toml"
    m.write_text("".join(f'[[recording]]\nid = "{i}"\nlayout = "side-by-side"\nvideo = "{data["clip"]}"\n'
                         f'calibration = "{data["calib"]}"\nsplit = "test"\n' for i in ("first", "again")))
    base = ("--manifest", str(m), "--method", "SGBM", "--size", f"{NET[0]}x{NET[1]}")
    assert run_cli("infer", "first", *base, "--out", str(tmp_path / "first")).exit_code == 0
    good = (tmp_path / "first" / "ssim.csv").read_bytes()
    key = json.loads((tmp_path / "first" / "summary.json").read_text())["key"]
    twin_csv = cache.Cache.resolve().root / "infer" / key / "ssim.csv"
    bad = bytearray(good)
    bad[-3] = ord("1") if bad[-3] != ord("1") else ord("2")
    twin_csv.write_bytes(bytes(bad))
    r = run_cli("infer", "again", *base, "--out", str(tmp_path / "again"))
    assert r.exit_code == 0 and "differs from its recorded sha256" in r.output, r.output
    assert (tmp_path / "again" / "ssim.csv").read_bytes() == good
    assert not (cache.Cache.resolve().root / "infer" / key).exists()  # quarantined


def test_a_disparity_beyond_the_png_format_is_written_invalid_not_clipped(tmp_path):
    """KITTI's 16-bit PNG holds disparities below 256 px (x256); a larger one (a near tool at 1280 px wide) is
    written 0 (invalid) rather than saturated at 255.996 px; load_frame reads it as NaN."""
    import cv2

    from pipeline.io.infer_outputs import OutputWriter, WriteItem

    d = np.array([[10.0, 255.5, 300.0, 0.0]] * 2, np.float32)[None]  # (1, 2, 4)
    frames = np.zeros((1, 2, 2, 4, 3), np.uint8)
    w = OutputWriter(tmp_path, fps=25.0, frame_offset=0, colour_limit=(0.0, 400.0), preview_at=[], save_raw=False,
                     disp_scale=1.0, focal_baseline=None, frames_at={0})
    w.write(WriteItem(0, frames, d, d, None, {c: np.zeros(1, np.float32) for c in infer_outputs.CSV_COLUMNS[2:]},
                      np.array([0])))
    w.close()
    png = cv2.imread(str(tmp_path / "disparity" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert png.tolist() == [[2560, 65408, 0, 0]] * 2
    got = infer_outputs.load_frame(tmp_path, 0)["disparity"]
    assert got[0, 0] == 10.0 and got[0, 1] == 255.5 and np.isnan(got[0, 2:]).all()


def test_the_ground_truth_row_needs_both_views():
    """Depth ground truth (SCARED-style) is of the left view only: its right map is NaN, and the GT row, whose
    SSIM needs both maps, is refused in one line (eval then notes it and goes on without the row)."""
    from types import SimpleNamespace

    from pipeline.stages.eval_methods import GroundTruthMethod

    left = np.ones((2, 3, 4), np.float32)
    rec = SimpleNamespace(id="scared1", gt_left=left, gt_right=np.full_like(left, np.nan))
    with pytest.raises(infer.SiamdepthError, match="no right-view ground truth for scared1"):
        GroundTruthMethod([rec])
    assert GroundTruthMethod([SimpleNamespace(id="s", gt_left=left, gt_right=left)]).by_id
