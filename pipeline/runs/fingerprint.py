"""What a step's output depends on, as one hash: file contents and parameters, never timestamps.

A step's key is the SHA-256 of its name, the pipeline version, its parameters, and the keys of
the steps it reads from. A source's key is the hash of the bytes of every file ingest reads (the
manifest and each frame). ``dfd run`` skips a step whose key is the one it recorded last time
and whose outputs are still there.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.store.dump import MANIFEST, Acquisition


def canonical_json(value: Any) -> str:
    """The JSON text of ``value`` with sorted keys, so equal parameters hash equal."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)


def digest(value: Any) -> str:
    return hashlib.sha256(canonical_json(value).encode()).hexdigest()


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def files_digest(files: Iterable[Path], root: Path) -> dict[str, str]:
    """``{name relative to root: sha256}`` of each file."""
    return {str(p.relative_to(root) if p.is_relative_to(root) else p): file_digest(p)
            for p in files}


def dump_files(acq: Acquisition) -> list[Path]:
    """The files ingest reads from a dump: its manifest, if any, and every frame."""
    if acq.multipage is not None:
        return [acq.multipage]
    files = list(acq.files)
    manifest = acq.source / MANIFEST
    return ([manifest] if manifest.is_file() else []) + files


def step_key(step: str, parameters: Any, inputs: Iterable[str | None] = ()) -> str:
    """The key of one step: its name, the version, its parameters and its inputs' keys."""
    return digest({"step": step, "version": __version__, "parameters": parameters,
                   "inputs": list(inputs)})
