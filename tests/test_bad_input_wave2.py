"""Bad input, wave 2: the commands and options added since tests/test_bad_input.py (plan, fuse,
run, report, simulate --kind, the views / structured-light / single-image manifests, eval
--array and --plot). Each case exits 2 with one stderr line naming the option, field or path,
writes nothing the user owns, or (where the input is good after all) succeeds.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zarr

from tests.conftest import manifest, refuse, run_cli, write_manifest

REPO = Path(__file__).resolve().parents[1]


def _tree(path: Path) -> list[tuple[str, int]]:
    """Every entry under ``path`` with its size: to check that nothing changed."""
    return sorted((str(p.relative_to(path)), p.stat().st_size if p.is_file() else -1)
                  for p in path.rglob("*"))


# --- rendered dumps, once per session -----------------------------------------------------

@pytest.fixture(scope="session")
def kinds(tmp_path_factory):
    """Small single, views and structured-light dumps (about a second each)."""
    root = tmp_path_factory.mktemp("wave2")
    out = {}
    for kind, extra in (("single", ()), ("views", ("--focus", "1000")),
                        ("structured-light", ())):
        out[kind] = root / kind
        assert run_cli("simulate", "-q", "--kind", kind, "--size", "96x80", "--out", out[kind],
                       *extra) == 0
    return out


@pytest.fixture()
def edited(kinds, tmp_path):
    """``edited(kind, change)``: a private copy of a dump whose manifest ``change`` edits."""
    def make(kind, change):
        dump = tmp_path / kind
        shutil.copytree(kinds[kind], dump)
        m = manifest(dump)
        change(m)
        write_manifest(dump, m)
        return dump
    return make


@pytest.fixture(scope="session")
def stores(small_dump, kinds, tmp_path_factory):
    """Stores with depth: a focus stack (dff), the same dump again, and the views dump."""
    root = tmp_path_factory.mktemp("wave2-stores")
    out = {"stack": root / "stack.zarr", "stack2": root / "stack2.zarr",
           "views": root / "views.zarr"}
    for name, dump in (("stack", small_dump), ("stack2", small_dump), ("views", kinds["views"])):
        assert run_cli("ingest", "-q", dump, out[name]) == 0
        assert run_cli("depth", "-q", out[name], *(("--method", "dff") if dump == small_dump
                                                   else ())) == 0
    return out


# --- dfd plan -----------------------------------------------------------------------------

@pytest.mark.parametrize("args, needle", [
    (("--near", "1e-300", "--far", "500"), "--near"),
    (("--near", "500", "--far", "600", "--coc-px", "0"), "--coc-px"),
    (("--near", "500", "--far", "600", "--coc-um", "-1"), "--coc-um"),
    (("--near", "500", "--far", "600", "--coc-px", "1e9"), "--coc-px"),
    (("--near", "500", "--far", "600", "--overlap", "1"), "--overlap"),
    (("--near", "500", "--far", "600", "--f-number", "0"), "--f-number"),
    (("--near", "500", "--far", "600", "--f-number", "nan"), "--f-number"),
])
def test_plan_errors_name_the_option(capsys, args, needle):
    refuse(capsys, "plan", "-q", *args, needles=(needle,))


@pytest.mark.parametrize("far", ["1e20", "1e300"])
def test_plan_far_beyond_where_depth_matters_is_infinity(capsys, far):
    """Far so far that 1/D vanishes beside 1/F: as --far inf (was exit 2 naming frames[1])."""
    assert run_cli("plan", "-q", "--near", "500", "--far", far) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["covers_mm"][0] == 500.0 and out["covers_mm"][1] is None
    assert out["dfd_sweeps"] == []


# --- dfd fuse, and every store or dump writer ---------------------------------------------

def test_fuse_of_one_scene_still_works(stores, tmp_path):
    assert run_cli("fuse", "-q", stores["stack"], stores["stack2"],
                   "--out", tmp_path / "f.zarr") == 0


@pytest.mark.parametrize("command", ["ingest", "simulate", "simulate-views", "fuse"])
def test_an_output_folder_under_a_file(capsys, small_dump, stores, tmp_path, command):
    (tmp_path / "file").write_text("mine")
    out = tmp_path / "file" / "x"
    args = {"ingest": ("ingest", "-q", small_dump, out),
            "simulate": ("simulate", "-q", "--size", "32x32", "--frames", "3", "--out", out),
            "simulate-views": ("simulate", "-q", "--kind", "views", "--size", "32x32",
                               "--out", out),
            "fuse": ("fuse", "-q", stores["stack"], stores["stack2"], "--out", out)}[command]
    refuse(capsys, *args, needles=("is a file, not a folder",))
    assert (tmp_path / "file").read_text() == "mine"


# --- dfd run ------------------------------------------------------------------------------

@pytest.fixture()
def descriptor(dump_copy, tmp_path):
    path = tmp_path / "d.toml"
    path.write_text(f'[source]\ndump = "{dump_copy}"\n[steps]\nrun = ["ingest"]\n')
    return path


@pytest.mark.parametrize("target", ["the dump", "inside the dump", "around the dump",
                                    "a folder of mine", "a file", "under a file", "a store",
                                    "a link"])
def test_run_out_never_writes_into_what_is_not_a_run_folder(capsys, descriptor, dump_copy,
                                                            small_dump, tmp_path, target):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    (tmp_path / "file").write_text("keep")
    store = tmp_path / "s.zarr"
    assert run_cli("ingest", "-q", small_dump, store) == 0
    (tmp_path / "link").symlink_to(mine)
    out = {"the dump": dump_copy, "inside the dump": dump_copy / "run",
           "around the dump": tmp_path, "a folder of mine": mine, "a file": tmp_path / "file",
           "under a file": tmp_path / "file" / "run", "a store": store,
           "a link": tmp_path / "link"}[target]
    before = {p: _tree(p) for p in (dump_copy, mine, store)}
    refuse(capsys, "run", "-q", descriptor, "--out", out, needles=("--out",))
    refuse(capsys, "run", "--dry-run", descriptor, "--out", out, needles=("--out",))
    assert {p: _tree(p) for p in (dump_copy, mine, store)} == before
    assert (tmp_path / "file").read_text() == "keep"


def test_run_into_an_empty_folder_and_again(descriptor, tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    assert run_cli("run", "-q", descriptor, "--out", out) == 0
    assert run_cli("run", "-q", descriptor, "--out", out) == 0


@pytest.mark.parametrize("what, needle", [("binary", "not UTF-8"), ("folder", "directory"),
                                          ("huge", "MiB")])
def test_run_descriptor_that_is_no_toml_text(capsys, tmp_path, what, needle):
    path = tmp_path / "d.toml"
    if what == "binary":
        path.write_bytes(b"\xff\xfe name = 1")
    elif what == "folder":
        path.mkdir()
    else:
        with open(path, "wb") as f:
            f.truncate(2 << 20)  # sparse: two MiB of NUL bytes
    refuse(capsys, "run", "-q", path, "--out", tmp_path / "out", needles=(needle,))
    assert not (tmp_path / "out").exists()


def test_a_binary_config_file(capsys, stores, tmp_path):
    (tmp_path / "c.toml").write_bytes(b"\x80\x81")
    refuse(capsys, "depth", "-q", stores["stack"], "--config", tmp_path / "c.toml",
          needles=("c.toml", "not UTF-8"))


# --- dfd report ---------------------------------------------------------------------------

@pytest.mark.parametrize("record", [b"[]", b"\xff\xfe", b'"text"', b'{"format": "dfd-run/1", '
                                    b'"steps": 3, "last_run": "x"}',
                                    b'{"format": "dfd-run/1", "eval": [1]}'])
def test_report_over_a_damaged_metrics_file(capsys, tmp_path, record):
    datasets, out = tmp_path / "datasets", tmp_path / "out"
    datasets.mkdir()
    (datasets / "a.toml").write_text('[source]\nsimulate = { size = "32x32", frames = 3 }\n')
    (out / "a").mkdir(parents=True)
    (out / "a" / "metrics.json").write_bytes(record)
    assert run_cli("report", "--datasets", datasets, "--out", out) == 0, capsys.readouterr().err
    assert run_cli("report", "--datasets", datasets, "--out", out, "--last-runs") == 0
    assert "never run: a" in capsys.readouterr().err


# --- dfd eval -----------------------------------------------------------------------------

def test_eval_plot_never_overwrites_the_ground_truth(capsys, stores, small_dump, tmp_path):
    gt = tmp_path / "gt.npy"
    shutil.copy(small_dump / "ground_truth_depth.npy", gt)
    before = gt.read_bytes()
    refuse(capsys, "eval", stores["stack"], "--gt", gt, "--plot", gt, needles=("--plot",))
    link = tmp_path / "plot.png"
    link.symlink_to(gt)
    refuse(capsys, "eval", stores["stack"], "--gt", gt, "--plot", link, needles=("--plot",))
    assert gt.read_bytes() == before


@pytest.mark.parametrize("name", ["frames"])
def test_eval_of_an_array_that_is_no_map(capsys, stores, small_dump, name):
    refuse(capsys, "eval", stores["stack"], "--gt", small_dump / "ground_truth_depth.npy",
          "--array", name, needles=("--array", name, "3-D"))


# --- dfd simulate --kind ------------------------------------------------------------------

@pytest.mark.parametrize("args, needle", [
    (("--kind", "views", "--baseline", "inf"), "--baseline"),
    (("--kind", "views", "--focus", "nan"), "--focus"),
    (("--kind", "views", "--focus", "5"), "--focus"),
    (("--kind", "views", "--zero-disparity", "nan"), "--zero-disparity"),
    (("--kind", "views", "--zero-disparity", "1e9"), "--zero-disparity"),
    (("--kind", "views", "--depth-range", "500", "inf"), "--depth-range"),
    (("--kind", "views", "--depth-range", "500", "520"), "--depth-range"),
    (("--kind", "views", "--optics", "demo"), "--optics"),
    (("--kind", "views", "--seed", "-1"), "--seed"),
    (("--kind", "single", "--blurry-texture", "inf"), "--blurry-texture"),
    (("--kind", "single", "--soft-edge", "inf"), "--soft-edge"),
    (("--kind", "single", "--size", "100000x100000"), "--size"),
    (("--size", "100000x100000"), "--size"),
    (("--kind", "structured-light", "--seed", "-3"), "--seed"),
])
def test_simulate_refuses(capsys, tmp_path, args, needle):
    refuse(capsys, "simulate", "-q", "--size", "48x40", "--out", tmp_path / "d", *args,
          needles=(needle,))
    assert not (tmp_path / "d").exists()


def test_a_views_group_focused_at_infinity_is_ingested(tmp_path):
    """The planned single group of a small views dump focuses at infinity: the manifest
    says null (it said Infinity, not JSON, and ingest refused the dump simulate wrote)."""
    dump = tmp_path / "v"
    assert run_cli("simulate", "-q", "--kind", "views", "--size", "96x80", "--out", dump) == 0
    json.loads((dump / "acquisition.json").read_text(), parse_constant=pytest.fail)
    assert run_cli("ingest", "-q", dump, tmp_path / "v.zarr") == 0


# --- views, structured-light and single-image manifests -----------------------------------

def _ingest_fails(capsys, dump, tmp_path, *needles):
    store = tmp_path / "out.zarr"
    refuse(capsys, "ingest", "-q", dump, store, needles=needles)
    assert not store.exists() and not (tmp_path / "out.zarr.partial").exists()


def _set(*path_value):
    *path, value = path_value

    def change(m):
        target = m
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return change


@pytest.mark.parametrize("kind, change, needles", [
    ("views", _set("groups", {"id": 0}), ("groups", "list")),
    ("views", _set("groups", [{"id": 7, "focus_distance_mm": 900.0}]), ("groups[0].id", "7")),
    ("views", _set("groups", [{"id": 0, "focus_distance_mm": 900.0},
                              {"id": 0, "focus_distance_mm": 1900.0}]), ("groups[1].id",)),
    ("views", _set("groups", [{"id": True}]), ("groups[0].id",)),
    ("structured-light", lambda m: m.update(dark=m["flat"]), ("dark", "flat")),
    ("structured-light", lambda m: m.update(flat=m["frames"][0]["file"]),
     ("flat", "frames[0].file")),
    ("structured-light", lambda m: m.update(dark="./" + m["calibration"][0]["file"]),
     ("dark", "calibration[0].file")),
    ("single", _set("depth_range_mm", [100.0, 200.0]), ("depth_range_mm", "far")),
    ("single", lambda m: m.update(depth_range_mm=[2000.0, 5000.0], focus_side="near"),
     ("depth_range_mm", "near")),
    ("single", _set("optics", "lens_radius_mm", 3.0), ("acquisition.json",
                                                       "optics.lens_radius_mm")),
    ("single", _set("optics", "focus_distance_mm", 30.0), ("acquisition.json",
                                                           "optics.focus_distance_mm")),
])
def test_manifest_refused(capsys, edited, tmp_path, kind, change, needles):
    _ingest_fails(capsys, edited(kind, change), tmp_path, *needles)


@pytest.mark.parametrize("kind, change", [
    ("views", _set("groups", [{"id": 0, "focus_distance_mm": None}])),
    ("single", _set("depth_range_mm", [1500.0, 5000.0])),
    ("single", lambda m: m.update(depth_range_mm=[200.0, 1500.0], focus_side="near")),
])
def test_manifest_accepted(edited, tmp_path, kind, change):
    assert run_cli("ingest", "-q", edited(kind, change), tmp_path / "ok.zarr") == 0


def test_a_disparity_range_beyond_the_image_is_refused(edited, tmp_path):
    """It crashed the stereo kernel (a segfault): run in a child process."""
    dump = edited("views", _set("disparity_range_px", [0, 100000]))
    store = tmp_path / "v.zarr"
    assert run_cli("ingest", "-q", dump, store) == 0
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for args in ((), ("--disparity-range", "0", "5000")):
        r = subprocess.run([sys.executable, "-m", "pipeline.cli", "depth", "-q", str(store),
                            *args], capture_output=True, text=True, env=env, timeout=120)
        err = r.stderr.strip()
        assert r.returncode == 2, err
        assert len(err.splitlines()) == 1 and "disparit" in err, err


# --- dfd depth --frame --------------------------------------------------------------------

@pytest.mark.parametrize("frame", ["٣", "²"])
def test_frame_takes_ascii_digits(capsys, stores, frame):
    refuse(capsys, "depth", "-q", stores["stack"], "--method", "defocus-map", "--frame", frame,
          needles=("--frame",))


def test_a_frame_for_a_method_that_uses_the_whole_stack_is_refused(small_dump, tmp_path, capsys):
    """``--frame`` selects defocus-map's frame; with geometric it used to be ignored (exit 0)."""
    from pipeline.store.ingest import ingest

    store = ingest(small_dump, tmp_path / "s.zarr", quiet=True)
    assert run_cli("depth", "-q", store, "--method", "geometric", "--frame", "2") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--frame" in err[0] and "geometric" in err[0]
    assert "depth" not in zarr.open_group(store, mode="r")


def test_stripes_wider_than_the_frames_are_refused_naming_the_period(edited, tmp_path,
                                                                      capsys):
    """A period no image can hold two of: refused at `dfd depth`, naming projector.period_px
    (it failed later, at the calibration, without naming the field)."""
    dump = edited("structured-light", _set("projector", "period_px", 60.0))
    store = tmp_path / "sl.zarr"
    assert run_cli("ingest", "-q", dump, store) == 0  # 60 px is a valid period in itself
    refuse(capsys, "depth", "-q", store, needles=("projector.period_px", "96 px"))
