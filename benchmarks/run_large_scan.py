"""End to end on a large scan with peak memory measured from outside (issue 5, "Memory").

Runs ``dfd ingest``, ``dfd depth`` and ``dfd export`` as separate processes on a dump made by
``make big-scan``, samples the resident memory of each process tree (the sum over the process
and its children) every 50 ms, and writes benchmarks/LARGE.md.

    python benchmarks/run_large_scan.py DUMP WORKDIR [-- extra dfd depth options]
"""

from __future__ import annotations

import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
DFD = str(ROOT / ".venv" / "bin" / "dfd")


def measure(cmd: list[str]) -> tuple[float, float, float]:
    """Wall time (s), peak RSS (GiB) and CPU time (s, user + system) of ``cmd`` and its
    children."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.Popen(cmd)
    ps = psutil.Process(proc.pid)
    peak = 0
    while proc.poll() is None:
        try:
            procs = [ps] + ps.children(recursive=True)
            peak = max(peak, sum(p.memory_info().rss for p in procs if p.is_running()))
        except psutil.Error:
            pass
        time.sleep(0.05)
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed with exit code {proc.returncode}")
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, peak / 2**30, cpu


def main() -> None:
    dump, work = Path(sys.argv[1]), Path(sys.argv[2])
    extra = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    work.mkdir(parents=True, exist_ok=True)
    store = work / "scan.zarr"
    shutil.rmtree(store, ignore_errors=True)
    steps = {
        "ingest": [DFD, "ingest", "-q", str(dump), str(store)],
        "depth": [DFD, "depth", "-q", str(store), *extra],
        "export": [DFD, "export", str(store), "--array", "depth", "--out",
                   str(work / "depth.png")],
    }
    load_start = os.getloadavg()
    rows = {name: measure(cmd) for name, cmd in steps.items()}
    load_end = os.getloadavg()
    import zarr

    group = zarr.open_group(store, mode="r")
    frames = group["frames"]
    size = "×".join(str(s) for s in frames.shape)
    gib = frames.nbytes / 2**30
    made = group.attrs["dfd"]["arrays"]["depth"]
    pairs = len(made["parameters"].get("pairs", [])) or 1
    from pipeline.stages.evaluate import depth_metrics

    truth = dump / "ground_truth_depth.npy"
    metrics = depth_metrics(group["depth"][...], np.load(truth)) if truth.exists() else None
    lines = [
        "# Large scan, end to end",
        "",
        f"{datetime.now(UTC).date()} · {platform.processor() or platform.machine()} · "
        f"{psutil.cpu_count()} cores · {psutil.virtual_memory().total / 2**30:.0f} GiB · "
        f"`dfd depth{''.join(' ' + a for a in extra)}`" + ("" if extra else " (the defaults)"),
        "",
        f"Load average at start / end: {[round(x, 2) for x in load_start]} / "
        f"{[round(x, 2) for x in load_end]} (a machine shared with other engineers: wall "
        "times stretch with their load; CPU times, user + system of each process tree, are "
        "steadier).",
        "",
        f"Stack {size} {frames.dtype} ({gib:.2f} GiB); `{made['method']}` on the "
        f"`{made['backend']}` backend, {pairs} pairs "
        f"({frames.shape[1] * frames.shape[2] * pairs / rows['depth'][0] / 1e6:.2f} "
        "Mpixel·pairs/s). Peak RSS is the sum over each process and its children, sampled "
        "every 50 ms from outside.",
        "",
        "| step | wall time (s) | CPU time (s) | peak RSS (GiB) |",
        "| --- | ---: | ---: | ---: |",
        *[f"| {k} | {t:.1f} | {c:.1f} | {m:.2f} |" for k, (t, m, c) in rows.items()],
        f"| **all** | **{sum(t for t, _, _ in rows.values()):.1f}** | "
        f"**{sum(c for _, _, c in rows.values()):.1f}** | "
        f"**{max(m for _, m, _ in rows.values()):.2f}** |",
        "",
    ]
    if metrics:
        lines += [f"Depth of this run against the truth: RMS {metrics['rms']:.4g} "
                  f"{made.get('depth_unit', '')} ({100 * metrics['rms_of_range']:.2f} % of the "
                  f"depth range), valid fraction {metrics['valid_fraction']:.3f}.", ""]
    (ROOT / "benchmarks" / "LARGE.md").write_text("\n".join(lines))
    print(json.dumps({k: {"seconds": t, "cpu_seconds": c, "peak_rss_gib": m}
                      for k, (t, m, c) in rows.items()}))


if __name__ == "__main__":
    main()
