"""Self-supervised stereo losses: the paper's Eq. 1-3 (``LossConfig.paper()``) and a monodepth-style ``plus``.

Sign convention as in ``models.warp``: I_l*(x) = I_r(x - D_l(x)), I_r*(x) = I_l(x + D_r(x)), disparities positive,
in pixels. All means are over every element (batch, channels, pixels).

paper (exactly Ye et al.)
    l_l = mean |I_l - I_l*|                                             (Eq. 1)
    l_r = mean |I_r - I_r*|
    l_c = mean |D_l(x, y) - D_r(x - D_l(x, y), y)|, D_r sampled bilinearly (Eq. 3; the paper's ``i + D_l`` is the
          same term written with the opposite index convention). ``LossTerms.l_c`` is reported in pixels.
    basic:   total = l_l                                                (Eq. 1)
    siamese: total = alpha_l l_l + alpha_r l_r + alpha_c l_c / W, 0.5 / 0.5 / 1.0   (Eq. 2)

Units of l_c inside the total (``lc_units``)
    The paper does not say in which unit Eq. 3's disparities are; the photometric terms are in intensity units
    ([0, 1]). Default ``"width"``: l_c enters the total as a fraction of the image width (``l_c / W``), the
    convention of monodepth (Godard et al. 2017), whose weights the paper's alpha_c = 1 matches. ``"pixels"``:
    l_c in pixels, W times heavier (192x at 192x96). Measured on the synthetic set (width 0.125, Adam 1e-3):
    in pixels the consistency gradient (~1 per pixel) outweighs the photometric one (~|dI/dx| ~ 0.01-0.05 per
    pixel) and the network settles within ~100 steps on a spatially constant map (any constant is perfectly
    consistent), spatial std 0.000 px; with ``"width"`` the same run keeps a spatially varying map (std ~1 px)
    and finds the instrument. ``"pixels"`` is kept to reproduce that.

plus (what successors found to help; each switch is a config field, 0 / 1 turns it off)
    - appearance = ssim_alpha * (1 - SSIM) / 2 + (1 - ssim_alpha) * L1, ssim_alpha = 0.85, SSIM on 3x3 average
      windows with reflection padding (monodepth / monodepth2). This training SSIM is NOT the evaluation SSIM
      (``models.ssim``, Gaussian 11x11).
    - edge-aware smoothness on mean-normalised disparity, mean(|d_x d*| e^-|d_x I| + |d_y d*| e^-|d_y I|) with
      d* = d / mean(d) per image, added as ``smooth_weight * smooth`` (siamese: mean over both views).
      Weight 0.1 (monodepth's value): normalising by the mean makes the term independent of the disparity scale
      (so it cannot be lowered by shrinking all disparities, the collapse an unnormalised term rewards) and of
      the image width in pixels; relative disparity slopes of a few % per pixel then make it a few % of the
      photometric loss, a mild prior for the smooth tissue surfaces of surgical scenes. It is a config knob.
    - ``lr_symmetric``: also the mirrored consistency term mean |D_r(x) - D_l(x + D_r(x))| (monodepth); l_c is
      then the mean of both directions.
    - ``scales`` > 1: every term is also computed on 2x, 4x, ... average-pooled images and disparities (the
      disparity divided by the same factor, so it stays in pixels of the smaller image) and averaged over the
      scales; l_c is measured in full-resolution pixels at every scale, and the smoothness of scale s is
      weighted 1 / 2^s (monodepth) since normalised slopes grow with downsampling.
    - ``occlusion_mask`` (off in both presets): the appearance terms of a two-map network leave out the pixels the
      other view cannot see, by the maps themselves (detached): their match falls outside the image, or the
      left-right check fails (``models.occlusion.lr_check``, 1 px); means over the pixels kept. At the smaller
      scales a pixel is kept where all of its full-resolution pixels are.
    - ``census`` (0 in both presets): that share of the appearance term is the soft census distance of the target
      and the reconstruction (``census_distance``; UnFlow), which a gain, an offset or a gamma of one view
      leaves nearly as it is.

Everything is computed in float32 with autocast disabled (variances and pixel disparities in bf16 are too coarse).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from models.occlusion import lr_check
from models.stereo import ARCHS, TWO_MAPS, StereoOutput
from models.warp import reconstruct_left, reconstruct_right, warp_horizontal

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
#: units of the consistency term inside the total loss (see the module docstring).
LC_UNITS = ("width", "pixels")


@dataclass
class LossConfig:
    """Loss weights and switches; see the module docstring. Defaults = the paper (``LossConfig.paper()``)."""

    alpha_l: float = 0.5
    alpha_r: float = 0.5
    alpha_c: float = 1.0
    ssim_alpha: float = 0.0
    smooth_weight: float = 0.0
    scales: int = 1
    lr_symmetric: bool = False
    lc_units: str = "width"
    occlusion_mask: bool = False
    census: float = 0.0

    def __post_init__(self):
        if self.lc_units not in LC_UNITS:
            raise ValueError(f"lc_units must be one of {LC_UNITS}, got {self.lc_units!r}")
        for name in ("alpha_l", "alpha_r", "alpha_c", "smooth_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.ssim_alpha <= 1:
            raise ValueError(f"ssim_alpha must be in [0, 1], got {self.ssim_alpha}")
        if not 0 <= self.census <= 1:
            raise ValueError(f"census must be in [0, 1], got {self.census}")
        if isinstance(self.scales, bool) or int(self.scales) != self.scales or self.scales < 1:
            raise ValueError(f"scales must be an integer >= 1, got {self.scales}")
        self.scales = int(self.scales)

    @classmethod
    def paper(cls, **overrides) -> LossConfig:
        """Exactly Eq. 1-3: L1 appearance, alpha 0.5 / 0.5 / 1.0, no smoothness, one scale."""
        return cls(**overrides)

    @classmethod
    def plus(cls, **overrides) -> LossConfig:
        """Paper + SSIM/L1 appearance (0.85), edge-aware smoothness 0.1, symmetric l_c, 4 scales."""
        return dataclasses.replace(
            cls(ssim_alpha=0.85, smooth_weight=0.1, scales=4, lr_symmetric=True), **overrides
        )


@dataclass
class LossTerms:
    """Scalar tensors. Unused terms are 0 (e.g. l_r, l_c for basic). total carries the gradient."""

    total: torch.Tensor
    l_l: torch.Tensor
    l_r: torch.Tensor
    l_c: torch.Tensor
    smooth: torch.Tensor

    def to_dict(self) -> dict[str, float]:
        """Detached Python floats (one device sync)."""
        names = [f.name for f in dataclasses.fields(self)]
        values = torch.stack([getattr(self, n).detach().float() for n in names]).tolist()
        return dict(zip(names, values, strict=True))


# ---------------------------------------------------------------------------------------------- term functions
#: the 3x3 window's offsets (row, column) in the order ``F.avg_pool2d``'s CPU kernel sums them (row-major), and
#: the order its backward adds an input pixel's gradient contributions (output pixels row-major: reversed).
_BOX_OFFSETS = tuple((i, j) for i in range(3) for j in range(3))


class _BoxMean3(torch.autograd.Function):
    """``F.avg_pool2d(x, 3, 1)`` as shifted-slice sums: the same float operations in the same order, forward
    and backward, so values and gradients are bit-identical (tested), ~4x faster on the CPU (whose pooling
    kernel adds one pixel at a time; here every add is one vectorised pass over the tensor)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2] - 2, x.shape[-1] - 2
        ctx.in_shape = x.shape
        s = x[..., 0:h, 0:w] + x[..., 0:h, 1:w + 1]
        for i, j in _BOX_OFFSETS[2:]:
            s.add_(x[..., i:i + h, j:j + w])
        return s.div_(9)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        h, w = grad.shape[-2:]
        share = grad / 9
        out = grad.new_zeros(ctx.in_shape)
        for i, j in reversed(_BOX_OFFSETS):
            out[..., i:i + h, j:j + w].add_(share)
        return out


def box_mean3(x: torch.Tensor) -> torch.Tensor:
    """3x3 mean, no padding: (B, C, H, W) -> (B, C, H - 2, W - 2); equal to ``F.avg_pool2d(x, 3, 1)`` bit for
    bit, values and gradients (``_BoxMean3``)."""
    if x.ndim != 4 or min(x.shape[-2:]) < 3:
        raise ValueError(f"x must be (B, C, H, W) with H, W >= 3, got {tuple(x.shape)}")
    return _BoxMean3.apply(x)


def ssim_dissimilarity(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Training SSIM term (1 - SSIM) / 2 in [0, 1], 3x3 average windows, reflection padding.
    x, y: (B, C, H, W) in [0, 1] -> (B, C, H, W)."""
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = box_mean3(x), box_mean3(y)
    var_x = box_mean3(x * x) - mu_x**2
    var_y = box_mean3(y * y) - mu_y**2
    cov = box_mean3(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * cov + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (var_x + var_y + SSIM_C2)
    return ((1 - num / den) / 2).clamp(0, 1)


#: the census transform's window radius (7x7) and the soft ternary's and the distance's constants (UnFlow)
CENSUS_RADIUS = 3
CENSUS_EPS, CENSUS_DIST_EPS = 0.81, 0.1


def census_transform(image: torch.Tensor, radius: int = CENSUS_RADIUS) -> torch.Tensor:
    """Soft ternary census transform (Meister et al., UnFlow, AAAI 2018): for the grey value g (ITU-R 601 weights,
    0-255) of each pixel and of each pixel q of its (2 r + 1)^2 window (border replicated), ``t = (g_q - g) /
    sqrt(0.81 + (g_q - g)^2)``. (B, 3, H, W) in [0, 1] -> (B, (2 r + 1)^2, H, W), window row-major."""
    if image.ndim != 4 or image.shape[1] != 3:
        raise ValueError(f"image must be (B, 3, H, W), got {tuple(image.shape)}")
    b, _, h, w = image.shape
    k = 2 * radius + 1
    wts = image.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    grey = (image * wts).sum(dim=1, keepdim=True) * 255.0
    patches = F.unfold(F.pad(grey, (radius,) * 4, mode="replicate"), k).view(b, k * k, h, w)
    diff = patches - grey
    return diff / torch.sqrt(CENSUS_EPS + diff * diff)


def census_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Soft Hamming distance of the two images' census transforms, per pixel: mean over the window of ``d / (0.1 +
    d)``, ``d`` the squared difference of the ternaries. (B, 3, H, W) x2 -> (B, 1, H, W) in [0, 1); 0 where the
    grey patterns agree, whatever a gain or an offset of one image (up to the soft ternary's saturation)."""
    d = (census_transform(x) - census_transform(y)) ** 2
    return (d / (CENSUS_DIST_EPS + d)).mean(dim=1, keepdim=True)


def appearance_loss(target: torch.Tensor, recon: torch.Tensor, ssim_alpha: float = 0.0,
                    mask: torch.Tensor | None = None, census: float = 0.0) -> torch.Tensor:
    """mean |target - recon| (Eq. 1) when ssim_alpha = 0, else ssim_alpha * mean SSIM term + (1 - ssim_alpha) * L1;
    ``census`` > 0: ``census * mean census_distance + (1 - census) *`` that. target, recon: (B, C, H, W) -> scalar;
    ``mask`` (B, 1, H, W) float in {0, 1}: means over the kept pixels only."""
    def mean(x: torch.Tensor) -> torch.Tensor:
        if mask is None:
            return x.mean()
        return (x * mask).sum() / (mask.sum() * x.shape[1]).clamp_min(1.0)

    l1 = mean((target - recon).abs())
    loss = l1 if ssim_alpha == 0 else ssim_alpha * mean(ssim_dissimilarity(target, recon)) + (1 - ssim_alpha) * l1
    if census > 0:
        loss = census * mean(census_distance(target, recon)) + (1 - census) * loss
    return loss


def visible_masks(disp_left: torch.Tensor, disp_right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 1, H, W) float {0, 1} masks of the pixels each view's match is seen in the other (``occlusion_mask``):
    in the image and confirmed by the other map (``models.occlusion.lr_check``); computed without gradient."""
    with torch.no_grad():
        ok_l, ok_r = lr_check(disp_left, disp_right)  # its landing pixel in view, and the two maps agree
    return ok_l.to(disp_left.dtype), ok_r.to(disp_left.dtype)


def lr_consistency(disp_left: torch.Tensor, disp_right: torch.Tensor) -> torch.Tensor:
    """Eq. 3 in our sign convention: mean |D_l(x, y) - D_r(x - D_l(x, y), y)|. (B, 1, H, W) x2 -> scalar, px."""
    return (disp_left - warp_horizontal(disp_right, disp_left, -1)).abs().mean()


def lr_consistency_right(disp_left: torch.Tensor, disp_right: torch.Tensor) -> torch.Tensor:
    """The mirrored term: mean |D_r(x, y) - D_l(x + D_r(x, y), y)|. (B, 1, H, W) x2 -> scalar, px."""
    return (disp_right - warp_horizontal(disp_left, disp_right, +1)).abs().mean()


def edge_aware_smoothness(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """mean |d_x d*| exp(-mean_c |d_x I|) + mean |d_y d*| exp(-mean_c |d_y I|), d* = disp / mean(disp) per image.
    disp: (B, 1, H, W) px; image: (B, C, H, W) -> scalar."""
    d = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    dx_d = (d[..., :, 1:] - d[..., :, :-1]).abs()
    dy_d = (d[..., 1:, :] - d[..., :-1, :]).abs()
    dx_i = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    dy_i = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx_d * torch.exp(-dx_i)).mean() + (dy_d * torch.exp(-dy_i)).mean()


def proxy_loss(disp_left: torch.Tensor, disp_right: torch.Tensor | None, proxy: torch.Tensor) -> torch.Tensor:
    """Proxy-label term (Tonioni et al., "Unsupervised Adaptation for Deep Stereo", ICCV 2017): the mean L1
    distance, as a fraction of the image width, between the network's maps and a classical matcher's maps
    where the matcher is confident (finite entries of ``proxy``; NaN marks a pixel without a label).
    disp_left, disp_right: (B, 1, H, W) px (``disp_right`` None: the left map alone, ``proxy[:, :1]``);
    proxy: (B, 2, H, W) px, channel 0 the left view's labels, 1 the right view's -> scalar, the mean over the
    views used of each view's mean over its labelled pixels (0 for a view without any). In float32."""
    maps = [disp_left] if disp_right is None else [disp_left, disp_right]
    if proxy.ndim != 4 or proxy.shape[1] != 2 or proxy.shape[0] != disp_left.shape[0] \
            or proxy.shape[2:] != disp_left.shape[2:]:
        raise ValueError(f"proxy must be (B, 2, H, W) = {(disp_left.shape[0], 2, *disp_left.shape[2:])}, "
                         f"got {tuple(proxy.shape)}")
    total = disp_left.new_zeros((), dtype=torch.float32)
    for c, d in enumerate(maps):
        p = proxy[:, c:c + 1].float()
        labelled = torch.isfinite(p)
        n = labelled.sum()
        diff = torch.where(labelled, d.float() - torch.nan_to_num(p), torch.zeros_like(p)).abs().sum()
        total = total + torch.where(n > 0, diff / n.clamp(min=1), torch.zeros_like(diff))
    return total / (len(maps) * disp_left.shape[-1])


# ---------------------------------------------------------------------------------------------- total loss
def _check(left, right, out: StereoOutput, cfg: LossConfig, arch: str) -> None:
    if arch not in ARCHS:
        raise ValueError(f"arch must be one of {ARCHS}, got {arch!r}")
    if left.ndim != 4 or left.shape != right.shape:
        raise ValueError(
            f"left and right must be (B, C, H, W) of one shape, got {tuple(left.shape)} and {tuple(right.shape)}"
        )
    b, _, h, w = left.shape
    maps = [("disp_left", out.disp_left)]
    if arch in TWO_MAPS:
        if out.disp_right is None:
            raise ValueError(f"{arch} loss needs out.disp_right, got None")
        maps.append(("disp_right", out.disp_right))
    for name, d in maps:
        if tuple(d.shape) != (b, 1, h, w):
            raise ValueError(f"{name} must be (B, 1, H, W) = {(b, 1, h, w)}, got {tuple(d.shape)}")
    f = 2 ** (cfg.scales - 1)
    if h % f or w % f or h // f < 2 or w // f < 2:
        raise ValueError(f"scales={cfg.scales} needs H and W divisible by {f} (>= 2 px at the coarsest), "
                         f"got shape {tuple(left.shape)}")


def stereo_loss(
    left: torch.Tensor, right: torch.Tensor, out: StereoOutput, cfg: LossConfig, arch: str
) -> LossTerms:
    """Loss for one batch. left, right: (B, 3, H, W) in [0, 1]; out: the network's ``StereoOutput`` (px);
    arch: "basic" (Eq. 1: l_l, + smoothness) or "siamese" / "match" (Eq. 2, both maps). Returns ``LossTerms`` of
    scalar tensors."""
    _check(left, right, out, cfg, arch)
    siamese = arch in TWO_MAPS
    with torch.autocast(device_type=left.device.type, enabled=False):
        left, right = left.float(), right.float()
        d_l = out.disp_left.float()
        d_r = out.disp_right.float() if siamese else None
        zero = left.new_zeros(())
        l_l, l_r, l_c, smooth = zero, zero, zero, zero
        masks = visible_masks(d_l, d_r) if siamese and cfg.occlusion_mask else (None, None)
        for s in range(cfg.scales):
            f = 2**s
            if f > 1:  # images and disparities of a 1/f-size pair; disparity in pixels of that size
                il, ir = F.avg_pool2d(left, f), F.avg_pool2d(right, f)
                dl = F.avg_pool2d(d_l, f) / f
                dr = F.avg_pool2d(d_r, f) / f if siamese else None
                m_l, m_r = (None if m is None else -F.max_pool2d(-m, f) for m in masks)
            else:
                il, ir, dl, dr = left, right, d_l, d_r
                m_l, m_r = masks
            l_l = l_l + appearance_loss(il, reconstruct_left(ir, dl), cfg.ssim_alpha, m_l, cfg.census)
            if cfg.smooth_weight > 0:
                sm = edge_aware_smoothness(dl, il)
                if siamese:
                    sm = 0.5 * (sm + edge_aware_smoothness(dr, ir))
                smooth = smooth + sm / f
            if siamese:
                l_r = l_r + appearance_loss(ir, reconstruct_right(il, dr), cfg.ssim_alpha, m_r, cfg.census)
                lc = lr_consistency(dl, dr)
                if cfg.lr_symmetric:
                    lc = 0.5 * (lc + lr_consistency_right(dl, dr))
                l_c = l_c + lc * f  # in full-resolution pixels
        n = cfg.scales
        l_l, l_r, l_c, smooth = l_l / n, l_r / n, l_c / n, smooth / n
        if siamese:
            unit = 1.0 / left.shape[-1] if cfg.lc_units == "width" else 1.0
            total = cfg.alpha_l * l_l + cfg.alpha_r * l_r + cfg.alpha_c * unit * l_c
        else:
            total = l_l
        if cfg.smooth_weight > 0:
            total = total + cfg.smooth_weight * smooth
    return LossTerms(total=total, l_l=l_l, l_r=l_r, l_c=l_c, smooth=smooth)


__all__ = [
    "LossConfig", "LossTerms", "stereo_loss", "appearance_loss", "census_transform", "census_distance", "visible_masks", "ssim_dissimilarity", "box_mean3", "lr_consistency",
    "lr_consistency_right", "edge_aware_smoothness", "proxy_loss",
]
