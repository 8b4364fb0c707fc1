"""Depth methods behind ``dfd depth --method``. Adding a method is adding an entry here."""

from __future__ import annotations

from typing import Any

from pipeline.errors import InputError
from pipeline.methods.base import DepthMethod, MethodPlan
from pipeline.methods.dff import DffMethod
from pipeline.methods.geometric import GeometricMethod
from pipeline.methods.mrf import MRFMethod
from pipeline.store.sweeps import is_calibrated

METHODS: dict[str, type[DepthMethod]] = {
    GeometricMethod.name: GeometricMethod,
    DffMethod.name: DffMethod,
    MRFMethod.name: MRFMethod,
}


def default_method(manifest: dict[str, Any], blur_slope: float | None = None) -> str:
    """CONTRACT §3: ``geometric`` for calibrated sweeps, depth from focus for uncalibrated ones
    (a stage sweep without a blur slope: no optics turn blur into depth)."""
    return GeometricMethod.name if is_calibrated(manifest, blur_slope) else DffMethod.name


def resolve_method_name(name: str | None, manifest: dict[str, Any],
                        blur_slope: float | None = None) -> str:
    """``None`` or ``"auto"`` picks :func:`default_method`; anything else must be known."""
    return default_method(manifest, blur_slope) if name in (None, "auto") else name


def get_method(name: str) -> DepthMethod:
    if name not in METHODS:
        raise InputError("--method", f"unknown method {name!r} (known: {', '.join(METHODS)})")
    return METHODS[name]()


__all__ = ["METHODS", "DepthMethod", "MethodPlan", "default_method", "get_method",
           "resolve_method_name"]
