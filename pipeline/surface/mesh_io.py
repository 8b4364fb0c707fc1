"""Mesh and point-cloud files, written in chunks and renamed into place when complete.

Formats, chosen by suffix:

- ``.ply``: binary little-endian PLY; vertices ``x y z nx ny nz red green blue`` (float32,
  uchar) and faces ``vertex_indices`` (uchar count, int32 indices). Without faces it is a
  point cloud.
- ``.obj``: Wavefront OBJ with ``v``, ``vt``, ``vn`` and ``f v/vt/vn`` (one index per vertex),
  a ``.mtl`` material beside it (``STEM-XXXXXXXX.mtl``) whose ``map_Kd`` is the texture
  ``STEM_texture-XXXXXXXX.png`` (the all-in-focus image). ``XXXXXXXX`` is new for every write,
  so the OBJ, renamed last, switches from the old surface to the new one in one step (an old
  OBJ never meets a new texture); the companions of the OBJ it replaces are removed after.
- ``.stl``: binary STL (a unit normal and three vertices per triangle; no colour).
- ``.pcd``: binary PCD v0.7 point cloud ``x y z rgb normal_x normal_y normal_z`` (``rgb`` is
  the PCL packing of three bytes in a float).

A writer takes a :class:`MeshSource`: counts plus iterators over vertex and face chunks, so a
full-resolution grid mesh is streamed band by band and never held whole. Every file is first
written as ``.NAME.partial.SUFFIX`` in the target folder and renamed when complete
(:func:`pipeline.store.atomic.replace_files`); an OBJ's texture and material are renamed before
the OBJ itself.
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.store.atomic import replace_files

MESH_SUFFIXES = (".ply", ".obj", ".stl")
POINT_SUFFIXES = (".ply", ".pcd")

PLY_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"),
                       ("nz", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
PLY_FACE = np.dtype([("n", "u1"), ("v", "<i4", (3,))])
STL_FACE = np.dtype([("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])
PCD_POINT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4"),
                      ("normal_x", "<f4"), ("normal_y", "<f4"), ("normal_z", "<f4")])


@dataclass
class VertexChunk:
    """Consecutive vertices: positions (n, 3), unit normals (n, 3), RGB (n, 3) uint8, UV (n, 2)."""

    positions: NDArray[np.float32]
    normals: NDArray[np.float32]
    colors: NDArray[np.uint8]
    uv: NDArray[np.float32]


class MeshSource(Protocol):
    """What a writer needs: counts, then vertices and faces (global indices) in chunks."""

    n_vertices: int
    n_faces: int

    def vertex_chunks(self) -> Iterator[VertexChunk]: ...

    def face_chunks(self) -> Iterator[NDArray[np.int64]]: ...


@dataclass
class MeshData:
    """A mesh (or, without faces, a point cloud) held in memory."""

    positions: NDArray[np.float32]
    normals: NDArray[np.float32]
    colors: NDArray[np.uint8]
    uv: NDArray[np.float32]
    faces: NDArray[np.int64] = field(default_factory=lambda: np.empty((0, 3), np.int64))

    @property
    def n_vertices(self) -> int:
        return len(self.positions)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def vertex_chunks(self) -> Iterator[VertexChunk]:
        yield VertexChunk(self.positions, self.normals, self.colors, self.uv)

    def face_chunks(self) -> Iterator[NDArray[np.int64]]:
        yield self.faces

    @classmethod
    def from_source(cls, source: MeshSource) -> MeshData:
        chunks = list(source.vertex_chunks())
        faces = list(source.face_chunks())

        def cat(name: str, shape: tuple[int, int], dtype: type) -> NDArray:
            return (np.concatenate([getattr(c, name) for c in chunks]) if chunks
                    else np.empty(shape, dtype))

        return cls(cat("positions", (0, 3), np.float32), cat("normals", (0, 3), np.float32),
                   cat("colors", (0, 3), np.uint8), cat("uv", (0, 2), np.float32),
                   np.concatenate(faces) if faces else np.empty((0, 3), np.int64))


def output_files(out: Path, points: bool) -> list[Path]:
    """Every file a mesh or point-cloud output at ``out`` consists of (the main file last);
    an OBJ's companions carry a token new for each write."""
    if out.suffix.lower() == ".obj" and not points:
        token = uuid.uuid4().hex[:8]
        return [obj_texture_path(out, token), out.with_name(f"{out.stem}-{token}.mtl"), out]
    return [out]


def obj_texture_path(out: Path, token: str) -> Path:
    return out.with_name(f"{out.stem}_texture-{token}.png")


def stray_companions(obj: Path) -> list[Path]:
    """Companions of ``obj``'s name that a write killed before its OBJ was renamed left."""
    pattern = re.compile(rf"{re.escape(obj.stem)}(-[0-9a-f]{{8}}\.mtl|_texture-[0-9a-f]{{8}}\.png)")
    if not obj.parent.is_dir():
        return []
    return [p for p in obj.parent.iterdir() if pattern.fullmatch(p.name) and p.is_file()]


def obj_companions(obj: Path) -> list[Path]:
    """The material and texture files an OBJ written by ``dfd mesh`` refers to (none for
    another program's OBJ): what replacing it leaves unused."""
    if not obj.is_file():
        return []
    try:
        with open(obj, "rb") as f:
            head = f.read(65536).decode("ascii", "replace").splitlines()
    except OSError:
        return []
    if not head or not head[0].startswith("# dfd mesh"):
        return []
    found = []
    for line in head:
        if line.startswith("mtllib "):
            mtl = obj.with_name(line.split(None, 1)[1].strip())
            if mtl.parent == obj.parent and mtl.is_file():
                found.append(mtl)
                text = mtl.read_text(encoding="ascii", errors="replace")
                for key in re.findall(r"^map_Kd\s+(\S+)", text, re.MULTILINE):
                    tex = obj.with_name(key)
                    if tex.parent == obj.parent and tex.is_file():
                        found.append(tex)
            break
    return found


def check_suffix(out: Path, points: bool) -> None:
    suffix = out.suffix.lower()
    allowed = POINT_SUFFIXES if points else MESH_SUFFIXES
    if suffix not in allowed:
        kind = "point cloud" if points else "mesh"
        raise InputError(str(out), f"unknown {kind} format {suffix or '(none)'!r} "
                                   f"(use {', '.join(allowed)})")


def write_surface(out: Path, source: MeshSource, points: bool, comments: list[str],
                  texture: NDArray[np.uint8] | None = None) -> list[Path]:
    """Write ``source`` to ``out`` by suffix; returns the files written."""
    check_suffix(out, points)
    suffix = out.suffix.lower()
    paths = output_files(out, points)
    old = obj_companions(out) if suffix == ".obj" else []
    with replace_files(*paths) as tmps:
        if suffix == ".ply":
            write_ply(tmps[0], source, comments, faces=not points)
        elif suffix == ".pcd":
            write_pcd(tmps[0], source, comments)
        elif suffix == ".stl":
            write_stl(tmps[0], source, comments)
        else:
            _write_texture(tmps[0], texture)
            write_mtl(tmps[1], paths[0].name)
            write_obj(tmps[2], source, paths[1].name, comments)
    if suffix == ".obj":  # the companions of the OBJ just replaced, and of killed writes
        for p in {*old, *stray_companions(out)} - set(paths):
            p.unlink(missing_ok=True)
    return paths


def write_ply(path: Path, source: MeshSource, comments: list[str], faces: bool = True) -> None:
    header = ["ply", "format binary_little_endian 1.0",
              *(f"comment {c}" for c in comments),
              f"element vertex {source.n_vertices}",
              *(f"property float {n}" for n in ("x", "y", "z", "nx", "ny", "nz")),
              *(f"property uchar {n}" for n in ("red", "green", "blue"))]
    if faces:
        header += [f"element face {source.n_faces}",
                   "property list uchar int vertex_indices"]
    header.append("end_header")
    with open(path, "wb") as fh:
        fh.write(_ascii("\n".join(header) + "\n"))
        written = 0
        for c in source.vertex_chunks():
            rec = np.empty(len(c.positions), PLY_VERTEX)
            for k, name in enumerate("xyz"):
                rec[name] = c.positions[:, k]
                rec["n" + name] = c.normals[:, k]
            for k, name in enumerate(("red", "green", "blue")):
                rec[name] = c.colors[:, k]
            fh.write(rec.tobytes())
            written += len(rec)
        _check_count("vertices", written, source.n_vertices)
        if faces:
            written = 0
            for f in source.face_chunks():
                rec = np.empty(len(f), PLY_FACE)
                rec["n"] = 3
                rec["v"] = f
                fh.write(rec.tobytes())
                written += len(rec)
            _check_count("faces", written, source.n_faces)


def write_stl(path: Path, source: MeshSource, comments: list[str]) -> None:
    """Binary STL. Faces need their vertices' positions, so positions are gathered first
    (12 bytes per vertex; normals and colours are not kept)."""
    positions = np.concatenate([c.positions for c in source.vertex_chunks()] or
                               [np.empty((0, 3), np.float32)])
    title = ("dfd mesh " + "; ".join(comments)).encode("ascii", "replace")[:80]
    with open(path, "wb") as fh:
        fh.write(title.ljust(80, b" "))
        fh.write(np.uint32(source.n_faces).tobytes())
        written = 0
        for f in source.face_chunks():
            tri = positions[f].astype(np.float64)
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
            rec = np.zeros(len(f), STL_FACE)
            rec["normal"] = n
            rec["v"] = tri
            fh.write(rec.tobytes())
            written += len(rec)
        _check_count("faces", written, source.n_faces)


def write_pcd(path: Path, source: MeshSource, comments: list[str]) -> None:
    header = ["# .PCD v0.7 - Point Cloud Data file format",
              *(f"# {c}" for c in comments),
              "VERSION 0.7", "FIELDS x y z rgb normal_x normal_y normal_z",
              "SIZE 4 4 4 4 4 4 4", "TYPE F F F F F F F", "COUNT 1 1 1 1 1 1 1",
              f"WIDTH {source.n_vertices}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0",
              f"POINTS {source.n_vertices}", "DATA binary"]
    with open(path, "wb") as fh:
        fh.write(_ascii("\n".join(header) + "\n"))
        written = 0
        for c in source.vertex_chunks():
            rec = np.empty(len(c.positions), PCD_POINT)
            for k, name in enumerate("xyz"):
                rec[name] = c.positions[:, k]
                rec[f"normal_{name}"] = c.normals[:, k]
            rgb = c.colors.astype(np.uint32)
            rec["rgb"] = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
            fh.write(rec.tobytes())
            written += len(rec)
        _check_count("points", written, source.n_vertices)


def write_obj(path: Path, source: MeshSource, mtl_name: str, comments: list[str]) -> None:
    with open(path, "w", encoding="ascii", errors="replace", newline="\n") as fh:
        fh.writelines(f"# {c}\n" for c in comments)
        fh.write(f"mtllib {mtl_name}\n")
        written = 0
        for c in source.vertex_chunks():
            _write_rows(fh, "v %.7g %.7g %.7g\n", c.positions)
            _write_rows(fh, "vt %.6f %.6f\n", c.uv)
            _write_rows(fh, "vn %.5f %.5f %.5f\n", c.normals)
            written += len(c.positions)
        _check_count("vertices", written, source.n_vertices)
        fh.write("usemtl surface\n")
        written = 0
        for f in source.face_chunks():
            one = np.repeat(np.asarray(f, np.int64) + 1, 3, axis=1)
            _write_rows(fh, "f %d/%d/%d %d/%d/%d %d/%d/%d\n", one)
            written += len(f)
        _check_count("faces", written, source.n_faces)


def write_mtl(path: Path, texture_name: str) -> None:
    path.write_text("# dfd surface material\nnewmtl surface\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\n"
                    f"d 1\nillum 1\nmap_Kd {texture_name}\n", encoding="ascii")


def _write_texture(path: Path, texture: NDArray[np.uint8] | None) -> None:
    from PIL import Image

    if texture is None:
        raise ValueError("an OBJ needs a texture image")
    Image.fromarray(np.ascontiguousarray(texture)).save(path, format="PNG")


def _write_rows(fh, row: str, values: NDArray, rows_per_call: int = 65536) -> None:
    """Format rows with one ``%`` per block of rows: C-speed text output."""
    flat = np.asarray(values)
    for a in range(0, len(flat), rows_per_call):
        block = flat[a : a + rows_per_call]
        fh.write((row * len(block)) % tuple(block.ravel().tolist()))


def _ascii(text: str) -> bytes:
    return text.encode("ascii", errors="replace")


def _check_count(what: str, written: int, declared: int) -> None:
    if written != declared:
        raise RuntimeError(f"wrote {written} {what}, header says {declared}")
