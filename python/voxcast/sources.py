"""Uniform, lazy, box-by-box readers for the inputs of a voxcast conversion.

voxcast converts a 3-D or 4-D scalar field, possibly larger than RAM, into its own store
by reading the input one box at a time.  :func:`open_source` turns anything voxcast can
convert -- a file path or an in-memory / lazy array object -- into a :class:`Source`,
whose :meth:`Source.read` returns exactly one box as a NumPy array.

Axis order
----------
Every source is presented in **NumPy C order**: the *last* axis is the fastest-varying one
(``x``), the first is the slowest (``z`` for 3-D, ``t`` for 4-D).  Formats whose native
index order is the other way round are transposed *logically* (no data are moved until a
box is read):

* NIfTI arrays are indexed ``(i, j, k[, t])`` with ``i`` fastest; they are presented with
  shape ``(k, j, i)`` / ``(t, k, j, i)`` and dims ``("z", "y", "x")`` /
  ``("t", "z", "y", "x")``.
* NRRD lists its fastest axis first; the axes are reversed in the same way.
* Raw files with ``order="F"`` have the *first* axis of ``shape`` fastest in the file; they
  are presented with NumPy shape equal to ``shape`` (a transposed memory map).

``spacing`` and ``origin`` always follow the presented (NumPy) axis order.

World frame
-----------
voxcast grids are axis-aligned with positive steps: sample ``[.., z, y, x]`` lies at
``origin + (x, y, z) * spacing``. Files whose header places the voxel axes otherwise are
presented in their world frame, logically (a box is read from the matching file box, then
reversed / transposed):

* NIfTI affines, NRRD ``space directions`` and DICOM image planes that reverse a voxel axis
  (radiological LAS, LPS) or permute the axes (sagittal or coronal acquisitions): each spatial
  axis is presented along its world axis (NIfTI: RAS+; NRRD: the header's ``space``; DICOM:
  the patient's LPS), increasing, with the
  origin at its smallest coordinate -- the grid nibabel's ``as_closest_canonical`` gives.
  The source's name says what was reoriented (``voxcast info`` shows it).
* xarray / NetCDF axes with evenly spaced *descending* coordinates (latitude 90 to -90) are
  presented ascending, their origin the smallest value.
* An oblique affine (voxel axes rotated against the world axes, as scanners often tilt
  slices) is placed along the closest world axes like ``as_closest_canonical``, from the world
  position of the voxel it presents first (the file's last along each reversed axis), with a
  warning giving the angle: the rotation itself is dropped.

Copy rules
----------
Opening a source reads only metadata (headers, chunk indices), except where noted: gzip /
bzip2 / ASCII encoded NRRD files are decoded whole into memory when opened.
:meth:`Source.read` loads only the requested box plus what the format forces on it: whole
compressed chunks (Zarr, HDF5), whole TIFF strips/tiles or pages, or, for gzip-compressed
NIfTI, sequential decompression of the stream up to the box.  The returned array is always
a new, writeable, C-contiguous array of exactly :attr:`Source.dtype` in native byte order;
it never aliases the source (in-memory NumPy inputs are copied box by box).

Supported sample types are ``uint8``, ``uint16``, ``int16``, ``float32`` and ``float64``
(any byte order on disk); anything else raises :class:`TypeError`. NIfTI images scaled by
``scl_slope`` / ``scl_inter`` read as ``float64`` where the file holds 32/64-bit integers or
``float64`` (``float32`` cannot hold their scaled values exactly), else as ``float32``.

Data that a reader library cannot decode (truncated or corrupt files) raise :class:`OSError`
naming the source, the library's error chained; inconsistent headers raise ValueError.
"""

from __future__ import annotations

import abc
import importlib
import math
import mmap as mmap_module
import numbers
import os
import re
import sys
import threading
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import ModuleType, TracebackType
from typing import Any

import numpy as np

__all__ = [
    "EXACT_INT_LIMIT",
    "PROMOTED_DTYPES",
    "SUPPORTED_DTYPES",
    "ArraySource",
    "Box",
    "Source",
    "iter_boxes",
    "open_source",
]

#: The sample types a :class:`Source` may have (native byte order).
SUPPORTED_DTYPES: tuple[np.dtype, ...] = tuple(
    np.dtype(t) for t in ("uint8", "uint16", "int16", "float32", "float64")
)

#: File sample types read through a wider supported type, each value unchanged: booleans as
#: 0/1 ``uint8``, ``int8`` as ``int16``, ``float16`` as ``float32``, and 32/64-bit integers
#: (label volumes) as ``float64``, exact below 2**53 in magnitude (every read checks it and
#: raises ValueError naming the value and where it is). :func:`voxcast.convert` narrows the
#: wide integers again to the smallest of uint8/uint16/int16 that holds their range.
PROMOTED_DTYPES: dict[np.dtype, np.dtype] = {
    np.dtype(a): np.dtype(b)
    for a, b in (
        ("bool", "uint8"),
        ("int8", "int16"),
        ("float16", "float32"),
        ("uint32", "float64"),
        ("int32", "float64"),
        ("uint64", "float64"),
        ("int64", "float64"),
    )
}

#: Integers read as float64 are exact while their magnitude stays below this.
EXACT_INT_LIMIT = 2**53

Box = tuple[slice, ...]

_RAW_SUFFIXES = (".raw", ".bin", ".dat", ".img")
_NIFTI_SUFFIXES = (".nii", ".nii.gz", ".hdr")
_NRRD_SUFFIXES = (".nrrd", ".nhdr")
_HDF5_SUFFIXES = (".h5", ".hdf5", ".he5", ".hdf")
_NETCDF_SUFFIXES = (".nc", ".nc4", ".cdf", ".netcdf")
_TIFF_SUFFIXES = (".tif", ".tiff")
_ZARR_MARKERS = ("zarr.json", ".zarray", ".zgroup")


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def _import(module: str, package: str, what: str) -> ModuleType:
    """Import an optional dependency, with an error message naming the pip package."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(
            f"reading {what} needs the optional package '{package}' (pip install {package})"
        ) from exc


def _supported_list() -> str:
    return ", ".join(str(d) for d in (*SUPPORTED_DTYPES, *PROMOTED_DTYPES))


def _native_dtype(dtype: Any, name: str) -> np.dtype:
    """``dtype`` in native byte order, or TypeError naming ``name``."""
    try:
        dt = np.dtype(dtype)
    except TypeError as exc:
        raise TypeError(
            f"{name}: unsupported dtype {dtype!r}; supported: {_supported_list()}"
        ) from exc
    return dt.newbyteorder("=") if dt.byteorder not in ("=", "|") else dt


def _check_dtype(dtype: Any, name: str) -> np.dtype:
    """The supported dtype samples of ``dtype`` are read as (itself, or its entry in
    :data:`PROMOTED_DTYPES`), or TypeError naming ``name``."""
    native = _native_dtype(dtype, name)
    for ok in SUPPORTED_DTYPES:
        if native == ok:
            return ok
    promoted = PROMOTED_DTYPES.get(native)
    if promoted is not None and native.fields is None:
        return promoted
    raise TypeError(f"{name}: unsupported dtype {native}; supported: {_supported_list()}")


def _wide_int(dtype: np.dtype) -> bool:
    return dtype.kind in "iu" and dtype.itemsize >= 4


def _check_exact(out: np.ndarray, box: Box, name: str) -> None:
    """Raise ValueError if a value of ``out`` (read from 32/64-bit integers) is too large for
    float64 to hold exactly."""
    lo, hi = out.min(), out.max()
    if hi < EXACT_INT_LIMIT and lo > -EXACT_INT_LIMIT:
        return
    first = int(np.argmax((out >= EXACT_INT_LIMIT) | (out <= -EXACT_INT_LIMIT)))
    at = tuple(
        int(i) + s.start for i, s in zip(np.unravel_index(first, out.shape), box, strict=True)
    )
    value = int(out.flat[first])
    raise ValueError(
        f"{name}: the integer {value} at index {at} is 2**53 or more in magnitude, beyond the "
        "range where float64 (the type 32/64-bit integers are read as) holds every integer"
    )


def _as_shape(shape: Any, name: str) -> tuple[int, ...]:
    error = ValueError(f"{name}: shape must be a sequence of integers, got {shape!r}")
    try:
        values = list(shape)
    except TypeError as exc:
        raise error from exc
    # int() would truncate 3.5 to 3 (a wrong grid, read silently): integral values only.
    if not all(
        not isinstance(n, bool)
        and (
            isinstance(n, numbers.Integral)
            or (isinstance(n, numbers.Real) and float(n).is_integer())
        )
        for n in values
    ):
        raise error
    out = tuple(int(n) for n in values)
    if any(n < 0 for n in out):
        raise ValueError(f"{name}: invalid shape {shape!r}")
    return out


def _damaged(name: str, exc: BaseException) -> OSError:
    """The error for data that a reader library cannot decode (``raise ... from exc``)."""
    detail = " ".join(str(exc).split()) or "no details"
    kind = type(exc).__qualname__
    if type(exc).__module__ != "builtins":
        kind = f"{type(exc).__module__}.{kind}"
    return OSError(
        f"{name}: its data cannot be read (damaged or truncated file?): {kind}: {detail}"
    )


def _floats(values: Sequence[Any] | None) -> tuple[float, ...] | None:
    if values is None:
        return None
    return tuple(float(v) for v in values)


def _positive_or_one(values: Sequence[Any], name: str) -> tuple[float, ...]:
    """Step lengths (absolute values) with NaN, zero or infinite ones replaced by 1.0 (unknown
    spacing), with a warning naming ``name``; a ``None`` entry (an axis the header gives no
    step for, e.g. an NRRD ``none`` direction) becomes 1.0 without one."""
    import warnings

    out: list[float] = []
    bad: list[str] = []
    for v in values:
        if v is None:
            out.append(1.0)
            continue
        f = abs(float(v))
        if math.isfinite(f) and f > 0:
            out.append(f)
        else:
            out.append(1.0)
            bad.append(str(float(v)))
    if bad:
        warnings.warn(
            f"{name}: the header's voxel spacing has unusable steps ({', '.join(bad)}: not "
            "finite and positive); voxcast reads those axes with spacing 1.0 (unknown)",
            stacklevel=3,
        )
    return tuple(out)


class _WorldFrame:
    """How to present a grid whose voxel axes are aligned with world axes, some reversed or
    permuted, so that every spatial axis runs along +world: presented axis ``p`` (NumPy order)
    reads inner axis ``perm[p]``, reversed where ``flip[p]``; ``spacing`` / ``origin`` are the
    presented axes' (``None`` for a non-spatial axis: the caller's value stays)."""

    def __init__(
        self,
        perm: tuple[int, ...],
        flip: tuple[bool, ...],
        spacing: tuple[float | None, ...],
        origin: tuple[float | None, ...],
        world_axes: tuple[int | None, ...],
    ) -> None:
        self.perm, self.flip, self.spacing, self.origin = perm, flip, spacing, origin
        #: Per presented axis, the world axis (0 = first world axis) it runs along.
        self.world_axes = world_axes
        #: What :meth:`describe` says instead (frames not made from a direction matrix).
        self.note: str | None = None
        #: Largest angle between a voxel axis and the world axis it is placed along (degrees).
        self.obliquity_deg = 0.0

    @property
    def is_identity(self) -> bool:
        return self.perm == tuple(range(len(self.perm))) and not any(self.flip)

    def describe(self) -> str:
        """e.g. ``"voxel axes reoriented to the world axes: x reversed"``."""
        if self.note is not None:
            return self.note
        names = "xyz"
        parts = []
        nd = len(self.perm)
        if self.perm != tuple(range(nd)):
            order = ", ".join(
                f"{names[w]}=axis {nd - 1 - self.perm[p]}"
                for p, w in sorted(
                    ((p, w) for p, w in enumerate(self.world_axes) if w is not None),
                    key=lambda pw: pw[1],
                )
            )
            parts.append(f"axes permuted ({order}, fastest first)")
        flipped = [
            names[w] for p, w in enumerate(self.world_axes) if w is not None and self.flip[p]
        ]
        if flipped:
            parts.append(f"{', '.join(sorted(flipped))} reversed")
        return "voxel axes reoriented to the world axes: " + "; ".join(parts)


def _world_frame(
    directions: np.ndarray, world_origin: Sequence[float] | np.ndarray, sizes: Sequence[int]
) -> _WorldFrame | None:
    """The presentation of a grid with world steps ``directions[a]`` along voxel axis ``a``
    (fastest axis first, as NIfTI and NRRD list them; a row of NaN for a non-spatial axis) and
    ``sizes`` samples per axis, that makes every spatial axis run along +world in world-axis
    order (first world axis fastest, so it becomes the last NumPy axis, ``x``).

    Non-spatial axes keep their places; spatial axes trade places among themselves. A slightly
    rotated grid (scanners often tilt the slices a few degrees) is placed along the closest
    world axes, as nibabel's ``as_closest_canonical`` orders it, with the step lengths as
    spacing; :attr:`_WorldFrame.obliquity_deg` says how far off it was (the rotation itself
    cannot be kept: voxcast grids are axis-aligned). Returns ``None`` when two voxel axes are
    closest to the same world axis or a step is zero (a degenerate grid).
    """
    rows = np.asarray(directions, dtype=np.float64)
    nd = len(sizes)
    spatial = [a for a in range(nd) if a < len(rows) and np.all(np.isfinite(rows[a]))]
    world_of: dict[int, int] = {}
    steps: dict[int, float] = {}
    obliquity = 0.0
    for a in spatial:
        norm = float(np.linalg.norm(rows[a]))
        if norm == 0.0:
            return None
        b = int(np.argmax(np.abs(rows[a])))
        world_of[a] = b
        steps[a] = math.copysign(norm, rows[a][b])
        cos = min(1.0, abs(float(rows[a][b])) / norm)
        obliquity = max(obliquity, math.degrees(math.acos(cos)))
    if len(set(world_of.values())) != len(world_of):
        return None
    # The first presented voxel is the last one along every reversed axis: its position, by
    # the full step vectors (an oblique reversed axis moves it along other world axes too), is
    # the corner every presented axis starts from, as in nibabel's as_closest_canonical.
    corner = np.array(world_origin, dtype=np.float64)
    for a in spatial:
        if steps[a] < 0:
            corner = corner + (sizes[a] - 1) * rows[a]
    # Spatial positions (fastest first) filled in world-axis order.
    by_world = sorted(spatial, key=lambda a: world_of[a])
    src_of = list(range(nd))  # fastest-first position q reads voxel axis src_of[q]
    for q, a in zip(spatial, by_world, strict=True):
        src_of[q] = a
    flip_ff: list[bool] = []
    spacing_ff: list[float | None] = []
    origin_ff: list[float | None] = []
    world_ff: list[int | None] = []
    for q in range(nd):
        a = src_of[q]
        if a in world_of:
            b = world_of[a]
            step = steps[a]
            flip_ff.append(step < 0)
            spacing_ff.append(abs(step))
            origin_ff.append(float(corner[b]))
            world_ff.append(b)
        else:
            flip_ff.append(False)
            spacing_ff.append(None)
            origin_ff.append(None)
            world_ff.append(None)
    # To NumPy order: position q fastest-first is NumPy axis nd - 1 - q.
    frame = _WorldFrame(
        perm=tuple(nd - 1 - src_of[nd - 1 - p] for p in range(nd)),
        flip=tuple(flip_ff[::-1]),
        spacing=tuple(spacing_ff[::-1]),
        origin=tuple(origin_ff[::-1]),
        world_axes=tuple(world_ff[::-1]),
    )
    frame.obliquity_deg = obliquity
    return frame


def _natural_key(name: str) -> list[Any]:
    """Sort key that orders ``z2`` before ``z10``."""
    return [
        (0, int(t), "") if t.isdigit() else (1, 0, t.lower()) for t in re.split(r"(\d+)", name) if t
    ]


def iter_boxes(shape: Sequence[int], box_shape: Sequence[int | None]) -> Iterator[Box]:
    """Yield the boxes of at most ``box_shape`` that tile ``shape``, in C order.

    The last axis varies fastest.  Boxes at the upper edges are clipped to ``shape``.  A
    ``None`` entry in ``box_shape`` means "the whole axis".  A shape with a zero extent
    yields nothing.

    >>> [tuple((s.start, s.stop) for s in b) for b in iter_boxes((3, 4), (2, 3))]
    [((0, 2), (0, 3)), ((0, 2), (3, 4)), ((2, 3), (0, 3)), ((2, 3), (3, 4))]
    """
    shp = tuple(int(n) for n in shape)
    if len(box_shape) != len(shp):
        raise ValueError(
            f"box_shape {tuple(box_shape)!r} has {len(box_shape)} axes but shape {shp!r} "
            f"has {len(shp)}"
        )
    if any(n < 0 for n in shp):
        raise ValueError(f"invalid shape {shp!r}")
    steps = []
    for n, b in zip(shp, box_shape, strict=True):
        step = max(n, 1) if b is None else int(b)
        if step < 1:
            raise ValueError(f"box_shape entries must be >= 1, got {tuple(box_shape)!r}")
        steps.append(step)
    if any(n == 0 for n in shp):
        return
    counts = [-(-n // s) for n, s in zip(shp, steps, strict=True)]
    for index in np.ndindex(*counts):
        yield tuple(
            slice(i * s, min((i + 1) * s, n)) for i, s, n in zip(index, steps, shp, strict=True)
        )


# --------------------------------------------------------------------------------------
# the base class
# --------------------------------------------------------------------------------------


class Source(abc.ABC):
    """A read-only, box-addressable N-D array (usually 3-D ``(z, y, x)`` or 4-D
    ``(t, z, y, x)``).

    Attributes
    ----------
    shape:
        Extents in NumPy (C) axis order; the last axis is the fastest-varying one.
    dtype:
        The sample type of every array :meth:`read` returns: one of
        :data:`SUPPORTED_DTYPES`, native byte order.
    file_dtype:
        The type the samples have in the source, native byte order: :attr:`dtype`, or a
        key of :data:`PROMOTED_DTYPES` whose values read as :attr:`dtype` unchanged.
    dims:
        Axis names when the format knows them (xarray / NetCDF dims, Zarr v3
        ``dimension_names``, ``("z", "y", "x")`` for NIfTI and NRRD), else ``None``.
    spacing:
        Voxel spacing per axis (NumPy order) when the format records it, else ``None``.
    origin:
        Coordinate of the first voxel per axis (NumPy order) when known, else ``None``.
    name:
        Human-readable description used in error messages, e.g.
        ``"NIfTI file /a/b.nii.gz"``.

    Subclasses implement :meth:`_read`; :meth:`read` validates the box and normalises the
    result (exact dtype, native byte order, C-contiguous, owning its memory).
    """

    shape: tuple[int, ...]
    dtype: np.dtype
    dims: tuple[str, ...] | None
    spacing: tuple[float, ...] | None
    origin: tuple[float, ...] | None
    name: str

    def __init__(
        self,
        shape: Sequence[int],
        dtype: Any,
        *,
        name: str,
        dims: Sequence[str] | None = None,
        spacing: Sequence[float] | None = None,
        origin: Sequence[float] | None = None,
    ) -> None:
        self.name = name
        self.shape = _as_shape(shape, name)
        self.dtype = _check_dtype(dtype, name)
        self.file_dtype = _native_dtype(dtype, name)
        self.dims = None if dims is None else tuple(str(d) for d in dims)
        self.spacing = _floats(spacing)
        self.origin = _floats(origin)
        for label, value in (
            ("dims", self.dims),
            ("spacing", self.spacing),
            ("origin", self.origin),
        ):
            if value is not None and len(value) != len(self.shape):
                raise ValueError(
                    f"{name}: {label} {value!r} does not match the {len(self.shape)} axes of "
                    f"shape {self.shape!r}"
                )
        self._closed = False

    # -- derived properties -----------------------------------------------------------

    @property
    def ndim(self) -> int:
        """Number of axes."""
        return len(self.shape)

    @property
    def size(self) -> int:
        """Number of samples."""
        return math.prod(self.shape)

    @property
    def nbytes(self) -> int:
        """Size of the whole field in bytes (as :attr:`dtype`)."""
        return self.size * self.dtype.itemsize

    @property
    def full_box(self) -> Box:
        """The box covering the whole field."""
        return tuple(slice(0, n) for n in self.shape)

    # -- reading -----------------------------------------------------------------------

    def _normalize_box(self, box: Sequence[slice] | None) -> Box:
        if box is None:
            return self.full_box
        if isinstance(box, slice):
            box = (box,)
        box = tuple(box)
        if len(box) != self.ndim:
            raise ValueError(
                f"{self.name}: box has {len(box)} axes but the source has shape {self.shape!r}"
            )
        out = []
        for axis, (s, n) in enumerate(zip(box, self.shape, strict=True)):
            if not isinstance(s, slice):
                raise TypeError(
                    f"{self.name}: box entries must be slices, got {s!r} on axis {axis}"
                )
            if s.step not in (None, 1):
                raise ValueError(
                    f"{self.name}: box slices must have step 1, got {s!r} on axis {axis}"
                )
            start = 0 if s.start is None else int(s.start)
            stop = n if s.stop is None else int(s.stop)
            if not 0 <= start <= stop <= n:
                raise ValueError(
                    f"{self.name}: box {s!r} on axis {axis} is outside 0..{n} "
                    f"(need 0 <= start <= stop <= {n})"
                )
            out.append(slice(start, stop))
        return tuple(out)

    def read(self, box: Sequence[slice] | None = None) -> np.ndarray:
        """Read one box.

        ``box`` holds one ``slice(start, stop)`` per axis (step ``None`` or 1, ``None``
        bounds mean the axis ends, ``0 <= start <= stop <= shape``); ``None`` reads the
        whole field (all of it is then loaded into memory).  Returns a new C-contiguous
        array of :attr:`dtype` with shape ``stop - start`` per axis.  Only the box (plus the
        format's inherent granularity) is read from the underlying storage.
        """
        if self._closed:
            raise ValueError(f"{self.name}: read from a closed source")
        nbox = self._normalize_box(box)
        expected = tuple(s.stop - s.start for s in nbox)
        if 0 in expected:
            return np.empty(expected, dtype=self.dtype)
        out = np.asarray(self._read(nbox))
        if out.shape != expected:
            raise RuntimeError(
                f"{self.name}: internal error, read {nbox!r} gave shape {out.shape}, "
                f"expected {expected}"
            )
        if _wide_int(self.file_dtype):
            _check_exact(out, nbox, self.name)
        if (
            out.dtype != self.dtype
            or not out.flags.c_contiguous
            or not out.flags.writeable
            or out.base is not None
        ):
            out = np.array(out, dtype=self.dtype, order="C")
        return out

    @abc.abstractmethod
    def _read(self, box: Box) -> np.ndarray:
        """Return the samples in ``box`` (validated, non-empty) as any array-like."""

    # -- lifetime ----------------------------------------------------------------------

    def close(self) -> None:
        """Release files held by the source.  Idempotent; reads afterwards fail."""
        self._closed = True

    def __enter__(self) -> Source:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        extra = ""
        if self.dims is not None:
            extra += f", dims={self.dims}"
        if self.spacing is not None:
            extra += f", spacing={self.spacing}"
        return f"<{type(self).__name__} {self.name}: shape={self.shape}, dtype={self.dtype}{extra}>"


class _Reoriented(Source):
    """``inner`` with its axes permuted and reversed by a :class:`_WorldFrame` (logically:
    a box is read from the matching inner box, then reversed and transposed)."""

    def __init__(
        self,
        inner: Source,
        frame: _WorldFrame,
        *,
        spacing: Sequence[float] | None,
        origin: Sequence[float] | None,
        dims: Sequence[str] | None,
    ) -> None:
        shape = tuple(inner.shape[i] for i in frame.perm)
        super().__init__(
            shape,
            inner.dtype,
            name=f"{inner.name} ({frame.describe()})",
            dims=dims,
            spacing=spacing,
            origin=origin,
        )
        self._inner = inner
        self._frame = frame

    def _read(self, box: Box) -> np.ndarray:
        perm, flip = self._frame.perm, self._frame.flip
        inner_box: list[slice] = [slice(0, 0)] * len(perm)
        for p, sl in enumerate(box):
            i = perm[p]
            n = self._inner.shape[i]
            inner_box[i] = slice(n - sl.stop, n - sl.start) if flip[p] else sl
        out = self._inner.read(tuple(inner_box))
        out = np.transpose(out, perm)
        return out[tuple(slice(None, None, -1) if f else slice(None) for f in flip)]

    def close(self) -> None:
        self._inner.close()
        super().close()


def _placement(
    directions: np.ndarray,
    world_origin: Sequence[float] | np.ndarray,
    shape: Sequence[int],
    spacing: Sequence[float] | None,
    origin: Sequence[float] | None,
    name: str,
) -> tuple[_WorldFrame | None, tuple[float, ...] | None, tuple[float, ...] | None]:
    """Where a header's direction matrix (rows fastest axis first) puts a grid presented in
    NumPy order with ``shape`` (the file's axes reversed): the frame that makes every spatial
    axis run along +world (``None`` when no reordering is needed) and the presented spacing and
    origin (spatial axes from the matrix, other axes from ``spacing`` / ``origin``). An oblique
    matrix warns (it is placed along the closest world axes); a degenerate one warns and keeps
    the voxel axes, ``spacing`` and no origin (voxcast grids are axis-aligned)."""
    import warnings

    nd = len(shape)
    frame = _world_frame(directions, world_origin, tuple(shape)[::-1])
    if frame is None:
        warnings.warn(
            f"{name}: the header's voxel axes are degenerate (two along one world axis, or a "
            "zero step); voxcast keeps the voxel axes with their spacing and no origin",
            stacklevel=4,
        )
        return None, None if spacing is None else _positive_or_one(spacing, name), None
    if frame.obliquity_deg > 0.01:
        warnings.warn(
            f"{name}: the voxel axes are up to {frame.obliquity_deg:.2f}° off the world axes "
            "(an oblique grid); voxcast places them along the closest world axes from the "
            "first presented voxel's position and drops the rotation (resample the file first "
            "where world positions must be exact)",
            stacklevel=4,
        )
    sp = list(spacing) if spacing is not None else [1.0] * nd
    org = [0.0] * nd
    unplaced: list[str] = []
    for p in range(nd):
        fs, fo = frame.spacing[p], frame.origin[p]
        if fs is not None and fo is not None:
            sp[p] = fs
            if math.isfinite(fo):
                org[p] = fo
            else:
                unplaced.append("xyz"[frame.world_axes[p] or 0])
        elif origin is not None:
            org[p] = float(origin[p])
    if unplaced:
        warnings.warn(
            f"{name}: the header's origin is not finite along {', '.join(sorted(unplaced))}; "
            "voxcast places the grid at 0 there",
            stacklevel=4,
        )
    return (None if frame.is_identity else frame), _positive_or_one(sp, name), tuple(org)


def _oriented(
    source: Source,
    frame: _WorldFrame | None,
    *,
    dims: Sequence[str] | None,
    spacing: Sequence[float] | None,
    origin: Sequence[float] | None,
) -> Source:
    """``source`` presented in ``frame`` with the presented axes' ``dims``, ``spacing`` and
    ``origin``; without a frame, ``source`` itself (built with that geometry)."""
    if frame is None:
        return source
    return _Reoriented(source, frame, dims=dims, spacing=spacing, origin=origin)


def _geometry_unless(frame: _WorldFrame | None, geometry: dict[str, Any]) -> dict[str, Any]:
    """The constructor geometry of a source that ``frame`` may wrap: its own when no frame
    applies, none when the wrapper presents it."""
    return geometry if frame is None else {}


# --------------------------------------------------------------------------------------
# concrete sources
# --------------------------------------------------------------------------------------


class ArraySource(Source):
    """A source over any object with ``shape``, ``dtype`` and NumPy-style slicing that
    returns NumPy arrays: ndarray / memmap, Zarr array, h5py dataset, tifffile Zarr store.

    Only ``array[box]`` is evaluated per read; for lazy arrays that is all that gets
    loaded.  ``closer`` (if given) is called by :meth:`close` to release owned files.
    """

    def __init__(
        self,
        array: Any,
        *,
        name: str,
        dims: Sequence[str] | None = None,
        spacing: Sequence[float] | None = None,
        origin: Sequence[float] | None = None,
        dtype: Any = None,
        closer: Any = None,
    ) -> None:
        super().__init__(
            tuple(array.shape),
            array.dtype if dtype is None else dtype,
            name=name,
            dims=dims,
            spacing=spacing,
            origin=origin,
        )
        self._array = array
        self._closer = closer

    def _read(self, box: Box) -> np.ndarray:
        try:
            return np.asarray(self._array[box])
        except MemoryError:
            raise
        except Exception as exc:  # codecs raise what they like (RuntimeError, ValueError...)
            raise _damaged(self.name, exc) from exc

    def close(self) -> None:
        if not self._closed and self._closer is not None:
            self._closer()
        self._array = None
        super().close()


class _DaskSource(Source):
    """A dask array; ``read`` computes ``array[box]`` only."""

    def __init__(self, array: Any, *, name: str) -> None:
        if any(isinstance(n, float) and math.isnan(n) for n in array.shape):
            raise ValueError(f"{name}: dask array has unknown chunk sizes (shape {array.shape})")
        super().__init__(array.shape, array.dtype, name=name)
        self._array = array

    def _read(self, box: Box) -> np.ndarray:
        return np.asarray(self._array[box].compute())


def _xarray_geometry(
    da: Any,
) -> tuple[tuple[float, ...] | None, tuple[float, ...] | None, tuple[bool, ...]]:
    """Spacing/origin from evenly spaced 1-D numeric coordinates of a DataArray, and which
    axes have descending coordinates (presented reversed, so that the origin is their
    smallest value and samples run along +coordinate, like every voxcast axis).

    Axes without such a coordinate get spacing 1.0 and origin 0.0; if no axis has one,
    both are ``None``.
    """
    spacing: list[float] = []
    origin: list[float] = []
    descending: list[bool] = []
    found = False
    for dim in da.dims:
        step, first, down = 1.0, 0.0, False
        coord = da.coords[dim] if dim in da.coords else None
        if coord is not None and coord.ndim == 1 and np.issubdtype(coord.dtype, np.number):
            values = np.asarray(coord.values, dtype=np.float64)
            if values.size == 1 and math.isfinite(values[0]):
                first, found = float(values[0]), True
            elif values.size >= 2 and np.all(np.isfinite(values)):
                diffs = np.diff(values)
                mean = float(values[-1] - values[0]) / (values.size - 1)
                # Coordinates stored in float32 (as NetCDF files often do) are each rounded
                # to an ulp of their magnitude, so their steps vary by about one such ulp
                # (16: margin); below half a step the test still implies monotonic values.
                eps = float(np.finfo(coord.dtype).eps) if coord.dtype.kind == "f" else 0.0
                tol = 1e-6 * abs(mean) + 16 * eps * float(np.max(np.abs(values)))
                if mean != 0 and tol < 0.5 * abs(mean) and np.all(np.abs(diffs - mean) <= tol):
                    down = mean < 0
                    step, found = abs(mean), True
                    first = float(values[-1] if down else values[0])
        spacing.append(step)
        origin.append(first)
        descending.append(down)
    if not found:
        return None, None, tuple(descending)
    return tuple(spacing), tuple(origin), tuple(descending)


class _XarraySource(Source):
    """An xarray DataArray (in memory, dask-backed or lazily backed by a file).

    ``read`` evaluates ``data_array.variable[box]`` only.  ``owner`` (an opened Dataset)
    is closed by :meth:`close`.
    """

    def __init__(self, da: Any, *, name: str, owner: Any = None, **geometry: Any) -> None:
        super().__init__(da.shape, da.dtype, name=name, **geometry)
        self._da = da
        self._owner = owner

    def _read(self, box: Box) -> np.ndarray:
        return np.asarray(self._da.variable[box].values)

    @classmethod
    def open(cls, da: Any, *, name: str, owner: Any = None) -> Source:
        """The DataArray with its coordinates' geometry, descending axes reversed."""
        spacing, origin, descending = _xarray_geometry(da)
        dims = [str(d) for d in da.dims]
        frame = None
        if any(descending):
            nd = len(da.shape)
            frame = _WorldFrame(
                perm=tuple(range(nd)),
                flip=descending,
                spacing=(None,) * nd,
                origin=(None,) * nd,
                world_axes=(None,) * nd,
            )
            down = ", ".join(d for d, f in zip(dims, descending, strict=True) if f)
            frame.note = f"descending coordinates presented ascending: {down}"
        geometry: dict[str, Any] = {"dims": dims, "spacing": spacing, "origin": origin}
        inner = cls(da, name=name, owner=owner, **_geometry_unless(frame, geometry))
        return _oriented(inner, frame, **geometry)

    def close(self) -> None:
        if not self._closed and self._owner is not None:
            self._owner.close()
        self._da = None
        super().close()


class _NiftiSource(Source):
    """A NIfTI-1/2 (or Analyze) image read through nibabel's lazy ``dataobj`` proxy.

    The NIfTI index order ``(i, j, k[, t])`` is reversed: the source has shape
    ``(k, j, i)`` / ``(t, k, j, i)``.  ``read`` slices the proxy (only the box is read
    from an uncompressed file; a ``.nii.gz`` stream is decompressed sequentially up to
    the box) and transposes.  When ``scl_slope``/``scl_inter`` are not the identity, the
    proxy returns scaled values (float64), read as ``float64`` where the file holds 32/64-bit
    integers or float64 (float32 cannot hold their scaled values exactly), else as ``float32``.
    """

    def __init__(self, path: str) -> None:
        nib = _import("nibabel", "nibabel", "NIfTI files")
        name = f"NIfTI file {path}"
        try:
            img = nib.load(path)
        except Exception as exc:
            raise ValueError(f"{name}: cannot be read by nibabel: {exc}") from exc
        proxy = img.dataobj
        raw = np.dtype(img.get_data_dtype())
        slope = getattr(proxy, "slope", 1.0)
        inter = getattr(proxy, "inter", 0.0)
        scaled = not (
            (slope is None or float(slope) == 1.0) and (inter is None or float(inter) == 0.0)
        )
        if raw.fields is not None:
            raise TypeError(
                f"{name}: unsupported dtype {raw} (structured/RGB); supported: {_supported_list()}"
            )
        if scaled:
            # float32's 24-bit significand holds every scaled 8/16-bit integer or float32
            # value to its own precision, not those of 32/64-bit integers or float64.
            wide = (raw.kind in "iu" and raw.itemsize >= 4) or (
                raw.kind == "f" and raw.itemsize > 4
            )
            dtype = np.dtype(np.float64 if wide else np.float32)
        else:
            dtype = raw
        nshape = tuple(int(n) for n in img.shape)
        ndim = len(nshape)
        # Checked where used: the affine gives the spatial steps (`_placement`).
        zooms = tuple(float(z) for z in img.header.get_zooms()[:ndim])
        dims: tuple[str, ...] | None = {3: ("z", "y", "x"), 4: ("t", "z", "y", "x")}.get(ndim)
        spacing: tuple[float, ...] | None = zooms[::-1]
        origin: tuple[float, ...] | None = None
        #: How the voxel axes are presented in the affine's world (RAS+) axes; None: as stored.
        self.frame: _WorldFrame | None = None
        affine = img.affine
        if affine is not None and ndim >= 3:
            # Rows: the world step along voxel axis i, j, k (then non-spatial axes).
            rows = np.full((ndim, 3), np.nan)
            rows[:3] = np.asarray(affine, dtype=np.float64)[:3, :3].T
            self.frame, spacing, origin = _placement(
                rows, np.asarray(affine)[:3, 3], nshape[::-1], spacing, None, name
            )
        else:
            spacing = _positive_or_one(zooms[::-1], name)
        self.geometry: dict[str, Any] = {"dims": dims, "spacing": spacing, "origin": origin}
        super().__init__(
            nshape[::-1], dtype, name=name, **_geometry_unless(self.frame, self.geometry)
        )
        self._img = img
        self._proxy = proxy

    def _read(self, box: Box) -> np.ndarray:
        try:
            return np.asarray(self._proxy[box[::-1]]).T
        except (OSError, EOFError, ValueError, zlib.error) as exc:  # short or corrupt data
            raise _damaged(self.name, exc) from exc

    def close(self) -> None:
        self._img = None
        self._proxy = None
        super().close()


class _TiffZarrSource(Source):
    """One TIFF image series read lazily through tifffile's Zarr store (strip/tile
    granularity).  A single 2-D page is presented with a leading axis of length 1."""

    def __init__(self, path: str, tif: Any, series: Any) -> None:
        zarr = _import("zarr", "zarr", "TIFF files lazily")
        store = series.aszarr(level=0)
        arr = zarr.open_array(store, mode="r")
        shape = tuple(arr.shape)
        self._expand = len(shape) == 2
        super().__init__(
            (1, *shape) if self._expand else shape,
            arr.dtype,
            name=f"TIFF file {path}",
            spacing=None if self._expand else _tiff_spacing(tif, series, len(shape)),
            dims=None if self._expand else _tiff_dims(series, f"TIFF file {path}"),
        )
        self._tif = tif
        self._store = store
        self._arr = arr

    def _read(self, box: Box) -> np.ndarray:
        try:
            if self._expand:
                return np.asarray(self._arr[box[1:]])[None]
            return np.asarray(self._arr[box])
        except MemoryError:
            raise
        except Exception as exc:  # tifffile / codec errors on short or corrupt strips
            raise _damaged(self.name, exc) from exc

    def close(self) -> None:
        if not self._closed:
            self._store.close()
            self._tif.close()
        super().close()


class _PagesSource(Source):
    """A stack of 2-D images (the series of one TIFF file, one TIFF file per slice of a
    directory, a DICOM series); slice ``i`` along axis 0 is what ``loaders[i]()`` returns.
    ``read`` decodes only the images in the box's axis-0 range, each one whole."""

    def __init__(
        self,
        name: str,
        shape: tuple[int, ...],
        dtype: np.dtype,
        loaders: list[Any],
        closer: Any,
        spacing: tuple[float, ...] | None = None,
        *,
        dims: Sequence[str] | None = None,
        origin: tuple[float, ...] | None = None,
    ) -> None:
        super().__init__(shape, dtype, name=name, spacing=spacing, dims=dims, origin=origin)
        self._loaders = loaders
        self._closer = closer
        self._lock = threading.Lock()

    def _read(self, box: Box) -> np.ndarray:
        out = np.empty(tuple(s.stop - s.start for s in box), dtype=self.dtype)
        for i, z in enumerate(range(box[0].start, box[0].stop)):
            with self._lock:
                page = np.asarray(self._loaders[z]())
            out[i] = page[box[1:]]
        return out

    def close(self) -> None:
        if not self._closed and self._closer is not None:
            self._closer()
        self._loaders = []
        super().close()


# --------------------------------------------------------------------------------------
# format openers
# --------------------------------------------------------------------------------------


def _open_npy(path: str) -> Source:
    name = f"NumPy file {path}"
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except ValueError as exc:
        raise TypeError(f"{name}: cannot be memory-mapped ({exc})") from exc
    return _NpySource(arr, name=name)


class _NpySource(ArraySource):
    """A memory-mapped ``.npy`` file. Each box read drops the mapping's pages from the process
    (they stay in the page cache): else a conversion's resident size grows to the whole file,
    which schedulers and RSS-based limits count although the kernel could reclaim it."""

    def _read(self, box: Box) -> np.ndarray:
        # Copied out first (the copy `read` would make), so dropping the pages costs no re-read.
        out = np.array(super()._read(box), dtype=self.dtype, order="C")
        mm = getattr(self._array, "_mmap", None)
        if mm is not None and hasattr(mmap_module, "MADV_DONTNEED"):
            try:
                mm.madvise(mmap_module.MADV_DONTNEED)
            except (OSError, ValueError):
                pass  # advice only
        return out


def _open_raw(path: str, shape: Any, dtype: Any, order: str, offset: int) -> Source:
    name = f"raw file {path}"
    if shape is None or dtype is None:
        raise ValueError(
            f"raw file {path} needs shape= and dtype= (`voxcast convert`: --shape and --dtype)"
        )
    shp = _as_shape(shape, name)
    if not shp or any(n < 1 for n in shp):
        raise ValueError(f"{name}: every extent of shape must be >= 1, got {shp!r}")
    try:
        file_dtype = np.dtype(dtype)
    except TypeError as exc:
        raise TypeError(
            f"{name}: unsupported dtype {dtype!r}; supported: {_supported_list()}"
        ) from exc
    _check_dtype(file_dtype, name)
    order_u = str(order).upper()
    if order_u not in ("C", "F"):
        raise ValueError(f"{name}: order must be 'C' or 'F', got {order!r}")
    offset = int(offset)
    if offset < 0:
        raise ValueError(f"{name}: offset must be >= 0, got {offset}")
    expected = offset + math.prod(shp) * file_dtype.itemsize
    actual = os.path.getsize(path)
    if actual != expected:
        raise ValueError(
            f"{name}: expected {expected} bytes ({offset} header bytes + {shp} x "
            f"{file_dtype.itemsize}-byte {file_dtype}) but the file has {actual} bytes"
        )
    if order_u == "C":
        mm = np.memmap(path, dtype=file_dtype, mode="r", offset=offset, shape=shp)
    else:
        mm = np.memmap(path, dtype=file_dtype, mode="r", offset=offset, shape=shp[::-1]).T
    return ArraySource(mm, name=name)


_NRRD_TYPES: dict[str, str] = {}
for _names, _np in (
    (("signed char", "int8", "int8_t"), "i1"),
    (("uchar", "unsigned char", "uint8", "uint8_t"), "u1"),
    (("short", "short int", "signed short", "signed short int", "int16", "int16_t"), "i2"),
    (("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"), "u2"),
    (("int", "signed int", "int32", "int32_t"), "i4"),
    (("uint", "unsigned int", "uint32", "uint32_t"), "u4"),
    (
        (
            "longlong",
            "long long",
            "long long int",
            "signed long long",
            "signed long long int",
            "int64",
            "int64_t",
        ),
        "i8",
    ),
    (("ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t"), "u8"),
    (("float",), "f4"),
    (("double",), "f8"),
):
    for _n in _names:
        _NRRD_TYPES[_n] = _np


def _nrrd_dims4(header: dict[str, Any]) -> tuple[str, ...] | None:
    """Default names (fastest axis first) for the axes of a 4-D NRRD: ``x, y, z, t`` when the
    first three are spatial; when three others are (a DWI's fastest ``list`` axis, by its
    ``kinds`` or its ``none`` direction), those get ``x, y, z`` in order and the fourth ``t``
    (kind ``time``) or ``c``; ``None`` otherwise."""
    kinds = header.get("kinds")
    directions = header.get("space directions")
    if kinds is not None and len(kinds) == 4:
        kind = [str(k).strip().lower() for k in kinds]
        spatial = [k in ("domain", "space") for k in kind]
    elif kinds is None and directions is not None and len(directions) == 4:
        kind = [""] * 4
        spatial = [bool(np.all(np.isfinite(np.asarray(r, dtype=np.float64)))) for r in directions]
    else:
        old = kinds is None or all(str(k).lower() in ("domain", "space") for k in kinds[:3])
        return ("x", "y", "z", "t") if old else None
    if all(spatial[:3]):
        return ("x", "y", "z", "t")
    if sum(spatial) != 3:
        return None
    names = iter("xyz")
    return tuple(
        next(names) if s else ("t" if k == "time" else "c")
        for s, k in zip(spatial, kind, strict=True)
    )


def _nrrd_geometry(
    header: dict[str, Any], sizes: Sequence[int], name: str
) -> tuple[
    _WorldFrame | None,
    tuple[str, ...] | None,
    tuple[float, ...] | None,
    tuple[float, ...] | None,
]:
    """The world frame (see :func:`_placement`) and the presented (NumPy order) dims, spacing
    and origin of an NRRD header (which lists the fastest axis first)."""
    ndim = len(sizes)
    dims: tuple[str, ...] | None = None
    labels = header.get("labels")
    labelled = labels is not None and len(labels) == ndim and all(str(x).strip() for x in labels)
    if labelled and labels is not None:
        dims = tuple(str(x) for x in labels)
    elif ndim == 3:
        dims = ("x", "y", "z")
    elif ndim == 4:
        dims = _nrrd_dims4(header)
    spacing: tuple[float, ...] | None = None
    origin: tuple[float, ...] | None = None
    directions = header.get("space directions")
    if header.get("spacings") is not None:
        spacing = _positive_or_one(list(header["spacings"]), name)
    elif directions is not None:
        dirs = np.asarray(directions, dtype=np.float64)
        # A "none" direction (all NaN) is a non-spatial axis: no step, and no warning.
        norms = [
            None
            if np.all(np.isnan(row))
            else float(np.linalg.norm(row))
            if np.all(np.isfinite(row))
            else math.nan
            for row in dirs
        ]
        spacing = _positive_or_one(norms, name)
    if header.get("axis mins") is not None and (
        directions is None or header.get("space origin") is None
    ):
        mins = [float(v) for v in header["axis mins"]]
        if not all(math.isfinite(v) for v in mins):
            import warnings

            warnings.warn(
                f"{name}: the header's axis mins {mins} are not all finite; voxcast places "
                "those axes at 0",
                stacklevel=3,
            )
        origin = tuple(v if math.isfinite(v) else 0.0 for v in mins)
    for v in (spacing, origin):
        if v is not None and len(v) != ndim:
            spacing = origin = None

    def rev(v: Sequence[Any] | None) -> tuple[Any, ...] | None:
        return None if v is None else tuple(v)[::-1]

    dims_np, spacing_np, origin_np = rev(dims), rev(spacing), rev(origin)
    frame: _WorldFrame | None = None
    if directions is not None and header.get("space origin") is not None:
        rows = np.asarray(directions, dtype=np.float64)
        space_origin = np.asarray(header["space origin"], dtype=np.float64)
        if rows.ndim == 2 and len(rows) == ndim and rows.shape[1] == len(space_origin):
            frame, spacing_np, origin_np = _placement(
                rows, space_origin, tuple(sizes)[::-1], spacing_np, None, name
            )
            if frame is not None and labelled and dims_np is not None:
                # The file's labels name its axes: they move with them (default names name
                # positions, which now are the world's axes).
                dims_np = tuple(dims_np[i] for i in frame.perm)
    return frame, dims_np, spacing_np, origin_np


#: The NRRD encodings pynrrd decodes (not ``hex``).
_NRRD_ENCODINGS = ("raw", "gzip", "gz", "bzip2", "bz2", "ascii", "text", "txt")


def _nrrd_sizes(header: dict[str, Any], name: str) -> list[int]:
    """The header's ``sizes`` (fastest first), checked: one positive integer per dimension."""
    if header.get("sizes") is None:
        raise ValueError(f"{name}: the NRRD header has no 'sizes' field")
    try:
        sizes = [int(n) for n in header["sizes"]]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: invalid NRRD sizes {header['sizes']!r}") from exc
    if not sizes or any(n < 1 for n in sizes):
        raise ValueError(f"{name}: NRRD sizes {sizes} must be positive integers")
    dimension = header.get("dimension")
    if dimension is not None and int(dimension) != len(sizes):
        raise ValueError(
            f"{name}: the NRRD header says dimension {dimension} but lists {len(sizes)} sizes"
        )
    return sizes


def _open_nrrd(path: str) -> Source:
    nrrd = _import("nrrd", "pynrrd", "NRRD files")
    name = f"NRRD file {path}"
    with open(path, "rb") as fh:
        try:
            header = nrrd.read_header(fh)
        except Exception as exc:
            raise ValueError(f"{name}: invalid NRRD header: {exc}") from exc
        header_end = fh.tell()
        sizes = _nrrd_sizes(header, name)
        type_name = str(header.get("type", "")).strip().lower()
        if type_name not in _NRRD_TYPES:
            raise TypeError(
                f"{name}: unsupported NRRD type {type_name!r}; supported: {_supported_list()}"
            )
        file_dtype = np.dtype(_NRRD_TYPES[type_name])
        encoding = str(header.get("encoding", "")).strip().lower()
        if file_dtype.itemsize > 1 and encoding not in ("ascii", "text", "txt"):
            endian = str(header.get("endian", "")).strip().lower()
            if endian not in ("little", "big"):
                raise ValueError(f"{name}: multi-byte data need an 'endian' field")
            file_dtype = file_dtype.newbyteorder("<" if endian == "little" else ">")
        _check_dtype(file_dtype, name)
        frame, dims, spacing, origin = _nrrd_geometry(header, sizes, name)
        geometry: dict[str, Any] = {"dims": dims, "spacing": spacing, "origin": origin}
        shape = tuple(sizes[::-1])

        if encoding not in _NRRD_ENCODINGS:
            raise ValueError(
                f"{name}: unsupported NRRD encoding {encoding or '(none)'} (supported: "
                f"{', '.join(_NRRD_ENCODINGS)})"
            )
        if encoding != "raw":
            try:
                data = nrrd.read(path, index_order="C")[0]
            except MemoryError:
                raise
            except Exception as exc:  # NRRDError, zlib.error, EOFError, OSError, ValueError
                raise _damaged(name, exc) from exc
            arr = ArraySource(
                np.ascontiguousarray(data), name=name, **_geometry_unless(frame, geometry)
            )
            return _oriented(arr, frame, **geometry)

        data_file = header.get("data file", header.get("datafile"))
        line_skip = int(header.get("line skip", header.get("lineskip", 0)))
        byte_skip = int(header.get("byte skip", header.get("byteskip", 0)))
        nbytes = math.prod(sizes) * file_dtype.itemsize
        if data_file is None:
            data_path = path
            fh.seek(header_end)
            for _ in range(line_skip):
                fh.readline()
            start = fh.tell()
        else:
            data_file = str(data_file).strip()
            if data_file.upper().startswith("LIST") or " " in data_file:
                raise ValueError(f"{name}: multi-file NRRD data ({data_file!r}) are not supported")
            data_path = (
                data_file
                if os.path.isabs(data_file)
                else os.path.join(os.path.dirname(path), data_file)
            )
            if not os.path.exists(data_path):
                raise FileNotFoundError(f"{name}: data file {data_path} does not exist")
            start = 0
            if line_skip:
                with open(data_path, "rb") as dfh:
                    for _ in range(line_skip):
                        dfh.readline()
                    start = dfh.tell()
    size = os.path.getsize(data_path)
    if byte_skip == -1:
        start = size - nbytes
    elif byte_skip >= 0:
        start += byte_skip
    else:
        raise ValueError(f"{name}: invalid byte skip {byte_skip}")
    if start < 0 or start + nbytes > size:
        raise ValueError(
            f"{name}: data file {data_path} has {size} bytes, expected at least "
            f"{max(start, 0) + nbytes} ({nbytes} data bytes at offset {max(start, 0)})"
        )
    mm = np.memmap(data_path, dtype=file_dtype, mode="r", offset=start, shape=shape)
    return _oriented(
        ArraySource(mm, name=name, **_geometry_unless(frame, geometry)), frame, **geometry
    )


def _hdf5_datasets(h5py: ModuleType, group: Any) -> list[tuple[str, Any]]:
    found: list[tuple[str, Any]] = []

    def visit(name: str, obj: Any) -> None:
        # A null dataspace (h5py.Empty: an attribute-like placeholder) has no shape: no volume.
        if isinstance(obj, h5py.Dataset) and obj.shape is not None:
            found.append(("/" + name, obj))

    group.visititems(visit)
    return found


def _describe(items: list[tuple[str, Any]]) -> str:
    shown = [f"{n} {tuple(a.shape)}" for n, a in items[:20]]
    more = f" ... ({len(items) - 20} more)" if len(items) > 20 else ""
    return ", ".join(shown) + more if shown else "none"


def _pick(items: list[tuple[str, Any]], what: str, name: str, param: str) -> tuple[str, Any]:
    if len(items) == 1:
        return items[0]
    multi = [(n, a) for n, a in items if len(a.shape) >= 2]
    if len(multi) == 1:
        return multi[0]
    raise ValueError(
        f"{name} holds {len(items)} {what}s; choose one with {param}= "
        f"(available: {_describe(items)})"
    )


def _h5_dims(ds: Any) -> tuple[str, ...] | None:
    try:
        labels = [str(d.label) for d in ds.dims]
    except Exception:
        return None
    return tuple(labels) if labels and all(labels) else None


#: Array attributes that record voxel spacing / origin (NumPy axis order), as microscopy and
#: simulation tools write them (``element_size_um``: ilastik, vigra, Fiji's HDF5 plugin).
_SPACING_ATTRS = ("element_size_um", "spacing", "voxel_size")
_ORIGIN_ATTRS = ("origin", "offset")


def _attr_geometry(
    attrs: Any, ndim: int
) -> tuple[tuple[float, ...] | None, tuple[float, ...] | None]:
    """Spacing and origin from an HDF5 dataset's or Zarr array's attributes: the first of
    :data:`_SPACING_ATTRS` / :data:`_ORIGIN_ATTRS` holding ``ndim`` numbers, or 3 for the
    spatial axes of a 4-D array (its first axis then gets spacing 1 and origin 0). Values
    that are not positive and finite (spacing) or finite (origin) are ignored."""

    def numbers(keys: tuple[str, ...]) -> tuple[float, ...] | None:
        for k in keys:
            try:
                v = np.asarray(attrs[k], dtype=np.float64).ravel()
            except (KeyError, TypeError, ValueError):
                continue
            if len(v) == ndim or (ndim == 4 and len(v) == 3):
                return tuple(float(x) for x in v)
        return None

    spacing, origin = numbers(_SPACING_ATTRS), numbers(_ORIGIN_ATTRS)
    if ndim == 4:
        spacing = None if spacing is None else (1.0,) * (4 - len(spacing)) + spacing
        origin = None if origin is None else (0.0,) * (4 - len(origin)) + origin
    return _usable_geometry(spacing, origin, ndim)


def _usable_geometry(
    spacing: tuple[float, ...] | None, origin: tuple[float, ...] | None, ndim: int
) -> tuple[tuple[float, ...] | None, tuple[float, ...] | None]:
    """Recorded spacing and origin where they fit an ``ndim``-axis array (one value per axis;
    positive finite steps, a finite origin), else ``None``: metadata, not a reason to fail."""
    if spacing is not None and (
        len(spacing) != ndim or not all(math.isfinite(v) and v > 0 for v in spacing)
    ):
        spacing = None
    if origin is not None and (len(origin) != ndim or not all(math.isfinite(v) for v in origin)):
        origin = None
    return spacing, origin


def _open_hdf5_group(obj: Any, dataset: str | None, name: str, closer: Any) -> Source:
    h5py = _import("h5py", "h5py", "HDF5 files")
    try:
        if isinstance(obj, h5py.Dataset):
            ds, ds_name = obj, obj.name
        elif dataset is not None:
            target = obj.get(dataset)
            if not isinstance(target, h5py.Dataset):
                what = "is not a dataset" if target is not None else "does not exist"
                raise ValueError(
                    f"{name}: {dataset!r} {what} (available: {_describe(_hdf5_datasets(h5py, obj))})"
                )
            ds, ds_name = target, dataset
        else:
            ds_name, ds = _pick(_hdf5_datasets(h5py, obj), "dataset", name, "dataset")
        if ds.shape is None:
            raise ValueError(
                f"{name}: dataset {ds_name} holds no data (a null dataspace, h5py.Empty) "
                f"(available: {_describe(_hdf5_datasets(h5py, ds.file))})"
            )
        spacing, origin = _attr_geometry(ds.attrs, ds.ndim)
        return ArraySource(
            ds,
            name=f"{name} dataset {ds_name}",
            dims=_h5_dims(ds),
            spacing=spacing,
            origin=origin,
            closer=closer,
        )
    except BaseException:
        if closer is not None:
            closer()
        raise


def _open_hdf5(path: str, dataset: str | None) -> Source:
    h5py = _import("h5py", "h5py", "HDF5 files")
    name = f"HDF5 file {path}"
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"{name}: cannot be opened by h5py: {exc}") from exc
    return _open_hdf5_group(f, dataset, name, f.close)


def _open_zarr_object(obj: Any, dataset: str | None, name: str) -> Source:
    zarr = _import("zarr", "zarr", "Zarr arrays")
    if isinstance(obj, zarr.Group):
        arrays = [(k, v) for k, v in obj.members(max_depth=None) if isinstance(v, zarr.Array)]
        if dataset is not None:
            try:
                target = obj[dataset.strip("/")]
            except KeyError:
                target = None
            if not isinstance(target, zarr.Array):
                what = "is not an array" if target is not None else "does not exist"
                raise ValueError(f"{name}: {dataset!r} {what} (available: {_describe(arrays)})")
            key, arr = dataset.strip("/"), target
        else:
            ome = _ome_level0(obj, name)
            if ome is not None:
                key, scale, translation = ome
                arr = obj[key]
                name = f"{name} (OME-Zarr) array {key}"
                return _with_attr_geometry(arr, name, scale, translation)
            key, arr = _pick(arrays, "array", f"{name} (a group)", "dataset")
        name = f"{name} array {key}"
    else:
        arr = obj
    return _with_attr_geometry(arr, name, *_attr_geometry(arr.attrs, arr.ndim))


def _ome_level0(
    group: Any, name: str
) -> tuple[str, tuple[float, ...] | None, tuple[float, ...] | None] | None:
    """An OME-Zarr (NGFF 0.4 or 0.5) image group's full-resolution array: its path and the
    scale and translation (NumPy axis order) of its coordinate transformations followed by the
    multiscale's own (NGFF: those apply after the level's); ``None`` for other groups.
    Transformations that are not lists of scale / translation / identity entries with one
    finite number per axis warn (naming ``name``) and are ignored: spacing and origin unknown."""
    import warnings

    attrs = dict(group.attrs)
    ome = attrs.get("ome")
    ms = attrs.get("multiscales") or (ome.get("multiscales") if isinstance(ome, dict) else None)
    if not ms:
        return None
    try:
        multiscale = ms[0]
        level = multiscale["datasets"][0]
        key = str(level["path"])
        if key not in group:
            return None
        ndim = int(group[key].ndim)
    except (TypeError, KeyError, IndexError, AttributeError):
        return None
    scale = [1.0] * ndim
    translation = [0.0] * ndim
    seen: set[str] = set()
    where = ""
    try:
        for whose, items in (
            ("the level's", level.get("coordinateTransformations")),
            ("the multiscale's", multiscale.get("coordinateTransformations")),
        ):
            where = whose
            if items is None:
                continue
            if not isinstance(items, list):
                raise ValueError(f"not a list: {items!r}")
            for t in items:
                kind = t.get("type") if isinstance(t, dict) else None
                if kind == "identity":
                    continue
                if kind not in ("scale", "translation"):
                    raise ValueError(f"unsupported entry {t!r}")
                values = t.get(kind)
                if (
                    not isinstance(values, list)
                    or len(values) != ndim
                    or not all(
                        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                        for v in values
                    )
                ):
                    raise ValueError(f"{kind} {values!r} is not {ndim} finite numbers")
                seen.add(kind)
                # x -> scale * x then + translation: a later scale scales both.
                if kind == "scale":
                    scale = [a * float(v) for a, v in zip(scale, values, strict=True)]
                    translation = [a * float(v) for a, v in zip(translation, values, strict=True)]
                else:
                    translation = [a + float(v) for a, v in zip(translation, values, strict=True)]
    except ValueError as exc:
        warnings.warn(
            f"{name}: ignoring the OME-Zarr coordinateTransformations ({where}: {exc}); the "
            "spacing and origin are unknown",
            stacklevel=4,
        )
        return key, None, None
    return (
        key,
        tuple(scale) if "scale" in seen else None,
        tuple(translation) if "translation" in seen else None,
    )


def _with_attr_geometry(
    arr: Any, name: str, spacing: tuple[float, ...] | None, origin: tuple[float, ...] | None
) -> Source:
    """A Zarr array source with its dimension names and the given geometry where it fits the
    array (:func:`_usable_geometry`)."""
    spacing, origin = _usable_geometry(spacing, origin, arr.ndim)
    dims = None
    names = getattr(getattr(arr, "metadata", None), "dimension_names", None)
    if names is not None and len(names) == arr.ndim and all(n is not None for n in names):
        dims = tuple(str(n) for n in names)
    return ArraySource(arr, name=name, dims=dims, spacing=spacing, origin=origin)


def _open_zarr(path: str, dataset: str | None) -> Source:
    zarr = _import("zarr", "zarr", "Zarr stores")
    name = f"Zarr store {path}"
    try:
        obj = zarr.open(store=path, mode="r")
    except Exception as exc:
        raise ValueError(f"{name}: cannot be opened by zarr: {exc}") from exc
    return _open_zarr_object(obj, dataset, name)


def _select_variable(ds: Any, variable: str | None, name: str) -> tuple[str, Any]:
    if variable is not None:
        if variable not in ds.variables:
            raise ValueError(
                f"{name}: no variable {variable!r} (available: {', '.join(map(str, ds.data_vars))})"
            )
        return variable, ds[variable]
    candidates = [(str(k), v) for k, v in ds.data_vars.items() if v.ndim >= 2]
    if len(candidates) != 1:
        listing = ", ".join(f"{k} {v.dims}" for k, v in ds.data_vars.items()) or "none"
        raise ValueError(
            f"{name} has {len(candidates)} data variables with 2 or more dims; choose one "
            f"with variable= (available: {listing})"
        )
    return candidates[0]


def _open_netcdf(path: str, variable: str | None) -> Source:
    xr = _import("xarray", "xarray", "NetCDF files")
    name = f"NetCDF file {path}"
    errors: list[str] = []
    ds = None
    for engine in ("h5netcdf", "netcdf4", "scipy"):
        try:
            ds = xr.open_dataset(path, engine=engine, chunks=None, cache=False)
            break
        except Exception as exc:  # engine missing or unable to read this flavour
            errors.append(f"{engine}: {type(exc).__name__}: {exc}")
    if ds is None:
        raise ValueError(
            f"{name}: no xarray engine could open it (install h5netcdf or netCDF4); "
            + "; ".join(errors)
        )
    try:
        var, da = _select_variable(ds, variable, name)
        return _XarraySource.open(da, name=f"{name} variable {var}", owner=ds)
    except BaseException:
        ds.close()
        raise


def _tiff_spacing(tif: Any, series: Any, ndim: int) -> tuple[float, ...] | None:
    """Voxel spacing (NumPy order, ``ndim`` axes) that an OME-TIFF (``PhysicalSize*``) or an
    ImageJ TIFF (``spacing`` for z, the x/y resolution tags in its unit) records for its image
    series, axes named by the series (``ZYX``, ``TZYX``...); ``None`` when the file does not
    record a z step (x/y alone would leave the grid's proportions unknown) or the axes are
    not those."""
    axes = str(getattr(series, "axes", "")).upper()
    if len(axes) != ndim or not axes.endswith("YX"):
        return None
    step: dict[str, float] = {}
    if getattr(tif, "is_ome", False) and tif.ome_metadata:
        import xml.etree.ElementTree as ET

        try:
            root = ET.fromstring(tif.ome_metadata)
        except ET.ParseError:
            return None
        pixels = next((e for e in root.iter() if e.tag.endswith("Pixels")), None)
        if pixels is None:
            return None
        units = {pixels.get(f"PhysicalSize{a}Unit", "µm") for a in "XYZ"}
        if len(units) != 1:
            return None  # mixed units: no common voxel shape
        for a in "XYZ":
            v = pixels.get(f"PhysicalSize{a}")
            if v is not None:
                step[a] = float(v)
    elif getattr(tif, "is_imagej", False) and tif.imagej_metadata:
        meta = tif.imagej_metadata
        if "spacing" in meta:
            step["Z"] = float(meta["spacing"])
        page = tif.pages[0]
        for a, tag in (("X", "XResolution"), ("Y", "YResolution")):
            t = page.tags.get(tag)
            if t is not None:
                num, den = t.value
                if num > 0 and den > 0:
                    step[a] = den / num  # pixels per unit -> units per pixel
    if "Z" not in step:
        return None
    out = tuple(step.get(a, 1.0) for a in axes)
    return out if all(math.isfinite(v) and v > 0 for v in out) else None


#: tifffile's series axis letters that name voxcast axes (others: default names).
_TIFF_DIMS = {"T": "t", "Z": "z", "Y": "y", "X": "x"}


def _tiff_dims(series: Any, name: str) -> tuple[str, ...] | None:
    """The dims of a TIFF image series from its axes (ImageJ ``TZYX``: ``t, z, y, x``), or
    ``None`` where an axis has no voxcast name (``Q``, ``I``: a plain stack). Colour samples
    (``S``) and channels (``C``) are refused: they are no spatial axis (tifffile drops a
    length-1 one)."""
    axes = str(getattr(series, "axes", "")).upper()
    shape = tuple(int(n) for n in series.shape)
    for letter, what in (("S", "colour samples per pixel"), ("C", "channels")):
        if letter in axes and len(axes) == len(shape) and shape[axes.index(letter)] > 1:
            raise ValueError(
                f"{name}: its images have {shape[axes.index(letter)]} {what} (axes {axes}, "
                f"shape {shape}); voxcast reads scalar images only (split the channels first)"
            )
    dims = tuple(_TIFF_DIMS.get(a, "") for a in axes)
    if len(dims) != len(shape) or not all(dims) or len(set(dims)) != len(dims):
        return None
    return dims


def _tiff_check_count(tif: Any, series: list[Any], path: str) -> None:
    """Refuse an ImageJ file holding fewer images than its metadata declare (a truncated file:
    tifffile reads the pages it finds, with only a logged warning)."""
    meta = tif.imagej_metadata if getattr(tif, "is_imagej", False) else None
    if not meta:
        return
    declared = meta.get("images")
    if declared is None:
        declared = math.prod(int(meta.get(k, 1) or 1) for k in ("channels", "slices", "frames"))
    held = 0
    for s in series:
        axes = str(getattr(s, "axes", "")).upper()
        held += math.prod(int(n) for a, n in zip(axes, s.shape, strict=False) if a not in "YXS")
    if held < int(declared):
        raise OSError(
            f"TIFF file {path}: its ImageJ metadata declare {int(declared)} images but it holds "
            f"{held} (a truncated file?)"
        )


def _tiff_loader(name: str, load: Any) -> Any:
    """``load`` with tifffile's errors on short or corrupt data reported as damage of ``name``."""

    def wrapped() -> Any:
        try:
            return load()
        except MemoryError:
            raise
        except Exception as exc:
            raise _damaged(name, exc) from exc

    return wrapped


def _open_tiff_file(path: str) -> Source:
    tifffile = _import("tifffile", "tifffile", "TIFF files")
    try:
        tif = tifffile.TiffFile(path)
    except Exception as exc:
        raise ValueError(f"TIFF file {path}: cannot be read by tifffile: {exc}") from exc
    try:
        series = list(tif.series)
        if not series:
            raise ValueError(f"TIFF file {path}: holds no images")
        for s in series:
            _tiff_dims(s, f"TIFF file {path}")
        _tiff_check_count(tif, series, path)
        if len(series) == 1:
            try:
                return _TiffZarrSource(path, tif, series[0])
            except ImportError:
                pass  # no zarr: fall back to whole-page reads
        first = series[0]
        if len(series) == 1:
            pages = list(first.pages)
            if first.ndim == 2:
                items = [(0, first)]
            elif (
                first.ndim == 3
                and len(pages) == first.shape[0]
                and all(p is not None and tuple(p.shape) == tuple(first.shape[1:]) for p in pages)
            ):
                items = list(enumerate(pages))
            else:
                arr = _tiff_loader(f"TIFF file {path}", first.asarray)()
                big = arr.ndim >= 3
                src = ArraySource(
                    arr if big else arr[None],
                    name=f"TIFF file {path}",
                    spacing=_tiff_spacing(tif, first, arr.ndim) if big else None,
                    dims=_tiff_dims(first, f"TIFF file {path}") if big else None,
                )
                tif.close()
                return src
        else:
            if any(len(s.shape) != 2 for s in series):
                # tifffile splits pages of several sizes into series: name the odd page.
                shapes = [tuple(p.shape) for p in tif.pages]
                odd = next((i for i, sh in enumerate(shapes) if sh != shapes[0]), None)
                if odd is not None:
                    raise ValueError(
                        f"TIFF file {path}: page {odd} has shape {shapes[odd]}, unlike page 0 "
                        f"{shapes[0]}; the pages of a file must have one size"
                    )
            items = list(enumerate(series))
        page_shape, dtype = tuple(items[0][1].shape), np.dtype(items[0][1].dtype)
        if len(page_shape) != 2:
            raise ValueError(
                f"TIFF file {path}: image series 0 has shape {page_shape}; a multi-series file "
                "must hold 2-D images"
            )
        for i, it in items:
            if tuple(it.shape) != page_shape or np.dtype(it.dtype) != dtype:
                raise ValueError(
                    f"TIFF file {path}: page {i} has shape {tuple(it.shape)} and dtype "
                    f"{np.dtype(it.dtype)}, expected {page_shape} and {dtype} like page 0"
                )
        loaders = [_tiff_loader(f"TIFF file {path}", it.asarray) for _, it in items]
        stack = len(series) == 1 and first.ndim == 3
        return _PagesSource(
            f"TIFF file {path}",
            (len(items), *page_shape),
            dtype,
            loaders,
            tif.close,
            _tiff_spacing(tif, first, 3) if stack else None,
            dims=_tiff_dims(first, f"TIFF file {path}") if stack else None,
        )
    except BaseException:
        tif.close()
        raise


def _open_tiff_dir(path: str, files: list[str]) -> Source:
    tifffile = _import("tifffile", "tifffile", "TIFF stacks")
    name = f"TIFF directory {path}"
    shape: tuple[int, ...] | None = None
    dtype: np.dtype | None = None
    for f in files:
        try:
            with tifffile.TiffFile(f) as tif:
                s = tif.series[0]
                fshape, fdtype, nser = tuple(s.shape), np.dtype(s.dtype), len(tif.series)
        except Exception as exc:
            raise ValueError(f"{name}: file {f} cannot be read by tifffile: {exc}") from exc
        _tiff_dims(s, f"{name}: file {f}")
        while len(fshape) > 2 and fshape[0] == 1:
            fshape = fshape[1:]
        if shape is None:
            if len(fshape) != 2 or nser != 1:
                raise ValueError(
                    f"{name}: file {f} holds an image of shape {fshape} ({nser} series); each "
                    "file must hold one 2-D image"
                )
            shape, dtype = fshape, fdtype
            _check_dtype(dtype, name)
        elif fshape != shape or fdtype != dtype or nser != 1:
            raise ValueError(
                f"{name}: file {f} has shape {fshape} and dtype {fdtype} ({nser} series), "
                f"expected {shape} and {dtype} like {files[0]}"
            )
    assert shape is not None and dtype is not None

    def loader(f: str) -> Any:
        return _tiff_loader(f"{name} file {f}", lambda: tifffile.imread(f).reshape(shape))

    return _PagesSource(name, (len(files), *shape), dtype, [loader(f) for f in files], None)


def _is_dicom_file(path: str) -> bool:
    """A DICOM Part 10 file: 128 bytes of preamble, then ``DICM``."""
    try:
        with open(path, "rb") as fh:
            fh.seek(128)
            return fh.read(4) == b"DICM"
    except OSError:
        return False


def _dicom_files(path: str) -> Iterator[str]:
    """The DICOM files under ``path`` (a directory, searched recursively, as scanners and PACS
    export studies in nested folders), in name order, found lazily (so the first answers
    whether there is one)."""
    for root, dirs, files in os.walk(path):
        dirs.sort(key=_natural_key)
        for f in sorted(files, key=_natural_key):
            full = os.path.join(root, f)
            if _is_dicom_file(full):
                yield full


class _DicomSlice:
    """What a DICOM header says about one image (a file, or one frame of a multi-frame file)
    and its place in a volume. ``frame``: the frame's index in its file (``None``: a
    single-frame file). ``geometry`` (position, orientation, pixel spacing, thickness) and
    ``rescale`` (slope, intercept) override the top-level attributes, as a multi-frame file's
    functional groups do."""

    def __init__(
        self,
        path: str,
        ds: Any,
        frame: int | None = None,
        geometry: dict[str, Any] | None = None,
        rescale: tuple[float, float] | None = None,
    ) -> None:
        self.path = path
        self.frame = frame
        self.series = str(getattr(ds, "SeriesInstanceUID", ""))
        self.number = getattr(ds, "SeriesNumber", None)
        self.description = str(getattr(ds, "SeriesDescription", "") or "")
        self.rows = int(ds.Rows)
        self.cols = int(ds.Columns)
        self.samples = int(getattr(ds, "SamplesPerPixel", 1) or 1)
        self.bits = int(ds.BitsAllocated)
        self.stored = int(getattr(ds, "BitsStored", self.bits) or self.bits)
        self.signed = int(getattr(ds, "PixelRepresentation", 0) or 0) == 1
        if rescale is None:
            rescale = (
                float(getattr(ds, "RescaleSlope", 1.0) or 1.0),
                float(getattr(ds, "RescaleIntercept", 0.0) or 0.0),
            )
        self.slope, self.intercept = rescale
        g = geometry if geometry is not None else _plane_of(ds)
        ipp, iop, ps, gap = g["position"], g["orientation"], g["pixel_spacing"], g["thickness"]
        #: The placement attributes the image lacks.
        self.missing = tuple(
            attr
            for attr, v in (
                ("ImagePositionPatient", ipp),
                ("ImageOrientationPatient", iop),
                ("PixelSpacing", ps),
            )
            if v is None
        )
        self.position = np.asarray([float(v) for v in ipp] if ipp is not None else [0.0] * 3)
        self.orientation = np.asarray(
            [float(v) for v in iop] if iop is not None else [1.0, 0, 0, 0, 1, 0]
        )
        self.pixel_spacing = (float(ps[0]), float(ps[1])) if ps is not None else (1.0, 1.0)
        #: The slice spacing a single image claims (a one-image series has no other).
        self.thickness = abs(float(gap)) if gap else 1.0

    @property
    def label(self) -> str:
        """The file, and the frame in it, for messages."""
        return self.path if self.frame is None else f"{self.path} (frame {self.frame})"


def _plane_of(item: Any) -> dict[str, Any]:
    """Position, orientation, pixel spacing and slice spacing as an image's top-level
    attributes give them (``None`` where absent)."""
    gap = getattr(item, "SpacingBetweenSlices", None) or getattr(item, "SliceThickness", None)
    return {
        "position": getattr(item, "ImagePositionPatient", None),
        "orientation": getattr(item, "ImageOrientationPatient", None),
        "pixel_spacing": getattr(item, "PixelSpacing", None),
        "thickness": gap,
    }


def _dicom_frames(path: str, ds: Any) -> list[_DicomSlice]:
    """The images of one DICOM file: itself, or each frame of a multi-frame file placed by its
    functional groups (enhanced CT/MR/PET: per-frame ``PlanePositionSequence``, shared or
    per-frame orientation, pixel measures and rescale) or by ``GridFrameOffsetVector`` (RT Dose:
    offsets along the slice normal from ``ImagePositionPatient``, values times
    ``DoseGridScaling``, in Gy)."""
    n = int(getattr(ds, "NumberOfFrames", 1) or 1)
    if n <= 1:
        return [_DicomSlice(path, ds)]
    shared = (
        ds.SharedFunctionalGroupsSequence[0] if "SharedFunctionalGroupsSequence" in ds else None
    )
    per = ds.PerFrameFunctionalGroupsSequence if "PerFrameFunctionalGroupsSequence" in ds else None
    if per is not None and len(per) == n:

        def find(i: int, seq: str, attr: str) -> Any:
            for group in (per[i], shared):
                if group is not None and seq in group and len(group[seq].value):
                    v = getattr(group[seq].value[0], attr, None)
                    if v is not None:
                        return v
            return None

        frames = []
        for i in range(n):
            slope = find(i, "PixelValueTransformationSequence", "RescaleSlope")
            inter = find(i, "PixelValueTransformationSequence", "RescaleIntercept")
            gap = find(i, "PixelMeasuresSequence", "SpacingBetweenSlices") or find(
                i, "PixelMeasuresSequence", "SliceThickness"
            )
            geometry = {
                "position": find(i, "PlanePositionSequence", "ImagePositionPatient"),
                "orientation": find(i, "PlaneOrientationSequence", "ImageOrientationPatient"),
                "pixel_spacing": find(i, "PixelMeasuresSequence", "PixelSpacing"),
                "thickness": gap,
            }
            rescale = (
                (float(slope or 1.0), float(inter or 0.0))
                if slope is not None or inter is not None
                else None
            )
            frames.append(_DicomSlice(path, ds, i, geometry, rescale))
        return frames
    offsets = getattr(ds, "GridFrameOffsetVector", None)
    top = _plane_of(ds)
    if offsets is not None and len(offsets) == n and top["orientation"] is not None:
        iop = np.asarray([float(v) for v in top["orientation"]])
        normal = np.cross(iop[:3], iop[3:])
        base = np.asarray([float(v) for v in top["position"] or (0.0, 0.0, 0.0)])
        # Relative offsets start at 0; absolute ones at the first frame's own coordinate.
        rel = np.asarray([float(v) for v in offsets])
        rel = rel - rel[0]
        scale = float(getattr(ds, "DoseGridScaling", 1.0) or 1.0)
        slope = float(getattr(ds, "RescaleSlope", 1.0) or 1.0) * scale
        inter = float(getattr(ds, "RescaleIntercept", 0.0) or 0.0) * scale
        return [
            _DicomSlice(path, ds, i, {**top, "position": base + rel[i] * normal}, (slope, inter))
            for i in range(n)
        ]
    raise ValueError(
        f"{path}: a multi-frame image ({n} frames) without per-frame positions; convert it to "
        "NIfTI first (e.g. with dcm2niix)"
    )


def _main_stack(group: list[_DicomSlice], name: str) -> list[_DicomSlice]:
    """The images of a series that form its volume: those sharing the most common plane
    (orientation and image size). Scout and localizer images that scanners store in the same
    series lie in other planes; they are left out with a warning naming how many."""
    import warnings

    def plane(sl: _DicomSlice) -> tuple[Any, ...]:
        return (sl.rows, sl.cols, *np.round(sl.orientation, 4).tolist())

    counts: dict[tuple[Any, ...], int] = {}
    for sl in group:
        counts[plane(sl)] = counts.get(plane(sl), 0) + 1
    if len(counts) == 1:
        return group
    main, n = max(counts.items(), key=lambda kv: kv[1])
    if n < 2 or list(counts.values()).count(n) > 1:
        raise ValueError(
            f"{name}: its images lie in {len(counts)} different planes (orientations or image "
            "sizes) with no main stack among them"
        )
    warnings.warn(
        f"{name}: left out {len(group) - n} images in other planes than its main stack of {n} "
        "(localizers or scouts?)",
        stacklevel=4,
    )
    return [sl for sl in group if plane(sl) == main]


def _check_dicom_placement(group: list[_DicomSlice], name: str) -> None:
    """Refuse a series whose images cannot all be placed alike: some lacking a placement
    attribute the others have (sorting the rest by position would misplace them), or a
    non-finite position or orientation (which would sort anywhere)."""
    for attr in ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing"):
        lacking = [sl for sl in group if attr in sl.missing]
        if 0 < len(lacking) < len(group):
            raise ValueError(
                f"{name}: {lacking[0].label} has no {attr}, unlike {len(group) - len(lacking)} "
                "other images of the series: where it lies among them is unknown"
            )
    for sl in group:
        for attr, value in (
            ("ImagePositionPatient", sl.position),
            ("ImageOrientationPatient", sl.orientation),
        ):
            if attr not in sl.missing and not np.all(np.isfinite(value)):
                raise ValueError(f"{name}: {sl.label} has a non-finite {attr} {value.tolist()}")


def _dicom_series_label(sl: _DicomSlice, count: int) -> str:
    desc = f" {sl.description!r}" if sl.description else ""
    return f"series {sl.number}{desc} ({count} images, UID {sl.series})"


def _open_dicom(path: str, series: str | None) -> Source:
    """A DICOM series (single-frame images, or multi-frame files: enhanced CT/MR/PET, RT Dose)
    as a volume in patient coordinates (LPS, millimetres), like NRRD's space: slices sorted
    along the slice normal, spacing from ``PixelSpacing`` and the slice positions, origin from
    the first slice's ``ImagePositionPatient``, axes reoriented to the patient axes as for
    NIfTI. Stored values are rescaled (``RescaleSlope``/``RescaleIntercept``: CT in Hounsfield
    units); integers stay integers (``int16`` for CT) where the rescale keeps them exact, else
    ``float32``. ``path`` is a directory (searched recursively) or one file of the series;
    ``series`` picks one of several series by ``SeriesNumber`` or ``SeriesInstanceUID``."""
    import warnings

    pydicom = _import("pydicom", "pydicom", "DICOM series")
    pixels = _import("pydicom.pixels", "pydicom", "DICOM series")
    where = os.path.dirname(os.path.abspath(path)) if os.path.isfile(path) else path
    name = f"DICOM series in {where}"
    files = list(_dicom_files(where))
    if not files:
        raise ValueError(f"{where}: no DICOM files (none starts with the DICM marker)")
    slices: list[_DicomSlice] = []
    for f in files:
        try:
            ds = pydicom.dcmread(f, stop_before_pixels=True)
        except Exception as exc:
            raise ValueError(f"{name}: {f} cannot be read by pydicom: {exc}") from exc
        # DICOMDIR indexes, structured reports, presentation states: no pixels.
        if "Rows" in ds and "Columns" in ds and "BitsAllocated" in ds:
            slices.extend(_dicom_frames(f, ds))
    if not slices:
        raise ValueError(f"{name}: none of its {len(files)} DICOM files holds an image")
    by_series: dict[str, list[_DicomSlice]] = {}
    for sl in slices:
        by_series.setdefault(sl.series, []).append(sl)
    if os.path.isfile(path) and series is None:
        own = next((sl.series for sl in slices if os.path.samefile(sl.path, path)), None)
        if own is None:
            raise ValueError(f"{path}: a DICOM file without an image")
        series = own
    known = "; ".join(_dicom_series_label(g[0], len(g)) for g in by_series.values())
    if series is not None:
        picked = [
            uid
            for uid, group in by_series.items()
            if series == uid or series == str(group[0].number)
        ]
        if len(picked) != 1:
            what = "no" if not picked else "more than one"
            raise ValueError(f"{name}: {what} series matches {series!r}; it holds {known}")
        group = by_series[picked[0]]
    elif len(by_series) > 1:
        raise ValueError(
            f"{name}: holds {len(by_series)} series ({known}); pick one with dataset= "
            "(--dataset), its series number or UID"
        )
    else:
        group = next(iter(by_series.values()))
    name = f"DICOM {_dicom_series_label(group[0], len(group))} in {where}"
    _check_dicom_placement(group, name)
    group = _main_stack(group, name)
    first = group[0]
    if first.samples != 1:
        raise ValueError(
            f"{name}: colour images ({first.samples} samples per pixel) are not supported"
        )
    # One plane (`_main_stack`): the same image size; the pixel type must match as well.
    for sl in group:
        if (sl.bits, sl.signed) != (first.bits, first.signed):
            raise ValueError(
                f"{name}: {sl.label} has {sl.bits}-bit pixels, unlike {first.label} "
                f"({first.bits}-bit)"
            )
    if (first.bits, first.signed) not in (
        (8, False),
        (16, False),
        (16, True),
        (32, False),
        (32, True),
    ):
        raise TypeError(
            f"{name}: {first.bits}-bit {'signed' if first.signed else 'unsigned'} pixels are not "
            f"supported (8-bit unsigned, 16- and 32-bit images are)"
        )
    # Geometry: every image of the stack (one plane, `_main_stack`) says where it lies, or
    # none does (`_check_dicom_placement`).
    rows = None
    world_origin = None
    missing = set(first.missing)
    if "PixelSpacing" in missing and len(missing) == 1:
        warnings.warn(
            f"{name}: its images have no PixelSpacing; voxcast reads rows and columns with "
            "spacing 1.0 (unknown)",
            stacklevel=3,
        )
    if "ImagePositionPatient" in missing or "ImageOrientationPatient" in missing:
        warnings.warn(
            f"{name}: its images have no {' or '.join(sorted(missing))}; voxcast stacks them "
            "in file-name order with spacing 1.0 (unknown) and no origin",
            stacklevel=3,
        )
    else:
        iop = first.orientation
        if any(
            not np.array_equal(sl.pixel_spacing, first.pixel_spacing, equal_nan=True)
            for sl in group
        ):
            raise ValueError(f"{name}: its images have different pixel spacings")
        row_dir, col_dir = iop[:3], iop[3:]
        normal = np.cross(row_dir, col_dir)
        lengths = float(np.linalg.norm(row_dir)) * float(np.linalg.norm(col_dir))
        if not lengths > 0 or float(np.linalg.norm(normal)) < 1e-3 * lengths:
            raise ValueError(
                f"{name}: {first.label} has a degenerate ImageOrientationPatient "
                f"{iop.tolist()} (its row and column directions are parallel or zero)"
            )
        along = np.array([float(np.dot(sl.position, normal)) for sl in group])
        order = np.argsort(along, kind="stable")
        group = [group[k] for k in order]
        where_along = along[order]
        if len(group) > 1:
            gaps = np.diff(where_along)
            if np.any(gaps <= 1e-4):
                k = int(np.argmin(gaps))
                raise ValueError(
                    f"{name}: {group[k].label} and {group[k + 1].label} lie at the same slice "
                    "position (several echoes, phases or acquisitions in one series?)"
                )
            if float(gaps.max() - gaps.min()) > 1e-3 + 0.01 * float(gaps.mean()):
                raise ValueError(
                    f"{name}: the slices are not evenly spaced (gaps {gaps.min():.4g} to "
                    f"{gaps.max():.4g} mm: missing images?)"
                )
            step = (group[-1].position - group[0].position) / (len(group) - 1)
        else:
            step = normal * _positive_or_one([group[0].thickness], name)[0]
        # Between rows, between columns.
        dr, dc = _positive_or_one(first.pixel_spacing, name)
        # World steps along the voxel axes, fastest first: column i, row j, slice k.
        rows = np.stack([row_dir * dc, col_dir * dr, step])
        world_origin = group[0].position
    if rows is None:
        # No patient geometry (secondary captures, old exports): the file order, spacing 1.
        group = sorted(group, key=lambda sl: _natural_key(os.path.basename(sl.path)))
    slopes = {sl.slope for sl in group}
    intercepts = {sl.intercept for sl in group}
    exact = slopes == {1.0} and len(intercepts) == 1 and float(next(iter(intercepts))).is_integer()
    if exact:
        inter = int(next(iter(intercepts)))
        lo = (-(1 << (first.stored - 1)) if first.signed else 0) + inter
        hi = ((1 << (first.stored - 1)) - 1 if first.signed else (1 << first.stored) - 1) + inter
        # The smallest stored type that holds every value exactly: floats hold integers
        # exactly up to 2^24 (float32) and 2^53 (float64).
        dtype = next(
            (
                np.dtype(t)
                for t in ("uint8", "uint16", "int16")
                if np.iinfo(t).min <= lo and hi <= np.iinfo(t).max
            ),
            np.dtype(np.float32 if max(-lo, hi) <= 1 << 24 else np.float64),
        )
    else:
        dtype = np.dtype(np.float32)
    shape = (len(group), first.rows, first.cols)

    def loader(sl: _DicomSlice) -> Any:
        def load() -> np.ndarray:
            ds = None
            try:
                if sl.frame is None:
                    ds = pydicom.dcmread(sl.path)
                    pix = ds.pixel_array
                else:
                    # One frame decoded, not the whole multi-frame file.
                    pix = pixels.pixel_array(sl.path, index=sl.frame)
            except Exception as exc:
                syntax = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
                hint = (
                    f" (transfer syntax {syntax.name}: its decoder may be missing; pip install "
                    "pylibjpeg pylibjpeg-libjpeg pylibjpeg-openjpeg)"
                    if syntax is not None and getattr(syntax, "is_compressed", False)
                    else ""
                )
                raise ValueError(f"{name}: cannot decode {sl.label}{hint}: {exc}") from exc
            if pix.shape != (first.rows, first.cols):
                raise ValueError(f"{name}: {sl.label} decodes to shape {pix.shape}")
            if sl.slope == 1.0 and sl.intercept == 0.0:
                return pix.astype(dtype, copy=False)
            if dtype.kind != "f" or exact:
                return (pix.astype(np.int64) + int(sl.intercept)).astype(dtype)
            return (pix.astype(np.float64) * sl.slope + sl.intercept).astype(np.float32)

        return load

    dims = ("z", "y", "x")
    spacing: tuple[float, ...] | None = None
    origin: tuple[float, ...] | None = None
    frame: _WorldFrame | None = None
    if rows is not None and world_origin is not None:
        frame, spacing, origin = _placement(rows, world_origin, shape, None, None, name)
    geometry: dict[str, Any] = {"dims": dims, "spacing": spacing, "origin": origin}
    inner = _PagesSource(
        name, shape, dtype, [loader(sl) for sl in group], None, **_geometry_unless(frame, geometry)
    )
    return _oriented(inner, frame, **geometry)


# --------------------------------------------------------------------------------------
# dispatch
# --------------------------------------------------------------------------------------


def _sniff(path: str) -> str | None:
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError:
        return None
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith(b"\x89HDF\r\n\x1a\n"):
        return "hdf5"
    if head[:3] == b"CDF" and head[3:4] in (b"\x01", b"\x02", b"\x05"):
        return "netcdf"
    if head.startswith(b"NRRD"):
        return "nrrd"
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff"
    return None


def _kind_of(path: str, raw_params: bool) -> str:
    p = Path(path)
    low = p.name.lower()
    if p.is_dir():
        if zarr_node_kind(p) == "voxcast":
            return "voxcast"
        if any((p / m).exists() for m in _ZARR_MARKERS) or low.endswith(".zarr"):
            return "zarr"
        with os.scandir(p) as entries:
            tiffs = any(e.is_file() and e.name.lower().endswith(_TIFF_SUFFIXES) for e in entries)
        if not tiffs and next(_dicom_files(path), None) is not None:
            return "dicom"
        return "tiffdir"
    if low.endswith(".npy"):
        return "npy"
    if low.endswith(_NIFTI_SUFFIXES):
        return "nifti"
    if low.endswith(".img"):
        return (
            "nifti" if p.with_suffix(".hdr").exists() or p.with_suffix(".HDR").exists() else "raw"
        )
    if low.endswith(_RAW_SUFFIXES):
        return "raw"
    if low.endswith(_NRRD_SUFFIXES):
        return "nrrd"
    if low.endswith(_HDF5_SUFFIXES):
        return "hdf5"
    if low.endswith(_NETCDF_SUFFIXES):
        return "netcdf"
    if low.endswith(_TIFF_SUFFIXES):
        return "tiff"
    if low.endswith(".dcm") or _is_dicom_file(path):
        return "dicom"
    sniffed = _sniff(path)
    if sniffed is not None:
        return sniffed
    if raw_params:
        return "raw"
    raise ValueError(
        f"{path}: unrecognised file format (known: .npy, .raw/.bin/.dat/.img, .nii/.nii.gz, "
        ".nrrd/.nhdr, .h5/.hdf5/.he5, .nc/.nc4/.cdf, .tif/.tiff, DICOM, Zarr or TIFF or DICOM "
        "directories); "
        "for a headerless raw file pass shape= and dtype="
    )


_H5_PATH = re.compile(r"^(?P<file>.+\.(?:h5|hdf5|he5|hdf)):(?P<ds>.+)$", re.IGNORECASE)


def zarr_node_kind(path: Path) -> str | None:
    """What ``path/zarr.json`` describes: ``"voxcast"`` (a voxcast store: its attributes hold
    ``voxcast``), ``"zarr"`` (other Zarr v3 metadata) or ``None`` (none, or unreadable: the
    readers that open it name the problem)."""
    try:
        import json

        with open(path / "zarr.json", encoding="utf-8") as fh:
            meta = json.load(fh)
    except (OSError, ValueError):
        return None
    if not isinstance(meta, dict):
        return None
    attrs = meta.get("attributes")
    if isinstance(attrs, dict) and "voxcast" in attrs:
        return "voxcast"
    return "zarr" if meta.get("zarr_format") == 3 else None


class _VoxcastSource(Source):
    """A voxcast store read as the field it holds (whatever its layout): converting it writes
    the same field in another layout. ``owned``: opened here, closed with the source."""

    def __init__(self, store: Any, *, owned: bool) -> None:
        super().__init__(
            store.shape,
            store.dtype,
            name=f"voxcast store {store.path} (layout {store.layout})",
            dims=store.dims,
            spacing=store.spacing,
            origin=store.origin,
        )
        self._store = store
        self._owned = owned

    def _read(self, box: Box) -> np.ndarray:
        return np.asarray(self._store[box])

    def close(self) -> None:
        if not self._closed and self._owned:
            self._store.close()
        super().close()


def _open_path(
    source: str | os.PathLike[str],
    *,
    shape: Any,
    dtype: Any,
    order: str,
    offset: int,
    dataset: str | None,
    variable: str | None,
) -> tuple[Source, str]:
    path = os.fspath(source)
    if not isinstance(path, str):
        path = os.fsdecode(path)
    path = os.path.expanduser(path)
    if not os.path.exists(path):
        m = _H5_PATH.match(path)
        if m and os.path.isfile(m.group("file")):
            if dataset is not None and dataset != m.group("ds"):
                raise ValueError(
                    f"{path}: names dataset {m.group('ds')!r} but dataset={dataset!r} was passed"
                )
            path, dataset = m.group("file"), m.group("ds")
        else:
            raise FileNotFoundError(f"{path}: no such file or directory")
    kind = _kind_of(path, shape is not None and dtype is not None)
    if kind == "raw":
        return _open_raw(path, shape, dtype, order, offset), kind
    if kind == "npy":
        return _open_npy(path), kind
    if kind == "nifti":
        nii = _NiftiSource(path)
        return _oriented(nii, nii.frame, **nii.geometry), kind
    if kind == "nrrd":
        return _open_nrrd(path), kind
    if kind == "hdf5":
        return _open_hdf5(path, dataset), kind
    if kind == "voxcast":
        from .store import open as open_store

        # Read box by box once (a conversion): a block cache would only hold memory.
        return _VoxcastSource(open_store(path, cache_bytes=0), owned=True), kind
    if kind == "zarr":
        return _open_zarr(path, dataset), kind
    if kind == "netcdf":
        return _open_netcdf(path, variable), kind
    if kind == "tiff":
        return _open_tiff_file(path), kind
    if kind == "dicom":
        return _open_dicom(path, dataset), kind
    files = sorted(
        (
            e.name
            for e in os.scandir(path)
            if e.is_file() and e.name.lower().endswith(_TIFF_SUFFIXES)
        ),
        key=_natural_key,
    )
    if not files:
        raise ValueError(
            f"directory {path}: neither a Zarr store (no zarr.json/.zarray/.zgroup) nor a "
            "directory of .tif/.tiff files or DICOM images"
        )
    return _open_tiff_dir(path, [os.path.join(path, f) for f in files]), kind


def _module_class(obj: Any, module: str, cls: str) -> bool:
    """``isinstance(obj, module.cls)`` without importing ``module`` if it is not loaded."""
    mod = sys.modules.get(module)
    typ = getattr(mod, cls, None) if mod is not None else None
    return isinstance(typ, type) and isinstance(obj, typ)


def _open_object(source: Any, *, dataset: str | None, variable: str | None) -> tuple[Source, str]:
    from .store import Store

    if isinstance(source, Store):
        return _VoxcastSource(source, owned=False), "voxcast"
    if isinstance(source, np.ndarray):
        kind = "memmap" if isinstance(source, np.memmap) else "numpy"
        name = f"NumPy {'memmap' if kind == 'memmap' else 'array'} {source.shape} {source.dtype}"
        if source.dtype.fields is not None or source.ndim == 0:
            raise TypeError(
                f"{name}: unsupported dtype or 0-d array; supported: {_supported_list()}"
            )
        return ArraySource(source, name=name), kind
    if _module_class(source, "dask.array", "Array"):
        return _DaskSource(source, name=f"dask array {source.shape} {source.dtype}"), "dask"
    if _module_class(source, "xarray", "DataArray"):
        label = f" {source.name!r}" if source.name is not None else ""
        return _XarraySource.open(source, name=f"xarray DataArray{label} {source.dims}"), "xarray"
    if _module_class(source, "xarray", "Dataset"):
        var, da = _select_variable(source, variable, "xarray Dataset")
        return _XarraySource.open(da, name=f"xarray Dataset variable {var}"), "xarray-dataset"
    if _module_class(source, "zarr", "Array") or _module_class(source, "zarr", "Group"):
        label = getattr(source, "path", "") or getattr(getattr(source, "store", None), "root", "")
        return _open_zarr_object(
            source, dataset, f"Zarr {type(source).__name__} {label}".rstrip()
        ), "zarr"
    if _module_class(source, "h5py", "Dataset") or _module_class(source, "h5py", "Group"):
        fname = getattr(getattr(source, "file", None), "filename", "?")
        return _open_hdf5_group(source, dataset, f"HDF5 {fname}:{source.name}", None), "hdf5"
    raise TypeError(
        f"cannot open {type(source).__module__}.{type(source).__qualname__} as a source; "
        "pass a path, a NumPy/dask/Zarr/h5py array, an xarray DataArray/Dataset or a Source"
    )


def open_source(
    source: Any,
    *,
    shape: Sequence[int] | None = None,
    dtype: Any = None,
    order: str = "C",
    offset: int = 0,
    dataset: str | None = None,
    variable: str | None = None,
) -> Source:
    """Open ``source`` as a :class:`Source` (lazily: only metadata are read).

    ``source`` may be a :class:`Source` (returned as is), a voxcast ``Store``, a NumPy array or memmap, a dask
    array, an xarray DataArray, an xarray Dataset (with ``variable=``), a Zarr array or
    group, an h5py dataset or group, or a path:

    ==========================================  ===============================================
    ``.npy``                                    memory-mapped with ``np.load(mmap_mode="r")``
    ``.raw .bin .dat .img`` (``.img`` without   headerless raw: needs ``shape=`` and ``dtype=``
    a ``.hdr``)                                 (``">u2"`` etc. for big-endian), ``order="C"``
                                                or ``"F"`` (``F``: the first axis of ``shape``
                                                is fastest in the file; presented with NumPy
                                                shape == ``shape``), ``offset=`` header bytes.
                                                The file size must be exactly ``offset +
                                                prod(shape) * itemsize``.
    ``.nii .nii.gz`` (and Analyze ``.hdr/.img``)  nibabel, axes reversed to ``(k, j, i)``
    ``.nrrd .nhdr``                             raw encoding memory-mapped (attached or
                                                detached data); gzip etc. loaded whole
    ``.h5 .hdf5 .he5`` or ``file.h5:/path``     h5py; ``dataset=`` unless only one dataset;
                                                spacing from ``element_size_um`` etc.
    a voxcast store (or a ``Store``)            the field it holds, any layout (re-layout)
    Zarr directory / ``.zarr``                  ``zarr.open`` read-only; ``dataset=`` in groups;
                                                OME-Zarr: full resolution, its scale/translation
    ``.nc .nc4 .cdf``                           ``xarray.open_dataset(chunks=None)``;
                                                ``variable=`` unless one variable with >= 2 dims
    ``.tif .tiff``                              tifffile; pages stacked along axis 0; voxel
                                                size from OME or ImageJ metadata
    directory of ``.tif`` files                 one 2-D image per slice, natural name order
    DICOM directory (searched recursively) or   pydicom; one series (``dataset=``: its number
    one file of a series (``.dcm`` or by its    or UID, when there are several), slices sorted
    ``DICM`` marker)                            along their normal, rescaled (CT: HU), in
                                                patient coordinates (LPS mm)
    ==========================================  ===============================================

    Files without a known extension are recognised by content (NumPy, HDF5, NetCDF-3,
    NRRD, TIFF, DICOM magic) or, if ``shape=`` and ``dtype=`` are given, read as raw.

    For self-describing sources, ``shape=`` and ``dtype=`` (if given) are checks: a
    mismatch raises ValueError.  ``order``/``offset`` apply to raw files only, ``dataset``
    to HDF5/Zarr/DICOM and ``variable`` to NetCDF/xarray Datasets; passing them elsewhere raises
    ValueError.

    Raises FileNotFoundError for missing paths, ValueError for missing parameters or
    inconsistent sizes, TypeError for unsupported dtypes or object types, ImportError
    (naming the pip package) when an optional reader library is missing.
    """
    if isinstance(source, Source):
        src, kind = source, "source"
    elif isinstance(source, (str, os.PathLike)):
        src, kind = _open_path(
            source,
            shape=shape,
            dtype=dtype,
            order=order,
            offset=offset,
            dataset=dataset,
            variable=variable,
        )
    else:
        src, kind = _open_object(source, dataset=dataset, variable=variable)
    try:
        _check_params(
            src,
            kind,
            shape=shape,
            dtype=dtype,
            order=order,
            offset=offset,
            dataset=dataset,
            variable=variable,
        )
    except BaseException:
        if src is not source:
            src.close()
        raise
    return src


def _check_params(
    src: Source,
    kind: str,
    *,
    shape: Any,
    dtype: Any,
    order: str,
    offset: int,
    dataset: str | None,
    variable: str | None,
) -> None:
    if kind == "raw":
        return
    if str(order).upper() != "C" or int(offset) != 0:
        raise ValueError(f"{src.name}: order= and offset= apply to raw files only")
    if dataset is not None and kind not in ("hdf5", "zarr", "dicom"):
        hint = " (use variable= for NetCDF/xarray)" if kind in ("netcdf", "xarray-dataset") else ""
        raise ValueError(
            f"{src.name}: dataset= applies to HDF5 and Zarr sources and DICOM series only{hint}"
        )
    if variable is not None and kind not in ("netcdf", "xarray-dataset"):
        hint = " (use dataset= for HDF5/Zarr)" if kind in ("hdf5", "zarr") else ""
        raise ValueError(
            f"{src.name}: variable= applies to NetCDF files and xarray Datasets only{hint}"
        )
    if shape is not None and _as_shape(shape, src.name) != src.shape:
        raise ValueError(f"{src.name}: has shape {src.shape}, but shape={tuple(shape)!r} was given")
    if dtype is not None and _native_dtype(dtype, src.name) != src.file_dtype:
        raise ValueError(
            f"{src.name}: has dtype {src.file_dtype}, but dtype={np.dtype(dtype)} was given"
        )
