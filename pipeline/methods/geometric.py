"""``--method geometric``: the Δσ search per K-pair, Eq. 29 per pair, then K-pair fusion."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np

from kernels import get_backend
from kernels.geometric.reference import GeometricParams, halo
from kernels.noise import stack_noise_sigma
from kernels.optics import Sweep
from kernels.scale_space import BlurBank
from pipeline.errors import InputError
from pipeline.methods.base import MethodPlan, StackContext
from pipeline.methods.calibration import calibrate_blur_slope
from pipeline.methods.pairs import FusionParams, PairPlan, fuse_pairs
from pipeline.store.layout import OutputSpec
from pipeline.store.sweeps import is_calibrated, sweep_from_manifest


@dataclass(frozen=True)
class GeometricTile:
    """The per-tile work of the geometric method; picklable for process workers."""

    backend: str
    threads: int | None
    device: str | None
    sweep: Sweep
    pairs: tuple[tuple[int, int], ...]
    intervals: tuple[tuple[float, float], ...]
    bank: BlurBank
    params: GeometricParams
    fusion: FusionParams
    depth_range: tuple[float, float]
    noise_sigma: float
    scale: float
    keep_intermediates: bool = True

    def __call__(self, block: np.ndarray, inner: tuple[slice, slice]) -> dict[str, np.ndarray]:
        frames = block.astype(np.float32) * np.float32(self.scale)
        backend = get_backend(self.backend, self.threads, self.device)
        found = backend.search_stack(frames, self.pairs, self.intervals, self.bank,
                                     self.params, self.noise_sigma)
        crop = (slice(None),) + inner
        delta, residual = found.delta_sigma[crop], found.residual[crop]
        depths, pair_conf, depth, conf = fuse_pairs(delta, found.confidence[crop], self.sweep,
                                                    self.pairs, self.depth_range, self.fusion)
        out = {"depth": depth, "confidence": conf, "pairs/depth": depths,
               "pairs/confidence": pair_conf}
        if self.keep_intermediates:
            out.update({"pairs/delta_sigma": delta, "pairs/residual": residual})
        return out


def geometric_params(geo: dict[str, Any]) -> GeometricParams:
    """The search parameters of a ``[geometric]`` config section (ValueError if out of range)."""
    return GeometricParams(
        window_radius=int(geo["window_radius"]), points=int(geo["points"]),
        epsilon=float(geo["epsilon"]), noise_weight=float(geo["noise_weight"]),
        precision_scale=float(geo["precision_scale"]),
        shiftable_windows=bool(geo["shiftable_windows"]),
        window_switch_margin=float(geo["window_switch_margin"]),
        window_switch_noise=float(geo["window_switch_noise"]))


def bank_covering(reach: float, geo: dict[str, Any]) -> BlurBank:
    """The blur bank of a ``[geometric]`` config section, covering ``|Δσ| ≤ reach``."""
    return BlurBank.covering(reach, ratio=float(geo["bank_ratio"]),
                             sigma_min=float(geo["sigma_min"]), truncate=float(geo["truncate"]))


class GeometricMethod:
    name: ClassVar[str] = "geometric"

    def plan(self, context: StackContext, config: dict[str, Any]) -> MethodPlan:
        _, h, w = context.shape
        depth_cfg, geo, fus = config["depth"], config["geometric"], config["fusion"]
        calibration = None
        slope = depth_cfg.get("blur_slope")
        if not is_calibrated(context.manifest, slope):
            # an uncalibrated stage sweep: estimate c from the stack (OPTICS.md, Stage sweeps)
            calibration = calibrate_blur_slope(context, config)
            slope = calibration["blur_slope"]
        sweep = sweep_from_manifest(context.manifest, slope)
        pp = PairPlan.of(context, depth_cfg, sweep)
        try:
            params = geometric_params(geo)
            bank = bank_covering(pp.reach, geo)
            fusion = FusionParams.from_config(fus)
        except ValueError as e:
            raise InputError("geometric", str(e)) from None
        noise = stack_noise_sigma(context.central_crop())
        compute = GeometricTile(
            backend=depth_cfg["backend"], threads=depth_cfg.get("threads"),
            device=depth_cfg.get("device"), sweep=sweep,
            pairs=pp.pairs, intervals=pp.intervals, bank=bank, params=params, fusion=fusion,
            depth_range=pp.depth_range, noise_sigma=noise, scale=context.scale,
            keep_intermediates=bool(geo.get("keep_intermediates", True)))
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
                     "ratio": float(geo["bank_ratio"])},
            "fusion": asdict(fusion), "noise_sigma": noise,
        }
        if context.manifest["sweep"] == "stage":
            parameters["blur_slope"] = calibration or {
                "blur_slope": sweep.blur_slope,
                "source": "option" if depth_cfg.get("blur_slope") else "manifest"}
        return MethodPlan(halo(bank, params), outputs, compute, parameters,
                          context.depth_unit)
