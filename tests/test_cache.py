"""Stage keys and atomic, locked stage folders (pipeline/cache.py)."""
from __future__ import annotations

import json
import multiprocessing as mp
import time

import pytest

from pipeline.errors import SiamdepthError
from pipeline.io import cache


def test_cache_root_precedence(tmp_path, monkeypatch):
    monkeypatch.setenv(cache.ENV_CACHE, str(tmp_path / "env"))
    assert cache.Cache.resolve().root == tmp_path / "env"
    assert cache.Cache.resolve(tmp_path / "flag").root == tmp_path / "flag"  # --cache-dir first
    monkeypatch.delenv(cache.ENV_CACHE)
    assert cache.Cache.resolve().root == cache.DEFAULT_CACHE


def test_a_stage_without_its_cache_has_a_key_and_no_folder():
    s = cache.Stage("toy", 1, {"n": 3}, {"src": "abc"})
    assert s.key == cache.stage_key("toy", 1, {"n": 3}, {"src": "abc"})
    with pytest.raises(TypeError, match="without its cache"):
        _ = s.folder
    with pytest.raises(TypeError, match="without its cache"):
        cache.run_stage(s, lambda folder, manifest: None)
    assert cache.Stage("toy", 1, {}, {}, cache=cache.Cache("a")) == cache.Stage("toy", 1, {}, {}, cache=cache.Cache("b"))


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


# ----------------------------------------------------------------------------------------------
# the stage protocol: Stage + run_stage


def _stage(**kw) -> cache.Stage:
    base = dict(name="toy", version=1, params={"n": 3}, deps={"src": "abc"}, outs=("out.txt",),
                cache=cache.Cache.resolve())
    base.update(kw)
    return cache.Stage(**base)


def _writer(calls: list):
    def work(folder, manifest):
        calls.append(folder)
        assert not (folder.parent / manifest["key"]).exists()  # nothing visible at the target while working
        (folder / "out.txt").write_text(str(manifest["params"]["n"]))
        manifest["written"] = 1
    return work


def test_stage_key_is_the_hash_of_its_declaration():
    s = _stage()
    assert s.key == cache.stage_key("toy", 1, {"n": 3}, {"src": "abc"})
    assert s.folder == cache.Cache.resolve().root / "toy" / s.key
    assert len({s.key, _stage(version=2).key, _stage(params={"n": 4}).key, _stage(deps={"src": "abd"}).key,
                _stage(name="toy2").key}) == 5
    assert _stage(outs=("other.txt",)).key == s.key  # outs are what it writes, not what decides reuse


def test_run_stage_builds_once_then_reuses():
    calls: list = []
    s = _stage()
    r1 = cache.run_stage(s, _writer(calls))
    assert not r1.reused and r1.folder == s.folder and (s.folder / "out.txt").read_text() == "3"
    m = cache.read_manifest(s.folder)
    assert m["key"] == s.key and m["params"] == {"n": 3} and m["deps"] == {"src": "abc"} and m["written"] == 1
    r2 = cache.run_stage(s, _writer(calls))
    assert r2.reused and len(calls) == 1 and r2.manifest["written"] == 1
    r3 = cache.run_stage(_stage(params={"n": 4}), _writer(calls))  # a changed param reruns
    assert not r3.reused and len(calls) == 2 and (r3.folder / "out.txt").read_text() == "4"


def test_run_stage_failure_leaves_nothing_and_missing_outs_fail():
    s = _stage()

    def dies(folder, manifest):
        (folder / "half.txt").write_text("x")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        cache.run_stage(s, dies)
    assert not s.folder.exists()
    assert [p.name for p in s.folder.parent.iterdir()] == [f".{s.key}.lock"]
    with pytest.raises(RuntimeError, match="did not write out.txt"):
        cache.run_stage(s, lambda folder, manifest: None)
    assert not s.folder.exists()


def test_run_stage_resume_keeps_the_work_folder():
    s = _stage()

    def first(folder, manifest):
        (folder / "epoch1").write_text("done")
        raise KeyboardInterrupt  # a killed run

    with pytest.raises(KeyboardInterrupt):
        cache.run_stage(s, first, resume=True)
    assert (s.work_folder / "epoch1").is_file() and not s.folder.exists()
    seen = []

    def second(folder, manifest):
        seen.append(sorted(p.name for p in folder.iterdir()))
        (folder / "out.txt").write_text("ok")

    assert not cache.run_stage(s, second, resume=True).reused
    assert seen == [["epoch1"]] and cache.is_done(s.folder) and not s.work_folder.exists()


def test_run_stage_removes_leftovers_of_killed_runs():
    s = _stage()
    s.folder.mkdir(parents=True)
    (s.folder / "stale.txt").write_text("no manifest: unfinished")
    (s.folder.parent / f".{s.key}.tmp-dead").mkdir()
    cache.run_stage(s, _writer([]))
    assert sorted(p.name for p in s.folder.iterdir()) == ["manifest.json", "out.txt"]
    assert not (s.folder.parent / f".{s.key}.tmp-dead").exists()


def test_latest_pointer_names_the_last_built_or_reused_entry():
    assert cache.Cache.resolve().read_latest("toy") is None
    a, b = _stage(), _stage(params={"n": 9})
    cache.run_stage(a, _writer([]), latest="latest")
    cache.run_stage(b, _writer([]), latest="latest")
    assert cache.Cache.resolve().read_latest("toy") == b.folder
    cache.run_stage(a, _writer([]), latest="latest")  # reused: the pointer still moves
    assert cache.Cache.resolve().read_latest("toy") == a.folder
    assert json.loads(cache.Cache.resolve().latest_file("toy").read_text()) == {"key": a.key}
    assert cache.Cache.resolve().read_latest("toy", "latest-other") is None
    import shutil
    shutil.rmtree(a.folder)  # the entry it names is gone: no pointer
    assert cache.Cache.resolve().read_latest("toy") is None


def test_run_stage_non_lead_works_beside_the_lead_and_publishes_nothing():
    s = _stage()
    r = cache.run_stage(s, _writer([]), lead=False)
    assert not r.reused and (s.work_folder / "out.txt").is_file() and not s.folder.exists()
    cache.run_stage(s, _writer([]), resume=True)  # the lead publishes
    assert cache.run_stage(s, _writer([]), lead=False).reused


def _slow_stage(tag, q):
    def work(folder, manifest):
        time.sleep(0.5)
        (folder / "out.txt").write_text(tag)
        manifest["tag"] = tag
    q.put(cache.run_stage(_stage(), work).reused)


def test_run_stage_concurrent_runs_one_result(tmp_path):
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    ps = [ctx.Process(target=_slow_stage, args=(t, q)) for t in ("a", "b")]
    for p in ps:
        p.start()
    for p in ps:
        p.join(10)
    assert sorted(q.get() for _ in ps) == [False, True]  # one built, the other waited and reused
    f = _stage().folder
    assert (f / "out.txt").read_text() == cache.read_manifest(f)["tag"]


def test_a_run_that_waits_on_the_lock_says_so_once(capsys):
    """The second of two identical runs waits on the first's lock: one line says so, then it reuses."""
    import threading

    s = _stage()
    started, release = threading.Event(), threading.Event()

    def slow(folder, manifest):
        started.set()
        release.wait(5)
        (folder / "out.txt").write_text("3")

    first = threading.Thread(target=cache.run_stage, args=(s, slow))
    first.start()
    started.wait(5)
    threading.Timer(0.3, release.set).start()
    assert cache.run_stage(s, _writer([])).reused
    first.join(5)
    err = capsys.readouterr().err.splitlines()
    assert err == [f"waiting for another run of {s.name} {s.key} (it holds the lock)"]
    cache.run_stage(s, _writer([]))
    assert capsys.readouterr().err == ""  # no wait, no line


def test_export_folder_copies_claims_and_refuses_foreign(tmp_path):
    s = _stage()
    cache.run_stage(s, _writer([]))
    out = tmp_path / "outputs" / "rec"
    owned = lambda p: p.name in ("out.txt", ".mine")  # noqa: E731
    cache.export_folder(s.folder, out, owned, "a toy output", ".mine", {"key": s.key})
    assert sorted(p.name for p in out.iterdir()) == [".mine", "out.txt"]
    assert json.loads((out / ".mine").read_text()) == {"key": s.key}
    (out / "out.txt").write_text("old")
    cache.export_folder(s.folder, out, owned, "a toy output", ".mine")  # our own: replaced
    assert (out / "out.txt").read_text() == "3"
    (out / "notes.txt").write_text("the user's")
    with pytest.raises(SiamdepthError, match="notes.txt"):
        cache.export_folder(s.folder, out, owned, "a toy output", ".mine")
    assert (out / "notes.txt").read_text() == "the user's"
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporary left behind


def test_export_folder_link_hardlinks_instead_of_copying(tmp_path, monkeypatch):
    s = _stage()
    cache.run_stage(s, _writer([]))
    owned = lambda p: p.name == "out.txt"  # noqa: E731
    linked, copied = tmp_path / "linked", tmp_path / "copied"
    cache.export_folder(s.folder, linked, owned, "a toy output", link=True)
    cache.export_folder(s.folder, copied, owned, "a toy output")
    src = (s.folder / "out.txt").stat()
    assert (linked / "out.txt").stat().st_ino == src.st_ino and src.st_nlink == 2
    assert (copied / "out.txt").stat().st_ino != src.st_ino
    assert not (linked / "manifest.json").exists()

    def no_links(a, b):
        raise OSError(18, "Invalid cross-device link")

    monkeypatch.setattr(cache.os, "link", no_links)  # another file system: a copy instead
    cache.export_folder(s.folder, tmp_path / "other-device", owned, "a toy output", link=True)
    assert (tmp_path / "other-device" / "out.txt").read_text() == "3"
    assert (tmp_path / "other-device" / "out.txt").stat().st_ino != src.st_ino
