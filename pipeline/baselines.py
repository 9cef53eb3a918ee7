"""Classical stereo matchers for the Table 2 comparison: ELAS (libelas via ``pyelas``), OpenCV SGBM and BM.

Each matcher is a callable ``matcher(left, right) -> (disp_left, disp_right)``: ``left, right`` rectified RGB
uint8 ``(H, W, 3)`` at the evaluation resolution, disparities float32 ``(H, W)`` in pixels of that resolution,
positive, in the siamdepth convention (a left pixel x is seen in the right view at ``x - D_l``, a right pixel x
in the left view at ``x + D_r``; see ``models.warp``). ``matcher.compute(left, right) -> StereoResult`` also
gives the masks of the pixels each matcher actually estimated (``valid_*``), before filling.

Pipeline shared by all three (``Matcher.compute``):

1. Left disparity: match ``(I_l, I_r)``. Right disparity: match the MIRRORED pair ``(flip(I_r), flip(I_l))``
   (a mirrored right view looks like a left view with the same positive disparities) and mirror the result
   back. ELAS returns both maps itself.
2. Validity: the matcher's own invalid marks (OpenCV: below ``minDisparity`` in its x16 fixed point; ELAS:
   negative) AND a left-right consistency check, ``|D_l(x) - D_r(x - D_l(x))| <= 1`` px (and symmetrically).
3. Fill (so that every pixel can be reconstructed by the warp): each invalid pixel takes the nearer-in-depth
   BACKGROUND value of the two nearest valid pixels on its row, i.e. ``min(left neighbour, right neighbour)``
   (occlusions belong to the farther surface; Hirschmueller 2008), or the only one there is. Rows without
   any valid pixel are then filled the same way along their column; a map with no valid pixel at all is 0.

Settings (``SGBMParams``): ``numDisparities`` = the networks' bound ``max_disp * W`` (0.3 W) rounded up to a
multiple of 16 (64 at 192 px), ``minDisparity`` 0, ``blockSize`` 5, ``P1 = 8 * 3 * bs^2``,
``P2 = 32 * 3 * bs^2``, ``uniquenessRatio`` 10, ``speckleWindowSize`` ~ (W*H)/256 (72 at 192x96),
``speckleRange`` 2, ``preFilterCap`` 63, ``disp12MaxDiff`` off (our own LR check does it, on both maps),
``MODE_SGBM_3WAY``. OpenCV leaves the ``numDisparities`` leftmost columns unmatched; the images are padded on the
left by that many replicated columns so that those pixels are matched wherever their match is in view.
BM runs on grayscale with ``blockSize`` 7, ``textureThreshold`` 10, ``uniquenessRatio`` 15, the same range,
padding and speckle filter. ELAS uses libelas' robotics preset with ``disp_max`` = the same range, both maps
post-processed (``postprocess_only_left = False``), images padded to a width multiple of 16 (its SSE filters),
``grid_size`` reduced below 20 on images under 41 px a side (libelas overruns its support grid otherwise).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from models import occlusion
from models.stereo import StereoOutput

MAX_DISP_FRACTION = 0.3  # the networks' default bound (models.stereo.StereoNetConfig.max_disp)
LR_TOLERANCE = occlusion.LR_TOLERANCE  # px
CLASSICAL = ("ELAS", "SGBM", "BM")


class BaselineUnavailable(RuntimeError):
    """A baseline whose package is missing (e.g. ``pyelas`` did not build)."""


@dataclass
class StereoResult:
    """disp_left, disp_right: (H, W) float32 px, filled; valid_left, valid_right: (H, W) bool, before filling."""

    disp_left: np.ndarray
    disp_right: np.ndarray
    valid_left: np.ndarray
    valid_right: np.ndarray


def default_num_disparities(width: int, max_disp: float = MAX_DISP_FRACTION) -> int:
    """``max_disp * width`` rounded up to a multiple of 16 (OpenCV's requirement), at least 16."""
    return max(16, 16 * math.ceil(max_disp * width / 16))


def _check_pair(left: np.ndarray, right: np.ndarray) -> None:
    for name, im in (("left", left), ("right", right)):
        if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            raise ValueError(f"{name} must be (H, W, 3) uint8, got {im.shape} {im.dtype}")
    if left.shape != right.shape:
        raise ValueError(f"left and right differ in shape: {left.shape} vs {right.shape}")


# ----------------------------------------------------------------------------------------------
# left-right check and fill (pure functions)


def lr_consistency(disp_left: np.ndarray, disp_right: np.ndarray, valid_left: np.ndarray,
                   valid_right: np.ndarray, tol: float = LR_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """``models.occlusion.lr_check`` on (H, W) numpy maps (in float64): a left pixel x with ``D_l`` lands on the
    right pixel ``round(x - D_l)``, which must be valid, in view, and have ``|D_r - D_l| <= tol``; likewise a
    right pixel x lands on the left pixel ``round(x + D_r)``. Returns the new (valid_left, valid_right)."""
    v_l, v_r = occlusion.lr_check(_f64(disp_left), _f64(disp_right), _bool(valid_left), _bool(valid_right), tol)
    return v_l.numpy(), v_r.numpy()


def fill_invalid(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill every invalid pixel (see the module docstring; ``models.occlusion.fill_background``): background side
    along the row, then along the column for rows without a valid pixel, then 0.
    ``disp, valid: (H, W)`` -> float32 (H, W), all finite."""
    out = occlusion.fill_background(_f64(disp), _bool(valid))
    return out.numpy().astype(np.float32)


def _f64(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.array(a, np.float64))


def _bool(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, bool))


# ----------------------------------------------------------------------------------------------
# matchers


class Matcher:
    """Base class: subclasses implement ``_match_left(left, right) -> (disp, valid)`` for the left view."""

    name = "?"

    def __init__(self, num_disparities: int):
        if num_disparities < 16 or num_disparities % 16:
            raise ValueError(f"num_disparities must be a positive multiple of 16, got {num_disparities}")
        self.num_disparities = int(num_disparities)

    def _match_left(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _match_both(self, left, right):
        d_l, v_l = self._match_left(left, right)
        d_rm, v_rm = self._match_left(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))
        return d_l, v_l, np.ascontiguousarray(d_rm[:, ::-1]), np.ascontiguousarray(v_rm[:, ::-1])

    def confident(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(disp_left, valid_left, disp_right, valid_right)``: both maps as matched, not filled, with the
        masks of the pixels the matcher estimated and the left-right check kept."""
        _check_pair(left, right)
        d_l, v_l, d_r, v_r = self._match_both(left, right)
        v_l, v_r = lr_consistency(d_l, d_r, v_l, v_r)
        return d_l, v_l, d_r, v_r

    def compute(self, left: np.ndarray, right: np.ndarray) -> StereoResult:
        """Both disparity maps, LR-checked and filled, with the pre-fill validity masks."""
        d_l, v_l, d_r, v_r = self.confident(left, right)
        return StereoResult(fill_invalid(d_l, v_l), fill_invalid(d_r, v_r), v_l, v_r)

    def __call__(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.compute(left, right)
        return r.disp_left, r.disp_right

    def settings(self) -> dict:
        return {"num_disparities": self.num_disparities}


def _opencv_disparity(matcher, left: np.ndarray, right: np.ndarray, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Run an OpenCV matcher on left-padded images; x16 fixed point -> float px; invalid = below minDisparity."""
    if pad:
        left = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        right = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    raw = matcher.compute(left, right)[:, pad:]  # int16, disparity * 16; (minDisparity - 1) * 16 = invalid
    valid = raw >= matcher.getMinDisparity() * 16
    return raw.astype(np.float32) / 16.0, valid


@dataclass(frozen=True)
class SGBMParams:
    block_size: int = 5
    uniqueness_ratio: int = 10
    speckle_window: int | None = None  # None: ~ W*H / 256
    speckle_range: int = 2
    pre_filter_cap: int = 63
    mode: int = cv2.STEREO_SGBM_MODE_SGBM_3WAY


class SGBM(Matcher):
    """OpenCV ``StereoSGBM`` on RGB (see the module docstring for the settings)."""

    name = "SGBM"

    def __init__(self, num_disparities: int, image_size: tuple[int, int], params: SGBMParams = SGBMParams()):
        super().__init__(num_disparities)
        w, h = image_size
        self.params = params
        bs = params.block_size
        self.speckle_window = params.speckle_window if params.speckle_window is not None else max(w * h // 256, 4)
        self.sgbm = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=self.num_disparities, blockSize=bs,
            P1=8 * 3 * bs * bs, P2=32 * 3 * bs * bs, disp12MaxDiff=-1, preFilterCap=params.pre_filter_cap,
            uniquenessRatio=params.uniqueness_ratio, speckleWindowSize=self.speckle_window,
            speckleRange=params.speckle_range, mode=params.mode)

    def _match_left(self, left, right):
        return _opencv_disparity(self.sgbm, left, right, self.num_disparities)

    def settings(self) -> dict:
        bs = self.params.block_size
        return {"num_disparities": self.num_disparities, "block_size": bs, "P1": 8 * 3 * bs * bs,
                "P2": 32 * 3 * bs * bs, "uniqueness_ratio": self.params.uniqueness_ratio,
                "speckle_window": self.speckle_window, "speckle_range": self.params.speckle_range,
                "pre_filter_cap": self.params.pre_filter_cap, "mode": "SGBM_3WAY"
                if self.params.mode == cv2.STEREO_SGBM_MODE_SGBM_3WAY else int(self.params.mode),
                "left_pad": self.num_disparities, "lr_tolerance_px": LR_TOLERANCE, "fill": "row background"}


class BM(Matcher):
    """OpenCV ``StereoBM`` on grayscale."""

    name = "BM"

    def __init__(self, num_disparities: int, image_size: tuple[int, int], block_size: int = 7,
                 texture_threshold: int = 10, uniqueness_ratio: int = 15):
        super().__init__(num_disparities)
        w, h = image_size
        self.block_size, self.texture_threshold, self.uniqueness_ratio = block_size, texture_threshold, \
            uniqueness_ratio
        self.speckle_window = max(w * h // 256, 4)
        bm = cv2.StereoBM_create(numDisparities=self.num_disparities, blockSize=block_size)
        bm.setTextureThreshold(texture_threshold)
        bm.setUniquenessRatio(uniqueness_ratio)
        bm.setSpeckleWindowSize(self.speckle_window)
        bm.setSpeckleRange(2)
        bm.setDisp12MaxDiff(-1)
        self.bm = bm

    def _match_left(self, left, right):
        gl, gr = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (left, right))
        return _opencv_disparity(self.bm, gl, gr, self.num_disparities)

    def settings(self) -> dict:
        return {"num_disparities": self.num_disparities, "block_size": self.block_size,
                "texture_threshold": self.texture_threshold, "uniqueness_ratio": self.uniqueness_ratio,
                "speckle_window": self.speckle_window, "speckle_range": 2, "left_pad": self.num_disparities,
                "lr_tolerance_px": LR_TOLERANCE, "fill": "row background"}


def _import_elas():
    """The ``elas`` module of ``pyelas`` (raises ImportError when it is not installed)."""
    # lazy: pyelas is optional (no ELAS row without it)
    import elas

    return elas


def elas_status() -> str | None:
    """None when ELAS can run, else why not (one line)."""
    try:
        _import_elas()
    except ImportError as e:
        return f"pyelas is not installed ({e.__class__.__name__}: {e}); see the README for its install line"
    return None


class ELAS(Matcher):
    """libelas (Geiger et al. 2010) through ``pyelas``: robotics preset, both maps post-processed."""

    name = "ELAS"

    def __init__(self, num_disparities: int, image_size: tuple[int, int]):
        super().__init__(num_disparities)
        try:
            elas = _import_elas()
        except ImportError as e:
            raise BaselineUnavailable(elas_status() or str(e)) from None
        self.elas = elas.Elas()
        self.elas.set_preset(elas.PRESET_ROBOTICS)
        self.elas.disp_min = 0
        self.elas.disp_max = self.num_disparities
        self.elas.postprocess_only_left = False
        # libelas' 3x3 diffusion of its support grid needs >= 3 grid cells per side (ceil(side / grid_size)),
        # else it reads past its buffer and crashes: shrink the grid on small images (20 at 192x96).
        w, h = image_size
        self.grid_size = max(1, min(int(self.elas.grid_size), (min(w, h) - 1) // 2))
        self.elas.grid_size = self.grid_size
        self.image_size = (w, h)

    def _match_both(self, left, right):
        h, w = left.shape[:2]
        if (w, h) != self.image_size:
            raise ValueError(f"ELAS was set up for {self.image_size[0]}x{self.image_size[1]} images, got {w}x{h}")
        pad = (-w) % 16
        gl, gr = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (left, right))
        if pad:
            gl, gr = (cv2.copyMakeBorder(g, 0, 0, 0, pad, cv2.BORDER_REPLICATE) for g in (gl, gr))
        d_l, d_r = self.elas.process(np.ascontiguousarray(gl), np.ascontiguousarray(gr))
        d_l, d_r = np.asarray(d_l, np.float32)[:, :w], np.asarray(d_r, np.float32)[:, :w]
        return d_l, d_l >= 0, d_r, d_r >= 0  # libelas marks invalid pixels with -10

    def settings(self) -> dict:
        return {"num_disparities": self.num_disparities, "preset": "robotics", "postprocess_only_left": False,
                "grid_size": self.grid_size,
                "lr_tolerance_px": LR_TOLERANCE, "fill": "row background"}


def make_matcher(name: str, image_size: tuple[int, int], num_disparities: int | None = None) -> Matcher:
    """``"ELAS" | "SGBM" | "BM"`` at ``image_size = (W, H)``; ``BaselineUnavailable`` if ELAS is missing."""
    nd = num_disparities or default_num_disparities(image_size[0])
    if name == "SGBM":
        return SGBM(nd, image_size)
    if name == "BM":
        return BM(nd, image_size)
    if name == "ELAS":
        return ELAS(nd, image_size)
    raise ValueError(f"unknown matcher '{name}' (one of {', '.join(CLASSICAL)})")


# ----------------------------------------------------------------------------------------------
# a matcher behind a network's interface (``siamdepth infer --method``)

#: what a classical row in ``infer`` is keyed on besides its name and size (bump when the settings above change)
MATCHER_VERSION = 1


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """(B, 3, H, W) float in [0, 1] -> (B, H, W, 3) uint8 (exact for images that were uint8 / 255)."""
    return (images.float() * 255.0).round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()


class MatcherNet(torch.nn.Module):
    """A classical matcher with a network's ``predict(left, right)``: (B, 3, H, W) float in [0, 1] -> a
    ``models.stereo.StereoOutput`` of both maps (B, 1, H, W) float32, left-right checked and filled exactly as
    ``Matcher.compute`` (Table 2's rows); one matcher per image size, made on first use."""

    def __init__(self, name: str):
        super().__init__()
        if name not in CLASSICAL:
            raise ValueError(f"unknown matcher '{name}' (one of {', '.join(CLASSICAL)})")
        self.name = name
        self._matchers: dict[tuple[int, int], Matcher] = {}

    def __getstate__(self) -> dict:  # OpenCV's matchers do not pickle (Ray tasks): remade where used
        return {**self.__dict__, "_matchers": {}}

    def matcher(self, size: tuple[int, int]) -> Matcher:
        if size not in self._matchers:
            self._matchers[size] = make_matcher(self.name, size)
        return self._matchers[size]

    def predict(self, left: torch.Tensor, right: torch.Tensor):
        h, w = left.shape[-2:]
        m = self.matcher((w, h))
        res = [m.compute(a, b) for a, b in zip(to_uint8(left), to_uint8(right), strict=True)]
        d_l, d_r = (torch.from_numpy(np.stack([getattr(r, k) for r in res]))[:, None].to(left.device)
                    for k in ("disp_left", "disp_right"))
        return StereoOutput(d_l, d_r)


__all__ = ["MATCHER_VERSION", "MatcherNet", "to_uint8", "CLASSICAL", "BaselineUnavailable", "StereoResult", "default_num_disparities", "lr_consistency",
           "fill_invalid", "Matcher", "SGBM", "SGBMParams", "BM", "ELAS", "elas_status", "make_matcher"]
