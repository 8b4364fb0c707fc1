"""The MRF optimisers of :mod:`kernels.mrf.reference` as OpenCL kernels (``kernels/mrf.cl``).

One launch runs a half-sweep over one checkerboard colour, in integers exactly as
:func:`kernels.mrf.reference.solve`: ICM's argmin with ties to the smallest label, or the
integer heat-bath draw with the same counter-based random number. The labels are identical to
the reference's on any OpenCL device.

``device``: as :func:`kernels.runtime.opencl_context` (``None``/``"cpu"`` PoCL, ``"gpu"``, ``"P:D"``
or part of a device name; ``DFD_OPENCL_DEVICE`` overrides ``None``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from kernels.mrf.reference import LabelModel, Schedule, SolveResult, energy, gibbs_weights
from kernels.runtime import BackendUnavailable, opencl_context, opencl_program

SOURCE = Path(__file__).with_name("mrf.cl")


def _buffer(cl: Any, ctx: Any, a: np.ndarray, writable: bool = False) -> Any:
    """A device buffer holding ``a`` (OpenCL buffers cannot be empty)."""
    a = np.ascontiguousarray(a, dtype=np.int32)
    if a.size == 0:
        a = np.zeros(1, np.int32)
    flags = (cl.mem_flags.READ_WRITE if writable else cl.mem_flags.READ_ONLY)
    return cl.Buffer(ctx, flags | cl.mem_flags.COPY_HOST_PTR, hostbuf=a)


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
    import pyopencl as cl

    ctx, queue = opencl_context(device, threads)
    try:
        program = opencl_program(ctx, SOURCE.read_text())
    except cl.Error as e:
        raise BackendUnavailable(f"kernels/mrf.cl does not build on this device ({e})") from e
    kernel = cl.Kernel(program, "half_sweep")
    h, w = model.shape
    table = gibbs_weights(model.levels)
    bufs = [_buffer(cl, ctx, a) for a in (model.data, model.pairwise, model.weight_x,
                                          model.weight_y)]
    host = np.ascontiguousarray(labels, dtype=np.int32).copy()
    lab = _buffer(cl, ctx, host, writable=True)
    tab = _buffer(cl, ctx, table)
    changed = np.zeros(1, np.int32)
    changed_buf = _buffer(cl, ctx, changed, writable=True)
    oy, ox = (int(v) for v in origin)
    seed = np.uint32(schedule.seed & 0xFFFFFFFF)

    def launch(colour: int, bucket: int, counter: int, gibbs: int) -> None:
        kernel.set_args(*bufs, lab, tab, np.int32(len(table)), np.int32(h), np.int32(w),
                        np.int32(model.levels), np.int32(colour), np.int32(oy), np.int32(ox),
                        np.int32(bucket), seed, np.uint32(counter), np.int32(gibbs),
                        changed_buf)
        cl.enqueue_nd_range_kernel(queue, kernel, (w, h), None)

    def download() -> np.ndarray:
        cl.enqueue_copy(queue, host, lab)
        return host.copy()

    energies = [energy(model, host)] if trace else []
    sweeps = 0
    for s, bucket in enumerate(schedule.buckets):
        for c in (0, 1):
            launch(c, int(bucket), 2 * s + c, 1)
        sweeps += 1
        if trace:
            energies.append(energy(model, download()))
    for _ in range(schedule.quench):
        cl.enqueue_fill_buffer(queue, changed_buf, np.int32(0), 0, 4)
        for c in (0, 1):
            launch(c, 1, 0, 0)
        cl.enqueue_copy(queue, changed, changed_buf)
        sweeps += 1
        if trace:
            energies.append(energy(model, download()))
        if int(changed[0]) == 0:
            break
    return SolveResult(download(), sweeps, tuple(energies))


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    import pyopencl as cl

    ctx, _ = opencl_context(device, threads)
    dev = ctx.devices[0]
    return {"backend": "opencl", "device": dev.name.strip(), "threads": threads,
            "platform": dev.platform.name, "versions": {"pyopencl": cl.VERSION_TEXT}}
