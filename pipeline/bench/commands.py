"""``siamdepth bench ...``: the benchmark commands (thin: each calls its ``pipeline.bench`` module)."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.cli_options import SIZE, command_cache

#: every bench command's ``--json FILE``
JSON_OPTION = click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
                           help="Also write the figures to this JSON file.")


@click.group()
def bench() -> None:
    """Speed and memory benchmarks (figures measured in one run, printed as ratios)."""


@bench.command("ingest")
@click.option("--frames", type=click.IntRange(min=8), default=200, show_default=True,
              help="Frames in the short clip (the long clip has 4x as many).")
@click.option("--size", type=SIZE, default="192x96", show_default=True, help="Ingest output size WxH.")
@click.option("--clip-size", type=SIZE, default="1280x512", show_default=True,
              help="Side-by-side frame size of the generated clip.")
@JSON_OPTION
def bench_ingest_cmd(frames: int, size: tuple[int, int], clip_size: tuple[int, int],
                     json_path: Path | None) -> None:
    """Bare PyAV decode vs ingest frames/s, and peak memory for a clip and a 4x longer one."""

    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.bench import ingest as bench_ingest

    bench_ingest.main(frames=frames, size=size, clip_size=clip_size, json_path=json_path)


@bench.command("adapt")
@click.option("--frames", type=click.IntRange(min=16), default=120, show_default=True,
              help="Frames of the short clip (the long one has 4x as many).")
@JSON_OPTION
def bench_adapt_cmd(frames: int, json_path: Path | None) -> None:
    """Adapt loop steps/s vs model-only fwd+bwd (ratio), peak memory for a clip and a 4x longer one."""
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.bench import adapt as bench_adapt

    bench_adapt.main(frames=frames, json_path=json_path)


@bench.command("train")
@click.option("--config", "config_name", default="cpu-default", show_default=True,
              help="Training config whose model, batch and size are measured (plus the same at width 1.0).")
@click.option("--dataset", "dataset_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Dataset folder for the loop (default: newest of the right size, else a temporary one).")
@click.option("--steps", type=click.IntRange(min=1), default=10, show_default=True,
              help="Steps per trial for the config's model.")
@click.option("--wide-steps", type=click.IntRange(min=1), default=3, show_default=True,
              help="Steps per trial at width 1.0.")
@click.option("--trials", type=click.IntRange(min=1), default=2, show_default=True,
              help="Alternating trials of each measurement (the best is kept).")
@JSON_OPTION
def bench_train_cmd(config_name, dataset_dir, steps, wide_steps, trials, json_path) -> None:
    """Model-only step vs the real training loop, pairs/s and their ratio (target >= 0.9)."""
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.bench import train as bench_train

    bench_train.main(config=config_name, dataset_dir=dataset_dir, steps=steps, wide_steps=wide_steps,
                     trials=trials, json_path=json_path, store=command_cache())


@bench.command("bulk")
@click.option("--frames", type=click.IntRange(min=16), default=100, show_default=True,
              help="Frames of each of the 4 generated recordings.")
@JSON_OPTION
def bench_bulk_cmd(frames: int, json_path: Path | None) -> None:
    """infer of 4 recordings with the local and the Ray engine: both wall times and their ratio (Ray's overhead)."""
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.bench import bulk as bench_bulk

    bench_bulk.main(frames=frames, json_path=json_path)


@bench.command("infer")
@click.option("--frames", type=click.IntRange(min=16), default=200, show_default=True,
              help="Frames in the short clip (the long clip has 4x as many).")
@click.option("--batch-size", type=click.IntRange(min=1), default=8, show_default=True,
              help="Stereo frames per network batch.")
@click.option("--clip-size", type=SIZE, default="1280x512", show_default=True,
              help="Side-by-side frame size of the generated clip.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the figures to this JSON file (one object per model).")
def bench_infer_cmd(frames: int, batch_size: int, clip_size: tuple[int, int], json_path: Path | None) -> None:
    """Per-stage and end-to-end ms/frame of infer, network-only fps, peak memory (cpu-default, width 1.0, cpu-match
    at 192x96 and 384x192), and SGBM through the same path at both sizes (each network's ratio to it)."""
    # lazy: a command imports what it runs only when it runs, so `siamdepth --help` and the others start quicker
    from pipeline.bench import infer as bench_infer

    bench_infer.main(frames=frames, batch_size=batch_size, clip_size=clip_size, json_path=json_path)
