"""Per-pixel compute: arrays and parameters in, arrays out. No I/O, no Dask, no config files.

Backends are chosen by name in one place, :func:`kernels.backends.get_backend`.
"""

from kernels.backends import (
    BACKENDS,
    BackendSpec,
    BackendUnavailable,
    available_backends,
    get_backend,
)

__all__ = ["BACKENDS", "BackendSpec", "BackendUnavailable", "available_backends", "get_backend"]
