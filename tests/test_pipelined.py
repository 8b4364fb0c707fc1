"""The sync scheduler's pipeline: reading ahead, computing in order, writing behind."""

from __future__ import annotations

import threading
import time

import pytest

from pipeline.progress import Progress
from pipeline.scheduling.pipelined import StagedTask, run_pipelined


class Recorder:
    """A staged task that records when each step runs and how many items are alive."""

    def __init__(self, fail_at: str | None = None) -> None:
        self.lock = threading.Lock()
        self.alive, self.most_alive, self.log = 0, 0, []
        self.fail_at = fail_at

    def _step(self, name: str, item: int) -> None:
        with self.lock:
            self.log.append((name, item, threading.current_thread().name))
        if self.fail_at == f"{name}{item}":
            raise RuntimeError(f"{name} {item} failed")
        time.sleep(0.01)

    def read(self, item: int) -> int:
        with self.lock:
            self.alive += 1
            self.most_alive = max(self.most_alive, self.alive)
        self._step("read", item)
        return item * 10

    def compute(self, item: int, data: int) -> int:
        self._step("compute", item)
        return data + 1

    def write(self, item: int, result: int) -> int:
        self._step("write", item)
        with self.lock:
            self.alive -= 1
        return result


def test_results_in_order_with_bounded_items_in_flight():
    task = Recorder()
    assert isinstance(task, StagedTask)
    out = run_pipelined(task, list(range(12)), Progress("t", 12, quiet=True), ahead=1, behind=2)
    assert out == [i * 10 + 1 for i in range(12)]
    computed = [item for name, item, _ in task.log if name == "compute"]
    assert computed == list(range(12))
    # one read ahead + one computing + two being written
    assert task.most_alive <= 4
    threads = {name: {t for n, _, t in task.log if n == name} for name in ("read", "write")}
    assert all(t.startswith("dfd-read") for t in threads["read"])
    assert all(t.startswith("dfd-write") for t in threads["write"])


def test_reading_overlaps_computing():
    task = Recorder()
    run_pipelined(task, list(range(6)), Progress("t", 6, quiet=True))
    order = [(n, i) for n, i, _ in task.log]
    # tile 1 is read before tile 0's computation is logged as finished, i.e. ahead of it
    assert order.index(("read", 1)) < order.index(("compute", 1))
    assert order.index(("read", 1)) < order.index(("write", 0))


@pytest.mark.parametrize("stage", ["read3", "compute3", "write3"])
def test_an_error_in_any_stage_stops_the_run(stage):
    task = Recorder(fail_at=stage)
    with pytest.raises(RuntimeError, match="3 failed"):
        run_pipelined(task, list(range(10)), Progress("t", 10, quiet=True))
    assert not any(n == "compute" and i > 5 for n, i, _ in task.log)
