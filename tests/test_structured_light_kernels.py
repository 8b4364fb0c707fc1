"""The fast structured-light fits (OpenCL, Taichi) against the NumPy reference.

Inputs: stripes rendered by the Fourier-series renderer over smooth random blur fields, with
noise, NaN holes, stripe periods and duties that are not round, image sizes that are not
multiples of any work-group or tile (37×151, 19×23, 64×97), tiles that start off column 0.

Tolerance, derived from the arithmetic. Both implementations minimise the same least-squares
cost from the same start; they differ in (a) float32 against float64 and the kernels'
Abramowitz–Stegun ``Φ`` (|error| ≤ 7e-8, so ``|t|·ΔΦ ≤ 2.2e-7`` per edge and pixel boundary),
(b) where each stops. A misfit perturbed by ``δr`` moves the minimiser of ``σ`` by at most
``√[(JᵀJ)⁻¹]_σσ · ‖δr‖`` (Cauchy–Schwarz on the Gauss–Newton step), with ``‖δr‖ ≤ √n·δ``,
``δ = 4 edges · 2 boundaries · σ_max · 2.2e-7 + 64 ε₃₂`` per sample (the sums of a few dozen
terms of order one, in float32). A float32 cost is resolved only to ``n·ε₃₂·χ²``, which leaves
``√([(JᵀJ)⁻¹]_σσ · n·ε₃₂·χ²)`` of slack at the minimum. Each fit stops once a step moves by less
than ``tolerance``, and Levenberg–Marquardt converges superlinearly there: ``2·tolerance``
covers both. ``[(JᵀJ)⁻¹]_σσ = se²·dof/χ²`` comes from the reference's own standard error.
The bound holds for fits that converge in both (a fit stopped by the iteration cap can be
anywhere along its path) and are confident (``se ≤ 0.15 px``: an ill-conditioned fit's
minimum is too flat for the linearisation); those are most of the fits, and the test asserts
that too. Confidences and validity must agree; for the fused blur map see its test.
"""

import numpy as np
import pytest
from scipy import ndimage

from kernels.backends import BackendSpec, get_backend
from kernels.render_structured import stripe_pattern
from kernels.runtime import BackendUnavailable
from kernels.structured_light import reference as sl

EPS32 = float(np.finfo(np.float32).eps)


def _case(seed, shape, period, duty, noise=0.01, holes=True):
    rng = np.random.default_rng(seed)
    pattern = sl.StripePattern(period, duty)
    field = ndimage.gaussian_filter(rng.random(shape), 6.0)
    field = (field - field.min()) / np.ptp(field)
    sigma = 0.4 + 0.2 * period * field
    centre0 = sl.nominal_centre0(rng.uniform(0, period), pattern)
    image = stripe_pattern(sigma, centre0, period, duty, x0=3) + rng.normal(0, noise, shape)
    image = image.astype(np.float32)
    if holes:  # pixels the pattern does not reach
        image[rng.random(shape) < 0.01] = np.nan
        image[shape[0] // 2, : shape[1] // 4] = np.nan
    return image, centre0, pattern


def derived_bound(ref: sl.StripeFits, pattern, params, fixed: bool) -> np.ndarray:
    """The per-edge bound on |σ_fast − σ_ref| of the module docstring."""
    n = ref.windows.count[None, :, None].astype(float)
    dof = np.maximum(n - (3 if fixed else 5), 1)
    chi2 = ref.residual[..., None].astype(float) ** 2 * n
    root_v = ref.sigma_se * np.sqrt(dof / np.maximum(chi2, 1e-30))
    delta = 4 * 2 * params.sigma_bounds(pattern)[1] * 2.2e-7 + 64 * EPS32
    return 2 * params.tolerance + root_v * (np.sqrt(n) * delta + np.sqrt(n * EPS32 * chi2))


CASES = [(0, (37, 151), 14.55, 0.43), (1, (64, 97), 12.68, 0.64), (2, (19, 23), 7.3, 0.5),
         (3, (37, 151), 21.1, 0.35)]
IDS = [f"seed{s}-{h}x{w}-P{p}" for s, (h, w), p, _ in CASES]


@pytest.mark.parametrize("seed, shape, period, duty", CASES, ids=IDS)
@pytest.mark.parametrize("fixed", [True, False], ids=["known-levels", "free-levels"])
def test_fit_matches_reference(backend, seed, shape, period, duty, fixed):
    image, centre0, pattern = _case(seed, shape, period, duty)
    params = sl.FitParams(along=1)
    levels = (0.0, 1.0) if fixed else None
    ref = sl.fit_stripes(image, centre0, pattern, params, 3, levels)
    out = backend.fit_stripes(image, centre0, pattern, params, 3, levels)

    assert out.sigma.shape == ref.sigma.shape and out.sigma.dtype == np.float32
    np.testing.assert_array_equal(out.windows.start, ref.windows.start)
    # the same profiles are fitted, and the same are usable
    np.testing.assert_array_equal(np.isfinite(out.shift), np.isfinite(ref.shift))
    agree = (out.confidence > 0) == (ref.confidence > 0)
    assert agree.mean() >= 0.99
    converged = ((ref.iterations < params.max_iterations)
                 & (out.iterations < params.max_iterations))[..., None]
    firm = (ref.confidence > 0) & (ref.sigma_se <= 0.15) & converged & (out.confidence > 0)
    if fixed:
        assert firm.sum() >= 0.3 * (ref.confidence > 0).sum()
    bound = derived_bound(ref, pattern, params, fixed)
    diff = np.abs(out.sigma - ref.sigma)
    assert np.all(diff[firm] <= bound[firm]), (
        f"{np.sum(diff[firm] > bound[firm])} of {firm.sum()} firm fits outside the bound; "
        f"worst {np.max(diff[firm] / bound[firm]):.2f}× it")
    # the confidence is a smooth function of se, which the bound above scales with
    np.testing.assert_allclose(out.confidence[firm], ref.confidence[firm], atol=0.02)


def test_fused_blur_matches_reference(backend):
    """The whole blur map of four shifted frames, with either backend's fits.

    A fused pixel is a weighted mean of edge fits that each lie within their bound (about
    1e-3 px here), so most pixels agree to that. The fusion also makes discrete choices (which
    quartile anchors it, which edges lie within ``outlier`` standard errors): where an edge sits
    on that threshold a flip moves the mean by less than the threshold itself, ``outlier·se``,
    a few hundredths of a pixel. So: nearly all pixels within 1e-3 px, none beyond the
    threshold, and the RMS far below the noise.
    """
    rng = np.random.default_rng(7)
    pattern = sl.StripePattern(16.0, 0.5)
    shape = (41, 67)
    field = ndimage.gaussian_filter(rng.random(shape), 8.0)
    sigma = 0.8 + 2.0 * (field - field.min()) / np.ptp(field)
    phases = [0.0, 4.0, 8.0, 12.0]
    frames = np.stack([stripe_pattern(sigma, sl.nominal_centre0(p, pattern), 16.0, 0.5)
                       + rng.normal(0, 0.01, shape) for p in phases]).astype(np.float32)
    flat = np.ones(shape, np.float32)
    dark = np.zeros(shape, np.float32)
    plan = sl.plan_frames(frames, phases, pattern, flat=flat, dark=dark)
    params = sl.FitParams()
    ref = sl.blur_map(frames, plan, pattern, params, flat=flat, dark=dark)
    out = sl.blur_map(frames, plan, pattern, params, flat=flat, dark=dark,
                      fit=backend.fit_stripes)
    np.testing.assert_array_equal(np.isfinite(out.blur), np.isfinite(ref.blur))
    diff = np.abs(out.blur - ref.blur)
    assert np.mean(diff <= 1e-3) >= 0.97
    assert diff.max() <= params.outlier * 0.05
    noise = np.sqrt(np.nanmean((ref.blur - sigma) ** 2))
    assert np.sqrt(np.mean(diff**2)) < 0.05 * noise
    # the confidence is the kept weight: a flipped edge takes its whole weight along
    assert np.mean(np.abs(out.confidence - ref.confidence) <= 0.02) >= 0.97


def test_empty_and_narrow_tiles(backend):
    """No stripe reaches a 2-column tile's window fully: nothing is fitted, nothing fails."""
    image, centre0, pattern = _case(5, (7, 2), 16.0, 0.5, holes=False)
    params = sl.FitParams(along=1)
    ref = sl.fit_stripes(image, centre0, pattern, params, 40, (0.0, 1.0))
    out = backend.fit_stripes(image, centre0, pattern, params, 40, (0.0, 1.0))
    assert out.sigma.shape == ref.sigma.shape
    assert np.all(out.confidence == 0) and np.all(ref.confidence == 0)


@pytest.mark.parametrize("name, device", [("opencl", "gpu"), ("opencl", "no-such-device")])
def test_a_missing_device_is_reported_not_replaced(name, device):
    image, centre0, pattern = _case(6, (9, 40), 16.0, 0.5)
    try:
        get_backend(BackendSpec(name)).describe()
    except (BackendUnavailable, ImportError) as e:
        pytest.skip(f"{name} cannot start here: {e}")
    backend = get_backend(BackendSpec(name, device=device))
    try:
        backend.describe()
    except BackendUnavailable:
        with pytest.raises(BackendUnavailable):
            backend.fit_stripes(image, centre0, pattern, sl.FitParams(), 0, (0.0, 1.0))
        return
    pytest.skip(f"this machine has an OpenCL device matching {device!r}")
