"""Stage keys and atomic, locked stage outputs (DVC-style).

A stage output is a folder ``<cache_root>/<stage>/<key>/``. Its key is a hash of the stage name,
the stage version (bumped when the stage's code changes meaning), its params, and the identity of its
inputs (raw files: size + content hash; upstream stages: their keys). The folder is written under a
temporary name beside the target, ``manifest.json`` is written last, and the folder is renamed into
place: a folder without ``manifest.json`` is never considered done. A file lock serialises two runs of
the same stage key; the second one waits and then reuses the first one's result.

Every stage declares itself as a ``Stage`` (name, version, params, deps, outs) and runs through ``run_stage``;
"latest" is a pointer file a stage writes at publish time (``Cache.read_latest``), never guessed from timestamps.
A ``Cache`` (its root) is made once where a run starts and handed to every ``Stage``; nothing reads a global.
``manifest.json`` also records the machine and library versions the entry was made with
(``pipeline.io.environment``); they are not part of the key.

``manifest.json`` records every file of the entry (``files``: relative path -> size and sha256). An entry is only
served after a cheap check (``entry_problem``: the manifest reads, every recorded file exists with its recorded
size); a damaged one is moved aside into ``<cache_root>/.quarantine/<stage>/<key>-<time>/`` with one warning line
and the stage builds it again (``Cache.usable``). ``siamdepth cache verify`` re-hashes (``pipeline.io.cache_admin``).
A stage that declares ``size_hint`` (bytes it is about to write) stops with one line when the disk has less free.
"""
from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import json
import os
import shutil
import socket
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.errors import SiamdepthError, warn
from pipeline.io.environment import environment

ENV_CACHE = "SIAMDEPTH_CACHE"
DEFAULT_CACHE = Path("cache")
MANIFEST = "manifest.json"



@dataclass(frozen=True)
class Cache:
    """A cache root: every stage's entries ``<root>/<stage>/<key>/``, its latest pointers and its locks.

    Made once where a run starts (``Cache.resolve``: the CLI's ``--cache-dir``, else ``$SIAMDEPTH_CACHE``, else
    ``./cache``), handed to each ``Stage`` and carried in worker payloads as it is (it pickles)."""

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    @classmethod
    def resolve(cls, path: str | Path | None = None) -> Cache:
        """``path`` (``--cache-dir``), else ``$SIAMDEPTH_CACHE``, else ``./cache``."""
        if path is not None:
            return cls(Path(path))
        env = os.environ.get(ENV_CACHE)
        return cls(Path(env) if env else DEFAULT_CACHE)

    def stage_dir(self, stage_name: str) -> Path:
        return self.root / stage_name

    def holds(self, folder: Path) -> bool:
        """Whether ``folder`` lies in this cache root (an entry the cache may quarantine)."""
        return Path(folder).resolve().is_relative_to(self.root.resolve())

    def latest_file(self, stage_name: str, name: str = "latest") -> Path:
        """``<root>/<stage>/<name>.json``: the pointer ``run_stage(..., latest=name)`` writes."""
        return self.root / stage_name / f"{name}.json"

    def write_latest(self, stage_name: str, folder: Path, name: str = "latest") -> None:
        """Point ``<root>/<stage_name>/<name>.json`` at ``folder`` (the stage's folder made where it is not yet)."""
        path = self.latest_file(stage_name, name)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, {"key": Path(folder).name})

    def read_latest(self, stage_name: str, name: str = "latest") -> Path | None:
        """The done folder the pointer ``name`` of ``stage_name`` names, else None (no pointer, or its entry is
        gone, unfinished or damaged: ``usable``)."""
        try:
            key = json.loads(self.latest_file(stage_name, name).read_text())["key"]
        except (OSError, ValueError, KeyError, TypeError):
            return None
        folder = self.root / stage_name / str(key)
        return folder if self.usable(folder) else None

    def usable(self, folder: Path) -> bool:
        """``usable(folder, self)``: a damaged entry in this root is quarantined."""
        return usable(folder, self)


def usable(folder: Path, store: Cache | None = None) -> bool:
    """Whether ``folder`` is a done entry that passes the cheap check (``entry_problem``); a damaged one is
    quarantined (``quarantine``) when it lies in ``store``'s root, else only warned about (a folder the user named
    is never moved), and is not usable."""
    if not is_done(folder):
        return False
    problem = entry_problem(folder)
    if problem is None:
        return True
    if store is not None and store.holds(folder):
        quarantine(folder, problem)
    else:
        warn(f"damaged ({problem}): not used", folder)
    return False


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
        ident = {"size": st.st_size, "sha256": sha256_file(p)}
    if not p.is_dir():  # a folder's mtime does not change when a file inside is rewritten: never memoise it
        _identity_memo[memo_key] = ident
    return ident


def stage_key(stage: str, version: int, params: dict, inputs: dict) -> str:
    """Cache key of a stage run: hash of stage name, version, params and input identities."""
    return hash_obj({"stage": stage, "version": version, "params": params, "inputs": inputs})[:20]


def is_done(folder: Path) -> bool:
    return (folder / MANIFEST).is_file()


QUARANTINE = ".quarantine"
#: free space a stage with a ``size_hint`` leaves on the disk beyond its estimate
FREE_MARGIN = 64 << 20


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


#: sha256 digests computed while a file was written (``note_written``), by resolved path: (size, mtime_ns, digest)
_WRITTEN: dict[str, tuple[int, int, str]] = {}


def note_written(path: Path, digest: str) -> None:
    """Record the sha256 ``digest`` a writer computed of ``path`` as it wrote it (the file now closed), so that
    ``record_files`` takes it instead of reading the file again; valid while the size and mtime stay as now."""
    st = Path(path).stat()
    _WRITTEN[str(Path(path).resolve())] = (st.st_size, st.st_mtime_ns, digest)


def _digest(p: Path, st) -> str:
    known = _WRITTEN.pop(str(p.resolve()), None)
    if known is not None and known[:2] == (st.st_size, st.st_mtime_ns):
        return known[2]
    return sha256_file(p)


def record_files(folder: Path) -> dict[str, dict]:
    """``{relative path: {"size", "sha256"}}`` of every file under ``folder`` but its manifest (what
    ``manifest.json`` records as ``files``); the digest noted while writing (``note_written``) where the file is
    unchanged since, else read."""
    folder = Path(folder)
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.relative_to(folder).as_posix() != MANIFEST:
            st = p.stat()
            out[p.relative_to(folder).as_posix()] = {"size": st.st_size, "sha256": _digest(p, st)}
    return out


def entry_problem(folder: Path, *, full: bool = False) -> str | None:
    """Why the done entry ``folder`` must not be served, None when it may: its manifest unreadable, a recorded
    file missing or of another size (``full``: or of other content, by its sha256). An entry made before files
    were recorded is checked for its declared ``outs``."""
    try:
        m = read_manifest(folder)
    except (OSError, ValueError, UnicodeDecodeError):
        return f"its {MANIFEST} is unreadable (truncated?)"
    if not isinstance(m, dict):
        return f"its {MANIFEST} is not an object"
    files = m.get("files")
    if not isinstance(files, dict):
        missing = [o for o in m.get("outs") or [] if not (folder / o).exists()]
        return f"{missing[0]} is missing" if missing else None
    for rel, want in files.items():
        p = folder / rel
        try:
            size = p.stat().st_size
        except OSError:
            return f"{rel} is missing"
        if size != want.get("size"):
            return f"{rel} has {size} bytes, {want.get('size')} recorded"
        if full and sha256_file(p) != want.get("sha256"):
            return f"{rel} differs from its recorded sha256"
    return None


def quarantine(folder: Path, problem: str) -> Path | None:
    """Move the damaged entry ``folder`` (``<root>/<stage>/<key>``) to ``<root>/.quarantine/<stage>/<key>-<time>``
    with one warning line; None when another process moved it first."""
    folder = Path(folder)
    dest = folder.parent.parent / QUARANTINE / folder.parent.name / f"{folder.name}-{time.strftime('%Y%m%dT%H%M%S')}"
    while dest.exists():
        dest = dest.with_name(dest.name + "x")
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.rename(folder, dest)
    except FileNotFoundError:
        return None
    warn(f"damaged cache entry ({problem}): moved aside to {dest}, not used", folder)
    return dest


def free_bytes(path: Path) -> int:
    """Free bytes on the file system of ``path`` (its nearest existing parent)."""
    path = Path(path)
    while not path.exists() and path != path.parent:
        path = path.parent
    return shutil.disk_usage(path).free


def check_free_space(where: Path, need: int, what: str) -> None:
    """``SiamdepthError`` naming ``where`` when writing about ``need`` bytes would leave under ``FREE_MARGIN``."""
    free = free_bytes(where)
    if need > 0 and free < need + FREE_MARGIN:
        raise SiamdepthError(f"not enough disk space for {what}: about {need / 2**20:.0f} MiB needed, "
                             f"{free / 2**20:.0f} MiB free", where)


def read_manifest(folder: Path) -> dict:
    return json.loads((folder / MANIFEST).read_text())


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file beside it and ``os.replace``."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to ``path`` via a temporary file and ``os.replace``."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True, default=str))


def write_csv_atomic(path: Path, rows: list[dict], fields: tuple[str, ...]) -> None:
    """Write ``rows`` as CSV with the columns ``fields`` (None -> empty; other keys ignored) via a temporary file
    and ``os.replace``."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    os.replace(tmp, path)


@contextlib.contextmanager
def file_lock(lock_path: Path, waiting: str | None = None, *, block: bool = True) -> Iterator[bool]:
    """Exclusive advisory lock (blocks until the other holder is done or dead); ``waiting``: a line printed to
    stderr when another holder makes it wait. ``block=False``: yields False at once, holding nothing, when
    another process holds it (True otherwise, holding it)."""
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if not block:
                yield False
                return
            if waiting:
                print(waiting, file=sys.stderr, flush=True)
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield True
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def entry_lock(folder: Path) -> Path:
    """The lock file ``run_stage`` holds while it checks, reuses or builds the entry ``folder``."""
    return folder.parent / f".{folder.name}.lock"


# ----------------------------------------------------------------------------------------------
# the stage protocol: a declaration and one runner for every stage


@dataclass(frozen=True)
class Stage:
    """A stage run's declaration, DVC-style: what it is, what it reads, how it is set, what it writes.

    ``name`` is the stage (its folder under the cache root), ``version`` is bumped when the stage's code changes
    the meaning of its outputs, ``params`` are the settings that change the result, ``deps`` the identities of
    what it reads (raw files: ``file_identity``; upstream stages: their keys), ``outs`` the files the work must
    leave in its folder; ``size_hint`` the bytes it is about to write (checked against the free space, not
    hashed), ``cache`` the ``Cache`` it lives in (None: a declaration for its key only). The cache key hashes
    name, version, params and deps; nothing else decides reuse.
    """

    name: str
    version: int
    params: dict
    deps: dict
    outs: tuple[str, ...] = ()
    size_hint: int = field(default=0, compare=False)  # bytes the work is about to write (0: not estimated)
    cache: Cache | None = field(default=None, compare=False, kw_only=True)  # where it lives (not hashed)

    def _root(self) -> Path:
        if self.cache is None:
            raise TypeError(f"stage {self.name} was declared without its cache (cache=): it has a key, no folder")
        return self.cache.root

    @property
    def key(self) -> str:
        return stage_key(self.name, self.version, self.params, self.deps)

    @property
    def folder(self) -> Path:
        """``<cache root>/<name>/<key>``: where the finished output lives."""
        return self._root() / self.name / self.key

    @property
    def work_folder(self) -> Path:
        """``<cache root>/<name>/.<key>.work``: where a resumable stage keeps its work in progress."""
        return self._root() / self.name / f".{self.key}.work"

    def manifest(self) -> dict:
        return {"stage": self.name, "version": self.version, "key": self.key, "params": self.params,
                "deps": self.deps, "outs": list(self.outs)}


@dataclass
class StageResult:
    """A finished stage run: its folder, its manifest, and whether an earlier run's output was reused."""

    folder: Path
    manifest: dict
    reused: bool


def run_stage(stage: Stage, work: Callable[[Path, dict], None], *, resume: bool = False,
              latest: str | None = None, lead: bool = True) -> StageResult:
    """Run ``stage`` once: key -> lock -> reuse when done -> work in a temporary folder -> check ``outs`` ->
    ``manifest.json`` written last -> rename into place -> ``latest`` pointer.

    ``work(folder, manifest)`` writes the stage's files into ``folder`` and may add entries to ``manifest``
    (a dict already holding the declaration). When it raises, nothing appears at ``stage.folder``: the
    temporary folder is deleted, or, with ``resume=True``, kept as ``stage.work_folder`` so that the next run
    of the same key continues there (training). ``latest``: a pointer name (``read_latest``) set to this key
    whether the output was built or reused. ``lead=False`` (a non-zero DDP rank) takes no lock and publishes
    nothing: the work runs in ``stage.work_folder`` beside the lead's, which publishes.
    """
    final = stage.folder
    final.parent.mkdir(parents=True, exist_ok=True)
    if not lead:
        if is_done(final) and entry_problem(final) is None:
            return StageResult(final, read_manifest(final), True)
        manifest = stage.manifest()
        stage.work_folder.mkdir(exist_ok=True)
        work(stage.work_folder, manifest)
        return StageResult(final, manifest, False)
    with file_lock(entry_lock(final),
                   waiting=f"waiting for another run of {stage.name} {final.name} (it holds the lock)"):
        if stage.cache.usable(final):
            result = StageResult(final, read_manifest(final), True)
        else:
            result = _build(stage, work, resume)
        if latest is not None:
            stage.cache.write_latest(stage.name, final, latest)
    return result


def _build(stage: Stage, work: Callable[[Path, dict], None], resume: bool) -> StageResult:
    final = stage.folder
    for stale in final.parent.glob(f".{final.name}.tmp-*"):  # leftovers of killed runs (we hold the lock)
        shutil.rmtree(stale, ignore_errors=True)
    if final.exists():  # a folder without manifest: an unfinished leftover
        shutil.rmtree(final)
    check_free_space(final.parent, stage.size_hint, f"{stage.name} {final.name}")
    if resume:
        tmp = stage.work_folder
        tmp.mkdir(exist_ok=True)
    else:
        tmp = final.parent / f".{final.name}.tmp-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
    manifest = stage.manifest()
    try:
        work(tmp, manifest)
        missing = [o for o in stage.outs if not (tmp / o).exists()]
        if missing:
            raise RuntimeError(f"stage {stage.name} did not write {', '.join(missing)}")
        manifest.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%S"))
        manifest.setdefault("environment", environment())  # recorded, never hashed (pipeline.io.environment)
        manifest.setdefault("host", socket.gethostname())
        manifest["files"] = record_files(tmp)
        write_json_atomic(tmp / MANIFEST, manifest)
        os.rename(tmp, final)
    except BaseException:
        if not resume:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    return StageResult(final, manifest, False)



# ----------------------------------------------------------------------------------------------
# user-named output folders (``--out``): refuse someone else's, replace our own atomically


def output_folder(out: str | Path) -> Path:
    """``out`` as a folder, created with its parents where missing; ``SiamdepthError`` naming it when it is a
    file or cannot be created (a parent is a file, no permission)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SiamdepthError("exists and is not a folder", out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SiamdepthError(f"cannot create the output folder ({e.strerror})", out) from None
    return out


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


def link_or_copy(src: str, dst: str) -> None:
    """Hardlink ``src`` to ``dst``; copy it where the file system refuses (another device, no links)."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def export_folder(src: Path, out: Path, owned: Callable[[Path], bool], what: str, marker: str | None = None,
                  marker_body: dict | None = None, *, link: bool = False) -> None:
    """Copy the finished cache folder ``src`` (its files, not its ``manifest.json``) to the user's ``out``:
    refused (``check_replaceable``) when ``out`` holds anything else; written beside ``out`` and swapped in
    (``publish_folder``); ``marker`` (a file name) is written with ``marker_body`` to claim the folder.
    ``link=True`` hardlinks the files instead (one copy on disk for large outputs; a file changed in place
    in ``out`` then changes in the cache entry too), copying only where the file system cannot link."""
    out = Path(out)
    check_replaceable(out, owned, what, marker)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns(MANIFEST),
                        copy_function=link_or_copy if link else shutil.copy2)
        if marker is not None:
            write_json_atomic(tmp / marker, marker_body or {})
        publish_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
