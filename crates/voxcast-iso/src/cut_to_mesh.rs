//! Index-driven isosurfaces of a store's hyperplane cut (dissertation §4.2–4.3): the traversal
//! finds the active leaves, each delayed-fetch batch is read in one plan (storage order,
//! coalesced, through the block cache), the leaves' cut planes are interpolated where the cut
//! falls between grid planes or time steps, triangulated leaf by leaf in parallel, welded across
//! leaves and batches by their shared grid edges, and handed out as mesh batches.
//!
//! Three stages form a pipeline: one thread traverses and reads, one triangulates (the boxes
//! of a batch in parallel, each with the seam keys welding needs), and the caller's thread
//! welds and consumes, with at most `queue_batches` fetched batches and one triangulated batch
//! between them, so traversal and triangulation overlap the I/O, welding overlaps the next
//! batch's triangulation, and memory is bounded by the batch size, not the field. Welding keeps
//! a vertex on a leaf face only until the last leaf sharing its grid edge has been triangulated
//! (`CubeOwners` counts them), so the map holds the edges between done and pending leaves, not
//! every seam of the surface.
//!
//! The cut volume has the three (t, z, y, x) axes other than the cut, in that order; a 3-D store
//! without a cut is its own volume. Mesh coordinates are `(x, y, z)` = the cut volume's last,
//! middle and first axis, in world units (spacing and origin of those axes).

use std::collections::hash_map::Entry;
use std::collections::HashMap;
use std::sync::mpsc::sync_channel;
use std::time::Instant;

use rayon::prelude::*;
use voxcast_index::store_index::{selection, LeafRef, StoreIndex};
use voxcast_store::{Result, Store, StoreError};

use crate::volume_to_mesh::{block_cells_to_mesh, edge_of_key, Mesh, CUBE_PRIVATE};

/// How a cut query runs.
#[derive(Debug, Clone)]
pub struct CutOptions {
    /// Tree depth at which delayed fetching flushes the queued leaves (0 = after the whole tree).
    pub fetch_depth: usize,
    /// Fewest leaves in one batch (smaller subtrees wait for the next flush), and most.
    pub min_batch_leaves: usize,
    pub max_batch_leaves: usize,
    /// Fetched batches waiting for triangulation at most.
    pub queue_batches: usize,
    /// Read only (traversal and I/O, no triangulation): the I/O reference of a query.
    pub read_only: bool,
    /// Read one more sample around each leaf so normals on leaf faces are the central
    /// differences the whole field gives (off: one-sided there, fewer pages read).
    pub gradient_halo: bool,
    /// The cut volume's voxel spacing and origin, (x, y, z) order.
    pub spacing: [f32; 3],
    pub origin: [f32; 3],
}

impl Default for CutOptions {
    fn default() -> Self {
        CutOptions {
            fetch_depth: 2,
            min_batch_leaves: 256,
            max_batch_leaves: 2048,
            queue_batches: 2,
            read_only: false,
            gradient_halo: true,
            spacing: [1.0; 3],
            origin: [0.0; 3],
        }
    }
}

/// One batch of the streamed mesh: new vertices (global ids `first_vertex ..`) and faces that
/// may use vertices of earlier batches.
#[derive(Debug, Clone, Default)]
pub struct CutBatch {
    pub mesh: Mesh,
    pub first_vertex: u64,
}

/// What one query did.
#[derive(Debug, Clone, Default)]
pub struct CutStats {
    pub visited_nodes: u64,
    pub active_leaves: u64,
    pub batches: u64,
    /// Bytes read from disk, read requests, chunk bytes needed, cache hits.
    pub bytes_read: u64,
    pub requests: u64,
    pub block_bytes: u64,
    pub cache_hits: u64,
    /// Cut-plane samples of the active leaves (with halo), in bytes of the store's type.
    pub payload_bytes: u64,
    pub traversal_secs: f64,
    pub io_secs: f64,
    /// Busy time of triangulating plus welding (two overlapping stages, so it may exceed the
    /// wall time they took).
    pub mesh_secs: f64,
    pub total_secs: f64,
    pub vertices: u64,
    pub faces: u64,
    /// Most welding entries held at once: vertices on edges shared by leaves of which some are
    /// triangulated and some not yet (the rest of the mesh is streamed out).
    pub seam_peak_entries: u64,
    /// Vertices on edges shared by several boxes (welded across leaves).
    pub seam_vertices: u64,
    /// Entries left when the query ended (0 unless leaves sharing an edge were not all
    /// triangulated, e.g. a stopped query).
    pub seam_entries_left: u64,
}

/// The cut as (axis of (t, z, y, x), position): one for a 4-D store, none for a 3-D one.
fn check_cut(index: &StoreIndex, cut: Option<(usize, f64)>) -> Result<Option<(usize, f64)>> {
    match cut {
        None if index.store_ndim == 3 => Ok(None),
        None => Err(StoreError::invalid(
            "a 4-D store needs a cut (an axis and a position) to give a 3-D volume",
        )),
        Some((axis, at)) => {
            if index.store_ndim == 3 {
                return Err(StoreError::invalid(
                    "a cut of a 3-D store is not a 3-D volume: cut only 4-D stores",
                ));
            }
            if axis >= 4 {
                return Err(StoreError::invalid(format!(
                    "axis {axis} is not one of t, z, y, x"
                )));
            }
            // The position's range is checked by `StoreIndex::query`, before any leaf is read.
            Ok(Some((axis, at)))
        }
    }
}

/// Edge keys are distinct integers: a multiply-xorshift mix hashes them (SipHash, the default,
/// cost a tenth of the triangulation time on big cuts).
#[derive(Default, Clone, Copy)]
struct EdgeKeyHasher(u64);

impl std::hash::Hasher for EdgeKeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(u64::from(b) ^ self.0.rotate_left(8));
        }
    }
    fn write_u64(&mut self, n: u64) {
        let mut z = n.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        self.0 = z ^ (z >> 31);
    }
}

/// Global vertex ids of the edges on leaf faces, with the number of leaves still to use each.
type SeamMap = HashMap<u64, (u32, u8), std::hash::BuildHasherDefault<EdgeKeyHasher>>;

/// What the traversal thread hands over: one batch of fetched leaves and its I/O accounting.
type FetchedBatch = Result<(Vec<Fetched>, voxcast_store::IoStats)>;

/// What the triangulating thread hands over: a fetched batch, its meshes with their seam keys
/// ([`seam_keys`]) and the seconds triangulating took.
type MeshedBatch = Result<(
    Vec<Fetched>,
    voxcast_store::IoStats,
    Vec<(Mesh, SeamKeys)>,
    f64,
)>;

/// Per vertex of a box's mesh: its [`seam_keys`] entry and, for shared ones, [`Shared`].
type SeamKeys = (Vec<u64>, Vec<Shared>);

/// A fetched leaf: its box on the cut volume's axes and its samples.
struct Fetched {
    /// Lower corner and extent on the cut volume's three axes.
    origin: [u64; 3],
    dims: [usize; 3],
    /// The leaf's own cubes `[lo, hi)` in box coordinates (the rest is gradient halo).
    cells: [(usize, usize); 3],
    bytes: Vec<u8>,
}

/// The mesh of a leaf whose samples need converting to `f32` (any type but `u8`) or
/// interpolating between the cut's two planes.
#[allow(clippy::too_many_arguments)]
fn leaf_samples_to_mesh(
    f: &Fetched,
    dtype: voxcast_store::DataType,
    two_planes: bool,
    cut: Option<(usize, f64)>,
    w0: f32,
    w1: f32,
    level: f32,
    spacing: [f32; 3],
) -> std::result::Result<Mesh, String> {
    // Per-thread scratch: fresh blocks of this size would each fault in new pages (the
    // allocator hands large blocks back to the kernel).
    SCRATCH.with(|scratch| {
        let (vals, interp) = &mut *scratch.borrow_mut();
        vals.clear();
        dtype.extend_f32(&f.bytes, vals);
        let block: &[f32] = if two_planes {
            interpolate(vals, f, cut.map_or(0, |c| c.0), w0, w1, interp);
            interp
        } else {
            vals
        };
        debug_assert_eq!(block.len(), f.dims.iter().product::<usize>());
        // Non-finite samples are missing data: the block's sweep leaves out the cubes and
        // edges that touch them.
        block_cells_to_mesh(block, f.dims, f.cells, level, spacing)
    })
}

/// [`seam_keys`] entry of a vertex on a halo edge that no face of the box's own cubes uses.
const DROPPED: u64 = u64::MAX - 1;

/// Which leaf owns each cube of the cut volume: a leaf owns the cubes whose lower corner it
/// owns, and leaves tile each region's part of the field on a grid (`StoreIndex::leaf_box`).
/// Welding counts with it how many leaves share a seam edge, so that the edge's entry is
/// dropped once all of them have been triangulated (memory bounded by the traversal's
/// frontier, not by the surface).
struct CubeOwners {
    vol_axes: [usize; 3],
    /// The cut's (axis, plane): the owner along the cut axis is the leaf holding `plane`.
    cut: Option<(usize, u64)>,
    /// Cubes along the cut volume's axes.
    cubes: [u64; 3],
    /// Per region and (t, z, y, x) axis, the leaf coordinate of every sample coordinate (table
    /// lookups instead of divisions: welding asks for up to four owners per seam vertex), and
    /// the region of each step.
    leaf_coord: Vec<[Vec<u32>; 4]>,
    region_of_step: Vec<u32>,
}

impl CubeOwners {
    fn new(index: &StoreIndex, vol_axes: [usize; 3], cut: Option<(usize, u64)>) -> Self {
        let mut region_of_step = vec![0u32; index.shape[0] as usize];
        for (r, spec) in index.regions.iter().enumerate() {
            let end = (spec.end as usize).min(region_of_step.len());
            for slot in &mut region_of_step[spec.start as usize..end] {
                *slot = r as u32;
            }
        }
        CubeOwners {
            vol_axes,
            cut,
            cubes: vol_axes.map(|a| index.shape[a].saturating_sub(1)),
            leaf_coord: index
                .regions
                .iter()
                .map(|r| {
                    std::array::from_fn(|a| {
                        let (base, leaf) = (if a == 0 { r.start } else { 0 }, r.leaf[a].max(1));
                        (0..index.shape[a])
                            .map(|c| (c.saturating_sub(base) / leaf) as u32)
                            .collect()
                    })
                })
                .collect(),
            region_of_step,
        }
    }

    /// The owning leaf of the cube with lower corner `q` (cut-volume coordinates), as its
    /// region and leaf coordinates.
    fn owner(&self, q: [u64; 3]) -> [u32; 5] {
        let mut p = [0u64; 4];
        for (k, &a) in self.vol_axes.iter().enumerate() {
            p[a] = q[k];
        }
        if let Some((axis, plane)) = self.cut {
            p[axis] = plane;
        }
        let r = self
            .region_of_step
            .get(p[0] as usize)
            .copied()
            .unwrap_or_default();
        let mut o = [r, 0, 0, 0, 0];
        if let Some(tables) = self.leaf_coord.get(r as usize) {
            for a in 0..4 {
                o[a + 1] = tables[a].get(p[a] as usize).copied().unwrap_or_default();
            }
        }
        o
    }

    /// For the grid edge at `g` (cut-volume coordinates) along cut-volume axis `along`: how many
    /// leaves own cubes that contain it, and how many of those lie in the cube range
    /// `[own_lo, own_hi)` (one box's own cubes).
    fn sharing(&self, g: [u64; 3], along: usize, own_lo: [u64; 3], own_hi: [u64; 3]) -> (u8, u8) {
        let others = match along {
            0 => [1, 2],
            1 => [0, 2],
            _ => [0, 1],
        };
        let mut seen: [[u32; 5]; 4] = [[0; 5]; 4];
        let (mut total, mut uses) = (0usize, 0u8);
        for corner in 0..4u64 {
            let mut q = g;
            let mut valid = true;
            for (bit, &d) in others.iter().enumerate() {
                if corner >> bit & 1 == 1 {
                    match g[d].checked_sub(1) {
                        Some(v) => q[d] = v,
                        None => valid = false,
                    }
                }
                valid &= q[d] < self.cubes[d];
            }
            if !valid || q[along] >= self.cubes[along] {
                continue;
            }
            let o = self.owner(q);
            if seen[..total].contains(&o) {
                continue;
            }
            seen[total] = o;
            total += 1;
            if (0..3).all(|d| own_lo[d] <= q[d] && q[d] < own_hi[d]) {
                uses += 1;
            }
        }
        (total as u8, uses)
    }
}

/// How many leaves share a seam vertex's grid edge: in all, and in the box at hand (a box may
/// merge several leaves).
#[derive(Debug, Clone, Copy)]
struct Shared {
    total: u8,
    uses: u8,
}

/// Per vertex of a box's mesh, what welding needs (worked out on the triangulating threads,
/// so that the serial part is one lookup per vertex): the global key
/// `((t·n1 + z)·n2 + y)·3 + axis` of its grid edge when the edge lies on a face of the box's
/// cell range and a cube of another box contains it (with the leaves sharing it), [`CUBE_PRIVATE`]
/// for a vertex no other box has, or [`DROPPED`]. `n12` is the cut volume's extent along its
/// middle and last axes.
fn seam_keys(f: &Fetched, m: &Mesh, n12: [u64; 2], owners: &CubeOwners) -> SeamKeys {
    let [n1, n2] = n12;
    let mut keys = vec![DROPPED; m.vertices.len()];
    let mut shared = vec![Shared { total: 0, uses: 0 }; m.vertices.len()];
    for t in &m.faces {
        for &v in t {
            keys[v as usize] = CUBE_PRIVATE;
        }
    }
    let [(z_lo, z_hi), (y_lo, y_hi), (x_lo, x_hi)] = f.cells;
    // The box's own cubes in cut-volume coordinates.
    let own_lo: [u64; 3] = std::array::from_fn(|k| f.cells[k].0 as u64 + f.origin[k]);
    let own_hi: [u64; 3] = std::array::from_fn(|k| f.cells[k].1 as u64 + f.origin[k]);
    // An edge on a face of the box's cell range (not along it) may be shared with a neighbour.
    let on_face =
        |c: u64, lo: usize, hi: usize, along: bool| !along && (c == lo as u64 || c == hi as u64);
    for ((k, sh), &edge) in keys.iter_mut().zip(shared.iter_mut()).zip(&m.edge_keys) {
        if *k == DROPPED || edge == CUBE_PRIVATE {
            continue;
        }
        let (z, y, x, axis) = edge_of_key(edge);
        let on_a_face = on_face(x, x_lo, x_hi, axis == 0)
            || on_face(y, y_lo, y_hi, axis == 1)
            || on_face(z, z_lo, z_hi, axis == 2);
        if on_a_face {
            let g = [z + f.origin[0], y + f.origin[1], x + f.origin[2]];
            // Mesh axis 0 (x) is the cut volume's last axis.
            let (total, uses) = owners.sharing(g, 2 - axis as usize, own_lo, own_hi);
            if total > uses {
                *k = ((g[0] * n1 + g[1]) * n2 + g[2]) * 3 + axis;
                *sh = Shared { total, uses };
            }
        }
    }
    (keys, shared)
}

/// Runs the query, calling `on_batch` on the calling thread for every non-empty batch, in order.
pub fn cut_to_mesh(
    store: &Store,
    index: &StoreIndex,
    level: f32,
    cut: Option<(usize, f64)>,
    options: &CutOptions,
    on_batch: &mut dyn FnMut(CutBatch) -> Result<()>,
) -> Result<CutStats> {
    run(store, index, level, cut, options, Sink::Batches(on_batch))
}

/// The whole mesh of a [`cut_to_mesh`] query: welding appends every batch to one mesh instead
/// of handing batches out (no second copy of the mesh, no per-batch buffers). `after_batch` is
/// called with the number of vertices so far after each batch; an error from it stops the
/// query (e.g. an interrupt).
pub fn cut_to_whole_mesh(
    store: &Store,
    index: &StoreIndex,
    level: f32,
    cut: Option<(usize, f64)>,
    options: &CutOptions,
    after_batch: &mut dyn FnMut(u64) -> Result<()>,
) -> Result<(Mesh, CutStats)> {
    let mut mesh = Mesh::default();
    let stats = run(
        store,
        index,
        level,
        cut,
        options,
        Sink::Whole {
            mesh: &mut mesh,
            after_batch,
        },
    )?;
    Ok((mesh, stats))
}

/// Where welded vertices and faces go.
enum Sink<'a> {
    /// A fresh [`CutBatch`] per batch, handed to the callback.
    Batches(&'a mut dyn FnMut(CutBatch) -> Result<()>),
    /// Appended to one mesh; the callback hears the vertex count after each batch.
    Whole {
        mesh: &'a mut Mesh,
        after_batch: &'a mut dyn FnMut(u64) -> Result<()>,
    },
}

fn run(
    store: &Store,
    index: &StoreIndex,
    level: f32,
    cut: Option<(usize, f64)>,
    options: &CutOptions,
    mut sink: Sink<'_>,
) -> Result<CutStats> {
    let t0 = Instant::now();
    let (spacing, origin) = (options.spacing, options.origin);
    // The index's leaves address this store's blocks only if it was built for this store.
    index.check_store(store)?;
    let cut = check_cut(index, cut)?;
    if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(StoreError::invalid(format!(
            "spacing {spacing:?} must be positive and finite"
        )));
    }
    let mut stats = CutStats::default();
    if level.is_nan() {
        return Ok(stats);
    }
    // Cut volume axes (of t, z, y, x) and the interpolation along the cut.
    let vol_axes: [usize; 3] = match cut {
        Some((c, _)) => {
            let v: Vec<usize> = (0..4).filter(|&a| a != c).collect();
            [v[0], v[1], v[2]]
        }
        None => [1, 2, 3],
    };
    let vshape: [u64; 3] = vol_axes.map(|a| index.shape[a]);
    let (plane, weight) = match cut {
        Some((_, at)) => {
            let lo = at.floor();
            (lo as u64, at - lo)
        }
        None => (0, 0.0),
    };
    let two_planes = weight > 0.0;
    let dtype = store.dtype();
    let item = dtype.size();

    let (tx, rx) = sync_channel::<FetchedBatch>(options.queue_batches.max(1));
    // Triangulated batches wait here for welding: while the caller's thread welds one, the
    // pool triangulates the next (welding is serial and was a third of a cut's meshing time).
    let (mesh_tx, mesh_rx) = sync_channel::<MeshedBatch>(1);
    let mut traversal = Ok(Default::default());
    let [_, n1, n2] = vshape;
    let owners = CubeOwners::new(index, vol_axes, cut.map(|(c, _)| (c, plane)));
    // Takes the receiver so that it is dropped when triangulating stops (an error downstream):
    // the traversal thread's next send then fails and it stops too.
    let triangulate = |rx: std::sync::mpsc::Receiver<FetchedBatch>,
                       mesh_tx: std::sync::mpsc::SyncSender<MeshedBatch>| {
        let w0 = (1.0 - weight) as f32;
        let w1 = weight as f32;
        for msg in rx.iter() {
            let meshed = msg.and_then(|(leaves, io)| {
                if options.read_only {
                    return Ok((leaves, io, Vec::new(), 0.0));
                }
                let tm = Instant::now();
                let meshes: Vec<Result<(Mesh, SeamKeys)>> = leaves
                    .par_iter()
                    .map(|f| {
                        let mesh = if dtype == voxcast_store::DataType::U8 && !two_planes {
                            // Bytes are the samples: no conversion.
                            block_cells_to_mesh(&f.bytes, f.dims, f.cells, level, spacing)
                        } else {
                            leaf_samples_to_mesh(f, dtype, two_planes, cut, w0, w1, level, spacing)
                        }
                        .map_err(StoreError::invalid)?;
                        let keys = seam_keys(f, &mesh, [n1, n2], &owners);
                        Ok((mesh, keys))
                    })
                    .collect();
                let meshes = meshes.into_iter().collect::<Result<Vec<_>>>()?;
                Ok((leaves, io, meshes, tm.elapsed().as_secs_f64()))
            });
            let failed = meshed.is_err();
            // A closed channel means welding stopped (an error there): stop too.
            if mesh_tx.send(meshed).is_err() || failed {
                break;
            }
        }
    };
    // Takes the receiver so that it is dropped when welding stops (an error, or the caller's
    // callback refusing more): the triangulating thread's next send then fails and it stops.
    let mut weld = |rx: std::sync::mpsc::Receiver<MeshedBatch>| -> Result<()> {
        // Global vertex ids of edges on leaf faces (the only ones two leaves share).
        let mut seam: SeamMap = SeamMap::default();
        let mut next_id = 0u64;
        let mut ids: Vec<u32> = Vec::new();
        for msg in rx.iter() {
            let (leaves, io, meshes, triangulate_secs) = msg?;
            stats.batches += 1;
            stats.bytes_read += io.bytes_read;
            stats.requests += io.requests;
            stats.block_bytes += io.block_bytes;
            stats.cache_hits += io.cache_hits;
            stats.payload_bytes += io.payload_bytes;
            stats.io_secs += io.elapsed_secs;
            if options.read_only {
                continue;
            }
            let tm = Instant::now();
            let first_vertex = next_id;
            let mut batch = Mesh::default();
            let out: &mut Mesh = match &mut sink {
                Sink::Batches(_) => &mut batch,
                Sink::Whole { mesh, .. } => mesh,
            };
            // An upper bound (seam vertices merge): a fresh batch gets exactly this, the whole
            // mesh grows geometrically.
            let nv: usize = meshes.iter().map(|m| m.0.vertices.len()).sum();
            out.vertices.reserve(nv);
            out.normals.reserve(nv);
            out.faces
                .reserve(meshes.iter().map(|m| m.0.faces.len()).sum());
            let faces_before = out.faces.len();
            for (f, (m, (keys, shared))) in leaves.iter().zip(&meshes) {
                let shift = [
                    f.origin[2] as f32 * spacing[0] + origin[0],
                    f.origin[1] as f32 * spacing[1] + origin[1],
                    f.origin[0] as f32 * spacing[2] + origin[2],
                ];
                ids.clear();
                for (v, &key) in keys.iter().enumerate() {
                    if key == DROPPED {
                        ids.push(u32::MAX);
                        continue;
                    }
                    let mut fresh = || {
                        let p = m.vertices[v];
                        out.vertices
                            .push([p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]]);
                        out.normals.push(m.normals[v]);
                        next_id += 1;
                        (next_id - 1) as u32
                    };
                    ids.push(if key == CUBE_PRIVATE {
                        fresh()
                    } else {
                        // The last leaf to use an edge takes its entry out: memory stays
                        // bounded by the edges between done and pending leaves.
                        let Shared { total, uses } = shared[v];
                        match seam.entry(key) {
                            Entry::Occupied(mut e) => {
                                let (id, left) = e.get_mut();
                                let id = *id;
                                *left = left.saturating_sub(uses);
                                if *left == 0 {
                                    e.remove();
                                }
                                id
                            }
                            Entry::Vacant(e) => {
                                let id = fresh();
                                e.insert((id, total - uses));
                                stats.seam_vertices += 1;
                                id
                            }
                        }
                    });
                }
                out.faces.extend(
                    m.faces
                        .iter()
                        .map(|t| [ids[t[0] as usize], ids[t[1] as usize], ids[t[2] as usize]]),
                );
                stats.seam_peak_entries = stats.seam_peak_entries.max(seam.len() as u64);
            }
            let new_faces = (out.faces.len() - faces_before) as u64;
            stats.vertices = next_id;
            stats.faces += new_faces;
            stats.mesh_secs += triangulate_secs + tm.elapsed().as_secs_f64();
            match &mut sink {
                Sink::Batches(on_batch) => {
                    if !batch.faces.is_empty() || !batch.vertices.is_empty() {
                        on_batch(CutBatch {
                            mesh: batch,
                            first_vertex,
                        })?;
                    }
                }
                Sink::Whole { after_batch, .. } => after_batch(next_id)?,
            }
        }
        stats.seam_entries_left = seam.len() as u64;
        Ok(())
    };
    let consumed = std::thread::scope(|s| {
        let producer = s.spawn(|| {
            let tx = tx;
            index.query(
                level,
                cut,
                options.fetch_depth,
                options.min_batch_leaves,
                options.max_batch_leaves,
                &mut |leaves: Vec<LeafRef>| {
                    let fetched = fetch(
                        store,
                        index,
                        &leaves,
                        cut,
                        plane,
                        two_planes,
                        vol_axes,
                        item,
                        options.gradient_halo,
                    );
                    let failed = fetched.is_err();
                    // A closed channel means the consumer stopped (an error there): stop too.
                    if tx.send(fetched).is_err() || failed {
                        return Err(StoreError::invalid("query stopped"));
                    }
                    Ok(())
                },
            )
        });
        // The sender moves in: welding's receiver ends when triangulating does.
        let triangulator = s.spawn(|| triangulate(rx, mesh_tx));
        let consumed = weld(mesh_rx);
        let triangulated = triangulator.join();
        traversal = producer.join().unwrap_or_else(|_| {
            Err(StoreError::invalid(
                "internal: the traversal thread panicked",
            ))
        });
        consumed.and(
            triangulated
                .map_err(|_| StoreError::invalid("internal: the triangulating thread panicked")),
        )
    });
    consumed?;
    let t = traversal?;
    stats.visited_nodes = t.visited_nodes;
    stats.active_leaves = t.active_leaves;
    stats.traversal_secs = t.secs;
    stats.total_secs = t0.elapsed().as_secs_f64();
    Ok(stats)
}

/// Reads a batch of leaves: for each, its owned box plus one sample of halo on the high side of
/// the cut volume's axes, on the plane(s) of the cut.
#[allow(clippy::too_many_arguments)]
fn fetch(
    store: &Store,
    index: &StoreIndex,
    leaves: &[LeafRef],
    cut: Option<(usize, f64)>,
    plane: u64,
    two_planes: bool,
    vol_axes: [usize; 3],
    item: usize,
    gradient_halo: bool,
) -> Result<(Vec<Fetched>, voxcast_store::IoStats)> {
    // Each leaf owns the samples [own_lo, own_hi) and the cubes up to its last sample (or the
    // field's end); runs of leaves adjacent along the cut volume's last axis (consecutive in
    // storage order) merge into one box: fewer, longer rows to read into and triangulate, and
    // the halo between them is read once.
    const MAX_RUN: u64 = 8;
    let run_axis = vol_axes[2];
    let mut owned: Vec<([u64; 4], [u64; 4], u64)> = Vec::with_capacity(leaves.len());
    for &leaf in leaves {
        let (own_lo, own_hi) = index.leaf_box(leaf);
        let cell_end: [u64; 4] = std::array::from_fn(|a| own_hi[a].min(index.shape[a] - 1));
        if vol_axes.iter().any(|&a| cell_end[a] <= own_lo[a]) {
            continue; // no cubes: only samples its neighbours use
        }
        if let Some((prev_lo, prev_end, count)) = owned.last_mut() {
            let same_elsewhere = (0..4).all(|a| {
                a == run_axis
                    || cut.is_some_and(|(c, _)| c == a)
                    || (prev_lo[a] == own_lo[a] && prev_end[a] == cell_end[a])
            });
            if same_elsewhere && prev_end[run_axis] == own_lo[run_axis] && *count < MAX_RUN {
                prev_end[run_axis] = cell_end[run_axis];
                *count += 1;
                continue;
            }
        }
        owned.push((own_lo, cell_end, 1));
    }
    let halo = u64::from(gradient_halo);
    let mut boxes = Vec::with_capacity(owned.len());
    for (own_lo, cell_end, _) in owned {
        // Axes outside the cut volume (the single step of a 3-D store) keep one sample.
        let (mut lo, mut hi) = (own_lo, own_lo.map(|v| v + 1));
        let mut cells = [(0usize, 0usize); 3];
        for (k, &a) in vol_axes.iter().enumerate() {
            lo[a] = own_lo[a].saturating_sub(halo);
            hi[a] = (cell_end[a] + 1 + halo).min(index.shape[a]);
            cells[k] = ((own_lo[a] - lo[a]) as usize, (cell_end[a] - lo[a]) as usize);
        }
        if let Some((c, _)) = cut {
            lo[c] = plane;
            hi[c] = plane + if two_planes { 2 } else { 1 };
        }
        let dims: [usize; 3] = vol_axes.map(|a| (hi[a] - lo[a]) as usize);
        boxes.push((lo, hi, dims, cells));
    }
    let sels: Vec<Vec<voxcast_grid::AxisSelection>> = boxes
        .iter()
        .map(|(lo, hi, _, _)| selection(index.store_ndim, lo, hi))
        .collect();
    let mut bufs: Vec<Vec<u8>> = boxes
        .iter()
        .map(|(lo, hi, _, _)| {
            vec![0u8; (0..4).map(|a| (hi[a] - lo[a]) as usize).product::<usize>() * item]
        })
        .collect();
    if !boxes.is_empty() {
        let mut queries: Vec<(&[voxcast_grid::AxisSelection], &mut [u8])> = sels
            .iter()
            .zip(bufs.iter_mut())
            .map(|(s, b)| (s.as_slice(), b.as_mut_slice()))
            .collect();
        store.read_many(&mut queries)?;
    }
    let io = if boxes.is_empty() {
        Default::default()
    } else {
        store.last_io()
    };
    let fetched = boxes
        .into_iter()
        .zip(bufs)
        .map(|((lo, _, dims, cells), bytes)| Fetched {
            origin: vol_axes.map(|a| lo[a]),
            dims,
            cells,
            bytes,
        })
        .collect();
    Ok((fetched, io))
}

/// `w0 · plane0 + w1 · plane1` of a box with two planes along (t, z, y, x) axis `cut`.
fn interpolate(vals: &[f32], f: &Fetched, cut: usize, w0: f32, w1: f32, out: &mut Vec<f32>) {
    // The 4-D box is the 3-D dims with a 2 inserted at `cut`.
    let mut shape4 = [0usize; 4];
    let mut k = 0;
    for (a, s) in shape4.iter_mut().enumerate() {
        if a == cut {
            *s = 2;
        } else {
            *s = f.dims[k];
            k += 1;
        }
    }
    let inner: usize = shape4[cut + 1..].iter().product();
    let outer: usize = shape4[..cut].iter().product();
    out.clear();
    for o in 0..outer {
        let base = o * 2 * inner;
        let (p0, p1) = (
            &vals[base..base + inner],
            &vals[base + inner..base + 2 * inner],
        );
        out.extend(p0.iter().zip(p1).map(|(&a, &b)| w0 * a + w1 * b));
    }
}

thread_local! {
    /// Samples as f32 and their interpolation, reused by the triangulating threads.
    static SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

#[cfg(test)]
mod tests {
    use super::*;
    use voxcast_index::store_index::{plan_regions, IndexKind};
    use voxcast_store::layout::{self, bricks::Region, LayoutParams};
    use voxcast_store::{DataType, FieldInfo, ReadOptions, StoreWriter};

    /// A smooth 4-D u8 field, (t, z, y, x).
    fn field(shape: [usize; 4]) -> Vec<u8> {
        let mut v = Vec::with_capacity(shape.iter().product());
        for t in 0..shape[0] {
            for z in 0..shape[1] {
                for y in 0..shape[2] {
                    for x in 0..shape[3] {
                        let r = ((x as f32 - 8.0 - t as f32 * 0.7).powi(2)
                            + (y as f32 - 7.0).powi(2)
                            + (z as f32 - 6.5).powi(2))
                        .sqrt();
                        v.push((r * 17.0).min(255.0) as u8);
                    }
                }
            }
        }
        v
    }

    fn write(dir: &std::path::Path, shape: [usize; 4], data: &[u8], regions: Vec<Region>) -> Store {
        let shape64: Vec<u64> = shape.iter().map(|&s| s as u64).collect();
        let p = LayoutParams::Bricks {
            regions,
            cell: vec![4, 4, 4],
            kind: "ia".into(),
        };
        let plan = layout::plan(&shape64, DataType::U8, &p, 1 << 30).unwrap();
        let info = FieldInfo {
            shape: shape64.clone(),
            dtype: DataType::U8,
            dims: ["t", "z", "y", "x"].map(String::from).to_vec(),
            spacing: vec![1.0; 4],
            origin: vec![0.0; 4],
            source: None,
        };
        let path = dir.join("s.zarr");
        let w = StoreWriter::create(&path, info, plan, 1 << 30, true).unwrap();
        assert_eq!(w.tile_shape().to_vec(), shape64);
        w.write_tile(&[0, 0, 0, 0], data).unwrap();
        let path = w.finish().unwrap();
        Store::open(
            &path,
            ReadOptions {
                direct: false,
                ..Default::default()
            },
        )
        .unwrap()
    }

    /// The cut volume by plain indexing, interpolated like the query does.
    fn cut_volume(data: &[u8], shape: [usize; 4], axis: usize, at: f64) -> (Vec<f32>, [usize; 3]) {
        let lo = at.floor() as usize;
        let w = at - lo as f64;
        let (w0, w1) = ((1.0 - w) as f32, w as f32);
        let dims: Vec<usize> = (0..4).filter(|&a| a != axis).map(|a| shape[a]).collect();
        let mut out = Vec::new();
        let idx = |c: [usize; 4]| ((c[0] * shape[1] + c[1]) * shape[2] + c[2]) * shape[3] + c[3];
        for i in 0..dims[0] {
            for j in 0..dims[1] {
                for k in 0..dims[2] {
                    let mut c = [0usize; 4];
                    let mut rest = [i, j, k].into_iter();
                    for (a, slot) in c.iter_mut().enumerate() {
                        *slot = if a == axis {
                            lo
                        } else {
                            rest.next().unwrap_or(0)
                        };
                    }
                    let v0 = f32::from(data[idx(c)]);
                    let v = if w > 0.0 {
                        c[axis] += 1;
                        w0 * v0 + w1 * f32::from(data[idx(c)])
                    } else {
                        v0
                    };
                    out.push(v);
                }
            }
        }
        (out, [dims[0], dims[1], dims[2]])
    }

    #[test]
    fn every_kind_and_cut_matches_extracting_the_cut_volume() {
        let dir = tempfile::tempdir().unwrap();
        let shape = [9usize, 13, 14, 17];
        let data = field(shape);
        let regions = vec![
            Region {
                start: 0,
                end: 4,
                steps: 2,
            },
            Region {
                start: 4,
                end: 9,
                steps: 4,
            },
        ];
        let store = write(dir.path(), shape, &data, regions);
        let shape4 = [9u64, 13, 14, 17];
        for kind in IndexKind::ALL {
            let regions = plan_regions(kind, &shape4, 4, &[(0, 4, 0.5), (4, 9, 1.0)], 8).unwrap();
            let index = StoreIndex::build(&store, kind, regions, 1 << 20, &mut |_, _| {}).unwrap();
            // The on-disk form round-trips.
            let back = StoreIndex::decode(&index.encode(), std::path::Path::new("x")).unwrap();
            assert_eq!(back.trees, index.trees);
            for (axis, at) in [(0, 3.0), (0, 5.5), (1, 6.25), (2, 13.0), (3, 8.5), (3, 0.0)] {
                let (vol, dims) = cut_volume(&data, shape, axis, at);
                let want = crate::volume_to_mesh(&vol, dims, 100.5, [1.0; 3]).unwrap();
                for depth in [0, 1, 3] {
                    let mut got = Mesh::default();
                    let options = CutOptions {
                        fetch_depth: depth,
                        max_batch_leaves: 7,
                        ..Default::default()
                    };
                    let stats = cut_to_mesh(
                        &store,
                        &index,
                        100.5,
                        Some((axis, at)),
                        &options,
                        &mut |b| {
                            assert_eq!(b.first_vertex as usize, got.vertices.len());
                            got.vertices.extend(b.mesh.vertices);
                            got.normals.extend(b.mesh.normals);
                            got.faces.extend(b.mesh.faces);
                            Ok(())
                        },
                    )
                    .unwrap();
                    let what = format!("{} cut {axis}={at} depth {depth}", kind.name());
                    // The whole-mesh form is the concatenated batches, exactly; its callback
                    // hears the vertex count after each batch.
                    let mut ticks = Vec::new();
                    let (whole, whole_stats) = cut_to_whole_mesh(
                        &store,
                        &index,
                        100.5,
                        Some((axis, at)),
                        &options,
                        &mut |n| {
                            ticks.push(n);
                            Ok(())
                        },
                    )
                    .unwrap();
                    assert_eq!(whole.vertices, got.vertices, "{what}");
                    assert_eq!(whole.normals, got.normals, "{what}");
                    assert_eq!(whole.faces, got.faces, "{what}");
                    assert_eq!(ticks.len() as u64, whole_stats.batches, "{what}");
                    assert_eq!(
                        ticks.last().copied().unwrap_or(0),
                        whole.vertices.len() as u64
                    );
                    assert_eq!(whole_stats.faces, stats.faces, "{what}");
                    // Welding drops every entry once its last leaf used it (exact counts),
                    // and holds only part of them at any time.
                    assert_eq!(stats.seam_entries_left, 0, "{what}");
                    if stats.seam_vertices > 100 {
                        assert!(stats.seam_peak_entries * 2 < stats.seam_vertices, "{what}");
                    }
                    assert_eq!(got.faces.len(), want.faces.len(), "{what}");
                    assert_eq!(got.vertices.len(), want.vertices.len(), "{what}");
                    assert!(stats.active_leaves > 0 && stats.faces == got.faces.len() as u64);
                    // Same vertex positions.
                    let key = |v: &[f32; 3]| v.map(|c| (c * 1000.0).round() as i64);
                    let mut a: Vec<_> = got.vertices.iter().map(key).collect();
                    let mut b: Vec<_> = want.vertices.iter().map(key).collect();
                    a.sort_unstable();
                    b.sort_unstable();
                    assert_eq!(a, b, "{what}");
                }
            }
        }
    }

    /// A store of `field(shape)` with one-step bricks and its T-BON index.
    fn tbon_store(dir: &std::path::Path, shape: [usize; 4]) -> (Store, StoreIndex) {
        let regions = vec![Region {
            start: 0,
            end: shape[0] as u64,
            steps: 1,
        }];
        let store = write(dir, shape, &field(shape), regions);
        let shape4 = shape.map(|n| n as u64);
        let regions = plan_regions(IndexKind::Tbon, &shape4, 4, &[], 8).unwrap();
        let index =
            StoreIndex::build(&store, IndexKind::Tbon, regions, 1 << 20, &mut |_, _| {}).unwrap();
        (store, index)
    }

    #[test]
    fn bad_cuts_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let (store, index) = tbon_store(dir.path(), [3, 5, 5, 5]);
        let run = |cut| {
            cut_to_mesh(
                &store,
                &index,
                50.0,
                cut,
                &CutOptions::default(),
                &mut |_| Ok(()),
            )
        };
        assert!(matches!(
            run(Some((0, 2.5))),
            Err(StoreError::OutOfRange(_))
        ));
        assert!(matches!(
            run(Some((5, 1.0))),
            Err(StoreError::InvalidArgument(_))
        ));
        assert!(matches!(run(None), Err(StoreError::InvalidArgument(_))));
        assert!(run(Some((1, 4.0))).is_ok());
    }

    /// A callback that refuses more stops all three stages and its error comes back (no hang,
    /// however many batches were still in flight); read-only runs produce no batches.
    #[test]
    fn a_refusing_callback_stops_the_pipeline() {
        let dir = tempfile::tempdir().unwrap();
        let (store, index) = tbon_store(dir.path(), [4, 24, 24, 24]);
        // Tiny batches: many of them queue up behind the refusing callback.
        let options = CutOptions {
            min_batch_leaves: 1,
            max_batch_leaves: 2,
            ..CutOptions::default()
        };
        let mut all = 0;
        let stats = cut_to_mesh(&store, &index, 100.5, Some((0, 1.0)), &options, &mut |_| {
            all += 1;
            Ok(())
        })
        .unwrap();
        assert!(all > 3 && stats.faces > 0, "{all} batches");
        let mut seen = 0;
        let refused = cut_to_mesh(&store, &index, 100.5, Some((0, 1.0)), &options, &mut |_| {
            seen += 1;
            if seen == 2 {
                Err(StoreError::invalid("enough"))
            } else {
                Ok(())
            }
        });
        assert!(matches!(refused, Err(StoreError::InvalidArgument(m)) if m == "enough"));
        assert_eq!(seen, 2);
        // The whole-mesh form stops the same way (an interrupt between batches).
        let mut ticks = 0;
        let stopped =
            cut_to_whole_mesh(&store, &index, 100.5, Some((0, 1.0)), &options, &mut |_| {
                ticks += 1;
                if ticks == 2 {
                    Err(StoreError::invalid("interrupted"))
                } else {
                    Ok(())
                }
            });
        assert!(matches!(stopped, Err(StoreError::InvalidArgument(m)) if m == "interrupted"));
        assert_eq!(ticks, 2);
        let read_only = CutOptions {
            read_only: true,
            ..options
        };
        let mut batches = 0;
        let ro = cut_to_mesh(
            &store,
            &index,
            100.5,
            Some((0, 1.0)),
            &read_only,
            &mut |_| {
                batches += 1;
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(batches, 0);
        assert!(ro.batches > 3 && ro.payload_bytes > 0 && ro.faces == 0);
    }
}
