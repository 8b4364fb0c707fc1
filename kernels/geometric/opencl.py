"""The geometric method of :mod:`kernels.geometric.reference` in OpenCL (PyOpenCL; PoCL on the
CPU by default).

``depth_stack`` and ``search_stack`` take the same arguments and give the same answer as the
reference's; the sources are in ``geometric.cl`` beside this module and the strip layout in
:mod:`kernels.geometric.plan`. Per strip of rows, one launch pads the rows of every frame from
the raw frames (any of ``uint8``, ``uint16``, ``float32``, read in place on CPU devices), one
launch per frame computes its bank levels (each frame once, whichever pairs read it), one
launch per pair forms the windowed moments in local memory and runs the search into a ring of
centred results, and one launch selects the shifted windows, applies Eq. 29 and fuses the
pairs of the rows whose shifted windows are all searched. The host only enqueues: nothing
blocks until the results are read, and on CPU devices the kernels write into the returned
arrays.

Device: ``None``/``"cpu"`` (PoCL), ``"gpu"``, ``"P:D"`` or part of a device name
(:func:`kernels.runtime.opencl_context`). ``threads`` caps PoCL's CPU threads.
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kernels.geometric.plan import (
    FramePlanes,
    PairPlan,
    StackPlan,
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
from kernels.runtime import BackendUnavailable, opencl_context, opencl_program
from kernels.scale_space import BlurBank

SOURCE = Path(__file__).with_name("geometric.cl")
# Kernel objects hold their arguments: calls from several threads take turns (each call uses
# every CPU core through PoCL anyway).
_launch_lock = threading.Lock()
STRIP_BUDGET = 192 << 20  # bytes of bank levels held per strip
STRIP_ROWS = 64  # output rows per strip on CPUs
PAIR_LS = (64, 32, 16)  # pair_search output columns per work-group, largest first
# Floats per work-item; None: the device's (CPU: its native SIMD width, GPU: 1). Tests set it
# to run the GPU's code path (1) or another CPU's (4, 8) on this machine.
VECTOR_WIDTH: int | None = None
BANK_COLS = 512  # level columns per bank_levels work-group (fewer on small images)
BANK_ROWS = 8  # level rows per bank_levels work-item (BR in geometric.cl, fixed there)
NT_STORES = True  # CPU devices (PoCL): bank levels stored with non-temporal stores
PREFETCH_ROWS = 4  # CPU devices: the search prefetches the level rows this far ahead (0: off)
WINDOW = 16  # bank intervals of the later levels' shared window (WIN in geometric.cl)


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
        # bank_levels: ~512 columns per work-group keeps the blur halo overhead small (the
        # widest kernel's 2 × 26 columns are 10 % of them)
        self.bank_ls = max(1, min(self.max_wg, BANK_COLS // self.vw))

    def pair_ls(self, nz: int, window_radius: int) -> int:
        """Output columns per pair_search work-group whose local arrays fit the device."""
        for ls in PAIR_LS:
            if ls % self.vw or ls // self.vw > self.max_wg:
                continue
            nvec = -(-(ls + 2 * window_radius) // self.vw)
            # per side-level: int64 and float vertical window sums of P and R, float moments
            if nz * (12 * 2 * nvec * self.vw + 4 * 2 * ls) <= 0.75 * self.local_mem:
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
    frames = np.asarray(frames, dtype=np.float32)
    out = _run(frames, 1.0, pairs, intervals, bank, params, noise_sigma, None, True, device,
               threads)
    kept = out.pairs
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
    """:func:`kernels.geometric.reference.depth_stack` on an OpenCL device: the search, the
    window selection, Eq. 29 and the fusion all run in kernels (no pass over the stack on
    the host). ``uint8``, ``uint16`` and ``float32`` frames are read as they are."""
    fusion = _Fusion.of(pairs, depth_maps, depth_range, bins, min_confidence)
    return _run(frames, scale, pairs, intervals, bank, params, noise_sigma, fusion,
                keep_pairs, device, threads)


@dataclass(frozen=True)
class _Fusion:
    depth_maps: tuple[tuple[float, float, float, float], ...]
    depth_range: tuple[float, float]
    bins: int
    min_confidence: float

    @classmethod
    def of(cls, pairs: Sequence[tuple[int, int]], depth_maps: Sequence[PairDepthMap],
           depth_range: tuple[float, float], bins: int, min_confidence: float) -> _Fusion:
        """The fusion's arguments as the kernels take them (checked against the pairs)."""
        check_depth_stack(pairs, depth_maps, bins)
        return cls(tuple(m.as_row() for m in depth_maps), tuple(sorted(depth_range)),
                   int(bins), float(min_confidence))


RAW_TYPES = {np.dtype(np.float32): "float", np.dtype(np.uint16): "ushort",
             np.dtype(np.uint8): "uchar"}


def profile_depth_stack(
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
    device: str | None = None,
    threads: int | None = None,
) -> tuple[DepthStack, dict[str, float]]:
    """:func:`depth_stack` on a profiling queue: the result and the device seconds of each
    stage (``pad``, ``bank``, ``search``: moments and search, ``fuse``), for benchmarks."""
    import pyopencl as cl

    fusion = _Fusion.of(pairs, depth_maps, depth_range, bins, min_confidence)
    ctx, _ = opencl_context(device, threads)
    queue = cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
    events: list[tuple[str, Any]] = []
    out = _run(frames, scale, pairs, intervals, bank, params, noise_sigma, fusion, False,
               device, threads, queue=queue, events=events)
    seconds: dict[str, float] = {}
    for stage, event in events:
        seconds[stage] = seconds.get(stage, 0.0) + 1e-9 * (event.profile.end
                                                            - event.profile.start)
    return out, seconds


def _run(frames: np.ndarray, scale: float, pairs: Sequence[tuple[int, int]],
         intervals: Sequence[tuple[float, float]], bank: BlurBank, params: GeometricParams,
         noise_sigma: float, fusion: _Fusion | None, keep: bool, device: str | None,
         threads: int | None, queue: Any = None,
         events: list[tuple[str, Any]] | None = None) -> DepthStack:
    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise ValueError(f"frames must be (N, H, W), got shape {frames.shape}")
    if frames.dtype not in RAW_TYPES:
        frames = frames.astype(np.float32)
    frames = np.ascontiguousarray(frames)
    _, height, width = frames.shape
    n_pairs = len(pairs)
    if n_pairs == 0 or height == 0 or width == 0:
        return _empty(n_pairs, height, width, fusion is not None, keep)
    plan = plan_stack(pairs, intervals, bank, params, noise_sigma)
    with _launch_lock:
        ctx, default_queue = opencl_context(device, threads)
        strips = _Strips(ctx, queue or default_queue, frames, float(scale), plan, bank, params,
                         noise_sigma, fusion, keep)
        strips.events = events
        return strips.run()


def _empty(n_pairs: int, height: int, width: int, fused: bool, keep: bool) -> DepthStack:
    shape = (n_pairs, height, width)
    kept = PairFields(*(np.zeros(shape, np.float32) for _ in range(3)),
                      np.full(shape, np.nan, np.float32)) if keep else None
    return DepthStack(np.full((height, width), np.nan, np.float32),
                      np.zeros((height, width), np.float32), kept)


class _Strips:
    """One call's buffers and launches: per strip of rows, pad → bank levels → pair searches
    (into the ring of centred results) → window selection and fusion of the rows whose
    shifted windows are all searched. The host only enqueues; results land in place."""

    def __init__(self, ctx: Any, queue: Any, frames: np.ndarray, scale: float, plan: StackPlan,
                 bank: BlurBank, params: GeometricParams, noise_sigma: float,
                 fusion: _Fusion | None, keep: bool) -> None:
        import pyopencl as cl

        self.cl, self.ctx, self.queue = cl, ctx, queue
        self.frames, self.scale, self.plan, self.params = frames, scale, plan, params
        self.bank = bank
        self.noise_sigma, self.fusion, self.keep = noise_sigma, fusion, keep
        self.events: list[tuple[str, Any]] | None = None
        self.dev = dev = _Device(ctx)
        _, self.height, self.width = frames.shape
        vw, wr = dev.vw, plan.window_radius
        self.pad = plan.pad
        self.planes = FramePlanes.of(plan)
        self.ls = ls = dev.pair_ls(plan.max_sides, wr)
        self.n_blocks = -(-self.width // ls)
        self.nvec = -(-(ls + 2 * wr) // vw)
        # level columns pair_search reads, in bank_levels work-groups of at most bank_ls
        # vectors, as few and as evenly filled as possible (each covers whole blocks of BW)
        need = (self.n_blocks - 1) * ls + self.nvec * vw
        unit = vw if vw > 1 else ls
        groups = -(-need // (dev.bank_ls * vw))
        self.bank_cols = -(-need // (groups * unit)) * unit
        self.bank_ls = self.bank_cols // vw
        self.lev_cols = groups * self.bank_cols
        self.src_cols = self.lev_cols + 2 * self.pad + vw
        self.rows = _strip_rows(self.height, self.planes.n_planes, self.lev_cols, wr,
                                dev.is_cpu)
        self.lev_rows = -(-(self.rows + 2 * wr) // BANK_ROWS) * BANK_ROWS
        self.src_rows = self.lev_rows + 2 * self.pad
        self.shift = params.window_radius if len(params.window_offsets) > 1 else 0
        self.ring = min(self.height, self.rows + 2 * self.shift) if self.shift else self.rows
        self.ring_stride = self.n_blocks * ls

    # ------------------------------------------------------------------ buffers and programs
    def _const(self, a: np.ndarray) -> Any:
        mf = self.cl.mem_flags
        return self.cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR,
                              hostbuf=np.ascontiguousarray(a))

    def _buffers(self) -> None:
        cl, ctx, plan, bank = self.cl, self.ctx, self.plan, self.bank
        mf = cl.mem_flags
        const = self._const

        levels = plan.bank_levels
        taps = np.concatenate([bank.kernels[k] for k in range(levels)]).astype(np.float32)
        offsets = np.cumsum([0] + [len(bank.kernels[k]) for k in range(levels)])[:-1]
        var, inv_dt, ktable, inv_cell = _tables(bank, plan)
        self.n_cells, self.inv_cell = len(ktable), inv_cell
        order = self.planes.order
        slot_levels = np.array([plan.need[f] for f in order], np.int32)
        block_floats = self.lev_rows * self.lev_cols  # floats of one level, all blocks
        slot_base = np.concatenate([[0], np.cumsum(slot_levels * block_floats)[:-1]])
        self.slot_base = {f: int(b) for f, b in zip(order, slot_base, strict=True)}
        self.slot_levels = {f: int(n) for f, n in zip(order, slot_levels, strict=True)}
        self.taps_b, self.off_b = const(taps), const(offsets.astype(np.int32))
        self.rad_b = const(np.array(bank.radii[:levels], np.int32))
        self.zf_b = const(np.array(self.planes.z_frame, np.int32))
        self.zl_b = const(np.array(self.planes.z_level, np.int32))
        self.sb_b, self.sl_b = const(slot_base.astype(np.int32)), const(slot_levels)
        self.var_b, self.idt_b, self.kt_b = const(var), const(inv_dt), const(ktable)
        self.order_b = const(np.array(order, np.int32))
        n_strips = -(-self.height // self.rows)
        # padded row t of the whole call is image row t - pad; a strip at y0 starts at t = y0
        rows, cols = padded_rows_cols(0, n_strips * self.rows + self.lev_rows, self.pad,
                                      self.height, self.width, self.src_cols - 2 * self.pad)
        self.rows_b, self.cols_b = const(rows.astype(np.int32)), const(cols.astype(np.int32))

        host = mf.USE_HOST_PTR if self.dev.is_cpu else mf.COPY_HOST_PTR
        self.raw_b = cl.Buffer(ctx, mf.READ_ONLY | host, hostbuf=self.frames)
        self.src_b = cl.Buffer(ctx, mf.READ_WRITE,
                               4 * len(order) * self.src_rows * self.src_cols)
        self.lev_b = cl.Buffer(ctx, mf.READ_WRITE, 4 * int(slot_levels.sum()) * block_floats)
        n_pairs = len(plan.pairs)
        self.ring_b = [cl.Buffer(ctx, mf.READ_WRITE, 4 * n_pairs * self.ring * self.ring_stride)
                       for _ in range(3)]

        h, w = self.height, self.width
        fused = self.fusion is not None
        self.host_out: dict[str, np.ndarray] = {}
        if fused:
            self.host_out["depth"] = np.empty((h, w), np.float32)
            self.host_out["confidence"] = np.empty((h, w), np.float32)
        if self.keep:
            for name in ("delta_sigma", "residual", "confidence_p", "depth_p"):
                if name != "depth_p" or fused:
                    self.host_out[name] = np.empty((n_pairs, h, w), np.float32)
        flags = mf.WRITE_ONLY | (mf.USE_HOST_PTR if self.dev.is_cpu else 0)
        self.out_b = {name: cl.Buffer(ctx, flags, hostbuf=a) if self.dev.is_cpu
                      else cl.Buffer(ctx, mf.WRITE_ONLY, a.nbytes)
                      for name, a in self.host_out.items()}
        self.dummy_b = cl.Buffer(ctx, mf.WRITE_ONLY, 4 * self.dev.vw)
        maps = np.array(self.fusion.depth_maps if fused else [(0.0,) * 4] * n_pairs,
                        np.float32).reshape(-1)
        self.map_b = const(maps)

    def _programs(self) -> None:
        plan, vw, wr = self.plan, self.dev.vw, self.plan.window_radius
        common = (f"-DWR={wr}", f"-DNPTS={plan.points}", f"-DVW={vw}", f"-DLS={self.ls}",
                  f"-DBW={vw if vw > 1 else self.ls}", f"-DWIN={WINDOW}",
                  f"-DNT_STORES={int(NT_STORES and self.dev.is_cpu)}",
                  f"-DPREFETCH={PREFETCH_ROWS if self.dev.is_cpu else 0}",
                  f"-DQSCALE={quantum_scale(wr, self.frames, self.scale):.1f}f",
                  f"-DRAW_T={RAW_TYPES[self.frames.dtype]}", f"-DNP={len(plan.pairs)}",
                  f"-DSHIFT={int(self.shift > 0)}", f"-DFUSE={int(self.fusion is not None)}",
                  f"-DKEEP={int(self.keep)}")
        self.pair_programs = {}
        for p in plan.pairs:
            program = opencl_program(self.ctx, _source(), common + (f"-DSLEV={p.search_levels}",))
            self.pair_programs[p.search_levels] = program
        self.bank_kernel = _kernel(program, "bank_levels")
        self.pad_kernel = _kernel(program, "pad_strip")
        self.fuse_kernel = _kernel(program, "fuse_pairs")

    # ------------------------------------------------------------------ launches
    def run(self) -> DepthStack:
        cl, plan, dev = self.cl, self.plan, self.dev
        self._buffers()
        self._programs()
        vw, ls = dev.vw, self.ls
        order = self.planes.order
        rows_per_group = max(8, -(-self.rows // 2)) if dev.is_cpu else 8
        nz = max(plan.max_sides, plan.points + 1)  # side-levels, or first-level candidates
        nz_local = cl.LocalMemory(8 * nz * self.nvec * vw)  # int64 vertical window sums
        vf_local = cl.LocalMemory(4 * nz * self.nvec * vw)  # the same as floats
        mz_local = cl.LocalMemory(4 * nz * ls)
        bounds_local = cl.LocalMemory(4 * 4 * (ls // vw))
        groups_x = self.n_blocks
        scratch = cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE,
                            4 * 5 * ls * groups_x * (self.rows + rows_per_group))
        reach = {index: self._const(_reach_table(p, self.bank, plan.points))
                 for index, p in enumerate(plan.pairs)}
        vloc = cl.LocalMemory(4 * BANK_ROWS * (self.bank_cols + 2 * plan.r_max + vw))
        pair_order = _chained(plan)
        # fuse_pairs keeps every pair's votes in private arrays: on CPUs PoCL puts a
        # work-group's private arrays on its thread's stack, so work-groups stay small there
        fuse_local = (4, 1) if dev.is_cpu else (min(dev.max_wg, 64), 1)
        vectors = -(-self.width // vw)
        fuse_cols = -(-vectors // fuse_local[0]) * fuse_local[0]
        height = self.height
        # every argument is set once; per strip only the rows change (pyopencl's call syntax
        # would set all thirty arguments of each of a strip's launches again)
        self.pad_kernel.set_args(
            self.raw_b, np.int32(height), np.int32(self.width), self.order_b, self.rows_b,
            np.int32(0), self.cols_b, np.float32(self.scale), self.src_b,
            np.int32(self.src_rows), np.int32(self.src_cols))
        self.bank_kernel.set_args(
            self.src_b, np.int32(self.src_rows), np.int32(self.src_cols), np.int32(self.pad),
            self.zf_b, self.zl_b, self.taps_b, self.off_b, self.rad_b, self.sb_b, self.sl_b,
            self.lev_b, np.int32(self.lev_rows), vloc)
        base, nl = self.slot_base, self.slot_levels
        searches = {}
        for index, p in enumerate(plan.pairs):
            kernel = cl.Kernel(self.pair_programs[p.search_levels], "pair_search")
            kernel.set_args(
                self.lev_b, np.int32(self.lev_rows),
                np.int32(base[p.i]), np.int32(nl[p.i]), np.int32(base[p.j]), np.int32(nl[p.j]),
                np.int32(p.n_neg),
                np.int32(base[p.j]), np.int32(nl[p.j]), np.int32(base[p.i]), np.int32(nl[p.i]),
                np.int32(p.n_pos),
                self.var_b, self.idt_b, self.kt_b, np.int32(self.n_cells),
                np.float32(self.inv_cell), np.float32(p.alpha), np.float32(p.beta),
                np.float32(plan.noise_floor), np.float32(plan.noise_var),
                np.float32(min(p.inv_span2, 3e38)), np.int32(0), np.int32(rows_per_group),
                *self.ring_b, np.int32(0), np.int32(self.ring),
                np.int32(index * self.ring * self.ring_stride), np.int32(self.ring_stride),
                reach[index], scratch,
                nz_local, nz_local, vf_local, vf_local, mz_local, mz_local, bounds_local)
            searches[index] = kernel
        self._fuse_args()
        fused_to = 0
        for y0 in range(0, height, self.rows):
            y1 = min(height, y0 + self.rows)
            self.pad_kernel.set_arg(5, np.int32(y0))
            self._enqueue("pad", self.pad_kernel, (self.src_cols, self.src_rows, len(order)),
                          None)
            out_rows = y1 - y0
            groups = -(-out_rows // rows_per_group)
            blurred: set[int] = set()
            for index in pair_order:
                p = plan.pairs[index]
                # a frame's levels are made just before the first pair that reads them
                for f in (p.i, p.j):
                    if f in blurred:
                        continue
                    blurred.add(f)
                    self._enqueue(
                        "bank", self.bank_kernel,
                        (self.lev_cols // vw, self.lev_rows // BANK_ROWS, plan.need[f]),
                        (self.bank_ls, 1, 1), (0, 0, self.planes.plane_of[f]))
                kernel = searches[index]
                kernel.set_arg(22, np.int32(out_rows))
                kernel.set_arg(27, np.int32(y0))
                self._enqueue("search", kernel, (self.n_blocks * ls // vw, groups),
                              (ls // vw, 1))
            # rows whose windows, shifted by up to R rows, are all searched now
            ready = height if y1 == height else y1 - self.shift
            if ready > fused_to:
                self.fuse_kernel.set_arg(7, np.int32(fused_to))
                self._enqueue("fuse", self.fuse_kernel, (fuse_cols, ready - fused_to),
                              fuse_local)
                fused_to = ready
        return self._results()

    def _enqueue(self, stage: str, kernel: Any, size: tuple[int, ...],
                 local: tuple[int, ...] | None, offset: tuple[int, ...] | None = None) -> None:
        """Launch ``kernel``; its event is kept under ``stage`` when the call is profiled."""
        event = self.cl.enqueue_nd_range_kernel(self.queue, kernel, size, local,
                                                global_work_offset=offset)
        if self.events is not None:
            self.events.append((stage, event))

    def _fuse_args(self) -> None:
        """The arguments of fuse_pairs (its first row is set per launch)."""
        params, fusion = self.params, self.fusion
        out = self.out_b
        if fusion is not None:
            lo, hi = fusion.depth_range
            lo_hi = np.float32(lo)
            lo_lo = np.float32(lo - float(lo_hi))
            inv_width = np.float32(fusion.bins / (hi - lo))
            bins, min_conf = np.int32(fusion.bins), np.float32(fusion.min_confidence)
        else:
            lo_hi = lo_lo = inv_width = np.float32(0)
            bins, min_conf = np.int32(1), np.float32(0)
        d = self.dummy_b
        self.fuse_kernel.set_args(
            *self.ring_b, np.int32(self.ring), np.int32(self.ring_stride),
            np.int32(self.height), np.int32(self.width), np.int32(0),
            np.float32(params.window_switch_noise * self.noise_sigma**2),
            np.float32(1.0 + params.window_switch_margin), self.map_b,
            lo_hi, lo_lo, inv_width, bins, min_conf,
            out.get("depth", d), out.get("confidence", d), out.get("delta_sigma", d),
            out.get("residual", d), out.get("confidence_p", d), out.get("depth_p", d))

    def _results(self) -> DepthStack:
        cl, queue = self.cl, self.queue
        if self.dev.is_cpu:
            # the buffers use the host arrays; mapping makes the kernels' writes visible
            for name, buf in self.out_b.items():
                a = self.host_out[name]
                mapped, _ = cl.enqueue_map_buffer(queue, buf, cl.map_flags.READ, 0, a.shape,
                                                  a.dtype, is_blocking=True)
                del mapped
        else:
            events = [cl.enqueue_copy(queue, self.host_out[n], b, is_blocking=False)
                      for n, b in self.out_b.items()]
            cl.wait_for_events(events)
        queue.finish()
        o = self.host_out
        h, w = self.height, self.width
        kept = None
        if self.keep:
            depth_p = o.get("depth_p")
            kept = PairFields(o["delta_sigma"], o["residual"], o["confidence_p"],
                              depth_p if depth_p is not None
                              else np.full_like(o["delta_sigma"], np.nan))
        if self.fusion is None:
            return DepthStack(np.full((h, w), np.nan, np.float32),
                              np.zeros((h, w), np.float32), kept)
        return DepthStack(o["depth"], o["confidence"], kept)


def _reach_table(p: PairPlan, bank: BlurBank, points: int) -> np.ndarray:
    """Per first-level minimum ``b``: the bank intervals the later levels can reach on each
    side, ``(neg_lo, neg_hi, pos_lo, pos_hi)`` (empty: lo > hi).

    The later levels search between the first level's grid points ``b − 1`` and ``b + 1``
    (clamped to the grid); an interval of margin either side covers float32 rounding of the
    candidates.
    """
    var = bank.variances
    step = (p.beta - p.alpha) / points

    def interval(x: float, n: int) -> int:
        k = int(np.searchsorted(var[:n], x * x, side="right")) - 1
        return min(max(k, 0), n - 2)

    rows = []
    for b in range(points + 1):
        c_lo = p.alpha + step * max(b - 1, 0)
        c_hi = p.alpha + step * min(b + 1, points)
        neg, pos = (p.n_neg, -1), (p.n_pos, -1)
        tol = 1e-5 * abs(step)  # a candidate at 0 may round to either side
        if c_lo < tol:
            neg = (max(0, interval(max(-c_hi, 0.0), p.n_neg) - 1),
                   min(p.n_neg - 2, interval(max(-c_lo, 0.0), p.n_neg) + 1))
        if c_hi > -tol:
            pos = (max(0, interval(max(c_lo, 0.0), p.n_pos) - 1),
                   min(p.n_pos - 2, interval(max(c_hi, 0.0), p.n_pos) + 1))
        rows.append(neg + pos)
    return np.array(rows, np.int32).reshape(-1)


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
    preferred = STRIP_ROWS if is_cpu else height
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
