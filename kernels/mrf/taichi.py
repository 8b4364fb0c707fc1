"""The MRF optimisers of :mod:`kernels.mrf.reference` as Taichi kernels (CPU, CUDA or Vulkan).

One kernel runs a half-sweep: every pixel of one checkerboard colour computes its local energy
for each label in integers, exactly as :func:`kernels.mrf.reference.solve` does, and takes the
least one (ICM, ties to the smallest label) or draws from the integer heat bath with the same
counter-based random number (simulated annealing). The labels it returns are therefore identical
to the reference's, bit for bit, on every architecture.

``device``: ``None`` or ``"cpu"``, ``"cuda"``, ``"vulkan"``, or ``"gpu"`` (CUDA, then Vulkan).
(No ``from __future__ import annotations`` here: Taichi reads the kernels' annotations as types.)
"""

import functools
from typing import Any

import numpy as np

from kernels.mrf.reference import LabelModel, Schedule, SolveResult, energy, gibbs_weights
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
                   gibbs: ti.i32) -> ti.i32:
        h, w = labels.shape[0], labels.shape[1]
        levels = data.shape[2]
        last = table.shape[0] - 1
        changed = 0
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
                new = best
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
                            new, found = lab, 1
                if new != old:
                    changed += 1
                labels[y, x] = new
        return changed

    return half_sweep


def _device_array(ti: Any, a: np.ndarray) -> Any:
    """A Taichi ndarray holding ``a`` (at least one element per axis)."""
    a = np.ascontiguousarray(a, dtype=np.int32)
    if 0 in a.shape:
        a = np.zeros(tuple(max(s, 1) for s in a.shape), np.int32)
    out = ti.ndarray(dtype=ti.i32, shape=a.shape)
    out.from_numpy(a)
    return out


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
        half_sweep = _kernels()
        args = [_device_array(ti, a) for a in (model.data, model.pairwise, model.weight_x,
                                               model.weight_y)]
        lab = _device_array(ti, labels)
        table = _device_array(ti, gibbs_weights(model.levels))
        oy, ox = (int(v) for v in origin)
        energies = [energy(model, labels)] if trace else []
        sweeps = 0
        seed = schedule.seed & 0xFFFFFFFF
        for s, bucket in enumerate(schedule.buckets):
            for c in (0, 1):
                half_sweep(*args, lab, table, c, oy, ox, int(bucket), seed, 2 * s + c, 1)
            sweeps += 1
            if trace:
                energies.append(energy(model, lab.to_numpy()))
        for _ in range(schedule.quench):
            changed = sum(half_sweep(*args, lab, table, c, oy, ox, 1, seed, 0, 0)
                          for c in (0, 1))
            sweeps += 1
            if trace:
                energies.append(energy(model, lab.to_numpy()))
            if changed == 0:
                break
        out = lab.to_numpy()
    return SolveResult(out, sweeps, tuple(energies))


def describe(device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    ti = start_taichi(device, threads)
    return {"backend": "taichi", "device": taichi_info().get("arch"),
            "threads": threads, "versions": {"taichi": ".".join(map(str, ti.__version__))}}
