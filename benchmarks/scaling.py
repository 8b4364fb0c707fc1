"""Chunked execution against the in-memory kernel (`make bench-scaling`, issue 5 §7).

On one rendered stack, in one run:

- the in-memory throughput: the method's per-tile function on the whole stack at once;
- the chunked throughput of `dfd depth` (zarr in, tiles with halos, zarr out) and its ratio;
- 1 against 2 workers (threads and processes schedulers);
- the effect of the tile size.

Writes benchmarks/SCALING.md.

    python benchmarks/scaling.py [--size 2048] [--backend auto] [--repeats 2]
"""

from __future__ import annotations

import argparse
import shutil
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from benchmarks.common import machine_info, machine_line, rendered_dump
from kernels import get_backend
from pipeline.config import load_pipeline_config, with_overrides
from pipeline.methods import get_method
from pipeline.methods.base import StackContext
from pipeline.scheduling.schedulers import available_cores
from pipeline.simulate.focus_stack import SimulationSpec
from pipeline.stages.depth import run_depth
from pipeline.store.ingest import ingest
from pipeline.store.layout import open_store, stack_manifest

ROOT = Path(__file__).resolve().parents[1]


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=2048)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    n = args.size
    dump = rendered_dump(SimulationSpec(width=n, height=n, frames=13, mosaic=max(1, n // 1024)))
    base = load_pipeline_config(overrides={"depth": {"backend": args.backend},
                                           "geometric": {"keep_intermediates": False}})
    mpx = n * n / 1e6

    def store_for(tile: int) -> Path:
        store = dump.with_name(f"{dump.name}-scaling-t{tile}.zarr")
        if not store.exists():
            ingest(dump, store, tile=tile, quiet=True)
        return store

    # in memory: the per-tile function on the whole stack, no zarr, no tiles
    store = store_for(512)
    group = open_store(store)
    frames = np.asarray(group["frames"][...])
    cores = available_cores()
    backend = get_backend(base.depth.backend_spec()).spec.with_threads(cores)
    plan = get_method("geometric").plan(StackContext(group["frames"], stack_manifest(group)),
                                        base, backend)
    inner = (slice(0, n), slice(0, n))
    plan.compute(frames[:, :64, :64], (slice(0, 64), slice(0, 64)))  # warm-up / compile
    t_mem = _best(lambda: plan.compute(frames, inner), args.repeats)

    def chunked(tile: int, scheduler: str, workers: int) -> float:
        st = store_for(tile)
        cfg = with_overrides(base, {"schedule": {"scheduler": scheduler, "workers": workers}})

        def once() -> None:
            shutil.rmtree(st / "depth", ignore_errors=True)
            run_depth(st, cfg, quiet=True)

        return _best(once, args.repeats)

    rows = [("in memory (one call)", "–", "–", t_mem)]
    for scheduler, workers in (("sync", 1), ("threads", 1), ("threads", 2), ("processes", 2)):
        rows.append((f"chunked, {scheduler}", str(workers), "512",
                     chunked(512, scheduler, workers)))
    for tile in (256, 1024):
        rows.append(("chunked, threads", "2", str(tile), chunked(tile, "threads", 2)))

    best_chunked = min(t for name, _, _, t in rows[1:])
    lines = [
        "# Chunked execution against the in-memory kernel", "",
        f"{datetime.now(UTC).date()} · {machine_line(machine_info())} · backend "
        f"`{args.backend}` · stack 13 × {n} × {n} uint16, `geometric`, best of "
        f"{args.repeats}. Kernel threads per call = cores / workers.", "",
        "| run | workers | tile | time (s) | Mpixel/s | vs in memory |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
        *[f"| {name} | {w} | {tile} | {t:.2f} | {mpx / t:.2f} | {100 * t_mem / t:.0f} % |"
          for name, w, tile, t in rows],
        "",
        f"Best chunked throughput is {100 * t_mem / best_chunked:.0f} % of the in-memory "
        "kernel (target ≥ 80 %).", "",
    ]
    (ROOT / "benchmarks" / "SCALING.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
