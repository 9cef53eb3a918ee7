"""Running a per-recording stage over a manifest: shards (``--shard K/N``), one row per recording, the table.

A shard is every N-th recording of the manifest sorted by id, starting at K (deterministic, disjoint, together
exactly the manifest); without ``--shard``, RANK / WORLD_SIZE from the environment (torchrun, schedulers).
A recording that fails is reported and skipped: the others still run, and the table ends the run.
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import SiamdepthError
from pipeline.io.manifest import load_manifest, select


def parse_shard(spec: str | None, env: dict | None = None) -> tuple[int, int]:
    """``"K/N"`` (0-based K) -> ``(K, N)``; without a spec, ``RANK``/``WORLD_SIZE`` from the environment
    (torchrun, schedulers), else ``(0, 1)``."""
    env = os.environ if env is None else env
    if spec is None:
        if "WORLD_SIZE" not in env:
            return 0, 1
        try:
            k, n = int(env.get("RANK", 0)), int(env["WORLD_SIZE"])
        except ValueError:
            raise SiamdepthError(f"RANK={env.get('RANK')!r} / WORLD_SIZE={env.get('WORLD_SIZE')!r} are not "
                                 "integers") from None
        where = "RANK/WORLD_SIZE"
    else:
        where = f"--shard {spec}"
        try:
            k, n = (int(x) for x in spec.split("/"))
        except ValueError:
            raise SiamdepthError(f"{where}: expected K/N, e.g. 0/2 (K counts from 0)") from None
    if n < 1 or not 0 <= k < n:
        raise SiamdepthError(f"{where}: need N >= 1 and 0 <= K < N (K counts from 0), got K={k}, N={n}")
    return k, n


def shard_recordings(recs: list, k: int, n: int) -> list:
    """Recordings of shard ``k`` of ``n``: sorted by id, every n-th starting at k."""
    return [r for i, r in enumerate(sorted(recs, key=lambda r: r.id)) if i % n == k]


def manifest_recordings(manifest_path: str | Path, split: str | None = None) -> list:
    """The recordings of a manifest (of ``split``); none is an error."""
    recs = select(load_manifest(manifest_path), split)
    if not recs:
        raise SiamdepthError(f"no recordings{'' if split is None else f' in split {split!r}'}", manifest_path)
    return recs


@dataclass
class BulkRow:
    name: str
    status: str  # done | reused | failed
    out: Path | None = None
    frames: int | None = None
    ssim: float | None = None
    error: str | None = None
    seconds: float | None = None  # wall time of the recording's stage, reuse included
    damaged: int | None = None  # source frames that could not be decoded (skipped)


def run_row(rec, run_one: Callable[[object], BulkRow]) -> BulkRow:
    """``run_one(rec)`` timed (``seconds``); an exception becomes a ``failed`` row naming it."""
    t0 = time.perf_counter()
    try:
        row = run_one(rec)
    except SiamdepthError as e:
        row = BulkRow(rec.id, "failed", error=str(e))
    except Exception as e:  # noqa: BLE001 - one bad recording must not stop the others
        row = BulkRow(rec.id, "failed", error=f"{type(e).__name__}: {e}")
    row.seconds = time.perf_counter() - t0
    return row


def row_line(row: BulkRow) -> str:
    """The line logged when a recording finishes."""
    return f"{row.name}: failed: {row.error}" if row.status == "failed" else f"{row.name}: {row.status} -> {row.out}"


def run_recordings(recs: list, run_one: Callable[[object], BulkRow], log: Callable[[str], None] = print
                   ) -> list[BulkRow]:
    """``run_one(rec)`` for every recording, one after another; a failure becomes a ``failed`` row and the next
    one runs."""
    rows = []
    for rec in recs:
        rows.append(run_row(rec, run_one))
        log(row_line(rows[-1]))
    return rows


def format_table(rows: list[BulkRow]) -> str:
    """The done / reused / failed table printed at the end of a bulk run."""
    head = ("recording", "status", "frames", "damaged", "ssim_mean", "seconds", "frames/s", "output / error")
    body = [(r.name, r.status, "-" if r.frames is None else str(r.frames), "-" if r.damaged is None else str(r.damaged),
             "-" if r.ssim is None else f"{r.ssim:.4f}", "-" if r.seconds is None else f"{r.seconds:.1f}",
             _rate(r), str(r.out) if r.error is None else r.error)
            for r in rows]
    n = len(head) - 1
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(n)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(x[:n], widths, strict=True)) + "  " + x[n] for x in [head, *body]]
    counts = {s: sum(r.status == s for r in rows) for s in ("done", "reused", "failed")}
    lines.append(f"done {counts['done']}, reused {counts['reused']}, failed {counts['failed']} "
                 f"(of {len(rows)})")
    return "\n".join(lines)


def report(rows: list[BulkRow], where: str | Path | None, log: Callable[[str], None] = print) -> int:
    """Log the table; a ``SiamdepthError`` naming the failed recordings when any failed, else exit code 0."""
    log(format_table(rows))
    failed = [r for r in rows if r.status == "failed"]
    if failed:
        raise SiamdepthError(f"{len(failed)} of {len(rows)} recordings failed: {', '.join(r.name for r in failed)}",
                             where)
    return 0


def _rate(r: BulkRow) -> str:
    """Frames per second of a recording this run processed ("-" for a reused or failed one)."""
    if r.status != "done" or not r.frames or not r.seconds:
        return "-"
    return f"{r.frames / r.seconds:.1f}"


__all__ = ["parse_shard", "shard_recordings", "manifest_recordings", "BulkRow", "run_row", "row_line", "run_recordings", "format_table", "report"]
