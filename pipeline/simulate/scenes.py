"""Scenes for rendered dumps: height maps, real textures, and mirror tiling for large stacks."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError

SCENES = ("gradient", "staircase", "dome", "waves", "flat")
TEXTURES = ("gravel", "brick", "grass", "camera", "moon", "astronaut", "coffee", "rocket",
            "immunohistochemistry", "hubble_deep_field", "retina", "chelsea")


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
        return 1.0 - np.floor(4 * x / w) / 3.0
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
    """A texture in [0, 1], resized to cover ``shape`` and centre-cropped.

    ``name`` is a scikit-image sample (see ``TEXTURES``) or an image file.
    """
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


def mirror_mosaic(tile: NDArray, n: int, shape: tuple[int, int]) -> NDArray:
    """Tile ``n × n`` mirrored copies of ``tile`` (seamless), cropped to ``shape``."""
    quad = np.concatenate([tile, tile[:, ::-1]], axis=1)
    quad = np.concatenate([quad, quad[::-1]], axis=0)
    reps = (-(-n // 2), -(-n // 2)) + (1,) * (tile.ndim - 2)
    return np.tile(quad, reps)[: shape[0], : shape[1]]
