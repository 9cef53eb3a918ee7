"""Stage keys and atomic, locked stage folders (pipeline/cache.py)."""
from __future__ import annotations

import json
import multiprocessing as mp
import time

import pytest

from pipeline.io import cache


def test_cache_root_precedence(tmp_path, monkeypatch):
    monkeypatch.setenv(cache.ENV_CACHE, str(tmp_path / "env"))
    assert cache.cache_root() == tmp_path / "env"
    cache.set_cache_root(tmp_path / "flag")
    assert cache.cache_root() == tmp_path / "flag"
    cache.set_cache_root(None)
    monkeypatch.delenv(cache.ENV_CACHE)
    assert cache.cache_root() == cache.DEFAULT_CACHE


def test_stage_key_changes_with_every_part():
    base = cache.stage_key("s", 1, {"a": 1}, {"x": "k"})
    assert base == cache.stage_key("s", 1, {"a": 1}, {"x": "k"})
    others = {cache.stage_key("t", 1, {"a": 1}, {"x": "k"}), cache.stage_key("s", 2, {"a": 1}, {"x": "k"}),
              cache.stage_key("s", 1, {"a": 2}, {"x": "k"}), cache.stage_key("s", 1, {"a": 1}, {"x": "j"})}
    assert base not in others and len(others) == 4


def test_file_identity_is_content_not_mtime(tmp_path):
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"hello")
    b.write_bytes(b"hello")
    assert cache.file_identity(a) == cache.file_identity(b)
    import hashlib
    assert cache.file_identity(a) == {"size": 5, "sha256": hashlib.sha256(b"hello").hexdigest()}
    b.write_bytes(b"hellO")
    assert cache.file_identity(a) != cache.file_identity(b)
    d = tmp_path / "d"
    d.mkdir()
    (d / "1.png").write_bytes(b"x")
    ident1 = cache.file_identity(d)
    (d / "2.png").write_bytes(b"y")
    assert cache.file_identity(d) != ident1


def test_stage_output_atomic_and_cached(tmp_path):
    final = tmp_path / "stage" / "key1"
    with cache.stage_output(final, {"stage": "s"}) as run:
        assert not run.cached
        (run.tmp / "out.txt").write_text("data")
        assert not final.exists()  # nothing visible until done
    assert cache.is_done(final) and (final / "out.txt").read_text() == "data"
    assert json.loads((final / "manifest.json").read_text())["stage"] == "s"
    with cache.stage_output(final, {"stage": "s"}) as run:
        assert run.cached


def test_stage_output_failure_leaves_nothing(tmp_path):
    final = tmp_path / "stage" / "key2"
    with pytest.raises(RuntimeError):
        with cache.stage_output(final, {}) as run:
            (run.tmp / "half.txt").write_text("x")
            raise RuntimeError("killed")
    assert not final.exists()
    assert not [p for p in final.parent.iterdir() if not p.name.endswith(".lock")]


def test_leftover_without_manifest_is_redone(tmp_path):
    final = tmp_path / "stage" / "key3"
    final.mkdir(parents=True)
    (final / "stale.txt").write_text("from a killed run")
    (final.parent / ".key3.tmp-dead").mkdir()
    with cache.stage_output(final, {}) as run:
        assert not run.cached
        (run.tmp / "ok.txt").write_text("y")
    assert sorted(p.name for p in final.iterdir()) == ["manifest.json", "ok.txt"]
    assert not (final.parent / ".key3.tmp-dead").exists()


def _slow_writer(final, tag, q):
    with cache.stage_output(final, {"tag": tag}) as run:
        if not run.cached:
            time.sleep(0.5)
            (run.tmp / "who.txt").write_text(tag)
        q.put(run.cached)


def test_concurrent_runs_one_result(tmp_path):
    final = tmp_path / "stage" / "key4"
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    ps = [ctx.Process(target=_slow_writer, args=(final, t, q)) for t in ("a", "b")]
    for p in ps:
        p.start()
    for p in ps:
        p.join(10)
    cached = sorted(q.get() for _ in ps)
    assert cached == [False, True]  # one did the work, the other waited and reused it
    assert (final / "who.txt").read_text() == cache.read_manifest(final)["tag"]
