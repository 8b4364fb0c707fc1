"""Views dumps through the pipeline (CONTRACT §6): simulate, ingest, ``dfd depth --method
stereo``, ``dfd fuse``, ``dfd plan``, and the bad inputs that exit 2 with one line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import tifffile

from kernels.optics import ThinLens, plan_focus_settings
from pipeline.simulate.views import ViewsSpec, simulate_views
from pipeline.store.layout import open_store
from tests.conftest import manifest, run_cli, write_manifest

SIZE = (160, 120)


@pytest.fixture(scope="session")
def views_dump(tmp_path_factory):
    """Two focus groups of one deep scene, 160×120."""
    out = tmp_path_factory.mktemp("views") / "deep"
    simulate_views(ViewsSpec(width=SIZE[0], height=SIZE[1], focus_mm=(650.0, 2500.0)), out,
                   quiet=True)
    return out


@pytest.fixture(scope="session")
def views_store(views_dump, tmp_path_factory):
    store = tmp_path_factory.mktemp("views_store") / "deep.zarr"
    assert run_cli("ingest", "-q", views_dump, store) == 0
    assert run_cli("depth", "-q", store) == 0  # --method auto is stereo for views
    return store


def fails(capsys, *args, needle=""):
    code = run_cli(*args)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert needle in err, err
    return err


def test_simulated_views_dump_follows_the_contract(views_dump):
    m = manifest(views_dump)
    assert m["sweep"] == "views" and len(m["frames"]) == 6
    assert {(f["view"], f["group"]) for f in m["frames"]} == {
        (v, g) for v in ("left", "center", "right") for g in (0, 1)}
    assert m["stereo"]["baseline_mm"] > 0 and m["stereo"]["focal_length_px"] > 0
    depth = np.load(views_dump / "ground_truth_depth.npy")
    disparity = np.load(views_dump / "ground_truth_disparity.npy")
    assert depth.shape == disparity.shape == (SIZE[1], SIZE[0])
    f, b = m["stereo"]["focal_length_px"], m["stereo"]["baseline_mm"]
    np.testing.assert_allclose(depth, f * b / disparity, rtol=1e-5)
    lo, hi = m["disparity_range_px"]
    assert lo <= disparity.min() and disparity.max() <= hi


def test_stereo_writes_groups_and_the_fused_maps(views_store, views_dump):
    g = open_store(views_store)
    for name in ("depth", "disparity", "confidence", "groups/0/depth", "groups/1/depth",
                 "groups/0/disparity", "groups/1/confidence"):
        assert g[name].shape == (SIZE[1], SIZE[0]), name
    assert g.attrs["dfd"]["depth_unit"] == "mm"
    assert g.attrs["dfd"]["arrays"]["depth"]["method"] == "stereo"
    conf = np.asarray(g["confidence"][...])
    assert conf.min() >= 0 and conf.max() <= 1
    truth = np.load(views_dump / "ground_truth_disparity.npy")
    for name in ("groups/0/disparity", "groups/1/disparity", "disparity"):
        err = np.abs(np.asarray(g[name][...]) - truth)
        assert np.mean(err < 1) > 0.8, name


def test_eval_of_the_disparity_is_in_pixels(views_store, views_dump, capsys):
    assert run_cli("eval", views_store, "--gt", views_dump / "ground_truth_disparity.npy",
                   "--array", "disparity") == 0
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["unit"] == "px" and metrics["rms"] < 2.0


def test_eval_and_fuse_of_two_stores(views_store, views_dump, tmp_path, capsys):
    out = tmp_path / "fused.zarr"
    assert run_cli("fuse", "-q", views_store, views_store, "--out", out) == 0
    assert run_cli("eval", out, "--gt", views_dump / "ground_truth_depth.npy") == 0
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["valid_fraction"] == 1.0 and metrics["unit"] == "mm"
    g = open_store(out)
    assert g.attrs["dfd"]["arrays"]["depth"]["method"] == "fuse-confidence"
    assert "fused/source" in g and g["frames"].shape[0] == 6
    assert run_cli("fuse", "-q", views_store, views_store, "--out", out, "--method", "dfeet",
                   "--overwrite") == 0


def test_plan_prints_the_contract_json(capsys):
    assert run_cli("plan", "--near", "500", "--far", "4000", "--optics", "deep-scene",
                   "--coc-px", "4", "-q") == 0
    out = json.loads(capsys.readouterr().out)
    assert [set(s) for s in out["settings"]] == [
        {"focus_distance_mm", "image_distance_mm", "dof_mm"}] * len(out["settings"])
    assert out["covers_mm"][0] == 500.0 and out["covers_mm"][1] >= 4000.0
    # the same plan as the kernel, for the preset's lens (12 mm at f/2, 6 µm pixels)
    lens = ThinLens(12.0, 3.0, 117.85)
    assert len(out["settings"]) == len(plan_focus_settings(lens, 500, 4000, 0.024).settings)
    for a, b in zip(out["settings"], out["settings"][1:], strict=False):
        assert a["dof_mm"][1] == pytest.approx(b["dof_mm"][0])
        assert a["focus_distance_mm"] < b["focus_distance_mm"]
    assert out["dfd_sweeps"] and out["dfd_sweeps"][0]["k"] >= 1


def test_plan_to_infinity(capsys):
    assert run_cli("plan", "--near", "500", "--far", "inf", "--optics", "deep-scene",
                   "-q") == 0
    out = json.loads(capsys.readouterr().out)
    assert out["covers_mm"][1] is None and out["settings"][-1]["dof_mm"][1] is None
    assert math.isfinite(out["settings"][0]["focus_distance_mm"])


@pytest.mark.parametrize("near,far", [("500", "500"), ("800", "400")])
def test_plan_near_not_below_far(capsys, near, far):
    fails(capsys, "plan", "--near", near, "--far", far, "--optics", "deep-scene",
          needle="--near/--far")


def test_plan_coc_given_twice(capsys):
    fails(capsys, "plan", "--near", "500", "--far", "900", "--optics", "deep-scene",
          "--coc-px", "2", "--coc-um", "12", needle="coc")


@pytest.fixture()
def dump_copy(views_dump, tmp_path):
    import shutil

    dst = tmp_path / "dump"
    shutil.copytree(views_dump, dst)
    return dst


def test_views_of_different_sizes(capsys, dump_copy, tmp_path):
    tifffile.imwrite(dump_copy / "g1_right.tif", np.zeros((SIZE[1], SIZE[0] - 4), np.uint16))
    fails(capsys, "ingest", "-q", dump_copy, tmp_path / "s.zarr", needle="g1_right.tif")
    assert not (tmp_path / "s.zarr").exists()


def test_missing_center_view(capsys, dump_copy, tmp_path):
    m = manifest(dump_copy)
    m["frames"] = [f for f in m["frames"] if not (f["group"] == 1 and f["view"] == "center")]
    write_manifest(dump_copy, m)
    fails(capsys, "ingest", "-q", dump_copy, tmp_path / "s.zarr", needle="no center view")


@pytest.mark.parametrize("value", [0, -15.0])
def test_baseline_must_be_positive(capsys, dump_copy, tmp_path, value):
    m = manifest(dump_copy)
    m["stereo"]["baseline_mm"] = value
    write_manifest(dump_copy, m)
    fails(capsys, "ingest", "-q", dump_copy, tmp_path / "s.zarr", needle="stereo.baseline_mm")


def test_bad_view_name(capsys, dump_copy, tmp_path):
    m = manifest(dump_copy)
    m["frames"][0]["view"] = "middle"
    write_manifest(dump_copy, m)
    fails(capsys, "ingest", "-q", dump_copy, tmp_path / "s.zarr", needle="frames[0].view")


def test_without_stereo_geometry_only_disparity(capsys, dump_copy, tmp_path):
    m = manifest(dump_copy)
    del m["stereo"]
    write_manifest(dump_copy, m)
    store = tmp_path / "px.zarr"
    assert run_cli("ingest", "-q", dump_copy, store) == 0
    assert run_cli("depth", "-q", store, "--method", "stereo") == 0
    g = open_store(store)
    assert "disparity" in g and "depth" not in g and g.attrs["dfd"]["depth_unit"] == "px"


def test_fuse_refuses_other_scenes_and_units(capsys, views_store, dump_copy, tmp_path):
    fails(capsys, "fuse", views_store, "--out", tmp_path / "f.zarr", needle="two stores")
    m = manifest(dump_copy)
    m["simulated"]["seed"] = 99  # another scene
    write_manifest(dump_copy, m)
    other = tmp_path / "other.zarr"
    assert run_cli("ingest", "-q", dump_copy, other) == 0
    assert run_cli("depth", "-q", other) == 0
    fails(capsys, "fuse", views_store, other, "--out", tmp_path / "f.zarr",
          needle="different scene")
    # a stage sweep of the same size: depth in frame steps, not mm
    from pipeline.simulate.focus_stack import SimulationSpec, simulate

    sweep = simulate(SimulationSpec(sweep="stage", width=SIZE[0], height=SIZE[1], frames=5),
                     tmp_path / "sweep", quiet=True)
    frames = tmp_path / "frames.zarr"
    assert run_cli("ingest", "-q", sweep, frames) == 0
    assert run_cli("depth", "-q", frames, "--method", "dff") == 0
    fails(capsys, "fuse", views_store, frames, "--out", tmp_path / "f.zarr",
          needle="'frame'")
    assert not (tmp_path / "f.zarr").exists()


def test_stereo_on_a_focus_sweep_is_an_error(capsys, small_dump, tmp_path):
    store = tmp_path / "sweep.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    fails(capsys, "depth", store, "--method", "stereo", needle="views dump")


def test_fuse_takes_dfd_maps_of_focus_sweeps(capsys, small_dump, tmp_path):
    """DFD stores fuse too: their frames are the focus evidence, their depth is in mm."""
    store = tmp_path / "sweep.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store, "--method", "dff") == 0
    out = tmp_path / "fused.zarr"
    for method in ("confidence", "dfeet"):
        assert run_cli("fuse", "-q", store, store, "--out", out, "--method", method,
                       "--overwrite") == 0
        fused = np.asarray(open_store(out)["depth"][...])
        single = np.asarray(open_store(store)["depth"][...])
        agree = np.isfinite(single)
        # two copies of one map: the fusion keeps it where it has a depth (the confidence
        # fusion's final 5×5 median moves a pixel by little against the scene's depth range)
        diff = np.abs(fused[agree] - single[agree])
        span = np.ptp(single[agree])
        assert np.median(diff) < 0.01 * span and np.percentile(diff, 95) < 0.1 * span
        assert np.all(np.isfinite(fused))


@pytest.mark.parametrize("option,value,field", [("--baseline", "0", "--baseline"),
                                                ("--depth-range", "900 500", "--depth-range")])
def test_simulate_views_bad_options(capsys, tmp_path, option, value, field):
    fails(capsys, "simulate", "--kind", "views", "--out", tmp_path / "v", "--size", "64x48",
          option, *value.split(), needle=field)
    assert not (tmp_path / "v").exists()
