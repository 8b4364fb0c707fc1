"""One depth map from several, each trustworthy only inside its own depth of field (thesis 003).

Each *group* is one depth map and the frames it was computed from: a stereo group's centre view
(one frame), or a DFD sweep's frames. Maps are in one unit; ``nearer`` says whether a smaller
value (depth in mm, the default) or a larger one (disparity, the thesis's grey levels) is nearer.

**DFEET** (Depth map Fusion from Edge Exploring Thresholding, §3.2.2), all four steps:

1. *Deviation correction.* Maps of a spatial system are seen from different heights: each map
   and its frames are shifted by the group's ``(dy, dx)`` onto the first group's grid (Fig. 3-10;
   zero for a temporal system). Pixels shifted in from outside are voids.
2. *Edge search.* The Laplacian of Gaussian (Eq. 38) marks where a group's frames are sharp; the
   edge image (``|∇²G * I|``, the largest over the group's frames) is convolved with a box (the
   thesis's "identity matrix"), and its maximum is the group's *representative focal point*,
   where the group is most surely in focus (Fig. 3-11).
3. *Thresholding.* Each group's representative depth is its map's value there (the median over
   the box, which a single noisy pixel cannot move); groups are ordered front to back and the
   ``N − 1`` thresholds are the means of neighbouring representative depths (Fig. 3-12). A group
   keeps only its own segment of depths.
4. *Combination.* Where segments overlap the front value wins (the thesis's larger grey level);
   voids are filled by the median of their valid neighbours (Fig. 3-14, 3-15), repeated until
   none is left.

**Confidence fusion** (:func:`fuse_by_confidence`), which uses what DFEET ignores: each map's own
per-pixel confidence and how sharp each group's frames are *at that pixel*. The in-focus
evidence of group ``g`` is its frames' windowed focus measure (:mod:`kernels.focus`), the largest
over its frames, divided by the largest over all groups: 1 for the sharpest group at a pixel.
Where the groups' depths of field are known, a group whose own estimate lies outside its depth
of field is discounted by the blur it would have there: the circle of confusion is linear in
inverse depth, ``c ∝ |1/Z − 1/s|``, so with ``u`` the inverse depth, ``u_c`` the middle of the
DOF in ``u`` and ``h`` its half-width, the *DOF membership* is ``m = min(1, (h/|u − u_c|)^q)``
(the CoC limit over the CoC at ``Z``, to the power ``q``). The weight is
``w_g = c_g · e_g^p · m_g``.

Which group proposes the depth (``pick``): ``"farthest"`` (the default) takes, among the
*plausible* groups (weight at least ``candidate_share`` of the largest), the one that puts the
pixel farthest away. The gross errors of stereo at depth edges are one-sided: window matching and
smoothing carry a foreground's disparity onto the background beside it, and a defocused
foreground's blur spreads its image over the background in a group focused behind it (its
stereo then matches the foreground there, however sharp the background texture is). A wrong
group is therefore nearly always *nearer* than the truth where the groups disagree; DFEET's
"front wins" picks exactly these. ``"weight"`` takes the group of largest weight. Every group
within ``agreement`` (relative, in inverse depth) of the proposal contributes to it in
proportion to its weight, averaged in inverse depth (where stereo's errors are symmetric).
Pixels with no weight are voids, filled by the median as in DFEET, and a final 5×5 median
(DERS's step f, wider) removes isolated picks of the wrong group.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kernels.focus import MEASURES, focus_measure
from kernels.lazy_import import LazyModule

cv2 = LazyModule("cv2")  # imported on first use: most commands never call it

FloatArray = NDArray[np.float32]
NEARER = ("smaller", "larger")
PICKS = ("farthest", "weight")


@dataclass(frozen=True)
class FusedDepth:
    """The fused map, its confidence in ``[0, 1]`` (0 where the map is NaN), the group each
    pixel came from (−1 for filled voids and remaining NaN), and the voids that were filled."""

    depth: FloatArray
    confidence: FloatArray
    source: NDArray[np.int32]
    filled: NDArray[np.bool_]


@dataclass(frozen=True)
class DfeetParams:
    """DFEET's parameters. ``focal_window`` is the box of step 2 in pixels (0: an eighth of the
    smaller image side); ``void_window`` the median window of step 4."""

    log_sigma: float = 2.0
    focal_window: int = 0
    void_window: int = 5
    nearer: str = "smaller"

    def __post_init__(self) -> None:
        if not self.log_sigma > 0:
            raise ValueError(f"log_sigma must be > 0, got {self.log_sigma}")
        if self.focal_window < 0:
            raise ValueError(f"focal_window must be >= 0, got {self.focal_window}")
        if self.void_window < 3 or self.void_window % 2 == 0:
            raise ValueError(f"void_window must be odd and >= 3, got {self.void_window}")
        if self.nearer not in NEARER:
            raise ValueError(f"nearer must be one of {', '.join(NEARER)}, got {self.nearer!r}")


@dataclass(frozen=True)
class ConfidenceFusionParams:
    """The confidence fusion's parameters. ``focus_sigma`` and ``focus_measure`` were chosen on a
    tuning scene; ``focus_power``, ``dof_power``, ``pick`` and ``candidate_share`` on rendered
    deep scenes of seeds 5-8 (not the benchmark's seeds 0-2; DOF_FUSION.md)."""

    focus_measure: str = "variance"
    focus_sigma: float = 4.0  # px: about 1/150 of the image width (chosen at 640 × 480)
    focus_power: float = 2.0
    dof_power: float = 2.0
    pick: str = "farthest"
    candidate_share: float = 0.01
    agreement: float = 0.1
    void_window: int = 5
    median: int = 5
    nearer: str = "smaller"

    def __post_init__(self) -> None:
        if self.focus_measure not in MEASURES:
            raise ValueError(f"focus_measure must be one of {', '.join(MEASURES)}")
        if not (self.focus_sigma > 0 and self.focus_power >= 0 and self.agreement >= 0
                and self.dof_power >= 0):
            raise ValueError("focus_sigma must be > 0, focus_power, dof_power and agreement "
                             ">= 0")
        if self.pick not in PICKS:
            raise ValueError(f"pick must be one of {', '.join(PICKS)}, got {self.pick!r}")
        if not 0 <= self.candidate_share <= 1:
            raise ValueError(f"candidate_share must be in [0, 1], got {self.candidate_share}")
        if self.void_window < 3 or self.void_window % 2 == 0:
            raise ValueError(f"void_window must be odd and >= 3, got {self.void_window}")
        if self.median not in (0, 3, 5):
            raise ValueError(f"median must be 0, 3 or 5, got {self.median}")
        if self.nearer not in NEARER:
            raise ValueError(f"nearer must be one of {', '.join(NEARER)}, got {self.nearer!r}")


def _check_groups(depths: NDArray, frames: Sequence[NDArray]) -> tuple[int, int, int]:
    depths = np.asarray(depths)
    if depths.ndim != 3 or depths.shape[0] < 1:
        raise ValueError(f"depths must be (G, H, W), got shape {depths.shape}")
    g, h, w = depths.shape
    if len(frames) != g:
        raise ValueError(f"{g} depth maps but frames for {len(frames)} groups")
    for k, f in enumerate(frames):
        if np.ndim(f) != 3 or np.shape(f)[1:] != (h, w):
            raise ValueError(f"group {k}: frames must be (N, {h}, {w}), got {np.shape(f)}")
    return g, h, w


# --- step 1: deviation correction ----------------------------------------------------------


def shift_map(image: NDArray, shift: tuple[float, float], nearest: bool) -> FloatArray:
    """``image`` moved by ``(dy, dx)`` px: ``out(y, x) = image(y − dy, x − dx)``; NaN outside.

    Depth maps move by the nearest pixel (no depth is invented between objects), frames
    bilinearly.
    """
    dy, dx = shift
    a = np.asarray(image, np.float32)
    if dy == 0 and dx == 0:
        return a.copy()
    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.warpAffine(a, m, (a.shape[1], a.shape[0]), flags=flags,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))


def correct_deviation(depths: NDArray, frames: Sequence[NDArray],
                      shifts: Sequence[tuple[float, float]] | None) -> tuple[
                          FloatArray, list[FloatArray]]:
    """Step 1: every group's map and frames on the first group's grid."""
    g = len(frames)
    shifts = list(shifts) if shifts is not None else [(0.0, 0.0)] * g
    if len(shifts) != g:
        raise ValueError(f"{g} groups but {len(shifts)} shifts")
    out = np.stack([shift_map(d, s, nearest=True) for d, s in zip(depths, shifts, strict=True)])
    moved = [np.stack([np.nan_to_num(shift_map(f, s, nearest=False)) for f in fr])
             for fr, s in zip(frames, shifts, strict=True)]
    return out, moved


# --- step 2: edge search --------------------------------------------------------------------


def log_kernel(sigma: float) -> NDArray[np.float64]:
    """The sampled ``∇²G`` of Eq. 38, ``((x² + y² − 2σ²)/σ⁴)·exp(−(x² + y²)/(2σ²))``, on
    ``|x|, |y| ≤ ⌈3σ⌉``, made zero-mean so that flat regions give no edge."""
    r = max(1, math.ceil(3.0 * sigma))
    y, x = np.mgrid[-r : r + 1, -r : r + 1].astype(np.float64)
    q = x * x + y * y
    k = (q - 2.0 * sigma**2) / sigma**4 * np.exp(-q / (2.0 * sigma**2))
    return k - k.mean()


def edge_image(frames: NDArray, sigma: float) -> FloatArray:
    """``|∇²G * I|`` (Eq. 38), the largest over a group's frames (mirrored edges)."""
    k = log_kernel(sigma).astype(np.float32)
    out = None
    for f in np.asarray(frames, np.float32):
        e = np.abs(cv2.filter2D(f, cv2.CV_32F, k, borderType=cv2.BORDER_REFLECT))
        out = e if out is None else np.maximum(out, e)
    return out


def focal_window(shape: tuple[int, int], window: int) -> int:
    """The box of step 2 (odd): ``window``, or an eighth of the smaller side when 0."""
    size = window or max(3, min(shape) // 8)
    return size | 1


def representative_focal_point(edges: NDArray, window: int) -> tuple[int, int]:
    """The centre of the ``window``-box holding the most edge energy (Fig. 3-11)."""
    box = cv2.boxFilter(np.asarray(edges, np.float32), cv2.CV_32F, (window, window),
                        normalize=True, borderType=cv2.BORDER_CONSTANT)
    y, x = np.unravel_index(int(np.argmax(box)), box.shape)
    return int(y), int(x)


# --- step 3: thresholds ---------------------------------------------------------------------


def representative_depth(depth: NDArray, point: tuple[int, int], window: int) -> float:
    """The map's median over the box around the representative focal point."""
    y, x = point
    r = window // 2
    patch = np.asarray(depth)[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1]
    finite = patch[np.isfinite(patch)]
    return float(np.median(finite)) if finite.size else math.nan


def segments(representative: Sequence[float], nearer: str) -> list[tuple[float, float]]:
    """Each group's depth segment ``(lo, hi]``: thresholds halfway between neighbouring
    representative depths, the outermost segments open (Fig. 3-12). Groups without a
    representative depth keep nothing."""
    rep = np.asarray(representative, np.float64)
    known = np.flatnonzero(np.isfinite(rep))
    out = [(math.nan, math.nan)] * len(rep)
    order = known[np.argsort(rep[known])]
    cuts = [-math.inf] + [0.5 * (rep[a] + rep[b]) for a, b in zip(order[:-1], order[1:],
                                                                  strict=True)] + [math.inf]
    for rank, g in enumerate(order):
        out[g] = (cuts[rank], cuts[rank + 1])
    return out


# --- step 4: combination --------------------------------------------------------------------


def front_choice(depths: NDArray, keep: NDArray[np.bool_], nearer: str) -> tuple[
        FloatArray, NDArray[np.int32]]:
    """Where several groups keep a pixel, the front one's value (and its group); NaN and −1
    where none does."""
    sign = 1.0 if nearer == "smaller" else -1.0
    key = np.where(keep, sign * np.asarray(depths, np.float64), np.inf)
    source = np.argmin(key, axis=0).astype(np.int32)
    value = np.take_along_axis(np.asarray(depths, np.float32), source[None], 0)[0]
    none = ~keep.any(axis=0)
    return np.where(none, np.nan, value).astype(np.float32), np.where(none, -1, source)


def fill_voids(depth: NDArray, window: int, max_passes: int = 1000) -> tuple[
        FloatArray, NDArray[np.bool_]]:
    """Voids (NaN) replaced by the median of the valid pixels of their ``window``-box, pass
    after pass, so large voids fill from their rims inwards; returns the map and what was
    filled. A map with no valid pixel stays NaN."""
    out = np.asarray(depth, np.float32).copy()
    start = np.isnan(out)
    r = window // 2
    for _ in range(max_passes):
        void = np.isnan(out)
        if not void.any() or void.all():
            break
        padded = np.pad(out, r, mode="constant", constant_values=np.nan)
        ys, xs = np.nonzero(void)
        stack = np.stack([padded[ys + dy, xs + dx] for dy in range(window)
                          for dx in range(window)])
        has = np.isfinite(stack).any(axis=0)
        if not has.any():
            break
        with np.errstate(all="ignore"):
            med = np.nanmedian(stack[:, has], axis=0)
        out[ys[has], xs[has]] = med
    return out, start & np.isfinite(out)


def dfeet(depths: NDArray, frames: Sequence[NDArray], params: DfeetParams,
          shifts: Sequence[tuple[float, float]] | None = None,
          confidences: NDArray | None = None) -> FusedDepth:
    """DFEET's four steps (module docstring) on ``G`` maps ``(G, H, W)`` and their frames.

    The fused confidence is the source map's confidence (1 without ``confidences``); a filled
    void gets half the median confidence of its neighbours.
    """
    g, h, w = _check_groups(depths, frames)
    maps, moved = correct_deviation(depths, frames, shifts)
    conf = (np.ones((g, h, w), np.float32) if confidences is None
            else np.asarray(confidences, np.float32))
    window = focal_window((h, w), params.focal_window)
    points = [representative_focal_point(edge_image(f, params.log_sigma), window)
              for f in moved]
    rep = [representative_depth(m, p, window) for m, p in zip(maps, points, strict=True)]
    segs = segments(rep, params.nearer)
    keep = np.stack([np.isfinite(m) & (m > lo) & (m <= hi) for m, (lo, hi) in zip(
        maps, segs, strict=True)])
    value, source = front_choice(maps, keep, params.nearer)
    picked = np.take_along_axis(conf, np.maximum(source, 0)[None], 0)[0]
    return _combine(value, np.where(source >= 0, picked, np.nan), source, params.void_window)


def _combine(value: NDArray, confidence: NDArray, source: NDArray[np.int32],
             window: int) -> FusedDepth:
    """Fill the voids (NaN) of ``value``; a filled pixel's confidence is half the median of its
    neighbours'."""
    fused, filled = fill_voids(value, window)
    c_filled, _ = fill_voids(np.asarray(confidence, np.float32), window)
    c = np.where(filled, 0.5 * c_filled, confidence)
    c = np.where(np.isfinite(fused), np.clip(np.nan_to_num(c), 0.0, 1.0), 0.0)
    return FusedDepth(fused, c.astype(np.float32),
                      np.where(filled | ~np.isfinite(fused), -1, source).astype(np.int32), filled)


# --- confidence fusion ----------------------------------------------------------------------


def focus_evidence(frames: Sequence[NDArray], measure: str, sigma: float) -> FloatArray:
    """``(G, H, W)``: each group's largest windowed focus measure over its frames, divided by
    the largest over all groups (1 for the sharpest group at a pixel, 0 where none has any)."""
    f = np.stack([np.max(np.stack([focus_measure(fr, measure, sigma) for fr in group]), axis=0)
                  for group in frames])
    top = f.max(axis=0, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(top > 0, f / top, 0.0).astype(np.float32)


def inverse_depth(maps: NDArray, nearer: str) -> NDArray[np.float64]:
    """Maps in a unit linear in inverse depth: ``1/Z`` for distances (``nearer="smaller"``),
    the values themselves for disparities and the like (``"larger"``); larger is nearer."""
    a = np.asarray(maps, np.float64)
    if nearer == "larger":
        return a
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 / a


def dof_membership(maps: NDArray, dof: Sequence[tuple[float, float]], power: float,
                   nearer: str) -> FloatArray:
    """``(G, H, W)``: ``min(1, (h/|u − u_c|)^power)`` for each group's own estimate (module
    docstring), 1 inside the group's depth of field ``(near, far)`` (in the maps' unit), 0 where
    the map is NaN."""
    u = inverse_depth(maps, nearer)
    out = np.zeros(u.shape, np.float32)
    for g, (near, far) in enumerate(dof):
        a, b = inverse_depth(np.array([near, far], np.float64), nearer)
        centre, half = 0.5 * (a + b), 0.5 * abs(a - b)
        if not half > 0:
            raise ValueError(f"group {g}: depth of field ({near}, {far}) is empty")
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = half / np.abs(u[g] - centre)
            m = np.where(ratio >= 1, 1.0, ratio**power)
        out[g] = np.where(np.isfinite(u[g]), m, 0.0)
    return out


def fuse_by_confidence(depths: NDArray, confidences: NDArray, frames: Sequence[NDArray],
                       params: ConfidenceFusionParams,
                       shifts: Sequence[tuple[float, float]] | None = None,
                       dof: Sequence[tuple[float, float]] | None = None) -> FusedDepth:
    """The confidence fusion of the module docstring on ``G`` maps ``(G, H, W)``; ``dof``, when
    known, is each group's depth of field ``(near, far)`` in the maps' unit."""
    g, h, w = _check_groups(depths, frames)
    conf = np.asarray(confidences, np.float32)
    if conf.shape != (g, h, w):
        raise ValueError(f"confidences must be {(g, h, w)}, got {conf.shape}")
    if dof is not None and len(dof) != g:
        raise ValueError(f"{g} depth maps but {len(dof)} depths of field")
    maps, moved = correct_deviation(depths, frames, shifts)
    if shifts is not None:
        conf = np.stack([np.nan_to_num(shift_map(c, s, nearest=True)) for c, s in zip(
            conf, shifts, strict=True)])
    evidence = focus_evidence(moved, params.focus_measure, params.focus_sigma)
    weight = np.where(np.isfinite(maps), np.clip(conf, 0, 1) * evidence**params.focus_power,
                      0.0)
    if dof is not None and params.dof_power > 0:
        weight = weight * dof_membership(maps, dof, params.dof_power, params.nearer)
    u = inverse_depth(maps, params.nearer)
    if params.pick == "farthest":
        plausible = (weight > 0) & (weight >= params.candidate_share
                                    * weight.max(axis=0, keepdims=True))
        lead = np.argmin(np.where(plausible, u, np.inf), axis=0)
    else:
        lead = np.argmax(weight, axis=0)
    proposal = np.take_along_axis(u, lead[None], 0)[0]
    with np.errstate(invalid="ignore"):
        agree = np.isfinite(u) & (np.abs(u - proposal[None])
                                  <= params.agreement * np.abs(proposal[None]))
    w_agree = np.where(agree, weight, 0.0)
    total = w_agree.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        u_mean = (w_agree * np.where(agree, u, 0.0)).sum(axis=0) / total
        value = u_mean if params.nearer == "larger" else 1.0 / u_mean
        share = total / weight.sum(axis=0)
    has = total > 0
    lead_conf = np.take_along_axis(conf, lead[None], 0)[0]
    fused = _combine(np.where(has, value, np.nan).astype(np.float32),
                     np.where(has, share * lead_conf, np.nan),
                     np.where(has, lead, -1).astype(np.int32), params.void_window)
    if params.median == 0 or not np.all(np.isfinite(fused.depth)):
        return fused
    return FusedDepth(cv2.medianBlur(fused.depth, params.median), fused.confidence,
                      fused.source, fused.filled)
