"""Sub-pixel refinement of disparity maps by their own image pair: OpenCV's variational refinement.

``cv2.VariationalRefinement`` (the refinement stage of OpenCV's DIS optical flow: brightness and gradient
constancy with a smoothness term, fixed-point iterations of the linearised Euler-Lagrange equations, solved by
SOR) is started from a network's map and moves it towards the images' photometric optimum nearby; it cannot find
a match far from where it starts, so the network's map decides which surface a pixel belongs to. One call
linearises once and goes only part of the way, so the solver is called ``WARPS`` times, each re-warping by the
flow so far (``FIXED_POINT_ITERATIONS`` each); the vertical flow is estimated throughout and dropped at the end.
``settings()`` is what the infer and eval cache keys hold of it (callers set it through
``models.scoring.PostprocessConfig``).

After the solver, one pass of neighbour propagation (``propagate``, PatchMatch's spatial step): every pixel
takes, of its own and its 8 neighbours' disparities, the one whose 3x3-averaged photometric error is smallest,
so that depth edges the solver's smoothness blurred snap to one of the surfaces beside them. Both were chosen on
the validation recordings (docs/experiments.md, "Variational refinement", "Neighbour propagation").

Conventions as in ``models.warp`` and ``models.occlusion``: disparities positive, in pixels; a left pixel x is
seen in the right view at ``x - D_l(x)``, a right pixel x in the left view at ``x + D_r(x)``. The left map is
refined as the horizontal flow ``-D_l`` from the left image to the right one, the right map as ``+D_r`` from
the right image to the left one. OpenCV's default weights are kept (``alpha`` 20, ``delta`` 5, ``gamma`` 10);
images are converted to 8-bit grey (``cv2.COLOR_RGB2GRAY``) as the solver requires. The solver runs on the CPU,
frame by frame, whatever device the maps are on, the maps of a batch side by side in a pool of threads (one per
core; OpenCV releases the GIL); its result does not depend on OpenCV's thread count or the pool's.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from models.warp import warp_horizontal

#: solver calls (each re-warps by the flow so far) and fixed-point iterations per call (OpenCV's default: 5);
#: chosen on the validation recordings (docs/experiments.md, "Refinement schedule"): many short calls reach further
#: than few long ones for the same work.
WARPS = 24
FIXED_POINT_ITERATIONS = 2
MAX_WARPS = 50
#: the neighbour propagation after the solver (``propagate``): candidates from a (2 r + 1)^2 neighbourhood, the
#: photometric error averaged over a ``PROPAGATE_WINDOW``^2 window; chosen on the validation recordings
#: (docs/experiments.md, "Neighbour propagation").
PROPAGATE_RADIUS = 1
PROPAGATE_WINDOW = 3


def grey_u8(images: torch.Tensor) -> np.ndarray:
    """(B, 3, H, W) RGB float in [0, 1] (any device) -> (B, H, W) uint8 grey on the CPU: the 8-bit pixels
    (``round(255 x)``, exact for images that were 8-bit) through ``cv2.cvtColor(..., COLOR_RGB2GRAY)``."""
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
    u8 = (images.float().clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
    return np.stack([cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2GRAY) for im in u8])


def settings(warps: int = WARPS, iterations: int = FIXED_POINT_ITERATIONS) -> dict | bool:
    """The refinement's settings of ``warps`` solver calls, for cache keys and reports (OpenCV's weights read
    from the solver); False for 0 calls."""
    if not warps:
        return False
    v = _solver(iterations)
    return {"method": "cv2.VariationalRefinement", "opencv": cv2.__version__, "warps": int(warps),
            "iterations": int(iterations), "alpha": v.getAlpha(), "delta": v.getDelta(), "gamma": v.getGamma(),
            "sor_iterations": v.getSorIterations(), "omega": round(v.getOmega(), 6),
            "propagate": {"radius": PROPAGATE_RADIUS, "window": PROPAGATE_WINDOW}}


def _cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _solver(iterations: int) -> cv2.VariationalRefinement:
    v = cv2.VariationalRefinement_create()
    v.setFixedPointIterations(int(iterations))
    return v


def refine_flow(src: np.ndarray, dst: np.ndarray, flow_x: np.ndarray, warps: int = WARPS,
                iterations: int = FIXED_POINT_ITERATIONS) -> np.ndarray:
    """Refine a horizontal flow ``flow_x`` (H, W) float so that ``src(x, y) ~ dst(x + flow_x, y)``: ``warps``
    solver calls of ``iterations`` fixed-point iterations each.

    src, dst: (H, W) uint8 grey. Returns (H, W) float32 (a new array; the vertical flow is dropped)."""
    if src.shape != dst.shape or src.shape != flow_x.shape or src.ndim != 2:
        raise ValueError(f"src, dst and flow_x must be (H, W) of one shape, got {src.shape}, {dst.shape}, "
                         f"{flow_x.shape}")
    if src.dtype != np.uint8 or dst.dtype != np.uint8:
        raise ValueError(f"src and dst must be uint8, got {src.dtype} and {dst.dtype}")
    u = np.array(flow_x, np.float32, copy=True)
    v = np.zeros_like(u)
    solver = _solver(iterations)
    for _ in range(warps):
        solver.calcUV(src, dst, u, v)
    return u


def _inside(n: int, p: int) -> torch.Tensor:
    """How many of the positions ``i - p .. i + p`` lie in ``[0, n)``, for each ``i`` of ``n``: (n,) int64."""
    i = torch.arange(n)
    return (i + p).clamp(max=n - 1) - (i - p).clamp(min=0) + 1


def box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    """The mean of each pixel's ``window x window`` box over the pixels inside the image: (B, C, H, W) -> same.
    Bit for bit ``F.avg_pool2d(x, window, 1, window // 2, count_include_pad=False)`` on the CPU (the same sums in
    the same order, each divided by its box's pixel count), about 4.5x faster there ((8, 9, 96, 192): 1.3 against 6.1 ms)."""
    p, (h, w) = window // 2, x.shape[-2:]
    padded = F.pad(x, (p, p, p, p))
    total = torch.zeros_like(x)
    for i in range(window):
        for j in range(window):
            total += padded[..., i:i + h, j:j + w]
    return total / (_inside(h, p)[:, None] * _inside(w, p)[None, :]).to(device=x.device, dtype=x.dtype)


def propagate(disp: torch.Tensor, src: torch.Tensor, ref: torch.Tensor, sign: int, radius: int = PROPAGATE_RADIUS,
              window: int = PROPAGATE_WINDOW) -> torch.Tensor:
    """Neighbour propagation (PatchMatch's spatial step, once): every pixel takes, of the disparities of its
    ``(2 radius + 1)^2`` neighbourhood (its own among them; the border replicated), the one whose photometric
    error ``mean_c |src - warp(ref, d)|``, averaged over a ``window x window`` box around the pixel, is smallest
    (ties: the first in row-major order). A smooth map's blurred depth edge thus snaps to one of the surfaces
    beside it, and a pixel whose neighbour explains the images better takes that neighbour's value.

    Args:
        disp: (B, 1, H, W) disparity of the view ``src`` in pixels.
        src, ref: (B, C, H, W) float images: the map's own view and the other one.
        sign: ``-1`` for a left map (``src`` = left, seen in ``ref`` = right at ``x - D``), ``+1`` for a right one.
    Returns:
        (B, 1, H, W) in ``disp``'s dtype, each value one of the input's.
    """
    if disp.ndim != 4 or disp.shape[1] != 1 or src.shape != ref.shape or src.ndim != 4 \
            or src.shape[0] != disp.shape[0] or src.shape[2:] != disp.shape[2:]:
        raise ValueError(f"disp must be (B, 1, H, W) and src, ref (B, C, H, W) of its size, got "
                         f"{tuple(disp.shape)}, {tuple(src.shape)}, {tuple(ref.shape)}")
    if radius < 1 or window < 1 or window % 2 == 0:
        raise ValueError(f"radius must be >= 1 and window odd and >= 1, got radius {radius}, window {window}")
    h, w = disp.shape[-2:]
    k = 2 * radius + 1
    d = disp.float()
    padded = F.pad(d, (radius, radius, radius, radius), mode="replicate")
    cands = [padded[..., i:i + h, j:j + w] for i in range(k) for j in range(k)]  # k^2 x (B, 1, H, W)
    src, ref = src.float(), ref.float()
    errors = torch.cat([(src - warp_horizontal(ref, c, sign)).abs().mean(1, keepdim=True) for c in cands], dim=1)
    costs = box_mean(errors, window)  # (B, k^2, H, W)
    # the first smallest cost (argmin's rule, NaN counting as smallest) as a running minimum: an argmin over the
    # candidate dimension is several times slower on the CPU
    best, best_cost = cands[0], costs[:, :1]
    for n in range(1, len(cands)):
        cost = costs[:, n:n + 1]
        better = (cost < best_cost) | (cost.isnan() & ~best_cost.isnan())
        best_cost, best = torch.where(better, cost, best_cost), torch.where(better, cands[n], best)
    return best.to(disp.dtype)


def refine_maps(left: torch.Tensor, right: torch.Tensor, disp_left: torch.Tensor, disp_right: torch.Tensor,
                warps: int = WARPS, iterations: int = FIXED_POINT_ITERATIONS, *, propagation: bool = True
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Both maps refined on their images (module doc), then (``propagation``) the neighbour propagation (``propagate``);
    disparities kept >= 0.

    Args:
        left, right: (B, 3, H, W) float images in [0, 1].
        disp_left, disp_right: (B, 1, H, W) disparities in pixels.
    Returns:
        ``(D_l, D_r)`` refined, (B, 1, H, W), on the maps' device and in their dtype.
    """
    if disp_left.shape != disp_right.shape or disp_left.ndim != 4 or disp_left.shape[1] != 1:
        raise ValueError(f"disparities must be (B, 1, H, W) of one shape, got {tuple(disp_left.shape)} and "
                         f"{tuple(disp_right.shape)}")
    if left.shape != right.shape or left.shape[0] != disp_left.shape[0] or left.shape[2:] != disp_left.shape[2:]:
        raise ValueError(f"images {tuple(left.shape)}, {tuple(right.shape)} do not match the disparities "
                         f"{tuple(disp_left.shape)}")
    gl, gr = grey_u8(left), grey_u8(right)
    dl = disp_left[:, 0].float().cpu().numpy()
    dr = disp_right[:, 0].float().cpu().numpy()
    b = len(gl)
    jobs = [(gl[i], gr[i], -dl[i]) for i in range(b)] + [(gr[i], gl[i], dr[i]) for i in range(b)]

    def run(job):
        return refine_flow(*job, warps, iterations)

    with ThreadPoolExecutor(max(1, min(len(jobs), _cores()))) as pool:
        flows = list(pool.map(run, jobs))
    out_l, out_r = -np.stack(flows[:b]), np.stack(flows[b:])

    def back(a: np.ndarray, like: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(np.maximum(a, 0.0)[:, None]).to(device=like.device, dtype=like.dtype)

    ref_l, ref_r = back(out_l, disp_left), back(out_r, disp_right)
    if not propagation:
        return ref_l, ref_r
    imgs = left.to(ref_l.device), right.to(ref_l.device)
    return propagate(ref_l, imgs[0], imgs[1], -1), propagate(ref_r, imgs[1], imgs[0], +1)


__all__ = ["WARPS", "FIXED_POINT_ITERATIONS", "MAX_WARPS", "PROPAGATE_RADIUS", "PROPAGATE_WINDOW",
           "settings", "grey_u8", "refine_flow", "refine_maps", "propagate", "box_mean"]
