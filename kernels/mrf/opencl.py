"""The MRF half-sweep of :mod:`kernels.mrf.reference` as an OpenCL kernel (``mrf.cl``).

One launch runs a half-sweep over one checkerboard colour, in integers exactly as
:class:`kernels.mrf.reference.ReferenceSweeps`: ICM's argmin with ties to the smallest label, or
the integer heat-bath draw with the same counter-based random number. The schedule is
:func:`kernels.mrf.schedule.run_schedule`'s, so the labels are identical to the reference's on any
OpenCL device.

``device``: as :func:`kernels.runtime.opencl_context` (``None``/``"cpu"`` PoCL, ``"gpu"``, ``"P:D"``
or part of a device name; ``DFD_OPENCL_DEVICE`` overrides ``None``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from kernels.mrf.reference import LabelModel, energy, gibbs_weights
from kernels.mrf.schedule import Schedule, SolveResult, run_schedule
from kernels.runtime import BackendUnavailable, opencl_context, opencl_program

SOURCE = Path(__file__).with_name("mrf.cl")


def _buffer(cl: Any, ctx: Any, a: np.ndarray, writable: bool = False) -> Any:
    """A device buffer holding ``a`` (OpenCL buffers cannot be empty)."""
    a = np.ascontiguousarray(a)
    if a.size == 0:
        a = np.zeros(1, a.dtype)
    flags = (cl.mem_flags.READ_WRITE if writable else cl.mem_flags.READ_ONLY)
    return cl.Buffer(ctx, flags | cl.mem_flags.COPY_HOST_PTR, hostbuf=a)


class OpenCLSweeps:
    """:class:`kernels.mrf.schedule.HalfSweeps` on an OpenCL queue; the labels stay on the
    device until :meth:`labels`. The energy change is summed (a second kernel, per row in 64
    bits) only when ``track``, since the driver only then asks for it during annealing."""

    def __init__(self, model: LabelModel, labels: np.ndarray, seed: int,
                 origin: tuple[int, int], track: bool, device: str | None,
                 threads: int | None) -> None:
        import pyopencl as cl

        self.cl = cl
        ctx, self.queue = opencl_context(device, threads)
        try:
            program = opencl_program(ctx, SOURCE.read_text())
        except cl.Error as e:
            raise BackendUnavailable(
                f"kernels/mrf/mrf.cl does not build on this device ({e})") from e
        self.sweep_kernel = cl.Kernel(program, "half_sweep")
        self.sum_kernel = cl.Kernel(program, "row_sums")
        self.h, self.w = model.shape
        self.pixels = self.h * self.w
        self.levels, self.track = model.levels, track
        self.table = gibbs_weights(model.levels)
        self.model_bufs = [_buffer(cl, ctx, np.asarray(a, np.int32)) for a in (
            model.data, model.pairwise, model.weight_x, model.weight_y)]
        self.host = np.ascontiguousarray(labels, dtype=np.int32).copy()
        self.lab = _buffer(cl, ctx, self.host, writable=True)
        self.tab = _buffer(cl, ctx, self.table)
        self.changed = _buffer(cl, ctx, np.zeros(1, np.int32), writable=True)
        self.delta = _buffer(cl, ctx, np.zeros(max(self.pixels, 1), np.int32), writable=True)
        self.sums_host = np.zeros(max(self.h, 1), np.int64)
        self.sums = _buffer(cl, ctx, self.sums_host, writable=True)
        self.origin = tuple(int(v) for v in origin)
        self.seed = np.uint32(seed & 0xFFFFFFFF)

    def half_sweep(self, colour: int, bucket: int, counter: int, gibbs: bool) -> None:
        cl = self.cl
        oy, ox = self.origin
        self.sweep_kernel.set_args(
            *self.model_bufs, self.lab, self.tab, np.int32(len(self.table)), np.int32(self.h),
            np.int32(self.w), np.int32(self.levels), np.int32(colour), np.int32(oy),
            np.int32(ox), np.int32(bucket), self.seed, np.uint32(counter), np.int32(gibbs),
            self.changed, self.delta)
        cl.enqueue_nd_range_kernel(self.queue, self.sweep_kernel, (self.w, self.h), None)
        if self.track:
            self.sum_kernel.set_args(self.delta, np.int32(self.w), self.sums)
            cl.enqueue_nd_range_kernel(self.queue, self.sum_kernel, (self.h,), None)

    def changes(self) -> tuple[int, int]:
        cl = self.cl
        changed = np.zeros(1, np.int32)
        cl.enqueue_copy(self.queue, changed, self.changed)
        cl.enqueue_copy(self.queue, self.sums_host, self.sums)
        cl.enqueue_fill_buffer(self.queue, self.changed, np.int32(0), 0, 4)
        cl.enqueue_fill_buffer(self.queue, self.sums, np.int64(0), 0, self.sums_host.nbytes)
        return int(changed[0]), int(self.sums_host.sum())

    def labels(self) -> np.ndarray:
        self.cl.enqueue_copy(self.queue, self.host, self.lab)
        return self.host.copy()


def solve(
    model: LabelModel,
    labels: np.ndarray,
    schedule: Schedule,
    origin: tuple[int, int] = (0, 0),
    trace: bool = False,
    *,
    device: str | None = None,
    threads: int | None = None,
) -> SolveResult:
    """:func:`kernels.mrf.reference.solve` on OpenCL: the same schedule, the same labels."""
    sweeps = OpenCLSweeps(model, labels, schedule.seed, origin,
                          trace or schedule.converge > 0, device, threads)
    return run_schedule(sweeps, schedule, energy(model, labels) if trace else None)


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    import pyopencl as cl

    ctx, _ = opencl_context(device, threads)
    dev = ctx.devices[0]
    return {"backend": "opencl", "device": dev.name.strip(), "threads": threads,
            "platform": dev.platform.name, "versions": {"pyopencl": cl.VERSION_TEXT}}
