"""The store's record: the ``dfd`` attributes of its root group, read and replaced whole.

The record says what the store is (``format``, ``complete``), what it was ingested from (the
manifest) and which arrays it holds (``arrays``: each array's provenance, with the stage and
the generation that wrote it). It lives in the root ``zarr.json`` and is replaced by one
rename (:func:`write_record`), so a reader sees the record before or after a change, never a
torn one. That rename is the commit point of every stage (:mod:`pipeline.store.publish`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pipeline.store.atomic import write_atomic

FORMAT = "dfd-store/1"
STAGING = "_staging"
ROOT_METADATA = "zarr.json"
# A record holds a manifest (about 100 bytes per frame); anything near this is not ours.
MAX_RECORD_BYTES = 256 * 2**20


def _root_document(store: Path) -> dict[str, Any] | None:
    path = store / ROOT_METADATA
    try:
        if not path.is_file() or path.stat().st_size > MAX_RECORD_BYTES:
            return None
        doc = json.loads(path.read_bytes())
    except (OSError, ValueError, RecursionError):
        return None
    return doc if isinstance(doc, dict) and doc.get("node_type") == "group" else None


def read_record(store: Path) -> dict[str, Any] | None:
    """The ``dfd`` record of ``store``, or None when the folder is not a store of ours."""
    doc = _root_document(Path(store))
    meta = (doc or {}).get("attributes", {}).get("dfd") if doc else None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        return None
    return meta


def is_store(path: Path) -> bool:
    """A folder holding a ``dfd`` store (complete or not)."""
    return Path(path).is_dir() and read_record(Path(path)) is not None


def is_complete_store(path: Path) -> bool:
    meta = read_record(Path(path)) if Path(path).is_dir() else None
    return bool(meta and meta.get("complete"))


def write_record(store: Path, meta: dict[str, Any]) -> None:
    """Replace the store's ``dfd`` record (the other root attributes are kept) by one rename.

    zarr objects opened before keep the old attributes; open the group again to see it.
    """
    store = Path(store)
    doc = _root_document(store)
    if doc is None:
        raise RuntimeError(f"{store}: no root group to record into")
    doc.setdefault("attributes", {})["dfd"] = meta
    write_atomic(store / ROOT_METADATA, json.dumps(doc, indent=2))
