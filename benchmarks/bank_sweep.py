"""The blur bank's ratio and truncation: accuracy against ground truth and `dfd depth` time.

The bank (:mod:`kernels.scale_space`) costs taps in proportion to the sum of its kernels'
widths, so a larger variance ratio between levels and a shorter cut make it cheaper; both
change the shape of the interpolated PSF. This sweeps a grid of the two and, for each,
measures:

- the RMS (Eq. 39, % of the depth range) of ``--method geometric`` on the 14 rendered
  640×480 scenes of ``make accuracy`` (in-process), and their mean;
- ``dfd depth`` on a 13 × 2048² render (the one of ``make bench-e2e``) as a whole process:
  wall and CPU time, medians of ``--repeats``, and its RMS.

It writes ``benchmarks/BANK.md``, ``benchmarks/bank_sweep.png`` (time against mean RMS) and
``benchmarks/results/bank_sweep.json``. The shipped defaults are
``kernels.scale_space.RATIO`` and ``TRUNCATE``.

    python -m benchmarks.bank_sweep [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from benchmarks.accuracy import SCENES, evaluate, scene_store
from benchmarks.common import machine_info, machine_line, rendered_dump
from benchmarks.e2e import DFD, Timed, measure, spec_for
from kernels import BackendSpec, get_backend
from kernels.scale_space import RATIO, TRUNCATE, BlurBank
from pipeline.config import load_config
from pipeline.stages.evaluate import depth_metrics
from pipeline.store.layout import open_store

ROOT = Path(__file__).resolve().parents[1]
RATIOS = (1.25, 1.4, 1.5, 1.6, 2.0)
TRUNCATIONS = (3.0, 3.5)
REACH = 7.5  # px: the spread the demo optics' bank reaches (0-8 px of blur over the range)


def overrides(ratio: float, truncate: float) -> list[str]:
    return [f"geometric.bank_ratio={ratio}", f"geometric.truncate={truncate}"]


def scenes_rms(ratio: float, truncate: float, backend: str) -> list[float]:
    """RMS in % of the range of each accuracy scene."""
    config = load_config(None, overrides(ratio, truncate),
                         {"depth": {"method": "geometric", "backend": backend}})
    out = []
    for scene, texture, extra in SCENES:
        _, store, truth = scene_store(scene, texture, extra)
        out.append(100 * evaluate(store, truth, config)["rms_of_range"])
    return out


def large(store: Path, truth: np.ndarray, ratio: float, truncate: float,
          repeats: int) -> dict:
    """``dfd depth`` on the 2048² store as a whole process, and the RMS of its result."""
    sets = [a for o in overrides(ratio, truncate) for a in ("--set", o)]
    timed = Timed([measure([DFD, "depth", "-q", *sets, str(store)]) for _ in range(repeats)])
    depth = np.asarray(open_store(store)["depth"][...], np.float64)
    return {**timed.as_dict(), "rms_of_range": 100 * depth_metrics(depth, truth)["rms_of_range"]}


def plot(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for truncate, marker in zip(TRUNCATIONS, "os", strict=False):
        sub = [r for r in rows if r["truncate"] == truncate]
        ax.plot([r["large"]["wall_s"] for r in sub], [r["mean_rms"] for r in sub], marker,
                ls="-", label=f"cut at {truncate}σ")
        for r in sub:
            ax.annotate(f"{r['ratio']}", (r["large"]["wall_s"], r["mean_rms"]),
                        textcoords="offset points", xytext=(4, 4), fontsize=8)
    default = next(r for r in rows if (r["ratio"], r["truncate"]) == (RATIO, TRUNCATE))
    ax.plot(default["large"]["wall_s"], default["mean_rms"], "*", ms=14, color="k",
            label="default")
    ax.set_xlabel("dfd depth, 13 × 2048², wall (s)")
    ax.set_ylabel("mean RMS of the 14 scenes (% of range)")
    ax.set_title("blur bank: variance ratio (labels) and cut")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/BANK.md")
    args = ap.parse_args()
    backend = get_backend(BackendSpec("auto")).name
    info = machine_info()
    dump = rendered_dump(spec_for((2048, 2048), "gradient", "gravel", 0))
    truth = np.load(dump / "ground_truth_depth.npy")
    rows = []
    with tempfile.TemporaryDirectory(prefix="dfd-bank-") as tmp:
        store = Path(tmp) / "stack.zarr"
        measure([DFD, "ingest", "-q", str(dump), str(store)])
        for truncate in TRUNCATIONS:
            for ratio in RATIOS:
                bank = BlurBank.covering(REACH, ratio=ratio, truncate=truncate)
                per_scene = scenes_rms(ratio, truncate, backend)
                row = {"ratio": ratio, "truncate": truncate, "levels": bank.n_levels,
                       "taps": sum(2 * r + 1 for r in bank.radii), "scenes_rms": per_scene,
                       "mean_rms": float(np.mean(per_scene)),
                       "large": large(store, truth, ratio, truncate, args.repeats)}
                print(json.dumps(row), flush=True)
                rows.append(row)
    end = machine_info()["load_average"]
    (ROOT / "benchmarks" / "results").mkdir(parents=True, exist_ok=True)
    (ROOT / "benchmarks" / "results" / "bank_sweep.json").write_text(json.dumps(
        {"date": datetime.now(UTC).isoformat(timespec="seconds"), "machine": info,
         "load_average_end": end, "backend": backend, "rows": rows}, indent=1))
    plot(rows, ROOT / "benchmarks" / "bank_sweep.png")
    base = next(r for r in rows if (r["ratio"], r["truncate"]) == (1.25, 3.5))
    lines = [
        "# The blur bank: variance ratio and cut, against accuracy and time", "",
        "Written by `python -m benchmarks.bank_sweep`; numbers from the latest run.", "",
        f"- date: {datetime.now(UTC).isoformat(timespec='seconds')}",
        f"- machine: {machine_line(info)}; load average at the end {end}",
        f"- backend: {backend}; `--method geometric`, every other setting the shipped default",
        "- *scenes*: RMS (Eq. 39) in % of the depth range on the 14 rendered 640×480 scenes "
        "of `make accuracy` (benchmarks/ACCURACY.md), and their mean",
        f"- *2048²*: `dfd depth` on the 13 × 2048² render of `make bench-e2e`, as a whole "
        f"process, medians of {args.repeats}; its RMS",
        f"- *levels* and *taps* (Σ 2r + 1 over the levels: the bank's cost per pixel and axis) "
        f"of a bank reaching {REACH} px",
        "- the default (**bold**) is `kernels.scale_space.RATIO` and `TRUNCATE`; "
        "1.25 and 3.5σ were the defaults before", "",
        "![time against mean RMS](bank_sweep.png)", "",
        "| ratio | cut (σ) | levels | taps | scenes: mean RMS (%) | scenes: largest rise over "
        "1.25, 3.5σ (pp) | 2048²: wall / CPU (s) | 2048²: RMS (%) |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        worst = max(np.subtract(r["scenes_rms"], base["scenes_rms"]))
        cells = [f"{r['ratio']}", f"{r['truncate']}", f"{r['levels']}", f"{r['taps']}",
                 f"{r['mean_rms']:.3f}", f"{worst:+.3f}",
                 f"{r['large']['wall_s']:.2f} / {r['large']['cpu_s']:.2f}",
                 f"{r['large']['rms_of_range']:.3f}"]
        if (r["ratio"], r["truncate"]) == (RATIO, TRUNCATE):
            cells = [f"**{c}**" for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
