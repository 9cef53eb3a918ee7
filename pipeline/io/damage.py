"""What a pass over a recording could not deliver, and the one rule for how much loss is accepted.

``Damage`` lists the source frames of a recording's range that could not be decoded (``stereo_io`` readers set
it after a complete pass; ingest's manifest and infer's ``summary.json`` record ``Damage.to_json()`` as
``damaged_frames``). ``check_damage`` is the rule every consumer applies: one warning line with the count and
the ranges, or, above ``max_damaged`` (a fraction of the frames; ``--max-damaged``, default
``DEFAULT_MAX_DAMAGED`` = 5 %), one ``SiamdepthError`` with the figure and how to override (``refuse_damage``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import SiamdepthError, warn

DEFAULT_MAX_DAMAGED = 0.05  # fraction of a recording's frames that may be lost before it is refused
SHOWN_RANGES = 8  # missing ranges written out in a message (the rest summarised)


@dataclass(frozen=True)
class Damage:
    """The source frames of a recording's range that could not be delivered.

    ``expected``: frames in the range (delivered + missing); ``ranges``: the missing source indices as
    inclusive ``[first, last]`` runs, sorted."""

    expected: int
    ranges: tuple[tuple[int, int], ...] = ()

    @classmethod
    def of(cls, expected: int, missing) -> Damage:
        """From the missing indices (any order)."""
        m = np.unique(np.asarray(missing, np.int64))
        if not m.size:
            return cls(int(expected))
        breaks = np.flatnonzero(np.diff(m) != 1)
        firsts, lasts = m[np.r_[0, breaks + 1]], m[np.r_[breaks, m.size - 1]]
        return cls(int(expected), tuple((int(a), int(b)) for a, b in zip(firsts, lasts, strict=True)))

    @classmethod
    def from_json(cls, d: dict | None, expected: int) -> Damage:
        """From ``to_json()``; ``None`` (an entry written for an undamaged recording) is no damage."""
        if not d:
            return cls(int(expected))
        return cls(int(d["expected"]), tuple((int(a), int(b)) for a, b in d["ranges"]))

    @property
    def count(self) -> int:
        return sum(b - a + 1 for a, b in self.ranges)

    def to_json(self) -> dict:
        """``{"count", "expected", "ranges": [[first, last], ...]}`` (inclusive source indices)."""
        return {"count": self.count, "expected": self.expected, "ranges": [list(r) for r in self.ranges]}

    def describe(self) -> str:
        """``"24-34, 61"`` (the first ``SHOWN_RANGES`` runs, then how many more)."""
        shown = [f"{a}" if a == b else f"{a}-{b}" for a, b in self.ranges[:SHOWN_RANGES]]
        more = len(self.ranges) - SHOWN_RANGES
        return ", ".join(shown) + (f" and {more} more ranges" if more > 0 else "")


def refuse_damage(damage: Damage | None, max_damaged: float, path: str | Path) -> None:
    """Raise ``SiamdepthError`` when more than ``max_damaged`` (a fraction) of the expected frames are
    missing, with the figure and how to override."""
    if damage is None or damage.count <= max_damaged * damage.expected:
        return
    frac = damage.count / max(damage.expected, 1)
    need = math.ceil(frac * 100) / 100
    raise SiamdepthError(f"{_lost(damage)}, more than --max-damaged {max_damaged:g}; to use the "
                         f"{damage.expected - damage.count} readable frames pass --max-damaged {need:g} "
                         "(or set frame_range to an intact part)", path)


def check_damage(damage: Damage | None, max_damaged: float, path: str | Path) -> None:
    """``refuse_damage``, else one warning line (count and ranges) when frames are missing."""
    refuse_damage(damage, max_damaged, path)
    if damage is not None and damage.count:
        warn(f"{_lost(damage)}; they are skipped and the other frames keep their source numbers", path)


def _lost(damage: Damage) -> str:
    return (f"{damage.count} of {damage.expected} frames ({damage.count / max(damage.expected, 1):.1%}) could "
            f"not be decoded (source frames {damage.describe()})")


__all__ = ["Damage", "check_damage", "refuse_damage", "DEFAULT_MAX_DAMAGED", "SHOWN_RANGES"]
