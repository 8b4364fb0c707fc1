"""Writing a whole folder (a store, a rendered dump) so that nothing a user owns is lost.

A folder output ``TARGET`` is written as ``TARGET.partial``, locked while it is written, and
renamed into place when complete. ``--overwrite`` replaces an existing ``TARGET`` only when it
is an output of the same kind (:attr:`FolderKind.is_ours`); it refuses, touching nothing:

- a folder of anything else, a plain file, a symbolic link;
- a folder that contains one of the command's inputs, or lies inside one.

An empty folder counts as absent. Replacing takes two renames (``TARGET`` →
``TARGET.old-XXXXXXXX``, ``TARGET.partial`` → ``TARGET``), then the old folder is removed. A
kill between the two is repaired by the next open (:func:`recover`): a complete
``TARGET.partial`` is moved into place, or else the old folder is moved back; where the repair
cannot be made, the error names what is left.
"""

from __future__ import annotations

import os
import re
import shutil
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import InputError
from pipeline.store.atomic import settle_zarr_writes
from pipeline.store.lock import StoreBusy, StoreLock, describe_holder, is_locked

_OLD = re.compile(r"\.old-[0-9a-f]{8}$")


@dataclass(frozen=True)
class FolderKind:
    """What a folder output is: its name in messages, its lock file, and how to recognise it
    (``is_ours``: written by this kind of command, finished or not; ``is_complete``: finished).

    ``marker`` is the file that makes a folder recognisable; an old copy loses it first when it
    is removed, so a removal cut short never leaves something that passes for complete.
    """

    what: str
    lock_file: str
    marker: str
    is_ours: Callable[[Path], bool]
    is_complete: Callable[[Path], bool]

    def retire(self, folder: Path) -> None:
        """Remove an old copy, its marker first."""
        (folder / self.marker).unlink(missing_ok=True)
        shutil.rmtree(folder, ignore_errors=True)


def partial_path(target: Path) -> Path:
    return target.with_name(target.name + ".partial")


def old_copies(target: Path) -> list[Path]:
    """Folders an interrupted replacement of ``target`` left (``TARGET.old-XXXXXXXX``)."""
    if not target.parent.is_dir():
        return []
    return sorted(p for p in target.parent.glob(f"{_glob_escape(target.name)}.old-*")
                  if _OLD.search(p.name) and p.name[: -len(".old-12345678")] == target.name)


def _glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


def _empty_dir(path: Path) -> bool:
    return path.is_dir() and not path.is_symlink() and not any(path.iterdir())


def check_place(target: Path, kind: FolderKind, inputs: Sequence[Path] = ()) -> None:
    """Refuse a ``target`` that is a symbolic link, contains an input or lies inside one."""
    if target.is_symlink():
        raise InputError(str(target), f"is a symbolic link; give the real path of the "
                                      f"{kind.what}")
    real = target.resolve()
    if real == real.parent:
        raise InputError(str(target), f"is the root folder; a {kind.what} needs a folder "
                                      "of its own")
    for source in inputs:
        src = Path(source).resolve()
        if src == real or src.is_relative_to(real):
            raise InputError(str(target), f"contains the input {source}; a {kind.what} "
                                          "must lie outside what it is made from")
        if real.is_relative_to(src) and src.is_dir():
            raise InputError(str(target), f"lies inside the input {source}; a {kind.what} "
                                          "must lie outside what it is made from")


def check_target(target: Path, kind: FolderKind, overwrite: bool,
                 inputs: Sequence[Path] = ()) -> None:
    """Refuse a ``target`` that must not be written or replaced (see the module docstring)."""
    check_place(target, kind, inputs)
    if not target.exists() or _empty_dir(target):
        return
    if not target.is_dir():
        raise InputError(str(target), f"is a file, not a {kind.what}; nothing was changed")
    if not kind.is_ours(target):
        raise InputError(str(target), f"exists and is not a {kind.what}; "
                         + (f"--overwrite replaces only a {kind.what}" if overwrite
                            else "choose another path"))
    if not overwrite:
        raise InputError(str(target), f"{kind.what} exists; pass --overwrite to replace it")


def recover(target: Path, kind: FolderKind) -> str | None:
    """Repair what a replacement killed between its renames left; returns what was done.

    With ``target`` in place, old copies whose removal was cut short are removed. Without it,
    a complete ``TARGET.partial`` is moved into place (the replacement had finished writing),
    else the newest old copy is moved back. Folders a live process holds are left alone.
    """
    target = Path(os.path.abspath(target))
    partial = partial_path(target)
    if target.exists():
        for old in old_copies(target):  # the names are ours alone
            if old.is_dir() and not old.is_symlink() and not is_locked(old / kind.lock_file):
                kind.retire(old)
        return None
    olds = [p for p in old_copies(target) if kind.is_complete(p)]
    if partial.is_dir() and kind.is_complete(partial):
        if is_locked(partial / kind.lock_file):
            raise StoreBusy(str(target), f"{describe_holder(partial / kind.lock_file)} is "
                                         "putting it in place; try again in a moment")
        _rename_or_name(partial, target, f"the complete new {kind.what} is {partial.name}")
        for old in olds:
            kind.retire(old)
        return f"finished an interrupted replacement: {partial.name} is now {target.name}"
    free = [p for p in olds if not is_locked(p / kind.lock_file)]
    if free:
        newest = max(free, key=lambda p: p.stat().st_mtime)
        _rename_or_name(newest, target, f"the old {kind.what} is kept as {newest.name}")
        return (f"restored {target.name} from {newest.name} (the command replacing it was "
                "interrupted before the new one was complete)")
    return None


def _rename_or_name(src: Path, dst: Path, what: str) -> None:
    try:
        os.rename(src, dst)
    except OSError as e:
        raise InputError(str(dst), f"a replacement was interrupted and cannot be repaired "
                                   f"here ({e.strerror}): {what}; rename it to {dst.name}"
                         ) from None


class FolderWriter:
    """Write ``target`` (of ``kind``) from scratch: :attr:`partial` to write into, then
    :meth:`commit` or :meth:`abandon`.

    The old ``target`` (when replaced) and the partial are locked from the start, so another
    writer of either is refused, and ``target`` cannot be replaced while a stage writes it.
    """

    def __init__(self, target: Path, kind: FolderKind, overwrite: bool, command: str,
                 inputs: Sequence[Path] = ()) -> None:
        self.target, self.kind, self.command = Path(os.path.abspath(target)), kind, command
        parent = self.target.parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        if not parent.is_dir():
            raise InputError(str(target), f"{parent} is a file, not a folder; nothing was "
                                          "written")
        check_place(Path(target), kind, inputs)
        recover(self.target, kind)
        check_target(Path(target), kind, overwrite, inputs)
        self.replaces = self.target.exists() and not _empty_dir(self.target)
        self._old_lock = (StoreLock(self.target, command, kind.lock_file).acquire()
                          if self.replaces else None)
        try:
            self.partial, self._lock = self._fresh_partial()
        except BaseException:
            self._release()
            raise

    def _fresh_partial(self) -> tuple[Path, StoreLock]:
        partial = partial_path(self.target)
        partial.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(5):
            try:
                partial.mkdir()
            except FileExistsError:
                self._remove_stale(partial)
                continue
            return partial, StoreLock(partial, self.command, self.kind.lock_file).acquire()
        raise StoreBusy(str(partial), "another command keeps writing it")

    def _remove_stale(self, partial: Path) -> None:
        """A ``TARGET.partial`` left by a writer that died (a live one is refused)."""
        if not (_empty_dir(partial) or (partial.is_dir() and not partial.is_symlink() and (
                self.kind.is_ours(partial) or (partial / self.kind.lock_file).exists()))):
            raise InputError(str(partial), f"is in the way and is not a {self.kind.what} "
                                           "being written; move it away")
        with StoreLock(partial, self.command, self.kind.lock_file):
            shutil.rmtree(partial)

    def commit(self) -> Path:
        """Put the finished partial in place (replacing the old target last)."""
        target = self.target
        try:
            if self.replaces:
                if not (target.is_dir() and self.kind.is_ours(target)):
                    raise InputError(str(target), "was changed while this command ran; "
                                                  "nothing was replaced")
                old = target.with_name(f"{target.name}.old-{uuid.uuid4().hex[:8]}")
                os.rename(target, old)
                os.rename(self.partial, target)
                self.kind.retire(old)
            else:
                if target.exists() and not _empty_dir(target):
                    raise InputError(str(target), "appeared while this command ran; "
                                                  "nothing was replaced")
                os.rename(self.partial, target)
        finally:
            self._release()
        return target

    def abandon(self) -> None:
        """Remove the partial, after any write still in flight has finished."""
        settle_zarr_writes()
        shutil.rmtree(self.partial, ignore_errors=True)
        self._release()

    def _release(self) -> None:
        for lock in (getattr(self, "_lock", None), self._old_lock):
            if lock is not None:
                lock.release()
