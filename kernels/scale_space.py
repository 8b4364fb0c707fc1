"""The blur bank: each frame blurred at a ladder of Gaussian variances, shared by all pairs.

Re-blurring one frame by ``G(Δσ)`` to predict the other (Eq. 21-23) is the costly step of the
geometric-constraint search. Every candidate ``Δσ`` of every pair reads the same scale space of a
frame, so each frame is blurred once per level of a fixed ladder and the candidates in between
are interpolated:

- Level 0 is the frame itself (variance 0). Level ``k ≥ 1`` is a sampled, truncated, normalised
  Gaussian of nominal spread ``σ_k``, the ``σ_k`` growing geometrically so that the relative
  interpolation error is the same at every scale.
- Each level is labelled by the *measured* per-axis variance of its discrete kernel, not the
  nominal ``σ_k²``: truncation and sampling shrink small kernels, and the label keeps
  ``Δσ² = t`` honest.
- Between levels ``k`` and ``k + 1`` the prediction for a variance ``t`` is the linear blend
  ``(1 − a)·L_k + a·L_{k+1}`` with ``a = (t − t_k)/(t_{k+1} − t_k)``. The blend is a mixture of two
  near-Gaussian PSFs whose variance is exactly ``t`` (variances mix linearly), so the
  composition rule of Eq. 21 holds to second order at every candidate, and the small-blur limit
  ``L(t) ≈ I + (t/2)∇²I`` is exact to first order.

Boundaries are half-sample symmetric (``scipy.ndimage`` ``mode="reflect"``, OpenCV
``BORDER_REFLECT``). Every fast backend must use the same kernels and edge rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy
from numpy.typing import NDArray


def gaussian_kernel(sigma: float, truncate: float) -> NDArray[np.float64]:
    """Sampled Gaussian of spread ``sigma`` on ``[-r, r]``, ``r = ceil(truncate·σ)``, sum 1.

    ``sigma = 0`` gives the identity kernel ``[1]``.
    """
    if sigma == 0:
        return np.ones(1)
    radius = max(1, math.ceil(truncate * sigma))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def kernel_variance(kernel: NDArray[np.float64]) -> float:
    """Per-axis variance of a centred, normalised 1-D kernel."""
    r = (len(kernel) - 1) // 2
    x = np.arange(-r, r + 1, dtype=np.float64)
    return float(np.sum(kernel * x * x))


# The defaults, chosen by measuring accuracy against ground truth and `dfd depth` time over a
# grid of ratios and truncations (`make bench-bank`, benchmarks/BANK.md): a variance ratio of
# 1.5 and kernels cut at 3σ need about half the taps of 1.25 and 3.5σ, with the same mean RMS
# over the rendered scenes.
RATIO = 1.5
SIGMA_MIN = 0.5
TRUNCATE = 3.0

# Far beyond any useful bank (the defaults give 16 levels up to a spread of 7.5 px); past these
# the kernels alone would take more memory than any stack.
MAX_LEVELS = 1000
MAX_SIGMA_MIN = 100.0
MAX_TRUNCATE = 10.0
MAX_RATIO = 16.0


@dataclass(frozen=True)
class BlurBank:
    """A ladder of blur levels: nominal spreads ``sigmas`` (``sigmas[0] == 0``) and a truncation.

    Build one with :meth:`covering`; the fast backends read ``kernels`` and ``variances``.
    """

    sigmas: tuple[float, ...]
    truncate: float = TRUNCATE

    def __post_init__(self) -> None:
        if not self.sigmas or self.sigmas[0] != 0:
            raise ValueError("sigmas[0] must be 0 (the unblurred frame)")
        if any(b <= a for a, b in zip(self.sigmas, self.sigmas[1:], strict=False)):
            raise ValueError("sigmas must increase")

    @classmethod
    def covering(
        cls,
        max_delta_sigma: float,
        ratio: float = RATIO,
        sigma_min: float = SIGMA_MIN,
        truncate: float = TRUNCATE,
    ) -> BlurBank:
        """The smallest geometric ladder whose top variance reaches ``max_delta_sigma²``.

        ``ratio`` is the variance ratio of neighbouring levels (the spread ratio is its root).
        """
        if not (1 < ratio <= MAX_RATIO):
            raise ValueError(f"bank ratio must be in (1, {MAX_RATIO}], got {ratio}")
        if not (0 < sigma_min <= MAX_SIGMA_MIN):
            raise ValueError(f"sigma_min must be in (0, {MAX_SIGMA_MIN}] px, got {sigma_min}")
        if not (0 < truncate <= MAX_TRUNCATE):
            raise ValueError(f"truncate must be in (0, {MAX_TRUNCATE}] sigmas, got {truncate}")
        sigmas = [0.0, sigma_min]
        target = max(float(max_delta_sigma), sigma_min) ** 2
        while kernel_variance(gaussian_kernel(sigmas[-1], truncate)) < target:
            if len(sigmas) > MAX_LEVELS:
                raise ValueError(f"bank ratio {ratio} needs more than {MAX_LEVELS} levels to "
                                 f"reach a spread of {max_delta_sigma} px; raise it")
            sigmas.append(sigmas[-1] * math.sqrt(ratio))
        return cls(tuple(sigmas), truncate)

    @property
    def n_levels(self) -> int:
        return len(self.sigmas)

    @cached_property
    def kernels(self) -> tuple[NDArray[np.float64], ...]:
        return tuple(gaussian_kernel(s, self.truncate) for s in self.sigmas)

    @cached_property
    def radii(self) -> tuple[int, ...]:
        return tuple((len(k) - 1) // 2 for k in self.kernels)

    @cached_property
    def variances(self) -> NDArray[np.float64]:
        """``t_k``: the measured per-axis variance of each level's kernel; ``t_0 = 0``."""
        return np.array([kernel_variance(k) for k in self.kernels])

    @property
    def max_delta_sigma(self) -> float:
        return float(math.sqrt(self.variances[-1]))

    @property
    def halo(self) -> int:
        """How far outside a pixel the bank reads: the widest kernel's radius."""
        return max(self.radii)

    def levels_for(self, max_delta_sigma: float) -> int:
        """How many levels (from 0) a search up to ``|Δσ| = max_delta_sigma`` touches."""
        t = max_delta_sigma**2
        k = int(np.searchsorted(self.variances, t, side="left"))
        return min(max(k + 1, 2), self.n_levels)

    def interpolation(
        self, t: NDArray, n_levels: int | None = None
    ) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
        """Level ``k`` and blend weight ``a`` with ``t = (1 − a)·t_k + a·t_{k+1}``.

        Only the first ``n_levels`` levels are used. ``t`` beyond the top one is clamped to it
        (``a = 1``): banks are built to cover every admissible ``Δσ``, so this only happens at
        rounding level.
        """
        var = self.variances[: self.n_levels if n_levels is None else n_levels]
        k = np.clip(np.searchsorted(var, t, side="right") - 1, 0, len(var) - 2)
        a = np.clip((t - var[k]) / (var[k + 1] - var[k]), 0.0, 1.0)
        return k, a


def blur(image: NDArray[np.float32], kernel: NDArray[np.float64]) -> NDArray[np.float32]:
    """Separable correlation with half-sample symmetric edges (reference implementation)."""
    if len(kernel) == 1:
        return image.astype(np.float32, copy=True)
    k = kernel.astype(np.float32)
    out = scipy.ndimage.correlate1d(image.astype(np.float32), k, axis=-1, mode="reflect")
    return scipy.ndimage.correlate1d(out, k, axis=-2, mode="reflect")


def blur_opencv(image: NDArray[np.float32], kernel: NDArray[np.float64]) -> NDArray[np.float32]:
    """:func:`blur` by ``cv2.sepFilter2D`` (SIMD, multi-threaded), equal to float rounding.

    Falls back to :func:`blur` where the kernel is wider than the image, which OpenCV's
    reflection does not cover.
    """
    import cv2

    radius = len(kernel) // 2
    if len(kernel) == 1 or radius >= min(image.shape):
        return blur(image, kernel)
    k = kernel.astype(np.float32)
    return cv2.sepFilter2D(np.ascontiguousarray(image, np.float32), cv2.CV_32F, k, k,
                           borderType=cv2.BORDER_REFLECT)


def blur_levels(
    image: NDArray[np.float32], bank: BlurBank, n_levels: int | None = None,
    method: str = "reference",
) -> NDArray[np.float32]:
    """``(levels, H, W)``: the frame at each of the bank's first ``n_levels`` levels.

    ``method``: ``"reference"`` (:func:`blur`) or ``"opencv"`` (:func:`blur_opencv`).
    """
    n = bank.n_levels if n_levels is None else n_levels
    fn = {"reference": blur, "opencv": blur_opencv}[method]
    return np.stack([fn(image, bank.kernels[k]) for k in range(n)])
