"""The NumPy reference of the discrete MRF model (Ban et al. 2022, §2.1; kernels/mrf)."""

import numpy as np
import pytest
from scipy import ndimage

from kernels import BackendSpec, get_backend
from kernels.focused_image import focused_image
from kernels.mrf import reference as mrf
from kernels.mrf.schedule import BUCKETS_PER_T, Schedule
from kernels.runtime import BackendUnavailable


def random_model(h=19, w=23, levels=9, seed=0, smoothness=3.0, truncation=1.0):
    rng = np.random.default_rng(seed)
    ds = np.linspace(-2.0, 3.0, levels)
    data = rng.integers(0, 4 * mrf.ENERGY_SCALE, (h, w, levels)).astype(np.int32)
    return mrf.LabelModel(ds, data, mrf.pairwise_table(ds, smoothness, truncation),
                          rng.integers(0, mrf.WEIGHT_ONE + 1, (h, w - 1)).astype(np.int32),
                          rng.integers(0, mrf.WEIGHT_ONE + 1, (h - 1, w)).astype(np.int32))



def started_mrf_solve(name: str):
    """``name``'s ``mrf_solve``, run once on a tiny model (start-up, compilation); skips the
    test where the backend does not start here."""
    try:
        solve = get_backend(BackendSpec(name)).mrf_solve
        model = random_model(3, 4, 2)
        solve(model, mrf.winner_take_all(model), Schedule((), 1))
    except (BackendUnavailable, ImportError) as e:
        pytest.skip(reason=f"{name} does not start here: {e}")
    return solve


def direct_energy(model, labels):
    """E(l) by a plain loop over pixels and edges: an independent reading of the definition."""
    h, w = labels.shape
    total = 0
    for y in range(h):
        for x in range(w):
            a = labels[y, x]
            total += int(model.data[y, x, a])
            if x + 1 < w:
                total += int(model.pairwise[a, labels[y, x + 1]]) * int(model.weight_x[y, x])
            if y + 1 < h:
                total += int(model.pairwise[a, labels[y + 1, x]]) * int(model.weight_y[y, x])
    return total


def test_energy_is_the_sum_of_data_and_weighted_pairwise_terms():
    model = random_model(7, 9, 5)
    labels = np.random.default_rng(1).integers(0, 5, (7, 9)).astype(np.int32)
    assert mrf.energy(model, labels) == direct_energy(model, labels)


def test_local_energies_are_the_energy_change_of_one_pixel():
    model = random_model(6, 8, 6, seed=2)
    labels = np.random.default_rng(3).integers(0, 6, (6, 8)).astype(np.int32)
    local = mrf.local_energies(model, labels)
    base = mrf.energy(model, labels)
    for y, x in [(0, 0), (2, 5), (5, 7), (3, 0)]:
        for a in range(6):
            changed = labels.copy()
            changed[y, x] = a
            assert (mrf.energy(model, changed) - base
                    == int(local[y, x, a]) - int(local[y, x, labels[y, x]]))
    candidates = np.random.default_rng(4).integers(0, 6, (6, 8, 3))
    np.testing.assert_array_equal(mrf.local_energies(model, labels, candidates),
                                  np.take_along_axis(local, candidates, -1))


def test_pairwise_prior_is_the_truncated_quadratic_line_process():
    ds = np.array([0.0, 0.5, 1.0, 3.0])
    table = mrf.pairwise_table(ds, smoothness=2.0, truncation=1.0)
    nats = table / (mrf.ENERGY_SCALE / mrf.WEIGHT_ONE)
    # λ·min(Δ², T): smooth below √T, a flat λT for a step
    np.testing.assert_allclose(nats[0], [0.0, 0.5, 2.0, 2.0], atol=1e-2)
    assert np.array_equal(table, table.T)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_icm_energy_never_increases(seed):
    model = random_model(seed=seed)
    result = mrf.solve(model, mrf.winner_take_all(model), Schedule((), 50), trace=True)
    e = np.array(result.energies)
    assert len(e) >= 3
    assert np.all(np.diff(e) <= 0)
    assert e[-1] < e[0]
    # it stopped because a sweep changed nothing: the labels are a fixed point
    again = mrf.solve(model, result.labels, Schedule((), 5))
    assert again.sweeps == 1 and np.array_equal(again.labels, result.labels)


def test_icm_breaks_ties_towards_the_smallest_label():
    ds = np.linspace(0, 1, 4)
    data = np.zeros((3, 3, 4), np.int32)
    model = mrf.LabelModel(ds, data, mrf.pairwise_table(ds, 0.0, 1.0),
                           np.zeros((3, 2), np.int32), np.zeros((2, 3), np.int32))
    labels = np.full((3, 3), 3, np.int32)
    assert np.all(mrf.solve(model, labels, Schedule((), 3)).labels == 0)


def test_gibbs_draw_follows_the_bucketed_boltzmann_distribution():
    n, levels = 40000, 4
    e = np.tile(np.array([0, 1, 2, 6]) * 1000, (n, 1)).astype(np.int32)
    bucket = 250  # T = 16 * 250 quanta
    r = mrf.random_u32(7, 0, np.arange(n) // 200, np.arange(n) % 200)
    drawn = mrf.gibbs_draw(e, bucket, mrf.gibbs_weights(levels), r)
    table = mrf.gibbs_weights(levels)
    p = table[np.minimum(e[0] // bucket, len(table) - 1)].astype(float)
    p /= p.sum()
    freq = np.bincount(drawn, minlength=levels) / n
    np.testing.assert_allclose(freq, p, atol=0.01)
    # and the weights are exp(-E/T) to within a bucket
    expect = np.exp(-e[0] / (bucket * BUCKETS_PER_T))
    np.testing.assert_allclose(p, expect / expect.sum(), atol=0.03)


def test_random_numbers_are_counter_based():
    y, x = np.arange(50) // 10, np.arange(50) % 10
    a = mrf.random_u32(3, 5, y, x)
    assert np.array_equal(a, mrf.random_u32(3, 5, y, x))
    assert np.array_equal(a[17:30], mrf.random_u32(3, 5, y[17:30], x[17:30]))
    assert not np.array_equal(a, mrf.random_u32(3, 6, y, x))
    assert not np.array_equal(a, mrf.random_u32(4, 5, y, x))
    u = mrf.random_u32(0, 0, np.arange(100000) // 300, np.arange(100000) % 300) / 2.0**32
    assert abs(u.mean() - 0.5) < 0.005 and abs(u.var() - 1 / 12) < 0.002


def test_coarser_model_is_a_quarter_of_the_fine_energy_of_block_constant_labels():
    m = random_model(12, 16, 7, seed=4)
    # multiples of 4, so that the floored means are exact
    model = mrf.LabelModel(m.values, m.data // 4 * 4, m.pairwise, m.weight_x // 4 * 4,
                           m.weight_y // 4 * 4)
    coarse = mrf.coarser(model)
    assert coarse.shape == (6, 8)
    labels = np.random.default_rng(5).integers(0, 7, coarse.shape).astype(np.int32)
    fine = labels.repeat(2, 0).repeat(2, 1)
    assert 4 * mrf.energy(coarse, labels) == mrf.energy(model, fine)
    odd = mrf.coarser(random_model(7, 9, 3))
    assert odd.shape == (4, 5) and odd.weight_x.shape == (4, 4) and odd.weight_y.shape == (3, 5)


@pytest.mark.parametrize("scales", [1, 2])
def test_annealing_reaches_lower_energy_than_icm(scales):
    """On a model with a step and noisy data, ICM from the data-only labels stops in a local
    minimum that annealing gets below."""
    rng = np.random.default_rng(11)
    h, w, levels = 40, 56, 33
    values = np.linspace(0.0, 100.0, levels)
    truth = np.where(np.arange(w) < 23, 20.0, 75.0)[None].repeat(h, 0)
    data = 0.02 * (values - truth[..., None]) ** 2 + rng.gamma(1.0, 8.0, (h, w, levels))
    model = mrf.build_model(data, values, rng.random((h, w)), mrf.MRFParams(
        smoothness=0.2, truncation=50.0, edge_scale=0.0), contrast=1.0)
    icm = mrf.MRFParams(optimizer="icm", scales=scales)
    sa = mrf.MRFParams(optimizer="sa", iterations=40, seed=3, scales=scales)
    energies = [mrf.energy(model, mrf.solve_coarse_to_fine(
        model, p.schedule(), scales, refine=p.schedule(refine=True))[0].labels)
        for p in (icm, sa)]
    assert energies[1] < energies[0]


def test_pyramid_scales_stop_at_a_coarsest_side_of_16():
    assert mrf.pyramid_scales((480, 640), 4) == 4
    assert mrf.pyramid_scales((40, 300), 4) == 2


def test_params_are_validated():
    with pytest.raises(ValueError, match="levels"):
        mrf.MRFParams(levels=1)
    with pytest.raises(ValueError, match="optimizer"):
        mrf.MRFParams(optimizer="bp")
    with pytest.raises(ValueError, match="t_end"):
        mrf.MRFParams(t_start=0.1, t_end=1.0)
    with pytest.raises(ValueError, match="evidence_scale"):
        mrf.MRFParams(evidence_scale=0.0)
    with pytest.raises(ValueError, match="curvature"):
        mrf.MRFParams(curvature=-1.0)


def test_focused_image_takes_the_frames_in_focus_and_can_sharpen_them():
    rng = np.random.default_rng(0)
    sharp = ndimage.gaussian_filter(rng.random((40, 50)), 1.5).astype(np.float32)

    class Sweep:  # frame k is in focus at depth k; blur grows 1.2 px per unit of defocus
        def sigma(self, depth, k):
            return 1.2 * (k - np.asarray(depth))

    depth = np.where(np.arange(50) < 25, 1.0, 2.4)[None].repeat(40, 0)
    frames = np.stack([ndimage.gaussian_filter(sharp, 1.2 * abs(k - 1.0)) for k in range(4)])
    right = np.stack([ndimage.gaussian_filter(sharp, 1.2 * abs(k - 2.4)) for k in range(4)])
    frames[:, :, 25:] = right[:, :, 25:]

    def err(a, cols):
        return float(np.sqrt(np.mean((a - sharp)[4:-4, cols] ** 2)))

    aif = focused_image(frames, depth, Sweep())
    left, far = slice(4, 21), slice(29, 46)
    assert err(aif, left) < 1e-3  # frame 1 is in focus there
    assert err(aif, far) < 0.5 * err(frames.mean(0), far)
    # the blend trades a little blur for averaged noise (none here) against the nearest frame
    assert err(aif, far) <= 1.3 * err(frames[2], far)
    sharpened = focused_image(frames, depth, Sweep(), max_deblur=1.0)
    assert err(sharpened, far) < 0.7 * err(aif, far)  # no noise: the inverse blur pays
    no_depth = focused_image(frames, np.full(depth.shape, np.nan), Sweep())
    assert np.isfinite(no_depth).all() and err(no_depth, left) < 1e-3
