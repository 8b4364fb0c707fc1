"""``dfd simulate``: render a synthetic acquisition dump with known depth.

A scene is a real texture (scikit-image's sample images, or any image file) draped over a
height map. Each frame blurs it with the per-pixel Gaussian spread the optics give for that
frame's focus setting (:func:`kernels.render.defocus`, whose docstring says how depth edges
are approximated), optionally shifts and magnifies it, adds shot and read noise, and quantises.

Written beside the frames: ``acquisition.json`` (CONTRACT.md §1), ``ground_truth_depth.npy``
(depth in the manifest's unit, in the reference frame's pixel grid), ``ground_truth_aif.npy``
(the sharp texture) and ``ground_truth.json`` (scene parameters and per-frame transforms).
The dump is written whole and renamed into place (:class:`~pipeline.store.replacement.
FolderWriter`); ``--overwrite`` replaces only a dump this command wrote, never another folder.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tifffile
from numpy.typing import NDArray

from kernels.optics import ImageDistanceSweep, StageSweep, ThinLens
from kernels.render import defocus, sensor_noise, similarity_warp
from pipeline.config import load_optics_preset
from pipeline.errors import InputError, optics_errors
from pipeline.progress import Progress
from pipeline.simulate.dump_writer import texture_files, write_dump
from pipeline.simulate.scenes import height_map, load_texture, mirror_mosaic


@dataclass
class SimulationSpec:
    """Everything that defines a rendered stack; deterministic for a given ``seed``."""

    scene: str = "gradient"
    texture: str = "gravel"
    width: int = 640
    height: int = 480
    frames: int = 13
    sweep: str = "image_distance"
    optics: str = "demo"
    depth_range: tuple[float, float] | None = None
    blur_slope: float = 0.5
    blur_floor: float = 0.0
    z_step: float = 1.0
    z_unit: str = "frame"
    write_blur_slope: bool = False
    read_noise: float = 0.004
    full_well: float = 30000.0
    shift_px: float = 0.0
    magnification_step: float = 0.0
    dtype: str = "uint16"
    color: bool = False
    seed: int = 0
    mosaic: int = 1
    extra: dict[str, Any] = field(default_factory=dict)


def _validate(spec: SimulationSpec) -> None:
    if spec.frames < 2:
        raise InputError("--frames", "a defocus stack needs at least two frames")
    if spec.width < 8 or spec.height < 8:
        raise InputError("--size", "frames must be at least 8×8 pixels")
    if spec.sweep not in ("image_distance", "stage"):
        raise InputError("--sweep", "must be 'image_distance' or 'stage'")
    if spec.dtype not in ("uint8", "uint16"):
        raise InputError("--dtype", "must be uint8 or uint16")
    if spec.mosaic < 1 or spec.mosaic > min(spec.width, spec.height) // 8:
        raise InputError("--mosaic", "must be >= 1 and leave tiles of at least 8 px")
    for name in ("read_noise", "full_well", "shift_px"):
        if not getattr(spec, name) >= 0:
            raise InputError(f"--{name.replace('_', '-')}", "must be >= 0")


def _scene_depths(spec: SimulationSpec, heights: NDArray) -> tuple[
        NDArray, Any, dict[str, Any]]:
    """Ground-truth depth, the sweep, and the manifest fields that describe it."""
    n = spec.frames
    if spec.sweep == "image_distance":
        preset = load_optics_preset(spec.optics)
        o = preset["optics"]
        lo, hi = spec.depth_range or preset.get("depth_range_mm", (None, None))
        if lo is None or not lo < hi:
            raise InputError("--depth-range", "an image-distance sweep needs min < max (mm)")
        with optics_errors():
            lens = ThinLens(o["focal_length_mm"], o["lens_radius_mm"], o["rho_px_per_mm"])
            s = np.linspace(lens.vergence(lo), lens.vergence(hi), n)
            sweep = ImageDistanceSweep(lens, tuple(float(v) for v in 1.0 / s))
        margin = 0.05 * (hi - lo)
        depth = (hi - margin) - heights * (hi - lo - 2 * margin)
        manifest = {
            "sweep": "image_distance", "optics": dict(o), "depth_range_mm": [lo, hi],
            "frames": [{"file": f"frame_{k:03d}.tif", "image_distance_mm": v}
                       for k, v in enumerate(sweep.image_distance_mm)],
        }
        return depth, sweep, manifest
    z = tuple(float(k * spec.z_step) for k in range(n))
    with optics_errors():
        sweep = StageSweep(z, spec.blur_slope, spec.blur_floor, spec.z_unit)
    z_lo, z_hi = z[0], z[-1]
    margin = 0.05 * (z_hi - z_lo)
    depth = z_lo + margin + heights * (z_hi - z_lo - 2 * margin)
    manifest: dict[str, Any] = {
        "sweep": "stage", "z_unit": spec.z_unit,
        "frames": [{"file": f"frame_{k:03d}.tif", "stage_z": zk} for k, zk in enumerate(z)],
    }
    if spec.write_blur_slope:
        manifest["blur_slope_px"] = spec.blur_slope
    return depth, sweep, manifest


def simulate(spec: SimulationSpec, out: str | Path, overwrite: bool = False,
             quiet: bool = False) -> Path:
    """Render the dump described by ``spec`` into ``out`` (written whole, then renamed).

    ``spec.mosaic = n`` renders a stack ``n`` times smaller and mirror-tiles every frame and the
    truth ``n × n``: a quick way to make very large stacks for volume and memory tests.
    """
    _validate(spec)
    out = Path(out)
    return write_dump(out, overwrite, lambda folder: _render(spec, folder, quiet),
                      texture_files([spec.texture]))


def _render(spec: SimulationSpec, partial: Path, quiet: bool) -> None:
    rng = np.random.default_rng(spec.seed)
    full_shape = (spec.height, spec.width)
    shape = (-(-spec.height // spec.mosaic), -(-spec.width // spec.mosaic))
    grow = (lambda a: a) if spec.mosaic == 1 else (
        lambda a: mirror_mosaic(a, spec.mosaic, full_shape))
    sharp = load_texture(spec.texture, shape, spec.color)
    depth, sweep, manifest = _scene_depths(spec, height_map(spec.scene, shape))
    ref = spec.frames // 2
    transforms = []
    for k in range(spec.frames):
        shift = (0.0, 0.0) if k == ref or spec.shift_px == 0 else tuple(
            float(v) for v in rng.normal(0, spec.shift_px, 2))
        transforms.append({"shift": list(shift),
                           "scale": float((1 + spec.magnification_step) ** (k - ref))})

    full = float(np.iinfo(spec.dtype).max)
    progress = Progress("simulate", spec.frames, "frames", quiet)
    for k in range(spec.frames):
        img = defocus(sharp, sweep.sigma(depth, k))
        t = transforms[k]
        if t["shift"] != [0.0, 0.0] or t["scale"] != 1.0:
            img = similarity_warp(img, tuple(t["shift"]), t["scale"])
        img = sensor_noise(img, rng, spec.full_well, spec.read_noise)
        pixels = grow(np.clip(np.rint(img * full), 0, full).astype(spec.dtype))
        tifffile.imwrite(partial / f"frame_{k:03d}.tif", pixels,
                         photometric="rgb" if spec.color else "minisblack")
        progress.advance()
    manifest = {"format": "dfd-acquisition/1", **manifest,
                "simulated": {"scene": spec.scene, "texture": spec.texture,
                              "seed": spec.seed}}
    (partial / "acquisition.json").write_text(json.dumps(manifest, indent=2))
    np.save(partial / "ground_truth_depth.npy", grow(depth.astype(np.float32)))
    np.save(partial / "ground_truth_aif.npy", grow(sharp.astype(np.float32)))
    truth = {"spec": asdict(spec), "reference_frame": ref, "transforms": transforms,
             "depth_unit": "mm" if spec.sweep == "image_distance" else spec.z_unit}
    (partial / "ground_truth.json").write_text(json.dumps(truth, indent=2))
