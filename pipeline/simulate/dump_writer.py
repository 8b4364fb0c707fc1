"""How every ``dfd simulate`` kind writes its dump: whole, then renamed into place.

A dump is written into ``OUT.partial`` and committed by renames
(:class:`~pipeline.store.replacement.FolderWriter`), so a kill leaves the old dump or the new
one. ``--overwrite`` replaces only a dump that ``dfd simulate`` wrote (its manifest says
``simulated`` and its ``ground_truth.json`` is there), never another folder or an input.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

from pipeline.store.replacement import FolderKind, FolderWriter


def _is_rendered_dump(path: Path) -> bool:
    """A complete dump written by ``dfd simulate``: its manifest says so, its truth is there."""
    try:
        manifest = json.loads((path / "acquisition.json").read_bytes()[: 64 * 2**20])
    except (OSError, ValueError):
        return False
    return (isinstance(manifest, dict) and "simulated" in manifest
            and (path / "ground_truth.json").is_file())


RENDERED_DUMP = FolderKind(
    "dump written by dfd simulate", ".dfd-lock", "acquisition.json",
    is_ours=lambda p: _is_rendered_dump(p) or (p / ".dfd-lock").is_file(),
    is_complete=_is_rendered_dump)


def texture_files(names: Sequence[str]) -> list[Path]:
    """The textures given as image files (inputs a dump may not replace)."""
    return [Path(n) for n in names if Path(n).is_file()]


def write_dump(out: str | Path, overwrite: bool, render: Callable[[Path], None],
               inputs: Sequence[Path] = ()) -> Path:
    """``render(folder)`` writes the dump's files into a fresh folder; it becomes ``out``.

    ``inputs`` (a texture file, say) may not be inside ``out``, nor ``out`` inside them.
    """
    writer = FolderWriter(Path(out), RENDERED_DUMP, overwrite, "dfd simulate", inputs)
    try:
        render(writer.partial)
    except BaseException:
        writer.abandon()
        raise
    return writer.commit()
