"""The :class:`Store`: an open voxcast store and its queries.

A store is a plain Zarr v3 group. Depending on the layout it holds one array (``data``) or one
array per C-CODE component (``c000`` … ``c111``); the group attributes say how they interleave.
All reads go through the Rust planner: blocks needed → sorted in storage order → coalesced
positioned reads (several in flight, O_DIRECT where possible) → block cache → numpy array.

Copy rules: every query returns a new, C-contiguous numpy array that the caller owns; nothing is
a view into the cache.
"""

from __future__ import annotations

import json
import math
import numbers
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import _native
from ._units import check_count, parse_bytes
from .device import load_profile

if TYPE_CHECKING:
    from .index.store_index import Index
    from .mesh import Mesh, MeshBatch

RESOLUTIONS = ("full", "half")


@dataclass(frozen=True)
class IoStats:
    """I/O accounting of the last query (dissertation §3.2 measures).

    ``contiguity`` is the average number of blocks read sequentially over the blocks needed,
    i.e. ``1 / runs``; ``effectiveness`` is ``payload_bytes / bytes_read``;
    ``block_effectiveness`` is ``payload_bytes / block_bytes`` (what Tables 3.1/3.2 analyse).
    ``modelled_secs`` is the device model's estimate (bytes / bandwidth + requests / iops) and
    ``hdd_secs`` the dissertation's disk (8 ms per run + 50 MB/s). ``plan_secs`` is the part of
    ``elapsed_secs`` spent planning before the first read; ``per_array`` breaks bytes, requests,
    runs and chunks down by stored array (each component's contribution).
    """

    bytes_read: int
    requests: int
    runs: int
    payload_bytes: int
    block_bytes: int
    chunks: int
    cache_hits: int
    elapsed_secs: float
    plan_secs: float
    per_array: list[dict[str, Any]]
    modelled_secs: float | None
    hdd_secs: float
    contiguity: float
    effectiveness: float
    block_effectiveness: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _default_dims(ndim: int) -> tuple[str, ...]:
    if ndim == 3:
        return ("z", "y", "x")
    if ndim == 4:
        return ("t", "z", "y", "x")
    if ndim == 2:
        return ("y", "x")
    return tuple(f"d{i}" for i in range(ndim))


def axis_index(dims: Sequence[str], axis: str | int) -> int:
    """Position of ``axis`` among ``dims``: a name, an integer (negative allowed; also as a
    string such as ``"1"``, as the command line passes it, unless a dim has that name) or a
    role name (see :meth:`Store.axis_index`)."""
    ndim = len(dims)
    if isinstance(axis, str):
        if axis in dims:
            return list(dims).index(axis)
        if axis.strip().lstrip("+-").isdigit():
            return axis_index(dims, int(axis))
        roles = ("t", "z", "y", "x")[-ndim:] if ndim <= 4 else ()
        if axis in roles:
            j = roles.index(axis)
            if dims[j] not in ("t", "z", "y", "x"):
                return j
        raise ValueError(f"unknown axis {axis!r}: this store's axes are {list(dims)}")
    if isinstance(axis, numbers.Integral) and not isinstance(axis, bool):
        a = int(axis)
        if not -ndim <= a < ndim:
            raise ValueError(f"axis {a} does not exist: this store has {ndim} axes")
        return a % ndim
    raise TypeError(f"axis must be a name from {list(dims)} or an integer, got {axis!r}")


def _position(shape: Sequence[int], dims: Sequence[str], j: int, at: Any, name: str) -> float:
    """``at`` checked as a position on axis ``j`` (a finite number in its grid range)."""
    if isinstance(at, bool) or not isinstance(at, numbers.Real):
        raise TypeError(f"{name} must be a number, got {at!r}")
    n = shape[j]
    pos = float(at)
    if not math.isfinite(pos) or pos < 0 or pos > n - 1:
        raise IndexError(
            f"{name}={at} is outside axis {dims[j]!r}, whose grid values run 0..{n - 1}"
        )
    return pos


#: The half-resolution sub-lattice of an axis: samples 1, 3, 5, … (what every
#: ``resolution="half"`` reads: slices, renders, isosurfaces).
HALF = slice(1, None, 2)


def check_resolution(resolution: str) -> bool:
    """Whether ``resolution`` (one of :data:`RESOLUTIONS`, else ValueError) is ``"half"``."""
    if resolution not in RESOLUTIONS:
        raise ValueError(f"resolution must be one of {RESOLUTIONS}, got {resolution!r}")
    return resolution == "half"


def half_grid(
    shape: Sequence[int], spacing: Sequence[float], origin: Sequence[float]
) -> tuple[tuple[int, ...], tuple[float, ...], tuple[float, ...]]:
    """Where the half-resolution samples of a grid lie: their shape (samples 1, 3, 5, … of
    each axis: n // 2), spacing (doubled) and origin (one voxel in), in world units."""
    return (
        tuple(int(n) // 2 for n in shape),
        tuple(2.0 * float(s) for s in spacing),
        tuple(float(o) + float(s) for o, s in zip(origin, spacing, strict=True)),
    )


def world_to_grid(coordinate: float, origin: float, spacing: float) -> float:
    """The grid position (fractional index) of a world coordinate along an axis whose samples
    lie at ``origin + index × spacing``."""
    if not (math.isfinite(float(spacing)) and float(spacing) > 0):
        raise ValueError(
            f"the axis's spacing is {spacing}: world coordinates need a finite spacing > 0"
        )
    return (float(coordinate) - float(origin)) / float(spacing)


def section(
    read: Callable[[list[tuple[int, int, int]]], np.ndarray],
    shape: Sequence[int],
    dims: Sequence[str],
    dtype: np.dtype,
    j: int,
    at: float,
    *,
    resolution: str = "full",
    t: float | None = None,
) -> np.ndarray:
    """What :meth:`Store.slice` returns, for any field ``read`` gives hyperslabs of
    (``read(sel)``, ``sel`` one ``(start, stop, step)`` per axis): the slice ``axis j = at``,
    also at time ``t`` for 4-D fields, interpolated where positions are fractional."""
    ndim = len(shape)
    half = check_resolution(resolution)
    fixed = {j: _position(shape, dims, j, at, "at")}
    if t is not None:
        if ndim != 4:
            raise ValueError(f"t= applies to 4-D stores; this store is {ndim}-D")
        if j == 0:
            raise ValueError(
                f"t= fixes the time axis {dims[0]!r}, which is the sliced axis already; "
                "slice a spatial axis (e.g. axis='z') at time t"
            )
        fixed[0] = _position(shape, dims, 0, t, "t")
    sel: list[tuple[int, int, int]] = []
    for a, size in enumerate(shape):
        if a in fixed:
            lo = math.floor(fixed[a])
            sel.append((lo, lo + (1 if fixed[a] == lo else 2), 1))
        elif half:
            sel.append((HALF.start, size, HALF.step) if size > 1 else (0, size, 1))
        else:
            sel.append((0, size, 1))
    out = read(sel)
    if all(pos.is_integer() for pos in fixed.values()):
        # The fixed axes have length 1: dropping them is a free reshape, not a copy.
        return out.reshape(tuple(n for a, n in enumerate(out.shape) if a not in fixed))
    ftype = np.float64 if dtype == np.float64 else np.float32
    # Interpolate along the fixed axes from the last, so earlier axis numbers stay valid.
    for a in sorted(fixed, reverse=True):
        w = fixed[a] - math.floor(fixed[a])
        if w == 0.0:
            out = np.take(out, 0, axis=a)
            continue
        a0 = np.take(out, 0, axis=a).astype(ftype)
        a1 = np.take(out, 1, axis=a).astype(ftype)
        out = (1.0 - w) * a0 + w * a1
    return out.astype(ftype, copy=False)


class Store:
    """An open voxcast store. Create with :func:`voxcast.open` or :func:`voxcast.convert`.

    Thread-safe: queries may run concurrently (each ``last_io`` then belongs to whichever query
    finished last).
    """

    def __init__(self, native: Any, path: Path) -> None:
        self._handle: Any = native
        self.path = path
        self._meta: dict[str, Any] = json.loads(native.meta_json())
        self._arrays: list[dict[str, Any]] = json.loads(native.arrays_json())
        self._last_io: IoStats | None = None
        self._last_query: dict[str, Any] | None = None
        self._indexes: dict[str, tuple[Any, Index]] = {}

    # -- lifetime ----------------------------------------------------------------------------
    @property
    def _native(self) -> Any:
        if self._handle is None:
            raise ValueError(f"{self.path}: the store is closed")
        return self._handle

    def close(self) -> None:
        """Releases the store's files and caches (idempotent); queries afterwards raise
        ``ValueError``. Description properties (shape, dims, ...) stay readable. Indexes and
        renderers made from the store keep what they hold."""
        self._handle = None
        self._indexes.clear()

    @property
    def closed(self) -> bool:
        return self._handle is None

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- description -------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        """Field shape in numpy order."""
        return tuple(int(s) for s in self._meta["shape"])

    @property
    def ndim(self) -> int:
        return len(self._meta["shape"])

    @property
    def dims(self) -> tuple[str, ...]:
        """Axis names in numpy order, e.g. ``("t", "z", "y", "x")``."""
        return tuple(self._meta["dims"])

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(self._meta["dtype"])

    @property
    def io_backend(self) -> str:
        """How reads are issued: ``"io_uring"`` or ``"threads"`` (see :func:`open`)."""
        return str(self._native.io_backend())

    @property
    def layout(self) -> str:
        """Layout name, one of :data:`voxcast.LAYOUTS`."""
        return str(self._meta["layout"]["name"])

    @property
    def layout_params(self) -> dict[str, Any]:
        """The layout's parameters as stored (k, cell sizes, orders, device profile for tuned)."""
        return {k: v for k, v in self._meta["layout"].items() if k != "name"}

    @property
    def k(self) -> int | None:
        """The component parameter k, or None for single-array layouts."""
        k = self._meta["layout"].get("k")
        return int(k) if k is not None else None

    @property
    def spacing(self) -> tuple[float, ...]:
        return tuple(self._meta["spacing"])

    @property
    def origin(self) -> tuple[float, ...]:
        return tuple(self._meta["origin"])

    @property
    def value_range(self) -> tuple[float, float] | None:
        """(min, max) of the finite stored values (NaN and ±inf ignored); None if there are none."""
        r = self._meta.get("value_range")
        return None if r is None else (float(r[0]), float(r[1]))

    @property
    def attrs(self) -> dict[str, Any]:
        """The group's voxcast attributes (a copy)."""
        return json.loads(json.dumps(self._meta))

    @property
    def arrays(self) -> list[dict[str, Any]]:
        """The Zarr arrays of the store: name, shape, chunk, shards, order, component code."""
        return [dict(a) for a in self._arrays]

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape)) * self.dtype.itemsize

    def files(self) -> list[Path]:
        """Every shard file that exists (for cache control in benchmarks; a shard another
        writer left out, holding the fill value, has none)."""
        return [Path(p) for p in self._native.files()]

    def clear_cache(self) -> None:
        """Drops the block cache (the next query reads from storage)."""
        self._native.clear_cache()

    @property
    def cache_info(self) -> dict[str, int]:
        """Block cache ``entries``, ``bytes`` held and ``budget`` bytes."""
        n, b, budget = self._native.cache_usage()
        return {"entries": n, "bytes": b, "budget": budget}

    @property
    def last_io(self) -> IoStats | None:
        """Accounting of the last query (None before the first)."""
        return self._last_io

    def __repr__(self) -> str:
        dims = ", ".join(f"{d}={s}" for d, s in zip(self.dims, self.shape, strict=True))
        return f"<voxcast.Store {str(self.path)!r} ({dims}) {self.dtype} layout={self.layout}>"

    # -- queries -----------------------------------------------------------------------------
    def grid_position(self, axis: str | int, coordinate: float) -> float:
        """The grid position (fractional index, what :meth:`slice`, ``t=`` and ``cut=`` take) of
        a world coordinate on ``axis``: ``(coordinate − origin) / spacing``, e.g.
        ``store.slice("lat", store.grid_position("lat", 45.0))``."""
        j = self.axis_index(axis)
        return world_to_grid(coordinate, self.origin[j], self.spacing[j])

    def axis_index(self, axis: str | int) -> int:
        """Position of ``axis``: a name from :attr:`dims`, an integer (negative allowed), or a
        role name ``t``, ``z``, ``y``, ``x`` for the axes in (t, z, y, x) order (the last
        ``ndim`` of them), so ``"t"`` is a 4-D store's first axis whatever its source called
        it (``time``, ``Time``, ``step``). A role name stands in only for an axis whose own
        name is not a role name: in a store with axes ``(t, y, x)``, ``"z"`` is unknown."""
        return axis_index(self.dims, axis)

    def _read(self, sel: list[tuple[int, int, int]]) -> np.ndarray:
        out = self._native.read(sel)
        self._last_io = IoStats(**self._native.last_io())
        return out

    def slice(
        self, axis: str | int, at: float, *, resolution: str = "full", t: float | None = None
    ) -> np.ndarray:
        """The (n−1)-D slice ``axis = at``, remaining axes in store order.

        ``at`` on a grid value returns stored samples (fast when ``at ≡ 0 mod k`` in component
        layouts, correct for any). A fractional ``at`` linearly interpolates the two
        neighbouring slices (float32 output, float64 for float64 stores).

        ``t`` (4-D stores, with a spatial ``axis``) also fixes the time axis (the first), so the
        result is the 2-D section ``axis = at`` at time ``t``: a fractional ``t`` interpolates
        the two neighbouring time steps (bilinearly with a fractional ``at``). Only the time
        steps and planes the section needs are read.

        ``resolution="half"`` returns every other sample along each remaining axis: the
        sub-lattice of **odd** indices ``1, 3, 5, …`` (``field[at, 1::2, 1::2]`` for a z-slice).
        For ``k = 2`` and even ``at`` that is exactly the Type II component of ``axis``, read as
        one contiguous run; other layouts and positions return the same sub-lattice from the
        full data.
        """
        return section(
            self._read,
            self.shape,
            self.dims,
            self.dtype,
            self.axis_index(axis),
            at,
            resolution=resolution,
            t=t,
        )

    def __getitem__(self, key: Any) -> np.ndarray:
        """Numpy-style basic indexing: integers (negative allowed), slices with any step, and
        ``...``. Returns a new array, shaped as numpy would."""
        if not isinstance(key, tuple):
            key = (key,)
        if sum(k is Ellipsis for k in key) > 1:
            raise IndexError("an index can only have a single ellipsis ('...')")
        # `is`, not `in`: `in` compares with ==, which numpy index arrays answer elementwise.
        if any(k is Ellipsis for k in key):
            i = next(n for n, k in enumerate(key) if k is Ellipsis)
            fill = self.ndim - (len(key) - 1)
            key = key[:i] + (slice(None),) * fill + key[i + 1 :]
        if len(key) > self.ndim:
            raise IndexError(f"too many indices: the store has {self.ndim} axes")
        key = key + (slice(None),) * (self.ndim - len(key))
        sel: list[tuple[int, int, int]] = []
        drop: list[int] = []
        flip: list[int] = []
        for a, (k, n) in enumerate(zip(key, self.shape, strict=True)):
            if isinstance(k, numbers.Integral) and not isinstance(k, bool):
                i = int(k)
                if not -n <= i < n:
                    raise IndexError(
                        f"index {i} is out of bounds for axis {self.dims[a]!r} of size {n}"
                    )
                i %= n
                sel.append((i, i + 1, 1))
                drop.append(a)
            elif isinstance(k, slice):
                start, stop, step = k.indices(n)
                idx = range(start, stop, step)
                # One sample is read with step 1: a step beyond the axis (any |step| >= n)
                # would overflow the native selection's 64-bit positions.
                if len(idx) == 0:
                    sel.append((0, 0, 1))
                elif len(idx) == 1:
                    sel.append((idx[0], idx[0] + 1, 1))
                elif step > 0:
                    sel.append((idx[0], idx[-1] + 1, step))
                else:
                    sel.append((idx[-1], idx[0] + 1, -step))
                    flip.append(a)
            elif k is None:
                raise TypeError("np.newaxis is not supported in store indexing; index the result")
            else:
                what = (
                    f"an index array ({type(k).__name__})"
                    if isinstance(k, (np.ndarray, list))
                    else repr(k)
                )
                raise TypeError(
                    f"unsupported index {what} for axis {self.dims[a]!r}: use integers, slices "
                    "or ... (index the result for fancy indexing)"
                )
        out = self._read(sel)
        if flip:
            out = np.ascontiguousarray(np.flip(out, axis=tuple(flip)))
        if drop:
            out = out.reshape([s for a, s in enumerate(out.shape) if a not in drop])
        return out

    def read(self) -> np.ndarray:
        """The whole field (beware of its size: see :attr:`nbytes`)."""
        return self[...]

    def iter_isosurface(
        self,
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
        """The isosurface ``field == level`` of a 3-D store, or of a 4-D store's cut such as
        ``{"t": 12.5}`` or ``{"y": 300}``, in batches, through the store's index when it has
        one (see :func:`voxcast.iso.iter_isosurface`; ``resolution="half"`` extracts it from
        every other sample, ``closed=True`` closes it at the volume's boundary, both without
        an index)."""
        from .iso import iter_isosurface

        return iter_isosurface(
            self,
            level,
            cut=cut,
            index=index,
            batch_planes=batch_planes,
            fetch_depth=fetch_depth,
            batch_leaves=batch_leaves,
            min_batch_leaves=min_batch_leaves,
            callback=callback,
            resolution=resolution,
            closed=closed,
        )

    def isosurface(
        self,
        level: float,
        *,
        cut: dict[str, float] | None = None,
        index: Any = "auto",
        fetch_depth: int = 2,
        batch_leaves: int = 2048,
        min_batch_leaves: int = 256,
        resolution: str = "full",
        closed: bool = False,
    ) -> Mesh:
        """The whole isosurface as one welded mesh (see :meth:`iter_isosurface`). Through an
        index, welding appends each batch to the one mesh (memory: the mesh, not the mesh plus
        its batches); without one, the plane batches are concatenated."""
        from .iso import isosurface

        return isosurface(
            self,
            level,
            cut=cut,
            index=index,
            fetch_depth=fetch_depth,
            batch_leaves=batch_leaves,
            min_batch_leaves=min_batch_leaves,
            resolution=resolution,
            closed=closed,
        )

    @property
    def last_query(self) -> dict[str, Any] | None:
        """Counters of the last isosurface query: ``index`` (kind or None; without one,
        ``resolution``: ``"full"`` or ``"half"``, and ``closed``: True for a closed surface),
        and with an index ``index_value_range`` (the range it trusted, :attr:`Index.value_range`),
        ``visited_nodes``, ``active_leaves``, ``batches``, ``bytes_read``, ``requests``,
        ``block_bytes``, ``payload_bytes``, ``cache_hits``, ``traversal_secs``, ``io_secs``,
        ``mesh_secs``, ``total_secs``, ``vertices``, ``faces``, ``seam_vertices`` (vertices
        welded across leaves) and ``seam_peak_entries`` (the most of those held at once: welding
        keeps a vertex only until the last leaf sharing its edge is triangulated)."""
        return self._last_query

    def build_index(
        self,
        kind: str = "ia",
        *,
        leaf: int | None = None,
        max_steps: int = 64,
        memory: int | str = "512M",
        progress: bool | None = None,
        entropy: dict[str, Any] | None = None,
    ) -> Index:
        """Builds and saves the isosurface index ``kind`` (``"ia"``, ``"2n"`` or ``"tbon"``)
        inside the store; see :mod:`voxcast.index.store_index`."""
        from .index.store_index import build_index

        ix = build_index(
            self,
            kind,
            leaf=leaf,
            max_steps=max_steps,
            memory=memory,
            progress=progress,
            entropy=entropy,
        )
        st = ix.path.stat()
        self._indexes[kind] = ((st.st_mtime_ns, st.st_size, st.st_ino), ix)
        return ix

    def index(self, kind: str = "ia") -> Index:
        """The saved index ``kind`` (FileNotFoundError if none; stale or corrupted → error).
        Loaded once and kept while its file is unchanged (queries reuse it)."""
        from .index.store_index import check_kind, load_index

        check_kind(kind)
        path = self._index_path(kind)
        try:
            st = path.stat()
            stamp = (st.st_mtime_ns, st.st_size, st.st_ino)
        except FileNotFoundError:
            self._indexes.pop(kind, None)
            stamp = None
        cached = self._indexes.get(kind)
        if cached is not None and cached[0] == stamp:
            return cached[1]
        ix = load_index(self, kind)
        if stamp is not None:
            self._indexes[kind] = (stamp, ix)
        return ix

    @property
    def indexes(self) -> list[str]:
        """Kinds of the indexes saved in this store."""
        from .index.store_index import KINDS

        return [k for k in KINDS if self._index_path(k).is_file()]

    def _index_path(self, kind: str) -> Path:
        return self.path / "index" / f"{kind}.vxi"


def open(
    path: str | os.PathLike[str],
    *,
    cache_bytes: int | str = "256M",
    direct: bool = True,
    queue_depth: int = 32,
    max_gap: int | str = "64K",
    max_read: int | str = "1M",
    profile: dict[str, Any] | None = None,
    io: str = "auto",
) -> Store:
    """Opens a voxcast store.

    ``cache_bytes`` is the block cache budget (0 disables it); ``direct`` uses O_DIRECT reads
    where the filesystem allows (no page cache, no readahead); ``queue_depth`` reads are kept in
    flight; byte ranges closer than ``max_gap`` merge into one read, reads are split at
    ``max_read``. ``profile`` is the device model for :attr:`IoStats.modelled_secs` (default:
    the calibrated profile, see :mod:`voxcast.device`). ``io`` picks how reads are issued:
    ``"io_uring"`` (one ring, a whole read plan submitted from one thread: far less CPU per
    read), ``"threads"`` (``queue_depth`` threads, one ``pread`` each) or ``"auto"`` (io_uring
    where the kernel allows it); :attr:`Store.io_backend` says which is in use.
    """
    if io not in ("auto", "threads", "io_uring"):
        raise ValueError(f"io must be 'auto', 'threads' or 'io_uring', got {io!r}")
    p = Path(path).expanduser()
    from .sources import zarr_node_kind

    if zarr_node_kind(p) == "zarr":
        # Plain Zarr (an array or a group without voxcast's attributes): say what to do.
        raise _native.StoreFormatError(
            f"{p}: a Zarr store, but not a voxcast store; convert it first "
            f"(voxcast.convert({str(p)!r}, 'out.zarr') or `voxcast convert {p} out.zarr`)"
        )
    native = _native.NativeStore(
        p,
        cache_bytes=0 if cache_bytes in (0, "0") else parse_bytes(cache_bytes, "cache_bytes"),
        direct=bool(direct),
        queue_depth=check_count(queue_depth, "queue_depth", 1),
        max_gap=0 if max_gap in (0, "0") else parse_bytes(max_gap, "max_gap"),
        max_read=parse_bytes(max_read, "max_read"),
        profile_json=json.dumps(profile if profile is not None else load_profile()),
        io=io,
    )
    return Store(native, p)


__all__ = ["RESOLUTIONS", "IoStats", "Store", "_default_dims", "open"]
