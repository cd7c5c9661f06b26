//! The min/max octree over bricks and its per-transfer-function classification.
//!
//! Leaves are `leaf_size`³ cells. A leaf's range covers its samples *including* the far face it
//! shares with its neighbours, so every trilinear sample inside the leaf lies in [min, max]. The
//! paper keeps only a max and rebuilds when the classification changes; keeping both bounds, a
//! leaf is empty for a transfer function iff no table entry between them is visible, so changing
//! the transfer function costs one pass over the (small) leaf grid, never over the volume.

use crate::transfer_function::Table;
use crate::volume::{Samples, Volume, ABSENT, BRICK_CELLS, BRICK_CELLS_SHIFT};

#[derive(Debug, Clone)]
pub struct MinMaxTree {
    pub leaf_size: usize,
    /// Per level (0 = leaves): node-grid dims (x, y, z).
    pub level_dims: Vec<[usize; 3]>,
    /// Per level: (min, max) in the sample domain, x fastest.
    pub ranges: Vec<Vec<(u16, u16)>>,
    pub volume_dims: [usize; 3],
}

/// Which nodes hold something visible under one transfer function.
#[derive(Debug, Clone)]
pub struct Occupancy {
    pub levels: Vec<Vec<bool>>,
    pub num_nonempty_leaves: usize,
}

/// (min, max) of leaf `l`'s samples [l·b, (l + 1)·b] per axis (clipped to the grid).
fn leaf_range(volume: &Volume, l: [usize; 3], b: usize) -> (u16, u16) {
    match &volume.samples {
        Samples::U8(v) => leaf_range_of(volume, v, l, b),
        Samples::U16(v) => leaf_range_of(volume, v, l, b),
    }
}

fn leaf_range_of<T: Copy + Into<u16>>(
    volume: &Volume,
    v: &[T],
    l: [usize; 3],
    b: usize,
) -> (u16, u16) {
    let d = volume.dims;
    let lo = l.map(|c| c * b);
    let hi = [0, 1, 2].map(|a| ((l[a] + 1) * b).min(d[a] - 1));
    // The bricks `index` picks for the leaf's first sample; the leaf lies in that brick when it
    // ends at or before the brick's far face on every axis (always, for leaves dividing 32).
    let in_one_brick = (0..3).all(|a| {
        let brick = (lo[a] >> BRICK_CELLS_SHIFT).min(volume.brick_dims[a] - 1);
        hi[a] - brick * BRICK_CELLS <= BRICK_CELLS
    });
    let extent = [0, 1, 2].map(|a| hi[a] - lo[a] + 1);
    if in_one_brick {
        let base = volume.index(lo[0], lo[1], lo[2]);
        strided_box_range(
            |i| v[i].into(),
            base,
            extent,
            [volume.row_y(), volume.row_z()],
            volume.absent,
        )
    } else {
        let mut r = (u16::MAX, 0u16);
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                for x in lo[0]..=hi[0] {
                    let s: u16 = v[volume.index(x, y, z)].into();
                    r = widen(r, s, volume.absent);
                }
            }
        }
        r
    }
}

/// `r` grown to hold sample `s`; with `absent`, [`ABSENT`] samples are left out (a leaf of
/// absent samples only keeps the empty range `(u16::MAX, 0)`, which classifies as empty).
#[inline(always)]
fn widen(r: (u16, u16), s: u16, absent: bool) -> (u16, u16) {
    // ABSENT is u16::MAX: it never lowers the min, and counts as 0 for the max.
    let top = if absent && s == ABSENT { 0 } else { s };
    (r.0.min(s), r.1.max(top))
}

/// (min, max) of the `extent` box of samples starting at element `base` of a brick whose y and
/// z strides are `rows` (`sample(i)`: element `i`), without [`ABSENT`] samples when `absent`.
/// The dense grid's leaves and the brick pool's (`PagedVolume::build_tree`) are both such
/// boxes.
pub(crate) fn strided_box_range(
    sample: impl Fn(usize) -> u16,
    base: usize,
    extent: [usize; 3],
    rows: [usize; 2],
    absent: bool,
) -> (u16, u16) {
    let mut r = (u16::MAX, 0u16);
    for z in 0..extent[2] {
        for y in 0..extent[1] {
            let row = base + y * rows[0] + z * rows[1];
            for i in row..row + extent[0] {
                r = widen(r, sample(i), absent);
            }
        }
    }
    r
}

impl MinMaxTree {
    /// The tree of a volume: each leaf's range from its own samples, on all cores (z slabs of
    /// leaves). A leaf of at most 32 cells lies in one brick of the brick-major volume with its
    /// far faces, so its rows are contiguous runs; larger leaves read sample by sample.
    pub fn build(volume: &Volume, leaf_size: usize) -> Self {
        let b = leaf_size.max(1);
        let d = volume.dims;
        let ld = [
            (d[0] - 1).div_ceil(b),
            (d[1] - 1).div_ceil(b),
            (d[2] - 1).div_ceil(b),
        ];
        let slab = ld[0] * ld[1];
        let mut leaves = vec![(u16::MAX, 0u16); slab * ld[2]];
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .clamp(1, ld[2]);
        let per = ld[2].div_ceil(threads) * slab;
        std::thread::scope(|s| {
            for (ci, chunk) in leaves.chunks_mut(per).enumerate() {
                s.spawn(move || {
                    for (j, e) in chunk.iter_mut().enumerate() {
                        let i = ci * per + j;
                        *e = leaf_range(volume, [i % ld[0], (i / ld[0]) % ld[1], i / slab], b);
                    }
                });
            }
        });
        Self::from_leaves(leaves, ld, b, d)
    }

    /// The tree over precomputed leaf ranges (x fastest over the `leaf_dims` grid).
    pub fn from_leaves(
        leaves: Vec<(u16, u16)>,
        ld: [usize; 3],
        leaf_size: usize,
        volume_dims: [usize; 3],
    ) -> Self {
        let mut level_dims = vec![ld];
        let mut ranges = vec![leaves];
        while level_dims[level_dims.len() - 1] != [1, 1, 1] {
            let pd = level_dims[level_dims.len() - 1];
            let nd = [pd[0].div_ceil(2), pd[1].div_ceil(2), pd[2].div_ceil(2)];
            let prev = &ranges[ranges.len() - 1];
            let mut next = vec![(u16::MAX, 0u16); nd[0] * nd[1] * nd[2]];
            for z in 0..pd[2] {
                for y in 0..pd[1] {
                    for x in 0..pd[0] {
                        let r = prev[x + pd[0] * (y + pd[1] * z)];
                        let e = &mut next[x / 2 + nd[0] * (y / 2 + nd[1] * (z / 2))];
                        e.0 = e.0.min(r.0);
                        e.1 = e.1.max(r.1);
                    }
                }
            }
            level_dims.push(nd);
            ranges.push(next);
        }
        Self {
            leaf_size,
            level_dims,
            ranges,
            volume_dims,
        }
    }

    pub fn num_levels(&self) -> usize {
        self.level_dims.len()
    }

    /// Voxel-space box [lo, hi] of node `c` at `level` (clipped to the sample domain).
    pub fn node_box(&self, level: usize, c: [usize; 3]) -> ([f64; 3], [f64; 3]) {
        let side = self.leaf_size << level;
        let mut lo = [0.0; 3];
        let mut hi = [0.0; 3];
        for a in 0..3 {
            lo[a] = (c[a] * side) as f64;
            hi[a] = ((c[a] + 1) * side).min(self.volume_dims[a] - 1) as f64;
        }
        (lo, hi)
    }

    pub fn classify(&self, table: &Table) -> Occupancy {
        let mut levels: Vec<Vec<bool>> = Vec::with_capacity(self.ranges.len());
        let leaves: Vec<bool> = self.ranges[0]
            .iter()
            .map(|&(lo, hi)| lo <= hi && table.max_alpha(lo as f32, hi as f32) > 0.0)
            .collect();
        let num_nonempty_leaves = leaves.iter().filter(|&&b| b).count();
        levels.push(leaves);
        for l in 1..self.ranges.len() {
            let (pd, nd) = (self.level_dims[l - 1], self.level_dims[l]);
            let prev = &levels[l - 1];
            let mut next = vec![false; nd[0] * nd[1] * nd[2]];
            for z in 0..pd[2] {
                for y in 0..pd[1] {
                    for x in 0..pd[0] {
                        if prev[x + pd[0] * (y + pd[1] * z)] {
                            next[x / 2 + nd[0] * (y / 2 + nd[1] * (z / 2))] = true;
                        }
                    }
                }
            }
            levels.push(next);
        }
        Occupancy {
            levels,
            num_nonempty_leaves,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transfer_function::TransferFunction;

    fn volume(dims: [usize; 3], f: impl Fn(usize, usize, usize) -> u8) -> Volume {
        let mut d = Vec::new();
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    d.push(f(x, y, z));
                }
            }
        }
        Volume::from_slice(&d, dims, None).unwrap()
    }

    #[test]
    fn leaf_ranges_match_brute_force_with_shared_faces() {
        let dims = [21, 17, 9];
        let v = volume(dims, |x, y, z| ((x * 7 + y * 13 + z * 29) % 251) as u8);
        let t = MinMaxTree::build(&v, 4);
        assert_eq!(t.level_dims[0], [5, 4, 2]);
        check_leaves(&v, &t);
        assert_eq!(*t.level_dims.last().unwrap(), [1, 1, 1]);
        assert_eq!(t.ranges.last().unwrap()[0], (0, 250));
        // Several bricks per axis; leaves inside one brick, 24-cell leaves some of which cross
        // a brick face, and 64-cell leaves across bricks.
        let v = volume([70, 41, 35], |x, y, z| {
            ((x * 31 + y * 17 + z * 7) % 253) as u8
        });
        for leaf in [8, 16, 24, 64] {
            check_leaves(&v, &MinMaxTree::build(&v, leaf));
        }
    }

    fn check_leaves(v: &Volume, t: &MinMaxTree) {
        let ld = t.level_dims[0];
        for lz in 0..ld[2] {
            for ly in 0..ld[1] {
                for lx in 0..ld[0] {
                    let (lo, hi) = t.node_box(0, [lx, ly, lz]);
                    let mut mn = u16::MAX;
                    let mut mx = 0;
                    for z in lo[2] as usize..=hi[2] as usize {
                        for y in lo[1] as usize..=hi[1] as usize {
                            for x in lo[0] as usize..=hi[0] as usize {
                                let s = v.get(x, y, z) as u16;
                                mn = mn.min(s);
                                mx = mx.max(s);
                            }
                        }
                    }
                    assert_eq!(t.ranges[0][lx + ld[0] * (ly + ld[1] * lz)], (mn, mx));
                }
            }
        }
    }

    #[test]
    fn absent_samples_stay_out_of_leaf_ranges() {
        // 9³ samples, leaves of 4: x < 4 missing, one more missing sample at (6, 6, 6).
        let dims = [9, 9, 9];
        let mut d = Vec::new();
        for z in 0..9 {
            for y in 0..9 {
                for x in 0..9 {
                    let missing = x < 4 || (x, y, z) == (6, 6, 6);
                    d.push(if missing {
                        f32::NAN
                    } else {
                        (x + y + z) as f32
                    });
                }
            }
        }
        let v = Volume::from_slice_with(&d, dims, None, true).unwrap();
        let t = MinMaxTree::build(&v, 4);
        let code = |value: f32| ((value - 4.0) / 20.0 * f32::from(ABSENT - 1)).round() as u16;
        for lz in 0..2 {
            for ly in 0..2 {
                let leaf = |lx: usize| t.ranges[0][lx + 2 * (ly + 2 * lz)];
                // Leaves x 0..4 hold missing samples only, but their far face x = 4 is there.
                let (lo, hi) = (4 + 4 * ly + 4 * lz, 4 + 4 * (ly + 1) + 4 * (lz + 1));
                assert_eq!(leaf(0), (code(lo as f32), code(hi as f32)));
                let (lo, hi) = (4 + 4 * ly + 4 * lz, 8 + 4 * (ly + 1) + 4 * (lz + 1));
                assert_eq!(leaf(1), (code(lo as f32), code(hi as f32)));
            }
        }
        // A leaf of missing samples only has the empty range and is empty whatever the table.
        let mut all = vec![f32::NAN; 9 * 9 * 9];
        all[0] = 1.0;
        let v = Volume::from_slice_with(&all, dims, None, true).unwrap();
        let t = MinMaxTree::build(&v, 4);
        assert_eq!(t.ranges[0][7], (u16::MAX, 0));
        let tf = TransferFunction {
            opacity: vec![(0.0, 0.5)],
            color: vec![(0.0, [1.0; 3])],
            unit_distance: 1.0,
        };
        let table = Table::build(&tf, v.sample_max(), |s| v.value_of_sample(s), 1.0).unwrap();
        let occ = t.classify(&table);
        assert!(occ.levels[0][0] && !occ.levels[0][7]);
    }

    #[test]
    fn classification_follows_the_transfer_function() {
        let v = volume([17, 17, 17], |x, _, _| if x >= 12 { 200 } else { 10 });
        let tree = MinMaxTree::build(&v, 4);
        let tf = TransferFunction {
            opacity: vec![(0.0, 0.0), (100.0, 0.0), (150.0, 0.5)],
            color: vec![(0.0, [1.0; 3])],
            unit_distance: 1.0,
        };
        let table = Table::build(&tf, 255.0, |s| s, 1.0).unwrap();
        let occ = tree.classify(&table);
        // Leaves x in [8, 12] touch the face x = 12 (value 200) and must count as non-empty.
        for (i, &b) in occ.levels[0].iter().enumerate() {
            assert_eq!(b, i % 4 >= 2, "leaf {i}");
        }
        assert!(occ.levels.last().unwrap()[0]);
    }
}
