"""Training stage: config presets, augmentation, a tiny run, caching, latest pointers, resume, NaN stop, CLI.

The tiny dataset (``helpers.make_pair_dataset``) is in the dataset stage's documented format (manifest.json + train/val
shards of uint8 (N, 2, H, W, 3), a test recording's ingest folder with frames.npy), from random smooth
textures where the right view is the left shifted by a known integer disparity:
I_l(x) = T(x), I_r(x) = T(x + d), so that I_l(x) = I_r(x - d) (positive disparity d).
"""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil

import numpy as np
import pytest
import torch
from helpers import H, W, make_pair_dataset, shifted_pair, tiny_config  # noqa: F401

from pipeline import augment
from pipeline.checkpoint import load_checkpoint, load_model
from pipeline.config import AugmentConfig, load_config, preset_names
from pipeline.errors import SiamdepthError, SiamdepthWarning
from pipeline.io import cache
from pipeline.stages import train, train_loop

# the tiny dataset's pairs are uniform shifts: a constant map is the right answer, and train warns about it
pytestmark = pytest.mark.filterwarnings("ignore:.*spatially constant:pipeline.errors.SiamdepthWarning")

# ------------------------------------------------------------------------------------------------
# the tiny dataset


@pytest.fixture(autouse=True)
def one_thread():
    """One intra-op thread: on a small shared machine, 2 OpenMP threads on tiny tensors can stall for
    seconds per step when another process holds a core."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def tiny_ds(tmp_path):
    return make_pair_dataset(tmp_path / "data")


def read_metrics(folder):
    with open(folder / "metrics.csv") as fh:
        return list(csv.DictReader(fh))


# ------------------------------------------------------------------------------------------------
# config


def test_presets_match_the_paper():
    from models.losses import LossConfig
    from models.stereo import StereoNetConfig

    assert {"paper-siamese", "paper-basic", "cpu-default", "cpu-default-basic", "cpu-long",
            "cpu-long-basic"} <= set(preset_names())
    s = load_config("paper-siamese")
    assert s.model == StereoNetConfig("siamese", 1.0, 0.3)  # the network's own config, held as it is
    assert (s.batch_size, s.epochs, s.size) == (16, 40, (192, 96))
    assert (s.optim.lr, s.optim.lr_step, s.optim.lr_gamma) == (1e-4, 5, 0.5)
    assert s.loss == LossConfig.paper() and (s.loss.alpha_l, s.loss.alpha_r, s.loss.alpha_c) == (0.5, 0.5, 1.0)
    assert s.loss.ssim_alpha == 0 and s.loss.smooth_weight == 0 and s.steps_per_epoch is None
    b = load_config("paper-basic")
    assert (b.model.arch, b.batch_size, b.epochs, b.optim.lr, b.steps_per_epoch) == ("basic", 25, 40, 1e-4, None)
    cpu, cpub = load_config("cpu-default"), load_config("cpu-default-basic")
    assert cpu.model == StereoNetConfig("siamese", 0.125, 0.3) and (cpu.epochs, cpu.steps_per_epoch) == (8, 100)
    assert cpub.name == "cpu-default-basic" and cpub.model.arch == "basic"
    assert dataclasses.replace(cpub, name="x", model=cpu.model) == dataclasses.replace(cpu, name="x")
    m, g = load_config("cpu-match"), load_config("gpu-match")
    assert m.model == StereoNetConfig("match", 1.0, 0.3) and m.loss == LossConfig.plus()
    assert (m.epochs, m.steps_per_epoch, m.batch_size, m.optim.clip_grad_norm) == (6, 100, 8, 1.0)
    assert m.augment.shift and m.augment.views and m.augment.flip  # what the two-view network trains with
    assert g.model.width == 2.0 and (g.epochs, g.steps_per_epoch, g.batch_size) == (30, 500, 16)
    assert dataclasses.replace(g, name="x", model=m.model, optim=m.optim, epochs=6, steps_per_epoch=100,
                               batch_size=8, num_workers=0) == dataclasses.replace(m, name="x")  # cpu-match's recipe


def test_overrides_and_loss_presets(tmp_path):
    from models.losses import LossConfig

    c = load_config("cpu-default", arch="basic", width=0.5, epochs=2, batch_size=4, lr=3e-4, preset="plus",
                    **{"augment.flip": False})
    assert (c.model.arch, c.model.width, c.epochs, c.batch_size, c.optim.lr) == ("basic", 0.5, 2, 4, 3e-4)
    assert c.augment.flip is False and c.loss == LossConfig.plus()
    # a run's config.json (every field, the loss resolved) loads back to the same config
    p = tmp_path / "c.json"
    p.write_text(json.dumps(c.to_dict()))
    assert "preset" not in c.to_dict()["loss"] and load_config(p) == c
    # --preset re-resolves the loss from that preset, also over a file holding resolved loss fields
    assert load_config(p, preset="paper").loss == LossConfig.paper()
    # a loss preset with fields on top
    p.write_text('{"loss": {"preset": "plus", "smooth_weight": 0.0}}')
    assert load_config(p).loss == LossConfig.plus(smooth_weight=0.0)


def test_set_overrides_any_field_on_top_of_the_config(tmp_path):
    from pipeline.config import known_keys, parse_sets

    sets = parse_sets(["epochs=1", "optim.lr=3e-4", "model.width=0.25", "precision=bf16", "size=[256, 128]",
                       "steps_per_epoch=null", "augment.flip=false"])
    assert sets == {"epochs": 1, "optim.lr": 3e-4, "model.width": 0.25, "precision": "bf16", "size": [256, 128],
                    "steps_per_epoch": None, "augment.flip": False}
    cpu = load_config("cpu-default")
    c = load_config("cpu-default", sets=sets)
    assert c == dataclasses.replace(cpu, epochs=1, precision="bf16", size=(256, 128), steps_per_epoch=None,
                                    optim=dataclasses.replace(cpu.optim, lr=3e-4),
                                    model=dataclasses.replace(cpu.model, width=0.25),
                                    augment=dataclasses.replace(cpu.augment, flip=False))
    # on top of a partial file (itself on top of its base); the flags win over --set
    f = tmp_path / "f.json"
    f.write_text('{"base": "paper-siamese", "epochs": 3}')
    c = load_config(f, sets=parse_sets(["epochs=2", "lr=5e-4"]), lr=1e-2)
    assert (c.epochs, c.optim.lr, c.batch_size) == (2, 1e-2, load_config("paper-siamese").batch_size)
    # a loss preset with a field on top
    from models.losses import LossConfig

    c = load_config("cpu-default", sets=parse_sets(["loss.preset=plus", "loss.smooth_weight=0.0"]))
    assert c.loss == LossConfig.plus(smooth_weight=0.0)
    with pytest.raises(SiamdepthError, match=r"--set optim\.rate: unknown key \(known: .*optim\.lr") as e:
        parse_sets(["optim.rate=1"])
    assert "model.width" in str(e.value) and "loss.preset" in str(e.value)
    with pytest.raises(SiamdepthError, match="expected KEY=VALUE"):
        parse_sets(["epochs"])
    assert "optim.lr" in known_keys() and "eval.val_max_pairs" in known_keys()


def test_cli_train_set_and_its_errors(tiny_ds, run_cli, monkeypatch):
    seen = []
    monkeypatch.setattr(train, "main", lambda cfg, ds, resume=False, store=None: seen.append(cfg) or ds)
    r = run_cli("train", "--dataset", str(tiny_ds), "--set", "epochs=1", "--set", "optim.lr=3e-4",
                "--set", "model.width=0.25")
    assert r.exit_code == 0, r.output
    assert (seen[0].epochs, seen[0].optim.lr, seen[0].model.width) == (1, 3e-4, 0.25)
    assert seen[0].batch_size == load_config("cpu-default").batch_size
    r = run_cli("train", "--dataset", str(tiny_ds), "--set", "model.depth=3")
    lines = r.output.strip().splitlines()
    assert r.exit_code == 1 and len(lines) == 1, r.output
    assert lines[0].startswith("error: --set model.depth: unknown key (known: ") and "model.width" in lines[0]
    r = run_cli("train", "--dataset", str(tiny_ds), "--set", "epochs=zero")
    assert r.exit_code == 1 and r.output == 'error: --set epochs="zero": expected an integer (like 40)\n', r.output
    r = run_cli("train", "--dataset", str(tiny_ds), "--set", "augment.flip=1")
    assert r.exit_code == 1 and "expected true or false" in r.output, r.output


def test_make_train_knobs():
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    r = subprocess.run(["make", "-n", "-C", str(root), "train", "EPOCHS=1", "STEPS=20", "WIDTH=0.25", "LR=3e-4",
                        "OVERRIDES=batch_size=4 optim.lr_step=2"], capture_output=True, text=True, timeout=60)
    line = next(ln for ln in r.stdout.splitlines() if " train --dataset" in ln)
    assert ("--config cpu-default" in line and "--epochs 1 --steps-per-epoch 20 --width 0.25 --lr 3e-4 "
            "--set 'batch_size=4' --set 'optim.lr_step=2'" in line), line
    r = subprocess.run(["make", "-n", "-C", str(root), "train"], capture_output=True, text=True, timeout=60)
    line = next(ln for ln in r.stdout.splitlines() if " train --dataset" in ln)
    assert "--epochs" not in line and "--set" not in line and "--width" not in line, line


def test_make_clean_clears_the_cache_root_siamdepth_uses(monkeypatch):
    """make clean removes the cache root ($SIAMDEPTH_CACHE, else ./cache) through `siamdepth cache clear`."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    monkeypatch.setenv("SIAMDEPTH_CACHE", "/elsewhere/cache")
    r = subprocess.run(["make", "-n", "-C", str(root), "clean"], capture_output=True, text=True, timeout=60)
    assert "the cache root /elsewhere/cache" in r.stdout and "siamdepth cache clear" in r.stdout, r.stdout
    assert "rm -rf outputs" in r.stdout and "rm -rf cache" not in r.stdout and "rm -rf /elsewhere" not in r.stdout
    monkeypatch.delenv("SIAMDEPTH_CACHE")
    r = subprocess.run(["make", "-n", "-C", str(root), "clean"], capture_output=True, text=True, timeout=60)
    assert "the cache root ./cache" in r.stdout and "siamdepth cache clear" in r.stdout, r.stdout


def test_partial_config_files_fill_from_their_base(tmp_path):
    """A partial file is read on top of the preset its "base" names, else on top of cpu-default (what
    `make train` uses), section by section; its name is its own."""
    cpu, paper = load_config("cpu-default"), load_config("paper-siamese")
    short = tmp_path / "short.json"
    short.write_text('{"epochs": 1, "steps_per_epoch": 20, "optim": {"lr": 5e-4}}')
    c = load_config(short)
    assert c == dataclasses.replace(cpu, name="short", epochs=1, steps_per_epoch=20,
                                    optim=dataclasses.replace(cpu.optim, lr=5e-4))
    on_paper = tmp_path / "on-paper.json"
    on_paper.write_text('{"base": "paper-siamese", "epochs": 2, "model": {"width": 0.5}}')
    c = load_config(on_paper)
    assert c == dataclasses.replace(paper, name="on-paper", epochs=2,
                                    model=dataclasses.replace(paper.model, width=0.5))
    named = tmp_path / "named.json"
    named.write_text('{"base": "cpu-default-basic", "name": "mine"}')  # a base that has a base itself
    assert load_config(named) == dataclasses.replace(load_config("cpu-default-basic"), name="mine")
    bad = tmp_path / "bad-base.json"
    bad.write_text('{"base": "gpu-default"}')
    with pytest.raises(SiamdepthError, match="unknown base 'gpu-default'") as e:
        load_config(bad)
    assert str(bad) in str(e.value)


def test_train_help_documents_the_config_file_format(runner):
    from pipeline.cli import cli

    r = runner.invoke(cli, ["train", "--help"])
    assert r.exit_code == 0
    text = " ".join(r.output.split())
    assert '"base"' in text and "cpu-default" in text and "missing fields" in text.lower()


@pytest.mark.parametrize("content, match", [
    ('{"epochs": 0}', "epochs must be >= 1"),
    ('{"model": {"arch": "resnet"}}', "arch must be one of"),
    ('{"model": {"depth": 3}}', "unknown field"),
    ('{"bogus": 1}', "unknown config field"),
    ('{"loss": {"preset": "fancy"}}', "unknown loss preset"),
    ('{"loss": {"alpha_x": 1}}', "unknown loss field"),
    ('{"loss": {"lc_units": "mm"}}', "bad loss settings"),
    ('{"size": [100, 96]}', "divisible by 32"),
    ('{"precision": "fp16"}', "precision must be one of"),
    ("{not json", "not valid JSON"),
])
def test_bad_config_files(tmp_path, content, match):
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(SiamdepthError, match=match) as e:
        load_config(p)
    assert str(p) in str(e.value)
    with pytest.raises(SiamdepthError, match="no such training config"):
        load_config("no-such-preset")


# ------------------------------------------------------------------------------------------------
# augmentation


def test_flip_swaps_views_and_keeps_disparity_consistent():
    rng = np.random.default_rng(1)
    d = 4
    pair = torch.from_numpy(shifted_pair(rng, d)).permute(0, 3, 1, 2).float() / 255  # (2, 3, H, W)
    left, right = pair[0:1], pair[1:2]
    assert torch.equal(left[..., d:], right[..., :-d])  # I_l(x) = I_r(x - d)
    new_l, new_r = augment.flip_swap(left, right)
    assert torch.equal(new_l, right.flip(-1)) and torch.equal(new_r, left.flip(-1))
    assert torch.equal(new_l[..., d:], new_r[..., :-d])  # the flipped pair keeps positive disparity d
    assert not torch.equal(new_l, left.flip(-1))  # the views really were swapped
    # in a batch, only the pairs drawn for flipping change; colour off
    cfg = AugmentConfig(flip=True, colour=False, p_flip=0.5)
    idx = torch.arange(16)
    p = augment.sample_params(idx, epoch=0, seed=0, cfg=cfg)
    assert 0 < int(p.flip.sum()) < 16
    L, R = left.repeat(16, 1, 1, 1), right.repeat(16, 1, 1, 1)
    al, ar = augment.apply(L, R, p)
    for i in range(16):
        exp = (new_l[0], new_r[0]) if p.flip[i] else (left[0], right[0])
        assert torch.equal(al[i], exp[0]) and torch.equal(ar[i], exp[1])


def test_colour_augmentation_same_for_both_views_and_deterministic():
    cfg = AugmentConfig(flip=False, colour=True, p_colour=1.0)
    x = torch.rand(4, 3, H, W)
    a1 = augment.augment_batch(x, x.clone(), torch.tensor([0, 1, 2, 3]), 2, 7, cfg)
    assert torch.equal(a1[0], a1[1])  # same parameters for the left and right view of a pair
    assert a1[0].min() >= 0 and a1[0].max() <= 1 and not torch.allclose(a1[0], x)
    p = augment.sample_params([1], 2, 7, cfg)
    ref = (x[1:2] ** p.gamma[0] * p.brightness[0] * p.colour_factors[0].view(1, 3, 1, 1)).clamp(0, 1)
    torch.testing.assert_close(a1[0][1:2], ref)
    # a pair's augmentation depends on (seed, epoch, index) only, not on its batch
    b = augment.augment_batch(x[1:2], x[1:2], torch.tensor([1]), 2, 7, cfg)
    torch.testing.assert_close(b[0], a1[0][1:2])
    c = augment.augment_batch(x[1:2], x[1:2], torch.tensor([1]), 3, 7, cfg)
    assert not torch.allclose(c[0], b[0])


# ------------------------------------------------------------------------------------------------
# the stage


class Killed(BaseException):
    """What a kill looks like to the code around the loop: an exception no handler catches."""


def kill_in_epoch(monkeypatch, n: int, exc: type[BaseException] = Killed) -> None:
    """Make the run die when epoch ``n`` (0-based) starts, after epochs 0..n-1 were checkpointed."""
    real = train.train_one_epoch

    def dying(*args, epoch, **kw):
        if epoch >= n:
            raise exc()
        return real(*args, epoch=epoch, **kw)

    monkeypatch.setattr(train, "train_one_epoch", dying)


def test_tiny_run_outputs_cache_and_rerun(tiny_ds, monkeypatch, capsys):
    from pipeline.config import OptimConfig

    cfg = tiny_config(optim=OptimConfig(lr=3e-3, lr_step=1))
    # the tiny pairs ARE uniform shifts, so the trained map is constant and the run says so
    with pytest.warns(SiamdepthWarning, match="spatially constant"):
        folder = train.main(cfg, tiny_ds, progress=False)
    stage = train.declare(cfg, tiny_ds, store=cache.Cache.resolve())
    assert folder == stage.folder and folder.parent == cache.Cache.resolve().root / "train" and cache.is_done(folder)
    for name in ("config.json", "metrics.csv", "loss.png", "best.pt", "last.pt", "manifest.json"):
        assert (folder / name).is_file(), name
    assert not stage.work_folder.exists() and not list(folder.parent.glob(".*.tmp-*"))
    assert load_config(folder / "config.json") == cfg
    rows = read_metrics(folder)
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2, 3]
    assert rows[0]["loss"] == "" and float(rows[0]["val_ssim"]) > 0  # epoch 0 = untrained network
    losses = [float(r["loss"]) for r in rows[1:]]
    # training loss drops (its last epoch need not be its lowest: 0.086, 0.073, 0.077 on an AMD EPYC)
    assert min(losses[1:]) < 0.9 * losses[0] and losses[-1] < losses[0], losses
    for r in rows[1:]:
        assert 0 < float(r["val_ssim"]) <= 1 and 0 < float(r["test_ssim"]) <= 1
        assert float(r["pairs_per_s"]) > 0 and float(r["seconds"]) > 0
        assert float(r["l_l"]) > 0 and float(r["l_r"]) > 0 and float(r["l_c"]) >= 0
        assert float(r["val_disp_std_px"]) >= 0 and float(r["test_disp_std_px"]) >= 0
    assert [float(r["lr"]) for r in rows[1:]] == pytest.approx([3e-3, 1.5e-3, 7.5e-4])  # StepLR(1, 0.5)
    best = load_checkpoint(folder / "best.pt")
    vals = [float(r["val_ssim"]) for r in rows[1:]]
    smooth = [np.mean(vals[max(0, i - 2):i + 1]) for i in range(len(vals))]  # select_window 3, recomputed
    assert [float(r["val_ssim_smooth"]) for r in rows[1:]] == pytest.approx(smooth)
    assert best["epoch"] == 1 + int(np.argmax(smooth))
    last = load_checkpoint(folder / "last.pt")
    assert last["epoch"] == 3 and len(last["metrics"]) == 4
    # the checkpoint carries the config and rebuilds its network from the file alone
    lm = load_model(folder / "best.pt", expect_arch="siamese")
    assert lm.config == cfg.to_dict() and lm.model.cfg == cfg.model and lm.epoch == best["epoch"]
    m = cache.read_manifest(folder)
    assert m["collapsed"] is True and m["final_val_disp_std_px"] < train_loop.COLLAPSE_STD_PX
    assert m["untrained_val_ssim"] == pytest.approx(float(rows[0]["val_ssim"]))
    assert m["key"] == folder.name and m["deps"] == {"dataset": "tinyds0"} and m["params"]["epochs"] == 3
    assert m["best_epoch"] == best["epoch"] and m["best_val_ssim_smooth"] == pytest.approx(max(smooth))
    assert m["best_val_ssim"] == pytest.approx(vals[best["epoch"] - 1])
    assert cache.Cache.resolve().read_latest("train", "latest-siamese") == folder

    # same command again: "already trained", no work
    capsys.readouterr()
    mtime = (folder / "last.pt").stat().st_mtime_ns

    def boom(*a, **k):
        raise AssertionError("trained again")

    monkeypatch.setattr(train, "train_one_epoch", boom)
    assert train.main(cfg, tiny_ds, progress=False) == folder
    assert f"already trained: {folder}" in capsys.readouterr().out
    assert (folder / "last.pt").stat().st_mtime_ns == mtime
    # a changed parameter is a different run
    assert train.declare(dataclasses.replace(cfg, seed=1), tiny_ds, store=cache.Cache.resolve()).folder != folder
    assert train.declare(dataclasses.replace(cfg, num_workers=2), tiny_ds, store=cache.Cache.resolve()).folder == folder


def test_latest_pointer_per_architecture(tiny_ds):
    """Each run, built or reused, sets its architecture's pointer, never the other's."""
    siamese = train.main(tiny_config(epochs=1, steps_per_epoch=1), tiny_ds, progress=False)
    basic_cfg = tiny_config(epochs=1, steps_per_epoch=1, model=dataclasses.replace(tiny_config().model,
                                                                                   arch="basic"))
    basic = train.main(basic_cfg, tiny_ds, progress=False)
    assert cache.Cache.resolve().read_latest("train", "latest-siamese") == siamese
    assert cache.Cache.resolve().read_latest("train", "latest-basic") == basic
    other = train.main(tiny_config(epochs=1, steps_per_epoch=1, seed=1), tiny_ds, progress=False)
    assert cache.Cache.resolve().read_latest("train", "latest-siamese") == other != siamese
    assert train.main(tiny_config(epochs=1, steps_per_epoch=1), tiny_ds, progress=False) == siamese  # reused
    assert cache.Cache.resolve().read_latest("train", "latest-siamese") == siamese
    assert cache.Cache.resolve().read_latest("train", "latest-basic") == basic


class _ConstantOrRamp(torch.nn.Module):
    """predict(): D_l = c everywhere (ramp=False) or c + x (ramp=True); D_r the same."""

    def __init__(self, c: float, ramp: bool):
        super().__init__()
        self.p = torch.nn.Parameter(torch.tensor(float(c)))
        self.ramp = ramp

    def predict(self, left, right):
        from models.stereo import StereoOutput

        d = self.p.expand(left.shape[0], 1, *left.shape[-2:])
        if self.ramp:
            d = d + torch.arange(left.shape[-1], dtype=left.dtype).view(1, 1, 1, -1)
        return StereoOutput(d, d)


def test_evaluate_reports_spatial_spread_and_flags_a_constant_map():
    rng = np.random.default_rng(0)
    left = torch.from_numpy(rng.integers(0, 256, (3, 3, 16, 32), dtype=np.uint8))
    right = torch.from_numpy(rng.integers(0, 256, (3, 3, 16, 32), dtype=np.uint8))
    cpu = torch.device("cpu")
    flat = train_loop.evaluate(_ConstantOrRamp(2.0, False), left, right, cpu, "fp32", batch_size=2)
    ramp = train_loop.evaluate(_ConstantOrRamp(2.0, True), left, right, cpu, "fp32", batch_size=2)
    assert flat.disp_std_px == 0.0 and 0 < flat.ssim < 1
    expect = torch.arange(32, dtype=torch.float64).repeat(16).std().item()  # std of x over a 16x32 map
    assert ramp.disp_std_px == pytest.approx(expect, rel=1e-6)
    rows = [{"epoch": 0, "val_disp_std_px": 3.0}, {"epoch": 1, "val_disp_std_px": 0.01, "test_disp_std_px": 2.0}]
    msg = train_loop.collapse_message(rows)
    assert "spatially constant" in msg and "val pairs" in msg
    rows[-1]["val_disp_std_px"] = 0.5
    assert train_loop.collapse_message(rows) is None  # val decides when present
    rows[-1].update(val_disp_std_px=None, test_disp_std_px=0.0)
    assert "test pairs" in train_loop.collapse_message(rows)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_evaluate_is_the_scoring_core(precision):
    """Training's evaluation is ``models.scoring`` under the given precision: its mean SSIM is the mean of
    ``score_network``'s per-image SSIMs on the same frames (what infer and eval report)."""
    from models.scoring import score_network
    from models.stereo import StereoNet, StereoNetConfig

    torch.manual_seed(0)
    net = StereoNet(StereoNetConfig("siamese", 0.125)).eval()
    rng = np.random.default_rng(1)
    pairs = torch.from_numpy(np.stack([shifted_pair(rng, 3) for _ in range(5)])).permute(0, 1, 4, 2, 3)
    left, right = pairs[:, 0].contiguous(), pairs[:, 1].contiguous()  # uint8 (5, 3, H, W)
    r = train_loop.evaluate(net, left, right, torch.device("cpu"), precision, batch_size=2)
    _, _, s_l, s_r = score_network(net, left.float() / 255, right.float() / 255, precision)
    assert r.ssim == pytest.approx(float(torch.cat([s_l, s_r]).double().mean()), abs=1e-6)


def test_resume_gives_the_same_result(tiny_ds, tmp_path, monkeypatch):
    cfg = tiny_config(epochs=3, steps_per_epoch=3)
    stage = train.declare(cfg, tiny_ds, store=cache.Cache.resolve())
    # killed in epoch 2: nothing published, the work folder keeps last.pt of epoch 1
    with monkeypatch.context() as m:
        kill_in_epoch(m, 1)
        with pytest.raises(Killed):
            train.main(cfg, tiny_ds, progress=False)
    assert not stage.folder.exists() and not cache.is_done(stage.work_folder)
    assert load_checkpoint(stage.work_folder / "last.pt")["epoch"] == 1
    with pytest.raises(SiamdepthError, match="--resume") as e:
        train.main(cfg, tiny_ds, progress=False)
    assert str(stage.work_folder) in str(e.value) and (stage.work_folder / "last.pt").is_file()
    resumed = train.main(cfg, tiny_ds, resume=True, progress=False)
    assert resumed == stage.folder and cache.is_done(resumed) and not stage.work_folder.exists()
    # the same run uninterrupted, in another cache
    os.environ[cache.ENV_CACHE] = str(tmp_path / "other-cache")
    straight = train.main(cfg, tiny_ds, progress=False)
    a, b = load_checkpoint(resumed / "last.pt"), load_checkpoint(straight / "last.pt")
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-5, atol=1e-6, msg=k)
    assert a["scheduler"] == b["scheduler"]
    ra, rb = read_metrics(resumed), read_metrics(straight)
    for x, y in zip(ra, rb, strict=True):
        for col in ("loss", "l_l", "l_c", "val_ssim", "test_ssim"):
            assert (x[col] == y[col] == "") or float(x[col]) == pytest.approx(float(y[col]), rel=1e-5)


def test_a_run_killed_before_its_first_checkpoint_starts_over(tiny_ds, monkeypatch):
    cfg = tiny_config(epochs=1, steps_per_epoch=1)
    stage = train.declare(cfg, tiny_ds, store=cache.Cache.resolve())
    with monkeypatch.context() as m:
        kill_in_epoch(m, 0)
        with pytest.raises(Killed):
            train.main(cfg, tiny_ds, progress=False)
    assert (stage.work_folder / "config.json").is_file() and not (stage.work_folder / "last.pt").exists()
    assert train.main(cfg, tiny_ds, progress=False) == stage.folder  # no --resume needed: nothing to resume
    assert cache.is_done(stage.folder)


def test_precision_is_resolved_recorded_and_part_of_the_key(tiny_ds):
    """``precision``: fp32 and bf16 runs are different cache entries, each manifest says what ran, "auto"
    resolves as ``pick_precision`` does for the device, and a bf16 run optimises the same loss to within a
    few % of fp32 (autocast covers the network only; the losses stay float32)."""
    from pipeline.precision import pick_precision

    runs = {}
    for p in ("fp32", "bf16"):
        cfg = tiny_config(epochs=1, precision=p)
        with pytest.warns(SiamdepthWarning, match="spatially constant"):  # uniform shifts (see above)
            runs[p] = train.main(cfg, tiny_ds, progress=False)
        m = cache.read_manifest(runs[p])
        assert m["precision"] == m["params"]["precision"] == p
    assert runs["fp32"] != runs["bf16"]
    loss = {p: float(read_metrics(f)[1]["loss"]) for p, f in runs.items()}
    assert loss["bf16"] == pytest.approx(loss["fp32"], rel=0.05), loss
    auto = train.declare(tiny_config(epochs=1), tiny_ds, store=cache.Cache.resolve()).folder
    assert auto == runs[pick_precision(torch.device("cpu"))]  # the same settings, the same key


def test_nan_loss_stops_naming_epoch_and_step(tiny_ds, monkeypatch):
    cfg = tiny_config(epochs=3)
    real, steps = augment.augment_batch, {}

    def poisoned(left, right, idx, epoch, seed, augment_cfg):  # a bad image in epoch 2, step 3
        left, right = real(left, right, idx, epoch, seed, augment_cfg)
        steps[epoch] = step = steps.get(epoch, -1) + 1
        if (epoch, step) == (1, 2):
            left = left.clone()
            left[0, :, 5, 5] = float("nan")
        return left, right

    monkeypatch.setattr(augment, "augment_batch", poisoned)
    with pytest.raises(SiamdepthError) as e:
        train.main(cfg, tiny_ds, progress=False)
    msg = str(e.value)
    assert "non-finite loss" in msg and "epoch 2, step 3" in msg and "\n" not in msg
    work = train.declare(cfg, tiny_ds, store=cache.Cache.resolve()).work_folder
    assert str(work) in msg
    good = load_checkpoint(work / "last.pt")  # the last good checkpoint survives
    assert good["epoch"] == 1
    assert all(torch.isfinite(v).all() for v in good["model"].values() if v.is_floating_point())
    assert not cache.is_done(train.declare(cfg, tiny_ds, store=cache.Cache.resolve()).folder)


def test_dataset_size_mismatch(tiny_ds):
    with pytest.raises(SiamdepthError, match="64x32 but the config says 96x64"):
        train.main(tiny_config(size=(96, 64)), tiny_ds, progress=False)


def test_cli_train(tiny_ds, tmp_path, run_cli, monkeypatch):
    cfg_file = tmp_path / "tiny.json"
    cfg_file.write_text(json.dumps(tiny_config(epochs=2, steps_per_epoch=2).to_dict()))
    args = ("train", "--dataset", str(tiny_ds), "--config", str(cfg_file), "--lr", "5e-4")
    with monkeypatch.context() as m:  # Ctrl-C in epoch 2: the command says how to continue
        kill_in_epoch(m, 1, KeyboardInterrupt)
        r = run_cli(*args)
    assert r.exit_code == 130 and "interrupted after epoch 1/2; continue with --resume" in r.output, r.output
    r = run_cli(*args, "--resume")
    assert r.exit_code == 0, r.output
    folder = type(tiny_ds)(r.stdout.splitlines()[-1])  # the run folder: stdout's last line
    assert folder.parent == cache.Cache.resolve().root / "train" and cache.is_done(folder)
    assert json.loads((folder / "config.json").read_text())["optim"]["lr"] == 5e-4
    r = run_cli(*args)
    assert r.exit_code == 0 and "already trained" in r.output
    # without --dataset: the dataset the latest-dataset pointer names
    r = run_cli("train", "--config", str(cfg_file))
    assert r.exit_code == 1 and "no dataset found" in r.output and r.output.count("\n") == 1
    latest = cache.Cache.resolve().root / "dataset" / "tinyds0"
    shutil.copytree(tiny_ds, latest)
    cache.Cache.resolve().write_latest("dataset", latest)
    assert train.latest_dataset(cache.Cache.resolve()) == latest
    r = run_cli("train", "--config", str(cfg_file), "--lr", "5e-4")
    assert r.exit_code == 0 and str(folder) in r.output.splitlines()  # same dataset key, same run
    # user errors: one line
    r = run_cli("train", "--dataset", str(tmp_path / "nope"), "--config", str(cfg_file))
    assert r.exit_code == 1 and r.output.count("\n") == 1 and "nope" in r.output
    r = run_cli("train", "--dataset", str(tiny_ds), "--config", "no-such-config")
    assert r.exit_code == 1 and "no such training config" in r.output
    r = run_cli("train", "--dataset", str(tiny_ds), "--config", str(cfg_file), "--batch-size", "1")
    assert r.exit_code == 1 and "batch_size" in r.output


@pytest.mark.slow
def test_bench_train_command_smoke(tmp_path, run_cli):
    """The benchmark runs end to end and writes its JSON (figures are not asserted: not a timed test)."""
    cfg_file = tmp_path / "tiny.json"
    cfg_file.write_text(json.dumps(tiny_config(batch_size=4).to_dict()))
    out = tmp_path / "bench.json"
    r = run_cli("bench", "train", "--config", str(cfg_file), "--steps", "1", "--wide-steps", "1", "--trials", "1",
                "--json", str(out))
    assert r.exit_code == 0, r.output
    rows = json.loads(out.read_text())
    assert [row["width"] for row in rows] == [0.125, 1.0]
    for row in rows:
        assert {"model", "model_only_pairs_per_s", "loop_pairs_per_s", "ratio"} <= set(row)
        assert row["ratio"] == pytest.approx(row["loop_pairs_per_s"] / row["model_only_pairs_per_s"])
    assert "ratio" in r.output


def test_val_subset_is_spread_over_the_whole_shard(tiny_ds):
    """``val_max_pairs`` below the shard's size takes evenly spaced pairs (the shard is sorted by recording, so
    a prefix would drop whole validation recordings)."""
    from pipeline.config import EvalConfig
    from pipeline.io import shards

    ds = shards.PairDataset(tiny_ds, "val")
    assert len(ds) == 8
    cfg = tiny_config(eval=EvalConfig(val_max_pairs=4, test_max_frames=8, test_stride=1, batch_size=8))
    val, _ = train_loop.load_eval_sets(tiny_ds, cfg)
    left, right = val.left, val.right
    assert val.gt_left is None  # a hand-made shard without validation recordings
    for j, i in enumerate([0, 2, 5, 7]):  # round(linspace(0, 7, 4))
        assert torch.equal(left[j], ds[i][0]) and torch.equal(right[j], ds[i][1])


def _dataset_with_val_gt(root):
    """A dataset folder whose val shard comes from one validation recording with ground truth: recording
    ``v0``'s source frames 10..14 (ingest rows 0..4) have the constant GT disparity ``frame / 4`` px."""
    ds = make_pair_dataset(root)
    ing = root / "ingest-v0"
    ing.mkdir()
    (ing / "manifest.json").write_text(json.dumps({"stage": "ingest", "frames": 5, "frame_start": 10,
                                                  "has_gt": True}))
    gt = np.stack([np.full((H, W), f / 4, np.float32) for f in range(10, 15)])
    gt[:, 0, 0] = np.nan  # an invalid pixel: not counted
    np.savez(ing / "gt.npz", left=gt, right=gt)
    (ds / "index.csv").write_text("split,shard,row,recording,frame\n" +
                                  "".join(f"val,val.npy,{r},v0,{f}\n" for r, f in enumerate([12, 10, 14, 11])))
    np.save(ds / "val.npy", np.load(ds / "val.npy")[:4])
    m = json.loads((ds / "manifest.json").read_text())
    m.update(val_source="recordings", index="index.csv", val_pairs=4,
             val_recordings=[{"id": "v0", "ingest_dir": str(ing), "ingest_key": "ingest-v0", "frames": 5,
                              "frame_start": 10, "has_gt": True}])
    (ds / "manifest.json").write_text(json.dumps(m))
    return ds


def test_val_ground_truth_follows_the_index_and_gives_the_epe(tmp_path):
    from pipeline.io import shards

    ds = _dataset_with_val_gt(tmp_path / "data")
    gt = shards.load_val_gt(ds, np.array([2, 0, 3]))  # source frames 14, 12, 11
    assert gt.shape == (3, H, W)
    assert [float(g[1, 1]) for g in gt] == [14 / 4, 12 / 4, 11 / 4] and torch.isnan(gt[:, 0, 0]).all()
    val, _ = train_loop.load_eval_sets(ds, tiny_config())
    assert torch.allclose(val.gt_left, shards.load_val_gt(ds, np.arange(4)), equal_nan=True)
    r = train_loop.evaluate(_ConstantOrRamp(2.0, False), val.left, val.right, torch.device("cpu"), "fp32",
                            batch_size=3, gt_left=val.gt_left)
    expect = np.mean([abs(2.0 - f / 4) for f in (12, 10, 14, 11)])  # every valid pixel of a frame errs alike
    assert r.epe_px == pytest.approx(expect, rel=1e-6)


def test_smoothed_val_ssim_is_a_trailing_mean():
    rows = [{"epoch": 0, "val_ssim": 0.1}] + [{"epoch": e, "val_ssim": v} for e, v in
                                              enumerate([0.5, 0.9, 0.6, 0.7], start=1)]
    assert train_loop.smoothed_val_ssim(rows[:2], 3) == pytest.approx(0.5)  # the untrained row is not counted
    assert train_loop.smoothed_val_ssim(rows[:3], 3) == pytest.approx(0.7)
    assert train_loop.smoothed_val_ssim(rows, 3) == pytest.approx((0.9 + 0.6 + 0.7) / 3)
    assert train_loop.smoothed_val_ssim(rows, 1) == pytest.approx(0.7)
    assert train_loop.smoothed_val_ssim(rows + [{"epoch": 5, "val_ssim": None}], 3) is None


def test_cpu_long_is_cpu_default_for_longer():
    """cpu-long: the cpu-default recipe for 7.5x its pair presentations (30 x 200 steps of batch 8), the lr
    halved every 10 epochs; cpu-long-basic the same for Basic."""
    d, long_, longb = load_config("cpu-default"), load_config("cpu-long"), load_config("cpu-long-basic")
    assert long_.epochs * long_.steps_per_epoch * long_.batch_size == 48_000
    assert (long_.optim.lr, long_.optim.lr_step, long_.optim.lr_gamma) == (1e-3, 10, 0.5)
    assert dataclasses.replace(long_, name=d.name, epochs=d.epochs, steps_per_epoch=d.steps_per_epoch,
                               optim=d.optim) == d
    assert dataclasses.replace(longb, name="cpu-long", model=long_.model) == long_ and longb.model.arch == "basic"


def test_proxy_labels_train_a_run_of_its_own_and_leave_no_work_files(tiny_ds, monkeypatch):
    """``proxy = "SGBM"``: the matcher's confident labels of every train pair (each pair's known shift, as
    augmented) reach the loss; the term is logged, the run keyed apart from the plain one, the labels removed."""
    from models import losses

    seen = []
    real = losses.proxy_loss

    def spy(d_l, d_r, proxy):
        seen.append(proxy.clone())
        return real(d_l, d_r, proxy)

    monkeypatch.setattr(losses, "proxy_loss", spy)
    plain = tiny_config(epochs=1)
    cfg = dataclasses.replace(plain, proxy="SGBM", proxy_weight=2.0)
    assert train.declare(cfg, tiny_ds, store=cache.Cache.resolve()).key != train.declare(plain, tiny_ds, store=cache.Cache.resolve()).key
    assert train.declare(dataclasses.replace(cfg, proxy_weight=0.0), tiny_ds, store=cache.Cache.resolve()).key == train.declare(plain, tiny_ds, store=cache.Cache.resolve()).key
    folder = train.main(cfg, tiny_ds, progress=False)
    assert len(seen) == cfg.steps_per_epoch and all(p.shape == (8, 2, H, W) for p in seen)
    lab = torch.cat(seen)
    finite = lab[torch.isfinite(lab)]
    assert finite.numel() > 0.3 * lab.numel()
    # the pairs are shifts of 1..5 px (flip keeps them): SGBM's confident labels are those whole numbers
    whole = ((finite - finite.round()).abs() < 0.3) & (finite > 0.5) & (finite < 5.5)
    assert whole.float().mean() > 0.9, whole.float().mean()
    rows = read_metrics(folder)
    assert float(rows[1]["proxy"]) > 0
    assert not (folder / "proxy.npy").exists() and not (folder / "proxy_rows.npy").exists()
    assert cache.read_manifest(folder)["params"]["proxy"] == "SGBM"
    with pytest.raises(SiamdepthError, match="proxy must be one of"):
        dataclasses.replace(plain, proxy="ELAS9").validate()
    with pytest.raises(SiamdepthError, match="proxy_weight must be finite"):
        dataclasses.replace(plain, proxy="SGBM", proxy_weight=float("nan")).validate()
