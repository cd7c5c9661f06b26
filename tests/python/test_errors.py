"""Every bad input gets a clear error naming what and where."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import voxcast
from voxcast import sources


@pytest.fixture()
def small(tmp_path: Path) -> voxcast.Store:
    arr = np.arange(6 * 7 * 8, dtype=np.uint8).reshape(6, 7, 8)
    return voxcast.convert(arr, tmp_path / "s.zarr", layout="zorder", progress=False)


def test_unknown_axis_and_out_of_range(small: voxcast.Store) -> None:
    with pytest.raises(ValueError, match=r"unknown axis 'w'.*\['z', 'y', 'x'\]"):
        small.slice("w", 0)
    with pytest.raises(IndexError, match=r"at=7 is outside axis 'z'.*0\.\.5"):
        small.slice("z", 7)
    with pytest.raises(IndexError, match="outside"):
        small.slice("x", -0.5)
    with pytest.raises(ValueError, match="resolution"):
        small.slice("x", 1, resolution="quarter")
    with pytest.raises(TypeError, match="at must be a number"):
        small.slice("x", "1")  # type: ignore[arg-type]
    with pytest.raises(IndexError, match="out of bounds for axis 'y'"):
        small[:, 7]
    with pytest.raises(TypeError, match="unsupported index"):
        small[[0, 1]]


def test_destination_exists(tmp_path: Path, small: voxcast.Store) -> None:
    arr = np.zeros((4, 4, 4), np.uint8)
    with pytest.raises(FileExistsError, match=r"s\.zarr.*overwrite=True"):
        voxcast.convert(arr, small.path, progress=False)
    store = voxcast.convert(arr, small.path, overwrite=True, progress=False)
    assert store.shape == (4, 4, 4)


def test_unsupported_dtype_and_layout(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match="complex128"):
        voxcast.convert(np.zeros((3, 3), np.complex128), tmp_path / "a.zarr", progress=False)
    with pytest.raises(ValueError, match="unknown layout 'hilbert'"):
        voxcast.convert(
            np.zeros((3, 3), np.uint8), tmp_path / "b.zarr", layout="hilbert", progress=False
        )
    with pytest.raises(ValueError, match="k must be"):
        voxcast.convert(np.zeros((3, 3), np.uint8), tmp_path / "c.zarr", k=1, progress=False)
    with pytest.raises(ValueError, match="memory budget"):
        voxcast.convert(
            np.zeros((64, 64, 64), np.uint8), tmp_path / "d.zarr", memory=1024, progress=False
        )
    assert not any(tmp_path.iterdir())


def test_raw_size_mismatch(tmp_path: Path) -> None:
    raw = tmp_path / "v.raw"
    raw.write_bytes(bytes(100))
    with pytest.raises(ValueError, match=r"v\.raw.*1000.*100"):
        voxcast.convert(raw, tmp_path / "r.zarr", shape=(10, 10, 10), dtype="uint8", progress=False)


def test_missing_store_and_metadata(tmp_path: Path, small: voxcast.Store) -> None:
    with pytest.raises(FileNotFoundError, match="nowhere"):
        voxcast.open(tmp_path / "nowhere.zarr")
    group = small.path / "zarr.json"
    doc = json.loads(group.read_text())
    del doc["attributes"]["voxcast"]["dims"]
    group.write_text(json.dumps(doc))
    with pytest.raises(voxcast.StoreFormatError, match=r"zarr\.json.*dims"):
        voxcast.open(small.path)
    group.write_text("{not json")
    with pytest.raises(voxcast.StoreFormatError, match="not valid JSON"):
        voxcast.open(small.path)
    group.unlink()
    with pytest.raises(voxcast.StoreFormatError, match=r"no zarr\.json"):
        voxcast.open(small.path)


def test_inconsistent_array_metadata(tmp_path: Path) -> None:
    store = voxcast.convert(np.zeros((6, 8, 10), np.uint8), tmp_path / "c.zarr", progress=False)
    arr = store.path / "c010" / "zarr.json"
    doc = json.loads(arr.read_text())
    doc["shape"][0] += 1
    arr.write_text(json.dumps(doc))
    with pytest.raises(voxcast.StoreFormatError, match=r"c010.*axis 0"):
        voxcast.open(store.path)


def test_corrupted_and_truncated_shards(small: voxcast.Store) -> None:
    shard = small.files()[0]
    data = bytearray(shard.read_bytes())
    data[-7] ^= 0xFF  # inside the index, before the crc
    shard.write_bytes(bytes(data))
    store = voxcast.open(small.path)
    with pytest.raises(voxcast.CorruptStoreError, match=r"checksum"):
        store.slice("z", 1)
    shard.write_bytes(bytes(data[:10]))
    store = voxcast.open(small.path)
    with pytest.raises(voxcast.CorruptStoreError, match=r"truncated"):
        store[...]


class _Failing(sources.Source):
    """A source that fails half-way through, like a dying disk or a Ctrl-C."""

    def __init__(self) -> None:
        super().__init__((40, 16, 16), np.dtype("uint8"), name="failing test source")
        self.calls = 0

    def _read(self, box: tuple[slice, ...]) -> np.ndarray:
        self.calls += 1
        if self.calls > 2:
            raise OSError("simulated read failure")
        return np.zeros(tuple(s.stop - s.start for s in box), np.uint8)


def test_a_grid_json_cannot_hold_is_refused_and_the_old_store_kept(
    tmp_path: Path, small: voxcast.Store
) -> None:
    before = small.read()
    arr = np.zeros((3, 4, 5), np.uint8)
    for kw, needle in (
        ({"origin": (float("nan"), 0, 0)}, r"origin\[0\] = nan must be finite"),
        ({"spacing": (1, float("inf"), 1)}, r"spacing\[1\] = inf must be finite and > 0"),
        ({"spacing": (1, 1, 0)}, r"spacing\[2\] = 0.0 must be finite and > 0"),
        ({"spacing": (-1, 1, 1)}, r"spacing\[0\] = -1.0"),
    ):
        with pytest.raises(ValueError, match=needle):
            voxcast.convert(arr, small.path, overwrite=True, progress=False, **kw)
        np.testing.assert_array_equal(voxcast.open(small.path).read(), before)
    # From a source: named as the source's, with what to pass instead.
    import xarray as xr

    da = xr.DataArray(arr, dims=("z", "y", "x"))
    src = sources.open_source(da)
    src.spacing = (1.0, float("nan"), 1.0)  # as a header with a NaN step would give
    with pytest.raises(ValueError, match=r"its spacing .*pass spacing="):
        voxcast.convert(src, tmp_path / "n.zarr", progress=False)
    assert not (tmp_path / "n.zarr").exists()


def test_failed_conversion_leaves_nothing_valid(tmp_path: Path) -> None:
    src = _Failing()
    dst = tmp_path / "f.zarr"
    with pytest.raises(OSError, match="simulated"):
        voxcast.convert(src, dst, layout="zorder", memory=8 * 1024, progress=False)
    assert src.calls == 3
    assert not dst.exists()
    assert list(tmp_path.iterdir()) == []


def test_killed_conversion_never_opens(tmp_path: Path) -> None:
    # A conversion killed mid-way (SIGKILL: no cleanup runs) leaves only a hidden temporary
    # directory; the destination does not exist and the temporary one is not a store.
    script = f"""
import os, numpy as np, voxcast
from voxcast import sources
class S(sources.Source):
    def __init__(self):
        super().__init__((256, 32, 32), np.dtype('uint8'), name='s')
        self.n = 0
    def _read(self, box):
        self.n += 1
        if self.n == 3:
            os.kill(os.getpid(), 9)
        return np.ones(tuple(b.stop - b.start for b in box), np.uint8)
voxcast.convert(S(), {str(tmp_path / "k.zarr")!r}, layout='zorder', memory=64 * 1024, progress=False)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == -9
    assert not (tmp_path / "k.zarr").exists()
    leftovers = list(tmp_path.iterdir())
    assert leftovers and all(p.name.startswith(".k.zarr.voxcast-tmp") for p in leftovers)
    for p in leftovers:
        with pytest.raises(voxcast.StoreFormatError):
            voxcast.open(p)
    # The next conversion to that path says they are there (and leaves them: on a shared
    # filesystem the process might run elsewhere).
    with pytest.warns(UserWarning, match=r"1 temporary directory of interrupted conversions"):
        voxcast.convert(np.ones((4, 4, 4), np.uint8), tmp_path / "k.zarr", progress=False)
    assert all(p.exists() for p in leftovers)


def test_overwriting_leaves_nothing_beside_the_store_and_ignores_old_leftovers(
    tmp_path: Path,
) -> None:
    dst = tmp_path / "b.zarr"
    # A folder a killed conversion of an older version left under the old fixed trash name.
    (tmp_path / ".b.zarr.old").mkdir()
    (tmp_path / ".b.zarr.old" / "zarr.json").write_text("{}")  # not empty: a rename onto it fails
    for value in (1, 2, 3):
        arr = np.full((4, 5, 6), value, np.uint8)
        voxcast.convert(arr, dst, overwrite=True, progress=False)
        np.testing.assert_array_equal(voxcast.open(dst).read(), arr)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".b.zarr.old", "b.zarr"]


def test_a_terminated_conversion_cleans_up(tmp_path: Path) -> None:
    import signal
    import time

    np.save(tmp_path / "v.npy", np.zeros((64, 256, 256), np.uint8))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "voxcast.cli",
            "convert",
            str(tmp_path / "v.npy"),
            str(tmp_path / "o.zarr"),
            "--layout",
            "lexicographic",
            "--memory",
            "64K",
            "--no-progress",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".o.zarr.voxcast-tmp-*")) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, "the conversion ended before it could be terminated"
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=60)[1]
    # Python's default would die on the spot, leaving the temporary store behind.
    assert proc.returncode == 143 and err.strip().splitlines()[-1] == "voxcast: terminated", err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.npy"]


def test_memory_budget_bounds_source_reads(tmp_path: Path) -> None:
    class Recording(sources.ArraySource):
        biggest = 0

        def _read(self, box: tuple[slice, ...]) -> np.ndarray:
            out = super()._read(box)
            Recording.biggest = max(Recording.biggest, out.nbytes)
            return out

    arr = np.random.default_rng(1).integers(0, 255, (64, 48, 80), dtype=np.uint8)
    for layout in voxcast.LAYOUTS:
        Recording.biggest = 0
        budget = 128 * 1024
        store = voxcast.convert(
            Recording(arr, name="recording"),
            tmp_path / f"{layout}.zarr",
            layout=layout,
            memory=budget,
            progress=False,
        )
        assert 0 < Recording.biggest <= budget // 2, (layout, Recording.biggest)
        np.testing.assert_array_equal(store[...], arr)


def test_isosurface_arguments_are_checked_by_name(tmp_path: Path) -> None:
    """Counts and levels reach the native side checked: a negative count is a ValueError
    naming it (not an OverflowError naming nothing), a non-number a TypeError."""
    rng = np.random.default_rng(0)
    field = rng.random((3, 8, 8, 8)).astype(np.float32)
    store = voxcast.convert(
        field, tmp_path / "b.zarr", layout="bricks", index="2n", leaf=4, progress=False
    )
    for name in ("fetch_depth", "batch_leaves", "min_batch_leaves", "batch_planes"):
        if name != "batch_planes":  # plane batches belong to the streamed queries
            with pytest.raises(ValueError, match=name):
                store.isosurface(0.5, cut={"t": 1}, **{name: -1})
        with pytest.raises(ValueError, match=name):
            list(store.iter_isosurface(0.5, cut={"t": 1}, **{name: -1}))
    with pytest.raises(TypeError, match="fetch_depth must be an integer"):
        store.isosurface(0.5, cut={"t": 1}, fetch_depth="2")
    for bad in ("0.5", None, [1]):
        with pytest.raises(TypeError, match="level must be a number"):
            voxcast.marching_cubes(field[0], bad)  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="level must be a number"):
            store.isosurface(bad, cut={"t": 1})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="level must be a finite number"):
        voxcast.marching_cubes(field[0], 10**400)
    for kw, err in (
        ({"leaf": True}, TypeError),
        ({"leaf": 2.5}, TypeError),
        ({"leaf": 0}, ValueError),
        ({"max_steps": -1}, ValueError),
    ):
        with pytest.raises(err, match=next(iter(kw))):
            store.build_index("ia", **kw)  # type: ignore[arg-type]


def test_convert_builds_the_index_with_its_leaf_sizes(tmp_path: Path) -> None:
    """convert(index=..., leaf=, max_steps=) on a layout other than bricks plans the index's
    leaves with them (they were dropped); a max_steps that is not a power of two caps the IA
    leaves at the power of two below it."""
    v = np.random.default_rng(0).random((12, 8, 8, 8)).astype(np.float32)
    s = voxcast.convert(
        v, tmp_path / "c.zarr", layout="component", index="ia", leaf=4, max_steps=2, progress=False
    )
    leaves = [r["leaf"] for r in s.index("ia").regions]
    assert all(lf[1:] == [4, 4, 4] and lf[0] <= 2 for lf in leaves), leaves
    ix = s.build_index("ia", leaf=4, max_steps=3)
    assert all(r["leaf"][0] in (1, 2) for r in ix.regions), ix.regions


def test_mesh_files_keep_float32_coordinates_and_empty_glb_reads_in_vtk(tmp_path: Path) -> None:
    import trimesh
    import vtk

    v = np.zeros((2, 2, 2), np.float32)
    v[0, 0, 0] = 1
    m = voxcast.marching_cubes(v, 0.96, origin=(0, 0, 100000.0))
    assert m.vertices[:, 0].max() > 100000.0
    for ext in ("obj", "ply", "glb", "vtp"):
        m.save(tmp_path / f"d.{ext}")
    got = trimesh.load(tmp_path / "d.obj", process=False)
    np.testing.assert_array_equal(np.asarray(got.vertices, np.float32), m.vertices)
    # An empty mesh (a level outside the data) as .glb: trimesh and VTK read it, no error.
    voxcast.Mesh().save(tmp_path / "e.glb")
    assert len(trimesh.load(tmp_path / "e.glb").geometry) == 0
    errors: list[str] = []
    r = vtk.vtkGLTFReader()
    r.AddObserver("ErrorEvent", lambda *_: errors.append("error"))
    r.SetFileName(str(tmp_path / "e.glb"))
    r.Update()
    assert not errors


def test_cli_iso_errors_and_empty_meshes(tmp_path: Path) -> None:
    """One-line errors (never a traceback) for bad counts and thin or 2-D files; an empty mesh
    says whether the level is outside the values or just crosses no cube."""

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "voxcast.cli", *args], capture_output=True, text=True
        )

    ar = tmp_path / "ar.npy"
    np.save(ar, np.arange(27, dtype="f4").reshape(3, 3, 3))
    out = str(tmp_path / "c.ply")
    p = run("iso", str(ar), "--level", "26", "-o", out)
    assert p.returncode == 0 and "no cube has samples on both sides of the level" in p.stdout
    p = run("iso", str(ar), "--level", "99", "-o", out)
    assert "empty: the level is outside the values (0..26)" in p.stdout
    p = run("iso", str(ar), "--level", "13", "--resolution", "half", "-o", out)
    assert p.returncode == 1 and "at half resolution; marching cubes needs at least 2" in p.stderr
    p = run("iso", str(ar), "--level", "13", "--fetch-depth", "-1", "-o", out)
    assert p.returncode == 2 and "not a non-negative integer" in p.stderr
    two = tmp_path / "two.npy"
    np.save(two, np.zeros((4, 4), "f4"))
    p = run("iso", str(two), "--level", ".5", "-o", out)
    assert p.returncode == 1 and "isosurfaces need a 3-D volume" in p.stderr
    for proc in (p,):
        assert "Traceback" not in proc.stderr
