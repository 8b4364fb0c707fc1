"""Sparsification curves: how well a method's confidence ranks its own errors.

Keep the pixels a method is most confident about, a growing fraction ``f`` of all pixels with
a ground truth, and measure the RMS (Eq. 39) over them. A confidence that ranks errors well
gives a curve that starts low and rises only as uncertain pixels come in; one that ranks them
badly is flat. A curve ends at the method's valid fraction: pixels without a depth (NaN) rank
last whatever their confidence says, and beyond it the method gives no depth. The *oracle*
curve keeps pixels in order of their true error, the best any confidence could do with the
same estimates.

Two methods compare fairly **at equal coverage**: :func:`at_equal_coverage` takes both curves
at the smaller of their two valid fractions, so neither gains by keeping fewer pixels.

Any method's ``depth`` and ``confidence`` serve: :func:`sparsification_curve` gives the exact
:class:`Curve` of one map, :func:`sparsification` its samples at ``FRACTIONS`` (JSON-ready),
:func:`pooled` the pixels of several scenes as one set (a group's curve), :func:`arrays_of_store`
reads a store after ``dfd depth``, and :func:`plot_curves` draws sampled curves.

    python -m benchmarks.sparsification --out benchmarks/sparsification.png \\
        benchmarks/results/accuracy_geometric.json benchmarks/results/accuracy_dff.json
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

# fine steps at the low end, where methods that refuse most of a low-contrast scene end
FRACTIONS = np.round(np.concatenate([[0.0025, 0.005, 0.01, 0.02, 0.03, 0.04],
                                     np.linspace(0.05, 1.0, 20)]), 4)


@dataclass(frozen=True)
class Curve:
    """One depth map's errors (depth − truth) over its truth pixels, most confident first
    (``by_confidence``) and smallest first (``by_error``, the oracle); NaN depths last in
    both."""

    by_confidence: NDArray[np.float64]
    by_error: NDArray[np.float64]

    @property
    def valid_fraction(self) -> float:
        return float(np.mean(np.isfinite(self.by_confidence))) if self.by_confidence.size else 0.0

    def at(self, fraction: float, oracle: bool = False) -> float | None:
        """RMS of the most confident ``fraction`` of the truth pixels (``oracle``: of the
        smallest errors); ``None`` below one pixel or past the valid fraction."""
        errors = self.by_error if oracle else self.by_confidence
        k = int(round(float(fraction) * len(errors)))
        top = errors[:k]
        return float(np.sqrt(np.mean(top**2))) if k and np.all(np.isfinite(top)) else None

    def sampled(self, fractions: NDArray = FRACTIONS) -> dict[str, Any]:
        """``fractions``, ``rms``, ``oracle`` (``None`` where the curve does not reach) and
        ``valid_fraction``: the form :func:`plot_curves` and the JSON results take."""
        return {"fractions": [float(f) for f in fractions],
                "rms": [self.at(f) for f in fractions],
                "oracle": [self.at(f, oracle=True) for f in fractions],
                "valid_fraction": self.valid_fraction}


def sparsification_curve(depth: NDArray, confidence: NDArray, truth: NDArray) -> Curve:
    """The curve of one depth map. Pixels where ``truth`` is NaN are left out; ties in
    confidence keep the pixel order (a stable sort), so a method whose confidence is constant
    gets its plain RMS at every fraction."""
    depth, truth = np.asarray(depth, np.float64), np.asarray(truth, np.float64)
    known = np.isfinite(truth)
    errors = (depth - truth)[known]
    finite = np.isfinite(errors)
    conf = np.nan_to_num(np.asarray(confidence, np.float64)[known], nan=-np.inf)
    conf = np.where(finite, conf, -np.inf)
    by_conf = errors[np.argsort(-conf, kind="stable")]
    by_error = errors[np.argsort(np.where(finite, np.abs(errors), np.inf), kind="stable")]
    return Curve(by_conf, by_error)


def sparsification(depth: NDArray, confidence: NDArray, truth: NDArray,
                   fractions: NDArray = FRACTIONS) -> dict[str, Any]:
    """:func:`sparsification_curve` sampled at ``fractions`` (:meth:`Curve.sampled`)."""
    return sparsification_curve(depth, confidence, truth).sampled(fractions)


def at_equal_coverage(a: Curve, b: Curve) -> tuple[float, float | None, float | None]:
    """``(f, rms_a, rms_b)`` at ``f``, the smaller of the two valid fractions."""
    f = min(a.valid_fraction, b.valid_fraction)
    return f, a.at(f), b.at(f)


Scene = tuple[NDArray, NDArray, NDArray]


def arrays_of_store(store: str | Path, truth: NDArray, scale: float = 1.0) -> Scene:
    """``(depth, confidence, truth)`` of a store after ``dfd depth``, depth and truth times
    ``scale`` (e.g. ``100 / range`` for % of the depth range), as float32."""
    from pipeline.store.layout import open_store

    group = open_store(store)
    return (np.asarray(group["depth"][...], np.float32) * np.float32(scale),
            np.asarray(group["confidence"][...], np.float32),
            np.asarray(truth, np.float32) * np.float32(scale))


def pooled(scenes: list[Scene], fractions: NDArray = FRACTIONS) -> dict[str, Any]:
    """:func:`sparsification` of the pixels of several scenes taken as one set."""
    depth, conf, truth = (np.concatenate([np.ravel(s[i]) for s in scenes]) for i in range(3))
    return sparsification(depth, conf, truth, fractions)


def plot_curves(panels: dict[str, dict[str, dict[str, Any]]], out: str | Path,
                ylabel: str, title: str = "") -> Path:
    """One panel per scene group or stack (up to four in a row), one line per method (solid)
    with its oracle (dotted).

    ``panels`` maps a panel title to ``{method label: curve}``; a curve holds ``fractions``,
    ``rms`` and ``oracle`` as from :meth:`Curve.sampled` (``None`` where it does not reach).
    Written through a temporary file, so ``out`` is the old plot or the new one.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(4, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (name, curves) in zip(axes.ravel(), panels.items(), strict=False):
        for i, (label, c) in enumerate(curves.items()):
            f = np.array(c["fractions"], float)
            for key, style in (("rms", "-"), ("oracle", ":")):
                y = np.array([np.nan if v is None else v for v in c[key]], float)
                ax.plot(f, y, style, color=colours[i % len(colours)],
                        label=label if key == "rms" else None)
        reach = max((f for c in curves.values()
                     for f, v in zip(c["fractions"], c["rms"], strict=True) if v is not None),
                    default=1.0)
        ax.set_title(name, fontsize=10)
        ax.set_xlim(0, min(1.0, 1.1 * reach))
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    fig.supxlabel("fraction of pixels kept (most confident first)", fontsize=9)
    fig.supylabel(ylabel, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.text(0.99, 0.01, "dotted: the oracle (pixels in order of their true error)",
             ha="right", fontsize=7, color="0.4")
    fig.tight_layout()
    out = Path(out)
    tmp = out.with_name(out.name + ".partial.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", type=Path,
                    help="benchmarks/results/accuracy_*.json written by benchmarks.accuracy")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/sparsification.png"))
    args = ap.parse_args()
    panels: dict[str, dict[str, dict[str, Any]]] = {}
    for path in args.results:
        result = json.loads(path.read_text())
        for group, curve in result["sparsification"].items():
            panels.setdefault(group, {})[result["method"]] = curve
    plot_curves(panels, args.out, "RMS (% of the depth range)",
                "Sparsification: 13-frame rendered stacks (benchmarks/accuracy.py)")
    print(f"sparsification: wrote {args.out}")


if __name__ == "__main__":
    main()
