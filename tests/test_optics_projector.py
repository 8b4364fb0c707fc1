"""The projector's defocus and the blur → depth calibration curves (kernels/optics.py, seed 002)."""

import numpy as np
import pytest

from kernels.optics import (
    OpticsError,
    ProjectorDefocus,
    SplineBlurCurve,
    ThinLensBlurCurve,
    calibrate_blur_depth,
    fit_projector_defocus,
)

PROJECTOR = ProjectorDefocus(focus_distance_mm=380.0, blur_coefficient=7040.0, blur_floor=0.1)


def test_sigma_is_the_disc_seen_along_the_projector_axis():
    """σ = κ·A·f_px·|1/D_p − 1/D|: the disc A·|D − D_p|/D_p on the object, seen at D."""
    p = ProjectorDefocus.from_aperture(380.0, aperture_radius_mm=4.4, focal_length_px=3200.0)
    d = 420.0
    disc_mm = 4.4 * abs(d - 380.0) / 380.0
    assert p.sigma(d) == pytest.approx(0.5 * disc_mm * 3200.0 / d, rel=1e-12)
    assert p.sigma(380.0) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("side, depths", [("far", [390.0, 420.0, 455.0]),
                                          ("near", [300.0, 340.0, 372.0])])
def test_depth_from_sigma_inverts_sigma_on_each_side(side, depths):
    assert PROJECTOR.side((min(depths), max(depths))) == side
    back = PROJECTOR.depth_from_sigma(PROJECTOR.sigma(depths), side)
    np.testing.assert_allclose(back, depths, rtol=1e-12)
    # the other side gives the mirror depth with the same blur, not these
    other = PROJECTOR.depth_from_sigma(PROJECTOR.sigma(depths), "near" if side == "far" else "far")
    assert np.all(np.abs(other - np.asarray(depths)) > 1.0)


def test_a_range_across_the_focus_is_refused():
    with pytest.raises(OpticsError, match="holds the projector's focus"):
        PROJECTOR.side((360.0, 400.0))


@pytest.mark.parametrize("depths", [np.linspace(390, 450, 7), np.linspace(300, 370, 5),
                                    np.array([330.0, 360.0, 400.0, 440.0])])
def test_thin_lens_fit_recovers_the_projector(depths):
    """From exact blurs, on either side of the focus or across it."""
    fit = fit_projector_defocus(depths, PROJECTOR.sigma(depths))
    assert fit.focus_distance_mm == pytest.approx(380.0, rel=1e-5)
    assert fit.blur_coefficient == pytest.approx(7040.0, rel=1e-5)
    np.testing.assert_allclose(fit.sigma(depths), PROJECTOR.sigma(depths), atol=1e-6)


def test_calibration_merges_repeated_depths_and_needs_three():
    d = [400.0, 400.0, 420.0, 420.0]
    with pytest.raises(OpticsError, match="3 or more distinct depths"):
        calibrate_blur_depth(d, PROJECTOR.sigma(d), (400.0, 420.0))
    with pytest.raises(OpticsError, match="3 or more distinct depths"):
        calibrate_blur_depth([400.0] * 5, [1.0] * 5, (395.0, 405.0), "thin-lens")


@pytest.mark.parametrize("model", ["spline", "thin-lens"])
def test_curves_turn_blur_back_into_depth(model):
    cal = np.linspace(390.0, 450.0, 7)
    curve = calibrate_blur_depth(cal, PROJECTOR.sigma(cal), (395.0, 445.0), model)
    assert isinstance(curve, SplineBlurCurve if model == "spline" else ThinLensBlurCurve)
    depth = np.linspace(395.0, 445.0, 41)
    tol = 1e-6 if model == "thin-lens" else 0.05  # the spline interpolates 1/D between samples
    np.testing.assert_allclose(curve.depth_from_sigma(PROJECTOR.sigma(depth)), depth, atol=tol)
    np.testing.assert_allclose(curve.sigma(depth), PROJECTOR.sigma(depth), atol=1e-3)


def test_spline_extends_straight_beyond_its_samples():
    cal = np.array([400.0, 420.0, 440.0])
    curve = calibrate_blur_depth(cal, PROJECTOR.sigma(cal), (400.0, 440.0))
    # the thin lens is straight in 1/D far from focus: the extension follows it closely
    assert curve.depth_from_sigma(PROJECTOR.sigma(450.0)) == pytest.approx(450.0, abs=0.3)


def test_a_calibration_not_monotone_over_the_range_is_refused():
    cal = np.array([340.0, 360.0, 380.0, 400.0, 420.0])  # the focus at 380 inside
    with pytest.raises(OpticsError, match="not monotone"):
        calibrate_blur_depth(cal, PROJECTOR.sigma(cal), (350.0, 410.0), "spline")
    with pytest.raises(OpticsError, match="holds the projector's focus"):
        calibrate_blur_depth(cal, PROJECTOR.sigma(cal), (350.0, 410.0), "thin-lens")
    # the same calibration serves a range on one side of the focus
    curve = calibrate_blur_depth(cal, PROJECTOR.sigma(cal), (385.0, 415.0), "spline")
    assert curve.depth_from_sigma(PROJECTOR.sigma(400.0)) == pytest.approx(400.0, abs=0.05)
