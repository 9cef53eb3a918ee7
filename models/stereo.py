"""Basic and Siamese stereo networks (Ye et al., Fig. 1) around the Table 1 autoencoder.

- ``basic``: one autoencoder, left image -> D_l. ``forward`` returns ``disp_right=None`` (Eq. 1 trains on D_l
  only). ``predict`` also gives D_r by **mirroring**: a horizontally flipped right image looks like a left image
  (a right pixel x sees its match at x + d in the left view; after mirroring x' = W - 1 - x, the match in the
  mirrored left view is at x' - d, exactly the left-image geometry), so ``D_r = flip(net(flip(I_r)))``, flip along
  the width axis.
- ``match``: the two-view matching network of ``models.match`` (both images in, a cost volume, both maps out);
  not the paper's, it is what a stereo matcher needs to see: both views at once.
- ``siamese``: the same autoencoder (shared weights) applied to the left and the right image -> D_l, D_r.
  Both views go through ONE forward call (concatenated along the batch axis, then split), so in training mode
  BatchNorm statistics are computed over the left and right images together.

Disparities are positive, in pixels of the input width (see ``models.warp`` for the sign convention and
``models.autoencoder`` for the bounded output ``max_disp * W * sigmoid``). Inputs: ``(B, 3, H, W)`` float in
[0, 1], H and W multiples of ``StereoNetConfig.divisor`` (32 for the autoencoders, 4 for ``match``). Everything is channels_last friendly (``model.to_channels_last()``).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from models import autoencoder, match
from models.autoencoder import Autoencoder, AutoencoderConfig
from models.match import MatchConfig, MatchNet

ARCHS = ("siamese", "basic", "match")
#: the architectures whose ``forward`` gives both maps (and whose loss is Eq. 2's).
TWO_MAPS = ("siamese", "match")


@dataclass
class StereoNetConfig:
    """arch: "siamese" | "basic" | "match"; width: channel multiplier; max_disp: disparity bound (fraction of
    width). Round-trips through ``dataclasses.asdict`` / ``StereoNetConfig(**d)``."""

    arch: str = "siamese"
    width: float = 1.0
    max_disp: float = 0.3

    def __post_init__(self):
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}, got {self.arch!r}")
        self.match_config() if self.arch == "match" else self.autoencoder_config()  # validates width / max_disp

    def autoencoder_config(self) -> AutoencoderConfig:
        return AutoencoderConfig(width=self.width, max_disp=self.max_disp)

    def match_config(self) -> MatchConfig:
        return MatchConfig(width=self.width, max_disp=self.max_disp)

    @property
    def divisor(self) -> int:
        """Input sides must be multiples of this (``divisor``)."""
        return divisor(self.arch)


def size_problem(arch: str | None, max_disp: float, width: int, height: int) -> str | None:
    """Why an ``arch`` network cannot take ``width x height`` inputs (None: it can): sides not multiples of its
    ``divisor``, or, for ``match``, a disparity range of fewer than ``models.match.MIN_LEVELS`` volume levels."""
    if arch == "match":
        return match.size_problem(width, height, max_disp)
    div = autoencoder.DIVISOR
    if width <= 0 or height <= 0 or width % div or height % div:
        return f"width and height must be positive multiples of {div}"
    return None


def divisor(arch: str | None) -> int:
    """The multiple the input sides of an ``arch`` network must be: 4 for ``match``, 32 for the autoencoders."""
    return match.DIVISOR if arch == "match" else autoencoder.DIVISOR


@dataclass
class StereoOutput:
    """disp_left: (B, 1, H, W) pixels. disp_right: (B, 1, H, W) pixels, or None (basic ``forward``)."""

    disp_left: torch.Tensor
    disp_right: torch.Tensor | None = None


def _check_pair(left: torch.Tensor, right: torch.Tensor) -> None:
    if left.shape != right.shape:
        raise ValueError(f"left and right images differ in shape: {tuple(left.shape)} vs {tuple(right.shape)}")
    Autoencoder.check_input(left)


class StereoNet(nn.Module):
    """``forward(left, right) -> StereoOutput``; ``predict(left, right) -> StereoOutput`` with both maps."""

    def __init__(self, cfg: StereoNetConfig | None = None):
        super().__init__()
        self.cfg = cfg or StereoNetConfig()
        if self.cfg.arch == "match":
            self.match = MatchNet(self.cfg.match_config())
        else:
            self.autoencoder = Autoencoder(self.cfg.autoencoder_config())

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        """left, right: (B, 3, H, W) in [0, 1]. Siamese: both maps from one batched pass of the shared
        autoencoder; basic: D_l only (``disp_right=None``); match: both maps of the two-view network."""
        if self.cfg.arch == "match":
            return StereoOutput(*self.match(left, right))
        _check_pair(left, right)
        if self.cfg.arch == "basic":
            return StereoOutput(self.autoencoder(left), None)
        disp = self.autoencoder(torch.cat([left, right], dim=0))  # (2B, 1, H, W)
        d_l, d_r = disp.chunk(2, dim=0)
        return StereoOutput(d_l, d_r)

    @torch.no_grad()
    def predict(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        """Both disparity maps, without gradients (call ``.eval()`` first for inference BN statistics).

        Siamese: same as ``forward``. Basic: ``D_l = net(I_l)`` and ``D_r = flip(net(flip(I_r)))`` (flip = mirror
        along the width), both in one batched pass. Match: ``MatchNet.predict`` (the right map made from the left).
        """
        if self.cfg.arch == "match":
            return StereoOutput(*self.match.predict(left, right))
        if self.cfg.arch in TWO_MAPS:
            return self.forward(left, right)
        _check_pair(left, right)
        disp = self.autoencoder(torch.cat([left, right.flip(-1)], dim=0))  # (2B, 1, H, W)
        d_l, d_r_mirrored = disp.chunk(2, dim=0)
        return StereoOutput(d_l, d_r_mirrored.flip(-1))

    def to_channels_last(self) -> StereoNet:
        """Move the weights to channels_last (faster convs on CPU/CUDA); returns self. Feed channels_last inputs
        too (``x.contiguous(memory_format=torch.channels_last)``) for the full benefit."""
        return channels_last(self)


def channels_last(module: nn.Module) -> nn.Module:
    """``module`` with its 2-D convolutions' weights in channels_last and its 3-D ones' (the ``match`` volume's)
    in channels_last_3d, in place; returns it."""
    for m in module.modules():
        if isinstance(m, nn.Conv3d):
            m.to(memory_format=torch.channels_last_3d)
        elif isinstance(m, nn.Conv2d):
            m.to(memory_format=torch.channels_last)
    return module


def num_params(model: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters; BatchNorm running statistics are buffers and not counted."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


__all__ = ["ARCHS", "TWO_MAPS", "channels_last", "divisor", "size_problem", "StereoNet", "StereoNetConfig", "StereoOutput", "num_params"]
