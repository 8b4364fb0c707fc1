"""Reading acquisition dumps (CONTRACT.md §1): a manifest, plain image files, or a multi-page TIFF.

Everything is validated here, at the boundary: a bad dump raises :class:`InputError` naming the
file or manifest field, before anything is written.
"""

from __future__ import annotations

import json
import re
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tifffile
from numpy.typing import NDArray
from PIL import Image, ImageOps

from pipeline.errors import InputError
from pipeline.store.manifest import FORMAT, Manifest, parse_manifest

MANIFEST = "acquisition.json"
IMAGE_SUFFIXES = {".tif", ".tiff", ".png", ".jpg", ".jpeg"}
LUMA = np.array([0.299, 0.587, 0.114])  # ITU-R BT.601, as OpenCV's RGB2GRAY

_UNITS = {"micron": "um", "microns": "um", "µm": "um", "\\u00B5m": "um", "um": "um",
          "nm": "nm", "mm": "mm", "m": "m", "pixel": "frame", "frame": "frame"}


def natural_key(name: str) -> list[Any]:
    """``img_2`` before ``img_10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


@dataclass
class Acquisition:
    """A validated dump. Frames are read one at a time with :meth:`read_frame`."""

    source: Path
    manifest: Manifest
    files: list[Path] = field(default_factory=list)
    multipage: Path | None = None
    shape: tuple[int, int] = (0, 0)
    dtype: np.dtype = field(default_factory=lambda: np.dtype(np.uint8))
    is_color: bool = False
    skipped: list[str] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return self.manifest.n_frames

    def read_frame(self, k: int) -> tuple[NDArray, NDArray | None]:
        """Frame ``k`` as ``(luminance, colour or None)``, both in the file's own dtype."""
        if self.multipage is not None:
            with tifffile.TiffFile(self.multipage) as tif:
                data = tif.asarray(key=k, series=0)
            where = f"{self.multipage} (page {k})"
        else:
            data = read_image(self.files[k])
            where = str(self.files[k])
        return split_color(check_pixels(data, where), where)


def read_image(path: Path) -> NDArray:
    """Decode one image file in its own dtype; a damaged or truncated file is an InputError."""
    try:
        if path.suffix.lower() in (".tif", ".tiff"):
            with tifffile.TiffFile(path) as tif:
                _check_tiff_complete(tif, path)
                return tif.asarray(key=0)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            with Image.open(path) as im:
                im = ImageOps.exif_transpose(im)
                im.load()
                if im.mode in ("I;16", "I;16B", "I;16L"):
                    return np.asarray(im, dtype=np.uint16)
                if im.mode not in ("L", "RGB", "RGBA", "I", "F"):
                    im = im.convert("RGB")
                return np.asarray(im)
    except InputError:
        raise
    except FileNotFoundError:
        raise InputError(str(path), "file not found") from None
    except Exception as e:  # decoders raise many types; all mean the same to the user
        raise InputError(str(path), f"unreadable or truncated image ({e})") from None


def _check_tiff_complete(tif: tifffile.TiffFile, path: Path) -> None:
    size = path.stat().st_size
    for page in tif.pages:
        offsets, counts = page.dataoffsets, page.databytecounts
        if offsets and max(o + c for o, c in zip(offsets, counts, strict=False)) > size:
            raise InputError(str(path), "truncated TIFF: image data runs past the end of file")


def check_pixels(data: NDArray, where: str) -> NDArray:
    if data.ndim not in (2, 3) or (data.ndim == 3 and data.shape[-1] not in (3, 4)):
        raise InputError(where, f"expected a grey or RGB image, got shape {data.shape}")
    if data.dtype.kind == "f" and not np.all(np.isfinite(data)):
        raise InputError(where, "contains NaN or Inf pixels")
    if data.dtype.kind not in "uif":
        raise InputError(where, f"unsupported pixel type {data.dtype}")
    return data


def split_color(data: NDArray, where: str) -> tuple[NDArray, NDArray | None]:
    """Luminance (BT.601) in the original dtype, and the RGB colour if there is any."""
    if data.ndim == 2:
        return data, None
    rgb = data[..., :3]
    lum = rgb.astype(np.float64) @ LUMA
    if data.dtype.kind in "ui":
        info = np.iinfo(data.dtype)
        lum = np.clip(np.rint(lum), info.min, info.max)
    return lum.astype(data.dtype), rgb


def _load_manifest(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(str(path), f"not valid JSON (line {e.lineno}: {e.msg})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(str(path), f"cannot read ({e})") from None


def _image_files(folder: Path) -> tuple[list[Path], list[str]]:
    """Image files of the dominant naming pattern, naturally sorted, and what was left out.

    A dump may hold other pictures beside its frames (a vendor's preview, a reference result);
    the frames are the largest group sharing one name pattern with the digits taken out.
    """
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    groups: dict[str, list[Path]] = {}
    for p in files:
        groups.setdefault(re.sub(r"\d+", "#", p.name.lower()), []).append(p)
    if not groups:
        return [], []
    ranked = sorted(groups.values(), key=len, reverse=True)
    if len(ranked) > 1 and len(ranked[0]) == len(ranked[1]) and len(ranked[0]) > 1:
        raise InputError(str(folder), "image files follow several naming patterns; add a "
                                      f"{MANIFEST} that lists the frames")
    frames = sorted(ranked[0], key=lambda p: natural_key(p.name))
    skipped = sorted(p.name for g in ranked[1:] for p in g)
    return frames, skipped


def _multipage_manifest(path: Path) -> tuple[dict[str, Any], int, tuple[int, int], np.dtype, bool]:
    try:
        with tifffile.TiffFile(path) as tif:
            _check_tiff_complete(tif, path)
            series = tif.series[0]
            shape, axes, dtype = series.shape, series.axes, series.dtype
            spacing, unit = _tiff_z_spacing(tif)
    except InputError:
        raise
    except Exception as e:
        raise InputError(str(path), f"unreadable or truncated TIFF ({e})") from None
    is_color = axes.endswith("S") and shape[-1] in (3, 4)
    planes = shape[:-3] if is_color else shape[:-2]
    if not planes:
        raise InputError(str(path), "one image: a defocus stack needs at least two frames")
    if len(planes) != 1:
        raise InputError(str(path), f"expected one stack axis before Y and X, got axes {axes!r}")
    n = planes[0]
    if n < 2:
        raise InputError(str(path), "a defocus stack needs at least two frames")
    yx = shape[-3:-1] if is_color else shape[-2:]
    manifest = {
        "format": FORMAT,
        "sweep": "stage",
        "z_unit": unit,
        "frames": [{"file": f"{path.name}#{k}", "stage_z": k * spacing} for k in range(n)],
        "source": {"multipage_tiff": path.name, "axes": axes},
    }
    return manifest, n, (int(yx[0]), int(yx[1])), np.dtype(dtype), is_color


def _tiff_z_spacing(tif: tifffile.TiffFile) -> tuple[float, str]:
    """The z step from ImageJ (``spacing``, ``unit``) or OME (``PhysicalSizeZ``) metadata."""
    if tif.is_imagej and tif.imagej_metadata and "spacing" in tif.imagej_metadata:
        md = tif.imagej_metadata
        return float(md["spacing"]), _UNITS.get(str(md.get("unit", "frame")), str(md["unit"]))
    if tif.is_ome and tif.ome_metadata:
        root = ET.fromstring(tif.ome_metadata)
        for el in root.iter():
            if el.tag.endswith("Pixels") and "PhysicalSizeZ" in el.attrib:
                unit = el.attrib.get("PhysicalSizeZUnit", "µm")
                return float(el.attrib["PhysicalSizeZ"]), _UNITS.get(unit, unit)
    return 1.0, "frame"


def open_dump(path: str | Path) -> Acquisition:
    """Validate a dump and describe its frames, reading only the first one."""
    path = Path(path)
    if not path.exists():
        raise InputError(str(path), "dump not found")
    if path.is_file():
        if path.suffix.lower() not in (".tif", ".tiff"):
            raise InputError(str(path), "a dump is a folder or one multi-page TIFF")
        return _finish(Acquisition(path, *_multipage(path)))
    manifest_path = path / MANIFEST
    if manifest_path.exists():
        manifest = parse_manifest(_load_manifest(manifest_path), str(manifest_path))
        files = []
        for k, name in enumerate(manifest.files):
            f = path / name
            if not f.is_file():
                raise InputError(f"{manifest_path}: frames[{k}].file", f"{name} not found")
            files.append(f)
        return _finish(Acquisition(path, manifest, files))
    files, skipped = _image_files(path)
    if not files:
        raise InputError(str(path), f"empty dump: no {MANIFEST} and no image files")
    if len(files) == 1 and files[0].suffix.lower() in (".tif", ".tiff"):
        return _finish(Acquisition(path, *_multipage(files[0])))
    manifest = parse_manifest(
        {"sweep": "stage", "z_unit": "frame",
         "frames": [{"file": f.name, "stage_z": float(k)} for k, f in enumerate(files)]},
        str(path),
    )
    return _finish(Acquisition(path, manifest, files, skipped=skipped))


def _multipage(path: Path) -> tuple[Manifest, list[Path], Path]:
    manifest, *_ = _multipage_manifest(path)
    return parse_manifest(manifest, str(path)), [], path


def _finish(acq: Acquisition) -> Acquisition:
    """Read the first frame for shape, dtype and colour; every later frame must agree."""
    lum, color = acq.read_frame(0)
    acq.shape = (int(lum.shape[0]), int(lum.shape[1]))
    acq.dtype = lum.dtype
    acq.is_color = color is not None
    return acq
