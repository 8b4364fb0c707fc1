"""The integer part of :mod:`kernels.stereo.reference` as Taichi kernels (CPU, CUDA or Vulkan).

The kernels of ``stereo.cl``, organised for scalar code (Taichi does not vectorise these loops
on the CPU): the window weights; the cost volume (one pixel per iteration, its labels in an
inner loop over side views padded with their edge columns); the SGM paths
(one path line per iteration, or eight columns walked row by row for the vertical paths, the
previous label row in a scratch array with a guard); and the winners (one row per iteration,
the side views' winners as running minima of the key ``S·D + label``). The volumes stay in
Taichi ndarrays (on the device for a GPU); all arithmetic is on integers, so the results equal
the reference's bit for bit.

``device``: ``None`` or ``"cpu"``, ``"cuda"``, ``"vulkan"``, or ``"gpu"`` (CUDA, then Vulkan).
(No ``from __future__ import annotations`` here: Taichi reads the kernels' annotations as types.)
"""

import functools
from typing import Any

import numpy as np

from kernels.runtime import start_taichi, taichi_info, taichi_lock
from kernels.stereo.reference import (
    COST_MAX,
    RECIP_ONE,
    RECIP_SHIFT,
    WINNER_ARRAYS,
    StereoMatch,
    StereoParams,
    check_views,
    weight_table,
)

BIG = 1 << 28  # larger than any path cost, small enough that BIG + P1 cannot overflow
COLS = 8  # columns per iteration of the vertical paths


@functools.cache
def _kernels() -> Any:
    """The kernels, defined once Taichi has started (their types need the module)."""
    import taichi as ti

    i32_2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
    i32_3 = ti.types.ndarray(dtype=ti.i32, ndim=3)
    i16_3 = ti.types.ndarray(dtype=ti.i16, ndim=3)
    u16_2 = ti.types.ndarray(dtype=ti.u16, ndim=2)
    i32_1 = ti.types.ndarray(dtype=ti.i32, ndim=1)

    @ti.kernel
    def block_weights(center: i32_2, table: i32_2, weights: i32_3, recip: i32_2):
        h, w = center.shape[0], center.shape[1]
        for y, x in ti.ndrange(h, w):
            c0 = center[y, x]
            wsum = 0
            for j in ti.static(range(9)):
                oy, ox = j // 3 - 1, j % 3 - 1
                t = center[ti.max(0, ti.min(h - 1, y + oy)), ti.max(0, ti.min(w - 1, x + ox))]
                wt = table[abs(oy) + abs(ox), abs(t - c0)]
                weights[y, x, j] = wt
                wsum += wt
            recip[y, x] = RECIP_ONE // wsum

    @ti.kernel
    def cost_volume(left: u16_2, center: i32_2, right: u16_2, weights: i32_3, recip: i32_2,
                    pad: ti.i32, dmin: ti.i32, cost: i16_3):
        h, w, labels = cost.shape[0], cost.shape[1], cost.shape[2]
        for y, x in ti.ndrange(h, w):
            r = recip[y, x]
            for i in range(labels):
                d = dmin + i
                num_l, num_r = 0, 0
                for j in ti.static(range(9)):
                    row = ti.max(0, ti.min(h - 1, y + j // 3 - 1))
                    col = ti.max(0, ti.min(w - 1, x + j % 3 - 1))
                    t = center[row, col]
                    wt = weights[y, x, j]
                    num_l += wt * abs(t - ti.cast(left[row, pad + col + d], ti.i32))
                    num_r += wt * abs(t - ti.cast(right[row, pad + col - d], ti.i32))
                cl = ti.select((x + d >= 0) & (x + d < w), (num_l * r) >> RECIP_SHIFT, COST_MAX)
                cr = ti.select((x - d >= 0) & (x - d < w), (num_r * r) >> RECIP_SHIFT, COST_MAX)
                cost[y, x, i] = ti.cast(ti.min(cl, cr), ti.i16)

    @ti.func
    def path_start(cost: ti.template(), total: ti.template(), buf: ti.template(), row, y, x):
        labels = cost.shape[2]
        m = BIG
        buf[row, labels] = BIG  # the guard above the last label
        for i in range(labels):
            v = ti.cast(cost[y, x, i], ti.i32)
            buf[row, i] = v
            m = ti.min(m, v)
            total[y, x, i] = total[y, x, i] + v
        return m

    @ti.func
    def path_step(cost: ti.template(), total: ti.template(), buf: ti.template(), row_in,
                  row_out, y, x, m, jump, p1):
        """L_r at (y, x) from the previous pixel's row ``buf[row_in]`` (least value m)."""
        labels = cost.shape[2]
        mj = m + jump
        nm = BIG
        below, here = BIG, buf[row_in, 0]
        buf[row_out, labels] = BIG
        for i in range(labels):
            above = buf[row_in, i + 1]
            best = ti.min(ti.min(here, mj), ti.min(below, above) + p1)
            v = ti.cast(cost[y, x, i], ti.i32) + best - m
            buf[row_out, i] = v
            nm = ti.min(nm, v)
            total[y, x, i] = total[y, x, i] + v
            below, here = here, above
        return nm

    @ti.kernel
    def sgm_path(cost: i16_3, center: i32_2, total: i32_3, buf: i32_2, dy: ti.i32,
                 dx: ti.i32, nlines: ti.i32, p1: ti.i32, p2: ti.i32, p2_edge: ti.i32):
        h, w = cost.shape[0], cost.shape[1]
        for line in range(nlines):
            y, x = 0, 0
            if dx == 0:
                x = line
                y = 0 if dy > 0 else h - 1
            elif line < h:
                y = line
                x = 0 if dx > 0 else w - 1
            else:
                x = line - h + 1 if dx > 0 else w - 2 - (line - h)
                y = 0 if dy > 0 else h - 1
            m = path_start(cost, total, buf, 2 * line, y, x)
            ip = center[y, x]
            side = 0
            y += dy
            x += dx
            while (y >= 0) & (y < h) & (x >= 0) & (x < w):
                ic = center[y, x]
                jump = ti.max(p1, (p2 * p2_edge) // (p2_edge + abs(ic - ip)))
                m = path_step(cost, total, buf, 2 * line + side, 2 * line + 1 - side, y, x, m,
                              jump, p1)
                side = 1 - side
                ip = ic
                y += dy
                x += dx

    @ti.kernel
    def sgm_vertical(cost: i16_3, center: i32_2, total: i32_3, buf: i32_2, mins: i32_1,
                     dy: ti.i32, p1: ti.i32, p2: ti.i32, p2_edge: ti.i32):
        h, w = cost.shape[0], cost.shape[1]
        for group in range((w + COLS - 1) // COLS):
            x0 = group * COLS
            n = ti.min(COLS, w - x0)
            y = 0 if dy > 0 else h - 1
            for c in range(n):
                mins[x0 + c] = path_start(cost, total, buf, 2 * (x0 + c), y, x0 + c)
            for step in range(1, h):
                yp = y
                y += dy
                side = (step - 1) % 2
                for c in range(n):
                    x = x0 + c
                    jump = ti.max(p1, (p2 * p2_edge) // (p2_edge + abs(center[y, x]
                                                                       - center[yp, x])))
                    mins[x] = path_step(cost, total, buf, 2 * x + side, 2 * x + 1 - side, y, x,
                                        mins[x], jump, p1)

    @ti.kernel
    def winners(total: i32_3, dmin: ti.i32, kpad: ti.i32, keys: i32_3, out: i32_3):
        h, w, labels = total.shape[0], total.shape[1], total.shape[2]
        for y in range(h):
            for u in range(w + 2 * kpad):
                keys[0, y, u] = 2147483647
                keys[1, y, u] = 2147483647
            for x in range(w):
                best, sb = 0, total[y, x, 0]
                for i in range(labels):
                    v = total[y, x, i]
                    if v < sb:
                        best, sb = i, v
                    key = v * labels + i
                    ul, ur = kpad + x + dmin + i, kpad + x - dmin - i
                    keys[0, y, ul] = ti.min(keys[0, y, ul], key)
                    keys[1, y, ur] = ti.min(keys[1, y, ur], key)
                second = 2147483647
                for i in range(labels):
                    if abs(i - best) >= 2:
                        second = ti.min(second, total[y, x, i])
                if second == 2147483647:
                    second = sb
                out[0, y, x] = best
                out[1, y, x] = sb
                out[2, y, x] = total[y, x, ti.max(best - 1, 0)]
                out[3, y, x] = total[y, x, ti.min(best + 1, labels - 1)]
                out[4, y, x] = second
            for x in range(w):
                kl, kr = keys[0, y, kpad + x], keys[1, y, kpad + x]
                out[5, y, x] = -1 if kl == 2147483647 else kl % labels
                out[6, y, x] = -1 if kr == 2147483647 else kr % labels

    return block_weights, cost_volume, sgm_path, sgm_vertical, winners


_scratch_arrays: dict[tuple[str, tuple[int, ...]], Any] = {}


def _scratch(ti: Any, name: str, shape: tuple[int, ...], dtype: Any = None) -> Any:
    """A Taichi ndarray of this shape, kept for the next call of the same size (a fresh one
    costs first-touch page faults comparable to the kernels that fill it)."""
    key = (name, tuple(shape))
    arr = _scratch_arrays.get(key)
    if arr is None:
        for old in [k for k in _scratch_arrays if k[0] == name]:
            del _scratch_arrays[old]
        arr = _scratch_arrays[key] = ti.ndarray(dtype=dtype or ti.i32, shape=tuple(shape))
    return arr


def path_lines(h: int, w: int, direction: tuple[int, int]) -> int:
    """How many path lines of direction ``(dy, dx)`` cover an ``h × w`` image."""
    dy, dx = direction
    if dx == 0:
        return w
    if dy == 0:
        return h
    return h + w - 1


def _cost(ti: Any, left: np.ndarray, center: np.ndarray, right: np.ndarray,
          disparity_range: tuple[int, int], params: StereoParams) -> tuple[Any, Any]:
    """The cost volume in a Taichi ndarray, and the centre view's."""
    block_weights, cost_volume, *_ = _kernels()
    h, w = check_views(left, center, right, disparity_range)
    d_min, d_max = (int(v) for v in disparity_range)
    labels = d_max - d_min + 1
    pad = max(abs(d_min), abs(d_max)) + 1
    side = [np.ascontiguousarray(np.pad(np.asarray(a, np.uint16), ((0, 0), (pad, pad)),
                                        mode="edge")) for a in (left, right)]
    cen = _scratch(ti, "center", (h, w))
    cen.from_numpy(np.ascontiguousarray(center, np.int32))
    weights = _scratch(ti, "weights", (h, w, 9))
    recip = _scratch(ti, "recip", (h, w))
    block_weights(cen, np.ascontiguousarray(weight_table(params)), weights, recip)
    cost = _scratch(ti, "cost", (h, w, labels), ti.i16)
    cost_volume(side[0], cen, side[1], weights, recip, pad, d_min, cost)
    return cost, cen


def cost_volume(left: np.ndarray, center: np.ndarray, right: np.ndarray,
                disparity_range: tuple[int, int], params: StereoParams, *,
                device: str | None = None, threads: int | None = None) -> np.ndarray:
    """:func:`kernels.stereo.reference.cost_volume` on Taichi."""
    ti = start_taichi(device, threads)
    with taichi_lock():
        cost, _ = _cost(ti, left, center, right, disparity_range, params)
        return cost.to_numpy()


def match(left: np.ndarray, center: np.ndarray, right: np.ndarray,
          disparity_range: tuple[int, int], params: StereoParams, *,
          device: str | None = None, threads: int | None = None) -> StereoMatch:
    """:func:`kernels.stereo.reference.match` on Taichi."""
    ti = start_taichi(device, threads)
    with taichi_lock():
        *_, sgm_path, sgm_vertical, winners = _kernels()
        cost, cen = _cost(ti, left, center, right, disparity_range, params)
        h, w, labels = cost.shape
        d_min = int(disparity_range[0])
        total = _scratch(ti, "total", (h, w, labels))
        total.fill(0)
        for dy, dx in params.directions:
            if dx == 0:
                sgm_vertical(cost, cen, total, _scratch(ti, "vbuf", (2 * w, labels + 1)),
                             _scratch(ti, "mins", (w,)), dy, params.p1, params.p2,
                             params.p2_edge)
            else:
                sgm_path(cost, cen, total, _scratch(ti, "buf", (2 * (h + w - 1), labels + 1)),
                         dy, dx, path_lines(h, w, (dy, dx)), params.p1, params.p2,
                         params.p2_edge)
        kpad = max(abs(d_min), abs(d_min + labels - 1)) + 1
        out = _scratch(ti, "winners", (len(WINNER_ARRAYS), h, w))
        winners(total, d_min, kpad, _scratch(ti, "keys", (2, h, w + 2 * kpad)), out)
        maps = out.to_numpy()
    return StereoMatch(d_min, labels, **{k: np.ascontiguousarray(maps[n])
                                         for n, k in enumerate(WINNER_ARRAYS)})


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    ti = start_taichi(device, threads)
    return {"backend": "taichi", "device": taichi_info().get("arch"),
            "threads": threads, "versions": {"taichi": ".".join(map(str, ti.__version__))}}
