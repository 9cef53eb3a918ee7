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
    assert summary["method"] == "SGBM" and summary["params"]["refine"] == infer.refine_settings(False)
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
        r = infer.infer_recording(rec, lm, out=tmp_path / "gap", device="cpu", precision="fp32", progress=False,
                                  refine=False, fill_occlusions=False)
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
