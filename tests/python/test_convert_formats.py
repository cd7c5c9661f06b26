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
