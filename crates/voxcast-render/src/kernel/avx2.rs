//! The AVX2 kernel: 8 rays of a tile at once, one per lane, each lane refilled with the tile's
//! next ray as soon as its ray finishes.
//!
//! Same design as [`super::avx512`] (see there) with 8 lanes, vector masks instead of mask
//! registers and a few emulated unsigned conversions. The arithmetic is the scalar kernel's,
//! operation for operation (fused multiply-adds exactly where it fuses them: the trilinear lerps
//! and the compositing), so images and counters agree with
//! [`super::scalar`] exactly; the tests check per-channel differences ≤ 1e-4 and equal counters.
//! Compositing adds `w * (c & visible)`, so lanes that take no sample, or a transparent one, add
//! `w * 0` and keep their value bit for bit.
//!
//! Shading and paged volumes as there. Dense volumes whose sample indices do not fit 32 bits,
//! shading coefficients outside what the vector `pow` covers, and CPUs without AVX2 + FMA go to
//! the scalar kernel (see [`render_tile_avx2`]).
//!
//! **Paged volumes** (`ctx.paged`) are read from the brick pool: a lane's brick id and its cell's
//! offset in the brick are vector arithmetic, the slots come from the page table
//! (`lanes::brick_slots`), and the four row reads start at `slot * BRICK_SAMPLES +
//! offset` with the brick's row strides; everything else is the dense path.

use core::arch::x86_64::*;

use super::lanes::{brick_slots, check, read_rows, Feeder, Lane, Refine, Totals};
use super::{scalar, KernelCtx, TileCounters};
use crate::paged_volume::{PagedVolume, SampleKind, BRICK_EDGE, BRICK_SAMPLES, BRICK_SHIFT};
use crate::segment_lists::{TileWork, HASH_BITS, HASH_MUL};
use crate::transfer_function::TABLE_LEN;
use crate::volume::{Samples, BRICK_CELLS, BRICK_CELLS_SHIFT};

/// Lanes per vector.
const W: usize = 8;

/// Whether this CPU runs the AVX2 kernel.
pub fn available() -> bool {
    is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
}

/// Renders one tile with AVX2, or with the scalar kernel when the CPU lacks AVX2 + FMA, when a
/// dense volume has 2^32 - 4 samples or more (32-bit sample indices), or when the shading
/// coefficients are not finite or the shininess is negative (see `lanes::check`).
pub fn render_tile_avx2(
    ctx: &KernelCtx<'_>,
    work: &TileWork,
    out: &mut [[f32; 4]],
) -> TileCounters {
    if !available() || check(ctx, true).is_err() {
        return scalar::render_tile(ctx, work, out);
    }
    if let Some(pv) = ctx.paged {
        let pool = pv.pool_ptr();
        // SAFETY: as below, for the brick pool: `check` established 32-bit pool sample indices
        // and the pool's padding; the tile's bricks are pinned (resident, not rewritten) while
        // it renders, and samples of other bricks are never read (`brick_slots`).
        return match (pv.kind, ctx.shading.is_some()) {
            (SampleKind::U8, false) => unsafe { render::<1, true, false>(ctx, work, out, pool) },
            (SampleKind::U16, false) => unsafe { render::<2, true, false>(ctx, work, out, pool) },
            (SampleKind::U8, true) => unsafe { render::<1, true, true>(ctx, work, out, pool) },
            (SampleKind::U16, true) => unsafe { render::<2, true, true>(ctx, work, out, pool) },
        };
    }
    let shading = ctx.shading.is_some();
    match &ctx.volume.samples {
        // SAFETY: the CPU has AVX2 and FMA (checked above), and `check` established what the
        // unchecked reads rely on: dims ≥ 2, a readable 32-bit word at every sample index
        // (`u8`: 3 bytes of padding, `u16`: 1 code), sample indices that fit `u32`, and
        // TABLE_LEN table entries.
        Samples::U8(v) if !shading => unsafe {
            render::<1, false, false>(ctx, work, out, v.as_ptr())
        },
        // SAFETY: as above.
        Samples::U8(v) => unsafe { render::<1, false, true>(ctx, work, out, v.as_ptr()) },
        // SAFETY: as above; the pointer is to `u16` codes, read 32 bits (two codes) at a time.
        Samples::U16(v) if !shading => unsafe {
            render::<2, false, false>(ctx, work, out, v.as_ptr().cast::<u8>())
        },
        // SAFETY: as above.
        Samples::U16(v) => unsafe {
            render::<2, false, true>(ctx, work, out, v.as_ptr().cast::<u8>())
        },
    }
}

/// Exact `u32 → f32` (round to nearest, like `as f32`): both 16-bit halves convert exactly and
/// the sum rounds once.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn u32_to_f32(v: __m256i) -> __m256 {
    let hi = _mm256_cvtepi32_ps(_mm256_srli_epi32::<16>(v));
    let lo = _mm256_cvtepi32_ps(_mm256_and_si256(v, _mm256_set1_epi32(0xFFFF)));
    _mm256_add_ps(_mm256_mul_ps(hi, _mm256_set1_ps(65536.0)), lo)
}

/// `x as u32` for x ≥ 0 (truncating, saturating at `u32::MAX`).
#[inline]
#[target_feature(enable = "avx2,fma")]
fn f32_to_u32_sat(x: __m256) -> __m256i {
    let two31 = _mm256_set1_ps(2_147_483_648.0);
    let small = _mm256_cvttps_epi32(x);
    let big = _mm256_xor_si256(
        _mm256_cvttps_epi32(_mm256_sub_ps(x, two31)),
        _mm256_set1_epi32(i32::MIN),
    );
    let is_big = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_GE_OQ>(x, two31));
    let sat = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_GE_OQ>(
        x,
        _mm256_set1_ps(4_294_967_296.0),
    ));
    _mm256_or_si256(_mm256_blendv_epi8(small, big, is_big), sat)
}

/// All-ones in the lanes whose bit is set.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn lanes_of(bits: u32) -> __m256i {
    let pow2 = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    _mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32(bits as i32), pow2), pow2)
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn bits_of(m: __m256i) -> u32 {
    _mm256_movemask_ps(_mm256_castsi256_ps(m)) as u32
}

/// `v` with lane `l` set to `x`.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn set_lane_i(v: __m256i, l: usize, x: u32) -> __m256i {
    _mm256_blendv_epi8(v, _mm256_set1_epi32(x as i32), lanes_of(1 << l))
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn set_lane_f(v: __m256, l: usize, x: f32) -> __m256 {
    _mm256_blendv_ps(v, _mm256_set1_ps(x), _mm256_castsi256_ps(lanes_of(1 << l)))
}

/// The table rows `rgba[e]` of all 8 lanes as (r, g, b, a) vectors: 8 loads of 16 bytes and a
/// 4×4 transpose per 128-bit half, cheaper than four 8-lane gathers.
///
/// # Safety
/// `rgba` points to at least `max(e) + 1` rows of 4 `f32`.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn lookup(rgba: *const f32, e: __m256i) -> [__m256; 4] {
    let mut idx = [0u32; W];
    // SAFETY: `idx` holds 8 u32; the rows read are in bounds by the caller's promise.
    unsafe {
        _mm256_storeu_si256(idx.as_mut_ptr().cast(), e);
        let mut row = [_mm_setzero_ps(); W];
        for (r, &i) in row.iter_mut().zip(&idx) {
            *r = _mm_loadu_ps(rgba.add(4 * i as usize));
        }
        // z[i] holds the rows of lanes i and 4 + i, so the transpose puts lane L's channel in L.
        let mut z = [_mm256_setzero_ps(); 4];
        for (i, zi) in z.iter_mut().enumerate() {
            *zi = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(row[i]), row[4 + i]);
        }
        let t0 = _mm256_castps_pd(_mm256_unpacklo_ps(z[0], z[1]));
        let t1 = _mm256_castps_pd(_mm256_unpackhi_ps(z[0], z[1]));
        let t2 = _mm256_castps_pd(_mm256_unpacklo_ps(z[2], z[3]));
        let t3 = _mm256_castps_pd(_mm256_unpackhi_ps(z[2], z[3]));
        [
            _mm256_castpd_ps(_mm256_unpacklo_pd(t0, t2)),
            _mm256_castpd_ps(_mm256_unpackhi_pd(t0, t2)),
            _mm256_castpd_ps(_mm256_unpacklo_pd(t1, t3)),
            _mm256_castpd_ps(_mm256_unpackhi_pd(t1, t3)),
        ]
    }
}

/// The 32-bit words at sample indices `base`, `base + sy`, `base + sz` and `base + sy + sz` of
/// all 8 lanes (each a sample and its +x neighbour, in the low bytes): the 8 trilinear corners,
/// with plain loads (faster than gathers on Zen 4, see `avx512`).
///
/// # Safety
/// For every lane, 4 bytes at `data + base * ES + {0, row_y, row_z, row_y + row_z}` are readable.
// `inline(always)` without `target_feature` (the two cannot be combined): only called from the
// kernel's AVX2 functions, and kept out of line its vectors would go through the stack.
#[inline(always)]
unsafe fn load_rows<const ES: i32>(
    data: *const u8,
    base: __m256i,
    row_y: usize,
    row_z: usize,
) -> [__m256i; 4] {
    let mut b = [0u32; W];
    // SAFETY: `b` and each row array hold 8 u32; the words read are readable by the caller's
    // promise.
    unsafe {
        _mm256_storeu_si256(b.as_mut_ptr().cast(), base);
        read_rows(data, &b, ES as usize, row_y, row_z)
            .map(|a| _mm256_loadu_si256(a.as_ptr().cast()))
    }
}

/// Cells (clamped to [0, n - 2] per axis) and fractions of voxel positions `p`, rounded as the
/// scalar kernel's `trilinear` rounds them.
///
/// # Safety
/// Only called from the kernel's AVX2 functions (`inline(always)` cannot be combined with
/// `target_feature`).
#[inline(always)]
unsafe fn cell_frac(c: &Consts<'_>, p: [__m256; 3]) -> ([__m256i; 3], [__m256; 3]) {
    // SAFETY: the caller runs with AVX2.
    unsafe {
        let mut cell = [c.zero_i; 3];
        let mut frac = [c.zero; 3];
        for a in 0..3 {
            // max first: a NaN position becomes 0, so indices stay in bounds whatever happens.
            let cl = _mm256_min_ps(_mm256_max_ps(p[a], c.zero), c.hi[a]);
            cell[a] = _mm256_min_epi32(_mm256_cvttps_epi32(cl), c.max_cell[a]);
            frac[a] = _mm256_sub_ps(cl, _mm256_cvtepi32_ps(cell[a]));
        }
        (cell, frac)
    }
}

/// Each lane's brick id (x fastest over bricks of 32 cells, `dims[0]` × `dims[1]` of them per
/// z layer) and its cell's offset in the brick (`rows`: the brick's y and z strides). The dense
/// volume and the brick pool share this brick shape.
///
/// # Safety
/// Only called from the kernel's AVX2 functions (see `load_rows`).
#[inline(always)]
unsafe fn brick_and_offset(
    cell: [__m256i; 3],
    cell_mask: __m256i,
    dims: [__m256i; 2],
    rows: [__m256i; 2],
) -> (__m256i, __m256i) {
    const _: () = assert!(BRICK_SHIFT == BRICK_CELLS_SHIFT);
    // SAFETY: the caller runs with AVX2.
    unsafe {
        let b = cell.map(|v| _mm256_srli_epi32::<{ BRICK_SHIFT as i32 }>(v));
        let id = _mm256_add_epi32(
            b[0],
            _mm256_mullo_epi32(
                dims[0],
                _mm256_add_epi32(b[1], _mm256_mullo_epi32(dims[1], b[2])),
            ),
        );
        let l = cell.map(|v| _mm256_and_si256(v, cell_mask));
        let local = _mm256_add_epi32(
            l[0],
            _mm256_add_epi32(
                _mm256_mullo_epi32(l[1], rows[0]),
                _mm256_mullo_epi32(l[2], rows[1]),
            ),
        );
        (id, local)
    }
}

/// The trilinear samples of `cell` + `frac` (from [`cell_frac`]), from the dense volume or the
/// brick pool. Paged lanes in `mask` (lane bits) whose brick is not resident read 0 and are
/// counted, as in the scalar kernel.
///
/// # Safety
/// Only called from the kernel's AVX2 functions, with `c` describing a volume [`check`] accepted.
#[inline(always)]
unsafe fn trilinear<const ES: i32, const PAGED: bool>(
    c: &Consts<'_>,
    bricks: &mut BrickCache,
    cell: [__m256i; 3],
    frac: [__m256; 3],
    mask: u32,
) -> __m256 {
    // SAFETY: the caller runs with AVX2 and FMA; the reads are in bounds as stated below.
    unsafe {
        // Dense volumes and the brick pool share the brick shape: each lane's brick and its
        // cell's offset in it.
        let (id, local) = brick_and_offset(cell, c.cell_mask, c.brick_dims, c.brick_rows);
        let (base, missing_v) = match (PAGED, c.paged) {
            // The cell's brick holds all 8 corners (bricks store their shared high faces): its
            // slot times BRICK_SAMPLES plus the cell's offset in the slot.
            (true, Some(pv)) => {
                // Rays cross a brick in 32 or more steps: look the slots up only when a lane
                // changed brick (the tile's bricks are pinned, so slots stay put within it).
                if _mm256_movemask_epi8(_mm256_cmpeq_epi32(id, bricks.ids)) != -1 {
                    let mut ids = [0u32; W];
                    _mm256_storeu_si256(ids.as_mut_ptr().cast(), id);
                    let slots = brick_slots(pv, &ids);
                    bricks.slots = _mm256_loadu_si256(slots.as_ptr().cast());
                    bricks.ids = id;
                }
                let slot = bricks.slots;
                let missing = _mm256_cmpeq_epi32(slot, _mm256_set1_epi32(-1));
                let base = _mm256_andnot_si256(
                    missing,
                    _mm256_add_epi32(_mm256_mullo_epi32(slot, c.brick_samples), local),
                );
                (base, missing)
            }
            // Dense volumes are brick-major too (`volume` module docs): the cell's brick times
            // the brick stride plus its offset in the brick.
            _ => (
                _mm256_add_epi32(_mm256_mullo_epi32(id, c.brick_stride), local),
                c.zero_i,
            ),
        };
        // Cells are clamped to [0, n - 2] per axis, so every row's x + 1 ≤ n - 1 and the 32-bit
        // word at each row start lies in the padded buffer (`check`); paged: the offset in the
        // slot is at most BRICK along each axis, inside the padded pool, and lanes of missing
        // bricks read sample index 0.
        let words = load_rows::<ES>(c.data, base, c.row_y, c.row_z);
        // Volumes that mark missing samples: a lane with an ABSENT corner (either 16-bit half
        // of any row word) samples NaN, as in the scalar kernel.
        let absent_v = if ES == 2 && c.absent {
            let ones = _mm256_set1_epi32(-1);
            let hit = words.iter().fold(c.zero_i, |h, &w| {
                _mm256_or_si256(h, _mm256_cmpeq_epi16(w, ones))
            });
            Some(_mm256_xor_si256(_mm256_cmpeq_epi32(hit, c.zero_i), ones))
        } else {
            None
        };
        let mut x = [c.zero; 4];
        for (xr, w) in x.iter_mut().zip(words) {
            let s0 = _mm256_cvtepi32_ps(_mm256_and_si256(w, c.low_mask));
            let s1 = if ES == 1 {
                _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srli_epi32::<8>(w), c.low_mask))
            } else {
                _mm256_cvtepi32_ps(_mm256_srli_epi32::<16>(w))
            };
            *xr = _mm256_fmadd_ps(frac[0], _mm256_sub_ps(s1, s0), s0);
        }
        let y0 = _mm256_fmadd_ps(frac[1], _mm256_sub_ps(x[1], x[0]), x[0]);
        let y1 = _mm256_fmadd_ps(frac[1], _mm256_sub_ps(x[3], x[2]), x[2]);
        let mut s = _mm256_fmadd_ps(frac[2], _mm256_sub_ps(y1, y0), y0);
        if let Some(a) = absent_v {
            s = _mm256_or_ps(s, _mm256_castsi256_ps(a));
        }
        if PAGED {
            let missing = mask & _mm256_movemask_ps(_mm256_castsi256_ps(missing_v)) as u32;
            if missing != 0 {
                s = _mm256_andnot_ps(_mm256_castsi256_ps(missing_v), s);
                if let Some(pv) = c.paged {
                    pv.note_missing(u64::from(missing.count_ones()));
                }
            }
        }
        s
    }
}

/// `x^y` for `x ≥ 0` and `y > 0` (lanes), as `exp2(y · log2 x)`: relative error about 1e-6,
/// exactly 0 at `x = 0`. `log2` from the exponent bits and a mantissa in [√½, √2) with the atanh
/// series; `exp2` by splitting off the nearest integer power (built in the exponent bits,
/// clamped to normal numbers: results below 2^-126 are not exact, but stay below 1e-37) and a
/// degree-6 polynomial.
///
/// # Safety
/// Only called from the kernel's AVX2 functions.
#[inline(always)]
unsafe fn pow_nonneg(x: __m256, y: __m256) -> __m256 {
    // SAFETY: the caller runs with AVX2 and FMA.
    unsafe {
        let one = _mm256_set1_ps(1.0);
        let bits = _mm256_castps_si256(x);
        let e1 = _mm256_cvtepi32_ps(_mm256_sub_epi32(
            _mm256_srli_epi32::<23>(bits),
            _mm256_set1_epi32(127),
        ));
        let m1 = _mm256_castsi256_ps(_mm256_or_si256(
            _mm256_and_si256(bits, _mm256_set1_epi32(0x007F_FFFF)),
            _mm256_set1_epi32(0x3F80_0000),
        ));
        let big = _mm256_cmp_ps::<_CMP_GT_OQ>(m1, _mm256_set1_ps(std::f32::consts::SQRT_2));
        let m = _mm256_blendv_ps(m1, _mm256_mul_ps(m1, _mm256_set1_ps(0.5)), big);
        let e = _mm256_add_ps(e1, _mm256_and_ps(big, one));
        // log2 m = (2 / ln 2) · atanh(s), s = (m - 1) / (m + 1), |s| ≤ 0.172.
        let s = _mm256_div_ps(_mm256_sub_ps(m, one), _mm256_add_ps(m, one));
        let s2 = _mm256_mul_ps(s, s);
        let mut q = _mm256_set1_ps(1.0 / 9.0);
        for c in [1.0 / 7.0, 1.0 / 5.0, 1.0 / 3.0, 1.0] {
            q = _mm256_fmadd_ps(q, s2, _mm256_set1_ps(c));
        }
        let log2m = _mm256_mul_ps(
            _mm256_mul_ps(s, q),
            _mm256_set1_ps(2.0 * std::f32::consts::LOG2_E),
        );
        let t = _mm256_mul_ps(y, _mm256_add_ps(e, log2m));
        let t = _mm256_min_ps(
            _mm256_max_ps(t, _mm256_set1_ps(-126.0)),
            _mm256_set1_ps(127.0),
        );
        let k = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
        let f = _mm256_mul_ps(_mm256_sub_ps(t, k), _mm256_set1_ps(std::f32::consts::LN_2));
        // e^f for |f| ≤ ln 2 / 2: Taylor to f^6 (relative error < 2e-7).
        let mut p = _mm256_set1_ps(1.0 / 720.0);
        for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(c));
        }
        let scale = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
            _mm256_cvtps_epi32(k),
            _mm256_set1_epi32(127),
        )));
        let zero = _mm256_setzero_ps();
        _mm256_blendv_ps(
            _mm256_mul_ps(p, scale),
            zero,
            _mm256_cmp_ps::<_CMP_EQ_OQ>(x, zero),
        )
    }
}

/// Blinn–Phong with the headlight for the lanes in `visible_v`, in the scalar kernel's `shade`
/// arithmetic (central differences of trilinear samples one voxel either side, a two-sided
/// `|n · l|`); returns the premultiplied (r, g, b, a) with the shaded colour.
///
/// # Safety
/// Only called from the kernel's AVX2 functions, with `c` describing a volume [`check`] accepted
/// and `e` valid entries of the colour table.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn shade<const ES: i32, const PAGED: bool>(
    c: &Consts<'_>,
    bricks: &mut BrickCache,
    sh: &ShadeConsts,
    p: [__m256; 3],
    at: __m256,
    l: [__m256; 3],
    e: __m256i,
    rgba: [__m256; 4],
    visible_v: __m256,
) -> [__m256; 4] {
    // SAFETY: the caller runs with AVX2 and FMA; the samples and the colour rows read are in
    // bounds by the caller's promise.
    unsafe {
        let visible = _mm256_movemask_ps(visible_v) as u32;
        let mut g = [c.zero; 3];
        for a in 0..3 {
            let mut hi = p;
            let mut lo = p;
            hi[a] = _mm256_add_ps(p[a], c.one);
            lo[a] = _mm256_sub_ps(p[a], c.one);
            let (ch, fh) = cell_frac(c, hi);
            let (cl, fl) = cell_frac(c, lo);
            let vh = trilinear::<ES, PAGED>(c, bricks, ch, fh, visible);
            let vl = trilinear::<ES, PAGED>(c, bricks, cl, fl, visible);
            g[a] = if ES == 2 && c.absent {
                // An absent neighbour (NaN): one-sided with the sample itself; both: 0 (the
                // scalar kernel's `gradient_component`).
                let nh = _mm256_cmp_ps::<_CMP_UNORD_Q>(vh, vh);
                let nl = _mm256_cmp_ps::<_CMP_UNORD_Q>(vl, vl);
                let vh = _mm256_blendv_ps(vh, at, nh);
                let vl = _mm256_blendv_ps(vl, at, nl);
                let den = _mm256_blendv_ps(sh.two_spacing[a], sh.spacing[a], _mm256_xor_ps(nh, nl));
                _mm256_div_ps(_mm256_sub_ps(vh, vl), den)
            } else {
                _mm256_div_ps(_mm256_sub_ps(vh, vl), sh.two_spacing[a])
            };
        }
        let norm = _mm256_sqrt_ps(_mm256_add_ps(
            _mm256_add_ps(_mm256_mul_ps(g[0], g[0]), _mm256_mul_ps(g[1], g[1])),
            _mm256_mul_ps(g[2], g[2]),
        ));
        // NaN or ≤ 1e-12: no direction, the colour times (ambient + diffuse).
        let flat = _mm256_cmp_ps::<_CMP_NGT_UQ>(norm, sh.tiny);
        let dot = _mm256_add_ps(
            _mm256_add_ps(_mm256_mul_ps(g[0], l[0]), _mm256_mul_ps(g[1], l[1])),
            _mm256_mul_ps(g[2], l[2]),
        );
        let ndl = _mm256_andnot_ps(_mm256_set1_ps(-0.0), _mm256_div_ps(dot, norm));
        let pw = if sh.shininess_zero {
            c.one
        } else {
            pow_nonneg(ndl, sh.shininess)
        };
        let spec = _mm256_mul_ps(sh.specular, pw);
        let k = _mm256_add_ps(sh.ambient, _mm256_mul_ps(sh.diffuse, ndl));
        let color = lookup(sh.color, e);
        let mut out = rgba;
        for ch in 0..3 {
            // min(x, 1) returns 1 for a NaN x, like f32::min.
            let lit = _mm256_min_ps(_mm256_add_ps(_mm256_mul_ps(color[ch], k), spec), c.one);
            let col = _mm256_blendv_ps(lit, _mm256_mul_ps(color[ch], sh.flat), flat);
            out[ch] = _mm256_blendv_ps(rgba[ch], _mm256_mul_ps(col, rgba[3]), visible_v);
        }
        out
    }
}

/// The last brick ids looked up per lane and their pool slots (paged volumes; one per tile).
struct BrickCache {
    ids: __m256i,
    slots: __m256i,
}

/// Shading constants of a frame, in the scalar kernel's `f32` values.
struct ShadeConsts {
    ambient: __m256,
    diffuse: __m256,
    specular: __m256,
    shininess: __m256,
    /// ambient + diffuse (where the gradient vanishes).
    flat: __m256,
    /// 2 · spacing per axis: the central differences' denominators (one-sided ones: spacing).
    two_spacing: [__m256; 3],
    spacing: [__m256; 3],
    tiny: __m256,
    /// `x^0 = 1` for every x (powf's rule), which `exp2(0 · log2 0)` would get wrong.
    shininess_zero: bool,
    /// The table's unpremultiplied colours, 4 floats per entry.
    color: *const f32,
}

/// Constants of the step loop (one tile).
struct Consts<'a> {
    zero: __m256,
    zero_i: __m256i,
    one_i: __m256i,
    one: __m256,
    inf: __m256,
    step: __m256,
    hi: [__m256; 3],
    max_cell: [__m256i; 3],
    /// Bricks (the dense grid's, or the pool's when paged; the same shape): bricks along x and
    /// y, the in-brick cell mask, the in-brick y and z strides, and (dense) the brick stride.
    brick_dims: [__m256i; 2],
    cell_mask: __m256i,
    brick_rows: [__m256i; 2],
    brick_stride: __m256i,
    row_y: usize,
    row_z: usize,
    index_scale: __m256,
    /// `Table::index_bias`: entries round to nearest over the table's sample domain.
    index_bias: __m256,
    last_entry: __m256i,
    termination: __m256,
    /// The first table entry with a non-zero opacity (TABLE_LEN when there is none).
    first_visible: __m256i,
    low_mask: __m256i,
    shift: __m128i,
    leaf_max: [__m256i; 3],
    ld0: __m256i,
    ld1: __m256i,
    hash_mul: __m256i,
    bit_mask: __m256i,
    far_face: [__m256i; 3],
    eps: __m256,
    data: *const u8,
    /// The tile's hash tables, or the frame's leaf bitmap (`hashed` false: the key is the id).
    hash: *const u32,
    hashed: bool,
    rgba: *const f32,
    /// Paged volumes: the page table, brick-grid strides and the offsets within a slot.
    paged: Option<&'a PagedVolume>,
    brick_samples: __m256i,
    shade: Option<ShadeConsts>,
    /// 16-bit codes equal to ABSENT are missing samples (`Volume::absent`).
    absent: bool,
}

/// 8 lanes, one ray each; lane masks are kept as bits and as all-ones lanes.
struct Group {
    o: [__m256; 3],
    d: [__m256; 3],
    /// Current sample index and the current range's last one.
    k: __m256i,
    k_end: __m256i,
    acc: [__m256; 4],
    /// `cell * HASH_WORDS` of lanes in `refine`.
    hash_base: __m256i,
    /// Samples skipped by the ray so far.
    skipped: __m256i,
    bricks: BrickCache,
    /// Unit world direction of each lane's ray per axis (the headlight for shading): plain
    /// floats, so that refills stay three stores.
    l: [[f32; W]; 3],
    active: u32,
    refine: u32,
    active_v: __m256i,
    refine_v: __m256i,
    lanes: [Lane; W],
}

impl Group {
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn new() -> Self {
        Self {
            o: [_mm256_setzero_ps(); 3],
            d: [_mm256_setzero_ps(); 3],
            k: _mm256_setzero_si256(),
            k_end: _mm256_setzero_si256(),
            acc: [_mm256_setzero_ps(); 4],
            hash_base: _mm256_setzero_si256(),
            skipped: _mm256_setzero_si256(),
            l: [[0.0; W]; 3],
            // No brick has id u32::MAX, so the first paged sample looks its slots up.
            bricks: BrickCache {
                ids: _mm256_set1_epi32(-1),
                slots: _mm256_setzero_si256(),
            },
            active: 0,
            refine: 0,
            active_v: _mm256_setzero_si256(),
            refine_v: _mm256_setzero_si256(),
            lanes: [Lane::default(); W],
        }
    }

    /// Starts the feeder's next ray in lane `l` (accumulators must be zero there), or leaves the
    /// lane inactive. The vector masks are updated by the caller ([`Self::sync_masks`]).
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn refill(&mut self, l: usize, feeder: &mut Feeder<'_>, out: &mut [[f32; 4]]) {
        let m = 1u32 << l;
        // SAFETY: the CPU has AVX2 (caller's promise).
        match unsafe { feeder.next_ray(out) } {
            Some(r) => {
                for a in 0..3 {
                    self.o[a] = set_lane_f(self.o[a], l, r.origin[a]);
                    self.d[a] = set_lane_f(self.d[a], l, r.dir[a]);
                    self.l[a][l] = r.dir_world[a];
                }
                self.k = set_lane_i(self.k, l, r.k);
                self.k_end = set_lane_i(self.k_end, l, r.k_end);
                match r.hash_base {
                    Some(h) => {
                        self.hash_base = set_lane_i(self.hash_base, l, h);
                        self.refine |= m;
                    }
                    None => self.refine &= !m,
                }
                self.lanes[l] = r.lane;
                self.active |= m;
            }
            None => {
                self.active &= !m;
                self.refine &= !m;
            }
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn sync_masks(&mut self) {
        self.active_v = lanes_of(self.active);
        self.refine_v = lanes_of(self.refine);
    }

    /// One sample (or leaf jump) for every active lane; returns (lanes past their range's end,
    /// lanes that terminated).
    ///
    /// # Safety
    /// `c` describes a volume, table and tile work that [`check`] accepted.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn step<const ES: i32, const PAGED: bool, const SHADE: bool>(
        &mut self,
        c: &Consts<'_>,
        n: &mut Totals,
    ) -> (u32, u32) {
        // Sample positions: p = origin + (k * step) * dir, as the scalar kernel rounds them.
        let kf = u32_to_f32(self.k);
        let t = _mm256_mul_ps(kf, c.step);
        let p = [0, 1, 2].map(|a| _mm256_add_ps(self.o[a], _mm256_mul_ps(t, self.d[a])));
        // SAFETY: called from an AVX2 function.
        let (cell, frac) = unsafe { cell_frac(c, p) };

        let mut take = self.active;
        let mut take_v = self.active_v;
        if self.active & self.refine != 0 {
            let look_v = _mm256_and_si256(self.active_v, self.refine_v);
            let mut leaf = [c.zero_i; 3];
            for a in 0..3 {
                leaf[a] = _mm256_min_epu32(_mm256_srl_epi32(cell[a], c.shift), c.leaf_max[a]);
            }
            let id = _mm256_add_epi32(
                leaf[0],
                _mm256_mullo_epi32(
                    c.ld0,
                    _mm256_add_epi32(leaf[1], _mm256_mullo_epi32(c.ld1, leaf[2])),
                ),
            );
            let key = if c.hashed {
                _mm256_srli_epi32::<{ 32 - HASH_BITS as i32 }>(_mm256_mullo_epi32(id, c.hash_mul))
            } else {
                id
            };
            // With the leaf bitmap: hash_base = 0 and id < leaves, inside its words.
            let word_index = _mm256_add_epi32(self.hash_base, _mm256_srli_epi32::<5>(key));
            // SAFETY: lanes in `look_v` have hash_base = cell * HASH_WORDS for a cell with a
            // table and key >> 5 < HASH_WORDS, so every gathered word lies in `work.hashes`;
            // masked-off lanes read nothing.
            let words = unsafe {
                _mm256_mask_i32gather_epi32::<4>(c.zero_i, c.hash.cast(), word_index, look_v)
            };
            let probe = _mm256_sllv_epi32(c.one_i, _mm256_and_si256(key, c.bit_mask));
            let empty_v = _mm256_and_si256(
                look_v,
                _mm256_cmpeq_epi32(_mm256_and_si256(words, probe), c.zero_i),
            );
            let empty = bits_of(empty_v);
            if empty != 0 {
                // k_after_leaf: the first sample index after the ray leaves the leaf.
                let mut t_exit = c.inf;
                for (a, &lf) in leaf.iter().enumerate() {
                    let up = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_GT_OQ>(self.d[a], c.zero));
                    let flat = _mm256_cmp_ps::<_CMP_EQ_OQ>(self.d[a], c.zero);
                    let lo_face = _mm256_sll_epi32(lf, c.shift);
                    let hi_face = _mm256_min_epu32(
                        _mm256_sll_epi32(_mm256_add_epi32(lf, c.one_i), c.shift),
                        c.far_face[a],
                    );
                    let bound = u32_to_f32(_mm256_blendv_epi8(lo_face, hi_face, up));
                    let ta = _mm256_div_ps(_mm256_sub_ps(bound, self.o[a]), self.d[a]);
                    t_exit = _mm256_min_ps(t_exit, _mm256_blendv_ps(ta, c.inf, flat));
                }
                let next = _mm256_ceil_ps(_mm256_sub_ps(_mm256_div_ps(t_exit, c.step), c.eps));
                let ahead = _mm256_castps_si256(_mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_GT_OQ>(next, kf),
                    _mm256_cmp_ps::<_CMP_LT_OQ>(next, c.inf),
                ));
                let k1 = _mm256_add_epi32(self.k, c.one_i);
                let jump =
                    _mm256_blendv_epi8(k1, _mm256_max_epu32(f32_to_u32_sat(next), k1), ahead);
                let counted = _mm256_sub_epi32(
                    _mm256_min_epu32(jump, _mm256_add_epi32(self.k_end, c.one_i)),
                    self.k,
                );
                self.skipped = _mm256_add_epi32(self.skipped, _mm256_and_si256(counted, empty_v));
                self.k = _mm256_blendv_epi8(self.k, jump, empty_v);
                take &= !empty;
                take_v = _mm256_andnot_si256(empty_v, take_v);
            }
        }

        let mut term = 0u32;
        if take != 0 {
            n.samples += u64::from(take.count_ones());
            // SAFETY: `check` accepted the volume (see `trilinear`).
            let s = unsafe { trilinear::<ES, PAGED>(c, &mut self.bricks, cell, frac, take) };
            // Absent samples (NaN) add nothing; they still count as taken.
            let show_v = if ES == 2 && c.absent {
                _mm256_and_si256(
                    take_v,
                    _mm256_castps_si256(_mm256_cmp_ps::<_CMP_ORD_Q>(s, s)),
                )
            } else {
                take_v
            };
            // Table entry; the unsigned min also maps a NaN's 0x8000_0000 into range.
            let e = _mm256_min_epu32(
                _mm256_cvttps_epi32(_mm256_add_ps(_mm256_mul_ps(s, c.index_scale), c.index_bias)),
                c.last_entry,
            );
            // Lanes below the first visible entry add nothing: when no lane can, skip the
            // table rows and the compositing.
            let may_show = _mm256_and_si256(
                _mm256_cmpeq_epi32(_mm256_max_epu32(e, c.first_visible), e),
                show_v,
            );
            if _mm256_movemask_ps(_mm256_castsi256_ps(may_show)) != 0 {
                // SAFETY: every lane's e ≤ TABLE_LEN - 1 and the table has TABLE_LEN entries.
                let mut rgba = unsafe { lookup(c.rgba, e) };
                let visible_v = _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_GT_OQ>(rgba[3], c.zero),
                    _mm256_castsi256_ps(show_v),
                );
                let visible = _mm256_movemask_ps(visible_v) as u32;
                if SHADE && visible != 0 {
                    if let Some(sh) = &c.shade {
                        // SAFETY: as for the sample above; `e` is in range for the colour table too.
                        let l = self.l.map(|v| unsafe { _mm256_loadu_ps(v.as_ptr()) });
                        rgba = unsafe {
                            shade::<ES, PAGED>(c, &mut self.bricks, sh, p, s, l, e, rgba, visible_v)
                        };
                    }
                }
                // Lanes outside `visible` add w * 0 and stay as they are.
                let w = _mm256_sub_ps(c.one, self.acc[3]);
                for (a, v) in self.acc.iter_mut().zip(rgba) {
                    *a = _mm256_fmadd_ps(w, _mm256_and_ps(v, visible_v), *a);
                }
                term = visible
                    & _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(self.acc[3], c.termination))
                        as u32;
            }
            // take_v is -1 in the lanes that sampled.
            self.k = _mm256_sub_epi32(self.k, take_v);
        }
        let within = bits_of(_mm256_cmpeq_epi32(
            _mm256_max_epu32(self.k, self.k_end),
            self.k_end,
        ));
        let past = self.active & !term & !within;
        (past, term)
    }

    /// Moves lanes in `past` to their next range and finishes rays that are done (those in
    /// `term` and those out of ranges): writes their pixel, adds their counts, refills the lane.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn events(
        &mut self,
        past: u32,
        term: u32,
        ranges: &[[u32; 2]],
        feeder: &mut Feeder<'_>,
        out: &mut [[f32; 4]],
        n: &mut Totals,
    ) {
        let mut finish = term;
        let mut ev = past;
        while ev != 0 {
            let l = ev.trailing_zeros() as usize;
            ev &= ev - 1;
            match self.lanes[l].next_range(ranges) {
                Some((k0, k1)) => {
                    self.k = set_lane_i(self.k, l, k0);
                    self.k_end = set_lane_i(self.k_end, l, k1);
                }
                None => finish |= 1 << l,
            }
        }
        if finish == 0 {
            return;
        }
        n.terminated += u64::from(term.count_ones());
        let mut rgba = [[0f32; W]; 4];
        let mut skip = [0u32; W];
        // SAFETY: each destination is an array of W = 8 lanes of 4 bytes.
        unsafe {
            for (dst, v) in rgba.iter_mut().zip(self.acc) {
                _mm256_storeu_ps(dst.as_mut_ptr(), v);
            }
            _mm256_storeu_si256(skip.as_mut_ptr().cast(), self.skipped);
        }
        let keep = _mm256_xor_si256(lanes_of(finish), _mm256_set1_epi32(-1));
        for a in self.acc.iter_mut() {
            *a = _mm256_and_ps(*a, _mm256_castsi256_ps(keep));
        }
        self.skipped = _mm256_and_si256(self.skipped, keep);
        let mut f = finish;
        while f != 0 {
            let l = f.trailing_zeros() as usize;
            f &= f - 1;
            out[self.lanes[l].pixel] = [rgba[0][l], rgba[1][l], rgba[2][l], rgba[3][l]];
            n.skipped += u64::from(skip[l]);
            // SAFETY: the CPU has AVX2 (caller's promise).
            unsafe { self.refill(l, feeder, out) };
        }
        self.sync_masks();
    }
}

/// `ES` is the sample size in bytes (1: `u8`, 2: `u16`); `PAGED`: samples come from the brick
/// pool of `ctx.paged`.
///
/// # Safety
/// The CPU supports AVX2 and FMA, `data` points to the volume's samples (or the paged volume's
/// pool), and [`check`] accepted `ctx`.
#[target_feature(enable = "avx2,fma")]
unsafe fn render<const ES: i32, const PAGED: bool, const SHADE: bool>(
    ctx: &KernelCtx<'_>,
    work: &TileWork,
    out: &mut [[f32; 4]],
    data: *const u8,
) -> TileCounters {
    let dims = ctx.volume.dims;
    let table = ctx.table;
    let refine = Refine::of(ctx, work);
    // In-brick y and z strides, in samples: the pool's bricks, or the dense grid's (thinner
    // along an axis shorter than a brick).
    let brick_rows = if PAGED {
        [BRICK_EDGE, BRICK_EDGE * BRICK_EDGE]
    } else {
        [ctx.volume.row_y(), ctx.volume.row_z()]
    };
    let c = Consts {
        zero: _mm256_setzero_ps(),
        zero_i: _mm256_setzero_si256(),
        one_i: _mm256_set1_epi32(1),
        one: _mm256_set1_ps(1.0),
        inf: _mm256_set1_ps(f32::INFINITY),
        step: _mm256_set1_ps(ctx.step as f32),
        hi: dims.map(|n| _mm256_set1_ps((n - 1) as f32)),
        max_cell: dims.map(|n| _mm256_set1_epi32((n - 2) as i32)),
        brick_dims: {
            let bd = match ctx.paged.filter(|_| PAGED) {
                Some(pv) => pv.brick_dims,
                None => ctx.volume.brick_dims,
            };
            [0, 1].map(|a| _mm256_set1_epi32(bd[a] as i32))
        },
        cell_mask: _mm256_set1_epi32(BRICK_CELLS as i32 - 1),
        brick_rows: brick_rows.map(|r| _mm256_set1_epi32(r as i32)),
        brick_stride: _mm256_set1_epi32(ctx.volume.brick_stride as i32),
        row_y: brick_rows[0] * ES as usize,
        row_z: brick_rows[1] * ES as usize,
        index_scale: _mm256_set1_ps(table.index_scale),
        index_bias: _mm256_set1_ps(table.index_bias),
        last_entry: _mm256_set1_epi32((TABLE_LEN - 1) as i32),
        termination: _mm256_set1_ps(ctx.termination),
        first_visible: _mm256_set1_epi32(table.first_visible as i32),
        low_mask: _mm256_set1_epi32(if ES == 1 { 0xFF } else { 0xFFFF }),
        shift: _mm_cvtsi32_si128(ctx.leaf_shift as i32),
        leaf_max: ctx
            .leaf_dims
            .map(|n| _mm256_set1_epi32(n.wrapping_sub(1) as i32)),
        ld0: _mm256_set1_epi32(ctx.leaf_dims[0] as i32),
        ld1: _mm256_set1_epi32(ctx.leaf_dims[1] as i32),
        hash_mul: _mm256_set1_epi32(HASH_MUL as i32),
        bit_mask: _mm256_set1_epi32(31),
        far_face: dims.map(|n| _mm256_set1_epi32((n - 1) as i32)),
        eps: _mm256_set1_ps(1e-3),
        data,
        hash: refine.words(ctx, work),
        hashed: refine == Refine::Hashes,
        rgba: table.rgba.as_ptr().cast(),
        paged: ctx.paged.filter(|_| PAGED),
        brick_samples: _mm256_set1_epi32(BRICK_SAMPLES as i32),
        absent: ES == 2 && ctx.volume.absent,
        shade: ctx.shading.filter(|_| SHADE).map(|sh| {
            let sp = ctx.world_from_voxel.spacing;
            ShadeConsts {
                ambient: _mm256_set1_ps(sh.ambient),
                diffuse: _mm256_set1_ps(sh.diffuse),
                specular: _mm256_set1_ps(sh.specular),
                shininess: _mm256_set1_ps(sh.shininess),
                flat: _mm256_set1_ps(sh.ambient + sh.diffuse),
                two_spacing: sp.map(|s| _mm256_set1_ps(2.0 * s as f32)),
                spacing: sp.map(|s| _mm256_set1_ps(s as f32)),
                tiny: _mm256_set1_ps(1e-12),
                shininess_zero: sh.shininess == 0.0,
                color: table.color.as_ptr().cast(),
            }
        }),
    };
    let mut feeder = Feeder::new(ctx, work);
    let mut n = Totals::default();
    let mut g = Group::new();
    for l in 0..W {
        // SAFETY: the CPU has AVX2 (caller's promise).
        unsafe { g.refill(l, &mut feeder, out) };
    }
    g.sync_masks();
    while g.active != 0 {
        // SAFETY: `check` accepted the volume, table and work `c` describes.
        let (past, term) = unsafe { g.step::<ES, PAGED, SHADE>(&c, &mut n) };
        if past | term != 0 {
            // SAFETY: the CPU has AVX2 (caller's promise).
            unsafe { g.events(past, term, &work.ranges, &mut feeder, out, &mut n) };
        }
    }
    feeder.finish(&n)
}

#[cfg(test)]
mod tests {
    use super::super::lanes::test_support::{frames_match, special_views, sweep};

    #[test]
    fn avx2_matches_scalar() {
        if !super::available() {
            println!("skipped: this CPU lacks AVX2 + FMA");
            return;
        }
        sweep(super::render_tile_avx2, "avx2");
    }

    #[test]
    fn avx2_special_views_match_scalar() {
        if !super::available() {
            println!("skipped: this CPU lacks AVX2 + FMA");
            return;
        }
        special_views(super::render_tile_avx2);
    }

    #[test]
    fn avx2_frames_match_scalar() {
        if !super::available() {
            println!("skipped: this CPU lacks AVX2 + FMA");
            return;
        }
        frames_match(crate::kernel::KernelKind::Avx2);
    }
}
