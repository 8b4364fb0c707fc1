"""Accuracy against ground truth on rendered stacks (`make accuracy`).

Renders (once, cached under datasets/generated/accuracy/) 640×480 13-frame stacks of three
shapes × several real textures with shot + read noise, runs `dfd depth` in-process with the
given method and backend, and writes benchmarks/ACCURACY.md:

- per scene: RMS (Eq. 39) in µm and as % of the true depth range, MAE, valid fraction, the
  RMS inside a band around depth steps (staircase) and time;
- the paper's Table 2: RMS and time for K = 1 … N−1 on the gradient scene.

    python benchmarks/accuracy.py [--method geometric] [--backend numpy] [--table2]
"""

from __future__ import annotations

import argparse
import json
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from scipy import ndimage

from benchmarks.common import ground_truth, machine_info, machine_line, rendered_store
from kernels import BackendSpec, get_backend
from pipeline.config import PipelineConfig, load_config, with_overrides
from pipeline.simulate.focus_stack import SimulationSpec
from pipeline.stages.depth import run_depth
from pipeline.stages.evaluate import depth_metrics
from pipeline.store.layout import open_store

ROOT = Path(__file__).resolve().parents[1]
SCENES = [(scene, texture) for scene in ("gradient", "staircase", "dome")
          for texture in ("gravel", "grass", "brick")]


def scene_store(scene: str, texture: str, seed: int = 0) -> tuple[Path, np.ndarray]:
    dump, store = rendered_store(SimulationSpec(scene=scene, texture=texture, seed=seed))
    return store, ground_truth(dump)


def step_band(truth: np.ndarray, width: int = 6) -> np.ndarray:
    """Pixels within ``width`` px of a depth discontinuity (a jump of > 2 % of the range)."""
    span = float(np.nanmax(truth) - np.nanmin(truth))
    jump = np.zeros(truth.shape, bool)
    jump[:, 1:] |= np.abs(np.diff(truth, axis=1)) > 0.02 * span
    jump[1:, :] |= np.abs(np.diff(truth, axis=0)) > 0.02 * span
    return ndimage.binary_dilation(jump, iterations=width) if jump.any() else jump


def evaluate(store: Path, truth: np.ndarray, config: PipelineConfig) -> dict:
    start = time.perf_counter()
    run_depth(store, config, quiet=True)
    seconds = time.perf_counter() - start
    depth = np.asarray(open_store(store)["depth"][...], np.float64)
    m = depth_metrics(depth, truth)
    band = step_band(truth)
    if band.any():
        m["edge_rms_of_range"] = depth_metrics(np.where(band, depth, np.nan),
                                               np.where(band, truth, np.nan))["rms"] / m[
            "truth_range"]
    m["seconds"] = seconds
    return m


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", default="geometric")
    ap.add_argument("--backend", default="auto", help="numpy | taichi | opencl | auto")
    ap.add_argument("--table2", action="store_true", help="also the K sweep of Table 2")
    ap.add_argument("--set", action="append", default=[], help="SECTION.KEY=VALUE")
    ap.add_argument("--out", default="benchmarks/ACCURACY.md")
    args = ap.parse_args()
    args.backend = get_backend(BackendSpec(args.backend)).name  # the header names what ran
    config = load_config(None, args.set, {"depth": {"method": args.method,
                                                    "backend": args.backend}})
    rows = []
    for scene, texture in SCENES:
        store, truth = scene_store(scene, texture)
        m = evaluate(store, truth, config)
        rows.append((scene, texture, m))
        print(json.dumps({"scene": scene, "texture": texture, **m}), flush=True)

    lines = [
        f"# Accuracy: `--method {args.method}` ({args.backend} backend)", "",
        f"{datetime.now(UTC).date()} · {machine_line(machine_info())} · rendered 640×480 stacks, "
        "13 frames, demo optics (0-8 px of blur over the working range), shot noise "
        "(30 000 e⁻ full well) + read noise 0.4 % of full scale; the scene spans 90 % of the "
        "working range (0.342 mm). RMS is Eq. 39 over the pixels with an estimate.", "",
        "| scene | texture | RMS (µm) | RMS (% of range) | MAE (µm) | valid | "
        "RMS at steps (% of range) | time (s) |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for scene, texture, m in rows:
        edge = f"{100 * m['edge_rms_of_range']:.2f}" if "edge_rms_of_range" in m else "–"
        lines.append(f"| {scene} | {texture} | {1000 * m['rms']:.2f} | "
                     f"{100 * m['rms_of_range']:.2f} | {1000 * m['mae']:.2f} | "
                     f"{m['valid_fraction']:.3f} | {edge} | {m['seconds']:.1f} |")
    if args.table2:
        store, truth = scene_store("gradient", "gravel")
        lines += ["", "## Table 2: K on the gradient scene (gravel)", "",
                  "| K | pairs | RMS (µm) | RMS (% of range) | valid | time (s) |",
                  "| ---: | ---: | ---: | ---: | ---: | ---: |"]
        for k in range(1, 13):
            m = evaluate(store, truth, with_overrides(config, {"depth": {"k": k}}))
            print(json.dumps({"k": k, **m}), flush=True)
            lines.append(f"| {k} | {13 - k} | {1000 * m['rms']:.2f} | "
                         f"{100 * m['rms_of_range']:.2f} | {m['valid_fraction']:.3f} | "
                         f"{m['seconds']:.1f} |")
    Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
