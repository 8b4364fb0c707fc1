"""Peak resident memory of one step of a run, measured in-process.

On Linux the kernel keeps each process's peak RSS (``VmHWM``) and resets it to the current RSS
when ``5`` is written to ``/proc/self/clear_refs``, so the peak of a step is exact. Worker
processes (the ``processes`` scheduler, a local cluster) are sampled every 50 ms and their sum
is added. Where the reset is not allowed, this process is sampled too. Either way the figure
includes what the process held before the step began (the imports, about 0.3 GB).
"""

from __future__ import annotations

import re
import threading
from pathlib import Path
from types import TracebackType

import psutil

_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def _high_water_kb() -> int | None:
    try:
        match = re.search(r"VmHWM:\s+(\d+)\s+kB", _STATUS.read_text())
    except OSError:
        return None
    return int(match.group(1)) if match else None


def _reset_high_water() -> bool:
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return _high_water_kb() is not None


class PeakMemory:
    """``with PeakMemory() as peak: ...`` then ``peak.mb``: the step's peak RSS in MiB."""

    def __init__(self, interval: float = 0.05) -> None:
        self.interval = interval
        self.mb = 0.0
        self._process = psutil.Process()
        self._stop = threading.Event()
        self._sampled = 0
        self._self_sampled = False

    def _sample(self) -> None:
        while True:
            try:
                children = self._process.children(recursive=True)
                total = sum(c.memory_info().rss for c in children)
                if self._self_sampled:
                    total += self._process.memory_info().rss
            except psutil.Error:
                total = 0
            self._sampled = max(self._sampled, total)
            if self._stop.wait(self.interval):
                return

    def __enter__(self) -> PeakMemory:
        self._self_sampled = not _reset_high_water()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        self._stop.set()
        self._thread.join()
        own = 0 if self._self_sampled else (_high_water_kb() or 0) * 1024
        self.mb = round((own + self._sampled) / 2**20, 1)
