"""The plain way to search Δσ with OpenCV: the benchmark's baseline (not a backend).

What a user would write from §2.2 without a blur bank, windowed moments or a multi-scale
search: for each of ``levels`` evenly spaced candidates over ``[α, β]``, blur the sharper frame
with ``cv2.GaussianBlur`` at ``|Δσ|`` (Eq. 22-23), subtract the other frame, square, sum over the
``(2R+1)²`` window with ``cv2.boxFilter`` (Eq. 25), and keep the per-pixel argmin. Edges are
``BORDER_REFLECT`` (half-sample symmetric, like the estimator); the Gaussian is truncated at
``truncate·σ`` like the blur bank. Its accuracy grows with ``levels`` (the grid step bounds it);
``dfd bench`` picks the count that matches the geometric search on the rendered gradient scene.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

# Chosen by `dfd bench` (calibration on the 13-frame 640×480 gradient stack, RESULTS.md):
# the fewest evenly spaced candidates whose Δσ RMS error is no worse than the geometric search.
DEFAULT_LEVELS = 101


def search_pair(
    frame_i: NDArray[np.float32],
    frame_j: NDArray[np.float32],
    alpha: float,
    beta: float,
    levels: int,
    window_radius: int,
    truncate: float = 3.5,
) -> NDArray[np.float32]:
    """``Δσ`` of one pair: argmin over ``levels`` candidates in ``[α, β]`` (ties: first)."""
    frame_i = np.ascontiguousarray(frame_i, dtype=np.float32)
    frame_j = np.ascontiguousarray(frame_j, dtype=np.float32)
    best = np.full(frame_i.shape, np.inf, np.float32)
    delta = np.zeros(frame_i.shape, np.float32)
    better = np.empty(frame_i.shape, bool)
    window = (2 * window_radius + 1, 2 * window_radius + 1)
    for candidate in np.linspace(alpha, beta, levels):
        # Δσ ≥ 0: frame i is the blurrier, predicted from frame j (Eq. 22); else Eq. 23
        source, target = (frame_j, frame_i) if candidate >= 0 else (frame_i, frame_j)
        sigma = abs(float(candidate))
        if sigma > 0:
            size = 2 * max(1, math.ceil(truncate * sigma)) + 1
            predicted = cv2.GaussianBlur(source, (size, size), sigma,
                                         borderType=cv2.BORDER_REFLECT)
        else:
            predicted = source
        residual = cv2.subtract(predicted, target)
        residual = cv2.multiply(residual, residual)
        phi = cv2.boxFilter(residual, -1, window, normalize=False,
                            borderType=cv2.BORDER_REFLECT)
        np.less(phi, best, out=better)
        np.copyto(best, phi, where=better)
        np.copyto(delta, np.float32(candidate), where=better)
    return delta


def search_stack(
    frames: NDArray,
    pairs: Sequence[tuple[int, int]],
    intervals: Sequence[tuple[float, float]],
    levels: int = DEFAULT_LEVELS,
    window_radius: int = 3,
    truncate: float = 3.5,
) -> NDArray[np.float32]:
    """``(P, H, W)`` Δσ for every pair ``(i, j)`` of a stack ``(N, H, W)``."""
    frames = np.asarray(frames, dtype=np.float32)
    out = np.empty((len(pairs),) + frames.shape[1:], np.float32)
    for p, ((i, j), (alpha, beta)) in enumerate(zip(pairs, intervals, strict=True)):
        out[p] = search_pair(frames[i], frames[j], alpha, beta, levels, window_radius, truncate)
    return out
