"""kernels.lazy_import: nothing is imported until first use, and a first use from many threads
at once gives every thread the finished module."""

from __future__ import annotations

import sys
import threading

from kernels.lazy_import import LazyModule


def test_the_module_is_imported_on_first_use_only(tmp_path, monkeypatch):
    (tmp_path / "dfd_lazy_probe.py").write_text("VALUE = 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "dfd_lazy_probe", raising=False)
    probe = LazyModule("dfd_lazy_probe")
    assert "dfd_lazy_probe" not in sys.modules
    assert probe.VALUE == 42
    assert sys.modules["dfd_lazy_probe"].VALUE == 42


def test_a_first_use_from_many_threads_sees_the_whole_module(tmp_path, monkeypatch):
    # the import takes a while, so every thread asks while it runs; importlib.util.LazyLoader
    # (and lazy_loader) fail this on Python 3.11: the waiting threads see no VALUE yet
    (tmp_path / "dfd_lazy_slow.py").write_text("import time\ntime.sleep(0.2)\nVALUE = 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "dfd_lazy_slow", raising=False)
    slow = LazyModule("dfd_lazy_slow")
    start = threading.Barrier(8)
    seen: list[object] = []

    def use() -> None:
        start.wait()
        try:
            seen.append(slow.VALUE)
        except AttributeError as e:
            seen.append(e)

    threads = [threading.Thread(target=use) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert seen == [42] * 8, seen
