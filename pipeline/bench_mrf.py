"""Benchmark of the MRF method against the geometric method, and of the MRF optimisers.

``bench_mrf()`` is what ``dfd bench`` calls (``python -m pipeline.bench_mrf`` runs it alone):

- **Accuracy and time** on rendered stacks (``dfd simulate``: 640×480, 13 frames, the demo
  optics, shot and read noise): for each scene × texture, the geometric method and the MRF
  method with each optimiser, on the same backend, one after the other in one process. Reported:
  RMS (Eq. 39), MAE, valid fraction, seconds, the MRF/geometric time ratio and, on staircase
  scenes, the step sharpness of :mod:`pipeline.step_sharpness`.
- **Energy against sweeps** for each optimiser (ICM and annealing, each on the full-resolution
  grid alone and coarse to fine) on one pair of one stack, plotted to
  ``benchmarks/mrf_energy.png``; the final energies and times go into the results.

Timings are wall-clock on whatever machine runs it; the results record the machine.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import load_pipeline_config
from pipeline.depth import run_depth
from pipeline.evaluate import depth_metrics
from pipeline.ingest import ingest
from pipeline.simulate import SimulationSpec, simulate
from pipeline.step_sharpness import step_sharpness
from pipeline.store import open_store

SCENES = ("gradient", "staircase", "dome")
TEXTURES = ("gravel", "brick")
PAPER_TABLE_1 = {"geometric": {"rms": 3.3318, "seconds": 53.93},
                 "mrf": {"rms": 5.0129, "seconds": 197.49}}


def rendered_store(root: Path, scene: str, texture: str, width: int, height: int,
                   frames: int, seed: int = 0) -> tuple[Path, Path]:
    """A rendered dump and its store under ``root``, made once and reused."""
    name = f"{scene}_{texture}_{width}x{height}_{frames}"
    dump, store = root / name, root / f"{name}.zarr"
    if not (dump / "ground_truth_depth.npy").exists():
        simulate(SimulationSpec(scene=scene, texture=texture, width=width, height=height,
                                frames=frames, seed=seed), dump, overwrite=True, quiet=True)
    if not store.exists():
        ingest(dump, store, overwrite=True, quiet=True)
    return dump, store


def _run(store: Path, dump: Path, config: dict[str, Any]) -> dict[str, Any]:
    start = time.perf_counter()
    run_depth(store, config, quiet=True)
    seconds = time.perf_counter() - start
    depth = np.asarray(open_store(store)["depth"][...], np.float64)
    truth = np.load(dump / "ground_truth_depth.npy").astype(np.float64)
    out = {"seconds": seconds, **depth_metrics(depth, truth)}
    if "staircase" in dump.name:
        out["steps"] = step_sharpness(depth, truth)
    return out


def compare_methods(
    root: Path,
    scenes: tuple[str, ...] = SCENES,
    textures: tuple[str, ...] = TEXTURES,
    optimizers: tuple[str, ...] = ("icm", "sa"),
    backend: str = "numpy",
    size: tuple[int, int] = (640, 480),
    frames: int = 13,
    mrf_overrides: dict[str, Any] | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Geometric and MRF (each optimiser) on every scene × texture, on one backend."""
    rows = []
    for scene in scenes:
        for texture in textures:
            dump, store = rendered_store(root, scene, texture, *size, frames)
            row: dict[str, Any] = {"scene": scene, "texture": texture, "backend": backend}
            base = load_pipeline_config(overrides={"depth": {"backend": backend}})
            row["geometric"] = _run(store, dump, {**base, "depth": {**base["depth"],
                                                                   "method": "geometric"}})
            for opt in optimizers:
                cfg = load_pipeline_config(overrides={
                    "depth": {"backend": backend, "method": "mrf"},
                    "mrf": {**(mrf_overrides or {}), "optimizer": opt}})
                result = _run(store, dump, cfg)
                result["time_ratio"] = result["seconds"] / row["geometric"]["seconds"]
                row[f"mrf_{opt}"] = result
            rows.append(row)
            if progress:
                print(_summary_line(row), flush=True)
    return rows


def _summary_line(row: dict[str, Any]) -> str:
    parts = [f"{row['scene']:>9} {row['texture']:<7}"]
    for key in [k for k in row if k == "geometric" or k.startswith("mrf_")]:
        r = row[key]
        s = f"{key} rms {1000 * r['rms']:.2f} um v {r['valid_fraction']:.3f} {r['seconds']:.0f} s"
        if "steps" in r:
            s += f" w {r['steps']['width_mean']:.2f} band {1000 * r['steps']['band_rms']:.1f}"
        parts.append(s)
    return " | ".join(parts)


def energy_traces(root: Path, scene: str = "staircase", texture: str = "gravel",
                  pair: int = 3, backend: str = "numpy",
                  crop: tuple[slice, slice] | None = None) -> dict[str, Any]:
    """Energy after every sweep of each optimiser on one pair (finest level for the pyramid)."""
    from kernels import get_backend
    from kernels import mrf as m
    from kernels.geometric import _levels_needed
    from kernels.scale_space import blur_levels
    from pipeline.methods.base import StackContext
    from pipeline.methods.mrf import MRFMethod
    from pipeline.store import dfd_attrs

    dump, store = rendered_store(root, scene, texture, 640, 480, 13)
    group = open_store(store)
    meta = dfd_attrs(group)
    config = load_pipeline_config(overrides={"depth": {"method": "mrf"}})
    plan = MRFMethod().plan(StackContext(group["frames"], meta["manifest"], meta["depth_unit"]),
                            config)
    tile = plan.compute
    frames = np.asarray(group["frames"][...], np.float32) * np.float32(tile.scale)
    if crop is not None:
        frames = frames[(slice(None),) + crop]
    (i, j), interval = tile.pairs[pair], tile.intervals[pair]
    need = _levels_needed([(i, j)], [interval], tile.bank)
    lev = {f: blur_levels(frames[f], tile.bank, need[f]) for f in (i, j)}
    model, *_ = m.pair_model(lev[i], lev[j], frames[i], frames[j], interval, tile.bank,
                             tile.params, tile.noise_sigma, tile.contrast)
    solver = get_backend(backend).mrf_solve
    out: dict[str, Any] = {"scene": scene, "texture": texture, "pair": [i, j],
                           "shape": list(model.shape), "levels": model.levels,
                           "backend": backend, "runs": {}}
    for name, params in {
        "ICM": replace(tile.params, optimizer="icm", scales=1),
        "SA": replace(tile.params, optimizer="sa", scales=1),
        "ICM, coarse to fine": replace(tile.params, optimizer="icm"),
        "SA, coarse to fine": replace(tile.params, optimizer="sa"),
    }.items():
        schedule = m.Schedule.from_params(params)
        refine = m.Schedule.from_params(params, refine=True)
        start = time.perf_counter()
        final, _ = m.solve_coarse_to_fine(model, schedule, params.scales, solver, refine=refine)
        seconds = time.perf_counter() - start
        _, levels = m.solve_coarse_to_fine(model, schedule, params.scales, solver, trace=True,
                                           refine=refine)
        out["runs"][name] = {
            "seconds": seconds, "final_energy_nats": m.energy(model, final.labels)
            / m.ENERGY_SCALE,
            "finest_trace_nats": [e / m.ENERGY_SCALE for e in levels[-1].energies],
            "sweeps_per_level": [r.sweeps for r in levels]}
    return out


def plot_energy(traces: dict[str, Any], out: Path) -> None:
    """Energy (nats) after each sweep on the finest grid, one line per optimiser."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=120)
    styles = {"ICM": "C0--", "SA": "C3--", "ICM, coarse to fine": "C0-",
              "SA, coarse to fine": "C3-"}
    for name, run in traces["runs"].items():
        e = np.asarray(run["finest_trace_nats"])
        ax.plot(np.arange(len(e)), e, styles.get(name, "-"), marker=".", ms=3,
                label=f"{name}: {run['final_energy_nats']:.4g} nats, {run['seconds']:.1f} s")
    ax.set_xlabel("sweep on the full-resolution grid (0: its starting labels)")
    ax.set_ylabel("energy E (nats, up to a constant)")
    ax.set_yscale("log")
    h, w = traces["shape"]
    ax.set_title(f"MRF energy by optimiser: {traces['scene']}/{traces['texture']}, pair "
                 f"{tuple(traces['pair'])}, {w}×{h}, {traces['levels']} labels "
                 f"({traces['backend']})", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = out.with_name(out.name + ".partial.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)


def machine() -> dict[str, Any]:
    return {"platform": platform.platform(), "python": platform.python_version(),
            "cpus": os.cpu_count(), "load_average": list(os.getloadavg())}


def bench_mrf(
    out_dir: Path = Path("benchmarks"),
    data_dir: Path = Path("datasets/generated/bench_mrf"),
    scenes: tuple[str, ...] = SCENES,
    textures: tuple[str, ...] = TEXTURES,
    optimizers: tuple[str, ...] = ("icm", "sa"),
    backend: str = "numpy",
    energy_backend: str = "numpy",
) -> dict[str, Any]:
    """Run both parts, write ``mrf.json`` and ``mrf_energy.png`` into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    data_dir.mkdir(parents=True, exist_ok=True)
    traces = energy_traces(data_dir, backend=energy_backend)
    plot_energy(traces, out_dir / "mrf_energy.png")
    rows = compare_methods(data_dir, scenes, textures, optimizers, backend)
    result = {"machine": machine(), "paper_table_1": PAPER_TABLE_1, "methods": rows,
              "energy": traces}
    (out_dir / "mrf.json").write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks"))
    ap.add_argument("--data", type=Path, default=Path("datasets/generated/bench_mrf"))
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--textures", default=",".join(TEXTURES))
    ap.add_argument("--optimizers", default="icm,sa")
    ap.add_argument("--backend", default="numpy")
    ap.add_argument("--energy-backend", default="numpy")
    a = ap.parse_args()
    bench_mrf(a.out, a.data, tuple(a.scenes.split(",")), tuple(a.textures.split(",")),
              tuple(a.optimizers.split(",")), a.backend, a.energy_backend)
