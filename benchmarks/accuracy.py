"""Accuracy against ground truth on rendered stacks (`make accuracy`).

Renders (once, cached by :mod:`benchmarks.common`) 640×480 13-frame stacks with shot + read
noise: three shapes × scikit-image's gravel, grass and brick, and the low-contrast textures
drawn by :mod:`pipeline.simulate.scenes` (fluorescence-like puncta, Poisson-limited with a
1 000 e⁻ full well; retina-like vessels) and ``steps``, a different texture on each step of
the staircase, so texture edges are depth edges. It runs `dfd depth` in-process with the
given method and backend and writes ``--out`` (benchmarks/ACCURACY.md by default):

- per scene: RMS (Eq. 39) in µm and as % of the true depth range, MAE, valid fraction, the
  RMS inside a band around depth steps (staircase) and time;
- how many *untextured* pixels got a depth: pixels where the sharp texture varies by less
  than the noise over a 9 × 9 window (the geometric method's window, and about the depth
  from focus window's reach), so no method can judge focus there from their own data;
- the paper's Table 2: RMS and time for K = 1 … N−1 on the gradient scene (``--table2``);

and ``benchmarks/results/accuracy_<method>.json``: the rows and the sparsification curves
(:mod:`benchmarks.sparsification`) of each scene and, averaged, of each group of scenes.

    python -m benchmarks.accuracy [--method geometric|mrf|dff] [--backend numpy] [--table2]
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
from benchmarks.sparsification import FRACTIONS, arrays_of_store, pooled, sparsification
from kernels import BackendSpec, get_backend
from pipeline.config import PipelineConfig, load_config, with_overrides
from pipeline.simulate.focus_stack import SimulationSpec
from pipeline.stages.depth import run_depth
from pipeline.stages.evaluate import depth_metrics
from pipeline.store.layout import open_store

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
# Poisson-limited: 1 000 e⁻ at full scale (the fluorescence background of 0.02 holds 20)
POISSON = {"full_well": 1000.0, "read_noise": 0.001}
SCENES = [(scene, texture, {}) for scene in ("gradient", "staircase", "dome")
          for texture in ("gravel", "grass", "brick")] + [
    ("gradient", "fluorescence", POISSON), ("dome", "fluorescence", POISSON),
    ("gradient", "vessels", {}), ("dome", "vessels", {}), ("staircase", "steps", {})]
GROUPS = {"gravel, grass, brick": ("gravel", "grass", "brick"),
          "fluorescence, vessels (low contrast)": ("fluorescence", "vessels"),
          "steps (texture edges = depth edges)": ("steps",)}


def scene_spec(scene: str, texture: str, extra: dict | None = None,
               seed: int = 0) -> SimulationSpec:
    return SimulationSpec(scene=scene, texture=texture, seed=seed, **(extra or {}))


def scene_store(scene: str, texture: str, extra: dict | None = None,
                seed: int = 0) -> tuple[Path, Path, np.ndarray]:
    """``(dump, store, truth)`` of a rendered scene."""
    dump, store = rendered_store(scene_spec(scene, texture, extra, seed))
    return dump, store, ground_truth(dump)


SHOWN = (0.25, 0.5, 0.75, 0.9, 1.0)


def untextured(dump: Path, spec: SimulationSpec, radius: int = 4) -> np.ndarray:
    """Pixels whose sharp texture varies less than the sensor noise over a ``(2r+1)²``
    window: focus cannot be judged there from their own data."""
    sharp = ground_truth(dump, "aif")
    size = 2 * radius + 1
    mean = ndimage.uniform_filter(sharp, size)
    std = np.sqrt(np.maximum(ndimage.uniform_filter(sharp * sharp, size) - mean * mean, 0))
    noise = np.sqrt(spec.read_noise**2 + (mean / spec.full_well if spec.full_well else 0))
    return std < noise


def step_band(truth: np.ndarray, width: int = 6) -> np.ndarray:
    """Pixels within ``width`` px of a depth discontinuity (a jump of > 2 % of the range)."""
    span = float(np.nanmax(truth) - np.nanmin(truth))
    jump = np.zeros(truth.shape, bool)
    jump[:, 1:] |= np.abs(np.diff(truth, axis=1)) > 0.02 * span
    jump[1:, :] |= np.abs(np.diff(truth, axis=0)) > 0.02 * span
    return ndimage.binary_dilation(jump, iterations=width) if jump.any() else jump


def evaluate(store: Path, truth: np.ndarray, config: PipelineConfig,
             blank: np.ndarray | None = None) -> dict:
    """Metrics of ``dfd depth`` on ``store``; with ``blank`` (untextured pixels), how many
    of them got a depth, and the sparsification curve in % of the depth range (and under
    ``"arrays"`` the depth, confidence and truth it came from, for pooling)."""
    start = time.perf_counter()
    run_depth(store, config, quiet=True)
    seconds = time.perf_counter() - start
    group = open_store(store)
    depth = np.asarray(group["depth"][...], np.float64)
    m = depth_metrics(depth, truth)
    band = step_band(truth)
    if band.any():
        m["edge_rms_of_range"] = depth_metrics(np.where(band, depth, np.nan),
                                               np.where(band, truth, np.nan))["rms"] / m[
            "truth_range"]
    if blank is not None:
        m["untextured_fraction"] = float(blank.mean())
        m["valid_where_untextured"] = (float(np.isfinite(depth[blank]).mean())
                                       if blank.any() else 0.0)
        m["arrays"] = arrays_of_store(store, truth, 100 / m["truth_range"])
        m["sparsification"] = sparsification(*m["arrays"])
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
    for scene, texture, extra in SCENES:
        dump, store, truth = scene_store(scene, texture, extra)
        m = evaluate(store, truth, config, untextured(dump, scene_spec(scene, texture, extra)))
        rows.append((scene, texture, m))
        print(json.dumps({"scene": scene, "texture": texture,
                          **{k: v for k, v in m.items() if k not in ("sparsification", "arrays")}}),
              flush=True)

    lines = [
        f"# Accuracy: `--method {args.method}` ({args.backend} backend)", "",
        f"{datetime.now(UTC).date()} · {machine_line(machine_info())} · rendered 640×480 stacks, "
        "13 frames, demo optics (0-8 px of blur over the working range), shot noise "
        "(30 000 e⁻ full well) + read noise 0.4 % of full scale; the scene spans 90 % of the "
        "working range (0.342 mm). The fluorescence stacks are Poisson-limited: 1 000 e⁻ full "
        "well, read noise 0.1 %. RMS is Eq. 39 over the pixels with an estimate. *Untextured*: "
        "the share of pixels whose sharp texture varies by less than the noise over 9 × 9 "
        "pixels, and the share of those that got a depth anyway.", "",
        "| scene | texture | RMS (µm) | RMS (% of range) | MAE (µm) | valid | "
        "RMS at steps (% of range) | untextured / of them valid | time (s) |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for scene, texture, m in rows:
        edge = f"{100 * m['edge_rms_of_range']:.2f}" if "edge_rms_of_range" in m else "–"
        lines.append(f"| {scene} | {texture} | {1000 * m['rms']:.2f} | "
                     f"{100 * m['rms_of_range']:.2f} | {1000 * m['mae']:.2f} | "
                     f"{m['valid_fraction']:.3f} | {edge} | {m['untextured_fraction']:.3f} / "
                     f"{m['valid_where_untextured']:.3f} | {m['seconds']:.1f} |")
    groups = {name: pooled([m.pop("arrays") for _, t, m in rows if t in textures])
              for name, textures in GROUPS.items()}
    lines += ["", "## Sparsification", "",
              "RMS in % of the depth range of the most confident fraction of the pixels, the "
              "scenes of each group pooled; – where the method gives fewer pixels a depth.", "",
              "| scenes | " + " | ".join(f"{f:.0%}" for f in SHOWN) + " |",
              "| --- |" + " ---: |" * len(SHOWN)]
    for name, curve in groups.items():
        cells = [curve["rms"][FRACTIONS.tolist().index(f)] for f in SHOWN]
        lines.append(f"| {name} | " + " | ".join("–" if c is None else f"{c:.2f}"
                                                 for c in cells) + " |")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"accuracy_{args.method}.json").write_text(json.dumps({
        "method": args.method, "backend": args.backend, "machine": machine_info(),
        "rows": [{"scene": sc, "texture": t, **m} for sc, t, m in rows],
        "sparsification": groups}, indent=1))
    if args.table2:
        _, store, truth = scene_store("gradient", "gravel")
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
