"""models.refine: the variational refinement of disparity maps, on a hand-shifted textured pair."""
import cv2
import numpy as np
import pytest
import torch

from models import refine, scoring
from models.warp import warp_horizontal

H, W = 48, 96
TRUE = 3.4  # px: the right view is the left one shifted left by 3.4 px (left x is seen at x - 3.4)


def _views(shift_right, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Left and right views (1, 3, H, W) in [0, 1] of one band-limited texture T (40 random plane waves of periods
    over 6 px), evaluated analytically: ``left(x) = T(x)``, ``right(x) = T(x + shift_right)`` (a number or an
    (H, W) array), three equal channels, quantised to 8 bits as a camera would."""
    rng = np.random.default_rng(seed)
    omega, phase = rng.uniform(-1.0, 1.0, (40, 2)), rng.uniform(0, 2 * np.pi, 40)
    amp = rng.uniform(0.5, 1.0, 40)
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)

    def tex(xx):
        return sum(c * np.cos(o[0] * xx + o[1] * y + p) for c, o, p in zip(amp, omega, phase, strict=True))

    left, right = tex(x), tex(x + shift_right)
    lo, hi = min(left.min(), right.min()), max(left.max(), right.max())

    def t(v):
        v = np.round((0.1 + 0.8 * (v - lo) / (hi - lo)) * 255) / 255
        return torch.from_numpy(v.astype(np.float32)).expand(1, 3, H, W).clone()

    return t(left), t(right)


def _pair(d: float = TRUE, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A fronto-parallel pair with ``left(x) = right(x - d)`` exactly (``_views``)."""
    return _views(d, seed)


def _inner(a: torch.Tensor) -> torch.Tensor:
    """The pixels away from the borders (the left border's matches fall outside the right view)."""
    return a[..., 6:-6, 10:-6]


@pytest.mark.parametrize("offset", [-0.5, 0.5])
def test_refinement_moves_an_offset_map_towards_the_hand_shifted_disparity(offset):
    left, right = _pair()
    start = torch.full((1, 1, H, W), TRUE + offset)  # half a pixel off everywhere
    d_l, d_r = refine.refine_maps(left, right, start, start.clone())
    for d in (d_l, d_r):  # the right map with its own sign convention
        err = (_inner(d) - TRUE).abs()
        assert float(err.mean()) < 0.06  # 0.5 px -> 0.02 (from below) / 0.03 (from above) measured
        assert float(err.max()) < 0.1
    assert d_l.shape == start.shape and d_l.dtype == start.dtype


def test_the_exact_map_stays_where_it_is():
    left, right = _pair()
    exact = torch.full((1, 1, H, W), TRUE)
    d_l, d_r = refine.refine_maps(left, right, exact, exact.clone())
    assert float((_inner(d_l) - TRUE).abs().max()) < 0.02
    assert float((_inner(d_r) - TRUE).abs().max()) < 0.02


def test_more_warps_go_further():
    """One solver call of 10 iterations linearises once and goes a quarter of the way; each further call re-warps (module doc)."""
    left, right = _pair()
    start = torch.full((1, 1, H, W), TRUE - 0.5)
    errs = [float((_inner(refine.refine_maps(left, right, start, start.clone(), warps=k, iterations=10)[0]) - TRUE)
                  .abs().mean())
            for k in (1, 3)]
    assert 0.25 < errs[0] < 0.45 and errs[1] < 0.4 * errs[0]  # 0.37 -> 0.10 measured


@pytest.mark.parametrize("offset", [-1.5, 1.5])
def test_many_short_calls_go_further_than_few_long_ones(offset):
    """The default schedule (``WARPS`` calls of ``FIXED_POINT_ITERATIONS``: 24 x 2 = 48 iterations) ends closer to
    a hand-shifted disparity than 6 calls of 10 (60 iterations), as on the validation recordings."""
    left, right = _pair()
    start = torch.full((1, 1, H, W), TRUE + offset)

    def err(**kw):
        return float((_inner(refine.refine_maps(left, right, start, start.clone(), **kw)[0]) - TRUE).abs().mean())

    assert refine.WARPS * refine.FIXED_POINT_ITERATIONS < 60
    assert err() < 0.8 * err(warps=6, iterations=10)  # 0.034 / 0.051 against 0.058 / 0.076 measured


def test_refine_flow_sign_convention_against_a_shift():
    """src(x) = dst(x + flow): the left image is the right one read 3.4 px to the left, so flow = -3.4."""
    left, right = _pair()
    gl, gr = refine.grey_u8(left)[0], refine.grey_u8(right)[0]
    flow = refine.refine_flow(gl, gr, np.full((H, W), -3.0, np.float32))
    assert abs(float(flow[6:-6, 10:-6].mean()) + TRUE) < 0.1  # from 0.4 px off


def test_grey_matches_opencv():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (2, 20, 30, 3), dtype=np.uint8)
    t = torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 255
    ref = np.stack([cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in rgb])
    np.testing.assert_array_equal(refine.grey_u8(t), ref)


def test_result_does_not_depend_on_the_opencv_thread_count():
    left, right = _pair()
    start = torch.full((1, 1, H, W), TRUE - 0.5)
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1)
        one = refine.refine_maps(left, right, start, start.clone())
        others = []
        for n in (2, 4, 8):
            cv2.setNumThreads(n)
            others.append(refine.refine_maps(left, right, start, start.clone()))
    finally:
        cv2.setNumThreads(before)
    for other in others:
        assert torch.equal(one[0], other[0]) and torch.equal(one[1], other[1])


def test_disparities_stay_non_negative():
    """A pair whose photometric optimum is a negative disparity (-1 px): the refined maps are clamped at 0."""
    left, right = _pair(-1.0)
    start = torch.full((1, 1, H, W), 0.3)
    d_l, d_r = refine.refine_maps(left, right, start, start.clone())
    for d in (d_l, d_r):
        assert float(d.min()) == 0.0 and float((d == 0).float().mean()) > 0.2


def _slanted_pair(a: float = 2.0, b: float = 0.1, seed: int = 3):
    """A slanted plane: ``D_l(x) = a + b x``, so ``D_r(x') = a + b (x' + a) / (1 - b)`` on the right view's
    grid (the right pixel x' = x - D_l(x) sees the left pixel x); the two maps differ at every column (by
    ``b D_l / (1 - b)``, 0.2-1.3 px here). Views (``_views``): ``left(x) = T(x)``, ``right(x') = T(x' + D_r(x'))``.
    Returns left, right and the two true maps (1, 1, H, W)."""
    x = np.mgrid[0:H, 0:W][1].astype(np.float64)
    d_l = a + b * x
    d_r = a + b * (x + a) / (1 - b)
    left, right = _views(d_r, seed)

    def as_map(m):
        return torch.from_numpy(m.astype(np.float32))[None, None]

    return left, right, as_map(d_l), as_map(d_r)


def test_each_map_is_refined_on_its_own_view():
    """Slanted plane (the maps differ by 0.75 px on average): each true map stays where it is, each map offset by
    0.5 px, or started from the other view's map, ends near its own truth, far from the other view's."""
    left, right, t_l, t_r = _slanted_pair()

    def err(d, t):
        return float((_inner(d) - _inner(t)).abs().mean())

    for start_l, start_r, tol in ((t_l, t_r, 0.06), (t_l - 0.5, t_r - 0.5, 0.08), (t_r, t_l, 0.12)):
        d_l, d_r = refine.refine_maps(left, right, start_l, start_r)
        assert err(d_l, t_l) < tol and err(d_r, t_r) < tol  # measured 0.035-0.037 / 0.045-0.081
        assert err(d_l, t_r) > 0.5 and err(d_r, t_l) > 0.5


def test_a_batch_equals_its_frames_one_by_one():
    """The batch's maps are refined side by side in threads: the same bytes as each frame alone."""
    pairs = [_pair(d, seed=s) for d, s in ((3.4, 0), (2.0, 1), (5.1, 2))]
    left, right = torch.cat([p[0] for p in pairs]), torch.cat([p[1] for p in pairs])
    start = torch.stack([torch.full((1, H, W), v) for v in (3.0, 2.3, 4.8)])
    d_l, d_r = refine.refine_maps(left, right, start, start + 0.1)
    for i in range(3):
        gl, gr = refine.grey_u8(left[i:i + 1])[0], refine.grey_u8(right[i:i + 1])[0]
        want_l = np.maximum(-refine.refine_flow(gl, gr, -start[i, 0].numpy()), 0)
        want_r = np.maximum(refine.refine_flow(gr, gl, start[i, 0].numpy() + 0.1), 0)
        li, ri = left[i:i + 1], right[i:i + 1]  # then the propagation, frame by frame too
        want_l = refine.propagate(torch.from_numpy(want_l)[None, None], li, ri, -1)[0, 0].numpy()
        want_r = refine.propagate(torch.from_numpy(want_r)[None, None], ri, li, +1)[0, 0].numpy()
        np.testing.assert_array_equal(d_l[i, 0].numpy(), want_l)
        np.testing.assert_array_equal(d_r[i, 0].numpy(), want_r)


def test_float64_maps_stay_float64():
    left, right = _pair()
    start = torch.full((1, 1, H, W), TRUE, dtype=torch.float64)
    d_l, d_r = refine.refine_maps(left, right, start, start.clone())
    assert d_l.dtype == torch.float64 and d_r.dtype == torch.float64


def test_bad_shapes_are_refused():
    left, right = _pair()
    with pytest.raises(ValueError, match="disparities must be"):
        refine.refine_maps(left, right, torch.zeros(1, 1, H, W), torch.zeros(1, 1, H, W - 2))
    with pytest.raises(ValueError, match="do not match"):
        refine.refine_maps(left, right, torch.zeros(1, 1, H // 2, W), torch.zeros(1, 1, H // 2, W))
    with pytest.raises(ValueError, match="do not match"):
        refine.refine_maps(left, right[..., :-2], torch.zeros(1, 1, H, W), torch.zeros(1, 1, H, W))
    with pytest.raises(ValueError, match="images must be"):
        refine.grey_u8(torch.zeros(1, 1, H, W))
    g = np.zeros((H, W), np.uint8)
    with pytest.raises(ValueError, match="uint8"):
        refine.refine_flow(g.astype(np.float32), g, np.zeros((H, W), np.float32))
    with pytest.raises(ValueError, match="one shape"):
        refine.refine_flow(g, g[:, :-1], np.zeros((H, W), np.float32))


def test_postprocess_refines_then_propagates_then_fills():
    """``scoring.postprocess``: the refined (and propagated) maps, then the fill of ``fill=True`` on them; without
    the propagation the solver's own maps; 0 calls: the maps as they were."""
    left, right = _pair()
    start = torch.full((1, 1, H, W), TRUE - 0.5)
    want_l, want_r = refine.refine_maps(left, right, start, start.clone())
    got_l, got_r = scoring.postprocess(start, start.clone(), (left, right), scoring.PostprocessConfig(fill=False))
    assert torch.equal(got_l, want_l) and torch.equal(got_r, want_r)
    from models.occlusion import fill_occlusions
    f_l, f_r = fill_occlusions(want_l, want_r)
    got_l, got_r = scoring.postprocess(start, start.clone(), (left, right), scoring.POSTPROCESS)
    assert torch.equal(got_l, f_l) and torch.equal(got_r, f_r)
    solver_l, _ = refine.refine_maps(left, right, start, start.clone(), propagation=False)
    no_prop = scoring.PostprocessConfig(propagate=False, fill=False)
    assert torch.equal(scoring.postprocess(start, start.clone(), (left, right), no_prop)[0], solver_l)
    same_l, _ = scoring.postprocess(start, start.clone(), (left, right), scoring.RAW)
    assert torch.equal(same_l, start)


def test_postprocess_config_checks_its_calls_and_keys_the_propagation():
    assert scoring.PostprocessConfig(3).refine_calls == 3 and not scoring.PostprocessConfig(0).refines
    assert scoring.PostprocessConfig(0).propagate is False  # a step of the refinement: off with it
    for bad in (-1, refine.MAX_WARPS + 1, 2.5, "3", True):
        with pytest.raises(ValueError, match="refinement calls"):
            scoring.PostprocessConfig(bad)
    assert scoring.POSTPROCESS.refine_settings() == refine.settings()  # the default count: one key
    assert scoring.RAW.refine_settings() is False
    assert scoring.PostprocessConfig(propagate=False).refine_settings() == {**refine.settings(), "propagate": False}


# ----------------------------------------------------------------------------------------------
# neighbour propagation


def _band_pair():
    """The two-plane scene (background 4 px, a nearer band 9 px) as (1, 3, H, W) float tensors, and its GT."""
    from helpers import two_plane_scene

    left, right, gl, gr, _, _ = two_plane_scene(96, 48, d_bg=4, d_fg=9, fg=(40, 64))
    t = lambda a: torch.from_numpy(a).permute(2, 0, 1)[None].float() / 255  # noqa: E731
    return t(left), t(right), torch.from_numpy(np.nan_to_num(gl, nan=4.0))[None, None]


def test_propagation_snaps_a_blurred_depth_edge_and_keeps_flat_regions():
    left, right, gt = _band_pair()
    ramp = torch.nn.functional.avg_pool2d(gt, (1, 5), 1, (0, 2), count_include_pad=False)  # edges blurred over 5 px
    out = refine.propagate(ramp, left, right, -1)
    flat = (torch.nn.functional.max_pool2d(ramp, 3, 1, 1) == -torch.nn.functional.max_pool2d(-ramp, 3, 1, 1))
    assert torch.equal(out[flat], ramp[flat])  # every candidate equal: nothing to choose
    edge = ~flat
    err_before, err_after = (ramp - gt).abs()[edge].mean(), (out - gt).abs()[edge].mean()
    # one pass moves a value by one neighbour: 1.00 -> 0.60 px measured (the ramp's middle keeps ramp values)
    assert float(err_after) < 0.7 * float(err_before)
    exact = refine.propagate(gt, left, right, -1)  # the true map explains the images best off the occlusions
    assert float((exact - gt).abs()[..., 8:-8].mean()) < 0.2


def test_propagation_takes_one_of_the_neighbours_values():
    rng = np.random.default_rng(0)
    d = torch.from_numpy(rng.uniform(2, 6, (2, 1, 12, 20)).astype(np.float32))
    img = torch.from_numpy(rng.uniform(0, 1, (2, 3, 12, 20)).astype(np.float32))
    out = refine.propagate(d, img, img.flip(-1), +1)
    padded = torch.nn.functional.pad(d, (1, 1, 1, 1), mode="replicate")
    neigh = torch.stack([padded[..., i:i + 12, j:j + 20] for i in range(3) for j in range(3)])
    assert bool((neigh == out[None]).any(0).all()) and out.dtype == d.dtype and out.shape == d.shape


def test_propagation_refuses_bad_input():
    d, img = torch.zeros(1, 1, 8, 8), torch.zeros(1, 3, 8, 8)
    with pytest.raises(ValueError, match="must be"):
        refine.propagate(d[0], img, img, -1)
    with pytest.raises(ValueError, match="must be"):
        refine.propagate(d, img, img[..., :4], -1)
    with pytest.raises(ValueError, match="window odd"):
        refine.propagate(d, img, img, -1, window=2)
    assert refine.settings()["propagate"] == {"radius": refine.PROPAGATE_RADIUS, "window": refine.PROPAGATE_WINDOW}


def _propagate_by_argmin(d, src, ref, sign, radius=1, window=3):
    """The propagation written directly: every candidate's box-mean cost stacked, ``argmin`` over them."""
    h, w = d.shape[-2:]
    k = 2 * radius + 1
    padded = torch.nn.functional.pad(d, (radius,) * 4, mode="replicate")
    cands = torch.stack([padded[..., i:i + h, j:j + w] for i in range(k) for j in range(k)])
    costs = torch.stack([torch.nn.functional.avg_pool2d(
        (src - warp_horizontal(ref, c, sign)).abs().mean(1, keepdim=True), window, 1, window // 2,
        count_include_pad=False) for c in cands])
    return cands.gather(0, costs.argmin(0, keepdim=True))[0]


@pytest.mark.parametrize("radius, window", [(1, 3), (2, 5), (1, 1)])
def test_propagation_equals_the_argmin_over_stacked_costs(radius, window):
    """The running minimum picks what ``argmin`` picks, bit for bit: ties (quarter-pixel maps on a flat-topped
    image give equal costs) go to the first candidate in row-major order, a NaN cost counts as the smallest."""
    rng = np.random.default_rng(3)
    d = torch.from_numpy(rng.integers(0, 40, (2, 1, 24, 40)).astype(np.float32) / 4)
    img = torch.from_numpy(np.clip(rng.uniform(-0.3, 1.3, (2, 3, 24, 40)), 0, 1).astype(np.float32))
    ref = img.roll(-2, -1)
    d[1, 0, 5, 7] = float("nan")
    for sign in (-1, +1):
        want = _propagate_by_argmin(d, img, ref, sign, radius, window)
        got = refine.propagate(d, img, ref, sign, radius, window)
        assert torch.equal(got.nan_to_num(-1.0), want.nan_to_num(-1.0))
    assert int(torch.isnan(refine.propagate(d, img, ref, -1, radius, window)).sum()) > 0  # the NaN won somewhere


@pytest.mark.parametrize("window", [1, 3, 5])
def test_box_mean_is_avg_pool_without_the_padding_bit_for_bit(window):
    x = torch.from_numpy(np.random.default_rng(window).exponential(3.0, (2, 4, 7, 11)).astype(np.float32))
    want = torch.nn.functional.avg_pool2d(x, window, 1, window // 2, count_include_pad=False)
    assert torch.equal(refine.box_mean(x, window), want)
    assert torch.equal(refine.box_mean(torch.ones(1, 1, 5, 6), window), torch.ones(1, 1, 5, 6))  # own counts
