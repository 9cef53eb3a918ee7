"""Synthetic set version 3 and 4's in-vivo phenomena: each acts as stated (haze, motion blur, defocus, low texture,
near-lens instrument, flare, compression), and the ground truth stays exact with every one of them on."""
from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from pipeline import synth
from pipeline.synth import effects, render, scene

# every phenomenon on ("strong"), tiny; the recording has the far instrument too (test split)
STRONG = synth.SynthConfig(recordings=1, frames=5, size=(128, 64), seed=3, splits=("test",), levels=("strong",))


@pytest.fixture(scope="module")
def strong_scene() -> synth.Scene:
    spec = synth.recording_specs(STRONG)[0]
    return synth.build_scene(synth.draw_scene_params(STRONG, spec))


def _noise_image(seed=0, shape=(64, 96)) -> np.ndarray:
    return np.random.default_rng(seed).random((*shape, 3)).astype(np.float32)


def _warp(src: np.ndarray, disp: np.ndarray, sign: float) -> np.ndarray:
    h, w = disp.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(src.astype(np.float32), xs + sign * disp, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


# --- the set: splits and levels ----------------------------------------------------------------------
def test_default_splits_and_levels():
    specs = synth.recording_specs(synth.DEFAULT)
    assert [s.id for s in specs] == [f"synth{i:02d}" for i in range(29)]
    assert [s.split for s in specs] == ["train"] * 8 + ["test", "val", "test", "val", "val"] + ["train"] * 16
    assert [s.phenomena for s in specs] == (["moderate"] * 8 + ["off", "moderate", "strong", "moderate", "moderate"]
                                            + ["moderate"] * 16)
    # 24 training scenes of 100 frames, the test and validation recordings 300
    assert [synth.frames_of(synth.DEFAULT, s) for s in specs] == [100] * 8 + [300] * 5 + [100] * 16
    assert specs[8].layout == specs[10].layout == "side-by-side" and specs[10].instrument
    clean = synth.draw_scene_params(synth.DEFAULT, specs[8])
    assert clean.phenomena is None
    # the clean recording is the same scene whatever the others' phenomena: its draw ignores the level stream
    plain = synth.SynthConfig(recordings=10, val=1)
    assert dataclasses.asdict(synth.draw_scene_params(plain, synth.recording_specs(plain)[8])) == \
        dataclasses.asdict(clean)


def test_moderate_strengths_vary_and_strong_is_on_top():
    p = [synth.draw_scene_params(synth.DEFAULT, s).phenomena for s in synth.recording_specs(synth.DEFAULT)[:8]]
    assert len({round(x["defocus"]["aperture_mm"], 3) for x in p}) == 8  # varied
    assert any(x["haze"] is None for x in p) and any(x["haze"] is not None for x in p)
    strong = synth.draw_scene_params(synth.DEFAULT, synth.recording_specs(synth.DEFAULT)[10]).phenomena
    assert all(strong[k] is not None for k in ("haze", "near_instrument")) and strong["texture"]["pool"]
    for x in p:
        assert x["defocus"]["aperture_mm"] < strong["defocus"]["aperture_mm"]
        assert x["motion"]["exposure"] < strong["motion"]["exposure"]
        assert x["h264"]["crf"] < strong["h264"]["crf"]


@pytest.mark.parametrize("kw, text", [
    ({"recordings": 2, "splits": ("train",)}, "splits must give"),
    ({"recordings": 2, "splits": ("train", "tst")}, "splits must give"),
    ({"recordings": 2, "levels": ("off", "extreme")}, "levels must give"),
])
def test_config_refuses_bad_splits_and_levels(kw, text):
    with pytest.raises(ValueError, match=text):
        synth.SynthConfig(**kw)


def test_explicit_splits_and_levels_reach_the_specs():
    cfg = synth.SynthConfig(recordings=3, splits=("val", "train", "test"), levels=("strong", "off", "moderate"))
    assert [(s.split, s.phenomena) for s in synth.recording_specs(cfg)] == \
        [("val", "strong"), ("train", "off"), ("test", "moderate")]


# --- haze ----------------------------------------------------------------------------------------------
def test_haze_lowers_contrast_by_the_stated_factor():
    img = _noise_image()
    for strength in (0.2, 0.6):
        out = effects.haze(img, np.ones(img.shape[:2]), strength, [0.4, 0.38, 0.36])
        np.testing.assert_allclose(out.std((0, 1)), (1 - strength) * img.std((0, 1)), rtol=1e-4)
        assert np.all(np.abs(out.mean((0, 1)) - 0.4) < np.abs(img.mean((0, 1)) - 0.4))  # toward the smoke
    assert np.array_equal(effects.haze(img, np.zeros(img.shape[:2]), 0.6, [0.4] * 3), img)


def test_smoke_drifts_and_differs_between_views(strong_scene):
    hz = strong_scene.params.phenomena["haze"]
    d0, d1 = render._smoke_density(strong_scene, 0.0, 0), render._smoke_density(strong_scene, 0.0, 1)
    assert 0.2 < (d0 > 0).mean() and d0.max() == 1.0  # smoke covers a good part of the image at strong level
    assert np.abs(d0 - d1).mean() > 0.02  # the views differ...
    shift = strong_scene.f * strong_scene.baseline / hz["depth_mm"]  # ...by the smoke layer's parallax
    back = _warp(d0[..., None].repeat(3, -1), np.full(d0.shape, shift, np.float32), 1.0)[..., 0]
    inner = (slice(4, -4), slice(4, -int(shift) - 4))
    assert np.abs(back - d1)[inner].mean() < 0.1 * np.abs(d0 - d1)[inner].mean()
    later = render._smoke_density(strong_scene, 1.0, 0)
    assert np.abs(later - d0).mean() > 0.02  # it drifts



def test_strong_haze_leaves_the_tissue_the_photometric_optimum():
    """The hard test recording's dense haze (strength 0.6 over 70 %) costs a matcher some accuracy but is no
    surface of its own: SGBM still finds the tissue the GT holds (here about 2.2 px against 1.5 without the
    smoke; the smoke's own parallax is some 13 px more than the tissue's). Version 3's fine-grained layer at
    0.4 z0 was one: SGBM followed it, 15-24 px off the GT where it was 1 px with the smoke removed."""
    from pipeline import baselines
    spec = synth.recording_specs(synth.DEFAULT)[10]
    sc = synth.build_scene(synth.draw_scene_params(synth.DEFAULT, spec))
    w, h = synth.DEFAULT.size
    sgbm = baselines.SGBM(baselines.default_num_disparities(w), (w, h))

    def epe() -> float:
        obs = render.render_observed_pair(sc, 120)
        ok = ~obs["occ_left"]
        return float(np.abs(sgbm(obs["left"], obs["right"])[0] - obs["disp_left"])[ok].mean())

    hazy = epe()
    sc.smoke = None
    assert hazy < epe() + 1.5

# --- motion blur -------------------------------------------------------------------------------------
def _grad_energy(img: np.ndarray) -> tuple[float, float]:
    g = img.mean(-1)
    return float(np.square(np.diff(g, axis=1)).mean()), float(np.square(np.diff(g, axis=0)).mean())


def test_motion_blur_is_directional_along_the_motion():
    """Motion along x smears stripes that vary along x and leaves stripes that vary along y alone."""
    x = np.arange(96, dtype=np.float32)
    across = np.broadcast_to((0.5 + 0.4 * np.sin(2 * np.pi * x / 8))[None, :, None], (64, 96, 3)).copy()
    along = np.ascontiguousarray(across[:64, :64].transpose(1, 0, 2))  # varies along y
    zero = np.zeros((64, 96), np.float32)
    blurred = effects.motion_blur(across, zero + 6.0, zero)  # 6 px to the right while the shutter is open
    inner = (slice(None), slice(8, -8))
    assert blurred[inner].std() < 0.3 * across[inner].std()
    z64 = np.zeros((64, 64), np.float32)
    np.testing.assert_allclose(effects.motion_blur(along, z64 + 6.0, z64)[:, 8:-8], along[:, 8:-8], atol=1e-5)
    np.testing.assert_allclose(effects.motion_blur(along, z64, z64 + 6.0).std(), 0.3 * along.std(), rtol=0.7)
    assert effects.motion_blur(across, zero + 0.2, zero) is across  # under half a pixel: sharp


def test_image_motion_follows_the_pan(strong_scene):
    """During a pan the tissue's image motion is large and coherent; it scales with the exposure."""
    p = strong_scene.params
    pan = p.phenomena["motion"]["pans"][0]
    t = pan["t0"] + pan["dur"] / 4  # the fastest part of the bump
    _, depth, obj = render._render_canvas(strong_scene, t, specular=False)
    v = render._image_motion(strong_scene, t, depth, obj, 0.04)
    tissue = obj[0] == 0
    speed = np.hypot(v[0, 0], v[1, 0])[tissue]
    assert np.median(speed) > 1.0  # px during 1/25 s
    half = render._image_motion(strong_scene, t, depth, obj, 0.02)
    np.testing.assert_allclose(np.hypot(half[0, 0], half[1, 0])[tissue], speed / 2, rtol=0.05, atol=0.02)


# --- defocus -------------------------------------------------------------------------------------------
def test_defocus_grows_with_distance_from_the_focal_depth():
    depth = np.array([20.0, 40.0, 60.0, 90.0, 150.0], np.float32)
    c = effects.blur_circle(depth, 0.5, 60.0, 350.0)
    assert c[2] == pytest.approx(0, abs=1e-5) and c[0] > c[1] > 0 and c[4] > c[3] > 0
    img = _noise_image(shape=(40, 200))
    diam = np.repeat(np.linspace(0, 12, 5), 40)[None, :].repeat(40, 0).astype(np.float32)  # 5 bands of 40 px
    out = effects.defocus(img, diam)
    energy = [_grad_energy(out[:, 40 * k + 4:40 * k + 36])[0] for k in range(5)]
    assert np.array_equal(out[:, :40], img[:, :40])  # in focus: untouched
    assert all(a > b for a, b in zip(energy, energy[1:], strict=False)), energy


# --- low texture -----------------------------------------------------------------------------------------
def test_low_texture_regions_are_low_texture(strong_scene):
    p = strong_scene.params
    ny, nx = strong_scene.texture.shape[:2]
    res, (x0, y0) = strong_scene.res_tex, strong_scene.grid_origin
    X = (x0 + res * np.arange(nx, dtype=np.float32))[None, :]
    Y = (y0 + res * np.arange(ny, dtype=np.float32))[:, None]
    pool = cv2.erode((scene._pool_mask(p, X, Y) > 0.99).astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    lum = strong_scene.texture[..., :3].mean(-1)
    local = np.abs(lum / cv2.GaussianBlur(lum, (0, 0), 3) - 1)  # fine texture, relative to the brightness
    assert pool.sum() > 100
    assert local[pool].mean() < 0.2 * local[~pool].mean()  # a blood pool is nearly uniform...
    assert strong_scene.texture[..., 3][pool].mean() > 1.5 * strong_scene.texture[..., 3][~pool].mean()  # ...wet
    clean = dataclasses.replace(p, phenomena=None)
    plain = scene._texture(clean, (ny, nx), res, strong_scene.grid_origin)[..., :3].mean(-1)
    plain_local = np.abs(plain / cv2.GaussianBlur(plain, (0, 0), 3) - 1)
    assert local.mean() < 0.8 * plain_local.mean()  # fascia, pale fat and the pool: less texture overall
    # the pool's surface is flat (a liquid level)
    (gx0, gy0), rg = strong_scene.grid_origin, strong_scene.res_geo
    gny, gnx = strong_scene.h0.shape
    gpool = scene._pool_mask(p, (gx0 + rg * np.arange(gnx, dtype=np.float32))[None, :],
                             (gy0 + rg * np.arange(gny, dtype=np.float32))[:, None]) == 1.0
    assert gpool.sum() > 20 and strong_scene.h0[gpool].std() < 1e-4


# --- near-lens instrument --------------------------------------------------------------------------------
def test_near_instrument_reaches_the_stated_disparity(strong_scene):
    ins = strong_scene.params.phenomena["near_instrument"]
    assert ins["disp_frac"] == 0.2
    frame = int(round(ins["t_near"] * STRONG.fps))
    r = synth.render_ideal_pair(strong_scene, frame, specular=False)
    w = STRONG.size[0]
    frac = r["disp_left"].max() / w
    assert frac == pytest.approx(0.2, rel=0.03) and frac < 0.3  # the networks' bound: max_disp 0.3 of the width
    assert r["depth_left"].min() >= synth.DEPTH_RANGE_MM[0]


# --- flare -------------------------------------------------------------------------------------------------
def test_flare_saturates_and_is_view_dependent(strong_scene):
    p = strong_scene.params
    dull = dataclasses.replace(strong_scene, params=dataclasses.replace(
        p, phenomena={**p.phenomena, "flare": {**p.phenomena["flare"], "specular_gain": 1.0}}))
    sat = lambda img: img.min(-1) == 255  # noqa: E731
    hot, cold = synth.render_ideal_pair(strong_scene, 0), synth.render_ideal_pair(dull, 0)
    assert sat(hot["left"]).mean() > 2 * max(sat(cold["left"]).mean(), 1e-3)
    # view-dependent: the right view warped by the GT misses the left view's highlights, unlike without specular
    flat = synth.render_ideal_pair(strong_scene, 0, specular=False)
    ok = ~hot["occ_left"]
    errs = [np.abs(_warp(r["right"] / 255.0, r["disp_left"], -1.0) - r["left"] / 255.0).mean(-1)[ok].mean()
            for r in (hot, flat)]
    assert errs[0] > 3 * errs[1], errs
    # the halo brightens only around what is above the threshold
    img = np.full((40, 40, 3), 0.3, np.float32)
    img[18:22, 18:22] = 3.0
    out = effects.flare(img, 0.5, 8.0)
    assert out[10, 20, 0] > 0.3 + 1e-3 and out[0, 0, 0] < out[10, 20, 0]
    assert effects.flare(np.full((40, 40, 3), 0.3, np.float32), 0.5, 8.0)[0, 0, 0] == pytest.approx(0.3)


# --- the ground truth with every phenomenon on -----------------------------------------------------------
def test_gt_stays_exact_with_every_phenomenon(strong_scene):
    """Warping the ideal right view (no specular: the only view-dependent shading) by the left GT reproduces
    the ideal left view off occlusions, with the near-lens instrument, the blood pool, fascia and pale fat in
    the scene; the observed pair (haze, blur, glare) differs from it, and its GT is the ideal pair's."""
    ph = strong_scene.params.phenomena
    assert all(ph[k] is not None for k in ("haze", "near_instrument")) and ph["texture"]["pool"] is not None
    for frame in (0, STRONG.frames - 1):
        r = synth.render_ideal_pair(strong_scene, frame, specular=False)
        left, right = r["left"] / 255.0, r["right"] / 255.0
        for img, other, disp, occ, sign in ((left, right, r["disp_left"], r["occ_left"], -1.0),
                                            (right, left, r["disp_right"], r["occ_right"], 1.0)):
            err = np.abs(_warp(other, disp, sign) - img).mean(-1)
            assert err[~occ].mean() < 2 / 255, err[~occ].mean() * 255
            assert np.abs(_warp(other, disp + 1.0, sign) - img).mean(-1)[~occ].mean() > 3 * err[~occ].mean()
        seen = synth.render_observed_pair(strong_scene, frame)
        ideal = synth.render_ideal_pair(strong_scene, frame)
        assert np.array_equal(seen["disp_left"], ideal["disp_left"])
        assert np.abs(seen["left"].astype(float) - ideal["left"]).mean() > 10


# --- compression and the files -----------------------------------------------------------------------------
def test_recording_files_record_the_phenomena(tmp_path):
    cfg = synth.SynthConfig(recordings=1, frames=3, size=(64, 32), seed=1, splits=("test",), levels=("strong",))
    spec = synth.recording_specs(cfg)[0]
    info = synth.write_recording(cfg, spec, tmp_path)
    saved = json.loads((tmp_path / "scene.json").read_text())
    assert saved["phenomena"] == "strong" and saved["params"]["phenomena"]["h264"]["crf"] == info["h264"]["crf"]
    assert info["h264"]["crf"] > 18 and info["h264"]["kbit_s"] > 0
    assert saved["max_disparity_frac"] < 0.3
    with np.load(tmp_path / "gt_disparity.npz") as z:
        assert int(z["scale"]) == synth.GT_SCALE and z["left"].dtype == np.uint16
