"""The Δσ search of :mod:`kernels.geometric.reference` in OpenCL (PyOpenCL; PoCL on the CPU by
default).

Same arguments and answer as :func:`kernels.geometric.reference.search_stack`; the sources are in
``kernels/geometric.cl`` and the strip layout in :mod:`kernels.geometric.plan`. Per strip of output
rows, one launch computes every frame's bank levels (each frame once, whichever pairs read it),
then one launch per pair forms the windowed moments in local memory and runs the search.

Device: ``None``/``"cpu"`` (PoCL), ``"gpu"``, ``"P:D"`` or part of a device name
(:func:`kernels.runtime.opencl_context`). ``threads`` caps PoCL's CPU threads.
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from kernels.geometric.plan import (
    FramePlanes,
    StackPlan,
    level_table,
    padded_rows_cols,
    plan_stack,
    quantum_scale,
)
from kernels.geometric.reference import GeometricParams, StackSearch, select_stack_windows
from kernels.runtime import BackendUnavailable, opencl_context, opencl_program
from kernels.scale_space import BlurBank

SOURCE = Path(__file__).with_name("geometric.cl")
# Kernel objects hold their arguments: calls from several threads take turns (each call uses
# every CPU core through PoCL anyway).
_launch_lock = threading.Lock()
STRIP_BUDGET = 192 << 20  # bytes of bank levels held per strip
PAIR_LS = (64, 32, 16)  # pair_search output columns per work-group, largest first
# Floats per work-item; None: the device's (CPU: its native SIMD width, GPU: 1). Tests set it
# to run the GPU's code path (1) or another CPU's (4, 8) on this machine.
VECTOR_WIDTH: int | None = None
BANK_ROWS = 4  # level rows per bank_levels work-item (BR in geometric.cl)


@functools.cache
def _source() -> str:
    return SOURCE.read_text()


@functools.cache
def _kernel(program: Any, name: str) -> Any:
    import pyopencl as cl

    return cl.Kernel(program, name)


class _Device:
    """Per-device launch geometry: vector width and work-group sizes."""

    def __init__(self, ctx: Any) -> None:
        import pyopencl as cl

        dev = ctx.devices[0]
        self.is_cpu = bool(dev.type & cl.device_type.CPU)
        self.vw = max(1, min(16, int(dev.native_vector_width_float))) if self.is_cpu else 1
        self.vw = 1 << (self.vw.bit_length() - 1)
        if VECTOR_WIDTH is not None:
            self.vw = VECTOR_WIDTH
        self.max_wg = int(dev.max_work_group_size)
        self.local_mem = int(dev.local_mem_size)
        # bank_levels: ~256 columns per work-group keeps the blur halo overhead small
        self.bank_ls = max(1, min(self.max_wg, 256 // self.vw))

    def pair_ls(self, nz: int, window_radius: int) -> int:
        """Output columns per pair_search work-group whose local arrays fit the device."""
        for ls in PAIR_LS:
            if ls % self.vw or ls // self.vw > self.max_wg:
                continue
            nvec = -(-(ls + 2 * window_radius) // self.vw)
            # two int64 window-sum arrays and two float moment arrays per side-level
            if nz * (8 * 2 * nvec * self.vw + 4 * 2 * ls) <= 0.75 * self.local_mem:
                return ls
        raise BackendUnavailable(
            f"OpenCL device has {self.local_mem} B of local memory, too little for {nz} "
            "bank levels per pair")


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
    """:func:`kernels.geometric.reference.search_stack` on an OpenCL device."""
    with _launch_lock:
        return _search_stack(frames, pairs, intervals, bank, params, noise_sigma, device,
                             threads)


def _search_stack(frames: np.ndarray, pairs: Sequence[tuple[int, int]],
                  intervals: Sequence[tuple[float, float]], bank: BlurBank,
                  params: GeometricParams, noise_sigma: float, device: str | None,
                  threads: int | None) -> StackSearch:
    import pyopencl as cl

    frames = np.asarray(frames, dtype=np.float32)
    _, height, width = frames.shape
    if len(pairs) == 0:
        empty = np.empty((0, height, width), np.float32)
        return StackSearch(empty, empty.copy(), empty.copy())
    plan = plan_stack(pairs, intervals, bank, params, noise_sigma)
    ctx, queue = opencl_context(device, threads)
    dev = _Device(ctx)
    vw, wr = dev.vw, plan.window_radius
    pad = plan.pad

    planes = FramePlanes.of(plan)
    order, plane_of, n_planes = planes.order, planes.plane_of, planes.n_planes
    z_frame, z_level = planes.z_frame, planes.z_level

    ls = dev.pair_ls(plan.max_sides, wr)
    n_blocks = -(-width // ls)
    bank_cols = dev.bank_ls * vw
    nvec = -(-(ls + 2 * wr) // vw)
    lev_stride = -(-((n_blocks - 1) * ls + nvec * vw) // bank_cols) * bank_cols
    src_cols = lev_stride + 2 * pad + vw
    rows = _strip_rows(height, n_planes, lev_stride, wr, dev.is_cpu)
    lev_rows = -(-(rows + 2 * wr) // BANK_ROWS) * BANK_ROWS
    src_rows = lev_rows + 2 * pad

    mf = cl.mem_flags
    taps = np.concatenate([bank.kernels[k] for k in range(plan.bank_levels)]).astype(np.float32)
    offsets = np.cumsum([0] + [len(bank.kernels[k]) for k in range(plan.bank_levels)])[:-1]
    var, inv_dt, ktable, inv_cell = _tables(bank, plan)

    def const(a: np.ndarray) -> Any:
        return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a))

    taps_b, off_b = const(taps), const(offsets.astype(np.int32))
    rad_b = const(np.array(bank.radii[: plan.bank_levels], np.int32))
    zf_b, zl_b = const(np.array(z_frame, np.int32)), const(np.array(z_level, np.int32))
    var_b, idt_b, kt_b = const(var), const(inv_dt), const(ktable)
    # two input buffers: the host pads the next strip while the device works on this one
    src_bufs = [cl.Buffer(ctx, mf.READ_ONLY, 4 * len(order) * src_rows * src_cols)
                for _ in range(2)]
    lev_b = cl.Buffer(ctx, mf.READ_WRITE, 4 * n_planes * lev_rows * lev_stride)
    n_pairs = len(plan.pairs)
    out_stride = n_blocks * ls  # whole vectors per row; cropped to the width at the end
    outs = [cl.Buffer(ctx, mf.WRITE_ONLY, 4 * max(1, n_pairs * height * out_stride))
            for _ in range(3)]

    bank_kernel = None
    pair_kernels = {}
    for p in plan.pairs:
        options = (f"-DWR={wr}", f"-DNPTS={plan.points}", f"-DSLEV={p.search_levels}",
                   f"-DVW={vw}", f"-DLS={ls}",
                   f"-DQSCALE={quantum_scale(wr, frames):.1f}f")
        program = opencl_program(ctx, _source(), options)
        pair_kernels[p.search_levels] = _kernel(program, "pair_search")
        bank_kernel = _kernel(program, "bank_levels")
    nz_local = cl.LocalMemory(8 * plan.max_sides * nvec * vw)  # int64 window sums
    mz_local = cl.LocalMemory(4 * plan.max_sides * ls)
    vloc = cl.LocalMemory(4 * BANK_ROWS * (bank_cols + 2 * plan.r_max + vw))
    rows_per_group = max(8, -(-rows // 2)) if dev.is_cpu else 8

    pair_order = _chained(plan)
    host_src = [np.empty((len(order), src_rows, src_cols), np.float32) for _ in range(2)]
    copied: list[Any] = [None, None]
    for strip, y0 in enumerate(range(0, height, rows)):
        slot = strip % 2
        if copied[slot] is not None:
            copied[slot].wait()  # the copy that last read this host buffer is done
        src_b, host = src_bufs[slot], host_src[slot]
        y1 = min(height, y0 + rows)
        src_r, src_c = padded_rows_cols(y0, y0 + src_rows - 2 * pad, pad, height, width,
                                        src_cols - 2 * pad)
        for s, f in enumerate(order):
            host[s] = frames[f][np.ix_(src_r, src_c)]
        copied[slot] = cl.enqueue_copy(queue, src_b, host, is_blocking=False)
        out_rows = y1 - y0
        groups = -(-out_rows // rows_per_group)
        blurred: set[int] = set()
        for index in pair_order:
            p = plan.pairs[index]
            # a frame's levels are made just before the first pair that reads them, so that
            # pairs mostly read levels that are still in cache
            for f in (p.i, p.j):
                if f in blurred:
                    continue
                blurred.add(f)
                bank_kernel(queue, (lev_stride // vw, lev_rows // BANK_ROWS, plan.need[f]),
                            (dev.bank_ls, 1, 1),
                            src_b, np.int32(src_rows), np.int32(src_cols), np.int32(pad),
                            zf_b, zl_b, taps_b, off_b, rad_b,
                            lev_b, np.int32(lev_rows), np.int32(lev_stride), vloc,
                            global_offset=(0, 0, plane_of[f]))
            pair_kernels[p.search_levels](
                queue, (n_blocks * ls // vw, groups), (ls // vw, 1),
                lev_b, np.int32(lev_rows), np.int32(lev_stride),
                np.int32(plane_of[p.i]), np.int32(plane_of[p.j]), np.int32(p.n_neg),
                np.int32(plane_of[p.j]), np.int32(plane_of[p.i]), np.int32(p.n_pos),
                var_b, idt_b, kt_b, np.int32(len(ktable)), np.float32(inv_cell),
                np.float32(p.alpha), np.float32(p.beta),
                np.float32(plan.noise_floor), np.float32(plan.noise_var),
                np.float32(min(p.inv_span2, 3e38)),
                np.int32(out_rows), np.int32(rows_per_group),
                *outs, np.int32((index * height + y0) * out_stride), np.int32(out_stride),
                nz_local, nz_local, mz_local, mz_local)

    result = []
    for buf in outs:
        host = np.empty((n_pairs, height, out_stride), np.float32)
        if host.size:
            cl.enqueue_copy(queue, host, buf)
        result.append(np.ascontiguousarray(host[..., :width]))
    queue.finish()
    return select_stack_windows(StackSearch(*result), noise_sigma, params)


def _chained(plan: StackPlan) -> list[int]:
    """Pairs ordered along chains that share frames: (i, j) is followed by (j, j + K)."""
    by_first = {p.i: n for n, p in enumerate(plan.pairs)}
    order, seen = [], set()
    for n in range(len(plan.pairs)):
        while n not in seen:
            seen.add(n)
            order.append(n)
            n = by_first.get(plan.pairs[n].j, n)
    return order


def _strip_rows(height: int, n_planes: int, lev_stride: int, wr: int, is_cpu: bool) -> int:
    """Output rows per strip: 64 on CPUs (cache), the whole image on GPUs, within budget."""
    per_row = 4 * n_planes * lev_stride
    fit = STRIP_BUDGET // max(per_row, 1) - 2 * wr - 1
    preferred = 64 if is_cpu else height
    return int(max(8, min(height, preferred, fit)))


def _tables(bank: BlurBank, plan: StackPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                       float]:
    """Bank variances (padded with +inf), ``1/Δt_k`` and the level table of geometric.cl."""
    n = plan.bank_levels
    var = bank.variances[:n]
    var32 = np.append(var, np.inf).astype(np.float32)
    inv_dt = np.append(1.0 / np.diff(var), 0.0).astype(np.float32)
    gaps = np.diff(np.sqrt(var))
    cells = max(1024, math.ceil(2 * math.sqrt(var[-1]) / gaps.min()))
    table, inv_cell = level_table(bank, n, cells)
    return var32, inv_dt, table, inv_cell


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    """Backend, device and versions (raises :class:`BackendUnavailable` when it cannot start)."""
    import pyopencl as cl

    ctx, _ = opencl_context(device, threads)
    dev = ctx.devices[0]
    return {
        "backend": "opencl",
        "device": dev.name.strip(),
        "platform": dev.platform.name.strip(),
        "device_type": _kind(cl, dev),
        "compute_units": int(dev.max_compute_units),
        "vector_width": _Device(ctx).vw,
        "versions": {"pyopencl": cl.VERSION_TEXT, "opencl": dev.version.strip(),
                     "driver": dev.driver_version.strip()},
    }


def devices() -> list[dict[str, Any]]:
    """Every OpenCL device on this machine, with the ``"P:D"`` name that selects it."""
    import pyopencl as cl

    out = []
    try:
        platforms = cl.get_platforms()
    except cl.Error as e:
        raise BackendUnavailable(f"No OpenCL platform ({e})") from e
    for p, platform in enumerate(platforms):
        for d, dev in enumerate(platform.get_devices()):
            out.append({"select": f"{p}:{d}", "name": dev.name.strip(),
                        "platform": platform.name.strip(), "type": _kind(cl, dev),
                        "compute_units": int(dev.max_compute_units),
                        "memory_mib": int(dev.global_mem_size) >> 20})
    return out


def _kind(cl: Any, dev: Any) -> str:
    for flag, name in ((cl.device_type.GPU, "gpu"), (cl.device_type.CPU, "cpu"),
                       (cl.device_type.ACCELERATOR, "accelerator")):
        if dev.type & flag:
            return name
    return "other"
