"""Publishing a stage's arrays as one step, as readers see it.

A stage run has a *generation* (a random id). Its arrays are written under
``_staging/<stage>-<generation>/`` and each carries its generation in its own attributes. They
become the store's arrays in this order:

1. **The commit point**: the store's record (:mod:`pipeline.store.record`) is replaced, by one
   rename, with one that lists the run's arrays at the new generation, drops the arrays the
   stage's previous run wrote and this one does not (``pairs/*`` after ``--method dff``), and
   notes the publication as in progress (``publishing``).
2. Each array is moved into place; what it replaces goes to the run's ``replaced/`` folder.
3. The record is replaced again without ``publishing``, and the run's folder is removed.

Before step 1 the store shows the whole old run; after it, the whole new one: a reader finds
each array where :func:`locate` says, the moved copy or the staged one. A kill anywhere in
steps 2-3 is finished by the next writer or reader that opens the store
(:func:`finish_publishing`, under the store's lock); every step is idempotent. Readers also
compare each array's generation with the record's (:func:`check_generation`), so an array that
was changed outside a publication is reported, not read.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import zarr

from pipeline.errors import InputError
from pipeline.store.record import ROOT_METADATA, STAGING, read_record, write_record

REPLACED = "replaced"


def new_generation() -> str:
    return uuid.uuid4().hex[:12]


def publish(store: Path, stage: str, generation: str, staging: Path,
            records: dict[str, dict[str, Any]]) -> None:
    """Make the arrays staged in ``staging`` (``records``: name → provenance, each with its
    ``generation``) the store's own, as one step (see the module docstring)."""
    meta = read_record(store)
    if meta is None:
        raise RuntimeError(f"{store}: not a store")
    arrays = dict(meta.get("arrays", {}))
    dropped = sorted(n for n, r in arrays.items()
                     if isinstance(r, dict) and r.get("stage") == stage and n not in records)
    for name in dropped:
        del arrays[name]
    arrays.update(records)
    meta["arrays"] = arrays
    meta["publishing"] = {"stage": stage, "generation": generation,
                          "staging": staging.relative_to(store).as_posix(),
                          "names": list(records), "dropped": dropped}
    write_record(store, meta)  # the commit point
    finish_publishing(store)


def withdraw(store: Path, names: list[str]) -> None:
    """Remove arrays from the store as one step: the record drops them (the commit point),
    then their folders go. The caller holds the store's lock."""
    meta = read_record(store)
    if meta is None:
        raise RuntimeError(f"{store}: not a store")
    arrays = dict(meta.get("arrays", {}))
    for name in names:
        arrays.pop(name, None)
    generation = new_generation()
    staging = store / STAGING / f"withdraw-{generation}"
    staging.mkdir(parents=True, exist_ok=True)
    meta["arrays"] = arrays
    meta["publishing"] = {"stage": "withdraw", "generation": generation,
                          "staging": staging.relative_to(store).as_posix(), "names": [],
                          "dropped": sorted(names)}
    write_record(store, meta)  # the commit point
    finish_publishing(store)


def finish_publishing(store: Path) -> bool:
    """Carry out the moves of a publication past its commit point; False if there is none.

    The caller holds the store's lock.
    """
    meta = read_record(store)
    pub = (meta or {}).get("publishing")
    if not pub:
        return False
    staging = store / pub["staging"]
    for name in pub["names"]:
        src, dst = staging / name, store / name
        if src.is_dir():
            if dst.exists():
                _set_aside(dst, staging / REPLACED / name)
            _ensure_groups(store, name)
            os.rename(src, dst)
    for name in pub["dropped"]:
        dst = store / name
        if dst.exists():
            _set_aside(dst, staging / REPLACED / name)
        _prune_empty_groups(store, name)
    del meta["publishing"]
    write_record(store, meta)
    (staging / "run.json").unlink(missing_ok=True)  # what is left is no run to resume
    shutil.rmtree(staging, ignore_errors=True)
    return True


def _set_aside(path: Path, to: Path) -> None:
    if to.exists():
        shutil.rmtree(to)
    to.parent.mkdir(parents=True, exist_ok=True)
    os.rename(path, to)


def _ensure_groups(store: Path, name: str) -> None:
    """The groups above ``name`` (``pairs`` for ``pairs/depth``)."""
    parent = Path(name).parent
    for k in range(1, len(parent.parts) + 1):
        node = store.joinpath(*parent.parts[:k])
        if not (node / ROOT_METADATA).exists():
            zarr.open_group(node, mode="a", zarr_format=3)


def _prune_empty_groups(store: Path, name: str) -> None:
    """Remove groups above a dropped array that hold nothing else now."""
    parent = (store / name).parent
    while parent != store and parent.is_dir() and \
            all(p.name == ROOT_METADATA for p in parent.iterdir()):
        shutil.rmtree(parent)
        parent = parent.parent


def locate(store: Path, meta: dict[str, Any], name: str) -> Path | None:
    """Where array ``name`` of the store described by ``meta`` lives, or None when the store
    has no such array (a dropped one counts as gone from the commit point on)."""
    pub = meta.get("publishing") or {}
    if name in pub.get("dropped", ()):
        return None
    if name in pub.get("names", ()):
        staged = store / pub["staging"] / name
        if staged.is_dir():
            return staged
    place = store / name
    return place if (place / ROOT_METADATA).is_file() else None


def check_generation(arr: zarr.Array, meta: dict[str, Any], name: str) -> None:
    """An array must be the generation the store's record lists (records without one are from
    stores written before generations, and arrays without a record are taken as they are)."""
    record = meta.get("arrays", {}).get(name)
    wanted = record.get("generation") if isinstance(record, dict) else None
    if wanted is None:
        return
    found = dict(arr.attrs.get("dfd", {})).get("generation")
    if found != wanted:
        stage = record.get("stage", "the stage that makes it")
        raise InputError(name, f"does not match the store's record of it (generation "
                               f"{found} instead of {wanted}); run `dfd {stage}` again")
