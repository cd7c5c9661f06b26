"""The command line: the contract's commands, one-line errors with a non-zero exit code."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image


def run(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        [sys.executable, "-m", "voxcast.cli", *args], capture_output=True, text=True
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"voxcast {' '.join(args)} failed: {proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def npy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("cli") / "v.npy"
    arr = np.fromfunction(
        lambda t, z, y, x: (t + z + y + x) % 251, (6, 10, 12, 14), dtype=np.int64
    ).astype(np.uint8)
    np.save(p, arr)
    return p


def test_convert_info_slice(npy: Path, tmp_path: Path) -> None:
    dst = tmp_path / "s.zarr"
    out = run("convert", str(npy), str(dst), "--layout", "component", "--k", "2", "--no-progress")
    assert "wrote" in out.stdout
    info = json.loads(run("info", str(dst), "--json").stdout)
    assert info["dims"] == ["t", "z", "y", "x"] and info["shape"] == [6, 10, 12, 14]
    assert "c0000" in run("info", str(dst)).stdout
    arr = np.load(npy)
    run(
        "slice",
        str(dst),
        "--axis",
        "t",
        "--at",
        "2",
        "--resolution",
        "half",
        "-o",
        str(tmp_path / "t.npy"),
    )
    np.testing.assert_array_equal(np.load(tmp_path / "t.npy"), arr[2, 1::2, 1::2, 1::2])
    # PNG needs a 2-D slice: a 4-D store's slice is 3-D, so it is refused with a clear message
    bad = run(
        "slice", str(dst), "--axis", "t", "--at", "2", "-o", str(tmp_path / "t.png"), check=False
    )
    assert bad.returncode == 1 and bad.stderr.startswith("voxcast: error:") and "2-D" in bad.stderr
    assert not (tmp_path / "t.png").exists()


def test_sections_of_a_4d_store_as_png_and_tiff(npy: Path, tmp_path: Path) -> None:
    import tifffile

    dst = tmp_path / "s.zarr"
    run("convert", str(npy), str(dst), "--no-progress", "--spacing", "1,4,1,0.5")
    arr = np.load(npy).astype(np.float64)
    # z = 3 at t = 2.5: a 2-D section; physical aspect by default (y spacing 1, x 0.5: each
    # y row shows twice as tall as an x column is wide).
    png = tmp_path / "z.png"
    out = run("slice", str(dst), "--axis", "z", "--at", "3", "--t", "2.5", "-o", str(png))
    assert "z=3 t=2.5" in out.stdout
    assert np.asarray(Image.open(png)).shape == (2 * 12, 14, 3)
    run("slice", str(dst), "--axis", "z", "--at", "3", "--t", "2", "--aspect", "sample",
        "-o", str(png))  # fmt: skip
    assert np.asarray(Image.open(png)).shape == (12, 14, 3)
    # y = 5 at t = 1: rows are z (spacing 4), columns x (0.5): rows stretched 8x.
    run("slice", str(dst), "--axis", "y", "--at", "5", "--t", "1", "-o", str(png))
    assert np.asarray(Image.open(png)).shape == (8 * 10, 14, 3)
    # TIFF keeps the raw values (the bilinear section here) and the spacing as resolution.
    tif = tmp_path / "z.tif"
    run("slice", str(dst), "--axis", "z", "--at", "3", "--t", "2.5", "-o", str(tif))
    np.testing.assert_allclose(tifffile.imread(tif), 0.5 * (arr[2, 3] + arr[3, 3]), atol=1e-4)
    with tifffile.TiffFile(tif) as f:
        tags = f.pages[0].tags
        assert tags["XResolution"].value == (2, 1) and tags["YResolution"].value == (1, 1)
    # A t-slice is 3-D: a TIFF stack, but not a PNG; the message says what to give.
    run("slice", str(dst), "--axis", "t", "--at", "4", "-o", str(tif))
    np.testing.assert_array_equal(tifffile.imread(tif), arr[4])
    for args, hint in (
        (["--axis", "z", "--at", "3"], "give --t for one time step"),
        (["--axis", "t", "--at", "1"], "--axis z --at 10 --t 1"),
    ):
        bad = run("slice", str(dst), *args, "-o", str(tmp_path / "bad.png"), check=False)
        assert bad.returncode == 1 and hint in bad.stderr and len(bad.stderr.splitlines()) == 1
    assert not (tmp_path / "bad.png").exists()


def test_a_section_over_time(tmp_path: Path) -> None:
    from PIL import Image

    t, _, y, x = np.mgrid[0:5, 0:4, 0:6, 0:7].astype(np.float32)
    field = 10.0 * t + y + 0.1 * x  # brighter with time
    np.save(tmp_path / "f.npy", field)
    store = tmp_path / "f.zarr"
    run("convert", str(tmp_path / "f.npy"), str(store), "--no-progress")
    times = [0.0, 1.5, 3.0, 4.0]
    # A stack of sections: the bilinear section at each time.
    run(
        "slice",
        str(store),
        "--axis",
        "z",
        "--at",
        "2.5",
        "--t",
        "0:4:1.5",
        "-o",
        str(tmp_path / "s.npy"),
    )
    np.testing.assert_allclose(
        np.load(tmp_path / "s.npy"), [10.0 * ti + y[0, 0] + 0.1 * x[0, 0] for ti in times[:3]]
    )
    # Frames share one display range, so later (brighter) times look brighter.
    out = run(
        "slice", str(store), "--axis", "z", "--at", "1", "--t", "0:4", "-o", str(tmp_path / "p.png")
    )
    assert "display range" in out.stdout
    means = [np.asarray(Image.open(tmp_path / f"p_{i:03d}.png")).mean() for i in range(5)]
    assert means == sorted(means) and means[-1] > means[0] + 100
    run(
        "slice", str(store), "--axis", "x", "--at", "3", "--t", "1:3", "-o", str(tmp_path / "a.gif")
    )
    with Image.open(tmp_path / "a.gif") as im:
        assert im.n_frames == 3
    bad = run(
        "slice",
        str(store),
        "--axis",
        "z",
        "--at",
        "1",
        "--t",
        "2:6",
        "-o",
        str(tmp_path / "b.gif"),
        check=False,
    )
    assert bad.returncode == 1 and "reaches outside the store's time steps 0..4" in bad.stderr


def test_info_describes_a_file_before_it_is_converted(npy: Path, tmp_path: Path) -> None:
    import nibabel as nib

    nii = tmp_path / "b.nii.gz"
    affine = np.diag([0.5, 0.75, 2.0, 1.0])
    affine[:3, 3] = (-10.0, 20.0, 5.0)
    nib.save(nib.Nifti1Image(np.zeros((6, 5, 4), dtype=np.int16), affine), nii)
    info = json.loads(run("info", str(nii), "--json").stdout)
    assert info["shape"] == [4, 5, 6] and info["dims"] == ["z", "y", "x"]
    assert info["dtype"] == "int16" and info["recorded"] == {"spacing": True, "origin": True}
    assert info["spacing"] == [2.0, 0.75, 0.5] and info["origin"] == [5.0, 20.0, -10.0]
    # The store convert writes records the same.
    run("convert", str(nii), str(tmp_path / "b.zarr"), "--no-progress")
    stored = json.loads(run("info", str(tmp_path / "b.zarr"), "--json").stdout)
    assert {k: stored[k] for k in ("dims", "shape", "dtype", "spacing", "origin")} == {
        k: info[k] for k in ("dims", "shape", "dtype", "spacing", "origin")
    }
    text = run("info", str(npy)).stdout
    assert "not a voxcast store" in text and "t=6  z=10  y=12  x=14" in text
    assert "(not recorded)" in text
    # `slice` reads a file as it is; `index` needs a store and says how to convert the file.
    arr = np.load(npy).astype(np.float64)
    sec = tmp_path / "s.npy"
    out = run("slice", str(npy), "--axis", "z", "--at", "1.5", "--t", "2", "-o", str(sec))
    assert "(not a voxcast store)" in out.stdout
    np.testing.assert_allclose(np.load(sec), 0.5 * (arr[2, 1] + arr[2, 2]))
    half = tmp_path / "h.npy"
    run("slice", str(npy), "--axis", "t", "--at", "3", "--resolution", "half", "-o", str(half))
    np.testing.assert_array_equal(np.load(half), arr[3, 1::2, 1::2, 1::2])
    bad = run("index", str(npy), check=False)
    assert bad.returncode == 1 and len(bad.stderr.splitlines()) == 1
    assert "not a voxcast store but NumPy file" in bad.stderr and "voxcast convert" in bad.stderr


def test_label_volumes_keep_their_values(tmp_path: Path) -> None:
    """An int32 label file: info names both types, slice keeps int32, convert stores uint16."""
    labels = np.arange(4 * 5 * 6, dtype=np.int32).reshape(4, 5, 6) * 500
    path = tmp_path / "labels.npy"
    np.save(path, labels)
    info = json.loads(run("info", str(path), "--json").stdout)
    assert info["file_dtype"] == "int32" and info["dtype"] == "float64"
    assert "int32 (read as float64; convert stores the smallest" in run("info", str(path)).stdout
    sec = tmp_path / "s.npy"
    run("slice", str(path), "--axis", "y", "--at", "2", "-o", str(sec))
    assert np.load(sec).dtype == np.int32
    np.testing.assert_array_equal(np.load(sec), labels[:, 2])
    out = run("convert", str(path), str(tmp_path / "l.zarr"), "--no-progress").stdout
    assert "uint16" in out
    run("slice", str(tmp_path / "l.zarr"), "--axis", "x", "--at", "5", "-o", str(sec))
    np.testing.assert_array_equal(np.load(sec), labels[:, :, 5])


def test_physical_aspect_stretches_within_a_bound() -> None:
    from voxcast.imaging import MAX_STRETCHED_PIXELS, physical_size

    assert physical_size((10, 20), (1.0, 1.0)) == (10, 20)
    assert physical_size((10, 20), (4.0, 1.0)) == (40, 20)
    assert physical_size((10, 20), (1.0, 0.5)) == (20, 20)
    # Few sections far apart: the stretch stops at the bound, no axis shrinks below its samples.
    assert physical_size((100, 512), (1000.0, 1.0)) == (MAX_STRETCHED_PIXELS, 512)
    assert physical_size((9000, 20), (1.0, 1.0)) == (9000, 20)
    with pytest.raises(ValueError, match="two positive numbers"):
        physical_size((3, 3), (0.0, 1.0))


def test_a_closed_pipe_ends_quietly(npy: Path, tmp_path: Path) -> None:
    dst = tmp_path / "s.zarr"
    run("convert", str(npy), str(dst), "--no-progress")
    # The reader is gone before the command writes (as `voxcast info STORE | head -0`).
    proc = subprocess.Popen(
        [sys.executable, "-m", "voxcast.cli", "info", str(dst)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141 and err == ""


def test_png_with_window_level(tmp_path: Path) -> None:
    arr = np.linspace(0, 1000, 20 * 30 * 40, dtype=np.float32).reshape(20, 30, 40)
    np.save(tmp_path / "v.npy", arr)
    run("convert", str(tmp_path / "v.npy"), str(tmp_path / "s.zarr"), "--no-progress")
    png = tmp_path / "x.png"
    run(
        "slice",
        str(tmp_path / "s.zarr"),
        "--axis",
        "x",
        "--at",
        "7.5",
        "-o",
        str(png),
        "--cmap",
        "viridis",
        "--window",
        "400",
        "--level",
        "500",
    )
    img = np.asarray(Image.open(png))
    assert img.shape == (20, 30, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 5


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["info", "/nonexistent/store.zarr"], "not found"),
        (["slice", "STORE", "--axis", "w", "--at", "0", "-o", "OUT.npy"], "unknown axis"),
        (["slice", "STORE", "--axis", "x", "--at", "99", "-o", "OUT.npy"], "outside axis"),
        (["convert", "NPY", "STORE", "--no-progress"], "already exists (pass --overwrite"),
        (
            ["convert", "RAW", "DST", "--shape", "4x4x4", "--dtype", "uint8", "--no-progress"],
            "bytes",
        ),
    ],
)
def test_errors_are_one_line(npy: Path, tmp_path: Path, args: list[str], needle: str) -> None:
    store = tmp_path / "s.zarr"
    run("convert", str(npy), str(store), "--no-progress")
    raw = tmp_path / "v.raw"
    raw.write_bytes(bytes(10))
    subst = {
        "STORE": str(store),
        "NPY": str(npy),
        "OUT.npy": str(tmp_path / "o.npy"),
        "RAW": str(raw),
        "DST": str(tmp_path / "d.zarr"),
    }
    proc = run(*[subst.get(a, a) for a in args], check=False)
    assert proc.returncode == 1, proc
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("voxcast: error:") and needle in lines[0], (
        proc.stderr
    )


def test_an_unexpected_error_is_one_line_too(
    npy: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from voxcast import cli

    def broken(a: object) -> int:
        raise RuntimeError("a library's own error")

    monkeypatch.setattr(cli, "cmd_info", broken)
    monkeypatch.delenv("VOXCAST_TRACEBACK", raising=False)
    assert cli.main(["info", str(npy)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("voxcast: error: RuntimeError: a library's"), err
    assert "VOXCAST_TRACEBACK=1" in err[0]
    monkeypatch.setenv("VOXCAST_TRACEBACK", "1")
    with pytest.raises(RuntimeError):
        cli.main(["info", str(npy)])


def test_each_benchmark_has_its_own_help() -> None:
    for which, option in (("slicing", "--cold"), ("render", "--datasets"), ("index", "--workdir")):
        proc = run("bench", which, "--help")
        assert f"voxcast.bench.{which}" in proc.stdout and option in proc.stdout, proc.stdout


def test_usage_error_exit_code() -> None:
    proc = run("slice", check=False)
    assert proc.returncode == 2


def test_demo_quick(tmp_path: Path) -> None:
    proc = run("demo", "--quick", "--out", str(tmp_path / "demo"))
    assert "half" in proc.stdout and "full" in proc.stdout and "triangles" in proc.stdout
    if "MRI brain skipped" not in proc.stdout:
        # The brain's surface and frame at half resolution, beside full resolution.
        assert "at full resolution" in proc.stdout and "at half (one of" in proc.stdout
        assert "MRI brain, half res., out of core" in proc.stdout
    assert len(list((tmp_path / "demo").glob("*.glb"))) == 2
    pngs = sorted((tmp_path / "demo").glob("*.png"))
    assert len(pngs) >= 6
    # The 4-D field over its time steps: one frame per step (8 in the quick demo).
    with Image.open(tmp_path / "demo" / "render-field4d-evolve.gif") as gif:
        assert gif.n_frames == 8


def test_iso_command(npy: Path, tmp_path: Path) -> None:
    import trimesh

    store = tmp_path / "s.zarr"
    run("convert", str(npy), str(store), "--no-progress")
    out = tmp_path / "m.glb"
    proc = run("iso", str(store), "--level", "20.5", "--cut", "t=2.5", "-o", str(out))
    assert "triangles" in proc.stdout
    mesh = trimesh.load(out, force="mesh", process=False)
    assert len(mesh.faces) > 0
    assert "open (it meets the volume's boundary" in proc.stdout  # (t+z+y+x) % 251: planes
    # --closed caps it at the boundary: a closed surface enclosing the region above the level.
    shut = run(
        "iso", str(store), "--level", "20.5", "--cut", "t=2.5", "--closed", "-o", str(out)
    ).stdout
    assert "closed, encloses a volume of" in shut and "(closed: the whole cut volume" in shut
    assert trimesh.load(out, force="mesh").is_watertight
    # A closed surface: its area and the volume it encloses, against trimesh's.
    ball = tmp_path / "ball.npy"
    z, y, x = np.mgrid[:24, :24, :24]
    np.save(ball, (100 - ((z - 11.5) ** 2 + (y - 11.5) ** 2 + (x - 11.5) ** 2)).astype(np.float32))
    closed = run("iso", str(ball), "--level", "0", "-o", str(tmp_path / "b.ply")).stdout
    tm = trimesh.load(tmp_path / "b.ply", force="mesh", process=False)
    area = float(closed.split("  area ")[1].split(",")[0])
    assert area == pytest.approx(tm.area, rel=1e-4) and "closed, encloses a volume of" in closed
    enclosed = float(closed.split("encloses a volume of ")[1].split()[0])
    assert enclosed == pytest.approx(tm.volume, rel=1e-4) and enclosed > 0
    # Half resolution, of the file and of a store of it: the odd samples' surface, closed, a
    # quarter of the triangles or fewer, enclosing about the same volume.
    bstore = tmp_path / "ball.zarr"
    run("convert", str(ball), str(bstore), "--no-progress")
    for src in (ball, bstore):
        half = run(
            "iso", str(src), "--level", "0", "--resolution", "half", "-o", str(tmp_path / "h.ply")
        ).stdout
        assert "half resolution" in half and "closed, encloses a volume of" in half, half
        th = trimesh.load(tmp_path / "h.ply", force="mesh", process=False)
        assert 0 < len(th.faces) < len(tm.faces) / 3
        assert th.volume == pytest.approx(tm.volume, rel=0.08)
    bad = run("iso", str(store), "--level", "1", "--cut", "t=99", "-o", str(out), check=False)
    assert bad.returncode == 1 and "outside" in bad.stderr
    bad = run("iso", str(store), "--level", "1", "--cut", "t", "-o", str(out), check=False)
    assert bad.returncode == 2


def test_iso_series_over_a_cut_range(npy: Path, tmp_path: Path) -> None:
    """`--cut t=START:STOP[:STEP]` (any axis) writes one mesh per position, each the surface
    that position's single cut gives; a range reaching outside the axis writes nothing."""
    import trimesh

    import voxcast

    store = tmp_path / "s.zarr"
    run("convert", str(npy), str(store), "--no-progress")
    out = tmp_path / "m.ply"
    proc = run("iso", str(store), "--level", "20.5", "--cut", "t=1:4:1.5", "-o", str(out))
    names = sorted(p.name for p in tmp_path.glob("m_*.ply"))
    assert names == ["m_000.ply", "m_001.ply", "m_002.ply"], names
    assert "wrote m_000.ply .. m_002.ply: 3 meshes" in proc.stdout
    with voxcast.open(store) as s:
        for name, t in zip(names, (1.0, 2.5, 4.0), strict=True):
            want = s.isosurface(20.5, cut={"t": t})
            got = trimesh.load(tmp_path / name, force="mesh", process=False)
            assert len(got.faces) == want.num_faces > 0
            np.testing.assert_allclose(got.vertices, want.vertices, atol=1e-5)
            assert f"{name}: level 20.5 cut t={t:g}: {want.num_faces} triangles" in proc.stdout
        ys = run(
            "iso", str(store), "--level", "20.5", "--cut", "y=3:4", "-o", str(tmp_path / "y.glb")
        )
        assert "2 meshes" in ys.stdout
        want_y = s.isosurface(20.5, cut={"y": 4.0})
        got_y = trimesh.load(tmp_path / "y_001.glb", force="mesh", process=False)
        assert len(got_y.faces) == want_y.num_faces > 0
    for bad_cut, words in (
        ("t=4:9", "reaches outside the store's t range 0..5"),
        ("t=3:1", "--cut 't=3:1': needs STOP >= START"),
        ("t=1:x", "is not like t=300 or START:STOP"),
    ):
        bad = run(
            "iso",
            str(store),
            "--level",
            "1",
            "--cut",
            bad_cut,
            "-o",
            str(tmp_path / "b.ply"),
            check=False,
        )
        assert bad.returncode != 0 and words in bad.stderr, bad.stderr
        assert "Traceback" not in bad.stderr and "error:" in bad.stderr.splitlines()[-1]
    assert not list(tmp_path.glob("b*.ply"))
    # Ranges of more positions than anyone renders are refused before they are listed.
    huge = run(
        "iso", str(store), "--level", "1", "--cut", "t=0:1e308:1e-300", "-o", "h.glb", check=False
    )
    assert huge.returncode == 2 and "gives more than 100000 positions" in huge.stderr
    # World ranges ending on the last sample reach it (0 + 3 × 0.1 rounds past 0.3).
    w = tmp_path / "w.zarr"
    np.save(tmp_path / "w.npy", np.random.default_rng(0).random((3, 5, 6, 4)).astype("f4"))
    run("convert", str(tmp_path / "w.npy"), str(w), "--spacing", "1,1,1,0.1", "--no-progress")
    ok = run(
        "iso",
        str(w),
        "--level",
        "0.5",
        "--cut",
        "x=0:0.3:0.1",
        "--world",
        "-o",
        str(tmp_path / "wx.ply"),
    )
    assert "4 meshes" in ok.stdout, ok.stdout


def test_convert_spacing_and_origin(npy: Path, tmp_path: Path) -> None:
    import voxcast

    dst = tmp_path / "o.zarr"
    run(
        "convert",
        str(npy),
        str(dst),
        "--no-progress",
        "--spacing",
        "1,2,3,4",
        "--origin",
        "0,-5,6.5,7",
    )
    with voxcast.open(dst) as s:
        assert s.spacing == (1.0, 2.0, 3.0, 4.0)
        assert s.origin == (0.0, -5.0, 6.5, 7.0)


def test_files_render_and_mesh_at_their_own_spacing_and_origin(tmp_path: Path) -> None:
    """`voxcast render FILE` / `voxcast iso FILE` keep the geometry the file records."""
    import nibabel as nib
    import trimesh
    from PIL import Image

    import voxcast

    z, y, x = np.indices((24, 20, 16))
    ball = (100 * np.exp(-((x - 8) ** 2 + (y - 10) ** 2 + ((z - 12) / 2.0) ** 2) / 20)).astype(
        np.uint8
    )
    affine = np.diag([1.0, 1.5, 0.75, 1.0])  # x, y, z steps (NIfTI i, j, k)
    affine[:3, 3] = [10.0, -20.0, 30.0]
    nib.save(nib.Nifti1Image(ball.T.copy(), affine), str(tmp_path / "b.nii.gz"))
    spacing, origin = (0.75, 1.5, 1.0), (30.0, -20.0, 10.0)  # z, y, x

    mesh_path = tmp_path / "b.ply"
    run("iso", str(tmp_path / "b.nii.gz"), "--level", "50", "-o", str(mesh_path))
    got = trimesh.load(mesh_path, process=False)
    want = voxcast.marching_cubes(ball, 50, spacing=spacing, origin=origin)
    np.testing.assert_allclose(got.vertices, want.vertices, atol=1e-4)
    assert len(got.faces) == want.num_faces > 0

    png = tmp_path / "b.png"
    run("render", str(tmp_path / "b.nii.gz"), "-o", str(png), "--size", "40x30")
    r = voxcast.Renderer(ball, spacing=spacing, origin=origin)
    ref = r.render(r.camera(azimuth=30, elevation=20), size=(40, 30), background=(0, 0, 0, 1))
    np.testing.assert_array_equal(np.asarray(Image.open(png)), ref)
    # A file is 3-D; cuts belong to stores.
    proc = run(
        "iso",
        str(tmp_path / "b.nii.gz"),
        "--level",
        "50",
        "--cut",
        "t=1",
        "-o",
        str(mesh_path),
        check=False,
    )
    assert proc.returncode == 1 and "--cut applies to 4-D stores" in proc.stderr


def test_positions_in_world_units(tmp_path: Path) -> None:
    """--world reads --at, --t and --cut as coordinates (origin + index × spacing); a grid
    position outside the grid but inside the world range says so."""
    import xarray as xr

    rng = np.random.default_rng(4)
    data = rng.random((5, 4, 19, 36)).astype(np.float32)
    da = xr.DataArray(
        data,
        dims=("time", "lev", "lat", "lon"),
        coords={
            "time": np.linspace(0.0, 1.0, 5),
            "lev": np.arange(4.0),
            "lat": np.linspace(90.0, -90.0, 19),
            "lon": np.arange(0.0, 360.0, 10.0),
        },
        name="temp",
    )
    nc = tmp_path / "c.nc"
    da.to_dataset().to_netcdf(nc)
    store = tmp_path / "c.zarr"
    run("convert", str(nc), str(store), "--no-progress")
    ascending = data[:, :, ::-1, :]  # latitude is stored ascending, -90 first
    sec = tmp_path / "s.npy"
    run("slice", str(store), "--axis", "lat", "--at", "40", "--t", "0.5", "--world", "-o", str(sec))
    np.testing.assert_array_equal(np.load(sec), ascending[2, :, 13, :])
    # Between grid values: interpolated, like a fractional grid position.
    run(
        "slice", str(store), "--axis", "lon", "--at", "15", "--t", "0.25", "--world", "-o", str(sec)
    )
    np.testing.assert_allclose(
        np.load(sec), 0.5 * (ascending[1, :, :, 1] + ascending[1, :, :, 2]), rtol=1e-6
    )
    bad = run(
        "slice", str(store), "--axis", "lat", "--at", "45", "--t", "0", "-o", "x.npy", check=False
    )
    assert bad.returncode == 1 and len(bad.stderr.splitlines()) == 1
    assert "lat runs -90..90: add --world" in bad.stderr
    assert (
        "world      time=0..1  lev=0..3  lat=-90..90  lon=0..350" in run("info", str(store)).stdout
    )
    mesh = tmp_path / "m.ply"
    out = run("iso", str(store), "--level", "0.5", "--cut", "lat=45", "--world", "-o", str(mesh))
    assert "cut lat=13.5:" in out.stdout
    png = tmp_path / "r.png"
    run("render", str(store), "--t", "0.5", "--world", "--size", "64x64", "-o", str(png))
    import voxcast

    s = voxcast.open(store)
    assert s.grid_position("lat", 45.0) == 13.5 and s.grid_position("time", 0.5) == 2.0
    # Outside in world units: the message gives the value typed and the world range.
    far = run(
        "slice",
        str(store),
        "--axis",
        "lat",
        "--at",
        "95",
        "--world",
        "--t",
        "0",
        "-o",
        "x.npy",
        check=False,
    )
    assert far.returncode == 1 and len(far.stderr.splitlines()) == 1, far.stderr
    assert "lat=95 (world units) is outside axis 'lat', which runs -90..90" in far.stderr
    # The axis by its index, as the help says (lat is axis 2).
    run("slice", str(store), "--axis", "2", "--at", "13", "--t", "2", "-o", str(sec))
    np.testing.assert_array_equal(np.load(sec), ascending[2, :, 13, :])


def test_render_at_half_resolution(tmp_path: Path) -> None:
    """--resolution half renders every other sample per axis (out of core too) and says so;
    a volume too thin for it is a one-line error."""
    import numpy as np

    import voxcast

    z, y, x = np.indices((70, 70, 70))
    vol = (255 * np.exp(-((x - 35.0) ** 2 + (y - 30.0) ** 2 + (z - 40.0) ** 2) / 300.0)).astype(
        np.uint8
    )
    store = tmp_path / "s.zarr"
    voxcast.convert(vol, store, progress=False)
    png = tmp_path / "half.png"
    for memory in ("1G", "300K"):
        out = run(
            "render",
            str(store),
            "--resolution",
            "half",
            "--memory",
            memory,
            "--size",
            "48x40",
            "-o",
            str(png),
        ).stdout
        assert "(35, 35, 35) uint8 volume" in out and "half resolution" in out, out
        assert ("out of core" in out) == (memory == "300K"), out
        from PIL import Image

        img = np.asarray(Image.open(png))
        assert img.shape == (40, 48, 4) and img[..., :3].max() > 0
    voxcast.convert(vol[:3], tmp_path / "thin.zarr", progress=False)
    bad = run(
        "render", str(tmp_path / "thin.zarr"), "--resolution", "half", "-o", str(png), check=False
    )
    assert bad.returncode != 0 and "at half resolution" in bad.stderr, bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_render_out_of_core_says_what_it_read(tmp_path: Path) -> None:
    """A store beyond --memory renders out of core, and each frame's line says how many bricks
    it read and how many bytes the store read for them (the read amplification)."""
    import numpy as np

    import voxcast

    z, y, x = np.indices((70, 70, 70))
    vol = (255 * np.exp(-((x - 35.0) ** 2 + (y - 30.0) ** 2 + (z - 40.0) ** 2) / 300.0)).astype(
        np.uint8
    )
    store = tmp_path / "s.zarr"
    voxcast.convert(vol, store, progress=False)
    out = run(
        "render", str(store), "--memory", "300K", "--size", "64x64", "-o", str(tmp_path / "r.png")
    ).stdout
    assert "out of core" in out, out
    line = next(ln for ln in out.splitlines() if "r.png:" in ln)
    assert " bricks read (" in line and " read from the store's files)" in line, line


def test_a_path_inside_a_file_reads_in_every_command(tmp_path: Path) -> None:
    import h5py

    arr = np.arange(3 * 6 * 7, dtype=np.uint16).reshape(3, 6, 7)
    with h5py.File(tmp_path / "v.h5", "w") as f:
        f.create_dataset("group/vol", data=arr)
    inner = f"{tmp_path / 'v.h5'}:/group/vol"
    assert "uint16" in run("info", inner).stdout
    out = tmp_path / "z1.npy"
    run("slice", inner, "--axis", "z", "--at", "1", "-o", str(out))
    np.testing.assert_array_equal(np.load(out), arr[1])
    bad = run("info", f"{tmp_path / 'v.h5'}:/nope", check=False)
    assert bad.returncode == 1 and "'/nope' does not exist" in bad.stderr
