"""``--method mrf``: the MAP blur field of each K-pair (§2.1), Eq. 29 per pair, K-pair fusion.

The MRF couples every pixel to its neighbours, so a tile is only exact with a halo as wide as
the optimiser's reach (:func:`kernels.mrf.reference.halo`: the blur bank and window, two pixels per sweep
on each pyramid level scaled by the level, and the relaxation). That reach is most of a normal
image, so the method runs on the whole image as one tile when it has at most
``mrf.whole_image_pixels`` pixels (memory grows as pixels × levels: about 2.7 kB per pixel and
pair in flight with 64 labels). Larger images run on the store's tiles with a halo of
``mrf.tile_halo`` pixels (default 96: on our 640×480 stacks, 256² tiles with it give the
whole-image depth to 0.01 µm; 64 px differ by 0.008 µm at most), or with the exact reach when
``tile_halo = "exact"``, which is most of the image on each tile. The tile function gets its
block's image position so that the checkerboard colours and the random numbers are the whole
image's.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np

from kernels import get_backend
from kernels.focused_image import focused_image
from kernels.mrf.reference import MRFParams, halo, mrf_stack, neighbour_contrast, pyramid_scales
from kernels.noise import stack_noise_sigma
from kernels.optics import Sweep
from kernels.scale_space import BlurBank
from pipeline.errors import InputError
from pipeline.methods.base import MethodPlan, StackContext
from pipeline.methods.geometric import bank_covering
from pipeline.methods.pairs import FusionParams, PairPlan, fuse_pairs
from pipeline.store.layout import OutputSpec
from pipeline.store.sweeps import sweep_from_manifest

# [mrf] config keys → MRFParams fields
_PARAMS = {"levels": "levels", "window_radius": "window_radius", "lambda": "smoothness",
           "truncation": "truncation", "edge_scale": "edge_scale", "optimizer": "optimizer",
           "iterations": "iterations", "quench": "quench", "t_start": "t_start",
           "t_end": "t_end", "t_refine": "t_refine", "seed": "seed", "scales": "scales",
           "relax": "relax", "relax_truncation": "relax_truncation",
           "noise_weight": "noise_weight", "precision_scale": "precision_scale"}


def mrf_params(table: dict[str, Any]) -> MRFParams:
    """``MRFParams`` from the ``[mrf]`` table; a bad value is an InputError naming its key."""
    kwargs = {}
    for key, field in _PARAMS.items():
        if key in table:
            default = getattr(MRFParams, field)
            try:
                kwargs[field] = type(default)(table[key])
            except (TypeError, ValueError):
                raise InputError(f"mrf.{key}", f"expected a {type(default).__name__}, "
                                               f"got {table[key]!r}") from None
    try:
        return MRFParams(**kwargs)
    except ValueError as e:
        message = str(e)
        field = message.split()[0]
        key = next((k for k, f in _PARAMS.items() if f == field), field)
        raise InputError(f"mrf.{key}", message.replace(field, key, 1)) from None


def _tile_halo(value: Any, exact: int) -> int:
    """``mrf.tile_halo``: ``"exact"`` or a number of pixels (at most the exact reach)."""
    if value == "exact":
        return exact
    try:
        cap = int(value)
    except (TypeError, ValueError):
        cap = -1
    if cap < 0:
        raise InputError("mrf.tile_halo", f'expected "exact" or pixels >= 0, got {value!r}')
    return min(exact, cap)


@dataclass(frozen=True)
class MRFTile:
    """The per-tile work of the MRF method; picklable for process workers."""

    backend: str
    threads: int | None
    sweep: Sweep
    pairs: tuple[tuple[int, int], ...]
    intervals: tuple[tuple[float, float], ...]
    bank: BlurBank
    params: MRFParams
    fusion: FusionParams
    depth_range: tuple[float, float]
    noise_sigma: float
    contrast: float
    scale: float

    def __call__(self, block: np.ndarray, inner: tuple[slice, slice],
                 origin: tuple[int, int] = (0, 0)) -> dict[str, np.ndarray]:
        frames = block.astype(np.float32) * np.float32(self.scale)
        solver = get_backend(self.backend, self.threads).mrf_solve
        found = mrf_stack(frames, self.pairs, self.intervals, self.bank, self.params,
                          self.noise_sigma, self.contrast, solver, origin,
                          workers=self.threads or os.cpu_count() or 1)
        # fused on the whole block: the focused image reads two pixels around each pixel
        delta, residual = found.delta_sigma, found.residual
        depths, pair_conf, depth, conf = fuse_pairs(delta, found.confidence, self.sweep,
                                                    self.pairs, self.depth_range, self.fusion)
        aif = focused_image(frames, depth, self.sweep)
        crop = (slice(None),) + inner
        return {"depth": depth[inner], "confidence": conf[inner], "aif": aif[inner],
                "pairs/depth": depths[crop], "pairs/confidence": pair_conf[crop],
                "pairs/delta_sigma": delta[crop], "pairs/residual": residual[crop]}


class MRFMethod:
    name: ClassVar[str] = "mrf"

    def plan(self, context: StackContext, config: dict[str, Any]) -> MethodPlan:
        _, h, w = context.shape
        depth_cfg, table, geo, fus = (config["depth"], config.get("mrf", {}),
                                      config["geometric"], config["fusion"])
        sweep = sweep_from_manifest(context.manifest, depth_cfg.get("blur_slope"))
        pp = PairPlan.of(context, depth_cfg, sweep)
        params = mrf_params(table)
        params = MRFParams(**{**asdict(params),
                              "scales": pyramid_scales((h, w), params.scales)})
        try:
            bank = bank_covering(pp.reach, geo)
            fusion = FusionParams.from_config(fus)
        except ValueError as e:
            raise InputError("geometric", str(e)) from None
        crop = context.central_crop()
        noise = stack_noise_sigma(crop)
        contrast = neighbour_contrast(crop.mean(axis=0))
        compute = MRFTile(
            backend=depth_cfg["backend"], threads=depth_cfg.get("threads"), sweep=sweep,
            pairs=pp.pairs, intervals=pp.intervals, bank=bank, params=params, fusion=fusion,
            depth_range=pp.depth_range, noise_sigma=noise, contrast=contrast,
            scale=context.scale)
        exact = halo(bank, params)
        whole = h * w <= int(table.get("whole_image_pixels", 1 << 20))
        chunk = int(context.frames.chunks[-1])
        tile = -(-max(h, w) // chunk) * chunk if whole else None
        tile_halo = exact if whole else _tile_halo(table.get("tile_halo", "exact"), exact)
        p = len(pp.pairs)
        outputs = [OutputSpec("depth", (h, w)), OutputSpec("confidence", (h, w), fill_value=0.0),
                   OutputSpec("aif", (h, w)),
                   OutputSpec("pairs/depth", (p, h, w)),
                   OutputSpec("pairs/confidence", (p, h, w), fill_value=0.0),
                   OutputSpec("pairs/delta_sigma", (p, h, w)),
                   OutputSpec("pairs/residual", (p, h, w))]
        parameters = {
            **pp.parameters(),
            "mrf": asdict(params),
            "bank": {"sigmas": list(bank.sigmas), "truncate": bank.truncate,
                     "ratio": float(geo["bank_ratio"])},
            "fusion": asdict(fusion), "noise_sigma": noise, "edge_contrast": contrast,
            "exact_halo": exact, "whole_image": whole,
        }
        return MethodPlan(tile_halo, outputs, compute, parameters, context.depth_unit,
                          tile=tile, wants_origin=True)
