"""Sensor noise level of a stack, for the confidence floors of the blur search and of depth
from focus: one standard deviation (:func:`stack_noise_sigma`), or one that grows with the
intensity, as shot noise does (:func:`stack_noise_model`)."""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


def _immerkaer_response(img: NDArray) -> NDArray:
    """The response to Immerkær's mask ``[[1, -2, 1], [-2, 4, -2], [1, -2, 1]]`` on the pixels
    whose 3 × 3 neighbourhood lies inside the image (the mask is ``[1, -2, 1]`` ⊗ ``[1, -2, 1]``,
    so it is two second differences)."""
    rows = img[:-2] - 2 * img[1:-1] + img[2:]
    return rows[:, :-2] - 2 * rows[:, 1:-1] + rows[:, 2:]


def _mean3(img: NDArray[np.float64]) -> NDArray[np.float64]:
    """The 3 × 3 mean on the pixels whose neighbourhood lies inside the image."""
    rows = img[:-2] + img[1:-1] + img[2:]
    return (rows[:, :-2] + rows[:, 1:-1] + rows[:, 2:]) / 9.0


def noise_sigma(image: NDArray) -> float:
    """Standard deviation of white noise in one frame (Immerkær 1996, "Fast noise variance
    estimation"): the mean absolute response to a mask that cancels locally planar and
    quadratic-free structure, scaled by ``√(π/2)/6``.

    Texture leaks into the estimate, so call it on the most blurred frame of a stack. Integer
    frames (8 or 16 bits) are filtered in exact integer arithmetic, others in float64; the
    estimate is linear in the intensities, ``noise_sigma(s·I) = s·noise_sigma(I)``.
    """
    image = np.asarray(image)
    exact = image.dtype.kind in "ui" and image.dtype.itemsize <= 2  # |response| < 2^20
    img = image.astype(np.int32 if exact else np.float64)
    if min(img.shape) < 3:
        return 0.0
    response = _immerkaer_response(img)
    return float(math.sqrt(math.pi / 2) / 6 * np.mean(np.abs(response)))


def stack_noise_sigma(frames: NDArray, max_side: int = 1024) -> float:
    """Noise of a stack ``(N, H, W)``: the smallest per-frame estimate on a central crop.

    The blurriest frame carries the least texture, so its estimate is closest to the noise.
    The crop bounds the cost on large scans and keeps the value the same for every tile.
    """
    _, h, w = frames.shape
    y0, x0 = max(0, (h - max_side) // 2), max(0, (w - max_side) // 2)
    crop = frames[:, y0 : y0 + max_side, x0 : x0 + max_side]
    # frames in parallel: NumPy releases the GIL in the filtering
    with ThreadPoolExecutor(min(len(crop), os.cpu_count() or 1) or 1) as pool:
        return min(pool.map(noise_sigma, crop))


@dataclass(frozen=True)
class NoiseModel:
    """Noise variance affine in the intensity, ``σ²(I) = read_variance + gain·I``: read noise
    plus shot noise (Poisson: the variance of ``n`` photo-electrons is ``n``, so in units of
    the full scale ``gain`` is one over the full-well count), and never below ``min_sigma``,
    the frame's overall noise (:func:`noise_sigma`): near zero, where the sensor clips, the
    fit can fall below the noise a focus measure sees."""

    read_variance: float
    gain: float
    min_sigma: float = 0.0

    def sigma(self, intensity: NDArray | float) -> NDArray[np.float64]:
        """The noise standard deviation at ``intensity`` (any shape)."""
        i = np.maximum(np.asarray(intensity, dtype=np.float64), 0.0)
        return np.maximum(np.sqrt(self.read_variance + self.gain * i), self.min_sigma)


def stack_noise_model(frames: NDArray, max_side: int = 1024, bins: int = 16) -> NoiseModel:
    """:class:`NoiseModel` of a stack ``(N, H, W)``, fitted on a central crop.

    The noise is measured on the difference of the two neighbouring frames that differ least
    (over √2: each carries its own noise), where the scene's texture cancels but for the
    small change of blur between them; a single frame (``N = 1``) is used as it is. The
    pixels are put in ``bins`` groups of equal count by their local mean intensity (3 × 3).
    In each group the noise is the median absolute response to Immerkær's mask over
    ``0.6745·6`` (a normal's median absolute value is 0.6745 σ, and the mask's weights square
    to 36); the median keeps what texture is left from counting. ``σ²`` against the group's
    mean intensity is then fitted by least squares, weighted by the inverse variance of each
    group's estimate, with both coefficients kept ≥ 0. ``min_sigma`` is the least textured
    frame's :func:`noise_sigma`.
    """
    _, h, w = frames.shape
    y0, x0 = max(0, (h - max_side) // 2), max(0, (w - max_side) // 2)
    crop = np.asarray(frames[:, y0 : y0 + max_side, x0 : x0 + max_side], dtype=np.float64)
    if min(crop.shape[1:]) < 3:
        return NoiseModel(0.0, 0.0, 0.0)
    overall = min(noise_sigma(f) for f in crop)
    if len(crop) > 1:
        k = int(np.argmin(np.mean(np.abs(np.diff(crop, axis=0)), axis=(1, 2))))
        residual = (crop[k + 1] - crop[k]) / math.sqrt(2.0)
        level_image = 0.5 * (crop[k] + crop[k + 1])
    else:
        residual = level_image = crop[0]
    response = np.abs(_immerkaer_response(residual))
    mean = _mean3(level_image)
    order = np.argsort(mean, axis=None)
    groups = np.array_split(order, min(bins, order.size))
    level = np.array([mean.flat[g].mean() for g in groups])
    var = np.array([(np.median(response.flat[g]) / (0.6745 * 6.0)) ** 2 for g in groups])
    # the variance of a group's estimate grows with its square; weigh each residual by 1/var
    weight = 1.0 / np.maximum(var, 1e-20)
    design = np.stack([np.ones_like(level), level], axis=-1) * np.sqrt(weight)[:, None]
    (a, b), *_ = np.linalg.lstsq(design, var * np.sqrt(weight), rcond=None)
    if b < 0:
        a, b = np.average(var, weights=weight), 0.0
    elif a < 0:
        a, b = 0.0, np.sum(weight * var * level) / np.sum(weight * level**2)
    return NoiseModel(float(a), float(b), overall)
