"""Instruments: metallic shafts with a rounded tip, ray cast in closed form (``_cast_instrument``).

A recording has up to two: the far one of ``SceneParams.instrument`` (in front of the tissue, 50 mm or
more away) and the near-lens one of the phenomena (``phenomena.py``). Each is a dict: ``radius`` (mm),
``tip`` (rig frame, mm) and its ``move`` (sines per axis), ``phi`` / ``elev`` (direction of the shaft) and
``swing`` (sines on ``phi``), ``grey``, ``ks``, ``shininess``, ``band`` (spacing of the dark bands, mm).
"""
from __future__ import annotations

import numpy as np

from pipeline.synth.params import SceneParams
from pipeline.synth.scene import _sum_sines


def _instruments(p: SceneParams) -> list[dict]:
    """The recording's instruments: the far one (``p.instrument``) and the near-lens one of the phenomena."""
    near = p.phenomena["near_instrument"] if p.phenomena is not None else None
    return [ins for ins in (p.instrument, near) if ins is not None]


def _instrument_pose(ins: dict, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Tip position (rig frame, mm) and unit axis direction pointing from the tip back along the shaft."""
    def s(d):
        return _sum_sines(d, t)

    tip = np.array(ins["tip"]) + np.array([s(m) for m in ins["move"]])
    phi, el = ins["phi"] + s(ins["swing"]), ins["elev"]
    u = np.array([np.cos(phi) * np.cos(el), np.sin(phi) * np.cos(el), -np.sin(el)])
    return tip, u


def _cast_instrument(ins: dict, t: float, baseline: float, dx, dy):
    """Closed-form intersection of the rays with the shaft: an infinite cylinder of radius ``r`` behind the
    tip (axial coordinate >= 0) plus a sphere of radius ``r`` at the tip (the rounded end).

    Rays as in ``_cast_tissue`` (rig frame, direction ``(dx, dy, 1)``, so the ray parameter is the depth).
    Returns depth (2, ...) (inf where missed), the rig-frame normal as 3 arrays (2, ...) and the axial
    coordinate along the shaft in mm (2, ...) (-1 on the tip sphere).
    """
    tip, u = _instrument_pose(ins, t)
    r = float(ins["radius"])
    du = dx * np.float32(u[0]) + dy * np.float32(u[1]) + np.float32(u[2])
    dd = dx * dx + dy * dy + 1
    a2 = 2 * np.maximum(dd - du * du, 1e-12)
    depth, normal, axial = [], [[], [], []], []
    for ov in (0.0, baseline):
        w = np.array([ov, 0.0, 0.0]) - tip
        wu = float(w @ u)
        wp = (w - wu * u).astype(np.float32)
        b = 2 * (dx * wp[0] + dy * wp[1] + wp[2])
        disc = b * b - 2 * a2 * np.float32(wp @ wp - r * r)
        s_cyl = (-b - np.sqrt(np.maximum(disc, 0))) / a2
        t_ax = wu + s_cyl * du
        s_cyl[(disc < 0) | (t_ax < 0) | (s_cyl <= 0)] = np.inf
        w32 = w.astype(np.float32)
        bs = 2 * (dx * w32[0] + dy * w32[1] + w32[2])
        disc_s = bs * bs - 4 * dd * np.float32(w @ w - r * r)
        s_sph = (-bs - np.sqrt(np.maximum(disc_s, 0))) / (2 * dd)
        s_sph[(disc_s < 0) | (s_sph <= 0)] = np.inf
        use_cyl = s_cyl <= s_sph
        s = np.minimum(s_cyl, s_sph)
        sf = np.where(np.isfinite(s), s, 0)
        t_hit = np.where(use_cyl, wu + sf * du, 0)
        for i, Pi in enumerate((ov + sf * dx, sf * dy, sf)):
            normal[i].append((Pi - np.float32(tip[i]) - t_hit * np.float32(u[i])) / r)
        depth.append(s)
        axial.append(np.where(use_cyl, t_hit, -1))
    return (np.stack(depth).astype(np.float32), [np.stack(c).astype(np.float32) for c in normal],
            np.stack(axial).astype(np.float32))
