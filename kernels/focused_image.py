"""An all-in-focus estimate of the focused image ``f`` (Eq. 2-3) from the MAP blur field.

Given a depth per pixel, the optics give each frame's blur there, ``σ_k = |σ(D, v_k)|``
(Eq. 15). The focused image is taken from the frames that are sharpest at that pixel:

- a blend with weights ``exp(−σ_k²/(2 s²))`` (``s`` the ``spread``, px), so that between two
  frames' focus settings the two nearest contribute (and average their noise);
- optionally, each contribution sharpened by the first-order inverse of its own small residual
  blur, ``f ≈ I_k − (σ_k²/2) ∇²I_k`` (the heat equation run backwards for ``σ_k²/2``), where
  ``σ_k ≤ max_deblur`` px. It amplifies noise as ``σ_k²`` grows: on our rendered stacks (noise
  ≈ 0.5 % of full scale, frames ≤ 0.7 px from focus) it costs more than it gains, so it is off
  by default.

Where the depth is unknown (NaN), the frame with the most local Laplacian energy is used.
Boundaries are half-sample symmetric, as in :mod:`kernels.scale_space`, and the result reads
two pixels around each pixel, so tiles with a halo match the whole image.
"""

from __future__ import annotations

import numpy as np
import scipy
from numpy.typing import NDArray

from kernels.optics import Sweep

_LAPLACIAN = np.array([[0, 1, 0], [1, -4, 1], [0, 1, 0]], dtype=np.float32)


def laplacian(image: NDArray) -> NDArray[np.float32]:
    """The 5-point Laplacian, half-sample symmetric edges."""
    return scipy.ndimage.correlate(np.asarray(image, np.float32), _LAPLACIAN, mode="reflect")


def focused_image(
    frames: NDArray,
    depth: NDArray,
    sweep: Sweep,
    spread: float = 0.3,
    max_deblur: float = 0.0,
) -> NDArray[np.float32]:
    """The all-in-focus image ``(H, W)`` from frames ``(N, H, W)`` and a depth map (module doc)."""
    frames = np.asarray(frames, np.float32)
    known = np.isfinite(depth)
    d = np.where(known, depth, np.nanmedian(depth) if known.any() else 0.0)
    num = np.zeros(frames.shape[1:], np.float64)
    den = np.zeros(frames.shape[1:], np.float64)
    sharpest, best = np.zeros(frames.shape[1:], np.float32), np.full(frames.shape[1:], -1.0)
    for k, frame in enumerate(frames):
        lap = laplacian(frame)
        sigma = np.abs(sweep.sigma(d, k)) if known.any() else np.full(d.shape, np.inf)
        weight = np.exp(-0.5 * (sigma / spread) ** 2)
        restored = frame - np.where(sigma <= max_deblur, 0.5 * sigma**2, 0.0) * lap
        num += weight * restored
        den += weight
        energy = scipy.ndimage.uniform_filter(lap * lap, 5, mode="reflect")
        better = energy > best
        sharpest[better], best[better] = frame[better], energy[better]
    with np.errstate(invalid="ignore", divide="ignore"):
        blend = num / den
    use_blend = known & (den > 1e-12)
    return np.where(use_blend, blend, sharpest).astype(np.float32)
