"""Errors the command line reports in one line with exit code 2 (CONTRACT.md §3)."""

from __future__ import annotations

import errno
from collections.abc import Iterator
from contextlib import contextmanager

from kernels.optics import OpticsError


class InputError(Exception):
    """Bad input or bad usage. ``where`` names the file or field at fault."""

    def __init__(self, where: str, message: str) -> None:
        super().__init__(f"{where}: {message}")
        self.where = where
        self.message = message


@contextmanager
def optics_errors() -> Iterator[None]:
    """Turn an :class:`OpticsError` from the physics into an InputError naming its field."""
    try:
        yield
    except OpticsError as e:
        raise InputError(e.field, str(e).split(": ", 1)[1]) from None


# OS errors that say something about the user's environment (where and how they asked us to
# read or write), not about the program; the command line reports them like bad input.
_ENVIRONMENT = {
    errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system", errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted", errno.ENAMETOOLONG: "file name too long",
    errno.EISDIR: "is a directory", errno.ENOTDIR: "a part of the path is not a directory",
    errno.ELOOP: "too many levels of symbolic links", errno.EFBIG: "file too large",
    errno.EMFILE: "too many open files", errno.ENFILE: "too many open files",
    errno.EXDEV: "crosses file systems", errno.EIO: "input/output error",
}


def environment_error(e: OSError, where: str | None = None, then: str = "") -> InputError | None:
    """An :class:`InputError` for an OS error caused by the environment (a full disk, a
    read-only folder, a name too long), naming ``where`` or the file; None for other errors.

    ``then`` says what became of the output (``nothing was written``).
    """
    reason = _ENVIRONMENT.get(e.errno) if isinstance(e.errno, int) else None
    if reason is None:
        return None
    path = where or (str(e.filename) if e.filename else "dfd")
    detail = f" at {e.filename}" if where and e.filename and str(e.filename) != where else ""
    return InputError(path, reason + detail + (f"; {then}" if then else ""))
