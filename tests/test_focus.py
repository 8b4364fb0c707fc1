"""Depth from focus: focus measures against their definitions, the sub-frame peak, confidence,
and ``--method dff`` through the pipeline (default for uncalibrated stacks, tiled = whole)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr
from scipy import ndimage

from kernels import focus as fo
from pipeline.config import load_pipeline_config
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.stages.depth import run_depth
from pipeline.store.ingest import ingest
from pipeline.store.layout import open_store
from pipeline.store.manifest import parse_manifest
from tests.conftest import run_cli


def _texture(shape, seed=0, smooth=1.0):
    rng = np.random.default_rng(seed)
    return ndimage.gaussian_filter(rng.random(shape), smooth).astype(np.float32) * 4


def _stage_stack(shape=(48, 56), n=15, slope=0.5, seed=0, noise=0.002, tilt=True):
    """Frames of one texture blurred by ``σ = slope·|k − z*|`` with a tilted ``z*`` plane."""
    sharp = _texture(shape, seed)
    h, w = shape
    zstar = (2.0 + (n - 5.0) * np.arange(w) / (w - 1))[None].repeat(h, 0) if tilt else \
        np.full(shape, (n - 1) / 2)
    rng = np.random.default_rng(seed + 1)
    ladder = np.linspace(0, slope * n, 8 * n + 1)
    levels = np.stack([ndimage.gaussian_filter(sharp, s, mode="reflect") for s in ladder])
    frames = []
    for k in range(n):
        s = slope * np.abs(k - zstar)
        i = np.clip(np.searchsorted(ladder, s) - 1, 0, len(ladder) - 2)
        a = (s - ladder[i]) / (ladder[i + 1] - ladder[i])
        lo = np.take_along_axis(levels, i[None], 0)[0]
        hi = np.take_along_axis(levels, i[None] + 1, 0)[0]
        frames.append((1 - a) * lo + a * hi + rng.normal(0, noise, shape))
    return np.stack(frames).astype(np.float32), zstar


@pytest.mark.parametrize("measure", fo.MEASURES)
@pytest.mark.parametrize("sigma", [0.0, 0.6, 1.3])
def test_opencv_measures_equal_their_definitions(measure, sigma):
    img = _texture((37, 41), 3)
    fast = fo.focus_measure(img, measure, sigma)
    ref = fo.focus_measure_reference(img, measure, sigma)
    assert fast.dtype == np.float32 and fast.shape == img.shape
    np.testing.assert_allclose(fast, ref, rtol=2e-4, atol=2e-5 * ref.max())


def test_noise_response_matches_white_noise():
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 0.01, (400, 400)).astype(np.float32)
    for measure in fo.MEASURES:
        measured = float(np.mean(fo.focus_measure(noise, measure, 0.6)[4:-4, 4:-4]))
        assert measured == pytest.approx(fo.noise_response(measure, 0.6, 0.01), rel=0.03)


@pytest.mark.parametrize("points", [3, 5])
@pytest.mark.parametrize("fit", fo.FITS)
def test_peak_fit_is_exact_for_its_own_model_on_uneven_spacing(fit, points):
    """A Gaussian fit recovers a sampled Gaussian's centre exactly (a parabola in ln F), a
    parabolic fit a parabola's vertex, whatever the spacing of the frames."""
    positions = np.cumsum([0.0, 1.0, 1.3, 0.8, 1.1, 0.9, 1.2, 1.0, 0.7, 1.0])
    rng = np.random.default_rng(1)
    centre = rng.uniform(positions[1] + 0.3, positions[-2] - 0.3, (6, 7))
    d = positions[:, None, None] - centre[None]
    curve = np.exp(-d**2 / 4.0) if fit == "gaussian" else 100.0 - d**2
    peak = fo.focus_peak(curve, positions, fo.FocusParams(fit=fit, fit_points=points))
    np.testing.assert_allclose(peak.position, centre, atol=1e-9)
    # the fractional index maps back to the position, piecewise linearly
    np.testing.assert_allclose(np.interp(peak.index, np.arange(10), positions), centre,
                               atol=1e-9)


def test_peak_at_the_sweep_end_stays_inside_and_loses_confidence():
    positions = np.arange(7.0)
    curve = np.exp(-((positions - 0.0) ** 2) / 2.0)[:, None, None] * np.ones((1, 2, 2))
    curve += 0.01
    peak = fo.focus_peak(curve, positions, fo.FocusParams())
    assert np.all(peak.position >= 0) and np.all(peak.argmax == 0)
    inner = fo.focus_peak(np.roll(curve, 3, axis=0), positions, fo.FocusParams())
    assert np.all(peak.confidence < 0.6 * inner.confidence)


def test_recovers_a_tilted_plane_to_a_fraction_of_a_frame():
    frames, zstar = _stage_stack()
    ns = 0.002
    peak = fo.depth_from_focus(frames, np.arange(len(frames), dtype=float), fo.FocusParams(), ns)
    err = peak.position - zstar
    inner = (slice(4, -4), slice(4, -4))
    assert np.sqrt(np.mean(err[inner] ** 2)) < 0.15
    argmax = fo.argmax_index(frames, 0.6)
    assert np.sqrt(np.mean((argmax - zstar)[inner] ** 2)) > 0.25  # what interpolation buys


def test_confidence_is_low_without_texture_and_high_with_it():
    frames, _ = _stage_stack(tilt=False)
    flat = np.random.default_rng(5).normal(0.5, 0.002, frames.shape).astype(np.float32)
    z = np.arange(len(frames), dtype=float)
    textured = fo.depth_from_focus(frames, z, fo.FocusParams(), 0.002)
    blank = fo.depth_from_focus(flat, z, fo.FocusParams(), 0.002)
    assert np.median(textured.confidence) > 0.3
    assert np.mean(blank.confidence < fo.FocusParams().min_confidence) > 0.95


def test_params_are_validated():
    with pytest.raises(ValueError, match="measure"):
        fo.FocusParams(measure="laplace")
    with pytest.raises(ValueError, match="fit_points"):
        fo.FocusParams(fit_points=4)


# --- through the pipeline ------------------------------------------------------------------


@pytest.fixture(scope="module")
def stage_dump(tmp_path_factory):
    out = tmp_path_factory.mktemp("dff") / "stage"
    simulate(SimulationSpec(scene="gradient", texture="gravel", width=88, height=72, frames=15,
                            sweep="stage", blur_slope=0.5, seed=2), out, quiet=True)
    return out


def test_uncalibrated_stage_sweep_defaults_to_dff(stage_dump, tmp_path, capsys):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", stage_dump, store) == 0
    assert run_cli("depth", "-q", store) == 0
    g = open_store(store)
    assert g.attrs["dfd"]["arrays"]["depth"]["method"] == "dff"
    assert g.attrs["dfd"]["depth_unit"] == "frame"
    depth, conf = g["depth"][...], g["confidence"][...]
    assert np.all(conf[np.isnan(depth)] == 0) and np.all((conf >= 0) & (conf <= 1))
    assert np.all(np.isfinite(g["focus_index"][...]))
    capsys.readouterr()
    assert run_cli("eval", store, "--gt", stage_dump / "ground_truth_depth.npy") == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["rms"] < 0.25 and metrics["valid_fraction"] > 0.9


def test_default_method_by_calibration(stage_dump, small_dump):
    m = json.loads((stage_dump / "acquisition.json").read_text())
    assert parse_manifest(m).default_method() == "dff"
    assert parse_manifest(m).default_method(blur_slope=0.5) == "geometric"
    assert parse_manifest({**m, "blur_slope_px": 0.5}).default_method() == "geometric"
    image_distance = json.loads((small_dump / "acquisition.json").read_text())
    assert parse_manifest(image_distance).default_method() == "geometric"


def test_dff_on_an_image_distance_sweep_gives_millimetres(small_dump, tmp_path, capsys):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store, "--method", "dff") == 0
    capsys.readouterr()
    assert run_cli("eval", store, "--gt", small_dump / "ground_truth_depth.npy") == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["unit"] == "mm"
    # 9 frames over the range: a frame step is 1/8 of it; DFF lands well inside one step
    assert metrics["rms_of_range"] < 0.04 and metrics["valid_fraction"] > 0.9


def test_tiled_dff_equals_whole_image(stage_dump, tmp_path):
    whole = ingest(stage_dump, tmp_path / "whole.zarr", tile=512, quiet=True)
    tiled = ingest(stage_dump, tmp_path / "tiled.zarr", tile=32, quiet=True)
    config = load_pipeline_config()
    for store in (whole, tiled):
        run_depth(store, config, quiet=True)
    a, b = zarr.open_group(whole, mode="r"), zarr.open_group(tiled, mode="r")
    for name in ("depth", "confidence", "focus_index"):
        np.testing.assert_allclose(b[name][...], a[name][...], rtol=1e-6, atol=1e-6,
                                   equal_nan=True, err_msg=name)


def test_bad_dff_setting_is_one_line_exit_2(stage_dump, tmp_path, capsys):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", stage_dump, store) == 0
    capsys.readouterr()
    assert run_cli("depth", "-q", store, "--set", "dff.measure=laplace") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dff" in err[0] and "measure" in err[0]
    assert "depth" not in zarr.open_group(store, mode="r")
