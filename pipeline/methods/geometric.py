"""``--method geometric``: the Δσ search per K-pair, Eq. 29 per pair, then K-pair fusion."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import ClassVar

import numpy as np

from kernels import BackendSpec, get_backend
from kernels.geometric.reference import GeometricParams, halo
from kernels.noise import stack_noise_sigma
from kernels.optics import Sweep
from kernels.scale_space import BlurBank
from pipeline.config import PipelineConfig
from pipeline.config.sections import FusionConfig
from pipeline.methods.base import MethodPlan, StackContext
from pipeline.methods.calibration import calibrate_blur_slope
from pipeline.methods.pairs import PairPlan, fuse_pairs
from pipeline.store.layout import OutputSpec


@dataclass(frozen=True)
class GeometricTile:
    """The per-tile work of the geometric method; picklable for process workers."""

    backend: BackendSpec
    sweep: Sweep
    pairs: tuple[tuple[int, int], ...]
    intervals: tuple[tuple[float, float], ...]
    bank: BlurBank
    params: GeometricParams
    fusion: FusionConfig
    depth_range: tuple[float, float]
    noise_sigma: float
    scale: float
    keep_intermediates: bool = True

    def __call__(self, block: np.ndarray, inner: tuple[slice, slice]) -> dict[str, np.ndarray]:
        frames = block.astype(np.float32) * np.float32(self.scale)
        found = get_backend(self.backend).search_stack(
            frames, self.pairs, self.intervals, self.bank, self.params, self.noise_sigma)
        crop = (slice(None),) + inner
        delta, residual = found.delta_sigma[crop], found.residual[crop]
        depths, pair_conf, depth, conf = fuse_pairs(delta, found.confidence[crop], self.sweep,
                                                    self.pairs, self.depth_range, self.fusion)
        out = {"depth": depth, "confidence": conf, "pairs/depth": depths,
               "pairs/confidence": pair_conf}
        if self.keep_intermediates:
            out.update({"pairs/delta_sigma": delta, "pairs/residual": residual})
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
        noise = stack_noise_sigma(context.central_crop())
        compute = GeometricTile(
            backend=backend, sweep=sweep, pairs=pp.pairs, intervals=pp.intervals, bank=bank,
            params=params, fusion=config.fusion, depth_range=pp.depth_range, noise_sigma=noise,
            scale=context.scale, keep_intermediates=config.geometric.keep_intermediates)
        p = len(pp.pairs)
        outputs = [OutputSpec("depth", (h, w)), OutputSpec("confidence", (h, w), fill_value=0.0),
                   OutputSpec("pairs/depth", (p, h, w)),
                   OutputSpec("pairs/confidence", (p, h, w), fill_value=0.0)]
        if compute.keep_intermediates:
            outputs += [OutputSpec("pairs/delta_sigma", (p, h, w)),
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
        return MethodPlan(halo(bank, params), outputs, compute, parameters,
                          context.depth_unit)
