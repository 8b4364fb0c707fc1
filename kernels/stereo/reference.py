"""Three-view stereo, DERS style (thesis 003, §3.2.1): the NumPy reference.

Three views, left, centre and right, lie equally spaced on a horizontal baseline. A centre pixel
``x`` with disparity ``d`` shows the point seen at ``x + d`` in the left view and ``x − d`` in the
right one (CONTRACT §6); larger is nearer, and ``d`` may be negative. Disparities are the labels
``d_i = d_min + i``, ``i = 0 … D − 1``.

The integer part (what every backend computes, bit for bit):

1. **Views to integers.** The three views share one linear map onto ``0 … LEVELS − 1``
   (:func:`quantize_views`).
2. **Costs, Eq. 34.** DERS's block matching: a 3×3 window around the centre pixel ``P`` with the
   soft-segmentation weights ``W(P, P') = exp(−|I(P) − I(P')|/γc − |P − P'|/γd)`` of the centre
   view, held as integers ``round(WEIGHT_ONE·W)`` in a table over ``|ΔI|`` and the three
   distances ``0, 1, √2``. Against the left view, the weighted mean absolute difference
   ``C_L(P, d) = (Σ W·|I_C(P') − I_L(P' + d)| · R) >> 15`` with ``R = ⌊COST_SCALE·2^15/Σ W⌋``
   (``COST_SCALE`` quanta per grey level; one reciprocal per pixel instead of a division per
   label); against the right one ``P' − d``.
   Window taps outside the image repeat the edge pixel (rows and columns are clamped, then the
   shift is applied and clamped again). A side view whose match of ``P`` itself falls outside
   the image costs ``COST_MAX``. Left and right are combined by the minimum: a point hidden in
   one side view is usually visible in the other (DERS's reason for three views).
3. **Semi-global aggregation.** DERS minimises ``E = E_data + λ·E_smooth`` (Eq. 35-37) by graph
   cuts; here the same kind of energy is minimised along 4 or 8 straight paths (Hirschmüller's
   SGM), which is much faster and as good on these scenes. Along a path ``r``:
   ``L_r(p, d) = C(p, d) + min(L_r(q, d), L_r(q, d ± 1) + P1, m + P2(p)) − m`` with ``q = p − r``
   and ``m = min_k L_r(q, k)``; a path's first pixel has ``L_r = C``. The jump penalty falls
   across intensity edges (Eq. 37's ρ): ``P2(p) = max(P1, ⌊P2·T/(T + |I(p) − I(q)|)⌋)``.
   ``S = Σ_r L_r``.
4. **Winners** (:class:`StereoMatch`): per pixel the least ``S`` (ties to the smallest label),
   ``S`` at its two neighbours and the least ``S`` two or more labels away; and, for the
   left-right check, the winners seen from the side views: for a right-view pixel ``x'`` the
   label ``i`` that minimises ``S(x' + d_i, i)``, for a left-view pixel ``x''`` the one that
   minimises ``S(x'' − d_i, i)``.

The float post-steps (:func:`refine`), shared by every backend: sub-pixel refinement (an
equiangular fit to the three ``S`` around the winner), the left-right consistency check (a
winner is consistent if the left or the right view sees it back within ``lr_tolerance``
labels), the
confidence ``(1 − S_best/S_second)`` where consistent and 0 elsewhere, and DERS's final 3×3
median (its step f).

Halo: the costs read one pixel around each pixel, but SGM's paths cross the whole image, so
no finite halo makes a tile equal the whole image: stereo runs on whole frames (the pipeline
runs it as one tile). Memory: the cost volume (2 bytes) and the path sums (2 bytes on the fast
backends, 4 here) per pixel and label.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kernels.lazy_import import LazyModule

cv2 = LazyModule("cv2")  # imported on first use: most commands never call it

IntArray = NDArray[np.int32]

LEVELS = 1024  # grey levels of the integer views
WEIGHT_ONE = 64  # W(P, P) = 1 in integer weight units
COST_SCALE = 4  # cost quanta per grey level
COST_MAX = COST_SCALE * (LEVELS - 1)  # the cost of a side view whose match leaves the image
RECIP_SHIFT = 15  # ⌊COST_SCALE·num/ΣW⌋ as (num·R) >> 15 with R = ⌊2^17/ΣW⌋: no division per label
RECIP_ONE = COST_SCALE << RECIP_SHIFT
SUM_MAX = 65535  # the aggregated costs S fit 16 bits unsigned (StereoParams bounds P2)
TAPS = tuple((oy, ox) for oy in (-1, 0, 1) for ox in (-1, 0, 1))  # the 3×3 window of Eq. 34
DIRECTIONS = {4: ((0, 1), (0, -1), (1, 0), (-1, 0)),
              8: ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))}
SUBPIXEL = ("parabola", "equiangular")


@dataclass(frozen=True)
class StereoParams:
    """Parameters of the three-view stereo (defaults chosen on a tuning scene, see STEREO.md).

    ``gamma_c`` is in units of the views' common grey range (1 = from black to white), ``gamma_d``
    in pixels; ``p1``, ``p2`` in cost quanta (``COST_SCALE`` per grey level of ``LEVELS``),
    ``p2_edge`` in grey levels.
    """

    gamma_c: float = 0.1
    gamma_d: float = 4.0
    p1: int = 64
    p2: int = 800
    p2_edge: int = 48
    paths: int = 4
    subpixel: str = "equiangular"
    lr_tolerance: int = 1
    median: bool = True

    def __post_init__(self) -> None:
        if not (self.gamma_c > 0 and self.gamma_d > 0):
            raise ValueError(f"gamma_c and gamma_d must be > 0, got {self.gamma_c}, "
                             f"{self.gamma_d}")
        if not 0 <= self.p1 <= self.p2:
            raise ValueError(f"need 0 <= p1 <= p2, got p1={self.p1}, p2={self.p2}")
        if self.paths not in DIRECTIONS:
            raise ValueError(f"paths must be 4 or 8, got {self.paths}")
        if self.paths * (COST_MAX + self.p2) > SUM_MAX:
            # L_r <= COST_MAX + P2 on every path: the fast backends sum the paths in 16 bits
            raise ValueError(f"p2 must be at most {SUM_MAX // self.paths - COST_MAX} with "
                             f"{self.paths} paths, got {self.p2}")
        if self.p2_edge < 1:
            raise ValueError(f"p2_edge must be >= 1, got {self.p2_edge}")
        if self.subpixel not in SUBPIXEL:
            raise ValueError(f"subpixel must be one of {', '.join(SUBPIXEL)}, "
                             f"got {self.subpixel!r}")
        if self.lr_tolerance < 0:
            raise ValueError(f"lr_tolerance must be >= 0, got {self.lr_tolerance}")

    @property
    def directions(self) -> tuple[tuple[int, int], ...]:
        return DIRECTIONS[self.paths]


def check_views(left: NDArray, center: NDArray, right: NDArray,
                disparity_range: tuple[int, int]) -> tuple[int, int]:
    """The views' shape ``(H, W)`` after checking them and the label range."""
    shapes = {np.shape(left), np.shape(center), np.shape(right)}
    if len(shapes) != 1 or len(np.shape(center)) != 2:
        raise ValueError(f"the three views must be 2-D and of one shape, got "
                         f"{[np.shape(a) for a in (left, center, right)]}")
    d_min, d_max = disparity_range
    if int(d_min) != d_min or int(d_max) != d_max or d_max < d_min:
        raise ValueError(f"disparity_range must be integers min <= max, got {disparity_range}")
    return np.shape(center)


def quantize_views(left: NDArray, center: NDArray,
                   right: NDArray) -> tuple[IntArray, IntArray, IntArray]:
    """The views on ``0 … LEVELS − 1`` by one linear map, from their common minimum to maximum."""
    views = [np.asarray(v, np.float64) for v in (left, center, right)]
    lo = min(float(v.min()) for v in views)
    hi = max(float(v.max()) for v in views)
    scale = (LEVELS - 1) / (hi - lo) if hi > lo else 0.0
    return tuple(np.clip(np.rint((v - lo) * scale), 0, LEVELS - 1).astype(np.int32)
                 for v in views)


def weight_table(params: StereoParams) -> IntArray:
    """``table[c, |ΔI|] = round(WEIGHT_ONE·exp(−|ΔI|/γc − δ_c/γd))``, ``δ = (0, 1, √2)``
    (Eq. 34)."""
    diff = np.arange(LEVELS, dtype=np.float64) / ((LEVELS - 1) * params.gamma_c)
    dist = np.array([0.0, 1.0, math.sqrt(2.0)])[:, None] / params.gamma_d
    return np.rint(WEIGHT_ONE * np.exp(-diff[None] - dist)).astype(np.int32)


def tap_class(oy: int, ox: int) -> int:
    """Distance class of a window tap: 0 centre, 1 edge neighbour, 2 corner."""
    return abs(oy) + abs(ox)


def cost_volume(left: IntArray, center: IntArray, right: IntArray,
                disparity_range: tuple[int, int], params: StereoParams) -> NDArray[np.int16]:
    """``C(y, x, i) = min(C_L, C_R)`` of Eq. 34 for the integer views, ``(H, W, D)`` int16."""
    h, w = check_views(left, center, right, disparity_range)
    d_min, d_max = (int(v) for v in disparity_range)
    table = weight_table(params)
    x = np.arange(w)
    rows = [np.clip(np.arange(h) + oy, 0, h - 1) for oy, _ in TAPS]
    cols = [np.clip(x + ox, 0, w - 1) for _, ox in TAPS]
    taps = [center[r][:, c] for r, c in zip(rows, cols, strict=True)]
    weights = [table[tap_class(oy, ox)][np.abs(t - center)]
               for (oy, ox), t in zip(TAPS, taps, strict=True)]
    recip = RECIP_ONE // np.sum(weights, axis=0)
    out = np.empty((h, w, d_max - d_min + 1), np.int16)
    for i, d in enumerate(range(d_min, d_max + 1)):
        sides = []
        for view, shift in ((left, d), (right, -d)):
            num = np.zeros((h, w), np.int64)
            for r, c, t, wt in zip(rows, cols, taps, weights, strict=True):
                num += wt * np.abs(t - view[r][:, np.clip(c + shift, 0, w - 1)])
            cost = (num * recip) >> RECIP_SHIFT
            inside = (x + shift >= 0) & (x + shift < w)
            sides.append(np.where(inside[None], cost, COST_MAX))
        out[..., i] = np.minimum(sides[0], sides[1])
    return out


def jump_penalty(center: IntArray, prev: IntArray, params: StereoParams) -> IntArray:
    """``P2(p) = max(P1, ⌊P2·T/(T + |I(p) − I(q)|)⌋)``."""
    t = params.p2_edge
    return np.maximum(params.p1, (params.p2 * t) // (t + np.abs(center - prev)))


def path_costs(cost: NDArray[np.int16], center: IntArray, direction: tuple[int, int],
               params: StereoParams) -> IntArray:
    """``L_r`` of one path direction ``r = (dy, dx)`` over the whole volume, ``(H, W, D)`` int32.

    The recursion runs along ``x`` when ``dx ≠ 0`` (vectorised over rows, the predecessor row
    offset by ``dy``) and along ``y`` when ``dx = 0``.
    """
    dy, dx = direction
    c = np.asarray(cost, np.int32)
    img = np.asarray(center, np.int32)
    if dx == 0:  # run along y: transpose so that the recursion is along axis 1
        return path_costs(c.transpose(1, 0, 2), img.T, (0, dy), params).transpose(1, 0, 2)
    h, w, n = c.shape
    out = np.empty_like(c)
    order = range(w) if dx > 0 else range(w - 1, -1, -1)
    ys = np.arange(h)
    yp = ys - dy
    has = (yp >= 0) & (yp < h)
    ypc = np.clip(yp, 0, h - 1)
    big = np.iinfo(np.int32).max // 2
    for step, x in enumerate(order):
        if step == 0:
            out[:, x] = c[:, x]
            continue
        prev = out[ypc, x - dx]  # (h, n)
        m = prev.min(axis=1, keepdims=True)
        p2 = jump_penalty(img[:, x], img[ypc, x - dx], params)[:, None]
        shifted = np.full((h, n + 2), big, np.int32)
        shifted[:, 1:-1] = prev
        best = np.minimum(np.minimum(prev, m + p2),
                          np.minimum(shifted[:, :-2], shifted[:, 2:]) + params.p1)
        out[:, x] = np.where(has[:, None], c[:, x] + best - m, c[:, x])
    return out


def aggregate(cost: NDArray[np.int16], center: IntArray, params: StereoParams) -> IntArray:
    """``S = Σ_r L_r`` over the ``params.paths`` directions, ``(H, W, D)`` int32."""
    total = np.zeros(cost.shape, np.int32)
    for direction in params.directions:
        total += path_costs(cost, center, direction, params)
    return total


@dataclass(frozen=True)
class StereoMatch:
    """The integer winners of the aggregated costs ``S`` (module docstring, step 4).

    ``s_best`` is the least ``S``, ``s_prev``/``s_next`` are ``S`` at ``best ∓ 1`` (at ``best``
    itself on the range's ends), ``s_second`` the least ``S`` two or more labels from ``best``
    (``s_best`` if there is none); ``view_left``/``view_right`` the winners seen from the side
    views (−1 where no label maps into the image).
    """

    d_min: int
    labels: int
    best: IntArray
    s_best: IntArray
    s_prev: IntArray
    s_next: IntArray
    s_second: IntArray
    view_left: IntArray
    view_right: IntArray

    def arrays(self) -> dict[str, IntArray]:
        return {k: getattr(self, k) for k in WINNER_ARRAYS}


WINNER_ARRAYS = ("best", "s_best", "s_prev", "s_next", "s_second", "view_left", "view_right")


def winners(total: IntArray, d_min: int) -> StereoMatch:
    """Step 4 of the module docstring on an aggregated volume ``S`` ``(H, W, D)``."""
    h, w, n = total.shape
    best = np.argmin(total, axis=2).astype(np.int32)

    def take(vol: NDArray, k: IntArray) -> IntArray:
        return np.take_along_axis(vol, k[..., None], 2)[..., 0].astype(np.int32)

    s_best = take(total, best)
    labels = np.arange(n)
    far = np.abs(labels[None, None] - best[..., None]) >= 2
    big = np.iinfo(np.int32).max
    s_second = np.where(far, total, big).min(axis=2)
    s_second = np.where(s_second == big, s_best, s_second).astype(np.int32)

    def seen_from(sign: int) -> IntArray:
        # a side-view pixel u sees centre pixel u + sign·d_i at label i
        x = np.arange(w)[:, None] + sign * (d_min + labels[None])  # (W, D)
        inside = (x >= 0) & (x < w)
        vals = total[:, np.clip(x, 0, w - 1), labels[None]]  # (H, W, D)
        vals = np.where(inside[None], vals, big)
        win = np.argmin(vals, axis=2).astype(np.int32)
        return np.where(inside.any(axis=1)[None], win, -1).astype(np.int32)

    return StereoMatch(int(d_min), n, best, s_best, s_prev=take(total, np.maximum(best - 1, 0)),
                       s_next=take(total, np.minimum(best + 1, n - 1)), s_second=s_second,
                       view_left=seen_from(-1), view_right=seen_from(+1))


def match(left: IntArray, center: IntArray, right: IntArray, disparity_range: tuple[int, int],
          params: StereoParams) -> StereoMatch:
    """Steps 2-4 on integer views: costs, aggregation, winners."""
    cost = cost_volume(left, center, right, disparity_range, params)
    return winners(aggregate(cost, center, params), int(disparity_range[0]))


@dataclass(frozen=True)
class StereoResult:
    """The centre view's disparity (px, float32) and its confidence in ``[0, 1]``."""

    disparity: NDArray[np.float32]
    confidence: NDArray[np.float32]


def subpixel_offset(m: StereoMatch, method: str) -> NDArray[np.float64]:
    """Offset in ``[−½, ½]`` of the minimum of ``S`` from the winning label, from
    ``S(best − 1), S(best), S(best + 1)``.

    ``equiangular``: the crossing of two lines of equal and opposite slope, which suits costs of
    absolute differences (V-shaped near their minimum); ``parabola``: the vertex of the parabola
    through the three. ``S`` rather than the raw costs: on noisy views the raw costs' minima
    scatter, while ``S`` carries a small bias towards whole labels (pixel locking, up to about
    0.15 px; ``tests/test_stereo_reference.py``). 0 on the range's ends.
    """
    a, b, c = (x.astype(np.float64) for x in (m.s_prev, m.s_best, m.s_next))
    inner = (m.best > 0) & (m.best < m.labels - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        if method == "parabola":
            offset = (a - c) / (2.0 * (a - 2.0 * b + c))
        else:
            offset = (a - c) / (2.0 * np.maximum(a - b, c - b))
    return np.where(inner & np.isfinite(offset), np.clip(offset, -0.5, 0.5), 0.0)


def lr_consistent(m: StereoMatch, tolerance: int) -> NDArray[np.bool_]:
    """Whether the left or the right view sees the centre's winner back within ``tolerance``."""
    h, w = m.best.shape
    x = np.arange(w)[None]
    d = m.d_min + m.best
    ok = np.zeros((h, w), bool)
    for view, u in ((m.view_left, x + d), (m.view_right, x - d)):
        inside = (u >= 0) & (u < w)
        seen = np.take_along_axis(view, np.clip(u, 0, w - 1), 1)
        ok |= inside & (seen >= 0) & (np.abs(seen - m.best) <= tolerance)
    return ok


def refine(m: StereoMatch, params: StereoParams) -> StereoResult:
    """The float post-steps of the module docstring: sub-pixel, LR check, confidence, median."""
    disparity = (m.d_min + m.best + subpixel_offset(m, params.subpixel)).astype(np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        peak = 1.0 - m.s_best.astype(np.float64) / m.s_second
    peak = np.where(m.s_second > 0, np.clip(peak, 0.0, 1.0), 0.0)
    confidence = np.where(lr_consistent(m, params.lr_tolerance), peak, 0.0).astype(np.float32)
    if params.median and min(disparity.shape) >= 3:
        disparity = cv2.medianBlur(disparity, 3)
    return StereoResult(disparity, confidence)


Matcher = Callable[[IntArray, IntArray, IntArray, tuple[int, int], StereoParams], StereoMatch]


def stereo_disparity(left: NDArray, center: NDArray, right: NDArray,
                     disparity_range: tuple[int, int], params: StereoParams,
                     matcher: Matcher = match) -> StereoResult:
    """The whole method on three views: integer views, ``matcher`` (this module's
    :func:`match` or a fast backend's ``stereo_match``), then :func:`refine`."""
    check_views(left, center, right, disparity_range)
    lq, cq, rq = quantize_views(left, center, right)
    return refine(matcher(lq, cq, rq, disparity_range, params), params)
