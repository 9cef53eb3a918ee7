"""``siamdepth demo`` / ``make demo``: the whole chain on the embedded synthetic default.

synth (data/synthetic) -> dataset (ingest + shards) -> train Basic and Siamese (``cpu-default-basic``,
``cpu-default``; the Siamese last, so a bare ``siamdepth infer`` afterwards uses it) -> infer on the
held-out recording -> eval (Table 2). Every stage is cached, so a second run only prints the results. Nothing here knows a path of its own: each stage returns its output
folder and this module hands it to the next one.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pipeline import config, synth
from pipeline.io.manifest import DEFAULT_MANIFEST, load_manifest
from pipeline.stages import evaluate, infer, sample, train

DEFAULT_PAIRS = 4000  # the synthetic set has ~2,400 training frames; more pairs only repeat them
#: trained in this order: the Siamese last, so that it is the newest run, which a bare `siamdepth infer` uses.
TRAIN_CONFIGS = ("cpu-default-basic", "cpu-default")
#: rows of Table 2 / the model of the infer step (first).
EVAL_CONFIGS = ("cpu-default", "cpu-default-basic")


@dataclass
class DemoResult:
    dataset: Path
    runs: dict[str, Path]  # config name -> run folder
    infer_out: Path
    eval_out: Path
    table: str
    seconds: float


def run(pairs: int = DEFAULT_PAIRS, seed: int = 0, log: Callable[[str], None] = print) -> DemoResult:
    t0 = time.time()
    log("== 1/5 synth: synthetic stereo surgical recordings")
    manifest_path, made = synth.generate(synth.DEFAULT, synth.DEFAULT_OUT, jobs=synth.default_jobs())
    log(f"{'generated' if made else 'reused'} {manifest_path.parent}")

    log("== 2/5 dataset: ingest (decode, rectify, resize) + random pairs into shards")
    dataset = sample.build_dataset(DEFAULT_MANIFEST, pairs=pairs, seed=seed, log=log)
    log(str(dataset))

    runs: dict[str, Path] = {}
    for i, name in enumerate(TRAIN_CONFIGS):
        log(f"== 3/5 train ({i + 1}/{len(TRAIN_CONFIGS)}): {name}")
        runs[name] = train.main(config.load_config(name), dataset, resume=True)  # a killed demo continues
        log(str(runs[name]))
    checkpoints = [runs[n] / "best.pt" for n in EVAL_CONFIGS]

    test = [r for r in load_manifest(DEFAULT_MANIFEST) if r.split == "test"]
    log(f"== 4/5 infer: {', '.join(r.id for r in test)} with {checkpoints[0]}")
    code = infer.main(None, manifest_path=DEFAULT_MANIFEST, split="test", checkpoint=checkpoints[0], log=log)
    if code:
        raise SystemExit(code)
    infer_out = infer.DEFAULT_OUT_ROOT / test[0].id

    log("== 5/5 eval: Table 2 on the held-out recording")
    report = evaluate.run_eval(DEFAULT_MANIFEST, "test", checkpoints, log=log)
    return DemoResult(dataset, runs, infer_out, report.out_dir, report.markdown, time.time() - t0)
