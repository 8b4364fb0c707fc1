"""Running a stage's tile tasks on Dask: local schedulers or a distributed cluster.

- ``sync``: one tile after another in this process, reading the next tile and writing the
  last one while a tile computes (pipeline.scheduling.pipelined).
- ``threads`` / ``processes``: Dask's local schedulers with ``workers`` workers.
- ``distributed``: a ``distributed.Client`` on a fresh ``LocalCluster`` (``local_cluster`` worker
  processes), an existing scheduler (``address``) or one named in a ``scheduler_file``. Tasks are
  retried when a worker dies, and kernel set-up runs once per worker process (a worker plugin).

Tile tasks are idempotent (a tile is recomputed and rewritten whole), so retries are safe.
Kernel threads default to the cores left per worker thread, so workers × threads ≤ cores.
Worker processes this run starts (``processes``, ``local_cluster``) die with it
(:func:`die_with_parent`); and a worker that outlives its run anyway writes nothing, because
every tile write first checks that the run still holds the store
(:class:`pipeline.store.layout.StagedOutputs`).
"""

from __future__ import annotations

import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

from pipeline.config.sections import ScheduleConfig
from pipeline.errors import InputError
from pipeline.progress import Progress
from pipeline.scheduling.pipelined import StagedTask, run_pipelined

# Writes are aligned to chunks by construction (pipeline.store.layout checks it); should anything
# still hand Dask irregular chunks to write, fail instead of silently rechunking.
warnings.filterwarnings("error", message="The array uses irregular chunk sizes",
                        category=UserWarning)


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def kernel_threads(schedule: ScheduleConfig, requested: int | None,
                   serialised: bool = False) -> int:
    """Threads per kernel call: ``requested``, or the cores each concurrent call can have.

    Threads of one process whose kernel calls take turns (``serialised`` backends) share all
    cores. On a remote cluster this machine's cores say nothing about the workers', so kernels
    run single-threaded there unless ``requested``: give workers one thread per core.
    """
    if requested:
        return int(requested)
    kind = schedule.kind
    if kind == "distributed" and not schedule.local_cluster:
        return 1
    concurrent = schedule.worker_count
    if kind == "sync" or (kind == "threads" and serialised):
        concurrent = 1
    return max(1, available_cores() // concurrent)


def die_with_parent(parent: int) -> None:
    """Make this worker process die when ``parent`` (the process that started it) does.

    Linux: the parent-death signal, ``prctl(PR_SET_PDEATHSIG, SIGKILL)``; elsewhere a daemon
    thread that watches the parent's id. A parent already gone ends the process at once.
    """
    import signal

    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1: SET_PDEATHSIG
    else:  # pragma: no cover - not Linux
        import threading

        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(0.5)
            os._exit(1)

        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent:
        os._exit(1)


def run_tasks(
    task: Callable[[Any], Any],
    items: Sequence[Any],
    schedule: ScheduleConfig,
    progress: Progress,
    setup: Callable[[], Any] | None = None,
) -> list[Any]:
    """``[task(item) for item in items]`` on the chosen scheduler.

    ``setup`` is called once in every worker process before its first task (kernel start-up).
    """
    if not items:
        return []
    if schedule.kind == "sync":
        if setup:
            setup()
        if isinstance(task, StagedTask):
            return run_pipelined(task, items, progress)
        results = []
        for item in items:
            results.append(task(item))
            progress.advance()
        return results
    if schedule.kind == "distributed":
        return _run_distributed(task, items, schedule, progress, setup)
    return _run_local(task, items, schedule, progress, setup)


@dataclass(frozen=True)
class _WithSetup:
    """A task that runs ``setup`` once per process first (set-up functions are cached)."""

    task: Callable[[Any], Any]
    setup: Callable[[], Any] | None

    def __call__(self, item: Any) -> Any:
        if self.setup is not None:
            self.setup()
        return self.task(item)


def _run_local(task: Callable[[Any], Any], items: Sequence[Any], schedule: ScheduleConfig,
               progress: Progress, setup: Callable[[], Any] | None) -> list[Any]:
    """Dask's ``threads`` or ``processes`` scheduler (Dask is imported here, not at start-up:
    the default ``sync`` runs without it)."""
    import dask
    from dask.callbacks import Callback

    delayed = [dask.delayed(_WithSetup(task, setup), pure=False)(item) for item in items]
    keys = {d.key for d in delayed}

    class TaskProgress(Callback):
        """Advance the progress each time a tile task finishes."""

        def _posttask(self, key: Any, result: Any, dsk: Any, state: Any,
                      worker_id: Any) -> None:
            if key in keys:
                progress.advance()

    extra = ({"initializer": partial(die_with_parent, os.getpid())}
             if schedule.kind == "processes" else {})
    with TaskProgress():
        return list(dask.compute(*delayed, scheduler=schedule.kind,
                                 num_workers=schedule.worker_count, **extra))


def _run_distributed(task: Callable[[Any], Any], items: Sequence[Any], schedule: ScheduleConfig,
                     progress: Progress, setup: Callable[[], Any] | None) -> list[Any]:
    import logging

    from distributed import Client, LocalCluster, as_completed
    from distributed.diagnostics.plugin import WorkerPlugin

    parent = None if (schedule.address or schedule.scheduler_file) else os.getpid()

    class KernelSetup(WorkerPlugin):
        name = "dfd-kernel-setup"

        def setup(self, worker: Any) -> None:
            if parent is not None and os.getppid() == parent:  # a LocalCluster of this run
                die_with_parent(parent)
            if setup is not None:
                setup()

    cluster = None
    try:
        if schedule.address:
            client = Client(schedule.address, timeout=30)
        elif schedule.scheduler_file:
            client = Client(scheduler_file=schedule.scheduler_file, timeout=30)
        else:
            cluster = LocalCluster(n_workers=schedule.worker_count, threads_per_worker=1,
                                   processes=True, dashboard_address="127.0.0.1:0",
                                   silence_logs=logging.ERROR)
            client = Client(cluster)
    except OSError as e:
        raise InputError("--address", f"cannot reach the Dask scheduler ({e})") from None
    try:
        progress.note(f"Dask dashboard: {client.dashboard_link}")
        client.register_plugin(KernelSetup())
        futures = client.map(task, list(items), pure=False, retries=schedule.retries)
        results = {}
        for future in as_completed(futures):
            results[future.key] = future.result()
            progress.advance()
        return [results[f.key] for f in futures]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
