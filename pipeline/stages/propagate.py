"""``dfd propagate STORE``: fill pixels without depth from confident ones (issue 18, item 4).

Reads ``depth`` and ``confidence`` (any method's) and a guide image: ``aif`` when ``dfd aif``
ran on the same grid, else the per-pixel sharpest frame of the depth's input
(:func:`kernels.aif.fuse_argmax`). Writes ``depth_propagated`` and ``confidence_propagated``
(:func:`kernels.propagation.propagate_depth`, ``[propagation]`` in the config): the known
depths unchanged, the filled ones with a confidence of their own. ``depth`` stays as it was,
so ``dfd eval --array depth_propagated`` compares the two. Whole images in memory.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from kernels.aif import fuse_argmax
from kernels.propagation import propagate_depth
from pipeline import __version__
from pipeline.config import PipelineConfig
from pipeline.errors import InputError
from pipeline.methods.base import intensity_scale
from pipeline.store.layout import (
    OutputSpec,
    StagedOutputs,
    open_store,
    require_array,
    writing,
)


def guide_image(group: Any, shape: tuple[int, int]) -> tuple[np.ndarray, str]:
    """A grey guide in ``[0, 1]`` on the depth's grid, and where it came from."""
    depth_attrs = group["depth"].attrs.get("dfd", {})
    if "aif" in group and tuple(group["aif"].shape[:2]) == shape and (
            group["aif"].attrs.get("dfd", {}).get("input") == depth_attrs.get("input")):
        aif = np.asarray(group["aif"][...])
        grey = aif.astype(np.float32) * np.float32(intensity_scale(aif.dtype))
        return (grey.mean(axis=-1) if grey.ndim == 3 else grey), "aif"
    source = depth_attrs.get("input", "frames")
    if source not in group or tuple(group[source].shape[1:]) != shape:
        raise InputError("depth", "no all-in-focus image or frames on the depth's grid to "
                                  "guide the propagation; run `dfd aif` first")
    raw = np.asarray(group[source][...])
    fused, _ = fuse_argmax(raw.astype(np.float32) * np.float32(intensity_scale(raw.dtype)))
    return fused, f"sharpest frame of {source}"


def run_propagate(store: str | Path, config: PipelineConfig) -> dict[str, Any]:
    """Write ``depth_propagated`` and ``confidence_propagated`` into ``store``."""
    store = Path(store)
    open_store(store)
    with writing(store, "dfd propagate"):
        return _run_propagate(store, config)


def _run_propagate(store: Path, config: PipelineConfig) -> dict[str, Any]:
    group = open_store(store)
    depth_array = require_array(group, "depth")
    depth = np.asarray(depth_array[...], np.float32)
    confidence = np.asarray(require_array(group, "confidence")[...], np.float32)
    params = config.propagation.params()
    start = time.perf_counter()
    guide, guide_from = guide_image(group, depth.shape)
    try:
        result = propagate_depth(depth, confidence, guide, params)
    except ValueError as e:
        raise InputError("propagation", str(e)) from None
    chunk = int(depth_array.chunks[-1])
    outputs = [OutputSpec("depth_propagated", depth.shape),
               OutputSpec("confidence_propagated", depth.shape, fill_value=0.0)]
    staged = StagedOutputs(store, "propagate", outputs, chunk, {"stage": "propagate"},
                           resume=False)
    staged.write("depth_propagated", (Ellipsis,), result.depth)
    staged.write("confidence_propagated", (Ellipsis,), result.confidence)
    staged.mark_done((0, 0))
    source = dict(depth_array.attrs.get("dfd", {}))
    filled = float(result.filled.mean())
    provenance = {
        "stage": "propagate", "version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "parameters": asdict(params), "guide": guide_from, "filled_fraction": filled,
        "depth_method": source.get("method"), "depth_generation": source.get("generation"),
        "input": source.get("input", "frames"),
        "crop": source.get("crop", [0, 0]),
    }
    staged.finalize(1, provenance)
    return {"store": str(store), "method": params.method, "guide": guide_from,
            "valid_before": float(np.isfinite(depth).mean()),
            "valid_after": float(np.isfinite(result.depth).mean()), "filled": filled,
            "seconds": time.perf_counter() - start}
