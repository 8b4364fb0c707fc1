"""``--method mrf``: the MAP depth field of the whole stack under the MRF of §2.1 (every K-pair's
evidence in one likelihood, the line process on the depth), refined, with its confidence.

The MRF couples every pixel to its neighbours, so a tile is only exact with a halo as wide as
the method's reach (:func:`kernels.mrf.stack.halo`: the blur bank and window, two pixels per
sweep on each pyramid level scaled by the level, the refinement's stencils and the confidence's
window). That reach is most of a normal image, so the method runs on the whole image as one
tile when it has at most ``mrf.whole_image_pixels`` pixels (memory grows as pixels × levels:
about 0.7 kB per pixel with 64 labels, plus the frames' blur banks). Larger images run on the
store's tiles with a halo of ``mrf.tile_halo`` pixels, or with the exact reach when
``tile_halo = "exact"``, which is most of the image on each tile. The tile function gets its
block's image position so that the checkerboard colours and the random numbers are the whole
image's.

Pixels whose confidence is below ``fusion.min_confidence`` get NaN depth and 0 confidence, as
the K-pair fusion gives them for the geometric method: the MRF fuses the pairs itself.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import ClassVar

import numpy as np

from kernels import BackendSpec, get_backend
from kernels.focused_image import focused_image
from kernels.mrf.reference import MRFParams, neighbour_contrast, pyramid_scales
from kernels.mrf.stack import halo, mrf_depth
from kernels.noise import stack_noise_sigma
from kernels.optics import Sweep
from kernels.scale_space import BlurBank
from pipeline.config import PipelineConfig
from pipeline.methods.base import MethodPlan, StackContext
from pipeline.methods.pairs import PairPlan
from pipeline.store.layout import OutputSpec


@dataclass(frozen=True)
class MRFTile:
    """The per-tile work of the MRF method; picklable for process workers."""

    backend: BackendSpec
    sweep: Sweep
    pairs: tuple[tuple[int, int], ...]
    intervals: tuple[tuple[float, float], ...]
    bank: BlurBank
    params: MRFParams
    min_confidence: float
    depth_range: tuple[float, float]
    noise_sigma: float
    contrast: float
    scale: float

    def __call__(self, block: np.ndarray, inner: tuple[slice, slice],
                 origin: tuple[int, int] = (0, 0)) -> dict[str, np.ndarray]:
        frames = block.astype(np.float32) * np.float32(self.scale)
        solver = get_backend(self.backend).mrf_solve
        found = mrf_depth(frames, self.pairs, self.intervals, self.sweep, self.depth_range,
                          self.bank, self.params, self.noise_sigma, self.contrast, solver,
                          origin, workers=self.backend.threads or os.cpu_count() or 1)
        valid = found.confidence >= self.min_confidence
        depth = np.where(valid, found.depth, np.nan).astype(np.float32)
        conf = np.where(valid, found.confidence, 0.0).astype(np.float32)
        # on the whole block: the focused image reads two pixels around each pixel
        aif = focused_image(frames, depth, self.sweep)
        crop = (slice(None),) + inner
        return {"depth": depth[inner], "confidence": conf[inner], "aif": aif[inner],
                "pairs/delta_sigma": found.delta_sigma[crop].astype(np.float32),
                "pairs/residual": found.residual[crop].astype(np.float32)}


class MRFMethod:
    name: ClassVar[str] = "mrf"

    def plan(self, context: StackContext, config: PipelineConfig,
             backend: BackendSpec) -> MethodPlan:
        _, h, w = context.shape
        manifest = context.focus_sweep(self.name)
        sweep = manifest.sweep(config.depth.blur_slope)
        pp = PairPlan.of(manifest, config.depth, sweep)
        params = config.mrf.params()
        params = MRFParams(**{**asdict(params),
                              "scales": pyramid_scales((h, w), params.scales)})
        bank = config.geometric.bank(pp.reach)
        crop = context.central_crop()
        noise = stack_noise_sigma(crop)
        contrast = neighbour_contrast(crop.mean(axis=0))
        compute = MRFTile(
            backend=backend, sweep=sweep, pairs=pp.pairs, intervals=pp.intervals, bank=bank,
            params=params, min_confidence=config.fusion.min_confidence,
            depth_range=pp.depth_range, noise_sigma=noise, contrast=contrast,
            scale=context.scale)
        exact = halo(bank, params)
        whole = h * w <= config.mrf.whole_image_pixels
        chunk = int(context.frames.chunks[-1])
        tile = -(-max(h, w) // chunk) * chunk if whole else None
        cap = config.mrf.tile_halo
        tile_halo = exact if whole or cap == "exact" else min(exact, int(cap))
        p = len(pp.pairs)
        outputs = [OutputSpec("depth", (h, w)), OutputSpec("confidence", (h, w), fill_value=0.0),
                   OutputSpec("aif", (h, w)),
                   OutputSpec("pairs/delta_sigma", (p, h, w)),
                   OutputSpec("pairs/residual", (p, h, w))]
        parameters = {
            **pp.parameters(),
            "mrf": asdict(params),
            "bank": {"sigmas": list(bank.sigmas), "truncate": bank.truncate,
                     "ratio": config.geometric.bank_ratio},
            "min_confidence": config.fusion.min_confidence, "noise_sigma": noise,
            "edge_contrast": contrast, "exact_halo": exact, "whole_image": whole,
        }
        return MethodPlan(tile_halo, outputs, compute, parameters, context.depth_unit,
                          tile=tile, wants_origin=True)
