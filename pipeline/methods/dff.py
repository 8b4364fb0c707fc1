"""``--method dff``: depth from focus, the baseline and the default for uncalibrated stacks.

Per tile: a focus measure per frame, the sub-frame peak of each pixel's focus curve, a median
over the peaks (:mod:`kernels.focus`). The peak is found in the sweep's own coordinate, so
depth comes out in the stack's units without any optics: the stage position ``z*`` (in
``z_unit``; frame steps when nothing else is known) for stage sweeps, and for image-distance
sweeps the image distance ``v*`` turned into object distance by the thin lens (Eq. 14,
:meth:`kernels.optics.ThinLens.in_focus_depth`).

Besides ``depth`` and ``confidence`` it writes ``focus_index``, the fractional frame index of
the peak at every pixel (also where the confidence is too low for a depth), which the
all-in-focus stage can reuse.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import ClassVar

import numpy as np

from kernels.backends import BackendSpec
from kernels.focus import FocusParams, depth_from_focus, halo
from kernels.noise import stack_noise_sigma
from kernels.optics import ThinLens
from pipeline.config import PipelineConfig
from pipeline.methods.base import MethodPlan, StackContext
from pipeline.store.layout import OutputSpec
from pipeline.store.manifest import ImageDistanceManifest


@dataclass(frozen=True)
class DffTile:
    """The per-tile work of depth from focus; picklable for process workers."""

    positions: tuple[float, ...]
    params: FocusParams
    lens: ThinLens | None
    noise_sigma: float
    scale: float

    def __call__(self, block: np.ndarray, inner: tuple[slice, slice]) -> dict[str, np.ndarray]:
        frames = block.astype(np.float32) * np.float32(self.scale)
        peak = depth_from_focus(frames, np.asarray(self.positions), self.params,
                                self.noise_sigma)
        position, conf, index = (a[inner] for a in (peak.position, peak.confidence, peak.index))
        depth = position if self.lens is None else self.lens.in_focus_depth(position)
        valid = (conf >= self.params.min_confidence) & np.isfinite(depth)
        return {"depth": np.where(valid, depth, np.nan).astype(np.float32),
                "confidence": np.where(valid, conf, 0.0).astype(np.float32),
                "focus_index": index.astype(np.float32)}


class DffMethod:
    name: ClassVar[str] = "dff"

    def plan(self, context: StackContext, config: PipelineConfig,
             backend: BackendSpec) -> MethodPlan:
        _, h, w = context.shape
        manifest = context.focus_sweep(self.name)
        context.need_neighbours("--method dff")
        params = config.dff.params()
        # image-distance sweeps: the in-focus v becomes D by the thin lens; stage sweeps: z*
        lens = manifest.lens if isinstance(manifest, ImageDistanceManifest) else None
        noise = stack_noise_sigma(context.central_crop())
        compute = DffTile(tuple(float(p) for p in manifest.focus_positions()), params, lens,
                          noise, context.scale)
        outputs = [OutputSpec("depth", (h, w)), OutputSpec("confidence", (h, w), fill_value=0.0),
                   OutputSpec("focus_index", (h, w))]
        parameters = {"dff": asdict(params), "noise_sigma": noise}
        return MethodPlan(halo(params), outputs, compute, parameters, context.depth_unit)
