"""``dfd export``: one store array to ``.npy``, ``.tif`` or ``.png``.

A PNG of a depth-like array is colour-mapped, NaN shown dark grey, with a legend bar that
carries the unit; other arrays map their finite range to grey levels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tifffile
from numpy.typing import NDArray

from pipeline.errors import InputError, environment_error
from pipeline.store.atomic import check_output_file, hidden_partial

SUFFIXES = (".npy", ".tif", ".tiff", ".png")
NAN_RGB = (64, 64, 64)


def check_export_path(out: Path, store: Path | None = None) -> None:
    """Before reading anything: a file name with a known suffix, in a folder we can write,
    outside the ``store`` it comes from."""
    suffix = out.suffix.lower()
    if suffix not in SUFFIXES:
        raise InputError(str(out), f"unknown format {suffix!r} (use {', '.join(SUFFIXES)})")
    check_output_file(out, outside=store)


def write_array(data: NDArray, out: Path, label: str, unit: str | None,
                colormap: str | None) -> None:
    """Write ``data`` by suffix, through a temporary file renamed into place.

    A full disk or a folder that cannot be written is an InputError naming ``out``; the old
    file, if any, is left as it was.
    """
    check_export_path(out)
    suffix = out.suffix.lower()
    try:
        _write(data, out, suffix, label, unit, colormap)
    except OSError as e:
        raise environment_error(e, str(out), "nothing was written") or e from None


def _write(data: NDArray, out: Path, suffix: str, label: str, unit: str | None,
           colormap: str | None) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = hidden_partial(out)
    try:
        if suffix == ".npy":
            np.save(tmp, data)
        elif suffix in (".tif", ".tiff"):
            colour = data.ndim == 3 and data.shape[-1] in (3, 4)
            tifffile.imwrite(tmp, data, photometric="rgb" if colour else "minisblack")
        elif label == "aif" or (data.ndim == 3 and data.shape[-1] == 3):
            _write_image_png(data, tmp)
        else:
            if data.ndim != 2:
                raise InputError(label, f"a PNG needs a 2-D array, got shape {data.shape}; "
                                        "pass --index to pick a plane")
            _write_png(data, tmp, label, unit, colormap)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)


def to_uint8(data: NDArray) -> NDArray[np.uint8]:
    """An image in its own value range (integer dtype: its full scale; float: [0, 1])."""
    data = np.asarray(data)
    if data.dtype == np.uint8:
        return data
    if data.dtype.kind in "ui":
        return np.clip(np.rint(data / (np.iinfo(data.dtype).max / 255.0)), 0, 255).astype(
            np.uint8)
    return np.clip(np.rint(np.nan_to_num(data) * 255.0), 0, 255).astype(np.uint8)


def _write_image_png(data: NDArray, path: Path) -> None:
    """A picture (grey or RGB) as it is, without stretching: an all-in-focus image, a frame."""
    from PIL import Image

    Image.fromarray(to_uint8(data)).save(path, format="PNG")


def colorize(data: NDArray, colormap: str, vmin: float, vmax: float) -> NDArray[np.uint8]:
    """``(H, W, 3)`` uint8 colours of ``data`` on ``[vmin, vmax]``; NaN dark grey.

    A 256-entry lookup table applied in row bands keeps memory near the output's own size.
    """
    import matplotlib

    lut = (matplotlib.colormaps[colormap](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    span = vmax - vmin if vmax > vmin else 1.0
    rgb = np.empty(data.shape + (3,), np.uint8)
    for y0 in range(0, data.shape[0], 256):
        band = np.asarray(data[y0 : y0 + 256], np.float32)
        idx = np.clip(np.nan_to_num((band - vmin) / span) * 255 + 0.5, 0, 255).astype(np.uint8)
        out = lut[idx]
        out[~np.isfinite(band)] = NAN_RGB
        rgb[y0 : y0 + 256] = out
    return rgb


def _legend(height: int, colormap: str, vmin: float, vmax: float, label: str) -> NDArray:
    """A colour bar with ticks and label, rendered to an RGB array ``height`` px tall."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = max(240, min(height, 1200))
    dpi = 100
    fig = plt.figure(figsize=(1.6, h / dpi), dpi=dpi)
    ax = fig.add_axes((0.15, 0.05, 0.22, 0.9))
    norm = matplotlib.colors.Normalize(vmin, vmax)
    fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=colormap), cax=ax, label=label)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    if img.shape[0] < height:
        pad = np.full((height - img.shape[0],) + img.shape[1:], 255, np.uint8)
        img = np.concatenate([img, pad])
    return img[:height]


def _write_png(data: NDArray, path: Path, label: str, unit: str | None,
               colormap: str | None) -> None:
    from PIL import Image

    finite = data[np.isfinite(data)]
    if colormap is None:
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        grey = np.clip((np.nan_to_num(data, nan=lo) - lo) / ((hi - lo) or 1.0), 0, 1)
        Image.fromarray((grey * 255).astype(np.uint8)).save(path, format="PNG")
        return
    sample = finite[:: max(1, finite.size // 4_000_000)]
    lo, hi = (np.percentile(sample, [0.5, 99.5]) if sample.size else (0.0, 1.0))
    lo, hi = float(lo), float(hi)
    rgb = colorize(data, colormap, lo, hi)
    legend = _legend(rgb.shape[0], colormap, lo, hi, f"{label} ({unit})" if unit else label)
    Image.fromarray(np.concatenate([rgb, legend], axis=1)).save(path, format="PNG")
