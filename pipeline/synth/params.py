"""What a synthetic set is and everything random about one of its recordings.

``SynthConfig`` (a set), ``recording_specs`` (its recordings: id, layout, split, instrument), the set's
manifest text, and ``SceneParams`` with the raw draw ``_draw_once`` (camera, rig path, surface, texture,
light, sensor, instrument), all as plain JSON-able values derived from ``(seed, recording index)``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.io import manifest

VERSION = 5  # of the rendered recordings: bumped when the same settings would give other files
#  (5: the videos carry no muxer version string; every frame as in version 4)
GT_SCALE = 64  # stored disparity = round(px * 64): steps of 1/64 px (see docs/synthetic.md)
FPS = 25.0
DEFAULT_OUT = Path("data/synthetic")
DEPTH_RANGE_MM = (15.0, 200.0)  # every rectified pixel of every frame lies in this range
TISSUE_DEPTH_MM = (40.0, 200.0)  # the tissue and the far instrument lie in this range; a near-lens one nearer
SPLITS = ("train", "val", "test")
LEVELS = ("off", "moderate", "strong")  # in-vivo phenomena of a recording (see phenomena.py)
_LAYOUT_CYCLE = ("side-by-side", "top-bottom", "separate")


@dataclass(frozen=True)
class SynthConfig:
    """A synthetic set: ``recordings`` in all, ``frames`` per recording at ``fps``, ``size = (width, height)`` of
    one view, ``seed``.

    Splits: ``splits`` (one of ``SPLITS`` per recording) when given (``val`` is then unused); otherwise the
    last ``val`` recordings are validation recordings (model selection on unseen scenes) and the one before
    them is the held-out test recording (when there are 2 or more). Phenomena: ``levels`` (one of ``LEVELS`` per recording) when given;
    otherwise test recordings are ``off`` (clean) and the others ``moderate``. ``train_frames``: frames of each
    training recording when given (more, shorter training scenes for the same rendering time), else
    ``frames`` like the others (``frames_of``)."""

    recordings: int = 9
    frames: int = 300
    size: tuple[int, int] = (384, 192)
    seed: int = 0
    fps: float = FPS
    val: int = 0
    splits: tuple[str, ...] | None = None
    levels: tuple[str, ...] | None = None
    train_frames: int | None = None

    def __post_init__(self):
        w, h = self.size
        if self.recordings < 1 or self.frames < 1:
            raise ValueError(f"recordings and frames must be >= 1, got {self.recordings}, {self.frames}")
        if self.train_frames is not None and self.train_frames < 1:
            raise ValueError(f"train_frames must be >= 1, got {self.train_frames}")
        if self.val < 0 or (self.val and self.recordings < self.val + 2):
            raise ValueError(f"{self.val} validation recordings need at least {self.val + 2} recordings "
                             f"(one train, one test), got {self.recordings}")
        if w < 32 or h < 16 or w % 2 or h % 2:
            raise ValueError(f"size must be even and at least 32x16, got {w}x{h}")
        for name, values, allowed in (("splits", self.splits, SPLITS), ("levels", self.levels, LEVELS)):
            if values is None:
                continue
            if len(values) != self.recordings or not set(values) <= set(allowed):
                raise ValueError(f"{name} must give one of {', '.join(allowed)} for each of the "
                                 f"{self.recordings} recordings, got {values}")


# synth00-07 and synth13-28 train (moderate phenomena, 100 frames each: 24 scenes for 2,400 frames, which the
# match network learns more from than 8 x 300, docs/experiments.md), synth08 the clean test recording, synth09,
# 11, 12 validation (moderate), synth10 the hard test recording (phenomena at strength); test and validation
# recordings 300 frames. Its ``val`` (unused beside ``splits``) is what sets of other sizes take by default
# (``siamdepth synth --recordings N``).
DEFAULT = SynthConfig(recordings=29, val=1, train_frames=100,
                      splits=("train",) * 8 + ("test", "val", "test", "val", "val") + ("train",) * 16,
                      levels=("moderate",) * 8 + ("off", "moderate", "strong", "moderate", "moderate")
                      + ("moderate",) * 16)


@dataclass(frozen=True)
class RecordingSpec:
    id: str
    index: int
    layout: str
    split: str
    instrument: bool
    phenomena: str = "off"  # one of LEVELS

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


def frames_of(cfg: SynthConfig, spec: RecordingSpec) -> int:
    """Frames of recording ``spec``: ``cfg.train_frames`` for a training recording when set, else ``cfg.frames``."""
    return cfg.train_frames if cfg.train_frames is not None and spec.split == "train" else cfg.frames


def _default_splits(cfg: SynthConfig) -> list[str]:
    test_at = cfg.recordings - 1 - cfg.val if cfg.recordings >= 2 else None
    return ["test" if i == test_at else "val" if test_at is not None and i > test_at else "train"
            for i in range(cfg.recordings)]


def recording_specs(cfg: SynthConfig) -> list[RecordingSpec]:
    """Ids ``synth00``...; splits and phenomena levels as ``SynthConfig`` says; layouts cycle side-by-side /
    top-bottom / separate, test recordings are side-by-side; test, validation and every 4th recording have an
    instrument."""
    splits = list(cfg.splits) if cfg.splits is not None else _default_splits(cfg)
    levels = list(cfg.levels) if cfg.levels is not None else ["off" if s == "test" else "moderate" for s in splits]
    return [RecordingSpec(f"synth{i:02d}", i, "side-by-side" if split == "test" else _LAYOUT_CYCLE[i % 3], split,
                          split != "train" or i % 4 == 3, level)
            for i, (split, level) in enumerate(zip(splits, levels, strict=True))]


def _split_counts(cfg: SynthConfig) -> str:
    specs = recording_specs(cfg)
    n = {k: sum(sp.split == k for sp in specs) for k in ("train", "test", "val")}
    lv = {k: [sp.id for sp in specs if sp.phenomena == k] for k in LEVELS}
    phen = "; phenomena " + ", ".join(f"{k}: {_id_list(v)}" for k, v in lv.items() if v)
    return f" ({', '.join(f'{v} {k}' for k, v in n.items() if v)}{phen})"


def _id_list(ids: list[str]) -> str:
    return ids[0] if len(ids) == 1 else f"{len(ids)} recordings" if len(ids) > 3 else " ".join(ids)


def _frames_text(cfg: SynthConfig) -> str:
    if cfg.train_frames is None or cfg.train_frames == cfg.frames:
        return f"{cfg.frames} frames"
    return f"{cfg.frames} frames ({cfg.train_frames} per training recording)"


def _manifest_header(cfg: SynthConfig) -> str:
    w, h = cfg.size
    return (f"Synthetic stereo surgical recordings written by `siamdepth synth` (pipeline/synth, version "
            f"{VERSION}):\n{cfg.recordings} recordings{_split_counts(cfg)}\nx {_frames_text(cfg)} at {cfg.fps:g} fps, "
            f"{w}x{h} per view, "
            f"seed {cfg.seed}. Videos are raw (distorted,\nunrectified); ground truth is rectified disparity x "
            f"{GT_SCALE} (uint16, 0 = invalid) with occlusion masks.\nPhenomena (smoke, blur, low texture, "
            f"near-lens instruments, flare, compression): docs/synthetic.md.")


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
    phenomena: dict | None = None  # in-vivo phenomena and their strengths (phenomena.draw_phenomena); None = off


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
    return SceneParams(cfg.seed, spec.index, tuple(cfg.size), float(cfg.fps), frames_of(cfg, spec),
                       _draw_camera(rng, cfg.size), path, surface, texture, light, sensor, instrument)
