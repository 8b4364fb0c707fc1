"""Sparsification curves: does a method's confidence rank its errors?

Keep the fraction ``f`` of the pixels a method is most confident about and measure the RMS
error (Eq. 39) over them, for ``f`` from small to everything the method reports. A confidence
that ranks errors gives a curve that rises with ``f``; the **oracle** curve, the same pixels
ranked by their true error, is the lowest any ranking can reach. Pixels the method leaves NaN
count as the least confident, so the curve ends at the method's valid fraction.

Two methods compare fairly **at equal coverage**: :func:`at_equal_coverage` takes both curves
at the smaller of their two valid fractions, so neither gains by keeping fewer pixels.

``python -m benchmarks.sparsification`` runs ``dfd depth`` with each method on rendered stacks
(:mod:`benchmarks.common`) and writes ``benchmarks/SPARSIFICATION.md`` and
``benchmarks/sparsification.png``; :func:`sparsification_curve` and :func:`plot_curves` serve
any method or benchmark.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FRACTIONS = tuple(np.round(np.linspace(0.05, 1.0, 20), 2))


@dataclass(frozen=True)
class Curve:
    """One depth map's errors (depth − truth) in the order of its confidence, most confident
    first, and in the order of their size (the oracle); NaN depths last in both."""

    by_confidence: NDArray[np.float64]
    by_error: NDArray[np.float64]

    @property
    def valid_fraction(self) -> float:
        return float(np.mean(np.isfinite(self.by_confidence))) if self.by_confidence.size else 0.0

    def at(self, fraction: float, oracle: bool = False) -> float | None:
        """RMS of the most confident ``fraction`` of the pixels (``oracle``: of the smallest
        errors); ``None`` past the valid fraction."""
        errors = self.by_error if oracle else self.by_confidence
        k = int(round(fraction * len(errors)))
        top = errors[:k]
        return float(np.sqrt(np.mean(top**2))) if k and np.all(np.isfinite(top)) else None

    def sampled(self, fractions: tuple[float, ...] = FRACTIONS, oracle: bool = False
                ) -> list[float | None]:
        return [self.at(f, oracle) for f in fractions]


def sparsification_curve(depth: NDArray, confidence: NDArray, truth: NDArray) -> Curve:
    """The curve of one depth map (module docstring). Pixels where ``truth`` is NaN are left
    out; NaN depths rank last whatever their confidence says."""
    depth, truth = np.asarray(depth, np.float64), np.asarray(truth, np.float64)
    known = np.isfinite(truth)
    errors = (depth - truth)[known]
    finite = np.isfinite(errors)
    conf = np.where(finite, np.asarray(confidence, np.float64)[known], -np.inf)
    by_conf = errors[np.argsort(-conf, kind="stable")]
    by_error = errors[np.argsort(np.where(finite, np.abs(errors), np.inf), kind="stable")]
    return Curve(by_conf, by_error)


def at_equal_coverage(a: Curve, b: Curve) -> tuple[float, float | None, float | None]:
    """``(f, rms_a, rms_b)`` at ``f``, the smaller of the two valid fractions."""
    f = min(a.valid_fraction, b.valid_fraction)
    return f, a.at(f), b.at(f)


def plot_curves(curves: dict[str, dict[str, Curve]], out: Path, scale: float = 1.0,
                unit: str = "") -> None:
    """One panel per stack: each method's curve (solid) and its oracle (dotted), RMS times
    ``scale`` (e.g. 100/range for % of the range)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(curves)
    cols = min(4, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), dpi=110,
                             squeeze=False)
    for ax, name in zip(axes.ravel(), names, strict=False):
        for k, (method, c) in enumerate(curves[name].items()):
            colour = f"C{k}"
            f = np.array(FRACTIONS)
            rms = np.array([np.nan if v is None else v * scale for v in c.sampled()])
            orc = np.array([np.nan if v is None else v * scale for v in c.sampled(oracle=True)])
            ax.plot(f, rms, "-", color=colour, label=f"{method} ({c.valid_fraction:.2f} valid)")
            ax.plot(f, orc, ":", color=colour, lw=0.8)
        ax.set_title(name, fontsize=8)
        ax.set_xlim(0, 1)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.supxlabel("fraction of pixels kept, most confident first (dotted: ranked by true error)",
                  fontsize=8)
    fig.supylabel(f"RMS of the kept pixels {unit}", fontsize=8)
    fig.tight_layout()
    tmp = out.with_name(out.name + ".partial.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)


def _run(store: Path, method: str, backend: str, settings: tuple[str, ...]
         ) -> tuple[NDArray, NDArray]:
    from pipeline.config import load_config
    from pipeline.stages.depth import run_depth
    from pipeline.store.layout import open_store

    run_depth(store, load_config(None, settings, {"depth": {"method": method,
                                                            "backend": backend}}), quiet=True)
    group = open_store(store)
    return np.asarray(group["depth"][...]), np.asarray(group["confidence"][...])


def main() -> None:
    from benchmarks.common import ground_truth, machine_info, machine_line, rendered_store
    from kernels import BackendSpec, get_backend
    from pipeline.simulate.focus_stack import SimulationSpec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="geometric,mrf")
    ap.add_argument("--scenes", default="gradient,staircase,dome,waves")
    ap.add_argument("--textures", default="gravel,brick,retina,moon")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--out", type=Path, default=Path("benchmarks"))
    a = ap.parse_args()
    backend = get_backend(BackendSpec(a.backend)).name
    curves: dict[str, dict[str, Curve]] = {}
    rows: list[dict[str, Any]] = []
    for scene in a.scenes.split(","):
        for texture in a.textures.split(","):
            dump, store = rendered_store(SimulationSpec(scene=scene, texture=texture))
            truth = ground_truth(dump)
            span = float(np.nanmax(truth) - np.nanmin(truth))
            name = f"{scene}/{texture}"
            curves[name] = {m: sparsification_curve(*_run(store, m, backend, ()), truth)
                            for m in a.methods.split(",")}
            row: dict[str, Any] = {"stack": name}
            methods = list(curves[name].values())
            for m, c in curves[name].items():
                full = c.at(c.valid_fraction)
                row[m] = {"valid": c.valid_fraction,
                          "rms_of_range": None if full is None else full / span}
            if len(methods) == 2:
                f, ra, rb = at_equal_coverage(*methods)
                row["equal"] = {"fraction": f, "rms_of_range": [
                    None if v is None else v / span for v in (ra, rb)]}
            rows.append(row)
            print(json.dumps(row), flush=True)
    plot_curves({k: v for k, v in curves.items()}, a.out / "sparsification.png",
                unit="(depth units)")
    methods = a.methods.split(",")
    lines = ["# Sparsification: RMS against the fraction kept, most confident first", "",
             f"{machine_line(machine_info())}. Backend `{backend}`; rendered 640×480, 13 frames "
             "(`dfd simulate`, demo optics, shot + read noise); RMS as % of the true depth "
             "range. See `sparsification.png` for the curves.", "",
             "| stack | " + " | ".join(f"{m} RMS / valid" for m in methods)
             + (" | equal coverage: fraction, " + " / ".join(methods) if len(methods) == 2
                else "") + " |",
             "| --- | " + " | ".join("---" for _ in methods)
             + (" | --- |" if len(methods) == 2 else " |")]

    def pct(v: float | None) -> str:
        return "–" if v is None else f"{100 * v:.2f} %"

    for row in rows:
        cells = [f"{pct(row[m]['rms_of_range'])} / {row[m]['valid']:.3f}" for m in methods]
        if "equal" in row:
            e = row["equal"]
            cells.append(f"{e['fraction']:.3f}: " + " / ".join(pct(v) for v in
                                                                e["rms_of_range"]))
        lines.append(f"| {row['stack']} | " + " | ".join(cells) + " |")
    (a.out / "SPARSIFICATION.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
