"""Slicing benchmark: Kim (2008), §3.3, on this machine.

Reproduces the axis-aligned slicing experiment of Jusub Kim's dissertation ("Efficient
rendering of large 3-D and 4-D scalar fields", 2008, chapter 3) and compares voxcast's
layouts with peer formats:

* a deterministic 2 GB uint8 volume, numpy order (z, y, x) = 800×1216×2048, i.e. X=2048, Y=1216,
  Z=800 as in the paper, written in slabs as a raw ``.npy`` (also the *raw-memmap* peer);
* voxcast stores, one per layout (``voxcast.convert(..., layout=..., k=2)``);
* peers: a Zarr v3 array with 64³ chunks (no compression, no sharding) read with *tensorstore*
  and with *zarr-python*, and an HDF5 file with 64³ chunks read with *h5py*;
* for each axis and ``num_alphas`` even α spread over it, the full-resolution slice and the
  half-resolution slice (sub-lattice ``[1::2, 1::2]`` of the slice), with a cold page cache before
  every timed read, each result checked against the raw memmap.

The report (JSON, PNG plots in the spirit of Figs 3.5–3.10, a table on stdout) holds every
timing, voxcast's I/O figures, medians, ratios, the analytical indices of Tables 3.1/3.2 and the
issue's targets evaluated pass/miss.

Usage::

    python -m voxcast.bench.slicing [--shape 800x1216x2048] [--json PATH] [--plots DIR]
                                    [--workdir DIR] [--quick]
"""

from __future__ import annotations

import abc
import argparse
import contextlib
import hashlib
import logging
import math
import os
import shutil
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

if __package__ in (None, ""):  # run as a plain script: python path/to/slicing.py
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import common  # type: ignore[no-redef]
else:
    from . import common

log = logging.getLogger("voxcast.bench.slicing")

# ----------------------------------------------------------------------------------------------
# constants
# ----------------------------------------------------------------------------------------------

DEFAULT_SHAPE: tuple[int, int, int] = (800, 1216, 2048)
QUICK_SHAPE: tuple[int, int, int] = (200, 304, 512)
QUICK_ALPHAS = 4
DEFAULT_LAYOUTS: tuple[str, ...] = ("component", "tuned", "zorder", "lexicographic")
DEFAULT_PEERS: tuple[str, ...] = ("tensorstore", "zarr-python", "h5py", "raw-memmap")
KNOWN_PEERS = frozenset(DEFAULT_PEERS)
AXES: tuple[str, ...] = ("x", "y", "z")
RESOLUTIONS: tuple[str, ...] = ("full", "half")
#: numpy (storage) axis index of each axis name; the volume is (z, y, x)
AXIS_INDEX = {"z": 0, "y": 1, "x": 2}
STORAGE_AXES = ("z", "y", "x")
PEER_CHUNK = 64
SLAB_PLANES = 16
SEED = 2008
GENERATOR = "voxcast.bench.slicing blobs+noise"
GENERATOR_VERSION = 1
SCHEMA_VERSION = 1
VOLUME_FILE = "volume.npy"
VOLUME_SIDECAR = "volume.json"
ZARR_PEER_DIR = "peer-zarr3-c64.zarr"
HDF5_PEER_FILE = "peer-hdf5-c64.h5"
HDF5_DATASET = "volume"
#: default supercell edge for the analytical tables when a store does not say (16³ = 4 KiB)
DEFAULT_BLOCK_EDGE = 16
PAPER_SHAPE = (800, 1216, 2048)
PAPER_BLOCK_EDGE = 8
PAPER_FIGURES = {
    ("full", "x"): "3.5",
    ("full", "y"): "3.6",
    ("full", "z"): "3.7",
    ("half", "x"): "3.8",
    ("half", "y"): "3.9",
    ("half", "z"): "3.10",
}
IO_FIELDS = (
    "bytes_read",
    "requests",
    "runs",
    "payload_bytes",
    "block_bytes",
    "chunks",
    "cache_hits",
    "contiguity",
    "effectiveness",
    "block_effectiveness",
    "elapsed_secs",
    "modelled_secs",
    "hdd_secs",
)
DEVICE_FIELDS = (
    "dev_reads",
    "dev_reads_merged",
    "dev_read_bytes",
    "dev_read_ms",
    "proc_read_bytes",
)

# ----------------------------------------------------------------------------------------------
# queries
# ----------------------------------------------------------------------------------------------


def alphas_for(size: int, num: int) -> list[int]:
    """``num`` even slice positions spread evenly over an axis of ``size`` samples.

    Positions are ``size·i/(num+1)`` for ``i = 1..num`` rounded to the nearest even number and
    kept in ``[2, size-2]`` (away from the edges); duplicates (tiny axes) are dropped.
    """
    if size < 4:
        raise ValueError(f"axis of {size} samples is too small for even interior slices")
    if num < 1:
        raise ValueError("need at least one alpha")
    hi = (size - 2) // 2 * 2
    out: list[int] = []
    for i in range(1, num + 1):
        a = 2 * round(size * i / (num + 1) / 2)
        a = min(max(a, 2), hi)
        if a not in out:
            out.append(a)
    return out


def slice_index(axis: str, alpha: int, resolution: str) -> tuple[int | slice, ...]:
    """numpy index of a slice of the (z, y, x) volume: ``alpha`` on ``axis``; full resolution
    keeps every sample of the two other axes, half resolution the sub-lattice ``[1::2, 1::2]``."""
    if resolution not in RESOLUTIONS:
        raise ValueError(f"resolution must be one of {RESOLUTIONS}, not {resolution!r}")
    rest = slice(None) if resolution == "full" else slice(1, None, 2)
    idx: list[int | slice] = [rest, rest, rest]
    idx[AXIS_INDEX[axis]] = int(alpha)
    return tuple(idx)


def slice_shape(shape: Sequence[int], axis: str, resolution: str) -> tuple[int, ...]:
    """Shape of a slice (remaining axes in storage order)."""
    ax = AXIS_INDEX[axis]
    rest = [s for i, s in enumerate(shape) if i != ax]
    if resolution == "half":
        rest = [s // 2 for s in rest]
    return tuple(rest)


# ----------------------------------------------------------------------------------------------
# volume
# ----------------------------------------------------------------------------------------------


class _VolumeModel:
    """Deterministic content: a few smooth Gaussian blobs plus per-plane uniform noise.

    The blobs are separable, so a slab of planes is one small matrix product
    ``(planes × B) @ (B × Y·X)``; the noise of plane z comes from ``default_rng([seed, z])``, so
    any plane can be regenerated on its own (used to check a reused file).
    """

    def __init__(self, shape: Sequence[int], seed: int, n_blobs: int = 6) -> None:
        self.shape = tuple(int(s) for s in shape)
        self.seed = int(seed)
        nz, ny, nx = self.shape
        rng = np.random.default_rng([self.seed, 0xB10B])
        dims = np.array(self.shape, dtype=np.float64)
        centers = rng.uniform(0.15, 0.85, size=(n_blobs, 3)) * dims
        sigmas = rng.uniform(0.06, 0.2, size=(n_blobs, 3)) * dims
        amps = rng.uniform(70.0, 170.0, size=n_blobs)

        def profile(axis: int, n: int) -> np.ndarray:
            c = np.arange(n, dtype=np.float64)[None, :]
            return np.exp(-0.5 * ((c - centers[:, axis, None]) / sigmas[:, axis, None]) ** 2)

        self._gz = np.ascontiguousarray((profile(0, nz) * amps[:, None]).T, dtype=np.float32)
        gy = profile(1, ny).astype(np.float32)
        gx = profile(2, nx).astype(np.float32)
        self._plane_basis = (gy[:, :, None] * gx[:, None, :]).reshape(n_blobs, ny * nx)

    def planes(self, z0: int, z1: int) -> np.ndarray:
        """Planes ``z0:z1`` as uint8, shape ``(z1-z0, Y, X)``.

        Each plane is computed on its own with elementwise float32 operations in a fixed order
        (no BLAS), so a plane has the same bytes whatever slab it is generated in.
        """
        _, ny, nx = self.shape
        out = np.empty((z1 - z0, ny * nx), dtype=np.uint8)
        acc = np.empty(ny * nx, dtype=np.float32)
        tmp = np.empty(ny * nx, dtype=np.float32)
        for i, z in enumerate(range(z0, z1)):
            acc.fill(12.0)
            for b in range(self._plane_basis.shape[0]):
                np.multiply(self._plane_basis[b], self._gz[z, b], out=tmp)
                acc += tmp
            acc += np.random.default_rng([self.seed, z]).integers(0, 48, ny * nx, dtype=np.uint8)
            np.clip(acc, 0.0, 255.0, out=acc)
            out[i] = acc  # float32 -> uint8 truncates toward zero
        return out.reshape(z1 - z0, ny, nx)


def _volume_params(shape: Sequence[int], seed: int) -> dict[str, Any]:
    return {
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "shape": [int(s) for s in shape],
        "dtype": "uint8",
        "axes": list(STORAGE_AXES),
        "seed": int(seed),
    }


def _read_json(path: Path) -> dict[str, Any] | None:
    import json

    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _check_volume(path: Path, sidecar: Path, params: dict[str, Any]) -> dict[str, Any] | None:
    """The sidecar of a reusable volume file, or ``None`` if it must be (re)generated."""
    meta = _read_json(sidecar)
    if meta is None or not path.is_file():
        return None
    if any(meta.get(k) != v for k, v in params.items()) or not meta.get("checksum"):
        return None
    try:
        mm = np.load(path, mmap_mode="r")
    except (OSError, ValueError):
        return None
    try:
        if tuple(mm.shape) != tuple(params["shape"]) or mm.dtype != np.uint8:
            return None
        model = _VolumeModel(params["shape"], params["seed"])
        nz = params["shape"][0]
        for z in sorted({0, nz // 2, nz - 1}):
            if not np.array_equal(np.asarray(mm[z : z + 1]), model.planes(z, z + 1)):
                return None
    finally:
        del mm
    return meta


def ensure_volume(
    workdir: Path,
    shape: Sequence[int],
    *,
    seed: int = SEED,
    slab: int = SLAB_PLANES,
    progress: bool = False,
) -> dict[str, Any]:
    """Generate (or reuse) the benchmark volume ``workdir/volume.npy`` and return its facts.

    Written in slabs of ``slab`` z-planes through ``np.lib.format.open_memmap`` into a temporary
    file that is renamed into place; a sidecar ``volume.json`` records the parameters and a
    BLAKE2b checksum. A file is reused when its sidecar matches and three regenerated planes equal
    the stored ones.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / VOLUME_FILE
    sidecar = workdir / VOLUME_SIDECAR
    params = _volume_params(shape, seed)
    meta = _check_volume(path, sidecar, params)
    if meta is not None:
        log.info("reusing volume %s (%s)", path, meta["checksum"])
        return {**meta, "path": str(path), "generated": False, "secs": 0.0}
    log.info("generating volume %s, shape %s", path, "x".join(map(str, shape)))
    with contextlib.suppress(FileNotFoundError):
        sidecar.unlink()
    tmp = workdir / (VOLUME_FILE + ".partial")
    timer = common.Timer().start()
    model = _VolumeModel(shape, seed)
    digest = hashlib.blake2b(digest_size=16)
    mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=tuple(shape))
    nz = int(shape[0])
    try:
        for z0 in _progress(range(0, nz, slab), progress, "volume", unit="slab"):
            z1 = min(nz, z0 + slab)
            block = model.planes(z0, z1)
            mm[z0:z1] = block
            digest.update(block.tobytes())
        mm.flush()
    finally:
        del mm
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    meta = {**params, "checksum": "blake2b-128:" + digest.hexdigest(), "bytes": path.stat().st_size}
    common.write_json_atomic(sidecar, meta)
    return {**meta, "path": str(path), "generated": True, "secs": timer.stop()}


# ----------------------------------------------------------------------------------------------
# store building
# ----------------------------------------------------------------------------------------------


def _marker_path(store_path: Path) -> Path:
    return store_path.with_name(store_path.name + ".bench.json")


def _marker_ok(store_path: Path, expect: dict[str, Any]) -> dict[str, Any] | None:
    meta = _read_json(_marker_path(store_path))
    if meta is None or not store_path.exists():
        return None
    if any(meta.get(k) != v for k, v in expect.items()):
        return None
    return meta


def _write_marker(store_path: Path, meta: dict[str, Any]) -> None:
    common.write_json_atomic(_marker_path(store_path), meta)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def _peer_chunks(shape: Sequence[int]) -> tuple[int, ...]:
    return tuple(min(PEER_CHUNK, int(s)) for s in shape)


def _slab_ranges(n: int, step: int) -> Iterable[tuple[int, int]]:
    for z0 in range(0, n, step):
        yield z0, min(n, z0 + step)


def build_zarr_peer(
    workdir: Path, volume: dict[str, Any], *, progress: bool = False
) -> dict[str, Any]:
    """Zarr v3 array, regular 64³ chunks, ``bytes`` codec only (no compression, no sharding),
    written with zarr-python in chunk-aligned z-slabs; reused when its marker matches."""
    import zarr

    path = workdir / ZARR_PEER_DIR
    shape = tuple(volume["shape"])
    chunks = _peer_chunks(shape)
    expect = {"volume_checksum": volume["checksum"], "format": "zarr3", "chunks": list(chunks)}
    meta = _marker_ok(path, expect)
    if meta is not None:
        return {**meta, "path": str(path), "reused": True}
    tmp = workdir / (ZARR_PEER_DIR + ".partial")
    _remove(tmp)
    _remove(path)
    timer = common.Timer().start()
    kwargs: dict[str, Any] = {
        "store": str(tmp),
        "shape": shape,
        "chunks": chunks,
        "dtype": "uint8",
        "compressors": None,
        "filters": None,
        "fill_value": 0,
        "zarr_format": 3,
        "dimension_names": STORAGE_AXES,
        "overwrite": True,
    }
    try:
        # zarr-python 3 needs Python >= 3.11: checked as 3.10, its ArrayConfigParams (built on
        # typing.NotRequired) loses its keys and rejects this valid dict.
        arr = zarr.create_array(**kwargs, config={"write_empty_chunks": True})  # type: ignore[arg-type]
    except TypeError:  # older zarr-python without per-array config
        arr = zarr.create_array(**kwargs)
    src = np.load(volume["path"], mmap_mode="r")
    try:
        for z0, z1 in _progress(list(_slab_ranges(shape[0], chunks[0])), progress, "zarr", "slab"):
            arr[z0:z1] = np.asarray(src[z0:z1])
    finally:
        del src
    os.replace(tmp, path)
    meta = {**expect, "zarr_version": zarr.__version__, "build_secs": timer.stop()}
    _write_marker(path, meta)
    return {**meta, "path": str(path), "reused": False}


def build_hdf5_peer(
    workdir: Path, volume: dict[str, Any], *, progress: bool = False
) -> dict[str, Any]:
    """HDF5 file, dataset ``volume`` with 64³ chunks and no filters, written with h5py in
    chunk-aligned z-slabs; reused when its marker matches."""
    import h5py

    path = workdir / HDF5_PEER_FILE
    shape = tuple(volume["shape"])
    chunks = _peer_chunks(shape)
    expect = {"volume_checksum": volume["checksum"], "format": "hdf5", "chunks": list(chunks)}
    meta = _marker_ok(path, expect)
    if meta is not None:
        return {**meta, "path": str(path), "reused": True}
    tmp = workdir / (HDF5_PEER_FILE + ".partial")
    _remove(tmp)
    _remove(path)
    timer = common.Timer().start()
    src = np.load(volume["path"], mmap_mode="r")
    try:
        with h5py.File(tmp, "w") as fh:
            ds = fh.create_dataset(
                HDF5_DATASET, shape=shape, dtype="u1", chunks=chunks, track_times=False
            )
            for z0, z1 in _progress(
                list(_slab_ranges(shape[0], chunks[0])), progress, "hdf5", "slab"
            ):
                ds[z0:z1] = np.asarray(src[z0:z1])
    finally:
        del src
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    meta = {**expect, "h5py_version": h5py.__version__, "build_secs": timer.stop()}
    _write_marker(path, meta)
    return {**meta, "path": str(path), "reused": False}


def _import_voxcast() -> tuple[Any | None, str | None]:
    """``(module, None)`` if voxcast with ``open``/``convert`` is importable, else
    ``(None, reason)``."""
    try:
        import voxcast
    except Exception as exc:
        return None, f"import voxcast failed: {type(exc).__name__}: {exc}"
    missing = [name for name in ("open", "convert") if not callable(getattr(voxcast, name, None))]
    if missing:
        return None, f"voxcast has no {' / '.join(missing)} yet"
    return voxcast, None


def build_voxcast_store(
    voxcast: Any, workdir: Path, volume: dict[str, Any], layout: str
) -> dict[str, Any]:
    """``voxcast.convert(volume.npy, workdir/vox-{layout}.zarr, layout=layout, k=2,
    overwrite=True)``, skipped when a marker for this volume and layout exists and the store
    opens with that layout."""
    path = workdir / f"vox-{layout}.zarr"
    version = getattr(voxcast, "__version__", None)
    expect = {"volume_checksum": volume["checksum"], "layout": layout, "k": 2, "voxcast": version}
    meta = _marker_ok(path, expect)
    if meta is not None:
        try:
            store = voxcast.open(path)
            if str(getattr(store, "layout", layout)) == layout:
                return {**meta, "path": str(path), "reused": True}
        except Exception as exc:
            log.info("voxcast store %s does not open (%s); rebuilding", path, exc)
    _remove(_marker_path(path))
    timer = common.Timer().start()
    voxcast.convert(Path(volume["path"]), path, layout=layout, k=2, overwrite=True)
    meta = {**expect, "build_secs": timer.stop()}
    _write_marker(path, meta)
    return {**meta, "path": str(path), "reused": False}


# ----------------------------------------------------------------------------------------------
# readers
# ----------------------------------------------------------------------------------------------


class Reader(abc.ABC):
    """One store under test. Subclasses implement :meth:`open`, :meth:`read` and may override
    :meth:`reset` (drop the reader's own caches and mappings; called before the page cache is
    dropped), :meth:`io` (I/O figures of the last read) and :meth:`describe`."""

    kind = "peer"

    def __init__(self, name: str, path: Path) -> None:
        self.name = name
        self.path = Path(path)
        self._files: list[Path] | None = None

    @abc.abstractmethod
    def open(self) -> None:
        """Open the store."""

    def reset(self) -> None:  # noqa: B027 - optional hook, most readers keep no cache
        """Forget anything cached in this process (default: nothing to do)."""

    @abc.abstractmethod
    def read(self, axis: str, alpha: int, resolution: str) -> np.ndarray:
        """Read one slice; the returned array must be materialised (no lazy views)."""

    def io(self) -> dict[str, Any] | None:
        """I/O figures of the last read, if the reader reports any."""
        return None

    def files(self) -> list[Path]:
        """Every data file of the store (for the fadvise fallback and the size report)."""
        if self._files is None:
            self._files = common.files_under(self.path)
        return self._files

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release handles."""

    def describe(self) -> dict[str, Any]:
        """Facts for the report."""
        files = self.files()
        return {
            "kind": self.kind,
            "path": str(self.path),
            "files": len(files),
            "bytes": sum(f.stat().st_size for f in files if f.exists()),
        }


class VoxcastReader(Reader):
    """A voxcast store: ``store.slice(axis, at, resolution=...)``, ``clear_cache()`` before each
    read, I/O figures from ``store.last_io``."""

    kind = "voxcast"

    def __init__(
        self,
        name: str,
        path: Path,
        voxcast: Any,
        queue_depth: int | None = None,
        io: str = "auto",
    ) -> None:
        super().__init__(name, path)
        self._voxcast = voxcast
        self.queue_depth = queue_depth
        self.io_choice = io
        self.store: Any = None

    def open(self) -> None:
        kwargs: dict[str, Any] = (
            {} if self.queue_depth is None else {"queue_depth": self.queue_depth}
        )
        if self.io_choice != "auto":
            kwargs["io"] = self.io_choice
        self.store = self._voxcast.open(self.path, **kwargs)

    def reset(self) -> None:
        self.store.clear_cache()

    def read(self, axis: str, alpha: int, resolution: str) -> np.ndarray:
        return np.asarray(self.store.slice(axis, alpha, resolution=resolution))

    def io(self) -> dict[str, Any] | None:
        return _io_dict(getattr(self.store, "last_io", None))

    def files(self) -> list[Path]:
        if self._files is None:
            try:
                self._files = sorted(Path(f) for f in self.store.files())
            except Exception as exc:
                log.warning(
                    "%s: store.files() failed (%s); using every file under it", self.name, exc
                )
                self._files = common.files_under(self.path)
        return self._files

    def close(self) -> None:
        self.store = None

    def describe(self) -> dict[str, Any]:
        out = super().describe()
        out["layout"] = str(getattr(self.store, "layout", self.name))
        out["io_backend"] = getattr(self.store, "io_backend", None)
        params = getattr(self.store, "layout_params", None)
        out["layout_params"] = dict(params) if isinstance(params, dict) else params
        return out


def _io_dict(last_io: Any) -> dict[str, Any] | None:
    if last_io is None:
        return None
    data: dict[str, Any] = {}
    to_dict = getattr(last_io, "to_dict", None)
    if callable(to_dict):
        with contextlib.suppress(Exception):
            data = dict(to_dict())
    for name in IO_FIELDS:
        if name not in data and hasattr(last_io, name):
            data[name] = getattr(last_io, name)
    return common.to_jsonable(data)


class TensorstoreReader(Reader):
    """The Zarr v3 peer through tensorstore (``cache_pool`` of 0 bytes: no caching)."""

    def open(self) -> None:
        import tensorstore as ts

        spec = {
            "driver": "zarr3",
            "kvstore": {"driver": "file", "path": str(self.path)},
            "context": {"cache_pool": {"total_bytes_limit": 0}},
        }
        self.arr = ts.open(spec, read=True).result()

    def read(self, axis: str, alpha: int, resolution: str) -> np.ndarray:
        return np.asarray(self.arr[slice_index(axis, alpha, resolution)].read().result())

    def files(self) -> list[Path]:
        return super().files()


class ZarrPythonReader(Reader):
    """The Zarr v3 peer through zarr-python (no chunk cache)."""

    def open(self) -> None:
        import zarr

        self.arr = zarr.open_array(str(self.path), mode="r")

    def read(self, axis: str, alpha: int, resolution: str) -> np.ndarray:
        return np.asarray(self.arr[slice_index(axis, alpha, resolution)])


class H5pyReader(Reader):
    """The HDF5 peer through h5py; the file is reopened before every read so the HDF5 chunk
    cache starts empty."""

    def open(self) -> None:
        import h5py

        self._h5py = h5py
        self.fh = h5py.File(self.path, "r")
        self.ds = self.fh[HDF5_DATASET]

    def reset(self) -> None:
        self.close()
        self.open()

    def read(self, axis: str, alpha: int, resolution: str) -> np.ndarray:
        return np.asarray(self.ds[slice_index(axis, alpha, resolution)])

    def close(self) -> None:
        fh = getattr(self, "fh", None)
        if fh is not None:
            fh.close()
        self.fh = None
        self.ds = None


class MemmapReader(Reader):
    """The raw ``.npy`` through ``np.load(mmap_mode="r")``; remapped before every read (mapped
    pages survive drop_caches/fadvise), the slice copied out inside the timing."""

    def open(self) -> None:
        self.mm = np.load(self.path, mmap_mode="r")

    def reset(self) -> None:
        self.close()
        self.open()

    def read(self, axis: str, alpha: int, resolution: str) -> np.ndarray:
        return np.array(self.mm[slice_index(axis, alpha, resolution)], copy=True)

    def close(self) -> None:
        self.mm = None


def reference_slice(npy_path: Path, axis: str, alpha: int, resolution: str) -> np.ndarray:
    """The expected slice, straight from the raw volume (mapping closed before returning)."""
    mm = np.load(npy_path, mmap_mode="r")
    try:
        return np.array(mm[slice_index(axis, alpha, resolution)], copy=True)
    finally:
        del mm


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def _progress(it: Iterable[Any], enabled: bool, desc: str, unit: str = "it") -> Iterable[Any]:
    if not enabled:
        return it
    try:
        from tqdm import tqdm
    except ImportError:
        return it
    return tqdm(it, desc=desc, unit=unit, leave=False, dynamic_ncols=True)


def _supercell_edge(params: Any, ndim: int = 3) -> tuple[int | None, str | None]:
    """Best guess at the supercell edge L from a store's ``layout_params``: an explicit edge or
    cell shape if given, else ``cell_bytes ** (1/ndim)`` (the benchmark volume is uint8)."""
    if not isinstance(params, dict):
        return None, None

    def numbers(value: Any) -> TypeGuard[Sequence[float]]:
        return (
            isinstance(value, (list, tuple))
            and bool(value)
            and all(isinstance(v, (int, float)) and v > 0 for v in value)
        )

    for key in ("supercell", "supercell_edge", "block_edge", "cell_edge", "L"):
        value = params.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0:
            return int(value), f"layout_params[{key!r}]"
        if numbers(value):
            return round(math.prod(value) ** (1.0 / len(value))), f"layout_params[{key!r}]"
    for key in ("cell_shape", "supercell_shape", "block_shape"):
        value = params.get(key)
        if numbers(value):
            return round(math.prod(value) ** (1.0 / len(value))), f"layout_params[{key!r}]"
    value = params.get("cell_bytes")
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0:
        return round(float(value) ** (1.0 / ndim)), "layout_params['cell_bytes'] ** (1/3), uint8"
    return None, None


def _shape_arg(text: str) -> tuple[int, int, int]:
    parts = text.lower().replace("×", "x").split("x")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("shape must be ZxYxX, e.g. 800x1216x2048")
    try:
        shape = tuple(int(p) for p in parts)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc
    if any(s < 8 for s in shape):
        raise argparse.ArgumentTypeError("every dimension must be at least 8")
    return shape  # type: ignore[return-value]


def _list_arg(text: str) -> tuple[str, ...]:
    return tuple(p for p in (s.strip() for s in text.split(",")) if p)


# ----------------------------------------------------------------------------------------------
# aggregation
# ----------------------------------------------------------------------------------------------


def summarise(measurements: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians per (store, axis, resolution): seconds, voxcast's I/O figures, device counters."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for m in measurements:
        groups.setdefault((m["store"], m["axis"], m["resolution"]), []).append(m)
    out: dict[str, Any] = {}
    for (store, axis, res), ms in groups.items():
        ok = [m for m in ms if m.get("error") is None]
        entry: dict[str, Any] = {
            "n": len(ok),
            "errors": len(ms) - len(ok),
            "mismatches": sum(1 for m in ok if m.get("verified") is False),
            "secs": common.median(m["secs"] for m in ok),
            "min_secs": min((m["secs"] for m in ok), default=None),
            "max_secs": max((m["secs"] for m in ok), default=None),
        }
        ios = [m["io"] for m in ok if m.get("io")]
        for name in IO_FIELDS:
            vals = [io.get(name) for io in ios if isinstance(io.get(name), (int, float))]
            entry[name] = common.median(vals) if vals else None
        devs = [m["device"] for m in ok if m.get("device")]
        for name in DEVICE_FIELDS:
            vals = [d.get(name) for d in devs if isinstance(d.get(name), (int, float))]
            entry[name] = common.median(vals) if vals else None
        out.setdefault(store, {}).setdefault(axis, {})[res] = entry
    return out


def _med(
    medians: dict[str, Any], store: str, axis: str, res: str, key: str = "secs"
) -> float | None:
    value = medians.get(store, {}).get(axis, {}).get(res, {}).get(key)
    return float(value) if isinstance(value, (int, float)) else None


def _worst_axis(
    medians: dict[str, Any], store: str, res: str, key: str = "secs"
) -> tuple[str | None, float | None]:
    best: tuple[str | None, float | None] = (None, None)
    for axis in AXES:
        v = _med(medians, store, axis, res, key)
        if v is None:
            continue
        if best[1] is None or v > best[1]:
            best = (axis, v)
    return best


def compute_ratios(
    medians: dict[str, Any], layouts: Sequence[str], stores: Sequence[str]
) -> dict[str, Any]:
    """Speed-ups side by side: each layout vs zorder (measured and HDD model, per axis and
    resolution) and every store's worst axis vs tensorstore's worst axis."""
    vs_zorder: dict[str, Any] = {}
    for layout in layouts:
        per: dict[str, Any] = {}
        for res in RESOLUTIONS:
            for axis in AXES:
                per.setdefault(res, {})[axis] = {
                    "measured": common.speedup(
                        _med(medians, "zorder", axis, res), _med(medians, layout, axis, res)
                    ),
                    "hdd_model": common.speedup(
                        _med(medians, "zorder", axis, res, "hdd_secs"),
                        _med(medians, layout, axis, res, "hdd_secs"),
                    ),
                    "modelled": common.speedup(
                        _med(medians, "zorder", axis, res, "modelled_secs"),
                        _med(medians, layout, axis, res, "modelled_secs"),
                    ),
                }
            vals = [per[res][a]["measured"] for a in AXES]
            per[res]["geomean_measured"] = common.geomean(vals)
            per[res]["min_measured"] = min((v for v in vals if v is not None), default=None)
        vs_zorder[layout] = per
    worst: dict[str, Any] = {}
    for res in RESOLUTIONS:
        ts_axis, ts_secs = _worst_axis(medians, "tensorstore", res)
        per_store = {}
        for store in stores:
            worst_axis, secs = _worst_axis(medians, store, res)
            per_store[store] = {
                "worst_axis": worst_axis,
                "worst_secs": secs,
                "tensorstore_worst_over_this": common.speedup(ts_secs, secs),
            }
        worst[res] = {
            "tensorstore_worst_axis": ts_axis,
            "tensorstore_worst_secs": ts_secs,
            "stores": per_store,
        }
    return {"vs_zorder": vs_zorder, "worst_axis_vs_tensorstore": worst}


def _target(
    tid: str,
    description: str,
    subject: str,
    baseline: str,
    threshold: float,
    values: dict[str, float | None],
    mismatches: int,
    missing: list[str],
) -> dict[str, Any]:
    present = [v for v in values.values() if v is not None]
    entry: dict[str, Any] = {
        "id": tid,
        "description": description,
        "subject": subject,
        "baseline": baseline,
        "threshold": threshold,
        "values": values,
        "min": min(present) if present else None,
        "mean": (sum(present) / len(present)) if present else None,
    }
    if missing:
        entry.update(passed=None, status="not evaluated", reason="missing: " + ", ".join(missing))
    elif len(present) < len(values):
        entry.update(passed=False, status="miss", reason="some values could not be computed")
    elif mismatches:
        entry.update(
            passed=False, status="miss", reason=f"{mismatches} results differed from the raw volume"
        )
    else:
        passed = all(v >= threshold for v in present)
        entry.update(passed=passed, status="pass" if passed else "miss", reason=None)
    entry["pass_on_mean"] = None if entry["mean"] is None else entry["mean"] >= threshold
    return entry


def evaluate_targets(medians: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets, each pass/miss (or not evaluated, with the reason)."""

    def missing_of(*stores: str, key: str = "secs") -> list[str]:
        return [
            s
            for s in stores
            if not any(_med(medians, s, a, r, key) is not None for a in AXES for r in RESOLUTIONS)
        ]

    def mism(*stores: str) -> int:
        return sum(
            int(medians.get(s, {}).get(a, {}).get(r, {}).get("mismatches") or 0)
            for s in stores
            for a in AXES
            for r in RESOLUTIONS
        )

    targets = []
    for tid, res, thr in (
        ("tuned_half_vs_zorder", "half", 20.0),
        ("tuned_full_vs_zorder", "full", 2.0),
    ):
        values = {
            a: common.speedup(_med(medians, "zorder", a, res), _med(medians, "tuned", a, res))
            for a in AXES
        }
        targets.append(
            _target(
                tid,
                f"tuned: {res}-resolution slices ≥ {thr:g}× faster than zorder on every axis (medians)",
                "tuned",
                "zorder",
                thr,
                values,
                mism("tuned", "zorder"),
                missing_of("tuned", "zorder"),
            )
        )
    _, ts_worst = _worst_axis(medians, "tensorstore", "full")
    _, tuned_worst = _worst_axis(medians, "tuned", "full")
    targets.append(
        _target(
            "tuned_worst_axis_vs_tensorstore",
            "tuned: worst-axis full-resolution median ≥ 5× faster than tensorstore's worst axis",
            "tuned",
            "tensorstore",
            5.0,
            {"worst_axis": common.speedup(ts_worst, tuned_worst)},
            mism("tuned", "tensorstore"),
            missing_of("tuned", "tensorstore"),
        )
    )
    for tid, res, thr in (
        ("component_hdd_full", "full", 3.2),
        ("component_hdd_half", "half", 10.0),
    ):
        values = {
            a: common.speedup(
                _med(medians, "zorder", a, res, "hdd_secs"),
                _med(medians, "component", a, res, "hdd_secs"),
            )
            for a in AXES
        }
        targets.append(
            _target(
                tid,
                f"component: HDD model (8 ms per run + 50 MB/s) {res}-resolution ≥ {thr:g}× faster than "
                "zorder on every axis (paper: 3.2× full / 10× half on average)",
                "component",
                "zorder",
                thr,
                values,
                mism("component", "zorder"),
                missing_of("component", "zorder", key="hdd_secs"),
            )
        )
    return targets


def analytic_section(
    shape: Sequence[int],
    store_info: dict[str, Any],
    medians: dict[str, Any],
    layouts: Sequence[str],
) -> dict[str, Any]:
    """Tables 3.1/3.2 and §3.2.1 for the paper's geometry and for the benchmark's, with the
    measured contiguity/effectiveness of each voxcast layout beside the analytical values."""
    edges: dict[str, Any] = {}
    for layout in layouts:
        info = store_info.get(layout) or {}
        edge, source = _supercell_edge(info.get("layout_params"), len(shape))
        edges[layout] = {"L": edge, "source": source}
    known = [e["L"] for e in edges.values() if e["L"]]
    zo = edges.get("zorder", {}).get("L")
    default_edge = zo or (known[0] if known else DEFAULT_BLOCK_EDGE)
    bench = common.analytic_geometry(shape, default_edge, axis_names=STORAGE_AXES)
    geometries: dict[int, dict[str, Any]] = {default_edge: bench}
    comparison = []
    kinds = {"zorder": "zorder", "component": "component", "lexicographic": "lexicographic"}
    for layout in layouts:
        L = edges[layout]["L"] or default_edge
        if L not in geometries:
            geometries[L] = common.analytic_geometry(shape, L, axis_names=STORAGE_AXES)
        kind = kinds.get(layout)
        for res in RESOLUTIONS:
            for axis in AXES:
                analytic = geometries[L]["per_axis"][axis][kind][res] if kind else None
                comparison.append(
                    {
                        "layout": layout,
                        "axis": axis,
                        "resolution": res,
                        "L": L,
                        "analytic_contiguity": analytic["contiguity"] if analytic else None,
                        "analytic_effectiveness": analytic["effectiveness"] if analytic else None,
                        "analytic_runs": analytic["runs"] if analytic else None,
                        "measured_contiguity": _med(medians, layout, axis, res, "contiguity"),
                        "measured_effectiveness": _med(medians, layout, axis, res, "effectiveness"),
                        "measured_block_effectiveness": _med(
                            medians, layout, axis, res, "block_effectiveness"
                        ),
                        "measured_runs": _med(medians, layout, axis, res, "runs"),
                    }
                )
    return {
        "paper_geometry": common.analytic_geometry(
            PAPER_SHAPE, PAPER_BLOCK_EDGE, axis_names=STORAGE_AXES
        ),
        "benchmark_geometry": bench,
        "block_edges": edges,
        "default_block_edge": default_edge,
        "comparison": comparison,
        "notes": (
            "analytic values follow Kim 2008 §3.2 (each component assumed of full-volume size); "
            "'tuned' has no closed form here; per-axis values replace M^(n-1) by the blocks a slice "
            "needs; L defaults to 16 when layout_params do not give it"
        ),
    }


# ----------------------------------------------------------------------------------------------
# output
# ----------------------------------------------------------------------------------------------


def format_table(report: dict[str, Any]) -> str:
    """Compact text table: median ms per axis/resolution, speed-up vs zorder and the worst-axis
    ratio vs tensorstore, followed by the targets."""
    medians = report.get("medians", {})
    stores = list(report.get("store_order", medians.keys()))
    cols = [(res, axis) for res in RESOLUTIONS for axis in AXES]
    head = f"{'store':<14}" + "".join(f"{res[0] + axis + ' ms':>10} " for res, axis in cols)
    head += f"{'worst/ts':>9} {'vsZ full':>9} {'vsZ half':>9}"
    lines = ["median seconds per slice (cold cache) — f=full, h=half resolution", head]
    ratios = report.get("ratios", {})
    for store in stores:
        row = f"{store:<14}"
        for res, axis in cols:
            v = _med(medians, store, axis, res)
            flag = (
                "!" if medians.get(store, {}).get(axis, {}).get(res, {}).get("mismatches") else " "
            )
            row += f"{v * 1e3:>10.2f}{flag}" if v is not None else f"{'-':>10} "
        w = (
            ratios.get("worst_axis_vs_tensorstore", {})
            .get("full", {})
            .get("stores", {})
            .get(store, {})
        )
        wr = w.get("tensorstore_worst_over_this")
        row += f"{wr:>9.2f}" if wr is not None else f"{'-':>9}"
        vz = ratios.get("vs_zorder", {}).get(store)
        for res in RESOLUTIONS:
            g = vz.get(res, {}).get("min_measured") if vz else None
            row += f" {g:>9.2f}" if g is not None else f" {'-':>9}"
        lines.append(row)
    lines.append(
        "(worst/ts: tensorstore worst-axis full-res median / this store's; vsZ: min over axes of zorder/this)"
    )
    hdd_rows = [
        s
        for s in stores
        if any(_med(medians, s, a, r, "hdd_secs") is not None for a in AXES for r in RESOLUTIONS)
    ]
    if hdd_rows:
        lines.append("HDD model ms (8 ms/run + 50 MB/s)")
        for store in hdd_rows:
            row = f"{store:<14}"
            for res, axis in cols:
                v = _med(medians, store, axis, res, "hdd_secs")
                row += f"{v * 1e3:>10.1f} " if v is not None else f"{'-':>10} "
            lines.append(row)
    for t in report.get("targets", []):
        vals = ", ".join(
            f"{k}={v:.2f}" if v is not None else f"{k}=-" for k, v in t["values"].items()
        )
        why = f" ({t['reason']})" if t.get("reason") else ""
        lines.append(f"[{t['status']:^13}] {t['description']}: {vals}{why}")
    for name, reason in report.get("skipped", {}).items():
        lines.append(f"skipped {name}: {reason}")
    return "\n".join(lines)


def make_plots(report: dict[str, Any], plot_dir: Path) -> list[Path]:
    """PNG plots in the spirit of Figs 3.5–3.10; returns the files written."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    plot_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    stores = list(report.get("store_order", []))
    meas = [m for m in report.get("measurements", []) if m.get("error") is None]
    medians = report.get("medians", {})
    shape = report["volume"]["shape"]
    colors = {s: plt.get_cmap("tab10")(i % 10) for i, s in enumerate(stores)}

    def save(fig: Any, name: str) -> None:
        path = plot_dir / name
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(path)

    for res in RESOLUTIONS:
        fig, axs = plt.subplots(1, 3, figsize=(15, 4.2), layout="constrained")
        for ax, axis in zip(axs, AXES, strict=True):
            for store in stores:
                pts = sorted(
                    (m["alpha"], m["secs"])
                    for m in meas
                    if m["store"] == store and m["axis"] == axis and m["resolution"] == res
                )
                if pts:
                    xs, ys = zip(*pts, strict=True)
                    ax.plot(
                        xs,
                        [y * 1e3 for y in ys],
                        marker="o",
                        ms=3,
                        label=store,
                        color=colors[store],
                    )
            sh = "×".join(str(s) for s in slice_shape(shape, axis, res)[::-1])
            ax.set_title(
                f"{axis.upper()}=α, {res} resolution ({sh}) — cf. Fig. {PAPER_FIGURES[(res, axis)]}"
            )
            ax.set_xlabel("α")
            ax.set_ylabel("ms (cold cache)")
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
        axs[0].legend(fontsize=8)
        save(fig, f"time_vs_alpha_{res}.png")

    fig, axs = plt.subplots(1, 2, figsize=(14, 4.2), layout="constrained")
    width = 0.8 / max(1, len(stores))
    for ax, res in zip(axs, RESOLUTIONS, strict=True):
        for i, store in enumerate(stores):
            vals = [(_med(medians, store, a, res) or float("nan")) * 1e3 for a in AXES]
            ax.bar([j + i * width for j in range(3)], vals, width, label=store, color=colors[store])
        ax.set_xticks([j + width * (len(stores) - 1) / 2 for j in range(3)])
        ax.set_xticklabels([f"{a.upper()}=α" for a in AXES])
        ax.set_yscale("log")
        ax.set_ylabel("median ms")
        ax.set_title(f"median slice time, {res} resolution")
        ax.grid(True, axis="y", which="both", alpha=0.3)
    axs[0].legend(fontsize=8)
    save(fig, "medians.png")

    vox = [s for s in stores if report.get("stores", {}).get(s, {}).get("kind") == "voxcast"]
    pairs = [
        (m["store"], m["axis"], m["resolution"], m["io"].get("modelled_secs"), m["secs"])
        for m in meas
        if m["store"] in vox
        and m.get("io")
        and isinstance(m["io"].get("modelled_secs"), (int, float))
    ]
    if pairs:
        fig, ax = plt.subplots(figsize=(6.5, 6), layout="constrained")
        markers = {"x": "o", "y": "s", "z": "^"}
        for store in vox:
            for axis in AXES:
                for res in RESOLUTIONS:
                    pts = [
                        (p[3], p[4])
                        for p in pairs
                        if p[0] == store and p[1] == axis and p[2] == res
                    ]
                    if pts:
                        xs, ys = zip(*pts, strict=True)
                        ax.scatter(
                            [x * 1e3 for x in xs],
                            [y * 1e3 for y in ys],
                            color=colors[store],
                            marker=markers[axis],
                            facecolors="none" if res == "half" else None,
                            label=f"{store} {axis} {res}",
                            s=18,
                        )
        lo = min(min(p[3], p[4]) for p in pairs if p[3] > 0 and p[4] > 0) * 1e3 if pairs else 1e-3
        hi = max(max(p[3], p[4]) for p in pairs) * 1e3
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("modelled ms (device model)")
        ax.set_ylabel("measured ms")
        ax.set_title("voxcast: modelled vs measured")
        ax.legend(fontsize=6, ncol=2)
        save(fig, "modelled_vs_measured.png")

    hdd = [
        s
        for s in vox
        if any(_med(medians, s, a, r, "hdd_secs") is not None for a in AXES for r in RESOLUTIONS)
    ]
    if hdd:
        fig, axs = plt.subplots(1, 2, figsize=(12, 4.2), layout="constrained")
        width = 0.8 / len(hdd)
        for ax, res in zip(axs, RESOLUTIONS, strict=True):
            for i, store in enumerate(hdd):
                vals = [_med(medians, store, a, res, "hdd_secs") or float("nan") for a in AXES]
                ax.bar(
                    [j + i * width for j in range(3)], vals, width, label=store, color=colors[store]
                )
            ax.set_xticks([j + width * (len(hdd) - 1) / 2 for j in range(3)])
            ax.set_xticklabels([f"{a.upper()}=α" for a in AXES])
            ax.set_yscale("log")
            ax.set_ylabel("modelled seconds")
            ax.set_title(f"HDD model (8 ms/run + 50 MB/s), {res} resolution")
            ax.grid(True, axis="y", which="both", alpha=0.3)
        axs[0].legend(fontsize=8)
        save(fig, "hdd_model.png")
    return written


# ----------------------------------------------------------------------------------------------
# the benchmark
# ----------------------------------------------------------------------------------------------


def _open_readers(
    workdir: Path,
    volume: dict[str, Any],
    layouts: Sequence[str],
    peers: Sequence[str],
    progress: bool,
    report: dict[str, Any],
    queue_depth: int | None = None,
    io: str = "auto",
) -> list[Reader]:
    readers: list[Reader] = []
    skipped: dict[str, str] = report["skipped"]
    builds: dict[str, Any] = report["builds"]
    if layouts:
        voxcast, why = _import_voxcast()
        if voxcast is None:
            log.warning("voxcast layouts skipped: %s", why)
            for layout in layouts:
                skipped[layout] = str(why)
        else:
            for layout in layouts:
                try:
                    builds[layout] = build_voxcast_store(voxcast, workdir, volume, layout)
                    r: Reader = VoxcastReader(
                        layout, Path(builds[layout]["path"]), voxcast, queue_depth, io
                    )
                    r.open()
                    readers.append(r)
                except Exception as exc:
                    log.warning(
                        "voxcast layout %s skipped: %s: %s", layout, type(exc).__name__, exc
                    )
                    skipped[layout] = f"{type(exc).__name__}: {exc}"
    for peer in peers:
        if peer not in KNOWN_PEERS:
            skipped[peer] = "unknown peer"
            continue
        try:
            if peer in ("tensorstore", "zarr-python"):
                if "zarr3" not in builds:
                    builds["zarr3"] = build_zarr_peer(workdir, volume, progress=progress)
                path = Path(builds["zarr3"]["path"])
                r = (
                    TensorstoreReader(peer, path)
                    if peer == "tensorstore"
                    else ZarrPythonReader(peer, path)
                )
            elif peer == "h5py":
                builds["hdf5"] = build_hdf5_peer(workdir, volume, progress=progress)
                r = H5pyReader(peer, Path(builds["hdf5"]["path"]))
            else:
                r = MemmapReader(peer, Path(volume["path"]))
                r._files = [Path(volume["path"])]
            r.open()
            readers.append(r)
        except Exception as exc:
            log.warning("peer %s skipped: %s: %s", peer, type(exc).__name__, exc)
            skipped[peer] = f"{type(exc).__name__}: {exc}"
    return readers


def run(
    workdir: Path,
    *,
    shape: Sequence[int] = DEFAULT_SHAPE,
    num_alphas: int = 8,
    json_path: Path | None = None,
    plot_dir: Path | None = None,
    layouts: Sequence[str] = DEFAULT_LAYOUTS,
    peers: Sequence[str] = DEFAULT_PEERS,
    keep: bool = True,
    progress: bool = True,
    cold: str = "auto",
    queue_depth: int | None = None,
    io: str = "auto",
    odd_alphas: bool = False,
    command_line: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run the slicing benchmark and return the report (also written to ``json_path`` and drawn
    into ``plot_dir`` when given).

    ``shape`` is numpy order (z, y, x). ``layouts`` are voxcast layouts (skipped, with the reason
    in ``report["skipped"]``, while ``voxcast.open``/``convert`` are unavailable); ``peers`` any of
    ``tensorstore``, ``zarr-python``, ``h5py``, ``raw-memmap``. ``keep=False`` deletes the volume
    and stores from ``workdir`` afterwards. ``cold`` forces the cold-cache method
    (``auto``/``drop_caches``/``fadvise``).
    """
    workdir = Path(workdir)
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3:
        raise ValueError("shape must have three dimensions (z, y, x)")
    workdir.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    cold_cache = common.ColdCache(cold)
    report: dict[str, Any] = {
        "benchmark": "slicing",
        "schema_version": SCHEMA_VERSION,
        "reproduces": "Kim 2008, Efficient rendering of large 3-D and 4-D scalar fields, §3.3 (Figs 3.5-3.10)",
        "complete": False,
        "command_line": list(command_line) if command_line is not None else list(sys.argv),
        "run_args": {
            "workdir": str(workdir),
            "shape": list(shape),
            "num_alphas": num_alphas,
            "json_path": str(json_path) if json_path else None,
            "plot_dir": str(plot_dir) if plot_dir else None,
            "layouts": list(layouts),
            "peers": list(peers),
            "keep": keep,
            "cold": cold,
            "queue_depth": queue_depth,
            "io": io,
            "odd_alphas": odd_alphas,
        },
        "machine": common.machine_facts(
            workdir, packages=("numpy", "zarr", "tensorstore", "h5py", "matplotlib", "voxcast")
        ),
        "skipped": {},
        "builds": {},
        "errors": [],
    }
    volume = ensure_volume(workdir, shape, progress=progress)
    report["volume"] = volume
    readers = _open_readers(workdir, volume, layouts, peers, progress, report, queue_depth, io)
    report["store_order"] = [r.name for r in readers]
    report["stores"] = {}
    for r in readers:
        try:
            report["stores"][r.name] = r.describe()
        except Exception as exc:
            report["stores"][r.name] = {"kind": r.kind, "path": str(r.path), "error": str(exc)}
    alphas = {axis: alphas_for(shape[AXIS_INDEX[axis]], num_alphas) for axis in AXES}
    if odd_alphas:
        # The positions the component layouts are not built for (α ≢ 0 mod 2).
        alphas = {axis: [a + 1 for a in values] for axis, values in alphas.items()}
    report["alphas"] = alphas
    report["slice_shapes"] = {
        axis: {res: list(slice_shape(shape, axis, res)) for res in RESOLUTIONS} for axis in AXES
    }
    dev = common.BlockDeviceStats.for_path(workdir)
    measurements: list[dict[str, Any]] = []
    report["measurements"] = measurements
    cold_cache.drop([f for r in readers for f in r.files()])  # flush the builds' dirty pages once
    queries = [(axis, res, a) for axis in AXES for res in RESOLUTIONS for a in alphas[axis]]
    bar = _progress(
        range(len(queries) * len(readers)), progress and bool(readers), "slices", "read"
    )
    bar_update = getattr(bar, "update", None)
    npy_path = Path(volume["path"])
    for qi, (axis, res, alpha) in enumerate(queries):
        expected = reference_slice(npy_path, axis, alpha, res)
        order = readers[qi % len(readers) :] + readers[: qi % len(readers)] if readers else []
        for r in order:
            entry: dict[str, Any] = {
                "store": r.name,
                "kind": r.kind,
                "axis": axis,
                "resolution": res,
                "alpha": alpha,
                "secs": None,
                "verified": None,
                "error": None,
            }
            try:
                r.reset()
                cold_cache.drop(r.files())
                before = dev.snapshot() if dev else None
                proc_before = common.process_read_bytes()
                timer = common.Timer().start()
                result = r.read(axis, alpha, res)
                entry["secs"] = timer.stop()
                if dev and before:
                    entry["device"] = common.BlockDeviceStats.delta(before, dev.snapshot())
                    proc_after = common.process_read_bytes()
                    if proc_before is not None and proc_after is not None:
                        entry["device"]["proc_read_bytes"] = proc_after - proc_before
                entry["io"] = r.io()
                entry["shape"] = list(result.shape)
                entry["verified"] = bool(
                    result.shape == expected.shape and np.array_equal(result, expected)
                )
                if not entry["verified"]:
                    log.error(
                        "%s %s=%d %s: result differs from the raw volume", r.name, axis, alpha, res
                    )
            except Exception as exc:
                entry["error"] = f"{type(exc).__name__}: {exc}"
                report["errors"].append(
                    {k: entry[k] for k in ("store", "axis", "resolution", "alpha", "error")}
                )
                log.warning("%s %s=%d %s failed: %s", r.name, axis, alpha, res, entry["error"])
            measurements.append(entry)
            if bar_update:
                bar_update(1)
        if json_path is not None and (qi + 1) % max(1, num_alphas) == 0:
            report["cold_cache"] = cold_cache.describe()
            common.write_json_atomic(json_path, report)  # partial results, "complete": false
    if hasattr(bar, "close"):
        bar.close()
    for r in readers:
        with contextlib.suppress(Exception):
            r.close()
    report["cold_cache"] = cold_cache.describe()
    medians = summarise(measurements)
    report["medians"] = medians
    layout_names = [r.name for r in readers if r.kind == "voxcast"]
    report["ratios"] = compute_ratios(medians, layout_names, report["store_order"])
    report["analytic"] = analytic_section(shape, report["stores"], medians, layout_names)
    report["targets"] = evaluate_targets(medians)
    report["mismatches"] = [
        {k: m[k] for k in ("store", "axis", "resolution", "alpha")}
        for m in measurements
        if m.get("verified") is False
    ]
    report["notes"] = [
        "cold guest page cache before every timed read; host-side caching (VM) may make cold reads optimistic",
        "device counters are device-wide (other processes on a shared machine add to them)",
        "peers read the same Zarr v3 array (64^3 chunks, uncompressed, unsharded): tensorstore and zarr-python",
    ]
    if plot_dir is not None:
        try:
            report["plots"] = [str(p) for p in make_plots(report, Path(plot_dir))]
        except Exception as exc:
            log.warning("plotting failed: %s: %s", type(exc).__name__, exc)
            report["plots_error"] = f"{type(exc).__name__}: {exc}"
    report["total_secs"] = time.time() - t_start
    report["complete"] = True
    if not keep:
        for name in [VOLUME_FILE, VOLUME_SIDECAR, ZARR_PEER_DIR, HDF5_PEER_FILE] + [
            f"vox-{layout}.zarr" for layout in layouts
        ]:
            path = workdir / name
            _remove(path)
            _remove(_marker_path(path))
        report["kept"] = False
    if json_path is not None:
        common.write_json_atomic(json_path, report)
    print(format_table(report))
    return report


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m voxcast.bench.slicing [--shape ZxYxX] [--json PATH]
    [--plots DIR] [--workdir DIR] [--quick]``."""
    parser = argparse.ArgumentParser(
        prog="python -m voxcast.bench.slicing", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--shape", type=_shape_arg, default=None, help="volume shape ZxYxX (default 800x1216x2048)"
    )
    parser.add_argument(
        "--quick", action="store_true", help="200x304x512 volume and 4 alphas (smoke test)"
    )
    parser.add_argument(
        "--alphas", type=int, default=None, help="alphas per axis (default 8, 4 with --quick)"
    )
    parser.add_argument(
        "--workdir",
        type=Path,
        default=None,
        help="where volume and stores live (default $VOXCAST_BENCH_WORKDIR or "
        "/var/tmp/voxcast-bench, plus /slicing-ZxYxX); must be on the disk under test",
    )
    parser.add_argument(
        "--json", type=Path, default=None, help="report path (default WORKDIR/slicing.json)"
    )
    parser.add_argument(
        "--plots", type=Path, default=None, help="plot directory (default WORKDIR/plots)"
    )
    parser.add_argument(
        "--layouts", type=_list_arg, default=DEFAULT_LAYOUTS, help="comma-separated voxcast layouts"
    )
    parser.add_argument(
        "--peers", type=_list_arg, default=DEFAULT_PEERS, help="comma-separated peers"
    )
    parser.add_argument("--cold", choices=("auto", "drop_caches", "fadvise"), default="auto")
    parser.add_argument(
        "--odd-alphas",
        action="store_true",
        help="slice at odd positions (α+1) instead of even ones (targets are for even α)",
    )
    parser.add_argument(
        "--queue-depth",
        type=int,
        default=None,
        help="reads in flight for voxcast stores (default: voxcast's)",
    )
    parser.add_argument(
        "--io",
        choices=("auto", "threads", "io_uring"),
        default="auto",
        help="how voxcast stores issue reads (default: io_uring where the kernel allows it)",
    )
    parser.add_argument(
        "--no-keep", action="store_true", help="delete volume and stores afterwards"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    shape = args.shape or (QUICK_SHAPE if args.quick else DEFAULT_SHAPE)
    num_alphas = args.alphas or (QUICK_ALPHAS if args.quick else 8)
    base = Path(os.environ.get("VOXCAST_BENCH_WORKDIR", "/var/tmp/voxcast-bench"))
    workdir = args.workdir or base / ("slicing-" + "x".join(map(str, shape)))
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cmd = [sys.executable, "-m", "voxcast.bench.slicing", *(sys.argv[1:] if argv is None else argv)]
    report = run(
        workdir,
        shape=shape,
        num_alphas=num_alphas,
        json_path=args.json or workdir / "slicing.json",
        plot_dir=args.plots or workdir / "plots",
        layouts=args.layouts,
        peers=args.peers,
        keep=not args.no_keep,
        progress=not args.no_progress,
        cold=args.cold,
        queue_depth=args.queue_depth,
        io=args.io,
        odd_alphas=args.odd_alphas,
        command_line=cmd,
    )
    return 1 if report.get("mismatches") else 0


if __name__ == "__main__":
    sys.exit(main())
