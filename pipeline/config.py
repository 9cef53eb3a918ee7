"""Training configuration: frozen dataclasses, loaded from JSON presets in ``pipeline/configs/``.

A preset file holds a whole training configuration (model, loss, optimiser, schedule, augmentation,
evaluation)::

    {"model": {"arch": "siamese", "width": 1.0, "max_disp": 0.3},
     "loss": {"preset": "paper"},
     "optim": {"lr": 1e-4, "lr_step": 5, "lr_gamma": 0.5},
     "epochs": 40, "batch_size": 16, "size": [192, 96], ...}

Missing fields take the defaults below. ``load_config(name_or_path, **overrides)`` applies overrides on
top (the CLI flags): ``arch``, ``width``, ``max_disp`` go to ``model``; ``preset`` re-resolves the loss
weights from that loss preset; ``lr`` goes to ``optim``; any other top-level field by name, and any
nested field as ``"section.field"`` (e.g. ``"augment.flip"``). ``None`` overrides are ignored.

Loss weights are stored resolved (the preset's values plus any explicit fields of the file's ``loss``
section), so ``config.json`` of a run says exactly what was optimised.

Presets
-------
``paper-siamese`` / ``paper-basic``: the paper's schedule for a GPU (Adam 1e-4 halved every 5 epochs,
40 epochs, batch 16 / 25, width 1.0, 192x96, paper loss).

``cpu-default`` (``make train``; ``cpu-default-basic`` is the same with ``arch: basic``): siamese, width
0.125, paper loss, batch 8, Adam 1e-3 halved every 5 epochs, 8 epochs of 100 steps (6,400 pairs, 1.6
passes over the default 4,000-pair dataset). Chosen on the val shard of the default synthetic dataset
(the test recording was logged but not used to choose), in sessions 1-3 while that shard was frames held out
of the training recordings (since session 3 it is the validation recording synth09):
- lr: session 1 chose 3e-3 because at <= 1e-3 the disparity stayed at its initial ~2.7 px for hundreds of
  steps -- measured with l_c in pixels inside the loss, which also drove the net to a constant map. With
  l_c / W (``lc_units="width"``, the default since session 2), on the version-2 default set: Siamese best
  val SSIM 0.894 at 3e-3 vs 0.934 at 1e-3; Basic 0.912 vs 0.941 (8 epochs each; lower training loss too).
  Also tried there (Siamese, lr 3e-3): alpha_c = 0.1 -> best val 0.885, alpha_c = 0 -> 0.887 (and a
  lower held-out SSIM, 0.80-0.82), so the paper's alpha_c = 1 is kept.
- width: 0.25 made the same val progress per step as 0.125 at ~2.5x the time per pair (session 1, fp32).
  Session 3, bf16 autocast (``precision`` "auto" on this AMX CPU): 0.125 bf16 3.6 min, best val 0.942
  (held-out 0.898 at that epoch) against session 2's fp32 run 4.2 min, 0.917 (0.886); 0.25 bf16 4.5 min,
  best val 0.938 but held-out 0.858 (falling after epoch 5: it fits the training scenes, not new ones).
  So 0.125 is kept, and bf16 is what "auto" picks on such CPUs.
- loss: the ``plus`` preset (lr 3e-3, version-2 set) reached val 0.848 after 6 epochs against ``paper``'s
  0.882, at ~40% more time per step, so the paper loss is kept.
- length: val SSIM plateaus after ~400 steps; 800 leave margin for a slower start.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.errors import SiamdepthError
from pipeline.precision import PRECISIONS

CONFIG_DIR = Path(__file__).parent / "configs"
ARCHS = ("siamese", "basic")
LOSS_PRESETS = ("paper", "plus")


@dataclass(frozen=True)
class ModelConfig:
    """Fields of ``models.stereo.StereoNetConfig``: architecture, channel width multiplier, and the
    maximum disparity as a fraction of the image width."""

    arch: str = "siamese"
    width: float = 1.0
    max_disp: float = 0.3

    def stereo_config(self):
        from models.stereo import StereoNetConfig

        return StereoNetConfig(arch=self.arch, width=self.width, max_disp=self.max_disp)


@dataclass(frozen=True)
class LossSection:
    """Loss preset name plus the resolved fields of ``models.losses.LossConfig``."""

    preset: str = "paper"
    alpha_l: float = 0.5
    alpha_r: float = 0.5
    alpha_c: float = 1.0
    ssim_alpha: float = 0.0
    smooth_weight: float = 0.0
    scales: int = 1
    lr_symmetric: bool = False
    lc_units: str = "width"

    @classmethod
    def resolve(cls, preset: str, **explicit: Any) -> LossSection:
        """The preset's weights (``LossConfig.paper()`` / ``.plus()``) with ``explicit`` fields on top."""
        from models.losses import LossConfig

        if preset not in LOSS_PRESETS:
            raise SiamdepthError(f"unknown loss preset '{preset}' (choose from {', '.join(LOSS_PRESETS)})")
        base = dataclasses.asdict(getattr(LossConfig, preset)())
        unknown = set(explicit) - set(base)
        if unknown:
            raise SiamdepthError(f"unknown loss field(s) {sorted(unknown)} (known: {sorted(base)})")
        base.update(explicit)
        names = {f.name for f in dataclasses.fields(cls)}
        try:
            getattr(LossConfig, preset)(**explicit)
        except (TypeError, ValueError) as e:
            raise SiamdepthError(f"bad loss settings: {e}") from None
        return cls(preset=preset, **{k: v for k, v in base.items() if k in names})

    def loss_config(self):
        """The ``models.losses.LossConfig``: the preset's, with every field stored here on top."""
        from models.losses import LossConfig

        d = dataclasses.asdict(self)
        return dataclasses.replace(getattr(LossConfig, d.pop("preset"))(), **d)


@dataclass(frozen=True)
class OptimConfig:
    """Adam with a step schedule: lr is multiplied by ``lr_gamma`` every ``lr_step`` epochs
    (``torch.optim.lr_scheduler.StepLR``). The paper: 1e-4, halved every 5 epochs."""

    lr: float = 1e-4
    lr_step: int = 5
    lr_gamma: float = 0.5
    weight_decay: float = 0.0


@dataclass(frozen=True)
class AugmentConfig:
    """Monodepth-style augmentation (Godard et al. 2017), each applied per pair with probability p.

    ``colour``: the SAME random gamma (``gamma`` range), brightness factor (``brightness``) and
    per-channel colour factors (``colour_range``) are applied to both views of a pair, then clipped to
    [0, 1]. ``flip``: both views mirrored horizontally AND swapped (the mirrored right view becomes the
    new left), which is again a valid rectified pair with positive disparities.
    """

    flip: bool = True
    colour: bool = True
    p_flip: float = 0.5
    p_colour: float = 0.5
    gamma: tuple[float, float] = (0.8, 1.2)
    brightness: tuple[float, float] = (0.5, 2.0)
    colour_range: tuple[float, float] = (0.8, 1.2)


@dataclass(frozen=True)
class EvalConfig:
    """Per-epoch evaluation: mean SSIM of reconstructions (I_l vs I_l*, I_r vs I_r*).

    ``val``: the dataset's val shard (pairs of the validation recordings, or of the training recordings held
    out of the train shards when the manifest has none; used for model selection, ``best.pt``), at most
    ``val_max_pairs`` of them, evenly spaced over the shard. ``test``: a fixed slice of the
    held-out test recording(s): frames 0, stride, 2*stride, ... up to ``test_max_frames`` (reported
    only, never used to choose anything).
    """

    val_max_pairs: int | None = 256
    test_max_frames: int | None = 64
    test_stride: int = 8
    batch_size: int = 32


@dataclass(frozen=True)
class TrainConfig:
    """A whole training run. ``batch_size`` is the GLOBAL batch: under torchrun each of the N ranks
    gets ``batch_size // N`` pairs per step (it must divide). ``steps_per_epoch`` caps the number of
    optimiser steps per epoch (None: one pass over the train shards)."""

    name: str = "custom"
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossSection = field(default_factory=LossSection)
    optim: OptimConfig = field(default_factory=OptimConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    epochs: int = 40
    batch_size: int = 16
    size: tuple[int, int] = (192, 96)
    steps_per_epoch: int | None = None
    seed: int = 0
    num_workers: int = 0
    # Under DDP, BatchNorm statistics are computed over the global batch (SyncBatchNorm), so that N ranks
    # compute what one process with the same global batch computes.
    sync_bn: bool = True
    # "auto": bf16 autocast for the network where the device has bf16 (CUDA; CPUs with AVX512-BF16/AMX), else
    # float32 ("bf16" / "fp32" force it; see pipeline/precision.py). Losses are always float32.
    precision: str = "auto"

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return json.loads(json.dumps(d))  # tuples -> lists: the exact form stored in config.json

    def key_params(self) -> dict:
        """The fields that change the result (the cache key): everything but ``num_workers`` and the
        descriptive ``name``."""
        d = self.to_dict()
        d.pop("num_workers")
        d.pop("name")
        return d

    def validate(self) -> TrainConfig:
        if self.model.arch not in ARCHS:
            raise SiamdepthError(f"unknown arch '{self.model.arch}' (choose from {', '.join(ARCHS)})")
        if self.model.width <= 0:
            raise SiamdepthError(f"width must be positive, got {self.model.width}")
        checks = [
            (self.epochs >= 1, f"epochs must be >= 1, got {self.epochs}"),
            (self.batch_size >= 2, f"batch_size must be >= 2 (batch norm), got {self.batch_size}"),
            (self.optim.lr > 0, f"lr must be positive, got {self.optim.lr}"),
            (self.precision in PRECISIONS, f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}"),
            (self.optim.lr_step >= 1, f"lr_step must be >= 1, got {self.optim.lr_step}"),
            (self.steps_per_epoch is None or self.steps_per_epoch >= 1,
             f"steps_per_epoch must be >= 1, got {self.steps_per_epoch}"),
            (len(self.size) == 2 and self.size[0] % 32 == 0 and self.size[1] % 32 == 0,
             f"size must be WxH with sides divisible by 32, got {self.size}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise SiamdepthError(msg)
        return self


_SECTIONS = {"model": ModelConfig, "optim": OptimConfig, "augment": AugmentConfig, "eval": EvalConfig}
_SHORTCUTS = {"arch": ("model", "arch"), "width": ("model", "width"), "max_disp": ("model", "max_disp"),
              "lr": ("optim", "lr")}


def _build(cls, data: dict, where: str):
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise SiamdepthError(f"unknown field(s) {sorted(unknown)} in '{where}' (known: {sorted(names)})")
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    return cls(**kw)


def config_from_dict(data: dict, name: str = "custom") -> TrainConfig:
    """Build a ``TrainConfig`` from the JSON form (the form ``TrainConfig.to_dict()`` writes)."""
    data = dict(data)
    data.setdefault("name", name)
    kw: dict[str, Any] = {}
    for sec, cls in _SECTIONS.items():
        if sec in data:
            kw[sec] = _build(cls, data.pop(sec) or {}, sec)
    loss = dict(data.pop("loss", None) or {})
    kw["loss"] = LossSection.resolve(loss.pop("preset", "paper"), **loss)
    top = {f.name for f in dataclasses.fields(TrainConfig)} - set(_SECTIONS) - {"loss"}
    unknown = set(data) - top
    if unknown:
        raise SiamdepthError(f"unknown config field(s) {sorted(unknown)} (known: {sorted(top)})")
    for k, v in data.items():
        kw[k] = tuple(v) if isinstance(v, list) else v
    return TrainConfig(**kw).validate()


def preset_names() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json"))


def _read(name_or_path: str | Path) -> tuple[dict, str, Path]:
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = CONFIG_DIR / f"{name_or_path}.json"
        if not p.is_file():
            raise SiamdepthError(f"no such training config (presets: {', '.join(preset_names())})",
                                 name_or_path)
    if not p.is_file():
        raise SiamdepthError("no such config file", p)
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SiamdepthError(f"not valid JSON ({e})", p) from None
    if not isinstance(data, dict):
        raise SiamdepthError("a training config must be a JSON object", p)
    return data, p.stem, p


def load_config(name_or_path: str | Path = "cpu-default", **overrides: Any) -> TrainConfig:
    """Read a preset (``pipeline/configs/<name>.json``) or a JSON file, then apply ``overrides``."""
    data, stem, path = _read(name_or_path)
    data = json.loads(json.dumps(data))  # deep copy
    for key, value in overrides.items():
        if value is None:
            continue
        if key == "preset":
            loss = data.setdefault("loss", {}) or {}
            loss["preset"] = value
            data["loss"] = loss
            continue
        sec, _, sub = key.partition(".")
        if key in _SHORTCUTS:
            sec, sub = _SHORTCUTS[key]
        if sub:
            section = data.get(sec) or {}
            section[sub] = list(value) if isinstance(value, tuple) else value
            data[sec] = section
        else:
            data[key] = list(value) if isinstance(value, tuple) else value
    try:
        return config_from_dict(data, name=stem)
    except SiamdepthError as e:
        if e.path is None:
            raise SiamdepthError(str(e), path) from None
        raise
    except TypeError as e:
        raise SiamdepthError(f"bad config ({e})", path) from None
