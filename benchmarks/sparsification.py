"""Sparsification curves: how well a method's confidence ranks its own errors.

Keep the pixels a method is most confident about, a growing fraction ``f`` of all pixels with
a ground truth, and measure the RMS over them. A confidence that ranks errors well gives a
curve that starts low and rises only as uncertain pixels come in; one that ranks them badly
is flat. A curve ends at the method's valid fraction: beyond it the method gives no depth. The
*oracle* curve keeps pixels in order of their true error, the best any confidence could do
with the same estimates.

Any method's ``depth`` and ``confidence`` arrays serve: :func:`sparsification` takes arrays,
:func:`pooled` the pixels of several scenes as one set (a group's curve, which reaches the
group's valid fraction), :func:`arrays_of_store` reads a store after ``dfd depth``, and
:func:`plot_curves` draws several curves.

    python -m benchmarks.sparsification --out benchmarks/sparsification.png \\
        benchmarks/results/accuracy_geometric.json benchmarks/results/accuracy_dff.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

# fine steps at the low end, where methods that refuse most of a low-contrast scene end
FRACTIONS = np.round(np.concatenate([[0.0025, 0.005, 0.01, 0.02, 0.03, 0.04],
                                     np.linspace(0.05, 1.0, 20)]), 4)


def sparsification(depth: NDArray, confidence: NDArray, truth: NDArray,
                   fractions: NDArray = FRACTIONS) -> dict[str, Any]:
    """RMS of the most confident ``f`` of the truth pixels, for each ``f`` in ``fractions``.

    Pixels without a depth (NaN) are never kept, so the curve stops at the valid fraction
    (``None`` beyond it). Ties in confidence keep the pixel order (a stable sort), so a method
    whose confidence is constant gets its plain RMS at every fraction.
    Returns ``fractions``, ``rms``, ``oracle`` (ordered by the true error) and
    ``valid_fraction``.
    """
    depth, truth = np.asarray(depth, np.float64), np.asarray(truth, np.float64)
    conf = np.asarray(confidence, np.float64)
    has_truth = np.isfinite(truth)
    n_truth = int(has_truth.sum())
    keep = has_truth & np.isfinite(depth)
    err2 = ((depth - truth)[keep]) ** 2
    order = np.argsort(-np.nan_to_num(conf[keep], nan=-np.inf), kind="stable")
    by_conf = np.cumsum(err2[order])
    by_error = np.cumsum(np.sort(err2))
    rms, oracle = [], []
    for f in fractions:
        k = int(round(float(f) * n_truth))
        if k < 1 or k > err2.size:
            rms.append(None)
            oracle.append(None)
            continue
        rms.append(float(np.sqrt(by_conf[k - 1] / k)))
        oracle.append(float(np.sqrt(by_error[k - 1] / k)))
    return {"fractions": [float(f) for f in fractions], "rms": rms, "oracle": oracle,
            "valid_fraction": err2.size / max(n_truth, 1)}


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
    """One panel per scene group, one line per method (solid) with its oracle (dotted).

    ``panels`` maps a panel title to ``{method label: curve}``; a curve holds ``fractions``,
    ``rms`` and ``oracle`` as from :func:`sparsification` (``None`` where it does not reach).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.6), squeeze=False, sharey=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (name, curves) in zip(axes[0], panels.items(), strict=True):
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
        ax.set_xlabel("fraction of pixels kept (most confident first)")
        ax.set_xlim(0, min(1.0, 1.1 * reach))
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(ylabel)
    axes[0][-1].legend(fontsize=8, loc="upper left")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.text(0.99, 0.01, "dotted: the oracle (pixels in order of their true error)",
             ha="right", fontsize=7, color="0.4")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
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
