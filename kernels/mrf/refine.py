"""The continuous refinement of the MAP depth: the prior's quadratic part, cut by the line process.

The discrete MAP (:mod:`kernels.mrf.reference`) decides where the steps are, to a label. Within
the pieces it leaves joined, the depth ``x`` (in % of the working range) is then refined
continuously under

    E(x) = Σ_p ½ P_p (x_p − μ_p)² + λ₁ Σ_{p~q} w_pq (x_p − x_q)² + λ₂ Σ_{p−q−r} (x_p − 2x_q + x_r)²

- the data term as a Gaussian around the MAP (precision ``P``, vertex ``μ``), which the
  Gauss-Newton loop of :mod:`kernels.mrf.stack` renews at each outer step;
- a first-order (membrane) term on each 4-neighbour edge ``p~q`` whose line is off, weighted by
  the line-field cue ``w`` of the discrete model;
- a second-order (curvature) term on each straight triple ``p−q−r`` of a row or column whose two
  edges both have their line off. It costs nothing on a plane, so a slope or a dome is not
  pulled flat, as the first-order term alone pulls it (the terraces of a truncated
  first-order prior).

An edge has its line **on** where the MAP jumps by more than ``step`` (% of the range) across
it: neither term crosses it, so steps stay as sharp as the MAP put them.

``E`` is quadratic, ``A x = b`` with ``A = diag(P) + λ₁ L + λ₂ B``. It is solved by a fixed number
of Chebyshev iterations preconditioned by ``diag(A)`` (Saad, *Iterative Methods for Sparse Linear
Systems*, Alg. 12.1). Every step is a local stencil with no global sum, so a tile with enough halo
gives the whole image's answer: each iteration reads two pixels further. The eigenvalues of
``diag(A)⁻¹A`` lie in ``(0, 4]`` for any such energy: Gershgorin, with ``‖a‖₁/|a_p| ≤ 4`` for both
cliques (``(1, −1)`` and ``(1, −2, 1)``), so the bounds are fixed and the same on every tile.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float32]
EIGEN_MAX = 4.0  # the Gershgorin bound of diag(A)⁻¹ A (module docstring)


@dataclass(frozen=True)
class LineField:
    """The neighbour relations the prior keeps, from the MAP depth.

    ``kx[y, x]`` joins ``(y, x)`` and ``(y, x+1)``, ``ky[y, x]`` joins ``(y, x)`` and ``(y+1, x)``:
    the line-field cue's weight, or 0 where the line is on. ``cx[y, x]`` is 1 where the triple
    ``(y, x), (y, x+1), (y, x+2)`` has both edges on, ``cy`` likewise down a column.
    """

    kx: FloatArray
    ky: FloatArray
    cx: FloatArray
    cy: FloatArray

    @classmethod
    def of(cls, depth: NDArray, weight_x: NDArray, weight_y: NDArray, step: float) -> LineField:
        """Lines where ``|Δdepth| > step``; ``weight_*`` the cue's weights in ``[0, 1]``."""
        d = np.asarray(depth, np.float64)
        jx = np.abs(np.diff(d, axis=1)) > step
        jy = np.abs(np.diff(d, axis=0)) > step
        kx = np.where(jx, 0.0, weight_x).astype(np.float32)
        ky = np.where(jy, 0.0, weight_y).astype(np.float32)
        cx = (~jx[:, :-1] & ~jx[:, 1:]).astype(np.float32)
        cy = (~jy[:-1, :] & ~jy[1:, :]).astype(np.float32)
        return cls(kx, ky, cx, cy)


def prior_product(x: FloatArray, lines: LineField, lam1: float, lam2: float) -> FloatArray:
    """``(λ₁ L + λ₂ B) x``: the gradient of the prior terms of ``E`` (module docstring)."""
    out = np.zeros_like(x)
    if lam1:
        fx = np.float32(2 * lam1) * lines.kx * np.diff(x, axis=1)
        out[:, :-1] -= fx
        out[:, 1:] += fx
        fy = np.float32(2 * lam1) * lines.ky * np.diff(x, axis=0)
        out[:-1, :] -= fy
        out[1:, :] += fy
    if lam2:
        sx = np.float32(2 * lam2) * lines.cx * (x[:, :-2] - 2 * x[:, 1:-1] + x[:, 2:])
        out[:, :-2] += sx
        out[:, 1:-1] -= 2 * sx
        out[:, 2:] += sx
        sy = np.float32(2 * lam2) * lines.cy * (x[:-2, :] - 2 * x[1:-1, :] + x[2:, :])
        out[:-2, :] += sy
        out[1:-1, :] -= 2 * sy
        out[2:, :] += sy
    return out


def prior_diagonal(shape: tuple[int, int], lines: LineField, lam1: float,
                   lam2: float) -> FloatArray:
    """The diagonal of ``λ₁ L + λ₂ B``."""
    d = np.zeros(shape, np.float32)
    if lam1:
        kx, ky = np.float32(2 * lam1) * lines.kx, np.float32(2 * lam1) * lines.ky
        d[:, :-1] += kx
        d[:, 1:] += kx
        d[:-1, :] += ky
        d[1:, :] += ky
    if lam2:
        cx, cy = np.float32(2 * lam2) * lines.cx, np.float32(2 * lam2) * lines.cy
        d[:, :-2] += cx
        d[:, 1:-1] += 4 * cx
        d[:, 2:] += cx
        d[:-2, :] += cy
        d[1:-1, :] += 4 * cy
        d[2:, :] += cy
    return d


def solve_quadratic(
    start: NDArray,
    mu: NDArray,
    precision: NDArray,
    lines: LineField,
    lam1: float,
    lam2: float,
    iterations: int,
) -> NDArray[np.float64]:
    """Minimise ``E`` from ``start`` by ``iterations`` Chebyshev steps (module docstring).

    The polynomial is tuned to the spectrum ``[4/n², 4]`` for ``n`` iterations: components
    below it (large pieces with no data) converge more slowly but never grow. A pixel with no
    data and no neighbour keeps its start. Single precision: the stencils are memory-bound.
    """
    f32 = np.float32
    x = np.asarray(start, f32).copy()
    prec = np.asarray(precision, f32)
    diag = prec + prior_diagonal(x.shape, lines, lam1, lam2)
    moves = diag > 0
    inverse = np.where(moves, f32(1) / np.where(moves, diag, f32(1)), f32(0)).astype(f32)
    b = prec * np.asarray(mu, f32)

    def product(v: FloatArray) -> FloatArray:
        return prec * v + prior_product(v, lines, lam1, lam2)

    low = EIGEN_MAX / max(iterations, 2) ** 2
    theta, delta = f32((EIGEN_MAX + low) / 2), f32((EIGEN_MAX - low) / 2)
    sigma = theta / delta
    rho = f32(1) / sigma
    r = b - product(x)
    d = inverse * r / theta
    for _ in range(iterations):
        x += d
        r -= product(d)
        rho_next = f32(1) / (f32(2) * sigma - rho)
        d = rho_next * rho * d + (f32(2) * rho_next / delta) * inverse * r
        rho = rho_next
    return x.astype(np.float64)
