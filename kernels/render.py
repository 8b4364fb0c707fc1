"""Forward model for synthetic stacks: spatially varying Gaussian defocus, sensor noise, motion.

Rendering is deliberately independent of the estimator: it uses OpenCV's Gaussian blur on a
fine ladder of spreads (steps of 2 % in σ, 0.02 px below 1 px, truncated at 4σ), not the
estimator's coarse blur bank, so a synthetic test cannot pass by sharing the estimator's
approximations.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from kernels.lazy_import import LazyModule

cv2 = LazyModule("cv2")  # imported on first use: most commands never call it


def _spread_ladder(max_sigma: float) -> NDArray[np.float64]:
    fine = np.arange(0.0, min(1.0, max_sigma) + 1e-9, 0.02)
    if max_sigma <= 1.0:
        return np.append(fine, fine[-1] + 0.02)
    n = math.ceil(math.log(max_sigma) / math.log(1.02)) + 1
    return np.concatenate([fine, 1.02 ** np.arange(1, n + 1)])


def gaussian_blur(image: NDArray[np.float32], sigma: float) -> NDArray[np.float32]:
    """Gaussian blur with half-sample symmetric edges, truncated at 4σ."""
    if sigma <= 0:
        return image.copy()
    k = 2 * math.ceil(4 * sigma) + 1
    return cv2.GaussianBlur(image, (k, k), sigma, borderType=cv2.BORDER_REFLECT)


def defocus(sharp: NDArray, sigma_map: NDArray) -> NDArray[np.float32]:
    """Blur each pixel of ``sharp`` with a Gaussian of its own spread ``|sigma_map|`` (px).

    A *gather* model: output pixel ``y`` is ``(G(σ(y)) * f)(y)``, computed by blending the two
    ladder levels around ``σ(y)`` linearly in variance. Away from depth edges this is exact for
    Gaussian PSFs. At a depth edge real optics *scatter*: every scene point spreads with its own
    PSF and a near surface partly hides the far one, so a blurred foreground bleeds over a sharp
    background. The gather model keeps the background sharp up to the edge and smears texture
    across it with the local σ instead; it has no occlusion. Estimates within about 2σ of a
    depth edge should be judged with that in mind.

    ``sharp`` is ``(H, W)`` or ``(H, W, C)``.
    """
    sharp = np.asarray(sharp, dtype=np.float32)
    s = np.abs(np.asarray(sigma_map, dtype=np.float64))
    ladder = _spread_ladder(float(s.max()) if s.size else 0.0)
    var = ladder**2
    idx = np.clip(np.searchsorted(var, s**2, side="right") - 1, 0, len(var) - 2)
    a = ((s**2 - var[idx]) / (var[idx + 1] - var[idx])).astype(np.float32)
    if sharp.ndim == 3:
        a = a[..., None]
    out = np.zeros_like(sharp)
    blurred: dict[int, NDArray[np.float32]] = {}
    for level in np.unique(idx):
        for k in (level, level + 1):
            if k not in blurred:
                blurred[k] = gaussian_blur(sharp, ladder[k])
        m = idx == level
        out[m] = (1 - a[m]) * blurred[level][m] + a[m] * blurred[level + 1][m]
        blurred.pop(level)
    return out


def sensor_noise(
    image: NDArray[np.float32], rng: np.random.Generator, full_well: float, read_noise: float
) -> NDArray[np.float32]:
    """Shot noise (Poisson on ``full_well`` electrons at full scale) plus Gaussian read noise.

    ``image`` is in [0, 1]; ``read_noise`` is a standard deviation in full-scale units. Either
    term is skipped when zero.
    """
    out = image.astype(np.float64)
    if full_well > 0:
        out = rng.poisson(np.clip(out, 0, None) * full_well) / full_well
    if read_noise > 0:
        out = out + rng.normal(0.0, read_noise, out.shape)
    return out.astype(np.float32)


def similarity_warp(
    image: NDArray[np.float32], shift: tuple[float, float], scale: float
) -> NDArray[np.float32]:
    """Magnify by ``scale`` about the image centre, then shift by ``(dy, dx)`` px.

    A point at ``p`` in the reference frame lands at ``scale·(p − c) + c + shift``.
    """
    h, w = image.shape[:2]
    cy, cx = (h - 1) / 2, (w - 1) / 2
    m = np.array([[scale, 0, cx - scale * cx + shift[1]],
                  [0, scale, cy - scale * cy + shift[0]]], dtype=np.float64)
    return cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_CUBIC,
                          borderMode=cv2.BORDER_REFLECT)
