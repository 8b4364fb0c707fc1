"""``dfd depth``: run a depth method tile by tile and write ``depth`` and ``confidence``.

The method defaults to ``geometric`` for calibrated sweeps and ``dff`` for uncalibrated ones
(:func:`pipeline.methods.default_method`). The input is ``registered`` when the store has it
(``dfd register`` ran) and ``frames`` otherwise; ``depth.input`` in the config forces one.
Outputs then live in the registered grid, and their provenance records the input and its crop
(``crop``: ``[y0, x0]`` of the registered grid in the reference frame), so ``dfd eval`` can
crop a full-frame ground truth to match.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from kernels import BackendSpec, BackendUnavailable, get_backend
from pipeline import __version__
from pipeline.config import PipelineConfig
from pipeline.config.sections import ScheduleConfig
from pipeline.errors import InputError
from pipeline.methods import MethodPlan, get_method
from pipeline.methods.base import StackContext
from pipeline.progress import Progress
from pipeline.scheduling.schedulers import kernel_threads, run_tasks
from pipeline.scheduling.tiles import TileGrid
from pipeline.store.layout import (
    StagedOutputs,
    open_store,
    stack_manifest,
    store_array,
    writing,
)


@cache
def _frames(store: str, name: str = "frames") -> zarr.Array:
    """The store's input array, opened once per worker process."""
    return zarr.open_group(store, mode="r", zarr_format=3)[name]


def input_array(group: zarr.Group, choice: str = "auto") -> str:
    """``registered`` when present (or asked for), else ``frames``."""
    registered = store_array(group, "registered") is not None
    if choice == "registered" and not registered:
        raise InputError("registered", "no such array in the store; run `dfd register` first")
    if choice == "auto":
        return "registered" if registered else "frames"
    return choice


def input_provenance(group: zarr.Group, name: str) -> dict[str, Any]:
    """What later stages need to know about the grid an output lives in."""
    if name != "registered":
        return {"input": name, "crop": [0, 0]}
    attrs = dict(group[name].attrs.get("dfd", {}))
    return {"input": name, "crop": list(attrs.get("crop", [0, 0])),
            "reference_frame": attrs.get("reference_frame")}


@dataclass(frozen=True)
class BackendSetup:
    """Start a backend in a worker process before its first tile (cached thereafter)."""

    backend: BackendSpec

    def __call__(self) -> None:
        get_backend(self.backend).describe()


def start_backend(spec: BackendSpec, schedule: ScheduleConfig, where: str = "backend"
                  ) -> BackendSpec:
    """The backend a run uses, started here: ``auto`` resolved, kernel threads set.

    A backend or device that cannot start is an InputError naming ``where`` the user asked
    for it (``--device``, ``DFD_BACKEND``, a config file).
    """
    try:
        backend = get_backend(spec)
        backend.describe()
    except BackendUnavailable as e:
        raise InputError(where, str(e)) from None
    threads = kernel_threads(schedule, spec.threads, backend.serialised)
    return backend.spec.with_threads(threads)


@dataclass(frozen=True)
class TileJob:
    """Read one tile plus halo, compute it, write it and its completion record (three steps,
    which the ``sync`` scheduler overlaps across tiles: pipeline.scheduling.pipelined)."""

    store: str
    source: str
    grid: TileGrid
    plan: MethodPlan
    staged: StagedOutputs

    def read(self, index: tuple[int, int]) -> np.ndarray:
        tile = self.grid.tile_at(*index)
        return np.asarray(_frames(self.store, self.source)[(slice(None),) + tile.block])

    def compute(self, index: tuple[int, int], block: np.ndarray) -> dict[str, np.ndarray]:
        tile = self.grid.tile_at(*index)
        extra = {"origin": (tile.block[0].start, tile.block[1].start)} \
            if self.plan.wants_origin else {}
        return self.plan.compute(block, tile.inner, **extra)

    def write(self, index: tuple[int, int], values: dict[str, np.ndarray]) -> tuple[int, int]:
        self.staged.write_tile(index, self.grid.tile_at(*index).region, values)
        return index

    def __call__(self, index: tuple[int, int]) -> tuple[int, int]:
        return self.write(index, self.compute(index, self.read(index)))


def run_depth(
    store: str | Path,
    config: PipelineConfig,
    resume: bool = False,
    quiet: bool = False,
) -> dict[str, Any]:
    """Compute ``depth`` and ``confidence`` (and the method's intermediates) for a store.

    The store's writer lock is held from the start, so no other command can replace or write
    it while the run plans, computes and publishes.
    """
    store = Path(store)
    open_store(store)  # a missing or foreign store is reported before anything is locked
    with writing(store, "dfd depth"):
        return _run_depth(store, config, resume, quiet)


def _run_depth(store: Path, config: PipelineConfig, resume: bool, quiet: bool
               ) -> dict[str, Any]:
    group = open_store(store)
    manifest = stack_manifest(group)
    key = "device" if config.depth.device else "backend"
    backend = start_backend(config.depth.backend_spec(), config.schedule,
                            config.source_of("depth", key))
    source = input_array(group, config.depth.input)
    frames = group[source]
    name = config.depth.method
    method = get_method(manifest.default_method(config.depth.blur_slope)
                        if name == "auto" else name)
    if config.defocus_map.frame is not None and method.name != "defocus-map":
        raise InputError(config.source_of("defocus_map", "frame"),
                         f"selects the frame of --method defocus-map; {method.name} uses the "
                         "whole stack (leave it out)")
    plan = method.plan(StackContext(frames, manifest), config, backend)
    grid_info = input_provenance(group, source)

    _, h, w = frames.shape
    chunk = int(frames.chunks[-1])
    grid = TileGrid(h, w, plan.tile or chunk, plan.halo)
    run_info = {"method": method.name, "parameters": plan.parameters,
                "backend": backend.name, "shape": [h, w], "tile": plan.tile or chunk,
                **grid_info}
    progress = Progress("depth", 0, quiet=quiet)
    if not resume and StagedOutputs.unfinished(store, "depth"):
        progress.note("discarding an unfinished run (pass --resume to finish it instead)")
    staged = StagedOutputs(store, "depth", plan.outputs, chunk, _jsonable(run_info), resume,
                           progress.note)
    done = staged.done_tiles()
    todo = [t.index for t in grid if t.index not in done]
    progress.total = len(todo)
    if done:
        progress.note(f"resuming: {len(done)} of {len(grid)} tiles already done")
    start = time.perf_counter()
    try:
        run_tasks(TileJob(str(store), source, grid, plan, staged), todo, config.schedule,
                  progress, setup=BackendSetup(backend))
    except BaseException:
        staged.close()  # the unfinished run stays for --resume
        raise
    elapsed = time.perf_counter() - start
    provenance = {
        "method": method.name, "backend": backend.name, "version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "depth_unit": plan.depth_unit, "parameters": _jsonable(plan.parameters),
        **_jsonable(grid_info),
    }
    staged.finalize(len(grid), provenance)
    return {"store": str(store), "method": method.name, "backend": backend.name,
            "tiles": len(grid),
            "computed_tiles": len(todo), "seconds": elapsed, "depth_unit": plan.depth_unit}


def _jsonable(x: Any) -> Any:
    """Plain JSON types (tuples become lists, NumPy scalars numbers)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x
