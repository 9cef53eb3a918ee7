"""The in-vivo phenomena of a recording and their strengths, drawn per recording from ``(seed, index)``.

``draw_phenomena`` returns plain JSON-able values (``SceneParams.phenomena``, recorded in ``scene.json``), or
None for a recording whose level is ``off``. ``moderate`` (training and validation recordings) draws each
phenomenon's strength over a range and leaves some out; ``strong`` (the hard test recording) turns every one
on near the top of its range. The ranges and why: ``docs/synthetic.md``.

Keys (units):
    ``haze``: smoke / haze layer: ``strength`` (contrast lost where the smoke is densest, 0..1), ``coverage``
        (fraction of the image under smoke), ``colour`` (linear RGB radiance of the smoke), ``depth_mm`` (the
        layer's depth: its parallax makes the two views differ), ``drift_px_s`` (two drift velocities of the
        smoke pattern, canvas px/s at the full size), ``cell_px`` (feature size), ``seed``.
    ``motion``: ``exposure`` (fraction of the frame interval the shutter is open), ``tremor`` (rig rotation
        sines, rad, 3-7 Hz), ``pans`` (quick there-and-back rotations: start ``t0`` s, ``dur`` s, ``angle``
        [about x, about y] rad).
    ``defocus``: ``aperture_mm`` (entrance pupil), ``focus_mm`` (in-focus depth); blur circle diameter
        ``aperture * f * |1/Z - 1/focus|`` px.
    ``texture``: ``fascia`` (area fraction of pale, nearly textureless fascia), ``fat_pale`` (0..1: fat paler
        and smoother), ``pool`` (a blood pool: ``centre`` (fraction of the view span), ``radius_mm``, ``wobble``
        (boundary harmonics), ``sheen`` (specular gain of the wet surface)) or None, ``seed``.
    ``near_instrument``: an instrument dict like ``SceneParams.instrument`` whose tip comes to
        ``disp_frac`` x the image width of disparity at time ``t_near`` s; or None.
    ``flare``: ``specular_gain`` (highlights this much stronger: they saturate), ``halo`` (glare gain),
        ``halo_px`` (its width).
    ``h264``: ``crf`` of the encoder.
"""
from __future__ import annotations

import numpy as np

_ON = {"haze": 0.6, "pool": 0.5, "near_instrument": 0.35, "pans": 0.7}  # moderate: chance that it is there


def _sines(rng, n: int, amp: float, fmin: float, fmax: float) -> dict:
    return {"amp": (amp * rng.uniform(0.5, 1.0, n) / np.sqrt(n)).tolist(),
            "freq": rng.uniform(fmin, fmax, n).tolist(), "phase": rng.uniform(0, 2 * np.pi, n).tolist()}


def draw_phenomena(rng: np.random.Generator, level: str, z0: float, duration: float, focal_frac: float,
                   baseline: float, width: int) -> dict | None:
    """The phenomena of one recording at ``level`` (``off`` / ``moderate`` / ``strong``).

    ``z0``: the rig's mean distance to the tissue (mm); ``duration`` of the recording (s); ``focal_frac`` =
    rectified focal length / image width and ``baseline`` (mm), which set the near instrument's depth for its
    disparity; ``width`` of a view (px), which scales pixel sizes."""
    if level == "off":
        return None
    strong = level == "strong"
    on = (lambda k: True) if strong else (lambda k: rng.uniform() < _ON[k])  # noqa: E731
    pick = (lambda lo, hi, top: top) if strong else (lambda lo, hi, top: float(rng.uniform(lo, hi)))  # noqa: E731
    s = width / 384.0
    haze = None
    if on("haze"):
        ang = rng.uniform(0, 2 * np.pi, 2)
        speed = rng.uniform(4, 20, 2) * s
        grey = rng.uniform(0.3, 0.5)
        haze = {"strength": pick(0.15, 0.4, 0.6), "coverage": pick(0.2, 0.5, 0.7),
                "colour": (grey * np.array([1.0, 0.96, 0.92])).tolist(), "depth_mm": z0 * pick(0.4, 0.7, 0.7),
                "drift_px_s": [[float(v * np.cos(a)), float(v * np.sin(a))] for v, a in zip(speed, ang, strict=True)],
                "cell_px": pick(25, 50, 120) * s, "seed": int(rng.integers(2**31))}  # strong: diffuse haze
    pans = []
    if on("pans"):
        for _ in range(3 if strong else int(rng.integers(1, 3))):
            dur = pick(0.5, 1.2, rng.uniform(0.4, 0.7))
            amp, direction = np.deg2rad(pick(2.0, 5.0, rng.uniform(5.0, 8.0))), rng.uniform(0, 2 * np.pi)
            pans.append({"t0": float(rng.uniform(0, max(duration - dur, 0.0))), "dur": dur,
                         "angle": [float(amp * np.cos(direction)), float(amp * np.sin(direction))]})
    motion = {"exposure": pick(0.3, 0.7, 1.0),
              "tremor": _sines(rng, 2, np.deg2rad(pick(0.04, 0.12, 0.2)), 3.0, 7.0), "pans": pans}
    defocus = {"aperture_mm": pick(0.2, 0.6, 0.9), "focus_mm": z0 * rng.uniform(0.7, 1.2)}
    pool = None
    if on("pool"):
        pool = {"centre": rng.uniform(-0.25, 0.25, 2).tolist(), "radius_mm": pick(5.0, 12.0, 16.0),
                "wobble": _sines(rng, 3, 0.25, 2, 5), "sheen": rng.uniform(2.0, 3.5)}
        pool["wobble"]["freq"] = [float(round(f)) for f in pool["wobble"]["freq"]]  # whole harmonics of the angle
    texture = {"fascia": pick(0.0, 0.2, 0.35), "fat_pale": pick(0.0, 0.8, 1.0), "pool": pool,
               "seed": int(rng.integers(2**31))}
    near = _near_instrument(rng, pick(0.1, 0.16, 0.2), duration, focal_frac, baseline) if on("near_instrument") \
        else None
    flare = {"specular_gain": pick(1.0, 2.0, 3.0), "halo": pick(0.1, 0.3, 0.5), "halo_px": rng.uniform(6, 12) * s}
    return {"haze": haze, "motion": motion, "defocus": defocus, "texture": texture, "near_instrument": near,
            "flare": flare, "h264": {"crf": int(round(pick(23, 28, 31)))}}


def _near_instrument(rng, disp_frac: float, duration: float, focal_frac: float, baseline: float) -> dict:
    """A shaft that comes close to the lens: its tip (the nearest point: the shaft runs slightly away from the
    camera, ``elev < 0``) reaches depth ``focal * B / (disp_frac * W)`` (front of the tip sphere) at ``t_near``
    and moves about 8-15 mm deeper in between, faster than the far instrument."""
    r = rng.uniform(2.5, 3.5)
    z_min = focal_frac * baseline / disp_frac  # front of the tip sphere at its nearest
    dz = rng.uniform(8, 15)
    freq, t_near = rng.uniform(0.15, 0.4), rng.uniform(0.2, 0.8) * duration
    z_move = {"amp": [dz / 2], "freq": [freq], "phase": [float(1.5 * np.pi - 2 * np.pi * freq * t_near)]}
    zt = z_min + r + dz / 2  # tip centre: z(t) = zt + dz/2 sin(...) >= z_min + r, = at t_near
    tip = [zt * rng.uniform(-0.15, 0.15) / focal_frac, zt * rng.uniform(-0.08, 0.08) / focal_frac, zt]  # near the centre
    return {"radius": r, "tip": tip, "move": [_sines(rng, 2, a, 0.2, 0.6) for a in (1.5, 1.0)] + [z_move],
            "phi": rng.uniform(0, 2 * np.pi), "elev": np.deg2rad(rng.uniform(-8, -2)),
            "swing": _sines(rng, 1, np.deg2rad(6), 0.1, 0.3), "grey": rng.uniform(0.03, 0.06),  # black insulated shaft
            "ks": rng.uniform(0.8, 1.3), "shininess": rng.uniform(30, 80), "band": rng.uniform(15, 30),
            "disp_frac": disp_frac, "t_near": t_near}
