"""The ``siamdepth infer`` stage: whole-sequence disparity, per-frame SSIM and summaries for recordings.

One recording is one stage run (``pipeline.io.cache.run_stage``): its declaration (``declare``) holds

- params: the recording's name (it titles the plots and the summary), the network size, the output size (the
  maps written, ``infer_outputs.output_size``), the resolved precision
  (bf16 / fp32 change the numbers slightly), the device type, ``save_raw``, ``save_frames`` (when set), and the
  post-processing (``models.scoring.PostprocessConfig``): ``refine`` (the refinement's settings, ``models.refine``)
  and ``fill_occlusions`` (left-right checked and background filled as the matchers' are; both default on);
- deps: the recording's raw-input identity (file hashes, layout, frame range), the calibration file's identity
  (or ``rectified``) and the checkpoint's sha256;

so the cache key changes exactly when the bytes would. Batch size and thread counts are not in it. The work
streams the recording (``infer_stream``: decode -> network -> score + encode threads) into the entry's temporary
folder and writes the files ``pipeline.io.infer_outputs`` documents; the finished entry
``<cache root>/infer/<key>/`` is then exported into the user's ``--out`` (default ``outputs/<recording>/``;
<recording> = manifest id or the video's stem): a folder holding anything but an infer output of ours is
refused and left untouched; our own earlier output is replaced atomically (``cache.export_folder``). An
identical rerun computes nothing: it reuses the entry and exports only when ``--out`` does not hold it already.
The same video and settings under another recording id (``content_key``: the key without the name) are not
inferred again: the new entry links the first one's files and makes only the named ones again (``from_twin``).

Which checkpoint: ``--checkpoint``, else the train stage's pointer ``latest-match`` (else ``latest-siamese``, else
``latest-basic``), never a run whose manifest says it collapsed to a constant map; ``--method SGBM|ELAS|BM``: a
classical matcher instead (``checkpoint.LoadedMatcher``). ``infer_manifest`` runs every recording of a manifest
(this shard's share: ``--shard K/N`` or RANK/WORLD_SIZE; ``bulk``) and writes ``index.html`` beside them.

Speed: device auto (CUDA, ``cuda:$LOCAL_RANK`` under torchrun, else CPU); precision auto = bf16 autocast for the
network where the hardware has bf16 (``pipeline.precision``); batches of 8. On a CPU the decoder runs
single-threaded (the cores are the network's). OpenMP keeps its default wait policy (a short spin, then
sleep): on 2 quiet cores it is faster end to end than ``OMP_WAIT_POLICY=PASSIVE`` beside the decode and encode
threads (docs/experiments.md); a user who shares the cores with other work can still set PASSIVE.
"""
from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from models import scoring
from pipeline import bulk
from pipeline.baselines import MatcherNet
from pipeline.checkpoint import LoadedMatcher, LoadedModel, load_matcher, load_model
from pipeline.engine import LocalEngine
from pipeline.errors import SiamdepthError, warn
from pipeline.inputs import RecordingInput, check_input, resolve_checkpoint, resolve_input
from pipeline.io import cache, infer_outputs, report, stereo_io
from pipeline.io.manifest import Recording, check_files
from pipeline.precision import pick_device, pick_precision
from pipeline.stages import infer_stream
from pipeline.stages.adapt import AdaptConfig, adapted_model
from pipeline.stages.adapt_bulk import side_by_side_first
from pipeline.stages.eval_methods import network_name

STAGE = "infer"
VERSION = 10  # bumped when the same inputs and settings would give other files
DEFAULT_BATCH = 8
DEFAULT_OUT_ROOT = Path("outputs")
#: a network size whose aspect differs from the input's by more than this fraction is warned about
ASPECT_TOLERANCE = 0.10


# ----------------------------------------------------------------------------------------------
# the network size, the input's check


def net_size(size, lm: LoadedModel, view_size: tuple[int, int], where=None) -> tuple[int, int]:
    """The network input size for ``--size``: WxH as given, ``"auto"`` (the checkpoint's training width, the
    height from the input views' aspect rounded to a multiple of the network's divisor) or None (the checkpoint's
    training size). Warns in one line when it changes the views' aspect by more than 10 % (``ASPECT_TOLERANCE``)."""
    train = tuple(lm.size or (192, 96))
    vw, vh = view_size
    if size == "auto":
        div = lm.divisor
        size = (train[0], max(div, round(train[0] * vh / vw / div) * div))
        hint = ""
    else:
        hint = "; --size auto keeps the input's aspect"
    w, h = check_net_size(size or train, lm.path, lm.size_problem)
    if abs((w / h) / (vw / vh) - 1) > ASPECT_TOLERANCE:
        warn(f"the network size {w}x{h} (aspect {w / h:.2f}) squashes the {vw}x{vh} input views (aspect "
             f"{vw / vh:.2f}){hint}", where)
    return w, h


def check_net_size(size, where, problem) -> tuple[int, int]:
    """``(w, h)`` of ``size``, or ``SiamdepthError`` naming what ``problem(w, h)`` says (the network's
    ``LoadedModel.size_problem``)."""
    w, h = int(size[0]), int(size[1])
    why = problem(w, h)
    if why:
        raise SiamdepthError(f"network input size {w}x{h}: {why}", where)
    return w, h


def default_out(name: str) -> Path:
    return DEFAULT_OUT_ROOT / name


# ----------------------------------------------------------------------------------------------
# one recording: the stage


@dataclass
class InferResult:
    name: str
    out: Path
    status: str  # "done" | "reused"
    summary: dict
    cache_folder: Path
    exported: bool  # False: --out already held this result


def declare(rec: Recording, source, lm: LoadedModel, st: infer_stream.StreamSettings,
            store: cache.Cache | None = None) -> cache.Stage:
    """The stage declaration of one recording in ``store`` (module doc): params, deps, outs."""
    params = {"recording": rec.id, "size": list(st.size), "output_size": list(st.out_size),
              "precision": st.precision, "device": st.device.type,
              "save_raw": bool(st.save_raw), "fill_occlusions": bool(st.post.fill),
              "refine": st.post.refine_settings()}
    deps = {"input": source.identity, "rectified": rec.rectified,
            "calibration": None if rec.rectified else cache.file_identity(rec.calibration),
            "checkpoint": lm.sha256}
    if st.save_frames:  # only then: the keys of runs without per-frame files stay as they were
        params["save_frames"] = "all" if st.save_frames < 0 else int(st.save_frames)
    outs = infer_outputs.OUTPUT_FILES + ((infer_outputs.RAW_DIR,) if st.save_raw else ())
    return cache.Stage(STAGE, VERSION, params, deps, outs, size_hint=infer_outputs.size_estimate(
        max(int(source.num_frames or 0), 0), st.size, st.save_raw, st.save_frames, st.focal_baseline is not None,
        st.out_size), cache=store)


def _summary_head(stage: cache.Stage, rec: Recording, source, rect, lm: LoadedModel,
                  st: infer_stream.StreamSettings) -> dict:
    """What ran on what, for ``summary.json`` (``infer_outputs.write_summary`` adds the figures)."""
    return {
        "stage": STAGE, "version": VERSION, "key": stage.key, "recording": rec.id, "fps": source.fps,
        "method": network_name(lm.config),
        "checkpoint": {"path": None if lm.path is None else str(Path(lm.path).resolve()), "sha256": lm.sha256},
        "adapted_from": lm.config.get("adapted_from"),
        "model": lm.model_config, "train_config": lm.config.get("name"),
        "input": {"video": str(Path(rec.video).resolve()), "right": None if rec.right is None else str(rec.right),
                  "layout": rec.layout, "frame_range": None if rec.frame_range is None else list(rec.frame_range),
                  "calibration": None if rec.calibration is None else str(Path(rec.calibration).resolve()),
                  "rectified": rec.rectified, "view_size": list(source.view_size), "identity": stage.deps},
        "network_size": list(st.size), "disp_scale_to_input_px": source.view_size[0] / st.size[0],
        "output_size": list(st.out_size), "disp_scale_output_to_input_px": source.view_size[0] / st.out_size[0],
        "focal_px": None if rect is None else rect.focal_px,
        "baseline_mm": None if rect is None else rect.baseline_mm,
        "params": stage.params, "device": str(st.device), "batch_size": st.batch_size,
    }


#: the matcher a network's first frames are compared with, and the SSIM shortfall that is warned about
GAP_REFERENCE, SSIM_GAP = "SGBM", 0.05


def matcher_gap_warning(lm: LoadedModel, res: infer_stream.StreamResult) -> str | None:
    """The warning for a network whose mean SSIM on the stream's first frames (``res.head``) is more than
    ``SSIM_GAP`` below ``GAP_REFERENCE``'s on the same frames (None otherwise, and for a classical method)."""
    if isinstance(lm, LoadedMatcher) or res.head is None or not len(res.head):
        return None
    n = len(res.head)
    with torch.inference_mode():
        left, right = infer_stream.frames_to_tensors(torch.from_numpy(res.head))
        ref = MatcherNet(GAP_REFERENCE).predict(left, right)
        s_l, s_r = scoring.reconstruction_ssim(left, right, ref.disp_left, ref.disp_right)
    ref_ssim = 0.5 * float((s_l + s_r).mean())
    net = np.frombuffer(res.values["ssim_mean"])[:n]
    net_ssim = float(np.nanmean(net)) if np.isfinite(net).any() else np.nan
    if not net_ssim < ref_ssim - SSIM_GAP:
        return None
    return (f"the network's SSIM on the first {n} frames, {net_ssim:.3f}, is far below {GAP_REFERENCE}'s "
            f"{ref_ssim:.3f} on the same frames: adapt it (--adapt), try another network (--checkpoint), or use "
            f"the matcher itself (--method {GAP_REFERENCE})")


@dataclass(frozen=True)
class InferOptions:
    """How a recording is inferred, the same for every recording of a run (``infer_recording``).

    ``size``: the network size (``net_size``); ``output_size``: the size of the maps written, ``"native"`` or
    ``(W, H)`` (``infer_outputs.output_size``); ``save_raw`` / ``save_frames``: the raw maps and the per-frame files
    (``infer_stream.StreamSettings``); ``overwrite``: replace another result in a ``--out`` the user named;
    ``max_damaged``: the fraction of frames that may be lost to damage (None: ``stereo_io.DEFAULT_MAX_DAMAGED``),
    checked on a cached result too; ``post``: what follows the network (``models.scoring.RAW``: its own maps)."""

    size: tuple[int, int] | str | None = None
    output_size: tuple[int, int] | str = "native"
    batch_size: int = DEFAULT_BATCH
    save_raw: bool = False
    save_frames: int = 0
    device: torch.device | str | None = None
    precision: str = "auto"
    progress: bool = True
    overwrite: bool = False
    max_damaged: float | None = None
    post: scoring.PostprocessConfig = scoring.POSTPROCESS


def infer_recording(rec: Recording, lm: LoadedModel, opts: InferOptions = InferOptions(), *,
                    out: Path | None = None, clock: infer_stream.StageClock = infer_stream.NO_CLOCK,
                    store: cache.Cache | None = None) -> InferResult:
    """Infer one recording into the cache ``store`` (None: ``Cache.resolve()``) and export it to ``out`` (default
    ``outputs/<name>``), as ``opts`` says. An ``out`` holding our export of another key (checkpoint, settings) is refused before any work unless
    ``opts.overwrite``; in the default folder (``out`` None), which is the tool's own, it is replaced with a warning
    (the earlier result stays in the cache). ``clock`` receives the stream's per-stage times (``bench infer``). A
    classical matcher (``LoadedMatcher``) is neither refined nor filled again: its maps are checked and filled as
    in Table 2."""
    store = store or cache.Cache.resolve()
    max_damaged = stereo_io.DEFAULT_MAX_DAMAGED if opts.max_damaged is None else opts.max_damaged
    post = scoring.RAW if isinstance(lm, LoadedMatcher) else opts.post  # a matcher checks and fills its own maps
    device = pick_device(opts.device)
    progress, overwrite = opts.progress, opts.overwrite
    if opts.batch_size < 1:
        raise SiamdepthError(f"batch size must be >= 1, got {opts.batch_size}")
    replace_other = out is None
    out = Path(out) if out is not None else default_out(rec.id)
    if rec.calibration is None and not rec.rectified:
        raise SiamdepthError("no calibration given and the input is not marked rectified (--calib or --rectified)",
                             rec.video)
    infer_outputs.check_out(out)  # a user's folder is refused before any work
    source = stereo_io.open_source(rec.video, rec.layout, right=rec.right, frame_range=rec.frame_range,
                                   threads=1 if device.type == "cpu" else 0)
    try:
        rect = stereo_io.load_rectification(rec.calibration, source.view_size, rectified=rec.rectified,
                                            layout=rec.layout)
        st = infer_stream.StreamSettings(net_size(opts.size, lm, source.view_size, rec.video), opts.batch_size,
                                         device, pick_precision(device, opts.precision), opts.save_raw,
                                         None if rect is None else rect.focal_px * rect.baseline_mm,
                                         post, opts.save_frames,
                                         infer_outputs.output_size(opts.output_size, source.view_size, rec.video))
        stage = declare(rec, source, lm, st, store)
        if replace_other and not overwrite:
            other = infer_outputs.other_result(out, stage.key)
            if other:
                warn(f"replacing the infer result of another checkpoint or settings ({other}) in this default "
                     "output folder; it stays in the cache, and its command exports it again", out)
        elif not overwrite:
            infer_outputs.check_same_result(out, stage.key)

        content = content_key(stage)
        twin = store.read_latest(STAGE, f".content-{content}")

        def work(folder: Path, manifest: dict) -> None:
            manifest["content_key"] = content
            if twin is not None and twin.name != stage.key and (problem := cache.entry_problem(twin, full=True)):
                cache.quarantine(twin, problem)  # its files are hashed before they are shared: never a bad copy
            elif twin is not None and twin.name != stage.key:  # the same video and settings under another id
                summary = from_twin(twin, folder, _summary_head(stage, rec, source, rect, lm, st))
                manifest.update(recording=rec.id, frames=summary["frames"], table2=summary["table2"],
                                copied_from=twin.name)
                return
            res = infer_stream.stream(source, rect, lm, folder, st, progress=progress, desc=rec.id, clock=clock)
            stereo_io.refuse_damage(res.damage, max_damaged, rec.video)
            summary = infer_outputs.write_summary(folder, _summary_head(stage, rec, source, rect, lm, st), res,
                                                  (matcher_gap_warning(lm, res),))
            infer_outputs.write_plots(folder, rec.id, res, summary)
            report.write_report(folder, summary)
            manifest.update(recording=rec.id, frames=summary["frames"], table2=summary["table2"])

        result = cache.run_stage(stage, work, latest=f".content-{content}")
    finally:
        source.close()
    summary = json.loads((result.folder / infer_outputs.SUMMARY).read_text())
    for w in summary.get("warnings", []):  # said on every run, a reused one too
        warn(w, rec.video)
    stereo_io.check_damage(stereo_io.Damage.from_json(summary.get("damaged_frames"), summary["frames"]),
                           max_damaged, rec.video)
    exported = export(result.folder, out, stage.key, store)
    return InferResult(rec.id, out, "reused" if result.reused else "done", summary, result.folder, exported)


def content_key(stage: cache.Stage) -> str:
    """The key of ``stage`` without the recording's name: equal for the same input, checkpoint and settings
    under two recording ids (the name only titles the summary and plots)."""
    params = {k: v for k, v in stage.params.items() if k != "recording"}
    return cache.stage_key(stage.name, stage.version, params, stage.deps)


#: the files of a content twin that name the recording, made again; the others are linked from it
NAMED_FILES = (infer_outputs.SUMMARY, infer_outputs.SSIM_PNG, infer_outputs.REPORT_HTML)


def from_twin(twin: Path, folder: Path, head: dict) -> dict:
    """Fill ``folder`` from the entry ``twin`` of the same content under another recording id: its files
    hardlinked (copied where the file system cannot), ``summary.json`` with this run's ``head`` over the twin's
    figures, ``ssim.png`` and ``report.html`` made again with this name. Returns the summary."""
    for p in sorted(twin.rglob("*")):
        rel = p.relative_to(twin)
        if p.is_dir() or rel.as_posix() in (*NAMED_FILES, cache.MANIFEST):
            continue
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        cache.link_or_copy(str(p), str(folder / rel))
    summary = {**json.loads((twin / infer_outputs.SUMMARY).read_text()), **head}
    summary["created"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    cache.write_json_atomic(folder / infer_outputs.SUMMARY, summary)
    infer_outputs.plot_ssim(folder, head["recording"], infer_outputs.read_columns(folder))
    report.write_report(folder, summary)
    return summary


def export(src: Path, out: Path, key: str, store: cache.Cache) -> bool:
    """Copy the cache entry ``src`` into ``out`` unless ``out`` already holds it; True when copied. A lock per
    ``out`` (in the cache ``store``) keeps two runs from swapping the same folder at once."""
    lock = store.stage_dir(STAGE) / f".out-{cache.hash_obj(str(out.resolve()))[:16]}.lock"
    with cache.file_lock(lock):
        infer_outputs.clean_leftovers(out)
        if infer_outputs.holds_export(out, src, key):
            return False
        cache.export_folder(src, out, infer_outputs.owned, infer_outputs.WHAT, infer_outputs.MARKER,
                            {"stage": STAGE, "version": VERSION, "key": key})
    return True


def describe(r: InferResult) -> str:
    s = r.summary
    if r.status == "reused":
        where = f"copied into {r.out}" if r.exported else f"{r.out} already holds it"
        head = (f"{r.name}: reused the cached result {r.cache_folder} (same input, checkpoint and parameters); "
                f"{where}")
    else:
        head = f"{r.name}: {s['frames']} frames in {s['seconds']:.1f} s ({s['frames_per_s']:.1f} frames/s)"
    t2 = s["table2"]
    return (f"{head}\n{r.name}: SSIM mean {t2['mean_ssim']:.4f}, std {t2['std_ssim']:.4f} "
            f"(left {s['ssim_left']['mean']:.4f}, right {s['ssim_right']['mean']:.4f}); "
            f"colour scale {s['colour_scale']['vmin_input_px']:.2f}..{s['colour_scale']['vmax_input_px']:.2f} "
            f"input px")


# ----------------------------------------------------------------------------------------------
# a manifest, and the command


def infer_manifest(manifest_path: str | Path, lm: LoadedModel, opts: InferOptions = InferOptions(), *,
                   split: str | None = None, shard: tuple[int, int] = (0, 1), out_root: Path | None = None,
                   adapt_cfg=None, engine=None, log: Callable[[str], None] = print,
                   store: cache.Cache | None = None) -> list[bulk.BulkRow]:
    """Infer every recording of a manifest (this shard's share) into ``out_root/<id>`` and the cache ``store`` as
    ``opts`` says;
    failures are reported and skipped. ``adapt_cfg`` (an ``AdaptConfig``): adapt ``lm`` to each recording first.
    ``engine`` (``pipeline.engine``; default local): how the recordings are run."""
    engine = engine or LocalEngine()
    store = store or cache.Cache.resolve()
    opts = dataclasses.replace(opts, progress=opts.progress and engine.inner_progress)
    recs = bulk.manifest_recordings(manifest_path, split)
    mine = bulk.shard_recordings(recs, *shard)
    if shard[1] > 1:
        log(f"shard {shard[0]}/{shard[1]}: {len(mine)} of {len(recs)} recordings")
    if adapt_cfg is not None and lm.path is not None:
        side_by_side_first(engine, mine, lm.path, adapt_cfg, opts.device, progress=opts.progress, log=log,
                           store=store)

    def run_one(rec) -> bulk.BulkRow:
        use = lm if adapt_cfg is None else adapted_model(rec, lm, adapt_cfg, opts.device, log=log,
                                                          progress=opts.progress, store=store)
        r = infer_recording(check_files(rec), use, opts, out=None if out_root is None else Path(out_root) / rec.id,
                            store=store)
        return bulk.BulkRow(rec.id, r.status, r.out, r.summary["frames"], r.summary["table2"]["mean_ssim"],
                            damaged=(r.summary.get("damaged_frames") or {}).get("count", 0))

    rows = engine.run(mine, run_one, log, store=store)
    index = report.write_index(Path(out_root) if out_root is not None else DEFAULT_OUT_ROOT, rows,
                               report.INDEX if shard[1] == 1 else f"index-{shard[0]}-of-{shard[1]}.html")
    if index is not None:
        log(f"index of the recordings: {index}")
    return rows


@dataclass(frozen=True)
class InferConfig:
    """One ``siamdepth infer`` run: what it reads (``input``), how (``options``), with which network
    (``checkpoint``, None: the latest training run's; or ``method``, a classical matcher,
    ``pipeline.baselines.CLASSICAL``), where it writes (``out``; None: ``outputs/<recording>``, or ``outputs/``
    for a manifest) and ``adapt`` (an ``AdaptConfig``: adapt the network to each recording first; None: not).
    Options that do not fit together fail here, naming the option, before any work starts."""

    input: RecordingInput
    options: InferOptions = InferOptions()
    checkpoint: Path | None = None
    method: str | None = None
    out: Path | None = None
    adapt: AdaptConfig | None = None

    def __post_init__(self):
        inp = self.input
        if inp.video is None and inp.manifest_path is None:
            raise SiamdepthError("give a VIDEO (file or recording id) or --manifest FILE")
        if inp.video is not None and (inp.shard is not None or inp.split is not None):
            raise SiamdepthError("--shard and --split apply to whole-manifest runs (no VIDEO)")
        if inp.video is None and (any(x is not None for x in (inp.right, inp.layout, inp.calib)) or inp.rectified):
            raise SiamdepthError("--right/--layout/--calib/--rectified describe one VIDEO; a manifest gives them "
                                 "per recording", inp.manifest_path)
        if inp.shard is not None:
            bulk.parse_shard(inp.shard)
        if self.options.save_frames < -1:
            raise SiamdepthError(f"--save-frames takes a number of frames (>= 1) or 'all', got "
                                 f"{self.options.save_frames}")
        if self.method is not None and (self.checkpoint is not None or self.adapt is not None):
            raise SiamdepthError(f"--method {self.method} runs a classical matcher: it takes no --checkpoint and "
                                 "no --adapt")
        if self.adapt is not None:
            self.adapt.validate()


def run(cfg: InferConfig, store: cache.Cache, *, engine=None, log: Callable[[str], None] = print) -> Path:
    """``siamdepth infer``: one recording (``cfg.input.video``) or every recording of ``cfg.input.manifest_path``
    (``engine``: how they are run; default local), into the cache ``store``. Returns the output folder (of a
    manifest: the folder holding one per recording); a manifest run with a failed recording ends in a
    ``SiamdepthError`` naming them, after the others are done."""
    inp, opts, out, adapt_cfg = cfg.input, cfg.options, cfg.out, cfg.adapt
    video, manifest_path = inp.video, inp.manifest_path
    rec = None
    if video is not None:  # bad input and a user's --out fail before a model is loaded
        rec = resolve_input(video, right=inp.right, layout=inp.layout, calib=inp.calib, rectified=inp.rectified,
                            manifest_path=manifest_path)
        check_input(rec)
        infer_outputs.check_out(Path(out) if out is not None else default_out(rec.id))
        if out is not None and adapt_cfg is not None and not opts.overwrite:
            infer_outputs.check_adapted_result(Path(out), rec.id, adapt_cfg)
    shard_kn = bulk.parse_shard(inp.shard) if video is None else (0, 1)
    dev = pick_device(opts.device)
    prec = pick_precision(dev, opts.precision)
    if cfg.method is not None:  # a classical matcher: its maps are checked and filled by itself (pipeline.baselines)
        lm = load_matcher(cfg.method)
        log(f"method: {cfg.method} (OpenCV / libelas, left-right checked and filled as in Table 2)")
    else:
        ckpt, why, arch = resolve_checkpoint(cfg.checkpoint, store)
        lm = load_model(ckpt, dev, expect_arch=arch)
        mc = lm.model_config
        log(f"checkpoint: {ckpt}{'' if why is None else f' ({why})'}: {mc.get('arch')} width {mc.get('width')}; "
            f"device {dev}, {prec}")
    opts = dataclasses.replace(opts, device=dev, precision=prec)
    if rec is not None:
        use = lm if adapt_cfg is None else adapted_model(rec, lm, adapt_cfg, dev, log=log, progress=opts.progress,
                                                          store=store)
        r = infer_recording(rec, use, opts, out=out, store=store)
        log(describe(r))
        log(str(r.out))
        return r.out
    rows = infer_manifest(manifest_path, lm, opts, split=inp.split, shard=shard_kn, out_root=out,
                          adapt_cfg=adapt_cfg, engine=engine, log=log, store=store)
    bulk.report(rows, manifest_path, log)
    return Path(out) if out is not None else DEFAULT_OUT_ROOT


__all__ = ["STAGE", "VERSION", "DEFAULT_OUT_ROOT", "InferConfig", "InferOptions", "InferResult", "declare", "infer_recording",
           "infer_manifest", "net_size", "resolve_checkpoint", "resolve_input", "run"]
