"""Recording manifests: TOML lists of stereo recordings (``data_manifests/*.toml``).

Format (paths are relative to the manifest file)::

    [[recording]]
    id = "synth00"                 # unique, [A-Za-z0-9_.-]
    layout = "side-by-side"        # side-by-side | top-bottom | separate | interleaved | frames
    video = "../data/synthetic/synth00/stereo.mp4"   # left file/folder for separate/frames
    right = "..."                  # required for separate and frames, forbidden otherwise
    calibration = "calib.yaml"     # OpenCV YAML/XML or a Hamlyn calibration folder ...
    rectified = false              # ... or rectified = true (then no calibration)
    split = "train"                # train | val | test
    frame_range = [0, 300]         # optional [start, stop) in frames
    ground_truth = "gt.npz"        # optional: rectified GT disparity (see pipeline/synth), or a folder of
                                   # per-frame depth TIFFs in mm, SCARED-style (pipeline.stages.ingest)

Splits: ``train`` recordings are sampled into the training shards; ``val`` recordings give the validation
pairs (model selection on unseen scenes; without any, frames of the training recordings are held out);
``test`` recordings are kept whole for evaluation and Table 2.

Layouts: ``side-by-side`` left half | right half; ``top-bottom`` left on top (SCARED);
``separate`` two video files; ``interleaved`` even rows left, odd rows right;
``frames`` two folders of images sorted by name (Hamlyn's ``image01/`` and ``image02/``).
"""
from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import SiamdepthError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

LAYOUTS = ("side-by-side", "top-bottom", "separate", "interleaved", "frames")
SPLITS = ("train", "val", "test")
_KEYS = {"id", "layout", "video", "right", "calibration", "rectified", "split", "frame_range", "ground_truth"}
_ID_RE = re.compile(r"^[A-Za-z0-9_.-]+$")

DEFAULT_MANIFEST = Path("data_manifests/synthetic.toml")


@dataclass(frozen=True)
class Recording:
    """One stereo recording, with paths resolved against the manifest's folder."""

    id: str
    layout: str
    video: Path
    right: Path | None = None
    calibration: Path | None = None
    rectified: bool = False
    split: str = "train"
    frame_range: tuple[int, int] | None = None
    ground_truth: Path | None = None


def _err(path: Path, where: str, msg: str) -> SiamdepthError:
    return SiamdepthError(f"{where}: {msg}", path)


def parse_recording(entry: dict, base: Path, path: Path, where: str) -> Recording:
    """Validate one ``[[recording]]`` table; errors name the file, the entry and the key."""
    if not isinstance(entry, dict):
        raise _err(path, where, "must be a table")
    unknown = sorted(set(entry) - _KEYS)
    if unknown:
        raise _err(path, where, f"unknown key '{unknown[0]}' (allowed: {', '.join(sorted(_KEYS))})")
    for key in ("id", "layout", "video"):
        if key not in entry:
            raise _err(path, where, f"missing key '{key}'")
        if not isinstance(entry[key], str):
            raise _err(path, where, f"key '{key}' must be a string")
    rid = entry["id"]
    where = f"recording '{rid}'"
    if not _ID_RE.match(rid):
        raise _err(path, where, "key 'id' may only hold letters, digits, '_', '.', '-'")
    layout = entry["layout"]
    if layout not in LAYOUTS:
        raise _err(path, where, f"key 'layout': unknown layout '{layout}' (one of {', '.join(LAYOUTS)})")
    needs_right = layout in ("separate", "frames")
    if needs_right and "right" not in entry:
        raise _err(path, where, f"key 'right' is required for layout '{layout}'")
    if not needs_right and "right" in entry:
        raise _err(path, where, f"key 'right' is only for layouts 'separate' and 'frames', not '{layout}'")
    rectified = entry.get("rectified", False)
    if not isinstance(rectified, bool):
        raise _err(path, where, "key 'rectified' must be true or false")
    if rectified and "calibration" in entry:
        raise _err(path, where, "key 'calibration' given with rectified = true: choose one")
    if not rectified and "calibration" not in entry:
        raise _err(path, where, "key 'calibration' is required unless rectified = true")
    split = entry.get("split", "train")
    if split not in SPLITS:
        raise _err(path, where, f"key 'split': '{split}' is not one of {', '.join(SPLITS)}")
    fr = entry.get("frame_range")
    if fr is not None:
        ok = (isinstance(fr, list) and len(fr) == 2 and all(isinstance(x, int) and x >= 0 for x in fr)
              and fr[0] < fr[1])
        if not ok:
            raise _err(path, where, "key 'frame_range' must be [start, stop) with 0 <= start < stop")
        fr = (fr[0], fr[1])

    def p(key: str) -> Path | None:
        if key not in entry:
            return None
        if not isinstance(entry[key], str):
            raise _err(path, where, f"key '{key}' must be a string path")
        return (base / entry[key]).resolve() if not Path(entry[key]).is_absolute() else Path(entry[key])

    return Recording(id=rid, layout=layout, video=p("video"), right=p("right"), calibration=p("calibration"),
                     rectified=rectified, split=split, frame_range=fr, ground_truth=p("ground_truth"))


#: the keys of a recording that name files, in the order ``check_files`` looks at them
FILE_KEYS = ("video", "right", "calibration", "ground_truth")


def check_files(rec: Recording, hint: str | None = None) -> Recording:
    """``rec`` itself, or a SiamdepthError naming its first missing file with the key and the recording id (a
    manifest is read before its files are needed; the stages that open them call this); ``hint`` is appended."""
    for key in FILE_KEYS:
        f = getattr(rec, key)
        if f is not None and not Path(f).exists():
            raise SiamdepthError(f"no such file (key '{key}' of recording '{rec.id}')"
                                 + (f"; {hint}" if hint else ""), f)
    return rec


def load_manifest(path: str | Path) -> list[Recording]:
    """Read and validate a manifest. Raises ``SiamdepthError`` naming file, entry and key."""
    path = Path(path)
    if not path.is_file():
        raise SiamdepthError("manifest not found", path)
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SiamdepthError(f"not valid TOML ({e})", path) from None
    entries = data.get("recording")
    if not isinstance(entries, list) or not entries:
        raise SiamdepthError("no [[recording]] entries", path)
    recs = [parse_recording(e, path.parent, path, f"recording #{i + 1}") for i, e in enumerate(entries)]
    seen: set[str] = set()
    for r in recs:
        if r.id in seen:
            raise SiamdepthError(f"recording '{r.id}': key 'id' is used twice", path)
        seen.add(r.id)
    return recs


def select(recs: list[Recording], split: str | None) -> list[Recording]:
    return [r for r in recs if split is None or r.split == split]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    s = str(v).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{s}"'


def dump_manifest(entries: list[dict], header: str = "") -> str:
    """Serialise manifest entries (dicts of the keys above, paths already relative) as TOML."""
    lines = [f"# {ln}" if ln else "#" for ln in header.splitlines()]
    for e in entries:
        lines += ["", "[[recording]]"] + [f"{k} = {_toml_value(v)}" for k, v in e.items() if v is not None]
    return "\n".join(lines) + "\n"
