"""Conversion of a field into a voxcast store, streamed in bounded memory.

The source is read tile by tile (see :mod:`voxcast.sources`); each tile holds whole chunks of
every array of the layout and is written straight to its final place. **Memory bound:** one tile
of at most ``memory / 2`` bytes, plus one chunk per writer thread, plus whatever the source
library holds for its own reads (e.g. one decompressed chunk). Tiles are full planes of the
trailing axes when they fit, so raw, ``.npy`` and C-ordered sources are read sequentially.

The store is built in a hidden temporary directory beside ``path`` and renamed into place when
complete: a failed or interrupted conversion never leaves a store that opens as valid.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import _native
from ._units import format_bytes, parse_bytes
from .device import load_profile
from .sources import Source, _wide_int, iter_boxes, open_source
from .store import Store, _default_dims
from .store import open as open_store

DEFAULT_MEMORY = 1 << 30
LAYOUTS: tuple[str, ...] = tuple(_native.LAYOUTS)


K_AUTO = (2, 3, 4)


def _k_choices(k: Any) -> list[int]:
    """``k`` as the list of allowed values: an int, ``"auto"`` (2, 3 or 4) or a sequence."""
    if isinstance(k, str):
        if k == "auto":
            return list(K_AUTO)
        raise ValueError(f"k must be an integer ≥ 2, 'auto' or a list of integers, got {k!r}")
    values = list(k) if isinstance(k, (list, tuple)) else [k]
    if not values or any(
        isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < 2 for v in values
    ):
        raise ValueError(
            f"k must be an integer of at least 2 ('auto' or a list for tuned), got {k!r}"
        )
    return [int(v) for v in values]


def _layout_spec(
    layout: str,
    *,
    k: int | str | Sequence[int],
    ndim: int,
    dims: Sequence[str],
    priority: Sequence[str | int] | None,
    cell_bytes: int | None,
    max_cell_bytes: int | str | None,
    profile: dict[str, Any] | None,
    other_alpha_weight: float | None = None,
) -> dict[str, Any]:
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    choices = _k_choices(k)
    if len(choices) > 1 and layout != "tuned":
        raise ValueError(f"k={k!r} lets the device model choose k: that needs layout='tuned'")
    spec: dict[str, Any] = {"name": layout, "k": choices[0]}
    if layout == "tuned":
        spec["k_choices"] = choices
    if cell_bytes is not None:
        spec["cell_bytes"] = parse_bytes(cell_bytes, "cell_bytes")
    if layout == "lexicographic":
        order = list(range(ndim)) if priority is None else list(priority)
        resolved: list[int] = []
        for p in order:
            if isinstance(p, str):
                if p not in dims:
                    raise ValueError(f"priority names unknown axis {p!r}; axes are {list(dims)}")
                resolved.append(list(dims).index(p))
            else:
                resolved.append(int(p))
        if sorted(resolved) != list(range(ndim)):
            raise ValueError(f"priority {order!r} must name each of the {ndim} axes once")
        spec["priority"] = resolved
    elif priority is not None:
        raise ValueError("priority= applies to the lexicographic layout only")
    if layout == "tuned":
        spec["profile"] = profile if profile is not None else load_profile()
        if max_cell_bytes is not None:
            spec["max_cell_bytes"] = parse_bytes(max_cell_bytes, "max_cell_bytes")
        if other_alpha_weight is not None:
            if not other_alpha_weight >= 0:
                raise ValueError(f"other_alpha_weight must be ≥ 0, got {other_alpha_weight!r}")
            spec["other_alpha_weight"] = float(other_alpha_weight)
    elif other_alpha_weight is not None:
        raise ValueError("other_alpha_weight= applies to the tuned layout only")
    return spec


def plan(
    shape: Sequence[int],
    dtype: Any,
    *,
    layout: str = "component",
    k: int | str | Sequence[int] = 2,
    dims: Sequence[str] | None = None,
    memory: int | str | None = None,
    priority: Sequence[str | int] | None = None,
    cell_bytes: int | None = None,
    max_cell_bytes: int | str | None = None,
    profile: dict[str, Any] | None = None,
    other_alpha_weight: float | None = None,
    index: str = "tbon",
    leaf: int = 16,
) -> dict[str, Any]:
    """What :func:`convert` would build for a field of ``shape``/``dtype``, without writing:
    the arrays with their supercells, orders and shards, and the conversion tile shape.
    ``layout="bricks"`` plans for ``index`` ``"2n"`` or ``"tbon"`` (``"ia"`` needs the data's
    entropy analysis: use :func:`convert`)."""
    ndim = len(shape)
    dims = tuple(dims) if dims is not None else _default_dims(ndim)
    mem = DEFAULT_MEMORY if memory is None else parse_bytes(memory, "memory")
    if layout == "bricks":
        if index == "ia":
            raise ValueError("planning bricks for the ia index needs the data: use convert()")
        shaped = _ShapeOnly(tuple(int(s) for s in shape))
        spec = _bricks_spec(shaped, index, leaf=leaf, max_steps=64, entropy=None)  # type: ignore[arg-type]
        return json.loads(
            _native.plan_layout(
                [int(s) for s in shape], np.dtype(dtype).name, json.dumps(spec), mem
            )
        )
    spec = _layout_spec(
        layout,
        k=k,
        ndim=ndim,
        dims=dims,
        priority=priority,
        cell_bytes=cell_bytes,
        max_cell_bytes=max_cell_bytes,
        profile=profile,
        other_alpha_weight=other_alpha_weight,
    )
    return json.loads(
        _native.plan_layout([int(s) for s in shape], np.dtype(dtype).name, json.dumps(spec), mem)
    )


def convert(
    source: Any,
    path: str | os.PathLike[str],
    *,
    layout: str = "component",
    k: int | str | Sequence[int] = 2,
    dims: Sequence[str] | None = None,
    memory: int | str | None = None,
    overwrite: bool = False,
    spacing: Sequence[float] | None = None,
    origin: Sequence[float] | None = None,
    priority: Sequence[str | int] | None = None,
    cell_bytes: int | None = None,
    max_cell_bytes: int | str | None = None,
    profile: dict[str, Any] | None = None,
    other_alpha_weight: float | None = None,
    progress: bool | None = None,
    shape: Sequence[int] | None = None,
    dtype: Any = None,
    order: str = "C",
    offset: int = 0,
    dataset: str | None = None,
    variable: str | None = None,
    index: str | None = None,
    leaf: int = 16,
    max_steps: int = 64,
    entropy: dict[str, Any] | None = None,
) -> Store:
    """Converts ``source`` into a voxcast store at ``path`` and opens it.

    ``source``: a path (.npy, raw with ``shape``/``dtype``/``order``/``offset``, .nii/.nii.gz,
    .nrrd/.nhdr, HDF5 with ``dataset``, a Zarr array, NetCDF with ``variable``, a TIFF stack or
    a directory of TIFFs, a DICOM series: its directory, with ``dataset`` to pick one of several
    series), a numpy/dask/xarray array, or a :class:`voxcast.sources.Source`.

    ``layout``: one of :data:`voxcast.LAYOUTS` — ``"component"`` (the dissertation's layout with
    parameter ``k``), ``"tuned"`` (the same components with supercells chosen by the device
    model, see ``voxcast calibrate``; with ``k="auto"`` or a list it also picks k by the expected
    slice time over all positions), ``"zorder"`` (page-sized Morton supercells) or
    ``"lexicographic"`` (``priority`` lists axes slowest first; default numpy order), or
    ``"bricks"`` (``leaf``³ bricks whose index leaves are contiguous on disk, for isosurface
    queries through the index ``index``: ``"ia"`` (default; temporal regions and leaf lengths
    from the entropy analysis, options in ``entropy``, leaves of at most ``max_steps`` steps),
    ``"2n"`` or ``"tbon"``).

    Samples are stored as read (:data:`voxcast.sources.SUPPORTED_DTYPES`), booleans, ``int8``
    and ``float16`` widened without change (:data:`voxcast.sources.PROMOTED_DTYPES`); 32/64-bit
    integers (label volumes) are first scanned once for their range and stored as the smallest
    of uint8, uint16 and int16 that holds it, else as float64, which is exact below 2**53 (a
    larger value raises ValueError naming it and where it is).

    ``index`` (any layout) also builds that isosurface index right after conversion (see
    :meth:`voxcast.Store.build_index`).

    ``other_alpha_weight`` (tuned only, default 0.001) weighs slices at α ≢ 0 mod k against the
    fast ones in the device model's objective: raise it if you slice at arbitrary positions.

    ``dims`` names the axes (default from the source, else ``("z","y","x")`` for 3-D and
    ``("t","z","y","x")`` for 4-D). ``memory`` bounds conversion memory (default 1 GiB; see the
    module docs for the exact bound). ``progress`` shows a bar (default: when stderr is a tty).
    """
    dst = Path(path).expanduser()
    if dst.exists() and not overwrite:
        raise FileExistsError(f"{dst}: already exists (pass overwrite=True to replace it)")
    src: Source = open_source(
        source,
        shape=shape,
        dtype=dtype,
        order=order,
        offset=offset,
        dataset=dataset,
        variable=variable,
    )
    try:
        ndim = len(src.shape)
        if ndim < 1:
            raise ValueError(f"{src.name}: a field needs at least one axis")
        names = tuple(dims) if dims is not None else (src.dims or _default_dims(ndim))
        if len(names) != ndim:
            raise ValueError(f"dims {tuple(names)} has {len(names)} names for a {ndim}-D source")
        sp = tuple(float(s) for s in (spacing or src.spacing or (1.0,) * ndim))
        org = tuple(float(o) for o in (origin or src.origin or (0.0,) * ndim))
        if len(sp) != ndim or len(org) != ndim:
            raise ValueError(f"spacing and origin need {ndim} values each")
        _check_geometry(sp, org, src.name, given=(spacing is not None, origin is not None))
        mem = DEFAULT_MEMORY if memory is None else parse_bytes(memory, "memory")
        show = sys.stderr.isatty() if progress is None else progress
        # What the store holds: the samples as read, or wide integers narrowed (exactly).
        data: Source = src
        if _wide_int(src.file_dtype):
            narrow = _narrowest(src, mem, show)
            if narrow != src.dtype:
                data = _CastSource(src, narrow)
        if layout == "bricks":
            index = index or "ia"
            spec = _bricks_spec(data, index, leaf=leaf, max_steps=max_steps, entropy=entropy)
        else:
            spec = _layout_spec(
                layout,
                k=k,
                ndim=ndim,
                dims=names,
                priority=priority,
                cell_bytes=cell_bytes,
                max_cell_bytes=max_cell_bytes,
                profile=profile,
                other_alpha_weight=other_alpha_weight,
            )
        if index is not None:
            from .index.store_index import check_kind

            check_kind(index)
        writer = _native.NativeWriter(
            dst,
            shape=[int(s) for s in src.shape],
            dtype=data.dtype.name,
            dims=list(names),
            spacing=list(sp),
            origin=list(org),
            layout_json=json.dumps(spec),
            memory=mem,
            overwrite=bool(overwrite),
            source=src.name,
        )
        try:
            tile = [int(t) for t in writer.tile_shape]
            # Lazily: a small budget means many tiles (boxes listed up front took 200 MB for
            # 512,000 of them).
            boxes = iter_boxes(src.shape, tile)
            bar = None
            if show:
                from tqdm.auto import tqdm

                bar = tqdm(
                    total=data.nbytes, unit="B", unit_scale=True, desc=f"convert → {dst.name}"
                )
            for box in boxes:
                tile_data = np.ascontiguousarray(data.read(box))
                writer.write_tile([b.start for b in box], tile_data)
                if bar is not None:
                    bar.update(tile_data.nbytes)
            if bar is not None:
                bar.close()
            writer.finish()
        except BaseException:
            writer.abort()
            raise
    finally:
        # Close only what was opened here: a Source passed in belongs to the caller.
        if src is not source:
            src.close()
    _warn_leftovers(dst)
    if index is not None:
        # A bricks store's leaves are its bricks (laid out with `leaf` and `max_steps`); other
        # layouts plan the index's leaves with them now. Within the conversion's budget, and
        # without a block cache (the build reads each block about once).
        sizes = {} if layout == "bricks" else {"leaf": leaf, "max_steps": max_steps}
        open_store(dst, cache_bytes=0).build_index(
            index,
            progress=progress,
            entropy=entropy,
            memory=mem,
            **sizes,  # type: ignore[arg-type]
        )
    return open_store(dst)


def _warn_leftovers(dst: Path) -> None:
    """Warn about the temporary directories of killed conversions to ``dst``
    (``.NAME.voxcast-tmp-PID-NANOS``, whose process no longer runs): they never open as a
    store, but hold its size on disk. Not removed here: on a shared filesystem the process may
    run on another machine."""
    import re
    import warnings

    found = []
    for p in dst.parent.glob(f".{dst.name}.voxcast-tmp-*"):
        m = re.fullmatch(r"\.(.+)\.voxcast-tmp-(\d+)-\d+(\.old)?", p.name)
        if m is None or m.group(1) != dst.name or not p.is_dir():
            continue
        try:
            os.kill(int(m.group(2)), 0)
            continue  # that process still runs (here)
        except ProcessLookupError:
            found.append(p)
        except (PermissionError, OverflowError):
            continue
    if found:
        size = sum(f.stat().st_size for p in found for f in p.rglob("*") if f.is_file())
        warnings.warn(
            f"{dst}: {len(found)} temporary director{'y' if len(found) == 1 else 'ies'} of "
            f"interrupted conversions ({format_bytes(size)}) beside it, whose process is gone: "
            + ", ".join(str(p) for p in found)
            + " (remove them if no other machine is converting to this path)",
            stacklevel=3,
        )


def _check_geometry(
    spacing: tuple[float, ...], origin: tuple[float, ...], name: str, *, given: tuple[bool, bool]
) -> None:
    """Refuse a grid the store cannot describe (spacing finite and > 0, origin finite) before
    anything is written, naming whether the value was passed or came from the source."""
    for what, values, ok, rule, passed in (
        ("spacing", spacing, lambda v: math.isfinite(v) and v > 0, "finite and > 0", given[0]),
        ("origin", origin, math.isfinite, "finite", given[1]),
    ):
        for a, v in enumerate(values):
            if not ok(v):
                where = f"{what}=" if passed else f"{name}: its {what}"
                raise ValueError(
                    f"{where} {list(values)}: {what}[{a}] = {v} must be {rule}"
                    + ("" if passed else f" (pass {what}= to set it)")
                )


class _CastSource(Source):
    """``src`` read as ``dtype``: wide integers narrowed to a type that holds all their values
    (found by :func:`_narrowest`), so the cast is exact."""

    def __init__(self, src: Source, dtype: np.dtype) -> None:
        super().__init__(
            src.shape,
            dtype,
            name=src.name,
            dims=src.dims,
            spacing=src.spacing,
            origin=src.origin,
        )
        self._src = src

    def _read(self, box: Any) -> np.ndarray:
        return self._src.read(box).astype(self.dtype)


def _narrowest(src: Source, memory: int, progress: bool) -> np.dtype:
    """The smallest of uint8, uint16 and int16 that holds every value of ``src`` (32/64-bit
    integers, read as float64), else float64: one pass over the source in slabs of at most
    ``memory / 2`` bytes."""
    # A C-order box of at most memory / 2 bytes: whole trailing axes and a run of the first
    # one, or, where one index of an axis is already too large, a run of the next.
    budget, box = memory // 2, [int(n) for n in src.shape]
    for a in range(len(box)):
        inner = math.prod(box[a + 1 :]) * src.dtype.itemsize
        if inner * box[a] <= budget:
            break
        box[a] = max(1, budget // max(inner, 1))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=src.size, unit="", unit_scale=True, desc="scan integer range")
    lo, hi = math.inf, -math.inf
    for b in iter_boxes(src.shape, box):
        part = src.read(b)
        if part.size:
            lo, hi = min(lo, float(part.min())), max(hi, float(part.max()))
        if bar is not None:
            bar.update(part.size)
    if bar is not None:
        bar.close()
    for dt in ("uint8", "uint16", "int16"):
        info = np.iinfo(dt)
        if info.min <= lo and hi <= info.max:
            return np.dtype(dt)
    return np.dtype("float64")


class _ShapeOnly:
    """A field known by its shape only (planning 2n / T-BON bricks reads no data)."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.shape = shape
        self.name = f"a field of shape {shape}"


def _bricks_spec(
    src: Source, kind: str, *, leaf: int, max_steps: int, entropy: dict[str, Any] | None
) -> dict[str, Any]:
    """The bricks layout for an index of ``kind`` on ``src`` (IA reads the entropy samples)."""
    from .index.store_index import check_kind
    from .index.store_index import plan_regions as plan_index_regions

    check_kind(kind)
    ndim = len(src.shape)
    if ndim not in (3, 4):
        raise ValueError(f"the bricks layout stores 3-D or 4-D fields, {src.name} has {ndim} axes")
    leaf = int(leaf)
    if leaf < 1:
        raise ValueError(f"leaf must be at least 1, got {leaf}")
    regions = plan_index_regions(src, kind, leaf=leaf, max_steps=max_steps, entropy=entropy)
    return {
        "name": "bricks",
        "index_kind": kind,
        "cell": [leaf, leaf, leaf],
        "regions": [[a, b, lf[0]] for a, b, lf, _ in regions] if ndim == 4 else [],
    }
