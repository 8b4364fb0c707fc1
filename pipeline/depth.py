"""``dfd depth``: run a depth method tile by tile and write ``depth`` and ``confidence``."""

from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from pipeline import __version__
from pipeline.methods import MethodPlan, get_method
from pipeline.methods.base import StackContext
from pipeline.progress import Progress
from pipeline.scheduling import run_tasks
from pipeline.store import StagedOutputs, dfd_attrs, open_store
from pipeline.tiling import TileGrid


@cache
def _frames(store: str) -> zarr.Array:
    """The store's frames, opened once per worker process."""
    return zarr.open_group(store, mode="r", zarr_format=3)["frames"]


@dataclass(frozen=True)
class TileJob:
    """Read one tile plus halo, compute it, write it and its completion record."""

    store: str
    grid: TileGrid
    plan: MethodPlan
    staged: StagedOutputs

    def __call__(self, index: tuple[int, int]) -> tuple[int, int]:
        tile = self.grid.tile_at(*index)
        block = np.asarray(_frames(self.store)[(slice(None),) + tile.block])
        extra = {"origin": (tile.block[0].start, tile.block[1].start)} \
            if self.plan.wants_origin else {}
        self.staged.write_tile(index, tile.region, self.plan.compute(block, tile.inner, **extra))
        return index


def run_depth(
    store: str | Path,
    config: dict[str, Any],
    resume: bool = False,
    quiet: bool = False,
) -> dict[str, Any]:
    """Compute ``depth`` and ``confidence`` (and the method's intermediates) for a store."""
    store = Path(store)
    group = open_store(store)
    meta = dfd_attrs(group)
    frames = group["frames"]
    depth_cfg = config["depth"]
    method = get_method(depth_cfg["method"])
    plan = method.plan(StackContext(frames, meta["manifest"], meta["depth_unit"]), config)

    _, h, w = frames.shape
    chunk = int(frames.chunks[-1])
    grid = TileGrid(h, w, plan.tile or chunk, plan.halo)
    run_info = {"method": method.name, "parameters": plan.parameters,
                "backend": depth_cfg["backend"], "shape": [h, w], "tile": plan.tile or chunk}
    staged = StagedOutputs(store, "depth", plan.outputs, chunk, _jsonable(run_info), resume)
    done = staged.done_tiles()
    todo = [t.index for t in grid if t.index not in done]
    progress = Progress("depth", len(todo), quiet=quiet)
    if done:
        progress.note(f"resuming: {len(done)} of {len(grid)} tiles already done")
    start = time.perf_counter()
    run_tasks(TileJob(str(store), grid, plan, staged), todo,
              depth_cfg.get("scheduler", "sync"), int(depth_cfg.get("workers") or 1), progress)
    elapsed = time.perf_counter() - start
    provenance = {
        "method": method.name, "backend": depth_cfg["backend"], "version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "depth_unit": plan.depth_unit, "parameters": _jsonable(plan.parameters),
    }
    staged.finalize(len(grid), provenance)
    return {"store": str(store), "method": method.name, "tiles": len(grid),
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
