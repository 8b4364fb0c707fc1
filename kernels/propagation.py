"""Edge-aware propagation of confident depth into pixels without one (issue 18, item 4).

A post-step for any depth method. Where a method gives no depth (untextured pixels, or ones
it refused), it fills the depth from confident pixels nearby whose image looks alike, with
the image as guide, as seed 001 propagates blur from edges (§3.2), and it gives each filled
pixel a confidence of its own:

- ``guided`` (default): the weighted guided filter of He et al. (2010; seed 001 Eq. 12-13,
  :func:`kernels.defocus_map.reference.guided_filter`), fitted to the known depths with their
  confidences as weights. In each ``(2r+1)²`` window the depth is a linear function of the
  guide, ``a·I + b``; where the guide is flat, ``a`` is 0 and the window's weighted mean
  depth is taken, and where it has an edge the depth follows it. It reaches pixels within
  ``2r`` of a known one.
- ``matting``: Zhuo & Sim's matting-Laplacian solve
  (:func:`kernels.defocus_map.propagation.propagate_by_matting`), which reaches every pixel;
  a direct sparse solve, for images of up to ``matting_pixels``.

The filled pixel's confidence is the mean confidence ``c̄`` of the known pixels in its window,
times a factor that falls with the distance ``d`` to the nearest known pixel, and one that falls
with the spread ``s`` of the known depths in the window (how much the interpolation could be
off, e.g. across a depth step):

    c = c̄ · exp(−d / decay) / (1 + (s / (spread_scale · span))²)

where ``span`` is the 5-95 % range of the known depths. A filled pixel is kept where
``c ≥ min_confidence``; known pixels keep their depth and confidence unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy
from numpy.typing import NDArray

from kernels.defocus_map.propagation import propagate_by_matting
from kernels.defocus_map.reference import box_sum, guided_filter

PROPAGATIONS = ("guided", "matting")


@dataclass(frozen=True)
class PropagationParams:
    """Parameters of :func:`propagate_depth` (see the module docstring)."""

    method: str = "guided"
    radius: int = 16
    epsilon: float = 1e-3
    matting_lambda: float = 1.0
    matting_pixels: int = 1 << 20
    decay: float = 4.0
    spread_scale: float = 0.02
    min_confidence: float = 0.1

    def __post_init__(self) -> None:
        if self.method not in PROPAGATIONS:
            raise ValueError(f"method must be one of {', '.join(PROPAGATIONS)}, got "
                             f"{self.method!r}")
        if self.radius < 1:
            raise ValueError(f"radius must be >= 1 px, got {self.radius}")
        for name in ("epsilon", "matting_lambda", "decay", "spread_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.matting_pixels < 1:
            raise ValueError(f"matting_pixels must be >= 1, got {self.matting_pixels}")
        if not (0 <= self.min_confidence < 1):
            raise ValueError(f"min_confidence must be in [0, 1), got {self.min_confidence}")


@dataclass(frozen=True)
class Propagated:
    """The depth with the filled pixels, their confidence (the known pixels' own where they
    had one) and which pixels were filled."""

    depth: NDArray[np.float32]
    confidence: NDArray[np.float32]
    filled: NDArray[np.bool_]


def fill_confidence(depth: NDArray, confidence: NDArray, known: NDArray[np.bool_],
                    params: PropagationParams) -> NDArray[np.float64]:
    """``c̄ · exp(−d / decay) / (1 + (s / (spread_scale · span))²)`` at every pixel."""
    w = np.where(known, np.asarray(confidence, np.float64), 0.0)
    d = np.where(known, np.asarray(depth, np.float64), 0.0)
    r = params.radius
    count = box_sum(known.astype(np.float64), r)
    total = box_sum(w, r)
    has = total > 0
    inv = 1.0 / np.where(has, total, 1.0)
    mean = box_sum(w * d, r) * inv
    spread = np.sqrt(np.maximum(box_sum(w * d * d, r) * inv - mean * mean, 0.0))
    mean_conf = np.where(has, total / np.maximum(count, 1.0), 0.0)
    lo, hi = np.percentile(np.asarray(depth, np.float64)[known], [5, 95])
    scale = params.spread_scale * max(hi - lo, 1e-12)
    distance = scipy.ndimage.distance_transform_edt(~known)
    return mean_conf * np.exp(-distance / params.decay) / (1.0 + (spread / scale) ** 2)


def propagate_depth(depth: NDArray, confidence: NDArray, guide: NDArray,
                    params: PropagationParams) -> Propagated:
    """Fill the pixels of ``depth`` that are NaN (or have no confidence) from the known ones.

    ``guide`` is a grey image in ``[0, 1]`` of the same shape (the all-in-focus image).
    """
    depth = np.asarray(depth, np.float64)
    confidence = np.asarray(confidence, np.float64)
    guide = np.asarray(guide, np.float64)
    if depth.shape != confidence.shape or depth.shape != guide.shape[:2] or guide.ndim != 2:
        raise ValueError(f"depth {depth.shape}, confidence {confidence.shape} and a grey "
                         f"guide {guide.shape} must have one shape")
    known = np.isfinite(depth) & (confidence > 0)
    if not known.any():
        return Propagated(depth.astype(np.float32), np.zeros(depth.shape, np.float32),
                          np.zeros(depth.shape, bool))
    if params.method == "guided":
        filled = guided_filter(guide, np.where(known, depth, 0.0),
                               np.where(known, confidence, 0.0), params.radius, params.epsilon)
    else:
        if depth.size > params.matting_pixels:
            raise ValueError(f"matting propagation solves the whole image directly: at most "
                             f"{params.matting_pixels} pixels, got {depth.size}")
        filled = propagate_by_matting(guide, np.where(known, depth, np.nan),
                                      params.matting_lambda)
    conf = fill_confidence(depth, confidence, known, params)
    fill = ~known & np.isfinite(filled) & (conf >= params.min_confidence)
    out = np.where(known, depth, np.where(fill, filled, np.nan))
    out_conf = np.where(known, confidence, np.where(fill, conf, 0.0))
    return Propagated(out.astype(np.float32), out_conf.astype(np.float32), fill)
