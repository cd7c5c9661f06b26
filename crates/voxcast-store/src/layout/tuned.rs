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

use super::{
    align_to_maps, component_arrays, default_shards, describe_arrays, interleave_text, page_cell,
    LayoutPlan, PAGE_BYTES,
};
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
    let grid: Vec<u64> = shape
        .iter()
        .zip(cell)
        .map(|(&s, &c)| s.div_ceil(c))
        .collect();
    let q = priority.iter().position(|&a| a == axis).unwrap_or(0);
    let run_chunks: u64 = priority[q + 1..].iter().map(|&a| grid[a]).product();
    let num_runs: u64 = priority[..q].iter().map(|&a| grid[a]).product();
    let run_bytes = run_chunks * cell_bytes;
    let gap = (grid[axis] - 1) * run_bytes;
    let (bytes, reads) = if num_runs == 1 || gap <= policy.max_gap {
        let span = ((num_runs - 1) * grid[axis] + 1) * run_bytes;
        (span, span.div_ceil(policy.max_read).max(1))
    } else {
        (
            num_runs * run_bytes,
            num_runs * run_bytes.div_ceil(policy.max_read).max(1),
        )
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
    /// Weight of other-α slices in the objective.
    slow_weight: f64,
    max_cell_bytes: u64,
    /// Largest field alignment allowed along axis 0 (conversion tiles are that many planes).
    max_axis0_field: u64,
}

fn fits(cell: &[u64], maps: &[AxisMap], cshape: &[u64], field_len0: u64, lim: &Limits) -> bool {
    let bytes = num_elements(cell) * lim.item;
    let axis0 = if cell[0] >= cshape[0] {
        field_len0
    } else {
        maps[0].field_alignment(cell[0])
    };
    bytes <= lim.max_cell_bytes && (axis0 <= lim.max_axis0_field || cell[0] == 1)
}

/// One supercell choice of one component with its modelled slice time along every field axis
/// (0 for the axes that do not need the component).
#[derive(Debug, Clone)]
struct Candidate {
    cell: Vec<u64>,
    priority: Vec<usize>,
    /// Per field axis: seconds for slices at α ≡ 0 mod k (axes whose bit is 0).
    secs: Vec<f64>,
    /// Per field axis: seconds for slices at other α (axes whose bit is 1).
    slow: Vec<f64>,
}

impl Candidate {
    fn score(&self, lim: &Limits) -> f64 {
        let fast: f64 = self.secs.iter().sum();
        let slow: f64 = self.slow.iter().sum();
        fast + lim.slow_weight.sqrt() * slow
    }
}

/// Default weight of slices at α ≢ 0 mod k in the objective, relative to the fast positions the
/// layout is for. 0.001 only breaks ties among supercells that are equally good for the fast
/// positions, so the fast slices keep their speed while the worst other-α slice gets about twice
/// as fast (on the 2048×1216×800 benchmark: modelled 446 → 210 ms). Larger weights trade fast
/// slices for the others (0.003: fast +25 %, other −50 %).
pub const DEFAULT_OTHER_ALPHA_WEIGHT: f64 = 0.001;

/// Every admissible supercell and order of a component, with per-axis costs for the slices at
/// α ≡ 0 mod k (its zero-bit axes) and at other α (its one-bit axes). Type II components keep
/// extent 1 along their axis and that axis slowest, so their own slice stays one run.
#[allow(clippy::too_many_arguments)]
fn candidates(
    cshape: &[u64],
    maps: &[AxisMap],
    zeros: &[usize],
    type_ii: bool,
    field_len0: u64,
    lim: &Limits,
    profile: &DeviceProfile,
    policy: &ReadPolicy,
) -> Vec<Candidate> {
    let n = cshape.len();
    let ones: Vec<usize> = (0..n).filter(|a| !zeros.contains(a)).collect();
    let mut orders: Vec<Vec<usize>> = Vec::new();
    for z in permutations(zeros) {
        for o in permutations(&ones) {
            let mut p = z.clone();
            p.extend(&o);
            orders.push(p);
        }
    }
    let choices: Vec<Vec<u64>> = (0..n)
        .map(|a| {
            if type_ii && zeros.contains(&a) {
                vec![1]
            } else {
                extents(cshape[a], &maps[a])
            }
        })
        .collect();
    // At least a page, or the largest cell there is when the component is smaller than that.
    let largest: u64 = choices
        .iter()
        .map(|c| c.iter().copied().max().unwrap_or(1))
        .product();
    let min_bytes = PAGE_BYTES.min(largest * lim.item);
    let mut out = Vec::new();
    let mut idx = vec![0usize; n];
    'outer: loop {
        let cell: Vec<u64> = (0..n).map(|a| choices[a][idx[a]]).collect();
        let bytes = num_elements(&cell) * lim.item;
        if bytes >= min_bytes && fits(&cell, maps, cshape, field_len0, lim) {
            for priority in &orders {
                let cost = |j: usize| {
                    lexicographic_slice_cost(cshape, &cell, priority, j, bytes, profile, policy).2
                };
                let mut secs = vec![0.0; n];
                let mut slow = vec![0.0; n];
                for &j in zeros {
                    secs[j] = cost(j);
                }
                for &j in &ones {
                    slow[j] = cost(j);
                }
                out.push(Candidate {
                    cell: cell.clone(),
                    priority: priority.clone(),
                    secs,
                    slow,
                });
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
    // The descent only needs the good ones: keep the best by their own weighted time.
    // Ties (e.g. Type I shapes when other positions do not count) go to the larger cell:
    // fewer chunks, a smaller index, cheaper planning.
    out.sort_by(|a, b| {
        a.score(lim)
            .total_cmp(&b.score(lim))
            .then_with(|| num_elements(&b.cell).cmp(&num_elements(&a.cell)))
    });
    out.truncate(MAX_CANDIDATES);
    out
}

/// Candidates per component kept for the descent.
const MAX_CANDIDATES: usize = 1500;

/// The objective over whole slices: Σ_axes T_axis^p + w·Σ_axes S_axis^p, T the fast-α slice time
/// (sum over the components it needs), S the other-α slice time. The power (see
/// [`OBJECTIVE_POWER`]) keeps every axis fast instead of trading one axis for the others.
fn objective(fast: &[f64], slow: &[f64], lim: &Limits) -> f64 {
    let p = |v: &[f64]| v.iter().map(|t| t.powi(OBJECTIVE_POWER)).sum::<f64>();
    p(fast) + lim.slow_weight * p(slow)
}

/// 2 is a sum of squares; larger powers approach minimising the slowest axis.
const OBJECTIVE_POWER: i32 = 2;

/// Picks one candidate per component minimising [`objective`], by coordinate descent from each
/// component's own best.
fn choose(options: &[Vec<Candidate>], n: usize, lim: &Limits) -> Vec<usize> {
    let mut pick: Vec<usize> = vec![0; options.len()]; // candidates are sorted by score
    let totals = |pick: &[usize]| -> (Vec<f64>, Vec<f64>) {
        let (mut f, mut s) = (vec![0.0; n], vec![0.0; n]);
        for (o, &p) in options.iter().zip(pick) {
            if let Some(c) = o.get(p) {
                for j in 0..n {
                    f[j] += c.secs[j];
                    s[j] += c.slow[j];
                }
            }
        }
        (f, s)
    };
    for _round in 0..16 {
        let mut changed = false;
        for i in 0..options.len() {
            let (f0, s0) = totals(&pick);
            let mine = &options[i][pick[i]];
            // Everything but component i.
            let fb: Vec<f64> = (0..n).map(|j| f0[j] - mine.secs[j]).collect();
            let sb: Vec<f64> = (0..n).map(|j| s0[j] - mine.slow[j]).collect();
            let mut best = (f64::INFINITY, pick[i]);
            for (ci, c) in options[i].iter().enumerate() {
                let f: Vec<f64> = (0..n).map(|j| fb[j] + c.secs[j]).collect();
                let s: Vec<f64> = (0..n).map(|j| sb[j] + c.slow[j]).collect();
                let v = objective(&f, &s, lim);
                if v < best.0 - 1e-15 {
                    best = (v, ci);
                }
            }
            if best.1 != pick[i] {
                pick[i] = best.1;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    pick
}

/// What the tuned layout optimises for.
#[derive(Debug, Clone)]
pub struct TunedOptions {
    pub profile: DeviceProfile,
    pub policy: ReadPolicy,
    /// Largest supercell.
    pub max_cell_bytes: u64,
    /// Weight of slices at α ≢ 0 mod k (see [`DEFAULT_OTHER_ALPHA_WEIGHT`]).
    pub other_alpha_weight: f64,
}

/// Plans the tuned layout for each `k` in `k_choices` and keeps the one with the smallest expected
/// full-resolution slice time over all positions α (a fraction 1/k of them are the fast α ≡ 0 mod k).
pub fn plan(
    shape: &[u64],
    dtype: DataType,
    k_choices: &[u64],
    opts: &TunedOptions,
    memory_bytes: u64,
) -> LayoutPlan {
    let (profile, policy) = (&opts.profile, &opts.policy);
    let ks: &[u64] = if k_choices.is_empty() {
        &[2]
    } else {
        k_choices
    };
    let evaluate = |k: u64| {
        let p = plan_for_k(shape, dtype, k, opts, memory_bytes);
        let expected = expected_slice_secs(shape, &p.arrays, k, profile, policy);
        let score: f64 = expected.iter().map(|t| t * t).sum();
        (score, p, expected)
    };
    let mut per_k = serde_json::Map::new();
    let mut best = evaluate(ks[0]);
    per_k.insert(ks[0].to_string(), json!(best.2));
    for &k in &ks[1..] {
        let candidate = evaluate(k);
        per_k.insert(k.to_string(), json!(candidate.2));
        if candidate.0 < best.0 {
            best = candidate;
        }
    }
    let (_, mut p, expected) = best;
    if let Some(obj) = p.description.as_object_mut() {
        obj.insert("k_choices".into(), json!(k_choices));
        obj.insert(
            "expected_slice_secs_per_axis_any_alpha".into(),
            json!(expected),
        );
        obj.insert(
            "expected_slice_secs_per_k".into(),
            serde_json::Value::Object(per_k),
        );
    }
    p
}

/// Modelled seconds of one array's share of a slice across field `axis` (any α), for the array's
/// own chunk order: closed form for lexicographic orders, the planner on the rank table for Morton.
fn array_slice_cost(
    spec: &ArraySpec,
    axis: usize,
    profile: &DeviceProfile,
    policy: &ReadPolicy,
) -> f64 {
    let cb = spec.chunk_bytes();
    match &spec.order {
        ChunkOrder::Lexicographic { priority } => {
            lexicographic_slice_cost(
                &spec.shape,
                &spec.chunk,
                priority,
                axis,
                cb,
                profile,
                policy,
            )
            .2
        }
        ChunkOrder::Morton => {
            use crate::plan::{coalesce, ByteRange};
            let grid = spec.chunk_grid();
            if num_elements(&grid) > (1 << 20) {
                // Too big to rank here: price it as one read per chunk of the plane.
                let plane = num_elements(&grid) / grid[axis];
                return profile.model_secs(plane * cb, plane);
            }
            let table = spec.order.rank_table(&grid);
            let mid = grid[axis] / 2;
            let mut ranges = Vec::new();
            voxcast_grid::shape::for_each_coord(&grid, |c| {
                if c[axis] == mid {
                    let r = table[voxcast_grid::shape::c_linear(c, &grid) as usize];
                    ranges.push(ByteRange {
                        file: 0,
                        offset: r * cb,
                        len: cb,
                    });
                }
            });
            ranges.sort_unstable();
            let reads = coalesce(&ranges, policy);
            profile.model_secs(reads.iter().map(|r| r.len).sum(), reads.len() as u64)
        }
    }
}

/// Expected full-resolution slice time per field axis over all α: α ≡ 0 mod k (probability 1/k)
/// needs the arrays whose bit is 0 on that axis, other α those whose bit is 1.
fn expected_slice_secs(
    shape: &[u64],
    arrays: &[ArraySpec],
    k: u64,
    profile: &DeviceProfile,
    policy: &ReadPolicy,
) -> Vec<f64> {
    (0..shape.len())
        .map(|j| {
            let (mut fast, mut slow) = (0.0, 0.0);
            for a in arrays {
                let cost = array_slice_cost(a, j, profile, policy);
                match a.maps[j] {
                    AxisMap::Residue { nonzero: true, .. } => slow += cost,
                    _ => fast += cost,
                }
            }
            (fast + (k - 1) as f64 * slow) / k as f64
        })
        .collect()
}

fn plan_for_k(
    shape: &[u64],
    dtype: DataType,
    k: u64,
    opts: &TunedOptions,
    memory_bytes: u64,
) -> LayoutPlan {
    let (profile, policy) = (&opts.profile, &opts.policy);
    let (max_cell_bytes, other_alpha_weight) = (opts.max_cell_bytes, opts.other_alpha_weight);
    let n = shape.len();
    let item = dtype.size() as u64;
    let plane_bytes: u64 = shape[1..].iter().product::<u64>() * item;
    let lim = Limits {
        item,
        slow_weight: other_alpha_weight.max(0.0),
        max_cell_bytes: max_cell_bytes.max(PAGE_BYTES),
        // Half the budget for the tile; whole k-periods of planes.
        max_axis0_field: ((memory_bytes / 2) / plane_bytes.max(1)).max(k),
    };
    struct Pending {
        code: voxcast_grid::ComponentCode,
        maps: Vec<AxisMap>,
        cshape: Vec<u64>,
        chunk: Vec<u64>,
        order: ChunkOrder,
        option: Option<usize>,
    }
    let mut pending = Vec::new();
    let mut options: Vec<Vec<Candidate>> = Vec::new();
    for (code, maps, cshape) in component_arrays(shape, k) {
        let zeros = code.zero_axes();
        let mut p = Pending {
            code,
            maps: maps.clone(),
            cshape: cshape.clone(),
            chunk: Vec::new(),
            order: ChunkOrder::Morton,
            option: None,
        };
        let type_ii = code.kind() == ComponentType::II;
        let c = candidates(
            &cshape, &maps, &zeros, type_ii, shape[0], &lim, profile, policy,
        );
        if c.is_empty() {
            let mut cell = page_cell(&cshape, &(0..n).collect::<Vec<_>>(), PAGE_BYTES / item);
            align_to_maps(&mut cell, &cshape, &maps);
            p.chunk = cell;
        } else {
            p.option = Some(options.len());
            options.push(c);
        }
        pending.push(p);
    }
    let pick = choose(&options, n, &lim);
    let mut totals = vec![0.0; n];
    let mut slow_totals = vec![0.0; n];
    let mut arrays = Vec::new();
    let mut costs = serde_json::Map::new();
    for mut p in pending {
        if let Some(o) = p.option {
            let c = &options[o][pick[o]];
            p.chunk = c.cell.clone();
            p.order = ChunkOrder::Lexicographic {
                priority: c.priority.clone(),
            };
            for j in 0..n {
                totals[j] += c.secs[j];
                slow_totals[j] += c.slow[j];
            }
            costs.insert(
                format!("c{}", p.code.label()),
                json!({"fast": c.secs, "slow": c.slow}),
            );
        }
        let grid: Vec<u64> = p
            .cshape
            .iter()
            .zip(&p.chunk)
            .map(|(&s, &c)| s.div_ceil(c))
            .collect();
        arrays.push(ArraySpec {
            name: format!("c{}", p.code.label()),
            dtype,
            shard_chunks: default_shards(&grid, &p.order),
            shape: p.cshape,
            chunk: p.chunk,
            order: p.order,
            maps: p.maps,
            code: Some(p.code.label()),
        });
    }
    LayoutPlan {
        description: json!({
            "name": "tuned",
            "k": k,
            "max_cell_bytes": max_cell_bytes,
            "device_profile": profile,
            "read_policy": {"max_gap": policy.max_gap, "max_read": policy.max_read, "align": policy.align},
            "modelled_secs_per_component_and_axis": costs,
            "modelled_slice_secs_per_axis": totals,
            "modelled_other_alpha_slice_secs_per_axis": slow_totals,
            "other_alpha_weight": lim.slow_weight,
            "arrays": describe_arrays(&arrays),
        }),
        interleave: interleave_text(k),
        arrays,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options(profile: DeviceProfile, policy: ReadPolicy) -> TunedOptions {
        TunedOptions {
            profile,
            policy,
            max_cell_bytes: 8 << 20,
            other_alpha_weight: DEFAULT_OTHER_ALPHA_WEIGHT,
        }
    }

    #[test]
    fn auto_k_picks_the_best_expected_time() {
        let shape = [64u64, 96, 128];
        let prof = DeviceProfile::default();
        let pol = ReadPolicy::default();
        let p = plan(
            &shape,
            DataType::U8,
            &[2, 3, 4],
            &options(prof, pol),
            1 << 30,
        );
        let per_k = p.description["expected_slice_secs_per_k"]
            .as_object()
            .cloned()
            .unwrap_or_default();
        assert_eq!(per_k.len(), 3);
        let chosen = p.description["k"].as_u64().unwrap_or(0);
        let score = |k: &str| {
            per_k[k]
                .as_array()
                .map(|v| {
                    v.iter()
                        .map(|x| x.as_f64().unwrap_or(0.0).powi(2))
                        .sum::<f64>()
                })
                .unwrap_or(f64::MAX)
        };
        for k in ["2", "3", "4"] {
            assert!(score(&chosen.to_string()) <= score(k));
        }
    }

    #[test]
    fn closed_form_cost_matches_the_planner() {
        // Compare against coalescing the explicit chunk offsets of a lexicographic array.
        use crate::plan::{coalesce, ByteRange};
        let shape = [40u64, 30, 50];
        let cell = [4u64, 8, 16];
        let profile = DeviceProfile::default();
        let policy = ReadPolicy {
            max_gap: 3000,
            max_read: 1 << 30,
            align: 1,
        };
        let cb = num_elements(&cell);
        for priority in permutations(&[0, 1, 2]) {
            let order = ChunkOrder::Lexicographic {
                priority: priority.clone(),
            };
            let grid: Vec<u64> = shape
                .iter()
                .zip(&cell)
                .map(|(&s, &c)| s.div_ceil(c))
                .collect();
            let table = order.rank_table(&grid);
            for axis in 0..3 {
                let mut ranges = Vec::new();
                voxcast_grid::shape::for_each_coord(&grid, |c| {
                    if c[axis] == 1 {
                        let r = table[voxcast_grid::shape::c_linear(c, &grid) as usize];
                        ranges.push(ByteRange {
                            file: 0,
                            offset: r * cb,
                            len: cb,
                        });
                    }
                });
                ranges.sort();
                let reads = coalesce(&ranges, &policy);
                let bytes: u64 = reads.iter().map(|r| r.len).sum();
                let (b, n, _) =
                    lexicographic_slice_cost(&shape, &cell, &priority, axis, cb, &profile, &policy);
                assert_eq!(
                    (b, n),
                    (bytes, reads.len() as u64),
                    "priority {priority:?} axis {axis}"
                );
            }
        }
    }

    #[test]
    fn tuned_plan_is_a_partition_with_contiguous_type_ii() {
        let shape = [80u64, 122, 204];
        let p = plan(
            &shape,
            DataType::U8,
            &[2],
            &options(DeviceProfile::default(), ReadPolicy::default()),
            1 << 30,
        );
        assert_eq!(p.arrays.len(), 8);
        let total: u64 = p.arrays.iter().map(|a| num_elements(&a.shape)).sum();
        assert_eq!(total, num_elements(&shape));
        for a in &p.arrays {
            let code = voxcast_grid::ComponentCode::from_label(a.code.as_deref().unwrap_or(""))
                .unwrap_or(voxcast_grid::ComponentCode { bits: 0, ndim: 3 });
            if code.kind() == ComponentType::II {
                let j = code.zero_axes()[0];
                assert_eq!(a.chunk[j], 1);
            }
        }
    }
}
