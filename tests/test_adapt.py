"""The adapt stage: a trained network fine-tuned on one recording by the self-supervised loss.

The recording is a lossless side-by-side clip of a smooth random texture whose right view is the left shifted by
``D`` pixels (left(x) = right(x - D)), rectified, with ground truth D everywhere: adaptation must lower both the
loss and the EPE against it, from a base network whose map is spread over its whole range.
"""
from __future__ import annotations

import contextlib
import csv
import json
import os
import threading
import time
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, RandomSampler

from models.stereo import StereoNet, StereoNetConfig
from pipeline.checkpoint import load_checkpoint, load_model, save_checkpoint
from pipeline.errors import SiamdepthError
from pipeline.io import cache, threads
from pipeline.io.manifest import Recording
from pipeline.io.video import VideoWriter
from pipeline.stages import adapt, adapt_bulk

W, H, D, FRAMES = 64, 32, 3, 24
CFG = adapt.AdaptConfig(steps=30, lr=2e-3, loss="plus", batch_size=4, eval_every=10, eval_frames=8)


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 1.5)


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Recording:
    root = tmp_path_factory.mktemp("adapt")
    base = _texture(H, W + D + FRAMES, 0)
    with VideoWriter(root / "clip.mkv", 25, lossless=True) as vw:
        for t in range(FRAMES):
            b = base[:, t:t + W + D]
            vw.write(np.concatenate([b[:, :W], b[:, D:D + W]], axis=1))
    gt = np.full((FRAMES, H, W), D * 256, np.uint16)
    np.savez(root / "gt.npz", left=gt, right=gt)
    return Recording(id="shift3", layout="side-by-side", video=root / "clip.mkv", rectified=True,
                     split="test", ground_truth=root / "gt.npz")


@pytest.fixture(scope="module")
def base_ckpt(tmp_path_factory):
    """A width-0.125 network with BatchNorm statistics of textures and a map of the wrong scale: about
    ``D + 2.5`` px with some spread (a base network trained on other scenes)."""
    torch.manual_seed(0)
    net = StereoNet(StereoNetConfig(width=0.125))
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.momentum = None
    x = torch.from_numpy(np.stack([_texture(H, W, s) for s in range(4)])).permute(0, 3, 1, 2) / 255
    with torch.no_grad():
        net.train()(x, x.flip(-1))
        net.autoencoder.conv0.weight.normal_(0, 0.05)
        net.autoencoder.conv0.bias.fill_(float(torch.logit(torch.tensor((D + 2.5) / (0.3 * W)))))
    path = tmp_path_factory.mktemp("ckpt") / "base.pt"
    return save_checkpoint(path, model=net.eval(), epoch=1, config={"name": "tiny", "model": asdict(net.cfg),
                                                                    "size": [W, H]})


def read_rows(folder):
    with open(folder / "metrics.csv") as fh:
        return list(csv.DictReader(fh))


def test_split_frames_keeps_a_trailing_block_out():
    a, h = adapt.split_frames(10, 0.3)
    assert a.tolist() == list(range(7)) and h.tolist() == [7, 8, 9]
    a, h = adapt.split_frames(10, 0.0)
    assert a.tolist() == list(range(10)) and h.size == 0
    assert adapt.spaced(np.arange(10), 3).tolist() == [0, 4, 9] and adapt.spaced(np.arange(2), 5).tolist() == [0, 1]


def _shift_frames(tmp_path: Path) -> np.ndarray:
    """The ``rec`` clip's frames as an ingest memmap (F, 2, H, W, 3) uint8, written without a video."""
    base = _texture(H, W + D + FRAMES, 0)
    frames = np.lib.format.open_memmap(tmp_path / "frames.npy", "w+", np.uint8, (FRAMES, 2, H, W, 3))
    for t in range(FRAMES):
        b = base[:, t:t + W + D]
        frames[t, 0], frames[t, 1] = b[:, :W], b[:, D:D + W]
    frames.flush()
    return np.load(tmp_path / "frames.npy", mmap_mode="r")


class _Pairs(Dataset):
    """The reference reader: ``(row, left, right)`` items batched by a ``DataLoader`` (stack of (3, H, W))."""

    def __init__(self, frames, rows):
        self.frames, self.rows = frames, rows

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, i):
        pair = torch.from_numpy(np.array(self.frames[int(self.rows[i])])).permute(0, 3, 1, 2)
        return int(self.rows[i]), pair[0], pair[1]


def _reference_loader(frames, rows, cfg, chunk) -> DataLoader:
    """Batches drawn by ``RandomSampler`` with a ``(seed, chunk)`` generator and read by a ``DataLoader`` in the
    calling thread: what the adapt loop must reproduce."""
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + chunk)
    ds = _Pairs(frames, rows)
    sampler = RandomSampler(ds, replacement=True, num_samples=cfg.eval_every * cfg.batch_size, generator=g)
    return DataLoader(ds, batch_size=cfg.batch_size, sampler=sampler, drop_last=True)


def test_batches_are_the_dataloaders_and_never_held_out_frames(tmp_path):
    frames = _shift_frames(tmp_path)
    rows, held = adapt.split_frames(FRAMES, 0.25)
    drawn = adapt.batch_rows(rows, CFG, 0)
    assert drawn.shape == (CFG.eval_every, CFG.batch_size) and not set(drawn.ravel()) & set(held.tolist())
    assert np.array_equal(drawn, adapt.batch_rows(rows, CFG, 0))
    assert not np.array_equal(drawn, adapt.batch_rows(rows, CFG, 1))
    batches = list(adapt.FrameBatches(frames, drawn))
    reference = list(_reference_loader(frames, rows, CFG, 0))
    assert len(batches) == len(reference) == CFG.eval_every
    for (i, left, right), (i0, left0, right0) in zip(batches, reference, strict=True):
        assert torch.equal(i, i0) and i.dtype == torch.int64
        assert torch.equal(left, left0) and torch.equal(right, right0)
        assert left.is_contiguous() and left.dtype == torch.uint8 and left.shape == (CFG.batch_size, 3, H, W)


def test_prefetched_reads_ahead_boundedly_and_stops_its_thread():
    produced = []

    class Items:
        def __len__(self):
            return 50

        def __iter__(self):
            for i in range(50):
                produced.append(i)
                yield i

    def alive():
        return [t for t in threading.enumerate() if t.name == "test-prefetch"]

    with threads.Prefetched(Items(), 3, "test-prefetch") as items:
        assert len(items) == 50
        it = iter(items)
        assert [next(it) for _ in range(5)] == list(range(5))
        time.sleep(0.3)
        assert len(produced) <= 5 + 3 + 1  # the queue, and the item waiting to enter it
        assert alive()
    assert not alive()  # leaving the block mid-iteration joined the thread
    assert list(threads.Prefetched(Items(), 2, "test-prefetch")) == list(range(50)) and not alive()


def _run(tmp_path, name, base_ckpt, cfg, frames) -> Path:
    work = tmp_path / name
    work.mkdir()
    inp = adapt.AdaptInput(frames, None, Path(base_ckpt), torch.device("cpu"), "fp32", name)
    adapt.run_adaptation(inp, cfg, work, {}, progress=False, log=lambda m: None)
    return work


def test_prefetched_adaptation_gives_the_weights_of_the_dataloader(tmp_path, base_ckpt, monkeypatch):
    frames = _shift_frames(tmp_path)
    cfg = replace(CFG, steps=15, holdout=0.25)  # a short last chunk too
    threaded = _run(tmp_path, "threaded", base_ckpt, cfg, frames)

    def dataloader(reader, depth, name):  # whole chunks of the DataLoader in this thread (the last one cut short)
        return contextlib.nullcontext(_reference_loader(frames, adapt.split_frames(FRAMES, 0.25)[0], cfg,
                                                        chunks.pop(0)))

    chunks = [0, 1]
    monkeypatch.setattr(adapt, "Prefetched", dataloader)
    reference = _run(tmp_path, "reference", base_ckpt, cfg, frames)
    a, b = load_checkpoint(threaded / "last.pt")["model"], load_checkpoint(reference / "last.pt")["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    untimed = [[{k: v for k, v in r.items() if k != "seconds"} for r in read_rows(w)] for w in (threaded, reference)]
    assert untimed[0] == untimed[1] and len(untimed[0]) == 3  # steps 0, 10, 15: the same losses and measures


def test_an_interrupted_step_stops_the_prefetch_thread(tmp_path, base_ckpt, monkeypatch):
    from pipeline.stages import train

    seen = []

    def interrupted(model, loader, *args, **kwargs):
        seen.append(next(iter(loader)))
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "train_one_epoch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, "w", base_ckpt, CFG, _shift_frames(tmp_path))
    assert len(seen) == 1 and seen[0][1].shape == (CFG.batch_size, 3, H, W)
    assert not [t for t in threading.enumerate() if t.name == "siamdepth-adapt-batches"]


@pytest.mark.slow  # end to end: ingest, adapt (and infer / eval)
def test_adaptation_lowers_loss_and_epe_and_reruns_reuse(rec, base_ckpt):
    res = adapt.adapt_recording(rec, base_ckpt, replace(CFG, holdout=0.25), progress=False, log=lambda m: None)
    assert not res.reused
    for name in adapt.OUTS:
        assert (res.folder / name).is_file(), name
    rows = read_rows(res.folder)
    assert [int(r["step"]) for r in rows] == [0, 10, 20, 30]
    first, last = rows[0], rows[-1]
    assert float(rows[-1]["loss"]) < float(rows[1]["loss"])
    assert float(last["adapted_epe_px"]) < 0.5 * float(first["adapted_epe_px"])
    assert float(last["heldout_epe_px"]) < 0.5 * float(first["heldout_epe_px"])  # frames it never saw
    assert float(last["adapted_ssim"]) > float(first["adapted_ssim"])
    config = adapt.read_config(res.folder)
    assert config["base_sha256"] == cache.file_identity(base_ckpt)["sha256"]
    assert config["heldout_frames"] == [18, 24] and config["adapted_frames"] == [0, 18]
    best = load_checkpoint(res.folder / "best.pt")
    assert best["epoch"] == res.manifest["best_step"] and best["config"]["model"]["width"] == 0.125
    again = adapt.adapt_recording(rec, base_ckpt, replace(CFG, holdout=0.25), progress=False, log=lambda m: None)
    assert again.reused and again.folder == res.folder


def test_the_two_view_network_adapts_through_the_same_stage(rec, tmp_path):
    """A match network (no special case in the stage): its adaptation lowers the loss and the error on frames
    it never saw, and its best.pt is a match checkpoint that infer and eval load."""
    torch.manual_seed(0)
    net = StereoNet(StereoNetConfig(arch="match", width=0.5))
    ck = save_checkpoint(tmp_path / "match.pt", model=net.eval(), epoch=1,
                         config={"name": "tiny", "model": asdict(net.cfg), "size": [W, H]})
    res = adapt.adapt_recording(rec, ck, replace(CFG, holdout=0.25, steps=40), progress=False, log=lambda m: None)
    rows = read_rows(res.folder)
    assert float(rows[-1]["loss"]) < float(rows[1]["loss"])
    assert float(rows[-1]["heldout_epe_px"]) < 0.7 * float(rows[0]["heldout_epe_px"])
    assert load_model(res.folder / "best.pt", "cpu", expect_arch="match").arch == "match"


def test_key_changes_with_checkpoint_steps_and_holdout():
    base = adapt.adapt_stage("ing", "sha", CFG, "fp32").key
    assert len({base, adapt.adapt_stage("ing", "sha2", CFG, "fp32").key,
                adapt.adapt_stage("ing2", "sha", CFG, "fp32").key,
                adapt.adapt_stage("ing", "sha", replace(CFG, steps=31), "fp32").key,
                adapt.adapt_stage("ing", "sha", replace(CFG, holdout=0.1), "fp32").key,
                adapt.adapt_stage("ing", "sha", CFG, "bf16").key,
                adapt.adapt_stage("ing", "sha", CFG, "fp32", threads=1).key,
                adapt.adapt_stage("ing", "sha", CFG, "fp32", threads=2).key}) == 8


@pytest.mark.slow  # end to end: ingest, adapt (and infer / eval)
def test_killed_run_resumes_where_it_stopped(rec, base_ckpt, monkeypatch, capsys):
    cfg = replace(CFG, steps=20, seed=1)
    real = adapt.write_metrics
    calls = []

    def dies_after_first_chunk(path, rows):
        real(path, rows)
        calls.append(len(rows))
        if len(rows) == 2:
            raise KeyboardInterrupt  # killed after the first 10 steps were checkpointed

    monkeypatch.setattr(adapt, "write_metrics", dies_after_first_chunk)
    with pytest.raises(KeyboardInterrupt):
        adapt.adapt_recording(rec, base_ckpt, cfg, progress=False, log=lambda m: None)
    stage_dir = cache.Cache.resolve().root / "adapt"
    assert not [p for p in stage_dir.iterdir() if cache.is_done(p)]  # nothing looks finished
    monkeypatch.setattr(adapt, "write_metrics", real)
    capsys.readouterr()
    said = []
    res = adapt.adapt_recording(rec, base_ckpt, cfg, progress=True, log=said.append)
    assert [int(r["step"]) for r in read_rows(res.folder)] == [0, 10, 20]
    assert "adapt shift3: resuming at step 10 of 20" in said  # said, and one bar over all the steps from there
    err = capsys.readouterr().err
    assert "| 20/20 [" in err and "/10 [" not in err, err[-500:]
    fresh = adapt.adapt_recording(rec, base_ckpt, replace(cfg, seed=1, eval_frames=7), progress=False,
                                  log=lambda m: None)  # another key, uninterrupted: the same trajectory
    a, b = read_rows(res.folder), read_rows(fresh.folder)
    assert abs(float(a[-1]["loss"]) - float(b[-1]["loss"])) < 1e-6


def test_bad_settings_and_inputs_fail_cleanly(rec, base_ckpt, tmp_path):
    for bad, msg in ((replace(CFG, holdout=0.6), "holdout"), (replace(CFG, steps=0), "steps"),
                     (replace(CFG, loss="l2"), "loss preset")):
        with pytest.raises(SiamdepthError, match=msg):
            adapt.adapt_recording(rec, base_ckpt, bad, progress=False, log=lambda m: None)
    with pytest.raises(SiamdepthError, match="fewer than one batch"):
        adapt.adapt_recording(rec, base_ckpt, replace(CFG, batch_size=FRAMES + 1), progress=False,
                              log=lambda m: None)
    fake = tmp_path / "fake.pt"
    fake.write_bytes(b"not a checkpoint")
    with pytest.raises(SiamdepthError, match="fake.pt"):
        adapt.adapt_recording(rec, fake, CFG, progress=False, log=lambda m: None)
    assert not (cache.Cache.resolve().root / "adapt").exists() or not any(
        cache.is_done(p) for p in (cache.Cache.resolve().root / "adapt").iterdir())


@pytest.mark.slow  # end to end: ingest, adapt (and infer / eval)
def test_infer_adapt_uses_the_adapted_weights_and_names_both(rec, base_ckpt, tmp_path, run_cli):
    out = tmp_path / "out"
    args = ["infer", str(rec.video), "--rectified", "--checkpoint", str(base_ckpt), "--out", str(out),
            "--adapt", "--adapt-steps", "10", "--batch-size", "4"]
    r = run_cli(*args)
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    runs = [p for p in (cache.Cache.resolve().root / "adapt").iterdir() if cache.is_done(p)]
    assert len(runs) == 1
    adapted = runs[0] / "best.pt"
    assert summary["checkpoint"]["sha256"] == cache.file_identity(adapted)["sha256"]
    assert summary["adapted_from"]["sha256"] == cache.file_identity(base_ckpt)["sha256"]
    assert summary["adapted_from"]["adapt"]["steps"] == 10
    again = run_cli(*args)  # adapt and infer both reused
    assert again.exit_code == 0 and "reused" in again.output


def test_adapt_cli_prints_its_folder_and_fails_cleanly(rec, base_ckpt, run_cli):
    r = run_cli("adapt", str(rec.video), "--rectified", "--checkpoint", str(base_ckpt), "--steps", "10",
                "--batch-size", "4", "--holdout", "0.25")
    assert r.exit_code == 0, r.output
    folder = Path(r.stdout.strip().splitlines()[-1])
    assert cache.is_done(folder) and (folder / "best.pt").is_file() and folder.parent.name == "adapt"
    proxied = run_cli("adapt", str(rec.video), "--rectified", "--checkpoint", str(base_ckpt), "--steps", "10",
                      "--batch-size", "4", "--proxy", "SGBM", "--proxy-weight", "0.5")
    assert proxied.exit_code == 0, proxied.output
    folder = Path(proxied.stdout.strip().splitlines()[-1])
    cfg = adapt.read_config(folder)["adapt"]
    assert (cfg["proxy"], cfg["proxy_weight"]) == ("SGBM", 0.5)
    assert not (folder / adapt.PROXY_FILE).exists() and not (folder / adapt.PROXY_ROWS_FILE).exists()
    for extra, msg in ((["--holdout", "0.7"], "holdout"), (["--steps", "0"], "steps"),
                       (["--proxy", "SGBM", "--proxy-weight", "-1"], "proxy weight")):
        bad = run_cli("adapt", str(rec.video), "--rectified", "--checkpoint", str(base_ckpt), *extra)
        assert bad.exit_code == 1 and msg in bad.output and "Traceback" not in bad.output
        assert len(bad.output.strip().splitlines()) == 1
    missing = run_cli("adapt", "nope.mp4", "--rectified", "--checkpoint", str(base_ckpt))
    assert missing.exit_code == 1 and "nope.mp4" in missing.output


def test_ground_truth_is_memory_mapped_not_loaded(tmp_path):
    a = np.random.default_rng(0).random((5, 4, 6)).astype(np.float32)
    np.savez(tmp_path / "gt.npz", left=a, right=a + 1)  # np.savez stores members uncompressed, like ingest
    m = adapt.open_gt_left(tmp_path / "gt.npz")
    assert isinstance(m, np.memmap) and np.array_equal(m, a)
    np.savez_compressed(tmp_path / "z.npz", left=a, right=a)
    with pytest.raises(SiamdepthError, match="compressed"):
        adapt.open_gt_left(tmp_path / "z.npz")


@pytest.mark.slow  # end to end: ingest, adapt (and infer / eval)
def test_eval_adapt_adds_the_adapted_and_held_out_rows(rec, base_ckpt, tmp_path):
    from pipeline.stages import evaluate

    manifest = tmp_path / "m.toml"
    manifest.write_text(f'[[recording]]\nid = "shift3"\nlayout = "side-by-side"\nvideo = "{rec.video}"\n'
                        f'rectified = true\nsplit = "test"\nground_truth = "{rec.ground_truth}"\n')
    cfg = replace(CFG, steps=20)
    report = evaluate.run_eval(evaluate.EvalConfig(manifest, [base_ckpt],
                                                   ["nets"],
                                                   evaluate.EvalOptions(adapt_cfg=cfg, progress=False),
                                                   out=tmp_path / "eval"))
    rows = {r["method"]: r for r in report.rows if r["source"] == "measured"}
    base = next(n for n in rows if "adapt" not in n)
    assert set(rows) == {base, f"{base}+adapt", f"{base}+adapt (held-out block)"}
    assert float(rows[f"{base}+adapt"]["epe_px"]) < 0.5 * float(rows[base]["epe_px"])
    # frames never adapted on gain less, and how much less depends on the CPU's float kernels (0.504 x on an
    # AMD EPYC with AVX512-BF16, below 0.5 x on the Intel machine with AMX)
    assert float(rows[f"{base}+adapt (held-out block)"]["epe_px"]) < 0.6 * float(rows[base]["epe_px"])
    held = list(csv.DictReader(open(next((tmp_path / "eval").glob("frames_*held-out*.csv")))))
    assert sorted(int(r["frame"]) for r in held) == list(range(18, 24))  # only frames never adapted on
    done = [p for p in (cache.Cache.resolve().root / "adapt").iterdir() if cache.is_done(p)]
    holdouts = sorted(adapt.read_config(p)["adapt"]["holdout"] for p in done)
    assert holdouts == [0.0, evaluate.HELDOUT]
    again = evaluate.run_eval(evaluate.EvalConfig(manifest, [base_ckpt],
                                                  ["nets"],
                                                  evaluate.EvalOptions(adapt_cfg=cfg, progress=False),
                                                  out=tmp_path / "eval"))
    assert again.reused and again.rows == report.rows



def test_eval_adapts_only_networks_it_evaluates(base_ckpt, tmp_path):
    from pipeline.stages import evaluate

    with pytest.raises(SiamdepthError, match="other.pt.*not among the evaluated checkpoints"):
        evaluate.run_eval(evaluate.EvalConfig(tmp_path / "m.toml",
                                              [base_ckpt],
                                              ["nets"],
                                              evaluate.EvalOptions(adapt_cfg=CFG, progress=False),
                                              out=tmp_path / "eval",
                                              adapt_checkpoints=[tmp_path / "other.pt"]))
    assert not (tmp_path / "eval").exists()

def test_bench_times_the_chunk_after_the_warm_up(tmp_path):
    from pipeline.bench import adapt as bench_adapt

    cfg = bench_adapt.adapt_cfg(20)
    assert (cfg.steps, cfg.eval_every) == (40, 20)
    adapt.write_metrics(tmp_path / "metrics.csv", [{"step": 0}, {"step": 20, "seconds": 9.0},
                                                   {"step": 40, "seconds": 4.0}])
    assert bench_adapt.loop_steps_per_s(tmp_path) == 5.0  # 20 steps in 4 s; the 9-s warm-up chunk not counted
    adapt.write_metrics(tmp_path / "metrics.csv", [{"step": 0}])
    with pytest.raises(ValueError, match="no timed chunk"):
        bench_adapt.loop_steps_per_s(tmp_path)


def test_cosine_schedule_rates_per_chunk_and_bad_schedule():
    cfg = adapt.AdaptConfig(steps=400, lr=1e-3, eval_every=100, schedule="cosine")
    # chunk middles 50, 150, 250, 350 of 400 steps: lr (1 + cos(pi m / 400)) / 2
    expect = [1e-3 * (1 + np.cos(np.pi * m / 400)) / 2 for m in (50, 150, 250, 350)]
    assert [adapt.lr_at_chunk(cfg, c) for c in range(4)] == pytest.approx(expect, rel=1e-12)
    assert adapt.lr_at_chunk(cfg, 0) == pytest.approx(0.9619e-3, abs=1e-7) and adapt.lr_at_chunk(cfg, 3) < 0.04e-3
    assert adapt.lr_at_chunk(replace(cfg, schedule="constant"), 3) == 1e-3
    # a last, shorter chunk (steps 300-350) takes the rate at its own middle, 325 of 350
    short = replace(cfg, steps=350)
    assert adapt.lr_at_chunk(short, 3) == pytest.approx(1e-3 * (1 + np.cos(np.pi * 325 / 350)) / 2, rel=1e-12)
    with pytest.raises(SiamdepthError, match="unknown lr schedule 'step'"):
        replace(cfg, schedule="step").validate()


def test_side_by_side_adaptations_write_what_one_by_one_does(rec, base_ckpt, tmp_path):
    """``adapt_in_parallel`` runs the pending adaptations in spawned workers: the entries are those
    ``adapt_recording`` writes in this process (the same keys and weights: the thread count is the config's,
    ``CPU_THREADS`` by default, whatever the process's), and cached ones are not redone."""
    cfg = replace(CFG, steps=20)
    jobs = [(rec, cfg), (rec, replace(cfg, holdout=0.25))]
    quiet = {"progress": False, "log": lambda s: None}
    os.environ[cache.ENV_CACHE] = str(tmp_path / "side-by-side")
    here = adapt_bulk.adapt_in_parallel(jobs, base_ckpt, "cpu", workers=2, **quiet)
    par = [adapt.adapt_recording(r, base_ckpt, c, device="cpu", **quiet) for r, c in jobs]
    assert all(p.reused for p in par) and here == {p.folder for p in par}
    assert adapt_bulk.adapt_in_parallel(jobs, base_ckpt, "cpu", workers=2, **quiet) == set()  # all cached
    os.environ[cache.ENV_CACHE] = str(tmp_path / "one-by-one")
    assert adapt_bulk.adapt_in_parallel(jobs[:1], base_ckpt, "cpu", workers=2, **quiet) == set()  # one job: not here
    torch.set_num_threads(2)  # the config's thread count applies while adapting, then this one is back
    seq = [adapt.adapt_recording(r, base_ckpt, c, device="cpu", **quiet) for r, c in jobs]
    assert torch.get_num_threads() == 2
    assert all(adapt.read_config(x.folder)["threads"] == adapt.CPU_THREADS for x in seq)
    for a, b in zip(par, seq, strict=True):
        assert a.folder.name == b.folder.name
        wa, wb = (load_checkpoint(x.folder / "best.pt")["model"] for x in (a, b))
        assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_a_failing_side_by_side_job_raises_or_is_left_to_the_sequential_pass(rec, base_ckpt, tmp_path):
    bad = replace(rec, id="missing", video=tmp_path / "nope.mkv")
    jobs = [(rec, replace(CFG, steps=10)), (bad, replace(CFG, steps=10))]
    with pytest.raises(SiamdepthError):
        adapt_bulk.adapt_in_parallel(jobs, base_ckpt, "cpu", workers=2, progress=False, log=lambda s: None)
    assert adapt_bulk.adapt_in_parallel(jobs, base_ckpt, "cpu", workers=2, keep_going=True, progress=False,
                                   log=lambda s: None) == set()  # one job left: nothing side by side


def test_proxy_labels_are_the_matchers_confident_shift_and_are_written_once(tmp_path, monkeypatch):
    frames = _shift_frames(tmp_path)
    rows, labels = adapt.proxy_labels(frames, np.array([5, 0, 2, 2]), "SGBM", tmp_path, progress=False)
    assert rows.tolist() == [0, 2, 5]  # the rows drawn, once each, sorted
    assert labels.shape == (3, 2, H, W) and labels.dtype == np.float16
    for i in range(3):
        for view in (0, 1):
            lab = labels[i, view].astype(np.float32)
            ok = np.isfinite(lab)
            assert ok.mean() > 0.6  # most of the textured view is labelled ...
            assert np.abs(lab[ok] - D).mean() < 0.25  # ... with the known shift (a hand-shifted pair)
    assert not list(tmp_path.glob("*.tmp"))

    def no_matcher(*a, **k):
        raise AssertionError("labels recomputed")

    with monkeypatch.context() as m:
        m.setattr("pipeline.baselines.make_matcher", no_matcher)
        again = adapt.proxy_labels(frames, np.array([0, 2, 5]), "SGBM", tmp_path, progress=False)  # reused
    assert np.array_equal(np.asarray(again[1]), np.asarray(labels), equal_nan=True)
    other_rows, other = adapt.proxy_labels(frames, np.array([1, 3]), "SGBM", tmp_path, progress=False)
    assert other_rows.tolist() == [1, 3] and other.shape[0] == 2  # other rows: made anew, not the stale file
    batch = np.array([[3, 1, 1, 3]])
    (_, _, _, lab), = list(adapt.FrameBatches(frames, batch, (other_rows, other)))
    assert lab.dtype == torch.float32 and lab.shape == (4, 2, H, W)
    want = torch.from_numpy(np.asarray(other, np.float32)[[1, 0, 0, 1]])
    assert torch.equal(torch.nan_to_num(lab, -1), torch.nan_to_num(want, -1))
    with pytest.raises(ValueError, match="no proxy labels for rows"):
        list(adapt.FrameBatches(frames, np.array([[1, 2]]), (other_rows, other)))


def _one_step(net, batch, proxy_weight, lr=1.0):
    """One plain-SGD step of ``train_one_epoch`` on ``batch``; the weights after it."""
    from pipeline.config import AugmentConfig
    from pipeline.stages.train_loop import StepSettings, train_one_epoch

    opt = torch.optim.SGD(net.parameters(), lr=lr)
    st = StepSettings(CFG.loss_config(), "siamese", AugmentConfig(flip=False, colour=False), 0, proxy_weight=proxy_weight)
    stats = train_one_epoch(net, [batch], opt, torch.device("cpu"), st, epoch=0, progress=False)
    return stats, [p.detach().clone() for p in net.parameters()]


def test_the_proxy_term_is_in_the_gradient_and_weight_zero_changes_nothing(tmp_path, base_ckpt):
    from models.losses import proxy_loss, stereo_loss
    from pipeline.checkpoint import load_model

    frames = _shift_frames(tmp_path)
    rows, labels = adapt.proxy_labels(frames, np.arange(4), "SGBM", tmp_path, progress=False)
    (idx, left, right, lab), = list(adapt.FrameBatches(frames, np.arange(4)[None], (rows, labels)))

    def fresh():
        return load_model(base_ckpt, torch.device("cpu")).model

    _, plain = _one_step(fresh(), (idx, left, right), 0.0)
    _, zero = _one_step(fresh(), (idx, left, right, lab), 0.0)
    assert all(torch.equal(a, b) for a, b in zip(plain, zero, strict=True))  # labels at weight 0: no effect
    stats, stepped = _one_step(fresh(), (idx, left, right, lab), 0.7)
    net = fresh().train()  # the reference gradient, by hand: d/dw (stereo loss + 0.7 proxy loss)
    lf, rf = left.float() / 255, right.float() / 255
    out = net(lf, rf)
    proxy = proxy_loss(out.disp_left, out.disp_right, lab)
    (stereo_loss(lf, rf, out, CFG.loss_config(), "siamese").total + 0.7 * proxy).backward()
    for p0, p1, p in zip(fresh().parameters(), stepped, net.parameters(), strict=True):
        torch.testing.assert_close(p0.detach() - p1, p.grad, rtol=1e-4, atol=1e-6)  # SGD, lr 1: step = -grad
    assert stats.proxy == pytest.approx(proxy.item(), rel=1e-5) and stats.proxy > 0


def test_adaptation_with_proxy_labels_logs_the_term_and_leaves_no_labels_behind(tmp_path, base_ckpt):
    frames = _shift_frames(tmp_path)
    cfg = replace(CFG, steps=20, proxy="SGBM", proxy_weight=1.0)
    work = _run(tmp_path, "proxy", base_ckpt, cfg, frames)
    rows = read_rows(work)
    assert rows[0]["proxy"] == "" and float(rows[1]["proxy"]) > 0 and float(rows[2]["proxy"]) > 0
    plain_work = _run(tmp_path, "plain", base_ckpt, replace(cfg, proxy="none"), frames)
    assert float(read_rows(plain_work)[1]["proxy"]) == 0.0
    a, b = load_checkpoint(work / "last.pt")["model"], load_checkpoint(plain_work / "last.pt")["model"]
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the labels moved the weights
    assert not (work / adapt.PROXY_FILE).exists() and not (work / adapt.PROXY_ROWS_FILE).exists()


def test_proxy_settings_are_in_the_key_only_where_labels_are_used():
    key = lambda c: adapt.adapt_stage("ing", "sha", c, "fp32").key  # noqa: E731
    on = replace(CFG, proxy="SGBM", proxy_weight=1.0)
    assert "proxy" not in CFG.key_params() and "proxy_weight" not in CFG.key_params()
    assert key(CFG) == key(replace(CFG, proxy_weight=0.5)) == key(replace(on, proxy_weight=0.0))  # no labels
    assert len({key(CFG), key(on), key(replace(on, proxy_weight=0.5))}) == 3
    assert not replace(on, proxy_weight=0.0).uses_proxy() and on.uses_proxy()


def test_an_adapt_job_checks_its_options_and_run_adapts_one_recording(rec, base_ckpt, tmp_path):
    """``adapt_bulk.AdaptJob`` fails on construction, naming the option (and the file), where its options do not
    fit together; ``adapt_bulk.run`` on one recording returns the adapted network's cache folder."""
    from pipeline.inputs import RecordingInput
    from pipeline.stages import adapt_bulk

    m = tmp_path / "m.toml"
    bad = [(RecordingInput(), {}, "give a VIDEO"),
           (RecordingInput(manifest_path=m, calib=tmp_path / "c.yaml"), {}, "give a VIDEO"),
           (RecordingInput(video="v.mp4", split="test"), {}, "--split applies"),
           (RecordingInput(manifest_path=m, shard="0/2"), {}, "no --shard"),
           (RecordingInput(video="v.mp4"), {"settings": replace(CFG, steps=0)}, "v.mp4: --steps must be at least 1")]
    for inp, kw, needle in bad:
        with pytest.raises(SiamdepthError, match=needle):
            adapt_bulk.AdaptJob(inp, **kw)
    job = adapt_bulk.AdaptJob(RecordingInput(str(rec.video), rectified=True), replace(CFG, steps=10), base_ckpt,
                              "cpu")
    folder = adapt_bulk.run(job, cache.Cache.resolve(), log=lambda m: None)
    assert cache.is_done(folder) and (folder / "best.pt").is_file()
    assert folder.parent == cache.Cache.resolve().stage_dir(adapt.STAGE)


def test_bad_proxy_settings_fail_cleanly(rec, base_ckpt):
    for bad, msg in ((replace(CFG, proxy="ELAS9"), "unknown proxy"), (replace(CFG, proxy_weight=-1.0), "weight"),
                     (replace(CFG, proxy="SGBM", proxy_weight=float("inf")), "finite")):
        with pytest.raises(SiamdepthError, match=msg):
            adapt.adapt_recording(rec, base_ckpt, bad, progress=False, log=lambda m: None)


def test_adapt_proxy_reaches_the_adaptation_of_infer_and_eval(run_cli, monkeypatch, tmp_path):

    from pipeline import cli
    from pipeline.stages import evaluate
    from pipeline.stages import infer as infer_stage

    seen = {}

    def capture(name):
        def stop(cfg, *args, **kwargs):  # run_eval's EvalConfig / infer's InferConfig
            seen[name] = cfg.options.adapt_cfg if name == "eval" else cfg.adapt
            raise SiamdepthError("stopped here")
        return stop

    monkeypatch.setattr(evaluate, "run_eval", capture("eval"))
    monkeypatch.setattr(infer_stage, "run", capture("infer"))
    assert run_cli("eval", "--adapt", "--adapt-proxy", "SGBM").exit_code == 1
    assert run_cli("infer", "x.mp4", "--rectified", "--adapt", "--adapt-proxy", "SGBM").exit_code == 1
    assert seen["eval"].proxy == seen["infer"].proxy == "SGBM"
    assert run_cli("eval", "--adapt").exit_code == 1 and seen["eval"].proxy == "none"  # adapt's default
    choices = [list(p.type.choices) for c in ("adapt", "infer", "eval") for p in cli.cli.commands[c].params
               if p.name == "adapt_proxy"]
    assert choices == [list(adapt.PROXIES)] * 3


def test_infer_eval_and_adapt_take_the_same_adaptation_settings(run_cli, monkeypatch):
    """One option group (``cli_options.adapt_options``): ``adapt --lr X`` and ``infer / eval --adapt --adapt-lr X``
    give the same AdaptConfig, every setting of the group on all three commands."""
    from pipeline import cli, cli_options
    from pipeline.stages import evaluate
    from pipeline.stages import infer as infer_stage

    names = {c: {p.opts[0] for p in cli.cli.commands[c].params if p.name.startswith("adapt_")}
             for c in ("adapt", "infer", "eval")}
    group = {f"--{name}" for name, _, _ in cli_options.ADAPT_SETTINGS}
    assert group <= names["adapt"] and {f"--adapt-{n[2:]}" for n in group} <= names["infer"] & names["eval"]
    seen = {}

    def capture(name):
        def stop(cfg, *args, **kwargs):  # run_eval's EvalConfig / infer's InferConfig
            seen[name] = cfg.options.adapt_cfg if name == "eval" else cfg.adapt
            raise SiamdepthError("stopped here")
        return stop

    monkeypatch.setattr(evaluate, "run_eval", capture("eval"))
    monkeypatch.setattr(infer_stage, "run", capture("infer"))
    given = ("lr", "3e-4", "steps", "120", "batch-size", "2", "seed", "5", "lr-schedule", "cosine", "loss", "paper",
             "proxy", "SGBM", "proxy-weight", "0.5")
    prefixed = [f"--adapt-{v}" if i % 2 == 0 else v for i, v in enumerate(given)]
    assert run_cli("eval", "--adapt", *prefixed).exit_code == 1
    assert run_cli("infer", "x.mp4", "--rectified", "--adapt", *prefixed).exit_code == 1
    for cfg in (seen["eval"], seen["infer"]):
        assert (cfg.lr, cfg.steps, cfg.batch_size, cfg.seed, cfg.schedule, cfg.loss, cfg.proxy, cfg.proxy_weight) \
            == (3e-4, 120, 2, 5, "cosine", "paper", "SGBM", 0.5)
    assert run_cli("eval", "--adapt").exit_code == 1 and seen["eval"] == adapt.AdaptConfig()


def test_adapt_help_states_the_stage_defaults():
    """The CLI keeps torch out of its import (the help text is written out); it must say what AdaptConfig does."""
    from click.testing import CliRunner

    from pipeline.cli import cli
    from pipeline.stages.adapt import AdaptConfig

    text = " ".join(CliRunner().invoke(cli, ["adapt", "--help"], terminal_width=200).output.split())
    d = AdaptConfig()
    for option, value in (("--steps", d.steps), ("--lr", d.lr), ("--batch-size", d.batch_size),
                          ("--seed", d.seed), ("--lr-schedule", d.schedule), ("--loss", d.loss),
                          ("--proxy", d.proxy), ("--proxy-weight", d.proxy_weight)):
        said = text.split(option + " ", 1)[1].split("[default: ", 1)[1].split("]", 1)[0]
        said = said.split(" ", 1)[0].rstrip(",")
        assert (float(said) == value) if isinstance(value, float) else said == str(value), (option, said)
