"""The disparity autoencoder of Ye et al., Table 1 (a DeConvNet without its fully connected layers).

Encoder: VGG16-style ``conv1_1 ... conv5_3`` with 2x2/stride-2 max pooling ``pool1 ... pool5`` that keeps its
argmax indices, then ``conv6`` (512 -> 512) at 1/32 resolution. Decoder: ``unpool5 ... unpool1`` (max unpooling
at the indices of the matching pool layer) interleaved with ``deconv5_1 ... deconv1_2``, then ``conv0`` (3 -> 1).
Every conv/deconv (``deconv1_2`` included) is followed by BatchNorm and ReLU; ``conv0`` is the plain output layer.

Conventions
-----------
- Input: ``(B, 3, H, W)`` float RGB in [0, 1]; H and W must be divisible by 32 (five 2x2 poolings).
  The network normalises internally (``2 * x - 1``), so callers pass raw [0, 1] images.
- Output: ``(B, 1, H, W)`` disparity in **pixels of the input width**, bounded:
  ``disp = max_disp * W * sigmoid(conv0(...))``, i.e. in ``(0, max_disp * W)``. ``max_disp`` is a fraction of the
  image width (0.3 as in monodepth), so the same weights give disparities that scale with the input width.
  The sigmoid is evaluated in float32 even under bf16/fp16 autocast (pixel disparities need the mantissa).
- "Deconvolution" layers are implemented as ``nn.Conv2d(3x3, stride 1, padding 1)``: a stride-1 transposed
  convolution is a convolution with a flipped kernel, so the function class and parameter count are identical,
  and ``Conv2d`` is the faster, channels_last/bf16-friendly kernel on CPU and CUDA.
- Convs feeding a BatchNorm have no bias (the BN shift makes it redundant, and in training mode its gradient is
  exactly zero). ``conv0`` has a bias. Parameter count at width 1.0: 31,797,154 (paper: ~31.8 M).

Initialisation: Kaiming-normal (fan_out, ReLU) for every conv feeding a BN, BN weight 1 / bias 0 (torchvision
VGG style). ``conv0``: weights N(0, 0.01^2) and bias ``CONV0_INIT_BIAS = -3``, so the untrained network predicts
an almost constant small disparity ``sigmoid(-3) * max_disp * W`` (~4.7% of the maximum; 2.7 px at 192 px,
max_disp 0.3) instead of a random map spanning the whole range.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from models.common import check_width_max_disp

#: conv0 bias at initialisation: initial disparity ~= sigmoid(-3) * max_disp * W.
CONV0_INIT_BIAS = -3.0
#: the input sides must be divisible by this (2 ** number of pooling layers).
DIVISOR = 32

# Table 1, at width 1.0: (name, in, out). Pools/unpools are placed by `Autoencoder.forward`.
_ENCODER = (
    ("conv1_1", 3, 64), ("conv1_2", 64, 64),
    ("conv2_1", 64, 128), ("conv2_2", 128, 128),
    ("conv3_1", 128, 256), ("conv3_2", 256, 256), ("conv3_3", 256, 256),
    ("conv4_1", 256, 512), ("conv4_2", 512, 512), ("conv4_3", 512, 512),
    ("conv5_1", 512, 512), ("conv5_2", 512, 512), ("conv5_3", 512, 512),
    ("conv6", 512, 512),
)
_DECODER = (
    ("deconv5_1", 512, 512), ("deconv5_2", 512, 512), ("deconv5_3", 512, 512),
    ("deconv4_1", 512, 512), ("deconv4_2", 512, 512), ("deconv4_3", 512, 256),
    ("deconv3_1", 256, 256), ("deconv3_2", 256, 256), ("deconv3_3", 256, 128),
    ("deconv2_1", 128, 128), ("deconv2_2", 128, 64),
    ("deconv1_1", 64, 64), ("deconv1_2", 64, 3),
)
# channel counts that the width multiplier leaves alone: the RGB input and deconv1_2's 3-channel output.
_FIXED_CHANNELS = {("conv1_1", "in"), ("deconv1_2", "out")}


@dataclass
class AutoencoderConfig:
    """width: multiplier on every channel count except the RGB input, deconv1_2's 3 outputs and conv0
    (``max(1, round(c * width))``; 0.25 -> 16/32/64/128). max_disp: disparity bound as a fraction of the
    input width."""

    width: float = 1.0
    max_disp: float = 0.3

    def __post_init__(self):
        check_width_max_disp(self.width, self.max_disp)


def scaled(channels: int, width: float) -> int:
    """Channel count under the width multiplier: ``max(1, round(channels * width))``."""
    return max(1, int(round(channels * width)))


class ConvBNReLU(nn.Sequential):
    """3x3 stride-1 conv (no bias) -> BatchNorm -> ReLU; keeps H, W. Submodules: ``conv``, ``bn``, ``relu``."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, 1, 1, bias=False)
        self.bn = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)


class Autoencoder(nn.Module):
    """Table 1 autoencoder: ``(B, 3, H, W)`` in [0, 1] -> disparity ``(B, 1, H, W)`` in pixels, in
    ``(0, max_disp * W)``. H, W divisible by 32, else ``ValueError``. See the module docstring."""

    def __init__(self, cfg: AutoencoderConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or AutoencoderConfig()

        def ch(name: str, side: str, c: int) -> int:
            return c if (name, side) in _FIXED_CHANNELS else scaled(c, cfg.width)

        for name, cin, cout in _ENCODER + _DECODER:
            self.add_module(name, ConvBNReLU(ch(name, "in", cin), ch(name, "out", cout)))
        for i in range(1, 6):
            self.add_module(f"pool{i}", nn.MaxPool2d(2, 2, return_indices=True))
            self.add_module(f"unpool{i}", nn.MaxUnpool2d(2, 2))
        self.conv0 = nn.Conv2d(3, 1, 3, 1, 1)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d) and m is not self.conv0:
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.conv0.weight, std=0.01)
        nn.init.constant_(self.conv0.bias, CONV0_INIT_BIAS)

    @staticmethod
    def check_input(x: torch.Tensor) -> None:
        """Raise ``ValueError`` unless ``x`` is ``(B, 3, H, W)`` with H, W positive multiples of 32."""
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"expected images of shape (B, 3, H, W), got {tuple(x.shape)}")
        h, w = x.shape[-2:]
        if h == 0 or w == 0 or h % DIVISOR or w % DIVISOR:
            raise ValueError(
                f"image height and width must be positive multiples of {DIVISOR}, got shape {tuple(x.shape)}"
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.check_input(x)
        width = x.shape[-1]
        h = x * 2.0 - 1.0  # [0, 1] -> [-1, 1]
        # --- encoder (sizes for a 3 x H x W input) ---
        h = self.conv1_2(self.conv1_1(h))  # 64 x H x W
        s1 = h.shape[-2:]
        h, i1 = self.pool1(h)  # 64 x H/2
        h = self.conv2_2(self.conv2_1(h))  # 128 x H/2
        s2 = h.shape[-2:]
        h, i2 = self.pool2(h)  # 128 x H/4
        h = self.conv3_3(self.conv3_2(self.conv3_1(h)))  # 256 x H/4
        s3 = h.shape[-2:]
        h, i3 = self.pool3(h)  # 256 x H/8
        h = self.conv4_3(self.conv4_2(self.conv4_1(h)))  # 512 x H/8
        s4 = h.shape[-2:]
        h, i4 = self.pool4(h)  # 512 x H/16
        h = self.conv5_3(self.conv5_2(self.conv5_1(h)))  # 512 x H/16
        s5 = h.shape[-2:]
        h, i5 = self.pool5(h)  # 512 x H/32
        h = self.conv6(h)  # 512 x H/32
        # --- decoder: each unpool puts values back at its pool's argmax positions ---
        h = self.unpool5(h, i5, output_size=s5)  # 512 x H/16
        h = self.deconv5_3(self.deconv5_2(self.deconv5_1(h)))  # 512 x H/16
        h = self.unpool4(h, i4, output_size=s4)  # 512 x H/8
        h = self.deconv4_3(self.deconv4_2(self.deconv4_1(h)))  # 256 x H/8
        h = self.unpool3(h, i3, output_size=s3)  # 256 x H/4
        h = self.deconv3_3(self.deconv3_2(self.deconv3_1(h)))  # 128 x H/4
        h = self.unpool2(h, i2, output_size=s2)  # 128 x H/2
        h = self.deconv2_2(self.deconv2_1(h))  # 64 x H/2
        h = self.unpool1(h, i1, output_size=s1)  # 64 x H
        h = self.deconv1_2(self.deconv1_1(h))  # 3 x H x W
        logit = self.conv0(h)  # 1 x H x W
        if logit.dtype in (torch.float16, torch.bfloat16):
            logit = logit.float()
        return (self.cfg.max_disp * width) * torch.sigmoid(logit)  # (B, 1, H, W), pixels

    def max_disparity_px(self, width: int) -> float:
        """Upper bound of the output disparity for an input ``width`` pixels wide."""
        return self.cfg.max_disp * width


__all__ = ["Autoencoder", "AutoencoderConfig", "ConvBNReLU", "scaled", "CONV0_INIT_BIAS", "DIVISOR"]
