"""``voxcast demo``: builds the default stores, slices every axis at both resolutions, writes PNGs
and prints timings and I/O figures.

Default data: the MRI brain of Debian's ``mricron-data`` (when installed; 301×370×316 uint8) in
the ``component`` layout and, for comparison, the ``zorder`` baseline; and a generated 4-D
time-varying field (float32) in the ``component`` layout, sliced along t, z, y and x.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from . import datasets
from ._units import format_bytes
from .convert import convert
from .imaging import save_mesh_preview, save_slice
from .store import Store


def _middle_even(n: int) -> int:
    m = (n - 1) // 2
    return m - (m % 2)


def _image_of(data: np.ndarray) -> np.ndarray:
    """2-D view of a slice: itself, or the middle plane along its first axis."""
    while data.ndim > 2:
        data = data[data.shape[0] // 2]
    return data


def _build(src: object, path: Path, layout: str, label: str) -> tuple[Store, float]:
    t0 = time.perf_counter()
    store = convert(src, path, layout=layout, k=2, overwrite=True, progress=False)
    secs = time.perf_counter() - t0
    print(f"  built {label:<28} {format_bytes(store.nbytes):>10} in {secs:6.2f} s  → {path}")
    return store, secs


def _median_ms(store: Store, axis: str, at: int, res: str) -> tuple[float, np.ndarray]:
    """Median of three slice times (block cache cleared before each), and the slice."""
    times = []
    for _ in range(3):
        store.clear_cache()
        t0 = time.perf_counter()
        data = store.slice(axis, at, resolution=res)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)), data


def _slice_table(
    name: str, store: Store, out: Path, baseline: Store | None, rows: list[str]
) -> None:
    for axis in store.dims:
        at = _middle_even(store.shape[store.axis_index(axis)])
        for res in ("full", "half"):
            ms, data = _median_ms(store, axis, at, res)
            io = store.last_io
            assert io is not None
            vs = ""
            if baseline is not None:
                vs = f"{_median_ms(baseline, axis, at, res)[0] / ms:6.1f}×"
            png = out / f"{name}-{axis}{at}-{res}.png"
            save_slice(
                _image_of(data), png, cmap="gray" if name == "brain" else "magma", min_pixels=256
            )
            rows.append(
                f"{name:<8} {axis:>2}={at:<4} {res:<5} {'×'.join(map(str, data.shape)):>13} "
                f"{ms:8.2f} {format_bytes(io.bytes_read):>10} {io.requests:>6} "
                f"{io.effectiveness:6.2f} {io.contiguity:8.3g} {vs:>8}"
            )


def _render_section(
    out: Path, brain: Store | None, field: Store, shape: tuple[int, ...], quick: bool
) -> list[str]:
    """Renders the brain from three sides, a fractional time step and a cut of the 4-D field, and
    one out-of-core frame; returns the report lines."""
    from .imaging import gif_frame, save_animation, save_image
    from .rendering import Camera, Renderer, TransferFunction

    size = (128, 128) if quick else (512, 512)
    rows: list[str] = []
    frames: list[np.ndarray] = []

    def frame(r: Renderer, cam: Camera, tf: TransferFunction, name: str, label: str) -> None:
        img, st = r.render(cam, tf, size=size, background=(0, 0, 0, 1), return_stats=True)
        img, st = r.render(cam, tf, size=size, background=(0, 0, 0, 1), return_stats=True)
        _, ref = r.render(cam, tf, size=size, accel=False, return_stats=True)
        path = save_image(img, out / f"render-{name}.png")
        frames.append(img)
        extra = f", {st.brick_reads()} into a {format_bytes(r.nbytes)} pool" if r.paged else ""
        rows.append(
            f"  {label:<34} {st.frame_secs * 1e3:7.1f} ms ({st.kernel}, k={st.k}, "
            f"{st.num_samples / 1e6:.2f} M samples) vs reference {ref.frame_secs * 1e3:7.1f} ms "
            f"({ref.frame_secs / st.frame_secs:4.1f}×){extra} → {path.name}"
        )

    if brain is not None:
        r = Renderer(brain)
        tf = TransferFunction.preset("mri", r.value_range)
        for az in (30, 150, 270):
            frame(
                r,
                r.camera(azimuth=az, elevation=15),
                tf,
                f"brain-az{az}",
                f"MRI brain, azimuth {az}°",
            )
        # The same brain out of core: a pool of a quarter of its samples (at least 4 MiB).
        budget = max(brain.nbytes // 4, 4 << 20)
        rp = Renderer(brain, memory=budget)
        frame(
            rp,
            rp.camera(azimuth=30, elevation=15),
            tf,
            "brain-out-of-core",
            "MRI brain, out of core",
        )
        # Half resolution (every other sample: one of the component store's eight
        # components), with a pool of a quarter of those samples: the quick look at a volume
        # too large to browse at full resolution.
        rh = Renderer(brain, memory=max(brain.nbytes // 32, 1 << 20), resolution="half")
        frame(
            rh,
            rh.camera(azimuth=30, elevation=15),
            tf,
            "brain-half-out-of-core",
            "MRI brain, half res., out of core",
        )
    t = (shape[0] - 1) / 2 + 0.25
    tf4 = TransferFunction.preset("simulation")
    r = Renderer(field, t=t)
    frame(
        r,
        r.camera(azimuth=35, elevation=25),
        tf4,
        f"field4d-t{t:g}",
        f"4-D field, time step t={t:g}",
    )
    r = Renderer(field, cut={"x": shape[3] // 2})
    frame(
        r,
        r.camera(azimuth=35, elevation=25),
        tf4,
        f"field4d-x{shape[3] // 2}",
        f"4-D field, cut x={shape[3] // 2} (t, z, y)",
    )
    # The field over its time steps, from one camera (`voxcast render --t 0:N -o x.gif`): each
    # step read and prepared, colours over the store's value range.
    t0 = time.perf_counter()
    gif = []
    for step in range(shape[0]):
        rs = Renderer(field, t=step)
        img = rs.render(
            rs.camera(azimuth=35, elevation=25), tf4, size=size, background=(0, 0, 0, 1)
        )
        gif.append(gif_frame(img))
    path = save_animation(gif, out / "render-field4d-evolve.gif", fps=6)
    rows.append(
        f"  {'4-D field over its ' + str(shape[0]) + ' time steps':<34} "
        f"{(time.perf_counter() - t0) * 1e3 / shape[0]:7.1f} ms a step (read, prepare, render) "
        f"→ {path.name}"
    )
    if frames:
        from .imaging import save_image as _save

        sheet = np.concatenate(frames, axis=1)
        rows.append(f"  contact sheet → {_save(sheet, out / 'render-contact-sheet.png').name}")
    return rows


def run_demo(out: Path, *, quick: bool = False) -> int:
    """Runs the demo into ``out``; returns an exit code."""
    out.mkdir(parents=True, exist_ok=True)
    stores_dir = out / "stores"
    shutil.rmtree(stores_dir, ignore_errors=True)
    stores_dir.mkdir()
    rows: list[str] = []
    print("voxcast demo: building stores")
    try:
        brain = datasets.mri_brain()
    except FileNotFoundError as exc:
        print(f"  (MRI brain skipped: {exc})")
        brain = None
    if brain is not None:
        src: object = brain
        if quick:
            src = np.ascontiguousarray(brain.read()[::2, ::2, ::2])
        comp, _ = _build(
            src, stores_dir / "brain-component.zarr", "component", "MRI brain, component k=2"
        )
        zord, _ = _build(src, stores_dir / "brain-zorder.zarr", "zorder", "MRI brain, zorder")
        brain.close()
        _slice_table("brain", comp, out, zord, rows)
    shape = (8, 32, 32, 32) if quick else (20, 64, 64, 64)
    field = datasets.time_varying(shape, seed=0)
    tv, _ = _build(
        field,
        stores_dir / "field4d-component.zarr",
        "component",
        f"4-D field {'×'.join(map(str, shape))}",
    )
    _slice_table("field4d", tv, out, None, rows)
    # Isosurfaces of hyperplane cuts of the 4-D field, through the IA-2^n tree index of a
    # bricks store (temporal regions from the entropy analysis), against reading the whole cut.
    t0 = time.perf_counter()
    bricks = convert(
        field,
        stores_dir / "field4d-bricks.zarr",
        layout="bricks",
        index="ia",
        leaf=8 if quick else 16,
        overwrite=True,
        progress=False,
    )
    ix = bricks.index("ia")
    print(
        f"  built {'4-D field, bricks + IA index':<28} {format_bytes(bricks.nbytes):>10} in "
        f"{time.perf_counter() - t0:6.2f} s  → {bricks.path} (index {format_bytes(ix.size_bytes)}, "
        f"{len(ix.regions)} temporal regions, leaves "
        + ", ".join("×".join(map(str, r["leaf"])) for r in ix.regions)
        + ")"
    )
    level = 0.5 * sum(tv.value_range or (0.0, 1.0))
    iso_rows = []
    cuts: tuple[dict[str, float], ...] = ({"t": (shape[0] - 1) / 2}, {"y": shape[2] // 2})
    for cut in cuts:
        ((name, at),) = cut.items()
        bricks.clear_cache()
        t0 = time.perf_counter()
        mesh = bricks.isosurface(level, cut=cut)
        secs = time.perf_counter() - t0
        q = bricks.last_query or {}
        tv.clear_cache()
        t0 = time.perf_counter()
        scan = tv.isosurface(level, cut=cut, index=None)
        scan_secs = time.perf_counter() - t0
        path = out / f"field4d-iso-{name}{at:g}.glb"
        mesh.save(path)
        png = save_mesh_preview(mesh.vertices, mesh.faces, out / f"field4d-iso-{name}{at:g}.png")
        iso_rows.append(
            f"  cut {name}={at:g}: {mesh.num_faces} triangles in {1e3 * secs:.1f} ms via the index "
            f"({q.get('active_leaves', 0)} active leaves, {format_bytes(int(q.get('bytes_read', 0)))} "
            f"read) vs {1e3 * scan_secs:.1f} ms reading the whole cut ({scan.num_faces} triangles)"
            f" → {path}, {png.name}"
        )
    # A quick look at half resolution: every other sample, one of the component store's
    # components, against the full-resolution surface of the same store.
    half_row = None
    if brain is not None:
        looks = []
        for res in ("full", "half"):
            comp.clear_cache()
            t0 = time.perf_counter()
            m = comp.isosurface(70.0, resolution=res)
            looks.append((m, time.perf_counter() - t0))
        (full_mesh, full_secs), (half_mesh, half_secs) = looks
        half_row = (
            f"  MRI brain at level 70, whole volume: {full_mesh.num_faces} triangles in "
            f"{1e3 * full_secs:.0f} ms at full resolution, {half_mesh.num_faces} in "
            f"{1e3 * half_secs:.0f} ms at half (one of the component store's eight components "
            f"read; area {half_mesh.area() / full_mesh.area():.3f} of the full one)"
        )
    render_rows = _render_section(out, comp if brain is not None else None, bricks, shape, quick)
    print()
    print(
        "slices (block cache cleared before each read; median of 3; O_DIRECT reads where possible)"
    )
    print(
        f"{'store':<8} {'slice':<7} {'res':<5} {'shape':>13} {'ms':>8} {'read':>10} {'reqs':>6} "
        f"{'effect.':>6} {'contig.':>8} {'vs zorder':>8}"
    )
    for r in rows:
        print(r)
    print()
    print(
        f"isosurfaces (welded; the 4-D field's cuts at level {level:.3g}, watertight, as glTF "
        "binary + PNG preview):"
    )
    for r in iso_rows:
        print(r)
    if half_row is not None:
        print(half_row)
    print()
    print("volume rendering (ray casting: stage-1 segment lists streamed into stage-2 sampling):")
    for r in render_rows:
        print(r)
    print()
    print(
        f"PNGs and a GIF in {out}/ ; stores in {stores_dir}/ (try: voxcast info "
        f"{stores_dir}/field4d-component.zarr)"
    )
    return 0
