"""Slices to images: colormaps with window/level, PNG, TIFF and .npy output (written atomically)."""

from __future__ import annotations

import contextlib
import importlib
import io
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from ._files import new_file_mode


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
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    # mkstemp creates 0600: the renamed file gets the mode any other new file would.
    with contextlib.suppress(OSError):
        os.fchmod(fd, new_file_mode())
    return fd, tmp


def _write_atomic(path: Path, write: Callable[[BinaryIO], object]) -> Path:
    """Calls ``write`` on a temporary file beside ``path``, then renames it into place (nothing
    half-written is ever left under ``path``)."""
    fd, tmp = _atomic_target(path)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


#: Slice output formats by suffix.
SLICE_SUFFIXES = (".png", ".tif", ".tiff", ".npy")


#: The longest side a physical-aspect image is stretched to (unless the slice is longer).
MAX_STRETCHED_PIXELS = 8192


def physical_size(shape: tuple[int, int], pixel_spacing: tuple[float, float]) -> tuple[int, int]:
    """(rows, cols) of an image of a ``shape`` slice with square pixels: the axis with the
    larger spacing is stretched by its ratio to the smaller one (each at least 1 pixel). An
    extreme ratio (a stack of few thin sections far apart) stretches the longer side to at
    most :data:`MAX_STRETCHED_PIXELS`, keeping the image's memory bounded: its pixels are
    then as square as that allows."""
    sp = tuple(float(s) for s in pixel_spacing)
    if len(sp) != 2 or not all(np.isfinite(s) and s > 0 for s in sp):
        raise ValueError(f"pixel_spacing must be two positive numbers, got {pixel_spacing!r}")
    unit = min(sp)
    size = [shape[0] * sp[0] / unit, shape[1] * sp[1] / unit]
    limit = max(MAX_STRETCHED_PIXELS, shape[0], shape[1])
    scale = min(1.0, limit / max(size))
    return (
        max(1, min(limit, round(max(size[0] * scale, min(shape[0], limit))))),
        max(1, min(limit, round(max(size[1] * scale, min(shape[1], limit))))),
    )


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
    pixel_spacing: tuple[float, float] | None = None,
) -> Path:
    """Writes a 2-D slice, chosen by the suffix, via a temporary file renamed into place:

    - ``.png``: colormapped; row 0 at the bottom unless ``flip_vertical`` is False. With
      ``pixel_spacing`` (the spacing of the slice's rows and columns) the image has the
      physical aspect: the more coarsely sampled axis is stretched by the spacing ratio
      (nearest sample, no invented values; :func:`physical_size`). Small images are then
      enlarged by whole pixels until the longer side is ≥ ``min_pixels``.
    - ``.tif``/``.tiff``: the raw values (needs the optional package ``tifffile``), row 0 first
      like ``.npy``; a 3-D array becomes a stack of pages along its first axis. ``pixel_spacing``
      (of the last two axes) becomes the TIFF resolution (pixels per unit) when given.
    - ``.npy``: the raw values.
    """
    from PIL import Image

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in SLICE_SUFFIXES:
        raise ValueError(f"{p}: output must end in {', '.join(SLICE_SUFFIXES)}")
    if suffix == ".png" and data.ndim != 2:
        raise ValueError(f"a PNG needs a 2-D slice, got shape {data.shape}")
    if suffix in (".tif", ".tiff") and data.ndim not in (2, 3):
        raise ValueError(f"a TIFF needs a 2-D slice or a 3-D stack, got shape {data.shape}")
    tifffile: Any = None
    if suffix in (".tif", ".tiff"):
        try:
            tifffile = importlib.import_module("tifffile")
        except ImportError as exc:
            raise ImportError(
                "writing TIFF needs the optional package 'tifffile' (pip install tifffile)"
            ) from exc

    def write(f: BinaryIO) -> None:
        if suffix == ".npy":
            np.save(f, data)
        elif tifffile is not None:
            extra: dict[str, object] = {}
            if pixel_spacing is not None:
                # TIFF resolution is (x, y) in pixels per unit: columns, then rows.
                # The unit is the store's own (unknown here), so ResolutionUnit says none.
                extra["resolution"] = (1.0 / pixel_spacing[1], 1.0 / pixel_spacing[0])
                extra["resolutionunit"] = 1
            # Through memory: tifffile takes a file object's `name` for a path, and one from
            # os.fdopen is named by its descriptor.
            buf = io.BytesIO()
            tifffile.imwrite(buf, np.ascontiguousarray(data), **extra)
            f.write(buf.getbuffer())
        else:
            lo, hi = window_to_range(data, window=window, level=level, vmin=vmin, vmax=vmax)
            rgb = slice_image(
                data,
                cmap=cmap,
                vmin=lo,
                vmax=hi,
                pixel_spacing=pixel_spacing,
                flip_vertical=flip_vertical,
                min_pixels=min_pixels,
            )
            Image.fromarray(rgb).save(f, format="PNG")

    return _write_atomic(p, write)


def slice_image(
    data: np.ndarray,
    *,
    cmap: str,
    vmin: float,
    vmax: float,
    pixel_spacing: tuple[float, float] | None = None,
    flip_vertical: bool = True,
    min_pixels: int = 0,
) -> np.ndarray:
    """The ``(h, w, 3)`` uint8 image :func:`save_slice` writes as PNG for a 2-D slice and a
    display range: colormapped, in physical aspect with ``pixel_spacing``, enlarged by whole
    pixels to ``min_pixels``, row 0 at the bottom unless ``flip_vertical`` is False."""
    rgb = to_rgb(data, cmap=cmap, vmin=vmin, vmax=vmax)
    size = physical_size(data.shape, pixel_spacing) if pixel_spacing is not None else None
    if size is not None and size != rgb.shape[:2]:
        # Nearest sample along each axis: row i of the image shows data row
        # floor((i + 0.5) · n / rows), so each sample spans its physical extent.
        rows = ((np.arange(size[0]) + 0.5) * rgb.shape[0] / size[0]).astype(np.intp)
        cols = ((np.arange(size[1]) + 0.5) * rgb.shape[1] / size[1]).astype(np.intp)
        rgb = rgb[rows[:, None], cols[None, :]]
    longest = max(rgb.shape[0], rgb.shape[1], 1)
    if min_pixels > longest:
        f_up = -(-min_pixels // longest)
        rgb = np.repeat(np.repeat(rgb, f_up, axis=0), f_up, axis=1)
    return np.ascontiguousarray(rgb[::-1] if flip_vertical else rgb)


def render_mesh_preview(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    size: int = 384,
    azimuth: float = 35.0,
    elevation: float = 25.0,
    color: tuple[float, float, float] = (0.85, 0.62, 0.35),
) -> np.ndarray:
    """A quick shaded preview of a triangle mesh, (size, size, 3) uint8: orthographic view from
    ``azimuth``/``elevation`` (degrees), triangles point-sampled densely enough to cover their
    pixels, a depth buffer, two-sided Lambert shading with a head light. For thumbnails and the
    demo, not a renderer."""
    img = np.full((size, size, 3), 255, dtype=np.uint8)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return img
    az, el = np.radians(azimuth), np.radians(elevation)
    # Camera basis: view direction d, right r, up u (world z up).
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    r = np.cross([0.0, 0.0, 1.0], d)
    r /= np.linalg.norm(r)
    u = np.cross(d, r)
    c = v - (v.min(axis=0) + v.max(axis=0)) / 2
    p = np.stack([c @ r, c @ u, c @ d], axis=1)
    extent = max(float(np.abs(p[:, :2]).max()), 1e-9)
    scale = 0.47 * size / extent
    px = p[:, :2] * scale + size / 2
    tri = px[f]  # (F, 3, 2)
    edge = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2))
    n = int(np.clip(np.ceil(edge * 1.5), 1, 16))
    # Barycentric grid with n steps per edge.
    ij = np.array([(i, j) for i in range(n + 1) for j in range(n + 1 - i)], dtype=np.float64) / n
    bary = np.stack([ij[:, 0], ij[:, 1], 1 - ij[:, 0] - ij[:, 1]], axis=1)  # (P, 3)
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    norm = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, norm, out=np.zeros_like(normal), where=norm > 0)
    shade = 0.25 + 0.75 * np.abs(normal @ d)
    depth_buf = np.full(size * size, np.inf)
    idx_buf = np.full(size * size, -1, dtype=np.int64)
    chunk = max(1, 4_000_000 // len(bary))
    for s in range(0, len(f), chunk):
        ff = f[s : s + chunk]
        pts = np.einsum("pk,fkd->fpd", bary, p[ff])  # (F, P, 3)
        xy = (pts[..., :2] * scale + size / 2).astype(np.int64).reshape(-1, 2)
        depth = -pts[..., 2].ravel()  # nearer = smaller
        owner = np.repeat(np.arange(s, s + len(ff)), len(bary))
        ok = (xy[:, 0] >= 0) & (xy[:, 0] < size) & (xy[:, 1] >= 0) & (xy[:, 1] < size)
        pix = (size - 1 - xy[ok, 1]) * size + xy[ok, 0]
        dep, own = depth[ok], owner[ok]
        np.minimum.at(depth_buf, pix, dep)
        win = dep <= depth_buf[pix]
        idx_buf[pix[win]] = own[win]
    hit = idx_buf >= 0
    rgb = np.asarray(color)[None, :] * shade[idx_buf[hit]][:, None]
    img.reshape(-1, 3)[hit] = np.clip(255 * rgb, 0, 255).astype(np.uint8)
    return img


def save_mesh_preview(
    vertices: np.ndarray, faces: np.ndarray, path: str | os.PathLike[str], **kwargs: object
) -> Path:
    """Writes :func:`render_mesh_preview` as a PNG (temporary file renamed into place)."""
    from PIL import Image

    p = Path(path)
    img = render_mesh_preview(vertices, faces, **kwargs)  # type: ignore[arg-type]
    return _write_atomic(p, lambda f: Image.fromarray(img).save(f, format="PNG"))


def gif_frame(image: np.ndarray, background: Sequence[float] = (0.0, 0.0, 0.0)) -> Any:
    """One ``(h, w, 3|4)`` uint8 frame as a 256-colour PIL image for an animated GIF: RGBA is
    composited over the opaque ``background`` (r, g, b in 0..1) first, since GIF has no partial
    transparency. One byte per pixel, so an animation's frames can be kept until it is saved."""
    from PIL import Image

    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.dtype != np.uint8:
        raise ValueError(f"expected an (h, w, 3|4) uint8 image, got {arr.dtype} {arr.shape}")
    rgb = arr[..., :3].astype(np.float32)
    if arr.shape[2] == 4:
        alpha = arr[..., 3:].astype(np.float32) / 255.0
        bg = np.asarray(background[:3], dtype=np.float32) * 255.0
        rgb = rgb * alpha + bg * (1.0 - alpha)
    frame = Image.fromarray(np.clip(rgb + 0.5, 0, 255).astype(np.uint8), mode="RGB")
    return frame.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)


def save_animation(frames: Sequence[Any], path: str | os.PathLike[str], *, fps: float) -> Path:
    """Writes frames from :func:`gif_frame` as an animated GIF that loops forever, ``fps``
    frames per second, via a temporary file renamed into place."""
    p = Path(path)
    if p.suffix.lower() != ".gif":
        raise ValueError(f"{p}: an animation must end in .gif")
    if not frames:
        raise ValueError("an animation needs at least one frame")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    # GIF delays are whole hundredths of a second.
    delay_ms = max(20, round(100.0 / fps) * 10)

    def write(f: BinaryIO) -> None:
        frames[0].save(
            f,
            format="GIF",
            save_all=True,
            append_images=list(frames[1:]),
            duration=delay_ms,
            loop=0,
            disposal=1,
        )

    return _write_atomic(p, write)


def save_image(image: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Writes an ``(h, w, 3|4)`` uint8 image (or float in 0..1) as PNG, row 0 at the top, via a
    temporary file renamed into place; ``.npy`` keeps the raw array."""
    from PIL import Image

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".png", ".npy"):
        raise ValueError(f"{p}: output must end in .png or .npy")
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise ValueError(f"expected an (h, w, 3|4) image, got shape {arr.shape}")
    if suffix == ".png" and arr.dtype != np.uint8:
        arr = (np.clip(arr, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def write(f: BinaryIO) -> None:
        if suffix == ".npy":
            np.save(f, arr)
        else:
            mode = "RGBA" if arr.shape[2] == 4 else "RGB"
            Image.fromarray(arr, mode=mode).save(f, format="PNG")

    return _write_atomic(p, write)
