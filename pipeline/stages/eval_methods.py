"""The methods of Table 2: trained networks and classical matchers behind one ``predict`` interface.

``method.predict(left, right)`` takes (B, H, W, 3) uint8 rectified views and returns ``(D_l, D_r, valid_l,
valid_r)``: disparities (B, H, W) float32 in pixels, positive, filled (every pixel can be reconstructed), and the
masks of the pixels the method estimated itself before filling (a network with ``fill``: those that passed the
left-right check; None for a network's raw maps). Networks run through
``models.scoring.predict_disparity`` under the precision ``pipeline.precision.pick_precision`` resolves, their
maps post-processed as their ``models.scoring.PostprocessConfig`` says (refined on the pair, then left-right
checked and background filled like the matchers' by default); matchers are ``pipeline.baselines``. ``method.settings()`` is what eval.json records about it. ``GT`` (the
``GroundTruthMethod``) is the recordings' ground-truth disparity itself, a reference row: what the exact geometry
scores on the photometric measure.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from models import occlusion, scoring
from pipeline import baselines
from pipeline.checkpoint import LoadedModel, load_model
from pipeline.errors import SiamdepthError

DEFAULT_SIZE = (192, 96)
#: the loss preset a network's name leaves unsaid (the match network trains with ``plus``, the paper's with ``paper``)
DEFAULT_PRESET = {"match": "plus"}
DEFAULT_METHODS = ("ELAS", "SGBM", "BM", "nets", "GT")
#: the ``GT`` row's name and source (not a method's measurement: a reference)
GROUND_TRUTH, REFERENCE = "ground truth", "reference"


def network_name(config: dict) -> str:
    """``Basic`` / ``Siamese`` / ``Match`` plus a suffix per non-default setting: ``-<loss preset>`` (e.g.
    ``-plus``; ``DEFAULT_PRESET``), ``-w<width>``, ``-md<max_disp>``; an adapted checkpoint then
    ``+adapt <recording>``."""
    m = config.get("model", {}) or {}
    arch = m.get("arch", "siamese")
    name = {"basic": "Basic", "siamese": "Siamese", "match": "Match"}.get(arch, str(arch))
    preset = (config.get("loss") or {}).get("preset", DEFAULT_PRESET.get(arch, "paper"))
    if preset and preset != DEFAULT_PRESET.get(arch, "paper"):
        name += f"-{preset}"
    if float(m.get("width", 1.0)) != 1.0:
        name += f"-w{float(m['width']):g}"
    if float(m.get("max_disp", 0.3)) != 0.3:
        name += f"-md{float(m['max_disp']):g}"
    src = config.get("adapted_from")
    if isinstance(src, dict):  # an adapted checkpoint given as one: what it is adapted to
        name += f"+adapt {src.get('recording', '?')}"
    return name


def distinct_names(configs: list[dict]) -> list[str]:
    """``network_name`` of each config; configs that share a name but not a training seed get ``-seed<S>`` (two
    runs of one recipe), so that a table says which is which (``unique_names`` numbers what is left)."""
    names = [network_name(c) for c in configs]
    out = []
    for n, c in zip(names, configs, strict=True):
        same = [d for m, d in zip(names, configs, strict=True) if m == n]
        seeds = {d.get("seed") for d in same}
        out.append(f"{n}-seed{c['seed']}" if len(same) > 1 and len(seeds) == len(same) else n)
    return out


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


def to_tensor(images: np.ndarray, device: torch.device) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float32 in [0, 1] on ``device`` (infer's conversion)."""
    return torch.from_numpy(np.ascontiguousarray(images)).to(device).permute(0, 3, 1, 2).float().div_(255.0)


class NetMethod:
    """A trained StereoNet as a method: ``predict(left, right)`` on uint8 batches ``(B, H, W, 3)``, through
    ``models.scoring.predict_disparity`` under ``precision``, post-processed by ``post`` (module doc)."""

    def __init__(self, name: str, loaded: LoadedModel, device: torch.device, precision: str,
                 post: scoring.PostprocessConfig = scoring.POSTPROCESS):
        self.name, self.loaded, self.device, self.precision, self.post = name, loaded, device, precision, post

    @property
    def config(self) -> dict:
        return self.loaded.config

    @property
    def checkpoint(self) -> Path:
        return self.loaded.path

    def predict(self, left: np.ndarray, right: np.ndarray):
        """Both maps; with ``fill`` also the pixels that passed the left-right check (what density counts)."""
        lt, rt = to_tensor(left, self.device), to_tensor(right, self.device)
        d_l, d_r = scoring.predict_disparity(self.loaded.model, lt, rt, self.precision,
                                             dataclasses.replace(self.post, fill=False))
        if not self.post.fill:
            return d_l[:, 0].cpu().numpy(), d_r[:, 0].cpu().numpy(), None, None
        d_l, d_r, v_l, v_r = occlusion.check_and_fill(d_l, d_r)  # = scoring.postprocess(fill=True), with masks
        return (d_l[:, 0].cpu().numpy(), d_r[:, 0].cpu().numpy(), v_l[:, 0].cpu().numpy(),
                v_r[:, 0].cpu().numpy())

    def settings(self) -> dict:
        c = self.config
        return {"checkpoint": str(self.checkpoint), "sha256": self.loaded.sha256, "model": c.get("model"),
                "loss_preset": (c.get("loss") or {}).get("preset"), "size": c.get("size"),
                "epoch": self.loaded.epoch, "precision": self.precision, "fill_occlusions": self.post.fill,
                "refine": self.post.refine_settings()}


class MatcherMethod:
    """A classical matcher (``pipeline.baselines``) as a method, frame by frame."""

    def __init__(self, matcher: baselines.Matcher):
        self.matcher, self.name = matcher, matcher.name

    def predict(self, left: np.ndarray, right: np.ndarray):
        res = [self.matcher.compute(a, b) for a, b in zip(left, right, strict=True)]
        return (np.stack([r.disp_left for r in res]), np.stack([r.disp_right for r in res]),
                np.stack([r.valid_left for r in res]), np.stack([r.valid_right for r in res]))

    def settings(self) -> dict:
        return self.matcher.settings()


class AdaptedNetMethod:
    """A network adapted to each test recording by itself (``siamdepth adapt``): one ``NetMethod`` per recording
    id. ``held_from``: recording id -> first frame of the trailing block kept out of adaptation; then only those
    frames are measured (the ``(held-out block)`` row)."""

    def __init__(self, name: str, per_recording: dict[str, NetMethod], held_from: dict[str, int] | None = None):
        self.name, self.per_recording, self.held_from = name, per_recording, held_from
        self.current = next(iter(per_recording.values()))

    def for_recording(self, rec_id: str, indices: list[int]) -> list[int]:
        """Switch to ``rec_id``'s adapted network; the frames of ``indices`` this row measures."""
        self.current = self.per_recording[rec_id]
        if self.held_from is None:
            return indices
        return [i for i in indices if i >= self.held_from[rec_id]]

    def predict(self, left: np.ndarray, right: np.ndarray):
        return self.current.predict(left, right)

    def settings(self) -> dict:
        return {"adapted": {rid: m.settings() for rid, m in self.per_recording.items()},
                "adapted_from": self.current.config.get("adapted_from"), "held_from": self.held_from}


class GroundTruthMethod:
    """The test recordings' ground-truth disparity maps as a method (``GT``): every frame's D_l and D_r from the
    GT, its invalid pixels filled as a matcher's are (``baselines.fill_invalid``), so the row shows what exact
    geometry scores on the reconstruction SSIM (occluded pixels, view-dependent light, noise and compression keep
    it below 1). ``predict`` needs the frame numbers (``wants_frames``); ``for_recording`` says whose."""

    name, source, wants_frames = GROUND_TRUTH, REFERENCE, True

    def __init__(self, test_set: list):
        self.by_id = {r.id: r for r in test_set}
        missing = [r.id for r in test_set if r.gt_left is None or r.gt_right is None]
        if missing:
            raise SiamdepthError(f"no ground truth for {', '.join(missing)}")
        # depth ground truth (SCARED-style) gives the left view's map only: its right map is NaN throughout
        left_only = [r.id for r in test_set if len(r.gt_right) and not np.isfinite(r.gt_right[0]).any()]
        if left_only:
            raise SiamdepthError(f"no right-view ground truth for {', '.join(left_only)} (depth ground truth is "
                                 "of the left view only)")
        self.current = test_set[0] if test_set else None

    def for_recording(self, rec_id: str, indices: list[int]) -> list[int]:
        self.current = self.by_id[rec_id]
        return indices

    def predict(self, left: np.ndarray, right: np.ndarray, frames: list[int]):
        out = []
        for gt in (self.current.gt_left, self.current.gt_right):
            d = np.asarray(gt[frames], np.float32)  # (B, H, W), NaN where invalid
            valid = np.isfinite(d)
            out.append((np.stack([baselines.fill_invalid(np.nan_to_num(x, nan=0.0), v)
                                  for x, v in zip(d, valid, strict=True)]), valid))
        (d_l, v_l), (d_r, v_r) = out
        return d_l, d_r, v_l, v_r

    def settings(self) -> dict:
        return {"reference": "the recordings' ground-truth disparity, invalid pixels filled as a matcher's"}


def load_networks(checkpoints: list[Path], device: torch.device, precision: str = "fp32",
                  post: scoring.PostprocessConfig = scoring.POSTPROCESS) -> list[NetMethod]:
    """Each checkpoint through ``checkpoint.load_model``, named by ``network_name`` (made unique)."""
    loaded = [load_model(p, device) for p in checkpoints]
    names = unique_names(distinct_names([lm.config for lm in loaded]))
    return [NetMethod(n, lm, device, precision, post) for n, lm in zip(names, loaded, strict=True)]


def resolve_size(nets: list[NetMethod], size: tuple[int, int] | None) -> tuple[int, int]:
    """The evaluation size: ``size`` when given (its sides multiples of every network's divisor, as
    ``StereoNetConfig.divisor``), else the checkpoints' training size (all must agree), else 192x96."""
    if size is not None:
        for n in nets:
            why = n.loaded.size_problem(*size)
            if why:
                raise SiamdepthError(f"--size {size[0]}x{size[1]}: the {n.loaded.arch} network cannot take it: "
                                     f"{why}", n.checkpoint)
        return tuple(size)
    sizes = {}
    for n in nets:
        s = n.config.get("size")
        if s is None:
            raise SiamdepthError("checkpoint config has no training 'size'", n.checkpoint)
        sizes[tuple(int(v) for v in s)] = n.checkpoint
    if len(sizes) > 1:
        desc = ", ".join(f"{w}x{h} ({p})" for (w, h), p in sizes.items())
        raise SiamdepthError(f"checkpoints were trained at different sizes: {desc}; pass --size WxH to evaluate "
                             "them at one size, or evaluate them separately")
    if sizes:
        (ck,) = sizes
        return ck
    return DEFAULT_SIZE


def parse_methods(text: str | None) -> list[str]:
    """``"ELAS,SGBM,BM,nets,GT"`` (case-insensitive) -> canonical names, in the given order."""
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


__all__ = ["DEFAULT_METHODS", "DEFAULT_SIZE", "NetMethod", "MatcherMethod", "GroundTruthMethod", "load_networks", "network_name", "distinct_names",
           "unique_names", "resolve_size", "parse_methods", "to_tensor"]
