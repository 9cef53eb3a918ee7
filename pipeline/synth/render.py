"""Rendering a frame: ray casting the tissue and the instruments, shading, phenomena, tone curve, ground truth.

Both views are cast in the rectified frame (``Scene``); ``observe`` applies the image-space phenomena (haze,
defocus, motion blur, glare) on that canvas; ``_raw_from_canvas`` resamples it into the raw (distorted,
unrectified) views with sensor noise and vignetting; ``_gt`` turns the canvas depth into the rectified
ground-truth disparities and occlusion masks (of the sharp, haze-free frame). ``draw_scene_params`` redraws a
recording's random parameters until a cheap depth probe over the sequence stays inside ``TISSUE_DEPTH_MM``.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from pipeline.io import calib
from pipeline.synth import effects
from pipeline.synth.instrument import _cast_instrument, _instrument_pose, _instruments
from pipeline.synth.params import (
    TISSUE_DEPTH_MM,
    RecordingSpec,
    SceneParams,
    SynthConfig,
    _draw_once,
    _rng,
    frames_of,
)
from pipeline.synth.phenomena import draw_phenomena
from pipeline.synth.scene import (
    _DEFORM_COARSE,
    Scene,
    _calibration,
    _deform_coeffs,
    build_scene,
    rig_pose,
)

_MARCH_STEPS = 12  # ray-march samples over the frame's height range, then regula falsi
_REFINE_STEPS = 3
_COARSE = 4  # coarse-to-fine ray casting: coarse rays every 4th canvas pixel
_OCC_TOL_PX = 0.3  # the other view sees something nearer by more than this -> occluded


def _remap(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear sample ``img`` (H, W[, C]) at positions ``(mx, my)`` (any shape; border replicated)."""
    shp = mx.shape
    mx, my = mx.astype(np.float32, copy=False), my.astype(np.float32, copy=False)
    if mx.ndim >= 2 and shp[-1] < 16384:
        mx, my = mx.reshape(-1, shp[-1]), my.reshape(-1, shp[-1])
        n = None
    else:  # a flat list of points: lay it out as rows of 1024
        n = mx.size
        pad = (-n) % 1024
        mx, my = (np.pad(a.ravel(), (0, pad), mode="edge").reshape(-1, 1024) for a in (mx, my))
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if n is not None:
        out = out.reshape((-1,) + img.shape[2:])[:n]
    return out.reshape(shp + img.shape[2:])


def _frame_window(scene: Scene, Rw: np.ndarray, C: np.ndarray, dx, dy) -> tuple[int, int, int, int]:
    """Rows ``r0:r1`` and columns ``c0:c1`` of the geometry grid (multiples of the deformation coarsening)
    that the rays ``dx, dy`` of this frame can reach (surface within ``|Z| <= hb``)."""
    q = _DEFORM_COARSE
    res, (X0, Y0) = scene.res_geo, scene.grid_origin
    ny, nx = scene.h0.shape
    d = np.array([[dx[i, j], dy[i, j], 1.0] for i in (0, -1) for j in (0, -1)]) @ Rw.T
    pts = []
    for ov in (0.0, scene.baseline):
        o = C + Rw[:, 0] * ov
        for z in (-scene.hb, scene.hb):
            pts.append(o[:2] + ((z - o[2]) / d[:, 2])[:, None] * d[:, :2])
    pts = np.concatenate(pts)
    gx, gy = (pts[:, 0] - X0) / res, (pts[:, 1] - Y0) / res
    pad = q + 2
    c0 = max(0, int(np.floor((gx.min() - pad) / q)) * q)
    r0 = max(0, int(np.floor((gy.min() - pad) / q)) * q)
    c1 = min(nx, int(np.ceil((gx.max() + pad) / q)) * q)
    r1 = min(ny, int(np.ceil((gy.max() + pad) / q)) * q)
    return r0, r1, c0, c1


def _surface_at(scene: Scene, t: float, win=None) -> tuple[np.ndarray, np.ndarray]:
    """Height ``h(X, Y, t)`` on the geometry grid at time ``t`` (rows ``r0:r1``, columns ``c0:c1`` of it when
    ``win = (r0, r1, c0, c1)`` is given), and the deformation (value, d/dX, d/dY) on the coarse grid."""
    q = _DEFORM_COARSE
    r0, r1, c0, c1 = win if win is not None else (0, scene.h0.shape[0], 0, scene.h0.shape[1])
    c = _deform_coeffs(scene.params, t)
    D = scene.deform[:, r0 // q:r1 // q, c0 // q:c1 // q]
    d = c[0] * D[0] + c[1] * D[1] + c[2] * D[2] + c[3] * D[3]  # (rows/q, cols/q, 3)
    up = cv2.resize(np.ascontiguousarray(d[..., 0]), (c1 - c0, r1 - r0), interpolation=cv2.INTER_LINEAR)
    return scene.h0[r0:r1, c0:c1] + up, d


def _gradient_at(scene: Scene, d: np.ndarray, win, gx, gy) -> np.ndarray:
    """Surface gradient (..., 2) at global geometry-grid positions ``gx, gy``: static part from the fine
    grid, deformation part from the coarse window ``d`` of ``_surface_at``."""
    q = _DEFORM_COARSE
    grad = _remap(scene.g0, gx, gy)
    grad += _remap(np.ascontiguousarray(d[..., 1:]), (gx - win[2] + 0.5) / q - 0.5, (gy - win[0] + 0.5) / q - 0.5)
    return grad


def _g(h, z, ax, ay, bx, by):
    """``g(z) = z - h(x(z), y(z))`` along the rays: < 0 above the surface, >= 0 below."""
    return z - _remap(h, ax + z * bx, ay + z * by)


def _refine(h, ax, ay, bx, by, za, zb, ga, gb):
    """Regula falsi inside brackets ``[za, zb]`` with ``g(za) < 0 <= g(zb)``."""
    for _ in range(_REFINE_STEPS):
        z = za - ga * (zb - za) / np.maximum(gb - ga, 1e-9)
        g = _g(h, z, ax, ay, bx, by)
        neg = g < 0
        np.copyto(za, z, where=neg)
        np.copyto(ga, g, where=neg)
        np.copyto(zb, z, where=~neg)
        np.copyto(gb, g, where=~neg)
    return za - ga * (zb - za) / np.maximum(gb - ga, 1e-9)


def _march(h, levels, ax, ay, bx, by):
    """First crossing of every ray over the height ``levels``, refined: world height ``z`` of the hit."""
    G = np.stack([_g(h, z, ax, ay, bx, by) for z in levels])
    k = np.maximum(np.argmax(G >= 0, axis=0), 1)[None]  # g(levels[-1]) >= 0 always: h <= max
    ga, gb = np.take_along_axis(G, k - 1, 0)[0], np.take_along_axis(G, k, 0)[0]
    dz = np.float32(levels[1] - levels[0])
    za = levels[0] + (k[0] - 1).astype(np.float32) * dz
    return _refine(h, ax, ay, bx, by, za, za + dz, ga, gb)


def _cast_tissue(scene: Scene, t: float, Rw: np.ndarray, C: np.ndarray, dx, dy):
    """First hit of every ray (both views stacked) with the height field at time ``t``.

    Rays: origin ``o_v`` (rig (0,0,0) or (B,0,0)), direction rig ``(dx, dy, 1)``, so the ray parameter is
    the rectified depth. A ray point is parametrised by its world height ``z``: grid position
    ``x(z) = a_x + z b_x``. Coarse rays (every ``_COARSE``-th pixel) march ``_MARCH_STEPS`` height levels
    over this frame's min..max and take the first sign change of ``g = z - h(x(z), y(z))``; every fine ray
    then checks the bracket spanned by its coarse neighbours (first crossing of lo, mid, hi) and rays without
    a valid bracket march in full; regula falsi refines. Returns ``depth (2, ...)`` in mm and the grid
    coordinates ``gx, gy`` of the hits.
    """
    res, (X0, Y0) = scene.res_geo, scene.grid_origin
    win = _frame_window(scene, Rw, C, dx, dy)
    h, d = _surface_at(scene, t, win)
    Rw, C = Rw.astype(np.float32), C.astype(np.float32)
    dwx = Rw[0, 0] * dx + Rw[0, 1] * dy + Rw[0, 2]
    dwy = Rw[1, 0] * dx + Rw[1, 1] * dy + Rw[1, 2]
    dwz = Rw[2, 0] * dx + Rw[2, 1] * dy + Rw[2, 2]
    bx, by = dwx / dwz / res, dwy / dwz / res
    origins = np.stack([C, C + Rw[:, 0] * np.float32(scene.baseline)])  # (2, 3) world ray origins
    ax = np.stack([(o[0] - X0) / res - win[2] - o[2] * bx for o in origins]).astype(np.float32)
    ay = np.stack([(o[1] - Y0) / res - win[0] - o[2] * by for o in origins]).astype(np.float32)
    levels = np.linspace(float(h.min()), float(h.max()), _MARCH_STEPS + 1, dtype=np.float32)
    cs = _COARSE
    hc, wc = dx.shape
    if hc < 8 * cs or wc < 8 * cs:
        z = _march(h, levels, ax, ay, bx, by)
    else:
        zc = _march(h, levels, ax[:, ::cs, ::cs], ay[:, ::cs, ::cs], bx[::cs, ::cs], by[::cs, ::cs])
        kern = np.ones((3, 3), np.uint8)
        lo = np.stack([cv2.erode(v, kern, borderType=cv2.BORDER_REPLICATE) for v in zc])
        hi = np.stack([cv2.dilate(v, kern, borderType=cv2.BORDER_REPLICATE) for v in zc])
        margin = np.float32(0.3) + 0.25 * (hi - lo)
        up = lambda a: np.repeat(np.repeat(a, cs, 1), cs, 2)[:, :hc, :wc]  # noqa: E731
        zlo, zhi = up(lo - margin), up(hi + margin)
        zmid = 0.5 * (zlo + zhi)
        glo, gmid, ghi = (_g(h, z, ax, ay, bx, by) for z in (zlo, zmid, zhi))
        first = gmid >= 0  # the first crossing is in the lower half
        za, ga = np.where(first, zlo, zmid), np.where(first, glo, gmid)
        zb, gb = np.where(first, zmid, zhi), np.where(first, gmid, ghi)
        z = _refine(h, ax, ay, bx, by, za, zb, ga, gb)
        bad = ~((glo < 0) & (ghi >= 0))
        if bad.any():
            bxb, byb = np.broadcast_to(bx, ax.shape)[bad], np.broadcast_to(by, ay.shape)[bad]
            z[bad] = _march(h, levels, ax[bad], ay[bad], bxb, byb)
    depth = (z - origins[:, 2, None, None]) / dwz
    gx, gy = ax + z * bx + win[2], ay + z * by + win[0]
    return depth.astype(np.float32), gx, gy, _gradient_at(scene, d, win, gx, gy)


def _shade(scene: Scene, P, n, albedo, ks, shininess, specular: bool) -> np.ndarray:
    """Linear radiance (2, ..., 3) of surface points ``P`` with normals ``n`` (rig frame, each 3 arrays of
    shape (2, ...)): one light at the tip (B/2, 0, 0) with inverse-square and spot (cos^m off the optical
    axis) falloff; Lambertian diffuse with ``albedo`` (2, ..., 3) + ambient; Blinn-Phong specular
    ``ks (ndoth)^shininess`` toward each view's own camera centre (view-dependent)."""
    lt = scene.params.light
    px, py, pz = P
    nx, ny, nz = n
    lx, ly, lz = np.float32(scene.baseline / 2) - px, -py, -pz
    inv = 1 / np.sqrt(lx * lx + ly * ly + lz * lz)
    lx, ly, lz = lx * inv, ly * inv, lz * inv
    ndotl = np.maximum(nx * lx + ny * ly + nz * lz, 0)
    cos_axis = np.clip(-lz, 0, 1)
    spot = cos_axis
    for _ in range(int(lt["spot"]) - 1):
        spot = spot * cos_axis
    irr = np.float32(lt["gain"] * scene.params.path["z0"] ** 2) * spot * inv * inv
    out = albedo * (irr * ndotl + np.float32(lt["ambient"]))[..., None]
    if specular:
        ov = np.array([0.0, scene.baseline], np.float32).reshape(2, *([1] * (px.ndim - 1)))
        vx, vy, vz = ov - px, -py, -pz
        vinv = 1 / np.sqrt(vx * vx + vy * vy + vz * vz)
        hx, hy, hz = vx * vinv + lx, vy * vinv + ly, vz * vinv + lz
        ndoth = (nx * hx + ny * hy + nz * hz) / np.sqrt(hx * hx + hy * hy + hz * hz)
        cut = np.exp(np.log(1e-4) / float(np.min(shininess)))  # below: ndoth ** shininess < 1e-4
        m = (ndoth > cut) & (ndotl > 0)
        spec = np.zeros_like(ndoth)
        sh = shininess[m] if np.ndim(shininess) else shininess
        spec[m] = (ks[m] * irr[m]) * np.exp(sh * np.log(ndoth[m]))
        out += spec[..., None]
    return out


def _render_canvas(scene: Scene, t: float, specular: bool = True, dx=None, dy=None):
    """Both views at time ``t`` on the canvas (or on the given rig rays ``dx, dy``).

    Returns linear RGB (2, Hc, Wc, 3), depth (2, Hc, Wc) in mm along the rectified optical axis, and what
    each pixel sees (2, Hc, Wc) int8: 0 tissue, k the k-th of ``_instruments`` (None without an instrument).
    With phenomena, specular highlights are ``flare.specular_gain`` stronger (they saturate).
    """
    dx = scene.dx if dx is None else dx
    dy = scene.dy if dy is None else dy
    p = scene.params
    Rw, C = rig_pose(p, t)
    depth, gx, gy, grad = _cast_tissue(scene, t, Rw, C, dx, dy)
    inv = 1 / np.sqrt(grad[..., 0] ** 2 + grad[..., 1] ** 2 + 1)
    nw = (grad[..., 0] * inv, grad[..., 1] * inv, -inv)  # world normal, facing the camera
    R = Rw.astype(np.float32)
    n = [R[0, i] * nw[0] + R[1, i] * nw[1] + R[2, i] * nw[2] for i in range(3)]  # rig normal = Rw^T n_w
    ratio = np.float32(scene.res_geo / scene.res_tex)
    tex = _remap(scene.texture, gx * ratio, gy * ratio)
    albedo, ks = tex[..., :3], tex[..., 3]
    shininess = np.float32(p.light["shininess"])
    obj = np.zeros(depth.shape, np.int8) if _instruments(p) else None
    for k, ins in enumerate(_instruments(p), 1):
        d_ins, n_ins, axial = _cast_instrument(ins, t, scene.baseline, dx, dy)
        front = d_ins < depth
        if front.any():
            obj[front] = k
            np.copyto(depth, d_ins, where=front)
            for i in range(3):
                np.copyto(n[i], n_ins[i], where=front)
            band = (np.mod(axial, np.float32(ins["band"])) < 2.5) & (axial > 4)
            grey = np.where(band, np.float32(0.03), np.float32(ins["grey"])) * np.where(axial < 0, 0.8, 1.0)
            tint = np.array([0.97, 1.0, 1.04], np.float32)
            albedo = np.where(front[..., None], grey[..., None].astype(np.float32) * tint, albedo)
            ks = np.where(front, np.where(band, 0.3, 1.0) * np.float32(ins["ks"]), ks).astype(np.float32)
            shininess = np.where(front, np.float32(ins["shininess"]), shininess)
    if p.phenomena is not None:
        ks = ks * np.float32(p.phenomena["flare"]["specular_gain"])
    ov = np.array([0.0, scene.baseline], np.float32).reshape(2, *([1] * dx.ndim))
    P = (ov + depth * dx, depth * dy, depth)
    rgb = _shade(scene, P, n, albedo, ks, shininess, specular)
    return rgb.astype(np.float32, copy=False), depth, obj


def observe(scene: Scene, t: float, rgb: np.ndarray, depth: np.ndarray, obj: np.ndarray | None) -> np.ndarray:
    """The image-space phenomena on the canvas ``rgb (2, Hc, Wc, 3)`` (linear) at time ``t``, in the order the
    light meets them: haze (the smoke layer in front of the tissue), then the optics over the exposure:
    defocus, motion blur, the glare halo of the highlights. ``rgb`` itself without phenomena."""
    ph = scene.params.phenomena
    if ph is None:
        return rgb
    vel = _motion_field(scene, t, depth, obj, ph["motion"]["exposure"] / scene.params.fps)
    hz, df, fl = ph["haze"], ph["defocus"], ph["flare"]
    out = np.empty_like(rgb)
    for v in range(2):
        img = rgb[v]
        if scene.smoke is not None:
            img = effects.haze(img, _smoke_density(scene, t, v), hz["strength"], hz["colour"])
        img = effects.defocus(img, effects.blur_circle(depth[v], df["aperture_mm"], df["focus_mm"], scene.f))
        img = effects.motion_blur(img, vel[0, v], vel[1, v])
        out[v] = effects.flare(img, fl["halo"], fl["halo_px"])
    return out


def _smoke_density(scene: Scene, t: float, view: int) -> np.ndarray:
    """Haze density on view ``view``'s canvas at ``t``: the drifting pattern; the right view sees the layer
    ``f B / depth`` px to the left (its parallax), so the two views' smoke differs."""
    hz = scene.params.phenomena["haze"]
    shift = view * scene.f * scene.baseline / hz["depth_mm"]
    offsets = [(scene.x0 - vx * t + shift, scene.y0 - vy * t) for vx, vy in hz["drift_px_s"]]
    return effects.smoke_density(scene.smoke, offsets, scene.smoke_threshold, scene.dx.shape)


def _motion_field(scene: Scene, t: float, depth: np.ndarray, obj: np.ndarray | None, exposure: float) -> np.ndarray:
    """``_image_motion`` on every 2nd canvas pixel, resized back to the canvas (the motion is smooth; 4x less
    work). ``(2, 2, Hc, Wc)``."""
    sub = (slice(None), slice(None, None, 2), slice(None, None, 2))
    v = _image_motion(scene, t, depth[sub], None if obj is None else obj[sub], exposure, step=2)
    hc, wc = depth.shape[1:]
    return np.stack([[cv2.resize(v[i, k], (wc, hc), interpolation=cv2.INTER_LINEAR) for k in range(2)]
                     for i in range(2)])


def _image_motion(scene: Scene, t: float, depth: np.ndarray, obj: np.ndarray | None, exposure: float,
                  step: int = 1) -> np.ndarray:
    """Canvas px each pixel's scene point moves while the shutter is open (``t -/+ exposure / 2``), ``(2 [x, y],
    2 [view], ...)`` on every ``step``-th canvas pixel (``depth``, ``obj`` on that grid): tissue points move with
    the rig (its deformation is slow and left out), instrument points with their instrument."""
    p = scene.params
    dx, dy = scene.dx[::step, ::step], scene.dy[::step, ::step]
    ov = np.array([0.0, scene.baseline], np.float32).reshape(2, 1, 1)
    P = np.stack([ov + depth * dx, depth * dy, depth])  # (3, 2, Hc, Wc) rig frame
    ends = []
    for te in (t - exposure / 2, t + exposure / 2):
        Rw, C = rig_pose(p, t)
        Rw2, C2 = rig_pose(p, te)
        M = (Rw2.T @ Rw).astype(np.float32)  # rig(t) -> rig(te) for points fixed in the world
        c = (Rw2.T @ (C - C2)).astype(np.float32)
        Q = np.stack([M[i, 0] * P[0] + M[i, 1] * P[1] + M[i, 2] * P[2] + c[i] for i in range(3)])
        for k, ins in enumerate(_instruments(p), 1):
            sel = obj == k
            if sel.any():
                tip, u = _instrument_pose(ins, t)
                tip2, u2 = _instrument_pose(ins, te)
                Rm = _rotation_between(u, u2).astype(np.float32)
                Q[:, sel] = Rm @ (P[:, sel] - tip.astype(np.float32)[:, None]) + tip2.astype(np.float32)[:, None]
        ends.append(np.stack([scene.f * (Q[0] - ov) / Q[2], scene.f * Q[1] / Q[2]]))
    return (ends[1] - ends[0]).astype(np.float32)


def _rotation_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``u`` to unit vector ``v`` (Rodrigues)."""
    k = np.cross(u, v)
    c = float(u @ v)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


_LUT_MAX = 4.0  # linear radiance range of the tone curve's lookup table


def _tone_lut() -> np.ndarray:
    """Camera response: linear up to 0.8, a soft shoulder to 1 above (highlights roll off), then sRGB."""
    x = np.linspace(0, _LUT_MAX, 65536, dtype=np.float64)
    y = np.where(x <= 0.8, x, 0.8 + 0.2 * (1 - np.exp(-(x - 0.8) / 0.2)))
    return np.round(255 * np.where(y <= 0.0031308, 12.92 * y, 1.055 * y ** (1 / 2.4) - 0.055)).astype(np.uint8)


_TONE_LUT = _tone_lut()


def _to_srgb8(lin: np.ndarray) -> np.ndarray:
    """Linear radiance -> display uint8 (tone curve + sRGB) via a 16-bit lookup table."""
    idx = (np.clip(lin, 0, _LUT_MAX) * (65535 / _LUT_MAX) + 0.5).astype(np.uint16)
    return _TONE_LUT[idx]


def _crop(scene: Scene, a: np.ndarray) -> np.ndarray:
    w, h = scene.size
    return a[:, -scene.y0:-scene.y0 + h, -scene.x0:-scene.x0 + w]


def _gt(scene: Scene, depth: np.ndarray) -> dict:
    """Rectified GT from the canvas depth: disparities (2, H, W) float32 and occlusion masks."""
    dep = _crop(scene, depth)
    disp = (scene.f * scene.baseline / dep).astype(np.float32)
    w, h = scene.size
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    occ = []
    for v, sign in ((0, -1.0), (1, 1.0)):
        xo = xs + sign * disp[v]
        other = cv2.remap(disp[1 - v], xo, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        occ.append((xo < 0) | (xo > w - 1) | (other > disp[v] + _OCC_TOL_PX))
    return {"disp": disp, "occ": np.stack(occ), "depth": dep}


def render_ideal_pair(scene: Scene, frame: int, specular: bool = True) -> dict:
    """The ideal rectified pair of frame ``frame`` (time ``frame / fps``), without noise or vignetting.

    Returns ``left``, ``right`` (H, W, 3) uint8 sRGB; ``disp_left``, ``disp_right`` (H, W) float32 px;
    ``occ_left``, ``occ_right`` (H, W) bool; ``depth_left``, ``depth_right`` (H, W) float32 mm.
    ``specular=False`` leaves only view-independent shading, so the two views agree point for point.
    """
    rgb, depth, _ = _render_canvas(scene, frame / scene.params.fps, specular)
    return _ideal_from_canvas(scene, rgb, depth)


def render_observed_pair(scene: Scene, frame: int) -> dict:
    """The rectified pair as the camera records it before the sensor (noise, vignetting) and the encoder:
    ``render_ideal_pair`` with the image-space phenomena (flare halo, haze, defocus, motion blur) applied.
    Same keys; the ground truth is the ideal pair's (the sharp, haze-free frame's)."""
    t = frame / scene.params.fps
    rgb, depth, obj = _render_canvas(scene, t)
    return _ideal_from_canvas(scene, observe(scene, t, rgb, depth, obj), depth)


def _ideal_from_canvas(scene: Scene, rgb: np.ndarray, depth: np.ndarray) -> dict:
    img = _to_srgb8(_crop(scene, rgb))
    gt = _gt(scene, depth)
    return {"left": img[0], "right": img[1], "disp_left": gt["disp"][0], "disp_right": gt["disp"][1],
            "occ_left": gt["occ"][0], "occ_right": gt["occ"][1], "depth_left": gt["depth"][0],
            "depth_right": gt["depth"][1]}


def _raw_from_canvas(scene: Scene, rgb: np.ndarray, frame: int, noise: bool, vignette: bool) -> list:
    out = []
    sen = scene.params.sensor
    rng = _rng(scene.params.seed, scene.params.index, 2, frame) if noise else None
    for v in range(2):
        mx, my = scene.raw_maps[v]
        raw = cv2.remap(rgb[v], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if vignette:
            raw *= scene.vignette[v]
        if noise:
            sigma = np.sqrt(sen["shot"] * np.clip(raw, 0, None) + sen["read"] ** 2)
            raw += sigma * rng.standard_normal(raw.shape, dtype=np.float32)
        out.append(_to_srgb8(raw))
    return out


def _probe_depth(scene: Scene, step: int = 8, n_frames: int = 9) -> tuple[float, float]:
    """Min / max depth over the rectified W x H image, on every ``step``-th pixel of a few frames."""
    w, h = scene.size
    sx, sy = -scene.x0, -scene.y0
    rows = sy + np.unique(np.r_[np.arange(0, h, step), h - 1])  # the last row and column too
    cols = sx + np.unique(np.r_[np.arange(0, w, step), w - 1])
    dx, dy = scene.dx[np.ix_(rows, cols)], scene.dy[np.ix_(rows, cols)]
    zmin, zmax = np.inf, -np.inf
    p = scene.params
    for t in np.linspace(0, (p.frames - 1) / p.fps, n_frames):
        Rw, C = rig_pose(p, t)
        depth = _cast_tissue(scene, t, Rw, C, dx, dy)[0]
        if p.instrument is not None:  # the near-lens one is placed by its disparity (phenomena.py)
            depth = np.minimum(depth, _cast_instrument(p.instrument, t, scene.baseline, dx, dy)[0])
        zmin, zmax = min(zmin, float(depth.min())), max(zmax, float(depth.max()))
    return zmin, zmax


def draw_scene_params(cfg: SynthConfig, spec: RecordingSpec, max_tries: int = 200) -> SceneParams:
    """Draw a recording's parameters; redraw (same random stream) until a cheap low-resolution depth probe
    over the sequence stays inside 42-195 mm, so the rendered tissue depth lies in ``TISSUE_DEPTH_MM``.
    The phenomena (``spec.phenomena``) come from a stream of their own, so a recording without them is the
    same scene whatever the phenomena of the others."""
    rng = _rng(cfg.seed, spec.index, 0)
    for attempt in range(max_tries):
        p = _draw_once(rng, cfg, spec)
        if spec.phenomena != "off":
            rect = calib.compute_rectification(_calibration(p), tuple(cfg.size), alpha=0.0)
            f, baseline = float(rect.P1[0, 0]), float(-rect.P2[0, 3] / rect.P2[0, 0])
            phen = draw_phenomena(_rng(cfg.seed, spec.index, 3, attempt), spec.phenomena, p.path["z0"],
                                  frames_of(cfg, spec) / cfg.fps, f / cfg.size[0], baseline, cfg.size[0])
            p = dataclasses.replace(p, phenomena=phen)
        scene = build_scene(p, texture=False)
        if scene is None:  # distortion not invertible over the image: redraw
            continue
        zmin, zmax = _probe_depth(scene)
        if zmin >= TISSUE_DEPTH_MM[0] + 2 and zmax <= TISSUE_DEPTH_MM[1] - 5:
            return p
    raise RuntimeError(f"could not draw a scene inside {TISSUE_DEPTH_MM} mm for {spec.id}")
