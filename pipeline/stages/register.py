"""``dfd register STORE``: align every frame to a reference frame and crop to the common region.

Writes ``registered`` ``(N, H', W')`` in the frames' dtype (and ``registered_color``
``(N, H', W', 3)`` when the store has colour), chunked like ``frames``. The array's ``dfd``
attributes hold what produced it and what later stages need:

- ``transforms``: per frame, the 2 × 3 matrix (OpenCV ``x, y`` order) that maps a pixel of the
  reference frame's full grid to the same scene point in that frame;
- ``crop``: ``[y0, x0]`` of the registered grid in the reference frame's grid, and
  ``full_shape``: that grid's ``[H, W]``;
- ``reference_frame``, ``model``, the pair residuals and the parameters.

Later stages read ``registered`` instead of ``frames`` when it exists (``dfd depth``, ``dfd aif``),
so their outputs are ``(H', W')`` and carry the same ``crop`` in their provenance; ``dfd eval``
uses it to crop a full-frame ground truth. The arrays are written under ``_staging/register``
band by band and moved into place only when complete.

Memory: the stage holds the whole stack (and its registered copy, and the colour) in memory;
transforms are estimated on frames downscaled to ``register.max_side``. A 10 × 2048 × 1536
colour JPEG stack needs about 1 GB.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from kernels.lazy_import import LazyModule
from kernels.registration import (
    common_crop,
    register_stack,
    registered_frame,
)
from pipeline import __version__
from pipeline.config import PipelineConfig
from pipeline.errors import InputError
from pipeline.methods.base import intensity_scale
from pipeline.progress import Progress
from pipeline.store.layout import (
    OutputSpec,
    StagedOutputs,
    open_store,
    stack_manifest,
    store_array,
    writing,
)
from pipeline.store.manifest import StructuredManifest

cv2 = LazyModule("cv2")  # imported on first use: most commands never call it

MIN_SIDE = 8  # phase correlation and the feature search need a few pixels each way


def run_register(store: str | Path, config: PipelineConfig, quiet: bool = False
                 ) -> dict[str, Any]:
    """Estimate the transforms, warp and crop every frame, write ``registered``."""
    store = Path(store)
    open_store(store)
    with writing(store, "dfd register"):
        return _run_register(store, config, quiet)


def _run_register(store: Path, config: PipelineConfig, quiet: bool) -> dict[str, Any]:
    group = open_store(store)
    if isinstance(stack_manifest(group), StructuredManifest):
        raise InputError(str(store), "a structured-light acquisition is not registered: its "
                                     "stripes move between frames by design, and its flat, "
                                     "dark and calibration frames share the frames' grid")
    frames = group["frames"]
    n, h, w = frames.shape
    params, separations = config.register.params(), config.register.separations
    reference = config.register.reference
    if min(h, w) < MIN_SIDE:
        raise InputError("frames", f"{h}×{w} px: too small to register (frames need at least "
                                   f"{MIN_SIDE} px on each side)")
    if reference is not None and not 0 <= reference < n:
        raise InputError("register.reference", f"must be a frame index in [0, {n - 1}]")
    progress = Progress("register", 3, "steps", quiet)
    start = time.perf_counter()
    data = np.asarray(frames[...])
    scale = np.float32(intensity_scale(data.dtype))
    try:
        result = register_stack(data.astype(np.float32) * scale, params, reference,
                                separations)
        crop = common_crop(result.transforms, (h, w))
    except ValueError as e:
        raise InputError("register", str(e)) from None
    progress.advance()
    hh, ww = crop[0].stop - crop[0].start, crop[1].stop - crop[1].start
    if hh < 1 or ww < 1:
        raise InputError("register", "the aligned frames share no common area; check "
                                     "register.model and the stack")
    if hh * ww < 0.25 * h * w:
        progress.note(f"warning: the frames share only {hh}×{ww} of {h}×{w} px; "
                      "check the transforms in the `registered` attributes")

    warped = np.stack([registered_frame(data[k], result.transforms[k], crop, "cubic")
                       for k in range(n)])
    color = None
    src = store_array(group, "color")
    if src is not None:
        color = np.stack([registered_frame(np.asarray(src[k]), result.transforms[k], crop,
                                           "cubic") for k in range(n)])
    progress.advance()

    chunk = int(frames.chunks[-1])
    outputs = [OutputSpec("registered", (n, hh, ww), str(data.dtype), 0, (n, chunk, chunk),
                          ("z", "y", "x"))]
    if color is not None:
        outputs.append(OutputSpec("registered_color", (n, hh, ww, 3), str(color.dtype), 0,
                                  (n, chunk, chunk, 3), ("z", "y", "x", "c")))
    staged = StagedOutputs(store, "register", outputs, chunk, {"stage": "register"},
                           resume=False)
    bands = range(0, hh, chunk)
    for b, y0 in enumerate(bands):
        rows = slice(y0, min(y0 + chunk, hh))
        staged.write("registered", (slice(None), rows), warped[:, rows])
        if color is not None:
            staged.write("registered_color", (slice(None), rows), color[:, rows])
        staged.mark_done((b, 0))
    provenance = {
        "stage": "register", "version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "model": params.model, "reference_frame": result.reference,
        "transforms": [np.round(m, 10).tolist() for m in result.transforms],
        "crop": [crop[0].start, crop[1].start], "full_shape": [h, w],
        "pairs": [[j, k, round(float(r), 4)] for j, k, r in result.pairs],
        "parameters": {**asdict(params), "separations": list(separations)},
    }
    staged.finalize(len(bands), provenance)
    progress.advance()
    return {"store": str(store), "shape": [n, hh, ww], "crop": provenance["crop"],
            "seconds": time.perf_counter() - start,
            "max_pair_residual": max((r for *_, r in result.pairs), default=0.0)}
