"""The fast backends' per-pixel stages against the NumPy reference (kernels/defocus_map/).

The backends compute in float32, the reference in float64. Every tolerance below is a bound
carried through the arithmetic from the float32 unit roundoff ``u = 2⁻²⁴``, pixel by pixel,
from the reference's own values:

- a separable filter pass sums ``2r+1`` products, so each gradient component is off by at
  most ``ε_m = 4(2r+1)·u·Σ|g|·Σ|d|·max|I|`` (two passes, products and sums);
- a peak through three samples (``log_parabola_peak``) is off by at most
  ``δP/P = 3ε_m/m_min + 16u·max(1, |ln m_min|)`` (the logs of the smallest sample);
- ``t = σ² + σd² = σ0²/(R² − 1)`` (a line: ``σ0²/(R − 1)``) moves by at most
  ``2t(1 + t/σ0²)(δP0/P0 + δPk/Pk)``;
- the guided filter's box sums of non-negative terms are off by ``(2(2r+1) + 2)u`` of
  themselves, carried through the window statistics, ``a``, ``b`` and the output (below).

Pixels where the reference sits within those bounds of a decision (the axis of the peak, the
parabola's validity, ``R`` near 1, the thin-line threshold) may take the other branch, and
are left out; the test checks that they are few. Sizes are not multiples of any work-group
(97×131), smaller than the widest filter and the line test's reach (23×19), or one long
strip (5×203).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from kernels.backends import BACKENDS, BackendSpec, get_backend
from kernels.defocus_map import reference as ref
from kernels.runtime import BackendUnavailable

FAST = [b for b in BACKENDS if b != "numpy"]
U = 2.0**-24
SIZES = [(97, 131), (23, 19), (5, 203)]


@pytest.fixture(params=FAST, ids=FAST, scope="module")
def stages(request):
    """The per-pixel stages of each fast backend that starts here; a skip with the reason."""
    try:
        get_backend(BackendSpec(request.param)).describe()
        if request.param == "opencl":
            from kernels.defocus_map.opencl import OpenCLStages

            return OpenCLStages()
        from kernels.defocus_map.taichi import TaichiStages

        return TaichiStages()
    except (BackendUnavailable, ImportError) as e:
        pytest.skip(f"{request.param} cannot start here: {e}")


def random_case(seed: int, shape: tuple[int, int]):
    rng = np.random.default_rng(seed)
    tex = ndimage.gaussian_filter(rng.random(shape), rng.uniform(0.6, 2.0))
    tex = (tex - tex.min()) / max(np.ptp(tex), 1e-9)
    y, x = np.mgrid[0 : shape[0], 0 : shape[1]]
    blocks = ((y // 9 + x // 13) % 3 == 0) * 0.2  # step edges beside the texture
    img = 0.1 + 0.55 * tex + blocks
    img = np.where(np.arange(shape[1])[None, :] < shape[1] // 2, img,
                   ndimage.gaussian_filter(img, rng.uniform(1.0, 3.0)))
    img = np.clip(img + rng.normal(0, 0.004, shape), 0, 1).astype(np.float32)
    scales = (float(rng.uniform(0.8, 1.5)),) if seed % 2 else (1.0, float(rng.uniform(1.5, 2.5)))
    params = ref.DefocusMapParams(reblur_sigmas=scales,
                                  gradient_sigma=float(rng.uniform(0.8, 1.4)),
                                  edge_model="auto" if seed % 3 else "step",
                                  guided_radius=int(rng.integers(2, 9)))
    return img, params, float(rng.uniform(0.0, 0.01))


def gradient_error(img: np.ndarray, sigma: float, truncate: float) -> float:
    g, d = ref.derivative_taps(sigma, truncate)
    return 4 * len(g) * U * np.abs(g).sum() * np.abs(d).sum() * float(np.abs(img).max())


def peak_and_margins(img, params, scale, along_x, eps_m):
    """A scale's peak, its relative error bound and where its parabola is a near tie."""
    gx, gy = ref.gaussian_gradient(img, scale.sigma, params.truncate)
    m = np.sqrt(np.maximum(gx * gx + gy * gy - scale.nu, 0.0))
    before, after = ref._neighbours(m, along_x)
    low = np.maximum(np.minimum(np.minimum(before, m), after), ref.TINY)
    rel = 3 * eps_m / low + 16 * U * np.maximum(1.0, np.abs(np.log(low)))
    lo, l0, hi = (np.log(np.maximum(v, ref.TINY)) for v in (before, m, after))
    a, b = 0.5 * (hi + lo - 2 * l0), 0.5 * (hi - lo)
    tie = (np.abs(a) <= 4 * rel) | (np.abs(np.abs(b) + 2 * a) <= 6 * rel)
    return ref.log_parabola_peak(before, m, after), rel, tie


@pytest.mark.parametrize("shape", SIZES, ids=[f"{h}x{w}" for h, w in SIZES])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_edge_fields_match_the_reference(stages, shape, seed):
    img, params, noise = random_case(seed, shape)
    want = ref.edge_fields(img, params, noise)
    got = stages.edge_fields(img, params, noise)
    scales = ref.gradient_scales(params, noise)
    eps = [gradient_error(img, s.sigma, params.truncate) for s in scales]
    np.testing.assert_allclose(got.gx, want.gx, rtol=0, atol=eps[0] + 1e-7)
    np.testing.assert_allclose(got.gy, want.gy, rtol=0, atol=eps[0] + 1e-7)

    gx, gy = ref.gaussian_gradient(img, params.gradient_sigma, params.truncate)
    along_x = np.abs(gx) >= np.abs(gy)
    tie = np.abs(np.abs(gx) - np.abs(gy)) <= 2 * eps[0]
    peaks = [peak_and_margins(img, params, s, along_x, e) for s, e in zip(scales, eps,
                                                                           strict=True)]
    for _, _, t in peaks:
        tie |= t
    p0, rel0, _ = peaks[0]
    sd2 = params.gradient_sigma**2
    bounds = []
    for k, s0 in enumerate(params.reblur_sigmas):
        pk, relk, _ = peaks[k + 1]
        rel_r = rel0 + relk
        ratio = p0 / np.maximum(pk, ref.TINY)
        u = np.where(want.line, ratio - 1, ratio * ratio - 1)
        tie |= np.abs(u) <= 4 * rel_r * np.maximum(ratio, 1) ** 2
        t = want.sigma[k].astype(np.float64) ** 2 + sd2
        bounds.append(2 * t * (1 + t / s0**2) * rel_r + 16 * U * t + 1e-9)
    if params.edge_model == "auto":
        # the line test: the polarity at the reference's distance, and how much it moves if
        # the distance moves by the bound on the line spread
        s0 = params.reblur_sigmas[0]
        ratio = p0 / np.maximum(peaks[1][0], ref.TINY)
        t_line = ref.line_blur_from_ratio(ratio, s0, params.gradient_sigma,
                                          params.max_blur) ** 2 + sd2
        dist = np.minimum(2 * np.sqrt(t_line), ref.line_reach(params))
        shift = dist * (t_line / s0**2 + 1) * (rel0 + peaks[1][1]) + 1e-3
        polarity = [ref.line_polarity(gx, gy, np.clip(dist + f * shift, 0,
                                                      ref.line_reach(params)))
                    for f in (-1.0, 0.0, 1.0)]
        spread = np.max(polarity, axis=0) - np.min(polarity, axis=0)
        m = np.hypot(gx, gy)
        margin = spread + 8 * eps[0] / np.maximum(m, ref.TINY) + 1e-5
        tie |= np.abs(polarity[1] + params.line_threshold) <= margin
        # the step reading's floor for a line (line_min_blur): near it, float32 may decide
        # either way; compare t = σ² + σd² with the same bound as the step estimate's
        t_step = ref.blur_from_ratio(ratio, s0, params.gradient_sigma,
                                     params.max_blur) ** 2 + sd2
        t_floor = params.line_min_blur**2 + sd2
        t_bound = 2 * t_step * (1 + t_step / s0**2) * (rel0 + peaks[1][1]) + 16 * U * t_step
        tie |= np.abs(t_step - t_floor) <= t_bound + 1e-9

    _, gscale = ref.image_statistics(img, params)
    edges = ref.canny_edges(want, params, noise, gscale)
    checked = edges & ~tie
    assert checked.sum() >= 0.9 * edges.sum()
    np.testing.assert_array_equal(got.line[checked], want.line[checked])
    for k, bound in enumerate(bounds):
        t_got = got.sigma[k].astype(np.float64) ** 2 + sd2
        t_want = want.sigma[k].astype(np.float64) ** 2 + sd2
        diff = np.abs(t_got - t_want)[checked]
        assert (diff <= bound[checked]).all(), (
            f"scale {k}: |Δt| up to {diff.max():.3g} exceeds its bound")
        e_got, e_want = got.error[k][checked], want.error[k][checked]
        finite = e_want < 1e30
        rel = 3 * (bound[checked] / t_want[checked]) + 2 * (rel0 + peaks[k + 1][1])[checked]
        assert (np.abs(e_got - e_want)[finite] <= (rel * e_want + 1e-6)[finite]).all()


def guided_bound(guide, values, weights, r, eps):
    """Per-pixel bound on a float32 guided filter's error (module docstring)."""
    w = np.asarray(weights, np.float64)
    i = np.asarray(guide, np.float64)
    p = np.where(w > 0, np.nan_to_num(np.asarray(values, np.float64)), 0.0)
    e = (2 * (2 * r + 1) + 2) * U
    n, s_i, s_p = (ref.box_sum(x, r) for x in (w, w * i, w * p))
    s_ii, s_ip = ref.box_sum(w * i * i, r), ref.box_sum(w * i * p, r)
    has = n > ref.TINY
    inv = 1 / np.where(has, n, 1)
    mu, mp = s_i * inv, s_p * inv
    var = np.maximum(s_ii * inv - mu * mu, 0)
    a = np.where(has, (s_ip * inv - mu * mp) / (var + eps), 0)
    b = np.where(has, mp - a * mu, 0)
    d_mu, d_mp = 2 * e * mu + U, 2 * e * mp + U
    d_var = (2 * e + U) * s_ii * inv + (4 * e + U) * mu * mu
    d_cov = (2 * e + U) * s_ip * inv + (4 * e + U) * mu * mp
    d_a = np.where(has, (d_cov + np.abs(a) * d_var) / (var + eps) + U * np.abs(a), 0)
    d_b = np.where(has, d_mp + np.abs(a) * d_mu + mu * d_a + U * (mp + np.abs(a) * mu), 0)
    n = np.where(has, n, 0)
    s_n = ref.box_sum(n, r)
    ok = s_n > ref.TINY
    s_na, s_nb = ref.box_sum(n * a, r), ref.box_sum(n * b, r)
    abs_na, abs_nb = ref.box_sum(np.abs(n * a), r), ref.box_sum(np.abs(n * b), r)
    d_na = ref.box_sum(n * d_a, r) + e * abs_na + 2 * U * abs_na
    d_nb = ref.box_sum(n * d_b, r) + e * abs_nb + 2 * U * abs_nb
    q = (s_na * i + s_nb) / np.where(ok, s_n, 1)
    bound = ((d_na * i + d_nb) + np.abs(q) * e * s_n + 4 * U * (abs_na * i + abs_nb)) \
        / np.where(ok, s_n, 1)
    return np.where(ok, bound, 0) + 1e-6


@pytest.mark.parametrize("shape", SIZES, ids=[f"{h}x{w}" for h, w in SIZES])
@pytest.mark.parametrize("seed", [4, 5])
def test_guided_filter_matches_the_reference(stages, shape, seed):
    rng = np.random.default_rng(seed)
    guide = rng.random(shape).astype(np.float32)
    weights = ((rng.random(shape) < 0.15) * rng.uniform(0.3, 1, shape)).astype(np.float32)
    values = np.where(weights > 0, rng.uniform(0, 8, shape), np.nan).astype(np.float32)
    r, eps = int(rng.integers(1, 9)), float(rng.choice([1e-3, 2e-3, 1e-2]))
    want = ref.guided_filter(guide, values, weights, r, eps)
    got = stages.guided_filter(guide, values, weights, r, eps)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    bound = guided_bound(guide, values, weights, r, eps)
    finite = np.isfinite(want)
    diff = np.abs(got.astype(np.float64) - want)[finite]
    assert (diff <= bound[finite]).all(), f"|Δq| up to {diff.max():.3g} exceeds its bound"


def test_the_whole_map_matches_the_reference(stages):
    """End to end through the registry's operation: the non-local stages are shared, so the
    maps differ only where an edge pixel sat on a float32 near tie. The bounds: edges differ
    at under 0.5 % of the edge pixels, and the dense map by under 0.01 px on average."""
    img, params, noise = random_case(6, (97, 131))
    name = "opencl" if type(stages).__name__.startswith("OpenCL") else "taichi"
    fast = get_backend(BackendSpec(name)).defocus_map
    want = ref.defocus_map(img, params, noise, None)
    got = fast(img, params, noise, None)
    flipped = int((got.edges != want.edges).sum())
    assert flipped <= 0.005 * want.edges.sum()
    assert float(np.abs(got.blur - want.blur).mean()) < 0.01
    assert np.isfinite(got.blur).all() and ((got.confidence >= 0) & (got.confidence <= 1)).all()
    np.testing.assert_array_equal(got.segments, want.segments)


def test_a_missing_gpu_is_an_error_not_a_fallback():
    try:
        get_backend(BackendSpec("opencl")).describe()
    except (BackendUnavailable, ImportError) as e:
        pytest.skip(f"opencl cannot start here: {e}")
    import pyopencl as cl

    if any(d.type & cl.device_type.GPU for p in cl.get_platforms() for d in p.get_devices()):
        pytest.skip("this machine has an OpenCL GPU")
    with pytest.raises(BackendUnavailable):
        get_backend(BackendSpec("opencl", device="gpu")).defocus_map(
            np.zeros((8, 8), np.float32))
