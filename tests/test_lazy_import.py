"""kernels.lazy_import: nothing is imported until first use, and a first use from many threads
at once gives every thread the finished module."""

from __future__ import annotations

import sys
import threading
import types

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
    # the import waits at a gate that opens only once every thread is about to read, so the
    # reads meet a running import; importlib.util.LazyLoader (and lazy_loader) fail this on
    # Python 3.11: the threads that do not run the import see no VALUE yet
    gate = types.SimpleNamespace(opened=threading.Event())
    monkeypatch.setitem(sys.modules, "dfd_lazy_gate", gate)
    (tmp_path / "dfd_lazy_gated.py").write_text(
        "import dfd_lazy_gate\ndfd_lazy_gate.opened.wait()\nVALUE = 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "dfd_lazy_gated", raising=False)
    gated = LazyModule("dfd_lazy_gated")
    ready = [threading.Event() for _ in range(8)]
    seen: list[object] = []

    def use(i: int) -> None:
        ready[i].set()
        try:
            seen.append(gated.VALUE)
        except AttributeError as e:
            seen.append(e)

    threads = [threading.Thread(target=use, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for r in ready:
        r.wait()
    gate.opened.set()
    for t in threads:
        t.join()
    assert seen == [42] * 8, seen
