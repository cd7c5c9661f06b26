//! `tuned`: the component layout with supercell shapes and orders chosen for the device.
//!
//! A full-resolution slice along axis j at α ≡ 0 mod k needs every component whose bit j is 0. Each
//! component is its own file, so the modelled slice time is a sum over components and each component
//! is tuned alone: among supercell shapes (powers of two per axis, whole axes included) and chunk
//! orders, pick the one minimising Σ_j model(bytes_j, reads_j) over the axes that need it, where
//! bytes and reads are what [`crate::plan::coalesce`] would issue and `model` is the device profile
//! (`bytes / bandwidth + reads / iops`). Type II components are cut 1 thick along their axis and as
//! wide as allowed, so their slice (and the half-resolution slice) is one contiguous run. Nothing is
//! duplicated: it is still one C-CODE component per array.

use serde_json::json;
use voxcast_grid::component::ComponentType;
use voxcast_grid::shape::num_elements;
use voxcast_grid::{AxisMap, ChunkOrder};

use super::{align_to_maps, component_arrays, default_shards, describe_arrays, interleave_text, page_cell, LayoutPlan, PAGE_BYTES};
use crate::array_spec::ArraySpec;
use crate::device_model::DeviceProfile;
use crate::dtype::DataType;
use crate::plan::ReadPolicy;

/// Modelled seconds to read the chunks a slice across `axis` needs from one array stored in a
/// lexicographic order, under the reader's merge policy (closed form of what `coalesce` does on the
/// regular pattern: runs of `R` adjacent chunks every `M_axis · R` chunks).
pub fn lexicographic_slice_cost(
    shape: &[u64],
    cell: &[u64],
    priority: &[usize],
    axis: usize,
    cell_bytes: u64,
    profile: &DeviceProfile,
    policy: &ReadPolicy,
) -> (u64, u64, f64) {
    let grid: Vec<u64> = shape.iter().zip(cell).map(|(&s, &c)| s.div_ceil(c)).collect();
    let q = priority.iter().position(|&a| a == axis).unwrap_or(0);
    let run_chunks: u64 = priority[q + 1..].iter().map(|&a| grid[a]).product();
    let num_runs: u64 = priority[..q].iter().map(|&a| grid[a]).product();
    let run_bytes = run_chunks * cell_bytes;
    let gap = (grid[axis] - 1) * run_bytes;
    let (bytes, reads) = if num_runs == 1 || gap <= policy.max_gap {
        let span = ((num_runs - 1) * grid[axis] + 1) * run_bytes;
        (span, span.div_ceil(policy.max_read).max(1))
    } else {
        (num_runs * run_bytes, num_runs * run_bytes.div_ceil(policy.max_read).max(1))
    };
    (bytes, reads, profile.model_secs(bytes, reads))
}

/// Candidate extents along one axis of length `len`: powers of two below it and the whole axis.
fn extents(len: u64, map: &AxisMap) -> Vec<u64> {
    let mut out = Vec::new();
    let mut e = 1u64;
    while e < len {
        let mut v = e;
        if let AxisMap::Residue { k, nonzero: true } = *map {
            if k > 2 {
                v = v.div_ceil(k - 1) * (k - 1);
            }
        }
        if v < len && !out.contains(&v) {
            out.push(v);
        }
        e *= 2;
    }
    out.push(len);
    out
}

fn permutations(items: &[usize]) -> Vec<Vec<usize>> {
    if items.len() <= 1 {
        return vec![items.to_vec()];
    }
    let mut out = Vec::new();
    for i in 0..items.len() {
        let mut rest = items.to_vec();
        let first = rest.remove(i);
        for mut p in permutations(&rest) {
            p.insert(0, first);
            out.push(p);
        }
    }
    out
}

struct Limits {
    item: u64,
    max_cell_bytes: u64,
    /// Largest field alignment allowed along axis 0 (conversion tiles are that many planes).
    max_axis0_field: u64,
}

fn fits(cell: &[u64], maps: &[AxisMap], cshape: &[u64], field_len0: u64, lim: &Limits) -> bool {
    let bytes = num_elements(cell) * lim.item;
    let axis0 = if cell[0] >= cshape[0] { field_len0 } else { maps[0].field_alignment(cell[0]) };
    bytes <= lim.max_cell_bytes && (axis0 <= lim.max_axis0_field || cell[0] == 1)
}

/// Type II: 1 thick along `j`, as wide as the limits allow elsewhere, `j` slowest.
fn type_ii_cell(cshape: &[u64], maps: &[AxisMap], j: usize, field_len0: u64, lim: &Limits) -> Vec<u64> {
    let n = cshape.len();
    let mut cell = cshape.to_vec();
    cell[j] = 1;
    // Shrink the slowest other axis first: the run stays contiguous either way, but a narrower axis 0
    // keeps conversion tiles small.
    while !fits(&cell, maps, cshape, field_len0, lim) {
        let Some(a) = (0..n).find(|&a| a != j && cell[a] > 1) else { break };
        cell[a] = if cell[a].is_power_of_two() { cell[a] / 2 } else { cell[a].next_power_of_two() / 2 };
    }
    align_to_maps(&mut cell, cshape, maps);
    cell
}

#[allow(clippy::too_many_arguments)]
fn search_cell(
    cshape: &[u64],
    maps: &[AxisMap],
    zeros: &[usize],
    field_len0: u64,
    lim: &Limits,
    profile: &DeviceProfile,
    policy: &ReadPolicy,
) -> (Vec<u64>, ChunkOrder, f64) {
    let n = cshape.len();
    let ones: Vec<usize> = (0..n).filter(|a| !zeros.contains(a)).collect();
    let orders: Vec<Vec<usize>> = permutations(zeros)
        .into_iter()
        .map(|mut p| {
            p.extend(&ones);
            p
        })
        .collect();
    let choices: Vec<Vec<u64>> = (0..n).map(|a| extents(cshape[a], &maps[a])).collect();
    let min_bytes = PAGE_BYTES.min(num_elements(cshape) * lim.item);
    let mut best: Option<(Vec<u64>, Vec<usize>, f64)> = None;
    let mut idx = vec![0usize; n];
    'outer: loop {
        let cell: Vec<u64> = (0..n).map(|a| choices[a][idx[a]]).collect();
        let bytes = num_elements(&cell) * lim.item;
        if bytes >= min_bytes && fits(&cell, maps, cshape, field_len0, lim) {
            for priority in &orders {
                let cost: f64 = zeros
                    .iter()
                    .map(|&j| lexicographic_slice_cost(cshape, &cell, priority, j, bytes, profile, policy).2)
                    .sum();
                if best.as_ref().is_none_or(|b| cost < b.2) {
                    best = Some((cell.clone(), priority.clone(), cost));
                }
            }
        }
        for a in (0..n).rev() {
            idx[a] += 1;
            if idx[a] < choices[a].len() {
                continue 'outer;
            }
            idx[a] = 0;
        }
        break;
    }
    match best {
        Some((cell, priority, cost)) => (cell, ChunkOrder::Lexicographic { priority }, cost),
        None => {
            let mut cell = page_cell(cshape, &(0..n).collect::<Vec<_>>(), PAGE_BYTES / lim.item);
            align_to_maps(&mut cell, cshape, maps);
            (cell, ChunkOrder::Morton, f64::NAN)
        }
    }
}

pub fn plan(
    shape: &[u64],
    dtype: DataType,
    k: u64,
    profile: &DeviceProfile,
    policy: &ReadPolicy,
    max_cell_bytes: u64,
    memory_bytes: u64,
) -> LayoutPlan {
    let n = shape.len();
    let item = dtype.size() as u64;
    let plane_bytes: u64 = shape[1..].iter().product::<u64>() * item;
    let lim = Limits {
        item,
        max_cell_bytes: max_cell_bytes.max(PAGE_BYTES),
        // Half the budget for the tile; whole k-periods of planes.
        max_axis0_field: ((memory_bytes / 2) / plane_bytes.max(1)).max(k),
    };
    let mut arrays = Vec::new();
    let mut costs = serde_json::Map::new();
    for (code, maps, cshape) in component_arrays(shape, k) {
        let zeros = code.zero_axes();
        let (chunk, order, cost) = match code.kind() {
            ComponentType::II => {
                let j = zeros[0];
                let mut priority = vec![j];
                priority.extend((0..n).filter(|&a| a != j));
                (type_ii_cell(&cshape, &maps, j, shape[0], &lim), ChunkOrder::Lexicographic { priority }, f64::NAN)
            }
            ComponentType::I => {
                // Needed by no slice at α ≡ 0 mod k: general-purpose Morton cells of 16 pages.
                let mut cell = page_cell(&cshape, &(0..n).collect::<Vec<_>>(), 16 * PAGE_BYTES / item);
                align_to_maps(&mut cell, &cshape, &maps);
                (cell, ChunkOrder::Morton, f64::NAN)
            }
            ComponentType::III | ComponentType::IV => search_cell(&cshape, &maps, &zeros, shape[0], &lim, profile, policy),
        };
        if cost.is_finite() {
            costs.insert(format!("c{}", code.label()), json!(cost));
        }
        let grid: Vec<u64> = cshape.iter().zip(&chunk).map(|(&s, &c)| s.div_ceil(c)).collect();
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
        description: json!({
            "name": "tuned",
            "k": k,
            "max_cell_bytes": max_cell_bytes,
            "device_profile": profile,
            "read_policy": {"max_gap": policy.max_gap, "max_read": policy.max_read, "align": policy.align},
            "modelled_secs_per_component": costs,
            "arrays": describe_arrays(&arrays),
        }),
        interleave: interleave_text(k),
        arrays,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_form_cost_matches_the_planner() {
        // Compare against coalescing the explicit chunk offsets of a lexicographic array.
        use crate::plan::{coalesce, ByteRange};
        let shape = [40u64, 30, 50];
        let cell = [4u64, 8, 16];
        let profile = DeviceProfile::default();
        let policy = ReadPolicy { max_gap: 3000, max_read: 1 << 30, align: 1 };
        let cb = num_elements(&cell);
        for priority in permutations(&[0, 1, 2]) {
            let order = ChunkOrder::Lexicographic { priority: priority.clone() };
            let grid: Vec<u64> = shape.iter().zip(&cell).map(|(&s, &c)| s.div_ceil(c)).collect();
            let table = order.rank_table(&grid);
            for axis in 0..3 {
                let mut ranges = Vec::new();
                voxcast_grid::shape::for_each_coord(&grid, |c| {
                    if c[axis] == 1 {
                        let r = table[voxcast_grid::shape::c_linear(c, &grid) as usize];
                        ranges.push(ByteRange { file: 0, offset: r * cb, len: cb });
                    }
                });
                ranges.sort();
                let reads = coalesce(&ranges, &policy);
                let bytes: u64 = reads.iter().map(|r| r.len).sum();
                let (b, n, _) = lexicographic_slice_cost(&shape, &cell, &priority, axis, cb, &profile, &policy);
                assert_eq!((b, n), (bytes, reads.len() as u64), "priority {priority:?} axis {axis}");
            }
        }
    }

    #[test]
    fn tuned_plan_is_a_partition_with_contiguous_type_ii() {
        let shape = [80u64, 122, 204];
        let p = plan(&shape, DataType::U8, 2, &DeviceProfile::default(), &ReadPolicy::default(), 8 << 20, 1 << 30);
        assert_eq!(p.arrays.len(), 8);
        let total: u64 = p.arrays.iter().map(|a| num_elements(&a.shape)).sum();
        assert_eq!(total, num_elements(&shape));
        for a in &p.arrays {
            let code = voxcast_grid::ComponentCode::from_label(a.code.as_deref().unwrap_or("")).unwrap_or(voxcast_grid::ComponentCode { bits: 0, ndim: 3 });
            if code.kind() == ComponentType::II {
                let j = code.zero_axes()[0];
                assert_eq!(a.chunk[j], 1);
            }
        }
    }
}
