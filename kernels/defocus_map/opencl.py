"""The per-pixel stages of :mod:`kernels.defocus_map.reference` in OpenCL (``defocus_map.cl``).

Stage 1 runs as one row pass and one column pass of the separable derivative-of-Gaussian per
scale, then one launch per pixel for the peaks, ratios, the thin-line test and σ; the guided
filter is five weighted planes, a separable box sum, the window models, a second box sum and
the output. Everything is float32 on the device (the reference is float64; the parity tests
say how far apart they may be). The non-local stages (Canny's hysteresis, segmentation,
propagation) are the reference's.

Device: ``None``/``"cpu"`` (PoCL), ``"gpu"``, ``"P:D"`` or part of a device name
(:func:`kernels.runtime.opencl_context`). ``threads`` caps PoCL's CPU threads.
"""

from __future__ import annotations

import functools
import threading
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kernels.defocus_map import reference as ref
from kernels.runtime import BackendUnavailable, opencl_context, opencl_program

SOURCE = Path(__file__).with_name("defocus_map.cl")
# Kernel objects hold their arguments: launches from several threads take turns.
_launch_lock = threading.Lock()
LOCAL = (32, 4)  # work-group shape hint for the 2-D launches (rounded up global sizes)


@functools.cache
def _source() -> str:
    return SOURCE.read_text()


def _global(w: int, h: int, depth: int | None = None) -> tuple[int, ...]:
    gx = -(-w // LOCAL[0]) * LOCAL[0]
    gy = -(-h // LOCAL[1]) * LOCAL[1]
    return (gx, gy) if depth is None else (gx, gy, depth)


class OpenCLStages:
    """:class:`kernels.defocus_map.reference.PixelStages` on one OpenCL device."""

    def __init__(self, device: str | None = None, threads: int | None = None) -> None:
        import pyopencl as cl

        self.cl = cl
        self.ctx, self.queue = opencl_context(device, threads)
        try:
            self.program = opencl_program(self.ctx, _source())
        except cl.Error as e:
            raise BackendUnavailable(
                f"kernels/defocus_map/defocus_map.cl does not build on this device ({e})") from e
        self.kernels = {name: cl.Kernel(self.program, name)
                        for name in ("gradient_rows", "gradient_cols", "edge_blur", "box_rows",
                                     "box_cols", "guided_inputs", "guided_models",
                                     "guided_output")}

    def _buffer(self, a: NDArray | int) -> Any:
        mf = self.cl.mem_flags
        if isinstance(a, int):
            return self.cl.Buffer(self.ctx, mf.READ_WRITE, max(4, a))
        a = np.ascontiguousarray(a)
        return self.cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a)

    def _run(self, name: str, size: tuple[int, ...], *args: Any) -> None:
        kernel = self.kernels[name]
        kernel.set_args(*args)
        local = LOCAL if len(size) == 2 else LOCAL + (1,)
        self.cl.enqueue_nd_range_kernel(self.queue, kernel, size, local)

    def edge_fields(self, image: NDArray, params: ref.DefocusMapParams,
                    noise_sigma: float) -> ref.EdgeFields:
        img = np.ascontiguousarray(image, np.float32)
        h, w = img.shape
        scales = ref.gradient_scales(params, noise_sigma)
        nk = len(scales) - 1
        plane = 4 * h * w
        with _launch_lock:
            src = self._buffer(img)
            rg, rd = self._buffer(plane), self._buffer(plane)
            gx0, gy0 = self._buffer(plane), self._buffer(plane)
            gx, gy = self._buffer(plane), self._buffer(plane)
            mag = self._buffer(plane * (nk + 1))
            size = _global(w, h)
            for k, s in enumerate(scales):
                r = (len(s.g) - 1) // 2
                g = self._buffer(s.g.astype(np.float32))
                d = self._buffer(s.d.astype(np.float32))
                self._run("gradient_rows", size, src, g, d, np.int32(r), np.int32(h),
                          np.int32(w), rg, rd)
                self._run("gradient_cols", size, rg, rd, g, d, np.int32(r), np.int32(h),
                          np.int32(w), np.float32(s.nu), gx0 if k == 0 else gx,
                          gy0 if k == 0 else gy, mag, np.int32(k))
            s0 = self._buffer(np.array(params.reblur_sigmas, np.float32))
            noise = self._buffer(np.array([s.peak_noise for s in scales], np.float32))
            sigma, error = self._buffer(plane * nk), self._buffer(plane * nk)
            line = self._buffer(h * w)
            self._run("edge_blur", size, gx0, gy0, mag, s0, noise, np.int32(nk), np.int32(h),
                      np.int32(w), np.float32(params.gradient_sigma),
                      np.float32(params.max_blur), np.int32(params.edge_model == "auto"),
                      np.float32(params.line_threshold), np.float32(params.line_min_blur),
                      np.float32(ref.line_reach(params)), sigma, error, line)
            out_gx = np.empty((h, w), np.float32)
            out_gy = np.empty((h, w), np.float32)
            out_m = np.empty((h, w), np.float32)
            out_s = np.empty((nk, h, w), np.float32)
            out_e = np.empty((nk, h, w), np.float32)
            out_l = np.empty((h, w), np.uint8)
            for host, buf in ((out_gx, gx0), (out_gy, gy0), (out_s, sigma), (out_e, error),
                              (out_l, line)):
                self.cl.enqueue_copy(self.queue, host, buf)
        np.hypot(out_gx, out_gy, out=out_m)
        return ref.EdgeFields(out_gx, out_gy, out_m, out_s, out_e, out_l.astype(bool))

    def guided_filter(self, guide: NDArray, values: NDArray, weights: NDArray, radius: int,
                      epsilon: float) -> ref.FloatArray:
        i = np.ascontiguousarray(guide, np.float32)
        h, w = i.shape
        p = np.ascontiguousarray(np.nan_to_num(np.asarray(values, np.float32), nan=0.0))
        wt = np.ascontiguousarray(weights, np.float32)
        plane = 4 * h * w
        size = _global(w, h)
        with _launch_lock:
            gbuf, pbuf, wbuf = self._buffer(i), self._buffer(p), self._buffer(wt)
            five, rows, sums = (self._buffer(5 * plane) for _ in range(3))
            self._run("guided_inputs", size, gbuf, pbuf, wbuf, np.int32(h), np.int32(w), five)
            self._box(five, rows, sums, 5, radius, h, w)
            models = self._buffer(3 * plane)
            self._run("guided_models", size, sums, np.int32(h), np.int32(w),
                      np.float32(epsilon), models)
            self._box(models, rows, sums, 3, radius, h, w)
            q = self._buffer(plane)
            self._run("guided_output", size, sums, gbuf, np.int32(h), np.int32(w), q)
            out = np.empty((h, w), np.float32)
            self.cl.enqueue_copy(self.queue, out, q)
        return out

    def _box(self, src: Any, tmp: Any, dst: Any, nc: int, radius: int, h: int, w: int) -> None:
        size = _global(w, h, nc)
        args = (np.int32(nc), np.int32(radius), np.int32(h), np.int32(w))
        self._run("box_rows", size, src, *args, tmp)
        self._run("box_cols", size, tmp, *args, dst)


@functools.cache
def _stages(device: str | None, threads: int | None) -> OpenCLStages:
    return OpenCLStages(device, threads)


def defocus_map(image: NDArray, params: ref.DefocusMapParams | None = None,
                noise_sigma: float | None = None, gradient_scale: float | None = None, *,
                device: str | None = None, threads: int | None = None) -> ref.DefocusMap:
    """:func:`kernels.defocus_map.reference.defocus_map` with the per-pixel stages on OpenCL."""
    return ref.defocus_map(image, params, noise_sigma, gradient_scale,
                           stages=_stages(device, threads))


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    import pyopencl as cl

    ctx, _ = opencl_context(device, threads)
    dev = ctx.devices[0]
    return {"backend": "opencl", "device": dev.name.strip(), "threads": threads,
            "platform": dev.platform.name, "versions": {"pyopencl": cl.VERSION_TEXT}}
