"""Ray-cast volume rendering (Kim 2008, ch. 5–6): cameras, transfer functions, frames.

Coordinates: world space is **(x, y, z)** with x the last numpy axis; voxel ``[z, y, x]`` sits at
``origin + (x, y, z) * spacing``. ``spacing`` and ``origin`` arguments are given in numpy axis order
(z, y, x), like :func:`voxcast.marching_cubes`. Images are ``(height, width, 4)`` RGBA with row 0 at
the top, straight (not premultiplied) alpha, composited over ``background``.

Two modes: ``accel=True`` (default) streams empty-space segment lists (stage 1) into the sampling
kernel (stage 2) with early ray termination; ``accel=False`` is the reference: every sample along
every ray inside the volume, no termination, no approximation. Both use the same sampling grid
(``t_k = k * step`` from the eye), so with ``early_termination=1`` they agree exactly.

Copy rules: :class:`Renderer` copies its volume once (``uint8`` kept, other dtypes quantised to
16-bit codes over the value range) and builds the min/max tree; each frame allocates only its
image. :func:`render` is a one-shot ``Renderer(...).render(...)``.
"""

from __future__ import annotations

import itertools
import json
import math
import numbers
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import _native
from ._units import check_count, check_number, finite_range
from .imaging import _write_atomic

__all__ = [
    "Camera",
    "RenderStats",
    "Renderer",
    "TransferFunction",
    "orbit_cameras",
    "render",
]

#: Largest accepted image edge in pixels.
MAX_IMAGE_EDGE: int = int(_native.MAX_IMAGE_EDGE)


def _vec3(v: Sequence[float], what: str) -> tuple[float, float, float]:
    try:
        a = [float(x) for x in v]
    except (TypeError, ValueError):
        raise TypeError(f"{what} must be three numbers, got {v!r}") from None
    if len(a) != 3 or not all(math.isfinite(x) for x in a):
        raise ValueError(f"{what} must be three finite numbers, got {v!r}")
    return (a[0], a[1], a[2])


def _spatial_geometry(
    shape_or_store: Any, spacing: Sequence[float] | None, origin: Sequence[float] | None
) -> tuple[tuple[int, int, int], tuple[float, float, float], tuple[float, float, float]]:
    """(z, y, x) shape, spacing and origin of what a camera is placed around: a Store's last
    three axes (its own spacing and origin unless given), else a shape or array at
    ``spacing`` (default 1) and ``origin`` (default 0)."""
    from .store import Store

    if isinstance(shape_or_store, Store):
        shape = tuple(shape_or_store.shape[-3:])
        sp = tuple(shape_or_store.spacing[-3:]) if spacing is None else tuple(spacing)
        org = tuple(shape_or_store.origin[-3:]) if origin is None else tuple(origin)
    else:
        if isinstance(shape_or_store, np.ndarray):
            shape = tuple(shape_or_store.shape)
        else:
            shape = tuple(int(s) for s in shape_or_store)
        sp = (1.0, 1.0, 1.0) if spacing is None else tuple(spacing)
        org = (0.0, 0.0, 0.0) if origin is None else tuple(origin)
    if len(shape) != 3 or any(s < 1 for s in shape):
        raise ValueError(f"expected a 3-D (z, y, x) shape, got {shape}")
    spz = _vec3(sp, "spacing")
    if any(s <= 0 for s in spz):
        raise ValueError(f"spacing must be > 0, got {sp}")
    return (int(shape[0]), int(shape[1]), int(shape[2])), spz, _vec3(org, "origin")


@dataclass(frozen=True)
class Camera:
    """A look-at camera in world (x, y, z) coordinates.

    ``projection`` is ``"perspective"`` (vertical field of view ``fov_deg``) or
    ``"orthographic"`` (view height ``ortho_height`` in world units). Rays start at the eye
    (perspective) or on the plane through the eye facing the target (orthographic), so a camera
    inside the volume renders what lies in front of it.
    """

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    projection: str = "perspective"
    fov_deg: float = 30.0
    ortho_height: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "eye", _vec3(self.eye, "eye"))
        object.__setattr__(self, "target", _vec3(self.target, "target"))
        object.__setattr__(self, "up", _vec3(self.up, "up"))
        if self.projection not in ("perspective", "orthographic"):
            raise ValueError(
                f"projection must be 'perspective' or 'orthographic', got {self.projection!r}"
            )
        if not 0 < float(self.fov_deg) < 180:
            raise ValueError(f"fov_deg must be in (0, 180), got {self.fov_deg}")
        if self.projection == "orthographic":
            if self.ortho_height is None or not float(self.ortho_height) > 0:
                raise ValueError("an orthographic camera needs ortho_height > 0")

    @classmethod
    def look_at(
        cls,
        eye: Sequence[float],
        target: Sequence[float],
        up: Sequence[float] = (0.0, 0.0, 1.0),
        *,
        fov_deg: float = 30.0,
        projection: str = "perspective",
        ortho_height: float | None = None,
    ) -> Camera:
        """A camera at ``eye`` looking at ``target``, ``up`` pointing up in the image, all in
        world units ((x, y, z) = origin + voxel index × spacing, as the source places its
        samples). ``fov_deg`` is the vertical field of view of a perspective camera;
        ``projection="orthographic"`` takes ``ortho_height``, the world height the image spans."""
        return cls(
            tuple(eye),  # type: ignore[arg-type]
            tuple(target),  # type: ignore[arg-type]
            tuple(up),  # type: ignore[arg-type]
            projection,
            fov_deg,
            ortho_height,
        )

    @classmethod
    def orbit(
        cls,
        shape_or_store: Any,
        *,
        azimuth: float = 0.0,
        elevation: float = 0.0,
        zoom: float = 1.0,
        projection: str = "perspective",
        fov_deg: float = 30.0,
        spacing: Sequence[float] | None = None,
        origin: Sequence[float] | None = None,
    ) -> Camera:
        """A camera on a sphere around the volume's centre, looking at it (angles in degrees).

        ``shape_or_store``: a (z, y, x) shape, a 3-D numpy array or a Store (its last three axes,
        spacing and origin). ``spacing`` and ``origin`` (numpy axis order) place the volume in
        world space as the renderer does: voxel ``[z, y, x]`` at ``origin + (x, y, z) * spacing``
        (defaults 1 and 0 for shapes and arrays); :meth:`Renderer.camera` passes its own. Azimuth
        turns about world +z, starting on the −y side; elevation lifts toward +z. At ``zoom=1``
        the volume's bounding sphere just fits the view.
        """
        (nz, ny, nx), (sz, sy, sx), (oz, oy, ox) = _spatial_geometry(
            shape_or_store, spacing, origin
        )
        if not (math.isfinite(zoom) and zoom > 0):
            raise ValueError(f"zoom must be > 0, got {zoom}")
        azimuth = check_number(azimuth, "azimuth")
        elevation = check_number(elevation, "elevation")
        ext = ((nx - 1) * sx, (ny - 1) * sy, (nz - 1) * sz)
        center = (ox + ext[0] / 2, oy + ext[1] / 2, oz + ext[2] / 2)
        # A volume with no extent (one sample wide everywhere) still gets a sphere: a voxel's.
        radius = 0.5 * math.sqrt(sum(e * e for e in ext)) or 0.5 * max(sx, sy, sz)
        az, el = math.radians(azimuth), math.radians(elevation)
        e = (math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el))
        up = (-math.sin(az) * math.sin(el), math.cos(az) * math.sin(el), math.cos(el))
        if projection == "orthographic":
            dist, height = 3.0 * radius, 2.0 * radius / zoom
        elif projection == "perspective":
            dist, height = radius / math.sin(math.radians(fov_deg) / 2) / zoom, None
        else:
            raise ValueError(
                f"projection must be 'perspective' or 'orthographic', got {projection!r}"
            )
        eye = tuple(c + dist * d for c, d in zip(center, e, strict=True))
        return cls(eye, center, up, projection, fov_deg, height)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def orbit_cameras(
    shape_or_store: Any,
    n: int,
    *,
    elevation: float = 20.0,
    zoom: float = 1.0,
    start: float = 0.0,
    projection: str = "perspective",
    spacing: Sequence[float] | None = None,
    origin: Sequence[float] | None = None,
) -> list[Camera]:
    """``n`` cameras evenly spaced over a full turn in azimuth (see :meth:`Camera.orbit`)."""
    if n < 1:
        raise ValueError(f"need at least one view, got {n}")
    return [
        Camera.orbit(
            shape_or_store,
            azimuth=start + 360.0 * i / n,
            elevation=elevation,
            zoom=zoom,
            projection=projection,
            spacing=spacing,
            origin=origin,
        )
        for i in range(n)
    ]


_PRESETS: dict[str, dict[str, Any]] = {
    # Positions are fractions of the value range (unless "relative" is False); opacities per
    # unit world length.
    "ramp": {
        "opacity": [(0.0, 0.0), (100 / 255, 0.0), (1.0, 0.2)],
        "color": [(0.0, (0.23, 0.3, 0.75)), (0.5, (0.87, 0.87, 0.87)), (1.0, (0.7, 0.02, 0.15))],
        "doc": "VTK's test ramp: transparent below 39 % of the range, then 0 → 0.2; cool–warm.",
    },
    "ct-bone": {
        "opacity": [(0.0, 0.0), (0.45, 0.0), (0.55, 0.6), (1.0, 0.95)],
        "color": [(0.0, (0.55, 0.25, 0.15)), (0.5, (0.9, 0.82, 0.7)), (1.0, (1.0, 1.0, 0.95))],
        "doc": "CT: soft tissue hidden, bone opaque and ivory.",
    },
    "ct-soft-tissue": {
        "opacity": [(0.0, 0.0), (0.2, 0.0), (0.3, 0.05), (0.45, 0.1), (0.6, 0.6), (1.0, 0.9)],
        "color": [(0.0, (0.6, 0.2, 0.1)), (0.35, (0.9, 0.55, 0.45)), (1.0, (1.0, 1.0, 0.9))],
        "doc": "CT: translucent skin and muscle, opaque bone.",
    },
    # Absolute presets: positions in the data's own units (here Hounsfield units, which DICOM
    # CT series convert to), opacities per millimetre.
    "ct-bone-hu": {
        "opacity": [(-1024.0, 0.0), (150.0, 0.0), (300.0, 0.15), (700.0, 0.7), (3071.0, 0.95)],
        "color": [(150.0, (0.85, 0.6, 0.45)), (500.0, (0.95, 0.88, 0.75)), (1500.0, (1, 1, 0.95))],
        "doc": "CT in Hounsfield units: everything below 150 HU hidden, bone (300 HU and up) "
        "opaque and ivory.",
        "relative": False,
    },
    "ct-soft-tissue-hu": {
        "opacity": [
            (-1024.0, 0.0),
            (-600.0, 0.0),
            (-400.0, 0.004),
            (-100.0, 0.006),
            (40.0, 0.02),
            (150.0, 0.04),
            (300.0, 0.4),
            (1000.0, 0.9),
        ],
        "color": [
            (-600.0, (0.75, 0.6, 0.45)),
            (-100.0, (0.9, 0.8, 0.5)),
            (40.0, (0.8, 0.3, 0.25)),
            (300.0, (0.95, 0.9, 0.8)),
            (1000.0, (1.0, 1.0, 0.95)),
        ],
        "doc": "CT in Hounsfield units: air hidden, fat (around -100 HU) and muscle (around "
        "40 HU) translucent, bone opaque.",
        "relative": False,
    },
    "mri": {
        "opacity": [(0.0, 0.0), (0.15, 0.0), (0.4, 0.04), (0.7, 0.12), (1.0, 0.35)],
        "color": [(0.0, (0.0, 0.0, 0.0)), (0.3, (0.55, 0.45, 0.4)), (1.0, (1.0, 0.97, 0.9))],
        "doc": "MRI: background hidden, tissue translucent greyish, bright structures denser.",
    },
    "simulation": {
        "opacity": [(0.0, 0.0), (0.2, 0.0), (0.5, 0.05), (0.8, 0.3), (1.0, 0.8)],
        "color": [
            (0.0, (0.05, 0.05, 0.4)),
            (0.35, (0.1, 0.5, 0.9)),
            (0.6, (0.3, 0.85, 0.4)),
            (0.8, (0.95, 0.8, 0.2)),
            (1.0, (0.85, 0.1, 0.05)),
        ],
        "doc": "Simulation fields: low values hidden, a rainbow-like map rising in opacity.",
    },
    "grayscale": {
        "opacity": [(0.0, 0.0), (1.0, 0.3)],
        "color": [(0.0, (0.0, 0.0, 0.0)), (1.0, (1.0, 1.0, 1.0))],
        "doc": "Linear grey ramp in colour and opacity (an emission–absorption X-ray look).",
    },
}


@dataclass(frozen=True, init=False)
class TransferFunction:
    """Piecewise-linear colour and opacity of the data value, clamped outside the points.

    ``opacity``: ``[(value, alpha), ...]`` with alpha in [0, 1] **per ``unit_distance`` world
    units** (the renderer corrects for its step: ``1 - (1 - alpha) ** (step / unit_distance)``);
    ``color``: ``[(value, (r, g, b)), ...]`` in 0..1. Values increase strictly and are in data
    units, or fractions of the value range when ``relative`` is true (presets), resolved against
    the data when rendering.
    """

    opacity: tuple[tuple[float, float], ...]
    color: tuple[tuple[float, tuple[float, float, float]], ...] = ((0.0, (1.0, 1.0, 1.0)),)
    unit_distance: float = 1.0
    relative: bool = False

    PRESETS = tuple(_PRESETS)

    def __init__(
        self,
        opacity: Sequence[tuple[float, float]],
        color: Sequence[tuple[float, Sequence[float]]] | None = None,
        *,
        unit_distance: float = 1.0,
        relative: bool = False,
    ) -> None:
        op = tuple((float(v), float(a)) for v, a in opacity)
        col = tuple(
            (float(v), _vec3(c, "color"))
            for v, c in (color if color is not None else [(0.0, (1.0, 1.0, 1.0))])
        )
        for what, pts in (("opacity", op), ("color", col)):
            if not pts:
                raise ValueError(f"transfer function has no {what} points")
            vals = [p[0] for p in pts]
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"{what} point values must be finite, got {vals}")
            if any(b <= a for a, b in itertools.pairwise(vals)):
                raise ValueError(f"{what} point values must increase strictly, got {vals}")
        for v, a in op:
            if not 0.0 <= a <= 1.0:
                raise ValueError(f"opacity at value {v} is {a}, outside [0, 1]")
        for v, c in col:
            if not all(0.0 <= x <= 1.0 for x in c):
                raise ValueError(f"color at value {v} is {c}, outside [0, 1]")
        if not (math.isfinite(unit_distance) and unit_distance > 0):
            raise ValueError(f"unit_distance must be > 0, got {unit_distance}")
        object.__setattr__(self, "opacity", op)
        object.__setattr__(self, "color", col)
        object.__setattr__(self, "unit_distance", float(unit_distance))
        object.__setattr__(self, "relative", bool(relative))

    @classmethod
    def preset(cls, name: str, value_range: tuple[float, float] | None = None) -> TransferFunction:
        """A named preset (see :attr:`PRESETS`), in data units over ``value_range`` or, without
        it, relative to whatever data it renders. Presets ending in ``-hu`` are absolute, in
        Hounsfield units (``value_range`` does not move them): for CT as DICOM series convert
        it."""
        if name not in _PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose from {', '.join(_PRESETS)}")
        p = _PRESETS[name]
        tf = cls(p["opacity"], p["color"], relative=p.get("relative", True))
        return tf if value_range is None else tf.resolve(value_range)

    @staticmethod
    def describe_presets() -> dict[str, str]:
        return {k: v["doc"] for k, v in _PRESETS.items()}

    def resolve(self, value_range: tuple[float, float]) -> TransferFunction:
        """The same function in data units (a no-op unless ``relative``)."""
        if not self.relative:
            return self
        lo, hi = float(value_range[0]), float(value_range[1])
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"value range must be finite, got {value_range}")
        if hi < lo:
            raise ValueError(f"value range must be (low, high), got {value_range}")
        span = hi - lo if hi > lo else 1.0
        return TransferFunction(
            [(lo + v * span, a) for v, a in self.opacity],
            [(lo + v * span, c) for v, c in self.color],
            unit_distance=self.unit_distance,
        )

    @property
    def is_transparent(self) -> bool:
        return all(a <= 0.0 for _, a in self.opacity)

    def to_dict(self) -> dict[str, Any]:
        return {
            "opacity": [list(p) for p in self.opacity],
            "color": [[v, list(c)] for v, c in self.color],
            "unit_distance": self.unit_distance,
            "relative": self.relative,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TransferFunction:
        """From ``to_dict``'s form: ``{"opacity": [[value, alpha], ...], "color": [[value,
        [r, g, b]], ...], "unit_distance": 1.0, "relative": false}``."""
        if not isinstance(d, dict) or "opacity" not in d:
            raise ValueError("a transfer function needs an 'opacity' list")
        opacity, color = d["opacity"], d.get("color", [[0.0, [1.0, 1.0, 1.0]]])
        if not isinstance(opacity, list) or not all(
            isinstance(p, list) and len(p) == 2 for p in opacity
        ):
            raise ValueError(f"'opacity' must be a list of [value, alpha] pairs, got {opacity!r}")
        if not isinstance(color, list) or not all(
            isinstance(p, list) and len(p) == 2 and isinstance(p[1], list) and len(p[1]) == 3
            for p in color
        ):
            raise ValueError(f"'color' must be a list of [value, [r, g, b]] pairs, got {color!r}")
        return cls(
            [tuple(p) for p in opacity],  # type: ignore[misc]
            [(p[0], tuple(p[1])) for p in color],
            unit_distance=float(d.get("unit_distance", 1.0)),
            relative=bool(d.get("relative", False)),
        )

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Writes JSON (to a temporary name, then renamed)."""
        text = json.dumps(self.to_dict(), indent=1) + "\n"
        return _write_atomic(Path(path), lambda f: f.write(text.encode()))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> TransferFunction:
        """The transfer function :meth:`save` wrote (JSON); a malformed file is a ValueError
        naming the file and the field."""
        try:
            d = json.loads(Path(path).read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: not a transfer-function JSON file ({e})") from None
        try:
            return cls.from_dict(d)
        except (TypeError, ValueError, IndexError) as e:
            raise ValueError(f"{path}: {e}") from None

    def _native_json(self) -> str:
        if self.relative:
            raise ValueError("resolve a relative transfer function against a value range first")
        return json.dumps(
            {
                "opacity": [list(p) for p in self.opacity],
                "color": [[v, list(c)] for v, c in self.color],
                "unit_distance": self.unit_distance,
            }
        )


@dataclass
class RenderStats:
    """What one frame cost (seconds) and did. ``stage2_busy_secs`` is the mean over stage-2
    workers of their rendering time; ``overlap_secs`` the time stage 1 and stage 2 ran at once."""

    frame_secs: float
    setup_secs: float
    stage1_busy_secs: float
    stage2_busy_secs: float
    stage2_max_busy_secs: float
    overlap_secs: float
    first_tile_secs: float
    num_samples: int
    num_skipped_samples: int
    num_rays: int
    num_terminated_rays: int
    num_traced_rays: int
    num_tiles: int
    k: int
    margin_voxels: float
    list_leaf: int
    num_nonempty_leaves: int
    num_leaves: int
    threads: int
    kernel: str
    mode: str
    step_world: float
    bricks_loaded: int = 0
    bytes_loaded: int = 0
    #: Bytes read from the store's files for those bricks (chunks, merged gaps, page
    #: alignment; chunks its block cache held cost nothing): against ``bytes_loaded``, the read
    #: amplification of out-of-core frames.
    store_bytes_read: int = 0
    load_secs: float = 0.0
    evictions: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def brick_reads(self) -> str:
        """What an out-of-core frame read, e.g. ``452 bricks read (15.5 MiB, 53.7 MiB read
        from the store's files)``."""
        from ._units import format_bytes

        return (
            f"{self.bricks_loaded} bricks read ({format_bytes(self.bytes_loaded)}, "
            f"{format_bytes(self.store_bytes_read)} read from the store's files)"
        )


def _parse_size(size: Any) -> tuple[int, int]:
    """``(width, height)`` or one int for a square; integers only (a string or a float would be
    read digit by digit or truncated)."""
    if isinstance(size, numbers.Integral) and not isinstance(size, bool):
        size = (size, size)
    if isinstance(size, (str, bytes)) or not hasattr(size, "__len__") or len(size) != 2:
        raise TypeError(f"size must be (width, height) in pixels, got {size!r}")
    if any(isinstance(s, bool) or not isinstance(s, numbers.Integral) for s in size):
        raise TypeError(f"size must be two integers (width, height), got {size!r}")
    w, h = (int(s) for s in size)
    if w < 1 or h < 1:
        raise ValueError(f"image size must be positive, got {w}x{h}")
    if w > MAX_IMAGE_EDGE or h > MAX_IMAGE_EDGE:
        raise ValueError(f"image size {w}x{h} exceeds the limit of {MAX_IMAGE_EDGE} per edge")
    return w, h


def _threads(threads: int | None) -> int:
    if threads is None:
        return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    if int(threads) < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    return int(threads)


class Renderer:
    """A volume prepared for rendering many frames (the min/max tree is built once; a new
    transfer function or camera needs no rebuild).

    ``source``: a 3-D numpy array (z, y, x), or a :class:`voxcast.Store` — 3-D, or 4-D with
    ``t=`` (a time step; fractional values interpolate the two neighbouring steps) or ``cut=``
    (``{"x": 100}`` etc.: the 3-D volume of the hyperplane cut, its axes in store order).

    ``memory`` (bytes or ``"512M"``) bounds the prepared samples. A store is rendered in memory
    when the volume read whole plus its prepared bricks (about 1.1× the samples, as 8- or 16-bit
    codes) fit; otherwise **out of core**: bricks of 32³ cells are read into a pool of that size as the
    frame's tiles need them (stage 1 loads a tile's bricks while stage 2 samples earlier tiles),
    through a block cache of its own, which takes a quarter of ``memory`` more (at least 1 MiB, at
    most 64 MiB), read the way the store was opened (``voxcast.open``'s ``direct``, ``io``,
    ``queue_depth`` and ``profile``; reads merge across gaps up to the profile's break-even
    gap). When the pool cannot hold the whole volume, each frame is planned first and
    evicts the brick needed again furthest ahead (or never). Building the min/max tree streams
    the volume once; its leaves are then kept in ``STORE/render/`` (3-D stores, whole time steps
    and grid-plane cuts of 4-D ones; 4 bytes a leaf of 8³ cells:
    8 MiB for 1024³; delete freely), so the next renderer of the same volume — a later
    ``voxcast render`` — starts at once (1024³: 3.4 s → 0.01 s). A re-converted store or a damaged
    file is detected (store identity, CRC32C) and the volume streamed again; a store that cannot
    be written to keeps none. ``paged=True`` forces this path, ``False`` forbids it. Numpy
    sources are in memory already and are always prepared densely.

    ``nan``: what NaN and infinite (missing) samples of float data become. Without it they are
    an error. A number: the value they are rendered as; the value range (and so the 16-bit
    codes of float data) grows to hold it, and trilinear samples next to them blend toward it.
    ``"transparent"``: they are absent — a sample whose cell has a missing corner adds nothing
    to its ray (the cells marching cubes leaves without triangles), so a masked region (land in
    an ocean field, voxels outside a scan) shows no fringe of blended values; shading next to
    them takes one-sided differences. Finite values then take 65,535 16-bit codes (one is the
    mark), and the value range is the finite values'.

    ``resolution="half"`` renders every other sample along each of the volume's axes (samples
    1, 3, 5, …, the ones ``Store.slice(resolution="half")`` returns; the fixed axis of a 4-D
    store keeps its position), placed in world space where they lie (spacing doubled, origin
    one full-resolution voxel in), so one camera frames both resolutions alike. It has an eighth
    of the samples; from a component-layout store they are one component, so out-of-core
    bricks read about an eighth of the data in far fewer reads — a preview of a volume too
    large to browse at full resolution. Rays step by the doubled spacing (``sampling_rate``
    is relative to it), so a frame takes about half the samples per ray, not an eighth;
    ``sampling_rate=2`` samples as densely as full resolution. ``spacing``/``origin``
    describe the full-resolution grid either way.
    """

    def __init__(
        self,
        source: Any,
        *,
        t: float | None = None,
        cut: dict[str, float] | None = None,
        spacing: Sequence[float] | None = None,
        origin: Sequence[float] | None = None,
        leaf_size: int = 8,
        value_range: tuple[float, float] | None = None,
        memory: int | str = "1G",
        paged: bool | None = None,
        nan: float | str | None = None,
        resolution: str = "full",
    ) -> None:
        from ._units import parse_bytes
        from .store import Store, check_resolution

        budget = parse_bytes(memory, "memory")
        check_resolution(resolution)
        self.resolution = resolution
        absent = _check_nan(nan)
        fill = None if nan is None or absent else float(nan)  # type: ignore[arg-type]
        self.last_stats: RenderStats | None = None
        if isinstance(source, Store):
            plan = _store_plan(
                source, t=t, cut=cut, spacing=spacing, origin=origin, resolution=resolution
            )
            shape, sp, org, fixed, item, read_item, self._box = plan
            # In memory the volume is read whole and then prepared as bricks with shared faces:
            # both are held at once.
            need = int(np.prod(shape)) * read_item + _native.NativeRenderer.prepared_bytes(
                shape, item
            )
            if paged is None:
                paged = need > budget
            elif not paged and need > budget:
                raise ValueError(
                    f"rendering this store in memory needs {need} bytes (the read volume and its "
                    f"prepared bricks), more than memory={memory!r}; raise memory= or leave "
                    "paged=None to render it out of core"
                )
            if paged:
                vr = _with_fill(source.value_range if value_range is None else value_range, fill)
                if vr is None and source.dtype.kind == "f" and (absent or fill is not None):
                    # A float store of missing samples only has no recorded range: any range
                    # holds them, as in memory.
                    vr = (fill, fill) if fill is not None else (0.0, 1.0)
                self.shape: tuple[int, int, int] = shape
                self.spacing: tuple[float, float, float] = sp
                self.origin: tuple[float, float, float] = org
                self.dtype = source.dtype
                # Bricks are read as the user opened the store (O_DIRECT, I/O backend, queue
                # depth, device profile: which also sets how far reads merge).
                self._native = _native.NativeRenderer.from_store(
                    source._native,
                    fixed,
                    None if vr is None else (float(vr[0]), float(vr[1])),
                    budget,
                    min(64 << 20, max(budget // 4, 1 << 20)),
                    int(leaf_size),
                    sp[::-1],
                    org[::-1],
                    fill,
                    2 if resolution == "half" else 1,
                    absent,
                )
                self.value_range: tuple[float, float] = _value_range_of(self._native, vr)
                return
        elif paged:
            raise ValueError("paged=True needs a voxcast.Store source")
        volume, sp, org, vr, self._box = _volume_of(
            source, t=t, cut=cut, spacing=spacing, origin=origin, resolution=resolution
        )
        if fill is not None and volume.dtype.kind == "f":
            volume = np.where(np.isfinite(volume), volume, volume.dtype.type(fill))
            vr = _with_fill(vr, fill)
        absent = absent and volume.dtype.kind == "f"
        # Bricks that store their shared faces: 1.1x the samples or more (see `nbytes`).
        prepared = (
            _native.NativeRenderer.prepared_bytes(
                tuple(volume.shape), 1 if volume.dtype == np.uint8 else 2
            )
            if volume.ndim == 3 and min(volume.shape) >= 2
            else 0
        )
        if prepared > budget:
            raise ValueError(
                f"the volume needs {prepared} bytes prepared, more than memory={memory!r}; "
                "raise memory= (numpy sources are rendered in memory)"
            )
        if value_range is not None:
            vr = _with_fill((float(value_range[0]), float(value_range[1])), fill)
        self.shape = tuple(volume.shape)
        self.spacing = sp
        self.origin = org
        self.dtype = volume.dtype
        self._native = _native.NativeRenderer(
            volume, sp[::-1], org[::-1], int(leaf_size), None if vr is None else vr, absent
        )
        if vr is None and absent:
            # Only missing samples: any range (the native side quantises over (0, 1) then).
            vr = finite_range(volume) or (0.0, 1.0)
        if vr is None:
            vr = (float(volume.min()), float(volume.max())) if volume.size else (0.0, 1.0)
        self.value_range = vr

    def __repr__(self) -> str:
        half = ", resolution='half'" if self.resolution == "half" else ""
        return (
            f"Renderer(shape={self.shape}, dtype={self.dtype}, spacing={self.spacing}, "
            f"value_range={self.value_range}{half})"
        )

    @property
    def nbytes(self) -> int:
        """Bytes of the prepared sample grid (the brick pool when paged).

        The grid is stored in 32³-cell bricks that repeat their shared faces, so it takes about
        1.1x the samples (uint8: 1 byte each, other dtypes: 2-byte codes) where the cells fill
        whole bricks (256³, 512³), more where the last bricks are mostly empty (316x370x301:
        1.23x, 258³: 1.52x; small volumes up to 3.4x)."""
        return int(self._native.nbytes)

    @property
    def paged(self) -> bool:
        """Whether frames read bricks on demand (the volume did not fit ``memory``)."""
        return self._native.paged_info is not None

    @property
    def io_backend(self) -> str | None:
        """How out-of-core frames read bricks (``"io_uring"`` or ``"threads"``: the store's
        choice, see :func:`voxcast.open`); None in memory."""
        return self._native.io_backend

    def camera(self, **orbit: Any) -> Camera:
        """``Camera.orbit`` around this volume, as placed in world space (its spacing and
        origin). At half resolution it frames the full-resolution grid the samples come from,
        so both resolutions' renderers of a volume give the same camera."""
        shape, spacing, origin = self._box
        return Camera.orbit(shape, spacing=spacing, origin=origin, **orbit)

    def render(
        self,
        camera: Camera | None = None,
        transfer_function: TransferFunction | str | None = None,
        *,
        size: Any = (512, 512),
        shading: bool | Mapping[str, float] = False,
        accel: bool = True,
        sampling_rate: float = 1.0,
        early_termination: float = 0.99,
        approximation: bool = True,
        refining: bool | str = True,
        k: int | None = None,
        list_leaf: int | None = None,
        threads: int | None = None,
        kernel: str = "auto",
        background: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
        dtype: str = "uint8",
        return_stats: bool = False,
    ) -> Any:
        """One frame: ``(h, w, 4)`` uint8 (or float32 with ``dtype="float32"``); with
        ``return_stats=True`` a tuple ``(image, RenderStats)``. See :func:`render`."""
        w, h = _parse_size(size)
        cam = camera if camera is not None else self.camera(azimuth=30.0, elevation=20.0)
        if not isinstance(cam, Camera):
            raise TypeError(f"camera must be a voxcast.Camera, got {type(cam).__name__}")
        tf = _resolve_tf(transfer_function, self.value_range)
        if dtype not in ("uint8", "float32"):
            raise ValueError(f"dtype must be 'uint8' or 'float32', got {dtype!r}")
        bg = [float(x) for x in background]
        if len(bg) == 3:
            bg.append(1.0)
        if len(bg) != 4 or not all(0.0 <= x <= 1.0 for x in bg):
            raise ValueError(f"background must be (r, g, b[, a]) in [0, 1], got {background!r}")
        if not (math.isfinite(sampling_rate) and sampling_rate > 0):
            raise ValueError(f"sampling_rate must be > 0, got {sampling_rate}")
        et = check_number(early_termination, "early_termination")
        if not 0 < et <= 1:
            raise ValueError(f"early_termination must be in (0, 1], got {early_termination}")
        opts = {
            "width": w,
            "height": h,
            "sampling_rate": float(sampling_rate),
            "accel": bool(accel),
            "early_termination": et,
            "approximation": bool(approximation),
            "refining": _refining(refining),
            "threads": _threads(threads),
            "kernel": kernel,
            "background": bg,
            **_shading(shading),
        }
        if k is not None:
            kk = check_count(k, "k", 1)
            if kk & (kk - 1) or kk > 16:
                raise ValueError(f"k must be a power of two up to 16, got {k}")
            opts["k"] = kk
        if list_leaf is not None:
            ll = check_count(list_leaf, "list_leaf", 1)
            if ll & (ll - 1) or ll > 1 << 16:
                raise ValueError(f"list_leaf must be a power of two (voxels), got {list_leaf}")
            opts["list_leaf"] = ll
        cam_json = json.dumps(
            {
                "eye": cam.eye,
                "target": cam.target,
                "up": cam.up,
                "projection": cam.projection,
                "fov_deg": cam.fov_deg,
                "ortho_height": cam.ortho_height,
            }
        )
        img, stats_json = self._native.render(
            cam_json, tf._native_json(), json.dumps(opts), dtype == "float32"
        )
        stats = RenderStats(**json.loads(stats_json))
        self.last_stats = stats
        return (img, stats) if return_stats else img

    def orbit(
        self, n: int, *, elevation: float = 20.0, zoom: float = 1.0, **kwargs: Any
    ) -> Iterator[np.ndarray]:
        """Renders ``n`` frames over a full turn (a generator; keyword arguments as
        :meth:`render`)."""
        shape, spacing, origin = self._box
        for cam in orbit_cameras(
            shape, n, elevation=elevation, zoom=zoom, spacing=spacing, origin=origin
        ):
            yield self.render(cam, **kwargs)


def _refining(refining: bool | str) -> str:
    if refining is True:
        return "bitmap"
    if refining is False:
        return "off"
    if refining in ("bitmap", "hash"):
        return str(refining)
    raise ValueError(f"refining must be True, False, 'bitmap' or 'hash', got {refining!r}")


def _resolve_tf(tf: TransferFunction | str | None, value_range: tuple[float, float]) -> Any:
    if tf is None:
        tf = TransferFunction.preset("ramp")
    elif isinstance(tf, str):
        tf = TransferFunction.preset(tf)
    if not isinstance(tf, TransferFunction):
        raise TypeError(f"transfer_function must be a TransferFunction, got {type(tf).__name__}")
    return tf.resolve(value_range)


def _check_nan(nan: Any) -> bool:
    """Checks ``nan=`` (a finite number, ``"transparent"`` or None); True for ``"transparent"``."""
    if nan is None:
        return False
    if isinstance(nan, str):
        if nan != "transparent":
            raise ValueError(f"nan= must be a finite number or 'transparent', got {nan!r}")
        return True
    if (
        isinstance(nan, bool)
        or not isinstance(nan, (int, float, np.number))
        or not np.isfinite(nan)
    ):
        raise ValueError(
            f"nan= must be a finite number (the value missing samples take) or 'transparent', "
            f"got {nan!r}"
        )
    return False


def _with_fill(vr: Any, fill: float | None) -> Any:
    """The value range ``vr`` grown to hold the value missing samples take."""
    if vr is None or fill is None:
        return vr
    return (min(float(vr[0]), fill), max(float(vr[1]), fill))


def _value_range_of(native: Any, vr: Any) -> tuple[float, float]:
    if vr is not None:
        return (float(vr[0]), float(vr[1]))
    off, scale = native.value_map
    return (float(off), float(off + native.sample_max * scale))


def _store_plan(
    st: Any,
    *,
    t: float | None,
    cut: dict[str, float] | None,
    spacing: Sequence[float] | None,
    origin: Sequence[float] | None,
    resolution: str = "full",
) -> tuple[
    tuple[int, int, int], tuple[float, float, float], tuple[float, float, float], Any, int, int, Any
]:
    """Shape, spacing and origin (z, y, x) of the volume a store renders (at ``resolution``),
    the fixed axis and position (4-D), bytes per prepared sample, bytes per sample of the
    volume read whole, and the full-resolution grid's (shape, spacing, origin)."""
    if st.ndim == 3:
        if t is not None or cut is not None:
            raise ValueError("t= and cut= apply to 4-D stores; this store is 3-D")
        keep, fixed = [0, 1, 2], None
    elif st.ndim == 4:
        if (t is None) == (cut is None):
            raise ValueError(
                "a 4-D store needs exactly one of t= (a time step) or cut= ({'x': 100})"
            )
        if t is not None:
            j, at = 0, t
        else:
            if not isinstance(cut, dict) or len(cut) != 1:
                raise ValueError(f"cut must name one axis, e.g. {{'x': 100}}, got {cut!r}")
            ((axis, at),) = cut.items()
            j = st.axis_index(axis)
        from .store import _position

        at = _position(st.shape, st.dims, j, at, st.dims[j])
        keep, fixed = [a for a in range(4) if a != j], (j, at)
    else:
        raise ValueError(f"can only render 3-D or 4-D stores, this one is {st.ndim}-D")
    shape = tuple(st.shape[a] for a in keep)
    sp = _vec3(spacing, "spacing") if spacing is not None else tuple(st.spacing[a] for a in keep)
    org = _vec3(origin, "origin") if origin is not None else tuple(st.origin[a] for a in keep)
    box = (shape, sp, org)
    if resolution == "half":
        from .store import half_grid

        shape, sp, org = half_grid(shape, sp, org)  # type: ignore[assignment]
    if any(s < 2 for s in shape):
        raise ValueError(
            f"a rendered volume needs at least 2 samples per axis, got {shape}"
            + (" at half resolution" if resolution == "half" else "")
        )
    fractional = fixed is not None and not float(fixed[1]).is_integer()
    item = 1 if st.dtype == np.uint8 and not fractional else 2
    # What reading it whole takes per sample: as stored, or floats at a fractional position.
    read_item = max(st.dtype.itemsize, 4) if fractional else st.dtype.itemsize
    return shape, sp, org, fixed, item, read_item, box  # type: ignore[return-value]


def _volume_of(
    source: Any,
    *,
    t: float | None,
    cut: dict[str, float] | None,
    spacing: Sequence[float] | None,
    origin: Sequence[float] | None,
    resolution: str = "full",
) -> tuple[np.ndarray, tuple[float, float, float], tuple[float, float, float], Any, Any]:
    """The 3-D volume to render (at ``resolution``), its (z, y, x) spacing and origin, a
    known value range, and the full-resolution grid's (shape, spacing, origin)."""
    from .store import HALF, Store, half_grid

    half = resolution == "half"

    value_range: Any = None
    if isinstance(source, Store):
        st = source
        value_range = st.value_range
        if st.ndim == 3:
            if t is not None or cut is not None:
                raise ValueError("t= and cut= apply to 4-D stores; this store is 3-D")
            # Half resolution: the samples Store.slice(resolution="half") takes, 1, 3, 5, …
            vol = st[HALF, HALF, HALF] if half else st.read()
            full_shape = tuple(st.shape)
            sp, org = tuple(st.spacing), tuple(st.origin)
        elif st.ndim == 4:
            if (t is None) == (cut is None):
                raise ValueError(
                    "a 4-D store needs exactly one of t= (a time step) or cut= ({'x': 100})"
                )
            if t is not None:
                axis, at = st.dims[0], t
            else:
                if not isinstance(cut, dict) or len(cut) != 1:
                    raise ValueError(f"cut must name one axis, e.g. {{'x': 100}}, got {cut!r}")
                ((axis, at),) = cut.items()
            j = st.axis_index(axis)
            vol = st.slice(axis, float(at), resolution=resolution)
            keep = [a for a in range(4) if a != j]
            full_shape = tuple(st.shape[a] for a in keep)
            sp = tuple(st.spacing[a] for a in keep)
            org = tuple(st.origin[a] for a in keep)
        else:
            raise ValueError(f"can only render 3-D or 4-D stores, this one is {st.ndim}-D")
    else:
        if t is not None or cut is not None:
            raise ValueError("t= and cut= need a 4-D voxcast.Store source")
        vol = np.asarray(source)
        if vol.ndim != 3:
            raise ValueError(f"rendering needs a 3-D (z, y, x) volume, got shape {vol.shape}")
        full_shape = tuple(vol.shape)
        if half:
            vol = vol[HALF, HALF, HALF]
        sp, org = (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)
    if spacing is not None:
        sp = _vec3(spacing, "spacing")
    if origin is not None:
        org = _vec3(origin, "origin")
    if any(s <= 0 for s in sp):
        raise ValueError(f"spacing must be > 0, got {sp}")
    box = (full_shape, sp, org)
    if half:
        # The full-resolution grid's spacing and origin, moved onto the samples kept.
        _, sp, org = half_grid(vol.shape, sp, org)  # type: ignore[assignment]
    if any(n < 2 for n in vol.shape):
        raise ValueError(
            f"a rendered volume needs at least 2 samples per axis, got {vol.shape}"
            + (" at half resolution" if half else "")
        )
    if vol.dtype == np.bool_:
        vol = vol.astype(np.uint8)
    elif vol.dtype == np.float16:
        vol = vol.astype(np.float32)  # exact
    vol = np.ascontiguousarray(vol)
    return vol, sp, org, value_range, box  # type: ignore[return-value]


def render(
    source: Any,
    *,
    camera: Camera | None = None,
    transfer_function: TransferFunction | str | None = None,
    size: Any = (512, 512),
    t: float | None = None,
    cut: dict[str, float] | None = None,
    shading: bool | Mapping[str, float] = False,
    accel: bool = True,
    sampling_rate: float = 1.0,
    early_termination: float = 0.99,
    approximation: bool = True,
    refining: bool | str = True,
    k: int | None = None,
    list_leaf: int | None = None,
    threads: int | None = None,
    kernel: str = "auto",
    spacing: Sequence[float] | None = None,
    origin: Sequence[float] | None = None,
    background: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
    dtype: str = "uint8",
    return_stats: bool = False,
    memory: int | str = "1G",
    nan: float | str | None = None,
    resolution: str = "full",
    value_range: tuple[float, float] | None = None,
) -> Any:
    """Ray-casts ``source`` (a 3-D numpy array or a Store) into an ``(h, w, 4)`` RGBA image.

    ``camera`` defaults to an orbit at azimuth 30°, elevation 20° around the volume rendered (the
    time step or cut, at its spacing and origin; :meth:`Renderer.camera`);
    ``transfer_function`` to the ``"ramp"`` preset over the data's value range (a preset name is
    accepted too). ``size`` is (width, height). ``sampling_rate`` r samples every
    ``min(spacing) / r`` world units. ``accel=False`` is the reference mode (no skipping, no early
    termination, no approximation); ``approximation``/``refining``/``k``/``list_leaf`` tune
    stage 1 (``list_leaf``: edge in voxels of the nodes it walks, by default 16, doubled until
    at most 32 span the longest axis);
    ``early_termination`` is the opacity at which rays stop. ``threads`` stage-2 workers (default:
    every core; at most 256). ``return_stats=True`` also returns a :class:`RenderStats`.
    ``memory`` bounds the prepared volume; larger stores render out of core (see
    :class:`Renderer`). NaN and infinite samples are an error unless ``nan=`` gives the value
    they are rendered as (pick one the transfer function leaves transparent, e.g. below the
    data: trilinear samples next to them blend toward it), or is ``"transparent"``: cells with
    a missing corner add nothing (see :class:`Renderer`). ``spacing`` and ``origin`` (numpy
    axis order) override a Store's and
    place a numpy array (defaults 1 and 0). ``resolution="half"`` renders every other sample
    per axis (see :class:`Renderer`). ``value_range`` replaces the range a Store recorded when
    it was converted (another Zarr writer leaves that range stale; see :class:`Renderer`).

    ``shading=True`` lights each sample with Blinn–Phong and a headlight (light along the view
    ray, two-sided), its normal the gradient of the trilinear field by central differences one
    voxel either side; a mapping sets the coefficients, e.g. ``{"specular": 0.4, "shininess":
    30}`` (defaults: ambient 0.1, diffuse 0.7, specular 0.2, shininess 10, VTK's). Every kernel
    shades; it costs six more samples per visible sample.
    """
    r = Renderer(
        source,
        t=t,
        cut=cut,
        spacing=spacing,
        origin=origin,
        memory=memory,
        nan=nan,
        resolution=resolution,
        value_range=value_range,
    )
    return r.render(
        camera,
        transfer_function,
        size=size,
        shading=shading,
        accel=accel,
        sampling_rate=sampling_rate,
        early_termination=early_termination,
        approximation=approximation,
        refining=refining,
        k=k,
        list_leaf=list_leaf,
        threads=threads,
        kernel=kernel,
        background=background,
        dtype=dtype,
        return_stats=return_stats,
    )


#: Blinn–Phong coefficients ``shading=`` accepts. Their defaults (ambient 0.1, diffuse 0.7,
#: specular 0.2, shininess 10: VTK's) live in the native renderer, which fills in missing ones.
SHADING_KEYS = ("ambient", "diffuse", "specular", "shininess")


def _shading(shading: Any) -> dict[str, Any]:
    """The renderer options for ``shading=`` (False, True or a mapping of coefficients)."""
    if shading is None or shading is False:
        return {"shading": False}
    if shading is True:
        return {"shading": True}
    if not isinstance(shading, Mapping):
        raise TypeError(
            f"shading must be True, False or a mapping of {list(SHADING_KEYS)}, "
            f"got {type(shading).__name__}"
        )
    unknown = sorted(set(shading) - set(SHADING_KEYS))
    if unknown:
        raise ValueError(f"unknown shading coefficient(s) {unknown}; expected {list(SHADING_KEYS)}")
    out: dict[str, Any] = {"shading": True}
    for key, v in shading.items():
        try:
            x = float(v)
        except (TypeError, ValueError):
            raise TypeError(f"shading {key} must be a number, got {v!r}") from None
        if not (math.isfinite(x) and x >= 0.0):
            raise ValueError(f"shading {key} must be finite and >= 0, got {v!r}")
        out[key] = x
    return out


def kernels() -> list[str]:
    """Sampling kernels this CPU runs, fastest first."""
    return list(_native.render_kernels())
