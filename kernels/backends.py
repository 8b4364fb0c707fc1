"""The backend registry: one place that turns a :class:`BackendSpec` into a backend.

A backend is a name (``numpy``, ``taichi``, ``opencl``), optionally a device and a CPU thread
cap: a :class:`BackendSpec`, parsed once by the pipeline and handed to every kernel call.
Each operation (``search_stack``, …) is a function in one module per backend, listed in
``OPERATIONS``; modules are imported lazily, so a missing package only matters when its backend
is asked for, and the error then says what to install. Every backend's operation takes the same
arguments as the NumPy reference and must return the same answer within the tolerances the
parity tests state.

Device and thread settings reach a module through keyword arguments ``device=`` and
``threads=``; process-wide start-up (Taichi, OpenCL contexts, caches) lives in
:mod:`kernels.runtime`.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from kernels.runtime import BackendUnavailable

BACKENDS = ("numpy", "taichi", "opencl")

# operation -> backend -> "module:function"
OPERATIONS: dict[str, dict[str, str]] = {
    "search_stack": {
        "numpy": "kernels.geometric.reference:search_stack",
        "taichi": "kernels.geometric.taichi:search_stack",
        "opencl": "kernels.geometric.opencl:search_stack",
    },
    "mrf_solve": {
        "numpy": "kernels.mrf.reference:solve",
        "taichi": "kernels.mrf.taichi:solve",
        "opencl": "kernels.mrf.opencl:solve",
    },
    "stereo_cost_volume": {
        "numpy": "kernels.stereo.reference:cost_volume",
        "taichi": "kernels.stereo.taichi:cost_volume",
        "opencl": "kernels.stereo.opencl:cost_volume",
    },
    "stereo_match": {
        "numpy": "kernels.stereo.reference:match",
        "taichi": "kernels.stereo.taichi:match",
        "opencl": "kernels.stereo.opencl:match",
    },
    "defocus_map": {
        "numpy": "kernels.defocus_map.reference:defocus_map",
        "taichi": "kernels.defocus_map.taichi:defocus_map",
        "opencl": "kernels.defocus_map.opencl:defocus_map",
    },
    "fit_stripes": {
        "numpy": "kernels.structured_light.reference:fit_stripes",
        "taichi": "kernels.structured_light.taichi:fit_stripes",
        "opencl": "kernels.structured_light.opencl:fit_stripes",
    },
}

# What ``auto`` resolves to, fastest first (measured by ``dfd bench``, benchmarks/RESULTS.md).
AUTO_ORDER = ("opencl", "taichi", "numpy")


# Backends whose launches take turns within a process (Taichi is not thread-safe; OpenCL
# kernel objects hold their arguments): worker threads of one process share their cores.
SERIALISED = frozenset({"taichi", "opencl"})


@dataclass(frozen=True)
class BackendSpec:
    """Which backend runs a kernel: a name (or ``auto``), a device, and a CPU thread cap.

    ``device``: ``None`` is the backend's default (the CPU); OpenCL takes ``cpu``, ``gpu``,
    ``P:D`` or part of a device name, Taichi ``cpu``, ``cuda``, ``vulkan`` or ``gpu``; NumPy
    only the CPU. A device asked for and missing is :class:`BackendUnavailable`, never a
    fallback.
    """

    name: str = "auto"
    device: str | None = None
    threads: int | None = None

    def with_threads(self, threads: int | None) -> BackendSpec:
        return replace(self, threads=threads)


class Backend:
    """A backend bound to a device and thread cap; operations are looked up lazily."""

    def __init__(self, spec: BackendSpec) -> None:
        self.spec = spec
        self.name, self.threads, self.device = spec.name, spec.threads, spec.device

    @property
    def serialised(self) -> bool:
        """Whether calls from several threads of one process run one after another."""
        return self.name in SERIALISED

    def operation(self, op: str) -> Callable[..., Any]:
        table = OPERATIONS.get(op)
        if table is None:
            raise BackendUnavailable(f"unknown operation {op!r}")
        if self.name not in table:
            raise BackendUnavailable(f"backend {self.name!r} has no {op}")
        fn = _load(table[self.name])
        if self.name == "numpy":
            return fn
        return functools.partial(fn, device=self.device, threads=self.threads)

    def __getattr__(self, op: str) -> Callable[..., Any]:
        if op.startswith("_"):
            raise AttributeError(op)
        return self.operation(op)

    def describe(self) -> dict[str, Any]:
        table = next(t for t in OPERATIONS.values() if self.name in t)
        module = importlib.import_module(table[self.name].split(":")[0])
        describe = getattr(module, "describe", None)
        if describe is None:
            import numpy as np
            import scipy

            return {"backend": self.name, "device": "cpu",
                    "versions": {"numpy": np.__version__, "scipy": scipy.__version__}}
        return describe(device=self.device, threads=self.threads)


@functools.cache
def _load(target: str) -> Callable[..., Any]:
    module_name, func = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise BackendUnavailable(f"{module_name} cannot be imported ({e})") from e
    return getattr(module, func)


CPU_DEVICES = (None, "cpu")


@functools.cache
def get_backend(spec: BackendSpec) -> Backend:
    """The backend ``spec`` names, cached per process.

    ``auto`` is the first of :data:`AUTO_ORDER` that starts on ``spec.device`` (NumPy only
    when the device is the CPU); the backend returned carries the concrete name, so stores
    record what ran.
    """
    if spec.name == "auto":
        errors = []
        for candidate in AUTO_ORDER:
            if candidate == "numpy" and spec.device not in CPU_DEVICES:
                errors.append(f"numpy: runs on the CPU only, not on {spec.device!r}")
                continue
            try:
                backend = get_backend(replace(spec, name=candidate))
                backend.describe()
                return backend
            except (BackendUnavailable, ImportError) as e:
                errors.append(f"{candidate}: {e}")
        where = "" if spec.device in CPU_DEVICES else f" on device {spec.device!r}"
        raise BackendUnavailable(f"no backend starts here{where}: " + "; ".join(errors))
    if spec.name not in BACKENDS:
        raise BackendUnavailable(f"unknown backend {spec.name!r} (known: auto, "
                                 f"{', '.join(BACKENDS)})")
    if spec.name == "numpy" and spec.device not in CPU_DEVICES:
        raise BackendUnavailable(f"the numpy backend runs on the CPU only, not on device "
                                 f"{spec.device!r}")
    return Backend(spec)


def available_backends() -> dict[str, dict[str, Any] | str]:
    """Each known backend's description, or why it cannot start here."""
    out: dict[str, dict[str, Any] | str] = {}
    for name in BACKENDS:
        try:
            out[name] = get_backend(BackendSpec(name)).describe()
        except (BackendUnavailable, ImportError) as e:
            out[name] = f"unavailable: {e}"
    return out
