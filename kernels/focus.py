"""Depth from focus: windowed focus measures and the sub-frame peak of the focus curve.

A surface point is sharpest in the frame focused on it. Depth from focus measures, for every
frame and pixel, how much fine detail a small window holds, and takes the frame position where
that *focus curve* peaks:

- **Focus measures**, each a Gaussian-weighted mean over a small window (spread ``s_w``, cut
  at ``3·s_w``; half-sample symmetric edges):

  - ``sml``: sum-modified-Laplacian (Nayar & Nakagawa 1994),
    ``ML = |2I − I(x−1) − I(x+1)| + |2I − I(y−1) − I(y+1)|``;
  - ``tenengrad``: squared Sobel gradient magnitude, ``G_x² + G_y²``;
  - ``variance``: the window's (Gaussian-weighted) grey-level variance.

- **Sub-frame peak**: a parabola (``fit="parabolic"``) or a Gaussian (``fit="gaussian"``, a
  parabola in ``ln F``) fitted by least squares through the argmax frame and its neighbours
  (3 or 5 points), in the sweep's own coordinate (stage ``z`` or image distance ``v``), so
  unevenly spaced frames are handled. With 5 points, a curve narrow for the frame spacing
  (its two outer points below ``narrow_ratio`` of the peak) is fitted through 3: the tails of
  a real focus curve fall more slowly than a Gaussian's, and two points out there flatten
  the fit and pull the vertex to the nearest frame (on the 13-frame stacks of
  ``make accuracy``, 5 points give 6-13 µm, 3 points 1.4-1.8 µm). A Gaussian suits
  energy-like measures: for Gaussian defocus ``σ = c|z − z*|`` a band of spatial
  frequencies ``f`` loses energy as ``exp(−4π²f²c²(z − z*)²)``, a Gaussian in ``z``.

- **Robust aggregation**: the per-pixel peak positions are median-filtered (``median_passes``
  passes of a 5 × 5 median). A small window keeps the focus curve of a sloped surface narrow,
  and the median removes the outliers a small window lets through; it weighs every pixel's
  estimate equally, where a larger window would let the highest-contrast pixels pull the peak.

- **Confidence**, the product of four terms, each in ``[0, 1]``:

  - *prominence* over the rest of the curve,
    ``p = (F_peak − F_mean − κ·F_noise) / F_peak``, where ``F_mean`` is the curve's mean over
    all frames and ``F_noise`` what the measure gives on pure sensor noise. On noise alone the
    peak exceeds the mean by about half of ``F_noise``, so ``p`` is 0 there; a sharp, high peak
    gives ``p`` near 1. A peak on the first or last frame only bounds the depth (the surface
    may be in focus beyond the sweep), so ``p`` is halved there.
  - *uniqueness* ``u = 1 − F_second / F_peak``, where ``F_second`` is the curve's largest value
    more than ``peak_separation`` frames from the peak. A focus curve has one peak; a second
    one as high means the evidence is split: noise alone (the largest of many noisy values is
    barely above the next), a window across a depth edge (both depths are in focus in some
    frame), or an untextured pixel beside an edge, whose curve peaks twice, when the edge's
    blur reaches it from either side of focus.
  - *agreement*: the share of the 5 × 5 neighbourhood whose own peak lies within one frame of
    the aggregated one.
  - *locality* ``exp(−δ² / (2 (ℓ·s_w)²))``, ``ℓ = locality``: ``δ`` is the distance from the
    pixel to the centroid of the focus energy in its window at the peak frame
    (:func:`evidence_offset`; the largest over the 5 × 5 neighbourhood the median reads).
    Beside a strong texture, a weakly textured pixel's window is filled by its neighbour's
    energy, and the peak says where the neighbour is in focus; where texture edges are
    depth edges, that is another depth.

  A pixel whose 5 × 5 neighbourhood of raw peaks is spread by more than ``max_spread`` frames
  (interquartile range / 1.349, the standard deviation of a normal distribution) straddles a
  depth edge: which side it belongs to is not decided by its data, and its confidence is 0.

The ``*_reference`` functions are the plain NumPy definitions; :func:`focus_measure` is the
OpenCV implementation the pipeline uses, tested against them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from kernels.lazy_import import LazyModule
from kernels.noise import NoiseModel
from kernels.scale_space import gaussian_kernel

cv2 = LazyModule("cv2")  # imported on first use: most commands never call it

FloatArray = NDArray[np.float32]

MEASURES = ("sml", "tenengrad", "variance")
FITS = ("gaussian", "parabolic")


@dataclass(frozen=True)
class FocusParams:
    """Parameters of depth from focus (defaults tuned on rendered stacks, see README)."""

    measure: str = "sml"
    window_sigma: float = 1.2
    fit: str = "gaussian"
    fit_points: int = 5
    narrow_ratio: float = 0.4
    median_passes: int = 2
    noise_weight: float = 1.0
    peak_separation: int = 3
    max_spread: float = 2.0
    locality: float = 0.8
    scales: int = 1
    min_confidence: float = 0.1

    def __post_init__(self) -> None:
        if self.measure not in MEASURES:
            raise ValueError(f"measure must be one of {', '.join(MEASURES)}, got "
                             f"{self.measure!r}")
        if self.fit not in FITS:
            raise ValueError(f"fit must be one of {', '.join(FITS)}, got {self.fit!r}")
        if not self.window_sigma >= 0:
            raise ValueError(f"window_sigma must be >= 0, got {self.window_sigma}")
        if self.median_passes < 0:
            raise ValueError(f"median_passes must be >= 0, got {self.median_passes}")
        if self.fit_points not in (3, 5):
            raise ValueError(f"fit_points must be 3 or 5, got {self.fit_points}")
        if not (0 <= self.narrow_ratio <= 1):
            raise ValueError(f"narrow_ratio must be in [0, 1], got {self.narrow_ratio}")
        if self.peak_separation < 1:
            raise ValueError(f"peak_separation must be >= 1 frame, got {self.peak_separation}")
        if not self.max_spread > 0:
            raise ValueError(f"max_spread must be > 0 frames, got {self.max_spread}")
        if not self.locality >= 0:
            raise ValueError(f"locality must be >= 0 (0: off), got {self.locality}")
        if self.scales < 1:
            raise ValueError(f"scales must be >= 1, got {self.scales}")
        if not (0 <= self.min_confidence < 1):
            raise ValueError(f"min_confidence must be in [0, 1), got {self.min_confidence}")

    @property
    def window_sigmas(self) -> tuple[float, ...]:
        """The windows tried, finest first: ``window_sigma`` doubled ``scales − 1`` times."""
        return tuple(self.window_sigma * 2.0**k for k in range(self.scales))

    @property
    def window_radius(self) -> int:
        """Radius of the largest window."""
        return window_radius(self.window_sigmas[-1])


def window_radius(sigma: float) -> int:
    """Radius of the sampled Gaussian window (cut at 3σ); 0 for no window."""
    return 0 if sigma == 0 else max(1, math.ceil(3.0 * sigma))


def halo(params: FocusParams) -> int:
    """Pixels a tile must read beyond its edge: the 3×3 stencil, the window, the 5 × 5
    medians, and the 5 × 5 boxes of the spread and of the agreement, which read raw peaks
    around the medians."""
    return 1 + params.window_radius + 2 * params.median_passes + 2


# --- plain NumPy definitions ---------------------------------------------------------------


def _shifted(p: NDArray, dy: int, dx: int, h: int, w: int) -> NDArray:
    """``I(y + dy, x + dx)`` from an image padded by one pixel."""
    return p[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]


def window_kernel(sigma: float) -> NDArray[np.float64]:
    """The 1-D window: a sampled Gaussian of spread ``sigma`` cut at ``3σ``, sum 1."""
    return gaussian_kernel(sigma, 3.0)


def window_mean_reference(x: NDArray, sigma: float) -> NDArray[np.float64]:
    """Gaussian-weighted mean over the window, half-sample symmetric edges."""
    x = np.asarray(x, np.float64)
    k = window_kernel(sigma)
    r = (len(k) - 1) // 2
    if r == 0:
        return x.copy()
    h, w = x.shape
    p = np.pad(x, r, mode="symmetric")
    out = np.zeros((h, w))
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            out += k[dy] * k[dx] * p[dy : dy + h, dx : dx + w]
    return out


def pointwise_measure_reference(image: NDArray, measure: str) -> NDArray[np.float64]:
    """The per-pixel quantity a measure averages over its window."""
    img = np.asarray(image, np.float64)
    h, w = img.shape
    p = np.pad(img, 1, mode="symmetric")
    if measure == "sml":
        c = _shifted(p, 0, 0, h, w)
        return (np.abs(2 * c - _shifted(p, 0, -1, h, w) - _shifted(p, 0, 1, h, w))
                + np.abs(2 * c - _shifted(p, -1, 0, h, w) - _shifted(p, 1, 0, h, w)))
    if measure == "tenengrad":
        gx = np.zeros((h, w))
        gy = np.zeros((h, w))
        for d, wgt in ((-1, 1.0), (0, 2.0), (1, 1.0)):
            gx += wgt * (_shifted(p, d, 1, h, w) - _shifted(p, d, -1, h, w))
            gy += wgt * (_shifted(p, 1, d, h, w) - _shifted(p, -1, d, h, w))
        return gx * gx + gy * gy
    raise ValueError(f"{measure!r} has no pointwise form")


def focus_measure_reference(image: NDArray, measure: str, sigma: float) -> NDArray[np.float64]:
    """One frame's focus map by the definitions of the module docstring."""
    if measure == "variance":
        img = np.asarray(image, np.float64)
        mean = window_mean_reference(img, sigma)
        return np.maximum(window_mean_reference(img * img, sigma) - mean * mean, 0.0)
    return window_mean_reference(pointwise_measure_reference(image, measure), sigma)


# --- OpenCV implementation ------------------------------------------------------------------
# Edges are cv2.BORDER_REFLECT: half-sample symmetric, like np.pad(mode="symmetric").

_D2 = np.array([[1.0, -2.0, 1.0]], np.float32)


def _window(x: FloatArray, sigma: float) -> FloatArray:
    k = window_kernel(sigma).astype(np.float32)
    if len(k) == 1:
        return x
    return _separable(x, k, k)


def _separable(x: FloatArray, kx: NDArray, ky: NDArray) -> FloatArray:
    """``kx`` along x, then ``ky`` along y."""
    return cv2.sepFilter2D(x, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_REFLECT)


def focus_measure(image: NDArray, measure: str, sigma: float) -> FloatArray:
    """One frame's focus map (float32), equal to :func:`focus_measure_reference`."""
    img = np.ascontiguousarray(image, dtype=np.float32)
    if measure == "sml":
        dxx = cv2.filter2D(img, cv2.CV_32F, _D2, borderType=cv2.BORDER_REFLECT)
        dyy = cv2.filter2D(img, cv2.CV_32F, _D2.T, borderType=cv2.BORDER_REFLECT)
        return _window(cv2.add(cv2.absdiff(dxx, 0), cv2.absdiff(dyy, 0)), sigma)
    if measure == "tenengrad":
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT)
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT)
        return _window(cv2.add(cv2.multiply(gx, gx), cv2.multiply(gy, gy)), sigma)
    if measure == "variance":
        mean = _window(img, sigma)
        return np.maximum(_window(img * img, sigma) - mean * mean, 0.0)
    raise ValueError(f"unknown focus measure {measure!r} (known: {', '.join(MEASURES)})")


def focus_volume(frames: NDArray, measure: str, sigma: float) -> FloatArray:
    """``(N, H, W)`` focus maps of every frame of a stack."""
    frames = np.asarray(frames)
    out = np.empty(frames.shape, np.float32)
    for k in range(frames.shape[0]):
        out[k] = focus_measure(frames[k], measure, sigma)
    return out


def noise_response(measure: str, sigma: float,
                   noise_sigma: float | NDArray) -> float | NDArray[np.float64]:
    """Mean response of a measure to white noise of standard deviation ``noise_sigma`` (a
    number, or one per pixel).

    From the stencils: ``E|N(0, s²)| = s·√(2/π)``; SML sums two terms with ``s² = 6σ²``;
    Tenengrad's two Sobel outputs have variance ``12σ²`` each; a window's variance of noise is
    ``σ²·(1 − Σw²)`` for window weights ``w``.
    """
    var = np.square(np.asarray(noise_sigma, dtype=np.float64))
    if measure == "sml":
        return 2.0 * np.sqrt(6.0 * var) * np.sqrt(2.0 / np.pi)
    if measure == "tenengrad":
        return 24.0 * var
    if measure == "variance":
        return var * (1.0 - float(np.sum(window_kernel(sigma) ** 2)) ** 2)
    raise ValueError(f"unknown focus measure {measure!r}")


# --- the peak of the focus curve ------------------------------------------------------------


@dataclass(frozen=True)
class FocusPeak:
    """Per-pixel results: peak position in the sweep coordinate, its fractional frame index,
    the argmax frame and the confidence."""

    position: NDArray[np.float64]
    index: NDArray[np.float64]
    argmax: NDArray[np.intp]
    confidence: NDArray[np.float64]


def _det3(a: NDArray, b: NDArray, c: NDArray, d: NDArray, e: NDArray, f: NDArray,
          g: NDArray, h: NDArray, i: NDArray) -> NDArray:
    """``det [[a, b, c], [d, e, f], [g, h, i]]`` element-wise."""
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def _vertex_lsq(x: NDArray, y: NDArray) -> NDArray[np.float64]:
    """Vertex of the least-squares parabola ``y = a + b·x + c·x²`` through the points
    ``(x[m], y[m])`` (axis 0), per pixel; NaN where the fit has no maximum."""
    x2 = x * x
    s0 = np.full(x.shape[1:], float(x.shape[0]))
    s1, s2, s3, s4 = x.sum(0), x2.sum(0), (x2 * x).sum(0), (x2 * x2).sum(0)
    t0, t1, t2 = y.sum(0), (y * x).sum(0), (y * x2).sum(0)
    # Cramer's rule on the normal equations [[s0 s1 s2] [s1 s2 s3] [s2 s3 s4]]·(a b c) = t
    det_b = _det3(s0, t0, s2, s1, t1, s3, s2, t2, s4)
    det_c = _det3(s0, s1, t0, s1, s2, t1, s2, s3, t2)
    with np.errstate(invalid="ignore", divide="ignore"):
        # vertex −b/(2c) = −det_b/(2·det_c); a maximum needs c < 0 (det > 0 for distinct x)
        return np.where(det_c < 0, -det_b / (2.0 * det_c), np.nan)


def focus_peak(
    volume: NDArray,
    positions: NDArray,
    params: FocusParams,
    noise_sigma: float | NDArray = 0.0,
) -> FocusPeak:
    """The sub-frame peak of the focus curve at every pixel of an ``(N, H, W)`` volume.

    ``positions`` are the frames' sweep coordinates (monotonic, any spacing);
    ``noise_sigma`` is the sensor noise, one value or one per pixel. The fit uses
    ``params.fit_points`` frames around the argmax, shifted inward at the ends of the sweep;
    the vertex is kept within the argmax's neighbours.
    """
    vol = np.asarray(volume, dtype=np.float64)
    x = np.asarray(positions, dtype=np.float64)
    n = vol.shape[0]
    k0 = np.argmax(vol, axis=0)
    f0 = np.take_along_axis(vol, k0[None], 0)[0]
    floor = noise_response(params.measure, params.window_sigma, noise_sigma)

    if n >= 3:
        vertex, outer = _fit_vertex(vol, x, k0, f0, 1, params.fit)
        if params.fit_points == 5 and n >= 5:
            wide, outer = _fit_vertex(vol, x, k0, f0, 2, params.fit)
            vertex = np.where(outer >= params.narrow_ratio * f0, wide, vertex)
        lo = x[np.maximum(k0 - 1, 0)]
        hi = x[np.minimum(k0 + 1, n - 1)]
        lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
        position = np.where(np.isfinite(vertex), np.clip(vertex, lo, hi), x[k0])
    else:
        position = x[k0]

    index = _to_index(position, x)
    base = np.mean(vol, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        prominence = (f0 - base - params.noise_weight * floor) / f0
        uniqueness = 1.0 - second_peak(vol, k0, params.peak_separation) / f0
    prominence = np.clip(np.nan_to_num(prominence), 0.0, 1.0)
    prominence = np.where((k0 == 0) | (k0 == n - 1), 0.5 * prominence, prominence)
    conf = prominence * np.clip(np.nan_to_num(uniqueness), 0.0, 1.0)
    return FocusPeak(position, index, k0, conf)


def _fit_vertex(vol: NDArray, x: NDArray, k0: NDArray, f0: NDArray, half: int,
                fit: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The least-squares vertex through the ``2·half + 1`` frames around the argmax (shifted
    inward at the ends of the sweep), and the smaller of the curve's two outermost values
    in that window."""
    n = vol.shape[0]
    start = np.clip(k0 - half, 0, n - (2 * half + 1))
    idx = start[None] + np.arange(2 * half + 1).reshape(-1, *([1] * k0.ndim))
    y = np.take_along_axis(vol, idx, 0)
    outer = np.minimum(y[0], y[-1])
    if fit == "gaussian":
        y = np.log(np.maximum(y, 1e-12 * np.maximum(f0, 1e-30)))
    x0 = x[k0]
    xs = x[idx] - x0[None]
    scale = np.max(np.abs(xs), axis=0)
    return _vertex_lsq(xs / scale, y) * scale + x0, outer


def second_peak(volume: NDArray, argmax: NDArray, separation: int) -> NDArray[np.float64]:
    """Per pixel, the curve's largest value more than ``separation`` frames from ``argmax``
    (0 where no frame is that far)."""
    out = np.zeros(argmax.shape, np.float64)
    for k in range(volume.shape[0]):
        far = np.abs(argmax - k) > separation
        np.maximum(out, np.where(far, volume[k], 0.0), out=out)
    return out


def _to_index(position: NDArray, x: NDArray) -> NDArray[np.float64]:
    """Fractional frame index of a sweep coordinate (piecewise linear between frames)."""
    order = np.arange(len(x), dtype=np.float64)
    if x[-1] < x[0]:
        x, order = x[::-1], order[::-1]
    return np.interp(position, x, order)


def window_spread(index: NDArray) -> NDArray[np.float64]:
    """Robust spread of each 5 × 5 neighbourhood: its interquartile range / 1.349 (the
    standard deviation of a normal distribution). Edges replicate."""
    p = np.pad(np.asarray(index, np.float64), 2, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(p, (5, 5)).reshape(*index.shape, 25)
    # the quartiles of 25 values are the 7th and 19th smallest
    q = np.partition(windows, (6, 18), axis=-1)
    return (q[..., 18] - q[..., 6]) / 1.349


def aggregate_peaks(peak: FocusPeak, positions: NDArray, params: FocusParams) -> FocusPeak:
    """Median-filter the peak index (``median_passes`` 5 × 5 passes), weigh the confidence by
    agreement (the share of the 5 × 5 neighbourhood within one frame of the result), and
    refuse pixels whose neighbourhood is spread by more than ``max_spread`` frames.

    Edges replicate (OpenCV's median rule), so a tile with :func:`halo` equals the whole image.
    """
    x = np.asarray(positions, dtype=np.float64)
    raw = peak.index.astype(np.float32)
    straddles = window_spread(raw) > params.max_spread
    if params.median_passes == 0:
        return FocusPeak(peak.position, peak.index, peak.argmax,
                         np.where(straddles, 0.0, peak.confidence))
    index = raw
    for _ in range(params.median_passes):
        index = cv2.medianBlur(index, 5)
    near = (np.abs(raw - index) <= 1.0).astype(np.float32)
    agreement = cv2.boxFilter(near, cv2.CV_32F, (5, 5), normalize=True,
                              borderType=cv2.BORDER_REPLICATE)
    index = index.astype(np.float64)
    position = np.interp(index, np.arange(len(x), dtype=np.float64), x)
    conf = np.where(straddles, 0.0, peak.confidence * agreement)
    return FocusPeak(position, index, peak.argmax, conf)


def depth_from_focus(
    frames: NDArray,
    positions: NDArray,
    params: FocusParams,
    noise: float | NoiseModel = 0.0,
) -> FocusPeak:
    """The whole method on one block ``(N, H, W)``: focus volume, peak, aggregation.

    ``noise`` is the sensor noise's standard deviation, or a :class:`~kernels.noise.NoiseModel`
    whose noise grows with the intensity: each pixel's is then taken at its mean over the
    frames, averaged over the measure's window.

    With ``params.scales > 1``, a pixel without a confident peak in the finest window takes
    the result of the next larger window that has one (each twice the last): weak texture
    gets a wider look, and strong texture keeps the finest window's detail.
    """
    result = None
    mean = np.mean(frames, axis=0, dtype=np.float32) if isinstance(noise, NoiseModel) else None
    for sigma in params.window_sigmas:
        level = replace(params, window_sigma=sigma, scales=1)
        volume = focus_volume(frames, level.measure, sigma)
        noise_sigma = noise if mean is None else noise.sigma(_window(mean, sigma))
        raw = focus_peak(volume, positions, level, noise_sigma)
        peak = aggregate_peaks(raw, positions, level)
        if params.locality > 0 and params.measure != "variance" and sigma > 0:
            offset = evidence_offset(frames, raw.argmax, params.measure, sigma)
            # the median reads raw peaks up to 2 px away: each pixel takes its neighbours' worst
            offset = cv2.dilate(offset, np.ones((5, 5), np.uint8),
                                borderType=cv2.BORDER_REPLICATE)
            factor = np.exp(-0.5 * (offset / (params.locality * sigma)) ** 2)
            peak = FocusPeak(peak.position, peak.index, peak.argmax, peak.confidence * factor)
        if result is None:
            result = peak
            continue
        take = (result.confidence < params.min_confidence) & (
            peak.confidence >= params.min_confidence)
        result = FocusPeak(*(np.where(take, new, old) for new, old in (
            (peak.position, result.position), (peak.index, result.index),
            (peak.argmax, result.argmax), (peak.confidence, result.confidence))))
    return result


def evidence_offset(frames: NDArray, argmax: NDArray, measure: str,
                    sigma: float) -> NDArray[np.float32]:
    """Distance (px) from each pixel to the centroid of the focus energy in its window, in
    the frame of its peak: ``|Σ w(q − p)·m(q)| / Σ w(q − p)·m(q)`` over the window ``w``, with
    ``m`` the measure's pointwise quantity. Near a strong texture beside a weak one, the
    weak side's window is filled by the strong side's energy, and its peak says where the
    strong side is in focus: the centroid then lies off the pixel."""
    k = window_kernel(sigma).astype(np.float32)
    r = (len(k) - 1) // 2
    moment = (np.arange(-r, r + 1) * k).astype(np.float32)
    dx = np.zeros(argmax.shape, np.float32)
    dy = np.zeros(argmax.shape, np.float32)
    for i in range(frames.shape[0]):
        here = argmax == i
        if not here.any():
            continue
        m = focus_measure(frames[i], measure, 0.0)
        total = np.maximum(_separable(m, k, k), 1e-30)
        dx[here] = (_separable(m, moment, k) / total)[here]
        dy[here] = (_separable(m, k, moment) / total)[here]
    return np.hypot(dx, dy)


def argmax_index(frames: NDArray, sigma: float = 0.0, measure: str = "sml") -> NDArray[np.intp]:
    """The frame of largest focus measure per pixel, no interpolation."""
    return np.argmax(focus_volume(frames, measure, sigma), axis=0)


def laplacian_argmax(frames: NDArray, radius: int = 2) -> NDArray[np.intp]:
    """The plain baseline of the benchmarks: per pixel, the frame whose absolute 3 × 3
    Laplacian, averaged over a ``(2R+1)²`` box, is largest. No sub-frame fit, no filtering."""
    k = 2 * radius + 1
    best = None
    index = np.zeros(np.asarray(frames).shape[1:], np.intp)
    for i, frame in enumerate(frames):
        lap = np.abs(cv2.Laplacian(np.float32(frame), cv2.CV_32F, ksize=1,
                                   borderType=cv2.BORDER_REFLECT))
        f = cv2.boxFilter(lap, cv2.CV_32F, (k, k), normalize=True, borderType=cv2.BORDER_REFLECT)
        if best is None:
            best = f
        else:
            better = f > best
            index[better] = i
            best = np.where(better, f, best)
    return index
