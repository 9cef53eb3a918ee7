"""Eval stage: the paper's Table 2 on held-out recordings, networks against ELAS / SGBM / BM.

``run_eval(...) -> EvalReport`` reads the test recordings of a manifest through the ingest stage's cache
(``ingest.ingest_recording(rec, size)``: rectified, resized to the training size), runs every method on the
same frames, and writes into ``out_dir`` (default ``outputs/eval/``), atomically (a temporary folder beside
it, renamed into place; a folder holding files that eval did not write is never replaced):

    table2.md, table2.csv   one row per method: mean_ssim, std_ssim (the paper's measure), epe_px,
                            epe_scaled_px (per-frame median scaling, ``metrics.epe_scaled``), bad1_pct,
                            bad3_pct, absrel, rmse_mm, density_pct (where GT exists), fps, frames, source,
                            note; plus the paper's own Table 2 figures as rows with source "paper"
    frames_<method>.csv     per frame: ssim_left, ssim_right and the GT metrics
    ssim_box.png            distribution of the per-image SSIMs per method (paper means as markers)
    qualitative.png         the paper's Fig. 2 on this data: input, GT, each method's D_l, one colour scale
    eval.json               settings, matcher parameters, device, frame selection (written last)

Measures (``pipeline.metrics``): SSIM (``models.ssim``) between I_l and I_l* = I_r(x - D_l) and between I_r
and I_r* = I_l(x + D_r), every method's maps through the same warp (``models.warp``); mean and std over all
per-image values, both views pooled (the paper: "SSIs are calculated between every pair of I_l and I_l*, and
I_r and I_r*"). Ground-truth metrics are on the left view, pixel-pooled over the frames that have GT, in pixels
of the evaluation resolution. Speed: frames/s of producing both disparity maps (networks: batches of
``batch_size`` pairs, transfers included, after one untimed warm-up batch), measured in the same run.
"""
from __future__ import annotations

import csv
import json
import math
import re
import shutil
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from pipeline import baselines, metrics
from pipeline.errors import SiamdepthError
from pipeline.io import cache
from pipeline.precision import pick_device

VERSION = 2
DEFAULT_OUT = Path("outputs/eval")
DEFAULT_SIZE = (192, 96)
DEFAULT_METHODS = ("ELAS", "SGBM", "BM", "nets")
NET_BATCH = 8
QUALITATIVE_FRAMES = 3

#: Ye et al., Table 2 (in-vivo partial nephrectomy, 3000 test pairs at 192x96, SSIM of reconstructions)
PAPER_TABLE2 = (("ELAS", 0.473, 0.079), ("SPS", 0.547, 0.092), ("Basic", 0.555, 0.106),
                ("Siamese", 0.604, 0.066))
PAPER_NOTE = "Ye et al. Table 2, their in-vivo nephrectomy test video (3000 pairs), not this data"
SPS_NOTE = "SPS (Yamaguchi et al. 2014) has no maintained Python package; not run here (the paper's figure is below)"

COLUMNS = ("method", "mean_ssim", "std_ssim", "epe_px", "epe_scaled_px", "bad1_pct", "bad3_pct", "absrel",
           "rmse_mm", "density_pct", "fps", "frames", "source", "note")
FRAME_COLUMNS = ("recording", "frame", "ssim_left", "ssim_right", "epe_px", "epe_scaled_px", "bad1_pct", "bad3_pct",
                 "absrel", "rmse_mm", "density_pct")
OUT_NAMES = ("table2.md", "table2.csv", "ssim_box.png", "qualitative.png", "eval.json")
_FRAMES_RE = re.compile(r"^frames_[A-Za-z0-9._-]+\.csv$")

Log = Callable[[str], None]


# ----------------------------------------------------------------------------------------------
# test data


@dataclass
class TestRecording:
    """One held-out recording at the evaluation size. ``frames``: (F, 2, H, W, 3) uint8 memmap; ``indices``:
    the evaluated frames; ``gt_left``/``gt_right``: (F, H, W) float32 px (NaN invalid) or None."""

    id: str
    folder: Path
    frames: np.ndarray
    indices: list[int]
    gt_left: np.ndarray | None
    gt_right: np.ndarray | None
    focal_px: float | None
    baseline_mm: float | None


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
                  max_frames: int | None = None, progress: bool = True, log: Log | None = None
                  ) -> list[TestRecording]:
    """Ingest (cached) the manifest's recordings of ``split`` at ``size`` and open their frames and GT."""
    from pipeline.io.manifest import load_manifest, select
    from pipeline.stages import ingest

    recs = select(load_manifest(manifest_path), split)
    if not recs:
        raise SiamdepthError(f"no recordings with split = '{split}'", manifest_path)
    folders = [ingest.ingest_recording(r, size, progress=progress, log=log) for r in recs]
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
        out.append(TestRecording(rec.id, folder, fr, idx, gl, gr, rect.get("focal_px"), rect.get("baseline_mm")))
    if not out:
        raise SiamdepthError("no test frames selected (check --max-frames / --stride)", manifest_path)
    return out


# ----------------------------------------------------------------------------------------------
# methods


def network_name(config: dict) -> str:
    """``Basic`` / ``Siamese`` plus a suffix per non-default setting: ``-<loss preset>`` (e.g. ``-plus``),
    ``-w<width>``, ``-md<max_disp>``."""
    m = config.get("model", {}) or {}
    name = {"basic": "Basic", "siamese": "Siamese"}.get(m.get("arch", "siamese"), str(m.get("arch")))
    preset = (config.get("loss") or {}).get("preset", "paper")
    if preset and preset != "paper":
        name += f"-{preset}"
    if float(m.get("width", 1.0)) != 1.0:
        name += f"-w{float(m['width']):g}"
    if float(m.get("max_disp", 0.3)) != 0.3:
        name += f"-md{float(m['max_disp']):g}"
    return name


def unique_names(names: list[str]) -> list[str]:
    """Make names unique in order: a repeated name gets ``-2``, ``-3``, ..."""
    out: list[str] = []
    for n in names:
        cand, k = n, 1
        while cand in out or (k > 1 and cand in names):
            k += 1
            cand = f"{n}-{k}"
        out.append(cand)
    return out


class NetMethod:
    """A trained StereoNet as a method: ``predict(left, right)`` on uint8 batches ``(B, H, W, 3)``."""

    dense = True

    def __init__(self, name: str, model, device: torch.device, checkpoint: Path, config: dict):
        self.name, self.model, self.device, self.checkpoint, self.config = name, model, device, checkpoint, config

    def predict(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray, None, None]:
        def t(a):
            x = torch.from_numpy(np.ascontiguousarray(a)).to(self.device).permute(0, 3, 1, 2)
            return x.float().div_(255.0)

        out = self.model.predict(t(left), t(right))
        d_l, d_r = out.disp_left[:, 0].float().cpu().numpy(), out.disp_right[:, 0].float().cpu().numpy()
        return d_l, d_r, None, None

    def settings(self) -> dict:
        return {"checkpoint": str(self.checkpoint), "model": self.config.get("model"),
                "loss_preset": (self.config.get("loss") or {}).get("preset"), "size": self.config.get("size"),
                "epoch": self.config.get("_epoch")}


class MatcherMethod:
    """A classical matcher (``pipeline.baselines``) as a method, frame by frame."""

    dense = False

    def __init__(self, matcher: baselines.Matcher):
        self.matcher, self.name = matcher, matcher.name

    def predict(self, left: np.ndarray, right: np.ndarray):
        res = [self.matcher.compute(a, b) for a, b in zip(left, right, strict=True)]
        return (np.stack([r.disp_left for r in res]), np.stack([r.disp_right for r in res]),
                np.stack([r.valid_left for r in res]), np.stack([r.valid_right for r in res]))

    def settings(self) -> dict:
        return self.matcher.settings()


def load_networks(checkpoints: list[Path], device: torch.device) -> list[NetMethod]:
    from pipeline.checkpoint import load_model

    loaded = []
    for p in checkpoints:
        lm = load_model(p, device)
        config = dict(lm.config)
        config["_epoch"] = lm.epoch
        loaded.append((Path(p), lm.model, config))
    names = unique_names([network_name(c) for _, _, c in loaded])
    return [NetMethod(n, m, device, p, c) for n, (p, m, c) in zip(names, loaded, strict=True)]


def resolve_size(nets: list[NetMethod], size: tuple[int, int] | None) -> tuple[int, int]:
    """The evaluation size: the checkpoints' training size (all must agree), else ``size``, else 192x96."""
    sizes = {}
    for n in nets:
        s = n.config.get("size")
        if s is None:
            raise SiamdepthError("checkpoint config has no training 'size'", n.checkpoint)
        sizes[tuple(int(v) for v in s)] = n.checkpoint
    if len(sizes) > 1:
        desc = ", ".join(f"{w}x{h} ({p})" for (w, h), p in sizes.items())
        raise SiamdepthError(f"checkpoints were trained at different sizes: {desc}; evaluate them separately")
    if sizes:
        (ck,) = sizes
        if size is not None and tuple(size) != ck:
            raise SiamdepthError(f"--size {size[0]}x{size[1]} differs from the checkpoints' training size "
                                 f"{ck[0]}x{ck[1]}", next(iter(sizes.values())))
        return ck
    return tuple(size) if size is not None else DEFAULT_SIZE


def parse_methods(text: str | None) -> list[str]:
    """``"ELAS,SGBM,BM,nets"`` (case-insensitive) -> canonical names, in the given order."""
    if text is None:
        return list(DEFAULT_METHODS)
    canon = {m.lower(): m for m in DEFAULT_METHODS}
    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        if part.lower() not in canon:
            raise SiamdepthError(f"unknown method '{part}' in --methods (choose from {', '.join(DEFAULT_METHODS)})")
        if canon[part.lower()] not in out:
            out.append(canon[part.lower()])
    if not out:
        raise SiamdepthError("--methods is empty")
    return out


# ----------------------------------------------------------------------------------------------
# evaluation of one method


@dataclass
class MethodResult:
    name: str
    source: str = "measured"
    note: str = ""
    frames: list[dict] = field(default_factory=list)
    ssim_left: np.ndarray | None = None
    ssim_right: np.ndarray | None = None
    gt: metrics.FrameGT | None = None
    gt_frames: int = 0
    density_all_pct: float = float("nan")  # % of all left-view pixels estimated (used where there is no GT)
    fps: float = float("nan")
    seconds: float = float("nan")
    settings: dict = field(default_factory=dict)
    qualitative: dict[int, np.ndarray] = field(default_factory=dict)  # global frame number -> D_l


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def evaluate_method(method, test_set: list[TestRecording], device: torch.device, batch_size: int = NET_BATCH,
                    qualitative: tuple[int, ...] = (), progress: bool = True) -> MethodResult:
    """Run ``method`` on every selected frame; SSIM of both reconstructions, GT metrics, speed."""
    res = MethodResult(method.name, settings=method.settings())
    acc = metrics.GTAccumulator()
    ssl, ssr = [], []
    elapsed, n_done, dens_num, dens_den = 0.0, 0, 0, 0
    total = sum(len(r.indices) for r in test_set)
    first = test_set[0]
    warm = first.frames[first.indices[: min(batch_size, len(first.indices))]]
    method.predict(warm[:, 0], warm[:, 1])  # warm-up (untimed)
    _sync(device)
    g = 0  # global frame number
    with tqdm(total=total, desc=f"eval {method.name}", unit="frame", disable=not progress, leave=False) as bar:
        for rec in test_set:
            for s in range(0, len(rec.indices), batch_size):
                idx = rec.indices[s:s + batch_size]
                pair = np.asarray(rec.frames[idx])  # (B, 2, H, W, 3)
                left, right = pair[:, 0], pair[:, 1]
                _sync(device)
                t0 = time.perf_counter()
                d_l, d_r, v_l, v_r = method.predict(left, right)
                _sync(device)
                elapsed += time.perf_counter() - t0
                dens_num += int(v_l.sum()) if v_l is not None else d_l.size  # left view, like the GT metrics
                dens_den += d_l.size
                tl = torch.from_numpy(left).to(device).permute(0, 3, 1, 2).float() / 255
                tr = torch.from_numpy(right).to(device).permute(0, 3, 1, 2).float() / 255
                sl, sr = metrics.reconstruction_ssim(tl, tr, torch.from_numpy(d_l)[:, None].to(device),
                                                     torch.from_numpy(d_r)[:, None].to(device))
                sl, sr = sl.double().cpu().numpy(), sr.double().cpu().numpy()
                ssl.append(sl)
                ssr.append(sr)
                for j, fi in enumerate(idx):
                    row = {"recording": rec.id, "frame": int(fi), "ssim_left": float(sl[j]),
                           "ssim_right": float(sr[j])}
                    if rec.gt_left is not None:
                        f = acc.add(d_l[j], rec.gt_left[fi], None if v_l is None else v_l[j],
                                    rec.focal_px, rec.baseline_mm)
                        res.gt_frames += 1
                        row.update({"epe_px": f.epe_px, "epe_scaled_px": f.epe_scaled_px,
                                    "bad1_pct": f.bad1_pct, "bad3_pct": f.bad3_pct,
                                    "absrel": f.absrel, "rmse_mm": f.rmse_mm, "density_pct": f.density_pct})
                    else:
                        dens = 100.0 * (float(v_l[j].mean()) if v_l is not None else 1.0)
                        row.update({"density_pct": dens})
                    res.frames.append(row)
                    if g in qualitative:
                        res.qualitative[g] = d_l[j].copy()
                    g += 1
                n_done += len(idx)
                bar.update(len(idx))
    res.ssim_left, res.ssim_right = np.concatenate(ssl), np.concatenate(ssr)
    res.gt = acc.totals() if res.gt_frames else None
    res.density_all_pct = 100.0 * dens_num / max(dens_den, 1)
    res.seconds = elapsed
    res.fps = n_done / elapsed if elapsed > 0 else float("inf")
    return res


# ----------------------------------------------------------------------------------------------
# tables


def _nan() -> float:
    return float("nan")


def summary_rows(results: list[MethodResult], unavailable: list[tuple[str, str]] | None = None,
                 paper: bool = True) -> list[dict]:
    """Table rows: measured methods, the unavailable ones, SPS (not run), then the paper's rows."""
    rows = []
    for r in results:
        mean, std = metrics.pooled_ssim(r.ssim_left, r.ssim_right)
        gt = r.gt
        rows.append({"method": r.name, "mean_ssim": mean, "std_ssim": std,
                     "epe_px": gt.epe_px if gt else _nan(),
                     "epe_scaled_px": gt.epe_scaled_px if gt else _nan(), "bad1_pct": gt.bad1_pct if gt else _nan(),
                     "bad3_pct": gt.bad3_pct if gt else _nan(), "absrel": gt.absrel if gt else _nan(),
                     "rmse_mm": gt.rmse_mm if gt else _nan(),
                     "density_pct": gt.density_pct if gt else r.density_all_pct,
                     "fps": r.fps, "frames": len(r.frames), "source": r.source, "note": r.note})
    for name, why in unavailable or []:
        rows.append({**{c: _nan() for c in COLUMNS}, "method": name, "frames": 0, "source": "not available",
                     "note": why})
    if paper:
        rows.append({**{c: _nan() for c in COLUMNS}, "method": "SPS", "frames": 0, "source": "not run",
                     "note": SPS_NOTE})
        for name, mean, std in PAPER_TABLE2:
            rows.append({**{c: _nan() for c in COLUMNS}, "method": name, "mean_ssim": mean, "std_ssim": std,
                         "frames": 3000, "source": "paper", "note": PAPER_NOTE})
    return rows


def _fmt(v, digits: int) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


_DIGITS = {"mean_ssim": 3, "std_ssim": 3, "epe_px": 2, "epe_scaled_px": 2, "bad1_pct": 1, "bad3_pct": 1, "absrel": 3,
           "rmse_mm": 2, "density_pct": 1, "fps": 1}


def write_table_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({c: ("" if isinstance(r.get(c), float) and not math.isfinite(r[c])
                            else (f"{r[c]:.6g}" if isinstance(r.get(c), float) else r.get(c, "")))
                        for c in COLUMNS})


def format_markdown(rows: list[dict], meta: dict) -> str:
    """Table 2 as markdown: measured rows first, then the paper's, with a header saying what was run."""
    w, h = meta["size"]
    head = ["Method", "Mean SSIM", "Std SSIM", f"EPE (px @ {w}x{h})", "EPE median-scaled", "bad-1 %", "bad-3 %", "abs-rel",
            "RMSE (mm)", "density %", "frames/s", "source"]
    keys = ["method", "mean_ssim", "std_ssim", "epe_px", "epe_scaled_px", "bad1_pct", "bad3_pct", "absrel", "rmse_mm",
            "density_pct", "fps", "source"]
    lines = [f"# Table 2: SSIM of reconstructions from estimated disparity ({meta['split']} split)", "",
             f"Data: {meta['frames']} frames of {', '.join(meta['recordings'])} from `{meta['manifest']}`, "
             f"rectified and resized to {w}x{h} (the training resolution); GT metrics (left view, pixel-pooled, "
             f"in {w}x{h} pixels) on {meta['gt_frames']} frames with ground truth. Device: {meta['device']}.",
             "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = []
        for k in keys:
            v = r.get(k)
            if k == "source" and v == "paper":
                v = "paper (their in-vivo data)"
            if k == "method" and r.get("source") == "measured" and r["method"] in meta.get("best", ()):
                v = f"**{v}**"
            cells.append(_fmt(v, _DIGITS.get(k, 3)))
        lines.append("| " + " | ".join(cells) + " |")
    notes = ["", "Notes:",
             "- Mean/Std SSIM: per-image SSIM (Gaussian window sigma 1.5) of I_l vs I_l* and I_r vs I_r*, "
             "both views pooled (as the paper); every method's disparity goes through the same warp.",
             "- EPE median-scaled: EPE after scaling each frame's D_l by median(GT) / median(D_l): the error of "
             "the map's shape without its global scale (an unseen scene's scale is a guess for a network that sees "
             "one image; a matcher measures it).",
             "- density: % of valid-GT pixels (all pixels without GT) that the method estimated itself, before "
             "its invalid pixels were filled (classical matchers: LR check, then the background-side row fill).",
             "- frames/s: both disparity maps per frame, measured in this run on this machine"
             f" (networks in batches of {meta['batch_size']}).",
             "- Rows with source `paper (their in-vivo data)` are the figures of Ye et al.'s Table 2, on their "
             "in-vivo partial-nephrectomy test video (3000 pairs at 192x96): a reference, not measured on this "
             "data."]
    for r in rows:
        if r.get("source") in ("not available", "not run"):
            notes.append(f"- {r['method']}: {r['source']}: {r['note']}")
    return "\n".join(lines + notes) + "\n"


def write_frames_csv(result: MethodResult, path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(FRAME_COLUMNS))
        w.writeheader()
        for row in result.frames:
            w.writerow({c: ("" if isinstance(row.get(c), float) and not math.isfinite(row[c])
                            else (f"{row[c]:.6g}" if isinstance(row.get(c), float) else row.get(c, "")))
                        for c in FRAME_COLUMNS})


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", name)


# ----------------------------------------------------------------------------------------------
# figures


def plot_ssim_box(results: list[MethodResult], path: Path) -> None:
    """Box plot of the pooled per-image SSIMs per method; the paper's mean +- std as grey markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2.0 + 1.2 * max(len(results), 1), 4.4), dpi=120, layout="constrained")
    data = [np.concatenate([r.ssim_left, r.ssim_right]) for r in results]
    names = [r.name for r in results]
    if data:
        ax.boxplot(data, showmeans=True)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=25, ha="right")
    paper = {n: (m, s) for n, m, s in PAPER_TABLE2}
    labelled = False
    for i, n in enumerate(names, start=1):
        base = n.split("-")[0]
        if base in paper:
            m, s = paper[base]
            ax.errorbar(i + 0.3, m, yerr=s, fmt="s", color="0.5", ms=4, capsize=3,
                        label=None if labelled else "paper mean +- std (their data)")
            labelled = True
    if labelled:
        ax.legend(loc="best", fontsize=8)
    ax.set_ylabel("SSIM of reconstruction (I_l, I_r pooled)")
    ax.set_title("Per-image SSIM per method")
    ax.grid(axis="y", alpha=0.3)
    fig.savefig(path)
    plt.close(fig)


def plot_qualitative(test_set: list[TestRecording], results: list[MethodResult], frames: tuple[int, ...],
                     path: Path) -> None:
    """The paper's Fig. 2 on this data: per chosen frame, the left input, the GT (where present) and each
    method's D_l, all disparities on ONE colour scale (brighter = larger disparity = nearer)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.plots import DEFAULT_CMAP, auto_disparity_range

    flat = [(rec, i) for rec in test_set for i in rec.indices]
    frames = tuple(f for f in frames if f < len(flat))
    has_gt = any(flat[f][0].gt_left is not None for f in frames)
    cols = 1 + int(has_gt) + len(results)
    gt_maps, maps = [], []
    for f in frames:
        rec, i = flat[f]
        if rec.gt_left is not None:
            gt_maps.append(rec.gt_left[i])
        maps += [r.qualitative[f] for r in results if f in r.qualitative]
    # one scale for every panel: the GT's range where there is GT (so that a wild method cannot squash it),
    # else the pooled range of the methods' maps
    sample = gt_maps or maps
    vmin, vmax = auto_disparity_range(np.stack(sample) if sample else np.zeros(1), limit=(0.0, np.inf))
    h, w = test_set[0].frames.shape[2:4]
    fig, axes = plt.subplots(len(frames), cols, figsize=(2.0 * cols + 0.8, (2.0 * h / w + 0.3) * len(frames)),
                             dpi=120, squeeze=False, layout="constrained")
    cmap = plt.get_cmap(DEFAULT_CMAP).with_extremes(bad="0.5")  # NaN (invalid GT) in grey
    im = None
    for row, f in enumerate(frames):
        rec, i = flat[f]
        ax = axes[row]
        ax[0].imshow(np.asarray(rec.frames[i, 0]))
        ax[0].set_title(f"{rec.id} #{i}: input I_l", fontsize=7)
        c = 1
        if has_gt:
            if rec.gt_left is not None:
                im = ax[c].imshow(rec.gt_left[i], cmap=cmap, vmin=vmin, vmax=vmax)
            ax[c].set_title("ground truth D_l", fontsize=7)
            c += 1
        for r in results:
            if f in r.qualitative:
                im = ax[c].imshow(r.qualitative[f], cmap=cmap, vmin=vmin, vmax=vmax)
            ax[c].set_title(r.name, fontsize=7)
            c += 1
        for a in ax:
            a.set_xticks([])
            a.set_yticks([])
    if im is not None:
        cb = fig.colorbar(im, ax=axes, fraction=0.03, pad=0.01)
        cb.set_label("disparity (px), brighter = nearer", fontsize=7)
    fig.savefig(path)
    plt.close(fig)


def qualitative_frames(total: int, n: int = QUALITATIVE_FRAMES) -> tuple[int, ...]:
    """``n`` frame numbers spread evenly over ``total`` frames (global numbering)."""
    if total <= 0 or n <= 0:
        return ()
    return tuple(sorted({int(round(x)) for x in np.linspace(0, total - 1, min(n, total) + 2)[1:-1]})) \
        if total > n else tuple(range(total))


# ----------------------------------------------------------------------------------------------
# atomic output folder


def _owned(p: Path) -> bool:
    return p.name in OUT_NAMES or bool(_FRAMES_RE.match(p.name))


def _check_replaceable(out: Path) -> None:
    cache.check_replaceable(out, _owned, "a siamdepth eval output")


# ----------------------------------------------------------------------------------------------
# the stage


@dataclass
class EvalReport:
    out_dir: Path
    rows: list[dict]
    markdown: str
    results: list[MethodResult]


def _reuse(out: Path, key: str) -> EvalReport | None:
    """The finished eval folder at ``out`` if it was made with this ``key`` (its ``eval.json`` is written
    into the folder before the folder is renamed into place, so a present file means a complete folder)."""
    try:
        if json.loads((out / "eval.json").read_text()).get("key") != key:
            return None
        with open(out / "table2.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        return EvalReport(out, rows, (out / "table2.md").read_text(), [])
    except (OSError, ValueError):
        return None


def run_eval(manifest_path: str | Path, split: str = "test", checkpoints: list[str | Path] = (),
             methods: list[str] | None = None, max_frames: int | None = None, stride: int = 1,
             size: tuple[int, int] | None = None, out_dir: str | Path = DEFAULT_OUT,
             device: str | torch.device | None = None, batch_size: int = NET_BATCH,
             n_qualitative: int = QUALITATIVE_FRAMES, progress: bool = True, log: Log | None = None
             ) -> EvalReport:
    """Evaluate every method on the same held-out frames and write the Table 2 folder (module docstring)."""
    log = log or (lambda s: None)
    manifest_path, out = Path(manifest_path), Path(out_dir)
    methods = list(methods) if methods is not None else list(DEFAULT_METHODS)
    _check_replaceable(out)  # fail before the work, not after
    dev = pick_device(device)
    checkpoints = [Path(c) for c in checkpoints]
    if "nets" in methods and not checkpoints:
        if methods != list(DEFAULT_METHODS):
            raise SiamdepthError("--methods asks for 'nets' but no --checkpoint was given")
        log("note: no --checkpoint given, evaluating the classical matchers only")
    nets = load_networks(checkpoints, dev) if "nets" in methods else []
    eval_size = resolve_size(nets, size)
    if nets and (eval_size[0] % 32 or eval_size[1] % 32):
        raise SiamdepthError(f"the networks need sides divisible by 32, got {eval_size[0]}x{eval_size[1]}")
    test_set = load_test_set(manifest_path, split, eval_size, stride, max_frames, progress, log)
    total = sum(len(r.indices) for r in test_set)
    qual = qualitative_frames(total, n_qualitative)

    runnable, unavailable = [], []
    for m in methods:
        if m == "nets":
            runnable += nets
            continue
        try:
            runnable.append(MatcherMethod(baselines.make_matcher(m, eval_size)))
        except baselines.BaselineUnavailable as e:
            log(f"note: {m}: not available ({e})")
            unavailable.append((m, str(e)))
    key = cache.stage_key("eval", VERSION, {
        "split": split, "methods": methods, "unavailable": [m for m, _ in unavailable], "stride": stride,
        "max_frames": max_frames, "size": list(eval_size), "batch_size": batch_size, "device": dev.type,
        "qualitative": n_qualitative}, {
        "recordings": [r.folder.name for r in test_set],  # ingest keys: content of videos, calibration, params
        "checkpoints": [cache.file_identity(c)["sha256"] for c in checkpoints]})
    reused = _reuse(out, key)
    if reused is not None:
        log(f"eval: reused {out} (same recordings, checkpoints and settings)")
        return reused
    results = [evaluate_method(m, test_set, dev, batch_size, qual, progress) for m in runnable]

    gt_frames = sum(len(r.indices) for r in test_set if r.gt_left is not None)
    rows = summary_rows(results, unavailable)
    measured = [r for r in rows if r["source"] == "measured"]
    best = {max(measured, key=lambda r: r["mean_ssim"])["method"]} if measured else set()
    meta = {"manifest": str(manifest_path), "split": split, "size": list(eval_size), "frames": total,
            "gt_frames": gt_frames, "recordings": [r.id for r in test_set], "device": _device_desc(dev),
            "batch_size": batch_size, "stride": stride, "max_frames": max_frames, "best": sorted(best)}
    md = format_markdown(rows, meta)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        (tmp / "table2.md").write_text(md)
        write_table_csv(rows, tmp / "table2.csv")
        for r in results:
            write_frames_csv(r, tmp / f"frames_{safe_name(r.name)}.csv")
        plot_ssim_box(results, tmp / "ssim_box.png")
        plot_qualitative(test_set, results, qual, tmp / "qualitative.png")
        summary = {**meta, "version": VERSION, "key": key, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                   "methods": {r.name: {"settings": r.settings, "seconds": r.seconds, "fps": r.fps,
                                        "frames": len(r.frames), "gt_frames": r.gt_frames}
                               for r in results},
                   "unavailable": dict(unavailable),
                   "ingest": {r.id: str(r.folder) for r in test_set}, "qualitative_frames": list(qual)}
        (tmp / "eval.json").write_text(json.dumps(summary, indent=2, sort_keys=True, default=str))
        _check_replaceable(out)
        cache.publish_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return EvalReport(out, rows, md, results)


def _device_desc(dev: torch.device) -> str:
    if dev.type == "cuda":
        return f"cuda ({torch.cuda.get_device_name(dev)})"
    import platform

    return f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


__all__ = ["run_eval", "EvalReport", "evaluate_method", "summary_rows", "format_markdown", "network_name",
           "unique_names", "resolve_size", "parse_methods", "select_frames", "load_test_set", "PAPER_TABLE2",
           "COLUMNS"]
