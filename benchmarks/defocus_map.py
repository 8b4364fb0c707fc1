"""Single-image defocus maps (seed 001): accuracy against rendered truth, speed, tiling.

``python -m benchmarks.defocus_map`` renders six 640×480 layered scenes
(:mod:`kernels.render_single`; real scikit-image textures, shot and read noise; seeds and
scenes that were not used while choosing the defaults: those were chosen on
``TUNING_SCENES``, seeds 301-304, which this benchmark never reports) and writes
``benchmarks/DEFOCUS_MAP.md`` and ``benchmarks/results/defocus_map.json``:

- **Accuracy** of the seed's method (segment-mean propagation) and of Zhuo & Sim's matting
  propagation, side by side: σ RMS and MAE in px and as a share of the true σ range, over the
  whole map and at the edge pixels; the RTF-style normalised MSE and MAE.
- **Speed**: seconds and seconds per megapixel of the whole map on each backend, and the
  matting baseline in the same process; the seed's 9 s against 35 s as a ratio.
- **Tiling**: the map computed on 256² tiles with the method's halo against the whole image.

Timings are wall-clock and CPU time on whatever machine runs it; the file records the machine
and its load.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from benchmarks.common import machine_info, machine_line
from benchmarks.sparsification import FRACTIONS, plot_curves, pooled, sparsification_curve
from kernels.backends import BACKENDS, BackendSpec, BackendUnavailable, get_backend
from kernels.defocus_map import reference as ref
from kernels.defocus_map.metrics import blur_errors
from kernels.optics import FocusedLens
from kernels.render_single import LayeredScene, SingleRender, render_single
from pipeline.scheduling.tiles import TileGrid
from pipeline.simulate.scenes import load_texture

HERE = Path(__file__).resolve().parent
SHAPE = (480, 640)
LENS = FocusedLens.from_optics(50.0, 1500.0, f_number=2.0, pixel_size_mm=0.0059)
SEED_TABLE_1 = {"zhuo_seconds": 35.0, "ours_seconds": 9.0}


@dataclass(frozen=True)
class BenchScene:
    name: str
    textures: tuple[str, ...]
    scene: LayeredScene
    sharp: bool  # a sharp-edged textured scene: the issue's 10 % target applies


SCENES = (
    # textures without depth of field of their own: the issue's sharp-edged textured scenes
    BenchScene("sharp textures, focus near", ("gravel", "immunohistochemistry", "brick",
                                              "grass"),
               LayeredScene(SHAPE, planes=4, focus_side="far", seed=201), True),
    BenchScene("sharp textures, focus far", ("grass", "brick", "hubble_deep_field", "gravel"),
               LayeredScene(SHAPE, planes=4, focus_side="near", seed=202), True),
    BenchScene("sharp textures, slanted backdrop", ("brick", "grass", "gravel",
                                                    "immunohistochemistry"),
               LayeredScene(SHAPE, planes=4, slanted_backdrop=True, seed=203), True),
    # photographs as textures: they carry their own depth of field (blur the truth calls 0)
    BenchScene("photographs, focus near", ("rocket", "chelsea", "immunohistochemistry",
                                           "retina"),
               LayeredScene(SHAPE, planes=4, focus_side="far", seed=101), False),
    BenchScene("photographs, focus far", ("coffee", "brick", "astronaut", "gravel"),
               LayeredScene(SHAPE, planes=4, focus_side="near", seed=102), False),
    BenchScene("photographs, slanted backdrop", ("grass", "camera", "moon", "chelsea"),
               LayeredScene(SHAPE, planes=4, slanted_backdrop=True, seed=103), False),
    BenchScene("soft edges (2 px)", ("retina", "rocket", "brick", "coffee"),
               LayeredScene(SHAPE, planes=4, soft_edge_px=2.0, seed=104), False),
    BenchScene("blurry texture in focus", ("astronaut", "gravel", "immunohistochemistry",
                                           "grass"),
               LayeredScene(SHAPE, planes=4, blurry_texture_px=2.0, seed=105), False),
    BenchScene("strong noise", ("chelsea", "hubble_deep_field", "camera", "brick"),
               LayeredScene(SHAPE, planes=4, full_well=2000.0, read_noise=0.01, seed=106),
               False),
)


# The scenes the defaults were chosen on (gradient_sigma, line_min_blur, segment_min_edges),
# held apart from SCENES: other seeds and layouts, with the same five sharp textures in other
# orders (there are no other sharp ones). Not reported here; kept so the choice can be redone.
TUNING_SCENES = (
    BenchScene("tuning 1", ("brick", "gravel", "grass", "hubble_deep_field"),
               LayeredScene(SHAPE, planes=4, focus_side="far", seed=301), True),
    BenchScene("tuning 2", ("immunohistochemistry", "grass", "gravel", "brick"),
               LayeredScene(SHAPE, planes=4, focus_side="near", seed=302), True),
    BenchScene("tuning 3", ("gravel", "hubble_deep_field", "brick", "grass"),
               LayeredScene(SHAPE, planes=4, slanted_backdrop=True, seed=303), True),
    BenchScene("tuning 4", ("grass", "immunohistochemistry", "brick", "gravel"),
               LayeredScene(SHAPE, planes=4, focus_side="far", seed=304), True),
)


# The confidence's parameters (confidence_px to fill_px) were chosen on TUNING_SCENES and on
# these three (blurry texture in focus, soft edges, photographs; other seeds and orders), by
# sparsification curves (RMS of the most confident 25/50/75 % against the whole map).
CONFIDENCE_TUNING_SCENES = TUNING_SCENES + (
    BenchScene("tuning blurry", ("gravel", "grass", "astronaut", "immunohistochemistry"),
               LayeredScene(SHAPE, planes=4, blurry_texture_px=2.0, seed=305), False),
    BenchScene("tuning soft", ("brick", "coffee", "retina", "gravel"),
               LayeredScene(SHAPE, planes=4, soft_edge_px=2.0, seed=306), False),
    BenchScene("tuning photo", ("camera", "grass", "chelsea", "rocket"),
               LayeredScene(SHAPE, planes=4, focus_side="near", seed=307), False),
)


def render(scene: BenchScene) -> SingleRender:
    textures = [load_texture(name, scene.scene.shape, False) for name in scene.textures]
    return render_single(scene.scene, textures, LENS)


def timed(fn: Any, *args: Any, repeat: int = 1) -> tuple[Any, float, float]:
    """``fn(*args)``, its best wall-clock and CPU seconds over ``repeat`` runs."""
    best_wall = best_cpu = float("inf")
    out = None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args)
        best_wall = min(best_wall, time.perf_counter() - w0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return out, best_wall, best_cpu


def ambiguity(bench: BenchScene, render_: SingleRender, params: ref.DefocusMapParams,
              ours: ref.DefocusMap) -> dict[str, float]:
    """Blurry texture at the focal plane: the in-focus plane against the same scene with
    that plane's texture sharp (the map and its confidence there, both ways)."""
    if bench.scene.blurry_texture_px == 0:
        return {}
    focus = render_.blur == 0
    twin = render(replace(bench, scene=replace(bench.scene, blurry_texture_px=0.0)))
    sharp = ref.defocus_map(twin.image, params)
    return {"in_focus_blur_mean": float(ours.blur[focus].mean()),
            "in_focus_confidence": float(ours.confidence[focus].mean()),
            "sharp_twin_blur_mean": float(sharp.blur[focus].mean()),
            "sharp_twin_confidence": float(sharp.confidence[focus].mean())}


KEPT = (0.25, 0.5, 0.75, 1.0)  # fractions of the pixels kept, most confident first
# RMS at KEPT of the same maps ranked by the confidence before it was rewritten (commit
# c12ac08: per-edge precision · a²/(a² + σ²) · agreement, segment mean × support ×
# agreement), measured once on SCENES; a record, as SEED_TABLE_1 is
PREVIOUS_CONFIDENCE = {
    "sharp textures, focus near": (0.609, 0.471, 0.485, 0.437),
    "sharp textures, focus far": (0.471, 0.495, 0.570, 0.654),
    "sharp textures, slanted backdrop": (0.639, 0.603, 0.618, 0.606),
    "photographs, focus near": (0.642, 0.663, 0.541, 0.475),
    "photographs, focus far": (0.780, 0.826, 0.960, 1.419),
    "photographs, slanted backdrop": (0.885, 0.999, 0.972, 0.874),
    "soft edges (2 px)": (0.966, 1.592, 1.357, 1.205),
    "blurry texture in focus": (0.997, 0.857, 0.717, 0.817),
    "strong noise": (1.141, 1.324, 1.352, 1.282),
    "sharp textures": (0.564, 0.626, 0.598, 0.573),
    "photographs": (0.795, 0.934, 0.983, 1.000),
    "soft edges, blurry texture in focus": (0.941, 1.281, 1.080, 1.029),
    "all scenes": (0.778, 0.827, 0.938, 0.928),
}


def group_of(bench: BenchScene) -> str:
    """The scene group a sparsification curve is pooled over."""
    if bench.sharp:
        return "sharp textures"
    if bench.name.startswith("photographs"):
        return "photographs"
    if bench.scene.soft_edge_px > 0 or bench.scene.blurry_texture_px > 0:
        return "soft edges, blurry texture in focus"
    return "strong noise"


def ranking(ours: ref.DefocusMap, truth: np.ndarray) -> dict[str, Any]:
    """Sparsification of the σ map by its confidence: RMS of the most confident 25/50/75/
    100 % of the pixels and the oracle's (pixels in order of their true error); the mean
    confidence on the in-focus plane and near plane boundaries (6 px) against the rest."""
    curve = sparsification_curve(ours.blur, ours.confidence, truth)
    gy, gx = np.gradient(truth.astype(np.float64))
    boundary = ndimage.binary_dilation(np.hypot(gx, gy) > 0.05, iterations=6)
    focus = truth == 0
    mean = lambda m: float(ours.confidence[m].mean()) if m.any() else float("nan")  # noqa: E731
    return {"kept": {str(f): curve.at(f) for f in KEPT},
            "oracle": {str(f): curve.at(f, oracle=True) for f in KEPT},
            "confidence_in_focus": mean(focus), "confidence_out_of_focus": mean(~focus),
            "confidence_near_boundaries": mean(boundary),
            "confidence_off_boundaries": mean(~boundary)}


def confidence_ranking(err: np.ndarray, confidence: np.ndarray) -> dict[str, float]:
    """RMS error on the more and the less confident half of the pixels."""
    median = float(np.median(confidence))
    hi, lo = confidence > median, confidence <= median
    rms = lambda m: float(np.sqrt(np.mean(err[m] ** 2))) if m.any() else float("nan")  # noqa: E731
    return {"rms_confident_half": rms(hi), "rms_other_half": rms(lo)}


def accuracy(params: ref.DefocusMapParams, scenes: tuple[BenchScene, ...],
             matting: bool) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-scene rows, and the sparsification curves pooled per scene group."""
    rows = []
    groups: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for bench in scenes:
        r = render(bench)
        ours, wall, cpu = timed(ref.defocus_map, r.image, params)
        row: dict[str, Any] = {
            "scene": bench.name, "sharp": bench.sharp, "textures": list(bench.textures),
            "seed": bench.scene.seed, "sigma_range": [float(r.blur.min()),
                                                      float(r.blur.max())],
            "ours": {**blur_errors(ours.blur, r.blur, ours.blur_edges), "seconds": wall,
                     "cpu_seconds": cpu,
                     **confidence_ranking(ours.blur - r.blur, ours.confidence),
                     **ambiguity(bench, r, params, ours)},
            "group": group_of(bench), "ranking": ranking(ours, r.blur),
        }
        groups.setdefault(group_of(bench), []).append((ours.blur, ours.confidence, r.blur))
        if matting:
            base, wall, cpu = timed(ref.defocus_map, r.image,
                                    replace(params, propagation="matting"))
            row["matting"] = {**blur_errors(base.blur, r.blur, base.blur_edges),
                              "seconds": wall, "cpu_seconds": cpu}
        rows.append(row)
        print(f"  {bench.name}: ours {row['ours']['rms']:.3f} px RMS "
              f"({row['ours']['rms_of_range']:.1%} of range)"
              + (f", matting {row['matting']['rms']:.3f} px" if matting else ""), flush=True)
    return rows, group_curves(groups)


def group_curves(groups: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]
                 ) -> dict[str, Any]:
    """Per scene group (and all scenes): the pixels of its scenes as one set, the RMS of
    the most confident ``KEPT`` fractions, the oracle's, and the curve at ``FRACTIONS``."""
    out: dict[str, Any] = {}
    everything = [m for maps in groups.values() for m in maps]
    for name, maps in {**groups, "all scenes": everything}.items():
        depth, conf, truth = (np.concatenate([np.ravel(m[i]) for m in maps]) for i in range(3))
        curve = sparsification_curve(depth, conf, truth)
        out[name] = {"scenes": len(maps), "kept": {str(f): curve.at(f) for f in KEPT},
                     "oracle": {str(f): curve.at(f, oracle=True) for f in KEPT},
                     "curve": pooled(maps, FRACTIONS)}
    return out


def speed(params: ref.DefocusMapParams, repeat: int) -> dict[str, Any]:
    """Whole-map time on each backend (after one warm-up call), and the stages on NumPy."""
    r = render(SCENES[0])
    mpix = r.image.size / 1e6
    out: dict[str, Any] = {"shape": list(r.image.shape), "backends": {}}
    for name in BACKENDS:
        try:
            backend = get_backend(BackendSpec(name))
            backend.describe()
            fn = backend.defocus_map
            fn(r.image, params)  # warm-up: compiles kernels, starts the runtime
        except (BackendUnavailable, ImportError) as e:
            out["backends"][name] = {"unavailable": str(e)}
            continue
        _, wall, cpu = timed(fn, r.image, params, repeat=repeat)
        out["backends"][name] = {"seconds": wall, "cpu_seconds": cpu,
                                 "seconds_per_mpix": wall / mpix}
    img = r.image
    noise, gscale = ref.image_statistics(img, params)
    fields, t_fields, _ = timed(ref.edge_fields, img, params, noise, repeat=repeat)
    edges, t_canny, _ = timed(ref.canny_edges, fields, params, noise, gscale, repeat=repeat)
    sigma, error, agree = ref.combine_scales(fields, edges, params)
    weights = np.isfinite(sigma).astype(np.float64)
    _, t_guided, _ = timed(ref.guided_filter, img, sigma, weights, params.guided_radius,
                           params.guided_epsilon, repeat=repeat)
    from kernels.defocus_map.propagation import propagate_by_matting, propagate_by_segments
    from kernels.defocus_map.segmentation import l0_smooth, segment

    segments, t_segment, _ = timed(segment, img, params.segment_sigma, params.segment_k,
                                   params.segment_min_size, repeat=repeat)
    _, t_mean, _ = timed(propagate_by_segments, sigma, weights, segments, repeat=repeat)
    _, t_l0, _ = timed(l0_smooth, img, params.l0_lambda)
    _, t_matting, _ = timed(propagate_by_matting, img, sigma, params.matting_lambda,
                            params.matting_epsilon)
    out["numpy_stages"] = {"edge_fields": t_fields, "canny": t_canny, "guided_filter": t_guided,
                           "segmentation": t_segment, "segment_mean": t_mean,
                           "l0_smoothing (option)": t_l0, "matting_solve": t_matting}
    ours = out["backends"]["numpy"]["seconds"]
    _, matting_total, matting_cpu = timed(ref.defocus_map, img,
                                          replace(params, propagation="matting"))
    out["seed_ratio"] = {"ours_seconds": ours, "matting_seconds": matting_total,
                         "matting_cpu_seconds": matting_cpu,
                         "ratio": matting_total / ours,
                         "seed_ratio": SEED_TABLE_1["zhuo_seconds"]
                         / SEED_TABLE_1["ours_seconds"]}
    return out


def tiled_map(img: np.ndarray, params: ref.DefocusMapParams, tile: int,
              halo: int) -> np.ndarray:
    """The map computed tile by tile on blocks with ``halo`` (image statistics shared)."""
    noise, gscale = ref.image_statistics(img, params)
    out = np.zeros(img.shape, np.float32)
    grid = TileGrid(img.shape[0], img.shape[1], tile, halo)
    for t in grid:
        block = ref.defocus_map(img[t.block], params, noise, gscale)
        out[t.region] = block.blur[t.inner]
    return out


def tiling(params: ref.DefocusMapParams, contexts: tuple[int, ...]) -> list[dict[str, Any]]:
    r = render(SCENES[0])
    img = r.image
    noise, gscale = ref.image_statistics(img, params)
    whole = ref.defocus_map(img, params, noise, gscale).blur
    rows = []
    for context in contexts:
        p = replace(params, segment_context=context)
        tiled = tiled_map(img, p, 256, ref.halo(p))
        diff = np.abs(tiled - whole)
        rows.append({"segment_context": context, "halo": ref.halo(p),
                     "rms_difference": float(np.sqrt(np.mean(diff**2))),
                     "share_over_0.1px": float(np.mean(diff > 0.1)),
                     "tiled_rms_vs_truth": blur_errors(tiled, r.blur)["rms"],
                     "whole_rms_vs_truth": blur_errors(whole, r.blur)["rms"]})
    return rows


def markdown(results: dict[str, Any]) -> str:
    lines = [
        "# Single-image defocus maps (seed 001)",
        "",
        f"`python -m benchmarks.defocus_map`. {len(results['accuracy'])} rendered 640×480 "
        "photographs of layered "
        "scenes (`kernels/render_single.py`: four planes, real scikit-image textures, shot "
        "noise at 20 000 e⁻ and read noise 0.002 unless said, σ from 0 to 4 px through a "
        "50 mm f/2 lens focused at 1.5 m). Held out: the defaults were chosen on four other "
        "sharp-texture scenes (`TUNING_SCENES`, seeds 301-304; the same five sharp textures "
        "in other orders and layouts, as there are no others), and the confidence's on "
        "those and three more (`CONFIDENCE_TUNING_SCENES`, seeds 305-307: blurry texture in "
        "focus, soft edges, photographs), never on these. "
        "The photographs among the textures (rocket, chelsea, "
        "coffee, astronaut, camera, moon, retina) have depth of field of their own, which the "
        "truth counts as σ = 0; the 'sharp textures' scenes use only brick, gravel, grass, "
        "immunohistochemistry and hubble_deep_field. "
        f"Machine: {machine_line(results['machine'])} (at the end; shared with other work, "
        "so timings are noisy and ratios within one run hold better).",
        "",
        "## Accuracy: σ error in px (and as a share of the true σ range)",
        "",
        "| scene | method | RMS | MAE | RMS at edges | MAE at edges | norm. MSE | norm. MAE "
        "| s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in results["accuracy"]:
        for method in ("ours", "matting"):
            if method not in row:
                continue
            e = row[method]
            label = "seed 001 (segment mean)" if method == "ours" else "Zhuo & Sim (matting)"
            lines.append(
                f"| {row['scene']}{' †' if row['sharp'] else ''} | {label} "
                f"| {e['rms']:.3f} ({e['rms_of_range']:.1%}) | {e['mae']:.3f} "
                f"({e['mae_of_range']:.1%}) | {e['edges_rms']:.3f} "
                f"({e['edges_rms_of_range']:.1%}) | {e['edges_mae']:.3f} "
                f"| {e['normalized_mse']:.4f} | {e['normalized_mae']:.4f} | {e['seconds']:.2f} |")
    sharp = [r["ours"]["rms_of_range"] for r in results["accuracy"] if r["sharp"]]
    lines += [
        "",
        "† sharp-edged textured scene: the issue aims at σ RMS ≤ 10 % of the range over the "
        f"whole map there; these reach {min(sharp):.1%} to {max(sharp):.1%}.",
        "'At edges' compares `blur_edges` (the cleaned sparse map) with the truth at its "
        "pixels; the normalised MSE/MAE clip both maps at the truth's largest σ and divide "
        "by it (as RTF results are reported).",
        "",
        "## Confidence: sparsification of the σ map",
        "",
        "σ RMS (px) of the most confident 25 / 50 / 75 / 100 % of the pixels (the confidence "
        "ranks them), and the oracle's (pixels in order of their true error, the best any "
        "confidence could do with the same map). A confidence that ranks the errors gives a "
        "curve that starts low and rises; `benchmarks/defocus_map_sparsification.png` "
        "draws the group curves. Groups pool their scenes' pixels (so confidence is also "
        "compared across scenes).",
        "",
        "| scene group | scenes | 25 % | 50 % | 75 % | 100 % | oracle 25 % | oracle 50 % "
        "| oracle 75 % | previous confidence 25 / 50 / 75 % |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    f3 = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731

    def previous(name: str) -> str:
        old = PREVIOUS_CONFIDENCE.get(name)
        return " / ".join(f"{v:.3f}" for v in old[:3]) if old else "–"

    for name, g in results["sparsification"].items():
        k, o = g["kept"], g["oracle"]
        lines.append(f"| {name} | {g['scenes']} | " + " | ".join(f3(k[str(f)]) for f in KEPT)
                     + " | " + " | ".join(f3(o[str(f)]) for f in KEPT[:3])
                     + f" | {previous(name)} |")
    lines += ["", "'Previous confidence': the same maps ranked by the confidence of commit "
                  "c12ac08 (per-edge precision × softness `a²/(a² + σ²)` × agreement), "
                  "measured once (`PREVIOUS_CONFIDENCE` in the benchmark)."]
    lines += ["", "Per scene (RMS, confident half and the rest as before; mean confidence on "
                  "the in-focus plane and off it, within 6 px of a plane boundary and away):",
              "", "| scene | 25 % | 50 % | 75 % | 100 % | oracle 25 % | oracle 50 % "
                  "| previous 25 / 50 / 75 % "
                  "| RMS, confident half | RMS, other half | conf. in focus | out of focus "
                  "| near boundaries | away |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- "
              "| --- |"]
    for row in results["accuracy"]:
        e, q = row["ours"], row["ranking"]
        k, o = q["kept"], q["oracle"]
        lines.append(f"| {row['scene']} | " + " | ".join(f3(k[str(f)]) for f in KEPT)
                     + f" | {f3(o['0.25'])} | {f3(o['0.5'])} | {previous(row['scene'])} "
                     f"| {e['rms_confident_half']:.3f} "
                     f"| {e['rms_other_half']:.3f} | {q['confidence_in_focus']:.2f} "
                     f"| {q['confidence_out_of_focus']:.2f} "
                     f"| {q['confidence_near_boundaries']:.2f} "
                     f"| {q['confidence_off_boundaries']:.2f} |")
    amb = next((r for r in results["accuracy"] if "in_focus_confidence" in r["ours"]), None)
    if amb:
        e = amb["ours"]
        lines += ["", "Blurry texture at the focal plane (true σ = 0, its texture blurred by "
                      f"2 px): the map reads {e['in_focus_blur_mean']:.2f} px there with mean "
                      f"confidence {e['in_focus_confidence']:.2f}; the same scene with that "
                      f"texture sharp reads {e['sharp_twin_blur_mean']:.2f} px with confidence "
                      f"{e['sharp_twin_confidence']:.2f}."]
    s = results["speed"]
    lines += ["", f"## Speed ({s['shape'][1]}×{s['shape'][0]}, whole map, best of "
                  f"{results['repeat']})", "",
              "| backend | s | s per Mpixel | CPU s |", "| --- | --- | --- | --- |"]
    for name, b in s["backends"].items():
        if "unavailable" in b:
            lines.append(f"| {name} | unavailable: {b['unavailable']} | | |")
        else:
            lines.append(f"| {name} | {b['seconds']:.3f} | {b['seconds_per_mpix']:.3f} "
                         f"| {b['cpu_seconds']:.3f} |")
    lines += ["", "Stages on NumPy (s): " + ", ".join(f"{k} {v:.3f}"
                                                       for k, v in s["numpy_stages"].items())
              + ".", ""]
    sr = s["seed_ratio"]
    lines += [f"Seed 001 Table 1: Zhuo & Sim 35 s against 9 s for the seed's method, a ratio of "
              f"{sr['seed_ratio']:.1f}. Here, in the same process: matting propagation "
              f"{sr['matting_seconds']:.2f} s against {sr['ours_seconds']:.2f} s, a ratio of "
              f"{sr['ratio']:.1f} (the matting solve is SuperLU on the 25-point Laplacian).",
              "", f"## Tiling (256² tiles, scene '{SCENES[0].name}')", "",
              "| segment context px | halo px | RMS tiled − whole | share > 0.1 px "
              "| RMS vs truth, tiled | whole |",
              "| --- | --- | --- | --- | --- | --- |"]
    for t in results["tiling"]:
        lines.append(f"| {t['segment_context']} | {t['halo']} | {t['rms_difference']:.3f} "
                     f"| {t['share_over_0.1px']:.1%} | {t['tiled_rms_vs_truth']:.3f} "
                     f"| {t['whole_rms_vs_truth']:.3f} |")
    lines += ["", "The per-pixel stages are exact on a tile with `pixel_reach` of halo (tested). "
                  "Canny's hysteresis, the segments and their means are not local: a tile "
                  "sees only the segments inside its block, so its map differs from the whole "
                  "image's where segments are cut.", "",
              "Defaults: `" + json.dumps(results["params"]) + "`", ""]
    return "\n".join(lines)


def plot_sparsification(sparse: dict[str, Any], out: Path) -> Path:
    """One panel per scene group: the confidence's curve and its oracle, and the previous
    confidence at ``KEPT`` (``PREVIOUS_CONFIDENCE``; no oracle drawn for it)."""
    panels: dict[str, dict[str, dict[str, Any]]] = {}
    for name, g in sparse.items():
        curves = {"confidence": g["curve"]}
        if name in PREVIOUS_CONFIDENCE:
            curves["previous confidence (c12ac08)"] = {
                "fractions": list(KEPT), "rms": list(PREVIOUS_CONFIDENCE[name]),
                "oracle": [None] * len(KEPT)}
        panels[f"{name} ({g['scenes']})"] = curves
    return plot_curves(panels, out, "σ RMS (px) of the pixels kept",
                       "Defocus map (seed 001): sparsification by its confidence, held-out "
                       "scenes")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="two scenes, no matting accuracy, one timing run")
    parser.add_argument("--out", type=Path, default=HERE / "DEFOCUS_MAP.md")
    parser.add_argument("--plot", type=Path, default=HERE / "defocus_map_sparsification.png")
    args = parser.parse_args()
    params = ref.DefocusMapParams()
    scenes = SCENES[:2] if args.quick else SCENES
    repeat = 1 if args.quick else 3
    print("accuracy", flush=True)
    acc, sparse = accuracy(params, scenes, matting=not args.quick)
    print("speed", flush=True)
    spd = speed(params, repeat)
    print("tiling", flush=True)
    til = tiling(params, (0, 32) if args.quick else (0, 32, 96))
    results = {"machine": machine_info(), "repeat": repeat, "params": asdict(params),
               "accuracy": acc, "sparsification": sparse, "speed": spd, "tiling": til}
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "defocus_map.json").write_text(json.dumps(results, indent=1))
    args.out.write_text(markdown(results))
    plot_sparsification(sparse, args.plot)
    print(f"wrote {args.plot}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
