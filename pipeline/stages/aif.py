"""``dfd aif STORE [--method sr|pick|argmax]``: the all-in-focus image of a stack.

Reads ``registered`` (and ``registered_color``) when ``dfd register`` ran, else ``frames`` (and
``color``), like ``dfd depth``. Writes ``aif`` ``(H, W)``, or ``(H, W, 3)`` for colour stacks,
in the frames' dtype; ``pick`` and ``argmax`` also write ``aif_index`` ``(H, W)`` float32, the
frame each pixel came from. Methods (:mod:`kernels.aif`):

- ``sr`` (default): DWT with sparse-representation max-activity fusion of the detail bands and
  block sharpness for the low band (seed 004);
- ``pick``: each pixel from the frame at its depth-from-focus index, blended at seams;
- ``argmax``: the plain per-pixel pick of the frame with the largest Laplacian energy.

The output goes through ``_staging/aif-<generation>`` and is published in one step when
complete (an ``aif_index`` from an earlier ``pick`` or ``argmax`` run is dropped with it). The
stage works on the whole stack in memory (float32 luminance, colour, and their wavelet
coefficients), not tile by tile.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from kernels.aif import fuse_argmax, fuse_pick, fuse_sparse
from kernels.focus import depth_from_focus
from kernels.noise import stack_noise_sigma
from pipeline import __version__
from pipeline.config import PipelineConfig
from pipeline.config.sections import AifConfig
from pipeline.errors import InputError
from pipeline.methods.base import StackContext, intensity_scale
from pipeline.progress import Progress
from pipeline.stages.depth import input_array, input_provenance
from pipeline.store.layout import (
    OutputSpec,
    StagedOutputs,
    open_store,
    stack_manifest,
    store_array,
    writing,
)
from pipeline.store.manifest import FocusSweep

METHODS = AifConfig.METHODS


def focus_index(lum: np.ndarray, manifest: FocusSweep, config: PipelineConfig) -> np.ndarray:
    """The depth-from-focus frame index of every pixel (also where its confidence is low)."""
    peak = depth_from_focus(lum, manifest.focus_positions(), config.dff.params(),
                            stack_noise_sigma(lum))
    return peak.index.astype(np.float32)


def run_aif(store: str | Path, config: PipelineConfig, method: str | None = None,
            quiet: bool = False) -> dict[str, Any]:
    """Fuse the stack of ``store`` into ``aif`` by ``method`` (default ``aif.method``)."""
    method = method or config.aif.method
    if method not in METHODS:
        raise InputError("--method", f"unknown all-in-focus method {method!r} "
                                     f"(known: {', '.join(METHODS)})")
    store = Path(store)
    open_store(store)
    with writing(store, "dfd aif"):
        return _run_aif(store, config, method, quiet)


def _run_aif(store: Path, config: PipelineConfig, method: str, quiet: bool) -> dict[str, Any]:
    group = open_store(store)
    params, blend = config.aif.params(), config.aif.blend_sigma
    source = input_array(group, config.aif.input or config.depth.input)
    color_name = {"registered": "registered_color", "frames": "color"}[source]
    frames = group[source]
    progress = Progress("aif", 2, "steps", quiet)
    start = time.perf_counter()
    raw = np.asarray(frames[...])
    scale = np.float32(intensity_scale(raw.dtype))
    lum = raw.astype(np.float32) * scale
    color_array = store_array(group, color_name)
    color = (np.asarray(color_array[...]).astype(np.float32) * scale
             if color_array is not None else None)
    index = None
    threads = config.depth.threads
    if method == "sr":
        with warnings.catch_warnings():  # small frames: PyWavelets warns of edge effects
            warnings.filterwarnings("ignore", message="Level value of", category=UserWarning)
            fused = fuse_sparse(lum, params, color, threads)
    elif method == "pick":
        manifest = stack_manifest(group)
        if not isinstance(manifest, FocusSweep):
            raise InputError("--method", "pick needs a focus sweep")
        StackContext(frames, manifest).need_neighbours("--method pick")
        index = focus_index(lum, manifest, config)
        fused = fuse_pick(lum, index, blend, color)
    else:
        fused, picked = fuse_argmax(lum, color)
        index = picked.astype(np.float32)
    progress.advance()

    dtype = raw.dtype
    if dtype.kind in "ui":
        info = np.iinfo(dtype)
        out = np.clip(np.rint(fused / scale), info.min, info.max).astype(dtype)
    else:
        out = fused.astype(dtype)
    n, h, w = frames.shape
    chunk = int(frames.chunks[-1])
    outputs = [OutputSpec("aif", out.shape, str(dtype), 0,
                          (chunk, chunk) + out.shape[2:], ("y", "x") + (("c",) * (out.ndim - 2)))]
    if index is not None:
        outputs.append(OutputSpec("aif_index", (h, w), "float32", float("nan")))
    staged = StagedOutputs(store, "aif", outputs, chunk, {"stage": "aif"}, resume=False)
    staged.write("aif", (Ellipsis,), out)
    if index is not None:
        staged.write("aif_index", (Ellipsis,), index)
    staged.mark_done((0, 0))
    provenance = {
        "stage": "aif", "method": method, "version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "parameters": ({**asdict(params)} if method == "sr" else
                       {"blend_sigma": blend} if method == "pick" else {"radius": 2}),
        **input_provenance(group, source),
    }
    staged.finalize(1, provenance)
    progress.advance()
    return {"store": str(store), "method": method, "shape": list(out.shape),
            "seconds": time.perf_counter() - start, "input": source}
