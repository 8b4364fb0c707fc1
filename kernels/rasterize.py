"""A small software renderer for mesh previews: perspective camera, z-buffer, textured Lambert.

Open3D's offscreen renderer needs an EGL or Vulkan driver, which a headless machine without a
GPU does not have; this renderer needs only NumPy. It is a deferred renderer:

1. :func:`look_at` / :func:`project` put vertices in camera space and on the screen;
2. :func:`rasterize` finds, for every pixel centre, the nearest triangle covering it and the
   perspective-correct barycentric coordinates there (edge functions, a z-buffer resolved by
   sorting fragments, triangles grouped by screen size so each group is one vectorised pass);
3. :func:`shade` interpolates normals and texture coordinates (or vertex colours) per pixel and
   lights them: two directional lights (key and fill) with Lambert diffuse, a little ambient and
   Blinn-Phong specular, computed in linear light and written as sRGB.

Everything is arrays in, arrays out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

# Candidate pixels evaluated per vectorised pass (bounds the temporaries to ~100 MB).
FRAGMENT_BATCH = 1 << 22
CLAY = (0.42, 0.43, 0.45)  # linear albedo of untextured faces
# Triangles are grouped by the width and the height of their screen bounding box; a group of
# W × H tests W·H candidate pixels per triangle, so classes grow by about √2 to waste at most
# half of them in each direction (tall thin triangles, such as a preview's plinth walls, test
# their own box, not the square around it).
SIZE_CLASSES = (0, 1, 2, 3, 4, 5, 6, 8, 11, 16, 23, 32, 45, 64, 91, 128, 181, 256)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: world-to-camera rotation ``R`` (rows: right, down, forward), centre
    ``eye``, focal length ``f`` and principal point ``(cx, cy)`` in pixels."""

    rotation: NDArray[np.float64]
    eye: NDArray[np.float64]
    f: float
    cx: float
    cy: float
    width: int
    height: int


def look_at(eye: NDArray, target: NDArray, up: NDArray = (0.0, 0.0, 1.0)) -> NDArray:
    """Rotation whose rows are the camera's right, down and forward axes in world space."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        right = np.cross(forward, (0.0, 1.0, 0.0))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def orbit_camera(vertices: NDArray, width: int, height: int, azimuth_deg: float = 30.0,
                 elevation_deg: float = 35.0, distance: float = 3.0,
                 margin: float = 0.06) -> Camera:
    """A camera orbiting the vertices' bounding box, framed to fit with ``margin`` on each side.

    ``azimuth`` turns from in front (the ``−Y`` side, the bottom of the image) towards ``+X``;
    ``elevation`` is the angle above the ``XY`` plane; ``distance`` is in bounding-sphere radii.
    """
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-12)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    direction = np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el),
                          math.sin(el)])
    eye = centre + distance * radius * direction
    rot = look_at(eye, centre)
    cam = (v - eye) @ rot.T
    u, w = cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2]
    du, dw = max(np.ptp(u), 1e-12), max(np.ptp(w), 1e-12)
    f = min(width * (1 - 2 * margin) / du, height * (1 - 2 * margin) / dw)
    cx = width / 2 - f * (u.min() + u.max()) / 2
    cy = height / 2 - f * (w.min() + w.max()) / 2
    return Camera(rot, eye, float(f), float(cx), float(cy), width, height)


def project(vertices: NDArray, camera: Camera) -> NDArray[np.float64]:
    """Screen ``(x, y)`` in pixels (``y`` down) and camera depth, shape ``(n, 3)``."""
    cam = (np.asarray(vertices, np.float64) - camera.eye) @ camera.rotation.T
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = camera.f * cam[:, 0] / z + camera.cx
        y = camera.f * cam[:, 1] / z + camera.cy
    return np.stack([x, y, z], axis=1)


def rasterize(screen: NDArray, faces: NDArray, width: int, height: int
              ) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """Nearest visible triangle per pixel: ``(face id (H, W), −1 for none; barycentrics
    (H, W, 3))``. Pixel ``(i, j)`` is sampled at its centre ``(j + ½, i + ½)``; triangles are
    two-sided; barycentrics are perspective-correct."""
    s = np.asarray(screen, np.float64)
    f = np.asarray(faces, np.int64)
    p = s[f]  # (m, 3 corners, xyz)
    ok = np.all(p[:, :, 2] > 0, axis=1) & np.all(np.isfinite(p), axis=(1, 2))
    x0 = np.floor(p[:, :, 0].min(axis=1) - 0.5) + 1
    x1 = np.floor(p[:, :, 0].max(axis=1) - 0.5)
    y0 = np.floor(p[:, :, 1].min(axis=1) - 0.5) + 1
    y1 = np.floor(p[:, :, 1].max(axis=1) - 0.5)
    x0, y0 = np.maximum(x0, 0), np.maximum(y0, 0)
    x1, y1 = np.minimum(x1, width - 1), np.minimum(y1, height - 1)
    ok &= (x1 >= x0) & (y1 >= y0)
    box_w = np.where(ok, x1 - x0 + 1, 0).astype(np.int64)
    box_h = np.where(ok, y1 - y0 + 1, 0).astype(np.int64)
    # Edge functions w_k(x, y) = A_k·x + B_k·y + C_k, normalised by the signed area so that
    # inside a triangle all three are in [0, 1] and they are its screen barycentrics.
    xs, ys = p[:, :, 0], p[:, :, 1]
    area = (xs[:, 1] - xs[:, 0]) * (ys[:, 2] - ys[:, 0]) - (ys[:, 1] - ys[:, 0]) * (
        xs[:, 2] - xs[:, 0])
    ok &= np.abs(area) > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(ok, 1.0 / area, 0.0)
    coef = np.empty((len(f), 3, 3))
    for k, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):
        coef[:, k, 0] = -(ys[:, j] - ys[:, i]) * inv
        coef[:, k, 1] = (xs[:, j] - xs[:, i]) * inv
        coef[:, k, 2] = ((ys[:, j] - ys[:, i]) * xs[:, i] - (xs[:, j] - xs[:, i]) * ys[:, i]) * inv
    inv_z = 1.0 / np.where(ok[:, None], p[:, :, 2], 1.0)
    frags = []
    classes = np.asarray(SIZE_CLASSES)
    column, row = np.searchsorted(classes, box_w), np.searchsorted(classes, box_h)
    fits = ok & (column < len(classes)) & (row < len(classes))
    group = np.where(fits, column * len(classes) + row, -1)
    for g in np.unique(group[group >= 0]):  # boxes of one width class and one height class
        ids = np.flatnonzero(group == g)
        side_x, side_y = int(classes[g // len(classes)]), int(classes[g % len(classes)])
        dy, dx = np.divmod(np.arange(side_x * side_y), side_x)
        per = max(1, FRAGMENT_BATCH // (side_x * side_y))
        for k in range(0, ids.size, per):
            frags.append(_fragments(ids[k : k + per], x0, x1, y0, y1, dx, dy, coef, inv_z,
                                    width))
    for i in np.flatnonzero(ok & ~fits):  # rare: one pass per very large triangle
        side_x, side_y = int(box_w[i]), int(box_h[i])
        dy, dx = np.divmod(np.arange(side_x * side_y), side_x)
        frags.append(_fragments(np.array([i]), x0, x1, y0, y1, dx, dy, coef, inv_z, width))
    face_id = np.full(height * width, -1, np.int64)
    bary = np.zeros((height * width, 3), np.float32)
    if frags:
        pix, depth, fid, b = (np.concatenate(parts) for parts in zip(*frags, strict=True))
        zbuf = np.full(height * width, np.inf, np.float32)
        np.minimum.at(zbuf, pix, depth)
        win = depth == zbuf[pix]  # exact ties (shared edges) are equally right: the
        np.maximum.at(face_id, pix[win], fid[win])  # highest face id takes the pixel, in
        win &= fid == face_id[pix]  # whatever order the fragments came
        bary[pix[win]] = b[win]
    return face_id.reshape(height, width), bary.reshape(height, width, 3)


def _fragments(ids, x0, x1, y0, y1, dx, dy, coef, inv_z, width):
    """Pixels of the triangles ``ids`` inside them: (pixel, depth, face, barycentrics)."""
    px = x0[ids, None] + dx[None, :]
    py = y0[ids, None] + dy[None, :]
    cx = (px + 0.5).astype(np.float32)
    cy = (py + 0.5).astype(np.float32)
    c = coef[ids].astype(np.float32)
    inside = (px <= x1[ids, None]) & (py <= y1[ids, None])
    lam = []
    for k in range(3):
        w = c[:, k, 0:1] * cx + c[:, k, 1:2] * cy + c[:, k, 2:3]
        inside &= w >= -1e-6
        lam.append(w)
    sel = np.nonzero(inside)
    iz = inv_z[ids].astype(np.float32)
    q = [lam[k][sel] * iz[sel[0], k] for k in range(3)]
    total = q[0] + q[1] + q[2]  # 1/z, affine on screen
    bary = np.stack([q[0] / total, q[1] / total, q[2] / total], axis=1)
    pix = py[sel] * width + px[sel]
    return pix.astype(np.int64), (1 / total).astype(np.float32), ids[sel[0]], bary


def srgb_to_linear(c: NDArray) -> NDArray[np.float32]:
    c = np.asarray(c, np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(c: NDArray) -> NDArray[np.float32]:
    c = np.clip(np.asarray(c, np.float32), 0, 1)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055).astype(np.float32)


_TO_LINEAR = srgb_to_linear(np.arange(256) / 255.0)
_LEVELS = 4096
_TO_SRGB8 = (linear_to_srgb(np.arange(_LEVELS) / (_LEVELS - 1)) * 255 + 0.5).astype(np.uint8)


def to_srgb8(linear: NDArray) -> NDArray[np.uint8]:
    """Linear light in [0, 1] to sRGB bytes (through a 4096-entry table)."""
    q = np.clip(np.asarray(linear, np.float32) * (_LEVELS - 1) + 0.5, 0, _LEVELS - 1)
    return _TO_SRGB8[q.astype(np.int32)]


def sample_texture(texture: NDArray[np.uint8], uv: NDArray) -> NDArray[np.float32]:
    """Bilinear lookup of an ``(H, W, 3)`` uint8 texture at OBJ coordinates (``v`` up), in
    linear light (only the texels read are converted)."""
    th, tw = texture.shape[:2]
    x = np.clip(uv[:, 0] * tw - 0.5, 0, tw - 1)
    y = np.clip((1 - uv[:, 1]) * th - 0.5, 0, th - 1)
    xi, yi = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    xj, yj = np.minimum(xi + 1, tw - 1), np.minimum(yi + 1, th - 1)
    fx, fy = (x - xi)[:, None], (y - yi)[:, None]

    def texel(r, c):
        return _TO_LINEAR[texture[r, c]]

    return ((1 - fy) * ((1 - fx) * texel(yi, xi) + fx * texel(yi, xj))
            + fy * ((1 - fx) * texel(yj, xi) + fx * texel(yj, xj))).astype(np.float32)


def shade(face_id: NDArray, bary: NDArray, faces: NDArray, vertices: NDArray,
          normals: NDArray, camera: Camera, colors: NDArray | None = None,
          uv: NDArray | None = None, texture: NDArray | None = None,
          plain: NDArray | None = None,
          background: tuple[tuple[float, float, float], tuple[float, float, float]] = (
              (0.90, 0.92, 0.95), (0.62, 0.65, 0.70))) -> NDArray[np.uint8]:
    """Light the rasterized mesh; returns an ``(H, W, 3)`` sRGB uint8 image.

    Albedo comes from ``texture`` at interpolated ``uv`` when both are given, else from vertex
    ``colors`` (uint8), else a neutral clay grey; faces flagged in ``plain`` are always clay.
    The key light comes from the camera's upper left, the fill from its right; normals facing
    away from the camera are flipped (two-sided).
    Background: a vertical gradient from ``background[0]`` (top) to ``background[1]``.
    """
    h, w = face_id.shape
    top, bottom = (np.asarray(c, np.float32) for c in background)
    t = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
    image = np.broadcast_to(srgb_to_linear((1 - t) * top + t * bottom), (h, w, 3)).copy()
    hit = face_id >= 0
    if not hit.any():
        return to_srgb8(image)
    fid = face_id[hit]
    b = bary[hit][:, :, None]
    corners = np.asarray(faces)[fid]
    n = (b * np.asarray(normals, np.float32)[corners]).sum(axis=1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    pos = (b * np.asarray(vertices, np.float32)[corners]).sum(axis=1)
    view = camera.eye.astype(np.float32) - pos
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
    n = np.where((n * view).sum(axis=1, keepdims=True) < 0, -n, n)
    if texture is not None and uv is not None:
        p_uv = (b * np.asarray(uv, np.float32)[corners]).sum(axis=1)
        albedo = sample_texture(texture, p_uv)
    elif colors is not None:
        albedo = (b * _TO_LINEAR[np.asarray(colors, np.uint8)][corners]).sum(axis=1)
    else:
        albedo = np.full((fid.size, 3), CLAY, np.float32)
    if plain is not None:
        albedo[np.asarray(plain)[fid]] = CLAY
    right, down, forward = camera.rotation
    key = _unit(-forward + 0.9 * (-right) + 1.1 * (-down)).astype(np.float32)
    fill = _unit(-forward + 1.2 * right - 0.2 * down).astype(np.float32)
    diffuse = (0.78 * np.clip(n @ key, 0, None) + 0.30 * np.clip(n @ fill, 0, None)
               + 0.16)[:, None]
    half = view + key[None, :]
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
    spec = 0.10 * np.clip((n * half).sum(axis=1), 0, None)[:, None] ** 40
    image[hit] = albedo * diffuse + spec
    return to_srgb8(image)


def _unit(v: NDArray) -> NDArray[np.float64]:
    return v / np.linalg.norm(v)


def render_mesh(vertices: NDArray, faces: NDArray, normals: NDArray, width: int, height: int,
                colors: NDArray | None = None, uv: NDArray | None = None,
                texture: NDArray | None = None, plain: NDArray | None = None,
                azimuth_deg: float = 30.0, elevation_deg: float = 35.0,
                supersample: int = 2) -> NDArray[np.uint8]:
    """A shaded view of a mesh, ``(height, width, 3)`` uint8, anti-aliased by rendering at
    ``supersample``× and averaging (in linear light). ``plain`` flags faces drawn in clay."""
    ss = max(1, int(supersample))
    cam = orbit_camera(vertices, width * ss, height * ss, azimuth_deg, elevation_deg)
    face_id, bary = rasterize(project(vertices, cam), faces, width * ss, height * ss)
    big = shade(face_id, bary, faces, vertices, normals, cam, colors, uv, texture, plain)
    if ss == 1:
        return big
    small = _TO_LINEAR[big].reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
    return to_srgb8(small)
