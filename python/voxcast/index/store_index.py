"""Isosurface indexes saved inside a store (dissertation §4.1–4.2).

Three kinds, in one code path and one file format (``STORE/index/<kind>.vxi``, checksummed):

* ``"ia"`` — the Information-Aware 2^n tree: the time series is split into temporal regions by
  the spatio-temporal entropy ratio (:func:`voxcast.index.entropy_profile`); each region gets
  leaves of ``s_t × leaf³`` samples with ``s_t = leaf · ratio`` (a power of two, at most
  ``max_steps``) and its own tree whose temporal splits are delayed (ratio > 1) or expedited
  (ratio < 1) by the ratio.
* ``"2n"`` — the standard 2^n tree: ``leaf⁴`` leaves over the whole series.
* ``"tbon"`` — T-BON: one branch-on-need octree of ``leaf³`` leaves per time step.

A store converted with ``layout="bricks"`` for a kind stores its bricks so that the index's
leaves are contiguous on disk; an index built on a store of another layout works too (its
leaves are read through the planner like any box). Building reads the whole field once in slabs
bounded by ``memory``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .. import _native
from .._units import check_count, parse_bytes

if TYPE_CHECKING:
    from ..store import Store

KINDS = ("ia", "2n", "tbon")
DEFAULT_LEAF = 16
DEFAULT_MAX_STEPS = 64


@dataclass(frozen=True)
class Index:
    """An index of a store. ``size_bytes`` is its on-disk size; ``regions`` lists, per temporal
    region, ``start``/``end`` steps, the ``leaf`` shape ``(s_t, s_z, s_y, s_x)``, the entropy
    ``ratio`` that chose it, and the region's tree count, node count and depth.
    ``value_range`` is the (min, max) of the values it indexes, as they were when it was built
    (``None`` if it indexes none); queries through it trust it, not the store's recorded range."""

    kind: str
    size_bytes: int
    num_nodes: int
    num_leaves: int
    regions: list[dict[str, Any]]
    path: Path
    build_secs: float
    value_range: tuple[float, float] | None
    _native: Any = field(repr=False, compare=False)

    @classmethod
    def _from_native(cls, native: Any) -> Index:
        import json

        info = json.loads(native.info_json())
        return cls(
            kind=info["kind"],
            size_bytes=int(info["size_bytes"]),
            num_nodes=int(info["num_nodes"]),
            num_leaves=int(info["num_leaves"]),
            regions=info["regions"],
            path=Path(info["path"]),
            build_secs=float(info["build_secs"]),
            value_range=None
            if info["value_range"] is None
            else (float(info["value_range"][0]), float(info["value_range"][1])),
            _native=native,
        )


def check_kind(kind: str) -> str:
    if kind not in KINDS:
        raise ValueError(f"unknown index kind {kind!r}; choose one of {', '.join(KINDS)}")
    return kind


def _shape4(shape: tuple[int, ...]) -> list[int]:
    if len(shape) == 4:
        return [int(s) for s in shape]
    if len(shape) == 3:
        return [1, *(int(s) for s in shape)]
    raise ValueError(f"an isosurface index needs a 3-D or 4-D field, got shape {shape}")


class _Boxes:
    """``source[box]`` over a :class:`voxcast.sources.Source` (what the entropy analysis reads)."""

    def __init__(self, src: Any) -> None:
        self._src = src
        self.shape = tuple(int(s) for s in src.shape)

    def __getitem__(self, box: tuple[slice, ...]) -> Any:
        return self._src.read(box)


def plan_regions(
    source: Any,
    kind: str,
    *,
    leaf: int = DEFAULT_LEAF,
    max_steps: int = DEFAULT_MAX_STEPS,
    entropy: dict[str, Any] | None = None,
) -> list[tuple[int, int, list[int], float]]:
    """Temporal regions and leaf shapes of ``kind`` for ``source`` (a Store, a Source or an
    array): ``(start, end, [s_t, s_z, s_y, s_x], ratio)`` each. Only ``"ia"`` reads data (the
    sampled boxes of the entropy analysis; ``entropy`` passes options to it)."""
    check_kind(kind)
    shape = tuple(int(s) for s in source.shape)
    shape4 = _shape4(shape)
    leaf = check_count(leaf, "leaf", 1)
    max_steps = check_count(max_steps, "max_steps", 1)
    regions: list[tuple[int, int, float]] = []
    if kind == "ia" and shape4[0] >= 2:
        from .entropy import entropy_profile

        readable = source if hasattr(source, "__getitem__") else _Boxes(source)
        # Regions shorter than a leaf edge join a neighbour (see `entropy_profile`).
        prof = entropy_profile(readable, **{"min_region_steps": int(leaf), **(entropy or {})})
        regions = [
            (int(a), int(b), float(r))
            for (a, b), r in zip(prof.regions, prof.region_ratios, strict=True)
        ]
    return [
        (int(a), int(b), [int(x) for x in lf], float(r))
        for a, b, lf, r in _native.plan_index_regions(
            kind, shape4, int(leaf), regions, int(max_steps)
        )
    ]


def _layout_regions(store: Store, kind: str) -> list[tuple[int, int, list[int], float]] | None:
    """The regions a bricks store was laid out for, when it was laid out for ``kind``."""
    lay = store._meta["layout"]
    if lay.get("name") != "bricks" or lay.get("index_kind") != kind:
        return None
    cell = [int(c) for c in lay["cell"]]
    if store.ndim == 3:
        return [(0, 1, [1, *cell], 1.0)]
    out = []
    for start, end, steps in lay["regions"]:
        # The ratio the leaf length stands for (exact up to the power-of-two rounding).
        out.append((int(start), int(end), [int(steps), *cell], float(steps) / float(cell[0])))
    return out


def build_index(
    store: Store,
    kind: str = "ia",
    *,
    leaf: int | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    memory: int | str = "512M",
    progress: bool | None = None,
    entropy: dict[str, Any] | None = None,
) -> Index:
    """Builds the ``kind`` index of ``store`` and saves it in the store (replacing an older one).

    On a store laid out as ``bricks`` for this kind the leaves are its bricks; otherwise
    ``leaf`` (default 16) sets the spatial leaf size and, for ``"ia"``, the entropy analysis
    sets the regions. ``memory`` bounds the slabs read while computing leaf ranges. ``progress``
    shows a bar (default: when stderr is a tty)."""
    import sys

    check_kind(kind)
    if leaf is not None:
        leaf = check_count(leaf, "leaf", 1)
    max_steps = check_count(max_steps, "max_steps", 1)
    regions = None if leaf is not None else _layout_regions(store, kind)
    if regions is None:
        regions = plan_regions(
            store,
            kind,
            leaf=DEFAULT_LEAF if leaf is None else int(leaf),
            max_steps=max_steps,
            entropy=entropy,
        )
    mem = parse_bytes(memory, "memory")
    show = sys.stderr.isatty() if progress is None else progress
    bar = None
    cb = None
    if show:
        from tqdm.auto import tqdm

        bar = tqdm(total=0, unit="leaf", unit_scale=True, desc=f"index {kind}")

        def cb(done: int, total: int) -> None:
            assert bar is not None
            bar.total = total
            bar.n = done
            bar.refresh()

    try:
        native = _native.build_index(store._native, kind, regions, mem, cb)
    finally:
        if bar is not None:
            bar.close()
    return Index._from_native(native)


def load_index(store: Store, kind: str) -> Index:
    """The saved ``kind`` index of ``store``; FileNotFoundError if there is none,
    :class:`voxcast.StaleIndexError` if the store changed since, :class:`voxcast.CorruptIndexError`
    if the file is damaged."""
    check_kind(kind)
    return Index._from_native(_native.load_index(store._native, kind))
