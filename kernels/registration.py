"""Registration of a focus stack: every frame onto a reference frame's pixel grid.

Real stacks move: a hand-held camera shifts between shots, a stage drifts, and magnification
changes with focus ("focus breathing"). Depth from focus or defocus compares the same scene
point across frames, so frames must first be aligned to within a small fraction of a pixel.

**Transforms.** A frame's transform ``M`` (2 × 3, OpenCV's ``x, y`` order) maps a point of the
reference frame's grid to where that scene point lies in the frame; the registered frame is
``frame(M·p)`` (``cv2.warpAffine`` with ``WARP_INVERSE_MAP``). Models, about the image centre
``c``, ``p' = A(p − c) + c + t``:

- ``translation``: ``A = I``;
- ``scale`` (the default): ``A = s·I``, translation plus magnification;
- ``similarity``: ``A = s·R(θ)``;
- ``affine``: any ``A``.

**Pairs.** Neighbouring frames differ little in focus, so each frame is aligned to its
neighbour on the reference's side, and the pair transforms are chained to the reference.
A pair is aligned coarse to fine on an image pyramid:

- each level is band-passed (a difference of Gaussians), which removes illumination gradients
  and noise and keeps the structure both frames share whatever their focus;
- at the coarsest level, phase correlation gives the starting translation (large hand-held
  shifts);
- at every level, Gauss-Newton iterations of the inverse-compositional Lucas-Kanade
  algorithm (Baker & Matthews 2004) minimise ``Σ (m(W(p; x)) − g·f(x))²`` over the model's
  parameters, with a least-squares gain ``g`` per iteration because defocus changes contrast.
  Gaussian defocus is zero-phase, so blur differences weaken the signal but do not bias it.

**Chaining and the pose graph.** Composing neighbour transforms, ``M_k = N_k ∘ M_j`` (``j``
the neighbour nearer the reference), adds up their errors along the chain. Pairs 2 and 4 frames
apart (started from the chain) add redundant measurements, and one weighted least-squares
solve over all pairs (:func:`solve_pose_graph`; linear in the models' parameters) spreads the
errors instead of accumulating them and discards failed pairs.

**Crop.** :func:`common_crop` is the largest axis-aligned rectangle of the reference grid that
every frame covers.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import scipy
from numpy.typing import NDArray

from kernels.lazy_import import LazyModule

cv2 = LazyModule("cv2")  # imported on first use: most commands never call it

MODELS = ("translation", "scale", "similarity", "affine")
FAILED = 3.0  # pair residual beyond which a pair counts as not matched
_N_PARAMS = {"translation": 2, "scale": 3, "similarity": 4, "affine": 6}


@dataclass(frozen=True)
class RegistrationParams:
    """Parameters of the pair alignment (defaults tuned on rendered stacks, see README)."""

    model: str = "scale"
    band_low: float = 1.0
    band_high: float = 4.0
    min_level_side: int = 48
    iterations: int = 30
    tolerance: float = 1e-3
    max_side: int = 1024
    points: int = 4000

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {', '.join(MODELS)}, got {self.model!r}")
        if not 0 < self.band_low < self.band_high:
            raise ValueError("band-pass needs 0 < band_low < band_high")
        if self.iterations < 1 or self.min_level_side < 16 or self.max_side < 64:
            raise ValueError("iterations >= 1, min_level_side >= 16 and max_side >= 64")
        if self.points < 100:
            raise ValueError(f"points must be >= 100, got {self.points}")


# --- transforms -----------------------------------------------------------------------------


def identity() -> NDArray[np.float64]:
    return np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def to3(m: NDArray) -> NDArray[np.float64]:
    """A 2 × 3 affine map as a 3 × 3 homogeneous matrix."""
    return np.vstack([np.asarray(m, np.float64), [0.0, 0.0, 1.0]])


def compose(outer: NDArray, inner: NDArray) -> NDArray[np.float64]:
    """``outer ∘ inner``: first ``inner``, then ``outer``."""
    return (to3(outer) @ to3(inner))[:2]


def invert(m: NDArray) -> NDArray[np.float64]:
    """The inverse map (closed form: LAPACK calls are slow to start on a busy machine)."""
    m = np.asarray(m, np.float64)
    a, t = m[:, :2], m[:, 2]
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    ai = np.array([[a[1, 1], -a[0, 1]], [-a[1, 0], a[0, 0]]]) / det
    return np.hstack([ai, (-ai @ t)[:, None]])


def apply(m: NDArray, xy: NDArray) -> NDArray[np.float64]:
    """Map points ``(..., 2)`` in ``x, y`` order."""
    m = np.asarray(m, np.float64)
    xy = np.asarray(xy, np.float64)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([m[0, 0] * x + m[0, 1] * y + m[0, 2], m[1, 0] * x + m[1, 1] * y + m[1, 2]],
                    -1)


def similarity_about(scale: float, shift_yx: tuple[float, float], centre_xy: tuple[float, float],
                     angle: float = 0.0) -> NDArray[np.float64]:
    """``p' = s·R(θ)(p − c) + c + t`` as a 2 × 3 matrix; ``shift_yx`` is ``(dy, dx)``."""
    a = scale * np.array([[math.cos(angle), -math.sin(angle)],
                          [math.sin(angle), math.cos(angle)]])
    c = np.asarray(centre_xy, np.float64)
    t = np.array([shift_yx[1], shift_yx[0]], np.float64)
    return np.hstack([a, (c - a @ c + t)[:, None]])


def change_grid(m: NDArray, factor: float, offset: float = 0.0) -> NDArray[np.float64]:
    """The same map on another grid, whose pixel ``i`` sits at ``factor·i + offset`` of this one.

    ``cv2.pyrDown`` keeps every second pixel centre (``factor=2, offset=0``); ``cv2.resize``
    by ``1/f`` aligns pixel areas (``factor=f, offset=(f − 1)/2``).
    """
    s = np.array([[factor, 0, offset], [0, factor, offset]])
    return compose(invert(s), compose(m, s))


def project(m: NDArray, model: str, centre_xy: tuple[float, float]) -> NDArray[np.float64]:
    """The nearest map of ``model`` (least squares on the linear part about ``centre``)."""
    m = np.asarray(m, np.float64)
    a = m[:, :2]
    c = np.asarray(centre_xy, np.float64)
    t = m[:, 2] + a @ c - c
    if model == "translation":
        a = np.eye(2)
    elif model == "scale":
        a = np.eye(2) * 0.5 * (a[0, 0] + a[1, 1])
    elif model == "similarity":
        p, q = 0.5 * (a[0, 0] + a[1, 1]), 0.5 * (a[1, 0] - a[0, 1])
        a = np.array([[p, -q], [q, p]])
    return np.hstack([a, (c - a @ c + t)[:, None]])


def warp_jacobian(model: str, dx: NDArray, dy: NDArray) -> NDArray[np.float64]:
    """``∂W/∂p`` at ``p = 0`` for points ``(dx, dy) = p − c``: shape ``(..., 2, n_params)``."""
    one, zero = np.ones_like(dx), np.zeros_like(dx)
    cols_x = [one, zero]
    cols_y = [zero, one]
    if model in ("scale", "similarity"):
        cols_x.append(dx)
        cols_y.append(dy)
    if model == "similarity":
        cols_x.append(-dy)
        cols_y.append(dx)
    if model == "affine":
        cols_x += [dx, dy, zero, zero]
        cols_y += [zero, zero, dx, dy]
    return np.stack([np.stack(cols_x, -1), np.stack(cols_y, -1)], -2)


def params_to_matrix(model: str, p: NDArray, centre_xy: NDArray) -> NDArray[np.float64]:
    """The warp ``W(p)`` about ``c`` for the parameterisation of :func:`warp_jacobian`."""
    tx, ty = p[0], p[1]
    if model == "translation":
        a = np.eye(2)
    elif model == "scale":
        a = np.eye(2) * (1 + p[2])
    elif model == "similarity":
        a = np.array([[1 + p[2], -p[3]], [p[3], 1 + p[2]]])
    else:
        a = np.array([[1 + p[2], p[3]], [p[4], 1 + p[5]]])
    c = np.asarray(centre_xy, np.float64)
    return np.hstack([a, (c - a @ c + np.array([tx, ty]))[:, None]])


# --- images ---------------------------------------------------------------------------------


def band_pass(image: NDArray, low: float, high: float) -> NDArray[np.float32]:
    """Difference of Gaussians ``G(low) * I − G(high) * I`` (cut at 3σ; half-sample symmetric
    edges)."""
    img = np.asarray(image, np.float32)

    def size(sigma: float) -> tuple[int, int]:
        k = 2 * math.ceil(3 * sigma) + 1
        return k, k

    a = cv2.GaussianBlur(img, size(low), low, borderType=cv2.BORDER_REFLECT)
    b = cv2.GaussianBlur(img, size(high), high, borderType=cv2.BORDER_REFLECT)
    return a - b


def pyramid(image: NDArray, min_side: int) -> list[NDArray[np.float32]]:
    """Finest first; each level halves the last (``cv2.pyrDown``) while its short side stays
    at least ``min_side``."""
    levels = [np.asarray(image, np.float32)]
    while min(levels[-1].shape) // 2 >= min_side:
        levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_REFLECT))
    return levels


def warp(image: NDArray, m: NDArray, shape: tuple[int, int] | None = None,
         interpolation: str = "linear") -> NDArray:
    """``image(M·p)`` on a grid of ``shape`` (default: the image's); outside is 0.
    ``interpolation``: ``linear`` or ``cubic``."""
    h, w = image.shape[:2] if shape is None else shape
    flags = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC}[interpolation]
    return cv2.warpAffine(image, np.asarray(m, np.float64), (w, h),
                          flags=flags | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def sample(image: NDArray, xy: NDArray) -> NDArray[np.float64]:
    """Bilinear samples of ``image`` at points ``(P, 2)`` (x, y), edges reflected."""
    p = len(xy)
    width = 1024
    rows = -(-p // width)
    q = np.zeros((rows * width, 2), np.float32)
    q[:p] = xy
    q = q.reshape(rows, width, 2)
    out = cv2.remap(image, q[..., 0], q[..., 1], cv2.INTER_CUBIC,
                    borderMode=cv2.BORDER_REFLECT)
    return out.reshape(-1)[:p].astype(np.float64)


def _phase_shift(fixed: NDArray, moving: NDArray) -> NDArray[np.float64]:
    """Translation ``t`` (x, y) with ``moving(p + t) ≈ fixed(p)``, by phase correlation."""
    win = cv2.createHanningWindow(fixed.shape[::-1], cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(np.float32(fixed), np.float32(moving), win)
    return np.array([dx, dy])


# --- one pair -------------------------------------------------------------------------------


@dataclass(frozen=True)
class PairResult:
    """``transform``: fixed-grid points to moving-frame points. ``residual``: the final RMS of
    ``m − g·f`` over the RMS of ``g·f`` (0 for a perfect match, about 1.4 for unrelated
    images)."""

    transform: NDArray[np.float64]
    residual: float
    iterations: int


@dataclass(frozen=True)
class _Level:
    """One pyramid level of a frame, band-passed, with what the inverse-compositional update
    needs when the frame is the fixed one: the strongest-gradient pixels, their values and
    steepest-descent rows ``∇f·∂W/∂p``."""

    image: NDArray[np.float32]
    points: NDArray[np.float64]
    values: NDArray[np.float64]
    steepest: NDArray[np.float64]
    hessian: NDArray[np.float64]

    @property
    def centre(self) -> NDArray[np.float64]:
        h, w = self.image.shape
        return np.array([(w - 1) / 2, (h - 1) / 2])


def _dot(a: NDArray, b: NDArray) -> float:
    """``a·b`` without BLAS: a threaded ``ddot`` stalls for milliseconds on a busy machine."""
    return float(np.einsum("i,i->", a, b))


def _gram(a: NDArray, w: NDArray | None = None) -> NDArray[np.float64]:
    """``aᵀ·diag(w)·a`` for a tall ``a`` (einsum: tiny BLAS calls stall when threaded)."""
    return np.einsum("pi,pj->ij", a, a if w is None else a * w[:, None])


def _strongest(gx: NDArray, gy: NDArray, border: int, count: int) -> tuple[NDArray, NDArray]:
    """Row and column of the ``count`` pixels of largest gradient, ``border`` px inside."""
    mag = (gx * gx + gy * gy)[border:-border, border:-border]
    flat = mag.ravel()
    if flat.size > count:
        pick = np.argpartition(flat, flat.size - count)[flat.size - count:]
    else:
        pick = np.arange(flat.size)
    ys, xs = np.unravel_index(np.sort(pick), mag.shape)
    return ys + border, xs + border


def prepare_frame(image: NDArray, params: RegistrationParams) -> list[_Level]:
    """The band-passed pyramid of one frame (finest first), ready to be either side of a pair."""
    levels = []
    for img in pyramid(image, params.min_level_side):
        b = band_pass(img, params.band_low, params.band_high)
        h, w = b.shape
        gx = cv2.Scharr(b, cv2.CV_32F, 1, 0, borderType=cv2.BORDER_REFLECT) / 32.0
        gy = cv2.Scharr(b, cv2.CV_32F, 0, 1, borderType=cv2.BORDER_REFLECT) / 32.0
        ys, xs = _strongest(gx, gy, 2, params.points)
        jac = warp_jacobian(params.model, xs - (w - 1) / 2, ys - (h - 1) / 2)
        sd = gx[ys, xs][:, None] * jac[:, 0, :] + gy[ys, xs][:, None] * jac[:, 1, :]
        sd = sd.astype(np.float64)
        levels.append(_Level(b, np.stack([xs, ys], -1).astype(np.float64),
                             b[ys, xs].astype(np.float64), sd, _gram(sd)))
    return levels


def _align_level(fixed: _Level, moving: NDArray, m: NDArray, model: str,
                 iterations: int, tolerance: float) -> tuple[NDArray, float, int]:
    """Inverse-compositional Gauss-Newton at one pyramid level (Baker & Matthews 2004) with a
    least-squares gain: minimise ``Σ (m(W(p; x)) − g·f(x))²`` over the fixed level's points."""
    h, w = fixed.image.shape
    centre = fixed.centre
    f, sd, pts = fixed.values, fixed.steepest, fixed.points
    corners = np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
    residual, used = float("nan"), 0
    for _ in range(iterations):
        used += 1
        q = apply(m, pts)
        inside = ((q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0)
                  & (q[:, 1] <= h - 1)).astype(np.float64)
        if inside.mean() < 0.5:  # the frames barely overlap: no match
            residual = float("inf")
            break
        mv = sample(moving, q) * inside
        fi = f * inside
        ff = max(_dot(fi, fi), 1e-30)
        gain = _dot(mv, fi) / ff
        if not gain > 0:
            gain = 1.0
        r = mv - gain * fi
        residual = float(np.sqrt(_dot(r, r) / (gain * gain * ff)))
        # Gauss-Newton step with J = g·inside·∇f·∂W/∂p
        out = inside == 0
        hess = fixed.hessian - _gram(sd[out]) if out.any() else fixed.hessian
        try:
            dp = np.linalg.solve(gain * hess, np.einsum("pi,p->i", sd, r * inside))
        except np.linalg.LinAlgError:  # no gradient to align on (a blank frame)
            residual = float("inf")
            break
        if not np.all(np.isfinite(dp)):
            residual = float("inf")
            break
        update = params_to_matrix(model, dp, centre)
        m = compose(m, invert(update))  # inverse composition: W(p) ← W(p) ∘ W(Δp)⁻¹
        if np.abs(apply(update, corners) - corners).max() < tolerance:
            break
    return m, residual, used


def align_prepared(fixed: list[_Level], moving: list[_Level], params: RegistrationParams,
                   initial: NDArray | None = None) -> PairResult:
    """:func:`align_pair` on frames already through :func:`prepare_frame`.

    A pair with an ``initial`` transform (from the chain) starts at half resolution: the start
    is already within a fraction of a pixel, and the coarse levels would only cost time.
    """
    top = len(fixed) - 1
    if initial is None:
        t = _phase_shift(fixed[top].image, moving[top].image)
        m = np.hstack([np.eye(2), t[:, None]])
    else:
        top = min(top, 1)
        m = change_grid(initial, 2.0**top)
    residual, total = float("nan"), 0
    for level in range(top, -1, -1):
        if level < top:
            m = change_grid(m, 0.5)
        tol = params.tolerance * (1 if level == 0 else 10)
        m, residual, used = _align_level(fixed[level], moving[level].image, m, params.model,
                                         params.iterations, tol)
        total += used
    if not plausible(m):
        residual = float("inf")
    return PairResult(m, residual, total)


def plausible(m: NDArray, limit: float = 1.5) -> bool:
    """Whether a pair transform could relate two frames of one focus stack: finite, and its
    linear part neither shrinks nor stretches any direction by more than ``limit``."""
    m = np.asarray(m, np.float64)
    if not np.all(np.isfinite(m)):
        return False
    sv = np.linalg.svd(m[:, :2], compute_uv=False)
    return bool(sv.min() > 1.0 / limit and sv.max() < limit)


def align_pair(fixed: NDArray, moving: NDArray, params: RegistrationParams,
               initial: NDArray | None = None) -> PairResult:
    """The transform ``M`` with ``moving(M·p) ≈ fixed(p)`` (2-D images of one shape).

    Without ``initial``, phase correlation at the coarsest level gives the start.
    """
    return align_prepared(prepare_frame(fixed, params), prepare_frame(moving, params), params,
                          initial)


# --- a stack --------------------------------------------------------------------------------


def _basis(model: str, q: NDArray, centre: NDArray) -> tuple[NDArray, NDArray]:
    """``M(q) = B·θ + e`` for the linear parameters ``θ`` of a model about ``centre``."""
    dx, dy = q[0] - centre[0], q[1] - centre[1]
    rows = {"translation": [[1, 0], [0, 1]],
            "scale": [[dx, 1, 0], [dy, 0, 1]],
            "similarity": [[dx, -dy, 1, 0], [dy, dx, 0, 1]],
            "affine": [[dx, dy, 0, 0, 1, 0], [0, 0, dx, dy, 0, 1]]}[model]
    e = np.asarray(q, np.float64) if model == "translation" else np.asarray(centre, np.float64)
    return np.array(rows, np.float64), e


def _theta_identity(model: str) -> NDArray[np.float64]:
    return np.array({"translation": [0, 0], "scale": [1, 0, 0], "similarity": [1, 0, 0, 0],
                     "affine": [1, 0, 0, 1, 0, 0]}[model], np.float64)


def _theta_to_matrix(model: str, theta: NDArray, centre: NDArray) -> NDArray[np.float64]:
    if model == "translation":
        return np.array([[1, 0, theta[0]], [0, 1, theta[1]]], np.float64)
    if model == "scale":
        a, t = np.eye(2) * theta[0], theta[1:3]
    elif model == "similarity":
        a, t = np.array([[theta[0], -theta[1]], [theta[1], theta[0]]]), theta[2:4]
    else:
        a, t = theta[:4].reshape(2, 2), theta[4:6]
    c = np.asarray(centre, np.float64)
    return np.hstack([a, (c - a @ c + t)[:, None]])


def solve_pose_graph(n: int, ref: int, pairs: list[tuple[int, int, NDArray, float]],
                     model: str, shape: tuple[int, int], rounds: int = 10) -> NDArray[np.float64]:
    """Transforms ``M_k`` (reference grid → frame ``k``) from pair measurements.

    Each pair ``(j, k, N, w)`` says ``M_k = N ∘ M_j``. At control points ``q`` (corners and
    centre) this is linear in the models' parameters, ``B_q θ_k − A_N B_q θ_j = A_N e + b_N −
    e``, so the weighted least squares over all pairs is one linear solve with ``M_ref = I``.
    Iteratively reweighted: a pair that disagrees with the solution by ``d`` px keeps
    ``1/(1 + (d/s)²)`` of its weight (Cauchy), ``s`` twice the median disagreement (at least
    0.05 px), so a failed pair cannot drag the others.
    """
    h, w = shape
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    controls = np.array([(0, 0), (w - 1, 0), (0, h - 1), (w - 1, h - 1), tuple(centre)],
                        np.float64)
    bases = [_basis(model, q, centre) for q in controls]
    bk = np.vstack([b for b, _ in bases])  # (2Q, n_par): M(q) = B_q·θ + e_q, stacked
    n_par = len(_theta_identity(model))
    unknown = [k for k in range(n) if k != ref]
    col = {k: i * n_par for i, k in enumerate(unknown)}
    theta_ref = _theta_identity(model)
    rows_per_pair = bk.shape[0]
    size = n_par * len(unknown)
    dummy = size  # the reference frame's columns: solved for, then dropped (θ_ref is fixed)
    # per pair: its rows over its two frames' columns [θ_k | θ_j], and the right-hand side
    local = np.zeros((len(pairs), rows_per_pair, 2 * n_par))
    target = np.zeros((len(pairs), rows_per_pair))
    cols = np.zeros((len(pairs), 2 * n_par), np.intp)
    for p, (j, k, m, _) in enumerate(pairs):
        a_n, b_n = m[:, :2], m[:, 2]
        bj = np.vstack([a_n @ b for b, _ in bases])
        t = np.concatenate([a_n @ eq + b_n - eq for _, eq in bases])
        local[p, :, :n_par] = bk
        local[p, :, n_par:] = -bj
        if k == ref:
            t = t - bk @ theta_ref
            local[p, :, :n_par] = 0.0
        if j == ref:
            t = t + bj @ theta_ref
            local[p, :, n_par:] = 0.0
        cols[p, :n_par] = dummy if k == ref else col[k] + np.arange(n_par)
        cols[p, n_par:] = dummy if j == ref else col[j] + np.arange(n_par)
        target[p] = t
    gram = np.einsum("pri,prj->pij", local, local)
    rhs = np.einsum("pri,pr->pi", local, target)
    base_weights = np.array([wt for *_, wt in pairs], np.float64)
    weights = base_weights.copy()
    theta = np.zeros(size)
    for _ in range(rounds):
        hess = np.zeros((size + 1, size + 1))
        grad = np.zeros(size + 1)
        np.add.at(hess, (cols[:, :, None], cols[:, None, :]), weights[:, None, None] * gram)
        np.add.at(grad, cols, weights[:, None] * rhs)
        # a frame that no chain of matched pairs ties to the reference stays at the identity
        blind = np.repeat([k not in _reached(n, ref, pairs, weights) for k in unknown],
                          n_par).astype(float)
        prior = np.tile(theta_ref, len(unknown))
        pin = blind * 1e6 * max(float(np.abs(hess).max()), 1.0)
        theta = scipy.linalg.solve(hess[:size, :size] + np.diag(pin + 1e-12),
                                   grad[:size] + pin * prior, assume_a="pos")
        # disagreement of each pair with the solution: the largest control-point residual
        full = np.append(theta, 0.0)
        resid = np.einsum("pri,pi->pr", local, full[cols]) - target
        disagreement = np.abs(resid).max(axis=1)
        scale = max(2.0 * float(np.median(disagreement)), 0.05)
        new = base_weights / (1.0 + (disagreement / scale) ** 2)  # Cauchy weights
        if np.allclose(new, weights, rtol=1e-3):
            break
        weights = new
    out = np.zeros((n, 2, 3))
    for k in range(n):
        out[k] = _theta_to_matrix(model, theta_ref if k == ref else
                                  theta[col[k]:col[k] + n_par], centre)
    return out


def _reached(n: int, ref: int, pairs: list[tuple[int, int, NDArray, float]],
             weights: NDArray) -> set[int]:
    """Frames connected to ``ref`` through pairs of positive weight."""
    links: dict[int, set[int]] = {k: set() for k in range(n)}
    for (j, k, _, _), wt in zip(pairs, weights, strict=True):
        if wt > 0:
            links[j].add(k)
            links[k].add(j)
    seen, todo = {ref}, [ref]
    while todo:
        for other in links[todo.pop()] - seen:
            seen.add(other)
            todo.append(other)
    return seen


@dataclass(frozen=True)
class StackRegistration:
    """``transforms[k]`` maps reference-grid points (full resolution) into frame ``k``.
    ``pairs`` lists ``(j, k, residual)`` of every pair measured."""

    transforms: NDArray[np.float64]
    pairs: list[tuple[int, int, float]]
    reference: int


def register_stack(frames: NDArray, params: RegistrationParams, reference: int | None = None,
                   separations: tuple[int, ...] = (1, 2, 4), threads: int | None = None
                   ) -> StackRegistration:
    """Align every frame of ``(N, H, W)`` to frame ``reference`` (default the middle one).

    Neighbours (separation 1) are aligned from a phase-correlation start and chained; pairs
    further apart start from the chain. All pair transforms then go into one least-squares
    pose graph (:func:`solve_pose_graph`), weighted by ``1/max(residual, 0.05)²``: the longer
    pairs tie the chain's ends to the reference and cancel most of its drift.
    """
    frames = np.asarray(frames)
    n, h, w = frames.shape
    ref = n // 2 if reference is None else int(reference)
    if not 0 <= ref < n:
        raise ValueError(f"reference frame must be in [0, {n - 1}], got {ref}")
    f = max(1, math.ceil(max(h, w) / params.max_side))
    if f > 1:
        size = (max(1, round(w / f)), max(1, round(h / f)))
        small = [cv2.resize(np.float32(fr), size, interpolation=cv2.INTER_AREA) for fr in frames]
    else:
        size = (w, h)
        small = [np.float32(fr) for fr in frames]
    workers = threads or os.cpu_count() or 1
    with ThreadPoolExecutor(max_workers=workers) as pool:
        prepared = list(pool.map(lambda img: prepare_frame(img, params), small))
        neighbours = [(k - 1 if k > ref else k + 1, k) for k in range(n) if k != ref]
        first = list(pool.map(lambda jk: align_prepared(prepared[jk[0]], prepared[jk[1]],
                                                        params), neighbours))
        chain = np.zeros((n, 2, 3))
        chain[ref] = identity()
        by_frame = {k: (j, pair) for (j, k), pair in zip(neighbours, first, strict=True)}
        for order in (range(ref + 1, n), range(ref - 1, -1, -1)):
            for k in order:
                j, pair = by_frame[k]
                chain[k] = compose(pair.transform, chain[j])
        measured: list[tuple[int, int, NDArray, float]] = [
            (j, k, pair.transform, pair.residual)
            for (j, k), pair in zip(neighbours, first, strict=True)]
        longer = [(k - sep if k > ref else k + sep, k) for sep in separations if sep != 1
                  for k in range(n) if k != ref]
        longer = [(j, k) for j, k in longer if 0 <= j < n and (j - ref) * (k - ref) >= 0]
        results = pool.map(lambda jk: align_prepared(
            prepared[jk[0]], prepared[jk[1]], params,
            compose(chain[jk[1]], invert(chain[jk[0]]))), longer)
        measured += [(j, k, pair.transform, pair.residual)
                     for (j, k), pair in zip(longer, results, strict=True)]
    # a residual above FAILED means the pair did not match (real pairs with very different
    # focus reach about 2; a search that ran off into noise lands far above)
    weighted = [(j, k, m, 1.0 / max(r, 0.05) ** 2 if np.isfinite(r) and r < FAILED else 0.0)
                for j, k, m, r in measured]
    out = solve_pose_graph(n, ref, weighted, params.model, small[0].shape)
    if f > 1:
        # back to full resolution: small pixel i sits at s·i + (s − 1)/2 of the full grid
        sx, sy = w / size[0], h / size[1]
        s = np.array([[sx, 0, 0.5 * (sx - 1)], [0, sy, 0.5 * (sy - 1)]])
        out = np.stack([compose(s, compose(m, invert(s))) for m in out])
    return StackRegistration(out, [(j, k, r) for j, k, _, r in measured], ref)


def covered(transform: NDArray, shape: tuple[int, int], grid: tuple[int, int]) -> NDArray:
    """Which reference-grid pixels (``grid`` = H, W) the frame of ``shape`` covers under
    ``transform`` (bilinear interpolation needs its four neighbours inside)."""
    gh, gw = grid
    h, w = shape
    ys, xs = np.mgrid[0:gh, 0:gw]
    q = apply(transform, np.stack([xs, ys], -1).astype(np.float64))
    eps = 1e-6
    return ((q[..., 0] >= -eps) & (q[..., 0] <= w - 1 + eps)
            & (q[..., 1] >= -eps) & (q[..., 1] <= h - 1 + eps))


def common_crop(transforms: NDArray, shape: tuple[int, int]) -> tuple[slice, slice]:
    """The largest axis-aligned rectangle of the reference grid that every frame covers.

    Starts from the bounding box of the common coverage and drops, one at a time, the border
    row or column with the most uncovered pixels, until none is left (exact for the
    translation and scale models, whose coverage is a rectangle).
    """
    mask = np.ones(shape, bool)
    for m in transforms:
        mask &= covered(m, shape, shape)
    if not mask.any():
        raise ValueError("the frames have no region in common")
    rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    while True:
        box = ~mask[y0:y1, x0:x1]
        if not box.any():
            return slice(int(y0), int(y1)), slice(int(x0), int(x1))
        sides = [box[0].sum(), box[-1].sum(), box[:, 0].sum(), box[:, -1].sum()]
        side = int(np.argmax(sides))
        if side == 0:
            y0 += 1
        elif side == 1:
            y1 -= 1
        elif side == 2:
            x0 += 1
        else:
            x1 -= 1


def registered_frame(frame: NDArray, transform: NDArray, crop: tuple[slice, slice],
                     interpolation: str = "linear") -> NDArray:
    """``frame(M·p)`` for ``p`` in the crop of the reference grid, in the frame's dtype
    (grey ``(H, W)`` or colour ``(H, W, C)``)."""
    ys, xs = crop
    shift = np.array([[1.0, 0, xs.start], [0, 1.0, ys.start]])
    m = compose(transform, shift)
    return warp(frame, m, (ys.stop - ys.start, xs.stop - xs.start), interpolation)
