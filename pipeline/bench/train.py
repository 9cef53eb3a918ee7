"""``siamdepth bench train``: does the data pipeline starve the model?

Measured in one run, for the ``cpu-default`` model and for width 1.0 (same arch, batch and size):

* ``model_only_pairs_per_s``: forward + loss + backward + Adam step on random tensors already on the
  device (the training step with no data loading and no augmentation);
* ``loop_pairs_per_s``: the real training loop (``train_loop.train_one_epoch``: DataLoader over a shard
  dataset with the config's workers, uint8 transfer, augmentation on the device, the same loss and
  optimiser);
* ``ratio`` = loop / model-only (target >= 0.9).

Both are timed in alternating trials after a warm-up and the best trial of each is kept, so that a
burst of load from another process on a shared machine does not decide the ratio. The dataset is the
latest ``siamdepth dataset`` folder (its ``latest`` pointer) when of the right size, else a temporary one of random
textures.
"""
from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from models.losses import stereo_loss
from pipeline.config import TrainConfig, load_config
from pipeline.distributed import DistInfo, wrap_model
from pipeline.io import cache, shards
from pipeline.precision import pick_device
from pipeline.stages import train, train_loop


def make_temp_dataset(folder: Path, pairs: int, size: tuple[int, int], seed: int = 0) -> Path:
    """A minimal dataset folder in the dataset stage's format (random pairs; content is irrelevant here)."""
    w, h = size
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    np.save(folder / "train-0000.npy", rng.integers(0, 256, (pairs, 2, h, w, 3), dtype=np.uint8))
    np.save(folder / "val.npy", rng.integers(0, 256, (4, 2, h, w, 3), dtype=np.uint8))
    (folder / "manifest.json").write_text(json.dumps({
        "stage": "dataset", "key": f"bench-{pairs}-{w}x{h}", "size": [w, h], "pairs": pairs,
        "shards": ["train-0000.npy"], "val_shard": "val.npy", "val_pairs": 4, "train_recordings": [],
        "test_recordings": []}))
    return folder


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _amp(cfg: TrainConfig, device: torch.device) -> bool:
    """bf16 autocast as ``train`` resolves the config's precision on this device."""
    return train.resolved_precision(cfg, device) == "bf16"


def _setup(cfg: TrainConfig, device: torch.device):
    torch.manual_seed(cfg.seed)
    model = wrap_model(train.build_model(cfg), device, DistInfo(), sync_bn=cfg.sync_bn,
                       channels_last=_amp(cfg, device))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr)
    return model, opt


def model_only(cfg: TrainConfig, device: torch.device, steps: int, model, opt) -> float:
    """Pairs/s of forward + loss + backward + Adam on random device tensors."""

    w, h = cfg.size
    b = cfg.batch_size
    amp = _amp(cfg, device)
    fmt = torch.channels_last if device.type == "cuda" or amp else torch.contiguous_format
    left = torch.rand(b, 3, h, w, device=device).contiguous(memory_format=fmt)
    right = torch.rand(b, 3, h, w, device=device).contiguous(memory_format=fmt)
    loss_cfg = cfg.loss
    model.train()
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            out = model(left, right)
        out = type(out)(out.disp_left.float(), None if out.disp_right is None else out.disp_right.float())
        loss = stereo_loss(left, right, out, loss_cfg, cfg.model.arch).total
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        float(loss.detach())  # the loop reads the loss every step too
    _sync(device)
    return b * steps / (time.perf_counter() - t0)


def loop(cfg: TrainConfig, device: torch.device, steps: int, model, opt, loader, sampler, epoch: int) -> float:
    """Pairs/s of the real training loop (``train_loop.train_one_epoch``) for ``steps`` steps."""
    sampler.set_epoch(epoch)
    st = train_loop.StepSettings(cfg.loss, cfg.model.arch, cfg.augment, cfg.seed, amp=_amp(cfg, device), max_steps=steps)
    stats = train_loop.train_one_epoch(model, loader, opt, device, st, epoch=epoch, progress=False)
    return stats.pairs_per_s


def bench_one(label: str, cfg: TrainConfig, dataset_dir: Path, device: torch.device, steps: int,
              trials: int) -> dict:

    model, opt = _setup(cfg, device)
    loader, sampler = train_loop.make_loader(shards.PairDataset(dataset_dir, "train"), cfg, DistInfo(), device)
    # warm-up: allocator, kernels, DataLoader workers (persistent)
    model_only(cfg, device, 1, model, opt)
    loop(cfg, device, 2, model, opt, loader, sampler, epoch=0)
    mo, lp = [], []
    for t in range(trials):
        mo.append(model_only(cfg, device, steps, model, opt))
        lp.append(loop(cfg, device, steps, model, opt, loader, sampler, epoch=t + 1))
    best_mo, best_lp = max(mo), max(lp)
    return {"model": label, "arch": cfg.model.arch, "width": cfg.model.width, "batch_size": cfg.batch_size,
            "size": list(cfg.size), "num_workers": cfg.num_workers, "device": str(device),
            "precision": "bf16" if _amp(cfg, device) else "fp32",
            "threads": torch.get_num_threads(), "steps": steps, "trials": trials,
            "model_only_pairs_per_s": best_mo, "loop_pairs_per_s": best_lp, "ratio": best_lp / best_mo,
            "model_only_trials": mo, "loop_trials": lp}


def main(config: str = "cpu-default", dataset_dir: Path | None = None, steps: int = 10, wide_steps: int = 3,
         trials: int = 2, json_path: Path | None = None, store: cache.Cache | None = None) -> list[dict]:
    cfg = load_config(config)
    device = pick_device()
    wide = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, width=1.0))
    runs = [(f"{cfg.name} (width {cfg.model.width})", cfg, steps), ("width 1.0", wide, wide_steps)]
    results = []
    with tempfile.TemporaryDirectory(prefix="siamdepth-bench-") as tmp:
        ds = dataset_dir
        if ds is None:
            latest = train.latest_dataset(store or cache.Cache.resolve())
            if latest is not None and tuple(json.loads((latest / "manifest.json").read_text())["size"]) == cfg.size:
                ds = latest
        if ds is None:
            ds = make_temp_dataset(Path(tmp) / "dataset", pairs=max(cfg.batch_size * (steps + 2) * 2, 64),
                                   size=cfg.size)
        print(f"bench train: device {device}, {torch.get_num_threads()} threads, dataset {ds}")
        for label, c, n in runs:
            r = bench_one(label, c, Path(ds), device, n, trials)
            results.append(r)
            print(f"{label:>28}: model-only {r['model_only_pairs_per_s']:8.2f} pairs/s   "
                  f"loop {r['loop_pairs_per_s']:8.2f} pairs/s   ratio {r['ratio']:.3f}"
                  f"{'' if r['ratio'] >= 0.9 else '  (< 0.9 target)'}")
    if json_path is not None:
        Path(json_path).write_text(json.dumps(results, indent=2))
    return results
