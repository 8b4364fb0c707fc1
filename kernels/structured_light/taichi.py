"""The per-profile fit of :func:`kernels.structured_light.reference.fit_stripes` as a Taichi
kernel (CPU, CUDA or Vulkan), one parallel iteration per (row, stripe), in float32.

The same steps as the reference and ``structured_light.cl``: location of the peak and the
half-level edges, then Levenberg–Marquardt on (base, amplitude, shift, σ_left, σ_right) with the
pixel-averaged erf model, then the standard errors and confidences. ``Φ(−|t|)`` uses Abramowitz
& Stegun 7.1.26 (|error| < 7e-8), as the OpenCL kernel does.

``device``: ``None`` or ``"cpu"``, ``"cuda"``, ``"vulkan"``, or ``"gpu"`` (CUDA, then Vulkan).
(No ``from __future__ import annotations`` here: Taichi reads the kernels' annotations as types.)
"""

import functools
from typing import Any

import numpy as np

from kernels.runtime import start_taichi, taichi_info, taichi_lock
from kernels.structured_light.reference import (
    LAMBDA_MAX,
    LAMBDA_START,
    TAIL,
    FitParams,
    StripeFits,
    StripePattern,
    stripe_windows,
)

PLANES = 10  # sigma l/r, se l/r, confidence l/r, shift, amplitude, base, residual
NP = 5


@functools.cache
def _kernel(neighbours: int) -> Any:
    """The fit kernel for ``neighbours`` stripes on each side (a compile-time constant)."""
    import taichi as ti

    vec = ti.types.vector(NP, ti.f32)
    packed = ti.types.vector(15, ti.f32)
    inv_sqrt_2pi = 0.3989422804014327
    tail = float(TAIL)

    @ti.func
    def pk(p: ti.template(), q: ti.template()):  # (p, q), p <= q, in the packed triangle
        return ti.static(p * NP - p * (p - 1) // 2 + (q - p))

    @ti.func
    def lower_tail(a, g):
        z = a * 0.7071067811865476
        tau = 1.0 / (1.0 + 0.3275911 * z)
        poly = tau * (0.254829592 + tau * (-0.284496736 + tau * (1.421413741 + tau * (
            -1.453152027 + tau * 1.061405429))))
        return 0.5 * poly * g

    @ti.func
    def boundary_sums(u, shift, sl, sr, period, half_width, k_lo, k_hi):
        # stripes outside k_lo..k_hi are steps over the whole profile: they drop out
        hl, hr, cdf_sum, pl, pr = 0.0, 0.0, 0.0, 0.0, 0.0
        for e in range(2 * (k_hi - k_lo + 1)):
            k = k_lo + e // 2
            sign = 1.0 if e % 2 == 0 else -1.0
            nominal = k * period - sign * half_width
            s = sr if nominal > 0.0 else sl
            t = (u - (nominal + shift)) / s
            a = ti.abs(t)
            h, pdf = 0.0, 0.0
            cdf = 0.5
            if t > 0.0:
                cdf = 1.0
            elif t < 0.0:
                cdf = 0.0
            if a < tail:
                g = ti.exp(-0.5 * t * t)
                q = lower_tail(a, g)
                pdf = inv_sqrt_2pi * g
                h = pdf - a * q
                cdf = 1.0 - q if t > 0.0 else q
            if nominal > 0.0:
                hr += sign * h
                pr += sign * pdf
            else:
                hl += sign * h
                pl += sign * pdf
            cdf_sum += sign * cdf
        return hl, hr, cdf_sum, pl, pr

    @ti.func
    def overlap(u_hi, shift, period, half_width, k_lo, k_hi):
        acc = 0.0
        for e in range(2 * (k_hi - k_lo + 1)):
            k = k_lo + e // 2
            sign = 1.0 if e % 2 == 0 else -1.0
            edge = k * period - sign * half_width + shift
            acc += sign * ti.math.clamp(u_hi - edge, 0.0, 1.0)
        return acc

    @ti.func
    def normal_equations(image: ti.template(), y, start, count, frac, th, free, period,
                         half_width):
        ata = packed(0.0)
        atr = vec(0.0)
        cost = 0.0
        reach = tail * ti.max(th[3], th[4])
        k_lo = ti.max(ti.cast(ti.ceil((-frac - 0.5 - reach - th[2] - half_width) / period),
                              ti.i32), -neighbours)
        k_hi = ti.min(ti.cast(ti.floor((count - frac - 0.5 + reach - th[2] + half_width)
                                       / period), ti.i32), neighbours)
        hl0, hr0, cdf0, pl0, pr0 = boundary_sums(-frac - 0.5, th[2], th[3], th[4], period,
                                                 half_width, k_lo, k_hi)
        for i in range(count):
            u_hi = ti.cast(i, ti.f32) - frac + 0.5
            hl1, hr1, cdf1, pl1, pr1 = boundary_sums(u_hi, th[2], th[3], th[4], period,
                                                     half_width, k_lo, k_hi)
            v = image[y, start + i]
            if not ti.math.isnan(v):
                s = overlap(u_hi, th[2], period, half_width, k_lo, k_hi) + th[3] * (hl1 - hl0) \
                    + th[4] * (hr1 - hr0)
                r = th[0] + th[1] * s - v
                j = vec(1.0, s, -th[1] * (cdf1 - cdf0), th[1] * (pl1 - pl0),
                        th[1] * (pr1 - pr0)) * free
                for p in ti.static(range(NP)):
                    atr[p] += j[p] * r
                    for q in ti.static(range(p, NP)):
                        ata[pk(p, q)] += j[p] * j[q]
                cost += r * r
            hl0, hr0, cdf0, pl0, pr0 = hl1, hr1, cdf1, pl1, pr1
        return cost, ata, atr

    @ti.func
    def cholesky_solve(m, b):
        low = ti.Matrix.zero(ti.f32, NP, NP)
        ok = 1
        for c in ti.static(range(NP)):
            d = m[pk(c, c)]
            for k in ti.static(range(c)):
                d -= low[c, k] * low[c, k]
            if not d > 0.0:
                ok = 0
                d = 1.0
            low[c, c] = ti.sqrt(d)
            for r in ti.static(range(c + 1, NP)):
                s = m[pk(c, r)]
                for k in ti.static(range(c)):
                    s -= low[r, k] * low[c, k]
                low[r, c] = s / low[c, c]
        y = vec(0.0)
        for r in ti.static(range(NP)):
            s = b[r]
            for k in ti.static(range(r)):
                s -= low[r, k] * y[k]
            y[r] = s / low[r, r]
        x = vec(0.0)
        for r in ti.static(range(NP - 1, -1, -1)):
            s = y[r]
            for k in ti.static(range(r + 1, NP)):
                s -= low[k, r] * x[k]
            x[r] = s / low[r, r]
        return x, ok

    @ti.kernel
    def fit(image: ti.types.ndarray(dtype=ti.f32, ndim=2),
            starts: ti.types.ndarray(dtype=ti.i32, ndim=1),
            counts: ti.types.ndarray(dtype=ti.i32, ndim=1),
            fracs: ti.types.ndarray(dtype=ti.f32, ndim=1),
            period: ti.f32, half_width: ti.f32, sigma_lo: ti.f32, sigma_hi: ti.f32,
            min_contrast: ti.f32, max_iter: ti.i32, tolerance: ti.f32, sigma_scale: ti.f32,
            fixed_levels: ti.i32, level_b: ti.f32, level_c: ti.f32,
            out: ti.types.ndarray(dtype=ti.f32, ndim=3),
            iterations: ti.types.ndarray(dtype=ti.i32, ndim=2)):
        rows, n = iterations.shape[0], iterations.shape[1]
        for y, jj in ti.ndrange(rows, n):
            start, count, frac = starts[jj], counts[jj], fracs[jj]
            quarter = 0.25 * period
            # location (§4.3)
            imax, valid = -1, 0
            vmax, vmin = -ti.math.inf, ti.math.inf
            for i in range(count):
                v = image[y, start + i]
                if not ti.math.isnan(v):
                    valid += 1
                    if v > vmax:
                        vmax, imax = v, i
                    vmin = ti.min(vmin, v)
            level = 0.5 * (vmax + vmin)
            edge = ti.Vector([ti.math.nan, ti.math.nan], ti.f32)
            slope = ti.Vector([ti.math.nan, ti.math.nan], ti.f32)
            if imax >= 0:
                for side in ti.static(range(2)):
                    step = -1 if side == 0 else 1
                    prev = imax
                    i = imax + step
                    while i >= 0 and i < count:
                        v = image[y, start + i]
                        if not ti.math.isnan(v):
                            if v < level:
                                vp = image[y, start + prev]
                                op = ti.cast(prev, ti.f32) - frac
                                oi = ti.cast(i, ti.f32) - frac
                                edge[side] = oi + (level - v) / (vp - v) * (op - oi)
                                slope[side] = (vp - v) / ti.abs(op - oi)
                                break
                            prev = i
                        i += step
            centre = 0.0
            if not ti.math.isnan(edge[0]) and not ti.math.isnan(edge[1]):
                centre = 0.5 * (edge[0] + edge[1])
            elif not ti.math.isnan(edge[0]):
                centre = edge[0] + half_width
            elif not ti.math.isnan(edge[1]):
                centre = edge[1] - half_width
            else:
                delta = 0.0
                if imax > 0 and imax < count - 1:
                    a = image[y, start + imax - 1]
                    c = image[y, start + imax + 1]
                    den = a - 2.0 * vmax + c
                    if not ti.math.isnan(a) and not ti.math.isnan(c) and den < 0.0:
                        delta = ti.math.clamp(0.5 * (a - c) / den, -0.5, 0.5)
                centre = ti.cast(imax, ti.f32) - frac + delta
            amplitude = vmax - vmin
            contrast = amplitude / (ti.abs(vmax) + ti.abs(vmin))
            spread = ti.Vector([ti.math.nan, ti.math.nan], ti.f32)
            for side in ti.static(range(2)):
                if slope[side] > 0.0:
                    spread[side] = amplitude / (2.5066282746310002 * slope[side])
            default = period / 8.0
            sl0 = spread[0] if not ti.math.isnan(spread[0]) else (
                spread[1] if not ti.math.isnan(spread[1]) else default)
            sr0 = spread[1] if not ti.math.isnan(spread[1]) else (
                spread[0] if not ti.math.isnan(spread[0]) else default)
            th = vec(vmin, amplitude, ti.math.clamp(centre, -quarter, quarter),
                     ti.math.clamp(sl0, sigma_lo, sigma_hi),
                     ti.math.clamp(sr0, sigma_lo, sigma_hi))
            fitted = valid >= 6 and amplitude > 0.0 and contrast >= min_contrast
            for p in ti.static(range(NP)):
                if ti.math.isnan(th[p]) or ti.math.isinf(th[p]):
                    fitted = False
            if not fitted:
                for f in ti.static(range(PLANES)):
                    out[f, y, jj] = 0.0 if f == 4 or f == 5 else ti.math.nan
                iterations[y, jj] = 0
            else:
                free = vec(1.0)
                if fixed_levels != 0:
                    th[0], th[1] = level_b, level_c
                    free[0], free[1] = 0.0, 0.0
                lower = vec(-ti.math.inf, 1e-6, -quarter, sigma_lo, sigma_lo)
                upper = vec(ti.math.inf, ti.math.inf, quarter, sigma_hi, sigma_hi)
                # Levenberg–Marquardt (§4.4)
                cost, ata, atr = normal_equations(image, y, start, count, frac, th, free,
                                                  period, half_width)
                lam = LAMBDA_START
                it = 0
                while it < max_iter:
                    it += 1
                    damped = ata
                    for p in ti.static(range(NP)):
                        if free[p] == 0.0:
                            damped[pk(p, p)] += 1.0
                        damped[pk(p, p)] += lam * ti.max(damped[pk(p, p)], 1e-12)
                    step, solved = cholesky_solve(damped, -atr)
                    trial = vec(0.0)
                    moved = 0.0
                    for p in ti.static(range(NP)):
                        trial[p] = ti.math.clamp(th[p] + (step[p] if solved else 0.0),
                                                 lower[p], upper[p])
                        if p >= 2:
                            moved = ti.max(moved, ti.abs(trial[p] - th[p]))
                    cost_t, ata_t, atr_t = normal_equations(image, y, start, count, frac,
                                                            trial, free, period, half_width)
                    if solved and cost_t < cost:
                        th, ata, atr, cost = trial, ata_t, atr_t, cost_t
                        lam = ti.max(lam * 0.1, 1e-9)
                        if moved < tolerance:
                            break
                    else:
                        lam *= 10.0
                        if lam > LAMBDA_MAX:
                            break
                m = ata
                for p in ti.static(range(NP)):
                    if free[p] == 0.0:
                        m[pk(p, p)] += 1.0
                dof = ti.max(valid - (3 if fixed_levels != 0 else 5), 1)
                usable = th[1] > 2e-6
                for p in ti.static(range(NP)):
                    if ti.math.isnan(th[p]) or ti.math.isinf(th[p]):
                        usable = False
                for side in ti.static(range(2)):
                    unit = vec(0.0)
                    unit[3 + side] = 1.0
                    col, ok = cholesky_solve(m, unit)
                    var = col[3 + side]
                    se = ti.math.inf
                    if ok and var > 0.0:
                        se = ti.sqrt(cost / dof * var)
                    conf = 0.0
                    if usable and th[3 + side] < sigma_hi * (1.0 - 1e-3) and not ti.math.isinf(
                            se):
                        ratio = se / sigma_scale
                        conf = 1.0 / (1.0 + ratio * ratio)
                    out[side, y, jj] = th[3 + side]
                    out[2 + side, y, jj] = se
                    out[4 + side, y, jj] = conf
                out[6, y, jj] = th[2]
                out[7, y, jj] = th[1]
                out[8, y, jj] = th[0]
                out[9, y, jj] = ti.sqrt(cost / ti.cast(valid, ti.f32))
                iterations[y, jj] = it

    return fit


def fit_stripes(
    image: np.ndarray,
    centre0: float,
    pattern: StripePattern,
    params: FitParams,
    x0: int = 0,
    levels: tuple[float, float] | None = None,
    *,
    device: str | None = None,
    threads: int | None = None,
) -> StripeFits:
    """:func:`kernels.structured_light.reference.fit_stripes` on Taichi."""
    ti = start_taichi(device, threads)
    img = np.ascontiguousarray(image, dtype=np.float32)
    rows, width = img.shape
    windows = stripe_windows(width, centre0, pattern, params, x0)
    n = windows.n
    out = np.zeros((PLANES, rows, n), np.float32)
    its = np.zeros((rows, n), np.int32)
    if rows and n:
        lo, hi = params.sigma_bounds(pattern)
        fixed = levels is not None
        b, c = levels if fixed else (0.0, 1.0)
        with taichi_lock():
            kernel = _kernel(params.neighbours(pattern))
            kernel(img, windows.start.astype(np.int32), windows.count.astype(np.int32),
                   windows.frac.astype(np.float32), float(pattern.period_px),
                   float(0.5 * pattern.width_px), float(lo), float(hi),
                   float(params.min_contrast), int(params.max_iterations),
                   float(params.tolerance), float(params.sigma_scale), int(fixed), float(b),
                   float(c), out, its)
            ti.sync()
    return StripeFits(sigma=np.stack([out[0], out[1]], axis=-1),
                      sigma_se=np.stack([out[2], out[3]], axis=-1),
                      confidence=np.stack([out[4], out[5]], axis=-1),
                      shift=out[6], amplitude=out[7], base=out[8], residual=out[9],
                      iterations=its, windows=windows)


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    ti = start_taichi(device, threads)
    return {"backend": "taichi", "device": taichi_info().get("arch"),
            "threads": threads, "versions": {"taichi": ".".join(map(str, ti.__version__))}}
