"""Tests for voxcast.datasets: determinism, box consistency, ranges and analytic geometry."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voxcast import datasets
from voxcast.sources import Source, iter_boxes

SMALL = (12, 10, 14, 9)  # (t, z, y, x), deliberately non-cubic


@pytest.fixture(scope="module")
def small_full() -> np.ndarray:
    return datasets.time_varying(SMALL, seed=3).read()


# --------------------------------------------------------------------------------------
# time_varying
# --------------------------------------------------------------------------------------


def test_time_varying_metadata() -> None:
    src = datasets.time_varying()
    assert isinstance(src, Source)
    assert src.shape == (20, 64, 64, 64)
    assert src.dtype == np.float32
    assert src.dims == ("t", "z", "y", "x")
    assert src.spacing == (1.0, 1.0, 1.0, 1.0)
    assert src.origin == (0.0, 0.0, 0.0, 0.0)
    three = datasets.time_varying((8, 9, 10))
    assert three.dims == ("z", "y", "x") and three.read().shape == (8, 9, 10)


def test_time_varying_deterministic(small_full: np.ndarray) -> None:
    again = datasets.time_varying(SMALL, seed=3)
    np.testing.assert_array_equal(again.read(), small_full)
    np.testing.assert_array_equal(again.read(), small_full)  # same object, read twice
    other = datasets.time_varying(SMALL, seed=4).read()
    assert not np.array_equal(other, small_full)


def test_time_varying_range(small_full: np.ndarray) -> None:
    assert small_full.dtype == np.float32
    assert small_full.min() >= 0.0 and small_full.max() <= 1.0
    assert small_full.max() > 0.5  # blobs are visible
    assert np.isfinite(small_full).all()


@pytest.mark.parametrize("axis", [0, 1, 2, 3])
def test_time_varying_split_halves(small_full: np.ndarray, axis: int) -> None:
    src = datasets.time_varying(SMALL, seed=3)
    n = SMALL[axis]
    cut = n // 2 + 1
    lo = [slice(0, m) for m in SMALL]
    hi = [slice(0, m) for m in SMALL]
    lo[axis] = slice(0, cut)
    hi[axis] = slice(cut, n)
    joined = np.concatenate([src.read(tuple(lo)), src.read(tuple(hi))], axis=axis)
    np.testing.assert_array_equal(joined, small_full)


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_time_varying_random_boxes(small_full: np.ndarray, data: st.DataObject) -> None:
    box = tuple(
        data.draw(
            st.tuples(st.integers(0, n), st.integers(0, n)).map(lambda ab: slice(min(ab), max(ab)))
        )
        for n in SMALL
    )
    src = datasets.time_varying(SMALL, seed=3)
    np.testing.assert_array_equal(src.read(box), small_full[box])


def test_time_varying_box_by_box_equals_whole(small_full: np.ndarray) -> None:
    src = datasets.time_varying(SMALL, seed=3)
    out = np.full(SMALL, -1.0, dtype=np.float32)
    for box in iter_boxes(SMALL, (5, 4, 6, 4)):
        out[box] = src.read(box)
    np.testing.assert_array_equal(out, small_full)


@pytest.mark.parametrize(("dtype", "top"), [("uint8", 255), ("uint16", 65535)])
def test_time_varying_integer_dtypes(small_full: np.ndarray, dtype: str, top: int) -> None:
    src = datasets.time_varying(SMALL, seed=3, dtype=dtype)
    assert src.dtype == np.dtype(dtype)
    out = src.read()
    assert out.dtype == np.dtype(dtype)
    expected = np.rint(small_full * np.float32(top)).astype(dtype)
    np.testing.assert_array_equal(out, expected)
    assert out.max() > top // 2


def test_time_varying_float64() -> None:
    src = datasets.time_varying((2, 5, 6, 7), dtype="float64")
    assert src.read().dtype == np.float64


def test_time_varying_phases() -> None:
    """Calm, turbulent, calm: the mean temporal change is much larger in the middle."""
    a = datasets.time_varying((40, 32, 32, 32), seed=1).read()
    change = np.abs(np.diff(a, axis=0)).mean(axis=(1, 2, 3))
    calm_start = change[:10].mean()
    turbulent = change[16:23].mean()
    calm_end = change[-10:].mean()
    assert turbulent > 8 * calm_start
    assert turbulent > 8 * calm_end
    # spatial structure is present in every phase
    assert (a.std(axis=(1, 2, 3)) > 0.05).all()


def test_time_varying_turbulence_is_localised() -> None:
    a = datasets.time_varying((40, 32, 32, 32), seed=2).read()
    change = np.abs(np.diff(a[14:26], axis=0)).mean(axis=0)
    assert np.quantile(change, 0.95) > 4 * np.quantile(change, 0.2)


def test_time_varying_large_shape_box() -> None:
    src = datasets.time_varying((200, 256, 256, 256))
    box = (slice(100, 102), slice(120, 136), slice(0, 256), slice(250, 256))
    out = src.read(box)
    assert out.shape == (2, 16, 256, 6) and out.dtype == np.float32
    half = src.read((slice(101, 102), slice(120, 136), slice(0, 128), slice(250, 256)))
    np.testing.assert_array_equal(half, out[1:, :, :128])


def test_time_varying_bad_arguments() -> None:
    with pytest.raises(ValueError, match="shape"):
        datasets.time_varying((4, 5))
    with pytest.raises(ValueError, match="shape"):
        datasets.time_varying((0, 5, 5, 5))
    with pytest.raises(TypeError, match="dtype"):
        datasets.time_varying((2, 4, 4, 4), dtype="int32")


# --------------------------------------------------------------------------------------
# static volumes
# --------------------------------------------------------------------------------------


def test_sphere_values() -> None:
    v = datasets.sphere((5, 7, 9))
    assert v.dtype == np.float32 and v.shape == (5, 7, 9)
    assert v[2, 3, 4] == 0.0  # centre ((n - 1) / 2) per axis
    assert v[0, 3, 4] == 2.0
    assert v[2, 3, 0] == 4.0
    assert math.isclose(float(v[0, 0, 0]), math.sqrt(4 + 9 + 16), rel_tol=1e-6)
    even = datasets.sphere((4, 4, 4))
    assert math.isclose(float(even[0, 0, 0]), math.sqrt(3 * 1.5**2), rel_tol=1e-6)
    assert datasets.sphere().shape == (64, 64, 64)


def test_sphere_level_set_volume() -> None:
    v = datasets.sphere((64, 64, 64), radius=20.0)
    inside = int((v <= 20.0).sum())
    assert abs(inside - 4 / 3 * math.pi * 20**3) / (4 / 3 * math.pi * 20**3) < 0.01
    with pytest.raises(ValueError, match="radius"):
        datasets.sphere((16, 16, 16), radius=9.0)


def test_ellipsoid_values() -> None:
    radii = (3.0, 5.0, 7.0)
    v = datasets.ellipsoid((9, 13, 17), radii)
    c = (4, 6, 8)
    assert v[c] == 0.0
    assert math.isclose(float(v[c[0] + 3, 6, 8]), 1.0, rel_tol=1e-6)
    assert math.isclose(float(v[4, 6 - 5, 8]), 1.0, rel_tol=1e-6)
    assert math.isclose(float(v[4, 6, 8 + 7]), 1.0, rel_tol=1e-6)
    assert math.isclose(float(v[4, 6, 8 + 7 // 2]), 3 / 7, rel_tol=1e-6)
    inside = int((datasets.ellipsoid((64, 64, 64), (25.0, 18.0, 12.0)) <= 1.0).sum())
    assert abs(inside - 4 / 3 * math.pi * 25 * 18 * 12) / (4 / 3 * math.pi * 25 * 18 * 12) < 0.01
    assert datasets.ellipsoid().dtype == np.float32
    with pytest.raises(ValueError, match="radii"):
        datasets.ellipsoid((8, 8, 8), (1.0, 2.0))


def test_torus_values() -> None:
    v = datasets.torus((21, 41, 41), major=12.0, minor=4.0)
    assert v.dtype == np.float32
    assert v[10, 20, 20 + 12] == 0.0  # on the core circle
    assert v[10, 20 - 12, 20] == 0.0
    assert math.isclose(float(v[10, 20, 20]), 12.0, rel_tol=1e-6)  # the hole's centre
    assert math.isclose(float(v[10 + 4, 20, 20 + 12]), 4.0, rel_tol=1e-6)
    big = datasets.torus((25, 81, 81), major=25.0, minor=8.0)
    inside = int((big <= 8.0).sum())
    exact = 2 * math.pi**2 * 25 * 8**2
    assert abs(inside - exact) / exact < 0.03
    with pytest.raises(ValueError, match="fit"):
        datasets.torus((21, 21, 21), major=9.0, minor=3.0)
    with pytest.raises(ValueError, match="minor < major"):
        datasets.torus((21, 41, 41), major=3.0, minor=4.0)
    assert datasets.torus().shape == (64, 64, 64)


def test_marschner_lobb() -> None:
    v = datasets.marschner_lobb(41)
    assert v.shape == (41, 41, 41) and v.dtype == np.float32
    assert v.min() >= 0.0 and v.max() <= 1.0
    # centre: x = y = z = 0: (1 - 0 + alpha * (1 + cos(2 pi f_m))) / (2 (1 + alpha)) = 0.6
    assert math.isclose(float(v[20, 20, 20]), 0.6, rel_tol=1e-6)
    # z = 1 (last slice), r = 0: (1 - 1 + 0.25 * 2) / 2.5 = 0.2
    assert math.isclose(float(v[40, 20, 20]), 0.2, rel_tol=1e-6)
    # z = -1 (first slice), r = 0: (1 + 1 + 0.5) / 2.5 = 1.0
    assert math.isclose(float(v[0, 20, 20]), 1.0, rel_tol=1e-6)
    # rotational symmetry about the z axis
    np.testing.assert_allclose(v, np.swapaxes(v, 1, 2), atol=1e-7)
    np.testing.assert_allclose(v, v[:, ::-1, :], atol=1e-7)
    w = datasets.marschner_lobb(41, f_m=3.0, alpha=0.5)
    assert not np.array_equal(v, w)
    assert datasets.marschner_lobb().shape == (64, 64, 64)


def test_marschner_lobb_uint8() -> None:
    u = datasets.marschner_lobb_uint8(33)
    assert u.dtype == np.uint8 and u.shape == (33, 33, 33)
    expected = np.rint(datasets.marschner_lobb(33).astype(np.float64) * 255).astype(np.uint8)
    np.testing.assert_array_equal(u, expected)
    assert u.max() == 255


def test_dataset_listing() -> None:
    assert {"mri_brain", "time_varying", "sphere", "ellipsoid", "torus", "marschner_lobb"} <= set(
        datasets.DATASETS
    )
    for name, text in datasets.DATASETS.items():
        assert callable(getattr(datasets, name)) and isinstance(text, str) and text


# --------------------------------------------------------------------------------------
# MRI
# --------------------------------------------------------------------------------------

_HAVE_MRICRON = Path("/usr/share/mricron").is_dir()


def test_mri_brain() -> None:
    if not _HAVE_MRICRON:
        pytest.skip("/usr/share/mricron absent (apt-get install mricron-data)")
    import nibabel as nib

    path = datasets.mri_brain_path()
    assert path == Path("/usr/share/mricron/templates/ch2better.nii.gz")
    with datasets.mri_brain() as src:
        assert src.shape == (316, 370, 301)
        assert src.dtype == np.uint8
        assert src.dims == ("z", "y", "x")
        assert src.spacing == (0.5, 0.5, 0.5)
        box = (slice(150, 160), slice(100, 300), slice(40, 260))
        proxy = nib.load(path).dataobj
        expected = np.asarray(proxy[40:260, 100:300, 150:160]).T
        out = src.read(box)
        np.testing.assert_array_equal(out, expected)
        assert out.max() > 100  # real anatomy in the middle of the head
    with datasets.mri_brain("ch2") as small:
        assert small.shape == (181, 217, 181)


def test_mri_brain_errors(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown MRI template"):
        datasets.mri_brain_path("colin")
    monkeypatch.setattr(datasets, "MRICRON_TEMPLATES", tmp_path)
    with pytest.raises(FileNotFoundError, match="apt-get install mricron-data"):
        datasets.mri_brain_path("ch2better")
    with pytest.raises(FileNotFoundError, match="apt-get install mricron-data"):
        datasets.mri_brain("ch2")
