"""Synthetic stereo surgical recordings with exact ground-truth disparity (``siamdepth synth``).

What a recording is
    A deformable tissue surface (a world height field ``Z = h(X, Y, t)``, 40-200 mm in front of the
    endoscope: smooth random relief, folds, breathing / pulsing / peristaltic deformation) with a world
    albedo (mottled pink-red tissue, a branching vessel network, fat-like yellow patches), lit by one light
    at the endoscope tip (inverse-square falloff, a spot-like angular falloff, Lambertian diffuse and
    Blinn-Phong specular per view). The rig moves slowly along a smooth path. Some recordings have a grey
    metallic instrument shaft (a cylinder with a rounded tip, closed-form ray intersection) moving in front
    of the tissue; surfaces are composited by nearest depth. Sensor noise and vignetting are applied to the
    raw images.

Geometry (how the ground truth is exact)
    A stereo calibration ``K1 D1 K2 D2 R T`` is drawn per recording (lens distortion, a small relative
    rotation, baseline 4-6 mm, right camera at +x, so ``T[0] < 0``), and the pipeline's own rectification
    ``calib.compute_rectification(calib, (W, H), alpha=0.0)`` gives ``R1 R2 P1 P2``. Both views are ray cast
    IN THAT RECTIFIED FRAME (left camera centre at the origin, right camera at ``(+B, 0, 0)``, shared focal
    ``f`` and principal point) on a canvas with a margin around the ``W x H`` rectified image. The raw video
    frame is then made by mapping every raw (distorted, unrectified) pixel to its rectified position
    (``cv2.undistortPointsIter`` with ``R1|R2, P1|P2``) and resampling the canvas. So the written video is NOT
    rectified, and the ground truth is exactly in the frame that rectifying it with the written calibration
    produces.

Ground truth (``gt_disparity.npz``, one per recording)
    ``left``, ``right``: uint16 ``(F, H, W)`` = round(disparity_px * 256); 0 = invalid (not used: every
    pixel hits a surface); ``scale`` = 256. Disparity is positive, ``d = f * B / Z`` in rectified pixels at
    the full per-view size: a left pixel ``(x, y)`` is seen in the right view at ``(x - d, y)``; a right
    pixel ``(x, y)`` in the left view at ``(x + d, y)``. ``occ_left`` / ``occ_right``: bool ``(F, H, W)``,
    True where the point is not visible in the other rectified view (hidden behind a nearer surface, or
    outside its ``W x H`` frame).

Determinism
    Everything derives from ``(seed, recording index)``; the H.264 encoder runs with one thread, the npz
    entries carry a fixed timestamp, ``scene.json`` holds no time: the same seed gives byte-identical
    files (on the same machine and library versions).
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import uuid
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from pipeline.errors import SiamdepthError
from pipeline.io import cache, calib, manifest
from pipeline.io.calib import StereoCalibration
from pipeline.io.video import VideoWriter

VERSION = 2
GT_SCALE = 256
FPS = 25.0
DEFAULT_OUT = Path("data/synthetic")
MANIFEST_NAME = "synthetic.toml"
DONE_NAME = "synth.json"  # written last: the set is complete
DEPTH_RANGE_MM = (40.0, 200.0)  # every rectified pixel of every frame lies in this range
_LAYOUT_CYCLE = ("side-by-side", "top-bottom", "separate")
_MARCH_STEPS = 12  # ray-march samples over the frame's height range, then regula falsi
_REFINE_STEPS = 3
_COARSE = 4  # coarse-to-fine ray casting: coarse rays every 4th canvas pixel
_DEFORM_COARSE = 4  # deformation fields live on a grid this many times coarser
_OCC_TOL_PX = 0.3  # the other view sees something nearer by more than this -> occluded


# --------------------------------------------------------------------------------------------------
# Configuration, recording list, manifests
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SynthConfig:
    """A synthetic set: ``recordings`` in all, of which the last ``val`` are validation recordings (model
    selection on unseen scenes) and the one before them is the held-out test recording (when there are 2
    or more); ``frames`` per recording at ``fps``, ``size = (width, height)`` of one view, ``seed``."""

    recordings: int = 9
    frames: int = 300
    size: tuple[int, int] = (384, 192)
    seed: int = 0
    fps: float = FPS
    val: int = 0

    def __post_init__(self):
        w, h = self.size
        if self.recordings < 1 or self.frames < 1:
            raise ValueError(f"recordings and frames must be >= 1, got {self.recordings}, {self.frames}")
        if self.val < 0 or (self.val and self.recordings < self.val + 2):
            raise ValueError(f"{self.val} validation recordings need at least {self.val + 2} recordings "
                             f"(one train, one test), got {self.recordings}")
        if w < 32 or h < 16 or w % 2 or h % 2:
            raise ValueError(f"size must be even and at least 32x16, got {w}x{h}")


# synth00-07 train, synth08 test, synth09 validation (added in version 2's session 3: synth00-08 unchanged)
DEFAULT = SynthConfig(recordings=10, val=1)


@dataclass(frozen=True)
class RecordingSpec:
    id: str
    index: int
    layout: str
    split: str
    instrument: bool

    @property
    def videos(self) -> list[str]:
        return ["left.mp4", "right.mp4"] if self.layout == "separate" else ["stereo.mp4"]

    def manifest_entry(self, prefix: str = "") -> dict:
        """Manifest keys; paths are ``prefix + id + '/' + file`` (``prefix`` ends with '/' or is empty)."""
        base = f"{prefix}{self.id}/"
        entry = {"id": self.id, "layout": self.layout, "video": base + self.videos[0]}
        if self.layout == "separate":
            entry["right"] = base + self.videos[1]
        entry.update({"calibration": base + "calib.yaml", "split": self.split,
                      "ground_truth": base + "gt_disparity.npz"})
        return entry


def recording_specs(cfg: SynthConfig) -> list[RecordingSpec]:
    """Ids ``synth00``...; layouts cycle side-by-side / top-bottom / separate; the last ``cfg.val``
    recordings are validation recordings and the one before them (when there are 2 or more) is the
    side-by-side test recording; test, validation and every 4th recording have an instrument."""
    specs = []
    test_at = cfg.recordings - 1 - cfg.val if cfg.recordings >= 2 else None
    for i in range(cfg.recordings):
        test = i == test_at
        split = "test" if test else "val" if test_at is not None and i > test_at else "train"
        layout = "side-by-side" if test else _LAYOUT_CYCLE[i % 3]
        specs.append(RecordingSpec(f"synth{i:02d}", i, layout, split, split != "train" or i % 4 == 3))
    return specs


def _split_counts(cfg: SynthConfig) -> str:
    n = {k: sum(sp.split == k for sp in recording_specs(cfg)) for k in ("train", "test", "val")}
    return f" ({', '.join(f'{v} {k}' for k, v in n.items() if v)})"


def _manifest_header(cfg: SynthConfig) -> str:
    w, h = cfg.size
    return (f"Synthetic stereo surgical recordings written by `siamdepth synth` (pipeline/synth.py, version "
            f"{VERSION}):\n{cfg.recordings} recordings{_split_counts(cfg)} x {cfg.frames} frames at {cfg.fps:g} fps, "
            f"{w}x{h} per view, "
            f"seed {cfg.seed}. Videos are raw (distorted,\nunrectified); ground truth is rectified disparity x "
            f"{GT_SCALE} (uint16, 0 = invalid) with occlusion masks.")


def manifest_text(cfg: SynthConfig, prefix: str = "") -> str:
    """The manifest TOML for ``cfg`` with recording paths ``prefix + 'synth00/...'``."""
    text = manifest.dump_manifest([s.manifest_entry(prefix) for s in recording_specs(cfg)],
                                  header=_manifest_header(cfg))
    return text


def default_manifest_text() -> str:
    """Text of the committed ``data_manifests/synthetic.toml``: the default set in ``data/synthetic/``,
    paths relative to ``data_manifests/``. Renders nothing."""
    prefix = "../" + DEFAULT_OUT.as_posix().rstrip("/") + "/"
    head = ("Default recordings of `make dataset`. Generate them with `make synth`\n"
            "(= siamdepth synth --default --out data/synthetic).\n")
    return manifest.dump_manifest([s.manifest_entry(prefix) for s in recording_specs(DEFAULT)],
                                  header=head + _manifest_header(DEFAULT))


# --------------------------------------------------------------------------------------------------
# Random parameters of one recording
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneParams:
    """Everything random about one recording, as plain JSON-able values (see ``draw_scene_params``)."""

    seed: int
    index: int
    size: tuple[int, int]
    fps: float
    frames: int
    camera: dict  # K1 D1 K2 D2 R T as lists
    path: dict  # rig motion
    surface: dict  # relief, folds, deformation
    texture: dict  # colours, vessel / fat settings, texture seed
    light: dict
    sensor: dict
    instrument: dict | None = None


def _rng(seed: int, index: int, stream: int, *more: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, index, stream, *more]))


def _rodrigues(v) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(v, np.float64).reshape(3, 1))[0]


def _draw_camera(rng: np.random.Generator, size: tuple[int, int]) -> dict:
    w, h = size
    s = w / 384.0
    f = rng.uniform(0.85, 1.0) * w  # 326..384 px at 384 px wide

    def K(fx: float) -> list:
        fy = fx * (1 + rng.uniform(-0.004, 0.004))
        return [[fx, 0.0, (w - 1) / 2 + rng.uniform(-6, 6) * s], [0.0, fy, (h - 1) / 2 + rng.uniform(-4, 4) * s],
                [0.0, 0.0, 1.0]]

    def D() -> list:
        k1 = rng.uniform(-0.28, -0.1)
        return [k1, rng.uniform(0.02, 0.1), rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), 0.0]

    K1, D1 = K(f), D()
    K2, D2 = K(f * (1 + rng.uniform(-0.015, 0.015))), D()
    baseline = rng.uniform(4.1, 5.9)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    R = _rodrigues(axis * np.deg2rad(rng.uniform(0.5, 1.5)))
    c_right = np.array([baseline, rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)])  # in the left camera frame
    T = -R @ c_right  # X_r = R X_l + T
    return {"K1": K1, "D1": D1, "K2": K2, "D2": D2, "R": R.tolist(), "T": T.tolist()}


def _sines(rng, n: int, amp: float, fmin: float, fmax: float) -> dict:
    return {"amp": (amp * rng.uniform(0.5, 1.0, n) / np.sqrt(n)).tolist(),
            "freq": rng.uniform(fmin, fmax, n).tolist(), "phase": rng.uniform(0, 2 * np.pi, n).tolist()}


def _draw_once(rng: np.random.Generator, cfg: SynthConfig, spec: RecordingSpec) -> SceneParams:
    z0 = rng.uniform(50, 110)
    tilt, tdir = np.deg2rad(rng.uniform(15, 40)), rng.uniform(0, 2 * np.pi)
    path = {
        "z0": z0,
        "tilt": [tilt * np.cos(tdir), tilt * np.sin(tdir)],
        "roll": rng.uniform(-np.pi, np.pi),
        "pos": [_sines(rng, 2, a * z0 / 100, 0.02, 0.09) for a in (10.0, 7.0, 6.0)],  # mm, x y z
        "rot": [_sines(rng, 2, np.deg2rad(a), 0.03, 0.1) for a in (3.0, 3.0, 4.0)],  # tilt x, tilt y, roll
    }
    folds = []
    for _ in range(int(rng.integers(1, 4))):
        folds.append({"kind": str(rng.choice(["step", "ridge", "crease"])), "centre": rng.uniform(-0.3, 0.3, 2).tolist(),
                      "angle": rng.uniform(0, np.pi), "curv": rng.uniform(-0.012, 0.012),
                      "height": rng.uniform(2, 6), "width": rng.uniform(1.5, 4.5), "length": rng.uniform(25, 80)})
    wave_angle = rng.uniform(0, 2 * np.pi)
    surface = {
        "relief": rng.uniform(2.0, 5.5), "folds": folds,
        "breath": {"amp": rng.uniform(1.0, 3.0), "freq": rng.uniform(0.2, 0.33), "phase": rng.uniform(0, 2 * np.pi)},
        "pulse": {"amp": rng.uniform(0.2, 0.6), "freq": rng.uniform(1.0, 1.4), "phase": rng.uniform(0, 2 * np.pi),
                  "centre": rng.uniform(-0.2, 0.2, 2).tolist(), "radius": rng.uniform(6, 15)},
        "wave": {"amp": rng.uniform(0.3, 1.0), "wavelength": rng.uniform(20, 50), "freq": rng.uniform(0.1, 0.3),
                 "dir": [np.cos(wave_angle), np.sin(wave_angle)]},
        "seed": int(rng.integers(2**31)),
    }
    jitter = lambda c, a: np.clip(np.asarray(c) * (1 + rng.uniform(-a, a, 3)), 0, 1).tolist()  # noqa: E731
    texture = {
        "pink": jitter([0.55, 0.13, 0.10], 0.12), "red": jitter([0.38, 0.045, 0.04], 0.15),
        "fat": jitter([0.82, 0.52, 0.17], 0.06), "vessel": jitter([0.16, 0.012, 0.025], 0.15),
        "fat_threshold": rng.uniform(0.8, 1.6), "vessel_density": rng.uniform(0.6, 1.4),
        "seed": int(rng.integers(2**31)),
    }
    light = {"gain": rng.uniform(0.75, 1.05), "spot": int(rng.integers(1, 4)), "ambient": rng.uniform(0.01, 0.03),
             "ks": rng.uniform(0.3, 0.8), "shininess": rng.uniform(80, 250)}
    sensor = {"shot": rng.uniform(1e-4, 4e-4), "read": rng.uniform(0.001, 0.003), "vignette": rng.uniform(0.3, 0.55)}
    instrument = None
    if spec.instrument:
        zt = max(50.0, rng.uniform(0.5, 0.75) * z0)
        phi = rng.uniform(0, 2 * np.pi)
        instrument = {
            "radius": rng.uniform(2.5, 4.0), "tip": [zt * rng.uniform(-0.2, 0.2), zt * rng.uniform(-0.1, 0.1), zt],
            "move": [_sines(rng, 2, a, 0.06, 0.25) for a in (0.12 * zt, 0.06 * zt, 0.1 * zt)],
            "phi": phi, "elev": np.deg2rad(rng.uniform(8, 22)), "swing": _sines(rng, 1, np.deg2rad(10), 0.05, 0.15),
            "grey": rng.uniform(0.18, 0.3), "ks": rng.uniform(0.8, 1.3), "shininess": rng.uniform(30, 80),
            "band": rng.uniform(15, 30),
        }
    return SceneParams(cfg.seed, spec.index, tuple(cfg.size), float(cfg.fps), cfg.frames,
                       _draw_camera(rng, cfg.size), path, surface, texture, light, sensor, instrument)


def draw_scene_params(cfg: SynthConfig, spec: RecordingSpec, max_tries: int = 200) -> SceneParams:
    """Draw a recording's parameters; redraw (same random stream) until a cheap low-resolution depth probe
    over the sequence stays inside 42-195 mm, so the rendered depth lies in ``DEPTH_RANGE_MM``."""
    rng = _rng(cfg.seed, spec.index, 0)
    for _ in range(max_tries):
        p = _draw_once(rng, cfg, spec)
        scene = build_scene(p, texture=False)
        if scene is None:  # distortion not invertible over the image: redraw
            continue
        zmin, zmax = _probe_depth(scene)
        if zmin >= DEPTH_RANGE_MM[0] + 2 and zmax <= DEPTH_RANGE_MM[1] - 5:
            return p
    raise RuntimeError(f"could not draw a scene inside {DEPTH_RANGE_MM} mm for {spec.id}")


# --------------------------------------------------------------------------------------------------
# Scene: calibration, rectification, canvas, world grids
# --------------------------------------------------------------------------------------------------
@dataclass
class Scene:
    params: SceneParams
    calib: StereoCalibration
    rect: calib.Rectification
    f: float  # rectified focal length (px)
    cx: float
    cy: float
    baseline: float  # mm, right camera at (+baseline, 0, 0) of the rectified frame
    x0: int  # canvas pixel (0, 0) = rectified pixel (x0, y0); x0, y0 <= 0
    y0: int
    dx: np.ndarray  # (Hc, Wc) rig-frame ray direction (dx, dy, 1) of every canvas pixel
    dy: np.ndarray
    raw_maps: list  # per view: (map_x, map_y) float32 (H, W): raw pixel -> canvas position
    vignette: list  # per view: (H, W, 1) float32
    grid_origin: tuple[float, float]  # world (X, Y) of grid cell (0, 0), mm
    res_geo: float  # mm per geometry cell
    res_tex: float  # mm per texture cell
    h0: np.ndarray  # (Ny, Nx) static height (mm)
    g0: np.ndarray  # (Ny, Nx, 2) its gradient (dh/dX, dh/dY)
    deform: np.ndarray  # (4, Ny/q, Nx/q, 3): coarse deformation fields (value, d/dX, d/dY), see _deform_coeffs
    hb: float = 0.0  # bound of |h| (mm)
    texture: np.ndarray | None = field(default=None, repr=False)  # (Nty, Ntx, 4): linear RGB albedo, ks

    @property
    def size(self) -> tuple[int, int]:
        return self.params.size

    @property
    def canvas_size(self) -> tuple[int, int]:
        return self.dx.shape[1], self.dx.shape[0]


def _calibration(p: SceneParams) -> StereoCalibration:
    c = p.camera
    return StereoCalibration(np.array(c["K1"]), np.array(c["D1"]), np.array(c["K2"]), np.array(c["D2"]),
                             np.array(c["R"]), np.array(c["T"]), tuple(p.size))


def _undistort(pts, K, D, R, P) -> np.ndarray:
    """``cv2.undistortPoints`` iterated to convergence (its default stops after 5 iterations)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
        return cv2.undistortPointsIter(pts, K, D, R, P, crit)
    return cv2.undistortPoints(pts, K, D, R=R, P=P, criteria=crit)


def _raw_to_rect(K, D, R, P, size) -> tuple[np.ndarray, np.ndarray] | None:
    """Rectified position of every raw pixel, (H, W) x and y; None if the inverse distortion is not exact."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u, v], -1).reshape(-1, 1, 2)
    und = _undistort(pts, K, D, R, P).reshape(h, w, 2)
    # check: distorting back must land on the raw pixel
    norm = _undistort(pts, K, D, None, None)
    back = cv2.projectPoints(cv2.convertPointsToHomogeneous(norm).reshape(-1, 3), np.zeros(3), np.zeros(3), K, D)[0]
    if np.abs(back.reshape(h, w, 2) - np.stack([u, v], -1)).max() > 1e-3:
        return None
    return und[..., 0], und[..., 1]


def _sum_sines(d: dict, t: float) -> float:
    return float(sum(a * np.sin(2 * np.pi * f * t + ph)
                     for a, f, ph in zip(d["amp"], d["freq"], d["phase"], strict=True)))


def rig_pose(p: SceneParams, t: float) -> tuple[np.ndarray, np.ndarray]:
    """World-from-rig rotation ``Rw`` (3x3) and rig (left camera) position ``C`` (3,) at time ``t`` (s).
    The rig frame is the rectified left camera frame; the tissue lies around world ``Z = 0``."""
    def s(d):
        return _sum_sines(d, t)

    pa = p.path
    C = np.array([s(pa["pos"][0]), s(pa["pos"][1]), s(pa["pos"][2]) - pa["z0"]])
    tilt = [pa["tilt"][0] + s(pa["rot"][0]), pa["tilt"][1] + s(pa["rot"][1])]
    roll = pa["roll"] + s(pa["rot"][2])
    cr, sr = np.cos(roll), np.sin(roll)
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1.0]])
    return _rodrigues([tilt[0], tilt[1], 0.0]) @ Rz, C


def _deform_coeffs(p: SceneParams, t: float) -> np.ndarray:
    s = p.surface
    b, pu, wv = s["breath"], s["pulse"], s["wave"]
    breath = np.sin(2 * np.pi * b["freq"] * t + b["phase"])
    pulse = (0.5 + 0.5 * np.cos(2 * np.pi * pu["freq"] * t + pu["phase"])) ** 4
    w = 2 * np.pi * wv["freq"] * t
    return np.array([breath, pulse, np.cos(w), np.sin(w)], np.float32)


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Zero-mean, unit-std smooth noise on a ``shape = (ny, nx)`` grid with features ~``cell`` cells wide."""
    ny, nx = shape
    cell = max(float(cell), 1.5)
    cy, cx = int(np.ceil(ny / cell)) + 4, int(np.ceil(nx / cell)) + 4
    coarse = cv2.GaussianBlur(rng.standard_normal((cy, cx)).astype(np.float32), (0, 0), 0.6)
    big = cv2.resize(coarse, (int(round(cx * cell)), int(round(cy * cell))), interpolation=cv2.INTER_CUBIC)
    o = int(2 * cell)
    out = big[o:o + ny, o:o + nx]
    return (out - out.mean()) / (out.std() + 1e-8)


def _grad(a: np.ndarray, res: float) -> np.ndarray:
    gy, gx = np.gradient(a, res)
    return np.ascontiguousarray(np.stack([gx, gy], -1), dtype=np.float32)


def _footprint(p: SceneParams, rays: tuple[np.ndarray, np.ndarray], baseline: float, hb: float):
    """World XY bounding box of everything the canvas sees over the sequence (surface within ``|Z| <= hb``)."""
    dxs, dys = rays
    corners = np.array([[dxs[0, 0], dys[0, 0]], [dxs[0, -1], dys[0, -1]], [dxs[-1, 0], dys[-1, 0]],
                        [dxs[-1, -1], dys[-1, -1]]])
    d = np.concatenate([corners, np.ones((4, 1))], 1)
    pts = []
    for t in np.linspace(0, p.frames / p.fps, 31):
        Rw, C = rig_pose(p, t)
        dw = d @ Rw.T
        if np.any(dw[:, 2] <= 0.05):
            return None
        for ov in (0.0, baseline):
            o = C + Rw[:, 0] * ov
            for z in (-hb, hb):
                s = (z - o[2]) / dw[:, 2]
                pts.append(o[:2] + s[:, None] * dw[:, :2])
    pts = np.concatenate(pts)
    lo, hi = pts.min(0), pts.max(0)
    pad = 0.05 * (hi - lo) + 3.0
    return lo - pad, hi + pad


def build_scene(p: SceneParams, texture: bool = True) -> Scene | None:
    """Precompute everything a recording's frames share. ``texture=False`` skips the albedo (depth only).
    Returns None for unusable draws (lens distortion not invertible over the image, a canvas over 3x the
    image, a ray nearly parallel to the tissue); ``draw_scene_params`` then redraws."""
    w, h = p.size
    cal = _calibration(p)
    rect = calib.compute_rectification(cal, (w, h), alpha=0.0)
    f, cx, cy = float(rect.P1[0, 0]), float(rect.P1[0, 2]), float(rect.P1[1, 2])
    baseline = float(-rect.P2[0, 3] / rect.P2[0, 0])
    maps = []
    for K, D, R, P in ((cal.K1, cal.D1, rect.R1, rect.P1), (cal.K2, cal.D2, rect.R2, rect.P2)):
        m = _raw_to_rect(K, D, R, P, (w, h))
        if m is None:
            return None
        maps.append(m)
    allx = np.concatenate([m[0].ravel() for m in maps] + [np.array([0.0, w - 1])])
    ally = np.concatenate([m[1].ravel() for m in maps] + [np.array([0.0, h - 1])])
    x0, y0 = int(np.floor(allx.min())) - 2, int(np.floor(ally.min())) - 2
    wc, hc = int(np.ceil(allx.max())) + 3 - x0, int(np.ceil(ally.max())) + 3 - y0
    if wc > 3 * w or hc > 3 * h:
        return None
    xs = (np.arange(wc, dtype=np.float32) + x0 - cx) / f
    ys = (np.arange(hc, dtype=np.float32) + y0 - cy) / f
    dx, dy = np.meshgrid(xs, ys)
    raw_maps = [((m[0] - x0).astype(np.float32), (m[1] - y0).astype(np.float32)) for m in maps]
    vig = []
    for K in (cal.K1, cal.K2):
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        r2 = ((u - K[0, 2]) ** 2 + (v - K[1, 2]) ** 2) / K[0, 0] ** 2
        vig.append((1 - p.sensor["vignette"] * (1 - 1 / (1 + r2) ** 2)).astype(np.float32)[..., None])

    # world grids: geometry (height field) and texture, sized to the footprint
    s = p.surface
    hb = 4 * s["relief"] + sum(fd["height"] for fd in s["folds"]) + s["breath"]["amp"] + s["pulse"]["amp"] \
        + s["wave"]["amp"]
    fp = _footprint(p, (dx, dy), baseline, hb)
    if fp is None:
        return None
    lo, hi = fp
    z_near = max(DEPTH_RANGE_MM[0], 0.75 * p.path["z0"] - hb)
    res_tex = max(0.8 * z_near / f, float((hi - lo).max()) / 2048)
    res_geo = 2 * res_tex
    q = _DEFORM_COARSE  # the fine grid is a whole number of coarse deformation cells
    ny = q * int(np.ceil(((hi[1] - lo[1]) / res_geo + 2) / q))
    nx = q * int(np.ceil(((hi[0] - lo[0]) / res_geo + 2) / q))
    h0, g0, deform = _geometry(p, (ny, nx), (float(lo[0]), float(lo[1])), res_geo, hb)
    scene = Scene(p, cal, rect, f, cx, cy, baseline, x0, y0, dx, dy, raw_maps, vig,
                  (float(lo[0]), float(lo[1])), res_geo, res_tex, h0, g0, deform, hb)
    if texture:
        nty, ntx = int(np.ceil(ny * res_geo / res_tex)) + 1, int(np.ceil(nx * res_geo / res_tex)) + 1
        scene.texture = _texture(p, (nty, ntx), res_tex)
    return scene


def _geometry(p: SceneParams, shape, origin, res: float, hb: float):
    """Static height ``h0`` (relief + folds) and deformation fields (breathing, pulse, travelling wave)."""
    s = p.surface
    rng = np.random.default_rng(s["seed"])
    ny, nx = shape
    X = (origin[0] + res * np.arange(nx, dtype=np.float32))[None, :]
    Y = (origin[1] + res * np.arange(ny, dtype=np.float32))[:, None]
    relief = 0.6 * _smooth_noise(rng, shape, 30 / res) + 0.3 * _smooth_noise(rng, shape, 12 / res) \
        + 0.1 * _smooth_noise(rng, shape, 5 / res)
    h0 = s["relief"] * np.clip(relief / relief.std(), -4, 4)
    # folds are placed relative to the centre of what the camera sees
    Xc, Yc = -p.path["z0"] * np.tan(p.path["tilt"][1]), p.path["z0"] * np.tan(p.path["tilt"][0])
    span = p.path["z0"]
    for fd in s["folds"]:
        ca, sa = np.cos(fd["angle"]), np.sin(fd["angle"])
        u0, v0 = X - (Xc + fd["centre"][0] * span), Y - (Yc + fd["centre"][1] * span)
        u, v = u0 * ca + v0 * sa, -u0 * sa + v0 * ca
        d = u + fd["curv"] * v**2
        win = np.exp(-((v / fd["length"]) ** 2))
        if fd["kind"] == "step":
            prof = 0.5 * np.tanh(d / fd["width"])
        else:
            prof = np.exp(-((d / fd["width"]) ** 2)) * (1 if fd["kind"] == "ridge" else -1)
        h0 = h0 + fd["height"] * prof * win
    h0 = np.clip(h0, -hb, hb).astype(np.float32)
    # deformation fields on the coarse grid: coarse cell j is centred on fine cell (j + 0.5) q - 0.5, so that
    # cv2.resize by q (linear) puts the values back on the fine grid
    q = _DEFORM_COARSE
    cshape = (ny // q, nx // q)
    cres = res * q
    X = (origin[0] + res * ((np.arange(nx // q, dtype=np.float32) + 0.5) * q - 0.5))[None, :]
    Y = (origin[1] + res * ((np.arange(ny // q, dtype=np.float32) + 0.5) * q - 0.5))[:, None]
    br, pu, wv = s["breath"], s["pulse"], s["wave"]
    breath = br["amp"] * (0.5 + 0.5 * np.tanh(_smooth_noise(rng, cshape, 50 / cres)))
    pc = (Xc + pu["centre"][0] * span, Yc + pu["centre"][1] * span)
    pulse = pu["amp"] * np.exp(-((X - pc[0]) ** 2 + (Y - pc[1]) ** 2) / (2 * pu["radius"] ** 2))
    k = 2 * np.pi / wv["wavelength"]
    phase = k * (X * wv["dir"][0] + Y * wv["dir"][1])
    env = wv["amp"] * np.exp(-((X - Xc) ** 2 + (Y - Yc) ** 2) / (2 * (1.5 * span) ** 2))
    fields = [breath, pulse, env * np.cos(phase), env * np.sin(phase)]
    deform = np.stack([np.concatenate([np.broadcast_to(fl, cshape)[..., None], _grad(fl * np.ones(cshape), cres)], -1)
                       for fl in fields]).astype(np.float32)
    return h0, _grad(h0, res), deform


def _texture(p: SceneParams, shape, res: float) -> np.ndarray:
    """World albedo (linear RGB) and specular strength, ``(ny, nx, 4)`` float32."""
    tx = p.texture
    rng = np.random.default_rng(tx["seed"])
    ny, nx = shape
    sig = lambda a: 1 / (1 + np.exp(-a))  # noqa: E731
    # mottled tissue: pink <-> deep red, fine brightness mottling
    mix = sig(1.6 * _smooth_noise(rng, shape, 10 / res) + 0.5 * _smooth_noise(rng, shape, 3 / res))[..., None]
    col = (1 - mix) * np.array(tx["pink"], np.float32) + mix * np.array(tx["red"], np.float32)
    mottle = 1 + 0.06 * _smooth_noise(rng, shape, 0.5 / res) + 0.09 * _smooth_noise(rng, shape, 1.5 / res) \
        + 0.12 * _smooth_noise(rng, shape, 6 / res)
    col = col * mottle[..., None]
    # fat: yellow patches with lobular texture
    fat = np.clip((_smooth_noise(rng, shape, 14 / res) - tx["fat_threshold"]) / 0.35, 0, 1)
    fat = fat * fat * (3 - 2 * fat)
    lobules = 1 + 0.08 * _smooth_noise(rng, shape, 2.5 / res) - 0.1 * np.clip(
        1 - np.abs(_smooth_noise(rng, shape, 3 / res)) / 0.2, 0, 1)  # lobules with darker septa
    fat_col = np.array(tx["fat"], np.float32) * lobules[..., None]
    col = col * (1 - fat[..., None]) + fat_col * fat[..., None]
    # vessels: explicit branching trees (drawn polylines) + a fine capillary network (noise zero-crossings)
    vmask = _vessel_mask(rng, shape, res, tx["vessel_density"])
    capil = np.clip(1 - np.abs(_smooth_noise(rng, shape, 4 / res)) / 0.12, 0, 1)
    capil *= 0.35 * np.clip(_smooth_noise(rng, shape, 15 / res) + 0.3, 0, 1)
    vmask = np.maximum(vmask, capil) * (1 - 0.7 * fat)
    col = col * (1 - vmask[..., None]) + np.array(tx["vessel"], np.float32) * vmask[..., None]
    wet = np.clip(0.5 + 0.6 * _smooth_noise(rng, shape, 12 / res), 0.05, 1.2)  # wet (shiny) and dry zones
    ks = p.light["ks"] * wet * (1 + 0.3 * fat)
    return np.ascontiguousarray(np.concatenate([np.clip(col, 0, 1), ks[..., None]], -1), dtype=np.float32)


def _vessel_mask(rng: np.random.Generator, shape, res: float, density: float) -> np.ndarray:
    """Opacity ``(ny, nx)`` in [0, 1] of branching vessel trees (random-walk polylines, thinner per level)."""
    ny, nx = shape
    segs = []  # (width_mm, points in cells)

    def grow(p0, ang, width, length, level):
        n = 10
        a = ang
        pts = [p0]
        for _ in range(n):
            a += rng.normal(0, 0.22)
            pts.append(pts[-1] + (length / n) * np.array([np.cos(a), np.sin(a)]))
        segs.append((width, np.array(pts) / res))
        if level < 5 and width > 0.18 and len(segs) < 6000:
            for _ in range(int(rng.integers(1, 4))):
                j = int(rng.integers(3, n + 1))
                grow(pts[j], a + rng.choice([-1, 1]) * rng.uniform(0.35, 1.0), width * rng.uniform(0.55, 0.75),
                     length * rng.uniform(0.5, 0.8), level + 1)

    area = nx * ny * res * res
    for _ in range(max(1, int(density * area / 45.0**2))):
        start = np.array([rng.uniform(0, nx), rng.uniform(0, ny)]) * res
        grow(start, rng.uniform(0, 2 * np.pi), rng.uniform(0.7, 1.6), rng.uniform(25, 60), 0)
    mask = np.zeros((ny, nx), np.uint8)
    for width, pts in sorted(segs, key=lambda s: s[0]):
        thick = max(1, int(round(width / res)))
        val = int(255 * min(1.0, 0.45 + 0.35 * width))
        cv2.polylines(mask, [np.round(pts * 16).astype(np.int32)], False, val, thick, cv2.LINE_AA, shift=4)
    return cv2.GaussianBlur(mask.astype(np.float32) / 255, (0, 0), 0.7)


# --------------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------------
def _remap(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear sample ``img`` (H, W[, C]) at positions ``(mx, my)`` (any shape; border replicated)."""
    shp = mx.shape
    mx, my = mx.astype(np.float32, copy=False), my.astype(np.float32, copy=False)
    if mx.ndim >= 2 and shp[-1] < 16384:
        mx, my = mx.reshape(-1, shp[-1]), my.reshape(-1, shp[-1])
        n = None
    else:  # a flat list of points: lay it out as rows of 1024
        n = mx.size
        pad = (-n) % 1024
        mx, my = (np.pad(a.ravel(), (0, pad), mode="edge").reshape(-1, 1024) for a in (mx, my))
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if n is not None:
        out = out.reshape((-1,) + img.shape[2:])[:n]
    return out.reshape(shp + img.shape[2:])


def _frame_window(scene: Scene, Rw: np.ndarray, C: np.ndarray, dx, dy) -> tuple[int, int, int, int]:
    """Rows ``r0:r1`` and columns ``c0:c1`` of the geometry grid (multiples of the deformation coarsening)
    that the rays ``dx, dy`` of this frame can reach (surface within ``|Z| <= hb``)."""
    q = _DEFORM_COARSE
    res, (X0, Y0) = scene.res_geo, scene.grid_origin
    ny, nx = scene.h0.shape
    d = np.array([[dx[i, j], dy[i, j], 1.0] for i in (0, -1) for j in (0, -1)]) @ Rw.T
    pts = []
    for ov in (0.0, scene.baseline):
        o = C + Rw[:, 0] * ov
        for z in (-scene.hb, scene.hb):
            pts.append(o[:2] + ((z - o[2]) / d[:, 2])[:, None] * d[:, :2])
    pts = np.concatenate(pts)
    gx, gy = (pts[:, 0] - X0) / res, (pts[:, 1] - Y0) / res
    pad = q + 2
    c0 = max(0, int(np.floor((gx.min() - pad) / q)) * q)
    r0 = max(0, int(np.floor((gy.min() - pad) / q)) * q)
    c1 = min(nx, int(np.ceil((gx.max() + pad) / q)) * q)
    r1 = min(ny, int(np.ceil((gy.max() + pad) / q)) * q)
    return r0, r1, c0, c1


def _surface_at(scene: Scene, t: float, win=None) -> tuple[np.ndarray, np.ndarray]:
    """Height ``h(X, Y, t)`` on the geometry grid at time ``t`` (rows ``r0:r1``, columns ``c0:c1`` of it when
    ``win = (r0, r1, c0, c1)`` is given), and the deformation (value, d/dX, d/dY) on the coarse grid."""
    q = _DEFORM_COARSE
    r0, r1, c0, c1 = win if win is not None else (0, scene.h0.shape[0], 0, scene.h0.shape[1])
    c = _deform_coeffs(scene.params, t)
    D = scene.deform[:, r0 // q:r1 // q, c0 // q:c1 // q]
    d = c[0] * D[0] + c[1] * D[1] + c[2] * D[2] + c[3] * D[3]  # (rows/q, cols/q, 3)
    up = cv2.resize(np.ascontiguousarray(d[..., 0]), (c1 - c0, r1 - r0), interpolation=cv2.INTER_LINEAR)
    return scene.h0[r0:r1, c0:c1] + up, d


def _gradient_at(scene: Scene, d: np.ndarray, win, gx, gy) -> np.ndarray:
    """Surface gradient (..., 2) at global geometry-grid positions ``gx, gy``: static part from the fine
    grid, deformation part from the coarse window ``d`` of ``_surface_at``."""
    q = _DEFORM_COARSE
    grad = _remap(scene.g0, gx, gy)
    grad += _remap(np.ascontiguousarray(d[..., 1:]), (gx - win[2] + 0.5) / q - 0.5, (gy - win[0] + 0.5) / q - 0.5)
    return grad


def _g(h, z, ax, ay, bx, by):
    """``g(z) = z - h(x(z), y(z))`` along the rays: < 0 above the surface, >= 0 below."""
    return z - _remap(h, ax + z * bx, ay + z * by)


def _refine(h, ax, ay, bx, by, za, zb, ga, gb):
    """Regula falsi inside brackets ``[za, zb]`` with ``g(za) < 0 <= g(zb)``."""
    for _ in range(_REFINE_STEPS):
        z = za - ga * (zb - za) / np.maximum(gb - ga, 1e-9)
        g = _g(h, z, ax, ay, bx, by)
        neg = g < 0
        np.copyto(za, z, where=neg)
        np.copyto(ga, g, where=neg)
        np.copyto(zb, z, where=~neg)
        np.copyto(gb, g, where=~neg)
    return za - ga * (zb - za) / np.maximum(gb - ga, 1e-9)


def _march(h, levels, ax, ay, bx, by):
    """First crossing of every ray over the height ``levels``, refined: world height ``z`` of the hit."""
    G = np.stack([_g(h, z, ax, ay, bx, by) for z in levels])
    k = np.maximum(np.argmax(G >= 0, axis=0), 1)[None]  # g(levels[-1]) >= 0 always: h <= max
    ga, gb = np.take_along_axis(G, k - 1, 0)[0], np.take_along_axis(G, k, 0)[0]
    dz = np.float32(levels[1] - levels[0])
    za = levels[0] + (k[0] - 1).astype(np.float32) * dz
    return _refine(h, ax, ay, bx, by, za, za + dz, ga, gb)


def _cast_tissue(scene: Scene, t: float, Rw: np.ndarray, C: np.ndarray, dx, dy):
    """First hit of every ray (both views stacked) with the height field at time ``t``.

    Rays: origin ``o_v`` (rig (0,0,0) or (B,0,0)), direction rig ``(dx, dy, 1)``, so the ray parameter is
    the rectified depth. A ray point is parametrised by its world height ``z``: grid position
    ``x(z) = a_x + z b_x``. Coarse rays (every ``_COARSE``-th pixel) march ``_MARCH_STEPS`` height levels
    over this frame's min..max and take the first sign change of ``g = z - h(x(z), y(z))``; every fine ray
    then checks the bracket spanned by its coarse neighbours (first crossing of lo, mid, hi) and rays without
    a valid bracket march in full; regula falsi refines. Returns ``depth (2, ...)`` in mm and the grid
    coordinates ``gx, gy`` of the hits.
    """
    res, (X0, Y0) = scene.res_geo, scene.grid_origin
    win = _frame_window(scene, Rw, C, dx, dy)
    h, d = _surface_at(scene, t, win)
    Rw, C = Rw.astype(np.float32), C.astype(np.float32)
    dwx = Rw[0, 0] * dx + Rw[0, 1] * dy + Rw[0, 2]
    dwy = Rw[1, 0] * dx + Rw[1, 1] * dy + Rw[1, 2]
    dwz = Rw[2, 0] * dx + Rw[2, 1] * dy + Rw[2, 2]
    bx, by = dwx / dwz / res, dwy / dwz / res
    origins = np.stack([C, C + Rw[:, 0] * np.float32(scene.baseline)])  # (2, 3) world ray origins
    ax = np.stack([(o[0] - X0) / res - win[2] - o[2] * bx for o in origins]).astype(np.float32)
    ay = np.stack([(o[1] - Y0) / res - win[0] - o[2] * by for o in origins]).astype(np.float32)
    levels = np.linspace(float(h.min()), float(h.max()), _MARCH_STEPS + 1, dtype=np.float32)
    cs = _COARSE
    hc, wc = dx.shape
    if hc < 8 * cs or wc < 8 * cs:
        z = _march(h, levels, ax, ay, bx, by)
    else:
        zc = _march(h, levels, ax[:, ::cs, ::cs], ay[:, ::cs, ::cs], bx[::cs, ::cs], by[::cs, ::cs])
        kern = np.ones((3, 3), np.uint8)
        lo = np.stack([cv2.erode(v, kern, borderType=cv2.BORDER_REPLICATE) for v in zc])
        hi = np.stack([cv2.dilate(v, kern, borderType=cv2.BORDER_REPLICATE) for v in zc])
        margin = np.float32(0.3) + 0.25 * (hi - lo)
        up = lambda a: np.repeat(np.repeat(a, cs, 1), cs, 2)[:, :hc, :wc]  # noqa: E731
        zlo, zhi = up(lo - margin), up(hi + margin)
        zmid = 0.5 * (zlo + zhi)
        glo, gmid, ghi = (_g(h, z, ax, ay, bx, by) for z in (zlo, zmid, zhi))
        first = gmid >= 0  # the first crossing is in the lower half
        za, ga = np.where(first, zlo, zmid), np.where(first, glo, gmid)
        zb, gb = np.where(first, zmid, zhi), np.where(first, gmid, ghi)
        z = _refine(h, ax, ay, bx, by, za, zb, ga, gb)
        bad = ~((glo < 0) & (ghi >= 0))
        if bad.any():
            bxb, byb = np.broadcast_to(bx, ax.shape)[bad], np.broadcast_to(by, ay.shape)[bad]
            z[bad] = _march(h, levels, ax[bad], ay[bad], bxb, byb)
    depth = (z - origins[:, 2, None, None]) / dwz
    gx, gy = ax + z * bx + win[2], ay + z * by + win[0]
    return depth.astype(np.float32), gx, gy, _gradient_at(scene, d, win, gx, gy)


def _instrument_pose(p: SceneParams, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Tip position (rig frame, mm) and unit axis direction pointing from the tip back along the shaft."""
    ins = p.instrument

    def s(d):
        return _sum_sines(d, t)

    tip = np.array(ins["tip"]) + np.array([s(m) for m in ins["move"]])
    phi, el = ins["phi"] + s(ins["swing"]), ins["elev"]
    u = np.array([np.cos(phi) * np.cos(el), np.sin(phi) * np.cos(el), -np.sin(el)])
    return tip, u


def _cast_instrument(p: SceneParams, t: float, baseline: float, dx, dy):
    """Closed-form intersection of the rays with the shaft: an infinite cylinder of radius ``r`` behind the
    tip (axial coordinate >= 0) plus a sphere of radius ``r`` at the tip (the rounded end).

    Rays as in ``_cast_tissue`` (rig frame, direction ``(dx, dy, 1)``, so the ray parameter is the depth).
    Returns depth (2, ...) (inf where missed), the rig-frame normal as 3 arrays (2, ...) and the axial
    coordinate along the shaft in mm (2, ...) (-1 on the tip sphere).
    """
    tip, u = _instrument_pose(p, t)
    r = float(p.instrument["radius"])
    du = dx * np.float32(u[0]) + dy * np.float32(u[1]) + np.float32(u[2])
    dd = dx * dx + dy * dy + 1
    a2 = 2 * np.maximum(dd - du * du, 1e-12)
    depth, normal, axial = [], [[], [], []], []
    for ov in (0.0, baseline):
        w = np.array([ov, 0.0, 0.0]) - tip
        wu = float(w @ u)
        wp = (w - wu * u).astype(np.float32)
        b = 2 * (dx * wp[0] + dy * wp[1] + wp[2])
        disc = b * b - 2 * a2 * np.float32(wp @ wp - r * r)
        s_cyl = (-b - np.sqrt(np.maximum(disc, 0))) / a2
        t_ax = wu + s_cyl * du
        s_cyl[(disc < 0) | (t_ax < 0) | (s_cyl <= 0)] = np.inf
        w32 = w.astype(np.float32)
        bs = 2 * (dx * w32[0] + dy * w32[1] + w32[2])
        disc_s = bs * bs - 4 * dd * np.float32(w @ w - r * r)
        s_sph = (-bs - np.sqrt(np.maximum(disc_s, 0))) / (2 * dd)
        s_sph[(disc_s < 0) | (s_sph <= 0)] = np.inf
        use_cyl = s_cyl <= s_sph
        s = np.minimum(s_cyl, s_sph)
        sf = np.where(np.isfinite(s), s, 0)
        t_hit = np.where(use_cyl, wu + sf * du, 0)
        for i, Pi in enumerate((ov + sf * dx, sf * dy, sf)):
            normal[i].append((Pi - np.float32(tip[i]) - t_hit * np.float32(u[i])) / r)
        depth.append(s)
        axial.append(np.where(use_cyl, t_hit, -1))
    return (np.stack(depth).astype(np.float32), [np.stack(c).astype(np.float32) for c in normal],
            np.stack(axial).astype(np.float32))


def _shade(scene: Scene, P, n, albedo, ks, shininess, specular: bool) -> np.ndarray:
    """Linear radiance (2, ..., 3) of surface points ``P`` with normals ``n`` (rig frame, each 3 arrays of
    shape (2, ...)): one light at the tip (B/2, 0, 0) with inverse-square and spot (cos^m off the optical
    axis) falloff; Lambertian diffuse with ``albedo`` (2, ..., 3) + ambient; Blinn-Phong specular
    ``ks (ndoth)^shininess`` toward each view's own camera centre (view-dependent)."""
    lt = scene.params.light
    px, py, pz = P
    nx, ny, nz = n
    lx, ly, lz = np.float32(scene.baseline / 2) - px, -py, -pz
    inv = 1 / np.sqrt(lx * lx + ly * ly + lz * lz)
    lx, ly, lz = lx * inv, ly * inv, lz * inv
    ndotl = np.maximum(nx * lx + ny * ly + nz * lz, 0)
    cos_axis = np.clip(-lz, 0, 1)
    spot = cos_axis
    for _ in range(int(lt["spot"]) - 1):
        spot = spot * cos_axis
    irr = np.float32(lt["gain"] * scene.params.path["z0"] ** 2) * spot * inv * inv
    out = albedo * (irr * ndotl + np.float32(lt["ambient"]))[..., None]
    if specular:
        ov = np.array([0.0, scene.baseline], np.float32).reshape(2, *([1] * (px.ndim - 1)))
        vx, vy, vz = ov - px, -py, -pz
        vinv = 1 / np.sqrt(vx * vx + vy * vy + vz * vz)
        hx, hy, hz = vx * vinv + lx, vy * vinv + ly, vz * vinv + lz
        ndoth = (nx * hx + ny * hy + nz * hz) / np.sqrt(hx * hx + hy * hy + hz * hz)
        cut = np.exp(np.log(1e-4) / float(np.min(shininess)))  # below: ndoth ** shininess < 1e-4
        m = (ndoth > cut) & (ndotl > 0)
        spec = np.zeros_like(ndoth)
        sh = shininess[m] if np.ndim(shininess) else shininess
        spec[m] = (ks[m] * irr[m]) * np.exp(sh * np.log(ndoth[m]))
        out += spec[..., None]
    return out


def _render_canvas(scene: Scene, t: float, specular: bool = True, dx=None, dy=None):
    """Both views at time ``t`` on the canvas (or on the given rig rays ``dx, dy``).

    Returns linear RGB (2, Hc, Wc, 3), depth (2, Hc, Wc) in mm along the rectified optical axis, and the
    instrument mask (2, Hc, Wc) (None without an instrument).
    """
    dx = scene.dx if dx is None else dx
    dy = scene.dy if dy is None else dy
    p = scene.params
    Rw, C = rig_pose(p, t)
    depth, gx, gy, grad = _cast_tissue(scene, t, Rw, C, dx, dy)
    inv = 1 / np.sqrt(grad[..., 0] ** 2 + grad[..., 1] ** 2 + 1)
    nw = (grad[..., 0] * inv, grad[..., 1] * inv, -inv)  # world normal, facing the camera
    R = Rw.astype(np.float32)
    n = [R[0, i] * nw[0] + R[1, i] * nw[1] + R[2, i] * nw[2] for i in range(3)]  # rig normal = Rw^T n_w
    ratio = np.float32(scene.res_geo / scene.res_tex)
    tex = _remap(scene.texture, gx * ratio, gy * ratio)
    albedo, ks = tex[..., :3], tex[..., 3]
    shininess = np.float32(p.light["shininess"])
    front = None
    if p.instrument is not None:
        ins = p.instrument
        d_ins, n_ins, axial = _cast_instrument(p, t, scene.baseline, dx, dy)
        front = d_ins < depth
        if front.any():
            np.copyto(depth, d_ins, where=front)
            for i in range(3):
                np.copyto(n[i], n_ins[i], where=front)
            band = (np.mod(axial, np.float32(ins["band"])) < 2.5) & (axial > 4)
            grey = np.where(band, np.float32(0.03), np.float32(ins["grey"])) * np.where(axial < 0, 0.8, 1.0)
            tint = np.array([0.97, 1.0, 1.04], np.float32)
            albedo = np.where(front[..., None], grey[..., None].astype(np.float32) * tint, albedo)
            ks = np.where(front, np.where(band, 0.3, 1.0) * np.float32(ins["ks"]), ks).astype(np.float32)
            shininess = np.where(front, np.float32(ins["shininess"]), shininess)
    ov = np.array([0.0, scene.baseline], np.float32).reshape(2, *([1] * dx.ndim))
    P = (ov + depth * dx, depth * dy, depth)
    rgb = _shade(scene, P, n, albedo, ks, shininess, specular)
    return rgb.astype(np.float32, copy=False), depth, front


_LUT_MAX = 4.0  # linear radiance range of the tone curve's lookup table


def _tone_lut() -> np.ndarray:
    """Camera response: linear up to 0.8, a soft shoulder to 1 above (highlights roll off), then sRGB."""
    x = np.linspace(0, _LUT_MAX, 65536, dtype=np.float64)
    y = np.where(x <= 0.8, x, 0.8 + 0.2 * (1 - np.exp(-(x - 0.8) / 0.2)))
    return np.round(255 * np.where(y <= 0.0031308, 12.92 * y, 1.055 * y ** (1 / 2.4) - 0.055)).astype(np.uint8)


_TONE_LUT = _tone_lut()


def _to_srgb8(lin: np.ndarray) -> np.ndarray:
    """Linear radiance -> display uint8 (tone curve + sRGB) via a 16-bit lookup table."""
    idx = (np.clip(lin, 0, _LUT_MAX) * (65535 / _LUT_MAX) + 0.5).astype(np.uint16)
    return _TONE_LUT[idx]


def _crop(scene: Scene, a: np.ndarray) -> np.ndarray:
    w, h = scene.size
    return a[:, -scene.y0:-scene.y0 + h, -scene.x0:-scene.x0 + w]


def _gt(scene: Scene, depth: np.ndarray) -> dict:
    """Rectified GT from the canvas depth: disparities (2, H, W) float32 and occlusion masks."""
    dep = _crop(scene, depth)
    disp = (scene.f * scene.baseline / dep).astype(np.float32)
    w, h = scene.size
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    occ = []
    for v, sign in ((0, -1.0), (1, 1.0)):
        xo = xs + sign * disp[v]
        other = cv2.remap(disp[1 - v], xo, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        occ.append((xo < 0) | (xo > w - 1) | (other > disp[v] + _OCC_TOL_PX))
    return {"disp": disp, "occ": np.stack(occ), "depth": dep}


def render_ideal_pair(scene: Scene, frame: int, specular: bool = True) -> dict:
    """The ideal rectified pair of frame ``frame`` (time ``frame / fps``), without noise or vignetting.

    Returns ``left``, ``right`` (H, W, 3) uint8 sRGB; ``disp_left``, ``disp_right`` (H, W) float32 px;
    ``occ_left``, ``occ_right`` (H, W) bool; ``depth_left``, ``depth_right`` (H, W) float32 mm.
    ``specular=False`` leaves only view-independent shading, so the two views agree point for point.
    """
    rgb, depth, _ = _render_canvas(scene, frame / scene.params.fps, specular)
    return _ideal_from_canvas(scene, rgb, depth)


def _ideal_from_canvas(scene: Scene, rgb: np.ndarray, depth: np.ndarray) -> dict:
    img = _to_srgb8(_crop(scene, rgb))
    gt = _gt(scene, depth)
    return {"left": img[0], "right": img[1], "disp_left": gt["disp"][0], "disp_right": gt["disp"][1],
            "occ_left": gt["occ"][0], "occ_right": gt["occ"][1], "depth_left": gt["depth"][0],
            "depth_right": gt["depth"][1]}


def _raw_from_canvas(scene: Scene, rgb: np.ndarray, frame: int, noise: bool, vignette: bool) -> list:
    out = []
    sen = scene.params.sensor
    rng = _rng(scene.params.seed, scene.params.index, 2, frame) if noise else None
    for v in range(2):
        mx, my = scene.raw_maps[v]
        raw = cv2.remap(rgb[v], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if vignette:
            raw *= scene.vignette[v]
        if noise:
            sigma = np.sqrt(sen["shot"] * np.clip(raw, 0, None) + sen["read"] ** 2)
            raw += sigma * rng.standard_normal(raw.shape, dtype=np.float32)
        out.append(_to_srgb8(raw))
    return out


def render_raw_pair(scene: Scene, frame: int, noise: bool = True, vignette: bool = True,
                    specular: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The raw (distorted, unrectified) left and right views of ``frame`` as written to the video,
    (H, W, 3) uint8 each."""
    rgb, _, _ = _render_canvas(scene, frame / scene.params.fps, specular)
    left, right = _raw_from_canvas(scene, rgb, frame, noise, vignette)
    return left, right


def _probe_depth(scene: Scene, step: int = 8, n_frames: int = 9) -> tuple[float, float]:
    """Min / max depth over the rectified W x H image, on every ``step``-th pixel of a few frames."""
    w, h = scene.size
    sx, sy = -scene.x0, -scene.y0
    rows = sy + np.unique(np.r_[np.arange(0, h, step), h - 1])  # the last row and column too
    cols = sx + np.unique(np.r_[np.arange(0, w, step), w - 1])
    dx, dy = scene.dx[np.ix_(rows, cols)], scene.dy[np.ix_(rows, cols)]
    zmin, zmax = np.inf, -np.inf
    p = scene.params
    for t in np.linspace(0, (p.frames - 1) / p.fps, n_frames):
        Rw, C = rig_pose(p, t)
        depth = _cast_tissue(scene, t, Rw, C, dx, dy)[0]
        if p.instrument is not None:
            depth = np.minimum(depth, _cast_instrument(p, t, scene.baseline, dx, dy)[0])
        zmin, zmax = min(zmin, float(depth.min())), max(zmax, float(depth.max()))
    return zmin, zmax


# --------------------------------------------------------------------------------------------------
# Writing recordings and sets
# --------------------------------------------------------------------------------------------------
def _save_npz(path: Path, arrays: dict) -> None:
    """``np.savez_compressed`` layout with fixed zip timestamps (byte-identical for identical arrays)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=False)
            zf.writestr(info, buf.getvalue(), compresslevel=3)


def _recording_key(cfg: SynthConfig, spec: RecordingSpec) -> str:
    return cache.hash_obj({"version": VERSION, "seed": cfg.seed, "frames": cfg.frames, "size": list(cfg.size),
                           "fps": cfg.fps, "spec": asdict(spec)})[:20]


def write_recording(cfg: SynthConfig, spec: RecordingSpec, folder: Path, on_frame=None, noise: bool = True,
                    vignette: bool = True) -> dict:
    """Render one recording into ``folder`` (which must exist and be empty): video(s), ``calib.yaml``,
    ``gt_disparity.npz`` and, last, ``scene.json``. ``on_frame(1)`` is called after every frame (progress).
    ``noise`` / ``vignette`` switch the sensor effects (tests). Returns the scene.json content."""
    params = draw_scene_params(cfg, spec)
    scene = build_scene(params)
    w, h = cfg.size
    calib.write_calibration_yaml(folder / "calib.yaml", scene.calib)
    writers = [VideoWriter(folder / v, cfg.fps, crf=18, threads=1) for v in spec.videos]
    gt = {k: np.zeros((cfg.frames, h, w), np.uint16 if k in ("left", "right") else bool)
          for k in ("left", "right", "occ_left", "occ_right")}
    zmin, zmax, dmin, dmax, occ_frac, ins_frac = np.inf, -np.inf, np.inf, -np.inf, 0.0, 0.0
    try:
        for i in range(cfg.frames):
            rgb, depth, front = _render_canvas(scene, i / cfg.fps)
            left, right = _raw_from_canvas(scene, rgb, i, noise=noise, vignette=vignette)
            if spec.layout == "side-by-side":
                writers[0].write(np.concatenate([left, right], 1))
            elif spec.layout == "top-bottom":
                writers[0].write(np.concatenate([left, right], 0))
            else:
                writers[0].write(left)
                writers[1].write(right)
            g = _gt(scene, depth)
            d = np.clip(np.round(g["disp"] * GT_SCALE), 1, 65535).astype(np.uint16)
            gt["left"][i], gt["right"][i] = d
            gt["occ_left"][i], gt["occ_right"][i] = g["occ"]
            zmin, zmax = min(zmin, float(g["depth"].min())), max(zmax, float(g["depth"].max()))
            dmin, dmax = min(dmin, float(g["disp"].min())), max(dmax, float(g["disp"].max()))
            occ_frac += float(g["occ"][0].mean()) / cfg.frames
            if front is not None:
                ins_frac += float(_crop(scene, front)[0].mean()) / cfg.frames
            if on_frame is not None:
                on_frame(1)
    finally:
        for wr in writers:
            wr.close()
    _save_npz(folder / "gt_disparity.npz", {**gt, "scale": np.array(GT_SCALE, np.int32)})
    info = {
        "key": _recording_key(cfg, spec), "version": VERSION, "id": spec.id, "split": spec.split,
        "layout": spec.layout, "files": spec.videos + ["calib.yaml", "gt_disparity.npz"],
        "frames": cfg.frames, "fps": cfg.fps, "view_size": list(cfg.size),
        "rectified": {"focal_px": scene.f, "baseline_mm": scene.baseline, "cx": scene.cx, "cy": scene.cy},
        "depth_range_mm": [zmin, zmax], "disparity_range_px": [dmin, dmax],
        "occluded_fraction_left": occ_frac, "instrument_fraction_left": ins_frac,
        "gt": {"file": "gt_disparity.npz", "scale": GT_SCALE, "invalid": 0,
               "convention": "left (x,y) seen in right at (x-d,y); right (x,y) seen in left at (x+d,y)"},
        "params": asdict(params),
    }
    (folder / "scene.json").write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
    return info


def _set_record(cfg: SynthConfig) -> dict:
    specs = recording_specs(cfg)
    return {"version": VERSION, "config": {**asdict(cfg), "size": list(cfg.size)},
            "recordings": {s.id: _recording_key(cfg, s) for s in specs},
            "manifest_sha256": hashlib.sha256(manifest_text(cfg).encode()).hexdigest()}


def _recording_done(folder: Path, key: str) -> bool:
    try:
        return json.loads((folder / "scene.json").read_text()).get("key") == key
    except (OSError, ValueError):
        return False


def is_complete(cfg: SynthConfig, out: Path) -> bool:
    """The set in ``out`` is complete and made with ``cfg`` (done marker written last, and every recording)."""
    out = Path(out)
    try:
        if json.loads((out / DONE_NAME).read_text()) != _set_record(cfg):
            return False
    except (OSError, ValueError):
        return False
    return (out / MANIFEST_NAME).is_file() and all(
        _recording_done(out / s.id, _recording_key(cfg, s)) for s in recording_specs(cfg))


def default_jobs() -> int:
    """Recordings rendered in parallel by default: one per CPU core, at most 8."""
    return max(1, min(8, os.cpu_count() or 1))


def generate(cfg: SynthConfig, out: str | Path, progress: bool = True, jobs: int = 1) -> tuple[Path, bool]:
    """Write the set into ``out``: ``out/<id>/...`` per recording, ``out/synthetic.toml`` (paths relative to
    it) and, last, ``out/synth.json``. Each recording is written into a temporary folder and renamed into
    place; recordings already finished with the same settings are kept (a killed run resumes). ``jobs``
    recordings are rendered in parallel processes (the files do not depend on it).
    Returns ``(manifest path, made)``; ``made`` is False when the set was already complete."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SiamdepthError("exists and is not a folder", out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SiamdepthError(f"cannot create the output folder ({e.strerror})", out) from None
    with cache.file_lock(out / ".synth.lock"):
        if is_complete(cfg, out):
            return out / MANIFEST_NAME, False
        (out / DONE_NAME).unlink(missing_ok=True)
        for stale in out.glob(".synth*.tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)
        todo = [s for s in recording_specs(cfg) if not _recording_done(out / s.id, _recording_key(cfg, s))]
        bar = tqdm(total=len(todo) * cfg.frames, desc=f"synth {len(todo)} recordings", unit="frame",
                   disable=not progress or not todo, smoothing=0.05)
        try:
            if jobs <= 1 or len(todo) <= 1:
                for spec in todo:
                    _write_into(cfg, spec, out, bar.update)
            else:
                _generate_parallel(cfg, todo, out, min(jobs, len(todo)), bar)
        finally:
            bar.close()
        _write_atomic(out / MANIFEST_NAME, manifest_text(cfg))
        _write_atomic(out / DONE_NAME, json.dumps(_set_record(cfg), indent=1, sort_keys=True) + "\n")
    return out / MANIFEST_NAME, True


def _write_into(cfg: SynthConfig, spec: RecordingSpec, out: Path, on_frame=None) -> None:
    """Render ``spec`` into a temporary folder beside ``out/<id>`` and rename it into place."""
    tmp = out / f".{spec.id}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        write_recording(cfg, spec, tmp, on_frame=on_frame)
        folder = out / spec.id
        if folder.exists():
            shutil.rmtree(folder)
        os.rename(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _worker(cfg: SynthConfig, spec: RecordingSpec, out: str, queue) -> str:
    cv2.setNumThreads(1)  # one process per core already
    _write_into(cfg, spec, Path(out), lambda n=1: queue.put(n))
    return spec.id


def _generate_parallel(cfg: SynthConfig, todo: list, out: Path, jobs: int, bar) -> None:
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager, ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
        q = manager.Queue()
        pending = {pool.submit(_worker, cfg, spec, str(out), q) for spec in todo}
        try:
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                for fut in done:
                    fut.result()  # re-raise a worker's error
                try:
                    while True:
                        bar.update(q.get_nowait())
                except queue_mod.Empty:
                    pass
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
