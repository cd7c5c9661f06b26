//! `component`: the dissertation's component-based layout (§3.1–3.1.2) with page-sized supercells.
//! Type II: (n−1)-D supercells, lexicographic with its slicing axis slowest. Type III: n-D
//! supercells, lexicographic with its zero-bit axes first. Types I and IV: n-D supercells, Morton.

use serde_json::json;
use voxcast_grid::component::ComponentType;
use voxcast_grid::ChunkOrder;

use super::{
    align_to_maps, component_arrays, default_shards, describe_arrays, interleave_text, page_cell,
    LayoutPlan,
};
use crate::array_spec::ArraySpec;
use crate::dtype::DataType;

pub fn plan(shape: &[u64], dtype: DataType, k: u64, cell_bytes: u64) -> LayoutPlan {
    let n = shape.len();
    let elements = (cell_bytes / dtype.size() as u64).max(1);
    let mut arrays = Vec::new();
    for (code, maps, cshape) in component_arrays(shape, k) {
        let zeros = code.zero_axes();
        let ones: Vec<usize> = (0..n).filter(|a| !zeros.contains(a)).collect();
        let (mut chunk, order) = match code.kind() {
            ComponentType::II => {
                let j = zeros[0];
                let others: Vec<usize> = (0..n).filter(|&a| a != j).collect();
                let mut priority = vec![j];
                priority.extend(&others);
                (
                    page_cell(&cshape, &others, elements),
                    ChunkOrder::Lexicographic { priority },
                )
            }
            ComponentType::III => {
                let mut priority = zeros.clone();
                priority.extend(&ones);
                (
                    page_cell(&cshape, &(0..n).collect::<Vec<_>>(), elements),
                    ChunkOrder::Lexicographic { priority },
                )
            }
            ComponentType::I | ComponentType::IV => (
                page_cell(&cshape, &(0..n).collect::<Vec<_>>(), elements),
                ChunkOrder::Morton,
            ),
        };
        align_to_maps(&mut chunk, &cshape, &maps);
        let grid: Vec<u64> = cshape
            .iter()
            .zip(&chunk)
            .map(|(&s, &c)| s.div_ceil(c))
            .collect();
        arrays.push(ArraySpec {
            name: format!("c{}", code.label()),
            dtype,
            shard_chunks: default_shards(&grid, &order),
            shape: cshape,
            chunk,
            order,
            maps,
            code: Some(code.label()),
        });
    }
    LayoutPlan {
        description: json!({"name": "component", "k": k, "cell_bytes": cell_bytes, "arrays": describe_arrays(&arrays)}),
        interleave: interleave_text(k),
        arrays,
    }
}
