"""The ``voxcast`` command line. Errors print one line ``voxcast: error: …`` and exit 1
(usage errors exit 2)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ._units import MAX_COUNT, format_bytes


def _shape(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(s) for s in text.lower().replace(",", "x").split("x") if s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"shape {text!r} is not like 800x1216x2048") from None


def _names(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def _floats(text: str) -> list[float]:
    try:
        return [float(s) for s in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a comma-separated list of numbers"
        ) from None


def _position(option: str) -> Any:
    def parse(text: str) -> float | int:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{option} {text!r} is not a number") from None
        return int(v) if v.is_integer() else v

    return parse


_at = _position("--at")


def _k_arg(text: str) -> int | str | list[int]:
    if text == "auto":
        return text
    try:
        ks = [int(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"--k {text!r} is not an integer, 'auto' or a list like 2,4") from None
    return ks[0] if len(ks) == 1 else ks


def cmd_convert(a: argparse.Namespace) -> int:
    import voxcast

    priority: list[str | int] | None = None
    if a.priority:
        priority = [int(p) if p.isdigit() else p for p in _names(a.priority)]
    if Path(a.dst).expanduser().exists() and not a.overwrite:
        # The library's message names its keyword; the shell's user needs the flag.
        raise FileExistsError(f"{a.dst}: already exists (pass --overwrite to replace it)")
    store = voxcast.convert(
        a.src,
        a.dst,
        layout=a.layout,
        k=_k_arg(a.k),
        dims=_names(a.dims) if a.dims else None,
        memory=a.memory,
        overwrite=a.overwrite,
        spacing=a.spacing,
        origin=a.origin,
        priority=priority,
        progress=not a.no_progress,
        shape=a.shape,
        dtype=a.dtype,
        order=a.order,
        offset=a.offset,
        dataset=a.dataset,
        variable=a.variable,
        index=a.index,
        leaf=a.leaf,
    )
    print(f"wrote {store.path} ({format_bytes(store.nbytes)} {store.dtype}, layout {store.layout})")
    for kind in store.indexes:
        ix = store.index(kind)
        print(
            f"index {kind}: {format_bytes(ix.size_bytes)}, {ix.num_nodes} nodes, {ix.num_leaves} leaves"
        )
    return 0


def _info(store: Any) -> dict[str, Any]:
    return {
        "path": str(store.path),
        "dims": list(store.dims),
        "shape": list(store.shape),
        "dtype": store.dtype.name,
        "spacing": list(store.spacing),
        "origin": list(store.origin),
        "value_range": store.value_range,
        "layout": store.layout,
        "k": store.k,
        "arrays": store.arrays,
        "source": store.attrs.get("source"),
        "indexes": [_index_info(store, kind) for kind in store.indexes],
    }


def _index_info(store: Any, kind: str) -> dict[str, Any]:
    try:
        ix = store.index(kind)
    except Exception as exc:  # a stale or damaged index is reported, not fatal for `info`
        return {"kind": kind, "error": str(exc)}
    return {
        "kind": kind,
        "size_bytes": ix.size_bytes,
        "num_nodes": ix.num_nodes,
        "num_leaves": ix.num_leaves,
        "regions": ix.regions,
    }


def _open_input(path: str, dataset: str | None = None) -> Any | None:
    """The source `voxcast convert` would read at ``path``, or None where the store reader is
    the one to ask (and to name what is wrong): a voxcast store, an unreadable ``zarr.json``,
    a path that does not exist, and a directory with no readable input in it (an interrupted
    conversion, say). A recognised input's own errors (several DICOM series, a
    missing ``dataset=``) are raised. ``dataset``: an HDF5/Zarr array's path or a DICOM
    series, as for `voxcast convert --dataset`."""
    from .sources import _TIFF_SUFFIXES, _kind_of, open_source, zarr_node_kind

    p = Path(path)
    if not p.exists():
        # `file.h5:/group/array`, as convert reads it: a path inside an existing file.
        head, sep, _ = str(path).partition(":/")
        if sep and Path(head).is_file():
            return open_source(path, dataset=dataset)
        return None
    node = zarr_node_kind(p)
    if node == "voxcast":
        if dataset is not None:
            raise ValueError(f"{path}: --dataset applies to files convert reads, not to stores")
        return None
    if node is None and (p / "zarr.json").exists():
        return None  # unreadable metadata: the store reader says what is wrong with it
    try:
        kind = _kind_of(str(p), False)
    except ValueError:
        return None
    if kind == "voxcast":
        return None
    if kind == "tiffdir" and not any(
        name.lower().endswith(_TIFF_SUFFIXES) for name in os.listdir(p)
    ):
        return None
    return open_source(path, dataset=dataset)


def _open_store(path: str, command: str, **options: Any) -> Any:
    """The voxcast store at ``path``; for any other input `voxcast convert` reads, a one-line
    error that says so and how to convert it (instead of the store reader's complaint about
    missing store metadata)."""
    import voxcast

    src = _open_input(path)
    if src is not None:
        with src:
            what = f"{src.name}, shape {src.shape} {src.dtype}"
        raise ValueError(
            f"{path}: not a voxcast store but {what}; `voxcast {command}` reads stores: "
            f"convert it first (voxcast convert {path} STORE.zarr)"
        )
    return voxcast.open(path, **options)


def _source_info(path: str, dataset: str | None = None) -> dict[str, Any] | None:
    """What `voxcast convert` would read from ``path`` (metadata only), or None for a store
    or a path nothing reads."""
    from .store import _default_dims

    p = Path(path)
    src = _open_input(path, dataset)
    if src is None:
        return None

    with src:
        nd = src.ndim
        # What the store would record: the file's geometry, else convert's defaults.
        return {
            "path": str(p),
            "source": src.name,
            "dims": list(src.dims) if src.dims else list(_default_dims(nd)),
            "shape": list(src.shape),
            "dtype": src.dtype.name,
            "file_dtype": src.file_dtype.name,
            "nbytes": src.nbytes,
            "spacing": list(src.spacing) if src.spacing else [1.0] * nd,
            "origin": list(src.origin) if src.origin else [0.0] * nd,
            "recorded": {"spacing": src.spacing is not None, "origin": src.origin is not None},
        }


def cmd_info(a: argparse.Namespace) -> int:
    import voxcast

    src = _source_info(a.store, a.dataset)
    if src is not None:
        # A file `voxcast convert` reads: what the store would hold, without converting.
        if a.json:
            print(json.dumps(src, indent=2))
            return 0
        dims, rec = src["dims"], src["recorded"]
        print(f"{src['path']}  (not a voxcast store: `voxcast convert` reads it as below)")
        print(f"  source     {src['source']}")
        print(
            "  shape      " + "  ".join(f"{d}={n}" for d, n in zip(dims, src["shape"], strict=True))
        )
        dtype = src["dtype"]
        if src["file_dtype"] != dtype:
            import numpy as np

            from .sources import _wide_int

            wide = _wide_int(np.dtype(src["file_dtype"]))
            dtype = f"{src['file_dtype']} (read as {dtype}" + (
                "; convert stores the smallest integer type holding its range)" if wide else ")"
            )
        print(f"  dtype      {dtype}   size {format_bytes(src['nbytes'])}")
        print(
            f"  spacing    {src['spacing']}{'' if rec['spacing'] else ' (not recorded)'}   "
            f"origin {src['origin']}{'' if rec['origin'] else ' (not recorded)'}"
        )
        print("  world      " + _world_extents(dims, src["shape"], src["origin"], src["spacing"]))
        return 0
    store = voxcast.open(a.store)
    info = _info(store)
    if a.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{info['path']}")
    print(
        "  shape      "
        + "  ".join(f"{d}={s}" for d, s in zip(info["dims"], info["shape"], strict=True))
    )
    print(f"  dtype      {info['dtype']}   size {format_bytes(store.nbytes)}")
    print(f"  spacing    {info['spacing']}   origin {info['origin']}")
    print(
        "  world      "
        + _world_extents(info["dims"], info["shape"], info["origin"], info["spacing"])
    )
    print(f"  values     {info['value_range']}")
    print(f"  layout     {info['layout']}" + (f" (k={info['k']})" if info["k"] else ""))
    if info["source"]:
        print(f"  source     {info['source']}")
    print(f"  arrays     {len(info['arrays'])}")
    for arr in info["arrays"]:
        print(
            f"    {arr['name']:<6} shape {arr['shape']} chunk {arr['chunk']} "
            f"({format_bytes(arr['chunk_bytes'])}) order {arr['order']}"
        )
    for ix in info["indexes"]:
        if "error" in ix:
            print(f"  index      {ix['kind']}: unusable ({ix['error']})")
            continue
        print(
            f"  index      {ix['kind']}: {format_bytes(ix['size_bytes'])}, {ix['num_nodes']} nodes, "
            f"{ix['num_leaves']} leaves ({_regions_text(ix['regions'])})"
        )
    return 0


def _world_extents(dims: Any, shape: Any, origin: Any, spacing: Any) -> str:
    """Each axis's coordinate range, first to last sample (what --world positions address)."""
    return "  ".join(
        f"{d}={o:g}..{o + (n - 1) * sp:g}"
        for d, n, o, sp in zip(dims, shape, origin, spacing, strict=True)
    )


class _FileField:
    """A file `voxcast convert` reads, sliced as it is (box by box, nothing converted): what
    `voxcast slice` needs of a store."""

    def __init__(self, src: Any) -> None:
        from .store import _default_dims

        self.src = src
        self.ndim = src.ndim
        self.shape = src.shape
        # Samples keep the file's type (int32 labels stay int32), booleans read as 0/1 uint8.
        self.dtype = src.dtype if src.file_dtype.kind == "b" else src.file_dtype
        self.dims = tuple(src.dims) if src.dims else _default_dims(src.ndim)
        self.spacing = tuple(src.spacing) if src.spacing else (1.0,) * src.ndim
        self.origin = tuple(src.origin) if src.origin else (0.0,) * src.ndim
        self.last_io = None

    def axis_index(self, axis: str | int) -> int:
        from .store import axis_index

        return axis_index(self.dims, axis)

    def _read(self, sel: list[tuple[int, int, int]]) -> Any:
        out = self.src.read(tuple(slice(start, stop) for start, stop, _ in sel))
        # Exact: the values came from self.dtype (read() checked wide integers).
        return out[tuple(slice(None, None, step) for _, _, step in sel)].astype(self.dtype)

    def slice(self, axis: str | int, at: float, *, resolution: str, t: float | None) -> Any:
        from .store import section

        j = self.axis_index(axis)
        return section(
            self._read, self.shape, self.dims, self.dtype, j, at, resolution=resolution, t=t
        )


def _store_or_field(path: str, dataset: str | None = None) -> Any:
    """The voxcast store at ``path``, or a file convert reads as a :class:`_FileField`."""
    import voxcast

    src = _open_input(path, dataset)
    return voxcast.open(path) if src is None else _FileField(src)


def _grid_position(field: Any, axis: str | int, value: float, option: str, world: bool) -> float:
    """``value`` on ``axis`` as a grid position: converted from world units (origin + index ×
    spacing) with ``--world``; otherwise, outside the grid but inside the axis's world range,
    an error that says ``--world`` reads it so."""
    from .store import world_to_grid

    j = field.axis_index(axis)
    n = field.shape[j]
    if world:
        g = world_to_grid(value, field.origin[j], field.spacing[j])
        # World ends computed in floating point land within rounding of the end samples.
        eps = 1e-9 * max(1, n)
        g = 0.0 if -eps <= g < 0 else (float(n - 1) if n - 1 < g <= n - 1 + eps else g)
        if not 0 <= g <= n - 1:
            lo, hi = sorted((field.origin[j], field.origin[j] + (n - 1) * field.spacing[j]))
            raise IndexError(
                f"{option} {field.dims[j]}={value:g} (world units) is outside axis "
                f"{field.dims[j]!r}, which runs {lo:g}..{hi:g} in world units"
            )
        return g
    if not 0 <= value <= n - 1:
        lo, hi = sorted((field.origin[j], field.origin[j] + (n - 1) * field.spacing[j]))
        if lo <= value <= hi and (lo, hi) != (0.0, float(n - 1)):
            raise IndexError(
                f"{option} {field.dims[j]}={value:g} is outside the grid positions 0..{n - 1}; "
                f"in world units {field.dims[j]} runs {lo:g}..{hi:g}: add --world to give "
                "positions in world units"
            )
    return value


def _world_positions(a: argparse.Namespace, field: Any) -> None:
    """Turns the command's positions (--at, --t, --cut) into grid positions (see
    `_grid_position`), in place."""
    world = bool(getattr(a, "world", False))
    if getattr(a, "at", None) is not None:
        a.at = _grid_position(field, a.axis, a.at, "--at", world)
    if getattr(a, "t", None) is not None and field.ndim == 4:
        if isinstance(a.t, list):
            a.t = [_grid_position(field, 0, t, "--t", world) for t in a.t]
        else:
            a.t = _grid_position(field, 0, a.t, "--t", world)
    if getattr(a, "cut", None) is not None and field.ndim == 4:
        a.cut = {
            k: [_grid_position(field, k, p, "--cut", world) for p in v]
            if isinstance(v, list)
            else _grid_position(field, k, v, "--cut", world)
            for k, v in a.cut.items()
        }


def cmd_slice(a: argparse.Namespace) -> int:
    import time

    from .imaging import save_slice

    store = _store_or_field(a.store, a.dataset)
    _world_positions(a, store)
    t0 = time.perf_counter()
    j = store.axis_index(a.axis)
    if a.t is not None and store.ndim != 4:
        raise ValueError(f"--t applies to 4-D stores; this store is {store.ndim}-D")
    fixed = {j} | ({0} if a.t is not None else set())
    image = Path(a.output).suffix.lower() == ".png"
    if image and store.ndim - len(fixed) != 2:
        if store.ndim == 4 and j == 0:
            hint = f"slice a spatial axis at that time, e.g. --axis z --at 10 --t {a.at:g}"
        elif store.ndim == 4:
            hint = "give --t for one time step, e.g. --t 0"
        else:
            hint = "write .npy or .tif instead"
        raise ValueError(
            f"a PNG needs a 2-D section, but {store.dims[j]}={a.at:g} of this {store.ndim}-D "
            f"store is {store.ndim - len(fixed)}-D: {hint}"
        )
    step = 2 if a.resolution == "half" else 1
    spacing = tuple(s * step for i, s in enumerate(store.spacing) if i not in fixed)
    if isinstance(a.t, list):
        return _slice_series(a, store, j, a.t, spacing)
    data = store.slice(a.axis, a.at, resolution=a.resolution, t=a.t)
    save_slice(
        data,
        a.output,
        cmap=a.cmap,
        window=a.window,
        level=a.level,
        vmin=a.vmin,
        vmax=a.vmax,
        pixel_spacing=(spacing[-2], spacing[-1])
        if data.ndim >= 2 and a.aspect == "physical"
        else None,
    )
    io = store.last_io
    at_t = "" if a.t is None else f" {store.dims[0]}={a.t:g}"
    head = f"{a.output}: {store.dims[j]}={a.at:g}{at_t} {a.resolution} {tuple(data.shape)} in "
    if io is None:
        print(
            f"{head}{(time.perf_counter() - t0) * 1e3:.2f} ms, read from {store.src.name} "
            "(not a voxcast store)"
        )
        return 0
    print(
        f"{head}{io.elapsed_secs * 1e3:.2f} ms, read {format_bytes(io.bytes_read)} in "
        f"{io.requests} requests (effectiveness {io.effectiveness:.2f}, contiguity "
        f"{io.contiguity:.3g})"
    )
    return 0


#: The most memory the sections of a time series may take while they are collected.
SERIES_MAX_BYTES = 1 << 30


def _slice_series(
    a: argparse.Namespace, store: Any, j: int, times: list[float], spacing: tuple[float, ...]
) -> int:
    """``voxcast slice --t START:STOP``: the section at each time, as one animated GIF, PNG
    frames (one display range for all, so they compare) or one ``.npy``/``.tif`` stack."""
    import numpy as np

    from .imaging import gif_frame, save_animation, save_slice, slice_image, window_to_range

    _check_times(times, store.shape[0])
    out = Path(a.output)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".png", ".npy", ".tif", ".tiff"):
        raise ValueError(f"{out}: output must end in .gif, .png, .npy or .tif")
    fixed_axes = {0, j}
    plane = [n for i, n in enumerate(store.shape) if i not in fixed_axes]
    if a.resolution == "half":
        plane = [n // 2 if n > 1 else n for n in plane]
    need = len(times) * int(np.prod(plane)) * 4
    if need > SERIES_MAX_BYTES:
        raise ValueError(
            f"{out}: {len(times)} sections of {'x'.join(map(str, plane))} would hold "
            f"{format_bytes(need)} while collected (at most {format_bytes(SERIES_MAX_BYTES)}); "
            "take fewer times"
        )
    sections = [store.slice(a.axis, a.at, resolution=a.resolution, t=t) for t in times]
    stack = np.stack(sections)
    if suffix in (".npy", ".tif", ".tiff"):
        save_slice(stack, out, pixel_spacing=(spacing[-2], spacing[-1]))
        print(f"{out}: {store.dims[j]}={a.at:g} at {len(times)} times, stack {stack.shape}")
        return 0
    lo, hi = window_to_range(stack, window=a.window, level=a.level, vmin=a.vmin, vmax=a.vmax)
    images = [
        slice_image(
            sec,
            cmap=a.cmap,
            vmin=lo,
            vmax=hi,
            pixel_spacing=(spacing[-2], spacing[-1]) if a.aspect == "physical" else None,
        )
        for sec in sections
    ]
    if suffix == ".gif":
        save_animation([gif_frame(im) for im in images], out, fps=a.fps)
        print(f"wrote {out}: {store.dims[j]}={a.at:g} at {len(times)} times, {a.fps:g} fps")
        return 0
    from .imaging import save_image

    for i, im in enumerate(images):
        save_image(im, out.with_name(f"{out.stem}_{i:03d}{out.suffix}"))
    print(
        f"wrote {out.stem}_000{out.suffix} .. {out.stem}_{len(images) - 1:03d}{out.suffix}: "
        f"{store.dims[j]}={a.at:g} at {len(times)} times (display range {lo:g}..{hi:g})"
    )
    return 0


def _cut_sweep(cut: dict[str, Any] | None) -> tuple[str, list[float]] | None:
    """The axis and positions of ``--cut AXIS=START:STOP[:STEP]``; ``None`` for one cut."""
    if not cut:
        return None
    ((axis, value),) = cut.items()
    return (axis, value) if isinstance(value, list) else None


def _frame_series(a: argparse.Namespace) -> list[tuple[str, Any, Any]] | None:
    """Per frame of a ``--t`` or ``--cut`` START:STOP range: (label, t, cut); None without one."""
    if isinstance(a.t, list):
        return [(f"t {t:g} ", t, a.cut) for t in a.t]
    sweep = _cut_sweep(a.cut)
    if sweep is None:
        return None
    axis, positions = sweep
    return [(f"{axis}={p:g} ", a.t, {axis: p}) for p in positions]


def _check_range(positions: list[float], last: int, flag: str, what: str) -> None:
    """A START:STOP range (``flag`` as given, e.g. ``--t `` or ``--cut x=``) checked whole
    against positions 0..``last`` of ``what``, before the first frame or mesh is made."""
    if positions[0] < 0 or positions[-1] > last:
        raise ValueError(
            f"{flag}{positions[0]:g}:{positions[-1]:g} reaches outside the store's {what} 0..{last}"
        )


def _check_sweep(store: Any, axis: str, positions: list[float]) -> None:
    """A ``--cut AXIS=START:STOP`` range checked whole."""
    j = store.axis_index(axis)
    _check_range(positions, store.shape[j] - 1, f"--cut {axis}=", f"{store.dims[j]} range")


def _check_times(times: list[float], steps: int) -> None:
    """A ``--t START:STOP`` range checked whole."""
    _check_range(times, steps - 1, "--t ", "time steps")


def _positions(text: str, flag: str, what: str, shown: str | None = None) -> float | list[float]:
    """``12.5`` → that position; ``0:79`` or ``0:79:0.5`` → the positions from START to STOP
    (included) by STEP. ``flag``, ``what`` and ``shown`` (the whole argument, default ``text``)
    name the option in errors."""
    parts = text.split(":")
    text = text if shown is None else shown
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        nums = []
    if not 1 <= len(nums) <= 3:
        raise argparse.ArgumentTypeError(f"{flag} {text!r} is not {what} or START:STOP[:STEP]")
    if len(nums) == 1:
        return nums[0]
    start, stop = nums[0], nums[1]
    step = nums[2] if len(nums) == 3 else 1.0
    if not (step > 0 and stop >= start) or not all(map(math.isfinite, nums)):
        raise argparse.ArgumentTypeError(
            f"{flag} {text!r}: needs STOP >= START and a positive STEP"
        )
    span = (stop - start) / step
    if not span < MAX_POSITIONS:
        raise argparse.ArgumentTypeError(
            f"{flag} {text!r} gives more than {MAX_POSITIONS} positions; take a larger STEP"
        )
    count = math.floor(span + 1e-9) + 1
    # The last position is STOP itself when the steps reach it (start + n · step rounds past
    # it: 0 + 3 × 0.1 = 0.30000000000000004, beyond a grid whose last world position is 0.3).
    out = [start + i * step for i in range(count)]
    if abs(out[-1] - stop) <= 1e-9 * max(abs(step), abs(stop)):
        out[-1] = stop
    return out


#: The most positions a START:STOP[:STEP] range may give (each is a frame or a mesh).
MAX_POSITIONS = 100_000


def _t_arg(text: str) -> float | list[float]:
    """``12.5`` → that time; ``0:79`` or ``0:79:0.5`` → the times from START to STOP (included)
    by STEP."""
    return _positions(text, "--t", "a time")


def world_help(options: str) -> str:
    """--world's help for a command whose positions are ``options``."""
    return (
        f"positions ({options}) in world units, origin + index × spacing (the store's "
        "coordinates, e.g. degrees of latitude), instead of grid positions"
    )


def _cut_or_series(text: str) -> dict[str, float | list[float]]:
    """``--cut y=300`` or ``t=12.5``; also ``t=0:79[:STEP]`` for one cut per position."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip() or not value.strip():
        raise argparse.ArgumentTypeError(
            f"--cut {text!r} is not like y=300, t=12.5 or t=0:79[:STEP]"
        )
    return {name.strip(): _positions(value, "--cut", f"like {name.strip()}=300", text)}


def _count_arg(text: str) -> int:
    """A non-negative integer option."""
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a non-negative integer")
    if n > MAX_COUNT:
        raise argparse.ArgumentTypeError(f"{text!r} is too large (at most {MAX_COUNT})")
    return n


def _value_range_arg(text: str) -> tuple[float, float]:
    """``--value-range 0,255``: two finite numbers, low first."""
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        lo = hi = math.nan
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise argparse.ArgumentTypeError(f"--value-range {text!r} is not LO,HI with LO < HI")
    return lo, hi


def _nan_arg(text: str) -> float | str:
    """``--nan 0`` (a finite value) or ``--nan transparent``."""
    if text == "transparent":
        return text
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"--nan {text!r} is not a finite number or 'transparent'")
    return v


def _shading_arg(text: str) -> dict[str, float]:
    """``--lighting specular=0.4,shininess=30`` → the coefficients (checked by the renderer)."""
    out: dict[str, float] = {}
    for part in text.split(","):
        name, sep, value = part.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"--lighting {text!r} is not like specular=0.4,shininess=30"
            ) from None
    return out


def cmd_iso(a: argparse.Namespace) -> int:
    import time

    import voxcast

    from ._units import finite_range
    from .iso import check_half_shape

    source, geometry = _store_or_file(a.store, a.dataset, "iso")
    if not isinstance(source, voxcast.Store):
        # A file: the in-memory marching cubes at the file's spacing and origin.
        if a.cut is not None:
            raise ValueError(f"{a.store}: --cut applies to 4-D stores (convert the file first)")
        if a.resolution == "half":
            from .store import HALF, half_grid

            check_half_shape(source.shape, "the volume")
            sp = geometry.get("spacing") or (1.0,) * source.ndim
            org = geometry.get("origin") or (0.0,) * source.ndim
            _, sp, org = half_grid(source.shape, sp, org)
            source, geometry = source[HALF, HALF, HALF], {"spacing": sp, "origin": org}
        t0 = time.perf_counter()
        mesh = voxcast.marching_cubes(source, a.level, closed=a.closed, **geometry)
        secs = time.perf_counter() - t0
        mesh.save(a.output)
        half = ", half resolution" if a.resolution == "half" else ""
        print(
            f"{a.output}: level {a.level:g}: {mesh.num_faces} triangles, {mesh.num_vertices} "
            f"vertices in {secs:.2f} s (the file in memory{half})"
        )
        print("  " + _mesh_measures(mesh, a.level, finite_range(source)))
        return 0
    store = source
    if a.cut is not None and store.ndim != 4:
        raise ValueError(f"{a.store}: --cut applies to 4-D stores; this store is {store.ndim}-D")
    _world_positions(a, store)
    index: Any = "auto" if a.index is None else (None if a.index == "none" else a.index)
    series = a.cut is not None and isinstance(next(iter(a.cut.values())), list)
    if series:
        return _iso_series(a, store, index)
    cut = "" if a.cut is None else " cut " + ", ".join(f"{k}={v:g}" for k, v in a.cut.items())
    t0 = time.perf_counter()
    mesh = store.isosurface(
        a.level,
        cut=a.cut,
        index=index,
        fetch_depth=a.fetch_depth,
        resolution=a.resolution,
        closed=a.closed,
    )
    secs = time.perf_counter() - t0
    mesh.save(a.output)
    print(_iso_line(a.output, a.level, cut, mesh, secs, store, a.resolution))
    # An empty mesh is explained by the range the query trusted: its index's, if it used one.
    q = store.last_query or {}
    rng = q.get("index_value_range") if q.get("index") else store.value_range
    print("  " + _mesh_measures(mesh, a.level, rng))
    return 0


def _iso_line(
    name: Any, level: float, cut: str, mesh: Any, secs: float, store: Any, resolution: str
) -> str:
    """One mesh's line: its size, its time and how the query read the store."""
    q = store.last_query or {}
    via = (
        f" via the {q['index']} index ({q.get('active_leaves', 0)} active leaves, "
        f"{format_bytes(int(q.get('bytes_read', 0)))} read)"
        if q.get("index")
        else " (half resolution: every other sample read, without an index)"
        if resolution == "half"
        else " (closed: the whole cut volume read, without an index)"
        if q.get("closed")
        else " (no index: the whole cut volume read)"
    )
    return (
        f"{name}: level {level:g}{cut}: {mesh.num_faces} triangles, {mesh.num_vertices} vertices "
        f"in {secs:.2f} s{via}"
    )


def _iso_series(a: argparse.Namespace, store: Any, index: Any) -> int:
    """``voxcast iso --cut t=0:79[:STEP]``: one mesh per position, ``NAME_000.EXT`` on. Every
    position is checked before the first mesh is made, so a bad range writes nothing."""
    import time

    ((axis, positions),) = a.cut.items()
    _check_sweep(store, axis, positions)
    out = Path(a.output)
    paths = [out.with_name(f"{out.stem}_{i:03d}{out.suffix}") for i in range(len(positions))]
    total = 0.0
    for path, pos in zip(paths, positions, strict=True):
        t0 = time.perf_counter()
        mesh = store.isosurface(
            a.level,
            cut={axis: pos},
            index=index,
            fetch_depth=a.fetch_depth,
            resolution=a.resolution,
            closed=a.closed,
        )
        secs = time.perf_counter() - t0
        total += secs
        mesh.save(path)
        print(_iso_line(path, a.level, f" cut {axis}={pos:g}", mesh, secs, store, a.resolution))
    print(
        f"wrote {paths[0].name} .. {paths[-1].name}: {len(paths)} meshes at level {a.level:g}, "
        f"{axis}={positions[0]:g}..{positions[-1]:g}, in {total:.2f} s"
    )
    return 0


def _mesh_measures(mesh: Any, level: float, value_range: Any) -> str:
    """Area, and the enclosed volume where the surface is closed (world units); for an empty
    mesh, why (``value_range``: the data's finite (min, max), if known)."""
    if not mesh.num_faces:
        if value_range is not None and not (value_range[0] <= level <= value_range[1]):
            return (
                f"empty: the level is outside the values ({value_range[0]:g}..{value_range[1]:g})"
            )
        return "empty: no cube has samples on both sides of the level"
    text = f"area {mesh.area():.6g}"
    if mesh.is_watertight():
        return text + f", closed, encloses a volume of {mesh.volume():.6g}"
    return text + ", open (it meets the volume's boundary or missing samples): no enclosed volume"


def _size(text: str) -> tuple[int, int]:
    try:
        parts = [int(s) for s in text.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < 1:
        raise argparse.ArgumentTypeError(f"--size {text!r} is not like 512 or 1024x768")
    return parts[0], parts[1]


def _transfer_function(text: str) -> Any:
    from .rendering import TransferFunction

    if text.startswith("preset:"):
        return TransferFunction.preset(text[len("preset:") :])
    if text in TransferFunction.PRESETS:
        return TransferFunction.preset(text)
    return TransferFunction.load(text)


def _store_or_file(
    path: str, dataset: str | None = None, what: str = "render"
) -> tuple[Any, dict[str, Any]]:
    """A voxcast store, or any input `voxcast convert` reads (loaded into memory), with the
    geometry the file records (spacing, origin: the store carries its own). ``what`` the
    command is for (``"render"`` or ``"iso"``), in the error for files that are not 3-D."""
    import voxcast

    if not Path(path).exists():
        raise FileNotFoundError(f"{path}: no such store or file")
    src = _open_input(path, dataset)
    if src is None:
        return voxcast.open(path), {}
    with src:
        if src.ndim == 4:
            verb, takes = ("renders", "--t / --cut") if what == "render" else ("meshes", "--cut")
            raise ValueError(
                f"{src.name}: has shape {src.shape}; a 4-D file {verb} after `voxcast convert` "
                f"(a store takes {takes})"
            )
        if src.ndim != 3:
            needs = "rendering needs" if what == "render" else "isosurfaces need"
            raise ValueError(f"{src.name}: has shape {src.shape}; {needs} a 3-D volume")
        geometry = {"spacing": src.spacing, "origin": src.origin}
        return src.read(), geometry


#: The most memory an animated GIF's frames may take while they are collected.
GIF_MAX_BYTES = 1 << 30


def cmd_render(a: argparse.Namespace) -> int:
    import time

    from .imaging import gif_frame, save_animation, save_image
    from .rendering import Renderer

    out = Path(a.output)
    series = _frame_series(a)
    if series is not None and a.orbit is not None:
        raise ValueError("--t or --cut START:STOP animates with a fixed camera; leave out --orbit")
    frames = len(series) if series is not None else 1 if a.orbit is None else a.orbit
    if frames < 1:
        raise ValueError(f"--orbit needs at least 1 frame, got {frames}")
    if not (a.fps > 0):
        raise ValueError(f"--fps must be positive, got {a.fps:g}")
    animate = out.suffix.lower() == ".gif"
    if not animate and out.suffix.lower() not in (".png", ".npy"):
        raise ValueError(f"{out}: output must end in .png, .npy or .gif (an animation)")
    # A GIF's frames are kept (one byte a pixel) until it is written.
    gif_bytes = frames * a.size[0] * a.size[1]
    if animate and gif_bytes > GIF_MAX_BYTES:
        raise ValueError(
            f"{out}: {frames} frames of {a.size[0]}x{a.size[1]} would hold "
            f"{format_bytes(gif_bytes)} until the GIF is written (at most "
            f"{format_bytes(GIF_MAX_BYTES)}); render fewer or smaller frames, or PNG frames"
        )
    source, geometry = _store_or_file(a.store, a.dataset)
    if getattr(source, "ndim", 0) == 4:
        _world_positions(a, source)
        series = _frame_series(a)  # in grid positions now
        if isinstance(a.t, list):
            _check_times(a.t, source.shape[0])
        elif (sweep := _cut_sweep(a.cut)) is not None:
            _check_sweep(source, *sweep)
    elif _cut_sweep(a.cut) is not None:
        raise ValueError(f"{a.store}: --cut applies to 4-D stores")
    t0 = time.perf_counter()

    def prepare(i: int) -> Renderer:
        _, t, cut = series[i] if series is not None else ("", a.t, a.cut)
        return Renderer(
            source,
            t=t,
            cut=cut,
            leaf_size=a.leaf,
            memory=a.memory,
            nan=a.nan,
            resolution=a.resolution,
            value_range=a.value_range,
            **geometry,
        )

    r = prepare(0)
    prep = time.perf_counter() - t0
    tf = _transfer_function(a.tf) if a.tf else None
    opts: dict[str, Any] = {
        "size": a.size,
        "shading": a.lighting if a.lighting is not None else a.shading,
        "accel": not a.reference,
        "sampling_rate": a.sampling_rate,
        "threads": a.threads,
        "background": a.background,
    }
    gif: list[Any] = []
    for i in range(frames):
        az = a.azimuth + (360.0 * i / frames if series is None else 0.0)
        if series is not None and i > 0:
            # The next time step or cut: its volume (the store's value range, so colours hold
            # still).
            r = prepare(i)
        cam = r.camera(azimuth=az, elevation=a.elevation, zoom=a.zoom, projection=a.projection)
        img, st = r.render(cam, tf, return_stats=True, **opts)
        if animate:
            gif.append(gif_frame(img, a.background))
            name = f"{out} frame {i + 1}/{frames}"
        else:
            path = out if frames == 1 else out.with_name(f"{out.stem}_{i:03d}{out.suffix}")
            save_image(img, path)
            name = str(path)
        when = series[i][0] if series is not None else ""
        reads = f", {st.brick_reads()}" if st.bricks_loaded else ""
        print(
            f"{name}: {img.shape[1]}x{img.shape[0]} {when}azimuth {az:g} elevation {a.elevation:g} in "
            f"{st.frame_secs * 1e3:.1f} ms ({st.kernel}, {st.mode}, k={st.k}, {st.threads} threads, "
            f"{st.num_samples / 1e6:.2f} M samples{reads})"
        )
    if animate:
        save_animation(gif, out, fps=a.fps)
        print(f"wrote {out}: {frames} frames at {a.fps:g} fps")
    how = f"out of core, {format_bytes(r.nbytes)} brick pool" if r.paged else "in memory"
    res = ", half resolution" if a.resolution == "half" else ""
    print(f"prepared {r.shape} {r.dtype} volume ({how}{res}) in {prep:.2f} s")
    return 0


def _regions_text(regions: list[dict[str, Any]]) -> str:
    """An index's temporal regions, e.g. ``t 0..19 leaf 19x16x16x16 ratio 3.80; …``."""
    return "; ".join(
        f"t {r['start']}..{r['end']} leaf {'x'.join(str(v) for v in r['leaf'])}"
        + (f" ratio {r['ratio']:.2f}" if r.get("ratio") is not None else "")
        for r in regions
    )


def cmd_index(a: argparse.Namespace) -> int:
    from .index.store_index import KINDS

    # Builds read each block about once: a block cache would only add to --memory.
    store = _open_store(a.store, "index", cache_bytes=0)
    for kind in KINDS if a.kind == "all" else (a.kind,):
        ix = store.build_index(kind, leaf=a.leaf, memory=a.memory, progress=not a.no_progress)
        print(
            f"{ix.path}: {kind} index, {format_bytes(ix.size_bytes)}, {ix.num_nodes} nodes, "
            f"{ix.num_leaves} leaves, built in {ix.build_secs:.1f} s [{_regions_text(ix.regions)}]"
        )
    return 0


def cmd_calibrate(a: argparse.Namespace) -> int:
    from .device import calibrate, profile_path

    prof = calibrate(a.directory, file_bytes=a.size, secs_per_depth=a.seconds, save=not a.dry_run)
    print(f"bandwidth {prof['bandwidth_bytes_per_sec'] / 1e9:.2f} GB/s ({prof['source']})")
    for qd, rps in prof["reads_per_sec"]:
        print(
            f"  queue depth {qd:>3}: {rps:>10.0f} reads/s of 4 KiB ({1e6 * qd / rps:.1f} µs each)"
        )
    if not a.dry_run:
        print(f"saved {profile_path()}")
    return 0


def cmd_demo(a: argparse.Namespace) -> int:
    from .demo import run_demo

    return run_demo(Path(a.out), quick=a.quick)


def cmd_datasets(a: argparse.Namespace) -> int:
    from .datasets import DATASETS

    for name, desc in DATASETS.items():
        print(f"{name:<22} {desc}")
    return 0


def cmd_bench(a: argparse.Namespace, rest: list[str]) -> int:
    if a.which in ("slicing", "iso", "index", "render"):
        import importlib

        args = list(rest)
        if a.json:
            args += ["--json", a.json]
        module = importlib.import_module(f".bench.{a.which}", __package__)
        return int(module.main(args) or 0)
    raise ValueError(f"unknown benchmark {a.which!r}")


#: `--dataset` of the commands that also read files.
DATASET_HELP = "a file's HDF5/Zarr array path or DICOM series (number or UID), as for convert"


def build_parser() -> argparse.ArgumentParser:
    from .convert import LAYOUTS

    p = argparse.ArgumentParser(
        prog="voxcast",
        description=(
            "Out-of-core slicing, isosurfaces and volume rendering of 3-D/4-D fields, "
            "in stores that are plain Zarr v3."
        ),
    )
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("convert", help="convert a field into a voxcast store")
    c.add_argument(
        "src",
        help="input: .npy, raw, .nii[.gz], .nrrd, .h5, .zarr, .nc, .tif, a TIFF directory or a "
        "DICOM series (its directory)",
    )
    c.add_argument("dst", help="store directory to create")
    c.add_argument("--layout", default="component", choices=LAYOUTS)
    c.add_argument(
        "--k", default="2", help="component parameter k (default 2); tuned also takes 'auto' or 2,4"
    )
    c.add_argument("--dims", help="axis names, comma-separated, numpy order (e.g. t,z,y,x)")
    c.add_argument(
        "--priority", help="lexicographic axis priority, slowest first (names or indices)"
    )
    c.add_argument(
        "--memory", default=None, help="conversion memory budget, e.g. 512M (default 1G)"
    )
    c.add_argument("--spacing", type=_floats, help="voxel spacing per axis, comma-separated")
    c.add_argument(
        "--origin",
        type=_floats,
        help="world position of the first sample per axis, comma-separated",
    )
    c.add_argument(
        "--shape", type=_shape, help="raw input: shape in numpy order, e.g. 800x1216x2048"
    )
    c.add_argument("--dtype", help="raw input: dtype, e.g. uint8 or >u2")
    c.add_argument("--order", default="C", choices=("C", "F"), help="raw input: C or F order")
    c.add_argument("--offset", type=int, default=0, help="raw input: header bytes to skip")
    c.add_argument(
        "--dataset",
        help="HDF5/Zarr group: the array's path; DICOM: the series number or UID",
    )
    c.add_argument("--variable", help="NetCDF: the variable")
    c.add_argument("--overwrite", action="store_true", help="replace an existing destination")
    c.add_argument("--no-progress", action="store_true")
    c.add_argument(
        "--index",
        choices=("ia", "2n", "tbon"),
        help="build this isosurface index after converting (bricks: lay bricks out for it)",
    )
    c.add_argument("--leaf", type=int, default=16, help="bricks: spatial brick/leaf size")
    c.set_defaults(fn=cmd_convert)

    i = sub.add_parser(
        "info", help="describe a store, or a file convert reads (without converting)"
    )
    i.add_argument("store")
    i.add_argument("--json", action="store_true")
    i.add_argument(
        "--dataset",
        help=DATASET_HELP,
    )
    i.set_defaults(fn=cmd_info)

    s = sub.add_parser("slice", help="write an axis-aligned slice as PNG, TIFF or .npy")
    s.add_argument("store", help="a voxcast store, or a file `voxcast convert` reads (as it is)")
    s.add_argument("--axis", required=True, help="axis name (x, y, z, t) or index")
    s.add_argument("--at", required=True, type=_at, help="position; fractional values interpolate")
    s.add_argument(
        "--world",
        action="store_true",
        help=world_help("--at, --t"),
    )
    s.add_argument(
        "--t",
        type=_t_arg,
        help="4-D stores: also fix the time axis (a 2-D section at that time; fractional "
        "values interpolate), or START:STOP[:STEP] for the section over time: an animated "
        ".gif, PNG frames with one display range, or a .npy/.tif stack",
    )
    s.add_argument(
        "--fps", type=float, default=12.0, help="frames per second of a .gif (default 12)"
    )
    s.add_argument("--resolution", default="full", choices=("full", "half"))
    s.add_argument(
        "--dataset",
        help=DATASET_HELP,
    )
    s.add_argument("-o", "--output", required=True, help="out.png, out.tif or out.npy")
    s.add_argument(
        "--aspect",
        default="physical",
        choices=("physical", "sample"),
        help="PNG pixel aspect: physical (square pixels in world units: the axis with the "
        "larger spacing is stretched; default) or sample (one pixel per sample); .tif records "
        "the spacing as its resolution with physical",
    )
    s.add_argument("--cmap", default="gray", help="matplotlib colormap for PNG (default gray)")
    s.add_argument("--window", type=float, help="display window width (with --level)")
    s.add_argument("--level", type=float, help="display window centre (with --window)")
    s.add_argument("--vmin", type=float)
    s.add_argument("--vmax", type=float)
    s.set_defaults(fn=cmd_slice)

    iso = sub.add_parser(
        "iso",
        help="write the isosurface of a store (or of any 3-D file convert reads) or of a 4-D "
        "cut as a mesh file",
    )
    iso.add_argument("store", help="a voxcast store, or a file (read into memory)")
    iso.add_argument("--level", required=True, type=float, help="isovalue in data units")
    iso.add_argument(
        "--dataset",
        help=DATASET_HELP,
    )
    iso.add_argument(
        "--cut",
        type=_cut_or_series,
        help="hyperplane cut of a 4-D store, e.g. y=300 or t=12.5; or AXIS=START:STOP[:STEP] "
        "for one mesh per position (STOP included; default step 1), written as NAME_000.EXT, "
        "NAME_001.EXT, …",
    )
    iso.add_argument("--world", action="store_true", help=world_help("--cut"))
    iso.add_argument("-o", "--output", required=True, help="mesh.glb, .ply, .obj, .vtp or .stl")
    iso.add_argument(
        "--index",
        choices=("ia", "2n", "tbon", "none"),
        help="index to use (default: the store's, if it has one; none = read the whole cut)",
    )
    iso.add_argument(
        "--fetch-depth",
        type=_count_arg,
        default=2,
        help="delayed-fetching tree level: the active leaves of each subtree this deep are "
        "read in one storage-ordered plan (default 2)",
    )
    iso.add_argument(
        "--closed",
        action="store_true",
        help="close the surface where the region above the level meets the volume's boundary "
        "(a solid for 3-D printing, an enclosed volume; read without an index)",
    )
    iso.add_argument(
        "--resolution",
        default="full",
        choices=("full", "half"),
        help="half: from every other sample per axis (an eighth of the data, no index; a quick "
        "look at a large volume; default full)",
    )
    iso.set_defaults(fn=cmd_iso)

    rd = sub.add_parser("render", help="ray-cast a store (or a volume file) to PNG")
    rd.add_argument("store", help="store directory, or a file `voxcast convert` reads")
    rd.add_argument(
        "-o",
        "--output",
        required=True,
        help="frame.png (or .npy); with --orbit N, frame_000.png ... or one animated turn.gif",
    )
    rd.add_argument("--azimuth", type=float, default=30.0, help="degrees about +z (default 30)")
    rd.add_argument("--elevation", type=float, default=20.0, help="degrees (default 20)")
    rd.add_argument("--zoom", type=float, default=1.0)
    rd.add_argument("--projection", choices=("perspective", "orthographic"), default="perspective")
    rd.add_argument(
        "--tf", help="preset:NAME (or NAME) or a transfer-function JSON file (default preset:ramp)"
    )
    g = rd.add_mutually_exclusive_group()
    g.add_argument(
        "--t",
        type=_t_arg,
        help="time step of a 4-D store (fractional interpolates), or START:STOP[:STEP] for one "
        "frame per time (STOP included; default step 1) with a fixed camera",
    )
    g.add_argument(
        "--cut",
        type=_cut_or_series,
        help="hyperplane cut of a 4-D store, e.g. x=100; or AXIS=START:STOP[:STEP] for one "
        "frame per position (STOP included) with a fixed camera",
    )
    rd.add_argument("--world", action="store_true", help=world_help("--t, --cut"))
    rd.add_argument(
        "--value-range",
        type=_value_range_arg,
        metavar="LO,HI",
        help="the data's value range, for transfer functions given relative to it (default: the "
        "range the store recorded when converted; another Zarr writer leaves that stale)",
    )
    rd.add_argument(
        "--nan",
        type=_nan_arg,
        metavar="VALUE|transparent",
        help="render NaN/infinite (missing) samples as VALUE, e.g. one the transfer function "
        "leaves transparent, or as absent with 'transparent' (cells touching one add nothing; "
        "default: they are an error)",
    )
    rd.add_argument("--size", type=_size, default=(512, 512), help="WxH or N (default 512x512)")
    rd.add_argument(
        "--resolution",
        default="full",
        choices=("full", "half"),
        help="half: every other sample per axis (an eighth of the data; from a component store "
        "one component), a quick look at a large volume (default full)",
    )
    rd.add_argument(
        "--dataset",
        help=DATASET_HELP,
    )
    rd.add_argument("--orbit", type=int, help="render N frames over a full turn")
    rd.add_argument(
        "--fps", type=float, default=12.0, help="frames per second of a .gif (default 12)"
    )
    rd.add_argument("--shading", action="store_true", help="Blinn-Phong gradient shading")
    rd.add_argument(
        "--lighting",
        type=_shading_arg,
        metavar="K=V,..",
        help="shading coefficients (implies --shading), e.g. specular=0.4,shininess=30: ambient, "
        "diffuse, specular, shininess (defaults 0.1, 0.7, 0.2, 10)",
    )
    rd.add_argument(
        "--sampling-rate", type=float, default=1.0, help="samples per voxel (default 1)"
    )
    rd.add_argument("--reference", action="store_true", help="reference mode (no acceleration)")
    rd.add_argument("--threads", type=int, help="stage-2 workers (default: all cores)")
    rd.add_argument("--leaf", type=int, default=8, help="min/max tree leaf edge (default 8)")
    rd.add_argument(
        "--memory",
        default="1G",
        help="budget for the prepared volume; larger stores render out of core, through a "
        "block cache of a quarter of it more (default 1G)",
    )
    rd.add_argument(
        "--background",
        type=_floats,
        default=[0.0, 0.0, 0.0, 1.0],
        help="r,g,b[,a] in 0..1 (default black)",
    )
    rd.set_defaults(fn=cmd_render)

    ix = sub.add_parser("index", help="build an isosurface index inside a store")
    ix.add_argument("store")
    ix.add_argument("--kind", default="ia", choices=("ia", "2n", "tbon", "all"), help="default: ia")
    ix.add_argument(
        "--leaf", type=int, help="spatial leaf size (default: the store's bricks, or 16)"
    )
    ix.add_argument("--memory", default="512M", help="memory for reading the field (default 512M)")
    ix.add_argument("--no-progress", action="store_true")
    ix.set_defaults(fn=cmd_index)

    cal = sub.add_parser("calibrate", help="measure this machine's disk for the tuned layout")
    cal.add_argument("directory", nargs="?", default=".", help="where stores will live (default .)")
    cal.add_argument("--size", default="1G", help="scratch file size (default 1G)")
    cal.add_argument("--seconds", type=float, default=0.5, help="seconds per queue depth")
    cal.add_argument("--dry-run", action="store_true", help="measure, do not save")
    cal.set_defaults(fn=cmd_calibrate)

    d = sub.add_parser("demo", help="build the default stores, slice them, print timings")
    d.add_argument("--out", default="out/demo", help="output directory (default out/demo)")
    d.add_argument("--quick", action="store_true", help="smaller data (for tests)")
    d.set_defaults(fn=cmd_demo)

    ds = sub.add_parser("datasets", help="list the embedded datasets")
    ds.set_defaults(fn=cmd_datasets)

    # No help option of its own: `voxcast bench slicing --help` reaches the benchmark's parser.
    b = sub.add_parser(
        "bench",
        help="benchmarks (`voxcast bench slicing|iso|index|render --help`)",
        add_help=False,
    )
    b.add_argument("which", choices=("slicing", "iso", "index", "render"))
    b.add_argument("--json", help="write results as JSON here")
    b.set_defaults(fn=None)
    return p


class _Terminated(BaseException):
    """SIGTERM, raised in the main thread so that cleanup runs (temporary files and stores are
    removed) instead of Python's default of dying on the spot."""


def _on_sigterm(signum: int, frame: Any) -> None:
    raise _Terminated


def main(argv: Sequence[str] | None = None) -> int:
    import signal

    try:
        signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread (main() called from a thread): keep the default
        pass
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if args.command != "bench" and rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    try:
        if args.command == "bench":
            return cmd_bench(args, rest)
        return int(args.fn(args))
    except KeyboardInterrupt:
        print("voxcast: interrupted", file=sys.stderr)
        return 130
    except _Terminated:
        print("voxcast: terminated", file=sys.stderr)
        return 143
    except BrokenPipeError:
        # The reader went away (`voxcast info STORE | head`): stop quietly like other Unix
        # tools, and keep Python from reporting the flush of the closed pipe at exit.
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):  # stdout is not a file (captured, replaced)
            pass
        return 141
    except (
        OSError,
        ValueError,
        TypeError,
        IndexError,
        KeyError,
        ImportError,
        OverflowError,
        EOFError,
    ) as exc:
        print(f"voxcast: error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:
        from .errors import VoxcastError

        if isinstance(exc, VoxcastError):
            print(f"voxcast: error: {exc}", file=sys.stderr)
            return 1
        if os.environ.get("VOXCAST_TRACEBACK"):
            raise
        # Anything else is a voxcast bug or a library's own error type: still one line, which
        # says how to get the traceback for a report.
        print(
            f"voxcast: error: {type(exc).__name__}: {exc} (unexpected: set VOXCAST_TRACEBACK=1 "
            "to see where it came from)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
