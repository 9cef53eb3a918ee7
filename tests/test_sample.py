"""Sample stage and shard reading: seeded sampling without leakage, shards traced back to the source
frames through index.csv, random access with DataLoader workers, test frames and GT, cache keys."""
from __future__ import annotations

import csv
import warnings

import cv2
import numpy as np
import pytest
import torch
from helpers import texture_frame, write_clip
from torch.utils.data import DataLoader

from pipeline.errors import SiamdepthError, SiamdepthWarning
from pipeline.io import cache, shards
from pipeline.io.manifest import dump_manifest
from pipeline.stages import sample

VIEW = (64, 32)
SIZE = (32, 16)
SEEDS = {"tr0": 1, "tr1": 2, "te0": 3}
LENGTHS = {"tr0": 30, "tr1": 10, "te0": 8}


def make_manifest(tmp_path, with_gt=True, splits=None) -> tuple:
    """Two training recordings (30 and 10 frames) and a test one (8 frames, with GT), all lossless and
    already rectified, so every stored pixel can be recomputed from ``texture_frame``."""
    splits = splits or {"tr0": "train", "tr1": "train", "te0": "test"}
    entries = []
    gt = None
    for rid, n in LENGTHS.items():
        write_clip(tmp_path / f"{rid}.mkv", n, (2 * VIEW[0], VIEW[1]), lossless=True, seed=SEEDS[rid])
        e = {"id": rid, "layout": "side-by-side", "video": f"{rid}.mkv", "rectified": True, "split": splits[rid]}
        if rid == "te0" and with_gt:
            rng = np.random.default_rng(0)
            gt = rng.integers(1, 9000, (n, VIEW[1], VIEW[0]), dtype=np.uint16)
            np.savez(tmp_path / "gt.npz", left=gt, right=gt // 2, occ_left=gt > 5000, occ_right=gt < 100)
            e["ground_truth"] = "gt.npz"
        entries.append(e)
    m = tmp_path / "m.toml"
    m.write_text(dump_manifest(entries))
    return m, gt


def source_pair(rid: str, frame: int) -> np.ndarray:
    f = texture_frame(frame, (2 * VIEW[0], VIEW[1]), seed=SEEDS[rid])
    return np.stack([cv2.resize(v, SIZE, interpolation=cv2.INTER_AREA) for v in (f[:, :VIEW[0]], f[:, VIEW[0]:])])


# ----------------------------------------------------------------------------------------------
# pure sampling


def test_plan_samples_proportional_disjoint_and_seeded():
    lengths = [300, 100]
    train, val = sample.plan_samples(lengths, pairs=200, val_pairs=20, seed=0)
    assert train.shape == (200, 2) and val.shape == (20, 2)
    tr = {tuple(x) for x in train}
    assert len(tr) == 200  # without replacement: enough frames
    assert not tr & {tuple(x) for x in val}  # val frames never in train
    for r, n in enumerate(lengths):
        assert ((train[:, 0] == r) & (train[:, 1] >= n)).sum() == 0
    # val: one contiguous block per recording, sized in proportion (15 + 5)
    for r, v in ((0, 15), (1, 5)):
        f = np.sort(val[val[:, 0] == r, 1])
        assert len(f) == v and np.all(np.diff(f) == 1)
    # training pairs in proportion to the recordings' length (hypergeometric: 150 +- ~6)
    assert 130 <= (train[:, 0] == 0).sum() <= 170
    again, _ = sample.plan_samples(lengths, 200, 20, seed=0)
    other, _ = sample.plan_samples(lengths, 200, 20, seed=1)
    np.testing.assert_array_equal(train, again)
    assert not np.array_equal(train, other)


def test_plan_samples_oversampling_is_balanced():
    train, val = sample.plan_samples([7, 5], pairs=50, val_pairs=2, seed=3)
    counts = {}
    for r, f in train:
        counts[(r, f)] = counts.get((r, f), 0) + 1
    assert len(counts) == 10 and set(counts.values()) <= {5} | {4, 6}
    assert max(counts.values()) - min(counts.values()) <= 1
    with pytest.raises(ValueError):
        sample.plan_samples([5], pairs=3, val_pairs=5, seed=0)


# ----------------------------------------------------------------------------------------------
# the stage


@pytest.fixture
def built(tmp_path, monkeypatch):
    monkeypatch.setattr(sample, "SHARD_SIZE", 16)
    m, gt = make_manifest(tmp_path)
    folder = sample.build_dataset(m, pairs=40, size=SIZE, seed=0, progress=False)
    return folder, gt, m


def test_shards_match_index_and_source_frames(built):
    folder, _, _ = built
    man = cache.read_manifest(folder)
    assert man["shards"] == ["train-0000.npy", "train-0001.npy", "train-0002.npy"]
    assert man["size"] == list(SIZE) and man["pairs"] == 40 and man["val_pairs"] == 8  # a fifth of 40 frames
    assert [r["id"] for r in man["train_recordings"]] == ["tr0", "tr1"]
    assert [r["id"] for r in man["test_recordings"]] == ["te0"] and man["test_recordings"][0]["frames"] == 8
    arrays = {n: np.load(folder / n, mmap_mode="r") for n in man["shards"] + ["val.npy"]}
    assert [arrays[n].shape[0] for n in man["shards"]] == [16, 16, 8] and arrays["val.npy"].shape[0] == 8
    assert arrays["val.npy"].shape[1:] == (2, SIZE[1], SIZE[0], 3)
    rows = list(csv.DictReader(open(folder / "index.csv")))
    assert len(rows) == 48 and {r["recording"] for r in rows} == {"tr0", "tr1"}  # never the test recording
    for r in rows:
        np.testing.assert_array_equal(arrays[r["shard"]][int(r["row"])], source_pair(r["recording"], int(r["frame"])))
    train = {(r["recording"], r["frame"]) for r in rows if r["split"] == "train"}
    val = {(r["recording"], r["frame"]) for r in rows if r["split"] == "val"}
    assert len(train) == 32 and not train & val  # 40 pairs from the 32 non-val frames: each used, 8 twice


def test_pair_dataset_random_access_and_workers(built):
    folder, _, _ = built
    ds = shards.PairDataset(folder, "train")
    val = shards.PairDataset(folder, "val")
    assert len(ds) == 40 and len(val) == 8
    rows = [r for r in csv.DictReader(open(folder / "index.csv")) if r["split"] == "train"]
    for i in (0, 15, 16, 39, -1):
        left, right = ds[i]
        r = rows[i]
        exp = source_pair(r["recording"], int(r["frame"]))
        assert left.dtype == torch.uint8 and left.shape == (3, SIZE[1], SIZE[0])
        assert torch.equal(left, torch.from_numpy(exp[0]).permute(2, 0, 1))
        assert torch.equal(right, torch.from_numpy(exp[1]).permute(2, 0, 1))
    with pytest.raises(IndexError):
        ds[40]
    with pytest.raises(ValueError, match="split"):
        shards.PairDataset(folder, "test")
    direct = torch.stack([ds[i][0] for i in range(len(ds))])
    loaded = torch.cat([b[0] for b in DataLoader(ds, batch_size=7, num_workers=2)])
    assert torch.equal(direct, loaded)


def test_load_test_frames_and_gt(built):
    folder, gt, _ = built
    left, right = shards.load_test_frames(folder)
    assert left.shape == (8, 3, SIZE[1], SIZE[0]) and left.dtype == torch.uint8
    for i in range(8):
        exp = source_pair("te0", i)
        assert torch.equal(left[i], torch.from_numpy(exp[0]).permute(2, 0, 1))
        assert torch.equal(right[i], torch.from_numpy(exp[1]).permute(2, 0, 1))
    l2, _ = shards.load_test_frames(folder, max_frames=3, stride=2)
    assert torch.equal(l2, left[[0, 2, 4]])
    g = shards.load_test_gt(folder, max_frames=3, stride=2)
    src = gt[[0, 2, 4]][:, 1::2, 1::2]  # 2x nearest on pixel centres: source 2x+1 (ties round up)
    np.testing.assert_allclose(g.disp_left.numpy(), src / 256.0 * 0.5, rtol=1e-6)
    np.testing.assert_allclose(g.disp_right.numpy(), (src // 2) / 256.0 * 0.5, rtol=1e-6)
    assert torch.equal(g.occ_left, torch.from_numpy(src > 5000))
    rec = shards.test_recordings(folder)[0]
    assert rec["rectification"]["image_size"] == list(SIZE)


def test_dataset_cache_reuse_and_new_keys(built, monkeypatch):
    folder, _, m = built
    monkeypatch.setattr(sample, "SHARD_SIZE", 16)
    logs = []
    assert sample.build_dataset(m, pairs=40, size=SIZE, seed=0, progress=False, log=logs.append) == folder
    assert logs[-1].startswith("dataset: reused") and all("reused" in x for x in logs)
    keys = {folder.name}
    for kw in ({"seed": 1}, {"pairs": 41}, {"size": (16, 8)}, {"val_pairs": 3}):
        args = {"pairs": 40, "size": SIZE, "seed": 0, **kw}
        keys.add(sample.build_dataset(m, progress=False, **args).name)
    assert len(keys) == 5
    # a different seed gives different training pairs
    a = np.load(folder / "train-0000.npy")
    seed1 = sample.build_dataset(m, pairs=40, size=SIZE, seed=1, progress=False)
    assert not np.array_equal(a, np.load(seed1 / "train-0000.npy"))
    # the latest dataset is the one the last call returned, reused or not
    assert shards.latest_dataset(cache.Cache.resolve()) == seed1
    assert sample.build_dataset(m, pairs=40, size=SIZE, seed=0, progress=False) == folder
    assert shards.latest_dataset(cache.Cache.resolve()) == folder


def test_no_gt_and_bad_settings(tmp_path):
    m, _ = make_manifest(tmp_path, with_gt=False)
    folder = sample.build_dataset(m, pairs=10, size=SIZE, seed=0, val_pairs=0, progress=False)
    assert shards.load_test_gt(folder) is None and len(shards.PairDataset(folder, "val")) == 0
    with pytest.raises(SiamdepthError, match="val-pairs") as e:
        sample.build_dataset(m, pairs=10, size=SIZE, seed=0, val_pairs=40, progress=False)
    assert str(m) in str(e.value)
    only_test = tmp_path / "t"
    only_test.mkdir()
    train_only = tmp_path / "tr"
    train_only.mkdir()
    mtr, _ = make_manifest(train_only, with_gt=False, splits={"tr0": "train", "tr1": "train", "te0": "train"})
    d = sample.build_dataset(mtr, pairs=10, size=SIZE, seed=0, progress=False)
    left, right = shards.load_test_frames(d)
    assert left.shape == right.shape == (0, 3, SIZE[1], SIZE[0]) and shards.load_test_gt(d) is None
    mt, _ = make_manifest(only_test, with_gt=False, splits={"tr0": "test", "tr1": "test", "te0": "test"})
    with pytest.raises(SiamdepthError, match="train") as e:
        sample.build_dataset(mt, pairs=10, size=SIZE, progress=False)
    assert str(mt) in str(e.value)
    with pytest.raises(SiamdepthError, match="dataset"):
        shards.PairDataset(tmp_path)


def test_validation_recordings_give_the_val_pairs_and_are_never_trained_on(tmp_path):
    m, _ = make_manifest(tmp_path, splits={"tr0": "train", "tr1": "val", "te0": "test"})
    folder = sample.build_dataset(m, pairs=40, size=SIZE, seed=0, progress=False)
    man = cache.read_manifest(folder)
    assert man["val_source"] == "recordings" and [r["id"] for r in man["val_recordings"]] == ["tr1"]
    assert [r["id"] for r in man["train_recordings"]] == ["tr0"] and man["val_pairs"] == 10  # all of tr1
    rows = list(csv.DictReader(open(folder / "index.csv")))
    assert {r["recording"] for r in rows if r["split"] == "train"} == {"tr0"}
    assert len({r["frame"] for r in rows if r["split"] == "train"}) == 30  # nothing of tr0 held out
    val = np.load(folder / "val.npy")
    vrows = [r for r in rows if r["split"] == "val"]
    assert [(r["recording"], int(r["frame"])) for r in vrows] == [("tr1", f) for f in range(10)]
    for r in vrows:
        np.testing.assert_array_equal(val[int(r["row"])], source_pair("tr1", int(r["frame"])))
    # fewer: evenly spaced over the recording; more than it has: one clear error
    few = sample.build_dataset(m, pairs=40, size=SIZE, seed=0, val_pairs=4, progress=False)
    frames = [int(r["frame"]) for r in csv.DictReader(open(few / "index.csv")) if r["split"] == "val"]
    assert frames == [1, 3, 6, 8]
    with pytest.raises(SiamdepthError, match="exceeds the 10 frames of the validation recordings"):
        sample.build_dataset(m, pairs=40, size=SIZE, seed=0, val_pairs=11, progress=False)


def test_plan_val_recordings_spreads_over_all_of_them():
    plan = sample.plan_val_recordings([6, 2], 4)
    assert plan.tolist() == [[0, 1], [0, 3], [0, 5], [1, 1]]  # flat frames 1, 3, 5, 7 of 8
    assert sample.plan_val_recordings([3], 3).tolist() == [[0, 0], [0, 1], [0, 2]]
    assert sample.plan_val_recordings([3], 0).shape == (0, 2)
    with pytest.raises(ValueError):
        sample.plan_val_recordings([3], 4)


def test_small_data_warns_with_the_figures(tmp_path):
    """Too many pairs for the training frames, and validation pairs capped below the default: one warning
    each, with the figures; sensible settings warn about nothing."""
    m, _ = make_manifest(tmp_path)  # 30 + 10 training frames
    with pytest.warns(SiamdepthWarning) as got:
        sample.build_dataset(m, pairs=1000, size=SIZE, seed=0, progress=False)
    msgs = [str(w.message) for w in got]
    assert len(msgs) == 2 and all(x.startswith(f"{m}: ") for x in msgs)
    capped = [x for x in msgs if "validation pairs" in x][0]
    assert "8 validation pairs, not the default 64" in capped and "fifth of the 40 training frames" in capped
    repeated = [x for x in msgs if "repeat" in x][0]  # 40 frames less 8 held out; (1000 + 8) pairs of 32x16
    assert "1000 pairs from 32 usable training frames repeat each frame about 31 times (3 MB" in repeated
    assert "adapt a network trained on more" in repeated and "--pairs" in repeated
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sample.build_dataset(m, pairs=720, size=SIZE, seed=0, val_pairs=4, progress=False)  # 20 x 36 frames
    with pytest.warns(SiamdepthWarning, match="repeat each frame about 20 times"):
        sample.build_dataset(m, pairs=721, size=SIZE, seed=0, val_pairs=4, progress=False)


def test_validation_recordings_too_short_for_the_default_warn(tmp_path):
    m, _ = make_manifest(tmp_path, splits={"tr0": "train", "tr1": "val", "te0": "test"})
    with pytest.warns(SiamdepthWarning, match="10 validation pairs, not the default 64 .*: the validation "
                                              "recordings hold 10 frames"):
        folder = sample.build_dataset(m, pairs=100, size=SIZE, seed=0, progress=False)
    assert len(shards.PairDataset(folder, "val")) == 10
