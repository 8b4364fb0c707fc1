"""The MRF of a whole defocus stack: one depth field, the evidence of all K-pairs (§2.1, §3).

The paper's MRF (Eq. 6-11) takes the MAP of one blur field from two frames. A stack of ``N``
frames gives ``N − K`` pairs ``(i, i + K)`` whose blur fields are all fixed by one depth field
``D``: pair ``(i, j)`` sees ``Δσ_ij(D)`` with ``Δσ|Δσ| = σ_i(D)² − σ_j(D)²`` (Eq. 15). The labels
are therefore depths, ``levels`` of them evenly over the working range, and the likelihood of
Eq. 9 is the product over the pairs: the data cost of a depth is the sum of the pairs' re-blur
residuals at their ``Δσ_ij(D)`` (Eq. 25), each in nats (``Φ/(2σ_n²|W|)``). This is the posterior
whose MAP the K-pair fusion of §3 approximates by a histogram mode; here the pairs are fused
where the evidence is, in the likelihood, and the line process acts on the depth field itself,
so one price ``λT`` is paid for a step of a given depth in every part of the range.

Depth enters the model as ``x``, % of the working range (``x = 0`` at its near end, as the
range is given). Steps:

1. The data volume over the depth labels, and the integer model (:mod:`kernels.mrf.reference`).
   A pixel whose best label still leaves more residual than noise can (more than one nat per
   pair; white noise leaves ``(1 + ‖G‖²)/2 ≤ 1``), as beside a depth edge where the re-blur of
   one depth cannot explain a mix of two, has its data divided by that excess: otherwise a
   single such pixel, sure of a wrong depth, pays for a line on every side.
2. Its MAP, coarse to fine, by ICM or simulated annealing on any backend's half-sweeps.
3. A sub-label start (the parabola through the local energies around the MAP label) and the
   line field: where the MAP jumps by more than ``√(relax_truncation·T)`` (:mod:`kernels.mrf.
   refine`).
4. Gauss-Newton on the exact per-pixel data term: at the current ``x`` each pair's prediction
   ``Î = L_k + a(L_{k+1} − L_k)`` (the bank blend of :mod:`kernels.geometric.reference`) is
   linear in ``a``, so the data term's gradient and its Gauss-Newton curvature are exact. The
   data's quadratic model has its vertex at the Newton step and its precision divided by the
   local noise ratio ``ρ``
   (:func:`kernels.mrf.confidence.noise_ratio`): where the residual exceeds what noise explains,
   near a depth edge or on bright, shot-noisy pixels, the data count less. The refinement under
   the first- and second-order prior (:func:`kernels.mrf.refine.solve_quadratic`) gives the
   next ``x``.
5. The confidence (:mod:`kernels.mrf.confidence`) from the Fisher information at the final
   ``x``.
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kernels.geometric.reference import _levels_needed, window_sum
from kernels.mrf.confidence import (
    Evidence,
    evidence_confidence,
    joined,
    noise_ratio,
    window_reach,
)
from kernels.mrf.reference import (
    WEIGHT_ONE,
    LabelModel,
    MRFParams,
    Solver,
    build_model,
    energy,
    solve,
    solve_coarse_to_fine,
    subpixel_label_value,
)
from kernels.mrf.refine import LineField, solve_quadratic
from kernels.optics import Sweep, signed_sqrt
from kernels.scale_space import BlurBank, blur_levels

FloatArray = NDArray[np.float32]


def halo(bank: BlurBank, params: MRFParams) -> int:
    """Pixels a tile must read beyond its edge so that it equals the whole-image result.

    The data term reads ``bank.halo + R`` pixels; the MAP of a pixel reads
    :meth:`~kernels.mrf.reference.MRFParams.optimiser_reach` more; each Chebyshev iteration of
    the refinement two more (the second-order stencil), and the confidence's window its reach.
    Rounded up to a multiple of ``2^(scales−1)``, so that the coarse grids of a tile line up with
    the whole image's.
    """
    reach = bank.halo + params.window_radius + params.optimiser_reach()
    reach += 2 * params.gauss_newton * params.relax + window_reach(params.evidence_scale)
    align = 1 << (params.scales - 1)
    return -(-reach // align) * align


def noise_variance(noise_sigma: float) -> float:
    """``σ_n²``, floored so that a noiseless render does not divide by zero."""
    return max(float(noise_sigma), 1e-4) ** 2


@dataclass(frozen=True)
class PairOptics:
    """How pair ``(i, j)`` sees depth: ``Δσ_ij(D)``, clipped to its interval ``[α, β]``."""

    i: int
    j: int
    interval: tuple[float, float]

    def u(self, sweep: Sweep, depth: NDArray) -> NDArray[np.float64]:
        """``σ_i(D)² − σ_j(D)² = Δσ|Δσ|``."""
        return sweep.sigma(depth, self.i) ** 2 - sweep.sigma(depth, self.j) ** 2

    def delta_sigma(self, sweep: Sweep, depth: NDArray) -> NDArray[np.float64]:
        return np.clip(signed_sqrt(self.u(sweep, depth)), *self.interval)


class StackData:
    """The re-blur evidence of a stack: every frame's blur bank and every pair's optics.

    ``frames`` ``(N, H, W)`` float32; each frame is blurred once, up to the deepest bank level
    any of its pairs needs (frame ``i`` serves ``Δσ < 0`` of pair ``(i, j)``, ``j`` ``Δσ > 0``),
    in ``workers`` threads.
    """

    def __init__(
        self,
        frames: NDArray,
        pairs: Sequence[tuple[int, int]],
        intervals: Sequence[tuple[float, float]],
        sweep: Sweep,
        depth_range: tuple[float, float],
        bank: BlurBank,
        noise_sigma: float,
        workers: int = 1,
    ) -> None:
        self.frames = np.asarray(frames, np.float32)
        self.pairs = [PairOptics(i, j, tuple(iv)) for (i, j), iv in zip(pairs, intervals,
                                                                         strict=True)]
        self.sweep, self.bank, self.noise_sigma = sweep, bank, noise_sigma
        self.depth_range = tuple(float(v) for v in depth_range)
        self.workers = max(1, workers)
        need = _levels_needed(pairs, intervals, bank)
        with ThreadPoolExecutor(self.workers) as pool:
            levels = pool.map(lambda f: blur_levels(self.frames[f], bank, need[f], "opencv"),
                              need)
            self.levels = dict(zip(need, levels, strict=True))
        self.nats_per_residual = 1.0 / (2.0 * noise_variance(noise_sigma))
        self.noise_products = _kernel_products(bank)

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.frames.shape[1]), int(self.frames.shape[2])

    def depth(self, x: NDArray) -> NDArray[np.float64]:
        """Depth at ``x`` % of the working range."""
        lo, hi = self.depth_range
        return lo + (hi - lo) * np.asarray(x, np.float64) / 100.0

    def volume(self, values: NDArray, radius: int) -> FloatArray:
        """``Σ_pairs Φ_ij(Δσ_ij(D_l))/(2σ_n²|W|)`` ``(H, W, L)`` at the labels ``values`` (% of the
        range), over ``(2R+1)²`` windows: Eq. 25 with the bank blend of
        :func:`kernels.geometric.reference.data_term` at each label's ``Δσ``."""
        depths = self.depth(values)
        scale = np.float32(self.nats_per_residual / (2 * radius + 1) ** 2)
        h, w = self.shape

        def pair_planes(pair: PairOptics) -> FloatArray:
            out = np.empty((len(values), h, w), np.float32)
            parts: dict[tuple[int, int], tuple[FloatArray, FloatArray]] = {}
            for n, ds in enumerate(pair.delta_sigma(self.sweep, depths)):
                source, target = (pair.j, pair.i) if ds >= 0 else (pair.i, pair.j)
                lev = self.levels[source]
                k, a = self.bank.interpolation(np.array(ds * ds), n_levels=lev.shape[0])
                k = int(k)
                if (source, k) not in parts:
                    parts[source, k] = (lev[k] - self.frames[target], lev[k + 1] - lev[k])
                e, d = parts[source, k]
                np.multiply(d, np.float32(a), out=out[n])
                out[n] += e
                np.square(out[n], out=out[n])
                if radius:
                    out[n] = window_sum(out[n], radius)
            return out

        total: FloatArray | None = None
        with ThreadPoolExecutor(min(self.workers, len(self.pairs))) as pool:
            for planes in pool.map(pair_planes, self.pairs):
                total = planes if total is None else np.add(total, planes, out=total)
        assert total is not None
        total *= scale
        return np.ascontiguousarray(np.moveaxis(total, 0, -1))

    def terms(self, x: NDArray) -> DataTerms:
        """The data term at the depth map ``x`` and its derivatives in ``x`` (module doc, 4)."""
        depth = self.depth(x)
        span = (self.depth_range[1] - self.depth_range[0]) / 100.0  # depth per % of range
        eps = 1e-4 * span
        out = DataTerms.zeros(len(self.pairs), self.shape)
        var, n = self.bank.variances, self.noise_products
        for p, pair in enumerate(self.pairs):
            u = pair.u(self.sweep, depth)
            du = (pair.u(self.sweep, depth + eps) - pair.u(self.sweep, depth - eps)) / (2 * eps)
            raw = signed_sqrt(u)
            ds = np.clip(raw, *pair.interval)
            inside = (raw > pair.interval[0]) & (raw < pair.interval[1])
            positive = ds >= 0
            pred = slope = target = None
            k = a = None
            for side, source, tgt in ((True, pair.j, pair.i), (False, pair.i, pair.j)):
                lev = self.levels[source]
                ks, as_ = self.bank.interpolation(ds * ds, n_levels=lev.shape[0])
                lk = np.take_along_axis(lev, ks[None], 0)[0].astype(np.float64)
                lk1 = np.take_along_axis(lev, ks[None] + 1, 0)[0].astype(np.float64)
                if pred is None:
                    pred, slope, target = lk + as_ * (lk1 - lk), lk1 - lk, self.frames[tgt]
                    k, a = ks, as_
                else:
                    m = positive == side
                    pred = np.where(m, lk + as_ * (lk1 - lk), pred)
                    slope = np.where(m, lk1 - lk, slope)
                    target = np.where(m, self.frames[tgt], target)
                    k, a = np.where(m, ks, k), np.where(m, as_, a)
            # t = Δσ² = |u|, a = (t − t_k)/Δt_k: da/dx = sign(u)·du/dD·(depth per %)/Δt_k
            da_dx = np.where(inside, np.sign(u) * du * span / (var[k + 1] - var[k]), 0.0)
            residual = pred - target
            out.residual[p] = residual * residual
            out.delta_sigma[p] = ds
            c = self.nats_per_residual
            out.gradient += c * 2.0 * residual * slope * da_dx
            out.curvature += c * 2.0 * slope * slope * da_dx * da_dx
            out.noise_curvature += (n[k + 1, k + 1] - 2 * n[k, k + 1] + n[k, k]) * da_dx * da_dx
            out.noise_nats += 0.5 * (1.0 + (1 - a) ** 2 * n[k, k] + 2 * a * (1 - a) * n[k, k + 1]
                                     + a * a * n[k + 1, k + 1])
        out.nats[...] = self.nats_per_residual * out.residual.sum(axis=0)
        return out


def _kernel_products(bank: BlurBank) -> NDArray[np.float64]:
    """``⟨G_a, G_b⟩`` of the bank's 2-D kernels (separable: the square of the 1-D product).

    White noise of unit variance blurred by ``(1 − a)G_k + a G_{k+1}`` has the variance
    ``(1 − a)²⟨G_k, G_k⟩ + 2a(1 − a)⟨G_k, G_{k+1}⟩ + a²⟨G_{k+1}, G_{k+1}⟩``, and
    ``L_{k+1} − L_k`` has ``⟨G_{k+1}, G_{k+1}⟩ − 2⟨G_k, G_{k+1}⟩ + ⟨G_k, G_k⟩``.
    """
    kernels = bank.kernels
    n = max(len(k) for k in kernels)
    padded = np.stack([np.pad(k, (n - len(k)) // 2) for k in kernels])
    return (padded @ padded.T) ** 2


@dataclass
class DataTerms:
    """At one depth map: per pair ``Δσ`` and squared residual ``(P, H, W)``; summed over pairs,
    the data term in nats, its gradient (nats per %), its Gauss-Newton curvature (nats per %²),
    and what white noise of variance ``σ_n²`` alone would give, without texture: the expected
    data term (``Σ (1 + ‖G‖²)/2``, the source's blurred noise plus the target's) and the expected
    curvature."""

    delta_sigma: NDArray[np.float64]
    residual: NDArray[np.float64]
    nats: NDArray[np.float64]
    gradient: NDArray[np.float64]
    curvature: NDArray[np.float64]
    noise_curvature: NDArray[np.float64]
    noise_nats: NDArray[np.float64]

    @classmethod
    def zeros(cls, pairs: int, shape: tuple[int, int]) -> DataTerms:
        return cls(np.zeros((pairs,) + shape), np.zeros((pairs,) + shape),
                   *(np.zeros(shape) for _ in range(5)))


@dataclass(frozen=True)
class MRFDepth:
    """The MRF's answer for a stack: depth (NaN only where ``x`` is), confidence, and per pair
    the ``Δσ`` and mean squared residual at that depth; the MAP labels, their energy (quanta)
    and the optimiser's sweeps on the finest level."""

    depth: NDArray[np.float64]
    confidence: NDArray[np.float64]
    delta_sigma: NDArray[np.float64]
    residual: NDArray[np.float64]
    labels: NDArray[np.int32]
    energy: int
    sweeps: int


def stack_model(data: StackData, params: MRFParams,
                contrast: float) -> tuple[LabelModel, FloatArray]:
    """Step 1: the integer model of the stack over ``levels`` depth labels (% of the range), and
    the data volume in nats ``(H, W, L)`` before the misfit scaling."""
    values = np.linspace(0.0, 100.0, params.levels)
    nats = data.volume(values, params.window_radius)
    misfit = np.maximum(1.0, nats.min(axis=-1) / len(data.pairs)).astype(np.float32)
    model = build_model(nats / misfit[..., None], values, data.frames.mean(axis=0), params,
                        contrast)
    return model, nats


def mrf_depth(
    frames: NDArray,
    pairs: Sequence[tuple[int, int]],
    intervals: Sequence[tuple[float, float]],
    sweep: Sweep,
    depth_range: tuple[float, float],
    bank: BlurBank,
    params: MRFParams,
    noise_sigma: float,
    contrast: float,
    solver: Solver = solve,
    origin: tuple[int, int] = (0, 0),
    workers: int = 1,
) -> MRFDepth:
    """Steps 1-5 of the module docstring for a stack ``(N, H, W)``; ``origin``: the image
    position of the block, for the checkerboard colours and random numbers of the whole image."""
    data = StackData(frames, pairs, intervals, sweep, depth_range, bank, noise_sigma, workers)
    model, nats = stack_model(data, params, contrast)
    values = model.values
    result, _ = solve_coarse_to_fine(model, params.schedule(), params.scales, solver, origin,
                                     refine=params.schedule(refine=True))
    x = subpixel_label_value(model, result.labels)
    step = float(np.sqrt(params.relax_truncation * params.truncation))
    lines = LineField.of(x, model.weight_x / WEIGHT_ONE, model.weight_y / WEIGHT_ONE, step)
    for _ in range(params.gauss_newton):
        terms = data.terms(x)
        rho = noise_ratio(terms.nats, terms.noise_nats, *joined(x, step), params.evidence_scale)
        with np.errstate(invalid="ignore", divide="ignore"):
            mu = np.where(terms.curvature > 0, x - terms.gradient / terms.curvature, x)
        x = np.clip(solve_quadratic(x, mu, terms.curvature / rho, lines, params.membrane,
                                    params.curvature, params.relax), 0.0, 100.0)
    terms = data.terms(x)
    evidence = Evidence(terms.curvature, terms.noise_curvature, terms.nats, terms.noise_nats)
    conf, _ = evidence_confidence(evidence, nats, values, x, step, params.evidence_scale,
                                  params.noise_weight, params.ambiguity, params.precision_scale)
    return MRFDepth(data.depth(x), conf, terms.delta_sigma, terms.residual,
                    result.labels, energy(model, result.labels), result.sweeps)
