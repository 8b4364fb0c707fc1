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
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy

from kernels import BackendSpec, get_backend
from kernels.calibration import BlurSlopeFit, fit_blur_slope
from kernels.focus import depth_from_focus
from kernels.geometric.reference import k_pairs
from kernels.noise import stack_noise_sigma
from pipeline.config import PipelineConfig
from pipeline.errors import InputError
from pipeline.store.manifest import FocusSweep

if TYPE_CHECKING:
    from pipeline.methods.base import StackContext


def calibrate_blur_slope(context: StackContext, manifest: FocusSweep,
                         config: PipelineConfig, backend: BackendSpec) -> dict[str, Any]:
    """``{"blur_slope": c, ...diagnostics}`` for an uncalibrated stage sweep."""
    cfg, geo = config.calibration, config.geometric
    context.need_neighbours("calibrating the blur slope")
    n = context.shape[0]
    z = manifest.focus_positions()
    k = cfg.pair_step
    if not 1 <= k < n:
        raise InputError("calibration.pair_step", f"must be in [1, {n - 1}], got {k}")
    crop = context.central_crop(cfg.crop)
    noise = stack_noise_sigma(crop)
    focus = depth_from_focus(crop, z, config.dff.params(), noise).position
    # pixels whose focus varies by more than a frame step over the search window see a mix of
    # blurs; they would flatten the fit, so they do not vote
    size = 2 * geo.window_radius + 1
    span = scipy.ndimage.maximum_filter(focus, size) - scipy.ndimage.minimum_filter(focus, size)
    step = float(np.mean(np.abs(np.diff(z))))
    focus = np.where(span <= cfg.max_focus_span * step, focus, np.nan)
    # centred windows: a pair's Δσ is judged where the focus is flat, so no shifting is needed
    params = replace(geo.params(), shiftable_windows=False)
    search = get_backend(backend).search_stack
    # only pairs centred where some pixel of the crop is near focus can vote
    finite = focus[np.isfinite(focus)]
    if finite.size == 0:
        raise InputError("blur_slope", "self-calibration failed: the central crop has no flat "
                                       "textured area; give --blur-slope or use --method dff")
    lo, hi = np.percentile(finite, [1, 99]) + np.array([-1, 1]) * cfg.band * step
    pairs = [(i, j) for i, j in k_pairs(n, k) if lo <= 0.5 * (z[i] + z[j]) <= hi]
    bound = cfg.max_blur
    while True:
        found = search(crop, pairs, [(-bound, bound)] * len(pairs), geo.bank(bound), params,
                       noise)
        try:
            fit: BlurSlopeFit = fit_blur_slope(found.delta_sigma, found.confidence, pairs, z,
                                               focus, bound, cfg.band, cfg.min_confidence)
        except ValueError as e:
            raise InputError("blur_slope", f"self-calibration failed: {e}; give --blur-slope "
                                           "or use --method dff") from None
        reach = fit.blur_slope * step * math.sqrt(2 * k * cfg.band)
        if reach <= 0.8 * bound or 2 * bound > cfg.max_blur_limit:
            break
        bound *= 2
    return {**fit.as_dict(), "source": "self-calibrated", "pair_step": k,
            "search_bound_px": bound, "crop": cfg.crop}
