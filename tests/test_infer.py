"""Tests of the infer stage (pipeline/stages/infer.py, infer_stream.py, bulk.py; pipeline/io/infer_outputs.py),
its CLI and the plotting helpers (pipeline/plots.py).

Inputs are tiny (views 128x64, network 64x32, 14 frames, a width-0.125 StereoNet), generated here:
lossless FFV1 side-by-side clips of a texture shifted by a known disparity, an OpenCV YAML calibration.
"""
from __future__ import annotations

import csv
import json
import re
import warnings
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from models import scoring
from models.refine import WARPS
from models.scoring import PostprocessConfig
from models.stereo import StereoNet, StereoNetConfig, StereoOutput
from pipeline import bulk
from pipeline.checkpoint import LoadedModel, save_checkpoint
from pipeline.errors import SiamdepthError, SiamdepthWarning
from pipeline.inputs import RecordingInput
from pipeline.io import cache
from pipeline.io import calib as C
from pipeline.io import infer_outputs as outputs
from pipeline.io.manifest import Recording
from pipeline.io.video import VideoWriter, iter_frames, probe
from pipeline.plots import auto_disparity_range, colorize_disparity, colormap_lut
from pipeline.stages import infer, infer_stream
from pipeline.stages.adapt import AdaptConfig

VIEW_W, VIEW_H, NET = 128, 64, (64, 32)
TRUE_D = 8  # input pixels (4 network pixels)
FRAMES = 14  # not a multiple of the batch size (8)
FOCAL, BASELINE = 100.0, 5.0


# ----------------------------------------------------------------------------------------------
# inputs


def texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return cv2.GaussianBlur(noise, (0, 0), 1.5)


def write_clip(path: Path, frames: int = FRAMES, d: int = TRUE_D, seed: int = 0, w: int = VIEW_W,
               h: int = VIEW_H) -> Path:
    """Side-by-side lossless clip: left(x) = B(x), right(x) = B(x + d), so left(x) = right(x - d)."""
    base = texture(h, w + d + frames, seed)
    with VideoWriter(path, 25, lossless=True) as vw:
        for t in range(frames):
            b = base[:, t:t + w + d]
            vw.write(np.concatenate([b[:, :w], b[:, d:d + w]], axis=1))
    return path


def write_calib(path: Path, size=(VIEW_W, VIEW_H)) -> Path:
    w, h = size
    K = np.array([[FOCAL, 0, (w - 1) / 2], [0, FOCAL, (h - 1) / 2], [0, 0, 1]])
    C.write_calibration_yaml(path, C.StereoCalibration(K, np.zeros(5), K, np.zeros(5), np.eye(3),
                                                       np.array([-BASELINE, 0.0, 0.0]), (w, h)))
    return path


def tiny_net(seed: int = 0, calibrated: bool = False, varied: bool = False) -> StereoNet:
    """Width-0.125 StereoNet. ``calibrated``: BatchNorm statistics of textured images (activations keep their
    scale); ``varied``: also a conv0 that spreads disparities over the model's range (untrained conv0 gives an
    almost constant map)."""
    torch.manual_seed(seed)
    net = StereoNet(StereoNetConfig(width=0.125))
    if calibrated or varied:
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.momentum = None  # cumulative average of one batch = its statistics
        x = torch.from_numpy(np.stack([texture(NET[1], NET[0], s) for s in range(4)])).permute(0, 3, 1, 2) / 255
        with torch.no_grad():
            net.train()(x, x.flip(-1))
            if varied:
                net.autoencoder.conv0.weight.normal_(0, 0.3)
                net.autoencoder.conv0.bias.zero_()
    return net.eval()


def write_ckpt(path: Path, net: StereoNet) -> Path:
    return save_checkpoint(path, model=net, epoch=1,
                           config={"name": "tiny", "model": asdict(net.cfg), "size": list(NET)})


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Tiny tensors: one intra-op thread avoids waking (or spinning) OpenMP workers next to the pipeline's
    decode/encode threads on a small shared machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("infer-data")
    return {
        "clip": write_clip(root / "clip.mkv"),
        "clip2": write_clip(root / "clip2.mkv", frames=9, seed=1),
        "calib": write_calib(root / "calib.yaml"),
        "ckpt": write_ckpt(root / "tiny.pt", tiny_net(varied=True)),
        "root": root,
    }


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def count_frames(path: Path) -> int:
    return sum(1 for _ in iter_frames(path))


def infer_args(data, out: Path, *extra: str) -> list[str]:
    return ["infer", str(data["clip"]), "--calib", str(data["calib"]), "--checkpoint", str(data["ckpt"]),
            "--out", str(out), "--precision", "fp32", *extra]


def one_error_line(output: str) -> str:
    lines = [ln for ln in output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), output
    return lines[0]


# ----------------------------------------------------------------------------------------------
# plots


def test_colorize_fixed_scale_high_is_bright():
    lut = colormap_lut()
    lum = lut.astype(float) @ [0.299, 0.587, 0.114]
    assert np.all(np.diff(lum) > -1.0) and lum[-1] > lum[0] + 200  # magma: monotonic, bright = high = near
    d = np.array([[-5.0, 0.0, 5.0, 10.0, 20.0, np.nan]])
    rgb = colorize_disparity(d, 0.0, 10.0)
    assert rgb.shape == (1, 6, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[0, 0], lut[0])  # clipped below
    np.testing.assert_array_equal(rgb[0, 2], lut[128])  # 5 of 0..10 -> index round(127.5)
    np.testing.assert_array_equal(rgb[0, 3], lut[255])
    np.testing.assert_array_equal(rgb[0, 4], lut[255])  # clipped above
    np.testing.assert_array_equal(rgb[0, 5], [0, 0, 0])  # NaN: black
    # the same value gets the same colour in any frame: no per-frame normalisation
    a, b = colorize_disparity(np.full((2, 2), 3.0), 0, 10), colorize_disparity(np.array([[3.0, 9.0]]), 0, 10)
    np.testing.assert_array_equal(a[0, 0], b[0, 0])
    with pytest.raises(ValueError, match="vmax > vmin"):
        colorize_disparity(d, 1.0, 1.0)
    assert auto_disparity_range(np.full((4, 4), 3.0)) == (0.0, 6.0)
    lo, hi = auto_disparity_range(np.linspace(10, 20, 101), limit=(0, 19))
    assert lo == pytest.approx(10.1 - 0.98) and hi == 19


def test_ssim_legend_covers_no_curve():
    from pipeline.plots import ssim_figure

    t = np.arange(300) / 25
    series = {"left": 0.80 + 0.15 * np.sin(t), "right": 0.95 - 0.1 * np.cos(t), "mean": 0.9 + 0 * t}
    fig = ssim_figure(t, series)
    fig.canvas.draw()
    ax, = fig.axes
    legend, plot_area = ax.get_legend().get_window_extent(), ax.get_window_extent()
    assert not legend.overlaps(plot_area)  # beside the axes, whatever the curves do
    assert legend.x1 <= fig.bbox.x1 + 1 and legend.y0 >= fig.bbox.y0 - 1  # and inside the picture
    assert [t.get_text().split(" (")[0] for t in ax.get_legend().get_texts()] == ["left", "right", "mean"]


def test_preview_colour_bar_is_in_input_pixels(tmp_path, monkeypatch):
    """preview.png's bar uses the unit of ssim.csv and summary.json's colour_scale.*_input_px."""
    import array

    from pipeline import plots

    bars = []
    monkeypatch.setattr(plots, "plot_ssim_over_time", lambda *a, **k: None)
    monkeypatch.setattr(plots, "save_preview_grid", lambda *a, colorbar=None, **k: bars.append(colorbar))
    values = {c: array.array("d", [0.5]) for c in ("time_s", "ssim_left", "ssim_right", "ssim_mean")}
    res = infer_stream.StreamResult(1, 1.0, values, (2.0, 6.0), [], [])
    outputs.write_plots(tmp_path, "rec", res, {"disp_scale_to_input_px": 2.5, "table2": {"mean_ssim": 0.5}})
    assert bars == [(5.0, 15.0, "disparity (input px), bright = near")]
    # maps at an output size: the colours are in output pixels
    outputs.write_plots(tmp_path, "rec", res, {"disp_scale_to_input_px": 2.5, "disp_scale_output_to_input_px": 1.25,
                                               "table2": {"mean_ssim": 0.5}})
    assert bars[-1] == (2.5, 7.5, "disparity (input px), bright = near")


# ----------------------------------------------------------------------------------------------
# the per-batch function


class ShiftStub(nn.Module):
    """A 'network' that returns the true constant disparity (network pixels) for both views."""

    def __init__(self, d: float):
        super().__init__()
        self.d = d

    def predict(self, left, right):
        d = torch.full_like(left[:, :1], self.d)
        return StereoOutput(d, d.clone())


def shifted_batch(d_net: int, n: int = 2):
    base = texture(NET[1], NET[0] + d_net, 3)
    left, right = base[:, :NET[0]], base[:, d_net:d_net + NET[0]]
    t = torch.from_numpy(np.stack([left, right]))[None].repeat(n, 1, 1, 1, 1)
    return infer_stream.frames_to_tensors(t)


def test_infer_batch_known_disparity_stub():
    left, right = shifted_batch(4)
    res = infer_stream.infer_batch(ShiftStub(4.0), left, right, disp_scale=2.0, focal_baseline=FOCAL * BASELINE)
    s = res.stats
    assert torch.all(s["ssim_left"] > 0.9) and torch.all(s["ssim_right"] > 0.9)
    torch.testing.assert_close(s["disp_mean_px"], torch.full((2,), 8.0))  # 4 network px x 2 = input px
    torch.testing.assert_close(s["disp_p95_px"], torch.full((2,), 8.0))
    torch.testing.assert_close(s["lr_consistency_px"], torch.zeros(2))
    torch.testing.assert_close(s["depth_median_mm"], torch.full((2,), FOCAL * BASELINE / 8.0))
    # away from the border columns the reconstruction is the left image exactly
    torch.testing.assert_close(res.recon_left[..., 4:], left.float()[..., 4:])
    # a wrong disparity reconstructs worse
    wrong = infer_stream.infer_batch(ShiftStub(0.0), left, right).stats
    assert torch.all(wrong["ssim_left"] < s["ssim_left"] - 0.2)


def test_bf16_matches_fp32_within_tolerance():
    """bf16 autocast (the CPU default where the CPU has bf16) vs fp32, on a freshly initialised tiny net with
    BatchNorm statistics of textured images (what an epoch-0 checkpoint gives). Tolerances: disparity within
    0.5 % of the model's range (max_disp * W) on average and 2 % at worst, per-frame SSIM within 0.005.
    (A random network is a worst case: its max-unpooling indices flip at near-ties; trained nets are smoother.)"""
    net = tiny_net(seed=1, calibrated=True).to_channels_last()
    left, right = shifted_batch(4, n=3)
    ref = infer_stream.infer_batch(net, left, right, precision="fp32")
    low = infer_stream.infer_batch(net, left, right, precision="bf16")
    rng = 0.3 * NET[0]
    for a, b in ((low.disp_left, ref.disp_left), (low.disp_right, ref.disp_right)):
        diff = (a - b).abs()
        assert 0 < diff.mean() < 0.005 * rng and diff.max() < 0.02 * rng, (diff.mean(), diff.max())
    for k in ("ssim_left", "ssim_right", "disp_mean_px", "lr_consistency_px"):
        tol = 0.005 if k.startswith("ssim") else 0.005 * rng
        assert (low.stats[k] - ref.stats[k]).abs().max() < tol, k


# ----------------------------------------------------------------------------------------------
# one recording, end to end


def _propagate_np(d: np.ndarray, src: np.ndarray, ref: np.ndarray, sign: int) -> np.ndarray:
    """The neighbour propagation (models.refine.propagate) written out in numpy: each pixel takes, of the 3x3
    neighbourhood's disparities (edge-replicated, row-major), the first with the smallest 3x3 box mean (over
    the pixels inside the image) of the channel-mean |src - ref(x + sign d)|, ref read by np.interp."""
    h, w = d.shape
    padded, xs = np.pad(d, 1, mode="edge"), np.arange(w, dtype=np.float64)
    ones = np.pad(np.ones((h, w)), 1)
    count = sum(ones[i:i + h, j:j + w] for i in range(3) for j in range(3))
    best, best_cost = d.copy(), np.full((h, w), np.inf)
    for i in range(3):
        for j in range(3):
            c = padded[i:i + h, j:j + w]
            x = np.clip(xs + sign * c, 0, w - 1)
            warped = np.stack([np.stack([np.interp(x[y], xs, ref[y, :, ch]) for ch in range(3)], -1)
                               for y in range(h)])
            e = np.pad(np.abs(src - warped).mean(-1), 1)
            cost = sum(e[a:a + h, b:b + w] for a in range(3) for b in range(3)) / count
            better = cost < best_cost
            best[better], best_cost[better] = c[better], cost[better]
    return best


def independent_reference(data, frame: int, fill: bool = True, refine: bool | int = True) -> dict:
    """SSIM of frame ``frame`` recomputed without pipeline.stages.infer: decode, split, OpenCV rectify, resize,
    the network in fp32, (``refine``: OpenCV's variational refinement of each map, called here directly;
    ``fill``: the matchers' left-right check and background fill, numpy, per map), models.warp, models.ssim
    and skimage. ``refine``: True (the default solver calls) or a number of calls."""
    from skimage.metrics import structural_similarity

    from models.ssim import ssim
    from models.warp import reconstruct_left, reconstruct_right
    from pipeline.baselines import fill_invalid, lr_consistency
    from pipeline.checkpoint import load_model

    raw = list(iter_frames(data["clip"]))[frame]
    left, right = raw[:, :VIEW_W], raw[:, VIEW_W:]
    rect = C.compute_rectification(C.read_calibration(data["calib"]), (VIEW_W, VIEW_H), alpha=0.0)
    left, right = C.rectify_pair(left, right, rect)
    left, right = (cv2.resize(x, NET, interpolation=cv2.INTER_AREA) for x in (left, right))
    model = load_model(data["ckpt"]).model
    tl, tr = (torch.from_numpy(x).permute(2, 0, 1)[None].float() / 255 for x in (left, right))
    with torch.no_grad():
        out = model.predict(tl, tr)
    d_l, d_r = out.disp_left, out.disp_right
    if refine:
        from models.refine import FIXED_POINT_ITERATIONS, WARPS

        gl, gr = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (left, right))
        vr = cv2.VariationalRefinement_create()
        vr.setFixedPointIterations(FIXED_POINT_ITERATIONS)
        maps = []
        for src, dst, d, sign in ((gl, gr, d_l, -1.0), (gr, gl, d_r, 1.0)):
            u = (sign * d[0, 0].numpy()).astype(np.float32)
            v = np.zeros_like(u)
            for _ in range(WARPS if refine is True else int(refine)):
                vr.calcUV(src, dst, u, v)
            maps.append(np.maximum(sign * u, 0))
        fl, fr = (x.astype(np.float64) / 255 for x in (left, right))
        d_l, d_r = (torch.from_numpy(_propagate_np(m, s, r, sign).astype(np.float32))[None, None]
                    for m, s, r, sign in ((maps[0], fl, fr, -1), (maps[1], fr, fl, +1)))
    if fill:
        a, b = d_l[0, 0].numpy(), d_r[0, 0].numpy()
        v_l, v_r = lr_consistency(a, b, np.ones_like(a, bool), np.ones_like(b, bool))
        d_l, d_r = (torch.from_numpy(fill_invalid(d, v))[None, None] for d, v in ((a, v_l), (b, v_r)))
    rec_l = reconstruct_left(tr, d_l)
    rec_r = reconstruct_right(tl, d_r)
    sk = structural_similarity(tl[0].numpy().astype(np.float64), rec_l[0].numpy().astype(np.float64),
                               gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1,
                               channel_axis=0)
    return {"ssim_left": float(ssim(tl, rec_l)), "ssim_right": float(ssim(tr, rec_r)), "skimage_left": sk,
            "disp_mean_px": float(d_l.mean()) * VIEW_W / NET[0]}


def scoring_core_pooled(data, fill: bool = True, refine: bool = True) -> float:
    """The recording's mean SSIM as eval computes it: ``models.scoring.score_network`` (fp32) over every frame
    in one batch, pooled by ``metrics.pooled_ssim``."""
    from models.scoring import score_network
    from pipeline.checkpoint import load_model
    from pipeline.io import stereo_io
    from pipeline.metrics import pooled_ssim

    src = stereo_io.open_source(data["clip"], "side-by-side")
    rect = stereo_io.load_rectification(data["calib"], src.view_size)
    with src:
        frames = np.concatenate(list(infer_stream.decode_batches(src, rect, NET, batch_size=8)))
    left, right = infer_stream.frames_to_tensors(torch.from_numpy(frames))
    with torch.inference_mode():
        _, _, s_l, s_r = score_network(load_model(data["ckpt"]).model, left, right, "fp32",
                                       PostprocessConfig(refine_calls=WARPS if refine else 0, fill=fill))
    return pooled_ssim(s_l.numpy(), s_r.numpy())[0]


def test_infer_outputs(data, tmp_path, run_cli):
    out = tmp_path / "out"
    r = run_cli(*infer_args(data, out, "--save-raw"))
    assert r.exit_code == 0, r.output
    assert str(out) in r.output and "SSIM mean" in r.output
    assert {p.name for p in out.iterdir()} == {*outputs.OUTPUT_FILES, outputs.MARKER, outputs.RAW_DIR}
    # the video: as many frames as the input, same fps, left view | colour-mapped disparity, at the output size
    # (native: the rectified view's)
    src, vid = probe(data["clip"]), probe(out / "disparity.mp4")
    assert count_frames(out / "disparity.mp4") == FRAMES == count_frames(data["clip"])
    assert (vid.width, vid.height) == (2 * VIEW_W, VIEW_H) and vid.fps == pytest.approx(src.fps)
    # the CSV: every column, one row per frame
    rows = read_csv(out / "ssim.csv")
    assert list(rows[0]) == [*outputs.CSV_COLUMNS, outputs.DEPTH_COLUMN]
    assert [int(r["frame"]) for r in rows] == list(range(FRAMES))
    assert float(rows[5]["time_s"]) == pytest.approx(5 / 25)
    for row in rows:
        assert float(row["ssim_mean"]) == pytest.approx((float(row["ssim_left"]) + float(row["ssim_right"])) / 2,
                                                        abs=2e-6)
        assert float(row["disp_p5_px"]) <= float(row["disp_mean_px"]) <= float(row["disp_p95_px"])
    # SSIM column == an independent recomputation of that frame
    ref = independent_reference(data, 11)
    assert float(rows[11]["ssim_left"]) == pytest.approx(ref["ssim_left"], abs=1e-4)
    assert float(rows[11]["ssim_right"]) == pytest.approx(ref["ssim_right"], abs=1e-4)
    assert float(rows[11]["ssim_left"]) == pytest.approx(ref["skimage_left"], abs=1e-3)
    assert float(rows[11]["disp_mean_px"]) == pytest.approx(ref["disp_mean_px"], rel=1e-4)
    # the summary: Table 2 figures, checkpoint identity, colour scale
    s = json.loads((out / "summary.json").read_text())
    both = [float(r["ssim_left"]) for r in rows] + [float(r["ssim_right"]) for r in rows]
    assert s["frames"] == FRAMES and s["table2"]["n"] == 2 * FRAMES
    assert s["table2"]["mean_ssim"] == pytest.approx(np.mean(both), abs=1e-5)
    assert s["table2"]["std_ssim"] == pytest.approx(np.std(both), abs=1e-5)
    assert s["ssim_left"]["mean"] == pytest.approx(np.mean(both[:FRAMES]), abs=1e-5)
    assert s["table2"]["mean_ssim"] == pytest.approx(scoring_core_pooled(data), abs=1e-5)  # what eval computes
    import hashlib

    assert s["checkpoint"]["sha256"] == hashlib.sha256(data["ckpt"].read_bytes()).hexdigest()
    assert s["model"]["width"] == 0.125 and s["colour_scale"]["vmax_px"] > s["colour_scale"]["vmin_px"]
    # raw disparity: network pixels, documented scale, depth in mm
    chunks = list(outputs.load_raw(out))
    frames = np.concatenate([c["frames"] for c in chunks])
    assert frames.tolist() == list(range(FRAMES))
    d = np.concatenate([c["disp_left"] for c in chunks]).astype(np.float64)
    assert d.shape == (FRAMES, NET[1], NET[0])
    scale = json.loads((out / outputs.RAW_DIR / "index.json").read_text())["disp_scale_to_input_px"]
    assert scale == VIEW_W / NET[0]
    assert d[11].mean() * scale == pytest.approx(float(rows[11]["disp_mean_px"]), rel=2e-3)  # float16
    depth = np.concatenate([c["depth_mm"] for c in chunks])
    fb = s["focal_px"] * s["baseline_mm"]
    np.testing.assert_allclose(depth[3], fb / (d[3] * scale), rtol=2e-3)


@pytest.mark.parametrize("refine", [False, True])
def test_known_disparity_end_to_end(data, tmp_path, refine):
    """Replace the network by a stub returning the true disparity: SSIM is high and the CSV gives the true
    disparity in INPUT pixels (stub: 4 network px, input 2x the network width -> 8 px) and its depth; the
    refinement (default) keeps the true map where it is (within 0.01 px)."""
    lm = LoadedModel(ShiftStub(TRUE_D * NET[0] / VIEW_W),
                           {"model": {"arch": "stub", "max_disp": 0.3}, "size": list(NET)}, None, "stub")
    inp = Recording(id="clip", layout="side-by-side", video=data["clip"], calibration=data["calib"])
    r = infer.infer_recording(inp, lm, infer.InferOptions(progress=False, post=PostprocessConfig(6 if refine else 0)),
                              out=tmp_path / "stub")
    rows = read_csv(r.out / "ssim.csv")
    assert len(rows) == FRAMES
    rect = C.compute_rectification(C.read_calibration(data["calib"]), (VIEW_W, VIEW_H), alpha=0.0)
    tol = 1e-2 if refine else 1e-5
    for row in rows:
        assert float(row["ssim_left"]) > 0.9 and float(row["ssim_right"]) > 0.9
        assert float(row["disp_mean_px"]) == pytest.approx(TRUE_D, abs=tol)
        assert float(row["lr_consistency_px"]) == pytest.approx(0, abs=tol)
        assert float(row["depth_median_mm"]) == pytest.approx(rect.focal_px * BASELINE / TRUE_D, rel=tol)


def test_stage_clock_times_the_real_loop(data, tmp_path):
    """A ``StageClock`` passed to ``infer_recording`` receives every stage of the real stream, each frame once."""
    lm = LoadedModel(ShiftStub(4.0), {"model": {"arch": "stub", "max_disp": 0.3}, "size": list(NET)}, None, "stub")
    inp = Recording(id="clip", layout="side-by-side", video=data["clip"], calibration=data["calib"])
    clock = infer_stream.StageClock()
    infer.infer_recording(inp, lm, infer.InferOptions(batch_size=4, progress=False), out=tmp_path / "timed", clock=clock)
    assert clock.frames == dict.fromkeys(infer_stream.STAGES, FRAMES)
    assert all(v > 0 for v in clock.seconds.values()), clock.seconds
    ms = clock.ms_per_frame()
    assert ms["network"] == pytest.approx(1000 * clock.seconds["network"] / FRAMES)
    # the default clock keeps nothing
    infer_stream.NO_CLOCK.add("decode", 1.0, 1)
    assert infer_stream.NO_CLOCK.frames["decode"] == 0


def test_cache_reuse_and_export(data, tmp_path, run_cli, monkeypatch, isolated_cache):
    out = tmp_path / "out"
    assert run_cli(*infer_args(data, out)).exit_code == 0
    # the result lives in the cache entry of its key; --out is an export of it (its manifest.json excepted)
    key = json.loads((out / "summary.json").read_text())["key"]
    entry = isolated_cache / "infer" / key
    assert cache.read_manifest(entry)["key"] == key and cache.read_manifest(entry)["frames"] == FRAMES
    assert json.loads((out / outputs.MARKER).read_text())["key"] == key
    assert sorted(p.name for p in entry.iterdir()) == sorted([*outputs.OUTPUT_FILES, cache.MANIFEST])
    assert (entry / "ssim.csv").read_bytes() == (out / "ssim.csv").read_bytes()
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}

    def no_work(*a, **k):
        raise SiamdepthError("recomputed")

    monkeypatch.setattr(infer_stream, "stream", no_work)
    # an identical rerun: no work, and --out, which holds the result already, is left as it is
    r = run_cli(*infer_args(data, out))
    assert r.exit_code == 0 and "reused" in r.output and "already holds it" in r.output, r.output
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    # --out differs from the cached result (a file gone, one edited): exported again, not recomputed
    (out / "ssim.png").unlink()
    (out / "ssim.csv").write_text("edited")
    r = run_cli(*infer_args(data, out))
    assert r.exit_code == 0 and "reused" in r.output and "copied" in r.output, r.output
    assert (out / "ssim.png").is_file() and (out / "ssim.csv").read_bytes() == (entry / "ssim.csv").read_bytes()
    # another output folder: copied from the cached result, not recomputed
    r = run_cli(*infer_args(data, tmp_path / "elsewhere"))
    assert r.exit_code == 0 and "reused" in r.output and "copied" in r.output, r.output
    assert (tmp_path / "elsewhere" / "ssim.csv").read_bytes() == (out / "ssim.csv").read_bytes()
    # a changed parameter is new work; the batch size is not one
    r = run_cli(*infer_args(data, out, "--batch-size", "3"))
    assert r.exit_code == 0 and "reused" in r.output, r.output
    # ... which never silently replaces the earlier result in --out: refused, naming what is there
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    r = run_cli(*infer_args(data, out, "--size", "32x32"))
    line = [ln for ln in r.output.splitlines() if ln.startswith("error: ")]
    assert r.exit_code == 1 and len(line) == 1 and "recomputed" not in r.output, r.output
    assert line[0] == (f"error: {out}: holds the infer result of another checkpoint or settings (Siamese-w0.125, "
                       f"checkpoint {data['ckpt'].resolve()}, network size 64x32); pass --overwrite to replace it, or another "
                       "--out")
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    r = run_cli(*infer_args(data, out, "--size", "32x32", "--overwrite"))
    assert r.exit_code != 0 and "recomputed" in r.output


def test_the_default_output_folder_takes_the_latest_settings(data, tmp_path, run_cli, monkeypatch, isolated_cache):
    """The README's order (infer, then infer with other settings, e.g. --adapt) works: the default folder
    outputs/<recording> is the tool's own, so a result of other settings replaces the one there, with a warning
    naming it; the earlier result stays in the cache and its command exports it again without recomputing."""
    monkeypatch.chdir(tmp_path)
    args = ["infer", str(data["clip"]), "--calib", str(data["calib"]), "--checkpoint", str(data["ckpt"]),
            "--precision", "fp32"]
    assert run_cli(*args).exit_code == 0
    out = tmp_path / infer.DEFAULT_OUT_ROOT / data["clip"].stem
    first = json.loads((out / "summary.json").read_text())
    r = run_cli(*args, "--no-refine")
    assert r.exit_code == 0, r.output
    warned = [ln for ln in r.output.splitlines() if ln.startswith("warning: ") and "far below SGBM" not in ln]
    assert warned == [f"warning: {infer.DEFAULT_OUT_ROOT / data['clip'].stem}: replacing the infer result of another "
                      f"checkpoint or settings (Siamese-w0.125, checkpoint {data['ckpt'].resolve()}, network size "
                      "64x32) in this "
                      "default output folder; it stays in the cache, and its command exports it again"]
    assert json.loads((out / "summary.json").read_text())["key"] != first["key"]
    monkeypatch.setattr(infer_stream, "stream", lambda *a, **k: (_ for _ in ()).throw(SiamdepthError("recomputed")))
    r = run_cli(*args)
    assert r.exit_code == 0 and "reused" in r.output, r.output
    assert json.loads((out / "summary.json").read_text())["key"] == first["key"]


def test_a_nearly_constant_map_is_warned_about_and_recorded(data, tmp_path, run_cli):
    """A network whose map hardly varies over a frame (here: one that always answers the same disparity) gets one
    warning line with the figures and what to do, on the run and on a reused run, and summary.json records it."""
    from pipeline.io.infer_outputs import FLAT_SPREAD, flat_map_warning

    assert flat_map_warning({"disp_mean_px": [10.0, 10.0], "disp_p5_px": [9.0, 9.5], "disp_p95_px": [11.0, 11.5]}) \
        is None  # a 20 % spread varies
    line = flat_map_warning({"disp_mean_px": [17.6], "disp_p5_px": [17.2], "disp_p95_px": [18.1]})
    assert line.startswith("the disparity map is nearly constant: its 5th-95th percentile spread is 5.1% of its mean "
                           "(17.2-18.1 px on the median frame)") and "--adapt" in line and FLAT_SPREAD > 0.051
    lm = LoadedModel(ShiftStub(4.0), {"model": {"arch": "stub", "max_disp": 0.3}, "size": list(NET)}, None, "stub")
    rec = Recording(id="flat", layout="side-by-side", video=data["clip"], calibration=data["calib"], split="test")
    for _ in range(2):  # built, then reused
        with pytest.warns(SiamdepthWarning, match="nearly constant") as w:
            r = infer.infer_recording(rec, lm, infer.InferOptions(device="cpu", precision="fp32", progress=False),
                                      out=tmp_path / "flat")
        assert len([x for x in w if "nearly constant" in str(x.message)]) == 1
    assert r.summary["warnings"] and "nearly constant" in r.summary["warnings"][0]


def test_stage_declaration(data, monkeypatch):
    """The key holds what changes the bytes (name, size, precision, device type, save_raw, input, calibration,
    checkpoint) and not the batch size."""
    from pipeline.checkpoint import load_model
    from pipeline.io import stereo_io

    lm = load_model(data["ckpt"])
    inp = Recording(id="clip", layout="side-by-side", video=data["clip"], calibration=data["calib"])
    cpu = torch.device("cpu")
    with stereo_io.open_source(data["clip"], "side-by-side") as src:
        def key(inp=inp, **kw):
            st = {"size": NET, "batch_size": 8, "device": cpu, "precision": "fp32"} | kw
            return infer.declare(inp, src, lm, infer_stream.StreamSettings(**st)).key

        base = key()
        assert key(batch_size=3) == base
        others = [key(size=(32, 32)), key(precision="bf16"), key(device=torch.device("cuda")), key(save_raw=True),
                  key(post=PostprocessConfig(0)), key(post=PostprocessConfig(fill=False)),
                  key(post=PostprocessConfig(propagate=False)),
                  key(inp=Recording("other", "side-by-side", data["clip"], calibration=data["calib"])),
                  key(inp=Recording("clip", "side-by-side", data["clip"], rectified=True))]
        assert len({base, *others}) == 1 + len(others)
        monkeypatch.setattr(scoring, "settings", lambda *a: {"method": "x", "warps": 99})
        assert key() != base  # the refinement's settings are in the key
        monkeypatch.undo()
        stage = infer.declare(inp, src, lm, infer_stream.StreamSettings(NET, 8, cpu, "fp32"))
    assert stage.name == "infer" and stage.version == infer.VERSION
    assert stage.deps["checkpoint"] == lm.sha256 and stage.deps["calibration"] == cache.file_identity(data["calib"])
    assert stage.deps["input"]["video"] == cache.file_identity(data["clip"])


def test_a_refine_thread_failure_fails_the_run(data, tmp_path, run_cli, monkeypatch, isolated_cache):
    """An error in the refine thread (between the network and the encoder) reaches the caller; nothing is left."""
    from models import scoring

    calls = []
    real = scoring.postprocess

    def fail_midway(d_l, d_r, images, post=scoring.POSTPROCESS):
        if post.refines:  # the refine thread's call (the network's own one is RAW)
            calls.append(1)
            if len(calls) == 2:
                raise RuntimeError("refinement failed (test)")
        return real(d_l, d_r, images, post)

    monkeypatch.setattr(scoring, "postprocess", fail_midway)
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="refinement failed"):
        run_cli(*infer_args(data, out, "--batch-size", "4"))
    assert len(calls) == 2 and not out.exists()
    assert [p for p in (isolated_cache / "infer").iterdir() if not p.name.startswith(".")] == []


def test_atomic_output_on_failure(data, tmp_path, run_cli, monkeypatch, isolated_cache):
    out = tmp_path / "out"
    assert run_cli(*infer_args(data, out)).exit_code == 0
    old = {p.name: p.read_bytes() for p in out.iterdir()}
    calls = []
    real = outputs.OutputWriter.write

    def fail_midway(self, item):
        calls.append(item.first)
        if len(calls) == 2:
            raise OSError("disk full (test)")
        real(self, item)

    monkeypatch.setattr(outputs.OutputWriter, "write", fail_midway)
    with pytest.raises(OSError, match="disk full"):  # new parameters: new work, fails mid-way
        run_cli(*infer_args(data, out, "--size", "64x64", "--overwrite"))
    assert len(calls) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == old  # the previous output is intact
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".out.")] == []
    fresh = tmp_path / "fresh"
    calls.clear()
    with pytest.raises(OSError, match="disk full"):
        run_cli(*infer_args(data, fresh, "--size", "32x32"))
    assert not fresh.exists() and [p.name for p in tmp_path.iterdir() if "fresh" in p.name] == []
    entries = [p for p in (isolated_cache / "infer").iterdir() if not p.name.startswith(".")]
    assert len(entries) == 1 and cache.is_done(entries[0])  # the first run's; nothing that looks finished
    assert [p.name for p in (isolated_cache / "infer").iterdir() if ".tmp-" in p.name] == []


def fake_train_run(root: Path, key: str, ckpt: Path, *, arch: str, collapsed: bool = False) -> Path:
    """A done train run folder (manifest.json + best.pt) and its "latest-<arch>" pointer."""
    run = root / "train" / key
    run.mkdir(parents=True)
    (run / "best.pt").write_bytes(ckpt.read_bytes())
    (run / "manifest.json").write_text(json.dumps({"stage": "train", "arch": arch, "collapsed": collapsed}))
    cache.Cache.resolve().write_latest("train", run, f"latest-{arch}")
    return run


def test_default_checkpoint_is_the_latest_match_then_siamese_then_basic_run(data, tmp_path, run_cli, isolated_cache):
    args = ["infer", str(data["clip"]), "--calib", str(data["calib"]), "--precision", "fp32"]
    r = run_cli(*args, "--out", str(tmp_path / "o"))
    line = one_error_line(r.output)
    assert r.exit_code == 1 and "no trained model found" in line and "latest-siamese.json" in line
    assert str(isolated_cache / "train") in line
    # only a Basic run: taken, and the line says why
    basic = write_ckpt(tmp_path / "basic.pt", StereoNet(StereoNetConfig(arch="basic", width=0.125)).eval())
    b = fake_train_run(isolated_cache, "basickey", basic, arch="basic")
    r = run_cli(*args, "--out", str(tmp_path / "b"))
    assert r.exit_code == 0, r.output
    assert (f"checkpoint: {b / 'best.pt'} (the latest basic training run, pointer "
            f"{isolated_cache / 'train' / 'latest-basic.json'}, as there is no match or siamese run)") in r.output
    # a Siamese run wins over the Basic one, whichever finished last
    s = fake_train_run(isolated_cache, "siamkey", data["ckpt"], arch="siamese")
    r = run_cli(*args, "--out", str(tmp_path / "o"))
    assert r.exit_code == 0, r.output
    assert f"checkpoint: {s / 'best.pt'} (the latest siamese training run, pointer " in r.output
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["checkpoint"]["path"] == str(
        (s / "best.pt").resolve())
    # a collapsed latest run is refused, with the way out
    bad = fake_train_run(isolated_cache, "collapsedkey", data["ckpt"], arch="siamese", collapsed=True)
    r = run_cli(*args, "--out", str(tmp_path / "c"))
    line = one_error_line(r.output)
    assert r.exit_code == 1 and str(bad) in line and "collapsed" in line and "--checkpoint FILE" in line
    assert not (tmp_path / "c").exists()
    # an explicit --checkpoint is used as given
    r = run_cli(*args, "--out", str(tmp_path / "c"), "--checkpoint", str(data["ckpt"]))
    assert r.exit_code == 0 and f"checkpoint: {data['ckpt']}: siamese" in r.output, r.output
    # a two-view (match) run wins over both
    match = write_ckpt(tmp_path / "match.pt", StereoNet(StereoNetConfig(arch="match", width=0.25)).eval())
    m = fake_train_run(isolated_cache, "matchkey", match, arch="match")
    r = run_cli(*args, "--out", str(tmp_path / "m"))
    assert r.exit_code == 0 and f"checkpoint: {m / 'best.pt'} (the latest match training run, pointer " in r.output


def test_latest_checkpoints_are_basic_then_siamese_and_eval_latest_takes_them(data, tmp_path, run_cli,
                                                                                isolated_cache):
    from pipeline.inputs import latest_checkpoints

    with pytest.raises(SiamdepthError, match="no trained model found"):
        latest_checkpoints(cache.Cache.resolve())
    s = fake_train_run(isolated_cache, "siamkey", data["ckpt"], arch="siamese")
    assert latest_checkpoints(cache.Cache.resolve()) == [s / "best.pt"]  # the one there is
    basic = write_ckpt(tmp_path / "basic.pt", StereoNet(StereoNetConfig(arch="basic", width=0.125)).eval())
    b = fake_train_run(isolated_cache, "basickey", basic, arch="basic")
    assert latest_checkpoints(cache.Cache.resolve()) == [b / "best.pt", s / "best.pt"]
    r = run_cli("eval", "--latest", "--checkpoint", str(data["ckpt"]))
    assert r.exit_code == 1 and "--latest picks the checkpoints" in one_error_line(r.output)
    fake_train_run(isolated_cache, "collapsedkey", data["ckpt"], arch="basic", collapsed=True)
    with pytest.raises(SiamdepthError, match="collapsed"):
        latest_checkpoints(cache.Cache.resolve())


def test_refuses_foreign_output_folder(data, tmp_path, run_cli):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("my notes")
    r = run_cli(*infer_args(data, out))
    assert r.exit_code == 1 and str(out) in one_error_line(r.output) and "not a siamdepth infer output" in r.output
    assert [p.name for p in out.iterdir()] == ["notes.txt"] and (out / "notes.txt").read_text() == "my notes"
    # a previous output of ours with a file of the user's added is refused too
    ours = tmp_path / "ours"
    assert run_cli(*infer_args(data, ours)).exit_code == 0
    (ours / "disparity.mp4").rename(ours / "keep-me.mp4")
    r = run_cli(*infer_args(data, ours, "--size", "32x32"))
    assert r.exit_code == 1 and "keep-me.mp4" in one_error_line(r.output)
    assert (ours / "keep-me.mp4").is_file()


def test_size_auto_keeps_the_aspect_and_a_squash_is_warned(data, tmp_path, run_cli):
    Ckpt = LoadedModel(None, {"model": {"arch": "siamese", "max_disp": 0.3}, "size": [128, 64]}, Path("c.pt"), "")
    Match = LoadedModel(None, {"model": {"arch": "match", "max_disp": 0.3}, "size": [128, 64]}, Path("m.pt"), "")

    with pytest.warns(SiamdepthWarning) as w:  # the training size on 4:3 views: squashed, said once
        assert infer.net_size(None, Ckpt, (640, 480), "v.mp4") == (128, 64)
    assert [str(x.message) for x in w] == ["v.mp4: the network size 128x64 (aspect 2.00) squashes the 640x480 "
                                           "input views (aspect 1.33); --size auto keeps the input's aspect"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert infer.net_size("auto", Ckpt, (640, 480)) == (128, 96)  # training width, height to the aspect
        assert infer.net_size("auto", Ckpt, (740, 500)) == (128, 96)  # 86.5 rounds to 96: 1.33 vs 1.48, 9.9 %
        assert infer.net_size(None, Ckpt, (1280, 600)) == (128, 64)  # 2.13 vs 2.00: within 10 %
        assert infer.net_size((64, 64), Ckpt, (100, 100)) == (64, 64)
    with pytest.raises(SiamdepthError, match="multiples of 32"):
        infer.net_size((100, 64), Ckpt, (640, 480))
    assert infer.net_size("auto", Match, (640, 480)) == (128, 96)
    assert infer.net_size((100, 76), Match, (640, 480)) == (100, 76)  # the two-view network: multiples of 4
    with pytest.raises(SiamdepthError, match="100x74: width and height must be positive multiples of 4"):
        infer.net_size((100, 74), Match, (640, 480))
    with pytest.raises(SiamdepthError, match="8x12: the disparity range .* fewer than 2 volume levels"):
        infer.net_size((8, 12), Match, (640, 480))
    # through the CLI: a square clip, the checkpoint trained at 64x32
    clip = write_clip(tmp_path / "square.mkv", frames=3, w=64, h=64)
    calib = write_calib(tmp_path / "square.yaml", (64, 64))
    args = ["infer", str(clip), "--calib", str(calib), "--checkpoint", str(data["ckpt"]), "--precision", "fp32"]
    r = run_cli(*args, "--out", str(tmp_path / "default"))
    assert r.exit_code == 0, r.output
    assert ("warning: " + str(clip) + ": the network size 64x32 (aspect 2.00) squashes the 64x64 input views "
            "(aspect 1.00); --size auto keeps the input's aspect") in r.output
    r = run_cli(*args, "--size", "auto", "--out", str(tmp_path / "auto"))
    assert r.exit_code == 0 and "squashes" not in r.output, r.output
    s = json.loads((tmp_path / "auto" / "summary.json").read_text())
    assert s["network_size"] == [64, 64] and s["params"]["size"] == [64, 64]
    r = run_cli(*args, "--size", "auto64")
    assert r.exit_code == 1 and "is not WIDTHxHEIGHT" in one_error_line(r.output)


# ----------------------------------------------------------------------------------------------
# bad input


def test_bad_inputs_one_line_each(data, tmp_path, run_cli):
    base = ["--checkpoint", str(data["ckpt"]), "--out", str(tmp_path / "o")]
    text = tmp_path / "notes.mp4"
    text.write_text("not a video")
    odd = tmp_path / "odd.mkv"
    with VideoWriter(odd, 25, lossless=True) as vw:
        for _ in range(3):
            vw.write(np.zeros((64, 129, 3), np.uint8))
    other_size = write_calib(tmp_path / "other.yaml", (100, 64))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00garbage" * 100)
    other_arch = save_checkpoint(tmp_path / "other.pt", model=nn.Conv2d(3, 1, 3), epoch=1,
                                 config={"model": asdict(StereoNetConfig(width=0.125)), "size": list(NET)})
    cases = [
        (["infer", str(tmp_path / "missing.mp4"), "--rectified", *base], "missing.mp4"),
        (["infer", str(text), "--rectified", *base], "notes.mp4"),
        (["infer", str(odd), "--rectified", *base], "odd total width"),
        (["infer", str(data["clip"]), "--calib", str(other_size), *base], "100x64"),
        (["infer", str(data["clip"]), "--rectified", "--checkpoint", str(corrupt)], "corrupt.pt"),
        (["infer", str(data["clip"]), "--rectified", "--checkpoint", str(other_arch)], "do not fit"),
        (["infer", str(data["clip"]), *base], "--calib"),
        (["infer", *base], "give a VIDEO"),
        (["infer", str(data["clip"]), "--rectified", "--shard", "0/2", *base], "--shard and --split"),
        (["infer", "--manifest", str(tmp_path / "m.toml"), "--rectified", *base], "describe one VIDEO"),
    ]
    for args, needle in cases:
        r = run_cli(*args)
        assert r.exit_code == 1, (args, r.output)
        assert needle in one_error_line(r.output), (needle, r.output)
    assert not (tmp_path / "o").exists() and not Path("outputs/clip").exists()
    assert text.read_text() == "not a video"


def test_an_infer_config_that_does_not_fit_together_fails_before_any_work(tmp_path):
    """``InferConfig`` checks its options on construction, each error naming the option; the good ones pass."""
    m = tmp_path / "m.toml"
    bad = [
        (RecordingInput(), {}, "give a VIDEO"),
        (RecordingInput(video="v.mp4", split="test"), {}, "--shard and --split"),
        (RecordingInput(manifest_path=m, calib=tmp_path / "c.yaml"), {}, "describe one VIDEO"),
        (RecordingInput(manifest_path=m, shard="2/2"), {}, "--shard 2/2"),
        (RecordingInput(video="v.mp4"), {"method": "SGBM", "checkpoint": tmp_path / "a.pt"}, "--method SGBM"),
        (RecordingInput(video="v.mp4"), {"adapt": AdaptConfig(steps=0)}, "--steps"),
        (RecordingInput(video="v.mp4"), {"options": infer.InferOptions(save_frames=-2)}, "--save-frames"),
    ]
    for inp, kw, needle in bad:
        with pytest.raises(SiamdepthError, match=re.escape(needle)):
            infer.InferConfig(inp, **kw)
    assert infer.InferConfig(RecordingInput(manifest_path=m, shard="1/2"), method="SGBM").method == "SGBM"
    assert not list(tmp_path.iterdir())  # nothing was read or written


# ----------------------------------------------------------------------------------------------
# bulk


def test_shards_cover_manifest_exactly_once():
    class R:
        def __init__(self, i):
            self.id = i

    recs = [R(f"rec{i:02d}") for i in (5, 3, 0, 6, 1, 4, 2)]
    for n in (1, 2, 3, 7, 9):
        parts = [[r.id for r in bulk.shard_recordings(recs, k, n)] for k in range(n)]
        flat = [x for p in parts for x in p]
        assert sorted(flat) == sorted(r.id for r in recs) and len(flat) == len(set(flat))
    assert [r.id for r in bulk.shard_recordings(recs, 1, 3)] == ["rec01", "rec04"]
    assert bulk.parse_shard("1/2") == (1, 2)
    assert bulk.parse_shard(None, {"RANK": "3", "WORLD_SIZE": "4"}) == (3, 4)
    assert bulk.parse_shard(None, {}) == (0, 1)
    for bad in ("2/2", "1", "a/b", "0/0"):
        with pytest.raises(SiamdepthError, match="K/N|0 <= K < N"):
            bulk.parse_shard(bad)


def table(output: str) -> dict[str, str]:
    """The bulk run's final table: recording -> status."""
    lines = output.splitlines()
    start = max(i for i, ln in enumerate(lines) if ln.startswith("recording  status"))
    rows = {}
    for ln in lines[start + 1:]:
        if ln.startswith("done ") or not ln.strip():
            break
        rows[ln.split()[0]] = ln.split()[1]
    return rows


def test_bulk_manifest_with_a_corrupt_recording(data, tmp_path, run_cli):
    root = data["root"]
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    m = tmp_path / "m.toml"
    m.write_text(f"""
[[recording]]
id = "good1"
layout = "side-by-side"
video = "{root / 'clip.mkv'}"
calibration = "{root / 'calib.yaml'}"
split = "test"

[[recording]]
id = "broken"
layout = "side-by-side"
video = "{bad}"
rectified = true
split = "test"

[[recording]]
id = "good2"
layout = "side-by-side"
video = "{root / 'clip2.mkv'}"
rectified = true
split = "test"
""")
    args = ["infer", "--manifest", str(m), "--checkpoint", str(data["ckpt"]), "--out", str(tmp_path / "outs"),
            "--precision", "fp32"]
    # two shards together: every recording exactly once (sorted ids: broken, good1, good2 -> 0, 1, 0)
    r0 = run_cli(*args, "--shard", "0/2")
    r1 = run_cli(*args, "--shard", "1/2")
    assert r0.exit_code == 1 and table(r0.output) == {"broken": "failed", "good2": "done"}, r0.output
    assert "bad.mp4: not a readable video" in r0.output
    assert r1.exit_code == 0 and table(r1.output) == {"good1": "done"}, r1.output
    assert sorted(p.name for p in (tmp_path / "outs").iterdir() if not p.name.startswith(".")) == [
        "good1", "good2", "index-0-of-2.html", "index-1-of-2.html"]  # a shard's index lists its share
    # the whole manifest again: the finished ones are reused, the corrupt one fails again; table + exit 1
    r = run_cli(*args)
    assert r.exit_code == 1, r.output
    assert table(r.output) == {"good1": "reused", "good2": "reused", "broken": "failed"}, r.output
    assert "done 0, reused 2, failed 1" in r.output
    assert r.output.rstrip().splitlines()[-1].startswith("error: ") and "1 of 3 recordings failed" in r.output
    assert count_frames(tmp_path / "outs" / "good2" / "disparity.mp4") == 9
    # one recording by its id: layout and calibration from the manifest
    r = run_cli("infer", "good1", "--manifest", str(m), "--checkpoint", str(data["ckpt"]), "--out",
                str(tmp_path / "outs" / "good1"), "--precision", "fp32")
    assert r.exit_code == 0 and "good1: reused" in r.output, r.output
    r = run_cli("infer", "good1", "--manifest", str(m), "--layout", "top-bottom", "--checkpoint", str(data["ckpt"]))
    assert r.exit_code == 1 and "drop --layout" in one_error_line(r.output)
    r = run_cli("infer", "nosuch", "--manifest", str(m), "--checkpoint", str(data["ckpt"]))
    line = one_error_line(r.output)  # the file is named first, the manifest's ids second
    assert r.exit_code == 1 and line == f"error: nosuch: no such file (nor a recording id of the manifest {m}: " \
        "broken, good1, good2)"


def test_infer_sees_the_pixels_training_saw(data, tmp_path, isolated_cache):
    """decode -> rectify -> resize in infer gives exactly the frames the ingest stage wrote for training
    (same code path, PairProcessor), for a calibration with a real rotation (non-trivial remap)."""
    from pipeline.io import stereo_io
    from pipeline.io.manifest import Recording
    from pipeline.stages import ingest

    rot = cv2.Rodrigues(np.array([0.0, 0.02, 0.01]))[0]
    K = np.array([[FOCAL, 0, (VIEW_W - 1) / 2], [0, FOCAL, (VIEW_H - 1) / 2], [0, 0, 1]])
    cal_path = tmp_path / "rot.yaml"
    C.write_calibration_yaml(cal_path, C.StereoCalibration(K, np.array([-0.1, 0.02, 0, 0, 0]), K, np.zeros(5), rot,
                                                           np.array([-BASELINE, 0.0, 0.0]), (VIEW_W, VIEW_H)))
    rec = Recording(id="clip", layout="side-by-side", video=data["clip"], calibration=cal_path)
    folder = ingest.ingest_recording(rec, size=NET, progress=False)
    trained_on = np.load(folder / "frames.npy")
    src = stereo_io.open_source(data["clip"], "side-by-side")
    rect = stereo_io.load_rectification(cal_path, src.view_size)
    with src:
        seen = np.concatenate(list(infer_stream.decode_batches(src, rect, NET, batch_size=8)))
    assert seen.shape == trained_on.shape == (FRAMES, 2, NET[1], NET[0], 3)
    np.testing.assert_array_equal(seen, trained_on)
    plain = cv2.resize(next(iter_frames(data["clip"]))[:, :VIEW_W], NET, interpolation=cv2.INTER_AREA)
    assert np.abs(plain.astype(float) - seen[0, 0]).mean() > 2  # the remap did something


@pytest.mark.slow
def test_bench_infer_figures_are_consistent(tmp_path):
    """``bench infer`` (cpu-default only, a tiny clip) reports every figure the issue names, from one run, and
    its ratios are the quotients of its own numbers (the speeds themselves are not asserted: not a timed test)."""

    from pipeline.bench import infer as bench_infer

    r, sgbm = bench_infer.run_bench(frames=16, batch_size=4, clip_size=(128, 64), log=lambda m: None, wide=False)
    assert sgbm["model_config"] == {"method": "SGBM"} and sgbm["network_size"] == r["network_size"]
    assert r["ratio_vs_sgbm"] == pytest.approx(r["end_to_end_fps"] / sgbm["end_to_end_fps"])
    assert "end-to-end fps / SGBM's end-to-end fps at 192x96" in bench_infer.format_table([r, sgbm])
    assert r["frames_short"] == 16 and r["frames_long"] == 64
    assert set(r["stage_ms"]) == set(bench_infer.STAGES)
    for k in ("network_fps", "method_fps", "end_to_end_fps", "stage_sum_ms", "end_to_end_ms", "peak_rss_mb_short",
              "peak_rss_mb_long", "network_fps_best_short"):
        assert np.isfinite(r[k]) and r[k] > 0, k
    assert r["stage_sum_ms"] == pytest.approx(sum(r["stage_ms"].values()))
    assert r["ratio_vs_network"] == pytest.approx(r["end_to_end_fps"] / r["network_fps"])
    assert r["ratio_vs_method"] == pytest.approx(r["end_to_end_fps"] / r["method_fps"])
    # (method_fps against network_fps is two timings of a 16-frame clip: not asserted, it flips under load)
    assert r["ratio_vs_stage_sum"] == pytest.approx(r["stage_sum_ms"] / r["end_to_end_ms"])
    assert r["end_to_end_ms"] == pytest.approx(min(r["end_to_end_ms_short"], r["end_to_end_ms_long"]))
    # the stricter reference is the best of shorter stretches: never slower than the window reference
    assert r["network_fps_best_short"] >= r["network_fps"] * 0.999
    assert "end-to-end fps / network fps" in bench_infer.format_table([r])


def test_bench_infer_post_processing_ratio_is_against_the_same_model_at_the_network_size():
    from pipeline.bench import infer as bench_infer

    def row(model, net, out, post):
        return {"model_config": model, "network_size": list(net), "output_size": list(out), "post_ms": post}

    rows = bench_infer.with_post_ratios([row({"arch": "match"}, (192, 96), (640, 512), 30.0),
                                         row({"arch": "match"}, (192, 96), (192, 96), 20.0),
                                         row({"arch": "match"}, (384, 192), (640, 512), 50.0),
                                         row({"method": "SGBM"}, (192, 96), (640, 512), 10.0)])
    assert [r["post_ratio_native_vs_network"] for r in rows] == [1.5, None, None, None]



def test_infer_no_fill_no_refine_give_the_raw_maps(data, tmp_path, run_cli):
    """--no-fill-occlusions / --no-refine: the network's maps without that step (other cache keys); each equals
    the independent recomputation with the same steps. The default refines and fills."""
    outs = {(fill, ref): tmp_path / f"f{int(fill)}r{int(ref)}" for fill, ref in ((False, False), (True, False),
                                                                                (False, True), (True, True))}
    summaries = {}
    for (fill, ref), out in outs.items():
        extra = ([] if fill else ["--no-fill-occlusions"]) + ([] if ref else ["--no-refine"])
        assert run_cli(*infer_args(data, out, *extra)).exit_code == 0
        s = summaries[fill, ref] = json.loads((out / "summary.json").read_text())
        assert s["params"]["fill_occlusions"] is fill and bool(s["params"]["refine"]) is ref
        rows = read_csv(out / "ssim.csv")
        want = independent_reference(data, 11, fill=fill, refine=ref)
        assert float(rows[11]["ssim_left"]) == pytest.approx(want["ssim_left"], abs=1e-4)
        assert float(rows[11]["ssim_right"]) == pytest.approx(want["ssim_right"], abs=1e-4)
        assert s["table2"]["mean_ssim"] == pytest.approx(scoring_core_pooled(data, fill, ref), abs=1e-5)
    assert len({s["key"] for s in summaries.values()}) == 4
    raw = summaries[False, False]["table2"]["mean_ssim"]
    assert abs(raw - summaries[True, False]["table2"]["mean_ssim"]) > 1e-3  # the fill did something
    assert abs(raw - summaries[False, True]["table2"]["mean_ssim"]) > 1e-3  # so did the refinement (this untrained
    # network's maps are far from the pair's optimum, so the refined SSIM is not higher here)


@pytest.mark.slow  # two infer runs end to end
def test_refine_calls_sets_the_solver_calls(data, tmp_path, run_cli):
    """--refine-calls N: the maps refined with N solver calls (the independent recomputation with N calls), N in
    the key and summary.json; N = the default is the default's key; with --no-refine or out of range: one line."""
    two, dflt = tmp_path / "two", tmp_path / "dflt"
    assert run_cli(*infer_args(data, two, "--refine-calls", "2")).exit_code == 0
    assert run_cli(*infer_args(data, dflt, "--refine-calls", str(WARPS))).exit_code == 0
    s2, sd = (json.loads((o / "summary.json").read_text()) for o in (two, dflt))
    assert s2["params"]["refine"]["warps"] == 2 and sd["params"]["refine"]["warps"] == WARPS
    default = run_cli(*infer_args(data, tmp_path / "default"))
    assert default.exit_code == 0 and "reused" in default.output  # WARPS calls: the default's own entry
    assert s2["key"] != sd["key"]
    want = independent_reference(data, 11, refine=2)
    row = read_csv(two / "ssim.csv")[11]
    assert float(row["ssim_left"]) == pytest.approx(want["ssim_left"], abs=1e-4)
    assert abs(float(row["ssim_left"]) - float(read_csv(dflt / "ssim.csv")[11]["ssim_left"])) > 1e-4
    for extra, msg in ((["--no-refine", "--refine-calls", "2"], "--no-refine"), (["--refine-calls", "0"], "refine-calls")):
        bad = run_cli(*infer_args(data, tmp_path / "bad", *extra))
        assert bad.exit_code == 1 and msg in bad.output and "Traceback" not in bad.output
