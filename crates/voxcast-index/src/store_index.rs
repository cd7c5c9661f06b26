//! An isosurface index of a store (dissertation §4.1–4.2): leaf ranges computed from the store in
//! bounded memory, one tree per temporal region (T-BON: one per time step), the on-disk form
//! inside the store directory, and query traversal with controllable delayed fetching.
//!
//! Fields are handled as `(t, z, y, x)`; a 3-D store is one time step. A leaf owns the samples
//! `[lo, lo + extent)` of each axis, and its `(min, max)` also covers one more sample on the high
//! side of every axis (the cells that straddle two leaves, and the step a fractional time cut
//! interpolates with), so a leaf whose range misses the level has no part of the surface.
//!
//! File `index/<kind>.vxi`: magic `VXIDX001`, `u32` header length, a JSON header (kind, field
//! shape, the store's identity, regions, trees with their node counts), the nodes (13 bytes each:
//! `f32` min, `f32` max, `u32` first child, `u8` branch, little-endian), then the CRC32C of
//! everything before it. Written to a temporary name and renamed.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde_json::{json, Value};
use voxcast_grid::AxisSelection;
use voxcast_store::{Result, Store, StoreError};

use crate::tree::{Node, Tree, NDIM, NODE_BYTES};

/// The three index flavours of chapter 4.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IndexKind {
    /// The Information-Aware 2^n tree: leaves `s_t × s³` with `s_t` from each region's
    /// spatio-temporal entropy ratio, temporal splits delayed or expedited by it.
    Ia,
    /// The standard 2^n tree: cubic leaves, every axis alike.
    TwoN,
    /// T-BON: a branch-on-need octree per time step.
    Tbon,
}

impl IndexKind {
    pub const ALL: [IndexKind; 3] = [IndexKind::Ia, IndexKind::TwoN, IndexKind::Tbon];

    pub fn name(self) -> &'static str {
        match self {
            IndexKind::Ia => "ia",
            IndexKind::TwoN => "2n",
            IndexKind::Tbon => "tbon",
        }
    }

    pub fn parse(s: &str) -> Result<IndexKind> {
        IndexKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                StoreError::invalid(format!(
                    "unknown index kind {s:?}: use \"ia\", \"2n\" or \"tbon\""
                ))
            })
    }
}

/// One temporal region of an index: steps `[start, end)`, leaves of `leaf = (s_t, s_z, s_y, s_x)`
/// samples, and the entropy ratio that chose `s_t` (1 where none did).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegionSpec {
    pub start: u64,
    pub end: u64,
    pub leaf: [u64; NDIM],
    pub ratio: f64,
}

impl RegionSpec {
    /// Leaves along (t, z, y, x) for a field of spatial `shape[1..]`.
    pub fn grid(&self, shape: &[u64; NDIM]) -> [u32; NDIM] {
        let ext = [self.end - self.start, shape[1], shape[2], shape[3]];
        std::array::from_fn(|a| ext[a].div_ceil(self.leaf[a]) as u32)
    }
}

/// Leaf steps of an IA region: `s · ratio` rounded to a power of two in `[1, max_steps]` (the
/// largest power of two up to `max_steps` when that is not one).
pub fn ia_leaf_steps(spatial: u64, ratio: f64, max_steps: u64) -> u64 {
    let want = if ratio.is_finite() && ratio > 0.0 {
        spatial as f64 * ratio
    } else if ratio.is_infinite() {
        max_steps as f64
    } else {
        1.0
    };
    let p = want.max(1.0).log2().round().clamp(0.0, 62.0) as u32;
    let cap = 1u64 << max_steps.max(1).ilog2();
    (1u64 << p).min(cap)
}

/// Regions and leaf shapes of `kind` for a field of `shape` (t, z, y, x): `ia` uses `regions`
/// (`(start, end, ratio)` from the entropy analysis); `2n` is one region of `spatial`⁴ leaves;
/// `tbon` one region of one-step leaves.
pub fn plan_regions(
    kind: IndexKind,
    shape: &[u64; NDIM],
    spatial: u64,
    regions: &[(u64, u64, f64)],
    max_steps: u64,
) -> Result<Vec<RegionSpec>> {
    if spatial == 0 {
        return Err(StoreError::invalid("leaf size must be at least 1"));
    }
    let s = [spatial; 3].map(|v| v.max(1));
    let nt = shape[0];
    let whole = |steps: u64| RegionSpec {
        start: 0,
        end: nt,
        leaf: [steps.min(nt).max(1), s[0], s[1], s[2]],
        ratio: 1.0,
    };
    Ok(match kind {
        IndexKind::TwoN => vec![whole(spatial)],
        IndexKind::Tbon => vec![whole(1)],
        IndexKind::Ia => {
            if regions.is_empty() || nt == 1 {
                return Ok(vec![whole(ia_leaf_steps(spatial, 1.0, max_steps))]);
            }
            let mut next = 0;
            let mut out = Vec::new();
            for &(start, end, ratio) in regions {
                if start != next || end <= start || end > nt {
                    return Err(StoreError::invalid(format!(
                        "temporal regions must tile 0..{nt} in order; got [{start}, {end}) after step {next}"
                    )));
                }
                next = end;
                out.push(RegionSpec {
                    start,
                    end,
                    leaf: [
                        ia_leaf_steps(spatial, ratio, max_steps).min(end - start),
                        s[0],
                        s[1],
                        s[2],
                    ],
                    ratio,
                });
            }
            if next != nt {
                return Err(StoreError::invalid(format!(
                    "temporal regions end at step {next}, the field has {nt}"
                )));
            }
            out
        }
    })
}

/// Where one leaf sits: region, tree within the region (T-BON: the step), C-order leaf index in
/// that tree's leaf grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct LeafRef {
    pub region: u32,
    pub tree: u32,
    pub leaf: u32,
}

/// An index of one store.
#[derive(Debug, Clone, PartialEq)]
pub struct StoreIndex {
    pub kind: IndexKind,
    /// The field as (t, z, y, x); t = 1 for a 3-D store.
    pub shape: [u64; NDIM],
    /// Axes of the store (3 or 4).
    pub store_ndim: usize,
    pub identity: String,
    pub regions: Vec<RegionSpec>,
    /// Per region its trees: one, or one per step for T-BON.
    pub trees: Vec<Vec<Tree>>,
    pub build_secs: f64,
}

/// Traversal counters of one query.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TraversalStats {
    pub visited_nodes: u64,
    pub active_leaves: u64,
    pub flushes: u64,
    /// Time in the traversal itself (not in the flush callback).
    pub secs: f64,
}

const MAGIC: &[u8; 8] = b"VXIDX001";

/// Ranges of one (z, y) row of leaves.
type RowRanges = ((u64, u64), Vec<(f32, f32)>);

/// The field shape as (t, z, y, x).
pub fn field_shape4(store: &Store) -> Result<[u64; NDIM]> {
    let s = store.shape();
    match s.len() {
        4 => Ok([s[0], s[1], s[2], s[3]]),
        3 => Ok([1, s[0], s[1], s[2]]),
        n => Err(StoreError::invalid(format!(
            "an isosurface index needs a 3-D or 4-D store, this one has {n} axes"
        ))),
    }
}

/// Store selections for a (t, z, y, x) box `[lo, hi)` (drops t on 3-D stores).
pub fn selection(store_ndim: usize, lo: &[u64; NDIM], hi: &[u64; NDIM]) -> Vec<AxisSelection> {
    let first = NDIM - store_ndim;
    (first..NDIM)
        .map(|a| AxisSelection {
            start: lo[a],
            stop: hi[a],
            step: 1,
        })
        .collect()
}

/// Per-leaf `(min, max)` of one region, reading the store in slabs of one leaf layer along t by a
/// band of leaf rows along z (as many rows as `memory_bytes` allows; at least one).
fn leaf_ranges(
    store: &Store,
    shape: &[u64; NDIM],
    region: &RegionSpec,
    memory_bytes: u64,
    progress: &mut dyn FnMut(u64),
) -> Result<Vec<(f32, f32)>> {
    let grid = region.grid(shape);
    let [st, sz, sy, sx] = region.leaf;
    let (ny, nx) = (shape[2], shape[3]);
    let item = store.dtype().size() as u64;
    let mut ranges =
        vec![(f32::INFINITY, f32::NEG_INFINITY); grid.iter().map(|&g| g as usize).product()];
    // A band of leaf rows is read at once (as stored and as f32). Whole z-rows of leaves where
    // one fits the budget; else one z-row split into bands of y-rows (a row of leaves along x,
    // (s_t+1)·(s_z+1)·(s_y+1)·nx samples, is the floor).
    let sample_bytes = (st + 1) * (sz + 1) * (item + 4);
    let per_z_row = sample_bytes * ny * nx;
    let (band_z, band_y) = if memory_bytes >= per_z_row {
        (
            (memory_bytes / per_z_row).min(u64::from(grid[1])),
            u64::from(grid[2]),
        )
    } else {
        let per_y_row = sample_bytes * (sy + 1) * nx;
        (
            1,
            (memory_bytes / per_y_row.max(1)).clamp(1, u64::from(grid[2])),
        )
    };
    let store_ndim = store.shape().len();
    for lt in 0..u64::from(grid[0]) {
        let t_lo = region.start + lt * st;
        let t_hi = (t_lo + st).min(shape[0] - 1) + 1; // one step of overlap, inclusive → exclusive
        let t_hi = t_hi.max(t_lo + 1);
        let mut lz0 = 0u64;
        while lz0 < u64::from(grid[1]) {
            let lz1 = (lz0 + band_z).min(u64::from(grid[1]));
            let z_lo = lz0 * sz;
            let z_hi = (lz1 * sz).min(shape[1] - 1) + 1;
            let mut ly0 = 0u64;
            while ly0 < u64::from(grid[2]) {
                let ly1 = (ly0 + band_y).min(u64::from(grid[2]));
                let y_lo = ly0 * sy;
                let y_hi = (ly1 * sy).min(ny - 1) + 1;
                let lo = [t_lo, z_lo, y_lo, 0];
                let hi = [t_hi, z_hi, y_hi, nx];
                let sel = selection(store_ndim, &lo, &hi);
                let (bytes, _) = store.read(&sel)?;
                let mut vals = Vec::with_capacity(bytes.len() / item as usize);
                store.dtype().extend_f32(&bytes, &mut vals);
                drop(bytes);
                let (bt, bz, by) = (
                    (t_hi - t_lo) as usize,
                    (z_hi - z_lo) as usize,
                    (y_hi - y_lo) as usize,
                );
                let nx_ = nx as usize;
                let rows: Vec<(u64, u64)> = (lz0..lz1)
                    .flat_map(|lz| (ly0..ly1).map(move |ly| (lz, ly)))
                    .collect();
                let computed: Vec<RowRanges> = rows
                    .par_iter()
                    .map(|&(lz, ly)| {
                        let mut out = vec![(f32::INFINITY, f32::NEG_INFINITY); grid[3] as usize];
                        let z0 = (lz * sz - z_lo) as usize;
                        let z1 = (((lz + 1) * sz).min(shape[1] - 1) - z_lo) as usize;
                        let y0 = (ly * sy - y_lo) as usize;
                        let y1 = (((ly + 1) * sy).min(ny - 1) - y_lo) as usize;
                        for t in 0..bt {
                            for z in z0..=z1.min(bz - 1) {
                                for y in y0..=y1.min(by - 1) {
                                    let row = &vals[((t * bz + z) * by + y) * nx_..][..nx_];
                                    for (lx, o) in out.iter_mut().enumerate() {
                                        let x0 = lx * sx as usize;
                                        let x1 = ((lx + 1) * sx as usize).min(nx_ - 1);
                                        // f32::min/max ignore NaN.
                                        let (mn, mx) = row[x0..=x1]
                                            .iter()
                                            .fold((o.0, o.1), |(a, b), &v| (a.min(v), b.max(v)));
                                        *o = (mn, mx);
                                    }
                                }
                            }
                        }
                        ((lz, ly), out)
                    })
                    .collect();
                for ((lz, ly), out) in computed {
                    let base = ((lt * u64::from(grid[1]) + lz) * u64::from(grid[2]) + ly)
                        * u64::from(grid[3]);
                    ranges[base as usize..base as usize + out.len()].copy_from_slice(&out);
                }
                progress((lz1 - lz0) * (ly1 - ly0) * u64::from(grid[3]));
                ly0 = ly1;
            }
            lz0 = lz1;
        }
    }
    Ok(ranges)
}

impl StoreIndex {
    /// Builds an index of `kind` with `regions` (see [`plan_regions`]), reading the store within
    /// about `memory_bytes`. `progress(done, total)` counts leaves.
    pub fn build(
        store: &Store,
        kind: IndexKind,
        regions: Vec<RegionSpec>,
        memory_bytes: u64,
        progress: &mut dyn FnMut(u64, u64),
    ) -> Result<StoreIndex> {
        let t0 = Instant::now();
        let shape = field_shape4(store)?;
        if shape.contains(&0) {
            return Err(StoreError::invalid("cannot index an empty field"));
        }
        let total: u64 = regions
            .iter()
            .map(|r| {
                r.grid(&shape)
                    .iter()
                    .map(|&g| u64::from(g))
                    .product::<u64>()
            })
            .sum();
        if total > u64::from(u32::MAX) / 2 {
            return Err(StoreError::invalid(format!(
                "{total} leaves is too many for one index: use larger leaves"
            )));
        }
        let mut done = 0u64;
        let mut trees = Vec::with_capacity(regions.len());
        for r in &regions {
            let ranges = leaf_ranges(store, &shape, r, memory_bytes, &mut |n| {
                done += n;
                progress(done, total);
            })?;
            let grid = r.grid(&shape);
            let built = if kind == IndexKind::Tbon {
                Tree::build_tbon(grid, &ranges)
            } else {
                // Axis weights in samples; IA divides the temporal one by the entropy ratio, so
                // time splits later where the field is temporally coherent (§4.1.2).
                let mut w: [f64; NDIM] = std::array::from_fn(|a| r.leaf[a] as f64);
                if kind == IndexKind::Ia && r.ratio.is_finite() && r.ratio > 0.0 {
                    w[0] /= r.ratio;
                }
                Tree::build(grid, &ranges, w).map(|t| vec![t])
            }
            .map_err(StoreError::invalid)?;
            trees.push(built);
        }
        Ok(StoreIndex {
            kind,
            shape,
            store_ndim: store.shape().len(),
            identity: store.identity().to_string(),
            regions,
            trees,
            build_secs: t0.elapsed().as_secs_f64(),
        })
    }

    pub fn num_nodes(&self) -> usize {
        self.trees.iter().flatten().map(|t| t.nodes.len()).sum()
    }

    pub fn num_leaves(&self) -> u64 {
        self.regions
            .iter()
            .map(|r| {
                r.grid(&self.shape)
                    .iter()
                    .map(|&g| u64::from(g))
                    .product::<u64>()
            })
            .sum()
    }

    /// The owned box `[lo, hi)` of a leaf, in (t, z, y, x) samples.
    pub fn leaf_box(&self, leaf: LeafRef) -> ([u64; NDIM], [u64; NDIM]) {
        let r = &self.regions[leaf.region as usize];
        let tree = &self.trees[leaf.region as usize][leaf.tree as usize];
        let g = tree.grid;
        let mut c = [0u64; NDIM];
        let mut rest = u64::from(leaf.leaf);
        for a in (0..NDIM).rev() {
            c[a] = rest % u64::from(g[a]);
            rest /= u64::from(g[a]);
        }
        // T-BON trees hold one step each: their t coordinate is the tree.
        c[0] += u64::from(leaf.tree);
        let mut lo = [0u64; NDIM];
        let mut hi = [0u64; NDIM];
        for a in 0..NDIM {
            let base = if a == 0 { r.start } else { 0 };
            let limit = if a == 0 { r.end } else { self.shape[a] };
            lo[a] = base + c[a] * r.leaf[a];
            hi[a] = (lo[a] + r.leaf[a]).min(limit);
        }
        (lo, hi)
    }

    /// Depth-first traversal for `level` and an optional cut (`axis` of (t, z, y, x), position):
    /// active leaves go to `flush` in batches sorted in storage order. A batch is cut when the
    /// traversal returns to a node at `fetch_depth` (controllable delayed fetching, §4.2) and at
    /// least `min_batch` leaves are waiting — small subtrees join the next batch, so every read
    /// plan keeps enough reads in flight — and holds at most `max_batch` leaves.
    pub fn query(
        &self,
        level: f32,
        cut: Option<(usize, f64)>,
        fetch_depth: usize,
        min_batch: usize,
        max_batch: usize,
        flush: &mut dyn FnMut(Vec<LeafRef>) -> Result<()>,
    ) -> Result<TraversalStats> {
        let t0 = Instant::now();
        let mut stats = TraversalStats::default();
        let mut in_flush = 0.0f64;
        if let Some((axis, at)) = cut {
            if axis >= NDIM || !(at >= 0.0 && at <= (self.shape[axis] - 1) as f64) {
                return Err(StoreError::OutOfRange(format!(
                    "cut position {at} is outside axis {axis} (0..{})",
                    self.shape[axis] - 1
                )));
            }
        }
        let owner = cut.map(|(axis, at)| (axis, at.floor() as u64));
        let max_batch = max_batch.max(1);
        let min_batch = min_batch.clamp(1, max_batch);
        let mut pending: Vec<LeafRef> = Vec::new();
        let mut send = |pending: &mut Vec<LeafRef>, stats: &mut TraversalStats| -> Result<()> {
            let t = Instant::now();
            pending.sort_unstable();
            stats.flushes += 1;
            for part in pending.chunks(max_batch) {
                flush(part.to_vec())?;
            }
            pending.clear();
            in_flush += t.elapsed().as_secs_f64();
            Ok(())
        };
        for (ri, r) in self.regions.iter().enumerate() {
            if let Some((0, step)) = owner {
                if step < r.start || step >= r.end {
                    continue;
                }
            }
            for (ti, tree) in self.trees[ri].iter().enumerate() {
                let tree_cut = match owner {
                    Some((0, step)) if self.kind == IndexKind::Tbon => {
                        if r.start + ti as u64 != step {
                            continue;
                        }
                        None
                    }
                    Some((0, step)) => {
                        let l = ((step - r.start) / r.leaf[0]) as u32;
                        Some((0, l, l + 1))
                    }
                    Some((a, pos)) => {
                        let l = (pos / r.leaf[a]) as u32;
                        Some((a, l, l + 1))
                    }
                    None => None,
                };
                let mut queue = Vec::new();
                let mut emit = |q: &mut Vec<u32>| -> Result<()> {
                    stats.active_leaves += q.len() as u64;
                    pending.extend(q.drain(..).map(|leaf| LeafRef {
                        region: ri as u32,
                        tree: ti as u32,
                        leaf,
                    }));
                    if pending.len() >= min_batch {
                        send(&mut pending, &mut stats)?;
                    }
                    Ok(())
                };
                let visited = tree.traverse(level, tree_cut, fetch_depth, &mut queue, &mut emit)?;
                if !queue.is_empty() {
                    emit(&mut queue)?;
                }
                stats.visited_nodes += visited as u64;
            }
        }
        if !pending.is_empty() {
            send(&mut pending, &mut stats)?;
        }
        stats.secs = (t0.elapsed().as_secs_f64() - in_flush).max(0.0);
        Ok(stats)
    }

    /// Path of the index file of `kind` in the store at `root`.
    pub fn path(root: &Path, kind: IndexKind) -> PathBuf {
        root.join("index").join(format!("{}.vxi", kind.name()))
    }

    /// The on-disk bytes.
    pub fn encode(&self) -> Vec<u8> {
        let regions: Vec<Value> = self
            .regions
            .iter()
            .zip(&self.trees)
            .map(|(r, trees)| {
                json!({
                    "start": r.start, "end": r.end, "leaf": r.leaf, "ratio": r.ratio,
                    "trees": trees.iter().map(|t| json!({"grid": t.grid, "nodes": t.nodes.len()})).collect::<Vec<_>>(),
                })
            })
            .collect();
        let header = json!({
            "kind": self.kind.name(),
            "shape": self.shape,
            "store_ndim": self.store_ndim,
            "identity": self.identity,
            "build_secs": self.build_secs,
            "regions": regions,
        })
        .to_string();
        let mut out = Vec::with_capacity(16 + header.len() + self.num_nodes() * NODE_BYTES);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        for t in self.trees.iter().flatten() {
            for n in &t.nodes {
                out.extend_from_slice(&n.min.to_le_bytes());
                out.extend_from_slice(&n.max.to_le_bytes());
                out.extend_from_slice(&n.first_child.to_le_bytes());
                out.push(n.branch);
            }
        }
        let crc = crc32c::crc32c(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }

    /// Parses [`StoreIndex::encode`]'s bytes (`path` names the file in errors).
    pub fn decode(bytes: &[u8], path: &Path) -> Result<StoreIndex> {
        let bad = |r: String| StoreError::CorruptIndex {
            path: path.to_path_buf(),
            reason: r,
        };
        if bytes.len() < 16 || &bytes[..8] != MAGIC {
            return Err(bad("not a voxcast index file (bad magic)".into()));
        }
        let (body, tail) = bytes.split_at(bytes.len() - 4);
        let want = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]);
        if crc32c::crc32c(body) != want {
            return Err(bad("checksum mismatch".into()));
        }
        let hlen = u32::from_le_bytes([body[8], body[9], body[10], body[11]]) as usize;
        let header = body
            .get(12..12 + hlen)
            .ok_or_else(|| bad("header runs past the end".into()))?;
        let h: Value = serde_json::from_slice(header).map_err(|e| bad(format!("header: {e}")))?;
        let get_u64s = |v: &Value, what: &str| -> Result<Vec<u64>> {
            v.as_array()
                .ok_or_else(|| bad(format!("{what} missing")))?
                .iter()
                .map(|x| x.as_u64().ok_or_else(|| bad(format!("{what} malformed"))))
                .collect()
        };
        let kind = IndexKind::parse(h["kind"].as_str().unwrap_or(""))
            .map_err(|_| bad("unknown kind".into()))?;
        let shape_v = get_u64s(&h["shape"], "shape")?;
        if shape_v.len() != NDIM || shape_v.contains(&0) {
            return Err(bad("shape malformed".into()));
        }
        let shape: [u64; NDIM] = std::array::from_fn(|a| shape_v[a]);
        let mut nodes_at = 12 + hlen;
        let mut regions = Vec::new();
        let mut trees = Vec::new();
        for r in h["regions"]
            .as_array()
            .ok_or_else(|| bad("regions missing".into()))?
        {
            let leaf_v = get_u64s(&r["leaf"], "leaf")?;
            if leaf_v.len() != NDIM || leaf_v.contains(&0) {
                return Err(bad("leaf shape malformed".into()));
            }
            let spec = RegionSpec {
                start: r["start"].as_u64().ok_or_else(|| bad("start".into()))?,
                end: r["end"].as_u64().ok_or_else(|| bad("end".into()))?,
                leaf: std::array::from_fn(|a| leaf_v[a]),
                ratio: r["ratio"].as_f64().unwrap_or(1.0),
            };
            if spec.end <= spec.start || spec.end > shape[0] {
                return Err(bad("region outside the time axis".into()));
            }
            let mut rt = Vec::new();
            for t in r["trees"]
                .as_array()
                .ok_or_else(|| bad("trees missing".into()))?
            {
                let g = get_u64s(&t["grid"], "grid")?;
                let count = t["nodes"].as_u64().ok_or_else(|| bad("nodes".into()))? as usize;
                if g.len() != NDIM || g.iter().any(|&v| v == 0 || v > u64::from(u32::MAX)) {
                    return Err(bad("tree grid malformed".into()));
                }
                let end = count
                    .checked_mul(NODE_BYTES)
                    .and_then(|b| b.checked_add(nodes_at))
                    .filter(|&e| e <= body.len())
                    .ok_or_else(|| bad("nodes run past the end".into()))?;
                let nodes: Vec<Node> = body[nodes_at..end]
                    .chunks_exact(NODE_BYTES)
                    .map(|c| Node {
                        min: f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
                        max: f32::from_le_bytes([c[4], c[5], c[6], c[7]]),
                        first_child: u32::from_le_bytes([c[8], c[9], c[10], c[11]]),
                        branch: c[12],
                    })
                    .collect();
                nodes_at = end;
                let grid: [u32; NDIM] = std::array::from_fn(|a| g[a] as u32);
                let tree = Tree { grid, nodes };
                tree.validate().map_err(bad)?;
                rt.push(tree);
            }
            // The trees must cover the region's leaf grid as a build lays it out, or queries
            // would address blocks that are not the leaves' (a header edited consistently
            // with its checksum still passes the checks above).
            let want = spec.grid(&shape);
            let fits = if kind == IndexKind::Tbon {
                rt.len() == want[0] as usize
                    && rt.iter().all(|t| t.grid == [1, want[1], want[2], want[3]])
            } else {
                rt.len() == 1 && rt[0].grid == want
            };
            if !fits {
                return Err(bad(format!(
                    "region {}..{} with leaves {:?} needs a leaf grid of {want:?}, its trees do not cover it",
                    spec.start, spec.end, spec.leaf
                )));
            }
            if spec.start != regions.last().map_or(0, |r: &RegionSpec| r.end) {
                return Err(bad(format!(
                    "regions do not tile the time axis: one starts at step {}",
                    spec.start
                )));
            }
            regions.push(spec);
            trees.push(rt);
        }
        if regions.last().map(|r| r.end) != Some(shape[0]) {
            return Err(bad(format!(
                "regions do not tile the time axis: they end before its {} steps",
                shape[0]
            )));
        }
        if nodes_at != body.len() {
            return Err(bad("trailing bytes after the nodes".into()));
        }
        Ok(StoreIndex {
            kind,
            shape,
            store_ndim: h["store_ndim"].as_u64().unwrap_or(4) as usize,
            identity: h["identity"].as_str().unwrap_or("").to_string(),
            regions,
            trees,
            build_secs: h["build_secs"].as_f64().unwrap_or(0.0),
        })
    }

    /// Writes the index into the directory of `store` (temporary name, then rename), unless
    /// the store was replaced since that handle opened it (the index describes the old data).
    /// Returns its path and size in bytes.
    pub fn save(&self, store: &Store) -> Result<(PathBuf, u64)> {
        store.check_not_replaced()?;
        let path = Self::path(store.root(), self.kind);
        let bytes = self.encode();
        voxcast_store::io::write_file_atomic(&path, &bytes)?;
        Ok((path, bytes.len() as u64))
    }

    /// Loads the index of `kind` of `store`, checking its checksum (corrupted → error) and that
    /// it was built for this very store (stale → error).
    pub fn load(store: &Store, kind: IndexKind) -> Result<StoreIndex> {
        let path = Self::path(store.root(), kind);
        let bytes = std::fs::read(&path).map_err(|e| StoreError::io(&path, e))?;
        let index = Self::decode(&bytes, &path)?;
        if index.kind != kind {
            return Err(StoreError::CorruptIndex {
                path,
                reason: format!("holds a {} index", index.kind.name()),
            });
        }
        index.check_store(store)?;
        Ok(index)
    }

    /// Errs with [`StoreError::StaleIndex`] unless this index was built for `store` as its
    /// handle opened it (the identity and shape it recorded). Queries check it too: an index
    /// loaded earlier may be handed to another store, or to this path re-converted since.
    pub fn check_store(&self, store: &Store) -> Result<()> {
        let identity = store.identity();
        let shape = field_shape4(store)?;
        if self.identity != identity || self.shape != shape {
            return Err(StoreError::StaleIndex {
                path: store.root().to_path_buf(),
                reason: format!(
                    "this {} index was built for another store or another version of it (identity {} shape {:?}, the store is {identity} {shape:?}): rebuild it with build_index",
                    self.kind.name(), self.identity, self.shape
                ),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> StoreIndex {
        let grid = [2u32, 2, 3, 2];
        let ranges: Vec<(f32, f32)> = (0..24).map(|i| (i as f32, i as f32 + 4.0)).collect();
        let region = RegionSpec {
            start: 0,
            end: 8,
            leaf: [4, 8, 8, 8],
            ratio: 2.0,
        };
        StoreIndex {
            kind: IndexKind::Ia,
            shape: [8, 16, 24, 16],
            store_ndim: 4,
            identity: "abcd".into(),
            regions: vec![region],
            trees: vec![vec![
                Tree::build(grid, &ranges, [2.0, 8.0, 8.0, 8.0]).unwrap()
            ]],
            build_secs: 0.5,
        }
    }

    #[test]
    fn on_disk_form_roundtrips_and_detects_damage() {
        let ix = sample();
        let bytes = ix.encode();
        let p = Path::new("ia.vxi");
        assert_eq!(StoreIndex::decode(&bytes, p).unwrap(), ix);
        for i in [0, 9, bytes.len() / 2, bytes.len() - 1] {
            let mut bad = bytes.clone();
            bad[i] ^= 0x10;
            assert!(matches!(
                StoreIndex::decode(&bad, p),
                Err(StoreError::CorruptIndex { .. })
            ));
        }
        assert!(StoreIndex::decode(&bytes[..bytes.len() - 5], p).is_err());
        assert!(StoreIndex::decode(b"", p).is_err());
    }

    #[test]
    fn headers_edited_consistently_with_the_checksum_are_refused() {
        let p = Path::new("ia.vxi");
        let reason = |ix: &StoreIndex| match StoreIndex::decode(&ix.encode(), p) {
            Err(StoreError::CorruptIndex { reason, .. }) => reason,
            other => panic!("accepted: {other:?}"),
        };
        let mut leaf = sample();
        leaf.regions[0].leaf = [4, 4, 8, 8];
        assert!(reason(&leaf).contains("do not cover"), "{}", reason(&leaf));
        let mut short = sample();
        short.regions[0].end = 4;
        assert!(reason(&short).contains("do not cover"));
        let mut grid = sample();
        grid.shape = [8, 32, 24, 16];
        assert!(reason(&grid).contains("do not cover"));
        let mut gap = sample();
        gap.regions[0].start = 4;
        gap.regions[0].leaf[0] = 2;
        assert!(reason(&gap).contains("tile the time axis"));
        let mut early = sample();
        early.shape[0] = 9;
        assert!(reason(&early).contains("tile the time axis"));
    }

    #[test]
    fn leaf_steps_follow_the_ratio() {
        assert_eq!(ia_leaf_steps(16, 1.0, 64), 16);
        assert_eq!(ia_leaf_steps(16, 0.5, 64), 8);
        assert_eq!(ia_leaf_steps(16, 3.0, 64), 64);
        assert_eq!(ia_leaf_steps(16, 0.01, 64), 1);
        assert_eq!(ia_leaf_steps(16, f64::INFINITY, 32), 32);
        // A max_steps that is not a power of two caps at the power of two below it.
        assert_eq!(ia_leaf_steps(16, 1.0, 3), 2);
        assert_eq!(ia_leaf_steps(16, 4.0, 48), 32);
        let r = plan_regions(
            IndexKind::Ia,
            &[40, 8, 8, 8],
            8,
            &[(0, 10, 0.5), (10, 40, 4.0)],
            64,
        )
        .unwrap();
        assert_eq!(r[0].leaf, [4, 8, 8, 8]);
        assert_eq!(r[1].leaf, [30, 8, 8, 8]); // 32 steps, clamped to the region
        assert!(plan_regions(IndexKind::Ia, &[40, 8, 8, 8], 8, &[(0, 10, 1.0)], 64).is_err());
        let t = plan_regions(IndexKind::Tbon, &[40, 8, 8, 8], 8, &[], 64).unwrap();
        assert_eq!(t[0].leaf, [1, 8, 8, 8]);
    }

    #[test]
    fn leaf_boxes_cover_the_field_once() {
        let ix = sample();
        let mut hit = vec![0u8; 8 * 16 * 24 * 16];
        for leaf in 0..24 {
            let (lo, hi) = ix.leaf_box(LeafRef {
                region: 0,
                tree: 0,
                leaf,
            });
            for t in lo[0]..hi[0] {
                for z in lo[1]..hi[1] {
                    for y in lo[2]..hi[2] {
                        for x in lo[3]..hi[3] {
                            hit[(((t * 16 + z) * 24 + y) * 16 + x) as usize] += 1;
                        }
                    }
                }
            }
        }
        assert!(hit.iter().all(|&h| h == 1));
    }
}
