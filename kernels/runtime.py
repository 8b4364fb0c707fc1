"""Process-wide set-up of the fast backends: Taichi and OpenCL start once, lazily, and cache.

- Compiled kernels are cached under one project-local directory (``DFD_CACHE_DIR``; ``make``
  sets it to the checkout's ``.cache``): Taichi's offline cache, PyOpenCL's binary cache and
  PoCL's kernel cache.
- ``threads`` caps CPU threads (Taichi ``cpu_max_num_threads``, PoCL ``POCL_CPU_MAX_CU_COUNT``,
  called ``POCL_MAX_PTHREAD_COUNT`` before PoCL 4), so several Dask workers never oversubscribe
  the cores. PoCL reads it when the process first uses OpenCL.
- A GPU asked for by name must exist: Taichi falls back to the CPU silently when CUDA or Vulkan
  is missing, so that fallback is detected and reported instead.
- One Taichi runtime per process: a second request for another arch is an error, not a reset.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import threading
from pathlib import Path
from typing import Any

TAICHI_ARCHES = ("cpu", "cuda", "vulkan")
_taichi_lock = threading.RLock()
_taichi_state: dict[str, Any] = {}


class BackendUnavailable(RuntimeError):
    """A backend (or a device of it) that cannot run on this machine."""


def cache_dir(kind: str) -> Path:
    """``DFD_CACHE_DIR/kind`` (the Makefile sets it to the checkout's ``.cache``); otherwise
    ``$XDG_CACHE_HOME/dfd/kind``, by default ``~/.cache/dfd/kind``."""
    default = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "dfd"
    root = Path(os.environ.get("DFD_CACHE_DIR") or default)
    path = root / kind
    path.mkdir(parents=True, exist_ok=True)
    return path


def taichi_lock() -> threading.RLock:
    """Taichi is not thread-safe: every kernel launch in a process goes through this lock."""
    return _taichi_lock


def init_taichi(arch: str = "cpu", threads: int | None = None) -> Any:
    """Import and initialise Taichi once for this process; returns the ``taichi`` module."""
    if arch not in TAICHI_ARCHES:
        raise BackendUnavailable(f"taichi arch must be one of {', '.join(TAICHI_ARCHES)}")
    with _taichi_lock:
        if _taichi_state:
            if _taichi_state["arch"] != arch:
                raise BackendUnavailable(
                    f"taichi already runs on {_taichi_state['arch']} in this process; "
                    f"one process cannot also use {arch}")
            return _taichi_state["ti"]
        os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
        try:
            import taichi as ti
        except ImportError as e:
            raise BackendUnavailable(f"taichi is not installed ({e}); pip install taichi") from e
        kwargs: dict[str, Any] = dict(
            arch=getattr(ti, arch), default_fp=ti.f32, offline_cache=True,
            offline_cache_file_path=str(cache_dir("taichi")),
            # a GPU arch that falls back is reported below; its warnings would only add lines
            log_level=ti.WARN if arch == "cpu" else ti.ERROR,
        )
        if threads:
            kwargs["cpu_max_num_threads"] = int(threads)
        with contextlib.redirect_stdout(io.StringIO()):
            ti.init(**kwargs)
        actual = str(ti.lang.impl.current_cfg().arch).split(".")[-1]
        if arch != "cpu" and actual != arch:
            ti.reset()
            raise BackendUnavailable(f"taichi could not start on {arch} (it fell back to "
                                     f"{actual}); is the GPU driver present?")
        ti.set_logging_level(ti.WARN)
        _taichi_state.update(ti=ti, arch=arch, threads=threads)
        return ti


def taichi_arches(device: str | None) -> tuple[str, ...]:
    """The Taichi arches a ``device`` asks for, in order: ``cpu`` (default), ``cuda``,
    ``vulkan``, or ``gpu`` (CUDA, then Vulkan)."""
    if device in (None, "cpu"):
        return ("cpu",)
    if device == "gpu":
        return ("cuda", "vulkan")
    if device in TAICHI_ARCHES:
        return (device,)
    raise BackendUnavailable(f"taichi device must be cpu, cuda, vulkan or gpu, got {device!r}")


def start_taichi(device: str | None = None, threads: int | None = None) -> Any:
    """Taichi on the first arch of :func:`taichi_arches` that starts; the ``taichi`` module.

    Every Taichi kernel module starts Taichi through here, so every one accepts the same
    device names.
    """
    errors = []
    for arch in taichi_arches(device):
        try:
            return init_taichi(arch, threads)
        except BackendUnavailable as e:
            errors.append(str(e))
    raise BackendUnavailable("; ".join(errors))


def taichi_info() -> dict[str, Any]:
    return {k: v for k, v in _taichi_state.items() if k != "ti"}


def _configure_pocl(threads: int | None) -> None:
    os.environ.setdefault("POCL_CACHE_DIR", str(cache_dir("pocl")))
    if threads:
        # PoCL >= 4 reads POCL_CPU_MAX_CU_COUNT; the 3.0 wheel pinned here POCL_MAX_PTHREAD_COUNT
        os.environ["POCL_CPU_MAX_CU_COUNT"] = str(int(threads))
        os.environ["POCL_MAX_PTHREAD_COUNT"] = str(int(threads))


@functools.cache
def opencl_context(device: str | None = None, threads: int | None = None) -> tuple[Any, Any]:
    """``(context, queue)`` for the chosen OpenCL device, created once per process.

    ``device``: ``None`` or ``"cpu"`` for PoCL on the CPU; ``"gpu"`` for the GPU with the most
    memory; ``"P:D"`` for platform ``P`` device ``D``; anything else matches a device name.
    ``DFD_OPENCL_DEVICE`` overrides ``None``.
    """
    _configure_pocl(threads)
    try:
        import pyopencl as cl
    except ImportError as e:
        raise BackendUnavailable(f"pyopencl is not installed ({e}); "
                                 "pip install 'pyopencl[pocl]'") from e
    device = device or os.environ.get("DFD_OPENCL_DEVICE") or "cpu"
    try:
        devices = [(p, d) for p in cl.get_platforms() for d in p.get_devices()]
    except cl.Error as e:
        raise BackendUnavailable(f"No OpenCL device available ({e})") from e
    if not devices:
        raise BackendUnavailable("No OpenCL device available (no platform lists a device)")
    chosen = _pick_device(cl, devices, device)
    ctx = cl.Context([chosen])
    return ctx, cl.CommandQueue(ctx)


def _pick_device(cl: Any, devices: list[tuple[Any, Any]], spec: str) -> Any:
    if ":" in spec and all(part.isdigit() for part in spec.split(":")):
        p, d = (int(x) for x in spec.split(":"))
        platforms = sorted({id(pl): pl for pl, _ in devices}.values(),
                           key=lambda pl: [q for q, _ in devices].index(pl))
        try:
            return platforms[p].get_devices()[d]
        except IndexError:
            raise BackendUnavailable(f"no OpenCL device {spec}") from None
    if spec in ("cpu", "gpu"):
        kind = cl.device_type.CPU if spec == "cpu" else cl.device_type.GPU
        matching = [d for _, d in devices if d.type & kind]
        if not matching:
            raise BackendUnavailable(f"No OpenCL {spec.upper()} device available")
        return max(matching, key=lambda d: d.global_mem_size)
    matching = [d for _, d in devices if spec.lower() in d.name.lower()]
    if not matching:
        names = ", ".join(d.name for _, d in devices)
        raise BackendUnavailable(f"no OpenCL device matches {spec!r} (have: {names})")
    return matching[0]


@functools.cache
def opencl_program(context: Any, source: str, options: tuple[str, ...] = ()) -> Any:
    """A built program, cached per context, source and build options."""
    import pyopencl as cl

    return cl.Program(context, source).build(options=list(options),
                                             cache_dir=str(cache_dir("pyopencl")))
