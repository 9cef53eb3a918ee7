"""Each Table 2 row is a cache entry of its own (pipeline/stages/eval_score.py): evals share the rows they hold."""
from __future__ import annotations

import json
import math

import numpy as np
from test_evaluate import make_checkpoint, make_recording

from models.scoring import PostprocessConfig
from pipeline import metrics
from pipeline.io import cache, environment
from pipeline.stages import eval_report, eval_score, evaluate

NO_REFINE = PostprocessConfig(refine_calls=0)  # filled, not refined


class _Net:
    def __init__(self, sha, path):
        self.name, self.sha, self.path = "Siamese", sha, path

    def settings(self):
        return {"checkpoint": self.path, "sha256": self.sha, "precision": "bf16", "refine": {"calls": 6}}


def test_identity_is_the_settings_without_paths_or_name():
    a, b = _Net("abc", "/x/best.pt"), _Net("abc", "/elsewhere/best.pt")
    b.name = "Siamese-2"
    assert eval_score.identity(a) == eval_score.identity(b) == {
        "kind": "_Net", "source": "measured", "settings": {"sha256": "abc", "precision": "bf16", "refine": {"calls": 6}}}
    assert eval_score.identity(_Net("abd", "/x/best.pt")) != eval_score.identity(a)
    nested = {"adapted": {"r1": a.settings()}, "held_from": {"r1": 3}}
    assert eval_score._without_paths(nested) == {"adapted": {"r1": {"sha256": "abc", "precision": "bf16",
                                                                    "refine": {"calls": 6}}}, "held_from": {"r1": 3}}


def test_matchers_differ_by_class_and_the_code_version_is_in_the_key(tmp_path):
    from pipeline import baselines
    from pipeline.stages.eval_methods import MatcherMethod

    class Same(baselines.Matcher):  # a matcher with another class but the same settings
        def _match_left(self, left, right):
            raise AssertionError

        def settings(self):
            return {}

    class Other(Same):
        pass

    a, b = MatcherMethod(Same(16)), MatcherMethod(Other(16))
    assert eval_score.identity(a) != eval_score.identity(b)
    test_set = []
    kw = dict(size=(8, 4), qualitative=(), precision="fp32", device_type="cpu")
    assert (eval_score.declare(a, test_set, measure_version=6, **kw).key
            != eval_score.declare(a, test_set, measure_version=7, **kw).key)


def test_a_result_saved_and_loaded_is_the_same(tmp_path):
    gt = metrics.FrameGT(0.25, 0.24, 3.0, 1.0, 0.03, 7.5, 95.0, 1200, 91.5)
    res = eval_report.MethodResult("SGBM", frames=[{"recording": "r", "frame": 0, "ssim_left": 0.9, "epe_px": math.nan}],
                                   ssim_left=np.array([0.9, 0.8]), ssim_right=np.array([0.7, 0.6]), gt=gt, gt_frames=2,
                                   density_all_pct=88.5, fps=120.0, seconds=0.5,
                                   qualitative={3: np.arange(6, dtype=np.float32).reshape(2, 3)})
    res.frames[0]["absrel"] = np.float32(0.5)  # a numpy scalar is saved as the number it is
    eval_score.save(res, tmp_path)
    back = eval_score.load(tmp_path, "SGBM-2", {"k": 1})
    assert back.name == "SGBM-2" and back.settings == {"k": 1} and back.gt == gt and back.gt_frames == 2
    assert back.frames[0]["frame"] == 0 and back.frames[0]["ssim_left"] == 0.9 and math.isnan(back.frames[0]["epe_px"])
    assert back.frames[0]["absrel"] == 0.5
    np.testing.assert_array_equal(back.ssim_left, res.ssim_left)
    np.testing.assert_array_equal(back.ssim_right, res.ssim_right)
    assert list(back.qualitative) == [3] and np.array_equal(back.qualitative[3], res.qualitative[3])
    assert (back.density_all_pct, back.fps, back.seconds, back.source) == (88.5, 120.0, 0.5, "measured")


def test_evals_share_their_rows_and_measure_only_new_ones(tmp_path, monkeypatch):
    manifest = make_recording(tmp_path / "rec", n=3)
    ck = make_checkpoint(tmp_path / "s.pt")
    measured = []
    real = evaluate.evaluate_method

    def counting(method, *a, **k):
        measured.append(method.name)
        return real(method, *a, **k)

    monkeypatch.setattr(evaluate, "evaluate_method", counting)

    def table(methods, **kw):
        r = evaluate.run_eval(evaluate.EvalConfig(manifest, [ck], methods,
                                                  evaluate.EvalOptions(progress=False, **kw),
                                                  out=tmp_path / "out"))
        return {row["method"]: row for row in r.rows if row["source"] == "measured"}

    first = table(["SGBM", "nets"])
    assert sorted(measured) == ["SGBM", "Siamese-w0.125"]
    rows1 = json.loads((tmp_path / "out" / evaluate.EVAL_JSON).read_text())["rows"]
    second = table(["BM", "SGBM", "nets"])  # another eval (another key): only BM is new
    assert sorted(measured) == ["BM", "SGBM", "Siamese-w0.125"]
    rows2 = json.loads((tmp_path / "out" / evaluate.EVAL_JSON).read_text())["rows"]
    assert not rows1["SGBM"]["reused"] and rows2["SGBM"]["reused"] and not rows2["BM"]["reused"]
    assert rows2["SGBM"]["score"] == rows1["SGBM"]["score"] and rows2["SGBM"]["measured"] == rows1["SGBM"]["measured"]
    assert rows2["SGBM"]["cpu"] == environment.cpu()["model"]
    for name in ("SGBM", "Siamese-w0.125"):
        assert second[name] == first[name]  # the same figures, the speed of the run that measured them
    entries = [p for p in (cache.Cache.resolve().root / eval_score.STAGE).iterdir() if cache.is_done(p)]
    assert len(entries) == 3 and {cache.read_manifest(p)["method"] for p in entries} == {"BM", "SGBM",
                                                                                        "Siamese-w0.125"}
    table(["SGBM"], stride=2)  # other frames: measured again
    assert measured[-1] == "SGBM" and len(measured) == 4
    table(["nets"], post=NO_REFINE)  # other post-processing of the network's maps: measured again
    assert measured[-1] == "Siamese-w0.125" and len(measured) == 5
    other = make_checkpoint(tmp_path / "t.pt", seed=3)
    evaluate.run_eval(evaluate.EvalConfig(manifest, [other], ["nets"],
                                          evaluate.EvalOptions(progress=False),
                                          out=tmp_path / "out"))
    assert len(measured) == 6  # other weights
