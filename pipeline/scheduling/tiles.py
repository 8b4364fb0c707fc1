"""Tiles aligned to the store's chunks, and the halos a per-pixel stage reads around them.

A stage computes each tile from a block that extends ``halo`` pixels beyond the tile on every
side, clipped at the image edge. At the true edge there is no padding: the kernel's own edge
rule applies there, exactly as on the whole image, so the tiled result equals the whole-array
result (the dask-image ``boundary="none"`` rule).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass


@dataclass(frozen=True)
class Tile:
    index: tuple[int, int]
    region: tuple[slice, slice]  # where the tile's results go in the image
    block: tuple[slice, slice]  # what the kernel reads: region plus halo, clipped
    inner: tuple[slice, slice]  # the region's position inside the block

    @property
    def shape(self) -> tuple[int, int]:
        return (self.region[0].stop - self.region[0].start,
                self.region[1].stop - self.region[1].start)


@dataclass(frozen=True)
class TileGrid:
    """Chunk-aligned tiles of an ``(H, W)`` image."""

    height: int
    width: int
    tile: int
    halo: int

    def __post_init__(self) -> None:
        if self.tile <= 0 or self.halo < 0:
            raise ValueError("tile must be > 0 and halo >= 0")

    @property
    def counts(self) -> tuple[int, int]:
        return -(-self.height // self.tile), -(-self.width // self.tile)

    def __len__(self) -> int:
        ny, nx = self.counts
        return ny * nx

    def __iter__(self) -> Iterator[Tile]:
        ny, nx = self.counts
        for ty in range(ny):
            for tx in range(nx):
                yield self.tile_at(ty, tx)

    def tile_at(self, ty: int, tx: int) -> Tile:
        region, block, inner = [], [], []
        for t, size in ((ty, self.height), (tx, self.width)):
            r0, r1 = t * self.tile, min((t + 1) * self.tile, size)
            b0, b1 = max(0, r0 - self.halo), min(size, r1 + self.halo)
            region.append(slice(r0, r1))
            block.append(slice(b0, b1))
            inner.append(slice(r0 - b0, r1 - b0))
        return Tile((ty, tx), tuple(region), tuple(block), tuple(inner))
