"""Isosurface-index benchmark: the IA-2^n tree against the standard 2^n tree and T-BON on
hyperplane-cut isosurface queries (Kim 2008, §4.4, Tables 4.1 and 4.2).

    python -m voxcast.bench.index [--workdir DIR] [--json PATH] [--plots DIR] [--summary PATH]
        [--cold fadvise|drop_caches|auto] [--repeats 3] [--levels 4] [--quick] [--datasets a,b,c]

Data sets (generated once into the work directory as ``.npy`` files, then converted three
times, ``layout="bricks"`` with index ``ia``, ``2n`` and ``tbon``):

* ``a``: :func:`voxcast.datasets.time_varying` ``(80, 256, 448, 448)`` uint8 (4.1 GB): calm,
  turbulent, calm phases (the Richtmyer-Meshkov stand-in);
* ``b``: :func:`voxcast.datasets.jets` ``(200, 96, 96, 96)`` float32 (0.7 GB): rising plumes with
  steady, fast, steady and moderate phases (the Five Jets stand-in);
* ``c``: the same jets over a long series, ``(800, 112, 112, 112)`` float32 (4.5 GB): the Five
  Jets data of Fig. 4.5 (2000 steps of 128^3 float32 in the paper) at a size this machine's disk
  holds three times over, regions of clearly different entropy ratio, each hundreds of steps long.

Per data set: the entropy-ratio series and its temporal regions; the three indexes' sizes; and
for several isovalues (spread between the 20th and 80th percentile of sampled values) times
every cut type (t, z, y, x, each at an integer and at a fractional position) one query per index
kind, each repeated with a cold cache (the store's files dropped from the page cache and its
block cache cleared before every run). Medians over repeats of the query counters
(:attr:`voxcast.Store.last_query`). Effectiveness = data needed / data loaded, with data needed
computed independently with numpy from the exact cut volume read from the ``.npy`` file
(distinct corner samples of active cells, times the number of planes read). Every mesh's face
count is checked against :func:`voxcast.marching_cubes` on that cut volume. A cold read-only run
(traversal and reads, no triangulation) of the same query gives the time to read the active
blocks, the reference of the "total <= 1.5 x read-only I/O" target.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import common

KINDS = ("ia", "2n", "tbon")
DEFAULT_WORKDIR = Path("/var/tmp/voxcast-bench/index")
LEAF = 16
MAX_STEPS = 64
FETCH_DEPTH = 2
BATCH_LEAVES = 2048
CACHE_BYTES = "256M"
# No gap merging (adjacent pages still coalesce): the planner's 64K default, right for slices,
# would read the pages between a leaf's needed steps in IA and 2^n bricks stores (a time cut in
# an 8-step region would read all eight steps), which is not what the index asked for; the
# dissertation's page-based buffer manager counts loaded data this way too.
MAX_GAP = "0"
PERCENTILE_RANGE = (20.0, 80.0)

#: What the dissertation reports (§4.4): Table 4.1 (IA-2^n / 2^n, Richtmyer-Meshkov), Table 4.2
#: (IA-2^n / T-BON, Richtmyer-Meshkov and Jet) and the index size ratios stated in the text.
PAPER: dict[str, dict[str, Any]] = {
    "table_4_1": {
        "ia/2n": {
            "richtmyer_meshkov": {
                "loaded_data": 1.02,
                "effectiveness": 0.97,
                "disk_access_time": 1.01,
                "tree_traversal": 0.93,
                "total_time": 1.00,
            }
        }
    },
    "table_4_2": {
        "ia/tbon": {
            "richtmyer_meshkov": {
                "loaded_data": 1.10,
                "effectiveness": 0.91,
                "disk_access_time": 1.15,
                "tree_traversal": 0.71,
                "total_time": 0.98,
            },
            "jet": {
                "loaded_data": 1.05,
                "effectiveness": 0.94,
                "disk_access_time": 1.09,
                "tree_traversal": 0.70,
                "total_time": 0.98,
            },
        }
    },
    "size_ratios": {
        "richtmyer_meshkov": {"ia/2n": 0.70, "ia/tbon": 1 / 9},
        "jet": {"ia/tbon": 1 / 8},
    },
}

#: Table rows: (name, per-query field, paper name).
TABLE_ROWS = (
    ("loaded_data", "bytes_read"),
    ("effectiveness", "effectiveness"),
    ("disk_access_time", "io_secs"),
    ("tree_traversal", "traversal_secs"),
    ("total_time", "total_secs"),
)
EXTRA_ROWS = (
    ("visited_nodes", "visited_nodes"),
    ("active_leaves", "active_leaves"),
    ("requests", "requests"),
    ("mesh_time", "mesh_secs"),
)

#: Counters kept (medians over repeats) from ``Store.last_query`` / the read-only run.
QUERY_FIELDS = (
    "bytes_read",
    "requests",
    "active_leaves",
    "visited_nodes",
    "batches",
    "block_bytes",
    "payload_bytes",
    "cache_hits",
    "traversal_secs",
    "io_secs",
    "mesh_secs",
    "total_secs",
    "wall_secs",
    "faces",
    "vertices",
    "seam_vertices",
    "seam_peak_entries",
    "cpu_secs",
)
RO_FIELDS = (
    "bytes_read",
    "requests",
    "active_leaves",
    "visited_nodes",
    "traversal_secs",
    "io_secs",
    "total_secs",
    "wall_secs",
    "cpu_secs",
)

CUT_TYPES = ("t", "t~", "z", "z~", "y", "y~", "x", "x~")  # "~": fractional position


def _log(msg: str) -> None:
    print(msg, flush=True)


# --------------------------------------------------------------------------------------------
# data sets
# --------------------------------------------------------------------------------------------


def dataset_specs(quick: bool) -> dict[str, dict[str, Any]]:
    """name -> generator description (function name in :mod:`voxcast.datasets` and arguments)."""
    shapes = (
        {"a": (12, 32, 48, 48), "b": (16, 32, 32, 32), "c": (48, 32, 32, 32)}
        if quick
        else {"a": (80, 256, 448, 448), "b": (200, 96, 96, 96), "c": (800, 112, 112, 112)}
    )
    return {
        "a": {
            "generator": "time_varying",
            "shape": shapes["a"],
            "kwargs": {"dtype": "uint8", "seed": 0},
            "stands_for": "Richtmyer-Meshkov (uint8, calm/turbulent/calm)",
        },
        "b": {
            "generator": "jets",
            "shape": shapes["b"],
            "kwargs": {"dtype": "float32", "seed": 0},
            "stands_for": "Five Jets (float32, four phases)",
        },
        "c": {
            "generator": "jets",
            "shape": shapes["c"],
            "kwargs": {"dtype": "float32", "seed": 0},
            "stands_for": "Five Jets at scale (float32, four phases over a long series, Fig. 4.5)",
        },
    }


def _make_source(spec: dict[str, Any]) -> Any:
    from voxcast import datasets

    fn = getattr(datasets, spec["generator"])
    return fn(tuple(spec["shape"]), **spec["kwargs"])


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def materialize(src: Any, path: Path) -> dict[str, Any]:
    """Writes ``src`` to the .npy file ``path`` step by step (``open_memmap``), unless a file
    with the same source, shape and dtype is already there; returns facts about it."""
    side = path.with_name(path.name + ".json")
    meta = _read_json(side)
    if meta is not None and path.is_file() and meta.get("source") == src.name:
        try:
            arr = np.load(path, mmap_mode="r")
            ok = tuple(arr.shape) == tuple(src.shape) and arr.dtype == src.dtype
            del arr
        except (OSError, ValueError):
            ok = False
        if ok:
            return dict(meta, reused=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.npy")
    t0 = time.perf_counter()
    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=src.dtype, shape=tuple(src.shape))
    full = [slice(0, n) for n in src.shape]
    nt = src.shape[0]
    for t in range(nt):
        out[t] = src.read((slice(t, t + 1), *full[1:]))[0]
        if nt >= 20 and (t + 1) % max(1, nt // 10) == 0:
            _log(f"  generate {path.name}: {t + 1}/{nt} steps")
    out.flush()
    del out
    tmp.replace(path)
    secs = time.perf_counter() - t0
    meta = {
        "source": src.name,
        "shape": list(src.shape),
        "dtype": src.dtype.name,
        "nbytes": int(src.nbytes),
        "generate_secs": secs,
    }
    common.write_json_atomic(side, meta)
    return dict(meta, reused=False)


def prepare_store(
    npy: Path, path: Path, kind: str, *, max_gap: str = MAX_GAP, memory: str = "1G"
) -> tuple[Any, Any, dict]:
    """Converts ``npy`` into the bricks store ``path`` with index ``kind`` (reused when a store
    from the same .npy with that index opens fine); returns (store, index, facts)."""
    import voxcast
    from voxcast.index import plan_regions

    side = path.with_name(path.name + ".convert.json")
    # The regions this voxcast plans (IA: from the entropy analysis), so a store laid out by an
    # older rule is converted again.
    planned = plan_regions(np.load(npy, mmap_mode="r"), kind, leaf=LEAF, max_steps=MAX_STEPS)
    want = {
        "source": str(npy),
        "source_mtime_ns": npy.stat().st_mtime_ns,
        "layout": "bricks",
        "index": kind,
        "leaf": LEAF,
        "max_steps": MAX_STEPS,
        "regions": [[int(a), int(b), [int(x) for x in lf]] for a, b, lf, _ in planned],
    }
    meta = _read_json(side)
    if meta is not None and all(meta.get(k) == v for k, v in want.items()) and path.is_dir():
        try:
            st = voxcast.open(path, cache_bytes=CACHE_BYTES, direct=True, max_gap=max_gap)
            ix = st.index(kind)
            return st, ix, dict(meta, reused=True)
        except Exception as exc:  # any failure means: convert again
            _log(f"  {path.name}: cannot reuse ({type(exc).__name__}: {exc}); converting")
    t0 = time.perf_counter()
    st = voxcast.convert(
        npy,
        path,
        layout="bricks",
        index=kind,
        leaf=LEAF,
        max_steps=MAX_STEPS,
        memory=memory,
        overwrite=True,
        progress=False,
    )
    convert_secs = time.perf_counter() - t0
    ix = st.index(kind)
    meta = dict(want, convert_secs=convert_secs, index_build_secs=ix.build_secs)
    common.write_json_atomic(side, meta)
    del st
    st = voxcast.open(path, cache_bytes=CACHE_BYTES, direct=True, max_gap=max_gap)
    return st, st.index(kind), dict(meta, reused=False)


# --------------------------------------------------------------------------------------------
# queries and the independent reference
# --------------------------------------------------------------------------------------------


def choose_levels(npy: Path, count: int, seed: int = 0, samples: int = 400_000) -> dict:
    """``count`` isovalues spread evenly over the value range between the 20th and the 80th
    percentile of a random sample of the field: the midpoints of ``count`` equal sub-ranges
    (so neither end, which may be the data minimum, is used). Integer dtypes round them to
    integers (as with the paper's byte data); duplicates are dropped."""
    arr = np.load(npy, mmap_mode="r")
    rng = np.random.default_rng(seed)
    flat = arr.reshape(-1)
    n = flat.shape[0]
    idx = np.sort(rng.integers(0, n, size=min(samples, n)))
    vals = np.asarray(flat[idx], dtype=np.float64)
    lo, hi = (float(v) for v in np.percentile(vals, PERCENTILE_RANGE))
    raw = [lo + (hi - lo) * (i + 0.5) / count for i in range(count)]
    if arr.dtype.kind in "ui":
        levels = [float(round(v)) for v in raw]
    else:
        levels = [float(np.float32(v)) for v in raw]
    levels = sorted(set(levels))
    out = {
        "rule": "midpoints of equal sub-ranges of [p20, p80] of a random sample",
        "percentile_range": list(PERCENTILE_RANGE),
        "percentile_values": [lo, hi],
        "percentiles": [float(np.mean(vals < v) * 100.0) for v in levels],
        "levels": levels,
        "sample_size": len(idx),
        "sample_min": float(vals.min()),
        "sample_max": float(vals.max()),
    }
    del arr, flat
    return out


def choose_cuts(shape: Sequence[int], seed: int = 0) -> list[dict[str, Any]]:
    """Per axis t, z, y, x: an integer position in [0.15, 0.5) of the axis and a fractional one
    in [0.5, 0.85) (fixed seed)."""
    rng = np.random.default_rng(seed)
    cuts = []
    for axis, n in zip(("t", "z", "y", "x"), shape, strict=True):
        top = n - 1
        lo, mid, hi = round(0.15 * top), round(0.5 * top), round(0.85 * top)
        at_int = int(rng.integers(lo, max(mid, lo + 1)))
        base = min(int(rng.integers(mid, max(hi, mid + 1))), top - 1)
        frac = round(float(rng.uniform(0.15, 0.85)), 2)
        cuts.append({"axis": axis, "at": at_int, "fractional": False, "type": axis})
        cuts.append({"axis": axis, "at": base + frac, "fractional": True, "type": axis + "~"})
    return cuts


def cut_volume(arr: np.ndarray, axis: int, at: float) -> np.ndarray:
    """The exact 3-D cut volume of a 4-D array: the plane at an integer position, or the two
    neighbouring planes interpolated in float32 as ``(1 - w) a + w b``."""
    lo = math.floor(at)
    w = float(at) - lo
    take: list[slice | int] = [slice(None)] * 4
    if w == 0.0:
        take[axis] = lo
        return np.ascontiguousarray(arr[tuple(take)])
    take[axis] = slice(lo, lo + 2)
    both = np.asarray(arr[tuple(take)], dtype=np.float32)
    a = np.take(both, 0, axis=axis)
    b = np.take(both, 1, axis=axis)
    return np.ascontiguousarray(np.float32(1.0 - w) * a + np.float32(w) * b)


def _pair_reduce(v: np.ndarray, fn: Callable[[Any, Any], Any]) -> np.ndarray:
    for ax in range(3):
        n = v.shape[ax]
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax] = slice(0, n - 1)
        hi[ax] = slice(1, n)
        v = fn(v[tuple(lo)], v[tuple(hi)])
    return v


def needed_samples(vol: np.ndarray, level: float) -> tuple[int, int]:
    """(active cells, distinct corner samples of the active cells) of a 3-D volume; a cell is
    active when some of its 8 corners are > level and some are <= level."""
    if min(vol.shape) < 2:
        return 0, 0
    mn = _pair_reduce(vol, np.minimum)
    mx = _pair_reduce(vol, np.maximum)
    active = (mn <= level) & (mx > level)
    del mn, mx
    cells = int(np.count_nonzero(active))
    if cells == 0:
        return 0, 0
    c = active
    for ax in range(3):
        shape = list(c.shape)
        shape[ax] += 1
        d = np.zeros(shape, dtype=bool)
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax] = slice(0, shape[ax] - 1)
        hi[ax] = slice(1, shape[ax])
        d[tuple(lo)] |= c
        d[tuple(hi)] |= c
        c = d
    return cells, int(np.count_nonzero(c))


def _cold(st: Any, cold: common.ColdCache) -> None:
    cold.drop(st.files())
    st.clear_cache()


def _cpu_secs() -> float:
    """User + system CPU seconds of this process so far (all its threads).

    `process_time` reads CLOCK_PROCESS_CPUTIME_ID (nanoseconds); `os.times` counts clock
    ticks (10 ms), which reads 0.0 for the millisecond queries of a small run.
    """
    return time.process_time()


def run_full(st: Any, ix: Any, level: float, cut: dict[str, float]) -> dict[str, Any]:
    """One streamed query (`iter_isosurface`, the form a viewer uses): batches are counted and
    dropped, so the times are the query's own, without assembling one mesh afterwards."""
    from voxcast.iso import iter_isosurface

    c0 = _cpu_secs()
    t0 = time.perf_counter()
    faces = 0
    for batch in iter_isosurface(
        st, level, cut=cut, index=ix, fetch_depth=FETCH_DEPTH, batch_leaves=BATCH_LEAVES
    ):
        faces += int(batch.num_faces)
    wall = time.perf_counter() - t0
    cpu = _cpu_secs() - c0
    q = dict(st.last_query or {})
    q["wall_secs"] = wall
    q["cpu_secs"] = cpu
    q["mesh_faces"] = faces
    q.setdefault("faces", faces)
    return q


def run_read_only(st: Any, ix: Any, level: float, cut: dict[str, float]) -> dict[str, Any]:
    from voxcast import _native
    from voxcast.iso import _cut_plan, _native_cut

    j, at, axes = _cut_plan(st, cut)
    native_cut, spacing_xyz, origin_xyz = _native_cut(st, j, at, axes)
    c0 = _cpu_secs()
    t0 = time.perf_counter()
    q = _native.cut_isosurface(
        st._native,
        ix._native,
        float(level),
        native_cut,
        spacing_xyz,
        origin_xyz,
        fetch_depth=FETCH_DEPTH,
        max_batch_leaves=BATCH_LEAVES,
        read_only=True,
        on_batch=None,
    )
    q = dict(q)
    q["wall_secs"] = time.perf_counter() - t0
    q["cpu_secs"] = _cpu_secs() - c0
    return q


def _medians(runs: list[dict[str, Any]], fields: Sequence[str]) -> dict[str, Any]:
    return {f: common.median([r.get(f) for r in runs]) for f in fields}


# --------------------------------------------------------------------------------------------
# one data set
# --------------------------------------------------------------------------------------------


def bench_dataset(
    name: str,
    spec: dict[str, Any],
    workdir: Path,
    *,
    prefix: str,
    repeats: int,
    n_levels: int,
    cold: common.ColdCache,
    max_gap: str = MAX_GAP,
) -> dict[str, Any]:
    import voxcast
    from voxcast.index import entropy_profile

    src = _make_source(spec)
    npy = workdir / f"{prefix}{name}.npy"
    _log(f"[{name}] {src.name}: {src.nbytes / 1e9:.2f} GB -> {npy}")
    gen = materialize(src, npy)
    _log(
        f"[{name}] data: {'reused' if gen.get('reused') else 'generated'}"
        f" ({gen.get('generate_secs', 0.0):.1f} s to generate)"
    )
    rep: dict[str, Any] = {
        "generator": spec["generator"],
        "source": src.name,
        "stands_for": spec["stands_for"],
        "shape": list(src.shape),
        "dtype": src.dtype.name,
        "nbytes": int(src.nbytes),
        "npy": str(npy),
        "generate": gen,
        "stores": {},
    }
    stores: dict[str, tuple[Any, Any]] = {}
    for kind in KINDS:
        path = workdir / f"{prefix}{name}-{kind}.zarr"
        st, ix, facts = prepare_store(npy, path, kind, max_gap=max_gap)
        stores[kind] = (st, ix)
        store_bytes = sum(f.stat().st_size for f in common.files_under(path))
        rep["stores"][kind] = {
            "path": str(path),
            "io_backend": st.io_backend,
            "reused": facts.get("reused", False),
            "convert_secs": facts.get("convert_secs"),
            "index_build_secs": facts.get("index_build_secs"),
            "store_bytes": store_bytes,
            "index_size_bytes": ix.size_bytes,
            "num_nodes": ix.num_nodes,
            "num_leaves": ix.num_leaves,
            "regions": ix.regions,
            "layout": st.layout_params,
        }
        _log(
            f"[{name}] {kind}: index {ix.size_bytes} B, {ix.num_nodes} nodes, "
            f"{ix.num_leaves} leaves, leaves {[r['leaf'] for r in ix.regions]}"
            + (
                " (reused)"
                if facts.get("reused")
                else f", converted in {facts['convert_secs']:.1f} s"
            )
        )
    sizes = {k: rep["stores"][k]["index_size_bytes"] for k in KINDS}
    rep["index_sizes"] = {
        "bytes": sizes,
        "ia/2n": common.ratio(sizes["ia"], sizes["2n"]),
        "ia/tbon": common.ratio(sizes["ia"], sizes["tbon"]),
    }

    t0 = time.perf_counter()
    prof = entropy_profile(stores["ia"][0])
    rep["entropy"] = dict(prof.to_dict(), secs=time.perf_counter() - t0)
    _log(
        f"[{name}] entropy regions {prof.regions} ratios "
        f"{[round(r, 2) for r in prof.region_ratios]}"
    )

    lv = choose_levels(npy, n_levels)
    rep["levels"] = lv
    levels = lv["levels"]
    cuts = choose_cuts(src.shape)
    rep["cuts"] = cuts
    _log(f"[{name}] levels {levels}; cuts {[(c['axis'], c['at']) for c in cuts]}")

    # The independent reference, from the .npy file (never through the store).
    ref: dict[tuple[int, int], dict[str, Any]] = {}
    arr = np.load(npy, mmap_mode="r")
    itemsize = arr.dtype.itemsize
    for ci, c in enumerate(cuts):
        t_ref = time.perf_counter()
        vol = cut_volume(arr, "tzyx".index(c["axis"]), c["at"])
        read_secs = time.perf_counter() - t_ref
        planes = 2 if c["fractional"] else 1
        for li, level in enumerate(levels):
            t1 = time.perf_counter()
            cells, corners = needed_samples(vol, level)
            faces = int(voxcast.marching_cubes(vol, level).num_faces)
            ref[(ci, li)] = {
                "active_cells": cells,
                "corner_samples": corners,
                "needed_bytes": corners * itemsize * planes,
                "planes": planes,
                "reference_faces": faces,
                "cut_volume_shape": list(vol.shape),
                "reference_secs": time.perf_counter() - t1,
                "cut_read_secs": read_secs,
            }
        del vol
    del arr
    cold.drop([npy])  # free the page cache the reference used

    queries: list[dict[str, Any]] = []
    mismatches: list[dict[str, Any]] = []
    total_q = len(cuts) * len(levels)
    for ci, c in enumerate(cuts):
        cut = {c["axis"]: c["at"]}
        for li, level in enumerate(levels):
            r = ref[(ci, li)]
            qrep: dict[str, Any] = {
                "cut_type": c["type"],
                "axis": c["axis"],
                "at": c["at"],
                "fractional": c["fractional"],
                "level": level,
                **r,
                "kinds": {},
            }
            runs: dict[str, list[dict[str, Any]]] = {k: [] for k in KINDS}
            ro_runs: dict[str, list[dict[str, Any]]] = {k: [] for k in KINDS}
            for _rep in range(repeats):
                for kind in KINDS:
                    st, ix = stores[kind]
                    _cold(st, cold)
                    runs[kind].append(run_full(st, ix, level, cut))
                for kind in KINDS:
                    st, ix = stores[kind]
                    _cold(st, cold)
                    ro_runs[kind].append(run_read_only(st, ix, level, cut))
            for kind in KINDS:
                med = _medians(runs[kind], QUERY_FIELDS)
                ro = _medians(ro_runs[kind], RO_FIELDS)
                faces_seen = sorted({int(x["mesh_faces"]) for x in runs[kind]})
                match = faces_seen == [r["reference_faces"]]
                if not match:
                    mismatches.append(
                        {
                            "dataset": name,
                            "kind": kind,
                            "cut": cut,
                            "level": level,
                            "faces": faces_seen,
                            "reference_faces": r["reference_faces"],
                            "active_leaves": med["active_leaves"],
                        }
                    )
                ro_io = ro.get("io_secs")
                qrep["kinds"][kind] = {
                    "median": med,
                    "read_only": ro,
                    "faces_match": match,
                    "faces_seen": faces_seen,
                    "effectiveness": (
                        common.ratio(r["needed_bytes"], med["bytes_read"])
                        if r["needed_bytes"] > 0
                        else None
                    ),
                    "total_over_ro_io": common.ratio(med["total_secs"], ro_io),
                    "wall_over_ro_io": common.ratio(med["wall_secs"], ro_io),
                    "runs": runs[kind],
                    "read_only_runs": ro_runs[kind],
                }
            queries.append(qrep)
            k = qrep["kinds"]
            _log(
                f"[{name}] {len(queries)}/{total_q} cut {c['axis']}={c['at']} level {level}: "
                f"faces {r['reference_faces']}"
                + "".join(
                    f" | {kind} {k[kind]['median']['bytes_read'] / 1e6:.1f} MB "
                    f"{k[kind]['median']['total_secs'] * 1e3:.0f} ms"
                    f" (ro io {k[kind]['read_only']['io_secs'] * 1e3:.0f} ms)"
                    + ("" if k[kind]["faces_match"] else " FACES MISMATCH")
                    for kind in KINDS
                )
            )
    rep["queries"] = queries
    rep["mismatches"] = mismatches
    rep["summary"] = summarize(rep)
    return rep


# --------------------------------------------------------------------------------------------
# summary, targets
# --------------------------------------------------------------------------------------------


def _value(q: dict[str, Any], kind: str, field: str) -> float | None:
    k = q["kinds"][kind]
    if field == "effectiveness":
        return k["effectiveness"]
    if field == "total_over_ro_io":
        return k["total_over_ro_io"]
    if field == "ro_io_secs":
        return k["read_only"]["io_secs"]
    if field == "ro_cpu_secs":
        return k["read_only"].get("cpu_secs")
    return k["median"].get(field)


def _mean(xs: Sequence[float | None]) -> float | None:
    vals = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    return sum(vals) / len(vals) if vals else None


def _kind_means(queries: list[dict[str, Any]]) -> dict[str, dict[str, float | None]]:
    fields = [f for _, f in TABLE_ROWS + EXTRA_ROWS] + [
        "faces",
        "wall_secs",
        "ro_io_secs",
        "total_over_ro_io",
        "cpu_secs",
        "ro_cpu_secs",
    ]
    out: dict[str, dict[str, float | None]] = {}
    for kind in KINDS:
        # Queries with no active cells have no effectiveness; they are left out of its mean only.
        out[kind] = {f: _mean([_value(q, kind, f) for q in queries]) for f in fields}
    return out


def _ratio_table(
    queries: list[dict[str, Any]], means: dict[str, dict[str, float | None]], a: str, b: str
) -> dict[str, Any]:
    """Ratios a/b of the mean values (the paper's tables) and, beside, the mean of per-query
    ratios."""
    rows = {}
    for row, field in TABLE_ROWS + EXTRA_ROWS:
        per_q = [common.ratio(_value(q, a, field), _value(q, b, field)) for q in queries]
        rows[row] = {
            "ratio_of_means": common.ratio(means[a][field], means[b][field]),
            "mean_of_ratios": _mean(per_q),
        }
    return rows


def summarize(rep: dict[str, Any]) -> dict[str, Any]:
    queries = rep["queries"]
    means = _kind_means(queries)
    by_cut: dict[str, Any] = {}
    for ct in CUT_TYPES:
        qs = [q for q in queries if q["cut_type"] == ct]
        if qs:
            by_cut[ct] = _kind_means(qs)
    sizes = rep["index_sizes"]
    t_ia_2n = _ratio_table(queries, means, "ia", "2n")
    t_ia_tbon = _ratio_table(queries, means, "ia", "tbon")
    ro_ia = means["ia"]
    per_q_ratio = [q["kinds"]["ia"]["total_over_ro_io"] for q in queries]
    per_q_ratio = [x for x in per_q_ratio if x is not None]
    sum_total = sum(_value(q, "ia", "total_secs") or 0.0 for q in queries)
    sum_ro = sum(_value(q, "ia", "ro_io_secs") or 0.0 for q in queries)
    total_vs_ro = common.ratio(sum_total, sum_ro)
    # With perfect overlap a query still needs its CPU time spread over the cores: a floor.
    cores = os.cpu_count() or 1
    sum_cpu = sum(_value(q, "ia", "cpu_secs") or 0.0 for q in queries)
    sum_ro_cpu = sum(_value(q, "ia", "ro_cpu_secs") or 0.0 for q in queries)
    cpu_floor = common.ratio(sum_cpu / cores, sum_ro)
    eff_ratio = t_ia_tbon["effectiveness"]["ratio_of_means"]
    total_ratio = t_ia_tbon["total_time"]["ratio_of_means"]

    def target(name: str, value: float | None, op: str, threshold: float, how: str) -> dict:
        ok = None if value is None else (value <= threshold if op == "<=" else value >= threshold)
        return {
            "target": name,
            "value": value,
            "op": op,
            "threshold": threshold,
            "pass": ok,
            "how": how,
        }

    targets = [
        target(
            "IA index size <= 1/8 of T-BON's",
            sizes["ia/tbon"],
            "<=",
            1 / 8,
            "on-disk index bytes, IA / T-BON",
        ),
        target(
            "IA index size <= 3/4 of 2^n's",
            sizes["ia/2n"],
            "<=",
            0.75,
            "on-disk index bytes, IA / 2^n",
        ),
        target(
            "IA effectiveness >= 0.9 x T-BON's",
            eff_ratio,
            ">=",
            0.9,
            "mean effectiveness over queries with active cells, IA / T-BON",
        ),
        target(
            "IA total time <= T-BON total time",
            total_ratio,
            "<=",
            1.0,
            "mean cold total_secs over all queries, IA / T-BON",
        ),
        target(
            "IA total <= 1.5 x read-only I/O",
            total_vs_ro,
            "<=",
            1.5,
            "sum over queries of IA cold total_secs / sum of IA cold read-only io_secs",
        ),
    ]
    return {
        "queries": len(queries),
        "queries_with_surface": sum(1 for q in queries if q["active_cells"] > 0),
        "means": means,
        "by_cut_type": by_cut,
        "ratios": {"ia/2n": t_ia_2n, "ia/tbon": t_ia_tbon},
        "index_sizes": sizes,
        "total_over_ro_io": {
            "ratio_of_sums": total_vs_ro,
            "mean_of_per_query": _mean(per_q_ratio),
            "max_per_query": max(per_q_ratio) if per_q_ratio else None,
            "queries_within_1_5": sum(1 for x in per_q_ratio if x <= 1.5),
            "cores": cores,
            "cpu_secs": sum_cpu,
            "ro_cpu_secs": sum_ro_cpu,
            "ro_io_secs": sum_ro,
            "cpu_floor_over_ro_io": cpu_floor,
            "queries": len(per_q_ratio),
            "by_kind_ratio_of_sums": {
                kind: common.ratio(
                    sum(_value(q, kind, "total_secs") or 0.0 for q in queries),
                    sum(_value(q, kind, "ro_io_secs") or 0.0 for q in queries),
                )
                for kind in KINDS
            },
        },
        "mismatches": len(rep["mismatches"]),
        "targets": targets,
        "ia_mean_ro_io_secs": ro_ia.get("ro_io_secs"),
    }


# --------------------------------------------------------------------------------------------
# plots
# --------------------------------------------------------------------------------------------


def plot(report: dict[str, Any], plot_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_dir.mkdir(parents=True, exist_ok=True)
    made: list[Path] = []
    dss = report["datasets"]
    colors = {"ia": "tab:blue", "2n": "tab:orange", "tbon": "tab:green"}

    # Entropy-ratio series with the detected regions shaded (Fig. 4.5).
    for name, d in dss.items():
        e = d["entropy"]
        fig, ax = plt.subplots(figsize=(7.5, 3.6))
        shades = ("#dde8f5", "#f5e6d6", "#e0f0dd", "#efe0f0")
        ia_regions = d["stores"]["ia"]["regions"]
        for k, ((a, b), rr) in enumerate(zip(e["regions"], e["region_ratios"], strict=True)):
            ax.axvspan(a, b, color=shades[k % len(shades)], alpha=0.9, lw=0)
            ax.hlines(rr, a, b, colors="k", linestyles="--", lw=1)
            leaf = next(
                (r["leaf"] for r in ia_regions if r["start"] <= a < r["end"]),
                None,
            )
            label = f"{rr:.2f}" + (f"\ns_t={leaf[0]}" if leaf else "")
            ax.text((a + b) / 2, rr, label, ha="center", va="bottom", fontsize=8)
        ax.plot(e["times"], e["ratios"], "o-", ms=3, color="tab:red", label="entropy ratio")
        ax.set_xlabel("reference time step")
        ax.set_ylabel("spatial / temporal entropy")
        ax.set_title(f"dataset {name}: {d['source']}", fontsize=8)
        ax.set_xlim(0, d["shape"][0])
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8, loc="upper right")
        fig.tight_layout()
        p = plot_dir / f"entropy_{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        made.append(p)

    # Tables 4.1 / 4.2 as bar charts, with the paper's values.
    rows = [r for r, _ in TABLE_ROWS]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    paper_cols = {
        "ia/2n": [("RM (paper)", PAPER["table_4_1"]["ia/2n"]["richtmyer_meshkov"])],
        "ia/tbon": [
            ("RM (paper)", PAPER["table_4_2"]["ia/tbon"]["richtmyer_meshkov"]),
            ("Jet (paper)", PAPER["table_4_2"]["ia/tbon"]["jet"]),
        ],
    }
    for ax, pair, title in zip(
        axes,
        ("ia/2n", "ia/tbon"),
        ("IA-2^n / 2^n (Table 4.1)", "IA-2^n / T-BON (Table 4.2)"),
        strict=True,
    ):
        cols = [(f"{n} (measured)", d["summary"]["ratios"][pair]) for n, d in dss.items()]
        series: list[tuple[str, list[float]]] = [
            (lab, [t[r]["ratio_of_means"] or 0.0 for r in rows]) for lab, t in cols
        ] + [(lab, [t[r] for r in rows]) for lab, t in paper_cols[pair]]
        width = 0.8 / len(series)
        for i, (lab, vals) in enumerate(series):
            hatch = "//" if "paper" in lab else None
            ax.bar(
                [x + i * width for x in range(len(rows))],
                vals,
                width,
                label=lab,
                hatch=hatch,
                alpha=0.6 if hatch else 1.0,
            )
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_xticks([x + 0.4 - width / 2 for x in range(len(rows))])
        ax.set_xticklabels([r.replace("_", "\n") for r in rows], fontsize=8)
        ax.set_title(title)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("ratio (mean over queries)")
    fig.tight_layout()
    p = plot_dir / "ratios_tables_4_1_4_2.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    made.append(p)

    # Index sizes.
    fig, ax = plt.subplots(figsize=(6, 3.6))
    names = list(dss)
    width = 0.8 / len(KINDS)
    for i, kind in enumerate(KINDS):
        ax.bar(
            [x + i * width for x in range(len(names))],
            [dss[n]["index_sizes"]["bytes"][kind] for n in names],
            width,
            label=kind,
            color=colors[kind],
        )
    ax.set_yscale("log")
    ax.set_xticks([x + width for x in range(len(names))])
    ax.set_xticklabels([f"dataset {n}" for n in names])
    ax.set_ylabel("index size on disk (bytes)")
    ax.legend()
    fig.tight_layout()
    p = plot_dir / "index_sizes.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    made.append(p)

    # Times per cut type per kind (stacked traversal / io / mesh, read-only io as a marker).
    for name, d in dss.items():
        by = d["summary"]["by_cut_type"]
        cts = [c for c in CUT_TYPES if c in by]
        fig, axs = plt.subplots(1, 2, figsize=(11, 4))
        ax = axs[0]
        for i, kind in enumerate(KINDS):
            xs = [x + i * width for x in range(len(cts))]
            tot = [(by[c][kind]["total_secs"] or 0.0) * 1e3 for c in cts]
            io = [(by[c][kind]["io_secs"] or 0.0) * 1e3 for c in cts]
            ro = [(by[c][kind]["ro_io_secs"] or 0.0) * 1e3 for c in cts]
            ax.bar(xs, tot, width, color=colors[kind], label=f"{kind} total")
            ax.bar(xs, io, width * 0.45, color="k", alpha=0.35, label="io" if i == 0 else None)
            ax.scatter(
                xs, ro, marker="_", s=120, color="r", label="read-only io" if i == 0 else None
            )
        ax.set_xticks([x + width for x in range(len(cts))])
        ax.set_xticklabels([c.replace("~", " frac") for c in cts], fontsize=8)
        ax.set_ylabel("ms (mean over isovalues, median of cold repeats)")
        ax.set_title(f"dataset {name}: query time by cut type")
        ax.legend(fontsize=7)
        ax = axs[1]
        for i, kind in enumerate(KINDS):
            xs = [x + i * width for x in range(len(cts))]
            ax.bar(
                xs,
                [(by[c][kind]["bytes_read"] or 0.0) / 1e6 for c in cts],
                width,
                color=colors[kind],
                label=kind,
            )
        ax.set_xticks([x + width for x in range(len(cts))])
        ax.set_xticklabels([c.replace("~", " frac") for c in cts], fontsize=8)
        ax.set_ylabel("MB loaded")
        ax.set_title(f"dataset {name}: loaded data by cut type")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = plot_dir / f"times_by_cut_{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        made.append(p)
    return made


# --------------------------------------------------------------------------------------------
# markdown summary
# --------------------------------------------------------------------------------------------


def _fmt(x: Any, nd: int = 3) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, int):
        return f"{x:,}"
    return f"{x:.{nd}f}"


def _bytes(n: float | None) -> str:
    if n is None:
        return "n/a"
    for unit, div in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= div:
            return f"{n / div:.2f} {unit}"
    return f"{int(n)} B"


def summary_markdown(report: dict[str, Any], plots: Sequence[Path] = ()) -> str:
    L: list[str] = []
    L.append("# Isosurface-index benchmark (Kim 2008, Tables 4.1 and 4.2)")
    L.append("")
    L.append(
        "Generated by `voxcast.bench.index` from the measurements in the JSON report; do not "
        "edit by hand."
    )
    L.append("")
    L.append(f"- Command: `{report['command']}`")
    m = report["machine"]
    L.append(
        f"- Machine: {m.get('cpu_model')}, {m.get('nproc')} cores, "
        f"{_bytes(m.get('mem_total_bytes'))} RAM, {m.get('kernel')}, date {m.get('date_utc')}"
    )
    o = report["options"]
    L.append(
        f"- Cold cache before every run: `{o['cold']}` on the store's files + block cache "
        f"cleared; {o['repeats']} repeats (medians); stores opened with cache {o['cache_bytes']}, "
        f"direct I/O {o['direct']}, max_gap {o['max_gap']}; fetch_depth {o['fetch_depth']}, "
        f"batch_leaves {o['batch_leaves']}; leaf {o['leaf']}, IA max_steps {o['max_steps']}; "
        "full queries streamed (`iter_isosurface`, batches counted and dropped), read-only runs "
        "the same traversal and reads without triangulation"
    )
    L.append(
        f"- Runtime: {report['runtime_secs'] / 60:.1f} min; face-count mismatches vs "
        f"`voxcast.marching_cubes`: **{report['mismatches_total']}**"
    )
    if line := common.build_line(report.get("build") or {}):
        L.append(line)
    la = report.get("load_average") or {}
    if la.get("start") or la.get("end"):
        L.append(
            f"- Load average (1, 5, 15 min) at start {la.get('start')}, at end {la.get('end')} "
            f"(timings on a shared machine include contention)"
        )
    L.append("")
    L.append("## Targets")
    L.append("")
    names = list(report["datasets"])
    L.append("| target | " + " | ".join(f"dataset {n}" for n in names) + " |")
    L.append("|---|" + "---|" * len(names))
    first = report["datasets"][names[0]]["summary"]["targets"] if names else []
    for i, t0 in enumerate(first):
        cells = []
        for n in names:
            t = report["datasets"][n]["summary"]["targets"][i]
            verdict = "n/a" if t["pass"] is None else ("PASS" if t["pass"] else "FAIL")
            cells.append(f"{verdict} ({_fmt(t['value'])})")
        L.append(f"| {t0['target']} | " + " | ".join(cells) + " |")
    L.append("")
    L.append(
        "Ratios are of the means over all queries (every isovalue × every cut type), as "
        "in the paper's tables; the mean of per-query ratios is given in parentheses."
    )
    L.append("")
    rows = [r for r, _ in TABLE_ROWS + EXTRA_ROWS]
    for name, d in report["datasets"].items():
        s = d["summary"]
        L.append(f"## Dataset {name}: {d['source']}")
        L.append("")
        L.append(
            f"{d['stands_for']}; {_bytes(d['nbytes'])}; {s['queries']} queries "
            f"({s['queries_with_surface']} with a surface), isovalues "
            f"{[float(f'{v:.4g}') for v in d['levels']['levels']]} (at sample percentiles "
            f"{[round(p) for p in d['levels']['percentiles']]})."
        )
        L.append("")
        e = d["entropy"]
        L.append(
            "Entropy regions (steps): "
            + ", ".join(
                f"{a}–{b}: ratio {r:.2f}"
                for (a, b), r in zip(e["regions"], e["region_ratios"], strict=True)
            )
        )
        L.append("")
        L.append(
            "| index | size | nodes | leaves | regions (start–end: leaf t×z×y×x) | "
            "convert s | index build s |"
        )
        L.append("|---|---|---|---|---|---|---|")
        for kind in KINDS:
            st = d["stores"][kind]
            regs = "; ".join(
                f"{r['start']}–{r['end']}: {'×'.join(str(v) for v in r['leaf'])}"
                + (f" ({r['trees']} trees)" if r.get("trees", 1) > 1 else "")
                for r in st["regions"]
            )
            L.append(
                f"| {kind} | {_bytes(st['index_size_bytes'])} | {st['num_nodes']:,} | "
                f"{st['num_leaves']:,} | {regs} | {_fmt(st['convert_secs'], 1)}"
                f"{' (reused)' if st['reused'] else ''} | {_fmt(st['index_build_secs'], 2)} |"
            )
        L.append("")
        L.append(
            f"Index size IA/2^n = {_fmt(s['index_sizes']['ia/2n'])}, "
            f"IA/T-BON = {_fmt(s['index_sizes']['ia/tbon'])}."
        )
        L.append("")
        L.append("| ratio | IA / 2^n | IA / T-BON |")
        L.append("|---|---|---|")
        for r in rows:
            a = s["ratios"]["ia/2n"][r]
            b = s["ratios"]["ia/tbon"][r]
            L.append(
                f"| {r.replace('_', ' ')} | {_fmt(a['ratio_of_means'])} "
                f"({_fmt(a['mean_of_ratios'])}) | {_fmt(b['ratio_of_means'])} "
                f"({_fmt(b['mean_of_ratios'])}) |"
            )
        L.append("")
        L.append("Means over queries (cold):")
        L.append("")
        L.append(
            "| kind | loaded | effectiveness | io ms | traversal ms | mesh ms | total ms "
            "| read-only io ms | visited nodes | active leaves |"
        )
        L.append("|---|---|---|---|---|---|---|---|---|---|")
        for kind in KINDS:
            mk = s["means"][kind]
            L.append(
                f"| {kind} | {_bytes(mk['bytes_read'])} | {_fmt(mk['effectiveness'], 4)} | "
                f"{_fmt((mk['io_secs'] or 0) * 1e3, 1)} | "
                f"{_fmt((mk['traversal_secs'] or 0) * 1e3, 3)} | "
                f"{_fmt((mk['mesh_secs'] or 0) * 1e3, 1)} | "
                f"{_fmt((mk['total_secs'] or 0) * 1e3, 1)} | "
                f"{_fmt((mk['ro_io_secs'] or 0) * 1e3, 1)} | "
                f"{_fmt(mk['visited_nodes'], 0)} | {_fmt(mk['active_leaves'], 0)} |"
            )
        L.append("")
        L.append("By cut type (means over isovalues; `~` = fractional position):")
        L.append("")
        L.append(
            "| cut | "
            + " | ".join(f"{k} loaded / eff. / total ms / read-only io ms" for k in KINDS)
            + " |"
        )
        L.append("|---|" + "---|" * len(KINDS))
        for ct, bm in s["by_cut_type"].items():
            cells = [
                f"{_bytes(bm[k]['bytes_read'])} / {_fmt(bm[k]['effectiveness'], 4)} / "
                f"{_fmt((bm[k]['total_secs'] or 0) * 1e3, 0)} / "
                f"{_fmt((bm[k]['ro_io_secs'] or 0) * 1e3, 0)}"
                for k in KINDS
            ]
            L.append(f"| {ct} | " + " | ".join(cells) + " |")
        L.append("")
        tr = s["total_over_ro_io"]
        L.append(
            f"Total / read-only I/O (IA): ratio of sums {_fmt(tr['ratio_of_sums'])}, mean per "
            f"query {_fmt(tr['mean_of_per_query'])}, max {_fmt(tr['max_per_query'])}, "
            f"{tr['queries_within_1_5']}/{tr['queries']} queries within 1.5 "
            f"(other kinds, ratio of sums: "
            + ", ".join(f"{k} {_fmt(v)}" for k, v in tr["by_kind_ratio_of_sums"].items())
            + ")."
        )
        if tr.get("cpu_floor_over_ro_io") is not None:
            L.append("")
            L.append(
                f"CPU (IA, summed over queries): full queries {_fmt(tr['cpu_secs'])} s, "
                f"read-only runs {_fmt(tr['ro_cpu_secs'])} s (over {_fmt(tr['ro_io_secs'])} s "
                f"of read-only I/O). Spread perfectly over the {tr['cores']} cores, the full "
                f"queries' CPU alone would take {_fmt(tr['cpu_floor_over_ro_io'])}x the "
                "read-only I/O time: the floor of the total / read-only ratio on this machine."
            )
        L.append("")
        L.append("Targets:")
        L.append("")
        L.append("| target | measured | pass |")
        L.append("|---|---|---|")
        for t in s["targets"]:
            verdict = "n/a" if t["pass"] is None else ("PASS" if t["pass"] else "FAIL")
            L.append(
                f"| {t['target']} | {_fmt(t['value'])} ({t['op']} {_fmt(t['threshold'])}; "
                f"{t['how']}) | {verdict} |"
            )
        L.append("")
        if d["mismatches"]:
            L.append("Face-count mismatches:")
            L.append("")
            for mm in d["mismatches"]:
                L.append(f"- {json.dumps(mm)}")
            L.append("")
    L.append("## Paper (§4.4)")
    L.append("")
    L.append("| ratio | T4.1 IA/2^n RM | T4.2 IA/T-BON RM | T4.2 IA/T-BON Jet |")
    L.append("|---|---|---|---|")
    for r, _ in TABLE_ROWS:
        L.append(
            f"| {r.replace('_', ' ')} | {PAPER['table_4_1']['ia/2n']['richtmyer_meshkov'][r]} | "
            f"{PAPER['table_4_2']['ia/tbon']['richtmyer_meshkov'][r]} | "
            f"{PAPER['table_4_2']['ia/tbon']['jet'][r]} |"
        )
    L.append("")
    L.append("Index size: IA ≈ 0.7 × 2^n and ≈ 1/9 × T-BON (RM), ≈ 1/8 × T-BON (Jet).")
    L.append("")
    L.extend(common.plots_markdown(plots))
    return "\n".join(L)


# --------------------------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------------------------


def run(
    *,
    workdir: Path = DEFAULT_WORKDIR,
    json_path: Path | None = None,
    plot_dir: Path | None = None,
    summary_path: Path | None = None,
    cold_method: str = "fadvise",
    repeats: int = 3,
    n_levels: int = 4,
    quick: bool = False,
    names: Sequence[str] | None = None,
    command: str | None = None,
    max_gap: str = MAX_GAP,
) -> dict[str, Any]:
    t_start = time.perf_counter()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    specs = dataset_specs(quick)
    names = list(names) if names else list(specs)
    for n in names:
        if n not in specs:
            raise SystemExit(f"unknown dataset {n!r}; choose from {', '.join(specs)}")
    cold = common.ColdCache(cold_method)
    report: dict[str, Any] = {
        "benchmark": "isosurface-index",
        "paper": PAPER,
        "command": command or "python -m voxcast.bench.index",
        "argv": list(sys.argv),
        "machine": common.machine_facts(workdir, packages=("numpy", "matplotlib", "voxcast")),
        "options": {
            "workdir": str(workdir),
            "quick": quick,
            "repeats": repeats,
            "levels": n_levels,
            "cold": cold.method,
            "cold_requested": cold_method,
            "cache_bytes": CACHE_BYTES,
            "direct": True,
            "max_gap": max_gap,
            "fetch_depth": FETCH_DEPTH,
            "batch_leaves": BATCH_LEAVES,
            "leaf": LEAF,
            "max_steps": MAX_STEPS,
            "percentile_range": list(PERCENTILE_RANGE),
        },
        "build": common.build_facts(),
        "load_average": {"start": common.loadavg()},
        "datasets": {},
    }
    prefix = "quick-" if quick else ""
    for name in names:
        report["datasets"][name] = bench_dataset(
            name,
            specs[name],
            workdir,
            prefix=prefix,
            repeats=repeats,
            n_levels=n_levels,
            cold=cold,
            max_gap=max_gap,
        )
    report["io_backends"] = sorted(
        {s["io_backend"] for d in report["datasets"].values() for s in d["stores"].values()}
    )
    report["cold_cache"] = {
        "method": cold.method,
        "fallback_reason": cold.fallback_reason,
        "drops": cold.drops,
        "files_advised": cold.files_advised,
        "errors": list(cold._errors),
    }
    report["mismatches_total"] = sum(len(d["mismatches"]) for d in report["datasets"].values())
    report["targets"] = [
        dict(t, dataset=n) for n, d in report["datasets"].items() for t in d["summary"]["targets"]
    ]
    report["runtime_secs"] = time.perf_counter() - t_start
    report["load_average"]["end"] = common.loadavg()
    made: list[Path] = []
    if plot_dir is not None:
        made = plot(report, Path(plot_dir))
        report["plots"] = [str(p) for p in made]
    if json_path is not None:
        common.write_json_atomic(json_path, report)
        if summary_path is None:
            summary_path = Path(json_path).parent / "README.md"
    if summary_path is not None:
        rel = [p for p in made if p.parent.resolve() == Path(summary_path).parent.resolve()]
        Path(summary_path).parent.mkdir(parents=True, exist_ok=True)
        Path(summary_path).write_text(summary_markdown(report, rel) + "\n")
    _print_summary(report)
    return report


def _print_summary(report: dict[str, Any]) -> None:
    for name, d in report["datasets"].items():
        s = d["summary"]
        _log(f"== dataset {name} ({s['queries']} queries, {s['mismatches']} face mismatches)")
        _log(
            f"   index sizes {s['index_sizes']['bytes']}  IA/2n {_fmt(s['index_sizes']['ia/2n'])}"
            f"  IA/T-BON {_fmt(s['index_sizes']['ia/tbon'])}"
        )
        for r, _ in TABLE_ROWS:
            _log(
                f"   {r:<18} IA/2n {_fmt(s['ratios']['ia/2n'][r]['ratio_of_means'])}"
                f"   IA/T-BON {_fmt(s['ratios']['ia/tbon'][r]['ratio_of_means'])}"
            )
        for t in s["targets"]:
            verdict = "n/a" if t["pass"] is None else ("PASS" if t["pass"] else "FAIL")
            _log(f"   [{verdict}] {t['target']}: {_fmt(t['value'])}")
    _log(f"runtime {report['runtime_secs']:.0f} s")


def series_specs() -> list[dict[str, Any]]:
    """Fields of the series-length sweep, about 4 GB each: dataset a, the same generator over
    longer series, and a long jets series (specs as :func:`dataset_specs` gives them)."""
    a = dataset_specs(False)["a"]
    longer = [
        (160, 256, 320, 320),
        (256, 256, 256, 256),
        (320, 192, 256, 256),
        (400, 160, 256, 256),
    ]
    jets = dataset_specs(False)["c"]
    return [a, *({**a, "shape": shape} for shape in longer), jets]


def series_sweep(
    specs: Sequence[dict[str, Any]] | None = None, leaf: int = 16
) -> list[dict[str, Any]]:
    """IA against 2^n leaf counts for fields of the same generators and size but different
    series lengths (default :func:`series_specs`), from the region planner alone (it reads only
    the entropy analysis' sample boxes, so no store is written): the leaf count is each
    region's temporal layers times the spatial leaves. Index sizes follow leaf counts (nodes
    per leaf: 1.27-1.29 on dataset a)."""
    from voxcast.index.store_index import plan_regions

    out = []
    for spec in series_specs() if specs is None else specs:
        shape = tuple(spec["shape"])
        dtype = spec["kwargs"]["dtype"]
        src = _make_source(spec)
        spatial = math.prod(math.ceil(n / leaf) for n in shape[1:])
        row: dict[str, Any] = {"generator": spec["generator"], "shape": list(shape), "dtype": dtype}
        row["nbytes"] = math.prod(shape) * np.dtype(dtype).itemsize
        for kind in ("ia", "2n"):
            regs = plan_regions(src, kind, leaf=leaf)
            layers = sum(math.ceil((b - a) / lf[0]) for a, b, lf, _ in regs)
            row[kind] = {
                "leaves": layers * spatial,
                "regions": [
                    {"start": a, "end": b, "leaf_steps": lf[0], "ratio": r} for a, b, lf, r in regs
                ],
            }
        row["ia_over_2n_leaves"] = row["ia"]["leaves"] / row["2n"]["leaves"]
        out.append(row)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(
        prog="python -m voxcast.bench.index", description=(__doc__ or "").split("\n\n")[0]
    )
    p.add_argument("--workdir", type=Path, default=DEFAULT_WORKDIR)
    p.add_argument("--json", type=Path)
    p.add_argument("--plots", type=Path)
    p.add_argument("--summary", type=Path, help="markdown summary (default: README.md by --json)")
    p.add_argument("--cold", choices=("fadvise", "drop_caches", "auto"), default="fadvise")
    p.add_argument("--repeats", type=int, default=None, help="cold repeats (default 3; quick 1)")
    p.add_argument("--levels", type=int, default=None, help="isovalues (default 4; quick 2)")
    p.add_argument(
        "--max-gap",
        default=MAX_GAP,
        help="voxcast.open max_gap (read merging; default 0: pages only)",
    )
    p.add_argument("--quick", action="store_true", help="tiny shapes, for smoke tests")
    p.add_argument("--datasets", default=None, help="comma-separated subset of a,b,c")
    p.add_argument(
        "--series-sweep",
        action="store_true",
        help="only estimate IA / 2^n leaf counts over series lengths (no stores; --json saves)",
    )
    a = p.parse_args(args)
    if a.series_sweep:
        rows = series_sweep()
        for r in rows:
            regions = ", ".join(
                f"{g['start']}-{g['end']}: {g['leaf_steps']} steps (ratio {g['ratio']:.2f})"
                for g in r["ia"]["regions"]
            )
            _log(
                f"{r['generator']}{tuple(r['shape'])} {r['dtype']} {r['nbytes'] / 1e9:.2f} GB: "
                f"IA/2^n leaves {r['ia_over_2n_leaves']:.2f} | IA regions {regions}"
            )
        if a.json:
            common.write_json_atomic(a.json, {"series_sweep": rows})
        return 0
    repeats = a.repeats if a.repeats is not None else (1 if a.quick else 3)
    n_levels = a.levels if a.levels is not None else (2 if a.quick else 4)
    if repeats < 1 or n_levels < 1:
        p.error("--repeats and --levels must be at least 1")
    names = [n.strip() for n in a.datasets.split(",") if n.strip()] if a.datasets else None
    command = "python -m voxcast.bench.index " + shlex.join(args) if args else None
    run(
        workdir=a.workdir,
        json_path=a.json,
        plot_dir=a.plots,
        summary_path=a.summary,
        cold_method=a.cold,
        repeats=repeats,
        n_levels=n_levels,
        quick=a.quick,
        names=names,
        command=command or "python -m voxcast.bench.index",
        max_gap=a.max_gap,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
