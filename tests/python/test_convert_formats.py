"""Every input format converts end to end: file → store → slices equal to the format's own reader."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import voxcast

FIELD = np.random.default_rng(11).integers(0, 4000, size=(9, 12, 14), dtype=np.uint16)


def _npy(tmp: Path) -> tuple[object, dict]:
    p = tmp / "v.npy"
    np.save(p, FIELD)
    return p, {}


def _raw(tmp: Path) -> tuple[object, dict]:
    p = tmp / "v.raw"
    p.write_bytes(FIELD.astype(">u2").tobytes())
    return p, {"shape": FIELD.shape, "dtype": ">u2"}


def _nifti(tmp: Path) -> tuple[object, dict]:
    import nibabel as nib

    p = tmp / "v.nii.gz"
    # NIfTI is indexed (i, j, k); voxcast presents (k, j, i) = (z, y, x).
    nib.save(nib.Nifti1Image(np.ascontiguousarray(FIELD.transpose(2, 1, 0)), np.eye(4)), p)
    return p, {}


def _nrrd(tmp: Path) -> tuple[object, dict]:
    import nrrd

    p = tmp / "v.nrrd"
    nrrd.write(str(p), np.ascontiguousarray(FIELD.transpose(2, 1, 0)), {"encoding": "raw"})
    return p, {}


def _hdf5(tmp: Path) -> tuple[object, dict]:
    import h5py

    p = tmp / "v.h5"
    with h5py.File(p, "w") as f:
        f.create_dataset("scan/volume", data=FIELD, chunks=(3, 4, 7))
    return p, {"dataset": "scan/volume"}


def _zarr(tmp: Path) -> tuple[object, dict]:
    import zarr

    p = tmp / "in.zarr"
    z = zarr.create_array(p, shape=FIELD.shape, dtype=FIELD.dtype, chunks=(4, 4, 4))
    z[...] = FIELD
    return p, {}


def _netcdf(tmp: Path) -> tuple[object, dict]:
    import xarray as xr

    p = tmp / "v.nc"
    xr.Dataset({"density": (("z", "y", "x"), FIELD)}).to_netcdf(p, engine="h5netcdf")
    return p, {"variable": "density"}


def _tiff_stack(tmp: Path) -> tuple[object, dict]:
    import tifffile

    p = tmp / "v.tif"
    tifffile.imwrite(p, FIELD)
    return p, {}


def _tiff_dir(tmp: Path) -> tuple[object, dict]:
    import tifffile

    d = tmp / "slices"
    d.mkdir()
    for i, plane in enumerate(FIELD):
        tifffile.imwrite(d / f"z{i}.tif", plane)
    return d, {}


def _dask(tmp: Path) -> tuple[object, dict]:
    import dask.array as da

    return da.from_array(FIELD, chunks=(4, 5, 6)), {}


def _xarray(tmp: Path) -> tuple[object, dict]:
    import xarray as xr

    return xr.DataArray(FIELD, dims=("z", "y", "x")), {}


FORMATS: dict[str, Callable[[Path], tuple[object, dict]]] = {
    "npy": _npy,
    "raw-big-endian": _raw,
    "nifti-gz": _nifti,
    "nrrd": _nrrd,
    "hdf5": _hdf5,
    "zarr": _zarr,
    "netcdf": _netcdf,
    "tiff-stack": _tiff_stack,
    "tiff-dir": _tiff_dir,
    "dask": _dask,
    "xarray": _xarray,
}


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_format_converts(tmp_path: Path, fmt: str) -> None:
    source, kwargs = FORMATS[fmt](tmp_path)
    store = voxcast.convert(source, tmp_path / "out.zarr", memory="64K", progress=False, **kwargs)
    assert store.shape == FIELD.shape
    assert store.dtype == np.uint16
    np.testing.assert_array_equal(store[...], FIELD)
    np.testing.assert_array_equal(store.slice("x", 6), FIELD[:, :, 6])
    np.testing.assert_array_equal(store.slice("z", 4, resolution="half"), FIELD[4, 1::2, 1::2])


@pytest.mark.parametrize(
    ("values", "dtype", "stored"),
    [
        ((0, 1), "bool", "uint8"),
        ((-128, 127), "int8", "int16"),
        ((-1.5, 65504.0), "float16", "float32"),
        ((0, 255), "uint32", "uint8"),
        ((0, 256), "int32", "uint16"),
        ((0, 65535), "uint64", "uint16"),
        ((-1, 255), "int32", "int16"),
        ((-32768, 32767), "int64", "int16"),
        ((0, 65536), "uint32", "float64"),
        ((-(2**53) + 1, 2**53 - 1), "int64", "float64"),
    ],
)
def test_promoted_types_convert_exactly(
    tmp_path: Path, values: tuple[float, float], dtype: str, stored: str
) -> None:
    """Label volumes and masks: each type is stored as the smallest one holding its values
    (integers by their range, found in a first pass), and every value comes back unchanged."""
    rng = np.random.default_rng(5)
    lo, hi = values
    arr = rng.integers(0, 2, size=(9, 12, 14)).astype(dtype)
    if dtype != "bool":
        arr = np.where(arr > 0, np.array(hi, dtype), np.array(lo, dtype))
        arr[0, 0, 1:4] = np.array([lo, hi, lo], dtype)
    path = tmp_path / "v.npy"
    np.save(path, arr)
    # A small memory budget: the range pass reads the file in several slabs.
    store = voxcast.convert(path, tmp_path / "out.zarr", memory="16K", progress=False)
    assert store.dtype == np.dtype(stored)
    back = store[...]
    assert np.array_equal(back.astype(np.float64), arr.astype(np.float64))
    assert store.value_range == (float(arr.min()), float(arr.max()))


def test_wide_integers_beyond_float64_fail_conversion(tmp_path: Path) -> None:
    arr = np.zeros((9, 12, 14), np.uint64)
    arr[7, 3, 2] = 2**60
    with pytest.raises(ValueError, match=r"integer 1152921504606846976 at index \(7, 3, 2\)"):
        voxcast.convert(arr, tmp_path / "out.zarr", progress=False)
    assert not (tmp_path / "out.zarr").exists()
