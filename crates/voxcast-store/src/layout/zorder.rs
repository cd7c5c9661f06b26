//! `zorder`: the dissertation's baseline — n-D supercells of about one page in Morton order.

use serde_json::json;
use voxcast_grid::{AxisMap, ChunkOrder};

use super::{default_shards, describe_arrays, page_cell, LayoutPlan};
use crate::array_spec::ArraySpec;
use crate::dtype::DataType;

pub fn plan(shape: &[u64], dtype: DataType, cell_bytes: u64) -> LayoutPlan {
    let n = shape.len();
    let axes: Vec<usize> = (0..n).collect();
    let chunk = page_cell(shape, &axes, (cell_bytes / dtype.size() as u64).max(1));
    let grid: Vec<u64> = shape
        .iter()
        .zip(&chunk)
        .map(|(&s, &c)| s.div_ceil(c))
        .collect();
    let order = ChunkOrder::Morton;
    let spec = ArraySpec {
        name: "data".into(),
        dtype,
        shape: shape.to_vec(),
        shard_chunks: default_shards(&grid, &order),
        chunk,
        order,
        maps: vec![AxisMap::Identity; n],
        code: None,
    };
    let arrays = vec![spec];
    LayoutPlan {
        description: json!({"name": "zorder", "cell_bytes": cell_bytes, "arrays": describe_arrays(&arrays)}),
        interleave: "one array, data, equal to the field".into(),
        arrays,
    }
}
