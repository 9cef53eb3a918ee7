"""``siamdepth eval-seeds``: Table 2 over training seeds. The rules (seed parsing, config twins, per-recording
pooling, mean and std) on hand-made data; end to end on a tiny synthetic set (two recordings of 64x32, one
held out) with a tiny training (one epoch of two steps) for two seeds: the files, a seed's row against
``eval --checkpoint``, the matchers once, and a rerun that trains and scores nothing."""
from __future__ import annotations

import csv
import dataclasses
import json
import os
from types import SimpleNamespace

import numpy as np
import pytest
from helpers import tiny_config

from pipeline import metrics, synth
from pipeline.config import EvalConfig
from pipeline.errors import SiamdepthError
from pipeline.io import cache
from pipeline.stages import eval_seeds, evaluate, train
from pipeline.stages.adapt import AdaptConfig

SEEDS = [0, 1]
PAIRS = 32
MATCHERS = {"ELAS", "SGBM", "BM", "ground truth"}  # the deterministic rows (the GT's a reference)


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def num(cell: str) -> float:
    return float(cell) if cell else float("nan")


# ----------------------------------------------------------------------------------------------
# rules


@pytest.mark.parametrize("text, seeds", [("0,1,2", [0, 1, 2]), ("7", [7]), (" 3, 10 ", [3, 10])])
def test_parse_seeds(text, seeds):
    assert eval_seeds.parse_seeds(text) == seeds


@pytest.mark.parametrize("text, why", [("0,1,0", "seed 0 is given more than once"), ("0,-1", "non-negative"),
                                       ("a,b", "non-negative"), ("", "non-negative"), ("0,,1", "non-negative"),
                                       ("1.5", "non-negative")])
def test_bad_seeds_are_one_line_exit_1(text, why, run_cli, isolated_cache):
    with pytest.raises(SiamdepthError, match=why):
        eval_seeds.parse_seeds(text)
    r = run_cli("eval-seeds", "--seeds", text)
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 1 and len(lines) == 1 and lines[0].startswith("error: --seeds") and why in lines[0]
    assert not (isolated_cache / "train").exists()  # refused before any work


def test_seeds_options_that_do_not_go_together(run_cli, tmp_path):
    """The training runs' options are eval-seeds' alone; eval names the command they moved to."""
    for opt in (("--config", "cpu-default"), ("--train-manifest", str(tmp_path / "m.toml")), ("--pairs", "10")):
        r = run_cli("eval", *opt)
        assert r.exit_code == 1 and "No such option" in r.output, opt
    r = run_cli("eval", "--seeds", "0,1", "--methods", "SGBM")
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 1 and len(lines) == 1 and "siamdepth eval-seeds --seeds 0,1" in lines[0]
    r = run_cli("eval-seeds", "--checkpoint", str(tmp_path / "x.pt"), "--seeds", "0")
    assert r.exit_code == 1 and "No such option" in r.output
    r = run_cli("eval-seeds", "--methods", "SGBM")
    assert r.exit_code == 1 and "Missing option '--seeds'" in r.output
    r = run_cli("eval-seeds", "--seeds", "0", "--methods", "SGBM")
    assert r.exit_code == 1 and "--methods must include nets" in r.output


def test_adapt_seeds_options_that_do_not_go_together(run_cli, tmp_path, isolated_cache):
    r = run_cli("eval", "--adapt-seeds", "0,1", "--checkpoint", str(tmp_path / "x.pt"))
    assert r.exit_code == 1 and "--adapt-seeds goes with --adapt" in r.output
    r = run_cli("eval", "--adapt", "--adapt-seeds", "0,1")
    assert r.exit_code == 1 and "name them with --checkpoint" in r.output
    r = run_cli("eval", "--adapt", "--adapt-seeds", "0,0", "--checkpoint", str(tmp_path / "x.pt"))
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 1 and len(lines) == 1 and lines[0].startswith("error: --adapt-seeds '0,0'")
    r = run_cli("eval", "--adapt", "--adapt-seeds", "0,1", "--checkpoint", str(tmp_path / "x.pt"))
    assert r.exit_code == 1 and "x.pt" in r.output and "Traceback" not in r.output  # no such checkpoint
    assert not (isolated_cache / "adapt").exists()


def test_a_users_own_numbered_folder_is_not_taken_for_an_eval(tmp_path):
    mine, ours = tmp_path / "a1", tmp_path / "a2"
    mine.mkdir()
    ours.mkdir()
    (ours / evaluate.EVAL_JSON).write_text("{}")
    assert not eval_seeds._owned(mine) and eval_seeds._owned(ours)
    with pytest.raises(SiamdepthError, match="a1"):
        cache.check_replaceable(tmp_path, eval_seeds._owned, eval_seeds.WHAT)


def test_runs_are_named_by_their_training_and_adaptation_seeds():
    assert [eval_seeds.run_label(*a) for a in ((2, None), (2, 1), ("-", 3))] == ["2", "2/a1", "a3"]
    assert [eval_seeds.eval_folder(*a) for a in ((2, None), (2, 1), ("-", 3))] == ["seed2", "seed2-a1", "a3"]
    per_seed = [{"method": "Siamese+adapt", "recording": "r", "seed": 0, "run": f"0/a{a}", "mean_ssim": v,
                 "epe_px": e, "bad1_pct": 1.0} for a, v, e in ((0, 0.8, 2.0), (1, 0.9, 4.0))]
    (row,) = eval_seeds.summarise(per_seed)
    assert row["seeds"] == "0/a0,0/a1" and row["epe_px_mean"] == 3.0
    assert row["epe_px_std"] == pytest.approx(np.std([2.0, 4.0], ddof=1))
    assert eval_seeds.describe_seeds([0, 1], [2]) == "training seeds 0, 1 and adaptation seeds 2"
    assert eval_seeds.describe_seeds(None, [0, 1]) == "adaptation seeds 0, 1"
    for manifest in ("data_manifests/synthetic.toml", "mine.toml"):  # beside, not over, the training seeds' table
        seeds, adapt = eval_seeds.default_out(manifest), eval_seeds.default_out(manifest, "adapt-seeds")
        assert adapt.parent == seeds.parent and adapt.name == seeds.name[:-len("seeds")] + "adapt-seeds"


def test_a_siamese_config_brings_its_basic_twin_once(tmp_path):
    default = eval_seeds.resolve_configs(eval_seeds.DEFAULT_CONFIGS)
    assert [(c.name, c.model.arch) for c in default] == [("cpu-match", "match"), ("cpu-default", "siamese"),
                                                         ("cpu-default-basic", "basic")]
    alone = eval_seeds.resolve_configs(["cpu-default"])
    assert [c.key_params() for c in alone] == [c.key_params() for c in default[1:]]  # the twin is the preset's run
    assert [c.model.arch for c in eval_seeds.resolve_configs(["cpu-match"])] == ["match"]  # no twin
    assert [c.model.arch for c in eval_seeds.resolve_configs(["cpu-default-basic"])] == ["basic"]
    other = tmp_path / "big.json"
    other.write_text(json.dumps({"base": "cpu-default", "size": [256, 128]}))
    with pytest.raises(SiamdepthError, match=r"different sizes \(192x96, 256x128\)"):
        eval_seeds.resolve_configs(["cpu-default", str(other)])


def test_per_recording_figures_are_the_pixel_pooled_ones():
    """A recording's EPE and bad-1 from its per-frame rows weighted by valid GT pixels equal the eval stage's
    pixel-pooled totals (``metrics.GTAccumulator``), also when frames hold different numbers of valid pixels."""
    rng = np.random.default_rng(0)
    acc, rows, counts = metrics.GTAccumulator(), [], {}
    for frame in range(5):
        gt = rng.uniform(1, 9, (8, 12))
        gt[rng.random(gt.shape) < 0.1 * frame] = np.nan  # frame k: about 10k % invalid
        pred = gt + rng.normal(0, 1.2, gt.shape)
        f = acc.add(np.nan_to_num(pred), gt)
        rows.append({"frame": str(frame + 40), "ssim_left": "0.5", "ssim_right": str(0.6 + 0.01 * frame),
                     "epe_px": repr(f.epe_px), "bad1_pct": repr(f.bad1_pct)})
        counts[frame + 40] = int(np.isfinite(gt).sum())
    got = eval_seeds.recording_figures(rows, counts)
    total = acc.totals()
    assert got["epe_px"] == pytest.approx(total.epe_px, rel=1e-12)
    assert got["bad1_pct"] == pytest.approx(total.bad1_pct, rel=1e-12)
    assert got["mean_ssim"] == pytest.approx(np.mean([0.5] * 5 + [0.6 + 0.01 * k for k in range(5)]))
    frame_mean = np.mean([float(r["epe_px"]) for r in rows])
    assert abs(frame_mean - total.epe_px) > 1e-4  # the weighting matters here
    assert np.isnan(eval_seeds.recording_figures(rows, None)["epe_px"])  # no ground truth


def test_summary_is_mean_and_sample_std_over_seeds_and_matchers_are_exact():
    per_seed = [{"method": "SGBM", "recording": "r", "seed": "-", "mean_ssim": 0.9, "epe_px": 0.3, "bad1_pct": 2.0},
                *({"method": "Siamese", "recording": "r", "seed": s, "mean_ssim": v, "epe_px": e, "bad1_pct": b}
                  for s, v, e, b in ((0, 0.80, 1.2, 30.0), (1, 0.84, 1.0, 20.0), (2, 0.86, 0.9, 25.0)))]
    sgbm, net = eval_seeds.summarise(per_seed)
    assert (sgbm["seeds"], sgbm["mean_ssim_mean"], sgbm["mean_ssim_std"], sgbm["epe_px_std"]) == ("-", 0.9, 0.0, 0.0)
    assert net["seeds"] == "0,1,2"
    assert net["mean_ssim_mean"] == pytest.approx(np.mean([0.80, 0.84, 0.86]))
    assert net["mean_ssim_std"] == pytest.approx(np.std([0.80, 0.84, 0.86], ddof=1))
    assert net["epe_px_std"] == pytest.approx(np.std([1.2, 1.0, 0.9], ddof=1))
    assert net["bad1_pct_mean"] == pytest.approx(25.0)
    (one,) = eval_seeds.summarise(per_seed[1:2])
    assert one["mean_ssim_mean"] == 0.80 and np.isnan(one["mean_ssim_std"])  # one seed: no spread


# ----------------------------------------------------------------------------------------------
# end to end


@pytest.fixture(scope="module")
def seeded(tmp_path_factory):
    """The tiny set, the tiny (Siamese) config's file, and one ``run_seeds`` (seeds 0 and 1: the config and its
    Basic twin, four runs) in its own cache root."""
    tmp = tmp_path_factory.mktemp("seeds")
    root = tmp / "cache"
    mp = pytest.MonkeyPatch()
    mp.setenv(cache.ENV_CACHE, str(root))
    try:
        manifest, _ = synth.generate(synth.SynthConfig(recordings=2, frames=12, size=(64, 32), seed=3), tmp / "set",
                                     progress=False)
        config = tmp / "tiny.json"
        config.write_text(json.dumps(tiny_config(epochs=1, steps_per_epoch=2, batch_size=4,
                                                   eval=EvalConfig(val_max_pairs=2, test_max_frames=2)).to_dict()))
        out = tmp / "out"
        report = eval_seeds.run_seeds(manifest, SEEDS, [str(config)], evaluate.EvalOptions(progress=False), training=eval_seeds.Training(PAIRS),
                                      out_dir=out)
    finally:
        mp.undo()
    return SimpleNamespace(root=root, manifest=manifest, config=config, out=out, report=report)


@pytest.mark.slow
def test_the_tables_their_columns_and_the_matchers_once(seeded):
    out = seeded.out
    rows = read_csv(out / "table2_seeds.csv")
    with open(out / "table2_seeds.csv") as fh:
        assert fh.readline().strip() == ("method,recording,seeds,mean_ssim_mean,mean_ssim_std,epe_px_mean,"
                                         "epe_px_std,bad1_pct_mean")
    recordings = {r["recording"] for r in rows}
    assert len(recordings) == 1  # the one held-out recording
    nets = [r for r in rows if r["method"] not in MATCHERS]
    assert [r["method"] for r in nets] == ["Siamese-w0.125", "Basic-w0.125"]
    assert all(r["seeds"] == "0,1" and num(r["mean_ssim_std"]) >= 0 and num(r["epe_px_mean"]) > 0 for r in nets)
    matchers = [r for r in rows if r["method"] in MATCHERS]
    assert sorted(r["method"] for r in matchers) == sorted(MATCHERS)  # once each, not once per seed
    assert all(r["seeds"] == "-" and num(r["mean_ssim_std"]) == 0 and num(r["epe_px_std"]) == 0 for r in matchers)
    assert [r["method"] for r in rows[:3]] == ["ELAS", "SGBM", "BM"]  # Table 2's order: matchers first
    per_seed = read_csv(out / "table2_per_seed.csv")
    assert list(per_seed[0]) == list(eval_seeds.PER_SEED_COLUMNS)
    assert sum(r["method"] == "SGBM" for r in per_seed) == 1
    assert {r["config"] for r in per_seed if r["method"].startswith("Basic")} == {"tiny-basic"}
    runs = seeded.report.runs
    assert len({p for ps in runs.values() for p in ps}) == 4  # two configs x two seeds, each its own run
    assert (out / "table2_seeds.png").stat().st_size > 0 and (out / "seed0" / "table2.csv").is_file()
    assert (out / "table2_seeds.md").read_text() == seeded.report.markdown
    assert "over training seeds 0, 1 (" in seeded.report.markdown and "T/aA" not in seeded.report.markdown


@pytest.mark.slow
def test_the_runs_an_evaluation_trains_move_no_latest_pointer(seeded):
    """``infer`` / ``adapt`` / ``train`` default to the latest run or dataset: an evaluation that trains
    seeds 0 and 1 of a config leaves those pointers alone (here: none was ever set in this cache root)."""
    os.environ[cache.ENV_CACHE] = str(seeded.root)
    assert cache.is_done(next(p for ps in seeded.report.runs.values() for p in ps))  # runs were trained here
    for arch in ("siamese", "basic"):
        assert cache.Cache.resolve().read_latest("train", train.latest_name(arch)) is None
    assert cache.Cache.resolve().read_latest("dataset") is None


@pytest.mark.slow
def test_mean_and_std_agree_with_numpy_over_the_per_seed_table(seeded):
    per_seed = read_csv(seeded.out / "table2_per_seed.csv")
    exact = seeded.report.per_seed  # the table's rows before they are written to 6 significant digits
    assert len(per_seed) == len(exact)
    for row, r in zip(per_seed, exact, strict=True):
        assert (row["method"], row["recording"], row["seed"]) == (r["method"], r["recording"], str(r["seed"]))
        assert num(row["mean_ssim"]) == pytest.approx(r["mean_ssim"], rel=1e-5)
    for row in read_csv(seeded.out / "table2_seeds.csv"):
        if row["seeds"] == "-":
            continue
        mine = [r for r in exact if (r["method"], r["recording"]) == (row["method"], row["recording"])]
        assert [r["seed"] for r in mine] == SEEDS
        for col in ("mean_ssim", "epe_px"):
            v = np.array([r[col] for r in mine])
            assert num(row[f"{col}_mean"]) == pytest.approx(v.mean(), rel=1e-5)
            assert num(row[f"{col}_std"]) == pytest.approx(v.std(ddof=1), rel=1e-5)
        assert num(row["bad1_pct_mean"]) == pytest.approx(np.mean([r["bad1_pct"] for r in mine]), rel=1e-5)


@pytest.mark.slow
def test_a_seeds_row_is_what_eval_checkpoint_prints(seeded, run_cli, tmp_path):
    os.environ[cache.ENV_CACHE] = str(seeded.root)
    ckpt = seeded.report.runs[1][0] / "best.pt"  # seed 1's Siamese run
    r = run_cli("eval", "--manifest", str(seeded.manifest), "--checkpoint", str(ckpt), "--out", str(tmp_path / "e"))
    assert r.exit_code == 0, r.output
    table = {t["method"]: t for t in read_csv(tmp_path / "e" / "table2.csv")
             if t["source"] in ("measured", "reference")}
    per_seed = read_csv(seeded.out / "table2_per_seed.csv")
    mine = [p for p in per_seed if p["seed"] in ("1", "-") and p["checkpoint"] in ("", str(ckpt))]
    assert {p["method"] for p in mine} == set(table)  # the network, the matchers and the ground truth
    for p in mine:
        t = table[p["method"]]
        for col, digits in (("mean_ssim", 3), ("epe_px", 2), ("bad1_pct", 1)):
            assert f"{num(p[col]):.{digits}f}" == f"{num(t[col]):.{digits}f}", (p["method"], col)


@pytest.mark.slow
def test_a_rerun_trains_and_scores_nothing(seeded, run_cli, monkeypatch):
    os.environ[cache.ENV_CACHE] = str(seeded.root)
    calls = {"train": 0, "eval": 0}

    def counting(name, real):
        def wrapped(*a, **kw):
            calls[name] += 1
            return real(*a, **kw)
        return wrapped

    monkeypatch.setattr(train, "_train", counting("train", train._train))
    monkeypatch.setattr(evaluate, "write_eval", counting("eval", evaluate.write_eval))
    before = (seeded.out / "table2_seeds.csv").read_bytes()
    r = run_cli("eval-seeds", "--seeds", "0,1", "--manifest", str(seeded.manifest), "--config", str(seeded.config),
                "--pairs", str(PAIRS), "--out", str(seeded.out))
    assert r.exit_code == 0, r.output
    assert calls == {"train": 0, "eval": 0}
    assert (seeded.out / "table2_seeds.csv").read_bytes() == before
    assert r.stdout.strip().splitlines()[-1] == str(seeded.out)
    assert "| Siamese-w0.125 |" in r.stdout and "± " in r.stdout  # the table is printed


@pytest.mark.slow
def test_train_manifest_scores_the_same_runs_on_another_manifest(seeded, run_cli, monkeypatch):
    # a manifest of the held-out recording alone: nothing to train on, so the runs come from --train-manifest
    text = seeded.manifest.read_text()
    head, *entries = text.split("[[recording]]")
    test_only = seeded.manifest.with_name("test_only.toml")
    test_only.write_text(head + "".join("[[recording]]" + e for e in entries if 'split = "test"' in e))
    assert sum('split = "test"' in e for e in entries) == 1 and len(entries) > 1
    os.environ[cache.ENV_CACHE] = str(seeded.root)
    calls = {"train": 0}

    def counting(*a, **kw):
        calls["train"] += 1
        return real(*a, **kw)

    real = train._train
    monkeypatch.setattr(train, "_train", counting)
    out = seeded.out.with_name("out-test-only")
    r = run_cli("eval-seeds", "--seeds", "0,1", "--manifest", str(test_only), "--train-manifest", str(seeded.manifest),
                "--config", str(seeded.config), "--pairs", str(PAIRS), "--methods", "nets", "--out", str(out))
    assert r.exit_code == 0, r.output
    assert calls["train"] == 0  # the runs trained on the set are reused
    mine = {(x["method"], x["recording"], x["seed"]): x for x in read_csv(out / "table2_per_seed.csv")}
    ref = {(x["method"], x["recording"], x["seed"]): x for x in read_csv(seeded.out / "table2_per_seed.csv")
           if x["method"] in {m for m, _, _ in mine}}
    assert mine.keys() == ref.keys() and len(mine) == 4
    assert all(mine[k]["mean_ssim"] == ref[k]["mean_ssim"] and mine[k]["checkpoint"] == ref[k]["checkpoint"]
               for k in mine)
    # without it the test manifest is also the training one, and it has no training recordings
    r = run_cli("eval-seeds", "--seeds", "0", "--manifest", str(test_only), "--config", str(seeded.config),
                "--pairs", str(PAIRS), "--methods", "nets", "--out", str(out.with_name("out-x")))
    assert r.exit_code == 1 and "Traceback" not in r.output and calls["train"] == 0
    assert 'no recording has split = "train"' in r.output and str(test_only) in r.output
    # a missing --manifest is named first, before the training manifest is read (this one would fail too)
    r = run_cli("eval-seeds", "--seeds", "0", "--manifest", str(test_only.with_name("nope.toml")), "--train-manifest",
                str(test_only), "--config", str(seeded.config), "--pairs", str(PAIRS), "--out",
                str(out.with_name("out-y")))
    assert r.exit_code == 1 and "nope.toml" in r.output and "split = " not in r.output


@pytest.mark.slow
def test_adapt_adds_each_networks_adapted_rows(seeded, tmp_path):
    """A Basic config alone (its seed-0 run is the twin's, reused) with --adapt: the +adapt rows belong to it."""
    os.environ[cache.ENV_CACHE] = str(seeded.root)
    basic = tmp_path / "basic.json"
    tiny = {k: v for k, v in json.loads(seeded.config.read_text()).items() if k != "name"}
    basic.write_text(json.dumps({**tiny, "model": {"arch": "basic"}}))
    cfg = dataclasses.replace(AdaptConfig(), steps=1, batch_size=4, eval_frames=4)
    rep = eval_seeds.run_seeds(seeded.manifest, [0], [str(basic)], evaluate.EvalOptions(adapt_cfg=cfg, progress=False),
                               training=eval_seeds.Training(PAIRS), matchers=[], out_dir=tmp_path / "o")
    assert rep.runs[0] == [seeded.report.runs[0][1]]
    assert [(r["method"], r["seeds"]) for r in rep.rows] == [
        ("Basic-w0.125", "0"), ("Basic-w0.125+adapt", "0"), ("Basic-w0.125+adapt (held-out block)", "0")]
    assert {r["config"] for r in rep.per_seed} == {"basic"}
    assert np.isnan(rep.rows[0]["mean_ssim_std"])  # one seed


def test_an_adapted_row_belongs_to_its_network():
    names = ["Siamese-w0.125", "Siamese-w0.125-2", "Basic-w0.125"]
    assert eval_seeds.network_of("Siamese-w0.125-2+adapt (held-out block)", names) == 1
    assert eval_seeds.network_of("Siamese-w0.125+adapt", names) == 0
    assert eval_seeds.network_of("Basic-w0.125", names) == 2


@pytest.mark.slow
def test_adapt_seeds_repeat_the_adaptations_and_only_them(seeded, tmp_path):
    """Training seed 0 (reused), adaptation seeds 0 and 1: the network's own row once, each adapted row over
    both adaptations; the adapted row of adaptation seed 1 is what one eval with that seed gives."""
    os.environ[cache.ENV_CACHE] = str(seeded.root)
    basic = tmp_path / "basic.json"
    tiny = {k: v for k, v in json.loads(seeded.config.read_text()).items() if k != "name"}
    basic.write_text(json.dumps({**tiny, "model": {"arch": "basic"}}))
    # enough steps at a high rate that best.pt is past the base (step 0 is a candidate of best.pt)
    cfg = dataclasses.replace(AdaptConfig(), steps=4, eval_every=4, lr=1e-2, batch_size=4, eval_frames=4)
    out = tmp_path / "o"
    rep = eval_seeds.run_seeds(seeded.manifest, [0], [str(basic)], evaluate.EvalOptions(adapt_cfg=cfg, progress=False),
                               training=eval_seeds.Training(PAIRS), matchers=[], out_dir=out, adapt_seeds=[0, 1])
    assert [(r["method"], r["seeds"]) for r in rep.rows] == [
        ("Basic-w0.125", "0"), ("Basic-w0.125+adapt", "0/a0,0/a1"),
        ("Basic-w0.125+adapt (held-out block)", "0/a0,0/a1")]
    adapted = [r for r in rep.per_seed if r["method"] == "Basic-w0.125+adapt"]
    assert [r["adapt_seed"] for r in adapted] == [0, 1]
    assert adapted[0]["mean_ssim"] != adapted[1]["mean_ssim"]  # two frame draws, two networks
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["seed0-a0", "seed0-a1"]
    assert "adaptation seeds 0, 1" in rep.markdown
    one = evaluate.run_eval(evaluate.EvalConfig(seeded.manifest,
                                                [rep.runs[0][0] / "best.pt"],
                                                ["nets"],
                                                evaluate.EvalOptions(adapt_cfg=dataclasses.replace(cfg, seed=1), progress=False),
                                                out=tmp_path / "one"))
    (mine,) = [r for r in eval_seeds.recording_rows(one, evaluate.load_test_set(
        seeded.manifest, "test", (64, 32), 1, None, progress=False)) if r["method"] == "Basic-w0.125+adapt"]
    assert mine["mean_ssim"] == adapted[1]["mean_ssim"]
    per_seed_csv = read_csv(out / "table2_per_seed.csv")
    assert [r["adapt_seed"] for r in per_seed_csv] == ["-", "0", "0", "1", "1"]

    # the same networks given as a checkpoint: no training seed, the network's own row deterministic
    with pytest.raises(ValueError, match="adaptation seed"):
        eval_seeds.run_adapt_seeds(seeded.manifest, [rep.runs[0][0] / "best.pt"], [], evaluate.EvalOptions(adapt_cfg=cfg),
                                   out_dir=tmp_path / "x")
    rep2 = eval_seeds.run_adapt_seeds(seeded.manifest, [rep.runs[0][0] / "best.pt"], [0, 1],
                                      evaluate.EvalOptions(adapt_cfg=cfg, progress=False), matchers=["SGBM"],
                                      out_dir=tmp_path / "c")
    rows = {r["method"]: r for r in rep2.rows}
    assert [r["method"] for r in rep2.rows][:1] == ["SGBM"]
    assert rows["Basic-w0.125"]["seeds"] == "-" and rows["Basic-w0.125"]["mean_ssim_std"] == 0.0
    assert rows["Basic-w0.125+adapt"]["seeds"] == "a0,a1"
    by_seed = {r["adapt_seed"]: r["mean_ssim"] for r in rep2.per_seed if r["method"] == "Basic-w0.125+adapt"}
    assert by_seed == {r["adapt_seed"]: r["mean_ssim"] for r in adapted}  # the same cached adaptations
    assert sorted(p.name for p in (tmp_path / "c").iterdir() if p.is_dir()) == ["a0", "a1", "matchers"]

