"""``siamdepth dataset``: last line is the folder, cache hits, faults (kill -9 mid-run, two runs at once)
and bad input (one error line naming the file, exit != 0, no cache entry)."""
from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import demo_calibration, spawn_cli, write_clip

from pipeline.cli import cli
from pipeline.io import calib
from pipeline.io.manifest import dump_manifest

VIEW = (64, 32)
ARGS = ["--pairs", "40", "--size", "32x16", "--seed", "0"]


def make_manifest(tmp: Path) -> Path:
    """Two calibrated training recordings (30 + 10 frames) and a rectified test one (8 frames)."""
    calib.write_calibration_yaml(tmp / "c.yaml", demo_calibration(VIEW))
    entries = []
    for rid, n, split in (("tr0", 30, "train"), ("tr1", 10, "train"), ("te0", 8, "test")):
        write_clip(tmp / f"{rid}.mkv", n, (2 * VIEW[0], VIEW[1]), lossless=True, seed=len(entries))
        e = {"id": rid, "layout": "side-by-side", "video": f"{rid}.mkv", "split": split}
        e.update({"rectified": True} if split == "test" else {"calibration": "c.yaml"})
        entries.append(e)
    m = tmp / "m.toml"
    m.write_text(dump_manifest(entries))
    return m


def done(root: Path, stage: str) -> list[Path]:
    d = root / stage
    return sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith(".")) if d.exists() else []


def tmp_dirs(root: Path) -> list[Path]:
    return [p for st in ("ingest", "dataset") if (root / st).exists() for p in (root / st).iterdir()
            if p.is_dir() and p.name.startswith(".")]


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file of every done stage folder, manifests without their timestamps and absolute paths."""
    out = {}
    for st in ("ingest", "dataset"):
        for d in done(root, st):
            for f in sorted(d.iterdir()):
                data = f.read_bytes()
                if f.name == "manifest.json":
                    m = json.loads(data)
                    m.pop("created", None)
                    m.pop("manifest_path", None)
                    for r in m.get("train_recordings", []) + m.get("test_recordings", []):
                        r.pop("ingest_dir")
                    data = json.dumps(m, sort_keys=True).encode()
                out[f"{st}/{d.name}/{f.name}"] = data
    return out


def spawn(cache_dir: Path, manifest: Path, delay: float = 0.0):
    """``siamdepth dataset`` in a subprocess, ``delay`` seconds per frame ingested and per pair sampled."""
    return spawn_cli("--cache-dir", str(cache_dir), "dataset", "--manifest", str(manifest), *ARGS, delay=delay)


def wait_for(pred, timeout=30.0):
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise TimeoutError
        time.sleep(0.02)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run in its own cache."""
    tmp = tmp_path_factory.mktemp("ref")
    m = make_manifest(tmp)
    p = spawn(tmp / "cache", m)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    return m, tmp / "cache", snapshot(tmp / "cache"), out.strip().splitlines()[-1]


@pytest.mark.slow
def test_dataset_prints_folder_last_and_reuses(reference, runner, tmp_path):
    m, ref_cache, ref_files, ref_last = reference
    assert Path(ref_last).is_dir() and Path(ref_last).parent.parent == ref_cache
    assert len([k for k in ref_files if k.startswith("dataset/")]) == 4  # train-0000, val, index, manifest
    t0 = time.perf_counter()
    r = runner.invoke(cli, ["--cache-dir", str(ref_cache), "dataset", "--manifest", str(m), *ARGS])
    assert r.exit_code == 0, r.output
    assert time.perf_counter() - t0 < 5
    lines = r.stdout.strip().splitlines()
    assert lines[-1] == ref_last and "dataset: reused" in lines[-2]
    assert all("reused" in ln for ln in lines[:-1])


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["ingest", "dataset"])
def test_kill_9_mid_run_then_rerun_is_identical(reference, tmp_path, run_cli, stage):
    m, _, ref_files, _ = reference
    cache_dir = tmp_path / "cache"
    p = spawn(cache_dir, m, delay=0.03)
    try:
        wait_for(lambda: any(d.name.startswith(".") and d.is_dir()
                             for d in (cache_dir / stage).glob(".*.tmp-*")) if (cache_dir / stage).exists()
                 else False)
        time.sleep(0.15)  # well inside the stage's writing
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert p.returncode == -signal.SIGKILL
    assert not done(cache_dir, "dataset") and tmp_dirs(cache_dir)  # killed mid-write: nothing looks done
    r = run_cli("--cache-dir", str(cache_dir), "dataset", "--manifest", str(m), *ARGS)
    assert r.exit_code == 0, r.output
    assert snapshot(cache_dir) == ref_files
    assert not tmp_dirs(cache_dir)  # the killed run's temporary folder was cleared by the rerun


@pytest.mark.slow
def test_two_concurrent_runs_give_one_identical_result(reference, tmp_path):
    m, _, ref_files, _ = reference
    cache_dir = tmp_path / "cache"
    procs = [spawn(cache_dir, m, delay=0.005) for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-500:] for o in outs]
    assert len({o[0].strip().splitlines()[-1] for o in outs}) == 1
    assert len(done(cache_dir, "dataset")) == 1 and len(done(cache_dir, "ingest")) == 3
    assert snapshot(cache_dir) == ref_files and not tmp_dirs(cache_dir)


# ----------------------------------------------------------------------------------------------
# bad input


def _bad(tmp: Path, case: str) -> tuple[Path, Path]:
    calib.write_calibration_yaml(tmp / "c.yaml", demo_calibration(VIEW))
    e = {"id": "x", "layout": "side-by-side", "video": "v.mkv", "calibration": "c.yaml"}
    named = tmp / "v.mkv"
    if case == "missing-file":
        pass
    elif case == "empty-file":
        named.write_bytes(b"")
    elif case == "not-a-video":
        named.write_text("hello\n" * 100)
    elif case == "odd-width":
        write_clip(named, 4, (2 * VIEW[0] + 1, VIEW[1]), lossless=True)
    elif case == "separate-lengths":
        write_clip(named, 10, VIEW, layout="single", lossless=True)
        write_clip(tmp / "r.mkv", 15, VIEW, layout="single", lossless=True)
        e.update(layout="separate", right="r.mkv")
    elif case == "calib-nan":
        write_clip(named, 6, (2 * VIEW[0], VIEW[1]), lossless=True)
        c = demo_calibration(VIEW)
        T = c.T.copy()
        T[1] = np.nan
        calib.write_calibration_yaml(tmp / "c.yaml", calib.StereoCalibration(c.K1, c.D1, c.K2, c.D2, c.R, T, VIEW))
        named = tmp / "c.yaml"
    elif case == "calib-missing-key":
        write_clip(named, 6, (2 * VIEW[0], VIEW[1]), lossless=True)
        fs = cv2.FileStorage(str(tmp / "c.yaml"), cv2.FILE_STORAGE_WRITE)
        fs.write("M1", np.eye(3))
        fs.release()
        named = tmp / "c.yaml"
    elif case == "unknown-layout":
        write_clip(named, 6, (2 * VIEW[0], VIEW[1]), lossless=True)
        e["layout"] = "diagonal"
    m = tmp / "m.toml"
    m.write_text(dump_manifest([e]))
    return m, (m if case == "unknown-layout" else named)


@pytest.mark.parametrize("case", ["missing-file", "empty-file", "not-a-video", "odd-width", "separate-lengths",
                                  "calib-nan", "calib-missing-key", "unknown-layout"])
def test_bad_input_one_line_exit_1_no_entry(tmp_path, run_cli, isolated_cache, case):
    m, named = _bad(tmp_path, case)
    r = run_cli("dataset", "--manifest", str(m), *ARGS)
    lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
    assert r.exit_code == 1
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(named) in lines[0], r.output
    assert not done(isolated_cache, "ingest") and not done(isolated_cache, "dataset")
    assert not tmp_dirs(isolated_cache)


def test_default_manifest_with_missing_videos_says_make_synth(tmp_path, run_cli, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = run_cli("dataset", *ARGS)
    assert r.exit_code == 1 and "make synth" in r.output and "data_manifests/synthetic.toml" in r.output
    (tmp_path / "data_manifests").mkdir()
    (tmp_path / "data_manifests" / "synthetic.toml").write_text(dump_manifest([
        {"id": "s0", "layout": "side-by-side", "video": "../data/synthetic/s0/stereo.mp4", "rectified": True}]))
    r = run_cli("dataset", *ARGS)
    lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
    assert r.exit_code == 1 and len(lines) == 1 and "make synth" in lines[0] and "stereo.mp4" in lines[0]
    assert "no such file (key 'video' of recording 's0')" in lines[0]  # the recording named too


@pytest.mark.slow
def test_bench_ingest_writes_the_figures(runner, tmp_path):
    out = tmp_path / "bench.json"
    r = runner.invoke(cli, ["bench", "ingest", "--frames", "8", "--clip-size", "128x64", "--size", "32x16",
                            "--json", str(out)])
    assert r.exit_code == 0, r.output
    fig = json.loads(out.read_text())
    assert {"decode_fps", "ingest_fps", "ratio", "peak_rss_mb_short", "peak_rss_mb_long"} <= set(fig)
    assert fig["decode_fps"] > 0 and fig["ingest_fps"] > 0
    assert fig["ratio"] == pytest.approx(fig["ingest_fps"] / fig["decode_fps"])
    assert 10 < fig["peak_rss_mb_short"] < 4000 and 10 < fig["peak_rss_mb_long"] < 4000
    assert "ratio ingest / decode" in r.stdout and "peak RSS" in r.stdout


def test_dataset_default_pairs_and_small_data_warning(tmp_path, run_cli):
    r = run_cli("dataset", "--help")
    assert r.exit_code == 0 and "[default: 4000;" in " ".join(r.output.split())
    m = make_manifest(tmp_path)  # 40 training frames
    r = run_cli("dataset", "--manifest", str(m), "--pairs", "2000", "--size", "32x16", "--val-pairs", "8")
    assert r.exit_code == 0, r.output
    warned = [ln for ln in r.stderr.splitlines() if ln.startswith("warning: ")]
    assert warned == [f"warning: {m}: 2000 pairs from 32 usable training frames repeat each frame about 62 times "
                      "(6 MB of shards); for this little footage, adapt a network trained on more to it rather "
                      "than train on it (or lower --pairs)"]
    assert Path(r.stdout.strip().splitlines()[-1]).is_dir()
