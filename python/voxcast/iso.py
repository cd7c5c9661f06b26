"""Isosurfaces. This module extracts from in-memory volumes; out-of-core extraction from a
store through the IA-2^n tree index builds on it (issue 3, in progress)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import _native
from .mesh import Mesh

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
