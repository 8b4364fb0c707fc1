"""``dfd simulate --kind single``: one rendered photograph of a layered scene (CONTRACT §4).

The scene and its rendering are :mod:`kernels.render_single` (textured planes at their own
depths in front of a backdrop, composited with occlusion through one thin lens). Written into
the dump: ``photo.tif`` (grey, ``uint8`` or ``uint16``), ``acquisition.json`` (``"sweep":
"single"``, the optics and ``focus_side``), ``ground_truth_blur.npy`` (σ in px),
``ground_truth_depth.npy`` (object distance in mm) and ``ground_truth.json`` (the scene).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import tifffile

from kernels.optics import FOCUS_SIDES, FocusedLens
from kernels.render_single import LayeredScene, render_single
from pipeline.errors import InputError, optics_errors
from pipeline.simulate.dump_writer import texture_files, write_dump
from pipeline.simulate.scenes import TEXTURES, load_texture

# the planes' textures after the ones asked for, in this order
FILL_TEXTURES = ("brick", "camera", "grass", "coffee", "gravel", "astronaut")


@dataclass
class SingleImageSpec:
    """Everything that defines a rendered photograph; deterministic for a given ``seed``."""

    texture: str = "gravel"  # comma-separated: one per plane, backdrop first
    width: int = 640
    height: int = 480
    planes: int = 4
    sigma_max: float = 4.0
    focus_side: str = "far"  # far | near | unknown (the manifest then has no focus_side)
    soft_edge: float = 0.0
    blurry_texture: float = 0.0
    slanted: bool = False
    focal_length_mm: float = 50.0
    f_number: float = 2.0
    pixel_size_mm: float = 0.0059
    focus_distance_mm: float = 1500.0
    read_noise: float = 0.002
    full_well: float = 20000.0
    dtype: str = "uint16"
    seed: int = 0

    def textures(self) -> list[str]:
        given = [t.strip() for t in self.texture.split(",") if t.strip()]
        fill = [t for t in FILL_TEXTURES if t not in given]
        return (given + fill)[: max(self.planes, len(given))]


def _validate(spec: SingleImageSpec) -> None:
    if spec.width < 16 or spec.height < 16:
        raise InputError("--size", "a photograph must be at least 16×16 pixels")
    if spec.planes < 1:
        raise InputError("--planes", "must be >= 1")
    if spec.focus_side not in (*FOCUS_SIDES, "unknown"):
        raise InputError("--focus-side", f"must be far, near or unknown, got {spec.focus_side!r}")
    if spec.dtype not in ("uint8", "uint16"):
        raise InputError("--dtype", "must be uint8 or uint16")
    for name in ("sigma_max", "soft_edge", "blurry_texture", "read_noise", "full_well"):
        if not 0 <= getattr(spec, name) < float("inf"):
            raise InputError(f"--{name.replace('_', '-')}", "must be a finite number >= 0")
    for name in spec.textures():
        if name not in TEXTURES and not Path(name).is_file():
            raise InputError("--texture", f"unknown texture {name!r} (known: "
                                          f"{', '.join(TEXTURES)}, or an image file)")


def simulate_single(spec: SingleImageSpec, out: str | Path, overwrite: bool = False) -> Path:
    """Render the photograph of ``spec`` into the dump ``out`` (written whole, then renamed)."""
    _validate(spec)
    out = Path(out)
    with optics_errors():
        lens = FocusedLens.from_optics(spec.focal_length_mm, spec.focus_distance_mm,
                                       f_number=spec.f_number, pixel_size_mm=spec.pixel_size_mm)
    side = "far" if spec.focus_side == "unknown" else spec.focus_side
    if side == "far" and spec.sigma_max >= lens.sigma_at_infinity:
        raise InputError("--sigma-max", f"this lens blurs at most {lens.sigma_at_infinity:.3g} "
                                        "px on the far side")
    shape = (spec.height, spec.width)
    scene = LayeredScene(shape, spec.planes, spec.sigma_max, side, spec.soft_edge,
                         spec.blurry_texture, spec.slanted, spec.full_well, spec.read_noise,
                         spec.seed)
    textures = [load_texture(name, shape, False) for name in spec.textures()]
    render = render_single(scene, textures, lens)
    full = float(np.iinfo(spec.dtype).max)
    pixels = np.clip(np.rint(render.image * full), 0, full).astype(spec.dtype)
    optics = {"focal_length_mm": spec.focal_length_mm, "f_number": spec.f_number,
              "pixel_size_mm": spec.pixel_size_mm, "focus_distance_mm": spec.focus_distance_mm}
    manifest = {"format": "dfd-acquisition/1", "sweep": "single",
                "frames": [{"file": "photo.tif"}], "optics": optics,
                "simulated": {"textures": spec.textures(), "seed": spec.seed}}
    if spec.focus_side != "unknown":
        manifest["focus_side"] = spec.focus_side

    def write(partial: Path) -> None:
        tifffile.imwrite(partial / "photo.tif", pixels, photometric="minisblack")
        (partial / "acquisition.json").write_text(json.dumps(manifest, indent=2))
        np.save(partial / "ground_truth_blur.npy", render.blur.astype(np.float32))
        np.save(partial / "ground_truth_depth.npy", render.depth.astype(np.float32))
        truth = {"spec": asdict(spec), "blur_unit": "px", "depth_unit": "mm",
                 "sigma_at_infinity_px": lens.sigma_at_infinity}
        (partial / "ground_truth.json").write_text(json.dumps(truth, indent=2))

    return write_dump(out, overwrite, write, texture_files(spec.textures()))
