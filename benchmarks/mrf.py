"""Benchmark of the MRF method against the geometric method, and of the MRF optimisers.

``bench_mrf()`` is the function for ``dfd bench`` to call; ``python -m benchmarks.mrf`` runs
it alone:

- **Accuracy and time** on rendered stacks (``dfd simulate``: 640×480, 13 frames, the demo
  optics, shot and read noise): for each scene × texture, the geometric method and the MRF
  method with each optimiser, on the same backend, one after the other in one process.
  Reported: RMS (Eq. 39) over the pixels each method calls valid, as % of the true depth range,
  the valid fraction, both methods' RMS **at equal coverage** (each at the smaller of the two
  valid fractions, most confident pixels first: :mod:`benchmarks.sparsification`), wall and CPU
  seconds, the MRF/geometric time ratios and, on staircase scenes, the step sharpness of
  :mod:`benchmarks.step_sharpness`.
- **Backends**: both methods on each backend on one stack, MRF times as multiples of the
  geometric method's on the same backend.
- **Energy against sweeps** for each optimiser (ICM and annealing, each on the full-resolution
  grid alone and coarse to fine, annealing also with its stop on a converged energy) on one
  stack's model, plotted to ``benchmarks/mrf_energy.png``.
- **Sparsification curves** of both methods on every stack, plotted to
  ``benchmarks/mrf_sparsification.png``.

Timings are wall-clock and CPU (``time.process_time``, all threads of the process) on
whatever machine runs it; the results record the machine and its load.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import common
from benchmarks.sparsification import at_equal_coverage, plot_curves, sparsification_curve
from benchmarks.step_sharpness import step_sharpness
from pipeline.config import PipelineConfig, load_pipeline_config
from pipeline.simulate.focus_stack import SimulationSpec
from pipeline.stages.depth import run_depth
from pipeline.stages.evaluate import depth_metrics
from pipeline.store.layout import open_store

SCENES = ("gradient", "staircase", "dome", "waves")
TEXTURES = ("gravel", "grass", "brick", "retina", "moon", "immunohistochemistry")
CONVERGE = 1e-3  # nats per pixel: the annealing stop the energy benchmark also runs
PAPER_TABLE_1 = {"geometric": {"rms": 3.3318, "seconds": 53.93},
                 "mrf": {"rms": 5.0129, "seconds": 197.49}}


def rendered_store(root: Path, scene: str, texture: str, width: int, height: int,
                   frames: int, seed: int = 0) -> tuple[Path, Path]:
    """A rendered dump and its store under ``root``, made once and reused."""
    return common.rendered_store(SimulationSpec(scene=scene, texture=texture, width=width,
                                                height=height, frames=frames, seed=seed), root)


def _run(store: Path, dump: Path, config: PipelineConfig) -> dict[str, Any]:
    wall, cpu = time.perf_counter(), time.process_time()
    run_depth(store, config, quiet=True)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    group = open_store(store)
    depth = np.asarray(group["depth"][...], np.float64)
    truth = common.ground_truth(dump)
    out = {"seconds": wall, "cpu_seconds": cpu, **depth_metrics(depth, truth),
           "curve": sparsification_curve(depth, np.asarray(group["confidence"][...]), truth)}
    if "staircase" in dump.name:
        out["steps"] = step_sharpness(depth, truth)
    return out


def _config(backend: str, method: str, mrf: dict[str, Any] | None = None) -> PipelineConfig:
    overrides: dict[str, Any] = {"depth": {"backend": backend, "method": method}}
    if mrf:
        overrides["mrf"] = mrf
    return load_pipeline_config(overrides=overrides)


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
            row: dict[str, Any] = {"scene": scene, "texture": texture, "backend": backend,
                                   "range": float(np.ptp(common.ground_truth(dump)))}
            if geometric:
                row["geometric"] = _run(store, dump, _config(backend, "geometric"))
            for opt in optimizers:
                row[f"mrf_{opt}"] = _run(store, dump, _config(
                    backend, "mrf", {**(mrf_overrides or {}), "optimizer": opt}))
            rows.append(row)
            if progress:
                print(_summary_line(row), file=sys.stderr, flush=True)
    return rows


def backend_times(root: Path, scene: str = "staircase", texture: str = "gravel",
                  backends: tuple[str, ...] = ("numpy", "taichi", "opencl"),
                  optimizers: tuple[str, ...] = ("icm", "sa"),
                  size: tuple[int, int] = (640, 480), frames: int = 13) -> list[dict[str, Any]]:
    """Both methods on each backend that starts here; MRF times also as a multiple of the
    geometric method's on the same backend, wall and CPU."""
    from kernels import BackendSpec, get_backend
    from kernels.runtime import BackendUnavailable

    dump, store = rendered_store(root, scene, texture, *size, frames)
    span = float(np.ptp(common.ground_truth(dump)))
    rows = []
    for backend in backends:
        try:
            get_backend(BackendSpec(backend)).operation("mrf_solve")
        except BackendUnavailable as e:
            rows.append({"method": "mrf", "backend": backend, "unavailable": str(e)})
            continue
        geo = {"method": "geometric", "backend": backend,
               **_run(store, dump, _config(backend, "geometric"))}
        rows.append(geo)
        for opt in optimizers:
            run = _run(store, dump, _config(backend, "mrf", {"optimizer": opt}))
            rows.append({"method": f"mrf_{opt}", "backend": backend, **run,
                         "time_ratio": run["seconds"] / geo["seconds"],
                         "cpu_ratio": run["cpu_seconds"] / geo["cpu_seconds"]})
    for r in rows:
        r.pop("steps", None)
        r.pop("curve", None)
        if "rms" in r:
            r["rms_of_range"] = r["rms"] / span
    return rows


def _pct(x: float | None, digits: int = 2) -> str:
    return "–" if x is None else f"{100 * x:.{digits}f}"


def _summary_line(row: dict[str, Any]) -> str:
    parts = [f"{row['scene']:>9} {row['texture']:<8}"]
    for key in [k for k in row if k == "geometric" or k.startswith("mrf_")]:
        r = row[key]
        s = (f"{key} {_pct(r['rms'] / row['range'])} % v {r['valid_fraction']:.3f} "
             f"{r['seconds']:.1f} s ({r['cpu_seconds']:.1f} cpu)")
        if "steps" in r:
            s += f" w {_num(r['steps']['width_mean'], '.2f')}"
        parts.append(s)
    return " | ".join(parts)


def energy_traces(root: Path, scene: str = "staircase", texture: str = "gravel",
                  backend: str = "numpy", size: tuple[int, int] = (640, 480),
                  frames: int = 13) -> dict[str, Any]:
    """Energy after every sweep of each optimiser on one stack's model (finest level for the
    pyramid)."""
    from kernels import BackendSpec, get_backend
    from kernels.mrf import reference as m
    from kernels.mrf.stack import StackData, stack_model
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
    data = StackData(stack, tile.pairs, tile.intervals, tile.sweep, tile.depth_range,
                     tile.bank, tile.noise_sigma)
    model, _ = stack_model(data, tile.params, tile.contrast)
    solver = get_backend(BackendSpec(backend)).mrf_solve
    out: dict[str, Any] = {"scene": scene, "texture": texture, "pairs": len(tile.pairs),
                           "shape": list(model.shape), "levels": model.levels,
                           "backend": backend, "runs": {}}
    sa = replace(tile.params, optimizer="sa")
    for name, params in {
        "ICM": replace(tile.params, optimizer="icm", scales=1),
        "SA": replace(sa, scales=1),
        "ICM, coarse to fine": replace(tile.params, optimizer="icm"),
        "SA, coarse to fine": sa,
        "SA, coarse to fine, converge": replace(sa, converge=CONVERGE),
    }.items():
        schedule, refine = params.schedule(), params.schedule(refine=True)
        wall, cpu = time.perf_counter(), time.process_time()
        final, _ = m.solve_coarse_to_fine(model, schedule, params.scales, solver, refine=refine)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        _, levels = m.solve_coarse_to_fine(model, schedule, params.scales, solver, trace=True,
                                           refine=refine)
        out["runs"][name] = {
            "seconds": wall, "cpu_seconds": cpu,
            "final_energy_nats": m.energy(model, final.labels) / m.ENERGY_SCALE,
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
              "SA, coarse to fine": "C3-", "SA, coarse to fine, converge": "C2-"}
    best = min(run["final_energy_nats"] for run in traces["runs"].values())
    for name, run in traces["runs"].items():
        e = np.asarray(run["finest_trace_nats"])
        label = f"{name}: {run['final_energy_nats']:.6g} nats, {run['seconds']:.1f} s"
        ax.plot(np.arange(len(e)), e, styles.get(name, "-"), marker=".", ms=3, label=label)
        if "coarse" in name:
            zoom.plot(np.arange(len(e)), e - best, styles.get(name, "-"), marker=".", ms=3,
                      label=name)
    ax.set_xlabel("sweep on the full-resolution grid (0: its starting labels)")
    ax.set_ylabel("energy E (nats, up to a constant)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    zoom.set_xlabel("sweep on the full-resolution grid")
    zoom.set_ylabel("E − lowest final E (nats)")
    zoom.set_yscale("symlog", linthresh=100)
    zoom.grid(alpha=0.3, which="both")
    zoom.legend(fontsize=7)
    h, w = traces["shape"]
    fig.suptitle(f"MRF energy by optimiser: {traces['scene']}/{traces['texture']}, "
                 f"{traces['pairs']} pairs in one model, {w}×{h}, {traces['levels']} depth "
                 f"labels ({traces['backend']})", fontsize=10)
    fig.tight_layout()
    tmp = out.with_name(out.name + ".partial.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)


def bench_mrf(
    out_dir: Path = Path("benchmarks"),
    data_dir: Path | None = None,
    scenes: tuple[str, ...] = SCENES,
    textures: tuple[str, ...] = TEXTURES,
    sa_textures: tuple[str, ...] = ("gravel",),
    backend: str = "auto",
    energy_backend: str = "auto",
    backends: tuple[str, ...] = ("numpy", "taichi", "opencl"),
    size: tuple[int, int] = (640, 480),
    frames: int = 13,
    write: bool = True,
) -> dict[str, Any]:
    """Run every part; write ``mrf.json``, ``MRF.md``, ``mrf_energy.png`` and
    ``mrf_sparsification.png`` into ``out_dir``. Renders go to ``data_dir`` (default: the
    shared render cache of :mod:`benchmarks.common`).

    ICM (the default optimiser) runs on every scene × texture; annealing on the
    ``sa_textures`` only. ``backend`` (``auto``: what ``dfd depth`` picks) runs both methods of
    the comparison; ``backends`` are timed on one stack.
    """
    from kernels import BackendSpec, get_backend

    backend = get_backend(BackendSpec(backend)).name
    energy_backend = get_backend(BackendSpec(energy_backend)).name
    backends = tuple(get_backend(BackendSpec(b)).name if b == "auto" else b for b in backends)
    out_dir.mkdir(parents=True, exist_ok=True)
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
    curves = {}
    for row in rows:
        name = f"{row['scene']}/{row['texture']}"
        curves[name] = {k: row[k]["curve"] for k in row if k == "geometric"
                        or k.startswith("mrf_")}
        for key in [k for k in row if k.startswith("mrf_")]:
            r, g = row[key], row["geometric"]
            r["time_ratio"] = r["seconds"] / g["seconds"]
            r["cpu_ratio"] = r["cpu_seconds"] / g["cpu_seconds"]
            f, mine, theirs = at_equal_coverage(r["curve"], g["curve"])
            r["equal_coverage"] = {"fraction": f, "rms": mine, "geometric_rms": theirs}
    if write:
        plot_curves({name: {m: c.sampled() for m, c in group.items()}
                     for name, group in curves.items()},
                    out_dir / "mrf_sparsification.png", "RMS of the kept pixels (depth units)",
                    "Sparsification: geometric and MRF (benchmarks/mrf.py)")
    for row in rows:
        for key in [k for k in row if k == "geometric" or k.startswith("mrf_")]:
            row[key].pop("curve")
    result = {"machine": common.machine_info(), "paper_table_1": PAPER_TABLE_1,
              "methods": rows, "energy": traces,
              "backends": backend_times(data_dir, backends=backends, size=size, frames=frames)}
    if write:
        for name, text in (("mrf.json", json.dumps(result, indent=1, default=float)),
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
    rows = result["methods"]
    lines = ["# MRF method benchmark (`benchmarks/mrf.py`)", "",
             f"Machine: {common.machine_line(result['machine'])}. Methods compared on the "
             f"`{rows[0]['backend']}` backend, one after the other in one process; the machine "
             "is shared, so wall times are noisy and CPU times (all threads) are given too. "
             "RMS (Eq. 39) over the pixels each method calls valid, as % of the true depth "
             "range; *at equal coverage*: both methods' most confident pixels, as many as the "
             "method with fewer valid pixels has.", "",
             "| scene | texture | geometric RMS % / valid | MRF ICM RMS % / valid | "
             "at equal coverage: fraction, geometric / MRF | geometric s (CPU) | "
             "MRF ICM s (CPU), × geometric | MRF SA RMS % / valid, s (CPU), × geometric |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        g, icm, sa = row["geometric"], row.get("mrf_icm"), row.get("mrf_sa")
        span = row["range"]
        eq = icm["equal_coverage"] if icm else None
        eq_cell = ("–" if eq is None else f"{eq['fraction']:.3f}: "
                   f"{_num(eq['geometric_rms'], '.2f', 100 / span)} / "
                   f"{_num(eq['rms'], '.2f', 100 / span)}")

        def acc(r: dict[str, Any] | None, span: float = span) -> str:
            return "–" if r is None else f"{_pct(r['rms'] / span)} / {r['valid_fraction']:.3f}"

        def tm(r: dict[str, Any] | None) -> str:
            if r is None:
                return "–"
            ratio = (f", {r['time_ratio']:.1f}× ({r['cpu_ratio']:.1f}× CPU)"
                     if "time_ratio" in r else "")
            return f"{r['seconds']:.1f} ({r['cpu_seconds']:.1f}){ratio}"

        sa_cell = "–" if sa is None else f"{acc(sa)}, {tm(sa)}"
        lines.append(f"| {row['scene']} | {row['texture']} | {acc(g)} | {acc(icm)} | {eq_cell} "
                     f"| {tm(g)} | {tm(icm)} | {sa_cell} |")
    lines += ["", "Steps (staircase): 10-90 % width (px, mean over rows and steps), RMS within "
              "±5 px of the steps and elsewhere (% of range), step offset (px, median):", "",
              "| texture | method | width | band RMS | off-band RMS | offset |",
              "| --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        if row["scene"] != "staircase":
            continue
        for key in [k for k in row if k == "geometric" or k.startswith("mrf_")]:
            st = row[key]["steps"]
            offsets = [s["offset_median"] for s in st["steps"] if s["offset_median"] is not None]
            off = np.median(offsets) if offsets else None
            lines.append(f"| {row['texture']} | {key} | {_num(st['width_mean'], '.2f')} | "
                         f"{_num(st['band_rms'], '.2f', 100 / row['range'])} | "
                         f"{_num(st['off_band_rms'], '.2f', 100 / row['range'])} | "
                         f"{_num(off, '+.2f')} |")
    lines += ["", "Backends (staircase/gravel, whole stack; × the geometric method on the "
              "same backend, wall and CPU):", "",
              "| method | backend | s (CPU) | × geometric (CPU) | RMS % of range |",
              "| --- | --- | --- | --- | --- |"]
    for r in result["backends"]:
        if "unavailable" in r:
            lines.append(f"| {r['method']} | {r['backend']} | unavailable | | |")
        else:
            ratio = (f"{r['time_ratio']:.1f} ({r['cpu_ratio']:.1f})" if "time_ratio" in r
                     else "1")
            lines.append(f"| {r['method']} | {r['backend']} | {r['seconds']:.1f} "
                         f"({r['cpu_seconds']:.1f}) | {ratio} | {_pct(r['rms_of_range'], 3)} |")
    e = result["energy"]
    lines += ["", f"Energy by optimiser (the {e['scene']}/{e['texture']} stack's model, "
              f"{e['backend']}; see `mrf_energy.png`):", "",
              "| optimiser | final energy (nats) | s (CPU) | sweeps per level (coarse first) |",
              "| --- | --- | --- | --- |"]
    for name, run in e["runs"].items():
        lines.append(f"| {name} | {run['final_energy_nats']:.0f} | {run['seconds']:.1f} "
                     f"({run['cpu_seconds']:.1f}) | {run['sweeps_per_level']} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks"))
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--textures", default=",".join(TEXTURES))
    ap.add_argument("--sa-textures", default="gravel")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--energy-backend", default="auto")
    ap.add_argument("--backends", default="numpy,taichi,opencl")
    a = ap.parse_args()
    bench_mrf(a.out, a.data, tuple(a.scenes.split(",")), tuple(a.textures.split(",")),
              tuple(a.sa_textures.split(",")), a.backend, a.energy_backend,
              tuple(a.backends.split(",")))
