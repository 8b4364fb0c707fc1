"""The Markov-random-field method of Ban et al. 2022, §2.1: the discrete model (NumPy reference).

A random field of labels over the pixels, each label a value ``v_l`` (here: depths, in % of the
working range, see :mod:`kernels.mrf.stack`), whose MAP estimate minimises (Eq. 6, 10-11)

    E(l) = Σ_p d_p(l_p) + λ Σ_{p~q} w_pq · min((v_{l_p} − v_{l_q})², T)

- **Data term** ``d_p(l)`` in nats: the negative log-likelihood of Eq. 9 (``δ = σ_n``), from the
  re-blur residual of Eq. 25 (:func:`data_volume`, the geometric method's exact moment form).
- **Prior**: the line process of Eq. 4-5 with the line field eliminated. A binary line ``ℓ`` on
  each edge costs ``λ·T`` when on and lets the quadratic term drop, so
  ``min_ℓ λ[(1 − ℓ)Δ² + ℓT] = λ·min(Δ², T)``: smooth where ``|Δ| < √T``, a fixed price for a step.
- **Line-field cue**: the coupling of the blur process to the intensity process's line field
  (Eq. 5) enters as a weight ``w_pq = 1 / (1 + (ΔI_pq / (s·c))²)`` from the stack's mean image,
  ``c`` the stack's median neighbour difference and ``s`` the ``edge_scale``; ``s = 0`` gives
  ``w = 1``.
- **Grid**: 4-connected.

Every energy is an integer (``ENERGY_SCALE`` quanta per nat; the pairwise table in
``WEIGHT_ONE`` quanta, edge weights in 1/``WEIGHT_ONE``, so their product is in quanta), so the
optimisers make the same decisions on every backend: ties go to the smallest label, and float
rounding never enters a comparison.

Optimisers: the schedule of :mod:`kernels.mrf.schedule` (annealing, then a quench) over
red-black (checkerboard) half-sweeps, so each half-sweep updates pixels that do not touch each
other. :class:`ReferenceSweeps` is the half-sweep every backend matches:

- **ICM**: every pixel takes the label of least local energy given its neighbours; the energy
  never increases, and the sweeps stop when a sweep changes nothing.
- **Simulated annealing**: a Gibbs sampler (heat bath) at temperature ``T_s`` on a geometric
  schedule ``T_s = T_0 (T_1/T_0)^{s/(n−1)}``, ``s = 0 … n−1``, then ICM sweeps at ``T = 0``
  (the quench). The conditional ``p(l) ∝ exp(−E_p(l)/T_s)`` is drawn exactly in integers: energies
  above the pixel's minimum fall into buckets of ``T_s/BUCKETS_PER_T`` and each bucket has a fixed
  integer weight (:func:`gibbs_weights`); the uniform variate is a counter-based hash of
  ``(seed, sweep, y, x)`` (:func:`random_u32`), so a run is reproducible bit for bit on any
  backend and for any tiling.

Both run coarse to fine (:func:`solve_coarse_to_fine`) on a pyramid of models that are exactly
¼ of the finer energy of block-constant labels.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kernels.geometric.reference import SideMoments
from kernels.mrf.schedule import (
    BUCKETS_PER_T,
    ENERGY_SCALE,
    Schedule,
    SolveResult,
    annealing_buckets,
    run_schedule,
)
from kernels.scale_space import BlurBank

WEIGHT_ONE = 256  # an edge weight of 1; the pairwise table is in WEIGHT_ONE quanta
DATA_MAX = 1 << 28  # clip of one data cost (4096 nats above the pixel's best label)
PAIR_MAX = 1 << 19  # clip of the pairwise table (2048 nats): local sums stay inside int32
OPTIMIZERS = ("icm", "sa")

IntArray = NDArray[np.int32]


@dataclass(frozen=True)
class MRFParams:
    """Parameters of the MRF method; depths in % of the working range (defaults tuned on
    rendered stacks, see README)."""

    levels: int = 64  # depth labels, evenly over the working range
    window_radius: int = 0  # the data term over (2R+1)² windows in the discrete model
    smoothness: float = 0.1  # λ, nats per (% of range)² of depth difference
    truncation: float = 50.0  # T, (% of range)²: a step costs a flat λT beyond √T
    edge_scale: float = 20.0  # line-field cue strength s; 0 switches it off
    optimizer: str = "icm"
    iterations: int = 30  # ICM: sweeps at most; SA: annealing sweeps
    quench: int = 10  # SA: ICM sweeps at most after annealing
    t_start: float = 2.0  # SA: T_0 in nats
    t_end: float = 0.05  # SA: T_{n−1} in nats
    t_refine: float = 0.1  # SA: T_0 on the pyramid levels below the coarsest
    converge: float = 1e-3  # SA: end annealing when a sweep gains less (nats per pixel); 0: off
    seed: int = 0
    scales: int = 4  # pyramid levels, coarse to fine (1: the full-resolution grid only)
    relax_truncation: float = 1.0  # refinement: lines where the MAP jumps by > √(this × T)
    membrane: float = 0.002  # refinement: λ₁, nats per (% of range)² between neighbours
    curvature: float = 10.0  # refinement: λ₂, nats per (% of range)² of second difference
    gauss_newton: int = 3  # refinement: outer Gauss-Newton steps
    relax: int = 100  # refinement: Chebyshev iterations per Gauss-Newton step
    evidence_scale: float = 3.0  # confidence: the evidence window's scale ℓ (px)
    noise_weight: float = 2.0  # confidence: κ, the multiple of the white-noise information
    ambiguity: float = 5.0  # confidence: δ, % of range; the window's data must prefer x to that
    precision_scale: float = 0.01  # confidence: τ, as a fraction of the working range

    def __post_init__(self) -> None:
        if not 2 <= self.levels <= 4096:
            raise ValueError(f"levels must be in [2, 4096], got {self.levels}")
        for name in ("window_radius", "gauss_newton", "relax"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("smoothness", "truncation", "edge_scale", "converge", "relax_truncation",
                     "membrane", "curvature", "noise_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {', '.join(OPTIMIZERS)}, "
                             f"got {self.optimizer!r}")
        if self.scales < 1:
            raise ValueError(f"scales must be >= 1, got {self.scales}")
        if self.iterations < 0 or self.quench < 0:
            raise ValueError("iterations and quench must be >= 0")
        if not 0 < self.t_end <= min(self.t_start, self.t_refine):
            raise ValueError(f"need 0 < t_end <= t_start and t_refine, got t_end {self.t_end}, "
                             f"t_start {self.t_start}, t_refine {self.t_refine}")
        for name in ("precision_scale", "evidence_scale", "ambiguity"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")

    def schedule(self, refine: bool = False) -> Schedule:
        """The optimiser's schedule; ``refine``: for a pyramid level below the coarsest, whose
        annealing starts from ``t_refine`` (it starts from good labels, which a hot start
        would only scramble)."""
        if self.optimizer == "icm":
            return Schedule((), self.iterations, self.seed)
        t0 = min(self.t_refine, self.t_start) if refine else self.t_start
        return Schedule(tuple(annealing_buckets(t0, self.t_end, self.iterations)),
                        self.quench, self.seed, self.converge)

    @property
    def total_sweeps(self) -> int:
        """The most sweeps one pyramid level runs: what bounds how far information travels."""
        if self.optimizer == "icm":
            return self.iterations
        return self.iterations + self.quench

    def optimiser_reach(self) -> int:
        """How far (fine px) the MAP of a pixel reads: ``S`` red-black sweeps on pyramid level
        ``k`` move information ``2^k (2S + 1)`` fine pixels (two pixels of the level per sweep,
        the ``+1`` for the block a coarse pixel averages); the sub-label step one more."""
        return 1 + sum((2 * self.total_sweeps + 1) << k for k in range(self.scales))


def pyramid_scales(shape: tuple[int, int], scales: int, min_side: int = 16) -> int:
    """How many pyramid levels an image of ``shape`` gets: at most ``scales``, and the coarsest
    no shorter than ``min_side``. Decide it once per image, so that every tile uses the same."""
    n, side = 1, min(shape)
    while n < scales and side >= 2 * min_side:
        side = -(-side // 2)
        n += 1
    return n


# --- the model -----------------------------------------------------------------------------


@dataclass(frozen=True)
class LabelModel:
    """The MRF in integers: what every backend's optimiser reads.

    ``values[l]`` is label ``l``'s value; ``data[y, x, l]`` is ``d_p(l)`` in quanta;
    ``pairwise[a, b]`` the prior of labels ``a, b`` in ``WEIGHT_ONE`` quanta; ``weight_x[y, x]``
    joins ``(y, x)`` and ``(y, x+1)``, ``weight_y[y, x]`` joins ``(y, x)`` and ``(y+1, x)``, in
    1/``WEIGHT_ONE``. An edge costs ``pairwise[a, b] · w``.
    """

    values: NDArray[np.float64]
    data: IntArray
    pairwise: IntArray
    weight_x: IntArray
    weight_y: IntArray

    @property
    def levels(self) -> int:
        return int(self.data.shape[2])

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.data.shape[0]), int(self.data.shape[1])


def data_volume(
    delta_sigma: NDArray[np.float64],
    negative: SideMoments,
    positive: SideMoments,
    bank: BlurBank,
) -> NDArray[np.float32]:
    """``Φ(y, Δσ_l)`` for every label, ``(H, W, L)``: the moment form of Eq. 25 at one ``Δσ``.

    Equal to :func:`kernels.geometric.reference.data_term` on a constant map, but each label
    reads one bank interval, so its cost is three array operations.
    """
    out = np.empty((len(delta_sigma),) + negative.p.shape[1:], np.float32)
    for n, ds in enumerate(delta_sigma):
        side = positive if ds >= 0 else negative
        k, a = bank.interpolation(np.array(ds * ds), n_levels=side.p.shape[0])
        k, a = int(k), np.float32(a)
        np.multiply(side.q[k], np.float32(2) * a, out=out[n])
        out[n] += side.p[k]
        out[n] += (a * a) * side.r[k]
    return np.ascontiguousarray(np.moveaxis(out, 0, -1))


def quantize(x: NDArray, scale: float, limit: int) -> IntArray:
    """Non-negative energies in nats to integers (``scale`` per nat), clipped to ``limit``."""
    q = np.asarray(x, np.float64) * scale
    np.clip(q, 0, limit, out=q)
    return np.rint(q, out=q).astype(np.int32)


def pairwise_table(values: NDArray[np.float64], smoothness: float,
                   truncation: float) -> IntArray:
    """``λ·min((v_a − v_b)², T)`` for every label pair, in ``WEIGHT_ONE`` quanta."""
    diff = values[:, None] - values[None, :]
    return quantize(smoothness * np.minimum(diff * diff, truncation),
                    ENERGY_SCALE / WEIGHT_ONE, PAIR_MAX)


def edge_weights(guide: NDArray, contrast: float, edge_scale: float) -> tuple[IntArray, IntArray]:
    """The line-field cue: ``w = 1/(1 + (ΔI/(s·c))²)`` on horizontal and vertical edges."""
    guide = np.asarray(guide, np.float64)
    h, w = guide.shape
    if edge_scale == 0 or contrast <= 0:
        return (np.full((h, max(w - 1, 0)), WEIGHT_ONE, np.int32),
                np.full((max(h - 1, 0), w), WEIGHT_ONE, np.int32))
    scale = edge_scale * contrast

    def weight(diff: NDArray) -> IntArray:
        return np.rint(WEIGHT_ONE / (1.0 + (diff / scale) ** 2)).astype(np.int32)

    return weight(np.diff(guide, axis=1)), weight(np.diff(guide, axis=0))


def neighbour_contrast(image: NDArray) -> float:
    """``c``: the median absolute difference of 4-neighbours, the scale of the edge cue."""
    image = np.asarray(image, np.float64)
    diffs = np.concatenate([np.abs(np.diff(image, axis=1)).ravel(),
                            np.abs(np.diff(image, axis=0)).ravel()])
    return float(np.median(diffs)) if diffs.size else 0.0


def build_model(nats: NDArray, values: NDArray[np.float64], guide: NDArray,
                params: MRFParams, contrast: float) -> LabelModel:
    """The integer model of the data volume ``nats`` ``(H, W, L)`` at label ``values``.

    The model's ``d`` is shifted by its per-pixel minimum, which changes neither the MAP nor any
    conditional.
    """
    nats = np.asarray(nats, np.float32)
    shifted = nats - nats.min(axis=-1, keepdims=True)
    wx, wy = edge_weights(guide, contrast, params.edge_scale)
    return LabelModel(values, quantize(shifted, ENERGY_SCALE, DATA_MAX),
                      pairwise_table(values, params.smoothness, params.truncation), wx, wy)


# --- energy --------------------------------------------------------------------------------


def energy(model: LabelModel, labels: IntArray) -> int:
    """``E(l)`` in quanta (``ENERGY_SCALE`` per nat), exactly as the optimisers see it."""
    lab = np.asarray(labels).astype(np.intp)
    d = np.take_along_axis(model.data, lab[..., None], -1)[..., 0]
    pw = model.pairwise.astype(np.int64)
    total = int(d.sum(dtype=np.int64))
    total += int((pw[lab[:, :-1], lab[:, 1:]] * model.weight_x).sum())
    total += int((pw[lab[:-1, :], lab[1:, :]] * model.weight_y).sum())
    return total


@dataclass(frozen=True)
class _Colour:
    """The pixels of one checkerboard colour and their four neighbours (flat indices)."""

    index: NDArray[np.intp]
    neighbours: NDArray[np.intp]  # (4, n); a missing neighbour points at the pixel itself
    weights: IntArray  # (4, n, 1); 0 for a missing neighbour
    y: NDArray[np.uint32]
    x: NDArray[np.uint32]


def _colours(model: LabelModel, origin: tuple[int, int]) -> tuple[_Colour, _Colour]:
    """Red (``(y + x)`` even in image coordinates, counting from ``origin``) and black."""
    h, w = model.shape
    yy, xx = np.mgrid[0:h, 0:w]
    flat = yy * w + xx
    # the weight of the edge to each neighbour: left, right, up, down
    wl, wr, wu, wd = (np.zeros((h, w), np.int32) for _ in range(4))
    wl[:, 1:], wr[:, :-1] = model.weight_x, model.weight_x
    wu[1:, :], wd[:-1, :] = model.weight_y, model.weight_y
    nl = np.where(xx > 0, flat - 1, flat)
    nr = np.where(xx < w - 1, flat + 1, flat)
    nu = np.where(yy > 0, flat - w, flat)
    nd = np.where(yy < h - 1, flat + w, flat)
    parity = (yy + xx + origin[0] + origin[1]) % 2
    out = []
    for c in (0, 1):
        m = parity == c
        out.append(_Colour(
            flat[m], np.stack([n[m] for n in (nl, nr, nu, nd)]),
            np.stack([x[m] for x in (wl, wr, wu, wd)])[..., None],
            (yy[m] + origin[0]).astype(np.uint32), (xx[m] + origin[1]).astype(np.uint32)))
    return out[0], out[1]


def _local_energies(model: LabelModel, flat_labels: IntArray, colour: _Colour,
                    data: IntArray) -> IntArray:
    """``E_p(l) = d_p(l) + Σ_q pairwise[l, l_q]·w_pq`` for one colour's pixels, ``(n, L)`` int32.

    ``data`` is that colour's ``(n, L)`` data cost. The table is symmetric, so row ``l_q`` holds
    the costs of every ``l`` against ``l_q``.
    """
    e = data + model.pairwise[flat_labels[colour.neighbours[0]]] * colour.weights[0]
    for k in range(1, 4):
        e += model.pairwise[flat_labels[colour.neighbours[k]]] * colour.weights[k]
    return e


def local_energies(model: LabelModel, labels: IntArray,
                   candidates: IntArray | None = None) -> NDArray[np.int64]:
    """``E_p(l)`` given the neighbours' labels, for every label ``(H, W, L)``, or only for the
    ``candidates[y, x, c]`` labels ``(H, W, C)``."""
    lab = np.asarray(labels).astype(np.intp)
    h, w = lab.shape
    cand = (np.broadcast_to(np.arange(model.levels), (h, w, model.levels)) if candidates is None
            else np.asarray(candidates).astype(np.intp))
    pw = model.pairwise.astype(np.int64)
    wx, wy = model.weight_x[..., None], model.weight_y[..., None]
    e = np.take_along_axis(model.data, cand, -1).astype(np.int64)
    e[:, 1:] += pw[cand[:, 1:], lab[:, :-1, None]] * wx    # left neighbour
    e[:, :-1] += pw[cand[:, :-1], lab[:, 1:, None]] * wx   # right
    e[1:] += pw[cand[1:], lab[:-1, :, None]] * wy          # up
    e[:-1] += pw[cand[:-1], lab[1:, :, None]] * wy         # down
    return e


def winner_take_all(model: LabelModel) -> IntArray:
    """The data-only labels, ties to the smallest: where every optimiser starts."""
    return np.argmin(model.data, axis=-1).astype(np.int32)


# --- the counter-based random numbers and the Gibbs weights ---------------------------------


def _mix32(x: NDArray[np.uint32]) -> NDArray[np.uint32]:
    """``lowbias32`` (C. Wellons): a bijective 32-bit finaliser with low bias."""
    x = x ^ (x >> np.uint32(16))
    x = x * np.uint32(0x7FEB352D)
    x = x ^ (x >> np.uint32(15))
    x = x * np.uint32(0x846CA68B)
    return x ^ (x >> np.uint32(16))


def random_u32(seed: int, sweep: int, y: NDArray, x: NDArray) -> NDArray[np.uint32]:
    """A uniform 32-bit variate per pixel: the hash chain ``mix(mix(mix(mix(seed)⊕s)⊕y)⊕x)``.

    Counter-based: it depends only on its arguments, so every backend, tile and thread order
    draws the same number for the same pixel and sweep.
    """
    with np.errstate(over="ignore"):
        h = _mix32(np.full(np.shape(y), seed & 0xFFFFFFFF, np.uint32) ^ np.uint32(0x9E3779B9))
        h = _mix32(h ^ np.uint32(sweep & 0xFFFFFFFF))
        h = _mix32(h ^ np.asarray(y, np.uint32))
        return _mix32(h ^ np.asarray(x, np.uint32))


def gibbs_weights(levels: int) -> IntArray:
    """Integer heat-bath weights by energy bucket: ``⌊W·exp(−k/BUCKETS_PER_T)⌋`` down to 0.

    ``W = 2^16 // levels``, so the weights of all labels sum to at most ``2^16`` and the draw
    ``((r >> 16) · total) >> 16`` fits 32 bits. The last entry is 0 (energies beyond it are never
    drawn).
    """
    top = (1 << 16) // levels
    k = np.arange(int(BUCKETS_PER_T * math.log(max(top, 1))) + 2)
    table = np.floor(top * np.exp(-k / BUCKETS_PER_T)).astype(np.int32)
    table[-1] = 0
    return table


def gibbs_draw(e: IntArray, bucket: int, table: IntArray, r: NDArray[np.uint32]) -> IntArray:
    """One heat-bath draw per row of local energies ``e`` ``(n, L)`` (module docstring)."""
    k = np.minimum((e - e.min(axis=1, keepdims=True)) // bucket, len(table) - 1)
    cum = np.cumsum(table[k], axis=1, dtype=np.int32)
    total = cum[:, -1].astype(np.uint32)
    target = (((r >> np.uint32(16)) * total) >> np.uint32(16)).astype(np.int32)
    return np.count_nonzero(cum <= target[:, None], axis=1).astype(np.int32)


class ReferenceSweeps:
    """The half-sweeps of :func:`kernels.mrf.schedule.run_schedule` in NumPy: the reference
    every backend's half-sweep matches.

    ``origin`` is the image position of ``labels[0, 0]``: the checkerboard colours and the random
    numbers are those of the whole image, so a tile with enough halo equals the whole image.
    """

    def __init__(self, model: LabelModel, labels: IntArray, seed: int,
                 origin: tuple[int, int] = (0, 0)) -> None:
        self.model, self.seed = model, seed
        self.shape = model.shape
        self.pixels = self.shape[0] * self.shape[1]
        self.flat = np.array(labels, dtype=np.int32).ravel()
        self.colours = _colours(model, origin)
        data = model.data.reshape(-1, model.levels)
        self.per_colour = [np.ascontiguousarray(data[c.index]) for c in self.colours]
        self.table = gibbs_weights(model.levels)
        self.changed, self.delta = 0, 0

    def half_sweep(self, colour: int, bucket: int, counter: int, gibbs: bool) -> None:
        c = self.colours[colour]
        e = _local_energies(self.model, self.flat, c, self.per_colour[colour])
        old = self.flat[c.index]
        if gibbs:
            new = gibbs_draw(e, bucket, self.table, random_u32(self.seed, counter, c.y, c.x))
        else:
            new = np.argmin(e, axis=1).astype(np.int32)
        rows = np.arange(len(new))
        self.delta += int(e[rows, new].sum(dtype=np.int64) - e[rows, old].sum(dtype=np.int64))
        self.changed += int(np.count_nonzero(new != old))
        self.flat[c.index] = new

    def changes(self) -> tuple[int, int]:
        out = (self.changed, self.delta)
        self.changed, self.delta = 0, 0
        return out

    def labels(self) -> IntArray:
        return self.flat.reshape(self.shape).copy()


def solve(
    model: LabelModel,
    labels: IntArray,
    schedule: Schedule,
    origin: tuple[int, int] = (0, 0),
    trace: bool = False,
) -> SolveResult:
    """Run ``schedule`` from ``labels`` with :class:`ReferenceSweeps`; ``trace``: the energy
    after the start and each sweep."""
    start = energy(model, labels) if trace else None
    return run_schedule(ReferenceSweeps(model, labels, schedule.seed, origin), schedule, start)


Solver = Callable[..., SolveResult]


# --- coarse to fine ---------------------------------------------------------------------------


def coarser(model: LabelModel) -> LabelModel:
    """The model on 2×2 blocks, exactly ``E/4`` of the fine energy of block-constant labels.

    A block's data cost is the mean of its pixels' (floored; a clipped border block averages the
    pixels it has). A coarse edge stands for the two fine edges across the blocks' boundary, and
    its weight is their sum over 4 (floored). Integer arithmetic throughout, so every backend
    sees the same coarse models.
    """
    h, w = model.shape
    hh, ww = -(-h // 2), -(-w // 2)
    data = np.zeros((hh, ww, model.levels), np.int64)
    count = np.zeros((hh, ww, 1), np.int64)
    for dy in (0, 1):
        for dx in (0, 1):
            part = model.data[dy::2, dx::2]
            data[: part.shape[0], : part.shape[1]] += part
            count[: part.shape[0], : part.shape[1]] += 1
    wx = np.zeros((hh, max(ww - 1, 0)), np.int64)
    for dy in (0, 1):
        part = model.weight_x[dy::2, 1::2]  # fine edges between columns 2X+1 and 2X+2
        wx[: part.shape[0], : part.shape[1]] += part[:, : wx.shape[1]]
    wy = np.zeros((max(hh - 1, 0), ww), np.int64)
    for dx in (0, 1):
        part = model.weight_y[1::2, dx::2]
        wy[: part.shape[0], : part.shape[1]] += part[: wy.shape[0]]
    return LabelModel(model.values, (data // count).astype(np.int32), model.pairwise,
                      (wx >> 2).astype(np.int32), (wy >> 2).astype(np.int32))


def pyramid(model: LabelModel, scales: int) -> list[LabelModel]:
    """``[finest, …, coarsest]``: ``scales`` models (fewer only once a level is one pixel)."""
    models = [model]
    while len(models) < scales and max(models[-1].shape) > 1:
        models.append(coarser(models[-1]))
    return models


def level_seed(seed: int, level: int) -> int:
    """The seed of pyramid level ``level``: its own random stream."""
    return (seed + 0x632BE5AB * level) & 0xFFFFFFFF


def solve_coarse_to_fine(
    model: LabelModel,
    schedule: Schedule,
    scales: int,
    solver: Solver = solve,
    origin: tuple[int, int] = (0, 0),
    trace: bool = False,
    refine: Schedule | None = None,
) -> tuple[SolveResult, list[SolveResult]]:
    """Run ``schedule`` on the coarsest level of the pyramid from its data-only labels, then
    ``refine`` (default: ``schedule``) on each finer level from the coarser labels repeated 2×2.

    Returns the finest level's result and every level's, coarsest first. ``origin`` must be a
    multiple of ``2^(scales−1)`` for tiles to match the whole image.
    """
    models = pyramid(model, scales)
    labels = winner_take_all(models[-1])
    results = []
    for level in range(len(models) - 1, -1, -1):
        m = models[level]
        if level < len(models) - 1:
            labels = np.ascontiguousarray(
                labels.repeat(2, axis=0).repeat(2, axis=1)[: m.shape[0], : m.shape[1]])
        use = schedule if level == len(models) - 1 or refine is None else refine
        step = use.with_seed(level_seed(use.seed, level))
        o = (origin[0] >> level, origin[1] >> level)
        results.append(solver(m, labels, step, o, trace=trace))
        labels = results[-1].labels
    return results[-1], results


# --- after the optimiser ------------------------------------------------------------------


def subpixel_label_value(model: LabelModel, labels: IntArray) -> NDArray[np.float64]:
    """The label value at the vertex of the parabola through ``E_p`` at ``l* − 1, l*, l* + 1``.

    Kept within half a level of ``v_{l*}``; the end labels stay where they are.
    """
    levels = model.levels
    step = (model.values[-1] - model.values[0]) / (levels - 1)
    lab = labels.astype(np.intp)
    around = np.clip(lab[..., None] + np.array([-1, 0, 1]), 0, levels - 1)
    em, e0, ep = np.moveaxis(local_energies(model, labels, around).astype(np.float64), -1, 0)
    curv = em - 2 * e0 + ep
    inner = (lab > 0) & (lab < levels - 1) & (curv > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        offset = np.where(inner, np.clip(0.5 * (em - ep) / curv, -0.5, 0.5), 0.0)
    return model.values[lab] + offset * step


