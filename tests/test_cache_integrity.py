"""A cache that never serves a damaged entry (issue 34): recorded files, the reuse check and the quarantine,
``siamdepth cache ls | du | verify | gc`` and the disk-space check. Stages here are small generic ones (every real
stage goes through ``cache.run_stage`` / ``cache.usable``), plus the real ingest and infer stages."""
from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from models.scoring import PostprocessConfig
from pipeline.errors import SiamdepthError, SiamdepthWarning
from pipeline.io import cache, cache_admin, shards
from tests.test_adapt import base_ckpt, rec  # noqa: F401 (fixtures)

NO_REFINE = PostprocessConfig(refine_calls=0)  # filled, not refined


def make_stage(name: str, deps: dict | None = None, files: dict[str, bytes] | None = None, latest=None):
    """Run a stage writing ``files``; returns (result, calls) where calls counts how often the work ran."""
    files = files or {"a.bin": b"x" * 100, "sub/b.txt": b"hello"}
    calls = []

    def work(folder: Path, manifest: dict) -> None:
        calls.append(1)
        for rel, data in files.items():
            (folder / rel).parent.mkdir(parents=True, exist_ok=True)
            (folder / rel).write_bytes(data)

    stage = cache.Stage(name, 1, {"p": 1}, deps or {}, tuple(files), cache=cache.Cache.resolve())
    return cache.run_stage(stage, work, latest=latest), calls, (stage, work)


def rerun(stage_work):
    stage, work = stage_work
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        res = cache.run_stage(stage, work)
    return res, [str(x.message) for x in w if issubclass(x.category, SiamdepthWarning)]


def test_the_manifest_records_every_file_with_its_size_and_sha256():
    res, _, _ = make_stage("s")
    files = cache.read_manifest(res.folder)["files"]
    assert set(files) == {"a.bin", "sub/b.txt"}
    for rel, recorded in files.items():
        data = (res.folder / rel).read_bytes()
        assert recorded == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


DAMAGE = {
    "truncated": (lambda f: f.write_bytes(b"x" * 10), "a.bin has 10 bytes, 100 recorded"),
    "deleted": (lambda f: f.unlink(), "a.bin is missing"),
    "other content": (lambda f: f.write_bytes(b"y" * 150), "a.bin has 150 bytes, 100 recorded"),
    "manifest truncated": (lambda f: (f.parent / cache.MANIFEST).write_text('{"stage": "s", "ver'),
                           "its manifest.json is unreadable (truncated?)"),
}


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_a_damaged_entry_is_quarantined_with_one_warning_and_rebuilt(kind, isolated_cache):
    res, calls, sw = make_stage("s")
    damage, problem = DAMAGE[kind]
    damage(res.folder / "a.bin")
    again, lines = rerun(sw)
    assert not again.reused and len(calls) == 2  # built again
    assert (again.folder / "a.bin").read_bytes() == b"x" * 100
    assert len(lines) == 1 and lines[0].startswith(f"{res.folder}: damaged cache entry ({problem}): moved aside to "
                                                   f"{isolated_cache / '.quarantine' / 's' / res.folder.name}-")
    (kept,) = (isolated_cache / ".quarantine" / "s").iterdir()  # the damaged copy, kept
    assert (kept / "sub" / "b.txt").read_bytes() == b"hello"
    third, lines = rerun(sw)
    assert third.reused and len(calls) == 2 and lines == []


def test_a_one_byte_change_passes_the_cheap_check_and_verify_finds_it(isolated_cache, run_cli):
    res, calls, sw = make_stage("s")
    make_stage("t", files={"c.bin": b"c"})
    (res.folder / "a.bin").write_bytes(b"x" * 99 + b"z")  # same size
    assert rerun(sw)[0].reused  # the reuse check is sizes only (cheap)
    r = run_cli("cache", "verify")
    assert r.exit_code == 1
    assert r.output.splitlines()[-2:] == [f"damaged: s/{res.folder.name}: a.bin differs from its recorded sha256 "
                                          "(--fix moves it aside)", "2 entries verified, 1 damaged"]
    assert res.folder.is_dir()  # without --fix nothing moves
    r = run_cli("cache", "verify", "--fix")
    assert r.exit_code == 1 and not res.folder.exists()
    assert len(list((isolated_cache / ".quarantine" / "s").iterdir())) == 1
    r = run_cli("cache", "verify")
    assert r.exit_code == 0 and r.output.splitlines()[-1] == "1 entries verified, 0 damaged"
    assert not rerun(sw)[0].reused  # rebuilt when next needed


def test_a_damaged_latest_entry_is_not_served(isolated_cache):
    res, _, _ = make_stage("dataset", latest="latest")
    assert cache.Cache.resolve().read_latest("dataset") == res.folder
    (res.folder / "a.bin").unlink()
    with pytest.warns(SiamdepthWarning, match="damaged cache entry"):
        assert cache.Cache.resolve().read_latest("dataset") is None
    assert not res.folder.exists()


def test_train_refuses_a_damaged_dataset_in_one_line(isolated_cache):
    res, _, _ = make_stage("dataset", files={"train-000.npy": b"0" * 64})
    (res.folder / "train-000.npy").write_bytes(b"0")
    with pytest.warns(SiamdepthWarning, match="train-000.npy has 1 bytes, 64 recorded"):
        with pytest.raises(SiamdepthError, match="not a finished, undamaged dataset folder; run `siamdepth dataset`"):
            shards.read_dataset(res.folder)


REAL_DAMAGE = {  # damage of a file f of a real entry -> the problem the warning names (f's name first)
    "truncated": (lambda f: f.write_bytes(f.read_bytes()[:7]), "has 7 bytes"),
    "deleted": (lambda f: f.unlink(), "is missing"),
    "other content": (lambda f: f.write_bytes(f.read_bytes() + b"tail"), "bytes,"),
    "manifest truncated": (lambda f: (f.parent / cache.MANIFEST).write_text("{"), "unreadable (truncated?)"),
}


@pytest.mark.parametrize("kind", list(REAL_DAMAGE))
def test_real_ingest_and_infer_entries_are_rebuilt_when_damaged(kind, tmp_path, isolated_cache):
    """The real stages, each damage kind: ingest's frames.npy and infer's ssim.csv; rebuilt, one warning, the
    same result as before."""
    from pipeline.checkpoint import LoadedModel
    from pipeline.io.manifest import Recording
    from pipeline.stages import infer, ingest
    from tests.test_infer import NET, ShiftStub, write_calib, write_clip

    damage, problem = REAL_DAMAGE[kind]
    clip, calib = write_clip(tmp_path / "c.mkv", frames=6), write_calib(tmp_path / "c.yaml")
    rec = Recording(id="c", layout="side-by-side", video=clip, calibration=calib, split="test")
    folder = ingest.ingest_recording(rec, NET, progress=False)
    frames = np.load(folder / "frames.npy").copy()
    damage(folder / "frames.npy")
    again, lines = _warned(lambda: ingest.ingest_recording(rec, NET, progress=False))
    assert len(lines) == 1 and problem in lines[0], lines
    np.testing.assert_array_equal(np.load(again / "frames.npy"), frames)

    lm = LoadedModel(ShiftStub(4.0), {"model": {"arch": "stub", "max_disp": 0.3}, "size": list(NET)}, None, "s4")
    opts = infer.InferOptions(device="cpu", precision="fp32", progress=False, post=NO_REFINE)
    kw = dict(out=tmp_path / "out")
    first = infer.infer_recording(rec, lm, opts, **kw)
    csv_before = (first.cache_folder / "ssim.csv").read_bytes()
    damage(first.cache_folder / "ssim.csv")
    second, lines = _warned(lambda: infer.infer_recording(rec, lm, opts, **kw))
    assert len(lines) == 1 and problem in lines[0], lines
    assert second.status == "done" and (second.cache_folder / "ssim.csv").read_bytes() == csv_before
    assert (tmp_path / "out" / "ssim.csv").read_bytes() == csv_before


def test_gc_keep_latest_frees_the_older_run_and_keeps_what_the_latest_need(isolated_cache, run_cli):
    """synth -> ingest (by the video's sha256) -> dataset -> train (two runs, the second latest) -> adapt and infer
    of each (by the checkpoint's sha256): gc --keep-latest removes the old run and what was built from it only;
    every kept stage is then reused without work."""
    video = b"video" * 50
    synth, _, s_synth = make_stage("synth", files={"v.mp4": video})
    vid_sha = hashlib.sha256(video).hexdigest()
    ing, _, s_ing = make_stage("ingest", {"source": {"size": len(video), "sha256": vid_sha}})
    ds, _, s_ds = make_stage("dataset", {"recordings": [ing.folder.name]}, latest="latest")
    old_t, _, _ = make_stage("train", {"dataset": ds.folder.name, "seed": 0}, {"best.pt": b"old"})
    new_t, _, s_new = make_stage("train", {"dataset": ds.folder.name, "seed": 1}, {"best.pt": b"new"},
                                 latest="latest-match")
    sha = {k: hashlib.sha256(v).hexdigest() for k, v in (("old", b"old"), ("new", b"new"))}
    old_a, _, _ = make_stage("adapt", {"ingest": ing.folder.name, "checkpoint": sha["old"]})
    new_a, _, s_na = make_stage("adapt", {"ingest": ing.folder.name, "checkpoint": sha["new"]})
    new_i, _, s_ni = make_stage("infer", {"input": {"sha256": vid_sha}, "checkpoint": sha["new"]})
    old_i, _, _ = make_stage("infer", {"input": {"sha256": vid_sha}, "checkpoint": sha["old"]})
    # another data set evaluated with the latest network only (the Middlebury clip): clip -> ingest -> score -> eval
    clip, _, s_clip = make_stage("middlebury", files={"clip.mp4": b"clip"})
    ing2, _, s_ing2 = make_stage("ingest", {"source": {"sha256": hashlib.sha256(b"clip").hexdigest()}})
    score, _, s_score = make_stage("score", {"ingest": [ing2.folder.name], "checkpoint": sha["new"]})
    ev, _, s_ev = make_stage("eval", {"rows": [score.folder.name]})
    old_synth, _, _ = make_stage("synth", {"version": 4}, files={"v.mp4": b"older synthetic video"})
    r = run_cli("cache", "gc", "--keep-latest", "--dry-run")
    assert r.exit_code == 0, r.output
    gone = {f"train/{old_t.folder.name}", f"adapt/{old_a.folder.name}", f"infer/{old_i.folder.name}",
            f"synth/{old_synth.folder.name}"}
    assert {ln.split()[2] for ln in r.output.splitlines() if ln.startswith("would remove")} == gone
    assert old_t.folder.exists()  # dry run
    r = run_cli("cache", "gc", "--keep-latest")
    assert r.exit_code == 0 and r.output.splitlines()[-1].startswith("freed ") and "in 4 entries" in r.output
    assert not old_t.folder.exists() and not old_a.folder.exists() and not old_i.folder.exists()
    for sw in (s_synth, s_ing, s_ds, s_new, s_na, s_ni, s_clip, s_ing2, s_score, s_ev):  # reused, no work
        assert rerun(sw)[0].reused
    assert run_cli("cache", "gc", "--no-keep-latest").exit_code == 1  # nothing said to keep: refused
    r = run_cli("cache", "gc", "--keep", "0123456789abcdef0123")
    assert r.exit_code == 1 and "--keep 0123456789abcdef0123: no such cache entry" in r.output
    r = run_cli("cache", "gc", "--older-than", "0")  # the latest pointers stay kept by default
    assert r.exit_code == 0 and "in 0 entries" in r.output and new_t.folder.exists()
    r = run_cli("cache", "ls")
    assert r.exit_code == 0 and f"train      {new_t.folder.name}" in r.output and "[train/latest-match.json]" in r.output
    assert r.output.splitlines()[-1].startswith("10 entries, ")
    ing_line = next(ln for ln in r.output.splitlines() if ln.startswith(f"ingest     {ing.folder.name}"))
    assert f"dataset/{ds.folder.name}" in ing_line and f"adapt/{new_a.folder.name}" in ing_line
    assert run_cli("cache", "du").output.splitlines()[-1].startswith("all             10 entries")


def test_gc_older_than_and_hidden_folders(isolated_cache, run_cli, monkeypatch):
    res, _, _ = make_stage("s")
    work = isolated_cache / "s" / ".abc.work"
    work.mkdir()
    (isolated_cache / "s" / ".abc.lock").write_text("")
    assert cache_admin.gc_plan(keep_latest=False, older_than_days=1) == []  # made just now
    plan = cache_admin.gc_plan(keep_latest=False, older_than_days=1, now=res.folder.stat().st_mtime + 2 * 86400)
    assert [e.key for e in plan] == [res.folder.name]
    r = run_cli("cache", "gc", "--older-than", "0")
    assert r.exit_code == 0 and not res.folder.exists() and work.is_dir() and (isolated_cache / "s" / ".abc.lock").exists()


def test_gc_leaves_an_entry_whose_stage_lock_is_held(isolated_cache, run_cli):
    """An entry a running stage holds (its lock taken: being checked, reused or built) is not removed by gc; once
    the lock is free, it is."""
    import fcntl

    res, _, _ = make_stage("s")
    with open(cache.entry_lock(res.folder), "a+") as fh:  # another holder (flock: per open file)
        fcntl.flock(fh, fcntl.LOCK_EX)
        r = run_cli("cache", "gc", "--older-than", "0")
        assert r.exit_code == 0 and f"kept s/{res.folder.name}: a running stage holds it" in r.output, r.output
        assert "freed 0 B in 0 entries" in r.output and res.folder.is_dir()
    r = run_cli("cache", "gc", "--older-than", "0")
    assert r.exit_code == 0 and f"removed s/{res.folder.name}" in r.output and not res.folder.exists()


def test_a_stage_stops_before_writing_when_the_disk_is_too_full(isolated_cache, monkeypatch):
    monkeypatch.setattr(cache, "free_bytes", lambda p: 100 << 20)
    stage = cache.Stage("big", 1, {}, {}, (), size_hint=50 << 20, cache=cache.Cache.resolve())  # 50 MiB + the 64 MiB margin > 100 MiB
    with pytest.raises(SiamdepthError, match=r"not enough disk space for big .*: about 50 MiB needed, 100 MiB free"):
        cache.run_stage(stage, lambda f, m: pytest.fail("the work ran"))
    assert [p.name for p in (isolated_cache / "big").iterdir() if not p.name.endswith(".lock")] == []
    ok = cache.Stage("big", 1, {"small": True}, {}, (), size_hint=1 << 20, cache=cache.Cache.resolve())
    assert not cache.run_stage(ok, lambda f, m: None).reused


def test_an_ingest_declares_what_it_will_write(tmp_path):
    from pipeline.io import stereo_io
    from pipeline.io.manifest import Recording
    from pipeline.stages import ingest
    from tests.test_infer import write_calib, write_clip

    rec = Recording(id="c", layout="side-by-side", video=write_clip(tmp_path / "c.mkv", frames=5),
                    calibration=write_calib(tmp_path / "c.yaml"), split="test")
    with stereo_io.open_recording(rec) as src:
        assert ingest.declare(rec, (64, 32), src).size_hint == 5 * 64 * 32 * 6
    json.dumps(cache.Stage("x", 1, {}, {}).manifest())  # the hint is not part of the declaration's manifest


# ----------------------------------------------------------------------------------------------
# the real train, adapt and score stages


def _truncate(path: Path, size: int = 10) -> None:
    with open(path, "r+b") as fh:
        fh.truncate(size)


def _warned(fn):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        out = fn()
    return out, [str(x.message) for x in w if "damaged cache entry" in str(x.message)]


def test_a_damaged_training_run_is_trained_again(tmp_path):
    from pipeline.stages import train
    from tests.helpers import make_pair_dataset, tiny_config

    ds = make_pair_dataset(tmp_path / "data")
    cfg = tiny_config(epochs=1, steps_per_epoch=2)
    folder = train.main(cfg, ds, progress=False)
    best = (folder / "best.pt").read_bytes()
    _truncate(folder / "best.pt")
    again, lines = _warned(lambda: train.main(cfg, ds, progress=False))
    assert again == folder and len(lines) == 1 and "best.pt has 10 bytes" in lines[0]
    assert (folder / "best.pt").stat().st_size == len(best)  # trained again (same seed, same size)


def test_a_damaged_adaptation_is_adapted_again(rec, base_ckpt):
    from pipeline.stages.adapt import AdaptConfig, adapt_recording

    cfg = AdaptConfig(steps=4, eval_every=2, eval_frames=2)
    res = adapt_recording(rec, base_ckpt, cfg, progress=False, log=lambda m: None)
    _truncate(res.folder / "best.pt")
    again, lines = _warned(lambda: adapt_recording(rec, base_ckpt, cfg, progress=False, log=lambda m: None))
    assert not again.reused and len(lines) == 1 and "best.pt has 10 bytes" in lines[0]
    assert (again.folder / "best.pt").stat().st_size > 10


def test_a_damaged_score_entry_is_measured_again(tmp_path, run_cli):
    """eval's rows are score entries: a damaged one is not taken into a new table, it is measured again."""
    from tests.test_evaluate import make_recording

    manifest = make_recording(tmp_path / "rec", n=4)
    args = ("eval", "--manifest", str(manifest), "--size", "64x32")
    assert run_cli(*args, "--methods", "SGBM", "--out", str(tmp_path / "e1")).exit_code == 0
    score = next(p for p in (cache.Cache.resolve().root / "score").iterdir()
                 if '"SGBM"' in (p / cache.MANIFEST).read_text())  # SGBM's row (not the ground truth's)
    victim = max((p for p in score.iterdir() if p.name != cache.MANIFEST), key=lambda p: p.stat().st_size)
    _truncate(victim, 1)
    r = run_cli(*args, "--methods", "SGBM,BM", "--out", str(tmp_path / "e2"))  # a new table: SGBM's row reused?
    assert r.exit_code == 0, r.output
    assert "damaged cache entry" in r.output and f"{victim.name} has 1 bytes" in r.output
    assert (score / victim.name).stat().st_size > 1  # measured again


def test_an_infer_with_raw_maps_checks_the_disk_first(tmp_path, monkeypatch):
    from pipeline.checkpoint import LoadedModel
    from pipeline.io import infer_outputs
    from pipeline.io.manifest import Recording
    from pipeline.stages import infer
    from tests.test_infer import NET, ShiftStub, write_calib, write_clip

    assert infer_outputs.size_estimate(100, (64, 32), True, 0, True) == 100 * 2048 * 6 // 20 + 100 * 2048 * 8
    monkeypatch.setattr(cache, "free_bytes", lambda p: cache.FREE_MARGIN)  # nothing free beyond the margin
    rec = Recording(id="c", layout="side-by-side", video=write_clip(tmp_path / "c.mkv", frames=4),
                    calibration=write_calib(tmp_path / "c.yaml"), split="test")
    lm = LoadedModel(ShiftStub(4.0), {"model": {"arch": "stub", "max_disp": 0.3}, "size": list(NET)}, None, "s4")
    with pytest.raises(SiamdepthError, match="not enough disk space for infer"):
        infer.infer_recording(rec, lm, infer.InferOptions(device="cpu", progress=False, save_raw=True), out=tmp_path / "o")
    assert not (tmp_path / "o").exists() and not list((cache.Cache.resolve().root / "infer").glob(".*tmp*"))


def test_a_damaged_folder_outside_the_cache_is_never_moved(tmp_path):
    res, _, _ = make_stage("dataset")
    mine = tmp_path / "my-dataset"
    import shutil

    shutil.copytree(res.folder, mine)
    (mine / "a.bin").write_bytes(b"short")
    with pytest.warns(SiamdepthWarning, match="damaged .*a.bin has 5 bytes.*not used"):
        assert not cache.usable(mine)
    assert mine.is_dir() and not (tmp_path / ".quarantine").exists()


def test_gc_after_the_demo_and_two_more_trainings_keeps_the_demo_runs(isolated_cache, run_cli, monkeypatch):
    """``make demo`` points ``latest-demo-<arch>`` at its runs; two later trainings with other settings move
    ``latest-siamese``: gc --keep-latest frees the first of them (and its adaptation), keeps the demo's runs and
    the latest, and the demo's training step then reuses its runs without work."""
    from pipeline import demo
    from pipeline.stages import train

    ds, _, _ = make_stage("dataset", {"recordings": []}, latest="latest")
    made = {}

    def fake_main(cfg, dataset, resume=False, **kw):  # a training entry per config, the stage's own pointer set
        res, calls, _ = make_stage("train", {"dataset": ds.folder.name, "config": cfg.name},
                                   {"best.pt": cfg.name.encode()}, latest=train.latest_name(cfg.model.arch))
        made[cfg.name] = calls
        return res.folder

    monkeypatch.setattr(train, "main", fake_main)
    runs = demo.train_runs(ds.folder, lambda m: None, cache.Cache.resolve())
    assert cache.Cache.resolve().read_latest("train", "latest-demo-siamese") == runs[demo.SIAMESE]
    assert cache.Cache.resolve().read_latest("train", "latest-demo-match") == runs[demo.MATCH]
    older, _, _ = make_stage("train", {"dataset": ds.folder.name, "lr": 3e-4}, {"best.pt": b"older"},
                             latest="latest-siamese")
    older_a, _, _ = make_stage("adapt", {"checkpoint": hashlib.sha256(b"older").hexdigest()})
    newest, _, _ = make_stage("train", {"dataset": ds.folder.name, "lr": 1e-4}, {"best.pt": b"newest"},
                              latest="latest-siamese")
    r = run_cli("cache", "gc", "--keep-latest")
    assert r.exit_code == 0 and "in 2 entries" in r.output, r.output
    assert not older.folder.exists() and not older_a.folder.exists() and newest.folder.exists()
    assert all(f.exists() for f in runs.values())
    assert demo.train_runs(ds.folder, lambda m: None, cache.Cache.resolve()) == runs and all(made[n] == [] for n in made)


def test_cache_clear_removes_the_whole_root_and_refuses_a_folder_holding_foreign_files(isolated_cache, run_cli):
    make_stage("s", latest="latest")
    make_stage("t", files={"c.bin": b"c"})
    with cache.file_lock(isolated_cache / "s" / ".x.lock"):
        pass
    (isolated_cache / ".quarantine").mkdir()
    for foreign in (isolated_cache / "notes.txt", isolated_cache / "s" / "mine"):  # a stray file; a keyless folder
        foreign.mkdir() if foreign.name == "mine" else foreign.write_text("keep me")
        r = run_cli("cache", "clear")
        rel = foreign.relative_to(isolated_cache).as_posix()
        assert r.exit_code == 1 and r.output.strip().splitlines() == [
            f"error: {isolated_cache}: not removed: it holds {rel}, which no siamdepth stage wrote (is this the cache "
            "root?)"], r.output
        assert foreign.exists() and cache.Cache.resolve().read_latest("s") is not None  # nothing removed
        foreign.rmdir() if foreign.is_dir() else foreign.unlink()
    r = run_cli("cache", "clear")
    assert r.exit_code == 0 and r.output.startswith(f"removed {isolated_cache} (") and not isolated_cache.exists()
    assert not any(p.name.startswith(f".{isolated_cache.name}.clear") for p in isolated_cache.parent.iterdir())
    assert run_cli("cache", "clear").exit_code == 0  # nothing there: nothing to do
