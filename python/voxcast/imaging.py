"""Slices to images: colormaps with window/level, PNG and .npy output (written atomically)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def window_to_range(
    data: np.ndarray,
    *,
    window: float | None = None,
    level: float | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
) -> tuple[float, float]:
    """Display range: explicit ``vmin``/``vmax``, else ``level ± window/2`` (radiology style),
    else the 0.5–99.5 percentiles of the finite data."""
    if window is not None or level is not None:
        if window is None or level is None:
            raise ValueError("window and level go together: give both")
        if window <= 0:
            raise ValueError(f"window must be positive, got {window}")
        return level - window / 2.0, level + window / 2.0
    finite = data[np.isfinite(data)] if data.dtype.kind == "f" else data
    lo, hi = (0.0, 1.0) if finite.size == 0 else np.percentile(finite, [0.5, 99.5])
    lo = float(lo) if vmin is None else float(vmin)
    hi = float(hi) if vmax is None else float(vmax)
    if hi <= lo:
        hi = lo + 1.0
    return lo, hi


def to_rgb(data: np.ndarray, *, cmap: str = "gray", vmin: float, vmax: float) -> np.ndarray:
    """2-D array → (h, w, 3) uint8 through a matplotlib colormap; NaN shows as black."""
    import matplotlib

    if data.ndim != 2:
        raise ValueError(f"an image needs a 2-D slice, got shape {data.shape}")
    try:
        cm = matplotlib.colormaps[cmap]
    except KeyError as exc:
        raise ValueError(f"unknown colormap {cmap!r} (any matplotlib colormap name)") from exc
    norm = (np.asarray(data, dtype=np.float64) - vmin) / (vmax - vmin)
    rgba = cm(np.clip(np.nan_to_num(norm, nan=0.0), 0.0, 1.0), bytes=True)
    rgba[~np.isfinite(data)] = (0, 0, 0, 255)
    return np.ascontiguousarray(rgba[..., :3])


def _atomic_target(path: Path) -> tuple[int, str]:
    path.parent.mkdir(parents=True, exist_ok=True)
    return tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)


def save_slice(
    data: np.ndarray,
    path: str | os.PathLike[str],
    *,
    cmap: str = "gray",
    window: float | None = None,
    level: float | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
    flip_vertical: bool = True,
    min_pixels: int = 0,
) -> Path:
    """Writes a slice as ``.png`` (colormapped; row 0 at the bottom unless ``flip_vertical`` is
    False; small slices enlarged by whole pixels until the longer side is ≥ ``min_pixels``) or
    ``.npy`` (raw values), via a temporary file renamed into place."""
    from PIL import Image

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".png", ".npy"):
        raise ValueError(f"{p}: output must end in .png or .npy")
    fd, tmp = _atomic_target(p)
    try:
        with os.fdopen(fd, "wb") as f:
            if suffix == ".npy":
                np.save(f, data)
            else:
                lo, hi = window_to_range(data, window=window, level=level, vmin=vmin, vmax=vmax)
                rgb = to_rgb(data, cmap=cmap, vmin=lo, vmax=hi)
                longest = max(rgb.shape[0], rgb.shape[1], 1)
                if min_pixels > longest:
                    f_up = -(-min_pixels // longest)
                    rgb = np.repeat(np.repeat(rgb, f_up, axis=0), f_up, axis=1)
                Image.fromarray(rgb[::-1] if flip_vertical else rgb).save(f, format="PNG")
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p
