"""How sharp an estimated depth map keeps the steps of a ground truth (staircase scenes).

For every vertical step of the truth (a column where it jumps by more than ``jump``) and every
row, the estimate along ``±reach`` pixels is normalised by the two plateaus of the truth,
``q = (D − D_left)/(D_right − D_left)``:

- **10-90 % width**: the number of pixels in the window with ``0.1 < q < 0.9``, the pixels caught
  between the two levels. A sharp step has none; a step smeared over ``n`` pixels has about
  ``0.8·n``. Robust to noise that crosses a threshold more than once.
- **offset**: ``(pixels right of the true step) − Σ q``, where the estimate puts the step
  relative to the truth (px, positive: to the right).
- **band RMS**: the RMS error within ``±band`` pixels of the steps, and **off-band RMS** outside.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray


def step_columns(truth: NDArray, jump: float | None = None) -> list[int]:
    """Columns ``x`` with a step between ``x`` and ``x + 1`` in most rows."""
    truth = np.asarray(truth, np.float64)
    diff = np.abs(np.diff(truth, axis=1))
    if jump is None:
        span = float(np.nanmax(truth) - np.nanmin(truth))
        jump = 0.05 * span
    return [int(x) for x in np.nonzero(np.mean(diff > jump, axis=0) > 0.5)[0]]


def step_sharpness(estimate: NDArray, truth: NDArray, reach: int = 30,
                   band: int = 5) -> dict[str, Any]:
    """Per-step and overall 10-90 % widths (median over rows), offsets and band RMS."""
    est, gt = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    h, w = gt.shape
    steps = step_columns(gt)
    per_step = []
    near = np.zeros(gt.shape, bool)
    all_widths = []
    for x0 in steps:
        a, b = max(0, x0 - reach + 1), min(w, x0 + reach + 1)
        near[:, max(0, x0 - band + 1): min(w, x0 + band + 1)] = True
        left = np.median(gt[:, a: x0 + 1], axis=1, keepdims=True)
        right = np.median(gt[:, x0 + 1: b], axis=1, keepdims=True)
        q = (est[:, a:b] - left) / (right - left)
        finite = np.all(np.isfinite(q), axis=1)
        q = q[finite]
        widths = np.sum((q > 0.1) & (q < 0.9), axis=1)
        offsets = (b - x0 - 1) - np.sum(np.clip(q, 0, 1), axis=1)
        all_widths.append(widths)
        per_step.append({"column": x0, "rows": int(finite.sum()),
                         "width_median": float(np.median(widths)) if widths.size else None,
                         "width_mean": float(np.mean(widths)) if widths.size else None,
                         "offset_median": float(np.median(offsets)) if offsets.size else None})
    ok = np.isfinite(est) & np.isfinite(gt)
    err = est - gt

    def rms(mask: NDArray) -> float | None:
        m = ok & mask
        return float(np.sqrt(np.mean(err[m] ** 2))) if m.any() else None

    widths = np.concatenate(all_widths) if all_widths else np.zeros(0)
    return {"steps": per_step,
            "width_median": float(np.median(widths)) if widths.size else None,
            "width_mean": float(np.mean(widths)) if widths.size else None,
            "band_rms": rms(near), "off_band_rms": rms(~near), "band": band}
