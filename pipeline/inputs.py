"""Which checkpoint and which input a command works on: the latest training runs' ``best.pt`` (refused when a run
collapsed), a video file with its layout and calibration options or a recording id of a manifest. Shared by the
infer, adapt and eval commands; no stage of its own."""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import SiamdepthError, warn
from pipeline.io import cache, calib, stereo_io
from pipeline.io.manifest import DEFAULT_MANIFEST, Recording, check_files, load_manifest


@dataclass(frozen=True)
class RecordingInput:
    """What ``siamdepth infer`` / ``adapt`` read: ``video`` (a file, or a recording id of ``manifest_path``) with
    ``right``, ``layout``, ``calib`` / ``rectified`` (``resolve_input``); or, with no ``video``, every recording of
    ``manifest_path`` (only ``split``'s, only this ``shard`` "K/N": ``bulk.parse_shard``)."""

    video: str | None = None
    right: Path | None = None
    layout: str | None = None
    calib: Path | None = None
    rectified: bool = False
    manifest_path: Path | None = None
    split: str | None = None
    shard: str | None = None


#: the train stage's "latest" pointers a bare ``siamdepth infer`` reads, in order: (pointer, architecture)
LATEST = (("latest-match", "match"), ("latest-siamese", "siamese"), ("latest-basic", "basic"))
#: frames of a ``--rectified`` input whose feature matches are checked for a vertical offset
RECTIFIED_CHECK_FRAMES = 5


def _latest_best(pointer: str, arch: str, store: cache.Cache) -> Path | None:
    """``best.pt`` of the training run the pointer names, None without one; a run whose manifest says
    ``"collapsed": true`` is refused, naming ``--checkpoint`` as the way to pick another."""
    run = store.read_latest("train", pointer)
    if run is None:
        return None
    where = store.latest_file("train", pointer)
    if cache.read_manifest(run).get("collapsed"):
        raise SiamdepthError(f"the latest {arch} training run (pointer {where}) collapsed to a constant "
                             "disparity map (its manifest.json says \"collapsed\": true); not using it: pass "
                             "--checkpoint FILE to pick another run's best.pt", run)
    best = run / "best.pt"
    if not best.is_file():
        raise SiamdepthError("the latest training run has no best.pt (pass --checkpoint FILE)", run)
    return best


def _no_model(store: cache.Cache) -> SiamdepthError:
    names = " or ".join(f"{p}.json" for p, _ in LATEST)
    return SiamdepthError(f"no trained model found (no {names} pointer in the cache root "
                          f"{store.root.resolve()}: run `make train` there, point --cache-dir or "
                          f"${cache.ENV_CACHE} at the cache that holds your training runs, or pass --checkpoint FILE)",
                          store.root.resolve() / "train")


def resolve_checkpoint(path: str | Path | None, store: cache.Cache) -> tuple[Path, str | None, str | None]:
    """``(checkpoint, why, arch)``: ``path`` as given (``why``, ``arch`` None), or the ``best.pt`` of the latest
    two-view (match) training run (else Siamese, else Basic) with the reason and its architecture. A latest run whose
    manifest says ``"collapsed": true`` is refused, naming ``--checkpoint`` as the way to pick another."""
    if path is not None:
        return Path(path), None, None
    for i, (pointer, arch) in enumerate(LATEST):
        best = _latest_best(pointer, arch, store)
        if best is None:
            continue
        fallback = f", as there is no {' or '.join(a for _, a in LATEST[:i])} run" if i else ""
        return best, f"the latest {arch} training run, pointer {store.latest_file('train', pointer)}{fallback}", arch
    raise _no_model(store)


def latest_checkpoints(store: cache.Cache) -> list[Path]:
    """``best.pt`` of the latest Basic, Siamese and match training runs, those that exist (in that order, as
    Table 2 lists them); ``SiamdepthError`` when there is neither (or one collapsed)."""
    found = [b for p, a in reversed(LATEST) if (b := _latest_best(p, a, store)) is not None]
    if not found:
        raise _no_model(store)
    return found


def resolve_input(video: str, *, right: Path | None, layout: str | None, calib: Path | None,
                  rectified: bool, manifest_path: Path | None) -> Recording:
    """The ``Recording`` to infer: VIDEO as a file (id: its stem, split "test", layout/calibration from the
    options) or a recording id of ``manifest_path`` (or of the default manifest when VIDEO is no file; a missing
    file is named with the recording's id)."""
    path = Path(video)
    if manifest_path is not None or (not path.exists() and DEFAULT_MANIFEST.is_file() and "/" not in video):
        mpath = manifest_path or DEFAULT_MANIFEST
        recs = {r.id: r for r in load_manifest(mpath)}
        if video in recs:
            if layout is not None or calib is not None or rectified or right is not None:
                raise SiamdepthError(f"'{video}' is a recording of the manifest, which gives its layout and "
                                     "calibration: drop --layout/--right/--calib/--rectified", mpath)
            return check_files(recs[video])
        if not path.exists():
            ids = sorted(recs)
            raise SiamdepthError(f"no such file (nor a recording id of the manifest {mpath}: "
                                 f"{', '.join(ids[:6]) + (', ...' if len(ids) > 6 else '') or 'it has none'})", path)
    if not path.exists():
        raise SiamdepthError("file not found", path)
    if rectified == (calib is not None):
        raise SiamdepthError("give exactly one of --calib FILE and --rectified", path)
    if layout is None:
        layout = "side-by-side" if right is None else ("frames" if Path(right).is_dir() else "separate")
    return Recording(id=path.stem if path.is_file() else path.name, layout=layout, video=path, right=right,
                     calibration=calib, rectified=rectified, split="test")


def check_input(rec: Recording) -> None:
    """Open the recording and its calibration once (SiamdepthError for missing / non-video files, a wrong
    layout for the frame size, a calibration of another image size, ...); a layout whose two views do not show one
    scene while the other packing's do (``stereo_io.layout_hint``) and a ``--rectified`` input whose first frames'
    feature matches are vertically offset (``calib.check_rectified``) are warned about."""
    if rec.calibration is None and not rec.rectified:
        raise SiamdepthError("no calibration given and the input is not marked rectified", rec.video)
    with stereo_io.open_source(rec.video, rec.layout, right=rec.right, frame_range=rec.frame_range) as src:
        frames = iter(src)
        first = next(frames, None)
        if first is not None and (hint := stereo_io.layout_hint(*first, rec.layout)):
            warn(hint, rec.video)
            return  # the calibration and rectification checks would only repeat the wrong split's symptoms
        stereo_io.load_rectification(rec.calibration, src.view_size, rectified=rec.rectified, layout=rec.layout)
        if rec.rectified and first is not None:  # a cheap look at a few frames: is it really?
            calib.check_rectified(itertools.chain([first], itertools.islice(frames, RECTIFIED_CHECK_FRAMES - 1)),
                                  rec.video)



__all__ = ["check_input", "LATEST", "RECTIFIED_CHECK_FRAMES", "RecordingInput", "resolve_checkpoint", "latest_checkpoints", "resolve_input"]
