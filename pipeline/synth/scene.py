"""The scene of one recording: what all its frames share.

Calibration and rectification, the canvas of rig-frame rays (both views are ray cast in the rectified
frame on a canvas with a margin around the ``W x H`` image), the raw-pixel -> canvas maps and vignetting,
the rig path, and the world grids: static height, deformation fields and albedo texture.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.io import calib
from pipeline.io.calib import StereoCalibration
from pipeline.synth import effects
from pipeline.synth.params import TISSUE_DEPTH_MM, SceneParams, _rodrigues

_DEFORM_COARSE = 4  # deformation fields live on a grid this many times coarser


@dataclass
class Scene:
    params: SceneParams
    calib: StereoCalibration
    rect: calib.Rectification
    f: float  # rectified focal length (px)
    cx: float
    cy: float
    baseline: float  # mm, right camera at (+baseline, 0, 0) of the rectified frame
    x0: int  # canvas pixel (0, 0) = rectified pixel (x0, y0); x0, y0 <= 0
    y0: int
    dx: np.ndarray  # (Hc, Wc) rig-frame ray direction (dx, dy, 1) of every canvas pixel
    dy: np.ndarray
    raw_maps: list  # per view: (map_x, map_y) float32 (H, W): raw pixel -> canvas position
    vignette: list  # per view: (H, W, 1) float32
    grid_origin: tuple[float, float]  # world (X, Y) of grid cell (0, 0), mm
    res_geo: float  # mm per geometry cell
    res_tex: float  # mm per texture cell
    h0: np.ndarray  # (Ny, Nx) static height (mm)
    g0: np.ndarray  # (Ny, Nx, 2) its gradient (dh/dX, dh/dY)
    deform: np.ndarray  # (4, Ny/q, Nx/q, 3): coarse deformation fields (value, d/dX, d/dY), see _deform_coeffs
    hb: float = 0.0  # bound of |h| (mm)
    texture: np.ndarray | None = field(default=None, repr=False)  # (Nty, Ntx, 4): linear RGB albedo, ks
    smoke: np.ndarray | None = field(default=None, repr=False)  # (2, N, N) drifting noise tiles of the haze
    smoke_threshold: float = 0.0  # density = soft threshold of their mean at this value (sets the coverage)

    @property
    def size(self) -> tuple[int, int]:
        return self.params.size

    @property
    def canvas_size(self) -> tuple[int, int]:
        return self.dx.shape[1], self.dx.shape[0]


def _calibration(p: SceneParams) -> StereoCalibration:
    c = p.camera
    return StereoCalibration(np.array(c["K1"]), np.array(c["D1"]), np.array(c["K2"]), np.array(c["D2"]),
                             np.array(c["R"]), np.array(c["T"]), tuple(p.size))


def _undistort(pts, K, D, R, P) -> np.ndarray:
    """``cv2.undistortPoints`` iterated to convergence (its default stops after 5 iterations)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
        return cv2.undistortPointsIter(pts, K, D, R, P, crit)
    return cv2.undistortPoints(pts, K, D, R=R, P=P, criteria=crit)


def _raw_to_rect(K, D, R, P, size) -> tuple[np.ndarray, np.ndarray] | None:
    """Rectified position of every raw pixel, (H, W) x and y; None if the inverse distortion is not exact."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u, v], -1).reshape(-1, 1, 2)
    und = _undistort(pts, K, D, R, P).reshape(h, w, 2)
    # check: distorting back must land on the raw pixel
    norm = _undistort(pts, K, D, None, None)
    back = cv2.projectPoints(cv2.convertPointsToHomogeneous(norm).reshape(-1, 3), np.zeros(3), np.zeros(3), K, D)[0]
    if np.abs(back.reshape(h, w, 2) - np.stack([u, v], -1)).max() > 1e-3:
        return None
    return und[..., 0], und[..., 1]


def _sum_sines(d: dict, t: float) -> float:
    return float(sum(a * np.sin(2 * np.pi * f * t + ph)
                     for a, f, ph in zip(d["amp"], d["freq"], d["phase"], strict=True)))


def rig_pose(p: SceneParams, t: float) -> tuple[np.ndarray, np.ndarray]:
    """World-from-rig rotation ``Rw`` (3x3) and rig (left camera) position ``C`` (3,) at time ``t`` (s).
    The rig frame is the rectified left camera frame; the tissue lies around world ``Z = 0``."""
    def s(d):
        return _sum_sines(d, t)

    pa = p.path
    C = np.array([s(pa["pos"][0]), s(pa["pos"][1]), s(pa["pos"][2]) - pa["z0"]])
    tilt = [pa["tilt"][0] + s(pa["rot"][0]), pa["tilt"][1] + s(pa["rot"][1])]
    if p.phenomena is not None:  # hand tremor and quick there-and-back pans (motion blur)
        mo = p.phenomena["motion"]
        shake = s(mo["tremor"])
        tilt = [tilt[0] + shake, tilt[1] + 0.7 * shake]
        for pan in mo["pans"]:
            u = (t - pan["t0"]) / pan["dur"]
            if 0 < u < 1:
                bump = np.sin(np.pi * u) ** 2
                tilt = [tilt[0] + pan["angle"][0] * bump, tilt[1] + pan["angle"][1] * bump]
    roll = pa["roll"] + s(pa["rot"][2])
    cr, sr = np.cos(roll), np.sin(roll)
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1.0]])
    return _rodrigues([tilt[0], tilt[1], 0.0]) @ Rz, C


def _deform_coeffs(p: SceneParams, t: float) -> np.ndarray:
    s = p.surface
    b, pu, wv = s["breath"], s["pulse"], s["wave"]
    breath = np.sin(2 * np.pi * b["freq"] * t + b["phase"])
    pulse = (0.5 + 0.5 * np.cos(2 * np.pi * pu["freq"] * t + pu["phase"])) ** 4
    w = 2 * np.pi * wv["freq"] * t
    return np.array([breath, pulse, np.cos(w), np.sin(w)], np.float32)


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Zero-mean, unit-std smooth noise on a ``shape = (ny, nx)`` grid with features ~``cell`` cells wide."""
    ny, nx = shape
    cell = max(float(cell), 1.5)
    cy, cx = int(np.ceil(ny / cell)) + 4, int(np.ceil(nx / cell)) + 4
    coarse = cv2.GaussianBlur(rng.standard_normal((cy, cx)).astype(np.float32), (0, 0), 0.6)
    big = cv2.resize(coarse, (int(round(cx * cell)), int(round(cy * cell))), interpolation=cv2.INTER_CUBIC)
    o = int(2 * cell)
    out = big[o:o + ny, o:o + nx]
    return (out - out.mean()) / (out.std() + 1e-8)


def _grad(a: np.ndarray, res: float) -> np.ndarray:
    gy, gx = np.gradient(a, res)
    return np.ascontiguousarray(np.stack([gx, gy], -1), dtype=np.float32)


def _footprint(p: SceneParams, rays: tuple[np.ndarray, np.ndarray], baseline: float, hb: float):
    """World XY bounding box of everything the canvas sees over the sequence (surface within ``|Z| <= hb``)."""
    dxs, dys = rays
    corners = np.array([[dxs[0, 0], dys[0, 0]], [dxs[0, -1], dys[0, -1]], [dxs[-1, 0], dys[-1, 0]],
                        [dxs[-1, -1], dys[-1, -1]]])
    d = np.concatenate([corners, np.ones((4, 1))], 1)
    pts = []
    for t in np.linspace(0, p.frames / p.fps, 31):
        Rw, C = rig_pose(p, t)
        dw = d @ Rw.T
        if np.any(dw[:, 2] <= 0.05):
            return None
        for ov in (0.0, baseline):
            o = C + Rw[:, 0] * ov
            for z in (-hb, hb):
                s = (z - o[2]) / dw[:, 2]
                pts.append(o[:2] + s[:, None] * dw[:, :2])
    pts = np.concatenate(pts)
    lo, hi = pts.min(0), pts.max(0)
    pad = 0.05 * (hi - lo) + 3.0
    return lo - pad, hi + pad


def build_scene(p: SceneParams, texture: bool = True) -> Scene | None:
    """Precompute everything a recording's frames share. ``texture=False`` skips the albedo (depth only).
    Returns None for unusable draws (lens distortion not invertible over the image, a canvas over 3x the
    image, a ray nearly parallel to the tissue); ``draw_scene_params`` then redraws."""
    w, h = p.size
    cal = _calibration(p)
    rect = calib.compute_rectification(cal, (w, h), alpha=0.0)
    f, cx, cy = float(rect.P1[0, 0]), float(rect.P1[0, 2]), float(rect.P1[1, 2])
    baseline = float(-rect.P2[0, 3] / rect.P2[0, 0])
    maps = []
    for K, D, R, P in ((cal.K1, cal.D1, rect.R1, rect.P1), (cal.K2, cal.D2, rect.R2, rect.P2)):
        m = _raw_to_rect(K, D, R, P, (w, h))
        if m is None:
            return None
        maps.append(m)
    allx = np.concatenate([m[0].ravel() for m in maps] + [np.array([0.0, w - 1])])
    ally = np.concatenate([m[1].ravel() for m in maps] + [np.array([0.0, h - 1])])
    x0, y0 = int(np.floor(allx.min())) - 2, int(np.floor(ally.min())) - 2
    wc, hc = int(np.ceil(allx.max())) + 3 - x0, int(np.ceil(ally.max())) + 3 - y0
    if wc > 3 * w or hc > 3 * h:
        return None
    xs = (np.arange(wc, dtype=np.float32) + x0 - cx) / f
    ys = (np.arange(hc, dtype=np.float32) + y0 - cy) / f
    dx, dy = np.meshgrid(xs, ys)
    raw_maps = [((m[0] - x0).astype(np.float32), (m[1] - y0).astype(np.float32)) for m in maps]
    vig = []
    for K in (cal.K1, cal.K2):
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        r2 = ((u - K[0, 2]) ** 2 + (v - K[1, 2]) ** 2) / K[0, 0] ** 2
        vig.append((1 - p.sensor["vignette"] * (1 - 1 / (1 + r2) ** 2)).astype(np.float32)[..., None])

    # world grids: geometry (height field) and texture, sized to the footprint
    s = p.surface
    hb = 4 * s["relief"] + sum(fd["height"] for fd in s["folds"]) + s["breath"]["amp"] + s["pulse"]["amp"] \
        + s["wave"]["amp"]
    fp = _footprint(p, (dx, dy), baseline, hb)
    if fp is None:
        return None
    lo, hi = fp
    z_near = max(TISSUE_DEPTH_MM[0], 0.75 * p.path["z0"] - hb)
    res_tex = max(0.8 * z_near / f, float((hi - lo).max()) / 2048)
    res_geo = 2 * res_tex
    q = _DEFORM_COARSE  # the fine grid is a whole number of coarse deformation cells
    ny = q * int(np.ceil(((hi[1] - lo[1]) / res_geo + 2) / q))
    nx = q * int(np.ceil(((hi[0] - lo[0]) / res_geo + 2) / q))
    h0, g0, deform = _geometry(p, (ny, nx), (float(lo[0]), float(lo[1])), res_geo, hb)
    scene = Scene(p, cal, rect, f, cx, cy, baseline, x0, y0, dx, dy, raw_maps, vig,
                  (float(lo[0]), float(lo[1])), res_geo, res_tex, h0, g0, deform, hb)
    if texture:
        nty, ntx = int(np.ceil(ny * res_geo / res_tex)) + 1, int(np.ceil(nx * res_geo / res_tex)) + 1
        scene.texture = _texture(p, (nty, ntx), res_tex, scene.grid_origin)
        if p.phenomena is not None and p.phenomena["haze"] is not None:
            scene.smoke, scene.smoke_threshold = _smoke_tiles(p.phenomena["haze"], w)
    return scene


def _smoke_tiles(hz: dict, width: int) -> tuple[np.ndarray, float]:
    """Two tiling noise fields for the haze and the threshold that leaves ``coverage`` of the image under smoke
    (the quantile of their mean at zero drift)."""
    rng = np.random.default_rng(hz["seed"])
    size = 64 * int(np.ceil(max(4.0, 4 * hz["cell_px"] / 64)))  # several features per tile
    tiles = np.stack([effects.periodic_noise(rng, size, hz["cell_px"]) for _ in range(2)])
    mean = tiles.sum(0) / np.sqrt(2)
    return tiles, float(np.quantile(mean, 1 - hz["coverage"])) - effects.SMOKE_RAMP / 2  # the ramp centred


def _view_centre(p: SceneParams) -> tuple[float, float]:
    """World (X, Y) where the rig's mean optical axis meets the tissue plane Z = 0."""
    return -p.path["z0"] * np.tan(p.path["tilt"][1]), p.path["z0"] * np.tan(p.path["tilt"][0])


def _pool_mask(p: SceneParams, X: np.ndarray, Y: np.ndarray) -> np.ndarray | None:
    """Soft mask ``(ny, nx)`` in [0, 1] of the blood pool on the grid of world ``X (1, nx)``, ``Y (ny, 1)``
    (a blob of wobbly outline, 1 mm soft edge), or None without one."""
    pool = p.phenomena["texture"]["pool"] if p.phenomena is not None else None
    if pool is None:
        return None
    xc, yc = _view_centre(p)
    wob = pool["wobble"]
    reach = pool["radius_mm"] * (1 + sum(abs(a) for a in wob["amp"])) + 1.0
    cx, cy = xc + pool["centre"][0] * p.path["z0"], yc + pool["centre"][1] * p.path["z0"]
    X, Y = X.ravel(), Y.ravel()
    cols = np.flatnonzero(np.abs(X - cx) <= reach)  # work only on the pool's bounding box
    rows = np.flatnonzero(np.abs(Y - cy) <= reach)
    mask = np.zeros((Y.size, X.size), np.float32)
    if cols.size and rows.size:
        u, v = X[cols][None, :] - cx, Y[rows][:, None] - cy
        ang = np.arctan2(v, u)
        radius = pool["radius_mm"] * (1 + sum(a * np.cos(f * ang + ph) for a, f, ph in
                                              zip(wob["amp"], wob["freq"], wob["phase"], strict=True)))
        mask[np.ix_(rows, cols)] = np.clip((radius - np.sqrt(u * u + v * v)) / 1.0 + 0.5, 0, 1)
    return mask


def _geometry(p: SceneParams, shape, origin, res: float, hb: float):
    """Static height ``h0`` (relief + folds) and deformation fields (breathing, pulse, travelling wave)."""
    s = p.surface
    rng = np.random.default_rng(s["seed"])
    ny, nx = shape
    X = (origin[0] + res * np.arange(nx, dtype=np.float32))[None, :]
    Y = (origin[1] + res * np.arange(ny, dtype=np.float32))[:, None]
    relief = 0.6 * _smooth_noise(rng, shape, 30 / res) + 0.3 * _smooth_noise(rng, shape, 12 / res) \
        + 0.1 * _smooth_noise(rng, shape, 5 / res)
    h0 = s["relief"] * np.clip(relief / relief.std(), -4, 4)
    # folds are placed relative to the centre of what the camera sees
    Xc, Yc = _view_centre(p)
    span = p.path["z0"]
    for fd in s["folds"]:
        ca, sa = np.cos(fd["angle"]), np.sin(fd["angle"])
        u0, v0 = X - (Xc + fd["centre"][0] * span), Y - (Yc + fd["centre"][1] * span)
        u, v = u0 * ca + v0 * sa, -u0 * sa + v0 * ca
        d = u + fd["curv"] * v**2
        win = np.exp(-((v / fd["length"]) ** 2))
        if fd["kind"] == "step":
            prof = 0.5 * np.tanh(d / fd["width"])
        else:
            prof = np.exp(-((d / fd["width"]) ** 2)) * (1 if fd["kind"] == "ridge" else -1)
        h0 = h0 + fd["height"] * prof * win
    h0 = np.clip(h0, -hb, hb).astype(np.float32)
    pool = _pool_mask(p, X, Y)
    if pool is not None:  # a liquid surface: flat at the level of the ground it fills
        inside = pool > 0.5
        level = float(np.quantile(h0[inside], 0.6)) if inside.any() else 0.0
        h0 = (h0 * (1 - pool) + level * pool).astype(np.float32)
    # deformation fields on the coarse grid: coarse cell j is centred on fine cell (j + 0.5) q - 0.5, so that
    # cv2.resize by q (linear) puts the values back on the fine grid
    q = _DEFORM_COARSE
    cshape = (ny // q, nx // q)
    cres = res * q
    X = (origin[0] + res * ((np.arange(nx // q, dtype=np.float32) + 0.5) * q - 0.5))[None, :]
    Y = (origin[1] + res * ((np.arange(ny // q, dtype=np.float32) + 0.5) * q - 0.5))[:, None]
    br, pu, wv = s["breath"], s["pulse"], s["wave"]
    breath = br["amp"] * (0.5 + 0.5 * np.tanh(_smooth_noise(rng, cshape, 50 / cres)))
    pc = (Xc + pu["centre"][0] * span, Yc + pu["centre"][1] * span)
    pulse = pu["amp"] * np.exp(-((X - pc[0]) ** 2 + (Y - pc[1]) ** 2) / (2 * pu["radius"] ** 2))
    k = 2 * np.pi / wv["wavelength"]
    phase = k * (X * wv["dir"][0] + Y * wv["dir"][1])
    env = wv["amp"] * np.exp(-((X - Xc) ** 2 + (Y - Yc) ** 2) / (2 * (1.5 * span) ** 2))
    fields = [breath, pulse, env * np.cos(phase), env * np.sin(phase)]
    deform = np.stack([np.concatenate([np.broadcast_to(fl, cshape)[..., None], _grad(fl * np.ones(cshape), cres)], -1)
                       for fl in fields]).astype(np.float32)
    return h0, _grad(h0, res), deform


def _texture(p: SceneParams, shape, res: float, origin) -> np.ndarray:
    """World albedo (linear RGB) and specular strength, ``(ny, nx, 4)`` float32; cell (0, 0) at world
    ``origin``. With phenomena: pale fat, fascia and a blood pool (``_low_texture``)."""
    tx = p.texture
    rng = np.random.default_rng(tx["seed"])
    ny, nx = shape
    sig = lambda a: 1 / (1 + np.exp(-a))  # noqa: E731
    # mottled tissue: pink <-> deep red, fine brightness mottling
    mix = sig(1.6 * _smooth_noise(rng, shape, 10 / res) + 0.5 * _smooth_noise(rng, shape, 3 / res))[..., None]
    col = (1 - mix) * np.array(tx["pink"], np.float32) + mix * np.array(tx["red"], np.float32)
    mottle = 1 + 0.06 * _smooth_noise(rng, shape, 0.5 / res) + 0.09 * _smooth_noise(rng, shape, 1.5 / res) \
        + 0.12 * _smooth_noise(rng, shape, 6 / res)
    col = col * mottle[..., None]
    # fat: yellow patches with lobular texture
    fat = np.clip((_smooth_noise(rng, shape, 14 / res) - tx["fat_threshold"]) / 0.35, 0, 1)
    fat = fat * fat * (3 - 2 * fat)
    lobules = 1 + 0.08 * _smooth_noise(rng, shape, 2.5 / res) - 0.1 * np.clip(
        1 - np.abs(_smooth_noise(rng, shape, 3 / res)) / 0.2, 0, 1)  # lobules with darker septa
    fat_col = np.array(tx["fat"], np.float32) * lobules[..., None]
    col = col * (1 - fat[..., None]) + fat_col * fat[..., None]
    # vessels: explicit branching trees (drawn polylines) + a fine capillary network (noise zero-crossings)
    vmask = _vessel_mask(rng, shape, res, tx["vessel_density"])
    capil = np.clip(1 - np.abs(_smooth_noise(rng, shape, 4 / res)) / 0.12, 0, 1)
    capil *= 0.35 * np.clip(_smooth_noise(rng, shape, 15 / res) + 0.3, 0, 1)
    vmask = np.maximum(vmask, capil) * (1 - 0.7 * fat)
    low = _low_texture(p, shape, res, origin, fat) if p.phenomena is not None else None
    if low is not None:  # pale fascia hides the vessels under it
        vmask = vmask * (1 - 0.85 * low["fascia"])
    col = col * (1 - vmask[..., None]) + np.array(tx["vessel"], np.float32) * vmask[..., None]
    wet = np.clip(0.5 + 0.6 * _smooth_noise(rng, shape, 12 / res), 0.05, 1.2)  # wet (shiny) and dry zones
    ks = p.light["ks"] * wet * (1 + 0.3 * fat)
    if low is not None:
        for m, c in ((low["fat"], low["fat_col"]), (low["fascia"], low["fascia_col"]), (low["pool"], low["pool_col"])):
            col = col * (1 - m[..., None]) + c * m[..., None]
        ks = ks * (1 + (low["sheen"] - 1) * low["pool"])
    return np.ascontiguousarray(np.concatenate([np.clip(col, 0, 1), ks[..., None]], -1), dtype=np.float32)


def _low_texture(p: SceneParams, shape, res: float, origin, fat: np.ndarray) -> dict:
    """Low-texture regions (masks in [0, 1] and their nearly uniform colours, ``(ny, nx, 3)``): pale fat (the
    fat patches paler, their lobules faint), fascia (thin whitish sheets covering ``fascia`` of the area, a fifth of the tissue's contrast showing through) and a
    blood pool (dark red, flat, wet: specular gain ``sheen``)."""
    lt = p.phenomena["texture"]
    rng = np.random.default_rng(lt["seed"])
    faint = 1 + 0.015 * _smooth_noise(rng, shape, 3 / res)[..., None]  # what texture is left: very little
    fat_col = np.array([0.86, 0.72, 0.45], np.float32) * faint
    fascia_col = np.array([0.7, 0.5, 0.45], np.float32) * faint
    fascia = np.zeros(shape, np.float32)
    if lt["fascia"] > 0:
        n = _smooth_noise(rng, shape, 18 / res)
        thr = float(np.quantile(n[::4, ::4], 1 - lt["fascia"]))
        fascia = 0.8 * np.clip((n - thr) / 0.3 + 0.5, 0, 1).astype(np.float32)  # thin: a fifth shows through
    ny, nx = shape
    X = (origin[0] + res * np.arange(nx, dtype=np.float32))[None, :]
    Y = (origin[1] + res * np.arange(ny, dtype=np.float32))[:, None]
    pool = _pool_mask(p, X, Y)
    pool_col = np.array([0.24, 0.018, 0.02], np.float32) * faint
    sheen = lt["pool"]["sheen"] if lt["pool"] is not None else 1.0
    return {"fat": np.float32(lt["fat_pale"]) * fat, "fat_col": fat_col, "fascia": fascia, "fascia_col": fascia_col,
            "pool": np.zeros(shape, np.float32) if pool is None else pool, "pool_col": pool_col, "sheen": sheen}


def _vessel_mask(rng: np.random.Generator, shape, res: float, density: float) -> np.ndarray:
    """Opacity ``(ny, nx)`` in [0, 1] of branching vessel trees (random-walk polylines, thinner per level)."""
    ny, nx = shape
    segs = []  # (width_mm, points in cells)

    def grow(p0, ang, width, length, level):
        n = 10
        a = ang
        pts = [p0]
        for _ in range(n):
            a += rng.normal(0, 0.22)
            pts.append(pts[-1] + (length / n) * np.array([np.cos(a), np.sin(a)]))
        segs.append((width, np.array(pts) / res))
        if level < 5 and width > 0.18 and len(segs) < 6000:
            for _ in range(int(rng.integers(1, 4))):
                j = int(rng.integers(3, n + 1))
                grow(pts[j], a + rng.choice([-1, 1]) * rng.uniform(0.35, 1.0), width * rng.uniform(0.55, 0.75),
                     length * rng.uniform(0.5, 0.8), level + 1)

    area = nx * ny * res * res
    for _ in range(max(1, int(density * area / 45.0**2))):
        start = np.array([rng.uniform(0, nx), rng.uniform(0, ny)]) * res
        grow(start, rng.uniform(0, 2 * np.pi), rng.uniform(0.7, 1.6), rng.uniform(25, 60), 0)
    mask = np.zeros((ny, nx), np.uint8)
    for width, pts in sorted(segs, key=lambda s: s[0]):
        thick = max(1, int(round(width / res)))
        val = int(255 * min(1.0, 0.45 + 0.35 * width))
        cv2.polylines(mask, [np.round(pts * 16).astype(np.int32)], False, val, thick, cv2.LINE_AA, shift=4)
    return cv2.GaussianBlur(mask.astype(np.float32) / 255, (0, 0), 0.7)
