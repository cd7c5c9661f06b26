"""Store queries equal numpy's on the same data, for every layout, dtype, rank and k."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import voxcast

DTYPES = ["uint8", "uint16", "int16", "float32", "float64"]


def _random_field(rng: np.random.Generator, shape: tuple[int, ...], dtype: str) -> np.ndarray:
    if np.dtype(dtype).kind == "f":
        return rng.standard_normal(shape).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(info.min, info.max, size=shape, endpoint=True, dtype=dtype)


def test_layout_names() -> None:
    assert set(voxcast.LAYOUTS) == {"component", "tuned", "zorder", "lexicographic", "bricks"}


@pytest.mark.parametrize("layout", ["component", "tuned", "zorder", "lexicographic"])
def test_every_slice_of_every_axis(
    stores3: dict[str, voxcast.Store], field3: np.ndarray, layout: str
) -> None:
    store = stores3[layout]
    assert store.shape == field3.shape
    assert store.dims == ("z", "y", "x")
    assert store.dtype == field3.dtype
    assert store.layout == layout
    for j, name in enumerate(store.dims):
        for at in range(field3.shape[j]):
            np.testing.assert_array_equal(store.slice(name, at), np.take(field3, at, axis=j))
            half = store.slice(name, at, resolution="half")
            np.testing.assert_array_equal(half, np.take(field3, at, axis=j)[1::2, 1::2])


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_random_fields_and_hyperslabs(
    tmp_path_factory: pytest.TempPathFactory, data: st.DataObject
) -> None:
    ndim = data.draw(st.integers(2, 4), label="ndim")
    shape = tuple(
        data.draw(st.lists(st.integers(1, 11), min_size=ndim, max_size=ndim), label="shape")
    )
    dtype = data.draw(st.sampled_from(DTYPES), label="dtype")
    # bricks (the isosurface-index layout) stores 3-D and 4-D fields only.
    layouts = [name for name in voxcast.LAYOUTS if name != "bricks" or ndim in (3, 4)]
    layout = data.draw(st.sampled_from(layouts), label="layout")
    k = data.draw(st.integers(2, 4), label="k")
    arr = _random_field(np.random.default_rng(data.draw(st.integers(0, 2**32 - 1))), shape, dtype)
    path = tmp_path_factory.mktemp("h") / "s.zarr"
    store = voxcast.convert(arr, path, layout=layout, k=k, progress=False)
    np.testing.assert_array_equal(store[...], arr)
    for _ in range(4):
        key = []
        for n in shape:
            kind = data.draw(st.sampled_from(["int", "slice", "full"]))
            if kind == "int":
                key.append(data.draw(st.integers(-n, n - 1)))
            elif kind == "slice":
                start = data.draw(st.one_of(st.none(), st.integers(-n - 2, n + 2)))
                stop = data.draw(st.one_of(st.none(), st.integers(-n - 2, n + 2)))
                step = data.draw(st.sampled_from([None, 1, 2, 3, -1, -2, 2**64, -(2**64 - 1)]))
                key.append(slice(start, stop, step))
            else:
                key.append(slice(None))
        np.testing.assert_array_equal(store[tuple(key)], arr[tuple(key)])
    axis = data.draw(st.integers(0, ndim - 1))
    at = data.draw(st.integers(0, shape[axis] - 1))
    np.testing.assert_array_equal(store.slice(axis, at), np.take(arr, at, axis=axis))


def test_index_arrays_are_refused_by_name(stores3: dict[str, voxcast.Store]) -> None:
    store = next(iter(stores3.values()))
    for key in (np.array([0, 2]), np.array([True, False] * 2), (slice(None), [1, 3])):
        with pytest.raises(TypeError, match="index array"):
            store[key]


def test_fractional_slice_interpolates(
    stores3: dict[str, voxcast.Store], field3: np.ndarray
) -> None:
    for store in stores3.values():
        got = store.slice("y", 12.25)
        ref = 0.75 * field3[:, 12, :].astype(np.float32) + 0.25 * field3[:, 13, :].astype(
            np.float32
        )
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, ref, rtol=1e-6)
        half = store.slice("x", 3.5, resolution="half")
        ref = 0.5 * (
            field3[1::2, 1::2, 3].astype(np.float32) + field3[1::2, 1::2, 4].astype(np.float32)
        )
        np.testing.assert_allclose(half, ref, rtol=1e-6)
        # the last grid value is allowed exactly
        np.testing.assert_array_equal(
            store.slice("x", float(field3.shape[2] - 1)), field3[:, :, -1]
        )


def test_half_resolution_reads_one_contiguous_run(stores3: dict[str, voxcast.Store]) -> None:
    for layout in ("component", "tuned"):
        store = stores3[layout]
        store.clear_cache()
        for axis in ("x", "y", "z"):
            store.slice(axis, 10, resolution="half")
            io = store.last_io
            assert io is not None
            assert io.runs == 1, (layout, axis, io)
            assert io.requests == 1, (layout, axis, io)
            assert len(io.per_array) == 1, (layout, axis, io)
            if layout == "component":
                # whole-plane page cells here: exactly the payload
                assert io.block_bytes == io.payload_bytes, (layout, axis, io)
            assert io.contiguity == 1.0


def test_io_accounting_is_consistent(stores3: dict[str, voxcast.Store]) -> None:
    store = stores3["zorder"]
    store.clear_cache()
    store.slice("x", 5)
    io = store.last_io
    assert io is not None
    assert io.payload_bytes == 21 * 34 * 2
    assert io.bytes_read >= io.block_bytes >= io.payload_bytes
    assert math.isclose(io.effectiveness, io.payload_bytes / io.bytes_read)
    assert math.isclose(io.contiguity, 1 / io.runs)
    assert io.requests <= io.runs
    assert io.cache_hits == 0
    store.slice("x", 5)
    again = store.last_io
    assert again is not None and again.cache_hits == again.chunks and again.bytes_read == 0


def test_k2_zero_component_is_the_decimated_field(
    stores3: dict[str, voxcast.Store], field3: np.ndarray
) -> None:
    import zarr

    store = stores3["component"]
    c000 = zarr.open_array(store.path / "c000", mode="r")
    np.testing.assert_array_equal(c000[...], field3[::2, ::2, ::2])


def test_4d_defaults_and_time_slices(tmp_path: Path) -> None:
    arr = np.arange(5 * 6 * 7 * 8, dtype=np.float32).reshape(5, 6, 7, 8)
    store = voxcast.convert(arr, tmp_path / "t.zarr", progress=False)
    assert store.dims == ("t", "z", "y", "x")
    np.testing.assert_array_equal(store.slice("t", 2), arr[2])
    np.testing.assert_allclose(store.slice("t", 2.5), 0.5 * (arr[2] + arr[3]))
    np.testing.assert_array_equal(store.slice("t", 2, resolution="half"), arr[2, 1::2, 1::2, 1::2])
    assert store.value_range == (0.0, float(arr.max()))


def _bilinear_section(arr: np.ndarray, j: int, at: float, t: float) -> np.ndarray:
    """Reference: the section axis j = at at time t by numpy, weights from the definition."""

    def lerp(a: np.ndarray, axis: int, pos: float) -> np.ndarray:
        lo = int(np.floor(pos))
        w = pos - lo
        hi = min(lo + 1, a.shape[axis] - 1)
        a0 = np.take(a, lo, axis=axis).astype(np.float64)
        return a0 if w == 0 else (1 - w) * a0 + w * np.take(a, hi, axis=axis)

    return lerp(lerp(arr, j, at), 0, t)


@pytest.mark.parametrize("layout", ["component", "zorder"])
def test_sections_of_4d_stores_at_a_time(tmp_path: Path, layout: str) -> None:
    rng = np.random.default_rng(7)
    arr = rng.integers(0, 255, size=(5, 6, 7, 9), dtype=np.uint8)
    store = voxcast.convert(arr, tmp_path / "s.zarr", layout=layout, progress=False)
    for j, name in ((1, "z"), (2, "y"), (3, "x")):
        for at, t in ((2, 3), (2.25, 3), (2, 1.5), (3.75, 0.5), (0, 4), (arr.shape[j] - 1, 4)):
            got = store.slice(name, at, t=t)
            want = _bilinear_section(arr, j, at, t)
            assert (
                got.shape
                == want.shape
                == tuple(n for a, n in enumerate(arr.shape) if a not in (0, j))
            )
            if float(at).is_integer() and float(t).is_integer():
                # Grid positions: the stored samples themselves, in the store's dtype.
                assert got.dtype == np.uint8
                np.testing.assert_array_equal(got, want)
            else:
                assert got.dtype == np.float32
                np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-4)
            half = store.slice(name, at, t=t, resolution="half")
            np.testing.assert_allclose(half, want[1::2, 1::2], rtol=1e-6, atol=1e-4)
    # A section asks only for the samples it needs: one z plane of two time steps.
    store.clear_cache()
    store.slice("z", 3, t=1.5)
    io = store.last_io
    assert io is not None and io.payload_bytes == 2 * 7 * 9


@settings(
    max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_random_sections_at_random_times(
    tmp_path_factory: pytest.TempPathFactory, data: st.DataObject
) -> None:
    """Any layout, dtype and k: the section of a spatial axis at a (fractional) position and
    time equals the bilinear reference, full and half resolution."""
    shape = tuple(data.draw(st.lists(st.integers(2, 9), min_size=4, max_size=4), label="shape"))
    dtype = data.draw(st.sampled_from(DTYPES), label="dtype")
    layout = data.draw(st.sampled_from(list(voxcast.LAYOUTS)), label="layout")
    k = data.draw(st.integers(2, 3), label="k")
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    arr = _random_field(rng, shape, dtype)
    store = voxcast.convert(
        arr, tmp_path_factory.mktemp("sec") / "s.zarr", layout=layout, k=k, progress=False
    )
    j = data.draw(st.integers(1, 3), label="axis")
    quarter = st.integers(0, 4 * (shape[j] - 1)).map(lambda q: q / 4)
    at = data.draw(quarter, label="at")
    t = data.draw(st.integers(0, 4 * (shape[0] - 1)).map(lambda q: q / 4), label="t")
    want = _bilinear_section(arr.astype(np.float64), j, at, t)
    got = store.slice(j, at, t=t)
    # float32 interpolation: a few units in the last place of the largest value.
    tol = 4e-7 * max(1.0, float(np.abs(arr.astype(np.float64)).max()))
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=tol)
    if float(at).is_integer() and float(t).is_integer():
        assert got.dtype == arr.dtype
    half = store.slice(j, at, t=t, resolution="half")
    np.testing.assert_allclose(half, want[1::2, 1::2], rtol=1e-6, atol=tol)


def test_section_errors(tmp_path: Path, stores3: dict[str, voxcast.Store]) -> None:
    arr = np.zeros((3, 4, 5, 6), dtype=np.float32)
    store = voxcast.convert(arr, tmp_path / "e.zarr", progress=False)
    with pytest.raises(IndexError, match=r"t=3 is outside axis 't'.*0\.\.2"):
        store.slice("z", 1, t=3)
    with pytest.raises(IndexError, match=r"t=-0\.5"):
        store.slice("z", 1, t=-0.5)
    with pytest.raises(TypeError, match="t must be a number"):
        store.slice("z", 1, t="1")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sliced axis already"):
        store.slice("t", 1, t=1)
    with pytest.raises(ValueError, match="t= applies to 4-D stores; this store is 3-D"):
        stores3["component"].slice("z", 1, t=0)


def test_role_names_stand_in_for_other_axis_names(tmp_path: Path) -> None:
    arr = np.arange(3 * 4 * 5 * 6, dtype=np.float32).reshape(3, 4, 5, 6)
    sim = voxcast.convert(
        arr, tmp_path / "sim.zarr", dims=("time", "depth", "lat", "lon"), progress=False
    )
    assert [sim.axis_index(r) for r in ("t", "z", "y", "x")] == [0, 1, 2, 3]
    assert sim.axis_index("time") == 0 and sim.axis_index("lon") == 3
    np.testing.assert_array_equal(sim.slice("t", 2), arr[2])
    np.testing.assert_array_equal(sim.slice("x", 1, t=2), arr[2, :, :, 1])
    # The contract's cut names work on such stores too, for isosurfaces and rendering.
    mesh = sim.isosurface(150.5, cut={"t": 1})
    assert mesh.num_faces > 0
    assert mesh.num_faces == voxcast.marching_cubes(arr[1], 150.5).num_faces
    # A role name never picks an axis that a role already names: in (t, y, x), z is unknown.
    series = voxcast.convert(arr[:, 0], tmp_path / "ts.zarr", dims=("t", "y", "x"), progress=False)
    assert series.axis_index("t") == 0
    with pytest.raises(
        ValueError, match=r"unknown axis 'z': this store's axes are \['t', 'y', 'x'\]"
    ):
        series.axis_index("z")


def test_nan_is_stored_and_ignored_by_value_range(tmp_path: Path) -> None:
    arr = np.ones((4, 5, 6), dtype=np.float32)
    arr[1, 2, 3] = np.nan
    arr[0, 0, 0] = -2
    store = voxcast.convert(arr, tmp_path / "n.zarr", progress=False)
    np.testing.assert_array_equal(store[...], arr)
    assert store.value_range == (-2.0, 1.0)


def test_custom_dims_and_spacing(tmp_path: Path) -> None:
    arr = np.zeros((3, 4, 5), dtype=np.uint8)
    store = voxcast.convert(
        arr, tmp_path / "d.zarr", dims=("a", "b", "c"), spacing=(2.0, 1.0, 0.5), progress=False
    )
    assert store.dims == ("a", "b", "c")
    assert store.spacing == (2.0, 1.0, 0.5)
    assert store.slice("b", 1).shape == (3, 5)


def test_lexicographic_priority_by_name(tmp_path: Path, field3: np.ndarray) -> None:
    store = voxcast.convert(
        field3,
        tmp_path / "l.zarr",
        layout="lexicographic",
        priority=("x", "z", "y"),
        progress=False,
    )
    assert store.layout_params["priority"] == [2, 0, 1]
    store.clear_cache()
    store.slice("x", 4)
    assert store.last_io is not None and store.last_io.runs == 1
    np.testing.assert_array_equal(store.slice("x", 4), field3[:, :, 4])


def test_time_varying_store_streams_in_bounded_memory(tmp_path: Path) -> None:
    from voxcast import datasets

    store = datasets.time_varying_store(
        tmp_path / "tv.zarr", (6, 16, 20, 24), memory="256K", progress=False
    )
    ref = datasets.time_varying((6, 16, 20, 24)).read()
    assert store.dims == ("t", "z", "y", "x")
    np.testing.assert_array_equal(store[...], ref)
    np.testing.assert_array_equal(store.slice("t", 3), ref[3])


def test_a_source_passed_in_stays_open(tmp_path: Path) -> None:
    from voxcast import sources

    src = sources.open_source(np.arange(4 * 5 * 6, dtype=np.uint8).reshape(4, 5, 6))
    voxcast.convert(src, tmp_path / "a.zarr", progress=False)
    second = voxcast.convert(src, tmp_path / "b.zarr", layout="zorder", progress=False)
    np.testing.assert_array_equal(second[...], src.read())


def test_both_read_backends_give_the_same_values(tmp_path: Path) -> None:
    from voxcast import datasets

    ref = datasets.time_varying((6, 16, 20, 24), dtype="uint8").read()
    path = tmp_path / "tv.zarr"
    voxcast.convert(ref, path, layout="zorder", progress=False)
    stores = {io: voxcast.open(path, io=io, cache_bytes="64K") for io in ("threads", "auto")}
    assert stores["threads"].io_backend == "threads"
    assert stores["auto"].io_backend in ("io_uring", "threads")
    for store in stores.values():
        for _ in range(2):  # the second pass mixes cached blocks with reads
            np.testing.assert_array_equal(store[...], ref)
            np.testing.assert_array_equal(store.slice("y", 7), ref[:, :, 7])
            np.testing.assert_array_equal(store[2:5, 3:11, ::3, 5], ref[2:5, 3:11, ::3, 5])
    with pytest.raises(ValueError, match="io must be"):
        voxcast.open(path, io="aio")


def test_concurrent_queries_on_one_store(tmp_path: Path) -> None:
    from concurrent.futures import ThreadPoolExecutor

    from voxcast import datasets

    ref = datasets.time_varying((6, 16, 20, 24), dtype="uint8").read()
    store = voxcast.convert(ref, tmp_path / "tv.zarr", layout="component", progress=False)
    jobs = [(axis, a) for axis in ("t", "z", "y", "x") for a in range(0, 6, 2)] * 4

    def one(job: tuple[str, int]) -> bool:
        axis, a = job
        j = store.axis_index(axis)
        want = np.take(ref, a, axis=j)
        return bool(np.array_equal(store.slice(axis, a), want))

    with ThreadPoolExecutor(4) as ex:  # each plan gets its own ring (or reads through the pool)
        assert all(ex.map(one, jobs))


def test_store_is_a_context_manager_and_refuses_queries_once_closed(tmp_path: Path) -> None:
    vol = np.arange(4 * 5 * 6, dtype=np.uint8).reshape(4, 5, 6)
    voxcast.convert(vol, tmp_path / "c.zarr", progress=False)
    with voxcast.open(tmp_path / "c.zarr") as s:
        assert not s.closed
        np.testing.assert_array_equal(s.read(), vol)
    assert s.closed and s.shape == (4, 5, 6)
    with pytest.raises(ValueError, match="closed"):
        s.read()
    with pytest.raises(ValueError, match="closed"):
        s.slice("z", 1)
    s.close()  # idempotent
    # The files are released: the store can be replaced at once.
    voxcast.convert(vol[::-1].copy(), tmp_path / "c.zarr", progress=False, overwrite=True)
    with voxcast.open(tmp_path / "c.zarr") as s2:
        np.testing.assert_array_equal(s2.read(), vol[::-1])


@pytest.mark.parametrize("as_object", [False, True])
def test_a_store_converts_into_another_layout(tmp_path: Path, as_object: bool) -> None:
    rng = np.random.default_rng(7)
    vol = rng.integers(0, 255, size=(5, 9, 10, 11), dtype=np.uint8)
    first = voxcast.convert(
        vol,
        tmp_path / "a.zarr",
        layout="component",
        dims=("t", "z", "y", "x"),
        spacing=(0.5, 1, 2, 3),
        origin=(10, -1, -2, -3),
        progress=False,
    )
    src = first if as_object else tmp_path / "a.zarr"
    with voxcast.convert(src, tmp_path / "b.zarr", layout="zorder", progress=False) as second:
        np.testing.assert_array_equal(second.read(), vol)
        assert second.layout == "zorder"
        assert (second.dims, second.spacing, second.origin) == (
            first.dims,
            first.spacing,
            first.origin,
        )
    # A Store passed in stays open; the one opened from a path is closed again.
    assert not first.closed
    np.testing.assert_array_equal(first.slice("t", 2), vol[2])
    first.close()
    # In place, as a new layout: the old store is read while the new one is written beside it.
    with voxcast.convert(
        tmp_path / "a.zarr",
        tmp_path / "a.zarr",
        layout="lexicographic",
        overwrite=True,
        progress=False,
    ) as again:
        assert again.layout == "lexicographic"
        np.testing.assert_array_equal(again.read(), vol)


def test_stores_of_fields_with_nan_or_infinities_open_and_read_back(tmp_path: Path) -> None:
    vol = np.linspace(-1, 1, 4 * 5 * 6, dtype=np.float32).reshape(4, 5, 6)
    vol[0, 0, 0], vol[1, 2, 3], vol[3, 4, 5] = np.inf, np.nan, -np.inf
    voxcast.convert(vol, tmp_path / "f.zarr", progress=False)
    with voxcast.open(tmp_path / "f.zarr") as s:
        # The range of the finite samples; the samples themselves are kept as they were.
        lo, hi = s.value_range
        assert math.isfinite(lo) and math.isfinite(hi) and -1 <= lo < hi <= 1
        np.testing.assert_array_equal(s.read(), vol)


def test_opening_a_plain_zarr_array_says_to_convert_it(tmp_path: Path) -> None:
    import zarr

    zarr.create_array(tmp_path / "plain.zarr", shape=(4, 4, 4), dtype="uint8", chunks=(2, 2, 2))
    with pytest.raises(voxcast.StoreFormatError, match="not a voxcast store; convert it"):
        voxcast.open(tmp_path / "plain.zarr")
    with voxcast.convert(tmp_path / "plain.zarr", tmp_path / "s.zarr", progress=False) as s:
        assert s.shape == (4, 4, 4)
