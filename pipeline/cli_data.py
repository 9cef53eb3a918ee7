"""``siamdepth synth`` and ``siamdepth middlebury``: the commands that write test data (registered in
``pipeline.cli``; the work is ``pipeline.synth`` and ``pipeline.middlebury``)."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.cli_options import SIZE, command_cache


# --- synth ------------------------------------------------------------------------------------
@click.command()
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Folder to write the recordings and their manifest (synthetic.toml) into "
                   "[default with --default: data/synthetic, where data_manifests/synthetic.toml points].")
@click.option("--default", "use_default", is_flag=True,
              help="The default set (version 5): 8 training recordings, 2 test (synth08 clean, synth10 with "
                   "the in-vivo phenomena at strength) and 3 validation recordings (synth09, 11, 12), 300 frames "
                   "at 25 fps, 384x192 per view, seed 0 (what `make synth` writes into data/synthetic).")
@click.option("--recordings", type=click.IntRange(1, 100), default=None,
              help="Number of recordings (default 13; the test recording comes after the training ones, the "
                   "validation recordings last).")
@click.option("--val-recordings", "val", type=click.IntRange(0, 98), default=None,
              help="How many of them are validation recordings (default 1 where there are at least 3 "
                   "recordings, else 0; --recordings 3 then gives 1 train, 1 test, 1 validation).")
@click.option("--frames", type=click.IntRange(1, 100000), default=None, help="Frames per recording (default 300).")
@click.option("--train-frames", type=click.IntRange(1, 100000), default=None,
              help="Frames per training recording (default: --frames): more, shorter training scenes.")
@click.option("--size", type=SIZE, default=None, help="Size of one view, WxH, even (default 384x192).")
@click.option("--seed", type=int, default=None, help="Random seed (default 0); same seed, same files.")
@click.option("--jobs", type=click.IntRange(1, 64), default=None,
              help="Recordings rendered in parallel processes (default: one per CPU core, at most 8).")
def synth(out: Path | None, use_default: bool, recordings: int | None, frames: int | None, train_frames: int | None,
          size: tuple[int, int] | None, seed: int | None, val: int | None, jobs: int | None) -> None:
    """Write synthetic stereo surgical recordings with ground-truth disparity.

    Each recording gets raw (distorted, unrectified) H.264 video, calib.yaml (OpenCV M1 D1 M2 D2 R T),
    gt_disparity.npz (rectified disparity x64 as uint16, 0 = invalid, with occlusion masks; the file's
    'scale' holds the 64) and scene.json. Training and validation recordings have in-vivo phenomena at
    moderate, varied strength (smoke, motion blur, defocus, low texture, near-lens instruments, flare,
    H.264 compression; docs/synthetic.md); a custom set's test recording is clean. OUT/synthetic.toml
    lists them. Each recording is rendered once into the cache (<cache>/synth/<key>/) and OUT holds
    hardlinks to it; a complete set with the same settings is left
    as it is, and a changed setting renders only the recordings it changes.
    """
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline import synth as synth_stage

    given = {k: v for k, v in (("--recordings", recordings), ("--frames", frames), ("--train-frames", train_frames),
                               ("--size", size), ("--seed", seed), ("--val-recordings", val)) if v is not None}
    if use_default and given:
        raise click.UsageError(f"--default fixes all settings; drop {', '.join(given)}")
    d = synth_stage.DEFAULT
    if out is None:
        if not use_default:
            raise click.UsageError("--out is required unless --default")
        out = synth_stage.DEFAULT_OUT
    try:
        n = recordings or d.recordings
        cfg = d if use_default else synth_stage.SynthConfig(  # the default's explicit splits and levels
            recordings=n, frames=frames or d.frames, size=size or d.size, seed=d.seed if seed is None else seed,
            val=(d.val if n >= d.val + 2 else 0) if val is None else val, train_frames=train_frames)
    except ValueError as e:
        hint = "'--val-recordings'" if "validation" in str(e) else "'--size'"
        raise click.BadParameter(str(e), param_hint=hint) from None
    path, made = synth_stage.generate(cfg, out, jobs=jobs or synth_stage.default_jobs(), store=command_cache())
    if not made:
        click.echo(f"synthetic set already complete in {out} ({cfg.recordings} recordings); nothing to do")
    click.echo(str(path))


# --- middlebury ---------------------------------------------------------------------------------
@click.command()
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Folder to write the clip and its manifest (middlebury.toml) into [default: data/middlebury].")
@click.option("--frames", type=click.IntRange(1, 1000), default=None, help="Frames of the clip [default: 60].")
def middlebury(out: Path | None, frames: int | None) -> None:
    """Write a real stereo clip unlike the training scenes, with ground truth.

    The clip pans over the Middlebury 2014 Motorcycle pair that scikit-image ships (640x320 crops of both
    views at one offset, so each frame's ground truth is the pair's): a rectified image-folder recording
    (left/, right/, gt_disparity.npz) listed as a test recording in OUT/middlebury.toml. Measure the networks,
    their adaptation and the matchers on it with
    `siamdepth eval --manifest data/middlebury/middlebury.toml --adapt` (`make eval-middlebury`).
    """
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline import middlebury as mb

    path, made = mb.generate(out or mb.DEFAULT_OUT, frames or mb.FRAMES, store=command_cache())
    if not made:
        click.echo(f"clip already complete in {path.parent}; nothing to do")
    click.echo(str(path))
