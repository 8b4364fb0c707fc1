"""Depth methods behind ``dfd depth --method``. Adding a method is adding an entry here.

With ``--method auto`` (the default) the store's manifest picks one
(:meth:`pipeline.store.manifest.Manifest.default_method`): ``geometric`` for calibrated sweeps,
``dff`` for uncalibrated ones, ``defocus-map`` for single images, ``stereo`` for views dumps,
``structured-light`` for projected stripes.
"""

from __future__ import annotations

from pipeline.errors import InputError
from pipeline.methods.base import DepthMethod, MethodPlan
from pipeline.methods.defocus_map import DefocusMapMethod
from pipeline.methods.dff import DffMethod
from pipeline.methods.geometric import GeometricMethod
from pipeline.methods.mrf import MRFMethod
from pipeline.methods.stereo import StereoMethod
from pipeline.methods.structured_light import StructuredLightMethod

METHODS: dict[str, type[DepthMethod]] = {
    GeometricMethod.name: GeometricMethod,
    DffMethod.name: DffMethod,
    MRFMethod.name: MRFMethod,
    DefocusMapMethod.name: DefocusMapMethod,
    StereoMethod.name: StereoMethod,
    StructuredLightMethod.name: StructuredLightMethod,
}


def get_method(name: str) -> DepthMethod:
    """The method called ``name``; an unknown one is an error naming ``--method``."""
    if name not in METHODS:
        raise InputError("--method", f"unknown method {name!r} (known: {', '.join(METHODS)})")
    return METHODS[name]()


__all__ = ["METHODS", "DepthMethod", "MethodPlan", "get_method"]
