"""Reading acquisition dumps (CONTRACT.md §1): a manifest, plain image files, or a multi-page TIFF.

Everything is validated here, at the boundary: a bad dump raises :class:`InputError` naming the
file or manifest field, before anything is written.
"""

from __future__ import annotations

import json
import logging
import os
import re
import stat
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from contextlib import contextmanager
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
# A manifest is about 100 bytes per frame; anything near this size is not one.
MAX_MANIFEST_BYTES = 64 * 2**20
MAX_MANIFEST_NESTING = 64
# Decoded pixels per frame: Pillow's own decompression-bomb limit, applied to every format
# before anything is decoded (a small compressed file can declare a huge image).
MAX_FRAME_PIXELS = 2 * Image.MAX_IMAGE_PIXELS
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

    def read_auxiliary(self, name: str) -> NDArray:
        """The manifest's auxiliary images ``name`` (``(M, H, W)``, luminance in the frames'
        dtype), each checked against the frames' shape and pixel type."""
        out = []
        for where, file in self.manifest.auxiliary_images()[name]:
            path = self.source / file
            lum, _ = split_color(check_pixels(read_image(path), str(path)), str(path))
            if lum.shape != self.shape:
                raise InputError(f"{where} ({file})", f"image shape {lum.shape} differs from "
                                                      f"the frames' {self.shape}")
            if lum.dtype != self.dtype:
                raise InputError(f"{where} ({file})", f"pixel type {lum.dtype} differs from "
                                                      f"the frames' {self.dtype}")
            out.append(lum)
        return np.stack(out)

    def read_frame(self, k: int) -> tuple[NDArray, NDArray | None]:
        """Frame ``k`` as ``(luminance, colour or None)``, both in the file's own dtype."""
        if self.multipage is not None:
            where = f"{self.multipage} (page {k})"
            try:
                with _tiff_log(self.multipage), tifffile.TiffFile(self.multipage) as tif:
                    _check_page(tif.pages[k], self.multipage)  # all were checked at open
                    data = tif.asarray(key=k, series=0)
            except InputError:
                raise
            except Exception as e:
                raise InputError(where, f"unreadable or truncated TIFF ({e})") from None
        else:
            data = read_image(self.files[k])
            where = str(self.files[k])
        return split_color(check_pixels(data, where), where)


def read_image(path: Path) -> NDArray:
    """Decode one image file in its own dtype; a damaged or truncated file is an InputError."""
    try:
        if path.suffix.lower() in (".tif", ".tiff"):
            with _tiff_log(path) as problems, tifffile.TiffFile(path) as tif:
                _check_tiff_pages(tif, path, problems)
                return tif.asarray(key=0)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # checked below
            with Image.open(path) as im:
                _check_frame_size(im.size[1], im.size[0], path)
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


def _check_frame_size(height: int, width: int, path: Path) -> None:
    if height * width > MAX_FRAME_PIXELS:
        raise InputError(str(path), f"declares a {width}×{height} image "
                                    f"({height * width / 1e6:.0f} Mpx); a frame may have at most "
                                    f"{MAX_FRAME_PIXELS / 1e6:.0f} Mpx")


@contextmanager
def _tiff_log(path: Path) -> Iterator[list[str]]:
    """tifffile's warnings while reading ``path``, kept off stderr and collected."""
    problems: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            # "<tifffile.TiffPages @8> invalid page offset 37200" → "invalid page offset 37200"
            text = re.sub(r"<[^>]*>\s*", "", record.getMessage())
            problems.append(re.sub(r"^raised \w+\('?(.*?)'?\)$", r"\1", text.strip()))

    logger = logging.getLogger("tifffile")
    handler, propagate = Collect(logging.WARNING), logger.propagate
    logger.addHandler(handler)
    logger.propagate = False
    try:
        yield problems
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate


_DAMAGE = re.compile(r"offset|truncat|corrupt|invalid", re.IGNORECASE)


def _check_tiff_pages(tif: tifffile.TiffFile, path: Path, problems: list[str]) -> None:
    """Before decoding: every page's data must lie inside the file, its declared size must be
    plausible, and the chain of pages must be intact (a truncated multi-page TIFF loses the
    pages after the cut, and tifffile only warns)."""
    size = path.stat().st_size
    tif.pages.useframes = False
    len(tif.pages)  # reads the whole chain of pages, so that a break in it is logged
    damage = [p for p in problems if _DAMAGE.search(p)]
    declared = (tif.imagej_metadata or {}).get("images") if tif.is_imagej else None
    if damage or (isinstance(declared, int) and declared > len(tif.pages)):
        what = damage[0] if damage else f"{declared} images declared"
        raise InputError(str(path), f"truncated or damaged TIFF ({what}): {len(tif.pages)} "
                                    "readable page(s); the file may have been cut short")
    for page in tif.pages:
        _check_page(page, path, size)


def _check_page(page: Any, path: Path, size: int | None = None) -> None:
    _check_frame_size(int(page.imagelength), int(page.imagewidth), path)
    size = path.stat().st_size if size is None else size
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


def _load_manifest(path: Path) -> Any:
    """The manifest's JSON: a regular file of bounded size, nested at most a few levels.

    The size is checked before reading, so a manifest that is (or links to) a device or a FIFO
    is refused instead of read forever.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as e:
        raise InputError(str(path), f"cannot read ({e.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise InputError(str(path), "is not a regular file")
        if info.st_size > MAX_MANIFEST_BYTES:
            raise InputError(str(path), f"is {info.st_size / 2**20:.0f} MiB; a manifest may be "
                                        f"at most {MAX_MANIFEST_BYTES // 2**20} MiB")
        raw = f.read(MAX_MANIFEST_BYTES + 1)
    if len(raw) > MAX_MANIFEST_BYTES:
        raise InputError(str(path), "grew while it was read")
    try:
        data = json.loads(raw.decode("utf-8"))
    except json.JSONDecodeError as e:
        raise InputError(str(path), f"not valid JSON (line {e.lineno}: {e.msg})") from None
    except UnicodeDecodeError:
        raise InputError(str(path), "not UTF-8 text") from None
    except RecursionError:
        raise InputError(str(path), f"nested more than {MAX_MANIFEST_NESTING} levels "
                                    "deep") from None
    if _nesting(data) > MAX_MANIFEST_NESTING:
        raise InputError(str(path), f"nested more than {MAX_MANIFEST_NESTING} levels deep")
    return data


def _nesting(value: Any) -> int:
    """How deeply lists and objects nest in a JSON value (iteratively: no recursion limit)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, depth)
            if depth <= MAX_MANIFEST_NESTING:
                stack.extend((v, depth + 1) for v in (item.values() if isinstance(item, dict)
                                                      else item))
    return deepest


def frame_file(dump: Path, name: str, where: str, allow_outside: bool = False,
               must_exist: bool = True) -> Path:
    """The file a manifest names for a frame: inside the dump (unless allowed), a regular file.

    A name that leaves the dump (``../x.tif``, an absolute path, a symbolic link pointing
    out) is refused unless ``allow_outside`` (``--allow-outside-dump``). ``must_exist=False``:
    a frame still to arrive (``--watch``) passes.
    """
    hint = "; --allow-outside-dump permits frames outside the dump"
    if "\0" in name or not name.strip():
        raise InputError(where, f"{name!r} is not a file name")
    if Path(name).is_absolute() and not allow_outside:
        raise InputError(where, f"{name} is an absolute path; frames must lie inside the dump"
                                + hint)
    path = dump / name
    try:
        real = path.resolve(strict=False)
        if not allow_outside and not real.is_relative_to(dump.resolve()):
            raise InputError(where, f"{name} leads outside the dump (to {real})" + hint)
        info = path.stat()
    except FileNotFoundError:
        if not must_exist:
            return path
        raise InputError(where, f"{name} not found") from None
    except (OSError, RuntimeError) as e:
        reason = getattr(e, "strerror", None) or str(e)
        raise InputError(where, f"{name}: {reason}") from None
    if not stat.S_ISREG(info.st_mode):
        raise InputError(where, f"{name} is not a regular file")
    return path


def _image_files(folder: Path, allow_outside: bool = False) -> tuple[list[Path], list[str]]:
    """Image files of the dominant naming pattern, naturally sorted, and what was left out.

    A dump may hold other pictures beside its frames (a vendor's preview, a reference result);
    the frames are the largest group sharing one name pattern with the digits taken out.
    """
    files = [frame_file(folder, p.name, str(p), allow_outside) for p in folder.iterdir()
             if p.suffix.lower() in IMAGE_SUFFIXES and (p.is_file() or p.is_symlink())]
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
        with _tiff_log(path) as problems, tifffile.TiffFile(path) as tif:
            _check_tiff_pages(tif, path, problems)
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


def open_dump(path: str | Path, allow_outside_dump: bool = False) -> Acquisition:
    """Validate a dump and describe its frames, reading only the first one.

    Frames must lie inside the dump unless ``allow_outside_dump``.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(str(path), "dump not found")
    if path.is_file():
        if path.suffix.lower() not in (".tif", ".tiff"):
            raise InputError(str(path), "a dump is a folder or one multi-page TIFF")
        if _tiff_pages(path) == 1:
            return _finish(Acquisition(path, _single_manifest(path), [path]))
        return _finish(Acquisition(path, *_multipage(path)))
    manifest_path = path / MANIFEST
    if manifest_path.exists():
        manifest = parse_manifest(_load_manifest(manifest_path), str(manifest_path))
        files = [frame_file(path, name, f"{manifest_path}: frames[{k}].file", allow_outside_dump)
                 for k, name in enumerate(manifest.files)]
        for images in manifest.auxiliary_images().values():  # flat, dark, calibration frames
            for where, name in images:
                frame_file(path, name, f"{manifest_path}: {where}", allow_outside_dump)
        return _finish(Acquisition(path, manifest, files))
    files, skipped = _image_files(path, allow_outside_dump)
    if not files:
        raise InputError(str(path), f"empty dump: no {MANIFEST} and no image files")
    if len(files) == 1:
        # one image: a single photograph (CONTRACT §4), unless it is a multi-page TIFF stack
        if files[0].suffix.lower() in (".tif", ".tiff") and _tiff_pages(files[0]) > 1:
            return _finish(Acquisition(path, *_multipage(files[0])))
        return _finish(Acquisition(path, _single_manifest(files[0]), files, skipped=skipped))
    manifest = parse_manifest(
        {"sweep": "stage", "z_unit": "frame",
         "frames": [{"file": f.name, "stage_z": float(k)} for k, f in enumerate(files)]},
        str(path),
    )
    return _finish(Acquisition(path, manifest, files, skipped=skipped))


def _tiff_pages(path: Path) -> int:
    """Planes along the stack axis of a TIFF's first series (1 for a plain image)."""
    try:
        with tifffile.TiffFile(path) as tif:
            series = tif.series[0]
            shape, axes = series.shape, series.axes
    except Exception as e:
        raise InputError(str(path), f"unreadable or truncated TIFF ({e})") from None
    is_color = axes.endswith("S") and shape[-1] in (3, 4)
    planes = shape[:-3] if is_color else shape[:-2]
    return int(np.prod(planes)) if planes else 1


def _single_manifest(image: Path) -> Manifest:
    """The manifest of a folder (or a TIFF) holding one photograph."""
    return parse_manifest({"sweep": "single", "frames": [{"file": image.name}]}, str(image))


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
