"""Structured-light depth from defocus (Lertrusdachakul et al. 2010, seed 002): the NumPy
specification.

A projector casts stripes; the camera looks along the projector's axis (the beam splitter of
§3.2, Fig. 2), so a stripe stays where it is in the image at any depth and only its blur
changes with depth (Eq. 13-14: ``I = I0 ∗ h(e, u)``). Per frame:

1. **Normalisation** (§4.1): ``(I − dark) / (flat − dark)`` removes the albedo and the ambient
   light, leaving the blurred pattern in [0, 1]; where ``flat − dark`` is below a floor the
   pattern does not reach (NaN). ``along`` pixels are averaged along each stripe (the seed's
   smoothing, here one-dimensional so that it does not blur the profile).
2. **Profiles** (§4.2): per row (vertical stripes; columns for horizontal ones) and per stripe,
   the samples within ``window`` periods of the stripe's centre.
3. **Location** (§4.3): the absolute peak, the two half-level edges to sub-pixel precision by
   linear interpolation, and the seed's contrast criterion ``(max − min)/(max + min)``.
4. **Gaussian PSF fit** (§4.4, Eq. 15-16): the stripe is a box of the known width
   ``duty·period``; its image is the box convolved with a Gaussian of unknown ``σ``, averaged
   over each pixel, plus the neighbouring stripes of the periodic pattern whose tails reach the
   window. Closed form, per edge ``e`` and pixel ``[u, u + 1]`` (``Φ``, ``φ``: the normal
   cumulative and density):

       E = clamp(u + 1 − e, 0, 1) + σ·(H((u + 1 − e)/σ) − H((u − e)/σ)),
       H(t) = φ(t) − |t|·Φ(−|t|)        (``σ·G`` with ``G' = Φ``, less its ramp)

   The profile model is ``b + c·Σ_edges ±E`` with unknown base ``b``, amplitude ``c``, centre
   shift ``μ`` and ``σ``, fitted by Levenberg–Marquardt from the located edges. Each fit has a
   residual (RMS) and the standard error of ``σ`` from the Jacobian, which gives its confidence.
5. **Weighted overlapping-pixel fusion** (§4.5): the seed spreads each stripe's depth over a
   1×3 mask, highest at the centre, and averages overlapping pixels of the shifted patterns.
   Here each stripe edge's blur is spread with a tent, at least as wide as the largest gap
   between the stripe edges of all phases, so that every pixel the pattern reaches gets a
   value, and each edge's weight is its fit confidence.

Depth then comes from the fused ``σ`` through the calibration curve of
:func:`kernels.optics.calibrate_blur_depth` (§4.6).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy
from numpy.typing import ArrayLike, NDArray

from kernels.optics import BlurDepthCurve

ORIENTATIONS = ("vertical", "horizontal")
PARAMETERS = ("base", "amplitude", "shift", "sigma")  # the fit's unknowns, in this order
TAIL = 6.0  # |t| beyond which an edge is a step: H(6) < 2e-10
LAMBDA_START, LAMBDA_MAX = 1e-3, 1e6  # Levenberg–Marquardt damping


@dataclass(frozen=True)
class StripePattern:
    """Stripes of ``period_px`` and ``duty`` as the camera sees them (CONTRACT §5).

    ``vertical`` stripes vary along x (profiles are rows), ``horizontal`` along y. The stripes of
    a frame with phase ``φ`` are lit on ``[φ + kP, φ + kP + duty·P]``, pixel ``x`` covering
    ``[x − ½, x + ½]``; :func:`observed_centre0` finds where they really are.
    """

    period_px: float
    duty: float = 0.5
    orientation: str = "vertical"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_px) and self.period_px >= 3.0):
            raise ValueError(f"period_px must be at least 3 px, got {self.period_px!r}")
        if not (0.0 < self.duty < 1.0):
            raise ValueError(f"duty must lie in (0, 1), got {self.duty!r}")
        if self.orientation not in ORIENTATIONS:
            raise ValueError(f"orientation must be one of {ORIENTATIONS}, "
                             f"got {self.orientation!r}")

    @property
    def width_px(self) -> float:
        """The lit width of a stripe, ``duty·period``."""
        return self.duty * self.period_px


@dataclass(frozen=True)
class FitParams:
    """Parameters of the profile analysis and the fit.

    ``window``: half-width of a profile in periods (at least 3 px); ``along``: pixels averaged
    along a stripe (odd); ``max_iterations`` and ``tolerance`` (px: an accepted step moving
    ``σ`` and the centre by less ends the fit); ``sigma_min`` (px) and ``sigma_max`` (periods):
    the range of ``σ``; ``min_contrast``: the seed's contrast criterion; ``sigma_scale`` (px): the
    standard error of ``σ`` at which a fit's confidence is ½; ``tent``: the fusion tent's
    half-width in periods (widened where the stripe edges of all frames leave a larger gap);
    ``outlier``: how many standard errors from the fused median an edge's ``σ`` may lie and
    still count.
    """

    window: float = 0.5
    along: int = 5
    max_iterations: int = 30
    tolerance: float = 1e-4
    sigma_min: float = 0.1
    sigma_max: float = 0.35
    min_contrast: float = 0.05
    sigma_scale: float = 0.05
    tent: float = 0.5
    outlier: float = 4.0

    def __post_init__(self) -> None:
        checks = {
            "window": self.window > 0, "along": self.along >= 1 and self.along % 2 == 1,
            "max_iterations": self.max_iterations >= 1, "tolerance": self.tolerance > 0,
            "sigma_min": self.sigma_min > 0, "sigma_max": self.sigma_max > 0,
            "min_contrast": 0 <= self.min_contrast < 1, "sigma_scale": self.sigma_scale > 0,
            "tent": self.tent > 0, "outlier": self.outlier > 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"{name} is out of range: {getattr(self, name)!r}")

    def half_window(self, pattern: StripePattern) -> float:
        return max(self.window * pattern.period_px, 3.0)

    def sigma_bounds(self, pattern: StripePattern) -> tuple[float, float]:
        hi = self.sigma_max * pattern.period_px
        if hi <= self.sigma_min:
            raise ValueError(f"sigma_max ({hi:g} px) must exceed sigma_min ({self.sigma_min:g})")
        return self.sigma_min, hi

    def max_samples(self, pattern: StripePattern) -> int:
        """Most pixels a profile can hold: the integers in ``[m − h, m + h]``."""
        return int(math.floor(2 * self.half_window(pattern))) + 1

    def tent_reach(self, pattern: StripePattern) -> float:
        """The widest the fusion tent can be: ``tent`` periods, or the largest gap between the
        edges of one frame's stripes."""
        return max(self.tent, pattern.duty, 1.0 - pattern.duty) * pattern.period_px

    def neighbours(self, pattern: StripePattern) -> int:
        """Stripes on each side whose edges can reach a profile (within ``TAIL·σ_max``)."""
        reach = (self.half_window(pattern) + 0.5 * pattern.width_px
                 + TAIL * self.sigma_bounds(pattern)[1] + 1.0)
        return int(math.ceil(reach / pattern.period_px))


def halo(pattern: StripePattern, params: FitParams) -> int:
    """Pixels a tile must borrow on each side so that its interior equals the whole image's.

    A pixel takes values from stripe edges up to the tent's reach away; their stripe's centre
    lies half a stripe width further, and its profile reaches ``half_window`` beyond that.
    Along the stripes the averaging reaches ``(along − 1)/2``.
    """
    across = (params.tent_reach(pattern) + 0.5 * pattern.width_px
              + params.half_window(pattern) + 1.0)
    return int(math.ceil(max(across, (params.along - 1) / 2)))


# ---------------------------------------------------------------------------------------------
# Frames → normalised profiles


def reach_floor(flat: ArrayLike, dark: ArrayLike | None = None, fraction: float = 0.05) -> float:
    """The ``flat − dark`` level below which the pattern counts as not reaching a pixel:
    ``fraction`` of its 99th percentile (compute it once per image, not per tile)."""
    light = np.asarray(flat, np.float64) - (0.0 if dark is None else np.asarray(dark, np.float64))
    return float(fraction * np.nanpercentile(light, 99))


def equally_spaced(centres0: Sequence[float], period_px: float, tol: float = 0.02) -> bool:
    """Whether stripe centres split the period into equal parts (within ``tol`` periods)."""
    if len(centres0) < 2:
        return False
    phase = np.sort(np.mod(np.asarray(centres0, np.float64), period_px))
    gaps = np.diff(np.append(phase, phase[0] + period_px))
    return bool(np.all(np.abs(gaps - period_px / len(phase)) <= tol * period_px))


def normalise(frames: ArrayLike, flat: ArrayLike | None = None, dark: ArrayLike | None = None,
              floor: float = 0.0) -> NDArray[np.float32]:
    """``(I − dark)/(flat − dark)`` (§4.1): the blurred pattern, free of albedo and ambient light.

    NaN where ``flat − dark <= floor`` (the pattern does not reach). Without ``flat`` only the
    dark frame is taken off, and each fit's base and amplitude absorb a slowly varying albedo.
    """
    f = np.asarray(frames, np.float32)
    d = np.float32(0.0) if dark is None else np.asarray(dark, np.float32)
    if flat is None:
        return (f - d).astype(np.float32)
    light = np.asarray(flat, np.float32) - d
    reached = light > floor
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (f - d) / np.where(reached, light, np.float32(1.0))
    return np.where(reached, out, np.float32(np.nan)).astype(np.float32)


def flat_from_phases(frames: ArrayLike, centres0: Sequence[float], pattern: StripePattern,
                     dark: ArrayLike | None = None) -> NDArray[np.float32] | None:
    """A stand-in flat frame when none was taken: ``dark + mean(I − dark)/duty``. The mean of
    equally shifted frames is the albedo times the duty: their pattern terms cancel, but for
    the harmonics that are multiples of the number of shifts (none for 4 shifts at duty ½)."""
    if not equally_spaced(centres0, pattern.period_px):
        return None
    d = np.float32(0.0) if dark is None else np.asarray(dark, np.float32)
    light = np.mean(np.asarray(frames, np.float32) - d, axis=0) / np.float32(pattern.duty)
    return (light + d).astype(np.float32)


def period_mean(image: ArrayLike, pattern: StripePattern) -> float:
    """Mean of an oriented image over the most whole periods its columns hold (NaN skipped).

    A blurred stripe pattern of duty ``δ`` averages to ``b + c·δ`` over whole periods whatever
    its blur; a column count ``round(kP)`` is off a whole number of periods by at most ½ px.
    """
    img = np.asarray(image, np.float64)
    k = int(math.floor((img.shape[1] + 0.5) / pattern.period_px))
    cols = int(round(k * pattern.period_px)) if k >= 1 else img.shape[1]
    return float(np.nanmean(img[:, : min(cols, img.shape[1])]))


def scene_levels(mean: float, pattern: StripePattern, flat: bool, dark: bool
                 ) -> tuple[float, float] | None:
    """Base and amplitude ``(b, c)`` of a normalised scene frame whose :func:`period_mean` is
    ``mean``, or ``None`` when they cannot be known (each fit then finds its own).

    With a flat and a dark frame, ``(0, 1)``. With a flat alone, the ambient light stays in:
    ``I/flat = (A + L·p)/(A + L)``, so ``b + c = 1`` and ``b + c·δ = mean``.
    """
    if flat and dark:
        return 0.0, 1.0
    if flat:
        c = (1.0 - mean) / (1.0 - pattern.duty)
        return 1.0 - c, c
    return None


def calibration_levels(mean: float, pattern: StripePattern,
                       ambient_ratio: float = 0.0) -> tuple[float, float]:
    """``(b, c)`` of a calibration frame of a uniform target from its :func:`period_mean`.

    The target's own flat is not known, but its albedo is uniform, so ``b`` and ``c`` are
    constants with ``b = ρ·c``: ``ρ = A/L`` is the ambient-to-projector ratio of the rig
    (:func:`ambient_ratio`), and ``mean = c·(ρ + δ)``.
    """
    c = mean / (ambient_ratio + pattern.duty)
    return ambient_ratio * c, c


def ambient_ratio(flat: ArrayLike | None, dark: ArrayLike | None,
                  levels: tuple[float, float] | None = None) -> float:
    """``A/L``, ambient over projector light: the median of ``dark/(flat − dark)``, or ``b/c``
    of a flat-normalised scene without a dark frame; 0 when neither is known."""
    if flat is not None and dark is not None:
        light = np.asarray(flat, np.float64) - np.asarray(dark, np.float64)
        ok = light > 0.05 * np.nanpercentile(light, 99)
        return float(np.median(np.asarray(dark, np.float64)[ok] / light[ok]))
    if levels is not None and levels[1] > 0:
        return float(levels[0] / levels[1])
    return 0.0


def average_along(image: NDArray, along: int) -> NDArray[np.float32]:
    """Mean of the valid pixels within ``(along − 1)/2`` rows (axis 0), truncated at the edges."""
    img = np.asarray(image, np.float32)
    if along == 1:
        return img.copy()
    ok = np.isfinite(img)
    total = scipy.ndimage.uniform_filter1d(np.where(ok, img, 0.0).astype(np.float64), along, axis=0,
                                     mode="constant")
    count = scipy.ndimage.uniform_filter1d(ok.astype(np.float64), along, axis=0, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        out = total / count
    return np.where(count > 0.5 / along, out, np.nan).astype(np.float32)


def nominal_centre0(phase_px: float, pattern: StripePattern) -> float:
    """Centre of stripe 0 for a frame shifted by ``phase_px``: ``φ + duty·P/2``."""
    return float(phase_px) + 0.5 * pattern.width_px


def observed_centre0(image: ArrayLike, centre0: float, pattern: StripePattern,
                     x0: int = 0) -> float:
    """Where stripe 0's centre really is, from the phase of the pattern's fundamental.

    ``image`` is oriented (stripes vary along axis 1) and starts at column ``x0``. The
    fundamental of stripes centred at ``c + kP`` is ``∝ cos(2π(x − c)/P)``, so
    ``c = −arg Σ (I − Ī) e^{−2πix/P} · P/2π``; the answer is the periodic copy of ``c`` nearest
    ``centre0``. A frame without visible stripes keeps ``centre0``.
    """
    img = np.asarray(image, np.float64)
    ok = np.isfinite(img)
    if ok.sum() < 2 * pattern.period_px:
        return float(centre0)
    x = x0 + np.broadcast_to(np.arange(img.shape[1]), img.shape)
    v = img[ok] - img[ok].mean()
    z = np.sum(v * np.exp(-2j * np.pi * x[ok] / pattern.period_px))
    if abs(z) < 0.05 * np.sum(np.abs(v)):
        return float(centre0)
    c = -np.angle(z) * pattern.period_px / (2 * np.pi)
    p = pattern.period_px
    return float(centre0 + ((c - centre0 + 0.5 * p) % p - 0.5 * p))


@dataclass(frozen=True)
class StripeWindows:
    """Where each stripe's profile lies in a tile of ``width`` columns starting at ``x0``.

    Stripe ``j`` (pattern index ``first + j``) has its nominal centre at ``centre[j]`` (image
    column); its samples are the tile columns ``start[j] .. start[j] + count[j] − 1``, sample
    ``i`` lying ``i − frac[j]`` px from the centre. Computed once in float64 and shared by every
    backend, so that they all read the same pixels.
    """

    first: int
    centre: NDArray[np.float64]
    start: NDArray[np.int32]
    count: NDArray[np.int32]
    frac: NDArray[np.float64]

    @property
    def n(self) -> int:
        return len(self.centre)


def stripe_windows(width: int, centre0: float, pattern: StripePattern, params: FitParams,
                   x0: int = 0) -> StripeWindows:
    """The stripes whose fusion tent can reach columns ``x0 .. x0 + width − 1``, and their
    profile windows (the integers within ``half_window`` of the centre, inside the tile)."""
    p = pattern.period_px
    reach = params.tent_reach(pattern) + 0.5 * pattern.width_px + 1.0
    first = math.ceil((x0 - reach - centre0) / p)
    last = math.floor((x0 + width - 1 + reach - centre0) / p)
    k = np.arange(first, max(last, first - 1) + 1)
    centre = centre0 + k * p
    h = params.half_window(pattern)
    lo = np.maximum(np.ceil(centre - h).astype(np.int64) - x0, 0)
    hi = np.minimum(np.floor(centre + h).astype(np.int64) - x0, width - 1)
    count = np.maximum(hi - lo + 1, 0)
    return StripeWindows(int(first), centre, lo.astype(np.int32), count.astype(np.int32),
                         centre - x0 - lo)


# ---------------------------------------------------------------------------------------------
# The stripe model (Eq. 15-16, pixel-averaged) and its Jacobian


def _phi(t: NDArray) -> NDArray:
    return np.exp(-0.5 * t * t) / math.sqrt(2 * math.pi)


def _ramp_free_integral(t: NDArray) -> NDArray:
    """``H(t) = G(t) − max(t, 0) = φ(t) − |t|Φ(−|t|)``, ``G(t) = tΦ(t) + φ(t)``: even, ≥ 0."""
    a = np.abs(t)
    return _phi(t) - a * scipy.special.ndtr(-a)


def pattern_edges(pattern: StripePattern, neighbours: int) -> tuple[NDArray, NDArray, NDArray]:
    """Nominal edge positions (relative to the stripe's centre) of a stripe and its
    ``neighbours`` on each side, their signs (+1 rising, −1 falling) and sides (0: left of
    the centre, blurred by ``σ_left``; 1: right, ``σ_right``)."""
    k = np.arange(-neighbours, neighbours + 1) * pattern.period_px
    half = 0.5 * pattern.width_px
    edges = np.concatenate([k - half, k + half])
    signs = np.concatenate([np.ones(len(k)), -np.ones(len(k))])
    return edges, signs, (edges > 0).astype(np.int64)


def stripe_profile(offsets: ArrayLike, shift: ArrayLike, sigma_left: ArrayLike,
                   sigma_right: ArrayLike, pattern: StripePattern,
                   neighbours: int) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """``S`` at pixels ``offsets`` px from the nominal centre and ``∂S/∂(shift, σ_l, σ_r)``.

    ``S`` is the box pattern shifted by ``shift``, convolved with a unit-area Gaussian (Eq. 16)
    and averaged over each pixel; the edges left of the stripe's centre have spread ``σ_l``,
    those right of it ``σ_r`` (each edge measures the blur where it lies, so a depth step
    between a stripe's edges does not spoil its fit). ``offsets`` ``(..., L)``, the rest
    ``(...)``. With ``u`` a pixel's lower end less the edge and ``t = u/σ``:
    ``∂E/∂e = −(Φ(t₊) − Φ(t₋))`` and ``∂E/∂σ = φ(t₊) − φ(t₋)``.
    """
    nominal, signs, side = pattern_edges(pattern, neighbours)
    edges = np.asarray(shift, np.float64)[..., None] + nominal
    spreads = np.stack([np.asarray(sigma_left, np.float64),
                        np.asarray(sigma_right, np.float64)], axis=-1)[..., side]
    s = spreads[..., None, :]
    u_lo = np.asarray(offsets, np.float64)[..., :, None] - 0.5 - edges[..., None, :]
    t_lo, t_hi = u_lo / s, (u_lo + 1.0) / s
    e = np.clip(u_lo + 1.0, 0.0, 1.0) + s * (_ramp_free_integral(t_hi) - _ramp_free_integral(t_lo))
    d_edge = -(scipy.special.ndtr(t_hi) - scipy.special.ndtr(t_lo))
    d_sigma = (_phi(t_hi) - _phi(t_lo)) * signs
    return (e @ signs, d_edge @ signs, d_sigma @ (side == 0).astype(np.float64),
            d_sigma @ (side == 1).astype(np.float64))


def profile_model(offsets: ArrayLike, theta: NDArray, pattern: StripePattern,
                  neighbours: int) -> tuple[NDArray, NDArray]:
    """``b + c·S`` for ``theta = (b, c, shift, σ_l, σ_r)`` ``(..., 5)``; Jacobian ``(…, L, 5)``."""
    b, c, shift, sl, sr = (theta[..., k] for k in range(5))
    s, d_shift, d_left, d_right = stripe_profile(offsets, shift, sl, sr, pattern, neighbours)
    c_ = c[..., None]
    jac = np.stack([np.ones_like(s), s, c_ * d_shift, c_ * d_left, c_ * d_right], axis=-1)
    return b[..., None] + c_ * s, jac


# ---------------------------------------------------------------------------------------------
# Location and fit of one profile, batched over profiles


def locate_stripes(values: NDArray, offsets: NDArray, width_px: float) -> dict[str, NDArray]:
    """Absolute peak and sub-pixel half-level edges of each profile (§4.3).

    ``values`` ``(n, L)`` with NaN for missing pixels, ``offsets`` ``(n, L)``. The peak is the
    first largest sample, refined by a parabola through it and its neighbours; the edges are
    the first crossings of ``(max + min)/2`` on each side of the peak, interpolated linearly
    between consecutive valid samples, with their steepness (``slope_left``, ``slope_right``).
    ``centre`` is the edges' midpoint, else one edge ∓ half the stripe width, else the peak.
    """
    n, length = values.shape
    ok = np.isfinite(values)
    filled = np.where(ok, values, -np.inf)
    imax = np.argmax(filled, axis=1)
    rows = np.arange(n)
    vmax = filled[rows, imax]
    vmin = np.where(ok, values, np.inf).min(axis=1)
    with np.errstate(invalid="ignore"):
        level = 0.5 * (vmax + vmin)
    out = {name: np.full(n, np.nan) for name in ("left", "right", "slope_left", "slope_right")}
    for side, step in (("left", -1), ("right", 1)):
        prev = imax.copy()
        found = np.zeros(n, bool)
        for d in range(1, length):
            i = imax + step * d
            inside = (i >= 0) & (i < length) & ~found
            ic = np.clip(i, 0, length - 1)
            v = values[rows, ic]
            valid = inside & ok[rows, ic]
            cross = valid & (v < level)
            vp, op, oi = values[rows, prev], offsets[rows, prev], offsets[rows, ic]
            with np.errstate(invalid="ignore", divide="ignore"):
                at = oi + (level - v) / (vp - v) * (op - oi)
                slope = (vp - v) / np.abs(op - oi)
            out[side] = np.where(cross, at, out[side])
            out[f"slope_{side}"] = np.where(cross, slope, out[f"slope_{side}"])
            found |= cross
            prev = np.where(valid & ~cross, ic, prev)
    im1, ip1 = np.clip(imax - 1, 0, length - 1), np.clip(imax + 1, 0, length - 1)
    has3 = (imax > 0) & (imax < length - 1) & ok[rows, im1] & ok[rows, ip1]
    a, b0, c = values[rows, im1], vmax, values[rows, ip1]
    den = a - 2 * b0 + c
    with np.errstate(invalid="ignore", divide="ignore"):
        delta = np.where(has3 & (den < 0), np.clip(0.5 * (a - c) / den, -0.5, 0.5), 0.0)
    peak = offsets[rows, imax] + delta
    left, right = out["left"], out["right"]
    half = 0.5 * width_px
    centre = np.where(np.isfinite(left) & np.isfinite(right), 0.5 * (left + right),
                      np.where(np.isfinite(left), left + half,
                               np.where(np.isfinite(right), right - half, peak)))
    return {"peak": peak, "left": left, "right": right, "centre": centre,
            "slope_left": out["slope_left"], "slope_right": out["slope_right"],
            "max": vmax, "min": vmin, "samples": ok.sum(axis=1)}


def _cholesky_solve(a: NDArray, b: NDArray) -> tuple[NDArray, NDArray]:
    """Solve ``a x = b`` for symmetric ``a`` ``(n, m, m)`` by Cholesky; ``ok`` False where a
    pivot is not positive (the kernels factor the same way)."""
    n, m = a.shape[0], a.shape[1]
    low = np.zeros_like(a)
    ok = np.ones(n, bool)
    for j in range(m):
        d = a[:, j, j] - np.sum(low[:, j, :j] ** 2, axis=1)
        ok &= d > 0
        low[:, j, j] = np.sqrt(np.where(d > 0, d, 1.0))
        for i in range(j + 1, m):
            dot = np.sum(low[:, i, :j] * low[:, j, :j], axis=1)
            low[:, i, j] = (a[:, i, j] - dot) / low[:, j, j]
    y = np.zeros_like(b)
    for i in range(m):
        y[:, i] = (b[:, i] - np.sum(low[:, i, :i] * y[:, :i], axis=1)) / low[:, i, i]
    x = np.zeros_like(b)
    for i in reversed(range(m)):
        x[:, i] = (y[:, i] - np.sum(low[:, i + 1 :, i] * x[:, i + 1 :], axis=1)) / low[:, i, i]
    return x, ok


@dataclass(frozen=True)
class StripeFits:
    """One Gaussian PSF fit per profile. ``sigma``, ``sigma_se`` (standard error) and
    ``confidence`` are ``(rows, stripes, 2)``: the stripe's left and right edge; ``shift`` (the
    fitted centre less the nominal one, px), ``amplitude``, ``base``, ``residual`` (RMS misfit in
    normalised intensity) and ``iterations`` are ``(rows, stripes)``. float32 (iterations
    int32); confidence in [0, 1], 0 for a profile that was not fitted or an edge whose fit is
    not usable. Columns are the stripes of ``windows``."""

    sigma: NDArray[np.float32]
    sigma_se: NDArray[np.float32]
    confidence: NDArray[np.float32]
    shift: NDArray[np.float32]
    amplitude: NDArray[np.float32]
    base: NDArray[np.float32]
    residual: NDArray[np.float32]
    iterations: NDArray[np.int32]
    windows: StripeWindows


EDGE_FIELDS = ("sigma", "sigma_se", "confidence")
STRIPE_FIELDS = ("shift", "amplitude", "base", "residual")


def _initial(values: NDArray, offsets: NDArray, pattern: StripePattern, params: FitParams,
             sigma_lo: float, sigma_hi: float) -> tuple[NDArray, NDArray]:
    """Starting ``theta`` from :func:`locate_stripes`, and which profiles are worth fitting.

    An edge of height ``c`` blurred by ``σ`` is ``c/(σ√2π)`` steep at its middle; an edge
    without a crossing takes the other's spread, or ``P/8``.
    """
    loc = locate_stripes(values, offsets, pattern.width_px)
    amplitude = loc["max"] - loc["min"]
    spreads = []
    with np.errstate(invalid="ignore", divide="ignore"):
        contrast = amplitude / (np.abs(loc["max"]) + np.abs(loc["min"]))
        for side in ("left", "right"):
            slope = loc[f"slope_{side}"]
            spreads.append(np.where(slope > 0, amplitude / (math.sqrt(2 * math.pi) * slope),
                                    np.nan))
    left, right = spreads
    left, right = (np.where(np.isfinite(left), left, np.where(np.isfinite(right), right,
                                                              pattern.period_px / 8)),
                   np.where(np.isfinite(right), right, np.where(np.isfinite(left), left,
                                                                pattern.period_px / 8)))
    quarter = 0.25 * pattern.period_px
    theta = np.stack([loc["min"], amplitude, np.clip(loc["centre"], -quarter, quarter),
                      np.clip(left, sigma_lo, sigma_hi), np.clip(right, sigma_lo, sigma_hi)],
                     axis=-1)
    fit = (loc["samples"] >= 6) & (amplitude > 0) & (contrast >= params.min_contrast)
    return theta, fit & np.all(np.isfinite(theta), axis=-1)


def fit_profiles(values: NDArray, offsets: NDArray, pattern: StripePattern,
                 params: FitParams, levels: tuple[float, float] | None = None
                 ) -> dict[str, NDArray]:
    """Levenberg–Marquardt fit of :func:`profile_model` to each profile ``(n, L)`` (NaN: no pixel).

    Each iteration tries ``δ = −(JᵀJ + λ·diag JᵀJ)⁻¹ Jᵀr``, clamped to ``σ ∈ [σ_min, σ_max]``,
    ``|shift| ≤ P/4``, ``c ≥ 1e-6``; it keeps the step if the squared misfit falls (``λ /= 10``)
    and ends the fit when that step moved both spreads and the shift by less than
    ``tolerance``; otherwise ``λ *= 10``, ending the fit past ``λ > 10⁶``. Each spread's standard
    error is ``√(χ²/(n − p) · [(JᵀJ)⁻¹]_σσ)`` and its confidence ``1/(1 + (se/sigma_scale)²)``;
    an edge at the upper bound of ``σ``, or a vanishing amplitude, has confidence 0.

    ``levels = (b, c)`` fixes the base and amplitude (known after normalisation, see
    :func:`scene_levels`) and fits ``p = 3`` unknowns: once the stripes are blurred into a
    near-sinusoid their shape no longer tells ``σ`` from ``c``, only the known amplitude does.
    Fixed unknowns have identity rows in the normal equations and a zero gradient.
    """
    n = values.shape[0]
    sigma_lo, sigma_hi = params.sigma_bounds(pattern)
    neighbours = params.neighbours(pattern)
    quarter = 0.25 * pattern.period_px
    ok = np.isfinite(values)
    v = np.where(ok, values, 0.0).astype(np.float64)
    w = ok.astype(np.float64)
    theta, fitted = _initial(values.astype(np.float64), offsets, pattern, params,
                             sigma_lo, sigma_hi)
    theta = np.where(fitted[:, None], theta, np.array([0.0, 1.0, 0.0, sigma_lo, sigma_lo]))
    free = np.ones(5, bool)
    if levels is not None:
        theta[:, 0], theta[:, 1] = levels
        free[:2] = False
    fixed = np.diag(~free).astype(np.float64)

    def evaluate(th: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        model, jac = profile_model(offsets, th, pattern, neighbours)
        r = (model - v) * w
        return r, jac * (w[..., None] * free), np.sum(r * r, axis=1)

    r, jac, cost = evaluate(theta)
    lam = np.full(n, LAMBDA_START)
    done = ~fitted
    iterations = np.zeros(n, np.int32)
    lower = np.array([-np.inf, 1e-6, -quarter, sigma_lo, sigma_lo])
    upper = np.array([np.inf, np.inf, quarter, sigma_hi, sigma_hi])
    for _ in range(params.max_iterations):
        active = ~done
        if not active.any():
            break
        iterations += active
        a = np.einsum("nli,nlj->nij", jac, jac) + fixed
        g = np.einsum("nli,nl->ni", jac, r)
        damped = a + lam[:, None, None] * (np.eye(5) * np.maximum(
            np.diagonal(a, axis1=1, axis2=2), 1e-12)[:, None, :])
        step, solved = _cholesky_solve(damped, -g)
        trial = np.clip(theta + np.where(solved[:, None], step, 0.0), lower, upper)
        r_t, jac_t, cost_t = evaluate(trial)
        better = active & solved & (cost_t < cost)
        moved = np.abs(trial[:, 2:] - theta[:, 2:]).max(axis=1)
        theta = np.where(better[:, None], trial, theta)
        r = np.where(better[:, None], r_t, r)
        jac = np.where(better[:, None, None], jac_t, jac)
        cost = np.where(better, cost_t, cost)
        lam = np.where(better, np.maximum(lam * 0.1, 1e-9), np.where(active, lam * 10.0, lam))
        done |= (better & (moved < params.tolerance)) | (active & (lam > LAMBDA_MAX))
    samples = w.sum(axis=1)
    a = np.einsum("nli,nlj->nij", jac, jac) + fixed
    dof = np.maximum(samples - free.sum(), 1)
    se = np.empty((n, 2))
    for side in (0, 1):
        unit = np.zeros((n, 5))
        unit[:, 3 + side] = 1.0
        col, invertible = _cholesky_solve(a, unit)
        var = col[:, 3 + side]
        with np.errstate(invalid="ignore"):
            se[:, side] = np.where(invertible & (var > 0), np.sqrt(cost / dof * np.abs(var)),
                                   np.inf)
    se = np.where(se < 1e30, se, np.inf)  # beyond float32: no information
    with np.errstate(invalid="ignore"):
        residual = np.sqrt(cost / np.maximum(samples, 1))
    usable = (fitted & np.all(np.isfinite(theta), axis=1) & (theta[:, 1] > 2e-6))[:, None] & (
        theta[:, 3:] < sigma_hi * (1 - 1e-3)) & np.isfinite(se)
    confidence = np.where(usable, 1.0 / (1.0 + (se / params.sigma_scale) ** 2), 0.0)
    nan = np.where(fitted, 1.0, np.nan)
    return {"base": theta[:, 0] * nan, "amplitude": theta[:, 1] * nan,
            "shift": theta[:, 2] * nan, "sigma": theta[:, 3:] * nan[:, None],
            "residual": residual * nan, "sigma_se": se * nan[:, None], "confidence": confidence,
            "iterations": np.where(fitted, iterations, 0).astype(np.int32)}


def profile_samples(image: NDArray, windows: StripeWindows,
                    length: int) -> tuple[NDArray, NDArray]:
    """Each (row, stripe)'s samples ``(rows·stripes, length)`` (NaN past its window) and their
    offsets from the nominal centre, row-major over (row, stripe)."""
    rows, width = image.shape
    i = np.arange(length)
    cols = windows.start[:, None] + i[None, :]
    inside = (i[None, :] < windows.count[:, None]) & (cols >= 0) & (cols < width)
    vals = np.where(inside[None], image[:, np.clip(cols, 0, width - 1)], np.nan)
    offsets = np.broadcast_to(i[None, :] - windows.frac[:, None], (rows, windows.n, length))
    return vals.reshape(-1, length), offsets.reshape(-1, length)


def fit_stripes(image: ArrayLike, centre0: float, pattern: StripePattern, params: FitParams,
                x0: int = 0, levels: tuple[float, float] | None = None,
                chunk: int = 4096) -> StripeFits:
    """Gaussian PSF fit of every (row, stripe) profile of an oriented image (stripes vary
    along axis 1) whose first column is image column ``x0`` (:func:`fit_profiles`; ``levels``
    fixes base and amplitude)."""
    img = np.asarray(image, np.float32)
    rows, width = img.shape
    windows = stripe_windows(width, centre0, pattern, params, x0)
    length = params.max_samples(pattern)
    values, offsets = profile_samples(img, windows, length)
    if len(values) == 0:
        return StripeFits(*(np.zeros((rows, windows.n, 2), np.float32),) * 3,
                          *(np.zeros((rows, windows.n), np.float32),) * 4,
                          iterations=np.zeros((rows, windows.n), np.int32), windows=windows)
    parts = [fit_profiles(values[k : k + chunk], offsets[k : k + chunk], pattern, params,
                          levels) for k in range(0, len(values), chunk)]
    merged = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    edge = {k: merged[k].reshape(rows, windows.n, 2).astype(np.float32) for k in EDGE_FIELDS}
    stripe = {k: merged[k].reshape(rows, windows.n).astype(np.float32) for k in STRIPE_FIELDS}
    return StripeFits(**edge, **stripe,
                      iterations=merged["iterations"].reshape(rows, windows.n).astype(np.int32),
                      windows=windows)


# ---------------------------------------------------------------------------------------------
# Fusion of the phase shifts (§4.5) and the blur map


def tent_half_width(centres0: Sequence[float], pattern: StripePattern, params: FitParams) -> float:
    """Half-width of the fusion tent: ``tent`` periods, or the largest gap between the stripe
    edges of the frames ``centres0`` if that is wider (so that every pixel is covered)."""
    half = 0.5 * pattern.width_px
    c = np.asarray(centres0, np.float64)
    edges = np.sort(np.mod(np.concatenate([c - half, c + half]), pattern.period_px))
    gaps = np.diff(np.append(edges, edges[0] + pattern.period_px))
    return float(max(params.tent * pattern.period_px, gaps.max()))


@dataclass(frozen=True)
class Contributions:
    """What each stripe edge says about each pixel, ``(M, H, W)``: its ``sigma``, standard error
    ``sigma_se``, ``tent`` weight and ``weight`` (tent times confidence, 0 for no edge)."""

    sigma: NDArray[np.float32]
    sigma_se: NDArray[np.float32]
    tent: NDArray[np.float32]
    weight: NDArray[np.float32]

    def transposed(self) -> Contributions:
        return Contributions(*(np.ascontiguousarray(a.transpose(0, 2, 1)) for a in (
            self.sigma, self.sigma_se, self.tent, self.weight)))

    @staticmethod
    def stack(parts: Sequence[Contributions]) -> Contributions:
        return Contributions(*(np.concatenate([getattr(p, k) for p in parts]) for k in (
            "sigma", "sigma_se", "tent", "weight")))


def edge_contributions(fits: StripeFits, width: int, half_width: float, pattern: StripePattern,
                       x0: int = 0) -> Contributions:
    """Each edge's fit spread over the columns within ``half_width`` of the edge's nominal
    place with a tent ``1 − |x − e|/half_width`` (the seed's mask, §4.5), oriented.

    Slice ``(side, q)`` holds, at column ``x``, the edge of that side ``q`` stripes from the
    one nearest ``x``.
    """
    rows = fits.sigma.shape[0]
    p, half = pattern.period_px, 0.5 * pattern.width_px
    # the edge nearest a column is within P/2 of it; the q-th next one is ≥ |q|P − P/2 away
    reach = max(int(math.ceil(half_width / p - 0.5)), 0)
    cols = x0 + np.arange(width, dtype=np.float64)
    parts: dict[str, list[NDArray]] = {"sigma": [], "sigma_se": [], "tent": [], "weight": []}
    n = fits.windows.n
    for side in (0, 1):
        e0 = (fits.windows.centre[0] if n else 0.0) + (side - 0.5) * 2 * half
        nearest = np.rint((cols - e0) / p).astype(np.int64)
        for q in range(-reach, reach + 1):
            j = nearest + q
            ok = (j >= 0) & (j < n)
            jc = np.clip(j, 0, max(n - 1, 0))
            e = e0 + jc * p
            tent = np.where(ok, np.clip(1.0 - np.abs(cols - e) / half_width, 0.0, None), 0.0)
            if n == 0 or not tent.any():
                continue
            conf = fits.confidence[:, jc, side]
            parts["tent"].append(np.broadcast_to(tent, (rows, width)).astype(np.float32))
            parts["weight"].append((tent * np.where(conf > 0, conf, 0.0)).astype(np.float32))
            parts["sigma"].append(np.where(conf > 0, fits.sigma[:, jc, side], 0.0))
            parts["sigma_se"].append(np.where(conf > 0, fits.sigma_se[:, jc, side], np.inf))
    if not parts["tent"]:
        empty = np.zeros((0, rows, width), np.float32)
        return Contributions(empty, empty, empty, empty)
    return Contributions(*(np.stack(parts[k]).astype(np.float32) for k in (
        "sigma", "sigma_se", "tent", "weight")))


ANCHOR_QUANTILES = (0.5, 0.25, 0.75)


def fuse_contributions(c: Contributions, outlier: float) -> tuple[NDArray, NDArray]:
    """The weighted overlapping-pixel average (§4.5), anchored where the edges agree most.

    Per pixel, among the confidence-weighted median and quartiles of the edges' ``σ``, the
    anchor ``m`` is the one with the most support ``Σ_j w_j exp(−½((m − σ_j)/se_j)²)`` (the
    median on ties); the result is the weighted mean of the edges within ``outlier`` standard
    errors of ``m``. On a smooth surface that is the seed's weighted average of all overlapping
    estimates; across a depth step the edges of the two sides form two clusters, a quartile
    lands in each, and the larger one is kept instead of a blend of both. Confidence: the kept
    weight over the tents' sum. ``(blur, confidence)``, NaN and 0 where no edge is usable.
    """
    if c.sigma.shape[0] == 0:
        shape = c.sigma.shape[1:]
        return np.full(shape, np.nan, np.float32), np.zeros(shape, np.float32)
    w = c.weight
    used = w > 0
    v = np.where(used, c.sigma, np.float32(np.inf))
    se = np.where(used, c.sigma_se, np.float32(1.0))
    order = np.argsort(v, axis=0)
    vs = np.take_along_axis(v, order, axis=0)
    cw = np.cumsum(np.take_along_axis(w, order, axis=0), axis=0)
    total = cw[-1]
    anchor = np.full(total.shape, np.nan, np.float32)
    support = np.full(total.shape, -1.0)
    finite = np.where(used, v, np.float32(0.0))
    for q in ANCHOR_QUANTILES:
        k = np.minimum(np.argmax(cw >= q * total, axis=0), len(v) - 1)
        m = np.take_along_axis(vs, k[None], axis=0)[0]
        m = np.where(np.isfinite(m), m, np.float32(0.0))
        d = np.sum(w * np.exp(np.float32(-0.5) * ((m - finite) / se) ** 2), axis=0,
                   dtype=np.float64)
        better = d > support
        anchor = np.where(better, m, anchor)
        support = np.where(better, d, support)
    keep = used & (np.abs(finite - anchor) <= outlier * se)
    kw = np.where(keep, w, np.float32(0.0))
    kept = kw.sum(axis=0, dtype=np.float64)
    tents = c.tent.sum(axis=0, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        blur = np.where(kept > 0, np.sum(kw * finite, axis=0, dtype=np.float64) / kept, np.nan)
        confidence = np.where(kept > 0, kept / tents, 0.0)
    return blur.astype(np.float32), confidence.astype(np.float32)


@dataclass(frozen=True)
class BlurMap:
    """Fused projector blur ``blur`` (px, NaN where no confident fit reaches) and
    ``confidence`` (the tent-weighted mean edge confidence), ``(H, W)`` float32."""

    blur: NDArray[np.float32]
    confidence: NDArray[np.float32]


FitStripes = Callable[..., StripeFits]


def _oriented(a: NDArray, orientation: str) -> NDArray:
    return a if orientation == "vertical" else a.T


@dataclass(frozen=True)
class FramePlan:
    """What the fit needs to know of each frame before any tile is cut: where its stripes are
    (``centres0``), their orientation, and the base and amplitude of its normalised pattern
    (``levels``, ``None`` for free per-profile levels)."""

    centres0: tuple[float, ...]
    orientations: tuple[str, ...]
    levels: tuple[tuple[float, float] | None, ...]


def _orientation_flats(frames: NDArray, centres0: Sequence[float], orientations: Sequence[str],
                       pattern: StripePattern, flat: ArrayLike | None,
                       dark: ArrayLike | None) -> dict[str, NDArray | None]:
    """The flat each orientation's frames are normalised by: the given one, or a stand-in from
    their equal shifts (:func:`flat_from_phases`), or none."""
    out: dict[str, NDArray | None] = {}
    for o in set(orientations):
        members = [k for k in range(len(frames)) if orientations[k] == o]
        out[o] = (np.asarray(flat, np.float32) if flat is not None else flat_from_phases(
            frames[members], [centres0[k] for k in members], pattern, dark))
    return out


def plan_frames(frames: ArrayLike, phases_px: Sequence[float], pattern: StripePattern,
                orientations: Sequence[str] | None = None, flat: ArrayLike | None = None,
                dark: ArrayLike | None = None, floor: float = 0.0,
                origin: tuple[int, int] = (0, 0)) -> FramePlan:
    """:class:`FramePlan` from whole frames, or a crop of them whose first pixel is image
    pixel ``origin``: observed stripe centres and the normalised levels (:func:`scene_levels`).
    """
    f = np.asarray(frames, np.float32)
    n = f.shape[0]
    orientations = tuple(orientations or [pattern.orientation] * n)
    if len(phases_px) != n or len(orientations) != n:
        raise ValueError(f"{n} frames need {n} phases and orientations, got {len(phases_px)} "
                         f"and {len(orientations)}")
    nominal = [nominal_centre0(p, pattern) for p in phases_px]
    plain = normalise(f, None, dark)
    centres = tuple(observed_centre0(_oriented(plain[k], orientations[k]), nominal[k], pattern,
                                     origin[1] if orientations[k] == "vertical" else origin[0])
                    for k in range(n))
    flats = _orientation_flats(f, centres, orientations, pattern, flat, dark)
    levels = []
    for k in range(n):
        o = orientations[k]
        norm = normalise(f[k], flats[o], dark, floor if flat is not None else 0.0)
        mean = period_mean(_oriented(norm, o), pattern)
        # a stand-in flat without a dark frame leaves the ambient share unknown
        normalised = flats[o] is not None and (flat is not None or dark is not None)
        levels.append(scene_levels(mean, pattern, normalised, dark is not None))
    return FramePlan(centres, orientations, tuple(levels))


def blur_map(frames: ArrayLike, plan: FramePlan, pattern: StripePattern, params: FitParams,
             flat: ArrayLike | None = None, dark: ArrayLike | None = None, floor: float = 0.0,
             origin: tuple[int, int] = (0, 0), fit: FitStripes = fit_stripes) -> BlurMap:
    """The projector's blur at every pixel the pattern reaches, fused over all frames (§4.5).

    ``frames`` ``(N, H, W)`` as described by ``plan`` (:func:`plan_frames`); ``flat``, ``dark``
    and ``floor`` as :func:`normalise` (without ``flat``, equally shifted frames of one
    orientation stand in for it). ``origin`` is the tile's first pixel in the image; ``fit`` is
    a backend's ``fit_stripes``.
    """
    f = np.asarray(frames, np.float32)
    n, height, width = f.shape
    if len(plan.centres0) != n:
        raise ValueError(f"{n} frames but a plan for {len(plan.centres0)}")
    flats = _orientation_flats(f, plan.centres0, plan.orientations, pattern, flat, dark)
    parts = []
    for o in ORIENTATIONS:
        members = [k for k in range(n) if plan.orientations[k] == o]
        if not members:
            continue
        norm = normalise(f[members], flats[o], dark, floor if flat is not None else 0.0)
        hw = tent_half_width([plan.centres0[k] for k in members], pattern, params)
        x0 = origin[1] if o == "vertical" else origin[0]
        for k, image in zip(members, norm, strict=True):
            oriented = average_along(_oriented(image, o), params.along)
            fits = fit(oriented, plan.centres0[k], pattern, params, x0, plan.levels[k])
            c = edge_contributions(fits, oriented.shape[1], hw, pattern, x0)
            parts.append(c if o == "vertical" else c.transposed())
    blur, confidence = fuse_contributions(Contributions.stack(parts), params.outlier)
    if flat is not None:
        reached = np.isfinite(normalise(f[:1], flat, dark, floor)[0])
        blur = np.where(reached, blur, np.nan).astype(np.float32)
        confidence = np.where(reached, confidence, 0.0).astype(np.float32)
    return BlurMap(blur, confidence)


def depth_from_blur(blur: ArrayLike, confidence: ArrayLike, curve: BlurDepthCurve,
                    working_range: tuple[float, float]) -> tuple[NDArray, NDArray]:
    """Depth (mm) from the fused blur through the calibration curve; a depth outside the
    working range is clipped to it and its confidence set to 0. NaN blur gives NaN depth."""
    lo, hi = sorted(float(x) for x in working_range)
    raw = curve.depth_from_sigma(np.asarray(blur, np.float64))
    inside = (raw >= lo) & (raw <= hi)
    depth = np.where(np.isfinite(raw), np.clip(raw, lo, hi), np.nan)
    conf = np.where(inside, np.asarray(confidence, np.float64), 0.0)
    return depth.astype(np.float32), conf.astype(np.float32)


@dataclass(frozen=True)
class CalibrationBlur:
    """The blur measured on each calibration frame: the confidence-weighted median ``σ`` of its
    fits, their robust spread, and how many fits it rests on."""

    depth_mm: NDArray[np.float64]
    sigma_px: NDArray[np.float64]
    spread_px: NDArray[np.float64]
    fits: NDArray[np.int64]


def _weighted_median(x: NDArray, w: NDArray) -> float:
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


def rig_ambient(frames: ArrayLike, plan: FramePlan, pattern: StripePattern,
                flat: ArrayLike | None = None, dark: ArrayLike | None = None) -> float | None:
    """The rig's ambient-to-projector ratio ``A/L`` from what the scene was taken with, or
    ``None`` where the scene's levels are fitted per profile (calibrate the same way).

    Flat and dark: :func:`ambient_ratio`. A flat alone: ``b/c`` of the normalised scene. A dark
    alone: against the stand-in flat of equally shifted frames (:func:`flat_from_phases`).
    """
    if plan.levels and plan.levels[0] is None:
        return None
    if flat is not None:
        return ambient_ratio(flat, dark, plan.levels[0])
    f = np.asarray(frames, np.float32)
    o = plan.orientations[0]
    members = [k for k in range(len(f)) if plan.orientations[k] == o]
    stand_in = flat_from_phases(f[members], [plan.centres0[k] for k in members], pattern, dark)
    return None if stand_in is None or dark is None else ambient_ratio(stand_in, dark)


def calibration_blur(frames: ArrayLike, phases_px: Sequence[float], depth_mm: Sequence[float],
                     pattern: StripePattern, params: FitParams,
                     orientations: Sequence[str] | None = None, ambient: float | None = 0.0,
                     fit: FitStripes = fit_stripes,
                     origin: tuple[int, int] = (0, 0)) -> CalibrationBlur:
    """``σ`` of a flat target at each known depth (§4.6), measured as a scene is (same
    profiles, same fit), so that the fit's own biases cancel in the calibration curve.

    The target's albedo is taken as uniform; its levels follow from its mean and the rig's
    ambient ratio ``ambient`` (:func:`calibration_levels`, :func:`rig_ambient`); ``None`` fits
    them per profile, as a scene without flat and dark frames is. ``frames`` may be a crop whose
    first pixel is image pixel ``origin``.
    """
    f = np.asarray(frames, np.float32)
    n = f.shape[0]
    orientations = list(orientations or [pattern.orientation] * n)
    if not (len(phases_px) == len(depth_mm) == len(orientations) == n):
        raise ValueError(f"{n} calibration frames need {n} phases, depths and orientations")
    sig, spread, count = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, np.int64)
    for k in range(n):
        image = _oriented(f[k], orientations[k])
        x0 = origin[1] if orientations[k] == "vertical" else origin[0]
        centre0 = observed_centre0(image, nominal_centre0(phases_px[k], pattern), pattern, x0)
        levels = None if ambient is None else calibration_levels(period_mean(image, pattern),
                                                                 pattern, ambient)
        fits = fit(average_along(image, params.along), centre0, pattern, params, x0, levels)
        ok = fits.confidence > 0
        count[k] = int(ok.sum())
        if count[k] < 3:
            continue
        s, w = fits.sigma[ok].astype(np.float64), fits.confidence[ok].astype(np.float64)
        sig[k] = _weighted_median(s, w)
        spread[k] = 1.4826 * _weighted_median(np.abs(s - sig[k]), w)
    return CalibrationBlur(np.asarray(depth_mm, np.float64), sig, spread, count)
