"""A kill -9 at every commit point of ingest, depth, mesh and export (tests/fault_injection.py).

After each kill:

1. nothing outside the command's output has changed (the dump, the user's other files);
2. readers see the whole old result or the whole new one, never a mix, and the commands that
   read it (``dfd eval``, ``dfd export``) exit 0 on it and agree with it;
3. the command run again (``dfd depth`` with ``--resume`` or without) succeeds, gives the new
   result and leaves nothing of the killed run behind.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zarr

from pipeline.errors import InputError
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.store.ingest import ingest
from pipeline.store.layout import open_store
from pipeline.store.publish import check_generation, locate
from pipeline.store.record import read_record
from pipeline.store.replacement import old_copies
from tests.conftest import assert_no_unfinished_runs, run_cli
from tests.fault_injection import run_killed

pytestmark = pytest.mark.slow

SIZE = {"width": 48, "height": 32, "frames": 6}
TILE = "32"  # 2 tiles


@pytest.fixture(scope="module")
def dumps(tmp_path_factory):
    root = tmp_path_factory.mktemp("fault-dumps")
    a, b = root / "a", root / "b"
    simulate(SimulationSpec(scene="dome", texture="gravel", seed=1, **SIZE), a, quiet=True)
    simulate(SimulationSpec(scene="staircase", texture="grass", seed=2, **SIZE), b, quiet=True)
    return a, b


def _hash(data: np.ndarray) -> str:
    data = np.ascontiguousarray(data)
    return hashlib.sha1(f"{data.shape}{data.dtype}".encode() + data.tobytes()).hexdigest()


def files(folder: Path, skip: Callable[[str], bool] = lambda name: False) -> dict[str, str]:
    """Every file under ``folder`` with a hash of its content, except under the top-level
    entries ``skip`` names."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder)
        if not skip(rel.parts[0]) and p.is_file():
            out[rel.as_posix()] = hashlib.sha1(p.read_bytes()).hexdigest()
    return out


def published(store: Path) -> dict[str, str]:
    """What dfd readers see, repairing nothing: every recorded array where the record says
    it is, checked against its generation."""
    meta = read_record(store)
    assert meta is not None and meta.get("complete")
    view = {"frames": _hash(zarr.open_array(store / "frames", mode="r")[...])}
    for name in meta.get("arrays", {}):
        where = locate(store, meta, name)
        assert where is not None, name
        arr = zarr.open_array(where, mode="r")
        check_generation(arr, meta, name)
        view[name] = _hash(arr[...])
    return view


def plain_view(store: Path) -> dict[str, str]:
    """What plain zarr sees: every array in the tree outside ``_staging``."""
    view = {}
    for meta_file in sorted(store.rglob("zarr.json")):
        rel = meta_file.parent.relative_to(store)
        if rel.parts and rel.parts[0] == "_staging":
            continue
        if json.loads(meta_file.read_text())["node_type"] == "array":
            view[rel.as_posix()] = _hash(zarr.open_array(meta_file.parent, mode="r")[...])
    return view


def kill_points(args: list[str], check: Callable[[int], None], prepare: Callable[[int], None]
                ) -> int:
    """Kill ``dfd ARGS`` at its first, second, ... commit event until it runs through;
    ``prepare(k)`` sets the scene up again, ``check(k)`` looks at what the kill left."""
    k = 1
    while True:
        prepare(k)
        outcome = run_killed(args, k)
        if not outcome.killed:
            assert outcome.code == 0
            return k - 1
        assert outcome.events == k
        check(k)
        k += 1


def _copy(src: Path, dst: Path) -> None:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, symlinks=True)


def test_ingest_overwrite_killed_at_every_commit_point(dumps, tmp_path):
    a, b = dumps
    template = tmp_path / "template"
    template.mkdir()
    (template / "notes.txt").write_text("the user's own file")
    ingest(a, template / "s.zarr", tile=32, quiet=True)
    old = published(template / "s.zarr")
    new = published(ingest(b, tmp_path / "reference.zarr", tile=32, quiet=True))
    assert old != new
    ws, store = tmp_path / "ws", tmp_path / "ws" / "s.zarr"
    args = ["ingest", "-q", "--overwrite", "--tile", TILE, b, store]
    ours = lambda name: name.startswith("s.zarr")  # noqa: E731
    dump_files, outside = files(b), files(template, ours)

    def check(k: int) -> None:
        assert files(b) == dump_files and files(ws, ours) == outside, k
        open_store(store)  # repairs an interrupted replacement
        assert published(store) in (old, new), k
        assert not old_copies(store), k
        assert run_cli(*args) == 0 and published(store) == new, k
        assert sorted(p.name for p in ws.iterdir()) == ["notes.txt", "s.zarr"], k

    n = kill_points(args, check, lambda k: _copy(template, ws))
    assert n >= 4  # at least: the partial's record, its staging, two renames, the old removal


def test_fresh_ingest_killed_at_every_commit_point(dumps, tmp_path):
    a, _ = dumps
    ws, store = tmp_path / "ws", tmp_path / "ws" / "s.zarr"
    new = published(ingest(a, tmp_path / "reference.zarr", tile=32, quiet=True))
    args = ["ingest", "-q", "--tile", TILE, a, store]

    def check(k: int) -> None:
        try:
            open_store(store)
            assert published(store) == new, k
        except InputError as e:  # not there yet: said so, and the ingest can be run again
            assert "not found" in e.message or "interrupted" in e.message, e
        if store.exists():
            shutil.rmtree(store)
        assert run_cli(*args) == 0 and published(store) == new, k
        assert sorted(p.name for p in ws.iterdir()) == ["s.zarr"], k

    def prepare(k: int) -> None:
        shutil.rmtree(ws, ignore_errors=True)
        ws.mkdir()

    kill_points(args, check, prepare)


@pytest.fixture(scope="module")
def depth_runs(dumps, tmp_path_factory):
    """A store with an old run (geometric, K = 3: pairs/*), and what the new run (dff: no pairs,
    a focus_index) gives, as readers and `dfd eval` see them."""
    a, _ = dumps
    root = tmp_path_factory.mktemp("fault-depth")
    template = ingest(a, root / "template.zarr", tile=32, quiet=True)
    assert run_cli("depth", "-q", template, "--backend", "numpy", "--k", "3") == 0
    reference = root / "reference.zarr"
    shutil.copytree(template, reference)
    assert run_cli("depth", "-q", reference, "--backend", "numpy", "--method", "dff") == 0
    return template, published(template), published(reference), a / "ground_truth_depth.npy"


def _eval(capsys, store: Path, gt: Path) -> dict:
    capsys.readouterr()
    assert run_cli("eval", store, "--gt", gt) == 0
    return json.loads(capsys.readouterr().out)


def test_depth_killed_at_every_commit_point(depth_runs, tmp_path, capsys):
    template, old, new, gt = depth_runs
    assert {"pairs/depth", "pairs/confidence"} <= set(old) and "focus_index" not in old
    assert "focus_index" in new and not any(n.startswith("pairs/") for n in new)
    ws = tmp_path / "ws"
    store = ws / "s.zarr"
    args = ["depth", "-q", store, "--backend", "numpy", "--method", "dff"]
    metrics = {}
    for name, view in (("old", old), ("new", new)):
        probe = tmp_path / f"{name}.zarr"
        shutil.copytree(template, probe)
        if name == "new":
            assert run_cli(*args[:2], probe, *args[3:]) == 0
        metrics[view["depth"]] = _eval(capsys, probe, gt)
    notes = {"notes.txt": hashlib.sha1(b"the user's own file").hexdigest()}
    beside = lambda name: name == "s.zarr"  # noqa: E731

    def check(k: int) -> None:
        assert files(ws, beside) == notes, k
        view = published(store)  # before anything repairs the store
        assert view in (old, new), f"kill {k}: a mix of two runs"
        assert _eval(capsys, store, gt) == metrics[view["depth"]], k
        assert run_cli("export", store, "--array", "depth", "--out", ws / "d.npy") == 0
        assert _hash(np.load(ws / "d.npy")) == view["depth"], k
        (ws / "d.npy").unlink()
        # once a dfd command has opened the store, plain zarr sees the same thing
        assert plain_view(store) == {n: h for n, h in view.items()}, k
        again = ["--resume"] if k % 2 else []
        assert run_cli(*args, *again) == 0, k
        assert published(store) == new and plain_view(store) == new, k
        assert_no_unfinished_runs(store)
        assert sorted(p.name for p in ws.iterdir()) == ["notes.txt", "s.zarr"], k

    def prepare(k: int) -> None:
        shutil.rmtree(ws, ignore_errors=True)
        ws.mkdir()
        (ws / "notes.txt").write_text("the user's own file")
        shutil.copytree(template, store)

    # two tiles, the run's record, the commit, the moves, the record again, the clean-up
    assert kill_points(args, check, prepare) >= 8


def _surface(folder: Path, stem: str = "m") -> tuple[str, str, str]:
    """An OBJ with its material and texture, with the per-write token taken out."""
    obj = (folder / f"{stem}.obj").read_text()
    mtl_name = re.search(r"^mtllib (\S+)$", obj, re.MULTILINE).group(1)
    mtl = (folder / mtl_name).read_text()
    tex_name = re.search(r"^map_Kd (\S+)$", mtl, re.MULTILINE).group(1)
    token = re.compile(r"-[0-9a-f]{8}\.")
    return (token.sub("-T.", obj), token.sub("-T.", mtl),
            hashlib.sha1((folder / tex_name).read_bytes()).hexdigest())


def _visible(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))


def test_mesh_and_export_killed_at_every_commit_point(depth_runs, tmp_path):
    template = depth_runs[0]
    store = tmp_path / "s.zarr"
    shutil.copytree(template, store)
    out, ws = tmp_path / "template-out", tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("the user's own file")
    assert run_cli("mesh", "-q", store, "--out", out / "m.obj", "--mode", "grid") == 0
    assert run_cli("export", store, "--array", "confidence", "--out", out / "d.npy") == 0
    reference = tmp_path / "reference-out"
    reference.mkdir()
    assert run_cli("mesh", "-q", store, "--out", reference / "m.obj") == 0
    assert run_cli("export", store, "--array", "depth", "--out", reference / "d.npy") == 0
    old_mesh, new_mesh = _surface(out), _surface(reference)
    assert old_mesh != new_mesh
    before = files(store)
    companion = re.compile(r"^m(-[0-9a-f]{8}\.mtl|_texture-[0-9a-f]{8}\.png)$")

    def check_mesh(k: int) -> None:
        assert _surface(ws) in (old_mesh, new_mesh), f"kill {k}: a mix of two surfaces"
        names = _visible(ws)
        assert {"notes.txt", "m.obj", "d.npy"} <= set(names), k
        assert all(companion.match(n) for n in set(names) - {"notes.txt", "m.obj", "d.npy"})
        assert run_cli("mesh", "-q", store, "--out", ws / "m.obj") == 0
        assert _surface(ws) == new_mesh and len(_visible(ws)) == 5, _visible(ws)

    def check_export(k: int) -> None:
        assert files(ws)["d.npy"] in (files(out)["d.npy"], files(reference)["d.npy"]), k

    n = kill_points(["mesh", "-q", store, "--out", ws / "m.obj"], check_mesh,
                    lambda k: _copy(out, ws))
    assert n >= 3  # texture, material, OBJ
    n = kill_points(["export", store, "--array", "depth", "--out", ws / "d.npy"], check_export,
                    lambda k: _copy(out, ws))
    assert n == 1  # the rename of the finished file
    assert files(store) == before  # readers write nothing into the store
