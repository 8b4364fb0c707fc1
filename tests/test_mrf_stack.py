"""The MRF of a whole stack (kernels/mrf/stack.py): data term, Gauss-Newton terms, the method
end to end on small rendered stacks, and its confidence (kernels/mrf/confidence.py)."""

import numpy as np
import pytest
from scipy import ndimage

from kernels.geometric import reference as geo
from kernels.mrf import confidence as conf
from kernels.mrf import reference as mrf
from kernels.mrf import stack
from kernels.optics import StageSweep, max_abs_delta_sigma
from kernels.render import defocus
from kernels.scale_space import BlurBank

NOISE = 0.004


class Stack:
    """A stage sweep of ``n`` frames (blur 0.7 px per z step) of a texture over ``depth``."""

    def __init__(self, depth, n=7, seed=0, texture=None, k=2, noise=NOISE):
        rng = np.random.default_rng(seed)
        h, w = depth.shape
        if texture is None:
            texture = ndimage.gaussian_filter(rng.random((h, w)), 0.7) * 2.0 - 0.5
        self.sweep = StageSweep(tuple(float(z) for z in range(n)), 0.7)
        self.depth_range = (0.0, float(n - 1))
        self.frames = np.stack([defocus(np.asarray(texture, np.float32),
                                        self.sweep.sigma(depth, f)) for f in range(n)])
        self.frames += rng.normal(0, noise, self.frames.shape).astype(np.float32)
        self.pairs = [(i, i + k) for i in range(n - k)]
        self.intervals = [self.sweep.search_interval(i, j, self.depth_range)
                          for i, j in self.pairs]
        self.bank = BlurBank.covering(max_abs_delta_sigma(self.sweep, self.pairs,
                                                          self.depth_range))
        self.truth = depth

    def data(self, workers=1):
        return stack.StackData(self.frames, self.pairs, self.intervals, self.sweep,
                               self.depth_range, self.bank, NOISE, workers)

    def solve(self, params, workers=1, solver=mrf.solve):
        contrast = mrf.neighbour_contrast(self.frames.mean(0))
        return stack.mrf_depth(self.frames, self.pairs, self.intervals, self.sweep,
                               self.depth_range, self.bank, params, NOISE, contrast, solver,
                               workers=workers)


FAST = dict(levels=33, relax=40, gauss_newton=2)


def plane(h=40, w=52):
    return np.broadcast_to(np.linspace(1.2, 4.6, w), (h, w)).copy()


def steps(h=40, w=60):
    return np.where(np.arange(w) < w // 2, 1.5, 4.2)[None].repeat(h, 0)


@pytest.mark.parametrize("radius", [0, 1])
def test_volume_is_the_sum_of_the_pairs_geometric_data_terms(radius):
    """Each label's cost is Eq. 25 of every pair at that depth's Δσ, summed, in nats."""
    s = Stack(plane(), n=6, k=2)
    data = s.data()
    values = np.array([3.0, 27.0, 50.0, 81.5, 100.0])
    vol = data.volume(values, radius)
    nats = 1.0 / (2 * NOISE**2 * (2 * radius + 1) ** 2)
    for n, x in enumerate(values):
        expect = np.zeros(s.frames.shape[1:])
        depth = np.full(expect.shape, data.depth(x))
        for (i, j), iv in zip(s.pairs, s.intervals, strict=True):
            lev_i, lev_j = data.levels[i], data.levels[j]
            neg, pos = geo.side_moments(lev_i, s.frames[j], radius), geo.side_moments(
                lev_j, s.frames[i], radius)
            ds = stack.PairOptics(i, j, iv).delta_sigma(s.sweep, depth)
            expect += geo.data_term(ds, neg, pos, s.bank) * nats
        # float32 residuals of ~1e-2 squared and summed: relative rounding ~1e-6
        np.testing.assert_allclose(vol[..., n], expect, rtol=2e-5, atol=1e-3)


def test_gauss_newton_gradient_is_the_derivative_of_the_data_term():
    s = Stack(plane(), n=6)
    data = s.data()
    rng = np.random.default_rng(1)
    x = 20.0 + 60.0 * rng.random(s.frames.shape[1:])
    h = 1e-4
    numeric = (data.terms(x + h).nats - data.terms(x - h).nats) / (2 * h)
    terms = data.terms(x)
    # away from bank-level boundaries (a kink of the blend) the derivative is exact
    smooth = np.abs(numeric - terms.gradient) < 1e-3 * (1 + np.abs(numeric))
    assert smooth.mean() > 0.95
    assert np.all(terms.curvature >= 0) and np.all(terms.noise_curvature >= 0)


def test_white_noise_shows_its_expected_data_term_and_information():
    """On frames of pure white noise, the data term and the Gauss-Newton curvature average to
    what :class:`DataTerms` says noise alone gives: the confidence's noise floor is right."""
    rng = np.random.default_rng(4)
    s = Stack(plane(64, 64), n=6, texture=np.zeros((64, 64)), noise=0.0)
    s.frames = rng.normal(0.5, NOISE, s.frames.shape).astype(np.float32)
    data = s.data()
    x = np.full(s.frames.shape[1:], 41.0)
    t = data.terms(x)
    inner = (slice(12, -12), slice(12, -12))  # the bank's reflections leave the edges
    assert t.nats[inner].mean() == pytest.approx(t.noise_nats[inner].mean(), rel=0.05)
    assert t.curvature[inner].mean() == pytest.approx(t.noise_curvature[inner].mean(), rel=0.1)


def test_mrf_recovers_a_plane_and_a_step():
    for depth in (plane(), steps()):
        s = Stack(depth)
        found = s.solve(mrf.MRFParams(**FAST))
        err = found.depth - depth
        assert np.sqrt(np.mean(err[6:-6, 6:-6] ** 2)) < 0.02 * 5  # 2 % of the 5-unit range
        assert np.median(found.confidence) > 0.5
    # the step stays sharp: at most one pixel per row between the two plateaus
    between = (found.depth > 1.5 + 0.3) & (found.depth < 4.2 - 0.3)
    assert between[6:-6].sum(axis=1).mean() <= 1.0


def test_pixels_far_from_texture_have_no_confidence():
    """A band of texture between flat halves: the MRF fills the flat parts, but only pixels
    within a few ℓ of the texture are confident."""
    rng = np.random.default_rng(2)
    h, w = 40, 90
    texture = np.full((h, w), 0.5)
    texture[:, 35:55] += ndimage.gaussian_filter(rng.random((h, 20)), 0.7) * 2 - 1.0
    s = Stack(plane(h, w), texture=texture, seed=3)
    params = mrf.MRFParams(**FAST)
    found = s.solve(params)
    c = found.confidence
    assert np.median(c[:, 38:52]) > 0.5
    far = 8 * params.evidence_scale
    assert c[:, : int(35 - far)].max() < 0.2 and c[:, int(55 + far):].max() < 0.2
    flat = Stack(plane(h, w), texture=np.full((h, w), 0.5), seed=3).solve(params)
    assert flat.confidence.max() < 0.2


def test_an_ambiguous_window_has_no_confidence():
    """A window whose data are as good at another depth cannot support its answer."""
    values = np.linspace(0, 100, 51)
    h, w = 12, 14
    x = np.full((h, w), 30.0)
    # two equal minima, at 30 % and 70 %, and a clear one at 30 % only
    twin = np.minimum((values - 30) ** 2, (values - 70) ** 2) * 0.05
    single = (values - 30) ** 2 * 0.05
    rows, cols = conf.joined(x, 7.0)
    ratio = np.ones((h, w))
    for curve, expect_small in ((twin, True), (single, False)):
        vol = np.broadcast_to(curve, (h, w, len(values))).astype(np.float32)
        m = conf.ambiguity_margin(vol, values, x, ratio, rows, cols, 3.0, 5.0)
        assert (m.max() < 1e-3) == expect_small


def test_segment_window_does_not_cross_lines():
    x = np.where(np.arange(30) < 12, 10.0, 60.0)[None].repeat(20, 0)
    rows, cols = conf.joined(x, 7.0)
    impulse = np.zeros((20, 30))
    impulse[10, 5] = 1.0
    out = conf.segment_window(impulse, rows, cols, 3.0)
    assert out[10, 5] == pytest.approx(1.0)
    assert out[10, 8] == pytest.approx(np.exp(-1.0))  # e^{−d/ℓ}
    assert np.all(out[:, 12:] == 0)  # the other side of the step gets nothing


def test_pairs_in_threads_give_the_same_answer():
    s = Stack(steps(30, 41), seed=6)
    params = mrf.MRFParams(**FAST, optimizer="sa", iterations=6, scales=2)
    one, two = s.solve(params, workers=1), s.solve(params, workers=2)
    for name in ("depth", "confidence", "delta_sigma", "residual", "labels"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name), err_msg=name)


def test_halo_grows_with_every_step_and_is_aligned():
    bank = BlurBank.covering(3.0)
    small = stack.halo(bank, mrf.MRFParams(iterations=2, scales=1, relax=0))
    assert small == bank.halo + 1 + 2 * 2 + 1 + conf.window_reach(3.0)
    assert stack.halo(bank, mrf.MRFParams(iterations=2, scales=1, relax=5)) == small + 2 * 3 * 5
    big = stack.halo(bank, mrf.MRFParams(iterations=5, scales=3))
    assert big > small and big % 4 == 0
