"""``siamdepth`` command line: one click group, thin commands that call the stages.

Errors a user can cause (``SiamdepthError``) are printed as one line ``error: <file>: <problem>``
with exit code 1; ``--debug`` shows the traceback instead. Usage errors (a missing or unknown option, a bad
value: click's ``UsageError`` / ``BadParameter``) print the same way, ``error: <problem>``, and exit 1 too.
"""
from __future__ import annotations

import json
import os
import sys
from importlib import metadata
from pathlib import Path

import click

from models.stereo import ARCHS
from pipeline.bench import commands as bench_commands
from pipeline.cli_cache import cache_group
from pipeline.cli_calibrate import calibrate as calibrate_command
from pipeline.cli_data import middlebury as middlebury_command
from pipeline.cli_data import synth as synth_command
from pipeline.cli_eval import eval_cmd as eval_command
from pipeline.cli_eval import eval_seeds_cmd as eval_seeds_command
from pipeline.cli_options import (
    LAYOUTS,
    MAX_DAMAGED,
    SIZE,
    SIZE_OR_AUTO,
    SIZE_OR_NATIVE,
    adapt_config_of,
    adapt_options,
    command_cache,
    engine_options,
    input_options,
    postprocess_config_of,
    postprocess_options,
)
from pipeline.errors import SiamdepthError, install_warning_format


def _print_version(ctx: click.Context, _param, value: bool) -> None:
    """``--version``: siamdepth's version, then what its numbers depend on (``pipeline.io.environment``)."""
    if not value or ctx.resilient_parsing:
        return

    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.io import environment

    env = environment.environment()
    try:
        version = metadata.version("siamdepth")
    except metadata.PackageNotFoundError:
        version = "(not installed)"
    click.echo(f"siamdepth {version}")
    libs = ", ".join(f"{k} {v}" for k, v in (env.get("packages") or {}).items() if v)
    click.echo(f"Python {env.get('python', '?')}; {libs}")
    click.echo(f"CPU: {environment.cpu_label()}, {(env.get('cpu') or {}).get('cores')} cores")
    ctx.exit()


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Cache root (default ./cache, or $SIAMDEPTH_CACHE).")
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.option("--version", is_flag=True, expose_value=False, is_eager=True, callback=_print_version,
              help="Print the version, the library versions and the CPU (what the figures depend on), then exit.")
@click.pass_context
def cli(ctx: click.Context, cache_dir: Path | None, debug: bool) -> None:
    """siamdepth: self-supervised stereo depth for surgical video (Ye et al.), as cached stages.

    \b
    Stages, in order:
      synth       make synthetic stereo surgical recordings with ground truth
      calibrate   a stereo calibration from a checkerboard recording
      rectify     decode + rectify one recording, to check a calibration
      dataset     ingest (decode, rectify, resize) + sample random pairs into shards
      train       train a network (two-view match, or the paper's Basic / Siamese) on the shards
      adapt       fine-tune a trained network on one recording by the same loss
      infer       disparity video, per-frame SSIM CSV and summary for recordings
      export-ply  point clouds (PLY, mm) of frames of an infer output
      eval        the paper's Table 2 against ELAS / SGBM / BM on held-out recordings
      eval-seeds  Table 2 over training seeds: mean and std of runs trained per seed
      middlebury  a real stereo clip with ground truth, for eval
      bench       speed and memory figures of a stage
      cache       list, size, verify and prune the cache
      demo        the whole chain on the synthetic default
    """
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.io import cache

    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    ctx.obj["cache"] = cache.Cache.resolve(cache_dir)


# --- synth, middlebury (pipeline/cli_data.py) ------------------------------------------------
cli.add_command(synth_command)
cli.add_command(middlebury_command)


# --- rectify ----------------------------------------------------------------------------------
@cli.command()
@click.argument("video", type=click.Path(path_type=Path))
@click.option("--right", type=click.Path(path_type=Path), default=None,
              help="Right-view video (layout 'separate') or image folder (layout 'frames').")
@click.option("--layout", required=True, type=click.Choice(LAYOUTS),
              help="How the two views are stored: side-by-side (left | right), top-bottom (left on top), "
                   "separate (two videos), interleaved (even rows left, odd rows right), frames (two image "
                   "folders).")
@click.option("--calib", "calib_path", type=click.Path(path_type=Path), default=None,
              help="Calibration: OpenCV YAML/XML (M1 D1 M2 D2 R T or K1 D1 K2 D2 R T) or a folder with the "
                   "Hamlyn text files.")
@click.option("--rectified", is_flag=True, help="The video is already rectified (no calibration).")
@click.option("--size", type=SIZE, default=None, help="Resize the rectified views to WxH (default: full size).")
@click.option("--frames", "frame_range", type=(int, int), default=None, metavar="START STOP",
              help="Only frames [START, STOP).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder: left.mkv, right.mkv (lossless), rectification.json, preview.png.")
def rectify(video: Path, right: Path | None, layout: str, calib_path: Path | None, rectified: bool,
            size: tuple[int, int] | None, frame_range: tuple[int, int] | None, out_dir: Path) -> None:
    """Rectify one stereo recording into lossless videos and a preview, to check a calibration.

    \b
    Example:
      siamdepth rectify stereo.mp4 --layout top-bottom --calib calib.yaml --out rect/
    Open rect/preview.png: a point must lie on the same horizontal line in both views.
    """
    if rectified == (calib_path is not None):
        raise click.UsageError("give exactly one of --calib FILE and --rectified")
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.stages.rectify import run_rectify

    out = run_rectify(video, right, layout, calib_path, rectified, size, out_dir, frame_range=frame_range)

    rec = json.loads((out / "rectification.json").read_text())
    geo = (f"focal {rec['focal_px']:.2f} px, baseline {rec['baseline_mm']:.3f} mm"
           if rec.get("focal_px") is not None else "input already rectified")
    click.echo(f"rectified {rec['frames']} frames at {rec['image_size'][0]}x{rec['image_size'][1]} ({geo})")
    click.echo(str(out))


# --- calibrate (pipeline/cli_calibrate.py) ------------------------------------------------------
cli.add_command(calibrate_command)


# --- dataset ----------------------------------------------------------------------------------
@cli.command()
@click.option("--manifest", "manifest_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Recording manifest (TOML). Default: data_manifests/synthetic.toml (made by `make synth`).")
@click.option("--pairs", type=click.IntRange(min=1), default=4000, show_default=True,
              help="Training pairs to sample (the paper: 20,000 from 11 videos). More than 20 per training "
                   "frame only repeats them: a warning says so.")
@click.option("--size", type=SIZE, default="192x96", show_default=True, help="Training size WxH.")
@click.option("--seed", type=int, default=0, show_default=True, help="Sampling seed.")
@click.option("--val-pairs", type=click.IntRange(min=0), default=None,
              help="Validation pairs held out of the training shards [default: max(64, 5% of pairs)].")
@MAX_DAMAGED
@engine_options
def dataset(manifest_path: Path | None, pairs: int, size: tuple[int, int], seed: int,
            val_pairs: int | None, max_damaged: float, engine) -> None:
    """Ingest (decode, rectify, resize) every recording, then sample random pairs into shards.

    Prints the dataset folder as the last line. Identical reruns reuse the cache.
    """
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.io.manifest import DEFAULT_MANIFEST
    from pipeline.stages import sample

    if manifest_path is None:
        manifest_path = DEFAULT_MANIFEST
        if not manifest_path.is_file():
            raise SiamdepthError(f"default manifest not found ({sample.SYNTH_HINT}, or pass --manifest)",
                                 manifest_path)
    cfg = sample.DatasetConfig(manifest_path, pairs, size, seed, val_pairs, max_damaged)
    folder = sample.run(cfg, command_cache(), log=click.echo, engine=engine)
    click.echo(str(folder))


# --- train ------------------------------------------------------------------------------------
@cli.command()
@click.option("--dataset", "dataset_dir", type=click.Path(path_type=Path), default=None,
              help="Dataset folder (default: the most recent `siamdepth dataset` output).")
@click.option("--config", "config_name", default="cpu-default", show_default=True,
              help="Training config: a preset name in pipeline/configs/ (paper-siamese, paper-basic, "
                   "cpu-default, cpu-default-basic) or a JSON file.")
@click.option("--arch", type=click.Choice(list(ARCHS)), default=None,
              help="Override the architecture (match: the two-view network; siamese, basic: the paper's).")
@click.option("--preset", type=click.Choice(["paper", "plus"]), default=None, help="Override the loss preset.")
@click.option("--width", type=float, default=None, help="Override the channel width multiplier.")
@click.option("--epochs", type=int, default=None, help="Override the number of epochs.")
@click.option("--batch-size", type=int, default=None, help="Override the GLOBAL batch size (split over ranks).")
@click.option("--lr", type=float, default=None, help="Override the initial learning rate.")
@click.option("--steps-per-epoch", type=int, default=None, help="Override the cap on steps per epoch.")
@click.option("--seed", type=int, default=None, help="Override the seed.")
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default=None,
              help="Override the network's precision (auto: bf16 where the device has it).")
@click.option("--num-workers", type=int, default=None, help="DataLoader workers (does not change the result).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override any config field on top of --config (repeatable): KEY is a field or section.field "
                   "(epochs=1, optim.lr=3e-4, model.width=0.25), VALUE is read as JSON, else as a string. The "
                   "flags above win over --set.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run of this configuration from its last.pt.")
def train(dataset_dir, config_name, arch, preset, width, epochs, batch_size, lr, steps_per_epoch, seed,
          precision, num_workers, sets, resume):
    """Train a network (two-view match, or the paper's Basic / Siamese); prints the run folder (a cache entry).

    Works as is under `torchrun --nproc_per_node=N -m pipeline.cli train ...` (DDP; --batch-size stays
    the global batch). Running the same command again reuses the finished run ("already trained").

    \b
    A --config JSON file may be partial: missing fields come from the preset
    its "base" names, else from cpu-default; a section given in part keeps the
    base's other fields. For example, cpu-default for 20 steps:
      {"epochs": 1, "steps_per_epoch": 20}
    and the paper's Siamese schedule at half width:
      {"base": "paper-siamese", "model": {"width": 0.5}}
    Fields: model (arch, width, max_disp), loss (preset paper|plus and the
    LossConfig weights), optim (lr, lr_step, lr_gamma, weight_decay), augment,
    eval, epochs, batch_size, size, steps_per_epoch, seed, num_workers, sync_bn,
    precision (see pipeline/config.py). A run's config.json is a complete config.
    The same without a file: --config cpu-default --set epochs=1 --set steps_per_epoch=20.
    """

    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.config import load_config, parse_sets
    from pipeline.stages import train as train_stage

    cfg = load_config(config_name, sets=parse_sets(sets), arch=arch, preset=preset, width=width, epochs=epochs,
                      batch_size=batch_size, lr=lr, steps_per_epoch=steps_per_epoch, seed=seed,
                      precision=precision, num_workers=num_workers)
    folder = train_stage.run(cfg, command_cache(), dataset=dataset_dir, resume=resume)
    if int(os.environ.get("RANK", "0")) == 0:
        click.echo(str(folder))


# --- infer ------------------------------------------------------------------------------------
@cli.command()
@click.argument("video", required=False)
@input_options
@click.option("--checkpoint", type=click.Path(path_type=Path), default=None,
              help="Trained checkpoint (.pt) [default: best.pt of the latest match training run, else Siamese, "
                   "else Basic; a run that collapsed to a constant map is refused].")
@click.option("--method", type=click.Choice(["SGBM", "ELAS", "BM"]), default=None,
              help="A classical matcher instead of a network, through the same pipeline and outputs (its maps "
                   "left-right checked and filled as in Table 2) [default: a network].")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder [default: outputs/<recording>]; with --manifest: the parent of one folder "
                   "per recording [default: outputs/]. One holding the result of another checkpoint or "
                   "settings is refused unless --overwrite.")
@click.option("--overwrite", is_flag=True,
              help="Replace an earlier infer result of another checkpoint or settings in --out.")
@click.option("--batch-size", type=click.IntRange(min=1), default=8, show_default=True,
              help="Stereo frames per network batch.")
@click.option("--save-raw", is_flag=True,
              help="Also write the raw disparity (float16, network pixels) and depth (mm) per frame.")
@click.option("--save-frames", "save_frames", default=None, metavar="N|all",
              help="Also write per-frame files of N evenly spaced frames (or all): disparity/NNNNNN.png (16-bit, "
                   "x256, KITTI), depth/NNNNNN.tiff (float32 mm, SCARED; with a calibration), "
                   "confidence/NNNNNN.png (8-bit, 0 = occluded or unreliable).")
@click.option("--size", type=SIZE_OR_AUTO, default=None,
              help="Network input size WxH (multiples of 32), or auto: the checkpoint's training width and the "
                   "input's aspect (height rounded to 32) [default: the checkpoint's training size; a warning "
                   "says when that changes the aspect by over 10%].")
@click.option("--output-size", "output_size", type=SIZE_OR_NATIVE, default="native", show_default=True,
              help="Size WxH of the maps written (video, previews, per-frame files, point clouds), at most the rectified "
                   "view's; native: the rectified view's size, scaled to at most 1280 px wide. The network runs "
                   "at --size; its maps are upsampled.")
@click.option("--manifest", "manifest_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Recording manifest (TOML): without VIDEO, infer every recording; with VIDEO = an id, that one.")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default=None,
              help="With --manifest: only the recordings of this split.")
@click.option("--shard", default=None, metavar="K/N",
              help="With --manifest: only shard K of N (K from 0; recordings sorted by id, every N-th). "
                   "Default: RANK/WORLD_SIZE from the environment (torchrun, schedulers), else all.")
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default="auto", show_default=True,
              help="Network precision: auto = bf16 autocast where the CPU/GPU has bf16, else fp32.")
@click.option("--device", default=None, help="torch device [default: cuda if available, else cpu].")
@click.option("--adapt", "adapt_flag", is_flag=True,
              help="First adapt the network to each recording by the self-supervised loss (siamdepth adapt, "
                   "cached), then infer with the adapted weights.")
@adapt_options()
@postprocess_options
@MAX_DAMAGED
@engine_options
def infer(video, right, layout, calib_path, rectified, checkpoint, method, out_dir, overwrite, batch_size, save_raw,
          save_frames, size, output_size, manifest_path, split, shard, precision, device, adapt_flag,
          max_damaged, engine, **kw):
    """Disparity video, per-frame SSIM CSV and summary of a stereo recording (or of a whole manifest).

    \b
    Examples:
      siamdepth infer stereo.mp4 --calib calib.yaml                 # outputs/stereo/
      siamdepth infer stereo.mp4 --calib calib.yaml --method SGBM   # OpenCV's SGBM instead of a network
      siamdepth infer synth03 --manifest data_manifests/synthetic.toml
      siamdepth infer --manifest data_manifests/synthetic.toml --split test
      siamdepth infer --manifest m.toml --shard 0/2     # and --shard 1/2 on a second machine
      siamdepth infer --manifest m.toml --engine ray    # one Ray task per recording
    Writes disparity.mp4 (rectified left | colour-mapped disparity, bright = near), ssim.csv (one row
    per frame), summary.json (mean/std SSIM = the paper's Table 2 figures), ssim.png, preview.png.
    Identical reruns reuse the cached result. A manifest run ends with a done/reused/failed table and
    exits non-zero if any recording failed.
    """
    frames_n = 0
    if save_frames is not None:
        try:
            frames_n = -1 if save_frames == "all" else int(save_frames)
        except ValueError:
            frames_n = 0
        if frames_n == 0 or frames_n < -1:
            raise SiamdepthError(f"--save-frames takes a number of frames (>= 1) or 'all', got {save_frames!r}")
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.inputs import RecordingInput
    from pipeline.stages import infer as infer_stage

    opts = infer_stage.InferOptions(size=size, output_size=output_size, batch_size=batch_size, save_raw=save_raw,
                                    save_frames=frames_n, device=device, precision=precision, overwrite=overwrite,
                                    max_damaged=max_damaged, post=postprocess_config_of(kw))
    inp = RecordingInput(video, right, layout, calib_path, rectified, manifest_path, split, shard)
    cfg = infer_stage.InferConfig(inp, opts, checkpoint, method, out_dir,
                                  adapt_config_of(kw, precision=precision) if adapt_flag else None)
    infer_stage.run(cfg, command_cache(), engine=engine, log=click.echo)


@cli.command("export-ply")
@click.argument("out_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--frames", required=True, metavar="F,F,...",
              help="Source frame numbers (ssim.csv's frame column), e.g. 0,150,299.")
def export_ply(out_dir, frames):
    """Coloured point clouds (binary PLY, mm, rectified left camera) of frames of an infer output made with
    --save-raw and a calibration: OUT_DIR/points/NNNNNN.ply, the pixels failing the left-right check left out.
    They open in MeshLab, Open3D or CloudCompare."""
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.stages.export_ply import export_ply as run

    try:
        numbers = [int(x) for x in frames.split(",") if x.strip()]
    except ValueError:
        raise SiamdepthError(f"--frames must be comma-separated frame numbers, got {frames!r}") from None
    run(out_dir, numbers, log=click.echo)


@cli.command()
@click.argument("video", required=False)
@input_options
@click.option("--manifest", "manifest_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Manifest in which VIDEO is a recording id [default: data_manifests/synthetic.toml]; "
                   "without VIDEO, adapt to every recording of it.")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default=None,
              help="With --manifest and no VIDEO: only the recordings of this split.")
@click.option("--checkpoint", type=click.Path(path_type=Path), default=None,
              help="Base network [default: the latest match training run, else Siamese, else Basic].")
@adapt_options("")
@click.option("--holdout", type=float, default=None,
              help="Keep the trailing fraction F in (0, 0.5] of the frames out of adaptation, for measurement "
                   "only [default: 0, adapt on every frame].")
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default=None,
              help="Network precision [default: auto].")
@click.option("--device", default=None, help="torch device [default: cuda if available, else cpu].")
@engine_options
def adapt(video, right, layout, calib_path, rectified, manifest_path, split, checkpoint, holdout, precision, device,
          engine, **adapt_kw):
    """Fine-tune a trained network on one recording by the paper's self-supervised loss (no labels).

    \b
    Examples:
      siamdepth adapt stereo.mp4 --calib calib.yaml
      siamdepth adapt synth08 --holdout 0.25        # measure on the last quarter, never trained on
      siamdepth adapt --manifest m.toml --split test [--engine ray]   # every recording, then a table
    Writes a cached run folder (config.json naming the base checkpoint, metrics.csv, loss.png, best.pt,
    last.pt) and prints it as the last line; `siamdepth infer VIDEO --adapt` adapts, then infers.
    Identical reruns reuse it; a killed run resumes.
    """
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.inputs import RecordingInput
    from pipeline.stages import adapt_bulk

    inp = RecordingInput(video, right, layout, calib_path, rectified, manifest_path, split)
    job = adapt_bulk.AdaptJob(inp, adapt_config_of(adapt_kw, holdout=holdout, precision=precision), checkpoint,
                              device)
    folder = adapt_bulk.run(job, command_cache(), engine=engine, log=click.echo)
    if video is not None:
        click.echo(str(folder))


# --- eval, eval-seeds (pipeline/cli_eval.py) ---------------------------------------------------
cli.add_command(eval_command)
cli.add_command(eval_seeds_command)


# --- demo -------------------------------------------------------------------------------------
@cli.command()
@click.option("--pairs", type=click.IntRange(min=1), default=None,
              help="Training pairs to sample [default: 4000; the synthetic set has ~2,400 training frames].")
def demo(pairs: int | None) -> None:
    """The whole chain on the embedded synthetic default (what `make demo` runs).

    synth -> dataset -> train Basic, Siamese, match (cpu-default-basic, cpu-default, cpu-match) -> infer
    on the held-out recordings with the match best.pt -> eval (Table 2, printed). Every stage is cached: a
    second run only prints the results.
    """
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline import demo as demo_stage

    res = demo_stage.run(pairs=pairs or demo_stage.DEFAULT_PAIRS, log=lambda s: click.echo(s, err=True),
                         store=command_cache())
    click.echo(res.table)
    click.echo(f"dataset:         {res.dataset}")
    for name, folder in res.runs.items():
        click.echo(f"training run:    {folder}  ({name}: metrics.csv, loss.png, best.pt)")
    for folder in res.infer_outs:
        click.echo(f"inference:       {folder}  (disparity.mp4, ssim.csv, summary.json, ssim.png, preview.png)")
    click.echo(f"evaluation:      {res.eval_out}  (table2.md, table2.csv, ssim_box.png, qualitative.png)")
    click.echo(f"demo finished in {res.seconds / 60:.1f} min")


cli.add_command(bench_commands.bench)
cli.add_command(cache_group)  # siamdepth cache ls | du | verify | gc (pipeline/cli_cache.py)


# --- end of commands --------------------------------------------------------------------------


def _one_line(e: click.ClickException) -> str:
    """A click usage error as one line: its message, and where the command's help is."""
    msg = " ".join(e.format_message().split()).rstrip(".")
    ctx = getattr(e, "ctx", None)
    return f"{msg} (see `{ctx.command_path} --help`)" if ctx is not None else msg


def main(argv: list[str] | None = None) -> None:
    """Console entry point: runs the group, turning ``SiamdepthError`` and click's usage errors into one line
    ``error: <problem>`` + exit 1."""
    args = sys.argv[1:] if argv is None else argv
    debug = "--debug" in args
    install_warning_format()
    try:
        cli.main(args=args, prog_name="siamdepth", standalone_mode=False)
    except SiamdepthError as e:
        if debug:
            raise
        click.echo(f"error: {e}", err=True)
        sys.exit(1)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.exceptions.NoArgsIsHelpError as e:  # a bare `siamdepth` / `siamdepth bench`: the help
        click.echo(e.format_message())
        sys.exit(0)
    except click.ClickException as e:  # usage errors (bad or missing options, bad values): the same one line
        click.echo(f"error: {_one_line(e)}", err=True)
        sys.exit(1)
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)


if __name__ == "__main__":
    main()
