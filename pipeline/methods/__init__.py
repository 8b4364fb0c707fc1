"""Depth methods behind ``dfd depth --method``. Adding a method is adding an entry here."""

from __future__ import annotations

from pipeline.errors import InputError
from pipeline.methods.base import DepthMethod, MethodPlan
from pipeline.methods.geometric import GeometricMethod
from pipeline.methods.mrf import MRFMethod

METHODS: dict[str, type[DepthMethod]] = {
    GeometricMethod.name: GeometricMethod,
    MRFMethod.name: MRFMethod,
}


def get_method(name: str) -> DepthMethod:
    if name not in METHODS:
        raise InputError("--method", f"unknown method {name!r} (known: {', '.join(METHODS)})")
    return METHODS[name]()


__all__ = ["METHODS", "DepthMethod", "MethodPlan", "get_method"]
