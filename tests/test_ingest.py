"""Ingest (CONTRACT.md §1-2): manifests, plain folders, multi-page TIFFs, and the store layout."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile
import zarr

from pipeline.store.dump import natural_key, open_dump
from pipeline.store.ingest import ingest
from pipeline.store.layout import open_store
from tests.conftest import SHARED_DATA, write_frames


def test_manifest_dump_to_store(small_dump, tmp_path):
    store = ingest(small_dump, tmp_path / "s.zarr", quiet=True)
    g = open_store(store)
    frames = g["frames"]
    assert frames.shape == (9, 80, 96) and frames.dtype == np.uint16
    assert frames.chunks == (9, 80, 96)  # z unchunked, y/x tiles clipped to the image
    first = tifffile.imread(small_dump / "frame_000.tif")
    np.testing.assert_array_equal(frames[0], first)
    meta = g.attrs["dfd"]
    assert meta["complete"] and meta["format"] == "dfd-store/1"
    assert meta["manifest"]["sweep"] == "image_distance" and meta["depth_unit"] == "mm"
    ms = g.attrs["ome"]["multiscales"][0]
    assert g.attrs["ome"]["version"] == "0.5"
    assert [a["name"] for a in ms["axes"]] == ["z", "y", "x"]
    assert ms["datasets"][0]["path"] == "frames"
    assert not (tmp_path / "s.zarr.partial").exists()


def test_tiles_are_512_by_default_and_z_unchunked(tmp_path):
    frames = [np.full((600, 700), k, np.uint8) for k in range(3)]
    write_frames(tmp_path / "d", frames)
    g = open_store(ingest(tmp_path / "d", tmp_path / "s.zarr", quiet=True))
    assert g["frames"].chunks == (3, 512, 512)
    np.testing.assert_array_equal(g["frames"][:, 599, 699], [0, 1, 2])


def test_natural_sort_without_manifest(tmp_path):
    frames = [np.full((8, 9), k, np.uint8) for k in range(12)]
    write_frames(tmp_path / "d", frames)
    acq = open_dump(tmp_path / "d")
    assert [p.name for p in acq.files][:3] == ["img_0.tif", "img_1.tif", "img_2.tif"]
    assert acq.files[10].name == "img_10.tif"
    assert acq.manifest.sweep_kind == "stage" and acq.manifest.z_unit == "frame"
    assert natural_key("img_2") < natural_key("img_10")


def test_other_pictures_beside_the_frames_are_left_out(tmp_path):
    write_frames(tmp_path / "d", [np.zeros((8, 8), np.uint8)] * 3, "pcb_{:03d}.tif")
    tifffile.imwrite(tmp_path / "d" / "expected.tif", np.zeros((8, 8), np.uint8))
    acq = open_dump(tmp_path / "d")
    assert len(acq.files) == 3 and acq.skipped == ["expected.tif"]


def test_colour_frames_keep_colour_aside(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (10, 12, 3), dtype=np.uint8) for _ in range(3)]
    write_frames(tmp_path / "d", frames)
    g = open_store(ingest(tmp_path / "d", tmp_path / "s.zarr", quiet=True))
    assert g["color"].shape == (3, 10, 12, 3)
    np.testing.assert_array_equal(g["color"][1], frames[1])
    lum = np.rint(frames[1].astype(float) @ [0.299, 0.587, 0.114]).astype(np.uint8)
    np.testing.assert_array_equal(g["frames"][1], lum)


def test_imagej_multipage_tiff_takes_z_spacing(tmp_path):
    stack = np.arange(4 * 6 * 5, dtype=np.uint16).reshape(4, 6, 5)
    path = tmp_path / "stack.tif"
    tifffile.imwrite(path, stack, imagej=True, metadata={"spacing": 0.25, "unit": "micron",
                                                          "axes": "ZYX"})
    g = open_store(ingest(path, tmp_path / "s.zarr", quiet=True))
    m = g.attrs["dfd"]["manifest"]
    assert m["z_unit"] == "um"
    assert [f["stage_z"] for f in m["frames"]] == pytest.approx([0, 0.25, 0.5, 0.75])
    scale = g.attrs["ome"]["multiscales"][0]["datasets"][0]["coordinateTransformations"][0]
    assert scale["scale"][0] == pytest.approx(0.25)
    np.testing.assert_array_equal(g["frames"][...], stack)


def test_ome_multipage_tiff_takes_z_spacing(tmp_path):
    stack = np.zeros((3, 6, 5), np.uint8)
    path = tmp_path / "stack.ome.tif"
    tifffile.imwrite(path, stack, metadata={"axes": "ZYX", "PhysicalSizeZ": 2.0,
                                             "PhysicalSizeZUnit": "µm"})
    m = open_dump(path).manifest
    assert m.z_unit == "um"
    assert list(m.focus_positions()) == pytest.approx([0, 2, 4])


def test_overwrite_is_needed_to_replace(small_dump, tmp_path):
    store = ingest(small_dump, tmp_path / "s.zarr", quiet=True)
    from pipeline.errors import InputError

    with pytest.raises(InputError, match="--overwrite"):
        ingest(small_dump, store, quiet=True)
    ingest(small_dump, store, overwrite=True, quiet=True)
    assert open_store(store)["frames"].shape[0] == 9


def test_crash_mid_ingest_leaves_no_store(small_dump, tmp_path, monkeypatch):
    import pipeline.store.dump as dump_mod

    calls = {"n": 0}
    original = dump_mod.Acquisition.read_frame

    def failing(self, k):
        calls["n"] += 1
        if k == 5:
            raise RuntimeError("disk on fire")
        return original(self, k)

    monkeypatch.setattr(dump_mod.Acquisition, "read_frame", failing)
    with pytest.raises(RuntimeError):
        ingest(small_dump, tmp_path / "s.zarr", quiet=True)
    assert not (tmp_path / "s.zarr").exists()
    assert not (tmp_path / "s.zarr.partial").exists()


def test_interrupted_ingest_is_reported(tmp_path):
    from pipeline.errors import InputError

    (tmp_path / "s.zarr.partial").mkdir()
    with pytest.raises(InputError, match="interrupted"):
        open_store(tmp_path / "s.zarr")


@pytest.mark.skipif(not (SHARED_DATA / "membrane-fluorescence").exists(),
                    reason="../shared/data/real is not present")
def test_real_membrane_stack(tmp_path):
    g = open_store(ingest(SHARED_DATA / "membrane-fluorescence" / "MEMBRANE1.tif",
                          tmp_path / "m.zarr", quiet=True))
    assert g["frames"].shape == (19, 421, 407)
    m = g.attrs["dfd"]["manifest"]
    assert m["z_unit"] == "um"
    assert m["frames"][1]["stage_z"] == pytest.approx(0.278, abs=1e-3)


@pytest.mark.skipif(not (SHARED_DATA / "pcb-7").exists(),
                    reason="../shared/data/real is not present")
def test_real_pcb_folder_leaves_out_expected_jpg():
    acq = open_dump(SHARED_DATA / "pcb-7")
    assert len(acq.files) == 7 and acq.skipped == ["expected.jpg"] and acq.is_color


def test_store_arrays_open_as_plain_zarr(small_dump, tmp_path):
    store = ingest(small_dump, tmp_path / "s.zarr", quiet=True)
    g = zarr.open_group(store, mode="r")
    assert g["frames"].metadata.zarr_format == 3
