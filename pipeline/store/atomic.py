"""Writes that readers see whole or not at all, and the checks made before writing a file.

- :func:`write_atomic`: a small file (JSON metadata, a record) written beside its target and
  renamed over it, so a kill leaves the old content or the new, never a torn file.
- :func:`replace_files`: several output files, each written under a hidden temporary name and
  renamed into place in order when all are complete; on error the temporaries are removed.
- :func:`check_output_file`: an output path the user gave must name a file (not an existing
  directory) in a folder that can be written.
- :func:`settle_zarr_writes`: zarr writes chunks concurrently; when one write fails (a full
  disk), the others are still running. Cleanup must wait for them, or a chunk written after
  the cleanup recreates the folder it just removed.
"""

from __future__ import annotations

import asyncio
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from pipeline.errors import InputError


def write_atomic(path: Path, data: bytes | str) -> None:
    """Replace ``path`` with ``data`` by one rename (the temporary lies beside it)."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def hidden_partial(path: Path) -> Path:
    """Where an output file is written before it is renamed into place: ``.NAME.partial.SUFFIX``
    (the suffix kept, for writers that choose the format by it)."""
    return path.with_name(f".{path.name}.partial{path.suffix}")


@contextmanager
def replace_files(*paths: Path) -> Iterator[list[Path]]:
    """Temporary paths for ``paths``; on success they are renamed in order, on error removed."""
    for p in paths:
        p.parent.mkdir(parents=True, exist_ok=True)
    tmps = [hidden_partial(p) for p in paths]
    try:
        yield tmps
        for tmp, p in zip(tmps, paths, strict=True):
            os.replace(tmp, p)
    finally:
        for tmp in tmps:
            tmp.unlink(missing_ok=True)


def check_output_file(path: Path, where: str | None = None,
                      outside: Path | None = None) -> None:
    """An output file the user named: not a directory, in a folder that exists or can be made,
    and not inside ``outside`` (the store it is made from).

    Nothing is created here; the write itself still reports a full disk or a read-only folder.
    """
    where = where or str(path)
    if outside is not None and path.resolve().is_relative_to(Path(outside).resolve()):
        raise InputError(where, f"lies inside the store {outside}; write outputs elsewhere")
    if path.is_dir():
        raise InputError(where, "is a directory; give the name of a file to write")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(where, f"{parent} is a file, not a folder")
    if not os.access(parent, os.W_OK):
        read_only = bool(os.statvfs(parent).f_flag & os.ST_RDONLY)
        raise InputError(where, f"cannot write in {parent} ("
                                + ("read-only file system)" if read_only else "permission denied)"))


def settle_zarr_writes(timeout: float = 60.0) -> None:
    """Wait until zarr's background writes have all finished (or failed).

    zarr runs chunk writes as tasks on one event loop in a background thread; a failed
    ``array[...] = x`` returns as soon as one write fails, while its siblings go on.
    """
    try:
        from zarr.core import sync
    except ImportError:  # pragma: no cover - zarr moved its internals
        return
    loop = sync.loop[0] if getattr(sync, "loop", None) else None
    if loop is None or not loop.is_running():
        return

    async def others_done() -> None:
        me = asyncio.current_task()
        pending = [t for t in asyncio.all_tasks() if t is not me]
        if pending:
            await asyncio.wait(pending, timeout=timeout)

    asyncio.run_coroutine_threadsafe(others_done(), loop).result(timeout + 5)
