//! `bricks`: the layout whose blocks are the leaves of an isosurface index (dissertation §4.2).
//!
//! A 4-D `(t, z, y, x)` field is cut into temporal regions, one array `bricks_r{i}` each (axis 0
//! maps with an offset). Inner chunks are 3-D bricks of one time step, `(1, cz, cy, cx)`; a
//! region's index leaf is `s_t` consecutive steps of one brick. Chunks are ordered `(t // s_t, z,
//! y, x, t mod s_t)`: the `s_t` steps of a leaf are adjacent on disk, leaves follow in `(t, z, y,
//! x)` order, so fetching the active leaves of a query is a few long runs. Chunks of one step
//! (rather than one 4-D chunk per leaf) let a cut at one time step read only that step, as §4.3
//! expects from its 3-D disk pages, and keep each chunk one disk page for any Zarr reader.
//!
//! A 3-D field is one array `bricks` of `(cz, cy, cx)` chunks in C order.

use serde_json::json;
use voxcast_grid::shape::num_elements;
use voxcast_grid::{AxisMap, ChunkOrder};

use super::{describe_arrays, LayoutPlan};
use crate::array_spec::{ArraySpec, MAX_CHUNKS_PER_SHARD};
use crate::dtype::DataType;
use crate::error::{Result, StoreError};

/// One temporal region: steps `[start, end)`, leaves of `steps` time steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Region {
    pub start: u64,
    pub end: u64,
    pub steps: u64,
}

/// Checks that `regions` tile `[0, nt)` with positive leaf lengths.
pub fn check_regions(regions: &[Region], nt: u64) -> Result<()> {
    let mut next = 0;
    for r in regions {
        if r.start != next || r.end <= r.start || r.steps == 0 {
            return Err(StoreError::invalid(format!(
                "temporal regions must tile the time axis in order with leaves of at least one step; got {r:?} after step {next}"
            )));
        }
        next = r.end;
    }
    if next != nt {
        return Err(StoreError::invalid(format!(
            "temporal regions end at step {next}, the time axis has {nt} steps"
        )));
    }
    Ok(())
}

/// Shard shape (in chunks) of a region: `steps` along t, then as much of x, y, z as fits.
fn shard_chunks(grid: &[u64], steps: u64) -> Vec<u64> {
    let mut shard = vec![1u64; grid.len()];
    shard[0] = steps.min(grid[0]).max(1);
    let mut product = shard[0];
    for a in (1..grid.len()).rev() {
        let room = (MAX_CHUNKS_PER_SHARD / product).max(1);
        shard[a] = grid[a].min(room);
        product *= shard[a];
    }
    shard
}

pub fn plan(
    shape: &[u64],
    dtype: DataType,
    regions: &[Region],
    cell: &[u64],
    kind: &str,
) -> Result<LayoutPlan> {
    let n = shape.len();
    if !(n == 3 || n == 4) {
        return Err(StoreError::invalid(format!(
            "the bricks layout stores 3-D or 4-D fields, got {n} axes"
        )));
    }
    if cell.len() != 3 || cell.contains(&0) {
        return Err(StoreError::invalid(format!(
            "brick shape needs three positive extents (z, y, x), got {cell:?}"
        )));
    }
    let spatial = &shape[n - 3..];
    let cell: Vec<u64> = cell.iter().zip(spatial).map(|(&c, &s)| c.min(s)).collect();
    let mut arrays = Vec::new();
    if n == 3 {
        let grid: Vec<u64> = spatial
            .iter()
            .zip(&cell)
            .map(|(&s, &c)| s.div_ceil(c))
            .collect();
        let order = ChunkOrder::c_order(3);
        arrays.push(ArraySpec {
            name: "bricks".into(),
            dtype,
            shape: shape.to_vec(),
            chunk: cell.clone(),
            shard_chunks: super::default_shards(&grid, &order),
            order,
            maps: vec![AxisMap::Identity; 3],
            code: None,
        });
    } else {
        check_regions(regions, shape[0])?;
        for (i, r) in regions.iter().enumerate() {
            let rshape = vec![r.end - r.start, shape[1], shape[2], shape[3]];
            let chunk = vec![1, cell[0], cell[1], cell[2]];
            let grid: Vec<u64> = rshape
                .iter()
                .zip(&chunk)
                .map(|(&s, &c)| s.div_ceil(c))
                .collect();
            arrays.push(ArraySpec {
                name: format!("bricks_r{i}"),
                dtype,
                shard_chunks: shard_chunks(&grid, r.steps),
                shape: rshape,
                chunk,
                order: ChunkOrder::Lexicographic {
                    priority: vec![1, 2, 3, 0],
                },
                maps: vec![
                    AxisMap::Offset {
                        start: r.start,
                        len: r.end - r.start,
                    },
                    AxisMap::Identity,
                    AxisMap::Identity,
                    AxisMap::Identity,
                ],
                code: None,
            });
        }
    }
    debug_assert!(arrays
        .iter()
        .all(|a| num_elements(&a.shard_chunks) <= MAX_CHUNKS_PER_SHARD));
    let regions_json: Vec<[u64; 3]> = regions.iter().map(|r| [r.start, r.end, r.steps]).collect();
    Ok(LayoutPlan {
        description: json!({
            "name": "bricks",
            "index_kind": kind,
            "cell": cell,
            "regions": if n == 4 { json!(regions_json) } else { json!([]) },
            "arrays": describe_arrays(&arrays),
        }),
        interleave: if n == 4 {
            "temporal regions: array bricks_rI holds time steps [start, start+len) of the field (its axis-0 offset map), all of z, y, x".into()
        } else {
            "one array, bricks, equal to the field".into()
        },
        arrays,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regions_become_offset_arrays_with_leaf_shards() {
        let regions = [
            Region {
                start: 0,
                end: 10,
                steps: 4,
            },
            Region {
                start: 10,
                end: 12,
                steps: 1,
            },
        ];
        let p = plan(
            &[12, 40, 32, 32],
            DataType::U8,
            &regions,
            &[16, 16, 16],
            "ia",
        )
        .unwrap();
        assert_eq!(p.arrays.len(), 2);
        assert_eq!(p.arrays[0].shape, vec![10, 40, 32, 32]);
        assert_eq!(p.arrays[0].shard_chunks, vec![4, 3, 2, 2]);
        assert_eq!(p.arrays[1].shard_chunks[0], 1);
        assert!(plan(
            &[12, 40, 32, 32],
            DataType::U8,
            &regions[..1],
            &[16, 16, 16],
            "ia"
        )
        .is_err());
    }

    #[test]
    fn big_steps_split_shards_within_the_chunk_limit() {
        let s = shard_chunks(&[64, 128, 128, 128], 64);
        assert_eq!(s[0], 64);
        assert!(num_elements(&s) <= MAX_CHUNKS_PER_SHARD);
        assert_eq!(s[3], 128);
    }
}
