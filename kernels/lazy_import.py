"""A module that is imported on first use, for libraries most commands never call.

``cv2 = LazyModule("cv2")`` at the top of a module costs nothing; the first attribute read
(``cv2.GaussianBlur``) imports OpenCV, which takes about 0.07 s. The import goes through
:func:`importlib.import_module`, whose per-module lock makes a first use from several threads
at once safe: every thread waits for the one import and gets the finished module.
(``importlib.util.LazyLoader``, and ``lazy_loader`` built on it, let the other threads see a
half-initialised module on Python 3.11.)
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any


class LazyModule:
    """Stands for module ``name`` and imports it when an attribute is first read."""

    def __init__(self, name: str) -> None:
        self._name = name
        self._module: ModuleType | None = None

    def __getattr__(self, attr: str) -> Any:
        module = self._module
        if module is None:
            module = self._module = importlib.import_module(self._name)
        return getattr(module, attr)
