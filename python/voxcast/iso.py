"""Isosurfaces: of in-memory volumes (:func:`marching_cubes`), and of stores and their hyperplane
cuts, streamed in batches of planes (:func:`iter_isosurface`). Skipping inactive regions through
the IA-2^n tree index builds on this (issue 3, in progress): today every plane of the cut volume
is read."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from . import _native
from .mesh import Mesh, MeshBatch, concatenate

_NATIVE_DTYPES = ("uint8", "uint16", "int16", "float32", "float64")


def marching_cubes(
    volume: np.ndarray,
    level: float,
    *,
    spacing: Sequence[float] | None = None,
    origin: Sequence[float] | None = None,
) -> Mesh:
    """The isosurface ``volume == level`` of a 3-D numpy array, as a welded, watertight mesh.

    ``spacing`` and ``origin`` are given in numpy axis order (z, y, x), like the volume; the
    mesh's coordinates are in (x, y, z) order (see :mod:`voxcast.mesh`). A level outside the data
    range gives an empty mesh. Other dtypes are converted to float32 (a copy); non-contiguous
    arrays are copied to C order. Runs on all cores (the output does not depend on their number).
    """
    arr = np.asarray(volume)
    if arr.ndim != 3:
        raise ValueError(f"marching cubes needs a 3-D volume, got shape {arr.shape}")
    if arr.dtype.name not in _NATIVE_DTYPES or not arr.dtype.isnative:
        arr = arr.astype(np.float32)
    arr = np.ascontiguousarray(arr)
    sp = (1.0, 1.0, 1.0) if spacing is None else tuple(float(s) for s in spacing)
    org = (0.0, 0.0, 0.0) if origin is None else tuple(float(o) for o in origin)
    if len(sp) != 3 or len(org) != 3:
        raise ValueError("spacing and origin need 3 values each, in (z, y, x) order")
    if not np.isfinite(level):
        raise ValueError(f"level must be a finite number, got {level!r}")
    verts, normals, faces = _native.marching_cubes(arr, float(level), [sp[2], sp[1], sp[0]])
    if any(org):
        verts = verts + np.asarray([org[2], org[1], org[0]], dtype=np.float32)
    return Mesh(vertices=verts, faces=faces, normals=normals)


def _cut_plan(store: Any, cut: dict[str, float] | None) -> tuple[int | None, float, list[int]]:
    """(cut axis index or None, position, the three axes of the cut volume in store order)."""
    if cut is None:
        if store.ndim != 3:
            raise ValueError(
                f"a {store.ndim}-D store needs a cut to give a 3-D volume, e.g. cut={{'{store.dims[0]}': 0}}"
            )
        return None, 0.0, [0, 1, 2]
    if not isinstance(cut, dict) or len(cut) != 1:
        raise ValueError(f"cut must name one axis and a position, like {{'t': 12.5}}; got {cut!r}")
    if store.ndim != 4:
        raise ValueError(
            f"a cut of a {store.ndim}-D store is not a 3-D volume: cut only 4-D stores"
        )
    ((axis, at),) = cut.items()
    j = store.axis_index(axis)
    if isinstance(at, bool) or not isinstance(at, (int, float, np.integer, np.floating)):
        raise TypeError(f"cut position must be a number, got {at!r}")
    n = store.shape[j]
    if not np.isfinite(at) or not 0 <= float(at) <= n - 1:
        raise IndexError(
            f"cut {store.dims[j]}={at} is outside the axis, whose grid values run 0..{n - 1}"
        )
    return j, float(at), [a for a in range(4) if a != j]


def iter_isosurface(
    store: Any, level: float, *, cut: dict[str, float] | None = None, batch_planes: int = 32
) -> Iterator[MeshBatch]:
    """Yields the isosurface of a store (3-D, or a 4-D store's hyperplane cut) in batches of
    ``batch_planes`` planes of the cut volume, read through the store's planner and cache.

    Each batch holds the vertices it adds and faces indexing *all* vertices yielded so far, so
    concatenating the batches' vertices (in order) gives the welded mesh. A fractional cut
    position interpolates the two neighbouring planes (or time steps). Memory: one batch of
    planes. Vertices are (x, y, z) world coordinates of the cut volume's three axes (last axis
    first), from the store's spacing and origin.
    """
    if not np.isfinite(level):
        raise ValueError(f"level must be a finite number, got {level!r}")
    j, at, axes = _cut_plan(store, cut)
    vr = store.value_range
    if vr is None or not vr[0] <= level <= vr[1]:
        return
    sp = [store.spacing[a] for a in axes]
    org = [store.origin[a] for a in axes]
    stream = _native.NativeMeshStream(float(level), [sp[2], sp[1], sp[0]])
    n0 = store.shape[axes[0]]
    layers = n0 - 1
    step = max(1, int(batch_planes))
    lo = int(np.floor(at))
    w = at - lo
    offset = np.asarray([org[2], org[1], org[0]], dtype=np.float32)
    for l0 in range(0, layers, step):
        l1 = min(l0 + step, layers)
        p0, p1 = max(l0 - 1, 0), min(l1 + 2, n0)  # one plane of halo for normals
        key: list[slice | int] = [slice(None)] * store.ndim
        key[axes[0]] = slice(p0, p1)
        if j is not None:
            key[j] = slice(lo, lo + 2) if w > 0 else lo
        block = store[tuple(key)]
        if j is not None and w > 0:
            both = block.astype(np.float32)
            block = (1.0 - w) * np.take(both, 0, axis=j) + w * np.take(both, 1, axis=j)
        block = np.ascontiguousarray(block)
        if block.dtype.name not in _NATIVE_DTYPES:
            block = block.astype(np.float32)
        first = stream.num_vertices
        verts, normals, faces = stream.push(block, p0, l0, l1)
        if len(faces) or len(verts):
            yield MeshBatch(
                vertices=verts + offset if any(org) else verts,
                faces=faces,
                normals=normals,
                first_vertex=first,
            )


def isosurface(
    store: Any, level: float, *, cut: dict[str, float] | None = None, batch_planes: int = 32
) -> Mesh:
    """The whole isosurface of :func:`iter_isosurface` as one mesh."""
    return concatenate(list(iter_isosurface(store, level, cut=cut, batch_planes=batch_planes)))
