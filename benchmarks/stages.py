"""Where the OpenCL ``depth_stack`` spends its time, stage by stage, against two rooflines.

One tile of the pipeline (by default the 2048-px tile of ``dfd depth``: the whole 13 × 2048²
render, which needs no halo; ``--tile 1024`` takes a 1024-px tile plus its halo from the
centre) through :func:`kernels.geometric.opencl.profile_depth_stack` on a
profiling queue: device seconds of each kernel (PoCL's event timestamps), summed per stage.
``search`` is timed twice, with the shipped ε and with one search level (ε large), which
splits it into the windowed moments plus the first level, and the later levels.

Work models (per call; counts of what the kernels execute, not of what a plain
implementation would need):

- ``pad``: one load, multiply and store per padded input value.
- ``bank``: 2 FLOPs per tap, per level value of both separable passes, the vertical pass over
  each work-group's columns plus the horizontal halo (as launched); bytes: every level value
  written once, every input value of a work-group read once.
- ``moments``: phase A (the first level's candidates: blend, difference, square, slide in
  and out, horizontal sum) and phase B (P and R of the side-levels the later levels can reach;
  their count is estimated per work-group from the final Δσ, as the kernel does from the first
  level's minimum); bytes: the level rows slid in and out.
- ``later levels``: about 14 FLOPs per candidate and level.
- ``fuse``: the window selection (4 offsets), Eq. 29, 3P² comparisons of the histogram.

Rooflines from the same run: the OpenCL FMA rate and a large copy (``benchmarks/search.py``).
Writes ``benchmarks/STAGES.md``.

    python -m benchmarks.stages [--size 2048] [--tile 2048] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from benchmarks.common import machine_info, machine_line, rendered_store
from benchmarks.search import fma_peak, memory_bandwidth
from kernels import BackendSpec
from kernels.geometric import opencl as gocl
from kernels.geometric.plan import plan_stack
from pipeline.config import load_pipeline_config
from pipeline.methods import get_method
from pipeline.methods.base import StackContext
from pipeline.simulate.focus_stack import SimulationSpec
from pipeline.store.layout import open_store, stack_manifest

ROOT = Path(__file__).resolve().parents[1]


def tile_block(size: int, tile: int):
    """The plan of the geometric method on a render, and the centre tile's block."""
    _, store = rendered_store(SimulationSpec(width=size, height=size, frames=13,
                                             mosaic=max(1, size // 1024)))
    group = open_store(store)
    config = load_pipeline_config(overrides={"depth": {"backend": "opencl"}})
    plan = get_method("geometric").plan(StackContext(group["frames"], stack_manifest(group)),
                                        config, BackendSpec("opencl"))
    c, h = plan.compute, plan.halo
    y0 = max(0, size // 2 - tile // 2 - h)
    block = np.asarray(group["frames"][:, y0 : y0 + tile + 2 * h, y0 : y0 + tile + 2 * h])
    return c, block


def work_model(c, block: np.ndarray, delta: np.ndarray, strips: gocl._Strips) -> dict:
    """FLOPs and bytes of each stage for this call (see the module docstring)."""
    plan = plan_stack(c.pairs, c.intervals, c.bank, c.params, c.noise_sigma)
    _, h, w = block.shape
    vw, wr, rows = strips.dev.vw, plan.window_radius, strips.rows
    n_strips = -(-h // rows)
    lev = n_strips * strips.lev_rows * strips.lev_cols  # level values per plane
    groups = strips.lev_cols // strips.bank_cols
    flops = {"pad": 0.0, "bank": 0.0, "moments": 0.0, "later levels": 0.0, "fuse": 0.0}
    bytes_ = dict.fromkeys(flops, 0.0)
    src = n_strips * len(plan.need) * strips.src_rows * strips.src_cols
    flops["pad"], bytes_["pad"] = src, src * (4 + block.itemsize)
    for levels in plan.need.values():
        for k in range(levels):
            r = c.bank.radii[k]
            vert = groups * -(-(strips.bank_cols + 2 * r + vw) // vw) * vw  # vertical pass
            rows_in = n_strips * strips.lev_rows / gocl.BANK_ROWS * (gocl.BANK_ROWS + 2 * r)
            flops["bank"] += 2 * (2 * r + 1) * n_strips * strips.lev_rows * (vert
                                                                             + strips.lev_cols)
            bytes_["bank"] += 4 * (lev + rows_in * vert)
    pixels = h * w
    ls = strips.ls
    for index, (p, (alpha, beta)) in enumerate(zip(plan.pairs, c.intervals, strict=True)):
        # phase A: NPTS + 1 candidates; phase B: the side-levels each work-group reaches
        flops["moments"] += pixels * (plan.points + 1) * (2 * 6 + 2 + 2 * wr)
        table = gocl._reach_table(p, c.bank, plan.points).reshape(-1, 4)
        step = (beta - alpha) / plan.points
        b = np.clip(np.round((delta[index] - alpha) / step), 0, plan.points).astype(int)
        levels = 0.0
        for y in range(0, h, strips.rows):
            for x in range(0, w, ls):
                t = table[np.unique(b[y : y + rows, x : x + ls])]
                neg = max(0, t[:, 1].max() - t[:, 0].min() + 2)
                pos = max(0, t[:, 3].max() - t[:, 2].min() + 2)
                levels += (neg + pos) * min(rows, h - y) * min(ls, w - x)
        flops["moments"] += levels * 2 * (2 * 3 + 2 + 2 * wr)
        bytes_["moments"] += 4 * ((plan.points + 1) * 6 * pixels + 2 * levels)
        flops["later levels"] += pixels * (p.search_levels - 1) * (plan.points - 1) * 14
        bytes_["later levels"] += 4 * 3 * pixels  # Δσ, residual, confidence to the ring
    n_pairs = len(plan.pairs)
    flops["fuse"] = pixels * n_pairs * (4 * 4 + 12 + 3 * n_pairs * 2 + 8)
    bytes_["fuse"] = pixels * (4 * n_pairs * 3 * 3 + 8)
    return {"flops": flops, "bytes": bytes_}


def profile(c, block: np.ndarray, repeats: int, one_level: bool) -> dict[str, float]:
    params = replace(c.params, epsilon=1e9) if one_level else c.params
    best: dict[str, float] = {}
    for _ in range(repeats + 1):  # the first call compiles
        _, seconds = gocl.profile_depth_stack(
            block, c.pairs, c.intervals, c.bank, params, c.noise_sigma, c.depth_maps,
            c.depth_range, c.fusion.bins, c.fusion.min_confidence, scale=c.scale,
            threads=c.backend.threads)
        best = {k: min(v, best.get(k, np.inf)) for k, v in seconds.items()}
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=2048)
    ap.add_argument("--tile", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "STAGES.md")
    args = ap.parse_args()
    load_start = os.getloadavg()
    c, block = tile_block(args.size, args.tile)
    full = profile(c, block, args.repeats, one_level=False)
    first = profile(c, block, args.repeats, one_level=True)
    out = gocl.depth_stack(block, c.pairs, c.intervals, c.bank, c.params, c.noise_sigma,
                           c.depth_maps, c.depth_range, c.fusion.bins, c.fusion.min_confidence,
                           scale=c.scale, keep_pairs=True)
    plan = plan_stack(c.pairs, c.intervals, c.bank, c.params, c.noise_sigma)
    ctx, queue = gocl.opencl_context(None, c.backend.threads)
    strips = gocl._Strips(ctx, queue, block, c.scale, plan, c.bank, c.params, c.noise_sigma,
                          None, False)
    model = work_model(c, block, out.pairs.delta_sigma, strips)
    seconds = {"pad": full.get("pad", 0.0), "bank": full["bank"],
               "moments": first["search"], "later levels": max(0.0, full["search"]
                                                               - first["search"]),
               "fuse": full["fuse"]}
    fma = fma_peak(c.backend.threads)
    copy = memory_bandwidth()
    total = sum(seconds.values())
    n, h, w = block.shape
    lines = [
        "# Stages of the OpenCL `depth_stack`, against the rooflines",
        "",
        "Written by `python -m benchmarks.stages`; numbers from the latest run.",
        "",
        f"- date: {datetime.now(UTC).isoformat(timespec='seconds')}",
        f"- machine: {machine_line(machine_info())}",
        f"- load average at start / end: {[round(x, 2) for x in load_start]} / "
        f"{[round(x, 2) for x in os.getloadavg()]} (a shared machine: device times stretch "
        "with other engineers' load; shares and rates are of this run)",
        f"- input: the centre tile of a 13 × {args.size}² render, {args.tile} px plus the "
        f"method's halo within the image: {n} × {h} × {w} uint16, {len(c.pairs)} pairs, the "
        "`dfd depth` defaults; PoCL event times, best of "
        f"{args.repeats} calls; `moments` is the search kernel with one search level, "
        "`later levels` the rest of it",
        f"- rooflines of this run: FMA rate {fma['gflops']:.0f} GFLOP/s (OpenCL), copy "
        f"{copy:.1f} GB/s (one thread, read + write)" if fma else "- no OpenCL FMA rate",
        "",
        "| stage | device s | share | GFLOP | GFLOP/s | of FMA peak | GB | GB/s |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for stage, t in seconds.items():
        gf, gb = model["flops"][stage] / 1e9, model["bytes"][stage] / 1e9
        rate = gf / t if t else 0.0
        peak = f"{100 * rate / fma['gflops']:.1f} %" if fma else ""
        lines.append(f"| {stage} | {t:.3f} | {100 * t / total:.0f} % | {gf:.2f} | {rate:.1f} "
                     f"| {peak} | {gb:.2f} | {gb / t if t else 0:.1f} |")
    lines += [f"| **all** | **{total:.3f}** | | | | | | |", ""]
    args.out.write_text("\n".join(lines))
    print(args.out.read_text())


if __name__ == "__main__":
    main()
