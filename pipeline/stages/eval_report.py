"""Table 2's files: the rows, their markdown and CSV, the per-frame CSVs and the two figures.

Pure rendering of ``MethodResult``s (``pipeline.stages.evaluate`` measures them): nothing here runs a method.

    table2.md, table2.csv   one row per method: mean_ssim, std_ssim (the paper's measure, both views pooled:
                            ``metrics.pooled_ssim``), epe_px, epe_scaled_px, bad1_pct, bad3_pct, absrel,
                            rmse_mm, delta125_pct (depths up to ``metrics.DEPTH_CAP_MM``), density_pct (where GT
                            exists), fps, frames, source ("measured", or
                            "reference" for the ground truth's own row), note; then the methods
                            that could not run, SPS (not run) and the paper's own Table 2 figures (source "paper")
    frames_<method>.csv     per frame: ssim_left, ssim_right and the GT metrics
    ssim_box.png            distribution of the per-image SSIMs per method (paper means as markers)
    qualitative.png         the paper's Fig. 2 on this data: input, GT, each method's D_l, one colour scale
"""
from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import metrics
from pipeline.plots import DEFAULT_CMAP, auto_disparity_range

QUALITATIVE_FRAMES = 3

#: Ye et al., Table 2 (in-vivo partial nephrectomy, 3000 test pairs at 192x96, SSIM of reconstructions)
PAPER_TABLE2 = (("ELAS", 0.473, 0.079), ("SPS", 0.547, 0.092), ("Basic", 0.555, 0.106),
                ("Siamese", 0.604, 0.066))
PAPER_NOTE = "Ye et al. Table 2, their in-vivo nephrectomy test video (3000 pairs), not this data"
SPS_NOTE = "SPS (Yamaguchi et al. 2014) has no maintained Python package; not run here (the paper's figure is below)"

COLUMNS = ("method", "mean_ssim", "std_ssim", "epe_px", "epe_scaled_px", "bad1_pct", "bad3_pct", "absrel",
           "rmse_mm", "delta125_pct", "density_pct", "fps", "frames", "source", "note")
FRAME_COLUMNS = ("recording", "frame", "ssim_left", "ssim_right", "epe_px", "epe_scaled_px", "bad1_pct", "bad3_pct",
                 "absrel", "rmse_mm", "delta125_pct", "density_pct")
TABLE_MD, TABLE_CSV, SSIM_BOX, QUALITATIVE = "table2.md", "table2.csv", "ssim_box.png", "qualitative.png"


@dataclass
class MethodResult:
    """One method measured on the test frames: per-frame rows (``FRAME_COLUMNS``), the per-image SSIMs of both
    views, the pixel-pooled GT totals, speed, its settings and the D_l maps of the qualitative frames."""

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
                     "rmse_mm": gt.rmse_mm if gt else _nan(), "delta125_pct": gt.delta125_pct if gt else _nan(),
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
           "rmse_mm": 2, "delta125_pct": 1, "density_pct": 1, "fps": 1}


def _csv_cell(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else ""
    return "" if v is None else v


def write_csv(rows: list[dict], columns: tuple[str, ...], path: Path) -> None:
    """``rows`` as CSV with ``columns``; floats to 6 significant digits, NaN and missing as empty cells."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns))
        w.writeheader()
        for r in rows:
            w.writerow({c: _csv_cell(r.get(c)) for c in columns})


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def format_markdown(rows: list[dict], meta: dict) -> str:
    """Table 2 as markdown: measured rows first, then the paper's, with a header saying what was run."""
    w, h = meta["size"]
    head = ["Method", "Mean SSIM", "Std SSIM", f"EPE (px @ {w}x{h})", "EPE median-scaled", "bad-1 %", "bad-3 %", "abs-rel",
            "RMSE (mm)", "δ<1.25 %", "density %", "frames/s", "source"]
    keys = ["method", "mean_ssim", "std_ssim", "epe_px", "epe_scaled_px", "bad1_pct", "bad3_pct", "absrel", "rmse_mm",
            "delta125_pct", "density_pct", "fps", "source"]
    lines = [f"# Table 2: SSIM of reconstructions from estimated disparity ({meta['split']} split)", "",
             f"Data: {meta['frames']} frames of {', '.join(meta['recordings'])} from `{meta['manifest']}`, "
             f"rectified and resized to {w}x{h} (the evaluation size); GT metrics (left view, pixel-pooled, "
             f"in {w}x{h} pixels) on {meta['gt_frames']} frames with ground truth; the depth figures (abs-rel, "
             f"RMSE, δ<1.25) over ground-truth depths up to {metrics.DEPTH_CAP_MM:g} mm (SCARED's cap). Device: "
             f"{meta['device']}.",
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
             "its invalid pixels were filled (LR check, then the background-side row fill; the networks' raw maps "
             "are dense).",
             "- Networks: their maps refined on the pair (OpenCV's variational refinement started from the "
             f"network's map, {meta.get('refine', 0)} solver calls, then one pass of neighbour propagation; 0: not "
             "refined), then checked and filled as "
             "the matchers' are unless eval.json's fill_occlusions is false.",
             "- frames/s: both disparity maps per frame, measured when the row was scored (networks in batches of "
             f"{meta['batch_size']}); a row an earlier eval scored is reused with its speed (eval.json's `rows`: "
             "each row's score entry, when and on which CPU it was measured).",
             "- Rows with source `paper (their in-vivo data)` are the figures of Ye et al.'s Table 2, on their "
             "in-vivo partial-nephrectomy test video (3000 pairs at 192x96): a reference, not measured on this "
             "data."]
    if any(r.get("source") == "reference" for r in rows):
        notes.append("- ground truth (source `reference`): the recordings' ground-truth disparity itself through the "
                     "same warp and SSIM, not a method: what the exact geometry scores (occluded pixels, "
                     "view-dependent light, noise and compression keep it below 1). A method above it fits the "
                     "images more closely than the scene's true depth does.")
    for r in rows:
        if r.get("source") in ("not available", "not run"):
            notes.append(f"- {r['method']}: {r['source']}: {r['note']}")
    return "\n".join(lines + notes) + "\n"


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", name)


def frames_csv_name(method: str) -> str:
    return f"frames_{safe_name(method)}.csv"


_FRAMES_RE = re.compile(r"^frames_[A-Za-z0-9._-]+\.csv$")


def is_report_file(name: str) -> bool:
    """A file name this module writes (the fixed files and ``frames_<method>.csv``)."""
    return name in (TABLE_MD, TABLE_CSV, SSIM_BOX, QUALITATIVE) or bool(_FRAMES_RE.match(name))


def write_report(folder: Path, results: list[MethodResult], rows: list[dict], meta: dict, test_set: list,
                 qualitative: tuple[int, ...]) -> str:
    """Write every file of the module docstring into ``folder``; returns the markdown."""
    md = format_markdown(rows, meta)
    (folder / TABLE_MD).write_text(md)
    write_csv(rows, COLUMNS, folder / TABLE_CSV)
    for r in results:
        write_csv(r.frames, FRAME_COLUMNS, folder / frames_csv_name(r.name))
    plot_ssim_box(results, folder / SSIM_BOX)
    plot_qualitative(test_set, results, qualitative, folder / QUALITATIVE)
    return md


# ----------------------------------------------------------------------------------------------
# figures


def plot_ssim_box(results: list[MethodResult], path: Path) -> None:
    """Box plot of the pooled per-image SSIMs per method; the paper's mean +- std as grey markers."""
    # lazy: matplotlib takes about a second to import; loaded only when a figure is drawn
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


def plot_qualitative(test_set: list, results: list[MethodResult], frames: tuple[int, ...],
                     path: Path) -> None:
    """The paper's Fig. 2 on this data: per chosen frame, the left input, the GT (where present) and each
    measured method's D_l, all disparities on ONE colour scale (brighter = larger disparity = nearer). ``test_set``:
    ``evaluate.TestRecording``s; ``frames``: global frame numbers (recordings' selected frames in order)."""
    # lazy: matplotlib takes about a second to import; loaded only when a figure is drawn
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    flat = [(rec, i) for rec in test_set for i in rec.indices]
    frames = tuple(f for f in frames if f < len(flat))
    results = qualitative_columns(results, frames)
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
        cb.set_label(f"disparity (px of the {w}x{h} evaluation size), brighter = nearer", fontsize=7)
    fig.savefig(path)
    plt.close(fig)


def qualitative_columns(results: list[MethodResult], frames: tuple[int, ...]) -> list[MethodResult]:
    """The methods ``plot_qualitative`` draws a column for: the measured ones with a map of at least one of
    ``frames`` (the ground truth has its own column; a row measured on other frames only, such as a held-out
    block the chosen frames miss, would be an empty column)."""
    return [r for r in results if r.source == "measured" and any(f in r.qualitative for f in frames)]


def qualitative_frames(total: int, n: int = QUALITATIVE_FRAMES) -> tuple[int, ...]:
    """``n`` frame numbers spread evenly over ``total`` frames (global numbering)."""
    if total <= 0 or n <= 0:
        return ()
    return tuple(sorted({int(round(x)) for x in np.linspace(0, total - 1, min(n, total) + 2)[1:-1]})) \
        if total > n else tuple(range(total))


__all__ = ["PAPER_TABLE2", "COLUMNS", "FRAME_COLUMNS", "MethodResult", "summary_rows", "format_markdown", "write_csv",
           "read_csv", "write_report", "is_report_file", "frames_csv_name", "plot_ssim_box", "plot_qualitative",
           "qualitative_columns", "qualitative_frames"]
