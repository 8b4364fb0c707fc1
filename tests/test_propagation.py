"""Edge-aware propagation of confident depth (kernels/propagation.py, dfd propagate)."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from kernels.propagation import PropagationParams, propagate_depth
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from tests.conftest import run_cli


def _two_regions(shape=(60, 80), seed=0):
    """A guide of two flat regions (0.3 left, 0.7 right, a little noise) at depths 10 and
    20, known on a sparse grid of pixels only."""
    rng = np.random.default_rng(seed)
    h, w = shape
    guide = np.where(np.arange(w)[None] < w // 2, 0.3, 0.7) + rng.normal(0, 0.005, shape)
    truth = np.where(np.arange(w)[None] < w // 2, 10.0, 20.0) * np.ones((h, 1))
    depth = np.full(shape, np.nan)
    depth[::6, ::6] = truth[::6, ::6]
    confidence = np.where(np.isfinite(depth), 0.8, 0.0)
    return guide, truth, depth, confidence


@pytest.mark.parametrize("method", ["guided", "matting"])
def test_fills_each_region_with_its_own_depth(method):
    guide, truth, depth, confidence = _two_regions()
    out = propagate_depth(depth, confidence, guide, PropagationParams(method=method))
    known = np.isfinite(depth)
    np.testing.assert_array_equal(out.depth[known], depth[known].astype(np.float32))
    np.testing.assert_array_equal(out.confidence[known], confidence[known].astype(np.float32))
    assert out.filled.mean() > 0.5 and not (out.filled & known).any()
    # the guide's edge is the depth edge: filled pixels take their own side's depth, also
    # beside the edge (a box average would mix 10 and 20 there)
    err = np.abs(out.depth - truth)[out.filled]
    assert err.max() < 0.5
    assert np.all(out.confidence[out.filled] < 0.8)


def test_confidence_falls_with_the_distance_to_evidence():
    guide, _, depth, confidence = _two_regions((60, 120))
    depth[:, 20:] = np.nan  # evidence only in the first 20 columns
    confidence = np.where(np.isfinite(depth), 0.8, 0.0)
    out = propagate_depth(depth, confidence, guide, PropagationParams())
    conf = out.confidence.mean(axis=0)
    assert np.all(np.diff(conf[20:40]) <= 1e-6)  # falls away from the evidence
    assert np.isnan(out.depth[:, 60:]).all()  # far from any evidence: still unknown


def test_conflicting_evidence_is_not_interpolated():
    """Known depths 10 and 30 mixed at random in one flat region: a filled value would be a
    guess between them, so the spread of the evidence keeps the pixels unfilled."""
    rng = np.random.default_rng(2)
    guide = 0.5 + rng.normal(0, 0.005, (50, 50))
    depth = np.full((50, 50), np.nan)
    depth[::5, ::5] = rng.choice([10.0, 30.0], depth[::5, ::5].shape)
    confidence = np.where(np.isfinite(depth), 0.9, 0.0)
    out = propagate_depth(depth, confidence, guide, PropagationParams())
    assert not out.filled.any()


def test_no_evidence_and_bad_input():
    guide = np.zeros((8, 9))
    out = propagate_depth(np.full((8, 9), np.nan), np.zeros((8, 9)), guide, PropagationParams())
    assert np.isnan(out.depth).all() and not out.filled.any()
    with pytest.raises(ValueError, match="shape"):
        propagate_depth(np.zeros((8, 9)), np.zeros((8, 9)), np.zeros((9, 8)),
                        PropagationParams())
    with pytest.raises(ValueError, match="at most 10 pixels"):
        propagate_depth(np.zeros((8, 9)), np.ones((8, 9)), guide,
                        PropagationParams(method="matting", matting_pixels=10))
    with pytest.raises(ValueError, match="method"):
        PropagationParams(method="bilateral")


def test_dfd_propagate_adds_arrays_and_leaves_depth(tmp_path, capsys):
    dump = tmp_path / "dump"
    simulate(SimulationSpec(scene="gradient", texture="brick", width=96, height=80, frames=15,
                            sweep="stage", blur_slope=0.5, seed=4), dump, quiet=True)
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", dump, store) == 0
    assert run_cli("depth", "-q", store) == 0
    before = zarr.open_group(store, mode="r")["depth"][...]
    assert run_cli("propagate", "-q", store) == 0
    g = zarr.open_group(store, mode="r")
    np.testing.assert_array_equal(g["depth"][...], before)
    after, conf = g["depth_propagated"][...], g["confidence_propagated"][...]
    known = np.isfinite(before)
    np.testing.assert_array_equal(after[known], before[known])
    assert np.isfinite(after).sum() >= known.sum()
    assert np.all(conf[np.isnan(after)] == 0)
    capsys.readouterr()
    assert run_cli("propagate", "-q", store, "--set", "propagation.decay=0") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "propagation.decay" in err[0]
