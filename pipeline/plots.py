"""Shared plotting helpers: disparity colour maps, SSIM-over-time plots, preview grids.

Colour convention (the paper's Fig. 2): **high values = near**. Disparity is inversely proportional to depth,
so a larger disparity (nearer surface) maps to a brighter colour of the perceptually uniform ``magma`` map.
The scale is always given explicitly (``vmin, vmax`` in pixels): callers choose it once per video
(``auto_disparity_range`` on the first frame, or ``0 .. max disparity``) and keep it fixed, so that colours
mean the same disparity in every frame (no per-frame normalisation flicker).

Figures are drawn with matplotlib's object API (``Figure`` + Agg canvas, no ``pyplot`` global state), so the
helpers are safe to call from worker threads and never open a window.
"""
from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

DEFAULT_CMAP = "magma"
NAN_COLOUR = (0, 0, 0)


@functools.lru_cache(maxsize=8)
def colormap_lut(name: str = DEFAULT_CMAP) -> np.ndarray:
    """The 256-entry RGB look-up table of a matplotlib colour map: ``(256, 3) uint8`` (read-only)."""
    # lazy: matplotlib takes about a second to import; loaded only when a figure is drawn
    from matplotlib import colormaps

    lut = (colormaps[name](np.linspace(0.0, 1.0, 256))[:, :3] * 255.0 + 0.5).astype(np.uint8)
    lut.setflags(write=False)
    return lut


def colorize_disparity(disp, vmin: float, vmax: float, cmap: str = DEFAULT_CMAP) -> np.ndarray:
    """Colour-map a disparity map with a FIXED scale: ``(..., H, W)`` float -> ``(..., H, W, 3) uint8`` RGB.

    ``vmin`` maps to the darkest colour, ``vmax`` to the brightest (high disparity = near = bright); values
    outside are clipped; NaN (invalid) pixels are black. Accepts numpy arrays or CPU torch tensors.
    """
    if not vmax > vmin:
        raise ValueError(f"colour scale needs vmax > vmin, got vmin={vmin}, vmax={vmax}")

    t = np.asarray(disp, dtype=np.float32) - np.float32(vmin)  # a new array: scaled in place below
    t *= np.float32(255.0 / (vmax - vmin))
    t += np.float32(0.5)
    nan = np.isnan(t)
    any_nan = bool(nan.any())
    if any_nan:
        t[nan] = 0.0
    np.clip(t, 0, 255, out=t)
    idx = t.astype(np.uint8)
    flat = idx.reshape(-1, idx.shape[-1]) if idx.ndim > 1 else idx.reshape(1, -1)
    out = cv2.LUT(cv2.merge([flat, flat, flat]), colormap_lut(cmap).reshape(256, 1, 3)).reshape(idx.shape + (3,))
    if any_nan:
        out[nan] = NAN_COLOUR
    return out


def auto_disparity_range(disp, lo_pct: float = 1.0, hi_pct: float = 99.0, margin: float = 0.1,
                         limit: tuple[float, float] | None = None) -> tuple[float, float]:
    """A colour scale from sample disparities (e.g. the first frame), to be frozen for a whole video.

    ``[p_lo, p_hi]`` of the finite values, widened by ``margin`` of its span on each side and clipped to
    ``limit`` (e.g. ``(0, max disparity)``). A (nearly) constant map gets ``[0, 2 * value]`` so that its
    colour sits mid-scale. Returns ``(vmin, vmax)`` with ``vmax > vmin``.
    """
    d = np.asarray(disp, dtype=np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        lo, hi = 0.0, 1.0
    else:
        lo, hi = (float(v) for v in np.percentile(d, [lo_pct, hi_pct]))
        span = hi - lo
        if span < 1e-3 * max(abs(hi), 1.0):
            lo, hi = 0.0, max(2.0 * hi, 1.0)
        else:
            lo, hi = lo - margin * span, hi + margin * span
    if limit is not None:
        lo, hi = max(lo, limit[0]), min(hi, limit[1])
    if not hi > lo:
        hi = lo + 1.0
    return float(lo), float(hi)


def side_by_side(*images: np.ndarray) -> np.ndarray:
    """Concatenate ``(H, W_i, 3) uint8`` images horizontally (all the same height)."""
    hs = {im.shape[0] for im in images}
    if len(hs) != 1:
        raise ValueError(f"images must share their height, got heights {sorted(hs)}")
    return np.ascontiguousarray(np.concatenate(images, axis=1))


def _figure(w_in: float, h_in: float):
    # lazy: matplotlib takes about a second to import; loaded only when a figure is drawn
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path: str | Path, dpi: int = 90) -> None:
    """Save a matplotlib figure to ``path`` atomically (a temporary file beside it, then ``os.replace``) and close
    it: a reader never sees a half-written picture."""
    # lazy: matplotlib takes about a second to import; loaded only when a figure is drawn
    import matplotlib.pyplot as plt

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    try:
        fig.savefig(tmp, dpi=dpi)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)


def ssim_figure(time_s: Sequence[float], series: Mapping[str, Sequence[float]], title: str = "SSIM over time",
                ylabel: str = "SSIM"):
    """The figure of ``plot_ssim_over_time``: the legend sits outside the axes, on their right, so that it
    covers no curve."""
    fig = _figure(9, 3.2)
    ax = fig.add_subplot(1, 1, 1)
    t = np.asarray(time_s, dtype=np.float64)
    for name, ys in series.items():
        y = np.asarray(ys, dtype=np.float64)
        label = f"{name} (mean {np.nanmean(y):.3f}, std {np.nanstd(y):.3f})" if y.size else name
        ax.plot(t, y, lw=1.0, marker="." if y.size < 50 else None, label=label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8)
    fig.tight_layout()
    return fig


def plot_ssim_over_time(path: str | Path, time_s: Sequence[float], series: Mapping[str, Sequence[float]],
                        title: str = "SSIM over time", ylabel: str = "SSIM") -> Path:
    """Line plot of per-frame values (e.g. ``{"left": ..., "right": ..., "mean": ...}``) against time (s);
    the legend carries each series' mean and std (the paper's Table 2 figures). Writes a PNG."""
    path = Path(path)
    ssim_figure(time_s, series, title, ylabel).savefig(path)
    return path


def plot_over_seeds(path: str | Path, panels: Mapping[str, Mapping[str, Sequence[float]]],
                    title: str = "Figures over training seeds") -> Path:
    """One panel per measure (``panels[ylabel]``), one box per method (``panels[ylabel][label]``: its values,
    one per training seed) with every value drawn as a dot beside it: with three seeds the box alone hides
    them. A deterministic method has one value (a line). Writes a PNG atomically (``save_figure``)."""
    fig = _figure(sum(1.4 + 0.7 * len(series) for series in panels.values()) or 4.0, 4.6)
    axes = fig.subplots(1, max(len(panels), 1), squeeze=False)[0]
    for ax, (ylabel, series) in zip(axes, panels.items(), strict=False):
        names = list(series)
        data = [np.asarray(series[n], dtype=np.float64) for n in names]
        ax.boxplot(data, widths=0.5)
        for i, v in enumerate(data, start=1):
            ax.plot(np.full(v.shape, i + 0.32), v, ".", color="C0", ms=6)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(ylabel)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    return Path(path)


def save_preview_grid(path: str | Path, rows: Sequence[Sequence[np.ndarray]], col_titles: Sequence[str],
                      row_titles: Sequence[str] | None = None, title: str | None = None,
                      colorbar: tuple[float, float, str] | None = None, cmap: str = DEFAULT_CMAP,
                      panel_width_in: float = 3.0) -> Path:
    """A grid of RGB (or grey) images: ``rows[i][j]`` at row i, column j, with column/row titles.

    ``colorbar=(vmin, vmax, label)`` adds a bar for the disparity colour scale (``cmap``). Writes a PNG.
    """
    path = Path(path)
    n_rows, n_cols = len(rows), max(len(r) for r in rows)
    h, w = rows[0][0].shape[:2]
    panel_h = panel_width_in * h / w
    fig = _figure(panel_width_in * n_cols + (1.1 if colorbar else 0.2), panel_h * n_rows + 0.6 + (0.3 if title else 0))
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    for i, row in enumerate(rows):
        for j in range(n_cols):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j < len(row):
                im = row[j]
                ax.imshow(im, cmap=None if im.ndim == 3 else "gray", interpolation="nearest")
            else:
                ax.axis("off")
            if i == 0 and j < len(col_titles):
                ax.set_title(col_titles[j], fontsize=9)
            if j == 0 and row_titles is not None and i < len(row_titles):
                ax.set_ylabel(row_titles[i], fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    if colorbar is not None:
        # lazy: matplotlib takes about a second to import; loaded only when a figure is drawn
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        vmin, vmax, label = colorbar
        fw = fig.get_figwidth()
        fig.subplots_adjust(right=1 - 1.0 / fw)
        cax = fig.add_axes((1 - 0.85 / fw, 0.12, 0.15 / fw, 0.76))
        fig.colorbar(ScalarMappable(Normalize(vmin, vmax), cmap=cmap), cax=cax, label=label)
    fig.savefig(path)
    return path


__all__ = ["colormap_lut", "colorize_disparity", "auto_disparity_range", "side_by_side", "ssim_figure",
           "plot_ssim_over_time", "plot_over_seeds",
           "save_preview_grid", "DEFAULT_CMAP"]
