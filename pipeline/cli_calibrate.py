"""``siamdepth calibrate``: a stereo calibration from a checkerboard recording (registered on the group in
``pipeline.cli``; the work is ``pipeline.stages.calibrate``)."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.cli_options import LAYOUTS, SIZE, command_cache

_DISTORTION_MODELS = ("standard", "no-k3", "radial", "rational")  # = pipeline.stages.calibrate.DISTORTION_MODELS


@click.command()
@click.argument("video", type=click.Path(path_type=Path), required=False)
@click.option("--layout", type=click.Choice(LAYOUTS), default=None,
              help="How VIDEO stores the two views [default: side-by-side; separate/frames with --right].")
@click.option("--right", type=click.Path(path_type=Path), default=None,
              help="With VIDEO: the right-view video (separate) or image folder (frames). With --left: the right "
                   "images (a folder or a quoted glob).")
@click.option("--left", type=click.Path(path_type=Path), default=None,
              help="Instead of VIDEO: the left images, a folder or a quoted glob ('cal/left_*.png'), paired with "
                   "--right by sorted file name.")
@click.option("--board", type=SIZE, required=True, metavar="COLSxROWS",
              help="INNER corners of the checkerboard, e.g. 9x6 for a board of 10x7 squares.")
@click.option("--square-mm", type=click.FloatRange(min=0, min_open=True), required=True,
              help="Side of one square in mm (the unit of T and of the baseline).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=Path("calib.yaml"),
              show_default=True,
              help="Calibration to write (OpenCV YAML: M1 D1 M2 D2 R T, image size), with calibration_report.json "
                   "and calibration_preview.png beside it. Existing files are replaced only if siamdepth "
                   "calibrate wrote them.")
@click.option("--every", type=click.IntRange(min=1), default=None,
              help="Look for the board on every N-th frame [default: about 200 frames spread over the recording].")
@click.option("--max-pairs", type=click.IntRange(min=3), default=40, show_default=True,
              help="At most this many pairs are used: the most diverse poses.")
@click.option("--min-pairs", type=click.IntRange(min=3), default=10, show_default=True,
              help="Fewer usable pairs than this is an error.")
@click.option("--distortion", type=click.Choice(_DISTORTION_MODELS), default="standard", show_default=True,
              help="Lens model: standard (k1 k2 p1 p2 k3), no-k3 (k3 = 0; narrow lenses), radial (k1 k2 k3, no "
                   "tangential terms), rational (8 coefficients; wide angle).")
@click.option("--intrinsics", type=click.Choice(["refine", "fixed"]), default="refine", show_default=True,
              help="stereoCalibrate refines each camera's own calibration, or keeps it fixed.")
def calibrate(video: Path | None, layout: str | None, right: Path | None, left: Path | None,
              board: tuple[int, int], square_mm: float, out: Path, every: int | None, max_pairs: int,
              min_pairs: int, distortion: str, intrinsics: str) -> None:
    """Stereo calibration from a recording of a checkerboard (the calibration file --calib reads).

    \b
    Examples:
      siamdepth calibrate board.mp4 --layout top-bottom --board 9x6 --square-mm 2.5 --out rig.yaml
      siamdepth calibrate --left 'cal/left_*.png' --right 'cal/right_*.png' --board 9x6 --square-mm 25
    Move the board through the whole view, tilted in several directions. Then check rig.yaml with
    `siamdepth rectify VIDEO --calib rig.yaml`, and read calibration_report.json (errors, pairs rejected).
    """
    if (video is None) == (left is None):
        raise click.UsageError("give VIDEO (a stereo recording) or --left and --right (image folders or globs)")
    if left is not None and (right is None or layout is not None):
        raise click.UsageError("--left needs --right (and takes no --layout: both are image folders or globs)")
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise click.BadParameter(f"'{out}' must end in .yaml or .yml (an OpenCV YAML calibration)",
                                 param_hint="'--out'")
    if min_pairs > max_pairs:
        raise click.BadParameter(f"{min_pairs} is more than --max-pairs {max_pairs}", param_hint="'--min-pairs'")
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.io.checkerboard import Board
    from pipeline.stages import calibrate as calibrate_stage

    try:
        b = Board(board[0], board[1], square_mm)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="'--board'") from None
    cfg = calibrate_stage.CalibrateConfig(b, every=every, max_pairs=max_pairs, min_pairs=min_pairs,
                                          distortion=distortion, refine_intrinsics=intrinsics == "refine")
    res = calibrate_stage.run_calibrate(cfg, out, video, layout=layout, right=right, left=left,
                                        store=command_cache())
    if res.reused:
        click.echo(f"reused the calibration of the same input and settings ({res.entry})", err=True)
    r = res.report
    click.echo(f"{r['pairs_used']} pairs used of {r['frames_examined']} frames examined; RMS stereo "
               f"{r['rms_px']['stereo']:.3f} px, baseline {r['baseline_mm']:.3f} mm, rectified focal "
               f"{r['rectified_focal_px']:.1f} px, vertical offset median {r['vertical_offset_px']['median']:.3f} px "
               f"(95%: {r['vertical_offset_px']['p95']:.3f})")
    click.echo(str(res.out))
