//! The AVX-512 kernel: 16 rays of a tile at once, one per lane, each lane refilled with the
//! tile's next ray as soon as its ray finishes.
//!
//! Per step every active lane takes its next sample index `k` (lanes are independent: each has
//! its own origin, direction, `k` and current range end). The arithmetic is the scalar kernel's,
//! operation for operation (fused multiply-adds exactly where it fuses them: the trilinear lerps
//! and the compositing), so images and counters agree with
//! [`super::scalar`] exactly; the tests check per-channel differences ≤ 1e-4 and equal counters.
//!
//! * **Refining.** Lanes whose cell has a leaf table look the sample's leaf up with one masked
//!   16-lane gather into the tile's tables; lanes on a clear bit jump past the leaf
//!   (`k_after_leaf`, vectorised) and take no sample this step. A step whose lanes all jump reads
//!   no samples.
//! * **Trilinear.** A 32-bit read at sample index `i` returns samples `i` and `i + 1` (two `u16`
//!   or the low two bytes for `u8`; the buffer is padded for that), so the 8 corners take 4 reads
//!   per lane: rows (y, z), (y + 1, z), (y, z + 1), (y + 1, z + 1).
//! * **Table.** One 16-byte read of the entry's premultiplied (r, g, b, a) per lane and a 4×4
//!   transpose; lanes with opacity 0 or not sampling are masked out of the compositing.
//! * **Plain loads, not gathers,** for the samples and the table: on the Zen 4 this was tuned on,
//!   16-lane gathers cost about 9–12 ns each and the kernel ran 28 % slower with them (4 + 4
//!   gathers per step); the loads compile to `vpinsrd`/`vinserti128` sequences. (Intel cores with
//!   fast gathers may prefer gathers for the samples; not measured.)
//! * **Events.** Lanes whose range ran out or whose ray terminated are found with one compare;
//!   only they go through scalar bookkeeping (`kernel/lanes.rs`), and lane values are set with
//!   masked broadcasts. Pixel rays are set up four at a time (f64 AVX2, bit-identical to
//!   [`KernelCtx::pixel_ray`]).
//!
//! **Shading** (`ctx.shading`) adds the scalar kernel's Blinn–Phong for visible samples: six
//! more trilinear samples for the gradient and a vector `pow` for the specular term.
//!
//! Dense volumes whose sample indices do not fit 32 bits, shading coefficients outside what the
//! vector `pow` covers, and CPUs without AVX-512 go to the scalar kernel (see
//! [`render_tile_avx512`]).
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
const W: usize = 16;

/// Whether this CPU runs the AVX-512 kernel (its ray set-up uses AVX2, which every AVX-512 CPU
/// has).
pub fn available() -> bool {
    is_x86_feature_detected!("avx512f")
        && is_x86_feature_detected!("avx512bw")
        && is_x86_feature_detected!("avx2")
        && is_x86_feature_detected!("avx512vl")
        && is_x86_feature_detected!("avx512dq")
}

/// Renders one tile with AVX-512, or with the scalar kernel when the CPU lacks AVX-512, when a
/// dense volume has 2^32 - 4 samples or more (32-bit sample indices), or when the shading
/// coefficients are not finite or the shininess is negative (see `lanes::check`); volumes with
/// absent samples ([`crate::volume::ABSENT`]) go to the AVX2 kernel.
pub fn render_tile_avx512(
    ctx: &KernelCtx<'_>,
    work: &TileWork,
    out: &mut [[f32; 4]],
) -> TileCounters {
    // Volumes that mark absent samples take the AVX2 kernel (every AVX-512 CPU runs it): this
    // one has no absent-corner test.
    if ctx.volume.absent {
        return super::avx2::render_tile_avx2(ctx, work, out);
    }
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
        // SAFETY: the CPU has AVX-512 F/BW/VL/DQ and AVX2 (checked above), and `check`
        // established what the unchecked reads rely on: dims ≥ 2, a readable 32-bit word at
        // every sample index (`u8`: 3 bytes of padding, `u16`: 1 code), sample indices that fit
        // `u32`, and TABLE_LEN table entries.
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

/// The lane bit of lane `l`.
#[inline(always)]
fn bit(l: usize) -> __mmask16 {
    1 << l
}

/// The table rows `rgba[e]` of all 16 lanes as (r, g, b, a) vectors: 16 loads of 16 bytes and a
/// 4×4 transpose, much cheaper than four 16-lane gathers on CPUs with slow gathers (Zen 4).
///
/// # Safety
/// `rgba` points to at least `max(e) + 1` rows of 4 `f32`.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
unsafe fn lookup(rgba: *const f32, e: __m512i) -> [__m512; 4] {
    let mut idx = [0u32; W];
    // SAFETY: `idx` holds 16 u32; the rows read are in bounds by the caller's promise.
    unsafe {
        _mm512_storeu_epi32(idx.as_mut_ptr().cast(), e);
        let mut row = [_mm_setzero_ps(); W];
        for (r, &i) in row.iter_mut().zip(&idx) {
            *r = _mm_loadu_ps(rgba.add(4 * i as usize));
        }
        // z[i] holds rows of lanes i, 4 + i, 8 + i, 12 + i in its 128-bit chunks, so the
        // transpose below puts lane L's channel in lane L.
        let mut z = [_mm512_setzero_ps(); 4];
        for (i, zi) in z.iter_mut().enumerate() {
            let lo = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(row[i]), row[4 + i]);
            let hi = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(row[8 + i]), row[12 + i]);
            *zi = _mm512_insertf32x8::<1>(_mm512_castps256_ps512(lo), hi);
        }
        let t0 = _mm512_unpacklo_ps(z[0], z[1]);
        let t1 = _mm512_unpackhi_ps(z[0], z[1]);
        let t2 = _mm512_unpacklo_ps(z[2], z[3]);
        let t3 = _mm512_unpackhi_ps(z[2], z[3]);
        let (t0, t1, t2, t3) = (
            _mm512_castps_pd(t0),
            _mm512_castps_pd(t1),
            _mm512_castps_pd(t2),
            _mm512_castps_pd(t3),
        );
        [
            _mm512_castpd_ps(_mm512_unpacklo_pd(t0, t2)),
            _mm512_castpd_ps(_mm512_unpackhi_pd(t0, t2)),
            _mm512_castpd_ps(_mm512_unpacklo_pd(t1, t3)),
            _mm512_castpd_ps(_mm512_unpackhi_pd(t1, t3)),
        ]
    }
}

/// The 32-bit words at sample indices `base`, `base + sy`, `base + sz` and `base + sy + sz` of
/// all 16 lanes (each a sample and its +x neighbour, in the low bytes): the 8 trilinear corners.
/// Plain loads (see the module docs for why not gathers).
///
/// # Safety
/// For every lane, 4 bytes at `data + base * ES + {0, row_y, row_z, row_y + row_z}` are readable.
// `inline(always)` without `target_feature` (the two cannot be combined): it is only called
// from the kernel's AVX-512 functions, and out of line (LLVM's choice once `step` grew) its
// vectors went through the stack.
#[inline(always)]
unsafe fn load_rows<const ES: i32>(
    data: *const u8,
    base: __m512i,
    row_y: usize,
    row_z: usize,
) -> [__m512i; 4] {
    let mut b = [0u32; W];
    // SAFETY: `b` and each row array hold 16 u32; the words read are readable by the caller's
    // promise.
    unsafe {
        _mm512_storeu_epi32(b.as_mut_ptr().cast(), base);
        read_rows(data, &b, ES as usize, row_y, row_z)
            .map(|a| _mm512_loadu_epi32(a.as_ptr().cast()))
    }
}

/// Cells (clamped to [0, n - 2] per axis) and fractions of voxel positions `p`, rounded as the
/// scalar kernel's `trilinear` rounds them.
///
/// # Safety
/// Only called from the kernel's AVX-512 functions (`inline(always)` cannot be combined with
/// `target_feature`; see `load_rows`).
#[inline(always)]
unsafe fn cell_frac(c: &Consts<'_>, p: [__m512; 3]) -> ([__m512i; 3], [__m512; 3]) {
    // SAFETY: the caller runs with AVX-512 F.
    unsafe {
        let mut cell = [c.zero_i; 3];
        let mut frac = [c.zero; 3];
        for a in 0..3 {
            // max first: a NaN position becomes 0, so indices stay in bounds whatever happens.
            let cl = _mm512_min_ps(_mm512_max_ps(p[a], c.zero), c.hi[a]);
            cell[a] = _mm512_min_epi32(_mm512_cvttps_epi32(cl), c.max_cell[a]);
            frac[a] = _mm512_sub_ps(cl, _mm512_cvtepi32_ps(cell[a]));
        }
        (cell, frac)
    }
}

/// Each lane's brick id (x fastest over bricks of 32 cells, `dims[0]` × `dims[1]` of them per
/// z layer) and its cell's offset in the brick (`rows`: the brick's y and z strides). The dense
/// volume and the brick pool share this brick shape.
///
/// # Safety
/// Only called from the kernel's AVX512F functions (see `load_rows`).
#[inline(always)]
unsafe fn brick_and_offset(
    cell: [__m512i; 3],
    cell_mask: __m512i,
    dims: [__m512i; 2],
    rows: [__m512i; 2],
) -> (__m512i, __m512i) {
    const _: () = assert!(BRICK_SHIFT == BRICK_CELLS_SHIFT);
    // SAFETY: the caller runs with AVX512F.
    unsafe {
        let b = cell.map(|v| _mm512_srli_epi32::<BRICK_SHIFT>(v));
        let id = _mm512_add_epi32(
            b[0],
            _mm512_mullo_epi32(
                dims[0],
                _mm512_add_epi32(b[1], _mm512_mullo_epi32(dims[1], b[2])),
            ),
        );
        let l = cell.map(|v| _mm512_and_si512(v, cell_mask));
        let local = _mm512_add_epi32(
            l[0],
            _mm512_add_epi32(
                _mm512_mullo_epi32(l[1], rows[0]),
                _mm512_mullo_epi32(l[2], rows[1]),
            ),
        );
        (id, local)
    }
}

/// The trilinear samples of `cell` + `frac` (from [`cell_frac`]), from the dense volume or the
/// brick pool. Paged lanes in `mask` whose brick is not resident read 0 and are counted, as in
/// the scalar kernel.
///
/// # Safety
/// Only called from the kernel's AVX-512 functions, with `c` describing a volume [`check`]
/// accepted.
#[inline(always)]
unsafe fn trilinear<const ES: i32, const PAGED: bool>(
    c: &Consts<'_>,
    bricks: &mut BrickCache,
    cell: [__m512i; 3],
    frac: [__m512; 3],
    mask: __mmask16,
) -> __m512 {
    // SAFETY: the caller runs with AVX-512 F/BW/VL/DQ; the reads are in bounds as stated below.
    unsafe {
        // Dense volumes and the brick pool share the brick shape: each lane's brick and its
        // cell's offset in it.
        let (id, local) = brick_and_offset(cell, c.cell_mask, c.brick_dims, c.brick_rows);
        let (base, missing) = match (PAGED, c.paged) {
            // The cell's brick holds all 8 corners (bricks store their shared high faces): its
            // slot times BRICK_SAMPLES plus the cell's offset in the slot.
            (true, Some(pv)) => {
                // Rays cross a brick in 32 or more steps: look the slots up only when a lane
                // changed brick (the tile's bricks are pinned, so slots stay put within it).
                if _mm512_cmpneq_epi32_mask(id, bricks.ids) != 0 {
                    let mut ids = [0u32; W];
                    _mm512_storeu_epi32(ids.as_mut_ptr().cast(), id);
                    let slots = brick_slots(pv, &ids);
                    bricks.slots = _mm512_loadu_epi32(slots.as_ptr().cast());
                    bricks.ids = id;
                }
                let slot = bricks.slots;
                let missing = _mm512_cmpeq_epi32_mask(slot, _mm512_set1_epi32(-1));
                let base = _mm512_maskz_add_epi32(
                    !missing,
                    _mm512_mullo_epi32(slot, c.brick_samples),
                    local,
                );
                (base, missing)
            }
            // Dense volumes are brick-major too (`volume` module docs): the cell's brick times
            // the brick stride plus its offset in the brick.
            _ => (
                _mm512_add_epi32(_mm512_mullo_epi32(id, c.brick_stride), local),
                0,
            ),
        };
        // Cells are clamped to [0, n - 2] per axis, so every row's x + 1 ≤ n - 1 and the 32-bit
        // word at each row start lies in the padded buffer (`check`); paged: the offset in the
        // slot is at most BRICK along each axis, inside the padded pool, and lanes of missing
        // bricks read sample index 0.
        let words = load_rows::<ES>(c.data, base, c.row_y, c.row_z);
        let mut x = [c.zero; 4];
        for (xr, w) in x.iter_mut().zip(words) {
            let s0 = _mm512_cvtepi32_ps(_mm512_and_si512(w, c.low_mask));
            let s1 = if ES == 1 {
                _mm512_cvtepi32_ps(_mm512_and_si512(_mm512_srli_epi32::<8>(w), c.low_mask))
            } else {
                _mm512_cvtepi32_ps(_mm512_srli_epi32::<16>(w))
            };
            *xr = _mm512_fmadd_ps(frac[0], _mm512_sub_ps(s1, s0), s0);
        }
        let y0 = _mm512_fmadd_ps(frac[1], _mm512_sub_ps(x[1], x[0]), x[0]);
        let y1 = _mm512_fmadd_ps(frac[1], _mm512_sub_ps(x[3], x[2]), x[2]);
        let mut s = _mm512_fmadd_ps(frac[2], _mm512_sub_ps(y1, y0), y0);
        if PAGED && missing & mask != 0 {
            s = _mm512_mask_mov_ps(s, missing, c.zero);
            if let Some(pv) = c.paged {
                pv.note_missing(u64::from((missing & mask).count_ones()));
            }
        }
        s
    }
}

/// `x^y` for `x ≥ 0` and `y > 0` (lanes), as `exp2(y · log2 x)`: relative error about 1e-6,
/// exactly 0 at `x = 0`. `log2` from the exponent and a mantissa in [√½, √2) with the atanh
/// series; `exp2` by splitting off the nearest integer power (`scalef`) and a degree-6
/// polynomial.
///
/// # Safety
/// Only called from the kernel's AVX-512 functions.
#[inline(always)]
unsafe fn pow_nonneg(x: __m512, y: __m512) -> __m512 {
    // SAFETY: the caller runs with AVX-512 F.
    unsafe {
        let one = _mm512_set1_ps(1.0);
        let m1 = _mm512_getmant_ps::<_MM_MANT_NORM_1_2, _MM_MANT_SIGN_ZERO>(x);
        let e1 = _mm512_getexp_ps(x);
        let big = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(m1, _mm512_set1_ps(std::f32::consts::SQRT_2));
        let m = _mm512_mask_mul_ps(m1, big, m1, _mm512_set1_ps(0.5));
        let e = _mm512_mask_add_ps(e1, big, e1, one);
        // log2 m = (2 / ln 2) · atanh(s), s = (m - 1) / (m + 1), |s| ≤ 0.172.
        let s = _mm512_div_ps(_mm512_sub_ps(m, one), _mm512_add_ps(m, one));
        let s2 = _mm512_mul_ps(s, s);
        let mut q = _mm512_set1_ps(1.0 / 9.0);
        for c in [1.0 / 7.0, 1.0 / 5.0, 1.0 / 3.0, 1.0] {
            q = _mm512_fmadd_ps(q, s2, _mm512_set1_ps(c));
        }
        let log2m = _mm512_mul_ps(
            _mm512_mul_ps(s, q),
            _mm512_set1_ps(2.0 * std::f32::consts::LOG2_E),
        );
        // x = 0: e = -inf, so t = -inf and the clamp makes the result 0.
        let t = _mm512_mul_ps(y, _mm512_add_ps(e, log2m));
        let t = _mm512_min_ps(
            _mm512_max_ps(t, _mm512_set1_ps(-160.0)),
            _mm512_set1_ps(130.0),
        );
        let k = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
        let f = _mm512_mul_ps(_mm512_sub_ps(t, k), _mm512_set1_ps(std::f32::consts::LN_2));
        // e^f for |f| ≤ ln 2 / 2: Taylor to f^6 (relative error < 2e-7).
        let mut p = _mm512_set1_ps(1.0 / 720.0);
        for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(c));
        }
        _mm512_scalef_ps(p, k)
    }
}

/// Blinn–Phong with the headlight for the lanes in `visible`, in the scalar kernel's `shade`
/// arithmetic (central differences of trilinear samples one voxel either side, a two-sided
/// `|n · l|`); returns the premultiplied (r, g, b, a) with the shaded colour.
///
/// # Safety
/// Only called from the kernel's AVX-512 functions, with `c` describing a volume [`check`]
/// accepted and `e` valid entries of the colour table.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn shade<const ES: i32, const PAGED: bool>(
    c: &Consts<'_>,
    bricks: &mut BrickCache,
    sh: &ShadeConsts,
    p: [__m512; 3],
    l: [__m512; 3],
    e: __m512i,
    rgba: [__m512; 4],
    visible: __mmask16,
) -> [__m512; 4] {
    // SAFETY: the caller runs with AVX-512 F/BW/VL/DQ; the samples and the colour rows read are
    // in bounds by the caller's promise.
    unsafe {
        let mut g = [c.zero; 3];
        for a in 0..3 {
            let mut hi = p;
            let mut lo = p;
            hi[a] = _mm512_add_ps(p[a], c.one);
            lo[a] = _mm512_sub_ps(p[a], c.one);
            let (ch, fh) = cell_frac(c, hi);
            let (cl, fl) = cell_frac(c, lo);
            let vh = trilinear::<ES, PAGED>(c, bricks, ch, fh, visible);
            let vl = trilinear::<ES, PAGED>(c, bricks, cl, fl, visible);
            g[a] = _mm512_div_ps(_mm512_sub_ps(vh, vl), sh.two_spacing[a]);
        }
        let norm = _mm512_sqrt_ps(_mm512_add_ps(
            _mm512_add_ps(_mm512_mul_ps(g[0], g[0]), _mm512_mul_ps(g[1], g[1])),
            _mm512_mul_ps(g[2], g[2]),
        ));
        // NaN or ≤ 1e-12: no direction, the colour times (ambient + diffuse).
        let flat = _mm512_cmp_ps_mask::<_CMP_NGT_UQ>(norm, sh.tiny);
        let dot = _mm512_add_ps(
            _mm512_add_ps(_mm512_mul_ps(g[0], l[0]), _mm512_mul_ps(g[1], l[1])),
            _mm512_mul_ps(g[2], l[2]),
        );
        let ndl = _mm512_abs_ps(_mm512_div_ps(dot, norm));
        let pw = if sh.shininess_zero {
            c.one
        } else {
            pow_nonneg(ndl, sh.shininess)
        };
        let spec = _mm512_mul_ps(sh.specular, pw);
        let k = _mm512_add_ps(sh.ambient, _mm512_mul_ps(sh.diffuse, ndl));
        let color = lookup(sh.color, e);
        let mut out = rgba;
        for ch in 0..3 {
            // min(x, 1) returns 1 for a NaN x, like f32::min.
            let lit = _mm512_min_ps(_mm512_add_ps(_mm512_mul_ps(color[ch], k), spec), c.one);
            let col = _mm512_mask_mov_ps(lit, flat, _mm512_mul_ps(color[ch], sh.flat));
            out[ch] = _mm512_mask_mov_ps(rgba[ch], visible, _mm512_mul_ps(col, rgba[3]));
        }
        out
    }
}

/// The last brick ids looked up per lane and their pool slots (paged volumes; one per tile).
struct BrickCache {
    ids: __m512i,
    slots: __m512i,
}

/// Shading constants of a frame, in the scalar kernel's `f32` values.
struct ShadeConsts {
    ambient: __m512,
    diffuse: __m512,
    specular: __m512,
    shininess: __m512,
    /// ambient + diffuse (where the gradient vanishes).
    flat: __m512,
    /// 2 · spacing per axis: the central differences' denominators.
    two_spacing: [__m512; 3],
    tiny: __m512,
    /// `x^0 = 1` for every x (powf's rule), which `exp2(0 · log2 0)` would get wrong.
    shininess_zero: bool,
    /// The table's unpremultiplied colours, 4 floats per entry.
    color: *const f32,
}

/// Constants of the step loop (one tile).
struct Consts<'a> {
    zero: __m512,
    zero_i: __m512i,
    one_i: __m512i,
    one: __m512,
    inf: __m512,
    step: __m512,
    hi: [__m512; 3],
    max_cell: [__m512i; 3],
    /// Bricks (the dense grid's, or the pool's when paged; the same shape): bricks along x and
    /// y, the in-brick cell mask, the in-brick y and z strides, and (dense) the brick stride.
    brick_dims: [__m512i; 2],
    cell_mask: __m512i,
    brick_rows: [__m512i; 2],
    brick_stride: __m512i,
    row_y: usize,
    row_z: usize,
    index_scale: __m512,
    /// `Table::index_bias`: entries round to nearest over the table's sample domain.
    index_bias: __m512,
    last_entry: __m512i,
    termination: __m512,
    /// The first table entry with a non-zero opacity (TABLE_LEN when there is none).
    first_visible: __m512i,
    low_mask: __m512i,
    shift: __m128i,
    leaf_max: [__m512i; 3],
    ld0: __m512i,
    ld1: __m512i,
    hash_mul: __m512i,
    bit_mask: __m512i,
    far_face: [__m512i; 3],
    eps: __m512,
    data: *const u8,
    /// The tile's hash tables, or the frame's leaf bitmap (`hashed` false: the key is the id).
    hash: *const u32,
    hashed: bool,
    rgba: *const f32,
    /// Paged volumes: the page table, brick-grid strides and the offsets within a slot.
    paged: Option<&'a PagedVolume>,
    brick_samples: __m512i,
    shade: Option<ShadeConsts>,
}

/// 16 lanes, one ray each.
struct Group {
    o: [__m512; 3],
    d: [__m512; 3],
    /// Current sample index and the current range's last one.
    k: __m512i,
    k_end: __m512i,
    acc: [__m512; 4],
    /// `cell * HASH_WORDS` of lanes in `refine`.
    hash_base: __m512i,
    /// Samples skipped by the ray so far.
    skipped: __m512i,
    bricks: BrickCache,
    /// Unit world direction of each lane's ray per axis (the headlight for shading): plain
    /// floats, so that refills stay three stores.
    l: [[f32; W]; 3],
    active: __mmask16,
    refine: __mmask16,
    lanes: [Lane; W],
}

impl Group {
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
    fn new() -> Self {
        Self {
            o: [_mm512_setzero_ps(); 3],
            d: [_mm512_setzero_ps(); 3],
            k: _mm512_setzero_si512(),
            k_end: _mm512_setzero_si512(),
            acc: [_mm512_setzero_ps(); 4],
            hash_base: _mm512_setzero_si512(),
            skipped: _mm512_setzero_si512(),
            l: [[0.0; W]; 3],
            // No brick has id u32::MAX, so the first paged sample looks its slots up.
            bricks: BrickCache {
                ids: _mm512_set1_epi32(-1),
                slots: _mm512_setzero_si512(),
            },
            active: 0,
            refine: 0,
            lanes: [Lane::default(); W],
        }
    }

    /// Starts the feeder's next ray in lane `l` (accumulators must be zero there), or leaves the
    /// lane inactive.
    ///
    /// # Safety
    /// The CPU has AVX-512 F/BW/VL/DQ and AVX2.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
    unsafe fn refill(&mut self, l: usize, feeder: &mut Feeder<'_>, out: &mut [[f32; 4]]) {
        let m = bit(l);
        // SAFETY: the CPU has AVX2 (caller's promise).
        match unsafe { feeder.next_ray(out) } {
            Some(r) => {
                for a in 0..3 {
                    self.o[a] = _mm512_mask_mov_ps(self.o[a], m, _mm512_set1_ps(r.origin[a]));
                    self.d[a] = _mm512_mask_mov_ps(self.d[a], m, _mm512_set1_ps(r.dir[a]));
                    self.l[a][l] = r.dir_world[a];
                }
                self.k = _mm512_mask_mov_epi32(self.k, m, _mm512_set1_epi32(r.k as i32));
                self.k_end =
                    _mm512_mask_mov_epi32(self.k_end, m, _mm512_set1_epi32(r.k_end as i32));
                match r.hash_base {
                    Some(h) => {
                        self.hash_base =
                            _mm512_mask_mov_epi32(self.hash_base, m, _mm512_set1_epi32(h as i32));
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

    /// One sample (or leaf jump) for every active lane; returns (lanes past their range's end,
    /// lanes that terminated).
    ///
    /// # Safety
    /// `c` describes a volume, table and tile work that [`check`] accepted.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
    unsafe fn step<const ES: i32, const PAGED: bool, const SHADE: bool>(
        &mut self,
        c: &Consts<'_>,
        n: &mut Totals,
    ) -> (__mmask16, __mmask16) {
        let active = self.active;
        // Sample positions: p = origin + (k * step) * dir, as the scalar kernel rounds them.
        let kf = _mm512_cvtepu32_ps(self.k);
        let t = _mm512_mul_ps(kf, c.step);
        let p = [0, 1, 2].map(|a| _mm512_add_ps(self.o[a], _mm512_mul_ps(t, self.d[a])));
        // SAFETY: called from an AVX-512 function.
        let (cell, frac) = unsafe { cell_frac(c, p) };

        let mut take = active;
        let look = active & self.refine;
        if look != 0 {
            let mut leaf = [c.zero_i; 3];
            for a in 0..3 {
                leaf[a] = _mm512_min_epu32(_mm512_srl_epi32(cell[a], c.shift), c.leaf_max[a]);
            }
            let id = _mm512_add_epi32(
                leaf[0],
                _mm512_mullo_epi32(
                    c.ld0,
                    _mm512_add_epi32(leaf[1], _mm512_mullo_epi32(c.ld1, leaf[2])),
                ),
            );
            let key = if c.hashed {
                _mm512_srli_epi32::<{ 32 - HASH_BITS }>(_mm512_mullo_epi32(id, c.hash_mul))
            } else {
                id
            };
            let word_index = _mm512_add_epi32(self.hash_base, _mm512_srli_epi32::<5>(key));
            // SAFETY: lanes in `look` have hash_base = cell * HASH_WORDS for a cell with a table
            // and key >> 5 < HASH_WORDS, so every gathered word lies in `work.hashes`; with the
            // leaf bitmap, hash_base = 0 and id < leaves, inside its ceil(leaves / 32) words.
            let words = unsafe {
                _mm512_mask_i32gather_epi32::<4>(c.zero_i, look, word_index, c.hash.cast())
            };
            let probe = _mm512_sllv_epi32(c.one_i, _mm512_and_si512(key, c.bit_mask));
            let empty = _mm512_mask_testn_epi32_mask(look, words, probe);
            if empty != 0 {
                // k_after_leaf: the first sample index after the ray leaves the leaf.
                let mut t_exit = c.inf;
                for (a, &lf) in leaf.iter().enumerate() {
                    let up = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(self.d[a], c.zero);
                    let flat = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(self.d[a], c.zero);
                    let lo_face = _mm512_sll_epi32(lf, c.shift);
                    let hi_face = _mm512_min_epu32(
                        _mm512_sll_epi32(_mm512_add_epi32(lf, c.one_i), c.shift),
                        c.far_face[a],
                    );
                    let bound = _mm512_cvtepu32_ps(_mm512_mask_mov_epi32(lo_face, up, hi_face));
                    let ta = _mm512_div_ps(_mm512_sub_ps(bound, self.o[a]), self.d[a]);
                    t_exit = _mm512_min_ps(t_exit, _mm512_mask_mov_ps(ta, flat, c.inf));
                }
                let next = _mm512_roundscale_ps::<{ _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC }>(
                    _mm512_sub_ps(_mm512_div_ps(t_exit, c.step), c.eps),
                );
                let ahead = _mm512_mask_cmp_ps_mask::<_CMP_LT_OQ>(
                    _mm512_cmp_ps_mask::<_CMP_GT_OQ>(next, kf),
                    next,
                    c.inf,
                );
                let k1 = _mm512_add_epi32(self.k, c.one_i);
                // Out-of-range conversions give u32::MAX, like Rust's saturating `as u32`.
                let jump = _mm512_mask_max_epu32(k1, ahead, _mm512_cvttps_epu32(next), k1);
                let counted = _mm512_sub_epi32(
                    _mm512_min_epu32(jump, _mm512_add_epi32(self.k_end, c.one_i)),
                    self.k,
                );
                self.skipped = _mm512_mask_add_epi32(self.skipped, empty, self.skipped, counted);
                self.k = _mm512_mask_mov_epi32(self.k, empty, jump);
                take &= !empty;
            }
        }

        let mut term: __mmask16 = 0;
        if take != 0 {
            n.samples += u64::from(take.count_ones());
            // SAFETY: `check` accepted the volume (see `trilinear`).
            let s = unsafe { trilinear::<ES, PAGED>(c, &mut self.bricks, cell, frac, take) };
            // Table entry; the unsigned min also maps a (never expected) NaN's 0x8000_0000 into
            // range.
            let e = _mm512_min_epu32(
                _mm512_cvttps_epi32(_mm512_add_ps(_mm512_mul_ps(s, c.index_scale), c.index_bias)),
                c.last_entry,
            );
            // Lanes below the first visible entry add nothing: when no lane can, skip the
            // table rows and the compositing.
            if _mm512_mask_cmpge_epu32_mask(take, e, c.first_visible) == 0 {
                self.k = _mm512_mask_add_epi32(self.k, take, self.k, c.one_i);
                let past = _mm512_mask_cmpgt_epu32_mask(active, self.k, self.k_end);
                return (past, 0);
            }
            // SAFETY: every lane's e ≤ TABLE_LEN - 1 and the table has TABLE_LEN entries.
            let mut rgba = unsafe { lookup(c.rgba, e) };
            let visible = _mm512_mask_cmp_ps_mask::<_CMP_GT_OQ>(take, rgba[3], c.zero);
            if SHADE && visible != 0 {
                if let Some(sh) = &c.shade {
                    // SAFETY: as for the sample above; `e` is in range for the colour table too.
                    let l = self.l.map(|v| unsafe { _mm512_loadu_ps(v.as_ptr()) });
                    rgba = unsafe {
                        shade::<ES, PAGED>(c, &mut self.bricks, sh, p, l, e, rgba, visible)
                    };
                }
            }
            let w = _mm512_sub_ps(c.one, self.acc[3]);
            for (a, v) in self.acc.iter_mut().zip(rgba) {
                *a = _mm512_mask3_fmadd_ps(w, v, *a, visible);
            }
            term = _mm512_mask_cmp_ps_mask::<_CMP_GE_OQ>(visible, self.acc[3], c.termination);
            self.k = _mm512_mask_add_epi32(self.k, take, self.k, c.one_i);
        }
        let past = _mm512_mask_cmpgt_epu32_mask(active & !term, self.k, self.k_end);
        (past, term)
    }

    /// Moves lanes in `past` to their next range and finishes rays that are done (those in
    /// `term` and those out of ranges): writes their pixel, adds their counts, refills the lane.
    ///
    /// # Safety
    /// The CPU has AVX-512 F/BW/VL/DQ and AVX2.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
    unsafe fn events(
        &mut self,
        past: __mmask16,
        term: __mmask16,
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
                    self.k = _mm512_mask_mov_epi32(self.k, bit(l), _mm512_set1_epi32(k0 as i32));
                    self.k_end =
                        _mm512_mask_mov_epi32(self.k_end, bit(l), _mm512_set1_epi32(k1 as i32));
                }
                None => finish |= bit(l),
            }
        }
        if finish == 0 {
            return;
        }
        n.terminated += u64::from(term.count_ones());
        let mut rgba = [[0f32; W]; 4];
        let mut skip = [0u32; W];
        // SAFETY: each destination is an array of W = 16 lanes of 4 bytes.
        unsafe {
            for (dst, v) in rgba.iter_mut().zip(self.acc) {
                _mm512_storeu_ps(dst.as_mut_ptr(), v);
            }
            _mm512_storeu_epi32(skip.as_mut_ptr().cast(), self.skipped);
        }
        for a in self.acc.iter_mut() {
            *a = _mm512_mask_mov_ps(*a, finish, _mm512_setzero_ps());
        }
        self.skipped = _mm512_mask_mov_epi32(self.skipped, finish, _mm512_setzero_si512());
        let mut f = finish;
        while f != 0 {
            let l = f.trailing_zeros() as usize;
            f &= f - 1;
            out[self.lanes[l].pixel] = [rgba[0][l], rgba[1][l], rgba[2][l], rgba[3][l]];
            n.skipped += u64::from(skip[l]);
            // SAFETY: the CPU has AVX-512 and AVX2 (caller's promise).
            unsafe { self.refill(l, feeder, out) };
        }
    }
}

/// `ES` is the sample size in bytes (1: `u8`, 2: `u16`); `PAGED`: samples come from the brick
/// pool of `ctx.paged`.
///
/// # Safety
/// The CPU supports AVX-512 F/BW/VL/DQ and AVX2, `data` points to the volume's samples (or the
/// paged volume's pool), and [`check`] accepted `ctx`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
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
        zero: _mm512_setzero_ps(),
        zero_i: _mm512_setzero_si512(),
        one_i: _mm512_set1_epi32(1),
        one: _mm512_set1_ps(1.0),
        inf: _mm512_set1_ps(f32::INFINITY),
        step: _mm512_set1_ps(ctx.step as f32),
        hi: dims.map(|n| _mm512_set1_ps((n - 1) as f32)),
        max_cell: dims.map(|n| _mm512_set1_epi32((n - 2) as i32)),
        brick_dims: {
            let bd = match ctx.paged.filter(|_| PAGED) {
                Some(pv) => pv.brick_dims,
                None => ctx.volume.brick_dims,
            };
            [0, 1].map(|a| _mm512_set1_epi32(bd[a] as i32))
        },
        cell_mask: _mm512_set1_epi32(BRICK_CELLS as i32 - 1),
        brick_rows: brick_rows.map(|r| _mm512_set1_epi32(r as i32)),
        brick_stride: _mm512_set1_epi32(ctx.volume.brick_stride as i32),
        row_y: brick_rows[0] * ES as usize,
        row_z: brick_rows[1] * ES as usize,
        index_scale: _mm512_set1_ps(table.index_scale),
        index_bias: _mm512_set1_ps(table.index_bias),
        last_entry: _mm512_set1_epi32((TABLE_LEN - 1) as i32),
        termination: _mm512_set1_ps(ctx.termination),
        first_visible: _mm512_set1_epi32(table.first_visible as i32),
        low_mask: _mm512_set1_epi32(if ES == 1 { 0xFF } else { 0xFFFF }),
        shift: _mm_cvtsi32_si128(ctx.leaf_shift as i32),
        leaf_max: ctx
            .leaf_dims
            .map(|n| _mm512_set1_epi32(n.wrapping_sub(1) as i32)),
        ld0: _mm512_set1_epi32(ctx.leaf_dims[0] as i32),
        ld1: _mm512_set1_epi32(ctx.leaf_dims[1] as i32),
        hash_mul: _mm512_set1_epi32(HASH_MUL as i32),
        bit_mask: _mm512_set1_epi32(31),
        far_face: dims.map(|n| _mm512_set1_epi32((n - 1) as i32)),
        eps: _mm512_set1_ps(1e-3),
        data,
        hash: refine.words(ctx, work),
        hashed: refine == Refine::Hashes,
        rgba: table.rgba.as_ptr().cast(),
        paged: ctx.paged.filter(|_| PAGED),
        brick_samples: _mm512_set1_epi32(BRICK_SAMPLES as i32),
        shade: ctx.shading.filter(|_| SHADE).map(|sh| {
            let sp = ctx.world_from_voxel.spacing;
            ShadeConsts {
                ambient: _mm512_set1_ps(sh.ambient),
                diffuse: _mm512_set1_ps(sh.diffuse),
                specular: _mm512_set1_ps(sh.specular),
                shininess: _mm512_set1_ps(sh.shininess),
                flat: _mm512_set1_ps(sh.ambient + sh.diffuse),
                two_spacing: sp.map(|s| _mm512_set1_ps(2.0 * s as f32)),
                tiny: _mm512_set1_ps(1e-12),
                shininess_zero: sh.shininess == 0.0,
                color: table.color.as_ptr().cast(),
            }
        }),
    };
    let mut feeder = Feeder::new(ctx, work);
    let mut n = Totals::default();
    let mut g = Group::new();
    for l in 0..W {
        // SAFETY: the CPU has AVX-512 and AVX2 (caller's promise).
        unsafe { g.refill(l, &mut feeder, out) };
    }
    while g.active != 0 {
        // SAFETY: `check` accepted the volume, table and work `c` describes.
        let (past, term) = unsafe { g.step::<ES, PAGED, SHADE>(&c, &mut n) };
        if past | term != 0 {
            // SAFETY: the CPU has AVX-512 and AVX2 (caller's promise).
            unsafe { g.events(past, term, &work.ranges, &mut feeder, out, &mut n) };
        }
    }
    feeder.finish(&n)
}

#[cfg(test)]
mod tests {
    use super::super::lanes::test_support::{frames_match, special_views, sweep};

    #[test]
    fn avx512_matches_scalar() {
        if !super::available() {
            println!("skipped: this CPU lacks AVX-512 F/BW/VL/DQ");
            return;
        }
        sweep(super::render_tile_avx512, "avx512");
    }

    #[test]
    fn avx512_special_views_match_scalar() {
        if !super::available() {
            println!("skipped: this CPU lacks AVX-512 F/BW/VL/DQ");
            return;
        }
        special_views(super::render_tile_avx512);
    }

    #[test]
    fn avx512_frames_match_scalar() {
        if !super::available() {
            println!("skipped: this CPU lacks AVX-512 F/BW/VL/DQ");
            return;
        }
        frames_match(crate::kernel::KernelKind::Avx512);
    }
}
