"""Checkpoints: weights_only loading, rebuilding the model from the file alone, RNG states, bad files."""
from __future__ import annotations

import argparse
import dataclasses
import random

import numpy as np
import pytest
import torch

from models.stereo import StereoNet, StereoNetConfig
from pipeline.checkpoint import load_checkpoint, load_model, rng_state, save_checkpoint, set_rng_state
from pipeline.errors import SiamdepthError


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: a second OpenMP thread only costs time on a shared machine
    yield
    torch.set_num_threads(n)


def make_ckpt(path, arch="siamese", width=0.125, seed=0):
    torch.manual_seed(seed)
    cfg = StereoNetConfig(arch=arch, width=width)
    model = StereoNet(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=5, gamma=0.5)
    x = torch.rand(2, 3, 32, 64)
    model(x, x).disp_left.mean().backward()  # give Adam some state
    opt.step()
    sched.step()
    config = {"name": "t", "model": dataclasses.asdict(cfg), "epochs": 1}
    save_checkpoint(path, model=model, optimizer=opt, scheduler=sched, epoch=1, config=config,
                    metrics=[{"epoch": 1, "loss": 0.5, "val_ssim": None}])
    return model, opt, sched


def test_round_trip_weights_only_and_rebuild_from_config(tmp_path):
    p = tmp_path / "a.pt"
    model, opt, sched = make_ckpt(p)
    raw = torch.load(p, weights_only=True)  # loads as plain data: no pickled code
    assert set(raw) >= {"model", "optimizer", "scheduler", "epoch", "config", "rng", "metrics"}
    assert raw["config"]["model"] == {"arch": "siamese", "width": 0.125, "max_disp": 0.3}
    lm = load_model(p, "cpu")
    rebuilt, ckpt = lm.model, load_checkpoint(p)
    assert lm.epoch == 1 and lm.arch == "siamese" and len(lm.sha256) == 64
    assert isinstance(rebuilt, StereoNet) and not rebuilt.training
    assert rebuilt.cfg == StereoNetConfig(arch="siamese", width=0.125)
    model.eval().to_channels_last()  # as load_model lays the rebuilt one out
    x, y = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    a, b = model.predict(x, y), rebuilt.predict(x, y)
    assert torch.equal(a.disp_left, b.disp_left) and torch.equal(a.disp_right, b.disp_right)
    # optimiser and scheduler resume
    opt2 = torch.optim.Adam(rebuilt.parameters(), lr=1e-3)
    opt2.load_state_dict(ckpt["optimizer"])
    sched2 = torch.optim.lr_scheduler.StepLR(opt2, step_size=5, gamma=0.5)
    sched2.load_state_dict(ckpt["scheduler"])
    assert sched2.last_epoch == 1 and ckpt["epoch"] == 1 and ckpt["metrics"][0]["loss"] == 0.5
    assert not list(tmp_path.glob(".*tmp"))  # atomic write left no temporary file


def test_rng_states_round_trip():
    torch.manual_seed(3)
    np.random.seed(3)
    random.seed(3)
    state = rng_state()
    expect = (torch.rand(3), np.random.rand(3), random.random())
    torch.rand(10), np.random.rand(10), random.random()
    set_rng_state(state)
    got = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(expect[0], got[0]) and np.array_equal(expect[1], got[1]) and expect[2] == got[2]


def _one_line_error(path, **kw):
    with pytest.raises(SiamdepthError) as e:
        load_model(path, "cpu", **kw)
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg
    return msg


def test_bad_checkpoints(tmp_path):
    good = tmp_path / "good.pt"
    make_ckpt(good)
    data = good.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    assert "corrupt or truncated" in _one_line_error(truncated)
    flipped = tmp_path / "flipped.pt"
    flipped.write_bytes(data[:100] + bytes(b ^ 0xFF for b in data[100:400]) + data[400:])
    _one_line_error(flipped)
    rnd = tmp_path / "random.pt"
    rnd.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    assert "corrupt or truncated" in _one_line_error(rnd)
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    _one_line_error(empty)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, other)  # a torch file, but not ours
    assert "not a siamdepth training checkpoint" in _one_line_error(other)
    code = tmp_path / "code.pt"
    torch.save({"format": "x", "obj": argparse.Namespace(a=1)}, code)  # unpickling it would run code
    assert "refused by torch.load(weights_only=True)" in _one_line_error(code)
    assert "no such checkpoint" in _one_line_error(tmp_path / "missing.pt")


def test_checkpoint_of_another_architecture(tmp_path):
    p = tmp_path / "siam.pt"
    make_ckpt(p, arch="siamese")
    assert "architecture 'siamese', expected 'basic'" in _one_line_error(p, expect_arch="basic")
    load_model(p, "cpu", expect_arch="siamese")
    # weights that do not fit the network the config describes (e.g. another width)
    wide = tmp_path / "wide.pt"
    make_ckpt(wide, width=0.25)
    ck = load_checkpoint(wide)
    ck["config"]["model"]["width"] = 0.125
    torch.save(ck, wide)
    assert "weights do not fit" in _one_line_error(wide)
    # a config the model cannot be built from
    bad = load_checkpoint(p)
    bad["config"]["model"] = {"arch": "resnet", "width": 1.0}
    torch.save(bad, tmp_path / "badcfg.pt")
    _one_line_error(tmp_path / "badcfg.pt")
