"""From blur at edges to blur everywhere: seed 001's segment mean, and Zhuo & Sim's matting.

- :func:`propagate_by_segments` (seed 001 §3.2): every segment takes the (weighted) mean of
  the edge blur inside it, "the local mean of edge blur". A segment with no edge inside takes
  the boundary-length-weighted mean of its already filled neighbours, one ring of segments at
  a time, and records how many rings away its value came from.
- :func:`propagate_by_matting` (Zhuo & Sim 2011, Eq. 12-13): the dense map ``d`` minimises
  ``dᵀ L d + λ (d − d̂)ᵀ D (d − d̂)`` with ``L`` the matting Laplacian of the image (Levin,
  Lischinski & Weiss 2008, Eq. 12) and ``D`` the indicator of the edge pixels: one sparse
  linear solve ``(L + λD) d = λ D d̂``. The seed compares against this (its Table 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy
from numpy.typing import NDArray


@dataclass(frozen=True)
class SegmentBlur:
    """Dense blur from segment means and what each pixel's segment knew.

    ``support``: total edge weight inside the pixel's segment (0 where it was filled from
    neighbours); ``spread``: weighted standard deviation of the edge blur inside it;
    ``rings``: 0 for a segment with edges, ``n`` for one filled ``n`` segments away, and
    ``-1`` where no segment of the image has an edge (``blur`` is 0 there).
    """

    blur: NDArray[np.float32]
    support: NDArray[np.float32]
    spread: NDArray[np.float32]
    rings: NDArray[np.int32]


def segment_adjacency(segments: NDArray[np.int32]) -> scipy.sparse.csr_matrix:
    """Symmetric ``(n, n)`` matrix of shared boundary lengths (4-neighbour pixel pairs)."""
    n = int(segments.max()) + 1
    a = np.concatenate([segments[:, :-1].ravel(), segments[:-1, :].ravel()])
    b = np.concatenate([segments[:, 1:].ravel(), segments[1:, :].ravel()])
    differ = a != b
    a, b = a[differ], b[differ]
    ones = np.ones(a.size, np.float64)
    m = scipy.sparse.coo_matrix((ones, (a, b)), shape=(n, n)).tocsr()
    return (m + m.T).tocsr()


def propagate_by_segments(values: NDArray, weights: NDArray,
                          segments: NDArray[np.int32], min_support: float = 0.0) -> SegmentBlur:
    """Weighted mean of ``values`` over each segment (seed 001 §3.2), then filled outward.

    ``values`` is the edge blur (NaN off edges), ``weights`` its non-negative weights (only
    finite values with positive weight count). Means are computed in float64 with
    ``np.bincount``, so the result does not depend on the order of pixels.

    ``min_support``: a segment whose total weight is below this is filled from its
    neighbours like one without edges (a large segment holding one or two stray edges, e.g.
    the sharp rim of an occluder, otherwise takes their blur for its whole area). If no
    segment reaches it, every segment with an edge keeps its own mean.
    """
    seg = np.asarray(segments)
    n = int(seg.max()) + 1
    v = np.asarray(values, np.float64).ravel()
    w = np.where(np.isfinite(v), np.asarray(weights, np.float64).ravel(), 0.0)
    w = np.where(w > 0, w, 0.0)
    v = np.where(w > 0, v, 0.0)
    labels = seg.ravel()
    total = np.bincount(labels, weights=w, minlength=n)
    first = np.bincount(labels, weights=w * v, minlength=n)
    second = np.bincount(labels, weights=w * v * v, minlength=n)
    has = total > 0
    if (total >= min_support).any():
        has &= total >= min_support
    mean = np.where(has, first / np.where(has, total, 1.0), 0.0)
    var = np.where(has, second / np.where(has, total, 1.0) - mean * mean, 0.0)
    spread = np.sqrt(np.clip(var, 0.0, None))
    rings = np.where(has, 0, -1).astype(np.int32)
    if has.any():
        adjacency = segment_adjacency(seg)
        ring = 0
        while (rings < 0).any():
            ring += 1
            known = (rings >= 0).astype(np.float64)
            length = adjacency @ known
            reach = (rings < 0) & (length > 0)
            if not reach.any():
                break  # segments with no path to an edge (cannot happen on one grid)
            filled = adjacency @ (known * mean)
            mean = np.where(reach, filled / np.where(reach, length, 1.0), mean)
            rings = np.where(reach, ring, rings)
        mean = np.where(rings < 0, 0.0, mean)
    shape = seg.shape
    return SegmentBlur(mean[seg].astype(np.float32).reshape(shape),
                       np.where(rings == 0, total, 0.0)[seg].astype(np.float32).reshape(shape),
                       spread[seg].astype(np.float32).reshape(shape),
                       rings[seg].reshape(shape))


def matting_laplacian(image: NDArray, epsilon: float = 1e-5) -> scipy.sparse.csr_matrix:
    """The matting Laplacian of a grey image (Levin et al. 2008, Eq. 12), 3×3 windows.

    ``L_ij = Σ_{k: i,j ∈ w_k} (δ_ij − (1 + (I_i − μ_k)(I_j − μ_k)/(σ_k² + ε/|w|)) / |w|)``
    over the windows ``w_k`` that lie inside the image (``|w| = 9``). Built as 25 diagonals
    of the flattened image: entry ``(i, i + o)`` sums the windows that hold both pixels.
    """
    img = np.asarray(image, np.float64)
    h, w = img.shape
    if h < 3 or w < 3:
        raise ValueError(f"the matting Laplacian needs an image of at least 3×3, got {h}×{w}")
    size = 9.0
    centre = (slice(1, h - 1), slice(1, w - 1))
    shifted = {(a, b): img[1 + a : h - 1 + a, 1 + b : w - 1 + b]
               for a in (-1, 0, 1) for b in (-1, 0, 1)}
    mu = sum(shifted.values()) / size
    var = sum(s * s for s in shifted.values()) / size - mu * mu
    inv = 1.0 / (var + epsilon / size)
    diagonals: dict[tuple[int, int], NDArray[np.float64]] = {}
    for (ay, ax), si in shifted.items():
        di = si - mu
        for (by, bx), sj in shifted.items():
            entry = (float((ay, ax) == (by, bx)) - (1.0 + di * (sj - mu) * inv) / size)
            off = (by - ay, bx - ax)
            acc = diagonals.setdefault(off, np.zeros((h, w)))
            # pixel i = window centre + a
            acc[centre[0].start + ay : centre[0].stop + ay,
                centre[1].start + ax : centre[1].stop + ax] += entry
    rows, cols, data = [], [], []
    index = np.arange(h * w, dtype=np.int64).reshape(h, w)
    for (dy, dx), acc in diagonals.items():
        ys = slice(max(0, -dy), h - max(0, dy))
        xs = slice(max(0, -dx), w - max(0, dx))
        i = index[ys, xs]
        rows.append(i.ravel())
        cols.append((i + dy * w + dx).ravel())
        data.append(acc[ys, xs].ravel())
    return scipy.sparse.csr_matrix((np.concatenate(data), (np.concatenate(rows),
                                                     np.concatenate(cols))), shape=(h * w,) * 2)


def propagate_by_matting(image: NDArray, values: NDArray, lam: float = 0.001,
                         epsilon: float = 1e-5) -> NDArray[np.float32]:
    """Zhuo & Sim's propagation: solve ``(L + λD) d = λ D d̂`` (their Eq. 12-13).

    ``values`` is the edge blur ``d̂`` (NaN off edges, which sets ``D``). ``λ = 0.001`` is
    the value in Zhuo & Sim's released demo. The system is symmetric positive definite (``L``
    is positive semi-definite with the constants in its null space, and ``D`` pins them);
    it is solved by SuperLU with a symmetric minimum-degree ordering, the direct solve their
    code uses. With no edge at all the map is 0.
    """
    v = np.asarray(values, np.float64)
    known = np.isfinite(v)
    if not known.any():
        return np.zeros(v.shape, np.float32)
    lap = matting_laplacian(image, epsilon)
    d = scipy.sparse.diags(known.ravel().astype(np.float64))
    rhs = lam * np.where(known, v, 0.0).ravel()
    system = (lap + lam * d).tocsc()
    solution = scipy.sparse.linalg.spsolve(system, rhs, permc_spec="MMD_AT_PLUS_A")
    return solution.reshape(v.shape).astype(np.float32)
