"""The regular-grid mesh of a (sampled) height grid, produced band by band.

A full-resolution mesh of a 4096 × 4096 depth map has 16.7 M vertices and 33 M triangles;
held whole with its normals and the temporaries of building it, that is several GB. This
source never holds more than one band of rows: each pass over the grid recomputes the band's
triangles with :func:`kernels.surface.grid_faces` and the discontinuity test, which is cheap
next to writing them. Passes:

1. construction: which vertices some kept triangle uses (a boolean grid) and the face count;
2. :meth:`GridMeshSource.vertex_chunks`: positions, normals (from the triangles of the band
   and one row either side, so they equal the whole-grid normals), colours and UVs;
3. :meth:`GridMeshSource.face_chunks`: triangles renumbered to the written vertices.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
from numpy.typing import NDArray

from kernels.surface import (
    SampledGrid,
    grid_faces,
    pixel_xy,
    surface_face_mask,
    texture_uv,
    typical_rise,
    vertex_normals,
)
from pipeline.surface.mesh_io import VertexChunk

BAND_ROWS = 128


class GridMeshSource:
    """Vertices and triangles of the regular-grid mesh of ``grid``, streamed in row bands.

    Faces go by :func:`kernels.surface.surface_face_mask` (steep and, when ``jump_ratio > 0``,
    abrupt against the :func:`~kernels.surface.typical_rise` of the grid). ``keep_isolated``
    keeps valid samples that no triangle uses (for point clouds); otherwise only vertices of
    kept triangles are written.
    """

    def __init__(self, grid: SampledGrid, image_shape: tuple[int, int], scale: float,
                 colors: NDArray[np.uint8], max_slope_deg: float | None,
                 max_jump: float | None, jump_ratio: float = 0.0, keep_isolated: bool = False,
                 band_rows: int = BAND_ROWS, on_band: Callable[[], None] | None = None) -> None:
        self.grid = grid
        self.image_shape = image_shape
        self.scale = scale
        self.colors = colors
        self.max_slope_deg = max_slope_deg
        self.max_jump = max_jump
        self.band_rows = max(1, int(band_rows))
        self.on_band = on_band or (lambda: None)
        self._bounds = set(self._bands(grid.shape[0] - 1))
        self.jump_ratio = jump_ratio
        self.rise = (typical_rise(grid.height) if max_slope_deg and jump_ratio > 0 else None)
        hb, wb = grid.shape
        self.used = np.isfinite(grid.height) if keep_isolated else np.zeros((hb, wb), bool)
        self.n_faces = 0
        self._keep: dict[int, NDArray[np.bool_]] = {}  # per band: which candidates survive
        for a, b in self._bands(hb - 1):
            faces = self._faces(a, b)
            self.n_faces += len(faces)
            if not keep_isolated:
                self.used.ravel()[faces.ravel()] = True
            self.on_band()
        counts = self.used.sum(axis=1)
        self.row_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.n_vertices = int(self.row_offsets[-1])

    def _bands(self, n_rows: int) -> Iterator[tuple[int, int]]:
        for a in range(0, max(n_rows, 0), self.band_rows):
            yield a, min(a + self.band_rows, n_rows)

    def positions(self, a: int, b: int) -> NDArray[np.float64]:
        """Positions of sample rows ``[a, b)``, ``(rows·W, 3)``; NaN height where invalid."""
        g = self.grid
        x, y = pixel_xy(g.row[a:b], g.col[a:b], self.image_shape[0], self.scale)
        return np.stack([x.ravel(), y.ravel(), g.height[a:b].ravel().astype(np.float64)], 1)

    def _faces(self, a: int, b: int) -> NDArray[np.int64]:
        """Kept triangles of the quads whose top row is in ``[a, b)``, as flat grid indices.

        The discontinuity test of a band is done once; the passes after the first reuse its
        keep-mask (one byte per candidate triangle)."""
        top, bottom = a, min(b + 1, self.grid.shape[0])
        h = self.grid.height[top:bottom]
        faces = grid_faces(np.isfinite(h), h)
        if len(faces) == 0:
            return faces
        cached = (a, b) in self._bounds and a in self._keep
        if cached:
            keep = self._keep[a]
        else:
            rise = None if self.rise is None else self.rise[top:bottom].ravel()
            keep = surface_face_mask(self.positions(top, bottom), faces, self.max_slope_deg,
                                     self.max_jump, vertex_rise=rise,
                                     jump_ratio=self.jump_ratio)
            if (a, b) in self._bounds:
                self._keep[a] = keep
        return faces[keep] + top * self.grid.shape[1]

    def vertex_chunks(self) -> Iterator[VertexChunk]:
        hb, wb = self.grid.shape
        for a, b in self._bands(hb):
            lo, hi = max(a - 1, 0), min(b + 1, hb)
            pos = self.positions(lo, hi)
            # the quads touching rows [a, b): the row above the band, then the band's own
            parts = ([self._faces(a - 1, a)] if a > 0 else []) + [self._faces(a, min(b, hb - 1))]
            faces = np.concatenate(parts) - lo * wb
            normals = vertex_normals(np.nan_to_num(pos), faces)
            sel = np.flatnonzero(self.used[a:b].ravel()) + (a - lo) * wb
            rows = self.grid.row[lo:hi].ravel()[sel]
            cols = self.grid.col[lo:hi].ravel()[sel]
            ri, ci = rows.astype(np.intp), cols.astype(np.intp)
            self.on_band()
            yield VertexChunk(pos[sel].astype(np.float32), normals[sel],
                              self.colors[ri, ci], texture_uv(rows, cols, self.image_shape))

    def face_chunks(self) -> Iterator[NDArray[np.int64]]:
        hb, wb = self.grid.shape
        for a, b in self._bands(hb - 1):
            faces = self._faces(a, b)
            ids = np.cumsum(self.used[a : b + 1].ravel()) - 1 + self.row_offsets[a]
            self.on_band()
            yield ids[faces - a * wb]


def band_count(rows: int, faces: bool = True, band_rows: int = BAND_ROWS) -> int:
    """Progress steps of writing a grid mesh of ``rows`` sample rows: the counting pass, the
    vertices, and (for a mesh rather than a point cloud) the faces."""
    per = -(-max(rows - 1, 0) // band_rows)
    return per * (2 if faces else 1) + -(-rows // band_rows)
