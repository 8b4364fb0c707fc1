"""The single-image defocus map reference (seed 001) against the equations it implements.

Ideal edges are rendered by 8× supersampling and area averaging, so a perfectly sharp edge has
the pixel's own box spread, variance 1/12 px²; the tests compare with ``√(σ² + 1/12)``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from kernels.defocus_map import reference as ref
from kernels.defocus_map.propagation import (
    matting_laplacian,
    propagate_by_matting,
    propagate_by_segments,
)
from kernels.defocus_map.segmentation import l0_smooth, segment
from kernels.render import gaussian_blur

PIXEL_VARIANCE = 1.0 / 12.0


def supersampled(shape: tuple[int, int], inside, ss: int = 8) -> np.ndarray:
    """Area-averaged indicator of ``inside(y, x)`` (pixel centres at integers)."""
    h, w = shape
    yy, xx = np.mgrid[0 : h * ss, 0 : w * ss].astype(np.float64)
    yy, xx = (yy + 0.5) / ss - 0.5, (xx + 0.5) / ss - 0.5
    fine = inside(yy, xx).astype(np.float32)
    return cv2.resize(fine, (w, h), interpolation=cv2.INTER_AREA)


def step_image(sigma: float, angle_deg: float, shape=(81, 81)) -> np.ndarray:
    t = math.radians(angle_deg)
    c = ((shape[0] - 1) / 2 + 0.3, (shape[1] - 1) / 2 + 0.2)
    img = supersampled(shape, lambda y, x: (x - c[1]) * math.cos(t) + (y - c[0]) * math.sin(t)
                       > 0)
    return gaussian_blur(0.2 + 0.5 * img, sigma)


def interior(mask: np.ndarray, margin: int) -> np.ndarray:
    out = mask.copy()
    out[:margin], out[-margin:], out[:, :margin], out[:, -margin:] = False, False, False, False
    return out


def edge_blur_of(img: np.ndarray, params: ref.DefocusMapParams, margin: int = 16):
    fields = ref.edge_fields(img, params, 0.0)
    _, scale = ref.image_statistics(img, params)
    edges = interior(ref.canny_edges(fields, params, 0.0, scale), margin)
    return fields, edges


def test_log_parabola_peak_is_exact_on_gaussian_samples():
    rng = np.random.default_rng(0)
    peak, t0, width = rng.uniform(0.1, 2, 50), rng.uniform(-0.5, 0.5, 50), rng.uniform(1, 6, 50)

    def f(t):
        return peak * np.exp(-((t - t0) ** 2) / (2 * width**2))

    np.testing.assert_allclose(ref.log_parabola_peak(f(-1.0), f(0.0), f(1.0)), peak, rtol=1e-12)
    # not a maximum within one sample: the largest sample
    assert ref.log_parabola_peak(np.array(1.0), np.array(2.0), np.array(3.0)) == 3.0


@pytest.mark.parametrize("sigma", [0.3, 1.0, 2.5, 6.0])
def test_blur_from_ratio_inverts_eq9(sigma):
    s0, sd = 1.0, 1.0
    total = sigma**2 + sd**2
    step_r = math.sqrt((total + s0**2) / total)  # Eq. 9 with the operator's spread
    line_r = (total + s0**2) / total
    assert ref.blur_from_ratio(np.array(step_r), s0, sd, 8.0) == pytest.approx(sigma, rel=1e-9)
    assert ref.line_blur_from_ratio(np.array(line_r), s0, sd, 8.0) == pytest.approx(sigma,
                                                                                   rel=1e-9)
    # no measurable re-blur: the cap
    assert ref.blur_from_ratio(np.array(1.0), s0, sd, 8.0) == 8.0


@pytest.mark.parametrize("sigma", [1.0, 2.0, 4.0, 6.0])
@pytest.mark.parametrize("angle", [0.0, 20.0, 45.0])
def test_step_edges_give_their_blur(sigma, angle):
    """Eq. 7-10 on a blurred straight step: within 2 % plus 0.03 px of the true spread."""
    fields, edges = edge_blur_of(step_image(sigma, angle), ref.DefocusMapParams())
    assert edges.sum() > 40
    est = fields.sigma[0][edges]
    expected = math.sqrt(sigma**2 + PIXEL_VARIANCE)
    assert np.abs(est - expected).max() <= 0.02 * expected + 0.03
    assert not fields.line[edges].any()


def test_thin_lines_need_the_line_model():
    """A 1-px line blurred by σ = 3: the step model reads σ/√2, the line model σ."""
    img = gaussian_blur(0.2 + 0.5 * supersampled((81, 81), lambda y, x: np.abs(x - 40.2) < 0.5),
                        3.0)
    expected = math.sqrt(9.0 + 2 * PIXEL_VARIANCE)  # the line's own width adds 1/12 too
    auto, edges = edge_blur_of(img, ref.DefocusMapParams())
    assert edges.sum() > 40 and auto.line[edges].all()
    assert np.median(auto.sigma[0][edges]) == pytest.approx(expected, rel=0.05)
    step, edges = edge_blur_of(img, ref.DefocusMapParams(edge_model="step"))
    assert np.median(step.sigma[0][edges]) < 0.8 * expected


@pytest.mark.parametrize("width", [3.0, 5.0])
def test_an_in_focus_bar_is_two_steps_not_a_line(width):
    """A sharp bar a few px wide meets the polarity test (its other flank is near), and the
    line formula reads it as blurred (0.75-1.9 px for widths 2-6 at σd = 2); its step
    reading is the anti-aliasing only (σ² ≤ 1/12 px²), below ``line_min_blur``."""
    img = 0.2 + 0.5 * supersampled((81, 81), lambda y, x: np.abs(x - 40.2) < width / 2)
    fields, edges = edge_blur_of(img, ref.DefocusMapParams())
    assert edges.sum() > 40 and not fields.line[edges].any()
    assert np.median(fields.sigma[0][edges]) <= math.sqrt(PIXEL_VARIANCE) + 0.05
    # without the floor (the earlier rule) the same bar is a line and reads blurred
    old, edges = edge_blur_of(img, ref.DefocusMapParams(line_min_blur=0.0))
    assert old.line[edges].all() and np.median(old.sigma[0][edges]) > 0.5


def test_noise_gradient_variance_matches_white_noise():
    rng = np.random.default_rng(3)
    noise = rng.normal(0, 0.05, (400, 400))
    gx, gy = ref.gaussian_gradient(noise, 1.3, 4.0)
    measured = float(np.mean(gx**2 + gy**2))
    assert measured == pytest.approx(ref.noise_gradient_variance(1.3, 4.0, 0.05), rel=0.05)


def test_derivative_taps_have_unit_ramp_response():
    ramp = np.tile(np.arange(40, dtype=np.float64) * 0.01, (30, 1))
    gx, gy = ref.gaussian_gradient(ramp, 1.7, 4.0)
    np.testing.assert_allclose(gx[:, 10:-10], 0.01, rtol=1e-12)
    np.testing.assert_allclose(gy, 0.0, atol=1e-15)


def test_multiscale_estimates_agree_on_steps_and_are_combined():
    params = ref.DefocusMapParams(reblur_sigmas=(1.0, 2.0))
    fields, edges = edge_blur_of(step_image(3.0, 10.0), params)
    sigma, error, agree = ref.combine_scales(fields, edges, params)
    assert np.isfinite(sigma[edges]).all() and (agree[edges] > 0.9).all()
    assert np.nanmedian(sigma) == pytest.approx(math.sqrt(9 + PIXEL_VARIANCE), rel=0.02)
    assert (error[edges] <= fields.error[:, edges].min(axis=0) + 1e-6).all()


def brute_force_guided(guide, values, weights, r, eps):
    """Eq. 12-13 window by window: weighted least squares, then the weighted model average."""
    h, w = guide.shape
    pad = lambda a: np.pad(a, r, mode="symmetric")  # noqa: E731
    gi, pv, wt = pad(guide), pad(np.nan_to_num(values)), pad(weights)
    a, b, n = (np.zeros((h, w)) for _ in range(3))
    for y in range(h):
        for x in range(w):
            win = (slice(y, y + 2 * r + 1), slice(x, x + 2 * r + 1))
            ww, ii, pp = wt[win], gi[win], pv[win]
            n[y, x] = ww.sum()
            if n[y, x] > 0:
                mu = (ww * ii).sum() / n[y, x]
                mp = (ww * pp).sum() / n[y, x]
                var = (ww * (ii - mu) ** 2).sum() / n[y, x]
                cov = (ww * (ii - mu) * (pp - mp)).sum() / n[y, x]
                a[y, x] = cov / (var + eps)
                b[y, x] = mp - a[y, x] * mu
    na, nb, nn = pad(n * a), pad(n * b), pad(n)
    q = np.full((h, w), np.nan)
    for y in range(h):
        for x in range(w):
            win = (slice(y, y + 2 * r + 1), slice(x, x + 2 * r + 1))
            if nn[win].sum() > 0:
                q[y, x] = (na[win].sum() * guide[y, x] + nb[win].sum()) / nn[win].sum()
    return q


def test_guided_filter_is_eq12_13():
    rng = np.random.default_rng(5)
    guide = rng.random((13, 17))
    values = rng.uniform(0, 5, (13, 17))
    weights = (rng.random((13, 17)) < 0.3) * rng.uniform(0.2, 1.0, (13, 17))
    got = ref.guided_filter(guide, np.where(weights > 0, values, np.nan), weights, 2, 1e-2)
    want = brute_force_guided(guide, values, weights, 2, 1e-2)
    np.testing.assert_allclose(got, want, rtol=2e-6, atol=2e-6)  # got is float32


def test_guided_filter_keeps_values_linear_in_the_guide():
    """He et al.: if p = a·I + b in every window, q = p as ε → 0 (the edge-preserving case)."""
    rng = np.random.default_rng(6)
    guide = rng.random((40, 50))
    values = 3.0 * guide + 0.5
    # dense enough that every window holds distinct guide values (a window whose weighted
    # pixels are mirror copies of one pixel cannot fit a slope and returns its mean)
    weights = (rng.random((40, 50)) < 0.5).astype(float)
    q = ref.guided_filter(guide, values, weights, 4, 1e-9)
    np.testing.assert_allclose(q, values, atol=1e-4)


def test_canny_finds_one_thin_line_and_respects_thresholds():
    params = ref.DefocusMapParams()
    img = step_image(1.0, 0.0, (61, 61))
    fields = ref.edge_fields(img, params, 0.0)
    _, scale = ref.image_statistics(img, params)
    edges = ref.canny_edges(fields, params, 0.0, scale)
    rows = edges[5:-5].sum(axis=1)
    assert (rows == 1).all()  # one pixel per row, a thin edge
    # the high threshold is never below noise_threshold noise standard deviations
    noise = scale / (params.noise_threshold * math.sqrt(
        ref.noise_gradient_variance(params.gradient_sigma, params.truncate, 1.0)))
    assert not ref.canny_edges(fields, params, noise * 1.01, scale).any()


def test_fh_segments_split_a_step_and_merge_small_pieces():
    img = np.full((40, 60), 0.2)
    img[:, 30:] = 0.8
    labels = segment(img)
    # no segment crosses the step (the blurred transition columns form their own)
    assert not set(np.unique(labels[:, :26])) & set(np.unique(labels[:, 35:]))
    assert len(np.unique(labels[:, :26])) == 1 and len(np.unique(labels[:, 35:])) == 1
    rng = np.random.default_rng(1)
    noisy = np.clip(img + rng.normal(0, 0.02, img.shape), 0, 1)
    sizes = np.bincount(segment(noisy, min_size=10).ravel())
    assert sizes.min() >= 10


def test_segment_mean_and_fill():
    seg = np.zeros((4, 9), np.int32)
    seg[:, 3:6], seg[:, 6:] = 1, 2
    values = np.full(seg.shape, np.nan)
    values[0, 0], values[1, 1], values[2, 7] = 1.0, 3.0, 5.0
    weights = np.isfinite(values).astype(float)
    out = propagate_by_segments(values, weights, seg)
    np.testing.assert_allclose(out.blur[:, :3], 2.0)
    np.testing.assert_allclose(out.blur[:, 6:], 5.0)
    # segment 1 has no edge: the boundary-weighted mean of both neighbours, one ring away
    np.testing.assert_allclose(out.blur[:, 3:6], 3.5)
    assert (out.rings[:, 3:6] == 1).all() and (out.rings[:, :3] == 0).all()
    np.testing.assert_allclose(out.spread[:, :3], 1.0)
    none = propagate_by_segments(np.full(seg.shape, np.nan), weights * 0, seg)
    assert (none.blur == 0).all() and (none.rings == -1).all()


def test_segments_with_too_few_edges_are_filled_from_neighbours():
    seg = np.zeros((4, 9), np.int32)
    seg[:, 3:6], seg[:, 6:] = 1, 2
    values = np.full(seg.shape, np.nan)
    values[0, 0], values[1, 1] = 1.0, 3.0  # segment 0: two edges, mean 2
    values[0, 3], values[1, 4], values[2, 5] = 4.0, 4.0, 4.0  # segment 1: three, mean 4
    values[3, 8] = 7.0  # segment 2: one stray edge
    weights = np.isfinite(values).astype(float)
    # float32 output of float64 means of small integers (2, 4, 7: nonzero, so a relative
    # bound says it all): equal to a few float32 ulps
    tol = dict(rtol=8 * float(np.finfo(np.float32).eps))
    out = propagate_by_segments(values, weights, seg, min_support=2)
    np.testing.assert_allclose(out.blur[:, :3], 2.0, **tol)
    np.testing.assert_allclose(out.blur[:, 6:], 4.0, **tol)  # its only neighbour's mean
    assert (out.rings[:, 6:] == 1).all() and (out.support[:, 6:] == 0).all()
    out = propagate_by_segments(values, weights, seg, min_support=3)
    np.testing.assert_allclose(out.blur, 4.0, **tol)
    assert (out.rings[:, :3] == 1).all() and (out.rings[:, 3:6] == 0).all()
    # no segment reaches the floor: every segment with an edge keeps its own mean
    out = propagate_by_segments(values, weights, seg, min_support=10)
    np.testing.assert_allclose(out.blur[:, 6:], 7.0, **tol)
    assert (out.rings == 0).all()


def test_matting_laplacian_is_levins_eq12():
    rng = np.random.default_rng(2)
    img = rng.random((6, 7))
    lap = matting_laplacian(img, 1e-5).toarray()
    h, w = img.shape
    brute = np.zeros((h * w, h * w))
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            idx = [(y + a) * w + x + b for a in (-1, 0, 1) for b in (-1, 0, 1)]
            win = img.ravel()[idx]
            mu, var = win.mean(), win.var()
            for p, i in enumerate(idx):
                for q, j in enumerate(idx):
                    brute[i, j] += (p == q) - (1 + (win[p] - mu) * (win[q] - mu)
                                               / (var + 1e-5 / 9)) / 9
    np.testing.assert_allclose(lap, brute, atol=1e-12)
    np.testing.assert_allclose(lap.sum(axis=1), 0.0, atol=1e-12)


def test_matting_propagation_keeps_a_constant_and_orders_regions():
    rng = np.random.default_rng(4)
    img = np.full((30, 40), 0.3)
    img[:, 20:] = 0.7
    img += rng.normal(0, 0.002, img.shape)
    values = np.full(img.shape, np.nan)
    values[::6, 2:18:5] = 2.0
    # constants are in the Laplacian's null space: equal edge values give that value
    np.testing.assert_allclose(propagate_by_matting(img, values), 2.0, rtol=1e-4)
    values[::6, 22:38:5] = 4.0
    d = propagate_by_matting(img, values)
    assert d[:, :18].max() < d[:, 22:].min()
    assert 2.0 - 1e-3 <= d.min() and d.max() <= 4.0 + 1e-3


def test_l0_smoothing_flattens_regions_and_keeps_a_constant():
    rng = np.random.default_rng(7)
    img = np.full((48, 64), 0.25)
    img[12:36, 16:48] = 0.75
    noisy = img + rng.normal(0, 0.02, img.shape)
    smooth = l0_smooth(noisy, 0.02)
    assert np.abs(smooth - img).mean() < 0.3 * np.abs(noisy - img).mean()
    np.testing.assert_allclose(l0_smooth(np.full((10, 12), 0.4)), 0.4, atol=1e-12)


def two_planes(seed: int = 0, sharp_sigma: float = 0.0, blurry_sigma: float = 3.0,
               texture_blur: float = 0.0):
    """Left half sharp, right half blurred; textured by blurred random noise."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((96, 128)).astype(np.float32), (0, 0), 1.2)
    tex = 0.2 + 0.6 * (tex - tex.min()) / np.ptp(tex)
    left = gaussian_blur(gaussian_blur(tex, texture_blur), sharp_sigma)
    right = gaussian_blur(tex, blurry_sigma)
    img = np.where(np.arange(128)[None, :] < 64, left, right)
    return np.clip(img + rng.normal(0, 0.003, img.shape), 0, 1).astype(np.float32)


def test_defocus_map_outputs_and_layering():
    out = ref.defocus_map(two_planes())
    assert np.isfinite(out.blur).all() and out.blur.dtype == np.float32
    assert ((out.confidence >= 0) & (out.confidence <= 1)).all()
    assert np.isnan(out.blur_edges[~out.edges]).all()
    assert np.isfinite(out.blur_edges[out.edges]).all()
    left, right = np.median(out.blur[:, 8:56]), np.median(out.blur[:, 72:120])
    # the texture is noise blurred by 1.2 px: its edges lie closer than 3σ at σ = 3, so
    # they read low (neighbouring edges interfere; 1.8 px here with the defaults, 2.4 with
    # σd = 1), and the sharp half's bars read near 0 (0.3 px; 0.9 with σd = 1 and no floor)
    assert left < 0.6 and 1.5 < right < 4.0


def test_confidence_is_lower_for_blurry_texture_than_for_sharp_texture():
    sharp = ref.defocus_map(two_planes(texture_blur=0.0))
    blurry = ref.defocus_map(two_planes(texture_blur=2.5))
    assert blurry.confidence[:, 8:56].mean() < 0.8 * sharp.confidence[:, 8:56].mean()


def test_matting_propagation_option():
    params = ref.DefocusMapParams(propagation="matting")
    out = ref.defocus_map(two_planes(seed=2), params)
    assert np.isfinite(out.blur).all()
    assert np.median(out.blur[:, 8:56]) < np.median(out.blur[:, 72:120])


def test_l0_presmoothing_option_runs():
    out = ref.defocus_map(two_planes(seed=3), ref.DefocusMapParams(presmooth="l0"))
    assert np.isfinite(out.blur).all()


@pytest.mark.parametrize("params", [ref.DefocusMapParams(),
                                    ref.DefocusMapParams(reblur_sigmas=(1.0, 2.5),
                                                         edge_model="step", guided_radius=3)])
def test_per_pixel_stages_on_a_tile_with_pixel_reach_equal_the_whole_image(params):
    img = two_planes(seed=9)
    reach = ref.pixel_reach(params)
    whole = ref.edge_fields(img, params, 0.003)
    y0, y1, x0, x1 = 44, 52, 44, 84  # the defaults' reach is 42 px; the image is 96×128
    block = (slice(y0 - reach, y1 + reach), slice(x0 - reach, x1 + reach))
    tile = ref.edge_fields(img[block], params, 0.003)
    inner = (slice(reach, reach + y1 - y0), slice(reach, reach + x1 - x0))
    np.testing.assert_array_equal(tile.sigma[(slice(None),) + inner],
                                  whole.sigma[:, y0:y1, x0:x1])
    np.testing.assert_array_equal(tile.line[inner], whole.line[y0:y1, x0:x1])
    values = np.where(whole.line, np.nan, whole.sigma[0])
    weights = np.isfinite(values).astype(float)
    q_whole = ref.guided_filter(img, values, weights, params.guided_radius, 1e-3)
    q_tile = ref.guided_filter(img[block], values[block], weights[block],
                               params.guided_radius, 1e-3)
    np.testing.assert_allclose(q_tile[inner], q_whole[y0:y1, x0:x1], rtol=1e-6, atol=1e-6)
    assert ref.halo(params) == reach + params.segment_context


@pytest.mark.parametrize("kwargs", [dict(reblur_sigmas=()), dict(reblur_sigmas=(0.0,)),
                                    dict(gradient_sigma=0.2), dict(canny_high=1.5),
                                    dict(cleanup="bilateral"), dict(propagation="mrf"),
                                    dict(edge_model="ridge"), dict(guided_radius=0),
                                    dict(segment_k=0), dict(line_threshold=2.0)])
def test_bad_parameters_are_value_errors(kwargs):
    with pytest.raises(ValueError):
        ref.DefocusMapParams(**kwargs)


def test_bad_images_are_value_errors():
    with pytest.raises(ValueError, match="grey"):
        ref.defocus_map(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(ValueError, match="3×3"):
        ref.defocus_map(np.zeros((2, 10), np.float32))


def _half_rms(err: np.ndarray, hi: np.ndarray, weight: np.ndarray) -> float:
    """Weighted RMS of ``err`` over ``hi`` minus that over the rest."""
    rms = [np.sqrt(np.sum(weight[m] * err[m] ** 2) / max(float(np.sum(weight[m])), 1e-9))
           for m in (hi, ~hi)]
    return float(rms[0] - rms[1])


@pytest.mark.parametrize("seed", [401, 403])
def test_the_more_confident_half_has_the_smaller_error_on_a_rendered_scene(seed):
    """Four planes of real sharp textures, the far plane in focus (the case where the edge
    confidence of precision · softness ranked errors backwards: blurred planes read well,
    the in-focus texture reads high). The RMS of the more confident half minus that of the
    rest must be below zero by more than twice its own standard error, estimated by
    resampling 16² blocks (errors are correlated within a segment, so pixels are not
    independent samples). The old confidence gave +0.57 and +0.42 px here."""
    from kernels.optics import FocusedLens
    from kernels.render_single import LayeredScene, render_single
    from pipeline.simulate.scenes import load_texture

    shape = (240, 320)
    lens = FocusedLens.from_optics(50.0, 1500.0, f_number=2.0, pixel_size_mm=0.0059)
    textures = [load_texture(name, shape, False)
                for name in ("brick", "gravel", "grass", "immunohistochemistry")]
    r = render_single(LayeredScene(shape, planes=4, focus_side="far", seed=seed), textures,
                      lens)
    out = ref.defocus_map(r.image)
    err = (out.blur - r.blur).astype(np.float64)
    hi = out.confidence > np.median(out.confidence)
    diff = _half_rms(err, hi, np.ones(shape))
    block = 16
    by, bx = shape[0] // block, shape[1] // block
    rng = np.random.default_rng(0)
    draws = []
    for _ in range(200):
        pick = np.zeros((by, bx))
        np.add.at(pick, (rng.integers(0, by, by * bx), rng.integers(0, bx, by * bx)), 1)
        draws.append(_half_rms(err, hi, np.kron(pick, np.ones((block, block)))))
    assert diff < -2.0 * float(np.std(draws))
