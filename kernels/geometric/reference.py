"""Geometric-constraint depth from defocus: the NumPy reference (Ban et al. 2022, §2.2).

This module is the specification the fast backends are tested against. For a pair of frames
``(I1, I2) = (I_i, I_j)`` and a candidate signed relative blur ``Δσ`` (``Δσ|Δσ| = σ1² − σ2²``):

- ``Δσ ≥ 0``: frame 1 is the blurrier; predict it as ``Î1 = G(Δσ) * I2`` (Eq. 22).
- ``Δσ < 0``: frame 2 is the blurrier; predict it as ``Î2 = G(|Δσ|) * I1`` (Eq. 23).

The data term is the squared prediction error integrated over a ``(2R+1)²`` window around the
pixel (Eq. 25, the two integrals split by the sign of ``Δσ``, i.e. by the Heaviside ``H``):

    Φ(y, Δσ) = Σ_{w ∈ W(y)} (Î(w; Δσ) − I_target(w))²

``G(Δσ) * I`` comes from the frame's blur bank (:mod:`kernels.scale_space`) blended linearly in
variance between neighbouring levels ``k, k+1``: ``Î = L_k + a·(L_{k+1} − L_k)``. Because the blend
is linear in ``a``, ``Φ`` over each bank interval is an exact quadratic in ``a`` whose three
coefficients are windowed moments, so ``Φ`` at any candidate costs O(1) after one pass per level:

    Φ = P_k + 2a·Q_k + a²·R_k,   P_k = Σ_W (L_k − T)²,  Q_k = Σ_W (L_k − T)(L_{k+1} − L_k),
                                  R_k = Σ_W (L_{k+1} − L_k)²

The minimiser is found by the multi-scale exhaustive search of §2.2.2 (steps 1-5): discretise
``[α, β]`` into ``n + 1`` points (Eq. 38), take the argmin, shrink to its two neighbours, repeat
until the interval is narrower than ``ε``. ``[α, β]`` comes from the optics (Eq. 30-37).

Confidence is the product of two factors, both low where texture cannot judge blur:

- *contrast*: the best fit against the average fit over the first, coarsest level. Without
  texture every candidate predicts the target equally well (or badly) and the contrast
  vanishes; a noise term keeps noise-only contrast near zero:
  ``c_Φ = (Φ̄₀ − Φ_min) / (Φ̄₀ + κ·|W|·σ_n²)``.
- *precision*: the least-squares standard error of ``u = Δσ|Δσ|`` at the minimum. Within a bank
  interval the prediction is linear in ``u`` with slope ``(L_{k+1} − L_k)/Δt_k``, so
  ``var(u) = s²·Δt_k²/R_k`` with ``s² = max(Φ_min/|W|, σ_n²)`` the residual variance. Relative to
  the pair's range ``U = β|β| − α|α|`` (nearly proportional to depth):
  ``c_u = 1 / (1 + var(u)/(τ·U)²)``.

Windows and blurs use half-sample symmetric edges, so a tile computed with a halo of
``bank.halo + R`` pixels equals the same pixels computed on the whole image.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy
from numpy.typing import NDArray

from kernels.fusion import fuse_pair_depths
from kernels.optics import PairDepthMap
from kernels.scale_space import BlurBank, blur_levels

FloatArray = NDArray[np.float32]


MAX_POINTS = 30  # grid intervals per search level, at most


@dataclass(frozen=True)
class GeometricParams:
    """Parameters of the Δσ search (defaults tuned on rendered stacks, see README; these are
    the defaults ``dfd depth`` runs)."""

    window_radius: int = 4
    points: int = 8
    epsilon: float = 0.02
    noise_weight: float = 1.0
    precision_scale: float = 0.01
    shiftable_windows: bool = True
    window_switch_margin: float = 0.5
    window_switch_noise: float = 10.0

    def __post_init__(self) -> None:
        if self.window_radius < 0:
            raise ValueError(f"window_radius must be >= 0, got {self.window_radius}")
        if not 4 <= self.points <= MAX_POINTS or self.points % 2:
            # n = 2 keeps the interval's width (2·w/n = w): the search would never stop. The
            # OpenCL search keeps the first level's minima as the bits of a 32-bit int.
            raise ValueError(f"points must be an even number from 4 to {MAX_POINTS}, "
                             f"got {self.points}")
        if not self.epsilon > 0:
            raise ValueError(f"epsilon must be > 0, got {self.epsilon}")
        if not self.precision_scale > 0:
            raise ValueError(f"precision_scale must be > 0, got {self.precision_scale}")

    @property
    def window_area(self) -> int:
        return (2 * self.window_radius + 1) ** 2

    @property
    def window_offsets(self) -> tuple[tuple[int, int], ...]:
        """Window centres tried around a pixel: itself, and ``R`` px up, down, left, right."""
        r = self.window_radius
        if not self.shiftable_windows or r == 0:
            return ((0, 0),)
        return ((0, 0), (0, -r), (0, r), (-r, 0), (r, 0))

    @property
    def reach(self) -> int:
        """How far from a pixel its windows reach."""
        return self.window_radius + max(max(abs(dy), abs(dx)) for dy, dx in self.window_offsets)


def search_level_count(width: float, points: int, epsilon: float) -> int:
    """Levels of the §2.2.2 search for an interval of ``width``.

    Level ``L`` spans ``w_L = w_0·(2/n)^L``; the search stops after the level whose shrunk
    interval ``2·w_L/n`` is narrower than ``ε`` (step 4). Every pixel of a pair runs the same
    count, so the kernels never diverge. Needs ``n ≥ 4``: with ``n = 2`` the interval never
    shrinks.
    """
    if points < 4:
        raise ValueError(f"the search needs points >= 4 to shrink its interval, got {points}")
    levels, w = 1, float(width)
    while 2.0 * w / points >= epsilon:
        w = 2.0 * w / points
        levels += 1
    return levels


def halo(bank: BlurBank, params: GeometricParams) -> int:
    """Pixels a tile must read beyond its edge for exact results: blur radius + window reach."""
    return bank.halo + params.reach


def window_sum(x: FloatArray, radius: int) -> FloatArray:
    """``Σ`` over the ``(2R+1)²`` window, half-sample symmetric edges."""
    if radius == 0:
        return x.astype(np.float32, copy=True)
    ones = np.ones(2 * radius + 1, dtype=np.float32)
    out = scipy.ndimage.correlate1d(x, ones, axis=-1, mode="reflect")
    return scipy.ndimage.correlate1d(out, ones, axis=-2, mode="reflect")


@dataclass(frozen=True)
class SideMoments:
    """Windowed moments of one side of a pair: a source frame's bank against a target frame.

    ``p[k]`` for every level ``k``; ``q[k]`` and ``r[k]`` for every interval ``[k, k+1]``.
    """

    p: FloatArray
    q: FloatArray
    r: FloatArray


def side_moments(levels: FloatArray, target: FloatArray, radius: int) -> SideMoments:
    """The three moment families of the docstring, for levels ``L_0 … L_{M-1}`` of the source."""
    e = levels - target[None]
    d = levels[1:] - levels[:-1]
    return SideMoments(
        p=window_sum(e * e, radius),
        q=window_sum(e[:-1] * d, radius),
        r=window_sum(d * d, radius),
    )


def data_term(
    delta_sigma: NDArray,
    negative: SideMoments,
    positive: SideMoments,
    bank: BlurBank,
) -> NDArray[np.float64]:
    """``Φ(y, Δσ(y))`` of Eq. 25 for a per-pixel candidate map.

    ``negative`` holds frame 1's bank against frame 2 (Eq. 23), ``positive`` frame 2's bank
    against frame 1 (Eq. 22).
    """
    p, q, r, a, _ = _gather(delta_sigma, negative, positive, bank)
    return p + 2.0 * a * q + a * a * r


def slope_energy(
    delta_sigma: NDArray, negative: SideMoments, positive: SideMoments, bank: BlurBank
) -> NDArray[np.float64]:
    """``Σ_W (∂Î/∂u)² = R_k/Δt_k²`` at the candidate: how strongly the prediction moves with
    ``u = Δσ|Δσ|``, the denominator of the least-squares variance of ``u``."""
    _, _, r, _, dt = _gather(delta_sigma, negative, positive, bank)
    return r / (dt * dt)


def _gather(
    delta_sigma: NDArray, negative: SideMoments, positive: SideMoments, bank: BlurBank
) -> tuple[NDArray, ...]:
    """Per-pixel ``P_k, Q_k, R_k``, blend weight ``a`` and interval width ``Δt_k`` at ``Δσ``."""
    t = np.asarray(delta_sigma, dtype=np.float64) ** 2
    var = bank.variances

    def side(m: SideMoments) -> list[NDArray]:
        k, a = bank.interpolation(t, n_levels=m.p.shape[0])
        kk = k[None]
        return [np.take_along_axis(m.p, kk, 0)[0], np.take_along_axis(m.q, kk, 0)[0],
                np.take_along_axis(m.r, kk, 0)[0], a, var[k + 1] - var[k]]

    positive_side = np.asarray(delta_sigma) >= 0
    return tuple(np.where(positive_side, pv, nv)
                 for pv, nv in zip(side(positive), side(negative), strict=True))


def select_windows(
    fields: Sequence[NDArray],
    residual: NDArray,
    confidence: NDArray,
    noise_sigma: float,
    params: GeometricParams,
) -> list[NDArray]:
    """Shiftable windows: where the centred window fails, take a window beside the pixel.

    Near a depth edge a centred window straddles two depths and no single ``Δσ`` explains it:
    its best residual is far above the noise. A window shifted to one side of the edge fits
    to the noise. Elsewhere a shifted window would only report the depth ``R`` px away, so
    the centred window stays unless

    - its mean squared residual exceeds ``γ·σ_n²`` (``γ = window_switch_noise``), and
    - a shifted window's residual is below ``1/(1 + margin)`` of the best so far, with at least
      half the centred window's confidence (a textureless window fits noise and nothing else).

    Residuals are compared with the noise, not with each other's contrast: windows at other
    depths carry other amounts of texture, so their raw fits are not comparable, but a fit at
    the noise level means the same everywhere.

    The search of a window centred at ``y + o`` is the centred search of pixel ``y + o`` (same
    moments, same ``[α, β]``), so the chosen window's results are gathered from there:
    ``fields`` at ``y + o*(y)``, clamped to the image. Every backend runs the centred search
    and then this selection.
    """
    offsets = params.window_offsets
    if len(offsets) == 1:
        return list(fields)
    reach = max(max(abs(dy), abs(dx)) for dy, dx in offsets)
    h, w = residual.shape

    def shifted(a: NDArray) -> list[NDArray]:
        """``a`` at ``y + o`` for every offset, clamped to the image (views of one pad)."""
        padded = np.pad(a, reach, mode="edge")
        return [padded[reach + dy : reach + dy + h, reach + dx : reach + dx + w]
                for dy, dx in offsets]

    failed = residual > params.window_switch_noise * noise_sigma**2
    res, conf = shifted(residual), shifted(confidence)
    best, choice = residual, np.zeros((h, w), np.intp)
    for o in range(1, len(offsets)):
        better = failed & (res[o] * (1.0 + params.window_switch_margin) < best) & (
            conf[o] >= 0.5 * confidence)
        best = np.where(better, res[o], best)
        choice = np.where(better, o, choice)
    out = []
    for f in fields:
        views = shifted(f)
        chosen = views[0].copy()
        for o in range(1, len(offsets)):
            np.copyto(chosen, views[o], where=choice == o)
        out.append(chosen)
    return out


def select_stack_windows(
    found: StackSearch, noise_sigma: float, params: GeometricParams
) -> StackSearch:
    """:func:`select_windows` for every pair of a centred stack search (every backend)."""
    out = [np.empty_like(a) for a in (found.delta_sigma, found.residual, found.confidence)]
    for p in range(found.delta_sigma.shape[0]):
        fields = (found.delta_sigma[p], found.residual[p], found.confidence[p])
        chosen = select_windows(fields, found.residual[p], found.confidence[p], noise_sigma,
                                params)
        for a, c in zip(out, chosen, strict=True):
            a[p] = c
    return StackSearch(*out)


@dataclass(frozen=True)
class SearchResult:
    delta_sigma: NDArray[np.float64]
    phi_min: NDArray[np.float64]
    phi_mean_first_level: NDArray[np.float64]


def multiscale_search(
    phi: Callable[[NDArray], NDArray],
    alpha: float,
    beta: float,
    shape: tuple[int, ...],
    params: GeometricParams,
) -> SearchResult:
    """Steps 1-5 of §2.2.2 on every pixel at once.

    ``phi`` maps a per-pixel candidate map to ``Φ``. Ties go to the smallest index.
    """
    n = params.points
    lo = np.full(shape, alpha, dtype=np.float64)
    hi = np.full(shape, beta, dtype=np.float64)
    steps = np.arange(n + 1, dtype=np.float64).reshape((n + 1,) + (1,) * len(shape)) / n
    for level in range(search_level_count(beta - alpha, n, params.epsilon)):
        grid = lo[None] + (hi - lo)[None] * steps  # Eq. 38
        values = np.stack([phi(g) for g in grid])
        best = np.argmin(values, axis=0)
        delta = np.take_along_axis(grid, best[None], 0)[0]
        phi_min = np.take_along_axis(values, best[None], 0)[0]
        if level == 0:
            mean0 = values.mean(axis=0)
        lo = np.take_along_axis(grid, np.maximum(best - 1, 0)[None], 0)[0]
        hi = np.take_along_axis(grid, np.minimum(best + 1, n)[None], 0)[0]
    return SearchResult(delta, phi_min, mean0)


def confidence(
    result: SearchResult,
    slope: NDArray,
    alpha: float,
    beta: float,
    params: GeometricParams,
    noise_sigma: float,
) -> NDArray[np.float64]:
    """``c = c_Φ·c_u`` in ``[0, 1]`` (module docstring): low where texture cannot judge blur."""
    area = params.window_area
    floor = params.noise_weight * area * noise_sigma**2
    mean0 = result.phi_mean_first_level
    contrast = np.clip((mean0 - result.phi_min) / (mean0 + floor + 1e-30), 0.0, 1.0)
    residual_var = np.maximum(result.phi_min / area, noise_sigma**2)
    span = params.precision_scale * (beta * abs(beta) - alpha * abs(alpha))
    var_u = residual_var / np.maximum(slope, 1e-30)
    return contrast / (1.0 + var_u / span**2)


@dataclass(frozen=True)
class StackSearch:
    """Per-pair outputs, each ``(P, H, W)``: ``Δσ``, mean squared residual, confidence."""

    delta_sigma: FloatArray
    residual: FloatArray
    confidence: FloatArray


def search_stack(
    frames: FloatArray,
    pairs: Sequence[tuple[int, int]],
    intervals: Sequence[tuple[float, float]],
    bank: BlurBank,
    params: GeometricParams,
    noise_sigma: float,
) -> StackSearch:
    """Run the search for every pair ``(i, j)`` of a stack ``(N, H, W)``.

    Each frame is blurred once, up to the deepest level any of its pairs needs, and the levels
    are dropped once no later pair reads them.
    """
    frames = np.asarray(frames, dtype=np.float32)
    shape = frames.shape[1:]
    need = _levels_needed(pairs, intervals, bank)
    last_use = {f: max(p for p, pr in enumerate(pairs) if f in pr) for f in need}
    cache: dict[int, FloatArray] = {}

    def levels(f: int) -> FloatArray:
        if f not in cache:
            cache[f] = blur_levels(frames[f], bank, need[f])
        return cache[f]

    out = [np.empty((len(pairs),) + shape, np.float32) for _ in range(3)]
    for p, ((i, j), (alpha, beta)) in enumerate(zip(pairs, intervals, strict=True)):
        neg = side_moments(levels(i), frames[j], params.window_radius)
        pos = side_moments(levels(j), frames[i], params.window_radius)
        result = multiscale_search(
            lambda d, neg=neg, pos=pos: data_term(d, neg, pos, bank), alpha, beta, shape, params
        )
        slope = slope_energy(result.delta_sigma, neg, pos, bank)
        out[0][p] = result.delta_sigma
        out[1][p] = result.phi_min / params.window_area
        out[2][p] = confidence(result, slope, alpha, beta, params, noise_sigma)
        for f in [f for f, last in last_use.items() if last == p]:
            cache.pop(f, None)
    return select_stack_windows(StackSearch(*out), noise_sigma, params)


@dataclass(frozen=True)
class PairFields:
    """Per-pair fields of a fused stack, each ``(P, H, W)``: the search's ``Δσ``, mean squared
    residual and confidence after the window selection (the confidence 0 where the pair has
    no depth), and the pair's depth (Eq. 29, NaN where no depth is consistent with ``Δσ``)."""

    delta_sigma: FloatArray
    residual: FloatArray
    confidence: FloatArray
    depth: FloatArray


@dataclass(frozen=True)
class DepthStack:
    """Fused depth and confidence ``(H, W)``; the per-pair fields only when asked for."""

    depth: FloatArray
    confidence: FloatArray
    pairs: PairFields | None = None


def check_depth_stack(pairs: Sequence[tuple[int, int]], depth_maps: Sequence[PairDepthMap],
                      bins: int) -> None:
    """The arguments of :func:`depth_stack` that every backend checks before it starts."""
    if len(depth_maps) != len(pairs):
        raise ValueError(f"{len(depth_maps)} depth maps for {len(pairs)} pairs")
    if not bins >= 1:
        raise ValueError(f"bins must be >= 1, got {bins}")


def depth_stack(
    frames: NDArray,
    pairs: Sequence[tuple[int, int]],
    intervals: Sequence[tuple[float, float]],
    bank: BlurBank,
    params: GeometricParams,
    noise_sigma: float,
    depth_maps: Sequence[PairDepthMap],
    depth_range: tuple[float, float],
    bins: int = 32,
    min_confidence: float = 0.05,
    *,
    scale: float = 1.0,
    keep_pairs: bool = False,
) -> DepthStack:
    """The geometric method on a stack ``(N, H, W)``: depth and confidence (§2.2, §3).

    The composition of :func:`search_stack` (with the window selection), Eq. 29 per pair
    (``depth_maps``, :meth:`kernels.optics.Sweep.depth_map`) and the K-pair fusion of
    :func:`kernels.fusion.fuse_pair_depths`; the fast backends run it in their kernels.
    ``frames`` are taken times ``scale`` (``1/65535`` for uint16 frames, say).
    """
    check_depth_stack(pairs, depth_maps, bins)
    frames = np.asarray(frames).astype(np.float32) * np.float32(scale)
    found = search_stack(frames, pairs, intervals, bank, params, noise_sigma)
    depths = np.empty_like(found.delta_sigma)
    for p, m in enumerate(depth_maps):
        depths[p] = m(found.delta_sigma[p])
    confidence = np.where(np.isfinite(depths), found.confidence, 0).astype(np.float32)
    depth, fused = fuse_pair_depths(depths, confidence, depth_range, bins, min_confidence)
    kept = PairFields(found.delta_sigma, found.residual, confidence, depths) \
        if keep_pairs else None
    return DepthStack(depth, fused, kept)


def _levels_needed(
    pairs: Sequence[tuple[int, int]],
    intervals: Sequence[tuple[float, float]],
    bank: BlurBank,
) -> dict[int, int]:
    """Bank levels each frame must provide: frame ``i`` serves ``Δσ < 0``, ``j`` ``Δσ > 0``."""
    need: dict[int, int] = {}
    for (i, j), (alpha, beta) in zip(pairs, intervals, strict=True):
        if max(abs(alpha), abs(beta)) > bank.max_delta_sigma * (1 + 1e-9):
            raise ValueError(
                f"pair ({i}, {j}) searches |Δσ| up to {max(abs(alpha), abs(beta)):.3f} px but "
                f"the blur bank reaches {bank.max_delta_sigma:.3f} px"
            )
        need[i] = max(need.get(i, 2), bank.levels_for(max(-alpha, 0.0)))
        need[j] = max(need.get(j, 2), bank.levels_for(max(beta, 0.0)))
    return need


def k_pairs(n_frames: int, k: int) -> list[tuple[int, int]]:
    """The pairs ``(I_i, I_{i+K})``, ``i = 0 … N−K−1`` (§3, step 1)."""
    if not 1 <= k < n_frames:
        raise ValueError(f"k must be in [1, {n_frames - 1}] for {n_frames} frames, got {k}")
    return [(i, i + k) for i in range(n_frames - k)]
