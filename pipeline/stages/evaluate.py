"""``dfd eval``: depth against ground truth (RMS of Eq. 39, MAE, valid fraction), and Fig. 7."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError


def load_ground_truth(path: str | Path, shape: tuple[int, int],
                      crop: tuple[int, int] | None = None,
                      what: str = "depth") -> NDArray[np.float64]:
    """A ``.npy`` ground truth of ``shape``; one of the full frame is cut to ``shape`` at
    ``crop`` (``[y0, x0]``, recorded by ``dfd register`` in the provenance of later arrays)."""
    path = Path(path)
    try:
        gt = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(str(path), "ground truth not found") from None
    except IsADirectoryError:
        raise InputError(str(path), "is a directory, not a .npy array") from None
    except Exception as e:
        raise InputError(str(path), f"not a .npy array ({e})") from None
    if not isinstance(gt, np.ndarray):  # an .npz archive
        gt.close()
        raise InputError(str(path), "is an .npz archive; give one depth map as a .npy array")
    if gt.dtype.kind not in "biuf":
        raise InputError(str(path), f"holds {gt.dtype} values; ground-truth depth must be "
                                    "numbers")
    if gt.ndim not in (2, 3) or (gt.ndim == 3 and gt.shape[2] != 1):
        raise InputError(str(path), f"shape {gt.shape}: ground-truth depth is one 2-D map")
    gt = gt.reshape(gt.shape[:2])
    if gt.shape[:2] != tuple(shape) and crop is not None:
        y0, x0 = (int(v) for v in crop)
        if gt.shape[0] >= y0 + shape[0] and gt.shape[1] >= x0 + shape[1]:
            gt = gt[y0 : y0 + shape[0], x0 : x0 + shape[1]]
    if gt.shape[:2] != tuple(shape):
        raise InputError(str(path), f"shape {gt.shape} does not match {what} {tuple(shape)}")
    return gt.astype(np.float64)


def depth_metrics(estimate: NDArray, truth: NDArray) -> dict[str, Any]:
    """RMS (Eq. 39) and MAE over Ω, the pixels with both an estimate and a truth.

    ``valid_fraction`` is the share of truth pixels that got an estimate. ``rms_of_range`` is
    the RMS as a fraction of the true depth range.
    """
    est, gt = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    has_truth = np.isfinite(gt)
    omega = has_truth & np.isfinite(est)
    err = est[omega] - gt[omega]
    span = float(np.nanmax(gt) - np.nanmin(gt)) if has_truth.any() else float("nan")
    n = int(omega.sum())
    rms = float(np.sqrt(np.mean(err**2))) if n else float("nan")
    return {
        "rms": rms,
        "mae": float(np.mean(np.abs(err))) if n else float("nan"),
        "bias": float(np.mean(err)) if n else float("nan"),
        "valid_fraction": n / max(int(has_truth.sum()), 1),
        "n_valid": n,
        "truth_range": span,
        "rms_of_range": rms / span if span > 0 else float("nan"),
    }


def json_metrics(metrics: dict[str, Any]) -> str:
    """Metrics as JSON; a value with no estimate to measure (NaN, ±Inf) is ``null``."""
    return json.dumps({k: None if isinstance(v, float) and not math.isfinite(v) else v
                       for k, v in metrics.items()})


def column_profile(
    estimate: NDArray, truth: NDArray, columns: int = 22
) -> tuple[NDArray, NDArray]:
    """Mean true and mean estimated depth in ``columns`` vertical strips (Fig. 7)."""
    edges = np.linspace(0, truth.shape[1], columns + 1).round().astype(int)
    t, e = [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        gt, est = truth[:, a:b], estimate[:, a:b]
        ok = np.isfinite(gt) & np.isfinite(est)
        t.append(gt[ok].mean() if ok.any() else np.nan)
        e.append(est[ok].mean() if ok.any() else np.nan)
    return np.array(t), np.array(e)


def plot_column_profile(estimate: NDArray, truth: NDArray, unit: str, out: Path,
                        title: str = "") -> None:
    """The paper's Fig. 7: 22 columns, mean true vs mean estimated depth per column."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, e = column_profile(estimate, truth)
    cols = np.arange(1, len(t) + 1)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.plot(cols, t, "o-", label="true depth", color="0.2")
    ax.plot(cols, e, "s--", label="estimated depth", color="tab:red")
    ax.set_xlabel("column (image split into 22 vertical strips)")
    ax.set_ylabel(f"mean depth ({unit})")
    ax.set_xticks(cols[::3])
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title or "Mean true vs estimated depth per column (cf. Ban et al. Fig. 7)")
    fig.tight_layout()
    tmp = out.with_name(out.name + ".partial.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)
