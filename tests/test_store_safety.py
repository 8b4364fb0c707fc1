"""Nothing a user owns is destroyed, one writer at a time, and a store never mixes two runs.

The kill -9 at every commit point is in test_faults.py; here are the mechanisms one by one:
what ``--overwrite`` may replace, the writer lock, the repair of an interrupted replacement, a
full disk, workers that outlive their run, ``--resume`` on a damaged run, and readers that
check each array against the store's record.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from pipeline.store.ingest import ingest
from pipeline.store.layout import OutputSpec, StagedOutputs, open_store
from pipeline.store.lock import WriterGone
from tests.conftest import assert_no_unfinished_runs, refuse, run_cli, staged_tiles


def _tree(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture()
def workspace(small_dump, tmp_path):
    """``P/dump`` (a copy of the small dump), ``P/s.zarr`` (its store) and a user's folder."""
    shutil.copytree(small_dump, tmp_path / "dump")
    ingest(tmp_path / "dump", tmp_path / "s.zarr", quiet=True)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "f").write_text("hi")
    (tmp_path / "notes.txt").write_text("keep me")
    return tmp_path


# --- what --overwrite may replace -----------------------------------------------------------

@pytest.mark.parametrize("target, needle", [
    ("dump", "contains the input"),            # dfd ingest D D --overwrite
    (".", "contains the input"),               # dfd ingest P/dump P --overwrite
    ("dump/sub.zarr", "lies inside the input"),
    ("mine", "not a dfd store"),               # a folder of the user's
    ("notes.txt", "is a file"),
])
def test_overwrite_never_touches_what_is_not_a_store(workspace, capsys, target, needle):
    before = _tree(workspace)
    refuse(capsys, "ingest", "-q", workspace / "dump", workspace / target, "--overwrite",
           needles=(needle,))
    assert _tree(workspace) == before


def test_overwrite_refuses_a_link_and_without_the_flag_anything(workspace, capsys):
    (workspace / "link.zarr").symlink_to(workspace / "s.zarr")
    before = _tree(workspace)
    refuse(capsys, "ingest", "-q", workspace / "dump", workspace / "link.zarr", "--overwrite",
           needles=("symbolic link",))
    refuse(capsys, "ingest", "-q", workspace / "dump", workspace / "mine",
           needles=("not a dfd store",))
    refuse(capsys, "ingest", "-q", workspace / "dump", workspace / "s.zarr",
           needles=("--overwrite",))
    assert _tree(workspace) == before
    (workspace / "empty").mkdir()  # an empty folder holds nothing to lose
    assert run_cli("ingest", "-q", workspace / "dump", workspace / "empty") == 0
    assert run_cli("ingest", "-q", workspace / "dump", workspace / "s.zarr", "--overwrite") == 0
    assert _tree(workspace / "mine") == {"f": hashlib.sha1(b"hi").hexdigest()}


def test_simulate_overwrite_replaces_only_a_rendered_dump(tmp_path, capsys):
    args = ("simulate", "-q", "--size", "24x16", "--frames", "3")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "f").write_text("hi")
    texture = tmp_path / "out" / "texture.png"
    before = _tree(tmp_path)
    refuse(capsys, *args, "--out", tmp_path / "mine", "--overwrite",
           needles=("not a dump written by dfd simulate",))
    assert run_cli(*args, "--out", tmp_path / "out") == 0
    assert run_cli(*args, "--out", tmp_path / "out", "--overwrite", "--seed", "3") == 0
    from PIL import Image

    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(texture)
    refuse(capsys, *args, "--out", tmp_path / "out", "--overwrite", "--texture", texture,
           needles=("contains the input",))
    assert texture.exists()
    assert {k: v for k, v in _tree(tmp_path).items() if k.startswith("mine")} == before


# --- one writer per store -----------------------------------------------------------------

HOLD = """
import sys, time
from pathlib import Path
from pipeline.store.layout import STORE, writing
from pipeline.store.replacement import FolderWriter
if sys.argv[2] == "new":
    FolderWriter(Path(sys.argv[1]), STORE, False, "dfd ingest")
    print("locked", flush=True)
    time.sleep(600)
with writing(sys.argv[1], sys.argv[2]):
    print("locked", flush=True)
    time.sleep(600)
"""


class Holder:
    """Another process that writes ``store`` (holds its lock) until stopped."""

    def __init__(self, store: Path, command: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", HOLD, str(store), command],
                                     stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "locked"

    def __enter__(self) -> Holder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.proc.kill()
        self.proc.wait()


def test_a_second_writer_exits_2_naming_the_first(workspace, capsys):
    store, dump = workspace / "s.zarr", workspace / "dump"
    with Holder(store, "dfd depth") as holder:
        before = _tree(store)
        named = ("`dfd depth`", f"pid {holder.proc.pid}")
        refuse(capsys, "ingest", "-q", dump, store, "--overwrite", needles=named)
        refuse(capsys, "depth", "-q", store, "--method", "dff", needles=named)
        refuse(capsys, "aif", "-q", store, needles=named)
        refuse(capsys, "register", "-q", store, needles=named)
        assert _tree(store) == before
        # readers need no lock
        assert run_cli("export", store, "--array", "frames", "--out", workspace / "f.npy") == 0
        capsys.readouterr()
    with Holder(store, "dfd ingest"):
        refuse(capsys, "depth", "-q", store, "--method", "dff", needles=("`dfd ingest`",))
    assert run_cli("depth", "-q", store, "--method", "dff") == 0


def test_two_ingests_into_one_new_store(workspace, capsys):
    new = workspace / "new.zarr"
    with Holder(new, "new"):
        partial = _tree(workspace / "new.zarr.partial")
        refuse(capsys, "ingest", "-q", workspace / "dump", new, needles=("`dfd ingest`",))
        assert _tree(workspace / "new.zarr.partial") == partial
    # the holder died: its partial store is stale and the next ingest replaces it
    assert run_cli("ingest", "-q", workspace / "dump", new) == 0
    assert not (workspace / "new.zarr.partial").exists()


# --- an ingest --overwrite killed between its two renames -----------------------------------

def _frames_of(store: Path) -> np.ndarray:
    return open_store(store)["frames"][...]


def test_a_kill_between_the_renames_is_repaired_on_open(workspace, small_dump, capsys):
    store = workspace / "s.zarr"
    old_frames = _frames_of(store)
    # killed after S → S.old-…, with the new store not finished: the old one comes back
    os.rename(store, workspace / "s.zarr.old-0123abcd")
    (workspace / "s.zarr.partial").mkdir()
    np.testing.assert_array_equal(_frames_of(store), old_frames)
    assert "restored" in capsys.readouterr().err
    # killed after S → S.old-…, the new store complete: it is moved into place
    shutil.copytree(store, workspace / "s.zarr.partial", dirs_exist_ok=True)
    os.rename(store, workspace / "s.zarr.old-4567cdef")
    open_store(store)
    assert "finished an interrupted replacement" in capsys.readouterr().err
    assert sorted(p.name for p in workspace.iterdir() if p.name.startswith("s.zarr")) == [
        "s.zarr"]
    # killed while the old copy was being removed: removed on the next open
    shutil.copytree(store, workspace / "s.zarr.old-89abcdef")
    (workspace / "s.zarr.old-89abcdef" / "zarr.json").unlink()
    open_store(store)
    assert not (workspace / "s.zarr.old-89abcdef").exists()


# --- a full disk ----------------------------------------------------------------------------

def test_a_full_disk_during_ingest_leaves_nothing(small_dump, tmp_path, capsys, monkeypatch):
    """One chunk write fails with ENOSPC while others are still in flight: the clean-up must
    wait for them, or they recreate the folder it just removed."""
    import zarr.storage._local as local

    real_put, calls = local._put, {"n": 0}

    def put(path, value, exclusive=False):
        if "s.zarr.partial" in str(path) and "/c/" in str(path):
            calls["n"] += 1
            if calls["n"] == 3:
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
            time.sleep(0.2)
        return real_put(path, value, exclusive)

    monkeypatch.setattr(local, "_put", put)
    err = refuse(capsys, "ingest", "-q", small_dump, tmp_path / "s.zarr", "--tile", "16",
                 needles=("s.zarr", "disk full", "nothing was written"))
    assert "No space" not in err
    time.sleep(0.5)  # anything still in flight would land by now
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def _namespace_tmpfs_works() -> bool:
    if not shutil.which("unshare"):
        return False
    probe = subprocess.run(["unshare", "-rm", "sh", "-c",
                            "mount -t tmpfs -o size=64k tmpfs /mnt && echo ok"],
                           capture_output=True, text=True)
    return probe.stdout.strip() == "ok"


@pytest.mark.skipif(not _namespace_tmpfs_works(), reason="cannot mount a tmpfs in a user "
                                                         "namespace here")
@pytest.mark.parametrize("mount, command, needle", [
    ("size=192k", "ingest -q {dump} /mnt/s.zarr", "disk full"),
    ("ro", "export {store} --array frames --out /mnt/f.npy", "read-only file system"),
    ("ro", "ingest -q {dump} /mnt/s.zarr", "read-only file system"),
])
def test_a_real_full_disk_or_read_only_folder(small_dump, tmp_path, mount, command, needle):
    """The same on a real file system: a small or read-only tmpfs, in a mount namespace."""
    store = ingest(small_dump, tmp_path / "s.zarr", quiet=True)
    cli = f"{sys.executable} -m pipeline.cli " + command.format(dump=small_dump, store=store)
    script = (f"mount -t tmpfs -o {mount} tmpfs /mnt && cd {Path.cwd()} && "
              f"{cli}; echo rc=$?; ls -A /mnt")
    proc = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True,
                          text=True, timeout=120)
    err = proc.stderr.strip()
    assert proc.stdout.split() == ["rc=2"], (proc.stdout, err)  # and /mnt is empty
    assert len(err.splitlines()) == 1 and needle in err, err


# --- workers that outlive their run ---------------------------------------------------------

def test_a_worker_whose_run_ended_writes_nothing(workspace):
    store = workspace / "s.zarr"
    staged = StagedOutputs(store, "probe", [OutputSpec("x", (80, 96))], 80, {}, False)
    worker = pickle.loads(pickle.dumps(staged))  # as a process worker receives it
    worker._owner = -1  # in another process than the coordinator
    region = (slice(0, 80), slice(0, 96))
    worker.write_tile((0, 0), region, {"x": np.ones((80, 96), np.float32)})  # its run is live
    staged.close()  # the coordinator is gone (killed: the kernel drops its lock)
    with pytest.raises(WriterGone, match="ended"):
        worker.write_tile((0, 0), region, {"x": np.zeros((80, 96), np.float32)})
    newer = StagedOutputs(store, "probe", [OutputSpec("x", (80, 96))], 80, {}, False)
    with pytest.raises(WriterGone, match="another run"):
        worker.write_tile((0, 0), region, {"x": np.zeros((80, 96), np.float32)})
    newer.close()


@pytest.mark.slow
def test_process_workers_die_with_their_parent(tmp_path):
    psutil = pytest.importorskip("psutil")
    from pipeline.simulate.focus_stack import SimulationSpec, simulate

    dump = simulate(SimulationSpec(scene="dome", width=256, height=192, frames=6),
                    tmp_path / "dump", quiet=True)
    store = ingest(dump, tmp_path / "s.zarr", tile=32, quiet=True)
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "depth", "-q", str(store),
                             "--backend", "numpy", "--scheduler", "processes", "--workers",
                             "2"])
    deadline = time.time() + 180
    while time.time() < deadline and not list(staged_tiles(store).glob("*.done")):
        time.sleep(0.05)
    workers = psutil.Process(proc.pid).children(recursive=True)
    assert workers, "the run should have started its worker processes"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    gone, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive, f"{len(alive)} worker(s) outlived their parent"
    written = _tree(store)
    time.sleep(2)
    assert _tree(store) == written  # nothing more lands in the store
    assert "depth" not in zarr.open_group(store, mode="r")
    assert run_cli("depth", "-q", store, "--backend", "numpy", "--resume") == 0


# --- --resume finishes or restarts ----------------------------------------------------------

def _killed_run(store: Path) -> Path:
    """An unfinished depth run, as a kill mid-way leaves it."""
    import pipeline.stages.depth as depth_stage

    def kill(*a, **k):
        raise KeyboardInterrupt

    original = depth_stage.run_tasks
    depth_stage.run_tasks = kill
    try:
        with pytest.raises(KeyboardInterrupt):
            depth_stage.run_depth(store, _config(), quiet=True)
    finally:
        depth_stage.run_tasks = original
    (run,) = StagedOutputs.unfinished(store, "depth")
    return run


def _config():
    from pipeline.config import load_pipeline_config

    return load_pipeline_config(overrides={"depth": {"method": "dff"}})


@pytest.mark.parametrize("damage", ["corrupt run.json", "no run.json", "array gone",
                                    "stray tile record", "nothing to resume"])
def test_resume_finishes_or_restarts(workspace, capsys, damage):
    store = workspace / "s.zarr"
    run = _killed_run(store)
    if damage == "corrupt run.json":
        (run / "run.json").write_text("{ not json")
    elif damage == "no run.json":
        (run / "run.json").unlink()
    elif damage == "array gone":
        shutil.rmtree(run / "focus_index")
    elif damage == "stray tile record":
        (run / "tiles" / "garbage.done").write_text("?")
    else:
        shutil.rmtree(run)
    assert run_cli("depth", "-q", store, "--method", "dff", "--resume") == 0, \
        capsys.readouterr().err
    assert open_store(store)["depth"].shape == (80, 96)
    assert_no_unfinished_runs(store)


# --- a run replaces the previous run's arrays whole; readers check -------------------------

def test_a_run_replaces_all_arrays_of_the_previous_run(workspace):
    store = workspace / "s.zarr"
    assert run_cli("depth", "-q", store, "--backend", "numpy", "--k", "3",
                   "--set", "geometric.keep_intermediates=true") == 0
    assert "pairs/depth" in zarr.open_group(store, mode="r")
    assert run_cli("depth", "-q", store, "--method", "dff") == 0
    g = zarr.open_group(store, mode="r")
    arrays = g.attrs["dfd"]["arrays"]
    assert "pairs" not in g and not any(n.startswith("pairs/") for n in arrays)
    assert {"depth", "confidence", "focus_index"} <= set(arrays)
    generations = {arrays[n]["generation"] for n in ("depth", "confidence", "focus_index")}
    assert len(generations) == 1
    assert {g[n].attrs["dfd"]["generation"] for n in ("depth", "focus_index")} == generations


def test_readers_refuse_an_array_that_does_not_match_the_record(workspace, capsys):
    store = workspace / "s.zarr"
    assert run_cli("depth", "-q", store, "--method", "dff") == 0
    meta_file = store / "confidence" / "zarr.json"
    meta = json.loads(meta_file.read_text())
    meta["attributes"]["dfd"]["generation"] = "someoneelse"  # swapped in by hand
    meta_file.write_text(json.dumps(meta))
    refuse(capsys, "export", store, "--array", "confidence", "--out", workspace / "c.npy",
           needles=("confidence", "does not match"))
    assert not (workspace / "c.npy").exists()
