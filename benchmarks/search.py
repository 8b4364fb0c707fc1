"""``dfd bench``: time the Δσ search of every backend against the plain OpenCV way, in one run.

On rendered textured stacks (the 13-frame gradient scene of ``dfd simulate``, K-pairs with the
default K), for each size:

- every available backend's ``search_stack``: median wall time of ``repeats`` runs after a
  warm-up, per pair; also the CPU time (all threads), which is steadier on a shared machine;
- the baseline (:mod:`benchmarks.baseline_opencv`) with a level count matched to our accuracy;
- a check that each backend's Δσ and fused depth match the NumPy reference (on a central crop,
  where the reference runs in seconds) and each other (on the whole input).

Also measured in the same run: two rooflines (memory bandwidth of a large copy, and the FMA rate
of an OpenCL kernel on the CPU), the baseline's accuracy against its level count, cost per pixel
against image size, and cold and warm start-up. Results go to ``benchmarks/RESULTS.md`` and, with
``--json``, to stdout as one JSON object.

Rendered stacks are cached in the project's cache directory (rendering 2048² takes minutes);
sizes beyond 2048² are mirror-tiled from the 2048² render.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from benchmarks import baseline_opencv
from benchmarks.common import (
    ground_truth,
    load_average,
    machine_info,
    machine_line,
    rendered_dump,
    spec_key,
)
from kernels.backends import AUTO_ORDER, BACKENDS, BackendSpec, get_backend
from kernels.geometric.plan import StackPlan, plan_stack
from kernels.geometric.reference import GeometricParams
from kernels.geometric.reference import search_stack as reference_search
from kernels.noise import stack_noise_sigma
from kernels.optics import Sweep, signed_sqrt
from kernels.runtime import BackendUnavailable, cache_dir
from kernels.scale_space import BlurBank
from pipeline.config import load_pipeline_config
from pipeline.config.sections import FusionConfig
from pipeline.methods.pairs import PairPlan, fuse_pairs
from pipeline.simulate.focus_stack import SimulationSpec
from pipeline.store.manifest import FocusSweep, parse_manifest

RESULTS = Path("benchmarks") / "RESULTS.md"  # relative to where `dfd bench` runs
DEFAULT_SIZES = ((640, 480), (2048, 2048))
SCALING_SIZES = ((640, 480), (1024, 768), (1448, 1086), (2048, 2048))
CALIBRATION_LEVELS = (26, 51, 76, 101, 151, 201)
RENDER_MAX = 2048  # larger stacks are mirror-tiled from this render
CROP = 160  # side of the central crop the reference is checked on
Log = Callable[[str], None]


@dataclass
class Stack:
    """A rendered stack and everything the search needs, planned as ``dfd depth`` plans it."""

    frames: np.ndarray  # (N, H, W) float32 in [0, 1]
    truth: np.ndarray  # (H, W) ground-truth depth
    sweep: Sweep
    pair_plan: PairPlan
    bank: BlurBank
    params: GeometricParams
    fusion: FusionConfig
    noise: float
    label: str = ""
    plan: StackPlan = field(init=False)

    def __post_init__(self) -> None:
        self.plan = plan_stack(self.pairs, self.intervals, self.bank, self.params, self.noise)

    @property
    def pairs(self) -> list[tuple[int, int]]:
        return list(self.pair_plan.pairs)

    @property
    def intervals(self) -> list[tuple[float, float]]:
        return list(self.pair_plan.intervals)

    @property
    def depth_range(self) -> tuple[float, float]:
        return self.pair_plan.depth_range

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.frames.shape[1]), int(self.frames.shape[2])

    def crop(self, side: int) -> Stack:
        h, w = self.shape
        y0, x0 = max(0, (h - side) // 2), max(0, (w - side) // 2)
        win = (slice(y0, y0 + side), slice(x0, x0 + side))
        return Stack(self.frames[(slice(None),) + win], self.truth[win], self.sweep,
                     self.pair_plan, self.bank, self.params, self.fusion, self.noise,
                     f"{self.label} crop {side}")

    def true_delta_sigma(self) -> np.ndarray:
        """``(P, H, W)`` Δσ of the ground truth: ``Δσ|Δσ| = σ_i² − σ_j²``."""
        return np.stack([signed_sqrt(self.sweep.sigma(self.truth, i) ** 2
                                     - self.sweep.sigma(self.truth, j) ** 2)
                         for i, j in self.pairs]).astype(np.float32)

    def fused_depth(self, delta_sigma: np.ndarray, confidence: np.ndarray) -> np.ndarray:
        """Eq. 29 per pair and K-pair fusion, as the geometric method does them."""
        return fuse_pairs(delta_sigma, confidence, self.sweep, self.pair_plan.pairs,
                          self.depth_range, self.fusion)[2]


def render_stack(width: int, height: int, log: Log) -> Stack:
    """The default 13-frame gradient stack of ``dfd simulate`` at this size (rendered once)."""
    if max(width, height) > RENDER_MAX:
        return _tiled(render_stack(min(width, RENDER_MAX), min(height, RENDER_MAX), log),
                      width, height)
    spec = SimulationSpec(width=width, height=height)
    if not (cache_dir("renders") / spec_key(spec)).exists():
        log(f"rendering the {width}x{height} gradient stack (cached in {cache_dir('renders')})")
    dump = rendered_dump(spec)
    manifest = parse_manifest(json.loads((dump / "acquisition.json").read_text()))
    raw = np.stack([tifffile.imread(dump / name) for name in manifest.files])
    frames = raw.astype(np.float32) / np.float32(np.iinfo(raw.dtype).max)
    return _stack(frames, ground_truth(dump).astype(np.float32), manifest, f"{width}x{height}")


def _tiled(stack: Stack, width: int, height: int) -> Stack:
    """A larger stack by half-sample symmetric tiling (for sizes beyond the render)."""
    h, w = stack.shape
    rows = _mirror(height, h)
    cols = _mirror(width, w)
    frames = stack.frames[:, rows][:, :, cols]
    truth = stack.truth[np.ix_(rows, cols)]
    return Stack(frames, truth, stack.sweep, stack.pair_plan, stack.bank, stack.params,
                 stack.fusion, stack_noise_sigma(frames),
                 f"{width}x{height} (mirror-tiled {w}x{h} render)")


def _mirror(n: int, size: int) -> np.ndarray:
    m = np.mod(np.arange(n), 2 * size)
    return np.where(m >= size, 2 * size - 1 - m, m)


def search_summary(stack: Stack) -> dict[str, Any]:
    """The pairs and search parameters a stack is benchmarked with, for the report."""
    return {"pairs": len(stack.pairs), "k": stack.pair_plan.k,
            **dataclasses.asdict(stack.params)}


def _stack(frames: np.ndarray, truth: np.ndarray, manifest: FocusSweep, label: str) -> Stack:
    """The pairs, intervals, bank and parameters ``dfd depth`` would use by default."""
    config = load_pipeline_config()
    sweep = manifest.sweep()
    pair_plan = PairPlan.of(manifest, config.depth, sweep)
    return Stack(frames, truth, sweep, pair_plan, config.geometric.bank(pair_plan.reach),
                 config.geometric.params(), config.fusion, stack_noise_sigma(frames), label)


# ----------------------------------------------------------------------------- measurement

def _timed(fn: Callable[[], Any], repeats: int, budget: float | None = None
           ) -> tuple[Any, list[float], list[float]]:
    """Warm-up, then ``repeats`` runs: the last result, wall times and CPU times (s).

    With a ``budget`` (s), fewer runs are made when the warm-up shows that ``repeats`` would
    not fit (at least one); the caller reports how many.
    """
    t0 = time.perf_counter()
    result = fn()
    if budget is not None:
        repeats = max(1, min(repeats, int(budget / max(time.perf_counter() - t0, 1e-9))))
    walls, cpus = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        result = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return result, walls, cpus


def flops_per_stack(plan: StackPlan, bank: BlurBank, shape: tuple[int, int],
                    strip_rows: int = 64) -> float:
    """A FLOP count of the geometric search as the fast backends do it (a model, not a trace).

    Blur: 2 FLOPs per tap and pass on the strip's level rows; moments: 12 per side-level and
    pixel (two squared differences slid in and out, for P and R) plus the horizontal sums;
    search: about 10 per candidate.
    """
    h, w = shape
    halo_rows = 1 + 2 * plan.window_radius / max(1, min(h, strip_rows))
    taps = sum(sum(2 * r + 1 for r in bank.radii[:n]) for n in plan.need.values())
    blur = 2 * 2 * taps * halo_rows
    sides = sum(p.n_neg + p.n_pos for p in plan.pairs)
    moments = sides * (12 + 2 * 2 * plan.window_radius)
    search = sum(p.search_levels * (plan.points + 1) * 10 for p in plan.pairs)
    return float((blur + moments + search) * h * w)


def flops_baseline(stack: Stack, levels: int, n_pairs: int) -> float:
    """FLOPs of the OpenCV baseline: two Gaussian passes, subtract, square, box sum, compare."""
    total = 0.0
    for alpha, beta in stack.intervals[:n_pairs]:
        for c in np.linspace(alpha, beta, levels):
            taps = 2 * max(1, math.ceil(3.5 * abs(c))) + 1 if c != 0 else 0
            total += 2 * 2 * taps + 2 + 4 + 1
    return total * stack.shape[0] * stack.shape[1]


def memory_bandwidth(mib: int = 256, repeats: int = 3) -> float:
    """GB/s of a large ``np.copyto`` (bytes read plus written; one thread)."""
    a = np.ones((mib << 20) // 4, np.float32)
    b = np.empty_like(a)
    np.copyto(b, a)
    best = min(_time(lambda: np.copyto(b, a)) for _ in range(repeats))
    return 2 * a.nbytes / best / 1e9


def _time(fn: Callable[[], Any]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


FMA_SOURCE = """
__kernel void fma_peak(__global float *out, const int n) {
    float16 a = (float16)(get_global_id(0)), b = a + 1.0f, c = a + 2.0f, d = a + 3.0f;
    float16 e = a + 4.0f, f = a + 5.0f, g = a + 6.0f, h = a + 7.0f;
    const float16 m = (float16)(0.999f), s = (float16)(0.001f);
    for (int i = 0; i < n; ++i) {
        a = a * m + s; b = b * m + s; c = c * m + s; d = d * m + s;
        e = e * m + s; f = f * m + s; g = g * m + s; h = h * m + s;
    }
    float16 t = a + b + c + d + e + f + g + h;
    out[get_global_id(0)] = t.s0 + t.s1 + t.s2 + t.s3 + t.sf;
}
"""


def fma_peak(threads: int | None = None) -> dict[str, Any] | None:
    """GFLOP/s of independent FMA chains in OpenCL on the default (CPU) device, or None."""
    try:
        import pyopencl as cl

        from kernels.runtime import opencl_context, opencl_program

        ctx, queue = opencl_context(None, threads)
    except (BackendUnavailable, ImportError):
        return None
    program = opencl_program(ctx, FMA_SOURCE, ())
    kernel = cl.Kernel(program, "fma_peak")
    units = ctx.devices[0].max_compute_units
    items, n = 64 * units, 20000
    out = cl.Buffer(ctx, cl.mem_flags.WRITE_ONLY, 4 * items)

    def run() -> None:
        kernel(queue, (items,), (1,), out, np.int32(n))
        queue.finish()

    run()
    best = min(_time(run) for _ in range(3))
    flops = items * n * 8 * 16 * 2
    return {"gflops": flops / best / 1e9, "device": ctx.devices[0].name.strip()}


# ------------------------------------------------------------------------------ comparison

def compare(stack: Stack, a: Any, b: Any) -> dict[str, float]:
    """Agreement of two searches: Δσ within ε, and fused-depth RMS difference of the range."""
    eps = stack.params.epsilon
    within = float(np.mean(np.abs(a.delta_sigma - b.delta_sigma) <= eps))
    da = stack.fused_depth(a.delta_sigma, a.confidence)
    db = stack.fused_depth(b.delta_sigma, b.confidence)
    both = np.isfinite(da) & np.isfinite(db)
    lo, hi = stack.depth_range
    rms = float(np.sqrt(np.mean((da[both] - db[both]) ** 2))) if both.any() else 0.0
    agreement = {"delta_sigma_within_eps": within, "depth_rms_diff_of_range": rms / (hi - lo),
                 "valid_agreement": float(np.mean(np.isfinite(da) == np.isfinite(db)))}
    # the parity tests' tolerances (tests/test_backend_parity.py)
    agreement["matches"] = bool(within >= 0.995 and rms / (hi - lo) < 0.001
                                and agreement["valid_agreement"] >= 0.995)
    return agreement


def rms(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    return float(np.sqrt(np.mean((a[ok] - b[ok]) ** 2)))


# ------------------------------------------------------------------------------- the bench

@dataclass
class BenchOptions:
    sizes: Sequence[tuple[int, int]] = DEFAULT_SIZES
    repeats: int = 5
    quick: bool = False
    backends: Sequence[str] | None = None
    threads: int | None = None
    baseline_levels: int | None = None  # None: calibrate (or the default when quick)
    baseline_pairs: int = 2  # pairs the baseline is timed on (its pairs are independent)
    budget: float | None = 150.0  # seconds of timed runs per measurement (fewer runs if over)


def run_bench(options: BenchOptions, log: Log) -> dict[str, Any]:
    """Everything ``dfd bench`` measures, as one JSON-able dict."""
    started = datetime.now(UTC)
    report: dict[str, Any] = {"date": started.isoformat(timespec="seconds"),
                              "machine": machine_info(), "options": _options_dict(options)}
    names = list(options.backends or BACKENDS)
    backends, unavailable = {}, {}
    for name in names:
        try:
            backend = get_backend(BackendSpec(name, threads=options.threads))
            report.setdefault("backends", {})[name] = backend.describe()
            backends[name] = backend
        except (BackendUnavailable, ImportError) as e:
            unavailable[name] = str(e)
    report["unavailable"] = unavailable
    report["versions"] = versions()
    log("rooflines: memory copy and OpenCL FMA rate")
    report["roofline"] = {"memory_gbps": memory_bandwidth(), "fma": fma_peak(options.threads)}

    vga = render_stack(640, 480, log)
    levels = options.baseline_levels
    if levels is None and not options.quick:
        fastest = next((b for b in AUTO_ORDER if b in backends), "numpy")
        log(f"calibrating the baseline's level count on {vga.label} ({fastest} as ours)")
        report["calibration"] = calibrate(vga, backends[fastest], fastest, log)
        levels = report["calibration"]["chosen_levels"]
    report["baseline_levels"] = levels = levels or baseline_opencv.DEFAULT_LEVELS
    report["search"] = search_summary(vga)

    report["sizes"] = []
    for width, height in options.sizes:
        stack = vga if (width, height) == (640, 480) else render_stack(width, height, log)
        report["sizes"].append(bench_size(stack, backends, levels, options, report, log))

    if not options.quick:
        fastest = next((b for b in AUTO_ORDER if b in backends and b != "numpy"), None)
        if fastest:
            log(f"cost per pixel against size ({fastest})")
            report["scaling"] = scaling(backends[fastest], fastest, options, log)
        report["startup"] = {}
        for name in backends:
            if name != "numpy":
                log(f"cold and warm start-up of {name}")
                report["startup"][name] = startup(name, options.threads)
    report["load_average_end"] = load_average()
    report["seconds"] = (datetime.now(UTC) - started).total_seconds()
    return report


def bench_size(stack: Stack, backends: dict[str, Any], levels: int, options: BenchOptions,
               report: dict[str, Any], log: Log) -> dict[str, Any]:
    h, w = stack.shape
    n_pairs = len(stack.pairs)
    row: dict[str, Any] = {"size": f"{w}x{h}", "label": stack.label, "pixels": h * w,
                           "pairs": n_pairs, "frames": int(stack.frames.shape[0]),
                           "bank_levels": stack.bank.n_levels, "results": {}}
    peak = (report["roofline"].get("fma") or {}).get("gflops")
    flops = flops_per_stack(stack.plan, stack.bank, stack.shape)
    crop = stack.crop(CROP)
    reference_crop = None
    outputs = {}
    for name, backend in backends.items():
        if name == "numpy" and h * w > 640 * 480:
            row["results"][name] = {"skipped": "the reference is timed at 640x480 only"}
            continue
        if name == "numpy":
            # the reference is slow: one run on the baseline's pairs, no warm-up needed
            n_run, repeats = min(n_pairs, options.baseline_pairs), 1
            log(f"{row['size']}: numpy reference (one run, {n_run} pairs)")
            c0, t0 = time.process_time(), time.perf_counter()
            backend.search_stack(stack.frames, stack.pairs[:n_run], stack.intervals[:n_run],
                                 stack.bank, stack.params, stack.noise)
            walls, cpus = [time.perf_counter() - t0], [time.process_time() - c0]
        else:
            log(f"{row['size']}: {name} ({options.repeats} runs after a warm-up)")
            n_run = n_pairs
            out, walls, cpus = _timed(
                lambda b=backend: b.search_stack(stack.frames, stack.pairs, stack.intervals,
                                                 stack.bank, stack.params, stack.noise),
                options.repeats, options.budget)
            repeats = len(walls)
            outputs[name] = out
        wall = statistics.median(walls)
        entry = {"ms_per_pair": 1e3 * wall / n_run, "pairs_timed": n_run,
                 "cpu_ms_per_pair": 1e3 * statistics.median(cpus) / n_run, "runs": repeats,
                 "mpixel_per_s": h * w * n_run / wall / 1e6,
                 "gflops": flops * n_run / n_pairs / wall / 1e9}
        if peak:
            entry["fraction_of_fma_peak"] = entry["gflops"] / peak
        if name != "numpy":
            if reference_crop is None:
                log(f"{row['size']}: the reference on a central {CROP}x{CROP} crop")
                reference_crop = reference_search(crop.frames, crop.pairs, crop.intervals,
                                                  crop.bank, crop.params, crop.noise)
            entry["vs_reference_on_crop"] = compare(
                crop, backend.search_stack(crop.frames, crop.pairs, crop.intervals, crop.bank,
                                           crop.params, crop.noise), reference_crop)
            if not entry["vs_reference_on_crop"]["matches"]:
                log(f"WARNING: {name} does not match the reference on {crop.label}")
        row["results"][name] = entry
    fast = [n for n in outputs if n != "numpy"]
    for other in fast[1:]:
        row["results"][other]["vs_" + fast[0]] = agreement = compare(
            stack, outputs[other], outputs[fast[0]])
        if not agreement["matches"]:
            log(f"WARNING: {other} and {fast[0]} disagree on {stack.label}")

    log(f"{row['size']}: OpenCV baseline, {levels} levels on {options.baseline_pairs} pairs")
    n_base = min(n_pairs, options.baseline_pairs)
    base, walls, cpus = _timed(lambda: baseline_opencv.search_stack(
        stack.frames, stack.pairs[:n_base], stack.intervals[:n_base], levels,
        stack.params.window_radius, stack.bank.truncate), options.repeats, options.budget)
    base_ms = 1e3 * statistics.median(walls) / n_base
    row["baseline"] = {"levels": levels, "ms_per_pair": base_ms, "pairs_timed": n_base,
                       "cpu_ms_per_pair": 1e3 * statistics.median(cpus) / n_base,
                       "runs": len(walls),
                       "mpixel_per_s": h * w * n_base / statistics.median(walls) / 1e6,
                       "gflops": flops_baseline(stack, levels, n_base)
                       / statistics.median(walls) / 1e9}
    if peak:
        row["baseline"]["fraction_of_fma_peak"] = row["baseline"]["gflops"] / peak
    for entry in row["results"].values():
        if "ms_per_pair" in entry:
            entry["speedup_vs_baseline"] = base_ms / entry["ms_per_pair"]
            entry["cpu_speedup_vs_baseline"] = (row["baseline"]["cpu_ms_per_pair"]
                                                / entry["cpu_ms_per_pair"])
    if (w, h) == (640, 480):
        truth = stack.true_delta_sigma()
        lo, hi = stack.depth_range
        acc = {"baseline_delta_sigma_rms": rms(base, truth[:n_base])}
        for name, out in outputs.items():
            acc[f"{name}_delta_sigma_rms"] = rms(out.delta_sigma, truth)
            acc[f"{name}_delta_sigma_rms_timed_pairs"] = rms(out.delta_sigma[:n_base],
                                                             truth[:n_base])
            acc[f"{name}_depth_rms_of_range"] = rms(
                stack.fused_depth(out.delta_sigma, out.confidence), stack.truth) / (hi - lo)
        row["accuracy"] = acc
    return row


def calibrate(stack: Stack, backend: Any, name: str, log: Log) -> dict[str, Any]:
    """Δσ RMS against the truth: ours, and the baseline for each level count; the choice."""
    truth = stack.true_delta_sigma()
    ours = backend.search_stack(stack.frames, stack.pairs, stack.intervals, stack.bank,
                                stack.params, stack.noise)
    target = rms(ours.delta_sigma, truth)
    table = []
    for levels in CALIBRATION_LEVELS:
        base = baseline_opencv.search_stack(stack.frames, stack.pairs, stack.intervals, levels,
                                            stack.params.window_radius, stack.bank.truncate)
        table.append({"levels": levels, "delta_sigma_rms": rms(base, truth)})
        log(f"  baseline {levels} levels: Δσ RMS {table[-1]['delta_sigma_rms']:.4f} px "
            f"(ours {target:.4f})")
    good = [t["levels"] for t in table if t["delta_sigma_rms"] <= target]
    return {"scene": stack.label + " gradient, all pairs", "ours": name,
            "ours_delta_sigma_rms": target, "baseline": table,
            "chosen_levels": good[0] if good else CALIBRATION_LEVELS[-1],
            "matched": bool(good)}


def scaling(backend: Any, name: str, options: BenchOptions, log: Log) -> dict[str, Any]:
    """ns per pixel and pair on central crops of the largest render, 0.3 to 4 Mpixel."""
    big = render_stack(*SCALING_SIZES[-1], log)
    rows = []
    for w, h in SCALING_SIZES:
        y0, x0 = (big.shape[0] - h) // 2, (big.shape[1] - w) // 2
        frames = big.frames[:, y0:y0 + h, x0:x0 + w]
        _, walls, cpus = _timed(lambda f=frames: backend.search_stack(
            f, big.pairs, big.intervals, big.bank, big.params, big.noise),
            max(3, options.repeats // 2), options.budget and options.budget / 3)
        per = 1e9 / (h * w * len(big.pairs))
        rows.append({"size": f"{w}x{h}", "mpixel": h * w / 1e6,
                     "ns_per_pixel_pair": statistics.median(walls) * per,
                     "cpu_ns_per_pixel_pair": statistics.median(cpus) * per})
        log(f"  {w}x{h}: {rows[-1]['ns_per_pixel_pair']:.0f} ns per pixel and pair")
    mean = statistics.mean(r["cpu_ns_per_pixel_pair"] for r in rows)
    for r in rows:
        r["cpu_vs_mean"] = r["cpu_ns_per_pixel_pair"] / mean - 1
    return {"backend": name, "rows": rows}


STARTUP_PROBE = """
import json, time, numpy as np
t0 = time.perf_counter()
from kernels import BackendSpec, get_backend
from kernels.geometric.reference import GeometricParams
from kernels.scale_space import BlurBank
b = get_backend(BackendSpec({name!r}, threads={threads!r}))
t1 = time.perf_counter()
rng = np.random.default_rng(0)
frames = rng.random((3, 64, 64)).astype(np.float32)
b.search_stack(frames, [(0, 2)], [(-3.0, 3.0)], BlurBank.covering(3.0), GeometricParams(), 0.01)
t2 = time.perf_counter()
print(json.dumps({{"import_s": t1 - t0, "first_call_s": t2 - t1}}))
"""


def startup(name: str, threads: int | None) -> dict[str, Any]:
    """Cold (empty cache) and warm (cache filled) start-up, each in a fresh process."""
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="dfd-bench-cache-") as tmp:
        env = {k: v for k, v in os.environ.items() if not k.startswith("POCL_CACHE")}
        env["DFD_CACHE_DIR"] = tmp
        for label in ("cold", "warm"):
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-c", STARTUP_PROBE.format(
                name=name, threads=threads)], capture_output=True, text=True, env=env,
                timeout=600)
            if proc.returncode != 0:
                out[label] = {"error": proc.stderr.strip().splitlines()[-1:]}
                continue
            data = json.loads(proc.stdout.strip().splitlines()[-1])
            data["process_s"] = time.perf_counter() - t0
            out[label] = data
    return out


# ------------------------------------------------------------------------------ reporting

def versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for pkg in ("dfd", "numpy", "scipy", "opencv-python-headless", "taichi", "pyopencl",
                "pocl-binary-distribution"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _options_dict(o: BenchOptions) -> dict[str, Any]:
    return {"sizes": [f"{w}x{h}" for w, h in o.sizes], "repeats": o.repeats, "quick": o.quick,
            "backends": list(o.backends) if o.backends else None, "threads": o.threads,
            "baseline_pairs": o.baseline_pairs, "budget_s": o.budget}


def markdown(report: dict[str, Any]) -> str:
    """benchmarks/RESULTS.md from a report."""
    m = report["machine"]
    lines = [
        "# Benchmarks: the geometric Δσ search",
        "",
        "Written by `dfd bench` (`make bench`); numbers from the latest run. Do not edit by hand.",
        "",
        f"- date: {report['date']}",
        f"- machine: {machine_line(m)}",
        f"- load average at start / end: {m.get('load_average')} / "
        f"{report.get('load_average_end')} (a shared machine: wall times are noisy, CPU "
        "times steadier)",
        "- versions: " + ", ".join(f"{k} {v}" for k, v in report["versions"].items()),
    ]
    for name, desc in report.get("backends", {}).items():
        lines.append(f"- backend `{name}`: {desc.get('device')} "
                     f"({', '.join(f'{k} {v}' for k, v in desc.get('versions', {}).items())})")
    for name, why in report.get("unavailable", {}).items():
        lines.append(f"- backend `{name}`: unavailable ({why})")
    roof = report["roofline"]
    fma = roof.get("fma")
    lines.append(f"- rooflines measured in this run: memory copy {roof['memory_gbps']:.1f} GB/s "
                 "(read + write, one thread); " + (
                     f"FMA rate {fma['gflops']:.0f} GFLOP/s (OpenCL, {fma['device']})"
                     if fma else "no OpenCL FMA rate"))
    if not m.get("gpus"):
        lines.append("- no GPU was available: no GPU numbers were measured.")
    sp = report["search"]
    windows = "shiftable windows" if sp["shiftable_windows"] else "centred windows"
    lines += ["", "Inputs: the 13-frame gradient stack of `dfd simulate` (gravel texture, demo "
              f"optics, shot + read noise), K-pairs with K = {sp['k']} ({sp['pairs']} pairs); "
              f"the `dfd depth` defaults: window R = {sp['window_radius']} ({windows}), "
              f"n = {sp['points']}, ε = {sp['epsilon']}. The baseline uses centred windows of "
              "the same R. Times are medians of "
              f"{report['options']['repeats']} runs after a warm-up (fewer where the `runs` "
              f"column says so: a run budget of {report['options'].get('budget_s')} s per "
              "measurement), divided by the pairs timed. "
              "`GFLOP/s` uses a FLOP model of each method (pipeline/bench.py), and `of peak` "
              "divides it by the FMA rate above. The baseline (kernels/baseline_opencv.py: "
              "`cv2.GaussianBlur` per candidate, `cv2.subtract`/`multiply`, `cv2.boxFilter`, "
              f"argmin) uses {report['baseline_levels']} candidate levels and is timed on the "
              "first pairs (its pairs are independent).", ""]
    lines += ["| size | method | runs | ms per pair | CPU ms per pair | Mpixel/s | × baseline "
              "(wall) | × baseline (CPU) | GFLOP/s | of peak |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for row in report["sizes"]:
        b = row["baseline"]
        for name, e in row["results"].items():
            if "ms_per_pair" not in e:
                lines.append(f"| {row['size']} | {name} | | ({e.get('skipped')}) | | | | | | |")
                continue
            runs = f"{e['runs']}" + (f" × {e['pairs_timed']} pairs" if e["pairs_timed"]
                                     < row["pairs"] else "")
            lines.append(
                f"| {row['size']} | {name} | {runs} | {e['ms_per_pair']:.1f} | "
                f"{e['cpu_ms_per_pair']:.1f}"
                f" | {e['mpixel_per_s']:.2f} | {e['speedup_vs_baseline']:.2f} | "
                f"{e['cpu_speedup_vs_baseline']:.2f} | {e['gflops']:.1f} | "
                f"{_pct(e.get('fraction_of_fma_peak'))} |")
        lines.append(f"| {row['size']} | OpenCV baseline ({b['levels']} levels) | "
                     f"{b['runs']} × {b['pairs_timed']} pairs | "
                     f"{b['ms_per_pair']:.1f} | {b['cpu_ms_per_pair']:.1f} | "
                     f"{b['mpixel_per_s']:.2f} | 1.00 | 1.00 | {b['gflops']:.1f} | "
                     f"{_pct(b.get('fraction_of_fma_peak'))} |")
    lines += ["", "## Agreement with the NumPy reference", "",
              f"On a central {CROP}×{CROP} crop of each input (the reference is slow): share of "
              "pixels whose Δσ is within ε of the reference, and the RMS difference of the fused "
              "depth (kernels/fusion.py) as a share of the depth range; the tolerances are the "
              "parity tests' (≥ 99.5 % within ε, < 0.1 % of the range). `(whole)`: two fast "
              "backends compared on the whole input.", "",
              "| size | backend | Δσ within ε | fused depth RMS diff / range | within the "
              "parity tolerances |",
              "| --- | --- | ---: | ---: | --- |"]
    for row in report["sizes"]:
        for name, e in row["results"].items():
            c = e.get("vs_reference_on_crop")
            if c:
                lines.append(f"| {row['size']} | {name} | {100 * c['delta_sigma_within_eps']:.3f} %"
                             f" | {100 * c['depth_rms_diff_of_range']:.4f} % | "
                             f"{_yes(c.get('matches'))} |")
            for key, val in e.items():
                if key.startswith("vs_") and key != "vs_reference_on_crop":
                    lines.append(f"| {row['size']} (whole) | {name} {key.replace('_', ' ')} | "
                                 f"{100 * val['delta_sigma_within_eps']:.3f} % | "
                                 f"{100 * val['depth_rms_diff_of_range']:.4f} % | "
                                 f"{_yes(val.get('matches'))} |")
    for row in report["sizes"]:
        if "accuracy" in row:
            a = row["accuracy"]
            lines += ["", f"## Accuracy on the {row['size']} gradient scene (against the truth)",
                      "", "| method | Δσ RMS (px), all pairs | Δσ RMS, timed pairs | fused "
                      "depth RMS / range |", "| --- | ---: | ---: | ---: |"]
            for name in row["results"]:
                if f"{name}_delta_sigma_rms" in a:
                    lines.append(f"| {name} | {a[name + '_delta_sigma_rms']:.4f} | "
                                 f"{a[name + '_delta_sigma_rms_timed_pairs']:.4f} | "
                                 f"{100 * a[name + '_depth_rms_of_range']:.3f} % |")
            lines.append(f"| OpenCV baseline ({row['baseline']['levels']} levels) | | "
                         f"{a['baseline_delta_sigma_rms']:.4f} | |")
    cal = report.get("calibration")
    if cal:
        lines += ["", "## Baseline level count", "",
                  f"Δσ RMS against the truth on the {cal['scene']}: ours ({cal['ours']}) "
                  f"{cal['ours_delta_sigma_rms']:.4f} px. The baseline uses the fewest levels "
                  f"that are no worse: **{cal['chosen_levels']}**"
                  + ("" if cal["matched"] else " (none matched; the largest tried)") + ".", "",
                  "| levels | Δσ RMS (px) |", "| ---: | ---: |"]
        lines += [f"| {t['levels']} | {t['delta_sigma_rms']:.4f} |" for t in cal["baseline"]]
    sc = report.get("scaling")
    if sc:
        lines += ["", f"## Cost per pixel against size ({sc['backend']})", "",
                  "Central crops of the 2048×2048 render, same pairs and bank.", "",
                  "| size | Mpixel | ns per pixel and pair | CPU ns per pixel and pair | "
                  "CPU vs mean |", "| --- | ---: | ---: | ---: | ---: |"]
        lines += [f"| {r['size']} | {r['mpixel']:.2f} | {r['ns_per_pixel_pair']:.0f} | "
                  f"{r['cpu_ns_per_pixel_pair']:.0f} | {100 * r['cpu_vs_mean']:+.0f} % |"
                  for r in sc["rows"]]
    st = report.get("startup")
    if st:
        lines += ["", "## Start-up", "", "A fresh process running a 3×64×64 search: `cold` with "
                  "an empty cache directory (kernels compiled), `warm` with the cache it left.",
                  "", "| backend | cold: first call (s) | cold: process (s) | warm: first call (s)"
                  " | warm: process (s) |", "| --- | ---: | ---: | ---: | ---: |"]
        for name, d in st.items():
            c, w = d.get("cold", {}), d.get("warm", {})
            lines.append(f"| {name} | {_num(c.get('first_call_s'))} | {_num(c.get('process_s'))}"
                         f" | {_num(w.get('first_call_s'))} | {_num(w.get('process_s'))} |")
    lines.append("")
    return "\n".join(lines)


def _yes(x: bool | None) -> str:
    return "" if x is None else ("yes" if x else "**no**")


def _pct(x: float | None) -> str:
    return "" if x is None else f"{100 * x:.1f} %"


def _num(x: float | None) -> str:
    return "" if x is None else f"{x:.2f}"
