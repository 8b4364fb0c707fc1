"""``--method structured-light``: depth from the projector's defocus (seed 002; CONTRACT §5).

The default for structured-light stores. Before any tile, on central crops:

- **calibration**: the stripe blur of the flat target at each known depth
  (:func:`kernels.structured_light.reference.calibration_blur`, on the run's backend), and from
  it the blur → depth curve over the working range (``structured_light.model``: the monotone
  spline by default, or the thin-lens projector model). Calibration frames that leave fewer than
  three depths with a measured blur, or a blur that is not monotone over the working range
  (the range straddles the projector's focus), are input errors.
- **the frames**: where each frame's stripes really are and the levels of its normalised
  pattern (:func:`kernels.structured_light.reference.plan_frames`), and the ``flat − dark`` level
  below which the pattern does not reach.

Per tile (with the halo of :func:`kernels.structured_light.reference.halo`): normalisation by the
flat and dark blocks read from the store, the per-profile fits, the fusion of all frames and the
depth. Writes ``depth`` (mm), ``blur`` (the projector's σ, px) and ``confidence``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cache
from typing import Any, ClassVar

import numpy as np
import zarr

from kernels.backends import BackendSpec, get_backend
from kernels.optics import BlurDepthCurve, calibrate_blur_depth
from kernels.structured_light.reference import (
    FitParams,
    FramePlan,
    StripePattern,
    blur_map,
    calibration_blur,
    depth_from_blur,
    halo,
    plan_frames,
    reach_floor,
    rig_ambient,
)
from pipeline.config import PipelineConfig
from pipeline.errors import InputError, optics_errors
from pipeline.methods.base import MethodPlan, StackContext, intensity_scale
from pipeline.store.layout import OutputSpec
from pipeline.store.manifest import StructuredManifest

FLAT, DARK, CALIBRATION = "structured/flat", "structured/dark", "structured/calibration"


@cache
def _array(store: str, name: str) -> zarr.Array:
    """An auxiliary array of the store, opened once per worker process."""
    return zarr.open_group(store, mode="r", zarr_format=3)[name]


def _crop_box(shape: tuple[int, ...], side: int) -> tuple[slice, slice]:
    h, w = shape[-2:]
    y0, x0 = max(0, (h - side) // 2), max(0, (w - side) // 2)
    return slice(y0, y0 + side), slice(x0, x0 + side)


def _scaled(array: zarr.Array, selection: Any) -> np.ndarray:
    return np.asarray(array[selection], np.float32) * np.float32(intensity_scale(array.dtype))


@dataclass(frozen=True)
class StructuredLightTile:
    """The per-tile work; picklable for process workers (the flat and dark come from the
    store, block by block)."""

    store: str
    backend: BackendSpec
    pattern: StripePattern
    params: FitParams
    plan: FramePlan
    floor: float
    scale: float
    flat: bool
    dark: bool
    curve: BlurDepthCurve
    working_range: tuple[float, float]

    def __call__(self, block: np.ndarray, inner: tuple[slice, slice],
                 origin: tuple[int, int] = (0, 0)) -> dict[str, np.ndarray]:
        h, w = block.shape[-2:]
        where = (0, slice(origin[0], origin[0] + h), slice(origin[1], origin[1] + w))
        flat = _scaled(_array(self.store, FLAT), where) if self.flat else None
        dark = _scaled(_array(self.store, DARK), where) if self.dark else None
        frames = block.astype(np.float32) * np.float32(self.scale)
        blur = blur_map(frames, self.plan, self.pattern, self.params, flat, dark, self.floor,
                        origin, get_backend(self.backend).fit_stripes)
        depth, confidence = depth_from_blur(blur.blur, blur.confidence, self.curve,
                                            self.working_range)
        return {"depth": depth[inner], "blur": blur.blur[inner],
                "confidence": confidence[inner]}


class StructuredLightMethod:
    name: ClassVar[str] = "structured-light"

    def plan(self, context: StackContext, config: PipelineConfig,
             backend: BackendSpec) -> MethodPlan:
        manifest = context.manifest
        if not isinstance(manifest, StructuredManifest) or manifest.pattern is None:
            raise InputError("--method", "structured-light needs a structured-light "
                                         f"acquisition, not a {manifest.sweep_kind!r} one")
        if context.frames.basename != "frames":
            raise InputError("depth.input", f"structured-light runs on the frames as taken, "
                                            f"not on {context.frames.basename!r}: pass --set "
                                            "depth.input=frames")
        section = config.structured_light
        params, pattern = section.params(), manifest.pattern
        store = str(context.frames.store.root)
        group = zarr.open_group(store, mode="r", zarr_format=3)
        working = config.depth.depth_range or manifest.working_range()
        if working[0] <= 0:
            raise InputError("--depth-range", f"object distances must be positive, got "
                                              f"{list(working)}")
        fit = get_backend(backend).fit_stripes
        _, h, w = context.shape
        for orientation in set(manifest.orientations) | {pattern.orientation}:
            across = w if orientation == "vertical" else h
            if 2 * pattern.period_px > across:
                raise InputError("projector.period_px", f"{pattern.period_px:g} px, but the "
                                 f"frames are {across} px across {orientation} stripes: at "
                                 "least two periods must fit")

        box = _crop_box((h, w), section.plan_crop)
        origin = (box[0].start, box[1].start)
        flat = _scaled(group[FLAT], (0, *box)) if manifest.flat else None
        dark = _scaled(group[DARK], (0, *box)) if manifest.dark else None
        frames = np.asarray(context.frames[(slice(None), *box)], np.float32) \
            * np.float32(context.scale)
        floor = reach_floor(flat, dark, section.reach) if flat is not None else 0.0
        frame_plan = plan_frames(frames, manifest.phases_px, pattern, manifest.orientations,
                                 flat, dark, floor, origin)
        ambient = rig_ambient(frames, frame_plan, pattern, flat, dark)

        cal_box = _crop_box((h, w), section.calibration_crop)
        cal_frames = _scaled(group[CALIBRATION], (slice(None), *cal_box))
        cal = calibration_blur(
            cal_frames, [c.phase_px for c in manifest.calibration],
            [c.depth_mm for c in manifest.calibration], pattern, params,
            [c.orientation for c in manifest.calibration], ambient, fit,
            (cal_box[0].start, cal_box[1].start))
        for k, n in enumerate(cal.fits):
            if n < 3:
                raise InputError(f"calibration[{k}]", f"{manifest.calibration[k].file}: no "
                                 "stripes could be fitted on the flat target (is it the "
                                 "scene's pattern?)")
        with optics_errors():
            curve = calibrate_blur_depth(cal.depth_mm, cal.sigma_px, working, section.model)

        compute = StructuredLightTile(store, backend, pattern, params, frame_plan, floor,
                                      context.scale, manifest.flat is not None,
                                      manifest.dark is not None, curve, tuple(working))
        parameters: dict[str, Any] = {
            "structured_light": asdict(section), "pattern": asdict(pattern),
            "working_range_mm": list(working), "curve": curve.describe(),
            "calibration": {"depth_mm": cal.depth_mm.tolist(),
                            "sigma_px": cal.sigma_px.tolist(),
                            "spread_px": cal.spread_px.tolist(), "fits": cal.fits.tolist()},
            "centres0_px": list(frame_plan.centres0),
            "levels": [None if lv is None else list(lv) for lv in frame_plan.levels],
            "reach_floor": floor, "ambient_ratio": ambient, "halo": halo(pattern, params),
        }
        outputs = [OutputSpec("depth", (h, w)), OutputSpec("blur", (h, w)),
                   OutputSpec("confidence", (h, w), fill_value=0.0)]
        return MethodPlan(halo(pattern, params), outputs, compute, parameters,
                          manifest.depth_unit, wants_origin=True)
