"""The NumPy reference of the geometric-constraint search (Eq. 21-25, 38; §2.2.2)."""

import numpy as np
import pytest
import scipy.stats
from scipy import ndimage

from kernels.fusion import fuse_pair_depths
from kernels.geometric import reference as geo
from kernels.optics import default_k
from kernels.scale_space import BlurBank, blur, blur_levels, gaussian_kernel, kernel_variance


def _texture(shape, seed=0, smooth=1.2):
    rng = np.random.default_rng(seed)
    return ndimage.gaussian_filter(rng.random(shape), smooth).astype(np.float32) * 3


def test_bank_levels_are_labelled_by_their_true_variance():
    bank = BlurBank.covering(6.0, ratio=1.25)
    assert bank.sigmas[0] == 0 and bank.variances[0] == 0
    assert bank.variances[-1] >= 36.0
    for k in range(1, bank.n_levels):
        kern = bank.kernels[k]
        assert kern.sum() == pytest.approx(1.0)
        assert bank.variances[k] == pytest.approx(kernel_variance(kern))
    # large kernels are close to the variance of a Gaussian cut at their radius (0.98 σ² at the
    # default cut of 3σ), small ones shrink further
    cut = bank.radii[-1] / bank.sigmas[-1]
    assert bank.variances[-1] / bank.sigmas[-1] ** 2 == pytest.approx(
        scipy.stats.truncnorm(-cut, cut).var(), abs=0.01)
    assert bank.variances[1] < bank.sigmas[1] ** 2


def test_interpolated_blend_has_exactly_the_requested_variance():
    """Blending two levels linearly in t gives a PSF of variance t (the Eq. 21 property)."""
    bank = BlurBank.covering(4.0)
    for t in [0.1, 0.9, 2.5, 7.3, 15.9]:
        k, a = bank.interpolation(np.array(t))
        kk = int(k)
        r = max(bank.radii)
        impulse = np.zeros(2 * r + 1)
        impulse[r] = 1
        lo = np.convolve(impulse, bank.kernels[kk], mode="same")
        hi = np.convolve(impulse, bank.kernels[kk + 1], mode="same")
        psf = (1 - a) * lo + a * hi
        x = np.arange(-r, r + 1)
        assert np.sum(psf * x * x) == pytest.approx(t, rel=1e-9)


@pytest.mark.parametrize(("shape", "fallback"), [((37, 53), False), ((9, 200), True)])
def test_opencv_blur_equals_the_reference(shape, fallback):
    image = np.random.default_rng(5).random(shape, dtype=np.float32)
    bank = BlurBank.covering(6.0)
    fast = blur_levels(image, bank, method="opencv")
    np.testing.assert_allclose(fast, blur_levels(image, bank), rtol=0, atol=2e-6)
    assert (max(len(k) // 2 for k in bank.kernels) >= min(shape)) == fallback


def test_moment_form_equals_the_direct_windowed_residual():
    """Φ from windowed moments is the plain Σ_W (Î − T)² of Eq. 25."""
    img1, img2 = _texture((40, 37), 1), _texture((40, 37), 2)
    bank = BlurBank.covering(3.0)
    radius = 2
    l1, l2 = blur_levels(img1, bank), blur_levels(img2, bank)
    neg = geo.side_moments(l1, img2, radius)
    pos = geo.side_moments(l2, img1, radius)
    rng = np.random.default_rng(3)
    delta = rng.uniform(-2.9, 2.9, img1.shape)
    phi = geo.data_term(delta, neg, pos, bank)
    for y, x in [(0, 0), (13, 20), (39, 36), (5, 30)]:
        d = delta[y, x]
        src, tgt = (img2, img1) if d >= 0 else (img1, img2)
        k, a = bank.interpolation(np.array(d * d))
        pred = (1 - a) * blur(src, bank.kernels[int(k)]) + a * blur(src, bank.kernels[int(k) + 1])
        resid = np.pad((pred - tgt) ** 2, radius, mode="symmetric")
        direct = resid[y : y + 2 * radius + 1, x : x + 2 * radius + 1].sum()
        assert phi[y, x] == pytest.approx(direct, rel=1e-4)


@pytest.mark.parametrize("true_ds", [-2.7, -1.1, 0.6, 2.2, 3.4])
def test_search_recovers_a_uniform_relative_blur(true_ds):
    """Frame 1 = G(Δσ) * frame 2 for Δσ > 0 (Eq. 22), frame 2 = G(|Δσ|) * frame 1 otherwise."""
    sharp = _texture((64, 72), 5, smooth=0.8)
    base = ndimage.gaussian_filter(sharp, 1.0, mode="reflect", truncate=5)
    other = ndimage.gaussian_filter(base, abs(true_ds), mode="reflect", truncate=5)
    i1, i2 = (other, base) if true_ds > 0 else (base, other)
    bank = BlurBank.covering(4.0, ratio=1.15)
    params = geo.GeometricParams(window_radius=3, epsilon=0.01)
    out = geo.search_stack(np.stack([i1, i2]), [(0, 1)], [(-4.0, 4.0)], bank, params, 1e-3)
    inner = out.delta_sigma[0, 12:-12, 12:-12]
    assert np.median(inner) == pytest.approx(true_ds, abs=0.05)
    assert np.mean(np.abs(inner - true_ds) < 0.15) > 0.95
    assert np.median(out.confidence[0]) > 0.5


def test_flat_grey_region_gets_no_confidence():
    rng = np.random.default_rng(0)
    textured = _texture((60, 60), 7, smooth=0.8)
    flat = np.full((60, 60), 0.4, np.float32)
    frames = []
    for s in (0.8, 2.5):
        img = np.concatenate([ndimage.gaussian_filter(textured, s), flat], axis=1)
        frames.append(img + rng.normal(0, 0.004, img.shape).astype(np.float32))
    bank = BlurBank.covering(4.0)
    params = geo.GeometricParams()
    out = geo.search_stack(np.stack(frames), [(0, 1)], [(-4.0, 4.0)], bank, params, 0.004)
    conf = out.confidence[0]
    assert np.median(conf[:, 70:]) < 0.02
    assert np.median(conf[8:-8, 8:50]) > 0.3


def test_search_level_count_stops_below_epsilon():
    assert geo.search_level_count(8.0, 8, 0.02) == 5  # 8 → 2 → 0.5 → 0.125 → 0.031 → (0.008)
    assert geo.search_level_count(0.01, 8, 0.02) == 1
    assert geo.search_level_count(8.0, 4, 0.02) == 9  # halves: 8 → 4 → … → 0.03125


def test_two_points_would_never_shrink_the_interval():
    """n = 2 keeps the interval width (2·w/n = w); it is refused instead of looping forever."""
    with pytest.raises(ValueError, match="points"):
        geo.GeometricParams(points=2)
    with pytest.raises(ValueError, match="points"):
        geo.search_level_count(8.0, 2, 0.02)


def test_points_fit_the_kernels_bit_sets():
    """The OpenCL search keeps the first level's minima as bits of a 32-bit int."""
    assert geo.GeometricParams(points=geo.MAX_POINTS).points == 30
    with pytest.raises(ValueError, match="from 4 to 30"):
        geo.GeometricParams(points=32)


def test_bank_must_cover_the_search():
    bank = BlurBank.covering(2.0)
    with pytest.raises(ValueError, match="blur bank"):
        geo.search_stack(np.zeros((2, 8, 8), np.float32), [(0, 1)], [(-3.0, 3.0)], bank,
                         geo.GeometricParams(), 0.0)


def test_k_pairs_and_default_k():
    assert geo.k_pairs(5, 2) == [(0, 2), (1, 3), (2, 4)]
    assert default_k(13) == 5  # round(0.35 * 13 = 4.55): middle of the first 30-40 %
    assert default_k(3) == 1
    with pytest.raises(ValueError):
        geo.k_pairs(3, 3)


def test_gaussian_kernel_identity_and_sum():
    assert gaussian_kernel(0.0, 3.5).tolist() == [1.0]
    k = gaussian_kernel(2.0, 3.5)
    assert len(k) == 2 * 7 + 1 and k.sum() == pytest.approx(1.0)


def test_fusion_picks_the_concentrated_value_and_ignores_nan():
    depths = np.array([40.0, 40.01, 39.99, 40.005, 39.85, np.nan])[:, None, None]
    conf = np.array([0.6, 0.6, 0.6, 0.6, 0.9, 0.9])[:, None, None]
    d, c = fuse_pair_depths(depths, conf, (39.8, 40.2), bins=32)
    assert d[0, 0] == pytest.approx(40.0, abs=0.01)
    assert 0 < c[0, 0] <= 1


def test_fusion_without_confident_votes_gives_nan():
    depths = np.full((4, 2, 2), 40.0)
    d, c = fuse_pair_depths(depths, np.zeros((4, 2, 2)), (39.8, 40.2))
    assert np.all(np.isnan(d)) and np.all(c == 0)


def test_shiftable_windows_keep_a_step_sharp():
    """Left half Δσ = −1.5, right half +2.0: a centred window straddling the step fits neither;
    a window shifted to one side does, so fewer pixels near the step are wrong."""
    sharp = _texture((48, 80), 9, smooth=0.7)
    base = ndimage.gaussian_filter(sharp, 0.8, mode="reflect", truncate=5)
    left = (base, ndimage.gaussian_filter(base, 1.5, mode="reflect", truncate=5))
    right = (ndimage.gaussian_filter(base, 2.0, mode="reflect", truncate=5), base)
    i1 = np.concatenate([left[0][:, :40], right[0][:, 40:]], axis=1)
    i2 = np.concatenate([left[1][:, :40], right[1][:, 40:]], axis=1)
    truth = np.where(np.arange(80) < 40, -1.5, 2.0)[None, :].repeat(48, 0)
    bank = BlurBank.covering(3.0, ratio=1.15)
    errors = {}
    for shiftable in (False, True):
        params = geo.GeometricParams(window_radius=3, shiftable_windows=shiftable)
        out = geo.search_stack(np.stack([i1, i2]), [(0, 1)], [(-3.0, 3.0)], bank, params, 1e-3)
        band = slice(34, 46)
        errors[shiftable] = np.mean(np.abs(out.delta_sigma[0, 6:-6, band]
                                           - truth[6:-6, band]) > 0.3)
    assert errors[True] < 0.5 * errors[False], errors


def test_shiftable_windows_widen_the_halo():
    bank = BlurBank.covering(3.0)
    assert geo.halo(bank, geo.GeometricParams(window_radius=3, shiftable_windows=False)) == (
        bank.halo + 3)
    assert geo.halo(bank, geo.GeometricParams(window_radius=3, shiftable_windows=True)) == (
        bank.halo + 6)
