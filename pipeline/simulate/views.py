"""``dfd simulate --kind views``: three views of a deep layered scene for several focus groups.

The scene (:func:`kernels.render_views.deep_scene`): a back wall at the far end of the range, a
floor rising from the near end, three objects at random depths, real textures. The camera is
an optics preset's lens (``configs/optics/deep-scene.toml`` by default: 12 mm, f/2, 6 µm pixels
at 640 px across; another width keeps the sensor and the field of view, so pixels grow) with
views ``baseline_mm`` apart. Unless focus distances are given, the groups are the fewest focus
settings whose depths of field cover the range for a ``coc_px`` circle of confusion
(:func:`kernels.optics.plan_focus_settings`); out of its depth of field a group's views are
blurred (:func:`kernels.render_views.render_views`).

Written: ``g{G}_{view}.tif`` frames, ``acquisition.json`` (CONTRACT §6, with ``stereo``,
``disparity_range_px`` and ``groups``), ``ground_truth_depth.npy`` (centre view, mm) and
``ground_truth_disparity.npy`` (centre view, px, relative to the zero-disparity plane).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import tifffile

from kernels.optics import ThinLens, disparity_from_depth, plan_focus_settings
from kernels.render_views import VIEWS, deep_scene, render_views
from pipeline.config import load_optics_preset
from pipeline.errors import InputError, optics_errors
from pipeline.progress import Progress
from pipeline.simulate.dump_writer import texture_files, write_dump
from pipeline.simulate.scenes import load_texture

REFERENCE_WIDTH = 640  # the preset's pixel size is for this many pixels across


@dataclass
class ViewsSpec:
    """Everything that defines a rendered views dump; deterministic for a given ``seed``."""

    width: int = 640
    height: int = 480
    optics: str = "deep-scene"
    depth_range: tuple[float, float] | None = None
    baseline_mm: float | None = None
    coc_px: float = 4.0
    focus_mm: tuple[float, ...] = ()
    textures: tuple[str, ...] = ("brick", "gravel", "astronaut", "coffee",
                                 "immunohistochemistry")
    zero_disparity_px: float = 0.0
    read_noise: float = 0.004
    full_well: float = 30000.0
    seed: int = 0
    extra: dict = field(default_factory=dict)


def _validate(spec: ViewsSpec) -> None:
    if spec.width < 16 or spec.height < 16:
        raise InputError("--size", "views must be at least 16×16 pixels")
    if len(spec.textures) < 1:
        raise InputError("--texture", "give at least one texture")
    for name in ("read_noise", "full_well"):
        if not getattr(spec, name) >= 0:
            raise InputError(f"--{name.replace('_', '-')}", "must be >= 0")
    if not spec.coc_px > 0:
        raise InputError("--coc-px", "must be > 0")
    if spec.baseline_mm is not None and not 0 < spec.baseline_mm < float("inf"):
        raise InputError("--baseline", f"must be a finite distance > 0 mm, got "
                                       f"{spec.baseline_mm}")
    for f in spec.focus_mm:
        if not f > 0:  # inf: focused at infinity
            raise InputError("--focus", f"must be a distance > 0 mm, got {f}")
    if not abs(spec.zero_disparity_px) < spec.width:
        raise InputError("--zero-disparity", f"must be a finite shift within ±{spec.width} "
                                             f"px (the image width), got "
                                             f"{spec.zero_disparity_px}")


def simulate_views(spec: ViewsSpec, out: str | Path, overwrite: bool = False,
                   quiet: bool = False) -> Path:
    """Render the views dump of ``spec`` into ``out`` (written whole, then renamed)."""
    _validate(spec)
    out = Path(out)
    preset = load_optics_preset(spec.optics)
    o = dict(preset["optics"])
    scale = REFERENCE_WIDTH / spec.width
    pixel = float(o["pixel_size_mm"]) * scale
    near, far = spec.depth_range or preset.get("depth_range_mm", (None, None))
    if near is None or not near < far:
        raise InputError("--depth-range", "a views scene needs near < far (mm)")
    if not 0 < near < far < float("inf"):
        raise InputError("--depth-range", f"needs finite distances 0 < near < far, got "
                                          f"{near} {far} mm")
    if not 0.9 * far > 1.05 * near:  # the objects' bands, :func:`_object_bands`
        raise InputError("--depth-range" if spec.depth_range else f"--optics {spec.optics}",
                         f"{near}-{far} mm is too shallow for a views scene: far must "
                         "exceed 1.17 × near")
    baseline = (spec.baseline_mm if spec.baseline_mm is not None
                else float(preset.get("stereo", {}).get("baseline_mm", 15.0)))
    if not baseline > 0:
        raise InputError("--baseline", f"must be > 0 mm, got {baseline}")
    with optics_errors():
        lens = ThinLens(o["focal_length_mm"], o["lens_radius_mm"], o["rho_px_per_mm"] / scale)
        for f in spec.focus_mm:
            if f <= lens.focal_length_mm:
                raise InputError("--focus", f"{f} mm is not beyond the focal length "
                                            f"{lens.focal_length_mm} mm; nothing focuses there")
        focus = list(spec.focus_mm) or [s.focus_distance_mm for s in plan_focus_settings(
            lens, near, far, spec.coc_px * pixel).settings]
    focal_px = float(o["focal_length_mm"]) / pixel
    shape = (spec.height, spec.width)
    rng = np.random.default_rng(spec.seed)
    names = [spec.textures[k % len(spec.textures)] for k in range(5)]
    textures = [load_texture(t, shape, False) for t in names]
    depths = sorted(float(rng.uniform(a, b)) for a, b in _object_bands(near, far))
    layers = deep_scene(shape, textures, focal_px, baseline, depths, far, near, rng)
    progress = Progress("simulate", len(focus), "groups", quiet)
    rendered = render_views(layers, shape, lens, focal_px, baseline, focus, rng,
                            spec.full_well, spec.read_noise, spec.zero_disparity_px)
    def write(partial: Path) -> None:
        frames = []
        for g, views in enumerate(rendered.views):
            for name, img in zip(VIEWS, views, strict=True):
                file = f"g{g}_{name}.tif"
                tifffile.imwrite(partial / file, np.clip(np.rint(img * 65535), 0, 65535).astype(
                    np.uint16), photometric="minisblack")
                frames.append({"file": file, "view": name, "group": g})
            progress.advance()
        d = disparity_from_depth([far, near], focal_px, baseline) - spec.zero_disparity_px
        manifest = {
            "format": "dfd-acquisition/1", "sweep": "views", "frames": frames,
            "stereo": {"baseline_mm": baseline, "focal_length_px": focal_px},
            "disparity_range_px": [float(np.floor(d[0])) - 1, float(np.ceil(d[1])) + 1],
            # a group focused at infinity: null, as `dfd plan` writes it (JSON has no inf)
            "groups": [{"id": g, "focus_distance_mm": f if np.isfinite(f) else None}
                       for g, f in enumerate(focus)],
            "optics": {**o, "pixel_size_mm": pixel, "rho_px_per_mm": lens.rho_px_per_mm},
            "depth_range_mm": [near, far],
            "simulated": {"kind": "views", "textures": names, "seed": spec.seed,
                          "object_depths_mm": depths, **spec.extra},
        }
        (partial / "acquisition.json").write_text(json.dumps(manifest, indent=2))
        np.save(partial / "ground_truth_depth.npy", rendered.depth_mm)
        np.save(partial / "ground_truth_disparity.npy", rendered.disparity)
        (partial / "ground_truth.json").write_text(json.dumps({"spec": asdict(spec)},
                                                              indent=2))

    return write_dump(out, overwrite, write, texture_files(spec.textures))


def _object_bands(near: float, far: float) -> list[tuple[float, float]]:
    """Three depth bands for the objects, even in inverse depth (as the groups' DOFs are)."""
    edges = 1.0 / np.linspace(1.0 / (1.05 * near), 1.0 / (0.9 * far), 4)
    return [(float(edges[k]), float(edges[k + 1])) for k in range(3)]
