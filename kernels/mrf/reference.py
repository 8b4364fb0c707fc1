"""The Markov-random-field method of Ban et al. 2022, §2.1: the NumPy reference.

For one pair of frames the blur field is a random field over discrete levels of the signed
relative blur ``Δσ`` (``Δσ|Δσ| = σ1² − σ2²``, see :mod:`kernels.geometric.reference`), and its MAP
estimate minimises (Eq. 6, 10-11)

    E(l) = Σ_p d_p(l_p) + λ Σ_{p~q} w_pq · min((Δσ_{l_p} − Δσ_{l_q})², T)

- **Labels**: ``levels`` values of ``Δσ`` spaced evenly over the pair's constraint interval
  ``[α, β]`` (Eq. 30-37, 38).
- **Data term** ``d_p(l) = Φ_p(Δσ_l) / (2 σ_n² |W|)``: the re-blur residual of Eq. 25 over a
  ``(2R+1)²`` window (the geometric method's exact moment form, :func:`kernels.geometric.reference.
  side_moments`), in units of the Gaussian noise log-likelihood of Eq. 9 (``δ = σ_n``). Dividing
  by the window area makes ``Σ_p d_p`` the log-likelihood of the frames for a constant field.
- **Prior**: the line process of Eq. 4-5 with the line field eliminated. A binary line ``ℓ`` on
  each edge costs ``λ·T`` when on and lets the quadratic term drop, so
  ``min_ℓ λ[(1 − ℓ)Δ² + ℓT] = λ·min(Δ², T)``: smooth where ``|Δ| < √T``, a fixed price for a step.
- **Line-field cue**: the coupling of the blur process to the intensity process's line field
  (Eq. 5) enters as a weight ``w_pq = 1 / (1 + (ΔI_pq / (s·c))²)`` from the pair's mean image, ``c``
  the stack's median neighbour difference and ``s`` the ``edge_scale``; ``s = 0`` gives ``w = 1``.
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

After optimisation (shared by all backends): a sub-label ``Δσ`` from a parabola through the local
energies of the MAP label and its two neighbours, a confidence, and the residual ``Φ/|W|``.

Confidence comes from the marginal precision of the MAP field (:func:`marginal_precision`):
each pixel's data precision (the curvature of ``d`` at the MAP, scaled by the data contrast
``(mean_l d − d_{l*}) / (mean_l d + κ/2)`` and by the residual's temperature
``t = max(1, Φ_min/(|W| σ_n²))``) spread over the grid by Gaussian belief propagation through the
quadratic part of the prior (springs ``2λ w_pq`` on edges whose line is off). A pixel without
texture thus borrows precision from the textured pixels it is smoothly joined to, less with
distance, and none across a step. The precision of ``u = Δσ|Δσ|`` becomes
``c = 1/(1 + var_u/(τU)²)`` as in the geometric method, so K-pair fusion weighs both alike.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kernels.geometric.reference import (
    SideMoments,
    StackSearch,
    _levels_needed,
    data_term,
    side_moments,
)
from kernels.mrf.schedule import (
    BUCKETS_PER_T,
    ENERGY_SCALE,
    Schedule,
    SolveResult,
    annealing_buckets,
    run_schedule,
)
from kernels.scale_space import BlurBank, blur_levels

WEIGHT_ONE = 256  # an edge weight of 1; the pairwise table is in WEIGHT_ONE quanta
DATA_MAX = 1 << 28  # clip of one data cost (4096 nats above the pixel's best label)
PAIR_MAX = 1 << 19  # clip of the pairwise table (2048 nats): local sums stay inside int32
OPTIMIZERS = ("icm", "sa")

IntArray = NDArray[np.int32]


@dataclass(frozen=True)
class MRFParams:
    """Parameters of the MRF method (defaults tuned on rendered stacks, see README)."""

    levels: int = 64
    window_radius: int = 0
    smoothness: float = 12.0  # λ, nats per px² of Δσ difference
    truncation: float = 0.5  # T, px² of Δσ difference where a step starts to cost a flat λT
    edge_scale: float = 20.0  # line-field cue strength s; 0 switches it off
    optimizer: str = "icm"
    iterations: int = 30  # ICM: sweeps at most; SA: annealing sweeps
    quench: int = 10  # SA: ICM sweeps at most after annealing
    t_start: float = 2.0  # SA: T_0 in nats
    t_end: float = 0.05  # SA: T_{n−1} in nats
    t_refine: float = 0.1  # SA: T_0 on the pyramid levels below the coarsest
    seed: int = 0
    scales: int = 4  # pyramid levels, coarse to fine (1: the full-resolution grid only)
    relax: int = 32  # rounds of the continuous relaxation and of the confidence's BP
    relax_truncation: float = 6.0  # the relaxation joins edges with Δ² < this × T
    noise_weight: float = 1.0  # κ, as in the geometric confidence
    precision_scale: float = 0.01  # τ, as in the geometric confidence

    def __post_init__(self) -> None:
        if not 2 <= self.levels <= 4096:
            raise ValueError(f"levels must be in [2, 4096], got {self.levels}")
        if self.window_radius < 0:
            raise ValueError(f"window_radius must be >= 0, got {self.window_radius}")
        for name in ("smoothness", "truncation", "edge_scale"):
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
        if not self.precision_scale > 0:
            raise ValueError(f"precision_scale must be > 0, got {self.precision_scale}")

    @property
    def window_area(self) -> int:
        return (2 * self.window_radius + 1) ** 2

    def schedule(self, refine: bool = False) -> Schedule:
        """The optimiser's schedule; ``refine``: for a pyramid level below the coarsest, whose
        annealing starts from ``t_refine`` (it starts from good labels, which a hot start
        would only scramble)."""
        if self.optimizer == "icm":
            return Schedule((), self.iterations, self.seed)
        t0 = min(self.t_refine, self.t_start) if refine else self.t_start
        return Schedule(tuple(annealing_buckets(t0, self.t_end, self.iterations)),
                        self.quench, self.seed)

    @property
    def total_sweeps(self) -> int:
        """The most sweeps :func:`solve` runs: what bounds how far information travels."""
        if self.optimizer == "icm":
            return self.iterations
        return self.iterations + self.quench


def halo(bank: BlurBank, params: MRFParams) -> int:
    """Pixels a tile must read beyond its edge so that it equals the whole-image result.

    The data term reads ``bank.halo + R`` pixels. A red-black sweep moves information at most
    two pixels of its level (red reads black, then black reads the new red), so ``S`` sweeps on
    pyramid level ``k`` reach ``2^k (2S + 1)`` fine pixels, the ``+1`` for the block a coarse
    pixel averages; the sub-label step reads one more pixel, the relaxation and the confidence
    ``relax`` more. Rounded up to a multiple of ``2^(scales−1)``, so that the coarse grids of a
    tile line up with the whole image's.
    """
    sweeps = params.total_sweeps
    reach = bank.halo + params.window_radius + 1 + params.relax
    reach += sum((2 * sweeps + 1) << k for k in range(params.scales))
    align = 1 << (params.scales - 1)
    return -(-reach // align) * align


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
    """One pair's MRF in integers: what every backend's optimiser reads.

    ``data[y, x, l]`` is ``d_p(l)`` in quanta; ``pairwise[a, b]`` the prior of labels ``a, b`` in
    ``WEIGHT_ONE`` quanta; ``weight_x[y, x]`` joins ``(y, x)`` and ``(y, x+1)``, ``weight_y[y, x]``
    joins ``(y, x)`` and ``(y+1, x)``, in 1/``WEIGHT_ONE``. An edge costs ``pairwise[a, b] · w``.
    """

    delta_sigma: NDArray[np.float64]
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


def label_values(alpha: float, beta: float, levels: int) -> NDArray[np.float64]:
    """``Δσ_l``, ``l = 0 … levels−1``, evenly over ``[α, β]`` (Eq. 38)."""
    return np.linspace(alpha, beta, levels)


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


def pairwise_table(delta_sigma: NDArray[np.float64], smoothness: float,
                   truncation: float) -> IntArray:
    """``λ·min((Δσ_a − Δσ_b)², T)`` for every label pair, in ``WEIGHT_ONE`` quanta."""
    diff = delta_sigma[:, None] - delta_sigma[None, :]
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


def build_model(
    phi: NDArray[np.float32],
    delta_sigma: NDArray[np.float64],
    guide: NDArray,
    params: MRFParams,
    noise_sigma: float,
    contrast: float,
) -> tuple[LabelModel, NDArray[np.float64]]:
    """The integer model from the data volume ``Φ`` ``(H, W, L)``; also returns ``d`` in nats.

    The model's ``d`` is shifted by its per-pixel minimum, which changes neither the MAP nor any
    conditional; the returned nats are not.
    """
    nats = np.asarray(phi, np.float32) * np.float32(
        1.0 / (2.0 * _noise_var(noise_sigma) * params.window_area))
    shifted = nats - nats.min(axis=-1, keepdims=True)
    wx, wy = edge_weights(guide, contrast, params.edge_scale)
    model = LabelModel(delta_sigma, quantize(shifted, ENERGY_SCALE, DATA_MAX),
                       pairwise_table(delta_sigma, params.smoothness, params.truncation), wx, wy)
    return model, nats


def _noise_var(noise_sigma: float) -> float:
    """``σ_n²``, floored so that a noiseless render does not divide by zero."""
    return max(float(noise_sigma), 1e-4) ** 2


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
    return LabelModel(model.delta_sigma, (data // count).astype(np.int32), model.pairwise,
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


# --- after the optimiser: sub-label Δσ, confidence, residual ---------------------------------


def _at(volume: NDArray, labels: NDArray) -> NDArray:
    """``volume[y, x, labels[y, x]]``."""
    return np.take_along_axis(volume, labels.astype(np.intp)[..., None], -1)[..., 0]


def subpixel_delta_sigma(model: LabelModel, labels: IntArray) -> NDArray[np.float64]:
    """``Δσ`` at the vertex of the parabola through ``E_p`` at ``l* − 1, l*, l* + 1``.

    Kept within half a level of ``Δσ_{l*}``; the end labels stay where they are.
    """
    levels = model.levels
    step = (model.delta_sigma[-1] - model.delta_sigma[0]) / (levels - 1)
    lab = labels.astype(np.intp)
    around = np.clip(lab[..., None] + np.array([-1, 0, 1]), 0, levels - 1)
    em, e0, ep = np.moveaxis(local_energies(model, labels, around).astype(np.float64), -1, 0)
    curv = em - 2 * e0 + ep
    inner = (lab > 0) & (lab < levels - 1) & (curv > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        offset = np.where(inner, np.clip(0.5 * (em - ep) / curv, -0.5, 0.5), 0.0)
    return model.delta_sigma[lab] + offset * step


def data_quadratic(
    model: LabelModel,
    labels: IntArray,
    nats: NDArray[np.float64],
    phi_min: NDArray,
    params: MRFParams,
    noise_sigma: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The data term near the MAP as a Gaussian: vertex ``μ`` (px) and precision ``P`` (1/px²).

    A least-squares parabola through ``d`` at the five levels around the MAP label gives the
    vertex (kept within two levels) and the curvature; ``P`` is the curvature (≥ 0) times the
    data contrast, over the residual temperature (module docstring).
    """
    levels = model.levels
    step = (model.delta_sigma[-1] - model.delta_sigma[0]) / (levels - 1)
    centre = np.clip(labels.astype(np.intp), 2, levels - 3) if levels >= 5 else labels
    ts = (-2, -1, 0, 1, 2) if levels >= 5 else (0,)
    d = [_at(nats, np.clip(centre + t, 0, levels - 1)) for t in ts]
    if levels >= 5:
        b = sum(t * v for t, v in zip(ts, d, strict=True)) / 10.0
        c = (sum(t * t * v for t, v in zip(ts, d, strict=True)) - 2.0 * sum(d)) / 14.0
    else:
        b = c = np.zeros(labels.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        offset = np.where(c > 0, np.clip(-b / (2 * c), -2.0, 2.0), 0.0)
    mu = model.delta_sigma[centre] + offset * step
    d_mean = nats.mean(axis=-1)
    contrast = np.clip((d_mean - _at(nats, labels)) / (d_mean + 0.5 * params.noise_weight),
                       0.0, 1.0)
    temp = np.maximum(1.0, np.asarray(phi_min, np.float64)
                      / (params.window_area * _noise_var(noise_sigma)))
    return mu, np.maximum(2.0 * c / step**2, 0.0) * contrast / temp


def _springs(delta_sigma: NDArray, model: LabelModel,
             params: MRFParams) -> tuple[NDArray, NDArray]:
    """Stiffness ``2λ w_pq`` of the edges whose line is off at ``Δσ``, 0 where it is on."""
    wx = model.weight_x / WEIGHT_ONE
    wy = model.weight_y / WEIGHT_ONE
    limit = params.truncation * params.relax_truncation
    kx = np.where(np.diff(delta_sigma, axis=1) ** 2 < limit, 2.0 * params.smoothness * wx, 0.0)
    ky = np.where(np.diff(delta_sigma, axis=0) ** 2 < limit, 2.0 * params.smoothness * wy, 0.0)
    return kx, ky


def relax(
    start: NDArray[np.float64],
    mu: NDArray[np.float64],
    precision: NDArray[np.float64],
    model: LabelModel,
    params: MRFParams,
    iterations: int,
) -> NDArray[np.float64]:
    """The continuous ``Δσ`` that minimises the Gaussian approximation of the MRF at the MAP:
    ``Σ_p P_p (x_p − μ_p)²/2 + Σ λ w_pq (x_p − x_q)²`` over edges whose line is off, by Jacobi
    iterations from ``start``. Removes the terraces of the discrete labels on smooth surfaces
    and interpolates untextured pixels from their textured neighbours.
    """
    f32 = np.float32  # a stencil on the whole image, memory-bound: single precision suffices
    kx, ky = (k.astype(f32) for k in _springs(start, model, params))
    prec = np.asarray(precision, f32)
    denom = prec.copy()
    denom[:, 1:] += kx
    denom[:, :-1] += kx
    denom[1:, :] += ky
    denom[:-1, :] += ky
    moves = denom > 0  # elsewhere (no data, no springs) x keeps its start
    denom[~moves] = 1.0
    data_pull = prec * np.asarray(mu, f32)
    x = np.asarray(start, f32).copy()
    pull = np.empty_like(x)
    for _ in range(iterations):
        np.copyto(pull, data_pull)
        pull[:, 1:] += kx * x[:, :-1]
        pull[:, :-1] += kx * x[:, 1:]
        pull[1:, :] += ky * x[:-1, :]
        pull[:-1, :] += ky * x[1:, :]
        x = np.where(moves, pull / denom, x)
    return np.clip(x.astype(np.float64), model.delta_sigma[0], model.delta_sigma[-1])


def marginal_precision(
    precision: NDArray[np.float64],
    delta_sigma: NDArray[np.float64],
    model: LabelModel,
    params: MRFParams,
    iterations: int,
) -> NDArray[np.float64]:
    """Marginal precisions of the field by Gaussian belief propagation (loopy, parallel).

    Pixels are Gaussian variables with the given data ``precision``; an edge whose line is off,
    ``(Δσ_p − Δσ_q)² < T``, is a spring of stiffness ``k = 2λ w_pq``. The message from ``q`` to
    ``p`` is ``k·Q/(k + Q)`` with ``Q`` the precision of ``q`` without ``p``'s message; after
    ``iterations`` rounds the belief is ``P_p + Σ_q m_{q→p}``.
    """
    f32 = np.float32  # as in relax: single precision, whole-image stencils
    h, w = precision.shape
    kx, ky = (k.astype(f32) for k in _springs(delta_sigma, model, params))
    prec = np.asarray(precision, f32)
    tiny = np.finfo(f32).tiny
    # messages into each pixel from its left, right, upper and lower neighbour
    left, right, up, down = (np.zeros((h, w), f32) for _ in range(4))

    def send(k: NDArray, q: NDArray) -> NDArray:
        # q ≥ 0, so k + q = 0 only where k = 0, which sends nothing
        return k * q / np.maximum(k + q, tiny)

    for _ in range(iterations):
        belief = prec + left + right + up + down
        new_left, new_right, new_up, new_down = (np.zeros((h, w), f32) for _ in range(4))
        new_left[:, 1:] = send(kx, belief[:, :-1] - right[:, :-1])
        new_right[:, :-1] = send(kx, belief[:, 1:] - left[:, 1:])
        new_up[1:, :] = send(ky, belief[:-1, :] - down[:-1, :])
        new_down[:-1, :] = send(ky, belief[1:, :] - up[1:, :])
        left, right, up, down = new_left, new_right, new_up, new_down
    return (prec + left + right + up + down).astype(np.float64)


def mrf_confidence(
    belief: NDArray[np.float64],
    delta_sigma: NDArray[np.float64],
    model: LabelModel,
    alpha: float,
    beta: float,
    params: MRFParams,
) -> NDArray[np.float64]:
    """``c = 1/(1 + var_u/(τU)²)`` from the marginal precision ``belief`` (module docstring)."""
    step = (model.delta_sigma[-1] - model.delta_sigma[0]) / (model.levels - 1)
    with np.errstate(divide="ignore"):
        var = 1.0 / belief + step**2 / 12.0
    var_u = 4.0 * delta_sigma**2 * var + 2.0 * var**2  # u = Δσ|Δσ|, to second order
    span = params.precision_scale * (beta * abs(beta) - alpha * abs(alpha))
    return 1.0 / (1.0 + var_u / span**2)


@dataclass(frozen=True)
class PairField:
    """One pair's MAP blur field and what comes with it."""

    labels: IntArray
    delta_sigma: NDArray[np.float64]
    residual: NDArray[np.float64]
    confidence: NDArray[np.float64]
    energy: int
    sweeps: int
    energies: tuple[int, ...]


def pair_model(
    levels_i: NDArray[np.float32],
    levels_j: NDArray[np.float32],
    frame_i: NDArray[np.float32],
    frame_j: NDArray[np.float32],
    interval: tuple[float, float],
    bank: BlurBank,
    params: MRFParams,
    noise_sigma: float,
    contrast: float,
) -> tuple[LabelModel, NDArray[np.float64], SideMoments, SideMoments]:
    """The model of pair ``(i, j)``: frame ``i``'s bank serves ``Δσ < 0``, ``j``'s ``Δσ > 0``."""
    neg = side_moments(levels_i, frame_j, params.window_radius)
    pos = side_moments(levels_j, frame_i, params.window_radius)
    ds = label_values(*interval, params.levels)
    phi = data_volume(ds, neg, pos, bank)
    model, nats = build_model(phi, ds, 0.5 * (frame_i + frame_j), params, noise_sigma, contrast)
    return model, nats, neg, pos


def solve_pair(
    model: LabelModel,
    nats: NDArray[np.float64],
    neg: SideMoments,
    pos: SideMoments,
    interval: tuple[float, float],
    bank: BlurBank,
    params: MRFParams,
    noise_sigma: float,
    solver: Solver = solve,
    origin: tuple[int, int] = (0, 0),
    trace: bool = False,
) -> PairField:
    """Optimise one pair's model and derive ``Δσ``, residual and confidence from the MAP."""
    result, _ = solve_coarse_to_fine(model, params.schedule(), params.scales, solver,
                                     origin, trace, params.schedule(refine=True))
    labels = result.labels
    start = subpixel_delta_sigma(model, labels)
    phi_map = np.maximum(data_term(start, neg, pos, bank), 0.0)
    mu, prec = data_quadratic(model, labels, nats, phi_map, params, noise_sigma)
    delta = relax(start, mu, prec, model, params, params.relax)
    belief = marginal_precision(prec, start, model, params, params.relax)
    conf = mrf_confidence(belief, delta, model, *interval, params)
    phi = np.maximum(data_term(delta, neg, pos, bank), 0.0)
    return PairField(labels, delta, phi / params.window_area, conf, energy(model, labels),
                     result.sweeps, result.energies)


def mrf_stack(
    frames: NDArray,
    pairs: Sequence[tuple[int, int]],
    intervals: Sequence[tuple[float, float]],
    bank: BlurBank,
    params: MRFParams,
    noise_sigma: float,
    contrast: float,
    solver: Solver = solve,
    origin: tuple[int, int] = (0, 0),
    workers: int = 1,
) -> StackSearch:
    """The MRF blur field of every pair of a stack ``(N, H, W)``; outputs as the geometric search.

    With ``workers = 1`` each frame is blurred once, up to the deepest level any of its pairs
    needs, and pairs run in order. With more, ``workers`` pairs run at once in threads (NumPy
    and OpenCV release the GIL), each blurring its own two frames: a frame shared by two pairs
    is blurred twice, and ``workers`` pairs' models are in memory at once. The results are the
    same either way.
    """
    frames = np.asarray(frames, dtype=np.float32)
    need = _levels_needed(pairs, intervals, bank)
    last_use = {f: max(p for p, pr in enumerate(pairs) if f in pr) for f in need}
    cache: dict[int, NDArray[np.float32]] = {}

    def levels(f: int) -> NDArray[np.float32]:
        if f in cache:
            return cache[f]
        lev = blur_levels(frames[f], bank, need[f], method="opencv")
        if workers == 1:
            cache[f] = lev
        return lev

    def pair_field(p: int) -> PairField:
        (i, j), interval = pairs[p], intervals[p]
        model, nats, neg, pos = pair_model(levels(i), levels(j), frames[i], frames[j], interval,
                                           bank, params, noise_sigma, contrast)
        field = solve_pair(model, nats, neg, pos, interval, bank, params, noise_sigma, solver,
                           origin)
        for f in [f for f, last in last_use.items() if last == p]:
            cache.pop(f, None)
        return field

    out = [np.empty((len(pairs),) + frames.shape[1:], np.float32) for _ in range(3)]

    def keep(p: int, field: PairField) -> None:
        out[0][p], out[1][p], out[2][p] = field.delta_sigma, field.residual, field.confidence

    if workers > 1 and len(pairs) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(workers, len(pairs))) as pool:
            for p, field in enumerate(pool.map(pair_field, range(len(pairs)))):
                keep(p, field)
    else:
        for p in range(len(pairs)):
            keep(p, pair_field(p))
    return StackSearch(*out)
