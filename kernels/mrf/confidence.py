"""The MRF's confidence: how much real evidence for its depth lies near a pixel.

The MRF gives every pixel a depth, also where the frames say nothing about it: the prior then
interpolates from wherever there is texture. A confidence that stays high there (as the marginal
precision of the Gaussian prior does: the prior is sure of its own interpolation) makes such
pixels look measured. Here the confidence counts only evidence that the data themselves carry,
gathered over a window that does not cross the depth field's lines:

- **Window**: ``W_ℓ``, an exponential window of scale ``ℓ`` (``evidence_scale`` px) in rows and
  then columns, weight ``e^{−d/ℓ}`` at ``d`` px and 1 at the pixel itself, that stops at every
  line of the final depth field (a jump of more than ``step``). It is run as recursive filters
  (the domain transform of Gastal & Oliveira 2011 with infinite cost at a line), so evidence on
  the far side of a step never supports a pixel.
- **Local noise**: shot noise makes bright pixels noisier than ``σ_n`` and dark ones quieter,
  and a fit that noise does not explain (near a depth edge) is as bad as more noise. Both show
  in the residual, which where only noise remains is ``Σ (1 + ‖G‖²)/2`` nats
  (:class:`kernels.mrf.stack.DataTerms`): ``ρ = W_ℓ(nats)/W_ℓ(expected)`` is the local noise
  variance in units of ``σ_n²``.
- **Information**: at the final depth each pair's prediction moves with depth as
  ``∂Î/∂x = (L_{k+1} − L_k)·da/dx``; ``F = Σ_pairs 2(∂Î/∂x)²/(2σ_n²)`` is the Fisher information
  of the pixel's data about ``x`` (nats per (% of range)²), ``F/ρ`` with the local noise. White
  noise alone gives ``∂Î/∂x`` a variance ``σ_n²‖G_{k+1} − G_k‖²(da/dx)²``, so an untextured pixel
  still shows ``F_n = Σ ‖G_{k+1} − G_k‖²(da/dx)²``; only what exceeds ``κ`` times it is evidence:
  ``J = max(0, W_ℓ(F/ρ) − κ W_ℓ(F_n))`` (``κ = noise_weight``).
- **Ambiguity**: the curvature at the answer says nothing about a second minimum elsewhere, and
  faint evidence often has one. So the window's data term is also evaluated with the whole
  depth field shifted by ``Δ``, ``D(Δ) = W_ℓ(d(x + Δ)/ρ)`` from the label volume ``d``, and must
  be higher at every shift of ``δ`` (``ambiguity``, % of range) or more, anywhere in the range,
  than at ``Δ = 0``.
  Shifting the field, not testing one depth for the whole window, keeps slopes from looking
  ambiguous. The margin ``m = min_{|Δ| ≥ δ} D(Δ) − D(0)`` bounds the information as a parabola
  would: ``J ≤ 2m/δ²``.
- **Confidence**: ``var = 1/J`` (% of range)², ``c = 1/(1 + var/(100 τ)²)`` with ``τ`` the
  ``precision_scale`` (a fraction of the working range): a standard error of ``100 τ`` % halves
  the confidence, as in the geometric method. A pixel farther than a few ``ℓ`` from texture, or
  whose window could as well be at another depth, has ``c ≈ 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

RATIO_FLOOR = 0.05  # ρ is kept above this: a noiseless render has no residual at all
WINDOW_REACH = 20.0  # tiles read 20ℓ: the window's weight there is e^−20


@dataclass(frozen=True)
class Evidence:
    """At the final depth, summed over the pairs: Fisher information and its white-noise part
    (nats per %²), the data term and its white-noise part (nats)."""

    information: NDArray[np.float64]
    noise_information: NDArray[np.float64]
    nats: NDArray[np.float64]
    noise_nats: NDArray[np.float64]


def window_reach(evidence_scale: float) -> int:
    """How far the evidence window reads (px): where its weight has fallen to ``e^−20``."""
    return math.ceil(WINDOW_REACH * evidence_scale)


def joined(x: NDArray, step: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Which 4-neighbour edges have no line: ``|Δx| ≤ step`` along rows ``(H, W−1)`` and columns
    ``(H−1, W)``."""
    x = np.asarray(x, np.float64)
    return np.abs(np.diff(x, axis=1)) <= step, np.abs(np.diff(x, axis=0)) <= step


def _recursive(a: NDArray, decay: NDArray, axis: int) -> NDArray:
    """``Σ_q decay^{|p−q|} a_q`` along ``axis`` (0 or 1), over runs that ``decay = 0`` cuts:
    a forward and a backward first-order recursion, in place along the array's own layout."""
    extra = (slice(None),) + (None,) * (a.ndim - 2)  # decay broadcasts over trailing axes

    def at(arr: NDArray, n: int) -> NDArray:
        return arr[n] if axis == 0 else arr[:, n]

    d = decay.astype(a.dtype)
    forward, backward = a.copy(), a.copy()
    tmp = np.empty_like(at(a, 0))
    for n in range(1, a.shape[axis]):
        np.multiply(at(d, n - 1)[extra], at(forward, n - 1), out=tmp)
        at(forward, n)[...] += tmp
    for n in range(a.shape[axis] - 2, -1, -1):
        np.multiply(at(d, n)[extra], at(backward, n + 1), out=tmp)
        at(backward, n)[...] += tmp
    forward += backward
    forward -= a
    return forward


def segment_window(image: NDArray, rows: NDArray[np.bool_], cols: NDArray[np.bool_],
                   evidence_scale: float) -> NDArray[np.float64]:
    """``W_ℓ(image)`` (module docstring) for ``(H, W)`` or ``(H, W, L)``; ``rows``, ``cols`` the
    joined edges of :func:`joined`."""
    decay = math.exp(-1.0 / evidence_scale)
    image = np.asarray(image)
    out = _recursive(image.astype(np.float64 if image.ndim == 2 else np.float32),
                     decay * rows, axis=1)
    return _recursive(out, decay * cols, axis=0)


def noise_ratio(nats: NDArray, noise_nats: NDArray, rows: NDArray[np.bool_],
                cols: NDArray[np.bool_], evidence_scale: float) -> NDArray[np.float64]:
    """``ρ``: the local noise variance in units of ``σ_n²`` (module docstring)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = (segment_window(nats, rows, cols, evidence_scale)
                 / segment_window(noise_nats, rows, cols, evidence_scale))
    return np.maximum(np.nan_to_num(ratio, nan=1.0), RATIO_FLOOR)


def ambiguity_margin(volume: NDArray, values: NDArray, x: NDArray, ratio: NDArray,
                     rows: NDArray[np.bool_], cols: NDArray[np.bool_], evidence_scale: float,
                     ambiguity: float, chunk: int = 32) -> NDArray[np.float64]:
    """``m = min_{|Δ| ≥ δ} D(Δ) − D(0)`` (nats, ≥ 0; module docstring), ``D(Δ) = W_ℓ(d(x + Δ)/ρ)``
    with the depth field shifted by ``Δ``, every label step from ``δ`` to the whole range
    either way; ``d`` is linear between labels, and a shift past the range's end costs what
    its end does (the field pressed against the end is an alternative too). Shifts run in
    chunks of ``chunk``, so memory stays at a few ``(H, W, chunk)`` arrays.

    Whole label steps keep each pixel's fraction between labels, so ``d(x + k·step)`` is one
    table per pixel, ``e[j] = (1 − f)·d[j] + f·d[j + 1]`` at ``j = ⌊x/step⌋ + k``, with
    ``e[−1] = d[0]`` and ``e[L−1] = d[L−1]`` for the ends.
    """
    step, last = values[1] - values[0], len(values) - 1
    pos = np.clip((x - values[0]) / step, 0, last)
    base = np.minimum(pos.astype(np.intp), last - 1)
    frac = (pos - base).astype(np.float32)[..., None]
    d = np.asarray(volume, np.float32)
    table = np.empty(d.shape[:2] + (last + 2,), np.float32)  # e[−1 … L−1], shifted by one
    inner = table[..., 1:-1]
    np.subtract(d[..., 1:], d[..., :-1], out=inner)
    inner *= frac
    inner += d[..., :-1]
    table[..., 0], table[..., -1] = d[..., 0], d[..., -1]
    table /= ratio[..., None].astype(np.float32)

    def shifted(ks: NDArray) -> NDArray:
        index = np.clip(base[..., None] + ks, -1, last) + 1
        return segment_window(np.take_along_axis(table, index, -1), rows, cols, evidence_scale)

    first = max(1, math.ceil(ambiguity / step - 1e-9))
    ks = np.arange(first, len(values))
    candidates = np.concatenate([-ks[::-1], ks])
    here = shifted(np.zeros(1, np.intp))[..., 0]
    far = np.full(x.shape, np.inf, np.float32)
    for c0 in range(0, len(candidates), chunk):
        far = np.minimum(far, shifted(candidates[c0 : c0 + chunk]).min(axis=-1))
    return np.maximum(far.astype(np.float64) - here, 0.0)


def evidence_confidence(
    evidence: Evidence,
    volume: NDArray,
    values: NDArray,
    x: NDArray,
    step: float,
    evidence_scale: float,
    noise_weight: float,
    ambiguity: float,
    precision_scale: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(c, ρ)``: the confidence in ``[0, 1]`` and the local noise ratio (module docstring)."""
    rows, cols = joined(x, step)
    ratio = noise_ratio(evidence.nats, evidence.noise_nats, rows, cols, evidence_scale)
    j = segment_window(evidence.information / ratio, rows, cols, evidence_scale)
    jn = segment_window(evidence.noise_information, rows, cols, evidence_scale)
    info = np.maximum(j - noise_weight * jn, 0.0)
    margin = ambiguity_margin(volume, values, x, ratio, rows, cols, evidence_scale, ambiguity)
    info = np.minimum(info, 2.0 * margin / ambiguity**2)
    tau2 = (100.0 * precision_scale) ** 2
    return info / (info + 1.0 / tau2), ratio
