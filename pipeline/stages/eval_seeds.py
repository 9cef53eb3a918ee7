"""``siamdepth eval-seeds --seeds 0,1,2`` (and ``eval --adapt --adapt-seeds``): Table 2 over seeds, per test recording.

One seed's Table 2 cannot say whether Siamese beats Basic when seeds spread as wide as the gap between them;
this reports every network's figures as mean and std over seeds. ``run_seeds(...) -> SeedsReport``:

1. the dataset ``siamdepth dataset`` builds (or reuses) for the manifest at the configs' size
   (``sample.build_dataset``, its default sampling seed: one dataset for every seed);
2. per seed and configuration one run, trained or reused: the train stage's entry point ``train.main`` with
   ``seed`` overridden (its cache key includes the seed; seed 0 of the default configs is the demo's run);
3. per seed one ``evaluate.run_eval`` of that seed's networks (``--methods nets``, ``--adapt`` adding its rows),
   the code path of ``siamdepth eval --checkpoint``, and once the classical matchers at the networks' size
   (deterministic: one run is their figure). Every eval is the eval stage's cache entry, so a rerun with the
   same seeds trains nothing and measures nothing.

Adaptation seeds (``--adapt --adapt-seeds 0,1,2``): an adapted network also depends on its adaptation's frame
draw (``AdaptConfig.seed``), and on hard recordings more than on the training seed. With ``adapt_seeds`` every
network is adapted once per adaptation seed (one eval each, the networks' own rows taken from the first: they do
not depend on it), and an adapted row's mean and std are over every (training seed, adaptation seed) run; its
seeds cell names each run as ``T/aA`` (training seed T, adaptation seed A). ``run_adapt_seeds`` does the same
for given checkpoints (``siamdepth eval --checkpoint PT --adapt --adapt-seeds 0,1,2``), no training: the
networks' own rows are then deterministic like the matchers' (seeds ``-``) and the runs are named ``aA``.

Configurations: ``DEFAULT_CONFIGS`` (the demo's match, Siamese and Basic presets) or the given ones; a Siamese config
brings its Basic counterpart (the same config with ``model.arch = "basic"``) unless one with the same cache
key is listed. All must share one training size (one evaluation size).

Per test recording, from each eval's ``frames_<method>.csv``: ``mean_ssim`` is the mean of the recording's
per-image SSIMs of both views (Table 2's pooling, restricted to it); ``epe_px`` and ``bad1_pct`` are
pixel-pooled over its frames, each frame weighted by its number of valid ground-truth pixels (the eval stage's
``metrics.GTAccumulator``), so that on a test split of one recording a seed's row is its Table 2 row. Over
seeds: the mean and the sample standard deviation (``ddof=1``; empty for one seed); the matchers' std is 0.

Files in ``out`` (``default_out``: ``outputs/eval-seeds`` for the default manifest, ``outputs/eval-<stem>-seeds``
for any other; ``run_adapt_seeds``: ``outputs/eval-adapt-seeds``, ...; the single-run ``outputs/eval`` is left
alone)::

    table2_seeds.csv     per method and recording: SEEDS_COLUMNS
    table2_per_seed.csv  per method, seed and recording: PER_SEED_COLUMNS
    table2_seeds.md      the printed table
    table2_seeds.png     per-seed mean SSIM and EPE as boxes over seeds (``plots.plot_over_seeds``)
    seed<k>/, matchers/  each eval's own export (table2.md, frames_<method>.csv, qualitative.png, ...);
                         with adaptation seeds seed<k>-a<j>/ (``run_adapt_seeds``: a<j>/)
"""
from __future__ import annotations

import dataclasses
import math
import re
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from models import scoring
from pipeline import config as config_mod
from pipeline import plots
from pipeline.config import TrainConfig
from pipeline.errors import SiamdepthError
from pipeline.io import cache
from pipeline.io.manifest import DEFAULT_MANIFEST
from pipeline.stages import eval_methods, eval_report, evaluate, sample, train

DEFAULT_CONFIGS = ("cpu-match", "cpu-default", "cpu-default-basic")  # the demo's networks, Table 2's order
SEEDS_CSV, PER_SEED_CSV, SEEDS_MD, SEEDS_PNG = ("table2_seeds.csv", "table2_per_seed.csv", "table2_seeds.md",
                                                "table2_seeds.png")
SEEDS_COLUMNS = ("method", "recording", "seeds", "mean_ssim_mean", "mean_ssim_std", "epe_px_mean", "epe_px_std",
                 "bad1_pct_mean")
PER_SEED_COLUMNS = ("method", "recording", "seed", "config", "mean_ssim", "epe_px", "bad1_pct", "frames",
                    "checkpoint", "adapt_seed")
MATCHERS_DIR = "matchers"
NO_SEED = "-"  # the seed cell of a deterministic row: a matcher's, or given networks' own
WHAT = "a siamdepth eval-seeds / eval --adapt-seeds output"

Log = Callable[[str], None]


def parse_seeds(text: str, option: str = "--seeds") -> list[int]:
    """``"0,1,2"`` -> ``[0, 1, 2]``: a comma list of distinct non-negative integers, else ``SiamdepthError``
    naming ``option``."""
    parts = [p.strip() for p in str(text).split(",")]
    if not all(re.fullmatch(r"\d+", p) for p in parts):
        raise SiamdepthError(f"{option} {text!r}: expected a comma list of non-negative integers, e.g. 0,1,2")
    seeds = [int(p) for p in parts]
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise SiamdepthError(f"{option} {text!r}: seed {repeated[0]} is given more than once")
    return seeds


def default_out(manifest_path: str | Path, over: str = "seeds") -> Path:
    """Beside the single-run eval folder: ``outputs/eval-seeds``, ``outputs/eval-<manifest stem>-seeds``
    (``over="adapt-seeds"``, ``run_adapt_seeds``'s: ``outputs/eval-adapt-seeds``, ...)."""
    single = evaluate.default_out(manifest_path)
    return single.with_name(f"{single.name}-{over}")


def eval_folder(seed: int | str, adapt_seed: int | None) -> str:
    """The folder of one eval in the output: ``seed<T>``, ``seed<T>-a<A>`` with an adaptation seed, ``a<A>`` for
    given checkpoints (no training seed)."""
    if seed == NO_SEED:
        return f"a{adapt_seed}"
    return f"seed{seed}" if adapt_seed is None else f"seed{seed}-a{adapt_seed}"


def run_label(seed: int | str, adapt_seed: int | None) -> str:
    """One run's name in a seeds cell: ``T``, ``T/aA`` with an adaptation seed, ``aA`` without a training seed,
    ``-`` for a deterministic row."""
    if adapt_seed is None:
        return str(seed)
    return f"a{adapt_seed}" if seed == NO_SEED else f"{seed}/a{adapt_seed}"


def _owned(p: Path) -> bool:
    if p.is_symlink():
        return False
    if p.is_dir():  # an "a<k>" folder only with an eval's export in it: a user's own a1/ is not ours
        return (p.name == MATCHERS_DIR or bool(re.fullmatch(r"seed\d+(-a\d+)?", p.name))
                or (bool(re.fullmatch(r"a\d+", p.name)) and (p / evaluate.EVAL_JSON).is_file()))
    return p.is_file() and p.name in (SEEDS_CSV, PER_SEED_CSV, SEEDS_MD, SEEDS_PNG)


def _identity(cfg: TrainConfig) -> dict:
    """What makes two configs one run once the seed is set: the cache key's fields but the seed."""
    return {**cfg.key_params(), "seed": None}


def resolve_configs(names: Sequence[str]) -> list[TrainConfig]:
    """The configs of ``names`` (presets or JSON files), each Siamese one followed by its Basic counterpart
    unless a config with the same cache key is listed; all must share one training size."""
    given = [config_mod.load_config(n) for n in names]
    listed = [_identity(c) for c in given]
    out: list[TrainConfig] = []
    for cfg in given:
        if _identity(cfg) in map(_identity, out):
            continue
        out.append(cfg)
        twin = dataclasses.replace(cfg, name=f"{cfg.name}-basic", model=dataclasses.replace(cfg.model, arch="basic"))
        if cfg.model.arch == "siamese" and _identity(twin) not in listed:
            out.append(twin)
    sizes = sorted({tuple(c.size) for c in out})
    if len(sizes) > 1:
        raise SiamdepthError("the configs train at different sizes (" + ", ".join(f"{w}x{h}" for w, h in sizes) +
                             "); compare them in separate --seeds runs")
    return out


@dataclass
class SeedsReport:
    """A finished ``run_seeds`` / ``run_adapt_seeds``: the output folder, both tables' rows (floats), the printed
    markdown and the training runs (seed -> run folders; empty for given checkpoints)."""

    out_dir: Path
    rows: list[dict]
    per_seed: list[dict]
    markdown: str
    runs: dict[int, list[Path]]  # seed -> run folders, in config order


def train_seeds(manifest_path: Path, configs: list[TrainConfig], seeds: list[int], pairs: int, *,
                progress: bool, log: Log, store: cache.Cache) -> dict[int, list[Path]]:
    """The dataset (built or reused), then one run per seed and config (trained or reused). Neither moves a
    ``latest`` pointer: after an evaluation, ``siamdepth train`` / ``infer`` / ``adapt`` still default to what
    was last trained or sampled by hand (or by ``make demo``)."""
    dataset = sample.build_dataset(manifest_path, pairs=pairs, size=tuple(configs[0].size), progress=progress,
                                   log=log, set_latest=False, store=store)
    log(f"dataset: {dataset}")
    runs: dict[int, list[Path]] = {s: [] for s in seeds}
    with tqdm(total=len(seeds) * len(configs), desc="eval-seeds: runs", unit="run", disable=not progress) as bar:
        for seed in seeds:
            for cfg in configs:
                bar.set_postfix_str(f"{cfg.name} seed {seed}")
                runs[seed].append(train.main(dataclasses.replace(cfg, seed=seed), dataset, resume=True,
                                             progress=progress, set_latest=False, store=store))
                bar.update(1)
    return runs


def _cell(v) -> float:
    return float(v) if v not in (None, "") else math.nan


def valid_counts(rec: evaluate.TestRecording) -> dict[int, int] | None:
    """Frame number (the frames CSV's ``frame``) -> valid left-view GT pixels, for ``rec``'s evaluated frames."""
    if rec.gt_left is None:
        return None
    numbers = rec.numbers if rec.numbers is not None else np.arange(len(rec.frames))
    return {int(numbers[i]): int(np.isfinite(rec.gt_left[i]).sum()) for i in rec.indices}


def recording_figures(frames: list[dict], counts: dict[int, int] | None) -> dict:
    """mean_ssim, epe_px, bad1_pct of one method on one recording from its per-frame rows (module doc)."""
    ssim = [float(f[k]) for f in frames for k in ("ssim_left", "ssim_right")]
    out = {"mean_ssim": float(np.mean(ssim)), "epe_px": math.nan, "bad1_pct": math.nan, "frames": len(frames)}
    if counts is None:
        return out
    w = np.array([counts[int(f["frame"])] for f in frames], np.float64)
    ok = w > 0
    if ok.any():
        for k in ("epe_px", "bad1_pct"):
            v = np.array([_cell(f[k]) for f in frames])
            out[k] = float((v[ok] * w[ok]).sum() / w[ok].sum())
    return out


def recording_rows(report: evaluate.EvalReport, test_set: list[evaluate.TestRecording]) -> list[dict]:
    """One row per measured method (and the ground truth's reference row) of ``report`` and test recording
    (``recording_figures``)."""
    counts = {r.id: valid_counts(r) for r in test_set}
    rows = []
    for row in report.rows:
        if row["source"] not in ("measured", "reference"):  # the ground truth: deterministic, like a matcher
            continue
        frames = eval_report.read_csv(report.folder / eval_report.frames_csv_name(row["method"]))
        for rec in test_set:
            mine = [f for f in frames if f["recording"] == rec.id]
            if mine:
                rows.append({"method": row["method"], "recording": rec.id,
                             **recording_figures(mine, counts[rec.id])})
    return rows


def _mean_std(values: list[float], seeded: bool) -> tuple[float, float]:
    """Over seeds: mean and sample std (NaN for one seed); a matcher's one value with std 0."""
    v = np.asarray(values, np.float64)
    if not seeded:
        return float(v[0]), 0.0
    return float(v.mean()), (float(v.std(ddof=1)) if len(v) > 1 else math.nan)


def summarise(per_seed: list[dict]) -> list[dict]:
    """``per_seed`` rows grouped by (method, recording), in order: mean and std over their seeds."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in per_seed:
        groups.setdefault((r["method"], r["recording"]), []).append(r)
    out = []
    for (method, recording), rows in groups.items():
        runs = [r.get("run", str(r["seed"])) for r in rows]  # run_label; rows built by hand may carry only seed
        seeded = runs[0] != NO_SEED
        (ms, ss), (me, se), (mb, _) = (_mean_std([r[k] for r in rows], seeded)
                                       for k in ("mean_ssim", "epe_px", "bad1_pct"))
        out.append({"method": method, "recording": recording,
                    "seeds": ",".join(runs) if seeded else NO_SEED,
                    "mean_ssim_mean": ms, "mean_ssim_std": ss, "epe_px_mean": me, "epe_px_std": se,
                    "bad1_pct_mean": mb})
    return out


def _num(v: float, digits: int) -> str:
    return f"{v:.{digits}f}" if isinstance(v, float) and math.isfinite(v) else ""


def _pm(mean: float, std: float, digits: int, seeded: bool) -> str:
    m = _num(mean, digits)
    return f"{m} ± {_num(std, digits)}" if m and seeded and math.isfinite(std) else m


def describe_seeds(seeds: list[int] | None, adapt_seeds: list[int] | None) -> str:
    """What a table is over: "training seeds 0, 1, 2", "... and adaptation seeds 0, 1", "adaptation seeds 0, 1"."""
    parts = [f"training seeds {', '.join(map(str, seeds))}"] if seeds else []
    if adapt_seeds:
        parts.append(f"adaptation seeds {', '.join(map(str, adapt_seeds))}")
    return " and ".join(parts)


def format_markdown(rows: list[dict], over: str, networks: str, split: str, runs: str | None = None) -> str:
    """The seeds table as markdown, with a header saying what it is over (``describe_seeds``), of which
    networks (``networks``: the configs, or the checkpoints) and, with adaptation seeds, how the seeds column
    names the runs (``runs``)."""
    spread = (f"mean ± sample std over the runs of each run's figure ({runs})" if runs
              else "mean ± sample std over seeds of each seed's figure")
    lines = [f"# Table 2 over {over} ({split} split, per recording)", "",
             f"{networks}. Networks: {spread}; matchers are deterministic (one run). Mean SSIM: both views "
             "pooled; EPE (px) and bad-1 (%): left view, pixel-pooled, at the evaluation size.", "",
             "| Method | Recording | Seeds | Mean SSIM | EPE (px) | bad-1 % |", "|---|---|---|---|---|---|"]
    for r in rows:
        seeded = r["seeds"] != NO_SEED
        lines.append(f"| {r['method']} | {r['recording']} | {r['seeds']} | "
                     f"{_pm(r['mean_ssim_mean'], r['mean_ssim_std'], 3, seeded)} | "
                     f"{_pm(r['epe_px_mean'], r['epe_px_std'], 2, seeded)} | {_num(r['bad1_pct_mean'], 1)} |")
    return "\n".join(lines) + "\n"


def _csv_rows(rows: list[dict]) -> list[dict]:
    return [{k: (f"{v:.6g}" if math.isfinite(v) else "") if isinstance(v, float) else v for k, v in r.items()}
            for r in rows]


def write_outputs(out: Path, rows: list[dict], per_seed: list[dict], markdown: str,
                  over: str | None = None) -> None:
    """The four files of the module docstring, each written atomically, the seeds table last."""
    out.mkdir(parents=True, exist_ok=True)
    cache.write_csv_atomic(out / PER_SEED_CSV, _csv_rows(per_seed), PER_SEED_COLUMNS)
    tmp = out / f".{SEEDS_MD}.tmp"
    tmp.write_text(markdown)
    tmp.replace(out / SEEDS_MD)
    panels: dict[str, dict[str, list[float]]] = {"mean SSIM": {}, "EPE (px)": {}}
    several = len({r["recording"] for r in per_seed}) > 1
    for r in per_seed:
        label = f"{r['method']}\n{r['recording']}" if several else r["method"]
        panels["mean SSIM"].setdefault(label, []).append(r["mean_ssim"])
        if math.isfinite(r["epe_px"]):
            panels["EPE (px)"].setdefault(label, []).append(r["epe_px"])
    plots.plot_over_seeds(out / SEEDS_PNG, {k: v for k, v in panels.items() if v},
                          title=f"Table 2 figures over {over} (one dot per run)" if over else
                          "Table 2 figures over training seeds (one dot per seed)")
    cache.write_csv_atomic(out / SEEDS_CSV, _csv_rows(rows), SEEDS_COLUMNS)


def network_of(method: str, names: list[str]) -> int:
    """The index in ``names`` (the networks' Table 2 names) of the network a row ``method`` measures: the name
    itself or an adapted row of it (``<name>+adapt``, ``<name>+adapt (held-out block)``)."""
    return next(i for i, n in enumerate(names) if method == n or method.startswith(n + "+"))


class Networks(NamedTuple):
    """One set of networks scored together: their checkpoints, training config names and Table 2 names."""

    ckpts: list[Path]
    config_names: list[str]
    names: list[str]


def score_networks(manifest_path: Path, nets: Networks, seed: int | str, out: Path,
                   test_set: list[evaluate.TestRecording], opts: evaluate.EvalOptions, *,
                   adapt_seeds: list[int] | None = None, log: Log, store: cache.Cache) -> tuple[list[dict], list[str]]:
    """The per-seed rows of one set of networks (``nets``; training seed ``seed`` or ``NO_SEED``): one
    ``evaluate.run_eval`` of them as ``opts`` says, or one per adaptation seed (``adapt_seeds``, which needs
    ``opts.adapt_cfg``; the networks' own rows from the first), and the eval folders written."""
    ckpts, config_names, names = nets
    rows, folders = [], []
    draws: list[int | None] = list(adapt_seeds) if adapt_seeds else [None]
    for k, a in enumerate(draws):
        acfg = opts.adapt_cfg if a is None else dataclasses.replace(opts.adapt_cfg, seed=a)
        folders.append(eval_folder(seed, a))
        cfg = evaluate.EvalConfig(manifest_path, ckpts, ["nets"], dataclasses.replace(opts, adapt_cfg=acfg),
                                  out=out / folders[-1])
        rep = evaluate.run_eval(cfg, store, log=log)
        for r in recording_rows(rep, test_set):
            i = network_of(r["method"], names)
            adapted = r["method"] != names[i]
            if k > 0 and not adapted:  # a network's own rows do not depend on the adaptation seed
                continue
            rows.append({**r, "seed": seed, "adapt_seed": acfg.seed if adapted else NO_SEED,
                         "run": run_label(seed, a if adapted else None), "config": config_names[i],
                         "checkpoint": str(ckpts[i])})
    return rows, folders


def _matcher_rows(manifest_path: Path, matchers: Sequence[str], out: Path, test_set, opts: evaluate.EvalOptions,
                  log: Log, store: cache.Cache) -> list[dict]:
    if not matchers:
        return []
    # the matchers' eval does not depend on the networks' post-processing nor on an adaptation
    opts = dataclasses.replace(opts, post=scoring.POSTPROCESS, adapt_cfg=None)
    rep = evaluate.run_eval(evaluate.EvalConfig(manifest_path, (), list(matchers), opts, out=out / MATCHERS_DIR),
                            store, log=log)
    return [{**r, "seed": NO_SEED, "adapt_seed": NO_SEED, "run": NO_SEED, "config": "", "checkpoint": ""}
            for r in recording_rows(rep, test_set)]


def _finish(out: Path, per_seed: list[dict], folders: list[str], over: str, networks: str, split: str,
            runs: str | None = None) -> tuple[list[dict], str]:
    """Stale eval folders removed, the tables written (``write_outputs``; ``runs``: how the seeds column names
    adaptation runs, None without adaptation seeds): (summary rows, markdown)."""
    for stale in (p for p in out.iterdir() if p.is_dir() and _owned(p) and p.name != MATCHERS_DIR
                  and p.name not in folders):
        shutil.rmtree(stale)
    rows = summarise(per_seed)  # matchers first, as in Table 2
    md = format_markdown(rows, over, networks, split, runs)
    write_outputs(out, rows, per_seed, md, over if runs else None)
    return rows, md


@dataclass(frozen=True)
class Training:
    """How ``run_seeds`` trains its runs: the dataset's ``pairs`` and the ``manifest`` whose recordings they are
    trained on (None: the manifest whose recordings are scored)."""

    pairs: int = sample.DEFAULT_PAIRS
    manifest: str | Path | None = None


def run_seeds(manifest_path: str | Path, seeds: list[int], configs: Sequence[str] = DEFAULT_CONFIGS,
              opts: evaluate.EvalOptions = evaluate.EvalOptions(), *, training: Training = Training(),
              matchers: Sequence[str] = ("ELAS", "SGBM", "BM", "GT"), adapt_seeds: list[int] | None = None,
              out_dir: str | Path | None = None, log: Log | None = None,
              store: cache.Cache | None = None) -> SeedsReport:
    """Train or reuse one run per seed and config (as ``training`` says), evaluate each seed's runs as ``opts``
    says (adapted once per ``adapt_seeds`` with ``opts.adapt_cfg``) and the matchers, write the tables (module
    doc), all through the cache ``store`` (None: ``Cache.resolve()``). ``matchers``: the classical methods to score
    once ([] for none); ``opts.size``: None or the configs' training size."""
    store = store or cache.Cache.resolve()
    pairs, train_manifest = training.pairs, training.manifest
    split, size, progress = opts.split, opts.size, opts.progress
    if adapt_seeds and opts.adapt_cfg is None:
        raise ValueError("adapt_seeds needs an adapt_cfg (the adaptation they repeat)")
    log = log or (lambda s: None)
    manifest_path = Path(manifest_path)
    out = Path(out_dir) if out_dir is not None else default_out(manifest_path)
    cache.check_replaceable(out, _owned, WHAT)  # fail before the work, not after
    cfgs = resolve_configs(configs)
    if size is not None and tuple(size) != tuple(cfgs[0].size):
        raise SiamdepthError(f"--size {size[0]}x{size[1]} differs from the configs' training size "
                             f"{cfgs[0].size[0]}x{cfgs[0].size[1]}")
    size = tuple(cfgs[0].size)
    opts = dataclasses.replace(opts, size=size)

    def load_test_set():
        return evaluate.load_test_set(manifest_path, split, size, opts.stride, opts.max_frames, progress=False,
                                      store=store)

    # another training manifest: the recordings to score are checked before any training; one manifest: the
    # dataset build checks its files first (with the missing-file hint)
    test_set = load_test_set() if train_manifest is not None else None
    runs = train_seeds(Path(train_manifest) if train_manifest is not None else manifest_path, cfgs, seeds, pairs,
                       progress=progress, log=log, store=store)
    test_set = test_set if test_set is not None else load_test_set()
    names = eval_methods.unique_names([eval_methods.network_name(c.to_dict()) for c in cfgs])
    per_seed = _matcher_rows(manifest_path, matchers, out, test_set, opts, log, store)
    folders: list[str] = []
    for seed in seeds:
        log(f"== eval seed {seed}: {', '.join(str(r) for r in runs[seed])}")
        nets = Networks([r / "best.pt" for r in runs[seed]], [c.name for c in cfgs], names)
        rows, written = score_networks(manifest_path, nets, seed, out, test_set, opts, adapt_seeds=adapt_seeds,
                                       log=log, store=store)
        per_seed += rows
        folders += written
    rows, md = _finish(out, per_seed, folders, describe_seeds(seeds, adapt_seeds),
                       f"Configs: {', '.join(c.name for c in cfgs)}", split,
                       "T: training seed, T/aA: adapted with adaptation seed A" if adapt_seeds else None)
    return SeedsReport(out, rows, per_seed, md, runs)


def run_adapt_seeds(manifest_path: str | Path, checkpoints: Sequence[str | Path], adapt_seeds: list[int],
                    opts: evaluate.EvalOptions, *, matchers: Sequence[str] = ("ELAS", "SGBM", "BM", "GT"),
                    out_dir: str | Path | None = None, log: Log | None = None,
                    store: cache.Cache | None = None) -> SeedsReport:
    """Given networks, each adapted once per adaptation seed (``opts.adapt_cfg`` with each of ``adapt_seeds``):
    the networks' own rows and the matchers once, the adapted rows as mean and std over ``adapt_seeds`` (module
    doc). Nothing is trained. ``store``: the cache (None: ``Cache.resolve()``)."""
    store = store or cache.Cache.resolve()
    split = opts.split
    if opts.adapt_cfg is None or not adapt_seeds:
        raise ValueError("run_adapt_seeds needs an adapt_cfg and at least one adaptation seed")
    log = log or (lambda s: None)
    manifest_path = Path(manifest_path)
    out = Path(out_dir) if out_dir is not None else default_out(manifest_path, "adapt-seeds")
    cache.check_replaceable(out, _owned, WHAT)
    ckpts = [Path(c) for c in checkpoints]
    nets = eval_methods.load_networks(ckpts, torch.device("cpu"))  # a bad checkpoint: one line, no work
    size = eval_methods.resolve_size(nets, opts.size)
    opts = dataclasses.replace(opts, size=size)
    test_set = evaluate.load_test_set(manifest_path, split, size, opts.stride, opts.max_frames, progress=False,
                                      store=store)
    per_seed = _matcher_rows(manifest_path, matchers, out, test_set, opts, log, store)
    rows, folders = score_networks(manifest_path, Networks(ckpts, [n.config.get("name", "") for n in nets],
                                                           [n.name for n in nets]), NO_SEED, out, test_set, opts,
                                   adapt_seeds=adapt_seeds, log=log, store=store)
    per_seed += rows
    rows, md = _finish(out, per_seed, folders, describe_seeds(None, adapt_seeds),
                       f"Checkpoints: {', '.join(map(str, ckpts))}", split,
                       "aA: adapted with adaptation seed A; the networks' own rows, like the matchers', are one run")
    return SeedsReport(out, rows, per_seed, md, {})


@dataclass(frozen=True)
class SeedsRequest:
    """``eval``'s options of the runs over seeds, as given: ``--seeds`` and ``--adapt-seeds`` (comma lists, None:
    not given) and, with ``--seeds``, the ``--config`` names, ``--pairs`` and ``--train-manifest``."""

    seeds: str | None = None
    adapt_seeds: str | None = None
    configs: Sequence[str] = ()
    pairs: int | None = None
    train_manifest: Path | None = None


def run_cli(manifest_path: Path | None, checkpoints: Sequence[Path], methods: list[str], opts: evaluate.EvalOptions,
            req: SeedsRequest, *, out_dir: Path | None = None, log: Log | None = None,
            store: cache.Cache | None = None) -> SeedsReport:
    """``siamdepth eval-seeds`` / ``eval --adapt-seeds``: the options checked (a bad one is one ``SiamdepthError``
    line before any work), then ``run_seeds`` (training seeds) or ``run_adapt_seeds`` (given checkpoints, no
    ``--seeds``) on the default manifest unless one is given, as ``opts`` says."""
    seeds, adapt_seeds, configs, pairs, train_manifest = (req.seeds, req.adapt_seeds, req.configs, req.pairs,
                                                          req.train_manifest)

    seed_list = parse_seeds(seeds) if seeds is not None else None
    adapt_list = parse_seeds(adapt_seeds, "--adapt-seeds") if adapt_seeds is not None else None
    if seed_list is None and (configs or pairs or train_manifest is not None):
        raise SiamdepthError("--config, --pairs and --train-manifest go with --seeds (the runs it trains)")
    if adapt_list is not None and opts.adapt_cfg is None:
        raise SiamdepthError("--adapt-seeds goes with --adapt (the adaptations it repeats)")
    if "nets" not in methods:
        raise SiamdepthError(f"{'--seeds' if seed_list is not None else '--adapt-seeds'} scores networks: "
                             "--methods must include nets")
    matchers = [m for m in methods if m != "nets"]
    if seed_list is None:
        if not checkpoints:
            raise SiamdepthError("--adapt-seeds without --seeds adapts given networks: name them with --checkpoint")
        return run_adapt_seeds(manifest_path or DEFAULT_MANIFEST, checkpoints, adapt_list, opts,
                               matchers=matchers, out_dir=out_dir, log=log, store=store)
    if checkpoints:
        raise SiamdepthError("--seeds trains the runs it evaluates; leave out --checkpoint")
    return run_seeds(manifest_path or DEFAULT_MANIFEST, seed_list, configs or DEFAULT_CONFIGS, opts,
                     training=Training(pairs or sample.DEFAULT_PAIRS, train_manifest), matchers=matchers,
                     adapt_seeds=adapt_list, out_dir=out_dir, log=log, store=store)


__all__ = ["run_cli", "SeedsRequest", "Training", "Networks", "network_of", "run_seeds", "run_adapt_seeds", "score_networks", "parse_seeds",
           "resolve_configs", "default_out", "summarise", "recording_rows", "recording_figures", "run_label",
           "eval_folder", "describe_seeds", "SeedsReport", "DEFAULT_CONFIGS", "SEEDS_COLUMNS", "PER_SEED_COLUMNS"]
