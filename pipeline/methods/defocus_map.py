"""``--method defocus-map``: blur (and depth) from one image (seed 001; CONTRACT §4).

The default for single-image stores. Each selected frame gets the map of
:func:`kernels.defocus_map.reference.defocus_map` on the chosen backend:

- **a single-image store** writes ``blur`` (σ, px, dense), ``blur_edges`` (NaN off edges),
  ``depth`` and ``confidence`` (H, W). ``depth`` is the object distance in mm through the
  thin lens (:meth:`kernels.optics.FocusedLens.depth_from_sigma`) when the manifest has the
  optics and ``focus_side``, and the blur itself (unit ``blur_px``) when it has not; where no
  depth is possible (a blur beyond infinity) it is NaN and the confidence 0.
- **a stack** needs ``--frame INDEX`` or ``--frame all``; it writes ``defocus_map/blur``,
  ``defocus_map/blur_edges`` and ``defocus_map/confidence`` (F, H, W) for the F frames and
  leaves the stack's ``depth`` alone (the maps are a prior and a check for the stack methods).

Noise and Canny's reference are measured once per frame on a central crop and passed to every
tile. Up to ``defocus_map.whole_image_pixels`` the image is one tile (exact); beyond, the
store's tiles get the halo of :func:`kernels.defocus_map.reference.halo` (segments cut by a
block edge then differ from the whole image's; ``benchmarks/DEFOCUS_MAP.md`` measures it).
With ``propagation = "matting"`` (a direct sparse solve, 1.9 GB at 640×480) whole images go
up to 1 Mpx at most.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np

from kernels.backends import BackendSpec, get_backend
from kernels.defocus_map.reference import DefocusMapParams, halo, image_statistics
from kernels.optics import FocusedLens
from pipeline.config import PipelineConfig
from pipeline.errors import InputError
from pipeline.methods.base import MethodPlan, StackContext
from pipeline.store.layout import OutputSpec
from pipeline.store.manifest import SingleManifest

PREFIX = "defocus_map/"
MATTING_WHOLE_PIXELS = 1 << 20


def selected_frames(context: StackContext, frame: int | str | None) -> tuple[int, ...]:
    """The frames ``--frame`` names; a stack without it is an error (one image is needed)."""
    n = context.shape[0]
    if isinstance(frame, str) and frame.isdigit():
        frame = int(frame)
    if frame is None:
        if isinstance(context.manifest, SingleManifest):
            return (0,)
        raise InputError("--frame", f"the store holds a stack of {n} frames and defocus-map "
                                    "works on one image: give --frame INDEX or --frame all")
    if frame == "all":
        return tuple(range(n))
    if not isinstance(frame, int) or not 0 <= frame < n:
        raise InputError("--frame", f'must be a frame index in [0, {n - 1}] or "all", '
                                    f"got {frame!r}")
    return (frame,)


def central_crop(context: StackContext, frame: int, side: int = 1024) -> np.ndarray:
    """A central ``side × side`` crop of one frame, float32 in the working scale."""
    _, h, w = context.shape
    y0, x0 = max(0, (h - side) // 2), max(0, (w - side) // 2)
    crop = np.asarray(context.frames[frame, y0 : y0 + side, x0 : x0 + side], np.float32)
    return crop * np.float32(context.scale)


@dataclass(frozen=True)
class DefocusMapTile:
    """The per-tile work of the defocus map; picklable for process workers."""

    backend: BackendSpec
    params: DefocusMapParams
    frames: tuple[int, ...]
    noise_sigma: tuple[float, ...]
    gradient_scale: tuple[float, ...]
    scale: float
    single: bool
    lens: FocusedLens | None
    focus_side: str | None

    def __call__(self, block: np.ndarray, inner: tuple[slice, slice]) -> dict[str, np.ndarray]:
        run = get_backend(self.backend).defocus_map
        maps = [run(block[f].astype(np.float32) * np.float32(self.scale), self.params,
                    self.noise_sigma[k], self.gradient_scale[k])
                for k, f in enumerate(self.frames)]
        blur = np.stack([m.blur[inner] for m in maps])
        edges = np.stack([m.blur_edges[inner] for m in maps])
        conf = np.stack([m.confidence[inner] for m in maps])
        if not self.single:
            return {PREFIX + "blur": blur, PREFIX + "blur_edges": edges,
                    PREFIX + "confidence": conf}
        blur, edges, conf = blur[0], edges[0], conf[0]
        if self.lens is not None and self.focus_side is not None:
            depth = self.lens.depth_from_sigma(blur, self.focus_side).astype(np.float32)
        else:
            depth = blur.copy()
        conf = np.where(np.isfinite(depth), conf, 0.0).astype(np.float32)
        return {"blur": blur, "blur_edges": edges, "depth": depth, "confidence": conf}


class DefocusMapMethod:
    name: ClassVar[str] = "defocus-map"

    def plan(self, context: StackContext, config: PipelineConfig,
             backend: BackendSpec) -> MethodPlan:
        _, h, w = context.shape
        section = config.defocus_map
        params = section.params()
        frames = selected_frames(context, section.frame)
        manifest = context.manifest
        single = isinstance(manifest, SingleManifest)
        stats = [image_statistics(central_crop(context, f), params) for f in frames]
        lens = manifest.lens if single else None
        side = manifest.focus_side if single else None
        compute = DefocusMapTile(backend, params, frames, tuple(s[0] for s in stats),
                                 tuple(s[1] for s in stats), context.scale, single, lens, side)
        # the matting solve is direct (about 6 kB per pixel): whole images only up to 1 Mpx
        limit = section.whole_image_pixels if params.propagation == "segments" \
            else min(section.whole_image_pixels, MATTING_WHOLE_PIXELS)
        whole = h * w <= limit
        chunk = int(context.frames.chunks[-1])
        tile = -(-max(h, w) // chunk) * chunk if whole else None
        if single:
            outputs = [OutputSpec("blur", (h, w)), OutputSpec("blur_edges", (h, w)),
                       OutputSpec("depth", (h, w)),
                       OutputSpec("confidence", (h, w), fill_value=0.0)]
            unit = manifest.depth_unit
        else:
            f = len(frames)
            dims = ("frame", "y", "x")
            outputs = [OutputSpec(PREFIX + "blur", (f, h, w), dimension_names=dims),
                       OutputSpec(PREFIX + "blur_edges", (f, h, w), dimension_names=dims),
                       OutputSpec(PREFIX + "confidence", (f, h, w), fill_value=0.0,
                                  dimension_names=dims)]
            unit = "blur_px"
        parameters: dict[str, Any] = {
            "defocus_map": asdict(params), "frames": list(frames),
            "noise_sigma": [s[0] for s in stats], "gradient_scale": [s[1] for s in stats],
            "whole_image": whole, "halo": 0 if whole else halo(params),
            "focus_side": side, "metric_depth": bool(single and manifest.metric),
        }
        return MethodPlan(0 if whole else halo(params), outputs, compute, parameters, unit,
                          tile=tile)
