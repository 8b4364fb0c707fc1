"""DFEET (thesis 003, §3.2.2) step by step, and the confidence fusion, on maps whose truth and
depth of field are known."""

import numpy as np
import pytest
from scipy import ndimage

from kernels import depth_fusion as df


def textured(shape, seed, blur=0.0):
    rng = np.random.default_rng(seed)
    img = ndimage.gaussian_filter(rng.random(shape), 0.7)
    return ndimage.gaussian_filter(img, blur) if blur else img


def two_group_scene(shape=(60, 90), seed=0):
    """Left half near (500 mm), right half far (2000 mm). Group 0 is focused near: its frame is
    sharp on the left, blurred on the right, and its map is right on the left and scattered
    (±60 % around the truth, as out-of-focus stereo is) on the right; group 1 the other way
    round."""
    h, w = shape
    truth = np.where(np.arange(w)[None] < w // 2, 500.0, 2000.0) * np.ones((h, 1))
    rng = np.random.default_rng(seed)
    left = np.arange(w)[None] < w // 2
    sharp, blurred = textured(shape, seed), textured(shape, seed, 3.0)
    frames = [np.where(left, sharp, blurred)[None], np.where(left, blurred, sharp)[None]]
    wrong = truth[None] * rng.uniform(0.6, 1.6, (2, h, w))
    maps = np.stack([np.where(left, truth, wrong[0]), np.where(left, wrong[1], truth)])
    return truth, maps.astype(np.float32), frames


def test_log_kernel_is_eq38_and_zero_mean():
    k = df.log_kernel(1.5)
    assert abs(k.sum()) < 1e-12
    r = (len(k) - 1) // 2
    q = np.arange(-r, r + 1) ** 2
    q = q[:, None] + q[None]
    raw = (q - 2 * 1.5**2) / 1.5**4 * np.exp(-q / (2 * 1.5**2))
    np.testing.assert_allclose(k, raw - raw.mean())


def test_edges_are_where_the_frame_is_sharp():
    truth, maps, frames = two_group_scene()
    e = df.edge_image(frames[0], 1.0)
    assert e[:, :40].mean() > 3 * e[:, 50:].mean()
    assert np.all(df.edge_image(np.full((1, 20, 20), 0.5), 1.0) < 1e-6)


def test_representative_focal_point_lies_in_the_sharp_half():
    _, _, frames = two_group_scene()
    for g, half in ((0, slice(0, 45)), (1, slice(45, 90))):
        y, x = df.representative_focal_point(df.edge_image(frames[g], 1.0), 9)
        assert x in range(90)[half]


@pytest.mark.parametrize("nearer", df.NEARER)
def test_thresholds_are_midpoints_of_neighbouring_representative_depths(nearer):
    segs = df.segments([900.0, 500.0, 2000.0, np.nan], nearer)
    assert segs[1] == (-np.inf, 700.0) and segs[0] == (700.0, 1450.0)
    assert segs[2] == (1450.0, np.inf) and np.isnan(segs[3][0])


@pytest.mark.parametrize("nearer,winner", [("smaller", 500.0), ("larger", 900.0)])
def test_where_segments_overlap_the_front_wins(nearer, winner):
    depths = np.array([[[500.0]], [[900.0]], [[700.0]]])
    keep = np.array([[[True]], [[True]], [[False]]])
    value, source = df.front_choice(depths, keep, nearer)
    assert value[0, 0] == winner and depths[source[0, 0], 0, 0] == winner
    value, source = df.front_choice(depths, np.zeros_like(keep), nearer)
    assert np.isnan(value[0, 0]) and source[0, 0] == -1


def test_voids_take_the_median_of_their_neighbours_fig_3_15():
    g1, g2, g3, g4 = 10.0, 20.0, 21.0, 22.0
    # (a) a void among object points takes the object's level
    a = np.array([[g1, g1, g1], [g1, np.nan, np.nan], [g1, np.nan, np.nan]])
    filled, where = df.fill_voids(a, 3)
    assert filled[1, 1] == g1 and where[1, 1] and not where[0, 0]
    # (b) on a background ramp the median takes a neighbouring level, off by a step
    b = np.array([[g2, g2, g2], [g3, np.nan, np.nan], [g4, np.nan, np.nan]])
    assert df.fill_voids(b, 3)[0][1, 1] in (g2, g3)
    # (c) a thin region is overgrown by its surroundings: the thesis's error reconstruction
    c = np.array([[g1, g1, g1], [g1, np.nan, np.nan], [g1, g1, g1]])
    assert df.fill_voids(c, 3)[0][1, 1] == g1
    # large voids fill from the rim inwards; an all-void map stays void
    big = np.full((21, 21), np.nan)
    big[0] = 5.0
    assert np.all(df.fill_voids(big, 3)[0] == 5.0)
    assert np.all(np.isnan(df.fill_voids(np.full((4, 4), np.nan), 3)[0]))


def test_deviation_correction_undoes_a_shift():
    truth, maps, frames = two_group_scene()
    moved = df.shift_map(maps[1], (0.0, -4.0), nearest=True)  # seen from elsewhere
    back, _ = df.correct_deviation(np.stack([maps[0], moved]), frames, [(0, 0), (0, 4)])
    np.testing.assert_array_equal(back[1][:, 4:-4], maps[1][:, 4:-4])
    assert np.all(np.isnan(back[1][:, :4]))


def test_dfeet_keeps_each_map_inside_its_depth_of_field():
    truth, maps, frames = two_group_scene()
    fused = df.dfeet(maps, frames, df.DfeetParams(log_sigma=1.0, focal_window=9))
    err = np.abs(fused.depth - truth)
    single = [np.sqrt(np.mean((m - truth) ** 2)) for m in maps]
    assert np.sqrt(np.mean(err**2)) < 0.9 * min(single)
    assert np.mean(err[:, 5:40] < 1) > 0.6 and np.mean(err[:, 50:85] < 1) > 0.6
    assert fused.confidence.min() >= 0 and fused.confidence.max() <= 1


def test_confidence_fusion_follows_focus_and_confidence():
    truth, maps, frames = two_group_scene()
    conf = np.full(maps.shape, 0.8, np.float32)
    params = df.ConfidenceFusionParams(median=0)
    fused = df.fuse_by_confidence(maps, conf, frames, params)
    left = np.arange(90) < 45
    assert np.mean(fused.source[:, 5:40] == 0) > 0.95
    assert np.mean(fused.source[:, 50:85] == 1) > 0.95
    err = np.abs(fused.depth - truth)
    assert np.mean(err[:, np.r_[5:40, 50:85]] < 1) > 0.95
    # a map with zero confidence never wins, whatever the focus says
    conf0 = conf.copy()
    conf0[0][:, left] = 0
    assert np.all(df.fuse_by_confidence(maps, conf0, frames, params).source[:, left] != 0)


def test_agreeing_maps_are_averaged_by_weight_in_inverse_depth():
    truth = np.full((8, 8), 1000.0)
    maps = np.stack([truth + 10, truth - 10, truth + 500]).astype(np.float32)
    conf = np.stack([np.full((8, 8), c, np.float32) for c in (0.9, 0.3, 0.5)])
    same = [textured((8, 8), 3)[None]] * 3  # no focus cue: evidence 1 for all
    fused = df.fuse_by_confidence(maps, conf, same, df.ConfidenceFusionParams(
        pick="weight", agreement=0.05, median=0))
    expected = 1.2 / (0.9 / 1010 + 0.3 / 990)  # the weighted mean of 1/Z
    assert abs(expected - 1005) > 0.01  # not the mean of Z
    np.testing.assert_allclose(fused.depth, expected, rtol=1e-5)
    assert np.allclose(fused.confidence, 0.9 * 1.2 / 1.7, rtol=1e-5)


def test_the_farthest_plausible_group_proposes():
    """Stereo's gross errors at depth edges are nearer than the truth (a foreground carried
    onto the background): of the plausible groups the farthest proposes, however confident a
    nearer one is; a group under ``candidate_share`` of the largest weight is not plausible."""
    near, far = np.full((8, 8), 700.0), np.full((8, 8), 4000.0)
    maps = np.stack([near, far]).astype(np.float32)
    same = [textured((8, 8), 3)[None]] * 2
    params = df.ConfidenceFusionParams(median=0)
    for c_far, expected in ((0.3, 4000.0), (0.02, 4000.0), (0.005, 700.0)):
        conf = np.stack([np.full((8, 8), 0.9), np.full((8, 8), c_far)]).astype(np.float32)
        fused = df.fuse_by_confidence(maps, conf, same, params)
        np.testing.assert_allclose(fused.depth, expected, rtol=1e-6)
        assert np.all(fused.source == (1 if expected == 4000.0 else 0))
    # the largest weight instead: the confident near group wins
    conf = np.stack([np.full((8, 8), 0.9), np.full((8, 8), 0.3)]).astype(np.float32)
    fused = df.fuse_by_confidence(maps, conf, same, df.ConfidenceFusionParams(
        pick="weight", median=0))
    np.testing.assert_allclose(fused.depth, 700.0, rtol=1e-6)


@pytest.mark.parametrize("nearer", df.NEARER)
def test_dof_membership_is_the_coc_limit_over_the_coc(nearer):
    """DOF (500, 1000) mm: in inverse depth its middle is 1.5e-3, its half-width 0.5e-3; 400 mm
    is 1e-3 from the middle (CoC twice the limit), 4000 mm 1.25e-3 (2.5 times)."""
    z = np.array([[[600.0, 999.0, 400.0, 4000.0, np.nan]]])
    dof = [(500.0, 1000.0)]
    if nearer == "larger":  # the same in disparity, f·B = 30000 px·mm
        z, dof = 30000.0 / z, [(60.0, 30.0)]
    m = df.dof_membership(z, dof, 2.0, nearer)
    np.testing.assert_allclose(m[0, 0], [1, 1, 0.5**2, 0.4**2, 0], rtol=1e-6)
    np.testing.assert_allclose(df.dof_membership(z, dof, 1.0, nearer)[0, 0],
                               [1, 1, 0.5, 0.4, 0], rtol=1e-6)


def test_a_group_outside_its_depth_of_field_is_discounted():
    maps = np.stack([np.full((8, 8), 4000.0), np.full((8, 8), 2000.0)]).astype(np.float32)
    conf = np.stack([np.full((8, 8), 0.9), np.full((8, 8), 0.5)]).astype(np.float32)
    same = [textured((8, 8), 3)[None]] * 2
    params = df.ConfidenceFusionParams(pick="weight", median=0)
    dof = [(500.0, 1000.0), (1000.0, 5000.0)]  # 4000 mm is far outside group 0's
    np.testing.assert_allclose(df.fuse_by_confidence(maps, conf, same, params).depth, 4000.0,
                               rtol=1e-6)
    fused = df.fuse_by_confidence(maps, conf, same, params, dof=dof)
    np.testing.assert_allclose(fused.depth, 2000.0, rtol=1e-6)  # 0.9·0.4² = 0.144 < 0.5


def test_nan_maps_are_voids_and_get_filled():
    truth, maps, frames = two_group_scene()
    maps[:, 20:30, 10:20] = np.nan
    fused = df.fuse_by_confidence(maps, np.ones(maps.shape, np.float32), frames,
                                  df.ConfidenceFusionParams())
    assert np.all(np.isfinite(fused.depth)) and fused.filled[25, 15]
    assert fused.confidence[25, 15] <= 0.5 and fused.source[25, 15] == -1


@pytest.mark.parametrize("call", [
    lambda m, f: df.dfeet(m[:1], f, df.DfeetParams()),
    lambda m, f: df.dfeet(m, [f[0], f[1][:, :5]], df.DfeetParams()),
    lambda m, f: df.fuse_by_confidence(m, np.ones((2, 3, 3)), f, df.ConfidenceFusionParams()),
    lambda m, f: df.DfeetParams(void_window=4),
    lambda m, f: df.ConfidenceFusionParams(focus_measure="brenner"),
    lambda m, f: df.ConfidenceFusionParams(pick="nearest"),
    lambda m, f: df.ConfidenceFusionParams(candidate_share=1.5),
    lambda m, f: df.fuse_by_confidence(m, np.ones(m.shape), f, df.ConfidenceFusionParams(),
                                       dof=[(500.0, 1000.0)]),
    lambda m, f: df.DfeetParams(nearer="left"),
])
def test_bad_input(call):
    _, maps, frames = two_group_scene()
    with pytest.raises(ValueError):
        call(maps, frames)
