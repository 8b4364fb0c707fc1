"""The per-profile fit of :func:`kernels.structured_light.reference.fit_stripes` in OpenCL
(PyOpenCL; PoCL on the CPU by default), one work-item per (row, stripe), in float32.

Same arguments and answer as the reference, within the tolerances its parity tests derive; the
source is ``structured_light.cl`` beside this file, the stripe windows come from
:func:`kernels.structured_light.reference.stripe_windows` (float64 on the host, so every backend
reads the same pixels).

Device: ``None``/``"cpu"`` (PoCL), ``"gpu"``, ``"P:D"`` or part of a device name
(:func:`kernels.runtime.opencl_context`). ``threads`` caps PoCL's CPU threads.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np

from kernels.runtime import BackendUnavailable, opencl_context, opencl_program
from kernels.structured_light.reference import (
    TAIL,
    FitParams,
    StripeFits,
    StripePattern,
    stripe_windows,
)

SOURCE = Path(__file__).with_name("structured_light.cl")
_launch_lock = threading.Lock()  # kernel objects hold their arguments
PLANES = 10  # sigma l/r, se l/r, confidence l/r, shift, amplitude, base, residual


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
    """:func:`kernels.structured_light.reference.fit_stripes` on an OpenCL device."""
    with _launch_lock:
        return _fit(image, centre0, pattern, params, x0, levels, device, threads)


def _fit(image: np.ndarray, centre0: float, pattern: StripePattern, params: FitParams,
         x0: int, levels: tuple[float, float] | None, device: str | None,
         threads: int | None) -> StripeFits:
    import pyopencl as cl

    img = np.ascontiguousarray(image, dtype=np.float32)
    rows, width = img.shape
    windows = stripe_windows(width, centre0, pattern, params, x0)
    n = windows.n
    out = np.zeros((PLANES, rows, n), np.float32)
    its = np.zeros((rows, n), np.int32)
    if rows and n:
        ctx, queue = opencl_context(device, threads)
        options = (f"-DNK={params.neighbours(pattern)}", f"-DTAIL={TAIL:.1f}f")
        try:
            program = opencl_program(ctx, SOURCE.read_text(), options)
        except cl.Error as e:
            raise BackendUnavailable(f"structured_light.cl does not build here ({e})") from e
        mf = cl.mem_flags
        ro = mf.READ_ONLY | mf.COPY_HOST_PTR
        bufs = [cl.Buffer(ctx, ro, hostbuf=a) for a in (
            img, windows.start.astype(np.int32), windows.count.astype(np.int32),
            windows.frac.astype(np.float32))]
        out_buf = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
        its_buf = cl.Buffer(ctx, mf.WRITE_ONLY, its.nbytes)
        lo, hi = params.sigma_bounds(pattern)
        fixed = levels is not None
        b, c = levels if fixed else (0.0, 1.0)
        kernel = cl.Kernel(program, "fit_stripes")
        kernel.set_args(bufs[0], np.int32(rows), np.int32(width), bufs[1], bufs[2], bufs[3],
                        np.int32(n), np.float32(pattern.period_px),
                        np.float32(0.5 * pattern.width_px), np.float32(lo), np.float32(hi),
                        np.float32(params.min_contrast), np.int32(params.max_iterations),
                        np.float32(params.tolerance), np.float32(params.sigma_scale),
                        np.int32(fixed), np.float32(b), np.float32(c), out_buf, its_buf)
        cl.enqueue_nd_range_kernel(queue, kernel, (n, rows), None)
        cl.enqueue_copy(queue, out, out_buf)
        cl.enqueue_copy(queue, its, its_buf)
        queue.finish()
    return StripeFits(sigma=np.stack([out[0], out[1]], axis=-1),
                      sigma_se=np.stack([out[2], out[3]], axis=-1),
                      confidence=np.stack([out[4], out[5]], axis=-1),
                      shift=out[6], amplitude=out[7], base=out[8], residual=out[9],
                      iterations=its, windows=windows)


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    import pyopencl as cl

    ctx, _ = opencl_context(device, threads)
    dev = ctx.devices[0]
    return {"backend": "opencl", "device": dev.name.strip(), "threads": threads,
            "platform": dev.platform.name, "versions": {"pyopencl": cl.VERSION_TEXT}}
