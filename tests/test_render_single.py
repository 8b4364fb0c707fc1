"""Rendered single photographs of layered scenes, and the blur-map metrics."""

from __future__ import annotations

import numpy as np
import pytest

from kernels.defocus_map.metrics import blur_errors
from kernels.optics import FocusedLens
from kernels.render import gaussian_blur
from kernels.render_single import (
    SHAPES,
    Layer,
    LayeredScene,
    layered_scene,
    plane_sigmas,
    render_layers,
    render_single,
    shape_coverage,
)

LENS = FocusedLens.from_optics(50.0, 1500.0, f_number=2.0, pixel_size_mm=0.0059)
SHAPE = (60, 80)


def textures(n: int = 3, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [gaussian_blur(rng.random(SHAPE).astype(np.float32), 1.0) for _ in range(n)]


@pytest.mark.parametrize("side", ["far", "near"])
def test_truth_is_the_lens_blur_of_the_truth_depth(side):
    r = render_single(LayeredScene(shape=SHAPE, planes=4, focus_side=side, seed=2,
                                   slanted_backdrop=True), textures(), LENS)
    np.testing.assert_allclose(r.blur, LENS.sigma(r.depth), rtol=1e-5, atol=1e-6)
    assert r.blur.min() == pytest.approx(0.0, abs=1e-6)
    assert 0 <= r.image.min() and r.image.max() <= 1
    # on the far side depth grows with blur, on the near side it falls
    order = np.corrcoef(r.blur.ravel(), r.depth.ravel())[0, 1]
    assert order > 0 if side == "far" else order < 0


def test_nearer_planes_occlude_farther_ones():
    layers = layered_scene(LayeredScene(shape=SHAPE, planes=4, seed=5), textures(), LENS)
    r = render_layers(layers, LENS, np.random.default_rng(0))
    depth = np.array([float(np.mean(la.depth_mm)) for la in layers])
    nearest = np.full(SHAPE, np.inf)
    for la, d in zip(layers, depth, strict=True):
        nearest = np.where(la.coverage >= 0.5, np.minimum(nearest, d), nearest)
    np.testing.assert_allclose(r.depth, nearest, rtol=1e-6)
    assert len(np.unique(r.layer)) >= 3  # the shapes do show


def test_a_plane_alone_is_its_blurred_texture():
    tex = textures(1)[0]
    depth = 2500.0
    layer = Layer(tex, np.ones(SHAPE, np.float32), depth)
    r = render_layers([layer], LENS, np.random.default_rng(0))
    np.testing.assert_allclose(r.image, np.clip(gaussian_blur(tex, float(LENS.sigma(depth))),
                                                0, 1), atol=1e-5)


def test_blurry_texture_is_only_on_the_in_focus_plane():
    scene = LayeredScene(shape=SHAPE, planes=3, seed=1, blurry_texture_px=2.0)
    layers = layered_scene(scene, textures(), LENS)
    sigmas = LENS.sigma(np.array([np.mean(la.depth_mm) for la in layers]))
    blurred = [la.texture_blur_px for la in layers]
    assert blurred[int(np.argmin(sigmas))] == 2.0
    assert sorted(blurred) == [0.0, 0.0, 2.0]


def test_plane_sigmas_span_the_range_with_one_in_focus():
    s = plane_sigmas(LayeredScene(planes=5, sigma_max_px=3.0), np.random.default_rng(0))
    assert s.min() == 0.0 and s.max() == 3.0 and len(np.unique(s)) == 5
    assert s[0] == 3.0  # far: the backdrop is the blurriest


@pytest.mark.parametrize("kind", SHAPES)
def test_shapes_are_anti_aliased_coverage(kind):
    c = shape_coverage(SHAPE, kind, np.random.default_rng(3))
    assert 0.03 < c.mean() < 0.4
    partial = (c > 0.01) & (c < 0.99)
    assert partial.any() and partial.mean() < 0.2


def test_noise_and_seed_are_reproducible():
    scene = LayeredScene(shape=SHAPE, seed=7, read_noise=0.01)
    a, b = render_single(scene, textures(), LENS), render_single(scene, textures(), LENS)
    np.testing.assert_array_equal(a.image, b.image)
    quiet = render_single(LayeredScene(shape=SHAPE, seed=7, full_well=0, read_noise=0),
                          textures(), LENS)
    assert 0.005 < float(np.std(a.image - quiet.image)) < 0.03


@pytest.mark.parametrize("kwargs", [dict(planes=0), dict(focus_side="behind"),
                                    dict(sigma_max_px=-1.0)])
def test_bad_scenes_are_value_errors(kwargs):
    with pytest.raises(ValueError):
        LayeredScene(**kwargs)


def test_a_blur_beyond_the_lens_is_an_error():
    with pytest.raises(ValueError, match="beyond"):
        layered_scene(LayeredScene(shape=SHAPE, sigma_max_px=LENS.sigma_at_infinity + 1),
                      textures(), LENS)


def test_blur_errors():
    truth = np.array([[0.0, 1.0], [2.0, 4.0]])
    est = np.array([[1.0, 1.0], [2.0, 2.0]])
    edges = np.array([[1.0, np.nan], [np.nan, 3.0]])
    m = blur_errors(est, truth, edges)
    assert m["rms"] == pytest.approx(np.sqrt(5 / 4))
    assert m["mae"] == pytest.approx(0.75)
    assert m["rms_of_range"] == pytest.approx(np.sqrt(5 / 4) / 4)
    assert m["edges_n"] == 2 and m["edges_mae"] == pytest.approx(1.0)
    assert m["dense_at_edges_mae"] == pytest.approx(1.5)
    # RTF normalisation: clipped at σ_max = 4, divided by it
    assert m["normalized_mae"] == pytest.approx(0.75 / 4)
    assert m["normalized_mse"] == pytest.approx(5 / 4 / 16)
    clipped = blur_errors(np.array([[9.0]]), np.array([[1.0]]), sigma_max=2.0)
    assert clipped["normalized_mae"] == pytest.approx(0.5)
    with pytest.raises(ValueError):
        blur_errors(est, truth[:1])
