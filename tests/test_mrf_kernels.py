"""The Taichi and OpenCL MRF optimisers against the NumPy reference: identical labels."""

import numpy as np
import pytest

from kernels import BackendSpec, get_backend
from kernels.mrf import reference as mrf
from kernels.mrf.schedule import Schedule, annealing_buckets
from kernels.runtime import BackendUnavailable
from tests.test_mrf_reference import random_model, started_mrf_solve

FAST = ("taichi", "opencl")


@pytest.fixture(params=FAST)
def fast_solve(request):
    return started_mrf_solve(request.param)


CASES = [  # (h, w, levels, seed): sizes that are not multiples of anything
    (1, 1, 3, 0), (1, 17, 5, 1), (13, 1, 4, 2), (31, 45, 11, 3), (64, 37, 23, 4),
]


@pytest.mark.parametrize("h,w,levels,seed", CASES)
@pytest.mark.parametrize("origin", [(0, 0), (5, 2)])
def test_icm_labels_are_identical(fast_solve, h, w, levels, seed, origin):
    model = random_model(h, max(w, 2), levels, seed)
    if w == 1:  # a one-column model
        model = mrf.LabelModel(model.values, model.data[:, :1].copy(), model.pairwise,
                               model.weight_x[:, :0].copy(), model.weight_y[:, :1].copy())
    start = mrf.winner_take_all(model)
    ref = mrf.solve(model, start, Schedule((), 40), origin, trace=True)
    got = fast_solve(model, start, Schedule((), 40), origin, trace=True)
    assert np.array_equal(got.labels, ref.labels)
    assert got.sweeps == ref.sweeps and got.energies == ref.energies


# the OpenCL heat bath keeps the energies of up to 128 labels; 131 takes its other path
@pytest.mark.parametrize("h,w,levels,seed", CASES[1:] + [(9, 14, 131, 5)])
@pytest.mark.parametrize("origin", [(0, 0), (3, 8)])
def test_annealing_labels_are_identical(fast_solve, h, w, levels, seed, origin):
    model = random_model(h, w, levels, seed, smoothness=5.0)
    schedule = Schedule(tuple(annealing_buckets(3.0, 0.05, 12)), 5, seed=seed + 11)
    start = mrf.winner_take_all(model)
    ref = mrf.solve(model, start, schedule, origin)
    got = fast_solve(model, start, schedule, origin)
    assert np.array_equal(got.labels, ref.labels)
    assert got.sweeps == ref.sweeps


def test_coarse_to_fine_is_identical(fast_solve):
    model = random_model(40, 52, 16, seed=9, smoothness=4.0)
    for schedule in (Schedule((), 20), Schedule(tuple(annealing_buckets(2, 0.1, 6)),
                                                        4, seed=2)):
        ref, _ = mrf.solve_coarse_to_fine(model, schedule, 3)
        got, _ = mrf.solve_coarse_to_fine(model, schedule, 3, solver=fast_solve)
        assert np.array_equal(got.labels, ref.labels)


def test_unknown_devices_are_a_clear_error():
    from kernels.mrf import taichi as mrf_taichi

    model = random_model(3, 3, 2)
    with pytest.raises(BackendUnavailable, match="taichi device"):
        mrf_taichi.solve(model, mrf.winner_take_all(model), Schedule((), 1), device="tpu")
    with pytest.raises(BackendUnavailable, match="no OpenCL device matches"):
        get_backend(BackendSpec("opencl", device="no-such-device-xyz")).mrf_solve(
            model, mrf.winner_take_all(model), Schedule((), 1))
