"""Eval stage: the paper's Table 2 on held-out recordings, networks against ELAS / SGBM / BM.

``run(EvalConfig(manifest, checkpoints, methods, options), store) -> Path`` (``run_eval``: the same, returning the
``EvalReport``) reads the test recordings of a manifest through the ingest stage's cache
(``ingest.ingest_recording(rec, size)``: rectified, resized to the training size), runs every method on the
same frames and writes the stage's cache entry ``<cache root>/eval/<key>/`` through ``cache.run_stage``, then
exports it into ``cfg.out`` unless it holds that entry already (``cache.export_folder``: a folder holding files
that eval did not write is never replaced). ``out`` defaults to ``default_out(manifest)``: ``outputs/eval`` for the default synthetic
manifest, ``outputs/eval-<manifest stem>`` for any other, so that evaluating one's own recordings does not
replace the demo's table. The files (``pipeline.stages.eval_report``): table2.md, table2.csv,
frames_<method>.csv, ssim_box.png, qualitative.png, and eval.json (settings, matcher parameters, device,
frame selection).

The stage's key hashes the methods, the evaluation settings (split, size, stride, max_frames, qualitative
frames), the networks' resolved precision, their post-processing (the refinement's settings when their maps
are refined, whether they are filled), and the device type (params), and the test recordings' ingest
keys and the checkpoints' sha256 (deps). The network batch size is not in it: it changes the speed
measured, not the result. A rerun with the same key reuses the entry and measures nothing. Each method's row
is a cache entry of its own (``eval_score``, keyed the same way on that method alone), so an eval measures only
the rows no earlier eval measured (the matchers and unadapted networks of every ``--adapt-seeds`` seed, a table
that gains a method); a reused row keeps the speed measured with it.

Measures: every method's disparities go through ``models.scoring.reconstruction_ssim`` (the one warp and
SSIM: I_l vs I_l* = I_r(x - D_l), I_r vs I_r* = I_l(x + D_r)); the networks' disparities come from
``models.scoring.predict_disparity`` under ``pipeline.precision.pick_precision(device, "auto")``, the rule
train and infer use, post-processed as ``EvalOptions.post`` says (``models.scoring.PostprocessConfig``; by
default refined on the pair and left-right checked and background filled as the matchers' are, as infer does;
``models.scoring.RAW`` gives the raw maps, which training's per-epoch evaluation scores), so Table 2's mean SSIM
of a checkpoint equals infer's ``summary.json`` on the same frames. Table 2 pools all per-image SSIMs of both views (``metrics.pooled_ssim``, the paper: "SSIs are
calculated between every pair of I_l and I_l*, and I_r and I_r*"). Ground-truth metrics are on the left
view, pixel-pooled over the frames that have GT, in pixels of the evaluation resolution. Speed: frames/s of
producing both disparity maps (networks: batches of ``batch_size`` pairs, transfers included, after one
untimed warm-up batch), measured in the same run. ``GT`` (where every test recording has ground truth): the
ground-truth maps themselves through the same warp and SSIM, a reference row (source ``reference``, no speed).
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models import scoring
from pipeline import baselines, metrics
from pipeline.errors import SiamdepthError
from pipeline.io import cache, environment
from pipeline.io.manifest import DEFAULT_MANIFEST, load_manifest, select
from pipeline.precision import pick_device, pick_precision
from pipeline.stages import adapt, adapt_bulk, eval_methods, eval_report, eval_score, ingest
from pipeline.stages.adapt import resolved_threads
from pipeline.stages.eval_methods import NetMethod, to_tensor
from pipeline.stages.eval_report import MethodResult

STAGE = "eval"
VERSION = 8  # bumped when the same inputs would give another table; every row's key holds it too
# (eval_score's measure_version): a bump measures the rows again.
DEFAULT_OUT = Path("outputs/eval")
NET_BATCH = 8
EVAL_JSON = "eval.json"
OUTS = (eval_report.TABLE_MD, eval_report.TABLE_CSV, eval_report.SSIM_BOX, eval_report.QUALITATIVE, EVAL_JSON)
WHAT = "a siamdepth eval output"

Log = Callable[[str], None]


def default_out(manifest_path: str | Path) -> Path:
    """``outputs/eval`` for the default synthetic manifest, else ``outputs/eval-<manifest stem>``."""
    p = Path(manifest_path)
    if p.resolve() == DEFAULT_MANIFEST.resolve():
        return DEFAULT_OUT
    return DEFAULT_OUT.with_name(f"{DEFAULT_OUT.name}-{eval_report.safe_name(p.stem)}")


# ----------------------------------------------------------------------------------------------
# test data


@dataclass
class TestRecording:
    """One held-out recording at the evaluation size. ``frames``: (F, 2, H, W, 3) uint8 memmap; ``indices``:
    the evaluated frames; ``gt_left``/``gt_right``: (F, H, W) float32 px (NaN invalid) or None; ``numbers``:
    (F,) int64, each row's frame number in the recording's range (source number - frame_range start: a frame
    lost to damage is absent, ``ingest.frame_numbers``), the CSVs' ``frame``; None: the row index."""

    id: str
    folder: Path
    frames: np.ndarray
    indices: list[int]
    gt_left: np.ndarray | None
    gt_right: np.ndarray | None
    focal_px: float | None
    baseline_mm: float | None
    recording: object = None  # the manifest Recording (what adaptation ingests)
    numbers: np.ndarray | None = None


def select_frames(counts: list[int], stride: int = 1, max_frames: int | None = None) -> list[list[int]]:
    """Frames ``0, stride, 2*stride, ...`` of each recording in order, cut at ``max_frames`` in total."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    out, left = [], max_frames if max_frames is not None else math.inf
    for n in counts:
        idx = list(range(0, n, stride))[: int(min(left, n))]
        left -= len(idx)
        out.append(idx)
    return out


def load_test_set(manifest_path: Path, split: str, size: tuple[int, int], stride: int = 1,
                  max_frames: int | None = None, progress: bool = True, log: Log | None = None,
                  store: cache.Cache | None = None) -> list[TestRecording]:
    """Ingest (cached in ``store``; None: ``Cache.resolve()``) the manifest's recordings of ``split`` at ``size``
    and open their frames and GT."""
    recs = select(load_manifest(manifest_path), split)
    if not recs:
        raise SiamdepthError(f"no recordings with split = '{split}'", manifest_path)
    folders = [ingest.ingest_recording(r, size, progress=progress, log=log, store=store) for r in recs]
    frames = [ingest.open_frames(f) for f in folders]
    picks = select_frames([len(f) for f in frames], stride, max_frames)
    out = []
    for rec, folder, fr, idx in zip(recs, folders, frames, picks, strict=True):
        if not idx:
            continue
        rect = json.loads((folder / "rectification.json").read_text())
        gl = gr = None
        if (folder / "gt.npz").is_file():
            with np.load(folder / "gt.npz") as z:
                gl, gr = z["left"], z["right"]
        numbers = ingest.frame_numbers(folder) - ingest.read_ingest(folder)["frame_start"]
        out.append(TestRecording(rec.id, folder, fr, idx, gl, gr, rect.get("focal_px"), rect.get("baseline_mm"),
                                 rec, numbers))
    if not out:
        raise SiamdepthError("no test frames selected (check --max-frames / --stride)", manifest_path)
    return out


# ----------------------------------------------------------------------------------------------
# evaluation of one method


@dataclass
class BatchOutput:
    """One batch of a method: disparities (B, H, W) float32 px (filled), validity before filling (B, H, W)
    bool or None (a dense network), per-image SSIMs (B,) float64 of both views, and the predict time (s)."""

    disp_left: np.ndarray
    disp_right: np.ndarray
    valid_left: np.ndarray | None
    ssim_left: np.ndarray
    ssim_right: np.ndarray
    seconds: float


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _predict(method, left: np.ndarray, right: np.ndarray, frames: list[int]):
    """``method.predict``, given the batch's frame numbers where it ``wants_frames`` (the ground truth's row)."""
    if getattr(method, "wants_frames", False):
        return method.predict(left, right, frames)
    return method.predict(left, right)


def run_batch(method, left: np.ndarray, right: np.ndarray, device: torch.device,
              frames: list[int] | None = None) -> BatchOutput:
    """``method.predict`` (timed) then ``models.scoring.reconstruction_ssim`` on ``device``.
    left, right: (B, H, W, 3) uint8; ``frames``: their frame numbers in the current recording."""
    _sync(device)
    t0 = time.perf_counter()
    d_l, d_r, v_l, _ = _predict(method, left, right, frames)
    _sync(device)
    seconds = time.perf_counter() - t0
    disp = [torch.from_numpy(np.ascontiguousarray(d))[:, None].to(device) for d in (d_l, d_r)]
    s_l, s_r = scoring.reconstruction_ssim(to_tensor(left, device), to_tensor(right, device), *disp)
    return BatchOutput(d_l, d_r, v_l, s_l.double().cpu().numpy(), s_r.double().cpu().numpy(), seconds)


def frame_row(rec: TestRecording, frame: int, out: BatchOutput, j: int, acc: metrics.GTAccumulator) -> dict:
    """The per-frame CSV row of batch item ``j`` (``frame`` of ``rec``); GT metrics added to ``acc``."""
    number = frame if rec.numbers is None else rec.numbers[frame]
    row = {"recording": rec.id, "frame": int(number), "ssim_left": float(out.ssim_left[j]),
           "ssim_right": float(out.ssim_right[j])}
    valid = None if out.valid_left is None else out.valid_left[j]
    if rec.gt_left is None:
        return {**row, "density_pct": 100.0 * (float(valid.mean()) if valid is not None else 1.0)}
    f = acc.add(out.disp_left[j], rec.gt_left[frame], valid, rec.focal_px, rec.baseline_mm)
    return {**row, "epe_px": f.epe_px, "epe_scaled_px": f.epe_scaled_px, "bad1_pct": f.bad1_pct,
            "bad3_pct": f.bad3_pct, "absrel": f.absrel, "rmse_mm": f.rmse_mm, "delta125_pct": f.delta125_pct,
            "density_pct": f.density_pct}


def evaluate_method(method, test_set: list[TestRecording], device: torch.device, batch_size: int = NET_BATCH,
                    qualitative: tuple[int, ...] = (), progress: bool = True) -> MethodResult:
    """Run ``method`` on every selected frame; SSIM of both reconstructions, GT metrics, speed."""
    res = MethodResult(method.name, source=getattr(method, "source", "measured"), settings=method.settings())
    acc = metrics.GTAccumulator()
    ssl, ssr = [], []
    elapsed, dens_num, dens_den, offset = 0.0, 0, 0, 0  # offset: global number of the recording's first frame
    picks = {r.id: (method.for_recording(r.id, r.indices) if hasattr(method, "for_recording") else r.indices)
             for r in test_set}
    first = next(r for r in test_set if picks[r.id])
    if hasattr(method, "for_recording"):
        method.for_recording(first.id, first.indices)
    warm_idx = picks[first.id][: min(batch_size, len(picks[first.id]))]
    warm = first.frames[warm_idx]
    _predict(method, warm[:, 0], warm[:, 1], warm_idx)  # warm-up (untimed)
    total = sum(len(v) for v in picks.values())
    with tqdm(total=total, desc=f"eval {method.name}", unit="frame", disable=not progress, leave=False) as bar:
        for rec in test_set:
            indices = method.for_recording(rec.id, rec.indices) if hasattr(method, "for_recording") else rec.indices
            position = {fi: k for k, fi in enumerate(rec.indices)}
            for s in range(0, len(indices), batch_size):
                idx = indices[s:s + batch_size]
                pair = np.asarray(rec.frames[idx])  # (B, 2, H, W, 3)
                out = run_batch(method, pair[:, 0], pair[:, 1], device, idx)
                elapsed += out.seconds
                dens_num += int(out.valid_left.sum()) if out.valid_left is not None else out.disp_left.size
                dens_den += out.disp_left.size  # left view, like the GT metrics
                ssl.append(out.ssim_left)
                ssr.append(out.ssim_right)
                for j, fi in enumerate(idx):
                    res.frames.append(frame_row(rec, fi, out, j, acc))
                    res.gt_frames += rec.gt_left is not None
                    g = offset + position[fi]  # global frame number (the same for every method)
                    if g in qualitative:
                        res.qualitative[g] = out.disp_left[j].copy()
                bar.update(len(idx))
            offset += len(rec.indices)
    res.ssim_left, res.ssim_right = np.concatenate(ssl), np.concatenate(ssr)
    res.gt = acc.totals() if res.gt_frames else None
    res.density_all_pct = 100.0 * dens_num / max(dens_den, 1)
    res.seconds = elapsed
    # a reference row has no speed of its own
    res.fps = float("nan") if res.source != "measured" else total / elapsed if elapsed > 0 else float("inf")
    return res


# ----------------------------------------------------------------------------------------------
# the stage


@dataclass
class EvalSetup:
    """Everything a run is decided by, resolved before the work: what the stage key is made of."""

    manifest: Path
    split: str
    methods: list[str]
    runnable: list  # NetMethod | MatcherMethod (eval_methods), in table order
    unavailable: list[tuple[str, str]]  # (method, why)
    nets: list[NetMethod]
    size: tuple[int, int]
    test_set: list[TestRecording]
    stride: int
    max_frames: int | None
    qualitative: tuple[int, ...]
    device: torch.device
    precision: str
    batch_size: int
    adapt: dict | None = None  # AdaptConfig as a dict (and the held-out fraction) when --adapt
    post: scoring.PostprocessConfig = scoring.POSTPROCESS  # what follows the networks (refine, propagate, fill)
    store: cache.Cache | None = None  # where its entries live (not part of the key)

    def stage(self) -> cache.Stage:
        params = {"manifest": str(self.manifest), "split": self.split, "methods": self.methods,
                  "unavailable": [m for m, _ in self.unavailable], "size": list(self.size),
                  "recordings": [r.id for r in self.test_set], "stride": self.stride,
                  "max_frames": self.max_frames, "qualitative": list(self.qualitative),
                  "precision": self.precision, "device": self.device.type, "adapt": self.adapt,
                  "fill_occlusions": self.post.fill,
                  "refine": self.post.refine_settings() if self.nets else False}
        deps = {"ingest": [r.folder.name for r in self.test_set],  # keys: videos, calibration, ingest params
                "checkpoints": [n.loaded.sha256 for n in self.nets]}  # adapted weights follow from these
        return cache.Stage(STAGE, VERSION, params, deps, OUTS, cache=self.store)


@dataclass(frozen=True)
class EvalOptions:
    """How an eval measures, the same for every method of a run (``run_eval``): the manifest's ``split``, the
    frames (at most ``max_frames`` per recording, every ``stride``-th), the evaluation ``size`` (None: the
    networks' training size, else 192x96), ``device`` and network ``batch_size``, ``n_qualitative`` frames for
    qualitative.png, ``progress`` bars, the networks' post-processing (``post``, a
    ``models.scoring.PostprocessConfig``) and ``adapt_cfg`` (an ``AdaptConfig``: the
    networks' adapted rows too; None: none)."""

    split: str = "test"
    max_frames: int | None = None
    stride: int = 1
    size: tuple[int, int] | None = None
    device: str | torch.device | None = None
    batch_size: int = NET_BATCH
    n_qualitative: int = eval_report.QUALITATIVE_FRAMES
    progress: bool = True
    post: scoring.PostprocessConfig = scoring.POSTPROCESS
    adapt_cfg: object | None = None


@dataclass
class EvalReport:
    """A finished eval: the exported folder, the cache entry, table2.csv's rows (strings, as read back),
    the markdown, and the measured results (empty when the entry was reused)."""

    out_dir: Path
    folder: Path
    rows: list[dict]
    markdown: str
    results: list[MethodResult]
    reused: bool


def _owned(p: Path) -> bool:
    return p.is_file() and not p.is_symlink() and (p.name == EVAL_JSON or eval_report.is_report_file(p.name))


def holds_export(out: Path, entry: Path) -> bool:
    """True when ``out`` already holds exactly the files of the cache ``entry`` (the same eval.json, every
    other file present with its size): an identical rerun then copies nothing."""
    files = {p.name: p.stat().st_size for p in entry.iterdir() if p.name != cache.MANIFEST}
    try:
        have = {p.name: p.stat().st_size for p in out.iterdir()}
        return have == files and (out / EVAL_JSON).read_bytes() == (entry / EVAL_JSON).read_bytes()
    except OSError:
        return False


def prepare(cfg: EvalConfig, *, log: Log, store: cache.Cache) -> EvalSetup:
    """Load the networks, resolve size, device and precision, ingest the test set, build the matchers, as
    ``cfg`` says; its ``options.adapt_cfg`` adds the adapted rows of each network in ``cfg.adapt_checkpoints``
    (default: every one)."""
    opts, checkpoints, methods, manifest_path = cfg.options, list(cfg.checkpoints), list(cfg.methods), cfg.manifest
    split, max_frames, stride, size = opts.split, opts.max_frames, opts.stride, opts.size
    progress, adapt_cfg, post = opts.progress, opts.adapt_cfg, opts.post
    adapt_these = set(checkpoints if cfg.adapt_checkpoints is None else cfg.adapt_checkpoints)
    dev = pick_device(opts.device)
    precision = pick_precision(dev, "auto")
    if "nets" in methods and not checkpoints:
        log("note: no --checkpoint given, evaluating the classical matchers only")
    nets = eval_methods.load_networks(checkpoints, dev, precision, post) if "nets" in methods else []
    eval_size = eval_methods.resolve_size(nets, size)
    test_set = load_test_set(manifest_path, split, eval_size, stride, max_frames, progress, log, store)
    qual = eval_report.qualitative_frames(sum(len(r.indices) for r in test_set), opts.n_qualitative)
    adapted = [net for c, net in zip(checkpoints, nets, strict=True) if c in adapt_these] if nets else []
    runnable, unavailable = [], []
    for m in methods:
        if m == "nets":
            for net in nets:
                runnable += [net, *adapted_methods(net, test_set, adapt_cfg if net in adapted else None, dev,
                                                   progress, log, store)]
            continue
        if m == "GT":
            try:
                runnable.append(eval_methods.GroundTruthMethod(test_set))
            except SiamdepthError as e:
                log(f"note: GT: no ground-truth row ({e})")
            continue
        try:
            runnable.append(eval_methods.MatcherMethod(baselines.make_matcher(m, eval_size)))
        except baselines.BaselineUnavailable as e:
            log(f"note: {m}: not available ({e})")
            unavailable.append((m, str(e)))
    if adapt_cfg is not None:
        adapt = {**adapt_cfg.key_params(), "threads": resolved_threads(adapt_cfg, dev), "heldout_row": HELDOUT,
                 "networks": [n.loaded.sha256 for n in adapted]}
    else:
        adapt = None
    return EvalSetup(manifest_path, split, methods, runnable, unavailable, nets, eval_size, test_set, stride,
                     max_frames, qual, dev, precision, opts.batch_size, adapt, post, store)


HELDOUT = 0.25  # the (held-out block) row: the network adapted on all but the last quarter, measured on it
ADAPT_VARIANTS = ((0.0, "+adapt"), (HELDOUT, "+adapt (held-out block)"))  # (holdout, row suffix)


def adapted_methods(net: NetMethod, test_set: list[TestRecording], adapt_cfg, device: torch.device,
                    progress: bool, log: Log, store: cache.Cache) -> list:
    """``<net>+adapt`` (each recording adapted to itself on all its frames) and ``<net>+adapt (held-out block)``
    (adapted with the trailing ``HELDOUT`` kept out, measured on that block only); [] without ``adapt_cfg``. On a
    CPU the missing adaptations run side by side first (``adapt_bulk.adapt_in_parallel``)."""
    if adapt_cfg is None:
        return []
    adapt_bulk.adapt_in_parallel([(r.recording, dataclasses.replace(adapt_cfg, holdout=h)) for h, _ in ADAPT_VARIANTS
                             for r in test_set], net.loaded.path, device, progress=progress, log=log,
                                 store=store)
    rows = []
    for holdout, suffix in ADAPT_VARIANTS:
        cfg = dataclasses.replace(adapt_cfg, holdout=holdout)
        per = {r.id: eval_methods.NetMethod(net.name, adapt.adapted_model(r.recording, net.loaded, cfg, device,
                                                                          progress=progress, log=log, store=store),
                                            device, net.precision, net.post) for r in test_set}
        held = None if holdout == 0 else {r.id: len(adapt.split_frames(len(r.frames), holdout)[0])
                                          for r in test_set}
        rows.append(eval_methods.AdaptedNetMethod(net.name + suffix, per, held))
    return rows


def score_method(method, setup: EvalSetup, progress: bool) -> tuple[MethodResult, dict]:
    """``method``'s row on the setup's test set: measured (``evaluate_method``) once per test set and settings,
    then reused by every eval that holds it (``eval_score``: its own cache entry). Returns the row and its
    provenance (``eval_score.provenance``)."""
    def score() -> MethodResult:
        return evaluate_method(method, setup.test_set, setup.device, setup.batch_size, setup.qualitative, progress)

    return eval_score.scored(method, setup.test_set, score, size=setup.size, qualitative=setup.qualitative,
                             precision=setup.precision, device_type=setup.device.type, measure_version=VERSION,
                             store=setup.store)


def write_eval(setup: EvalSetup, folder: Path, key: str, progress: bool) -> list[MethodResult]:
    """The stage's work: every method on the test set, then the report files and eval.json into ``folder``."""
    scored = [score_method(m, setup, progress) for m in setup.runnable]
    results = [r for r, _ in scored]
    rows = eval_report.summary_rows(results, setup.unavailable)
    measured = [r for r in rows if r["source"] == "measured"]
    best = {max(measured, key=lambda r: r["mean_ssim"])["method"]} if measured else set()
    ts = setup.test_set
    meta = {"manifest": str(setup.manifest), "split": setup.split, "size": list(setup.size),
            "frames": sum(len(r.indices) for r in ts),
            "gt_frames": sum(len(r.indices) for r in ts if r.gt_left is not None), "recordings": [r.id for r in ts],
            "device": _device_desc(setup.device), "precision": setup.precision, "batch_size": setup.batch_size,
            "stride": setup.stride, "max_frames": setup.max_frames, "best": sorted(best),
            "fill_occlusions": setup.post.fill, "refine": setup.post.refine_calls}
    eval_report.write_report(folder, results, rows, meta, ts, setup.qualitative)
    summary = {**meta, "version": VERSION, "key": key, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
               "methods": {r.name: {"settings": r.settings, "seconds": r.seconds,
                                    "fps": r.fps if math.isfinite(r.fps) else None,
                                    "frames": len(r.frames), "gt_frames": r.gt_frames} for r in results},
               "rows": {r.name: p for r, p in scored},
               "unavailable": dict(setup.unavailable), "ingest": {r.id: str(r.folder) for r in ts},
               "qualitative_frames": list(setup.qualitative)}
    (folder / EVAL_JSON).write_text(json.dumps(summary, indent=2, sort_keys=True, default=str))
    return results


@dataclass(frozen=True)
class EvalConfig:
    """One ``siamdepth eval`` run: the ``manifest`` whose ``options.split`` recordings are scored, the network
    ``checkpoints`` and the ``methods`` (``eval_methods.DEFAULT_METHODS`` when None; "nets" = every checkpoint),
    as ``options`` says (its ``adapt_cfg`` adds the adapted rows of ``adapt_checkpoints``' networks, default
    all), exported to ``out`` (None: ``default_out(manifest)``). What does not fit together fails here, naming
    the option, before any work starts."""

    manifest: Path = DEFAULT_MANIFEST
    checkpoints: tuple[Path, ...] = ()
    methods: tuple[str, ...] | None = None
    options: EvalOptions = EvalOptions()
    out: Path | None = None
    adapt_checkpoints: tuple[Path, ...] | None = None

    def __post_init__(self):
        methods = eval_methods.DEFAULT_METHODS if self.methods is None else self.methods
        object.__setattr__(self, "manifest", Path(self.manifest))
        object.__setattr__(self, "checkpoints", tuple(Path(c) for c in self.checkpoints))
        object.__setattr__(self, "methods", tuple(methods))
        if self.adapt_checkpoints is not None:
            object.__setattr__(self, "adapt_checkpoints", tuple(Path(c) for c in self.adapt_checkpoints))
            if self.options.adapt_cfg is not None and not set(self.adapt_checkpoints) <= set(self.checkpoints):
                missing = sorted(map(str, set(self.adapt_checkpoints) - set(self.checkpoints)))
                raise SiamdepthError(f"adapt_checkpoints {missing} are not among the evaluated checkpoints")
        if "nets" in self.methods and not self.checkpoints and \
                [m for m in self.methods if m != "GT"] != [m for m in eval_methods.DEFAULT_METHODS if m != "GT"]:
            raise SiamdepthError("--methods asks for 'nets' but no --checkpoint was given")
        if self.options.adapt_cfg is not None:
            self.options.adapt_cfg.validate()

    @property
    def out_dir(self) -> Path:
        return self.out if self.out is not None else default_out(self.manifest)


def run(cfg: EvalConfig, store: cache.Cache, *, log: Log | None = None) -> Path:
    """The eval stage: ``run_eval``'s exported Table 2 folder."""
    return run_eval(cfg, store, log=log).out_dir


def run_eval(cfg: EvalConfig, store: cache.Cache | None = None, *, log: Log | None = None) -> EvalReport:
    """Evaluate every method on the same held-out frames (cached stage in ``store``; None: ``Cache.resolve()``), as
    ``cfg`` says, and export the Table 2 folder to ``cfg.out_dir``; see the module docstring."""
    log = log or (lambda s: None)
    store = store or cache.Cache.resolve()
    out, opts = cfg.out_dir, cfg.options
    cache.check_replaceable(out, _owned, WHAT)  # fail before the work, not after
    setup = prepare(cfg, log=log, store=store)
    stage = setup.stage()
    results: list[MethodResult] = []

    def work(folder: Path, manifest: dict) -> None:
        results.extend(write_eval(setup, folder, stage.key, opts.progress))

    done = cache.run_stage(stage, work)
    if done.reused:
        log(f"eval: reused {done.folder} (same recordings, checkpoints and settings)")
    if not holds_export(out, done.folder):
        cache.export_folder(done.folder, out, _owned, WHAT)
    rows = eval_report.read_csv(done.folder / eval_report.TABLE_CSV)
    md = (done.folder / eval_report.TABLE_MD).read_text()
    return EvalReport(out, done.folder, rows, md, results, done.reused)


def _device_desc(dev: torch.device) -> str:
    if dev.type == "cuda":
        return f"cuda ({torch.cuda.get_device_name(dev)})"
    return f"cpu ({environment.cpu_label()}, {torch.get_num_threads()} threads)"


__all__ = ["run", "run_eval", "EvalConfig", "EvalOptions", "EvalReport", "EvalSetup", "default_out", "prepare", "evaluate_method", "run_batch",
           "frame_row", "select_frames", "load_test_set", "TestRecording", "VERSION", "STAGE"]
