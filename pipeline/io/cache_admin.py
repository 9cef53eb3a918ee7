"""What ``siamdepth cache ls | du | verify | gc`` does: the cache's entries, their sizes, their dependency graph.

An entry is a done folder ``<root>/<stage>/<key>/`` (``pipeline.io.cache``: ``manifest.json`` written last).
Entry B depends on entry A when B's manifest ``deps`` name A's key or the sha256 of one of A's recorded files
(a checkpoint is named by its hash: the infer and adapt stages' ``checkpoint`` dep is ``best.pt``'s sha256).
A latest pointer (``<root>/<stage>/latest*.json``) names the entry a later command takes by default; ``gc`` keeps
those (``keep_latest``) and the ``--keep`` keys, everything they depend on, transitively, and everything built on
kept entries that no older run of a pointed stage went into (the infer, adapt, eval and score results of the
latest networks), with what those depend on;
it removes the rest (an older training run, its adaptations and results, an older synthetic set). Hidden names under
the root (locks, temporary and work folders of running stages, the quarantine, engine markers) are never touched.
"""
from __future__ import annotations

import json
import shutil
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import SiamdepthError
from pipeline.io import cache


@dataclass
class Entry:
    stage: str
    key: str
    folder: Path
    manifest: dict | None  # None: unreadable
    size: int
    mtime: float
    depends_on: set[str] = field(default_factory=set)  # keys of the entries it depends on

    @property
    def created(self) -> str:
        return (self.manifest or {}).get("created") or time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(self.mtime))

    @property
    def host(self) -> str:
        m = self.manifest or {}
        return m.get("host") or ((m.get("environment") or {}).get("cpu") or {}).get("model") or "?"


def folder_size(folder: Path) -> int:
    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file())


def _strings(obj) -> Iterator[str]:
    if isinstance(obj, str):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _strings(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _strings(v)


def entries(root: Path | None = None, stage: str | None = None) -> list[Entry]:
    """Every entry under ``root`` (default ``cache.Cache.resolve().root``; ``stage``: of that stage only), sorted by stage
    and creation, with ``depends_on`` resolved over all entries (a dependency can live in another stage)."""
    root = Path(root or cache.Cache.resolve().root)
    found: list[Entry] = []
    for stage_dir in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")) \
            if root.is_dir() else []:
        for folder in sorted(p for p in stage_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
            if not cache.is_done(folder):
                continue
            try:
                m = cache.read_manifest(folder)
                m = m if isinstance(m, dict) else None
            except (OSError, ValueError, UnicodeDecodeError):
                m = None
            found.append(Entry(stage_dir.name, folder.name, folder, m, folder_size(folder),
                               (folder / cache.MANIFEST).stat().st_mtime))
    ids = {}
    for e in found:
        ids[e.key] = e.key
        for sha in _file_hashes(e):
            ids.setdefault(sha, e.key)
    for e in found:
        e.depends_on = {ids[s] for s in _strings((e.manifest or {}).get("deps")) if s in ids} - {e.key}
    return sorted((e for e in found if stage is None or e.stage == stage), key=lambda e: (e.stage, e.created))


#: an entry made before manifests recorded their files: its files up to this size are hashed to find who names them
LEGACY_HASH_LIMIT = 32 << 20


def _file_hashes(e: Entry) -> list[str]:
    files = (e.manifest or {}).get("files")
    if isinstance(files, dict):
        return [r["sha256"] for r in files.values() if isinstance(r, dict) and r.get("sha256")]
    return [cache.file_identity(p)["sha256"] for p in sorted(e.folder.rglob("*"))
            if p.is_file() and p.name != cache.MANIFEST and p.stat().st_size <= LEGACY_HASH_LIMIT]


def latest_keys(root: Path | None = None) -> dict[str, str]:
    """``{pointer file (stage/name.json): key}`` of every latest pointer under ``root``."""
    root = Path(root or cache.Cache.resolve().root)
    out = {}
    for f in sorted(root.glob("*/latest*.json")):
        try:
            out[f"{f.parent.name}/{f.name}"] = str(json.loads(f.read_text())["key"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return out


def needed(all_entries: list[Entry], roots: Iterable[str]) -> set[str]:
    """The keys ``roots`` name and every key they depend on, transitively."""
    by_key = {e.key: e for e in all_entries}
    keep, todo = set(), [k for k in roots if k in by_key]
    while todo:
        k = todo.pop()
        if k in keep:
            continue
        keep.add(k)
        todo.extend(by_key[k].depends_on - keep)
    return keep


def dependents(all_entries: list[Entry]) -> dict[str, list[str]]:
    """``{key: [stage/key of the entries that depend on it]}``."""
    out: dict[str, list[str]] = {}
    for e in all_entries:
        for k in e.depends_on:
            out.setdefault(k, []).append(f"{e.stage}/{e.key}")
    return out


def verify(root: Path | None = None, stage: str | None = None, fix: bool = False) -> list[tuple[Entry, str]]:
    """Re-hash every recorded file of every entry (``cache.entry_problem(full=True)``): ``[(entry, problem)]`` of
    those that fail; ``fix``: each of them quarantined (``cache.quarantine``)."""
    bad = []
    for e in entries(root, stage):
        problem = cache.entry_problem(e.folder, full=True)
        if problem is not None:
            bad.append((e, problem))
            if fix:
                cache.quarantine(e.folder, problem)
    return bad


def gc_plan(root: Path | None = None, *, keep_latest: bool = True, keep: Iterable[str] = (),
            older_than_days: float | None = None, now: float | None = None) -> list[Entry]:
    """The entries ``gc`` removes: not needed by a kept root (the latest pointers' entries with ``keep_latest``,
    the ``keep`` keys) and, with ``older_than_days``, made longer ago than that."""
    all_entries = entries(root)
    roots = list(keep) + (list(latest_keys(root).values()) if keep_latest else [])
    kept = needed(all_entries, roots)
    pointed = {p.split("/")[0] for p in latest_keys(root)}  # stages whose current entry a pointer says
    stale = {e.key for e in all_entries if e.stage in pointed and e.key not in kept}  # older runs ...
    while True:  # ... and everything built from them
        more = {e.key for e in all_entries if e.key not in stale and e.depends_on & stale}
        if not more:
            break
        stale |= more
    while True:  # what is built on kept entries and on no older run is the latest runs' own result: kept too
        more = [e.key for e in all_entries if e.key not in kept and e.key not in stale and e.depends_on & kept]
        if not more:
            break
        kept |= needed(all_entries, more)
    now = time.time() if now is None else now
    return [e for e in all_entries if e.key not in kept
            and (older_than_days is None or now - e.mtime > older_than_days * 86400)]


def remove(entry: Entry) -> bool:
    """Delete an entry: renamed to a hidden name first (no reader sees a half-deleted entry), then removed, under
    the entry's stage lock; False (nothing removed) while a running stage holds that lock (it is checking, reusing
    or building the entry)."""
    with cache.file_lock(cache.entry_lock(entry.folder), block=False) as free:
        if not free:
            return False
        gone = entry.folder.parent / f".{entry.folder.name}.gc"
        entry.folder.rename(gone)
    shutil.rmtree(gone, ignore_errors=True)
    return True


def foreign(root: Path) -> list[str]:
    """What under ``root`` no siamdepth stage made (relative paths; [] for a cache root or an absent one): a stage
    folder holds entries (``<key>/manifest.json``), pointers (``*.json``) and hidden names (locks, temporary and
    work folders); the root holds stage folders and hidden names."""
    root = Path(root)
    if not root.exists():
        return []
    if not root.is_dir():
        return ["."]
    out = []
    for top in sorted(root.iterdir()):
        if top.name.startswith("."):
            continue
        if not top.is_dir() or top.is_symlink():
            out.append(top.name)
            continue
        for p in sorted(top.iterdir()):
            ok = (p.name.startswith(".") or (p.is_file() and p.suffix == ".json")
                  or (p.is_dir() and not p.is_symlink() and (p / cache.MANIFEST).is_file()))
            if not ok:
                out.append(f"{top.name}/{p.name}")
    return out


def clear(root: Path) -> int:
    """Remove the whole cache root ``root``, returning the bytes freed; ``SiamdepthError`` naming the first foreign
    file (``foreign``) when it holds anything a stage did not make (nothing is removed then)."""
    root = Path(root)
    alien = foreign(root)
    if alien:
        raise SiamdepthError(f"not removed: it holds {alien[0]}, which no siamdepth stage wrote (is this the cache "
                             f"root?)", root)
    if not root.exists():
        return 0
    size = folder_size(root)
    gone = root.with_name(f".{root.name}.clear-{time.strftime('%Y%m%dT%H%M%S')}")
    root.rename(gone)  # no reader sees a half-removed cache
    shutil.rmtree(gone, ignore_errors=True)
    return size


def human(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


__all__ = ["Entry", "entries", "latest_keys", "needed", "dependents", "verify", "gc_plan", "remove", "human",
           "folder_size"]
