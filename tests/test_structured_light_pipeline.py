"""Structured-light dumps through the pipeline: simulate, ingest, depth, eval (CONTRACT §5)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import tifffile
import zarr

from pipeline.simulate.structured_light import StructuredLightSpec, simulate_structured
from tests.conftest import manifest, run_cli, write_manifest


@pytest.fixture(scope="session")
def structured_dump(tmp_path_factory):
    """A 160×128 tilted plane under 4 phases of vertical stripes, flat, dark, calibration."""
    out = tmp_path_factory.mktemp("structured") / "tilted"
    simulate_structured(StructuredLightSpec(scene="tilted", texture="brick", width=160,
                                            height=128, seed=3), out)
    return out


@pytest.fixture()
def structured_copy(structured_dump, tmp_path):
    dst = tmp_path / "dump"
    shutil.copytree(structured_dump, dst)
    return dst


def _depth(capsys, dump, store, *args):
    assert run_cli("ingest", "-q", dump, store, *args) == 0, capsys.readouterr().err
    assert run_cli("depth", "-q", store) == 0, capsys.readouterr().err
    return zarr.open_group(store, mode="r")


@pytest.mark.slow
def test_simulate_ingest_depth_eval(capsys, structured_dump, tmp_path):
    m = manifest(structured_dump)
    assert m["sweep"] == "structured" and len(m["frames"]) == 4 and len(m["calibration"]) == 7
    store = tmp_path / "s.zarr"
    group = _depth(capsys, structured_dump, store)
    for name in ("structured/flat", "structured/dark", "structured/calibration"):
        assert name in group
    assert group["structured/calibration"].shape == (7, 128, 160)
    attrs = group["depth"].attrs["dfd"]
    assert attrs["method"] == "structured-light" and attrs["depth_unit"] == "mm"
    assert attrs["parameters"]["curve"]["model"] == "spline"
    for name in ("depth", "blur", "confidence"):
        assert group[name].shape == (128, 160)
    truth_blur = np.load(structured_dump / "ground_truth_blur.npy")
    blur = group["blur"][:]
    assert np.sqrt(np.nanmean((blur - truth_blur) ** 2)) < 0.05
    assert run_cli("eval", store, "--gt", structured_dump / "ground_truth_depth.npy") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["valid_fraction"] > 0.99
    assert result["rms"] < 0.01 * (445.0 - 395.0)  # under 1 % of the working range


@pytest.mark.slow
def test_tiles_equal_the_whole_image(capsys, structured_dump, tmp_path):
    whole = _depth(capsys, structured_dump, tmp_path / "whole.zarr")
    tiled = _depth(capsys, structured_dump, tmp_path / "tiled.zarr", "--tile", "48")
    for name in ("depth", "blur", "confidence"):
        np.testing.assert_allclose(tiled[name][:], whole[name][:], rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_horizontal_stripes_without_flat_or_dark(capsys, tmp_path):
    """No flat and no dark: equally shifted frames stand in for the flat, the levels are
    fitted per profile; horizontal stripes are fitted along columns."""
    dump = tmp_path / "dump"
    simulate_structured(StructuredLightSpec(scene="plane", texture="grass", width=128,
                                            height=112, orientation="horizontal", flat=False,
                                            dark=False, seed=4), dump)
    assert "flat" not in manifest(dump) and "dark" not in manifest(dump)
    group = _depth(capsys, dump, tmp_path / "s.zarr")
    truth = np.load(dump / "ground_truth_depth.npy")
    err = group["depth"][:] - truth
    assert np.isfinite(err).all()
    assert np.sqrt(np.mean(err**2)) < 0.03 * 50.0  # free levels: a few % of the range


def _fails(capsys, tmp_path, dump, *needles, stage="ingest"):
    store = tmp_path / "out.zarr"
    if stage == "depth":
        assert run_cli("ingest", "-q", dump, store) == 0, capsys.readouterr().err
        code = run_cli("depth", "-q", store)
    else:
        code = run_cli("ingest", "-q", dump, store)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err
    if stage == "ingest":
        assert not store.exists()
    else:
        assert "depth" not in zarr.open_group(store, mode="r")
    return err


def test_calibration_missing(capsys, structured_copy, tmp_path):
    m = manifest(structured_copy)
    del m["calibration"]
    write_manifest(structured_copy, m)
    _fails(capsys, tmp_path, structured_copy, "calibration", "missing")


def test_calibration_all_at_one_distance(capsys, structured_copy, tmp_path):
    m = manifest(structured_copy)
    for c in m["calibration"]:
        c["depth_mm"] = 420.0
    write_manifest(structured_copy, m)
    _fails(capsys, tmp_path, structured_copy, "calibration", "3 or more distinct depth_mm")


def test_calibration_file_missing(capsys, structured_copy, tmp_path):
    (structured_copy / "calibration_2.tif").unlink()
    _fails(capsys, tmp_path, structured_copy, "calibration[2].file", "not found")


def test_period_under_three_pixels(capsys, structured_copy, tmp_path):
    m = manifest(structured_copy)
    m["projector"]["period_px"] = 2.5
    write_manifest(structured_copy, m)
    _fails(capsys, tmp_path, structured_copy, "projector.period_px", "at least 3 px")


def test_phase_list_that_does_not_match_the_frames(capsys, structured_copy, tmp_path):
    m = manifest(structured_copy)
    for fr in m["frames"]:
        del fr["phase_px"]
    m["phases_px"] = [0.0, 4.0, 8.0]
    write_manifest(structured_copy, m)
    _fails(capsys, tmp_path, structured_copy, "phases_px", "3 phases for 4 frames")
    del m["phases_px"]
    write_manifest(structured_copy, m)
    _fails(capsys, tmp_path, structured_copy, "frames[0].phase_px", "missing")


def test_flat_of_another_shape(capsys, structured_copy, tmp_path):
    tifffile.imwrite(structured_copy / "flat.tif", np.zeros((20, 20), np.uint16))
    _fails(capsys, tmp_path, structured_copy, "flat", "differs from the frames'")


@pytest.mark.slow
def test_calibration_not_monotone_over_the_working_range(capsys, structured_copy, tmp_path):
    """Calibration depths whose blurs go down and up again over the range: mislabelled here,
    which is what a range across the projector's focus looks like."""
    m = manifest(structured_copy)
    depths = [c["depth_mm"] for c in m["calibration"]]
    m["calibration"][2]["depth_mm"], m["calibration"][4]["depth_mm"] = depths[4], depths[2]
    write_manifest(structured_copy, m)
    _fails(capsys, tmp_path, structured_copy, "calibration", "not monotone", stage="depth")


def test_structured_light_on_a_focus_stack(capsys, small_dump, tmp_path):
    store = tmp_path / "stack.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    code = run_cli("depth", "-q", store, "--method", "structured-light")
    err = capsys.readouterr().err.strip()
    assert code == 2 and "--method" in err and "structured-light" in err, err


def test_register_refuses_a_structured_store(capsys, structured_dump, tmp_path):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", structured_dump, store) == 0
    code = run_cli("register", "-q", store)
    err = capsys.readouterr().err.strip()
    assert code == 2 and "structured-light acquisition is not registered" in err, err
    assert "registered" not in zarr.open_group(store, mode="r")


def test_simulate_refuses_a_short_period(capsys, tmp_path):
    code = run_cli("simulate", "--kind", "structured-light", "--out", tmp_path / "d",
                   "--period", "2", "--size", "64x48")
    err = capsys.readouterr().err.strip()
    assert code == 2 and "--period" in err, err
