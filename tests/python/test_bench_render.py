"""The volume-rendering benchmark's harness (with a pure-NumPy stand-in renderer that lives in
this file only), its VTK side and camera model, and the generated Table 5.1 data sets."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import voxcast
from voxcast import datasets
from voxcast.bench import render as bench

# --------------------------------------------------------------------------------------------
# a slow but exact stand-in for voxcast.render, following the camera contract
# --------------------------------------------------------------------------------------------


def _rays(pose: dict[str, Any], w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """(origins, directions), each (h * w, 3) world (x, y, z), pixel (i, j) from top left."""
    fwd = np.asarray(pose["forward"], dtype=np.float64)
    up = np.asarray(pose["up"], dtype=np.float64)
    right = np.cross(fwd, up)
    i = (np.arange(w) + 0.5)[None, :]
    j = (np.arange(h) + 0.5)[:, None]
    if pose["projection"] == "perspective":
        t = math.tan(math.radians(pose["fov_deg"]) / 2.0)
        u = (2.0 * i / w - 1.0) * t * (w / h)
        v = (1.0 - 2.0 * j / h) * t
        d = fwd + u[..., None] * right + v[..., None] * up
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(np.asarray(pose["eye"]), d.shape)
    else:
        half = pose["height"] / 2.0
        u = (2.0 * i / w - 1.0) * half * (w / h)
        v = (1.0 - 2.0 * j / h) * half
        o = np.asarray(pose["eye"]) + u[..., None] * right + v[..., None] * up
        d = np.broadcast_to(fwd, o.shape)
    return o.reshape(-1, 3), np.ascontiguousarray(d).reshape(-1, 3)


class StandIn:
    """Front-to-back ray casting with trilinear sampling (scipy) and opacity correction; no
    acceleration whatever the options say.  Returns premultiplied RGBA uint8."""

    name = "numpy-stand-in"
    premultiplied = True

    def describe(self) -> dict[str, Any]:
        return {"name": self.name}

    def camera(self, shape: Any, spacing: Any, view: dict[str, Any]) -> dict[str, Any]:
        return bench.orbit_pose(
            shape,
            spacing,
            azimuth=view["azimuth"],
            elevation=view["elevation"],
            fov_deg=view.get("fov_deg", bench.FOV_DEG),
        )

    def transfer_function(self, tf: dict[str, Any]) -> dict[str, Any]:
        return tf

    def render(
        self,
        vol: np.ndarray,
        *,
        camera: dict[str, Any],
        transfer_function: dict[str, Any],
        size: tuple[int, int],
        spacing: Any,
        threads: int,
        sampling_rate: float = 1.0,
        **_options: Any,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        from scipy.ndimage import map_coordinates

        t_start = time.perf_counter()
        w, h = size
        o, d = _rays(camera, w, h)
        sz, sy, sx = spacing
        ext = np.array([(vol.shape[2] - 1) * sx, (vol.shape[1] - 1) * sy, (vol.shape[0] - 1) * sz])
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            ta = (0.0 - o) * inv
            tb = (ext - o) * inv
        t0 = np.nanmax(np.minimum(ta, tb), axis=1).clip(min=0.0)
        t1 = np.nanmin(np.maximum(ta, tb), axis=1)
        hit = t1 > t0
        step = min(spacing) / sampling_rate
        tf = transfer_function
        ov, oa = zip(*tf["opacity"], strict=True)
        cv = [c[0] for c in tf["color"]]
        cc = np.array([c[1] for c in tf["color"]], dtype=np.float64)
        color = np.zeros((len(o), 3))
        alpha = np.zeros(len(o))
        vol32 = vol.astype(np.float32)
        k = 0
        samples = 0
        while True:
            t = t0 + k * step
            live = hit & (t <= t1)
            if not live.any():
                break
            p = o[live] + d[live] * t[live, None]
            idx = np.stack([p[:, 2] / sz, p[:, 1] / sy, p[:, 0] / sx])
            val = map_coordinates(vol32, idx, order=1, mode="nearest")
            a = np.interp(val, ov, oa)
            a = 1.0 - (1.0 - a) ** step
            c = np.stack([np.interp(val, cv, cc[:, ch]) for ch in range(3)], axis=1)
            rest = 1.0 - alpha[live]
            color[live] += (rest * a)[:, None] * c
            alpha[live] += rest * a
            samples += int(live.sum())
            k += 1
        img = np.concatenate([color, alpha[:, None]], axis=1).reshape(h, w, 4)
        out = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
        secs = time.perf_counter() - t_start
        stats = {
            "frame_secs": secs,
            "stage1_busy_secs": 0.05 * secs,
            "stage2_busy_secs": 0.97 * secs,
            "overlap_secs": 0.05 * secs,
            "num_samples": samples,
            "num_rays": w * h,
            "k": None,
            "num_tiles": 1,
            "threads": threads,
            "kernel": "numpy",
        }
        return out, stats


def _vtk() -> bench.VtkFixedPoint:
    vtk, err = bench._open_vtk()
    if vtk is None:
        pytest.skip(f"VTK offscreen rendering unavailable: {err}")
    return vtk


# --------------------------------------------------------------------------------------------
# harness
# --------------------------------------------------------------------------------------------


def test_harness_end_to_end_with_stand_in(tmp_path: Path) -> None:
    out = tmp_path / "render.json"
    t0 = time.perf_counter()
    report = bench.run(
        json_path=out,
        plot_dir=tmp_path,
        quick=True,
        names=["foot", "fuel", "engine"],
        views=2,
        size=24,
        sizes=[16, 24],
        volume_sizes=[16, 24],
        scaling_views=1,
        backend=StandIn(),
        command="test",
    )
    assert time.perf_counter() - t0 < 60
    saved = json.loads(out.read_text())
    assert saved["benchmark"] == "volume-rendering" and saved["command"] == "test"
    assert set(saved["datasets"]) == {"foot", "fuel", "engine"}
    for name, d in saved["datasets"].items():
        m = d["main"]
        assert len(m["per_view"]) == 2 and [v["azimuth"] for v in d["views"]] == [0.0, 180.0]
        assert m["voxcast"]["median_secs"] > 0
        # the stand-in ignores acceleration: accelerated == reference, bit for bit
        assert m["voxcast"]["psnr_vs_ref1"]["pooled"] == bench.PSNR_CAP, name
        assert m["voxcast"]["psnr_vs_ref4"]["pooled"] > 20, name
        assert set(m["variants"]) == set(bench.VARIANTS)
        assert set(d["screen_scaling"]["sizes"]) == {"16", "24"}
        assert d["alpha"] == "premultiplied"
        assert [t["target"][:2] for t in d["targets"]] == ["1.", "2.", "3.", "4."]
        assert all(t["pass"] in (True, False, None) for t in d["targets"])
        assert d["targets"][1]["pass"] is True  # identical images
        assert d["targets"][2]["value"] == pytest.approx(1 / 0.97)
        ts = m["thread_scaling"]
        assert len(ts["voxcast"]["secs_1"]) == len(ts["voxcast"]["secs_2"]) == 2
        assert ts["voxcast"]["stats_median_2"]["threads"] == 2
        if report["vtk"].get("error") is None:
            assert m["vtk"]["median_secs"] > 0 and m["speedup_vs_vtk"] > 0
            assert ts["vtk"]["speedup"] > 0
            assert m["vtk"]["silhouette_vs_ref4"]["views"] == 2
    assert set(saved["volume_scaling"]["sizes"]) == {"16", "24"}
    cal = saved["calibration"]
    assert cal["voxcast_median_secs"] > 0 and cal["vtk_reference_ms"] is None  # not 256^3
    assert len(saved["targets"]) == 12
    readme = (tmp_path / "README.md").read_text()
    assert readme.startswith("# Volume-rendering benchmark")
    assert "do not edit by hand" in readme and "PASS" in readme
    for stem in (
        "render_vs_vtk",
        "render_stages",
        "render_variants",
        "render_threads",
        "render_screen_size",
        "render_volume_size",
        "render_contact_sheet",
    ):
        assert (tmp_path / f"{stem}.png").stat().st_size > 0, stem
        assert f"({stem}.png)" in readme


def test_quick_benchmark_with_voxcast(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    t0 = time.perf_counter()
    assert bench.main(["--quick", "--json", str(out), "--plots", str(tmp_path)]) == 0
    assert time.perf_counter() - t0 < 90
    report = json.loads(out.read_text())
    assert report["datasets"] and len(report["targets"]) == 4 * len(report["datasets"])
    for d in report["datasets"].values():
        st = d["main"]["voxcast"]["stats_median"]
        assert st["num_rays"] == 64 * 64 and st["frame_secs"] > 0
        assert d["main"]["voxcast"]["psnr_vs_ref4"]["pooled"] > 20
    assert (tmp_path / "render_contact_sheet.png").is_file()
    # Out of core: the pool that holds the volume loads nothing after the first frame, the
    # smaller one reloads bricks every frame; the fastest kernel runs on paged volumes too.
    ooc = report["out_of_core"]
    fit = ooc["runs"]["paged, all bricks fit / auto"]["stats_median"]
    part = ooc["runs"]["paged, pool 75% of the volume / auto"]["stats_median"]
    assert fit["bricks_loaded"] == 0 and part["bricks_loaded"] > 0
    assert fit["kernel"] == voxcast.rendering.kernels()[0]
    # Half resolution: an eighth of the samples, so the same pool keeps every brick.
    half = ooc["runs"]["half resolution, pool 75% of the volume / auto"]
    assert half["resolution"] == "half" and half["stats_median"]["bricks_loaded"] == 0
    assert half["stats_median"]["num_samples"] < part["num_samples"]
    assert ooc["layouts"]["half resolution, zorder store, pool 75% of its samples"] == "zorder"
    assert "## Out of core" in (tmp_path / "README.md").read_text()
    # Shading: every variant timed on both data sets, VTK's too when it runs.
    for row in report["shading"]["datasets"].values():
        med = row["median_secs"]
        assert all(med[k] > 0 for k in ("unshaded", "shaded, scalar kernel", "shaded"))
    assert "## Gradient shading" in (tmp_path / "README.md").read_text()


def test_cli_knows_render_bench() -> None:
    from voxcast.cli import build_parser

    args, rest = build_parser().parse_known_args(["bench", "render", "--quick"])
    assert args.which == "render" and rest == ["--quick"]


def test_orbit_pose_matches_the_contract() -> None:
    pose = bench.orbit_pose((11, 21, 41), (3.0, 1.0, 0.5), azimuth=0.0, elevation=0.0)
    centre = np.array([40 * 0.5, 20 * 1.0, 10 * 3.0]) / 2.0  # world (x, y, z)
    np.testing.assert_allclose(pose["center"], centre)
    radius = math.sqrt(20.0**2 + 20.0**2 + 30.0**2) / 2.0
    assert pose["radius"] == pytest.approx(radius)
    dist = radius / math.sin(math.radians(15.0))
    np.testing.assert_allclose(pose["eye"], centre + np.array([0.0, -dist, 0.0]))
    np.testing.assert_allclose(pose["up"], [0.0, 0.0, 1.0], atol=1e-12)
    p = bench.orbit_pose((8, 8, 8), azimuth=90.0, elevation=30.0)
    e = (p["eye"] - p["center"]) / p["distance"]
    np.testing.assert_allclose(e, [math.cos(math.radians(30)), 0.0, 0.5], atol=1e-12)
    assert abs(float(np.dot(e, p["up"]))) < 1e-12  # up is orthogonal to the view direction
    o = bench.orbit_pose((8, 8, 8), projection="orthographic", zoom=2.0)
    assert o["distance"] == pytest.approx(3 * o["radius"])
    assert o["height"] == pytest.approx(o["radius"])
    views = bench.make_views(24)
    assert [v["azimuth"] for v in views] == [15.0 * i for i in range(24)]
    assert {v["elevation"] for v in views} == {bench.ELEVATION_DEG}


def test_orbit_pose_is_voxcast_camera_orbit() -> None:
    for shape, sp, az, el, proj in (
        ((128, 256, 256), (1.0, 1.0, 1.0), 15.0, 20.0, "perspective"),
        ((316, 370, 301), (0.5, 0.5, 0.5), 345.0, -40.0, "perspective"),
        ((11, 21, 41), (3.0, 1.0, 0.5), 100.0, 10.0, "orthographic"),
    ):
        cam = voxcast.Camera.orbit(
            shape, azimuth=az, elevation=el, projection=proj, fov_deg=30.0, spacing=sp
        )
        pose = bench.orbit_pose(shape, sp, azimuth=az, elevation=el, projection=proj)
        np.testing.assert_allclose(cam.eye, pose["eye"], atol=1e-9)
        np.testing.assert_allclose(cam.target, pose["center"], atol=1e-9)
        np.testing.assert_allclose(cam.up, pose["up"], atol=1e-9)
        if proj == "orthographic":
            assert cam.ortho_height == pytest.approx(pose["height"])


def test_image_metrics() -> None:
    a = np.zeros((4, 4, 3))
    assert bench.psnr(a, a) == bench.PSNR_CAP
    b = a.copy()
    b[0, 0, 0] = 255.0
    assert bench.psnr(a, b) == pytest.approx(10 * math.log10(48))
    s = bench._psnr_summary([bench.mse(a, b), 0.0])
    assert s["pooled"] == pytest.approx(10 * math.log10(96)) and s["min"] < s["median"]
    rgba = np.array([[[100, 50, 0, 128]]], dtype=np.uint8)
    assert bench.looks_premultiplied([rgba])
    assert not bench.looks_premultiplied([np.array([[[255, 0, 0, 10]]], dtype=np.uint8)])
    np.testing.assert_allclose(
        bench.over_black(rgba, premultiplied=False)[0, 0, 0], 100 * 128 / 255
    )
    np.testing.assert_allclose(bench.over_black(rgba.astype(np.float32) / 255)[0, 0], [100, 50, 0])
    m = bench.silhouette_match(b, b)
    assert m == {"iou": 1.0, "centroid_shift_px": 0.0}
    big = np.zeros((20, 20, 3))
    big[5:12, 6:10] = 200.0
    m = bench.silhouette_match(big, np.roll(big, (1, -2), axis=(0, 1)), search=3)
    assert m["best_shift_px"] == [-1, 2] and m["best_shift_iou"] == 1.0 and m["iou"] < 0.6
    assert bench.silhouette_match(big, big, search=2)["best_shift_px"] == [0, 0]
    assert bench.lined_up(
        {"views_best_at_zero_shift": 3, "views": 4, "centroid_shift_px_median": 0.1}
    )
    assert not bench.lined_up(
        {"views_best_at_zero_shift": 1, "views": 4, "centroid_shift_px_median": 0.1}
    )
    assert bench._subset(24, 4) == [0, 6, 12, 18] and bench._subset(3, 8) == [0, 1, 2]
    assert bench._empty_threshold(bench.TRANSFER_FUNCTIONS["engine"]) == 90.0


def test_vtk_camera_matches_the_contract() -> None:
    """VTK set up by the harness sees what a ray caster built on the contract sees."""
    vtk = _vtk()
    try:
        vol = datasets.foot(40)
        tf = bench.TRANSFER_FUNCTIONS["foot"]
        sp = (1.0, 1.0, 1.0)
        vtk.set_volume(vol, sp)
        vtk.set_transfer_function(tf)
        vtk.configure((48, 40), 1.0, 1)  # non-square: checks the aspect ratio too
        for az, el in ((30.0, 20.0), (200.0, -35.0)):
            view = {"azimuth": az, "elevation": el}
            pose = bench.orbit_pose(vol.shape, sp, azimuth=az, elevation=el)
            vtk.set_view(pose)
            vtk.render()
            vimg = vtk.image().astype(np.float64)
            ours, _ = StandIn().render(
                vol,
                camera=StandIn().camera(vol.shape, sp, view),
                transfer_function=tf,
                size=(48, 40),
                spacing=sp,
                threads=1,
            )
            assert vimg.shape == (40, 48, 3)
            m = bench.silhouette_match(vimg, bench.over_black(ours))
            assert m["iou"] > 0.9 and m["centroid_shift_px"] < 1.0, (az, el, m)
            assert bench.psnr(vimg, bench.over_black(ours)) > 22.0
    finally:
        vtk.close()


# --------------------------------------------------------------------------------------------
# data sets
# --------------------------------------------------------------------------------------------

GENERATORS = {
    "foot": lambda **kw: datasets.foot(64, **kw),
    "aneurism": lambda **kw: datasets.aneurism(64, **kw),
    "engine": lambda **kw: datasets.engine((32, 64, 64), **kw),
    "fuel": lambda **kw: datasets.fuel(64, **kw),
}


@pytest.fixture(scope="module")
def small() -> dict[str, np.ndarray]:
    return {name: make() for name, make in GENERATORS.items()}


@pytest.mark.parametrize("name", list(GENERATORS))
def test_dataset_shape_dtype_determinism(name: str, small: dict[str, np.ndarray]) -> None:
    vol = small[name]
    assert vol.dtype == np.uint8 and vol.flags["C_CONTIGUOUS"]
    assert vol.shape == ((32, 64, 64) if name == "engine" else (64, 64, 64))
    np.testing.assert_array_equal(GENERATORS[name](), vol)
    assert not np.array_equal(GENERATORS[name](seed=1), vol)
    assert vol.max() >= (150 if name == "fuel" else 200)  # there is an opaque part
    assert name in datasets.DATASETS and name in bench.TRANSFER_FUNCTIONS


def test_dataset_characteristics(small: dict[str, np.ndarray]) -> None:
    """Table 5.1: empty space fuel (large) > aneurism (moderate) > foot, engine (small), by
    voxels and by 8^3 blocks, under each data set's own transfer function."""
    frac = {
        n: bench.empty_fractions(v, bench._empty_threshold(bench.TRANSFER_FUNCTIONS[n]))
        for n, v in small.items()
    }
    for key in ("voxels", "blocks8"):
        e = {n: f[key] for n, f in frac.items()}
        assert e["fuel"] > e["aneurism"] > max(e["foot"], e["engine"]), (key, e)
    assert frac["fuel"]["voxels"] > 0.9 and frac["foot"]["voxels"] < 0.65
    assert frac["engine"]["voxels"] < 0.55
    # opaque interiors are small: bone, steel, lumen, the plume core
    assert np.mean(small["foot"] > 170) < 0.06 and np.mean(small["engine"] > 235) < 0.05
    assert np.mean(small["fuel"] > 170) < 0.01
    # the foot's soft tissue is the bulk of it
    assert np.mean((small["foot"] > 60) & (small["foot"] < 110)) > 0.3


def test_fuel_is_one_blob_in_exact_zeros() -> None:
    from scipy import ndimage

    vol = datasets.fuel(64)
    assert np.mean(vol == 0) > 0.9
    _, blobs = ndimage.label(vol > 15)
    assert blobs == 1


def test_dataset_build_times() -> None:
    t0 = time.perf_counter()
    datasets.aneurism(128)
    datasets.fuel(128)
    datasets.engine((64, 128, 128))
    assert time.perf_counter() - t0 < 5.0


def test_mri_brain_array() -> None:
    try:
        vol = datasets.mri_brain_array()
    except FileNotFoundError:
        pytest.skip("mricron-data not installed")
    assert vol.shape == (316, 370, 301) and vol.dtype == np.uint8 and vol.flags["C_CONTIGUOUS"]
    assert vol.min() == 0 and 100 < vol.max() <= 255
