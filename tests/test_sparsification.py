"""Sparsification curves (benchmarks/sparsification.py): the ranking, the oracle, coverage."""

import numpy as np

from benchmarks.sparsification import at_equal_coverage, pooled, sparsification_curve


def test_a_confidence_that_ranks_errors_gives_the_oracle():
    truth = np.zeros(100)
    error = np.arange(100, dtype=float)
    depth = truth + error
    curve = sparsification_curve(depth, -error, truth)  # most confident = smallest error
    for f in (0.1, 0.5, 1.0):
        k = round(f * 100)
        expected = np.sqrt(np.mean(error[:k] ** 2))
        assert curve.at(f) == curve.at(f, oracle=True)
        np.testing.assert_allclose(curve.at(f), expected, rtol=1e-12)
    reversed_curve = sparsification_curve(depth, error, truth)
    assert reversed_curve.at(0.1) > reversed_curve.at(0.1, oracle=True)


def test_constant_confidence_gives_the_plain_rms_and_nan_depths_end_the_curve():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(20, 30))
    depth = truth + rng.normal(size=truth.shape)
    depth[:5] = np.nan                       # a quarter without a depth
    truth[0, 0] = np.nan                     # a pixel without truth is left out
    curve = sparsification_curve(depth, np.ones_like(depth), truth)
    assert curve.valid_fraction == (15 * 30) / (20 * 30 - 1)
    assert curve.at(0.8) is None             # past the valid fraction
    kept = np.isfinite(depth) & np.isfinite(truth)
    np.testing.assert_allclose(curve.at(curve.valid_fraction),
                               np.sqrt(np.mean((depth - truth)[kept] ** 2)), rtol=1e-12)


def test_equal_coverage_and_pooling():
    truth = np.zeros(10)
    a = sparsification_curve(np.r_[np.ones(8), np.nan, np.nan], np.ones(10), truth)
    b = sparsification_curve(np.full(10, 2.0), np.ones(10), truth)
    assert at_equal_coverage(a, b) == (0.8, 1.0, 2.0)
    both = pooled([(np.ones(4), np.ones(4), np.zeros(4)), (np.full(4, 3.0), np.zeros(4),
                                                           np.zeros(4))], np.array([0.5, 1.0]))
    assert both["rms"][0] == 1.0             # the confident scene's pixels first
    np.testing.assert_allclose(both["rms"][1], np.sqrt(5.0), rtol=1e-12)
