"""Stage keys and atomic, locked stage outputs (DVC-style).

A stage output is a folder ``<cache_root>/<stage>/<key>/``. Its key is a hash of the stage name,
the stage version (bumped when the stage's code changes meaning), its params, and the identity of its
inputs (raw files: size + content hash; upstream stages: their keys). The folder is written under a
temporary name beside the target, ``manifest.json`` is written last, and the folder is renamed into
place: a folder without ``manifest.json`` is never considered done. A file lock serialises two runs of
the same stage key; the second one waits and then reuses the first one's result.
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.errors import SiamdepthError

ENV_CACHE = "SIAMDEPTH_CACHE"
DEFAULT_CACHE = Path("cache")
MANIFEST = "manifest.json"

_cache_override: Path | None = None


def set_cache_root(path: str | Path | None) -> None:
    """Set the cache root for this process (the CLI's ``--cache-dir``)."""
    global _cache_override
    _cache_override = None if path is None else Path(path)


def cache_root() -> Path:
    """The cache root: ``--cache-dir``, else ``$SIAMDEPTH_CACHE``, else ``./cache``."""
    if _cache_override is not None:
        return _cache_override
    env = os.environ.get(ENV_CACHE)
    return Path(env) if env else DEFAULT_CACHE


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def hash_obj(obj: Any) -> str:
    """Stable sha256 hex digest of a JSON-serialisable object."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


_identity_memo: dict[tuple[str, int, int], dict] = {}


def file_identity(path: str | Path) -> dict:
    """Identity of a raw input file: ``{"size", "sha256"}`` (content hash, not mtime).

    For a folder (an image-sequence recording) the identity covers every file's name and content.
    Memoised per process on (path, size, mtime_ns) so a file is hashed once per run.
    """
    p = Path(path)
    st = p.stat()
    memo_key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    if memo_key in _identity_memo:
        return _identity_memo[memo_key]
    if p.is_dir():
        h = hashlib.sha256()
        size = 0
        for f in sorted(q for q in p.rglob("*") if q.is_file()):
            sub = file_identity(f)
            h.update(f.relative_to(p).as_posix().encode() + b"\0" + sub["sha256"].encode())
            size += sub["size"]
        ident = {"size": size, "sha256": h.hexdigest()}
    else:
        h = hashlib.sha256()
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        ident = {"size": st.st_size, "sha256": h.hexdigest()}
    if not p.is_dir():  # a folder's mtime does not change when a file inside is rewritten: never memoise it
        _identity_memo[memo_key] = ident
    return ident


def stage_key(stage: str, version: int, params: dict, inputs: dict) -> str:
    """Cache key of a stage run: hash of stage name, version, params and input identities."""
    return hash_obj({"stage": stage, "version": version, "params": params, "inputs": inputs})[:20]


def is_done(folder: Path) -> bool:
    return (folder / MANIFEST).is_file()


def read_manifest(folder: Path) -> dict:
    return json.loads((folder / MANIFEST).read_text())


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to ``path`` via a temporary file and ``os.replace``."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str))
    os.replace(tmp, path)


@contextlib.contextmanager
def file_lock(lock_path: Path) -> Iterator[None]:
    """Exclusive advisory lock (blocks until the other holder is done or dead)."""
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


@dataclass
class StageRun:
    """What ``stage_output`` hands the stage body: write into ``tmp``; ``final`` is where it lands."""

    final: Path
    tmp: Path
    cached: bool
    manifest: dict


@contextlib.contextmanager
def stage_output(final: Path, manifest: dict) -> Iterator[StageRun]:
    """Produce a stage folder atomically.

    Usage::

        with stage_output(folder, {"stage": ..., "key": ..., ...}) as run:
            if not run.cached:
                ...write files into run.tmp...
        # here run.final is complete (manifest.json written last)

    If the folder is already done, ``run.cached`` is True and nothing is written. If the body raises,
    the temporary folder is deleted and nothing appears at ``final``. Leftovers of killed runs
    (temporary folders, folders without a manifest) are removed before writing.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    with file_lock(final.parent / f".{final.name}.lock"):
        if is_done(final):
            yield StageRun(final, final, True, read_manifest(final))
            return
        for stale in final.parent.glob(f".{final.name}.tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)
        if final.exists():  # a folder without manifest: an unfinished leftover
            shutil.rmtree(final)
        tmp = final.parent / f".{final.name}.tmp-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        run = StageRun(final, tmp, False, dict(manifest))
        try:
            yield run
            run.manifest.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%S"))
            write_json_atomic(tmp / MANIFEST, run.manifest)
            os.rename(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        run.tmp = final


# ----------------------------------------------------------------------------------------------
# user-named output folders (``--out``): refuse someone else's, replace our own atomically


def check_replaceable(out: Path, owned: Callable[[Path], bool], what: str, marker: str | None = None) -> None:
    """Refuse (``SiamdepthError``) to replace ``out`` when it exists and is not a folder (or is a link), or
    holds an entry that ``owned`` rejects, or (``marker``: a file name) is not empty but lacks ``marker``.
    ``what`` names the writer in the message, e.g. ``"a siamdepth eval output"``. Absent: nothing to check."""
    if not out.exists() and not out.is_symlink():
        return
    if not out.is_dir() or out.is_symlink():
        raise SiamdepthError("output path exists and is not a folder; choose another --out", out)
    entries = sorted(out.iterdir())
    foreign = [p.name for p in entries if not owned(p)]
    if marker is not None and entries and not (out / marker).is_file():
        foreign.append(f"no {marker}")
    if foreign:
        raise SiamdepthError(f"refusing to replace a folder holding files that are not {what} "
                             f"({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}); "
                             "choose another --out or empty it", out)


def publish_folder(tmp: Path, out: Path) -> None:
    """Rename the finished folder ``tmp`` to ``out`` (a sibling), replacing a previous ``out``: the old one is
    renamed aside first (and put back if the swap fails), then deleted."""
    if not out.exists():
        os.rename(tmp, out)
        return
    old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
    os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)
