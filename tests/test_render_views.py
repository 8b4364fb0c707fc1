"""The three-view renderer (kernels/render_views.py): geometry of the views, defocus per focus
group, and compositing at depth edges."""

import math

import numpy as np
import pytest
from scipy import ndimage

from kernels.optics import ThinLens, depth_from_disparity, lens_with_f_number
from kernels.render_views import Layer, deep_scene, render_sharp_views, render_views

RNG = np.random.default_rng(0)
SHAPE = (40, 64)
TEXTURE = ndimage.gaussian_filter(RNG.random(SHAPE), 1.0).astype(np.float32)
LENS = lens_with_f_number(ThinLens(12.0, 1.0, 1 / 0.006 / math.sqrt(2)), 2.0)
F_PX, BASELINE = 2000.0, 15.0


@pytest.mark.parametrize("d,zero", [(5.0, 0.0), (9.0, 3.0)])
def test_side_views_are_the_centre_shifted_by_the_disparity(d, zero):
    views, truth = render_sharp_views([Layer((d, 0.0, 0.0), TEXTURE)], SHAPE, zero, 1)
    left, center, right = views
    s = int(d - zero)  # the centre pixel x is seen at x + s on the left, x − s on the right
    np.testing.assert_allclose(left[:, s:], center[:, : SHAPE[1] - s], atol=1e-5)
    np.testing.assert_allclose(right[:, : SHAPE[1] - s], center[:, s:], atol=1e-5)
    assert np.all(truth == d)


def test_a_slanted_plane_keeps_its_disparity_in_every_view():
    layer = Layer((4.0, 0.05, 0.02), TEXTURE)
    _, truth = render_sharp_views([layer], SHAPE, 0.0, 1)
    y, x = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    np.testing.assert_allclose(truth[1], 4.0 + 0.05 * x + 0.02 * y, atol=1e-9)
    # the left view sees centre x at x + d(x): its own disparity there is d(x)
    xc = (x - (4.0 + 0.02 * y)) / (1 + 0.05)
    np.testing.assert_allclose(truth[0], 4.0 + 0.05 * xc + 0.02 * y, atol=1e-9)


def test_only_the_group_focused_on_a_layer_sees_it_sharp():
    d = 30.0
    z = float(depth_from_disparity(d, F_PX, BASELINE))
    out = render_views([Layer((d, 0.0, 0.0), TEXTURE)], SHAPE, LENS, F_PX, BASELINE,
                       [z, 3 * z], np.random.default_rng(1), full_well=0, read_noise=0)
    sharp, blurred = out.views[0, 1], out.views[1, 1]
    np.testing.assert_allclose(sharp, out.sharp[1], atol=1e-4)
    assert np.std(np.diff(blurred, axis=1)) < 0.5 * np.std(np.diff(sharp, axis=1))
    np.testing.assert_allclose(out.depth_mm, z, rtol=1e-6)


def test_a_sharp_foreground_does_not_smear_over_a_blurred_background():
    far, near = 5.0, 30.0
    mask = np.zeros(SHAPE, bool)
    mask[:, 32:] = True
    stripes = np.tile((np.arange(SHAPE[1]) % 2).astype(np.float32), (SHAPE[0], 1))
    layers = [Layer((far, 0.0, 0.0), np.full(SHAPE, 0.5, np.float32)),
              Layer((near, 0.0, 0.0), stripes, mask)]
    z_near = float(depth_from_disparity(near, F_PX, BASELINE))
    out = render_views(layers, SHAPE, LENS, F_PX, BASELINE, [z_near],
                       np.random.default_rng(2), full_well=0, read_noise=0, supersample=1)
    center = out.views[0, 1]
    # the flat grey background next to the foreground edge carries no stripe texture
    assert np.ptp(center[:, 20:31]) < 0.05
    assert np.ptp(center[:, 34:60]) > 0.8  # the foreground stays sharp
    assert np.all(out.disparity[:, 32:] == near) and np.all(out.disparity[:, :32] == far)


def test_deep_scene_covers_every_pixel_and_spans_the_range():
    textures = [TEXTURE] * 5
    layers = deep_scene(SHAPE, textures, F_PX, BASELINE, [600.0, 1200.0, 3000.0], 4000.0,
                        500.0, np.random.default_rng(3))
    _, truth = render_sharp_views(layers, SHAPE, 0.0, 1)
    z = depth_from_disparity(truth[1], F_PX, BASELINE)
    assert z.min() >= 499 and z.max() <= 4000.001
    with pytest.raises(ValueError, match="textures"):
        deep_scene(SHAPE, textures[:3], F_PX, BASELINE, [600.0, 1200.0], 4000.0, 500.0,
                   np.random.default_rng(3))
