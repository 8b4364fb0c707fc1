"""Kill a ``dfd`` command at each of its commit points (the fault-injection layer).

A commit point is a step that changes what a later command sees: a rename or replacement of a
file or folder (``os.rename``, ``os.replace``, and through them ``Path.rename`` and
``Path.replace``) or the removal of a folder tree (``shutil.rmtree``). zarr's own chunk and
metadata writes (a ``NAME.<32 hex>.partial`` file renamed over ``NAME``) are not counted: they
land inside folders that nothing reads until a commit point publishes them.

:func:`run_killed` forks this process. The child runs the command with those calls wrapped, so
that event number K kills it with SIGKILL, exactly as ``kill -9`` would at that instant: no
``finally`` blocks, no cleanup. A tree removal gives two events, before it starts and half way
through. K beyond the last event lets the command finish, and the child reports how many
events there were. Commands run in the child as in ``dfd`` itself (:func:`pipeline.cli.main`);
the forked child needs no imports, so a kill costs only the command's own work.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
from dataclasses import dataclass
from pathlib import Path

ZARR_WRITE = re.compile(r"\.[0-9a-f]{32}\.partial$")


@dataclass(frozen=True)
class Outcome:
    killed: bool
    code: int | None  # exit code when not killed
    events: int  # commit events the command reached (all of them when not killed)


def run_killed(args: list[str], kill_at: int | None) -> Outcome:
    """Run ``dfd ARGS`` in a forked child; SIGKILL it at commit event ``kill_at`` (1-based)."""
    from pipeline.store.lock import StoreLock

    assert not StoreLock._held, "a lock held here would be shared with the child"
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        os.close(read_end)
        code = 1
        try:
            code = _child(args, kill_at, write_end)
        finally:
            os._exit(code)
    os.close(write_end)
    _, status = os.waitpid(pid, 0)
    with os.fdopen(read_end, "rb") as f:
        reports = f.read().split()
    events = int(reports[-1]) if reports else 0
    if os.WIFSIGNALED(status):
        assert os.WTERMSIG(status) == signal.SIGKILL, status
        return Outcome(True, None, events)
    return Outcome(False, os.WEXITSTATUS(status), events)


def _child(args: list[str], kill_at: int | None, report: int) -> int:
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    count = 0

    def event() -> None:
        nonlocal count
        count += 1
        os.write(report, f"{count}\n".encode())
        if count == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)

    rename, replace, rmtree = os.rename, os.replace, shutil.rmtree

    def counted(real):
        def move(src, dst, *a, **k):
            if not ZARR_WRITE.search(str(src)):
                event()
            return real(src, dst, *a, **k)
        return move

    def remove_tree(path, *a, **k):
        event()
        entries = sorted(Path(path).iterdir()) if Path(path).is_dir() else []
        if kill_at == count + 1:  # the next event is half way through this removal
            for entry in entries[: len(entries) // 2]:
                if entry.is_dir() and not entry.is_symlink():
                    rmtree(entry, ignore_errors=True)
                else:
                    entry.unlink()
        event()
        return rmtree(path, *a, **k)

    os.rename, os.replace, shutil.rmtree = counted(rename), counted(replace), remove_tree
    from pipeline.cli import main

    return main([str(a) for a in args])
