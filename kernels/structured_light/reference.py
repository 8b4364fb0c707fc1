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
   Here the mask is a tent as wide as the largest gap between stripe centres of all phases, so
   that every pixel the pattern reaches gets a value, and each stripe's weight is its fit
   confidence.

Depth then comes from the fused ``σ`` through the calibration curve of
:func:`kernels.optics.calibrate_blur_depth` (§4.6).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage
from scipy.special import ndtr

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
    standard error of ``σ`` at which a fit's confidence is ½; ``spread``: the fusion tent's
    half-width in units of the largest gap between stripe centres.
    """

    window: float = 0.5
    along: int = 3
    max_iterations: int = 30
    tolerance: float = 1e-4
    sigma_min: float = 0.1
    sigma_max: float = 0.35
    min_contrast: float = 0.05
    sigma_scale: float = 0.05
    spread: float = 1.0

    def __post_init__(self) -> None:
        checks = {
            "window": self.window > 0, "along": self.along >= 1 and self.along % 2 == 1,
            "max_iterations": self.max_iterations >= 1, "tolerance": self.tolerance > 0,
            "sigma_min": self.sigma_min > 0, "sigma_max": self.sigma_max > 0,
            "min_contrast": 0 <= self.min_contrast < 1, "sigma_scale": self.sigma_scale > 0,
            "spread": self.spread >= 0.5,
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

    def neighbours(self, pattern: StripePattern) -> int:
        """Stripes on each side whose edges can reach a profile (within ``TAIL·σ_max``)."""
        reach = (self.half_window(pattern) + 0.5 * pattern.width_px
                 + TAIL * self.sigma_bounds(pattern)[1] + 1.0)
        return int(math.ceil(reach / pattern.period_px))


def halo(pattern: StripePattern, params: FitParams) -> int:
    """Pixels a tile must borrow on each side so that its interior equals the whole image's.

    A pixel takes values from stripes up to the tent's half-width away (at most
    ``spread·period`` or the half-window), whose profiles reach ``half_window`` further; along
    the stripes the averaging reaches ``(along − 1)/2``.
    """
    h = params.half_window(pattern)
    across = max(params.spread * pattern.period_px, h) + h + 1.0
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
    total = ndimage.uniform_filter1d(np.where(ok, img, 0.0).astype(np.float64), along, axis=0,
                                     mode="constant")
    count = ndimage.uniform_filter1d(ok.astype(np.float64), along, axis=0, mode="constant")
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
    reach = max(params.spread * p, params.half_window(pattern)) + 1.0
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
    return _phi(t) - a * ndtr(-a)


def pattern_edges(shift: ArrayLike, pattern: StripePattern,
                  neighbours: int) -> tuple[NDArray, NDArray]:
    """Edge positions (relative to the nominal centre) of the stripe shifted by ``shift`` and
    its ``neighbours`` on each side, ``(..., E)``, and their signs (+1 rising, −1 falling)."""
    k = np.arange(-neighbours, neighbours + 1) * pattern.period_px
    half = 0.5 * pattern.width_px
    s = np.asarray(shift, np.float64)[..., None]
    edges = np.concatenate([s + k - half, s + k + half], axis=-1)
    signs = np.concatenate([np.ones(len(k)), -np.ones(len(k))])
    return edges, signs


def stripe_profile(offsets: ArrayLike, shift: ArrayLike, sigma: ArrayLike,
                   pattern: StripePattern, neighbours: int) -> tuple[NDArray, NDArray, NDArray]:
    """``S`` at pixels ``offsets`` px from the nominal centre, ``∂S/∂shift`` and ``∂S/∂σ``.

    ``S`` is the box pattern convolved with a unit-area Gaussian of spread ``σ`` (Eq. 16) and
    averaged over each pixel; ``offsets`` ``(..., L)``, ``shift`` and ``sigma`` ``(...)``. With
    ``u`` a pixel's lower end less the edge and ``t = u/σ``: ``∂E/∂e = −(Φ(t₊) − Φ(t₋))`` and
    ``∂E/∂σ = φ(t₊) − φ(t₋)``.
    """
    edges, signs = pattern_edges(shift, pattern, neighbours)
    s = np.asarray(sigma, np.float64)[..., None, None]
    u_lo = np.asarray(offsets, np.float64)[..., :, None] - 0.5 - edges[..., None, :]
    t_lo, t_hi = u_lo / s, (u_lo + 1.0) / s
    e = np.clip(u_lo + 1.0, 0.0, 1.0) + s * (_ramp_free_integral(t_hi) - _ramp_free_integral(t_lo))
    d_edge = -(ndtr(t_hi) - ndtr(t_lo))
    d_sigma = _phi(t_hi) - _phi(t_lo)
    return e @ signs, d_edge @ signs, d_sigma @ signs


def profile_model(offsets: ArrayLike, theta: NDArray, pattern: StripePattern,
                  neighbours: int) -> tuple[NDArray, NDArray]:
    """``b + c·S`` for ``theta = (b, c, shift, σ)`` ``(..., 4)``; its Jacobian ``(..., L, 4)``."""
    b, c, shift, sigma = (theta[..., k] for k in range(4))
    s, ds_shift, ds_sigma = stripe_profile(offsets, shift, sigma, pattern, neighbours)
    c_ = c[..., None]
    jac = np.stack([np.ones_like(s), s, c_ * ds_shift, c_ * ds_sigma], axis=-1)
    return b[..., None] + c_ * s, jac


# ---------------------------------------------------------------------------------------------
# Location and fit of one profile, batched over profiles


def locate_stripes(values: NDArray, offsets: NDArray, width_px: float) -> dict[str, NDArray]:
    """Absolute peak and sub-pixel half-level edges of each profile (§4.3).

    ``values`` ``(n, L)`` with NaN for missing pixels, ``offsets`` ``(n, L)``. The peak is the
    first largest sample, refined by a parabola through it and its neighbours; the edges are
    the first crossings of ``(max + min)/2`` on each side of the peak, interpolated linearly
    between consecutive valid samples; ``slope`` is their mean steepness. ``centre`` is the
    edges' midpoint, else one edge ∓ half the stripe width, else the peak.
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
    slopes = np.stack([out["slope_left"], out["slope_right"]])
    found = np.isfinite(slopes).sum(axis=0)
    slope = np.where(found > 0, np.nansum(slopes, axis=0) / np.maximum(found, 1), np.nan)
    return {"peak": peak, "left": left, "right": right, "centre": centre, "slope": slope,
            "max": vmax, "min": vmin, "samples": ok.sum(axis=1)}


def _cholesky_solve(a: NDArray, b: NDArray) -> tuple[NDArray, NDArray]:
    """Solve ``a x = b`` for symmetric ``a`` ``(n, 4, 4)`` by Cholesky; ``ok`` False where a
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
    """One Gaussian PSF fit per profile: arrays ``(rows, stripes)`` (float32; ``iterations``
    int32). ``shift`` is the fitted centre less the nominal one (px); ``residual`` the RMS misfit
    in normalised intensity; ``sigma_se`` the standard error of ``sigma``; ``confidence`` in
    [0, 1], 0 for a profile that was not fitted or whose fit is not usable. Columns are the
    stripes of ``windows``."""

    sigma: NDArray[np.float32]
    shift: NDArray[np.float32]
    amplitude: NDArray[np.float32]
    base: NDArray[np.float32]
    residual: NDArray[np.float32]
    sigma_se: NDArray[np.float32]
    confidence: NDArray[np.float32]
    iterations: NDArray[np.int32]
    windows: StripeWindows


FIELDS = ("sigma", "shift", "amplitude", "base", "residual", "sigma_se", "confidence")


def _initial(values: NDArray, offsets: NDArray, pattern: StripePattern, params: FitParams,
             sigma_lo: float, sigma_hi: float) -> tuple[NDArray, NDArray]:
    """Starting ``theta`` from :func:`locate_stripes`, and which profiles are worth fitting."""
    loc = locate_stripes(values, offsets, pattern.width_px)
    amplitude = loc["max"] - loc["min"]
    with np.errstate(invalid="ignore", divide="ignore"):
        contrast = amplitude / (np.abs(loc["max"]) + np.abs(loc["min"]))
        sigma0 = np.where(loc["slope"] > 0,
                          amplitude / (math.sqrt(2 * math.pi) * loc["slope"]),
                          pattern.period_px / 8)
    quarter = 0.25 * pattern.period_px
    theta = np.stack([loc["min"], amplitude, np.clip(loc["centre"], -quarter, quarter),
                      np.clip(sigma0, sigma_lo, sigma_hi)], axis=-1)
    fit = (loc["samples"] >= 6) & (amplitude > 0) & (contrast >= params.min_contrast)
    return theta, fit & np.all(np.isfinite(theta), axis=-1)


def fit_profiles(values: NDArray, offsets: NDArray, pattern: StripePattern,
                 params: FitParams, levels: tuple[float, float] | None = None
                 ) -> dict[str, NDArray]:
    """Levenberg–Marquardt fit of :func:`profile_model` to each profile ``(n, L)`` (NaN: no pixel).

    Each iteration tries ``δ = −(JᵀJ + λ·diag JᵀJ)⁻¹ Jᵀr``, clamped to ``σ ∈ [σ_min, σ_max]``,
    ``|shift| ≤ P/4``, ``c ≥ 1e-6``; it keeps the step if the squared misfit falls (``λ /= 10``)
    and ends the fit when that step moved ``σ`` and the shift by less than ``tolerance``,
    otherwise ``λ *= 10`` until ``λ > 10⁶``. The standard error of ``σ`` is
    ``√(χ²/(n − p) · [(JᵀJ)⁻¹]_σσ)`` and the confidence ``1/(1 + (se/sigma_scale)²)``; a fit at
    the upper bound of ``σ`` or with a vanishing amplitude has confidence 0.

    ``levels = (b, c)`` fixes the base and amplitude (known after normalisation, see
    :func:`pattern_levels`) and fits ``p = 2`` unknowns: once the stripes are blurred into a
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
    theta = np.where(fitted[:, None], theta, np.array([0.0, 1.0, 0.0, sigma_lo]))
    free = np.ones(4, bool)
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
    lower = np.array([-np.inf, 1e-6, -quarter, sigma_lo])
    upper = np.array([np.inf, np.inf, quarter, sigma_hi])
    for _ in range(params.max_iterations):
        active = ~done
        if not active.any():
            break
        iterations += active
        a = np.einsum("nli,nlj->nij", jac, jac) + fixed
        g = np.einsum("nli,nl->ni", jac, r)
        damped = a + lam[:, None, None] * (np.eye(4) * np.maximum(
            np.diagonal(a, axis1=1, axis2=2), 1e-12)[:, None, :])
        step, solved = _cholesky_solve(damped, -g)
        trial = np.clip(theta + np.where(solved[:, None], step, 0.0), lower, upper)
        r_t, jac_t, cost_t = evaluate(trial)
        better = active & solved & (cost_t < cost)
        moved = np.maximum(np.abs(trial[:, 3] - theta[:, 3]), np.abs(trial[:, 2] - theta[:, 2]))
        theta = np.where(better[:, None], trial, theta)
        r = np.where(better[:, None], r_t, r)
        jac = np.where(better[:, None, None], jac_t, jac)
        cost = np.where(better, cost_t, cost)
        lam = np.where(better, np.maximum(lam * 0.1, 1e-9), np.where(active, lam * 10.0, lam))
        done |= (better & (moved < params.tolerance)) | (active & (lam > LAMBDA_MAX))
    samples = w.sum(axis=1)
    a = np.einsum("nli,nlj->nij", jac, jac) + fixed
    unit = np.zeros((n, 4))
    unit[:, 3] = 1.0
    inv_col, invertible = _cholesky_solve(a, unit)
    dof = np.maximum(samples - free.sum(), 1)
    with np.errstate(invalid="ignore"):
        se = np.where(invertible & (inv_col[:, 3] > 0),
                      np.sqrt(cost / dof * np.abs(inv_col[:, 3])), np.inf)
        residual = np.sqrt(cost / np.maximum(samples, 1))
    usable = (fitted & np.all(np.isfinite(theta), axis=1) & (theta[:, 3] < sigma_hi * (1 - 1e-3))
              & (theta[:, 1] > 2e-6) & np.isfinite(se))
    confidence = np.where(usable, 1.0 / (1.0 + (se / params.sigma_scale) ** 2), 0.0)
    nan = np.where(fitted, 1.0, np.nan)
    return {"base": theta[:, 0] * nan, "amplitude": theta[:, 1] * nan,
            "shift": theta[:, 2] * nan, "sigma": theta[:, 3] * nan,
            "residual": residual * nan, "sigma_se": se * nan, "confidence": confidence,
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
        empty = np.zeros((rows, windows.n), np.float32)
        return StripeFits(*(empty,) * len(FIELDS), iterations=empty.astype(np.int32),
                          windows=windows)
    parts = [fit_profiles(values[k : k + chunk], offsets[k : k + chunk], pattern, params,
                          levels) for k in range(0, len(values), chunk)]
    merged = {key: np.concatenate([p[key] for p in parts]).reshape(rows, windows.n)
              for key in parts[0]}
    return StripeFits(**{k: merged[k].astype(np.float32) for k in FIELDS},
                      iterations=merged["iterations"].astype(np.int32), windows=windows)


# ---------------------------------------------------------------------------------------------
# Fusion of the phase shifts (§4.5) and the blur map


def tent_half_width(centres0: Sequence[float], pattern: StripePattern, params: FitParams) -> float:
    """Half-width of the fusion tent: ``spread`` times the largest gap between neighbouring
    stripe centres of ``centres0`` (so that every pixel is covered), and at least the profile's
    own half-window (a fit speaks for the pixels it was fitted to)."""
    phase = np.sort(np.mod(np.asarray(centres0, np.float64), pattern.period_px))
    gaps = np.diff(np.append(phase, phase[0] + pattern.period_px))
    return float(max(params.spread * gaps.max(), params.half_window(pattern)))


def splat_fits(fits: StripeFits, width: int, half_width: float,
               x0: int = 0) -> tuple[NDArray, NDArray, NDArray]:
    """Spread each fit over the columns within ``half_width`` of its stripe's centre with a
    tent ``1 − |x − m|/half_width``: sums ``(Σ t·conf·σ, Σ t·conf, Σ t)`` per pixel, oriented."""
    rows = fits.sigma.shape[0]
    num = np.zeros((rows, width))
    den = np.zeros((rows, width))
    tents = np.zeros((rows, width))
    conf = fits.confidence.astype(np.float64)
    sigma = np.where(conf > 0, fits.sigma, 0.0).astype(np.float64)
    cols = np.arange(width) + x0
    for j, m in enumerate(fits.windows.centre):
        lo, hi = max(math.ceil(m - half_width) - x0, 0), min(math.floor(m + half_width) - x0,
                                                               width - 1)
        if hi < lo:
            continue
        tent = np.clip(1.0 - np.abs(cols[lo : hi + 1] - m) / half_width, 0.0, None)
        wc = conf[:, j : j + 1] * tent[None, :]
        num[:, lo : hi + 1] += wc * sigma[:, j : j + 1]
        den[:, lo : hi + 1] += wc
        tents[:, lo : hi + 1] += tent[None, :]
    return num, den, tents


@dataclass(frozen=True)
class BlurMap:
    """Fused projector blur ``blur`` (px, NaN where no confident fit reaches) and
    ``confidence`` (the tent-weighted mean fit confidence), ``(H, W)`` float32."""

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
                dark: ArrayLike | None = None, floor: float = 0.0) -> FramePlan:
    """:class:`FramePlan` from whole frames (or a central crop of them, at column and row 0):
    observed stripe centres and the normalised levels (:func:`scene_levels`)."""
    f = np.asarray(frames, np.float32)
    n = f.shape[0]
    orientations = tuple(orientations or [pattern.orientation] * n)
    if len(phases_px) != n or len(orientations) != n:
        raise ValueError(f"{n} frames need {n} phases and orientations, got {len(phases_px)} "
                         f"and {len(orientations)}")
    nominal = [nominal_centre0(p, pattern) for p in phases_px]
    plain = normalise(f, None, dark)
    centres = tuple(observed_centre0(_oriented(plain[k], orientations[k]), nominal[k], pattern)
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
    num = np.zeros((height, width))
    den = np.zeros((height, width))
    tents = np.zeros((height, width))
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
            s_num, s_den, s_tent = splat_fits(fits, oriented.shape[1], hw, x0)
            num += _oriented(s_num, o)
            den += _oriented(s_den, o)
            tents += _oriented(s_tent, o)
    reached = np.ones((height, width), bool) if flat is None else np.isfinite(
        normalise(f[:1], flat, dark, floor)[0])
    with np.errstate(invalid="ignore", divide="ignore"):
        blur = np.where((den > 0) & reached, num / den, np.nan)
        confidence = np.where((den > 0) & reached, den / tents, 0.0)
    return BlurMap(blur.astype(np.float32), confidence.astype(np.float32))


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


def calibration_blur(frames: ArrayLike, phases_px: Sequence[float], depth_mm: Sequence[float],
                     pattern: StripePattern, params: FitParams,
                     orientations: Sequence[str] | None = None, ambient: float = 0.0,
                     fit: FitStripes = fit_stripes) -> CalibrationBlur:
    """``σ`` of a flat target at each known depth (§4.6), measured as a scene is (same
    profiles, same fit), so that the fit's own biases cancel in the calibration curve.

    The target's albedo is taken as uniform; its levels follow from its mean and the rig's
    ambient ratio ``ambient`` (:func:`calibration_levels`).
    """
    f = np.asarray(frames, np.float32)
    n = f.shape[0]
    orientations = list(orientations or [pattern.orientation] * n)
    if not (len(phases_px) == len(depth_mm) == len(orientations) == n):
        raise ValueError(f"{n} calibration frames need {n} phases, depths and orientations")
    sig, spread, count = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, np.int64)
    for k in range(n):
        image = _oriented(f[k], orientations[k])
        centre0 = observed_centre0(image, nominal_centre0(phases_px[k], pattern), pattern)
        levels = calibration_levels(period_mean(image, pattern), pattern, ambient)
        fits = fit(average_along(image, params.along), centre0, pattern, params, 0, levels)
        ok = fits.confidence > 0
        count[k] = int(ok.sum())
        if count[k] < 3:
            continue
        s, w = fits.sigma[ok].astype(np.float64), fits.confidence[ok].astype(np.float64)
        sig[k] = _weighted_median(s, w)
        spread[k] = 1.4826 * _weighted_median(np.abs(s - sig[k]), w)
    return CalibrationBlur(np.asarray(depth_mm, np.float64), sig, spread, count)
