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
    # |terms| ≤ 4 and |sums| ≤ 16: SciPy's 9-term sum rounds by at most 9 · 8 = 72 ε, the two
    # second differences by at most 32 ε (ε: float64's machine epsilon); 256 ε covers both
    tol = 256 * np.finfo(np.float64).eps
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


def test_integer_frames_are_filtered_exactly():
    """16-bit frames: the response is exact integer arithmetic (equal to SciPy's on the same
    integers), and the estimate is the one of the scaled float frames, to the float32 rounding
    of the scaling (one half ulp, 2⁻²⁴ relative, per value; the mean of their effects is
    smaller still)."""
    raw = np.random.default_rng(5).integers(0, 65536, (6, 40, 52)).astype(np.uint16)
    ints = raw[0].astype(np.int64)
    np.testing.assert_array_equal(noise._immerkaer_response(raw[0].astype(np.int32)),
                                  ndimage.correlate(ints, MASK.astype(np.int64))[1:-1, 1:-1])
    scale = 1.0 / 65535
    scaled = raw.astype(np.float32) * np.float32(scale)
    assert math.isclose(noise.stack_noise_sigma(raw) * scale, noise.stack_noise_sigma(scaled),
                        rel_tol=2.0**-23)
