"""``dfd run DESCRIPTOR --out DIR`` (CONTRACT §8): outputs, skipping what did not change, and
descriptor errors that exit 2 with one line naming the file and the key."""

from __future__ import annotations

import fcntl
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import tifffile

from pipeline.errors import InputError
from pipeline.runs.dataset import LOCK, read_metrics
from pipeline.runs.descriptor import load_descriptor
from pipeline.runs.memory import PeakMemory
from pipeline.store.layout import open_store
from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
# Small previews: the renderer's cost grows with the preview's pixels, not the mesh.
FAST_MESH = "[mesh]\npreview_width = 240\npreview_height = 180\n"
RECIPE = """name = "tiny"
description = "a rendered staircase"
[source]
simulate = { scene = "staircase", texture = "gravel", size = "72x56", frames = 7 }
[steps]
run = ["ingest", "depth", "aif", "mesh", "export"]
[depth]
backend = "numpy"
[aif]
method = "pick"
""" + FAST_MESH


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def run(descriptor: Path, out: Path, *extra: str) -> dict:
    assert run_cli("run", descriptor, "--out", out, "-q", *extra) == 0
    return read_metrics(out)


@pytest.fixture(scope="module")
def first_run(tmp_path_factory) -> tuple[Path, Path]:
    """One full run of the recipe descriptor; tests copy it before changing anything."""
    root = tmp_path_factory.mktemp("run")
    desc = write(root / "tiny.toml", RECIPE)
    run(desc, root / "out")
    return desc, root / "out"


@pytest.fixture()
def copied_run(first_run, tmp_path) -> tuple[Path, Path]:
    desc, out = first_run
    shutil.copytree(out, tmp_path / "out")
    return write(tmp_path / "tiny.toml", desc.read_text()), tmp_path / "out"


def test_a_run_writes_every_output_and_metrics(first_run):
    _, out = first_run
    for name in ("depth.png", "confidence.png", "aif.png", "surface.ply", "surface.png",
                 "columns.png", "export/depth.tif", "export/confidence.tif", "run.log",
                 "dump/acquisition.json"):
        assert (out / name).is_file(), name
    m = read_metrics(out)
    assert m["last_run"]["ran"] == ["simulate", "ingest", "depth", "eval", "aif", "mesh",
                                    "export"]
    for step in m["last_run"]["ran"]:
        entry = m["steps"][step]
        # recorded, not judged: how long a step takes is for benchmarks
        assert isinstance(entry["seconds"], float) and math.isfinite(entry["seconds"])
        assert entry["peak_rss_mb"] > 50 and len(entry["key"]) == 64
    assert m["method"] == "geometric" and m["backend"] == "numpy"
    assert m["parameters"]["k"] == 2  # round(0.35 · 7)
    assert m["size"] == {"frames": [7, 56, 72], "dtype": "uint16", "color": False,
                         "megapixels": 0.004, "bytes": 7 * 56 * 72 * 2}
    figures = m["eval"]
    assert set(figures) >= {"rms", "mae", "valid_fraction"} and figures["unit"] == "mm"
    assert figures["rms_of_range"] < 0.08 and figures["valid_fraction"] > 0.9
    from PIL import Image

    depth_png = Image.open(out / "depth.png")
    assert depth_png.size[1] == 56 and depth_png.size[0] > 72  # the legend beside the map
    g = open_store(out / "store.zarr")
    np.testing.assert_array_equal(tifffile.imread(out / "export/depth.tif"), g["depth"][...])
    assert g.attrs["dfd"]["arrays"]["aif"]["method"] == "pick"


def test_a_second_run_does_no_work_and_says_so(copied_run, capsys):
    desc, out = copied_run
    store_meta = (out / "store.zarr" / "depth" / "zarr.json").stat().st_mtime_ns
    capsys.readouterr()
    assert run_cli("run", desc, "--out", out) == 0
    assert "up to date, nothing to do" in capsys.readouterr().err
    m = read_metrics(out)
    assert m["last_run"]["ran"] == [] and len(m["last_run"]["skipped"]) == 7
    assert (out / "store.zarr" / "depth" / "zarr.json").stat().st_mtime_ns == store_meta


@pytest.mark.parametrize(("change", "expected"), [
    ("[mesh]\nmax_triangles = 5000\n", ["mesh"]),
    ("[depth]\nk = 3\n", ["depth", "eval", "mesh", "export"]),
    ("[aif]\nblend_sigma = 2.0\n", ["aif", "mesh", "export"]),
    ("[schedule]\nworkers = 2\n", []),  # tiling does not change results: in no key
])
def test_a_change_reruns_exactly_the_steps_downstream_of_it(copied_run, change, expected):
    desc, out = copied_run
    text = desc.read_text()
    section = change.split("\n")[0]
    if section in text:
        text = text.replace(section + "\n", change, 1)
    else:
        text += change
    desc.write_text(text)
    assert run(desc, out)["last_run"]["ran"] == expected


def test_a_missing_output_reruns_its_step_and_force_reruns_all(copied_run):
    desc, out = copied_run
    (out / "surface.png").unlink()
    assert run(desc, out)["last_run"]["ran"] == ["mesh"]
    shutil.rmtree(out / "dump")
    assert run(desc, out)["last_run"]["ran"] == ["simulate"]  # same recipe: same store
    assert len(run(desc, out, "--force")["last_run"]["ran"]) == 7


def test_a_step_that_leaves_the_descriptor_takes_its_arrays_along(copied_run):
    desc, out = copied_run
    desc.write_text(desc.read_text().replace('"aif", ', ""))
    m = run(desc, out)
    assert m["last_run"]["ran"] == ["mesh", "export"]  # the mesh loses its aif texture
    g = open_store(out / "store.zarr")
    assert "aif" not in g and "aif" not in g.attrs["dfd"]["arrays"]
    assert not (out / "aif.png").exists() and "aif" not in m["steps"]
    assert m["steps"]["mesh"]["summary"]["texture"] != "aif"


def test_source_files_are_judged_by_content_not_time(small_dump, tmp_path):
    dump = tmp_path / "dump"
    shutil.copytree(small_dump, dump)
    desc = write(tmp_path / "d.toml", '[source]\ndump = "dump"\n[steps]\nrun = ["depth"]\n'
                                      '[depth]\nbackend = "numpy"\n')
    out = tmp_path / "out"
    assert run(desc, out)["last_run"]["ran"] == ["ingest", "depth", "eval"]
    frame = dump / "frame_004.tif"
    frame.touch()  # a new time, the same bytes
    assert run(desc, out)["last_run"]["ran"] == []
    data = tifffile.imread(frame)
    data[0, 0] ^= 1
    tifffile.imwrite(frame, data)
    bias = run(desc, out)["eval"]["bias"]
    assert read_metrics(out)["last_run"]["ran"] == ["ingest", "depth", "eval"]
    truth = np.load(dump / "ground_truth_depth.npy")
    np.save(dump / "ground_truth_depth.npy", truth + 0.001)
    m = run(desc, out)
    assert m["last_run"]["ran"] == ["eval"]
    assert m["eval"]["bias"] == pytest.approx(bias - 0.001, abs=1e-6)


def test_descriptor_from_the_contract_on_a_dump_rendered_elsewhere(small_dump, tmp_path,
                                                                   monkeypatch):
    """The CONTRACT §8 form, its path relative to the working directory as in its example."""
    monkeypatch.chdir(tmp_path)
    shutil.copytree(small_dump, tmp_path / "elsewhere" / "gradient")
    desc = write(tmp_path / "datasets" / "gradient.toml", """
name = "gradient"
description = "rendered elsewhere"
[source]
dump = "elsewhere/gradient"
[steps]
run = ["ingest", "depth", "mesh"]
[depth]
method = "geometric"
backend = "numpy"
[truth]
depth = "ground_truth_depth.npy"
""" + FAST_MESH)
    m = run(desc, tmp_path / "out")
    assert m["eval"]["valid_fraction"] > 0.9 and m["eval"]["rms_of_range"] < 0.05
    assert set(m["steps"]) == {"ingest", "depth", "eval", "mesh"}


def test_acquisition_keys_fill_what_the_dump_lacks(dump_copy, tmp_path):
    from tests.conftest import manifest, write_manifest

    stated = manifest(dump_copy)
    del stated["optics"]["pixel_size_mm"]
    write_manifest(dump_copy, stated)
    assert stated["sweep"] == "image_distance"
    desc = write(tmp_path / "d.toml", f"""
[source]
dump = "{dump_copy}"
[acquisition]
sweep = "stage"
lab_note = "bench 3"
optics = {{ pixel_size_mm = 0.01, focal_length_mm = 99.0 }}
[steps]
run = ["ingest"]
""")
    run(desc, tmp_path / "out")
    recorded = open_store(tmp_path / "out" / "store.zarr").attrs["dfd"]["manifest"]
    assert recorded["sweep"] == "image_distance"  # the dump says so: kept
    assert recorded["lab_note"] == "bench 3"  # the dump lacks it: filled
    assert recorded["optics"]["focal_length_mm"] == stated["optics"]["focal_length_mm"]
    assert recorded["optics"]["pixel_size_mm"] == 0.01
    log = (tmp_path / "out" / "run.log").read_text()
    assert "acquisition.sweep: the dump's \"image_distance\" kept" in log


def test_acquisition_keys_replace_a_derived_manifest(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "stack"
    folder.mkdir()
    for k in range(3):
        tifffile.imwrite(folder / f"img_{k}.tif", rng.integers(0, 255, (24, 20), np.uint8))
    desc = write(tmp_path / "d.toml", '[source]\ndump = "stack"\n'
                                      '[acquisition]\nz_unit = "um"\n[steps]\nrun = ["ingest"]\n')
    run(desc, tmp_path / "out")
    g = open_store(tmp_path / "out" / "store.zarr")
    assert g.attrs["dfd"]["depth_unit"] == "um"


@pytest.mark.parametrize(("text", "needles"), [
    ('[source]\ndump = "nowhere"\n', ["source.dump", "'nowhere' not found"]),
    ('[source]\n', ["source", "exactly one of dump"]),
    ('nmae = "x"\n[source]\ndump = "."\n', ["nmae", "unknown key"]),
    ('[source]\ndump = "."\nsimulat = {}\n', ["source.simulat", "unknown key"]),
    ('[source]\ndump = "."\n[steps]\nrun = ["ingest", "dept"]\n',
     ["steps.run", "unknown step 'dept'"]),
    ('[source]\ndump = "."\n[steps]\nrun = ["mesh", "depth"]\n', ["steps.run", "order"]),
    ('[source]\ndump = "."\n[steps]\nrun = ["mesh"]\n', ["steps.run", "'mesh' needs 'depth'"]),
    ('[source]\ndump = "."\n[steps]\nexport = ["depth.gif"]\n', ["steps.export", "suffix"]),
    ('[source]\ndump = "."\n[geometrik]\nwindow_radius = 3\n', ["geometrik", "unknown key"]),
    ('[source]\ndump = "."\n[geometric]\nwindow_raduis = 3\n',
     ["geometric.window_raduis", "unknown key"]),
    ('[source]\ndump = "."\n[depth]\nk = 0\n', ["depth.k", "must be >= 1"]),
    ('[source]\ndump = "."\n[geometric]\nwindow_radius = "four"\n',
     ["geometric.window_radius", "expected an integer"]),
    ('[source]\ndump = "."\n[depth]\nmethod = "stereoo"\n', ["depth.method", "unknown method"]),
    ('[source]\ndump = "."\n[aif]\nmethod = "best"\n', ["aif.method", "must be one of"]),
    ('[source]\nsimulate = { scene = "gradient", framez = 4 }\n',
     ["source.simulate.framez", "not an option"]),
    ('[source]\nsimulate = { frames = "many" }\n', ["source.simulate.frames", "integer"]),
    ('[source]\ndump = "."\n[truth]\ndepth = "gt.npy"\n', ["truth.depth", "not found"]),
    ('[source]\ndump = "."\n[acquisition]\nfocus = [1, 2]\nframes = []\n',
     ["acquisition.frames", "come from the dump"]),
    ('[source]\ndump = "."\n[steps]\npreset = "fastest"\n', ["steps.preset", "no preset"]),
    ('[source\n', ["not valid TOML"]),
])
def test_a_broken_descriptor_exits_2_with_one_line(small_dump, tmp_path, capsys, text,
                                                   needles):
    desc = tmp_path / "broken.toml"
    desc.write_text(text.replace('dump = "."', f'dump = "{small_dump}"'))
    code = run_cli("run", desc, "--out", tmp_path / "out")
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert str(desc) in err, err
    for needle in needles:
        assert needle in err, err
    assert not (tmp_path / "out" / "store.zarr").exists()


def test_a_bad_manifest_merge_names_the_descriptor(dump_copy, tmp_path, capsys):
    from tests.conftest import manifest, write_manifest

    write_manifest(dump_copy, {k: v for k, v in manifest(dump_copy).items()
                               if k != "depth_range_mm"})
    desc = write(tmp_path / "d.toml", f'[source]\ndump = "{dump_copy}"\n'
                                      '[acquisition]\ndepth_range_mm = [40.2, 39.8]\n')
    assert run_cli("run", desc, "--out", tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert f"{desc}: acquisition: depth_range_mm" in err and "inverted" in err, err


def test_a_failing_step_exits_2_naming_it_and_runs_again_next_time(copied_run, capsys):
    desc, out = copied_run
    desc.write_text(desc.read_text() + "min_confidence = 1.0\noutliers = false\n")
    capsys.readouterr()
    assert run_cli("run", desc, "--out", out, "-q") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{desc}: mesh:" in err, err
    m = read_metrics(out)
    assert m["last_run"]["status"] == "failed" and m["last_run"]["failed_step"] == "mesh"
    assert "mesh" not in m["steps"]
    desc.write_text(desc.read_text().replace("min_confidence = 1.0\n", ""))
    assert run(desc, out)["last_run"]["ran"] == ["mesh"]


def test_one_run_per_folder_at_a_time(copied_run, capsys):
    desc, out = copied_run
    with open(out / LOCK, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert run_cli("run", desc, "--out", out) == 2
    assert "another `dfd run` is writing this folder" in capsys.readouterr().err


def test_dry_run_says_what_would_run(copied_run, capsys):
    desc, out = copied_run
    desc.write_text(desc.read_text().replace("[mesh]\n", "[mesh]\nstep = 2\n"))
    capsys.readouterr()
    assert run_cli("run", desc, "--out", out, "--dry-run") == 0
    lines = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
    assert lines["mesh"].startswith("would run: its inputs or parameters changed")
    assert lines["depth"] == "up to date"


def test_peak_memory_is_per_step():
    with PeakMemory() as big:
        block = np.ones(300 * 2**20 // 8)
        block[::4096] = 2.0
    del block
    with PeakMemory() as small:
        np.ones(1000).sum()
    assert big.mb >= 300
    assert small.mb < big.mb - 200  # the kernel's high-water mark was reset between them


@pytest.mark.parametrize("path", sorted((ROOT / "datasets").rglob("*.toml")),
                         ids=lambda p: p.stem)
def test_shipped_descriptors_are_valid(path):
    if "shared/data" in path.read_text() and not (ROOT.parent / "shared" / "data").is_dir():
        pytest.skip(reason="../shared/data is not here")
    desc = load_descriptor(path)
    assert desc.name == path.stem and desc.description
    assert (desc.dump is None) != (desc.recipe is None)


def test_a_recipe_is_dfd_simulate_options_by_name():
    """Keys are the options of `dfd simulate` (parameter or long name), values of their
    types; lists for repeatable and two-value options."""
    from pipeline.runs.dataset import simulate_args
    from pipeline.runs.descriptor import check_recipe, simulate_options

    options = simulate_options()
    recipe = {"scene": "dome", "frames": 9, "shift-px": 0.5, "color": True,
              "depth_range": [39.9, 40.1]}
    if "focus_mm" in options:  # a repeatable option, where `dfd simulate` has one
        recipe["focus"] = [500, 1500]
    args = simulate_args(check_recipe(recipe, "r"))
    assert args[:8] == ["--scene", "dome", "--frames", "9", "--shift-px", "0.5", "--color",
                        "--depth-range"]
    if "focus" in recipe:
        assert args[-4:] == ["--focus", "500.0", "--focus", "1500.0"]
    with pytest.raises(InputError, match="r.depth_range"):
        check_recipe({"depth_range": 40.0}, "r")
