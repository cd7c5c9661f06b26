"""Isosurfaces: of in-memory volumes (:func:`marching_cubes`), and of stores and their hyperplane
cuts, streamed in batches (:func:`iter_isosurface`).

With an index (:meth:`voxcast.Store.build_index`) a query reads only the active leaves: the tree
is traversed depth first, the active leaves of each subtree at ``fetch_depth`` are fetched in one
storage-ordered plan, their cut planes interpolated where the cut falls between grid planes or
time steps, triangulated and welded, and yielded as a batch while the traversal and reads go on
in a native thread. Without one, the cut volume is read in slabs of ``batch_planes`` planes."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from . import _native
from ._units import check_count, check_number, finite_range
from .mesh import Mesh, MeshBatch, concatenate

_NATIVE_DTYPES = ("uint8", "uint16", "int16", "float32", "float64")


def marching_cubes(
    volume: np.ndarray,
    level: float,
    *,
    spacing: Sequence[float] | None = None,
    origin: Sequence[float] | None = None,
    closed: bool = False,
) -> Mesh:
    """The isosurface ``volume == level`` of a 3-D numpy array, as a welded, watertight mesh.

    ``closed=True`` also closes it where the region above the level meets the volume's
    boundary (a CT cropped through the bone, for 3-D printing or an enclosed volume): see
    :func:`iter_isosurface`.

    ``spacing`` and ``origin`` are given in numpy axis order (z, y, x), like the volume; the
    mesh's coordinates are in (x, y, z) order (see :mod:`voxcast.mesh`). A level outside the data
    range gives an empty mesh. Other dtypes are converted to float32 (a copy); non-contiguous
    arrays are copied to C order. Runs on all cores (the output does not depend on their number).

    NaN and infinite samples are **missing data** (a land mask, a region outside the scan):
    cubes with a missing corner get no triangles and edges with a missing end no vertex, so the
    surface ends, open, one cube short of them; normals beside them use one-sided differences.
    (The kernel works in ``float32``, about 7 significant digits: ``float64`` data far from
    zero with a small spread, e.g. 1e7 + a few units, is rounded there, so shift it first;
    values too large for ``float32`` raise ValueError instead of becoming missing.)
    """
    arr = np.asarray(volume)
    if arr.ndim != 3:
        raise ValueError(f"marching cubes needs a 3-D volume, got shape {arr.shape}")
    if arr.dtype.name not in _NATIVE_DTYPES or not arr.dtype.isnative:
        arr = arr.astype(np.float32)
    arr = np.ascontiguousarray(arr)
    if arr.dtype == np.float64:
        _check_float32_range(arr)
    sp = (1.0, 1.0, 1.0) if spacing is None else tuple(float(s) for s in spacing)
    org = (0.0, 0.0, 0.0) if origin is None else tuple(float(o) for o in origin)
    if len(sp) != 3 or len(org) != 3:
        raise ValueError("spacing and origin need 3 values each, in (z, y, x) order")
    level = check_number(level, "level")
    if closed:
        return _closed_mesh(arr, level, sp, org)
    verts, normals, faces = _native.marching_cubes(arr, level, [sp[2], sp[1], sp[0]])
    if any(org):
        verts = verts + np.asarray([org[2], org[1], org[0]], dtype=np.float32)
    # The native whole-volume mesh has no unused vertices (it drops them where samples are
    # missing), so no numpy pass over the faces here (10 ms of a 44 ms 256³ extraction).
    return Mesh(vertices=verts, faces=faces, normals=normals)


_FLOAT32_MAX = float(np.finfo(np.float32).max)


#: How far below the level the virtual border of a closed surface lies, in multiples of the
#: level's distance to the data's top: its caps then sit within 1/100 of a voxel outside the
#: boundary faces (see `_closed_batches`).
_CLOSED_PAD_SPANS = 100.0


def _closed_batches(
    level: float,
    value_range: tuple[float, float],
    spacing_xyz: Sequence[float],
    read_planes: Any,
    shape: Sequence[int],
    step: int,
    offset: np.ndarray,
) -> Iterator[MeshBatch]:
    """The batches of the closed surface of the volume of ``shape`` (its planes ``[a, b)`` from
    ``read_planes(a, b)``), whose finite values lie in ``value_range``: the volume surrounded by
    one sample far below the data on every side, so that where the region above the level
    reaches the boundary the surface closes there. The samples are mapped to
    ``(v - lo) / span`` first (marching cubes does not change under it) so that the border
    stays far inside float32 whatever the data's scale; it lies 100 times the level's distance
    to the data's top below the level, so the crossing on an edge out to it,
    ``(level - v) / (pad - v)`` of a voxel out, is under 1/100.
    Memory: one padded slab of ``step`` planes. ``offset``: (x, y, z) world position of sample
    0 of the padded volume."""
    lo, hi = value_range
    span = hi - lo if hi > lo else max(abs(lo), 1.0)
    level_n = (level - lo) / span
    # 100 times the distance from the level to the data's top below the level: every crossing
    # out to the border then lies within 1/101 of a voxel, whatever the level.
    pad = level_n - _CLOSED_PAD_SPANS * max(1.0 - level_n, 1.0)
    stream = _native.NativeMeshStream(float(level_n), list(spacing_xyz))
    n0, n1, n2 = (int(n) for n in shape)
    planes = n0 + 2
    layers = planes - 1
    for l0 in range(0, layers, step):
        l1 = min(l0 + step, layers)
        p0, p1 = max(l0 - 1, 0), min(l1 + 2, planes)  # one plane of halo for normals
        block = np.full((p1 - p0, n1 + 2, n2 + 2), pad, dtype=np.float32)
        r0, r1 = max(p0 - 1, 0), min(p1 - 1, n0)  # padded plane q is real plane q - 1
        if r1 > r0:
            real = np.asarray(read_planes(r0, r1), dtype=np.float64)
            block[r0 + 1 - p0 : r1 + 1 - p0, 1:-1, 1:-1] = (real - lo) / span
        first = stream.num_vertices
        verts, normals, faces = stream.push(block, p0, l0, l1)
        if len(faces) or len(verts):
            yield MeshBatch(
                vertices=verts + offset, faces=faces, normals=normals, first_vertex=first
            )


def _closed_mesh(arr: np.ndarray, level: float, sp: Sequence[float], org: Sequence[float]) -> Mesh:
    """:func:`marching_cubes` with ``closed=True``: the padded volume streamed in slabs (no
    padded copy of the whole array). Empty when the level is above every value; below every
    value the surface is the volume's box."""
    vr = finite_range(arr)
    if vr is None or level > vr[1]:
        return Mesh()
    offset = np.asarray([org[2] - sp[2], org[1] - sp[1], org[0] - sp[0]], dtype=np.float32)
    batches = _closed_batches(
        level, vr, [sp[2], sp[1], sp[0]], lambda a, b: arr[a:b], arr.shape, 32, offset
    )
    return _drop_unreferenced(concatenate(list(batches)))


def _check_float32_range(arr: np.ndarray) -> None:
    """ValueError naming the first finite float64 value beyond float32's range (it would turn
    into a missing, infinite sample)."""
    big = np.isfinite(arr) & (np.abs(arr) > _FLOAT32_MAX)
    if big.any():
        at = tuple(int(i) for i in np.unravel_index(int(np.argmax(big)), arr.shape))
        raise ValueError(
            f"the volume holds {arr[at]:g} at (z, y, x) = {at}, beyond float32's range, in "
            "which marching cubes works; rescale the data"
        )


def _drop_unreferenced(mesh: Mesh) -> Mesh:
    """The mesh without vertices no face uses (edges next to missing samples whose cubes all
    touch them), faces renumbered (natively, as whole-volume extraction does it); the same mesh
    when there are none."""
    out = _native.drop_unreferenced(mesh.vertices, mesh.normals, mesh.faces)
    if out is None:
        return mesh
    verts, normals, faces = out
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
    from .store import _position

    j = store.axis_index(axis)
    at = _position(store.shape, store.dims, j, at, f"cut {store.dims[j]}")
    return j, at, [a for a in range(4) if a != j]


def _resolve_index(store: Any, index: Any) -> Any:
    """The :class:`voxcast.index.Index` to use: ``"auto"`` = a saved one if any (ia, 2n, tbon
    in that order), ``None``/``False`` = none, a kind = that saved one, or an Index."""
    from .index.store_index import Index

    if index is None or index is False:
        return None
    if isinstance(index, Index):
        return index
    if index == "auto":
        saved = store.indexes  # in KINDS order: ia first
        return store.index(saved[0]) if saved else None
    if isinstance(index, str):
        return store.index(index)
    raise TypeError(f"index must be 'auto', None, a kind name or an Index, got {index!r}")


def check_half_shape(shape: Sequence[int], what: str) -> None:
    """ValueError unless a volume of ``shape`` has at least 2 samples per axis at half
    resolution (samples 1, 3, 5, …)."""
    counts = tuple(int(n) // 2 for n in shape)
    if min(counts) < 2:
        raise ValueError(
            f"{what} {tuple(int(n) for n in shape)} has {counts} samples at half resolution; "
            "marching cubes needs at least 2 along each axis"
        )


def _check_batching(
    batch_planes: Any, fetch_depth: Any, batch_leaves: Any, min_batch_leaves: Any
) -> None:
    """The batching options of a query: integers, batches of at least one plane or leaf."""
    check_count(batch_planes, "batch_planes", 1)
    check_count(fetch_depth, "fetch_depth", 0)
    check_count(batch_leaves, "batch_leaves", 1)
    check_count(min_batch_leaves, "min_batch_leaves", 0)


def _plan_query(
    store: Any,
    level: float,
    cut: dict[str, float] | None,
    index: Any,
    resolution: str = "full",
    closed: bool = False,
) -> tuple[int | None, float, list[int], Any, bool]:
    """The checks every query starts with: (cut axis or None, position, the cut volume's axes,
    the index or None, whether ``level`` lies in the data range; if not, the query is empty and
    ``store.last_query`` says so)."""
    from .store import check_resolution

    check_number(level, "level")
    half = check_resolution(resolution)
    j, at, axes = _cut_plan(store, cut)
    if half:
        check_half_shape([store.shape[a] for a in axes], "the cut volume")
        # Indexes hold full-resolution leaves: a half-resolution query reads the half-resolution
        # samples plane by plane (from a component store, one component).
        if index not in ("auto", None, False):
            raise ValueError(
                "indexes are built at full resolution; a resolution='half' query reads the "
                "half-resolution samples without one (leave index='auto' or pass None)"
            )
        index = None
    if closed:
        # Index queries triangulate leaves; a closed surface needs the border around the
        # whole cut volume, which the plane-by-plane read adds.
        if index not in ("auto", None, False):
            raise ValueError(
                "closed surfaces are extracted plane by plane, without an index (leave "
                "index='auto' or pass None)"
            )
        index = None
    idx = _resolve_index(store, index)
    vr = store.value_range
    if vr is not None and max(abs(vr[0]), abs(vr[1])) > _FLOAT32_MAX:
        raise ValueError(
            f"the store's values reach {max(abs(vr[0]), abs(vr[1])):g}, beyond float32's range, "
            "in which marching cubes works; convert a rescaled copy"
        )
    # The early-out trusts an index's own range (built from the data it indexes, so rebuilding
    # it after another tool rewrote the data refreshes it), never the store's recorded range:
    # that one does not follow such writes, and a query without an index (closed surfaces
    # included) reads the cut anyway. Compared in float32, as the query compares them.
    rng = idx.value_range if idx is not None else None
    lv = float(np.float32(level))
    in_range = idx is None or (rng is not None and rng[0] <= lv <= rng[1])
    if not in_range:
        store._last_query = {"index": None if idx is None else idx.kind, "faces": 0}
        if idx is not None:
            store._last_query["index_value_range"] = idx.value_range
    return j, at, axes, idx, in_range


def _native_cut(
    store: Any, j: int | None, at: float, axes: list[int]
) -> tuple[tuple[int, float] | None, list[float], list[float]]:
    """The native query's cut (axis of (t, z, y, x); a 3-D store has no t), and the cut
    volume's spacing and origin in (x, y, z) order."""
    sp = [store.spacing[a] for a in axes]
    org = [store.origin[a] for a in axes]
    cut = None if j is None else (j + (4 - store.ndim), float(at))
    return cut, [sp[2], sp[1], sp[0]], [org[2], org[1], org[0]]


_DONE = object()


def _iter_indexed(
    store: Any,
    idx: Any,
    level: float,
    j: int | None,
    at: float,
    axes: list[int],
    *,
    fetch_depth: int,
    batch_leaves: int,
    min_batch_leaves: int = 256,
    read_only: bool = False,
) -> Iterator[MeshBatch]:
    cut, spacing_xyz, origin_xyz = _native_cut(store, j, at, axes)
    q: queue.Queue[Any] = queue.Queue(maxsize=4)
    stop = threading.Event()
    result: dict[str, Any] = {}

    def on_batch(verts: Any, normals: Any, faces: Any, first: int) -> None:
        if stop.is_set():
            raise RuntimeError("isosurface iterator closed")
        item = MeshBatch(vertices=verts, faces=faces, normals=normals, first_vertex=int(first))
        while True:
            try:
                q.put(item, timeout=0.1)
                return
            except queue.Full:
                if stop.is_set():
                    raise RuntimeError("isosurface iterator closed") from None

    def run() -> None:
        try:
            result["stats"] = _native.cut_isosurface(
                store._native,
                idx._native,
                float(level),
                cut,
                spacing_xyz,
                origin_xyz,
                fetch_depth=int(fetch_depth),
                min_batch_leaves=int(min_batch_leaves),
                max_batch_leaves=int(batch_leaves),
                read_only=read_only,
                on_batch=on_batch,
            )
        except BaseException as e:  # re-raised in the consumer
            result["error"] = e
        finally:
            q.put(_DONE)

    worker = threading.Thread(target=run, name="voxcast-isosurface", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is _DONE:
                break
            yield item
    finally:
        stop.set()
        worker.join()
    if "error" in result:
        raise result["error"]
    store._last_query = dict(
        result.get("stats", {}), index=idx.kind, index_value_range=idx.value_range
    )


def iter_isosurface(
    store: Any,
    level: float,
    *,
    cut: dict[str, float] | None = None,
    index: Any = "auto",
    batch_planes: int = 32,
    fetch_depth: int = 2,
    batch_leaves: int = 2048,
    min_batch_leaves: int = 256,
    callback: Any = None,
    resolution: str = "full",
    closed: bool = False,
) -> Iterator[MeshBatch]:
    """Yields the isosurface ``field == level`` of a store (3-D, or a 4-D store's cut such as
    ``{"t": 12.5}``) in batches; ``callback(batch)``, if given, is called with each batch too.

    ``resolution="half"`` extracts it from every other sample along the cut volume's axes
    (samples 1, 3, 5, …, those ``Store.slice(resolution="half")`` returns; the cut axis keeps
    its position), at twice the spacing and one voxel in, so it lies where the full surface
    does: an eighth of the samples, about a quarter of the triangles, and from a component store
    one component's reads. It reads plane by plane without an index (indexes hold
    full-resolution leaves).

    ``index``: ``"auto"`` uses a saved index (see :meth:`voxcast.Store.build_index`) when the
    store has one, ``None`` reads the whole cut volume, a kind (``"ia"``, ``"2n"``, ``"tbon"``)
    or an :class:`voxcast.index.Index` picks one. With an index, ``fetch_depth`` is the tree
    level at which delayed fetching reads the queued leaves (higher: smaller, more frequent
    batches), subtrees with fewer than ``min_batch_leaves`` active leaves join the next batch
    (so each read keeps enough requests in flight), and ``batch_leaves`` caps a batch; without
    an index, batches are ``batch_planes`` planes.
    Memory: a few batches plus the block cache, never the field.

    Each batch holds the vertices it adds and faces indexing *all* vertices yielded so far, so
    concatenating the batches' vertices (in order) gives the welded mesh. A fractional cut
    position interpolates the two neighbouring planes (or time steps). Vertices are (x, y, z)
    world coordinates of the cut volume's three axes (last axis first), from the store's
    spacing and origin. A level outside the data range gives no batches.

    NaN and infinite samples are missing data, as in :func:`marching_cubes`; batches may then
    hold vertices that no face uses (on edges whose cubes all touch missing samples), which
    :func:`isosurface` drops.

    ``closed=True`` closes the surface where the region above the level meets the boundary of
    the (cut) volume, so it encloses that region (``Mesh.is_watertight()``, ``Mesh.volume()``;
    a CT cropped through the bone prints as a solid; a level below every value gives the
    volume's box): the volume is surrounded by one virtual sample far below the data, and the
    caps lie on the boundary faces, less than 1/100 of a voxel outside them. Normals there point out of the volume; within a voxel of the boundary
    the side's normals lean toward the caps'. It reads plane by plane without an index (a named
    index is an error). Missing samples still leave the surface open beside them.
    """
    gen = _iter_isosurface(
        store,
        level,
        cut=cut,
        index=index,
        batch_planes=batch_planes,
        fetch_depth=fetch_depth,
        batch_leaves=batch_leaves,
        min_batch_leaves=min_batch_leaves,
        resolution=resolution,
        closed=closed,
    )
    if callback is None:
        return gen

    def with_callback() -> Iterator[MeshBatch]:
        for b in gen:
            callback(b)
            yield b

    return with_callback()


def _iter_isosurface(
    store: Any,
    level: float,
    *,
    cut: dict[str, float] | None,
    index: Any,
    batch_planes: int,
    fetch_depth: int,
    batch_leaves: int,
    min_batch_leaves: int,
    resolution: str = "full",
    closed: bool = False,
) -> Iterator[MeshBatch]:
    _check_batching(batch_planes, fetch_depth, batch_leaves, min_batch_leaves)
    j, at, axes, idx, in_range = _plan_query(store, level, cut, index, resolution, closed)
    if not in_range:
        return
    if idx is not None:
        yield from _iter_indexed(
            store,
            idx,
            level,
            j,
            at,
            axes,
            fetch_depth=fetch_depth,
            batch_leaves=batch_leaves,
            min_batch_leaves=min_batch_leaves,
        )
        return
    half = resolution == "half"
    store._last_query = {"index": None, "resolution": resolution}
    if closed:
        store._last_query["closed"] = True
    sp = [store.spacing[a] for a in axes]
    org = [store.origin[a] for a in axes]
    if half:
        from .store import HALF, half_grid

        _, hsp, horg = half_grid([store.shape[a] for a in axes], sp, org)
        sp, org = list(hsp), list(horg)
    shape = [store.shape[a] // 2 if half else store.shape[a] for a in axes]
    n0 = shape[0]
    layers = n0 - 1
    step = max(1, int(batch_planes))
    lo = int(np.floor(at))
    w = at - lo
    offset = np.asarray([org[2], org[1], org[0]], dtype=np.float32)

    def read_planes(p0: int, p1: int) -> np.ndarray:
        """Planes ``[p0, p1)`` of the cut volume (at the query's resolution), C-contiguous."""
        key: list[slice | int] = [slice(None)] * store.ndim
        if half:
            # Plane i of the half-resolution volume is store plane HALF.start + HALF.step · i.
            for a in axes[1:]:
                key[a] = HALF
            first, stride = HALF.start, HALF.step
            key[axes[0]] = slice(first + stride * p0, first + stride * (p1 - 1) + 1, stride)
        else:
            key[axes[0]] = slice(p0, p1)
        if j is not None:
            key[j] = slice(lo, lo + 2) if w > 0 else lo
        block = store[tuple(key)]
        if j is not None and w > 0:
            both = block.astype(np.float32)
            # inf - inf is NaN here, as marching cubes treats any non-finite sample: no warning.
            with np.errstate(invalid="ignore", over="ignore"):
                block = (1.0 - w) * np.take(both, 0, axis=j) + w * np.take(both, 1, axis=j)
        return np.ascontiguousarray(block)

    if closed:
        vr = store.value_range
        spacing_xyz = np.asarray([sp[2], sp[1], sp[0]], dtype=np.float32)
        yield from _closed_batches(
            level,
            (float(vr[0]), float(vr[1])),
            [sp[2], sp[1], sp[0]],
            read_planes,
            shape,
            step,
            offset - spacing_xyz,
        )
        return
    stream = _native.NativeMeshStream(float(level), [sp[2], sp[1], sp[0]])
    for l0 in range(0, layers, step):
        l1 = min(l0 + step, layers)
        p0, p1 = max(l0 - 1, 0), min(l1 + 2, n0)  # one plane of halo for normals
        block = read_planes(p0, p1)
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


def isosurface(store: Any, level: float, **options: Any) -> Mesh:
    """The whole isosurface of :func:`iter_isosurface` (same options) as one welded mesh.

    With an index and no ``callback``, the batches are appended to one mesh natively as the
    query welds them (no list of batches, no concatenation: peak memory is the mesh plus a
    batch); otherwise the batches are concatenated.
    """
    if options.get("callback") is None:
        mesh = _indexed_mesh(store, level, **{k: v for k, v in options.items() if k != "callback"})
        if mesh is not None:
            return _drop_unreferenced(mesh)
    return _drop_unreferenced(concatenate(list(iter_isosurface(store, level, **options))))


def _indexed_mesh(
    store: Any,
    level: float,
    *,
    cut: dict[str, float] | None = None,
    index: Any = "auto",
    batch_planes: int = 32,
    fetch_depth: int = 2,
    batch_leaves: int = 2048,
    min_batch_leaves: int = 256,
    resolution: str = "full",
    closed: bool = False,
) -> Mesh | None:
    """The whole mesh of an index-driven query, or None when the query does not use an index
    (the caller then concatenates the plane batches). Same checks as :func:`iter_isosurface`."""
    _check_batching(batch_planes, fetch_depth, batch_leaves, min_batch_leaves)
    j, at, axes, idx, in_range = _plan_query(store, level, cut, index, resolution, closed)
    if idx is None:
        return None
    if not in_range:
        return Mesh()
    native_cut, spacing_xyz, origin_xyz = _native_cut(store, j, at, axes)
    (verts, normals, faces), stats = _native.cut_isosurface_mesh(
        store._native,
        idx._native,
        float(level),
        native_cut,
        spacing_xyz,
        origin_xyz,
        fetch_depth=int(fetch_depth),
        min_batch_leaves=int(min_batch_leaves),
        max_batch_leaves=int(batch_leaves),
    )
    store._last_query = dict(stats, index=idx.kind, index_value_range=idx.value_range)
    return Mesh(vertices=verts, faces=faces, normals=normals)
