"""A blur map against its ground truth: the numbers the issue and published work report.

- RMS and MAE of σ in px, and as a share of the true σ range (``max − min`` of the truth),
  over the whole map and, separately, at the edge pixels where the sparse map has a value;
- the normalised MSE and MAE of defocus-map work on the RTF data set (D'Andrès et al. 2016;
  Karaali & Jung 2018): both maps clipped to ``[0, σ_max]`` and divided by ``σ_max``, with
  ``σ_max`` the truth's largest σ unless given.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray


def _errors(err: NDArray[np.float64]) -> tuple[float, float, float]:
    if err.size == 0:
        return float("nan"), float("nan"), float("nan")
    return (float(np.sqrt(np.mean(err**2))), float(np.mean(np.abs(err))), float(np.mean(err)))


def blur_errors(estimate: NDArray, truth: NDArray, edges_estimate: NDArray | None = None,
                sigma_max: float | None = None) -> dict[str, Any]:
    """One flat dict of errors of a dense ``estimate`` (and a sparse ``edges_estimate``,
    NaN off edges) against ``truth``, all σ in px; pixels without a truth are ignored."""
    est = np.asarray(estimate, np.float64)
    gt = np.asarray(truth, np.float64)
    if est.shape != gt.shape:
        raise ValueError(f"estimate {est.shape} and truth {gt.shape} differ in shape")
    has_truth = np.isfinite(gt)
    omega = has_truth & np.isfinite(est)
    span = float(np.ptp(gt[has_truth])) if has_truth.any() else float("nan")
    rms, mae, bias = _errors(est[omega] - gt[omega])
    top = float(np.max(gt[has_truth])) if sigma_max is None and has_truth.any() else sigma_max
    out: dict[str, Any] = {
        "rms": rms, "mae": mae, "bias": bias,
        "valid_fraction": int(omega.sum()) / max(int(has_truth.sum()), 1),
        "n_valid": int(omega.sum()), "truth_range": span,
        "rms_of_range": rms / span if span > 0 else float("nan"),
        "mae_of_range": mae / span if span > 0 else float("nan"),
        "sigma_max": top,
    }
    if top is not None and top > 0:
        e = np.clip(est[omega], 0, top) / top - np.clip(gt[omega], 0, top) / top
        out["normalized_mse"] = float(np.mean(e**2)) if e.size else float("nan")
        out["normalized_mae"] = float(np.mean(np.abs(e))) if e.size else float("nan")
    if edges_estimate is not None:
        sparse = np.asarray(edges_estimate, np.float64)
        at = has_truth & np.isfinite(sparse)
        e_rms, e_mae, e_bias = _errors(sparse[at] - gt[at])
        d_rms, d_mae, _ = _errors(est[at & omega] - gt[at & omega])
        out.update({
            "edges_n": int(at.sum()), "edges_rms": e_rms, "edges_mae": e_mae,
            "edges_bias": e_bias,
            "edges_rms_of_range": e_rms / span if span > 0 else float("nan"),
            "edges_mae_of_range": e_mae / span if span > 0 else float("nan"),
            "dense_at_edges_rms": d_rms, "dense_at_edges_mae": d_mae,
        })
    return out
