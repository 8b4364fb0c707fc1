"""Structured-light depth from defocus (seed 002): accuracy on rendered scenes and speed.

``python -m benchmarks.structured_light [--quick] [--backend auto]`` writes
``benchmarks/STRUCTURED_LIGHT.md`` and ``benchmarks/results/structured_light.json``:

- **Accuracy** on 640×480 scenes rendered by :mod:`kernels.render_structured` (the seed's 4 cm
  staircase, fronto-parallel planes at three depths that are not calibration depths, a tilted
  plane, a dome), with real textures as albedo, shot and read noise and ambient light, a sharp
  and a slightly defocused camera, and with both calibration curves (thin lens, spline). The
  scenes, textures and seeds here were not used while the method was tuned (that was a 320×240
  ``waves``/``gravel`` set, seed 1, and the shapes at that size). Reported: depth RMS, as % of the
  working range, MAE, the 99th percentile of the error; for the staircase the pixels within one
  period of a step apart from the treads, and the seed's table (mean error, RMSE, SD, in cm).
- **Speed** of one 640×480 set (4 phase-shifted frames: normalisation, the per-profile fits,
  fusion, depth) on each backend, against a plain SciPy ``curve_fit`` per profile (timed on a
  sample of profiles and scaled to the set's count), as ratios in one run. Wall and CPU time.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from scipy.optimize import curve_fit
from scipy.special import erf

from benchmarks.common import machine_info, machine_line
from kernels.backends import BackendSpec, available_backends, get_backend
from kernels.optics import calibrate_blur_depth
from kernels.render_structured import (
    Camera,
    Projector,
    StructuredRender,
    render_structured_light,
    scene_depth,
)
from kernels.structured_light import reference as sl
from pipeline.simulate.scenes import load_texture

ROOT = Path(__file__).resolve().parents[1]
WORKING_RANGE = (395.0, 445.0)
PHASES = (0.0, 4.0, 8.0, 12.0)
CALIBRATION_DEPTHS = tuple(float(d) for d in np.arange(390.0, 451.0, 10.0))
SEED_TABLE = {"mean_error_cm": 0.0741, "rmse_cm": 0.0937, "sd_cm": 0.0509, "points": 1500,
              "seconds_per_image": "< 60 (MATLAB)"}
# scene, texture, plane depth, rng seed: none of these was used while tuning
SCENES = (("staircase", "brick", None, 21), ("plane", "grass", 402.5, 22),
          ("plane", "rocket", 418.5, 23), ("plane", "coffee", 437.0, 24),
          ("tilted", "astronaut", None, 25), ("dome", "chelsea", None, 26))
CAMERAS = {"sharp": Camera(), "defocused": Camera(focus_distance_mm=420.0)}


PROJECTOR = Projector()


def render(scene: str, texture: str, plane_mm: float | None, seed: int, camera: Camera,
           shape: tuple[int, int], projector: Projector = PROJECTOR) -> StructuredRender:
    depth = scene_depth(scene, shape, WORKING_RANGE,
                        camera.mm_per_px(float(np.mean(WORKING_RANGE))) * 640 / shape[1],
                        plane_mm)
    albedo = 0.12 + 0.83 * load_texture(texture, shape, False).astype(np.float64)
    return render_structured_light(depth, albedo, projector, camera, PHASES, WORKING_RANGE,
                                   CALIBRATION_DEPTHS, np.random.default_rng(seed))


def measure(r: StructuredRender, params: sl.FitParams, fit, model: str) -> dict:
    """Calibrate on the render's flat-target frames, then depth of its scene."""
    pattern = sl.StripePattern(16.0, 0.5)
    start = time.perf_counter()
    ambient = sl.ambient_ratio(r.flat, r.dark)
    cal = sl.calibration_blur(r.calibration, r.calibration_phases_px, r.calibration_depth_mm,
                              pattern, params, ambient=ambient, fit=fit)
    curve = calibrate_blur_depth(cal.depth_mm, cal.sigma_px, r.working_range, model)
    floor = sl.reach_floor(r.flat, r.dark)
    plan = sl.plan_frames(r.frames, r.phases_px, pattern, flat=r.flat, dark=r.dark, floor=floor)
    blur = sl.blur_map(r.frames, plan, pattern, params, flat=r.flat, dark=r.dark, floor=floor,
                       fit=fit)
    depth, confidence = sl.depth_from_blur(blur.blur, blur.confidence, curve, r.working_range)
    return {"depth": depth, "confidence": confidence, "blur": blur.blur, "curve": curve,
            "calibration": cal, "seconds": time.perf_counter() - start}


def step_band(truth: np.ndarray, width: float) -> np.ndarray:
    """Pixels within ``width`` px (along x) of a depth step."""
    jump = np.zeros(truth.shape, bool)
    jump[:, 1:] = np.abs(np.diff(truth, axis=1)) > 1.0
    cols = np.flatnonzero(jump.any(axis=0))
    x = np.arange(truth.shape[1])
    near = np.zeros(truth.shape[1], bool)
    for c in cols:
        near |= np.abs(x - (c - 0.5)) <= width
    return np.broadcast_to(near, truth.shape)


def metrics(depth: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> dict:
    ok = np.isfinite(depth) & (mask if mask is not None else True)
    err = (depth - truth)[ok].astype(np.float64)
    span = WORKING_RANGE[1] - WORKING_RANGE[0]
    if err.size == 0:
        return {"pixels": 0}
    return {"rms_mm": float(np.sqrt(np.mean(err**2))),
            "rms_pct_range": float(100 * np.sqrt(np.mean(err**2)) / span),
            "mae_mm": float(np.mean(np.abs(err))), "p99_abs_mm": float(np.percentile(
                np.abs(err), 99)), "bias_mm": float(np.mean(err)),
            "pixels": int(ok.sum()),
            "valid_fraction": float(ok.sum() / (mask.sum() if mask is not None else ok.size))}


def seed_table(depth: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> dict:
    """The seed's figures for its staircase (§4.6): mean |error|, RMSE, SD of the error, cm."""
    err = (depth - truth)[mask & np.isfinite(depth)].astype(np.float64) / 10.0
    return {"mean_error_cm": float(np.mean(np.abs(err))), "rmse_cm": float(np.sqrt(np.mean(
        err**2))), "sd_cm": float(np.std(err)), "points": int(err.size)}


def accuracy(shape: tuple[int, int], fit, scenes=SCENES, cameras=CAMERAS,
             models=("spline", "thin-lens")) -> list[dict]:
    params = sl.FitParams()
    rows = []
    for cam_name, camera in cameras.items():
        for scene, texture, plane_mm, seed in scenes:
            r = render(scene, texture, plane_mm, seed, camera, shape)
            for model in models:
                m = measure(r, params, fit, model)
                row = {"scene": scene if plane_mm is None else f"plane {plane_mm:g} mm",
                       "texture": texture, "camera": cam_name, "model": model,
                       "all": metrics(m["depth"], r.depth_mm), "seconds": m["seconds"],
                       "curve": m["curve"].describe(),
                       "calibration_sigma_px": m["calibration"].sigma_px.tolist(),
                       "true_calibration_sigma_px": Projector().defocus(
                           camera.focal_length_px).sigma(CALIBRATION_DEPTHS).tolist()}
                if scene == "staircase":
                    band = step_band(r.depth_mm, 16.0)
                    row["treads"] = metrics(m["depth"], r.depth_mm, ~band)
                    row["edges"] = metrics(m["depth"], r.depth_mm, band)
                    row["seed_table_all"] = seed_table(m["depth"], r.depth_mm,
                                                       np.ones(band.shape, bool))
                    row["seed_table_treads"] = seed_table(m["depth"], r.depth_mm, ~band)
                rows.append(row)
                print(f"{row['scene']:>18} {texture:>10} {cam_name:>9} {model:>9}: "
                      f"RMS {row['all']['rms_mm']:.3f} mm ({row['all']['rms_pct_range']:.2f} %)",
                      flush=True)
    return rows


# ---------------------------------------------------------------------------------------------
# Speed


def _plain_model(x: np.ndarray, shift: float, sigma_left: float, sigma_right: float,
                 period: float = 16.0, width: float = 8.0) -> np.ndarray:
    """The stripe and its neighbours as erf differences, sampled at pixel centres."""
    out = np.zeros_like(x)
    for k in range(-3, 4):
        lo, hi = shift + k * period - width / 2, shift + k * period + width / 2
        s_lo = sigma_left if k * period - width / 2 < 0 else sigma_right
        s_hi = sigma_left if k * period + width / 2 < 0 else sigma_right
        out += 0.5 * (erf((x - lo) / (np.sqrt(2) * s_lo)) - erf((x - hi) / (np.sqrt(2) * s_hi)))
    return out


def curve_fit_seconds_per_profile(image: np.ndarray, centre0: float, samples: int,
                                  rng: np.random.Generator) -> float:
    """A plain SciPy ``curve_fit`` of each sampled profile (its window, known levels)."""
    pattern = sl.StripePattern(16.0, 0.5)
    params = sl.FitParams()
    windows = sl.stripe_windows(image.shape[1], centre0, pattern, params)
    full = np.flatnonzero(windows.count == windows.count.max())
    picks = [(int(rng.integers(image.shape[0])), int(rng.choice(full))) for _ in range(samples)]
    start = time.perf_counter()
    for y, j in picks:
        x = np.arange(windows.count[j]) - windows.frac[j]
        v = image[y, windows.start[j] : windows.start[j] + windows.count[j]].astype(np.float64)
        try:
            curve_fit(_plain_model, x, v, p0=(0.0, 1.5, 1.5),
                      bounds=([-4.0, 0.1, 0.1], [4.0, 5.6, 5.6]))
        except RuntimeError:
            pass
    return (time.perf_counter() - start) / samples


def speed(backends: list[str], quick: bool) -> dict:
    camera = Camera()
    r = render("dome", "brick", None, 31, camera, (480, 640))
    pattern = sl.StripePattern(16.0, 0.5)
    params = sl.FitParams()
    floor = sl.reach_floor(r.flat, r.dark)
    cal = sl.calibration_blur(r.calibration, r.calibration_phases_px, r.calibration_depth_mm,
                              pattern, params, ambient=sl.ambient_ratio(r.flat, r.dark),
                              fit=get_backend(BackendSpec(backends[-1])).fit_stripes)
    curve = calibrate_blur_depth(cal.depth_mm, cal.sigma_px, r.working_range, "spline")
    out: dict = {"set": "640×480, 4 phase-shifted frames (normalise, fit, fuse, depth)"}

    def one_set(fit) -> None:
        plan = sl.plan_frames(r.frames, r.phases_px, pattern, flat=r.flat, dark=r.dark,
                              floor=floor)
        b = sl.blur_map(r.frames, plan, pattern, params, flat=r.flat, dark=r.dark,
                        floor=floor, fit=fit)
        sl.depth_from_blur(b.blur, b.confidence, curve, r.working_range)

    profiles = 0
    for name in backends:
        fit = get_backend(BackendSpec(name)).fit_stripes
        one_set(fit)  # compile and warm up
        repeats = 1 if (name == "numpy" or quick) else 3
        walls, cpus = [], []
        for _ in range(repeats):
            w, c = time.perf_counter(), time.process_time()
            one_set(fit)
            walls.append(time.perf_counter() - w)
            cpus.append(time.process_time() - c)
        out[name] = {"wall_s": min(walls), "cpu_s": min(cpus), "repeats": repeats}
        print(f"speed {name}: wall {min(walls):.3f} s, cpu {min(cpus):.3f} s", flush=True)
    plan = sl.plan_frames(r.frames, r.phases_px, pattern, flat=r.flat, dark=r.dark, floor=floor)
    norm = sl.average_along(sl.normalise(r.frames[0], r.flat, r.dark, floor), params.along)
    windows = sl.stripe_windows(640, plan.centres0[0], pattern, params)
    profiles = len(PHASES) * 480 * windows.n
    per = curve_fit_seconds_per_profile(norm, plan.centres0[0], 40 if quick else 200,
                                        np.random.default_rng(0))
    out["curve_fit"] = {"seconds_per_profile": per, "profiles": profiles,
                        "wall_s": per * profiles}
    for name in backends:
        out[name]["curve_fit_over_this"] = per * profiles / out[name]["wall_s"]
    return out


# ---------------------------------------------------------------------------------------------
# Report


def _fmt(x: float, digits: int = 3) -> str:
    return f"{x:.{digits}f}"


def markdown(result: dict) -> str:
    lines = ["# Structured-light depth from defocus (seed 002)", "",
             f"Generated {result['when']} by `python -m benchmarks.structured_light"
             f"{' --quick' if result['quick'] else ''}` on {machine_line(result['machine'])} "
             "(at the start; the machine was shared with other jobs, so wall times are high: "
             "compare CPU times and the ratios, measured in one run).", "",
             "Rendered by `kernels.render_structured`: a projector focused at 380 mm (aperture "
             "radius 4.4 mm, Gaussian PSF) casts 16 px stripes (duty ½) at 4 phases on a "
             "textured scene in the working range 395–445 mm; a 16 mm camera with 5 µm "
             f"pixels; ambient 0.08, projector 0.7 of full scale; 20 000 e⁻ full well, read "
             f"noise 0.002. Calibration: a flat target at {len(CALIBRATION_DEPTHS)} depths "
             f"({CALIBRATION_DEPTHS[0]:g}–{CALIBRATION_DEPTHS[-1]:g} mm). The *defocused* "
             "camera is focused at 420 mm through a 1 mm lens radius (up to 0.5 px of its own "
             "blur at the ends of the range). Fit parameters: the defaults of "
             f"`FitParams` ({result['params']}). Backend for accuracy: {result['backend']}.",
             "", "## Depth accuracy", "",
             "RMS over every pixel the pattern reaches (all of them here); target: under 1 % "
             "of the working range (0.5 mm).", "",
             "| scene | texture | camera | curve | RMS mm | % of range | MAE mm | p99 mm |",
             "| --- | --- | --- | --- | ---: | ---: | ---: | ---: |"]
    for row in result["accuracy"]:
        a = row["all"]
        lines.append(f"| {row['scene']} | {row['texture']} | {row['camera']} | {row['model']} "
                     f"| {_fmt(a['rms_mm'])} | {_fmt(a['rms_pct_range'], 2)} | "
                     f"{_fmt(a['mae_mm'])} | {_fmt(a['p99_abs_mm'], 2)} |")
    lines += ["", "### The staircase: treads and step edges", "",
              "Edges: pixels within one period (16 px) of a step; treads: the rest.", "",
              "| camera | curve | treads RMS mm | edges RMS mm | edges MAE mm |",
              "| --- | --- | ---: | ---: | ---: |"]
    for row in result["accuracy"]:
        if "treads" in row:
            lines.append(f"| {row['camera']} | {row['model']} | "
                         f"{_fmt(row['treads']['rms_mm'])} | {_fmt(row['edges']['rms_mm'])} | "
                         f"{_fmt(row['edges']['mae_mm'])} |")
    lines += ["", "### The seed's table (§4.6) beside the rendered staircase", "",
              "| | mean error cm | RMSE cm | SD cm | points |",
              "| --- | ---: | ---: | ---: | ---: |",
              f"| seed 002, 4 cm metal stair | {SEED_TABLE['mean_error_cm']} | "
              f"{SEED_TABLE['rmse_cm']} | {SEED_TABLE['sd_cm']} | {SEED_TABLE['points']} |"]
    for row in result["accuracy"]:
        if "seed_table_all" in row:
            for part in ("all", "treads"):
                t = row[f"seed_table_{part}"]
                lines.append(f"| rendered, {row['camera']} camera, {row['model']}, {part} | "
                             f"{t['mean_error_cm']:.4f} | {t['rmse_cm']:.4f} | "
                             f"{t['sd_cm']:.4f} | {t['points']} |")
    s = result["speed"]
    lines += ["", "## Speed of one 640×480 set", "", s["set"] + "; best of the repeats.", "",
              "| backend | wall s | CPU s | plain `curve_fit` ÷ this |",
              "| --- | ---: | ---: | ---: |"]
    for name in result["backends"]:
        lines.append(f"| {name} | {_fmt(s[name]['wall_s'])} | {_fmt(s[name]['cpu_s'])} | "
                     f"{s[name]['curve_fit_over_this']:.0f} |")
    cf = s["curve_fit"]
    lines += [f"| SciPy `curve_fit` per profile | {cf['wall_s']:.1f} (scaled) | | 1 |", "",
              f"`curve_fit`: {1e3 * cf['seconds_per_profile']:.2f} ms per profile (a sample, "
              f"scaled to the set's {cf['profiles']} profiles), the same stripe model as erf "
              "differences at pixel centres with the levels known (three unknowns), bounded "
              "trust-region fit from a fixed start.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="320×240 scenes, fewer repeats")
    ap.add_argument("--backend", default="auto", help="backend for the accuracy runs")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks")
    args = ap.parse_args(argv)
    shape = (240, 320) if args.quick else (480, 640)
    usable = [n for n, d in available_backends().items() if isinstance(d, dict)]
    backend = get_backend(BackendSpec(args.backend))
    result = {"when": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"), "quick": args.quick,
              "machine": machine_info(),
              "params": ", ".join(f"{k} = {v}" for k, v in asdict(sl.FitParams()).items()),
              "backend": backend.name, "backends": usable}
    result["speed"] = speed(usable, args.quick)
    result["accuracy"] = accuracy(shape, backend.fit_stripes)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "STRUCTURED_LIGHT.md").write_text(markdown(result))
    (args.out / "results").mkdir(exist_ok=True)
    (args.out / "results" / "structured_light.json").write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out / 'STRUCTURED_LIGHT.md'}")


if __name__ == "__main__":
    main()
