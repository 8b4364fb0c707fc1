"""How far a surface is from the truth: distances from mesh vertices to the true surface.

The true surface is the regular-grid mesh of the ground-truth depth at full resolution, in the
same coordinates :func:`pipeline.surface.mesh.run_mesh` writes (same lateral scale, height
reference and z scale), with every quad triangulated: at a step it has the vertical wall a real
staircase has, so a vertex halfway up a smeared step is judged by its distance to that wall, not
to a terrace. Distances are exact point-to-triangle distances (Open3D's ``RaycastingScene``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kernels import surface as sf
from pipeline.store.layout import open_store, stack_manifest
from pipeline.surface.mesh import MeshOptions, calibration, surface_kind


def true_surface(truth_depth: NDArray, store: str | Path, opts: MeshOptions,
                 reference: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Vertices and faces of the ground-truth surface in the mesh's coordinates."""
    manifest = stack_manifest(open_store(store))
    cal = calibration(manifest, opts)
    height, _ = sf.height_from_depth(truth_depth, surface_kind(manifest), reference,
                                     cal.z_scale, opts.z_sign)
    points, _ = sf.grid_points(height, cal.scale)
    faces = sf.grid_faces(np.isfinite(height))
    # grid_faces indexes the raster; grid_points keeps finite pixels in raster order.
    remap = np.cumsum(np.isfinite(height).ravel()) - 1
    return points, remap[faces]


def distances_to_surface(points: NDArray, vertices: NDArray, faces: NDArray
                         ) -> NDArray[np.float64]:
    """Unsigned distance from each point to the triangle mesh ``(vertices, faces)``."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    query = o3d.core.Tensor(np.asarray(points, np.float32))
    return scene.compute_distance(query).numpy().astype(np.float64)


def surface_errors(points: NDArray, truth_vertices: NDArray, truth_faces: NDArray
                   ) -> dict[str, Any]:
    """RMS, mean, 95th percentile and max of the vertex-to-true-surface distance, and the RMS
    as a fraction of the true height range."""
    d = distances_to_surface(points, truth_vertices, truth_faces)
    span = float(np.ptp(np.asarray(truth_vertices)[:, 2]))
    rms = float(np.sqrt(np.mean(d**2))) if d.size else float("nan")
    return {"rms": rms, "mean": float(d.mean()) if d.size else float("nan"),
            "p95": float(np.percentile(d, 95)) if d.size else float("nan"),
            "max": float(d.max()) if d.size else float("nan"),
            "height_range": span, "rms_of_range": rms / span if span > 0 else float("nan"),
            "n": int(d.size)}
