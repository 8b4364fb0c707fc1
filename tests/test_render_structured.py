"""The structured-light renderer (kernels/render_structured.py)."""

import numpy as np
import pytest

from kernels.render_structured import (
    Camera,
    Projector,
    _transfer,
    render_structured_light,
    scene_depth,
    stripe_pattern,
)

RANGE = (395.0, 445.0)
QUIET = Camera(full_well=0.0, read_noise=0.0)


def _render(depth, albedo, camera=QUIET, phases=(0.0, 4.0), **kw):
    return render_structured_light(depth, albedo, Projector(), camera, phases, RANGE,
                                   (400.0, 420.0, 440.0), np.random.default_rng(0), **kw)


def test_a_phase_shift_moves_the_stripes_and_nothing_else():
    depth = np.full((8, 96), 420.0)
    r = _render(depth, np.full(depth.shape, 0.6))
    np.testing.assert_allclose(r.frames[1][:, 4:], r.frames[0][:, :-4], atol=1e-6)
    assert r.orientations == ("vertical", "vertical")


def test_flat_dark_and_pattern_levels():
    """Noise-free: dark = albedo·ambient, flat = albedo·(ambient + level), and the pattern
    averages to the duty over whole periods at any blur."""
    rng = np.random.default_rng(1)
    albedo = 0.2 + 0.7 * rng.random((6, 64))
    depth = np.full(albedo.shape, 430.0)
    cam, proj = QUIET, Projector()
    r = _render(depth, albedo)
    np.testing.assert_allclose(r.dark, albedo * cam.ambient, rtol=1e-6)
    np.testing.assert_allclose(r.flat, albedo * (cam.ambient + proj.level), rtol=1e-6)
    pattern = (r.frames[0] - r.dark) / (r.flat - r.dark)
    np.testing.assert_allclose(pattern.mean(axis=1), proj.duty, atol=1e-5)
    np.testing.assert_allclose(r.blur_px, proj.defocus(cam.focal_length_px).sigma(430.0))


def test_horizontal_stripes_are_the_transpose():
    depth = np.full((48, 48), 410.0)
    r = _render(depth, np.full(depth.shape, 0.5), phases=(4.0, 4.0),
                orientations=("vertical", "horizontal"))
    np.testing.assert_allclose(r.frames[1], r.frames[0].T, atol=1e-6)


def test_the_camera_is_sharp_or_slightly_defocused():
    rng = np.random.default_rng(2)
    albedo = 0.2 + 0.7 * rng.random((40, 64))
    depth = np.full(albedo.shape, 400.0)
    sharp = _render(depth, albedo)
    blurred = _render(depth, albedo, Camera(focus_distance_mm=420.0, full_well=0.0,
                                            read_noise=0.0))
    cam = Camera(focus_distance_mm=420.0)
    assert cam.blur(np.array([420.0]))[0] == pytest.approx(0.0, abs=1e-9)
    assert 0.3 < cam.blur(np.array([395.0]))[0] < 0.7  # "slightly": half a pixel at the end
    assert np.all(Camera().blur(np.array([395.0, 445.0])) == 0)
    # the defocused camera smooths the texture: less energy in the flat frame's detail
    detail = [np.std(np.diff(f, axis=1)) for f in (sharp.flat, blurred.flat)]
    assert detail[1] < 0.9 * detail[0]


def test_calibration_frames_of_a_flat_target():
    depth = np.full((8, 48), 420.0)
    r = _render(depth, np.full(depth.shape, 0.5), calibration_phases_px=(0.0, 8.0))
    assert r.calibration.shape == (6, 8, 48)
    assert r.calibration_depth_mm == (400.0, 400.0, 420.0, 420.0, 440.0, 440.0)
    assert r.calibration_phases_px == (0.0, 8.0) * 3
    # a uniform target: every row the same
    np.testing.assert_allclose(r.calibration - r.calibration[:, :1], 0.0, atol=1e-6)


def test_noise_is_shot_plus_read():
    depth = np.full((200, 200), 420.0)
    albedo = np.full(depth.shape, 0.5)
    cam = Camera(full_well=10000.0, read_noise=0.004)
    noisy = _render(depth, albedo, cam)
    clean = _render(depth, albedo)
    signal = clean.flat
    var = np.var(noisy.flat - signal)
    expected = np.mean(signal) / cam.full_well + cam.read_noise**2
    assert var == pytest.approx(expected, rel=0.05)


def test_pillbox_has_the_gaussians_spread():
    """A uniform disc of radius 2σ has per-axis variance σ²: the same curvature at f = 0."""
    f = np.array([1e-3])
    for sigma in (0.5, 2.0):
        for psf in ("gaussian", "pillbox"):
            t = _transfer(psf, np.array([sigma]), f)[0]
            assert (1 - t) / (2 * (np.pi * sigma * f[0]) ** 2) == pytest.approx(1.0, rel=1e-3)
    p = stripe_pattern(np.full((1, 64), 2.0), 8.0, 16.0, 0.5, "pillbox")
    g = stripe_pattern(np.full((1, 64), 2.0), 8.0, 16.0, 0.5, "gaussian")
    assert 1e-3 < np.abs(p - g).max() < 0.05


def test_scenes_lie_in_the_working_range():
    mm = Camera().mm_per_px(420.0)
    stair = scene_depth("staircase", (48, 100), RANGE, mm)
    assert sorted(np.unique(stair)) == [400.0, 410.0, 420.0, 430.0, 440.0]  # 4 steps of 1 cm
    for scene in ("plane", "tilted", "dome", "waves"):
        d = scene_depth(scene, (48, 100), RANGE, mm)
        assert d.min() >= RANGE[0] and d.max() <= RANGE[1], scene
    assert np.ptp(scene_depth("tilted", (48, 100), RANGE, mm)) == pytest.approx(40.0)
    with pytest.raises(ValueError, match="40 mm"):
        scene_depth("staircase", (48, 100), (400.0, 420.0), mm)
    with pytest.raises(ValueError, match="unknown scene"):
        scene_depth("teapot", (48, 100), RANGE, mm)
