"""DICOM series: slices found, sorted and placed in patient coordinates (LPS mm), rescaled to
their units, checked voxel by voxel against the positions the headers give."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pydicom
import pytest

import voxcast


def write_series(
    folder: Path,
    stored: np.ndarray,
    *,
    row_dir: tuple[float, float, float] = (1.0, 0.0, 0.0),
    col_dir: tuple[float, float, float] = (0.0, 1.0, 0.0),
    step: tuple[float, float, float] = (0.0, 0.0, 2.5),
    first: tuple[float, float, float] = (-100.0, -120.0, 30.0),
    pixel_spacing: tuple[float, float] = (0.8, 0.6),
    slope: float = 1.0,
    intercept: float = -1024.0,
    bits_stored: int = 12,
    series_number: int = 3,
    order: list[int] | None = None,
    positions: list[tuple[float, float, float]] | None = None,
    series_uid: str | None = None,
    prefix: str = "IM",
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Writes ``stored`` (slices, rows, cols) as single-frame CT images, file i holding slice
    ``order[i]``; returns per slice its ImagePositionPatient and the stored pixels."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

    folder.mkdir(parents=True, exist_ok=True)
    series_uid = series_uid or generate_uid()
    n = len(stored)
    order = list(range(n)) if order is None else order
    out = []
    for i, k in enumerate(order):
        pos = (
            positions[k]
            if positions is not None
            else tuple(f + k * s for f, s in zip(first, step, strict=True))
        )
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID = CTImageStorage
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.Modality = "CT"
        ds.StudyInstanceUID = "1.2.3"
        ds.SeriesInstanceUID = series_uid
        ds.SeriesNumber = series_number
        ds.SeriesDescription = f"test {series_number}"
        ds.InstanceNumber = i + 1
        ds.Rows, ds.Columns = stored.shape[1:]
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated = 16
        ds.BitsStored = bits_stored
        ds.HighBit = bits_stored - 1
        ds.PixelRepresentation = 0
        ds.PixelSpacing = list(pixel_spacing)
        ds.ImageOrientationPatient = [*row_dir, *col_dir]
        ds.ImagePositionPatient = list(pos)
        ds.RescaleSlope = slope
        ds.RescaleIntercept = intercept
        ds.PixelData = np.ascontiguousarray(stored[k], dtype="<u2").tobytes()
        # Names as PACS exports them: no suffix, nested folders.
        ds.save_as(folder / f"{prefix}{i:04d}", enforce_file_format=True)
        out.append((np.asarray(pos), stored[k]))
    return out


def check_placement(
    store: voxcast.Store,
    written: list[tuple[np.ndarray, np.ndarray]],
    *,
    row_dir: tuple[float, float, float],
    col_dir: tuple[float, float, float],
    pixel_spacing: tuple[float, float],
    values: object,
) -> None:
    """Every stored pixel, at the patient position its header gives, is the presented voxel
    there (the store's origin + index · spacing, x fastest)."""
    field = store.read()
    sp = np.asarray(store.spacing)[::-1]  # x, y, z
    org = np.asarray(store.origin)[::-1]
    dr, dc = pixel_spacing
    for pos, pix in written:
        j, i = np.mgrid[0 : pix.shape[0], 0 : pix.shape[1]]
        world = (
            pos[None, None, :]
            + i[..., None] * dc * np.asarray(row_dir)
            + j[..., None] * dr * np.asarray(col_dir)
        )
        idx = (world - org) / sp
        ijk = np.rint(idx).astype(int)
        assert np.abs(idx - ijk).max() < 1e-6  # on the grid
        got = field[ijk[..., 2], ijk[..., 1], ijk[..., 0]]
        np.testing.assert_array_equal(got, values(pix))  # type: ignore[operator]


def test_axial_ct_series_in_hounsfield_units(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(5)
    stored = rng.integers(0, 4096, size=(7, 10, 12), dtype=np.uint16)
    folder = tmp_path / "export" / "PATIENT" / "SER3"
    written = write_series(folder, stored, order=[3, 0, 6, 1, 5, 2, 4])
    (folder / "README.txt").write_text("not DICOM")
    store = voxcast.convert(tmp_path / "export", tmp_path / "ct.zarr", progress=False)
    assert store.dtype == np.int16  # 12-bit + intercept -1024: HU fit int16 exactly
    assert store.shape == (7, 10, 12) and store.dims == ("z", "y", "x")
    assert store.spacing == pytest.approx((2.5, 0.8, 0.6))
    assert store.origin == pytest.approx((30.0, -120.0, -100.0))
    np.testing.assert_array_equal(store.read(), stored.astype(np.int16) - 1024)
    check_placement(
        store,
        written,
        row_dir=(1, 0, 0),
        col_dir=(0, 1, 0),
        pixel_spacing=(0.8, 0.6),
        values=lambda p: p.astype(np.int64) - 1024,
    )
    # One file of the series stands for its series (also as a bare name in the folder).
    one = voxcast.convert(folder / "IM0003", tmp_path / "one.zarr", progress=False)
    np.testing.assert_array_equal(one.read(), store.read())
    monkeypatch.chdir(folder)
    bare = voxcast.convert("IM0001", tmp_path / "bare.zarr", progress=False)
    np.testing.assert_array_equal(bare.read(), store.read())


@pytest.mark.parametrize(
    ("row_dir", "col_dir", "step"),
    [
        ((0.0, 1.0, 0.0), (0.0, 0.0, -1.0), (-1.5, 0.0, 0.0)),  # sagittal, slices towards -x
        ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 2.0, 0.0)),  # coronal
        ((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -3.0)),  # axial, flipped, descending
    ],
)
def test_reoriented_series_are_placed_by_their_headers(
    tmp_path: Path,
    row_dir: tuple[float, float, float],
    col_dir: tuple[float, float, float],
    step: tuple[float, float, float],
) -> None:
    stored = np.random.default_rng(6).integers(0, 4096, size=(5, 8, 9), dtype=np.uint16)
    written = write_series(tmp_path / "s", stored, row_dir=row_dir, col_dir=col_dir, step=step)
    store = voxcast.convert(tmp_path / "s", tmp_path / "s.zarr", progress=False)
    assert min(store.spacing) > 0
    check_placement(
        store,
        written,
        row_dir=row_dir,
        col_dir=col_dir,
        pixel_spacing=(0.8, 0.6),
        values=lambda p: p.astype(np.int64) - 1024,
    )


def test_float_rescale_and_series_choice(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    stored = np.random.default_rng(7).integers(0, 60000, size=(4, 6, 5), dtype=np.uint16)
    write_series(tmp_path / "d" / "a", stored, slope=0.25, intercept=-10.5, bits_stored=16)
    write_series(tmp_path / "d" / "b", stored[:3] % 4096, series_number=7)
    with pytest.raises(
        ValueError, match=r"holds 2 series .*series 3 'test 3' \(4 images.*dataset="
    ):
        voxcast.convert(tmp_path / "d", tmp_path / "x.zarr", progress=False)
    pet = voxcast.convert(tmp_path / "d", tmp_path / "f.zarr", dataset="3", progress=False)
    assert pet.dtype == np.float32
    np.testing.assert_allclose(pet.read(), stored * 0.25 - 10.5, rtol=1e-6)
    seven = voxcast.convert(tmp_path / "d", tmp_path / "7.zarr", dataset="7", progress=False)
    np.testing.assert_array_equal(seven.read(), (stored[:3] % 4096).astype(np.int16) - 1024)
    with pytest.raises(ValueError, match="no series matches '9'"):
        voxcast.convert(tmp_path / "d", tmp_path / "9.zarr", dataset="9", progress=False)
    # The command line says the same of the folder (not that it lacks store metadata).
    from voxcast.cli import main

    capsys.readouterr()
    slice_args = ["--axis", "z", "--at", "0", "-o", str(tmp_path / "s.npy")]
    for args in (["info", str(tmp_path / "d")], ["slice", str(tmp_path / "d"), *slice_args]):
        assert main(args) == 1
        err = capsys.readouterr().err
        assert "holds 2 series" in err and err.count("\n") == 1
    # --dataset picks the series there too, for info, slice, render and iso alike.
    assert main(["info", str(tmp_path / "d"), "--dataset", "7", "--json"]) == 0
    assert '"shape": [\n    3,' in capsys.readouterr().out
    assert main(["slice", str(tmp_path / "d"), "--dataset", "7", *slice_args]) == 0
    np.testing.assert_array_equal(
        np.load(tmp_path / "s.npy"), (stored[0] % 4096).astype(int) - 1024
    )
    png = str(tmp_path / "r.png")
    assert main(["render", str(tmp_path / "d"), "--dataset", "3", "-o", png, "--size", "16"]) == 0
    ply = str(tmp_path / "m.ply")
    assert main(["iso", str(tmp_path / "d"), "--dataset", "7", "--level", "0", "-o", ply]) == 0
    capsys.readouterr()
    assert main(["info", str(tmp_path / "7.zarr"), "--dataset", "7"]) == 1
    assert "--dataset applies to files" in capsys.readouterr().err


def test_localizers_in_the_series_are_left_out(tmp_path: Path) -> None:
    stored = np.random.default_rng(9).integers(0, 4096, size=(6, 8, 8), dtype=np.uint16)
    write_series(tmp_path / "s", stored, series_uid="1.2.3.4")
    # Two scout images in the same series: another plane (coronal), one of another size.
    write_series(
        tmp_path / "s",
        stored[:1],
        series_uid="1.2.3.4",
        col_dir=(0.0, 0.0, -1.0),
        prefix="SCOUT",
    )
    write_series(tmp_path / "s", stored[:1, :4], series_uid="1.2.3.4", prefix="SMALL")
    with pytest.warns(
        UserWarning, match="left out 2 images in other planes than its main stack of 6"
    ):
        store = voxcast.convert(tmp_path / "s", tmp_path / "s.zarr", progress=False)
    np.testing.assert_array_equal(store.read(), stored.astype(np.int16) - 1024)


def test_broken_series_are_refused(tmp_path: Path) -> None:
    stored = np.zeros((4, 3, 3), dtype=np.uint16)
    gaps = [(0.0, 0.0, z) for z in (0.0, 1.0, 2.0, 4.0)]
    write_series(tmp_path / "gap", stored, positions=gaps)
    with pytest.raises(ValueError, match=r"not evenly spaced \(gaps 1 to 2 mm: missing images\?\)"):
        voxcast.convert(tmp_path / "gap", tmp_path / "g.zarr", progress=False)
    twice = [(0.0, 0.0, z) for z in (0.0, 1.0, 1.0, 2.0)]
    write_series(tmp_path / "dup", stored, positions=twice)
    with pytest.raises(ValueError, match="lie at the same slice position"):
        voxcast.convert(tmp_path / "dup", tmp_path / "d.zarr", progress=False)
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match=r"neither a Zarr store .* nor a directory of"):
        voxcast.convert(tmp_path / "empty", tmp_path / "e.zarr", progress=False)
    assert not (tmp_path / "g.zarr").exists() and not (tmp_path / "d.zarr").exists()


def test_cli_converts_a_dicom_directory(tmp_path: Path) -> None:
    from voxcast.cli import main

    stored = np.random.default_rng(8).integers(0, 4096, size=(6, 8, 8), dtype=np.uint16)
    write_series(tmp_path / "ct", stored)
    assert main(["convert", str(tmp_path / "ct"), str(tmp_path / "ct.zarr"), "--no-progress"]) == 0
    store = voxcast.open(tmp_path / "ct.zarr")
    assert "DICOM series 3" in store.attrs["source"]
    np.testing.assert_array_equal(store.slice("z", 2), stored[2].astype(np.int16) - 1024)


def test_a_real_scanner_file(tmp_path: Path) -> None:
    """pydicom's bundled MR image (one slice of a real series): values as pydicom decodes
    them, spacing from PixelSpacing and SliceThickness, origin at ImagePositionPatient."""
    import shutil

    from pydicom.data import get_testdata_file

    src = get_testdata_file("MR_small.dcm")
    assert src is not None
    shutil.copy(src, tmp_path / "MR_small.dcm")
    ds = pydicom.dcmread(src)
    store = voxcast.convert(tmp_path / "MR_small.dcm", tmp_path / "mr.zarr", progress=False)
    np.testing.assert_array_equal(store.read()[0], ds.pixel_array)
    assert store.spacing == pytest.approx(
        (float(ds.SliceThickness), float(ds.PixelSpacing[0]), float(ds.PixelSpacing[1]))
    )
    assert store.origin == pytest.approx([float(v) for v in ds.ImagePositionPatient][::-1])


@pytest.mark.parametrize(
    "variant",
    [
        "MR_small_RLE.dcm",
        "MR_small_bigendian.dcm",
        "MR_small_implicit.dcm",
        "MR_small_jp2klossless.dcm",
        "MR_small_jpeg_ls_lossless.dcm",
    ],
)
def test_encodings_as_exports_carry_them(tmp_path: Path, variant: str) -> None:
    """The same MR image in the encodings scanners and PACS export (RLE, big-endian, implicit
    VR, JPEG 2000 and JPEG-LS lossless, the last two through the pylibjpeg plugins): the same
    voxels as the uncompressed file."""
    import shutil

    from pydicom.data import get_testdata_file

    ref = pydicom.dcmread(get_testdata_file("MR_small.dcm")).pixel_array
    src = get_testdata_file(variant)
    assert src is not None
    (tmp_path / "in").mkdir()
    shutil.copy(src, tmp_path / "in" / variant)
    store = voxcast.convert(tmp_path / "in", tmp_path / "v.zarr", progress=False)
    np.testing.assert_array_equal(store.read()[0], ref)


def test_rt_dose_grid_is_a_volume_in_gray(tmp_path: Path) -> None:
    """pydicom's RT Dose file: one multi-frame file, frames placed by GridFrameOffsetVector,
    32-bit values times DoseGridScaling."""
    import shutil

    from pydicom.data import get_testdata_file

    src = get_testdata_file("rtdose.dcm")
    assert src is not None
    shutil.copy(src, tmp_path / "dose.dcm")
    ds = pydicom.dcmread(src)
    store = voxcast.convert(tmp_path / "dose.dcm", tmp_path / "dose.zarr", progress=False)
    assert store.dtype == np.float32 and store.shape == (15, 10, 10)
    np.testing.assert_allclose(store.read(), ds.pixel_array * float(ds.DoseGridScaling), rtol=1e-6)
    offsets = [float(v) for v in ds.GridFrameOffsetVector]
    assert store.spacing == pytest.approx(
        (offsets[1] - offsets[0], *[float(v) for v in ds.PixelSpacing])
    )
    assert store.origin == pytest.approx([float(v) for v in ds.ImagePositionPatient][::-1])


def test_enhanced_multiframe_is_sorted_by_its_frame_positions(tmp_path: Path) -> None:
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.sequence import Sequence
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    rng = np.random.default_rng(10)
    stored = rng.integers(0, 4096, size=(5, 6, 7), dtype=np.uint16)
    order = [2, 4, 0, 3, 1]  # frame i of the file holds slice order[i]
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.4.1"  # Enhanced MR Image Storage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = 11
    ds.Rows, ds.Columns = 6, 7
    ds.NumberOfFrames = 5
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0

    def item(**kw: object) -> Dataset:
        d = Dataset()
        for k, v in kw.items():
            setattr(d, k, v)
        return d

    shared = item(
        PlaneOrientationSequence=Sequence([item(ImageOrientationPatient=[1, 0, 0, 0, 1, 0])]),
        PixelMeasuresSequence=Sequence([item(PixelSpacing=[0.9, 0.7], SliceThickness=3.0)]),
        PixelValueTransformationSequence=Sequence(
            [item(RescaleSlope=2.0, RescaleIntercept=-5.0, RescaleType="US")]
        ),
    )
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    ds.PerFrameFunctionalGroupsSequence = Sequence(
        [
            item(PlanePositionSequence=Sequence([item(ImagePositionPatient=[4.0, -2.0, 3.0 * k])]))
            for k in order
        ]
    )
    ds.PixelData = np.ascontiguousarray(stored[order], dtype="<u2").tobytes()
    ds.save_as(tmp_path / "mr.dcm", enforce_file_format=True)
    store = voxcast.convert(tmp_path / "mr.dcm", tmp_path / "mr.zarr", progress=False)
    assert store.dtype == np.float32  # slope 2: not integers of the stored type
    np.testing.assert_allclose(store.read(), stored * 2.0 - 5.0)
    assert store.spacing == pytest.approx((3.0, 0.9, 0.7))
    assert store.origin == pytest.approx((0.0, -2.0, 4.0))
    # Frames that say nothing of where they lie are refused by name.
    del ds.PerFrameFunctionalGroupsSequence
    ds.save_as(tmp_path / "bare.dcm", enforce_file_format=True)
    with pytest.raises(ValueError, match=r"bare\.dcm: a multi-frame image \(5 frames\) without"):
        voxcast.convert(tmp_path / "bare.dcm", tmp_path / "bare.zarr", progress=False)
