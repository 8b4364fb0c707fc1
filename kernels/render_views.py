"""Forward model for three-view dumps of deep scenes (thesis 003): planar layers, three
viewpoints on a baseline, one thin-lens focus per group, sensor noise.

- **Geometry.** A scene is a stack of planar :class:`Layer` s. A plane is affine in disparity:
  ``d(x, y) = a + b_x·x + b_y·y`` in centre-view pixels, ``d = f_px·B/Z`` (``Z`` in mm, ``B`` the
  baseline between neighbouring views). A point at centre-view ``x`` appears at ``x + d`` in the
  left view and ``x − d`` in the right one (CONTRACT §6), i.e. at ``x − v·d`` in view
  ``v ∈ {−1, 0, +1}``. Each view pixel is traced back onto every layer exactly,
  ``x_c = (x_v + v·(a + b_y·y)) / (1 − v·b_x)``, so occlusions are exact and each view sees
  what the others miss.
- **Texture.** A layer's texture is painted on its plane as the centre view sees it, sampled
  bilinearly at ``(x_c, y)`` and mirrored beyond its edges; its mask (where the layer exists)
  is sampled at the nearest pixel and is empty outside the frame. ``supersample`` averages
  ``n × n`` sub-pixel samples per pixel, so masks have antialiased edges (their coverage).
- **Defocus, layer by layer.** Group ``g`` focuses the lens at ``focus_distance_mm[g]``. Each
  layer's coverage ``α`` and premultiplied colour ``α·I`` are blurred with the thin-lens spread
  of the layer's own depth (:func:`kernels.render.defocus`, constant on a fronto-parallel layer)
  and composited front over back in the order of the layers' disparities at each pixel:
  ``out = Σ_l B_l · Π_{m nearer} (1 − A_m)``. So a sharp foreground stays sharp against a
  blurred background and a blurred foreground spreads over a sharp one, as with a real lens
  (the "scatter with occlusion" approximation; a per-pixel gather would smear the foreground's
  texture over the background). Then shot and read noise. Out of a group's depth of field
  its views are blurred, which is what makes its stereo fail there.
- **Zero-disparity plane.** ``zero_disparity_px`` shifts the side views so that points of that
  disparity line up (as in light-field views); the reported disparity is then ``d − d0`` and
  may be negative. Depth is always ``f_px·B/d`` of the unshifted ``d``.
- **Truth.** The centre view's nearest layer at each pixel centre: ``depth_mm`` and
  ``disparity``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kernels.lazy_import import LazyModule
from kernels.optics import ThinLens, depth_from_disparity
from kernels.render import defocus, sensor_noise

cv2 = LazyModule("cv2")  # imported on first use: most commands never call it

VIEWS = ("left", "center", "right")
VIEW_SIGN = {"left": -1, "center": 0, "right": 1}


@dataclass(frozen=True)
class Layer:
    """A textured plane: ``d = a + b_x·x + b_y·y`` (``disparity = (a, b_x, b_y)``, centre px).

    ``mask`` (centre-view pixels) says where the plane exists; ``None`` means everywhere.
    """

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


@dataclass(frozen=True)
class LayerImage:
    """One layer as one view sees it: coverage ``alpha``, premultiplied colour, disparity."""

    alpha: NDArray[np.float32]
    color: NDArray[np.float32]
    disparity: NDArray[np.float64]


def _sample(layer: Layer, shape: tuple[int, int], sign: int, dx: float, dy: float,
            shift: float) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray]:
    """Coverage, colour and disparity of ``layer`` in view ``sign`` at pixel centres offset by
    ``(dy, dx)``."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    y += dy
    xv = x + dx - sign * shift  # where the unshifted view sees what the shifted one shows
    a, bx, by = layer.disparity
    xc = (xv + sign * (a + by * y)) / (1.0 - sign * bx)
    d = a + bx * xc + by * y
    mx, my = xc.astype(np.float32), y.astype(np.float32)
    if layer.mask is None:
        alpha = np.ones(shape, np.float32)
    else:
        alpha = cv2.remap(layer.mask.astype(np.float32), mx, my, cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    tex = cv2.remap(np.asarray(layer.texture, np.float32), mx, my, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REFLECT)
    return alpha, tex, d


def layer_images(layers: Sequence[Layer], shape: tuple[int, int], sign: int,
                 zero_disparity_px: float, supersample: int) -> list[LayerImage]:
    """Every layer as view ``sign`` sees it, coverage and colour averaged over
    ``supersample²`` sub-pixel samples, disparity at pixel centres."""
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    out = []
    for layer in layers:
        alpha = np.zeros(shape, np.float32)
        color = np.zeros(shape, np.float32)
        for oy in offsets:
            for ox in offsets:
                a, t, _ = _sample(layer, shape, sign, ox, oy, zero_disparity_px)
                alpha += a
                color += a * t
        n = float(supersample**2)
        disparity = _sample(layer, shape, sign, 0.0, 0.0, zero_disparity_px)[2]
        out.append(LayerImage(alpha / n, color / n, disparity))
    return out


def composite(images: Sequence[LayerImage], alphas: Sequence[NDArray],
              colors: Sequence[NDArray]) -> NDArray[np.float32]:
    """``Σ_l colour_l · Π_{m nearer than l} (1 − α_m)``, nearer meaning a larger disparity of
    the layer's plane at the pixel (ties: the later layer is nearer)."""
    out = np.zeros(np.shape(alphas[0]), np.float64)
    for k, (img, color) in enumerate(zip(images, colors, strict=True)):
        through = np.ones_like(out)
        for m, (other, alpha) in enumerate(zip(images, alphas, strict=True)):
            if m == k:
                continue
            nearer = (other.disparity > img.disparity) | ((other.disparity == img.disparity)
                                                          & (m > k))
            through *= np.where(nearer, 1.0 - alpha, 1.0)
        out += color * through
    return out.astype(np.float32)


def nearest_layer(images: Sequence[LayerImage]) -> NDArray[np.float64]:
    """Disparity of the nearest layer present at each pixel centre (the truth)."""
    best = np.full(images[0].disparity.shape, -np.inf)
    for img in images:
        present = img.alpha > 0.5
        best = np.where(present & (img.disparity > best), img.disparity, best)
    if not np.all(np.isfinite(best)):
        raise ValueError("the layers leave pixels uncovered: give the scene a background")
    return best


def render_sharp_views(layers: Sequence[Layer], shape: tuple[int, int],
                       zero_disparity_px: float = 0.0, supersample: int = 2) -> tuple[
                           NDArray[np.float32], NDArray[np.float64]]:
    """The three sharp views ``(3, H, W)`` and each view's true disparity ``(3, H, W)``
    (unshifted ``d``)."""
    views, truths = [], []
    for name in VIEWS:
        images = layer_images(layers, shape, VIEW_SIGN[name], zero_disparity_px, supersample)
        truths.append(nearest_layer(images))
        views.append(composite(images, [i.alpha for i in images], [i.color for i in images]))
    return np.stack(views), np.stack(truths)


def render_views(layers: Sequence[Layer], shape: tuple[int, int], lens: ThinLens,
                 focal_length_px: float, baseline_mm: float,
                 focus_distance_mm: Sequence[float], rng: np.random.Generator,
                 full_well: float = 30000.0, read_noise: float = 0.004,
                 zero_disparity_px: float = 0.0, supersample: int = 2) -> RenderedViews:
    """Three views of ``layers`` for each focus group (module docstring)."""
    if not (focal_length_px > 0 and baseline_mm > 0):
        raise ValueError("focal_length_px and baseline_mm must be > 0")
    per_view = [layer_images(layers, shape, VIEW_SIGN[name], zero_disparity_px, supersample)
                for name in VIEWS]
    truth = [nearest_layer(images) for images in per_view]
    if any(np.any(img.disparity[img.alpha > 0] <= 0) for images in per_view for img in images):
        raise ValueError("every layer must lie in front of the cameras (disparity > 0)")
    sharp = np.stack([composite(images, [i.alpha for i in images], [i.color for i in images])
                      for images in per_view])
    groups = []
    for focus in focus_distance_mm:
        v = float(lens.in_focus_image_distance(focus))
        views = []
        for images in per_view:
            alphas, colors = [], []
            for img in images:
                depth = depth_from_disparity(np.maximum(img.disparity, 1e-6), focal_length_px,
                                             baseline_mm)
                sigma = lens.sigma(depth, v)
                alphas.append(np.clip(defocus(img.alpha, sigma), 0.0, 1.0))
                colors.append(defocus(img.color, sigma))
            image = composite(images, alphas, colors)
            views.append(sensor_noise(image, rng, full_well, read_noise))
        groups.append(np.stack(views))
    center = truth[1]
    return RenderedViews(
        views=np.clip(np.stack(groups), 0.0, 1.0).astype(np.float32), sharp=sharp,
        depth_mm=depth_from_disparity(center, focal_length_px, baseline_mm).astype(np.float32),
        disparity=(center - zero_disparity_px).astype(np.float32),
        focus_distance_mm=tuple(float(f) for f in focus_distance_mm))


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
    by = (d_of(near_floor_mm) - d_wall) / (h - 1 - horizon)
    y, x = np.mgrid[0:h, 0:w]
    floor = (d_wall - by * horizon, 0.0, by)
    layers = [Layer((d_wall, 0.0, 0.0), textures[0]),
              Layer(floor, textures[1], floor[0] + floor[2] * y > d_wall)]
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
