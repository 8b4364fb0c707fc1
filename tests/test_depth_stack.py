"""The fused geometric method (``depth_stack``) on every fast backend against its reference.

``kernels.geometric.reference.depth_stack`` is the composition of ``search_stack`` (with the
shiftable-window selection), Eq. 29 per pair (``optics.PairDepthMap``) and
``fusion.fuse_pair_depths``; the fast backends run all of it in their kernels. Tolerances:

- Eq. 29 in float32: ``x = c1·u/(1 + √(1 + c1·u))`` and ``1/(c0 − c2·x)`` are a handful of
  float32 operations without cancellation (``c2·x`` is a few per mille of ``c0``), each
  rounding by half an ulp, so the pair depth is within 8 ulp of the float64 value of the same
  ``Δσ``: ``rtol = 8·2⁻²⁴``.
- The fusion in float32 against the reference on the same pair depths and confidences:
  where both choose the same peak bin, the kernel's fused depth is ``lo + Σw(d − lo)/Σw`` over
  at most ``P`` votes (relative error ≤ ``(P + 2)·2⁻²⁴`` of ``d − lo``, so of the range) plus
  one rounding; the reference divides a float64 ``Σw·d`` by a float32 ``Σw`` (its weights are
  float32), so it is itself good to ``(P − 1)/2`` ulp of the depth, and rounds once more:
  ``(P + 2)·2⁻²⁴·range + (P + 4)·2⁻²⁴·|depth|``. The confidence is a few float32 products and
  quotients of numbers in ``[0, 1]``: ``1e-5``. The peak bin itself can
  differ where two bins' vote sums tie to float32 rounding, or a pair depth lies within float32
  rounding of a bin edge (``(d − lo)·bins/range`` in float32, ``floor((d − lo)/width)`` in
  float64); for continuous random confidences and depths both are rare, so at most 0.5 % of
  the pixels may differ beyond the arithmetic tolerance (measured here: none or a few pixels).
- The whole method against the reference: the search's float32 moments against the
  reference's sums differ at rounding level, which moves ``Δσ`` by less than ε on ≥ 99.5 % of
  pixels (tests/test_backend_parity.py); the fused depths then agree to 0.1 % of the range in
  RMS, and valid/invalid on ≥ 99.5 % of pixels.
"""

from __future__ import annotations

import numpy as np
import pytest

from kernels.fusion import fuse_pair_depths
from kernels.geometric import reference as geo
from kernels.optics import ImageDistanceSweep, StageSweep, ThinLens
from tests.test_backend_parity import _random_stack

ULP = 2.0**-24

# odd sizes: 97×131 spans strips and work-groups, 23×19 is smaller than the widest blur kernel,
# 64×70 is a stage sweep; 203×157 with the shipped defaults crosses several 64-row strips
CASES = [(0, (97, 131), False), (2, (64, 70), True), (3, (23, 19), False),
         (11, (203, 157), False)]
IDS = [f"seed{s}-{h}x{w}{'-stage' if st else ''}" for s, (h, w), st in CASES]


def _case(seed, shape, stage):
    frames, sweep, depth_range, pairs, intervals, bank, noise = _random_stack(seed, shape, stage)
    maps = [sweep.depth_map(i, j) for i, j in pairs]
    return frames, sweep, depth_range, pairs, intervals, bank, noise, maps


# ------------------------------------------------------------------ Eq. 29 as coefficients
@pytest.mark.parametrize("seed", range(4))
def test_pair_depth_map_is_eq29(seed):
    rng = np.random.default_rng(seed)
    focal = rng.uniform(15, 40)
    lo = focal * rng.uniform(1.4, 3.0)
    v = 1 / np.linspace(1 / focal - 1 / lo, 1 / focal - 1 / (lo * 1.02), 9)
    sweep = ImageDistanceSweep(ThinLens(focal, rng.uniform(1.5, 5), rng.uniform(50, 300)),
                               tuple(v))
    stage = StageSweep(tuple(float(k) for k in range(9)), rng.uniform(0.2, 1.0), 0.3)
    for sw, rng_ in ((sweep, (lo, lo * 1.02)), (stage, (0.0, 8.0))):
        for i, j in ((0, 3), (2, 8), (5, 1)):
            a, b = sw.search_interval(i, j, rng_)
            ds = np.linspace(3 * min(a, -1.0), 3 * max(b, 1.0), 20001)  # beyond: NaN depths
            want = sw.depth_from_delta_sigma(ds, i, j)
            got = sw.depth_map(i, j)(ds)
            np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
            # float64 rounding of either form, relative to the depths' magnitude
            scale = np.nanmax(np.abs(want))
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13 * scale,
                                       equal_nan=True)


def test_pair_depth_map_needs_two_settings():
    sweep = ImageDistanceSweep(ThinLens(25, 3, 100), (60.0, 60.0))
    with pytest.raises(ValueError, match="two different"):
        sweep.depth_map(0, 1)


def test_reference_depth_stack_is_the_composition():
    frames, sweep, depth_range, pairs, intervals, bank, noise, maps = _case(0, (40, 52), False)
    params = geo.GeometricParams()
    out = geo.depth_stack(frames, pairs, intervals, bank, params, noise, maps, depth_range,
                          16, 0.1, keep_pairs=True)
    found = geo.search_stack(frames, pairs, intervals, bank, params, noise)
    depths = np.stack([sweep.depth_from_delta_sigma(found.delta_sigma[p], i, j)
                       for p, (i, j) in enumerate(pairs)]).astype(np.float32)
    conf = np.where(np.isfinite(depths), found.confidence, 0).astype(np.float32)
    depth, fused = fuse_pair_depths(depths, conf, depth_range, 16, 0.1)
    np.testing.assert_array_equal(out.pairs.delta_sigma, found.delta_sigma)
    np.testing.assert_allclose(out.pairs.depth, depths, rtol=ULP, equal_nan=True)
    np.testing.assert_allclose(out.depth, depth, rtol=ULP, equal_nan=True)
    np.testing.assert_allclose(out.confidence, fused, atol=1e-6)
    assert geo.depth_stack(frames, pairs, intervals, bank, params, noise, maps,
                           depth_range).pairs is None


def test_depth_stack_refuses_mismatched_depth_maps(backend):
    frames, _, depth_range, pairs, intervals, bank, noise, maps = _case(5, (20, 24), False)
    with pytest.raises(ValueError, match="depth maps"):
        backend.depth_stack(frames, pairs, intervals, bank, geo.GeometricParams(), noise,
                            maps[:-1], depth_range)


# ------------------------------------------------------------------ fast backends
@pytest.mark.parametrize("seed,shape,stage", CASES, ids=IDS)
def test_fast_depth_stack_matches_reference(backend, seed, shape, stage):
    frames, sweep, depth_range, pairs, intervals, bank, noise, maps = _case(seed, shape, stage)
    params = geo.GeometricParams()  # the shipped defaults: R = 4, shiftable windows
    assert params.window_radius == 4 and params.shiftable_windows
    args = (frames, pairs, intervals, bank, params, noise, maps, depth_range, 32, 0.2)
    ref = geo.depth_stack(*args, keep_pairs=True)
    out = backend.depth_stack(*args, keep_pairs=True)
    for a in (out.depth, out.confidence, *vars(out.pairs).values()):
        assert a.dtype == np.float32
    assert out.depth.shape == shape and out.pairs.depth.shape == (len(pairs),) + shape

    within = np.abs(out.pairs.delta_sigma - ref.pairs.delta_sigma) <= params.epsilon
    assert within.mean() >= 0.995
    span = depth_range[1] - depth_range[0]
    assert np.mean(np.isfinite(out.depth) == np.isfinite(ref.depth)) >= 0.995
    both = np.isfinite(out.depth) & np.isfinite(ref.depth)
    rms = np.sqrt(np.mean((out.depth[both] - ref.depth[both]) ** 2))
    assert rms < 1e-3 * span, f"fused depth RMS differs by {100 * rms / span:.4f} % of range"
    assert np.mean(np.abs(out.confidence - ref.confidence) < 0.02) >= 0.99

    # Eq. 29 in the kernel, on the kernel's own Δσ
    for p, m in enumerate(maps):
        np.testing.assert_allclose(out.pairs.depth[p], m(out.pairs.delta_sigma[p]),
                                   rtol=8 * ULP, equal_nan=True)
    pair_ok = np.isfinite(out.pairs.depth)
    assert np.all(out.pairs.confidence[~pair_ok] == 0)

    # the fusion in the kernel, on the kernel's own pair depths and confidences
    depth64, conf64 = fuse_pair_depths(out.pairs.depth, out.pairs.confidence, depth_range,
                                       32, 0.2)
    tol = (len(pairs) + 2) * ULP * span + (len(pairs) + 4) * ULP * np.abs(depth64)
    same = (np.abs(out.depth - depth64) <= tol) | (np.isnan(out.depth) & np.isnan(depth64))
    same &= np.abs(out.confidence - conf64) <= 1e-5
    assert same.mean() >= 0.995, f"fusion differs on {100 * (1 - same.mean()):.3f} % of pixels"


def _agree(x: np.ndarray, y: np.ndarray, tol: float, share: float = 0.99) -> None:
    """``x`` equals ``y`` to ``tol`` (NaN where ``y`` is NaN) on at least ``share`` of the pixels.

    The window sums are exact integers; the arithmetic after them is per pixel and the same on
    both sides, but a compiler may fuse a multiply-add in a vectorised loop body and not in its
    remainder, and where a pixel falls relative to the vector lanes depends on the image's
    width and origin. That moves Φ by about an ulp, which can flip a decision only where two
    candidates tie to that precision: rare pixels, not the tile borders a halo error would hit.
    """
    same = (np.abs(x - y) <= tol) | (np.isnan(x) & np.isnan(y))
    assert same.mean() >= share, f"{100 * (1 - same.mean()):.2f} % of pixels differ"


def test_depth_stack_reads_integer_frames_in_place(backend):
    """uint16 frames with their scale give the result of the scaled float frames (the scale is
    applied as one float32 multiply either way: equal up to rounding, see :func:`_agree`)."""
    frames, _, depth_range, pairs, intervals, bank, noise, maps = _case(6, (45, 61), False)
    raw = np.round(frames * 65535).astype(np.uint16)
    scale = 1.0 / 65535
    params = geo.GeometricParams()
    a = backend.depth_stack(raw, pairs, intervals, bank, params, noise, maps, depth_range,
                            scale=scale)
    b = backend.depth_stack(raw.astype(np.float32) * np.float32(scale), pairs, intervals, bank,
                            params, noise, maps, depth_range)
    _agree(a.depth, b.depth, 8 * ULP * max(map(abs, depth_range)))  # a few float32 ulps
    _agree(a.confidence, b.confidence, 1e-5)


def test_a_tile_with_its_halo_gives_the_whole_images_pixels(backend):
    """A crop with the method's halo gives the whole image's result inside: exact window sums,
    and the per-pixel steps equal to float rounding (:func:`_agree`)."""
    frames, _, depth_range, pairs, intervals, bank, noise, maps = _case(8, (150, 170), False)
    params = geo.GeometricParams()
    args = (pairs, intervals, bank, params, noise, maps, depth_range)
    whole = backend.depth_stack(frames, *args, keep_pairs=True)
    reach = geo.halo(bank, params)
    y0, y1, x0, x1 = 37, 101, 45, 133  # not aligned to strips, blocks or vectors
    crop = frames[:, y0 - reach : y1 + reach, x0 - reach : x1 + reach]
    part = backend.depth_stack(crop, *args, keep_pairs=True)
    inner = (slice(reach, reach + y1 - y0), slice(reach, reach + x1 - x0))
    _agree(part.depth[inner], whole.depth[y0:y1, x0:x1], 8 * ULP * max(map(abs, depth_range)))
    _agree(part.confidence[inner], whole.confidence[y0:y1, x0:x1], 1e-5)
    _agree(part.pairs.delta_sigma[(slice(None),) + inner],
           whole.pairs.delta_sigma[:, y0:y1, x0:x1], 1e-5)  # px


def test_no_pairs_gives_no_depth(backend):
    out = backend.depth_stack(np.zeros((3, 9, 11), np.float32), [], [], None,
                              geo.GeometricParams(), 0.01, [], (0.0, 1.0), keep_pairs=True)
    assert np.all(np.isnan(out.depth)) and np.all(out.confidence == 0)
    assert out.pairs.depth.shape == (0, 9, 11)


@pytest.mark.parametrize("width", [1, 8])
def test_opencl_vector_widths_fuse_like_the_reference(width, geometric_opencl, monkeypatch):
    """The GPU code path (one column per work-item, blocks of LS columns) and the AVX2 one."""
    gocl = geometric_opencl
    monkeypatch.setattr(gocl, "VECTOR_WIDTH", width)
    frames, _, depth_range, pairs, intervals, bank, noise, maps = _case(7, (45, 77), False)
    args = (frames, pairs, intervals, bank, geo.GeometricParams(), noise, maps, depth_range)
    ref = geo.depth_stack(*args)
    out = gocl.depth_stack(*args)
    span = depth_range[1] - depth_range[0]
    both = np.isfinite(out.depth) & np.isfinite(ref.depth)
    assert np.mean(np.isfinite(out.depth) == np.isfinite(ref.depth)) >= 0.995
    assert np.sqrt(np.mean((out.depth[both] - ref.depth[both]) ** 2)) < 1e-3 * span


@pytest.mark.parametrize("width", [None, 1])
def test_opencl_later_level_paths_agree(width, geometric_opencl, monkeypatch):
    """The later search levels read P and R through a window shared by the lanes where it fits
    (``WINDOW`` bank intervals) and through gathers where it does not: both give the same
    search (the same floats in the same order, up to how a compiler fuses a multiply-add,
    :func:`_agree`). ``WINDOW = 1`` sends nearly every vector down the gather paths."""
    gocl = geometric_opencl
    monkeypatch.setattr(gocl, "VECTOR_WIDTH", width)
    frames, _, depth_range, pairs, intervals, bank, noise, maps = _case(9, (83, 141), False)
    args = (frames, pairs, intervals, bank, geo.GeometricParams(), noise, maps, depth_range)
    runs = {}
    for window in (1, 16):
        monkeypatch.setattr(gocl, "WINDOW", window)
        runs[window] = gocl.depth_stack(*args, keep_pairs=True)
    gathered, windowed = runs[1], runs[16]
    _agree(windowed.pairs.delta_sigma, gathered.pairs.delta_sigma, 1e-5)  # px
    _agree(windowed.depth, gathered.depth, 8 * ULP * max(map(abs, depth_range)))


def test_a_wide_strip_runs(backend):
    """A 1058-px-wide block (a 1024-px pipeline tile and its halo, 67 vectors of 16): the
    fusion kernel once ran in work-groups so large that PoCL's per-group private arrays
    overflowed a thread stack there."""
    frames, _, depth_range, pairs, intervals, bank, noise, maps = _case(12, (70, 1058), False)
    out = backend.depth_stack(np.round(frames * 65535).astype(np.uint16), pairs, intervals,
                              bank, geo.GeometricParams(), noise, maps, depth_range,
                              scale=1 / 65535)
    assert out.depth.shape == (70, 1058) and np.isfinite(out.depth).mean() > 0.5
