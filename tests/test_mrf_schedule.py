"""The one schedule driver (kernels/mrf/schedule.py) over every backend's half-sweeps."""

import hashlib

import numpy as np
import pytest

from kernels.mrf import reference as mrf
from kernels.mrf.schedule import Schedule, annealing_buckets
from tests.test_mrf_reference import random_model, started_mrf_solve


@pytest.fixture(params=("numpy", "taichi", "opencl"))
def solve(request):
    return started_mrf_solve(request.param)


def _digest(labels):
    return hashlib.sha256(np.ascontiguousarray(labels, np.int32).tobytes()).hexdigest()[:16]


ICM = Schedule((), 30)
SA = Schedule(tuple(annealing_buckets(2.0, 0.05, 10)), 6, seed=5)


# Labels, sweeps and final energies that the three separate schedule loops gave before they
# became one driver (recorded with the code of commit 2e4020d): the driver changed nothing.
@pytest.mark.parametrize("schedule,origin,digest,sweeps,final", [
    (ICM, (0, 0), "066d9032f8e0d454", 5, 235970095),
    (ICM, (3, 6), "f2fe88f969f605a4", 6, 239136010),
    (SA, (0, 0), "35f167a14ea9a299", 14, 213403960),
    (SA, (3, 6), "d264b2c9913fa2d1", 12, 217226926),
])
def test_labels_are_those_of_the_loops_before_the_driver(solve, schedule, origin, digest,
                                                         sweeps, final):
    model = random_model(37, 53, 13, seed=21, smoothness=4.0)
    got = solve(model, mrf.winner_take_all(model), schedule, origin, trace=True)
    assert _digest(got.labels) == digest and got.sweeps == sweeps
    assert got.energies[-1] == final == mrf.energy(model, got.labels)


@pytest.mark.parametrize("schedule,digest", [(ICM, "5d7100f6ef1e110c"), (SA, "71cbd8c97fbddacd")])
def test_coarse_to_fine_labels_are_those_before_the_driver(solve, schedule, digest):
    model = random_model(37, 53, 13, seed=21, smoothness=4.0)
    refine = Schedule(schedule.buckets[5:], schedule.quench, schedule.seed)
    got, _ = mrf.solve_coarse_to_fine(model, schedule, 3, solve, refine=refine)
    assert _digest(got.labels) == digest


@pytest.mark.parametrize("schedule", [ICM, SA])
def test_traced_energy_is_the_energy_of_the_labels_after_each_sweep(schedule):
    """The driver adds up the half-sweeps' energy changes; running 1, 2, … sweeps and
    measuring the labels directly gives the same numbers."""
    model = random_model(23, 30, 9, seed=3, smoothness=4.0)
    start = mrf.winner_take_all(model)
    traced = mrf.solve(model, start, schedule, trace=True)
    assert traced.energies[0] == mrf.energy(model, start)
    for n in range(1, traced.sweeps + 1):
        annealing = min(n, len(schedule.buckets))
        part = Schedule(schedule.buckets[:annealing], n - annealing, schedule.seed)
        labels = mrf.solve(model, start, part).labels
        assert traced.energies[n] == mrf.energy(model, labels)


def test_converged_energy_ends_the_annealing_early_and_the_same_on_every_backend(solve):
    model = random_model(41, 38, 12, seed=8, smoothness=5.0)
    start = mrf.winner_take_all(model)
    full = Schedule(tuple(annealing_buckets(0.3, 0.05, 25)), 8, seed=4)
    early = Schedule(full.buckets, full.quench, full.seed, converge=0.02)
    ref = mrf.solve(model, start, early, trace=True)
    whole = mrf.solve(model, start, full, trace=True)
    assert ref.sweeps < whole.sweeps
    # it stopped after the first sweep whose energy fell by less than 0.02 nats per pixel
    floor = 0.02 * mrf.ENERGY_SCALE * model.data.shape[0] * model.data.shape[1]
    drops = -np.diff(ref.energies)
    annealed = next(s for s in range(1, len(drops)) if drops[s] < floor) + 1
    assert all(d >= floor for d in drops[1: annealed - 1])
    assert ref.energies[: annealed + 1] == whole.energies[: annealed + 1]
    got = solve(model, start, early, trace=True)
    assert np.array_equal(got.labels, ref.labels) and got.energies == ref.energies
