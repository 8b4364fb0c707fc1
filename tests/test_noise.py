"""The noise estimates of kernels.noise: Immerkær's mask and the 3 × 3 mean, written as
second differences and box sums on the image's interior, against the same filters in SciPy;
and the estimate of white noise of a known level."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from kernels import noise

MASK = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=np.float64)


@pytest.mark.parametrize("shape", [(3, 3), (17, 29), (64, 5)])
def test_interior_filters_match_scipy(shape):
    img = np.random.default_rng(sum(shape)).random(shape)
    # float64 sums of 9 terms of size ≤ 4 · max|img| ≤ 4: each result within 16 ulp of 16
    tol = 16 * 16 * np.finfo(np.float64).eps
    np.testing.assert_allclose(noise._immerkaer_response(img),
                               ndimage.correlate(img, MASK)[1:-1, 1:-1], rtol=0, atol=tol)
    np.testing.assert_allclose(noise._mean3(img), ndimage.uniform_filter(img, 3)[1:-1, 1:-1],
                               rtol=0, atol=tol)


def test_noise_sigma_of_white_noise():
    """Gaussian noise of σ = 0.02 on a flat frame: over 40 seeds of 512² the estimate's
    relative spread is 0.23 % (the largest error 0.8 %); 2 % is almost ten spreads."""
    img = 0.5 + 0.02 * np.random.default_rng(0).standard_normal((512, 512))
    assert math.isclose(noise.noise_sigma(img), 0.02, rel_tol=0.02)
    assert noise.noise_sigma(np.zeros((2, 9))) == 0.0
