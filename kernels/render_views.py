"""Forward model for three-view dumps of deep scenes (thesis 003): planar layers, three
viewpoints on a baseline, one thin-lens focus per group, sensor noise.

- **Geometry.** A scene is a stack of planar :class:`Layer` s. A plane is affine in disparity:
  ``d(x, y) = a + b_x·x + b_y·y`` in centre-view pixels, ``d = f_px·B/Z`` (``Z`` in mm, ``B`` the
  baseline between neighbouring views). A point at centre-view ``x`` appears at ``x + d`` in the
  left view and ``x − d`` in the right one (CONTRACT §6), i.e. at ``x − v·d`` in view
  ``v ∈ {−1, 0, +1}``. Each view pixel is traced back onto every layer exactly,
  ``x_c = (x_v + v·(a + b_y·y)) / (1 − v·b_x)``, and the nearest layer (largest ``d``) whose mask
  holds it is seen: occlusions are exact, and each view sees what the others miss.
- **Texture.** A layer's texture is painted on its plane as the centre view sees it, sampled
  bilinearly at ``(x_c, y)`` and mirrored beyond its edges; a mask is sampled at the nearest
  pixel and is empty outside the frame. ``supersample`` averages ``n × n`` sub-pixel samples
  per pixel so that object edges are antialiased.
- **Focus groups.** Group ``g`` focuses the lens at ``focus_distance_mm[g]``; each view is
  blurred with the thin-lens spread of its own visible depth (:func:`kernels.render.defocus`,
  whose docstring says how depth edges are approximated), then gets shot and read noise. Out
  of a group's depth of field its views are blurred, which is what makes its stereo fail there.
- **Zero-disparity plane.** ``zero_disparity_px`` shifts the side views so that points of that
  disparity line up (as in light-field views); the reported disparity is then ``d − d0`` and
  may be negative. Depth is always ``f_px·B/d`` of the unshifted ``d``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from kernels.optics import ThinLens, depth_from_disparity
from kernels.render import defocus, sensor_noise

VIEWS = ("left", "center", "right")
VIEW_SIGN = {"left": -1, "center": 0, "right": 1}


@dataclass(frozen=True)
class Layer:
    """A textured plane: ``d = a + b_x·x + b_y·y`` (``disparity = (a, b_x, b_y)``, centre px)."""

    disparity: tuple[float, float, float]
    texture: NDArray[np.float32]
    mask: NDArray[np.bool_] | None = None


@dataclass(frozen=True)
class RenderedViews:
    """``views[g, k]``: group ``g``'s view ``VIEWS[k]`` in ``[0, 1]`` (noisy, float32);
    ``sharp[k]`` the views without blur and noise; the centre view's true depth (mm) and
    disparity (px, relative to the zero-disparity plane); each group's focus distance."""

    views: NDArray[np.float32]
    sharp: NDArray[np.float32]
    depth_mm: NDArray[np.float32]
    disparity: NDArray[np.float32]
    focus_distance_mm: tuple[float, ...]


def _trace(layers: Sequence[Layer], shape: tuple[int, int], sign: int, dx: float,
           dy: float, shift: float) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
    """Intensity and disparity seen by view ``sign`` at pixel centres offset by ``(dy, dx)``."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    y += dy
    xv = x + dx - sign * shift  # where the unshifted view sees what the shifted one shows
    best_d = np.full(shape, -np.inf)
    value = np.zeros(shape, np.float32)
    for layer in layers:
        a, bx, by = layer.disparity
        xc = (xv + sign * (a + by * y)) / (1.0 - sign * bx)
        d = a + bx * xc + by * y
        mx, my = xc.astype(np.float32), y.astype(np.float32)
        if layer.mask is None:
            inside = np.ones(shape, bool)
        else:
            m = cv2.remap(layer.mask.astype(np.uint8), mx, my, cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            inside = m > 0
        seen = inside & (d > best_d)
        tex = cv2.remap(np.asarray(layer.texture, np.float32), mx, my, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT)
        value = np.where(seen, tex, value)
        best_d = np.where(seen, d, best_d)
    if not np.all(np.isfinite(best_d)):
        raise ValueError("the layers leave pixels uncovered: give the scene a background")
    return value, best_d


def render_sharp_views(layers: Sequence[Layer], shape: tuple[int, int],
                       zero_disparity_px: float = 0.0, supersample: int = 2) -> tuple[
                           NDArray[np.float32], NDArray[np.float64]]:
    """The three sharp views ``(3, H, W)`` and each view's own disparity map ``(3, H, W)``
    (unshifted ``d``, at pixel centres)."""
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    images, disparities = [], []
    for name in VIEWS:
        sign = VIEW_SIGN[name]
        acc = np.zeros(shape, np.float64)
        for oy in offsets:
            for ox in offsets:
                acc += _trace(layers, shape, sign, ox, oy, zero_disparity_px)[0]
        images.append((acc / supersample**2).astype(np.float32))
        disparities.append(_trace(layers, shape, sign, 0.0, 0.0, zero_disparity_px)[1])
    return np.stack(images), np.stack(disparities)


def render_views(layers: Sequence[Layer], shape: tuple[int, int], lens: ThinLens,
                 focal_length_px: float, baseline_mm: float,
                 focus_distance_mm: Sequence[float], rng: np.random.Generator,
                 full_well: float = 30000.0, read_noise: float = 0.004,
                 zero_disparity_px: float = 0.0, supersample: int = 2) -> RenderedViews:
    """Three views of ``layers`` for each focus group (module docstring)."""
    if not (focal_length_px > 0 and baseline_mm > 0):
        raise ValueError("focal_length_px and baseline_mm must be > 0")
    sharp, disparity = render_sharp_views(layers, shape, zero_disparity_px, supersample)
    if np.any(disparity <= 0):
        raise ValueError("every layer must lie in front of the cameras (disparity > 0)")
    depth = depth_from_disparity(disparity, focal_length_px, baseline_mm)
    groups = []
    for focus in focus_distance_mm:
        v = float(lens.in_focus_image_distance(focus))
        groups.append(np.stack([
            sensor_noise(defocus(sharp[k], lens.sigma(depth[k], v)), rng, full_well, read_noise)
            for k in range(len(VIEWS))]))
    return RenderedViews(
        views=np.clip(np.stack(groups), 0.0, 1.0).astype(np.float32), sharp=sharp,
        depth_mm=depth[1].astype(np.float32),
        disparity=(disparity[1] - zero_disparity_px).astype(np.float32),
        focus_distance_mm=tuple(float(f) for f in focus_distance_mm))


def plane_through(points: Sequence[tuple[float, float, float]]) -> tuple[float, float, float]:
    """``(a, b_x, b_y)`` of the disparity plane through three ``(x, y, d)`` points."""
    m = np.array([[1.0, x, y] for x, y, _ in points])
    return tuple(float(c) for c in np.linalg.solve(m, [d for _, _, d in points]))


def deep_scene(shape: tuple[int, int], textures: Sequence[NDArray[np.float32]],
               focal_length_px: float, baseline_mm: float,
               object_depths_mm: Sequence[float], far_mm: float, near_floor_mm: float,
               rng: np.random.Generator) -> list[Layer]:
    """A deep layered scene: a back wall at ``far_mm``, a floor rising from ``near_floor_mm`` at
    the bottom row to the wall, and one object (a rectangle or an ellipse, slightly slanted)
    per entry of ``object_depths_mm``, placed at random without hiding each other entirely.

    ``textures`` (at least ``2 + len(object_depths_mm)`` arrays, each covering ``shape``) are
    used in order: wall, floor, objects.
    """
    h, w = shape
    n_obj = len(object_depths_mm)
    if len(textures) < 2 + n_obj:
        raise ValueError(f"need {2 + n_obj} textures, got {len(textures)}")
    d_of = lambda z: focal_length_px * baseline_mm / z  # noqa: E731
    d_wall = d_of(far_mm)
    horizon = 0.45 * h
    d_floor = d_of(near_floor_mm)
    by = (d_floor - d_wall) / (h - 1 - horizon)
    layers = [Layer((d_wall, 0.0, 0.0), textures[0]),
              Layer((d_wall - by * horizon, 0.0, by), textures[1])]
    y, x = np.mgrid[0:h, 0:w]
    order = np.argsort(object_depths_mm)[::-1]  # far objects first, so near ones overlap them
    slots = rng.permutation(n_obj)
    for rank, k in enumerate(order):
        z = float(object_depths_mm[k])
        cx = (slots[rank] + 0.5) / n_obj * w + rng.uniform(-0.08, 0.08) * w
        cy = rng.uniform(0.3, 0.6) * h
        half_w = rng.uniform(0.35, 0.55) * w / n_obj
        half_h = rng.uniform(0.15, 0.28) * h
        if rng.random() < 0.5:
            mask = (np.abs(x - cx) <= half_w) & (np.abs(y - cy) <= half_h)
        else:
            mask = ((x - cx) / half_w) ** 2 + ((y - cy) / half_h) ** 2 <= 1.0
        d0 = d_of(z)
        slope = rng.uniform(-0.03, 0.03) * d0 / max(half_w, 1.0)  # up to ±3 % across the object
        layers.append(Layer((d0 - slope * cx, slope, 0.0), textures[2 + k], mask))
    return layers
