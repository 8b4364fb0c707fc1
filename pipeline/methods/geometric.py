"""``--method geometric``: the Δσ search per K-pair, Eq. 29 per pair, then K-pair fusion, in
one kernel call per tile (:func:`kernels.geometric.reference.depth_stack`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import ClassVar

import numpy as np

from kernels import BackendSpec, get_backend
from kernels.geometric.reference import GeometricParams, halo
from kernels.noise import stack_noise_sigma
from kernels.optics import PairDepthMap
from kernels.scale_space import BlurBank
from pipeline.config import PipelineConfig
from pipeline.config.sections import FusionConfig
from pipeline.methods.base import MethodPlan, StackContext
from pipeline.methods.calibration import calibrate_blur_slope
from pipeline.methods.pairs import PairPlan
from pipeline.store.layout import OutputSpec


@dataclass(frozen=True)
class GeometricTile:
    """The per-tile work of the geometric method; picklable for process workers.

    One call of the backend's ``depth_stack`` on the raw frames: search, window selection,
    Eq. 29 and fusion all run in its kernels; the per-pair fields come back only when kept.
    """

    backend: BackendSpec
    depth_maps: tuple[PairDepthMap, ...]
    pairs: tuple[tuple[int, int], ...]
    intervals: tuple[tuple[float, float], ...]
    bank: BlurBank
    params: GeometricParams
    fusion: FusionConfig
    depth_range: tuple[float, float]
    noise_sigma: float
    scale: float
    keep_intermediates: bool = False

    def __call__(self, block: np.ndarray, inner: tuple[slice, slice]) -> dict[str, np.ndarray]:
        found = get_backend(self.backend).depth_stack(
            block, self.pairs, self.intervals, self.bank, self.params, self.noise_sigma,
            self.depth_maps, self.depth_range, self.fusion.bins, self.fusion.min_confidence,
            scale=self.scale, keep_pairs=self.keep_intermediates)
        out = {"depth": found.depth[inner], "confidence": found.confidence[inner]}
        if found.pairs is not None:
            crop = (slice(None),) + inner
            kept = found.pairs
            out.update({"pairs/depth": kept.depth[crop], "pairs/confidence": kept.confidence[crop],
                        "pairs/delta_sigma": kept.delta_sigma[crop],
                        "pairs/residual": kept.residual[crop]})
        return out


class GeometricMethod:
    name: ClassVar[str] = "geometric"

    def plan(self, context: StackContext, config: PipelineConfig,
             backend: BackendSpec) -> MethodPlan:
        _, h, w = context.shape
        manifest = context.focus_sweep(self.name)
        calibration = None
        slope = config.depth.blur_slope
        if not manifest.is_calibrated(slope):
            # an uncalibrated stage sweep: estimate c from the stack (OPTICS.md, Stage sweeps)
            calibration = calibrate_blur_slope(context, manifest, config, backend)
            slope = calibration["blur_slope"]
        sweep = manifest.sweep(slope)
        pp = PairPlan.of(manifest, config.depth, sweep)
        params = config.geometric.params()
        bank = config.geometric.bank(pp.reach)
        # σ_n is linear in the intensities: measured on the stored values (exact integer
        # arithmetic for integer frames), then scaled
        noise = stack_noise_sigma(context.raw_central_crop()) * context.scale
        compute = GeometricTile(
            backend=backend, depth_maps=tuple(sweep.depth_map(i, j) for i, j in pp.pairs),
            pairs=pp.pairs, intervals=pp.intervals, bank=bank,
            params=params, fusion=config.fusion, depth_range=pp.depth_range, noise_sigma=noise,
            scale=context.scale, keep_intermediates=config.geometric.keep_intermediates)
        p = len(pp.pairs)
        outputs = [OutputSpec("depth", (h, w)), OutputSpec("confidence", (h, w), fill_value=0.0)]
        if compute.keep_intermediates:
            outputs += [OutputSpec("pairs/depth", (p, h, w)),
                        OutputSpec("pairs/confidence", (p, h, w), fill_value=0.0),
                        OutputSpec("pairs/delta_sigma", (p, h, w)),
                        OutputSpec("pairs/residual", (p, h, w))]
        parameters = {
            **pp.parameters(),
            "geometric": asdict(params),
            "bank": {"sigmas": list(bank.sigmas), "truncate": bank.truncate,
                     "ratio": config.geometric.bank_ratio},
            "fusion": asdict(config.fusion), "noise_sigma": noise,
        }
        if manifest.sweep_kind == "stage":
            parameters["blur_slope"] = calibration or {
                "blur_slope": sweep.blur_slope,
                "source": "option" if config.depth.blur_slope else "manifest"}
        chunk = int(context.frames.chunks[-1])
        side = config.geometric.tile_for(backend)
        tile = max(1, side // chunk) * chunk if side else None
        return MethodPlan(halo(bank, params), outputs, compute, parameters,
                          context.depth_unit, tile=tile)
