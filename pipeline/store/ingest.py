"""``dfd ingest DUMP STORE``: an acquisition dump into a chunked zarr store.

Frames are decoded one at a time into a frame-chunked staging array, then copied band by band
into ``frames`` with z unchunked, so memory holds one frame plus one band of tiles at most. The
store is written as ``STORE.partial`` and renamed when complete
(:class:`~pipeline.store.replacement.FolderWriter`: ``--overwrite`` replaces only a store, never
the dump or a folder holding it; both folders are locked while ingest writes). Whatever goes
wrong, a full disk included, the partial store is removed once every write in flight is done.

``--watch`` follows an acquisition in progress: it waits for the manifest, takes each frame once
its file is complete (its size stable over ``settle`` seconds and decodable, or renamed into
place), and finishes when every frame of the manifest is in. Interrupted (Ctrl-C), it keeps a
consistent store of the frames that arrived in order, marked as an incomplete acquisition.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zarr

from pipeline.errors import InputError, environment_error
from pipeline.progress import Progress
from pipeline.store import layout as st
from pipeline.store.dump import MANIFEST, Acquisition, frame_file, open_dump
from pipeline.store.manifest import Manifest, parse_manifest
from pipeline.store.record import write_record
from pipeline.store.replacement import FolderWriter, check_target

INGEST_STAGING = f"{st.STAGING}/ingest"


def check_tile(tile: int) -> int:
    if isinstance(tile, bool) or not isinstance(tile, int) or tile < 1:
        raise InputError("--tile", f"must be a positive number of pixels, got {tile!r}")
    return tile


class StoreWriter:
    """Writes one store: frames into staging as they come, then the final layout and metadata.

    ``inputs`` are the paths the store is made from (the dump, its frame files): the store
    may neither contain them nor lie inside them.
    """

    def __init__(self, store: Path, overwrite: bool, tile: int,
                 inputs: Sequence[Path] = ()) -> None:
        self.store = Path(store)
        self.tile = check_tile(tile)
        self.folder = FolderWriter(self.store, st.STORE, overwrite, "dfd ingest", inputs)
        self.partial = self.folder.partial
        try:
            self.group = zarr.open_group(self.partial, mode="a", zarr_format=3)
            write_record(self.partial, {"format": st.FORMAT, "complete": False})
            zarr.open_group(self.partial / st.STAGING, mode="a", zarr_format=3)
        except BaseException:
            self.folder.abandon()
            raise
        self.staging: zarr.Group | None = None
        self.arrived: set[int] = set()

    def add(self, acq: Acquisition, k: int) -> None:
        """Decode frame ``k`` of ``acq`` and put it in the staging arrays."""
        lum, color = acq.read_frame(k)
        where = str(acq.files[k]) if acq.files else f"{acq.multipage} (page {k})"
        n, (h, w) = acq.n_frames, acq.shape
        if lum.shape != (h, w):
            raise InputError(where, f"frame shape {lum.shape} differs from frame 0 {(h, w)}")
        if (color is not None) != acq.is_color or lum.dtype != acq.dtype:
            raise InputError(where, "frames mix grey and colour, or pixel types")
        if self.staging is None:
            t = (1, min(self.tile, h), min(self.tile, w))
            self.staging = zarr.open_group(self.partial / INGEST_STAGING, mode="w",
                                           zarr_format=3)
            self.staging.create_array("frames", shape=(n, h, w), chunks=t, dtype=acq.dtype)
            if acq.is_color:
                self.staging.create_array("color", shape=(n, h, w, 3), chunks=t + (3,),
                                          dtype=acq.dtype)
        self.staging["frames"][k] = lum
        if color is not None:
            self.staging["color"][k] = color
        self.arrived.add(k)

    def finish(self, acq: Acquisition, manifest: Manifest | None = None,
               n_frames: int | None = None, extra: dict[str, Any] | None = None) -> Path:
        """Copy the first ``n_frames`` staged frames into place, write metadata, commit."""
        assert self.staging is not None
        n = acq.n_frames if n_frames is None else n_frames
        h, w = acq.shape
        t = (min(self.tile, h), min(self.tile, w))
        names = ["frames"] + (["color"] if acq.is_color else [])
        for name in names:
            src = self.staging[name]
            shape = (n,) + src.shape[1:]
            dst = self.group.create_array(
                name, shape=shape, chunks=(n,) + t + shape[3:], dtype=src.dtype,
                dimension_names=("z", "y", "x", "c")[: len(shape)])
            for y0 in range(0, h, t[0]):
                band = slice(y0, min(y0 + t[0], h))
                dst[:, band] = src[:n, band]
        shutil.rmtree(self.partial / INGEST_STAGING)
        manifest = manifest or acq.manifest
        for name in manifest.auxiliary_images():  # e.g. flat, dark and calibration frames
            images = acq.read_auxiliary(name)
            self.group.create_array(name, data=images, chunks=(1,) + t,
                                    dimension_names=("z", "y", "x"))
        pixel = manifest.optics.object_pixel_mm() if manifest.optics else None
        self.group.attrs["ome"] = st.ome_metadata(*manifest.z_scale(), pixel,
                                                  None if pixel is None else "mm")
        self.group.attrs["dfd"] = {
            "format": st.FORMAT,
            "manifest": manifest.to_json(),
            "source": str(acq.source),
            "depth_unit": manifest.depth_unit,
            "frames": {"luminance": "BT.601" if acq.is_color else "as acquired",
                       "dtype": str(acq.dtype)},
            "arrays": {},
            **(extra or {}),
            "complete": True,
        }
        return self.folder.commit()

    def abandon(self) -> None:
        self.folder.abandon()


def _os_failure(e: OSError, store: Path) -> BaseException:
    """A full disk or a read-only folder is the user's to fix: one line naming the store."""
    return environment_error(e, str(store), "nothing was written") or e


def ingest(dump: str | Path, store: str | Path, overwrite: bool = False, tile: int = st.TILE,
           quiet: bool = False, manifest: Manifest | None = None,
           allow_outside_dump: bool = False) -> Path:
    """Validate ``dump`` and write it to ``store``; returns the store path.

    ``manifest`` is recorded instead of the dump's own (the same frames: ``dfd run`` merges a
    descriptor's ``[acquisition]`` keys into it). Frames must lie inside the dump unless
    ``allow_outside_dump``.
    """
    check_tile(tile)
    acq = open_dump(dump, allow_outside_dump)
    if manifest is not None:
        if manifest.files != acq.manifest.files:
            raise ValueError("a replacement manifest must list the dump's own frames")
        acq.manifest = manifest
    store = Path(store)
    try:
        writer = StoreWriter(store, overwrite, tile, [Path(dump), *acq.files])
    except OSError as e:
        raise _os_failure(e, store) from None
    progress = Progress("ingest", acq.n_frames, "frames", quiet)
    if acq.skipped:
        progress.note(f"not frames, left out: {', '.join(acq.skipped)}")
    try:
        for k in range(acq.n_frames):
            writer.add(acq, k)
            progress.advance()
        return writer.finish(acq)
    except OSError as e:
        writer.abandon()
        raise _os_failure(e, store) from None
    except BaseException:
        writer.abandon()
        raise


def _complete_file(path: Path, sizes: dict[Path, tuple[int, float]], settle: float) -> bool:
    """A frame file is complete once its size has not changed for ``settle`` seconds."""
    if not path.is_file():
        return False
    size, now = path.stat().st_size, time.monotonic()
    seen = sizes.get(path)
    if seen is None or seen[0] != size:
        sizes[path] = (size, now)
        return settle <= 0 and size > 0
    return size > 0 and now - seen[1] >= settle


def ingest_watch(dump: str | Path, store: str | Path, overwrite: bool = False,
                 tile: int = st.TILE, poll: float = 0.2, settle: float = 1.0,
                 timeout: float | None = None, quiet: bool = False,
                 allow_outside_dump: bool = False) -> Path:
    """Follow an acquisition in progress in folder ``dump`` (see the module docstring).

    ``timeout`` (seconds without a new frame) ends the wait with an InputError.
    """
    dump, store = Path(dump), Path(store)
    check_tile(tile)
    if dump.exists() and not dump.is_dir():
        raise InputError(str(dump), "--watch follows a folder")
    check_target(store, st.STORE, overwrite, [dump])
    progress = Progress("ingest --watch", 0, "frames", quiet)
    last_news = time.monotonic()

    def waited_too_long(what: str) -> None:
        if timeout is not None and time.monotonic() - last_news > timeout:
            raise InputError(str(dump), f"no {what} for {timeout:.0f} s")

    sizes: dict[Path, tuple[int, float]] = {}
    while not _complete_file(dump / MANIFEST, sizes, settle):  # the folder may not exist yet
        waited_too_long(MANIFEST)
        time.sleep(poll)
    acq = _open_growing(dump, allow_outside_dump)
    progress.total = acq.n_frames
    writer: StoreWriter | None = None
    undecodable: dict[Path, tuple[int, float]] = {}
    try:
        writer = StoreWriter(store, overwrite, tile, [dump, *acq.files])
        while len(writer.arrived) < acq.n_frames:
            news = False
            for k in range(acq.n_frames):
                path = acq.files[k]
                if k in writer.arrived or not _complete_file(path, sizes, settle):
                    continue
                try:
                    if not acq.shape[0]:
                        acq = _with_first_frame(acq, k)
                    writer.add(acq, k)
                except InputError:
                    # a writer may pause longer than `settle`; give it time before failing
                    size = path.stat().st_size
                    first = undecodable.setdefault(path, (size, time.monotonic()))
                    if first[0] != size:
                        undecodable[path] = (size, time.monotonic())
                    elif time.monotonic() - first[1] > max(30.0, 10 * settle):
                        raise
                    sizes.pop(path, None)
                    continue
                progress.advance()
                news = True
            if news:
                last_news = time.monotonic()
            else:
                waited_too_long("new frame")
                time.sleep(poll)
        return writer.finish(acq)
    except KeyboardInterrupt:
        if writer is None:
            raise
        n = 0
        while n in writer.arrived:
            n += 1
        if n < 2:
            writer.abandon()
            progress.note("interrupted before two frames arrived; no store written")
            raise
        writer.finish(acq, acq.manifest.first_frames(n), n, {"acquisition_incomplete": {
            "frames_received": n, "frames_expected": acq.n_frames}})
        progress.note(f"interrupted: {store} holds frames 0-{n - 1} of {acq.n_frames}")
        raise
    except OSError as e:
        if writer is not None:
            writer.abandon()
        raise _os_failure(e, store) from None
    except BaseException:
        if writer is not None:
            writer.abandon()
        raise


def _open_growing(dump: Path, allow_outside_dump: bool = False) -> Acquisition:
    """The dump's manifest before its frames exist: validate it, defer the image checks
    (frame names must still stay inside the dump)."""
    from pipeline.store.dump import _load_manifest

    where = dump / MANIFEST
    manifest = parse_manifest(_load_manifest(where), str(where))
    files = [frame_file(dump, name, f"{where}: frames[{k}].file", allow_outside_dump,
                        must_exist=False) for k, name in enumerate(manifest.files)]
    return Acquisition(dump, manifest, files, shape=(0, 0))


def _with_first_frame(acq: Acquisition, k: int) -> Acquisition:
    """Shape, dtype and colour come from the first frame that arrives."""
    lum, color = acq.read_frame(k)
    acq.shape = (int(lum.shape[0]), int(lum.shape[1]))
    acq.dtype, acq.is_color = lum.dtype, color is not None
    return acq
