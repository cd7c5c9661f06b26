"""Isosurface indexes (IA-2^n, 2^n, T-BON) and index-driven cut queries, checked against
independent references: marching cubes of the numpy cut volume, a brute-force scan of leaf
ranges, and numpy interpolation for fractional cuts."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import voxcast
from voxcast import datasets
from voxcast.mesh import concatenate

KINDS = ("ia", "2n", "tbon")


@pytest.fixture(scope="module")
def field() -> np.ndarray:
    return datasets.time_varying((20, 30, 26, 34), dtype="uint8").read(None)


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory, field: np.ndarray) -> dict[str, voxcast.Store]:
    d = tmp_path_factory.mktemp("index")
    out = {}
    # 20 steps only: regions may be shorter than a leaf edge, so the IA index has several.
    entropy = {"min_region_steps": 3}
    for kind in KINDS:
        out[kind] = voxcast.convert(
            field,
            d / f"{kind}.zarr",
            layout="bricks",
            index=kind,
            leaf=8,
            progress=False,
            entropy=entropy,
        )
    # An index on a store of another layout: leaves are read through the planner.
    comp = voxcast.convert(field, d / "component.zarr", layout="component", progress=False)
    comp.build_index("ia", leaf=8, progress=False, entropy=entropy)
    out["component"] = comp
    return out


def cut_volume(arr: np.ndarray, axis: int, at: float) -> np.ndarray:
    lo = int(np.floor(at))
    w = at - lo
    if w == 0:
        return np.ascontiguousarray(np.take(arr, lo, axis=axis))
    both = np.take(arr, [lo, lo + 1], axis=axis).astype(np.float32)
    return np.ascontiguousarray(
        (1.0 - w) * np.take(both, 0, axis=axis) + w * np.take(both, 1, axis=axis)
    )


def _canonical(faces: np.ndarray) -> np.ndarray:
    """Faces rotated so the smallest index comes first (orientation kept), rows sorted."""
    f = np.asarray(faces, dtype=np.int64)
    roll = np.argmin(f, axis=1)
    rows = np.stack([np.roll(r, -k) for r, k in zip(f, roll, strict=True)]) if len(f) else f
    return rows[np.lexsort(rows.T[::-1])] if len(rows) else rows


def same_mesh(a: voxcast.Mesh, b: voxcast.Mesh) -> None:
    """Same vertices (within float rounding), same oriented triangles, same normals."""
    from scipy.spatial import cKDTree

    assert a.num_faces == b.num_faces
    assert a.num_vertices == b.num_vertices
    if a.num_vertices == 0:
        return
    tree = cKDTree(b.vertices)
    dist, idx = tree.query(a.vertices)
    assert float(dist.max()) < 1e-4
    # Marching cubes may put distinct vertices at one point (a sample exactly at the level):
    # name every vertex by the first of b's vertices at its position.
    first = np.array([min(tree.query_ball_point(p, 1e-5)) for p in b.vertices])
    assert np.array_equal(_canonical(first[idx][a.faces]), _canonical(first[b.faces]))
    # Normals from the field gradient: leaves carry a one-sample halo, so they match.
    unique = first[idx] == idx
    np.testing.assert_allclose(a.normals[unique], b.normals[idx[unique]], atol=2e-3)


def check_watertight_inside(m: voxcast.Mesh, shape: tuple[int, ...]) -> None:
    """Every edge is shared by exactly two faces, except edges on the volume's boundary."""
    if m.num_faces == 0:
        return
    e = np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    assert counts.max() <= 2
    open_edges = uniq[counts == 1]
    hi = np.array([shape[2] - 1, shape[1] - 1, shape[0] - 1], dtype=np.float32)
    p, q = m.vertices[open_edges[:, 0]], m.vertices[open_edges[:, 1]]
    on = ((np.abs(p) < 1e-5) & (np.abs(q) < 1e-5)) | (
        (np.abs(p - hi) < 1e-4) & (np.abs(q - hi) < 1e-4)
    )
    assert on.any(axis=1).all(), "an open edge inside the volume"


CUTS = [
    {"t": 6},
    {"t": 7.5},
    {"t": 19},
    {"t": 18.25},
    {"z": 11},
    {"z": 15.5},
    {"y": 0},
    {"y": 12.75},
    {"x": 33},
    {"x": 7.5},
]


@pytest.mark.parametrize("name", [*KINDS, "component"])
@pytest.mark.parametrize("cut", CUTS, ids=lambda c: f"{next(iter(c))}{next(iter(c.values()))}")
def test_cut_equals_extract_of_the_interpolated_cut(
    stores: dict[str, voxcast.Store], field: np.ndarray, name: str, cut: dict[str, float]
) -> None:
    store = stores[name]
    ((axis, at),) = cut.items()
    level = 120.5
    mesh = store.isosurface(level, cut=cut)
    assert store.last_query is not None and store.last_query["index"] in KINDS
    ref = voxcast.marching_cubes(cut_volume(field, store.axis_index(axis), at), level)
    same_mesh(mesh, ref)
    check_watertight_inside(mesh, cut_volume(field, store.axis_index(axis), at).shape)
    # The same mesh without the index (the whole cut volume read).
    plain = store.isosurface(level, cut=cut, index=None)
    assert store.last_query["index"] is None
    same_mesh(plain, ref)


def brute_active_leaves(
    arr: np.ndarray, regions: list[dict], level: float, axis: int, at: float
) -> int:
    """Leaves whose overlap box spans the level and that own the cut position."""
    nt = arr.shape[0]
    owner = int(np.floor(at))
    count = 0
    for r in regions:
        st_, sz, sy, sx = r["leaf"]
        for t0 in range(r["start"], r["end"], st_):
            t1 = min(t0 + st_, r["end"])
            if axis == 0 and not t0 <= owner < t1:
                continue
            for z0 in range(0, arr.shape[1], sz):
                if axis == 1 and not z0 <= owner < z0 + sz:
                    continue
                for y0 in range(0, arr.shape[2], sy):
                    if axis == 2 and not y0 <= owner < y0 + sy:
                        continue
                    for x0 in range(0, arr.shape[3], sx):
                        if axis == 3 and not x0 <= owner < x0 + sx:
                            continue
                        box = arr[
                            t0 : min(t1 + 1, nt),
                            z0 : z0 + sz + 1,
                            y0 : y0 + sy + 1,
                            x0 : x0 + sx + 1,
                        ]
                        if box.min() <= level <= box.max():
                            count += 1
    return count


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("cut", [{"t": 9}, {"t": 4.5}, {"y": 12}, {"x": 20.5}])
def test_index_finds_exactly_the_active_leaves(
    stores: dict[str, voxcast.Store], field: np.ndarray, kind: str, cut: dict[str, float]
) -> None:
    store = stores[kind]
    ix = store.index(kind)
    ((axis, at),) = cut.items()
    level = 97.0
    store.isosurface(level, cut=cut, index=kind)
    q = store.last_query
    got = q["active_leaves"]
    assert got == brute_active_leaves(field, ix.regions, level, store.axis_index(axis), at)
    assert got > 0
    # Welding holds a shared vertex only until the last leaf on its edge is triangulated.
    assert 0 < q["seam_peak_entries"] < q["seam_vertices"] <= q["vertices"]


def test_index_kinds_have_the_expected_shapes(stores: dict[str, voxcast.Store]) -> None:
    ia, two, tbon = (stores[k].index(k) for k in KINDS)
    assert all(r["leaf"][1:] == [8, 8, 8] for r in ia.regions + two.regions + tbon.regions)
    assert [r["leaf"][0] for r in tbon.regions] == [1]
    assert tbon.regions[0]["trees"] == 20  # one tree per step
    assert two.regions[0]["leaf"][0] == 8
    assert len(ia.regions) >= 2  # calm and turbulent phases
    # The index is smaller where leaves are longer in time.
    assert ia.num_leaves < tbon.num_leaves
    assert tbon.size_bytes > two.size_bytes
    for ix in (ia, two, tbon):
        assert ix.size_bytes == ix.path.stat().st_size
        assert ix.path.parent.name == "index"


def test_batches_stream_and_concatenate(stores: dict[str, voxcast.Store]) -> None:
    store = stores["tbon"]
    seen: list[voxcast.MeshBatch] = []
    batches = list(
        store.iter_isosurface(
            120.5, cut={"x": 17.5}, fetch_depth=3, min_batch_leaves=1, callback=seen.append
        )
    )
    assert len(batches) > 3 and len(seen) == len(batches)
    assert store.last_query["batches"] >= len(batches)
    whole = store.isosurface(120.5, cut={"x": 17.5})
    same_mesh(concatenate(batches), whole)
    # Leaving the iterator early stops the query cleanly; the store stays usable.
    it = store.iter_isosurface(120.5, cut={"x": 17.5}, fetch_depth=3, min_batch_leaves=1)
    next(it)
    it.close()
    assert store.isosurface(120.5, cut={"x": 17.5}).num_faces == whole.num_faces


@pytest.mark.parametrize("kind", [*KINDS, "component"])
def test_whole_mesh_equals_the_concatenated_stream(
    stores: dict[str, voxcast.Store], kind: str
) -> None:
    # isosurface() appends batches natively as they are welded; the streamed batches with the
    # same parameters concatenate to exactly the same arrays.
    store = stores[kind]
    for cut in ({"t": 7.25}, {"z": 11}, {"y": 12.5}):
        opts = dict(cut=cut, fetch_depth=3, batch_leaves=5, min_batch_leaves=1)
        streamed = concatenate(list(store.iter_isosurface(120.5, **opts)))
        batches = store.last_query["batches"]
        whole = store.isosurface(120.5, **opts)
        assert whole.num_faces > 0, cut
        np.testing.assert_array_equal(whole.vertices, streamed.vertices)
        np.testing.assert_array_equal(whole.normals, streamed.normals)
        np.testing.assert_array_equal(whole.faces, streamed.faces)
        q = store.last_query
        assert q["index"] in KINDS and q["batches"] == batches > 1
        assert q["faces"] == whole.num_faces and q["vertices"] == whole.num_vertices
    # A callback still sees every batch (the streamed path).
    seen: list[voxcast.MeshBatch] = []
    with_cb = voxcast.iso.isosurface(store, 120.5, cut={"t": 7.25}, callback=seen.append)
    assert len(seen) > 0 and sum(b.num_faces for b in seen) == with_cb.num_faces


def test_level_outside_the_range_is_an_empty_mesh(stores: dict[str, voxcast.Store]) -> None:
    m = stores["ia"].isosurface(1e6, cut={"t": 3})
    assert m.num_faces == 0 and m.num_vertices == 0
    m = stores["ia"].isosurface(-5.0, cut={"y": 3.5})
    assert m.num_faces == 0


def test_bad_cuts_are_clear_errors(stores: dict[str, voxcast.Store]) -> None:
    s = stores["ia"]
    with pytest.raises(IndexError, match="outside"):
        s.isosurface(100, cut={"t": 19.5})
    with pytest.raises(IndexError, match="outside"):
        s.isosurface(100, cut={"x": -1})
    with pytest.raises(ValueError, match="unknown axis"):
        s.isosurface(100, cut={"w": 2})
    with pytest.raises(ValueError, match="needs a cut"):
        s.isosurface(100)
    with pytest.raises(ValueError, match="unknown index kind"):
        s.build_index("octree")
    with pytest.raises(FileNotFoundError):
        stores["component"].index("tbon")


def test_stale_and_corrupted_indexes_are_reported(
    stores: dict[str, voxcast.Store], field: np.ndarray, tmp_path: Path
) -> None:
    src = stores["ia"]
    other = voxcast.convert(
        field, tmp_path / "other.zarr", layout="bricks", index="ia", leaf=8, progress=False
    )
    # An index copied from another store of the same shape: stale.
    shutil.copy(src.path / "index" / "ia.vxi", other.path / "index" / "ia.vxi")
    with pytest.raises(voxcast.StaleIndexError, match="stale index"):
        other.index("ia")
    with pytest.raises(voxcast.StaleIndexError):
        other.isosurface(100, cut={"t": 2})
    assert issubclass(voxcast.StaleIndexError, voxcast.StoreFormatError)
    # A flipped byte: the checksum catches it.
    other.build_index("ia", progress=False)
    path = other.path / "index" / "ia.vxi"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))
    with pytest.raises(voxcast.CorruptIndexError, match="checksum"):
        other.index("ia")
    path.write_bytes(bytes(data[:10]))
    with pytest.raises(voxcast.CorruptIndexError):
        other.index("ia")
    assert issubclass(voxcast.CorruptIndexError, voxcast.CorruptStoreError)
    # Rebuilding replaces it atomically (no temporary files left).
    ix = other.build_index("ia", progress=False)
    assert other.index("ia").num_nodes == ix.num_nodes
    assert sorted(p.name for p in (other.path / "index").iterdir()) == ["ia.vxi"]


def _bricks_2n(arr: np.ndarray, path: Path, *, overwrite: bool = False) -> voxcast.Store:
    """``arr`` as a bricks store with a 2^n index of 8³ leaves."""
    return voxcast.convert(
        np.ascontiguousarray(arr),
        path,
        layout="bricks",
        index="2n",
        leaf=8,
        overwrite=overwrite,
        progress=False,
    )


def test_an_index_object_of_another_store_or_version_is_refused(
    field: np.ndarray, tmp_path: Path
) -> None:
    path = tmp_path / "s.zarr"
    old = _bricks_2n(field, path).index("2n")
    other = _bricks_2n(field[:, ::-1], tmp_path / "o.zarr")
    new = _bricks_2n(field[::-1], path, overwrite=True)
    # Used as is, either would address the wrong blocks (wrong meshes, no error).
    for ix in (old, other.index("2n")):
        with pytest.raises(voxcast.StaleIndexError, match="another store or another version"):
            new.isosurface(100, cut={"t": 2}, index=ix)
        with pytest.raises(voxcast.StaleIndexError):
            list(new.iter_isosurface(100, cut={"t": 2}, index=ix))
    ref = voxcast.marching_cubes(np.ascontiguousarray(field[::-1][2]), 100)
    same_mesh(new.isosurface(100, cut={"t": 2}, index=new.index("2n")), ref)


def test_a_handle_opened_before_a_reconversion_never_mixes_versions(
    field: np.ndarray, tmp_path: Path
) -> None:
    path = tmp_path / "s.zarr"
    _bricks_2n(field, path)
    before = voxcast.open(path)
    first_step = before[0]  # opens some shards of the first version
    every = voxcast.open(path)
    every.read()  # opens all of them: it can still read the first version whole
    _bricks_2n(field[::-1], path, overwrite=True)
    # Shards it had open still read the first version; any other read says what happened.
    np.testing.assert_array_equal(before[0], first_step)
    with pytest.raises(voxcast.StoreReplacedError, match="replaced"):
        before.read()
    assert issubclass(voxcast.StoreReplacedError, voxcast.StoreFormatError)
    # The new index on disk is not this handle's, and this handle's never lands there.
    with pytest.raises(voxcast.StaleIndexError):
        before.index("2n")
    saved = (path / "index" / "2n.vxi").read_bytes()
    for handle in (before, every):  # fails reading, or (every) when saving
        with pytest.raises(voxcast.StoreReplacedError):
            handle.build_index("2n", leaf=8, progress=False)
    assert (path / "index" / "2n.vxi").read_bytes() == saved
    np.testing.assert_array_equal(voxcast.open(path).read(), field[::-1])


@pytest.mark.parametrize("kind", ["2n", "tbon", "ia"])
def test_a_small_index_build_budget_reads_bands_of_rows_not_more(
    field: np.ndarray, tmp_path: Path, kind: str
) -> None:
    store = voxcast.convert(field, tmp_path / "s.zarr", layout="zorder", progress=False)
    roomy = store.build_index(kind, leaf=8, progress=False)
    # 1 KiB: less than one z-row of leaves, so bands of y-rows (the floor: one row of leaves).
    tight = store.build_index(kind, leaf=8, memory="1K", progress=False)
    assert tight.num_nodes == roomy.num_nodes and tight.value_range == roomy.value_range
    for cut in ({"t": 3}, {"y": 5.5}):
        same_mesh(
            store.isosurface(100, cut=cut, index=kind),
            store.isosurface(100, cut=cut, index=None),
        )


def test_three_d_store_full_volume_through_the_index(tmp_path: Path) -> None:
    vol = np.ascontiguousarray(datasets.marschner_lobb_uint8(45)[:41, 3:40, :])
    store = voxcast.convert(
        vol, tmp_path / "v.zarr", layout="bricks", index="2n", leaf=8, progress=False
    )
    level = float(np.percentile(vol, 60)) + 0.5
    m = store.isosurface(level)
    assert store.last_query["index"] == "2n"
    same_mesh(m, voxcast.marching_cubes(vol, level))
    with pytest.raises(ValueError, match="3-D"):
        store.isosurface(level, cut={"z": 3})


def test_float_field_and_spacing(tmp_path: Path) -> None:
    arr = datasets.time_varying((9, 17, 19, 21), dtype="float32").read(None)
    store = voxcast.convert(
        arr,
        tmp_path / "f.zarr",
        layout="bricks",
        index="ia",
        leaf=4,
        spacing=(2.0, 0.5, 0.75, 1.25),
        origin=(0, 1, 2, 3),
        progress=False,
    )
    cut = {"y": 9.4}
    m = store.isosurface(0.4, cut=cut)
    vol = cut_volume(arr, 2, 9.4)  # (t, z, x)
    ref = voxcast.marching_cubes(vol, 0.4, spacing=(2.0, 0.5, 1.25), origin=(0.0, 1.0, 3.0))
    same_mesh(m, ref)


@settings(
    max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    shape=st.tuples(st.integers(2, 9), st.integers(2, 12), st.integers(2, 12), st.integers(2, 12)),
    kind=st.sampled_from(KINDS),
    leaf=st.integers(2, 5),
    axis=st.integers(0, 3),
    frac=st.floats(0, 1),
    seed=st.integers(0, 2**16),
)
def test_random_fields_and_cuts(
    tmp_path_factory: pytest.TempPathFactory,
    shape: tuple[int, int, int, int],
    kind: str,
    leaf: int,
    axis: int,
    frac: float,
    seed: int,
) -> None:
    rng = np.random.default_rng(seed)
    # Smooth-ish random field: cumulative sums keep the surface coherent.
    arr = np.cumsum(rng.integers(0, 3, size=shape), axis=1).astype(np.uint16)
    d = tmp_path_factory.mktemp("prop")
    store = voxcast.convert(
        arr, d / "s.zarr", layout="bricks", index=kind, leaf=leaf, progress=False
    )
    at = frac * (shape[axis] - 1)
    level = float(np.median(arr)) + 0.5
    dims = ("t", "z", "y", "x")
    m = store.isosurface(level, cut={dims[axis]: at})
    same_mesh(m, voxcast.marching_cubes(cut_volume(arr, axis, at), level))
    ix = store.index(kind)
    assert store.last_query["active_leaves"] == brute_active_leaves(
        arr, ix.regions, level, axis, at
    )


def test_cli_index_and_iso(stores: dict[str, voxcast.Store], tmp_path: Path) -> None:
    store = stores["component"]
    run = [sys.executable, "-m", "voxcast.cli"]
    r = subprocess.run(
        [*run, "index", str(store.path), "--kind", "tbon", "--leaf", "8", "--no-progress"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert "tbon index" in r.stdout and "nodes" in r.stdout
    out = tmp_path / "m.ply"
    r = subprocess.run(
        [
            *run,
            "iso",
            str(store.path),
            "--level",
            "120.5",
            "--cut",
            "t=4.5",
            "--index",
            "tbon",
            "-o",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert "via the tbon index" in r.stdout and out.stat().st_size > 0
    r = subprocess.run(
        [*run, "iso", str(store.path), "--level", "1", "--cut", "t=99", "-o", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode != 0 and "outside" in r.stderr and "Traceback" not in r.stderr


def test_plan_bricks_and_info_lists_indexes(stores: dict[str, voxcast.Store]) -> None:
    p = voxcast.plan((40, 64, 64, 64), "uint8", layout="bricks", index="tbon", leaf=16)
    assert p["description"]["regions"] == [[0, 40, 1]]
    assert p["description"]["arrays"][0]["chunk"] == [1, 16, 16, 16]
    with pytest.raises(ValueError, match="needs the data"):
        voxcast.plan((40, 64, 64, 64), "uint8", layout="bricks", index="ia")
    r = subprocess.run(
        [sys.executable, "-m", "voxcast.cli", "info", str(stores["ia"].path)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0 and "index      ia:" in r.stdout
