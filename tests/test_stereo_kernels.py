"""The Taichi and OpenCL stereo kernels against the NumPy reference: identical integers.

Costs, path sums and winners are integer arithmetic in every backend (the reciprocal
normalisation, 16-bit path sums bounded by ``StereoParams``), so equality is exact, not within
a tolerance. Sizes are prime-ish and label counts are not multiples of the 16-lane vectors.
"""

import numpy as np
import pytest

from kernels import BackendSpec, get_backend
from kernels.runtime import BackendUnavailable
from kernels.stereo import reference as st

FAST = ("taichi", "opencl")


@pytest.fixture(params=FAST)
def backend(request):
    try:
        b = get_backend(BackendSpec(request.param))
        v = np.zeros((3, 4), np.int32)
        b.stereo_match(v, v, v, (0, 1), st.StereoParams())
    except (BackendUnavailable, ImportError) as e:
        pytest.skip(reason=f"{request.param} does not start here: {e}")
    return b


CASES = [  # (h, w, disparity range, seed)
    (1, 1, (0, 0), 0), (1, 17, (-3, 5), 1), (13, 1, (0, 4), 2), (23, 37, (-7, 9), 3),
    (31, 45, (2, 34), 4), (9, 70, (-20, -1), 5),
]


def views(h, w, seed):
    rng = np.random.default_rng(seed)
    return tuple(rng.integers(0, st.LEVELS, (h, w)).astype(np.int32) for _ in range(3))


@pytest.mark.parametrize("h,w,d_range,seed", CASES)
def test_cost_volume_is_identical(backend, h, w, d_range, seed):
    left, center, right = views(h, w, seed)
    ref = st.cost_volume(left, center, right, d_range, st.StereoParams())
    got = backend.stereo_cost_volume(left, center, right, d_range, st.StereoParams())
    assert got.dtype == ref.dtype and np.array_equal(got, ref)


@pytest.mark.parametrize("paths", [4, 8])
@pytest.mark.parametrize("h,w,d_range,seed", CASES)
def test_match_is_identical(backend, h, w, d_range, seed, paths):
    left, center, right = views(h, w, seed)
    params = st.StereoParams(paths=paths, p1=40, p2=700, p2_edge=30)
    ref = st.match(left, center, right, d_range, params)
    got = backend.stereo_match(left, center, right, d_range, params)
    assert (got.d_min, got.labels) == (ref.d_min, ref.labels)
    for name, a in ref.arrays().items():
        assert np.array_equal(got.arrays()[name], a), name


def test_ties_go_to_the_smallest_label(backend):
    """Flat views: every label costs the same, so every winner is a tie."""
    flat = np.full((11, 19), 300, np.int32)
    ref = st.match(flat, flat, flat, (-4, 6), st.StereoParams())
    got = backend.stereo_match(flat, flat, flat, (-4, 6), st.StereoParams())
    assert np.all(ref.best == 0)
    for name, a in ref.arrays().items():
        assert np.array_equal(got.arrays()[name], a), name


def test_largest_sums_stay_exact(backend):
    """Black-and-white views with the largest penalties 8 paths allow: the path sums use the
    top bit of the 16-bit unsigned sums (above 32767) and must neither wrap nor go negative."""
    rng = np.random.default_rng(7)
    left, center, right = (np.where(rng.random((17, 29)) < 0.5, 0, st.LEVELS - 1).astype(
        np.int32) for _ in range(3))
    top = st.SUM_MAX // 8 - st.COST_MAX
    params = st.StereoParams(paths=8, p1=top, p2=top, p2_edge=10000)
    ref = st.match(left, center, right, (-5, 5), params)
    assert ref.s_second.max() > 32767
    got = backend.stereo_match(left, center, right, (-5, 5), params)
    for name, a in ref.arrays().items():
        assert np.array_equal(got.arrays()[name], a), name


def test_a_gpu_that_is_missing_is_an_error_not_a_fallback(backend):
    import shutil

    if backend.name == "opencl":
        device = "no-such-device"
    elif shutil.which("nvidia-smi"):
        pytest.skip("a GPU exists here")
    else:
        device = "cuda"
    v = np.zeros((3, 4), np.int32)
    with pytest.raises(BackendUnavailable):
        get_backend(BackendSpec(backend.name, device)).stereo_match(v, v, v, (0, 1),
                                                                    st.StereoParams())
