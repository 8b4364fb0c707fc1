"""From a validated manifest to the optics objects of :mod:`kernels.optics`."""

from __future__ import annotations

from typing import Any

import numpy as np

from kernels.optics import ImageDistanceSweep, StageSweep, Sweep, ThinLens
from pipeline.errors import InputError, optics_errors


def is_calibrated(manifest: dict[str, Any], blur_slope: float | None = None) -> bool:
    """Whether blur can be turned into depth without estimating anything from the stack."""
    if manifest["sweep"] == "image_distance":
        return True
    return blur_slope is not None or "blur_slope_px" in manifest


def sweep_from_manifest(
    manifest: dict[str, Any], blur_slope: float | None = None, blur_floor: float = 0.0
) -> Sweep:
    """The sweep geometry; ``blur_slope`` (px per z-unit) overrides the manifest's."""
    with optics_errors():
        if manifest["sweep"] == "image_distance":
            o = manifest["optics"]
            lens = ThinLens(o["focal_length_mm"], o["lens_radius_mm"], o["rho_px_per_mm"])
            return ImageDistanceSweep(lens, tuple(f["image_distance_mm"]
                                                  for f in manifest["frames"]))
        slope = blur_slope if blur_slope is not None else manifest.get("blur_slope_px")
        if slope is None:
            raise InputError("blur_slope", "uncalibrated stage sweep: give --blur-slope "
                                           "(px of blur per z-unit), or let --method "
                                           "geometric calibrate it, or use --method dff")
        return StageSweep(tuple(f["stage_z"] for f in manifest["frames"]), float(slope),
                          blur_floor, manifest.get("z_unit", "frame"))


def working_range(manifest: dict[str, Any], sweep: Sweep | None = None) -> tuple[float, float]:
    """The manifest's working range, or the sweep's focus range widened by half a step."""
    key = "depth_range_mm" if manifest["sweep"] == "image_distance" else "z_range"
    if key in manifest:
        lo, hi = manifest[key]
        return float(lo), float(hi)
    if manifest["sweep"] == "image_distance":
        assert sweep is not None
        focus = np.sort(sweep.focus_depths())
    else:
        focus = np.sort([f["stage_z"] for f in manifest["frames"]])
    half = 0.5 * float(np.mean(np.diff(focus)))
    return float(focus[0] - half), float(focus[-1] + half)
