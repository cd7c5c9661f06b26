"""Parsing of byte sizes given by users ("512M", "2G", 1 << 30)."""

from __future__ import annotations

import re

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
