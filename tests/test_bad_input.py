"""Each bad input exits 2 with one stderr line naming the file or field, and writes no store."""

from __future__ import annotations

import math

import numpy as np
import pytest
import tifffile

from tests.conftest import manifest, run_cli, write_frames, write_manifest


def _ingest_fails(capsys, dump, tmp_path, *needles):
    store = tmp_path / "out.zarr"
    code = run_cli("ingest", "-q", dump, store)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, err
    assert not store.exists() and not (tmp_path / "out.zarr.partial").exists()
    return err


def test_missing_dump(capsys, tmp_path):
    _ingest_fails(capsys, tmp_path / "nope", tmp_path, "nope", "not found")


def test_empty_dump(capsys, tmp_path):
    (tmp_path / "empty").mkdir()
    _ingest_fails(capsys, tmp_path / "empty", tmp_path, "empty dump")


def test_unreadable_image(capsys, dump_copy, tmp_path):
    (dump_copy / "frame_003.tif").write_bytes(b"this is not a tiff")
    _ingest_fails(capsys, dump_copy, tmp_path, "frame_003.tif", "unreadable")


def test_truncated_image(capsys, dump_copy, tmp_path):
    path = dump_copy / "frame_004.tif"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _ingest_fails(capsys, dump_copy, tmp_path, "frame_004.tif")


def test_truncated_jpeg(capsys, tmp_path):
    from PIL import Image

    d = tmp_path / "jpgs"
    d.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        Image.fromarray(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(d / f"f{k}.jpg")
    raw = (d / "f1.jpg").read_bytes()
    (d / "f1.jpg").write_bytes(raw[: len(raw) // 2])
    _ingest_fails(capsys, d, tmp_path, "f1.jpg")


def test_frames_of_different_shapes(capsys, tmp_path):
    write_frames(tmp_path / "d", [np.zeros((8, 8), np.uint8), np.zeros((8, 9), np.uint8)])
    _ingest_fails(capsys, tmp_path / "d", tmp_path, "img_1.tif", "shape")


def test_manifest_not_json(capsys, dump_copy, tmp_path):
    (dump_copy / "acquisition.json").write_text("{ frames: [")
    _ingest_fails(capsys, dump_copy, tmp_path, "acquisition.json", "JSON")


def test_manifest_names_missing_file(capsys, dump_copy, tmp_path):
    m = manifest(dump_copy)
    m["frames"][2]["file"] = "gone.tif"
    write_manifest(dump_copy, m)
    _ingest_fails(capsys, dump_copy, tmp_path, "frames[2].file", "gone.tif")


def test_repeated_focus_setting(capsys, dump_copy, tmp_path):
    m = manifest(dump_copy)
    m["frames"][3]["image_distance_mm"] = m["frames"][2]["image_distance_mm"]
    write_manifest(dump_copy, m)
    _ingest_fails(capsys, dump_copy, tmp_path, "frames[3].image_distance_mm", "repeats")


def test_non_monotonic_focus_setting(capsys, dump_copy, tmp_path):
    m = manifest(dump_copy)
    m["frames"][4]["image_distance_mm"], m["frames"][5]["image_distance_mm"] = (
        m["frames"][5]["image_distance_mm"], m["frames"][4]["image_distance_mm"])
    write_manifest(dump_copy, m)
    _ingest_fails(capsys, dump_copy, tmp_path, "image_distance_mm", "monotonic")


@pytest.mark.parametrize("field, value", [
    ("focal_length_mm", -25.0), ("lens_radius_mm", 0.0), ("rho_px_per_mm", math.nan),
])
def test_bad_optics(capsys, dump_copy, tmp_path, field, value):
    m = manifest(dump_copy)
    m["optics"][field] = value
    text = __import__("json").dumps(m).replace("NaN", "NaN")
    (dump_copy / "acquisition.json").write_text(text)
    _ingest_fails(capsys, dump_copy, tmp_path, f"optics.{field}")


def test_inverted_depth_range(capsys, dump_copy, tmp_path):
    m = manifest(dump_copy)
    m["depth_range_mm"] = m["depth_range_mm"][::-1]
    write_manifest(dump_copy, m)
    _ingest_fails(capsys, dump_copy, tmp_path, "depth_range_mm", "inverted")


def test_fewer_than_two_frames(capsys, dump_copy, tmp_path):
    m = manifest(dump_copy)
    m["frames"] = m["frames"][:1]
    write_manifest(dump_copy, m)
    _ingest_fails(capsys, dump_copy, tmp_path, "frames", "at least two")


def test_one_frame_of_a_stage_sweep(capsys, tmp_path):
    """One image with a stage manifest is a stack too short (a lone image without a manifest
    is a single photograph, CONTRACT §4: tests/test_single_image_pipeline.py)."""
    write_frames(tmp_path / "d", [np.zeros((8, 8), np.uint8)])
    write_manifest(tmp_path / "d", {"sweep": "stage",
                                    "frames": [{"file": "img_0.tif", "stage_z": 0.0}]})
    _ingest_fails(capsys, tmp_path / "d", tmp_path, "at least two")


def test_nan_or_inf_pixels(capsys, tmp_path):
    bad = np.ones((8, 8), np.float32)
    bad[3, 4] = np.inf
    write_frames(tmp_path / "d", [np.ones((8, 8), np.float32), bad])
    _ingest_fails(capsys, tmp_path / "d", tmp_path, "img_1.tif", "NaN or Inf")


def test_depth_on_missing_store(capsys, tmp_path):
    assert run_cli("depth", "-q", tmp_path / "nope.zarr") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nope.zarr" in err


def test_depth_with_inverted_range_option(capsys, small_dump, tmp_path):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store, "--depth-range", "40.1", "39.9") == 2
    err = capsys.readouterr().err.strip()
    assert "--depth-range" in err and len(err.splitlines()) == 1
    assert not (store / "depth").exists()


def test_bad_usage_is_one_line(capsys):
    assert run_cli("depth") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "STORE" in err


def test_tifffile_float_frames_are_fine(tmp_path):
    write_frames(tmp_path / "d", [np.full((8, 8), k, np.float32) for k in range(3)])
    assert run_cli("ingest", "-q", tmp_path / "d", tmp_path / "s.zarr") == 0
    assert tifffile.imread(tmp_path / "d" / "img_0.tif").dtype == np.float32
