"""Reusable helpers for voxcast benchmarks.

Everything here is dependency-light (standard library plus numpy) and imports nothing from the
rest of voxcast, so it can be loaded even when the native extension is missing.

Contents:

* cold page cache control (:class:`ColdCache`): ``sync; echo 3 > /proc/sys/vm/drop_caches`` when
  running as root, else ``posix_fadvise(POSIX_FADV_DONTNEED)`` on every file of a store;
* timing (:class:`Timer`) and robust statistics (:func:`median`, :func:`ratio`, :func:`speedup`,
  :func:`geomean`);
* JSON reports written atomically (:func:`write_json_atomic`: temp file, fsync, rename) with numpy
  values, paths and non-finite floats made JSON-safe (:func:`to_jsonable`);
* machine facts for reports (:func:`machine_facts`, :func:`loadavg`; the build measured:
  :func:`build_facts`, :func:`build_line`) and block-device I/O counters
  (:class:`BlockDeviceStats`);
* the analytical contiguity/effectiveness model of Kim (2008), §3.2, Tables 3.1 and 3.2
  (:func:`zorder_contiguity` … :func:`analytic_geometry`).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from .._files import new_file_mode

__all__ = [
    "BlockDeviceStats",
    "ColdCache",
    "Timer",
    "analytic_geometry",
    "build_facts",
    "build_line",
    "component_contiguity",
    "component_effectiveness",
    "component_type_counts",
    "files_under",
    "geomean",
    "lexicographic_contiguity",
    "loadavg",
    "machine_facts",
    "median",
    "process_read_bytes",
    "r_n",
    "ratio",
    "speedup",
    "table_3_1",
    "table_3_2",
    "to_jsonable",
    "type3_contiguity",
    "write_json_atomic",
    "zorder_contiguity",
    "zorder_effectiveness",
]

DROP_CACHES = Path("/proc/sys/vm/drop_caches")


# --------------------------------------------------------------------------------------------
# timing and statistics
# --------------------------------------------------------------------------------------------


class Timer:
    """Wall-clock timer (``time.perf_counter_ns``), usable as a context manager.

    >>> with Timer() as t:
    ...     pass
    >>> t.secs >= 0.0
    True
    """

    def __init__(self) -> None:
        self._start_ns: int | None = None
        self.elapsed_ns: int | None = None

    def start(self) -> Timer:
        """Start (or restart) the timer and return it."""
        self.elapsed_ns = None
        self._start_ns = time.perf_counter_ns()
        return self

    def stop(self) -> float:
        """Stop the timer and return the elapsed seconds."""
        if self._start_ns is None:
            raise RuntimeError("Timer.stop() called before start()")
        self.elapsed_ns = time.perf_counter_ns() - self._start_ns
        return self.secs

    @property
    def secs(self) -> float:
        """Elapsed seconds: final once stopped, running time while running."""
        if self.elapsed_ns is not None:
            return self.elapsed_ns / 1e9
        if self._start_ns is None:
            raise RuntimeError("Timer was never started")
        return (time.perf_counter_ns() - self._start_ns) / 1e9

    def __enter__(self) -> Timer:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


def _finite(values: Iterable[float | int | None]) -> list[float]:
    """The finite numbers of ``values`` as floats (``None``/NaN/inf dropped)."""
    out: list[float] = []
    for v in values:
        if v is None:
            continue
        f = float(v)
        if math.isfinite(f):
            out.append(f)
    return out


def median(values: Iterable[float | int | None]) -> float | None:
    """Median of the finite values (``None`` and NaN ignored); ``None`` if there are none.

    An even count gives the mean of the two middle values.
    """
    xs = sorted(_finite(values))
    if not xs:
        return None
    mid = len(xs) // 2
    if len(xs) % 2:
        return xs[mid]
    return (xs[mid - 1] + xs[mid]) / 2.0


def ratio(numerator: float | int | None, denominator: float | int | None) -> float | None:
    """``numerator / denominator``, or ``None`` when either is missing/non-finite or the
    denominator is not positive."""
    if numerator is None or denominator is None:
        return None
    n, d = float(numerator), float(denominator)
    if not (math.isfinite(n) and math.isfinite(d)) or d <= 0.0:
        return None
    return n / d


def speedup(baseline_secs: float | None, candidate_secs: float | None) -> float | None:
    """How many times faster ``candidate`` is than ``baseline`` (``baseline / candidate``)."""
    return ratio(baseline_secs, candidate_secs)


def geomean(values: Iterable[float | int | None]) -> float | None:
    """Geometric mean of the finite positive values; ``None`` if there are none."""
    xs = [x for x in _finite(values) if x > 0.0]
    if not xs:
        return None
    return math.exp(sum(math.log(x) for x in xs) / len(xs))


# --------------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------------


def to_jsonable(obj: Any) -> Any:
    """Convert ``obj`` recursively into plain JSON types.

    numpy scalars become Python numbers, arrays become lists, paths become strings, tuples and
    sets become lists, NaN/inf become ``None`` (so the output is strict JSON), objects with a
    ``to_dict()`` method are converted through it, and anything else through ``str``.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        items = sorted(obj, key=str) if isinstance(obj, (set, frozenset)) else obj
        return [to_jsonable(v) for v in items]
    to_dict = getattr(obj, "to_dict", None)
    if callable(to_dict):
        return to_jsonable(to_dict())
    return str(obj)


def write_json_atomic(path: Path | str, obj: Any, *, indent: int | None = 1) -> Path:
    """Write ``obj`` as strict JSON to ``path`` atomically and return the path.

    The document goes to a temporary file in the same directory, is flushed and fsynced, then
    renamed over ``path`` (``os.replace``), so a reader sees either the old file or the complete
    new one, never a torn write. The parent directory is created if needed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(to_jsonable(obj), indent=indent, allow_nan=False, ensure_ascii=False)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with contextlib.suppress(OSError):
            os.fchmod(fd, new_file_mode())  # mkstemp creates 0600; reports are meant to be shared
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise
    with contextlib.suppress(OSError):
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return path


# --------------------------------------------------------------------------------------------
# cold page cache
# --------------------------------------------------------------------------------------------


def files_under(paths: Path | str | Iterable[Path | str]) -> list[Path]:
    """All regular files at or below ``paths`` (a file, a directory, or several of either),
    sorted, without duplicates."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    found: set[Path] = set()
    for p in map(Path, paths):
        if p.is_file():
            found.add(p)
        elif p.is_dir():
            for root, _dirs, names in os.walk(p):
                for name in names:
                    q = Path(root) / name
                    if q.is_file():
                        found.add(q)
    return sorted(found)


@dataclass
class ColdCache:
    """Empties the OS page cache before a timed read.

    ``method`` is ``"auto"`` (default: ``drop_caches`` if running as root and
    ``/proc/sys/vm/drop_caches`` is writable, else ``fadvise``), ``"drop_caches"`` or
    ``"fadvise"``. With ``drop_caches`` the whole page cache is dropped after ``sync``; with
    ``fadvise`` each file given to :meth:`drop` is ``fdatasync``-ed and then
    ``posix_fadvise(fd, 0, 0, POSIX_FADV_DONTNEED)``-ed. If ``drop_caches`` fails at run time the
    object falls back to ``fadvise`` for the rest of its life and records why.

    Pages mapped into a process (``mmap``, ``np.memmap``) are not dropped by either method:
    close such mappings before calling :meth:`drop`.
    """

    method: str = "auto"
    drops: int = 0
    files_advised: int = 0
    fallback_reason: str | None = None
    _errors: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.method not in ("auto", "drop_caches", "fadvise"):
            raise ValueError(f"unknown cold-cache method {self.method!r}")
        if self.method == "auto":
            if _drop_caches_available():
                self.method = "drop_caches"
            else:
                self.method = "fadvise"
                self.fallback_reason = "not root or /proc/sys/vm/drop_caches not writable"
        if self.method == "fadvise" and not hasattr(os, "posix_fadvise"):
            raise RuntimeError("os.posix_fadvise is not available on this platform")

    def drop(self, files: Iterable[Path | str] = ()) -> None:
        """Make the next reads of ``files`` (or of everything, with ``drop_caches``) cold."""
        if self.method == "drop_caches":
            try:
                os.sync()
                with open(DROP_CACHES, "w") as fh:
                    fh.write("3\n")
                self.drops += 1
                return
            except OSError as exc:
                self.method = "fadvise"
                self.fallback_reason = f"drop_caches failed at run time: {exc}"
        self._fadvise(files)
        self.drops += 1

    def _fadvise(self, files: Iterable[Path | str]) -> None:
        for f in files:
            try:
                fd = os.open(f, os.O_RDONLY)
            except OSError as exc:
                self._note(f"open {f}: {exc}")
                continue
            try:
                with contextlib.suppress(OSError):
                    os.fdatasync(fd)
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
                self.files_advised += 1
            except OSError as exc:
                self._note(f"fadvise {f}: {exc}")
            finally:
                os.close(fd)

    def _note(self, msg: str) -> None:
        if len(self._errors) < 20:
            self._errors.append(msg)

    def describe(self) -> dict[str, Any]:
        """What was used, for the report."""
        return {
            "method": self.method,
            "command": (
                "sync; echo 3 > /proc/sys/vm/drop_caches"
                if self.method == "drop_caches"
                else "fdatasync + posix_fadvise(fd, 0, 0, POSIX_FADV_DONTNEED) on every file"
            ),
            "fallback_reason": self.fallback_reason,
            "drops": self.drops,
            "files_advised": self.files_advised,
            "errors": list(self._errors),
            "euid": os.geteuid() if hasattr(os, "geteuid") else None,
        }


def _drop_caches_available() -> bool:
    """True if we are root and ``/proc/sys/vm/drop_caches`` can be opened for writing."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return False
    try:
        with open(DROP_CACHES, "w"):
            pass  # opening for write is enough to know; writing nothing drops nothing
    except OSError:
        return False
    return True


# --------------------------------------------------------------------------------------------
# block device counters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BlockDeviceStats:
    """Reads ``/sys/dev/block/MAJ:MIN/stat`` of the device holding a path.

    :meth:`snapshot` returns the read-side counters; :meth:`delta` subtracts two snapshots. The
    counters are device-wide, so other processes' I/O on a shared machine shows up too.
    """

    device: str
    stat_path: Path

    @classmethod
    def for_path(cls, path: Path | str) -> BlockDeviceStats | None:
        """The device holding ``path``, or ``None`` if it has no block device (tmpfs, overlay…)."""
        try:
            st = os.stat(path)
        except OSError:
            return None
        major, minor = os.major(st.st_dev), os.minor(st.st_dev)
        stat_path = Path(f"/sys/dev/block/{major}:{minor}/stat")
        if not stat_path.exists():
            return None
        try:
            device = stat_path.parent.resolve().name
        except OSError:
            device = f"{major}:{minor}"
        return cls(device=device, stat_path=stat_path)

    def snapshot(self) -> tuple[int, int, int, int]:
        """(reads completed, reads merged, sectors read, ms spent reading)."""
        fields = self.stat_path.read_text().split()
        return int(fields[0]), int(fields[1]), int(fields[2]), int(fields[3])

    @staticmethod
    def delta(
        before: tuple[int, int, int, int], after: tuple[int, int, int, int]
    ) -> dict[str, int]:
        """Counter differences as a dict (bytes from 512-byte sectors)."""
        return {
            "dev_reads": after[0] - before[0],
            "dev_reads_merged": after[1] - before[1],
            "dev_read_bytes": (after[2] - before[2]) * 512,
            "dev_read_ms": after[3] - before[3],
        }

    def queue_facts(self) -> dict[str, str]:
        """read_ahead_kb, rotational, scheduler… of the device (whole disk if a partition)."""
        base = self.stat_path.parent.resolve()
        queue = base / "queue"
        if not queue.is_dir() and (base.parent / "queue").is_dir():
            queue = base.parent / "queue"
        out: dict[str, str] = {"device": self.device}
        for name in ("read_ahead_kb", "rotational", "scheduler", "max_sectors_kb", "nr_requests"):
            with contextlib.suppress(OSError):
                out[name] = (queue / name).read_text().strip()
        return out


# --------------------------------------------------------------------------------------------
# machine facts
# --------------------------------------------------------------------------------------------


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _mem_total_bytes() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _package_version(name: str) -> str | None:
    try:
        from importlib.metadata import PackageNotFoundError, version
    except ImportError:  # pragma: no cover
        return None
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def machine_facts(path: Path | str, packages: Sequence[str] = ()) -> dict[str, Any]:
    """Facts about this machine for a report: CPU, cores, kernel, memory, disk free at ``path``,
    its block device's queue settings, Python and package versions, and the UTC date."""
    path = Path(path)
    try:
        usage = shutil.disk_usage(path)
        disk = {"path": str(path), "total_bytes": usage.total, "free_bytes": usage.free}
    except OSError as exc:
        disk = {"path": str(path), "error": str(exc)}
    dev = BlockDeviceStats.for_path(path)
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    uname = platform.uname()
    return {
        "date_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "hostname": uname.node,
        "cpu_model": _cpu_model(),
        "nproc": affinity or os.cpu_count(),
        "cpu_count": os.cpu_count(),
        "kernel": f"{uname.system} {uname.release}",
        "machine": uname.machine,
        "mem_total_bytes": _mem_total_bytes(),
        "disk": disk,
        "block_device": dev.queue_facts() if dev else None,
        "python": sys.version.split()[0],
        "packages": {name: _package_version(name) for name in packages},
    }


# --------------------------------------------------------------------------------------------
# analytical model of Kim (2008), §3.2
# --------------------------------------------------------------------------------------------
#
# Notation (paper): an n-D volume of M×…×M supercells, each of L×…×L samples (one disk block
# of L^n samples). Contiguity = average number of sequentially accessed blocks / number of blocks
# needed = 1 / (number of sequential runs); effectiveness = bytes needed / bytes transferred.


def zorder_contiguity(n: int, m: float, run_blocks: float | None = None) -> float:
    """Table 3.1: contiguity of Z-order + n-D supercells for one slice, ``2^(n-1) / M^(n-1)``.

    A slice needs ``M^(n-1)`` blocks; Z-order reads them in runs of 1, 2, …, ``2^(n-1)`` blocks
    depending on the slicing axis' bit position. ``run_blocks`` overrides the best-case run length
    ``2^(n-1)`` (the paper's O-bound). Capped at 1.
    """
    if n < 2 or m <= 0:
        raise ValueError("need n >= 2 and M > 0")
    run = 2.0 ** (n - 1) if run_blocks is None else float(run_blocks)
    return min(1.0, run / float(m) ** (n - 1))


def zorder_effectiveness(block_edge: float) -> float:
    """Table 3.1: effectiveness of n-D supercells of edge L for a full-resolution slice, ``1/L``
    (a block of ``L^n`` samples yields ``L^(n-1)`` of the slice)."""
    if block_edge <= 0:
        raise ValueError("L must be positive")
    return 1.0 / float(block_edge)


def lexicographic_contiguity(m: float, priority: int) -> float:
    """Contiguity of a lexicographic order for the slicing of rank ``priority`` (0 = highest,
    i.e. slowest-varying axis): ``1, 1/M, 1/M^2, …``."""
    if priority < 0 or m <= 0:
        raise ValueError("need priority >= 0 and M > 0")
    return 1.0 / float(m) ** priority


def type3_contiguity(n: int, m: float) -> float:
    """Table 3.2: lower bound Ω(1/M^(n-2)) of the contiguity of a Type III component."""
    return lexicographic_contiguity(m, n - 2)


def table_3_1(n: int, m: float, block_edge: float) -> dict[str, float]:
    """Table 3.1 evaluated: Z-order contiguity (best-axis bound) and effectiveness."""
    return {"CO_z": zorder_contiguity(n, m), "EF_z": zorder_effectiveness(block_edge)}


def table_3_2(n: int, m: float, block_edge: float) -> dict[str, dict[str, float]]:
    """Table 3.2 evaluated: contiguity and effectiveness of each component type
    (each component assumed of full volume size, as in the paper)."""
    co_z = zorder_contiguity(n, m)
    ef_z = zorder_effectiveness(block_edge)
    return {
        "type_II": {"CO_c": 1.0, "EF_c": 1.0},
        "type_III": {"CO_c": type3_contiguity(n, m), "EF_c": ef_z},
        "type_IV": {"CO_c": co_z, "EF_c": ef_z},
    }


def r_n(n: int, k: int) -> int:
    """§3.2.2: ``R_n(k) = Σ_{p=1..n} C(n-1, p-1) (k-1)^(n-p)``; equals ``2^(n-1)`` for k = 2."""
    if n < 1 or k < 2:
        raise ValueError("need n >= 1 and k >= 2")
    return sum(math.comb(n - 1, p - 1) * (k - 1) ** (n - p) for p in range(1, n + 1))


def component_type_counts(n: int) -> dict[str, int]:
    """Components needed by one slicing query (k = 2): one Type II, one Type IV and
    ``2^(n-1) - 2`` Type III."""
    return {"type_II": 1, "type_III": 2 ** (n - 1) - 2, "type_IV": 1}


def _co_c_bar(n: int, co_type2: float, co_type3: float) -> float:
    """Harmonic mean of the contiguity of the Type II and Type III components of one slice."""
    counts = component_type_counts(n)
    total = counts["type_II"] + counts["type_III"]
    inv = (counts["type_II"] / co_type2 + counts["type_III"] / co_type3) / total
    return 1.0 / inv


def component_contiguity(
    n: int,
    co_z: float,
    co_c_bar: float | None = None,
    *,
    m: float | None = None,
    k: int = 2,
) -> float:
    """§3.2.1/§3.2.2: contiguity of the component layout, from the harmonic mean

    ``1/CO_c = (1/R) · 1/CO_z + (1 - 1/R) · 1/CObar_c`` with ``R = R_n(k)`` (``2^(n-1)`` for k=2).

    ``co_c_bar`` is the (harmonic) average contiguity of the Type II and III components; if it is
    omitted it is derived from Table 3.2 with ``m`` (Type II: 1, Type III: ``1/M^(n-2)``, weighted
    by their counts).
    """
    if co_c_bar is None:
        if m is None:
            raise ValueError("give co_c_bar or m")
        co_c_bar = _co_c_bar(n, 1.0, type3_contiguity(n, m))
    r = float(r_n(n, k))
    inv = (1.0 / r) / co_z + (1.0 - 1.0 / r) / co_c_bar
    return 1.0 / inv


def component_effectiveness(n: int, ef_z: float, *, k: int = 2) -> float:
    """§3.2.1/§3.2.2: effectiveness of the component layout,

    ``1/EF_c = (1 - w) · 1/EF_z + w · 1`` with ``w = (k-1)^(n-1) / R_n(k)`` (``1/2^(n-1)`` for k=2).
    """
    w = float((k - 1) ** (n - 1)) / float(r_n(n, k))
    inv = (1.0 - w) / ef_z + w
    return 1.0 / inv


def analytic_geometry(
    shape: Sequence[int],
    block_edge: int,
    *,
    axis_names: Sequence[str] | None = None,
    k: int = 2,
) -> dict[str, Any]:
    """The paper's analytical indices evaluated for a concrete volume.

    ``shape`` is in storage order (slowest first, e.g. numpy ``(z, y, x)``); ``block_edge`` is L.
    Returns the cube-equivalent tables (M = geometric mean of the supercell counts per axis) and,
    per slicing axis, estimates with the paper's ``M^(n-1)`` replaced by the actual number of
    blocks a slice needs (so ``M_eff = blocks^(1/(n-1))``):

    * Z-order: contiguity ``2^b / blocks`` with b the axis' bit position in a Morton code that
      interleaves axes in storage order (slowest axis = highest bit), effectiveness ``1/L``
      (full resolution) and ``1/(4L)`` at half resolution (same blocks, a quarter of the samples);
    * lexicographic block order (storage order): contiguity ``1 / (blocks per slab of the slower
      axes)``, effectiveness ``1/L``;
    * component layout (k = 2): the §3.2.1 harmonic means at full resolution; at half resolution
      only the Type II component is read (contiguity 1, effectiveness 1).

    As in the paper, each component is assumed to be of full-volume size.
    """
    n = len(shape)
    if n < 2:
        raise ValueError("need at least 2 dimensions")
    names = list(axis_names) if axis_names is not None else [f"axis{i}" for i in range(n)]
    L = int(block_edge)
    counts = [max(1, math.ceil(s / L)) for s in shape]
    m_cube = math.prod(counts) ** (1.0 / n)
    ef_z = zorder_effectiveness(L)
    per_axis: dict[str, Any] = {}
    for j, name in enumerate(names):
        blocks = math.prod(c for i, c in enumerate(counts) if i != j)
        m_eff = blocks ** (1.0 / (n - 1))
        bit = n - 1 - j  # storage order: axis 0 (slowest) takes the highest bit of each group
        co_z = min(1.0, 2.0**bit / blocks)
        lex_runs = math.prod(counts[:j])
        co_c = component_contiguity(n, co_z, m=m_eff, k=k)
        per_axis[name] = {
            "blocks_needed": blocks,
            "M_eff": m_eff,
            "zorder": {
                "full": {"contiguity": co_z, "effectiveness": ef_z, "runs": 1.0 / co_z},
                "half": {"contiguity": co_z, "effectiveness": ef_z / 4.0, "runs": 1.0 / co_z},
            },
            "lexicographic": {
                "full": {"contiguity": 1.0 / lex_runs, "effectiveness": ef_z, "runs": lex_runs},
                "half": {
                    "contiguity": 1.0 / lex_runs,
                    "effectiveness": ef_z / 4.0,
                    "runs": lex_runs,
                },
            },
            "component": {
                "full": {
                    "contiguity": co_c,
                    "effectiveness": component_effectiveness(n, ef_z, k=k),
                    "runs": 1.0 / co_c,
                },
                "half": {"contiguity": 1.0, "effectiveness": 1.0, "runs": 1.0},
            },
        }
    co_z_cube = zorder_contiguity(n, m_cube)
    co_c_cube = component_contiguity(n, co_z_cube, m=m_cube, k=k)
    ef_c = component_effectiveness(n, ef_z, k=k)
    return {
        "shape": list(shape),
        "axis_names": names,
        "n": n,
        "k": k,
        "L": L,
        "block_bytes_per_sample_byte": L**n,
        "supercells_per_axis": counts,
        "M_cube_equivalent": m_cube,
        "table_3_1": table_3_1(n, m_cube, L),
        "table_3_2": table_3_2(n, m_cube, L),
        "section_3_2_1": {
            "CO_c": co_c_cube,
            "EF_c": ef_c,
            "contiguity_gain_vs_zorder": co_c_cube / co_z_cube,
            "contiguity_gain_upper_bound": float(r_n(n, k)),
            "effectiveness_gain_vs_zorder": ef_c / ef_z,
            "effectiveness_gain_upper_bound": float(r_n(n, k)) / float(r_n(n, k) - 1),
            "cache_reduction": 1.0 - ef_z / ef_c,
        },
        "per_axis": per_axis,
        "assumptions": (
            "each component of full-volume size (paper §3.2); contiguity = 1/(sequential runs); "
            "Z-order bit order = storage order (slowest axis highest)"
        ),
    }


def process_read_bytes() -> int | None:
    """Bytes this process has caused to be fetched from storage (``read_bytes`` of
    ``/proc/self/io``), or ``None`` where that file is unavailable."""
    try:
        for line in Path("/proc/self/io").read_text().splitlines():
            if line.startswith("read_bytes:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def build_facts() -> dict[str, Any]:
    """Which voxcast was measured: the native extension's path, mtime and SHA-256, and the
    git commit of the checkout it sits in (with whether the Rust sources differ from it)."""
    import hashlib
    import subprocess

    out: dict[str, Any] = {}
    try:
        from voxcast import _native  # lazily: this module loads without the extension

        so = Path(_native.__file__)
        st = so.stat()
        out["native"] = str(so)
        out["native_mtime_utc"] = _dt.datetime.fromtimestamp(
            st.st_mtime, _dt.timezone.utc
        ).isoformat(timespec="seconds")
        out["native_sha256"] = hashlib.sha256(so.read_bytes()).hexdigest()
        root = so.parent
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        if head.returncode == 0:
            out["git_commit"] = head.stdout.strip()
            dirty = subprocess.run(
                ["git", "-C", str(root), "status", "--porcelain", "--", ":/crates"],
                capture_output=True,
                text=True,
                timeout=10,
            )
            out["rust_sources_modified"] = bool(dirty.stdout.strip())
    except (OSError, ImportError, subprocess.SubprocessError) as exc:
        out["error"] = str(exc)
    return out


def loadavg() -> list[float] | None:
    """1, 5 and 15 minute load averages (the machine may be shared), or None."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def build_line(build: Mapping[str, Any]) -> str | None:
    """The report's "which voxcast" line from :func:`build_facts`, or None without a commit."""
    if not build.get("git_commit"):
        return None
    return (
        f"- voxcast: commit {build['git_commit'][:12]}"
        + (" (Rust sources modified)" if build.get("rust_sources_modified") else "")
        + f", native extension built {build.get('native_mtime_utc')} "
        f"(sha256 {str(build.get('native_sha256'))[:12]})"
    )


def plots_markdown(plots: Sequence[Path]) -> list[str]:
    """A summary's "Plots" section (image links beside the summary), empty without plots."""
    if not plots:
        return []
    return ["## Plots", "", *(f"![{p.stem}]({p.name})" for p in plots), ""]
