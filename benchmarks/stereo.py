"""Three-view stereo beside OpenCV's StereoSGBM, and the fusion of per-depth-of-field maps
(thesis 003), on rendered deep scenes (``python -m benchmarks.stereo``).

- **Scenes.** 640×480, a 12 mm lens on 6 µm pixels (``f = 2000 px``), views 15 mm apart: a back
  wall at 4 m, a floor rising from 0.5 m, three objects (rectangles or ellipses, slightly
  slanted) at random depths, real textures (scikit-image samples), shot noise (30 000 e⁻) and
  read noise (0.4 % of full scale), rendered by :mod:`kernels.render_views`. The scenes here
  (seeds 0-2, their texture sets) are not the ones the defaults were chosen on (seeds 101-103,
  other texture roles).
- **Stereo.** Each scene stopped down to f/8 and focused at 1 m (blur σ ≤ about 1 px): our
  stereo on every CPU backend asked for, and StereoSGBM on the centre and right views (8-bit,
  the same disparity range), in one run. Bad-pixel rates at 0.5/1/2 px and RMS (px) against the
  true disparity, over all pixels (SGBM's invalid pixels count as bad) and over the pixels SGBM
  leaves valid; time per call (best of three, wall clock and process CPU time).
- **Fusion.** Each scene at f/2, focused by ``plan_focus_settings`` for a 4 px circle of
  confusion over 0.5-4 m (three settings): stereo per group, DFEET, and the confidence fusion;
  RMS of depth (mm) over the whole scene against every single group's map. The confidence
  fusion is run with the groups' depths of field (what the benchmark knows from the plan),
  without them (what ``dfd fuse`` does: stores carry no DOF), and with the previous rule (the
  group of largest weight proposes, focus power 8, no DOF) for comparison.

Writes ``benchmarks/STEREO.md`` and ``benchmarks/DOF_FUSION.md``.
"""

from __future__ import annotations

import argparse
import functools
import math
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from benchmarks.common import machine_info, machine_line
from kernels import BackendSpec, get_backend
from kernels.depth_fusion import (
    ConfidenceFusionParams,
    DfeetParams,
    dfeet,
    fuse_by_confidence,
)
from kernels.optics import (
    ThinLens,
    depth_from_disparity,
    disparity_from_depth,
    lens_with_f_number,
    plan_focus_settings,
)
from kernels.render_views import RenderedViews, deep_scene, render_views
from kernels.runtime import BackendUnavailable, cache_dir
from kernels.stereo.reference import StereoParams, stereo_disparity
from pipeline.simulate.scenes import load_texture

ROOT = Path(__file__).resolve().parents[1]
SHAPE = (480, 640)
PIXEL_MM = 0.006
FOCAL_MM = 12.0
FOCAL_PX = FOCAL_MM / PIXEL_MM
BASELINE_MM = 15.0
NEAR_MM, FAR_MM = 500.0, 4000.0
COC_PX = 4.0
SCENES = [  # seed, textures: wall, floor, three objects
    (0, ("brick", "gravel", "astronaut", "coffee", "immunohistochemistry")),
    (1, ("retina", "grass", "chelsea", "rocket", "camera")),
    (2, ("hubble_deep_field", "brick", "moon", "astronaut", "gravel")),
]
# the scenes the confidence fusion's pick, powers and share were chosen on (not the ones above)
FUSION_TUNING_SCENES = [
    (5, ("brick", "grass", "chelsea", "rocket", "camera")),
    (6, ("brick", "gravel", "moon", "coffee", "camera")),
    (7, ("retina", "brick", "astronaut", "coffee", "gravel")),
    (8, ("grass", "moon", "rocket", "immunohistochemistry", "brick")),
]
THRESHOLDS = (0.5, 1.0, 2.0)


def lens(f_number: float) -> ThinLens:
    """The benchmark camera: ``ρ = 1/(pixel·√2)`` as in ``configs/optics``."""
    return lens_with_f_number(ThinLens(FOCAL_MM, 1.0, 1 / PIXEL_MM / math.sqrt(2)), f_number)


def disparity_range() -> tuple[int, int]:
    """The labels the scene's depth range needs (both methods get the same)."""
    d = disparity_from_depth([FAR_MM, NEAR_MM], FOCAL_PX, BASELINE_MM)
    return int(math.floor(d[0])) - 2, int(math.ceil(d[1])) + 2


def render(seed: int, textures: tuple[str, ...], f_number: float,
           focus_mm: list[float]) -> RenderedViews:
    """One scene for these focus settings (cached under ``DFD_CACHE_DIR/renders``)."""
    tag = f"views-{seed}-f{f_number:g}-" + "-".join(f"{f:.0f}" for f in focus_mm)
    path = cache_dir("renders") / f"{tag}.npz"
    if path.exists():
        with np.load(path) as z:
            return RenderedViews(z["views"], z["sharp"], z["depth_mm"], z["disparity"],
                                 tuple(float(f) for f in z["focus"]))
    rng = np.random.default_rng(seed)
    tex = [load_texture(t, SHAPE, False) for t in textures]
    depths = [rng.uniform(550, 800), rng.uniform(900, 1600), rng.uniform(1800, 3500)]
    layers = deep_scene(SHAPE, tex, FOCAL_PX, BASELINE_MM, depths, FAR_MM, NEAR_MM, rng)
    r = render_views(layers, SHAPE, lens(f_number), FOCAL_PX, BASELINE_MM, focus_mm, rng)
    np.savez_compressed(path, views=r.views, sharp=r.sharp, depth_mm=r.depth_mm,
                        disparity=r.disparity, focus=np.array(r.focus_distance_mm))
    return r


def disparity_metrics(est: np.ndarray, truth: np.ndarray,
                      mask: np.ndarray | None = None) -> dict[str, float]:
    """Bad-pixel rates (|error| > t px; a missing estimate is bad) and RMS (px)."""
    mask = np.ones(truth.shape, bool) if mask is None else mask
    err = np.abs(np.asarray(est, np.float64) - truth)[mask]
    err = np.where(np.isfinite(err), err, np.inf)
    finite = err[np.isfinite(err)]
    out = {f"bad{t:g}": float(np.mean(err > t)) for t in THRESHOLDS}
    out["rms"] = float(np.sqrt(np.mean(finite**2))) if finite.size else math.nan
    return out


def timed(fn: Callable[[], Any], repeats: int) -> tuple[Any, float, float]:
    """``fn()``'s result and its best wall and CPU seconds over ``repeats`` calls (after one
    warm-up call that compiles and caches)."""
    out = fn()
    wall, cpu = math.inf, math.inf
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = min(wall, time.perf_counter() - t), min(cpu, time.process_time() - c)
    return out, wall, cpu


def sgbm(center: np.ndarray, right: np.ndarray, d_range: tuple[int, int]) -> tuple[
        np.ndarray, np.ndarray]:
    """OpenCV's StereoSGBM on the centre (as its left image) and right views, 8-bit: a centre
    pixel at ``x`` matches ``x − d`` in the right view, our convention. Block 5, the usual
    ``P1 = 8·5²``, ``P2 = 32·5²``, 8 paths (MODE_HH), no uniqueness or speckle filtering (the
    densest output); returns the disparity and its valid mask."""
    num = 16 * math.ceil((d_range[1] - d_range[0] + 1) / 16)
    matcher = cv2.StereoSGBM_create(minDisparity=d_range[0], numDisparities=num, blockSize=5,
                                    P1=8 * 25, P2=32 * 25, disp12MaxDiff=-1,
                                    uniquenessRatio=0, speckleWindowSize=0,
                                    mode=cv2.STEREO_SGBM_MODE_HH)
    c8, r8 = (np.clip(np.rint(v * 255), 0, 255).astype(np.uint8) for v in (center, right))
    raw = matcher.compute(c8, r8)
    valid = raw > (d_range[0] - 1) * 16
    return np.where(valid, raw / 16.0, np.nan), valid


def machine() -> str:
    return f"{datetime.now(UTC).date()} · {machine_line(machine_info())}"


def stereo_section(backends: list[str], repeats: int) -> list[str]:
    d_range = disparity_range()
    params = StereoParams()
    rows, times = [], {}
    for seed, textures in SCENES:
        r = render(seed, textures, 8.0, [1000.0])
        left, center, right = r.views[0]
        (sg, valid), wall, cpu = timed(functools.partial(sgbm, center, right, d_range),
                                       repeats)
        times.setdefault("StereoSGBM (OpenCV)", []).append((wall, cpu))
        results = {"StereoSGBM (OpenCV)": sg}
        for name in backends:
            res, wall, cpu = timed(functools.partial(
                stereo_disparity, left, center, right, d_range, params,
                matcher=get_backend(BackendSpec(name)).stereo_match), repeats)
            results[f"ours ({name})"] = res.disparity
            times.setdefault(f"ours ({name})", []).append((wall, cpu))
        for method, disp in results.items():
            rows.append((seed, textures, method, disparity_metrics(disp, r.disparity),
                         disparity_metrics(disp, r.disparity, valid)))
            print(seed, method, rows[-1][3], flush=True)
    lines = ["## Three views beside StereoSGBM", "",
             f"{len(SCENES)} scenes at f/8 focused at 1 m, disparity range {d_range} px "
             f"({d_range[1] - d_range[0] + 1} labels). Our stereo uses the defaults of "
             "`StereoParams` (4 paths, 3×3 adaptive weights, equiangular sub-pixel, 3×3 "
             "median). \"all\": every pixel, an SGBM pixel it leaves invalid counts as bad; "
             "\"SGBM-valid\": only where SGBM gives a value.", "",
             "| scene | method | bad 0.5 | bad 1 | bad 2 | RMS (px) | bad 1 (SGBM-valid) | "
             "RMS (px, SGBM-valid) |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for seed, textures, method, m_all, m_valid in rows:
        lines.append(f"| {seed} ({textures[0]}/{textures[1]}) | {method} | "
                     f"{100 * m_all['bad0.5']:.2f} % | {100 * m_all['bad1']:.2f} % | "
                     f"{100 * m_all['bad2']:.2f} % | {m_all['rms']:.3f} | "
                     f"{100 * m_valid['bad1']:.2f} % | {m_valid['rms']:.3f} |")
    base = np.mean([w for w, _ in times["StereoSGBM (OpenCV)"]])
    base_cpu = np.mean([c for _, c in times["StereoSGBM (OpenCV)"]])
    lines += ["", f"### Time for one 640×480 set of three views (best of {repeats} calls, "
              "mean over the scenes; the same run)", "",
              "| method | wall (s) | × SGBM | CPU (s) | × SGBM (CPU) |",
              "| --- | ---: | ---: | ---: | ---: |"]
    for method, ts in times.items():
        wall, cpu = np.mean([w for w, _ in ts]), np.mean([c for _, c in ts])
        lines.append(f"| {method} | {wall:.3f} | {wall / base:.1f} | {cpu:.3f} | "
                     f"{cpu / base_cpu:.1f} |")
    return lines


def fusion_section(backend: str) -> list[str]:
    optics = lens(2.0)
    plan = plan_focus_settings(optics, NEAR_MM, FAR_MM, COC_PX * PIXEL_MM)
    focus = [s.focus_distance_mm for s in plan.settings]
    d_range = disparity_range()
    params = StereoParams()
    matcher = get_backend(BackendSpec(backend)).stereo_match
    lines = ["# Fusion of per-depth-of-field depth maps (thesis 003)", "", machine(), "",
             f"{len(SCENES)} scenes at f/2, three focus groups from `plan_focus_settings` "
             f"(0.5-4 m, CoC {COC_PX:g} px = {COC_PX * PIXEL_MM * 1000:g} µm):", ""]
    lines += [f"- group {g}: focus {s.focus_distance_mm:.0f} mm, DOF "
              f"{s.near_mm:.0f}-{s.far_mm:.0f} mm" for g, s in enumerate(plan.settings)]
    lines += ["", f"Stereo per group on the {backend} backend; the fused maps use the "
              "groups' centre views as their frames and the stereo confidences. RMS of depth "
              "(mm) over every pixel, and bad 1 px of the disparity `f·B/Z`.", "",
              "The RMS is set by a few thousand pixels of the 4 m wall beside the objects, "
              "where stereo puts the wall at an object's depth (always nearer than the truth): "
              "window matching and smoothing carry the object's disparity onto the wall, and "
              "in the group focused far the defocused object's blur covers the wall beside "
              "it, so that group, sharpest there, matches the object. The previous rule "
              "(largest weight, focus power 8; its agreeing groups are now averaged in inverse "
              "depth, which moves its RMS by under 0.1 mm) followed the sharp group into "
              "these errors; "
              "the confidence fusion now lets the farthest plausible group propose "
              "(`kernels/depth_fusion.py`). \"confidence fusion\" is given the groups' depths "
              "of field, \"no DOF\" is what `dfd fuse` runs (the stores carry none).", "",
              "| scene | map | RMS (mm) | bad 1 px | time (s) |",
              "| --- | --- | ---: | ---: | ---: |"]
    summary = []
    for seed, textures in SCENES + FUSION_TUNING_SCENES:
        tuning = (seed, textures) in FUSION_TUNING_SCENES
        r = render(seed, textures, 2.0, focus)
        maps, confs = [], []
        for g in range(len(focus)):
            res = stereo_disparity(*r.views[g], d_range, params, matcher=matcher)
            maps.append(depth_from_disparity(res.disparity, FOCAL_PX, BASELINE_MM))
            confs.append(res.confidence)
        maps_a, confs_a = np.stack(maps).astype(np.float32), np.stack(confs)
        frames = [r.views[g, 1][None] for g in range(len(focus))]
        fused = {}
        dof = [(s.near_mm, s.far_mm) for s in plan.settings]
        previous = ConfidenceFusionParams(pick="weight", focus_power=8.0)
        for name, fn in (
                ("DFEET", functools.partial(dfeet, maps_a, frames, DfeetParams())),
                ("confidence fusion", functools.partial(fuse_by_confidence, maps_a, confs_a,
                                                        frames, ConfidenceFusionParams(),
                                                        dof=dof)),
                ("confidence fusion, no DOF", functools.partial(
                    fuse_by_confidence, maps_a, confs_a, frames, ConfidenceFusionParams())),
                ("previous confidence fusion", functools.partial(
                    fuse_by_confidence, maps_a, confs_a, frames, previous))):
            t = time.perf_counter()
            fused[name] = (fn().depth, time.perf_counter() - t)
        entries = [(f"group {g}", m, math.nan) for g, m in enumerate(maps_a)]
        entries += [(k, d, t) for k, (d, t) in fused.items()]
        rms = {}
        for name, depth in ((n, d) for n, d, _ in entries):
            rms[name] = float(np.sqrt(np.nanmean((depth - r.depth_mm) ** 2)))
        for name, depth, seconds in [] if tuning else entries:
            bad = disparity_metrics(FOCAL_PX * BASELINE_MM / depth, r.disparity)["bad1"]
            t = "–" if math.isnan(seconds) else f"{seconds:.2f}"
            lines.append(f"| {seed} ({textures[0]}) | {name} | {rms[name]:.1f} | "
                         f"{100 * bad:.2f} % | {t} |")
            print(seed, name, rms[name], bad, flush=True)
        best = min(v for k, v in rms.items() if k.startswith("group"))
        summary.append((seed, best, rms["DFEET"], rms["confidence fusion"],
                        rms["confidence fusion, no DOF"], rms["previous confidence fusion"]))
    tuning_seeds = ", ".join(str(s) for s, _ in FUSION_TUNING_SCENES)
    lines += ["", f"Ratios to the best single group; scenes {tuning_seeds} (textures in "
              "`FUSION_TUNING_SCENES`) are those the "
              "confidence fusion's `pick`, `focus_power`, `dof_power` and `candidate_share` "
              "were chosen on.", "",
              "| scene | best single group (mm) | DFEET / best | confidence / best | "
              "confidence, no DOF / best | previous confidence / best |",
              "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for seed, best, *ratios in summary:
        tag = f"{seed} (tuning)" if seed in dict(FUSION_TUNING_SCENES) else str(seed)
        lines.append(f"| {tag} | {best:.1f} | " + " | ".join(f"{r / best:.3f}" for r in ratios)
                     + " |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backends", default="opencl,taichi",
                    help="comma-separated CPU backends for the stereo (numpy is slow)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-fusion", action="store_true")
    ap.add_argument("--no-stereo", action="store_true",
                    help="only the fusion part (DOF_FUSION.md); STEREO.md is left as it is")
    ap.add_argument("--out-dir", default=str(ROOT / "benchmarks"))
    args = ap.parse_args()
    backends = []
    for name in args.backends.split(","):
        try:
            get_backend(BackendSpec(name)).describe()
            backends.append(name)
        except (BackendUnavailable, ImportError) as e:
            print(f"skipping {name}: {e}", flush=True)
    out = Path(args.out_dir)
    if not args.no_stereo:
        lines = ["# Three-view stereo (thesis 003, DERS style)", "", machine(), ""]
        lines += stereo_section(backends, args.repeats)
        (out / "STEREO.md").write_text("\n".join(lines) + "\n")
    if not args.no_fusion:
        (out / "DOF_FUSION.md").write_text("\n".join(fusion_section(backends[0])) + "\n")


if __name__ == "__main__":
    main()
