"""Training checkpoints: plain dicts that load with ``torch.load(weights_only=True)``.

A checkpoint is ``{"format", "model", "optimizer", "scheduler", "epoch", "config", "rng", "metrics",
...}``: ``model`` the state dict, ``config`` the full training configuration as a plain dict (with
``config["model"] = asdict(StereoNetConfig)``), ``epoch`` the number of completed epochs, ``rng`` the
torch / numpy / python (and CUDA) RNG states stored as tensors and plain types, ``metrics`` the
per-epoch rows so far. The model is rebuilt from the checkpoint alone (``load_model``), nanoGPT-style.
Writes are atomic (temporary file + ``os.replace``).
"""
from __future__ import annotations

import os
import pickle
import random
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.stereo import StereoNet, StereoNetConfig, divisor, size_problem
from pipeline import baselines
from pipeline.errors import SiamdepthError
from pipeline.io.cache import file_identity, hash_obj

FORMAT = "siamdepth-checkpoint-1"


def rng_state() -> dict:
    """All RNG states as tensors / plain types (so that ``weights_only=True`` can load them)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached": float(cached)},
        "python": {"version": py_version, "state": list(py_state), "gauss": py_gauss},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"].cpu())
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def save_checkpoint(path: str | Path, *, model, optimizer=None, scheduler=None, epoch: int, config: dict,
                    metrics: list[dict] | None = None, **extra: Any) -> Path:
    """Write a checkpoint atomically. ``model`` may be an nn.Module (DDP-wrapped or not) or a state dict."""
    path = Path(path)
    module = getattr(model, "module", model)
    state = module.state_dict() if hasattr(module, "state_dict") else model
    ckpt = {
        "format": FORMAT,
        "model": {k: v.detach().cpu() for k, v in state.items()},
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "scheduler": None if scheduler is None else scheduler.state_dict(),
        "epoch": int(epoch),
        "config": config,
        "rng": rng_state(),
        "metrics": list(metrics or []),
        **extra,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        torch.save(ckpt, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> dict:
    """Load a checkpoint with ``weights_only=True``; SiamdepthError (naming the file) if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise SiamdepthError("no such checkpoint file", path)
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, pickle.UnpicklingError,
            AttributeError, KeyError, TypeError, IndexError, UnicodeDecodeError) as e:
        if "weights only load failed" in str(e).lower() and zipfile.is_zipfile(path):
            raise SiamdepthError("refused by torch.load(weights_only=True): it holds pickled objects other "
                                 "than tensors and plain data (not a siamdepth checkpoint)", path) from None
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        first = first.split(". ")[0]
        if "weights only load failed" in first.lower():
            first = "not a torch zip archive"
        raise SiamdepthError(f"not a readable checkpoint (corrupt or truncated?): {first[:160]}", path) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT or "model" not in ckpt or "config" not in ckpt:
        raise SiamdepthError("not a siamdepth training checkpoint (no model/config entries)", path)
    return ckpt


@dataclass
class LoadedModel:
    """A network rebuilt from its checkpoint, ready for inference, and where it came from.

    ``model`` is in eval mode, channels_last, on the requested device, with ``predict(left, right)`` giving
    both disparity maps; ``config`` is the checkpoint's training config dict (``config["model"]``,
    ``config["size"]``); ``epoch`` the number of completed epochs it holds."""

    model: torch.nn.Module
    config: dict
    path: Path | None
    sha256: str
    epoch: int | None = None

    @property
    def model_config(self) -> dict:
        return dict(self.config.get("model", {}))

    @property
    def arch(self) -> str | None:
        return self.model_config.get("arch")

    @property
    def divisor(self) -> int:
        """The multiple its input sides must be (``models.stereo.divisor``)."""
        return divisor(self.arch)

    def size_problem(self, width: int, height: int) -> str | None:
        """Why it cannot take ``width x height`` inputs, None when it can (``models.stereo.size_problem``)."""
        return size_problem(self.arch, self.max_disp or 0.3, width, height)

    @property
    def size(self) -> tuple[int, int] | None:
        s = self.config.get("size")
        return (int(s[0]), int(s[1])) if s else None

    @property
    def max_disp(self) -> float | None:
        v = self.model_config.get("max_disp")
        return None if v is None else float(v)


@dataclass
class LoadedMatcher(LoadedModel):
    """A classical matcher (``pipeline.baselines.MatcherNet``) where a ``LoadedModel`` goes (``infer --method``):
    no checkpoint file; ``sha256`` hashes its name and settings version; any size of at least
    ``MIN_MATCHER_SIDE`` pixels a side."""

    @property
    def divisor(self) -> int:
        return 1

    def size_problem(self, width: int, height: int) -> str | None:
        if min(width, height) < MIN_MATCHER_SIDE:
            return f"the classical matchers need at least {MIN_MATCHER_SIDE} px a side"
        return None


MIN_MATCHER_SIDE = 32


def load_matcher(name: str, size: tuple[int, int] = (192, 96)) -> LoadedMatcher:
    """``"SGBM" | "ELAS" | "BM"`` as a ``LoadedMatcher`` whose default size is ``size`` (eval's); ELAS without
    pyelas: ``SiamdepthError`` naming the install line."""
    if name == "ELAS" and (why := baselines.elas_status()):
        raise SiamdepthError(f"--method ELAS: {why}")
    config = {"name": name, "method": "classical", "model": {"arch": name, "max_disp": baselines.MAX_DISP_FRACTION},
              "size": list(size)}
    sha = hash_obj({"matcher": name, "version": baselines.MATCHER_VERSION})
    return LoadedMatcher(baselines.MatcherNet(name), config, None, sha)


def load_model(path: str | Path, device: str | torch.device = "cpu", expect_arch: str | None = None
               ) -> LoadedModel:
    """Rebuild the network from the checkpoint's own config (nanoGPT-style) -> ``LoadedModel``.

    A file that is not a siamdepth checkpoint, a checkpoint of another architecture than ``expect_arch``, or
    weights that do not fit the network its config describes raise ``SiamdepthError`` naming the file.
    """
    path = Path(path)
    ckpt = load_checkpoint(path, device="cpu")
    config = ckpt["config"]
    try:
        mcfg = StereoNetConfig(**config["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise SiamdepthError(f"checkpoint has no usable model config ({e})", path) from None
    if expect_arch is not None and mcfg.arch != expect_arch:
        raise SiamdepthError(f"checkpoint is of architecture '{mcfg.arch}', expected '{expect_arch}'", path)
    try:
        model = StereoNet(mcfg)
    except (ValueError, TypeError) as e:
        raise SiamdepthError(f"cannot build the model its config describes ({e})", path) from None
    try:
        model.load_state_dict(ckpt["model"], strict=True)
    except RuntimeError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        detail = lines[1] if len(lines) > 1 else lines[0] if lines else "mismatch"
        raise SiamdepthError(
            f"weights do not fit a {mcfg.arch} network of width {mcfg.width} "
            f"(another architecture?): {detail[:160]}", path) from None
    model.to(device).eval()
    model.to_channels_last()
    return LoadedModel(model, config, path, file_identity(path)["sha256"], ckpt.get("epoch"))
