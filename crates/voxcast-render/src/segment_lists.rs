//! Stage 1: per-tile lists of the ray segments that can contribute (§5.3.1–5.3.2).
//!
//! A ray is traced through the min/max octree (classified for the current transfer function);
//! every non-empty leaf it crosses contributes the ray interval inside the leaf's box, offset `R`
//! and length `L` in the paper's words, kept here as [R, R + L] in world arc length and finally as
//! inclusive ranges of sample indices `k` on the frame's sampling grid `t_k = k * step`.
//!
//! **Approximation.** Only the rays through the corners of k×k-pixel subtiles are traced (shared
//! between neighbouring subtiles and tiles); a subtile renders every pixel with the union of its
//! four corners' lists. `k` follows Proposition 1: the rays of neighbouring corners stay within half
//! a leaf of each other inside the volume. Proposition 1 alone does not make the union safe in
//! 3-D (a leaf can slip between four rays), so each corner ray tests leaves *dilated* by the largest
//! distance, at equal `t`, from any pixel ray of the subtile to its nearest corner ray
//! (`k/√2` pixels at the far end of the volume): any sample of a pixel ray inside a non-empty leaf
//! is then inside that leaf's dilated box on some corner ray, at the same `t`, so it lies in the
//! union. Nothing non-empty is ever missed; the price is a margin of at most ~3 voxels per segment.
//!
//! **Refining.** Each corner ray also records the non-empty leaves it met in a 1,024-bit table
//! keyed by a universal (multiply–shift) hash of the leaf index; a subtile ORs its four corners'
//! tables, and stage 2 skips samples whose leaf is not in the table (false positives only cost
//! samples, false negatives cannot happen).

use crate::camera::{RayGen, Vec3, WorldFromVoxel};
use crate::leaf_grid::LeafGrid;
use crate::minmax_tree::MinMaxTree;

/// Tile edge in pixels (the unit handed to one stage-2 worker).
pub const TILE: usize = 16;
pub const HASH_BITS: u32 = 10;
pub const HASH_WORDS: usize = (1 << HASH_BITS) / 32;
/// An odd multiplier drawn at random once; multiply–shift hashing is a universal family.
pub const HASH_MUL: u32 = 0x9E37_79B1;

pub type LeafHash = [u32; HASH_WORDS];

#[inline]
pub fn leaf_hash(leaf_linear: u32) -> u32 {
    leaf_linear.wrapping_mul(HASH_MUL) >> (32 - HASH_BITS)
}

/// What stage 1 hands stage 2 for one tile.
#[derive(Debug, Clone)]
pub struct TileWork {
    pub index: usize,
    /// Pixel origin and size (clipped to the image).
    pub x0: usize,
    pub y0: usize,
    pub width: usize,
    pub height: usize,
    /// Pixels per cell edge: a cell's pixels share one range list (and hash table).
    pub cell: usize,
    pub cells_per_row: usize,
    /// `ranges[cell_offsets[c]..cell_offsets[c + 1]]` are cell c's inclusive sample-index ranges,
    /// sorted and disjoint; stage 2 still clips them to each pixel ray's entry into the volume.
    pub cell_offsets: Vec<u32>,
    pub ranges: Vec<[u32; 2]>,
    /// Per cell, when refining.
    pub hashes: Vec<LeafHash>,
    /// Number of rays stage 1 traced for this tile (corner rays shared with earlier tiles count
    /// where they were first traced).
    pub traced_rays: u32,
    /// Bricks pinned for this tile (paged volumes only).
    pub bricks: Vec<u32>,
}

impl TileWork {
    #[inline]
    pub fn cell_of(&self, px: usize, py: usize) -> usize {
        ((py - self.y0) / self.cell) * self.cells_per_row + (px - self.x0) / self.cell
    }

    /// The work of the pixels `[dx, dx + w) × [dy, dy + h)` of this tile (tile-local): the
    /// lists (and hash tables) of the cells they lie in, no bricks. Its pixels render exactly
    /// as in the whole tile. The piece must start on a cell corner or lie inside one cell
    /// (pieces from halving a tile at powers of two do, cells being powers of two); `None`
    /// otherwise.
    pub fn piece(&self, dx: usize, dy: usize, w: usize, h: usize) -> Option<TileWork> {
        let c = self.cell;
        let fits = |d: usize, n: usize| d.is_multiple_of(c) || d % c + n <= c;
        if w == 0 || h == 0 || dx + w > self.width || dy + h > self.height {
            return None;
        }
        if !fits(dx, w) || !fits(dy, h) {
            return None;
        }
        let (cx0, cy0) = (dx / c, dy / c);
        let (cols, rows) = ((dx + w - 1) / c - cx0 + 1, (dy + h - 1) / c - cy0 + 1);
        let mut piece = TileWork {
            index: self.index,
            x0: self.x0 + dx,
            y0: self.y0 + dy,
            width: w,
            height: h,
            cell: c,
            cells_per_row: cols,
            cell_offsets: vec![0],
            ranges: Vec::new(),
            hashes: Vec::new(),
            traced_rays: 0,
            bricks: Vec::new(),
        };
        for cy in cy0..cy0 + rows {
            for cx in cx0..cx0 + cols {
                let cell = cy * self.cells_per_row + cx;
                let (a, b) = (
                    self.cell_offsets[cell] as usize,
                    self.cell_offsets[cell + 1] as usize,
                );
                piece.ranges.extend_from_slice(&self.ranges[a..b]);
                piece.cell_offsets.push(piece.ranges.len() as u32);
                if let Some(h) = self.hashes.get(cell) {
                    piece.hashes.push(*h);
                }
            }
        }
        Some(piece)
    }
}

/// How stage 1 makes the lists.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ListMode {
    /// No skipping: one list per tile covering the whole ray (the reference mode).
    Whole,
    /// One exactly traced ray per pixel.
    PerPixel,
    /// Corner rays of k×k subtiles, k a power of two dividing [`TILE`].
    Approximate { k: usize },
}

/// Tiles of a `width`×`height` image in Z (Morton) order: (tile index, x0, y0).
pub fn tiles_in_z_order(width: usize, height: usize) -> Vec<(usize, usize)> {
    let (tw, th) = (width.div_ceil(TILE), height.div_ceil(TILE));
    let side = tw.max(th).next_power_of_two();
    let mut out = Vec::with_capacity(tw * th);
    for m in 0..side * side {
        let (mut x, mut y) = (0usize, 0usize);
        for b in 0..usize::BITS as usize / 2 {
            x |= ((m >> (2 * b)) & 1) << b;
            y |= ((m >> (2 * b + 1)) & 1) << b;
        }
        if x < tw && y < th {
            out.push((x * TILE, y * TILE));
        }
    }
    out
}

/// Slab test of a ray against a box; returns (t_enter, t_exit) if they overlap.
#[inline]
pub fn ray_box(o: Vec3, inv_d: Vec3, lo: Vec3, hi: Vec3) -> Option<(f64, f64)> {
    let mut t0 = f64::NEG_INFINITY;
    let mut t1 = f64::INFINITY;
    for a in 0..3 {
        if inv_d[a].is_infinite() {
            if o[a] < lo[a] || o[a] > hi[a] {
                return None;
            }
        } else {
            let ta = (lo[a] - o[a]) * inv_d[a];
            let tb = (hi[a] - o[a]) * inv_d[a];
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

#[inline]
pub fn inverse(d: Vec3) -> Vec3 {
    [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]]
}

/// A traced ray: merged [t0, t1] intervals (world arc length) and the leaves met.
#[derive(Debug, Clone, Default)]
pub struct TracedRay {
    pub intervals: Vec<(f64, f64)>,
    pub hash: Option<Box<LeafHash>>,
}

/// Stage 1 for one frame.
#[derive(Debug)]
pub struct Stage1<'a> {
    pub tree: &'a MinMaxTree,
    pub rays: RayGen,
    pub world_from_voxel: WorldFromVoxel,
    pub step: f64,
    pub mode: ListMode,
    pub refining: bool,
    /// Leaf dilation in voxels (see the module docs).
    pub margin_voxels: f64,
    /// See [`MERGE_GAP_SAMPLES`].
    pub merge_gap: u32,
    /// Per tile (row-major over the image's tiles), whether some ray of it may meet a walk box
    /// ([`live_tiles`]); tiles that cannot get empty lists without a walk. `None`: every tile
    /// is traced.
    pub live_tiles: Option<Vec<bool>>,
    corners: Vec<Option<TracedRay>>,
    corner_cols: usize,
    grid: &'a LeafGrid,
    scratch: Vec<(f64, f64)>,
    /// A subtile's union of its corners' intervals (kept between tiles: no allocation each).
    union: Vec<(f64, f64)>,
}

/// Upper bound of the distance from the eye to the volume (for Proposition 1 and the margin).
pub fn far_distance(rays: &RayGen, wfv: &WorldFromVoxel, dims: [usize; 3]) -> f64 {
    let mut far: f64 = 0.0;
    for c in 0..8 {
        let v = [
            if c & 1 == 0 {
                0.0
            } else {
                (dims[0] - 1) as f64
            },
            if c & 2 == 0 {
                0.0
            } else {
                (dims[1] - 1) as f64
            },
            if c & 4 == 0 {
                0.0
            } else {
                (dims[2] - 1) as f64
            },
        ];
        let w = wfv.point(v);
        let d = crate::camera::sub(w, rays.eye);
        far = far.max(crate::camera::norm(d));
    }
    far
}

/// Proposition 1: the largest k (a power of two ≤ `k_max`) whose neighbouring corner rays stay
/// within one leaf of each other everywhere inside the volume; `None` when even neighbouring
/// pixels' rays drift further apart than that (then every pixel is traced).
pub fn choose_k(
    rays: &RayGen,
    wfv: &WorldFromVoxel,
    dims: [usize; 3],
    leaf_size: usize,
    k_max: usize,
) -> Option<usize> {
    let far = far_distance(rays, wfv, dims);
    let leaf = leaf_size as f64 * wfv.min_spacing();
    let mut k = k_max.clamp(1, TILE).next_power_of_two().min(TILE);
    while k > 1 && rays.ray_separation(k as f64, far) > leaf {
        k /= 2;
    }
    (rays.ray_separation(k as f64, far) <= leaf).then_some(k)
}

/// The leaf dilation, in voxels, that makes a k×k subtile's corner rays cover its pixel rays.
pub fn approximation_margin(
    rays: &RayGen,
    wfv: &WorldFromVoxel,
    dims: [usize; 3],
    k: usize,
) -> f64 {
    let far = far_distance(rays, wfv, dims);
    rays.ray_separation(k as f64 / std::f64::consts::SQRT_2, far) / wfv.min_spacing() * (1.0 + 1e-9)
}

impl<'a> Stage1<'a> {
    pub fn new(
        tree: &'a MinMaxTree,
        grid: &'a LeafGrid,
        rays: RayGen,
        world_from_voxel: WorldFromVoxel,
        step: f64,
        mode: ListMode,
        refining: bool,
    ) -> Self {
        // Rounding slack so samples on a leaf face are never lost to floating point.
        let eps = 1e-3;
        let (margin_voxels, corner_cols, n_corners) = match mode {
            ListMode::Approximate { k } => {
                let m = approximation_margin(&rays, &world_from_voxel, tree.volume_dims, k);
                let cols = rays.width.div_ceil(TILE) * TILE / k + 1;
                let rows = rays.height.div_ceil(TILE) * TILE / k + 1;
                (m + eps, cols, cols * rows)
            }
            _ => (eps, 0, 0),
        };
        Self {
            tree,
            rays,
            world_from_voxel,
            step,
            mode,
            refining: refining && matches!(mode, ListMode::Approximate { .. }),
            margin_voxels,
            merge_gap: MERGE_GAP_SAMPLES,
            live_tiles: live_tiles(&rays, &world_from_voxel, grid),
            corners: vec![None; n_corners],
            corner_cols,
            grid,
            scratch: Vec::new(),
            union: Vec::new(),
        }
    }

    /// Traces one ray through the classified leaf grid.
    pub fn trace(&mut self, px: f64, py: f64, with_hash: bool) -> TracedRay {
        let (o_w, d_w) = self.rays.ray_in_world(px, py);
        let o = self.world_from_voxel.voxel_from_world_point(o_w);
        let d = self.world_from_voxel.voxel_from_world_dir(d_w);
        let mut hash = with_hash.then(|| Box::new([0u32; HASH_WORDS]));
        self.scratch.clear();
        self.grid.walk(
            o,
            d,
            self.margin_voxels,
            &mut self.scratch,
            hash.as_deref_mut(),
        );
        let intervals = merge_intervals(&mut self.scratch);
        TracedRay { intervals, hash }
    }

    fn corner(&mut self, cx: usize, cy: usize, k: usize, traced: &mut u32) -> &TracedRay {
        let i = cy * self.corner_cols + cx;
        if self.corners[i].is_none() {
            let with_hash = self.refining;
            let r = self.trace((cx * k) as f64, (cy * k) as f64, with_hash);
            self.corners[i] = Some(r);
            *traced += 1;
        }
        self.corners[i].as_ref().unwrap_or_else(|| unreachable!())
    }

    /// Whether every ray stage 1 would trace for the tile at (x0, y0) misses the walk boxes.
    fn culled(&self, x0: usize, y0: usize) -> bool {
        let Some(live) = &self.live_tiles else {
            return false;
        };
        let cols = self.rays.width.div_ceil(TILE);
        !live
            .get((y0 / TILE) * cols + x0 / TILE)
            .copied()
            .unwrap_or(true)
    }

    /// Builds the work of the tile at pixel (x0, y0).
    pub fn tile(&mut self, index: usize, x0: usize, y0: usize) -> TileWork {
        let width = TILE.min(self.rays.width - x0);
        let height = TILE.min(self.rays.height - y0);
        let mut work = TileWork {
            index,
            x0,
            y0,
            width,
            height,
            cell: TILE,
            cells_per_row: 1,
            cell_offsets: vec![0],
            ranges: Vec::new(),
            hashes: Vec::new(),
            traced_rays: 0,
            bricks: Vec::new(),
        };
        match self.mode {
            ListMode::Whole => {
                work.ranges.push([0, u32::MAX]);
                work.cell_offsets.push(1);
            }
            ListMode::PerPixel => {
                work.cell = 1;
                work.cells_per_row = width;
                if self.culled(x0, y0) {
                    work.cell_offsets.resize(width * height + 1, 0);
                    return work;
                }
                for py in y0..y0 + height {
                    for px in x0..x0 + width {
                        let r = self.trace(px as f64 + 0.5, py as f64 + 0.5, false);
                        work.traced_rays += 1;
                        push_ranges(&r.intervals, self.step, 0, &mut work.ranges);
                        work.cell_offsets.push(work.ranges.len() as u32);
                    }
                }
            }
            ListMode::Approximate { k } => {
                work.cell = k;
                work.cells_per_row = width.div_ceil(k);
                let rows = height.div_ceil(k);
                if self.culled(x0, y0) {
                    // Every cell empty, no walk (hash tables all clear when refining).
                    let cells = work.cells_per_row * rows;
                    work.cell_offsets.resize(cells + 1, 0);
                    if self.refining {
                        work.hashes = vec![[0u32; HASH_WORDS]; cells];
                    }
                    return work;
                }
                let mut traced = 0;
                let mut union = std::mem::take(&mut self.union);
                for sy in 0..rows {
                    for sx in 0..work.cells_per_row {
                        let (cx, cy) = (x0 / k + sx, y0 / k + sy);
                        union.clear();
                        let mut hash = [0u32; HASH_WORDS];
                        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                            let r = self.corner(cx + dx, cy + dy, k, &mut traced);
                            union.extend_from_slice(&r.intervals);
                            if let Some(h) = &r.hash {
                                for (a, b) in hash.iter_mut().zip(h.iter()) {
                                    *a |= b;
                                }
                            }
                        }
                        merge_in_place(&mut union);
                        push_ranges(&union, self.step, self.merge_gap, &mut work.ranges);
                        work.cell_offsets.push(work.ranges.len() as u32);
                        if self.refining {
                            work.hashes.push(hash);
                        }
                    }
                }
                work.traced_rays = traced;
                self.union = union;
            }
        }
        work
    }
}

/// Which tiles have a ray that may meet one of the leaf grid's walk boxes (any other ray's
/// walk finds nothing, so its lists are empty). A tile's rays (corner rays at multiples of k,
/// or pixel centres) have image points in `[x0, x0 + TILE] × [y0, y0 + TILE]`; a ray meets a
/// box only in front of the eye, where the central (or parallel) projection of the box is the
/// hull of its corners' image points: each box marks the tiles that its corners' bounding
/// rectangle, with two pixels of slack for rounding, overlaps. `None` (no culling) when a box
/// corner is not in front of a perspective eye.
fn live_tiles(rays: &RayGen, wfv: &WorldFromVoxel, grid: &LeafGrid) -> Option<Vec<bool>> {
    const SLACK_PIXELS: f64 = 2.0;
    let (cols, rows) = (rays.width.div_ceil(TILE), rays.height.div_ceil(TILE));
    let mut live = vec![false; cols * rows];
    let t = TILE as f64;
    for (lo, hi) in grid.walk_boxes() {
        let mut r = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        for c in 0..8 {
            let v = [0, 1, 2].map(|a| if c >> a & 1 == 0 { lo[a] } else { hi[a] });
            let (px, py) = rays.image_point(wfv.point(v))?;
            if !(px.is_finite() && py.is_finite()) {
                return None;
            }
            r = [r[0].min(px), r[1].max(px), r[2].min(py), r[3].max(py)];
        }
        let [x_min, x_max, y_min, y_max] = [
            r[0] - SLACK_PIXELS,
            r[1] + SLACK_PIXELS,
            r[2] - SLACK_PIXELS,
            r[3] + SLACK_PIXELS,
        ];
        // Tiles with x0 + TILE >= x_min and x0 <= x_max (likewise in y); none when the
        // rectangle lies outside the image.
        let span = |lo: f64, hi: f64, n: usize| {
            let first = ((lo - t) / t).ceil().max(0.0);
            let last = (hi / t).floor().min(n as f64 - 1.0);
            (first <= last).then_some((first as usize, last as usize))
        };
        let (Some((tx0, tx1)), Some((ty0, ty1))) =
            (span(x_min, x_max, cols), span(y_min, y_max, rows))
        else {
            continue;
        };
        for ty in ty0..=ty1 {
            live[ty * cols + tx0..=ty * cols + tx1].fill(true);
        }
    }
    Some(live)
}

/// Sorts and merges overlapping intervals (consumes `v`'s contents).
pub fn merge_intervals(v: &mut Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    merge_in_place(v);
    let out = v.clone();
    v.clear();
    out
}

/// Sorts `v` and merges its overlapping intervals in place (no allocation: stage 1 merges a
/// list per traced ray and per subtile).
pub fn merge_in_place(v: &mut Vec<(f64, f64)>) {
    v.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
    let mut n = 0;
    for i in 0..v.len() {
        let (a, b) = v[i];
        if n > 0 && a <= v[n - 1].1 {
            v[n - 1].1 = v[n - 1].1.max(b);
        } else {
            v[n] = (a, b);
            n += 1;
        }
    }
    v.truncate(n);
}

/// Ranges closer than this many samples are joined: stepping through a short gap (whose empty
/// leaves refining jumps anyway) is cheaper for a SIMD lane than switching ranges.
pub const MERGE_GAP_SAMPLES: u32 = 8;

/// Appends the inclusive sample-index ranges of merged intervals, joining ranges less than
/// `gap` samples apart (0: only touching ones).
pub fn push_ranges(intervals: &[(f64, f64)], step: f64, gap: u32, out: &mut Vec<[u32; 2]>) {
    let start = out.len();
    for &(a, b) in intervals {
        let k0 = (a / step).ceil().max(0.0);
        let k1 = (b / step).floor();
        if k1 < k0 {
            continue;
        }
        let (k0, k1) = (
            k0.min(u32::MAX as f64) as u32,
            k1.min(u32::MAX as f64) as u32,
        );
        if out.len() > start {
            let last = out.last_mut().unwrap_or_else(|| unreachable!());
            if k0 <= last[1].saturating_add(1).saturating_add(gap) {
                last[1] = last[1].max(k1);
                continue;
            }
        }
        out.push([k0, k1]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Culled tiles (image rectangle outside the walk box's projection) get exactly the lists
    /// tracing would give, for perspective and orthographic views from outside and inside.
    #[test]
    fn culled_tiles_equal_traced_ones() {
        use crate::camera::{Camera, Projection};
        let n = 48;
        let mut d = vec![0u8; n * n * n];
        for (x, y, z) in [(30, 12, 20), (31, 13, 20), (9, 40, 8)] {
            d[x + n * (y + n * z)] = 255;
        }
        let (tree, occ) = crate::leaf_grid::test_support::bright_voxels(&d, n);
        let dims = [n; 3];
        let mut seed = 11u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let wfv = WorldFromVoxel {
            origin: [0.0; 3],
            spacing: [1.0, 1.0, 1.5],
        };
        let (mut culled, mut tiles) = (0, 0);
        for list_level in [0, 1] {
            let grid = LeafGrid::new(&tree, &occ, list_level);
            for view in 0..40 {
                let dir = [rnd() - 0.5, rnd() - 0.5, rnd() - 0.5];
                let dist = (0.1 + 3.0 * rnd()) * n as f64 / crate::camera::norm(dir);
                let c = [24.0, 24.0, 36.0];
                let camera = Camera {
                    eye: [0, 1, 2].map(|a| c[a] + dist * dir[a]),
                    target: [0, 1, 2].map(|a| c[a] + 10.0 * (rnd() - 0.5)),
                    up: [rnd() - 0.5, rnd() - 0.5, 1.0],
                    projection: if view % 3 == 0 {
                        Projection::Orthographic {
                            height: 20.0 + 60.0 * rnd(),
                        }
                    } else {
                        Projection::Perspective {
                            fov_y_deg: 20.0 + 60.0 * rnd(),
                        }
                    },
                };
                let Ok(rays) = camera.ray_gen(72, 40) else {
                    continue;
                };
                let side = (8usize << list_level) as f64;
                for (mode, refining) in [
                    (ListMode::PerPixel, false),
                    (ListMode::Approximate { k: 2 }, false),
                    (ListMode::Approximate { k: 4 }, true),
                    (ListMode::Approximate { k: 8 }, false),
                ] {
                    if let ListMode::Approximate { k } = mode {
                        if approximation_margin(&rays, &wfv, dims, k) >= side {
                            continue;
                        }
                    }
                    let mut a = Stage1::new(&tree, &grid, rays, wfv, 0.7, mode, refining);
                    let mut b = Stage1::new(&tree, &grid, rays, wfv, 0.7, mode, refining);
                    b.live_tiles = None;
                    for (i, &(x0, y0)) in tiles_in_z_order(72, 40).iter().enumerate() {
                        culled += usize::from(a.culled(x0, y0));
                        tiles += 1;
                        let (wa, wb) = (a.tile(i, x0, y0), b.tile(i, x0, y0));
                        let what = format!("view {view} level {list_level} {mode:?} tile {i}");
                        assert_eq!(wa.ranges, wb.ranges, "{what}");
                        assert_eq!(wa.cell_offsets, wb.cell_offsets, "{what}");
                        assert_eq!(wa.hashes, wb.hashes, "{what}");
                        assert_eq!((wa.cell, wa.cells_per_row), (wb.cell, wb.cells_per_row));
                    }
                }
            }
        }
        // The views cull some tiles and trace others.
        assert!(culled > tiles / 20 && culled < tiles, "{culled} of {tiles}");
    }

    /// Pieces of a tile (halved at powers of two, recursively, as `frame::split_to_fit` cuts
    /// them) give each of their pixels the lists and hash table the whole tile gives it.
    #[test]
    fn tile_pieces_keep_each_pixels_lists() {
        use crate::camera::{Camera, Projection};
        let n = 40;
        let mut d = vec![0u8; n * n * n];
        for (i, v) in d.iter_mut().enumerate() {
            *v = if (i * 2_654_435_761) % 97 < 3 { 255 } else { 0 };
        }
        let (tree, occ) = crate::leaf_grid::test_support::bright_voxels(&d, n);
        let wfv = WorldFromVoxel {
            origin: [0.0; 3],
            spacing: [1.0; 3],
        };
        let grid = LeafGrid::new(&tree, &occ, 0);
        let camera = Camera {
            eye: [-30.0, -50.0, 70.0],
            target: [20.0; 3],
            up: [0.0, 0.0, 1.0],
            projection: Projection::Perspective { fov_y_deg: 40.0 },
        };
        let rays = camera.ray_gen(45, 37).unwrap();
        let mut pieces_checked = 0;
        for (mode, refining) in [
            (ListMode::PerPixel, false),
            (ListMode::Approximate { k: 2 }, true),
            (ListMode::Approximate { k: 8 }, false),
            (ListMode::Approximate { k: 16 }, true),
            (ListMode::Whole, false),
        ] {
            let mut st = Stage1::new(&tree, &grid, rays, wfv, 0.9, mode, refining);
            for (i, &(x0, y0)) in tiles_in_z_order(45, 37).iter().enumerate() {
                let whole = st.tile(i, x0, y0);
                // Every piece of every halving depth.
                let mut todo = vec![(0, 0, whole.width, whole.height)];
                while let Some((dx, dy, w, h)) = todo.pop() {
                    let piece = whole.piece(dx, dy, w, h).expect("aligned piece");
                    pieces_checked += 1;
                    for py in piece.y0..piece.y0 + h {
                        for px in piece.x0..piece.x0 + w {
                            let (a, b) = (whole.cell_of(px, py), piece.cell_of(px, py));
                            let lists = |t: &TileWork, c: usize| {
                                t.ranges[t.cell_offsets[c] as usize..t.cell_offsets[c + 1] as usize]
                                    .to_vec()
                            };
                            assert_eq!(lists(&whole, a), lists(&piece, b), "{mode:?} {px},{py}");
                            assert_eq!(whole.hashes.get(a), piece.hashes.get(b));
                        }
                    }
                    let half = |n: usize| if n > 1 { n.next_power_of_two() / 2 } else { n };
                    let (hw, hh) = (half(w), half(h));
                    if w > 1 || h > 1 {
                        for (ey, eh) in [(0, hh), (hh, h - hh)] {
                            for (ex, ew) in [(0, hw), (hw, w - hw)] {
                                if ew > 0 && eh > 0 && (ew, eh) != (w, h) {
                                    todo.push((dx + ex, dy + ey, ew, eh));
                                }
                            }
                        }
                    }
                }
                // Out of the tile, or across a cell corner it does not start on: refused.
                assert!(whole.piece(0, 0, whole.width + 1, 1).is_none());
                if whole.cell == 8 && whole.width == 16 {
                    assert!(whole.piece(4, 0, 8, 1).is_none());
                }
            }
        }
        assert!(pieces_checked > 1000, "{pieces_checked}");
    }

    #[test]
    fn z_order_covers_every_tile_once() {
        let t = tiles_in_z_order(100, 40);
        assert_eq!(t.len(), 7 * 3);
        let mut s = t.clone();
        s.sort();
        s.dedup();
        assert_eq!(s.len(), t.len());
        assert_eq!(&t[..4], &[(0, 0), (16, 0), (0, 16), (16, 16)]);
    }

    #[test]
    fn intervals_and_ranges() {
        let mut v = vec![(5.0, 6.0), (0.5, 2.0), (1.5, 3.0), (6.0, 6.2)];
        assert_eq!(merge_intervals(&mut v), vec![(0.5, 3.0), (5.0, 6.2)]);
        let mut r = Vec::new();
        push_ranges(
            &[(0.5, 3.0), (3.2, 3.9), (4.0, 4.5), (7.1, 7.2), (8.0, 9.0)],
            1.0,
            0,
            &mut r,
        );
        // [1,3], [4,4] touches → [1,4]; (3.2,3.9) holds no sample; (7.1,7.2) none.
        assert_eq!(r, vec![[1, 4], [8, 9]]);
        let mut r = Vec::new();
        push_ranges(&[(0.5, 3.0), (8.0, 9.0), (20.0, 21.0)], 1.0, 4, &mut r);
        assert_eq!(r, vec![[1, 9], [20, 21]]);
    }

    #[test]
    fn ray_box_hits_and_misses() {
        let inv = inverse([1.0, 0.0, 0.0]);
        assert_eq!(
            ray_box([-1.0, 0.5, 0.5], inv, [0.0; 3], [1.0; 3]),
            Some((1.0, 2.0))
        );
        assert_eq!(ray_box([-1.0, 1.5, 0.5], inv, [0.0; 3], [1.0; 3]), None);
    }
}
