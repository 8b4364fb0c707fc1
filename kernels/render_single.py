"""Single defocused photographs of layered scenes with known blur (seed 001's setting).

A scene is a stack of textured planes, each seen through a coverage mask, at its own depth in
front of a backdrop. One thin lens focused at ``D_f`` (:class:`kernels.optics.FocusedLens`)
blurs each plane with its own Gaussian ``σ = c·|1/D_f − 1/D|`` (seed 001, Eq. 2-6).

Planes are composited back to front with the *over* operator on blurred colour and blurred
coverage, ``I ← I·(1 − G_σ*α) + G_σ*(α·T)``: a blurred near plane bleeds over the sharp far
one behind it, as real optics do at an occlusion edge (unlike the gather model of
:func:`kernels.render.defocus`, which this module uses within each plane, where a slanted
plane's σ varies). The true ``blur`` and ``depth`` at a pixel are those of the front-most
plane whose unblurred coverage there is at least one half.

The two kinds of edge the seed's method must tell apart are both here: *sharp* coverage edges
(anti-aliased by 4× supersampling) and *soft* ones (coverage feathered by a Gaussian,
``soft_edge_px``), and a plane *at the focal plane* whose texture is itself blurred
(``blurry_texture_px``): its true defocus is zero, but its edges look defocused.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kernels.lazy_import import LazyModule
from kernels.optics import FOCUS_SIDES, FocusedLens
from kernels.render import defocus, gaussian_blur, sensor_noise

cv2 = LazyModule("cv2")  # imported on first use: most commands never call it

FloatArray = NDArray[np.float32]
SHAPES = ("rectangle", "ellipse", "polygon")


@dataclass(frozen=True)
class Layer:
    """One plane: its texture, where it is (coverage in [0, 1]) and its depth in mm.

    ``depth_mm`` is a number (a fronto-parallel plane) or an ``(H, W)`` map (a slanted one).
    ``texture_blur_px`` blurs the texture itself before the lens does (blurry texture).
    """

    texture: FloatArray
    coverage: FloatArray
    depth_mm: float | NDArray[np.float64]
    texture_blur_px: float = 0.0


@dataclass(frozen=True)
class SingleRender:
    """A rendered photograph and its truth: ``blur`` (σ, px) and ``depth`` (mm), per pixel."""

    image: FloatArray
    blur: FloatArray
    depth: FloatArray
    layer: NDArray[np.int16]  # index of the visible plane, back (0) to front


def render_layers(layers: Sequence[Layer], lens: FocusedLens, rng: np.random.Generator,
                  full_well: float = 0.0, read_noise: float = 0.0) -> SingleRender:
    """Composite ``layers`` (sorted far to near by their mean depth) through ``lens``.

    Noise: shot noise on ``full_well`` electrons at full scale and Gaussian read noise
    (:func:`kernels.render.sensor_noise`), after clipping to [0, 1].
    """
    if not layers:
        raise ValueError("a scene needs at least one layer")
    shape = layers[0].texture.shape
    order = sorted(range(len(layers)), key=lambda k: -float(np.mean(layers[k].depth_mm)))
    image = np.zeros(shape, np.float32)
    blur = np.full(shape, np.nan, np.float32)
    depth = np.full(shape, np.nan, np.float32)
    visible = np.full(shape, -1, np.int16)
    for rank, k in enumerate(order):
        layer = layers[k]
        if layer.texture.shape != shape or layer.coverage.shape != shape:
            raise ValueError("every layer's texture and coverage must have the image's shape")
        d = np.broadcast_to(np.asarray(layer.depth_mm, np.float64), shape)
        sigma = lens.sigma(d)
        alpha = np.clip(layer.coverage, 0.0, 1.0).astype(np.float32)
        texture = gaussian_blur(layer.texture.astype(np.float32), layer.texture_blur_px)
        colour = defocus(texture * alpha, sigma)
        image = image * (1.0 - defocus(alpha, sigma)) + colour
        front = alpha >= 0.5
        blur[front], depth[front], visible[front] = sigma[front], d[front], rank
    if (visible < 0).any():
        raise ValueError("the layers leave pixels uncovered: the backdrop must cover all")
    noisy = sensor_noise(np.clip(image, 0.0, 1.0), rng, full_well, read_noise)
    return SingleRender(np.clip(noisy, 0.0, 1.0), blur, depth, visible)


@dataclass(frozen=True)
class LayeredScene:
    """A random layered scene: a backdrop and ``planes − 1`` shapes in front of it.

    The planes' blurs are spread over ``[0, sigma_max_px]``, one plane exactly in focus. With
    ``focus_side = "far"`` the focus is on the nearest plane and blur grows with distance
    (the backdrop is the blurriest); with ``"near"`` the backdrop is in focus and nearer
    planes are blurrier. ``slanted_backdrop``: the backdrop's blur changes linearly from
    top to bottom (a floor or a wall seen at an angle), from the depth of the plane behind
    which it must stay to its own.
    """

    shape: tuple[int, int] = (480, 640)
    planes: int = 4
    sigma_max_px: float = 4.0
    focus_side: str = "far"
    soft_edge_px: float = 0.0
    blurry_texture_px: float = 0.0
    slanted_backdrop: bool = False
    full_well: float = 20000.0
    read_noise: float = 0.002
    seed: int = 0

    def __post_init__(self) -> None:
        if self.planes < 1:
            raise ValueError(f"planes must be >= 1, got {self.planes}")
        if self.focus_side not in FOCUS_SIDES:
            raise ValueError(f'focus_side must be "near" or "far", got {self.focus_side!r}')
        if not self.sigma_max_px >= 0:
            raise ValueError(f"sigma_max_px must be >= 0, got {self.sigma_max_px}")


def plane_sigmas(scene: LayeredScene, rng: np.random.Generator) -> NDArray[np.float64]:
    """Blur of each plane, backdrop first: distinct levels over ``[0, σ_max]``, one at 0."""
    n = scene.planes
    if n == 1:
        return np.zeros(1)
    levels = np.linspace(0.0, scene.sigma_max_px, n)
    jitter = rng.uniform(-0.25, 0.25, n) * scene.sigma_max_px / max(n - 1, 1)
    jitter[0] = jitter[-1] = 0.0
    levels = np.clip(levels + jitter, 0.0, scene.sigma_max_px)
    # far: backdrop blurriest, nearest plane in focus; near: backdrop in focus
    return levels[::-1].copy() if scene.focus_side == "far" else levels


def shape_coverage(shape: tuple[int, int], kind: str, rng: np.random.Generator,
                   supersample: int = 4) -> FloatArray:
    """Coverage in [0, 1] of a random shape covering about 8-25 % of the image, drawn at
    ``supersample``× and averaged down, so its edge is sharp but anti-aliased."""
    h, w = shape
    s = supersample
    canvas = np.zeros((h * s, w * s), np.uint8)
    area = rng.uniform(0.08, 0.25) * h * w * s * s
    cy, cx = rng.uniform(0.2, 0.8) * h * s, rng.uniform(0.2, 0.8) * w * s
    aspect = rng.uniform(0.6, 1.6)
    if kind == "rectangle":
        half_w = math.sqrt(area * aspect) / 2
        half_h = area / (4 * half_w)
        angle = rng.uniform(-30, 30)
        box = cv2.boxPoints(((cx, cy), (2 * half_w, 2 * half_h), angle))
        cv2.fillPoly(canvas, [np.round(box).astype(np.int32)], 255)
    elif kind == "ellipse":
        a = math.sqrt(area * aspect / math.pi)
        b = area / (math.pi * a)
        cv2.ellipse(canvas, (round(cx), round(cy)), (round(a), round(b)),
                    rng.uniform(0, 180), 0, 360, 255, thickness=-1)
    elif kind == "polygon":
        n = int(rng.integers(5, 9))
        angles = np.sort(rng.uniform(0, 2 * math.pi, n))
        radii = math.sqrt(area / math.pi) * rng.uniform(0.7, 1.3, n)
        pts = np.stack([cx + radii * np.cos(angles), cy + radii * np.sin(angles)], axis=1)
        cv2.fillPoly(canvas, [np.round(pts).astype(np.int32)], 255)
    else:
        raise ValueError(f"unknown shape {kind!r} (known: {', '.join(SHAPES)})")
    return cv2.resize(canvas.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_AREA)


def layered_scene(scene: LayeredScene, textures: Sequence[FloatArray],
                  lens: FocusedLens) -> list[Layer]:
    """The planes of ``scene``, backdrop first; plane ``k`` wears ``textures[k % len]``.

    Each texture is mapped to its own grey range (a random gain and offset), so neighbouring
    planes differ in brightness as well as in texture.
    """
    if not textures:
        raise ValueError("give at least one texture")
    rng = np.random.default_rng(scene.seed)
    sigmas = plane_sigmas(scene, rng)
    depths = lens.depth_from_sigma(sigmas, scene.focus_side)
    if not np.isfinite(depths).all():
        raise ValueError(f"sigma_max_px {scene.sigma_max_px} is beyond what this lens reaches "
                         f"on the {scene.focus_side} side")
    h, w = scene.shape
    layers = []
    for k in range(scene.planes):
        tex = np.asarray(textures[k % len(textures)], np.float32)
        if tex.shape != (h, w):
            raise ValueError(f"texture {k % len(textures)} has shape {tex.shape}, "
                             f"not the scene's {(h, w)}")
        lo = rng.uniform(0.05, 0.45)
        tex = lo + rng.uniform(0.35, 0.5) * (tex - tex.min()) / max(float(np.ptp(tex)), 1e-6)
        if k == 0:
            coverage = np.ones((h, w), np.float32)
        else:
            coverage = shape_coverage((h, w), SHAPES[int(rng.integers(len(SHAPES)))], rng)
            if scene.soft_edge_px > 0:
                coverage = gaussian_blur(coverage, scene.soft_edge_px)
        depth: float | NDArray[np.float64] = float(depths[k])
        if k == 0 and scene.slanted_backdrop and scene.planes > 1:
            # the backdrop's blur runs from the next plane's to its own, top to bottom, so it
            # stays behind every other plane
            nearest = sigmas[1:].max() if scene.focus_side == "far" else sigmas[1:].min()
            span = np.linspace(nearest, sigmas[0], h)[:, None] * np.ones((1, w))
            depth = lens.depth_from_sigma(span, scene.focus_side)
        texture_blur = scene.blurry_texture_px if sigmas[k] == 0.0 else 0.0
        layers.append(Layer(tex.astype(np.float32), coverage.astype(np.float32), depth,
                            texture_blur))
    return layers


def render_single(scene: LayeredScene, textures: Sequence[FloatArray],
                  lens: FocusedLens) -> SingleRender:
    """Render ``scene`` with ``textures`` through ``lens``: image, true blur and depth."""
    layers = layered_scene(scene, textures, lens)
    rng = np.random.default_rng(scene.seed + 1_000_003)
    return render_layers(layers, lens, rng, scene.full_well, scene.read_noise)
