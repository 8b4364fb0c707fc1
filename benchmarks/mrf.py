"""Benchmark of the MRF method against the geometric method, and of the MRF optimisers.

``bench_mrf()`` is the function for ``dfd bench`` to call; ``python -m benchmarks.mrf`` runs
it alone:

- **Accuracy and time** on rendered stacks (``dfd simulate``: 640×480, 13 frames, the demo
  optics, shot and read noise): for each scene × texture, the geometric method and the MRF
  method with each optimiser, on the same backend, one after the other in one process. Reported:
  RMS (Eq. 39), MAE, valid fraction, seconds, the MRF/geometric time ratio and, on staircase
  scenes, the step sharpness of :mod:`benchmarks.step_sharpness`.
- **Energy against sweeps** for each optimiser (ICM and annealing, each on the full-resolution
  grid alone and coarse to fine) on one pair of one stack, plotted to
  ``benchmarks/mrf_energy.png``; the final energies and times go into the results.

Timings are wall-clock on whatever machine runs it; the results record the machine.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import common
from benchmarks.step_sharpness import step_sharpness
from pipeline.config import PipelineConfig, load_pipeline_config
from pipeline.simulate.focus_stack import SimulationSpec
from pipeline.stages.depth import run_depth
from pipeline.stages.evaluate import depth_metrics
from pipeline.store.layout import open_store

SCENES = ("gradient", "staircase", "dome")
TEXTURES = ("gravel", "brick")
PAPER_TABLE_1 = {"geometric": {"rms": 3.3318, "seconds": 53.93},
                 "mrf": {"rms": 5.0129, "seconds": 197.49}}


def rendered_store(root: Path, scene: str, texture: str, width: int, height: int,
                   frames: int, seed: int = 0) -> tuple[Path, Path]:
    """A rendered dump and its store under ``root``, made once and reused."""
    return common.rendered_store(SimulationSpec(scene=scene, texture=texture, width=width,
                                                height=height, frames=frames, seed=seed), root)


def _run(store: Path, dump: Path, config: PipelineConfig) -> dict[str, Any]:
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
    geometric: bool = True,
) -> list[dict[str, Any]]:
    """Geometric and MRF (each optimiser) on every scene × texture, on one backend."""
    rows = []
    for scene in scenes:
        for texture in textures:
            dump, store = rendered_store(root, scene, texture, *size, frames)
            row: dict[str, Any] = {"scene": scene, "texture": texture, "backend": backend}
            if geometric:
                row["geometric"] = _run(store, dump, load_pipeline_config(overrides={
                    "depth": {"backend": backend, "method": "geometric"}}))
            for opt in optimizers:
                cfg = load_pipeline_config(overrides={
                    "depth": {"backend": backend, "method": "mrf"},
                    "mrf": {**(mrf_overrides or {}), "optimizer": opt}})
                row[f"mrf_{opt}"] = _run(store, dump, cfg)
            rows.append(row)
            if progress:
                print(_summary_line(row), flush=True)
    return rows


def backend_times(root: Path, scene: str = "staircase", texture: str = "gravel",
                  backends: tuple[str, ...] = ("numpy", "taichi", "opencl"),
                  optimizers: tuple[str, ...] = ("icm", "sa"),
                  size: tuple[int, int] = (640, 480), frames: int = 13) -> list[dict[str, Any]]:
    """Both methods on each backend that starts here; MRF times also as a multiple of the
    geometric method's on the same backend."""
    from kernels import BackendSpec, get_backend
    from kernels.runtime import BackendUnavailable

    dump, store = rendered_store(root, scene, texture, *size, frames)
    rows = []
    for backend in backends:
        try:
            get_backend(BackendSpec(backend)).operation("mrf_solve")
        except BackendUnavailable as e:
            rows.append({"method": "mrf", "backend": backend, "unavailable": str(e)})
            continue
        geo = {"method": "geometric", "backend": backend, **_run(store, dump, load_pipeline_config(
            overrides={"depth": {"backend": backend, "method": "geometric"}}))}
        rows.append(geo)
        for opt in optimizers:
            cfg = load_pipeline_config(overrides={"depth": {"backend": backend, "method": "mrf"},
                                                  "mrf": {"optimizer": opt}})
            run = _run(store, dump, cfg)
            rows.append({"method": f"mrf_{opt}", "backend": backend, **run,
                         "time_ratio": run["seconds"] / geo["seconds"]})
    for r in rows:
        r.pop("steps", None)
    return rows


def _summary_line(row: dict[str, Any]) -> str:
    parts = [f"{row['scene']:>9} {row['texture']:<7}"]
    for key in [k for k in row if k == "geometric" or k.startswith("mrf_")]:
        r = row[key]
        s = f"{key} rms {1000 * r['rms']:.2f} um v {r['valid_fraction']:.3f} {r['seconds']:.0f} s"
        if "steps" in r:
            s += (f" w {_num(r['steps']['width_mean'], '.2f')}"
                  f" band {_num(r['steps']['band_rms'], '.1f', 1000)}")
        parts.append(s)
    return " | ".join(parts)


def energy_traces(root: Path, scene: str = "staircase", texture: str = "gravel",
                  pair: int = 3, backend: str = "numpy",
                  size: tuple[int, int] = (640, 480), frames: int = 13) -> dict[str, Any]:
    """Energy after every sweep of each optimiser on one pair (finest level for the pyramid)."""
    from kernels import BackendSpec, get_backend
    from kernels.geometric.reference import _levels_needed
    from kernels.mrf import reference as m
    from kernels.scale_space import blur_levels
    from pipeline.methods.base import StackContext
    from pipeline.methods.mrf import MRFMethod
    from pipeline.store.layout import stack_manifest

    dump, store = rendered_store(root, scene, texture, *size, frames)
    group = open_store(store)
    config = load_pipeline_config(overrides={"depth": {"method": "mrf"}})
    plan = MRFMethod().plan(StackContext(group["frames"], stack_manifest(group)), config,
                            BackendSpec(backend))
    tile = plan.compute
    stack = np.asarray(group["frames"][...], np.float32) * np.float32(tile.scale)
    pair = min(pair, len(tile.pairs) - 1)
    (i, j), interval = tile.pairs[pair], tile.intervals[pair]
    need = _levels_needed([(i, j)], [interval], tile.bank)
    lev = {f: blur_levels(stack[f], tile.bank, need[f], "opencv") for f in (i, j)}
    model, *_ = m.pair_model(lev[i], lev[j], stack[i], stack[j], interval, tile.bank,
                             tile.params, tile.noise_sigma, tile.contrast)
    solver = get_backend(BackendSpec(backend)).mrf_solve
    out: dict[str, Any] = {"scene": scene, "texture": texture, "pair": [i, j],
                           "shape": list(model.shape), "levels": model.levels,
                           "backend": backend, "runs": {}}
    for name, params in {
        "ICM": replace(tile.params, optimizer="icm", scales=1),
        "SA": replace(tile.params, optimizer="sa", scales=1),
        "ICM, coarse to fine": replace(tile.params, optimizer="icm"),
        "SA, coarse to fine": replace(tile.params, optimizer="sa"),
    }.items():
        schedule = params.schedule()
        refine = params.schedule(refine=True)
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
    """Energy (nats) after each sweep on the finest grid, one line per optimiser; the right
    panel zooms on the coarse-to-fine runs, relative to the lowest final energy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, zoom) = plt.subplots(1, 2, figsize=(11.0, 4.2), dpi=120)
    styles = {"ICM": "C0--", "SA": "C3--", "ICM, coarse to fine": "C0-",
              "SA, coarse to fine": "C3-"}
    best = min(run["final_energy_nats"] for run in traces["runs"].values())
    for name, run in traces["runs"].items():
        e = np.asarray(run["finest_trace_nats"])
        label = f"{name}: {run['final_energy_nats']:.5g} nats, {run['seconds']:.1f} s"
        ax.plot(np.arange(len(e)), e, styles.get(name, "-"), marker=".", ms=3, label=label)
        if "coarse" in name:
            zoom.plot(np.arange(len(e)), e - best, styles.get(name, "-"), marker=".", ms=3,
                      label=name)
    ax.set_xlabel("sweep on the full-resolution grid (0: its starting labels)")
    ax.set_ylabel("energy E (nats, up to a constant)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    zoom.set_xlabel("sweep on the full-resolution grid")
    zoom.set_ylabel("E − lowest final E (nats)")
    zoom.set_yscale("symlog", linthresh=100)
    zoom.grid(alpha=0.3, which="both")
    zoom.legend(fontsize=8)
    h, w = traces["shape"]
    fig.suptitle(f"MRF energy by optimiser: {traces['scene']}/{traces['texture']}, pair "
                 f"{tuple(traces['pair'])}, {w}×{h}, {traces['levels']} labels "
                 f"({traces['backend']})", fontsize=10)
    fig.tight_layout()
    tmp = out.with_name(out.name + ".partial.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)


def bench_mrf(
    out_dir: Path = Path("benchmarks"),
    data_dir: Path = Path("datasets/generated/bench_mrf"),
    scenes: tuple[str, ...] = SCENES,
    textures: tuple[str, ...] = TEXTURES,
    sa_textures: tuple[str, ...] = ("gravel",),
    backend: str = "auto",
    energy_backend: str = "numpy",
    backends: tuple[str, ...] = ("numpy", "taichi", "opencl"),
    size: tuple[int, int] = (640, 480),
    frames: int = 13,
    write: bool = True,
) -> dict[str, Any]:
    """Run every part; write ``mrf.json``, ``MRF.md`` and ``mrf_energy.png`` into ``out_dir``.

    ICM (the default optimiser) runs on every scene × texture; annealing, several times
    slower, on the ``sa_textures`` only. ``backend`` (``auto``: what ``dfd depth`` picks) runs
    both methods of the comparison; ``backends`` are timed on one stack.
    """
    from kernels import BackendSpec, get_backend

    backend = get_backend(BackendSpec(backend)).name
    energy_backend = get_backend(BackendSpec(energy_backend)).name
    backends = tuple(get_backend(BackendSpec(b)).name if b == "auto" else b for b in backends)
    out_dir.mkdir(parents=True, exist_ok=True)
    data_dir.mkdir(parents=True, exist_ok=True)
    traces = energy_traces(data_dir, backend=energy_backend, size=size, frames=frames)
    if write:
        plot_energy(traces, out_dir / "mrf_energy.png")
    rows = compare_methods(data_dir, scenes, textures, ("icm",), backend, size, frames)
    sa_rows = compare_methods(data_dir, scenes, sa_textures, ("sa",), backend, size, frames,
                              geometric=False, progress=False)
    for row in rows:
        for sa in sa_rows:
            if (sa["scene"], sa["texture"]) == (row["scene"], row["texture"]):
                row["mrf_sa"] = sa["mrf_sa"]
    for row in rows:
        for key in [k for k in row if k.startswith("mrf_")]:
            row[key]["time_ratio"] = row[key]["seconds"] / row["geometric"]["seconds"]
    result = {"machine": common.machine_info(), "paper_table_1": PAPER_TABLE_1, "methods": rows,
              "backends": backend_times(data_dir, backends=backends, size=size, frames=frames),
              "energy": traces}
    if write:
        for name, text in (("mrf.json", json.dumps(result, indent=1)),
                           ("MRF.md", markdown(result))):
            tmp = out_dir / f"{name}.partial"
            tmp.write_text(text)
            tmp.replace(out_dir / name)
    return result


def _num(x: float | None, fmt: str, scale: float = 1.0) -> str:
    """A table cell; "–" where nothing was measurable (e.g. no row free of NaN at a step)."""
    return "–" if x is None else format(scale * x, fmt)


def markdown(result: dict[str, Any]) -> str:
    """The results as the README's tables."""
    m = result["machine"]
    lines = ["# MRF method benchmark (`benchmarks/mrf.py`)", "",
             f"Machine: {common.machine_line(m)} (at the end; times are wall-clock). "
             "Methods compared on the "
             f"`{result['methods'][0]['backend']}` backend, one after the other in one process.",
             "",
             "| scene | texture | geometric RMS (µm) / valid / s | MRF ICM RMS / valid / s (×) "
             "| MRF SA RMS / valid / s (×) |", "| --- | --- | --- | --- | --- |"]

    def cell(r: dict[str, Any] | None) -> str:
        if r is None:
            return "–"
        ratio = f" ({r['time_ratio']:.1f}×)" if "time_ratio" in r else ""
        return f"{1000 * r['rms']:.2f} / {r['valid_fraction']:.3f} / {r['seconds']:.1f}{ratio}"

    for row in result["methods"]:
        lines.append(f"| {row['scene']} | {row['texture']} | {cell(row['geometric'])} | "
                     f"{cell(row.get('mrf_icm'))} | {cell(row.get('mrf_sa'))} |")
    lines += ["", "Steps (staircase): 10-90 % width (px, mean over rows and steps), RMS within "
              "±5 px of the steps and elsewhere (µm), step offset (px, median):", "",
              "| texture | method | width | band RMS | off-band RMS | offset |",
              "| --- | --- | --- | --- | --- | --- |"]
    for row in result["methods"]:
        if row["scene"] != "staircase":
            continue
        for key in [k for k in row if k == "geometric" or k.startswith("mrf_")]:
            st = row[key]["steps"]
            offsets = [s["offset_median"] for s in st["steps"] if s["offset_median"] is not None]
            off = np.median(offsets) if offsets else None
            lines.append(f"| {row['texture']} | {key} | {_num(st['width_mean'], '.2f')} | "
                         f"{_num(st['band_rms'], '.1f', 1000)} | "
                         f"{_num(st['off_band_rms'], '.2f', 1000)} | {_num(off, '+.2f')} |")
    lines += ["", "Backends (staircase/gravel, whole stack; × the geometric method on the "
              "same backend):", "",
              "| method | backend | s | × geometric | RMS (µm) |",
              "| --- | --- | --- | --- | --- |"]
    for r in result["backends"]:
        if "unavailable" in r:
            lines.append(f"| {r['method']} | {r['backend']} | unavailable | | |")
        else:
            ratio = f"{r['time_ratio']:.1f}" if "time_ratio" in r else "1"
            lines.append(f"| {r['method']} | {r['backend']} | {r['seconds']:.1f} | {ratio} | "
                         f"{1000 * r['rms']:.3f} |")
    lines += ["", "Energy by optimiser (one pair, see `mrf_energy.png`):", "",
              "| optimiser | final energy (nats) | s | sweeps per level (coarse first) |",
              "| --- | --- | --- | --- |"]
    for name, run in result["energy"]["runs"].items():
        lines.append(f"| {name} | {run['final_energy_nats']:.0f} | {run['seconds']:.1f} | "
                     f"{run['sweeps_per_level']} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks"))
    ap.add_argument("--data", type=Path, default=Path("datasets/generated/bench_mrf"))
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--textures", default=",".join(TEXTURES))
    ap.add_argument("--sa-textures", default="gravel")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--energy-backend", default="numpy")
    ap.add_argument("--backends", default="numpy,taichi,opencl")
    a = ap.parse_args()
    bench_mrf(a.out, a.data, tuple(a.scenes.split(",")), tuple(a.textures.split(",")),
              tuple(a.sa_textures.split(",")), a.backend, a.energy_backend,
              tuple(a.backends.split(",")))
