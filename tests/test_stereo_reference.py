"""The three-view stereo reference (thesis 003, §3.2.1; CONTRACT §6) against direct evaluations
of its definitions and on views whose disparity is known."""

import math

import numpy as np
import pytest
from scipy import ndimage

from kernels.optics import OpticsError, depth_from_disparity, disparity_from_depth
from kernels.render_views import Layer, render_sharp_views
from kernels.stereo import reference as st

PARAMS = st.StereoParams()


def random_views(h, w, seed, levels=st.LEVELS):
    rng = np.random.default_rng(seed)
    return tuple(rng.integers(0, levels, (h, w)).astype(np.int32) for _ in range(3))


def test_cost_volume_is_eq34_pixel_by_pixel():
    left, center, right = random_views(5, 7, 0)
    d_range = (-2, 3)
    got = st.cost_volume(left, center, right, d_range, PARAMS)
    h, w = center.shape
    clamp = lambda v, n: min(max(v, 0), n - 1)  # noqa: E731
    for y in range(h):
        for x in range(w):
            taps = [(clamp(y + oy, h), clamp(x + ox, w)) for oy, ox in st.TAPS]
            wts = [round(st.WEIGHT_ONE * math.exp(
                -abs(int(center[r, c]) - int(center[y, x])) / ((st.LEVELS - 1) * PARAMS.gamma_c)
                - math.hypot(oy, ox) / PARAMS.gamma_d)) for (r, c), (oy, ox) in zip(
                    taps, st.TAPS, strict=True)]
            recip = st.RECIP_ONE // sum(wts)
            for i, d in enumerate(range(d_range[0], d_range[1] + 1)):
                sides = []
                for view, shift in ((left, d), (right, -d)):
                    if not 0 <= x + shift < w:
                        sides.append(st.COST_MAX)
                        continue
                    num = sum(wt * abs(int(center[r, c]) - int(view[r, clamp(c + shift, w)]))
                              for wt, (r, c) in zip(wts, taps, strict=True))
                    sides.append((num * recip) >> st.RECIP_SHIFT)
                    # (num·R) >> 15 is COST_SCALE times the weighted mean |ΔI|, floored, with
                    # R = ⌊COST_SCALE·2^15/ΣW⌋ off by less than one part in COST_SCALE·2^15/ΣW
                    mean = st.COST_SCALE * num / sum(wts)
                    assert mean * (1 - sum(wts) / st.RECIP_ONE) - 1 <= sides[-1] <= mean
                assert got[y, x, i] == min(sides)


def test_weights_fall_with_colour_and_distance():
    table = st.weight_table(PARAMS)
    assert table[0, 0] == st.WEIGHT_ONE
    assert np.all(np.diff(table, axis=1) <= 0) and np.all(np.diff(table, axis=0) <= 0)
    assert table[1, 0] == round(st.WEIGHT_ONE * math.exp(-1 / PARAMS.gamma_d))


def brute_path(cost, center, direction, params):
    """``L_r`` by the recursion of the module docstring, one pixel at a time."""
    h, w, n = cost.shape
    dy, dx = direction
    out = np.zeros((h, w, n), np.int64)
    ys = range(h) if dy >= 0 else range(h - 1, -1, -1)
    xs = range(w) if dx >= 0 else range(w - 1, -1, -1)
    order = [(y, x) for y in ys for x in xs] if dx == 0 or dy == 0 else [
        (y, x) for y in ys for x in xs]
    for y, x in order:
        qy, qx = y - dy, x - dx
        c = cost[y, x].astype(np.int64)
        if not (0 <= qy < h and 0 <= qx < w):
            out[y, x] = c
            continue
        prev = out[qy, qx]
        m = prev.min()
        p2 = max(params.p1, params.p2 * params.p2_edge
                 // (params.p2_edge + abs(int(center[y, x]) - int(center[qy, qx]))))
        for i in range(n):
            cand = [prev[i], m + p2]
            if i > 0:
                cand.append(prev[i - 1] + params.p1)
            if i < n - 1:
                cand.append(prev[i + 1] + params.p1)
            out[y, x, i] = c[i] + min(cand) - m
    return out


@pytest.mark.parametrize("direction", st.DIRECTIONS[8])
def test_path_costs_follow_the_recursion(direction):
    rng = np.random.default_rng(3)
    cost = rng.integers(0, st.COST_MAX, (6, 7, 5)).astype(np.int16)
    center = rng.integers(0, st.LEVELS, (6, 7)).astype(np.int32)
    params = st.StereoParams(p1=50, p2=600, p2_edge=40)
    got = st.path_costs(cost, center, direction, params)
    np.testing.assert_array_equal(got, brute_path(cost, center, direction, params))
    assert got.max() <= st.COST_MAX + params.p2  # the bound the 16-bit backends rely on


def test_winners_by_brute_force():
    rng = np.random.default_rng(4)
    total = rng.integers(0, 40, (4, 9, 6)).astype(np.int32)  # small values: many ties
    d_min = -2
    m = st.winners(total, d_min)
    h, w, n = total.shape
    for y in range(h):
        for x in range(w):
            s = total[y, x]
            best = int(np.flatnonzero(s == s.min())[0])
            assert m.best[y, x] == best and m.s_best[y, x] == s.min()
            assert m.s_prev[y, x] == s[max(best - 1, 0)]
            assert m.s_next[y, x] == s[min(best + 1, n - 1)]
            far = [s[i] for i in range(n) if abs(i - best) >= 2]
            assert m.s_second[y, x] == (min(far) if far else s.min())
            for view, sign in ((m.view_left, -1), (m.view_right, +1)):
                cand = [(total[y, x + sign * (d_min + i), i], i) for i in range(n)
                        if 0 <= x + sign * (d_min + i) < w]
                assert view[y, x] == (min(cand)[1] if cand else -1)


def planar_views(disparity, shape=(40, 64), seed=0, zero=0.0):
    """Three sharp views of one textured fronto-parallel plane."""
    rng = np.random.default_rng(seed)
    texture = ndimage.gaussian_filter(rng.random(shape), 1.0).astype(np.float32)
    layers = [Layer((disparity, 0.0, 0.0), texture)]
    views, _ = render_sharp_views(layers, shape, zero_disparity_px=zero, supersample=3)
    return views


@pytest.mark.parametrize("disparity,zero", [(5.0, 0.0), (7.3, 0.0), (3.6, 6.0), (11.0, 14.5)])
def test_a_plane_of_known_disparity(disparity, zero):
    """Sub-pixel disparities, negative ones too (a zero-disparity plane behind the plane)."""
    left, center, right = planar_views(disparity, zero=zero)
    truth = disparity - zero
    result = st.stereo_disparity(left, center, right, (-12, 12), PARAMS)
    inner = result.disparity[2:-2, 2:-2]
    assert np.median(np.abs(inner - truth)) < 0.15  # pixel locking: see subpixel_offset
    assert np.mean(np.abs(inner - truth) < 0.5) > 0.95
    assert np.mean(result.confidence[2:-2, 2:-2] > 0) > 0.9


def occlusion_views():
    """A near square (d = 12) in front of a far wall (d = 3): the wall beside the square is
    hidden in one side view on each side."""
    rng = np.random.default_rng(1)
    shape = (48, 80)
    mask = np.zeros(shape, bool)
    mask[14:34, 30:50] = True
    layers = [Layer((3.0, 0.0, 0.0), rng.random(shape).astype(np.float32)),
              Layer((12.0, 0.0, 0.0), rng.random(shape).astype(np.float32), mask)]
    views, disparity = render_sharp_views(layers, shape, supersample=1)
    return views, disparity[1]


def test_the_minimum_of_left_and_right_costs_handles_occlusions():
    (left, center, right), truth = occlusion_views()
    both = st.stereo_disparity(left, center, right, (0, 16), PARAMS)
    # the right view alone (the left one replaced by noise) fails where the right view is
    # occluded: the wall just left of the square, seen at x - d behind the square
    noise = np.random.default_rng(9).random(left.shape).astype(np.float32)
    right_only = st.stereo_disparity(noise, center, right, (0, 16), PARAMS)
    band = np.zeros(truth.shape, bool)
    band[16:32, 22:29] = True  # wall pixels whose right-view match lies on the square
    assert np.mean(np.abs(both.disparity[band] - truth[band]) < 1) > 0.9
    assert np.mean(np.abs(right_only.disparity[band] - truth[band]) < 1) < 0.5
    good = np.abs(both.disparity - truth) < 1
    assert good.mean() > 0.97


def test_lr_check_zeroes_the_confidence_of_a_winner_no_side_view_sees_back():
    total = np.full((1, 6, 3), 100, np.int32)  # labels d = 0, 1, 2
    total[0, 2, 1] = 10  # centre pixel 2 wins d = 1: left-view pixel 3, right-view pixel 1
    total[0, 3, 0] = 5  # but left-view pixel 3 is centre pixel 3 at d = 0, more cheaply,
    total[0, 1, 0] = 5  # and right-view pixel 1 is centre pixel 1 at d = 0
    m = st.winners(total, 0)
    assert m.best[0, 2] == 1 and m.view_left[0, 3] == 0 and m.view_right[0, 1] == 0
    ok = st.lr_consistent(m, 0)
    assert not ok[0, 2] and ok[0, 1] and ok[0, 3]
    result = st.refine(m, st.StereoParams(median=False))
    assert result.confidence[0, 2] == 0 and result.confidence[0, 1] > 0.9


@pytest.mark.parametrize("method", st.SUBPIXEL)
def test_subpixel_offset_recovers_a_symmetric_minimum(method):
    # S(i) = |i − 2.3|·100 (V-shaped) or (i − 2.3)²·100 (parabolic), labels 0 … 5
    i = np.arange(6)
    shape = np.abs(i - 2.3) if method == "equiangular" else (i - 2.3) ** 2
    m = st.winners(np.rint(100 * shape).astype(np.int32)[None, None], 0)
    assert st.subpixel_offset(m, method)[0, 0] == pytest.approx(0.3, abs=0.01)


@pytest.mark.parametrize("kwargs", [dict(gamma_c=0), dict(p1=900, p2=800), dict(paths=6),
                                    dict(p2=13000), dict(subpixel="cubic"),
                                    dict(lr_tolerance=-1)])
def test_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        st.StereoParams(**kwargs)


def test_bad_views():
    a = np.zeros((4, 5))
    with pytest.raises(ValueError, match="one shape"):
        st.stereo_disparity(a, a, np.zeros((4, 6)), (0, 3), PARAMS)
    with pytest.raises(ValueError, match="disparity_range"):
        st.stereo_disparity(a, a, a, (3, 0), PARAMS)


def test_depth_from_disparity_is_fb_over_d():
    d = np.array([10.0, 0.0, -2.0, 40.0])
    z = depth_from_disparity(d, 2000.0, 15.0)
    np.testing.assert_allclose(z[[0, 3]], [3000.0, 750.0])
    assert np.isnan(z[1]) and np.isnan(z[2])
    np.testing.assert_allclose(disparity_from_depth(z[[0, 3]], 2000.0, 15.0), d[[0, 3]])
    with pytest.raises(OpticsError):
        depth_from_disparity(d, 2000.0, 0.0)
