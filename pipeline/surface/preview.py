"""``dfd mesh --preview out.png``: a shaded, textured view of the surface.

Rendered by :mod:`kernels.rasterize` (no GPU or display needed) from the front-right
(``preview_azimuth`` 30°) and above (``preview_elevation`` 35°), lit by a key light from the
upper left and a fill from the right, on a grey gradient, with a caption. The surface stands on
a clay plinth (its outline and the rims of holes extruded to a base plane), which shows its
heights even where the texture and the shading alone would not.

Heights are exaggerated for the view only (the mesh file keeps true scale). ``auto`` leaves a
surface at true scale when its relief (0.5–99.5 percentile of height) is between 10 % and
150 % of its larger lateral extent; otherwise it scales the relief to about 25 % of the extent,
rounded to 1, 2 or 5 × a power of ten. A flat microscope sample (say 50 µm of relief over
5 mm) is thus shown ×5; the demo's 0.34 mm over 1.8 mm is shown at true scale.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from kernels.rasterize import render_mesh
from kernels.surface import vertex_normals
from pipeline.store.atomic import replace_files
from pipeline.surface.mesh_io import MeshData


def auto_exaggeration(positions: NDArray) -> float:
    """The preview's height factor (see the module docstring)."""
    p = np.asarray(positions, np.float64)
    if len(p) < 2:
        return 1.0
    lo, hi = np.percentile(p[:, 2], [0.5, 99.5])
    relief = hi - lo
    extent = max(np.ptp(p[:, 0]), np.ptp(p[:, 1]))
    if relief <= 0 or extent <= 0:
        return 1.0
    ratio = relief / extent
    if 0.10 <= ratio <= 1.5:
        return 1.0
    return nice_number(0.25 / ratio)


def nice_number(x: float) -> float:
    """The nearest of 1, 2, 5 × 10^k to ``x`` (in log scale)."""
    k = math.floor(math.log10(x))
    candidates = [m * 10.0**e for e in (k - 1, k, k + 1) for m in (1, 2, 5)]
    return min(candidates, key=lambda c: abs(math.log(c / x)))


def exaggerate(mesh: MeshData, factor: float) -> tuple[NDArray, NDArray]:
    """Positions with heights × ``factor`` and the normals that go with them (the inverse
    transpose of ``diag(1, 1, factor)``)."""
    pos = mesh.positions.astype(np.float64).copy()
    pos[:, 2] *= factor
    n = mesh.normals.astype(np.float64).copy()
    n[:, 2] /= factor
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return pos, n.astype(np.float32)


def with_plinth(positions: NDArray, normals: NDArray, faces: NDArray, colors: NDArray,
                uv: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray, NDArray]:
    """The mesh standing on a plinth: every boundary edge (used by one face: the outline and
    the rims of holes and gaps) is extruded down to a base plane below the lowest point.

    A surface seen from above gives few depth cues; its walls show the heights at a glance (a
    tilted plane becomes a wedge, gaps between a staircase's terraces become risers). The walls
    get their own vertices (tops and bottoms), so their normals do not bend the surface's.
    Returns positions, normals, faces, colours, UVs and a per-face flag for the clay walls.
    """
    f = np.asarray(faces, np.int64)
    n = len(positions)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    _, inverse, counts = np.unique(key[:, 0] * n + key[:, 1], return_inverse=True,
                                   return_counts=True)
    boundary = edges[counts[inverse] == 1]
    corners = np.unique(boundary)
    c = corners.size
    top = np.full(n, -1, np.int64)
    top[corners] = n + np.arange(c)
    bottom = top + c
    z = positions[:, 2]
    extent = max(np.ptp(positions[:, 0]), np.ptp(positions[:, 1]))
    low = positions[corners].copy()
    low[:, 2] = float(z.min()) - max(0.04 * extent, 0.1 * float(np.ptp(z)))
    a, b = boundary[:, 0], boundary[:, 1]
    walls = np.concatenate([np.stack([top[a], bottom[a], bottom[b]], 1),
                            np.stack([top[a], bottom[b], top[b]], 1)])
    pos = np.concatenate([positions, positions[corners], low])
    wall_normals = vertex_normals(pos, walls)[n:]
    return (pos, np.concatenate([normals, wall_normals]).astype(np.float32),
            np.concatenate([f, walls]), np.concatenate([colors, colors[corners], colors[corners]]),
            np.concatenate([uv, uv[corners], uv[corners]]),
            np.concatenate([np.zeros(len(f), bool), np.ones(len(walls), bool)]))


def write_preview(path: Path, mesh: MeshData, texture: NDArray[np.uint8], opts,
                  units: str, caption: str) -> float:
    """Render ``mesh`` to ``path`` (PNG, atomically); returns the height factor used."""
    from PIL import Image, ImageDraw, ImageFont

    factor = (auto_exaggeration(mesh.positions) if opts.z_exaggeration == "auto"
              else float(opts.z_exaggeration))
    pos, normals = exaggerate(mesh, factor)
    pos, normals, faces, colors, uv, plain = with_plinth(pos, normals, mesh.faces, mesh.colors,
                                                         mesh.uv)
    image = render_mesh(pos, faces, normals, opts.preview_width, opts.preview_height,
                        colors=colors, uv=uv, texture=texture, plain=plain,
                        azimuth_deg=opts.preview_azimuth, elevation_deg=opts.preview_elevation)
    p = mesh.positions
    extent = (f"{np.ptp(p[:, 0]):.3g} x {np.ptp(p[:, 1]):.3g} x {np.ptp(p[:, 2]):.3g}"
              if len(p) else "empty")
    lines = [caption, f"extent {extent} ({units}); heights x{factor:g} in this view"]
    img = Image.fromarray(image)
    draw = ImageDraw.Draw(img)
    size = max(12, opts.preview_height // 60)
    font = ImageFont.load_default(size=size)
    y = opts.preview_height - (len(lines) * (size + 6)) - 8
    for line in lines:
        draw.text((12, y), line, fill=(30, 32, 36), font=font)
        y += size + 6
    with replace_files(path) as (tmp,):
        img.save(tmp, format="PNG")
    return factor
