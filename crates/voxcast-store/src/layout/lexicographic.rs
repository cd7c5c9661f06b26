//! `lexicographic`: the field in element-wise lexicographic order with an axis priority
//! (`priority[0]` slowest). Chunks are whole rows along the fastest priority axis, so the chunk order
//! is the element order; slicing across `priority[0]` is one run, across the last axis reads it all.

use serde_json::json;
use voxcast_grid::{AxisMap, ChunkOrder};

use super::{default_shards, describe_arrays, LayoutPlan};
use crate::array_spec::ArraySpec;
use crate::dtype::DataType;

pub fn plan(shape: &[u64], dtype: DataType, priority: &[usize]) -> LayoutPlan {
    let n = shape.len();
    let fastest = priority[n - 1];
    let mut chunk = vec![1u64; n];
    chunk[fastest] = shape[fastest];
    let order = ChunkOrder::Lexicographic {
        priority: priority.to_vec(),
    };
    let grid: Vec<u64> = shape
        .iter()
        .zip(&chunk)
        .map(|(&s, &c)| s.div_ceil(c))
        .collect();
    let spec = ArraySpec {
        name: "data".into(),
        dtype,
        shape: shape.to_vec(),
        chunk,
        shard_chunks: default_shards(&grid, &order),
        order,
        maps: vec![AxisMap::Identity; n],
        code: None,
    };
    let arrays = vec![spec];
    LayoutPlan {
        description: json!({"name": "lexicographic", "priority": priority, "arrays": describe_arrays(&arrays)}),
        interleave: "one array, data, equal to the field".into(),
        arrays,
    }
}
