//! The min/max octree over bricks and its per-transfer-function classification.
//!
//! Leaves are `leaf_size`³ cells. A leaf's range covers its samples *including* the far face it
//! shares with its neighbours, so every trilinear sample inside the leaf lies in [min, max]. The
//! paper keeps only a max and rebuilds when the classification changes; keeping both bounds, a
//! leaf is empty for a transfer function iff no table entry between them is visible, so changing
//! the transfer function costs one pass over the (small) leaf grid, never over the volume.

use crate::transfer_function::Table;
use crate::volume::Volume;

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

impl MinMaxTree {
    pub fn build(volume: &Volume, leaf_size: usize) -> Self {
        let b = leaf_size.max(1);
        let d = volume.dims;
        let ld = [
            (d[0] - 1).div_ceil(b),
            (d[1] - 1).div_ceil(b),
            (d[2] - 1).div_ceil(b),
        ];
        let mut leaves = vec![(u16::MAX, 0u16); ld[0] * ld[1] * ld[2]];
        // One pass over the volume, x rows at a time; samples on a shared face go to both leaves.
        let row = |y: usize, z: usize, f: &mut dyn FnMut(usize, u16)| {
            volume.for_each_in_row(y, z, f);
        };
        let owners = |i: usize, n: usize| -> (usize, usize) {
            // Leaves whose inclusive sample range [l*b, (l+1)*b] contains sample i.
            let hi = (i / b).min(n - 1);
            let lo = if i.is_multiple_of(b) && i > 0 {
                i / b - 1
            } else {
                hi
            };
            (lo, hi)
        };
        let mut row_min = vec![u16::MAX; ld[0]];
        let mut row_max = vec![0u16; ld[0]];
        for z in 0..d[2] {
            let (z0, z1) = owners(z, ld[2]);
            for y in 0..d[1] {
                let (y0, y1) = owners(y, ld[1]);
                row_min.iter_mut().for_each(|m| *m = u16::MAX);
                row_max.iter_mut().for_each(|m| *m = 0);
                row(y, z, &mut |x, s| {
                    let (x0, x1) = owners(x, ld[0]);
                    for lx in [x0, x1] {
                        row_min[lx] = row_min[lx].min(s);
                        row_max[lx] = row_max[lx].max(s);
                    }
                });
                for lz in [z0, z1] {
                    for ly in [y0, y1] {
                        let base = ld[0] * (ly + ld[1] * lz);
                        for lx in 0..ld[0] {
                            let e = &mut leaves[base + lx];
                            e.0 = e.0.min(row_min[lx]);
                            e.1 = e.1.max(row_max[lx]);
                        }
                    }
                }
            }
        }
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
        let ld = t.level_dims[0];
        assert_eq!(ld, [5, 4, 2]);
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
        assert_eq!(*t.level_dims.last().unwrap(), [1, 1, 1]);
        assert_eq!(t.ranges.last().unwrap()[0], (0, 250));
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
