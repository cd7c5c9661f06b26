"""Parsing of byte sizes given by users ("512M", "2G", 1 << 30), and checks of counts and
numbers passed to the native side (where a negative count would surface as an OverflowError
that names nothing)."""

from __future__ import annotations

import math
import numbers
import re
from typing import Any

_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


def parse_bytes(value: int | float | str, what: str = "size") -> int:
    """Bytes from an int or a string such as ``"512M"``, ``"1.5GiB"``, ``"4096"`` (binary units)."""
    if isinstance(value, bool):
        raise TypeError(f"{what} must be a number of bytes or a string like '512M', got {value!r}")
    if isinstance(value, (int, float)):
        n = int(value)
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kKmMgGtT]?)(?:i?[bB])?\s*", str(value))
        if not m:
            raise ValueError(f"{what} {value!r} is not a size like '512M' or '2G'")
        n = int(float(m.group(1)) * _UNITS[m.group(2).lower()])
    if n <= 0:
        raise ValueError(f"{what} must be positive, got {value!r}")
    return n


def format_bytes(n: float) -> str:
    """Human-readable binary size."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


#: The largest count the native layer takes (a signed 64-bit integer).
MAX_COUNT = 2**63 - 1


def check_count(value: Any, what: str, minimum: int = 0) -> int:
    """``value`` as an int of at least ``minimum``: TypeError for non-integers (bools and
    floats included, which would be truncated), ValueError naming ``what`` below the minimum
    or above :data:`MAX_COUNT`."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{what} must be an integer, got {value!r}")
    n = int(value)
    if n < minimum:
        raise ValueError(f"{what} must be at least {minimum}, got {n}")
    if n > MAX_COUNT:
        raise ValueError(f"{what} must be at most {MAX_COUNT}, got {n}")
    return n


def check_number(value: Any, what: str) -> float:
    """``value`` as a finite float: TypeError for non-numbers, ValueError naming ``what`` for
    NaN, infinities and numbers too large for a float."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{what} must be a number, got {value!r}")
    try:
        v = float(value)
    except OverflowError:
        v = math.inf
    if not math.isfinite(v):
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    return v


def finite_range(arr: Any, planes: int = 16) -> tuple[float, float] | None:
    """The (min, max) of an array's finite values, None if it has none; read ``planes`` planes
    of the first axis at a time, so that the finite values are never copied whole."""
    import numpy as np

    a = np.atleast_1d(np.asarray(arr))
    if a.dtype.kind != "f":
        return (float(a.min()), float(a.max())) if a.size else None
    lo, hi = math.inf, -math.inf
    for i in range(0, a.shape[0], planes):
        part = a[i : i + planes]
        f = part[np.isfinite(part)]
        if f.size:
            lo, hi = min(lo, float(f.min())), max(hi, float(f.max()))
    return (lo, hi) if lo <= hi else None
