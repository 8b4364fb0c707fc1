"""Benchmarks for real-stack handling: uncalibrated stage sweeps, all-in-focus, speed.

    .venv/bin/python benchmarks/real_stacks.py uncalibrated [--geometric-default-k]
    .venv/bin/python benchmarks/real_stacks.py aif
    .venv/bin/python benchmarks/real_stacks.py speed
    .venv/bin/python benchmarks/real_stacks.py report   # the tables into README.md
    .venv/bin/python benchmarks/real_stacks.py plot     # sparsification_uncalibrated.png

Each writes ``benchmarks/results/<name>.json`` and prints a Markdown table (copied into
``benchmarks/REAL.md``). Rendered stacks are cached under ``datasets/generated/real-stacks/``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import machine_info, rendered_dump
from pipeline.config import load_pipeline_config
from pipeline.errors import InputError
from pipeline.simulate.focus_stack import SimulationSpec
from pipeline.stages.depth import run_depth
from pipeline.stages.evaluate import depth_metrics
from pipeline.store.ingest import ingest
from pipeline.store.layout import open_store

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"

# 41-frame stage sweeps with no blur slope in the manifest (uncalibrated), 640 × 480: the six
# of the first benchmark, then low-contrast textures (fluorescence-like puncta, Poisson-limited
# with a 1 000 e⁻ full well; retina-like vessels) and texture edges on depth edges (steps)
POISSON = {"full_well": 1000.0, "read_noise": 0.001}
UNCALIBRATED = [("gradient", "gravel", {}), ("dome", "gravel", {}), ("waves", "gravel", {}),
                ("staircase", "gravel", {}), ("gradient", "grass", {}), ("waves", "grass", {}),
                ("dome", "fluorescence", POISSON), ("waves", "fluorescence", POISSON),
                ("dome", "vessels", {}), ("waves", "vessels", {}), ("staircase", "steps", {})]
FIRST_SIX = 6
SPARSIFICATION_GROUPS = {
    "gravel, grass (the first six)": lambda k: k.split("/")[1] in ("gravel", "grass"),
    "fluorescence, vessels": lambda k: k.split("/")[1] in ("fluorescence", "vessels"),
    "steps (texture edges = depth edges)": lambda k: k.endswith("/steps")}
# the depth-from-focus defaults before issue 18 (for comparison): 0.8 px window, 5-point fits
# everywhere, no uniqueness, spread or locality tests (the noise model is today's)
DFF_BEFORE = {"window_sigma": 0.8, "narrow_ratio": 0.0, "peak_separation": 1000,
              "max_spread": 1e9, "locality": 0.0}


def stored(dump: Path) -> Path:
    """A fresh store of ``dump`` (no arrays left from an earlier run)."""
    store = dump.parent / f"{dump.name}.zarr"
    ingest(dump, store, overwrite=True, quiet=True)
    return store


def rms_of(estimate: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    m = depth_metrics(estimate, truth)
    return {"rms": m["rms"], "valid_fraction": m["valid_fraction"]}


def _load_rows(name: str) -> dict[str, dict[str, Any]]:
    path = RESULTS / f"{name}.json"
    if not path.exists():
        return {}
    return {f"{r['scene']}/{r['texture']}": r for r in json.loads(path.read_text())["rows"]}


def run_uncalibrated(args: argparse.Namespace) -> dict[str, Any]:
    """RMS in frame steps on 41-frame uncalibrated stage sweeps. Rows are cached in the
    results file by scene and method, so a run can add the slow geometric columns later."""
    from benchmarks.sparsification import arrays_of_store, pooled
    from kernels.focus import laplacian_argmax

    methods = args.methods.split(",")
    cached = {} if args.force else _load_rows("uncalibrated")
    rows = []
    arrays: dict[tuple[str, str], Any] = {}  # (row, method) -> depth, confidence, truth
    for scene, texture, extra in UNCALIBRATED:
        key = f"{scene}/{texture}"
        row: dict[str, Any] = dict(cached.get(key, {"scene": scene, "texture": texture}))
        todo = [m for m in methods if m not in row]
        if todo:
            spec = SimulationSpec(scene=scene, texture=texture, width=640, height=480,
                                  frames=41, sweep="stage", blur_slope=0.5, seed=1, **extra)
            dump = rendered_dump(spec)
            truth = np.load(dump / "ground_truth_depth.npy")
            store = stored(dump)
        for method in todo:
            t = time.perf_counter()
            if method == "argmax_laplacian":
                from kernels.focus import FocusParams, depth_from_focus
                from kernels.noise import stack_noise_model

                frames = np.asarray(open_store(store)["frames"][...], np.float32) / 65535
                argmax = laplacian_argmax(frames).astype(float)
                params = FocusParams()
                peak = depth_from_focus(frames, np.arange(len(frames), dtype=float), params,
                                        stack_noise_model(frames))
                dff_valid = peak.confidence >= params.min_confidence
                row[method] = {**rms_of(argmax, truth),
                               "rms_where_dff_valid": rms_of(
                                   np.where(dff_valid, argmax, np.nan), truth)["rms"]}
                continue
            k = {"dff": None, "dff_before": None, "geometric_k3": 3,
                 "geometric_default_k": None}[method]
            config = load_pipeline_config(overrides={
                "depth": {"method": "geometric" if method.startswith("geometric") else "dff",
                          "k": k, "backend": "auto"},
                **({"dff": DFF_BEFORE} if method == "dff_before" else {})})
            try:
                run_depth(store, config, quiet=True)
            except InputError as e:  # self-calibration needs texture it may not find
                row[method] = {"rms": float("nan"), "valid_fraction": 0.0,
                               "error": f"{e.where}: {e.message}"}
                continue
            g = open_store(store)
            row[method] = {**rms_of(g["depth"][...], truth),
                           "seconds": time.perf_counter() - t}
            arrays[key, method] = arrays_of_store(store, truth)
            if method.startswith("geometric"):
                params = g["depth"].attrs["dfd"]["parameters"]
                row[method].update(blur_slope=params["blur_slope"]["blur_slope"], k=params["k"])
        rows.append(row)
        print(json.dumps(row), flush=True)
    keys = [f"{scene}/{texture}" for scene, texture, _ in UNCALIBRATED]
    curves: dict[str, dict[str, Any]] = {}
    for name, part in SPARSIFICATION_GROUPS.items():
        for m in ("dff_before", "dff", "geometric_k3"):
            if all((k, m) in arrays for k in keys if part(k)):
                curves.setdefault(name, {})[m] = pooled(
                    [arrays[k, m] for k in keys if part(k)])
    result = {"benchmark": "uncalibrated", "machine": machine_info(), "true_blur_slope": 0.5,
              "frames": 41, "size": [640, 480], "rows": rows, "sparsification": curves}
    lines = ["| scene / texture | argmax-Laplacian: all / where DFF is valid | "
             "DFF, earlier defaults | DFF (ours, default) | "
             "geometric, K = 3, c self-calibrated |",
             "| --- | --- | --- | --- | --- |"]

    def cell(r: dict[str, Any], m: str, extra: str = "") -> str:
        if m not in r:
            return "not run"
        v = r[m]
        if "error" in v:
            return "self-calibration failed" if "self-calibration" in v["error"] else "failed"
        part = f"{v['rms']:.3f}"
        if v.get("valid_fraction", 1.0) < 0.995:
            part += f" ({100 * v['valid_fraction']:.0f} % valid)"
        if extra and extra in v:
            part += f", c = {v[extra]:.3f}"
        return part

    for i, r in enumerate(rows):
        am = r.get("argmax_laplacian", {})
        am_cell = (f"{am['rms']:.3f} / {am['rms_where_dff_valid']:.3f}"
                   if "rms_where_dff_valid" in am else cell(r, "argmax_laplacian"))
        lines.append(f"| {r['scene']} / {r['texture']} | {am_cell} | "
                     f"{cell(r, 'dff_before')} | {cell(r, 'dff')} | "
                     f"{cell(r, 'geometric_k3', 'blur_slope')} |")
        if i + 1 in (FIRST_SIX, len(rows)):
            part = rows[:FIRST_SIX] if i + 1 == FIRST_SIX else rows[FIRST_SIX:]
            label = "mean of the six above" if i + 1 == FIRST_SIX else "mean of the five above"
            means = []
            for m in ("dff_before", "dff", "geometric_k3"):
                done = [r[m] for r in part if m in r and np.isfinite(r[m]["rms"])]
                text = (f"**{np.mean([v['rms'] for v in done]):.3f}** "
                        f"({100 * np.mean([r[m]['valid_fraction'] for r in part]):.0f} % "
                        "valid)") if done else ""
                if done and len(done) < len(part):
                    text += f", RMS of the {len(done)} with a depth"
                means.append(text)
            lines.append(f"| {label} | | {means[0]} | {means[1]} | {means[2]} |")
    result["markdown"] = "\n".join(lines)
    return result


def plot_uncalibrated(args: argparse.Namespace) -> dict[str, Any]:
    """Sparsification curves of DFF (now and before) and the geometric method on the
    uncalibrated sweeps (pooled per group of scenes, from the last ``uncalibrated`` run);
    writes benchmarks/sparsification_uncalibrated.png."""
    from benchmarks.sparsification import plot_curves

    curves = json.loads((RESULTS / "uncalibrated.json").read_text())["sparsification"]
    labels = {"dff_before": "DFF, earlier defaults", "dff": "DFF (default)",
              "geometric_k3": "geometric, K = 3"}
    panels = {name: {labels[m]: c for m, c in group.items()} for name, group in curves.items()}
    out = plot_curves(panels, ROOT / "benchmarks" / "sparsification_uncalibrated.png",
                      "RMS (frame steps)",
                      "Sparsification: 41-frame uncalibrated stage sweeps "
                      "(benchmarks/real_stacks.py)")
    return {"benchmark": "plot", "markdown": f"wrote {out}"}


AIF_STACKS = [
    ("stage41-gradient-gravel", None), ("stage41-dome-gravel", None),
    ("stage41-waves-grass", None), ("stage41-staircase-gravel", None),
    ("aif-brick-colour", SimulationSpec(scene="waves", texture="brick", width=640, height=480,
                                        frames=21, sweep="stage", blur_slope=0.6, color=True,
                                        seed=2)),
    ("aif-moving-grass", SimulationSpec(scene="gradient", texture="grass", width=640,
                                        height=480, frames=21, sweep="stage", blur_slope=0.4,
                                        shift_px=1.5, magnification_step=0.003, seed=3)),
]


def image_scores(estimate: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    est = np.clip(estimate, 0, 1).astype(np.float64)
    gt = truth.astype(np.float64)
    return {"psnr": float(peak_signal_noise_ratio(gt, est, data_range=1.0)),
            "ssim": float(structural_similarity(gt, est, data_range=1.0,
                                                channel_axis=-1 if gt.ndim == 3 else None))}


def run_aif(args: argparse.Namespace) -> dict[str, Any]:
    """PSNR and SSIM against the true sharp texture: sr (ours), pick, argmax. The moving stack
    goes through ``dfd register`` first and its truth is cropped like the registered grid."""
    from pipeline.stages.aif import run_aif as fuse
    from pipeline.stages.register import run_register

    rows = []
    for name, spec in AIF_STACKS:
        if spec is None:
            scene, texture = name.split("-")[1:]
            spec = SimulationSpec(scene=scene, texture=texture, width=640, height=480,
                                  frames=41, sweep="stage", blur_slope=0.5, seed=1)
        dump = rendered_dump(spec)
        store = stored(dump)
        truth = np.load(dump / "ground_truth_aif.npy")
        config = load_pipeline_config()
        row: dict[str, Any] = {"stack": name, "frames": spec.frames, "colour": spec.color,
                               "moving": spec.shift_px > 0}
        if row["moving"]:
            run_register(store, config, quiet=True)
        for method in ("sr", "pick", "argmax"):
            t = time.perf_counter()
            fuse(store, config, method, quiet=True)
            g = open_store(store)
            out = g["aif"][...].astype(np.float64) / 65535.0
            y0, x0 = g["aif"].attrs["dfd"]["crop"]
            gt = truth[y0 : y0 + out.shape[0], x0 : x0 + out.shape[1]]
            row[method] = {**image_scores(out, gt), "seconds": time.perf_counter() - t}
        rows.append(row)
        print(json.dumps(row), flush=True)
    lines = ["| stack | SR (ours, default) | pick | argmax (plain) |",
             "| --- | --- | --- | --- |"]
    for r in rows:
        label = (f"{r['stack']} ({r['frames']} frames"
                 + (", colour" if r["colour"] else "") + (", registered" if r["moving"] else "")
                 + ")")
        best = max(("sr", "pick", "argmax"), key=lambda m: r[m]["psnr"])
        cells = [(f"**{r[m]['psnr']:.2f} dB**" if m == best else f"{r[m]['psnr']:.2f} dB")
                 + f" / {r[m]['ssim']:.4f}" for m in ("sr", "pick", "argmax")]
        lines.append(f"| {label} | {cells[0]} | {cells[1]} | {cells[2]} |")
    return {"benchmark": "aif", "machine": machine_info(), "rows": rows,
            "markdown": "\n".join(lines)}


REGISTRATION = [
    ("reg-gradient-gravel-c0.25", SimulationSpec(scene="gradient", texture="gravel", width=400,
                                                 height=300, frames=41, sweep="stage",
                                                 blur_slope=0.25, shift_px=1.5,
                                                 magnification_step=0.003, seed=6)),
    ("reg-waves-grass-c0.25", SimulationSpec(scene="waves", texture="grass", width=400,
                                             height=300, frames=41, sweep="stage",
                                             blur_slope=0.25, shift_px=1.5,
                                             magnification_step=0.003, seed=7)),
    ("reg-gradient-gravel-c0.5", SimulationSpec(scene="gradient", texture="gravel", width=400,
                                                height=300, frames=41, sweep="stage",
                                                blur_slope=0.5, shift_px=1.5,
                                                magnification_step=0.003, seed=6)),
    ("reg-dome-camera-c0.6", SimulationSpec(scene="dome", texture="camera", width=400,
                                            height=300, frames=21, sweep="stage",
                                            blur_slope=0.6, shift_px=1.5,
                                            magnification_step=0.003, seed=3)),
]


def run_registration(args: argparse.Namespace) -> dict[str, Any]:
    """Residual of the estimated transforms against the rendered ones, over the crop."""
    from kernels import registration as rg

    rows = []
    for name, spec in REGISTRATION:
        dump = rendered_dump(spec)
        truth = json.loads((dump / "ground_truth.json").read_text())
        frames = np.asarray(open_store(stored(dump))["frames"][...]).astype(np.float32)
        n, h, w = frames.shape
        c = ((w - 1) / 2, (h - 1) / 2)
        true = [rg.similarity_about(t["scale"], tuple(t["shift"]), c)
                for t in truth["transforms"]]
        t0 = time.perf_counter()
        res = rg.register_stack(frames / 65535.0, rg.RegistrationParams())
        seconds = time.perf_counter() - t0
        ys, xs = rg.common_crop(res.transforms, (h, w))
        gy, gx = np.mgrid[ys.start:ys.stop:4, xs.start:xs.stop:4]
        grid = np.stack([gx, gy], -1).reshape(-1, 2).astype(float)
        err = np.stack([np.linalg.norm(rg.apply(m, grid) - rg.apply(t, grid), axis=-1)
                        for m, t in zip(res.transforms, true, strict=True)])
        unregistered = max(float(np.abs(rg.apply(t, grid) - grid).max()) for t in true)
        rows.append({"stack": name, "frames": n, "blur_slope": spec.blur_slope,
                     "scene": spec.scene, "texture": spec.texture,
                     "rms_px": float(np.sqrt(np.mean(err**2))), "max_px": float(err.max()),
                     "motion_px": unregistered, "seconds": seconds})
        print(json.dumps(rows[-1]), flush=True)
    lines = ["| stack | frames | c (px/frame) | motion (max px) | residual RMS | residual max |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['scene']} / {r['texture']} | {r['frames']} | {r['blur_slope']} | "
                     f"{r['motion_px']:.1f} | {r['rms_px']:.3f} px | {r['max_px']:.3f} px |")
    return {"benchmark": "registration", "machine": machine_info(), "rows": rows,
            "markdown": "\n".join(lines)}


SPEED_SPEC = SimulationSpec(scene="gradient", texture="gravel", width=400, height=400,
                            frames=41, sweep="stage", blur_slope=0.5, shift_px=1.5,
                            magnification_step=0.003, seed=5)


def _best(fn: Any, repeats: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def run_speed(args: argparse.Namespace) -> dict[str, Any]:
    """41 × 400 × 400: registration + depth + all-in-focus, in-process kernels (best of
    ``--repeats``), the pipeline stages on a store, and the ``dfd`` commands as processes;
    beside a plain OpenCV baseline (ECC per neighbour pair, Laplacian argmax, argmax pick)."""
    import subprocess

    import cv2

    from kernels import aif as aifk
    from kernels import focus as fo
    from kernels import registration as rg
    from kernels.noise import stack_noise_sigma
    from pipeline.stages.aif import run_aif as fuse
    from pipeline.stages.register import run_register

    dump = rendered_dump(SPEED_SPEC)
    store = stored(dump)
    frames = np.asarray(open_store(store)["frames"][...]).astype(np.float32) / 65535.0
    n = len(frames)
    z = np.arange(n, dtype=float)
    reps = args.repeats

    def register() -> np.ndarray:
        res = rg.register_stack(frames, rg.RegistrationParams())
        crop = rg.common_crop(res.transforms, frames.shape[1:])
        return np.stack([rg.registered_frame(f, m, crop, "cubic")
                         for f, m in zip(frames, res.transforms, strict=True)])

    t_reg, reg = _best(register, reps)
    t_depth, peak = _best(lambda: fo.depth_from_focus(reg, z, fo.FocusParams(),
                                                      stack_noise_sigma(reg)), reps)
    t_sr, _ = _best(lambda: aifk.fuse_sparse(reg, aifk.AifParams()), reps)
    t_pick, _ = _best(lambda: aifk.fuse_pick(reg, peak.index), reps)

    def plain() -> None:
        warp = np.eye(2, 3, dtype=np.float32)
        chain = {n // 2: np.eye(3)}
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
        for order in (range(n // 2 + 1, n), range(n // 2 - 1, -1, -1)):
            for k in order:
                j = k - 1 if k > n // 2 else k + 1
                _, m = cv2.findTransformECC(frames[j], frames[k], warp.copy(),
                                            cv2.MOTION_AFFINE, crit, None, 5)
                chain[k] = np.vstack([m, [0, 0, 1]]) @ chain[j]
        out = np.stack([cv2.warpAffine(frames[k], chain[k][:2], frames.shape[:0:-1],
                                       flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
                        for k in range(n)])
        aifk.fuse_argmax(out)

    t_plain, _ = _best(plain, 1)

    config = load_pipeline_config()
    stages = {}
    t = time.perf_counter()
    run_register(store, config, quiet=True)
    stages["register"] = time.perf_counter() - t
    t = time.perf_counter()
    run_depth(store, config, quiet=True)
    stages["depth"] = time.perf_counter() - t
    t = time.perf_counter()
    fuse(store, config, "sr", quiet=True)
    stages["aif"] = time.perf_counter() - t
    dfd = str(ROOT / ".venv" / "bin" / "dfd")
    commands = {}
    for cmd in (["register"], ["depth"], ["aif"]):
        t = time.perf_counter()
        subprocess.run([dfd, *cmd, "-q", str(store)], check=True)
        commands[cmd[0]] = time.perf_counter() - t
    result = {"benchmark": "speed", "machine": machine_info(), "stack": [n, 400, 400],
              "kernels_best_of": reps,
              "kernels": {"register": t_reg, "depth_dff": t_depth, "aif_sr": t_sr,
                          "aif_pick": t_pick},
              "plain_opencv": t_plain, "pipeline_stages": stages, "dfd_commands": commands}
    k = result["kernels"]
    lines = [
        "| path | registration | depth (DFF) | all-in-focus | total |",
        "| --- | --- | --- | --- | --- |",
        f"| kernels, AIF = SR (default) | {t_reg:.2f} s | {t_depth:.2f} s | {t_sr:.2f} s | "
        f"**{t_reg + t_depth + t_sr:.2f} s** |",
        f"| kernels, AIF = pick | {t_reg:.2f} s | {t_depth:.2f} s | {k['aif_pick']:.2f} s | "
        f"**{t_reg + t_depth + k['aif_pick']:.2f} s** |",
        f"| pipeline stages on a store (zarr I/O) | {stages['register']:.2f} s | "
        f"{stages['depth']:.2f} s | {stages['aif']:.2f} s | {sum(stages.values()):.2f} s |",
        f"| `dfd register/depth/aif` processes | {commands['register']:.2f} s | "
        f"{commands['depth']:.2f} s | {commands['aif']:.2f} s | "
        f"{sum(commands.values()):.2f} s |",
        f"| plain OpenCV: ECC affine per pair + Laplacian argmax pick | | | | "
        f"{t_plain:.2f} s |",
    ]
    result["markdown"] = "\n".join(lines)
    return result


def run_report(args: argparse.Namespace) -> dict[str, Any]:
    """The tables of ``benchmarks/results/*.json`` into the marked places of README.md and
    benchmarks/REAL.md."""
    import re

    tables = {}
    for name in ("uncalibrated", "aif", "speed", "registration"):
        path = RESULTS / f"{name}.json"
        if path.exists():
            tables[name] = json.loads(path.read_text())["markdown"]
    for doc in (ROOT / "README.md", ROOT / "benchmarks" / "REAL.md"):
        text = doc.read_text()
        for name, table in tables.items():
            text = re.sub(rf"<!-- real:{name} -->.*?<!-- /real:{name} -->",
                          f"<!-- real:{name} -->\n{table}\n<!-- /real:{name} -->",
                          text, flags=re.S)
        doc.write_text(text)
    return {"benchmark": "report", "markdown": "\n\n".join(tables.values())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    sub = parser.add_subparsers(dest="name", required=True)
    unc = sub.add_parser("uncalibrated", help="RMS in frame steps on uncalibrated sweeps")
    unc.add_argument("--methods", default="argmax_laplacian,dff_before,dff,geometric_k3",
                     help="comma-separated: argmax_laplacian, dff_before, dff, geometric_k3, "
                          "geometric_default_k")
    unc.add_argument("--force", action="store_true", help="ignore cached rows")
    sub.add_parser("aif", help="all-in-focus PSNR/SSIM against the sharp texture")
    speed = sub.add_parser("speed", help="41 × 400 × 400: registration + depth + AIF")
    speed.add_argument("--repeats", type=int, default=3)
    sub.add_parser("registration", help="transform residuals on rendered moving stacks")
    sub.add_parser("report", help="copy the latest tables into README.md")
    sub.add_parser("plot", help="sparsification curves of the uncalibrated sweeps")
    args = parser.parse_args()
    result = {"uncalibrated": run_uncalibrated, "aif": run_aif, "speed": run_speed,
              "registration": run_registration, "report": run_report,
              "plot": plot_uncalibrated}[args.name](args)
    RESULTS.mkdir(parents=True, exist_ok=True)
    if args.name not in ("report", "plot"):
        (RESULTS / f"{args.name}.json").write_text(json.dumps(result, indent=2))
    print(result["markdown"])


if __name__ == "__main__":
    main()
