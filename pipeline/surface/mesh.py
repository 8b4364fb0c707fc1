"""``dfd mesh``: a store's depth map to a textured surface (seed 004) in PLY, OBJ, STL or PCD.

Stages (each in :mod:`kernels.surface`):

1. **height** from ``depth`` (:func:`~kernels.surface.height_from_depth`), in mm when the stack
   is calibrated; pixels below ``min_confidence`` are dropped;
2. the **double-pass outlier filter** and optional **smoothing** on the height grid;
3. **grid down-sampling** to a step chosen so the mesh stays under ``max_triangles``;
4. **meshing** by ``mode``: ``delaunay`` (2.5D Delaunay by plane projection, default),
   ``grid`` (regular grid, streamed band by band: full resolution at bounded memory),
   ``ball-pivot`` or ``poisson`` (Open3D's direct methods, for scenes with jumps);
5. **discontinuity removal** (normal-angle and edge tests), vertex normals, colours and UVs;
6. **writing** by suffix (:mod:`pipeline.surface.mesh_io`), and an optional **preview** PNG
   (:mod:`pipeline.surface.preview`).

Colour comes from the store's ``aif`` array when there is one. Otherwise each pixel takes its
value from the frame focused nearest to its estimated depth (a depth-guided all-in-focus
composite; the mean of the frames where there is no depth).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from numpy.typing import NDArray

from kernels import surface as sf
from kernels.optics import OpticsError
from pipeline.config.sections import MeshOptions
from pipeline.errors import InputError
from pipeline.progress import Progress
from pipeline.store.atomic import check_output_file
from pipeline.store.layout import open_store, read_array, stack_manifest, store_array
from pipeline.store.manifest import FocusSweep, Manifest
from pipeline.surface.grid import GridMeshSource, band_count
from pipeline.surface.mesh_io import MeshData, MeshSource, check_suffix, write_surface

# Qhull needs about 1 kB per point; beyond this, --mode grid is the way to full resolution.
DELAUNAY_MAX_POINTS = 4_000_000
# Ball pivoting joins samples of one image row into upright slivers (folds, no area seen from
# the camera); faces within half a degree of vertical are removed.
SLIVER_DEG = 89.5
# The preview renders at most this many triangles (a coarser grid mesh beyond).
PREVIEW_MAX_TRIANGLES = 400_000
Z_UNITS_MM = {"mm": 1.0, "um": 1e-3, "µm": 1e-3, "micrometer": 1e-3, "nm": 1e-6, "m": 1e3}


@dataclass(frozen=True)
class Calibration:
    """Units of the surface: lateral ``scale`` (unit per px) and ``z_scale`` (unit per depth
    unit), with what they are in words."""

    scale: float
    lateral_unit: str
    z_scale: float
    z_unit: str
    reference: float | None

    @property
    def metric(self) -> bool:
        return self.lateral_unit == "mm" and self.z_unit == "mm"

    @property
    def units(self) -> str:
        return "mm" if self.metric else f"x, y in {self.lateral_unit}; z in {self.z_unit}"


def calibration(manifest: Manifest, opts: MeshOptions) -> Calibration:
    """Lateral and vertical scales from the options, else the manifest."""
    pixel = manifest.optics.object_pixel_mm() if manifest.optics else None
    if opts.lateral_scale > 0:
        scale, lateral_unit = opts.lateral_scale, "mm"
    elif pixel is not None:
        scale, lateral_unit = pixel, "mm"
    else:
        scale, lateral_unit = 1.0, "px"
    unit = manifest.depth_unit
    if opts.z_scale > 0:
        z_scale, z_unit = opts.z_scale, "mm"
    elif unit in Z_UNITS_MM:
        z_scale, z_unit = Z_UNITS_MM[unit], "mm"
    else:
        z_scale, z_unit = 1.0, unit
    rng = manifest.declared_range
    if manifest.depth_is_distance:
        reference = float(rng[1]) if rng else None
    else:
        reference = float(min(opts.z_sign * rng[0], opts.z_sign * rng[1])) if rng else None
    return Calibration(scale, lateral_unit, z_scale, z_unit, reference)


def surface_kind(manifest: Manifest) -> str:
    """How :func:`kernels.surface.height_from_depth` reads this store's depth."""
    return "image_distance" if manifest.depth_is_distance else "stage"


# --- colour ---------------------------------------------------------------------------------

def display_uint8(image: NDArray) -> NDArray[np.uint8]:
    """Any-dtype image as RGB uint8: black at 0, white at the 99.9th percentile (one scale for
    all channels, so hues are kept); greyscale is repeated into three channels."""
    a = np.asarray(image, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    finite = a[np.isfinite(a)]
    white = float(np.percentile(finite, 99.9)) if finite.size else 1.0
    white = white if white > 0 else (float(finite.max()) if finite.size and finite.max() > 0
                                     else 1.0)
    out = (np.clip(np.nan_to_num(a / white), 0, 1) * 255 + 0.5).astype(np.uint8)
    return np.repeat(out, 3, axis=-1) if out.shape[-1] == 1 else out


def focus_positions(manifest: Manifest) -> NDArray[np.float64] | None:
    """Where each frame is in focus, in the depth's unit; None when the optics cannot say."""
    if not isinstance(manifest, FocusSweep):
        return None
    try:
        return manifest.focus_depths()
    except (InputError, OpticsError):
        return None


def surface_texture(group: zarr.Group, depth: NDArray, manifest: Manifest,
                    band: int = 512) -> tuple[NDArray[np.uint8], str]:
    """The colour image a surface is textured with, and what it is."""
    if store_array(group, "aif") is not None:
        aif = read_array(group, "aif")
        if aif.shape[:2] != depth.shape:
            raise InputError("aif", f"shape {aif.shape} does not match depth {depth.shape}")
        return display_uint8(aif), "aif"
    color = store_array(group, "color")
    frames = color if color is not None else group["frames"]
    name = "color" if color is not None else "frames"
    focus = focus_positions(manifest)
    h, w = depth.shape
    out = np.empty((h, w) + frames.shape[3:], np.float32)
    nearest = None
    if focus is not None and len(focus) == frames.shape[0]:
        with np.errstate(invalid="ignore"):
            nearest = np.argmin(np.abs(depth[None] - focus[:, None, None]), axis=0)
        nearest[~np.isfinite(depth)] = -1
    for a in range(0, h, band):
        block = np.asarray(frames[:, a : a + band], dtype=np.float32)
        mean = block.mean(axis=0)
        if nearest is None:
            out[a : a + band] = mean
            continue
        k = nearest[a : a + band]
        idx = np.maximum(k, 0)[None, ..., None] if block.ndim == 4 else np.maximum(k, 0)[None]
        pick = np.take_along_axis(block, idx, axis=0)[0]
        missing = k < 0
        pick[missing] = mean[missing]
        out[a : a + band] = pick
    kind = "colour frame" if name == "color" else "frame"
    what = f"nearest-focus {kind}" if nearest is not None else f"mean of the {kind}s"
    return display_uint8(out), what


# --- the stage ------------------------------------------------------------------------------

@dataclass
class FilteredHeight:
    height: NDArray[np.float32]  # NaN where dropped
    n_estimates: int
    n_confident: int
    n_kept: int


def filter_height(height: NDArray, confidence: NDArray | None, opts: MeshOptions,
                  scale: float) -> FilteredHeight:
    """Confidence threshold, double-pass outlier filter, smoothing (in that order)."""
    h = np.asarray(height, np.float32).copy()
    n_est = int(np.isfinite(h).sum())
    if confidence is not None and opts.min_confidence > 0:
        h[~(confidence >= opts.min_confidence)] = np.nan
    n_conf = int(np.isfinite(h).sum())
    if opts.outliers and opts.outlier_method == "grid":
        h[~sf.double_pass_filter_grid(h, opts.outlier_threshold,
                                      opts.outlier_min_neighbors)] = np.nan
    elif opts.outliers and n_conf > opts.outlier_neighbors:
        points, idx = sf.grid_points(h, scale)
        keep = sf.double_pass_filter_points(points, opts.outlier_neighbors,
                                            opts.outlier_std_ratio, opts.outlier_radius * scale,
                                            opts.outlier_min_neighbors)
        h.ravel()[idx[~keep]] = np.nan
    h = sf.smooth_height(h, opts.smooth, opts.smooth_size, opts.smooth_sigma)
    return FilteredHeight(h, n_est, n_conf, int(np.isfinite(h).sum()))


def choose_step(n_valid: int, opts: MeshOptions) -> int:
    if opts.step > 0:
        return int(opts.step)
    if opts.points:
        return 1
    return sf.step_for_triangles(n_valid, opts.max_triangles)


def build_surface(height: NDArray, colors: NDArray[np.uint8], scale: float,
                  opts: MeshOptions, step: int, quiet: bool = True) -> MeshSource:
    """The mesh (or point cloud) of a filtered height grid, by ``opts.mode``. A streamed grid
    mesh reports its bands on stderr unless ``quiet``."""
    image_shape = height.shape
    slope = opts.max_slope_deg or None
    jump = opts.max_jump or None

    def grid_source(grid: sf.SampledGrid, keep_isolated: bool,
                    streamed: bool = False) -> GridMeshSource:
        on_band = None
        if streamed and not quiet:
            total = band_count(grid.shape[0], faces=not opts.points)
            on_band = Progress("mesh", total, "bands").advance
        return GridMeshSource(grid, image_shape, scale, colors, slope, jump, opts.jump_ratio,
                              keep_isolated=keep_isolated, on_band=on_band)

    if opts.voxel:
        base = MeshData.from_source(grid_source(sf.grid_downsample(height, 1), True))
        pts, cols, nrm = sf.voxel_downsample(base.positions, opts.voxel, base.colors,
                                             base.normals)
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        rows, colsx = _pixel_of(pts, image_shape, scale)
        samples = MeshData(pts.astype(np.float32), nrm.astype(np.float32), cols,
                           sf.texture_uv(rows, colsx, image_shape))
        if opts.points:
            return samples
        if opts.mode == "ball-pivot":
            return _finish(samples, sf.ball_pivot_mesh(samples.positions, samples.normals,
                                                       opts.voxel), SLIVER_DEG, jump, None)
        return _poisson(samples, colors, image_shape, scale, opts)
    grid = sf.grid_downsample(height, step)
    if opts.points or opts.mode == "grid":
        return grid_source(grid, keep_isolated=opts.points, streamed=True)
    spacing = step * scale
    if opts.mode == "delaunay":
        samples = grid_samples(grid, image_shape, scale, colors)
        if samples.n_vertices > DELAUNAY_MAX_POINTS:
            raise InputError("--mode", f"Delaunay of {samples.n_vertices:,} points would need "
                                       "far more memory than a grid mesh; use --mode grid for "
                                       "full resolution, or a --max-triangles limit")
        rise = sf.typical_rise(grid.height)[np.isfinite(grid.height)] if opts.jump_ratio else None
        faces = sf.delaunay_faces(samples.positions[:, :2])
        gap = opts.max_gap * spacing * math.sqrt(2) if opts.max_gap > 0 else None
        return _finish(samples, faces, slope, jump, gap, rise, opts.jump_ratio)
    samples = MeshData.from_source(grid_source(grid, keep_isolated=True))  # with normals
    if opts.mode == "ball-pivot":
        faces = sf.ball_pivot_mesh(samples.positions, samples.normals, spacing)
        return _finish(samples, faces, SLIVER_DEG, jump, None)
    return _poisson(samples, colors, image_shape, scale, opts)


def grid_samples(grid: sf.SampledGrid, image_shape: tuple[int, int], scale: float,
                 colors: NDArray[np.uint8]) -> MeshData:
    """The valid samples of a grid as vertices (raster order), normals left ``+Z``."""
    valid = np.isfinite(grid.height)
    rows, cols = grid.row[valid], grid.col[valid]
    x, y = sf.pixel_xy(rows, cols, image_shape[0], scale)
    pos = np.stack([x, y, grid.height[valid]], axis=1).astype(np.float32)
    normals = np.zeros_like(pos)
    normals[:, 2] = 1
    return MeshData(pos, normals, colors[rows.astype(np.intp), cols.astype(np.intp)],
                    sf.texture_uv(rows, cols, image_shape))


def _pixel_of(points: NDArray, image_shape: tuple[int, int], scale: float
              ) -> tuple[NDArray, NDArray]:
    """Pixel position (row, col) under a point: the inverse of :func:`~kernels.surface.pixel_xy`."""
    cols = np.asarray(points)[:, 0] / scale
    rows = image_shape[0] - 1 - np.asarray(points)[:, 1] / scale
    return rows, cols


def _finish(samples: MeshData, faces: NDArray, slope: float | None, jump: float | None,
            gap: float | None, rise: NDArray | None = None, jump_ratio: float = 0.0
            ) -> MeshData:
    """Discontinuity removal, unused vertices dropped, normals from the kept faces."""
    faces = faces[sf.surface_face_mask(samples.positions, faces, slope, jump, gap, rise,
                                       jump_ratio)]
    kept, faces = sf.compact(samples.n_vertices, faces)
    pos = samples.positions[kept]
    return MeshData(pos, sf.vertex_normals(pos, faces), samples.colors[kept],
                    samples.uv[kept], faces)


def _poisson(samples: MeshData, colors: NDArray[np.uint8], image_shape: tuple[int, int],
             scale: float, opts: MeshOptions) -> MeshData:
    v, faces, _ = sf.poisson_mesh(samples.positions, samples.normals, samples.colors,
                                  depth=opts.poisson_depth,
                                  density_quantile=opts.density_quantile)
    if opts.max_triangles and len(faces) > opts.max_triangles:
        v, faces = _decimate(v, faces, opts.max_triangles)
    rows, cols = _pixel_of(v, image_shape, scale)
    ri = np.clip(np.rint(rows), 0, image_shape[0] - 1).astype(np.intp)
    ci = np.clip(np.rint(cols), 0, image_shape[1] - 1).astype(np.intp)
    pos = v.astype(np.float32)
    return MeshData(pos, sf.vertex_normals(pos, faces), colors[ri, ci],
                    sf.texture_uv(rows, cols, image_shape), faces)


def _decimate(v: NDArray, faces: NDArray, target: int) -> tuple[NDArray, NDArray]:
    """Open3D quadric decimation to at most ``target`` triangles."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(v, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
    mesh = mesh.simplify_quadric_decimation(int(target))
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles).astype(np.int64)


def preview_mesh(source: MeshSource, height: NDArray, colors: NDArray[np.uint8], scale: float,
                 opts: MeshOptions) -> tuple[MeshData, bool]:
    """The mesh to render: the output itself, or a coarser grid mesh when it is too big (or
    when the output is a point cloud). Returns ``(mesh, is_the_output)``."""
    if not opts.points and source.n_faces <= PREVIEW_MAX_TRIANGLES:
        return (source if isinstance(source, MeshData) else MeshData.from_source(source)), True
    n_valid = int(np.isfinite(height).sum())
    step = sf.step_for_triangles(n_valid, PREVIEW_MAX_TRIANGLES // 2)
    grid = sf.grid_downsample(height, step)
    coarse = GridMeshSource(grid, height.shape, scale, colors, opts.max_slope_deg or None,
                            opts.max_jump or None, opts.jump_ratio)
    return MeshData.from_source(coarse), False


def run_mesh(store: str | Path, out: str | Path, opts: MeshOptions,
             preview: str | Path | None = None, quiet: bool = False) -> dict[str, Any]:
    """Build the surface of ``store`` and write it to ``out`` (and a preview PNG)."""
    from pipeline.surface.preview import write_preview

    out = Path(out)
    if out.suffix.lower() == ".pcd":
        opts = replace(opts, points=True)
    check_suffix(out, opts.points)
    check_output_file(out, outside=Path(store))
    if preview is not None:
        if Path(preview).suffix.lower() != ".png":
            raise InputError(str(preview), "a preview is written as .png")
        check_output_file(Path(preview), outside=Path(store))
    progress = Progress("mesh", 1, quiet=quiet)
    start = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        now = time.perf_counter()
        timings[name] = round(now - since, 3)
        return now

    group = open_store(store)
    manifest = stack_manifest(group)
    depth = np.asarray(read_array(group, "depth"), np.float32)
    if depth.ndim != 2:
        raise InputError("depth", f"expected a 2-D array, got shape {depth.shape}")
    confidence = None
    if store_array(group, "confidence") is not None:
        confidence = np.asarray(read_array(group, "confidence"), np.float32)
        if confidence.shape != depth.shape:
            raise InputError("confidence", f"shape {confidence.shape} differs from depth "
                                           f"{depth.shape}")
    cal = calibration(manifest, opts)
    if not cal.metric:
        progress.note(f"uncalibrated stack: {cal.units} (give --lateral-scale MM_PER_PX"
                      + (" and --z-scale MM_PER_UNIT" if cal.z_unit != "mm" else "") + ")")
    height, reference = sf.height_from_depth(depth, surface_kind(manifest), cal.reference,
                                             cal.z_scale, opts.z_sign)
    t = lap("read", start)
    filt = filter_height(height, confidence, opts, cal.scale)
    if filt.n_kept < 3:
        raise InputError("depth", f"{filt.n_kept} usable depth estimates left of "
                                  f"{filt.n_estimates} (confidence ≥ {opts.min_confidence}, "
                                  "outlier filter); lower --min-confidence or run "
                                  "`dfd depth` again")
    t = lap("filter", t)
    texture, texture_source = surface_texture(group, depth, manifest)
    t = lap("texture", t)
    step = choose_step(filt.n_kept, opts)
    source = build_surface(filt.height, texture, cal.scale, opts, step, quiet)
    t = lap("mesh", t)
    if source.n_vertices == 0 or (not opts.points and source.n_faces == 0):
        raise InputError("depth", "no surface left after filtering and discontinuity "
                                  "removal; lower --min-confidence or raise --max-slope")
    relation = ("height = (%.6g - D) mm" if manifest.depth_is_distance
                else f"height = {opts.z_sign:+d}*z* - (%.6g), scaled to {cal.z_unit}")
    comments = [f"dfd {'point cloud' if opts.points else 'mesh'} of {Path(store).name}",
                f"units {cal.units}; {relation % reference}",
                f"mode {'points' if opts.points else opts.mode}; grid step {step}; "
                f"texture {texture_source}"]
    files = write_surface(out, source, opts.points, comments, texture)
    t = lap("write", t)
    summary: dict[str, Any] = {
        "out": str(out), "files": [str(p) for p in files],
        "kind": "points" if opts.points else "mesh", "mode": opts.mode, "step": step,
        "vertices": source.n_vertices, "faces": 0 if opts.points else source.n_faces,
        "units": cal.units, "reference": reference, "texture": texture_source,
        "estimates": filt.n_estimates, "confident": filt.n_confident, "kept": filt.n_kept,
    }
    if preview is not None:
        mesh, exact = preview_mesh(source, filt.height, texture, cal.scale, opts)
        factor = write_preview(Path(preview), mesh, texture, opts, cal.units,
                               f"{out.name}: {summary['vertices']:,} vertices"
                               + ("" if opts.points else f", {summary['faces']:,} triangles"))
        summary.update(preview=str(preview), preview_of_output=exact, z_exaggeration=factor)
        lap("preview", t)
    summary["seconds"] = round(time.perf_counter() - start, 3)
    summary["timings"] = timings
    summary["options"] = asdict(opts)
    return summary
