//! Storage orders of chunks inside one shard.
//!
//! A shard holds a grid of chunks (`grid[axis]` chunks along each axis, numpy axis order). A
//! [`ChunkOrder`] is a bijection between chunk coordinates and *ranks* `0..num_chunks`: the rank is the
//! chunk's position in the shard file. Zarr's shard index records each chunk's byte offset, so any
//! bijection is a valid Zarr shard; voxcast picks the one that keeps a query's chunks together.

use crate::shape::{c_linear, c_strides, for_each_coord, num_elements};

/// How the chunks of one shard are ordered on disk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ChunkOrder {
    /// Lexicographic order with an axis priority: `priority[0]` varies slowest, the last entry fastest.
    /// A slice across `priority[0]` is one contiguous run.
    Lexicographic { priority: Vec<usize> },
    /// Morton (Z-order) over chunk coordinates, axis 0 taking the most significant bit of each level.
    /// Grids that are not powers of two keep the relative order of the enclosing power-of-two curve.
    Morton,
}

impl ChunkOrder {
    /// C order (axis 0 slowest), the order numpy and tensorstore use.
    pub fn c_order(ndim: usize) -> Self {
        ChunkOrder::Lexicographic {
            priority: (0..ndim).collect(),
        }
    }

    /// Checks that a lexicographic priority is a permutation of `0..ndim`.
    pub fn validate(&self, ndim: usize) -> Result<(), String> {
        match self {
            ChunkOrder::Morton => Ok(()),
            ChunkOrder::Lexicographic { priority } => {
                let mut seen = vec![false; ndim];
                if priority.len() != ndim {
                    return Err(format!(
                        "priority {priority:?} must name each of {ndim} axes once"
                    ));
                }
                for &a in priority {
                    if a >= ndim || seen[a] {
                        return Err(format!(
                            "priority {priority:?} must name each of {ndim} axes once"
                        ));
                    }
                    seen[a] = true;
                }
                Ok(())
            }
        }
    }

    /// Short name for metadata and reports.
    pub fn name(&self) -> &'static str {
        match self {
            ChunkOrder::Lexicographic { .. } => "lexicographic",
            ChunkOrder::Morton => "morton",
        }
    }

    /// Rank of every chunk of `grid`, indexed by the chunk's C-order linear index.
    pub fn rank_table(&self, grid: &[u64]) -> Vec<u64> {
        let total = num_elements(grid) as usize;
        match self {
            ChunkOrder::Lexicographic { priority } => {
                let permuted: Vec<u64> = priority.iter().map(|&a| grid[a]).collect();
                let pstrides = c_strides(&permuted);
                let mut stride_of_axis = vec![0u64; grid.len()];
                for (pos, &a) in priority.iter().enumerate() {
                    stride_of_axis[a] = pstrides[pos];
                }
                let mut table = Vec::with_capacity(total);
                for_each_coord(grid, |c| {
                    table.push(c.iter().zip(&stride_of_axis).map(|(&x, &s)| x * s).sum());
                });
                table
            }
            ChunkOrder::Morton => {
                let mut keyed: Vec<(u128, u64)> = Vec::with_capacity(total);
                for_each_coord(grid, |c| keyed.push((morton_key(c), c_linear(c, grid))));
                keyed.sort_unstable_by_key(|&(k, _)| k);
                let mut table = vec![0u64; total];
                for (rank, &(_, linear)) in keyed.iter().enumerate() {
                    table[linear as usize] = rank as u64;
                }
                table
            }
        }
    }
}

/// Interleaves the bits of `coord` (axis 0 most significant within each bit level).
pub fn morton_key(coord: &[u64]) -> u128 {
    let n = coord.len();
    if n == 0 {
        return 0;
    }
    let bits = (128 / n).min(64);
    let mut key: u128 = 0;
    for bit in (0..bits).rev() {
        for &c in coord {
            key = (key << 1) | u128::from((c >> bit) & 1 == 1);
        }
    }
    key
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn is_permutation(table: &[u64]) -> bool {
        let mut seen = vec![false; table.len()];
        for &r in table {
            if r as usize >= table.len() || seen[r as usize] {
                return false;
            }
            seen[r as usize] = true;
        }
        true
    }

    #[test]
    fn morton_2d_power_of_two() {
        // The classic Z: (0,0) (0,1) (1,0) (1,1) along the first 2x2 block (axis 0 = row).
        let t = ChunkOrder::Morton.rank_table(&[2, 2]);
        assert_eq!(t, vec![0, 1, 2, 3]);
        let t = ChunkOrder::Morton.rank_table(&[4, 4]);
        // Row 0: (0,0)=0 (0,1)=1 (0,2)=4 (0,3)=5
        assert_eq!(&t[0..4], &[0, 1, 4, 5]);
    }

    #[test]
    fn lexicographic_priority_puts_first_axis_slowest() {
        // priority [1, 0] on a 2x3 grid: axis 1 slowest.
        let t = ChunkOrder::Lexicographic {
            priority: vec![1, 0],
        }
        .rank_table(&[2, 3]);
        // C-linear (0,0)(0,1)(0,2)(1,0)(1,1)(1,2) -> ranks 0,2,4,1,3,5
        assert_eq!(t, vec![0, 2, 4, 1, 3, 5]);
    }

    #[test]
    fn validate_rejects_bad_priority() {
        assert!(ChunkOrder::Lexicographic {
            priority: vec![0, 0]
        }
        .validate(2)
        .is_err());
        assert!(ChunkOrder::Lexicographic { priority: vec![0] }
            .validate(2)
            .is_err());
        assert!(ChunkOrder::Lexicographic {
            priority: vec![1, 0]
        }
        .validate(2)
        .is_ok());
    }

    proptest! {
        #[test]
        fn every_order_is_a_bijection(grid in proptest::collection::vec(1u64..7, 1..5), seed in 0u64..1000) {
            let n = grid.len();
            let mut priority: Vec<usize> = (0..n).collect();
            // a deterministic shuffle from the seed
            let mut s = seed;
            for i in (1..n).rev() { s = s.wrapping_mul(6364136223846793005).wrapping_add(1); priority.swap(i, (s >> 33) as usize % (i + 1)); }
            for order in [ChunkOrder::Morton, ChunkOrder::Lexicographic { priority }] {
                let t = order.rank_table(&grid);
                prop_assert_eq!(t.len() as u64, num_elements(&grid));
                prop_assert!(is_permutation(&t));
            }
        }
    }
}
