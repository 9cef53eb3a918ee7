"""Option types and option groups shared by several ``siamdepth`` commands (``pipeline/cli.py``)."""
from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path

import click

from pipeline.errors import SiamdepthError

LAYOUTS = ("side-by-side", "top-bottom", "separate", "interleaved", "frames")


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
    """``WxH`` -> ``(w, h)``; ``word`` (e.g. ``auto``) is also accepted and passed on as is."""

    name = "WxH"

    def __init__(self, word: str | None = None):
        self.word = word
        if word:
            self.name = f"WxH|{word}"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple) or (self.word and value == self.word):
            return value
        try:
            return parse_size(value)
        except click.BadParameter as e:
            self.fail(str(e), param, ctx)


SIZE = SizeType()
SIZE_OR_AUTO = SizeType("auto")
SIZE_OR_NATIVE = SizeType("native")


def engine_options(command):
    """``--engine``, ``--address``, ``--cpus-per-task`` and ``--gpus-per-task`` of a command's --manifest run,
    handed to ``command`` as one ``engine`` (``pipeline.engine.make_engine``)."""

    @functools.wraps(command)
    def run(*args, engine, address, cpus_per_task, gpus_per_task, **kw):
        # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
        from pipeline.engine import make_engine

        if engine != "local" and kw.get("video") is not None:
            raise SiamdepthError(f"--engine {engine} runs the recordings of a --manifest (no VIDEO)")
        return command(*args, engine=make_engine(engine, address=address, cpus_per_task=cpus_per_task,
                                                 gpus_per_task=gpus_per_task), **kw)

    per_task = click.FloatRange(min=0)
    for option in reversed((
        click.option("--engine", type=click.Choice(["local", "ray"]), default="local", show_default=True,
                     help="How a --manifest run processes its recordings: local = one after another here; ray = "
                          "one Ray task per recording on a Ray cluster (pip install 'siamdepth[ray]')."),
        click.option("--address", default=None, metavar="ADDR",
                     help="With --engine ray: an existing Ray cluster, HOST:6379 (`ray start --head` prints it) "
                          "[default: a local cluster sized to this machine]."),
        click.option("--cpus-per-task", type=per_task, default=None, help="With --engine ray: CPUs per recording "
                     "[default: 1]."),
        click.option("--gpus-per-task", type=per_task, default=None, help="With --engine ray: GPUs per recording "
                     "[default: 0]."))):
        run = option(run)
    return run


MAX_DAMAGED = click.option(
    "--max-damaged", type=click.FloatRange(0, 1), default=0.05, show_default=True,
    help="Fraction of a recording's frames that may be lost to damage (skipped, with a warning naming them); "
         "above it the recording is refused.")


def command_cache():
    """The ``pipeline.io.cache.Cache`` this command runs with (made once by the ``siamdepth`` group from
    ``--cache-dir``, ``$SIAMDEPTH_CACHE`` or ``./cache``)."""
    ctx = click.get_current_context().find_root()
    if not isinstance(ctx.obj, dict) or "cache" not in ctx.obj:
        # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
        from pipeline.io.cache import Cache

        return Cache.resolve()
    return ctx.obj["cache"]


def postprocess_options(command):
    """``--fill-occlusions``, ``--refine``, ``--refine-calls``, ``--propagate``: what follows the network (infer,
    eval); build the config with ``postprocess_config_of``."""
    for option in reversed((
        click.option("--fill-occlusions/--no-fill-occlusions", "fill_occlusions", default=True, show_default=True,
                     help="Left-right check the network's two maps and give the pixels one view cannot see "
                          "(occlusions) the background's disparity, as the classical matchers' maps are; "
                          "--no-fill-occlusions: the raw maps."),
        click.option("--refine/--no-refine", "refine", default=True, show_default=True,
                     help="Refine the network's two maps on the image pair itself (OpenCV's variational "
                          "refinement, started from the network's map, then one pass of neighbour propagation) "
                          "before the occlusion fill; --no-refine: the network's own maps."),
        click.option("--refine-calls", "refine_calls", type=int, default=None,
                     help="Solver calls of the refinement (each re-warps by the flow so far) [default: "
                          "models.refine.WARPS, 24]: fewer are faster and less exact (12: half the refinement's cost, "
                          "about +4 % EPE on the validation recordings)."),
        click.option("--propagate/--no-propagate", "propagate", default=True, show_default=True,
                     help="The neighbour propagation after the refinement's solver (each pixel takes the "
                          "photometrically best of its neighbours' disparities)."))):
        command = option(command)
    return command


def postprocess_config_of(kw: dict):
    """The ``models.scoring.PostprocessConfig`` of ``postprocess_options``' values in ``kw`` (taken out of it)."""
    # lazy: models.scoring loads torch, only when a command that scores runs
    from models.refine import MAX_WARPS, WARPS
    from models.scoring import PostprocessConfig

    fill, refine, calls, propagate = (kw.pop(k) for k in ("fill_occlusions", "refine", "refine_calls", "propagate"))
    if calls is not None and not refine:
        raise click.UsageError("--refine-calls asks for a refinement that --no-refine turns off")
    if calls is not None and not 1 <= calls <= MAX_WARPS:
        raise click.BadParameter(f"must be in [1, {MAX_WARPS}], got {calls}", param_hint="'--refine-calls'")
    if not propagate and not refine:
        raise click.UsageError("--no-propagate leaves out a step of the refinement that --no-refine turns off")
    return PostprocessConfig(refine_calls=(WARPS if calls is None else calls) if refine else 0,
                             propagate=propagate and refine, fill=fill)


#: the adaptation's settings every command that adapts takes (``adapt_options``): option name, type, help. The
#: defaults are written out (the CLI does not import the stage); a test checks them against ``AdaptConfig``.
ADAPT_SETTINGS = (
    ("steps", int, "Optimiser steps [default: 800]."),
    ("lr", float, "Adam learning rate [default: 1e-3]."),
    ("lr-schedule", click.Choice(["constant", "cosine"]),
     "constant, or a half cosine from the learning rate to 0 over the steps [default: constant]."),
    ("loss", click.Choice(["plus", "paper"]), "Loss preset [default: plus = SSIM + L1, edge-aware smoothness, 4 scales]."),
    ("batch-size", int, "Pairs per step [default: 4]."),
    ("seed", int, "Seed of the frame draw [default: 0]."),
    ("proxy", click.Choice(["none", "SGBM"]),
     "Proxy labels: also pull the maps towards this classical matcher's left-right-checked disparities, with the "
     "proxy weight [default: none]."),
    ("proxy-weight", float, "Weight of the proxy term (L1 as a fraction of the width) [default: 1.0]."),
)
#: AdaptConfig's field of each setting whose option name is not the field's
_ADAPT_FIELD = {"lr-schedule": "schedule"}


def adapt_options(prefix: str = "adapt-"):
    """The adaptation's settings (``ADAPT_SETTINGS``) as options ``--<prefix><name>`` (``adapt``: no prefix;
    ``infer`` and ``eval``: ``--adapt-steps``, ``--adapt-lr``, ...), each passed as ``adapt_<field>``; build the
    config with ``adapt_config_of``."""
    def decorate(command):
        for name, kind, text in reversed(ADAPT_SETTINGS):
            field = _ADAPT_FIELD.get(name, name.replace("-", "_"))
            text = text if not prefix else f"With --adapt. {text}"
            command = click.option(f"--{prefix}{name}", f"adapt_{field}", type=kind, default=None, help=text)(command)
        return command
    return decorate


def adapt_config_of(kw: dict, **extra):
    """The ``AdaptConfig`` of the ``adapt_<field>`` options in ``kw`` (taken out of it) and ``extra`` fields; unset
    options keep the stage's defaults."""
    names = [_ADAPT_FIELD.get(name, name.replace("-", "_")) for name, _, _ in ADAPT_SETTINGS]
    fields = {f: kw.pop(f"adapt_{f}") for f in names if f"adapt_{f}" in kw}
    steps = fields.pop("steps", None)
    return adapt_config(steps, **fields, **extra)


def input_options(command):
    """``--right``, ``--layout``, ``--calib``, ``--rectified``: how one VIDEO is read (infer, adapt)."""
    for option in reversed((
        click.option("--right", type=click.Path(path_type=Path), default=None,
                     help="Right-view video (layout 'separate') or image folder (layout 'frames')."),
        click.option("--layout", type=click.Choice(LAYOUTS), default=None,
                     help="How the two views are stored [default: side-by-side; separate/frames with --right]."),
        click.option("--calib", "calib_path", type=click.Path(path_type=Path), default=None,
                     help="Calibration (OpenCV YAML/XML or a Hamlyn folder) of VIDEO."),
        click.option("--rectified", is_flag=True, help="VIDEO is already rectified (no calibration)."))):
        command = option(command)
    return command


def adapt_config(steps: int | None = None, **kw):
    """The ``AdaptConfig`` of the command's options (None: the stage's default)."""

    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.stages.adapt import AdaptConfig

    given = {k: v for k, v in (("steps", steps), *kw.items()) if v is not None}
    return replace(AdaptConfig(), **given).validate()
