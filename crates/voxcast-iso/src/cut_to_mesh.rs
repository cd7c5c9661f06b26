//! Index-driven isosurfaces of a store's hyperplane cut (dissertation §4.2–4.3): the traversal
//! finds the active leaves, each delayed-fetch batch is read in one plan (storage order,
//! coalesced, through the block cache), the leaves' cut planes are interpolated where the cut
//! falls between grid planes or time steps, triangulated leaf by leaf in parallel, welded across
//! leaves and batches by their shared grid edges, and handed out as mesh batches.
//!
//! Two threads form a pipeline: one traverses and reads, the caller's thread triangulates and
//! consumes, with at most `queue_batches` fetched batches between them, so traversal and
//! triangulation overlap the I/O and memory is bounded by the batch size, not the field.
//!
//! The cut volume has the three (t, z, y, x) axes other than the cut, in that order; a 3-D store
//! without a cut is its own volume. Mesh coordinates are `(x, y, z)` = the cut volume's last,
//! middle and first axis, in world units (spacing and origin of those axes).

use std::collections::HashMap;
use std::sync::mpsc::sync_channel;
use std::time::Instant;

use rayon::prelude::*;
use voxcast_index::store_index::{selection, LeafRef, StoreIndex};
use voxcast_store::{Result, Store, StoreError};

use crate::volume_to_mesh::{block_to_mesh, Mesh, CUBE_PRIVATE};

/// How a cut query runs.
#[derive(Debug, Clone)]
pub struct CutOptions {
    /// Tree depth at which delayed fetching flushes the queued leaves (0 = after the whole tree).
    pub fetch_depth: usize,
    /// Most leaves in one batch.
    pub max_batch_leaves: usize,
    /// Fetched batches waiting for triangulation at most.
    pub queue_batches: usize,
    /// Read only (traversal and I/O, no triangulation): the I/O reference of a query.
    pub read_only: bool,
    /// The cut volume's voxel spacing and origin, (x, y, z) order.
    pub spacing: [f32; 3],
    pub origin: [f32; 3],
}

impl Default for CutOptions {
    fn default() -> Self {
        CutOptions {
            fetch_depth: 2,
            max_batch_leaves: 2048,
            queue_batches: 2,
            read_only: false,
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
    pub mesh_secs: f64,
    pub total_secs: f64,
    pub vertices: u64,
    pub faces: u64,
}

/// The cut as (axis of (t, z, y, x), position), checked against the index's field.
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
            let n = index.shape[axis];
            if !(at.is_finite() && at >= 0.0 && at <= (n - 1) as f64) {
                return Err(StoreError::OutOfRange(format!(
                    "cut position {at} is outside axis {axis}, whose grid values run 0..{}",
                    n - 1
                )));
            }
            Ok(Some((axis, at)))
        }
    }
}

/// A fetched leaf: its box on the cut volume's axes and its samples.
struct Fetched {
    /// Lower corner and extent on the cut volume's three axes.
    origin: [u64; 3],
    dims: [usize; 3],
    bytes: Vec<u8>,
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
    let t0 = Instant::now();
    let (spacing, origin) = (options.spacing, options.origin);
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

    let (tx, rx) = sync_channel::<Result<(Vec<Fetched>, voxcast_store::IoStats)>>(
        options.queue_batches.max(1),
    );
    let mut traversal = Ok(Default::default());
    let mut consume = || -> Result<()> {
        // Global vertex ids of edges on leaf faces (the only ones two leaves share).
        let mut seam: HashMap<u64, u32> = HashMap::new();
        let mut next_id = 0u64;
        let [_, n1, n2] = vshape;
        let w0 = (1.0 - weight) as f32;
        let w1 = weight as f32;
        for msg in rx.iter() {
            let (leaves, io) = msg?;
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
            let meshes: Vec<Result<Mesh>> = leaves
                .par_iter()
                .map(|f| {
                    let mut vals = Vec::with_capacity(f.bytes.len() / item);
                    dtype.extend_f32(&f.bytes, &mut vals);
                    let n: usize = f.dims.iter().product();
                    let block: Vec<f32> = if two_planes {
                        // The two planes of the cut axis are interleaved by the box's C order:
                        // plane offset = stride of the cut axis in the 4-D box.
                        interpolate(&vals, f, cut.map_or(0, |c| c.0), w0, w1)
                    } else {
                        vals
                    };
                    debug_assert_eq!(block.len(), n);
                    block_to_mesh(&block, f.dims, level, spacing).map_err(StoreError::invalid)
                })
                .collect();
            let mut out = CutBatch {
                mesh: Mesh::default(),
                first_vertex: next_id,
            };
            for (f, m) in leaves.iter().zip(meshes) {
                let m = m?;
                let [d0, d1, d2] = f.dims;
                let shift = [
                    f.origin[2] as f32 * spacing[0] + origin[0],
                    f.origin[1] as f32 * spacing[1] + origin[1],
                    f.origin[0] as f32 * spacing[2] + origin[2],
                ];
                let mut ids = Vec::with_capacity(m.vertices.len());
                for (v, &key) in m.edge_keys.iter().enumerate() {
                    let mut fresh = || {
                        let p = m.vertices[v];
                        out.mesh
                            .vertices
                            .push([p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]]);
                        out.mesh.normals.push(m.normals[v]);
                        next_id += 1;
                        (next_id - 1) as u32
                    };
                    if key == CUBE_PRIVATE {
                        ids.push(fresh());
                        continue;
                    }
                    let axis = (key % 3) as usize;
                    let cell = key / 3;
                    let x = (cell % d2 as u64) as usize;
                    let y = ((cell / d2 as u64) % d1 as u64) as usize;
                    let z = (cell / (d2 as u64 * d1 as u64)) as usize;
                    let on_face =
                        |c: usize, d: usize, along: bool| !along && (c == 0 || c + 1 == d);
                    let shared = on_face(x, d2, axis == 0)
                        || on_face(y, d1, axis == 1)
                        || on_face(z, d0, axis == 2);
                    if !shared {
                        ids.push(fresh());
                        continue;
                    }
                    let g = [
                        z as u64 + f.origin[0],
                        y as u64 + f.origin[1],
                        x as u64 + f.origin[2],
                    ];
                    let gkey = ((g[0] * n1 + g[1]) * n2 + g[2]) * 3 + axis as u64;
                    let id = match seam.get(&gkey) {
                        Some(&id) => id,
                        None => {
                            let id = fresh();
                            seam.insert(gkey, id);
                            id
                        }
                    };
                    ids.push(id);
                }
                out.mesh.faces.extend(
                    m.faces
                        .iter()
                        .map(|t| [ids[t[0] as usize], ids[t[1] as usize], ids[t[2] as usize]]),
                );
            }
            stats.vertices += out.mesh.vertices.len() as u64;
            stats.faces += out.mesh.faces.len() as u64;
            stats.mesh_secs += tm.elapsed().as_secs_f64();
            if !out.mesh.faces.is_empty() || !out.mesh.vertices.is_empty() {
                on_batch(out)?;
            }
        }
        Ok(())
    };
    let consumed = std::thread::scope(|s| {
        let producer = s.spawn(|| {
            let tx = tx;
            index.query(
                level,
                cut,
                options.fetch_depth,
                options.max_batch_leaves,
                &mut |leaves: Vec<LeafRef>| {
                    let fetched = fetch(
                        store, index, &leaves, cut, plane, two_planes, vol_axes, item,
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
        let consumed = consume();
        traversal = producer.join().unwrap_or_else(|_| {
            Err(StoreError::invalid(
                "internal: the traversal thread panicked",
            ))
        });
        consumed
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
) -> Result<(Vec<Fetched>, voxcast_store::IoStats)> {
    let mut boxes = Vec::with_capacity(leaves.len());
    for &leaf in leaves {
        let (mut lo, mut hi) = index.leaf_box(leaf);
        for (h, &n) in hi.iter_mut().zip(&index.shape) {
            *h = (*h + 1).min(n);
        }
        if let Some((c, _)) = cut {
            lo[c] = plane;
            hi[c] = plane + if two_planes { 2 } else { 1 };
        }
        let dims: [usize; 3] = vol_axes.map(|a| (hi[a] - lo[a]) as usize);
        if dims.iter().any(|&d| d < 2) {
            continue; // no cells: only the halo of its neighbours
        }
        boxes.push((lo, hi, dims));
    }
    let sels: Vec<Vec<voxcast_grid::AxisSelection>> = boxes
        .iter()
        .map(|(lo, hi, _)| selection(index.store_ndim, lo, hi))
        .collect();
    let mut bufs: Vec<Vec<u8>> = boxes
        .iter()
        .map(|(lo, hi, _)| {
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
        .map(|((lo, _, dims), bytes)| Fetched {
            origin: vol_axes.map(|a| lo[a]),
            dims,
            bytes,
        })
        .collect();
    Ok((fetched, io))
}

/// `w0 · plane0 + w1 · plane1` of a box with two planes along (t, z, y, x) axis `cut`.
fn interpolate(vals: &[f32], f: &Fetched, cut: usize, w0: f32, w1: f32) -> Vec<f32> {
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
    let mut out = Vec::with_capacity(vals.len() / 2);
    for o in 0..outer {
        let base = o * 2 * inner;
        let (p0, p1) = (
            &vals[base..base + inner],
            &vals[base + inner..base + 2 * inner],
        );
        out.extend(p0.iter().zip(p1).map(|(&a, &b)| w0 * a + w1 * b));
    }
    out
}
