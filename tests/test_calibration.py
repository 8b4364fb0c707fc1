"""Self-calibration of the stage-sweep blur slope (OPTICS.md, "Stage sweeps") and the
geometric method on uncalibrated stage sweeps."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kernels.calibration import fit_blur_slope
from kernels.geometric.reference import k_pairs
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.store.layout import open_store
from tests.conftest import run_cli


def _model_delta_sigma(c, z, pairs, zstar, sigma0=0.7):
    """Δσ|Δσ| = σ_i² − σ_j² with σ_k² = c²(z_k − z*)² + σ0²."""
    out = []
    for i, j in pairs:
        u = c**2 * ((z[i] - zstar) ** 2 - (z[j] - zstar) ** 2)
        out.append(np.sign(u) * np.sqrt(np.abs(u)))
    return np.stack(out)


def test_fit_recovers_the_slope_despite_noise_and_outliers():
    rng = np.random.default_rng(0)
    z = np.arange(0.0, 30.0, 1.5)  # a step of 1.5 z-units
    pairs = k_pairs(len(z), 2)
    zstar = rng.uniform(3, 27, (40, 50))
    ds = _model_delta_sigma(0.8, z, pairs, zstar)
    ds = ds + rng.normal(0, 0.05, ds.shape)
    ds[:, :5] = rng.uniform(-3, 3, ds[:, :5].shape)  # a band of pixels that lie
    conf = np.full(ds.shape, 0.5)
    focus = zstar + rng.normal(0, 0.3, zstar.shape)
    fit = fit_blur_slope(ds, conf, pairs, z, focus, search_bound=8.0)
    assert fit.blur_slope == pytest.approx(0.8, rel=0.02)
    # the floor σ0 cancels, and a wrong focus guess only changes which pairs vote
    fit2 = fit_blur_slope(_model_delta_sigma(0.8, z, pairs, zstar, 2.0), conf, pairs, z,
                          zstar + 1.5, search_bound=8.0)
    assert fit2.blur_slope == pytest.approx(0.8, rel=1e-6)


def test_fit_refuses_a_stack_without_usable_pairs():
    z = np.arange(10.0)
    pairs = k_pairs(10, 2)
    ds = np.zeros((len(pairs), 20, 20))
    with pytest.raises(ValueError, match="pixels"):
        fit_blur_slope(ds, np.zeros_like(ds), pairs, z, np.full((20, 20), 5.0), 6.0)


@pytest.mark.slow
def test_geometric_calibrates_an_uncalibrated_stage_sweep(tmp_path, capsys):
    dump = tmp_path / "dump"
    simulate(SimulationSpec(scene="gradient", texture="gravel", width=72, height=64,
                            frames=13, sweep="stage", blur_slope=0.6, seed=5), dump, quiet=True)
    assert "blur_slope_px" not in json.loads((dump / "acquisition.json").read_text())
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", dump, store) == 0
    assert run_cli("depth", "-q", store, "--method", "geometric", "--k", "3",
                   "--set", "calibration.crop=64") == 0
    g = open_store(store)
    cal = g["depth"].attrs["dfd"]["parameters"]["blur_slope"]
    assert cal["source"] == "self-calibrated"
    assert cal["blur_slope"] == pytest.approx(0.6, rel=0.1)
    capsys.readouterr()
    assert run_cli("eval", store, "--gt", dump / "ground_truth_depth.npy") == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["unit"] == "frame" and metrics["rms"] < 0.25
