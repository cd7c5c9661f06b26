//! The classified leaf level of the min/max tree as a padded grid, and the leaf walk stage 1
//! traces rays with.
//!
//! A 3-D DDA (Amanatides–Woo) visits every leaf a ray crosses, on a grid padded by one ring of
//! (empty) leaves so that rays passing just outside the volume are walked too. Segments must cover
//! every point within `margin` (L∞, voxels, `margin < leaf_size`) of a non-empty leaf (see
//! [`crate::segment_lists`]); such a point lies in a visited leaf that is either non-empty itself
//! or a neighbour of a non-empty one, so the walk adds the visited interval of non-empty leaves and,
//! in empty leaves next to non-empty ones, the ray's intersection with those neighbours' dilated
//! boxes. Dense regions cost one step per leaf; empty space far from anything costs one step and a
//! bit test.
//!
//! Two savings, both exact: the walk runs only inside the occupied cells' bounding box grown by
//! one cell (fuel 512²: corner walks 1.11 → 0.65 ms a frame), and along a run of empty cells a
//! neighbour's box is tested once, when the step that brings it into the neighbourhood is taken,
//! so each cell after the first tests the 9 cells of the neighbourhood's new face instead of all
//! 27 (aneurism: 3.6 → 2.6 ms).

use crate::camera::Vec3;
use crate::minmax_tree::{MinMaxTree, Occupancy};
use crate::segment_lists::{inverse, ray_box, HASH_WORDS};

/// The bit of `LeafGrid::neighbours` for the cell itself (`around[13]` is the offset (0, 0, 0)):
/// the walk reads one word per cell.
const SELF_BIT: u32 = 1 << 13;

#[derive(Debug, Clone)]
pub struct LeafGrid {
    pub leaf_size: f64,
    /// Unpadded leaf-grid dims (x, y, z).
    pub dims: [usize; 3],
    /// Padded dims (`dims + 4`).
    pdims: [usize; 3],
    /// The 27 neighbourhood (self included) as (padded linear offset, cell offset).
    around: [Neighbour; 27],
    /// Per padded cell, bit j set when `around[j]` is occupied (0 on the outer ring, which the
    /// walk never visits); a cell is near something iff its mask is non-zero.
    neighbours: Vec<u32>,
    /// Per step axis and direction, the bits of `around` on the neighbourhood's new face.
    face_bits: [[u32; 2]; 3],
    /// Exact per-leaf occupancy, 1 bit per leaf, unpadded linear index (stage 2's refining map).
    pub bitmap: Vec<u64>,
    /// Cell bounds (inclusive, unpadded) of the occupied cells; `None` when there are none.
    occupied_bounds: Option<([usize; 3], [usize; 3])>,
    /// Per block of cells (see [`BLOCKS_PER_AXIS`]) holding occupied ones, their bounds (as
    /// above).
    occupied_blocks: Vec<([usize; 3], [usize; 3])>,
    /// Intersect rays with the dilated boxes of occupied neighbours exactly (`true`), or take
    /// whole empty leaves next to occupied ones (`false`, cheaper, coarser).
    pub exact: bool,
}

/// Blocks per axis, at most, whose occupied bounds [`LeafGrid::walk_boxes`] reports (each at
/// least 4 cells on edge): at most 512 boxes, so culling tiles against them costs a frame
/// microseconds whatever the volume's size.
pub const BLOCKS_PER_AXIS: usize = 8;

/// A neighbour cell as (offset in the padded linear index, offset in cells).
type Neighbour = (isize, [isize; 3]);

/// Appends [t0, t1], extending the last interval when they touch (consecutive leaves of a walk).
#[inline]
fn push_joined(out: &mut Vec<(f64, f64)>, t0: f64, t1: f64) {
    match out.last_mut() {
        Some(last) if last.1 == t0 => last.1 = t1,
        _ => out.push((t0, t1)),
    }
}

/// Appends [t0, t1], or widens the last interval to the union when the two overlap: the same
/// union after merging, with far fewer intervals to sort (a walk's neighbour boxes along a run
/// of cells overlap one another in t).
#[inline]
fn push_union(out: &mut Vec<(f64, f64)>, t0: f64, t1: f64) {
    match out.last_mut() {
        Some(last) if t0 <= last.1 && t1 >= last.0 => {
            last.0 = last.0.min(t0);
            last.1 = last.1.max(t1);
        }
        _ => out.push((t0, t1)),
    }
}

impl LeafGrid {
    /// The grid of tree level `level` (nodes of `leaf_size << level` cells); the bitmap is always
    /// of the leaves (level 0), which stage 2 skips at.
    pub fn new(tree: &MinMaxTree, occupancy: &Occupancy, level: usize) -> Self {
        let level = level.min(tree.num_levels() - 1);
        let dims = tree.level_dims[level];
        // Two rings: the walk visits the first, and its cells' neighbourhoods reach the second.
        let pdims = [dims[0] + 4, dims[1] + 4, dims[2] + 4];
        let n = pdims[0] * pdims[1] * pdims[2];
        let mut occupied = vec![false; n];
        let mut occupied_bounds: Option<([usize; 3], [usize; 3])> = None;
        let block = dims
            .iter()
            .map(|d| d.div_ceil(BLOCKS_PER_AXIS))
            .max()
            .unwrap_or(1)
            .max(4);
        let bdims = dims.map(|d| d.div_ceil(block));
        let mut blocks: Vec<Option<([usize; 3], [usize; 3])>> =
            vec![None; bdims[0] * bdims[1] * bdims[2]];
        let grow = |b: &mut Option<([usize; 3], [usize; 3])>, c: [usize; 3]| {
            let (lo, hi) = b.get_or_insert((c, c));
            for a in 0..3 {
                lo[a] = lo[a].min(c[a]);
                hi[a] = hi[a].max(c[a]);
            }
        };
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    if occupancy.levels[level][x + dims[0] * (y + dims[1] * z)] {
                        occupied[(x + 2) + pdims[0] * ((y + 2) + pdims[1] * (z + 2))] = true;
                        grow(&mut occupied_bounds, [x, y, z]);
                        let [bx, by, bz] = [x, y, z].map(|c| c / block);
                        grow(&mut blocks[bx + bdims[0] * (by + bdims[1] * bz)], [x, y, z]);
                    }
                }
            }
        }
        let occupied_blocks = blocks.into_iter().flatten().collect();
        let leaves = &occupancy.levels[0];
        let mut bitmap = vec![0u64; leaves.len().div_ceil(64)];
        for (i, _) in leaves.iter().enumerate().filter(|(_, &b)| b) {
            bitmap[i / 64] |= 1 << (i % 64);
        }
        let (sy, sz) = (pdims[0] as isize, (pdims[0] * pdims[1]) as isize);
        let mut around: [Neighbour; 27] = [(0, [0; 3]); 27];
        let mut face_bits = [[0u32; 2]; 3];
        let mut j = 0;
        for dz in -1..=1isize {
            for dy in -1..=1isize {
                for dx in -1..=1isize {
                    let d = [dx, dy, dz];
                    around[j] = (dx + dy * sy + dz * sz, d);
                    for (bits, &da) in face_bits.iter_mut().zip(&d) {
                        for (side, want) in [(0, -1), (1, 1)] {
                            if da == want {
                                bits[side] |= 1 << j;
                            }
                        }
                    }
                    j += 1;
                }
            }
        }
        debug_assert_eq!(around[SELF_BIT.trailing_zeros() as usize], (0, [0; 3]));
        let mut neighbours = vec![0u32; n];
        for z in 1..pdims[2] - 1 {
            for y in 1..pdims[1] - 1 {
                for x in 1..pdims[0] - 1 {
                    let i = x + pdims[0] * (y + pdims[1] * z);
                    let mut bits = 0u32;
                    for (j, &(off, _)) in around.iter().enumerate() {
                        if occupied[(i as isize + off) as usize] {
                            bits |= 1 << j;
                        }
                    }
                    neighbours[i] = bits;
                }
            }
        }
        Self {
            leaf_size: (tree.leaf_size << level) as f64,
            dims,
            pdims,
            around,
            neighbours,
            face_bits,
            bitmap,
            occupied_bounds,
            occupied_blocks,
            exact: true,
        }
    }

    /// Sets the hash bits of the occupied leaves around the (unpadded) cell at padded index `pi`.
    fn record_neighbours(&self, pi: usize, cell: [isize; 3], h: &mut [u32; HASH_WORDS]) {
        let mut bits = self.neighbours[pi];
        while bits != 0 {
            let (_, dc) = self.around[bits.trailing_zeros() as usize];
            bits &= bits - 1;
            let c = [cell[0] + dc[0], cell[1] + dc[1], cell[2] + dc[2]];
            let id = c[0] as usize + self.dims[0] * (c[1] as usize + self.dims[1] * c[2] as usize);
            let key = crate::segment_lists::leaf_hash(id as u32);
            h[(key >> 5) as usize] |= 1 << (key & 31);
        }
    }

    /// The box (voxel space) outside which a walk finds nothing: only cells next to occupied
    /// ones add anything, so walks run inside the occupied cells' bounds grown by one cell (in
    /// a sparse volume most corner rays miss it entirely). `None` when no cell is occupied.
    pub fn walk_box(&self) -> Option<(Vec3, Vec3)> {
        self.occupied_bounds.map(|b| self.grown(b))
    }

    /// Boxes (voxel space) whose union holds every point a walk can find anything at: per
    /// block of cells ([`BLOCKS_PER_AXIS`]), its occupied cells' bounds grown by one cell (a
    /// ray meets a cell next to an occupied one only inside them). Empty when nothing is
    /// occupied.
    pub fn walk_boxes(&self) -> impl Iterator<Item = (Vec3, Vec3)> + '_ {
        self.occupied_blocks.iter().map(|&b| self.grown(b))
    }

    /// Inclusive cell bounds grown by one cell, in voxels.
    fn grown(&self, (c_lo, c_hi): ([usize; 3], [usize; 3])) -> (Vec3, Vec3) {
        let b = self.leaf_size;
        (
            c_lo.map(|c| (c as f64 - 1.0) * b),
            c_hi.map(|c| (c as f64 + 2.0) * b),
        )
    }

    /// Walks the ray `o + t d` (voxel space; `t ≥ 0` is world arc length) and appends the raw
    /// intervals to `out` (unmerged). With `hash`, also records every occupied leaf in the
    /// 27-neighbourhood of each visited leaf near something (a superset of the leaves whose
    /// dilated box the ray meets).
    pub fn walk(
        &self,
        o: Vec3,
        d: Vec3,
        margin: f64,
        out: &mut Vec<(f64, f64)>,
        mut hash: Option<&mut [u32; HASH_WORDS]>,
    ) {
        let b = self.leaf_size;
        let inv = inverse(d);
        let Some((lo, hi)) = self.walk_box() else {
            return;
        };
        let Some((t_in, t_out)) = ray_box(o, inv, lo, hi) else {
            return;
        };
        if t_out < 0.0 {
            return;
        }
        let t_in = t_in.max(0.0);
        let p = [o[0] + t_in * d[0], o[1] + t_in * d[1], o[2] + t_in * d[2]];
        let mut cell = [0isize; 3];
        let mut t_max = [f64::INFINITY; 3];
        let mut t_delta = [f64::INFINITY; 3];
        let mut step = [0isize; 3];
        for a in 0..3 {
            let n = self.dims[a] as isize;
            cell[a] = ((p[a] / b).floor() as isize).clamp(-1, n);
            if d[a] > 0.0 {
                step[a] = 1;
                t_max[a] = ((cell[a] + 1) as f64 * b - o[a]) * inv[a];
                t_delta[a] = b * inv[a];
            } else if d[a] < 0.0 {
                step[a] = -1;
                t_max[a] = (cell[a] as f64 * b - o[a]) * inv[a];
                t_delta[a] = -b * inv[a];
            }
        }
        // The ray's interval in the slab of cell `c` along axis `a`, dilated by `margin`: what
        // `ray_box` computes for that axis (all of t, or nothing, when the ray runs parallel).
        let slab = |a: usize, c: isize| -> (f64, f64) {
            let lo = c as f64 * b - margin;
            let hi = (c + 1) as f64 * b + margin;
            if inv[a].is_infinite() {
                if o[a] < lo || o[a] > hi {
                    (f64::INFINITY, f64::NEG_INFINITY)
                } else {
                    (f64::NEG_INFINITY, f64::INFINITY)
                }
            } else {
                let ta = (lo - o[a]) * inv[a];
                let tb = (hi - o[a]) * inv[a];
                (ta.min(tb), ta.max(tb))
            }
        };
        let mut slabs = [[(0.0, 0.0); 3]; 3];
        let mut slabs_at = [isize::MIN; 3];
        let mut t = t_in;
        // Whether this cell's whole neighbourhood is untested (the first cell, or one after an
        // occupied cell); otherwise only the face the last step brought in is new.
        let mut whole = true;
        let mut came_from: (usize, usize) = (0, 0);
        // The padded index follows the cell with one add per step (cells stay in [-1, n], so
        // the padded coordinates stay in [1, n + 2]).
        let pstride = [
            1,
            self.pdims[0] as isize,
            (self.pdims[0] * self.pdims[1]) as isize,
        ];
        let dpi = [0, 1, 2].map(|a| step[a] * pstride[a]);
        let mut pi =
            ((cell[0] + 2) + pstride[1] * (cell[1] + 2) + pstride[2] * (cell[2] + 2)) as usize;
        loop {
            let a = if t_max[0] <= t_max[1] && t_max[0] <= t_max[2] {
                0
            } else if t_max[1] <= t_max[2] {
                1
            } else {
                2
            };
            let t_next = t_max[a].min(t_out);
            let near = self.neighbours[pi];
            let occupied = near & SELF_BIT != 0;
            if occupied {
                // Points near this leaf's neighbours but inside it are covered by this interval;
                // those outside it lie in other visited leaves, which test their own neighbours.
                push_joined(out, t, t_next);
                if let Some(h) = hash.as_deref_mut() {
                    self.record_neighbours(pi, cell, h);
                }
            } else if near != 0 && !self.exact {
                // The whole leaf: a superset of its points near occupied neighbours, which
                // refining then jumps over in stage 2 — one step here instead of 26 slab tests.
                push_joined(out, t, t_next);
                if let Some(h) = hash.as_deref_mut() {
                    self.record_neighbours(pi, cell, h);
                }
            } else if near != 0 {
                if let Some(h) = hash.as_deref_mut() {
                    self.record_neighbours(pi, cell, h);
                }
                // Each occupied neighbour's dilated box once per run of empty cells: its whole
                // stretch of the ray is added when it first enters the neighbourhood, so later
                // cells of the run test only the face their step brought in.
                let mut bits = near;
                if !whole {
                    bits &= self.face_bits[came_from.0][came_from.1];
                }
                // A dilated neighbour box is the product of one slab per axis, and the 27
                // neighbours share 3 slabs per axis: their ray intervals come once per axis and
                // offset (kept from the last near cell when the walk stayed on that slab row),
                // then each box is two max and two min (exact: the same products as a slab
                // test of the box, and max/min do not round).
                for a in 0..3 {
                    let c = cell[a];
                    let sl = &mut slabs[a];
                    match c.wrapping_sub(slabs_at[a]) {
                        0 => {}
                        1 => *sl = [sl[1], sl[2], slab(a, c + 1)],
                        -1 => *sl = [slab(a, c - 1), sl[0], sl[1]],
                        _ => *sl = [slab(a, c - 1), slab(a, c), slab(a, c + 1)],
                    }
                    slabs_at[a] = c;
                }
                while bits != 0 {
                    let (_, dc) = self.around[bits.trailing_zeros() as usize];
                    bits &= bits - 1;
                    let [s0, s1, s2] = [0, 1, 2].map(|a| slabs[a][(dc[a] + 1) as usize]);
                    let t0 = s0.0.max(s1.0).max(s2.0);
                    let t1 = s0.1.min(s1.1).min(s2.1);
                    if t0 <= t1 && t1 >= 0.0 {
                        push_union(out, t0.max(0.0), t1);
                    }
                }
            }
            // An occupied cell covers its own stretch but tests no neighbours, so the next empty
            // cell must test its whole neighbourhood.
            whole = occupied || (!self.exact && near != 0);
            if t_next >= t_out {
                break;
            }
            t = t_next;
            came_from = (a, usize::from(step[a] > 0));
            cell[a] += step[a];
            if cell[a] < -1 || cell[a] > self.dims[a] as isize {
                break;
            }
            pi = pi.wrapping_add_signed(dpi[a]);
            t_max[a] += t_delta[a];
        }
    }
}

#[cfg(test)]
pub(crate) mod test_support {
    use crate::minmax_tree::{MinMaxTree, Occupancy};
    use crate::transfer_function::{Table, TransferFunction};
    use crate::volume::Volume;

    /// The 8³-leaf tree of an n³ `u8` volume and its occupancy under a transfer function that
    /// sees only values above 200 (the tests' "bright voxels").
    pub(crate) fn bright_voxels(data: &[u8], n: usize) -> (MinMaxTree, Occupancy) {
        let vol = Volume::from_slice(data, [n, n, n], None).unwrap();
        let tree = MinMaxTree::build(&vol, 8);
        let tf = TransferFunction {
            opacity: vec![(0.0, 0.0), (200.0, 0.0), (255.0, 1.0)],
            color: vec![(0.0, [1.0; 3])],
            unit_distance: 1.0,
        };
        let table = Table::build(&tf, 255.0, |s| s, 1.0).unwrap();
        let occ = tree.classify(&table);
        (tree, occ)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn walk_covers_the_dilated_occupied_leaves_exactly_or_within_a_leaf() {
        // Sparse to dense occupancy, so that runs of empty cells follow occupied ones (where the
        // walk tests whole neighbourhoods again) as well as empty space.
        for (count, seed) in [(6, 3), (25, 5), (80, 7)] {
            walk_case(count, seed, 41);
        }
    }

    /// The walk's intervals must equal {t : dist∞(p(t), U) <= m} for `count` random occupied
    /// voxels in an n³ volume.
    fn walk_case(count: usize, seed: u64, n: usize) {
        let mut seed = seed;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut d = vec![0u8; n * n * n];
        for _ in 0..count {
            let c = [
                (rnd() * n as f64) as usize,
                (rnd() * n as f64) as usize,
                (rnd() * n as f64) as usize,
            ];
            d[c[0] + n * (c[1] + n * c[2])] = 255;
        }
        let (tree, occ) = test_support::bright_voxels(&d, n);
        let grid = LeafGrid::new(&tree, &occ, 0);
        let boxes: Vec<([f64; 3], [f64; 3])> = (0..occ.levels[0].len())
            .filter(|&i| occ.levels[0][i])
            .map(|i| {
                let ld = tree.level_dims[0];
                let c = [i % ld[0], (i / ld[0]) % ld[1], i / (ld[0] * ld[1])];
                let lo = [c[0] as f64 * 8.0, c[1] as f64 * 8.0, c[2] as f64 * 8.0];
                (lo, [lo[0] + 8.0, lo[1] + 8.0, lo[2] + 8.0])
            })
            .collect();
        assert!(!boxes.is_empty() && boxes.len() < occ.levels[0].len());
        for _ in 0..300 {
            let o = [
                rnd() * 80.0 - 20.0,
                rnd() * 80.0 - 20.0,
                rnd() * 80.0 - 20.0,
            ];
            let d = [rnd() - 0.5, rnd() - 0.5, rnd() - 0.5];
            let m = rnd() * 7.0;
            let mut raw = Vec::new();
            grid.walk(o, d, m, &mut raw, None);
            // The coarse walk covers at least the same and nothing beyond one leaf.
            let mut coarse_grid = grid.clone();
            coarse_grid.exact = false;
            let mut coarse = Vec::new();
            coarse_grid.walk(o, d, m, &mut coarse, None);
            for i in 0..2000 {
                let t = i as f64 * 0.1;
                let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                let dist = boxes
                    .iter()
                    .map(|(lo, hi)| {
                        (0..3)
                            .map(|a| (lo[a] - p[a]).max(p[a] - hi[a]).max(0.0))
                            .fold(0.0, f64::max)
                    })
                    .fold(f64::INFINITY, f64::min);
                let covered = raw.iter().any(|&(a, b)| a - 1e-9 <= t && t <= b + 1e-9);
                if dist < m - 1e-6 {
                    assert!(covered, "t {t} at distance {dist} < margin {m} not covered");
                }
                if dist > m + 1e-6 {
                    assert!(!covered, "t {t} at distance {dist} > margin {m} covered");
                }
                let in_coarse = coarse.iter().any(|&(a, b)| a - 1e-9 <= t && t <= b + 1e-9);
                if covered {
                    assert!(in_coarse, "t {t} covered exactly but not coarsely");
                }
                if dist > 8.0 + 1e-6 {
                    assert!(
                        !in_coarse,
                        "t {t} at distance {dist} > one leaf covered coarsely"
                    );
                }
            }
        }
    }
}
