"""Self-contained HTML pages of infer results: ``report.html`` per recording, ``index.html`` per bulk run.

No network access and no JavaScript: styles inline, the plots (``ssim.png``, ``preview.png``) embedded as base64
``data:`` images, the disparity video embedded as a ``data:`` ``<video>`` up to ``EMBED_VIDEO_MAX`` bytes (linked
beyond), every file of the folder linked by its relative path, so the page works opened from disk, copied with
its folder, or served by any web server.
"""
from __future__ import annotations

import base64
import html
from pathlib import Path
from urllib.parse import quote

import cv2
import numpy as np

from pipeline.errors import warn
from pipeline.io import cache
from pipeline.plots import auto_disparity_range, colorize_disparity

REPORT = "report.html"
INDEX = "index.html"
EMBED_VIDEO_MAX = 24 << 20
STRIP_FRAMES = 6  # saved frames shown in the report's strip

STYLE = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1100px;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:.3em .6em;text-align:left}
th{background:#f3f3f3}img,video{max-width:100%;border:1px solid #ddd}.warn{background:#fff4d6;padding:.5em}
.failed{color:#a00}figure{display:inline-block;margin:.3em}figure img{display:block;width:260px}"""


def _data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"


def _disparity_png_uri(path: Path) -> str:
    """A 16-bit disparity PNG (x256) as a colour-mapped 8-bit PNG data URI (browsers show 16-bit grey as dark)."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0
    rgb = colorize_disparity(d[None], *auto_disparity_range(d, limit=(0.0, np.inf)))[0]
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return f"data:image/png;base64,{base64.b64encode(buf.tobytes()).decode('ascii')}"


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return "—"
    return f"{v:.{digits}f}" if isinstance(v, float) else html.escape(str(v))


MARK = "<!-- written by siamdepth -->"


def _page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html>\n{MARK}\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{STYLE}</style></head><body>\n{body}\n</body></html>\n")


def recording_report(folder: Path, summary: dict) -> str:
    """The HTML of one recording's infer output in ``folder`` (its ``summary.json`` as ``summary``)."""
    e = html.escape
    s, t2 = summary, summary.get("table2") or {}
    rows = [("recording", s.get("recording")), ("method", s.get("method")),
            ("checkpoint", (s.get("checkpoint") or {}).get("path")), ("frames", s.get("frames")),
            ("Table 2 mean SSIM", t2.get("mean_ssim")), ("Table 2 std SSIM", t2.get("std_ssim")),
            ("SSIM left / right", f"{_fmt((s.get('ssim_left') or {}).get('mean'))} / "
                                  f"{_fmt((s.get('ssim_right') or {}).get('mean'))}"),
            ("mean disparity (input px)", (s.get("disp_mean_px") or {}).get("mean")),
            ("median depth (mm)", (s.get("depth_median_mm") or {}).get("mean")),
            ("network size", "x".join(map(str, s.get("network_size") or []))),
            ("frames/s", s.get("frames_per_s")), ("damaged frames", (s.get("damaged_frames") or {}).get("count")),
            ("made", s.get("created")), ("cache key", s.get("key"))]
    table = "".join(f"<tr><th>{e(k)}</th><td>{v if k == 'SSIM left / right' else _fmt(v)}</td></tr>"
                    for k, v in rows)
    warnings = "".join(f'<p class="warn">warning: {e(w)}</p>' for w in s.get("warnings") or [])
    parts = [f"<h1>{e(str(s.get('recording', folder.name)))}: depth by {e(str(s.get('method', '?')))}</h1>",
             warnings, f"<table>{table}</table>"]
    for name, caption in (("ssim.png", "SSIM of the reconstructions over time"),
                          ("preview.png", "frames: input, disparity (bright = near), reconstruction, error")):
        if (folder / name).is_file():
            parts.append(f"<h2>{e(caption)}</h2><img alt=\"{e(name)}\" src=\"{_data_uri(folder / name, 'image/png')}\">")
    conf = sorted((folder / "confidence").glob("*.png"))[:STRIP_FRAMES] if (folder / "confidence").is_dir() else []
    if conf:  # the --save-frames strip: each saved frame's disparity and confidence
        cells = []
        for c in conf:
            d = folder / "disparity" / c.name
            cells.append(f"<figure><figcaption>frame {int(c.stem)}</figcaption>"
                         + (f'<img alt="disparity {c.stem}" src="{_disparity_png_uri(d)}">' if d.is_file() else "")
                         + f'<img alt="confidence {c.stem}" src="{_data_uri(c, "image/png")}"></figure>')
        parts.append("<h2>saved frames: disparity (bright = near) and confidence (white = reliable, black = "
                     "occluded or unreliable)</h2>" + "".join(cells))
    video = folder / "disparity.mp4"
    if video.is_file():
        src = _data_uri(video, "video/mp4") if video.stat().st_size <= EMBED_VIDEO_MAX else "disparity.mp4"
        parts.append(f'<h2>disparity video (rectified left | disparity)</h2><video controls muted src="{src}"></video>')
    files = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                   if p.is_file() and p.name != REPORT and not p.name.startswith("."))
    parts.append("<h2>files</h2><ul>" + "".join(f'<li><a href="{e(quote(f))}">{e(f)}</a></li>' for f in files)
                 + "</ul>")
    return _page(f"siamdepth: {s.get('recording', folder.name)}", "\n".join(parts))


def write_report(folder: Path, summary: dict) -> Path:
    """``folder/report.html`` of ``recording_report`` (atomic)."""
    path = Path(folder) / REPORT
    cache.write_text_atomic(path, recording_report(Path(folder), summary))
    return path


def bulk_index(root: Path, rows: list) -> str:
    """The HTML of a bulk run's ``index.html`` in ``root``: each recording (``bulk.BulkRow``) with its status
    (done / reused / failed with its reason), frames, mean SSIM and a link to its report."""
    e = html.escape
    body = ["<h1>siamdepth: recordings</h1>", "<table><tr><th>recording</th><th>status</th><th>frames</th>"
            "<th>mean SSIM</th><th>damaged frames</th><th>seconds</th><th>report</th></tr>"]
    for r in rows:
        link = "—"
        if r.out is not None and (Path(r.out) / REPORT).is_file():
            where, top = Path(r.out).resolve(), Path(root).resolve()
            href = quote(where.relative_to(top).as_posix()) if where.is_relative_to(top) else where.as_uri()
            link = f'<a href="{e(href)}/{REPORT}">{REPORT}</a>'
        status = e(r.status) + (f': <span class="failed">{e(r.error or "")}</span>' if r.status == "failed" else "")
        body.append(f"<tr><td>{e(r.name)}</td><td>{status}</td><td>{_fmt(r.frames)}</td><td>{_fmt(r.ssim)}</td>"
                    f"<td>{_fmt(r.damaged)}</td><td>{_fmt(r.seconds, 1)}</td><td>{link}</td></tr>")
    body.append("</table>")
    return _page("siamdepth: recordings", "\n".join(body))


def write_index(root: Path, rows: list, name: str = INDEX) -> Path | None:
    """``root/<name>`` (``index.html``) of ``bulk_index`` (atomic); such a file there that siamdepth did not write is
    left as it is (None, with a warning)."""
    path = Path(root) / name
    if path.exists() and MARK not in path.read_text(errors="replace")[:200]:
        warn("not replaced: this index.html was not written by siamdepth", path)
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text_atomic(path, bulk_index(Path(root), rows))
    return path


__all__ = ["REPORT", "INDEX", "recording_report", "write_report", "bulk_index", "write_index"]
