"""What every depth method provides to the depth stage, and what the stage tells it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import numpy as np
import zarr

from kernels.backends import BackendSpec
from pipeline.config import PipelineConfig
from pipeline.errors import InputError
from pipeline.store.layout import OutputSpec
from pipeline.store.manifest import FocusSweep, Manifest

TileCompute = Callable[[np.ndarray, tuple[slice, slice]], dict[str, np.ndarray]]


def intensity_scale(dtype: np.dtype) -> float:
    """Frames become float32 in [0, 1] for integer types; floats are taken as they are."""
    dtype = np.dtype(dtype)
    return 1.0 / np.iinfo(dtype).max if dtype.kind in "ui" else 1.0


@dataclass
class StackContext:
    """What a method may know of a stack before it sees any tile."""

    frames: zarr.Array
    manifest: Manifest

    @property
    def depth_unit(self) -> str:
        return self.manifest.depth_unit

    def focus_sweep(self, method: str) -> FocusSweep:
        """The manifest of a defocus stack, which the K-pair and focus methods need."""
        if not isinstance(self.manifest, FocusSweep):
            raise InputError("--method", f"{method} needs a focus sweep, not a "
                                         f"{self.manifest.sweep_kind!r} acquisition")
        return self.manifest

    def need_neighbours(self, method: str) -> None:
        """A focus measure compares each pixel with its neighbours: a frame of one pixel
        has none."""
        _, h, w = self.shape
        if h * w < 2:
            raise InputError("frames", f"{h}×{w} px: {method} needs frames of at least two "
                                       "pixels (a focus measure compares neighbours)")

    @property
    def shape(self) -> tuple[int, int, int]:
        n, h, w = self.frames.shape
        return int(n), int(h), int(w)

    @property
    def scale(self) -> float:
        return intensity_scale(self.frames.dtype)

    def raw_central_crop(self, side: int = 1024) -> np.ndarray:
        """A central ``side × side`` crop of every frame, as stored."""
        _, h, w = self.shape
        y0, x0 = max(0, (h - side) // 2), max(0, (w - side) // 2)
        return np.asarray(self.frames[:, y0 : y0 + side, x0 : x0 + side])

    def central_crop(self, side: int = 1024) -> np.ndarray:
        """A central ``side × side`` crop of every frame, as float32 in the working scale."""
        return self.raw_central_crop(side).astype(np.float32) * np.float32(self.scale)


@dataclass
class MethodPlan:
    """A method's answer: how far tiles must reach, what it writes, and the per-tile function.

    ``compute(block, inner)`` gets the raw frames of a tile plus halo, ``(N, h, w)``, and the
    tile's slices inside the block; it returns one array per output, cropped to the tile.
    It must be picklable, so process and distributed workers can run it.

    ``tile``: a tile side the method prefers (a multiple of the store's chunk; ``None``: the
    chunk). ``wants_origin``: ``compute`` also takes ``origin=(y0, x0)``, the image position of
    the block's first pixel (methods that couple pixels use it to match the whole image).
    """

    halo: int
    outputs: list[OutputSpec]
    compute: TileCompute
    parameters: dict[str, Any]
    depth_unit: str
    tile: int | None = None
    wants_origin: bool = False


class DepthMethod(Protocol):
    """A ``dfd depth --method``: from what is known before any tile, the per-tile plan.

    ``backend`` is the started backend (``auto`` resolved, threads set); every kernel call of
    the method's tiles gets it.
    """

    name: ClassVar[str]

    def plan(self, context: StackContext, config: PipelineConfig,
             backend: BackendSpec) -> MethodPlan: ...

