"""Device profiles: what ``voxcast calibrate`` measures and the ``tuned`` layout optimises for.

A profile holds the streaming bandwidth and random 4 KiB reads per second at a few queue depths.
It is stored as JSON at ``$VOXCAST_DEVICE_PROFILE`` or ``~/.config/voxcast/device.json``; without
one, voxcast uses the figures measured on its reference machine (``source == "default"``).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

from . import _native
from ._files import new_file_mode
from ._units import parse_bytes


def profile_path() -> Path:
    """Where the calibrated profile is kept."""
    env = os.environ.get("VOXCAST_DEVICE_PROFILE")
    if env:
        return Path(env).expanduser()
    base = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    return base / "voxcast" / "device.json"


def default_profile() -> dict[str, Any]:
    """The built-in profile (reference machine, uncalibrated)."""
    return json.loads(_native.default_profile())


def load_profile(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The calibrated profile if one exists, else :func:`default_profile`."""
    p = Path(path) if path is not None else profile_path()
    if not p.exists():
        return default_profile()
    try:
        prof = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: device profile is not readable JSON ({exc})") from exc
    for key in ("bandwidth_bytes_per_sec", "reads_per_sec", "queue_depth", "source"):
        if key not in prof:
            raise ValueError(f"{p}: device profile lacks {key!r}; rerun `voxcast calibrate`")
    return prof


def calibrate(
    directory: str | os.PathLike[str] = ".",
    *,
    file_bytes: int | str = "1G",
    secs_per_depth: float = 0.5,
    queue_depth: int = 32,
    save: bool = True,
) -> dict[str, Any]:
    """Measures the device holding ``directory`` (a scratch file of ``file_bytes`` is written and
    removed) and, with ``save``, writes the profile atomically to :func:`profile_path`."""
    prof = json.loads(
        _native.calibrate(
            Path(directory),
            file_bytes=parse_bytes(file_bytes, "file_bytes"),
            secs_per_depth=float(secs_per_depth),
            queue_depth=int(queue_depth),
        )
    )
    if save:
        dst = profile_path()
        dst.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=".device-", suffix=".json")
        with contextlib.suppress(OSError):
            os.fchmod(fd, new_file_mode())  # mkstemp creates 0600
        with os.fdopen(fd, "w") as f:
            json.dump(prof, f, indent=2)
        os.replace(tmp, dst)
    return prof
