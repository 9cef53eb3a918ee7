"""``siamdepth eval`` and ``siamdepth eval-seeds``: Table 2 on held-out recordings, and over training seeds
(registered in ``pipeline.cli``; the work is ``pipeline.stages.evaluate`` and ``pipeline.stages.eval_seeds``)."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.cli_options import (
    SIZE,
    adapt_config_of,
    adapt_options,
    command_cache,
    postprocess_config_of,
    postprocess_options,
)


def _eval_options(f):
    """The options ``eval`` and ``eval-seeds`` share: where, what, how, the adaptation and the post-processing."""
    for opt in reversed([
        click.option("--manifest", "manifest_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
                     help="Recording manifest (TOML). Default: data_manifests/synthetic.toml (made by `make synth`)."),
        click.option("--split", type=click.Choice(["test", "val", "train"]), default="test", show_default=True,
                     help="Which recordings of the manifest to evaluate on."),
        click.option("--methods", default="ELAS,SGBM,BM,nets,GT", show_default=True,
                     help="Comma-separated methods: ELAS, SGBM, BM, nets (= every network), GT (the ground truth "
                          "itself as a reference row, where every test recording has it)."),
        click.option("--max-frames", type=click.IntRange(min=1), default=None,
                     help="Evaluate at most N frames in total (after --stride) [default: all]."),
        click.option("--stride", type=click.IntRange(min=1), default=1, show_default=True,
                     help="Use frames 0, S, 2S, ... of each recording."),
        click.option("--size", type=SIZE, default=None,
                     help="Evaluation size WxH [default: the checkpoints' training size, else 192x96]."),
        click.option("--device", default=None,
                     help="torch device for the networks and SSIM [default: cuda if available]."),
        click.option("--batch-size", type=click.IntRange(min=1), default=8, show_default=True,
                     help="Pairs per network batch (speed is measured with it)."),
        click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
                     help="Output folder (replaced atomically; never one holding other files) [default: "
                          "outputs/eval for the default manifest, outputs/eval-<manifest stem> for any other; "
                          "eval-seeds: that + -seeds; --adapt-seeds: that + -adapt-seeds]."),
        click.option("--adapt", "adapt_flag", is_flag=True,
                     help="Add per network a '+adapt' row (each test recording adapted to itself, `siamdepth "
                          "adapt`) and a '+adapt (held-out block)' row (adapted without its last quarter, measured "
                          "on it)."),
        click.option("--adapt-seeds", metavar="S,S,...",
                     help="With --adapt: adapt each network once per seed (its frame draw) and report the adapted "
                          "rows as mean, std over the runs [default: one adaptation, adapt's seed]."),
        adapt_options(), postprocess_options,
    ]):
        f = opt(f)
    return f


def _eval_opts(o: dict):
    """``evaluate.EvalOptions`` and the parsed methods of the shared options ``o``."""
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.stages import eval_methods, evaluate

    opts = evaluate.EvalOptions(split=o["split"], max_frames=o["max_frames"], stride=o["stride"], size=o["size"],
                                device=o["device"], batch_size=o["batch_size"], post=postprocess_config_of(o),
                                adapt_cfg=adapt_config_of(o) if o["adapt_flag"] else None)
    return opts, eval_methods.parse_methods(o["methods"])


def _print_report(report) -> None:
    click.echo(report.markdown)
    click.echo(str(report.out_dir))


@click.command("eval")
@click.option("--checkpoint", "checkpoints", multiple=True, type=click.Path(dir_okay=False, path_type=Path),
              help="A trained network (best.pt / last.pt); repeat for several (Basic, Siamese, variants).")
@click.option("--latest", "use_latest", is_flag=True,
              help="The latest Basic, Siamese and match training runs' best.pt as the checkpoints (instead of "
                   "--checkpoint).")
@click.option("--seeds", hidden=True, help="Moved: `siamdepth eval-seeds --seeds S,S,...`.")
@_eval_options
def eval_cmd(checkpoints: tuple[Path, ...], use_latest: bool, seeds: str | None, **o) -> None:
    """The paper's Table 2 on held-out recordings: networks vs ELAS / SGBM / BM.

    \b
    Writes table2.md, table2.csv (SSIM of reconstructions; EPE, bad-1/3, depth abs-rel/RMSE and density
    where ground truth exists; frames/s), frames_<method>.csv, ssim_box.png, qualitative.png and eval.json
    into --out (by default outputs/eval for data_manifests/synthetic.toml, outputs/eval-mine for
    --manifest mine.toml). The result is cached: the same recordings, checkpoints and settings again
    measure nothing. Prints the table, then the output folder as the last line. Over training seeds:
    `siamdepth eval-seeds`.
    Examples:
      siamdepth eval --checkpoint basic/best.pt --checkpoint siamese/best.pt
      siamdepth eval --checkpoint siamese/best.pt --methods nets --adapt --adapt-seeds 0,1,2
    """
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.io.manifest import DEFAULT_MANIFEST
    from pipeline.stages import eval_seeds, evaluate

    if seeds is not None:
        raise click.UsageError("training seeds are their own command now: siamdepth eval-seeds --seeds "
                               f"{seeds} [--config NAME ...]")
    if use_latest:
        if checkpoints:
            raise click.UsageError("--latest picks the checkpoints: drop --checkpoint")
        from pipeline.inputs import latest_checkpoints

        checkpoints = tuple(latest_checkpoints(command_cache()))
    opts, methods = _eval_opts(o)
    log = lambda s: click.echo(s, err=True)  # noqa: E731
    if o["adapt_seeds"] is not None:
        req = eval_seeds.SeedsRequest(None, o["adapt_seeds"])
        report = eval_seeds.run_cli(o["manifest_path"], checkpoints, methods, opts, req, out_dir=o["out_dir"],
                                    log=log, store=command_cache())
    else:
        cfg = evaluate.EvalConfig(o["manifest_path"] or DEFAULT_MANIFEST, checkpoints, methods, opts, o["out_dir"])
        report = evaluate.run_eval(cfg, command_cache(), log=log)
    _print_report(report)


@click.command("eval-seeds")
@click.option("--seeds", required=True, metavar="S,S,...",
              help="Train or reuse a run per seed (0,1,2) and --config: mean, std over seeds.")
@click.option("--config", "configs", multiple=True, help="A training config (repeatable; a Siamese one brings its "
              "Basic twin) [default: cpu-match, cpu-default, cpu-default-basic].")
@click.option("--pairs", type=click.IntRange(min=1), help="The dataset's pairs [default: 4000].")
@click.option("--train-manifest", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The manifest whose recordings the runs are trained on [default: --manifest], e.g. "
                   "data_manifests/synthetic.toml to score the synthetic runs on your own test recordings.")
@_eval_options
def eval_seeds_cmd(seeds: str, configs: tuple[str, ...], pairs: int | None, train_manifest: Path | None, **o) -> None:
    """Table 2 over training seeds: a run per seed of each --config (trained or reused), each scored by eval;
    mean and std per method and recording into --out (default outputs/eval-seeds). Prints the table, then the
    output folder.

    \b
    Examples:
      siamdepth eval-seeds --seeds 0,1,2
      siamdepth eval-seeds --seeds 0,1,2 --config cpu-match --methods SGBM,nets --adapt
    """
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.stages import eval_seeds

    opts, methods = _eval_opts(o)
    req = eval_seeds.SeedsRequest(seeds, o["adapt_seeds"], tuple(configs), pairs, train_manifest)
    _print_report(eval_seeds.run_cli(o["manifest_path"], (), methods, opts, req, out_dir=o["out_dir"],
                                     log=lambda s: click.echo(s, err=True), store=command_cache()))
