"""Built-in example and test data, as :class:`~voxcast.sources.Source` objects or small
NumPy arrays.  Nothing here writes a store.

Axis order is NumPy C order throughout: ``(z, y, x)`` for volumes and ``(t, z, y, x)`` for
time series; the last axis is the fastest-varying one.

* :func:`mri_brain` -- the Colin27 "ch2" T1 MRI template from Debian's ``mricron-data``
  package (a lazily read NIfTI file).
* :func:`time_varying` -- an analytic, seeded 4-D field computed box by box on demand
  (never materialised whole), usable at any size.
* :func:`jets` -- seeded rising plumes ("Five Jets"-like) whose time series has four phases
  of clearly different spatio-temporal entropy ratio; computed box by box as well.
* :func:`sphere`, :func:`ellipsoid`, :func:`torus`, :func:`marschner_lobb`,
  :func:`marschner_lobb_uint8` -- small in-memory float32 (or uint8) volumes with known
  analytic isosurfaces.
* :func:`foot`, :func:`aneurism`, :func:`engine`, :func:`fuel` -- seeded in-memory uint8
  volume-rendering analogues of the classic data sets of Kim (2008), Table 5.1 (small or
  large empty space, opaque or translucent interior); :func:`mri_brain_array` is the MRI
  brain as a whole uint8 array.

Voxel coordinates: voxel ``(i0, i1, i2)`` sits at index position ``i``; the *centre* of an
axis with ``n`` samples is at ``(n - 1) / 2``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .sources import Box, Source, open_source

__all__ = [
    "DATASETS",
    "MRICRON_TEMPLATES",
    "aneurism",
    "ellipsoid",
    "engine",
    "foot",
    "fuel",
    "jets",
    "marschner_lobb",
    "marschner_lobb_uint8",
    "mri_brain",
    "mri_brain_array",
    "mri_brain_path",
    "sphere",
    "time_varying",
    "time_varying_store",
    "torus",
]

#: Where Debian/Ubuntu's ``mricron-data`` package installs its templates.
MRICRON_TEMPLATES = Path("/usr/share/mricron/templates")

_MRI_FILES = {
    "ch2better": "ch2better.nii.gz",
    "ch2": "ch2.nii.gz",
    "ch2bet": "ch2bet.nii.gz",
}

#: name -> one-line description, for the command line's dataset listing.  Each name is
#: also the name of the function in this module that produces the data set.
DATASETS: dict[str, str] = {
    "mri_brain": (
        "Colin27 T1 MRI template (ch2better: 316x370x301 uint8 at 0.5 mm; 'ch2': 181x217x181 "
        "at 1 mm) from the Debian mricron-data package, read lazily"
    ),
    "time_varying": (
        "seeded analytic 4-D (t,z,y,x) field of merging Gaussian blobs and travelling waves: "
        "calm, turbulent, calm phases; any size, computed box by box"
    ),
    "jets": (
        "seeded 4-D (t,z,y,x) float32 plumes rising from the bottom, growing over time, with "
        "boundary ripples: steady, fast pulsation, steady, moderate phases; computed box by box"
    ),
    "sphere": "distance to the centre in voxels (isosurface at level r: sphere of radius r)",
    "ellipsoid": "sqrt(sum(((i - c) / r)^2)) (isosurface at level 1: ellipsoid with radii r)",
    "torus": "distance to a core circle in the y-x plane (isosurface at level minor: a torus)",
    "marschner_lobb": "Marschner-Lobb test signal on [-1, 1]^3, float32 in [0, 1]",
    "marschner_lobb_uint8": "Marschner-Lobb test signal scaled to uint8 0..255",
    "mri_brain_array": "the mri_brain template read whole into a (z, y, x) uint8 NumPy array",
    "foot": (
        "seeded uint8 n^3 CT-like foot: bones (cortical shell) inside soft tissue filling about "
        "half the box (small empty space, moderately opaque interior)"
    ),
    "aneurism": (
        "seeded uint8 n^3 angiography-like tree of thin branching vessels with a blurred halo "
        "and one aneurysm bulge (moderate empty space)"
    ),
    "engine": (
        "seeded uint8 (z, y, x) CT-like engine block: aluminium with cylinder bores, tunnels and "
        "holes, thin steel liners (small empty space, small opaque interior)"
    ),
    "fuel": (
        "seeded uint8 n^3 turbulent fuel-injection plume built at (n/4)^3 and upsampled "
        "(large empty space, small opaque interior)"
    ),
}


# --------------------------------------------------------------------------------------
# MRI
# --------------------------------------------------------------------------------------


def mri_brain_path(name: str = "ch2better") -> Path:
    """Path of an mricron template: ``"ch2better"`` (301x370x316 voxels in NIfTI
    ``(i, j, k)`` order, uint8, 0.5 mm), ``"ch2"`` (181x217x181, 1 mm) or ``"ch2bet"``
    (``ch2`` brain-extracted).

    Raises ValueError for an unknown name and FileNotFoundError (with the install hint
    ``apt-get install mricron-data``) when the file is absent.
    """
    try:
        fname = _MRI_FILES[name]
    except KeyError:
        raise ValueError(
            f"unknown MRI template {name!r}; choose one of {', '.join(_MRI_FILES)}"
        ) from None
    path = MRICRON_TEMPLATES / fname
    if not path.is_file():
        raise FileNotFoundError(
            f"MRI template {path} not found; install it with: apt-get install mricron-data"
        )
    return path


def mri_brain(name: str = "ch2better") -> Source:
    """The mricron template ``name`` as a lazy NIfTI :class:`Source`.

    Presented in voxcast order ``(z, y, x)`` = NIfTI ``(k, j, i)``: ``ch2better`` has shape
    ``(316, 370, 301)``, dtype uint8, spacing ``(0.5, 0.5, 0.5)``.  Nothing is loaded until
    boxes are read (the file is gzip-compressed, so each read decompresses sequentially).
    """
    return open_source(mri_brain_path(name))


def mri_brain_array(name: str = "ch2better") -> np.ndarray:
    """The mricron template ``name`` (see :func:`mri_brain`) read whole into memory: a
    C-contiguous ``(z, y, x)`` NumPy array (``ch2better``: ``(316, 370, 301)`` uint8 with
    0.5 mm spacing, background exactly 0, brain tissue 48..130).

    Its spacing is ``mri_brain(name).spacing``.  Raises FileNotFoundError (with the install
    hint) when ``mricron-data`` is not installed.  Decompressing ``ch2better`` takes about
    0.3 s.
    """
    src = mri_brain(name)
    try:
        return np.ascontiguousarray(src.read())
    finally:
        src.close()


# --------------------------------------------------------------------------------------
# the time-varying analytic field
# --------------------------------------------------------------------------------------

_CALM = 0.02  # activity level of the calm phases (relative to 1 in the turbulent phase)
_T_ON, _T_OFF, _T_EDGE = 0.35, 0.65, 0.03  # turbulent phase in normalised time, edge width
_HALF = np.float32(0.35)  # saturation constant of v = g / (g + _HALF)


def _softplus(x: float) -> float:
    return float(np.logaddexp(0.0, x))


def _bump(tau: float) -> float:
    """Smooth indicator of the turbulent phase (about 0 outside, 1 inside)."""
    a = (tau - _T_ON) / _T_EDGE
    b = (tau - _T_OFF) / _T_EDGE
    return float(1.0 / (1.0 + math.exp(-a)) - 1.0 / (1.0 + math.exp(-b)))


def _bump_integral(tau: float) -> float:
    w = _T_EDGE
    return w * (
        _softplus((tau - _T_ON) / w)
        - _softplus(-_T_ON / w)
        - _softplus((tau - _T_OFF) / w)
        + _softplus(-_T_OFF / w)
    )


def _warped_time(tau: float) -> float:
    """Integral of the activity a(tau) = CALM + (1 - CALM) * bump(tau), normalised so that
    s(0) = 0 and s(1) = 1: the "amount of motion" up to normalised time ``tau``."""

    def integral(x: float) -> float:
        return _CALM * x + (1.0 - _CALM) * _bump_integral(x)

    return integral(tau) / integral(1.0)


class _TimeVaryingSource(Source):
    """See :func:`time_varying`."""

    def __init__(self, shape: Sequence[int], seed: int, dtype: Any) -> None:
        shp = tuple(int(n) for n in shape)
        if len(shp) not in (3, 4) or any(n < 1 for n in shp):
            raise ValueError(
                f"time_varying: shape must be (t, z, y, x) or (z, y, x) with extents >= 1, "
                f"got {tuple(shape)!r}"
            )
        out = np.dtype(dtype)
        if out not in (
            np.dtype(np.float32),
            np.dtype(np.float64),
            np.dtype(np.uint8),
            np.dtype(np.uint16),
        ):
            raise TypeError(
                f"time_varying: unsupported dtype {out}; choose float32, float64, uint8 or uint16"
            )
        dims = ("t", "z", "y", "x") if len(shp) == 4 else ("z", "y", "x")
        super().__init__(
            shp,
            out,
            name=f"time_varying(shape={shp}, seed={seed}, dtype={out})",
            dims=dims,
            spacing=(1.0,) * len(shp),
            origin=(0.0,) * len(shp),
        )
        self._spatial = shp[-3:]
        self._nt = shp[0] if len(shp) == 4 else 1
        nmax = max(self._spatial)
        # normalised coordinates: the longest axis spans (0, 1), all axes centred on 0.5
        self._coords = [
            0.5 + (np.arange(n, dtype=np.float64) + 0.5 - n / 2.0) / nmax for n in self._spatial
        ]
        self._extent = np.array([n / nmax for n in self._spatial])
        rng = np.random.default_rng(seed)
        self._pairs = []
        for _ in range(3):
            e1 = rng.normal(size=3)
            e1 /= np.linalg.norm(e1)
            e2 = rng.normal(size=3)
            e2 -= e2.dot(e1) * e1
            e2 /= np.linalg.norm(e2)
            self._pairs.append(
                {
                    "freq": rng.uniform(0.5, 1.5, size=3),
                    "phase": rng.uniform(0.0, 2 * np.pi, size=3),
                    "e1": e1,
                    "e2": e2,
                    "theta0": rng.uniform(0.0, 2 * np.pi),
                    "turns": rng.uniform(0.5, 1.5) * rng.choice([-1.0, 1.0]),
                    "d0": rng.uniform(0.15, 0.22),
                    "merge": rng.uniform(0.3, 0.7),
                    "sigma": rng.uniform(0.05, 0.075, size=2),
                }
            )
        self._calm_modes = [
            {
                "k": rng.integers(1, 4, size=3).astype(np.float64),
                "omega": rng.uniform(0.5, 1.5, size=3) * rng.choice([-1.0, 1.0], size=3),
                "phase": rng.uniform(0.0, 2 * np.pi, size=3),
                "amp": 0.1,
            }
            for _ in range(2)
        ]
        self._turb_modes = [
            {
                "k": rng.integers(5, 10, size=3).astype(np.float64),
                "omega": rng.uniform(4.0, 8.0, size=3) * rng.choice([-1.0, 1.0], size=3),
                "phase": rng.uniform(0.0, 2 * np.pi, size=3),
                "amp": 0.4,
            }
            for _ in range(4)
        ]
        self._env_centre = 0.5 + rng.uniform(-0.1, 0.1, size=3) * self._extent
        self._env_sigma = 0.22

    def _tau(self, t: int) -> float:
        return t / (self._nt - 1) if self._nt > 1 else 0.0

    def _terms(self, t: int) -> list[tuple[float, list[np.ndarray]]]:
        """The separable terms of time step ``t``: ``(amplitude, [fz, fy, fx])`` with the
        1-D factors over the *whole* axes (so every box sees bit-identical factors)."""
        tau = self._tau(t)
        s = _warped_time(tau)
        ext = self._extent
        u = self._coords
        terms: list[tuple[float, list[np.ndarray]]] = []
        for p in self._pairs:
            centre = 0.5 + 0.22 * ext * np.sin(2 * np.pi * p["freq"] * s + p["phase"])
            theta = p["theta0"] + 2 * np.pi * p["turns"] * s
            direction = math.cos(theta) * p["e1"] + math.sin(theta) * p["e2"]
            half = p["d0"] * (1.0 - math.exp(-(((s - p["merge"]) / 0.15) ** 2)))
            breathe = 1.0 + 0.15 * math.sin(2 * np.pi * 3.0 * s + p["theta0"])
            for sign, sigma in zip((1.0, -1.0), p["sigma"], strict=True):
                pos = centre + sign * half * direction * ext
                sig = sigma * breathe
                factors = [
                    np.exp(-((ua - pa) ** 2) / (2.0 * sig * sig)).astype(np.float32)
                    for ua, pa in zip(u, pos, strict=True)
                ]
                terms.append((1.0, factors))
        for m in self._calm_modes:
            factors = [
                np.cos(2 * np.pi * (m["k"][a] * u[a] - m["omega"][a] * s) + m["phase"][a]).astype(
                    np.float32
                )
                for a in range(3)
            ]
            terms.append((m["amp"], factors))
        strength = _bump(tau)
        if strength > 1e-4:
            env = [
                np.exp(-((u[a] - self._env_centre[a]) ** 2) / (2.0 * self._env_sigma**2))
                for a in range(3)
            ]
            for m in self._turb_modes:
                factors = [
                    (
                        env[a]
                        * np.cos(2 * np.pi * (m["k"][a] * u[a] - m["omega"][a] * s) + m["phase"][a])
                    ).astype(np.float32)
                    for a in range(3)
                ]
                terms.append((m["amp"] * strength, factors))
        return terms

    def _read(self, box: Box) -> np.ndarray:
        tbox = box[0] if self.ndim == 4 else slice(0, 1)
        zb, yb, xb = box[-3:]
        sub = (zb.stop - zb.start, yb.stop - yb.start, xb.stop - xb.start)
        out = np.empty((tbox.stop - tbox.start, *sub), dtype=self.dtype)
        acc = np.empty(sub, dtype=np.float32)
        tmp = np.empty(sub, dtype=np.float32)
        for i, t in enumerate(range(tbox.start, tbox.stop)):
            acc.fill(0.0)
            for amp, (fz, fy, fx) in self._terms(t):
                fzy = fz[zb][:, None] * (fy[yb] * np.float32(amp))[None, :]
                np.multiply(fzy[:, :, None], fx[xb][None, None, :], out=tmp)
                acc += tmp
            np.maximum(acc, np.float32(0.0), out=acc)
            np.add(acc, _HALF, out=tmp)
            np.divide(acc, tmp, out=acc)  # v = g / (g + HALF), in [0, 1)
            if self.dtype.kind == "u":
                top = np.float32(np.iinfo(self.dtype).max)
                np.multiply(acc, top, out=acc)
                np.rint(acc, out=acc)
                out[i] = acc
            else:
                out[i] = acc
        return out if self.ndim == 4 else out[0]


def time_varying(
    shape: Sequence[int] = (20, 64, 64, 64), *, seed: int = 0, dtype: Any = "float32"
) -> Source:
    """A deterministic analytic 4-D field ``(t, z, y, x)`` with evolving structure.

    Content: three pairs of Gaussian blobs whose pair centres drift on seeded Lissajous
    paths while each pair orbits, approaches, merges (overlaps completely) and separates
    again; two slow large-scale travelling waves; and, in the turbulent phase only, four
    fast small-scale travelling waves confined to a Gaussian "jet" region near the centre.
    Everything is a sum of separable terms ``fz(z) fy(y) fx(x)``, saturated as
    ``v = g / (g + 0.35)`` with ``g = max(sum, 0)``, so float values lie in ``[0, 1)``.

    Phases along normalised time ``tau = t / (nt - 1)``: calm and nearly static for
    ``tau < 0.35`` (motion runs at 2 % speed), fast-changing turbulent for
    ``0.35 < tau < 0.65`` (blobs move and merge, small-scale waves switch on), calm again
    for ``tau > 0.65``.  The turbulent waves are spatially confined, so the field also has
    calm and turbulent *regions*.

    Coordinates are normalised by the longest spatial axis, so any (non-cubic) shape shows
    the same structure at its own resolution; a 3-D ``shape`` gives the single time step
    ``tau = 0``.  ``dtype`` float32 (default) or float64 give values in ``[0, 1)``; uint8
    or uint16 scale ``[0, 1]`` to the full integer range (rounded).

    Copy rules: nothing is precomputed; ``read(box)`` evaluates only that box (float32
    arithmetic, memory about three times the box's spatial size per time step plus the
    result), so 256^3 x 200 and beyond can be written box by box.  Reading a box twice, or
    in pieces, gives bit-identical values.  dims ``("t", "z", "y", "x")`` (or
    ``("z", "y", "x")``), spacing 1.0, origin 0.0.
    """
    return _TimeVaryingSource(shape, seed, dtype)


def time_varying_store(
    path: str | Path,
    shape: Sequence[int] = (20, 64, 64, 64),
    *,
    seed: int = 0,
    dtype: Any = "float32",
    layout: str = "component",
    k: Any = 2,
    memory: int | str | None = None,
    overwrite: bool = False,
    progress: bool | None = None,
) -> Any:
    """Writes :func:`time_varying` straight into a voxcast store (box by box, in the memory
    budget of :func:`voxcast.convert`) and returns the open :class:`voxcast.Store`."""
    from .convert import convert

    return convert(
        time_varying(shape, seed=seed, dtype=dtype),
        path,
        layout=layout,
        k=k,
        memory=memory,
        overwrite=overwrite,
        progress=progress,
    )


# --------------------------------------------------------------------------------------
# rising jets with phases of different temporal activity
# --------------------------------------------------------------------------------------

#: Phases of :func:`jets` in normalised time ``tau = t / (nt - 1)``: ``(end, frequency)``
#: with the ripple frequency in cycles per time step (steady, fast, steady, moderate).
_JET_PHASES = ((0.25, 0.003), (0.5, 0.3), (0.75, 0.012), (1.0, 0.025))


def _jet_phase(t: float, nt: int) -> float:
    """Ripple phase (cycles) at step ``t``: the integral of the piecewise-constant per-step
    frequency of :data:`_JET_PHASES` (continuous in ``t``)."""
    total = 0.0
    start = 0.0
    for end, freq in _JET_PHASES:
        a, b = start * (nt - 1), end * (nt - 1)
        if t <= b:
            return total + (t - a) * freq
        total += (b - a) * freq
        start = end
    return total


class _JetsSource(Source):
    """See :func:`jets`."""

    def __init__(self, shape: Sequence[int], seed: int, dtype: Any, count: int) -> None:
        shp = tuple(int(n) for n in shape)
        if len(shp) != 4 or any(n < 1 for n in shp):
            raise ValueError(
                f"jets: shape must be (t, z, y, x) with extents >= 1, got {tuple(shape)!r}"
            )
        out = np.dtype(dtype)
        if out not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise TypeError(f"jets: unsupported dtype {out}; choose float32 or float64")
        if int(count) < 1:
            raise ValueError(f"jets: count must be at least 1, got {count!r}")
        super().__init__(
            shp,
            out,
            name=f"jets(shape={shp}, seed={seed}, dtype={out}, count={int(count)})",
            dims=("t", "z", "y", "x"),
            spacing=(1.0,) * 4,
            origin=(0.0,) * 4,
        )
        nt, nz, ny, nx = shp
        self._nt = nt
        nh = max(ny, nx)
        self._zeta = (np.arange(nz, dtype=np.float64) + 0.5) / nz  # height fraction in (0, 1)
        uy = 0.5 + (np.arange(ny, dtype=np.float64) + 0.5 - ny / 2.0) / nh
        ux = 0.5 + (np.arange(nx, dtype=np.float64) + 0.5 - nx / 2.0) / nh
        rng = np.random.default_rng(seed)
        self._jets: list[dict[str, Any]] = []
        for j in range(int(count)):
            if j == 0:
                cy, cx = 0.5, 0.5
            else:
                ang = 2 * np.pi * (j - 1) / max(int(count) - 1, 1) + rng.uniform(-0.3, 0.3)
                rad = rng.uniform(0.24, 0.3)
                cy, cx = 0.5 + rad * math.sin(ang), 0.5 + rad * math.cos(ang)
            dy = uy - cy
            dx = ux - cx
            theta = np.arctan2(dy[:, None], dx[None, :])
            m = int(rng.integers(3, 7))
            psi = rng.uniform(0.0, 2 * np.pi)
            # Whole-plane (y, x) factors, float32, so every box slices identical values.
            self._jets.append(
                {
                    "d2": (dy[:, None] ** 2 + dx[None, :] ** 2).astype(np.float32),
                    "cos": np.cos(m * theta + psi),
                    "sin": np.sin(m * theta + psi),
                    "r0": rng.uniform(0.045, 0.06),
                    "spread": rng.uniform(0.6, 1.0),
                    "h0": rng.uniform(0.25, 0.4),
                    "h1": rng.uniform(0.85, 1.1),
                    "kz": rng.uniform(2.5, 4.5),
                    "amp": rng.uniform(0.3, 0.4),
                    "phi0": rng.uniform(0.0, 1.0),
                    "rate": rng.uniform(0.8, 1.25),
                }
            )

    def _factors(
        self, t: int, jet: dict[str, Any]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Jet ``jet`` at step ``t``: intensity ``I(z)``, squared radius ``R2(z)``, axial
        ripple ``A(z)`` over the whole z axis and azimuthal ripple ``B(y, x)`` over the whole
        plane, all float32."""
        nt = self._nt
        tau = t / (nt - 1) if nt > 1 else 0.0
        phi = jet["phi0"] + jet["rate"] * _jet_phase(float(t), nt)
        zeta = self._zeta
        height = jet["h0"] + (jet["h1"] - jet["h0"]) * tau
        pulse = 1.0 + 0.25 * math.sin(2 * np.pi * phi)
        radius = jet["r0"] * (1.0 + 0.5 * tau) * (1.0 + jet["spread"] * zeta) * pulse
        inten = (1.0 - 0.35 * zeta) / (1.0 + np.exp((zeta - height) / 0.04))
        axial = jet["amp"] * np.sin(2 * np.pi * (jet["kz"] * zeta - phi))
        c, s = math.cos(2 * np.pi * phi), math.sin(2 * np.pi * phi)
        azim = jet["cos"] * c + jet["sin"] * s
        f32 = np.float32
        return (
            inten.astype(f32),
            (radius * radius).astype(f32),
            axial.astype(f32),
            azim.astype(f32),
        )

    def _read(self, box: Box) -> np.ndarray:
        tb, zb, yb, xb = box
        sub = (zb.stop - zb.start, yb.stop - yb.start, xb.stop - xb.start)
        out = np.empty((tb.stop - tb.start, *sub), dtype=self.dtype)
        keep = np.empty(sub, dtype=np.float32)
        q = np.empty(sub, dtype=np.float32)
        one = np.float32(1.0)
        for i, t in enumerate(range(tb.start, tb.stop)):
            keep.fill(1.0)
            for jet in self._jets:
                inten, r2, axial, azim = self._factors(t, jet)
                # Only correctly rounded float32 arithmetic on the box (no transcendental
                # functions), so the values do not depend on how the field is split.
                np.multiply(axial[zb][:, None, None], azim[yb, xb][None, :, :], out=q)
                q += one  # w = 1 + A(z) B(y, x), in (0.6, 1.4)
                q *= q
                q *= r2[zb][:, None, None]  # (R w)^2
                np.divide(jet["d2"][yb, xb][None, :, :], q, out=q)  # (d / (R w))^2
                q *= q
                q += one
                np.divide(inten[zb][:, None, None], q, out=q)  # f = I / (1 + (d/Rw)^4)
                np.subtract(one, q, out=q)
                keep *= q
            np.subtract(one, keep, out=keep)  # v = 1 - prod(1 - f_j)
            out[i] = keep
        return out


def jets(
    shape: Sequence[int] = (200, 96, 96, 96),
    *,
    seed: int = 0,
    dtype: Any = "float32",
    count: int = 5,
) -> Source:
    """Rising plumes in a 4-D field ``(t, z, y, x)``, after the "Five Jets" data set.

    Content: ``count`` jets (default 5: one at the centre of the y-x plane, the others on a
    seeded ring around it) rise along z from the bottom (``z = 0``).  Jet ``j`` contributes
    ``f_j = I(z) / (1 + (d / (R(z) w))^4)`` with ``d`` the distance from its axis, a radius
    ``R`` that widens with height and grows by half over the series, a smooth top at a height
    that rises from about 0.3 to about 1 of the z extent (``I`` also fades by 35 % with
    height), and a boundary ripple ``w = 1 + A(z) B(y, x)``: an axial wave times an azimuthal
    mode (3 to 6 lobes) that travel and rotate with a phase ``phi(t)``, which also pulses the
    radius by ±25 %.  Values ``v = 1 - prod_j (1 - f_j)`` lie in ``[0, 1]`` (0 far away).

    The ripple's frequency changes by phase along normalised time ``tau = t / (nt - 1)``:
    steady (0.003 cycles per step) for ``tau < 0.25``, fast pulsation (0.3 cycles per step)
    up to 0.5, steady again (0.012) up to 0.75, moderate (0.025) to the end, so the
    spatio-temporal entropy ratio of :func:`voxcast.index.entropy_profile` shows four
    clearly different temporal regions (about 6.7, 1.1, 3.0 and 1.8 at the default shape).
    Frequencies are per time step, so the phases look alike at any ``nt``; spatial
    coordinates are normalised by the longest of y and x (z by its own extent).

    Copy rules: nothing is precomputed but per-axis (z) and whole-plane (y, x) factors;
    ``read(box)`` evaluates only that box (float32, memory about three times the box's
    spatial size per time step plus the result).  The box itself sees only correctly
    rounded arithmetic, so reading a box twice, or in pieces, gives bit-identical values.
    ``dtype`` float32 (default) or float64 (computed in float32, then widened).  dims
    ``("t", "z", "y", "x")``, spacing 1.0, origin 0.0.  The default shape is 200 x 96^3
    float32, about 708 MB.
    """
    return _JetsSource(shape, seed, dtype, count)


# --------------------------------------------------------------------------------------
# static volumes with analytic isosurfaces
# --------------------------------------------------------------------------------------


def _shape3(shape: Sequence[int], what: str) -> tuple[int, ...]:
    shp = tuple(int(n) for n in shape)
    if not shp or any(n < 1 for n in shp):
        raise ValueError(f"{what}: shape must have extents >= 1, got {tuple(shape)!r}")
    return shp


def _offsets(shape: tuple[int, ...]) -> list[np.ndarray]:
    """Broadcastable float64 arrays ``i - (n - 1) / 2`` for every axis."""
    out = []
    for axis, n in enumerate(shape):
        view = [1] * len(shape)
        view[axis] = n
        out.append((np.arange(n, dtype=np.float64) - (n - 1) / 2.0).reshape(view))
    return out


def sphere(shape: Sequence[int] = (64, 64, 64), radius: float | None = None) -> np.ndarray:
    """Distance (in voxels) of every voxel from the centre ``((n - 1) / 2, ...)``, float32.

    The isosurface at level ``r`` is the sphere of radius ``r`` around the centre (area
    ``4 pi r^2``, enclosed volume ``4/3 pi r^3`` in voxel units).  The values do not depend
    on ``radius``: it is the level you intend to extract and is only checked to give a
    sphere that lies entirely inside the grid (``0 < radius <= (min(shape) - 1) / 2``),
    else ValueError.  Works for any number of axes.  The array is built in memory.
    """
    shp = _shape3(shape, "sphere")
    if radius is not None:
        limit = (min(shp) - 1) / 2.0
        if not 0 < radius <= limit:
            raise ValueError(
                f"sphere: radius {radius} must be in (0, {limit}] to fit inside shape {shp}"
            )
    sq = sum(o * o for o in _offsets(shp))
    return np.sqrt(sq).astype(np.float32)


def ellipsoid(
    shape: Sequence[int] = (64, 64, 64), radii: Sequence[float] | None = None
) -> np.ndarray:
    """``sqrt(sum(((i_a - c_a) / r_a)^2))`` per voxel, float32, centre ``c_a = (n_a - 1) / 2``.

    The isosurface at level 1 is the axis-aligned ellipsoid with semi-axes ``radii``
    (voxels, NumPy axis order); level ``L`` is the same ellipsoid scaled by ``L``.  Enclosed
    volume at level 1: ``4/3 pi r0 r1 r2``.  Default radii: ``(n - 1) / 2`` times
    ``0.9, 0.7, 0.5`` (cycled for other dimensionalities).  Built in memory.
    """
    shp = _shape3(shape, "ellipsoid")
    if radii is None:
        factors = (0.9, 0.7, 0.5)
        radii = [max((n - 1) / 2.0, 0.5) * factors[a % 3] for a, n in enumerate(shp)]
    r = [float(v) for v in radii]
    if len(r) != len(shp) or any(not v > 0 for v in r):
        raise ValueError(f"ellipsoid: radii {tuple(radii)!r} must be {len(shp)} positive numbers")
    sq = sum((o / ra) ** 2 for o, ra in zip(_offsets(shp), r, strict=True))
    return np.sqrt(sq).astype(np.float32)


def torus(
    shape: Sequence[int] = (64, 64, 64),
    major: float | None = None,
    minor: float | None = None,
) -> np.ndarray:
    """Distance (voxels) of every voxel from the torus' core circle, float32.

    The core circle has radius ``major``, lies in the y-x plane ``z = (nz - 1) / 2`` and is
    centred on the grid centre: ``value = sqrt((rho - major)^2 + dz^2)`` with
    ``rho = sqrt(dy^2 + dx^2)``.  The isosurface at level ``minor`` is the torus with tube
    radius ``minor`` (area ``4 pi^2 major minor``, volume ``2 pi^2 major minor^2``).  As for
    :func:`sphere`, ``minor`` does not change the values; it is checked to give a torus
    that fits (``0 < minor < major``, ``major + minor <= (min(ny, nx) - 1) / 2``,
    ``minor <= (nz - 1) / 2``).  Defaults: ``major = 0.3 (min(ny, nx) - 1)``,
    ``minor = major / 3``.  ``shape`` must be 3-D.  Built in memory.
    """
    shp = _shape3(shape, "torus")
    if len(shp) != 3:
        raise ValueError(f"torus: shape must be (z, y, x), got {shp!r}")
    nz, ny, nx = shp
    if major is None:
        major = 0.3 * (min(ny, nx) - 1)
    if minor is None:
        minor = major / 3.0
    if not 0 < minor < major:
        raise ValueError(f"torus: need 0 < minor < major, got major={major}, minor={minor}")
    if major + minor > (min(ny, nx) - 1) / 2.0 or minor > (nz - 1) / 2.0:
        raise ValueError(f"torus: major={major}, minor={minor} do not fit inside shape {shp}")
    dz, dy, dx = _offsets(shp)
    rho = np.sqrt(dy * dy + dx * dx)
    return np.sqrt((rho - major) ** 2 + dz * dz).astype(np.float32)


def marschner_lobb(n: int = 64, *, f_m: float = 6.0, alpha: float = 0.25) -> np.ndarray:
    """The Marschner-Lobb test signal (Marschner & Lobb, 1994) sampled at ``n^3``, float32.

    ``rho(x, y, z) = (1 - sin(pi z / 2) + alpha (1 + cos(2 pi f_m cos(pi r / 2))))
    / (2 (1 + alpha))`` with ``r = sqrt(x^2 + y^2)``, on ``[-1, 1]^3`` sampled at
    ``-1 + 2 i / (n - 1)`` (both ends included).  Array axes are ``(z, y, x)``; values lie
    in ``[0, 1]``; the usual isosurface is level 0.5.  Built in memory (float64 math, then
    cast).
    """
    n = int(n)
    if n < 2:
        raise ValueError(f"marschner_lobb: n must be >= 2, got {n}")
    c = np.linspace(-1.0, 1.0, n)
    z = c[:, None, None]
    y = c[None, :, None]
    x = c[None, None, :]
    r = np.sqrt(x * x + y * y)
    rho_r = np.cos(2.0 * np.pi * f_m * np.cos(np.pi * r / 2.0))
    v = (1.0 - np.sin(np.pi * z / 2.0) + alpha * (1.0 + rho_r)) / (2.0 * (1.0 + alpha))
    return v.astype(np.float32)


def marschner_lobb_uint8(n: int = 64, *, f_m: float = 6.0, alpha: float = 0.25) -> np.ndarray:
    """:func:`marschner_lobb` scaled to ``0..255`` and rounded to uint8 (as commonly used
    with VTK; the usual isosurface is then level 127.5)."""
    v = marschner_lobb(n, f_m=f_m, alpha=alpha).astype(np.float64)
    return np.rint(np.clip(v, 0.0, 1.0) * 255.0).astype(np.uint8)


# --------------------------------------------------------------------------------------
# volume-rendering analogues of Kim (2008), Table 5.1
# --------------------------------------------------------------------------------------
#
# All four are built in memory with vectorised float32 NumPy from seeded random numbers and
# returned as uint8 (z, y, x).  Geometry is laid out in normalised coordinates: the longest
# axis spans [0, 1] (voxel i sits at i / (nmax - 1)), so every size shows the same object at
# its own resolution.  Surfaces are anti-aliased over one voxel.  "Empty" below means a value
# under 16 (the backgrounds carry a little noise, 0..8, as CT data do); the fractions quoted
# are those at the default sizes.

_Vec = Sequence[float]
_EDGE_PAD = 2.0  # voxels added around a primitive's box


def _scale_of(shape: Sequence[int]) -> float:
    """Voxels per normalised unit: the longest axis spans ``[0, 1]``."""
    return float(max(max(shape) - 1, 1))


def _axis_coords(shape: Sequence[int]) -> list[np.ndarray]:
    """Per-axis normalised coordinates ``i / (nmax - 1)`` (float32), broadcastable."""
    s = np.float32(_scale_of(shape))
    out = []
    for axis, n in enumerate(shape):
        view = [1] * len(shape)
        view[axis] = n
        out.append((np.arange(n, dtype=np.float32) / s).reshape(view))
    return out


def _resize_linear(a: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    """Separable linear interpolation of ``a`` to ``shape`` (float32) with the first and
    last samples aligned: output ``i`` reads input position ``i (m - 1) / (n - 1)``."""
    out = np.asarray(a, dtype=np.float32)
    for axis, n in enumerate(shape):
        m = out.shape[axis]
        if m == n:
            continue
        pos = np.linspace(0.0, m - 1.0, n) if n > 1 else np.zeros(1)
        i0 = np.minimum(np.floor(pos).astype(np.intp), max(m - 2, 0))
        i1 = np.minimum(i0 + 1, m - 1)
        view = [1] * out.ndim
        view[axis] = n
        w = (pos - i0).astype(np.float32).reshape(view)
        lo = np.take(out, i0, axis=axis)
        hi = np.take(out, i1, axis=axis)
        hi -= lo
        hi *= w
        lo += hi
        out = lo
    return out


def _value_noise(
    shape: Sequence[int], cells: int, rng: np.random.Generator, octaves: int = 1
) -> np.ndarray:
    """Smooth seeded noise of ``shape`` (float32, within ``[-1, 1]``): uniform random values
    on a lattice with ``cells`` cells along the longest axis, linearly interpolated; each
    further octave doubles the lattice and halves the amplitude."""
    s = max(shape)
    total = np.zeros(tuple(shape), dtype=np.float32)
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        c = cells * 2**o
        lattice = tuple(max(2, math.ceil(c * n / s) + 1) for n in shape)
        coarse = rng.uniform(-1.0, 1.0, size=lattice).astype(np.float32)
        total += np.float32(amp) * _resize_linear(coarse, shape)
        norm += amp
        amp *= 0.5
    total *= np.float32(1.0 / norm)
    return total


def _background(shape: Sequence[int], top: float, rng: np.random.Generator) -> np.ndarray:
    """Uniform background noise in ``[0, top)``, float32."""
    return rng.random(size=tuple(shape), dtype=np.float32) * np.float32(top)


def _index_box(
    shape: Sequence[int], lo: np.ndarray, hi: np.ndarray, scale: float
) -> tuple[slice, ...] | None:
    """The voxel index box covering normalised ``[lo, hi]`` (clipped), None if empty."""
    out = []
    for a, n in enumerate(shape):
        i0 = max(math.floor(lo[a] * scale), 0)
        i1 = min(math.ceil(hi[a] * scale) + 1, n)
        if i1 <= i0:
            return None
        out.append(slice(i0, i1))
    return tuple(out)


def _box_coords(box: tuple[slice, ...], scale: float) -> list[np.ndarray]:
    out = []
    for a, sl in enumerate(box):
        view = [1] * len(box)
        view[a] = sl.stop - sl.start
        coords = np.arange(sl.start, sl.stop, dtype=np.float32) / np.float32(scale)
        out.append(coords.reshape(view))
    return out


def _capsule_union(
    sd: np.ndarray, p0: _Vec, p1: _Vec, r0: float, r1: float, pad: float, scale: float
) -> None:
    """``sd = min(sd, signed distance to a capsule)`` in place, evaluated only in the
    capsule's bounding box grown by ``pad``.  The capsule joins ``p0`` and ``p1``
    (normalised ``(z, y, x)``) with a radius varying linearly from ``r0`` to ``r1``;
    distances are in normalised units (negative inside)."""
    a = np.asarray(p0, dtype=np.float64)
    b = np.asarray(p1, dtype=np.float64)
    rm = max(r0, r1) + pad
    box = _index_box(sd.shape, np.minimum(a, b) - rm, np.maximum(a, b) + rm, scale)
    if box is None:
        return
    z, y, x = _box_coords(box, scale)
    d = b - a
    l2 = float(d @ d)
    qz, qy, qx = z - np.float32(a[0]), y - np.float32(a[1]), x - np.float32(a[2])
    if l2 > 0.0:
        t = qz * np.float32(d[0] / l2) + qy * np.float32(d[1] / l2) + qx * np.float32(d[2] / l2)
        np.clip(t, 0.0, 1.0, out=t)
    else:
        t = np.zeros(np.broadcast_shapes(qz.shape, qy.shape, qx.shape), dtype=np.float32)
    dist = qz - t * np.float32(d[0])
    dist *= dist
    tmp = qy - t * np.float32(d[1])
    tmp *= tmp
    dist += tmp
    tmp = qx - t * np.float32(d[2])
    tmp *= tmp
    dist += tmp
    np.sqrt(dist, out=dist)
    dist -= np.float32(r0) + t * np.float32(r1 - r0)
    view = sd[box]
    np.minimum(view, dist, out=view)


def _occupancy(sd: np.ndarray, width: float | np.floating[Any]) -> np.ndarray:
    """Anti-aliased inside indicator ``clip(0.5 - sd / width, 0, 1)`` (float32)."""
    occ = sd * np.float32(-1.0 / width)
    occ += np.float32(0.5)
    np.clip(occ, 0.0, 1.0, out=occ)
    return occ


def _blend(v: np.ndarray, occ: np.ndarray, value: np.ndarray | np.float32) -> None:
    """``v += occ * (value - v)`` in place."""
    v += occ * (value - v)


def _to_uint8(v: np.ndarray) -> np.ndarray:
    np.clip(v, 0.0, 255.0, out=v)
    np.rint(v, out=v)
    return v.astype(np.uint8)


def _edge(n: Any, what: str, least: int = 8) -> int:
    n = int(n)
    if n < least:
        raise ValueError(f"{what}: n must be >= {least}, got {n}")
    return n


def foot(n: int = 256, *, seed: int = 0) -> np.ndarray:
    """A CT-like foot and lower leg, ``(n, n, n)`` uint8 ``(z, y, x)``: the analogue of the
    "foot" data set of Kim (2008), Table 5.1 -- small empty space, moderately opaque
    interior.

    Content (z up, toes towards +x): soft tissue, the union of capsules for the leg (rising
    through the top of the box), a broad sole, the instep and five toes, valued
    ``75 + 10 noise`` with a brighter skin layer (up to +18 within 0.015 of the surface);
    inside it bones -- tibia, fibula, talus, calcaneus, the tarsal row, five metatarsals and
    two phalanges per toe -- valued ``170 + 75 shell`` where the cortical shell term is 1 at
    the bone surface and falls to 0 at depth 0.014 (so bone is 170..245).  Background: noise
    0..6.  The tissue fills about half the box (empty, value < 16: 54 % of the voxels, 48 %
    of 8^3 blocks at n = 256); bone is about 2.4 % of the voxels.

    ``noise`` is seeded smooth value noise (12 lattice cells, two octaves), so equal
    ``(n, seed)`` give identical arrays.  About 2 s and 0.5 GB of temporaries at 256^3.
    """
    n = _edge(n, "foot")
    shape = (n, n, n)
    scale = _scale_of(shape)
    w = 1.0 / scale  # one voxel in normalised units
    pad = _EDGE_PAD * w
    rng = np.random.default_rng(seed)
    far = np.float32(1e3)

    def cap(sd: np.ndarray, p0: _Vec, p1: _Vec, r0: float, r1: float) -> None:
        _capsule_union(sd, p0, p1, r0, r1, pad, scale)

    soft = np.full(shape, far, dtype=np.float32)
    cap(soft, (0.40, 0.50, 0.33), (1.05, 0.50, 0.33), 0.32, 0.37)  # leg
    for y in (0.31, 0.69):
        cap(soft, (0.22, y, 0.20), (0.19, y, 0.80), 0.21, 0.17)  # sole, both sides
    cap(soft, (0.50, 0.50, 0.36), (0.30, 0.50, 0.80), 0.33, 0.20)  # instep
    toes_y = (0.22, 0.36, 0.50, 0.64, 0.78)
    toes_r = (0.085, 0.07, 0.068, 0.065, 0.06)
    tips = [0.95 - 0.1 * abs(y - 0.39) for y in toes_y]
    for y, r, tip in zip(toes_y, toes_r, tips, strict=True):
        cap(soft, (0.17, y, 0.78), (0.15, y, tip), r, 0.85 * r)

    bone = np.full(shape, far, dtype=np.float32)
    cap(bone, (0.42, 0.45, 0.27), (1.05, 0.45, 0.24), 0.065, 0.055)  # tibia
    cap(bone, (0.44, 0.62, 0.30), (1.05, 0.61, 0.27), 0.03, 0.026)  # fibula
    cap(bone, (0.34, 0.50, 0.25), (0.31, 0.50, 0.37), 0.065, 0.06)  # talus
    cap(bone, (0.21, 0.50, 0.11), (0.26, 0.50, 0.33), 0.07, 0.06)  # calcaneus
    cap(bone, (0.28, 0.38, 0.40), (0.27, 0.64, 0.44), 0.05, 0.045)  # tarsal row
    for i, (y, r, tip) in enumerate(zip(toes_y, toes_r, tips, strict=True)):
        rb = 0.4 * r
        cap(bone, (0.25, 0.42 + 0.06 * (i - 2), 0.45), (0.17, y, 0.73), 1.2 * rb, rb)  # metatarsal
        xs = np.linspace(0.765, tip - 0.03, 3)
        for x0, x1 in itertools.pairwise(xs):
            cap(bone, (0.17, y, x0 + 0.008), (0.16, y, x1 - 0.008), rb, 0.9 * rb)  # phalanx

    noise = _value_noise(shape, 12, rng, octaves=2)
    v = _background(shape, 6.0, rng)
    tissue = np.float32(75.0) + np.float32(10.0) * noise
    skin = soft * np.float32(1.0 / 0.015)
    skin += np.float32(1.0)
    np.clip(skin, 0.0, 1.0, out=skin)  # 1 at the surface, 0 from depth 0.015 on
    tissue += np.float32(18.0) * skin
    del skin
    _blend(v, _occupancy(soft, w), tissue)
    del soft, tissue
    shell = bone * np.float32(1.0 / 0.014)
    shell += np.float32(1.0)
    np.clip(shell, 0.0, 1.0, out=shell)
    value = np.float32(170.0) + np.float32(75.0) * shell + np.float32(8.0) * noise
    del shell, noise
    _blend(v, _occupancy(bone, w), value)
    return _to_uint8(v)


def _smooth_curve(
    start: np.ndarray,
    direction: np.ndarray,
    length: float,
    step: float,
    bend: float,
    rng: np.random.Generator,
    margin: float = 0.08,
) -> np.ndarray:
    """Points (``(k, 3)``, normalised coordinates) of a smooth random curve of ``length``
    from ``start``: each step of ``step`` turns the direction by ``bend * step`` times a
    slowly varying random perpendicular vector (an AR(1) sequence), and pushes it away from
    the walls within ``margin`` of the unit box."""
    k = max(2, math.ceil(length / step) + 1)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    pts = [np.asarray(start, dtype=np.float64)]
    turn = rng.normal(size=3)
    for _ in range(k - 1):
        turn = 0.7 * turn + 0.3 * rng.normal(size=3)
        d = d + bend * step * (turn - (turn @ d) * d)
        p = pts[-1]
        d = (
            d
            + 5.0
            * step
            * (np.maximum(margin - p, 0.0) - np.maximum(p - (1 - margin), 0.0))
            / margin
        )
        d /= np.linalg.norm(d)
        pts.append(p + step * d)
    return np.asarray(pts)


def aneurism(n: int = 256, *, seed: int = 0) -> np.ndarray:
    """A rotational-angiography-like vessel tree, ``(n, n, n)`` uint8 ``(z, y, x)``: the
    analogue of the "aneurism" data set of Kim (2008), Table 5.1 -- moderate empty space,
    thin branching vessels with a bulge.

    Content: a trunk (radius 0.028 of the box) enters through the bottom face and rises;
    every branch is a tube along a seeded smooth random curve (:func:`_smooth_curve`,
    bending more the thinner it is) whose radius tapers to 3/4 along it; branches split
    into 3 (generations 0-2) or 2 (3-4) children, at the tip and at random points along
    them, each 0.72 times as thick and 0.6-0.8 times as long, down to generation 5 (radius
    about 1 voxel at 256^3).  One generation-1 branch carries the aneurysm: a sphere of
    radius 0.055 beside its midpoint.  Vessel lumen ``225 + 25 noise``; around it a blurred
    partial-volume halo ``60 exp(-d / 0.015)`` (``d`` = distance outside the wall);
    background noise 0..8.  Being thin and spread over the whole box, the tree leaves 93 % of
    the voxels but only 84 % of the 8^3 blocks empty at n = 256 (opaque lumen: 0.4 % of the
    voxels).  Deterministic per ``(n, seed)``; about 0.6 s at 256^3.
    """
    n = _edge(n, "aneurism")
    shape = (n, n, n)
    scale = _scale_of(shape)
    w = 1.0 / scale
    halo = 0.015
    rng = np.random.default_rng(seed)
    sd = np.full(shape, np.float32(1e3), dtype=np.float32)
    todo = [(np.array([0.0, 0.55, 0.45]), np.array([1.0, 0.1, -0.05]), 0.75, 0.028, 0)]
    bulge_done = False
    step = 0.02
    while todo:
        start, direction, length, radius, gen = todo.pop(0)
        pts = _smooth_curve(start, direction, length, step, 2.5 + 1.5 * gen, rng)
        m = len(pts)
        radii = radius * np.linspace(1.0, 0.75, m)
        for i in range(m - 1):
            _capsule_union(sd, pts[i], pts[i + 1], radii[i], radii[i + 1], 3 * halo, scale)
        if gen == 1 and not bulge_done:
            i = m // 2
            off = np.cross(pts[i + 1] - pts[i], rng.normal(size=3))
            off /= np.linalg.norm(off)
            rb = 0.055
            c = pts[i] + 0.8 * rb * off
            _capsule_union(sd, c, c, rb, rb, 3 * halo, scale)
            bulge_done = True
        if gen >= 5:
            continue
        for child in range(3 if gen < 3 else 2):
            i = int(rng.integers(max(1, m // 4), m - 1)) if child else m - 1
            tang = pts[min(i + 1, m - 1)] - pts[i - 1]
            tang /= np.linalg.norm(tang)
            perp = np.cross(tang, rng.normal(size=3))
            perp /= np.linalg.norm(perp)
            ang = rng.uniform(0.4, 1.0)
            nd = math.cos(ang) * tang + math.sin(ang) * perp
            todo.append((pts[i], nd, length * rng.uniform(0.6, 0.8), radii[i] * 0.72, gen + 1))
    noise = _value_noise(shape, 10, rng)
    v = _background(shape, 8.0, rng)
    occ = _occupancy(sd, w)
    np.maximum(sd, 0.0, out=sd)
    sd *= np.float32(-1.0 / halo)
    np.exp(sd, out=sd)
    sd *= np.float32(60.0)
    sd *= np.float32(1.0) - occ
    v += sd
    del sd
    lumen = np.float32(225.0) + np.float32(25.0) * noise
    _blend(v, occ, lumen)
    return _to_uint8(v)


def engine(shape: Sequence[int] = (128, 256, 256), *, seed: int = 0) -> np.ndarray:
    """A CT-like engine block, uint8 ``(z, y, x)`` of ``shape``: the analogue of the
    "engine" data set of Kim (2008), Table 5.1 -- small empty space, small opaque interior.

    Content: an aluminium block (rounded box over 92 % x 80 % x 92 % of the z, y, x extents,
    value ``120 + 8 noise``) with four cylinder bores along z from the top down to a floor
    at 30 % of its height, each lined with a thin steel sleeve (0.014 thick, value
    ``245 + 6 noise`` -- the small opaque part); a crankshaft tunnel along x near the
    bottom (open below the block) with five steel bearing rings; two coolant channels along
    x; bolt holes from the top face between the bores; and an intake port from one side
    into each bore.  Background noise 0..6.  Empty (value < 16): 45 % of the voxels, 33 %
    of the 8^3 blocks at the default shape; steel: about 2 % of the voxels.  Coordinates
    are normalised by the longest axis, so other shapes keep the proportions of their own
    box.  Deterministic per ``(shape, seed)``; about 0.6 s at the default shape.
    """
    shp = tuple(int(s) for s in shape)
    if len(shp) != 3 or min(shp) < 8:
        raise ValueError(f"engine: shape must be (z, y, x) with extents >= 8, got {tuple(shape)!r}")
    scale = _scale_of(shp)
    w = np.float32(1.0 / scale)
    rng = np.random.default_rng(seed)
    z, y, x = _axis_coords(shp)
    f32 = np.float32
    ext = [(s - 1) / scale for s in shp]
    c = (0.5 * ext[0], 0.5 * ext[1], 0.5 * ext[2])
    half = (0.46 * ext[0], 0.40 * ext[1], 0.46 * ext[2])
    rr = 0.03
    qz = np.abs(z - f32(c[0])) - f32(half[0] - rr)
    qy = np.abs(y - f32(c[1])) - f32(half[1] - rr)
    qx = np.abs(x - f32(c[2])) - f32(half[2] - rr)
    block = np.sqrt(np.maximum(qz, 0) ** 2 + np.maximum(qy, 0) ** 2 + np.maximum(qx, 0) ** 2)
    block += np.minimum(np.maximum(np.maximum(qz, qy), qx), 0)
    block -= f32(rr)
    material = _occupancy(block, w)
    del block

    def below(level: float) -> np.ndarray:  # 1 under z = level, anti-aliased
        return np.clip((f32(level) - z) / w + f32(0.5), 0, 1)

    def above(level: float) -> np.ndarray:
        return f32(1.0) - below(level)

    nb = 4
    pitch = 2 * half[2] / nb
    bores_x = [c[2] + (i - (nb - 1) / 2) * pitch for i in range(nb)]
    rb = 0.7 * half[2] / nb
    liner_t = 0.014
    hole = np.zeros(shp, dtype=np.float32)
    steel = np.zeros(shp, dtype=np.float32)
    floor = above(c[0] - 0.35 * half[0])
    for cx in bores_x:
        r = np.sqrt((y - f32(c[1])) ** 2 + (x - f32(cx)) ** 2)
        np.maximum(hole, _occupancy(r - f32(rb), w) * floor, out=hole)
        ring = _occupancy(np.abs(r - f32(rb + liner_t / 2)) - f32(liner_t / 2), w)
        np.maximum(steel, ring * floor, out=steel)
    zc = c[0] - 0.62 * half[0]
    r_tunnel = np.sqrt((y - f32(c[1])) ** 2 + (z - f32(zc)) ** 2)
    rt = 0.55 * half[0]
    np.maximum(hole, _occupancy(r_tunnel - f32(rt), w), out=hole)
    near = np.zeros_like(x)
    for i in range(nb + 1):
        xb = c[2] + (i - nb / 2) * pitch * 0.98
        np.maximum(near, _occupancy(np.abs(x - f32(xb)) - f32(0.012), w), out=near)
    bearing = _occupancy(np.abs(r_tunnel - f32(rt + 0.01)) - f32(0.01), w) * near
    np.maximum(steel, bearing, out=steel)
    del r_tunnel, bearing
    for side in (-1, 1):
        r = np.sqrt(
            (y - f32(c[1] + side * (rb + 0.06))) ** 2 + (z - f32(c[0] + 0.3 * half[0])) ** 2
        )
        np.maximum(hole, _occupancy(r - f32(0.022), w), out=hole)
    deep = above(c[0] + half[0] - 0.35 * ext[0])
    bolts_x = [bx - pitch / 2 for bx in bores_x] + [bores_x[-1] + pitch / 2]
    for cx in bolts_x:
        for side in (-1, 1):
            r = np.sqrt((y - f32(c[1] + side * (rb + 0.035))) ** 2 + (x - f32(cx)) ** 2)
            np.maximum(hole, _occupancy(r - f32(0.012), w) * deep, out=hole)
    port_side = np.clip((y - f32(c[1] + 0.5 * rb)) / w + f32(0.5), 0, 1)
    for cx in bores_x:
        r = np.sqrt((z - f32(c[0] + 0.55 * half[0])) ** 2 + (x - f32(cx)) ** 2)
        np.maximum(hole, _occupancy(r - f32(0.028), w) * port_side, out=hole)
    noise = _value_noise(shp, 16, rng)
    v = _background(shp, 6.0, rng)
    alu = material * (f32(1.0) - hole)
    _blend(v, alu, f32(120.0) + f32(8.0) * noise)
    steel *= material
    _blend(v, steel, f32(245.0) + f32(6.0) * noise)
    return _to_uint8(v)


def fuel(n: int = 256, *, seed: int = 0) -> np.ndarray:
    """A turbulent fuel-injection plume, ``(n, n, n)`` uint8 ``(z, y, x)``: the analogue of
    the "fuel" data set of Kim (2008), Table 5.1 (a 64^3 simulation upsampled to 256^3) --
    large empty space, small opaque interior.

    Built at ``(n // 4)^3`` (at least 8^3): a jet enters at ``x = 0.12`` on the centre line
    and travels along +x, fading out by ``x = 0.72``; its radius grows linearly from 0.03 (at
    least one coarse voxel) by 0.12 over a length of 0.5 and is modulated by +-80 % seeded
    value noise (8 cells, three octaves), its centre line wanders, and its density
    ``300 exp(-1.6 (d / r)^2)`` (``d`` = distance from the centre line), times an along-jet
    fade and ``0.8 + 0.5 noise``, is clipped to 0..255 with values under 8 set to exactly 0.  That coarse uint8 volume is then upsampled to ``n^3`` by
    trilinear interpolation (first and last samples aligned) and rounded, as the original
    was.  Only the nozzle core is dense (values > 150: < 0.1 % of the voxels); 97.5 % of the
    voxels and 96 % of the 8^3 blocks are empty (value < 16) at n = 256.  Deterministic per
    ``(n, seed)``; about 0.15 s at 256^3.
    """
    n = _edge(n, "fuel")
    base = max(n // 4, 8)
    shape = (base, base, base)
    rng = np.random.default_rng(seed)
    z, y, x = _axis_coords(shape)
    f32 = np.float32
    noise = _value_noise(shape, 8, rng, octaves=3)
    s = np.clip((x - f32(0.12)) / f32(0.5), 0.0, None)  # distance along the jet
    wander = _value_noise(shape, 3, rng)
    cz = f32(0.5) + f32(0.12) * s * wander
    cy = f32(0.5) + f32(0.12) * s * np.flip(wander, axis=2)
    r0 = max(0.03, 1.0 / (base - 1))  # the nozzle at least a coarse voxel wide
    r = (f32(r0) + f32(0.12) * s) * (f32(1.0) + f32(0.8) * noise)
    d2 = ((z - cz) ** 2 + (y - cy) ** 2) / (r * r)
    fade = np.exp(-((s / f32(0.9)) ** 2)) * (x > f32(0.1))
    fade = fade * np.clip((f32(0.72) - x) / f32(0.12), 0.0, 1.0)
    v = f32(300.0) * np.exp(-d2 * f32(1.6)) * fade * (f32(0.8) + f32(0.5) * noise)
    v[v < 8.0] = 0.0
    coarse = _to_uint8(v.astype(np.float32))
    return _to_uint8(_resize_linear(coarse, (n, n, n)))
