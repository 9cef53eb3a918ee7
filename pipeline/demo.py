"""``siamdepth demo`` / ``make demo``: the whole chain on the embedded synthetic default.

synth (data/synthetic) -> dataset (ingest + shards) -> train Basic, Siamese and the two-view match network
(``cpu-default-basic``, ``cpu-default``, ``cpu-match``) -> infer on the held-out recordings with the match run's
``best.pt``, named explicitly -> eval (Table 2: the matchers and the three networks). The demo adapts no network
(``ADAPT`` None): the match network's training takes the time the Siamese network's four adaptations took, and
adapting the match network gains little on the validation recordings (docs/experiments.md); ``make eval ADAPT=1``
adds the ``+adapt`` rows. Every stage is cached, so a second run only prints the results. Nothing here knows a
path of its own: each stage's public function returns its output folder and this module hands it to the next one.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pipeline import config, synth
from pipeline.checkpoint import load_model
from pipeline.io import cache
from pipeline.io.manifest import DEFAULT_MANIFEST, check_files, load_manifest, select
from pipeline.precision import pick_device
from pipeline.stages import evaluate, infer, sample, train
from pipeline.stages.adapt import AdaptConfig

DEFAULT_PAIRS = 4000  # the synthetic set has ~2,400 training frames; more pairs only repeat them
BASIC, SIAMESE, MATCH = "cpu-default-basic", "cpu-default", "cpu-match"
TRAIN_CONFIGS = (BASIC, SIAMESE, MATCH)  # training order
EVAL_CONFIGS = (MATCH, SIAMESE, BASIC)  # Table 2's network rows, in this order
ADAPT: AdaptConfig | None = None  # an AdaptConfig: the match network adapted to each test recording too
DEMO_POINTER = "latest-demo-{arch}"  # the train stage's pointer to the demo's run of each architecture

Log = Callable[[str], None]


@dataclass
class DemoResult:
    dataset: Path
    runs: dict[str, Path]  # config name -> run folder
    infer_outs: list[Path]  # one folder per held-out recording
    eval_out: Path
    table: str
    seconds: float


def train_runs(dataset: Path, log: Log, store: cache.Cache) -> dict[str, Path]:
    """Train (or reuse) each of ``TRAIN_CONFIGS`` on ``dataset``; config name -> run folder. Each run is also the
    target of the demo's own pointer ``latest-demo-<arch>`` (``DEMO_POINTER``), which a later ``make train`` with
    other settings leaves alone: ``cache gc --keep-latest`` keeps what the demo needs."""
    runs: dict[str, Path] = {}
    for i, name in enumerate(TRAIN_CONFIGS):
        log(f"== 3/5 train ({i + 1}/{len(TRAIN_CONFIGS)}): {name}")
        cfg = config.load_config(name)
        runs[name] = train.main(cfg, dataset, resume=True, store=store)  # a killed demo continues
        store.write_latest(train.STAGE, runs[name], DEMO_POINTER.format(arch=cfg.model.arch))
        log(str(runs[name]))
    return runs


def infer_test(checkpoint: Path, log: Log, store: cache.Cache) -> list[Path]:
    """Infer every held-out (split "test") recording of the default manifest with ``checkpoint``."""
    recs = select(load_manifest(DEFAULT_MANIFEST), "test")
    log(f"== 4/5 infer: {', '.join(r.id for r in recs)} with {checkpoint}")
    lm = load_model(checkpoint, pick_device(), expect_arch="match")
    outs = []
    for rec in recs:
        r = infer.infer_recording(check_files(rec), lm, infer.InferOptions(overwrite=True),  # the demo's own
                                  store=store)
        log(infer.describe(r))
        outs.append(r.out)
    return outs


def run(pairs: int = DEFAULT_PAIRS, seed: int = 0, log: Log = print, store: cache.Cache | None = None) -> DemoResult:
    """The whole chain on the embedded synthetic recordings, every stage through the cache ``store`` (None:
    ``Cache.resolve()``)."""
    t0 = time.time()
    store = store or cache.Cache.resolve()
    log("== 1/5 synth: synthetic stereo surgical recordings")
    manifest_path, made = synth.generate(synth.DEFAULT, synth.DEFAULT_OUT, jobs=synth.default_jobs(), store=store)
    log(f"{'generated' if made else 'reused'} {manifest_path.parent}")

    log("== 2/5 dataset: ingest (decode, rectify, resize) + random pairs into shards")
    dataset = sample.build_dataset(DEFAULT_MANIFEST, pairs=pairs, seed=seed, log=log, store=store)
    log(str(dataset))

    runs = train_runs(dataset, log, store)
    infer_outs = infer_test(runs[MATCH] / "best.pt", log, store)

    log("== 5/5 eval: Table 2 on the held-out recordings")
    cfg = evaluate.EvalConfig(DEFAULT_MANIFEST, [runs[n] / "best.pt" for n in EVAL_CONFIGS], None,
                              evaluate.EvalOptions(adapt_cfg=ADAPT),
                              adapt_checkpoints=[runs[MATCH] / "best.pt"] if ADAPT else None)
    report = evaluate.run_eval(cfg, store, log=log)
    return DemoResult(dataset, runs, infer_outs, report.out_dir, report.markdown, time.time() - t0)
