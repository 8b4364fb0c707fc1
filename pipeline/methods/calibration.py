"""Self-calibrating the blur slope of an uncalibrated stage sweep for the geometric method.

A stage sweep without ``blur_slope_px`` (and no ``--blur-slope``) has no optics that turn blur
into depth. The geometric method then measures ``Δσ`` for pairs ``K_c`` frames apart on a
central crop, over a generous fixed interval ``[−S, S]`` px, finds each pixel's focus roughly by
depth from focus, and fits ``c`` by :func:`kernels.calibration.fit_blur_slope`. When the fitted
``c`` says the pairs near focus reach the interval's ends, ``S`` doubles and it runs again.
The result and its diagnostics go into the depth provenance.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import ndimage

from kernels import get_backend
from kernels.calibration import BlurSlopeFit, fit_blur_slope
from kernels.focus import FocusParams, depth_from_focus
from kernels.geometric.reference import GeometricParams, k_pairs
from kernels.noise import stack_noise_sigma
from kernels.scale_space import BlurBank
from pipeline.errors import InputError

if TYPE_CHECKING:
    from pipeline.methods.base import StackContext

DEFAULTS = {"crop": 192, "pair_step": 2, "band": 4.0, "max_blur": 6.0, "max_blur_limit": 24.0,
            "min_confidence": 0.1, "max_focus_span": 1.0}


def calibrate_blur_slope(context: StackContext, config: dict[str, Any]) -> dict[str, Any]:
    """``{"blur_slope": c, ...diagnostics}`` for an uncalibrated stage sweep."""
    cfg = {**DEFAULTS, **config.get("calibration", {})}
    geo = config["geometric"]
    n = context.shape[0]
    z = np.array([f["stage_z"] for f in context.manifest["frames"]], np.float64)
    k = int(cfg["pair_step"])
    if not 1 <= k < n:
        raise InputError("calibration.pair_step", f"must be in [1, {n - 1}], got {k}")
    crop = context.central_crop(int(cfg["crop"]))
    noise = stack_noise_sigma(crop)
    dff = {key: v for key, v in config.get("dff", {}).items()
           if key in FocusParams.__dataclass_fields__}
    focus = depth_from_focus(crop, z, FocusParams(**dff), noise).position
    # pixels whose focus varies by more than a frame step over the search window see a mix of
    # blurs; they would flatten the fit, so they do not vote
    size = 2 * int(geo["window_radius"]) + 1
    span = ndimage.maximum_filter(focus, size) - ndimage.minimum_filter(focus, size)
    step = float(np.mean(np.abs(np.diff(z))))
    focus = np.where(span <= float(cfg["max_focus_span"]) * step, focus, np.nan)
    params = GeometricParams(window_radius=int(geo["window_radius"]), points=int(geo["points"]),
                             epsilon=float(geo["epsilon"]),
                             noise_weight=float(geo["noise_weight"]),
                             precision_scale=float(geo["precision_scale"]))
    backend = get_backend(config["depth"]["backend"], config["depth"].get("threads"))
    # only pairs centred where some pixel of the crop is near focus can vote
    finite = focus[np.isfinite(focus)]
    if finite.size == 0:
        raise InputError("blur_slope", "self-calibration failed: the central crop has no flat "
                                       "textured area; give --blur-slope or use --method dff")
    lo, hi = np.percentile(finite, [1, 99]) + np.array([-1, 1]) * float(cfg["band"]) * step
    pairs = [(i, j) for i, j in k_pairs(n, k) if lo <= 0.5 * (z[i] + z[j]) <= hi]
    bound = float(cfg["max_blur"])
    while True:
        bank = BlurBank.covering(bound, ratio=float(geo["bank_ratio"]),
                                 sigma_min=float(geo["sigma_min"]),
                                 truncate=float(geo["truncate"]))
        found = backend.search_stack(crop, pairs, [(-bound, bound)] * len(pairs), bank, params,
                                     noise)
        try:
            fit: BlurSlopeFit = fit_blur_slope(found.delta_sigma, found.confidence, pairs, z,
                                               focus, bound, float(cfg["band"]),
                                               float(cfg["min_confidence"]))
        except ValueError as e:
            raise InputError("blur_slope", f"self-calibration failed: {e}; give --blur-slope "
                                           "or use --method dff") from None
        reach = fit.blur_slope * step * math.sqrt(2 * k * float(cfg["band"]))
        if reach <= 0.8 * bound or 2 * bound > float(cfg["max_blur_limit"]):
            break
        bound *= 2
    return {**fit.as_dict(), "source": "self-calibrated", "pair_step": k,
            "search_bound_px": bound, "crop": int(cfg["crop"])}
