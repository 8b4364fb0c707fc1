"""The image side of seed 001's flowchart (Fig. 6): L0 smoothing, then graph segmentation.

- :func:`l0_smooth`: L0 gradient minimisation (Xu, Lu, Xu & Jia 2011), which the seed applies
  to the input before segmenting it: it flattens texture inside regions and keeps their
  boundaries.
- :func:`segment`: Felzenszwalb-Huttenlocher graph segmentation (seed Eq. 14-17) with the
  seed's ``σ ≈ 0.8``, ``k = 70``, ``min_size = 10``.

Both are whole-image algorithms: L0 smoothing solves a global linear system in the Fourier
domain (periodic boundaries, as in Xu et al.), and a segment can grow across the image. On a
tile they see only the tile and its halo (see :func:`kernels.defocus_map.reference.halo`).
"""

from __future__ import annotations

import numpy as np
import scipy
from numpy.typing import NDArray


def segment(image: NDArray, sigma: float = 0.8, k: float = 70.0,
            min_size: int = 10) -> NDArray[np.int32]:
    """Felzenszwalb-Huttenlocher segments (seed Eq. 14-17) of a grey image in [0, 1].

    This wraps :func:`skimage.segmentation.felzenszwalb`, which is FH's algorithm exactly:
    Gaussian pre-smoothing by ``sigma``, an 8-connected grid graph weighted by absolute grey
    differences, edges taken in increasing weight, components ``C1, C2`` merged when the edge
    is below ``min(Int(C1) + k/|C1|, Int(C2) + k/|C2|)`` (Eq. 15-17, ``Int`` the largest MST
    edge inside), then components under ``min_size`` merged into a neighbour. Like FH's code,
    it reads ``k`` in grey levels of 0-255 (it divides ``k`` by 255 for an image in [0, 1]).
    Labels are ``0 … n − 1``.
    """
    from skimage.segmentation import felzenszwalb

    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"segment needs a grey (H, W) image, got shape {img.shape}")
    labels = felzenszwalb(img, scale=float(k), sigma=float(sigma), min_size=int(min_size),
                          channel_axis=None)
    return labels.astype(np.int32)


def l0_smooth(image: NDArray, lam: float = 0.02, kappa: float = 2.0,
              beta_max: float = 1e5) -> NDArray[np.float64]:
    """L0 gradient minimisation (Xu et al. 2011, Algorithm 1): ``min_S |S − I|² + λ·C(S)``.

    ``C(S)`` counts pixels with a non-zero forward-difference gradient. Half-quadratic
    splitting with auxiliary gradients ``(h, v)``: at each ``β`` (from ``2λ``, times ``κ``, up
    to ``β_max``) set ``(h, v) = ∇S`` where ``|∇S|² > λ/β`` and 0 elsewhere, then solve
    ``(1 + β∇ᵀ∇) S = I + β∇ᵀ(h, v)`` exactly by FFT (periodic boundaries).
    """
    if not (lam > 0 and kappa > 1 and beta_max > 0):
        raise ValueError("l0_smooth needs lam > 0, kappa > 1 and beta_max > 0")
    img = np.asarray(image, dtype=np.float64)
    h, w = img.shape
    fy = 2.0 - 2.0 * np.cos(2.0 * np.pi * np.fft.fftfreq(h))[:, None]
    fx = 2.0 - 2.0 * np.cos(2.0 * np.pi * np.fft.rfftfreq(w))[None, :]
    laplace = fx + fy  # |F(∂x)|² + |F(∂y)|²
    f_image = scipy.fft.rfft2(img, workers=-1)
    s = img.copy()
    beta = 2.0 * lam
    while beta < beta_max:
        dx = np.roll(s, -1, axis=1) - s
        dy = np.roll(s, -1, axis=0) - s
        flat = dx * dx + dy * dy <= lam / beta
        dx[flat] = 0.0
        dy[flat] = 0.0
        # ∇ᵀ(h, v): the adjoint of the forward differences
        div = (np.roll(dx, 1, axis=1) - dx) + (np.roll(dy, 1, axis=0) - dy)
        f_div = scipy.fft.rfft2(div, workers=-1)
        s = scipy.fft.irfft2((f_image + beta * f_div) / (1.0 + beta * laplace), s=(h, w),
                             workers=-1)
        beta *= kappa
    return s
