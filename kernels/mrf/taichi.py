"""The MRF half-sweep of :mod:`kernels.mrf.reference` as a Taichi kernel (CPU, CUDA or Vulkan).

One kernel runs a half-sweep: every pixel of one checkerboard colour computes its local energy
for each label in integers, exactly as :class:`kernels.mrf.reference.ReferenceSweeps` does, and
takes the least one (ICM, ties to the smallest label) or draws from the integer heat bath with
the same counter-based random number (simulated annealing). The schedule is
:func:`kernels.mrf.schedule.run_schedule`'s, so the labels are identical to the reference's, bit
for bit, on every architecture.

``device``: ``None`` or ``"cpu"``, ``"cuda"``, ``"vulkan"``, or ``"gpu"`` (CUDA, then Vulkan).
(No ``from __future__ import annotations`` here: Taichi reads the kernels' annotations as types.)
"""

import functools
from typing import Any

import numpy as np

from kernels.mrf.reference import LabelModel, energy, gibbs_weights
from kernels.mrf.schedule import Schedule, SolveResult, run_schedule
from kernels.runtime import start_taichi, taichi_info, taichi_lock


@functools.cache
def _kernels() -> Any:
    """The kernels, defined once Taichi has started (their types need the module)."""
    import taichi as ti

    i32nd2 = ti.types.ndarray(dtype=ti.i32, ndim=2)

    @ti.func
    def mix32(v):
        v ^= v >> 16
        v *= ti.u32(0x7FEB352D)
        v ^= v >> 15
        v *= ti.u32(0x846CA68B)
        v ^= v >> 16
        return v

    @ti.func
    def local_energy(data: ti.template(), pairwise: ti.template(), y, x, lab, n0, n1, n2, n3,
                     w0, w1, w2, w3):
        return (data[y, x, lab] + pairwise[n0, lab] * w0 + pairwise[n1, lab] * w1
                + pairwise[n2, lab] * w2 + pairwise[n3, lab] * w3)

    @ti.kernel
    def half_sweep(data: ti.types.ndarray(dtype=ti.i32, ndim=3), pairwise: i32nd2,
                   wx: i32nd2, wy: i32nd2, labels: i32nd2,
                   table: ti.types.ndarray(dtype=ti.i32, ndim=1), colour: ti.i32,
                   oy: ti.i32, ox: ti.i32, bucket: ti.i32, seed: ti.u32, counter: ti.u32,
                   gibbs: ti.i32, totals: ti.types.ndarray(dtype=ti.i64, ndim=1)):
        h, w = labels.shape[0], labels.shape[1]
        levels = data.shape[2]
        last = table.shape[0] - 1
        for y, x in ti.ndrange(h, w):
            if (y + oy + x + ox) % 2 == colour:
                old = labels[y, x]
                # neighbours left, right, up, down; a missing one is the pixel itself, weight 0
                n0, n1, n2, n3 = old, old, old, old
                w0, w1, w2, w3 = 0, 0, 0, 0
                if x > 0:
                    n0, w0 = labels[y, x - 1], wx[y, x - 1]
                if x < w - 1:
                    n1, w1 = labels[y, x + 1], wx[y, x]
                if y > 0:
                    n2, w2 = labels[y - 1, x], wy[y - 1, x]
                if y < h - 1:
                    n3, w3 = labels[y + 1, x], wy[y, x]
                best, best_e = 0, 2147483647
                for lab in range(levels):
                    e = local_energy(data, pairwise, y, x, lab, n0, n1, n2, n3, w0, w1, w2, w3)
                    if e < best_e:
                        best, best_e = lab, e
                new, new_e = best, best_e
                if gibbs != 0:
                    total = 0
                    for lab in range(levels):
                        e = local_energy(data, pairwise, y, x, lab, n0, n1, n2, n3,
                                         w0, w1, w2, w3)
                        total += table[ti.min((e - best_e) // bucket, last)]
                    r = mix32(seed ^ ti.u32(0x9E3779B9))
                    r = mix32(r ^ counter)
                    r = mix32(r ^ ti.cast(y + oy, ti.u32))
                    r = mix32(r ^ ti.cast(x + ox, ti.u32))
                    target = ti.cast(((r >> 16) * ti.cast(total, ti.u32)) >> 16, ti.i32)
                    acc, found = 0, 0
                    for lab in range(levels):
                        e = local_energy(data, pairwise, y, x, lab, n0, n1, n2, n3,
                                         w0, w1, w2, w3)
                        acc += table[ti.min((e - best_e) // bucket, last)]
                        if found == 0 and acc > target:
                            new, new_e, found = lab, e, 1
                old_e = local_energy(data, pairwise, y, x, old, n0, n1, n2, n3, w0, w1, w2, w3)
                if new != old:
                    totals[0] += 1
                    totals[1] += ti.cast(new_e - old_e, ti.i64)
                labels[y, x] = new

    return half_sweep


def _device_array(ti: Any, a: np.ndarray) -> Any:
    """A Taichi ndarray holding ``a`` (at least one element per axis)."""
    a = np.ascontiguousarray(a, dtype=np.int32)
    if 0 in a.shape:
        a = np.zeros(tuple(max(s, 1) for s in a.shape), np.int32)
    out = ti.ndarray(dtype=ti.i32, shape=a.shape)
    out.from_numpy(a)
    return out


class TaichiSweeps:
    """:class:`kernels.mrf.schedule.HalfSweeps` on Taichi ndarrays (labels stay on the device
    until :meth:`labels`); the kernel adds the changed labels and the energy change up in a
    two-element ``i64`` array. Runs under :func:`kernels.runtime.taichi_lock`."""

    def __init__(self, ti: Any, model: LabelModel, labels: np.ndarray, seed: int,
                 origin: tuple[int, int]) -> None:
        self.ti, self.kernel = ti, _kernels()
        self.pixels = model.shape[0] * model.shape[1]
        self.args = [_device_array(ti, a) for a in (model.data, model.pairwise, model.weight_x,
                                                    model.weight_y)]
        self.lab = _device_array(ti, labels)
        self.table = _device_array(ti, gibbs_weights(model.levels))
        self.totals = ti.ndarray(dtype=ti.i64, shape=(2,))
        self.totals.fill(0)
        self.origin = tuple(int(v) for v in origin)
        self.seed = seed & 0xFFFFFFFF

    def half_sweep(self, colour: int, bucket: int, counter: int, gibbs: bool) -> None:
        oy, ox = self.origin
        self.kernel(*self.args, self.lab, self.table, colour, oy, ox, int(bucket), self.seed,
                    counter, int(gibbs), self.totals)

    def changes(self) -> tuple[int, int]:
        changed, delta = (int(v) for v in self.totals.to_numpy())
        self.totals.fill(0)
        return changed, delta

    def labels(self) -> np.ndarray:
        return self.lab.to_numpy()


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
    """:func:`kernels.mrf.reference.solve` on Taichi: the same schedule, the same labels."""
    ti = start_taichi(device, threads)
    with taichi_lock():
        sweeps = TaichiSweeps(ti, model, labels, schedule.seed, origin)
        return run_schedule(sweeps, schedule, energy(model, labels) if trace else None)


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    ti = start_taichi(device, threads)
    return {"backend": "taichi", "device": taichi_info().get("arch"),
            "threads": threads, "versions": {"taichi": ".".join(map(str, ti.__version__))}}
