"""What a new user meets (issue 17): messages that say where the command looked and what is really wrong."""
from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import SiamdepthError, SiamdepthWarning
from pipeline.io import cache, calib
from pipeline.io.calib import StereoCalibration, fit_to_size, write_calibration_yaml
from pipeline.io.manifest import Recording
from pipeline.io.video import VideoWriter
from pipeline.stages import infer


def only_line(r) -> str:
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    return lines[0]


def test_no_model_or_dataset_names_the_absolute_cache_root(run_cli, tmp_path, monkeypatch):
    """From a scratch folder with the default (relative) cache: the line names the absolute root it looked in
    and the two ways to point elsewhere."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(cache.ENV_CACHE)
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"")
    root = (tmp_path / "cache").resolve()
    r = run_cli("train")
    line = only_line(r)
    assert r.exit_code == 1 and line.startswith(f"error: {root / 'dataset'}: no dataset found in the cache root "
                                                f"{root} ("), line
    assert "--cache-dir" in line and "$SIAMDEPTH_CACHE" in line and "--dataset DIR" in line

    monkeypatch.setattr(infer, "check_input", lambda inp: None)  # an empty file stands in for the video
    r = run_cli("infer", str(clip), "--rectified")
    line = only_line(r)
    assert r.exit_code == 1 and f"no trained model found (no latest-match.json or latest-siamese.json or latest-basic.json pointer in " \
        f"the cache root {root}: " in line, line
    assert "--cache-dir" in line and "$SIAMDEPTH_CACHE" in line and "--checkpoint FILE" in line
    # --cache-dir: that root is the one named
    other = tmp_path / "elsewhere"
    r = run_cli("--cache-dir", str(other), "infer", str(clip), "--rectified")
    assert r.exit_code == 1 and f"cache root {other.resolve()}:" in only_line(r)


def test_a_typo_in_the_video_path_names_the_missing_file_first(run_cli, tmp_path, monkeypatch):
    """`make infer VIDEO=case01.mp4` passes the default manifest too: the missing FILE is the news, the
    manifest only the second possibility."""
    m = tmp_path / "m.toml"
    (tmp_path / "a.mkv").write_bytes(b"")
    m.write_text('[[recording]]\nid = "synth08"\nlayout = "side-by-side"\nvideo = "a.mkv"\nrectified = true\n')
    r = run_cli("infer", "case01.mp4", "--manifest", str(m))
    assert r.exit_code == 1
    assert only_line(r) == f"error: case01.mp4: no such file (nor a recording id of the manifest {m}: synth08)"
    # without --manifest the default manifest is the second possibility (when there is one)
    monkeypatch.chdir(tmp_path)
    r = run_cli("infer", "case01.mp4", "--rectified")
    assert r.exit_code == 1 and only_line(r) == f"error: {Path('case01.mp4')}: file not found"


# ----------------------------------------------------------------------------------------------
# silent shape and layout surprises


def centred_calib(size, cx=None, cy=None):
    w, h = size
    K = np.array([[500.0, 0, (w - 1) / 2 if cx is None else cx], [0, 500.0, (h - 1) / 2 if cy is None else cy],
                  [0, 0, 1]])
    return StereoCalibration(K, np.zeros(5), K.copy(), np.zeros(5), np.eye(3), np.array([-5.0, 0, 0]), size)


def test_a_factor_two_size_mismatch_names_the_other_layout():
    c = centred_calib((740, 500))
    # a top-bottom 740x1000 frame read side by side: views 370x1000
    with pytest.raises(SiamdepthError) as e:
        fit_to_size(c, (370, 1000), "c.yaml", layout="side-by-side")
    assert str(e.value) == ("c.yaml: calibration is for 740x500 images but the video's views are 370x1000 "
                            "(side-by-side assumed; try --layout top-bottom)")
    # a side-by-side 1480x500 frame read top-bottom: views 1480x250; also for a half-size copy of that video
    for views in ((1480, 250), (740, 125)):
        with pytest.raises(SiamdepthError, match=r"\(top-bottom assumed; try --layout side-by-side\)$"):
            fit_to_size(c, views, "c.yaml", layout="top-bottom")
    # no layout known, or one with no stacked alternative: the old hints stay
    with pytest.raises(SiamdepthError, match="that of both views together"):
        fit_to_size(centred_calib((740, 1000)), (740, 500), layout="separate")
    with pytest.raises(SiamdepthError, match=r"views are 300x200$"):
        fit_to_size(c, (300, 200), layout="side-by-side")


def test_infer_without_layout_on_a_top_bottom_video_says_what_it_assumed(run_cli, tmp_path):
    clip = tmp_path / "tb.mkv"
    with VideoWriter(clip, 25, lossless=True) as vw:
        for _ in range(2):
            vw.write(np.zeros((128, 64, 3), np.uint8))  # two 64x64 views, one above the other
    calib_file = tmp_path / "c.yaml"
    write_calibration_yaml(calib_file, centred_calib((64, 64)))
    r = run_cli("infer", str(clip), "--calib", str(calib_file))
    assert r.exit_code == 1 and only_line(r) == (
        f"error: {calib_file}: calibration is for 64x64 images but the video's views are 32x128 (side-by-side assumed; "
        "try --layout top-bottom)")


def test_a_principal_point_far_off_centre_warns():
    # intrinsics made at 960x540 but declared 1920x1080: "rescaled by 0.5" would give nonsense; said once
    with pytest.warns(SiamdepthWarning) as w:
        fit_to_size(centred_calib((1920, 1080), cx=479.5, cy=269.5), (960, 540), "c.yaml")
    msgs = [str(x.message) for x in w]
    assert msgs[0] == ("c.yaml: the left camera's principal point (479.5, 269.5) is far from the centre of the "
                       "1920x1080 images the calibration is declared for: were the intrinsics made at another size?")
    assert len(msgs) == 2 and "rescaled by 0.5" in msgs[1]
    with pytest.warns(SiamdepthWarning, match="principal point"):  # no declared size: the view size
        fit_to_size(dataclasses.replace(centred_calib((64, 64), 10, 20), image_size=None), (64, 64))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit_to_size(centred_calib((960, 540), cx=520.0, cy=250.0), (960, 540))  # off by 4 %: fine


def write_pair_clip(path, v: int, frames: int = 3, size=(320, 240)):
    """A side-by-side clip of a blurred-noise texture: right = left shifted 8 px left and ``v`` px up."""
    w, h = size
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 256, (h + 20, w + 40, 3), dtype=np.uint8), (0, 0), 1.2)
    with VideoWriter(path, 25, lossless=True) as vw:
        for t in range(frames):
            left, right = base[10:10 + h, 20 + t:20 + t + w], base[10 + v:10 + v + h, 12 + t:12 + t + w]
            vw.write(np.concatenate([left, right], axis=1))
    return path


def test_rectified_input_with_a_vertical_offset_warns(run_cli, tmp_path):
    good, off = write_pair_clip(tmp_path / "good.mkv", 0), write_pair_clip(tmp_path / "off.mkv", 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        infer.check_input(Recording("good", "side-by-side", good, rectified=True))
    with pytest.warns(SiamdepthWarning, match=r"lie 3\.0 px apart vertically"):
        infer.check_input(Recording("off", "side-by-side", off, rectified=True))
    # through the CLI: one warning line, before the run goes on (here: to the missing model)
    r = run_cli("infer", str(off), "--rectified")
    warn_lines = [ln for ln in r.output.splitlines() if ln.startswith("warning: ")]
    assert r.exit_code == 1 and len(warn_lines) == 1, r.output
    assert warn_lines[0].startswith(f"warning: {off}: marked rectified, but feature matches in its first frames lie "
                                    "3.0 px apart vertically (median of ")
    assert warn_lines[0].endswith("give its calibration (--calib) instead?")
    # too little texture to tell: no verdict
    flat = np.full((64, 64, 3), 128, np.uint8)
    assert calib.check_rectified([(flat, flat)] * 3) is None


def _repetitive_pair(dy: float, gain: float, unique: float = 0.1, seed: int = 0):
    """A pair of a scene that is a 16 px random tile repeated in both directions over a fainter unique texture
    (weight ``unique``): the right view is the left shifted 6 px sideways and ``dy`` px down, ``gain`` times as
    bright."""
    import cv2
    rng = np.random.default_rng(seed)
    h, w = 240, 320
    tex = cv2.GaussianBlur(rng.random((h + 20, w + 40)).astype(np.float32), (0, 0), 1.2)
    tile = rng.random((16, 16)).astype(np.float32)
    pattern = np.tile(tile, ((h + 20) // 16 + 1, (w + 40) // 16 + 1))[:h + 20, :w + 40]
    scene = (1 - unique) * pattern + unique * (tex - tex.min()) / np.ptp(tex)
    left = cv2.warpAffine(scene, np.float32([[1, 0, 10], [0, 1, 10]]), (w, h), flags=cv2.INTER_LINEAR)
    right = cv2.warpAffine(scene, np.float32([[1, 0, 16], [0, 1, 10 + dy]]), (w, h), flags=cv2.INTER_LINEAR) * gain
    to_rgb = lambda x: np.repeat((np.clip(x, 0, 1) * 255).astype(np.uint8)[..., None], 3, axis=2)  # noqa: E731
    return to_rgb(left), to_rgb(right)


@pytest.mark.parametrize("dy, gain, unique, warned", [(0.0, 1.0, 0.1, False), (0.0, 0.5, 0.1, False),
                                                      (0.0, 0.5, 0.0, False), (3.0, 1.0, 0.1, True),
                                                      (3.0, 0.5, 0.1, True)])
def test_the_rectification_check_on_repetitive_texture_and_a_darker_right_view(dy, gain, unique, warned):
    """Ratio test + RANSAC: a rectified pair of repetitive texture with a darker right camera is not warned about
    (with nothing but the repeated tile, cross-checked ORB matches without them put its rows 1.7 px apart: a
    false warning); the same pair 3 px off vertically is."""
    import warnings as w

    pair = _repetitive_pair(dy, gain, unique)
    with w.catch_warnings(record=True) as caught:
        w.simplefilter("always")
        median = calib.check_rectified([pair] * 2)
    said = [c for c in caught if issubclass(c.category, SiamdepthWarning)]
    assert bool(said) == warned, (median, [str(c.message) for c in said])
    if unique:
        assert median == pytest.approx(dy, abs=0.3)


def test_a_layout_that_does_not_fit_is_warned_about_naming_the_likely_one(tmp_path):
    """A side-by-side clip read as top-bottom: its two 'views' are different halves of the picture, and one warning
    line names side-by-side; read as side-by-side (or a top-bottom clip as top-bottom), no warning."""
    import warnings as w

    from skimage import data

    from pipeline.io import stereo_io

    left, right, _ = data.stereo_motorcycle()  # a real stereo pair (scikit-image's Middlebury "Motorcycle")
    left, right = (cv2.resize(v, (320, 220), interpolation=cv2.INTER_AREA) for v in (left, right))
    assert stereo_io.halves_match(left, right) > 0.6
    sbs, tb = np.concatenate([left, right], axis=1), np.concatenate([left, right], axis=0)
    hint = stereo_io.layout_hint(*stereo_io.split_views(sbs, "top-bottom"), "top-bottom")
    assert hint is not None and hint.startswith("split as top-bottom, the first frame's two views do not look like one "
                                                "scene") and hint.endswith("--layout side-by-side?")
    assert stereo_io.layout_hint(*stereo_io.split_views(tb, "side-by-side"), "side-by-side").endswith(
        "--layout top-bottom?")
    with w.catch_warnings():
        w.simplefilter("error")
        assert stereo_io.layout_hint(left, right, "side-by-side") is None
        assert stereo_io.layout_hint(left, right, "top-bottom") is None
    # through infer's pre-work check, on a video
    clip = tmp_path / "sbs.mkv"
    with VideoWriter(clip, 25, lossless=True) as vw:
        for _ in range(3):
            vw.write(sbs)
    with pytest.warns(SiamdepthWarning, match="--layout side-by-side"):
        infer.check_input(Recording("sbs", "top-bottom", clip, rectified=True))
    with w.catch_warnings():
        w.simplefilter("error")
        infer.check_input(Recording("sbs", "side-by-side", clip, rectified=True))


def test_a_missing_file_of_a_manifest_names_the_recording(run_cli, tmp_path):
    from pipeline.io import manifest, stereo_io

    m = tmp_path / "m.toml"
    m.write_text('[[recording]]\nid = "case01"\nlayout = "side-by-side"\nvideo = "nope.mp4"\nrectified = true\n')
    r = run_cli("infer", "case01", "--manifest", str(m))
    assert r.exit_code == 1
    assert only_line(r) == f"error: {tmp_path / 'nope.mp4'}: no such file (key 'video' of recording 'case01')"
    (tmp_path / "nope.mp4").write_bytes(b"")
    rec = dataclasses.replace(manifest.load_manifest(m)[0], rectified=False, calibration=tmp_path / "gone.yaml")
    with pytest.raises(SiamdepthError, match=r"gone\.yaml: no such file \(key 'calibration' of recording 'case01'\)"):
        stereo_io.open_recording(rec)
    assert manifest.check_files(dataclasses.replace(rec, calibration=None)) is not None


def test_rectify_checks_rectified_input_and_names_the_other_layout(run_cli, tmp_path):
    off = write_pair_clip(tmp_path / "off.mkv", 3)
    r = run_cli("rectify", str(off), "--layout", "side-by-side", "--rectified", "--out", str(tmp_path / "o"))
    warn_lines = [ln for ln in r.output.splitlines() if ln.startswith("warning: ")]
    assert r.exit_code == 0 and len(warn_lines) == 1 and "lie 3.0 px apart vertically" in warn_lines[0], r.output
    calib = tmp_path / "c.yaml"
    write_calibration_yaml(calib, centred_calib((320, 240)))  # the clip's views: 320x240 side by side
    r = run_cli("rectify", str(off), "--layout", "top-bottom", "--calib", str(calib), "--out", str(tmp_path / "p"))
    assert r.exit_code == 1 and "(top-bottom assumed; try --layout side-by-side)" in r.output, r.output
