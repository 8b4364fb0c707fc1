"""``dfd fuse STORE... --out STORE``: one depth map from the maps of several stores of one scene,
each trusted inside its depth of field (thesis 003; :mod:`kernels.depth_fusion`).

Each input contributes its ``depth``, its ``confidence`` and the frames whose sharpness says
where it is in focus: a views store's centre views, a focus sweep's frames (``registered`` when
present). The inputs must share the image shape and the depth unit, and must not declare
different scenes (the manifest's ``scene`` key, or what ``dfd simulate`` recorded).

The output store holds the first input's frames and manifest, the fused ``depth`` and
``confidence``, and ``fused/source`` (which input each pixel came from; −1 for filled voids);
its provenance lists the inputs.
"""

from __future__ import annotations

import json
import shutil
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from kernels.depth_fusion import ConfidenceFusionParams, DfeetParams, dfeet, fuse_by_confidence
from pipeline import __version__
from pipeline.errors import InputError
from pipeline.methods.base import intensity_scale
from pipeline.store import layout as st
from pipeline.store.manifest import VIEW_NAMES, Manifest, ViewsManifest
from pipeline.store.replacement import FolderWriter

METHODS = ("confidence", "dfeet")


def scene_of(manifest: Manifest) -> str | None:
    """What a store says its scene is: the manifest's ``scene``, else the simulation's."""
    data = manifest.to_json()
    if "scene" in data:
        return json.dumps(data["scene"], sort_keys=True)
    if "simulated" in data:
        sim = dict(data["simulated"])
        return json.dumps(sim, sort_keys=True)
    return None


def focus_frames(group: zarr.Group, manifest: Manifest) -> np.ndarray:
    """The frames whose sharpness marks where a store's depth is in focus, in ``[0, 1]``."""
    if isinstance(manifest, ViewsManifest):
        idx = [manifest.frame_of(g, VIEW_NAMES[1]) for g in manifest.groups]
        frames = group["frames"]
        data = np.stack([np.asarray(frames[k]) for k in idx])
    else:
        frames = group["registered" if "registered" in group else "frames"]
        data = np.asarray(frames[...])
    return data.astype(np.float32) * np.float32(intensity_scale(frames.dtype))


def nearer_of(manifest: Manifest) -> str:
    """Distances in mm are nearer when smaller; disparities and stage positions when larger."""
    return "smaller" if manifest.depth_is_distance and manifest.depth_unit != "px" else "larger"


def run_fuse(stores: list[Path], out: Path, method: str = "confidence",
             overwrite: bool = False) -> dict[str, Any]:
    """Fuse the ``depth`` of ``stores`` into a new store ``out``."""
    if method not in METHODS:
        raise InputError("--method", f"must be one of {', '.join(METHODS)}, got {method!r}")
    if len(stores) < 2:
        raise InputError("STORE", "give at least two stores to fuse")
    groups = [st.open_store(s) for s in stores]
    manifests = [st.stack_manifest(g) for g in groups]
    depths, confidences, frames = [], [], []
    shape, unit, scene = None, None, None
    for path, group, manifest in zip(stores, groups, manifests, strict=True):
        depth = np.asarray(st.require_array(group, "depth")[...], np.float32)
        this_unit = st.dfd_attrs(group).get("depth_unit", manifest.depth_unit)
        this_scene = scene_of(manifest)
        if shape is None:
            shape, unit, scene = depth.shape, this_unit, this_scene
        elif depth.shape != shape:
            raise InputError(str(path), f"depth is {depth.shape[1]}×{depth.shape[0]}, the "
                                        f"first store's {shape[1]}×{shape[0]}: not one scene")
        elif this_unit != unit:
            raise InputError(str(path), f"depth is in {this_unit!r}, the first store's in "
                                        f"{unit!r}")
        elif this_scene is not None and scene is not None and this_scene != scene:
            raise InputError(str(path), "is a different scene from the first store's")
        conf = (np.asarray(group["confidence"][...], np.float32) if "confidence" in group
                else np.isfinite(depth).astype(np.float32))
        depths.append(depth)
        confidences.append(conf)
        frames.append(focus_frames(group, manifest))
    nearer = nearer_of(manifests[0])
    maps, conf = np.stack(depths), np.stack(confidences)
    if method == "dfeet":
        fused = dfeet(maps, frames, DfeetParams(nearer=nearer), confidences=conf)
    else:
        fused = fuse_by_confidence(maps, conf, frames, ConfidenceFusionParams(nearer=nearer))
    _write(stores, groups[0], out, overwrite, fused, method, unit)
    return {"store": str(out), "method": method, "inputs": [str(s) for s in stores],
            "depth_unit": unit}


def _write(stores: list[Path], first: zarr.Group, out: Path, overwrite: bool, fused: Any,
           method: str, unit: str) -> None:
    """A new store: the first input's frames and manifest, the fused arrays, then commit.

    Written through :class:`~pipeline.store.replacement.FolderWriter`: ``--overwrite`` replaces
    only a store, never an input, and a kill leaves the old ``out`` or the new one.
    """
    writer = FolderWriter(out, st.STORE, overwrite, "dfd fuse", inputs=stores)
    partial = writer.partial
    try:
        group = zarr.open_group(partial, mode="a", zarr_format=3)
        for name in ("frames", "color"):  # arrays are members by their folders
            if (Path(stores[0]) / name).exists():
                shutil.copytree(Path(stores[0]) / name, partial / name)
        provenance = {
            "method": f"fuse-{method}", "inputs": [str(s) for s in stores],
            "version": __version__, "depth_unit": unit,
            "created": datetime.now(UTC).isoformat(timespec="seconds"), "complete": True,
        }
        arrays = {"depth": fused.depth.astype(np.float32),
                  "confidence": fused.confidence.astype(np.float32),
                  "fused/source": fused.source.astype(np.int32)}
        for name, values in arrays.items():
            h, w = values.shape
            arr = group.create_array(name, shape=values.shape, dtype=values.dtype,
                                     chunks=(min(st.TILE, h), min(st.TILE, w)),
                                     fill_value=-1 if values.dtype == np.int32 else np.nan,
                                     dimension_names=("y", "x"))
            arr[...] = values
            arr.attrs["dfd"] = provenance
        meta = {key: value for key, value in dict(first.attrs["dfd"]).items()
                if key not in ("publishing",)}
        meta.update(arrays={name: provenance for name in arrays}, fused_from=provenance["inputs"],
                    depth_unit=unit, complete=True)
        group.attrs["ome"] = first.attrs.get("ome", {})
        group.attrs["dfd"] = meta
        writer.commit()
    except BaseException:
        writer.abandon()
        raise
