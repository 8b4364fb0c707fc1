"""What the fast backends of the Δσ search share: the work plan of a stack, strips and tables.

The fast backends (:mod:`kernels.geometric.taichi`, :mod:`kernels.geometric.opencl`) compute
exactly what :func:`kernels.geometric.reference.search_stack` specifies, organised for speed:

- **Strips.** The image is processed in horizontal strips of output rows. For a strip, every
  frame's bank levels are computed once, on the strip rows plus the window halo, and read by
  both pairs that use the frame. Only one strip's levels exist at a time, so memory is bounded
  by the strip height, not the image.
- **Exact window sums.** Window sums slide down the rows (and, in Taichi, along them); they
  are kept as 64-bit integer sums of squares quantised to :func:`quantum_scale`, so a sum does not
  depend on where it started: a tile gives exactly the whole image's result.
- **Moments.** Per pair and side, only ``P_k = Σ_W (L_k − T)²`` and ``R_k = Σ_W (L_{k+1} − L_k)²``
  are formed. ``P_{k+1} = P_k + 2Q_k + R_k`` holds exactly, so the reference's quadratic in the
  blend weight ``a`` is evaluated as ``Φ = (1 − a)·P_k + a·P_{k+1} − a(1 − a)·R_k``: the same
  function with one window sum fewer per level (rounding differs at float32 level).
- **Edges.** Half-sample symmetric extension is a function of the index alone
  (:func:`reflect_index`), so a strip's padded input rows and columns are gathered with it and
  every kernel then runs without edge branches. A blur of the extended signal is itself the
  extension of the blurred signal, so window sums near the edge read the right values.
- **Level lookup.** The candidate ``Δσ`` is mapped to its bank interval through a table on a
  uniform grid in ``|Δσ|`` (:func:`level_table`), then corrected by comparisons with the bank
  variances: the reference's ``searchsorted``, without a binary search per candidate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kernels.geometric.reference import GeometricParams, _levels_needed, search_level_count
from kernels.scale_space import BlurBank


@dataclass(frozen=True)
class PairPlan:
    """One pair: frames ``(i, j)``, interval ``[α, β]``, bank levels per side, search depth."""

    i: int
    j: int
    alpha: float
    beta: float
    n_neg: int  # levels of frame i used against frame j (Δσ < 0, Eq. 23)
    n_pos: int  # levels of frame j used against frame i (Δσ ≥ 0, Eq. 22)
    search_levels: int
    inv_span2: float  # 1 / (τ·U)² of the precision factor


@dataclass(frozen=True)
class StackPlan:
    """Everything a fast backend needs besides the pixels."""

    pairs: tuple[PairPlan, ...]
    need: dict[int, int]  # bank levels each frame provides
    bank_levels: int  # levels of the bank that any frame uses
    r_max: int  # widest kernel radius among those levels
    window_radius: int
    points: int
    area: int
    noise_floor: float  # κ·|W|·σ_n²
    noise_var: float  # σ_n²

    @property
    def pad(self) -> int:
        """How far a strip's input reaches beyond its output rows and columns."""
        return self.r_max + self.window_radius

    @property
    def max_sides(self) -> int:
        """The most side-levels (``n_neg + n_pos``) of any pair."""
        return max(p.n_neg + p.n_pos for p in self.pairs)


def plan_stack(
    pairs: Sequence[tuple[int, int]],
    intervals: Sequence[tuple[float, float]],
    bank: BlurBank,
    params: GeometricParams,
    noise_sigma: float,
) -> StackPlan:
    """The work plan of :func:`kernels.geometric.reference.search_stack` for these pairs.

    Raises the reference's ``ValueError`` when the bank does not cover a pair's interval.
    """
    need = _levels_needed(pairs, intervals, bank)
    plans = []
    for (i, j), (alpha, beta) in zip(pairs, intervals, strict=True):
        n_neg = bank.levels_for(max(-alpha, 0.0))
        n_pos = bank.levels_for(max(beta, 0.0))
        span = params.precision_scale * (beta * abs(beta) - alpha * abs(alpha))
        plans.append(PairPlan(
            int(i), int(j), float(alpha), float(beta), n_neg, n_pos,
            search_level_count(beta - alpha, params.points, params.epsilon),
            1.0 / span**2 if span != 0 else math.inf))
    levels = max(need.values())
    return StackPlan(
        pairs=tuple(plans), need=need, bank_levels=levels,
        r_max=max(bank.radii[:levels]), window_radius=params.window_radius,
        points=params.points, area=params.window_area,
        noise_floor=params.noise_weight * params.window_area * noise_sigma**2,
        noise_var=noise_sigma**2,
    )


@dataclass(frozen=True)
class FramePlanes:
    """Where each frame's bank levels live in a strip: one plane per (frame, level).

    ``order`` lists the frames read; ``plane_of[f]`` is the plane of frame ``f``'s level 0;
    plane ``z`` holds level ``z_level[z]`` of the ``z_frame[z]``-th frame of ``order``.
    """

    order: tuple[int, ...]
    plane_of: dict[int, int]
    z_frame: tuple[int, ...]
    z_level: tuple[int, ...]

    @classmethod
    def of(cls, plan: StackPlan) -> FramePlanes:
        order = tuple(sorted(plan.need))
        plane_of, z_frame, z_level = {}, [], []
        for slot, f in enumerate(order):
            plane_of[f] = len(z_level)
            for k in range(plan.need[f]):
                z_frame.append(slot)
                z_level.append(k)
        return cls(order, plane_of, tuple(z_frame), tuple(z_level))

    @property
    def n_planes(self) -> int:
        return len(self.z_level)


def quantum_scale(window_radius: int, frames: NDArray, scale: float = 1.0) -> float:
    """``1/quantum`` of the fast backends' integer window sums (a power of two).

    Squares of differences of frames in ``[0, 1]`` are at most 1; a window holds
    ``(2R + 1)²`` of them, and their sum in quanta must stay below ``2⁶³``. At ``2⁻⁴⁰`` a
    float32 square is kept to far below its own rounding, so the sums are exact and at least
    as precise as float32 running sums. Frames spanning more than 1 get a coarser quantum.

    The span is that of the values ``frames · scale``: for integer frames the span their type
    allows (so every tile of a stack gets the same quantum without looking at the pixels),
    for float frames the span found. The pipeline reads integer frames (and float frames
    scaled to ``[0, 1]``), so every tile of a stack uses the same quantum: integer sums do not
    depend on where a sliding sum starts, which is what makes a tile's result equal the whole
    image's.
    """
    if frames.dtype.kind in "ui":
        info = np.iinfo(frames.dtype)
        span = (float(info.max) - float(info.min)) * abs(scale)
    else:
        span = float(np.max(frames) - np.min(frames)) * abs(scale) if frames.size else 1.0
    bound = 2.0 ** math.ceil(math.log2(max(1.0, span) ** 2))
    room = (2**63 - 1) / ((2 * window_radius + 1) ** 2 * bound)
    return 2.0 ** min(40, math.floor(math.log2(room)))


def reflect_index(index: NDArray[np.integer], n: int) -> NDArray[np.intp]:
    """Half-sample symmetric extension (``scipy.ndimage`` ``mode="reflect"``) of any index.

    The extended signal has period ``2n``: ``… 1 0 | 0 1 … n−1 | n−1 …``.
    """
    m = np.mod(np.asarray(index, dtype=np.intp), 2 * n)
    return np.where(m >= n, 2 * n - 1 - m, m)


def padded_rows_cols(y0: int, y1: int, pad: int, height: int, width: int,
                     width_out: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Source rows and columns of a strip's padded input.

    Rows ``y0 − pad … y1 + pad − 1``; columns ``−pad … width_out + pad − 1`` (``width_out ≥
    width`` lets kernels run whole vector blocks past the right edge on valid data).
    """
    rows = reflect_index(np.arange(y0 - pad, y1 + pad), height)
    cols = reflect_index(np.arange(-pad, width_out + pad), width)
    return rows, cols


def level_table(bank: BlurBank, n_levels: int, cells: int = 1024) -> tuple[
        NDArray[np.int32], float]:
    """``table[c]``: the bank level ``k`` with ``t_k ≤ (c·h)² < t_{k+1}``, and ``1/h``.

    ``h`` spreads ``cells`` over ``[0, √t_top]``; callers step ``k`` up while
    ``t_{k+1} ≤ t`` (a cell narrower than the ladder's smallest step holds at most one level).
    """
    var = bank.variances[:n_levels]
    top = math.sqrt(var[-1]) * (1 + 1e-6)
    h = top / cells
    edges = (np.arange(cells) * h) ** 2
    table = np.searchsorted(var, edges, side="right") - 1
    return np.clip(table, 0, n_levels - 1).astype(np.int32), 1.0 / h


def strip_height(height: int, bytes_per_row: int, budget: int, window_radius: int,
                 preferred: int) -> int:
    """Output rows per strip: ``preferred`` (or the whole image), shrunk to fit ``budget``."""
    rows = min(height, preferred)
    fit = budget // max(bytes_per_row, 1) - 2 * window_radius
    return int(max(1, min(rows, fit)))
