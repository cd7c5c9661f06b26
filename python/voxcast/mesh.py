"""Triangle meshes: the output of isosurface extraction, and their standard file formats.

Axes: ``vertices`` and ``normals`` are float32 ``(N, 3)`` arrays in **(x, y, z)** order, x being the
last axis of the numpy volume, in world units (voxel index × spacing + origin). ``faces`` is a
uint32 ``(M, 3)`` array of vertex indices, wound so that the right-hand normal points toward
lower field values (out of the region above the level), like the per-vertex ``normals``.
Copy rules: the arrays are owned by the mesh; ``save`` never modifies them.
"""

from __future__ import annotations

import base64
import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .imaging import _write_atomic

FORMATS = (".ply", ".obj", ".glb", ".vtp", ".stl")


@dataclass
class Mesh:
    """A triangle mesh (see the module docs for axes and orientation)."""

    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint32))
    normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.uint32).reshape(-1, 3)
        self.normals = np.ascontiguousarray(self.normals, dtype=np.float32).reshape(-1, 3)
        if len(self.normals) != len(self.vertices):
            raise ValueError(f"{len(self.normals)} normals for {len(self.vertices)} vertices")
        if len(self.faces) and int(self.faces.max()) >= len(self.vertices):
            raise ValueError("faces index vertices that do not exist")

    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    def area(self) -> float:
        """Total surface area (world units squared)."""
        v = self.vertices.astype(np.float64)
        a, b, c = (v[self.faces[:, i]] for i in range(3))
        return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())

    def volume(self) -> float:
        """The volume the surface encloses (world units cubed), by the divergence theorem:
        positive where the enclosed region lies above the level (an organ, a bone), negative
        where it lies below (a cavity, a void). Only a closed surface encloses a volume: an
        open one (a surface reaching the volume's boundary, see :meth:`is_watertight`) raises
        ValueError; an empty mesh encloses nothing (0.0)."""
        if not len(self.faces):
            return 0.0
        if not self.is_watertight():
            raise ValueError(
                "the mesh is not closed (some edge is not shared by exactly two faces, e.g. "
                "where the surface meets the volume's boundary), so it encloses no volume"
            )
        v = self.vertices.astype(np.float64)
        a, b, c = (v[self.faces[:, i]] for i in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    def bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """The (min, max) corners of the vertices' bounding box (world units); ValueError for a
        mesh without vertices."""
        if not len(self.vertices):
            raise ValueError("an empty mesh has no bounds")
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        return (
            (float(lo[0]), float(lo[1]), float(lo[2])),
            (float(hi[0]), float(hi[1]), float(hi[2])),
        )

    def is_watertight(self) -> bool:
        """Every edge is shared by exactly two faces, traversed once in each direction."""
        if not len(self.faces):
            return False
        f = self.faces.astype(np.int64)
        directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        n = len(self.vertices)
        keys = directed[:, 0] * n + directed[:, 1]
        rev = directed[:, 1] * n + directed[:, 0]
        uniq, counts = np.unique(keys, return_counts=True)
        return bool(np.all(counts == 1) and np.all(np.isin(rev, uniq)))

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Writes the mesh by extension: ``.ply`` (binary), ``.obj``, ``.glb`` (glTF 2.0 binary),
        ``.vtp`` (VTK XML PolyData) — readable by trimesh, VTK and ParaView — or ``.stl``
        (binary; for 3-D printing and CAD: unwelded triangles with their facet normals, which
        readers weld again by position). Written to a temporary name and renamed, so a failed
        write leaves no partial file."""
        p = Path(path)
        suffix = p.suffix.lower()
        writers = {".ply": _ply, ".obj": _obj, ".glb": _glb, ".vtp": _vtp, ".stl": _stl}
        if suffix not in writers:
            raise ValueError(
                f"{p}: unknown mesh format {suffix!r}; use one of {', '.join(FORMATS)}"
            )
        data = writers[suffix](self)
        return _write_atomic(p, lambda f: f.write(data))


@dataclass
class MeshBatch:
    """One batch of a streamed mesh: the vertices (and normals) it adds, which are vertices
    ``first_vertex ..`` of the whole mesh, and faces indexing the whole mesh so far (a face may
    use vertices of earlier batches). Concatenating batches in order gives the welded mesh."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    first_vertex: int

    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    @property
    def num_faces(self) -> int:
        return len(self.faces)


def concatenate(batches: list[MeshBatch]) -> Mesh:
    """The mesh a sequence of batches describes (checks they arrive in order)."""
    expected = 0
    for b in batches:
        if b.first_vertex != expected:
            raise ValueError(
                f"batch starting at vertex {b.first_vertex} arrived after {expected} vertices"
            )
        expected += b.num_vertices
    if not batches:
        return Mesh()
    return Mesh(
        vertices=np.concatenate([b.vertices for b in batches]),
        faces=np.concatenate([b.faces for b in batches]),
        normals=np.concatenate([b.normals for b in batches]),
    )


def _ply(m: Mesh) -> bytes:
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by voxcast\n"
        f"element vertex {m.num_vertices}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        f"element face {m.num_faces}\nproperty list uchar uint vertex_indices\nend_header\n"
    ).encode()
    verts = np.hstack([m.vertices, m.normals]).astype("<f4").tobytes()
    rec = np.zeros(m.num_faces, dtype=[("n", "u1"), ("i", "<u4", 3)])
    rec["n"] = 3
    rec["i"] = m.faces
    return header + verts + rec.tobytes()


def _stl(m: Mesh) -> bytes:
    """Binary STL: an 80-byte header (not starting with ``solid``, which marks ASCII STL), the
    triangle count, then per triangle its unit facet normal (the right-hand normal of its
    winding, so outward like the vertex normals), its three corners and a zero attribute."""
    v = m.vertices.astype(np.float64)
    a, b, c = (v[m.faces[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    rec = np.zeros(m.num_faces, dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["n"] = n
    rec["v"] = np.stack([a, b, c], axis=1)
    header = b"binary STL written by voxcast".ljust(80, b" ")
    return header + struct.pack("<I", m.num_faces) + rec.tobytes()


def _obj(m: Mesh) -> bytes:
    lines = ["# written by voxcast"]
    # 9 significant digits round-trip float32 (7 lose a few hundredths of a voxel at world
    # coordinates like 100000).
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in m.vertices]
    lines += [f"vn {x:.6g} {y:.6g} {z:.6g}" for x, y, z in m.normals]
    lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in (m.faces.astype(np.int64) + 1)]
    return ("\n".join(lines) + "\n").encode()


def _glb(m: Mesh) -> bytes:
    pos = m.vertices.astype("<f4").tobytes()
    nrm = m.normals.astype("<f4").tobytes()
    idx = m.faces.astype("<u4").tobytes()
    doc: dict = {"asset": {"version": "2.0", "generator": "voxcast"}, "scene": 0}
    if m.num_vertices and m.num_faces:
        doc.update(
            buffers=[{"byteLength": len(pos) + len(nrm) + len(idx)}],
            bufferViews=[
                {"buffer": 0, "byteOffset": 0, "byteLength": len(pos), "target": 34962},
                {"buffer": 0, "byteOffset": len(pos), "byteLength": len(nrm), "target": 34962},
                {
                    "buffer": 0,
                    "byteOffset": len(pos) + len(nrm),
                    "byteLength": len(idx),
                    "target": 34963,
                },
            ],
            accessors=[
                {
                    "bufferView": 0,
                    "componentType": 5126,
                    "count": m.num_vertices,
                    "type": "VEC3",
                    "min": m.vertices.min(axis=0).tolist(),
                    "max": m.vertices.max(axis=0).tolist(),
                },
                {"bufferView": 1, "componentType": 5126, "count": m.num_vertices, "type": "VEC3"},
                {
                    "bufferView": 2,
                    "componentType": 5125,
                    "count": 3 * m.num_faces,
                    "type": "SCALAR",
                },
            ],
            meshes=[
                {
                    "primitives": [
                        {"attributes": {"POSITION": 0, "NORMAL": 1}, "indices": 2, "mode": 4}
                    ]
                }
            ],
            nodes=[{"mesh": 0}],
            scenes=[{"nodes": [0]}],
        )
        binary = pos + nrm + idx
    else:
        # No geometry: an empty scene, with a 4-byte buffer all the same, since readers such
        # as VTK's refuse a binary glTF without a BIN chunk.
        doc["scenes"] = [{"nodes": []}]
        doc["buffers"] = [{"byteLength": 4}]
        binary = b"\0" * 4
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    chunks = struct.pack("<I4s", len(js), b"JSON") + js
    if binary:
        chunks += struct.pack("<I4s", len(binary), b"BIN\0") + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def _vtk_array(name: str, arr: np.ndarray, vtk_type: str, components: int) -> str:
    raw = np.ascontiguousarray(arr).tobytes()
    payload = base64.b64encode(struct.pack("<Q", len(raw)) + raw).decode()
    return (
        f'<DataArray type="{vtk_type}" Name="{name}" NumberOfComponents="{components}" '
        f'format="binary">{payload}</DataArray>'
    )


def _vtp(m: Mesh) -> bytes:
    offsets = np.arange(1, m.num_faces + 1, dtype="<i8") * 3
    parts = [
        '<?xml version="1.0"?>',
        '<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" header_type="UInt64">',
        "<PolyData>",
        f'<Piece NumberOfPoints="{m.num_vertices}" NumberOfVerts="0" NumberOfLines="0" '
        f'NumberOfStrips="0" NumberOfPolys="{m.num_faces}">',
        '<PointData Normals="Normals">',
        _vtk_array("Normals", m.normals.astype("<f4"), "Float32", 3),
        "</PointData>",
        "<Points>",
        _vtk_array("Points", m.vertices.astype("<f4"), "Float32", 3),
        "</Points>",
        "<Polys>",
        _vtk_array("connectivity", m.faces.astype("<i8"), "Int64", 1),
        _vtk_array("offsets", offsets, "Int64", 1),
        "</Polys>",
        "</Piece>",
        "</PolyData>",
        "</VTKFile>",
    ]
    return ("\n".join(parts) + "\n").encode()
