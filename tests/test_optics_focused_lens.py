"""The single-image thin lens (seed 001, Eq. 2-4; CONTRACT §4) against direct formulas."""

import math

import numpy as np
import pytest

from kernels.optics import GAUSSIAN_SIGMA_PER_RADIUS, FocusedLens, OpticsError, ThinLens

F, N, PIXEL, D_F = 50.0, 2.8, 0.0059, 1500.0


def lens() -> FocusedLens:
    return FocusedLens.from_optics(F, D_F, f_number=N, pixel_size_mm=PIXEL)


def test_blur_circle_diameter_is_the_seeds_eq2():
    d = np.array([600.0, 1200.0, 1500.0, 2500.0, 9000.0])
    diameter = 2 * lens().sigma(d) / (GAUSSIAN_SIGMA_PER_RADIUS / PIXEL)
    eq2 = np.abs(d - D_F) / d * F**2 / (N * (D_F - F))
    np.testing.assert_allclose(diameter, eq2, rtol=1e-12)


def test_sigma_equals_the_sweep_lens_at_the_focused_image_distance():
    fl = lens()
    d = np.linspace(300.0, 5000.0, 17)
    np.testing.assert_allclose(fl.sigma(d), np.abs(fl.lens.sigma(d, fl.image_distance_mm)),
                               rtol=1e-10, atol=1e-12)
    assert fl.sigma(D_F) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("side, depths", [("far", [1500.0, 1800.0, 4000.0, 1e5]),
                                          ("near", [1500.0, 900.0, 300.0, 60.0])])
def test_depth_from_sigma_inverts_sigma_on_its_side(side, depths):
    fl = lens()
    d = np.array(depths)
    np.testing.assert_allclose(fl.depth_from_sigma(fl.sigma(d), side), d, rtol=1e-9)


def test_no_depth_beyond_infinity_or_inside_the_focal_length():
    fl = lens()
    far = fl.depth_from_sigma([fl.sigma_at_infinity * 1.01, -1.0, np.nan], "far")
    assert np.isnan(far).all()
    # near side: σ large enough that 1/D exceeds 1/F
    huge = fl.blur_coefficient * (1 / F - 1 / D_F) * 1.01
    assert np.isnan(fl.depth_from_sigma([huge], "near")).all()
    assert np.isfinite(fl.depth_from_sigma([fl.sigma_at_infinity * 0.99], "far")).all()


def test_pixel_size_gives_the_projects_rho_convention():
    # CONTRACT §1: ρ = 147.3 px/mm at 0.0048 mm pixels
    fl = FocusedLens.from_optics(25.0, 400.0, lens_radius_mm=3.5, pixel_size_mm=0.0048)
    assert fl.lens.rho_px_per_mm == pytest.approx(147.3, rel=1e-3)
    assert fl.lens.lens_radius_mm == 3.5
    assert lens().lens.lens_radius_mm == pytest.approx(F / (2 * N))


@pytest.mark.parametrize("kwargs, field", [
    (dict(f_number=2.8, lens_radius_mm=5.0, pixel_size_mm=PIXEL), "optics.lens_radius_mm"),
    (dict(f_number=2.8, pixel_size_mm=PIXEL, rho_px_per_mm=300.0), "optics.rho_px_per_mm"),
    (dict(f_number=2.8, pixel_size_mm=PIXEL, image_distance_mm=60.0), "optics.image_distance_mm"),
    (dict(f_number=2.8, pixel_size_mm=PIXEL, magnification=0.5), "optics.magnification"),
    (dict(pixel_size_mm=PIXEL), "optics.f_number"),
    (dict(f_number=2.8), "optics.pixel_size_mm"),
    (dict(f_number=-1.0, pixel_size_mm=PIXEL), "optics.f_number"),
])
def test_contradictory_or_missing_optics_name_the_field(kwargs, field):
    with pytest.raises(OpticsError) as e:
        FocusedLens.from_optics(F, D_F, **kwargs)
    assert e.value.field == field


def test_consistent_duplicates_are_accepted():
    v = 1 / (1 / F - 1 / D_F)
    fl = FocusedLens.from_optics(F, D_F, f_number=N, lens_radius_mm=F / (2 * N),
                                 pixel_size_mm=PIXEL,
                                 rho_px_per_mm=1 / (math.sqrt(2) * PIXEL),
                                 image_distance_mm=v, magnification=v / D_F)
    assert fl.image_distance_mm == pytest.approx(v)


def test_focus_inside_the_focal_length_and_bad_side_are_errors():
    with pytest.raises(OpticsError, match="focus_distance_mm"):
        FocusedLens(ThinLens(50.0, 9.0, 120.0), 40.0)
    with pytest.raises(OpticsError) as e:
        lens().depth_from_sigma([1.0], "behind")
    assert e.value.field == "focus_side"
