"""Scenes for rendered dumps: height maps, textures, and mirror tiling for large stacks.

Textures are scikit-image's sample images, any image file, or one of three drawn here at the
frame's own size (so their detail is the same in pixels at any size, and nothing is
downloaded):

- ``fluorescence``: sparse bright puncta and a few dim cells on a dark background, like a
  fluorescence micrograph; render it with a small full well (``--full-well``) to make it
  Poisson-limited.
- ``vessels``: a retina-like fundus: smooth, branching dark vessels of 6-12 % contrast on a
  smoothly lit background with a faint grain, and nothing else.
- ``steps``: a different texture on each step of ``staircase`` (grass, brick, gravel, camera,
  left to right), so texture edges coincide with depth edges.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from kernels.lazy_import import LazyModule
from pipeline.errors import InputError

cv2 = LazyModule("cv2")  # imported on first use: most commands never call it

SCENES = ("gradient", "staircase", "dome", "waves", "flat")
SAMPLES = ("gravel", "brick", "grass", "camera", "moon", "astronaut", "coffee", "rocket",
           "immunohistochemistry", "hubble_deep_field", "retina", "chelsea")
DRAWN = ("fluorescence", "vessels", "steps")
TEXTURES = SAMPLES + DRAWN
STEP_TEXTURES = ("grass", "brick", "gravel", "camera")


def staircase_step(shape: tuple[int, int]) -> NDArray[np.int64]:
    """Which of the four steps of ``staircase`` each pixel is on (0 on the left)."""
    h, w = shape
    return np.broadcast_to(np.floor(4 * np.arange(w) / w).astype(np.int64), (h, w))


def height_map(scene: str, shape: tuple[int, int]) -> NDArray[np.float64]:
    """Height in [0, 1], 1 nearest the lens.

    ``gradient`` falls from left to right (the paper's tilted "paper" scene, §3.2);
    ``staircase`` is four equal steps down from left to right; ``dome`` is a spherical cap;
    ``waves`` a smooth egg-box; ``flat`` a plane at mid height.
    """
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    if scene == "gradient":
        return 1.0 - x / max(w - 1, 1)
    if scene == "staircase":
        return 1.0 - staircase_step(shape) / 3.0
    if scene == "dome":
        r2 = ((y - (h - 1) / 2) ** 2 + (x - (w - 1) / 2) ** 2) / (0.48 * min(h, w)) ** 2
        return np.sqrt(np.clip(1.0 - r2, 0.0, None))
    if scene == "waves":
        period = min(h, w) / 2
        return 0.5 + 0.5 * np.sin(2 * np.pi * x / period) * np.cos(2 * np.pi * y / period)
    if scene == "flat":
        return np.full(shape, 0.5)
    raise InputError("--scene", f"unknown scene {scene!r} (known: {', '.join(SCENES)})")


def load_texture(name: str, shape: tuple[int, int], color: bool) -> NDArray[np.float32]:
    """A texture in [0, 1] of ``shape``.

    ``name`` is a scikit-image sample (``SAMPLES``, resized to cover ``shape`` and
    centre-cropped), an image file (the same), or a texture drawn at ``shape`` (``DRAWN``).
    """
    if name in DRAWN and not Path(name).is_file():
        img = {"fluorescence": fluorescence, "vessels": vessels, "steps": steps}[name](shape)
        return np.repeat(img[..., None], 3, axis=-1) if color else img
    path = Path(name)
    if path.is_file():
        img = cv2.imread(str(path), cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(str(path), "unreadable texture image")
        if color:
            img = img[..., ::-1]
    else:
        import skimage.data

        if name not in TEXTURES:
            raise InputError("--texture", f"unknown texture {name!r} (known: "
                                          f"{', '.join(TEXTURES)}, or an image file)")
        img = getattr(skimage.data, name)()
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[-1] == 4:
        img = img[..., :3]
    if color and img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if not color and img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    img = img.astype(np.float32) / (255.0 if img.dtype == np.uint8 else float(img.max()))
    h, w = shape
    scale = max(h / img.shape[0], w / img.shape[1])
    size = (max(w, math.ceil(img.shape[1] * scale)), max(h, math.ceil(img.shape[0] * scale)))
    img = cv2.resize(img, size, interpolation=cv2.INTER_CUBIC if scale > 1 else cv2.INTER_AREA)
    y0, x0 = (img.shape[0] - h) // 2, (img.shape[1] - w) // 2
    return np.clip(img[y0 : y0 + h, x0 : x0 + w], 0.0, 1.0)


def fluorescence(shape: tuple[int, int], seed: int = 7) -> NDArray[np.float32]:
    """Sparse bright puncta (one per 300 px², spread 0.7-2.5 px, peak 0.15-1 on a
    log-uniform scale) and dim cells (one per 6 000 px², spread 5-12 px, peak 0.04-0.12) on a
    background of 0.02."""
    rng = np.random.default_rng(seed)
    h, w = shape
    img = np.full(shape, 0.02, np.float64)
    for density, spread, peak in ((1 / 6000, (5.0, 12.0), (0.04, 0.12)),
                                  (1 / 300, (0.7, 2.5), (0.15, 1.0))):
        n = rng.poisson(density * h * w)
        layer = np.zeros(shape)
        ys, xs = rng.integers(0, h, n), rng.integers(0, w, n)
        sigmas = rng.uniform(*spread, n)
        peaks = np.exp(rng.uniform(np.log(peak[0]), np.log(peak[1]), n))
        for y, x, s, a in zip(ys, xs, sigmas, peaks, strict=True):
            r = int(math.ceil(4 * s))
            y0, y1, x0, x1 = max(0, y - r), min(h, y + r + 1), max(0, x - r), min(w, x + r + 1)
            yy, xx = np.mgrid[y0:y1, x0:x1]
            layer[y0:y1, x0:x1] += a * np.exp(-((yy - y) ** 2 + (xx - x) ** 2) / (2 * s * s))
        img += layer
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def vessels(shape: tuple[int, int], seed: int = 11) -> NDArray[np.float32]:
    """Branching vessels (smooth random walks from the left edge, 1.5-6 px wide, thinning at
    each of their branches, darker by 6-12 %) on a background lit between 0.45 and 0.6, with
    a grain of 0.4 % (spread 1 px)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    light = cv2.GaussianBlur(rng.standard_normal(shape), (0, 0), max(h, w) / 8)
    light = 0.525 + 0.075 * light / max(float(np.abs(light).max()), 1e-12)
    scale = 4  # drawn at 4× and averaged down: smooth, anti-aliased edges
    canvas = np.zeros((h * scale, w * scale), np.float32)
    step = 3.0
    stack = [(float(rng.uniform(0.1, 0.9) * h), 0.0, float(rng.normal(0, 0.3)), 6.0, 0.12)
             for _ in range(3)]
    while stack:
        y, x, angle, width, dip = stack.pop()
        points = [(x, y)]
        for _ in range(int(3 * max(h, w) / step)):
            angle += rng.normal(0, 0.08)
            x, y = x + step * math.cos(angle), y + step * math.sin(angle)
            points.append((x, y))
            if not (-20 < x < w + 20 and -20 < y < h + 20):
                break
            if width > 1.5 and rng.random() < 0.012:
                stack.append((y, x, angle + rng.choice([-1, 1]) * rng.uniform(0.4, 0.9),
                              0.7 * width, 0.8 * dip + 0.012))
        layer = np.zeros_like(canvas)
        poly = np.round(np.array(points) * scale).astype(np.int32)
        cv2.polylines(layer, [poly], False, 1.0, max(1, round(width * scale)), cv2.LINE_AA)
        canvas = np.maximum(canvas, dip * layer)
    darkening = cv2.resize(canvas, (w, h), interpolation=cv2.INTER_AREA)
    darkening = cv2.GaussianBlur(darkening, (0, 0), 0.8)
    grain = cv2.GaussianBlur(rng.standard_normal(shape), (0, 0), 1.0)
    grain *= 0.004 / max(float(grain.std()), 1e-12)
    return np.clip(light * (1.0 - darkening) + grain, 0.0, 1.0).astype(np.float32)


def steps(shape: tuple[int, int]) -> NDArray[np.float32]:
    """``STEP_TEXTURES`` side by side, one on each step of ``staircase``."""
    out = np.empty(shape, np.float32)
    step = staircase_step(shape)
    for k, name in enumerate(STEP_TEXTURES):
        out[step == k] = load_texture(name, shape, False)[step == k]
    return out


def mirror_mosaic(tile: NDArray, n: int, shape: tuple[int, int]) -> NDArray:
    """Tile ``n × n`` mirrored copies of ``tile`` (seamless), cropped to ``shape``."""
    quad = np.concatenate([tile, tile[:, ::-1]], axis=1)
    quad = np.concatenate([quad, quad[::-1]], axis=0)
    reps = (-(-n // 2), -(-n // 2)) + (1,) * (tile.ndim - 2)
    return np.tile(quad, reps)[: shape[0], : shape[1]]
