"""All-in-focus fusion of a focus stack (seed 004, "Improved image fusion method based on sparse
decomposition"), and two simpler fusions to compare it with.

**DWT + sparse representation** (:func:`fuse_sparse`, the default):

1. Every frame is decomposed by an ``L``-level 2-D discrete wavelet transform (PyWavelets).
2. *High-frequency bands*, level by level: the three detail bands of a level are cut into
   overlapping ``p × p`` patches (``stride`` apart), each patch one vector of the three bands. A
   small dictionary (``atoms`` unit atoms) is learned per level from a subsample of the stack's
   patches (method of optimal directions, codes by orthogonal matching pursuit), and every
   patch is sparse-coded with ``sparsity`` atoms (at each patch position only the
   ``candidates`` frames of largest patch energy; the code's L1 norm grows with the energy, so
   the others are practically never the most active). A patch's *activity* is the L1 norm of
   its code; a coefficient's activity is the mean over the patches that cover it. Each
   coefficient takes the value of the frame of largest activity (max-activity rule); the
   decision map then goes through a 3 × 3 median over frame indices (consistency check:
   neighbours on one surface are in focus in neighbouring frames).
   The fused coefficients are the chosen frame's own coefficients, not their sparse
   reconstruction, so the dictionary decides but never smooths.
3. *Low band*: per coefficient, the frame whose image block behind it is sharpest: the energy
   of the frame's Laplacian over the coefficient's footprint and a ``block × block`` window of
   its neighbours (the paper's block sharpness rule, with a sliding block that leaves no block
   seams). Measured on the frame's pixels, not on the coarse band itself, where the blur
   differences between neighbouring frames no longer show.
4. The inverse DWT of the fused coefficients is the all-in-focus image. Colour stacks fuse the
   luminance and apply the same decisions to each channel's coefficients.

Levels are independent and run in parallel threads (the paper's "multithreading mechanism");
the sparse coding of a level runs over chunks of patches.

**Pick** (:func:`fuse_pick`): each pixel from the frame of its (fractional) focus index,
blended across seams by Gaussian-smoothed selection masks. **Argmax** (:func:`fuse_argmax`): the
plain per-pixel pick of the frame with the largest Laplacian energy, no blending.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import pywt
from numpy.typing import NDArray

from kernels.focus import laplacian_argmax
from kernels.lazy_import import LazyModule

cv2 = LazyModule("cv2")  # imported on first use: most commands never call it

FloatArray = NDArray[np.float32]


@dataclass(frozen=True)
class AifParams:
    """Parameters of the DWT + sparse-representation fusion (defaults tuned on rendered
    stacks, see README)."""

    wavelet: str = "haar"
    levels: int = 1
    patch: int = 2
    stride: int = 1
    atoms: int = 32
    sparsity: int = 2
    train_patches: int = 4000
    train_iterations: int = 6
    candidates: int = 4
    low_block: int = 1
    context: int = 9
    detail_context: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.wavelet not in pywt.wavelist(kind="discrete"):
            raise ValueError(f"wavelet {self.wavelet!r} is not a discrete PyWavelets wavelet")
        if not 1 <= self.levels <= 8:
            raise ValueError(f"levels must be in [1, 8], got {self.levels}")
        if self.patch < 2 or not 1 <= self.stride <= self.patch:
            raise ValueError(f"patch must be >= 2 and stride in [1, patch], got {self.patch}, "
                             f"{self.stride}")
        if not 1 <= self.sparsity <= 2:
            raise ValueError(f"sparsity must be 1 or 2, got {self.sparsity}")
        if self.atoms < 4 or self.train_patches < self.atoms or self.train_iterations < 0:
            raise ValueError("atoms >= 4, train_patches >= atoms, train_iterations >= 0")
        if self.low_block < 1 or self.low_block % 2 == 0:
            raise ValueError(f"low_block must be an odd number >= 1, got {self.low_block}")
        for name in ("context", "detail_context"):
            v = getattr(self, name)
            if v < 1 or v % 2 == 0:
                raise ValueError(f"{name} must be an odd number >= 1, got {v}")


# --- sparse coding --------------------------------------------------------------------------


def _omp_pair(x: NDArray, d: NDArray, gram: NDArray, sparsity: int
              ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Atoms ``k1, k2`` and coefficients ``b1, b2`` of the 1- or 2-sparse OMP codes."""
    corr = x @ d
    k1 = np.argmax(np.abs(corr), axis=1)
    c1 = np.take_along_axis(corr, k1[:, None], 1)[:, 0]
    if sparsity == 1:
        return k1, k1, c1, np.zeros_like(c1)
    # the residual after the first atom, correlated with every atom: (x − c₁·d₁)ᵀD
    resid = (x - c1[:, None] * d.T[k1]) @ d
    np.put_along_axis(resid, k1[:, None], 0.0, 1)
    k2 = np.argmax(np.abs(resid), axis=1)
    g12 = gram[k1, k2]
    c2 = np.take_along_axis(corr, k2[:, None], 1)[:, 0]
    det = 1.0 - g12 * g12
    safe = np.abs(det) > 1e-6
    inv = 1.0 / np.where(safe, det, 1.0)
    b1 = np.where(safe, (c1 - g12 * c2) * inv, c1)
    b2 = np.where(safe, (c2 - g12 * c1) * inv, 0.0)
    return k1, k2, b1, b2


def omp(x: NDArray, dictionary: NDArray, sparsity: int) -> NDArray[np.float32]:
    """Orthogonal matching pursuit codes ``(P, K)`` of patches ``x`` ``(P, d)`` over unit atoms
    ``dictionary`` ``(d, K)``, with 1 or 2 non-zeros.

    The second atom is the one most correlated with the residual ``x − α₁·d₁``, and both
    coefficients are then refitted by least squares (the "orthogonal" step), in closed form
    through the Gram matrix.
    """
    x = np.asarray(x, np.float32)
    d = np.asarray(dictionary, np.float32)
    k1, k2, b1, b2 = _omp_pair(x, d, d.T @ d, sparsity)
    rows = np.arange(len(x))
    codes = np.zeros((len(x), d.shape[1]), np.float32)
    codes[rows, k1] = b1
    codes[rows, k2] += b2
    return codes


def omp_activity(x: NDArray, dictionary: NDArray, sparsity: int, chunk: int = 32768,
                 threads: int | None = None) -> NDArray[np.float32]:
    """``‖α‖₁`` of each patch's :func:`omp` code, without forming the codes; chunks of
    patches run on ``threads`` threads (default one per CPU)."""
    x = np.asarray(x, np.float32)
    d = np.asarray(dictionary, np.float32)
    gram = d.T @ d
    out = np.empty(len(x), np.float32)

    def run(start: int) -> None:
        _, _, b1, b2 = _omp_pair(x[start : start + chunk], d, gram, sparsity)
        out[start : start + chunk] = np.abs(b1) + np.abs(b2)

    starts = range(0, len(x), chunk)
    if len(starts) == 1 or threads == 1:
        for start in starts:
            run(start)
    else:
        with ThreadPoolExecutor(max_workers=threads or os.cpu_count() or 1) as pool:
            list(pool.map(run, starts))
    return out


def learn_dictionary(patches: NDArray, atoms: int, sparsity: int, iterations: int,
                     rng: np.random.Generator) -> NDArray[np.float32]:
    """Unit atoms ``(d, atoms)`` by the method of optimal directions (Engan et al. 1999): code
    with :func:`omp`, then ``D = X·Aᵀ(A·Aᵀ)⁻¹`` and renormalise; unused atoms are replaced by
    the worst-represented patches."""
    x = np.asarray(patches, np.float32)
    norms = np.linalg.norm(x, axis=1)
    x = x[norms > 1e-12] / norms[norms > 1e-12, None]
    if len(x) < atoms:
        raise ValueError(f"{len(x)} non-zero patches cannot train {atoms} atoms")
    d = x[rng.choice(len(x), atoms, replace=False)].T.copy()
    for _ in range(iterations):
        a = omp(x, d, sparsity)
        gram = a.T @ a + 1e-6 * np.eye(atoms, dtype=np.float32)
        d = np.linalg.solve(gram, a.T @ x).T
        used = np.abs(a).sum(axis=0) > 0
        err = np.linalg.norm(x - a @ d.T, axis=1)
        worst = np.argsort(err)[::-1]
        d[:, ~used] = x[worst[: int((~used).sum())]].T
        n = np.linalg.norm(d, axis=0)
        d = d / np.where(n > 1e-12, n, 1.0)
    return d.astype(np.float32)


# --- patches of one level --------------------------------------------------------------------


def patch_grid(shape: tuple[int, int], patch: int, stride: int) -> tuple[int, int]:
    """Patch positions ``(Py, Px)`` along a band of ``shape`` (at least one each way)."""
    h, w = shape
    return max(1, (h - patch) // stride + 1), max(1, (w - patch) // stride + 1)


def _padded(bands: NDArray, patch: int) -> NDArray:
    h, w = bands.shape[-2:]
    if h >= patch and w >= patch:
        return bands
    pad = ((0, 0),) * (bands.ndim - 2) + ((0, max(0, patch - h)), (0, max(0, patch - w)))
    return np.pad(bands, pad)


def level_patches(bands: NDArray, patch: int, stride: int) -> NDArray[np.float32]:
    """All patches ``(N, Py, Px, 3·p²)`` of detail bands ``(N, 3, h, w)``."""
    n, b = bands.shape[:2]
    py, px = patch_grid(bands.shape[2:], patch, stride)
    bands = _padded(bands, patch)
    out = np.empty((n, py, px, b, patch, patch), np.float32)
    for dy in range(patch):
        for dx in range(patch):
            out[..., dy, dx] = bands[:, :, dy : dy + stride * py : stride,
                                     dx : dx + stride * px : stride].transpose(0, 2, 3, 1)
    return out.reshape(n, py, px, b * patch * patch)


def patches_at(bands: NDArray, where: tuple[NDArray, NDArray, NDArray], patch: int,
               stride: int) -> NDArray[np.float32]:
    """The patches ``(P, 3·p²)`` at ``(frame, py, px)`` index triples, as in
    :func:`level_patches`."""
    bands = _padded(bands, patch)
    k, py, px = (np.asarray(a, np.intp) for a in where)
    b = np.arange(bands.shape[1])
    d = np.arange(patch)
    ys = (py * stride)[:, None, None, None] + d[None, None, :, None]
    xs = (px * stride)[:, None, None, None] + d[None, None, None, :]
    out = bands[k[:, None, None, None], b[None, :, None, None], ys, xs]
    return out.reshape(len(k), -1).astype(np.float32, copy=False)


def patch_energy(bands: NDArray, patch: int, stride: int) -> NDArray[np.float32]:
    """``‖patch‖²`` at every patch position ``(N, Py, Px)``, without forming the patches."""
    py, px = patch_grid(bands.shape[2:], patch, stride)
    sq = np.square(_padded(bands, patch), dtype=np.float32).sum(axis=1)  # (N, h, w)
    out = np.zeros((bands.shape[0], py, px), np.float32)
    for dy in range(patch):
        for dx in range(patch):
            out += sq[:, dy : dy + stride * py : stride, dx : dx + stride * px : stride]
    return out


def spread_to_coefficients(activity: NDArray, patch: int, stride: int,
                           shape: tuple[int, int]) -> NDArray:
    """Mean activity of the patches covering each coefficient: ``(N, Py, Px)`` → ``(N, h, w)``."""
    n, py, px = activity.shape
    h, w = shape
    s = stride
    acc = np.zeros((n, max(h, s * (py - 1) + patch), max(w, s * (px - 1) + patch)), np.float32)
    cnt = np.zeros(acc.shape[1:], np.float32)
    for dy in range(patch):
        for dx in range(patch):
            acc[:, dy : dy + s * py : s, dx : dx + s * px : s] += activity
            cnt[dy : dy + s * py : s, dx : dx + s * px : s] += 1
    out = acc / np.maximum(cnt, 1)
    out = out[:, :h, :w]
    # coefficients beyond the last whole patch take the nearest patch's activity
    covered_h, covered_w = min(h, s * (py - 1) + patch), min(w, s * (px - 1) + patch)
    if covered_h < h:
        out[:, covered_h:] = out[:, covered_h - 1 : covered_h]
    if covered_w < w:
        out[:, :, covered_w:] = out[:, :, covered_w - 1 : covered_w]
    return out


def consistent(decision: NDArray) -> NDArray[np.intp]:
    """3 × 3 median of a frame-index map (frame indices are ordinal along the sweep)."""
    d = np.asarray(decision)
    if d.max(initial=0) < 256:
        return cv2.medianBlur(d.astype(np.uint8), 3).astype(np.intp)
    return cv2.medianBlur(d.astype(np.float32), 3).astype(np.intp)


def sparse_decision(bands: NDArray, params: AifParams, rng: np.random.Generator,
                    threads: int | None = None) -> NDArray[np.intp]:
    """The max-activity frame of each coefficient of one level's detail bands ``(N, 3, h, w)``."""
    n, _, h, w = bands.shape
    energy = patch_energy(bands, params.patch, params.stride)  # (N, Py, Px)
    flat_energy = energy.ravel()
    # train on the most energetic patches (in-focus texture) plus a random share
    count = min(params.train_patches, flat_energy.size)
    half = count // 2
    top = np.argpartition(flat_energy, flat_energy.size - half)[flat_energy.size - half:]
    pick = np.concatenate([top, rng.choice(flat_energy.size, count - half, replace=False)])
    train = patches_at(bands, np.unravel_index(pick, energy.shape), params.patch,
                       params.stride)
    if int((np.einsum("pd,pd->p", train, train) > 1e-20).sum()) < params.atoms:
        # (nearly) blank detail bands: nothing to learn; the patch energy decides
        return consistent(np.argmax(spread_to_coefficients(
            energy, params.patch, params.stride, (h, w)), axis=0))
    dictionary = learn_dictionary(train, params.atoms, params.sparsity,
                                  params.train_iterations, rng)
    m = params.candidates if 0 < params.candidates < n else n
    # only the m most energetic frames at a patch position can hold the most active code
    cand = (np.argpartition(-energy, m - 1, axis=0)[:m] if m < n
            else np.broadcast_to(np.arange(n)[:, None, None], energy.shape))
    py, px = np.broadcast_to(np.indices(energy.shape[1:])[:, None], (2,) + cand.shape)
    chosen = patches_at(bands, (cand.ravel(), py.ravel(), px.ravel()), params.patch,
                        params.stride)
    act = omp_activity(chosen, dictionary, params.sparsity, threads=threads)
    activity = np.zeros(energy.shape, np.float32)
    np.put_along_axis(activity, np.ascontiguousarray(cand), act.reshape(cand.shape), 0)
    per_coefficient = spread_to_coefficients(activity, params.patch, params.stride, (h, w))
    return consistent(np.argmax(two_scale(per_coefficient, params.detail_context), axis=0))


def block_sharpness(frames: NDArray, shape: tuple[int, int], block: int) -> NDArray[np.float32]:
    """Sharpness of each frame's image block behind every low-band coefficient ``(N, h, w)``:
    the energy of the frame's 3 × 3 Laplacian averaged over the coefficient's footprint
    (``cv2.INTER_AREA`` to the band's grid), then over ``block × block`` coefficients."""
    h, w = shape
    out = np.empty((len(frames), h, w), np.float32)
    for k, f in enumerate(frames):
        lap = cv2.Laplacian(np.float32(f), cv2.CV_32F, ksize=1, borderType=cv2.BORDER_REFLECT)
        pooled = cv2.resize(lap * lap, (w, h), interpolation=cv2.INTER_AREA)
        out[k] = cv2.boxFilter(pooled, cv2.CV_32F, (block, block), normalize=True,
                               borderType=cv2.BORDER_REFLECT)
    return out


def two_scale(measure: NDArray, context: int) -> NDArray[np.float32]:
    """A focus measure ``(N, h, w)`` normalised by its best frame, plus the same after a
    ``context × context`` box, normalised likewise.

    The fine term locates focus on steep surfaces; where it is flat among frames (weak texture,
    noise), the wide term decides. Each term is at most 1 and reaches 1 at its own best frame.
    """
    m = np.asarray(measure, np.float32)
    if context == 1:
        return m / np.maximum(m.max(axis=0), 1e-30)
    wide = np.stack([cv2.boxFilter(a, cv2.CV_32F, (context, context), normalize=True,
                                   borderType=cv2.BORDER_REFLECT) for a in m])
    return (m / np.maximum(m.max(axis=0), 1e-30)) + (wide / np.maximum(wide.max(axis=0), 1e-30))


def low_band_decision(frames: NDArray, shape: tuple[int, int], block: int, context: int
                      ) -> NDArray[np.intp]:
    """Per low-band coefficient, the frame whose image block is sharpest (block sharpness,
    at two scales: :func:`two_scale`)."""
    return consistent(np.argmax(two_scale(block_sharpness(frames, shape, block), context),
                                axis=0))


# --- the fusions ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Decisions:
    """Which frame every wavelet coefficient comes from: ``low`` for the approximation band,
    ``detail[l]`` for the detail bands of level ``l`` (PyWavelets order: coarsest first)."""

    low: NDArray[np.intp]
    detail: list[NDArray[np.intp]]


def _decompose(frames: NDArray, params: AifParams) -> list[list]:
    return [pywt.wavedec2(np.asarray(f, np.float32), params.wavelet, mode="symmetric",
                          level=params.levels) for f in frames]


def sparse_decisions(frames: NDArray, params: AifParams, threads: int | None = None
                     ) -> tuple[Decisions, list[list]]:
    """The decision maps of the luminance stack ``(N, H, W)``, and its coefficients."""
    coeffs = _decompose(frames, params)
    approx = np.stack([c[0] for c in coeffs])

    def level(i: int) -> NDArray[np.intp]:
        bands = np.stack([np.stack(c[i]) for c in coeffs])
        return sparse_decision(bands, params, np.random.default_rng(params.seed + i), threads)

    with ThreadPoolExecutor(max_workers=params.levels + 1) as pool:
        low = pool.submit(low_band_decision, frames, approx.shape[1:], params.low_block,
                          params.context)
        detail = list(pool.map(level, range(1, params.levels + 1)))
    return Decisions(low.result(), detail), coeffs


def _apply(coeffs: list[list], decisions: Decisions, params: AifParams,
           shape: tuple[int, int]) -> FloatArray:
    """Gather each coefficient from its frame, then the inverse DWT, cropped to ``shape``."""
    approx = np.stack([c[0] for c in coeffs])
    fused = [np.take_along_axis(approx, decisions.low[None], 0)[0]]
    for i, d in enumerate(decisions.detail, start=1):
        bands = np.stack([np.stack(c[i]) for c in coeffs])  # (N, 3, h, w)
        fused.append(tuple(np.take_along_axis(bands[:, b], d[None], 0)[0] for b in range(3)))
    out = pywt.waverec2(fused, params.wavelet, mode="symmetric")
    return out[: shape[0], : shape[1]].astype(np.float32)


def fuse_sparse(frames: NDArray, params: AifParams, color: NDArray | None = None,
                threads: int | None = None) -> FloatArray:
    """All-in-focus image by DWT + sparse representation (module docstring).

    ``frames`` ``(N, H, W)`` is the luminance; ``color`` ``(N, H, W, C)``, when given, is fused
    with the luminance's decisions and returned ``(H, W, C)``. Values keep the input's scale.
    """
    frames = np.asarray(frames, np.float32)
    shape = frames.shape[1:]
    decisions, coeffs = sparse_decisions(frames, params, threads)
    if color is None:
        return _apply(coeffs, decisions, params, shape)
    del coeffs
    channels = []
    for c in range(color.shape[-1]):
        channel = _decompose(np.asarray(color[..., c], np.float32), params)
        channels.append(_apply(channel, decisions, params, shape))
    return np.stack(channels, axis=-1)


def fuse_pick(frames: NDArray, index: NDArray, blend_sigma: float = 1.5,
              color: NDArray | None = None) -> FloatArray:
    """Each pixel from the frame nearest its focus ``index`` ``(H, W)``, the selection masks
    Gaussian-smoothed (``blend_sigma`` px) so that seams between frames blend."""
    src = np.asarray(frames if color is None else color, np.float32)
    n = src.shape[0]
    pick = np.clip(np.rint(np.nan_to_num(index, nan=(n - 1) / 2)), 0, n - 1).astype(np.intp)
    out = np.zeros(src.shape[1:], np.float32)
    total = np.zeros(pick.shape, np.float32)
    for k in np.unique(pick):
        mask = (pick == k).astype(np.float32)
        if blend_sigma > 0:
            mask = cv2.GaussianBlur(mask, (0, 0), blend_sigma, borderType=cv2.BORDER_REFLECT)
        total += mask
        out += (mask[..., None] if src.ndim == 4 else mask) * src[k]
    total = np.maximum(total, 1e-12)
    return out / (total[..., None] if src.ndim == 4 else total)


def fuse_argmax(frames: NDArray, color: NDArray | None = None, radius: int = 2
                ) -> tuple[FloatArray, NDArray[np.intp]]:
    """The plain baseline: each pixel from the frame of largest local Laplacian energy."""
    index = laplacian_argmax(frames, radius)
    src = np.asarray(frames if color is None else color, np.float32)
    picked = np.take_along_axis(src, (index[None, ..., None] if src.ndim == 4
                                      else index[None]), 0)[0]
    return picked, index
