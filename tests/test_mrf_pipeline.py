"""``dfd depth --method mrf`` end to end: outputs, options, bad input, tiles."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import zarr

from pipeline.config import load_pipeline_config, with_overrides
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.stages.depth import run_depth
from pipeline.store.ingest import ingest
from pipeline.store.layout import open_store
from tests.conftest import run_cli

FAST = ["--set", "mrf.levels=24", "--set", "mrf.relax=8"]


@pytest.fixture(scope="module")
def mrf_store(small_dump, tmp_path_factory):
    store = tmp_path_factory.mktemp("mrf") / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store, "--method", "mrf", *FAST) == 0
    return store


def test_mrf_depth_outputs_and_accuracy(mrf_store, small_dump, capsys):
    g = open_store(mrf_store)
    depth, conf, aif = g["depth"][...], g["confidence"][...], g["aif"][...]
    assert depth.shape == conf.shape == aif.shape == (80, 96)
    assert np.all((conf >= 0) & (conf <= 1)) and np.all(conf[np.isnan(depth)] == 0)
    assert g["pairs/delta_sigma"].shape == (6, 80, 96)
    meta = g.attrs["dfd"]["arrays"]["depth"]
    assert meta["method"] == "mrf" and meta["parameters"]["mrf"]["levels"] == 24
    truth_aif = np.load(small_dump / "ground_truth_aif.npy")
    frames = g["frames"][...] / 65535.0
    assert np.abs(aif - truth_aif).mean() < 0.5 * np.abs(frames.mean(0) - truth_aif).mean()
    capsys.readouterr()
    assert run_cli("eval", mrf_store, "--gt", small_dump / "ground_truth_depth.npy") == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["rms_of_range"] < 0.05 and metrics["valid_fraction"] > 0.9


def test_mrf_options_reach_the_parameters(small_dump, tmp_path):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store, "--method", "mrf", "--mrf-optimizer", "sa",
                   "--lambda", "7.5", "--levels", "16", "--iterations", "3",
                   "--set", "mrf.relax=4", "--backend", "numpy") == 0
    p = open_store(store).attrs["dfd"]["arrays"]["depth"]["parameters"]["mrf"]
    assert (p["optimizer"], p["smoothness"], p["levels"], p["iterations"]) == ("sa", 7.5, 16, 3)


@pytest.mark.parametrize("args,field", [
    (["--levels", "1"], "mrf.levels"),
    (["--set", "mrf.lambda=-1"], "mrf.lambda"),
    (["--set", "mrf.levels=many"], "mrf.levels"),
    (["--mrf-optimizer", "bp"], "--mrf-optimizer"),
    (["--set", "mrf.whole_image_pixels=0", "--set", "mrf.tile_halo=wide"], "mrf.tile_halo"),
])
def test_bad_mrf_options_exit_2_and_leave_nothing(small_dump, tmp_path, capsys, args, field):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    capsys.readouterr()
    assert run_cli("depth", "-q", store, "--method", "mrf", *args) == 2
    err = capsys.readouterr().err
    assert field in err and len(err.strip().splitlines()) == 1
    assert "depth" not in zarr.open_group(store, mode="r")


def test_mrf_tiles_with_the_exact_halo_equal_the_whole_image(tmp_path):
    """Tiles of 48 px with the plan's halo give the whole-image labels, ICM and annealing."""
    dump = tmp_path / "dump"
    simulate(SimulationSpec(scene="staircase", texture="brick", width=101, height=77,
                            frames=6, seed=3), dump, quiet=True)
    whole = ingest(dump, tmp_path / "whole.zarr", tile=512, quiet=True)
    tiled = ingest(dump, tmp_path / "tiled.zarr", tile=48, quiet=True)
    for optimizer in ("icm", "sa"):
        config = load_pipeline_config(overrides={
            "depth": {"method": "mrf"},
            "mrf": {"optimizer": optimizer, "levels": 12, "iterations": 2, "quench": 1,
                    "scales": 2, "relax": 2}})
        run_depth(whole, config, quiet=True)
        config = with_overrides(config, {"mrf": {"whole_image_pixels": 0,
                                                 "tile_halo": "exact"}})
        run_depth(tiled, config, quiet=True)
        a, b = zarr.open_group(whole, mode="r"), zarr.open_group(tiled, mode="r")
        assert not b.attrs["dfd"]["arrays"]["depth"]["parameters"]["whole_image"]
        # the labels are integers and equal; the refinement (float32 Chebyshev stencils) and the
        # confidence's window (recursive filters from the block's edge, so weights of e^-20 and
        # less differ) turn float64-level differences between tile and whole image into
        # ~1e-5 relative ones at most; a label step (1/12 of the range here) is far larger
        for name in ("pairs/delta_sigma", "pairs/residual", "depth", "confidence", "aif"):
            np.testing.assert_allclose(b[name][...], a[name][...], rtol=2e-5, atol=1e-6,
                                       equal_nan=True, err_msg=f"{optimizer} {name}")


def test_mrf_tiles_with_the_default_halo_stay_close_to_the_whole_image(tmp_path):
    """The default capped halo (here 24 px on 40 px tiles) is not exact, but close."""
    dump = tmp_path / "dump"
    simulate(SimulationSpec(scene="staircase", texture="gravel", width=120, height=90,
                            frames=6, seed=4), dump, quiet=True)
    whole = ingest(dump, tmp_path / "whole.zarr", tile=512, quiet=True)
    tiled = ingest(dump, tmp_path / "tiled.zarr", tile=40, quiet=True)
    config = load_pipeline_config(overrides={"depth": {"method": "mrf"},
                                             "mrf": {"levels": 24, "relax": 8}})
    run_depth(whole, config, quiet=True)
    config = with_overrides(config, {"mrf": {"whole_image_pixels": 0, "tile_halo": 24}})
    run_depth(tiled, config, quiet=True)
    a, b = (open_store(s)["depth"][...] for s in (whole, tiled))
    truth = np.load(dump / "ground_truth_depth.npy")
    span = float(truth.max() - truth.min())
    diff = np.abs(b - a)[np.isfinite(a) & np.isfinite(b)]
    assert np.mean(diff < 0.01 * span) > 0.99
    assert open_store(tiled).attrs["dfd"]["arrays"]["depth"]["parameters"]["exact_halo"] > 24


def test_bench_mrf_writes_results_tables_and_the_plots(tmp_path):
    from benchmarks.mrf import bench_mrf

    out = tmp_path / "bench"
    result = bench_mrf(out, tmp_path / "data", scenes=("staircase",), textures=("gravel",),
                       energy_backend="numpy", backends=("numpy",), size=(72, 56), frames=6)
    row = result["methods"][0]
    assert {"geometric", "mrf_icm", "mrf_sa"} <= set(row)
    assert math.isfinite(row["mrf_icm"]["time_ratio"]) and "steps" in row["mrf_icm"]
    assert 0 < row["mrf_icm"]["equal_coverage"]["fraction"] <= 1
    runs = result["energy"]["runs"]
    assert set(runs) == {"ICM", "SA", "ICM, coarse to fine", "SA, coarse to fine",
                         "SA, coarse to fine, converge"}
    trace = runs["ICM"]["finest_trace_nats"]
    assert all(b <= a for a, b in zip(trace, trace[1:], strict=False))
    for plot in ("mrf_energy.png", "mrf_sparsification.png"):
        assert (out / plot).stat().st_size > 10000
    text = (out / "MRF.md").read_text()
    assert "| staircase | gravel |" in text and "coarse to fine" in text
    assert json.loads((out / "mrf.json").read_text())["backends"][0]["method"] == "geometric"
    assert math.isfinite(result["backends"][1]["time_ratio"])  # recorded, not judged
