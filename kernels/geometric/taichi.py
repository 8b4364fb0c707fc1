"""The geometric method of :mod:`kernels.geometric.reference` in Taichi (``ti.cpu`` by default;
CUDA or Vulkan).

``depth_stack`` and ``search_stack`` take the same arguments and give the same answer as the
reference's. The search is organised as
:mod:`kernels.geometric.plan` describes: per strip of output rows, every frame's bank levels once
(vertical then horizontal pass), then per pair the windowed moments ``P``, ``R`` (vertical
running sums, horizontal sums) and the search. Loops over columns run in blocks of
``BLOCK`` unrolled lanes, which is how Taichi's CPU code generator vectorises best.

The search per pixel follows the reference, with the shortcuts that do not change its answer:
the ends of a level's grid are the previous level's neighbours of its minimum (their Φ is known),
and where a level's interval lies within two bank intervals the moments are read once for the
level instead of once per candidate. The window selection, Eq. 29 and the fusion are two more
kernels (``select_pairs``, ``fuse``) over the search's results.

Device: ``None``/``"cpu"``, ``"cuda"`` or ``"vulkan"``; a missing GPU raises
:class:`kernels.runtime.BackendUnavailable` (no silent fallback). Every launch holds
:func:`kernels.runtime.taichi_lock`.
"""

# No "from __future__ import annotations": Taichi reads the kernels' annotations as objects.

import functools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from kernels.geometric.plan import (
    FramePlanes,
    level_table,
    padded_rows_cols,
    plan_stack,
    quantum_scale,
)
from kernels.geometric.reference import (
    DepthStack,
    GeometricParams,
    PairFields,
    StackSearch,
    check_depth_stack,
)
from kernels.optics import PairDepthMap
from kernels.runtime import BackendUnavailable, start_taichi, taichi_info, taichi_lock
from kernels.scale_space import BlurBank

BLOCK = 16  # columns per unrolled block
# raw frame types read as they are (others are converted to float32 first)
RAW_TYPES = {np.dtype(np.float32): lambda ti: ti.f32, np.dtype(np.uint16): lambda ti: ti.u16,
             np.dtype(np.uint8): lambda ti: ti.u8}
STRIP_ROWS = 64  # output rows per strip on the CPU
STRIP_BUDGET = 256 << 20  # bytes of intermediate arrays per strip


@functools.cache
def _kernels(ti: Any) -> dict[str, Any]:
    """The Taichi kernels, defined once the runtime is initialised."""
    nd = ti.types.ndarray
    f32, i32 = ti.f32, ti.i32

    @ti.kernel
    def pad_strip(raw: nd(ndim=3), slot_frame: nd(dtype=i32, ndim=1),
                  rows: nd(dtype=i32, ndim=1), cols: nd(dtype=i32, ndim=1), row0: i32,
                  scale: f32, src: nd(dtype=f32, ndim=3), n_slots: i32, src_rows: i32,
                  src_cols: i32):
        # src[s, q, c]: frame slot_frame[s] at reflected row rows[row0 + q], column cols[c]
        for s, q, c in ti.ndrange(n_slots, src_rows, src_cols):
            src[s, q, c] = scale * ti.cast(raw[slot_frame[s], rows[row0 + q], cols[c]], f32)

    @ti.kernel
    def vertical_blur(src: nd(dtype=f32, ndim=3), out: nd(dtype=f32, ndim=3),
                      z_frame: nd(dtype=i32, ndim=1), z_level: nd(dtype=i32, ndim=1),
                      taps: nd(dtype=f32, ndim=1), tap_offset: nd(dtype=i32, ndim=1),
                      tap_radius: nd(dtype=i32, ndim=1), n_z: i32, rows: i32, blocks: i32,
                      row0: i32):
        # out[z, r, c]: vertical pass of level row r at input column c
        for z, r, b in ti.ndrange(n_z, rows, blocks):
            f, k = z_frame[z], z_level[z]
            rk, off = tap_radius[k], tap_offset[k]
            acc = ti.Vector.zero(f32, BLOCK)
            for t in range(2 * rk + 1):
                w = taps[off + t]
                y = r + row0 + t - rk
                for j in ti.static(range(BLOCK)):
                    acc[j] += w * src[f, y, b * BLOCK + j]
            for j in ti.static(range(BLOCK)):
                out[z, r, b * BLOCK + j] = acc[j]

    @ti.kernel
    def horizontal_blur(vert: nd(dtype=f32, ndim=3), lev: nd(dtype=f32, ndim=3),
                        z_level: nd(dtype=i32, ndim=1), taps: nd(dtype=f32, ndim=1),
                        tap_offset: nd(dtype=i32, ndim=1), tap_radius: nd(dtype=i32, ndim=1),
                        n_z: i32, rows: i32, blocks: i32, col0: i32):
        # lev[z, r, c] = Σ_t g[t]·vert[z, r, c + col0 + t - rk]
        for z, r, b in ti.ndrange(n_z, rows, blocks):
            k = z_level[z]
            rk, off = tap_radius[k], tap_offset[k]
            acc = ti.Vector.zero(f32, BLOCK)
            for t in range(2 * rk + 1):
                w = taps[off + t]
                c = b * BLOCK + col0 + t - rk
                for j in ti.static(range(BLOCK)):
                    acc[j] += w * vert[z, r, c + j]
            for j in ti.static(range(BLOCK)):
                lev[z, r, b * BLOCK + j] = acc[j]

    @ti.func
    def qsq(x: f32, qscale: f32) -> ti.i64:
        """A square in integer quanta (search_plan.quantum_scale): exact sliding sums."""
        return ti.cast(x * x * qscale, ti.i64)

    @ti.kernel
    def vertical_sums(lev: nd(dtype=f32, ndim=3), vs_p: nd(dtype=ti.i64, ndim=3),
                      vs_r: nd(dtype=ti.i64, ndim=3), neg_src: i32, neg_tgt: i32, n_neg: i32,
                      pos_src: i32, pos_tgt: i32, n_pos: i32, rows_out: i32, blocks: i32,
                      wr: i32, qscale: f32):
        # vs_p[z, r, c] = Σ_{q=r}^{r+2wr} (L_k − T)²[q, c], vs_r likewise with (L_{k+1} − L_k)²,
        # in integer quanta
        for z, b in ti.ndrange(n_neg + n_pos, blocks):
            neg = z < n_neg
            k = z if neg else z - n_neg
            n = n_neg if neg else n_pos
            src = (neg_src if neg else pos_src) + k
            tgt = neg_tgt if neg else pos_tgt
            with_r = k + 1 < n
            sp = ti.Vector.zero(ti.i64, BLOCK)
            sr = ti.Vector.zero(ti.i64, BLOCK)
            for q in range(2 * wr):
                for j in ti.static(range(BLOCK)):
                    c = b * BLOCK + j
                    sp[j] += qsq(lev[src, q, c] - lev[tgt, q, c], qscale)
                    if with_r:
                        sr[j] += qsq(lev[src + 1, q, c] - lev[src, q, c], qscale)
            for r in range(rows_out):
                qn = r + 2 * wr
                for j in ti.static(range(BLOCK)):
                    c = b * BLOCK + j
                    sp[j] += qsq(lev[src, qn, c] - lev[tgt, qn, c], qscale)
                    vs_p[z, r, c] = sp[j]
                    sp[j] -= qsq(lev[src, r, c] - lev[tgt, r, c], qscale)
                    if with_r:
                        sr[j] += qsq(lev[src + 1, qn, c] - lev[src, qn, c], qscale)
                        vs_r[z, r, c] = sr[j]
                        sr[j] -= qsq(lev[src + 1, r, c] - lev[src, r, c], qscale)
                    else:
                        vs_r[z, r, c] = 0

    @ti.kernel
    def horizontal_sums(vs_p: nd(dtype=ti.i64, ndim=3), vs_r: nd(dtype=ti.i64, ndim=3),
                        mom_p: nd(dtype=f32, ndim=3), mom_r: nd(dtype=f32, ndim=3), n_z: i32,
                        rows_out: i32, width: i32, wr: i32, qscale: f32):
        # mom[z, r, x] = Σ_{i=0}^{2wr} vs[z, r, x + i], an exact integer running sum along the row
        for z, r in ti.ndrange(n_z, rows_out):
            sp, sr = ti.cast(0, ti.i64), ti.cast(0, ti.i64)
            for i in range(2 * wr):
                sp += vs_p[z, r, i]
                sr += vs_r[z, r, i]
            for x in range(width):
                sp += vs_p[z, r, x + 2 * wr]
                sr += vs_r[z, r, x + 2 * wr]
                mom_p[z, r, x] = ti.cast(sp, f32) / qscale
                mom_r[z, r, x] = ti.cast(sr, f32) / qscale
                sp -= vs_p[z, r, x]
                sr -= vs_r[z, r, x]

    @ti.func
    def candidate(c: f32, n_neg: i32, n_pos: i32, var: ti.template(), inv_dt: ti.template(),
                  ktable: ti.template(), ncell: i32, inv_cell: f32):
        """(k, z, a) of a candidate: table, one step, clamp (search_plan.level_table)."""
        t = c * c
        pos = c >= 0.0
        ci = ti.min(ti.cast(ti.abs(c) * inv_cell, i32), ncell - 1)
        k = ktable[ci]
        if var[k + 1] <= t:
            k += 1
        k = ti.min(k, (n_pos if pos else n_neg) - 2)
        a = ti.math.clamp((t - var[k]) * inv_dt[k], 0.0, 1.0)
        return k, (n_neg if pos else 0) + k, a

    @ti.kernel
    def search(mom_p: nd(dtype=f32, ndim=3), mom_r: nd(dtype=f32, ndim=3),
               var: nd(dtype=f32, ndim=1), inv_dt: nd(dtype=f32, ndim=1),
               ktable: nd(dtype=i32, ndim=1), ncell: i32, inv_cell: f32, n_neg: i32,
               n_pos: i32, alpha: f32, beta: f32, points: i32, levels: i32,
               noise_floor: f32, noise_var: f32, inv_span2: f32, area: f32, rows_out: i32,
               width: i32, out_delta: nd(dtype=f32, ndim=3), out_resid: nd(dtype=f32, ndim=3),
               out_conf: nd(dtype=f32, ndim=3), pair: i32, out_row0: i32):
        for r, x in ti.ndrange(rows_out, width):
            lo, hi = alpha, beta
            delta, phi_min, mean0 = alpha, 0.0, 0.0
            z_best, k_best = 0, 0
            lv, rv = 0.0, 0.0  # Φ at the ends of the next level's grid
            lz, lk, rz, rk = 0, 0, 0, 0
            for level in range(levels):
                step = (hi - lo) / points
                best_v, best, zb, kb = ti.math.inf, 0, 0, 0
                nlv, nlz, nlk, nrv, nrz, nrk = 0.0, 0, 0, 0.0, 0, 0
                pv, pz, pk = 0.0, 0, 0
                want_right = False
                total = 0.0
                # the fast path: every inner candidate lies within two bank intervals
                kd = rk - lk
                near = level >= 1 and (lz < n_neg) == (rz < n_neg) and -1 <= kd <= 1
                k0 = rk if kd < 0 else lk
                z0 = rz if kd < 0 else lz
                two = kd != 0
                var0, var1, idt0, idt1 = 0.0, 0.0, 0.0, 0.0
                p0, p1, p2, r0, r1 = 0.0, 0.0, 0.0, 0.0, 0.0
                if near:
                    var0, var1 = var[k0], var[k0 + 1]
                    idt0, idt1 = inv_dt[k0], inv_dt[k0 + 1]
                    p0, p1 = mom_p[z0, r, x], mom_p[z0 + 1, r, x]
                    p2 = p1
                    if two:
                        p2 = mom_p[z0 + 2, r, x]
                    r0, r1 = mom_r[z0, r, x], mom_r[z0 + 1, r, x]
                c = lo
                for i in range(points + 1):
                    v, zi, ki = 0.0, 0, 0
                    if level > 0 and i == 0:
                        v, zi, ki = lv, lz, lk
                    elif level > 0 and i == points:
                        v, zi, ki = rv, rz, rk
                    elif near:
                        t = c * c
                        up = two and t >= var1
                        a = ti.math.clamp((t - (var1 if up else var0)) * (idt1 if up else idt0),
                                          0.0, 1.0)
                        v = ((1.0 - a) * (p1 if up else p0) + a * (p2 if up else p1)
                             - a * (1.0 - a) * (r1 if up else r0))
                        zi = z0 + 1 if up else z0
                        ki = k0 + 1 if up else k0
                    else:
                        kc, zc, a = candidate(c, n_neg, n_pos, var, inv_dt, ktable, ncell,
                                              inv_cell)
                        v = ((1.0 - a) * mom_p[zc, r, x] + a * mom_p[zc + 1, r, x]
                             - a * (1.0 - a) * mom_r[zc, r, x])
                        zi, ki = zc, kc
                    total += v
                    if want_right:
                        nrv, nrz, nrk = v, zi, ki
                    want_right = v < best_v
                    if want_right:
                        nlv, nlz, nlk = pv, pz, pk
                        best_v, best, zb, kb = v, i, zi, ki
                    pv, pz, pk = v, zi, ki
                    c += step
                if level == 0:
                    mean0 = total / (points + 1)
                phi_min, z_best, k_best = best_v, zb, kb
                if best > 0:
                    lv, lz, lk = nlv, nlz, nlk
                else:
                    lv, lz, lk = best_v, zb, kb
                if best < points:
                    rv, rz, rk = nrv, nrz, nrk
                else:
                    rv, rz, rk = best_v, zb, kb
                below = ti.max(best - 1, 0)
                lo += step * below
                delta = lo + step * (best - below)
                hi = lo + step * (ti.min(best + 1, points) - below)
            idt = inv_dt[k_best]
            slope = mom_r[z_best, r, x] * idt * idt
            contrast = ti.math.clamp((mean0 - phi_min) / (mean0 + noise_floor + 1e-30), 0.0, 1.0)
            resid = phi_min / area
            var_u = ti.max(resid, noise_var) / ti.max(slope, 1e-30)
            out_delta[pair, out_row0 + r, x] = delta
            out_resid[pair, out_row0 + r, x] = resid
            out_conf[pair, out_row0 + r, x] = contrast / (1.0 + var_u * inv_span2)

    @ti.kernel
    def select_pairs(delta: nd(dtype=f32, ndim=3), resid: nd(dtype=f32, ndim=3),
                     conf: nd(dtype=f32, ndim=3), n_pairs: i32, height: i32, width: i32,
                     shift: i32, switch_noise: f32, switch_factor: f32,
                     maps: nd(dtype=f32, ndim=2), with_depth: i32,
                     s_delta: nd(dtype=f32, ndim=3), s_resid: nd(dtype=f32, ndim=3),
                     s_conf: nd(dtype=f32, ndim=3), s_depth: nd(dtype=f32, ndim=3)):
        # shiftable windows (reference.select_windows), then Eq. 29 (optics.PairDepthMap)
        for p, y, x in ti.ndrange(n_pairs, height, width):
            d, res, cf = delta[p, y, x], resid[p, y, x], conf[p, y, x]
            if shift > 0 and res > switch_noise:
                half_conf = 0.5 * cf
                for o in range(4):
                    dy = 0 if o < 2 else (-shift if o == 2 else shift)
                    dx = (-shift if o == 0 else shift) if o < 2 else 0
                    yy = ti.math.clamp(y + dy, 0, height - 1)
                    xx = ti.math.clamp(x + dx, 0, width - 1)
                    ro, co = resid[p, yy, xx], conf[p, yy, xx]
                    if ro * switch_factor < res and co >= half_conf:
                        d, res, cf = delta[p, yy, xx], ro, co
            dep = ti.math.nan
            if with_depth:
                u = d * ti.abs(d)
                if maps[p, 0] == 0.0:
                    dep = maps[p, 1] + maps[p, 2] * u
                else:
                    t = 1.0 + maps[p, 2] * u
                    if t >= 0.0:
                        xq = maps[p, 2] * u / (1.0 + ti.sqrt(t))
                        dep = 1.0 / (maps[p, 1] - maps[p, 3] * xq)
                        if not (dep > 0.0 and dep < ti.math.inf):
                            dep = ti.math.nan
                if not (dep == dep):
                    cf = 0.0
            s_delta[p, y, x], s_resid[p, y, x], s_conf[p, y, x] = d, res, cf
            s_depth[p, y, x] = dep

    @ti.kernel
    def fuse(s_conf: nd(dtype=f32, ndim=3), s_depth: nd(dtype=f32, ndim=3), n_pairs: i32,
             height: i32, width: i32, lo_hi: f32, lo_lo: f32, inv_width: f32, bins: i32,
             min_conf: f32, depth: nd(dtype=f32, ndim=2), conf: nd(dtype=f32, ndim=2)):
        # kernels/fusion.py: the three-bin mode of the vote histogram lies next to a vote,
        # so the candidates are the votes' bins and their neighbours (ties: lowest bin)
        for y, x in ti.ndrange(height, width):
            best_s, peak = -1.0, 0
            for p in range(n_pairs):
                ip = _bin(s_depth[p, y, x], lo_hi, lo_lo, inv_width, bins)
                for step in range(-1, 2):
                    b = ip + step
                    if 0 <= b < bins:
                        total = 0.0
                        for q in range(n_pairs):
                            gap = _bin(s_depth[q, y, x], lo_hi, lo_lo, inv_width, bins) - b
                            if -1 <= gap <= 1:
                                total += _vote(s_conf[q, y, x], s_depth[q, y, x])
                        if total > best_s or (total == best_s and b < peak):
                            best_s, peak = total, b
            sw, swd, sv_in, sv = 0.0, 0.0, 0.0, 0.0
            for q in range(n_pairs):
                dq = s_depth[q, y, x]
                v = _vote(s_conf[q, y, x], dq)
                sv += v
                gap = _bin(dq, lo_hi, lo_lo, inv_width, bins) - peak
                if -1 <= gap <= 1 and dq == dq:
                    w = v / (1.0 - v)
                    sw += w
                    swd += w * ((dq - lo_hi) - lo_lo)
                    sv_in += v
            c = (sv_in / sv) * (sw / (1.0 + sw))
            if not (c == c):
                c = 0.0
            if c >= min_conf:
                depth[y, x] = (swd / sw + lo_lo) + lo_hi
                conf[y, x] = ti.min(c, 1.0)
            else:
                depth[y, x] = ti.math.nan
                conf[y, x] = 0.0

    @ti.func
    def _vote(c: f32, d: f32) -> f32:
        v = 0.0
        if d == d:
            v = ti.math.clamp(c, 0.0, 0.999)
        return v

    @ti.func
    def _bin(d: f32, lo_hi: f32, lo_lo: f32, inv_width: f32, bins: i32) -> i32:
        b = 0.0
        if d == d:
            b = ti.math.clamp(((d - lo_hi) - lo_lo) * inv_width, 0.0, bins - 1.0)
        return ti.cast(b, i32)

    return {"pad_strip": pad_strip, "vertical_blur": vertical_blur,
            "horizontal_blur": horizontal_blur,
            "vertical_sums": vertical_sums, "horizontal_sums": horizontal_sums,
            "search": search, "select_pairs": select_pairs, "fuse": fuse}


def search_stack(
    frames: np.ndarray,
    pairs: Sequence[tuple[int, int]],
    intervals: Sequence[tuple[float, float]],
    bank: BlurBank,
    params: GeometricParams,
    noise_sigma: float,
    *,
    device: str | None = None,
    threads: int | None = None,
) -> StackSearch:
    """:func:`kernels.geometric.reference.search_stack` with Taichi."""
    frames = np.asarray(frames, dtype=np.float32)
    kept = _run(frames, 1.0, pairs, intervals, bank, params, noise_sigma, None, True, device,
                threads).pairs
    return StackSearch(kept.delta_sigma, kept.residual, kept.confidence)


def depth_stack(
    frames: np.ndarray,
    pairs: Sequence[tuple[int, int]],
    intervals: Sequence[tuple[float, float]],
    bank: BlurBank,
    params: GeometricParams,
    noise_sigma: float,
    depth_maps: Sequence[PairDepthMap],
    depth_range: tuple[float, float],
    bins: int = 32,
    min_confidence: float = 0.05,
    *,
    scale: float = 1.0,
    keep_pairs: bool = False,
    device: str | None = None,
    threads: int | None = None,
) -> DepthStack:
    """:func:`kernels.geometric.reference.depth_stack` with Taichi: search, window selection,
    Eq. 29 and fusion in Taichi kernels."""
    check_depth_stack(pairs, depth_maps, bins)
    fusion = (np.array([m.as_row() for m in depth_maps], np.float32).reshape(-1, 4),
              tuple(sorted(depth_range)), int(bins), float(min_confidence))
    return _run(np.asarray(frames), scale, pairs, intervals, bank, params, noise_sigma,
                fusion, keep_pairs, device, threads)


def _run(frames: np.ndarray, scale: float, pairs: Sequence[tuple[int, int]],
         intervals: Sequence[tuple[float, float]], bank: BlurBank, params: GeometricParams,
         noise_sigma: float, fusion: tuple | None, keep: bool, device: str | None,
         threads: int | None) -> DepthStack:
    n_pairs = len(pairs)
    _, height, width = frames.shape
    if n_pairs == 0 or height == 0 or width == 0:
        shape = (n_pairs, height, width)
        kept = PairFields(*(np.zeros(shape, np.float32) for _ in range(3)),
                          np.full(shape, np.nan, np.float32)) if keep else None
        return DepthStack(np.full((height, width), np.nan, np.float32),
                          np.zeros((height, width), np.float32), kept)
    plan = plan_stack(pairs, intervals, bank, params, noise_sigma)
    ti = start_taichi(device, threads)
    k = _kernels(ti)
    with taichi_lock():
        outs = _search(ti, k, frames, scale, plan, bank)
        sel = [ti.ndarray(ti.f32, (n_pairs, height, width)) for _ in range(4)]
        shift = params.window_radius if len(params.window_offsets) > 1 else 0
        maps = fusion[0] if fusion is not None else np.zeros((n_pairs, 4), np.float32)
        maps_n = ti.ndarray(ti.f32, maps.shape)
        maps_n.from_numpy(maps)
        k["select_pairs"](*outs, n_pairs, height, width, shift,
                          params.window_switch_noise * noise_sigma**2,
                          1.0 + params.window_switch_margin, maps_n, int(fusion is not None),
                          *sel)
        depth = np.full((height, width), np.nan, np.float32)
        confidence = np.zeros((height, width), np.float32)
        if fusion is not None:
            _, (lo, hi), bins, min_conf = fusion
            lo_hi = float(np.float32(lo))
            depth_n = ti.ndarray(ti.f32, (height, width))
            conf_n = ti.ndarray(ti.f32, (height, width))
            k["fuse"](sel[2], sel[3], n_pairs, height, width, lo_hi, lo - lo_hi,
                      bins / (hi - lo), bins, min_conf, depth_n, conf_n)
            depth, confidence = depth_n.to_numpy(), conf_n.to_numpy()
        kept = None
        if keep:
            arrays = [a.to_numpy() for a in sel]
            if fusion is None:
                arrays[3] = np.full_like(arrays[0], np.nan)
            kept = PairFields(*arrays)
    return DepthStack(depth, confidence, kept)


def _search(ti: Any, k: dict[str, Any], frames: np.ndarray, scale: float, plan: Any,
            bank: BlurBank) -> list[Any]:
    """The centred search of every pair: ``(Δσ, residual, confidence)`` ndarrays."""
    n_pairs = len(plan.pairs)
    _, height, width = frames.shape
    wr, pad = plan.window_radius, plan.pad
    planes = FramePlanes.of(plan)
    order, plane_of, n_planes = planes.order, planes.plane_of, planes.n_planes
    z_frame, z_level = planes.z_frame, planes.z_level

    out_blocks = -(-width // BLOCK)
    lev_blocks = -(-(out_blocks * BLOCK + 2 * wr) // BLOCK)
    lev_cols = lev_blocks * BLOCK
    vert_blocks = -(-(lev_cols + 2 * plan.r_max) // BLOCK)
    src_cols = vert_blocks * BLOCK
    nz = plan.max_sides
    # bank planes (f32), int64 window sums (vsp, vsr) and f32 moments (mp, mr) per row
    per_row = 4 * n_planes * (lev_cols + src_cols) + nz * lev_cols * (2 * 8 + 2 * 4)
    rows = max(1, min(height, STRIP_ROWS if taichi_info()["arch"] == "cpu" else height,
                      STRIP_BUDGET // per_row - 2 * wr))
    lev_rows = rows + 2 * wr
    src_rows = lev_rows + 2 * plan.r_max

    taps = np.concatenate([bank.kernels[i] for i in range(plan.bank_levels)]).astype(np.float32)
    offsets = np.cumsum([0] + [len(bank.kernels[i]) for i in range(plan.bank_levels)])[:-1]
    var = np.append(bank.variances[: plan.bank_levels], np.inf).astype(np.float32)
    inv_dt = np.append(1.0 / np.diff(bank.variances[: plan.bank_levels]), [0.0, 0.0])
    gaps = np.diff(np.sqrt(bank.variances[: plan.bank_levels]))
    cells = max(1024, math.ceil(2 * math.sqrt(bank.variances[plan.bank_levels - 1]) / gaps.min()))
    ktable, inv_cell = level_table(bank, plan.bank_levels, cells)

    def nd(a: np.ndarray) -> Any:
        arr = ti.ndarray(ti.i32 if a.dtype == np.int32 else ti.f32, a.shape)
        arr.from_numpy(np.ascontiguousarray(a))
        return arr

    taps_n, off_n = nd(taps), nd(offsets.astype(np.int32))
    rad_n = nd(np.array(bank.radii[: plan.bank_levels], np.int32))
    zf_n, zl_n = nd(np.array(z_frame, np.int32)), nd(np.array(z_level, np.int32))
    var_n, idt_n, kt_n = nd(var), nd(inv_dt.astype(np.float32)), nd(ktable)
    src_n = ti.ndarray(ti.f32, (len(order), src_rows, src_cols))
    vert_n = ti.ndarray(ti.f32, (n_planes, lev_rows, src_cols))
    lev_n = ti.ndarray(ti.f32, (n_planes, lev_rows, lev_cols))
    vsp_n = ti.ndarray(ti.i64, (nz, rows, lev_cols))
    vsr_n = ti.ndarray(ti.i64, (nz, rows, lev_cols))
    mp_n = ti.ndarray(ti.f32, (nz, rows, width))
    mr_n = ti.ndarray(ti.f32, (nz, rows, width))
    outs = [ti.ndarray(ti.f32, (n_pairs, height, width)) for _ in range(3)]
    qscale = quantum_scale(wr, frames, scale)
    # the raw frames go to the device once; each strip's padded rows are gathered there
    raw = frames if frames.dtype in RAW_TYPES else frames.astype(np.float32)
    raw_n = ti.ndarray(RAW_TYPES[raw.dtype](ti), raw.shape)
    raw_n.from_numpy(np.ascontiguousarray(raw))
    n_strips = -(-height // rows)
    pad_rows, pad_cols = padded_rows_cols(0, n_strips * rows + lev_rows, pad, height, width,
                                          src_cols - 2 * pad)
    rows_n, cols_n = nd(pad_rows.astype(np.int32)), nd(pad_cols.astype(np.int32))
    order_n = nd(np.array(order, np.int32))
    for y0 in range(0, height, rows):
        out_rows = min(height, y0 + rows) - y0
        k["pad_strip"](raw_n, order_n, rows_n, cols_n, y0, scale, src_n, len(order), src_rows,
                       src_cols)
        k["vertical_blur"](src_n, vert_n, zf_n, zl_n, taps_n, off_n, rad_n, n_planes,
                           lev_rows, vert_blocks, plan.r_max)
        k["horizontal_blur"](vert_n, lev_n, zl_n, taps_n, off_n, rad_n, n_planes,
                             lev_rows, lev_blocks, pad - wr)
        for index, p in enumerate(plan.pairs):
            k["vertical_sums"](lev_n, vsp_n, vsr_n, plane_of[p.i], plane_of[p.j], p.n_neg,
                               plane_of[p.j], plane_of[p.i], p.n_pos, out_rows, lev_blocks,
                               wr, qscale)
            k["horizontal_sums"](vsp_n, vsr_n, mp_n, mr_n, p.n_neg + p.n_pos, out_rows,
                                 width, wr, qscale)
            k["search"](mp_n, mr_n, var_n, idt_n, kt_n, len(ktable), inv_cell, p.n_neg,
                        p.n_pos, p.alpha, p.beta, plan.points, p.search_levels,
                        plan.noise_floor, plan.noise_var, min(p.inv_span2, 3e38),
                        float(plan.area), out_rows, width, *outs, index, y0)
    return outs


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    """Backend, device and versions (raises :class:`BackendUnavailable` when it cannot start)."""
    ti = start_taichi(device, threads)
    info = taichi_info()
    arch = info["arch"]
    return {
        "backend": "taichi",
        "device": arch if arch != "cpu" else _cpu_name(),
        "arch": arch,
        "threads": info.get("threads"),
        "versions": {"taichi": ".".join(str(v) for v in ti.__version__)},
    }


def devices() -> list[dict[str, Any]]:
    """The Taichi archs of this build and whether this machine can run them.

    Checked without starting Taichi (a process runs one arch): the build's support, and for
    GPUs whether the driver library loads.
    """
    import ctypes
    import os

    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
    try:
        import taichi as ti
    except ImportError as e:
        raise BackendUnavailable(f"taichi is not installed ({e}); pip install taichi") from e

    core = ti._lib.core
    out = [{"select": "cpu", "available": True, "name": _cpu_name()}]
    for arch, libs in (("cuda", ("libcuda.so.1", "libcuda.so")), ("vulkan", ("libvulkan.so.1",))):
        reason = None
        for lib in libs:
            try:
                ctypes.CDLL(lib)
                break
            except OSError:
                continue
        else:
            reason = f"no {arch} driver ({' or '.join(libs)} not found)"
        if reason is None and not getattr(core, f"with_{arch}")():
            reason = f"this taichi build cannot use {arch}"
        entry: dict[str, Any] = {"select": arch, "available": reason is None}
        if reason:
            entry["reason"] = reason
        out.append(entry)
    return out


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "cpu"
