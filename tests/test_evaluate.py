"""Eval stage: naming/size rules, the one scoring path, the stage protocol (cache, reuse, export, default
--out) and `siamdepth eval` end to end on a tiny recording with ground truth."""
from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
import torch
from helpers import two_plane_scene

from models import refine, scoring
from pipeline import baselines, metrics
from pipeline.checkpoint import load_model, save_checkpoint
from pipeline.errors import SiamdepthError
from pipeline.inputs import RecordingInput
from pipeline.io import cache
from pipeline.io.calib import StereoCalibration, write_calibration_yaml
from pipeline.io.video import VideoWriter
from pipeline.precision import pick_precision
from pipeline.stages import eval_methods, eval_report, evaluate
from pipeline.stages.adapt import AdaptConfig

W, H, N = 64, 32, 6
FOCAL, BASELINE = 60.0, 5.0


def make_recording(root, n=N, gt=True):
    """One side-by-side lossless test recording (two-plane scenes moving by 1 px a frame), an identity
    calibration (rectification leaves it unchanged) and GT in the synthetic format (uint16 x256, 0 invalid)."""
    root.mkdir(parents=True, exist_ok=True)
    gts = {"left": [], "right": [], "occ_left": [], "occ_right": []}
    with VideoWriter(root / "stereo.mkv", 25, lossless=True) as vw:
        for i in range(n):
            left, right, gl, gr, ol, orr = two_plane_scene(W, H, d_bg=3, d_fg=7, fg=(24 + i, 44 + i), seed=i)
            vw.write(np.concatenate([left, right], axis=1))
            for k, v in zip(gts, (gl, gr, ol, orr), strict=True):
                gts[k].append(v)
    K = np.array([[FOCAL, 0, (W - 1) / 2], [0, FOCAL, (H - 1) / 2], [0, 0, 1]])
    write_calibration_yaml(root / "calib.yaml", StereoCalibration(K, np.zeros(5), K.copy(), np.zeros(5), np.eye(3),
                                                                  np.array([-BASELINE, 0, 0]), (W, H)))
    lines = ['[[recording]]', 'id = "tiny"', 'layout = "side-by-side"', 'video = "stereo.mkv"',
             'calibration = "calib.yaml"', 'split = "test"']
    if gt:
        enc = {k: np.stack(v) for k, v in gts.items()}
        for k in ("left", "right"):
            enc[k] = np.where(np.isfinite(enc[k]), np.round(np.nan_to_num(enc[k]) * 256), 0).astype(np.uint16)
        np.savez(root / "gt.npz", scale=np.float32(256), **enc)
        lines.append('ground_truth = "gt.npz"')
    (root / "tiny.toml").write_text("\n".join(lines) + "\n")
    return root / "tiny.toml"


def make_checkpoint(path, arch="siamese", preset="paper", width=0.125, size=(W, H), seed=0):
    from models.stereo import StereoNet, StereoNetConfig

    torch.manual_seed(seed)
    cfg = StereoNetConfig(arch=arch, width=width)
    config = {"name": "tiny", "model": dataclasses.asdict(cfg), "loss": {"preset": preset}, "size": list(size)}
    return save_checkpoint(path, model=StereoNet(cfg), epoch=1, config=config)


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# ----------------------------------------------------------------------------------------------
# pure rules


def test_network_names_and_uniqueness():
    assert eval_methods.network_name({"model": {"arch": "basic", "width": 1.0}, "loss": {"preset": "paper"}}) == "Basic"
    assert eval_methods.network_name({"model": {"arch": "siamese"}, "loss": {"preset": "plus"}}) == "Siamese-plus"
    assert eval_methods.network_name({"model": {"arch": "siamese", "width": 0.25, "max_disp": 0.2}}) == \
        "Siamese-w0.25-md0.2"
    adapted = {"model": {"arch": "match"}, "adapted_from": {"recording": "synth08", "checkpoint": "b.pt"}}
    assert eval_methods.network_name(adapted) == "Match+adapt synth08"  # not the base network's name
    runs = [{"model": {"arch": "match"}, "seed": s} for s in (0, 1)] + [{"model": {"arch": "basic"}, "seed": 0}]
    assert eval_methods.distinct_names(runs) == ["Match-seed0", "Match-seed1", "Basic"]  # two runs of one recipe
    assert eval_methods.distinct_names([runs[0], runs[0]]) == ["Match", "Match"]  # left to unique_names
    assert eval_methods.unique_names(["Basic", "Siamese", "Siamese", "Siamese-2", "Siamese"]) == \
        ["Basic", "Siamese", "Siamese-3", "Siamese-2", "Siamese-4"]


def test_select_frames_and_methods():
    assert evaluate.select_frames([5, 4], stride=2) == [[0, 2, 4], [0, 2]]
    assert evaluate.select_frames([5, 4], stride=1, max_frames=6) == [[0, 1, 2, 3, 4], [0]]
    assert eval_methods.parse_methods("sgbm, nets,SGBM") == ["SGBM", "nets"]
    with pytest.raises(SiamdepthError, match="unknown method 'SPS'"):
        eval_methods.parse_methods("SGBM,SPS")


def test_size_comes_from_checkpoints_and_must_agree(tmp_path):
    dev = torch.device("cpu")
    a = eval_methods.load_networks([make_checkpoint(tmp_path / "a.pt", size=(64, 32))], dev)
    b = eval_methods.load_networks([make_checkpoint(tmp_path / "b.pt", arch="basic", size=(96, 64))], dev)
    assert eval_methods.resolve_size(a, None) == (64, 32)
    assert eval_methods.resolve_size([], None) == (192, 96)
    assert eval_methods.resolve_size([], (96, 64)) == (96, 64)
    with pytest.raises(SiamdepthError, match="different sizes"):
        eval_methods.resolve_size(a + b, None)
    assert eval_methods.resolve_size(a + b, (128, 64)) == (128, 64)  # --size: any size the networks can take
    m = eval_methods.load_networks([make_checkpoint(tmp_path / "m.pt", arch="match", size=(64, 32))], dev)
    assert eval_methods.resolve_size(m, (72, 40)) == (72, 40)
    with pytest.raises(SiamdepthError, match="the siamese network cannot take it: width and height must be "
                                             "positive multiples of 32"):
        eval_methods.resolve_size(a + m, (72, 40))
    with pytest.raises(SiamdepthError, match="fewer than 2 volume levels"):
        eval_methods.resolve_size(m, (12, 8))


# ----------------------------------------------------------------------------------------------
# end to end


@pytest.mark.slow
def test_eval_end_to_end_table_files_and_figures(tmp_path, run_cli):
    manifest = make_recording(tmp_path / "rec")
    ck_b = make_checkpoint(tmp_path / "basic.pt", arch="basic")
    ck_s = make_checkpoint(tmp_path / "siamese.pt", arch="siamese", seed=1)
    ck_p = make_checkpoint(tmp_path / "plus.pt", arch="siamese", preset="plus", seed=2)
    out = tmp_path / "eval"
    r = run_cli("eval", "--manifest", str(manifest), "--checkpoint", str(ck_b),  # stdout and stderr apart
                "--checkpoint", str(ck_s), "--checkpoint", str(ck_p), "--out", str(out))
    code, stdout, stderr = r.exit_code, r.stdout, r.stderr
    assert code == 0, stdout + stderr
    assert stdout.strip().splitlines()[-1] == str(out)  # the folder is the last line
    printed = [ln.split("|")[1].strip(" *") for ln in stdout.splitlines() if ln.startswith("| ")]
    assert {"SGBM", "BM", "Basic-w0.125", "SPS", "Siamese"} <= set(printed)  # the table is printed
    assert "eval SGBM" in stderr  # tqdm progress

    rows = read_csv(out / "table2.csv")
    assert set(eval_report.COLUMNS) <= set(rows[0])
    by = {(x["method"], x["source"]): x for x in rows}
    elas_ok = baselines.elas_status() is None
    # tiny networks (width 0.125) carry the width suffix
    basic, siamese, plus = "Basic-w0.125", "Siamese-w0.125", "Siamese-plus-w0.125"
    measured = ["SGBM", "BM", basic, siamese, plus] + (["ELAS"] if elas_ok else [])
    for m in measured:
        row = by[(m, "measured")]
        assert 0 < float(row["mean_ssim"]) <= 1 and float(row["std_ssim"]) >= 0
        for k in ("epe_px", "bad1_pct", "bad3_pct", "absrel", "rmse_mm", "density_pct", "fps"):
            assert np.isfinite(float(row[k])), (m, k)
        assert int(row["frames"]) == N
        per_frame = read_csv(out / f"frames_{m}.csv")
        assert [int(f["frame"]) for f in per_frame] == list(range(N))
        s = np.array([[float(f["ssim_left"]), float(f["ssim_right"])] for f in per_frame])
        assert float(row["mean_ssim"]) == pytest.approx(s.mean(), abs=1e-5)  # both views pooled
        assert float(row["std_ssim"]) == pytest.approx(s.std(), abs=1e-5)
    if not elas_ok:
        assert by[("ELAS", "not available")]["note"].startswith("pyelas is not installed")
    # the classical matchers find this easy scene; untrained networks do not
    assert float(by[("SGBM", "measured")]["epe_px"]) < 0.5
    assert float(by[("SGBM", "measured")]["mean_ssim"]) > float(by[(siamese, "measured")]["mean_ssim"])
    assert float(by[(basic, "measured")]["density_pct"]) == 100.0
    assert 50 < float(by[("SGBM", "measured")]["density_pct"]) < 100  # occlusions / out of view: not estimated
    # the paper's rows, as the paper's
    for name, mean, std in eval_report.PAPER_TABLE2:
        p = by[(name, "paper")]
        assert (float(p["mean_ssim"]), float(p["std_ssim"])) == (mean, std)
        assert p["epe_px"] == "" and "not this data" in p["note"]
    assert by[("SPS", "not run")]["mean_ssim"] == ""
    md = (out / "table2.md").read_text()
    assert "paper (their in-vivo data)" in md and "EPE (px @ 64x32)" in md and "| SPS |" in md
    for png in ("ssim_box.png", "qualitative.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads((out / "eval.json").read_text())
    assert meta["size"] == [64, 32] and meta["gt_frames"] == N
    assert meta["methods"]["SGBM"]["settings"]["num_disparities"] == 32
    assert meta["methods"][plus]["settings"]["loss_preset"] == "plus"
    assert not list(tmp_path.glob(".eval.*"))  # no temporary folders left


def test_eval_without_gt_and_elas_absent(tmp_path, run_cli, monkeypatch):
    def missing():
        raise ImportError("No module named 'elas'")

    monkeypatch.setattr(baselines, "_import_elas", missing)
    manifest = make_recording(tmp_path / "rec", n=4, gt=False)
    out = tmp_path / "eval"
    r = run_cli("eval", "--manifest", str(manifest), "--methods", "ELAS,SGBM", "--size", "64x32",
                "--max-frames", "3", "--out", str(out))
    assert r.exit_code == 0, r.output
    rows = {(x["method"], x["source"]): x for x in read_csv(out / "table2.csv")}
    assert "pyelas is not installed" in rows[("ELAS", "not available")]["note"]
    assert rows[("ELAS", "not available")]["mean_ssim"] == ""
    sgbm = rows[("SGBM", "measured")]
    assert int(sgbm["frames"]) == 3 and sgbm["epe_px"] == ""  # no GT: no GT metrics
    assert 50 < float(sgbm["density_pct"]) < 100  # of all pixels, before the fill
    assert "ELAS: not available" in (out / "table2.md").read_text()
    assert not (out / "frames_ELAS.csv").exists()


def test_eval_replaces_own_output_refuses_foreign_folder(tmp_path, run_cli, monkeypatch, isolated_cache):
    manifest = make_recording(tmp_path / "rec", n=2, gt=False)
    out = tmp_path / "eval"
    args = ("eval", "--manifest", str(manifest), "--methods", "BM", "--size", "64x32", "--out", str(out))
    assert run_cli(*args).exit_code == 0
    first = (out / "eval.json").read_text()
    (entry,) = [p for p in (isolated_cache / "eval").iterdir() if cache.is_done(p)]
    assert json.loads(first)["key"] == entry.name and not (out / cache.MANIFEST).exists()
    stamp = (out / "table2.md").stat().st_mtime_ns

    def no_work(*a, **k):
        raise AssertionError("an identical rerun measured again")

    with monkeypatch.context() as m:  # same recordings, checkpoints and settings: reused, nothing measured
        m.setattr(evaluate, "evaluate_method", no_work)
        r = run_cli(*args)
        assert r.exit_code == 0 and "eval: reused" in r.output, r.output
        r = run_cli(*args, "--batch-size", "3")  # the batch size changes the speed only: not in the key
        assert r.exit_code == 0 and "eval: reused" in r.output, r.output
    assert (out / "eval.json").read_text() == first
    assert (out / "table2.md").stat().st_mtime_ns == stamp  # --out held it already: nothing copied
    (out / "qualitative.png").unlink()  # our own folder, one file gone: exported again from the cache
    with monkeypatch.context() as m:
        m.setattr(evaluate, "evaluate_method", no_work)
        assert run_cli(*args).exit_code == 0
    assert (out / "qualitative.png").read_bytes() == (entry / "qualitative.png").read_bytes()
    r = run_cli(*args[:-2], "--stride", "2", "--out", str(out))  # a changed setting: recomputed, replaced
    assert r.exit_code == 0 and "eval: reused" not in r.output, r.output
    assert (out / "eval.json").read_text() != first
    assert len([p for p in (isolated_cache / "eval").iterdir() if cache.is_done(p)]) == 2
    (out / "notes.txt").write_text("mine")
    r = run_cli(*args)
    assert r.exit_code == 1
    assert f"error: {out}: refusing to replace" in r.output and "notes.txt" in r.output
    assert (out / "notes.txt").read_text() == "mine" and (out / "table2.md").exists()


def test_eval_key_follows_inputs_not_batch_size(tmp_path):
    """The stage declaration: ingest keys and checkpoint hashes are deps; precision and device type are
    params; the batch size is not part of it."""
    manifest = make_recording(tmp_path / "rec", n=2, gt=False)
    ck = make_checkpoint(tmp_path / "s.pt")

    def setup(batch_size=8, checkpoints=(ck,), methods=("BM", "nets"), **kw):
        opts = evaluate.EvalOptions(device="cpu", batch_size=batch_size, n_qualitative=3, progress=False, **kw)
        return evaluate.prepare(evaluate.EvalConfig(manifest, checkpoints, methods, opts), log=lambda s: None,
                                store=cache.Cache.resolve())

    a = setup().stage()
    assert a.name == "eval" and a.version == evaluate.VERSION
    assert a.params["precision"] == pick_precision(torch.device("cpu"), "auto") and a.params["device"] == "cpu"
    assert a.deps["checkpoints"] == [cache.file_identity(ck)["sha256"]]
    assert len(a.deps["ingest"]) == 1 and "batch_size" not in a.params
    assert setup(batch_size=2).stage().key == a.key
    assert setup(stride=2).stage().key != a.key
    assert setup(methods=["BM"], checkpoints=[]).stage().key != a.key
    other = make_checkpoint(tmp_path / "t.pt", seed=5)
    assert setup(checkpoints=[other]).stage().key != a.key


def test_an_eval_config_checks_its_options_and_run_returns_the_table_folder(tmp_path):
    """``EvalConfig`` fails on construction, naming the option, where its options do not fit together; ``run``
    writes Table 2 into ``out`` and returns that folder."""
    manifest = make_recording(tmp_path / "rec", n=2, gt=False)
    ck = tmp_path / "s.pt"
    with pytest.raises(SiamdepthError, match="--methods asks for 'nets' but no --checkpoint"):
        evaluate.EvalConfig(manifest, (), ("SGBM", "nets"))
    with pytest.raises(SiamdepthError, match="--steps"):
        evaluate.EvalConfig(manifest, (ck,), options=evaluate.EvalOptions(adapt_cfg=AdaptConfig(steps=0)))
    with pytest.raises(SiamdepthError, match="not among the evaluated checkpoints"):
        evaluate.EvalConfig(manifest, (ck,), options=evaluate.EvalOptions(adapt_cfg=AdaptConfig()),
                            adapt_checkpoints=[tmp_path / "t.pt"])
    plain = evaluate.EvalConfig(str(manifest))
    assert plain.methods == tuple(eval_methods.DEFAULT_METHODS) and plain.out_dir == evaluate.default_out(manifest)
    cfg = evaluate.EvalConfig(manifest, (), ["BM"], evaluate.EvalOptions(size=(64, 32), progress=False),
                              out=tmp_path / "o")
    assert evaluate.run(cfg, cache.Cache.resolve()) == tmp_path / "o"
    assert [r["method"] for r in eval_report.read_csv(tmp_path / "o" / eval_report.TABLE_CSV) if r["source"] == "measured"] == ["BM"]


def test_eval_failure_leaves_no_output(tmp_path, monkeypatch, isolated_cache):
    manifest = make_recording(tmp_path / "rec", n=2, gt=False)
    out = tmp_path / "eval"

    def boom(*a, **k):
        raise RuntimeError("plot failed")

    monkeypatch.setattr(eval_report, "plot_qualitative", boom)
    with pytest.raises(RuntimeError, match="plot failed"):
        evaluate.run_eval(evaluate.EvalConfig(manifest, (), ["BM"],
                                              evaluate.EvalOptions(size=(64, 32), progress=False),
                                              out=out))
    assert not out.exists() and not list(tmp_path.glob(".eval*"))
    assert not [p for p in (isolated_cache / "eval").iterdir() if p.is_dir()]  # no entry, no temporary folder


def test_default_out_depends_on_the_manifest(tmp_path, run_cli, monkeypatch):
    from pipeline.io.manifest import DEFAULT_MANIFEST

    assert evaluate.default_out(DEFAULT_MANIFEST) == evaluate.DEFAULT_OUT == evaluate.Path("outputs/eval")
    assert evaluate.default_out("some/where/mine.toml") == evaluate.Path("outputs/eval-mine")
    assert evaluate.default_out("my list.toml") == evaluate.Path("outputs/eval-my_list")
    manifest = make_recording(tmp_path / "rec", n=2, gt=False)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    r = run_cli("eval", "--manifest", str(manifest), "--methods", "BM", "--size", "64x32")
    assert r.exit_code == 0, r.output
    assert r.stdout.strip().splitlines()[-1] == "outputs/eval-tiny"
    assert (work / "outputs/eval-tiny/table2.csv").is_file() and not (work / "outputs/eval").exists()
    r = run_cli("eval", "--help")
    assert "outputs/eval-<manifest stem>" in " ".join(r.stdout.split())


def test_scores_come_from_models_scoring(tmp_path):
    """Networks: ``scoring.predict_disparity`` under the "auto" precision, matchers: their filled maps; both
    through ``scoring.reconstruction_ssim``; Table 2 pools the per-image SSIMs of both views."""
    manifest = make_recording(tmp_path / "rec", n=3, gt=False)
    ck = make_checkpoint(tmp_path / "s.pt")
    rep = evaluate.run_eval(evaluate.EvalConfig(manifest, [ck],
                                                ["SGBM", "nets"],
                                                evaluate.EvalOptions(device="cpu", batch_size=2, progress=False),
                                                out=tmp_path / "o"))
    dev = torch.device("cpu")
    (rec,) = evaluate.load_test_set(manifest, "test", (W, H), progress=False)
    pair = np.asarray(rec.frames[rec.indices])
    left, right = eval_methods.to_tensor(pair[:, 0], dev), eval_methods.to_tensor(pair[:, 1], dev)
    lm = load_model(ck, dev)
    _, _, s_l, s_r = scoring.score_network(lm.model, left, right, pick_precision(dev, "auto"),
                                           scoring.POSTPROCESS)  # eval's defaults
    sgbm = baselines.make_matcher("SGBM", (W, H))
    maps = [sgbm.compute(a, b) for a, b in zip(pair[:, 0], pair[:, 1], strict=True)]
    d_l = torch.from_numpy(np.stack([m.disp_left for m in maps]))[:, None]
    d_r = torch.from_numpy(np.stack([m.disp_right for m in maps]))[:, None]
    m_l, m_r = scoring.reconstruction_ssim(left, right, d_l, d_r)
    by = {r["method"]: r for r in rep.rows if r["source"] == "measured"}
    for name, (a, b) in (("Siamese-w0.125", (s_l, s_r)), ("SGBM", (m_l, m_r))):
        frames = read_csv(tmp_path / "o" / f"frames_{name}.csv")
        np.testing.assert_allclose([float(f["ssim_left"]) for f in frames], a.double().numpy(), atol=1e-5)
        np.testing.assert_allclose([float(f["ssim_right"]) for f in frames], b.double().numpy(), atol=1e-5)
        mean, std = metrics.pooled_ssim(a.double().numpy(), b.double().numpy())
        assert float(by[name]["mean_ssim"]) == pytest.approx(mean, abs=1e-5)
        assert float(by[name]["std_ssim"]) == pytest.approx(std, abs=1e-5)


def test_eval_user_errors(tmp_path, run_cli):
    manifest = make_recording(tmp_path / "rec", n=2, gt=False)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    r = run_cli("eval", "--manifest", str(manifest), "--checkpoint", str(bad), "--out", str(tmp_path / "o"))
    assert r.exit_code == 1 and f"error: {bad}:" in r.output
    r = run_cli("eval", "--manifest", str(manifest), "--methods", "nets", "--out", str(tmp_path / "o"))
    assert r.exit_code == 1 and "no --checkpoint" in r.output
    for extra, msg in ((["--no-refine", "--refine-calls", "2"], "--no-refine"), (["--refine-calls", "99"],
                                                                                  "refine-calls")):
        r = run_cli("eval", "--manifest", str(manifest), *extra, "--out", str(tmp_path / "o"))
        assert r.exit_code == 1 and msg in r.output and len(r.output.strip().splitlines()) == 1
    r = run_cli("eval", "--manifest", str(manifest), "--methods", "ELAS,SGBM,BM,nets", "--max-frames", "1",
                "--size", "64x32", "--out", str(tmp_path / "old-default"))
    assert r.exit_code == 0 and "matchers only" in r.output  # the default before the GT row: still a note
    r = run_cli("eval", "--manifest", str(manifest), "--split", "train", "--out", str(tmp_path / "o"))
    assert r.exit_code == 1 and "no recordings with split = 'train'" in r.output
    r = run_cli("eval", "--manifest", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o"))
    assert r.exit_code == 1 and "manifest not found" in r.output
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["siamese", "match"])
def test_table2_mean_equals_infer_summary(tmp_path, arch):
    """One checkpoint, one recording, all its frames: infer's summary.json and Table 2 give the same mean SSIM
    (both go through models.scoring under the "auto" precision and pool both views) to 1e-4, for the paper's
    network and the two-view one alike."""
    from pipeline.stages import infer

    manifest = make_recording(tmp_path / "rec", n=5, gt=False)
    ck = make_checkpoint(tmp_path / "s.pt", arch=arch, seed=3)
    cfg = infer.InferConfig(RecordingInput(manifest_path=manifest, split="test"),
                            infer.InferOptions(device="cpu", progress=False), checkpoint=ck, out=tmp_path / "inf")
    assert infer.run(cfg, cache.Cache.resolve(), log=lambda s: None) == tmp_path / "inf"
    summary = json.loads((tmp_path / "inf" / "tiny" / "summary.json").read_text())
    evaluate.run_eval(evaluate.EvalConfig(manifest, [ck], ["nets"],
                                          evaluate.EvalOptions(device="cpu", progress=False),
                                          out=tmp_path / "ev"))
    (row,) = [r for r in read_csv(tmp_path / "ev" / "table2.csv") if r["source"] == "measured"]
    assert summary["frames"] == int(row["frames"]) == 5
    assert float(row["mean_ssim"]) == pytest.approx(summary["table2"]["mean_ssim"], abs=1e-4)
    assert float(row["std_ssim"]) == pytest.approx(summary["table2"]["std_ssim"], abs=1e-4)


@pytest.mark.slow
def test_demo_trains_three_networks_infers_with_match_and_prints_table2(tmp_path, run_cli, monkeypatch):
    """`siamdepth demo` on a tiny recording: synth, dataset and training stand in (tiny checkpoints), infer and
    eval are the real stages. Basic, Siamese, match train in that order, infer uses the match best.pt (not whatever
    is latest), Table 2 is printed and its Match mean SSIM equals infer's summary.json (1e-4)."""
    from pipeline import demo
    from pipeline.stages import infer

    manifest = make_recording(tmp_path / "rec", n=4, gt=False)
    monkeypatch.setattr(demo, "DEFAULT_MANIFEST", manifest)
    monkeypatch.setattr(evaluate, "DEFAULT_MANIFEST", manifest)  # the demo's Table 2 goes to outputs/eval
    monkeypatch.setattr(demo.synth, "generate", lambda *a, **k: (manifest, False))
    monkeypatch.setattr(demo.sample, "build_dataset", lambda m, pairs, seed, log, store: tmp_path / "dataset")
    trained = []

    def fake_train(cfg, dataset, resume=False, store=None):
        assert dataset == tmp_path / "dataset" and resume
        trained.append(cfg.model.arch)
        run = tmp_path / "runs" / cfg.name
        make_checkpoint(run / "best.pt", arch=cfg.model.arch, width=cfg.model.width, seed=len(trained))
        return run

    monkeypatch.setattr(demo.train, "main", fake_train)
    monkeypatch.setattr(demo, "ADAPT", AdaptConfig(steps=2, batch_size=2, eval_every=2, eval_frames=2))
    monkeypatch.chdir(tmp_path)
    r = run_cli("demo", "--pairs", "10")
    assert r.exit_code == 0, r.output
    assert trained == ["basic", "siamese", "match"]
    summary = json.loads((tmp_path / infer.DEFAULT_OUT_ROOT / "tiny" / "summary.json").read_text())
    net = tmp_path / "runs" / demo.MATCH / "best.pt"
    assert summary["checkpoint"]["sha256"] == cache.file_identity(net)["sha256"]
    rows = read_csv(tmp_path / evaluate.DEFAULT_OUT / "table2.csv")
    measured = [x["method"] for x in rows if x["source"] == "measured"]
    nets = [m.split("-")[0] + m[len(m.split("+")[0]):] for m in measured
            if m.split("-")[0].split("+")[0] in ("Match", "Siamese", "Basic")]
    assert nets == ["Match", "Match+adapt", "Match+adapt (held-out block)",  # after the matchers
                    "Siamese", "Basic"]  # with an ADAPT config, the demo adapts the match network only
    printed = [ln.split("|")[1].strip(" *") for ln in r.stdout.splitlines() if ln.startswith("| ")]
    assert set(measured) <= set(printed)  # Table 2 printed, the networks' own rows included
    (row,) = [x for x in rows if x["source"] == "measured" and x["method"].startswith("Match")
              and "adapt" not in x["method"]]
    assert float(row["mean_ssim"]) == pytest.approx(summary["table2"]["mean_ssim"], abs=1e-4)
    assert f"evaluation:      {evaluate.DEFAULT_OUT}" in r.stdout


def test_networks_maps_are_refined_and_filled_by_default(tmp_path, monkeypatch):
    """eval refines the networks' maps and fills their occlusions (``scoring.POSTPROCESS``); ``fill=False`` /
    ``refine_calls=0`` leave that step out: each equals
    ``scoring.score_network`` with those settings, and they are different stage entries."""
    from models.stereo import StereoNet, StereoNetConfig

    manifest = make_recording(tmp_path / "rec", n=3, gt=False)
    dev = torch.device("cpu")
    (rec,) = evaluate.load_test_set(manifest, "test", (W, H), progress=False)
    pair = np.asarray(rec.frames[rec.indices])
    left, right = eval_methods.to_tensor(pair[:, 0], dev), eval_methods.to_tensor(pair[:, 1], dev)
    torch.manual_seed(0)
    cfg = StereoNetConfig(arch="siamese", width=0.125)
    net = StereoNet(cfg)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # BatchNorm statistics of these frames: activations keep their scale
    with torch.no_grad():
        net.train()(left, right)
        net.autoencoder.conv0.weight.normal_(0, 0.3)  # a map that varies, so some pixels disagree
        net.autoencoder.conv0.bias.zero_()
    config = {"name": "tiny", "model": dataclasses.asdict(cfg), "loss": {"preset": "paper"}, "size": [W, H]}
    ck = save_checkpoint(tmp_path / "v.pt", model=net.eval(), epoch=1, config=config)
    lm = load_model(ck, dev)
    folders = set()
    for fill, ref, out in ((True, True, "both"), (False, True, "refined"), (True, False, "filled"),
                           (False, False, "raw")):
        post = scoring.PostprocessConfig(refine_calls=refine.WARPS if ref else 0, fill=fill)
        rep = evaluate.run_eval(evaluate.EvalConfig(manifest, [ck],
                                                    ["nets"],
                                                    evaluate.EvalOptions(device="cpu", batch_size=2, progress=False, post=post),
                                                    out=tmp_path / out))
        folders.add(rep.folder)
        _, _, s_l, _ = scoring.score_network(lm.model, left, right, pick_precision(dev, "auto"), post)
        frames = read_csv(tmp_path / out / "frames_Siamese-w0.125.csv")
        np.testing.assert_allclose([float(f["ssim_left"]) for f in frames], s_l.double().numpy(), atol=1e-5)
        (row,) = [r for r in rep.rows if r["method"] == "Siamese-w0.125"]
        assert (float(row["density_pct"]) < 100) is fill  # density: the pixels that passed the check
        meta = json.loads((tmp_path / out / "eval.json").read_text())
        assert meta["fill_occlusions"] is fill
        assert meta["methods"]["Siamese-w0.125"]["settings"]["fill_occlusions"] is fill
        assert meta["refine"] == (refine.WARPS if ref else 0)  # the solver calls
        assert meta["methods"]["Siamese-w0.125"]["settings"]["refine"] == (refine.settings() if ref else False)
    assert len(folders) == 4
    two = evaluate.run_eval(evaluate.EvalConfig(manifest, [ck], ["nets"],
                                                evaluate.EvalOptions(device="cpu", batch_size=2, progress=False, post=scoring.PostprocessConfig(2)),
                                                out=tmp_path / "two"))  # --refine-calls 2
    _, _, s_l, _ = scoring.score_network(lm.model, left, right, pick_precision(dev, "auto"), scoring.PostprocessConfig(2))
    frames = read_csv(tmp_path / "two" / "frames_Siamese-w0.125.csv")
    np.testing.assert_allclose([float(f["ssim_left"]) for f in frames], s_l.double().numpy(), atol=1e-5)
    meta = json.loads((tmp_path / "two" / "eval.json").read_text())
    assert meta["methods"]["Siamese-w0.125"]["settings"]["refine"]["warps"] == meta["refine"] == 2
    default = read_csv(tmp_path / "both" / "frames_Siamese-w0.125.csv")
    assert max(abs(float(a["ssim_left"]) - float(b["ssim_left"])) for a, b in zip(frames, default, strict=True)) > 1e-4
    six = evaluate.run_eval(evaluate.EvalConfig(manifest, [ck], ["nets"],
                                                evaluate.EvalOptions(device="cpu", batch_size=2, progress=False, post=scoring.PostprocessConfig(refine.WARPS)),
                                                out=tmp_path / "six"))
    assert two.folder not in folders and six.folder in folders  # the default's count is the default's entry
    monkeypatch.setattr(scoring, "settings", lambda *a: {**refine.settings(), "warps": 99})
    rep = evaluate.run_eval(evaluate.EvalConfig(manifest, [ck], ["nets"],
                                                evaluate.EvalOptions(device="cpu", batch_size=2, progress=False),
                                                out=tmp_path / "w99"))
    assert rep.folder not in folders  # the refinement's settings are in the key
    raw, filled, refined = (read_csv(tmp_path / o / "frames_Siamese-w0.125.csv") for o in ("raw", "filled", "refined"))
    for other in (filled, refined):  # each step did something
        assert any(abs(float(a["ssim_left"]) - float(b["ssim_left"])) > 1e-4 for a, b in zip(raw, other, strict=True))


def test_ground_truth_row_is_the_gt_through_the_same_warp(tmp_path, run_cli):
    """``GT``: a reference row (not bolded, no speed) whose per-frame SSIMs are the reconstructions from each frame's
    own ground truth (recomputed here from gt.npz, out-of-view pixels filled as a matcher's); EPE 0 by definition.
    The scene moves by a pixel a frame, so a row built from another frame's GT would differ."""
    manifest = make_recording(tmp_path / "rec")
    out = tmp_path / "eval"
    r = run_cli("eval", "--manifest", str(manifest), "--methods", "SGBM,gt", "--size", "64x32", "--out", str(out))
    assert r.exit_code == 0, r.output
    rows = {(x["method"], x["source"]): x for x in read_csv(out / "table2.csv")}
    gt_row = rows[(eval_methods.GROUND_TRUTH, eval_methods.REFERENCE)]
    assert float(gt_row["epe_px"]) == 0 and float(gt_row["bad1_pct"]) == 0 and gt_row["fps"] == ""
    assert int(gt_row["frames"]) == N
    md = (out / "table2.md").read_text()
    assert "| ground truth |" in md and "**ground truth**" not in md and "source `reference`" in md
    (rec,) = evaluate.load_test_set(manifest, "test", (W, H), progress=False)
    enc = np.load(tmp_path / "rec" / "gt.npz")
    per_frame = read_csv(out / eval_report.frames_csv_name(eval_methods.GROUND_TRUTH))
    for f, got in enumerate(per_frame):
        maps = []
        for view in ("left", "right"):
            d = enc[view][f].astype(np.float64) / 256
            maps.append(torch.from_numpy(baselines.fill_invalid(d, enc[view][f] > 0))[None, None])
        pair = torch.from_numpy(np.array(rec.frames[f])).permute(0, 3, 1, 2).float()[:, None] / 255
        s_l, s_r = scoring.reconstruction_ssim(pair[0], pair[1], *maps)
        assert (float(got["ssim_left"]), float(got["ssim_right"])) == pytest.approx((float(s_l), float(s_r)),
                                                                                     abs=1e-5)
    assert min(float(x["ssim_left"]) for x in per_frame) > 0.9


def test_ground_truth_row_needs_every_recordings_gt(tmp_path, run_cli):
    manifest = make_recording(tmp_path / "rec", n=3, gt=False)
    out = tmp_path / "eval"
    r = run_cli("eval", "--manifest", str(manifest), "--methods", "SGBM,GT", "--size", "64x32", "--out", str(out))
    assert r.exit_code == 0, r.output
    assert "no ground-truth row" in r.output
    assert [x["method"] for x in read_csv(out / "table2.csv") if x["source"] in ("measured", "reference")] == ["SGBM"]
    with pytest.raises(SiamdepthError, match="no ground truth for tiny"):
        eval_methods.GroundTruthMethod(evaluate.load_test_set(manifest, "test", (W, H), progress=False))


def test_qualitative_columns_leave_out_empty_and_reference_rows(tmp_path):
    sgbm = eval_report.MethodResult("SGBM", qualitative={1: np.ones((H, W), np.float32)})
    held = eval_report.MethodResult("net+adapt (held-out block)", qualitative={})  # measured on other frames
    gt = eval_report.MethodResult(eval_methods.GROUND_TRUTH, source=eval_methods.REFERENCE,
                                  qualitative={1: np.ones((H, W), np.float32)})
    assert [r.name for r in eval_report.qualitative_columns([sgbm, held, gt], (1, 5))] == ["SGBM"]
    assert eval_report.qualitative_columns([held, gt], (1,)) == []
    (rec,) = evaluate.load_test_set(make_recording(tmp_path / "rec", n=3), "test", (W, H), progress=False)
    eval_report.plot_qualitative([rec], [held], (1,), tmp_path / "q.png")  # only the input and GT columns
    assert (tmp_path / "q.png").read_bytes()[:4] == b"\x89PNG"


def test_the_qualitative_colour_bar_names_its_pixels(tmp_path, monkeypatch):
    """qualitative.png's bar is in pixels of the evaluation size, and says so."""
    from matplotlib.figure import Figure

    labels = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, path, **k: labels.extend(
        a.get_ylabel() for a in fig.axes if a.get_ylabel()))
    (rec,) = evaluate.load_test_set(make_recording(tmp_path / "rec", n=3), "test", (W, H), progress=False)
    sgbm = eval_report.MethodResult("SGBM", qualitative={1: np.ones((H, W), np.float32)})
    eval_report.plot_qualitative([rec], [sgbm], (1,), tmp_path / "q.png")
    assert labels == [f"disparity (px of the {W}x{H} evaluation size), brighter = nearer"]
