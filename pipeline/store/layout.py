"""The zarr v3 store of one stack (CONTRACT.md §2), versioned as ``dfd-store/1``.

Layout:

- ``frames`` ``(N, H, W)``: luminance in the acquired dtype; z unchunked, y/x in tiles.
- ``color`` ``(N, H, W, 3)``: the RGB frames, when the dump was colour (for texturing).
- ``depth``, ``confidence`` ``(H, W)`` float32, and per-method intermediates such as
  ``pairs/depth`` ``(P, H, W)``.
- Group attributes: ``ome`` (OME-NGFF 0.5 axes and scales of ``frames``) and ``dfd`` (the
  store's record: format, manifest, depth unit, and the provenance of each array with the stage
  and generation that wrote it).
- ``_staging/``: the writer lock (``_staging/lock``) and the unfinished runs of stages.

A store is complete or visibly not, and a kill never leaves one that mixes two runs:

- ingest writes ``STORE.partial`` and renames it into place when complete
  (:mod:`pipeline.store.replacement`; ``--overwrite`` replaces only a store);
- a stage writes its arrays under ``_staging/<stage>-<generation>`` and publishes them in one
  step, the replacement of the record (:mod:`pipeline.store.publish`);
- one writer at a time holds the store's lock (:mod:`pipeline.store.lock`);
- :func:`open_store` repairs what an interrupted replacement or publication left, and
  :func:`require_array` / :func:`read_array` check each array against the record.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from pipeline.errors import InputError
from pipeline.store.atomic import write_atomic
from pipeline.store.lock import (
    StoreBusy,
    StoreLock,
    check_still_held,
    describe_holder,
    is_locked,
)
from pipeline.store.manifest import Manifest, parse_manifest
from pipeline.store.publish import (
    check_generation,
    finish_publishing,
    locate,
    new_generation,
    publish,
)
from pipeline.store.record import (
    FORMAT,
    STAGING,
    is_complete_store,
    is_store,
    read_record,
)
from pipeline.store.replacement import FolderKind, partial_path, recover

__all__ = ["FORMAT", "STAGING", "STORE", "TILE", "OutputSpec", "StagedOutputs", "dfd_attrs",
           "open_store", "partial_path", "read_array", "require_array", "stack_manifest",
           "store_array", "writing"]

TILE = 512
LOCK_FILE = f"{STAGING}/lock"
STORE = FolderKind("dfd store", LOCK_FILE, "zarr.json", is_store, is_complete_store)

_NGFF_UNITS = {"um": "micrometer", "nm": "nanometer", "mm": "millimeter", "m": "meter"}


def ome_metadata(
    z_scale: float, z_unit: str, yx_scale: float | None, yx_unit: str | None
) -> dict[str, Any]:
    """OME-NGFF 0.5 ``multiscales`` for the single-resolution ``frames`` array."""

    def axis(name: str, unit: str | None) -> dict[str, Any]:
        a: dict[str, Any] = {"name": name, "type": "space"}
        if unit in _NGFF_UNITS:
            a["unit"] = _NGFF_UNITS[unit]
        return a

    yx = 1.0 if yx_scale is None else yx_scale
    return {
        "version": "0.5",
        "multiscales": [{
            "name": "frames",
            "axes": [axis("z", z_unit), axis("y", yx_unit), axis("x", yx_unit)],
            "datasets": [{
                "path": "frames",
                "coordinateTransformations": [{"type": "scale", "scale": [z_scale, yx, yx]}],
            }],
        }],
    }


def writing(store: str | Path, command: str) -> StoreLock:
    """The store's writer lock for ``command`` (``with writing(store, "dfd depth"): ...``)."""
    store = Path(store)
    if store.is_dir() and not (store / STAGING / "zarr.json").exists():  # older stores
        zarr.open_group(store / STAGING, mode="a", zarr_format=3)
    return StoreLock(store, command, LOCK_FILE)


def _note(text: str) -> None:
    print(f"dfd: {text}", file=sys.stderr, flush=True)


def open_store(path: str | Path, mode: str = "r") -> zarr.Group:
    """Open a complete store, after repairing what an interrupted command left.

    An interrupted ingest or a foreign folder is an InputError.
    """
    store = Path(path)
    done = recover(store, STORE)
    if done:
        _note(f"{store}: {done}")
    if not store.exists():
        partial = partial_path(store)
        if is_locked(partial / LOCK_FILE):
            raise StoreBusy(str(store), f"{describe_holder(partial / LOCK_FILE)} is writing "
                                        "it; wait for it to finish")
        if partial.exists():
            raise InputError(str(store), f"ingest was interrupted ({partial.name} is left); "
                                         "run `dfd ingest` again")
        raise InputError(str(store), "store not found")
    if not store.is_dir():
        raise InputError(str(store), "is a file, not a store")
    meta = read_record(store)
    if meta is None:
        try:
            zarr.open_group(store, mode="r", zarr_format=3)
        except Exception as e:
            raise InputError(str(store), f"not a zarr v3 store ({e})") from None
        raise InputError(str(store), f"not a {FORMAT} store")
    if not meta.get("complete"):
        raise InputError(str(store), "store is incomplete (ingest did not finish)")
    if meta.get("publishing"):
        _settle_publication(store)
    return zarr.open_group(store, mode=mode, zarr_format=3)


def _settle_publication(store: Path, wait: float = 60.0) -> None:
    """Finish a publication that a killed stage left half done, or wait for a live one.

    Where neither is possible (a read-only store), readers find the arrays through
    :func:`~pipeline.store.publish.locate`, which gives the same result.
    """
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline:
        try:
            with StoreLock(store, "dfd (finishing an interrupted update)", LOCK_FILE):
                if finish_publishing(store):
                    _note(f"{store}: finished publishing the arrays of an interrupted run")
            return
        except StoreBusy:
            time.sleep(0.1)
            if not (read_record(store) or {}).get("publishing"):
                return
        except OSError:
            return


def store_path(group: zarr.Group) -> Path:
    """The folder of a group of a local store."""
    return Path(str(group.store.root)) / group.path


def dfd_attrs(group: zarr.Group) -> dict[str, Any]:
    return dict(group.attrs["dfd"])


DEPTH_ARRAYS = ("depth", "depth_propagated")
PIXEL_ARRAYS = ("delta_sigma", "blur", "blur_edges", "disparity")


def array_unit(group: zarr.Group, name: str) -> str | None:
    """The unit of array ``name``: the store's depth unit for depths, ``px`` for blurs, Δσ
    and disparities, ``None`` for the rest (confidences, indices, images)."""
    leaf = name.split("/")[-1]
    if leaf in DEPTH_ARRAYS:
        return dfd_attrs(group).get("depth_unit")
    return "px" if leaf in PIXEL_ARRAYS else None


def stack_manifest(group: zarr.Group) -> Manifest:
    """The typed manifest a store was ingested with."""
    return parse_manifest(dfd_attrs(group)["manifest"], f"{group.store} manifest")


ARRAY_NAME_RULE = "names such as depth or pairs/depth: letters, digits, _ . -, parts joined by /"


def check_array_name(name: str) -> str:
    """An array name a user gave: relative, within the store, not one of its internals."""
    parts = name.split("/")
    ok = name and all(p and p[0].isalnum() and all(c.isalnum() or c in "_.-" for c in p)
                      for p in parts)
    if not ok:
        raise InputError(name, f"not an array name of a store ({ARRAY_NAME_RULE})")
    return name


_HINTS = {"depth": "dfd depth", "confidence": "dfd depth", "registered": "dfd register",
          "aif": "dfd aif"}


def store_array(group: zarr.Group, name: str) -> zarr.Array | None:
    """Array ``name`` as the store's record has it, or None when the store has none."""
    check_array_name(name)
    root = store_path(group)
    meta = dfd_attrs(group)
    where = locate(root, meta, name)
    if where is None:
        return None
    try:
        node = zarr.open(store=where, mode="r", zarr_format=3)
    except Exception as e:
        raise InputError(name, f"unreadable array ({e})") from None
    if not isinstance(node, zarr.Array):
        raise InputError(name, "is a group, not an array")
    check_generation(node, meta, name)
    return node


def require_array(group: zarr.Group, name: str) -> zarr.Array:
    """A finished array of the store, or an InputError saying which stage makes it."""
    arr = store_array(group, name)
    if arr is None:
        hint = _HINTS.get(name.split("/")[0])
        raise InputError(name, "no such array in the store"
                               + (f"; run `{hint}` first" if hint else ""))
    return arr


def read_array(group: zarr.Group, name: str, selection: Any = Ellipsis) -> np.ndarray:
    """Read (part of) an array, then check that no stage replaced it meanwhile.

    Chunks read while a publication moved arrays could come from two runs; the record tells.
    """
    arr = require_array(group, name)
    data = np.asarray(arr[selection])
    before, now = dfd_attrs(group), read_record(store_path(group)) or {}
    if (now.get("arrays", {}).get(name) != before.get("arrays", {}).get(name)
            or now.get("publishing") != before.get("publishing")):
        raise InputError(name, "the store was updated while it was read; run the command "
                               "again")
    return data


# Float outputs (depth, confidence, blur, …) go through a byte shuffle before zstd at level 1:
# the shuffle puts the floats' sign-and-exponent bytes together, which compress well. On the
# 2048² depth and confidence this stores 17 MB in 0.07 s, against 22 MB in 0.12 s for zarr's
# default (zstd at level 3 on the plain bytes). Integer arrays keep the default, which does
# better on image data (the frames are not written here).
FLOAT_COMPRESSOR = zarr.codecs.BloscCodec(cname="zstd", clevel=1, shuffle="shuffle")


def compressors_for(dtype: str) -> Any:
    """The ``compressors`` argument of ``zarr.create_array`` for an output of ``dtype``."""
    return FLOAT_COMPRESSOR if np.dtype(dtype).kind == "f" else "auto"


@dataclass(frozen=True)
class OutputSpec:
    """An array a stage writes: its name in the store, shape, dtype and fill value."""

    name: str
    shape: tuple[int, ...]
    dtype: str = "float32"
    fill_value: float = float("nan")
    chunks: tuple[int, ...] | None = None  # default: leading axes whole, y/x in tiles
    dimension_names: tuple[str, ...] | None = None  # default: ("pair",)? + ("y", "x")


class StagedOutputs:
    """Arrays of one stage run, written under ``_staging/<stage>-<generation>`` and published
    in one step at the end (:func:`pipeline.store.publish.publish`).

    The run holds the store's writer lock from creation to :meth:`finalize` (or :meth:`close`).
    Tiles are recorded as done in ``tiles/<ty>_<tx>.done`` only after their data is written, so
    a killed run can resume without trusting chunks that may hold fill values. Worker processes
    check before each write that the run still holds the lock, so a worker whose coordinator
    died writes nothing.

    A new stage gets all of this by describing its arrays as :class:`OutputSpec` and writing
    through this class; the arrays its previous run wrote and this one does not are dropped
    when it publishes.
    """

    def __init__(self, store: Path, stage: str, outputs: list[OutputSpec], chunk: int,
                 run_info: dict[str, Any], resume: bool,
                 note: Callable[[str], None] | None = None) -> None:
        self.store = Path(store)
        self.stage = stage
        self.outputs = outputs
        self.chunk = chunk
        self.run_info = run_info
        self.note = note or _note
        self._arrays: dict[str, zarr.Array] = {}
        lock = writing(self.store, f"dfd {stage}")
        # a command that holds the store's lock keeps it; otherwise this run takes it
        self._lock: StoreLock | None = None if lock.held_here() else lock.acquire()
        self.token = lock.token
        self._owner = os.getpid()
        try:
            if finish_publishing(self.store):
                self.note("finished publishing the arrays of an interrupted run")
            self.resumed = resume and self._resume()
            if not self.resumed:
                self._start()
        except BaseException:
            self.close()
            raise

    @property
    def tiles_dir(self) -> Path:
        return self.root / "tiles"

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_lock"] = None  # workers write tiles; only the coordinating process holds it
        state["note"] = None
        return state

    def close(self) -> None:
        """Release the store's lock (if this run took it); an unfinished run stays for
        ``--resume``."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    @staticmethod
    def unfinished(store: Path, stage: str) -> list[Path]:
        """Unfinished runs of ``stage`` in ``store``, newest first."""
        staging = Path(store) / STAGING
        runs = [p for p in staging.glob(f"{stage}-*") if p.is_dir()]
        if (staging / stage).is_dir():  # written before generations
            runs.append(staging / stage)
        return sorted(runs, key=lambda p: p.stat().st_mtime, reverse=True)

    def _runs(self) -> list[Path]:
        return self.unfinished(self.store, self.stage)

    def _resume(self) -> bool:
        """Take up the newest unfinished run with the same parameters (False: none to take)."""
        for run in self._runs():
            record = _read_run(run)
            if record is None:
                if (run / "run.json").exists():
                    self.note(f"the unfinished run in {run.name} has an unreadable record; "
                              "starting over")
                continue
            if record["run"] != self.run_info:
                raise InputError("--resume", "the unfinished run used other parameters; "
                                             "run again without --resume")
            try:
                arrays = {spec.name: zarr.open_array(run / spec.name, mode="r+")
                          for spec in self.outputs}
            except Exception:
                self.note(f"the unfinished run in {run.name} is damaged; starting over")
                continue
            for stray in run.rglob("*.partial"):
                stray.unlink()
            self.root, self.generation, self._arrays = run, record["generation"], arrays
            self.tiles_dir.mkdir(exist_ok=True)
            return True
        return False

    def _start(self) -> None:
        for run in self._runs():
            shutil.rmtree(run)
        self.generation = new_generation()
        self.root = self.store / STAGING / f"{self.stage}-{self.generation}"
        staging_group = self.store / STAGING / "zarr.json"
        if not staging_group.exists():
            zarr.open_group(self.store / STAGING, mode="a", zarr_format=3)
        self.tiles_dir.mkdir(parents=True)
        for spec in self.outputs:
            chunks = spec.chunks or spec.shape[:-2] + (self.chunk, self.chunk)
            chunks = tuple(min(c, s) for c, s in zip(chunks, spec.shape, strict=True))
            dims = spec.dimension_names or (
                (("pair",) if len(spec.shape) == 3 else ()) + ("y", "x"))
            self._arrays[spec.name] = zarr.create_array(
                store=self.root / spec.name, shape=spec.shape, chunks=chunks,
                dtype=spec.dtype, fill_value=spec.fill_value, zarr_format=3,
                dimension_names=dims, compressors=compressors_for(spec.dtype),
            )
        write_atomic(self.root / "run.json", json.dumps(
            {"stage": self.stage, "generation": self.generation, "run": self.run_info},
            sort_keys=True))

    def done_tiles(self) -> set[tuple[int, int]]:
        done = set()
        for p in self.tiles_dir.glob("*.done"):
            ty, _, tx = p.stem.partition("_")
            if ty.isdigit() and tx.isdigit():
                done.add((int(ty), int(tx)))
        return done

    def _check_writer(self) -> None:
        """In a worker process: the run must still hold the store (else it writes nothing)."""
        if os.getpid() != self._owner:
            check_still_held(self.store / LOCK_FILE, self.token)

    def write_tile(self, tile: tuple[int, int], region: tuple[slice, slice],
                   values: dict[str, np.ndarray]) -> None:
        """Write one tile's results, then its completion record.

        A region must cover whole chunks (the last ones may be cut by the image edge): two
        tasks writing parts of one chunk would race on it.
        """
        self._check_writer()
        for name, arr in self._arrays.items():
            for sl, chunk, size in zip(region, arr.chunks[-2:], arr.shape[-2:], strict=True):
                if sl.start % chunk or (sl.stop % chunk and sl.stop != size):
                    raise ValueError(f"{name}: region {region} is not aligned to chunks "
                                     f"{arr.chunks}")
            arr[(Ellipsis,) + region] = values[name]
        self.mark_done(tile)

    def write(self, name: str, selection: Any, values: np.ndarray) -> None:
        """Write part of one array (for stages whose pieces are not y/x tiles)."""
        self._check_writer()
        self._arrays[name][selection] = values

    def mark_done(self, tile: tuple[int, int]) -> None:
        """Record a piece as complete, after all of its data is written."""
        _write_atomic(self.tiles_dir / f"{tile[0]}_{tile[1]}.done", str(time.time()))

    def finalize(self, expected_tiles: int, provenance: dict[str, Any]) -> zarr.Group:
        """Publish every array once all tiles are recorded (one step, as readers see it)."""
        done = len(self.done_tiles())
        if done != expected_tiles:
            raise RuntimeError(f"{self.stage}: {done} of {expected_tiles} tiles done")
        record = {**provenance, "stage": self.stage, "generation": self.generation}
        for spec in self.outputs:
            self._arrays[spec.name].attrs["dfd"] = {**record, "complete": True}
        try:
            publish(self.store, self.stage, self.generation, self.root,
                    {spec.name: record for spec in self.outputs})
        finally:
            self.close()
        return zarr.open_group(self.store, mode="r+", zarr_format=3)


def _read_run(run: Path) -> dict[str, Any] | None:
    """An unfinished run's record, or None when it is missing or damaged."""
    try:
        record = json.loads((run / "run.json").read_text())
    except (OSError, ValueError):
        return None
    if not (isinstance(record, dict) and isinstance(record.get("generation"), str)
            and "run" in record):
        return None
    return record


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text)
    os.replace(tmp, path)
