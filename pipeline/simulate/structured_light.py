"""``dfd simulate --kind structured-light``: a rendered structured-light dump (CONTRACT §5).

The rendering is :func:`kernels.render_structured.render_structured_light`: a projector focused
nearer than the working range casts stripes at equally spaced phases onto a textured scene (the
seed's 4 cm staircase, a plane, a tilted plane, a dome, waves), seen by a sharp camera (the
seed's set-up) or, with ``camera_focus_mm``, a slightly defocused one; shot and read noise and
ambient light; a flat and a dark frame; calibration frames of a uniform flat target at depths
spanning the range and 5 mm beyond. Written into the dump: ``stripes_K.tif``, ``flat.tif``,
``dark.tif``, ``calibration_K.tif`` (grey ``uint16`` or ``uint8``), ``acquisition.json``,
``ground_truth_depth.npy`` (mm), ``ground_truth_blur.npy`` (the projector's σ, px) and
``ground_truth.json``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import tifffile

from kernels.render_structured import PSFS, SCENES, Camera, Projector, render_structured_light
from kernels.render_structured import scene_depth as render_scene_depth
from pipeline.errors import InputError
from pipeline.simulate.dump_writer import texture_files, write_dump
from pipeline.simulate.scenes import TEXTURES, load_texture


@dataclass
class StructuredLightSpec:
    """Everything that defines a rendered structured-light dump; deterministic per ``seed``."""

    scene: str = "staircase"
    texture: str = "gravel"
    width: int = 640
    height: int = 480
    phases: int = 4
    period_px: float = 16.0
    duty: float = 0.5
    orientation: str = "vertical"
    depth_range: tuple[float, float] = (395.0, 445.0)
    projector_focus_mm: float = 380.0
    aperture_radius_mm: float = 4.4
    psf: str = "gaussian"
    camera_focus_mm: float | None = None  # None: sharp at every depth
    calibration_depths: int = 7
    flat: bool = True
    dark: bool = True
    read_noise: float = 0.002
    full_well: float = 20000.0
    dtype: str = "uint16"
    seed: int = 0


def _validate(spec: StructuredLightSpec) -> None:
    if spec.scene not in SCENES:
        raise InputError("--scene", f"unknown structured-light scene {spec.scene!r} (known: "
                                    f"{', '.join(SCENES)})")
    if spec.width < 32 or spec.height < 32:
        raise InputError("--size", "a structured-light dump must be at least 32×32 pixels")
    if spec.phases < 1:
        raise InputError("--phases", "must be >= 1")
    if spec.period_px < 3:
        raise InputError("--period", f"must be at least 3 px, got {spec.period_px:g}")
    if not 0 < spec.duty < 1:
        raise InputError("--duty", f"must lie in (0, 1), got {spec.duty:g}")
    if spec.orientation not in ("vertical", "horizontal"):
        raise InputError("--orientation", "must be vertical or horizontal")
    if spec.psf not in PSFS:
        raise InputError("--psf", f"must be one of {', '.join(PSFS)}")
    if spec.calibration_depths < 3:
        raise InputError("--calibration-depths", "must be >= 3")
    lo, hi = spec.depth_range
    if not 0 < lo < hi:
        raise InputError("--depth-range", f"needs 0 < MIN < MAX, got {list(spec.depth_range)}")
    if lo <= spec.projector_focus_mm < hi:
        raise InputError("--projector-focus", "must lie outside the working range (blur is "
                                              "the same on both sides of the focus)")
    if spec.dtype not in ("uint8", "uint16"):
        raise InputError("--dtype", "must be uint8 or uint16")
    for name in ("read_noise", "full_well"):
        if not getattr(spec, name) >= 0:
            raise InputError(f"--{name.replace('_', '-')}", "must be >= 0")
    if spec.texture not in TEXTURES and not Path(spec.texture).is_file():
        raise InputError("--texture", f"unknown texture {spec.texture!r} (known: "
                                      f"{', '.join(TEXTURES)}, or an image file)")


def simulate_structured(spec: StructuredLightSpec, out: str | Path,
                        overwrite: bool = False) -> Path:
    """Render the dump of ``spec`` into ``out`` (written whole, then renamed)."""
    _validate(spec)
    out = Path(out)
    shape = (spec.height, spec.width)
    projector = Projector(spec.period_px, spec.duty, spec.orientation, spec.projector_focus_mm,
                          spec.aperture_radius_mm, spec.psf)
    camera = Camera(focus_distance_mm=spec.camera_focus_mm, full_well=spec.full_well,
                    read_noise=spec.read_noise)
    lo, hi = spec.depth_range
    mid = 0.5 * (lo + hi)
    try:
        depth = render_scene_depth(spec.scene, shape, spec.depth_range, camera.mm_per_px(mid))
    except ValueError as e:
        raise InputError("--scene", str(e)) from None
    albedo = 0.12 + 0.83 * load_texture(spec.texture, shape, False).astype(np.float64)
    phases = [k * spec.period_px / spec.phases for k in range(spec.phases)]
    cal_depths = np.linspace(lo - 5.0, hi + 5.0, spec.calibration_depths)
    render = render_structured_light(depth, albedo, projector, camera, phases, spec.depth_range,
                                     cal_depths, np.random.default_rng(spec.seed))
    full = float(np.iinfo(spec.dtype).max)

    def pixels(image: np.ndarray) -> np.ndarray:
        return np.clip(np.rint(image * full), 0, full).astype(spec.dtype)

    images = {f"stripes_{k}.tif": f for k, f in enumerate(render.frames)}
    images.update({f"calibration_{k}.tif": f for k, f in enumerate(render.calibration)})
    manifest: dict = {
        "format": "dfd-acquisition/1", "sweep": "structured",
        "projector": {"pattern": "stripes", "period_px": spec.period_px, "duty": spec.duty,
                      "orientation": spec.orientation},
        "frames": [{"file": f"stripes_{k}.tif", "phase_px": p} for k, p in enumerate(phases)],
        "calibration": [{"file": f"calibration_{k}.tif", "phase_px": p, "depth_mm": d}
                        for k, (p, d) in enumerate(zip(render.calibration_phases_px,
                                                       render.calibration_depth_mm,
                                                       strict=True))],
        "depth_range_mm": [lo, hi],
        "optics": {"pixel_size_mm": camera.pixel_size_mm,
                   "magnification": camera.focal_length_mm / (mid - camera.focal_length_mm)},
        "simulated": {"scene": spec.scene, "texture": spec.texture, "seed": spec.seed},
    }
    if spec.flat:
        images["flat.tif"] = render.flat
        manifest["flat"] = "flat.tif"
    if spec.dark:
        images["dark.tif"] = render.dark
        manifest["dark"] = "dark.tif"

    def write(partial: Path) -> None:
        for name, image in images.items():
            tifffile.imwrite(partial / name, pixels(image), photometric="minisblack")
        (partial / "acquisition.json").write_text(json.dumps(manifest, indent=2))
        np.save(partial / "ground_truth_depth.npy", render.depth_mm.astype(np.float32))
        np.save(partial / "ground_truth_blur.npy", render.blur_px.astype(np.float32))
        truth = {"spec": asdict(spec), "depth_unit": "mm", "blur_unit": "px",
                 "projector": asdict(projector), "camera": asdict(camera)}
        (partial / "ground_truth.json").write_text(json.dumps(truth, indent=2))

    return write_dump(out, overwrite, write, texture_files([spec.texture]))
