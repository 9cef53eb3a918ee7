"""Tests of the bulk engines (pipeline/engine.py): the Ray engine on a local cluster (``num_cpus=2``, started once
for the module) against the local engine, on three tiny recordings (views 128x64, one of them a corrupt file) and a
width-0.125 network."""
from __future__ import annotations

import csv
import json
import logging
import os
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
import torch
from helpers import write_clip

from models.stereo import StereoNetConfig
from pipeline import bulk, engine
from pipeline.bench.infer import make_checkpoint
from pipeline.checkpoint import load_model
from pipeline.io import cache
from pipeline.stages import infer

VIEW = (128, 64)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("engine-data")
    write_clip(root / "a.mkv", 10, (2 * VIEW[0], VIEW[1]), lossless=True)
    write_clip(root / "b.mkv", 7, (2 * VIEW[0], VIEW[1]), lossless=True, seed=1)
    (root / "bad.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    videos = {"good1": root / "a.mkv", "broken": root / "bad.mp4", "good2": root / "b.mkv"}
    write_manifest(root / "m.toml", videos)
    ckpt = make_checkpoint(root / "tiny.pt", asdict(StereoNetConfig(width=0.125)), (64, 32))
    return {"root": root, "manifest": root / "m.toml", "ckpt": ckpt, "videos": videos}


def write_manifest(path: Path, videos: dict[str, Path]) -> Path:
    path.write_text("".join(f'[[recording]]\nid = "{i}"\nlayout = "side-by-side"\nvideo = "{v}"\nrectified = true\n'
                            'split = "test"\n\n' for i, v in videos.items()))
    return path


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    yield ray
    ray.shutdown()


def infer_args(data, out: Path, *extra: str) -> list[str]:
    return ["infer", "--manifest", str(data["manifest"]), "--checkpoint", str(data["ckpt"]), "--out", str(out),
            "--precision", "fp32", *extra]


def table(output: str) -> dict[str, str]:
    lines = output.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("recording "))
    end = next(i for i, ln in enumerate(lines) if ln.startswith("done ") and i > start)
    return {ln.split()[0]: ln.split()[1] for ln in lines[start + 1:end]}


def one_error_line(output: str) -> str:
    lines = [ln for ln in output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), output
    return lines[0]


def same_outputs(a: Path, b: Path) -> None:
    """Two infer output folders hold the same bytes (summary.json and report.html: the same but for their timings
    and time of creation)."""
    import json

    files = sorted(p.name for p in a.iterdir())
    assert files == sorted(p.name for p in b.iterdir())
    for name in files:
        if name == "summary.json":
            sa, sb = (json.loads((d / name).read_text()) for d in (a, b))
            for k in ("seconds", "frames_per_s", "created"):
                sa.pop(k), sb.pop(k)
            assert sa == sb
        elif name == "report.html":  # the same page but for the summary's timings and time of creation
            import re

            pa, pb = (re.sub(r"<tr><th>(frames/s|made)</th><td>[^<]*</td></tr>", "", (d / name).read_text())
                      for d in (a, b))
            assert pa == pb
        elif name != "manifest.json":  # its "created" time
            assert (a / name).read_bytes() == (b / name).read_bytes(), name


@pytest.mark.slow
def test_ray_engine_writes_what_the_local_engine_writes(data, tmp_path, run_cli, ray_cluster):
    local = run_cli(*infer_args(data, tmp_path / "local"))
    r = run_cli("--cache-dir", str(tmp_path / "ray-cache"), *infer_args(data, tmp_path / "ray", "--engine", "ray"))
    for res in (local, r):  # the same table and exit code: 2 done, 1 failed
        assert res.exit_code == 1, res.output
        assert table(res.stdout) == {"good1": "done", "broken": "failed", "good2": "done"}, res.output
        assert "done 2, reused 0, failed 1 (of 3)" in res.output and "bad.mp4: not a readable video" in res.output
        assert res.output.rstrip().splitlines()[-1].startswith("error: ") and "1 of 3 recordings failed" in res.output
    for rec in ("good1", "good2"):
        same_outputs(tmp_path / "local" / rec, tmp_path / "ray" / rec)
    assert not (tmp_path / "ray" / "broken").exists()
    assert not list((tmp_path / "ray-cache").glob(f"{engine.MARKER_PREFIX}*"))  # the marker goes with the run
    again = run_cli("--cache-dir", str(tmp_path / "ray-cache"), *infer_args(data, tmp_path / "ray", "--engine", "ray"))
    assert again.exit_code == 1 and table(again.stdout) == {"good1": "reused", "broken": "failed", "good2": "reused"}


def _dying_once(lm, out_root: Path, flags: Path, store: cache.Cache):
    """An infer ``run_one`` whose worker process dies once per recording, after the stream wrote its files into
    the entry's temporary folder and before the summary (the retry runs in a fresh worker)."""

    def run_one(rec):
        from pipeline.io import infer_outputs

        flag = flags / rec.id
        if not flag.exists():
            flag.touch()
            infer_outputs.write_summary = lambda *a, **k: os._exit(1)
        r = infer.infer_recording(rec, lm, infer.InferOptions(precision="fp32", progress=False), out=out_root / rec.id,
                                  store=store)
        return bulk.BulkRow(rec.id, r.status, r.out, r.summary["frames"], r.summary["table2"]["mean_ssim"])

    return run_one


@pytest.mark.slow
def test_a_worker_killed_mid_recording_is_retried_and_leaves_no_partial_output(data, tmp_path, run_cli,
                                                                                ray_cluster, isolated_cache):
    ray_cluster.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    from pipeline.io.manifest import load_manifest

    recs = [r for r in load_manifest(data["manifest"]) if r.id != "broken"]
    (tmp_path / "flags").mkdir()
    lm = load_model(data["ckpt"], torch.device("cpu"))
    store = cache.Cache.resolve()
    rows = engine.RayEngine(max_retries=2).run(recs, _dying_once(lm, tmp_path / "ray", tmp_path / "flags", store),
                                               log=lambda m: None, store=store)
    assert [(r.name, r.status) for r in rows] == [("good1", "done"), ("good2", "done")]
    assert sorted(p.name for p in (tmp_path / "flags").iterdir()) == ["good1", "good2"]  # each died once
    leftovers = [p.name for p in (isolated_cache / "infer").iterdir() if ".tmp-" in p.name or p.name.endswith(".work")]
    assert leftovers == []
    os.environ[cache.ENV_CACHE] = str(tmp_path / "local-cache")
    local = run_cli(*infer_args(data, tmp_path / "local"))
    assert local.exit_code == 1
    for rec in ("good1", "good2"):
        same_outputs(tmp_path / "local" / rec, tmp_path / "ray" / rec)


@pytest.mark.slow
def test_a_worker_that_cannot_see_the_cache_root_fails_its_recordings(data, tmp_path, run_cli, ray_cluster,
                                                                      monkeypatch):
    write = Path.write_text

    def elsewhere(self, text, *a, **k):  # the driver's marker lands on a disk the workers do not share
        if self.name.startswith(engine.MARKER_PREFIX):
            self = tmp_path / "driver-only" / self.name
            self.parent.mkdir(exist_ok=True)
        return write(self, text, *a, **k)

    monkeypatch.setattr(Path, "write_text", elsewhere)
    r = run_cli(*infer_args(data, tmp_path / "ray", "--engine", "ray"))
    assert r.exit_code == 1 and set(table(r.stdout).values()) == {"failed"}, r.output
    assert "cannot see the driver's cache root" in r.output and "shares, at the same path" in r.output
    assert [p.name for p in (tmp_path / "ray").iterdir()] == ["index.html"]  # the failures listed, no output


def test_a_warning_on_a_worker_is_one_line_without_source(capsys):
    """What a Ray task installs first (``engine._task``): a SiamdepthWarning prints as ``warning: <file>: <problem>``,
    without the line of the tool's source Python's default format adds."""
    import warnings

    from pipeline.errors import install_warning_format, warn

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        install_warning_format()
        install_warning_format()  # idempotent
        warn("2 frames could not be decoded", "clip.mp4")
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "warning: clip.mp4: 2 frames could not be decoded"
    assert err == ["warning: clip.mp4: 2 frames could not be decoded"]  # one line: no source line after it


def test_engine_ray_without_ray_installed_says_how_to_install(data, tmp_path, run_cli, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    line = one_error_line(run_cli(*infer_args(data, tmp_path / "o", "--engine", "ray")).output)
    assert "pip install 'siamdepth[ray]'" in line
    line = one_error_line(run_cli("adapt", "--manifest", str(data["manifest"]), "--engine", "ray").output)
    assert "pip install 'siamdepth[ray]'" in line


def test_engine_options_are_checked(data, tmp_path, run_cli):
    pytest.importorskip("ray")
    line = one_error_line(run_cli(*infer_args(data, tmp_path / "o", "--engine", "ray", "--address",
                                              "127.0.0.1:1")).output)
    assert "--address 127.0.0.1:1: no Ray cluster answers there" in line
    line = one_error_line(run_cli(*infer_args(data, tmp_path / "o", "--address", "127.0.0.1:1")).output)
    assert "apply to --engine ray" in line
    r = run_cli("infer", str(data["root"] / "a.mkv"), "--rectified", "--engine", "ray")
    assert "runs the recordings of a --manifest" in one_error_line(r.output)


@pytest.mark.slow
def test_adapt_a_whole_manifest_on_ray_as_on_the_local_engine(data, tmp_path, run_cli, ray_cluster):
    m = write_manifest(tmp_path / "m.toml", {k: data["videos"][k] for k in ("broken", "good2")})  # short
    args = ["adapt", "--manifest", str(m), "--checkpoint", str(data["ckpt"]), "--steps", "2",
            "--batch-size", "2", "--precision", "fp32"]
    local = run_cli("--cache-dir", str(tmp_path / "local"), *args)
    # training sums its gradients in an order that depends on the thread count: the task gets this process's
    r = run_cli("--cache-dir", str(tmp_path / "ray"), *args, "--engine", "ray", "--cpus-per-task",
                str(torch.get_num_threads()))
    for res in (local, r):
        assert res.exit_code == 1 and "1 of 2 recordings failed" in res.output, res.output
        assert table(res.stdout) == {"broken": "failed", "good2": "done"}, res.output
    runs = [sorted(p.name for p in (tmp_path / root / "adapt").iterdir() if cache.is_done(p)) for root in ("local", "ray")]
    assert len(runs[0]) == 1 and runs[0] == runs[1]  # the same cache keys
    for key in runs[0]:  # the same weights and measurements (best.pt's zip names its temporary file)
        a, b = (tmp_path / root / "adapt" / key for root in ("local", "ray"))
        wa, wb = (torch.load(d / "best.pt", weights_only=True)["model"] for d in (a, b))
        assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
        ma, mb = ([{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(open(d / "metrics.csv"))]
                  for d in (a, b))
        assert ma == mb and len(ma) >= 1


@pytest.mark.slow
def test_dataset_ingests_on_ray_as_on_the_local_engine(data, tmp_path, run_cli, ray_cluster):
    m = write_manifest(tmp_path / "m.toml", {k: data["videos"][k] for k in ("good1", "good2")})
    m.write_text(m.read_text().replace('split = "test"', 'split = "train"'))
    args = ["dataset", "--manifest", str(m), "--pairs", "12", "--val-pairs", "2", "--size", "64x32"]
    folders = []
    for root, extra in (("local", ()), ("ray", ("--engine", "ray"))):
        r = run_cli("--cache-dir", str(tmp_path / root), *args, *extra)
        assert r.exit_code == 0, r.output
        folders.append(Path(r.stdout.strip().splitlines()[-1]))
    assert folders[0].name == folders[1].name  # the same key: the same ingest keys
    for name in ("train-0000.npy", "val.npy", "index.csv"):
        assert (folders[0] / name).read_bytes() == (folders[1] / name).read_bytes(), name
    m.write_text(m.read_text().replace(str(data["videos"]["good2"]), str(data["videos"]["broken"])))
    r = run_cli("--cache-dir", str(tmp_path / "ray"), *args, "--engine", "ray")
    assert r.exit_code == 1 and r.output.rstrip().splitlines()[-1].startswith("error: ")
    assert "bad.mp4: not a readable video" in r.output.rstrip().splitlines()[-1]


def test_adapt_a_whole_manifest_locally_side_by_side(data, tmp_path, run_cli):
    """The local engine adapts a manifest's recordings side by side (one process per core at ``CPU_THREADS``):
    a broken recording is still a failed row, the others are 'done' with the thread count in their keys; a rerun
    reuses them."""
    from pipeline.stages import adapt

    m = write_manifest(tmp_path / "m.toml", data["videos"])
    args = ["adapt", "--manifest", str(m), "--checkpoint", str(data["ckpt"]), "--steps", "2", "--batch-size", "2",
            "--precision", "fp32"]
    r = run_cli(*args)
    assert r.exit_code == 1 and "1 of 3 recordings failed" in r.output, r.output
    assert table(r.stdout) == {"good1": "done", "broken": "failed", "good2": "done"}, r.output
    done = [p for p in (cache.Cache.resolve().root / "adapt").iterdir() if cache.is_done(p)]
    assert len(done) == 2 and {adapt.read_config(p)["threads"] for p in done} == {adapt.CPU_THREADS}
    again = run_cli(*args)
    assert table(again.stdout) == {"good1": "reused", "broken": "failed", "good2": "reused"}, again.output


def test_infer_a_whole_manifest_with_adapt_locally(data, tmp_path, run_cli):
    """``infer --manifest --adapt`` on the local engine: the recordings are adapted side by side first, each
    one's summary names its adapted weights (with the shared thread count) and the base; a broken recording is
    a failed row."""
    import json

    r = run_cli(*infer_args(data, tmp_path / "o", "--adapt", "--adapt-steps", "2", "--batch-size", "2"))
    assert r.exit_code == 1 and table(r.stdout) == {"good1": "done", "broken": "failed", "good2": "done"}, r.output
    from pipeline.stages.adapt import CPU_THREADS

    for rec in ("good1", "good2"):
        s = json.loads((tmp_path / "o" / rec / "summary.json").read_text())
        base = s["adapted_from"]
        assert base["sha256"] == load_model(data["ckpt"]).sha256 and base["recording"] == rec
        assert base["adapt"]["steps"] == 2
        assert json.loads((Path(s["checkpoint"]["path"]).parent / "config.json").read_text())["threads"] == CPU_THREADS


@pytest.mark.slow
def test_a_damaged_entry_is_rebuilt_by_a_ray_worker_too(data, tmp_path, run_cli, ray_cluster):
    """The quarantine runs where the stage runs: a worker finds good1's entry damaged, moves it aside and infers
    it again; good2's is reused."""
    cache_dir = tmp_path / "c"
    args = ("--cache-dir", str(cache_dir), *infer_args(data, tmp_path / "ray", "--engine", "ray"))
    assert table(run_cli(*args).stdout) == {"good1": "done", "broken": "failed", "good2": "done"}
    good1 = json.loads((tmp_path / "ray" / "good1" / "summary.json").read_text())["key"]
    (cache_dir / "infer" / good1 / "ssim.csv").write_text("frame\n")
    r = run_cli(*args)
    assert table(r.stdout) == {"good1": "done", "broken": "failed", "good2": "reused"}, r.output
    (moved,) = (cache_dir / ".quarantine" / "infer").iterdir()
    assert moved.name.startswith(f"{good1}-") and (moved / "ssim.csv").read_text() == "frame\n"
