"""Two CPU ranks (gloo) through the real training entry (``train.main``, with torchrun's environment
variables) end with identical weights, equal to one process with the same global batch.

Batch norm is synchronised across ranks (``distributed.CPUSyncBatchNorm``): with per-rank statistics the runs
would differ by far more than rounding. The comparison runs in float64: in float32 a rounding-level
difference (summation order of the all-reduce) can move a max-pool argmax among tied ReLU zeros, and
max-unpooling then puts an O(1) decoder value at another pixel, so two float32 runs that differ only by
rounding drift apart visibly within a few Adam steps (perturbing the input by 1e-7 does the same to a
single process). In float64 that does not happen and the runs agree to ~1e-9: both runs build their network
through a patched ``train.build_model`` that makes it float64 (and keeps it, to read its trained weights), with
``precision = "fp32"`` (no autocast).
"""
from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp
from helpers import make_pair_dataset, tiny_config

from models.losses import LossConfig
from models.stereo import StereoNet, StereoNetConfig
from pipeline import distributed
from pipeline.checkpoint import load_checkpoint
from pipeline.config import AugmentConfig
from pipeline.io import cache
from pipeline.stages import train, train_loop

# the tiny dataset's pairs are uniform shifts: a constant map is the right answer, and train warns about it
pytestmark = pytest.mark.filterwarnings("ignore:.*spatially constant:pipeline.errors.SiamdepthWarning")

STEPS = 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def float64_networks(setattr_=setattr) -> list:
    """Patch ``train.build_model`` (with ``setattr_``: ``monkeypatch.setattr`` in the test process) to build
    float64 networks; returns the list that receives each one built."""
    real, built = train.build_model, []

    def build(cfg):
        net = real(cfg).double()
        built.append(net)
        return net

    setattr_(train, "build_model", build)
    return built


def _worker(rank: int, world: int, port: int, cfg, ds, cache_dir, out_dir) -> None:
    import os

    os.environ.update({"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    os.environ[cache.ENV_CACHE] = str(cache_dir)
    built = float64_networks()  # a spawned process of its own: the patch dies with it
    folder = train.main(cfg, ds, progress=False)
    torch.save({k: v.detach().cpu() for k, v in built[0].state_dict().items()}, out_dir / f"rank{rank}.pt")
    if rank == 0:
        (out_dir / "run_dir.txt").write_text(str(folder))


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["siamese", "match"])
def test_two_ranks_equal_one_process(tmp_path, monkeypatch, arch):
    ds = make_pair_dataset(tmp_path / "data", n_train=32, n_val=4, n_test=4)
    # 4 pairs per rank, augmentation on (match: with its shift and per-view jitter); float64 networks never autocast
    extra = {} if arch == "siamese" else {
        "model": StereoNetConfig("match", 0.25, 0.3), "loss": LossConfig.plus(),
        "augment": AugmentConfig(shift=True, views=True)}
    cfg = tiny_config(epochs=1, steps_per_epoch=STEPS, batch_size=8, precision="fp32", **extra)
    ddp_cache = tmp_path / "ddp-cache"
    mp.spawn(_worker, args=(2, _free_port(), cfg, ds, ddp_cache, tmp_path), nprocs=2, join=True)
    r0, r1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    for k in r0:
        assert torch.equal(r0[k], r1[k]), k  # both ranks hold the same weights and BN statistics

    # rank 0 alone published the run folder, and its last.pt holds those weights
    run_dir = type(tmp_path)((tmp_path / "run_dir.txt").read_text())
    assert cache.is_done(run_dir) and run_dir.parent == ddp_cache / "train"
    published = load_checkpoint(run_dir / "last.pt")["model"]
    for k in r0:
        assert torch.equal(published[k], r0[k]), k

    # one process, same global batch of 8, same entry
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        os.environ[cache.ENV_CACHE] = str(tmp_path / "single-cache")
        built = float64_networks(monkeypatch.setattr)
        single = train.main(cfg, ds, progress=False)
    finally:
        torch.set_num_threads(n)
    ref = built[0].state_dict()
    torch.manual_seed(cfg.seed)
    init = StereoNet(cfg.model).double().state_dict()
    for k in r0:
        if r0[k].is_floating_point():
            assert (ref[k] - init[k]).abs().max() > 1e-6, k  # the weight did move
            torch.testing.assert_close(r0[k], ref[k], rtol=1e-6, atol=1e-9, msg=k)
        else:
            assert torch.equal(r0[k], ref[k]), k  # num_batches_tracked
    tracked = [k for k in r0 if k.endswith("num_batches_tracked")]
    assert tracked and all(int(r0[k]) == STEPS for k in tracked)  # 2-D and 3-D BatchNorms synchronised alike
    # the logged (all-reduced) epoch losses and the evaluation agree too (models.losses works in float32)
    ddp_rows, one_rows = (load_checkpoint(d / "last.pt")["metrics"] for d in (run_dir, single))
    for a, b in zip(ddp_rows, one_rows, strict=True):
        for col in ("loss", "l_l", "l_r", "l_c", "val_ssim", "test_ssim"):
            assert (a[col] is None and b[col] is None) or a[col] == pytest.approx(b[col], rel=1e-6), col


@pytest.mark.parametrize("world, batch", [(3, 8)])
def test_batch_must_divide_over_ranks(world, batch, tmp_path):
    from pipeline.errors import SiamdepthError

    ds = make_pair_dataset(tmp_path / "data", n_train=16, n_val=2, n_test=2)
    from pipeline.io import shards

    with pytest.raises(SiamdepthError, match="not divisible by the 3 ranks"):
        train_loop.make_loader(shards.PairDataset(ds), tiny_config(batch_size=batch),
                               distributed.DistInfo(0, world, 0), torch.device("cpu"))


def _bn_worker(rank: int, world: int, port: int, x, out_dir) -> None:
    import os

    import torch.distributed as dist

    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        bn = distributed.CPUSyncBatchNorm(x.shape[1]).train()
        half = x.chunk(world)[rank].to(torch.bfloat16)  # what a conv hands on under CPU bf16 autocast
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = bn(half)
        torch.save({"y": y.detach().float(), "y_dtype": str(y.dtype), "mean": bn.running_mean.clone(),
                    "var": bn.running_var.clone()}, out_dir / f"bn{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_cpu_sync_batchnorm_keeps_float32_statistics_under_bf16(tmp_path):
    """Under bf16 autocast the synchronised BN's statistics are float32, as ``nn.BatchNorm2d``'s are: its
    output and running statistics over 2 ranks match one BatchNorm2d over the whole (bf16-rounded) batch."""
    g = torch.Generator().manual_seed(0)
    x = (torch.randn(8, 4, 6, 5, generator=g) * 3 + 10).to(torch.bfloat16).float()  # mean >> std: bf16 sums drift
    mp.spawn(_bn_worker, args=(2, _free_port(), x, tmp_path), nprocs=2, join=True)
    r = [torch.load(tmp_path / f"bn{k}.pt") for k in range(2)]
    ref = torch.nn.BatchNorm2d(4).train()
    y_ref = ref(x)
    assert r[0]["y_dtype"] == "torch.float32"
    torch.testing.assert_close(torch.cat([r[0]["y"], r[1]["y"]]), y_ref.detach(), rtol=1e-4, atol=1e-4)
    for k in range(2):
        torch.testing.assert_close(r[k]["mean"], ref.running_mean, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(r[k]["var"], ref.running_var, rtol=1e-5, atol=1e-6)
