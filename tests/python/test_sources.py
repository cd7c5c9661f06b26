"""Tests for voxcast.sources: every input format against NumPy slicing of the original."""

from __future__ import annotations

import gzip
import os
import shutil
import sys
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voxcast import sources
from voxcast.sources import Source, iter_boxes, open_source

RNG = np.random.default_rng(20240601)
A3_U16 = RNG.integers(0, 65535, size=(5, 6, 7), dtype=np.uint16)
A3_U8 = RNG.integers(0, 255, size=(4, 9, 5), dtype=np.uint8)
A3_I16 = RNG.integers(-30000, 30000, size=(6, 5, 4), dtype=np.int16)
A3_F32 = RNG.random((7, 5, 6), dtype=np.float32)
A4_F32 = RNG.random((3, 4, 5, 6), dtype=np.float32)
A4_F64 = RNG.random((2, 3, 4, 5))


def box_strategy(shape: tuple[int, ...]) -> st.SearchStrategy[tuple[slice, ...]]:
    """Random boxes (possibly empty) inside ``shape``."""

    def axis(n: int) -> st.SearchStrategy[slice]:
        return st.tuples(st.integers(0, n), st.integers(0, n)).map(
            lambda ab: slice(min(ab), max(ab))
        )

    return st.tuples(*(axis(n) for n in shape))


# --------------------------------------------------------------------------------------
# building one small file / object of every format
# --------------------------------------------------------------------------------------

Opener = Callable[[], Source]


def _nifti(path: Path, data_ijk: np.ndarray, zooms: tuple[float, ...], **kw: Any) -> None:
    import nibabel as nib

    affine = np.diag([*zooms[:3], 1.0])
    affine[:3, 3] = [10.0, -20.0, 30.0]
    img = nib.Nifti1Image(data_ijk, affine)
    img.header.set_zooms(zooms)
    for k, v in kw.items():
        getattr(img, k)(v)
    nib.save(img, str(path))


def build_cases(root: Path) -> dict[str, tuple[Opener, np.ndarray]]:
    """name -> (opener, expected array in voxcast order)."""
    import dask.array as da
    import h5py
    import nibabel as nib
    import nrrd
    import tifffile
    import xarray as xr
    import zarr

    cases: dict[str, tuple[Opener, np.ndarray]] = {}

    def add(name: str, expected: np.ndarray, obj: Any, **kw: Any) -> None:
        cases[name] = (lambda: open_source(obj, **kw), expected)

    # in-memory objects
    add("numpy", A3_U16, A3_U16)
    add("numpy-fortran", A3_F32, np.asfortranarray(A3_F32))
    strided = A4_F32[:, ::-1, :, ::2]
    add("numpy-strided", strided, strided)
    add("numpy-bigendian", A3_U16, A3_U16.astype(">u2"))
    mm_path = root / "memmap.bin"
    mm = np.memmap(mm_path, dtype=np.int16, mode="w+", shape=A3_I16.shape)
    mm[:] = A3_I16
    mm.flush()
    add("memmap", A3_I16, np.memmap(mm_path, dtype=np.int16, mode="r", shape=A3_I16.shape))
    add("dask", A4_F32, da.from_array(A4_F32, chunks=(2, 3, 2, 4)))
    xda = xr.DataArray(A4_F64, dims=("t", "z", "y", "x"))
    add("xarray", A4_F64, xda)
    add("xarray-dataset", A3_U8, xr.Dataset({"v": (("z", "y", "x"), A3_U8)}), variable="v")

    # .npy
    np.save(root / "c.npy", A3_U16)
    np.save(root / "f.npy", np.asfortranarray(A4_F32))
    add("npy", A3_U16, root / "c.npy")
    add("npy-fortran", A4_F32, str(root / "f.npy"))

    # raw
    A3_U16.tofile(root / "c.raw")
    add("raw-c", A3_U16, root / "c.raw", shape=A3_U16.shape, dtype="uint16")
    (root / "f.bin").write_bytes(A3_F32.tobytes(order="F"))
    add("raw-f", A3_F32, root / "f.bin", shape=A3_F32.shape, dtype="float32", order="F")
    (root / "be.dat").write_bytes(b"H" * 17 + A3_I16.astype(">i2").tobytes())
    add("raw-bigendian", A3_I16, root / "be.dat", shape=A3_I16.shape, dtype=">i2", offset=17)
    (root / "u8.img").write_bytes(A3_U8.tobytes())
    add("raw-img", A3_U8, root / "u8.img", shape=A3_U8.shape, dtype=np.uint8)

    # NIfTI: the file holds data_ijk; voxcast order is its transpose
    _nifti(root / "a.nii", A3_U16.T, (2.0, 3.0, 4.0))
    add("nifti", A3_U16, root / "a.nii")
    _nifti(root / "b.nii.gz", A4_F32.T, (1.0, 1.5, 2.0, 0.5))
    add("nifti-gz-4d", A4_F32, root / "b.nii.gz")
    _nifti(root / "s.nii", (A3_F32 * 100).T, (1.0, 1.0, 1.0), set_data_dtype=np.uint8)
    scaled = np.asarray(nib.load(root / "s.nii").get_fdata()).T.astype(np.float32)
    add("nifti-scaled", scaled, root / "s.nii")
    nib.save(nib.Nifti1Pair(A3_I16.T, np.eye(4)), str(root / "pair.img"))
    add("analyze-pair", A3_I16, root / "pair.img")

    # NRRD (index_order="C": pynrrd writes the C-order array with axes reversed)
    nrrd.write(
        str(root / "a.nrrd"),
        A3_U16,
        {"encoding": "raw", "spacings": [0.5, 1.0, 2.0]},
        index_order="C",
    )
    add("nrrd-attached", A3_U16, root / "a.nrrd")
    nrrd.write(
        str(root / "d.nhdr"), A4_F32, {"encoding": "raw"}, detached_header=True, index_order="C"
    )
    add("nrrd-detached", A4_F32, root / "d.nhdr")
    nrrd.write(str(root / "g.nrrd"), A3_I16, {"encoding": "gzip"}, index_order="C")
    add("nrrd-gzip", A3_I16, root / "g.nrrd")
    header = (
        "NRRD0004\n# hand-written\ntype: short\ndimension: 3\n"
        f"sizes: {A3_I16.shape[2]} {A3_I16.shape[1]} {A3_I16.shape[0]}\n"
        "endian: big\nencoding: raw\nline skip: 1\nbyte skip: 3\n"
        "space directions: (0.5,0,0) (0,0.25,0) (0,0,2)\nspace origin: (1,2,3)\n\n"
    )
    (root / "be.nrrd").write_bytes(
        header.encode() + b"junk line\n" + b"xyz" + A3_I16.astype(">i2").tobytes()
    )
    add("nrrd-bigendian-skips", A3_I16, root / "be.nrrd")

    # HDF5
    with h5py.File(root / "one.h5", "w") as f:
        f.create_dataset("grp/vol", data=A3_F32, chunks=(2, 3, 3), compression="gzip")
    add("hdf5-single", A3_F32, root / "one.h5")
    with h5py.File(root / "two.hdf5", "w") as f:
        f.create_dataset("a", data=A3_U16)
        f.create_dataset("b/c", data=A4_F32.astype(">f4"), chunks=(1, 2, 5, 6))
    add("hdf5-dataset", A4_F32, root / "two.hdf5", dataset="/b/c")
    add("hdf5-colon-syntax", A3_U16, f"{root / 'two.hdf5'}:/a")
    h5 = h5py.File(root / "two.hdf5", "r")
    add("h5py-object", A3_U16, h5["a"])

    # Zarr v3
    z = zarr.create_array(
        store=root / "arr.zarr",
        shape=A3_U16.shape,
        chunks=(2, 4, 3),
        dtype="uint16",
        dimension_names=("z", "y", "x"),
    )
    z[:] = A3_U16
    add("zarr-array", A3_U16, root / "arr.zarr")
    add("zarr-object", A3_U16, zarr.open_array(root / "arr.zarr", mode="r"))
    g = zarr.open_group(root / "grp", mode="w")  # no .zarr suffix: detected by zarr.json
    g.create_array("levels/0", shape=A4_F32.shape, chunks=(1, 2, 5, 3), dtype="float32")[:] = A4_F32
    g.create_array("other", shape=(3, 3), dtype="uint8")
    add("zarr-group", A4_F32, root / "grp", dataset="levels/0")

    # NetCDF
    ds = xr.Dataset(
        {"temp": (("t", "z", "y", "x"), A4_F32), "label": (("x",), np.arange(6.0))},
        coords={"x": 10.0 + 0.5 * np.arange(6), "z": np.arange(4) * 2.0},
    )
    ds.to_netcdf(root / "a.nc", engine="h5netcdf")
    add("netcdf4", A4_F32, root / "a.nc")
    xr.Dataset({"v": (("z", "y", "x"), A3_I16)}).to_netcdf(
        root / "n3.cdf", engine="scipy", format="NETCDF3_64BIT"
    )
    add("netcdf3", A3_I16, root / "n3.cdf")

    # TIFF
    tifffile.imwrite(root / "stack.tif", A3_U16)
    add("tiff-multipage", A3_U16, root / "stack.tif")
    for plane in A3_U8:
        tifffile.imwrite(root / "appended.tiff", plane, append=True)
    add("tiff-appended-pages", A3_U8, root / "appended.tiff")
    tifffile.imwrite(root / "single.tif", A3_F32[0])
    add("tiff-single-page", A3_F32[:1], root / "single.tif")
    tdir = root / "tiffdir"
    tdir.mkdir()
    for i, plane in enumerate(A3_I16):
        tifffile.imwrite(tdir / f"z{2 * i}.tif", plane)  # z0, z2, ..., z10
    add("tiff-directory", A3_I16, tdir)

    return cases


@pytest.fixture(scope="module")
def opened(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[dict[str, tuple[Source, np.ndarray]]]:
    root = tmp_path_factory.mktemp("formats")
    cases = build_cases(root)
    out = {name: (opener(), expected) for name, (opener, expected) in cases.items()}
    yield out
    for src, _ in out.values():
        src.close()


CASE_NAMES = [
    "numpy", "numpy-fortran", "numpy-strided", "numpy-bigendian", "memmap", "dask", "xarray",
    "xarray-dataset", "npy", "npy-fortran", "raw-c", "raw-f", "raw-bigendian", "raw-img",
    "nifti", "nifti-gz-4d", "nifti-scaled", "analyze-pair", "nrrd-attached", "nrrd-detached",
    "nrrd-gzip", "nrrd-bigendian-skips", "hdf5-single", "hdf5-dataset", "hdf5-colon-syntax",
    "h5py-object", "zarr-array", "zarr-object", "zarr-group", "netcdf4", "netcdf3",
    "tiff-multipage", "tiff-appended-pages", "tiff-single-page", "tiff-directory",
]  # fmt: skip


def test_every_case_is_listed(tmp_path: Path) -> None:
    assert sorted(build_cases(tmp_path)) == sorted(CASE_NAMES)


@pytest.mark.parametrize("case", CASE_NAMES)
def test_full_read(opened: dict[str, tuple[Source, np.ndarray]], case: str) -> None:
    src, expected = opened[case]
    assert isinstance(src, Source)
    assert src.shape == expected.shape
    assert src.dtype == expected.dtype.newbyteorder("=")
    assert src.dtype.isnative
    out = src.read(src.full_box)
    assert out.dtype == src.dtype and out.flags.c_contiguous and out.flags.writeable
    np.testing.assert_array_equal(out, expected)
    assert src.name and isinstance(src.name, str)


@pytest.mark.parametrize("case", CASE_NAMES)
@settings(max_examples=12, deadline=None)
@given(data=st.data())
def test_random_boxes(
    opened: dict[str, tuple[Source, np.ndarray]], case: str, data: st.DataObject
) -> None:
    src, expected = opened[case]
    box = data.draw(box_strategy(src.shape))
    out = src.read(box)
    assert out.shape == tuple(s.stop - s.start for s in box)
    assert out.dtype == src.dtype
    assert out.flags.c_contiguous
    np.testing.assert_array_equal(out, expected[box])


# --------------------------------------------------------------------------------------
# metadata
# --------------------------------------------------------------------------------------


def test_nifti_axis_reversal_and_geometry(tmp_path: Path) -> None:
    import nibabel as nib

    data_ijk = RNG.integers(0, 255, size=(7, 5, 3), dtype=np.uint8)
    _nifti(tmp_path / "x.nii.gz", data_ijk, (2.0, 3.0, 4.0))
    with open_source(tmp_path / "x.nii.gz") as src:
        assert src.shape == (3, 5, 7)
        assert src.dims == ("z", "y", "x")
        assert src.spacing == (4.0, 3.0, 2.0)
        assert src.origin == (30.0, -20.0, 10.0)
        assert src.dtype == np.uint8
        assert "NIfTI" in src.name and "x.nii.gz" in src.name
        np.testing.assert_array_equal(src.read(), nib.load(tmp_path / "x.nii.gz").get_fdata().T)
        np.testing.assert_array_equal(
            src.read((slice(1, 3), slice(0, 2), slice(4, 7))), data_ijk[4:7, 0:2, 1:3].T
        )


# Affines whose voxel axes run against or across the world axes (RAS+): radiological LAS,
# a sagittal acquisition with permuted axes, and both with a 4th (time) axis.
REORIENTED_AFFINES = {
    "LAS": [[-2.0, 0, 0, 90.0], [0, 2.0, 0, -126.0], [0, 0, 2.0, -72.0]],
    "permuted": [[0, 0, -1.5, 60.0], [2.0, 0, 0, -100.0], [0, -0.5, 0, 40.0]],
    "flipped-all": [[-1.0, 0, 0, 5.0], [0, -3.0, 0, 6.0], [0, 0, -0.25, 7.0]],
}


@pytest.mark.parametrize("name", sorted(REORIENTED_AFFINES))
@pytest.mark.parametrize("four_d", [False, True])
def test_nifti_voxel_axes_are_presented_in_the_world_frame(
    tmp_path: Path, name: str, four_d: bool
) -> None:
    """The presented grid equals nibabel's closest canonical (RAS+) image, sample for sample,
    and its spacing and origin place every voxel where the file's affine does."""
    import nibabel as nib

    affine = np.eye(4)
    affine[:3] = REORIENTED_AFFINES[name]
    shape = (7, 5, 3, 2) if four_d else (7, 5, 3)
    data = RNG.integers(0, 255, size=shape, dtype=np.uint8)
    img = nib.Nifti1Image(data, affine)
    if four_d:
        img.header.set_zooms((*np.abs(affine[:3, :3]).sum(axis=0), 0.5))
    path = tmp_path / f"{name}.nii.gz"
    nib.save(img, str(path))
    canon = nib.as_closest_canonical(nib.load(str(path)))
    assert nib.aff2axcodes(canon.affine) == ("R", "A", "S")
    want = np.asarray(canon.dataobj).T  # (t,) z, y, x
    with open_source(path) as src:
        assert src.shape == want.shape
        np.testing.assert_array_equal(src.read(), want)
        box = tuple(slice(n // 3, max(n // 3 + 1, n - 1)) for n in want.shape)
        np.testing.assert_array_equal(src.read(box), want[box])
        sp = src.spacing[-3:][::-1]  # x, y, z
        org = src.origin[-3:][::-1]
        np.testing.assert_allclose(np.diag(canon.affine)[:3], sp)
        np.testing.assert_allclose(canon.affine[:3, 3], org)
        # Independently: voxel (i, j, k) of the file lies at affine @ (i, j, k, 1); find it
        # in the presented grid at (world - origin) / spacing.
        for ijk in [(0, 0, 0), (6, 4, 2), (3, 1, 2)]:
            world = (affine @ [*ijk, 1.0])[:3]
            x, y, z = np.rint((world - np.array(org)) / np.array(sp)).astype(int)
            got = src.read()[(0, z, y, x) if four_d else (z, y, x)]
            assert got == data[(*ijk, 0) if four_d else ijk]
        assert src.dims == (("t",) if four_d else ()) + ("z", "y", "x")
        assert "reoriented" in src.name
        if four_d:
            assert src.spacing[0] == 0.5 and src.origin[0] == 0.0


def test_nifti_ras_stays_as_stored_and_oblique_warns(tmp_path: Path) -> None:
    import nibabel as nib

    data = RNG.integers(0, 255, size=(4, 3, 2), dtype=np.uint8)
    nib.save(nib.Nifti1Image(data, np.diag([1.0, 2.0, 3.0, 1.0])), str(tmp_path / "ras.nii"))
    with open_source(tmp_path / "ras.nii") as src:
        assert "reoriented" not in src.name
        np.testing.assert_array_equal(src.read(), data.T)
    # Slices tilted 5° about z, the y axis reversed: placed along the closest world axes (the
    # grid as_closest_canonical orders), step lengths as spacing, the angle in the warning.
    c, s_ = np.cos(np.radians(5)), np.sin(np.radians(5))
    oblique = np.array(
        [[2 * c, 3 * s_, 0, 1.0], [2 * s_, -3 * c, 0, 2.0], [0, 0, 1.5, 3.0], [0, 0, 0, 1]]
    )
    nib.save(nib.Nifti1Image(data, oblique), str(tmp_path / "obl.nii"))
    with pytest.warns(UserWarning, match=r"5\.00° off the world axes"):
        src = open_source(tmp_path / "obl.nii")
    canon_img = nib.as_closest_canonical(nib.load(str(tmp_path / "obl.nii")))
    canon = np.asarray(canon_img.dataobj)
    with src:
        np.testing.assert_array_equal(src.read(), canon.T)
        np.testing.assert_allclose(src.spacing, (1.5, 3.0, 2.0))
        # y reversed: the presented first row is the file's last (index 2), at the affine's
        # position of voxel (0, 2, 0), which the tilt moves along x too.
        np.testing.assert_allclose(src.origin, (oblique @ [0, 2, 0, 1])[:3][::-1])
        np.testing.assert_allclose(src.origin, canon_img.affine[:3, 3][::-1])
    # Two voxel axes along one world axis: no placement at all.
    degenerate = np.array([[1.0, 1.0, 0, 0], [0.1, 0.1, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1]])
    nib.save(nib.Nifti1Image(data, degenerate), str(tmp_path / "deg.nii"))
    with pytest.warns(UserWarning, match="degenerate"), open_source(tmp_path / "deg.nii") as d:
        assert d.origin is None
        np.testing.assert_array_equal(d.read(), data.T)


def test_nrrd_negative_directions_are_presented_ascending(tmp_path: Path) -> None:
    import nrrd

    data = RNG.integers(0, 60000, size=(3, 4, 5), dtype=np.uint16)  # z, y, x (C order)
    header = {
        "encoding": "raw",
        "space": "left-posterior-superior",
        # x steps -0.5 from 10, y +2 from -4, z -1 from 3 (fastest axis first)
        "space directions": [[-0.5, 0, 0], [0, 2.0, 0], [0, 0, -1.0]],
        "space origin": [10.0, -4.0, 3.0],
    }
    nrrd.write(str(tmp_path / "n.nrrd"), data, header, index_order="C")
    with open_source(tmp_path / "n.nrrd") as src:
        np.testing.assert_array_equal(src.read(), data[::-1, :, ::-1])
        assert src.spacing == (1.0, 2.0, 0.5)
        assert src.origin == (1.0, -4.0, 8.0)  # z: 3 - 2, x: 10 - 4 * 0.5
        np.testing.assert_array_equal(
            src.read((slice(0, 1), slice(1, 3), slice(0, 2))), data[::-1, :, ::-1][0:1, 1:3, 0:2]
        )


def test_xarray_descending_coordinates_are_presented_ascending() -> None:
    import xarray as xr

    data = RNG.random((3, 4, 5), dtype=np.float32)
    da = xr.DataArray(
        data,
        dims=("z", "lat", "lon"),
        coords={"z": [0.0, 1.0, 2.0], "lat": [60.0, 30.0, 0.0, -30.0], "lon": np.arange(5.0)},
    )
    src = open_source(da)
    np.testing.assert_array_equal(src.read(), data[:, ::-1, :])
    assert src.spacing == (1.0, 30.0, 1.0)
    assert src.origin == (0.0, -30.0, 0.0)
    assert src.dims == ("z", "lat", "lon")
    assert "lat" in src.name


def test_nifti_4d_dims(opened: dict[str, tuple[Source, np.ndarray]]) -> None:
    src, _ = opened["nifti-gz-4d"]
    assert src.dims == ("t", "z", "y", "x")
    assert src.spacing == (0.5, 2.0, 1.5, 1.0)


def test_nifti_scaled_is_float32(opened: dict[str, tuple[Source, np.ndarray]]) -> None:
    assert opened["nifti-scaled"][0].dtype == np.float32


def test_nrrd_geometry(opened: dict[str, tuple[Source, np.ndarray]]) -> None:
    src, _ = opened["nrrd-attached"]
    assert src.spacing == (2.0, 1.0, 0.5)  # NRRD lists the fastest axis (x) first
    assert src.dims == ("z", "y", "x")
    be, _ = opened["nrrd-bigendian-skips"]
    assert be.spacing == (2.0, 0.25, 0.5)
    assert be.origin == (3.0, 2.0, 1.0)
    assert opened["nrrd-detached"][0].dims == ("t", "z", "y", "x")


def test_xarray_and_netcdf_geometry(opened: dict[str, tuple[Source, np.ndarray]]) -> None:
    nc, _ = opened["netcdf4"]
    assert nc.dims == ("t", "z", "y", "x")
    assert nc.spacing == (1.0, 2.0, 1.0, 0.5)
    assert nc.origin == (0.0, 0.0, 0.0, 10.0)
    assert "temp" in nc.name
    xa, _ = opened["xarray"]
    assert xa.dims == ("t", "z", "y", "x")
    assert xa.spacing is None and xa.origin is None


def test_uneven_coords_give_unit_spacing() -> None:
    import xarray as xr

    da = xr.DataArray(A3_F32, dims=("z", "y", "x"), coords={"z": [0.0, 1.0, 3.0, 4, 5, 6, 9]})
    assert open_source(da).spacing is None
    da = da.assign_coords(y=np.linspace(0.0, 1.0, 5))
    assert open_source(da).spacing == (1.0, 0.25, 1.0)


def test_zarr_and_other_dims(opened: dict[str, tuple[Source, np.ndarray]]) -> None:
    assert opened["zarr-array"][0].dims == ("z", "y", "x")
    assert opened["zarr-group"][0].dims is None
    assert opened["npy"][0].dims is None
    assert opened["raw-c"][0].spacing is None
    assert "levels/0" in opened["zarr-group"][0].name


# --------------------------------------------------------------------------------------
# behaviour of Source / read
# --------------------------------------------------------------------------------------


def test_read_copies_numpy_input() -> None:
    arr = A3_U16.copy()
    src = open_source(arr)
    out = src.read((slice(0, 5), slice(0, 6), slice(0, 7)))
    out[0, 0, 0] += 1
    assert arr[0, 0, 0] == A3_U16[0, 0, 0]
    assert out.base is None


def test_source_is_returned_as_is() -> None:
    src = open_source(A3_U16)
    assert open_source(src) is src


def test_empty_and_none_bounds() -> None:
    src = open_source(A3_F32)
    assert src.read((slice(2, 2), slice(0, 5), slice(0, 6))).shape == (0, 5, 6)
    np.testing.assert_array_equal(
        src.read((slice(None), slice(1, None), slice(None, 3))), A3_F32[:, 1:, :3]
    )
    np.testing.assert_array_equal(src.read(), A3_F32)


@pytest.mark.parametrize(
    "box",
    [
        (slice(0, 1), slice(0, 1)),
        (slice(0, 1), slice(0, 1), slice(0, 8)),
        (slice(3, 2), slice(0, 1), slice(0, 1)),
        (slice(-1, 2), slice(0, 1), slice(0, 1)),
        (slice(0, 4, 2), slice(0, 1), slice(0, 1)),
    ],
)
def test_bad_boxes(box: tuple[slice, ...]) -> None:
    src = open_source(A3_U16)
    with pytest.raises(ValueError, match="NumPy array"):
        src.read(box)


def test_box_entries_must_be_slices() -> None:
    with pytest.raises(TypeError, match="slices"):
        open_source(A3_U16).read((0, slice(0, 1), slice(0, 1)))  # type: ignore[arg-type]


def test_context_manager_closes(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", A3_U8)
    with open_source(tmp_path / "a.npy") as src:
        assert src.read((slice(0, 1),) * 3).shape == (1, 1, 1)
    with pytest.raises(ValueError, match="closed"):
        src.read()
    src.close()  # idempotent


def test_repr_and_sizes() -> None:
    src = open_source(A4_F32)
    assert src.ndim == 4 and src.size == A4_F32.size and src.nbytes == A4_F32.nbytes
    assert "shape=(3, 4, 5, 6)" in repr(src)


def test_content_sniffing_and_raw_fallback(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", A3_U16)
    shutil.copy(tmp_path / "a.npy", tmp_path / "a.data")
    np.testing.assert_array_equal(open_source(tmp_path / "a.data").read(), A3_U16)
    (tmp_path / "v.vol").write_bytes(A3_U8.tobytes())
    src = open_source(tmp_path / "v.vol", shape=A3_U8.shape, dtype="u1")
    np.testing.assert_array_equal(src.read(), A3_U8)
    with pytest.raises(ValueError, match="unrecognised file format"):
        open_source(tmp_path / "v.vol")


def test_nrrd_gzip_detached(tmp_path: Path) -> None:
    import nrrd

    nrrd.write(
        str(tmp_path / "g.nhdr"),
        A3_F32,
        {"encoding": "gzip"},
        detached_header=True,
        index_order="C",
    )
    np.testing.assert_array_equal(open_source(tmp_path / "g.nhdr").read(), A3_F32)


def test_tiff_directory_natural_order(tmp_path: Path) -> None:
    import tifffile

    names = ["s1.tif", "s2.tif", "s10.tif", "s11.tiff", "s100.tif"]
    planes = RNG.integers(0, 200, size=(len(names), 4, 3), dtype=np.uint8)
    for name, plane in zip(names[::-1], planes[::-1], strict=True):
        tifffile.imwrite(tmp_path / name, plane)
    (tmp_path / "notes.txt").write_text("ignored")
    src = open_source(tmp_path)
    np.testing.assert_array_equal(src.read(), planes)


def test_hdf5_picks_the_only_multidimensional_dataset(tmp_path: Path) -> None:
    import h5py

    with h5py.File(tmp_path / "a.h5", "w") as f:
        f["x"] = np.arange(7.0)
        f["vol"] = A3_U8
    with open_source(tmp_path / "a.h5") as src:
        np.testing.assert_array_equal(src.read(), A3_U8)


# --------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["missing.nii.gz", "missing.raw", "missing", "m.h5:/ds", "d.zarr"])
def test_missing_path(tmp_path: Path, name: str) -> None:
    with pytest.raises(FileNotFoundError, match=r"missing|m\.h5|d\.zarr"):
        open_source(tmp_path / name)


def test_missing_nrrd_data_file(tmp_path: Path) -> None:
    import nrrd

    nrrd.write(str(tmp_path / "d.nhdr"), A3_U8, {"encoding": "raw"}, detached_header=True)
    for f in tmp_path.iterdir():
        if f.suffix != ".nhdr":
            f.unlink()
    with pytest.raises(FileNotFoundError, match="data file"):
        open_source(tmp_path / "d.nhdr")


def test_raw_needs_shape_and_dtype(tmp_path: Path) -> None:
    path = tmp_path / "x.raw"
    path.write_bytes(bytes(10))
    with pytest.raises(ValueError, match=r"raw file .*x\.raw needs shape= and dtype="):
        open_source(path)
    with pytest.raises(ValueError, match="needs shape= and dtype="):
        open_source(path, shape=(10,))


def test_raw_size_mismatch(tmp_path: Path) -> None:
    path = tmp_path / "x.raw"
    path.write_bytes(bytes(100))
    with pytest.raises(ValueError, match=r"x\.raw.*expected 120 bytes.*has 100 bytes"):
        open_source(path, shape=(2, 3, 5), dtype="<u2", offset=60)
    with pytest.raises(ValueError, match=r"expected 90 bytes.*has 100 bytes"):
        open_source(path, shape=(3, 3, 10), dtype="u1")


def test_raw_bad_order(tmp_path: Path) -> None:
    path = tmp_path / "x.raw"
    path.write_bytes(bytes(8))
    with pytest.raises(ValueError, match="order"):
        open_source(path, shape=(2, 2, 2), dtype="u1", order="K")


@pytest.mark.parametrize("dtype", ["complex64", "timedelta64[s]", "U3", "int16,int16"])
def test_unsupported_dtype(tmp_path: Path, dtype: str) -> None:
    arr = np.zeros((2, 3, 4), dtype=dtype)
    with pytest.raises(TypeError, match=r"unsupported dtype.*uint8, uint16, int16, float32"):
        open_source(arr)
    arr.tofile(tmp_path / "x.raw")
    with pytest.raises(TypeError, match=r"x\.raw.*unsupported dtype"):
        open_source(tmp_path / "x.raw", shape=arr.shape, dtype=dtype)


@pytest.mark.parametrize(
    ("dtype", "read_as"),
    [
        ("bool", "uint8"),
        ("int8", "int16"),
        ("float16", "float32"),
        ("uint32", "float64"),
        ("int32", "float64"),
        ("uint64", "float64"),
        (">i8", "float64"),
    ],
)
def test_promoted_dtype(tmp_path: Path, dtype: str, read_as: str) -> None:
    """Types without a store type of their own read through a wider one, values unchanged."""
    rng = np.random.default_rng(3)
    arr = (rng.random((3, 4, 5)) * 100).astype(dtype)
    if np.dtype(dtype).kind == "i":
        arr = (arr - 50).astype(dtype)
    for src in (
        open_source(arr),
        open_source(_save(tmp_path / "x.npy", arr)),
        open_source(_raw(tmp_path / "x.raw", arr), shape=arr.shape, dtype=dtype),
    ):
        with src:
            assert src.dtype == np.dtype(read_as)
            assert src.file_dtype == np.dtype(dtype).newbyteorder("=")
            out = src.read()
            assert out.dtype == np.dtype(read_as)
            assert np.array_equal(out, arr.astype(read_as))
            assert np.array_equal(out.astype(np.float64), arr.astype(np.float64))


def _save(path: Path, arr: np.ndarray) -> Path:
    np.save(path, arr)
    return path


def _raw(path: Path, arr: np.ndarray) -> Path:
    arr.tofile(path)
    return path


@pytest.mark.parametrize("value", [2**53, -(2**53), 2**63 - 1])
def test_wide_integers_beyond_float64_are_refused(value: int) -> None:
    arr = np.zeros((3, 4, 5), np.int64)
    arr[1, 2, 3] = value
    src = open_source(arr)
    # A box without it reads; the one with it names the value and where it is.
    assert not src.read((slice(0, 1), slice(None), slice(None))).any()
    with pytest.raises(ValueError, match=rf"integer {value} at index \(1, 2, 3\).*2\*\*53"):
        src.read()


def test_promoted_dtypes_in_files(tmp_path: Path) -> None:
    import h5py

    labels = np.arange(60, dtype=np.int32).reshape(3, 4, 5) * 1000
    _nifti(tmp_path / "i.nii", labels, (1.0, 1.0, 1.0))
    with open_source(tmp_path / "i.nii") as src:
        assert src.file_dtype == np.int32
        assert np.array_equal(src.read(), labels.transpose(2, 1, 0))
    with h5py.File(tmp_path / "i.h5", "w") as f:
        f["v"] = labels.astype(np.int64)
    with open_source(tmp_path / "i.h5") as src:
        assert src.file_dtype == np.int64
        assert np.array_equal(src.read(), labels)
    # dtype= checks the file's own type, not the type it reads as.
    with pytest.raises(ValueError, match="has dtype int64, but dtype=float64"):
        open_source(tmp_path / "i.h5", dtype="float64")


@pytest.mark.parametrize("obj", [[1, 2, 3], 3.0, {"a": 1}, object()])
def test_unsupported_object(obj: Any) -> None:
    with pytest.raises(TypeError, match="cannot open"):
        open_source(obj)


def test_ambiguous_hdf5(tmp_path: Path) -> None:
    import h5py

    with h5py.File(tmp_path / "two.h5", "w") as f:
        f["first"] = A3_U8
        f["grp/second"] = A3_U16
    with pytest.raises(ValueError, match=r"two\.h5.*dataset=.*/first.*/grp/second"):
        open_source(tmp_path / "two.h5")
    with pytest.raises(ValueError, match=r"'/nope' does not exist"):
        open_source(tmp_path / "two.h5", dataset="/nope")
    with pytest.raises(ValueError, match="not a dataset"):
        open_source(tmp_path / "two.h5", dataset="grp")


def test_ambiguous_zarr_group_and_netcdf(tmp_path: Path) -> None:
    import xarray as xr
    import zarr

    g = zarr.open_group(tmp_path / "g.zarr", mode="w")
    g.create_array("a", shape=(2, 2, 2), dtype="uint8")
    g.create_array("b", shape=(2, 2, 2), dtype="uint8")
    with pytest.raises(ValueError, match=r"g\.zarr.*dataset="):
        open_source(tmp_path / "g.zarr")
    with pytest.raises(ValueError, match="does not exist"):
        open_source(tmp_path / "g.zarr", dataset="c")
    xr.Dataset({"p": (("z", "y", "x"), A3_F32), "q": (("z", "y", "x"), A3_F32)}).to_netcdf(
        tmp_path / "a.nc", engine="h5netcdf"
    )
    with pytest.raises(ValueError, match=r"a\.nc.*variable="):
        open_source(tmp_path / "a.nc")
    with pytest.raises(ValueError, match="no variable 'r'"):
        open_source(tmp_path / "a.nc", variable="r")
    with open_source(tmp_path / "a.nc", variable="q") as src:
        np.testing.assert_array_equal(src.read(), A3_F32)


def test_mismatching_tiff_pages(tmp_path: Path) -> None:
    import tifffile

    d = tmp_path / "stack"
    d.mkdir()
    for i in range(3):
        tifffile.imwrite(d / f"p{i}.tif", np.zeros((4, 5), dtype=np.uint8))
    tifffile.imwrite(d / "p10.tif", np.zeros((4, 6), dtype=np.uint8))
    tifffile.imwrite(d / "p11.tif", np.zeros((4, 7), dtype=np.uint8))
    with pytest.raises(ValueError, match=r"p10\.tif has shape \(4, 6\)"):
        open_source(d)
    (d / "p10.tif").unlink()
    (d / "p11.tif").unlink()
    tifffile.imwrite(d / "p3.tif", np.zeros((4, 5), dtype=np.uint16))
    with pytest.raises(ValueError, match=r"p3\.tif .*uint16"):
        open_source(d)
    f = tmp_path / "pages.tif"
    tifffile.imwrite(f, np.zeros((4, 5), dtype=np.uint8), append=True)
    tifffile.imwrite(f, np.zeros((4, 6), dtype=np.uint8), append=True)
    with pytest.raises(ValueError, match=r"pages\.tif: page 1 has shape \(4, 6\)"):
        open_source(f)


def test_empty_directory(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="neither a Zarr store"):
        open_source(tmp_path)


def test_parameter_checks(tmp_path: Path) -> None:
    import h5py

    np.save(tmp_path / "a.npy", A3_U16)
    with pytest.raises(ValueError, match="has shape"):
        open_source(tmp_path / "a.npy", shape=(1, 2, 3))
    with pytest.raises(ValueError, match="has dtype"):
        open_source(tmp_path / "a.npy", dtype="float32")
    assert open_source(tmp_path / "a.npy", shape=A3_U16.shape, dtype="<u2").shape == A3_U16.shape
    with pytest.raises(ValueError, match="raw files only"):
        open_source(tmp_path / "a.npy", offset=4)
    with pytest.raises(ValueError, match="dataset= applies"):
        open_source(A3_U16, dataset="x")
    with h5py.File(tmp_path / "a.h5", "w") as f:
        f["v"] = A3_U16
    with pytest.raises(ValueError, match="use dataset="):
        open_source(tmp_path / "a.h5", variable="v")
    with pytest.raises(ValueError, match="names dataset"):
        open_source(f"{tmp_path / 'a.h5'}:/v", dataset="/w")


def test_missing_optional_library(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "nrrd", None)
    (tmp_path / "a.nrrd").write_bytes(b"NRRD0004\n")
    with pytest.raises(ImportError, match="pip install pynrrd"):
        open_source(tmp_path / "a.nrrd")


def test_corrupt_gzip_nifti(tmp_path: Path) -> None:
    with gzip.open(tmp_path / "bad.nii.gz", "wb") as f:
        f.write(b"not a nifti header")
    with pytest.raises(ValueError, match=r"NIfTI file .*bad\.nii\.gz"):
        open_source(tmp_path / "bad.nii.gz")


# --------------------------------------------------------------------------------------
# iter_boxes
# --------------------------------------------------------------------------------------


def test_iter_boxes_order_and_clipping() -> None:
    boxes = [tuple((s.start, s.stop) for s in b) for b in iter_boxes((3, 4), (2, 3))]
    assert boxes == [((0, 2), (0, 3)), ((0, 2), (3, 4)), ((2, 3), (0, 3)), ((2, 3), (3, 4))]
    assert list(iter_boxes((2, 5), (None, 10))) == [(slice(0, 2), slice(0, 5))]
    assert list(iter_boxes((0, 5), (1, 1))) == []


@settings(max_examples=30, deadline=None)
@given(
    shape=st.lists(st.integers(1, 9), min_size=1, max_size=4).map(tuple),
    data=st.data(),
)
def test_iter_boxes_cover_exactly_once(shape: tuple[int, ...], data: st.DataObject) -> None:
    box_shape = data.draw(st.tuples(*(st.integers(1, 11) for _ in shape)))
    count = np.zeros(shape, dtype=np.int32)
    previous: tuple[int, ...] | None = None
    for box in iter_boxes(shape, box_shape):
        assert all(s.stop - s.start <= b for s, b in zip(box, box_shape, strict=True))
        count[box] += 1
        starts = tuple(s.start for s in box)
        assert previous is None or starts > previous  # C order: lexicographic
        previous = starts
    assert (count == 1).all()


def test_iter_boxes_errors() -> None:
    with pytest.raises(ValueError, match="axes"):
        list(iter_boxes((3, 4), (2,)))
    with pytest.raises(ValueError, match=">= 1"):
        list(iter_boxes((3, 4), (0, 2)))


def test_box_by_box_copy_of_a_file(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", A4_F32)
    with open_source(os.fspath(tmp_path / "a.npy")) as src:
        out = np.zeros(src.shape, dtype=src.dtype)
        for box in iter_boxes(src.shape, (2, 3, 2, 4)):
            out[box] = src.read(box)
    np.testing.assert_array_equal(out, A4_F32)
    assert sources.SUPPORTED_DTYPES[0] == np.uint8


def test_tiff_without_zarr_reads_pages(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import tifffile

    tifffile.imwrite(tmp_path / "s.tif", A3_U16)
    tifffile.imwrite(tmp_path / "one.tif", A3_U8[0])
    monkeypatch.setitem(sys.modules, "zarr", None)
    with open_source(tmp_path / "s.tif") as src:
        assert src.shape == A3_U16.shape
        box = (slice(1, 4), slice(2, 5), slice(0, 3))
        np.testing.assert_array_equal(src.read(box), A3_U16[box])
    with open_source(tmp_path / "one.tif") as src:
        np.testing.assert_array_equal(src.read(), A3_U8[:1])


def test_container_objects(tmp_path: Path) -> None:
    import h5py
    import xarray as xr
    import zarr

    with h5py.File(tmp_path / "a.h5", "w") as f:
        f["x/y"] = A3_I16
        f["z"] = A3_U8
    with h5py.File(tmp_path / "a.h5", "r") as f:
        src = open_source(f, dataset="x/y")
        np.testing.assert_array_equal(src.read(), A3_I16)
        src.close()  # does not close the caller's file
        assert f["z"].shape == A3_U8.shape
        with pytest.raises(ValueError, match="dataset="):
            open_source(f)
    g = zarr.open_group(tmp_path / "g.zarr", mode="w")
    g.create_array("only", shape=A3_U8.shape, dtype="uint8")[:] = A3_U8
    np.testing.assert_array_equal(open_source(g).read(), A3_U8)
    ds = xr.Dataset({"v": (("z", "y", "x"), A3_F32), "w": (("x",), np.arange(6.0))})
    np.testing.assert_array_equal(open_source(ds).read(), A3_F32)
    assert open_source(ds).dims == ("z", "y", "x")


def test_home_expansion(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("HOME", str(tmp_path))
    np.save(tmp_path / "h.npy", A3_U8)
    np.testing.assert_array_equal(open_source("~/h.npy").read(), A3_U8)


def test_tiff_voxel_spacing_from_imagej_and_ome_metadata(tmp_path: Path) -> None:
    """Microscopy stacks record their voxel size: ImageJ's z `spacing` with x/y resolution in
    its unit, OME's PhysicalSizeX/Y/Z. Without a z step the spacing stays unknown."""
    import tifffile

    data = RNG.integers(0, 255, size=(5, 6, 7), dtype=np.uint8)
    tifffile.imwrite(
        tmp_path / "ij.tif",
        data,
        imagej=True,
        resolution=(1 / 0.5, 1 / 0.25),  # pixels per unit, x then y
        metadata={"spacing": 2.0, "unit": "um", "axes": "ZYX"},
    )
    tifffile.imwrite(
        tmp_path / "ome.tif",
        data,
        ome=True,
        metadata={"axes": "ZYX", "PhysicalSizeX": 0.3, "PhysicalSizeY": 0.4, "PhysicalSizeZ": 1.2},
    )
    tifffile.imwrite(tmp_path / "plain.tif", data, resolution=(3.0, 3.0))
    for name, spacing in (("ij", (2.0, 0.25, 0.5)), ("ome", (1.2, 0.4, 0.3)), ("plain", None)):
        with open_source(tmp_path / f"{name}.tif") as src:
            assert src.spacing == spacing, name
            np.testing.assert_array_equal(src.read(), data)


def test_hdf5_and_zarr_voxel_size_attributes(tmp_path: Path) -> None:
    import h5py
    import zarr

    data = RNG.random((4, 5, 6), dtype=np.float32)
    with h5py.File(tmp_path / "v.h5", "w") as f:
        f.create_dataset("ilastik", data=data).attrs["element_size_um"] = [2.0, 0.5, 0.5]
        d4 = f.create_dataset("series", data=np.stack([data, data]))
        d4.attrs["spacing"] = [3.0, 1.0, 1.0]  # the spatial axes of a (t, z, y, x) array
        d4.attrs["origin"] = [-1.0, 0.0, 2.5]
        f.create_dataset("bad", data=data).attrs["spacing"] = [0.0, 1.0, 1.0]
    with open_source(tmp_path / "v.h5", dataset="ilastik") as src:
        assert src.spacing == (2.0, 0.5, 0.5) and src.origin is None
    with open_source(tmp_path / "v.h5", dataset="series") as src:
        assert src.spacing == (1.0, 3.0, 1.0, 1.0)
        assert src.origin == (0.0, -1.0, 0.0, 2.5)
    with open_source(tmp_path / "v.h5", dataset="bad") as src:
        assert src.spacing is None  # a zero step is no voxel size
    z = zarr.create_array(tmp_path / "a.zarr", shape=data.shape, dtype="float32")
    z[:] = data
    z.attrs.update({"voxel_size": [1.5, 1.0, 1.0], "offset": [10, 20, 30]})
    with open_source(tmp_path / "a.zarr") as src:
        assert src.spacing == (1.5, 1.0, 1.0) and src.origin == (10.0, 20.0, 30.0)
        np.testing.assert_array_equal(src.read(), data)


def test_ome_zarr_opens_at_full_resolution_with_its_scale(tmp_path: Path) -> None:
    import zarr

    data = RNG.integers(0, 60000, size=(6, 8, 10), dtype=np.uint16)
    g = zarr.open_group(tmp_path / "img.ome.zarr", mode="w")
    g.create_array("0", shape=data.shape, dtype=data.dtype)[:] = data
    g.create_array("1", shape=(3, 4, 5), dtype=data.dtype)[:] = data[::2, ::2, ::2]
    axes = [{"name": a, "type": "space", "unit": "micrometer"} for a in "zyx"]

    def level(path: str, s: float) -> dict[str, Any]:
        return {
            "path": path,
            "coordinateTransformations": [
                {"type": "scale", "scale": [2.0 * s, 0.5 * s, 0.5 * s]},
                {"type": "translation", "translation": [1.0, 2.0, 3.0]},
            ],
        }

    g.attrs["ome"] = {
        "version": "0.5",
        "multiscales": [{"axes": axes, "datasets": [level("0", 1), level("1", 2)]}],
    }
    with open_source(tmp_path / "img.ome.zarr") as src:
        assert "OME-Zarr" in src.name and src.shape == data.shape
        assert src.spacing == (2.0, 0.5, 0.5) and src.origin == (1.0, 2.0, 3.0)
        np.testing.assert_array_equal(src.read(), data)
    # Another level on request, as any array of the group.
    with open_source(tmp_path / "img.ome.zarr", dataset="1") as src:
        assert src.shape == (3, 4, 5)


# --------------------------------------------------------------------------------------
# reader robustness: geometry edge cases, damaged files (each against its library's reading)
# --------------------------------------------------------------------------------------


def _dicom_slice(
    path: Path,
    pixels: np.ndarray,
    position: Any,
    *,
    orientation: Any = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0),
    pixel_spacing: Any = (0.5, 0.7),
) -> None:
    """One single-frame CT image of series 1.2.3 (``None``: the attribute left out)."""
    import pydicom
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = pydicom.Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = CTImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "CT"
    ds.SeriesInstanceUID = "1.2.3"
    ds.SeriesNumber = 1
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 1
    for attr, value in (
        ("ImagePositionPatient", position),
        ("ImageOrientationPatient", orientation),
        ("PixelSpacing", pixel_spacing),
    ):
        if value is not None:
            setattr(ds, attr, [str(v) if isinstance(v, str) else float(v) for v in value])
    ds.PixelData = np.ascontiguousarray(pixels, dtype="<i2").tobytes()
    ds.save_as(path, enforce_file_format=True)


def _dicom_reference(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pydicom + nibabel: the series sorted along its normal as an affine image (LPS), then
    as_closest_canonical: its samples (z, y, x), spacing and origin (z, y, x)."""
    import nibabel as nib
    import pydicom

    items = []
    for f in sorted(folder.iterdir()):
        ds = pydicom.dcmread(f)
        iop = np.array(ds.ImageOrientationPatient, float)
        normal = np.cross(iop[:3], iop[3:])
        items.append((float(np.dot(np.array(ds.ImagePositionPatient, float), normal)), ds))
    items.sort(key=lambda t: t[0])
    first, last = items[0][1], items[-1][1]
    iop = np.array(first.ImageOrientationPatient, float)
    dr, dc = (float(v) for v in first.PixelSpacing)
    p0 = np.array(first.ImagePositionPatient, float)
    affine = np.eye(4)
    affine[:3, 0], affine[:3, 1] = iop[:3] * dc, iop[3:] * dr
    affine[:3, 2] = (np.array(last.ImagePositionPatient, float) - p0) / (len(items) - 1)
    affine[:3, 3] = p0
    stack = np.stack([ds.pixel_array for _, ds in items])  # k, j, i
    canon = nib.as_closest_canonical(nib.Nifti1Image(stack.T, affine))
    return (
        np.asarray(canon.dataobj).T,
        np.asarray(canon.header.get_zooms()[:3])[::-1],
        canon.affine[:3, 3][::-1],
    )


@pytest.mark.parametrize("tilt", [15.0, -7.0])
@pytest.mark.parametrize("flip", [(-1, 1, 1), (1, -1, -1), (-1, -1, -1)])
def test_oblique_reversed_axes_start_at_the_canonical_corner(
    tmp_path: Path, tilt: float, flip: tuple[int, int, int]
) -> None:
    """An oblique grid with reversed voxel axes: the presented first voxel is the file's last
    along each reversed axis, and the origin is its world position (what nibabel's
    as_closest_canonical gives), not the first voxel's shifted along one world axis."""
    import nibabel as nib

    th = np.radians(tilt)
    rot = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag(np.array(flip) * [1.0, 2.0, 3.0])
    affine[:3, 3] = (100.0, -50.0, 20.0)
    data = RNG.integers(0, 255, size=(6, 5, 4), dtype=np.uint8)
    nib.save(nib.Nifti1Image(data, affine), str(tmp_path / "obl.nii"))
    canon = nib.as_closest_canonical(nib.load(str(tmp_path / "obl.nii")))
    with pytest.warns(UserWarning, match="off the world axes"):
        src = open_source(tmp_path / "obl.nii")
    with src:
        np.testing.assert_array_equal(src.read(), np.asarray(canon.dataobj).T)
        np.testing.assert_allclose(src.origin, canon.affine[:3, 3][::-1], atol=1e-9)
        np.testing.assert_allclose(src.spacing, np.asarray(canon.header.get_zooms())[::-1])


def test_oblique_dicom_with_reversed_rows_starts_at_the_canonical_corner(tmp_path: Path) -> None:
    c, s_ = np.cos(np.radians(10)), np.sin(np.radians(10))
    vol = RNG.integers(0, 2000, size=(4, 6, 5)).astype(np.int16)
    iop = (-c, -s_, 0.0, -s_, c, 0.0)  # rows run along -x, tilted 10°
    normal = np.cross(iop[:3], iop[3:])
    for k in range(len(vol)):
        _dicom_slice(tmp_path / f"im{k}.dcm", vol[k], 5 + 2.0 * k * normal, orientation=iop)
    want, spacing, origin = _dicom_reference(tmp_path)
    with pytest.warns(UserWarning, match="off the world axes"):
        src = open_source(tmp_path)
    with src:
        np.testing.assert_array_equal(src.read(), want)
        np.testing.assert_allclose(src.spacing, spacing)
        np.testing.assert_allclose(src.origin, origin, atol=1e-9)


def test_non_finite_header_origin_warns_and_places_at_zero(tmp_path: Path) -> None:
    import nibabel as nib
    import nrrd

    data = RNG.integers(0, 255, size=(2, 3, 4), dtype=np.uint8)  # z, y, x
    header = {
        "space": "right-anterior-superior",
        "space directions": np.diag([1.0, 2.0, 3.0]),
        "space origin": np.array([np.nan, 5.0, 6.0]),
    }
    nrrd.write(str(tmp_path / "o.nrrd"), data, header, index_order="C")
    read, head = nrrd.read(str(tmp_path / "o.nrrd"), index_order="C")
    assert np.isnan(head["space origin"][0])  # the file does say NaN
    with pytest.warns(UserWarning, match=r"o\.nrrd: the header's origin is not finite along x"):
        src = open_source(tmp_path / "o.nrrd")
    with src:
        assert src.origin == (6.0, 5.0, 0.0)
        assert src.spacing == (3.0, 2.0, 1.0)
        np.testing.assert_array_equal(src.read(), read)
    # The same from a NIfTI affine.
    affine = np.diag([1.0, 1.0, 1.0, 1.0])
    affine[:3, 3] = (1.0, np.inf, 2.0)
    nib.save(nib.Nifti1Image(data.T, affine), str(tmp_path / "o.nii"))
    assert not np.isfinite(nib.load(str(tmp_path / "o.nii")).affine[1, 3])
    with pytest.warns(UserWarning, match=r"o\.nii: the header's origin is not finite along y"):
        src = open_source(tmp_path / "o.nii")
    assert src.origin == (2.0, 0.0, 1.0)


@pytest.mark.filterwarnings("ignore:Invalid value for VR DS")  # pydicom, on "nan"
def test_non_finite_header_spacing_is_unknown_with_a_warning(tmp_path: Path) -> None:
    import nibabel as nib
    import nrrd

    data = RNG.integers(0, 255, size=(2, 3, 4), dtype=np.uint8)
    nrrd.write(str(tmp_path / "s.nrrd"), data, {"spacings": [np.nan, 2.0, 0.5]}, index_order="C")
    assert np.isnan(nrrd.read_header(str(tmp_path / "s.nrrd"))["spacings"][0])
    with pytest.warns(UserWarning, match=r"s\.nrrd: .*spacing has unusable steps \(nan"):
        src = open_source(tmp_path / "s.nrrd")
    assert src.spacing == (0.5, 2.0, 1.0)
    # A 4-D NIfTI whose time step is NaN.
    img = nib.Nifti1Image(RNG.random((4, 3, 2, 2), dtype=np.float32), np.eye(4))
    img.header["pixdim"][4] = np.nan
    nib.save(img, str(tmp_path / "t.nii"))
    assert np.isnan(nib.load(str(tmp_path / "t.nii")).header.get_zooms()[3])
    with pytest.warns(UserWarning, match=r"t\.nii: .*unusable steps \(nan"):
        src = open_source(tmp_path / "t.nii")
    assert src.spacing == (1.0, 1.0, 1.0, 1.0)
    # A DICOM series whose PixelSpacing is NaN.
    folder = tmp_path / "dcm"
    folder.mkdir()
    vol = RNG.integers(0, 2000, size=(3, 4, 5)).astype(np.int16)
    for k in range(3):
        _dicom_slice(folder / f"im{k}.dcm", vol[k], (0.0, 0.0, 2.0 * k), pixel_spacing=("nan", 0.7))
    with pytest.warns(UserWarning, match="unusable steps"):
        src = open_source(folder)
    with src:
        assert src.spacing == (2.0, 1.0, 0.7)
        assert all(np.isfinite(src.origin))
        np.testing.assert_array_equal(src.read(), vol)


def test_float32_coordinates_are_read_as_evenly_spaced() -> None:
    """0.1° float32 latitudes (as NetCDF files store them) are evenly spaced to float32
    precision: the descending axis is presented ascending at its coordinates."""
    import xarray as xr

    lat = np.linspace(60, -60, 1201).astype("f4")
    lon = np.linspace(0, 9.9, 100).astype("f4")
    data = RNG.random((2, 1201, 100), dtype=np.float32)
    da = xr.DataArray(
        data, dims=("time", "lat", "lon"), coords={"time": [0.0, 1.0], "lat": lat, "lon": lon}
    )
    assert not np.allclose(np.diff(lat.astype("f8")), -0.1, rtol=1e-6, atol=0)  # the premise
    want = da.sortby("lat")
    with open_source(da) as src:
        np.testing.assert_array_equal(src.read(), want.values)
        assert src.origin == (0.0, float(want.lat[0]), float(want.lon[0]))
        np.testing.assert_allclose(src.spacing, (1.0, 0.1, 0.1), rtol=1e-6)
        # Every sample sits at its coordinate: origin + index · spacing.
        np.testing.assert_allclose(
            src.origin[1] + np.arange(1201) * src.spacing[1], want.lat.values, atol=1e-5
        )
    # Unevenly spaced float32 coordinates stay unplaced.
    uneven = lat.copy()
    uneven[600] += np.float32(0.01)
    src = open_source(da.assign_coords(lat=uneven))
    assert src.spacing is not None and src.spacing[1] == 1.0 and "descending" not in src.name


def test_truncated_imagej_tiff_is_refused(tmp_path: Path) -> None:
    import tifffile

    data = RNG.integers(0, 60000, size=(5, 6, 7), dtype=np.uint16)
    whole = tmp_path / "ij.tif"
    tifffile.imwrite(whole, data, imagej=True, metadata={"spacing": 2.0, "axes": "ZYX"})
    raw = whole.read_bytes()
    cut = tmp_path / "cut.tif"
    cut.write_bytes(raw[: len(raw) // 2])
    with tifffile.TiffFile(cut) as tif:  # tifffile reads one image and logs a warning
        assert tif.imagej_metadata["images"] == 5 and tif.series[0].shape == (6, 7)
    with pytest.raises(
        OSError, match=r"cut\.tif: its ImageJ metadata declare 5 images but it holds 1"
    ):
        open_source(cut)
    with open_source(whole) as src:
        np.testing.assert_array_equal(src.read(), tifffile.imread(whole))


def test_colour_tiffs_are_refused_and_hyperstack_axes_are_named(tmp_path: Path) -> None:
    import tifffile

    rgb = RNG.integers(0, 255, size=(4, 6, 7, 3), dtype=np.uint8)
    tifffile.imwrite(tmp_path / "rgb.tif", rgb, photometric="rgb")
    tifffile.imwrite(tmp_path / "rgb1.tif", rgb[0], photometric="rgb")
    channels = RNG.integers(0, 255, size=(3, 2, 6, 7), dtype=np.uint8)
    tifffile.imwrite(tmp_path / "zc.tif", channels, imagej=True, metadata={"axes": "ZCYX"})
    for name, axes in (("rgb", "QYXS"), ("rgb1", "YXS"), ("zc", "ZCYX")):
        with tifffile.TiffFile(tmp_path / f"{name}.tif") as tif:
            assert tif.series[0].axes == axes
        with pytest.raises(ValueError, match=rf"{name}\.tif: .*\(axes {axes}, shape"):
            open_source(tmp_path / f"{name}.tif")
    stack = tmp_path / "stack"
    stack.mkdir()
    tifffile.imwrite(stack / "a.tif", rgb[0, :, :, 0])
    tifffile.imwrite(stack / "b.tif", rgb[1], photometric="rgb")
    with pytest.raises(ValueError, match=r"file .*b\.tif: its images have 3 colour samples"):
        open_source(stack)
    # An ImageJ hyperstack: T -> t, Z -> z (a single channel is no axis).
    hyper = RNG.integers(0, 255, size=(2, 3, 1, 6, 7), dtype=np.uint8)
    tifffile.imwrite(tmp_path / "tz.tif", hyper, imagej=True, metadata={"axes": "TZCYX"})
    frames = hyper[:, 0, 0]
    tifffile.imwrite(tmp_path / "t.tif", frames, imagej=True, metadata={"axes": "TYX"})
    for name, dims in (("tz", ("t", "z", "y", "x")), ("t", ("t", "y", "x"))):
        with open_source(tmp_path / f"{name}.tif") as src:
            assert src.dims == dims
            np.testing.assert_array_equal(src.read(), tifffile.imread(tmp_path / f"{name}.tif"))


def _ngff_matrix(transforms: list[dict[str, Any]], ndim: int) -> np.ndarray:
    """The homogeneous matrix of an NGFF transformation list (applied first to last)."""
    m = np.eye(ndim + 1)
    for t in transforms:
        step = np.eye(ndim + 1)
        if t["type"] == "scale":
            step[:ndim, :ndim] = np.diag(t["scale"])
        elif t["type"] == "translation":
            step[:ndim, ndim] = t["translation"]
        m = step @ m
    return m


def test_ome_zarr_multiscale_transformations_apply_after_the_level(tmp_path: Path) -> None:
    import zarr

    data = RNG.integers(0, 255, size=(5, 6, 7), dtype=np.uint8)
    level = [
        {"type": "scale", "scale": [2.0, 0.5, 0.25]},
        {"type": "translation", "translation": [1.0, -2.0, 3.0]},
    ]
    overall = [
        {"type": "scale", "scale": [10.0, 10.0, 4.0]},
        {"type": "translation", "translation": [0.5, 0.0, -1.0]},
    ]
    g = zarr.open_group(tmp_path / "img.zarr", mode="w", zarr_format=2)
    g.create_array("0", data=data)
    g.attrs["multiscales"] = [
        {
            "version": "0.4",
            "axes": [{"name": n, "type": "space"} for n in "zyx"],
            "datasets": [{"path": "0", "coordinateTransformations": level}],
            "coordinateTransformations": overall,
        }
    ]
    m = _ngff_matrix(level + overall, 3)
    with open_source(tmp_path / "img.zarr") as src:
        np.testing.assert_allclose(src.spacing, np.diag(m)[:3])
        np.testing.assert_allclose(src.origin, m[:3, 3])
        np.testing.assert_array_equal(src.read(), data)


@pytest.mark.parametrize(
    "transforms",
    [
        ["scale"],
        [{"type": "scale", "scale": [1.0, 2.0]}],
        [{"type": "scale", "scale": "1 2 3"}],
        [{"type": "translation", "translation": [0.0, float("nan"), 1.0]}],
        {"type": "scale", "scale": [1.0, 1.0, 1.0]},
    ],
)
def test_malformed_ome_zarr_transformations_warn_and_are_ignored(
    tmp_path: Path, transforms: Any
) -> None:
    import zarr

    data = RNG.integers(0, 255, size=(3, 4, 5), dtype=np.uint8)
    g = zarr.open_group(tmp_path / "bad.zarr", mode="w")
    g.create_array("0", data=data)
    g.attrs["multiscales"] = [
        {"datasets": [{"path": "0", "coordinateTransformations": transforms}]}
    ]
    with pytest.warns(UserWarning, match=r"bad\.zarr.*ignoring the OME-Zarr coordinateTransf"):
        src = open_source(tmp_path / "bad.zarr")
    with src:
        assert src.spacing is None and src.origin is None
        np.testing.assert_array_equal(src.read(), zarr.open_array(tmp_path / "bad.zarr/0")[:])


@pytest.mark.parametrize(("kind", "name"), [("list", "c"), ("time", "t")])
def test_nrrd_4d_with_a_non_spatial_fastest_axis_names_its_spatial_axes(
    tmp_path: Path, kind: str, name: str
) -> None:
    import nrrd

    data = RNG.random((3, 5, 6, 7), dtype=np.float32)  # fastest first: list, i, j, k
    header = {
        "space": "right-anterior-superior",
        "space directions": np.array([[np.nan] * 3, [1.0, 0, 0], [0, 1.5, 0], [0, 0, 2.0]]),
        "space origin": np.array([1.0, 2.0, 3.0]),
        "kinds": [kind, "domain", "domain", "domain"],
    }
    nrrd.write(str(tmp_path / "dwi.nrrd"), data, header, index_order="F")
    read, _ = nrrd.read(str(tmp_path / "dwi.nrrd"), index_order="C")  # k, j, i, list
    with open_source(tmp_path / "dwi.nrrd") as src:
        assert src.dims == ("z", "y", "x", name)
        assert src.spacing == (2.0, 1.5, 1.0, 1.0)
        assert src.origin == (3.0, 2.0, 1.0, 0.0)
        np.testing.assert_array_equal(src.read(), read)


@pytest.mark.filterwarnings("ignore:Invalid value for VR DS")  # pydicom, on "nan"
def test_dicom_positions_must_be_finite_and_all_given(tmp_path: Path) -> None:
    vol = RNG.integers(0, 2000, size=(3, 4, 5)).astype(np.int16)
    nan = tmp_path / "nan"
    nan.mkdir()
    for k in range(3):
        _dicom_slice(nan / f"im{k}.dcm", vol[k], ("nan", 0, 0) if k == 0 else (0, 0, float(k)))
    with pytest.raises(ValueError, match=r"im0\.dcm has a non-finite ImagePositionPatient"):
        open_source(nan)
    partial = tmp_path / "partial"
    partial.mkdir()
    for k, z in enumerate([2, 0, 3, 1]):
        _dicom_slice(partial / f"f{k}.dcm", vol[0] + z, None if k == 2 else (0, 0, float(z)))
    with pytest.raises(ValueError, match=r"f2\.dcm has no ImagePositionPatient, unlike 3 other"):
        open_source(partial)
    none = tmp_path / "none"
    none.mkdir()
    for k, z in enumerate([2, 0, 3]):
        _dicom_slice(none / f"f{k}.dcm", vol[0] + z, None)
    with pytest.warns(UserWarning, match="no ImagePositionPatient; voxcast stacks them in file"):
        src = open_source(none)
    with src:  # file-name order, as pydicom reads the files
        import pydicom

        want = np.stack([pydicom.dcmread(none / f"f{k}.dcm").pixel_array for k in range(3)])
        np.testing.assert_array_equal(src.read(), want)
        assert src.spacing is None and src.origin is None


def test_dicom_degenerate_orientation_is_named(tmp_path: Path) -> None:
    vol = RNG.integers(0, 2000, size=(2, 4, 5)).astype(np.int16)
    for k in range(2):
        _dicom_slice(tmp_path / f"im{k}.dcm", vol[k], (0, 0, float(k)), orientation=(1, 0, 0) * 2)
    with pytest.raises(ValueError, match=r"im0\.dcm has a degenerate ImageOrientationPatient"):
        open_source(tmp_path)


def _damaged_inputs(root: Path) -> dict[str, tuple[Path, type[BaseException], Callable[[], Any]]]:
    """name -> (input, the error its reader library raises, reading it with that library)."""
    import nibabel as nib
    import nrrd
    import tifffile
    import zarr

    out: dict[str, tuple[Path, type[BaseException], Callable[[], Any]]] = {}
    nib.save(
        nib.Nifti1Image(np.arange(720, dtype=np.uint8).reshape(8, 9, 10), np.eye(4)), root / "a.nii"
    )
    raw = (root / "a.nii").read_bytes()
    (root / "cut.nii.gz").write_bytes(gzip.compress(raw)[:-20])
    lie = bytearray(raw)
    lie[46:48] = np.int16(20).tobytes()  # dim[3] = 20: the data hold 10
    (root / "lie.nii.gz").write_bytes(gzip.compress(bytes(lie)))
    for n in ("cut.nii.gz", "lie.nii.gz"):
        p = root / n
        out[n] = (p, (EOFError, OSError)[n == "lie.nii.gz"], lambda p=p: nib.load(p).get_fdata())
    a = np.arange(120, dtype="<u2").tobytes()
    hdr = "NRRD0004\ntype: uint16\ndimension: 3\nsizes: 6 5 {}\nendian: little\nencoding: {}\n\n"
    nrrds = {
        "sizes.nrrd": (hdr.format(8, "gzip").encode() + gzip.compress(a), nrrd.NRRDError),
        "garbage.nrrd": (hdr.format(4, "gzip").encode() + b"garbage" * 10, zlib.error),
        "short.nrrd": (hdr.format(4, "gzip").encode() + gzip.compress(a)[:-12], nrrd.NRRDError),
        "hex.nrrd": (hdr.format(4, "hex").encode() + a.hex().encode(), nrrd.NRRDError),
        "nosizes.nrrd": (
            b"NRRD0004\ntype: uint16\ndimension: 3\nendian: little\nencoding: raw\n\n" + a,
            nrrd.NRRDError,
        ),
        "negative.nrrd": (hdr.format(-4, "raw").encode() + a, nrrd.NRRDError),
    }
    for n, (content, error) in nrrds.items():
        p = root / n
        p.write_bytes(content)
        out[n] = (p, error, lambda p=p: nrrd.read(str(p)))
    z = zarr.create_array(
        root / "corrupt.zarr",
        shape=(5, 6, 7),
        chunks=(5, 6, 7),
        dtype="u2",
        compressors=zarr.codecs.ZstdCodec(),
    )
    z[:] = 1
    (root / "corrupt.zarr/c/0/0/0").write_bytes(b"garbage")
    out["corrupt.zarr"] = (
        root / "corrupt.zarr",
        RuntimeError,
        lambda: zarr.open_array(root / "corrupt.zarr")[:],
    )
    stack = root / "stack"
    stack.mkdir()
    for k in range(3):
        tifffile.imwrite(stack / f"s{k}.tif", np.ones((6, 7), np.uint16))
    (stack / "s1.tif").write_bytes((stack / "s1.tif").read_bytes()[:-40])
    out["stack"] = (stack, ValueError, lambda: tifffile.imread(stack / "s1.tif"))
    return out


DAMAGED = [
    ("cut.nii.gz", OSError, r"cut\.nii\.gz: its data cannot be read .*EOFError"),
    ("lie.nii.gz", OSError, r"lie\.nii\.gz: its data cannot be read .*Expected \d+ bytes, got \d+"),
    ("sizes.nrrd", OSError, r"sizes\.nrrd: its data cannot be read .*NRRDError: Size"),
    ("garbage.nrrd", OSError, r"garbage\.nrrd: its data cannot be read .*zlib\.error"),
    ("short.nrrd", OSError, r"short\.nrrd: its data cannot be read"),
    ("hex.nrrd", ValueError, r"hex\.nrrd: unsupported NRRD encoding hex"),
    ("nosizes.nrrd", ValueError, r"nosizes\.nrrd: the NRRD header has no 'sizes' field"),
    ("negative.nrrd", ValueError, r"negative\.nrrd: NRRD sizes \[6, 5, -4\] must be positive"),
    ("corrupt.zarr", OSError, r"corrupt\.zarr: its data cannot be read .*RuntimeError: Zstd"),
    ("stack", OSError, r"stack file .*s1\.tif: its data cannot be read"),
]


@pytest.mark.parametrize(("name", "error", "message"), DAMAGED)
def test_damaged_files_raise_errors_naming_them(
    tmp_path: Path, name: str, error: type[Exception], message: str
) -> None:
    """Each library raises its own exception (the reference); voxcast reports OSError
    (damaged data) or ValueError (bad header) naming the file, the library's error chained."""
    path, raised, read = _damaged_inputs(tmp_path)[name]
    with pytest.raises(raised):
        read()
    with pytest.raises(error, match=message) as info:
        with open_source(path) as src:
            src.read()
    assert str(path) in str(info.value).split(": ")[0]  # the message starts with it
    if error is OSError:
        assert info.value.__cause__ is not None


def test_hdf5_null_dataspace_datasets_are_left_out(tmp_path: Path) -> None:
    import h5py

    with h5py.File(tmp_path / "n.h5", "w") as f:
        f.create_dataset("vol", data=A3_U8)
        f.create_dataset("meta", data=h5py.Empty("f4"))
    with h5py.File(tmp_path / "n.h5", "r") as f:
        assert f["meta"].shape is None
        want = f["vol"][()]
    with open_source(tmp_path / "n.h5") as src:
        np.testing.assert_array_equal(src.read(), want)
    with pytest.raises(
        ValueError, match=r"'volume' does not exist \(available: /vol \(4, 9, 5\)\)"
    ):
        open_source(tmp_path / "n.h5", dataset="volume")
    with pytest.raises(ValueError, match=r"dataset meta holds no data \(a null dataspace"):
        open_source(tmp_path / "n.h5", dataset="meta")


@pytest.mark.parametrize("shape", [(2, 3.5, 4), (2, "3", 4), (2, float("nan"), 4), (True, 3, 8)])
def test_raw_shape_must_be_integers(tmp_path: Path, shape: tuple[Any, ...]) -> None:
    np.ones(24, np.uint8).tofile(tmp_path / "v.raw")
    with pytest.raises(ValueError, match="shape must be a sequence of integers"):
        open_source(tmp_path / "v.raw", shape=shape, dtype="u1")
    assert open_source(tmp_path / "v.raw", shape=(2, 3.0, np.int64(4)), dtype="u1").shape == (
        2,
        3,
        4,
    )


def test_tiff_pages_of_another_size_are_named(tmp_path: Path) -> None:
    import tifffile

    a = np.ones((3, 6, 7), np.uint16)
    with tifffile.TiffWriter(tmp_path / "mixed.tif") as w:
        w.write(a[0], metadata=None)
        w.write(a[1, :5], metadata=None)
        w.write(a[2], metadata=None)
    with tifffile.TiffFile(tmp_path / "mixed.tif") as tif:
        assert [p.shape for p in tif.pages] == [(6, 7), (5, 7), (6, 7)]
    with pytest.raises(ValueError, match=r"mixed\.tif: page 1 has shape \(5, 7\), unlike page 0"):
        open_source(tmp_path / "mixed.tif")


@pytest.mark.parametrize(
    ("raw", "slope", "inter", "dtype"),
    [
        (np.int32, 1.0, 0.5, np.float64),
        (np.float64, 3.0, 0.0, np.float64),
        (np.uint32, 2.0, 1.0, np.float64),
        (np.int16, 0.5, -3.25, np.float32),
        (np.float32, 3.0, 0.0, np.float32),
    ],
)
def test_scaled_nifti_is_read_at_the_precision_its_values_need(
    tmp_path: Path, raw: Any, slope: float, inter: float, dtype: Any
) -> None:
    import nibabel as nib

    values = {np.int32: 16777217, np.uint32: 4000000001, np.int16: 30001}.get(raw, 0.1)
    data = np.full((4, 3, 2), values, dtype=raw)
    data[0, 0, 0] = 7
    img = nib.Nifti1Image(data, np.eye(4))
    img.header.set_slope_inter(slope, inter)
    nib.save(img, str(tmp_path / "s.nii"))
    want = np.asarray(nib.load(str(tmp_path / "s.nii")).dataobj).T  # float64, scaled
    with open_source(tmp_path / "s.nii") as src:
        assert src.dtype == dtype
        np.testing.assert_array_equal(src.read(), want.astype(dtype))
        if dtype == np.float64:
            np.testing.assert_array_equal(src.read(), want)  # exactly nibabel's values
