"""Single-image defocus map: the NumPy reference (seed 001, after Zhuo & Sim 2011).

The method, stage by stage (equation numbers are seed 001's):

1. **Blur at edges by the re-blur gradient ratio** (Eq. 7-10). A step edge ``A·u(x) + B``
   blurred by the unknown ``G(σ)`` (Eq. 5-6) has gradient ``A/√(2πσ²)·exp(−x²/2σ²)``;
   re-blurred by a known ``G(σ0)`` its gradient is the same with ``σ² + σ0²`` (Eq. 7). Their
   ratio is largest at the edge, ``R = √((σ² + σ0²)/σ²)`` (Eq. 8-9), whatever ``A`` and ``B``,
   so ``σ = σ0/√(R² − 1)`` (Eq. 10). Gradients here are taken with a derivative of Gaussian
   of spread ``σd`` (which damps noise); that operator adds ``σd²`` to both variances, so
   Eq. 10 becomes ``σ² = σ0²/(R² − 1) − σd²``. ``R`` is the ratio of the two gradient
   *peaks*: both profiles are Gaussian across the edge, and so along either image axis,
   so a parabola through the logarithms of three samples along the axis nearer the
   gradient direction gives each peak exactly (Eq. 8's maximum at ``x = 0``, found between
   pixels). White noise of spread ``σn`` adds its known mean ``ν = 2σn²·Σd²·Σg²`` to the
   squared magnitude of a separable derivative filter ``(d, g)``; it is subtracted first.
   Several re-blur scales ``σ0`` may be given (Karaali & Jung 2018 use several): their
   estimates are combined with the inverse of Eq. 10's error amplification and an edge
   is dropped where they disagree (the consistency check).
2. **Edges**: Canny (non-maximum suppression in four directions, hysteresis between two
   thresholds) on the same gradient, at the seed's threshold ``0.05`` (MATLAB's
   convention: of the largest gradient magnitude, the low threshold ``0.4×`` the high one),
   and never below ``noise_threshold`` standard deviations of the gradient noise.
3. **Clean-up** (Eq. 12-13): the guided filter of He et al. with the image as guide, fitted
   only to the edge pixels (a weighted guided filter: each window's linear model
   ``q = a·I + b`` is the weighted least-squares fit to the edge blur inside it, and each
   pixel averages the models of its windows weighted by their edge weight). It replaces
   Zhuo & Sim's joint bilateral filter (Eq. 11). The result at edges is ``blur_edges``.
4. **Segmentation and propagation** (Eq. 14-17, §3.2): Felzenszwalb-Huttenlocher segments
   of the image (optionally L0-smoothed first, Fig. 6), each given the mean edge blur inside
   it (:mod:`kernels.defocus_map.propagation`); or Zhuo & Sim's matting Laplacian. A segment
   holding fewer than ``segment_min_edges`` edges is filled from its neighbours, as one
   without edges is (a NumPy step after the backends' per-pixel stages, shared by all).
5. **Confidence**, low where defocus blur cannot be told from blurry texture (§3.3), as
   ``c = 1/(1 + (E/confidence_px)²)`` of an expected error ``E`` of the dense map, a sum
   of squares (:func:`dense_confidence`): the *ambiguity* of the reading ``b`` against the
   image's blur floor ``s`` (a low percentile of the segment blurs: the sharpest texture's
   own softness at best), ``b − √(b² − s²)`` (all of ``b`` near the floor, where a soft
   edge may be a sharp edge out of focus or a soft edge in focus; little far above it); the
   spread of the segment's edge blurs (blurry texture next to sharp texture in one region);
   its support (isolated edges: few of them); the disagreement of the segment's value with
   the edge blur around the pixel; segments filled from neighbours add ``s`` and a share
   per ring. It ranks the map's errors (sparsification, ``benchmarks/DEFOCUS_MAP.md``): the
   blur at edges alone does not (blurred planes read well, soft in-focus texture ~1 px high).

Per-pixel stages (1 and the guided filter of 3) are what the fast backends implement: the
top-level :func:`defocus_map` takes them as a :class:`PixelStages` object. Filters use
half-sample symmetric edges (``scipy.ndimage`` ``mode="reflect"``), so a tile with a halo of
:func:`pixel_reach` pixels gets those stages exactly; see :func:`halo` for the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy
from numpy.typing import NDArray

from kernels.defocus_map.propagation import propagate_by_matting, propagate_by_segments
from kernels.defocus_map.segmentation import l0_smooth, segment
from kernels.geometric.plan import reflect_index
from kernels.noise import noise_sigma as estimate_noise_sigma
from kernels.scale_space import gaussian_kernel

FloatArray = NDArray[np.float32]
CLEANUPS = ("guided", "none")
EDGE_MODELS = ("auto", "step")
PRESMOOTHS = ("none", "l0")
PROPAGATIONS = ("segments", "matting")
TINY = 1e-12  # squared gradient magnitudes below this are taken as no gradient


@dataclass(frozen=True)
class DefocusMapParams:
    """Parameters of the single-image defocus map (defaults: seed 001 where it gives them)."""

    reblur_sigmas: tuple[float, ...] = (1.0,)  # σ0, seed §2.2: "we set the re-blurring σ0 = 1"
    gradient_sigma: float = 2.0  # σd of the derivative-of-Gaussian gradient (Canny's σ)
    edge_model: str = "auto"  # "step": Eq. 10 everywhere; "auto": steps and thin lines
    line_threshold: float = 0.4  # opposite slope (share of the edge's) that makes a line
    line_min_blur: float = 0.5  # a line needs a step reading of at least this (px)
    truncate: float = 4.0  # Gaussian taps reach ceil(truncate·σ)
    canny_high: float = 0.05  # seed §2.2, of the largest gradient magnitude
    canny_low_ratio: float = 0.4  # MATLAB's low/high ratio
    noise_threshold: float = 4.0  # high threshold >= this many noise std of |∇|
    max_blur: float = 8.0  # σ is clipped here (R close to 1)
    consistency: float = 0.3  # re-blur scales may differ by this share of their mean
    cleanup: str = "guided"
    guided_radius: int = 8
    guided_epsilon: float = 2e-3
    presmooth: str = "none"  # "l0": L0-smooth the image before segmenting it (Fig. 6)
    l0_lambda: float = 0.01
    segment_sigma: float = 0.8  # seed §3.2
    segment_k: float = 70.0  # seed §3.2, grey levels of 0-255
    segment_min_size: int = 10  # seed §3.2
    segment_min_edges: int = 10  # a segment with fewer edges is filled from its neighbours
    propagation: str = "segments"
    matting_lambda: float = 0.001  # Zhuo & Sim's demo
    matting_epsilon: float = 1e-5
    confidence_px: float = 1.0  # c = 1/(1 + (E/confidence_px)²), E the expected error (px)
    floor_percentile: float = 10.0  # the image's blur floor: this percentile of segment blur
    spread_weight: float = 0.5  # E² gains (spread_weight · spread of the segment's edges)²
    support_px2: float = 5.0  # E² gains support_px2 / N (N edges in the segment)
    local_sigma: float = 16.0  # Gaussian reach of the local edge blur (px)
    fill_px: float = 0.5  # E of a filled segment gains this per ring (plus the floor)
    noise_floor: float = 0.002  # σn used for confidence is at least this (model error)
    segment_context: int = 32  # extra halo for the non-local stages (see halo)

    def __post_init__(self) -> None:
        if not self.reblur_sigmas or any(not s > 0 for s in self.reblur_sigmas):
            raise ValueError(f"reblur_sigmas must be positive, got {self.reblur_sigmas}")
        if not self.gradient_sigma >= 0.5:
            raise ValueError(f"gradient_sigma must be >= 0.5, got {self.gradient_sigma}")
        if not self.truncate >= 2:
            raise ValueError(f"truncate must be >= 2, got {self.truncate}")
        if not 0 < self.canny_high < 1:
            raise ValueError(f"canny_high must be in (0, 1), got {self.canny_high}")
        if not 0 < self.canny_low_ratio <= 1:
            raise ValueError(f"canny_low_ratio must be in (0, 1], got {self.canny_low_ratio}")
        if not self.max_blur > 0:
            raise ValueError(f"max_blur must be > 0, got {self.max_blur}")
        if self.edge_model not in EDGE_MODELS:
            raise ValueError(f"edge_model must be one of {', '.join(EDGE_MODELS)}, "
                             f"got {self.edge_model!r}")
        if not 0 <= self.line_threshold <= 1:
            raise ValueError(f"line_threshold must be in [0, 1], got {self.line_threshold}")
        if not 0 <= self.line_min_blur <= self.max_blur:
            raise ValueError(f"line_min_blur must be in [0, max_blur], got {self.line_min_blur}")
        if self.segment_min_edges < 1:
            raise ValueError(f"segment_min_edges must be >= 1, got {self.segment_min_edges}")
        if self.cleanup not in CLEANUPS:
            raise ValueError(f"cleanup must be one of {', '.join(CLEANUPS)}, got {self.cleanup!r}")
        if self.presmooth not in PRESMOOTHS:
            raise ValueError(f"presmooth must be one of {', '.join(PRESMOOTHS)}, "
                             f"got {self.presmooth!r}")
        if self.propagation not in PROPAGATIONS:
            raise ValueError(f"propagation must be one of {', '.join(PROPAGATIONS)}, "
                             f"got {self.propagation!r}")
        if self.guided_radius < 1 or not self.guided_epsilon > 0:
            raise ValueError("guided_radius must be >= 1 and guided_epsilon > 0")
        if not self.segment_k > 0 or self.segment_min_size < 1 or self.segment_sigma < 0:
            raise ValueError("segment_k must be > 0, segment_min_size >= 1, segment_sigma >= 0")
        if self.segment_context < 0:
            raise ValueError(f"segment_context must be >= 0, got {self.segment_context}")
        if not 0 <= self.floor_percentile <= 100:
            raise ValueError(f"floor_percentile must be in [0, 100], got {self.floor_percentile}")
        for name in ("spread_weight", "support_px2", "fill_px"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("confidence_px", "local_sigma",
                     "consistency", "matting_lambda", "matting_epsilon", "l0_lambda"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")

    @property
    def gradient_scales(self) -> tuple[float, ...]:
        """Spreads of the derivative filters: ``σd``, then ``√(σd² + σ0²)`` per re-blur."""
        d = self.gradient_sigma
        return (d,) + tuple(math.sqrt(d * d + s * s) for s in self.reblur_sigmas)


@dataclass(frozen=True)
class EdgeFields:
    """Per-pixel output of stage 1, for every pixel (only edges use ``sigma``).

    ``gx, gy``: gradient at ``σd``; ``magnitude``: its length (Canny's input); ``sigma``:
    ``(K, H, W)`` blur by Eq. 10 for each re-blur scale; ``error``: ``(K, H, W)`` standard
    error of each (Eq. 10's noise propagation); ``line``: where the edge was taken for a thin
    line rather than a step.
    """

    gx: FloatArray
    gy: FloatArray
    magnitude: FloatArray
    sigma: FloatArray
    error: FloatArray
    line: NDArray[np.bool_]


@dataclass(frozen=True)
class DefocusMap:
    """The outputs: ``blur`` (σ, px, dense), ``blur_edges`` (NaN off edges), ``confidence``
    in [0, 1], and the ``edges`` and ``segments`` they came from."""

    blur: FloatArray
    blur_edges: FloatArray
    confidence: FloatArray
    edges: NDArray[np.bool_]
    segments: NDArray[np.int32]


def derivative_taps(sigma: float, truncate: float) -> tuple[NDArray[np.float64],
                                                           NDArray[np.float64]]:
    """``(g, d)``: sampled Gaussian (sum 1) and its derivative, ``d(x) ∝ −x·g(x)`` scaled so
    that a unit ramp has unit response (``Σ x·d(x) = −1`` for ``(d * f)(y) = Σ d(x) f(y−x)``).
    """
    g = gaussian_kernel(sigma, truncate)
    r = (len(g) - 1) // 2
    x = np.arange(-r, r + 1, dtype=np.float64)
    d = -x * g
    return g, d / -np.sum(x * d)


def noise_gradient_variance(sigma: float, truncate: float, noise_sigma: float) -> float:
    """``ν = E|∇n|²`` of white noise of spread ``σn`` through the ``(d, g)`` filter pair."""
    g, d = derivative_taps(sigma, truncate)
    return 2.0 * noise_sigma**2 * float(np.sum(d * d) * np.sum(g * g))


def gaussian_gradient(image: NDArray, sigma: float,
                      truncate: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(∂x, ∂y)`` of ``G(σ) * I`` by separable derivative-of-Gaussian taps, reflect edges."""
    g, d = derivative_taps(sigma, truncate)
    img = np.asarray(image, np.float64)
    # convolve1d flips the taps: (d * f)(y) = Σ d(x) f(y − x)
    convolve1d = scipy.ndimage.convolve1d
    gx = convolve1d(convolve1d(img, g, axis=0, mode="reflect"), d, axis=1, mode="reflect")
    gy = convolve1d(convolve1d(img, g, axis=1, mode="reflect"), d, axis=0, mode="reflect")
    return gx, gy


def _neighbours(a: NDArray, along_x: NDArray[np.bool_]) -> tuple[NDArray, NDArray]:
    """The samples before and after each pixel along x where ``along_x``, else along y
    (half-sample symmetric at the border: the pixel itself)."""
    p = np.pad(a, 1, mode="symmetric")
    left, right = p[1:-1, :-2], p[1:-1, 2:]
    up, down = p[:-2, 1:-1], p[2:, 1:-1]
    return np.where(along_x, left, up), np.where(along_x, right, down)


def log_parabola_peak(before: NDArray, centre: NDArray, after: NDArray) -> NDArray:
    """Peak of a Gaussian profile through three unit-spaced samples (Eq. 8's maximum).

    With ``l = ln(samples)``, the parabola ``a t² + b t + l0`` has ``a = (l₊ + l₋ − 2l₀)/2``,
    ``b = (l₊ − l₋)/2`` and peak ``exp(l₀ − b²/4a)``. Where it is not a maximum within one
    sample (``a ≥ 0`` or ``|b| > 2|a|``), the largest sample is the peak.
    """
    lo = np.log(np.maximum(before, TINY))
    l0 = np.log(np.maximum(centre, TINY))
    hi = np.log(np.maximum(after, TINY))
    a = 0.5 * (hi + lo - 2.0 * l0)
    b = 0.5 * (hi - lo)
    ok = (a < 0) & (np.abs(b) <= -2.0 * a)
    peak = np.exp(l0 - b * b / (4.0 * np.where(ok, a, -1.0)))
    return np.where(ok, peak, np.maximum(np.maximum(before, centre), after))


def blur_from_ratio(ratio: NDArray, sigma0: float, sigma_d: float,
                    max_blur: float) -> NDArray:
    """Eq. 10 with the gradient operator's own spread: ``σ² = σ0²/(R² − 1) − σd²``.

    ``R ≤ 1`` (no measurable re-blur) gives ``max_blur``; ``σ²< 0`` gives 0.
    """
    u = ratio * ratio - 1.0
    total = sigma0 * sigma0 / np.where(u > 0, u, 1.0)
    s = np.sqrt(np.clip(total - sigma_d * sigma_d, 0.0, max_blur * max_blur))
    return np.where(u > 0, s, max_blur)


class PixelStages(Protocol):
    """The per-pixel stages a backend provides (same arguments and answer as NumPy's)."""

    def edge_fields(self, image: NDArray, params: DefocusMapParams,
                    noise_sigma: float) -> EdgeFields: ...

    def guided_filter(self, guide: NDArray, values: NDArray, weights: NDArray,
                      radius: int, epsilon: float) -> FloatArray: ...


def bilinear_reflect(a: NDArray, y: NDArray, x: NDArray) -> NDArray[np.float64]:
    """``a`` at real positions ``(y, x)`` (pixel centres at integers), bilinear between the
    four nearest pixels, each index mirrored half-sample symmetrically into the image."""
    h, w = a.shape
    y0, x0 = np.floor(y), np.floor(x)
    fy, fx = y - y0, x - x0

    def at(iy: NDArray, ix: NDArray) -> NDArray:
        return a[reflect_index(iy.astype(np.intp), h), reflect_index(ix.astype(np.intp), w)]

    top = (1 - fx) * at(y0, x0) + fx * at(y0, x0 + 1)
    bottom = (1 - fx) * at(y0 + 1, x0) + fx * at(y0 + 1, x0 + 1)
    return (1 - fy) * top + fy * bottom


def line_polarity(gx: NDArray, gy: NDArray, distance: NDArray) -> NDArray[np.float64]:
    """Smaller of the directional derivatives at ``±distance`` along the gradient ``n``,
    relative to the gradient's length: ``min(∂n I(p ± L n)) / |∇I(p)|``.

    A blurred step keeps its sign on both sides (``e^{-2} ≈ 0.14`` at twice its spread); a
    thin line blurred by ``σt`` has the opposite slope, as steep, ``2σt`` further on.
    """
    gx = np.asarray(gx, np.float64)
    gy = np.asarray(gy, np.float64)
    m = np.hypot(gx, gy)
    safe = np.where(m > 0, m, 1.0)
    nx, ny = gx / safe, gy / safe
    h, w = gx.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    sides = []
    for sign in (-1.0, 1.0):
        y = yy + sign * distance * ny
        x = xx + sign * distance * nx
        sides.append(bilinear_reflect(gx, y, x) * nx + bilinear_reflect(gy, y, x) * ny)
    return np.where(m > 0, np.minimum(*sides) / safe, 0.0)


def line_blur_from_ratio(ratio: NDArray, sigma0: float, sigma_d: float,
                         max_blur: float) -> NDArray:
    """Eq. 7-10 for a thin line ``A·δ(x)`` instead of a step: its gradient peaks at ``±σt``
    with height ``∝ A/σt²``, so ``R = (σt² + σ0²)/σt²`` and ``σt² = σ0²/(R − 1)``;
    ``σ² = σt² − σd²``."""
    u = ratio - 1.0
    total = sigma0 * sigma0 / np.where(u > 0, u, 1.0)
    s = np.sqrt(np.clip(total - sigma_d * sigma_d, 0.0, max_blur * max_blur))
    return np.where(u > 0, s, max_blur)


def line_reach(params: DefocusMapParams) -> float:
    """Farthest the line test looks: twice the largest total spread ``√(max_blur² + σd²)``."""
    return 2.0 * math.hypot(params.max_blur, params.gradient_sigma)


@dataclass(frozen=True)
class GradientScale:
    """One derivative filter of stage 1: spread, taps ``(g, d)``, the noise mean ``ν`` its
    squared magnitude carries (subtracted) and the noise of its peak (for the error)."""

    sigma: float
    g: NDArray[np.float64]
    d: NDArray[np.float64]
    nu: float
    peak_noise: float


def gradient_scales(params: DefocusMapParams, noise_sigma: float) -> list[GradientScale]:
    """The filters of stage 1, ``σd`` first, then one per re-blur scale (every backend's)."""
    out = []
    noise_for_error = max(noise_sigma, params.noise_floor)
    for s in params.gradient_scales:
        g, d = derivative_taps(s, params.truncate)
        nu = noise_gradient_variance(s, params.truncate, noise_sigma)
        # the peak's noise: one gradient component's standard deviation
        peak = math.sqrt(noise_gradient_variance(s, params.truncate, noise_for_error) / 2.0)
        out.append(GradientScale(s, g, d, nu, peak))
    return out


def edge_fields(image: NDArray, params: DefocusMapParams, noise_sigma: float) -> EdgeFields:
    """Stage 1 at every pixel: gradients, and σ by Eq. 7-10 for each re-blur scale.

    With ``edge_model = "auto"``, a pixel whose gradient meets an opposite slope of at
    least ``line_threshold`` of its own at twice the line spread of the first scale
    (:func:`line_polarity`), and whose step reading (Eq. 10 at the first scale) is at least
    ``line_min_blur``, is a thin line and takes :func:`line_blur_from_ratio`; every other
    pixel is a step (Eq. 10). ``"step"`` is Eq. 10 everywhere, as the seed has it.

    ``line_min_blur``: a line of width ``w`` is a thin line (one gradient pair, Eq. 7 with
    ``1/σt²`` peaks) only while ``w`` is below about its blur; wider, its two flanks are
    separate steps, and the step reading is then small. An in-focus bar of texture meets the
    polarity test (its other flank is near) but reads 1-1.5 px by the line formula and about
    0 by Eq. 10, so an edge whose step reading is below ``line_min_blur`` stays a step.
    """
    img = np.asarray(image, np.float64)
    scales = gradient_scales(params, noise_sigma)
    sd = params.gradient_sigma
    gx, gy = gaussian_gradient(img, sd, params.truncate)
    along_x = np.abs(gx) >= np.abs(gy)
    peaks, noise = [], []
    for k, scale in enumerate(scales):
        ax, ay = (gx, gy) if k == 0 else gaussian_gradient(img, scale.sigma, params.truncate)
        m = np.sqrt(np.maximum(ax * ax + ay * ay - scale.nu, 0.0))
        before, after = _neighbours(m, along_x)
        peaks.append(log_parabola_peak(before, m, after))
        noise.append(scale.peak_noise)
    p0 = peaks[0]
    ratios = []
    for pk in peaks[1:]:
        valid = (p0 > math.sqrt(TINY)) & (pk > math.sqrt(TINY))
        ratios.append(np.where(valid, p0 / np.where(valid, pk, 1.0), 0.0))
    if params.edge_model == "auto":
        s0 = params.reblur_sigmas[0]
        line_t = np.hypot(line_blur_from_ratio(ratios[0], s0, sd, params.max_blur), sd)
        distance = np.minimum(2.0 * line_t, line_reach(params))
        step_first = blur_from_ratio(ratios[0], s0, sd, params.max_blur)
        line = ((line_polarity(gx, gy, distance) < -params.line_threshold)
                & (step_first >= params.line_min_blur))
    else:
        line = np.zeros(img.shape, bool)
    sigmas, errors = [], []
    for ratio, pk, nk, s0 in zip(ratios, peaks[1:], noise[1:], params.reblur_sigmas,
                                 strict=True):
        valid = ratio > 0
        step_sigma = blur_from_ratio(ratio, s0, sd, params.max_blur)
        line_sigma = line_blur_from_ratio(ratio, s0, sd, params.max_blur)
        sigma = np.where(valid, np.where(line, line_sigma, step_sigma), params.max_blur)
        # error of σt = σ0/√(R² − 1): δσt/σt = (1 + σt²/σ0²)·δR/R (a line: half of it),
        # δR/R from the noise of both peaks
        st2 = sigma * sigma + sd * sd
        rel_r = np.sqrt((noise[0] / np.maximum(p0, TINY)) ** 2
                        + (nk / np.maximum(pk, TINY)) ** 2)
        gain = np.where(line, 0.5, 1.0) * (1.0 + st2 / (s0 * s0))
        sigmas.append(sigma)
        errors.append(np.where(valid, np.sqrt(st2) * gain * rel_r, np.inf))
    return EdgeFields(gx.astype(np.float32), gy.astype(np.float32),
                      np.hypot(gx, gy).astype(np.float32),
                      np.stack(sigmas).astype(np.float32),
                      np.minimum(np.stack(errors), 3e38).astype(np.float32),
                      line)


def box_sum(a: NDArray, radius: int) -> NDArray[np.float64]:
    """Sum over the ``(2r+1)²`` window around each pixel, half-sample symmetric edges."""
    size = 2 * radius + 1
    out = scipy.ndimage.uniform_filter1d(np.asarray(a, np.float64), size, axis=0, mode="reflect")
    return scipy.ndimage.uniform_filter1d(out, size, axis=1, mode="reflect") * (size * size)


def guided_filter(guide: NDArray, values: NDArray, weights: NDArray, radius: int,
                  epsilon: float) -> FloatArray:
    """Weighted guided filter (He et al. 2010; seed Eq. 12-13) of sparse ``values``.

    Window ``ω_k``: ``n_k = Σ w``, ``μ_k``, ``σ_k²`` the weighted mean and variance of the
    guide ``I``, ``p̄_k`` of the values; ``a_k = cov_k(I, p)/(σ_k² + ε)``,
    ``b_k = p̄_k − a_k μ_k``. Output ``q_i = Σ_k n_k (a_k I_i + b_k) / Σ_k n_k`` over the
    windows holding ``i``; NaN where no window holds a weighted value. ``values`` may be NaN
    where ``weights`` is 0.
    """
    w = np.asarray(weights, np.float64)
    guide = np.asarray(guide, np.float64)
    p = np.where(w > 0, np.asarray(values, np.float64), 0.0)
    n = box_sum(w, radius)
    s_i = box_sum(w * guide, radius)
    s_p = box_sum(w * p, radius)
    s_ii = box_sum(w * guide * guide, radius)
    s_ip = box_sum(w * guide * p, radius)
    has = n > TINY
    inv = 1.0 / np.where(has, n, 1.0)
    mu, mean_p = s_i * inv, s_p * inv
    var = np.maximum(s_ii * inv - mu * mu, 0.0)
    a = np.where(has, (s_ip * inv - mu * mean_p) / (var + epsilon), 0.0)
    b = np.where(has, mean_p - a * mu, 0.0)
    n = np.where(has, n, 0.0)
    total = box_sum(n, radius)
    ok = total > TINY
    q = (box_sum(n * a, radius) * guide + box_sum(n * b, radius)) / np.where(ok, total, 1.0)
    return np.where(ok, q, np.nan).astype(np.float32)


class NumpyStages:
    """The reference's per-pixel stages."""

    def edge_fields(self, image: NDArray, params: DefocusMapParams,
                    noise_sigma: float) -> EdgeFields:
        return edge_fields(image, params, noise_sigma)

    def guided_filter(self, guide: NDArray, values: NDArray, weights: NDArray,
                      radius: int, epsilon: float) -> FloatArray:
        return guided_filter(guide, values, weights, radius, epsilon)


def non_maximum_suppression(magnitude: NDArray, gx: NDArray, gy: NDArray) -> NDArray[np.bool_]:
    """Canny's thinning: a pixel survives if its magnitude is a maximum along the gradient,
    quantised to 0°, 45°, 90° or 135° (strictly above the neighbour behind, at least the one
    ahead, so a two-pixel plateau keeps one pixel). Border neighbours are the pixel itself."""
    m = np.asarray(magnitude, np.float64)
    angle = np.mod(np.arctan2(gy, gx), np.pi)
    sector = np.mod(np.round(angle / (np.pi / 4)).astype(np.int8), 4)
    p = np.pad(m, 1, mode="edge")
    h, w = m.shape
    # (dy, dx) of the neighbour ahead along the gradient for each sector; y grows downwards
    steps = ((0, 1), (1, 1), (1, 0), (1, -1))
    keep = np.zeros(m.shape, bool)
    for k, (dy, dx) in enumerate(steps):
        ahead = p[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
        behind = p[1 - dy : 1 - dy + h, 1 - dx : 1 - dx + w]
        keep |= (sector == k) & (m > behind) & (m >= ahead)
    return keep


def canny_edges(fields: EdgeFields, params: DefocusMapParams, noise_sigma: float,
                gradient_scale: float) -> NDArray[np.bool_]:
    """Canny edges (seed §2.2) on the ``σd`` gradient: thinning, then hysteresis.

    High threshold ``max(canny_high · gradient_scale, noise_threshold · std|∇n|)``, low
    threshold ``canny_low_ratio`` times it; weak pixels are kept where 8-connected to a
    strong one.
    """
    noise_std = math.sqrt(noise_gradient_variance(params.gradient_sigma, params.truncate,
                                                  noise_sigma))
    high = max(params.canny_high * gradient_scale, params.noise_threshold * noise_std)
    low = params.canny_low_ratio * high
    thin = non_maximum_suppression(fields.magnitude, fields.gx, fields.gy)
    weak = thin & (fields.magnitude >= low)
    strong = thin & (fields.magnitude >= high)
    labels, n = scipy.ndimage.label(weak, structure=np.ones((3, 3), bool))
    if n == 0:
        return np.zeros(weak.shape, bool)
    keep = np.zeros(n + 1, bool)
    keep[np.unique(labels[strong])] = True
    keep[0] = False
    return keep[labels]


def combine_scales(fields: EdgeFields, edges: NDArray[np.bool_],
                   params: DefocusMapParams) -> tuple[NDArray, NDArray, NDArray]:
    """Per edge: one σ from the re-blur scales, its error, and their agreement in [0, 1].

    Each scale's estimate is weighted by ``1/error²``; the spread of the estimates is their
    largest difference, and an edge whose spread exceeds ``consistency`` times the mean
    (at least 1 px) is dropped (NaN).
    """
    s = fields.sigma.astype(np.float64)
    e = np.maximum(fields.error.astype(np.float64), 1e-6)
    wk = 1.0 / (e * e)
    sigma = np.sum(wk * s, axis=0) / np.sum(wk, axis=0)
    error = 1.0 / np.sqrt(np.sum(wk, axis=0))
    spread = s.max(axis=0) - s.min(axis=0)
    tolerance = params.consistency * np.maximum(sigma, 1.0)
    agree = 1.0 / (1.0 + (spread / tolerance) ** 2)
    keep = edges & (spread <= tolerance)
    return np.where(keep, sigma, np.nan), np.where(keep, error, np.inf), np.where(keep, agree, 0)


def image_statistics(image: NDArray, params: DefocusMapParams) -> tuple[float, float]:
    """``(noise_sigma, gradient_scale)`` of an image: Immerkær's noise estimate and the
    largest gradient magnitude at ``σd`` (Canny's reference, MATLAB's convention). A tiled
    run computes them once on the whole image (or a central crop) and passes them on."""
    img = np.asarray(image, np.float64)
    noise = estimate_noise_sigma(img)
    gx, gy = gaussian_gradient(img, params.gradient_sigma, params.truncate)
    return noise, float(np.sqrt(np.max(gx * gx + gy * gy))) if img.size else 0.0


def pixel_reach(params: DefocusMapParams) -> int:
    """How far the per-pixel stages read: the widest derivative filter and one pixel for the
    peak's neighbours, or the line test's reach (plus one for its bilinear samples) beyond
    the ``σd`` filter; then two box filters of the guided filter."""
    radius = [max(1, math.ceil(params.truncate * s)) for s in params.gradient_scales]
    reach = max(radius) + 1
    if params.edge_model == "auto":
        reach = max(reach, radius[0] + math.ceil(line_reach(params)) + 1)
    if params.cleanup == "guided":
        reach += 2 * params.guided_radius
    return reach


def halo(params: DefocusMapParams) -> int:
    """Halo of a tile: :func:`pixel_reach` plus ``segment_context``.

    Canny's hysteresis, the segments and the propagation are not local: an edge chain or a
    segment can run across a whole image. A tile sees them only inside its block, so a
    segment cut by the block edge takes the mean of the edges the block holds, and an edge
    chain whose strong end lies outside is lost. ``segment_context`` pixels of extra halo
    keep most segments whole (measured in ``benchmarks/DEFOCUS_MAP.md``). The per-pixel
    stages are exact with :func:`pixel_reach` alone.
    """
    return pixel_reach(params) + params.segment_context


def defocus_map(image: NDArray, params: DefocusMapParams | None = None,
                noise_sigma: float | None = None, gradient_scale: float | None = None,
                stages: PixelStages | None = None) -> DefocusMap:
    """Blur map of one grey image in [0, 1] (stages 1-5 of the module docstring).

    ``noise_sigma``, ``gradient_scale``: the image's noise and Canny reference
    (:func:`image_statistics`), computed from this image when ``None``; a tiled run
    computes them once for the whole image and passes them to every tile. ``stages``: the
    per-pixel stages of a backend (default NumPy's).
    """
    params = params or DefocusMapParams()
    stages = stages or NumpyStages()
    img = np.asarray(image, np.float32)
    if img.ndim != 2:
        raise ValueError(f"defocus_map needs a grey (H, W) image, got shape {img.shape}")
    if min(img.shape) < 3:
        raise ValueError(f"defocus_map needs an image of at least 3×3, got {img.shape}")
    if noise_sigma is None or gradient_scale is None:
        n, g = image_statistics(img, params)
        noise_sigma = n if noise_sigma is None else noise_sigma
        gradient_scale = g if gradient_scale is None else gradient_scale
    fields = stages.edge_fields(img, params, noise_sigma)
    edges = canny_edges(fields, params, noise_sigma, gradient_scale)
    sigma, _, _ = combine_scales(fields, edges, params)
    # the segment mean and the clean-up weigh every edge alike (seed §3.2): weights that
    # depend on σ (as the confidence does) would pull the mean towards sharp edges
    uniform = np.isfinite(sigma).astype(np.float64)
    if params.cleanup == "guided":
        cleaned = stages.guided_filter(img, sigma, uniform, params.guided_radius,
                                       params.guided_epsilon).astype(np.float64)
        cleaned = np.clip(cleaned, 0.0, params.max_blur)
        blur_edges = np.where(np.isfinite(sigma) & np.isfinite(cleaned), cleaned, np.nan)
    else:
        blur_edges = sigma
    seg_input = l0_smooth(img, params.l0_lambda) if params.presmooth == "l0" else img
    segments = segment(seg_input, params.segment_sigma, params.segment_k,
                       params.segment_min_size)
    found = propagate_by_segments(blur_edges, uniform, segments, params.segment_min_edges)
    if params.propagation == "matting":
        blur = propagate_by_matting(img, blur_edges, params.matting_lambda,
                                    params.matting_epsilon)
        blur = np.clip(blur, 0.0, params.max_blur)
    else:
        blur = found.blur
    confidence = dense_confidence(blur, blur_edges, found.support, found.spread, found.rings,
                                  params)
    return DefocusMap(np.asarray(blur, np.float32), blur_edges.astype(np.float32),
                      confidence.astype(np.float32), np.isfinite(blur_edges), segments)


def blur_floor(blur: NDArray, rings: NDArray, params: DefocusMapParams) -> float:
    """The image's blur floor ``s``: the ``floor_percentile`` percentile of the blur over
    the pixels of segments with edges of their own (0 where there are none). The lowest
    blur an image shows is, at best, its sharpest texture's own softness (stage 5)."""
    direct = np.asarray(rings) == 0
    if not direct.any():
        return 0.0
    return float(np.percentile(np.asarray(blur, np.float64)[direct], params.floor_percentile))


def dense_confidence(blur: NDArray, blur_edges: NDArray, support: NDArray, spread: NDArray,
                     rings: NDArray, params: DefocusMapParams) -> NDArray:
    """Per pixel ``c = 1/(1 + (E/confidence_px)²)`` from an expected error ``E`` (px) of the
    map's ``blur`` there (stage 5): with ``s`` the image's :func:`blur_floor`,

    ``E² = (b − √(b² − s²))² + (spread_weight·spread)² + support_px2/N + (b − b_local)²``

    - ambiguity: a reading ``b`` could be defocus over texture as soft as ``s`` (``√(b² −
      s²)``) or defocus over sharp texture (``b``); near the floor (``b ≤ s``: all of ``b``)
      defocus and soft texture cannot be told apart, far above it the two agree;
    - agreement: ``spread``, the standard deviation of the edge blurs in the segment;
    - support: ``N`` edges in the segment (isolated edges: large);
    - local disagreement: ``b_local``, the edge blur around the pixel (Gaussian of
      ``local_sigma``, edges only), against the segment's value (a segment that spans two
      depths, or a boundary misplaced).

    A segment filled from neighbours ``n`` rings away adds ``(fill_px·n)² + s²`` and counts
    ``N = 1``; where no segment has an edge, ``c = 0``.
    """
    b = np.asarray(blur, np.float64)
    rings = np.asarray(rings)
    s = blur_floor(b, rings, params)
    ambiguity = b - np.sqrt(np.maximum(b * b - s * s, 0.0))
    on = np.isfinite(blur_edges)
    values = np.where(on, blur_edges, 0.0).astype(np.float64)
    near = scipy.ndimage.gaussian_filter(on.astype(np.float64), params.local_sigma, mode="reflect")
    local = scipy.ndimage.gaussian_filter(values, params.local_sigma, mode="reflect")
    has_local = near > 1e-3
    local = np.where(has_local, local / np.where(has_local, near, 1.0), b)
    n = np.maximum(np.asarray(support, np.float64), 1.0)
    e2 = (ambiguity**2 + (params.spread_weight * np.asarray(spread, np.float64)) ** 2
          + params.support_px2 / n + (b - local) ** 2)
    e2 = np.where(rings > 0, e2 + (params.fill_px * rings) ** 2 + s * s, e2)
    c = 1.0 / (1.0 + e2 / params.confidence_px**2)
    return np.clip(np.where(rings >= 0, c, 0.0), 0.0, 1.0)
