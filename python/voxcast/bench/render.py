"""Volume-rendering benchmark: voxcast's CPU ray caster against VTK's
``vtkFixedPointVolumeRayCastMapper``, side by side in one run, in the spirit of Kim (2008),
Table 5.2 and Figs 5.9-5.14.

    python -m voxcast.bench.render [--json PATH] [--plots DIR] [--summary PATH] [--quick]
        [--datasets brain,foot,aneurism,engine,fuel] [--views 24] [--elevation 20]
        [--size 512] [--sizes 256,512,1024] [--volume-sizes 64,128,256,512]
        [--scaling-views 8] [--threads 2] [--repeats 1] [--no-vtk]

Data sets (in memory, uint8): the real MRI brain (mricron-data ``ch2better``, 316x370x301 at
0.5 mm; skipped when absent) and the generated analogues of Table 5.1 of
:mod:`voxcast.datasets` -- ``foot`` (small empty space, moderately opaque interior),
``aneurism`` (moderate empty space, thin opaque vessels), ``engine`` (small empty space,
small opaque interior) and ``fuel`` (large empty space, small opaque interior).  Each has one
transfer function (:data:`TRANSFER_FUNCTIONS`, value points in data units, opacity per unit
world length), used identically by both renderers.

Views: a full turn, ``--views`` azimuths evenly spaced from 0 (24: 0, 15, ..., 345 degrees) at
one elevation (20 degrees), perspective, 30 degree vertical field of view, the volume's
bounding sphere filling the image height (:func:`orbit_pose`, the camera model of
``voxcast.Camera.orbit``, applied to VTK's camera exactly).

voxcast renders through one :class:`voxcast.Renderer` per volume (prepared once, as VTK's
mapper keeps its own structures; the preparation time and one one-shot :func:`voxcast.render`
are reported too).  First, a calibration: the issue's VTK workload (Marschner-Lobb 256^3,
opacity ramp 0 -> 0.2 over 100-255, 512^2, 2 threads; 87 ms per frame on a quiet machine),
both renderers, to tell how busy the shared machine is.  Then per data set, at the main image
size (512^2; sample distance ``min(spacing)`` for both renderers, i.e. sampling rate 1):

* voxcast's reference mode (``accel=False``: no skipping, no early termination, no
  approximation) at rate 1 and at 4x the rate (the image-quality ground truth);
* VTK and voxcast (accelerated defaults) interleaved view by view, one warm-up render each
  first, so that the machine's noise hits both alike; voxcast's stage times and counters
  (:class:`voxcast.RenderStats`) per view; VTK's image read back (outside the timing);
* the variants (:data:`VARIANTS`) without approximation, without refining, with hash
  refining and without early termination (``early_termination=1``), each against both
  references;
* thread scaling: 1 thread and ``--threads`` (default 2) alternating view by view, each view the
  median of ``SCALING_REPEATS`` frames, voxcast and VTK;
* screen-size scaling (``--sizes``) on ``--scaling-views`` of the views (a subset of the
  full turn), both renderers.

Then volume-size scaling: :func:`voxcast.datasets.foot` at ``--volume-sizes`` (512^3 only
without ``--quick``), both renderers.  Times are wall-clock seconds around
``Renderer.render()`` / ``vtkRenderWindow.Render()``, medians over the views.  A camera
check compares the silhouettes of VTK's images and the reference's (IoU, centroid shift,
best integer shift).  PSNR is computed on the RGB images
composited over black, peak 255 ("pooled": from the mean squared error over all views).

Targets, per data set: (1) >= 4x faster than VTK (ratio of the medians over the same views)
at a PSNR >= 40 dB against the reference mode at 4x the sampling rate; (2) accelerated vs
reference mode at the same rate PSNR >= 50 dB; (3) frame time <= 1.1x stage-2 busy time
(traversal hidden; median over views of ``frame_secs / stage2_busy_secs``); (4) 2-thread
speed-up >= 1.8x (threads=1 vs threads=2, same views).  A markdown summary (``README.md`` by
the JSON report unless ``--summary``), plots and a contact sheet of the rendered views
(voxcast and VTK side by side) complete the report.  ``--quick`` (tiny volumes, 64^2 images,
4 views) runs in seconds, for smoke tests; the full run takes 6–7 minutes here (2 vCPUs).
The datasets' rows render in-memory arrays; the out-of-core rows read a store through the
brick pool (full and half resolution, component and zorder layouts).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import math
import os
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import common

#: Reference images are rendered at this multiple of the sampling rate (target 1).
REF_RATE_FACTOR = 4.0
ELEVATION_DEG = 20.0
FOV_DEG = 30.0
SHEET_VIEWS = 4  # views per data set on the contact sheet
SILHOUETTE_LEVEL = 6  # an over-black RGB pixel is "covered" when a channel exceeds this

#: Target thresholds.
TARGET_SPEEDUP_VS_VTK = 4.0
TARGET_PSNR_VS_REF4 = 40.0
TARGET_PSNR_VS_REF1 = 50.0
TARGET_FRAME_OVER_STAGE2 = 1.1
TARGET_THREAD_SPEEDUP = 1.8

#: One transfer function per data set: value points in data units; opacity per unit world
#: length (VTK: ScalarOpacityUnitDistance 1); colours RGB in [0, 1].  Both renderers get the
#: same points, piecewise linear in between, clamped outside.
TRANSFER_FUNCTIONS: dict[str, dict[str, Any]] = {
    "brain": {
        "opacity": [
            (0, 0.0),
            (50, 0.0),
            (70, 0.01),
            (90, 0.02),
            (105, 0.08),
            (120, 0.3),
            (130, 0.5),
            (255, 0.5),
        ],
        "color": [
            (0, (0.0, 0.0, 0.0)),
            (60, (0.6, 0.3, 0.25)),
            (85, (0.9, 0.6, 0.5)),
            (110, (1.0, 0.95, 0.85)),
            (255, (1.0, 1.0, 1.0)),
        ],
        "interior": "translucent",
        "why": (
            "grey matter (70-90) faint (0.01-0.02 per mm), white matter (105-130) becoming "
            "opaque (0.08-0.5 per mm): a translucent cortex over an opaque white-matter core; "
            "background 0 empty"
        ),
    },
    "foot": {
        "opacity": [
            (0, 0.0),
            (30, 0.0),
            (70, 0.004),
            (95, 0.008),
            (140, 0.02),
            (170, 0.15),
            (210, 0.4),
            (255, 0.7),
        ],
        "color": [
            (0, (0.0, 0.0, 0.0)),
            (70, (0.8, 0.5, 0.4)),
            (100, (0.9, 0.65, 0.55)),
            (170, (0.95, 0.9, 0.8)),
            (255, (1.0, 1.0, 1.0)),
        ],
        "interior": "moderately opaque",
        "why": (
            "soft tissue (75-93) translucent (0.004-0.008 per voxel: about half the light "
            "crosses the foot), bone (170-245) opaque (0.15-0.7 per voxel); background noise "
            "(< 8) empty"
        ),
    },
    "aneurism": {
        "opacity": [
            (0, 0.0),
            (20, 0.0),
            (40, 0.005),
            (60, 0.01),
            (120, 0.05),
            (160, 0.4),
            (200, 0.9),
            (255, 0.95),
        ],
        "color": [
            (0, (0.0, 0.0, 0.0)),
            (40, (0.6, 0.2, 0.15)),
            (160, (0.95, 0.6, 0.45)),
            (255, (1.0, 0.9, 0.8)),
        ],
        "interior": "opaque (thin vessels)",
        "why": (
            "vessel lumen (200-250) opaque, its blurred halo (20-60) a faint translucent "
            "sheath; background noise (< 8) empty"
        ),
    },
    "engine": {
        "opacity": [
            (0, 0.0),
            (30, 0.0),
            (90, 0.0),
            (110, 0.003),
            (130, 0.006),
            (200, 0.05),
            (235, 0.6),
            (255, 0.9),
        ],
        "color": [
            (0, (0.0, 0.0, 0.0)),
            (110, (0.55, 0.65, 0.85)),
            (200, (0.8, 0.8, 0.8)),
            (255, (1.0, 0.9, 0.6)),
        ],
        "interior": "small opaque part",
        "why": (
            "aluminium (112-128) translucent (0.003-0.006 per voxel), the thin steel liners "
            "and bearings (239-251) opaque; background noise (< 6) empty"
        ),
    },
    "fuel": {
        "opacity": [
            (0, 0.0),
            (15, 0.0),
            (40, 0.01),
            (100, 0.03),
            (170, 0.3),
            (220, 0.8),
            (255, 0.9),
        ],
        "color": [
            (0, (0.0, 0.0, 0.0)),
            (15, (0.2, 0.3, 1.0)),
            (100, (0.2, 0.9, 0.6)),
            (170, (1.0, 0.9, 0.2)),
            (255, (1.0, 0.3, 0.1)),
        ],
        "interior": "small opaque core",
        "why": (
            "plume periphery (15-100) translucent, the dense core near the nozzle (> 170) "
            "opaque; everything else exactly 0, empty"
        ),
    },
}

#: Variants of the accelerated defaults (each compared with both references).
VARIANTS: dict[str, dict[str, Any]] = {
    "no_approximation": {"approximation": False},
    "no_refining": {"refining": False},
    "refining_hash": {"refining": "hash"},
    "no_early_termination": {"early_termination": 1.0},
}
#: The accelerated defaults, passed explicitly.
ACCEL_DEFAULTS: dict[str, Any] = {
    "accel": True,
    "approximation": True,
    "refining": True,
    "early_termination": 0.99,
}
REFERENCE: dict[str, Any] = {"accel": False}
#: Frames per view (median) in the thread-scaling runs.
SCALING_REPEATS = 3
#: Timings per view in the main VTK comparison (each renderer's median per view; the two
#: alternate view by view): single timings on this shared machine moved the ratio by ±10 %.
MAIN_REPEATS = 3


def main_repeats(repeats: int) -> int:
    """Timings per view in the main VTK comparison for a run of ``repeats`` per view."""
    return max(MAIN_REPEATS, repeats)


#: The issue's VTK reference workload, measured first in every run to tell how busy the
#: machine is: Marschner-Lobb 256^3 uint8, opacity ramp 0 -> 0.2 over values 100-255, white,
#: 512^2, 2 threads, sample distance 1; 87 ms per frame over a full turn when it was measured.
CALIBRATION_TF: dict[str, Any] = {
    "opacity": [(0, 0.0), (100, 0.0), (255, 0.2)],
    "color": [(0, (1.0, 1.0, 1.0)), (255, (1.0, 1.0, 1.0))],
}
CALIBRATION_VTK_MS = 87.0


def _log(msg: str) -> None:
    print(msg, flush=True)


# --------------------------------------------------------------------------------------------
# data sets
# --------------------------------------------------------------------------------------------


def _brain(stride: int) -> tuple[np.ndarray, tuple[float, ...]]:
    from voxcast import datasets

    src = datasets.mri_brain("ch2better")
    assert src.spacing is not None  # a NIfTI source always has its zooms' spacing
    spacing = tuple(float(s) * stride for s in src.spacing)
    src.close()
    vol = datasets.mri_brain_array("ch2better")
    if stride > 1:
        vol = np.ascontiguousarray(vol[::stride, ::stride, ::stride])
    return vol, spacing


def dataset_specs(quick: bool) -> dict[str, dict[str, Any]]:
    """name -> {make: () -> (volume, spacing), stands_for, empty_space, interior}."""
    from voxcast import datasets

    unit = (1.0, 1.0, 1.0)
    return {
        "brain": {
            "make": lambda: _brain(5 if quick else 1),
            "source": "mricron-data ch2better.nii.gz" + (" (every 5th voxel)" if quick else ""),
            "stands_for": "real MRI (Colin27 T1)",
            "empty_space": "moderate",
        },
        "foot": {
            "make": lambda: (datasets.foot(48 if quick else 256), unit),
            "source": f"voxcast.datasets.foot({48 if quick else 256})",
            "stands_for": "foot (Table 5.1)",
            "empty_space": "small",
        },
        "aneurism": {
            "make": lambda: (datasets.aneurism(48 if quick else 256), unit),
            "source": f"voxcast.datasets.aneurism({48 if quick else 256})",
            "stands_for": "aneurism (Table 5.1)",
            "empty_space": "moderate",
        },
        "engine": {
            "make": lambda: (datasets.engine((32, 64, 64) if quick else (128, 256, 256)), unit),
            "source": f"voxcast.datasets.engine({(32, 64, 64) if quick else (128, 256, 256)})",
            "stands_for": "engine (Table 5.1)",
            "empty_space": "small",
        },
        "fuel": {
            "make": lambda: (datasets.fuel(64 if quick else 256), unit),
            "source": f"voxcast.datasets.fuel({64 if quick else 256})",
            "stands_for": "fuel (Table 5.1)",
            "empty_space": "large",
        },
    }


def _empty_threshold(tf: dict[str, Any]) -> float:
    """The largest value below which the transfer function's opacity is zero."""
    pts = sorted(tf["opacity"])
    thr = pts[0][0]
    for v, a in pts:
        if a > 0.0:
            break
        thr = v
    return float(thr)


def empty_fractions(vol: np.ndarray, threshold: float, block: int = 8) -> dict[str, float]:
    """Fraction of voxels with value <= ``threshold`` (invisible under the transfer function)
    and of ``block``^3 blocks whose maximum is (what a min-max skipping structure can skip)."""
    zs, ys, xs = (max(1, s // block) * block if s >= block else s for s in vol.shape)
    sub = vol[:zs, :ys, :xs]
    b = [min(block, s) for s in sub.shape]
    mx = sub.reshape(zs // b[0], b[0], ys // b[1], b[1], xs // b[2], b[2]).max(axis=(1, 3, 5))
    return {
        "voxels": float(np.mean(vol <= threshold)),
        f"blocks{block}": float(np.mean(mx <= threshold)),
    }


# --------------------------------------------------------------------------------------------
# camera model (identical to voxcast.Camera.orbit) and images
# --------------------------------------------------------------------------------------------


def make_views(count: int, elevation: float = ELEVATION_DEG) -> list[dict[str, float]]:
    """``count`` views of a full turn: azimuths ``360 i / count`` at one elevation."""
    return [
        {"azimuth": round(360.0 * i / count, 6), "elevation": float(elevation)}
        for i in range(count)
    ]


def orbit_pose(
    shape: Sequence[int],
    spacing: Sequence[float] | None = None,
    *,
    azimuth: float = 0.0,
    elevation: float = 0.0,
    zoom: float = 1.0,
    projection: str = "perspective",
    fov_deg: float = FOV_DEG,
) -> dict[str, Any]:
    """The camera of ``voxcast.Camera.orbit`` in world ``(x, y, z)`` coordinates.

    World = ``(ix sx, iy sy, iz sz)`` with ``x`` the last NumPy axis (``spacing`` in NumPy
    order). Centre = the middle of the sample domain ``[0, n - 1]``; radius = half the box
    diagonal; eye direction ``(sin az cos el, -cos az cos el, sin el)``, up
    ``(-sin az sin el, cos az sin el, cos el)``; perspective distance ``radius / sin(fov / 2)
    / zoom``; orthographic distance ``3 radius`` and view height ``2 radius / zoom``.
    """
    nz, ny, nx = (int(n) for n in shape[-3:])
    sz, sy, sx = (float(s) for s in (spacing or (1.0, 1.0, 1.0))[-3:])
    ext = np.array([(nx - 1) * sx, (ny - 1) * sy, (nz - 1) * sz], dtype=np.float64)
    center = ext / 2.0
    radius = float(np.linalg.norm(ext)) / 2.0
    az, el = math.radians(azimuth), math.radians(elevation)
    e = np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
    up = np.array([-math.sin(az) * math.sin(el), math.cos(az) * math.sin(el), math.cos(el)])
    if projection == "perspective":
        dist = radius / math.sin(math.radians(fov_deg) / 2.0) / zoom
    elif projection == "orthographic":
        dist = 3.0 * radius
    else:
        raise ValueError(f"unknown projection {projection!r}")
    return {
        "eye": center + dist * e,
        "center": center,
        "up": up,
        "forward": -e,
        "radius": radius,
        "distance": dist,
        "projection": projection,
        "fov_deg": float(fov_deg),
        "height": 2.0 * radius / zoom,
    }


def over_black(img: np.ndarray, premultiplied: bool = True) -> np.ndarray:
    """RGB float64 in [0, 255] of an ``(h, w, 3|4)`` image composited over black (a straight,
    not premultiplied, RGBA image is multiplied by its alpha first)."""
    a = np.asarray(img)
    scale = 255.0 if a.dtype.kind == "f" else 1.0
    rgb = a[..., :3].astype(np.float64) * scale
    if a.shape[-1] == 4 and not premultiplied:
        rgb *= a[..., 3:4].astype(np.float64) * (scale / 255.0)
    return rgb


def looks_premultiplied(images: Sequence[np.ndarray]) -> bool:
    """True unless some pixel's colour exceeds its alpha (impossible when premultiplied)."""
    for img in images:
        a = np.asarray(img)
        if a.shape[-1] != 4:
            continue
        if a.dtype.kind == "f":
            if np.any(a[..., :3] > a[..., 3:4] + 2.0 / 255.0):
                return False
        elif np.any(a[..., :3].astype(np.int16) > a[..., 3:4].astype(np.int16) + 2):
            return False
    return True


PSNR_CAP = 100.0  # reported for identical images


def mse(a: np.ndarray, b: np.ndarray) -> float:
    """Mean squared error of two over-black RGB images (values 0..255)."""
    if a.shape != b.shape:
        raise ValueError(f"image shapes differ: {a.shape} vs {b.shape}")
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return float(np.mean(d * d))


def psnr_from_mse(m: float | None) -> float | None:
    if m is None or not math.isfinite(m):
        return None
    if m <= 0.0:
        return PSNR_CAP
    return min(PSNR_CAP, 10.0 * math.log10(255.0 * 255.0 / m))


def psnr(a: np.ndarray, b: np.ndarray) -> float | None:
    """PSNR (dB, peak 255) of two over-black RGB images; :data:`PSNR_CAP` when identical."""
    return psnr_from_mse(mse(a, b))


def _psnr_summary(mses: Sequence[float | None]) -> dict[str, Any]:
    vals = [m for m in mses if m is not None]
    if not vals:
        return {"pooled": None, "min": None, "median": None, "per_view": []}
    per = [psnr_from_mse(m) for m in vals]
    return {
        "pooled": psnr_from_mse(float(np.mean(vals))),
        "min": min(p for p in per if p is not None),
        "median": common.median(per),
        "per_view": per,
    }


def silhouette(rgb: np.ndarray, level: float = SILHOUETTE_LEVEL) -> np.ndarray:
    return np.asarray(rgb).max(axis=-1) > level


def _iou(ma: np.ndarray, mb: np.ndarray) -> float | None:
    union = int(np.count_nonzero(ma | mb))
    return None if union == 0 else np.count_nonzero(ma & mb) / union


def silhouette_match(a: np.ndarray, b: np.ndarray, search: int = 0) -> dict[str, Any]:
    """How well two cameras line up: intersection over union of two images' covered pixels,
    the distance (pixels) between their centroids and, with ``search`` > 0, the integer shift
    ``(down, right)`` of ``b`` within ``+-search`` pixels that maximises the IoU (``[0, 0]``
    when the images are aligned)."""
    ma, mb = silhouette(a), silhouette(b)
    iou = _iou(ma, mb)
    out: dict[str, Any] = {"iou": None if iou is None else float(iou), "centroid_shift_px": None}
    if ma.any() and mb.any():
        ca = np.argwhere(ma).mean(axis=0)
        cb = np.argwhere(mb).mean(axis=0)
        out["centroid_shift_px"] = float(np.linalg.norm(ca - cb))
    if search > 0 and iou is not None:
        best, best_iou = (0, 0), iou
        for dy in range(-search, search + 1):
            for dx in range(-search, search + 1):
                v = _iou(ma, np.roll(mb, (dy, dx), axis=(0, 1)))
                if v is not None and v > best_iou + 1e-12:
                    best, best_iou = (dy, dx), v
        out["best_shift_px"] = list(best)
        out["best_shift_iou"] = float(best_iou)
    return out


# --------------------------------------------------------------------------------------------
# renderers
# --------------------------------------------------------------------------------------------

STATS_FIELDS = (
    "frame_secs",
    "stage1_busy_secs",
    "stage2_busy_secs",
    "overlap_secs",
    "num_samples",
    "num_rays",
    "k",
    "num_tiles",
    "threads",
    "kernel",
)


def stats_dict(stats: Any) -> dict[str, Any]:
    """A :class:`voxcast.RenderStats` (or any object with those attributes) as a dict."""
    if stats is None:
        return {}
    if isinstance(stats, dict):
        return dict(stats)
    if dataclasses.is_dataclass(stats) and not isinstance(stats, type):
        return dataclasses.asdict(stats)
    return {f: getattr(stats, f, None) for f in STATS_FIELDS}


class VoxcastBackend:
    """voxcast's renderer behind the interface the benchmark drives (tests pass an object with
    the same methods instead): a :class:`voxcast.Renderer` is prepared once per volume (its copy
    and min/max tree, like VTK's mapper keeps its own) and renders every frame; where there is
    no ``Renderer``, every frame is a one-shot :func:`voxcast.render`."""

    name = "voxcast"
    #: voxcast's images have straight (not premultiplied) alpha.
    premultiplied = False

    def __init__(self) -> None:
        import voxcast

        missing = [a for a in ("render", "Camera", "TransferFunction") if not hasattr(voxcast, a)]
        if missing:
            raise RuntimeError(
                f"voxcast has no {', '.join(missing)} (is the renderer built? run `maturin "
                "develop`)"
            )
        self._vx = voxcast
        self._renderer = getattr(voxcast, "Renderer", None)

    def describe(self) -> dict[str, Any]:
        kernels = None
        with contextlib.suppress(Exception):  # the module (voxcast.render is the function)
            kernels = importlib.import_module("voxcast.rendering").kernels()
        return {
            "name": self.name,
            "frames_via": "voxcast.Renderer(...).render" if self._renderer else "voxcast.render",
            "kernels": kernels,
            "alpha": "straight",
        }

    def camera(self, shape: Sequence[int], spacing: Sequence[float], view: dict[str, Any]) -> Any:
        return self._vx.Camera.orbit(
            tuple(int(n) for n in shape),
            azimuth=float(view["azimuth"]),
            elevation=float(view["elevation"]),
            zoom=float(view.get("zoom", 1.0)),
            projection=view.get("projection", "perspective"),
            fov_deg=float(view.get("fov_deg", FOV_DEG)),
            spacing=tuple(float(s) for s in spacing),
        )

    def transfer_function(self, tf: dict[str, Any]) -> Any:
        return self._vx.TransferFunction(
            opacity=[(float(v), float(a)) for v, a in tf["opacity"]],
            color=[(float(v), tuple(float(c) for c in rgb)) for v, rgb in tf["color"]],
        )

    def prepare(self, vol: np.ndarray, spacing: Sequence[float]) -> Any:
        if self._renderer is None:
            return vol
        return self._renderer(vol, spacing=tuple(float(s) for s in spacing))

    def render(
        self,
        prepared: Any,
        *,
        camera: Any,
        transfer_function: Any,
        size: tuple[int, int],
        spacing: Sequence[float],
        threads: int,
        **options: Any,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if isinstance(prepared, np.ndarray):
            return self.one_shot(
                prepared,
                camera=camera,
                transfer_function=transfer_function,
                size=size,
                spacing=spacing,
                threads=threads,
                **options,
            )
        img, stats = prepared.render(
            camera,
            transfer_function,
            size=size,
            threads=threads,
            return_stats=True,
            **options,
        )
        return img, stats_dict(stats)

    def one_shot(
        self,
        vol: np.ndarray,
        *,
        camera: Any,
        transfer_function: Any,
        size: tuple[int, int],
        spacing: Sequence[float],
        threads: int,
        **options: Any,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """One frame through :func:`voxcast.render` (prepares the volume again)."""
        img, stats = self._vx.render(
            vol,
            camera=camera,
            transfer_function=transfer_function,
            size=size,
            spacing=tuple(float(s) for s in spacing),
            threads=threads,
            return_stats=True,
            **options,
        )
        return img, stats_dict(stats)


class VtkFixedPoint:
    """VTK's ``vtkFixedPointVolumeRayCastMapper`` in an offscreen window (EGL when there is no
    X display), set up like the benchmark asks: linear interpolation, no shading, opacity
    unit distance 1, fixed sample distances, image sample distance 1."""

    def __init__(self) -> None:
        import vtkmodules.vtkRenderingOpenGL2
        import vtkmodules.vtkRenderingVolumeOpenGL2  # noqa: F401
        from vtkmodules.vtkCommonCore import vtkObject, vtkVersion
        from vtkmodules.vtkCommonDataModel import vtkImageData, vtkPiecewiseFunction
        from vtkmodules.vtkRenderingCore import (
            vtkColorTransferFunction,
            vtkRenderer,
            vtkRenderWindow,
            vtkVolume,
            vtkVolumeProperty,
            vtkWindowToImageFilter,
        )
        from vtkmodules.vtkRenderingVolume import vtkFixedPointVolumeRayCastMapper

        self.version = vtkVersion.GetVTKVersion()
        self._vtkImageData = vtkImageData
        self._vtkPiecewiseFunction = vtkPiecewiseFunction
        self._vtkColorTransferFunction = vtkColorTransferFunction
        window: vtkRenderWindow | None = None
        if not os.environ.get("DISPLAY"):
            try:
                from vtkmodules.vtkRenderingOpenGL2 import vtkEGLRenderWindow

                window = vtkEGLRenderWindow()
            except ImportError:
                window = None
        if window is None:
            vtkObject.GlobalWarningDisplayOff()  # the X probe's "bad X server" warning
            window = vtkRenderWindow()
        window.SetOffScreenRendering(1)
        window.SetMultiSamples(0)
        self.window = window
        self.window_class = window.GetClassName()
        self.renderer = vtkRenderer()
        self.renderer.SetBackground(0.0, 0.0, 0.0)
        window.AddRenderer(self.renderer)
        self.mapper = vtkFixedPointVolumeRayCastMapper()
        self.mapper.AutoAdjustSampleDistancesOff()
        self.mapper.SetImageSampleDistance(1.0)
        self.mapper.LockSampleDistanceToInputSpacingOff()
        self.prop = vtkVolumeProperty()
        self.prop.SetInterpolationTypeToLinear()
        self.prop.ShadeOff()
        self.prop.SetScalarOpacityUnitDistance(1.0)
        self.volume = vtkVolume()
        self.volume.SetMapper(self.mapper)
        self.volume.SetProperty(self.prop)
        self.renderer.AddVolume(self.volume)
        self.grabber = vtkWindowToImageFilter()
        self.grabber.SetInput(window)
        self.grabber.SetInputBufferTypeToRGB()
        self.grabber.ReadFrontBufferOff()
        self.grabber.ShouldRerenderOff()
        self._array: np.ndarray | None = None
        self.size = (0, 0)
        self.threads = 1
        self.step = 1.0

    def describe(self) -> dict[str, Any]:
        return {
            "name": "vtkFixedPointVolumeRayCastMapper",
            "vtk_version": self.version,
            "window": self.window_class,
            "interpolation": "linear",
            "shade": False,
            "scalar_opacity_unit_distance": 1.0,
            "image_sample_distance": 1.0,
            "auto_adjust_sample_distances": False,
        }

    def set_volume(self, vol: np.ndarray, spacing: Sequence[float]) -> None:
        from vtkmodules.util.numpy_support import numpy_to_vtk

        arr = np.ascontiguousarray(vol)
        img = self._vtkImageData()
        img.SetDimensions(arr.shape[2], arr.shape[1], arr.shape[0])
        sz, sy, sx = (float(s) for s in spacing)
        img.SetSpacing(sx, sy, sz)
        img.SetOrigin(0.0, 0.0, 0.0)
        img.GetPointData().SetScalars(numpy_to_vtk(arr.ravel(), deep=False))
        self._array = arr  # numpy_to_vtk(deep=False) borrows the memory
        self.mapper.SetInputData(img)

    def set_shading(self, on: bool) -> None:
        """Gradient shading with VTK's defaults (ambient 0.1, diffuse 0.7, specular 0.2, power
        10: voxcast's defaults too); the mapper's normals are its own (encoded, per voxel)."""
        if on:
            self.prop.ShadeOn()
        else:
            self.prop.ShadeOff()

    def set_transfer_function(self, tf: dict[str, Any]) -> None:
        op = self._vtkPiecewiseFunction()
        for v, a in tf["opacity"]:
            op.AddPoint(float(v), float(a))
        ct = self._vtkColorTransferFunction()
        for v, (r, g, b) in tf["color"]:
            ct.AddRGBPoint(float(v), float(r), float(g), float(b))
        self.prop.SetScalarOpacity(op)
        self.prop.SetColor(ct)

    def configure(self, size: tuple[int, int], step: float, threads: int) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.window.SetSize(*self.size)
        self.step = float(step)
        self.mapper.SetSampleDistance(self.step)
        self.mapper.SetInteractiveSampleDistance(self.step)
        self.threads = int(threads)
        self.mapper.SetNumberOfThreads(self.threads)

    def set_view(self, pose: dict[str, Any]) -> None:
        cam = self.renderer.GetActiveCamera()
        cam.SetFocalPoint(*(float(c) for c in pose["center"]))
        cam.SetPosition(*(float(c) for c in pose["eye"]))
        cam.SetViewUp(*(float(c) for c in pose["up"]))
        if pose["projection"] == "orthographic":
            cam.ParallelProjectionOn()
            cam.SetParallelScale(pose["height"] / 2.0)
        else:
            cam.ParallelProjectionOff()
            cam.SetViewAngle(pose["fov_deg"])
        self.renderer.ResetCameraClippingRange()

    def render(self) -> float:
        t0 = time.perf_counter()
        self.window.Render()
        return time.perf_counter() - t0

    def image(self) -> np.ndarray:
        """The last frame as ``(h, w, 3)`` uint8, top row first."""
        from vtkmodules.util.numpy_support import vtk_to_numpy

        self.grabber.Modified()
        self.grabber.Update()
        out = self.grabber.GetOutput()
        w, h, _ = out.GetDimensions()
        a = vtk_to_numpy(out.GetPointData().GetScalars()).reshape(h, w, -1)
        return np.ascontiguousarray(a[::-1, :, :3])

    def close(self) -> None:
        self.renderer.RemoveAllViewProps()
        self._array = None
        self.window.Finalize()


def _open_vtk() -> tuple[VtkFixedPoint | None, str | None]:
    try:
        vtk = VtkFixedPoint()
        # one tiny render proves the offscreen context works here
        vtk.set_volume(np.zeros((2, 2, 2), dtype=np.uint8), (1.0, 1.0, 1.0))
        vtk.set_transfer_function({"opacity": [(0, 0.0), (255, 1.0)], "color": [(0, (1, 1, 1))]})
        vtk.configure((8, 8), 1.0, 1)
        vtk.set_view(orbit_pose((2, 2, 2)))
        vtk.render()
        vtk.image()
        return vtk, None
    except Exception as exc:  # ImportError, no EGL/GL context, ...
        return None, f"{type(exc).__name__}: {exc}"


# --------------------------------------------------------------------------------------------
# measurement
# --------------------------------------------------------------------------------------------


class _Case:
    """One data set loaded into both renderers: volume, spacing, transfer function."""

    def __init__(
        self,
        backend: Any,
        vtk: VtkFixedPoint | None,
        vol: np.ndarray,
        spacing: Sequence[float],
        tf_spec: dict[str, Any],
        *,
        threads: int,
        repeats: int = 1,
    ) -> None:
        self.backend = backend
        self.vtk = vtk
        self.vol = vol
        self.spacing = tuple(float(s) for s in spacing)
        self.tf_spec = tf_spec
        self.tf = backend.transfer_function(tf_spec)
        self.threads = threads
        self.step = min(self.spacing)
        self.premultiplied = getattr(backend, "premultiplied", None)
        self.repeats = max(1, int(repeats))
        self._cameras: dict[tuple, Any] = {}
        t0 = time.perf_counter()
        prepare = getattr(backend, "prepare", None)
        self.prepared = prepare(vol, self.spacing) if prepare else vol
        self.prepare_secs = time.perf_counter() - t0
        if vtk is not None:
            vtk.set_volume(vol, self.spacing)
            vtk.set_transfer_function(tf_spec)

    def camera(self, view: dict[str, Any]) -> Any:
        key = tuple(sorted(view.items()))
        if key not in self._cameras:
            self._cameras[key] = self.backend.camera(self.vol.shape, self.spacing, view)
        return self._cameras[key]

    def vox(
        self,
        view: dict[str, Any],
        size: tuple[int, int],
        *,
        repeats: int | None = None,
        **options: Any,
    ) -> tuple[float, np.ndarray, dict[str, Any]]:
        """(median seconds over repeats, over-black RGB, stats of the median run)."""
        opts = dict(options)
        threads = int(opts.pop("threads", self.threads))
        cam = self.camera(view)
        secs = []
        img: Any = None
        st: dict[str, Any] = {}
        runs: list[tuple[float, dict[str, Any]]] = []
        for _ in range(self.repeats if repeats is None else max(1, int(repeats))):
            t0 = time.perf_counter()
            img, st = self.backend.render(
                self.prepared,
                camera=cam,
                transfer_function=self.tf,
                size=size,
                spacing=self.spacing,
                threads=threads,
                **opts,
            )
            secs.append(time.perf_counter() - t0)
            runs.append((secs[-1], st))
        # The stats of the run whose time is the median, so that stage times match the time.
        st = sorted(runs, key=lambda r: r[0])[len(runs) // 2][1]
        img = np.asarray(img)
        if img.shape[:2] != (size[1], size[0]):
            raise ValueError(
                f"voxcast.render returned an image of shape {img.shape} for size {size} "
                f"(expected (h, w, 4) = ({size[1]}, {size[0]}, 4))"
            )
        if self.premultiplied is None:
            self.premultiplied = looks_premultiplied([img])
        med = common.median(secs)
        assert med is not None  # at least one run, and perf_counter differences are finite
        return float(med), over_black(img, self.premultiplied), st

    def one_shot(self, view: dict[str, Any], size: tuple[int, int], **options: Any) -> float | None:
        """Seconds of one frame through the backend's one-shot path (None if it has none)."""
        fn = getattr(self.backend, "one_shot", None)
        if fn is None:
            return None
        t0 = time.perf_counter()
        fn(
            self.vol,
            camera=self.camera(view),
            transfer_function=self.tf,
            size=size,
            spacing=self.spacing,
            threads=self.threads,
            **options,
        )
        return time.perf_counter() - t0

    def vtk_render(
        self,
        view: dict[str, Any],
        size: tuple[int, int],
        threads: int | None = None,
        *,
        grab: bool = False,
        repeats: int | None = None,
    ) -> tuple[float, np.ndarray | None]:
        """(median seconds over repeats of ``Render()``, the frame read back if ``grab``)."""
        assert self.vtk is not None
        t = self.threads if threads is None else threads
        if self.vtk.size != tuple(size) or self.vtk.threads != t or self.vtk.step != self.step:
            self.vtk.configure(size, self.step, t)
        self.vtk.set_view(self._pose(view))
        n = self.repeats if repeats is None else max(1, int(repeats))
        secs = [self.vtk.render() for _ in range(n)]
        img = self.vtk.image().astype(np.float64) if grab else None
        med = common.median(secs)
        assert med is not None  # n >= 1 renders, and perf_counter differences are finite
        return float(med), img

    def _pose(self, view: dict[str, Any]) -> dict[str, Any]:
        return orbit_pose(
            self.vol.shape,
            self.spacing,
            azimuth=view["azimuth"],
            elevation=view["elevation"],
            zoom=view.get("zoom", 1.0),
            projection=view.get("projection", "perspective"),
            fov_deg=view.get("fov_deg", FOV_DEG),
        )


def _run_views(
    case: _Case,
    views: Sequence[dict[str, Any]],
    size: tuple[int, int],
    options: dict[str, Any],
    *,
    refs: dict[str, list[np.ndarray]] | None = None,
    keep_all: bool = False,
) -> dict[str, Any]:
    """voxcast over ``views`` with ``options`` (one warm-up render first): seconds, stats and
    mean squared errors against each reference image set in ``refs``."""
    first, _, _ = case.vox(views[0], size, **options)
    secs: list[float] = []
    stats: list[dict[str, Any]] = []
    errs: dict[str, list[float]] = {k: [] for k in refs or {}}
    images: list[np.ndarray] = []
    for i, view in enumerate(views):
        s, img, st = case.vox(view, size, **options)
        secs.append(s)
        stats.append(st)
        for k, ref in (refs or {}).items():
            errs[k].append(mse(img, ref[i]))
        if keep_all:
            images.append(img)
    return {
        "options": options,
        "first_secs": first,
        "secs": secs,
        "median_secs": common.median(secs),
        "stats": stats,
        "mse": errs,
        "images": images,
    }


def _stat_medians(stats: Sequence[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    keys = {k for st in stats for k in st}
    for k in sorted(keys):
        vals = [st.get(k) for st in stats]
        nums = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if nums and len(nums) == len(vals):
            out[k] = common.median(nums)
        else:
            distinct = sorted({str(v) for v in vals})
            out[k] = distinct[0] if len(distinct) == 1 else distinct
    return out


def _frame_over_stage2(stats: Sequence[dict[str, Any]]) -> float | None:
    vals = []
    for st in stats:
        f, s2 = st.get("frame_secs"), st.get("stage2_busy_secs")
        r = common.ratio(f, s2)
        if r is not None:
            vals.append(r)
    return common.median(vals)


def _summary_run(run: dict[str, Any]) -> dict[str, Any]:
    out = {
        "options": run["options"],
        "first_secs": run["first_secs"],
        "secs": run["secs"],
        "median_secs": run["median_secs"],
        "stats_median": _stat_medians(run["stats"]),
    }
    for k, errs in run["mse"].items():
        out[f"psnr_vs_{k}"] = _psnr_summary(errs)
    return out


def bench_dataset(
    name: str,
    spec: dict[str, Any],
    backend: Any,
    vtk: VtkFixedPoint | None,
    *,
    views: Sequence[dict[str, Any]],
    size: int,
    sizes: Sequence[int],
    scaling_views: Sequence[int],
    threads: int,
    repeats: int,
    sheet_views: Sequence[int],
) -> tuple[dict[str, Any], dict[str, Any]]:
    """All measurements of one data set; returns (report entry, contact-sheet images)."""
    t_start = time.perf_counter()
    load_start = common.loadavg()
    t0 = time.perf_counter()
    vol, spacing = spec["make"]()
    gen_secs = time.perf_counter() - t0
    tf = TRANSFER_FUNCTIONS[name]
    thr = _empty_threshold(tf)
    entry: dict[str, Any] = {
        "source": spec["source"],
        "stands_for": spec["stands_for"],
        "empty_space": spec["empty_space"],
        "interior": tf["interior"],
        "shape": list(vol.shape),
        "dtype": vol.dtype.name,
        "spacing": list(spacing),
        "nbytes": int(vol.nbytes),
        "generate_secs": gen_secs,
        "value_range": [int(vol.min()), int(vol.max())],
        "transfer_function": {
            "opacity": [list(p) for p in tf["opacity"]],
            "color": [[v, list(c)] for v, c in tf["color"]],
            "why": tf["why"],
            "zero_opacity_up_to": thr,
        },
        "empty_fraction": empty_fractions(vol, thr),
        "views": list(views),
    }
    _log(
        f"== {name}: {vol.shape} {vol.dtype} spacing {spacing} (built in {gen_secs:.2f} s), "
        f"empty {entry['empty_fraction']}"
    )
    case = _Case(backend, vtk, vol, spacing, tf, threads=threads, repeats=repeats)
    wh = (size, size)
    entry["sample_distance"] = case.step
    entry["threads"] = threads
    entry["prepare_secs"] = case.prepare_secs

    # references: voxcast without acceleration, at the benchmark's rate and at 4x
    ref1 = _run_views(case, views, wh, dict(REFERENCE, sampling_rate=1.0), keep_all=True)
    _log(f"   reference x1: {ref1['median_secs'] * 1e3:.1f} ms/frame")
    ref4 = _run_views(
        case, views, wh, dict(REFERENCE, sampling_rate=REF_RATE_FACTOR), keep_all=True
    )
    _log(f"   reference x{REF_RATE_FACTOR:g}: {ref4['median_secs'] * 1e3:.1f} ms/frame")
    refs = {"ref4": ref4["images"], "ref1": ref1["images"]}

    # main comparison: VTK and voxcast (accelerated) interleaved view by view
    accel_opts: dict[str, Any] = {**ACCEL_DEFAULTS, "sampling_rate": 1.0}
    per_view: list[dict[str, Any]] = []
    sheet: dict[str, Any] = {"voxcast": {}, "vtk": {}, "views": {i: views[i] for i in sheet_views}}
    vtk_first = None
    if vtk is not None:
        vtk_first, _ = case.vtk_render(views[0], wh)
    vox_first, _, _ = case.vox(views[0], wh, **accel_opts)
    one_shot = case.one_shot(views[0], wh, **accel_opts)
    vox_secs, vtk_secs, stats = [], [], []
    err4, err1, vtk_err4 = [], [], []
    main_reps = main_repeats(case.repeats)
    for i, view in enumerate(views):
        row: dict[str, Any] = dict(view)
        if vtk is not None:
            vtk_s, vimg = case.vtk_render(view, wh, grab=True, repeats=main_reps)
            assert vimg is not None
            vtk_secs.append(vtk_s)
            row["vtk_secs"] = vtk_s
            m = mse(vimg, ref4["images"][i])
            vtk_err4.append(m)
            row["vtk_psnr_vs_ref4"] = psnr_from_mse(m)
            row["vtk_vs_ref4_silhouette"] = silhouette_match(vimg, ref4["images"][i], search=3)
            if i in sheet_views:
                sheet["vtk"][i] = vimg
        s, img, st = case.vox(view, wh, repeats=main_reps, **accel_opts)
        vox_secs.append(s)
        stats.append(st)
        e4, e1 = mse(img, ref4["images"][i]), mse(img, ref1["images"][i])
        err4.append(e4)
        err1.append(e1)
        row.update(
            voxcast_secs=s,
            psnr_vs_ref4=psnr_from_mse(e4),
            psnr_vs_ref1=psnr_from_mse(e1),
            stats=st,
        )
        if i in sheet_views:
            sheet["voxcast"][i] = img
        per_view.append(row)
    main: dict[str, Any] = {
        "size": list(wh),
        "repeats": main_reps,
        "voxcast": {
            "options": accel_opts,
            "first_secs": vox_first,
            "one_shot_secs": one_shot,
            "secs": vox_secs,
            "median_secs": common.median(vox_secs),
            "stats_median": _stat_medians(stats),
            "frame_over_stage2": _frame_over_stage2(stats),
            "psnr_vs_ref4": _psnr_summary(err4),
            "psnr_vs_ref1": _psnr_summary(err1),
        },
        "reference_x1": _summary_run(ref1),
        f"reference_x{REF_RATE_FACTOR:g}": _summary_run(ref4),
        "per_view": per_view,
    }
    main["reference_x1"]["psnr_vs_ref4"] = _psnr_summary(
        [mse(a, b) for a, b in zip(ref1["images"], ref4["images"], strict=True)]
    )
    if vtk is not None:
        sil = [r["vtk_vs_ref4_silhouette"] for r in per_view]
        main["vtk"] = {
            "threads": threads,
            "first_secs": vtk_first,
            "secs": vtk_secs,
            "median_secs": common.median(vtk_secs),
            "psnr_vs_ref4": _psnr_summary(vtk_err4),
            "silhouette_vs_ref4": {
                "iou_median": common.median(s["iou"] for s in sil),
                "iou_min": min((s["iou"] for s in sil if s["iou"] is not None), default=None),
                "centroid_shift_px_median": common.median(s["centroid_shift_px"] for s in sil),
                "centroid_shift_px_max": max(
                    (s["centroid_shift_px"] for s in sil if s["centroid_shift_px"] is not None),
                    default=None,
                ),
                "views_best_at_zero_shift": sum(s.get("best_shift_px") == [0, 0] for s in sil),
                "views": len(sil),
            },
        }
        main["vtk"]["silhouette_vs_ref4"]["lined_up"] = lined_up(main["vtk"]["silhouette_vs_ref4"])
        main["speedup_vs_vtk"] = common.speedup(
            main["vtk"]["median_secs"], main["voxcast"]["median_secs"]
        )
        main["speedup_vs_vtk_per_view_median"] = common.median(
            common.speedup(a, b) for a, b in zip(vtk_secs, vox_secs, strict=True)
        )
    main["speedup_vs_reference_x1"] = common.speedup(
        ref1["median_secs"], main["voxcast"]["median_secs"]
    )
    _log(
        f"   accelerated: {main['voxcast']['median_secs'] * 1e3:.1f} ms/frame"
        + (
            f", VTK {main['vtk']['median_secs'] * 1e3:.1f} ms/frame (x{main['speedup_vs_vtk']:.2f})"
            if vtk is not None
            else ""
        )
        + f", PSNR vs ref x{REF_RATE_FACTOR:g} {_fmt(main['voxcast']['psnr_vs_ref4']['pooled'], 1)}"
        f" dB, vs ref x1 {_fmt(main['voxcast']['psnr_vs_ref1']['pooled'], 1)} dB"
    )
    del ref1["images"]

    # variants
    variants: dict[str, Any] = {}
    for vname, vopts in VARIANTS.items():
        opts = dict(accel_opts, **vopts)
        try:
            run = _run_views(case, views, wh, opts, refs=refs)
        except Exception as exc:
            variants[vname] = {"options": opts, "error": f"{type(exc).__name__}: {exc}"}
            _log(f"   {vname}: failed ({exc})")
            continue
        variants[vname] = _summary_run(run)
        _log(
            f"   {vname}: {run['median_secs'] * 1e3:.1f} ms/frame, PSNR vs ref x"
            f"{REF_RATE_FACTOR:g} {_fmt(variants[vname]['psnr_vs_ref4']['pooled'], 1)} dB"
        )
    main["variants"] = variants
    del ref4["images"], refs

    # thread scaling 1 -> threads: both counts again, alternating view by view (a drift in the
    # machine's load then hits both alike), each view the median of SCALING_REPEATS frames: on
    # this shared 2-vCPU guest single frames of a short (10 ms) render came out bimodal, every
    # few frames as slow as one thread (fuel 1-thread 15 ms, 2-thread 8.5-10 or 13-17 ms)
    reps = max(SCALING_REPEATS, case.repeats)
    scaling: dict[str, Any] = {"threads": [1, threads], "repeats": reps}
    if threads > 1:
        counts = (1, threads)
        for t in counts:
            case.vox(views[0], wh, **dict(accel_opts, threads=t))  # warm-up
        vox_t: dict[int, list[float]] = {t: [] for t in counts}
        vox_st: dict[int, list[dict[str, Any]]] = {t: [] for t in counts}
        vtk_t: dict[int, list[float]] = {t: [] for t in counts}
        if vtk is not None:
            for t in counts:
                case.vtk_render(views[0], wh, threads=t)
        for view in views:
            for t in counts:
                s, _, st = case.vox(view, wh, repeats=reps, **dict(accel_opts, threads=t))
                vox_t[t].append(s)
                vox_st[t].append(st)
            if vtk is not None:
                for t in counts:
                    vtk_t[t].append(case.vtk_render(view, wh, threads=t, repeats=reps)[0])
        tools = {"voxcast": vox_t} if vtk is None else {"voxcast": vox_t, "vtk": vtk_t}
        for tool, secs in tools.items():
            m1, mt = common.median(secs[1]), common.median(secs[threads])
            scaling[tool] = {
                "secs_1": secs[1],
                f"secs_{threads}": secs[threads],
                "median_secs_1": m1,
                f"median_secs_{threads}": mt,
                "speedup": common.speedup(m1, mt),
                "speedup_per_view_median": common.median(
                    common.speedup(a, b) for a, b in zip(secs[1], secs[threads], strict=True)
                ),
            }
        scaling["voxcast"]["stats_median_1"] = _stat_medians(vox_st[1])
        scaling["voxcast"][f"stats_median_{threads}"] = _stat_medians(vox_st[threads])
        _log(
            f"   threads 1 -> {threads}: voxcast x{_fmt(scaling['voxcast']['speedup'], 2)}"
            + (f", VTK x{_fmt(scaling['vtk']['speedup'], 2)}" if "vtk" in scaling else "")
        )
    main["thread_scaling"] = scaling

    # screen-size scaling on a subset of the views
    sub = [views[i] for i in scaling_views]
    screen: dict[str, Any] = {"views": sub, "sizes": {}}
    for px in sizes:
        rec: dict[str, Any] = {"pixels": px * px}
        if px == size:
            rec["voxcast_median_secs"] = common.median(vox_secs[i] for i in scaling_views)
            if vtk is not None:
                rec["vtk_median_secs"] = common.median(vtk_secs[i] for i in scaling_views)
            rec["reused_main"] = True
        else:
            pw = (px, px)
            if vtk is not None:
                case.vtk_render(sub[0], pw)  # warm-up
            case.vox(sub[0], pw, **accel_opts)
            vs, ts = [], []
            for view in sub:
                if vtk is not None:
                    ts.append(case.vtk_render(view, pw)[0])
                vs.append(case.vox(view, pw, **accel_opts)[0])
            rec["voxcast_median_secs"] = common.median(vs)
            rec["voxcast_secs"] = vs
            if vtk is not None:
                rec["vtk_median_secs"] = common.median(ts)
                rec["vtk_secs"] = ts
        rec["speedup_vs_vtk"] = common.speedup(
            rec.get("vtk_median_secs"), rec["voxcast_median_secs"]
        )
        screen["sizes"][str(px)] = rec
    entry["screen_scaling"] = screen
    _log(
        "   screen sizes: "
        + ", ".join(
            f"{px}^2 {r['voxcast_median_secs'] * 1e3:.1f} ms"
            + (f" (VTK {r['vtk_median_secs'] * 1e3:.1f})" if "vtk_median_secs" in r else "")
            for px, r in screen["sizes"].items()
        )
    )
    entry["main"] = main
    entry["alpha"] = "premultiplied" if case.premultiplied else "straight"
    entry["targets"] = dataset_targets(entry)
    entry["runtime_secs"] = time.perf_counter() - t_start
    entry["load_average"] = {"start": load_start, "end": common.loadavg()}
    for t in entry["targets"]:
        _log(f"   [{_verdict(t)}] {t['target']}: {t['text']}")
    return entry, sheet


def bench_calibration(
    backend: Any,
    vtk: VtkFixedPoint | None,
    *,
    n: int,
    views: Sequence[dict[str, Any]],
    size: int,
    threads: int,
    repeats: int,
) -> dict[str, Any]:
    """The issue's reference workload (:data:`CALIBRATION_TF`): VTK and voxcast interleaved
    over ``views`` on Marschner-Lobb ``n^3`` uint8."""
    from voxcast import datasets

    vol = datasets.marschner_lobb_uint8(n)
    case = _Case(
        backend, vtk, vol, (1.0, 1.0, 1.0), CALIBRATION_TF, threads=threads, repeats=repeats
    )
    wh = (size, size)
    opts: dict[str, Any] = {**ACCEL_DEFAULTS, "sampling_rate": 1.0}
    if vtk is not None:
        case.vtk_render(views[0], wh)
    case.vox(views[0], wh, **opts)
    vs, ts = [], []
    for view in views:
        if vtk is not None:
            ts.append(case.vtk_render(view, wh)[0])
        vs.append(case.vox(view, wh, **opts)[0])
    out: dict[str, Any] = {
        "workload": f"marschner_lobb_uint8({n}), {size}x{size}, {threads} threads, "
        "opacity 0 -> 0.2 over 100..255, white, sample distance 1",
        "transfer_function": CALIBRATION_TF,
        "voxcast_secs": vs,
        "voxcast_median_secs": common.median(vs),
        "vtk_reference_ms": CALIBRATION_VTK_MS if (n, size, threads) == (256, 512, 2) else None,
    }
    if vtk is not None:
        out["vtk_secs"] = ts
        out["vtk_median_secs"] = common.median(ts)
        out["speedup_vs_vtk"] = common.speedup(out["vtk_median_secs"], out["voxcast_median_secs"])
    _log(
        f"== calibration ({out['workload']}): voxcast {out['voxcast_median_secs'] * 1e3:.1f} ms"
        + (f", VTK {out['vtk_median_secs'] * 1e3:.1f} ms" if vtk is not None else "")
        + (
            f" ({out['vtk_reference_ms']:g} ms on a quiet machine)"
            if out["vtk_reference_ms"] and vtk is not None
            else ""
        )
    )
    return out


def bench_volume_scaling(
    backend: Any,
    vtk: VtkFixedPoint | None,
    *,
    edges: Sequence[int],
    views: Sequence[dict[str, Any]],
    size: int,
    threads: int,
    repeats: int,
) -> dict[str, Any]:
    """ms/frame of :func:`voxcast.datasets.foot` at several edge lengths, both renderers."""
    from voxcast import datasets

    out: dict[str, Any] = {"dataset": "foot", "views": list(views), "size": [size, size]}
    rows: dict[str, Any] = {}
    tf = TRANSFER_FUNCTIONS["foot"]
    opts: dict[str, Any] = {**ACCEL_DEFAULTS, "sampling_rate": 1.0}
    for n in edges:
        t0 = time.perf_counter()
        vol = datasets.foot(n)
        gen = time.perf_counter() - t0
        case = _Case(backend, vtk, vol, (1.0, 1.0, 1.0), tf, threads=threads, repeats=repeats)
        wh = (size, size)
        if vtk is not None:
            case.vtk_render(views[0], wh)
        case.vox(views[0], wh, **opts)
        vs, ts, st = [], [], []
        for view in views:
            if vtk is not None:
                ts.append(case.vtk_render(view, wh)[0])
            s, _, stats = case.vox(view, wh, **opts)
            vs.append(s)
            st.append(stats)
        row: dict[str, Any] = {
            "n": n,
            "voxels": int(vol.size),
            "generate_secs": gen,
            "voxcast_secs": vs,
            "voxcast_median_secs": common.median(vs),
            "stats_median": _stat_medians(st),
        }
        if vtk is not None:
            row["vtk_secs"] = ts
            row["vtk_median_secs"] = common.median(ts)
            row["speedup_vs_vtk"] = common.speedup(
                row["vtk_median_secs"], row["voxcast_median_secs"]
            )
        rows[str(n)] = row
        _log(
            f"== volume size foot({n}): voxcast {row['voxcast_median_secs'] * 1e3:.1f} ms"
            + (f", VTK {row['vtk_median_secs'] * 1e3:.1f} ms" if vtk is not None else "")
        )
        del case, vol
    out["sizes"] = rows
    return out


def bench_shading(
    backend: Any,
    vtk: VtkFixedPoint | None,
    *,
    names: Sequence[str],
    specs: dict[str, dict[str, Any]],
    views: Sequence[dict[str, Any]],
    size: int,
    threads: int,
    repeats: int,
) -> dict[str, Any]:
    """ms/frame with gradient shading (Blinn–Phong headlight, voxcast's defaults = VTK's):
    voxcast unshaded, shaded with the scalar kernel and with the fastest one, and VTK shaded and
    unshaded on the same views. Times only: VTK shades with its own encoded per-voxel normals,
    voxcast with central differences of the trilinear field at each sample."""
    out: dict[str, Any] = {"views": list(views), "size": [size, size], "datasets": {}}
    opts: dict[str, Any] = {**ACCEL_DEFAULTS, "sampling_rate": 1.0}
    wh = (size, size)
    for name in names:
        spec = specs[name]
        vol, spacing = spec["make"]()
        case = _Case(
            backend, vtk, vol, spacing, TRANSFER_FUNCTIONS[name], threads=threads, repeats=repeats
        )
        runs: dict[str, list[float]] = {}
        variants = {
            "unshaded": dict(opts),
            "shaded, scalar kernel": dict(opts, shading=True, kernel="scalar"),
            "shaded": dict(opts, shading=True),
        }
        for label, o in variants.items():
            case.vox(views[0], wh, **o)
            runs[label] = [case.vox(v, wh, **o)[0] for v in views]
        if vtk is not None:
            for label, on in (("vtk unshaded", False), ("vtk shaded", True)):
                vtk.set_shading(on)
                case.vtk_render(views[0], wh)
                runs[label] = [case.vtk_render(v, wh)[0] for v in views]
            vtk.set_shading(False)
        med = {k: common.median(v) for k, v in runs.items()}
        row: dict[str, Any] = {
            "secs": runs,
            "median_secs": med,
            "shaded_scalar_over_simd": common.speedup(med["shaded, scalar kernel"], med["shaded"]),
            "shaded_over_unshaded": common.speedup(med["shaded"], med["unshaded"]),
        }
        if vtk is not None:
            row["vtk_shaded_over_voxcast_shaded"] = common.speedup(med["vtk shaded"], med["shaded"])
        out["datasets"][name] = row
        _log(
            f"== shading {name}: "
            + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in med.items() if v is not None)
        )
        del case, vol
    return out


def bench_out_of_core(
    backend: VoxcastBackend,
    *,
    n: int,
    views: Sequence[dict[str, Any]],
    size: int,
    threads: int,
    repeats: int,
    part: float = 0.5,
) -> dict[str, Any]:
    """ms/frame of :func:`voxcast.datasets.foot` read from a store through the brick pool
    (out of core) against the same volume in memory, with the scalar kernel and with the
    fastest one this CPU runs: a pool that holds every brick (the page table's cost) and one
    of ``part`` of the volume's bytes (bricks reloaded every frame, read from the disk: stores
    read with O_DIRECT). Then ``resolution="half"`` (every other sample per axis): with the
    same pool (an eighth of the samples, so every brick stays) and with a pool of ``part`` of
    the half-resolution samples (reloaded every frame), from the component store and from a
    zorder one, whose chunks hold both resolutions' samples mixed. Same views and transfer
    function as the volume-size rows; the real renderer only (no stand-in backend)."""
    import tempfile

    import voxcast
    from voxcast import datasets

    vol = datasets.foot(n)
    tf = backend.transfer_function(TRANSFER_FUNCTIONS["foot"])
    cams = [backend.camera(vol.shape, (1.0, 1.0, 1.0), v) for v in views]
    opts: dict[str, Any] = {**ACCEL_DEFAULTS, "sampling_rate": 1.0}
    out: dict[str, Any] = {
        "dataset": f"foot({n})",
        "voxels": int(vol.size),
        "views": list(views),
        "size": [size, size],
        "kernels": ["scalar", "auto"],
        "part": part,
        "runs": {},
    }
    with tempfile.TemporaryDirectory(prefix="voxcast-ooc-") as tmp:
        store = voxcast.convert(vol, Path(tmp) / "foot.vxc", progress=False)
        zorder = voxcast.convert(vol, Path(tmp) / "foot-z.vxc", layout="zorder", progress=False)
        pool = int(vol.nbytes * part)
        # The half-resolution pool of `part` of its samples, but at least the 8 bricks a frame
        # needs at the least.
        half_pool = max(int(vol.nbytes / 8 * part), 8 * 33**3 + 64)
        renderers = {
            "in memory": voxcast.Renderer(vol),
            "paged, all bricks fit": voxcast.Renderer(store, memory=4 * vol.nbytes, paged=True),
            f"paged, pool {part:.0%} of the volume": voxcast.Renderer(
                store, memory=pool, paged=True
            ),
            f"zorder store, pool {part:.0%} of the volume": voxcast.Renderer(
                zorder, memory=pool, paged=True
            ),
            f"half resolution, pool {part:.0%} of the volume": voxcast.Renderer(
                store, memory=pool, paged=True, resolution="half"
            ),
            f"half resolution, pool {part:.0%} of its samples": voxcast.Renderer(
                store, memory=half_pool, paged=True, resolution="half"
            ),
            f"half resolution, zorder store, pool {part:.0%} of its samples": voxcast.Renderer(
                zorder, memory=half_pool, paged=True, resolution="half"
            ),
        }
        out["layouts"] = {
            name: (zorder if "zorder" in name else store).layout for name in renderers
        }
        out["layouts"]["in memory"] = None
        for name, r in renderers.items():
            for kernel in out["kernels"]:
                secs: list[float] = []
                st: list[dict[str, Any]] = []
                r.render(cams[0], tf, size=(size, size), threads=threads, kernel=kernel, **opts)
                for cam in cams:
                    best = math.inf
                    for _ in range(max(1, repeats)):
                        t0 = time.perf_counter()
                        _, stats = r.render(
                            cam,
                            tf,
                            size=(size, size),
                            threads=threads,
                            kernel=kernel,
                            return_stats=True,
                            **opts,
                        )
                        best = min(best, time.perf_counter() - t0)
                    secs.append(best)
                    st.append(stats_dict(stats))
                row = {
                    "renderer": name,
                    "kernel": kernel,
                    "resolution": r.resolution,
                    "pool_bytes": int(r.nbytes) if r.paged else None,
                    "secs": secs,
                    "median_secs": common.median(secs),
                    "stats_median": _stat_medians(st),
                }
                out["runs"][f"{name} / {kernel}"] = row
                _log(
                    f"== out of core foot({n}), {name}, {kernel}: {row['median_secs'] * 1e3:.1f} ms"
                )
    runs = out["runs"]
    out["ratios"] = {
        name: {
            "scalar_over_auto": common.speedup(
                runs[f"{name} / scalar"]["median_secs"], runs[f"{name} / auto"]["median_secs"]
            ),
            "over_in_memory_auto": common.speedup(
                runs[f"{name} / auto"]["median_secs"], runs["in memory / auto"]["median_secs"]
            ),
        }
        for name in renderers
    }
    return out


# --------------------------------------------------------------------------------------------
# targets
# --------------------------------------------------------------------------------------------


def _target(
    name: str, value: float | None, op: str, threshold: float, how: str, text: str
) -> dict[str, Any]:
    ok: bool | None
    if value is None:
        ok = None
    elif op == ">=":
        ok = value >= threshold
    else:
        ok = value <= threshold
    return {
        "target": name,
        "value": value,
        "op": op,
        "threshold": threshold,
        "how": how,
        "text": text,
        "pass": ok,
    }


def dataset_targets(entry: dict[str, Any]) -> list[dict[str, Any]]:
    m = entry["main"]
    vx = m["voxcast"]
    p4 = vx["psnr_vs_ref4"]["pooled"]
    sp = m.get("speedup_vs_vtk")
    t1 = _target(
        f"1. >= {TARGET_SPEEDUP_VS_VTK:g}x faster than VTK at PSNR >= {TARGET_PSNR_VS_REF4:g} dB "
        f"vs reference x{REF_RATE_FACTOR:g}",
        sp,
        ">=",
        TARGET_SPEEDUP_VS_VTK,
        "ratio of the medians over the same views; PSNR pooled over the views",
        f"x{_fmt(sp, 2)} at {_fmt(p4, 1)} dB",
    )
    if t1["pass"] is not None:
        t1["pass"] = bool(t1["pass"] and p4 is not None and p4 >= TARGET_PSNR_VS_REF4)
    t1["psnr_vs_ref4"] = p4
    p1 = vx["psnr_vs_ref1"]["pooled"]
    fo = vx["frame_over_stage2"]
    ts = (m.get("thread_scaling") or {}).get("voxcast", {}).get("speedup")
    return [
        t1,
        _target(
            f"2. accelerated vs reference at the same rate PSNR >= {TARGET_PSNR_VS_REF1:g} dB",
            p1,
            ">=",
            TARGET_PSNR_VS_REF1,
            "pooled over the views (min per view in the JSON)",
            f"{_fmt(p1, 1)} dB (min view {_fmt(vx['psnr_vs_ref1']['min'], 1)})",
        ),
        _target(
            f"3. frame time <= {TARGET_FRAME_OVER_STAGE2:g}x stage-2 busy time",
            fo,
            "<=",
            TARGET_FRAME_OVER_STAGE2,
            "median over the views of frame_secs / stage2_busy_secs (RenderStats)",
            f"{_fmt(fo, 3)}",
        ),
        _target(
            f"4. 2-thread speed-up >= {TARGET_THREAD_SPEEDUP:g}x",
            ts,
            ">=",
            TARGET_THREAD_SPEEDUP,
            "median threads=1 / median threads=2, same views, the two alternating view by view, "
            f"each view the median of {SCALING_REPEATS} frames",
            f"x{_fmt(ts, 2)}",
        ),
    ]


def _verdict(t: dict[str, Any]) -> str:
    return "n/a" if t["pass"] is None else ("PASS" if t["pass"] else "FAIL")


# --------------------------------------------------------------------------------------------
# plots, contact sheet, summary
# --------------------------------------------------------------------------------------------


def _ms(x: float | None) -> float:
    return float("nan") if x is None else x * 1e3


def plot(report: dict[str, Any], plot_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_dir.mkdir(parents=True, exist_ok=True)
    made: list[Path] = []
    dss = report["datasets"]
    names = list(dss)
    if not names:
        return made
    x = np.arange(len(names))

    def save(fig: Any, stem: str) -> None:
        fig.tight_layout()
        p = plot_dir / f"{stem}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        made.append(p)

    # ms/frame voxcast vs VTK, medians as bars, views as dots
    fig, ax = plt.subplots(figsize=(1.6 * len(names) + 3, 4))
    wdt = 0.38
    for k, (tool, color) in enumerate((("vtk", "tab:gray"), ("voxcast", "tab:blue"))):
        meds = [_ms((dss[n]["main"].get(tool) or {}).get("median_secs")) for n in names]
        xs = x + (k - 0.5) * wdt
        label = "VTK fixed-point" if tool == "vtk" else "voxcast"
        ax.bar(xs, meds, wdt, color=color, alpha=0.75, label=label)
        for j, n in enumerate(names):
            secs = (dss[n]["main"].get(tool) or {}).get("secs") or []
            jitter: np.ndarray | list[float] = np.linspace(-0.12, 0.12, len(secs)) if secs else []
            ax.scatter(xs[j] + jitter, [s * 1e3 for s in secs], s=5, color="k", zorder=3)
    for j, n in enumerate(names):
        sp = dss[n]["main"].get("speedup_vs_vtk")
        if sp is not None:
            top = max(
                _ms(dss[n]["main"]["vtk"]["median_secs"]),
                _ms(dss[n]["main"]["voxcast"]["median_secs"]),
            )
            ax.text(x[j], top * 1.15, f"x{sp:.2f}", ha="center", fontsize=8)
    ax.set_yscale("log")
    ax.set_xticks(x, names)
    ax.set_ylabel("ms per frame (bars: median; dots: views)")
    o = report["options"]
    ax.set_title(
        f"{o['size']}x{o['size']}, {o['views']} views, {o['threads']} threads, sample distance "
        "min(spacing)",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    save(fig, "render_vs_vtk")

    # stage times (Fig. 5.9)
    fields = (
        ("stage1_busy_secs", "stage 1 busy (traversal)"),
        ("stage2_busy_secs", "stage 2 busy (ray casting)"),
        ("overlap_secs", "overlap"),
        ("frame_secs", "frame"),
    )
    fig, ax = plt.subplots(figsize=(1.8 * len(names) + 3, 4))
    wdt = 0.8 / len(fields)
    for k, (f, label) in enumerate(fields):
        vals = [_ms(_num(dss[n]["main"]["voxcast"]["stats_median"].get(f))) for n in names]
        ax.bar(x + (k - (len(fields) - 1) / 2) * wdt, vals, wdt, label=label)
    ax.set_xticks(x, names)
    ax.set_ylabel("ms (median over views)")
    ax.set_title("voxcast stage times (cf. Kim 2008, Fig. 5.9)", fontsize=9)
    ax.legend(fontsize=8)
    save(fig, "render_stages")

    # variants: ms and PSNR
    rf = f"reference_x{REF_RATE_FACTOR:g}"
    cols = ["accelerated", *VARIANTS, "reference_x1", rf]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(2.6 * len(names) + 4, 4))
    wdt = 0.8 / len(cols)
    for k, c in enumerate(cols):
        ms, ps = [], []
        for n in names:
            m = dss[n]["main"]
            r = m["voxcast"] if c == "accelerated" else (m["variants"].get(c) or m.get(c) or {})
            ms.append(_ms(r.get("median_secs")))
            ps.append(_num((r.get("psnr_vs_ref4") or {}).get("pooled")))
        xs = x + (k - (len(cols) - 1) / 2) * wdt
        a1.bar(xs, ms, wdt, label=c)
        a2.bar(xs, [np.nan if p is None else p for p in ps], wdt, label=c)
    a1.set_yscale("log")
    a1.set_ylabel("ms per frame (median)")
    a2.set_ylabel(f"PSNR vs reference x{REF_RATE_FACTOR:g} (dB, pooled)")
    a2.axhline(TARGET_PSNR_VS_REF4, color="r", lw=1, ls="--")
    for a in (a1, a2):
        a.set_xticks(x, names)
    a1.legend(fontsize=7)
    a1.set_title("approximation / refining / early termination", fontsize=9)
    save(fig, "render_variants")

    # thread scaling
    fig, ax = plt.subplots(figsize=(1.6 * len(names) + 3, 3.6))
    for k, (tool, color) in enumerate((("voxcast", "tab:blue"), ("vtk", "tab:gray"))):
        speedups = [
            _num(((dss[n]["main"]["thread_scaling"].get(tool)) or {}).get("speedup")) for n in names
        ]
        ax.bar(
            x + (k - 0.5) * 0.38,
            [np.nan if v is None else v for v in speedups],
            0.38,
            color=color,
            label=tool,
        )
    ax.axhline(TARGET_THREAD_SPEEDUP, color="r", lw=1, ls="--", label="target")
    ax.axhline(2.0, color="k", lw=0.8, ls=":")
    ax.set_xticks(x, names)
    ax.set_ylabel(f"speed-up 1 -> {report['options']['threads']} threads")
    ax.legend(fontsize=8)
    save(fig, "render_threads")

    # screen-size scaling
    fig, ax = plt.subplots(figsize=(6, 4))
    for j, n in enumerate(names):
        sc = dss[n]["screen_scaling"]["sizes"]
        px = [int(k) for k in sc]
        color = f"C{j}"
        ax.plot(px, [_ms(sc[k]["voxcast_median_secs"]) for k in sc], "o-", color=color, label=n)
        if all("vtk_median_secs" in sc[k] for k in sc):
            ax.plot(px, [_ms(sc[k]["vtk_median_secs"]) for k in sc], "s--", color=color, alpha=0.6)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("image edge (pixels)")
    ax.set_ylabel("ms per frame (median)")
    ax.set_title("screen size: voxcast solid, VTK dashed", fontsize=9)
    ax.legend(fontsize=8)
    save(fig, "render_screen_size")

    vs = report.get("volume_scaling")
    if vs and vs.get("sizes"):
        fig, ax = plt.subplots(figsize=(6, 4))
        rows = list(vs["sizes"].values())
        vox = [r["voxels"] for r in rows]
        ax.plot(vox, [_ms(r["voxcast_median_secs"]) for r in rows], "o-", label="voxcast")
        if all("vtk_median_secs" in r for r in rows):
            ax.plot(vox, [_ms(r["vtk_median_secs"]) for r in rows], "s--", label="VTK")
        for r in rows:
            ax.annotate(f"{r['n']}³", (r["voxels"], _ms(r["voxcast_median_secs"])), fontsize=7)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("voxels")
        ax.set_ylabel("ms per frame (median)")
        ax.set_title(f"volume size: foot, {vs['size'][0]}x{vs['size'][1]}", fontsize=9)
        ax.legend(fontsize=8)
        save(fig, "render_volume_size")
    return made


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def contact_sheet(sheets: dict[str, dict[str, Any]], path: Path, tile: int = 192) -> Path | None:
    """One row per data set: for each of a few views the voxcast image beside VTK's."""
    from PIL import Image, ImageDraw

    rows = [(n, s) for n, s in sheets.items() if s.get("voxcast")]
    if not rows:
        return None
    label_h = 14
    ncols = max(len(s["voxcast"]) * (2 if s.get("vtk") else 1) for _, s in rows)
    sheet = Image.new("RGB", (ncols * tile, len(rows) * (tile + label_h)), (40, 40, 40))
    draw = ImageDraw.Draw(sheet)
    for r, (name, s) in enumerate(rows):
        col = 0
        for i in sorted(s["voxcast"]):
            view = s["views"].get(i, {})
            for tool in ("voxcast", "vtk"):
                img = s.get(tool, {}).get(i)
                if img is None:
                    continue
                arr = np.clip(np.rint(img), 0, 255).astype(np.uint8)
                # PIL.Image sets its module-level filter constants through globals(), which mypy
                # cannot see; Image.Resampling would need Pillow >= 9.1 (we allow >= 9).
                im = Image.fromarray(arr, "RGB").resize((tile, tile), Image.BILINEAR)  # type: ignore[attr-defined]
                x0, y0 = col * tile, r * (tile + label_h)
                sheet.paste(im, (x0, y0 + label_h))
                draw.text(
                    (x0 + 3, y0 + 1),
                    f"{name} az {view.get('azimuth', '?'):g} {tool}",
                    fill=(230, 230, 230),
                )
                col += 1
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path


def lined_up(sil: dict[str, Any]) -> bool:
    """The camera check's verdict from :func:`silhouette_match` summaries over the views."""
    shift = sil.get("centroid_shift_px_median")
    return (
        2 * int(sil.get("views_best_at_zero_shift") or 0) > int(sil.get("views") or 0)
        and shift is not None
        and shift <= 0.5
    )


def _fmt(x: Any, nd: int = 3) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, int):
        return f"{x:,}"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "n/a"
        return f"{x:.{nd}f}"
    return str(x)


def _msf(x: Any, nd: int = 1) -> str:
    return "n/a" if x is None else f"{x * 1e3:.{nd}f}"


def _mib(x: Any) -> str:
    return "n/a" if x is None else f"{x / 2**20:.1f} MiB"


def summary_markdown(report: dict[str, Any], plots: Sequence[Path] = ()) -> str:
    L: list[str] = []
    L.append("# Volume-rendering benchmark (Kim 2008, Table 5.2, Figs 5.9-5.14)")
    L.append("")
    L.append(
        "Generated by `voxcast.bench.render` from the measurements in the JSON report; do not "
        "edit by hand."
    )
    L.append("")
    L.append(f"- Command: `{report['command']}`")
    m = report["machine"]
    mem = m.get("mem_total_bytes")
    L.append(
        f"- Machine: {m.get('cpu_model')}, {m.get('nproc')} cores, "
        f"{_fmt(mem / 1e9 if mem else None, 1)} GB RAM, {m.get('kernel')}, date {m.get('date_utc')}"
    )
    o = report["options"]
    L.append(
        f"- {o['views']} views (azimuth 0..360 step {360 / o['views']:g}, elevation "
        f"{o['elevation']:g}°, perspective, fov {o['fov_deg']:g}°), main image {o['size']}², "
        f"{o['threads']} threads, {o['repeats']} timing(s) per view (the VTK comparison: the "
        f"median of {main_repeats(o['repeats'])} per view), sample distance "
        f"min(spacing) for both renderers, reference at {REF_RATE_FACTOR:g}x the rate"
    )
    v = report.get("vtk") or {}
    L.append(
        f"- VTK: {v.get('vtk_version', 'n/a')} `{v.get('name', 'vtkFixedPointVolumeRayCastMapper')}`"
        f" in `{v.get('window', 'n/a')}`"
        + (f" — unavailable: {v['error']}" if v.get("error") else "")
    )
    if line := common.build_line(report.get("build") or {}):
        L.append(line)
    la = report.get("load_average") or {}
    L.append(
        f"- Runtime {report['runtime_secs'] / 60:.1f} min; load average (1, 5, 15 min) at start "
        f"{la.get('start')}, at end {la.get('end')} (a shared machine: timings include contention)"
    )
    cal = report.get("calibration")
    if cal:
        L.append(
            f"- Calibration, the issue's VTK workload ({cal['workload']}): VTK "
            f"{_msf(cal.get('vtk_median_secs'))} ms"
            + (
                f" (was {cal['vtk_reference_ms']:g} ms on a quiet machine)"
                if cal.get("vtk_reference_ms")
                else ""
            )
            + f", voxcast {_msf(cal['voxcast_median_secs'])} ms, speed-up "
            f"{_fmt(cal.get('speedup_vs_vtk'), 2)}"
        )
    if report.get("skipped"):
        L.append(f"- Skipped: {report['skipped']}")
    L.append("")
    names = list(report["datasets"])
    L.append("## Targets")
    L.append("")
    if names:
        L.append("| target | " + " | ".join(names) + " |")
        L.append("|---|" + "---|" * len(names))
        first = report["datasets"][names[0]]["targets"]
        for i, t0 in enumerate(first):
            cells = []
            for n in names:
                t = report["datasets"][n]["targets"][i]
                cells.append(f"{_verdict(t)} ({t['text']})")
            L.append(f"| {t0['target']} | " + " | ".join(cells) + " |")
        L.append("")
        L.append(
            "How: " + "; ".join(f"{t['target'].split('.')[0]}: {t['how']}" for t in first) + "."
        )
        L.append("")
    L.append("## Data sets and transfer functions")
    L.append("")
    L.append(
        "| data set | stands for | shape (z, y, x) | spacing | empty space | empty voxels | "
        "empty 8³ blocks | interior | built in |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|")
    for n in names:
        d = report["datasets"][n]
        ef = d["empty_fraction"]
        L.append(
            f"| {n} | {d['stands_for']} (`{d['source']}`) | {'×'.join(map(str, d['shape']))} | "
            f"{d['spacing']} | {d['empty_space']} | {ef['voxels']:.1%} | {ef['blocks8']:.1%} | "
            f"{d['interior']} | {d['generate_secs']:.2f} s |"
        )
    L.append("")
    L.append(
        "Empty = value at or below the largest value of zero opacity of the transfer function."
    )
    L.append("")
    for n in names:
        tf = report["datasets"][n]["transfer_function"]
        L.append(
            f"- **{n}**: {tf['why']}. Opacity (value, per unit length): "
            + ", ".join(f"({v:g}, {a:g})" for v, a in tf["opacity"])
            + "; colour: "
            + ", ".join(f"({v:g}, ({', '.join(f'{c:g}' for c in rgb)}))" for v, rgb in tf["color"])
        )
    L.append("")
    L.append("## Frame times (main image size)")
    L.append("")
    rf = f"reference_x{REF_RATE_FACTOR:g}"
    L.append(
        "| data set | VTK ms | voxcast ms | speed-up vs VTK (per-view median) | reference x1 ms | "
        f"reference x{REF_RATE_FACTOR:g} ms | PSNR vs ref x{REF_RATE_FACTOR:g} (min) | "
        "PSNR vs ref x1 (min) | VTK PSNR vs ref x4 (info) | first call voxcast / VTK ms |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|---|")
    for n in names:
        mm = report["datasets"][n]["main"]
        vx = mm["voxcast"]
        vt = mm.get("vtk") or {}
        L.append(
            f"| {n} | {_msf(vt.get('median_secs'))} | {_msf(vx['median_secs'])} | "
            f"{_fmt(mm.get('speedup_vs_vtk'), 2)} ({_fmt(mm.get('speedup_vs_vtk_per_view_median'), 2)})"
            f" | {_msf(mm['reference_x1']['median_secs'])} | {_msf(mm[rf]['median_secs'])} | "
            f"{_fmt(vx['psnr_vs_ref4']['pooled'], 1)} ({_fmt(vx['psnr_vs_ref4']['min'], 1)}) | "
            f"{_fmt(vx['psnr_vs_ref1']['pooled'], 1)} ({_fmt(vx['psnr_vs_ref1']['min'], 1)}) | "
            f"{_fmt((vt.get('psnr_vs_ref4') or {}).get('pooled'), 1)} | "
            f"{_msf(vx['first_secs'])} / {_msf(vt.get('first_secs'))} |"
        )
    L.append("")
    L.append("## Camera check: VTK vs voxcast reference (silhouettes)")
    L.append("")
    L.append(
        "| data set | silhouette IoU median (min) | centroid shift px median (max) | "
        "views best aligned unshifted | lined up |"
    )
    L.append("|---|---|---|---|---|")
    for n in names:
        sil = (report["datasets"][n]["main"].get("vtk") or {}).get("silhouette_vs_ref4")
        if not sil:
            L.append(f"| {n} | n/a | n/a | n/a | n/a |")
            continue
        L.append(
            f"| {n} | {_fmt(sil['iou_median'], 3)} ({_fmt(sil['iou_min'], 3)}) | "
            f"{_fmt(sil['centroid_shift_px_median'], 2)} ({_fmt(sil['centroid_shift_px_max'], 2)}) "
            f"| {sil['views_best_at_zero_shift']}/{sil['views']} | "
            f"{'yes' if lined_up(sil) else 'NO'} |"
        )
    L.append("")
    L.append(
        f"Covered pixel: a channel of the over-black image > {SILHOUETTE_LEVEL}. Lined up: in "
        "most views no integer shift within ±3 px improves the IoU, and the centroids lie "
        "within half a pixel (median)."
    )
    L.append("")
    L.append("## Stage times (medians over views, ms; cf. Fig. 5.9)")
    L.append("")
    L.append(
        "| data set | frame | stage 1 busy | stage 2 busy | overlap | frame / stage 2 | "
        "samples | rays | tiles | k | kernel |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in names:
        vx = report["datasets"][n]["main"]["voxcast"]
        s = vx["stats_median"]
        L.append(
            f"| {n} | {_msf(_num(s.get('frame_secs')), 2)} | "
            f"{_msf(_num(s.get('stage1_busy_secs')), 2)} | "
            f"{_msf(_num(s.get('stage2_busy_secs')), 2)} | {_msf(_num(s.get('overlap_secs')), 2)} "
            f"| {_fmt(vx['frame_over_stage2'], 3)} | {_fmt(_num(s.get('num_samples')), 0)} | "
            f"{_fmt(_num(s.get('num_rays')), 0)} | {_fmt(_num(s.get('num_tiles')), 0)} | "
            f"{s.get('k', 'n/a')} | {s.get('kernel', 'n/a')} |"
        )
    L.append("")
    L.append(f"## Variants (ms per frame; PSNR pooled vs reference x{REF_RATE_FACTOR:g} / x1)")
    L.append("")
    cols = ["accelerated", *VARIANTS]
    L.append("| data set | " + " | ".join(cols) + " |")
    L.append("|---|" + "---|" * len(cols))
    for n in names:
        mm = report["datasets"][n]["main"]
        cells = []
        for c in cols:
            r = mm["voxcast"] if c == "accelerated" else mm["variants"].get(c, {})
            if "error" in r:
                cells.append(f"error: {r['error']}")
                continue
            cells.append(
                f"{_msf(r.get('median_secs'))} ms; "
                f"{_fmt((r.get('psnr_vs_ref4') or {}).get('pooled'), 1)} / "
                f"{_fmt((r.get('psnr_vs_ref1') or {}).get('pooled'), 1)} dB; "
                f"{_fmt(_num((r.get('stats_median') or {}).get('num_samples')), 0)} samples"
            )
        L.append(f"| {n} | " + " | ".join(cells) + " |")
    L.append("")
    L.append("## Thread scaling (median ms, 1 thread → N threads)")
    L.append("")
    L.append("| data set | voxcast 1 | voxcast N | speed-up | VTK 1 | VTK N | VTK speed-up |")
    L.append("|---|---|---|---|---|---|---|")
    for n in names:
        sc = report["datasets"][n]["main"]["thread_scaling"]
        t = sc["threads"][-1]
        vx, vt = sc.get("voxcast") or {}, sc.get("vtk") or {}
        L.append(
            f"| {n} | {_msf(vx.get('median_secs_1'))} | {_msf(vx.get(f'median_secs_{t}'))} | "
            f"{_fmt(vx.get('speedup'), 2)} | {_msf(vt.get('median_secs_1'))} | "
            f"{_msf(vt.get(f'median_secs_{t}'))} | {_fmt(vt.get('speedup'), 2)} |"
        )
    L.append("")
    if names:
        sizes = list(report["datasets"][names[0]]["screen_scaling"]["sizes"])
        L.append("## Screen size (median ms voxcast / VTK, on the scaling views)")
        L.append("")
        L.append("| data set | " + " | ".join(f"{s}²" for s in sizes) + " |")
        L.append("|---|" + "---|" * len(sizes))
        for n in names:
            sc = report["datasets"][n]["screen_scaling"]["sizes"]
            L.append(
                f"| {n} | "
                + " | ".join(
                    f"{_msf(sc[s]['voxcast_median_secs'])} / {_msf(sc[s].get('vtk_median_secs'))}"
                    for s in sizes
                )
                + " |"
            )
        L.append("")
    vs = report.get("volume_scaling")
    if vs and vs.get("sizes"):
        L.append(f"## Volume size (foot, {vs['size'][0]}², median ms)")
        L.append("")
        L.append("| n³ | voxcast | VTK | speed-up | samples |")
        L.append("|---|---|---|---|---|")
        for r in vs["sizes"].values():
            L.append(
                f"| {r['n']}³ | {_msf(r['voxcast_median_secs'])} | {_msf(r.get('vtk_median_secs'))} "
                f"| {_fmt(r.get('speedup_vs_vtk'), 2)} | "
                f"{_fmt(_num(r['stats_median'].get('num_samples')), 0)} |"
            )
        L.append("")
    sh = report.get("shading")
    if sh and sh.get("datasets"):
        L.append(f"## Gradient shading ({sh['size'][0]}², median ms over the scaling views)")
        L.append("")
        L.append(
            "| data set | unshaded | shaded, scalar kernel | shaded | scalar / SIMD "
            "| shaded / unshaded | VTK unshaded | VTK shaded | VTK shaded / voxcast shaded |"
        )
        L.append("|---|---|---|---|---|---|---|---|---|")
        for n, r in sh["datasets"].items():
            m = r["median_secs"]
            L.append(
                f"| {n} | {_msf(m.get('unshaded'))} | {_msf(m.get('shaded, scalar kernel'))} | "
                f"{_msf(m.get('shaded'))} | {_fmt(r.get('shaded_scalar_over_simd'), 2)} | "
                f"{_fmt(r.get('shaded_over_unshaded'), 2)} | {_msf(m.get('vtk unshaded'))} | "
                f"{_msf(m.get('vtk shaded'))} | {_fmt(r.get('vtk_shaded_over_voxcast_shaded'), 2)} |"
            )
        L.append("")
        L.append(
            "Times only: VTK shades with its own encoded per-voxel normals, voxcast with central "
            "differences of the trilinear field at each sample (6 more samples)."
        )
        L.append("")
    ooc = report.get("out_of_core")
    if ooc and ooc.get("runs"):
        L.append(
            f"## Out of core ({ooc['dataset']} from a store through the brick pool, "
            f"{ooc['size'][0]}², median ms)"
        )
        L.append("")
        L.append(
            "| renderer | pool | scalar kernel | fastest kernel | scalar / fastest "
            "| fastest / in memory | bricks loaded per frame | read from the store per frame |"
        )
        L.append("|---|---|---|---|---|---|---|---|")
        names_ooc = list(dict.fromkeys(r["renderer"] for r in ooc["runs"].values()))
        for name in names_ooc:
            sc, au = ooc["runs"][f"{name} / scalar"], ooc["runs"][f"{name} / auto"]
            ra = ooc["ratios"][name]
            pool = "-" if au["pool_bytes"] is None else f"{au['pool_bytes'] / 2**20:.1f} MiB"
            L.append(
                f"| {name} | {pool} | {_msf(sc['median_secs'])} | {_msf(au['median_secs'])} "
                f"({au['stats_median'].get('kernel')}) | {_fmt(ra['scalar_over_auto'], 2)} | "
                f"{_fmt(ra['over_in_memory_auto'], 2)} | "
                f"{_fmt(_num(au['stats_median'].get('bricks_loaded')), 0)} | "
                f"{_mib(_num(au['stats_median'].get('store_bytes_read')))} |"
            )
        L.append("")
        L.append(
            "Stores read with O_DIRECT, so reloaded bricks come from the disk. Half resolution "
            'renders every other sample per axis (`resolution="half"`, in world space where '
            "they lie); the component store keeps them in one of its eight components, a zorder "
            "store in every chunk. Ratios to in memory compare with the full-resolution frame."
        )
        L.append("")
    L.extend(common.plots_markdown(plots))
    return "\n".join(L)


# --------------------------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------------------------


def _subset(count: int, k: int) -> list[int]:
    """``k`` indices spread evenly over ``range(count)`` (always including 0)."""
    k = max(1, min(k, count))
    return sorted({(i * count) // k for i in range(k)})


def run(
    *,
    json_path: Path | None = None,
    plot_dir: Path | None = None,
    summary_path: Path | None = None,
    quick: bool = False,
    names: Sequence[str] | None = None,
    views: int | None = None,
    elevation: float = ELEVATION_DEG,
    size: int | None = None,
    sizes: Sequence[int] | None = None,
    volume_sizes: Sequence[int] | None = None,
    scaling_views: int | None = None,
    threads: int | None = None,
    repeats: int = 1,
    use_vtk: bool = True,
    backend: Any = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Runs the benchmark and returns the report (also written/drawn where paths are given).

    ``backend`` replaces :class:`VoxcastBackend` (tests use a stand-in); VTK is optional
    (missing or unusable: recorded, its columns n/a)."""
    t_start = time.perf_counter()
    specs = dataset_specs(quick)
    names = list(names) if names else list(specs)
    for n in names:
        if n not in specs:
            raise SystemExit(f"unknown dataset {n!r}; choose from {', '.join(specs)}")
    nviews = views or (4 if quick else 24)
    size = size or (64 if quick else 512)
    sizes = list(sizes or ((32, 64) if quick else (256, 512, 1024)))
    volume_sizes = list(volume_sizes or ((32, 48, 64) if quick else (64, 128, 256, 512)))
    nscale = scaling_views or (2 if quick else 8)
    nproc = os.cpu_count() or 1
    threads = threads or min(2, nproc)
    all_views = make_views(nviews, elevation)
    scale_idx = _subset(nviews, nscale)
    sheet_idx = _subset(nviews, SHEET_VIEWS)
    if backend is None:
        backend = VoxcastBackend()
    vtk_error: str | None
    vtk, vtk_error = (None, "disabled (--no-vtk)")
    if use_vtk:
        vtk, vtk_error = _open_vtk()
        if vtk_error:
            _log(f"VTK unavailable: {vtk_error}")
    report: dict[str, Any] = {
        "benchmark": "volume-rendering",
        "command": command or "python -m voxcast.bench.render",
        "argv": list(sys.argv),
        "machine": common.machine_facts(
            Path.cwd(), packages=("numpy", "vtk", "matplotlib", "pillow", "voxcast")
        ),
        "options": {
            "quick": quick,
            "datasets": names,
            "views": nviews,
            "elevation": elevation,
            "fov_deg": FOV_DEG,
            "projection": "perspective",
            "size": size,
            "sizes": sizes,
            "volume_sizes": volume_sizes,
            "scaling_views": scale_idx,
            "sheet_views": sheet_idx,
            "threads": threads,
            "repeats": repeats,
            "sampling_rate": 1.0,
            "reference_rate_factor": REF_RATE_FACTOR,
            "accelerated": ACCEL_DEFAULTS,
            "variants": VARIANTS,
            "psnr": "RGB over black, peak 255; pooled = from the mean MSE over the views",
        },
        "renderer": backend.describe() if hasattr(backend, "describe") else {},
        "vtk": dict(vtk.describe() if vtk else {}, error=vtk_error),
        "build": common.build_facts(),
        "load_average": {"start": common.loadavg()},
        "datasets": {},
        "skipped": {},
    }
    sheets: dict[str, dict[str, Any]] = {}
    try:
        report["calibration"] = bench_calibration(
            backend,
            vtk,
            n=64 if quick else 256,
            views=all_views,
            size=size,
            threads=threads,
            repeats=repeats,
        )
        for name in names:
            try:
                entry, sheet = bench_dataset(
                    name,
                    specs[name],
                    backend,
                    vtk,
                    views=all_views,
                    size=size,
                    sizes=sizes,
                    scaling_views=scale_idx,
                    threads=threads,
                    repeats=repeats,
                    sheet_views=sheet_idx,
                )
            except FileNotFoundError as exc:  # the MRI brain without mricron-data
                report["skipped"][name] = str(exc)
                _log(f"== {name}: skipped ({exc})")
                continue
            report["datasets"][name] = entry
            sheets[name] = sheet
        if volume_sizes:
            report["volume_scaling"] = bench_volume_scaling(
                backend,
                vtk,
                edges=volume_sizes,
                views=[all_views[i] for i in scale_idx],
                size=size,
                threads=threads,
                repeats=repeats,
            )
        shade_names = [n for n in ("foot", "aneurism") if n in report["datasets"]]
        if shade_names:
            report["shading"] = bench_shading(
                backend,
                vtk,
                names=shade_names,
                specs=specs,
                views=[all_views[i] for i in scale_idx],
                size=size,
                threads=threads,
                repeats=repeats,
            )
        if isinstance(backend, VoxcastBackend) and volume_sizes:
            report["out_of_core"] = bench_out_of_core(
                backend,
                n=128 if quick else 256,
                # Quick frames are 64²: one tile's rays cross a third of the volume.
                part=0.75 if quick else 0.5,
                views=[all_views[i] for i in scale_idx],
                size=size,
                threads=threads,
                repeats=repeats,
            )
    finally:
        if vtk is not None:
            vtk.close()
    report["targets"] = [
        dict(t, dataset=n) for n, d in report["datasets"].items() for t in d["targets"]
    ]
    report["load_average"]["end"] = common.loadavg()
    made: list[Path] = []
    if plot_dir is not None:
        made = plot(report, Path(plot_dir))
        sheet_path = contact_sheet(sheets, Path(plot_dir) / "render_contact_sheet.png")
        if sheet_path is not None:
            made.append(sheet_path)
        report["plots"] = [str(p) for p in made]
    report["runtime_secs"] = time.perf_counter() - t_start
    if json_path is not None:
        common.write_json_atomic(json_path, report)
        if summary_path is None:
            summary_path = Path(json_path).parent / "README.md"
    if summary_path is not None:
        rel = [p for p in made if p.parent.resolve() == Path(summary_path).parent.resolve()]
        Path(summary_path).parent.mkdir(parents=True, exist_ok=True)
        Path(summary_path).write_text(summary_markdown(report, rel) + "\n")
    _log(f"runtime {report['runtime_secs']:.0f} s")
    return report


def _ints(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a list like 256,512,1024") from None


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(
        prog="python -m voxcast.bench.render", description=(__doc__ or "").split("\n\n")[0]
    )
    p.add_argument("--json", type=Path, help="write the report here")
    p.add_argument("--plots", type=Path, help="write plots and the contact sheet here")
    p.add_argument("--summary", type=Path, help="markdown summary (default: README.md by --json)")
    p.add_argument("--quick", action="store_true", help="tiny volumes, 64² images, 4 views")
    p.add_argument(
        "--datasets",
        nargs="+",
        help="subset of brain, foot, aneurism, engine, fuel (space or comma separated)",
    )
    p.add_argument("--views", type=int, help="views of the full turn (default 24; quick 4)")
    p.add_argument("--elevation", type=float, default=ELEVATION_DEG, help="degrees (default 20)")
    p.add_argument("--size", type=int, help="main image edge (default 512; quick 64)")
    p.add_argument("--sizes", type=_ints, help="screen sizes (default 256,512,1024; quick 32,64)")
    p.add_argument(
        "--volume-sizes", type=_ints, help="foot edges (default 64,128,256,512; quick 32,48,64)"
    )
    p.add_argument(
        "--scaling-views", type=int, help="views for the scaling runs (default 8; quick 2)"
    )
    p.add_argument("--threads", type=int, help="threads for both renderers (default 2)")
    p.add_argument("--repeats", type=int, default=1, help="timings per view (median)")
    p.add_argument("--no-vtk", action="store_true", help="skip VTK")
    a = p.parse_args(args)
    names = None
    if a.datasets:
        names = [n.strip() for part in a.datasets for n in part.split(",") if n.strip()]
    for flag in ("views", "size", "scaling_views", "threads"):
        v = getattr(a, flag)
        if v is not None and v < 1:
            p.error(f"--{flag.replace('_', '-')} must be at least 1")
    if a.repeats < 1:
        p.error("--repeats must be at least 1")
    command = "python -m voxcast.bench.render" + (" " + shlex.join(args) if args else "")
    try:
        run(
            json_path=a.json,
            plot_dir=a.plots,
            summary_path=a.summary,
            quick=a.quick,
            names=names,
            views=a.views,
            elevation=a.elevation,
            size=a.size,
            sizes=a.sizes,
            volume_sizes=a.volume_sizes,
            scaling_views=a.scaling_views,
            threads=a.threads,
            repeats=a.repeats,
            use_vtk=not a.no_vtk,
            command=command,
        )
    except RuntimeError as exc:
        print(f"voxcast.bench.render: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
