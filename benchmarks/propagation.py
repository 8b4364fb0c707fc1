"""Coverage and RMS with and without ``dfd propagate`` (issue 18, item 4).

For each rendered stack: ``dfd depth`` (DFF on 41-frame uncalibrated stage sweeps, the
geometric method on 13-frame image-distance stacks), ``dfd aif --method pick`` for the guide,
then ``dfd propagate`` with each propagation method. Reported: RMS and valid fraction before
and after, the RMS of the filled pixels alone, and the share of the untextured pixels
(:func:`benchmarks.accuracy.untextured`) that are filled. Writes benchmarks/PROPAGATION.md
and benchmarks/results/propagation.json.

    python -m benchmarks.propagation [--methods guided,matting]
"""

from __future__ import annotations

import argparse
import json
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.accuracy import POISSON, untextured
from benchmarks.common import ground_truth, machine_info, machine_line, rendered_store
from pipeline.config import load_pipeline_config
from pipeline.simulate.focus_stack import SimulationSpec
from pipeline.stages.aif import run_aif
from pipeline.stages.depth import run_depth
from pipeline.stages.evaluate import depth_metrics
from pipeline.stages.propagate import run_propagate
from pipeline.store.layout import open_store

ROOT = Path(__file__).resolve().parents[1]
STAGE = {"width": 640, "height": 480, "frames": 41, "sweep": "stage", "blur_slope": 0.5,
         "seed": 1}
STACKS = [  # (label, depth method, spec)
    ("dome / gravel, 41 frames", "dff", SimulationSpec(scene="dome", texture="gravel", **STAGE)),
    ("waves / grass, 41 frames", "dff", SimulationSpec(scene="waves", texture="grass", **STAGE)),
    ("dome / fluorescence, 41 frames", "dff",
     SimulationSpec(scene="dome", texture="fluorescence", **STAGE, **POISSON)),
    ("waves / vessels, 41 frames", "dff",
     SimulationSpec(scene="waves", texture="vessels", **STAGE)),
    ("staircase / steps, 41 frames", "dff",
     SimulationSpec(scene="staircase", texture="steps", **STAGE)),
    ("dome / brick, 13 frames", "geometric", SimulationSpec(scene="dome", texture="brick")),
    ("gradient / fluorescence, 13 frames", "geometric",
     SimulationSpec(scene="gradient", texture="fluorescence", **POISSON)),
    ("staircase / steps, 13 frames", "geometric",
     SimulationSpec(scene="staircase", texture="steps")),
]


def measure(store: Path, truth: np.ndarray, blank: np.ndarray, name: str) -> dict[str, Any]:
    group = open_store(store)
    depth = np.asarray(group[name][...], np.float64)
    m = depth_metrics(depth, truth)
    return {"rms": m["rms"], "valid_fraction": m["valid_fraction"],
            "rms_of_range": m["rms_of_range"],
            "valid_where_untextured": float(np.isfinite(depth[blank]).mean())
            if blank.any() else 0.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", default="guided,matting")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "PROPAGATION.md")
    args = ap.parse_args()
    rows = []
    for label, method, spec in STACKS:
        dump, store = rendered_store(spec)
        truth = ground_truth(dump)
        blank = untextured(dump, spec)
        config = load_pipeline_config(overrides={"depth": {"method": method,
                                                            "backend": "auto"}})
        run_depth(store, config, quiet=True)
        run_aif(store, config, "pick", quiet=True)
        before = np.asarray(open_store(store)["depth"][...], np.float64)
        row: dict[str, Any] = {"stack": label, "method": method,
                               "unit": "frame" if spec.sweep == "stage" else "mm",
                               "untextured_fraction": float(blank.mean()),
                               "none": measure(store, truth, blank, "depth")}
        for how in args.methods.split(","):
            t = time.perf_counter()
            run_propagate(store, load_pipeline_config(overrides={"propagation": {
                "method": how}}), quiet=True)
            after = measure(store, truth, blank, "depth_propagated")
            filled = np.isnan(before) & np.isfinite(
                np.asarray(open_store(store)["depth_propagated"][...], np.float64))
            after["filled_rms"] = depth_metrics(
                np.where(filled, open_store(store)["depth_propagated"][...], np.nan),
                truth)["rms"]
            after["seconds"] = time.perf_counter() - t
            row[how] = after
        rows.append(row)
        print(json.dumps(row), flush=True)

    def cell(v: dict[str, Any], unit: str, filled: bool = False) -> str:
        scale, fmt = (1000.0, "{:.2f} µm") if unit == "mm" else (1.0, "{:.3f}")
        text = f"{fmt.format(scale * v['rms'])} / {v['valid_fraction']:.3f}"
        text += f" / {v['valid_where_untextured']:.2f}"
        if filled:
            text += f"; filled {fmt.format(scale * v['filled_rms'])}, {v['seconds']:.1f} s"
        return text

    methods = args.methods.split(",")
    lines = [
        "# Propagation into pixels without depth: `dfd propagate`", "",
        f"{datetime.now(UTC).date()} · {machine_line(machine_info())}", "",
        "Each cell: RMS over the valid pixels (frame steps, or µm) / valid fraction / share of "
        "the untextured pixels (sharp texture varying less than the noise over 9 × 9) with a "
        "depth; for a propagation also the RMS of the filled pixels alone and its time. The "
        "guide is `dfd aif --method pick`.", "",
        "| stack | method | untextured | without | " + " | ".join(methods) + " |",
        "| --- | --- | ---: | --- |" + " --- |" * len(methods),
    ]
    for r in rows:
        lines.append(f"| {r['stack']} | {r['method']} | {r['untextured_fraction']:.2f} | "
                     f"{cell(r['none'], r['unit'])} | "
                     + " | ".join(cell(r[m], r["unit"], True) for m in methods) + " |")
    args.out.write_text("\n".join(lines) + "\n")
    results = ROOT / "benchmarks" / "results"
    results.mkdir(parents=True, exist_ok=True)
    (results / "propagation.json").write_text(json.dumps(
        {"benchmark": "propagation", "machine": machine_info(), "rows": rows}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
