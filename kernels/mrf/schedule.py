"""The one schedule of the MRF optimisers, run over any backend's half-sweeps.

A schedule (:class:`Schedule`) is simulated annealing followed by a quench: one Gibbs sweep
(heat bath) per annealing temperature, then ICM sweeps at ``T = 0`` until one changes nothing.
ICM alone is a schedule without temperatures. Each sweep is two half-sweeps, one per
checkerboard colour: pixels of one colour do not touch each other, so each half-sweep updates
them all at once from the other colour's labels.

:func:`run_schedule` is the loop; a backend only provides :class:`HalfSweeps`: its labels on its
device, one half-sweep over them, and what the last half-sweeps changed. Every backend thus
runs the same sweeps in the same order, so their labels are identical wherever their
half-sweeps are (:mod:`kernels.mrf.reference` for the arithmetic).

**Energy.** Within a half-sweep no two updated pixels share an edge, so the change of the total
energy is exactly the sum, over the updated pixels, of their local energy at the new label
minus at the old one. Every backend sums these integers, so the energy after each sweep is
known exactly without a pass over the image: ``start + Σ ΔE``.

**Stopping on a converged energy** (``converge > 0``): annealing ends early, and the quench
begins, after a sweep (not the first) whose energy fell by less than ``converge`` nats per
pixel, or rose.
The sampler has then reached what the current temperature allows; the cooler sweeps left
would mostly re-draw the same labels. ``converge = 0`` runs every temperature.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

ENERGY_SCALE = 1 << 16  # integer quanta per nat
BUCKETS_PER_T = 16  # Gibbs energy buckets per temperature unit

IntArray = NDArray[np.int32]


def annealing_temperatures(t_start: float, t_end: float, sweeps: int) -> NDArray[np.float64]:
    """``T_s = T_0 (T_1/T_0)^{s/(n−1)}`` in nats."""
    if sweeps <= 0:
        return np.zeros(0)
    if sweeps == 1:
        return np.array([t_start])
    return t_start * (t_end / t_start) ** (np.arange(sweeps) / (sweeps - 1))


def annealing_buckets(t_start: float, t_end: float, sweeps: int) -> list[int]:
    """The integer bucket width of each temperature: ``T_s·ENERGY_SCALE/BUCKETS_PER_T``, ≥ 1."""
    t = annealing_temperatures(t_start, t_end, sweeps)
    return [max(1, int(round(v * ENERGY_SCALE / BUCKETS_PER_T))) for v in t]


@dataclass(frozen=True)
class Schedule:
    """Gibbs sweeps with energy ``buckets`` (quanta; one per sweep), then at most ``quench`` ICM
    sweeps, stopping when one changes nothing; ``converge`` (nats per pixel, 0: off) ends the
    annealing early (module docstring)."""

    buckets: tuple[int, ...]
    quench: int
    seed: int = 0
    converge: float = 0.0

    def with_seed(self, seed: int) -> Schedule:
        return Schedule(self.buckets, self.quench, seed, self.converge)


@dataclass(frozen=True)
class SolveResult:
    """Labels at the end, sweeps run, and (when asked) the energy after the start and each
    sweep, in quanta."""

    labels: IntArray
    sweeps: int
    energies: tuple[int, ...] = ()


class HalfSweeps(Protocol):
    """One backend's optimiser state: labels on its device and the half-sweep over them."""

    pixels: int

    def half_sweep(self, colour: int, bucket: int, counter: int, gibbs: bool) -> None:
        """Update the pixels of ``colour``: a heat-bath draw with energy ``bucket`` and random
        stream ``counter`` (``gibbs``), or the least local energy (ICM, ties to the smallest
        label)."""

    def changes(self) -> tuple[int, int]:
        """``(labels changed, energy change in quanta)`` since the last call."""

    def labels(self) -> IntArray:
        """The current labels, on the host."""


def run_schedule(sweeps: HalfSweeps, schedule: Schedule,
                 start_energy: int | None = None) -> SolveResult:
    """Run ``schedule`` on ``sweeps``. With ``start_energy`` (the energy of the starting labels)
    the result carries the energy after each sweep; ``converge`` needs no start energy."""
    energy = start_energy
    energies = [] if start_energy is None else [start_energy]
    watch = start_energy is not None or schedule.converge > 0
    floor = schedule.converge * ENERGY_SCALE * sweeps.pixels
    sweeps.changes()  # from here on
    done = 0
    for s, bucket in enumerate(schedule.buckets):
        for colour in (0, 1):
            sweeps.half_sweep(colour, bucket, 2 * s + colour, True)
        done += 1
        if watch:
            _, delta = sweeps.changes()
            if energy is not None:
                energy += delta
                energies.append(energy)
            if schedule.converge > 0 and s > 0 and -delta < floor:
                break
    if not watch:
        sweeps.changes()  # the quench counts its own changes
    for _ in range(schedule.quench):
        for colour in (0, 1):
            sweeps.half_sweep(colour, 1, 0, False)
        done += 1
        changed, delta = sweeps.changes()
        if energy is not None:
            energy += delta
            energies.append(energy)
        if changed == 0:
            break
    return SolveResult(sweeps.labels(), done, tuple(energies))
