"""Marching cubes against analytic surfaces and scikit-image; mesh files through trimesh and VTK."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import voxcast
from voxcast import datasets


def _ellipsoid_area(a: float, b: float, c: float) -> float:
    """Exact surface area of an ellipsoid with semi-axes a ≥ b ≥ c (Legendre's formula)."""
    from scipy.special import ellipeinc, ellipkinc

    a, b, c = sorted((a, b, c), reverse=True)
    phi = np.arccos(c / a)
    k2 = a * a * (b * b - c * c) / (b * b * (a * a - c * c))
    s = np.sin(phi)
    return float(
        2 * np.pi * c * c
        + 2
        * np.pi
        * a
        * b
        / s
        * (ellipeinc(phi, k2) * s * s + ellipkinc(phi, k2) * np.cos(phi) ** 2)
    )


def _signed_volume(m: voxcast.Mesh) -> float:
    v = m.vertices.astype(np.float64)
    a, b, c = (v[m.faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_sphere_against_analytic_and_skimage() -> None:
    from skimage.measure import marching_cubes as sk_mc
    from skimage.measure import mesh_surface_area

    r = 25.0
    vol = datasets.sphere((64, 64, 64))
    m = voxcast.marching_cubes(vol, r)
    sk_v, sk_f, _, _ = sk_mc(vol, r)
    analytic = 4 * np.pi * r * r
    assert abs(m.area() - analytic) / analytic < 0.01
    assert abs(m.area() - mesh_surface_area(sk_v, sk_f)) / analytic < 0.01
    assert 0.5 < m.num_vertices / len(sk_v) < 2 and 0.5 < m.num_faces / len(sk_f) < 2
    assert m.is_watertight()
    # The same edge intersections as scikit-image (whose vertices are in (z, y, x) order).
    ours = np.unique(np.round(m.vertices[:, ::-1], 4), axis=0)
    theirs = np.unique(np.round(sk_v, 4), axis=0)
    assert ours.shape == theirs.shape and np.allclose(ours, theirs, atol=1e-3)


def test_ellipsoid_area_and_orientation() -> None:
    radii = (12.0, 18.0, 26.0)  # (z, y, x)
    vol = datasets.ellipsoid((40, 48, 64), radii)
    m = voxcast.marching_cubes(-vol, -1.0)  # high inside: normals point out
    exact = _ellipsoid_area(*radii)
    assert abs(m.area() - exact) / exact < 0.01, (m.area(), exact)
    vol_ref = 4 / 3 * np.pi * np.prod(radii)
    assert abs(_signed_volume(m) - vol_ref) / vol_ref < 0.02
    assert m.is_watertight()
    # per-vertex normals agree with the face winding
    v = m.vertices
    a, b, c = (v[m.faces[:, i]] for i in range(3))
    face_n = np.cross(b - a, c - a)
    vert_n = m.normals[m.faces].mean(axis=1)
    assert np.mean(np.einsum("ij,ij->i", face_n, vert_n) > 0) > 0.99


def test_spacing_origin_and_dtypes() -> None:
    vol = datasets.sphere((32, 32, 32))
    base = voxcast.marching_cubes(vol, 10.0)
    scaled = voxcast.marching_cubes(vol, 10.0, spacing=(2.0, 1.0, 0.5), origin=(100.0, 0.0, -1.0))
    np.testing.assert_allclose(
        scaled.vertices, base.vertices * [0.5, 1.0, 2.0] + [-1.0, 0.0, 100.0], rtol=1e-5, atol=1e-4
    )
    for dtype in ("uint8", "uint16", "int16", "float64", "int32"):
        m = voxcast.marching_cubes((vol * 4).astype(dtype), 40.5)
        assert m.num_faces > 0 and m.is_watertight(), dtype
    assert voxcast.marching_cubes(vol, 1e6).num_faces == 0
    assert voxcast.marching_cubes(np.asfortranarray(vol), 10.0).num_faces == base.num_faces
    with pytest.raises(ValueError, match="3-D"):
        voxcast.marching_cubes(vol[0], 10.0)
    with pytest.raises(ValueError, match="finite"):
        voxcast.marching_cubes(vol, float("nan"))


@pytest.mark.parametrize("ext", [".ply", ".obj", ".glb"])
def test_mesh_files_roundtrip_through_trimesh(tmp_path: Path, ext: str) -> None:
    import trimesh

    m = voxcast.marching_cubes(-datasets.sphere((24, 24, 24)), -8.0)
    path = m.save(tmp_path / f"s{ext}")
    loaded = trimesh.load(path, force="mesh", process=False)
    assert len(loaded.vertices) == m.num_vertices and len(loaded.faces) == m.num_faces
    np.testing.assert_allclose(np.asarray(loaded.vertices), m.vertices, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(loaded.faces), m.faces)
    assert loaded.is_watertight
    assert abs(loaded.volume - _signed_volume(m)) < 1e-3 * abs(_signed_volume(m))


def test_vtp_reads_in_vtk(tmp_path: Path) -> None:
    vtk = pytest.importorskip("vtkmodules.vtkIOXML")
    from vtkmodules.util.numpy_support import vtk_to_numpy

    m = voxcast.marching_cubes(datasets.sphere((24, 24, 24)), 8.0)
    path = m.save(tmp_path / "s.vtp")
    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    poly = reader.GetOutput()
    assert poly.GetNumberOfPoints() == m.num_vertices and poly.GetNumberOfPolys() == m.num_faces
    np.testing.assert_allclose(vtk_to_numpy(poly.GetPoints().GetData()), m.vertices, atol=1e-6)
    np.testing.assert_allclose(vtk_to_numpy(poly.GetPointData().GetNormals()), m.normals, atol=1e-6)


def test_stl_for_printing_welds_back_to_the_same_closed_surface(tmp_path: Path) -> None:
    import trimesh

    m = voxcast.marching_cubes(-datasets.sphere((24, 24, 24)), -8.0)
    path = m.save(tmp_path / "s.stl")
    assert path.stat().st_size == 84 + 50 * m.num_faces
    assert not path.read_bytes().startswith(b"solid")  # binary, not ASCII STL
    loaded = trimesh.load(path, force="mesh")  # trimesh merges the unwelded corners
    assert len(loaded.faces) == m.num_faces and len(loaded.vertices) == m.num_vertices
    assert loaded.is_watertight and loaded.is_winding_consistent
    assert abs(loaded.volume - _signed_volume(m)) < 1e-4 * abs(_signed_volume(m))
    assert abs(loaded.area - m.area()) < 1e-4 * m.area()
    # The facet normals point out of the solid, as its winding does.
    raw = np.frombuffer(
        path.read_bytes()[84:], dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]
    )
    centre = raw["v"].mean(axis=1) - raw["v"].reshape(-1, 3).mean(axis=0)
    assert np.all(np.einsum("ij,ij->i", raw["n"], centre) > 0)
    assert np.allclose(np.linalg.norm(raw["n"], axis=1), 1.0, atol=1e-5)


def test_empty_mesh_saves_and_bad_extension(tmp_path: Path) -> None:
    empty = voxcast.marching_cubes(np.zeros((4, 4, 4), np.uint8), 3.0)
    assert empty.num_faces == 0 and empty.area() == 0.0
    for ext in (".ply", ".obj", ".glb", ".vtp", ".stl"):
        assert empty.save(tmp_path / f"e{ext}").stat().st_size > 0
    with pytest.raises(ValueError, match="unknown mesh format"):
        empty.save(tmp_path / "e.off")
    assert not (tmp_path / "e.off").exists()


def test_enclosed_volume_bounds_and_open_surfaces() -> None:
    """Mesh.volume against the analytic ball and its sign for a cavity; an open surface
    encloses nothing; bounds against the sphere's extent."""
    r = 20.0
    vol = datasets.sphere((56, 56, 56))  # distance from the centre
    ball = voxcast.marching_cubes(-vol, -r)  # values above the level inside
    analytic = 4 / 3 * np.pi * r**3
    assert abs(ball.volume() - analytic) / analytic < 0.01
    cavity = voxcast.marching_cubes(vol, r)  # the same sphere, enclosing values below
    assert cavity.volume() == pytest.approx(-ball.volume(), rel=1e-9)
    (lo, hi) = ball.bounds()
    centre = 27.5
    assert np.allclose(lo, centre - r, atol=0.2) and np.allclose(hi, centre + r, atol=0.2)
    cut = voxcast.marching_cubes(-vol[:, :, :28], -r)  # half a ball: open at x = 27
    assert not cut.is_watertight()
    with pytest.raises(ValueError, match="not closed"):
        cut.volume()
    with pytest.raises(ValueError, match="no bounds"):
        voxcast.Mesh().bounds()


def test_unused_vertices_are_dropped_and_faces_renumbered() -> None:
    """The store paths' clean-up of whole meshes (native): unused vertices go with their
    normals, the rest keep their order; a mesh using all of them comes back as it is."""
    from voxcast.iso import _drop_unreferenced

    v = np.arange(15, dtype=np.float32).reshape(5, 3)
    n = -v
    m = voxcast.Mesh(vertices=v, faces=np.array([[4, 2, 0], [0, 2, 4]]), normals=n)
    d = _drop_unreferenced(m)
    np.testing.assert_array_equal(d.vertices, v[[0, 2, 4]])
    np.testing.assert_array_equal(d.normals, n[[0, 2, 4]])
    np.testing.assert_array_equal(d.faces, [[2, 1, 0], [0, 1, 2]])
    full = voxcast.Mesh(vertices=v[:3], faces=np.array([[0, 1, 2]]), normals=n[:3])
    assert _drop_unreferenced(full) is full


def test_closed_surfaces_cap_the_region_above_the_level_at_the_boundary(tmp_path: Path) -> None:
    """closed=True: a ball of radius 10 whose centre lies 4 voxels inside the x = 0 face is cut
    by it; closed, the mesh is watertight (edge-manifold, consistently wound, also through
    trimesh and an STL round trip) and encloses the analytic volume of the ball's part inside
    the box (area: the sphere minus its cap, plus the disk), the caps within 1/100 of a voxel
    outside the face. Stores (3-D, a fractional cut of a 4-D one, half resolution) give the
    same as the array; a named index is refused."""
    import math

    import trimesh

    n = 32
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float32)
    field = (100 - ((z - 16) ** 2 + (y - 16) ** 2 + (x - 4) ** 2)).astype(np.float32)
    level = 0.5
    r = math.sqrt(100 - level)
    cap_h = r - 4.0  # the part of the ball beyond x = 0
    want_volume = 4 / 3 * math.pi * r**3 - math.pi * cap_h**2 * (3 * r - cap_h) / 3
    want_area = 4 * math.pi * r**2 - 2 * math.pi * r * cap_h + math.pi * (r**2 - 16.0)
    opened = voxcast.marching_cubes(field, level)
    assert not opened.is_watertight()
    m = voxcast.marching_cubes(field, level, closed=True)
    assert m.is_watertight()
    assert m.volume() == pytest.approx(want_volume, rel=0.01)
    assert m.area() == pytest.approx(want_area, rel=0.01)
    lo, hi = m.bounds()
    assert -0.01 < lo[0] < 0 and hi[0] == pytest.approx(4 + r, abs=0.1)
    tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume == pytest.approx(m.volume(), rel=1e-6) and tm.volume > 0
    m.save(tmp_path / "ball.stl")
    assert trimesh.load(tmp_path / "ball.stl").is_watertight
    # Normals on the cap point out of the volume (-x), like the rest of the surface.
    on_cap = m.vertices[:, 0] < 0
    assert on_cap.sum() > 50 and (m.normals[on_cap, 0] < -0.9).all()

    # A smooth random field reaching every face, anisotropic spacing and an origin: closed,
    # it encloses the fraction of the box above the level.
    rng = np.random.default_rng(0)
    from scipy import ndimage

    r3 = ndimage.gaussian_filter(rng.random((20, 24, 28)), 2).astype(np.float32)
    lvl = float(np.median(r3)) + 1e-4
    c = voxcast.marching_cubes(r3, lvl, closed=True, spacing=(1, 2, 0.5), origin=(3, 4, 5))
    assert c.is_watertight()
    box = 19 * 23 * 27 * (1 * 2 * 0.5)
    assert c.volume() == pytest.approx(box * float((r3 > lvl).mean()), rel=0.03)

    # Stores give the array's mesh; a fractional cut the interpolated array's.
    store = voxcast.convert(field, tmp_path / "b.zarr", progress=False)
    s = store.isosurface(level, closed=True)
    np.testing.assert_array_equal(s.faces, m.faces)
    np.testing.assert_allclose(s.vertices, m.vertices, atol=1e-5)
    assert store.last_query is not None and store.last_query["closed"]
    field4 = np.stack([field, np.roll(field, 3, axis=1)])
    s4 = voxcast.convert(field4, tmp_path / "f.zarr", progress=False)
    blend = (0.75 * field4[0] + 0.25 * field4[1]).astype(np.float32)
    got = s4.isosurface(level, cut={"t": 0.25}, closed=True)
    want = voxcast.marching_cubes(blend, level, closed=True)
    assert got.is_watertight() and got.num_faces == want.num_faces
    np.testing.assert_allclose(got.vertices, want.vertices, atol=1e-4)
    half = store.isosurface(level, closed=True, resolution="half")
    want_half = voxcast.marching_cubes(
        field[1::2, 1::2, 1::2], level, closed=True, spacing=(2, 2, 2), origin=(1, 1, 1)
    )
    assert half.is_watertight() and half.num_faces == want_half.num_faces
    store.build_index("2n")
    with pytest.raises(ValueError, match="closed surfaces are extracted plane by plane"):
        store.isosurface(level, closed=True, index="2n")
    assert store.isosurface(level, closed=True).num_faces == m.num_faces  # auto: no index
    # A level above the data: empty; below every value: the volume's box.
    assert voxcast.marching_cubes(field, 1e6, closed=True).num_faces == 0
    assert store.isosurface(1e6, closed=True).num_faces == 0
    box = voxcast.marching_cubes(field, -1e6, closed=True)
    assert box.is_watertight() and box.volume() == pytest.approx(31**3, rel=0.01)
    assert store.isosurface(-1e6, closed=True).num_faces == box.num_faces
    # Any scale of the data: the same surface, unit normals (the border was 100 spans below
    # the data in data units, so caps drifted out and gradients overflowed near 1e37).
    ramp = np.mgrid[0:8, 0:9, 0:10][2].astype(np.float32)
    unit_scale = voxcast.marching_cubes(ramp, 4.5, closed=True)
    for scale in (1e-30, 1e18, 1e37):
        big = voxcast.marching_cubes(ramp * np.float32(scale), 4.5 * scale, closed=True)
        assert big.volume() == pytest.approx(unit_scale.volume(), rel=1e-4), scale
        np.testing.assert_allclose(np.linalg.norm(big.normals, axis=1), 1.0, atol=1e-5)
