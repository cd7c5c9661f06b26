"""Every array of every layout is plain Zarr v3: zarr-python and tensorstore read it correctly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import voxcast


def _component_view(field: np.ndarray, code: str, k: int) -> np.ndarray:
    """The field points of component ``code``, from numpy indexing alone."""
    out = field
    for axis, bit in enumerate(code):
        idx = np.arange(field.shape[axis])
        keep = idx % k == 0 if bit == "0" else idx % k != 0
        out = np.compress(keep, out, axis=axis)
    return out


def _expected(store: voxcast.Store, field: np.ndarray, name: str) -> np.ndarray:
    if name == "data":
        return field
    assert store.k is not None
    return _component_view(field, name[1:], store.k)


@pytest.mark.parametrize("layout", ["component", "tuned", "zorder", "lexicographic"])
def test_zarr_python_reads_every_array(
    stores3: dict[str, voxcast.Store], field3: np.ndarray, layout: str
) -> None:
    import zarr

    store = stores3[layout]
    group = zarr.open_group(store.path, mode="r")
    assert group.attrs["voxcast"]["layout"]["name"] == layout
    names = [a["name"] for a in store.arrays]
    assert sorted(names) == sorted(group.array_keys())
    for name in names:
        arr = group[name]
        assert arr.metadata.zarr_format == 3
        np.testing.assert_array_equal(arr[...], _expected(store, field3, name))
        # a partial read exercises the shard index
        np.testing.assert_array_equal(
            arr[1:3, ..., -2:], _expected(store, field3, name)[1:3, ..., -2:]
        )


@pytest.mark.parametrize("layout", ["component", "tuned", "zorder", "lexicographic"])
def test_tensorstore_reads_every_array(
    stores3: dict[str, voxcast.Store], field3: np.ndarray, layout: str
) -> None:
    import tensorstore as ts

    store = stores3[layout]
    for a in store.arrays:
        t = ts.open(
            {"driver": "zarr3", "kvstore": {"driver": "file", "path": str(store.path / a["name"])}},
            read=True,
        ).result()
        assert list(t.domain.labels) == list(store.dims)
        np.testing.assert_array_equal(t.read().result(), _expected(store, field3, a["name"]))


@pytest.mark.parametrize("k", [2, 3])
def test_other_k_and_4d_interop(tmp_path_factory: pytest.TempPathFactory, k: int) -> None:
    import tensorstore as ts
    import zarr

    rng = np.random.default_rng(k)
    field = rng.standard_normal((5, 7, 6, 9)).astype(np.float32)
    store = voxcast.convert(field, tmp_path_factory.mktemp("k") / "s.zarr", k=k, progress=False)
    assert len(store.arrays) == 16
    for a in store.arrays:
        want = _expected(store, field, a["name"])
        np.testing.assert_array_equal(zarr.open_array(store.path / a["name"], mode="r")[...], want)
        t = ts.open(
            {"driver": "zarr3", "kvstore": {"driver": "file", "path": str(store.path / a["name"])}},
            read=True,
        ).result()
        np.testing.assert_array_equal(t.read().result(), want)


def test_isosurfaces_follow_data_another_writer_wrote_once_the_index_is_rebuilt(
    tmp_path: Path,
) -> None:
    import zarr

    a = np.zeros((10, 12, 14), np.float32)
    a[3:7, 3:7, 3:7] = 1.0
    path = tmp_path / "s.zarr"
    voxcast.convert(a, path, layout="lexicographic", index="2n", leaf=4, progress=False)
    b = a.copy()
    b[2:8, 2:8, 2:8] = 5.0
    zarr.open_array(path / "data", mode="r+")[...] = b
    store = voxcast.open(path)
    assert store.value_range == (0.0, 1.0)  # recorded at conversion: it does not follow
    truth = voxcast.marching_cubes(b, 3.0).num_faces
    assert truth > 0
    # Without an index the cut is read whatever the recorded range says.
    assert store.isosurface(3.0, index=None).num_faces == truth
    # A rebuilt index trusts its own range (the stale one would give an empty mesh).
    ix = store.build_index("2n", leaf=4, progress=False)
    assert ix.value_range == (0.0, 5.0)
    assert store.isosurface(3.0, index="2n").num_faces == truth
    assert store.isosurface(5.5, index="2n").num_faces == 0


@pytest.mark.parametrize("layout", ["zorder", "component"])
def test_shards_another_writer_left_out_read_as_the_fill_value(tmp_path: Path, layout: str) -> None:
    import zarr

    vol = np.random.default_rng(0).integers(1, 255, (40, 36, 34), dtype=np.uint8)
    path = tmp_path / "s.zarr"
    written = voxcast.convert(vol, path, layout=layout, progress=False).files()
    assert written
    group = zarr.open_group(path, mode="r+")
    # zarr-python deletes every shard it writes only the fill value to.
    for name in group.array_keys():
        group[name][...] = 0
    assert voxcast.open(path).files() == []
    np.testing.assert_array_equal(voxcast.open(path).read(), np.zeros_like(vol))
    if layout == "zorder":  # one array, the field itself: zarr-python reads what we must
        group["data"][3:9, 4:30, 2:20] = vol[3:9, 4:30, 2:20]
        fresh = voxcast.open(path)
        assert fresh.files()  # recreated, with only the written chunks in it
        want = np.asarray(group["data"][...])
        assert want[3:9, 4:30, 2:20].all() and not want[20:].any()
        np.testing.assert_array_equal(fresh.read(), want)
        np.testing.assert_array_equal(fresh.slice("x", 7), want[:, :, 7])
