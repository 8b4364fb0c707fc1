"""The per-pixel stages of :mod:`kernels.defocus_map.reference` as Taichi kernels.

The same passes as the OpenCL backend (``defocus_map.cl``): separable derivative-of-Gaussian
row and column passes per scale, one per-pixel kernel for the peaks, ratios, thin-line test
and σ, and the guided filter as weighted planes, separable box sums and the window models.
float32 throughout; the non-local stages are the reference's.

``device``: ``None`` or ``"cpu"``, ``"cuda"``, ``"vulkan"``, or ``"gpu"`` (CUDA, then Vulkan).
(No ``from __future__ import annotations`` here: Taichi reads the kernels' annotations as types.)
"""

import functools
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kernels.defocus_map import reference as ref
from kernels.runtime import start_taichi, taichi_info, taichi_lock


@functools.cache
def _kernels() -> dict[str, Any]:
    """The kernels, defined once Taichi has started (their types need the module)."""
    import taichi as ti

    f2 = ti.types.ndarray(dtype=ti.f32, ndim=2)
    f3 = ti.types.ndarray(dtype=ti.f32, ndim=3)
    f1 = ti.types.ndarray(dtype=ti.f32, ndim=1)

    @ti.func
    def reflect(i, n):
        period = 2 * n
        i = i % period  # Taichi's % follows Python: the result has the sign of the divisor
        if i >= n:
            i = period - 1 - i
        return i

    @ti.func
    def log_parabola_peak(before, centre, after):
        tiny = 1e-12
        lo = ti.log(ti.max(before, tiny))
        l0 = ti.log(ti.max(centre, tiny))
        hi = ti.log(ti.max(after, tiny))
        a = 0.5 * (hi + lo - 2.0 * l0)
        b = 0.5 * (hi - lo)
        out = ti.max(ti.max(before, centre), after)
        if a < 0.0 and ti.abs(b) <= -2.0 * a:
            out = ti.exp(l0 - b * b / (4.0 * a))
        return out

    @ti.func
    def blur_from_u(u, s0, sd, max_blur):
        out = max_blur
        if u > 0.0:
            s2 = s0 * s0 / u - sd * sd
            out = ti.sqrt(ti.min(ti.max(s2, 0.0), max_blur * max_blur))
        return out

    @ti.func
    def bilinear(a: ti.template(), y, x, h, w):
        y0 = ti.floor(y)
        x0 = ti.floor(x)
        fy = y - y0
        fx = x - x0
        iy0 = reflect(ti.cast(y0, ti.i32), h)
        iy1 = reflect(ti.cast(y0, ti.i32) + 1, h)
        ix0 = reflect(ti.cast(x0, ti.i32), w)
        ix1 = reflect(ti.cast(x0, ti.i32) + 1, w)
        top = (1.0 - fx) * a[iy0, ix0] + fx * a[iy0, ix1]
        bottom = (1.0 - fx) * a[iy1, ix0] + fx * a[iy1, ix1]
        return (1.0 - fy) * top + fy * bottom

    @ti.kernel
    def gradient_rows(img: f2, g: f1, d: f1, out_g: f2, out_d: f2):
        h, w = img.shape[0], img.shape[1]
        r = (g.shape[0] - 1) // 2
        for y, x in ti.ndrange(h, w):
            sg = 0.0
            sd = 0.0
            for k in range(2 * r + 1):
                v = img[y, reflect(x - (k - r), w)]
                sg += g[k] * v
                sd += d[k] * v
            out_g[y, x] = sg
            out_d[y, x] = sd

    @ti.kernel
    def gradient_cols(rg: f2, rd: f2, g: f1, d: f1, nu: ti.f32, gx: f2, gy: f2, mag: f3,
                      level: ti.i32):
        h, w = rg.shape[0], rg.shape[1]
        r = (g.shape[0] - 1) // 2
        for y, x in ti.ndrange(h, w):
            sx = 0.0
            sy = 0.0
            for k in range(2 * r + 1):
                yy = reflect(y - (k - r), h)
                sx += g[k] * rd[yy, x]
                sy += d[k] * rg[yy, x]
            gx[y, x] = sx
            gy[y, x] = sy
            mag[level, y, x] = ti.sqrt(ti.max(sx * sx + sy * sy - nu, 0.0))

    @ti.kernel
    def edge_blur(gx: f2, gy: f2, mag: f3, s0: f1, noise: f1, sd: ti.f32, max_blur: ti.f32,
                  auto_model: ti.i32, line_threshold: ti.f32, line_min_blur: ti.f32,
                  reach: ti.f32, sigma: f3,
                  error: f3, line_out: ti.types.ndarray(dtype=ti.u8, ndim=2)):
        h, w = gx.shape[0], gx.shape[1]
        nk = sigma.shape[0]
        tiny_peak = 1e-6
        for y, x in ti.ndrange(h, w):
            ax = gx[y, x]
            ay = gy[y, x]
            by, bx, fy, fx = y, reflect(x - 1, w), y, reflect(x + 1, w)
            if ti.abs(ax) < ti.abs(ay):
                by, bx, fy, fx = reflect(y - 1, h), x, reflect(y + 1, h), x
            p0 = log_parabola_peak(mag[0, by, bx], mag[0, y, x], mag[0, fy, fx])
            is_line = 0
            if auto_model != 0:
                pk = log_parabola_peak(mag[1, by, bx], mag[1, y, x], mag[1, fy, fx])
                ratio = 0.0
                if p0 > tiny_peak and pk > tiny_peak:
                    ratio = p0 / pk
                bl = blur_from_u(ratio - 1.0, s0[0], sd, max_blur)
                dist = ti.min(2.0 * ti.sqrt(bl * bl + sd * sd), reach)
                m = ti.sqrt(ax * ax + ay * ay)
                polarity = 0.0
                if m > 0.0:
                    nx = ax / m
                    ny = ay / m
                    lowest = 3.0e38
                    for side in ti.static((-1.0, 1.0)):
                        py = ti.cast(y, ti.f32) + side * dist * ny
                        px = ti.cast(x, ti.f32) + side * dist * nx
                        dn = bilinear(gx, py, px, h, w) * nx + bilinear(gy, py, px, h, w) * ny
                        lowest = ti.min(lowest, dn)
                    polarity = lowest / m
                step = blur_from_u(ratio * ratio - 1.0, s0[0], sd, max_blur)
                if polarity < -line_threshold and step >= line_min_blur:
                    is_line = 1
            line_out[y, x] = ti.cast(is_line, ti.u8)
            for k in range(nk):
                pk = log_parabola_peak(mag[k + 1, by, bx], mag[k + 1, y, x],
                                       mag[k + 1, fy, fx])
                valid = p0 > tiny_peak and pk > tiny_peak
                s = max_blur
                err = 3.0e38
                if valid:
                    ratio = p0 / pk
                    u = ratio * ratio - 1.0
                    gain_line = 1.0
                    if is_line != 0:
                        u = ratio - 1.0
                        gain_line = 0.5
                    s = blur_from_u(u, s0[k], sd, max_blur)
                    st2 = s * s + sd * sd
                    r0 = noise[0] / ti.max(p0, 1e-12)
                    rk = noise[k + 1] / ti.max(pk, 1e-12)
                    gain = gain_line * (1.0 + st2 / (s0[k] * s0[k]))
                    err = ti.min(ti.sqrt(st2) * gain * ti.sqrt(r0 * r0 + rk * rk), 3.0e38)
                sigma[k, y, x] = s
                error[k, y, x] = err

    @ti.kernel
    def box_rows(src: f3, r: ti.i32, dst: f3):
        nc, h, w = src.shape[0], src.shape[1], src.shape[2]
        for c, y, x in ti.ndrange(nc, h, w):
            s = 0.0
            for k in range(-r, r + 1):
                s += src[c, y, reflect(x + k, w)]
            dst[c, y, x] = s

    @ti.kernel
    def box_cols(src: f3, r: ti.i32, dst: f3):
        nc, h, w = src.shape[0], src.shape[1], src.shape[2]
        for c, y, x in ti.ndrange(nc, h, w):
            s = 0.0
            for k in range(-r, r + 1):
                s += src[c, reflect(y + k, h), x]
            dst[c, y, x] = s

    @ti.kernel
    def guided_inputs(guide: f2, values: f2, weights: f2, out: f3):
        h, w = guide.shape[0], guide.shape[1]
        for y, x in ti.ndrange(h, w):
            wt = ti.max(weights[y, x], 0.0)
            i = guide[y, x]
            p = 0.0
            if wt > 0.0:
                p = values[y, x]
            out[0, y, x] = wt
            out[1, y, x] = wt * i
            out[2, y, x] = wt * p
            out[3, y, x] = wt * i * i
            out[4, y, x] = wt * i * p

    @ti.kernel
    def guided_models(sums: f3, epsilon: ti.f32, out: f3):
        h, w = sums.shape[1], sums.shape[2]
        for y, x in ti.ndrange(h, w):
            n = sums[0, y, x]
            a = 0.0
            b = 0.0
            nn = 0.0
            if n > 1e-12:
                inv = 1.0 / n
                mu = sums[1, y, x] * inv
                mp = sums[2, y, x] * inv
                var = ti.max(sums[3, y, x] * inv - mu * mu, 0.0)
                a = (sums[4, y, x] * inv - mu * mp) / (var + epsilon)
                b = mp - a * mu
                nn = n
            out[0, y, x] = nn
            out[1, y, x] = nn * a
            out[2, y, x] = nn * b

    @ti.kernel
    def guided_output(sums: f3, guide: f2, q: f2):
        h, w = guide.shape[0], guide.shape[1]
        for y, x in ti.ndrange(h, w):
            total = sums[0, y, x]
            out = ti.math.nan
            if total > 1e-12:
                out = (sums[1, y, x] * guide[y, x] + sums[2, y, x]) / total
            q[y, x] = out

    return dict(gradient_rows=gradient_rows, gradient_cols=gradient_cols, edge_blur=edge_blur,
                box_rows=box_rows, box_cols=box_cols, guided_inputs=guided_inputs,
                guided_models=guided_models, guided_output=guided_output)


class TaichiStages:
    """:class:`kernels.defocus_map.reference.PixelStages` on Taichi."""

    def __init__(self, device: str | None = None, threads: int | None = None) -> None:
        self.ti = start_taichi(device, threads)

    def _array(self, a: NDArray | tuple[int, ...], dtype: Any = None) -> Any:
        ti = self.ti
        if isinstance(a, tuple):
            return ti.ndarray(dtype=dtype or ti.f32, shape=a)
        a = np.ascontiguousarray(a)
        out = ti.ndarray(dtype=ti.u8 if a.dtype == np.uint8 else ti.f32, shape=a.shape)
        out.from_numpy(a if a.dtype == np.uint8 else a.astype(np.float32))
        return out

    def edge_fields(self, image: NDArray, params: ref.DefocusMapParams,
                    noise_sigma: float) -> ref.EdgeFields:
        img = np.ascontiguousarray(image, np.float32)
        h, w = img.shape
        scales = ref.gradient_scales(params, noise_sigma)
        nk = len(scales) - 1
        with taichi_lock():
            k = _kernels()
            src = self._array(img)
            rg, rd = self._array((h, w)), self._array((h, w))
            gx0, gy0, gx, gy = (self._array((h, w)) for _ in range(4))
            mag = self._array((nk + 1, h, w))
            for level, s in enumerate(scales):
                g, d = self._array(s.g), self._array(s.d)
                k["gradient_rows"](src, g, d, rg, rd)
                k["gradient_cols"](rg, rd, g, d, float(s.nu), gx0 if level == 0 else gx,
                                   gy0 if level == 0 else gy, mag, level)
            sigma, error = self._array((nk, h, w)), self._array((nk, h, w))
            line = self._array((h, w), self.ti.u8)
            k["edge_blur"](gx0, gy0, mag, self._array(np.array(params.reblur_sigmas)),
                           self._array(np.array([s.peak_noise for s in scales])),
                           float(params.gradient_sigma), float(params.max_blur),
                           int(params.edge_model == "auto"), float(params.line_threshold),
                           float(params.line_min_blur), float(ref.line_reach(params)), sigma,
                           error, line)
            out_gx, out_gy = gx0.to_numpy(), gy0.to_numpy()
            out_s, out_e, out_l = sigma.to_numpy(), error.to_numpy(), line.to_numpy()
        return ref.EdgeFields(out_gx, out_gy, np.hypot(out_gx, out_gy), out_s, out_e,
                              out_l.astype(bool))

    def guided_filter(self, guide: NDArray, values: NDArray, weights: NDArray, radius: int,
                      epsilon: float) -> ref.FloatArray:
        i = np.ascontiguousarray(guide, np.float32)
        h, w = i.shape
        p = np.nan_to_num(np.asarray(values, np.float32), nan=0.0)
        with taichi_lock():
            k = _kernels()
            gbuf = self._array(i)
            five, rows, sums = (self._array((5, h, w)) for _ in range(3))
            k["guided_inputs"](gbuf, self._array(p), self._array(np.asarray(weights)), five)
            k["box_rows"](five, int(radius), rows)
            k["box_cols"](rows, int(radius), sums)
            models, rows3, sums3 = (self._array((3, h, w)) for _ in range(3))
            k["guided_models"](sums, float(epsilon), models)
            k["box_rows"](models, int(radius), rows3)
            k["box_cols"](rows3, int(radius), sums3)
            q = self._array((h, w))
            k["guided_output"](sums3, gbuf, q)
            return q.to_numpy()


@functools.cache
def _stages(device: str | None, threads: int | None) -> TaichiStages:
    return TaichiStages(device, threads)


def defocus_map(image: NDArray, params: ref.DefocusMapParams | None = None,
                noise_sigma: float | None = None, gradient_scale: float | None = None, *,
                device: str | None = None, threads: int | None = None) -> ref.DefocusMap:
    """:func:`kernels.defocus_map.reference.defocus_map` with the per-pixel stages on Taichi."""
    return ref.defocus_map(image, params, noise_sigma, gradient_scale,
                           stages=_stages(device, threads))


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    ti = start_taichi(device, threads)
    return {"backend": "taichi", "device": taichi_info().get("arch"),
            "threads": threads, "versions": {"taichi": ".".join(map(str, ti.__version__))}}
