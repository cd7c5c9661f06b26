//! The portable kernel: one ray at a time. It defines the semantics the SIMD kernels reproduce,
//! shading included.

use super::{KernelCtx, PixelRay, TileCounters};
use crate::paged_volume::{PagedVolume, SampleKind, BRICK, BRICK_EDGE, BRICK_SAMPLES};
use crate::segment_lists::{leaf_hash, LeafHash, TileWork};
use crate::volume::{Samples, Volume, ABSENT};

/// NaN: the absent sample of a cell with an [`ABSENT`] corner (volumes that mark them).
#[inline(always)]
fn absent_corner(g: impl Fn(usize) -> u16, sy: usize, sz: usize) -> bool {
    [0, 1, sy, sy + 1, sz, sz + 1, sz + sy, sz + sy + 1]
        .iter()
        .any(|&o| g(o) == ABSENT)
}

#[inline(always)]
fn trilinear<T: Copy + Into<f32> + Into<u16>>(volume: &Volume, v: &[T], p: [f32; 3]) -> f32 {
    let dims = volume.dims;
    let mut i = [0usize; 3];
    let mut f = [0f32; 3];
    for a in 0..3 {
        let c = p[a].clamp(0.0, (dims[a] - 1) as f32);
        let fl = (c as usize).min(dims[a] - 2);
        i[a] = fl;
        f[a] = c - fl as f32;
    }
    let b = volume.cell_base(i);
    if volume.absent && absent_corner(|o| v[b + o].into(), volume.row_y(), volume.row_z()) {
        return f32::NAN;
    }
    blend(|o| v[b + o].into(), f, volume.row_y(), volume.row_z())
}

/// The trilinear blend of the 8 samples at offsets {0, 1} + {0, sy} + {0, sz} from a cell's
/// first sample (`g(offset)`), in the order every kernel rounds it: each lerp
/// `a + f · (b − a)` is one fused multiply-add ([`lerp`]).
#[inline(always)]
fn blend(g: impl Fn(usize) -> f32, f: [f32; 3], sy: usize, sz: usize) -> f32 {
    let x00 = lerp(g(0), g(1), f[0]);
    let x10 = lerp(g(sy), g(sy + 1), f[0]);
    let x01 = lerp(g(sz), g(sz + 1), f[0]);
    let x11 = lerp(g(sz + sy), g(sz + sy + 1), f[0]);
    let y0 = lerp(x00, x10, f[1]);
    let y1 = lerp(x01, x11, f[1]);
    lerp(y0, y1, f[2])
}

/// `a + f · (b − a)` with the product and sum fused (one rounding), as the SIMD kernels'
/// `fmadd` computes it: FMA saves 2–6 % of an AVX2 frame on Zen 3 (docs/design), and with it
/// in every kernel their frames still agree bit for bit.
#[inline(always)]
pub(crate) fn lerp(a: f32, b: f32, f: f32) -> f32 {
    f.mul_add(b - a, a)
}

#[inline]
fn leaf_of(ctx: &KernelCtx<'_>, p: [f32; 3]) -> ([u32; 3], u32) {
    let dims = ctx.volume.dims;
    let mut c = [0u32; 3];
    for a in 0..3 {
        let cell = (p[a].clamp(0.0, (dims[a] - 1) as f32) as u32).min(dims[a] as u32 - 2);
        c[a] = (cell >> ctx.leaf_shift).min(ctx.leaf_dims[a] - 1);
    }
    (
        c,
        c[0] + ctx.leaf_dims[0] * (c[1] + ctx.leaf_dims[1] * c[2]),
    )
}

/// First sample index after the ray leaves leaf `c` (at least `k + 1`).
#[inline]
fn k_after_leaf(ctx: &KernelCtx<'_>, ray: &PixelRay, c: [u32; 3], k: u32) -> u32 {
    let side = 1u32 << ctx.leaf_shift;
    let dims = ctx.volume.dims;
    let mut t_exit = f32::INFINITY;
    for a in 0..3 {
        let d = ray.dir[a];
        if d == 0.0 {
            continue;
        }
        let bound = if d > 0.0 {
            ((c[a] + 1) * side).min(dims[a] as u32 - 1) as f32
        } else {
            (c[a] * side) as f32
        };
        t_exit = t_exit.min((bound - ray.origin[a]) / d);
    }
    let step = ctx.step as f32;
    let next = (t_exit / step - 1e-3).ceil();
    if next.is_finite() && next > k as f32 {
        (next as u32).max(k + 1)
    } else {
        k + 1
    }
}

/// The gradient's component along an axis from the samples one voxel above (`hi`) and below
/// (`lo`) and the sample itself (`at`): a central difference, one-sided where one neighbour is
/// absent (NaN), 0 where both are. Every kernel computes it so (the SIMD ones lane by lane).
#[inline(always)]
fn gradient_component(hi: f32, lo: f32, at: f32, spacing: f32) -> f32 {
    match (hi.is_nan(), lo.is_nan()) {
        (false, false) => (hi - lo) / (2.0 * spacing),
        (true, false) => (at - lo) / spacing,
        (false, true) => (hi - at) / spacing,
        (true, true) => 0.0,
    }
}

#[inline(always)]
fn shade(
    ctx: &KernelCtx<'_>,
    v: &dyn Fn([f32; 3]) -> f32,
    p: [f32; 3],
    at: f32,
    ray: &PixelRay,
    color: [f32; 3],
) -> [f32; 3] {
    let Some(s) = ctx.shading else { return color };
    let sp = ctx.world_from_voxel.spacing;
    let mut g = [0f32; 3];
    for a in 0..3 {
        let mut p1 = p;
        let mut p0 = p;
        p1[a] += 1.0;
        p0[a] -= 1.0;
        g[a] = gradient_component(v(p1), v(p0), at, sp[a] as f32);
    }
    let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
    if n.is_nan() || n <= 1e-12 {
        return [
            color[0] * (s.ambient + s.diffuse),
            color[1] * (s.ambient + s.diffuse),
            color[2] * (s.ambient + s.diffuse),
        ];
    }
    let l = ray.dir_world;
    let ndl = ((g[0] * l[0] + g[1] * l[1] + g[2] * l[2]) / n).abs();
    let spec = s.specular * ndl.powf(s.shininess);
    let k = s.ambient + s.diffuse * ndl;
    [
        (color[0] * k + spec).min(1.0),
        (color[1] * k + spec).min(1.0),
        (color[2] * k + spec).min(1.0),
    ]
}

#[inline(always)]
fn render_with<S: Fn([f32; 3]) -> f32>(
    sample_at: &S,
    ctx: &KernelCtx<'_>,
    work: &TileWork,
    out: &mut [[f32; 4]],
) -> TileCounters {
    let table = ctx.table;
    let step = ctx.step as f32;
    let mut n = TileCounters::default();
    for py in work.y0..work.y0 + work.height {
        for px in work.x0..work.x0 + work.width {
            let ray = ctx.pixel_ray(px, py);
            n.rays += 1;
            let cell = work.cell_of(px, py);
            let ranges = &work.ranges
                [work.cell_offsets[cell] as usize..work.cell_offsets[cell + 1] as usize];
            let hash: Option<&LeafHash> = work.hashes.get(cell);
            let mut acc = [0f32; 4];
            let mut occupied_until = 0u32;
            'ray: for r in ranges {
                let k_end = r[1].min(ray.k_last);
                let mut k = r[0].max(ray.k_first);
                while k <= k_end {
                    let t = k as f32 * step;
                    let p = [
                        ray.origin[0] + t * ray.dir[0],
                        ray.origin[1] + t * ray.dir[1],
                        ray.origin[2] + t * ray.dir[2],
                    ];
                    if (hash.is_some() || ctx.leaf_bitmap.is_some()) && k >= occupied_until {
                        let (c, id) = leaf_of(ctx, p);
                        let occupied = match (hash, ctx.leaf_bitmap) {
                            (Some(h), _) => {
                                let key = leaf_hash(id);
                                h[(key >> 5) as usize] & (1 << (key & 31)) != 0
                            }
                            (None, Some(b)) => b[(id >> 6) as usize] & (1 << (id & 63)) != 0,
                            (None, None) => true,
                        };
                        let next = k_after_leaf(ctx, &ray, c, k);
                        if !occupied {
                            n.skipped_samples += u64::from(next.min(k_end + 1) - k);
                            k = next;
                            continue;
                        }
                        // Samples before `next` lie in this occupied leaf: no need to look again.
                        occupied_until = next;
                    }
                    n.samples += 1;
                    let s = sample_at(p);
                    if s.is_nan() {
                        // Absent: a cell with a missing corner adds nothing.
                        k += 1;
                        continue;
                    }
                    let e = table.entry(s);
                    let mut rgba = table.rgba[e];
                    if rgba[3] > 0.0 {
                        if ctx.shading.is_some() {
                            let [r, g, b, _] = table.color[e];
                            let c = shade(ctx, sample_at, p, s, &ray, [r, g, b]);
                            rgba = [c[0] * rgba[3], c[1] * rgba[3], c[2] * rgba[3], rgba[3]];
                        }
                        let w = 1.0 - acc[3];
                        // Fused, as in the SIMD kernels.
                        for (a, c) in acc.iter_mut().zip(rgba) {
                            *a = w.mul_add(c, *a);
                        }
                        if acc[3] >= ctx.termination {
                            n.terminated_rays += 1;
                            break 'ray;
                        }
                    }
                    k += 1;
                }
            }
            out[(py - work.y0) * work.width + (px - work.x0)] = acc;
        }
    }
    n
}

pub fn render_tile(ctx: &KernelCtx<'_>, work: &TileWork, out: &mut [[f32; 4]]) -> TileCounters {
    // `mul_add` is one instruction only where the code is compiled for FMA; elsewhere it is a
    // (correctly rounded, slower) libm call, which CPUs without FMA still get.
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has FMA.
        return unsafe { render_tile_fma(ctx, work, out) };
    }
    render_tile_any(ctx, work, out)
}

/// The tile with the sampler of its volume. A macro, not a function, so that the sampling
/// closures are written inside each entry point and compiled with its target features.
macro_rules! render_tile_body {
    ($ctx:expr, $work:expr, $out:expr) => {{
        let (ctx, work, out) = ($ctx, $work, $out);
        let dims = ctx.volume.dims;
        if let Some(pv) = ctx.paged {
            return render_with(&|p: [f32; 3]| paged_trilinear(pv, dims, p), ctx, work, out);
        }
        let vol = ctx.volume;
        match &vol.samples {
            Samples::U8(v) => render_with(&|p: [f32; 3]| trilinear(vol, v, p), ctx, work, out),
            Samples::U16(v) => render_with(&|p: [f32; 3]| trilinear(vol, v, p), ctx, work, out),
        }
    }};
}

/// [`render_tile_any`] compiled for FMA (the sampler and everything it calls inline).
///
/// # Safety
/// The CPU supports FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "fma")]
unsafe fn render_tile_fma(
    ctx: &KernelCtx<'_>,
    work: &TileWork,
    out: &mut [[f32; 4]],
) -> TileCounters {
    render_tile_body!(ctx, work, out)
}

fn render_tile_any(ctx: &KernelCtx<'_>, work: &TileWork, out: &mut [[f32; 4]]) -> TileCounters {
    render_tile_body!(ctx, work, out)
}

/// Trilinear sample from a paged volume's resident bricks. A sample whose brick is not resident
/// (which the tile's brick list rules out) reads as 0 and is counted, so the frame can fail
/// loudly instead of reading outside the pool.
#[inline(always)]
fn paged_trilinear(pv: &PagedVolume, dims: [usize; 3], p: [f32; 3]) -> f32 {
    let mut c = [0usize; 3];
    let mut f = [0f32; 3];
    for a in 0..3 {
        let v = p[a].clamp(0.0, (dims[a] - 1) as f32);
        let fl = (v as usize).min(dims[a] - 2);
        c[a] = fl;
        f[a] = v - fl as f32;
    }
    let bd = pv.brick_dims;
    let b = (c[0] / BRICK) + bd[0] * ((c[1] / BRICK) + bd[1] * (c[2] / BRICK));
    let slot = pv.slot_of(b);
    if slot == u32::MAX {
        pv.note_missing(1);
        return 0.0;
    }
    let l = [c[0] % BRICK, c[1] % BRICK, c[2] % BRICK];
    let base = slot as usize * BRICK_SAMPLES + l[0] + BRICK_EDGE * (l[1] + BRICK_EDGE * l[2]);
    let ptr = pv.pool_ptr();
    if pv.absent {
        let code = |o: usize| -> u16 {
            // SAFETY: as for `g` below (16-bit codes: `absent` is only set for them).
            unsafe { std::ptr::read_unaligned(ptr.add(2 * (base + o)) as *const u16) }
        };
        if absent_corner(code, BRICK_EDGE, BRICK_EDGE * BRICK_EDGE) {
            return f32::NAN;
        }
    }
    let g = |o: usize| -> f32 {
        // SAFETY: the brick is pinned by this tile (resident, not rewritten while pinned) and
        // base + o stays inside its slot (local indices ≤ BRICK along each axis).
        unsafe {
            match pv.kind {
                SampleKind::U8 => f32::from(*ptr.add(base + o)),
                SampleKind::U16 => f32::from(std::ptr::read_unaligned(
                    ptr.add(2 * (base + o)) as *const u16
                )),
            }
        }
    };
    blend(g, f, BRICK_EDGE, BRICK_EDGE * BRICK_EDGE)
}
