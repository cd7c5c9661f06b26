"""Isosurfaces of stores and of 4-D cuts equal extract-from-the-array results; batches weld."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import voxcast
from voxcast import datasets
from voxcast.mesh import concatenate


def _same(a: voxcast.Mesh, b: voxcast.Mesh) -> None:
    assert a.num_vertices == b.num_vertices and a.num_faces == b.num_faces
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-5)
    np.testing.assert_allclose(a.normals, b.normals, atol=1e-5)


@pytest.fixture(scope="module")
def field4(tmp_path_factory: pytest.TempPathFactory) -> tuple[np.ndarray, voxcast.Store]:
    arr = datasets.time_varying((7, 18, 20, 22)).read()
    store = voxcast.convert(
        arr,
        tmp_path_factory.mktemp("f4") / "s.zarr",
        spacing=(0.5, 2.0, 1.0, 1.0),
        origin=(0.0, 5.0, 0.0, -1.0),
        progress=False,
    )
    return arr, store


def test_3d_store_equals_in_memory_for_any_batch(tmp_path: Path) -> None:
    vol = -datasets.sphere((30, 34, 38))
    store = voxcast.convert(
        vol, tmp_path / "s.zarr", spacing=(2.0, 1.0, 0.5), origin=(10.0, 0.0, 0.0), progress=False
    )
    ref = voxcast.marching_cubes(vol, -12.0, spacing=(2.0, 1.0, 0.5), origin=(10.0, 0.0, 0.0))
    assert ref.is_watertight()
    for planes in (1, 7, 100):
        batches = list(store.iter_isosurface(-12.0, batch_planes=planes))
        assert [b.first_vertex for b in batches] == list(
            np.cumsum([0] + [b.num_vertices for b in batches[:-1]])
        )
        _same(concatenate(batches), ref)
    _same(store.isosurface(-12.0), ref)


def test_time_cuts_integral_and_fractional(field4: tuple[np.ndarray, voxcast.Store]) -> None:
    arr, store = field4
    level = float(np.median(arr))
    spacing3, origin3 = (2.0, 1.0, 1.0), (5.0, 0.0, -1.0)
    _same(
        store.isosurface(level, cut={"t": 3}),
        voxcast.marching_cubes(arr[3], level, spacing=spacing3, origin=origin3),
    )
    interp = 0.75 * arr[3] + 0.25 * arr[4]
    _same(
        store.isosurface(level, cut={"t": 3.25}),
        voxcast.marching_cubes(interp, level, spacing=spacing3, origin=origin3),
    )


def test_spatial_cuts_integral_and_fractional(field4: tuple[np.ndarray, voxcast.Store]) -> None:
    arr, store = field4
    level = float(np.median(arr))
    # cut y: the volume is (t, z, x), with those axes' spacing and origin
    sp, org = (0.5, 2.0, 1.0), (0.0, 5.0, -1.0)
    _same(
        store.isosurface(level, cut={"y": 9}),
        voxcast.marching_cubes(arr[:, :, 9, :], level, spacing=sp, origin=org),
    )
    interp = 0.5 * arr[:, :, 9, :] + 0.5 * arr[:, :, 10, :]
    m = store.isosurface(level, cut={"y": 9.5})
    _same(m, voxcast.marching_cubes(interp, level, spacing=sp, origin=org))
    assert m.num_faces > 0


def test_empty_and_errors(field4: tuple[np.ndarray, voxcast.Store], tmp_path: Path) -> None:
    _, store = field4
    assert store.isosurface(5.0, cut={"t": 1}).num_faces == 0  # outside the data range: empty
    with pytest.raises(IndexError, match="outside"):
        store.isosurface(0.5, cut={"t": 6.5})
    with pytest.raises(ValueError, match="unknown axis"):
        store.isosurface(0.5, cut={"w": 1})
    with pytest.raises(ValueError, match="needs a cut"):
        store.isosurface(0.5)
    with pytest.raises(ValueError, match="one axis"):
        store.isosurface(0.5, cut={"t": 1, "x": 2})
    s3 = voxcast.convert(np.zeros((4, 4, 4), np.float32), tmp_path / "z.zarr", progress=False)
    with pytest.raises(ValueError, match="cut only 4-D"):
        s3.isosurface(0.5, cut={"x": 1})


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_samples_are_a_clear_error_not_nan_vertices(tmp_path: Path, bad: float) -> None:
    z, y, x = np.indices((20, 20, 20))
    ball = np.sqrt((x - 10.0) ** 2 + (y - 10.0) ** 2 + (z - 10.0) ** 2).astype(np.float32)
    ball[2, 3, 4] = bad  # far from the surface at level 6
    with pytest.raises(ValueError, match=r"NaN or infinite.*\(2, 3, 4\)"):
        voxcast.marching_cubes(ball, 6.0)
    store = voxcast.convert(ball, tmp_path / "b.zarr", progress=False)
    with pytest.raises(ValueError, match=r"NaN or infinite.*\(2, 3, 4\)"):
        store.isosurface(6.0)
    field = np.stack([ball, ball, ball])
    s4 = voxcast.convert(field, tmp_path / "f.zarr", layout="bricks", progress=False)
    s4.build_index(kind="ia", progress=False)
    for cut, place in (({"t": 1.5}, "(1, 2, 3, 4)"), ({"z": 2}, "(0, 2, 3, 4)")):
        with pytest.raises(ValueError, match=rf"NaN or infinite.*{re.escape(place)}"):
            s4.isosurface(6.0, cut=cut)
    # A cut that does not reach the sample is fine, and its mesh is finite.
    m = s4.isosurface(6.0, cut={"z": 12})
    assert len(m.faces) > 0 and np.isfinite(m.vertices).all() and np.isfinite(m.normals).all()
