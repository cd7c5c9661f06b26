//! What the SIMD kernels share: the scalar per-lane bookkeeping (which pixel a lane renders,
//! where it stands in its cell's range list), batched pixel-ray set-up, the checks that make
//! their unchecked reads safe, and (in tests) the comparison against the scalar kernel.
//!
//! A SIMD kernel keeps one ray per lane. Only on a lane's *events* (its current range is used up,
//! or the ray terminated) does it come back here: [`Lane::next_range`] moves the lane to its next
//! range that is non-empty after clipping to the ray's window, and [`Feeder::next_ray`] hands out
//! the tile's next pixel ray (row-major, like the scalar kernel), writing rays without any sample
//! straight to the output.

use super::{KernelCtx, TileCounters};
use crate::paged_volume::{PagedVolume, BRICK_SAMPLES};
use crate::segment_lists::{TileWork, HASH_WORDS};
use crate::transfer_function::TABLE_LEN;
use crate::volume::Samples;

/// Scalar state of the ray in one lane.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Lane {
    /// Index into the tile's output (row-major over the tile's width).
    pub pixel: usize,
    /// The range being sampled, and the end of the cell's list.
    cursor: usize,
    end: usize,
    k_first: u32,
    k_last: u32,
}

impl Lane {
    /// The current range clipped to the ray's window, skipping ranges that clip to nothing.
    fn current_or_later(&mut self, ranges: &[[u32; 2]]) -> Option<(u32, u32)> {
        while self.cursor < self.end {
            let r = ranges[self.cursor];
            let (k0, k1) = (r[0].max(self.k_first), r[1].min(self.k_last));
            if k0 <= k1 {
                return Some((k0, k1));
            }
            self.cursor += 1;
        }
        None
    }

    /// Moves past the current range: the next range's (first, last) sample index, if any.
    #[inline]
    pub fn next_range(&mut self, ranges: &[[u32; 2]]) -> Option<(u32, u32)> {
        self.cursor += 1;
        self.current_or_later(ranges)
    }
}

/// Where a tile's samples have their leaves looked up (refining), decided once for the lane
/// set-up and the SIMD kernels alike.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Refine {
    /// The tile's per-cell hash tables (`refining="hash"`).
    Hashes,
    /// The frame's exact leaf bitmap, read as `u32` words from word 0 (the key is the leaf id).
    Bitmap,
    /// No lookups: every sample in a range is taken.
    Off,
}

impl Refine {
    pub fn of(ctx: &KernelCtx<'_>, work: &TileWork) -> Self {
        match (work.hashes.is_empty(), ctx.leaf_bitmap) {
            (false, _) => Refine::Hashes,
            (true, Some(_)) => Refine::Bitmap,
            (true, None) => Refine::Off,
        }
    }

    /// The words the kernels gather from (the tables or the bitmap; with `Off` never read).
    pub fn words(self, ctx: &KernelCtx<'_>, work: &TileWork) -> *const u32 {
        match (self, ctx.leaf_bitmap) {
            (Refine::Bitmap, Some(b)) => b.as_ptr().cast(),
            _ => work.hashes.as_ptr().cast(),
        }
    }
}

/// A SIMD kernel's tile totals beside the [`Feeder`]'s ray count.
#[derive(Debug, Default)]
pub(super) struct Totals {
    pub samples: u64,
    pub skipped: u64,
    pub terminated: u64,
}

/// A ray handed to a lane.
#[derive(Debug, Clone, Copy)]
pub(super) struct NewRay {
    pub origin: [f32; 3],
    pub dir: [f32; 3],
    pub dir_world: [f32; 3],
    /// First sample index and the last one of the first range.
    pub k: u32,
    pub k_end: u32,
    /// `cell * HASH_WORDS` when the ray's cell has a refining table, 0 when the frame's leaf
    /// bitmap refines instead.
    pub hash_base: Option<u32>,
    pub lane: Lane,
}

/// Hands out a tile's pixel rays in row-major order and counts them. Rays are set up four at a
/// time with [`pixel_rays_x4`] (bit-identical to [`KernelCtx::pixel_ray`], whose f64 divisions
/// and square root are otherwise a fifth of the SIMD kernels' time). Pixels of cells without
/// ranges are written transparent a cell's row at a time, with no ray set up: the pixel and cell
/// position advance by counters, not divisions (per-pixel `%`, `/` and `cell_of` were 14 % of a
/// sparse frame's CPU time).
#[derive(Debug)]
pub(super) struct Feeder<'a> {
    ctx: &'a KernelCtx<'a>,
    work: &'a TileWork,
    /// Next pixel to look at: tile-local column and row, its cell's column and row, and its
    /// offsets inside the cell.
    x: usize,
    y: usize,
    cx: usize,
    cy: usize,
    x_in_cell: usize,
    y_in_cell: usize,
    /// The set-up batch with its read position.
    batch: [Geometry; 4],
    /// Pixels (tile-local, row-major) and cells of the batch.
    batch_pixels: [usize; 4],
    batch_cells: [usize; 4],
    batch_len: usize,
    batch_pos: usize,
    refine: Refine,
    counters: TileCounters,
}

impl<'a> Feeder<'a> {
    pub fn new(ctx: &'a KernelCtx<'a>, work: &'a TileWork) -> Self {
        Self {
            ctx,
            work,
            x: 0,
            y: 0,
            cx: 0,
            cy: 0,
            x_in_cell: 0,
            y_in_cell: 0,
            batch: [Geometry::default(); 4],
            batch_pixels: [0; 4],
            batch_cells: [0; 4],
            batch_len: 0,
            batch_pos: 0,
            refine: Refine::of(ctx, work),
            counters: TileCounters::default(),
        }
    }

    /// The tile's counters: the rays handed out and the kernel's `totals`.
    pub fn finish(self, totals: &Totals) -> TileCounters {
        TileCounters {
            samples: totals.samples,
            skipped_samples: totals.skipped,
            terminated_rays: totals.terminated,
            ..self.counters
        }
    }

    /// Moves the next pixel `n` columns on, `n` not past the end of its cell's row (or of the
    /// tile's row), wrapping to the next row at the tile's edge.
    #[inline]
    fn advance(&mut self, n: usize) {
        let w = self.work;
        self.x += n;
        self.x_in_cell += n;
        if self.x_in_cell >= w.cell {
            self.x_in_cell = 0;
            self.cx += 1;
        }
        if self.x >= w.width {
            (self.x, self.cx, self.x_in_cell) = (0, 0, 0);
            self.y += 1;
            self.y_in_cell += 1;
            if self.y_in_cell >= w.cell {
                self.y_in_cell = 0;
                self.cy += 1;
            }
        }
    }

    /// The next pixel ray with at least one sample to take; rays without any are written to
    /// `out` as transparent on the way.
    ///
    /// # Safety
    /// The CPU supports AVX2.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub unsafe fn next_ray(&mut self, out: &mut [[f32; 4]]) -> Option<NewRay> {
        let w = self.work;
        loop {
            if self.batch_pos == self.batch_len {
                let mut len = 0;
                let mut px = [0.0; 4];
                let mut py = [0.0; 4];
                while len < 4 && self.y < w.height {
                    let (x, y) = (self.x, self.y);
                    let cell = self.cy * w.cells_per_row + self.cx;
                    if w.cell_offsets[cell] == w.cell_offsets[cell + 1] {
                        // Pixels of cells without ranges see nothing: no ray to set up.
                        let run = (w.cell - self.x_in_cell).min(w.width - x);
                        let i = y * w.width + x;
                        out[i..i + run].fill([0.0; 4]);
                        self.counters.rays += run as u64;
                        self.advance(run);
                        continue;
                    }
                    self.batch_pixels[len] = y * w.width + x;
                    self.batch_cells[len] = cell;
                    px[len] = (w.x0 + x) as f64 + 0.5;
                    py[len] = (w.y0 + y) as f64 + 0.5;
                    len += 1;
                    self.advance(1);
                }
                if len == 0 {
                    return None;
                }
                for j in len..4 {
                    (px[j], py[j]) = (px[len - 1], py[len - 1]);
                }
                self.batch = pixel_rays_x4(self.ctx, px, py);
                self.batch_len = len;
                self.batch_pos = 0;
            }
            let i = self.batch_pixels[self.batch_pos];
            let cell = self.batch_cells[self.batch_pos];
            let ray = self.batch[self.batch_pos];
            self.batch_pos += 1;
            self.counters.rays += 1;
            let mut lane = Lane {
                pixel: i,
                cursor: w.cell_offsets[cell] as usize,
                end: w.cell_offsets[cell + 1] as usize,
                k_first: ray.k_first,
                k_last: ray.k_last,
            };
            if let Some((k, k_end)) = lane.current_or_later(&w.ranges) {
                return Some(NewRay {
                    origin: ray.origin,
                    dir: ray.dir,
                    dir_world: ray.dir_world,
                    k,
                    k_end,
                    hash_base: match self.refine {
                        Refine::Hashes if cell < w.hashes.len() => Some((cell * HASH_WORDS) as u32),
                        Refine::Bitmap => Some(0),
                        _ => None,
                    },
                    lane,
                });
            }
            out[i] = [0.0; 4];
        }
    }
}

/// What the kernels use of a [`super::PixelRay`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct Geometry {
    pub origin: [f32; 3],
    pub dir: [f32; 3],
    /// Unit direction in world space (shading's headlight).
    pub dir_world: [f32; 3],
    pub k_first: u32,
    pub k_last: u32,
}

/// [`KernelCtx::pixel_ray`] for four pixel centres `(px, py)` (already `+ 0.5`) at once, in f64
/// AVX2 with the same operations in the same order (no FMA), so the results are bit-identical;
/// conversions to `f32` and `u32` are done with Rust's `as`, like there.
#[target_feature(enable = "avx2")]
fn pixel_rays_x4(ctx: &KernelCtx<'_>, px: [f64; 4], py: [f64; 4]) -> [Geometry; 4] {
    use core::arch::x86_64::*;
    let g = &ctx.rays;
    let wfv = &ctx.world_from_voxel;
    let b = |x: f64| _mm256_set1_pd(x);
    let pxv = _mm256_setr_pd(px[0], px[1], px[2], px[3]);
    let pyv = _mm256_setr_pd(py[0], py[1], py[2], py[3]);
    // ray_in_world
    let u = _mm256_mul_pd(
        _mm256_sub_pd(
            _mm256_div_pd(_mm256_mul_pd(b(2.0), pxv), b(g.width as f64)),
            b(1.0),
        ),
        b(g.half_width),
    );
    let v = _mm256_mul_pd(
        _mm256_sub_pd(
            b(1.0),
            _mm256_div_pd(_mm256_mul_pd(b(2.0), pyv), b(g.height as f64)),
        ),
        b(g.half_height),
    );
    let plane = |base: [f64; 3]| {
        [0, 1, 2].map(|i| {
            _mm256_add_pd(
                b(base[i]),
                _mm256_add_pd(
                    _mm256_mul_pd(b(g.right[i]), u),
                    _mm256_mul_pd(b(g.up[i]), v),
                ),
            )
        })
    };
    let (o_w, d_w) = if g.orthographic {
        (plane(g.eye), g.forward.map(b))
    } else {
        let d = plane(g.forward);
        let dot = _mm256_add_pd(
            _mm256_add_pd(_mm256_mul_pd(d[0], d[0]), _mm256_mul_pd(d[1], d[1])),
            _mm256_mul_pd(d[2], d[2]),
        );
        let inv_n = _mm256_div_pd(b(1.0), _mm256_sqrt_pd(dot));
        (g.eye.map(b), d.map(|x| _mm256_mul_pd(x, inv_n)))
    };
    // voxel_from_world_point / _dir, inverse, ray_box against [0, dims - 1].
    let o = [0, 1, 2]
        .map(|i| _mm256_div_pd(_mm256_sub_pd(o_w[i], b(wfv.origin[i])), b(wfv.spacing[i])));
    let d = [0, 1, 2].map(|i| _mm256_div_pd(d_w[i], b(wfv.spacing[i])));
    let zero = _mm256_setzero_pd();
    let inf = b(f64::INFINITY);
    let mut t0 = b(f64::NEG_INFINITY);
    let mut t1 = inf;
    let mut miss = zero;
    for a in 0..3 {
        let inv = _mm256_div_pd(b(1.0), d[a]);
        let hi = b((ctx.volume.dims[a] - 1) as f64);
        let parallel = _mm256_cmp_pd::<_CMP_EQ_OQ>(_mm256_andnot_pd(b(-0.0), inv), inf);
        let outside = _mm256_or_pd(
            _mm256_cmp_pd::<_CMP_LT_OQ>(o[a], zero),
            _mm256_cmp_pd::<_CMP_GT_OQ>(o[a], hi),
        );
        miss = _mm256_or_pd(miss, _mm256_and_pd(parallel, outside));
        let ta = _mm256_mul_pd(_mm256_sub_pd(zero, o[a]), inv);
        let tb = _mm256_mul_pd(_mm256_sub_pd(hi, o[a]), inv);
        t0 = _mm256_blendv_pd(_mm256_max_pd(t0, _mm256_min_pd(ta, tb)), t0, parallel);
        t1 = _mm256_blendv_pd(_mm256_min_pd(t1, _mm256_max_pd(ta, tb)), t1, parallel);
    }
    let step = b(ctx.step);
    let k0 = _mm256_ceil_pd(_mm256_div_pd(_mm256_max_pd(t0, zero), step));
    let k1 = _mm256_floor_pd(_mm256_div_pd(t1, step));
    let hit = _mm256_andnot_pd(miss, _mm256_cmp_pd::<_CMP_LE_OQ>(t0, t1));
    let valid = _mm256_and_pd(
        hit,
        _mm256_and_pd(
            _mm256_cmp_pd::<_CMP_GE_OQ>(k1, k0),
            _mm256_cmp_pd::<_CMP_GE_OQ>(k1, zero),
        ),
    );
    let lanes = |v: __m256d| {
        let mut a = [0.0f64; 4];
        // SAFETY: `a` holds 4 f64.
        unsafe { _mm256_storeu_pd(a.as_mut_ptr(), v) };
        a
    };
    let (o, d, k0, k1) = (o.map(lanes), d.map(lanes), lanes(k0), lanes(k1));
    let d_w = d_w.map(lanes);
    let valid = _mm256_movemask_pd(valid);
    [0, 1, 2, 3].map(|j| {
        let (k_first, k_last) = if valid & (1 << j) != 0 {
            (k0[j] as u32, k1[j].min(u32::MAX as f64 - 1.0) as u32)
        } else {
            (1, 0)
        };
        Geometry {
            origin: [o[0][j] as f32, o[1][j] as f32, o[2][j] as f32],
            dir: [d[0][j] as f32, d[1][j] as f32, d[2][j] as f32],
            dir_world: [d_w[0][j] as f32, d_w[1][j] as f32, d_w[2][j] as f32],
            k_first,
            k_last,
        }
    })
}

/// The 32-bit words at sample indices `base`, `base + sy`, `base + sz` and `base + sy + sz` of
/// every lane (rows (y, z), (y + 1, z), (y, z + 1), (y + 1, z + 1); each word a sample and its +x
/// neighbour): the 8 trilinear corners, read with plain loads for the SIMD kernels to load as
/// vectors. `es` is the sample size in bytes.
///
/// # Safety
/// For every lane, 4 bytes at `data + base * es + {0, row_y, row_z, row_y + row_z}` are readable.
#[inline(always)]
pub(super) unsafe fn read_rows<const W: usize>(
    data: *const u8,
    base: &[u32; W],
    es: usize,
    row_y: usize,
    row_z: usize,
) -> [[u32; W]; 4] {
    let mut r = [[0u32; W]; 4];
    for (l, &b) in base.iter().enumerate() {
        // SAFETY: readable by the caller's promise.
        unsafe {
            let p = data.add(b as usize * es);
            r[0][l] = p.cast::<u32>().read_unaligned();
            r[1][l] = p.add(row_y).cast::<u32>().read_unaligned();
            r[2][l] = p.add(row_z).cast::<u32>().read_unaligned();
            r[3][l] = p.add(row_y + row_z).cast::<u32>().read_unaligned();
        }
    }
    r
}

/// The pool slots of the bricks `ids` (one per lane) of a paged volume, `u32::MAX` where a
/// brick is not resident (which the tile's pinned bricks rule out; the kernels then sample 0
/// and count it, as the scalar kernel does).
#[inline(always)]
pub(super) fn brick_slots<const W: usize>(pv: &PagedVolume, ids: &[u32; W]) -> [u32; W] {
    ids.map(|b| pv.slot_of(b as usize))
}

/// Why a SIMD kernel hands a tile to the scalar kernel instead.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Fallback {
    /// Shading coefficients the vector `pow` does not cover (non-finite, negative shininess), or
    /// a kernel that does not shade.
    Shading,
    /// Sample indices would not fit the kernels' 32-bit lanes.
    TooLarge,
    /// The volume is thinner than 2 samples, its buffer lacks the padding, or the table is short
    /// (never the case for volumes and tables built by this crate).
    Malformed,
}

/// Checks everything the SIMD kernels' unchecked reads rely on; `Ok` means: every dimension is
/// at least 2, the sample buffer holds a 32-bit word at every sample index, every sample index
/// (plus 4) fits a `u32`, and the table has [`TABLE_LEN`] entries. The hash and table reads
/// are in bounds by construction (hash bases come from [`Feeder`], entries are clamped).
/// Paged volumes need instead pool sample indices and brick ids that fit a `u32`; shading needs
/// `shades` (the kernel shades) and finite coefficients with shininess ≥ 0.
pub(super) fn check(ctx: &KernelCtx<'_>, shades: bool) -> Result<(), Fallback> {
    if let Some(s) = ctx.shading {
        // The SIMD `pow` covers shininess ≥ 0; other values stay with `powf` in the scalar
        // kernel.
        let finite = [s.ambient, s.diffuse, s.specular, s.shininess]
            .iter()
            .all(|v| v.is_finite());
        if !shades || !finite || s.shininess < 0.0 {
            return Err(Fallback::Shading);
        }
    }
    let d = ctx.volume.dims;
    if d.iter().any(|&n| n < 2) || ctx.table.rgba.len() < TABLE_LEN {
        return Err(Fallback::Malformed);
    }
    // Leaf ids and brick ids are computed in 32-bit lanes.
    let fits = |dims: [usize; 3]| {
        dims.iter()
            .try_fold(1usize, |a, &n| a.checked_mul(n))
            .is_some_and(|n| n < u32::MAX as usize)
    };
    if !fits(ctx.leaf_dims.map(|n| n as usize)) {
        return Err(Fallback::TooLarge);
    }
    if let Some(pv) = ctx.paged {
        // Samples are read from the pool: 32-bit pool sample indices (slot * BRICK_SAMPLES +
        // offset in the slot), and the pool's 8 bytes of padding keep the 32-bit read at a
        // slot's last sample inside it (`PagedVolume::new`).
        let pool_samples = pv.slots.checked_mul(BRICK_SAMPLES);
        if !fits(pv.brick_dims) || pool_samples.is_none_or(|n| n + 4 > u32::MAX as usize) {
            return Err(Fallback::TooLarge);
        }
        return Ok(());
    }
    // Sample indices (brick * brick stride + offset in the brick) are 32-bit lanes; the
    // buffer must hold every brick (the stride leaves room for the 32-bit read at a brick's
    // last corner, see `volume`).
    let Some(n) = ctx.volume.num_bricks().checked_mul(ctx.volume.brick_stride) else {
        return Err(Fallback::TooLarge);
    };
    if n > u32::MAX as usize {
        return Err(Fallback::TooLarge);
    }
    let ok = match &ctx.volume.samples {
        Samples::U8(v) => v.len() >= n,
        Samples::U16(v) => v.len() >= n,
    };
    if ok {
        Ok(())
    } else {
        Err(Fallback::Malformed)
    }
}

#[cfg(test)]
pub(super) mod test_support {
    //! Builds tile work the way `frame` does and compares a SIMD kernel with the scalar one.

    use crate::camera::{Camera, Projection, WorldFromVoxel};
    use crate::kernel::{scalar, KernelCtx, TileCounters};
    use crate::leaf_grid::LeafGrid;
    use crate::minmax_tree::MinMaxTree;
    use crate::segment_lists::{choose_k, tiles_in_z_order, ListMode, Stage1, TileWork, TILE};
    use crate::transfer_function::{Table, TransferFunction};
    use crate::volume::{Samples, Volume};

    pub type Kernel = fn(&KernelCtx<'_>, &TileWork, &mut [[f32; 4]]) -> TileCounters;

    pub fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Blobs in empty space plus a little noise, on a non-cubic grid; `u16` stretches the values
    /// over the whole code range so both halves of a 32-bit read matter.
    pub fn volume(dims: [usize; 3], u16_codes: bool, seed: u64) -> Volume {
        let mut s = seed;
        let blobs: Vec<[f64; 4]> = (0..5)
            .map(|_| {
                [
                    lcg(&mut s),
                    lcg(&mut s),
                    lcg(&mut s),
                    0.1 + 0.25 * lcg(&mut s),
                ]
            })
            .collect();
        let mut v = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    let p = [
                        x as f64 / (dims[0] - 1) as f64,
                        y as f64 / (dims[1] - 1) as f64,
                        z as f64 / (dims[2] - 1) as f64,
                    ];
                    let mut a: f64 = 0.0;
                    for b in &blobs {
                        let d =
                            ((p[0] - b[0]).powi(2) + (p[1] - b[1]).powi(2) + (p[2] - b[2]).powi(2))
                                .sqrt();
                        a = a.max(1.0 - d / b[3]);
                    }
                    let noise = if a > 0.0 { 0.05 * lcg(&mut s) } else { 0.0 };
                    v.push((a + noise).clamp(0.0, 1.0));
                }
            }
        }
        if u16_codes {
            let d: Vec<u16> = v.iter().map(|a| (a * 65535.0) as u16).collect();
            Volume::from_slice(&d, dims, None).unwrap()
        } else {
            let d: Vec<u8> = v.iter().map(|a| (a * 255.0) as u8).collect();
            Volume::from_slice(&d, dims, None).unwrap()
        }
    }

    /// [`volume`]'s blobs as float data with missing samples (a ball and a slab of NaN), the
    /// missing ones marked [`crate::volume::ABSENT`].
    pub fn volume_with_holes(dims: [usize; 3], seed: u64) -> Volume {
        let v = volume(dims, true, seed);
        let mut d = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    let c = [x, y, z].map(|i| i as f64);
                    let ball = (c[0] - 12.0).powi(2) + (c[1] - 14.0).powi(2) + (c[2] - 9.0).powi(2);
                    let hole = ball < 30.0 || (17..19).contains(&z) || x == dims[0] - 1;
                    d.push(if hole { f32::NAN } else { v.get(x, y, z) });
                }
            }
        }
        let vol = Volume::from_slice_with(&d, dims, Some((0.0, 65535.0)), true).unwrap();
        assert!(vol.absent);
        vol
    }

    pub fn transfer_function(sample_max: f64, dense: bool) -> TransferFunction {
        let m = sample_max;
        TransferFunction {
            opacity: if dense {
                vec![(0.0, 0.0), (0.15 * m, 0.0), (0.3 * m, 0.8), (m, 1.0)]
            } else {
                vec![(0.0, 0.0), (0.2 * m, 0.0), (0.5 * m, 0.25), (0.8 * m, 0.6)]
            },
            color: vec![
                (0.0, [0.2, 0.4, 1.0]),
                (0.6 * m, [1.0, 0.2, 0.1]),
                (m, [1.0, 0.9, 0.3]),
            ],
            unit_distance: 1.0,
        }
    }

    pub fn orbit(
        dims: [usize; 3],
        spacing: [f64; 3],
        az: f64,
        el: f64,
        zoom: f64,
        ortho: bool,
    ) -> Camera {
        Camera::orbit(dims, spacing, az, el, zoom, ortho)
    }

    /// One comparison case.
    #[derive(Debug, Clone, Copy)]
    pub struct Case {
        pub camera: Camera,
        pub width: usize,
        pub height: usize,
        pub spacing: [f64; 3],
        pub sampling_rate: f64,
        pub leaf_size: usize,
        pub mode: ListMode,
        pub refining: bool,
        pub termination: f32,
        pub dense: bool,
        /// Drop the volume's read padding: the SIMD kernel must hand the tiles to the scalar one.
        pub unpadded: bool,
        pub shading: Option<crate::kernel::Shading>,
    }

    #[derive(Debug, Default)]
    pub struct Outcome {
        pub max_diff: f32,
        pub scalar: TileCounters,
        pub simd: TileCounters,
        pub tiles: usize,
    }

    /// Renders every tile of `case` with `scalar::render_tile` and `kernel` on the same
    /// [`TileWork`]; checks per-tile counters and returns the largest channel difference.
    pub fn compare(volume: &Volume, case: &Case, kernel: Kernel) -> Outcome {
        let wfv = WorldFromVoxel::new(case.spacing, [0.0; 3]).unwrap();
        let tree = MinMaxTree::build(volume, case.leaf_size);
        let step = wfv.min_spacing() / case.sampling_rate;
        let tf = transfer_function(volume.sample_max(), case.dense);
        let table = Table::build(
            &tf,
            volume.sample_max(),
            |s| volume.value_of_sample(s),
            step,
        )
        .unwrap();
        let occupancy = tree.classify(&table);
        let rays = case.camera.ray_gen(case.width, case.height).unwrap();
        let mode = match case.mode {
            ListMode::Approximate { k: 0 } => ListMode::Approximate {
                k: choose_k(&rays, &wfv, volume.dims, tree.leaf_size, 8).unwrap_or(1),
            },
            m => m,
        };
        let ctx = KernelCtx {
            volume,
            table: &table,
            rays,
            world_from_voxel: wfv,
            step,
            termination: case.termination,
            leaf_shift: tree.leaf_size.trailing_zeros(),
            leaf_dims: tree.level_dims[0].map(|d| d as u32),
            shading: case.shading,
            leaf_bitmap: None,
            paged: None,
        };
        // The comparison is void if the SIMD kernel would hand the tiles to the scalar one.
        assert_eq!(super::check(&ctx, true), Ok(()));
        let unpadded;
        let ctx = if case.unpadded {
            let mut v = volume.clone();
            match &mut v.samples {
                Samples::U8(s) => s.truncate(s.len() - 1),
                Samples::U16(s) => s.truncate(s.len() - 1),
            }
            unpadded = v;
            let ctx = KernelCtx {
                volume: &unpadded,
                ..ctx
            };
            assert_eq!(super::check(&ctx, true), Err(super::Fallback::Malformed));
            ctx
        } else {
            ctx
        };
        let grid = LeafGrid::new(&tree, &occupancy, 0);
        let mut stage1 = Stage1::new(&tree, &grid, rays, wfv, step, mode, case.refining);
        let mut out = Outcome::default();
        let mut a = vec![[f32::NAN; 4]; TILE * TILE];
        let mut b = vec![[f32::NAN; 4]; TILE * TILE];
        // Without hash tables, every tile is also compared with the frame's leaf bitmap refining.
        let bitmap_too = !case.refining && matches!(mode, ListMode::Approximate { .. });
        let with_bitmap = KernelCtx {
            leaf_bitmap: Some(grid.bitmap.as_slice()),
            ..ctx
        };
        let tiles: Vec<(usize, (usize, usize), bool)> = tiles_in_z_order(case.width, case.height)
            .into_iter()
            .enumerate()
            .flat_map(|(i, t)| {
                std::iter::once((i, t, false)).chain(bitmap_too.then_some((i, t, true)))
            })
            .collect();
        for (i, (x0, y0), bitmap) in tiles {
            let ctx = if bitmap { with_bitmap } else { ctx };
            let work = stage1.tile(i, x0, y0);
            assert_eq!(
                case.refining && matches!(mode, ListMode::Approximate { .. }),
                !work.hashes.is_empty()
            );
            a.fill([f32::NAN; 4]);
            b.fill([f32::NAN; 4]);
            let ca = scalar::render_tile(&ctx, &work, &mut a);
            let cb = kernel(&ctx, &work, &mut b);
            let n = work.width * work.height;
            for (p, q) in a[..n].iter().zip(&b[..n]) {
                for c in 0..4 {
                    assert!(
                        q[c].is_finite(),
                        "pixel not written: {q:?} tile {i} {case:?}"
                    );
                    out.max_diff = out.max_diff.max((p[c] - q[c]).abs());
                }
            }
            assert_eq!(ca.rays, cb.rays, "tile {i} {case:?}");
            assert_eq!(ca.rays as usize, n);
            // Same arithmetic in the same order: the samples taken and skipped agree exactly.
            assert_eq!(ca.samples, cb.samples, "tile {i} {case:?}");
            assert_eq!(ca.skipped_samples, cb.skipped_samples, "tile {i} {case:?}");
            assert_eq!(ca.terminated_rays, cb.terminated_rays, "tile {i} {case:?}");
            for (acc, c) in [(&mut out.scalar, ca), (&mut out.simd, cb)] {
                acc.samples += c.samples;
                acc.skipped_samples += c.skipped_samples;
                acc.rays += c.rays;
                acc.terminated_rays += c.terminated_rays;
            }
            out.tiles += 1;
        }
        out
    }

    /// The randomized sweep both SIMD kernels run: views × sample types × list modes ×
    /// refining × early termination × odd image sizes × projections × spacings and rates.
    pub fn sweep(kernel: Kernel, name: &str) {
        let mut seed = 0x5EED_u64;
        let mut worst: f32 = 0.0;
        let (mut samples, mut skipped, mut terminated, mut cases) = (0u64, 0u64, 0u64, 0usize);
        for (vi, (dims, u16_codes, holes)) in [
            ([37, 29, 35], false, false),
            ([31, 40, 26], true, false),
            ([24, 24, 24], false, false),
            // Missing samples rendered as absent (16-bit codes only).
            ([33, 27, 30], true, true),
        ]
        .into_iter()
        .enumerate()
        {
            let vol = if holes {
                volume_with_holes(dims, 11 + vi as u64)
            } else {
                volume(dims, u16_codes, 11 + vi as u64)
            };
            for view in 0..10 {
                let ortho = view % 3 == 0;
                let az = 360.0 * lcg(&mut seed);
                let el = 170.0 * lcg(&mut seed) - 85.0;
                let zoom = 0.5 + 2.5 * lcg(&mut seed);
                let spacing = if view % 4 == 1 {
                    [1.0, 0.7, 1.3]
                } else {
                    [1.0; 3]
                };
                let camera = orbit(dims, spacing, az, el, zoom, ortho);
                let (width, height) = [(37, 29), (16, 16), (50, 33), (1, 7), (23, 64)][view % 5];
                let sampling_rate = [1.0, 0.8, 2.3][view % 3];
                let leaf_size = [4, 8][view % 2];
                for (mode, refining) in [
                    (ListMode::Approximate { k: 0 }, true),
                    (ListMode::Approximate { k: 0 }, false),
                    (ListMode::Approximate { k: 16 }, true),
                    (ListMode::Approximate { k: 2 }, true),
                    (ListMode::PerPixel, false),
                    (ListMode::Whole, false),
                ] {
                    // Shading (with shininess 0, fractional and large) on some of the cases.
                    let shading = |i: usize| {
                        let shininess = [10.0, 0.0, 3.7, 64.0][(view + i) % 4];
                        (view % 2 == 0).then_some(crate::kernel::Shading {
                            shininess,
                            ..Default::default()
                        })
                    };
                    for (i, (termination, dense)) in
                        [(f32::INFINITY, false), (0.99, true), (0.6, false)]
                            .into_iter()
                            .enumerate()
                    {
                        let case = Case {
                            camera,
                            width,
                            height,
                            spacing,
                            sampling_rate,
                            leaf_size,
                            mode,
                            refining,
                            termination,
                            dense,
                            unpadded: false,
                            shading: shading(i),
                        };
                        let o = compare(&vol, &case, kernel);
                        assert!(
                            o.max_diff <= tolerance(&case),
                            "{name}: diff {} in {case:?}",
                            o.max_diff
                        );
                        worst = worst.max(o.max_diff);
                        samples += o.simd.samples;
                        skipped += o.simd.skipped_samples;
                        terminated += o.simd.terminated_rays;
                        cases += 1;
                    }
                }
            }
        }
        // The sweep must exercise what it claims to.
        assert!(
            samples > 100_000 && skipped > 10_000 && terminated > 1_000,
            "{samples} {skipped} {terminated}"
        );
        println!(
            "{name}: {cases} cases, {samples} samples, {skipped} skipped, \
             {terminated} terminated rays, max diff {worst:e}"
        );
    }

    /// Cameras inside the volume and straight down an axis (zero direction components).
    pub fn special_views(kernel: Kernel) {
        let dims = [24, 24, 24];
        for u16_codes in [false, true] {
            let vol = volume(dims, u16_codes, 3);
            for camera in crate::camera::special_cameras() {
                for (mode, refining) in [
                    (ListMode::Approximate { k: 0 }, true),
                    (ListMode::PerPixel, false),
                    (ListMode::Whole, false),
                ] {
                    for termination in [f32::INFINITY, 0.9] {
                        let case = Case {
                            camera,
                            width: 33,
                            height: 31,
                            spacing: [1.0; 3],
                            sampling_rate: 1.0,
                            leaf_size: 4,
                            mode,
                            refining,
                            termination,
                            dense: true,
                            // The side view runs without read padding: scalar fallback.
                            unpadded: camera.eye[0] < 0.0,
                            shading: (termination < 1.0).then(crate::kernel::Shading::default),
                        };
                        let o = compare(&vol, &case, kernel);
                        assert!(
                            o.max_diff <= tolerance(&case),
                            "diff {} in {case:?}",
                            o.max_diff
                        );
                    }
                }
            }
        }
    }

    /// How far a SIMD kernel's pixels may be from the scalar kernel's: not at all, since they
    /// do the same operations (fused where the scalar kernel fuses them) in the same order,
    /// except with shading, whose vector `pow` is within about 1e-6 relative of `powf`.
    fn tolerance(case: &Case) -> f32 {
        if case.shading.is_some() {
            1e-4
        } else {
            0.0
        }
    }

    /// Whole frames through `Renderer::render` with `kind` against the scalar kernel: images and
    /// frame counters agree; with shading the SIMD kernels hand tiles to the scalar one.
    pub fn frames_match(kind: crate::kernel::KernelKind) {
        use crate::frame::{RenderOptions, Renderer};
        use crate::kernel::{KernelKind, Shading};
        let dims = [41, 35, 30];
        for u16_codes in [false, true] {
            let vol = volume(dims, u16_codes, 5);
            let tf = transfer_function(vol.sample_max(), true);
            let r = Renderer::new(
                vol,
                WorldFromVoxel::new([1.0, 1.0, 1.5], [0.0; 3]).unwrap(),
                8,
            )
            .unwrap();
            for (view, shading) in [
                (0, None),
                (1, None),
                (2, Some(Shading::default())),
                (3, None),
            ] {
                let camera = orbit(
                    dims,
                    [1.0, 1.0, 1.5],
                    40.0 + 77.0 * view as f64,
                    25.0,
                    1.2,
                    view == 1,
                );
                let opts = RenderOptions {
                    width: 45,
                    height: 38,
                    threads: 2,
                    shading,
                    background: [0.1, 0.2, 0.3, 1.0],
                    kernel: Some(KernelKind::Scalar),
                    ..Default::default()
                };
                let (a, sa) = r.render(&camera, &tf, &opts).unwrap();
                let (b, sb) = r
                    .render(
                        &camera,
                        &tf,
                        &RenderOptions {
                            kernel: Some(kind),
                            ..opts.clone()
                        },
                    )
                    .unwrap();
                let diff = a
                    .rgba
                    .iter()
                    .zip(&b.rgba)
                    .flat_map(|(p, q)| (0..4).map(move |c| (p[c] - q[c]).abs()))
                    .fold(0.0f32, f32::max);
                // Bit for bit unshaded; shaded, the vector `pow` is within 1e-6 relative.
                let tol = if shading.is_some() { 1e-4 } else { 0.0 };
                assert!(diff <= tol, "{kind:?} view {view}: {diff}");
                assert_eq!(sb.kernel, kind.name());
                assert_eq!(
                    (
                        sa.num_samples,
                        sa.num_skipped_samples,
                        sa.num_rays,
                        sa.num_terminated_rays
                    ),
                    (
                        sb.num_samples,
                        sb.num_skipped_samples,
                        sb.num_rays,
                        sb.num_terminated_rays
                    ),
                    "{kind:?} view {view}"
                );
                assert!(sa.num_samples > 0 && sa.num_terminated_rays > 0);
            }
        }
    }

    #[test]
    fn paged_volumes_go_to_the_simd_kernels() {
        use crate::paged_volume::{ArrayBricks, PagedVolume, SampleKind};
        let dims = [40, 35, 33];
        let n = dims.iter().product::<usize>();
        for kind in [SampleKind::U8, SampleKind::U16] {
            let src = ArrayBricks {
                dims,
                kind,
                bytes: vec![7; n * kind.bytes()],
                value_map: (0.0, 1.0),
            };
            let pv = PagedVolume::new(Box::new(src), 64 << 20).unwrap();
            let vol = Volume::placeholder(dims, kind == SampleKind::U16, false);
            let table = Table::build(&transfer_function(255.0, false), 255.0, |s| s, 1.0).unwrap();
            let cam = orbit(dims, [1.0; 3], 30.0, 20.0, 1.0, false);
            let ctx = KernelCtx {
                volume: &vol,
                table: &table,
                rays: cam.ray_gen(8, 8).unwrap(),
                world_from_voxel: WorldFromVoxel::identity(),
                step: 1.0,
                termination: 0.99,
                leaf_shift: 3,
                leaf_dims: [5, 5, 5],
                shading: None,
                leaf_bitmap: None,
                paged: Some(&pv),
            };
            // The frame-level test (`frame::tests`) compares the images; this one makes sure
            // they came from the SIMD kernels, not from the scalar fallback.
            assert_eq!(super::check(&ctx, false), Ok(()), "{kind:?}");
        }
    }

    #[test]
    fn batched_pixel_rays_are_bit_identical() {
        if !is_x86_feature_detected!("avx2") {
            println!("skipped: this CPU lacks AVX2");
            return;
        }
        let mut seed = 99;
        for (dims, spacing) in [([37, 29, 23], [1.0, 0.7, 1.3]), ([24, 24, 24], [1.0; 3])] {
            let vol = volume(dims, false, 1);
            let tf = transfer_function(255.0, false);
            let step = 0.37;
            let table = Table::build(&tf, 255.0, |s| s, step).unwrap();
            let mut cams: Vec<Camera> = (0..8)
                .map(|i| {
                    let az = 360.0 * lcg(&mut seed);
                    let el = 170.0 * lcg(&mut seed) - 85.0;
                    orbit(
                        dims,
                        spacing,
                        az,
                        el,
                        0.5 + 2.0 * lcg(&mut seed),
                        i % 2 == 0,
                    )
                })
                .collect();
            // Axis-aligned (zero direction components) and inside the volume.
            cams.push(Camera {
                eye: [11.5, 11.5, 80.0],
                target: [11.5, 11.5, 0.0],
                up: [0.0, 1.0, 0.0],
                projection: Projection::Orthographic { height: 30.0 },
            });
            cams.push(Camera {
                eye: [7.0, 9.0, 12.0],
                target: [20.0, 12.0, 11.0],
                up: [0.0, 0.0, 1.0],
                projection: Projection::Perspective { fov_y_deg: 90.0 },
            });
            for cam in cams {
                let (w, h) = (29, 17);
                let ctx = KernelCtx {
                    volume: &vol,
                    table: &table,
                    rays: cam.ray_gen(w, h).unwrap(),
                    world_from_voxel: WorldFromVoxel::new(spacing, [0.3, -0.2, 0.1]).unwrap(),
                    step,
                    termination: 1.0,
                    leaf_shift: 2,
                    leaf_dims: [1; 3],
                    shading: None,
                    leaf_bitmap: None,
                    paged: None,
                };
                let pixels: Vec<(usize, usize)> =
                    (0..h).flat_map(|y| (0..w).map(move |x| (x, y))).collect();
                let (mut hits, mut misses) = (0, 0);
                for c in pixels.chunks(4) {
                    let mut px = [0.0; 4];
                    let mut py = [0.0; 4];
                    for j in 0..4 {
                        let (x, y) = c[j.min(c.len() - 1)];
                        (px[j], py[j]) = (x as f64 + 0.5, y as f64 + 0.5);
                    }
                    // SAFETY: AVX2 checked above.
                    let got = unsafe { super::pixel_rays_x4(&ctx, px, py) };
                    for (j, &(x, y)) in c.iter().enumerate() {
                        let r = ctx.pixel_ray(x, y);
                        let want = super::Geometry {
                            origin: r.origin,
                            dir: r.dir,
                            dir_world: r.dir_world,
                            k_first: r.k_first,
                            k_last: r.k_last,
                        };
                        assert_eq!(got[j], want, "{cam:?} pixel ({x}, {y})");
                        assert_eq!(
                            got[j].origin.map(f32::to_bits),
                            want.origin.map(f32::to_bits)
                        );
                        assert_eq!(got[j].dir.map(f32::to_bits), want.dir.map(f32::to_bits));
                        assert_eq!(
                            got[j].dir_world.map(f32::to_bits),
                            want.dir_world.map(f32::to_bits)
                        );
                        if r.k_first <= r.k_last {
                            hits += 1;
                        } else {
                            misses += 1;
                        }
                    }
                }
                assert!(hits > 0 || misses > 0);
            }
        }
    }
}
