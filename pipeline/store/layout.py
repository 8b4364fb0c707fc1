"""The zarr v3 store of one stack (CONTRACT.md §2), versioned as ``dfd-store/1``.

Layout:

- ``frames`` ``(N, H, W)``: luminance in the acquired dtype; z unchunked, y/x in tiles.
- ``color`` ``(N, H, W, 3)``: the RGB frames, when the dump was colour (for texturing).
- ``depth``, ``confidence`` ``(H, W)`` float32, and per-method intermediates such as
  ``pairs/depth`` ``(P, H, W)``.
- Group attributes: ``ome`` (OME-NGFF 0.5 axes and scales of ``frames``) and ``dfd`` (format,
  manifest, depth unit, and what produced each array).

A store is complete or visibly not. Ingest writes ``STORE.partial`` and renames it at the end; a
stage writes its arrays under ``_staging/<stage>`` and moves them into place only when every tile
is in. The ``dfd.complete`` attribute is written last.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from pipeline.errors import InputError
from pipeline.store.manifest import Manifest, parse_manifest

FORMAT = "dfd-store/1"
TILE = 512
STAGING = "_staging"

_NGFF_UNITS = {"um": "micrometer", "nm": "nanometer", "mm": "millimeter", "m": "meter"}


def partial_path(store: Path) -> Path:
    return store.with_name(store.name + ".partial")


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


def create_partial(store: Path, overwrite: bool) -> Path:
    """A fresh ``STORE.partial`` to write into; refuses to clobber a store without ``overwrite``."""
    if store.exists() and not overwrite:
        raise InputError(str(store), "store exists; pass --overwrite to replace it")
    partial = partial_path(store)
    if partial.exists():
        shutil.rmtree(partial)
    return partial


def commit(partial: Path, store: Path) -> None:
    """Move a finished ``STORE.partial`` into place, replacing an old store last."""
    if store.exists():
        old = store.with_name(f"{store.name}.old-{uuid.uuid4().hex[:8]}")
        os.rename(store, old)
        os.rename(partial, store)
        shutil.rmtree(old)
    else:
        os.rename(partial, store)


def open_store(path: str | Path, mode: str = "r") -> zarr.Group:
    """Open a complete store; an interrupted ingest or a foreign folder is an InputError."""
    store = Path(path)
    if not store.exists():
        if partial_path(store).exists():
            raise InputError(str(store), f"ingest was interrupted ({partial_path(store).name} "
                                         "is left); run `dfd ingest` again")
        raise InputError(str(store), "store not found")
    try:
        group = zarr.open_group(store, mode=mode, zarr_format=3)
    except Exception as e:
        raise InputError(str(store), f"not a zarr v3 store ({e})") from None
    meta = group.attrs.get("dfd", {})
    if meta.get("format") != FORMAT:
        raise InputError(str(store), f"not a {FORMAT} store")
    if not meta.get("complete"):
        raise InputError(str(store), "store is incomplete (ingest did not finish)")
    return group


def dfd_attrs(group: zarr.Group) -> dict[str, Any]:
    return dict(group.attrs["dfd"])


def stack_manifest(group: zarr.Group) -> Manifest:
    """The typed manifest a store was ingested with."""
    return parse_manifest(dfd_attrs(group)["manifest"], f"{group.store} manifest")


def update_dfd_attrs(group: zarr.Group, **changes: Any) -> None:
    meta = dfd_attrs(group)
    meta.update(changes)
    group.attrs["dfd"] = meta


def require_array(group: zarr.Group, name: str) -> zarr.Array:
    """A finished array of the store, or an InputError saying which stage makes it."""
    try:
        arr = group[name]
    except KeyError:
        hint = {"depth": "dfd depth", "confidence": "dfd depth", "registered": "dfd register",
                "aif": "dfd aif"}.get(name.split("/")[0])
        raise InputError(name, "no such array in the store"
                               + (f"; run `{hint}` first" if hint else "")) from None
    if not isinstance(arr, zarr.Array):
        raise InputError(name, "is a group, not an array")
    return arr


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
    """Arrays of one stage run, written under ``_staging/<stage>`` and moved into place at the end.

    Tiles are recorded as done in ``tiles/<ty>_<tx>.done`` only after their data is written, so a
    killed run can resume without trusting chunks that may hold fill values.
    """

    def __init__(self, store: Path, stage: str, outputs: list[OutputSpec], chunk: int,
                 run_info: dict[str, Any], resume: bool) -> None:
        self.store = store
        self.stage = stage
        self.root = store / STAGING / stage
        self.outputs = outputs
        self.chunk = chunk
        self.run_info = run_info
        self._arrays: dict[str, zarr.Array] = {}
        self._lock: Any = None
        self._prepare(resume)

    @property
    def tiles_dir(self) -> Path:
        return self.root / "tiles"

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_lock"] = None  # workers write tiles; only the coordinating process holds it
        return state

    def _acquire_lock(self) -> None:
        """One run per stage and store at a time (an advisory lock, released if killed)."""
        import fcntl

        (self.store / STAGING).mkdir(exist_ok=True)
        self._lock = open(self.store / STAGING / f"{self.stage}.lock", "w")  # noqa: SIM115
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            self._lock = None
            raise InputError(str(self.store), f"another `{self.stage}` run is writing this "
                                              "store; wait for it or stop it") from None

    def _release_lock(self) -> None:
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def _prepare(self, resume: bool) -> None:
        self._acquire_lock()
        info_path = self.root / "run.json"
        if resume and info_path.exists():
            previous = json.loads(info_path.read_text())
            if previous != self.run_info:
                raise InputError("--resume", "the unfinished run used other parameters; "
                                             "run again without --resume")
            for stray in self.root.rglob("*.partial"):
                stray.unlink()
            for spec in self.outputs:
                self._arrays[spec.name] = zarr.open_array(self.root / spec.name, mode="r+")
            return
        if self.root.exists():
            shutil.rmtree(self.root)
        (self.store / STAGING).mkdir(exist_ok=True)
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
                dimension_names=dims,
            )
        _write_atomic(info_path, json.dumps(self.run_info, sort_keys=True))

    def done_tiles(self) -> set[tuple[int, int]]:
        done = set()
        for p in self.tiles_dir.glob("*.done"):
            ty, tx = p.stem.split("_")
            done.add((int(ty), int(tx)))
        return done

    def write_tile(self, tile: tuple[int, int], region: tuple[slice, slice],
                   values: dict[str, np.ndarray]) -> None:
        """Write one tile's results, then its completion record.

        A region must cover whole chunks (the last ones may be cut by the image edge): two
        tasks writing parts of one chunk would race on it.
        """
        for name, arr in self._arrays.items():
            for sl, chunk, size in zip(region, arr.chunks[-2:], arr.shape[-2:], strict=True):
                if sl.start % chunk or (sl.stop % chunk and sl.stop != size):
                    raise ValueError(f"{name}: region {region} is not aligned to chunks "
                                     f"{arr.chunks}")
            arr[(Ellipsis,) + region] = values[name]
        self.mark_done(tile)

    def write(self, name: str, selection: Any, values: np.ndarray) -> None:
        """Write part of one array (for stages whose pieces are not y/x tiles)."""
        self._arrays[name][selection] = values

    def mark_done(self, tile: tuple[int, int]) -> None:
        """Record a piece as complete, after all of its data is written."""
        _write_atomic(self.tiles_dir / f"{tile[0]}_{tile[1]}.done", str(time.time()))

    def finalize(self, expected_tiles: int, provenance: dict[str, Any]) -> zarr.Group:
        """Move every array into the store once all tiles are recorded; update attributes."""
        done = len(self.done_tiles())
        if done != expected_tiles:
            raise RuntimeError(f"{self.stage}: {done} of {expected_tiles} tiles done")
        group = zarr.open_group(self.store, mode="r+", zarr_format=3)
        for spec in self.outputs:
            self._arrays[spec.name].attrs["dfd"] = {**provenance, "complete": True}
            target = self.store / spec.name
            target.parent.mkdir(parents=True, exist_ok=True)
            parent_meta = target.parent / "zarr.json"
            if target.parent != self.store and not parent_meta.exists():
                zarr.open_group(target.parent, mode="a", zarr_format=3)
            if target.exists():
                shutil.rmtree(target)
            os.rename(self.root / spec.name, target)
        shutil.rmtree(self.root)
        self._release_lock()
        (self.store / STAGING / f"{self.stage}.lock").unlink(missing_ok=True)
        staging = self.store / STAGING
        if not any(p for p in staging.iterdir() if p.name != "zarr.json"):
            shutil.rmtree(staging)
        arrays = dict(dfd_attrs(group).get("arrays", {}))
        arrays.update({spec.name: provenance for spec in self.outputs})
        update_dfd_attrs(group, arrays=arrays)
        return group


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text)
    os.replace(tmp, path)
