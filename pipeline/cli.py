"""``siamdepth`` command line: one click group, thin commands that call the stages.

Errors a user can cause (``SiamdepthError``) are printed as one line ``error: <file>: <problem>``
with exit code 1; ``--debug`` shows the traceback instead.
"""
from __future__ import annotations

import sys
from pathlib import Path

import click

from .errors import SiamdepthError


def parse_size(value: str | None) -> tuple[int, int] | None:
    """``"192x96"`` -> ``(192, 96)`` (width, height)."""
    if value is None:
        return None
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"'{value}' is not WIDTHxHEIGHT, e.g. 192x96") from None
    if w <= 0 or h <= 0:
        raise click.BadParameter(f"'{value}': width and height must be positive")
    return w, h


class SizeType(click.ParamType):
    name = "WxH"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            return parse_size(value)
        except click.BadParameter as e:
            self.fail(str(e), param, ctx)


SIZE = SizeType()


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Cache root (default ./cache, or $SIAMDEPTH_CACHE).")
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.pass_context
def cli(ctx: click.Context, cache_dir: Path | None, debug: bool) -> None:
    """siamdepth: self-supervised stereo depth for surgical video (Ye et al.), as cached stages.

    \b
    Stages, in order:
      synth    make synthetic stereo surgical recordings with ground truth
      rectify  decode + rectify one recording, to check a calibration
      dataset  ingest (decode, rectify, resize) + sample random pairs into shards
      train    train the Basic or Siamese autoencoder on the shards
      infer    disparity video, per-frame SSIM CSV and summary for recordings
      eval     the paper's Table 2 against ELAS / SGBM / BM on held-out recordings
      bench    speed and memory figures of a stage
    """
    from . import cache

    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    if cache_dir is not None:
        cache.set_cache_root(cache_dir)


# --- synth ------------------------------------------------------------------------------------

# --- rectify ----------------------------------------------------------------------------------

# --- dataset ----------------------------------------------------------------------------------

# --- train ------------------------------------------------------------------------------------

# --- infer ------------------------------------------------------------------------------------

# --- eval -------------------------------------------------------------------------------------

# --- bench ------------------------------------------------------------------------------------
@cli.group()
def bench() -> None:
    """Speed and memory benchmarks (figures measured in one run, printed as ratios)."""


# --- end of commands --------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> None:
    """Console entry point: runs the group, turning ``SiamdepthError`` into one line + exit 1."""
    args = sys.argv[1:] if argv is None else argv
    debug = "--debug" in args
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
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)


if __name__ == "__main__":
    main()
