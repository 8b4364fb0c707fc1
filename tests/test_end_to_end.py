"""The command line end to end on a small rendered stack, and tiled-vs-whole parity."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from pipeline.config import load_pipeline_config
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.stages.depth import run_depth
from pipeline.store.ingest import ingest
from pipeline.store.layout import open_store
from tests.conftest import assert_no_unfinished_runs, run_cli


@pytest.fixture(scope="module")
def depth_store(small_dump, tmp_path_factory):
    store = tmp_path_factory.mktemp("e2e") / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store) == 0
    return store


def test_depth_eval_export(depth_store, small_dump, tmp_path, capsys):
    g = open_store(depth_store)
    depth, conf = g["depth"][...], g["confidence"][...]
    assert depth.dtype == np.float32 and depth.shape == (80, 96)
    assert np.all((conf >= 0) & (conf <= 1))
    assert np.all(conf[np.isnan(depth)] == 0)
    assert g["pairs/depth"].shape == (9 - 3, 80, 96)  # default K = round(0.35·9) = 3
    assert g.attrs["dfd"]["arrays"]["depth"]["method"] == "geometric"
    assert g["depth"].attrs["dfd"]["complete"]
    assert_no_unfinished_runs(depth_store)

    capsys.readouterr()
    assert run_cli("eval", depth_store, "--gt", small_dump / "ground_truth_depth.npy",
                   "--plot", tmp_path / "cols.png") == 0
    metrics = json.loads(capsys.readouterr().out)
    assert set(metrics) >= {"rms", "mae", "valid_fraction"}
    assert metrics["rms_of_range"] < 0.05 and metrics["valid_fraction"] > 0.9
    assert (tmp_path / "cols.png").stat().st_size > 1000

    for suffix in (".npy", ".tif", ".png"):
        out = tmp_path / f"depth{suffix}"
        assert run_cli("export", depth_store, "--array", "depth", "--out", out) == 0
        assert out.exists()
    np.testing.assert_array_equal(np.load(tmp_path / "depth.npy"), depth)
    from PIL import Image

    png = np.asarray(Image.open(tmp_path / "depth.png"))
    assert png.shape[0] == 80 and png.shape[1] > 96  # legend beside the map
    assert run_cli("export", depth_store, "--array", "pairs/depth", "--index", "2",
                   "--out", tmp_path / "p2.npy") == 0
    np.testing.assert_array_equal(np.load(tmp_path / "p2.npy"), g["pairs/depth"][2])


def test_export_png_of_3d_array_needs_index(depth_store, tmp_path, capsys):
    assert run_cli("export", depth_store, "--array", "pairs/depth",
                   "--out", tmp_path / "x.png") == 2
    assert "--index" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_tiled_depth_equals_whole_image(tmp_path):
    """Tiles of 48 px with halos give the same result as one tile, at borders and edges.

    Bit for bit with the NumPy reference; the fast backends agree to their parity tolerance
    (tests/test_backend_parity.py), since their running sums round differently per tile.
    """
    dump = tmp_path / "dump"
    simulate(SimulationSpec(scene="staircase", texture="brick", width=101, height=77,
                            frames=6, seed=3), dump, quiet=True)
    whole = ingest(dump, tmp_path / "whole.zarr", tile=512, quiet=True)
    tiled = ingest(dump, tmp_path / "tiled.zarr", tile=48, quiet=True)
    config = load_pipeline_config(overrides={"depth": {"backend": "numpy"}})
    for store in (whole, tiled):
        run_depth(store, config, quiet=True)
    a, b = zarr.open_group(whole, mode="r"), zarr.open_group(tiled, mode="r")
    for name in ("pairs/delta_sigma", "pairs/confidence", "depth"):
        np.testing.assert_allclose(b[name][...], a[name][...], rtol=1e-6, atol=1e-7,
                                   equal_nan=True, err_msg=name)


def test_simulator_is_deterministic(tmp_path):
    spec = SimulationSpec(width=40, height=32, frames=3, seed=11, shift_px=0.5)
    simulate(spec, tmp_path / "a", quiet=True)
    simulate(spec, tmp_path / "b", quiet=True)
    import tifffile

    for k in range(3):
        np.testing.assert_array_equal(tifffile.imread(tmp_path / "a" / f"frame_{k:03d}.tif"),
                                      tifffile.imread(tmp_path / "b" / f"frame_{k:03d}.tif"))
    truth = json.loads((tmp_path / "a" / "ground_truth.json").read_text())
    assert truth["transforms"][truth["reference_frame"]] == {"shift": [0.0, 0.0], "scale": 1.0}
