"""Whole processes, end to end: ``dfd ingest`` + ``dfd depth`` against a plain OpenCV script.

Users run ``dfd depth`` on a store and compare it with the script they would write
themselves, so this benchmark times whole processes, one after another, on rendered dumps
(``dfd simulate``, ``--mosaic`` for the big ones; 13 frames of 640×480, 2048² and 4096²):

- ``dfd ingest`` (TIFFs → zarr) and ``dfd depth`` (the defaults: ``auto`` backend, geometric
  method), each its own process;
- ``benchmarks/plain_opencv_dfd.py`` (TIFFs → depth ``.npy``: 64-candidate re-blur search,
  7×7 box, four pairs, median).

Each process is measured from outside: wall time, CPU time (user + system of the process and
its children, ``getrusage(RUSAGE_CHILDREN)``) and peak resident memory (the process tree,
sampled every 20 ms with psutil). Accuracy of both against the ground truth (RMS as a share of
the depth range, valid fraction). On the smallest stack it also times a cold start (an empty
kernel cache: every kernel compiled) against a warm one, and the imports alone. Medians of
``--repeats`` runs; writes ``benchmarks/E2E.md`` and ``benchmarks/results/e2e.json``.

    python -m benchmarks.e2e [--sizes 640x480,2048x2048,4096x4096] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from statistics import median

import numpy as np
import psutil

from benchmarks.common import machine_info, machine_line, rendered_dump
from pipeline.simulate.focus_stack import SimulationSpec
from pipeline.stages.evaluate import depth_metrics

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
DFD = str(BIN / "dfd")
PLAIN = str(ROOT / "benchmarks" / "plain_opencv_dfd.py")
MOSAIC = {640: 1, 2048: 2, 4096: 4}  # render N× smaller and mirror-tile (dfd simulate --mosaic)


@dataclass
class Run:
    wall: float
    cpu: float
    peak_rss: float  # GiB


@dataclass
class Timed:
    runs: list[Run] = field(default_factory=list)

    @property
    def wall(self) -> float:
        return median(r.wall for r in self.runs)

    @property
    def cpu(self) -> float:
        return median(r.cpu for r in self.runs)

    @property
    def peak_rss(self) -> float:
        return max(r.peak_rss for r in self.runs)

    def as_dict(self) -> dict[str, float | list[float]]:
        return {"wall_s": self.wall, "cpu_s": self.cpu, "peak_rss_gib": self.peak_rss,
                "walls_s": [r.wall for r in self.runs], "cpus_s": [r.cpu for r in self.runs]}


def measure(cmd: list[str], env: dict[str, str] | None = None) -> Run:
    """Wall time, CPU time and peak RSS of ``cmd`` (and its children), from outside."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL)
    ps = psutil.Process(proc.pid)
    peak = 0
    while proc.poll() is None:
        try:
            procs = [ps, *ps.children(recursive=True)]
            peak = max(peak, sum(p.memory_info().rss for p in procs if p.is_running()))
        except psutil.Error:
            pass
        time.sleep(0.02)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed with exit code {proc.returncode}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return Run(wall, cpu, peak / 2**30)


def spec_for(size: tuple[int, int], scene: str, texture: str, seed: int) -> SimulationSpec:
    w, h = size
    return SimulationSpec(scene=scene, texture=texture, width=w, height=h, frames=13,
                          mosaic=MOSAIC.get(max(w, h), max(1, max(w, h) // 1024)), seed=seed)


def bench_size(size: tuple[int, int], args: argparse.Namespace, work: Path) -> dict:
    dump = rendered_dump(spec_for(size, args.scene, args.texture, args.seed))
    store, plain_out = work / "stack.zarr", work / "plain.npy"
    ingest, depth, plain = Timed(), Timed(), Timed()
    for _ in range(args.repeats):
        ingest.runs.append(measure([DFD, "ingest", "-q", "--overwrite", str(dump), str(store)]))
        depth.runs.append(measure([DFD, "depth", "-q", str(store)]))
        plain.runs.append(measure([sys.executable, PLAIN, str(dump), str(plain_out)]))
    import zarr

    group = zarr.open_group(store, mode="r")
    made = group.attrs["dfd"]["arrays"]["depth"]
    truth = np.load(dump / "ground_truth_depth.npy")
    ours = depth_metrics(group["depth"][...], truth)
    theirs = depth_metrics(np.load(plain_out), truth)
    return {"size": f"{size[0]}x{size[1]}", "dump": str(dump), "backend": made["backend"],
            "pairs": len(made["parameters"]["pairs"]), "ingest": ingest.as_dict(),
            "depth": depth.as_dict(), "plain": plain.as_dict(),
            "accuracy": {"dfd": ours, "plain": theirs}}


def start_up(args: argparse.Namespace, work: Path) -> dict:
    """``dfd depth`` on the smallest stack with an empty kernel cache, then with that cache;
    and the imports of the command alone."""
    size = min(args.sizes, key=lambda s: s[0] * s[1])
    dump = rendered_dump(spec_for(size, args.scene, args.texture, args.seed))
    store = work / "start.zarr"
    measure([DFD, "ingest", "-q", "--overwrite", str(dump), str(store)])
    cache = work / "cache"
    env = {**os.environ, "DFD_CACHE_DIR": str(cache)}
    cold, warm = Timed(), Timed()
    for _ in range(args.repeats):
        shutil.rmtree(cache, ignore_errors=True)
        cold.runs.append(measure([DFD, "depth", "-q", str(store)], env))
        warm.runs.append(measure([DFD, "depth", "-q", str(store)], env))
    imports = Timed([measure([sys.executable, "-c", "import pipeline.cli.app"], env)
                     for _ in range(args.repeats)])
    return {"size": f"{size[0]}x{size[1]}", "cold": cold.as_dict(), "warm": warm.as_dict(),
            "imports": imports.as_dict()}


def write_markdown(results: dict, out: Path) -> None:
    info = results["machine"]
    lines = [
        "# End to end: `dfd depth` against a plain OpenCV script, as whole processes",
        "",
        "Written by `make bench-e2e` (`python -m benchmarks.e2e`); numbers from the latest run.",
        "",
        f"- date: {results['date']}",
        f"- machine: {machine_line(info)}",
        f"- load average at start / end: {results['load_start']} / {results['load_end']}. "
        "The machine is shared with other engineers: wall times are noisy and stretched by "
        "their load, CPU times (user + system, the process and its children) are steadier, "
        "and the ratios compare runs made one after another in this run.",
        f"- inputs: `dfd simulate` renders, 13 frames, scene `{results['scene']}`, texture "
        f"`{results['texture']}`, seed {results['seed']}, shot and read noise; the 2048² and "
        "4096² ones with `--mosaic` (rendered smaller and mirror-tiled).",
        "- `dfd depth`: the shipped defaults (`auto` backend, geometric method, K-pairs with "
        "K = 5: 8 pairs, R = 4 shiftable windows, fusion in the kernel, no intermediates "
        "kept). `dfd ingest` is timed separately (TIFF → zarr).",
        "- plain script: `benchmarks/plain_opencv_dfd.py` (reads the TIFFs; 64 candidates of "
        "`cv2.GaussianBlur` re-blur per pair, `cv2.boxFilter` 7×7, argmin, four pairs "
        "(i, i + 4) spread over the stack, median of the pair depths, writes a `.npy`).",
        f"- medians of {results['repeats']} runs each; peak RSS is the largest over the runs, "
        "of the whole process tree, sampled every 20 ms from outside.",
        "",
        "| size | backend | ingest wall / CPU (s) | depth wall / CPU (s) | plain wall / CPU (s) "
        "| plain ÷ depth (wall / CPU) | plain ÷ (ingest + depth) (wall / CPU) "
        "| peak RSS depth / plain (GiB) |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in results["sizes"]:
        i, d, p = r["ingest"], r["depth"], r["plain"]
        lines.append(
            f"| {r['size']} | {r['backend']} | {i['wall_s']:.2f} / {i['cpu_s']:.2f} "
            f"| {d['wall_s']:.2f} / {d['cpu_s']:.2f} | {p['wall_s']:.2f} / {p['cpu_s']:.2f} "
            f"| **{p['wall_s'] / d['wall_s']:.2f}** / {p['cpu_s'] / d['cpu_s']:.2f} "
            f"| {p['wall_s'] / (i['wall_s'] + d['wall_s']):.2f} / "
            f"{p['cpu_s'] / (i['cpu_s'] + d['cpu_s']):.2f} "
            f"| {d['peak_rss_gib']:.2f} / {p['peak_rss_gib']:.2f} |")
    lines += ["", "## Accuracy against the ground truth", "",
              "| size | dfd depth: RMS / range | valid | plain: RMS / range | valid |",
              "| --- | ---: | ---: | ---: | ---: |"]
    for r in results["sizes"]:
        a, b = r["accuracy"]["dfd"], r["accuracy"]["plain"]
        lines.append(f"| {r['size']} | {100 * a['rms_of_range']:.3f} % "
                     f"| {a['valid_fraction']:.4f} | {100 * b['rms_of_range']:.3f} % "
                     f"| {b['valid_fraction']:.4f} |")
    s = results["start_up"]
    lines += ["", f"## Start-up ({s['size']}, `dfd depth` as a whole process)", "",
              "`cold`: an empty kernel cache (`DFD_CACHE_DIR`), so every kernel is compiled; "
              "`warm`: the cache the cold run left. `imports`: `python -c 'import "
              "pipeline.cli.app'`.", "",
              "| run | wall (s) | CPU (s) |", "| --- | ---: | ---: |"]
    for name in ("cold", "warm", "imports"):
        lines.append(f"| {name} | {s[name]['wall_s']:.2f} | {s[name]['cpu_s']:.2f} |")
    lines.append("")
    out.write_text("\n".join(lines))


def parse_size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="640x480,2048x2048,4096x4096")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scene", default="gradient")
    ap.add_argument("--texture", default="gravel")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "E2E.md")
    args = ap.parse_args()
    args.sizes = [parse_size(s) for s in args.sizes.split(",")]
    results: dict = {"date": datetime.now(UTC).isoformat(timespec="seconds"),
                     "machine": machine_info(), "load_start": os.getloadavg(),
                     "repeats": args.repeats, "scene": args.scene, "texture": args.texture,
                     "seed": args.seed}
    with tempfile.TemporaryDirectory(prefix="dfd-e2e-") as tmp:
        work = Path(tmp)
        results["sizes"] = [bench_size(size, args, work) for size in args.sizes]
        results["start_up"] = start_up(args, work)
    results["load_end"] = os.getloadavg()
    write_markdown(results, args.out)
    (ROOT / "benchmarks" / "results").mkdir(exist_ok=True)
    (ROOT / "benchmarks" / "results" / "e2e.json").write_text(
        json.dumps(results, indent=1, default=float))
    print(args.out.read_text())


if __name__ == "__main__":
    main()
