"""Builders of test data shared by several test files (tests import from here, never from each other).

- ``shifted_pair`` / ``make_pair_dataset`` / ``tiny_config``: a done dataset folder of pairs whose right view is the
  left shifted by a known integer disparity (I_l(x) = T(x), I_r(x) = T(x + d), so I_l(x) = I_r(x - d)), and a tiny
  training config for it;
- ``two_plane_scene``: a rectified pair of two fronto-parallel planes with exact disparities and occlusions;
- the benchmarks' clips and calibration (``pipeline.bench.clips``), re-exported.
"""
from __future__ import annotations

import json
import math

import cv2
import numpy as np

from pipeline.bench.clips import camera_frames, demo_calibration, texture_frame, write_clip  # noqa: F401
from pipeline.config import TrainConfig

W, H = 64, 32  # the tiny dataset's pair size

# ----------------------------------------------------------------------------------------------
# the tiny dataset of shifted pairs


def shifted_pair(rng: np.random.Generator, d: int, w: int = W, h: int = H) -> np.ndarray:
    """(2, h, w, 3) uint8: a smooth random colour texture T, left = T[:, :w], right = T[:, d:d + w]."""
    noise = rng.random((h, w + d + 16, 3)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 1.5)
    tex = (tex - tex.min()) / (tex.max() - tex.min() + 1e-6)
    tex = (tex * 255).round().astype(np.uint8)
    return np.stack([tex[:, :w], tex[:, d:d + w]])


def make_pair_dataset(root, n_train: int = 48, n_val: int = 8, n_test: int = 8, seed: int = 0,
                      shard_size: int = 32):
    """A done dataset folder (plus the test recording's ingest folder) under ``root``."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    ingest_dir = root / "ingest-test"
    ingest_dir.mkdir()
    test = np.stack([shifted_pair(rng, 3) for _ in range(n_test)])
    np.save(ingest_dir / "frames.npy", test)
    (ingest_dir / "rectification.json").write_text(json.dumps({"focal_px": 100.0, "baseline_mm": 5.0,
                                                               "cx": W / 2, "cy": H / 2}))
    (ingest_dir / "manifest.json").write_text(json.dumps({"stage": "ingest", "frames": n_test,
                                                          "has_gt": False}))
    ds = root / "dataset"
    ds.mkdir()
    pairs = np.stack([shifted_pair(rng, int(d)) for d in rng.integers(1, 6, n_train)])
    shards = []
    for i in range(math.ceil(n_train / shard_size)):
        name = f"train-{i:04d}.npy"
        np.save(ds / name, pairs[i * shard_size:(i + 1) * shard_size])
        shards.append(name)
    np.save(ds / "val.npy", np.stack([shifted_pair(rng, int(d)) for d in rng.integers(1, 6, n_val)]))
    entry = {"id": "test00", "ingest_dir": str(ingest_dir), "ingest_key": "ingest-test", "frames": n_test,
             "frame_start": 0, "has_gt": False}
    (ds / "manifest.json").write_text(json.dumps({
        "stage": "dataset", "key": f"tinyds{seed}", "size": [W, H], "pairs": n_train, "shards": shards,
        "val_shard": "val.npy", "val_pairs": n_val, "train_recordings": [], "test_recordings": [entry]}))
    return ds


def tiny_config(**kw) -> TrainConfig:
    from models.stereo import StereoNetConfig
    from pipeline.config import EvalConfig, OptimConfig

    base = dict(name="tiny", model=StereoNetConfig("siamese", 0.125, 0.3), optim=OptimConfig(lr=1e-3, lr_step=1),
                eval=EvalConfig(val_max_pairs=8, test_max_frames=8, test_stride=1, batch_size=8),
                epochs=3, batch_size=8, size=(W, H), steps_per_epoch=4, seed=0)
    base.update(kw)
    return TrainConfig(**base).validate()


# ----------------------------------------------------------------------------------------------
# a two-plane scene


def texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = (rng.random((h, w, 3)) * 255).astype(np.uint8)
    return cv2.GaussianBlur(t, (3, 3), 0)


def two_plane_scene(w: int = 96, h: int = 48, d_bg: int = 4, d_fg: int = 9, fg: tuple[int, int] = (40, 64),
                    seed: int = 0):
    """A rectified pair of a background plane (disparity ``d_bg``) and a nearer vertical band (columns
    ``fg`` of the LEFT view, disparity ``d_fg``), with exact occlusions.

    Returns ``left, right`` uint8 (h, w, 3) and ``gt_left, gt_right`` float32 px (NaN where the match is out of
    view), ``occ_left, occ_right`` bool (seen in one view only)."""
    a, b = fg
    pad = 2 * d_fg + 2
    bg_tex, fg_tex = texture(h, w + pad, seed), texture(h, w + pad, seed + 1)
    x = np.arange(w)
    in_fg_l = (x >= a) & (x < b)
    left = np.where(in_fg_l[None, :, None], fg_tex[:, x], bg_tex[:, x])
    # right pixel x' sees the foreground point u = x' + d_fg if u is in the band, else the background u = x' + d_bg
    u_fg = x + d_fg
    in_fg_r = (u_fg >= a) & (u_fg < b)
    right = np.where(in_fg_r[None, :, None], fg_tex[:, u_fg], bg_tex[:, x + d_bg])
    gt_l = np.where(in_fg_l, d_fg, d_bg).astype(np.float32)
    gt_l = np.where(x - gt_l >= 0, gt_l, np.nan)
    gt_r = np.where(in_fg_r, d_fg, d_bg).astype(np.float32)
    gt_r = np.where(x + gt_r <= w - 1, gt_r, np.nan)
    u_bg_l = x - d_bg + d_fg  # left background pixel x lands on right x - d_bg: hidden if the band covers it
    occ_l = ~in_fg_l & (u_bg_l >= a) & (u_bg_l < b)
    occ_r = ~in_fg_r & (x + d_bg >= a) & (x + d_bg < b)
    tile = lambda v: np.repeat(v[None], h, 0)  # noqa: E731
    return (np.ascontiguousarray(left), np.ascontiguousarray(right), tile(gt_l), tile(gt_r),
            tile(occ_l), tile(occ_r))


# ----------------------------------------------------------------------------------------------
# the CLI in a subprocess, slowed down so that a test can kill it in the middle of a stage

_SLOW_CLI = """
import sys, time
from pipeline.stages import ingest

delay, append = float(sys.argv[1]), ingest.NpyStreamWriter.append


def slow_append(self, rows):  # ingest appends one frame at a time, sample a chunk of pairs
    append(self, rows)
    time.sleep(delay * (1 if rows.shape == self.row_shape else len(rows)))


ingest.NpyStreamWriter.append = slow_append
from pipeline.cli import main
main(sys.argv[2:])
"""


def spawn_cli(*args: str, delay: float = 0.0):
    """``siamdepth ARGS`` in a new Python process (``python -c``, from the repository root, ``$SIAMDEPTH_CACHE``
    unset), where every row a stage streams into a ``.npy`` file (an ingested frame, a sampled pair) is followed
    by ``delay`` seconds of sleep (a monkeypatch in the child). Returns the ``Popen``, stdout and stderr piped
    as text."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(repo)}
    env.pop("SIAMDEPTH_CACHE", None)
    return subprocess.Popen([sys.executable, "-c", _SLOW_CLI, str(delay), *args], cwd=repo, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
