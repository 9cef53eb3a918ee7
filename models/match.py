"""The two-view matching network (``arch = "match"``): both images in, a cost volume over the disparity range.

Why this design (CPU budget: tens of frames/s on 2 cores at 192x96, trainable in minutes):

- **Shared features at 1/4 resolution** (StereoNet, Khamis et al. 2018): two stride-2 convolutions and residual
  blocks (the last two dilated, for context), computed once for both images, each image first standardised per
  channel (``standardise``) so that one view's gain or colour balance does not reach the features.
- **Full-range group-wise correlation volume at 1/4** (GwcNet, Guo et al. 2019): features split into
  ``GROUPS`` groups, each group's mean product of left and shifted right features; ``GROUPS`` channels instead
  of GC-Net/PSMNet's 2C, 16x fewer voxels than a full-resolution volume. Its ``D`` levels cover ``max_disp`` of
  the width, so the same weights run at any size (the level count grows with W); 2-D aggregation with the
  levels as channels (DispNet-C) would tie the network to one level count. (A volume at 1/8 was tried first: on
  the synthetic surgical scenes, 24 x 12 features at 192x96 are too coarse to match, docs/experiments.md.)
- **3-D aggregation** (GC-Net), then **soft-argmin**: the expected level under a softmax, differentiable and
  sub-pixel.
- **A local residual volume at 1/2** (PWC-Net / MADNet coarse-to-fine): the target's 1/2-resolution features
  warped by the upsampled map, correlated at ``LOCAL_RADIUS`` offsets either side; a fixed number of channels
  (size independent), decoded by 2-D convolutions into a residual.
- **Image-guided refinement at full resolution** (StereoNet's edge-aware refinement, with iResNet's photometric
  error as an input): the x2 bilinear map, the reference image and ``|I_ref - I_tgt(x - d)|`` through dilated
  3x3 convolutions give a residual that puts the map's edges on the image's edges.
- **Right map by mirroring** in training (as the Basic network's ``predict``): a mirrored right view looks like a
  left view whose match lies in the mirrored left view; the features are computed once for both images and the
  second half of the batch is the mirrored pair, so both maps come from one batched pass (the left-right
  consistency loss needs both). **At inference** (``predict``) the right map is made from the left one
  (``models.occlusion.right_from_left``: each left pixel handed to the right pixel it matches, the nearer surface winning, the
  pixels only the right camera sees from the background): the mirrored half of the work saved, about 2.4x the
  speed, the same SSIM and EPE on the validation recordings once refined and filled.

Conventions as in ``models.warp``: disparity positive, in pixels of the input width; left pixel x matches right
pixel x - D_l. Inputs ``(B, 3, H, W)`` float in [0, 1], H and W multiples of ``DIVISOR`` (4); outputs
``(B, 1, H, W)`` in ``[0, max_disp * W]``. Correlation level k compares reference column x with target column
x - k (columns x < k compare against nothing and get 0).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from models.common import check_width_max_disp
from models.occlusion import right_from_left
from models.warp import reconstruct_left

#: the input sides must be multiples of this (two stride-2 convolutions before the volume).
DIVISOR = 4
#: feature groups of the full-range correlation volume and of the local one.
GROUPS = 8
LOCAL_GROUPS = 4
#: offsets either side of the coarse map searched at 1/2 resolution, in 1/2-resolution pixels.
LOCAL_RADIUS = 2
#: the fewest volume levels a size may have (below it the volume cannot resolve the disparity range).
MIN_LEVELS = 2


@dataclass
class MatchConfig:
    """width: multiplier on the channel counts (1.0: features 16 / 32 at 1/2, 1/4; 8 in the volume);
    max_disp: the disparity range as a fraction of the input width."""

    width: float = 1.0
    max_disp: float = 0.3

    def __post_init__(self):
        check_width_max_disp(self.width, self.max_disp)

    def channels(self, c: int) -> int:
        """``c`` under the width multiplier, rounded to a multiple of ``GROUPS`` (at least ``GROUPS``)."""
        return max(GROUPS, int(round(c * self.width / GROUPS)) * GROUPS)


def levels(width: int, max_disp: float) -> int:
    """Volume levels at 1/4 resolution for an input ``width`` px wide: ``ceil(max_disp * width / 4)``."""
    return math.ceil(max_disp * width / DIVISOR)


def size_problem(width: int, height: int, max_disp: float) -> str | None:
    """Why inputs of ``width x height`` do not fit the network (None: they do): sides not multiples of
    ``DIVISOR``, or a disparity range of fewer than ``MIN_LEVELS`` volume levels."""
    if width <= 0 or height <= 0 or width % DIVISOR or height % DIVISOR:
        return f"width and height must be positive multiples of {DIVISOR}"
    if levels(width, max_disp) < MIN_LEVELS:
        return (f"the disparity range ({max_disp:g} of the width) covers fewer than {MIN_LEVELS} volume levels of "
                f"{DIVISOR} px")
    return None


def group_correlation(ref: torch.Tensor, tgt: torch.Tensor, n_levels: int, groups: int = GROUPS) -> torch.Tensor:
    """Group-wise correlation volume.

    Args:
        ref, tgt: (B, C, H, W) features of the reference and the target view, C divisible by ``groups``.
        n_levels: disparity levels D (0 .. D-1, in pixels of these features).
    Returns:
        (B, groups, D, H, W): ``vol[b, g, k, y, x] = mean_c ref[b, gc, y, x] * tgt[b, gc, y, x - k]`` over the
        group's channels, 0 where ``x < k``.
    """
    if ref.shape != tgt.shape or ref.ndim != 4:
        raise ValueError(f"ref and tgt must be (B, C, H, W) of one shape, got {tuple(ref.shape)}, {tuple(tgt.shape)}")
    b, c, h, w = ref.shape
    if c % groups:
        raise ValueError(f"channels ({c}) must be divisible by groups ({groups})")
    if not 1 <= n_levels <= w:
        raise ValueError(f"n_levels must be in [1, {w}] (the feature width), got {n_levels}")
    r = ref.reshape(b, groups, c // groups, h, w)
    t = tgt.reshape(b, groups, c // groups, h, w)
    vol = ref.new_zeros(b, groups, n_levels, h, w)
    for k in range(n_levels):
        if k == 0:
            vol[:, :, 0] = (r * t).mean(dim=2)
        else:
            vol[:, :, k, :, k:] = (r[..., k:] * t[..., :-k]).mean(dim=2)
    return vol


def local_correlation(ref: torch.Tensor, tgt: torch.Tensor, disp: torch.Tensor, radius: int = LOCAL_RADIUS,
                      groups: int = LOCAL_GROUPS) -> torch.Tensor:
    """Group-wise correlation of ``ref`` with ``tgt`` sampled at ``x - disp - o`` for ``o = -radius .. radius``.

    Args:
        ref, tgt: (B, C, H, W) features; disp: (B, 1, H, W) in pixels of these features.
    Returns:
        (B, groups * (2 radius + 1), H, W), offset-major: channel ``i * groups + g`` is offset ``i - radius``,
        group g (``models.warp`` sampling: linear along x, border clamped).
    """
    b, c, h, w = ref.shape
    r = ref.reshape(b, groups, c // groups, h, w)
    out = []
    for o in range(-radius, radius + 1):
        t = reconstruct_left(tgt, disp + o).reshape(b, groups, c // groups, h, w)
        out.append((r * t).mean(dim=2))
    return torch.cat(out, dim=1)


def full(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32 when it is bf16 / fp16 (what autocast gives), as it is otherwise (float64 stays)."""
    return x.float() if x.dtype in (torch.bfloat16, torch.float16) else x


def soft_argmin(logits: torch.Tensor) -> torch.Tensor:
    """Expected level under a softmax over dim 1: (B, D, H, W) -> (B, 1, H, W), in levels (at least float32)."""
    p = torch.softmax(full(logits), dim=1)
    k = torch.arange(logits.shape[1], device=logits.device, dtype=p.dtype).view(1, -1, 1, 1)
    return (p * k).sum(dim=1, keepdim=True)


def standardise(x: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """Each image's channels to zero mean and unit variance over its pixels: (B, C, H, W) -> same. A gain or a
    colour balance of one view (the two cameras of a stereo endoscope differ in both) leaves the features as
    they were."""
    x = full(x)
    mean = x.mean(dim=(2, 3), keepdim=True)
    std = x.std(dim=(2, 3), keepdim=True)
    return (x - mean) / (std + eps)


def _conv_bn(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.LeakyReLU(0.2, inplace=True))


def _conv3d_bn(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm3d(cout),
                         nn.LeakyReLU(0.2, inplace=True))


class ResBlock(nn.Module):
    """Two 3x3 conv-BN layers with an identity shortcut; keeps C, H, W."""

    def __init__(self, c: int, dilation: int = 1):
        super().__init__()
        self.conv1 = _conv_bn(c, c, dilation=dilation)
        self.conv2 = nn.Sequential(nn.Conv2d(c, c, 3, 1, dilation, dilation=dilation, bias=False),
                                   nn.BatchNorm2d(c))
        self.act = nn.LeakyReLU(0.2, inplace=True)

    def forward(self, x):
        return self.act(x + self.conv2(self.conv1(x)))


class Features(nn.Module):
    """(B, 3, H, W) in [0, 1] -> matching features (B, c2, H/2, W/2) and (B, c4, H/4, W/4)."""

    def __init__(self, c2: int, c4: int):
        super().__init__()
        self.conv1 = nn.Sequential(_conv_bn(3, c2, stride=2), ResBlock(c2))  # H/2
        self.conv2 = nn.Sequential(_conv_bn(c2, c4, stride=2), ResBlock(c4), ResBlock(c4, dilation=2),
                                   ResBlock(c4, dilation=4))  # H/4
        self.out2 = nn.Conv2d(c2, c2, 3, 1, 1)
        self.out4 = nn.Conv2d(c4, c4, 3, 1, 1)

    def forward(self, x):
        f2 = self.conv1(standardise(x))
        f4 = self.conv2(f2)
        return self.out2(f2), self.out4(f4)


class Aggregation(nn.Module):
    """(B, G, D, h, w) volume -> (B, D, h, w) matching logits: four 3-D convolutions."""

    def __init__(self, c: int):
        super().__init__()
        self.body = nn.Sequential(_conv3d_bn(GROUPS, c), _conv3d_bn(c, c), _conv3d_bn(c, c))
        self.out = nn.Conv3d(c, 1, 3, 1, 1, bias=False)  # a bias shared by every level leaves the softmax as it is

    def forward(self, vol):
        return self.out(self.body(vol))[:, 0]


class LocalUpdate(nn.Module):
    """Residual of the 1/2-resolution map from the local correlation, the reference features and the map:
    -> (B, 1, h, w) in 1/2-resolution pixels."""

    def __init__(self, c_feat: int, c: int):
        super().__init__()
        cin = LOCAL_GROUPS * (2 * LOCAL_RADIUS + 1) + c_feat + 1
        self.body = nn.Sequential(_conv_bn(cin, c), ResBlock(c), ResBlock(c, dilation=2))
        self.out = nn.Conv2d(c, 1, 3, 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, corr, feat, disp, scale: float):
        return self.out(self.body(torch.cat([corr, feat, disp / scale], dim=1))) * scale


class Refinement(nn.Module):
    """Residual of the full-resolution map from the reference image, the map and the photometric error (module
    doc): (B, 3, H, W), (B, 1, H, W) px, (B, 1, H, W) -> (B, 1, H, W) px."""

    def __init__(self, c: int):
        super().__init__()
        self.body = nn.Sequential(_conv_bn(5, c), ResBlock(c, dilation=2))
        self.out = nn.Conv2d(c, 1, 3, 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, image, disp, error, scale: float):
        x = torch.cat([image * 2.0 - 1.0, disp / scale, error], dim=1)
        return self.out(self.body(x)) * scale


class MatchNet(nn.Module):
    """Both views -> both disparity maps (module docstring). ``forward(left, right) -> (D_l, D_r)``, pixels."""

    def __init__(self, cfg: MatchConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or MatchConfig()
        c2, c4 = cfg.channels(16), cfg.channels(32)
        self.features = Features(c2, c4)
        self.aggregation = Aggregation(cfg.channels(8))
        self.local = LocalUpdate(c2, c2)
        self.refinement = Refinement(c2)

    def check_input(self, left: torch.Tensor, right: torch.Tensor) -> None:
        """``ValueError`` unless both are ``(B, 3, H, W)`` of one shape with H, W multiples of ``DIVISOR`` and a
        disparity range of at least ``MIN_LEVELS`` volume levels."""
        if left.ndim != 4 or left.shape[1] != 3 or left.shape != right.shape:
            raise ValueError(f"left/right must be (B, 3, H, W) of one shape, got {tuple(left.shape)} and "
                             f"{tuple(right.shape)}")
        h, w = left.shape[-2:]
        why = size_problem(w, h, self.cfg.max_disp)
        if why:
            raise ValueError(f"images of shape {tuple(left.shape)}: {why}")

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both maps, the right one as the left map of the mirrored pair (module doc): what training uses."""
        self.check_input(left, right)
        f2, f4 = self.features(torch.cat([left, right], dim=0))  # (2B, c2, H/2, W/2), (2B, c4, H/4, W/4)

        def pair(f):  # references (left, mirrored right) and their targets (right, mirrored left)
            f_l, f_r = f.chunk(2, dim=0)
            return torch.cat([f_l, f_r.flip(-1)], dim=0), torch.cat([f_r, f_l.flip(-1)], dim=0)

        disp = self._reference_map(*pair(f4), *pair(f2), torch.cat([left, right.flip(-1)], dim=0),
                                   torch.cat([right, left.flip(-1)], dim=0))
        d_l, d_r_mirrored = disp.chunk(2, dim=0)
        return d_l, d_r_mirrored.flip(-1)

    def left_map(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """The left map alone, the same computation as ``forward``'s left half: (B, 1, H, W) pixels."""
        self.check_input(left, right)
        f2, f4 = self.features(torch.cat([left, right], dim=0))
        (l2, r2), (l4, r4) = f2.chunk(2, dim=0), f4.chunk(2, dim=0)
        return self._reference_map(l4, r4, l2, r2, left, right)

    @torch.no_grad()
    def predict(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both maps for inference: the left map (``left_map``) and the right map made from it
        (``right_from_left``), at about 2.4x ``forward``'s speed; on the validation recordings, refined and filled,
        the same SSIM and EPE as the mirrored pass (docs/experiments.md)."""
        d_l = self.left_map(left, right)
        return d_l, right_from_left(d_l)

    def _reference_map(self, ref4, tgt4, ref2, tgt2, img_ref, img_tgt) -> torch.Tensor:
        """The reference views' maps from their and their targets' features at 1/4 and 1/2 and the images
        (N, 3, H, W): volume, aggregation, soft-argmin, local update at 1/2, refinement at full size -> (N, 1, H, W)."""
        h, w = img_ref.shape[-2:]
        max_px = self.cfg.max_disp * w
        vol = group_correlation(ref4, tgt4, levels(w, self.cfg.max_disp))  # (N, G, D, H/4, W/4)
        vol = vol.contiguous(memory_format=torch.channels_last_3d)
        d4 = soft_argmin(self.aggregation(vol))  # (N, 1, H/4, W/4), 1/4-resolution px
        with torch.autocast(device_type=img_ref.device.type, enabled=False):
            d2 = F.interpolate(d4, scale_factor=2, mode="bilinear", align_corners=False) * 2.0  # 1/2 px
            corr = local_correlation(full(ref2), full(tgt2), d2)
        d2 = (d2 + full(self.local(corr.to(ref2.dtype), ref2, d2.to(ref2.dtype), max_px / 2))).clamp_min(0.0)
        with torch.autocast(device_type=img_ref.device.type, enabled=False):
            up = F.interpolate(d2, size=(h, w), mode="bilinear", align_corners=False) * 2.0  # full-resolution px
            error = (reconstruct_left(full(img_tgt), up) - full(img_ref)).abs().mean(dim=1, keepdim=True)
        disp = up + full(self.refinement(img_ref, up.to(img_ref.dtype), error.to(img_ref.dtype), max_px))
        return disp.clamp(0.0, max_px)

    def max_disparity_px(self, width: int) -> float:
        return self.cfg.max_disp * width


__all__ = ["MatchNet", "MatchConfig", "group_correlation", "local_correlation", "soft_argmin", "standardise", "levels", "size_problem", "DIVISOR", "GROUPS"]
