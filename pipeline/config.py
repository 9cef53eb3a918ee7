"""Training configuration: frozen dataclasses, read from JSON files (the presets are ``pipeline/configs/*.json``).

``TrainConfig`` holds the network's own config (``models.stereo.StereoNetConfig``, field ``model``) and the
loss's (``models.losses.LossConfig``, field ``loss``) as they are (nanoGPT's ``model_args``), plus optimiser,
schedule, augmentation and evaluation settings. A run's ``config.json`` (``TrainConfig.to_dict()``) holds every
field, and its checkpoints carry the same dict, so the network is rebuilt from a checkpoint alone.

Config files
------------
A JSON object; sections are objects, every field is optional::

    {"base": "cpu-default",
     "model": {"arch": "siamese", "width": 0.125, "max_disp": 0.3},
     "loss": {"preset": "paper"},
     "optim": {"lr": 1e-3, "lr_step": 5, "lr_gamma": 0.5},
     "epochs": 8, "batch_size": 8, "steps_per_epoch": 100, "size": [192, 96]}

- Missing fields come from the preset named by ``"base"`` (a name in ``pipeline/configs/``), else from
  ``cpu-default``: ``{"epochs": 1, "steps_per_epoch": 20}`` is ``cpu-default`` trained for 20 steps.
  A section given in part keeps the base's other fields of that section. ``cpu-default.json`` itself names no
  base; it is read on top of the dataclass defaults below (the paper's values).
- ``"loss": {"preset": "paper" | "plus", ...}``: the loss is ``LossConfig.paper()`` / ``.plus()`` with the
  section's other fields on top (a file that names a loss preset does not inherit its base's loss fields).
  A run's ``config.json`` stores the resolved loss fields, without the preset name.
- ``"name"`` defaults to the file's stem (it is not inherited from the base).

``load_config(name_or_path, **overrides)`` reads a preset or a file, then applies ``overrides`` (the CLI flags)
as one more layer: ``arch``, ``width``, ``max_disp`` go to ``model``; ``preset`` to ``loss`` (re-resolving it
from that preset); ``lr`` to ``optim``; any other top-level field by name, and a nested field as
``"section.field"`` (e.g. ``"augment.flip"``). ``None`` overrides are ignored. ``siamdepth train --set KEY=VALUE``
(repeatable; ``parse_sets``: the value as JSON, else a string) is the same with any key, applied before the flags.

Presets
-------
``paper-siamese`` / ``paper-basic``: the paper's schedule for a GPU: Adam 1e-4 halved every 5 epochs, 40 epochs,
batch 16 / 25, width 1.0, 192x96, the paper's loss.

``cpu-default`` (``make train``; ``cpu-default-basic`` is the same with ``arch: basic``): a CPU run of a few
minutes, chosen on the val shard of the default synthetic dataset (figures in ``docs/experiments.md``):

- width 0.125: the same val SSIM per step as 0.25 at about 2.5x less time per pair, and better on new scenes;
- Adam lr 1e-3, halved every 5 epochs: the best val SSIM of 1e-3 and 3e-3, for Siamese and Basic;
- loss ``paper``: ``plus`` costs ~40 % more per step and reached a lower val SSIM;
- 8 epochs of 100 steps at batch 8 (6,400 pairs): val SSIM plateaus after ~400 steps, 800 leave margin.
"""
from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from models.losses import LossConfig
from models.stereo import StereoNetConfig
from pipeline.errors import SiamdepthError
from pipeline.precision import PRECISIONS
from pipeline.proxy import PROXIES

CONFIG_DIR = Path(__file__).parent / "configs"
#: the preset a config file without ``"base"`` is read on top of.
DEFAULT_BASE = "cpu-default"
LOSS_PRESETS = ("paper", "plus")


def resolve_loss(section: dict) -> LossConfig:
    """A config file's ``loss`` section -> ``LossConfig``: ``preset`` (default "paper") picks
    ``LossConfig.paper()`` / ``.plus()``, the section's other fields go on top."""
    fields = dict(section)
    preset = fields.pop("preset", "paper")
    if preset not in LOSS_PRESETS:
        raise SiamdepthError(f"unknown loss preset '{preset}' (choose from {', '.join(LOSS_PRESETS)})")
    known = {f.name for f in dataclasses.fields(LossConfig)}
    unknown = set(fields) - known
    if unknown:
        raise SiamdepthError(f"unknown loss field(s) {sorted(unknown)} (known: {sorted(known)})")
    try:
        return getattr(LossConfig, preset)(**fields)
    except (TypeError, ValueError) as e:
        raise SiamdepthError(f"bad loss settings: {e}") from None


@dataclass(frozen=True)
class OptimConfig:
    """Adam with a step schedule: lr is multiplied by ``lr_gamma`` every ``lr_step`` epochs
    (``torch.optim.lr_scheduler.StepLR``). The paper: 1e-4, halved every 5 epochs."""

    lr: float = 1e-4
    lr_step: int = 5
    lr_gamma: float = 0.5
    weight_decay: float = 0.0
    # the gradient's global norm clipped to this before each step (None: not clipped)
    clip_grad_norm: float | None = None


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
    # ``views`` (probability ``p_views``): what a real rig does to one camera and not the other, applied to the
    # NETWORK'S INPUT only (the losses still compare the pair as it was, pipeline.augment.jitter_views): each view
    # its own gain, gamma and colour balance, a radial vignette of up to ``vignette`` darkening at the corners,
    # Gaussian noise of sigma up to ``noise`` and a Gaussian blur of sigma up to ``blur`` px.
    # ``shift`` (probability ``p_shift``): the right view moved left by a random whole number of pixels, up to
    # ``shift_range`` of the width (its last columns repeat the border): every disparity of the pair grows by it,
    # so the network cannot answer from the training scenes' usual disparities and has to match (both the
    # network's input and the losses see the shifted pair).
    shift: bool = False
    p_shift: float = 0.5
    shift_range: float = 0.08
    views: bool = False
    p_views: float = 0.5
    view_gain: tuple[float, float] = (0.75, 1.33)
    view_gamma: tuple[float, float] = (0.8, 1.25)
    view_colour: tuple[float, float] = (0.9, 1.1)
    vignette: float = 0.3
    noise: float = 0.02
    blur: float = 0.8
    # ``zoom`` (probability ``p_zoom``): both views cropped to a random window 1/s of their size and resized back
    # (bilinear), s uniform in ``zoom_range``: every disparity grows by s and the texture grows coarser, as a
    # closer camera sees the scene (both the network's input and the losses see the zoomed pair).
    zoom: bool = False
    p_zoom: float = 0.5
    zoom_range: tuple[float, float] = (1.0, 2.0)


@dataclass(frozen=True)
class EvalConfig:
    """Per-epoch evaluation: mean SSIM of reconstructions (I_l vs I_l*, I_r vs I_r*).

    ``val``: the dataset's val shard (pairs of the validation recordings, or of the training recordings held
    out of the train shards when the manifest has none; used for model selection, ``best.pt``), at most
    ``val_max_pairs`` of them, evenly spaced over the shard. ``test``: a fixed slice of the
    held-out test recording(s): frames 0, stride, 2*stride, ... up to ``test_max_frames`` (reported
    only, never used to choose anything). ``select_window``: ``best.pt`` is the epoch with the best mean val
    SSIM over it and the ``select_window - 1`` epochs before it (a smoothed curve: one validation scene's
    epoch-to-epoch noise does not pick an early epoch; 1 = the raw per-epoch value).
    """

    val_max_pairs: int | None = 256
    test_max_frames: int | None = 64
    test_stride: int = 8
    batch_size: int = 32
    select_window: int = 3


@dataclass(frozen=True)
class TrainConfig:
    """A whole training run. ``batch_size`` is the GLOBAL batch: under torchrun each of the N ranks
    gets ``batch_size // N`` pairs per step (it must divide). ``steps_per_epoch`` caps the number of
    optimiser steps per epoch (None: one pass over the train shards)."""

    name: str = "custom"
    model: StereoNetConfig = field(default_factory=StereoNetConfig)
    loss: LossConfig = field(default_factory=LossConfig)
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
    # proxy labels ("none" or a classical matcher of ``pipeline.proxy.PROXIES``): its confident disparities of
    # the train pairs, computed once per run, as an extra L1 term of weight ``proxy_weight`` (Tonioni et al. 2017)
    proxy: str = "none"
    proxy_weight: float = 1.0

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return json.loads(json.dumps(d))  # tuples -> lists: the exact form stored in config.json

    def key_params(self) -> dict:
        """The fields that change the result (the cache key): everything but ``num_workers`` and the
        descriptive ``name``; a loss switch added later is left out while off (the runs made before it keep
        their keys)."""
        d = self.to_dict()
        d.pop("num_workers")
        d.pop("name")
        for switch in ("occlusion_mask", "census"):  # added later: out of the key while off
            if not d["loss"].get(switch):
                d["loss"].pop(switch, None)
        if not self.augment.zoom:  # added later: out of the key while off
            for f in ("zoom", "p_zoom", "zoom_range"):
                d["augment"].pop(f)
        if not self.uses_proxy():
            d.pop("proxy"), d.pop("proxy_weight")
        return d

    def uses_proxy(self) -> bool:
        return self.proxy != "none" and self.proxy_weight > 0

    def validate(self) -> TrainConfig:
        checks = [
            (self.epochs >= 1, f"epochs must be >= 1, got {self.epochs}"),
            (self.batch_size >= 2, f"batch_size must be >= 2 (batch norm), got {self.batch_size}"),
            (self.optim.lr > 0, f"lr must be positive, got {self.optim.lr}"),
            (self.precision in PRECISIONS, f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}"),
            (self.proxy in PROXIES, f"proxy must be one of {', '.join(PROXIES)}, got {self.proxy!r}"),
            (not (self.augment.zoom and self.uses_proxy()), "augment.zoom cannot be combined with proxy labels"),
            (len(self.augment.zoom_range) == 2 and 1.0 <= self.augment.zoom_range[0] <= self.augment.zoom_range[1],
             f"augment.zoom_range must be (lo, hi) with 1 <= lo <= hi, got {self.augment.zoom_range}"),
            (isinstance(self.proxy_weight, (int, float)) and math.isfinite(self.proxy_weight)
             and self.proxy_weight >= 0, f"proxy_weight must be finite and >= 0, got {self.proxy_weight}"),
            (self.optim.lr_step >= 1, f"lr_step must be >= 1, got {self.optim.lr_step}"),
            (self.eval.select_window >= 1, f"eval.select_window must be >= 1, got {self.eval.select_window}"),
            (self.steps_per_epoch is None or self.steps_per_epoch >= 1,
             f"steps_per_epoch must be >= 1, got {self.steps_per_epoch}"),
            (len(self.size) == 2 and self.size[0] % self.model.divisor == 0
             and self.size[1] % self.model.divisor == 0,
             f"size must be WxH with sides divisible by {self.model.divisor} ({self.model.arch}), got {self.size}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise SiamdepthError(msg)
        return self


_SECTIONS = {"model": StereoNetConfig, "optim": OptimConfig, "augment": AugmentConfig, "eval": EvalConfig}
_SHORTCUTS = {"arch": ("model", "arch"), "width": ("model", "width"), "max_disp": ("model", "max_disp"),
              "lr": ("optim", "lr"), "preset": ("loss", "preset")}


def _build(cls, data: dict, where: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise SiamdepthError(f"unknown field(s) {sorted(unknown)} in '{where}' (known: {sorted(names)})")
    try:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
    except (TypeError, ValueError) as e:
        raise SiamdepthError(f"bad '{where}' settings: {e}") from None


def config_from_dict(data: dict, name: str = "custom") -> TrainConfig:
    """Build a ``TrainConfig`` from a complete JSON form (what ``TrainConfig.to_dict()`` writes; missing
    fields take the dataclass defaults, the loss section is resolved by ``resolve_loss``)."""
    data = dict(data)
    data.setdefault("name", name)
    kw: dict[str, Any] = {sec: _build(cls, data.pop(sec) or {}, sec) for sec, cls in _SECTIONS.items()
                          if sec in data}
    kw["loss"] = resolve_loss(data.pop("loss", None) or {})
    top = {f.name for f in dataclasses.fields(TrainConfig)} - set(_SECTIONS) - {"loss"}
    unknown = set(data) - top
    if unknown:
        raise SiamdepthError(f"unknown config field(s) {sorted(unknown)} (known: {sorted(top | {'base'})})")
    for k, v in data.items():
        kw[k] = tuple(v) if isinstance(v, list) else v
    return TrainConfig(**kw).validate()


def preset_names() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json"))


def _read(name_or_path: str | Path) -> tuple[dict, Path]:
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
    return data, p


def _merge(base: dict, top: dict) -> dict:
    """``top`` over ``base``: sections (objects) field by field, other fields replaced; a ``loss`` section that
    names a ``preset`` replaces the base's loss section whole."""
    out = dict(base)
    for k, v in top.items():
        keep = isinstance(v, dict) and isinstance(out.get(k), dict) and not (k == "loss" and "preset" in v)
        out[k] = {**out[k], **v} if keep else v
    return out


def _with_base(data: dict, path: Path, seen: tuple[str, ...] = ()) -> dict:
    """``data`` (read from ``path``) on top of its base chain (module doc), without ``base`` and the base's
    ``name``."""
    data = dict(data)
    root = path.resolve() == (CONFIG_DIR / f"{DEFAULT_BASE}.json").resolve()
    base = data.pop("base", None if root else DEFAULT_BASE)
    if base is None:
        return data
    if base not in preset_names():
        raise SiamdepthError(f"unknown base '{base}' (presets: {', '.join(preset_names())})", path)
    if base in seen:
        raise SiamdepthError(f"config bases form a loop ({' -> '.join((*seen, base))})", path)
    base_data, base_path = _read(base)
    under = _with_base(base_data, base_path, (*seen, base))
    under.pop("name", None)
    return _merge(under, data)


def known_keys() -> list[str]:
    """Every key ``--set`` accepts: the top-level fields, then ``section.field`` for each section (``loss``:
    ``preset`` and the ``LossConfig`` fields)."""
    top = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in (*_SECTIONS, "loss")]
    nested = [f"{sec}.{f.name}" for sec, cls in _SECTIONS.items() for f in dataclasses.fields(cls)]
    return top + nested + ["loss.preset"] + [f"loss.{f.name}" for f in dataclasses.fields(LossConfig)]


def parse_sets(items: Sequence[str]) -> dict[str, Any]:
    """``--set key=value`` items -> ``{key: value}``: the value parsed as JSON (``3e-4``, ``true``, ``[256, 128]``,
    ``null``), else kept as a string (``bf16``). A key is a top-level field, ``section.field`` (``optim.lr``,
    ``model.width``) or a shortcut of ``load_config`` (``lr``, ``width``, ``arch``, ...); anything else is an
    error naming the known keys."""
    known = known_keys()
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise SiamdepthError(f"--set {item!r}: expected KEY=VALUE, e.g. --set optim.lr=3e-4")
        if key not in known and key not in _SHORTCUTS:
            raise SiamdepthError(f"--set {key}: unknown key (known: {', '.join(known)}; shortcuts: "
                                 f"{', '.join(_SHORTCUTS)})")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        _check_type(key, value)
        out[key] = value
    return out


def _check_type(key: str, value: Any) -> None:
    """A ``--set`` value of another JSON type than the field's default (``epochs=zero``) is an error naming
    both; ``null`` and fields whose default is ``None`` are left to ``TrainConfig.validate``."""
    sec, sub = _SHORTCUTS.get(key, tuple(key.partition(".")[::2]))
    default = dataclasses.asdict(TrainConfig()).get(sec)
    if sub:
        default = (default or {}).get(sub) if sec != "loss" else getattr(LossConfig.paper(), sub, None)
    if value is None or default is None or isinstance(default, dict):
        return
    kinds = {bool: ((bool,), "true or false"), int: ((int,), "an integer"), float: ((int, float), "a number"),
             str: ((str,), "a string"), tuple: ((list,), "a JSON list"), list: ((list,), "a JSON list")}
    want, words = kinds.get(type(default), ((type(default),), type(default).__name__))
    if not isinstance(value, want) or (isinstance(value, bool) and not isinstance(default, bool)):
        raise SiamdepthError(f"--set {key}={json.dumps(value)}: expected {words} (like {json.dumps(default)})")


def _override_layer(overrides: Mapping[str, Any], keep_none: bool = False) -> dict:
    """CLI overrides (module doc) as one more config layer; ``None`` values are unset flags unless ``keep_none``
    (a ``--set key=null``)."""
    layer: dict[str, Any] = {}
    for key, value in overrides.items():
        if value is None and not keep_none:
            continue
        value = list(value) if isinstance(value, tuple) else value
        sec, _, sub = key.partition(".")
        if key in _SHORTCUTS:
            sec, sub = _SHORTCUTS[key]
        if sub:
            layer.setdefault(sec, {})[sub] = value
        else:
            layer[key] = value
    return layer


def load_config(name_or_path: str | Path = DEFAULT_BASE, *, sets: Mapping[str, Any] | None = None,
                **overrides: Any) -> TrainConfig:
    """Read a preset (``pipeline/configs/<name>.json``) or a JSON file on top of its base, then apply ``sets``
    (``parse_sets`` of the ``--set`` items; ``None`` values kept) and ``overrides`` (the CLI flags; ``None``
    ignored), each as one more layer (see the module doc)."""
    data, path = _read(name_or_path)
    try:
        data = _merge(_with_base(data, path), _override_layer(sets or {}, keep_none=True))
        data = _merge(data, _override_layer(overrides))
        return config_from_dict(data, name=path.stem)
    except SiamdepthError as e:
        if e.path is None:
            raise SiamdepthError(str(e), path) from None
        raise
    except TypeError as e:
        raise SiamdepthError(f"bad config ({e})", path) from None
