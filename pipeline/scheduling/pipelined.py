"""Tiles in one process with reading, computing and writing overlapped (the ``sync`` scheduler).

A tile task that can be split into ``read``, ``compute`` and ``write`` (:class:`StagedTask`)
runs as a three-stage pipeline: while tile ``k`` computes (the kernels use every core), tile
``k + 1`` is read and decompressed by a reader thread and the results of tile ``k − 1`` are
compressed and written by a writer thread. At most ``ahead`` tiles are read before they are
computed and ``behind`` tiles wait to be written, so memory stays flat however large the stack.
Tiles are computed in order; an error in any stage stops the run and is raised here.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Protocol, runtime_checkable

from pipeline.progress import Progress


@runtime_checkable
class StagedTask(Protocol):
    """A tile task in three steps; calling it runs all three (for the other schedulers)."""

    def read(self, item: Any) -> Any: ...

    def compute(self, item: Any, data: Any) -> Any: ...

    def write(self, item: Any, result: Any) -> Any: ...


def run_pipelined(task: StagedTask, items: Sequence[Any], progress: Progress,
                  ahead: int = 1, behind: int = 2) -> list[Any]:
    """``[task.write(i, task.compute(i, task.read(i))) for i in items]``, overlapped."""
    results: list[Any] = []
    reads: deque[tuple[Any, Future]] = deque()
    writes: deque[Future] = deque()
    pending = iter(items)
    with ThreadPoolExecutor(1, "dfd-read") as reader, \
            ThreadPoolExecutor(behind, "dfd-write") as writer:

        def read_ahead() -> None:
            while len(reads) < ahead:
                item = next(pending, _END)
                if item is _END:
                    return
                reads.append((item, reader.submit(task.read, item)))

        def finish_write() -> None:
            results.append(writes.popleft().result())
            progress.advance()

        try:
            read_ahead()
            while reads:
                item, data = reads.popleft()
                block = data.result()
                read_ahead()  # the next tile is read while this one computes
                result = task.compute(item, block)
                del block
                while len(writes) >= behind:
                    finish_write()
                writes.append(writer.submit(task.write, item, result))
                del result
            while writes:
                finish_write()
        except BaseException:
            for _, f in reads:
                f.cancel()
            raise
    return results


_END = object()
