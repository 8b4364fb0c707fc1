"""Each bad input exits 2 with one stderr line naming the file or field, and writes no store."""

from __future__ import annotations

import math

import numpy as np
import pytest
import tifffile

from tests.conftest import (
    gpu_present,
    manifest,
    refuse,
    run_cli,
    write_frames,
    write_manifest,
)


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


# --- paths that leave the dump, and manifests that are not manifests -----------------------

def _frames_named(dump, names):
    m = manifest(dump)
    for fr, name in zip(m["frames"], names, strict=False):
        fr["file"] = name
    write_manifest(dump, m)


@pytest.mark.parametrize("how", ["dotdot", "absolute", "symlink"])
def test_frames_outside_the_dump_are_refused(capsys, dump_copy, tmp_path, how):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (dump_copy / "frame_002.tif").rename(outside / "x.tif")
    name = {"dotdot": "../elsewhere/x.tif", "absolute": str(outside / "x.tif"),
            "symlink": "frame_002.tif"}[how]
    if how == "symlink":
        (dump_copy / "frame_002.tif").symlink_to(outside / "x.tif")
    m = manifest(dump_copy)
    m["frames"][2]["file"] = name
    write_manifest(dump_copy, m)
    err = _ingest_fails(capsys, dump_copy, tmp_path, "frames[2].file",
                        "--allow-outside-dump")
    assert "outside the dump" in err or "absolute path" in err
    store = tmp_path / "allowed.zarr"
    assert run_cli("ingest", "-q", "--allow-outside-dump", dump_copy, store) == 0


def test_a_symlink_inside_the_dump_is_fine(dump_copy, tmp_path):
    (dump_copy / "frame_002.tif").rename(dump_copy / "real.tif")
    (dump_copy / "frame_002.tif").symlink_to("real.tif")
    assert run_cli("ingest", "-q", dump_copy, tmp_path / "s.zarr") == 0


def test_a_symlink_out_of_a_plain_folder_is_refused(capsys, tmp_path):
    write_frames(tmp_path / "d", [np.zeros((8, 8), np.uint8)] * 2)
    write_frames(tmp_path / "o", [np.zeros((8, 8), np.uint8)])
    (tmp_path / "d" / "img_2.tif").symlink_to(tmp_path / "o" / "img_0.tif")
    _ingest_fails(capsys, tmp_path / "d", tmp_path, "img_2.tif", "outside the dump")


@pytest.mark.parametrize("tile", ["0", "-5", "x"])
def test_bad_tile(capsys, small_dump, tmp_path, tile):
    code = run_cli("ingest", "-q", small_dump, tmp_path / "out.zarr", "--tile", tile)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "--tile" in err, err
    assert not list(tmp_path.iterdir())


def test_manifest_nested_too_deep(capsys, dump_copy, tmp_path):
    (dump_copy / "acquisition.json").write_text("[" * 100_000 + "]" * 100_000)
    _ingest_fails(capsys, dump_copy, tmp_path, "acquisition.json", "nested")
    deep = {"frames": [], "x": {}}
    node = deep["x"]
    for _ in range(500):  # deep enough to trouble copies, shallow enough for json
        node["y"] = {}
        node = node["y"]
    (dump_copy / "acquisition.json").write_text(__import__("json").dumps(deep))
    _ingest_fails(capsys, dump_copy, tmp_path, "acquisition.json", "nested")


@pytest.mark.parametrize("what", ["/dev/zero", "fifo", "sparse"])
def test_manifest_that_is_no_file_or_huge(capsys, dump_copy, tmp_path, what):
    import os

    path = dump_copy / "acquisition.json"
    path.unlink()
    if what == "/dev/zero":
        path.symlink_to("/dev/zero")
    elif what == "fifo":
        os.mkfifo(path)
    else:
        with open(path, "wb") as f:
            f.truncate(65 * 2**20)  # 65 MiB of nothing, no disk used
    needle = "MiB" if what == "sparse" else "not a regular file"
    _ingest_fails(capsys, dump_copy, tmp_path, "acquisition.json", needle)


def test_frame_name_too_long(capsys, dump_copy, tmp_path):
    m = manifest(dump_copy)
    m["frames"][1]["file"] = "f" * 300 + ".tif"
    write_manifest(dump_copy, m)
    _ingest_fails(capsys, dump_copy, tmp_path, "frames[1].file", "too long")


def test_tiff_declaring_a_huge_image_is_refused_before_decoding(capsys, tmp_path):
    """A small file (about 0.3 MB of compressed tiles) that declares 16384 × 16384 px."""
    import zlib

    d = tmp_path / "d"
    d.mkdir()
    tile = zlib.compress(bytes(1024 * 1024))
    for k in range(2):
        tifffile.imwrite(d / f"img_{k}.tif", iter([tile] * 256), shape=(16384, 16384),
                         dtype=np.uint8, tile=(1024, 1024), compression="zlib")
    assert (d / "img_0.tif").stat().st_size < 2**20
    _ingest_fails(capsys, d, tmp_path, "img_0.tif", "16384×16384", "at most")


def test_truncated_multipage_tiff_says_so_and_nothing_else(capfd, tmp_path):
    stack = np.random.default_rng(0).integers(0, 65535, (6, 32, 24), dtype=np.uint16)
    path = tmp_path / "stack.tif"
    tifffile.imwrite(path, stack, imagej=True, metadata={"axes": "ZYX"})
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    code = run_cli("ingest", "-q", path, tmp_path / "out.zarr")
    err = capfd.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "truncated" in err and "one image" not in err, err


# --- readers: ground truth, array names, output paths ---------------------------------------

@pytest.fixture(scope="module")
def depth_store(small_dump, tmp_path_factory):
    store = tmp_path_factory.mktemp("bad-readers") / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store, "--method", "dff") == 0
    return store


def test_ground_truth_that_is_not_a_depth_map(capsys, depth_store, tmp_path):
    np.savez(tmp_path / "x.npz", depth=np.zeros((80, 96)))
    refuse(capsys, "eval", depth_store, "--gt", tmp_path / "x.npz", needles=("x.npz", ".npz"))
    np.save(tmp_path / "s.npy", np.full((80, 96), "deep"))
    refuse(capsys, "eval", depth_store, "--gt", tmp_path / "s.npy", needles=("s.npy", "numbers"))
    np.save(tmp_path / "o.npy", np.array([{"a": 1}], dtype=object))
    refuse(capsys, "eval", depth_store, "--gt", tmp_path / "o.npy", needles=("o.npy",))
    refuse(capsys, "eval", depth_store, "--gt", tmp_path, needles=("directory",))


def test_eval_with_nothing_to_measure_prints_null(capsys, small_dump, tmp_path):
    import json

    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    assert run_cli("depth", "-q", store, "--method", "dff") == 0
    capsys.readouterr()
    np.save(tmp_path / "nan.npy", np.full((80, 96), np.nan))
    assert run_cli("eval", store, "--gt", tmp_path / "nan.npy") == 0
    out = capsys.readouterr().out
    metrics = json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    assert metrics["rms"] is None and metrics["valid_fraction"] == 0


@pytest.mark.parametrize("name", ["../x/frames", "/frames", "_staging/lock", "pairs//depth",
                                  "..", ""])
def test_export_array_names_stay_in_the_store(capsys, depth_store, tmp_path, name):
    refuse(capsys, "export", depth_store, "--array", name, "--out", tmp_path / "x.npy")
    assert not list(tmp_path.iterdir())


def test_outputs_that_name_a_directory(capsys, depth_store, tmp_path):
    (tmp_path / "taken.npy").mkdir()
    refuse(capsys, "export", depth_store, "--out", tmp_path / "taken.npy",
          needles=("taken.npy", "directory"))
    (tmp_path / "taken.ply").mkdir()
    refuse(capsys, "mesh", depth_store, "--out", tmp_path / "taken.ply",
          needles=("taken.ply", "directory"))
    (tmp_path / "plot.png").mkdir()
    refuse(capsys, "eval", depth_store, "--gt", tmp_path / "none.npy", "--plot",
          tmp_path / "plot.png", needles=("plot.png", "directory"))


def test_export_into_a_folder_that_cannot_be_written(capsys, depth_store, tmp_path, monkeypatch):
    """An OS error while writing (here: permission) names the output, not a temporary file."""
    def denied(path, *a, **k):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(np, "save", denied)
    err = refuse(capsys, "export", depth_store, "--out", tmp_path / "d.npy",
                needles=("d.npy", "permission denied"))
    assert ".partial" not in err.split(":")[2]
    assert not list(tmp_path.iterdir())


# --- stacks too small for the method ----------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    stores = {}
    for h, w in ((1, 1), (4, 4)):
        write_frames(root / f"d{h}x{w}", [np.random.default_rng(k).integers(
            0, 255, (h, w), dtype=np.uint8) for k in range(5)])
        stores[h, w] = root / f"s{h}x{w}.zarr"
        assert run_cli("ingest", "-q", root / f"d{h}x{w}", stores[h, w]) == 0
    return stores


@pytest.mark.parametrize("shape, args", [
    ((1, 1), ("depth", "--method", "dff")),
    ((1, 1), ("depth", "--method", "geometric")),  # calibrates the blur slope by focus
    ((1, 1), ("aif", "--method", "pick")),
    ((4, 4), ("register",)),
])
def test_frames_too_small_for_the_method(capsys, tiny_stores, shape, args):
    store = tiny_stores[shape]
    refuse(capsys, args[0], "-q", store, *args[1:], needles=("frames", "px"))


# --- options (some fixed with the typed configuration; kept here as they must stay) ----------

@pytest.mark.parametrize("args, needle", [
    (("--k", "0"), "--k"),
    (("--threads", "-3"), "--threads"),
    (("--workers", "0"), "--workers"),
    (("--set", "mrf.tile_halo=abc"), "mrf.tile_halo"),
    (("--depth-range", "-50", "-40"), "--depth-range"),
    (("--depth-range", "10", "20"), "focal length"),  # f = 25 mm
    (("--set", "depth.colour=1"), "depth.colour"),
    (("--set", "deptth.k=1"), "deptth"),
    (("--backend", "cuda"), "--backend"),
])
def test_options_refused(capsys, small_dump, tmp_path, args, needle):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    refuse(capsys, "depth", "-q", store, *args, needles=(needle,))
    assert not (store / "depth").exists()


def test_unknown_key_in_a_config_file(capsys, small_dump, tmp_path):
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    (tmp_path / "my.toml").write_text("[geometric]\nwindow_radus = 3\n")
    refuse(capsys, "depth", "-q", store, "--config", tmp_path / "my.toml",
          needles=("my.toml", "window_radus"))


@pytest.mark.skipif(gpu_present(), reason="a GPU is here")
@pytest.mark.parametrize("backend", ["auto", "numpy", "taichi", "opencl"])
def test_gpu_asked_for_and_missing(small_dump, tmp_path, backend):
    """In a process of its own: the backends' own start-up messages count too."""
    import subprocess
    import sys

    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "depth", "-q", str(store),
                           "--backend", backend, "--device", "gpu"], capture_output=True,
                          text=True, timeout=300)
    err = proc.stderr.strip()
    assert proc.returncode == 2 and len(err.splitlines()) == 1 and "--device" in err, err


def test_errors_name_what_the_user_typed(capsys, small_dump, tmp_path, monkeypatch):
    """A backend chosen by DFD_BACKEND that cannot start is reported as DFD_BACKEND."""
    import pipeline.stages.depth as depth_stage
    from kernels.runtime import BackendUnavailable

    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0

    def unavailable(spec):
        raise BackendUnavailable(f"{spec.name} cannot start here")

    monkeypatch.setattr(depth_stage, "get_backend", unavailable)
    monkeypatch.setenv("DFD_BACKEND", "taichi")
    refuse(capsys, "depth", "-q", store, needles=("DFD_BACKEND (depth.backend)",))
    refuse(capsys, "depth", "-q", store, "--backend", "opencl",
          needles=("--backend (depth.backend)",))
    refuse(capsys, "depth", "-q", store, "--set", "depth.device=gpu",
          needles=("--set depth.device",))
    monkeypatch.delenv("DFD_BACKEND")
    refuse(capsys, "depth", "-q", store, "--config", "nosuch", needles=("--config",))


def test_outputs_inside_the_store_are_refused(capsys, depth_store, tmp_path):
    before = sorted(p.relative_to(depth_store) for p in depth_store.rglob("*"))
    refuse(capsys, "export", depth_store, "--out", depth_store / "depth" / "c" / "0" / "0.npy",
          needles=("inside the store",))
    refuse(capsys, "mesh", depth_store, "--out", depth_store / "m.ply",
          needles=("inside the store",))
    assert sorted(p.relative_to(depth_store) for p in depth_store.rglob("*")) == before
