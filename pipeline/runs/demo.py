"""``make demo``: the main job end to end on the embedded default scene.

Renders the paper-like 13-frame 640×480 gradient stack, ingests it, computes depth with the
default method, evaluates it against the truth, exports a depth PNG and the Fig. 7 plot, builds
the textured surface (``surface.ply`` and its preview ``surface.png``, seed 004) and measures it
against the true surface, and prints a short summary.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from pipeline.config import PipelineConfig
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.stages.depth import run_depth
from pipeline.stages.evaluate import depth_metrics, plot_column_profile
from pipeline.stages.export import write_array
from pipeline.store.ingest import ingest
from pipeline.store.layout import dfd_attrs, open_store
from pipeline.surface.evaluate import surface_errors, true_surface
from pipeline.surface.mesh import run_mesh


def run_demo(out: Path, config: PipelineConfig) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    dump, store = out / "dump", out / "stack.zarr"
    times = {}

    t = time.perf_counter()
    simulate(SimulationSpec(scene="gradient", texture="gravel"), dump, overwrite=True)
    times["simulate"] = time.perf_counter() - t

    t = time.perf_counter()
    ingest(dump, store, overwrite=True)
    times["ingest"] = time.perf_counter() - t

    t = time.perf_counter()
    summary = run_depth(store, config)
    times["depth"] = time.perf_counter() - t

    group = open_store(store)
    unit = dfd_attrs(group)["depth_unit"]
    depth = np.asarray(group["depth"][...])
    truth = np.load(dump / "ground_truth_depth.npy")
    metrics = depth_metrics(depth, truth)
    write_array(depth, out / "depth.png", "depth", unit, "turbo")
    plot_column_profile(depth, truth, unit, out / "columns.png")

    t = time.perf_counter()
    mesh_opts = config.mesh
    mesh = run_mesh(store, out / "surface.ply", mesh_opts, preview=out / "surface.png",
                    quiet=True)
    times["mesh"] = time.perf_counter() - t
    truth_v, truth_f = true_surface(truth, store, mesh_opts, mesh["reference"])
    import open3d as o3d

    vertices = np.asarray(o3d.io.read_point_cloud(str(out / "surface.ply")).points)
    metrics["surface"] = surface_errors(vertices, truth_v, truth_f)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))

    print("\n== dfd demo: 13-frame 640x480 gradient stack (gravel texture) ==")
    print(f"backend        {summary['backend']}")
    print(f"RMS (Eq. 39)   {metrics['rms'] * 1000:.2f} um  "
          f"({100 * metrics['rms_of_range']:.2f} % of the {metrics['truth_range']:.3f} {unit} "
          "depth range)")
    print(f"MAE            {metrics['mae'] * 1000:.2f} um")
    print(f"valid fraction {metrics['valid_fraction']:.3f}")
    surf = metrics["surface"]
    print(f"surface        {mesh['vertices']:,} vertices, {mesh['faces']:,} triangles; RMS "
          f"{surf['rms'] * 1000:.2f} um to the true surface "
          f"({100 * surf['rms_of_range']:.2f} % of the height range)")
    print("time           " + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()))
    print(f"files          {store}\n               {out / 'depth.png'}\n"
          f"               {out / 'columns.png'}\n               {out / 'metrics.json'}\n"
          f"mesh           {out / 'surface.ply'}\npreview        {out / 'surface.png'}")
    return {"metrics": metrics, "times": times}
