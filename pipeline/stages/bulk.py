"""Running a per-recording stage over a manifest: shards (``--shard K/N``), one row per recording, the table.

A shard is every N-th recording of the manifest sorted by id, starting at K (deterministic, disjoint, together
exactly the manifest); without ``--shard``, RANK / WORLD_SIZE from the environment (torchrun, schedulers).
A recording that fails is reported and skipped: the others still run, and the table ends the run.
"""
from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import SiamdepthError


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


@dataclass
class BulkRow:
    name: str
    status: str  # done | reused | failed
    out: Path | None = None
    frames: int | None = None
    ssim: float | None = None
    error: str | None = None


def run_recordings(recs: list, run_one: Callable[[object], BulkRow], log: Callable[[str], None] = print
                   ) -> list[BulkRow]:
    """``run_one(rec)`` for every recording; a failure becomes a ``failed`` row and the next one runs."""
    rows = []
    for rec in recs:
        try:
            row = run_one(rec)
            log(f"{rec.id}: {row.status} -> {row.out}")
        except SiamdepthError as e:
            row = BulkRow(rec.id, "failed", error=str(e))
            log(f"{rec.id}: failed: {e}")
        except Exception as e:  # noqa: BLE001 - one bad recording must not stop the others
            row = BulkRow(rec.id, "failed", error=f"{type(e).__name__}: {e}")
            log(f"{rec.id}: failed: {type(e).__name__}: {e}")
        rows.append(row)
    return rows


def format_table(rows: list[BulkRow]) -> str:
    """The done / reused / failed table printed at the end of a bulk run."""
    head = ("recording", "status", "frames", "ssim_mean", "output / error")
    body = [(r.name, r.status, "-" if r.frames is None else str(r.frames),
             "-" if r.ssim is None else f"{r.ssim:.4f}", str(r.out) if r.error is None else r.error)
            for r in rows]
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(4)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(x[:4], widths, strict=True)) + "  " + x[4] for x in [head, *body]]
    counts = {s: sum(r.status == s for r in rows) for s in ("done", "reused", "failed")}
    lines.append(f"done {counts['done']}, reused {counts['reused']}, failed {counts['failed']} "
                 f"(of {len(rows)})")
    return "\n".join(lines)


__all__ = ["parse_shard", "shard_recordings", "BulkRow", "run_recordings", "format_table"]
