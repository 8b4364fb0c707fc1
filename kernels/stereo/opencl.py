"""The integer part of :mod:`kernels.stereo.reference` in OpenCL (PyOpenCL; PoCL on the CPU).

``stereo.cl`` holds the window weights (one work-item per pixel), the cost volume (one
work-item per pixel, sixteen labels per vector load from side views padded with their edge
columns), the SGM paths (one work-item per path line, or per eight columns for the vertical
paths, the previous label row in private 16-bit vectors) and the winners (one work-item per
row). The cost and aggregated
volumes stay on the device; only the winners come back. Integer arithmetic throughout, so the
results equal the reference's bit for bit on any device.

Device: ``None``/``"cpu"`` (PoCL), ``"gpu"``, ``"P:D"`` or part of a device name
(:func:`kernels.runtime.opencl_context`). ``threads`` caps PoCL's CPU threads.
"""

from __future__ import annotations

import functools
import threading
from pathlib import Path
from typing import Any

import numpy as np

from kernels.runtime import opencl_context, opencl_program
from kernels.stereo.reference import (
    COST_MAX,
    LEVELS,
    WINNER_ARRAYS,
    StereoMatch,
    StereoParams,
    check_views,
    weight_table,
)

SOURCE = Path(__file__).with_name("stereo.cl")
_launch_lock = threading.Lock()  # kernel objects hold their arguments: calls take turns
PATH_LS = 4  # path lines per work-group (small: a CPU spreads the groups over its cores)
COLS = 8  # columns per work-item of the vertical paths


@functools.cache
def _source() -> str:
    return SOURCE.read_text()


@functools.cache
def _kernel(program: Any, name: str) -> Any:
    import pyopencl as cl

    return cl.Kernel(program, name)


def label_stride(labels: int) -> int:
    """Labels per pixel in the device volumes: ``labels`` rounded up to whole 16-lane vectors."""
    return 16 * -(-labels // 16)


def _program(ctx: Any, labels: int) -> Any:
    options = (f"-DNDISP={labels}", f"-DNS={label_stride(labels)}", f"-DLEVELS={LEVELS}",
               f"-DCOST_MAX={COST_MAX}", f"-DCOLS={COLS}")
    return opencl_program(ctx, _source(), options)


def _round_up(n: int, m: int) -> int:
    return m * -(-n // m)


def _buffer(ctx: Any, a: np.ndarray, dtype: type = np.int32) -> Any:
    import pyopencl as cl

    return cl.Buffer(ctx, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                     hostbuf=np.ascontiguousarray(a, dtype))


_scratch_buffers: dict[tuple[int, str], Any] = {}


def _scratch(ctx: Any, name: str, size: int) -> Any:
    """A device buffer of at least ``size`` bytes, kept for the next call: a fresh buffer of
    the volumes' size costs more in first-touch page faults than the kernels that fill it."""
    import pyopencl as cl

    key = (id(ctx), name)
    buf = _scratch_buffers.get(key)
    if buf is None or buf.size < size:
        buf = _scratch_buffers[key] = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, size=size)
    return buf


def _cost_on_device(ctx: Any, queue: Any, program: Any, left: np.ndarray, center: np.ndarray,
                    right: np.ndarray, disparity_range: tuple[int, int],
                    params: StereoParams) -> tuple[Any, Any]:
    """The cost volume in a device buffer, and the centre view's buffer."""

    h, w = check_views(left, center, right, disparity_range)
    labels = int(disparity_range[1]) - int(disparity_range[0]) + 1
    stride = label_stride(labels)
    d_lo, d_hi = int(disparity_range[0]), int(disparity_range[0]) + stride - 1
    pad = max(abs(d_lo), abs(d_hi)) + 16
    side = [np.pad(np.asarray(a, np.uint16), ((0, 0), (pad, pad)), mode="edge")
            for a in (left, right)]
    center_buf = _buffer(ctx, center)
    weights = _scratch(ctx, "weights", h * w * 9 * 4)
    recip = _scratch(ctx, "recip", h * w * 4)
    _kernel(program, "block_weights")(queue, (w, h), None, center_buf,
                                      _buffer(ctx, weight_table(params)), np.int32(h),
                                      np.int32(w), weights, recip)
    cost = _scratch(ctx, "cost", h * w * stride * 2)
    _kernel(program, "cost_volume")(queue, (w, h), None, _buffer(ctx, side[0], np.uint16),
                                    center_buf, _buffer(ctx, side[1], np.uint16), weights,
                                    recip,
                                    np.int32(h), np.int32(w), np.int32(w + 2 * pad),
                                    np.int32(pad), np.int32(d_lo), cost)
    return cost, center_buf


def cost_volume(left: np.ndarray, center: np.ndarray, right: np.ndarray,
                disparity_range: tuple[int, int], params: StereoParams, *,
                device: str | None = None, threads: int | None = None) -> np.ndarray:
    """:func:`kernels.stereo.reference.cost_volume` on an OpenCL device."""
    import pyopencl as cl

    with _launch_lock:
        ctx, queue = opencl_context(device, threads)
        h, w = np.shape(center)
        labels = int(disparity_range[1]) - int(disparity_range[0]) + 1
        program = _program(ctx, labels)
        cost, _ = _cost_on_device(ctx, queue, program, left, center, right, disparity_range,
                                  params)
        out = np.empty((h, w, label_stride(labels)), np.int16)
        cl.enqueue_copy(queue, out, cost)
        return np.ascontiguousarray(out[..., :labels])


def path_lines(h: int, w: int, direction: tuple[int, int]) -> int:
    """How many path lines of direction ``(dy, dx)`` cover an ``h × w`` image."""
    dy, dx = direction
    if dx == 0:
        return w
    if dy == 0:
        return h
    return h + w - 1


def match(left: np.ndarray, center: np.ndarray, right: np.ndarray,
          disparity_range: tuple[int, int], params: StereoParams, *,
          device: str | None = None, threads: int | None = None) -> StereoMatch:
    """:func:`kernels.stereo.reference.match` on an OpenCL device."""
    import pyopencl as cl

    with _launch_lock:
        ctx, queue = opencl_context(device, threads)
        h, w = check_views(left, center, right, disparity_range)
        d_min = int(disparity_range[0])
        labels = int(disparity_range[1]) - d_min + 1
        program = _program(ctx, labels)
        cost, center_buf = _cost_on_device(ctx, queue, program, left, center, right,
                                           disparity_range, params)
        size = h * w * label_stride(labels) * 2
        total = _scratch(ctx, "total", size)
        cl.enqueue_fill_buffer(queue, total, np.uint16(0), 0, size)
        for dy, dx in params.directions:
            if dx == 0:
                groups = -(-w // COLS)
                _kernel(program, "sgm_vertical")(
                    queue, (_round_up(groups, PATH_LS),), (PATH_LS,), cost, center_buf, total,
                    *(np.int32(v) for v in (h, w, dy, params.p1, params.p2, params.p2_edge)))
            else:
                n = path_lines(h, w, (dy, dx))
                _kernel(program, "sgm_path")(
                    queue, (_round_up(n, PATH_LS),), (PATH_LS,), cost, center_buf, total,
                    *(np.int32(v) for v in (h, w, dy, dx, n, params.p1, params.p2,
                                            params.p2_edge)))
        outs = {k: _scratch(ctx, k, h * w * 4) for k in WINNER_ARRAYS}
        kpad = max(abs(d_min), abs(d_min + label_stride(labels) - 1)) + 16
        keys = [_scratch(ctx, f"keys_{side}", h * (w + 2 * kpad) * 4) for side in "lr"]
        _kernel(program, "winners")(queue, (_round_up(h, PATH_LS),), (PATH_LS,), total,
                                    np.int32(h), np.int32(w), np.int32(d_min), np.int32(kpad),
                                    *keys, *outs.values())
        host = {}
        for k, buf in outs.items():
            host[k] = np.empty((h, w), np.int32)
            cl.enqueue_copy(queue, host[k], buf)
        queue.finish()
        return StereoMatch(d_min, labels, **host)


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    import pyopencl as cl

    ctx, _ = opencl_context(device, threads)
    dev = ctx.devices[0]
    return {"backend": "opencl", "device": dev.name.strip(), "threads": threads,
            "platform": dev.platform.name, "versions": {"pyopencl": cl.VERSION_TEXT}}
