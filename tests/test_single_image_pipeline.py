"""Single photographs through the pipeline (CONTRACT §4, seed 001): simulate, ingest, depth,
eval, and the bad inputs that exit 2 with one line."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import zarr
from PIL import Image

from kernels.optics import FocusedLens
from pipeline.store.layout import open_store, stack_manifest
from pipeline.store.manifest import SingleManifest
from tests.conftest import manifest, run_cli, write_frames, write_manifest


@pytest.fixture(scope="module")
def photo(tmp_path_factory):
    """A rendered 160×120 photograph, far side, and its store after `dfd depth`."""
    root = tmp_path_factory.mktemp("single")
    dump, store = root / "dump", root / "photo.zarr"
    assert run_cli("simulate", "-q", "--kind", "single", "--out", dump, "--size", "160x120",
                   "--seed", "3") == 0
    assert run_cli("ingest", "-q", dump, store) == 0
    assert run_cli("depth", "-q", store, "--backend", "numpy") == 0
    return dump, store


def test_simulate_writes_the_truth_beside_the_photo(photo):
    dump, _ = photo
    m = manifest(dump)
    assert m["sweep"] == "single" and m["focus_side"] == "far" and len(m["frames"]) == 1
    blur, depth = np.load(dump / "ground_truth_blur.npy"), np.load(dump / "ground_truth_depth.npy")
    assert blur.shape == depth.shape == (120, 160)
    lens = FocusedLens.from_optics(**{k: m["optics"][k] for k in
                                      ("focal_length_mm", "focus_distance_mm")},
                                   f_number=m["optics"]["f_number"],
                                   pixel_size_mm=m["optics"]["pixel_size_mm"])
    np.testing.assert_allclose(blur, lens.sigma(depth), rtol=1e-5, atol=1e-5)


def test_depth_defaults_to_defocus_map_and_writes_its_arrays(photo):
    dump, store = photo
    group = open_store(store)
    assert isinstance(stack_manifest(group), SingleManifest)
    arrays = {name: np.asarray(group[name][...]) for name in
              ("blur", "blur_edges", "depth", "confidence")}
    assert all(a.shape == (120, 160) and a.dtype == np.float32 for a in arrays.values())
    assert np.isfinite(arrays["blur"]).all()
    assert np.isnan(arrays["blur_edges"]).any() and np.isfinite(arrays["blur_edges"]).any()
    assert group["depth"].attrs["dfd"]["method"] == "defocus-map"
    assert group["depth"].attrs["dfd"]["depth_unit"] == "mm"
    lens = stack_manifest(group).lens
    np.testing.assert_allclose(arrays["depth"],
                               lens.depth_from_sigma(arrays["blur"], "far"), rtol=1e-5)
    conf = arrays["confidence"]
    assert ((conf >= 0) & (conf <= 1)).all() and (conf[np.isnan(arrays["depth"])] == 0).all()


def test_eval_scores_blur(photo, capsys):
    dump, store = photo
    capsys.readouterr()
    assert run_cli("eval", store, "--gt", dump / "ground_truth_blur.npy", "--array", "blur") == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("rms", "mae", "valid_fraction", "rms_of_range", "edges_rms", "edges_mae",
                "normalized_mse", "normalized_mae"):
        assert np.isfinite(out[key]), key
    assert out["unit"] == "px" and out["valid_fraction"] == 1.0
    assert out["rms"] < 0.6 * out["truth_range"]


def test_unknown_side_gives_blur_as_depth(tmp_path):
    dump, store = tmp_path / "d", tmp_path / "s.zarr"
    assert run_cli("simulate", "-q", "--kind", "single", "--out", dump, "--size", "64x48",
                   "--focus-side", "unknown", "--planes", "2") == 0
    assert "focus_side" not in manifest(dump)
    assert run_cli("ingest", "-q", dump, store) == 0
    assert run_cli("depth", "-q", store, "--backend", "numpy") == 0
    group = open_store(store)
    assert group["depth"].attrs["dfd"]["depth_unit"] == "blur_px"
    np.testing.assert_array_equal(group["depth"][...], group["blur"][...])


@pytest.mark.parametrize("suffix", [".png", ".tif"])
def test_a_folder_with_one_image_is_a_single_photo(tmp_path, suffix):
    rng = np.random.default_rng(0)
    img = (rng.random((40, 56)) * 255).astype(np.uint8)
    folder = tmp_path / "one"
    folder.mkdir()
    if suffix == ".png":
        Image.fromarray(img).save(folder / "photo.png")
    else:
        write_frames(folder, [img], "photo{}.tif")
    store = tmp_path / "one.zarr"
    assert run_cli("ingest", "-q", folder, store) == 0
    group = open_store(store)
    m = stack_manifest(group)
    assert isinstance(m, SingleManifest) and m.depth_unit == "blur_px"
    assert run_cli("depth", "-q", store, "--backend", "numpy") == 0
    assert np.isfinite(zarr.open_group(store, mode="r")["blur"][...]).all()


def test_a_stack_frame_and_all_frames(small_dump, tmp_path):
    store = tmp_path / "stack.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store, "--method", "defocus-map", "--frame", "2",
                   "--backend", "numpy") == 0
    group = open_store(store)
    assert group["defocus_map/blur"].shape == (1, 80, 96)
    assert "depth" not in group  # the stack's depth is left to the stack methods
    assert group["defocus_map/blur"].attrs["dfd"]["parameters"]["frames"] == [2]
    assert run_cli("depth", "-q", store, "--method", "defocus-map", "--frame", "all",
                   "--backend", "numpy") == 0
    group = open_store(store)
    assert group["defocus_map/confidence"].shape == (9, 80, 96)
    one = np.asarray(group["defocus_map/blur"][2])
    assert np.isfinite(one).all()


def test_tiled_run_matches_the_whole_image_in_the_per_pixel_reach(photo, tmp_path):
    _, store = photo
    tiled = tmp_path / "tiled.zarr"
    shutil.copytree(store, tiled)
    assert run_cli("depth", "-q", tiled, "--backend", "numpy",
                   "--set", "defocus_map.whole_image_pixels=0") == 0
    a = np.asarray(open_store(store)["blur"][...])
    b = np.asarray(open_store(tiled)["blur"][...])
    assert np.isfinite(b).all()
    assert float(np.abs(a - b).mean()) < 0.5  # segments cut by blocks differ; most agree


def _fails(capsys, *args):
    capsys.readouterr()
    code = run_cli(*args)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def _single_dump(folder, **keys):
    write_frames(folder, [np.zeros((16, 16), np.uint8)], "photo{}.tif")
    write_manifest(folder, {"sweep": "single", "frames": [{"file": "photo0.tif"}], **keys})
    return folder


OPTICS = {"focal_length_mm": 50.0, "f_number": 2.8, "pixel_size_mm": 0.0059,
          "focus_distance_mm": 1500.0}


@pytest.mark.parametrize("keys, needles", [
    (dict(focus_side="sideways"), ("focus_side", "near")),
    (dict(optics={**OPTICS, "lens_radius_mm": 3.0}, focus_side="far"),
     ("optics.lens_radius_mm", "contradicts")),
    (dict(optics={**OPTICS, "image_distance_mm": 60.0}), ("optics.image_distance_mm",)),
    (dict(optics={"focal_length_mm": 50.0}, focus_side="near"),
     ("optics.focus_distance_mm", "missing")),
    (dict(optics={**OPTICS, "focus_distance_mm": 40.0}), ("focus_distance_mm", "focal")),
    (dict(optics={**OPTICS, "f_number": -2}), ("optics.f_number", "positive")),
])
def test_bad_single_manifests_exit_2(capsys, tmp_path, keys, needles):
    err = _fails(capsys, "ingest", "-q", _single_dump(tmp_path / "d", **keys), tmp_path / "s")
    for needle in needles:
        assert needle in err, err
    assert not (tmp_path / "s").exists()


def test_two_frames_in_a_single_dump_exit_2(capsys, tmp_path):
    folder = tmp_path / "d"
    write_frames(folder, [np.zeros((16, 16), np.uint8)] * 2)
    write_manifest(folder, {"sweep": "single",
                            "frames": [{"file": "img_0.tif"}, {"file": "img_1.tif"}]})
    err = _fails(capsys, "ingest", "-q", folder, tmp_path / "s")
    assert "exactly one frame" in err


def test_a_stack_where_one_image_is_needed_exits_2(capsys, small_dump, tmp_path):
    store = tmp_path / "stack.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    err = _fails(capsys, "depth", "-q", store, "--method", "defocus-map")
    assert "--frame" in err and "stack of 9 frames" in err
    err = _fails(capsys, "depth", "-q", store, "--method", "defocus-map", "--frame", "9")
    assert "--frame" in err


def test_stack_methods_refuse_a_single_photo(capsys, photo):
    _, store = photo
    err = _fails(capsys, "depth", "-q", store, "--method", "geometric")
    assert "--method" in err and "single" in err
