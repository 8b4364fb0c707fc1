"""``--method stereo``: disparity of the centre view from three views (seed 003, CONTRACT §6).

Each focus group's left, centre and right views go through :mod:`kernels.stereo` (costs,
semi-global aggregation, winners on the chosen backend; sub-pixel, left-right check and
median after). With ``stereo`` in the manifest, ``depth = f·B/d`` in mm. With several groups,
each group's maps go under ``groups/G/`` and the top-level maps are their fusion
(:mod:`kernels.depth_fusion`, ``[stereo] fusion``; the groups' centre views are the frames
whose sharpness says where each group is in focus).

SGM's paths cross the whole image, so the method runs as one tile.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import ClassVar

import numpy as np

from kernels.backends import BackendSpec, get_backend
from kernels.depth_fusion import ConfidenceFusionParams, DfeetParams, dfeet, fuse_by_confidence
from kernels.optics import depth_from_disparity
from kernels.stereo.reference import StereoParams, stereo_disparity
from pipeline.config import PipelineConfig
from pipeline.errors import InputError
from pipeline.methods.base import MethodPlan, StackContext
from pipeline.store.layout import OutputSpec
from pipeline.store.manifest import VIEW_NAMES, StereoGeometry, ViewsManifest


def default_disparity_range(manifest: ViewsManifest, width: int) -> tuple[int, int]:
    """The manifest's ``disparity_range_px`` (rounded outwards), else ``[0, W/8]``."""
    if manifest.disparity_range_px is not None:
        lo, hi = manifest.disparity_range_px
        return int(np.floor(lo)), int(np.ceil(hi))
    return 0, max(1, width // 8)


def group_prefix(group: int, n_groups: int) -> str:
    """Where a group's arrays live: the top level for one group, else ``groups/G/``."""
    return "" if n_groups == 1 else f"groups/{group}/"


@dataclass(frozen=True)
class StereoTile:
    """The whole image's stereo, per group, and the fusion of the groups; picklable."""

    frames_of: tuple[tuple[int, int, int], ...]  # per group: left, center, right frame index
    disparity_range: tuple[int, int]
    params: StereoParams
    geometry: StereoGeometry | None
    fusion: str
    backend: BackendSpec
    scale: float

    def __call__(self, block: np.ndarray, inner: tuple[slice, slice]) -> dict[str, np.ndarray]:
        frames = block.astype(np.float32) * np.float32(self.scale)
        matcher = get_backend(self.backend).stereo_match
        n = len(self.frames_of)
        out: dict[str, np.ndarray] = {}
        disparities, depths, confidences = [], [], []
        for g, views in enumerate(self.frames_of):
            res = stereo_disparity(*(frames[k] for k in views), self.disparity_range,
                                   self.params, matcher=matcher)
            prefix = group_prefix(g, n)
            disparities.append(res.disparity)
            confidences.append(res.confidence)
            out[prefix + "disparity"] = res.disparity
            out[prefix + "confidence"] = res.confidence
            if self.geometry is not None:
                depths.append(depth_from_disparity(res.disparity, self.geometry.focal_length_px,
                                                   self.geometry.baseline_mm).astype(np.float32))
                out[prefix + "depth"] = depths[-1]
        if n > 1:
            out.update(self._fuse(frames, disparities, depths, confidences))
        return {k: v[inner] for k, v in out.items()}

    def _fuse(self, frames: np.ndarray, disparities: list, depths: list,
              confidences: list) -> dict[str, np.ndarray]:
        """The top-level maps: depths fused when the geometry is known, else disparities."""
        maps = np.stack(depths if self.geometry is not None else disparities)
        nearer = "smaller" if self.geometry is not None else "larger"
        centers = [frames[views[1]][None] for views in self.frames_of]
        if self.fusion == "dfeet":
            fused = dfeet(maps, centers, DfeetParams(nearer=nearer), confidences=np.stack(
                confidences))
        else:
            fused = fuse_by_confidence(maps, np.stack(confidences), centers,
                                       ConfidenceFusionParams(nearer=nearer))
        out = {"confidence": fused.confidence}
        if self.geometry is None:
            out["disparity"] = fused.depth
        else:
            out["depth"] = fused.depth
            with np.errstate(divide="ignore"):
                out["disparity"] = (self.geometry.focal_length_px * self.geometry.baseline_mm
                                    / fused.depth).astype(np.float32)
        return out


class StereoMethod:
    name: ClassVar[str] = "stereo"

    def plan(self, context: StackContext, config: PipelineConfig,
             backend: BackendSpec) -> MethodPlan:
        manifest = context.manifest
        if not isinstance(manifest, ViewsManifest):
            raise InputError("--method", f"stereo needs a views dump, not a "
                                         f"{manifest.sweep_kind!r} acquisition")
        _, h, w = context.shape
        d_range = config.stereo.disparity_range or default_disparity_range(manifest, w)
        if max(abs(d_range[0]), abs(d_range[1])) >= w:
            where = (config.source_of("stereo", "disparity_range")
                     if config.stereo.disparity_range else "disparity_range_px (the manifest)")
            raise InputError(where, f"{list(d_range)} px reaches beyond the image, {w} px "
                                    f"wide: disparities must lie within ±{w - 1} px")
        groups = manifest.groups
        frames_of = tuple(tuple(manifest.frame_of(g, v) for v in VIEW_NAMES) for g in groups)
        names = ["disparity", "confidence"] + (["depth"] if manifest.stereo else [])
        outputs = []
        for g in groups if len(groups) > 1 else (groups[0],):
            prefix = group_prefix(groups.index(g), len(groups))
            outputs += [OutputSpec(prefix + n, (h, w), fill_value=0.0 if n == "confidence"
                                   else float("nan")) for n in names]
        if len(groups) > 1:
            outputs += [OutputSpec(n, (h, w), fill_value=0.0 if n == "confidence"
                                   else float("nan")) for n in names]
        chunk = int(context.frames.chunks[-1])
        tile = chunk * -(-max(h, w) // chunk)  # one tile: the paths cross the image
        params = config.stereo.params()
        compute = StereoTile(frames_of, d_range, params, manifest.stereo, config.stereo.fusion,
                             backend, context.scale)
        parameters = {"stereo": asdict(params), "disparity_range": list(d_range),
                      "groups": list(groups), "fusion": config.stereo.fusion}
        return MethodPlan(0, outputs, compute, parameters, manifest.depth_unit, tile=tile)
