"""What every benchmark shares: rendered dumps and stores (made once, cached), machine facts.

- :func:`rendered_dump` renders a :class:`~pipeline.simulate.focus_stack.SimulationSpec` with
  ``dfd simulate`` into the cache directory (``DFD_CACHE_DIR/renders``), keyed by the spec, and
  reuses it while the spec is unchanged; :func:`rendered_store` ingests it once too.
- :func:`machine_info` says what the numbers were measured on, GPUs included (found by asking
  OpenCL, not assumed), and :func:`machine_line` puts it in one markdown line.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from kernels.runtime import cache_dir
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.store.ingest import ingest


def spec_key(spec: SimulationSpec) -> str:
    """A readable, unique name for a rendered spec."""
    digest = hashlib.sha256(json.dumps(asdict(spec), sort_keys=True).encode()).hexdigest()[:10]
    return f"{spec.scene}-{spec.texture}-{spec.width}x{spec.height}-{spec.frames}-{digest}"


def rendered_dump(spec: SimulationSpec, root: Path | None = None) -> Path:
    """The dump of ``spec`` (rendered on first use, then reused)."""
    out = (root or cache_dir("renders")) / spec_key(spec)
    if not (out / "ground_truth_depth.npy").exists():
        simulate(spec, out, overwrite=True, quiet=True)
    return out


def rendered_store(spec: SimulationSpec, root: Path | None = None,
                   tile: int = 512) -> tuple[Path, Path]:
    """``(dump, store)`` of ``spec``, both made once."""
    dump = rendered_dump(spec, root)
    store = dump.with_name(f"{dump.name}-t{tile}.zarr")
    if not store.exists():
        ingest(dump, store, tile=tile, quiet=True)
    return dump, store


def ground_truth(dump: Path, name: str = "depth") -> np.ndarray:
    return np.load(dump / f"ground_truth_{name}.npy").astype(np.float64)


def gpu_devices() -> list[str]:
    """The GPUs OpenCL can see here (an empty list on a CPU-only machine)."""
    try:
        import pyopencl as cl

        return [d.name.strip() for p in cl.get_platforms() for d in p.get_devices()
                if d.type & cl.device_type.GPU]
    except Exception:  # no OpenCL runtime at all: no GPU we could use either
        return []


def machine_info() -> dict[str, Any]:
    """CPU model, cores, memory, platform, load and GPUs of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f
                        if line.startswith("model name")), cpu)
    except OSError:
        pass
    info: dict[str, Any] = {"cpu": cpu, "logical_cores": os.cpu_count(),
                            "platform": platform.platform(),
                            "python": platform.python_version(), "load_average": load_average(),
                            "gpus": gpu_devices()}
    try:
        import psutil

        info["physical_cores"] = psutil.cpu_count(logical=False)
        info["memory_gib"] = round(psutil.virtual_memory().total / 2**30, 1)
    except ImportError:
        pass
    return info


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def machine_line(info: dict[str, Any]) -> str:
    """One markdown line: the CPU, cores, memory, GPUs and the load when measured."""
    gpus = ", ".join(info["gpus"]) if info.get("gpus") else "no GPU"
    return (f"{info['cpu']}, {info.get('physical_cores', '?')} cores "
            f"({info['logical_cores']} logical), {info.get('memory_gib', '?')} GiB, {gpus}; "
            f"{info['platform']}; load average {info.get('load_average')}")
