"""One writer per store: an advisory lock that the kernel releases when its holder dies.

Every command that writes a store (ingest, depth, register, aif, and any new stage through
:class:`pipeline.store.layout.StagedOutputs`) holds the store's lock while it writes. A second
writer is refused at once with an :class:`~pipeline.errors.InputError` that names the first
(command, process id, start time). The lock is ``flock`` on a lock file inside the folder
being written; the holder's description is written into that file after the lock is taken.

The lock is re-entrant within a process (a command that locks a store and then creates staged
outputs holds it once). Worker processes never take it: before writing, they check that the
run they belong to still holds it (:func:`check_still_held`), so a worker whose coordinator
died never writes into a store.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from pipeline.errors import InputError


class StoreBusy(InputError):
    """Another process is writing the store."""


class WriterGone(RuntimeError):
    """A worker's run no longer holds the store's lock (its coordinator died, or a new run
    started): the worker must not write."""


@dataclass
class _Held:
    fd: int
    token: str
    count: int


class StoreLock:
    """The writer lock of the folder ``root`` (a store, or a store being written).

    ``lock_file`` is the file inside ``root`` that is locked; ``command`` describes the
    holder to whoever is refused.
    """

    _held: ClassVar[dict[str, _Held]] = {}

    def __init__(self, root: Path, command: str, lock_file: str) -> None:
        self.root = Path(root)
        self.command = command
        self.path = self.root / lock_file
        self._key: str | None = None

    @property
    def token(self) -> str:
        """The id of the run holding the lock (in this process), which workers check."""
        held = self._held.get(self._key or str(self.path.resolve()))
        assert held is not None, "lock not held"
        return held.token

    def held_here(self) -> bool:
        """Whether this process holds the lock already."""
        return str(self.path.resolve()) in self._held

    def acquire(self) -> StoreLock:
        if not self.root.is_dir():
            raise InputError(str(self.root), "not found (nothing to lock)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        key = str(self.path.resolve())
        held = self._held.get(key)
        if held is not None:
            held.count += 1
            self._key = key
            return self
        for _ in range(5):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise StoreBusy(str(self.root), f"{describe_holder(self.path)} is writing "
                                                "it; wait for it to finish or stop it") from None
            # the file may have been removed or replaced between open and flock
            if _same_file(fd, self.path):
                token = uuid.uuid4().hex
                _write_holder(fd, {"command": self.command, "pid": os.getpid(),
                                   "host": socket.gethostname(), "token": token,
                                   "started": time.strftime("%Y-%m-%d %H:%M:%S")})
                self._held[key] = _Held(fd, token, 1)
                self._key = key
                return self
            os.close(fd)
        raise StoreBusy(str(self.root), "its lock file keeps changing; is another program "
                                        "writing it?")

    def release(self) -> None:
        if self._key is None:
            return
        held = self._held[self._key]
        held.count -= 1
        if held.count == 0:
            del self._held[self._key]
            os.close(held.fd)  # closing drops the lock
        self._key = None

    def __enter__(self) -> StoreLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    here = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (here.st_dev, here.st_ino)


def _write_holder(fd: int, holder: dict[str, Any]) -> None:
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(holder).encode(), 0)


def read_holder(path: Path) -> dict[str, Any] | None:
    try:
        holder = json.loads(Path(path).read_bytes()[:4096] or b"null")
    except (OSError, ValueError):
        return None
    return holder if isinstance(holder, dict) else None


def describe_holder(path: Path) -> str:
    holder = read_holder(path)
    if not holder:
        return "another dfd command"
    where = "" if holder.get("host") == socket.gethostname() else f" on {holder.get('host')}"
    return (f"`{holder.get('command', 'dfd')}` (pid {holder.get('pid')}{where}, since "
            f"{holder.get('started')})")


def is_locked(path: Path) -> bool:
    """Whether some process holds the lock file ``path`` (False when it does not exist)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def check_still_held(path: Path, token: str) -> None:
    """Raise :class:`WriterGone` unless the lock file ``path`` is held by the run ``token``.

    Called by worker processes before they write. A lock that cannot be probed (a file system
    without ``flock``) is taken as held: the check must never stop a healthy run.
    """
    holder = read_holder(path)
    if holder is not None and holder.get("token") != token:
        raise WriterGone(f"{path.parent}: another run took over the store; this worker stops")
    try:
        held = is_locked(path)
    except OSError:
        return
    if not held:
        raise WriterGone(f"{path.parent}: the run this worker belongs to has ended; "
                         "it writes nothing more")

