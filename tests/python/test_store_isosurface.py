"""Isosurfaces of stores and of 4-D cuts equal extract-from-the-array results; batches weld."""

from __future__ import annotations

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


def test_half_resolution_is_the_odd_samples_surface_where_it_lies(
    tmp_path: Path, field4: tuple[np.ndarray, voxcast.Store]
) -> None:
    """``resolution="half"`` extracts from samples 1, 3, 5, … of each axis of the (cut)
    volume at twice the spacing, one voxel in: marching cubes of that subarray placed there,
    for 3-D stores of both layouts (with an index present too), time and spatial cuts."""
    vol = -datasets.sphere((30, 34, 38))
    sp, org = (2.0, 1.0, 0.5), (10.0, 0.0, 0.0)
    half_sp = tuple(2 * s for s in sp)
    half_org = tuple(o + s for o, s in zip(org, sp, strict=True))
    ref = voxcast.marching_cubes(vol[1::2, 1::2, 1::2], -12.0, spacing=half_sp, origin=half_org)
    full = voxcast.marching_cubes(vol, -12.0, spacing=sp, origin=org)
    assert ref.is_watertight() and ref.num_faces < full.num_faces / 3
    # The same surface at a coarser sampling: the same enclosed volume within a few percent.
    assert abs(ref.volume() / full.volume() - 1) < 0.05
    for layout in ("component", "zorder"):
        store = voxcast.convert(
            vol, tmp_path / f"{layout}.zarr", spacing=sp, origin=org, layout=layout, progress=False
        )
        for planes in (1, 5, 100):
            batches = list(store.iter_isosurface(-12.0, batch_planes=planes, resolution="half"))
            _same(concatenate(batches), ref)
        _same(store.isosurface(-12.0, resolution="half"), ref)
        assert store.last_query == {"index": None, "resolution": "half"}
    # An index does not serve half resolution: "auto" reads without it, a named one is refused.
    store.build_index("2n", progress=False)
    _same(store.isosurface(-12.0, resolution="half"), ref)
    assert store.isosurface(-12.0).num_faces == full.num_faces
    with pytest.raises(ValueError, match="built at full resolution"):
        store.isosurface(-12.0, resolution="half", index="2n")
    with pytest.raises(ValueError, match="resolution must be one of"):
        store.isosurface(-12.0, resolution="quarter")
    arr, s4 = field4
    level = float(np.median(arr))
    # t = 3: (z, y, x) halved; y = 9.5: (t, z, x) halved, the two y planes interpolated.
    _same(
        s4.isosurface(level, cut={"t": 3}, resolution="half"),
        voxcast.marching_cubes(
            arr[3, 1::2, 1::2, 1::2], level, spacing=(4.0, 2.0, 2.0), origin=(7.0, 1.0, 0.0)
        ),
    )
    interp = 0.5 * arr[1::2, 1::2, 9, 1::2] + 0.5 * arr[1::2, 1::2, 10, 1::2]
    m = s4.isosurface(level, cut={"y": 9.5}, resolution="half")
    _same(m, voxcast.marching_cubes(interp, level, spacing=(1.0, 4.0, 2.0), origin=(0.5, 7.0, 0.0)))
    assert m.num_faces > 0
    thin = voxcast.convert(vol[:3], tmp_path / "thin.zarr", progress=False)
    with pytest.raises(ValueError, match="at half resolution"):
        thin.isosurface(-12.0, resolution="half")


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


def _triangles(mesh: voxcast.Mesh) -> np.ndarray:
    """The mesh's triangles as rows of their corner positions, each row's corners sorted."""
    t = mesh.vertices[mesh.faces].astype(np.float64)  # (F, 3 corners, 3)
    order = np.lexsort((t[:, :, 2], t[:, :, 1], t[:, :, 0]), axis=-1)
    return np.take_along_axis(t, order[:, :, None], axis=1).reshape(-1, 9)


def _assert_same_triangles(a: voxcast.Mesh, b: np.ndarray | voxcast.Mesh, msg: str = "") -> None:
    """The same triangles up to float rounding: each one's nearest counterpart (all nine
    coordinates) within 1e-4, one to one."""
    from scipy.spatial import cKDTree

    ta = _triangles(a)
    tb = b if isinstance(b, np.ndarray) else _triangles(b)
    assert ta.shape == tb.shape, (msg, ta.shape, tb.shape)
    dist, nearest = cKDTree(tb).query(ta)
    assert dist.max() < 1e-4, (msg, dist.max())
    assert len(np.unique(nearest)) == len(ta), msg


def _without_cubes_touching(
    mesh: voxcast.Mesh, samples: list[tuple[int, int, int]]
) -> voxcast.Mesh:
    """``mesh`` (unit spacing, origin 0) without the triangles of the cubes that have one of
    ``samples`` (z, y, x) as a corner: each triangle's cube from its centroid."""
    c = mesh.vertices[mesh.faces].mean(axis=1)[:, ::-1]  # (z, y, x)
    cube = np.floor(c).astype(np.int64)
    keep = np.ones(len(cube), dtype=bool)
    for s in samples:
        d = np.asarray(s)[None, :] - cube
        keep &= ~np.all((d == 0) | (d == 1), axis=1)
    return voxcast.Mesh(vertices=mesh.vertices, faces=mesh.faces[keep], normals=mesh.normals)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_missing_samples_leave_out_the_cubes_that_touch_them(tmp_path: Path, bad: float) -> None:
    """NaN and ±inf are missing data, on every path (numpy, a store read whole, index cuts of
    a 4-D store, fractional ones included): the mesh is the complete field's without the
    triangles of the cubes that touch a missing sample, with finite vertices and normals and
    no vertex left unused; away from it the surface stays closed."""
    # No sample exactly at the level, so that no vertex sits on a grid point and each
    # triangle's centroid lies inside its cube (the reference finds cubes by centroids).
    LEVEL = 6.03
    z, y, x = np.indices((20, 20, 20))
    ball = np.sqrt((x - 10.0) ** 2 + (y - 10.0) ** 2 + (z - 10.0) ** 2).astype(np.float32)
    holed = ball.copy()
    holed[10, 10, 4] = bad  # next to the sphere of radius 6.03
    complete = voxcast.marching_cubes(ball, LEVEL)
    want = _triangles(_without_cubes_touching(complete, [(10, 10, 4)]))
    assert len(want) < complete.num_faces
    m = voxcast.marching_cubes(holed, LEVEL)
    _assert_same_triangles(m, want)
    assert np.isfinite(m.vertices).all() and np.isfinite(m.normals).all()
    assert len(np.unique(m.faces)) == m.num_vertices  # none unused
    assert not m.is_watertight()  # open at the hole, one cube around the sample
    store = voxcast.convert(holed, tmp_path / "b.zarr", progress=False)
    _assert_same_triangles(store.isosurface(LEVEL), want)
    # 4-D through the IA index: a spatial cut through the sample, and a fractional time cut
    # (interpolating a step with the missing sample: missing too).
    field = np.stack([ball, holed, ball])
    s4 = voxcast.convert(field, tmp_path / "f.zarr", layout="bricks", progress=False)
    s4.build_index(kind="ia", progress=False)
    for cut, volume in (
        ({"z": 10}, field[:, 10]),
        ({"t": 1.5}, 0.5 * (field[1] + field[2])),
    ):
        got = s4.isosurface(LEVEL, cut=cut)
        assert s4.last_query["index"] == "ia"
        ref = voxcast.marching_cubes(volume.astype(np.float32), LEVEL)
        _assert_same_triangles(got, ref, str(cut))
        assert np.isfinite(got.normals).all() and len(np.unique(got.faces)) == got.num_vertices
    # Two missing patches a sample apart: the edges between them, whose cubes all touch one,
    # carry vertices no face uses; whole meshes leave those out.
    holed2 = ball.copy()
    holed2[7:14, 7:14, 4] = bad
    holed2[7:14, 7:14, 6] = bad
    lost = [tuple(int(i) for i in ix) for ix in np.argwhere(~np.isfinite(holed2))]
    want2 = _triangles(_without_cubes_touching(complete, lost))
    for got in (
        voxcast.marching_cubes(holed2, LEVEL),
        voxcast.convert(holed2, tmp_path / "b2.zarr", progress=False).isosurface(LEVEL),
    ):
        _assert_same_triangles(got, want2)
        assert len(np.unique(got.faces)) == got.num_vertices
    with pytest.raises(ValueError, match="beyond float32's range"):
        voxcast.marching_cubes(np.where(ball > 9, 1e300, ball.astype(np.float64)), LEVEL)
