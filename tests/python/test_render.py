"""Ray-cast volume rendering: against an independent numpy ray caster, analytic opacity, the
accelerated modes against the reference mode, golden images, stores, errors and the CLI."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

import voxcast
from voxcast import Camera, TransferFunction
from voxcast.rendering import Renderer, kernels

GOLDEN = Path(__file__).parent / "golden"
TABLE_LEN = 4096


def blobs(n: int = 32, dtype: type = np.uint8) -> np.ndarray:
    """Three soft balls in empty space (lots of skippable leaves)."""
    z, y, x = np.meshgrid(*(np.linspace(0, 1, n),) * 3, indexing="ij")
    v = np.zeros((n, n, n))
    for cx, cy, cz, r in ((0.3, 0.4, 0.5, 0.22), (0.7, 0.6, 0.4, 0.15), (0.5, 0.75, 0.75, 0.1)):
        d = np.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2)
        v = np.maximum(v, np.clip(1 - d / r, 0, 1))
    if dtype == np.uint8:
        return (v * 255).astype(np.uint8)
    return v.astype(dtype)


TF = TransferFunction(
    [(0, 0.0), (40, 0.0), (120, 0.3), (200, 0.9)],
    [(0, (0.2, 0.4, 1.0)), (255, (1.0, 0.9, 0.3))],
)


# --- an independent brute-force ray caster (numpy + scipy) -----------------------------------


def brute_force(
    vol: np.ndarray,
    cam: Camera,
    tf: TransferFunction,
    size: tuple[int, int],
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0),
    sampling_rate: float = 1.0,
    sample_max: float = 255.0,
    value_of_sample=lambda s: s,
) -> np.ndarray:
    """Straight-alpha RGBA float image following the documented model: rays from the camera,
    samples at t_k = k * step (world arc length from the ray origin) inside the volume's sample
    domain, trilinear values, nearest entry of a 4096-entry opacity-corrected table, front-to-back
    compositing, no early termination."""
    w, h = size
    eye, target, up0 = (np.array(v, float) for v in (cam.eye, cam.target, cam.up))
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, up0)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    if cam.projection == "perspective":
        hh = math.tan(math.radians(cam.fov_deg) / 2)
    else:
        hh = cam.ortho_height / 2
    hw = hh * w / h
    sp_xyz = np.array(spacing[::-1], float)
    step = min(spacing) / sampling_rate
    # table
    ent = np.arange(TABLE_LEN) / (TABLE_LEN - 1) * sample_max
    vals = value_of_sample(ent)
    ov = np.array([p[0] for p in tf.opacity])
    oa = np.array([p[1] for p in tf.opacity])
    a = np.interp(vals, ov, oa)
    a = 1 - (1 - a) ** (step / tf.unit_distance)
    cv = np.array([p[0] for p in tf.color])
    cols = np.stack([np.interp(vals, cv, [p[1][c] for p in tf.color]) for c in range(3)], 1)
    nz, ny, nx = vol.shape
    hi = np.array([nx - 1, ny - 1, nz - 1], float)
    out = np.zeros((h, w, 4))
    for j in range(h):
        for i in range(w):
            u = (2 * (i + 0.5) / w - 1) * hw
            v = (1 - 2 * (j + 0.5) / h) * hh
            if cam.projection == "perspective":
                d = fwd + u * right + v * up
                d /= np.linalg.norm(d)
                o = eye
            else:
                d = fwd
                o = eye + u * right + v * up
            ov_ = o / sp_xyz
            dv = d / sp_xyz
            with np.errstate(divide="ignore", invalid="ignore"):
                ta = (0 - ov_) / dv
                tb = (hi - ov_) / dv
            t0, t1 = -np.inf, np.inf
            ok = True
            for ax in range(3):
                if dv[ax] == 0:
                    if not 0 <= ov_[ax] <= hi[ax]:
                        ok = False
                else:
                    t0 = max(t0, min(ta[ax], tb[ax]))
                    t1 = min(t1, max(ta[ax], tb[ax]))
            if not ok or t0 > t1:
                continue
            k0, k1 = math.ceil(max(t0, 0) / step), math.floor(t1 / step)
            if k1 < k0:
                continue
            t = np.arange(k0, k1 + 1) * step
            p = ov_[None, :] + t[:, None] * dv[None, :]
            p = np.clip(p, 0, hi)
            s = ndimage.map_coordinates(vol.astype(float), p[:, ::-1].T, order=1, mode="nearest")
            e = np.minimum((s * (TABLE_LEN - 1) / sample_max + 0.5).astype(int), TABLE_LEN - 1)
            al = a[e]
            trans = np.concatenate([[1.0], np.cumprod(1 - al)[:-1]])
            wgt = trans * al
            rgb = (wgt[:, None] * cols[e]).sum(0)
            alpha = wgt.sum()
            out[j, i, :3] = rgb / alpha if alpha > 0 else 0
            out[j, i, 3] = alpha
    return out


@pytest.mark.parametrize(
    "view",
    [
        dict(azimuth=30, elevation=20, zoom=1.3),
        dict(azimuth=200, elevation=-50, zoom=1.0, projection="orthographic"),
        dict(azimuth=90, elevation=89.0, zoom=2.0),
    ],
)
def test_reference_mode_matches_brute_force(view: dict) -> None:
    vol = blobs(24)
    cam = Camera.orbit(vol, **view)
    ours = voxcast.render(
        vol, camera=cam, transfer_function=TF, size=(28, 20), accel=False, dtype="float32"
    )
    ref = brute_force(vol, cam, TF, (28, 20))
    assert ours.shape == (20, 28, 4) and ours.dtype == np.float32
    assert ref[..., 3].max() > 0.3  # the view sees something
    np.testing.assert_allclose(ours, ref, atol=2e-3)


def test_anisotropic_spacing_and_float_data_match_brute_force() -> None:
    vol = blobs(20, np.float32) * 3.0 - 1.0
    spacing = (2.0, 1.0, 0.75)
    tf = TransferFunction([(-1, 0.0), (0.0, 0.0), (2.0, 0.5)], [(-1, (1, 0, 0)), (2, (0, 1, 1))])
    cam = Camera.orbit(vol, azimuth=40, elevation=25, spacing=spacing)
    ours = voxcast.render(
        vol,
        camera=cam,
        transfer_function=tf,
        size=(24, 24),
        accel=False,
        spacing=spacing,
        dtype="float32",
    )
    lo, hi = float(vol.min()), float(vol.max())
    codes = np.round((vol - lo) * (65535 / (hi - lo)))
    ref = brute_force(
        codes,
        cam,
        tf,
        (24, 24),
        spacing=spacing,
        sample_max=65535.0,
        value_of_sample=lambda s: lo + s * (hi - lo) / 65535,
    )
    assert ref[..., 3].max() > 0.2
    np.testing.assert_allclose(ours, ref, atol=2e-3)


def test_anisotropic_spacing_equals_an_upsampled_volume() -> None:
    # Spacing 2 along z renders like the same field linearly upsampled to spacing 1.
    coarse = blobs(17, np.float32)
    fine = np.empty((33, 17, 17), np.float32)
    fine[0::2] = coarse
    fine[1::2] = 0.5 * (coarse[:-1] + coarse[1:])
    cam = Camera.orbit(fine, azimuth=60, elevation=15, zoom=1.2)
    tf = TransferFunction([(0.0, 0.0), (0.3, 0.0), (1.0, 0.4)])
    a = Renderer(coarse, spacing=(2, 1, 1), value_range=(0.0, 1.0))
    b = Renderer(fine, value_range=(0.0, 1.0))
    a = a.render(cam, tf, size=(32, 32), dtype="float32", accel=False)
    b = b.render(cam, tf, size=(32, 32), dtype="float32", accel=False)
    assert a[..., 3].max() > 0.2
    np.testing.assert_allclose(a, b, atol=3e-3)


def test_constant_box_matches_the_analytic_opacity() -> None:
    # Orthographic rays along +y through a constant slab: alpha = 1 - exp(-sigma * n * step) with
    # sigma = -ln(1 - a0) per unit length and n samples of one step each.
    n = 33
    vol = np.full((n, n, n), 100, np.uint8)
    a0 = 0.05
    tf = TransferFunction([(0.0, a0)], [(0.0, (1.0, 0.5, 0.25))])
    sigma = -math.log(1 - a0)
    cam = Camera.look_at(
        (16, -40, 16), (16, 16, 16), (0, 0, 1), projection="orthographic", ortho_height=8
    )
    for rate in (1.0, 4.0):
        img = voxcast.render(
            vol,
            camera=cam,
            transfer_function=tf,
            size=(8, 8),
            accel=False,
            sampling_rate=rate,
            dtype="float32",
        )
        samples = 32 * rate + 1  # both faces of the 32-voxel slab are on the sampling grid
        expected = 1 - math.exp(-sigma * samples / rate)
        np.testing.assert_allclose(img[..., 3], expected, atol=1e-4)
        np.testing.assert_allclose(
            img[..., :3], np.broadcast_to([1.0, 0.5, 0.25], (8, 8, 3)), atol=1e-5
        )
        # The continuous limit 1 - exp(-sigma * 32) is within one step's absorption.
        assert abs(expected - (1 - math.exp(-sigma * 32))) <= sigma / rate


# --- accelerated == reference ----------------------------------------------------------------


def _random_tf(rng: np.random.Generator) -> TransferFunction:
    xs = np.sort(rng.choice(np.arange(256), size=rng.integers(2, 6), replace=False)).astype(float)
    alphas = rng.uniform(0, 1, len(xs)) * (rng.uniform() < 0.8)
    alphas[0] = 0.0
    cols = [(float(x), tuple(rng.uniform(0, 1, 3))) for x in xs]
    return TransferFunction(list(zip(xs, alphas, strict=True)), cols)


def _random_camera(
    rng: np.random.Generator,
    vol: np.ndarray,
    *,
    ortho: bool,
    spacing: tuple[float, float, float] | None = None,
) -> Camera:
    return Camera.orbit(
        vol,
        azimuth=rng.uniform(0, 360),
        elevation=rng.uniform(-90, 90),
        zoom=rng.uniform(0.7, 3.0),
        projection="orthographic" if ortho else "perspective",
        spacing=spacing,
    )


@pytest.mark.parametrize("kernel", kernels())
def test_accelerated_equals_reference_over_random_views(kernel: str) -> None:
    rng = np.random.default_rng(11)
    vol = blobs(40)
    r = Renderer(vol, leaf_size=4)
    for view in range(16):
        cam = _random_camera(rng, vol, ortho=view % 4 == 0)
        tf = _random_tf(rng)
        size = (int(rng.integers(20, 70)), int(rng.integers(20, 70)))
        ref = r.render(cam, tf, size=size, accel=False, dtype="float32", kernel=kernel)
        for opts in (
            dict(),
            dict(refining="hash"),
            dict(refining=False),
            dict(approximation=False),
        ):
            exact = r.render(
                cam, tf, size=size, dtype="float32", kernel=kernel, early_termination=1.0, **opts
            )
            np.testing.assert_allclose(exact, ref, atol=1e-4, err_msg=f"view {view} {opts}")
            img = r.render(cam, tf, size=size, dtype="float32", kernel=kernel, **opts)
            # Early termination at 0.99 changes a pixel by at most the 1 % left.
            assert np.abs(img - ref).max() <= 0.0101 + 1e-4


@pytest.mark.parametrize("kernel", [k for k in kernels() if k != "scalar"])
def test_shaded_simd_kernels_match_the_scalar_kernel(kernel: str) -> None:
    rng = np.random.default_rng(5)
    vol = blobs(36)
    r = Renderer(vol, spacing=(1.0, 0.8, 1.2), leaf_size=4)
    for view in range(6):
        cam = _random_camera(rng, vol, ortho=view % 3 == 0, spacing=(1.0, 0.8, 1.2))
        tf = _random_tf(rng)
        # Specular powers the kernels' own pow must get right: VTK's 10, a fraction, 0, large.
        shading = dict(shininess=[10.0, 2.5, 0.0, 80.0][view % 4])
        want = r.render(cam, tf, size=(41, 37), dtype="float32", kernel="scalar", shading=shading)
        got, st = r.render(
            cam,
            tf,
            size=(41, 37),
            dtype="float32",
            kernel=kernel,
            shading=shading,
            return_stats=True,
        )
        assert st.kernel == kernel and st.num_samples > 0
        np.testing.assert_allclose(got, want, atol=1e-4, err_msg=f"view {view} {shading}")


def test_shading_coefficients_are_checked() -> None:
    vol = blobs(16)
    r = Renderer(vol)
    a = r.render(size=(24, 24), shading=True, dtype="float32")
    b = r.render(size=(24, 24), shading=dict(specular=0.2), dtype="float32")
    np.testing.assert_array_equal(a, b)  # the defaults are VTK's, as documented
    c = r.render(size=(24, 24), shading=dict(ambient=0.6), dtype="float32")
    assert np.abs(c - a).max() > 1e-3
    with pytest.raises(ValueError, match="unknown shading coefficient"):
        r.render(size=(8, 8), shading=dict(gloss=3))
    with pytest.raises(ValueError, match="shininess must be finite and >= 0"):
        r.render(size=(8, 8), shading=dict(shininess=-1))
    with pytest.raises(TypeError, match="shading must be True, False or a mapping"):
        r.render(size=(8, 8), shading="phong")


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(float) - b.astype(float)) ** 2))
    return math.inf if mse == 0 else 10 * math.log10(255.0**2 / mse)


def test_accelerated_psnr_and_sample_savings() -> None:
    vol = blobs(48)
    r = Renderer(vol)
    cam = r.camera(azimuth=35, elevation=25)
    ref, st_ref = r.render(cam, TF, size=(96, 96), accel=False, return_stats=True)
    img, st = r.render(cam, TF, size=(96, 96), return_stats=True)
    assert _psnr(img, ref) >= 50
    assert st.num_samples < 0.6 * st_ref.num_samples
    assert st.mode.startswith("approximation") and st_ref.mode == "reference"
    assert st.stage1_busy_secs > 0 and st.stage2_busy_secs > 0 and st.frame_secs > 0


@settings(max_examples=25, deadline=None)
@given(
    az=st.floats(0, 360),
    el=st.floats(-90, 90),
    zoom=st.floats(0.5, 4.0),
    ortho=st.booleans(),
    k=st.sampled_from([None, 1, 2, 4]),
)
def test_approximation_never_misses_a_nonempty_leaf(az, el, zoom, ortho, k) -> None:
    """With early termination off, any missed non-empty subvolume would change a pixel."""
    vol = _SPARSE
    cam = Camera.orbit(
        vol,
        azimuth=az,
        elevation=el,
        zoom=zoom,
        projection="orthographic" if ortho else "perspective",
    )
    r = _SPARSE_RENDERER
    ref = r.render(cam, _SPARSE_TF, size=(41, 33), accel=False, dtype="float32")
    try:
        img = r.render(cam, _SPARSE_TF, size=(41, 33), dtype="float32", early_termination=1.0, k=k)
    except ValueError as e:  # k too coarse for this view is refused, never rendered wrong
        assert "smaller k" in str(e)
        return
    np.testing.assert_allclose(img, ref, atol=1e-5)


def _sparse() -> np.ndarray:
    rng = np.random.default_rng(5)
    v = np.zeros((37, 37, 37), np.uint8)
    idx = rng.integers(0, 37, size=(12, 3))
    v[idx[:, 0], idx[:, 1], idx[:, 2]] = 255  # isolated single voxels: the hardest to hit
    return v


_SPARSE = _sparse()
_SPARSE_RENDERER = Renderer(_SPARSE, leaf_size=4)
_SPARSE_TF = TransferFunction([(0, 0.0), (10, 0.0), (255, 1.0)])


# --- golden images ---------------------------------------------------------------------------


def _golden_views() -> dict[str, dict]:
    return {
        "blobs_persp": dict(view=dict(azimuth=30, elevation=20), shading=False),
        "blobs_ortho_shaded": dict(
            view=dict(azimuth=120, elevation=-30, projection="orthographic"), shading=True
        ),
        "blobs_top": dict(view=dict(azimuth=0, elevation=90, zoom=1.5), shading=False),
    }


@pytest.mark.parametrize("name", list(_golden_views()))
def test_golden_images(name: str, tmp_path: Path) -> None:
    from PIL import Image

    spec = _golden_views()[name]
    vol = blobs(32)
    cam = Camera.orbit(vol, **spec["view"])
    img = voxcast.render(
        vol,
        camera=cam,
        transfer_function=TF,
        size=(64, 64),
        shading=spec["shading"],
        background=(0, 0, 0, 1),
    )
    path = GOLDEN / f"render_{name}.png"
    if os.environ.get("VOXCAST_REGEN_GOLDEN"):
        GOLDEN.mkdir(exist_ok=True)
        Image.fromarray(img).save(path)
    assert path.exists(), f"{path} missing: run with VOXCAST_REGEN_GOLDEN=1"
    golden = np.asarray(Image.open(path).convert("RGBA"))
    diff = np.abs(img.astype(int) - golden.astype(int))
    if diff.max() > 2:
        out = Path(os.environ.get("VOXCAST_GOLDEN_DIFF_DIR", tmp_path)) / f"render_{name}_diff.png"
        Image.fromarray(np.clip(diff[..., :3] * 16, 0, 255).astype(np.uint8)).save(out)
        Image.fromarray(img).save(out.with_name(f"render_{name}_actual.png"))
        pytest.fail(f"{name}: max channel difference {diff.max()} > 2; diff image {out}")


# --- sources: stores, 4-D time steps and cuts -----------------------------------------------


def test_store_sources_match_numpy(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    field = np.stack([blobs(20) // (1 + (t % 3)) for t in range(5)]).astype(np.uint8)
    field = (field + rng.integers(0, 3, field.shape)).astype(np.uint8)
    store = voxcast.convert(field, tmp_path / "f.zarr", progress=False)
    size = (24, 24)
    # Integer and fractional time steps.
    for t in (2, 1.25):
        vol = (
            field[int(t)]
            if float(t).is_integer()
            else (
                (1 - (t - int(t))) * field[int(t)].astype(np.float32)
                + (t - int(t)) * field[int(t) + 1]
            )
        )
        cam = Camera.orbit(vol.shape, azimuth=50, elevation=10)
        a = voxcast.render(store, t=t, camera=cam, transfer_function=TF, size=size, dtype="float32")
        b = Renderer(
            np.ascontiguousarray(vol),
            value_range=(0.0, 255.0) if not float(t).is_integer() else None,
        ).render(cam, TF, size=size, dtype="float32")
        np.testing.assert_allclose(a, b, atol=2e-3)
    # A hyperplane cut x = 7: the volume (t, z, y).
    cut = np.ascontiguousarray(field[:, :, :, 7])
    cam = Camera.orbit(cut.shape, azimuth=10, elevation=30)
    a = voxcast.render(store, cut={"x": 7}, camera=cam, transfer_function=TF, size=size)
    b = voxcast.render(cut, camera=cam, transfer_function=TF, size=size)
    np.testing.assert_array_equal(a, b)
    s3 = voxcast.convert(field[3], tmp_path / "g.zarr", progress=False)
    cam = Camera.orbit(s3, azimuth=80)
    np.testing.assert_array_equal(
        voxcast.render(s3, camera=cam, transfer_function=TF, size=size),
        voxcast.render(field[3], camera=cam, transfer_function=TF, size=size),
    )
    with pytest.raises(ValueError, match="exactly one of"):
        voxcast.render(store)
    with pytest.raises(ValueError, match="4-D"):
        voxcast.render(s3, t=1)


# --- transfer functions, cameras, errors ----------------------------------------------------


def test_transfer_function_json_and_presets(tmp_path: Path) -> None:
    p = TF.save(tmp_path / "tf.json")
    assert TransferFunction.load(p) == TF
    assert json.loads(p.read_text())["opacity"][2] == [120.0, 0.3]
    for name in TransferFunction.PRESETS:
        tf = TransferFunction.preset(name, value_range=(10.0, 20.0))
        assert not tf.relative
        if name.endswith("-hu"):
            # Absolute: in Hounsfield units whatever the range (air hidden, bone opaque).
            assert tf == TransferFunction.preset(name) == TransferFunction.preset(name, (0, 1))
            assert tf.opacity[0] == (-1024.0, 0.0) and max(a for _, a in tf.opacity) >= 0.9
        else:
            assert tf.opacity[0][0] >= 10.0 and tf.opacity[-1][0] <= 20.0
    with pytest.raises(ValueError, match="unknown preset"):
        TransferFunction.preset("nope")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ValueError, match=r"bad\.json"):
        TransferFunction.load(bad)
    with pytest.raises(ValueError, match="increase strictly"):
        TransferFunction([(1, 0.1), (1, 0.2)])
    with pytest.raises(ValueError, match="outside"):
        TransferFunction([(1, 1.5)])
    with pytest.raises(ValueError, match="no opacity"):
        TransferFunction([])


def test_edge_cases_and_errors() -> None:
    vol = blobs(16)
    with pytest.raises(ValueError, match="exceeds the limit"):
        voxcast.render(vol, size=(100000, 10))
    with pytest.raises(ValueError, match="threads must be at most 256, got 257"):
        voxcast.render(vol, size=(8, 8), threads=257)
    nan = vol.astype(np.float32)
    nan[3, 4, 5] = np.nan
    with pytest.raises(ValueError, match=r"NaN.*\(z, y, x\) = \(3, 4, 5\)"):
        voxcast.render(nan, size=(8, 8))
    # All transparent: an empty (background) image, not an error.
    clear = TransferFunction([(0, 0.0)])
    img = voxcast.render(vol, transfer_function=clear, size=(16, 16), background=(0.1, 0.2, 0.3, 1))
    assert (img == np.array([26, 51, 77, 255], np.uint8)).all()
    # A camera inside the volume renders (and equals the reference).
    cam = Camera.look_at((5, 6, 7), (12, 9, 8), fov_deg=90)
    a = voxcast.render(
        vol, camera=cam, transfer_function=TF, size=(32, 32), early_termination=1.0, dtype="float32"
    )
    b = voxcast.render(
        vol, camera=cam, transfer_function=TF, size=(32, 32), accel=False, dtype="float32"
    )
    np.testing.assert_allclose(a, b, atol=1e-5)
    assert a[..., 3].max() > 0.05
    # Looking straight down an axis: orbit picks a valid up; look_at with a parallel up is an error.
    for el in (90.0, -90.0):
        img = voxcast.render(
            vol, camera=Camera.orbit(vol, elevation=el), transfer_function=TF, size=(16, 16)
        )
        assert img[..., 3].max() > 0
    with pytest.raises(ValueError, match="parallel"):
        voxcast.render(vol, camera=Camera.look_at((8, 8, 50), (8, 8, 0), (0, 0, 1)), size=(8, 8))
    with pytest.raises(ValueError, match="at least 2"):
        voxcast.render(np.zeros((1, 5, 5), np.uint8))
    with pytest.raises(TypeError, match="dtype complex128"):
        voxcast.render(np.zeros((4, 4, 4), complex))
    with pytest.raises(ValueError, match="spacing"):
        voxcast.render(vol, spacing=(1, 0, 1))
    with pytest.raises(ValueError, match="sampling_rate"):
        voxcast.render(vol, sampling_rate=0)
    with pytest.raises(ValueError, match="early_termination"):
        voxcast.render(vol, early_termination=0)
    with pytest.raises(ValueError, match="refining"):
        voxcast.render(vol, refining="maybe")
    with pytest.raises(ValueError, match="orthographic camera needs"):
        Camera((0, 0, 0), (1, 1, 1), projection="orthographic")


def test_renderer_orbit_and_stats() -> None:
    vol = blobs(16)
    r = Renderer(vol)
    frames = list(r.orbit(4, size=(16, 12)))
    assert len(frames) == 4 and all(f.shape == (12, 16, 4) for f in frames)
    assert not np.array_equal(frames[0], frames[1])
    assert r.last_stats is not None and r.last_stats.num_rays == 16 * 12
    assert r.nbytes >= vol.size


def _alpha_centroid(img: np.ndarray) -> tuple[float, float]:
    """(x, y) pixel centroid of an RGBA image's alpha."""
    a = img[..., 3].astype(np.float64)
    ys, xs = np.indices(a.shape)
    return float((xs * a).sum() / a.sum()), float((ys * a).sum() / a.sum())


def _ball(n: int) -> np.ndarray:
    """A centred, symmetric ball (its image from an orbit camera is centred at any angle)."""
    c = (n - 1) / 2.0
    z, y, x = np.indices((n, n, n))
    r = np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2)
    return np.where(r < n / 3.0, 200, 0).astype(np.uint8)


# An MNI-like origin (the demo's MRI brain: (-69.5, -107, -75) mm), far larger than the volume.
ORIGIN = (-69.5, -107.0, -75.0)
BALL_TF = TransferFunction(opacity=[(0, 0.0), (100, 0.0), (200, 0.2)], color=[(0, (1, 1, 1))])


def test_default_camera_looks_at_a_volume_placed_off_the_world_origin(tmp_path: Path) -> None:
    vol = _ball(24)
    placed = Renderer(vol, origin=ORIGIN, spacing=(0.5, 0.5, 0.5))
    at_zero = Renderer(vol, spacing=(0.5, 0.5, 0.5))
    for az in (0.0, 30.0, 150.0):
        img = placed.render(placed.camera(azimuth=az, elevation=15), BALL_TF, size=(48, 48))
        ref = at_zero.render(at_zero.camera(azimuth=az, elevation=15), BALL_TF, size=(48, 48))
        cx, cy = _alpha_centroid(img)
        assert abs(cx - 23.5) < 0.5 and abs(cy - 23.5) < 0.5, (az, cx, cy)
        # A translation of volume and camera together: the same image up to rounding.
        assert np.abs(img.astype(int) - ref.astype(int)).max() <= 2
    # The default camera of render() and Renderer.render() is that orbit too.
    for img in (
        placed.render(transfer_function=BALL_TF, size=(48, 48)),
        voxcast.render(vol, transfer_function=BALL_TF, size=(48, 48), origin=ORIGIN),
    ):
        cx, cy = _alpha_centroid(img)
        assert abs(cx - 23.5) < 0.5 and abs(cy - 23.5) < 0.5
    # A store carries its origin: Camera.orbit(store) and Renderer(store) both use it.
    store = voxcast.convert(
        vol, tmp_path / "o.zarr", spacing=(0.5, 0.5, 0.5), origin=ORIGIN, progress=False
    )
    cam = Camera.orbit(store, azimuth=30, elevation=15)
    want = [o + 11.5 * 0.5 for o in ORIGIN[::-1]]
    assert np.allclose(cam.target, want)
    r = Renderer(store)
    assert np.allclose(r.camera(azimuth=30, elevation=15).target, want)
    cx, cy = _alpha_centroid(r.render(transfer_function=BALL_TF, size=(48, 48)))
    assert abs(cx - 23.5) < 0.5 and abs(cy - 23.5) < 0.5
    # The CLI's orbit is the renderer's.
    from PIL import Image

    from voxcast.cli import main

    BALL_TF.save(tmp_path / "ball.json")
    png = tmp_path / "o.png"
    argv = ["render", str(store.path), "-o", str(png), "--size", "48x48", "--azimuth", "30"]
    assert main([*argv, "--tf", str(tmp_path / "ball.json")]) == 0
    cx, cy = _alpha_centroid(np.asarray(Image.open(png)))
    assert abs(cx - 23.5) < 0.5 and abs(cy - 23.5) < 0.5
    # Shapes and arrays default to the world origin; an explicit origin moves the target.
    assert np.allclose(Camera.orbit((24, 24, 24)).target, (11.5, 11.5, 11.5))
    assert np.allclose(Camera.orbit(vol, origin=(1, 2, 3)).target, (14.5, 13.5, 12.5))
    with pytest.raises(ValueError, match="origin"):
        Camera.orbit(vol, origin=(0, float("nan"), 0))


def test_cli_render_orbit_as_animated_gif(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from PIL import Image, ImageSequence

    from voxcast.cli import main

    store = voxcast.convert(blobs(20), tmp_path / "s.zarr", progress=False)
    TF.save(tmp_path / "tf.json")
    gif = tmp_path / "turn.gif"
    base = ["render", str(store.path), "--size", "40x30", "--tf", str(tmp_path / "tf.json")]
    bg = ["--background", "0.2,0.4,0.6,0"]
    assert main([*base, "-o", str(gif), "--orbit", "4", "--fps", "10", *bg]) == 0
    assert "wrote" in capsys.readouterr().out and not list(tmp_path.glob("turn_*"))
    with Image.open(gif) as im:
        assert (im.n_frames, im.size, im.info["loop"], im.info["duration"]) == (4, (40, 30), 0, 100)
        frames = [np.asarray(f.convert("RGB"), dtype=np.int16) for f in ImageSequence.Iterator(im)]
    # Each frame is the PNG of that view, over the (opaque) background, up to the palette.
    for i, frame in enumerate(frames):
        png = tmp_path / "v.png"
        assert main([*base, "-o", str(png), "--azimuth", str(30 + 90 * i), *bg]) == 0
        rgba = np.asarray(Image.open(png), dtype=np.float64)
        alpha = rgba[..., 3:] / 255.0
        want = rgba[..., :3] * alpha + np.array([0.2, 0.4, 0.6]) * 255.0 * (1 - alpha)
        assert np.abs(frame - want).mean() < 3.0 and np.abs(frame - want).max() <= 40
    assert np.abs(frames[0] - frames[1]).max() > 40  # the views differ
    capsys.readouterr()
    assert main([*base, "-o", str(gif), "--orbit", "0"]) == 1
    assert "--orbit needs at least 1 frame" in capsys.readouterr().err
    assert main([*base, "-o", str(tmp_path / "f.jpg")]) == 1
    assert ".gif (an animation)" in capsys.readouterr().err
    # The frames a GIF collects are bounded, refused before anything is read.
    big = ["render", str(tmp_path / "missing"), "-o", str(gif), "--orbit", "2000", "--size", "1024"]
    assert main(big) == 1
    assert "would hold 2.0 GiB until the GIF is written" in capsys.readouterr().err


def test_cli_render_time_series_animation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from PIL import Image, ImageSequence

    from voxcast.cli import main

    field = np.stack([np.roll(blobs(24), 3 * t, axis=2) for t in range(4)])
    store = voxcast.convert(field, tmp_path / "f.zarr", progress=False)
    TF.save(tmp_path / "tf.json")
    base = ["render", str(store.path), "--size", "32", "--tf", str(tmp_path / "tf.json")]
    gif = tmp_path / "t.gif"
    assert main([*base, "-o", str(gif), "--t", "0:2:0.5"]) == 0
    out = capsys.readouterr().out
    assert "frame 5/5" in out and "t 1.5 azimuth 30" in out
    with Image.open(gif) as im:
        frames = [np.asarray(f.convert("RGB"), dtype=np.int16) for f in ImageSequence.Iterator(im)]
    assert len(frames) == 5
    # Frame i is the (fractional) time step t_i from the same camera.
    for i, t in enumerate((0, 0.5, 1, 1.5, 2)):
        png = tmp_path / "one.png"
        assert main([*base, "-o", str(png), "--t", str(t)]) == 0
        rgba = np.asarray(Image.open(png), dtype=np.float64)
        want = rgba[..., :3] * rgba[..., 3:] / 255.0
        assert np.abs(frames[i] - want).mean() < 3.0
    assert np.abs(frames[0] - frames[4]).max() > 40  # the field moves
    capsys.readouterr()
    assert main([*base, "-o", str(gif), "--t", "0:3", "--orbit", "4"]) == 1
    assert "leave out --orbit" in capsys.readouterr().err
    assert main([*base, "-o", str(gif), "--t", "1:7"]) == 1
    assert "reaches outside the store's time steps 0..3" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*base, "-o", str(gif), "--t", "2:1"])


def test_cli_render_cut_sweep(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`--cut AXIS=START:STOP[:STEP]`: one frame per cut position from a fixed camera, each the
    frame that position's single cut gives."""
    from PIL import Image

    from voxcast.cli import main

    field = np.stack([np.roll(blobs(24), 3 * t, axis=2) for t in range(4)])
    store = voxcast.convert(field, tmp_path / "f.zarr", progress=False)
    TF.save(tmp_path / "tf.json")
    base = ["render", str(store.path), "--size", "32", "--tf", str(tmp_path / "tf.json")]
    assert main([*base, "-o", str(tmp_path / "s.png"), "--cut", "x=4:12:4"]) == 0
    out = capsys.readouterr().out
    frames = sorted(tmp_path.glob("s_*.png"))
    assert [f.name for f in frames] == ["s_000.png", "s_001.png", "s_002.png"]
    assert "x=8 azimuth 30" in out
    for f, x in zip(frames, (4, 8, 12), strict=True):
        one = tmp_path / "one.png"
        assert main([*base, "-o", str(one), "--cut", f"x={x}"]) == 0
        np.testing.assert_array_equal(np.asarray(Image.open(f)), np.asarray(Image.open(one)))
    assert not np.array_equal(np.asarray(Image.open(frames[0])), np.asarray(Image.open(frames[2])))
    capsys.readouterr()
    assert main([*base, "-o", str(tmp_path / "b.png"), "--cut", "x=20:30"]) == 1
    assert "reaches outside the store's x range 0..23" in capsys.readouterr().err
    assert main([*base, "-o", str(tmp_path / "b.png"), "--cut", "t=0:1", "--orbit", "3"]) == 1
    assert "leave out --orbit" in capsys.readouterr().err
    assert not list(tmp_path.glob("b*.png"))


def test_cli_render(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from PIL import Image

    from voxcast.cli import main

    np.save(tmp_path / "v.npy", blobs(20))
    store = voxcast.convert(blobs(20), tmp_path / "s.zarr", progress=False)
    TF.save(tmp_path / "tf.json")
    out = tmp_path / "f.png"
    assert (
        main(
            [
                "render",
                str(store.path),
                "-o",
                str(out),
                "--size",
                "40x30",
                "--tf",
                str(tmp_path / "tf.json"),
                "--azimuth",
                "45",
                "--shading",
            ]
        )
        == 0
    )
    assert np.asarray(Image.open(out)).shape == (30, 40, 4)
    assert (
        main(
            [
                "render",
                str(tmp_path / "v.npy"),
                "-o",
                str(tmp_path / "o.png"),
                "--size",
                "16",
                "--orbit",
                "3",
                "--tf",
                "preset:mri",
            ]
        )
        == 0
    )
    assert sorted(p.name for p in tmp_path.glob("o_*.png")) == [
        "o_000.png",
        "o_001.png",
        "o_002.png",
    ]
    capsys.readouterr()
    assert main(["render", str(tmp_path / "missing"), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("voxcast: error:") and "missing" in err and err.count("\n") == 1
    assert main(["render", str(store.path), "-o", str(out), "--tf", "preset:nope"]) == 1
    # Shading coefficients: applied, and bad ones are a one-line error.
    lit = tmp_path / "lit.png"
    args = ["render", str(store.path), "-o", str(lit), "--size", "40x30", "--azimuth", "45"]
    assert main([*args, "--tf", str(tmp_path / "tf.json"), "--lighting", "ambient=0.9"]) == 0
    assert not np.array_equal(np.asarray(Image.open(lit)), np.asarray(Image.open(out)))
    capsys.readouterr()
    assert main([*args, "--lighting", "gloss=2"]) == 1
    err = capsys.readouterr().err
    assert "unknown shading coefficient" in err and err.count("\n") == 1
    with pytest.raises(SystemExit):
        main([*args, "--lighting", "shininess"])


def test_out_of_core_rendering_equals_in_memory(tmp_path: Path) -> None:
    """A store larger than the memory budget renders brick by brick, identically."""
    vol = blobs(100)
    store = voxcast.convert(vol, tmp_path / "big.zarr", progress=False)
    cam = Camera.orbit(store, azimuth=30, elevation=25, zoom=1.4)
    dense = voxcast.render(
        store, camera=cam, transfer_function=TF, size=(128, 128), dtype="float32"
    )
    loaded = {}
    # 1 MB of samples in 64 bricks; pools of 14 and 25 (a reference tile needs 16 bricks).
    for accel, memory in ((True, 500), (False, 900)):
        r = Renderer(store, memory=f"{memory}K")
        assert r.paged and r.nbytes <= memory * 1024 + 16
        ref = (
            dense
            if accel
            else voxcast.render(
                store,
                camera=cam,
                transfer_function=TF,
                size=(128, 128),
                accel=False,
                dtype="float32",
            )
        )
        img, st = r.render(
            cam, TF, size=(128, 128), dtype="float32", accel=accel, return_stats=True
        )
        np.testing.assert_array_equal(img, ref)
        # The fastest kernel reads the brick pool too, bit-identical to its dense frame.
        assert st.bricks_loaded > 0 and st.evictions > 0 and st.kernel == kernels()[0]
        # What the store read for them is counted apart (chunks, not bricks).
        assert st.store_bytes_read > 0
        loaded[accel] = st.bricks_loaded
    # Refining samples only non-empty leaves, so only their bricks are read.
    assert loaded[True] < loaded[False]
    # 4-D: fractional time steps and cuts, paged vs dense.
    field = np.stack([blobs(40) // (1 + t) for t in range(3)]).astype(np.uint8)
    s4 = voxcast.convert(field, tmp_path / "f4.zarr", progress=False)
    for kw in (dict(t=1.5), dict(t=1), dict(cut={"y": 12.25})):
        a = Renderer(s4, **kw).render(None, TF, size=(96, 96), dtype="float32")
        b = Renderer(s4, memory="2M", paged=True, **kw).render(
            None, TF, size=(96, 96), dtype="float32"
        )
        np.testing.assert_array_equal(a, b)
    # Every sample type a store holds: 16-bit codes as stored (int16 offset by 32768), floats
    # quantised over the value range, paged equal to dense.
    base = blobs(40).astype(np.float64)
    for dtype, field3 in (
        ("uint16", base * 250.0),
        ("int16", base * 250.0 - 30000.0),
        ("float32", base / 7.0 - 3.0),
    ):
        st3 = voxcast.convert(field3.astype(dtype), tmp_path / f"{dtype}.zarr", progress=False)
        lo, hi = st3.value_range or (0.0, 1.0)
        tf = TransferFunction(opacity=[(lo, 0.0), (lo + 0.2 * (hi - lo), 0.0), (hi, 0.3)])
        a = Renderer(st3).render(None, tf, size=(64, 64), dtype="float32")
        b = Renderer(st3, memory="600K", paged=True).render(
            None, tf, size=(64, 64), dtype="float32"
        )
        assert a[..., 3].max() > 0.1, dtype
        np.testing.assert_array_equal(a, b, err_msg=dtype)
    # Shaded: the gradient reads a voxel beyond the non-empty leaves, into bricks that hold
    # none, which the tiles must load too.
    for az in range(0, 360, 45):
        cam = Camera.orbit(store, azimuth=az, elevation=25, zoom=1.4)
        a = Renderer(store).render(cam, TF, size=(96, 96), dtype="float32", shading=True)
        b = Renderer(store, memory="900K").render(
            cam, TF, size=(96, 96), dtype="float32", shading=True
        )
        np.testing.assert_array_equal(a, b, err_msg=f"azimuth {az}")
    with pytest.raises(ValueError, match="at least 8"):
        Renderer(store, memory="100K")
    with pytest.raises(ValueError, match="paged=True needs"):
        Renderer(vol, paged=True)
    with pytest.raises(ValueError, match="raise memory"):
        Renderer(vol, memory="10K")


def test_half_resolution_renders_the_odd_samples_where_they_lie(tmp_path: Path) -> None:
    """``resolution="half"`` renders samples 1, 3, 5, … of each axis at twice the spacing, one
    voxel in: the same frame as rendering that numpy subarray placed there, in memory and out of
    core, from every layout, for 4-D steps and cuts; a component store's bricks read far less."""
    vol = blobs(100)
    cam = Camera.orbit(vol, azimuth=30, elevation=25, zoom=1.4)
    opts = dict(camera=cam, transfer_function=TF, size=(96, 96), dtype="float32")
    want = voxcast.render(vol[1::2, 1::2, 1::2], spacing=(2, 2, 2), origin=(1, 1, 1), **opts)
    assert want[..., 3].max() > 0.5
    np.testing.assert_array_equal(voxcast.render(vol, resolution="half", **opts), want)
    full = voxcast.render(vol, **opts)
    # The preview shows the same objects where the full frame does.
    cover = (want[..., 3] > 0.2) == (full[..., 3] > 0.2)
    assert cover.mean() > 0.97
    read = {}
    for layout in ("component", "zorder"):
        store = voxcast.convert(vol, tmp_path / f"{layout}.zarr", layout=layout, progress=False)
        dense = Renderer(store, resolution="half")
        assert not dense.paged and dense.shape == (50, 50, 50)
        assert dense.spacing == (2.0, 2.0, 2.0) and dense.origin == (1.0, 1.0, 1.0)
        assert "resolution='half'" in repr(dense)
        # Both resolutions frame the same grid: one camera for either.
        assert dense.camera(azimuth=40) == Renderer(store).camera(azimuth=40)
        np.testing.assert_array_equal(voxcast.render(store, resolution="half", **opts), want)
        # Pools that hold every brick: each is read once, so the bytes compare equal work.
        for res in ("half", "full"):
            r = Renderer(store, memory="4M", paged=True, resolution=res)
            img, st = r.render(
                cam, TF, size=(96, 96), dtype="float32", return_stats=True, threads=1
            )
            if res == "half":
                np.testing.assert_array_equal(img, want, err_msg=layout)
            read[layout, res] = st.store_bytes_read
    # Half resolution from a component store is one of its eight components.
    assert read["component", "half"] * 4 < read["component", "full"], read
    # 4-D: a time step and a fractional cut at half resolution (the fixed axis keeps its
    # position), in memory and out of core.
    field = np.stack([blobs(40) // (1 + t % 3) for t in range(6)]).astype(np.uint8)
    s4 = voxcast.convert(field, tmp_path / "f4.zarr", progress=False)
    for kw, axis, at in ((dict(t=1), "t", 1), (dict(cut={"y": 12.25}), "y", 12.25)):
        part = s4.slice(axis, at, resolution="half")
        assert part.shape == ((20, 20, 20) if axis == "t" else (3, 20, 20))
        r = Renderer(s4, resolution="half", **kw)
        assert r.shape == part.shape and r.spacing == (2.0,) * 3 and r.origin == (1.0,) * 3
        cam4 = r.camera(azimuth=30, elevation=20)
        a = r.render(cam4, TF, size=(64, 64), dtype="float32")
        assert a[..., 3].max() > 0.3
        b = Renderer(s4, memory="2M", paged=True, resolution="half", **kw).render(
            cam4, TF, size=(64, 64), dtype="float32"
        )
        np.testing.assert_array_equal(a, b, err_msg=str(kw))
        c = Renderer(part, spacing=r.spacing, origin=r.origin, value_range=r.value_range).render(
            cam4, TF, size=(64, 64), dtype="float32"
        )
        if float(at).is_integer():
            np.testing.assert_array_equal(a, c, err_msg=str(kw))
        else:
            # The cut's floats are quantised over the store's value range, the array's over its
            # own.
            np.testing.assert_allclose(a, c, atol=2e-3, err_msg=str(kw))
    with pytest.raises(ValueError, match="resolution must be one of"):
        Renderer(vol, resolution="quarter")
    thin = voxcast.convert(blobs(40)[:3], tmp_path / "thin.zarr", progress=False)
    for paged in (None, True):
        with pytest.raises(ValueError, match="at half resolution"):
            Renderer(thin, resolution="half", paged=paged)
    with pytest.raises(ValueError, match="at half resolution"):
        voxcast.render(blobs(40)[:3], resolution="half")


def test_out_of_core_bricks_are_read_as_the_store_was_opened(tmp_path: Path) -> None:
    """A paged renderer reads its bricks the way the user opened the store (here the I/O
    backend and buffered reads), with the same frame either way."""
    vol = blobs(100)
    voxcast.convert(vol, tmp_path / "s.zarr", progress=False)
    cam = Camera.orbit(vol, azimuth=30, elevation=25)
    frames = {}
    for io, direct in (("threads", False), ("auto", True)):
        store = voxcast.open(tmp_path / "s.zarr", io=io, direct=direct)
        r = Renderer(store, memory="500K")
        assert r.paged and r.io_backend == store.io_backend
        frames[io] = r.render(cam, TF, size=(64, 64), dtype="float32")
    assert Renderer(vol).io_backend is None
    assert Renderer(voxcast.open(tmp_path / "s.zarr", io="threads"), memory="500K").io_backend == (
        "threads"
    )
    np.testing.assert_array_equal(frames["threads"], frames["auto"])


def test_list_nodes_coarsen_for_long_volumes() -> None:
    """Stage 1 walks nodes of 16 voxels, doubled until at most 32 span the longest axis; an
    explicit ``list_leaf`` wins, and the image does not depend on it."""
    vol = np.zeros((12, 12, 1030), np.uint8)
    vol[4:8, 4:8, 100:900] = 200
    img, st = voxcast.render(vol, size=(96, 32), return_stats=True, dtype="float32")
    assert st.list_leaf == 64
    fine, st16 = voxcast.render(
        vol, size=(96, 32), list_leaf=16, return_stats=True, dtype="float32"
    )
    assert st16.list_leaf == 16 and img[..., 3].max() > 0.1
    np.testing.assert_allclose(img, fine, atol=2e-3)


def test_a_store_whose_samples_just_fit_renders_out_of_core(tmp_path: Path) -> None:
    """In memory a store is read whole and then prepared (bricks with shared faces, more than
    its samples): when both do not fit the budget it renders out of core, it does not fail."""
    vol = blobs(100)
    store = voxcast.convert(vol, tmp_path / "s.zarr", progress=False)
    budget = store.nbytes + 4096
    r = Renderer(store, memory=budget)
    assert r.paged
    cam = Camera.orbit(store, azimuth=20, elevation=30)
    np.testing.assert_array_equal(
        r.render(cam, TF, size=(64, 64)), Renderer(store).render(cam, TF, size=(64, 64))
    )
    with pytest.raises(ValueError, match=r"in memory needs \d+ bytes.*paged=None"):
        Renderer(store, memory=budget, paged=False)
    assert not Renderer(store, memory=4 * store.nbytes).paged


def _crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli, reflected 0x82F63B78), bit by bit: an independent reference."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def test_paged_renderers_keep_the_leaf_ranges_in_the_store(tmp_path: Path) -> None:
    """The min/max leaves a paged renderer streams are kept in STORE/render/ and read back by
    the next renderer of the same volume, which then streams nothing; a damaged file, or one of
    another store, is ignored and rewritten."""
    store = voxcast.convert(blobs(60), tmp_path / "a.zarr", progress=False)
    cam = Camera.orbit(store, azimuth=30, elevation=20)
    dense = Renderer(store).render(cam, TF, size=(48, 48))
    r = Renderer(store, paged=True, memory="600K")
    np.testing.assert_array_equal(r.render(cam, TF, size=(48, 48)), dense)
    (kept,) = (tmp_path / "a.zarr" / "render").glob("leaf-ranges-8-*.bin")
    data = kept.read_bytes()
    assert data[:8] == b"VXLRG002" and int.from_bytes(data[-4:], "little") == _crc32c(data[:-4])
    # magic, identity and data fingerprint (16 hex digits), leaf size, dims, leaf count
    count = int.from_bytes(data[52:60], "little")
    assert count == 8**3 and len(data) == 60 + 4 * count + 4  # (59 / 8 rounded up)³ leaves

    # A valid file whose leaves are all empty (min = max = 0): the next renderer believes it.
    empty = data[:60] + bytes(4 * count)
    kept.write_bytes(empty + _crc32c(empty).to_bytes(4, "little"))
    img = Renderer(store, paged=True, memory="600K").render(cam, TF, size=(48, 48))
    assert img[..., 3].max() == 0
    # One flipped byte: the file is ignored, the volume streamed again and the file rewritten.
    broken = bytearray(data)
    broken[100] ^= 0xFF
    kept.write_bytes(bytes(broken))
    img = Renderer(store, paged=True, memory="600K").render(cam, TF, size=(48, 48))
    np.testing.assert_array_equal(img, dense)
    assert kept.read_bytes() == data
    # The file of another store (same shape, other values) is not this store's.
    other = voxcast.convert(blobs(60) // 2, tmp_path / "b.zarr", progress=False)
    (tmp_path / "b.zarr" / "render").mkdir()
    (tmp_path / "b.zarr" / "render" / kept.name).write_bytes(data)
    theirs = Renderer(other).render(cam, TF, size=(48, 48))
    img = Renderer(other, paged=True, memory="600K").render(cam, TF, size=(48, 48))
    np.testing.assert_array_equal(img, theirs)
    assert (tmp_path / "b.zarr" / "render" / kept.name).read_bytes() != data
    # 4-D: whole steps are kept, fractional ones (each rendered once, as a rule) are not.
    field = np.stack([blobs(40) // (1 + t) for t in range(3)]).astype(np.uint8)
    s4 = voxcast.convert(field, tmp_path / "f4.zarr", progress=False)
    for t in (1, 1.5):
        Renderer(s4, t=t, paged=True, memory="2M").render(None, TF, size=(32, 32))
    assert len(list((tmp_path / "f4.zarr" / "render").glob("leaf-ranges-*.bin"))) == 1


def test_missing_samples_render_as_the_value_nan_gives(tmp_path: Path) -> None:
    """nan= renders NaN/inf samples as a value, in memory and out of core alike, the same as
    the array with them replaced; without it they are an error naming nan=."""
    vol = blobs(60).astype(np.float32) / 10.0
    holed = vol.copy()
    holed[20:40, 25:35, 10:50] = np.nan
    holed[5, 5, 5] = np.inf
    filled = np.where(np.isfinite(holed), holed, np.float32(-1.0))
    tf = TransferFunction(opacity=[(-1.0, 0.0), (5.0, 0.0), (25.5, 0.4)])
    cam = Camera.orbit(holed.shape, azimuth=40, elevation=25)
    want = voxcast.render(filled, camera=cam, transfer_function=tf, size=(64, 64), dtype="float32")
    got = voxcast.render(
        holed, camera=cam, transfer_function=tf, size=(64, 64), dtype="float32", nan=-1.0
    )
    np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match=r"NaN or infinite.*nan="):
        voxcast.render(holed, camera=cam, transfer_function=tf, size=(64, 64))
    store = voxcast.convert(holed, tmp_path / "h.zarr", progress=False)
    dense = Renderer(store, nan=-1.0).render(cam, tf, size=(64, 64), dtype="float32")
    paged = Renderer(store, nan=-1.0, paged=True, memory="600K")
    assert paged.paged
    np.testing.assert_array_equal(paged.render(cam, tf, size=(64, 64), dtype="float32"), dense)
    filled_store = voxcast.convert(filled, tmp_path / "f.zarr", progress=False)
    np.testing.assert_array_equal(
        Renderer(filled_store).render(cam, tf, size=(64, 64), dtype="float32"), dense
    )
    # Out of core the error names one missing sample's store index, at either resolution.
    for res in ("full", "half"):
        with pytest.raises(ValueError, match=r"NaN or infinite.*nan=") as err:
            Renderer(store, paged=True, memory="600K", resolution=res).render(
                cam, tf, size=(64, 64)
            )
        index = json.loads(str(err.value).split("index ")[1].split(" (numpy")[0])
        assert not np.isfinite(holed[tuple(index)]), (res, index)
    with pytest.raises(ValueError, match="must be a finite number"):
        Renderer(store, nan=float("nan"))


def test_missing_samples_are_absent_with_nan_transparent(tmp_path: Path) -> None:
    """nan="transparent": a sample whose cell has a missing corner adds nothing. Orthographic
    rays along +y through a constant slab with missing planes y = 10..14 lose the samples in
    cells 9..14 (analytic opacity, every kernel, both modes); masked regions show no fringe of
    blended values (a fill value does); out of core equals in memory, shaded too."""
    n = 33
    vol = np.full((n, n, n), 100.0, np.float32)
    vol[:, 10:15, :] = np.nan
    a0 = 0.05
    tf = TransferFunction([(0.0, a0)], [(0.0, (1.0, 0.5, 0.25))])
    sigma = -math.log(1 - a0)
    cam = Camera.look_at(
        (16, -40, 16), (16, 16, 16), (0, 0, 1), projection="orthographic", ortho_height=8
    )
    for kernel in kernels():
        for accel in (False, True):
            # Rate 1: 33 samples, those at y = 9..14 absent; rate 4: 129, those in [9, 15).
            for rate, visible in ((1.0, 27), (4.0, 105)):
                img = voxcast.render(
                    vol,
                    camera=cam,
                    transfer_function=tf,
                    size=(8, 8),
                    accel=accel,
                    sampling_rate=rate,
                    dtype="float32",
                    nan="transparent",
                    kernel=kernel,
                )
                want = 1 - math.exp(-sigma * visible / rate)
                np.testing.assert_allclose(img[..., 3], want, atol=1e-5, err_msg=kernel)
                np.testing.assert_allclose(
                    img[..., :3], np.broadcast_to([1.0, 0.5, 0.25], (8, 8, 3)), atol=1e-5
                )

    # A field of 100 with a NaN ball; the transfer function shows only values 20..80, which
    # no sample of the field takes: filled with 0 the ball's rim blends through them and
    # shows, absent it does not.
    z, y, x = np.mgrid[:40, :40, :40]
    field = np.full((40, 40, 40), 100.0, np.float32)
    field[(x - 20) ** 2 + (y - 20) ** 2 + (z - 20) ** 2 < 100] = np.nan
    band = TransferFunction([(0.0, 0.0), (19.0, 0.0), (20.0, 0.5), (80.0, 0.5), (81.0, 0.0)])
    view = Camera.orbit(field.shape, azimuth=30, elevation=20)
    fringe = voxcast.render(field, camera=view, transfer_function=band, size=(48, 48), nan=0.0)
    clear = voxcast.render(
        field, camera=view, transfer_function=band, size=(48, 48), nan="transparent"
    )
    assert fringe[..., 3].max() > 100 and clear[..., 3].max() == 0

    # Out of core equals in memory (blobs with a hole and a missing slab), shaded and not;
    # the value range is the finite values'.
    holed = blobs(48).astype(np.float32) / 10.0
    holed[10:30, 12:28, 5:40] = np.nan
    holed[40:43] = np.inf
    store = voxcast.convert(holed, tmp_path / "h.zarr", progress=False)
    tf2 = TransferFunction(opacity=[(0.0, 0.0), (5.0, 0.0), (25.5, 0.6)])
    dense = Renderer(store, nan="transparent")
    paged = Renderer(store, nan="transparent", paged=True, memory="600K")
    assert paged.paged and not dense.paged
    finite = holed[np.isfinite(holed)]
    assert dense.value_range == pytest.approx((finite.min(), finite.max()))
    assert Renderer(holed, nan="transparent").value_range == pytest.approx(dense.value_range)
    for shading in (False, True):
        for az in (0, 70, 200):
            c = Camera.orbit(holed.shape, azimuth=az, elevation=25)
            want = dense.render(c, tf2, size=(40, 40), dtype="float32", shading=shading)
            got = paged.render(c, tf2, size=(40, 40), dtype="float32", shading=shading)
            assert want[..., 3].max() > 0.5
            np.testing.assert_array_equal(got, want)
            ref = dense.render(c, tf2, size=(40, 40), dtype="float32", accel=False, shading=shading)
            assert np.abs(want - ref).max() < 0.02  # early termination at 0.99
    with pytest.raises(ValueError, match="finite number or 'transparent'"):
        Renderer(holed, nan="skip")
    # A store of missing samples only renders out of core as in memory: nothing.
    void = voxcast.convert(
        np.full((8, 8, 8), np.nan, np.float32), tmp_path / "void.zarr", progress=False
    )
    for nan in ("transparent", 0.0):
        a = Renderer(void, nan=nan).render(size=(4, 4))
        b = Renderer(void, nan=nan, paged=True, memory="600K").render(size=(4, 4))
        assert a.max() == 0 and np.array_equal(a, b)
    # The command line: --nan transparent, the same frame; a bad value is one usage error.
    from PIL import Image

    from voxcast.cli import main

    png = tmp_path / "t.png"
    assert (
        main(["render", str(store.path), "--nan", "transparent", "--size", "40", "-o", str(png)])
        == 0
    )
    ref = dense.render(
        dense.camera(azimuth=30, elevation=20), size=(40, 40), background=(0, 0, 0, 1)
    )
    np.testing.assert_array_equal(np.asarray(Image.open(png)), ref)
    with pytest.raises(SystemExit):
        main(["render", str(store.path), "--nan", "inf", "-o", str(png)])


def test_sixteen_bit_data_of_a_narrow_range_keeps_its_transfer_function(tmp_path: Path) -> None:
    """The table spans the codes a 16-bit volume holds, not all 65,536: a step in the
    transfer function between two neighbouring integers shows in uint16 and int16 data as in
    uint8 and float32, and a label volume renders its label from numpy (int32) and from the
    store it converts to (uint16) alike."""
    cam = Camera.look_at(
        (1.5, 1.5, 50), (1.5, 1.5, 1.5), (0, 1, 0), projection="orthographic", ortho_height=2
    )
    for value, edge in ((10, 12), (20, 22), (1000, 1002)):
        tf = TransferFunction(opacity=[(edge, 0.0), (edge + 1, 0.5)])
        for dtype in (np.uint8, np.uint16, np.int16, np.float32):
            if value > 255 and dtype == np.uint8:
                continue
            vol = np.full((4, 4, 4), value, dtype)
            vol[3, 3, 3] = value + 200  # a range, so codes and table are not degenerate
            px = voxcast.render(vol, camera=cam, transfer_function=tf, size=(4, 4))[2, 2]
            assert px[3] == 0, (value, dtype, px)
            vol[:3] = edge + 1  # now visible
            px = voxcast.render(vol, camera=cam, transfer_function=tf, size=(4, 4))[2, 2]
            assert px[3] > 200, (value, dtype, px)
    lab = np.zeros((16, 16, 16), np.int32)
    lab[2:6, 2:14, 2:14] = 10
    lab[10:14, 2:14, 2:14] = 13
    lab[0, 0, 0] = 300
    show13 = TransferFunction(opacity=[(12.5, 0.0), (12.6, 1.0), (13.4, 1.0), (13.5, 0.0)])
    store = voxcast.convert(lab, tmp_path / "labels.zarr", progress=False)
    assert store.dtype == np.uint16
    side = Camera.orbit(lab.shape, azimuth=90, elevation=0, projection="orthographic")
    a = voxcast.render(lab, camera=side, transfer_function=show13, size=(32, 32))
    b = voxcast.render(store, camera=side, transfer_function=show13, size=(32, 32))
    assert a[..., 3].max() > 200
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 2


def test_threads_sharing_a_paged_renderer_finish_with_the_serial_frames(tmp_path: Path) -> None:
    """Frames of one out-of-core renderer from several Python threads at once run one at a
    time (each pins bricks of a pool smaller than the volume: two at once could each wait for
    the other's slots forever) and equal the frames rendered one after another."""
    import threading

    vol = np.random.default_rng(0).integers(0, 256, (64, 64, 128)).astype(np.uint8)
    store = voxcast.convert(vol, tmp_path / "p.zarr", layout="zorder", progress=False)
    tf = TransferFunction(opacity=[(0, 0.01), (255, 0.05)])
    r = Renderer(store, memory=14 * 35937)
    assert r.paged
    cams = [r.camera(azimuth=a, elevation=20) for a in (0, 90, 180, 270)]
    serial = [r.render(c, tf, size=(64, 64), threads=1) for c in cams]
    got: dict[int, np.ndarray] = {}

    def one(i: int) -> None:
        got[i] = r.render(cams[i], tf, size=(64, 64), threads=1)

    ts = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(timeout=120)
    assert not any(t.is_alive() for t in ts), "a paged frame hangs"
    for i in range(4):
        np.testing.assert_array_equal(got[i], serial[i])


def test_small_images_of_volumes_larger_than_the_pool_render(tmp_path: Path) -> None:
    """A tile of a small image sees much of the volume: where its bricks do not fit the pool
    it is rendered in pieces that do, and the frame equals the in-memory one; a pool too small
    for one ray's bricks is a clear error."""
    vol = np.random.default_rng(0).integers(0, 256, (64, 64, 128)).astype(np.uint8)
    store = voxcast.convert(vol, tmp_path / "t.zarr", layout="zorder", progress=False)
    tf = TransferFunction(opacity=[(0, 0.01), (255, 0.05)])
    paged = Renderer(store, memory=14 * 35937)  # 14 of the 16 bricks
    dense = Renderer(store)
    assert paged.paged and not dense.paged
    for az in (45, 200):
        cam = paged.camera(azimuth=az, elevation=20)
        for size in ((8, 8), (32, 32), (5, 3), (1, 1), (64, 64)):
            got = paged.render(cam, tf, size=size, dtype="float32")
            want = dense.render(cam, tf, size=size, dtype="float32")
            np.testing.assert_array_equal(got, want, err_msg=f"{az} {size}")
    big = voxcast.convert(
        np.zeros((260, 40, 40), np.uint8) + 9, tmp_path / "long.zarr", progress=False
    )
    tight = Renderer(big, memory=8 * 35937, paged=True)  # a ray along z crosses 9 bricks
    down = Camera.look_at(
        (20, 20, 600), (20, 20, 130), (0, 1, 0), projection="orthographic", ortho_height=4
    )
    with pytest.raises(ValueError, match=r"one pixel.s ray needs \d+ bricks .* holds 8"):
        tight.render(down, TransferFunction(opacity=[(0, 0.1)]), size=(2, 2))


def test_render_arguments_are_checked(tmp_path: Path) -> None:
    """Arguments that used to be read wrongly are refused by name: a size string read digit by
    digit, a float size truncated, k and list_leaf silently replaced, NaN early termination
    reported as bad JSON, infinite angles as a math domain error, inverted preset ranges,
    malformed transfer-function files; a float64 range wider than a float64 span; tiny
    volumes are framed like any other."""
    vol = blobs(16)
    cam = Camera.orbit(vol, azimuth=30, elevation=20)
    for size in ("64", (8.9, 8.9), (True, 4), (4,)):
        with pytest.raises(TypeError, match="size must be"):
            voxcast.render(vol, camera=cam, size=size)
    for kw, match in (
        ({"k": -1}, "k must be at least 1"),
        ({"k": 3}, "k must be a power of two"),
        ({"list_leaf": 0}, "list_leaf must be at least 1"),
        ({"list_leaf": 12}, "list_leaf must be a power of two"),
        ({"early_termination": float("nan")}, "early_termination must be a finite number"),
        ({"early_termination": 1.5}, r"early_termination must be in \(0, 1\]"),
    ):
        with pytest.raises(ValueError, match=match):
            voxcast.render(vol, camera=cam, size=(8, 8), **kw)
    for kw in ({"azimuth": math.inf}, {"elevation": math.nan}):
        with pytest.raises(ValueError, match="must be a finite number"):
            Camera.orbit(vol, **kw)
    with pytest.raises(ValueError, match=r"value range must be \(low, high\)"):
        TransferFunction.preset("ramp", value_range=(10, 5))
    for text in ('{"opacity": [[0, 0.5]], "color": [[0]]}', '{"opacity": 5}'):
        (tmp_path / "tf.json").write_text(text)
        with pytest.raises(ValueError, match=r"tf\.json: '(color|opacity)' must be a list"):
            TransferFunction.load(tmp_path / "tf.json")
    (tmp_path / "tf.json").write_bytes(b"\xff\xfe{}")
    with pytest.raises(ValueError, match=r"tf\.json: not a transfer-function JSON file"):
        TransferFunction.load(tmp_path / "tf.json")
    huge = np.zeros((4, 4, 4))
    huge[0, 0, 0], huge[3, 3, 3] = -1.7e308, 1.7e308
    with pytest.raises(ValueError, match="spans more than a float64 holds"):
        voxcast.render(huge, size=(8, 8))
    # A volume a millionth of a nanometre wide (opacity per its own voxel) is framed and
    # rendered as a large one is.
    tf = TransferFunction(opacity=[(0, 0.0), (200, 0.3)])
    tf_tiny = TransferFunction(opacity=[(0, 0.0), (200, 0.3)], unit_distance=1e-15)
    tiny = Renderer(vol, spacing=(1e-15,) * 3)
    a = tiny.render(tiny.camera(azimuth=30, elevation=20), tf_tiny, size=(24, 24))
    b = Renderer(vol).render(Camera.orbit(vol, azimuth=30, elevation=20), tf, size=(24, 24))
    assert b[..., 3].max() > 100
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 2


def test_kept_leaf_ranges_follow_data_rewritten_by_another_zarr_writer(tmp_path: Path) -> None:
    """The leaf ranges a paged renderer keeps in STORE/render/ record the data files' sizes and
    times: data rewritten in place with zarr-python is streamed again, not trusted (a new
    bright block was skipped as empty before)."""
    import zarr

    v = np.zeros((64, 40, 40), np.uint8)
    v[5:15, 5:15, 5:15] = 200
    tf = TransferFunction(opacity=[(100, 0.0), (101, 0.5)])
    store = voxcast.convert(v, tmp_path / "s.zarr", layout="zorder", progress=False)
    r = Renderer(store, paged=True, memory=10 * 35937)
    cam = r.camera(azimuth=30, elevation=20)
    r.render(cam, tf, size=(64, 64))
    assert list((tmp_path / "s.zarr" / "render").glob("leaf-ranges-*.bin"))
    zarr.open(str(tmp_path / "s.zarr"), mode="r+")["data"][40:60, 20:35, 20:35] = 200
    again = voxcast.open(tmp_path / "s.zarr")
    paged = Renderer(again, paged=True, memory=10 * 35937).render(cam, tf, size=(64, 64))
    dense = Renderer(again).render(cam, tf, size=(64, 64))
    assert dense[..., 3].sum() > 2 * r.render(cam, tf, size=(64, 64))[..., 3].sum()
    np.testing.assert_array_equal(paged, dense)


def test_render_takes_the_value_range_the_renderer_does(tmp_path: Path) -> None:
    import subprocess
    import sys

    vol = np.zeros((24, 24, 24), np.uint8)
    vol[6:18, 6:18, 6:18] = 100
    store = voxcast.convert(vol, tmp_path / "s.zarr", layout="zorder", progress=False)
    cam = Camera.orbit(vol.shape, azimuth=20, elevation=10)
    # A preset relative to the range: over 0..100 the cube is its top, over 0..255 far below.
    narrow = voxcast.render(store, camera=cam, size=(32, 32), value_range=(0.0, 100.0))
    np.testing.assert_array_equal(
        narrow,
        Renderer(store, value_range=(0.0, 100.0)).render(cam, None, size=(32, 32)),
    )
    wide = voxcast.render(store, camera=cam, size=(32, 32), value_range=(0.0, 255.0))
    assert narrow[..., 3].sum() > wide[..., 3].sum()
    png = tmp_path / "r.png"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "voxcast.cli",
            "render",
            str(tmp_path / "s.zarr"),
            "-o",
            str(png),
            "--size",
            "32x32",
            "--azimuth",
            "20",
            "--elevation",
            "10",
            "--value-range",
            "0,100",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert proc.returncode == 0
    from PIL import Image

    over_black = voxcast.render(
        store, camera=cam, size=(32, 32), value_range=(0.0, 100.0), background=(0, 0, 0, 1)
    )
    np.testing.assert_array_equal(np.asarray(Image.open(png)), over_black)
