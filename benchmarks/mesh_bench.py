"""Benchmarks of ``dfd mesh`` (issue 7 targets); writes benchmarks/MESH.md.

1. **640 × 480 → decimated mesh (≤ 200 k triangles)**, target < 2 s, end to end in
   :func:`pipeline.surface.mesh.run_mesh` (read, filter, texture, mesh, write PLY), against a plain
   baseline in the same run: every valid point through Open3D's statistical and radius outlier
   removal, ``scipy.spatial.Delaunay`` on all of them, quadric decimation to the same triangle
   budget, ``open3d.io.write_triangle_mesh``.
2. **4096 × 4096 at full resolution** (``--mode grid --max-triangles 0``), peak RSS and time
   in a child process, against the in-memory baseline at 2048 × 2048 (the whole grid mesh
   built at once and written with Open3D); 4096² in memory would need several GB.

Depth maps are the simulator's height maps with 0.5 % noise and 0.1 % spikes, put straight into
an ingested store (no depth run), so the numbers are about meshing only.

Run: ``.venv/bin/python -m benchmarks.mesh_bench [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zarr

from pipeline.simulate.scenes import height_map

ROOT = Path(__file__).resolve().parents[1]

SCALE_MM = 0.0048 / 1.667


def synthetic_store(path: Path, width: int, height: int, scene: str = "waves",
                    seed: int = 0) -> Path:
    """A complete store with 2 small uint8 frames, an ``aif`` and a noisy known ``depth``."""
    import shutil

    if path.exists():
        shutil.rmtree(path)
    rng = np.random.default_rng(seed)
    g = zarr.open_group(path, mode="w", zarr_format=3)
    tile = (min(512, height), min(512, width))
    frames = g.create_array("frames", shape=(2, height, width), chunks=(2,) + tile,
                            dtype="uint8")
    aif = g.create_array("aif", shape=(height, width), chunks=tile, dtype="uint8")
    depth = g.create_array("depth", shape=(height, width), chunks=tile, dtype="float32")
    conf = g.create_array("confidence", shape=(height, width), chunks=tile, dtype="float32")
    heights = height_map(scene, (height, width)).astype(np.float32)
    for y0 in range(0, height, 512):
        rows = slice(y0, min(y0 + 512, height))
        n = rows.stop - rows.start
        h = heights[rows]
        d = 40.19 - 0.019 - h * 0.342 + rng.normal(0, 0.0017, (n, width))
        spikes = rng.random((n, width)) < 0.001
        d[spikes] += rng.normal(0, 0.05, spikes.sum())
        depth[rows] = d.astype(np.float32)
        conf[rows] = np.float32(0.9)
        tex = (rng.random((n, width)) * 200 + 30).astype(np.uint8)
        aif[rows] = tex
        frames[:, rows] = np.stack([tex, tex])
    manifest = {"format": "dfd-acquisition/1", "sweep": "image_distance",
                "optics": {"focal_length_mm": 25.0, "lens_radius_mm": 3.5,
                           "rho_px_per_mm": 147.3, "pixel_size_mm": 0.0048,
                           "magnification": 1.667},
                "depth_range_mm": [39.81, 40.19],
                "frames": [{"file": "a", "image_distance_mm": 60.0},
                           {"file": "b", "image_distance_mm": 60.5}]}
    g.attrs["dfd"] = {"format": "dfd-store/1", "manifest": manifest, "depth_unit": "mm",
                      "arrays": {}, "complete": True,
                      "source": "synthetic depth, benchmarks/mesh_bench.py"}
    return path


def child(args: list[str]) -> dict:
    """Run this script's worker in a fresh process; returns its JSON plus peak RSS."""
    out = subprocess.run([sys.executable, __file__, "--worker", *args], capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def worker(kind: str, store: str, out: str) -> None:
    start = time.perf_counter()
    if kind == "ours-grid-full":
        from pipeline.surface.mesh import MeshOptions, run_mesh

        summary = run_mesh(store, out, MeshOptions(mode="grid", max_triangles=0), quiet=True)
        info = {"vertices": summary["vertices"], "faces": summary["faces"],
                "timings": summary["timings"]}
    elif kind == "baseline-grid-full":
        import open3d as o3d

        from kernels import surface as sf

        g = zarr.open_group(store, mode="r")
        h, _ = sf.height_from_depth(g["depth"][...], "image_distance", 40.19)
        pts, _ = sf.grid_points(h, SCALE_MM)
        faces = sf.grid_faces(np.isfinite(h), h)
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(pts),
                                         o3d.utility.Vector3iVector(faces.astype(np.int32)))
        mesh.compute_vertex_normals()
        o3d.io.write_triangle_mesh(out, mesh, write_ascii=False)
        info = {"vertices": len(pts), "faces": len(faces)}
    else:
        raise SystemExit(f"unknown worker {kind}")
    info["seconds"] = time.perf_counter() - start
    info["peak_rss_mb"] = peak_rss_mb()
    print(json.dumps(info))


def peak_rss_mb() -> float:
    """This process's own peak resident set (``VmHWM``). ``ru_maxrss`` is not used: Linux
    carries the parent's high-water mark over fork and exec."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def bench_640(tmp: Path, repeats: int) -> dict:
    import open3d as o3d
    from scipy.spatial import Delaunay

    from kernels import surface as sf
    from pipeline.surface.mesh import MeshOptions, run_mesh

    store = synthetic_store(tmp / "s640.zarr", 640, 480)
    ours = []
    for _ in range(repeats):
        t = time.perf_counter()
        summary = run_mesh(store, tmp / "m640.ply", MeshOptions(), quiet=True)
        ours.append(time.perf_counter() - t)
    t = time.perf_counter()
    g = zarr.open_group(store, mode="r")
    h, _ = sf.height_from_depth(g["depth"][...], "image_distance", 40.19)
    pts, _ = sf.grid_points(h, SCALE_MM)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    _, ind = pcd.remove_statistical_outlier(20, 2.0)
    pcd = pcd.select_by_index(ind)
    _, ind = pcd.remove_radius_outlier(3, 2.12 * SCALE_MM)
    pcd = pcd.select_by_index(ind)
    p = np.asarray(pcd.points)
    tri = Delaunay(p[:, :2]).simplices
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(p),
                                     o3d.utility.Vector3iVector(tri.astype(np.int32)))
    mesh = mesh.simplify_quadric_decimation(200_000)
    mesh.compute_vertex_normals()
    o3d.io.write_triangle_mesh(str(tmp / "b640.ply"), mesh)
    baseline = time.perf_counter() - t
    return {"ours_s": min(ours), "ours_all_s": ours, "baseline_s": baseline,
            "faces": summary["faces"], "vertices": summary["vertices"],
            "step": summary["step"], "timings": summary["timings"],
            "baseline_faces": len(mesh.triangles)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--worker", nargs=3)
    ap.add_argument("--quick", action="store_true", help="640×480 only")
    ap.add_argument("--tmp", default=str(ROOT / "out" / "bench-mesh"))
    ap.add_argument("--size", type=int, default=4096)
    args = ap.parse_args()
    if args.worker:
        worker(*args.worker)
        return
    tmp = Path(args.tmp)
    tmp.mkdir(parents=True, exist_ok=True)
    results = {"machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores, "
                          f"{platform.python_version()}",
               "640x480": bench_640(tmp, 3)}
    print(json.dumps(results["640x480"]), flush=True)
    if not args.quick:
        n = args.size
        big = synthetic_store(tmp / f"s{n}.zarr", n, n)
        results[f"{n}x{n}"] = child(["ours-grid-full", str(big), str(tmp / f"m{n}.ply")])
        print(json.dumps(results[f"{n}x{n}"]), flush=True)
        (tmp / f"m{n}.ply").unlink(missing_ok=True)
        half = n // 2
        mid = synthetic_store(tmp / f"s{half}.zarr", half, half)
        results[f"{half}x{half}"] = child(["ours-grid-full", str(mid), str(tmp / "mh.ply")])
        results[f"{half}x{half} baseline"] = child(["baseline-grid-full", str(mid),
                                                    str(tmp / "bh.ply")])
        print(json.dumps({k: results[k] for k in results if k.startswith(str(half))}),
              flush=True)
    (tmp / "results.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
