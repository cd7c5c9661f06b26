//! Layouts: how a field becomes one or more sharded Zarr arrays, and in what physical order.
//!
//! | name | arrays | chunk order |
//! |---|---|---|
//! | `lexicographic` | one, rows along the last priority axis | lexicographic with the priority |
//! | `zorder` | one, n-D supercells of ≈ 4 KiB | Morton |
//! | `component` | one per C-CODE component (§3.1) | Type II lexicographic (its axis slowest), III lexicographic (zero-bit axes first), I/IV Morton |
//! | `tuned` | the same components, supercells and orders chosen by the device model | lexicographic or Morton, per component |
//! | `bricks` | one per temporal region, 3-D brick chunks of one step | `(t // s_t, z, y, x, t mod s_t)`: index leaves contiguous |

pub mod bricks;
pub mod component;
pub mod lexicographic;
pub mod tuned;
pub mod zorder;

use serde_json::{json, Value};
use voxcast_grid::shape::{lcm, num_elements};
use voxcast_grid::{AxisMap, ChunkOrder};

use crate::array_spec::{ArraySpec, MAX_CHUNKS_PER_SHARD};
use crate::dtype::DataType;
use crate::error::{Result, StoreError};

/// Names `layout=` accepts.
pub const LAYOUTS: [&str; 5] = ["component", "tuned", "zorder", "lexicographic", "bricks"];

/// Supercell size of the paper's layouts: one 4 KiB disk page.
pub const PAGE_BYTES: u64 = 4096;

/// A layout request, as the user gives it.
#[derive(Debug, Clone)]
pub enum LayoutParams {
    Lexicographic {
        priority: Vec<usize>,
    },
    Zorder {
        cell_bytes: u64,
    },
    Component {
        k: u64,
        cell_bytes: u64,
    },
    /// `k_choices`: the k the user allows; the one with the best expected slice time is kept.
    Tuned {
        k_choices: Vec<u64>,
        options: tuned::TunedOptions,
    },
    /// Bricks of `cell` (z, y, x) per temporal region, for an index of `kind`.
    Bricks {
        regions: Vec<bricks::Region>,
        cell: Vec<u64>,
        kind: String,
    },
}

/// The outcome of planning: the arrays and the layout's description for the group attributes.
#[derive(Debug, Clone)]
pub struct LayoutPlan {
    pub arrays: Vec<ArraySpec>,
    pub description: Value,
    pub interleave: String,
}

/// Plans the arrays of `params` for a field of `shape`/`dtype`, such that conversion needs at most
/// `memory_bytes` for one tile of the input.
pub fn plan(
    shape: &[u64],
    dtype: DataType,
    params: &LayoutParams,
    memory_bytes: u64,
) -> Result<LayoutPlan> {
    let n = shape.len();
    if n == 0 || shape.contains(&0) {
        return Err(StoreError::invalid(format!(
            "cannot store a field of shape {shape:?}: every axis needs at least one sample"
        )));
    }
    let mut plan = match params {
        LayoutParams::Lexicographic { priority } => {
            ChunkOrder::Lexicographic {
                priority: priority.clone(),
            }
            .validate(n)
            .map_err(StoreError::invalid)?;
            lexicographic::plan(shape, dtype, priority)
        }
        LayoutParams::Zorder { cell_bytes } => zorder::plan(shape, dtype, *cell_bytes),
        LayoutParams::Component { k, cell_bytes } => {
            check_k(*k)?;
            component::plan(shape, dtype, *k, *cell_bytes)
        }
        LayoutParams::Tuned { k_choices, options } => {
            if k_choices.is_empty() {
                return Err(StoreError::invalid(
                    "the tuned layout needs at least one allowed k",
                ));
            }
            for &k in k_choices {
                check_k(k)?;
            }
            tuned::plan(shape, dtype, k_choices, options, memory_bytes)
        }
        LayoutParams::Bricks {
            regions,
            cell,
            kind,
        } => bricks::plan(shape, dtype, regions, cell, kind)?,
    };
    // The writer spends half the budget on a tile (see `StoreWriter::create`). Where supercells
    // span so much of axis 0 that a tile would not fit, thin them along axis 0.
    let step = |a: &ArraySpec| match a.maps[0] {
        AxisMap::Residue { k, nonzero: true } if k > 2 => k - 1,
        _ => 1,
    };
    let mut thinned = false;
    while 2 * min_tile_bytes(shape, dtype, &plan.arrays) > memory_bytes {
        let period = |a: &ArraySpec| {
            if a.chunk[0] >= a.shape[0] {
                shape[0]
            } else {
                a.maps[0].field_alignment(a.chunk[0])
            }
        };
        let Some(widest) = plan
            .arrays
            .iter_mut()
            .filter(|a| a.chunk[0] > step(a))
            .max_by_key(|a| period(a))
        else {
            break;
        };
        let st = step(widest);
        widest.chunk[0] = ((widest.chunk[0] / 2) / st).max(1) * st;
        let grid: Vec<u64> = widest
            .shape
            .iter()
            .zip(&widest.chunk)
            .map(|(&s, &c)| s.div_ceil(c))
            .collect();
        widest.shard_chunks = default_shards(&grid, &widest.order);
        thinned = true;
    }
    if thinned {
        if let Some(obj) = plan.description.as_object_mut() {
            obj.insert("arrays".into(), describe_arrays(&plan.arrays));
            obj.insert("thinned_for_memory".into(), Value::Bool(true));
        }
    }
    let need = 2 * min_tile_bytes(shape, dtype, &plan.arrays);
    if need > memory_bytes {
        return Err(StoreError::invalid(format!(
            "memory budget of {memory_bytes} bytes is too small for this layout: conversion needs at least {need} bytes"
        )));
    }
    Ok(plan)
}

fn check_k(k: u64) -> Result<()> {
    if k < 2 {
        return Err(StoreError::invalid(format!(
            "k must be at least 2, got {k}"
        )));
    }
    Ok(())
}

/// Power-of-two supercell of about `elements` elements over `axes` of an array of `shape`, bits handed
/// out round-robin from the fastest axis; other axes get extent 1. Axes whose whole length fits get
/// their length and pass their bits on.
pub fn page_cell(shape: &[u64], axes: &[usize], elements: u64) -> Vec<u64> {
    let mut cell = vec![1u64; shape.len()];
    let mut budget = elements.max(1);
    let mut active: Vec<usize> = axes
        .iter()
        .rev()
        .copied()
        .filter(|&a| shape[a] > 1)
        .collect();
    while budget >= 2 && !active.is_empty() {
        let mut next = Vec::new();
        for &a in &active {
            if budget < 2 {
                break;
            }
            if cell[a] * 2 >= shape[a] {
                // The axis is covered; its last doubling only pads.
                let grow = shape[a].div_ceil(cell[a]);
                cell[a] = shape[a];
                budget /= grow.max(1);
            } else {
                cell[a] *= 2;
                budget /= 2;
                next.push(a);
            }
        }
        active = next;
    }
    cell
}

/// Rounds chunk extents on `nonzero` residue axes to multiples of `k−1` so chunks tile whole
/// `k`-periods of the field (needed for streaming conversion), never beyond the axis length.
pub fn align_to_maps(cell: &mut [u64], shape: &[u64], maps: &[AxisMap]) {
    for a in 0..cell.len() {
        if let AxisMap::Residue { k, nonzero: true } = maps[a] {
            if cell[a] < shape[a] && k > 2 {
                cell[a] = cell[a].div_ceil(k - 1) * (k - 1);
            }
        }
        cell[a] = cell[a].clamp(1, shape[a].max(1));
    }
}

/// Shard shape in chunks: the whole array when it has at most [`MAX_CHUNKS_PER_SHARD`] chunks, else
/// slabs along the order's slowest axes (lexicographic) or equal power-of-two cubes (Morton).
pub fn default_shards(grid: &[u64], order: &ChunkOrder) -> Vec<u64> {
    if num_elements(grid) <= MAX_CHUNKS_PER_SHARD {
        return grid.to_vec();
    }
    match order {
        ChunkOrder::Lexicographic { priority } => {
            let mut shard = vec![1u64; grid.len()];
            let mut product = 1u64;
            for &a in priority.iter().rev() {
                if product * grid[a] <= MAX_CHUNKS_PER_SHARD {
                    shard[a] = grid[a];
                    product *= grid[a];
                } else {
                    shard[a] = (MAX_CHUNKS_PER_SHARD / product).max(1);
                    break;
                }
            }
            shard
        }
        ChunkOrder::Morton => {
            let bits = MAX_CHUNKS_PER_SHARD.trailing_zeros() as usize / grid.len();
            grid.iter().map(|&g| g.min(1u64 << bits)).collect()
        }
    }
}

/// Field-coordinate alignment of conversion tiles along each axis: a tile whose bounds are multiples
/// of it (or the field's end) holds whole chunks of every array.
pub fn tile_alignment(shape: &[u64], arrays: &[ArraySpec]) -> Vec<u64> {
    let mut align = vec![1u64; shape.len()];
    for spec in arrays {
        for a in 0..shape.len() {
            let need = if matches!(spec.maps[a], AxisMap::Offset { .. }) {
                // Regions start anywhere; their chunks along the offset axis are single steps.
                spec.chunk[a]
            } else if spec.chunk[a] >= spec.shape[a] {
                shape[a]
            } else {
                spec.maps[a].field_alignment(spec.chunk[a])
            };
            align[a] = lcm(align[a], need).min(shape[a]);
        }
    }
    align
}

/// Bytes of the smallest conversion tile: one alignment period along axis 0 by the full extent of
/// the others is what the writer uses when it fits; this is the floor below which nothing works.
pub fn min_tile_bytes(shape: &[u64], dtype: DataType, arrays: &[ArraySpec]) -> u64 {
    num_elements(&tile_alignment(shape, arrays)) * dtype.size() as u64
}

/// Tile shape for streaming conversion within `memory_bytes`: full trailing axes where possible,
/// whole alignment periods elsewhere.
pub fn tile_shape(
    shape: &[u64],
    dtype: DataType,
    arrays: &[ArraySpec],
    memory_bytes: u64,
) -> Vec<u64> {
    let align = tile_alignment(shape, arrays);
    let item = dtype.size() as u64;
    let mut tile = align.clone();
    // Grow trailing axes to the full extent first (contiguous source reads), then axis 0.
    for a in (0..shape.len()).rev() {
        let others: u64 = tile
            .iter()
            .enumerate()
            .filter(|&(b, _)| b != a)
            .map(|(_, &t)| t)
            .product::<u64>()
            * item;
        let fit = (memory_bytes / others.max(1)) / align[a] * align[a];
        tile[a] = fit.clamp(align[a], shape[a].max(align[a])).min(shape[a]);
        if tile[a] < shape[a] {
            break;
        }
    }
    tile
}

/// Maps of a component array, its shape, and its label.
pub fn component_arrays(
    shape: &[u64],
    k: u64,
) -> Vec<(voxcast_grid::ComponentCode, Vec<AxisMap>, Vec<u64>)> {
    voxcast_grid::ComponentCode::all(shape.len())
        .map(|code| {
            let maps = code.axis_maps(k);
            let cshape: Vec<u64> = maps.iter().zip(shape).map(|(m, &n)| m.len(n)).collect();
            (code, maps, cshape)
        })
        .filter(|(_, _, s)| !s.contains(&0))
        .collect()
}

pub(crate) fn interleave_text(k: u64) -> String {
    format!(
        "C-CODE components for k={k}: array cBITS holds the field points whose index along axis j is ≡ 0 mod {k} \
         where BITS[j]=='0' and ≢ 0 mod {k} where BITS[j]=='1'; along a '0' axis array index a is field index {k}*a, \
         along a '1' axis a is field index (a // {km1})*{k} + 1 + a % {km1}",
        km1 = k - 1
    )
}

pub(crate) fn describe_arrays(arrays: &[ArraySpec]) -> Value {
    Value::Array(
        arrays
            .iter()
            .map(|s| json!({"name": s.name, "chunk": s.chunk, "order": s.order.name(), "shard_chunks": s.shard_chunks}))
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn page_cells() {
        assert_eq!(
            page_cell(&[1000, 1000, 1000], &[0, 1, 2], 4096),
            vec![16, 16, 16]
        );
        assert_eq!(
            page_cell(&[1000, 1000, 1000], &[1, 2], 4096),
            vec![1, 64, 64]
        );
        // A short axis is covered whole and its bits move elsewhere.
        let c = page_cell(&[4, 1000, 1000], &[0, 1, 2], 4096);
        assert_eq!(c[0], 4);
        assert!(num_elements(&c) >= 4096 / 2 && num_elements(&c) <= 4096);
        assert_eq!(
            page_cell(&[1000, 1000, 1000, 1000], &[0, 1, 2, 3], 4096),
            vec![8, 8, 8, 8]
        );
    }

    #[test]
    fn shards_bound_chunk_count() {
        let grid = [2000u64, 2000, 10];
        let s = default_shards(&grid, &ChunkOrder::c_order(3));
        assert!(num_elements(&s) <= MAX_CHUNKS_PER_SHARD);
        assert_eq!(s[2], 10);
        let m = default_shards(&grid, &ChunkOrder::Morton);
        assert!(num_elements(&m) <= MAX_CHUNKS_PER_SHARD);
    }
}
