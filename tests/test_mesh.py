"""``dfd mesh`` end to end: rendered stacks → depth → mesh against the true surface, every
format read back (Open3D and the plain readers in tests/plain_mesh_readers.py), streaming,
textures, previews, bad input and atomic writes."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import zarr
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from kernels import surface as sf
from pipeline.config import load_pipeline_config
from pipeline.simulate.focus_stack import SimulationSpec, simulate
from pipeline.stages.depth import run_depth
from pipeline.store.ingest import ingest
from pipeline.store.layout import stack_manifest
from pipeline.surface.evaluate import surface_errors, true_surface
from pipeline.surface.grid import GridMeshSource
from pipeline.surface.mesh import MeshOptions, run_mesh, surface_texture
from pipeline.surface.mesh_io import MeshData
from tests import plain_mesh_readers as plain
from tests.conftest import refuse, run_cli

o3d = pytest.importorskip("open3d", reason="open3d reads the meshes back")

W, H = 128, 96
SCALE = 0.0048 / 1.667  # demo optics: pixel_size_mm / magnification


def _dump(tmp, scene, **kw):
    spec = SimulationSpec(scene=scene, texture="gravel", width=kw.pop("width", W),
                          height=kw.pop("height", H), frames=kw.pop("frames", 9), **kw)
    return simulate(spec, tmp / scene, quiet=True)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Staircase and dome stacks with depth estimated by the default method."""
    tmp = tmp_path_factory.mktemp("rendered")
    out = {}
    for scene in ("staircase", "dome"):
        dump = _dump(tmp, scene)
        store = ingest(dump, tmp / f"{scene}.zarr", quiet=True)
        run_depth(store, load_pipeline_config(), quiet=True)
        out[scene] = (dump, store)
    return out


def synthetic_store(tmp, scene="dome", noise=0.0015, spikes=0.0, aif=True, seed=0, **kw):
    """An ingested stack whose depth is the truth plus noise (no depth run)."""
    dump = _dump(tmp, scene, **kw)
    store = ingest(dump, tmp / f"{scene}-{seed}.zarr", quiet=True)
    rng = np.random.default_rng(seed)
    truth = np.load(dump / "ground_truth_depth.npy")
    depth = truth + rng.normal(0, noise, truth.shape)
    hit = rng.random(truth.shape) < spikes
    depth[hit] += rng.choice([-1, 1], hit.sum()) * 0.1 * np.ptp(truth)
    g = zarr.open_group(store, mode="r+")
    g.create_array("depth", data=depth.astype(np.float32), overwrite=True)
    g.create_array("confidence", data=np.full(truth.shape, 0.9, np.float32), overwrite=True)
    if aif:
        sharp = np.load(dump / "ground_truth_aif.npy")
        g.create_array("aif", data=(sharp * 65535).astype(np.uint16), overwrite=True)
    return dump, store


def read_mesh(path):
    m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices), np.asarray(m.triangles), m


def accuracy(dump, store, vertices, summary, opts=None):
    truth = np.load(dump / "ground_truth_depth.npy")
    tv, tf = true_surface(truth, store, opts or MeshOptions(), summary["reference"])
    return surface_errors(vertices, tv, tf)


def terraces_connected(vertices, faces, width, scale, margin=4):
    """How many connected pieces of the mesh hold the interiors of more than one step."""
    col = vertices[:, 0] / scale
    level = np.floor(4 * col / width).astype(int)
    interior = np.abs(col - np.round(4 * col / width) * width / 4) > margin
    n = len(vertices)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, label = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])),
                                               shape=(n, n)), directed=False)
    return sum(len(np.unique(level[interior & (label == c)])) > 1
               for c in np.unique(label[interior]))


# --- accuracy -------------------------------------------------------------------------------

@pytest.mark.parametrize("scene", ["staircase", "dome"])
def test_rendered_stack_to_mesh_within_two_percent(rendered, scene, tmp_path, capsys):
    dump, store = rendered[scene]
    out = tmp_path / f"{scene}.ply"
    assert run_cli("mesh", store, "--out", out, "--json", "-q") == 0
    summary = json.loads(capsys.readouterr().out)
    v, f, _ = read_mesh(out)
    assert len(v) == summary["vertices"] and len(f) == summary["faces"] > 10000
    err = accuracy(dump, store, v, summary)
    print(scene, {k: round(x, 6) for k, x in err.items()})
    assert err["rms_of_range"] <= 0.02
    if scene == "staircase":
        assert terraces_connected(v, f, W, SCALE) == 0, "faces cross the steps"


@pytest.mark.parametrize("mode", ["delaunay", "grid", "ball-pivot", "poisson"])
def test_meshing_truth_plus_noise(mode, tmp_path):
    """Meshing error alone: the truth plus 0.4 % noise and 1 % spikes goes through every mode."""
    dump, store = synthetic_store(tmp_path, "dome", noise=0.0015, spikes=0.01)
    opts = MeshOptions(mode=mode)
    summary = run_mesh(store, tmp_path / "m.ply", opts, quiet=True)
    v, f, _ = read_mesh(tmp_path / "m.ply")
    err = accuracy(dump, store, v, summary, opts)
    assert err["rms_of_range"] <= (0.01 if mode in ("delaunay", "grid") else 0.02), err
    assert err["max"] < 0.05 * err["height_range"], "a spike survived"
    assert len(f) > (15000 if mode in ("delaunay", "grid") else 3000)
    assert np.mean(sf.face_normals(v, f)[:, 2] > 0) > 0.995  # facing the viewer


@pytest.mark.parametrize("mode", ["delaunay", "grid"])
def test_no_face_crosses_a_step(mode, tmp_path):
    dump, store = synthetic_store(tmp_path, "staircase", noise=0.0015)
    summary = run_mesh(store, tmp_path / "s.ply", MeshOptions(mode=mode), quiet=True)
    v, f, _ = read_mesh(tmp_path / "s.ply")
    assert terraces_connected(v, f, W, SCALE) == 0
    assert np.ptp(v[f][:, :, 2], axis=1).max() < 0.5 * 0.342 / 3  # no face spans half a step
    assert accuracy(dump, store, v, summary)["rms_of_range"] < 0.01
    # without the discontinuity test the terraces are one piece: the test can fail
    run_mesh(store, tmp_path / "t.ply", MeshOptions(mode=mode, max_slope_deg=0), quiet=True)
    v, f, _ = read_mesh(tmp_path / "t.ply")
    assert terraces_connected(v, f, W, SCALE) > 0


# --- formats --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def textured(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("textured")
    dump, store = synthetic_store(tmp, "waves", noise=0.001, color=True)
    g = zarr.open_group(store, mode="r")
    aif = np.asarray(g["aif"][...])
    return store, aif


def _aif_rgb(aif):
    from pipeline.surface.mesh import display_uint8

    return display_uint8(aif)


def test_ply_reads_back(textured, tmp_path):
    store, aif = textured
    out = tmp_path / "m.ply"
    summary = run_mesh(store, out, MeshOptions(), quiet=True)
    p = plain.read_ply(out)
    vert, faces = p["vertex"], p["face"]
    assert len(vert) == summary["vertices"] and len(faces) == summary["faces"]
    assert p["face_property"] == "vertex_indices"
    assert any("units mm" in c for c in p["comments"])
    normals = np.stack([vert["nx"], vert["ny"], vert["nz"]], 1)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
    assert np.mean(normals[:, 2] > 0) > 0.99  # facing the viewer
    rows = np.rint(H - 1 - vert["y"] / SCALE).astype(int)
    cols = np.rint(vert["x"] / SCALE).astype(int)
    rgb = np.stack([vert["red"], vert["green"], vert["blue"]], 1)
    np.testing.assert_array_equal(rgb, _aif_rgb(aif)[rows, cols])
    v, f, m = read_mesh(out)
    np.testing.assert_allclose(v, np.stack([vert["x"], vert["y"], vert["z"]], 1), rtol=1e-6)
    np.testing.assert_array_equal(f, faces)
    assert m.has_vertex_normals() and m.has_vertex_colors()
    np.testing.assert_allclose(np.asarray(m.vertex_colors) * 255, rgb, atol=0.6)


def test_obj_with_texture_reads_back(textured, tmp_path):
    store, aif = textured
    out = tmp_path / "m.obj"
    summary = run_mesh(store, out, MeshOptions(), quiet=True)
    o = plain.read_obj(out)
    n = summary["vertices"]
    assert len(o["v"]) == len(o["vt"]) == len(o["vn"]) == n
    assert len(o["f"]) == summary["faces"]
    assert np.array_equal(o["f"][:, :, 0], o["f"][:, :, 1])  # one index per vertex
    assert np.array_equal(o["f"][:, :, 0], o["f"][:, :, 2])
    mtl = plain.read_mtl(tmp_path / o["mtllib"])
    texture_file = tmp_path / mtl["map_Kd"]
    assert mtl.get("newmtl") == o["usemtl"]
    assert re.fullmatch(r"m_texture-[0-9a-f]{8}\.png", texture_file.name), texture_file.name
    from PIL import Image

    tex = np.asarray(Image.open(texture_file))
    np.testing.assert_array_equal(tex, _aif_rgb(aif))
    # the UV of a vertex lands on the pixel it came from
    cols = np.rint(o["v"][:, 0] / SCALE).astype(int)
    rows = np.rint(H - 1 - o["v"][:, 1] / SCALE).astype(int)
    u_px = np.floor(o["vt"][:, 0] * W).astype(int)
    v_px = np.floor((1 - o["vt"][:, 1]) * H).astype(int)
    np.testing.assert_array_equal(u_px, cols)
    np.testing.assert_array_equal(v_px, rows)
    m = o3d.io.read_triangle_mesh(str(out), True)
    assert len(m.triangles) == summary["faces"]
    assert m.has_triangle_uvs() and m.has_textures()
    assert np.asarray(m.textures[0]).shape == tex.shape


def test_stl_reads_back(textured, tmp_path):
    store, _ = textured
    run_mesh(store, tmp_path / "m.ply", MeshOptions(), quiet=True)
    summary = run_mesh(store, tmp_path / "m.stl", MeshOptions(), quiet=True)
    s = plain.read_stl(tmp_path / "m.stl")
    p = plain.read_ply(tmp_path / "m.ply")
    pos = np.stack([p["vertex"][k] for k in "xyz"], 1)
    assert len(s["triangles"]) == summary["faces"]
    np.testing.assert_array_equal(s["triangles"], pos[p["face"]])
    tri = s["triangles"].astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    np.testing.assert_allclose(s["normals"], n / np.linalg.norm(n, axis=1, keepdims=True),
                               atol=1e-5)
    m = o3d.io.read_triangle_mesh(str(tmp_path / "m.stl"))
    assert len(m.triangles) == summary["faces"]


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
def test_point_clouds_read_back(textured, tmp_path, suffix):
    store, aif = textured
    out = tmp_path / f"p{suffix}"
    args = ["mesh", store, "--out", out, "-q"] + (["--points"] if suffix == ".ply" else [])
    assert run_cli(*args) == 0
    pcd = o3d.io.read_point_cloud(str(out))
    pts = np.asarray(pcd.points)
    assert len(pts) > 0.98 * W * H  # every kept pixel, no down-sampling
    assert pcd.has_colors() and pcd.has_normals()
    rows = np.rint(H - 1 - pts[:, 1] / SCALE).astype(int)
    cols = np.rint(pts[:, 0] / SCALE).astype(int)
    np.testing.assert_allclose(np.asarray(pcd.colors) * 255, _aif_rgb(aif)[rows, cols],
                               atol=0.6)
    if suffix == ".pcd":
        raw = plain.read_pcd(out)
        assert raw["fields"][:4] == ["x", "y", "z", "rgb"] and len(raw["data"]) == len(pts)
        packed = raw["data"]["rgb"].view(np.uint32)
        assert np.array_equal((packed >> 16) & 255, _aif_rgb(aif)[rows, cols][:, 0])
    else:
        assert "face" not in plain.read_ply(out)


def test_grid_stream_equals_whole(textured):
    """Band by band (7 rows, not a divisor of 96) gives exactly the one-band mesh."""
    store, aif = textured
    g = zarr.open_group(store, mode="r")
    h, _ = sf.height_from_depth(g["depth"][...], "image_distance", 40.19)
    h[20:24, 30:60] = np.nan  # a hole
    grid = sf.grid_downsample(h, 1)
    rgb = _aif_rgb(aif)
    whole = MeshData.from_source(GridMeshSource(grid, h.shape, SCALE, rgb, 80.0, None, 5.0,
                                                band_rows=10_000))
    banded = GridMeshSource(grid, h.shape, SCALE, rgb, 80.0, None, 5.0, band_rows=7)
    parts = MeshData.from_source(banded)
    assert banded.n_faces == whole.n_faces and banded.n_vertices == whole.n_vertices
    for name in ("positions", "normals", "colors", "uv"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name), err_msg=name)

    def rows(f):  # the same triangles, in band order rather than one order
        return f[np.lexsort(f.T[::-1])]

    np.testing.assert_array_equal(rows(parts.faces), rows(whole.faces))
    assert whole.n_faces > 1.9 * whole.n_vertices  # full resolution: ~2 triangles per vertex


def test_full_resolution_grid_and_decimation(textured, tmp_path):
    store, _ = textured
    full = run_mesh(store, tmp_path / "f.ply", MeshOptions(mode="grid", max_triangles=0),
                    quiet=True)
    assert full["step"] == 1 and full["faces"] > 1.9 * full["vertices"]
    small = run_mesh(store, tmp_path / "d.ply", MeshOptions(max_triangles=4000), quiet=True)
    assert small["step"] > 1 and small["faces"] <= 4000


# --- textures and units ---------------------------------------------------------------------

def test_texture_falls_back_to_the_nearest_focused_frame(rendered):
    """Without an ``aif``, each pixel takes the frame focused nearest its estimated depth."""
    from pipeline.surface.mesh import display_uint8, focus_positions

    dump, store = rendered["dome"]
    g = zarr.open_group(store, mode="r")
    depth = np.asarray(g["depth"][...])
    manifest = stack_manifest(g)
    tex, what = surface_texture(g, depth, manifest)
    assert what == "nearest-focus frame"
    focus = focus_positions(manifest)
    frames = np.asarray(g["frames"][...]).astype(np.float32)
    k = np.argmin(np.abs(depth[None] - focus[:, None, None]), axis=0)
    expect = np.take_along_axis(frames, k[None], axis=0)[0]
    expect[~np.isfinite(depth)] = frames.mean(axis=0)[~np.isfinite(depth)]
    np.testing.assert_array_equal(tex, display_uint8(expect))
    sharp = np.load(dump / "ground_truth_aif.npy")
    corr = [np.corrcoef(img.ravel(), sharp.ravel())[0, 1] for img in (tex[..., 0],
                                                                      frames.mean(axis=0))]
    assert corr[0] > corr[1] + 0.1  # much closer to the true sharp texture than the mean


def test_uncalibrated_stage_stack(tmp_path, capsys):
    dump, store = synthetic_store(tmp_path, "dome", noise=0.01, aif=False, sweep="stage",
                                  frames=6, z_step=1.0)
    g = zarr.open_group(store, mode="r")
    assert g.attrs["dfd"]["depth_unit"] == "frame"
    out = tmp_path / "u.ply"
    assert run_cli("mesh", store, "--out", out, "--json") == 0
    captured = capsys.readouterr()
    assert "uncalibrated" in captured.err
    summary = json.loads(captured.out)
    assert summary["units"] == "x, y in px; z in frame"
    v, _, _ = read_mesh(out)
    assert np.ptp(v[:, 0]) == pytest.approx(W - 1, abs=1)
    truth = np.load(dump / "ground_truth_depth.npy")
    assert v[:, 2].min() >= -0.1 and np.ptp(v[:, 2]) == pytest.approx(np.ptp(truth), rel=0.05)
    # calibrated by hand; a stage moving the other way flips the surface
    assert run_cli("mesh", store, "--out", out, "--json", "-q", "--lateral-scale", "0.01",
                   "--z-scale", "0.02", "--z-sign", "-1") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["units"] == "mm"
    v2, _, _ = read_mesh(out)
    assert np.ptp(v2[:, 0]) == pytest.approx(0.01 * (W - 1), rel=0.02)
    centre = np.argmin((v2[:, 0] - 0.01 * W / 2) ** 2 + (v2[:, 1] - 0.01 * H / 2) ** 2)
    assert v2[centre, 2] < 0.2 * np.ptp(v2[:, 2])  # the dome's top is now the lowest point


# --- preview --------------------------------------------------------------------------------

def test_preview_is_a_picture(textured, tmp_path, capsys):
    store, _ = textured
    out, png = tmp_path / "m.ply", tmp_path / "view.png"
    assert run_cli("mesh", store, "--out", out, "--preview", png, "--json", "-q",
                   "--set", "mesh.preview_width=320", "--set", "mesh.preview_height=240") == 0
    summary = json.loads(capsys.readouterr().out)
    from PIL import Image

    img = np.asarray(Image.open(png)).astype(int)
    assert img.shape == (240, 320, 3)
    background = np.abs(img - img[:, :1]).sum(axis=2) < 6  # the gradient is constant per row
    assert 0.2 < 1 - background.mean() < 0.95  # the surface fills a good part of the frame
    assert img[~background].std() > 10  # shaded and textured, not a flat blob
    assert summary["z_exaggeration"] == 1.0 and summary["preview_of_output"]


def test_auto_exaggeration():
    from pipeline.surface.preview import auto_exaggeration, nice_number

    rng = np.random.default_rng(0)
    xy = rng.random((1000, 2)) * 5.0
    flat = np.column_stack([xy, 0.01 * rng.random(1000)])  # 10 µm over 5 mm
    assert auto_exaggeration(flat) == 100
    normal = np.column_stack([xy, 1.0 * rng.random(1000)])
    assert auto_exaggeration(normal) == 1
    assert [nice_number(x) for x in (1.3, 3.9, 6.0, 7.5, 0.04)] == [1, 5, 5, 10, 0.05]


def test_rasterizer_coverage_depth_and_interpolation():
    from kernels.rasterize import rasterize

    screen = np.array([[1.2, 1.1, 5.0], [9.7, 2.3, 5.0], [3.1, 8.8, 5.0],
                       [0.0, 0.0, 2.0], [10.0, 0.0, 2.0], [0.0, 10.0, 2.0]])
    far = np.array([[0, 1, 2]])
    face_id, bary = rasterize(screen, far, 12, 10)
    ys, xs = np.mgrid[0:10, 0:12] + 0.5
    a, b, c = screen[0, :2], screen[1, :2], screen[2, :2]

    def side(p, q):
        return (q[0] - p[0]) * (ys - p[1]) - (q[1] - p[1]) * (xs - p[0])

    s1, s2, s3 = side(a, b), side(b, c), side(c, a)
    inside = ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
    np.testing.assert_array_equal(face_id >= 0, inside)
    # barycentrics reproduce the pixel position
    hit = face_id >= 0
    pos = bary[hit] @ screen[:3, :2]
    np.testing.assert_allclose(pos, np.column_stack([xs[hit], ys[hit]]), atol=1e-4)
    both = np.array([[0, 1, 2], [3, 4, 5]])
    face_id, _ = rasterize(screen, both, 12, 10)
    assert np.all(face_id[xs + ys < 9.9] == 1)  # the nearer triangle wins wherever it is


def test_rasterizer_matches_a_per_pixel_search_for_thin_and_huge_triangles():
    """Boxes of every shape (tall slivers, wide slivers, triangles larger than the largest
    size class) against the obvious loop: every pixel centre, every triangle, the nearest
    one covering it. Compared where the loop's decision has a margin of 1e-3 (screen edge
    functions and depths are float32 in the rasterizer)."""
    from kernels.rasterize import SIZE_CLASSES, rasterize

    rng = np.random.default_rng(5)
    w, h = 331, 297  # larger than the largest class, 256
    corners = []
    for _ in range(60):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        dx, dy = rng.choice([0.7, 3.0, 40.0, 300.0], 2)
        corners.append([[x, y], [x + dx * rng.uniform(-1, 1), y + dy * rng.uniform(0.2, 1)],
                        [x + dx * rng.uniform(-1, 1), y - dy * rng.uniform(0.2, 1)]])
    xy = np.asarray(corners).reshape(-1, 2)
    screen = np.column_stack([xy, rng.uniform(1.0, 3.0, len(xy))])
    faces = np.arange(len(xy)).reshape(-1, 3)
    sides = np.ptp(xy.reshape(-1, 3, 2), axis=1)
    assert (sides.max(axis=1) > SIZE_CLASSES[-1]).any() and (sides[:, 0] < 2).any()
    face_id, _ = rasterize(screen, faces, w, h)

    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    best = np.full((h, w), np.inf)
    second = np.full((h, w), np.inf)
    want = np.full((h, w), -1)
    margin = np.full((h, w), np.inf)
    for i, (a, b, c) in enumerate(screen[faces]):
        area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        lam = [((q[0] - p[0]) * (ys - p[1]) - (q[1] - p[1]) * (xs - p[0])) / area
               for p, q in ((b, c), (c, a), (a, b))]
        edge = np.minimum.reduce(lam)
        inside = edge >= 0
        depth = 1.0 / (lam[0] / a[2] + lam[1] / b[2] + lam[2] / c[2])
        nearer = inside & (depth < best)
        second = np.where(nearer, best, np.where(inside, np.minimum(second, depth), second))
        want = np.where(nearer, i, want)
        best = np.where(nearer, depth, best)
        margin = np.minimum(margin, np.abs(edge) * np.abs(area) / np.hypot(*sides[i]))
    gap = np.where(np.isinf(second), np.inf, second - np.where(np.isinf(best), 0, best))
    clear = (margin > 1e-3) & (gap > 1e-3)
    assert clear.mean() > 0.9 and (want[clear] >= 0).mean() > 0.3
    np.testing.assert_array_equal(face_id[clear], want[clear])


# --- bad input and atomic writes ------------------------------------------------------------

@pytest.fixture(scope="module")
def bare_store(small_dump, tmp_path_factory):
    return ingest(small_dump, tmp_path_factory.mktemp("bare") / "s.zarr", quiet=True)


def _fails(capsys, tmp_path, *args, needles=()):
    err = refuse(capsys, *args, needles=needles)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(("out", ".out"))]
    return err


def test_bad_input(bare_store, textured, tmp_path, capsys):
    store, _ = textured
    out = tmp_path / "out.ply"
    _fails(capsys, tmp_path, "mesh", bare_store, "--out", out, needles=("depth", "dfd depth"))
    _fails(capsys, tmp_path, "mesh", tmp_path / "nope.zarr", "--out", out,
           needles=("not found",))
    _fails(capsys, tmp_path, "mesh", store, "--out", tmp_path / "out.xyz", needles=(".xyz",))
    _fails(capsys, tmp_path, "mesh", store, "--out", tmp_path / "out.stl", "--points",
           needles=("point cloud",))
    _fails(capsys, tmp_path, "mesh", store, "--out", out, "--mode", "magic",
           needles=("--mode",))
    _fails(capsys, tmp_path, "mesh", store, "--out", out, "--min-confidence", "2",
           needles=("--min-confidence",))
    _fails(capsys, tmp_path, "mesh", store, "--out", out, "--preview", tmp_path / "out.jpg",
           needles=(".png",))
    _fails(capsys, tmp_path, "mesh", store, "--out", out, "--set", "mesh.colour=1",
           needles=("mesh.colour",))
    _fails(capsys, tmp_path, "mesh", store, "--out", out, "--smooth", "median",
           "--smooth-size", "4", needles=("--smooth-size",))
    _fails(capsys, tmp_path, "mesh", store, "--out", out, "--min-confidence", "0.95",
           needles=("usable depth estimates", "--min-confidence"))


def test_a_crash_leaves_no_half_written_mesh(textured, tmp_path, monkeypatch):
    store, _ = textured
    import pipeline.surface.mesh_io as mio

    old = tmp_path / "m.ply"
    old.write_bytes(b"previous mesh")

    def broken(path, source, comments, faces=True):
        path.write_bytes(b"ply\nformat binary_little_endian 1.0\n")
        raise RuntimeError("disk full")

    monkeypatch.setattr(mio, "write_ply", broken)
    with pytest.raises(RuntimeError):
        run_mesh(store, old, MeshOptions(), quiet=True)
    assert old.read_bytes() == b"previous mesh"

    def broken_obj(path, *a, **k):
        path.write_text("v 0 0 0\n")
        raise RuntimeError("disk full")

    monkeypatch.setattr(mio, "write_obj", broken_obj)
    with pytest.raises(RuntimeError):
        run_mesh(store, tmp_path / "n.obj", MeshOptions(), quiet=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]
