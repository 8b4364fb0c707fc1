"""The NumPy specification of structured-light depth from defocus (seed 002).

The stripe model against a numerical convolution; the fit against known blurs, with and
without noise; location, normalisation, fusion, tiles; depth on rendered scenes.
"""

import numpy as np
import pytest
from scipy import ndimage
from scipy.signal import fftconvolve

from kernels.optics import calibrate_blur_depth
from kernels.render_structured import (
    Camera,
    Projector,
    render_structured_light,
    scene_depth,
    stripe_pattern,
)
from kernels.structured_light import reference as sl

PATTERN = sl.StripePattern(16.0, 0.5)


def _numeric_profile(offsets, shift, sigma_left, sigma_right, pattern, step=1e-3):
    """Each edge a step convolved numerically with its sampled Gaussian, pixel-averaged."""
    x = np.arange(-80.0, 80.0, step)
    total = np.zeros_like(x)
    edges, signs, side = sl.pattern_edges(pattern, 5)
    for e, sign, s in zip(edges + shift, signs, side, strict=True):
        sigma = (sigma_left, sigma_right)[s]
        g = np.exp(-0.5 * (np.arange(-8 * sigma, 8 * sigma + step / 2, step) / sigma) ** 2)
        total += sign * fftconvolve((x >= e).astype(float), g / g.sum(), mode="same")
    return np.array([total[(x >= o - 0.5) & (x < o + 0.5)].mean() for o in offsets])


@pytest.mark.parametrize("sigma_left, sigma_right, shift", [(0.3, 0.3, 0.0), (1.0, 1.7, 0.4),
                                                            (2.6, 1.9, -1.3)])
def test_model_is_the_pixel_averaged_blurred_box(sigma_left, sigma_right, shift):
    pattern = sl.StripePattern(13.0, 0.4)
    offsets = np.arange(-9, 10) - 0.37
    s, *_ = sl.stripe_profile(offsets[None], np.array([shift]), np.array([sigma_left]),
                              np.array([sigma_right]), pattern, 4)
    numeric = _numeric_profile(offsets, shift, sigma_left, sigma_right, pattern)
    # the numerical convolution's own error: one grid step of edge position, 1e-3
    np.testing.assert_allclose(s[0], numeric, atol=2e-3)


def test_jacobian_matches_finite_differences():
    offsets = (np.arange(-8, 9) - 0.21)[None]
    theta = np.array([[0.05, 0.9, 0.3, 1.2, 2.1]])
    model, jac = sl.profile_model(offsets, theta, PATTERN, 4)
    for k in range(5):
        h = 1e-6
        step = theta.copy()
        step[0, k] += h
        numeric = (sl.profile_model(offsets, step, PATTERN, 4)[0] - model) / h
        # forward differences: error ≈ h·|∂²S/∂θ²|/2, below 1e-5 here
        np.testing.assert_allclose(jac[0, :, k], numeric[0], atol=1e-5)


@pytest.mark.parametrize("psf, tol", [("gaussian", 1e-6), ("pillbox", None)])
def test_renderer_and_model_are_independent_derivations_of_one_image(psf, tol):
    """The renderer sums the pattern's Fourier series with the PSF's transfer function; the
    model adds erf edges. For a Gaussian at one spread they must agree; a pillbox must not."""
    offsets = np.arange(120, dtype=float)
    centre0 = sl.nominal_centre0(3.3, PATTERN)
    for sigma in (0.4, 1.3, 3.1):
        rendered = stripe_pattern(np.full((1, 120), sigma), centre0, 16.0, 0.5, psf)[0]
        s, *_ = sl.stripe_profile((offsets - centre0)[None], np.zeros(1), np.full(1, sigma),
                                  np.full(1, sigma), PATTERN, 9)
        diff = np.abs(rendered - s[0]).max()
        if tol is None:
            assert diff > 5e-3
        else:
            assert diff < tol


def _stripes(sigma, shape, pattern, centre0, noise, rng, levels=(0.0, 1.0)):
    sig = np.broadcast_to(np.asarray(sigma, float), shape)
    image = levels[0] + levels[1] * stripe_pattern(sig, centre0, pattern.period_px,
                                                   pattern.duty)
    return (image + rng.normal(0.0, noise, shape)).astype(np.float32)


@pytest.mark.parametrize("period, duty", [(16.0, 0.5), (9.7, 0.35), (23.0, 0.62), (3.0, 0.5)])
@pytest.mark.parametrize("known", [True, False])
def test_fit_recovers_sigma_from_clean_stripes(period, duty, known):
    if period < 5 and not known:
        pytest.skip("five unknowns in a 7-pixel profile of 3 px stripes are not identifiable")
    pattern = sl.StripePattern(period, duty)
    params = sl.FitParams(along=1, tolerance=1e-6)
    rng = np.random.default_rng(1)
    centre0 = sl.nominal_centre0(0.37 * period, pattern)
    levels = (0.1, 0.8)
    sigmas = [0.5, 0.12 * period] if known else [0.6, 0.1 * period]
    for sigma in sigmas:
        image = _stripes(sigma, (3, 97), pattern, centre0, 0.0, rng, levels)
        fits = sl.fit_stripes(image, centre0, pattern, params, 0, levels if known else None)
        ok = fits.confidence > 0
        assert ok.mean() > 0.5
        # free levels trade amplitude against blur once stripes are near-sinusoidal; with
        # clean data both converge to the truth
        np.testing.assert_allclose(fits.sigma[ok], sigma, atol=2e-3)


def test_standard_error_matches_the_scatter_of_the_fits():
    rng = np.random.default_rng(2)
    centre0 = sl.nominal_centre0(1.0, PATTERN)
    params = sl.FitParams(along=1)
    for sigma in (0.8, 2.2, 3.5):
        image = _stripes(sigma, (120, 160), PATTERN, centre0, 0.01, rng)
        fits = sl.fit_stripes(image, centre0, PATTERN, params, 0, (0.0, 1.0))
        full = fits.windows.count == params.max_samples(PATTERN)
        s = fits.sigma[:, full]
        se = fits.sigma_se[:, full]
        assert abs(np.mean(s) - sigma) < 3 * np.std(s) / np.sqrt(s.size) + 1e-3
        assert 0.75 < np.std(s) / np.median(se) < 1.33


def test_each_edge_measures_the_blur_where_it_lies():
    """A depth step between a stripe's two edges: the left edge sees σ1, the right σ2."""
    rng = np.random.default_rng(3)
    centre0 = 40.0  # stripe 0 is centred at column 40
    sigma = np.where(np.arange(81) < 40, 0.9, 1.8)[None].repeat(4, axis=0)
    image = _stripes(sigma, (4, 81), PATTERN, centre0, 0.002, rng)
    fits = sl.fit_stripes(image, centre0, PATTERN, sl.FitParams(along=1), 0, (0.0, 1.0))
    j = int(np.argmin(np.abs(fits.windows.centre - 40.0)))
    np.testing.assert_allclose(fits.sigma[:, j, 0], 0.9, atol=0.03)
    np.testing.assert_allclose(fits.sigma[:, j, 1], 1.8, atol=0.03)


@pytest.mark.parametrize("shift", [-1.7, 0.0, 0.3, 2.45])
def test_edges_are_located_to_sub_pixel_precision(shift):
    offsets = np.arange(-8, 9) - 0.25
    s, *_ = sl.stripe_profile(offsets[None], np.array([shift]), np.array([1.2]),
                              np.array([1.2]), PATTERN, 3)
    loc = sl.locate_stripes(s, offsets[None], PATTERN.width_px)
    half = 0.5 * PATTERN.width_px
    assert loc["centre"][0] == pytest.approx(shift, abs=0.05)
    assert loc["left"][0] == pytest.approx(shift - half, abs=0.15)
    assert loc["right"][0] == pytest.approx(shift + half, abs=0.15)


@pytest.mark.parametrize("offset", [0.0, 5.3, -7.9])
def test_observed_centre_finds_the_stripes_whatever_the_phase_convention(offset):
    rng = np.random.default_rng(4)
    nominal = sl.nominal_centre0(4.0, PATTERN)
    image = _stripes(1.5, (20, 200), PATTERN, nominal + offset, 0.01, rng)
    found = sl.observed_centre0(image, nominal, PATTERN)
    assert found == pytest.approx(nominal + offset, abs=0.05)


def test_levels_without_a_dark_frame_follow_from_the_flat():
    """Flat-normalised without a dark frame: ``b = A/(A + L)``, ``c = L/(A + L)``."""
    rng = np.random.default_rng(5)
    ambient, light = 0.08, 0.7
    image = _stripes(2.0, (60, 160), PATTERN, 8.0, 0.0, rng,
                     (ambient / (ambient + light), light / (ambient + light)))
    b, c = sl.scene_levels(sl.period_mean(image, PATTERN), PATTERN, True, False)
    assert b == pytest.approx(ambient / (ambient + light), abs=2e-3)
    assert c == pytest.approx(light / (ambient + light), abs=2e-3)
    assert sl.scene_levels(0.5, PATTERN, True, True) == (0.0, 1.0)
    assert sl.scene_levels(0.5, PATTERN, False, True) is None
    cal = 0.8 * (ambient + light * stripe_pattern(np.full((60, 160), 2.0), 8.0, 16.0, 0.5))
    b, c = sl.calibration_levels(sl.period_mean(cal, PATTERN), PATTERN, ambient / light)
    assert c == pytest.approx(0.8 * light, rel=2e-3)
    assert b == pytest.approx(0.8 * ambient, rel=2e-3)


def _render(scene, shape, camera, seed, texture_seed, phases=(0.0, 4.0, 8.0, 12.0)):
    rng = np.random.default_rng(texture_seed)
    texture = ndimage.gaussian_filter(rng.random(shape), 1.5)
    albedo = 0.15 + 0.8 * (texture - texture.min()) / np.ptp(texture)
    working = (395.0, 445.0)
    depth = scene_depth(scene, shape, working, camera.mm_per_px(420.0) * 640 / shape[1])
    return render_structured_light(depth, albedo, Projector(), camera, phases, working,
                                   np.arange(390.0, 451.0, 10.0), np.random.default_rng(seed))


def _blur(r, params, flat=True, dark=True):
    floor = sl.reach_floor(r.flat, r.dark) if flat else 0.0
    f, d = (r.flat if flat else None), (r.dark if dark else None)
    plan = sl.plan_frames(r.frames, r.phases_px, PATTERN, flat=f, dark=d, floor=floor)
    return sl.blur_map(r.frames, plan, PATTERN, params, flat=f, dark=d, floor=floor), plan


def test_normalisation_removes_the_albedo():
    r = _render("tilted", (64, 96), Camera(), 6, 7)
    params = sl.FitParams()
    inner = (slice(8, -8), slice(16, -16))
    errors = {}
    for name, flat, dark in (("flat", True, True), ("phases", False, True),
                             ("none", False, False)):
        frames = r if name != "none" else _single(r)
        bm, plan = _blur(frames, params, flat, dark)
        errors[name] = np.sqrt(np.nanmean((bm.blur - r.blur_px)[inner] ** 2))
        if name == "phases":
            assert all(lv == (0.0, 1.0) for lv in plan.levels)
        if name == "none":
            assert all(lv is None for lv in plan.levels)
    assert errors["flat"] < 0.03
    assert errors["phases"] < 1.5 * errors["flat"]
    assert errors["none"] > 3 * errors["flat"]


def _single(r):
    """The first frame alone: no flat, no dark, no shifts to stand in for them."""
    from dataclasses import replace

    return replace(r, frames=r.frames[:1], phases_px=r.phases_px[:1],
                   orientations=r.orientations[:1])


@pytest.mark.slow
@pytest.mark.parametrize("tile", [(23, 41), (40, 29)])
def test_tiles_with_the_halo_equal_the_whole_image(tile):
    r = _render("dome", (61, 83), Camera(), 8, 9)
    params = sl.FitParams()
    floor = sl.reach_floor(r.flat, r.dark)
    plan = sl.plan_frames(r.frames, r.phases_px, PATTERN, flat=r.flat, dark=r.dark,
                          floor=floor)
    whole = sl.blur_map(r.frames, plan, PATTERN, params, flat=r.flat, dark=r.dark, floor=floor)
    halo = sl.halo(PATTERN, params)
    h, w = r.depth_mm.shape
    tiled = np.full((h, w), np.nan, np.float32)
    for y0 in range(0, h, tile[0]):
        for x0 in range(0, w, tile[1]):
            ya, xa = max(y0 - halo, 0), max(x0 - halo, 0)
            yb, xb = min(y0 + tile[0] + halo, h), min(x0 + tile[1] + halo, w)
            block = (slice(ya, yb), slice(xa, xb))
            out = sl.blur_map(r.frames[:, ya:yb, xa:xb], plan, PATTERN, params,
                              flat=r.flat[block], dark=r.dark[block], floor=floor,
                              origin=(ya, xa))
            inner = (slice(y0 - ya, y0 - ya + tile[0]), slice(x0 - xa, x0 - xa + tile[1]))
            tiled[y0 : y0 + tile[0], x0 : x0 + tile[1]] = out.blur[inner]
    # the same pixels in the same arithmetic; only the batching of profiles differs
    np.testing.assert_allclose(tiled, whole.blur, rtol=1e-5, atol=1e-6)
    # a halo one period short changes the answer: the halo is not wasted
    short = halo - 16
    ya, xa = 0, 30 - short
    out = sl.blur_map(r.frames[:, :, xa:], plan, PATTERN, params, flat=r.flat[:, xa:],
                      dark=r.dark[:, xa:], floor=floor, origin=(0, xa))
    assert not np.allclose(out.blur[:, 30 - xa], whole.blur[:, 30], rtol=1e-5, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("camera", [Camera(), Camera(focus_distance_mm=420.0)],
                         ids=["sharp", "defocused"])
def test_depth_of_a_rendered_tilted_plane(camera):
    """Calibrate on the flat-target frames, then depth: RMS under 1 % of the working range."""
    r = _render("tilted", (72, 128), camera, 10, 11)
    params = sl.FitParams()
    cal = sl.calibration_blur(r.calibration, r.calibration_phases_px, r.calibration_depth_mm,
                              PATTERN, params, ambient=sl.ambient_ratio(r.flat, r.dark))
    truth = Projector().defocus(camera.focal_length_px).sigma(r.calibration_depth_mm)
    if camera.focus_distance_mm is None:
        np.testing.assert_allclose(cal.sigma_px, truth, atol=5e-3)
    else:  # the camera's own blur adds to the projector's
        assert np.all(cal.sigma_px > truth - 5e-3)
    curve = calibrate_blur_depth(cal.depth_mm, cal.sigma_px, r.working_range)
    bm, _ = _blur(r, params)
    depth, conf = sl.depth_from_blur(bm.blur, bm.confidence, curve, r.working_range)
    assert np.isfinite(depth).all() and (conf > 0).mean() > 0.95
    rms = np.sqrt(np.mean((depth - r.depth_mm) ** 2))
    assert rms < 0.01 * (r.working_range[1] - r.working_range[0])


def test_bad_parameters_are_value_errors():
    with pytest.raises(ValueError, match="at least 3 px"):
        sl.StripePattern(2.5)
    with pytest.raises(ValueError, match="duty"):
        sl.StripePattern(16.0, 1.0)
    with pytest.raises(ValueError, match="orientation"):
        sl.StripePattern(16.0, 0.5, "diagonal")
    with pytest.raises(ValueError, match="along"):
        sl.FitParams(along=4)
    frames = np.zeros((3, 20, 30), np.float32)
    with pytest.raises(ValueError, match="3 frames need 3 phases"):
        sl.plan_frames(frames, [0.0, 4.0], PATTERN)
