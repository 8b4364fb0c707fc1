"""Depth-of-field planning (thesis 003, Eq. 22-25 and 33) against an independent evaluation:
the blur circle of every sampled depth, computed from Eq. 15 (``ThinLens.sigma``), never from
the DOF formulas under test."""

import math

import numpy as np
import pytest

from kernels.geometric.reference import default_k
from kernels.optics import (
    OpticsError,
    ThinLens,
    circle_of_confusion_mm,
    depth_of_field,
    hyperfocal_distance,
    lens_with_f_number,
    plan_dfd_sweeps,
    plan_focus_settings,
    signed_sqrt,
)

# a 16 mm lens at f/2.8 on 5.9 µm pixels, and the demo's macro lens
CAMERA = lens_with_f_number(ThinLens(16.0, 1.0, 1 / 0.0059 / math.sqrt(2)), 2.8)
MACRO = ThinLens(25.0, 3.5, 147.3)


def blur_diameter_mm(lens: ThinLens, depth, v):
    """The blur-circle diameter on the sensor from Eq. 15: ``σ = ρ·r``, diameter ``2r``."""
    return 2.0 * np.abs(lens.sigma(depth, v)) / lens.rho_px_per_mm


CASES = [  # (lens, near, far, coc in mm)
    (CAMERA, 300.0, 3000.0, 3 * 0.0059),
    (CAMERA, 500.0, math.inf, 2 * 0.0059),
    (MACRO, 39.81, 40.19, 2 * 0.0048),
]


@pytest.mark.parametrize("lens,near,far,coc", CASES)
def test_each_dof_is_where_the_blur_circle_fits_the_coc(lens, near, far, coc):
    plan = plan_focus_settings(lens, near, far, coc)
    for s in plan.settings:
        hi = s.far_mm if math.isfinite(s.far_mm) else 1e9
        inside = np.geomspace(s.near_mm, hi, 2001)
        assert blur_diameter_mm(lens, inside, s.image_distance_mm).max() <= coc * (1 + 1e-9)
        outside = [s.near_mm * (1 - 1e-6)] + ([hi * (1 + 1e-6)] if math.isfinite(s.far_mm) else [])
        assert np.all(blur_diameter_mm(lens, np.array(outside), s.image_distance_mm) > coc)


@pytest.mark.parametrize("lens,near,far,coc", CASES)
def test_the_plan_covers_the_range_and_is_the_fewest(lens, near, far, coc):
    plan = plan_focus_settings(lens, near, far, coc)
    v = np.array([s.image_distance_mm for s in plan.settings])
    depths = np.geomspace(near, far if math.isfinite(far) else 1e9, 20001)
    blur = np.stack([blur_diameter_mm(lens, depths, vk) for vk in v])
    assert np.all(blur.min(axis=0) <= coc * (1 + 1e-9))  # every depth sharp in some setting
    # near to far, each DOF's near limit on the previous one's far limit (the thesis's rule)
    assert all(a.far_mm == pytest.approx(b.near_mm, rel=1e-12)
               for a, b in zip(plan.settings, plan.settings[1:], strict=False))
    assert plan.covers_mm[0] == near and plan.covers_mm[1] >= far
    # fewest: every DOF spans log((1+k)/(1-k)) in log(1/F - 1/u) (k = c/A), so a chain needs
    k = coc / (2 * lens.lens_radius_mm)
    inv_f = 1 / lens.focal_length_mm
    span = abs(math.log((inv_f - 1 / near) / (inv_f - (0 if math.isinf(far) else 1 / far))))
    assert len(plan.settings) == math.ceil(span / math.log((1 + k) / (1 - k)))
    if len(plan.settings) > 1:  # and dropping any one setting leaves a gap
        for drop in range(len(v)):
            rest = np.delete(blur, drop, axis=0)
            assert np.any(rest.min(axis=0) > coc)


def test_thesis_eq23_25_and_33_agree_to_first_order():
    """Eq. 23-24 in the thesis's convention (object distance ``s < 0``), Eq. 33 its half width."""
    f, a = CAMERA.focal_length_mm, 2 * CAMERA.lens_radius_mm
    for c in (0.0059, 0.03):
        for big_s in (400.0, 1500.0):
            s = -big_s
            near23 = -f * s * (a + c) / (f * a - s * c)
            far24 = -f * s * (a - c) / (f * a + s * c)
            r33 = (-f * s * c - s * s * c) / (f * a - s * c)
            dof = depth_of_field(CAMERA, big_s, c)
            # The thesis measures the blur against the sensor distance, i.e. uses
            # k' = c/(A + c) for k = c/A: δk ≈ k², and δu/u = u·δk·|1/F − 1/S| < (u/F)·k².
            k = c / a
            for ours, theirs in ((dof.near_mm, near23), (dof.far_mm, far24)):
                tol = 1.05 * k * k * ours / f
                assert theirs == pytest.approx(ours, rel=tol)
                assert theirs != pytest.approx(ours, rel=0.01 * tol)  # not the same formula
            assert abs(s - (-near23)) == pytest.approx(abs(r33), rel=1e-12)  # r = s − s_near
        # Eq. 25: |s_hyp| = F·A/c, ours F·(1 + A/c): they differ by F, a fraction c/A
        assert hyperfocal_distance(CAMERA, c) - f * a / c == pytest.approx(f, rel=1e-9)


def test_hyperfocal_focus_reaches_infinity():
    c = 2 * 0.0059
    hyp = hyperfocal_distance(CAMERA, c)
    assert math.isinf(depth_of_field(CAMERA, hyp * (1 + 1e-9), c).far_mm)
    assert math.isfinite(depth_of_field(CAMERA, hyp * 0.999, c).far_mm)
    assert depth_of_field(CAMERA, hyp * (1 + 1e-9), c).near_mm == pytest.approx(hyp / 2, rel=1e-3)


def test_overlap_shares_a_fraction_of_each_dof():
    plan = plan_focus_settings(CAMERA, 300.0, 3000.0, 0.0177, overlap=0.25)
    plain = plan_focus_settings(CAMERA, 300.0, 3000.0, 0.0177)
    assert len(plan.settings) > len(plain.settings)
    for a, b in zip(plan.settings, plan.settings[1:], strict=False):
        assert a.far_mm - b.near_mm == pytest.approx(0.25 * (a.far_mm - a.near_mm), rel=1e-9)


def test_plan_json_form():
    d = plan_focus_settings(CAMERA, 500.0, math.inf, 0.0118).as_dict()
    assert set(d["settings"][0]) == {"focus_distance_mm", "image_distance_mm", "dof_mm"}
    assert d["covers_mm"][1] is None and d["settings"][-1]["dof_mm"][1] is None
    focus = [s["focus_distance_mm"] or math.inf for s in d["settings"]]
    assert focus == sorted(focus)


@pytest.mark.parametrize("kwargs,field", [
    (dict(near_mm=500.0, far_mm=500.0, coc_mm=0.01), "far_mm"),
    (dict(near_mm=600.0, far_mm=500.0, coc_mm=0.01), "far_mm"),
    (dict(near_mm=10.0, far_mm=500.0, coc_mm=0.01), "near_mm"),
    (dict(near_mm=300.0, far_mm=500.0, coc_mm=9.0), "coc"),
    (dict(near_mm=300.0, far_mm=500.0, coc_mm=0.01, overlap=1.0), "overlap"),
])
def test_bad_plans_name_the_field(kwargs, field):
    with pytest.raises(OpticsError) as e:
        plan_focus_settings(CAMERA, **kwargs)
    assert e.value.field == field


def test_coc_units():
    assert circle_of_confusion_mm(2.0, None, 0.0059) == pytest.approx(0.0118)
    assert circle_of_confusion_mm(None, 11.8, None) == pytest.approx(0.0118)
    with pytest.raises(OpticsError):
        circle_of_confusion_mm(2.0, None, None)
    with pytest.raises(OpticsError):
        circle_of_confusion_mm(2.0, 3.0, 0.0059)


@pytest.mark.parametrize("depth_range", [(39.81, 40.19), (39.0, 41.0), (39.95, 40.05)])
def test_dfd_sweep_plan_against_sampled_blur(depth_range):
    max_blur, step_blur, min_diff = 8.0, 0.7, 4.0
    plans = plan_dfd_sweeps(MACRO, depth_range, max_blur, step_blur, min_diff)
    # sub-ranges tile the range, each within the blur budget
    assert plans[0].depth_range_mm[0] == depth_range[0]
    assert plans[-1].depth_range_mm[1] == depth_range[1]
    for a, b in zip(plans, plans[1:], strict=False):
        assert a.depth_range_mm[1] == b.depth_range_mm[0]
    for p in plans:
        lo, hi = p.depth_range_mm
        v = np.array(p.image_distance_mm)
        depths = np.linspace(lo, hi, 4001)
        sigma = np.stack([MACRO.sigma(depths, vk) for vk in v])  # (N, depths), Eq. 15
        assert np.abs(sigma).max() <= max_blur + 1e-9
        focus = MACRO.in_focus_depth(v)
        assert focus[0] == pytest.approx(lo) and focus[-1] == pytest.approx(hi)
        neighbour = max(abs(float(MACRO.sigma(focus[i], v[i + 1]))) for i in range(len(v) - 1))
        assert neighbour <= step_blur
        if len(v) > 2:  # one frame fewer would step too far
            v_fewer = 1 / np.linspace(MACRO.vergence(lo), MACRO.vergence(hi), len(v) - 1)
            f_fewer = MACRO.in_focus_depth(v_fewer)
            assert max(abs(float(MACRO.sigma(f_fewer[i], v_fewer[i + 1])))
                       for i in range(len(v) - 2)) > step_blur

        def span(k, sigma=sigma):  # the smallest Δσ span over the range of pairs (i, i + k)
            return min(np.ptp(signed_sqrt(sigma[i] ** 2 - sigma[i + k] ** 2))
                       for i in range(len(sigma) - k))

        assert p.blur_difference_px == pytest.approx(span(p.k), rel=1e-3)
        assert p.k >= default_k(len(v))
        assert p.enough_blur_difference == (span(p.k) >= min_diff)
        if p.k > default_k(len(v)):
            assert span(p.k - 1) < min_diff


def test_a_shallow_range_is_reported_short_of_blur_difference():
    (plan,) = plan_dfd_sweeps(MACRO, (39.995, 40.005))
    assert not plan.enough_blur_difference and plan.k == plan.frames - 1


def test_a_chain_past_f_over_k_ends_focused_at_infinity():
    """Near limits beyond ``F/k`` need no finite focus: ``v = F`` images ``[F/k, ∞)``."""
    c, f = 0.0118, CAMERA.focal_length_mm
    k = c / (2 * CAMERA.lens_radius_mm)
    # a first setting whose far limit is finite but beyond F/k: (1 + k)F < v < (1 + k)F/(1 − k)
    v1 = (1 + k) * f * (1 + k / 2)
    near = 1 / (1 / f - (1 - k) / v1)
    plan = plan_focus_settings(CAMERA, near, math.inf, c)
    assert len(plan.settings) == 2
    first, last = plan.settings
    assert f / k <= first.far_mm < math.inf
    assert math.isinf(last.far_mm) and math.isinf(last.focus_distance_mm)
    assert last.image_distance_mm == f and last.near_mm == pytest.approx(f / k)
    assert last.as_dict()["focus_distance_mm"] is None
    depths = np.geomspace(near, 1e9, 5001)
    blur = np.stack([blur_diameter_mm(CAMERA, depths, s.image_distance_mm)
                     for s in plan.settings])
    assert np.all(blur.min(axis=0) <= c * (1 + 1e-9))
