//! One frame: stage 1 (segment lists) and stage 2 (sampling) running concurrently.
//!
//! Stage 1 walks the tiles in Z order and pushes each tile's work into a queue (the Cell mailbox's
//! role); `threads` stage-2 workers take tiles as they free up. In memory the workers produce the
//! tiles themselves ([`cooperative`]); paged volumes give stage 1 its own thread, which pins each
//! tile's bricks ahead of the workers through a bounded queue. Both stages record when they are
//! busy, so a frame reports stage-1 busy time, mean stage-2 busy time per worker and the time both
//! were busy at once (the data of Figs 5.9 and 6.6).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, TryLockError};
use std::time::Instant;

use serde::Serialize;

use crate::camera::{Camera, WorldFromVoxel};
use crate::kernel::{render_tile, KernelCtx, KernelKind, Shading, TileCounters};
use crate::leaf_grid::LeafGrid;
use crate::minmax_tree::{MinMaxTree, Occupancy};
use crate::paged_volume::{bricks_for_tile, PagedVolume, SampleKind, BRICK_SAMPLES};
use crate::segment_lists::{
    approximation_margin, choose_k, merge_intervals, tiles_in_z_order, ListMode, Stage1, TileWork,
    TILE,
};
use crate::tile_pixels::{to_bytes, Background};
use crate::tile_queue::TileQueue;
use crate::transfer_function::{Table, TransferFunction};
use crate::volume::Volume;
use crate::RenderError;

/// How stage 2 skips samples in empty leaves inside a segment (§5.3.2 "refining").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refining {
    Off,
    /// The paper's per-subtile universal-hash tables of non-empty leaves, built by stage 1.
    Hash,
    /// One exact bit per leaf for the whole frame (4 KiB for 256³ at 8³ leaves): no false
    /// positives and no stage-1 work. The hash tables exist because an SPE's 256 KiB local store
    /// cannot hold the leaf map; a core's L1 can.
    Bitmap,
}

/// Largest image edge accepted (a 16k×16k RGBA f32 frame is already 4 GiB).
pub const MAX_IMAGE_EDGE: usize = 16384;

#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    pub width: usize,
    pub height: usize,
    /// Samples per smallest voxel spacing: the sample distance is `min_spacing / sampling_rate`.
    pub sampling_rate: f64,
    /// `false` is the reference mode: no skipping, no early termination, no approximation.
    pub accel: bool,
    /// Opacity at which a ray stops (accelerated mode only).
    pub early_termination: f32,
    pub approximation: bool,
    pub refining: Refining,
    /// Subtile edge for the approximation; `None` picks the largest Proposition 1 allows.
    pub k: Option<usize>,
    /// Edge (cells) of the nodes stage 1 walks; `None` is [`default_list_leaf`] of the volume.
    /// Coarser lists cost stage 1 less; stage 2 still skips at the tree's leaves.
    pub list_leaf: Option<usize>,
    /// Join a subtile's ranges closer than this many samples (`None`: the default).
    pub merge_gap: Option<u32>,
    /// Stage 1 intersects corner rays with dilated leaves exactly (the default) instead of taking
    /// whole empty leaves next to occupied ones (see [`crate::leaf_grid`]). Measured: the coarse
    /// walk halves stage 1 (brain 4.0 → 1.9 ms) but adds 45 % skipped samples and 6 % frame time.
    pub exact_lists: bool,
    pub threads: usize,
    pub kernel: Option<KernelKind>,
    pub shading: Option<Shading>,
    /// Straight (r, g, b, a) in 0..1, composited behind the volume.
    pub background: [f32; 4],
    /// Paged volumes: tiles stage 1 may run ahead of stage 2 (each holds its bricks pinned
    /// until rendered). In memory the workers produce tiles as they need them, so no bound
    /// applies.
    pub queue_tiles: usize,
    /// Fill [`Image::rgba8`] (bytes, converted by the workers tile by tile) instead of
    /// [`Image::rgba`]: a 512² frame's serial float-to-byte pass cost ~1 ms.
    pub rgba8: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            width: 512,
            height: 512,
            sampling_rate: 1.0,
            accel: true,
            early_termination: 0.99,
            approximation: true,
            refining: Refining::Bitmap,
            k: None,
            list_leaf: None,
            merge_gap: None,
            exact_lists: true,
            threads: 1,
            kernel: None,
            shading: None,
            background: [0.0; 4],
            queue_tiles: 32,
            rgba8: false,
        }
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct FrameStats {
    pub frame_secs: f64,
    pub setup_secs: f64,
    pub stage1_busy_secs: f64,
    /// Mean over workers of the time each spent rendering tiles.
    pub stage2_busy_secs: f64,
    /// The busiest worker's rendering time (load balance: compare with the mean).
    pub stage2_max_busy_secs: f64,
    /// Wall time during which stage 1 and at least one stage-2 worker were both busy.
    pub overlap_secs: f64,
    /// Wall time from the frame's start until the first tile reached stage 2.
    pub first_tile_secs: f64,
    pub num_samples: u64,
    pub num_skipped_samples: u64,
    pub num_rays: u64,
    pub num_terminated_rays: u64,
    pub num_traced_rays: u64,
    pub num_tiles: usize,
    pub k: usize,
    pub margin_voxels: f64,
    /// Edge (cells) of the nodes stage 1 walked.
    pub list_leaf: usize,
    pub num_nonempty_leaves: usize,
    pub num_leaves: usize,
    pub threads: usize,
    pub kernel: String,
    pub mode: String,
    pub step_world: f64,
    /// Paged volumes: bricks read from the source this frame, their bytes and read time, and
    /// the bytes the source read from storage for them.
    pub bricks_loaded: u64,
    pub bytes_loaded: u64,
    pub store_bytes_read: u64,
    pub load_secs: f64,
    pub evictions: u64,
}

/// A rendered frame: straight-alpha RGBA, row-major from the top-left. Exactly one of the two
/// pixel buffers is filled: `rgba` (0..1 floats) by default, `rgba8` (rounded bytes, 4 per
/// pixel) when [`RenderOptions::rgba8`] asked for bytes.
#[derive(Debug, Clone)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub rgba: Vec<[f32; 4]>,
    pub rgba8: Vec<u8>,
}

impl Image {
    /// Rounded 8-bit RGBA, row-major (4 bytes per pixel).
    pub fn to_rgba8(&self) -> Vec<u8> {
        if self.rgba.is_empty() {
            return self.rgba8.clone();
        }
        let mut out = vec![0u8; 4 * self.rgba.len()];
        for (o, p) in out.chunks_exact_mut(4).zip(&self.rgba) {
            o.copy_from_slice(&to_bytes(p));
        }
        out
    }
}

/// A volume prepared for rendering many frames: samples, world transform and min/max tree.
#[derive(Debug)]
pub struct Renderer {
    /// The samples (dense), or only the dims when `paged` holds the volume.
    pub volume: Volume,
    pub paged: Option<PagedVolume>,
    pub world_from_voxel: WorldFromVoxel,
    pub tree: MinMaxTree,
    /// The last frame's per-transfer-function state, reused while the key stays the same.
    prepared: Mutex<Option<Arc<Prepared>>>,
    /// The last frame size's tile order.
    tile_order: Mutex<Option<Arc<TileOrder>>>,
    /// Frames rendered (paged frames alternate the tile order by it).
    frames: AtomicU64,
    /// Held through a paged frame: frames of one brick pool run one at a time (each pins
    /// bricks and waits for slots; two at once could each hold what the other waits for).
    paged_frame: Mutex<()>,
}

/// What a frame derives from its transfer function, sample distance and list level alone: the
/// table, the tree's classification and the leaf grid. A user moving the camera keeps all
/// three, and rebuilding them cost ~0.7 ms a frame (a tenth of a sparse volume's frame).
#[derive(Debug)]
struct Prepared {
    tf: TransferFunction,
    step_bits: u64,
    list_level: usize,
    exact: bool,
    table: Table,
    occupancy: Occupancy,
    grid: LeafGrid,
    /// Paged volumes: the bricks holding non-empty leaves, unshaded and shaded
    /// ([`PagedVolume::bricks_for_leaves`]), made by the first frame that needs them.
    needed_bricks: [std::sync::OnceLock<Vec<bool>>; 2],
}

#[derive(Debug)]
struct TileOrder {
    width: usize,
    height: usize,
    tiles: Vec<(usize, usize)>,
    /// The same tiles last to first: paged frames alternate the two orders, so that a frame
    /// starts on the bricks the previous one ended with (still in the pool) instead of on the
    /// least recently used ones, which LRU would evict just before they are needed again.
    reversed: Vec<(usize, usize)>,
}

/// Busy intervals, seconds since the frame's start.
type Spans = Vec<(f64, f64)>;

/// What one stage-2 worker accumulates over a frame.
struct WorkerState {
    spans: Spans,
    counters: TileCounters,
    first: f64,
    buf: Vec<[f32; 4]>,
    bytes: Vec<[u8; 4]>,
}

impl WorkerState {
    fn new() -> Self {
        Self {
            spans: Vec::new(),
            counters: TileCounters::default(),
            first: f64::INFINITY,
            buf: vec![[0f32; 4]; TILE * TILE],
            bytes: vec![[0u8; 4]; TILE * TILE],
        }
    }
}

/// Total length of a span set's union (consumes the spans).
fn union_length(spans: Spans) -> f64 {
    let mut spans = spans;
    merge_intervals(&mut spans).iter().map(|(a, b)| b - a).sum()
}

/// Length of the intersection of two span sets' unions (consumes the spans).
fn overlap_length(a: Spans, b: Spans) -> f64 {
    let (mut a, mut b) = (a, b);
    let ua = merge_intervals(&mut a);
    let ub = merge_intervals(&mut b);
    let (mut i, mut j, mut total) = (0, 0, 0.0);
    while i < ua.len() && j < ub.len() {
        let lo = ua[i].0.max(ub[j].0);
        let hi = ua[i].1.min(ub[j].1);
        if hi > lo {
            total += hi - lo;
        }
        if ua[i].1 < ub[j].1 {
            i += 1;
        } else {
            j += 1;
        }
    }
    total
}

pub const DEFAULT_LEAF_SIZE: usize = 8;
/// Smallest default edge of the nodes stage 1 walks.
pub const DEFAULT_LIST_LEAF: usize = 16;
/// Most list nodes per axis by default: stage 1's cost grows as the cube of the nodes per axis
/// (corner rays as their square, through Proposition 1's k, and the cells each walks), stage 2's
/// loosely with the node size.
pub const MAX_LIST_NODES_PER_AXIS: usize = 32;

/// The default list-node edge for a volume: [`DEFAULT_LIST_LEAF`], doubled until at most
/// [`MAX_LIST_NODES_PER_AXIS`] nodes span its longest axis. Measured at 512² (foot analogue,
/// 2 threads, medians of 12 views): 512³ 19.2 ms a frame with 16³ nodes against 23.0 with 32³;
/// 1024³ 36.2 ms with 16³ (stage 1 28.4 ms, above stage 2's 15.2) against 27.9 with 32³
/// (stage 1 6.5 ms); with the opaque foot function 212.8 against 205.5 ms.
pub fn default_list_leaf(dims: [usize; 3]) -> usize {
    let longest = dims.iter().copied().max().unwrap_or(1);
    let mut side = DEFAULT_LIST_LEAF;
    while longest.div_ceil(side) > MAX_LIST_NODES_PER_AXIS {
        side *= 2;
    }
    side
}
/// Largest approximation k tried (Proposition 1 picks the largest that holds for the camera).
/// 16 (one corner ray per tile corner) where the camera allows it cuts stage 1 to a third
/// (aneurism 512²: 3.9 → 1.3 ms, foot 3.1 → 1.0 ms) for a wider margin that refining skips.
pub const MAX_K: usize = TILE;

/// Sample indices any ray of the frame can have inside the volume's sample domain.
fn sample_window(
    rays: &crate::camera::RayGen,
    wfv: &WorldFromVoxel,
    dims: [usize; 3],
    step: f64,
) -> [u32; 2] {
    use crate::camera::{dot, norm, sub};
    let mut lo = f64::INFINITY;
    let mut hi: f64 = 0.0;
    for c in 0..8 {
        let v = [0, 1, 2].map(|a| {
            if c >> a & 1 == 0 {
                0.0
            } else {
                (dims[a] - 1) as f64
            }
        });
        let w = sub(wfv.point(v), rays.eye);
        let t = if rays.orthographic {
            dot(w, rays.forward)
        } else {
            norm(w)
        };
        lo = lo.min(t);
        hi = hi.max(t);
    }
    // Perspective rays may start inside the volume: the nearest point can be closer than any corner.
    let lo = if rays.orthographic { lo.max(0.0) } else { 0.0 };
    [
        (lo / step).floor() as u32,
        ((hi / step).ceil() + 1.0).min(u32::MAX as f64 - 1.0) as u32,
    ]
}

/// Pushes `work` to `out` if its bricks fit in a pool of `slots`, else its pieces (the tile
/// halved at powers of two along each axis, recursively; [`TileWork::piece`]) whose bricks
/// (`bricks_of`) fit, in pixel order. A single pixel whose ray needs more bricks than the pool
/// holds is an error naming the budget it needs.
fn split_to_fit(
    work: TileWork,
    (slots, brick_bytes): (usize, usize),
    bricks_of: &dyn Fn(&TileWork) -> Vec<u32>,
    out: &mut Vec<TileWork>,
) -> Result<(), RenderError> {
    if work.bricks.len() <= slots {
        out.push(work);
        return Ok(());
    }
    if work.width == 1 && work.height == 1 {
        return Err(RenderError::InvalidArgument(format!(
            "one pixel's ray needs {} bricks (those it passes and their neighbours within a \
             voxel) but the memory budget holds {slots}; give it at least {} bytes",
            work.bricks.len(),
            work.bricks.len() * brick_bytes
        )));
    }
    let half = |n: usize| if n > 1 { n.next_power_of_two() / 2 } else { n };
    let (hw, hh) = (half(work.width), half(work.height));
    for (dy, h) in [(0, hh), (hh, work.height - hh)] {
        for (dx, w) in [(0, hw), (hw, work.width - hw)] {
            if w == 0 || h == 0 {
                continue;
            }
            let Some(mut piece) = work.piece(dx, dy, w, h) else {
                return Err(RenderError::InvalidData(format!(
                    "internal error: tile piece ({dx}, {dy}) {w}x{h} does not fit its cells"
                )));
            };
            piece.bricks = bricks_of(&piece);
            split_to_fit(piece, (slots, brick_bytes), bricks_of, out)?;
        }
    }
    Ok(())
}

/// The most stage-2 workers a frame may ask for (each is a thread started for the frame).
pub const MAX_THREADS: usize = 256;

/// Stage 1 and stage 2 on the same `threads` threads, for in-memory volumes: every thread
/// claims the next tile number and, when that tile is not produced yet and no other thread is
/// producing, produces tiles up to it itself (pushing each as it is done, so threads waiting
/// on earlier tiles start at once), then samples it. No thread idles while there is stage-1
/// work, and none competes for a core with a separate stage-1 thread: on 2 cores a third,
/// producing thread made every frame pay for its walks as preemption of a worker, and workers
/// waited on it across empty regions, where tiles cost stage 2 nothing (fuel 512² frames
/// 6.6 → 5.7–6.0 ms; docs/design/volume-rendering.md). Returns stage 1's busy spans and its
/// traced rays; `done` receives each thread's state.
fn cooperative<'a, P, D>(
    start: Instant,
    threads: usize,
    queue: &TileQueue,
    tiles: &[(usize, usize)],
    stage1: &mut Stage1<'a>,
    process: &P,
    done: D,
) -> (Spans, u64)
where
    P: Fn(&mut WorkerState, TileWork) + Sync,
    D: Fn(WorkerState) + Sync,
{
    struct Producer<'s, 'a> {
        stage1: &'s mut Stage1<'a>,
        next: usize,
        spans: Spans,
        traced: u64,
    }
    let producer = Mutex::new(Producer {
        stage1,
        next: 0,
        spans: Vec::new(),
        traced: 0,
    });
    let run = || {
        let mut st = WorkerState::new();
        while let Some(i) = queue.claim() {
            let mut round = 0;
            let work = loop {
                if let Some(w) = queue.try_take(i) {
                    break Some(w);
                }
                if queue.is_closed() {
                    // Closed only once every tile is produced: this one came in after the
                    // first look.
                    break queue.try_take(i);
                }
                let mut p = match producer.try_lock() {
                    Ok(p) => p,
                    Err(TryLockError::WouldBlock) => {
                        crate::tile_queue::pause_for_worker(&mut round);
                        continue;
                    }
                    // A producer panicked: no more tiles will come; stop instead of waiting.
                    Err(TryLockError::Poisoned(_)) => break None,
                };
                {
                    let p = &mut *p;
                    while p.next <= i {
                        let j = p.next;
                        let t0 = start.elapsed().as_secs_f64();
                        let (x0, y0) = tiles[j];
                        let work = p.stage1.tile(j, x0, y0);
                        p.traced += u64::from(work.traced_rays);
                        p.spans.push((t0, start.elapsed().as_secs_f64()));
                        queue.push(j, work);
                        p.next += 1;
                    }
                    if p.next == tiles.len() {
                        queue.close();
                    }
                }
            };
            match work {
                Some(w) => process(&mut st, w),
                None => break,
            }
        }
        done(st);
    };
    std::thread::scope(|s| {
        for _ in 1..threads {
            s.spawn(run);
        }
        run();
    });
    let p = producer.into_inner().unwrap_or_else(|e| e.into_inner());
    (p.spans, p.traced)
}

impl Renderer {
    pub fn new(
        volume: Volume,
        world_from_voxel: WorldFromVoxel,
        leaf_size: usize,
    ) -> Result<Self, RenderError> {
        if !leaf_size.is_power_of_two() || !(2..=64).contains(&leaf_size) {
            return Err(RenderError::InvalidArgument(format!(
                "leaf size must be a power of two in [2, 64], got {leaf_size}"
            )));
        }
        let tree = MinMaxTree::build(&volume, leaf_size);
        Ok(Self {
            volume,
            paged: None,
            world_from_voxel,
            tree,
            prepared: Mutex::new(None),
            tile_order: Mutex::new(None),
            frames: AtomicU64::new(0),
            paged_frame: Mutex::new(()),
        })
    }

    /// A renderer over bricks loaded on demand (see [`crate::paged_volume`]); building the
    /// min/max tree streams the volume once.
    pub fn new_paged(
        paged: PagedVolume,
        world_from_voxel: WorldFromVoxel,
        leaf_size: usize,
    ) -> Result<Self, RenderError> {
        if !leaf_size.is_power_of_two() || !(2..=crate::paged_volume::BRICK).contains(&leaf_size) {
            return Err(RenderError::InvalidArgument(format!(
                "leaf size must be a power of two in [2, {}] for paged volumes, got {leaf_size}",
                crate::paged_volume::BRICK
            )));
        }
        let tree = paged.build_tree(leaf_size)?;
        let volume = Volume::placeholder(paged.dims, paged.kind == SampleKind::U16, paged.absent);
        Ok(Self {
            volume,
            paged: Some(paged),
            world_from_voxel,
            tree,
            prepared: Mutex::new(None),
            tile_order: Mutex::new(None),
            frames: AtomicU64::new(0),
            paged_frame: Mutex::new(()),
        })
    }

    /// The table, classification and leaf grid for this transfer function, sample distance and
    /// list level: the last frame's when they match, else built now (and kept for the next).
    fn prepare(
        &self,
        tf: &TransferFunction,
        step: f64,
        list_level: usize,
        exact: bool,
    ) -> Result<Arc<Prepared>, RenderError> {
        let hit = |p: &Prepared| {
            p.step_bits == step.to_bits()
                && p.list_level == list_level
                && p.exact == exact
                && p.tf == *tf
        };
        if let Some(p) = self.prepared.lock().ok().and_then(|g| g.clone()) {
            if hit(&p) {
                return Ok(p);
            }
        }
        let table = Table::build_over(tf, self.table_domain(), |s| self.value_of_sample(s), step)?;
        let occupancy = self.tree.classify(&table);
        let mut grid = LeafGrid::new(&self.tree, &occupancy, list_level);
        grid.exact = exact;
        let p = Arc::new(Prepared {
            tf: tf.clone(),
            step_bits: step.to_bits(),
            list_level,
            exact,
            table,
            occupancy,
            grid,
            needed_bricks: Default::default(),
        });
        if let Ok(mut g) = self.prepared.lock() {
            *g = Some(Arc::clone(&p));
        }
        Ok(p)
    }

    fn tile_order(&self, width: usize, height: usize) -> Arc<TileOrder> {
        if let Some(t) = self.tile_order.lock().ok().and_then(|g| g.clone()) {
            if t.width == width && t.height == height {
                return t;
            }
        }
        let tiles = tiles_in_z_order(width, height);
        let t = Arc::new(TileOrder {
            width,
            height,
            reversed: tiles.iter().rev().copied().collect(),
            tiles,
        });
        if let Ok(mut g) = self.tile_order.lock() {
            *g = Some(Arc::clone(&t));
        }
        t
    }

    /// The samples the transfer-function table spans: `u8` values all of 0..=255; 16-bit codes
    /// only those the volume holds (its min/max tree's root), so that data of a narrow range
    /// keeps its detail (uint16 labels 0..300 over all 65,536 codes would get one table entry
    /// per 16 labels).
    fn table_domain(&self) -> (f64, f64) {
        let max = self.sample_max();
        if max <= 255.0 {
            return (0.0, max);
        }
        match self.tree.ranges.last().and_then(|r| r.first()) {
            Some(&(lo, hi)) if lo < hi => (f64::from(lo), f64::from(hi)),
            // One value (or none: every sample absent): any domain holding it.
            Some(&(lo, hi)) if lo == hi => (f64::from(lo), f64::from(lo) + 1.0),
            _ => (0.0, max),
        }
    }

    fn sample_max(&self) -> f64 {
        match &self.paged {
            Some(p) => p.sample_max(),
            None => self.volume.sample_max(),
        }
    }

    fn value_of_sample(&self, s: f64) -> f64 {
        match &self.paged {
            Some(p) => p.value_of_sample(s),
            None => self.volume.value_of_sample(s),
        }
    }

    pub fn render(
        &self,
        camera: &Camera,
        tf: &TransferFunction,
        opts: &RenderOptions,
    ) -> Result<(Image, FrameStats), RenderError> {
        let start = Instant::now();
        if opts.width > MAX_IMAGE_EDGE || opts.height > MAX_IMAGE_EDGE {
            return Err(RenderError::InvalidArgument(format!(
                "image size {}x{} exceeds the limit of {MAX_IMAGE_EDGE} pixels per edge",
                opts.width, opts.height
            )));
        }
        if opts.threads > MAX_THREADS {
            return Err(RenderError::InvalidArgument(format!(
                "threads must be at most {MAX_THREADS}, got {}",
                opts.threads
            )));
        }
        if !(opts.sampling_rate > 0.0 && opts.sampling_rate <= 64.0) {
            return Err(RenderError::InvalidArgument(format!(
                "sampling rate must be in (0, 64], got {}",
                opts.sampling_rate
            )));
        }
        if !(opts.early_termination > 0.0 && opts.early_termination <= 1.0) {
            return Err(RenderError::InvalidArgument(format!(
                "early-termination opacity must be in (0, 1], got {}",
                opts.early_termination
            )));
        }
        if opts.background.iter().any(|c| !(0.0..=1.0).contains(c)) {
            return Err(RenderError::InvalidArgument(format!(
                "background must be (r, g, b, a) in [0, 1], got {:?}",
                opts.background
            )));
        }
        let rays = camera.ray_gen(opts.width, opts.height)?;
        // Paged frames of this renderer one at a time (see `paged_frame`).
        let _paged_frame = self
            .paged
            .is_some()
            .then(|| self.paged_frame.lock().unwrap_or_else(|e| e.into_inner()));
        let kernel = opts.kernel.unwrap_or_else(KernelKind::detect);
        if !kernel.available() {
            return Err(RenderError::InvalidArgument(format!(
                "the {} kernel does not run on this CPU",
                kernel.name()
            )));
        }
        let wfv = self.world_from_voxel;
        let step = wfv.min_spacing() / opts.sampling_rate;
        let volume = &self.volume;
        // Stage 1 walks nodes of `list_leaf` cells (cheap, coarse lists); stage 2 skips at the
        // tree's leaves. The paper's hash tables name the walked subvolumes, so they keep the
        // lists at the leaves.
        let list_level = if opts.refining == Refining::Hash {
            0
        } else {
            let want = opts
                .list_leaf
                .unwrap_or_else(|| default_list_leaf(self.tree.volume_dims))
                .max(self.tree.leaf_size);
            ((want / self.tree.leaf_size).ilog2() as usize).min(self.tree.num_levels() - 1)
        };
        let list_side = self.tree.leaf_size << list_level;
        let mode = if !opts.accel {
            ListMode::Whole
        } else if opts.approximation {
            let k = match opts.k {
                Some(k) => {
                    if !k.is_power_of_two() || k > TILE {
                        return Err(RenderError::InvalidArgument(format!(
                            "approximation k must be a power of two ≤ {TILE}, got {k}"
                        )));
                    }
                    k
                }
                None => choose_k(&rays, &wfv, volume.dims, list_side, MAX_K).unwrap_or_default(),
            };
            let margin = approximation_margin(&rays, &wfv, volume.dims, k.max(1));
            if k == 0 {
                ListMode::PerPixel
            } else if margin >= list_side as f64 {
                return Err(RenderError::InvalidArgument(format!(
                    "approximation k={k}: corner rays drift {margin:.1} voxels apart inside the volume, \
                     more than a list leaf ({list_side}); use a smaller k"
                )));
            } else {
                ListMode::Approximate { k }
            }
        } else {
            ListMode::PerPixel
        };
        let threads = opts.threads.max(1);
        let prepared = self.prepare(tf, step, list_level, opts.exact_lists)?;
        let (table, occupancy, grid) = (&prepared.table, &prepared.occupancy, &prepared.grid);
        let approximate = matches!(mode, ListMode::Approximate { .. });
        let ctx = KernelCtx {
            paged: self.paged.as_ref(),
            leaf_bitmap: (approximate && opts.refining == Refining::Bitmap)
                .then_some(grid.bitmap.as_slice()),
            volume,
            table,
            rays,
            world_from_voxel: wfv,
            step,
            termination: if opts.accel {
                opts.early_termination
            } else {
                f32::INFINITY
            },
            leaf_shift: self.tree.leaf_size.trailing_zeros(),
            leaf_dims: self.tree.level_dims[0].map(|d| d as u32),
            shading: opts.shading,
        };
        let tile_order = self.tile_order(opts.width, opts.height);
        let frame_number = self.frames.fetch_add(1, Ordering::Relaxed);
        let tiles = if self.paged.is_some() && frame_number % 2 == 1 {
            &tile_order.reversed
        } else {
            &tile_order.tiles
        };
        let mut stats = FrameStats {
            num_tiles: tiles.len(),
            threads,
            kernel: kernel.name().into(),
            mode: match mode {
                ListMode::Whole => "reference".into(),
                ListMode::PerPixel => "per-pixel".into(),
                ListMode::Approximate { .. } => match opts.refining {
                    Refining::Hash => "approximation+refining(hash)",
                    Refining::Bitmap => "approximation+refining(bitmap)",
                    Refining::Off => "approximation",
                }
                .into(),
            },
            k: match mode {
                ListMode::Approximate { k } => k,
                ListMode::PerPixel => 1,
                ListMode::Whole => TILE,
            },
            list_leaf: list_side,
            num_nonempty_leaves: occupancy.num_nonempty_leaves,
            num_leaves: occupancy.levels[0].len(),
            step_world: step,
            ..Default::default()
        };
        let use_hash =
            opts.refining == Refining::Hash && matches!(mode, ListMode::Approximate { .. });
        let mut stage1 = Stage1::new(&self.tree, grid, rays, wfv, step, mode, use_hash);
        if let Some(g) = opts.merge_gap {
            stage1.merge_gap = g;
        }
        stats.margin_voxels = if matches!(mode, ListMode::Approximate { .. }) {
            stage1.margin_voxels
        } else {
            0.0
        };
        let npix = opts.width * opts.height;
        let mut image = vec![[0f32; 4]; if opts.rgba8 { 0 } else { npix }];
        let mut image8 = vec![0u8; if opts.rgba8 { 4 * npix } else { 0 }];
        let setup = start.elapsed().as_secs_f64();
        stats.setup_secs = setup;

        let queue = TileQueue::new(tiles.len(), opts.queue_tiles);
        let image_slot = Mutex::new((&mut image, &mut image8));
        let worker_results: Mutex<Vec<(Spans, TileCounters, f64)>> = Mutex::new(Vec::new());
        let mut stage1_spans: Spans = Vec::new();
        let mut stage1_error: Option<RenderError> = None;
        let window_k = sample_window(&rays, &wfv, self.volume.dims, step);
        let pool_before = self.paged.as_ref().map(|p| p.stats());
        let mut traced = 0u64;
        let background = Background::new(opts.background);
        // A pixel no sample reached, finished as every pixel is (so it is the same bits).
        let (empty_px, empty_bytes) = {
            let (mut px, mut bytes) = ([[0f32; 4]], [[0u8; 4]]);
            background.finish_tile(&mut px, Some(&mut bytes));
            (px[0], bytes[0])
        };
        // One tile through stage 2: render, release its bricks, copy it into the image.
        let process = |st: &mut WorkerState, work: TileWork| {
            let t0 = start.elapsed().as_secs_f64();
            st.first = st.first.min(t0);
            let pixels = work.width * work.height;
            let empty = work.ranges.is_empty();
            if empty {
                // Stage 1 found no range on any ray of the tile: every pixel is the background
                // (no ray needs setting up, no pixel finishing: on a sparse frame, fuel 256³
                // at 512², finishing empty tiles pixel by pixel took 8 % of the CPU).
                st.counters.rays += pixels as u64;
                st.buf[..pixels].fill(empty_px);
                if opts.rgba8 {
                    st.bytes[..pixels].fill(empty_bytes);
                }
            } else {
                let c = render_tile(kernel, &ctx, &work, &mut st.buf);
                st.counters.samples += c.samples;
                st.counters.skipped_samples += c.skipped_samples;
                st.counters.rays += c.rays;
                st.counters.terminated_rays += c.terminated_rays;
            }
            if let Some(pv) = &self.paged {
                pv.release(&work.bricks);
            }
            // Composite over the background, un-premultiply and convert here, in parallel,
            // while the tile is in cache.
            if !empty {
                background.finish_tile(
                    &mut st.buf[..pixels],
                    opts.rgba8.then_some(&mut st.bytes[..pixels]),
                );
            }
            let tile = &st.buf[..pixels];
            if let Ok(mut img) = image_slot.lock() {
                let (img, img8) = &mut *img;
                for y in 0..work.height {
                    let row = (work.y0 + y) * opts.width + work.x0;
                    let src = y * work.width..(y + 1) * work.width;
                    if opts.rgba8 {
                        img8[4 * row..4 * (row + work.width)]
                            .copy_from_slice(st.bytes[src].as_flattened());
                    } else {
                        img[row..row + work.width].copy_from_slice(&tile[src]);
                    }
                }
            }
            st.spans.push((t0, start.elapsed().as_secs_f64()));
        };
        // Paged volumes: stage 1 has its own thread beside `threads` workers, so that it reads
        // (prefetches) the bricks of tiles ahead while the workers sample; with one thread the
        // stages alternate on it. In memory the workers do stage 1 themselves (`cooperative`).
        let inline = threads == 1;
        let mut inline_state = WorkerState::new();
        if let Some(pv) = &self.paged {
            // With exact refining stage 2 samples only inside non-empty leaves, so a tile needs
            // only the bricks of its frustum that hold some (1024³ foot analogue, 512², a 256 MiB
            // pool: 8,180 bricks read a frame → none, all needed ones stay resident; 788 → 46 ms).
            // (One pass over the leaves per transfer function, kept with the classification.)
            let needed = ctx.leaf_bitmap.is_some().then(|| {
                let shaded = opts.shading.is_some();
                prepared.needed_bricks[usize::from(shaded)].get_or_init(|| {
                    pv.bricks_for_leaves(
                        self.tree.leaf_size,
                        self.tree.level_dims[0],
                        &occupancy.levels[0],
                        shaded,
                    )
                })
            });
            // The bricks a tile's (or a piece's) lists need.
            let bricks_of = |work: &TileWork| {
                let mut bricks = bricks_for_tile(pv, &rays, &wfv, step, work, window_k);
                if let Some(needed) = &needed {
                    bricks.retain(|&b| needed[b as usize]);
                }
                bricks
            };
            // One tile's stage 1: its lists, then the bricks they need.
            let mut make_work = |i: usize, (x0, y0): (usize, usize)| {
                let mut work = stage1.tile(i, x0, y0);
                traced += u64::from(work.traced_rays);
                work.bricks = bricks_of(&work);
                work
            };
            // A pool smaller than the volume evicts: plan the frame first (every tile's lists
            // and bricks, a few ms against the frame's reads), so that eviction knows which
            // brick is needed again furthest ahead (Belady) instead of guessing by recency.
            // A tile whose bricks do not fit the pool (a small image of a large volume: each
            // tile sees much of it) is split into pieces that do; the queue holds work units.
            let mut planned = Vec::new().into_iter();
            let mut units = tiles.len();
            if pv.slots < pv.num_bricks() {
                let mut works: Vec<TileWork> = Vec::with_capacity(tiles.len());
                for (i, &tile) in tiles.iter().enumerate() {
                    let t0 = start.elapsed().as_secs_f64();
                    let work = make_work(i, tile);
                    let pool = (pv.slots, BRICK_SAMPLES * pv.kind.bytes());
                    split_to_fit(work, pool, &bricks_of, &mut works)?;
                    stage1_spans.push((t0, start.elapsed().as_secs_f64()));
                }
                pv.plan_frame(works.iter().map(|w| w.bricks.as_slice()));
                units = works.len();
                planned = works.into_iter();
            }
            let queue = TileQueue::new(units, opts.queue_tiles);
            std::thread::scope(|s| {
                for _ in 0..if inline { 0 } else { threads } {
                    s.spawn(|| {
                        let mut st = WorkerState::new();
                        while let Some(work) = queue.pop() {
                            process(&mut st, work);
                        }
                        if let Ok(mut r) = worker_results.lock() {
                            r.push((st.spans, st.counters, st.first));
                        }
                    });
                }
                for i in 0..units {
                    queue.wait_for_room(i);
                    let t0 = start.elapsed().as_secs_f64();
                    // Planned frames hand out their units; others make each tile here.
                    let work = match (planned.next(), tiles.get(i)) {
                        (Some(w), _) => w,
                        (None, Some(&tile)) => make_work(i, tile),
                        (None, None) => break,
                    };
                    if let Err(e) = pv.acquire(&work.bricks) {
                        stage1_error = Some(e);
                        break;
                    }
                    stage1_spans.push((t0, start.elapsed().as_secs_f64()));
                    queue.push(i, work);
                    if inline {
                        if let Some(w) = queue.pop() {
                            process(&mut inline_state, w);
                        }
                    }
                }
                queue.close();
            });
            pv.end_plan();
        } else {
            let (spans, n) =
                cooperative(start, threads, &queue, tiles, &mut stage1, &process, |st| {
                    if let Ok(mut r) = worker_results.lock() {
                        r.push((st.spans, st.counters, st.first));
                    }
                });
            stage1_spans = spans;
            traced = n;
        }
        if inline && self.paged.is_some() {
            if let Ok(mut r) = worker_results.lock() {
                r.push((
                    inline_state.spans,
                    inline_state.counters,
                    inline_state.first,
                ));
            }
        }
        let frame = start.elapsed().as_secs_f64();
        if let Some(e) = stage1_error {
            return Err(e);
        }
        if let (Some(pv), Some(before)) = (&self.paged, pool_before) {
            let missing = pv.take_missing();
            if missing > 0 {
                return Err(RenderError::InvalidData(format!(
                    "internal error: {missing} samples fell outside their tile's resident bricks"
                )));
            }
            let after = pv.stats();
            stats.bricks_loaded = after.bricks_loaded - before.bricks_loaded;
            stats.bytes_loaded = after.bytes_loaded - before.bytes_loaded;
            stats.store_bytes_read = after.source_bytes_read - before.source_bytes_read;
            stats.load_secs = after.load_secs - before.load_secs;
            stats.evictions = after.evictions - before.evictions;
        }
        let results = worker_results.into_inner().unwrap_or_default();
        let mut all_worker_spans: Spans = Vec::new();
        let mut busy_sum = 0.0;
        let mut first = f64::INFINITY;
        for (spans, c, f) in results {
            let busy = union_length(spans.clone());
            busy_sum += busy;
            stats.stage2_max_busy_secs = stats.stage2_max_busy_secs.max(busy);
            all_worker_spans.extend(spans);
            stats.num_samples += c.samples;
            stats.num_skipped_samples += c.skipped_samples;
            stats.num_rays += c.rays;
            stats.num_terminated_rays += c.terminated_rays;
            first = first.min(f);
        }
        stats.num_traced_rays = traced;
        stats.frame_secs = frame;
        stats.stage1_busy_secs = union_length(stage1_spans.clone());
        stats.stage2_busy_secs = busy_sum / threads as f64;
        stats.overlap_secs = overlap_length(stage1_spans, all_worker_spans);
        stats.first_tile_secs = if first.is_finite() { first } else { frame };

        Ok((
            Image {
                width: opts.width,
                height: opts.height,
                rgba: image,
                rgba8: image8,
            },
            stats,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Projection;
    use crate::volume::Samples;

    #[test]
    fn list_nodes_coarsen_with_the_volume() {
        assert_eq!(default_list_leaf([64, 64, 64]), 16);
        assert_eq!(default_list_leaf([512, 300, 200]), 16);
        assert_eq!(default_list_leaf([1024, 1024, 1024]), 32);
        assert_eq!(default_list_leaf([100, 1025, 100]), 64);
        assert_eq!(default_list_leaf([4096, 2048, 2048]), 128);
    }

    /// A few blobs in empty space: lots of skippable leaves, sharp and soft edges.
    pub(crate) fn blobs(n: usize) -> Volume {
        let mut d = Vec::with_capacity(n * n * n);
        let c = [
            (0.3, 0.4, 0.5, 0.18),
            (0.7, 0.6, 0.4, 0.12),
            (0.5, 0.75, 0.75, 0.08),
        ];
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    let p = [
                        x as f64 / (n - 1) as f64,
                        y as f64 / (n - 1) as f64,
                        z as f64 / (n - 1) as f64,
                    ];
                    let mut v: f64 = 0.0;
                    for &(cx, cy, cz, r) in &c {
                        let dd = ((p[0] - cx).powi(2) + (p[1] - cy).powi(2) + (p[2] - cz).powi(2))
                            .sqrt();
                        v = v.max(255.0 * (1.0 - dd / r).max(0.0));
                    }
                    d.push(v as u8);
                }
            }
        }
        Volume::from_slice(&d, [n, n, n], None).unwrap()
    }

    pub(crate) fn tf() -> TransferFunction {
        TransferFunction {
            opacity: vec![(0.0, 0.0), (40.0, 0.0), (120.0, 0.3), (200.0, 0.9)],
            color: vec![(0.0, [0.2, 0.4, 1.0]), (255.0, [1.0, 0.9, 0.3])],
            unit_distance: 1.0,
        }
    }

    /// Deterministic pseudo-random numbers in [0, 1).
    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    fn orbit(n: usize, az: f64, el: f64, zoom: f64, ortho: bool) -> Camera {
        Camera::orbit([n; 3], [1.0; 3], az, el, zoom, ortho)
    }

    fn max_diff(a: &Image, b: &Image) -> f32 {
        a.rgba
            .iter()
            .zip(&b.rgba)
            .flat_map(|(p, q)| (0..4).map(move |i| (p[i] - q[i]).abs()))
            .fold(0.0, f32::max)
    }

    #[test]
    fn byte_frames_round_the_float_frames() {
        let r = Renderer::new(blobs(33), WorldFromVoxel::identity(), 8).unwrap();
        let cam = orbit(33, 40.0, 25.0, 1.0, false);
        // 70 × 45: partial tiles on both edges.
        for background in [[0.0; 4], [0.1, 0.2, 0.3, 1.0]] {
            let opts = RenderOptions {
                width: 70,
                height: 45,
                threads: 2,
                background,
                ..Default::default()
            };
            let (f, _) = r.render(&cam, &tf(), &opts).unwrap();
            let (b, _) = r
                .render(
                    &cam,
                    &tf(),
                    &RenderOptions {
                        rgba8: true,
                        ..opts
                    },
                )
                .unwrap();
            assert!(b.rgba.is_empty() && f.rgba8.is_empty());
            assert_eq!(b.rgba8.len(), 4 * 70 * 45);
            assert_eq!(b.rgba8, f.to_rgba8());
            assert_eq!(b.to_rgba8(), b.rgba8);
            // Something translucent was drawn (an opaque background makes every alpha 255).
            let alphas: Vec<u8> = b.rgba8.chunks(4).map(|p| p[3]).collect();
            if background[3] == 0.0 {
                assert!(alphas.iter().any(|&a| a > 20 && a < 255));
            } else {
                assert!(alphas.iter().all(|&a| a == 255));
            }
        }
    }

    #[test]
    fn pixels_no_sample_reached_are_the_same_background_in_every_tile() {
        // Empty tiles are filled with one finished background pixel, other tiles' untouched
        // pixels are finished one by one: both must give the same bits, floats and bytes.
        let r = Renderer::new(blobs(33), WorldFromVoxel::identity(), 8).unwrap();
        let cam = orbit(33, 40.0, 25.0, 0.7, false);
        let opts = RenderOptions {
            width: 150,
            height: 110,
            threads: 2,
            ..Default::default()
        };
        let (clear, stats) = r.render(&cam, &tf(), &opts).unwrap();
        // Tiles with no range and tiles with some, to compare their untouched pixels.
        assert!(stats.num_tiles > 4);
        let untouched: Vec<usize> = (0..clear.rgba.len())
            .filter(|&i| clear.rgba[i][3] == 0.0)
            .collect();
        assert!(untouched.len() > 100 && untouched.len() < clear.rgba.len() - 100);
        let background = [0.1, 0.2, 0.3, 0.8];
        for rgba8 in [false, true] {
            let (f, _) = r
                .render(
                    &cam,
                    &tf(),
                    &RenderOptions {
                        background,
                        rgba8,
                        ..opts
                    },
                )
                .unwrap();
            let px = |i: usize| {
                if rgba8 {
                    f.rgba8[4 * i..4 * i + 4]
                        .iter()
                        .map(|&b| f32::from(b))
                        .collect::<Vec<_>>()
                } else {
                    f.rgba[i].to_vec()
                }
            };
            let first = px(untouched[0]);
            assert!(untouched.iter().all(|&i| px(i) == first), "rgba8 {rgba8}");
            assert!(first[3] > 0.0);
        }
    }

    #[test]
    fn a_changed_transfer_function_or_step_is_not_served_from_the_last_frame() {
        // The renderer keeps the last frame's table, classification and leaf grid; frames must
        // equal those of a fresh renderer whatever the order of transfer functions and rates.
        let vol = blobs(33);
        let r = Renderer::new(vol.clone(), WorldFromVoxel::identity(), 8).unwrap();
        let cam = orbit(33, 200.0, -30.0, 1.2, true);
        let tf_b = TransferFunction {
            opacity: vec![(0.0, 0.0), (150.0, 0.0), (255.0, 1.0)],
            ..tf()
        };
        for (tfx, rate) in [
            (tf(), 1.0),
            (tf_b.clone(), 1.0),
            (tf(), 1.0),
            (tf(), 2.0),
            (tf_b, 2.0),
        ] {
            let opts = RenderOptions {
                width: 40,
                height: 40,
                sampling_rate: rate,
                ..Default::default()
            };
            let fresh = Renderer::new(vol.clone(), WorldFromVoxel::identity(), 8).unwrap();
            let (a, sa) = r.render(&cam, &tfx, &opts).unwrap();
            let (b, sb) = fresh.render(&cam, &tfx, &opts).unwrap();
            assert_eq!(max_diff(&a, &b), 0.0);
            assert_eq!(sa.num_samples, sb.num_samples);
            assert_eq!(sa.num_nonempty_leaves, sb.num_nonempty_leaves);
        }
    }

    #[test]
    fn skipping_never_misses_a_contributing_sample() {
        // With early termination off, every accelerated mode must equal the reference exactly:
        // skipping may only drop samples whose opacity is zero.
        let vol = blobs(40);
        let r = Renderer::new(vol, WorldFromVoxel::identity(), 4).unwrap();
        let tf = tf();
        let mut seed = 7;
        for view in 0..24 {
            let az = 360.0 * lcg(&mut seed);
            let el = 180.0 * lcg(&mut seed) - 90.0;
            let zoom = 0.6 + 2.5 * lcg(&mut seed);
            let ortho = view % 3 == 0;
            let cam = orbit(40, az, el, zoom, ortho);
            let base = RenderOptions {
                width: 67,
                height: 45,
                threads: 2,
                ..Default::default()
            };
            let (reference, ref_stats) = r
                .render(
                    &cam,
                    &tf,
                    &RenderOptions {
                        accel: false,
                        ..base.clone()
                    },
                )
                .unwrap();
            for (approximation, refining, k, list_leaf) in [
                (true, Refining::Bitmap, None, None),
                (true, Refining::Off, None, Some(4)),
                (true, Refining::Bitmap, None, Some(4)),
                (true, Refining::Off, None, Some(8)),
                (true, Refining::Hash, None, None),
                (true, Refining::Off, None, None),
                (true, Refining::Hash, Some(2), None),
                (false, Refining::Off, None, None),
            ] {
                let opts = RenderOptions {
                    approximation,
                    refining,
                    k,
                    list_leaf,
                    early_termination: 1.0,
                    ..base.clone()
                };
                let (img, stats) = r.render(&cam, &tf, &opts).unwrap();
                assert_eq!(max_diff(&img, &reference), 0.0, "view {view} az {az:.1} el {el:.1} zoom {zoom:.2} ortho {ortho} {opts:?} {stats:?}");
                // Coarse lists without refining may cover this small volume entirely.
                let coarse_only = refining == Refining::Off && list_leaf.is_none();
                assert!(stats.num_samples > 0, "{stats:?}");
                assert!(
                    coarse_only || stats.num_samples < ref_stats.num_samples,
                    "{stats:?}"
                );
            }
        }
    }

    #[test]
    fn early_termination_changes_little_and_saves_samples() {
        let r = Renderer::new(blobs(40), WorldFromVoxel::identity(), 8).unwrap();
        let tf = TransferFunction {
            opacity: vec![(0.0, 0.0), (40.0, 0.0), (60.0, 1.0)],
            ..tf()
        };
        let cam = orbit(40, 30.0, 20.0, 1.5, false);
        let base = RenderOptions {
            width: 48,
            height: 48,
            ..Default::default()
        };
        let (a, sa) = r
            .render(
                &cam,
                &tf,
                &RenderOptions {
                    early_termination: 1.0,
                    ..base.clone()
                },
            )
            .unwrap();
        let (b, sb) = r.render(&cam, &tf, &base).unwrap();
        assert!(max_diff(&a, &b) <= 0.011);
        assert!(sb.num_samples < sa.num_samples && sb.num_terminated_rays > 0);
    }

    #[test]
    fn constant_box_matches_the_analytic_opacity() {
        // Orthographic rays along +y through a constant slab of length L: a = 1 - (1 - a0)^L.
        let n = 33;
        let d = vec![100u8; n * n * n];
        let r = Renderer::new(
            Volume::from_slice(&d, [n, n, n], None).unwrap(),
            WorldFromVoxel::new([1.0, 0.5, 1.0], [0.0; 3]).unwrap(),
            8,
        )
        .unwrap();
        let a0 = 0.05;
        let tf = TransferFunction {
            opacity: vec![(0.0, a0)],
            color: vec![(0.0, [1.0, 0.5, 0.25])],
            unit_distance: 1.0,
        };
        let cam = Camera {
            eye: [16.0, -50.0, 16.0],
            target: [16.0, 8.0, 16.0],
            up: [0.0, 0.0, 1.0],
            projection: Projection::Orthographic { height: 8.0 },
        };
        for rate in [1.0, 4.0] {
            let opts = RenderOptions {
                width: 8,
                height: 8,
                accel: false,
                sampling_rate: rate,
                ..Default::default()
            };
            let (img, stats) = r.render(&cam, &tf, &opts).unwrap();
            // y extent is 32 voxels × 0.5 = 16 world units; samples cover it with spacing step.
            let length = 16.0;
            let expected = 1.0 - (1.0f64 - a0).powf(length + stats.step_world);
            for p in &img.rgba {
                assert!(
                    (p[3] as f64 - expected).abs() < 2e-4,
                    "rate {rate}: {} vs {expected}",
                    p[3]
                );
                assert!((p[0] - 1.0).abs() < 1e-5 && (p[1] - 0.5).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn degenerate_and_inside_views_render() {
        let r = Renderer::new(blobs(24), WorldFromVoxel::identity(), 4).unwrap();
        let tf = tf();
        // Straight down an axis, from inside the volume, side-on.
        for cam in crate::camera::special_cameras() {
            let base = RenderOptions {
                width: 32,
                height: 32,
                early_termination: 1.0,
                ..Default::default()
            };
            let reference = r
                .render(
                    &cam,
                    &tf,
                    &RenderOptions {
                        accel: false,
                        ..base.clone()
                    },
                )
                .unwrap()
                .0;
            let (img, _) = r.render(&cam, &tf, &base).unwrap();
            assert_eq!(max_diff(&img, &reference), 0.0);
            assert!(img.rgba.iter().any(|p| p[3] > 0.05));
        }
    }

    #[test]
    fn bad_options_are_errors() {
        let r = Renderer::new(blobs(8), WorldFromVoxel::identity(), 4).unwrap();
        let cam = orbit(8, 0.0, 0.0, 1.0, false);
        let tf = tf();
        for (opts, what) in [
            (
                RenderOptions {
                    width: 20000,
                    ..Default::default()
                },
                "limit",
            ),
            (
                RenderOptions {
                    sampling_rate: 0.0,
                    ..Default::default()
                },
                "sampling rate",
            ),
            (
                RenderOptions {
                    k: Some(3),
                    ..Default::default()
                },
                "power of two",
            ),
            (
                RenderOptions {
                    background: [2.0, 0.0, 0.0, 1.0],
                    ..Default::default()
                },
                "background",
            ),
        ] {
            let e = r.render(&cam, &tf, &opts).unwrap_err().to_string();
            assert!(e.contains(what), "{e}");
        }
        let transparent = TransferFunction {
            opacity: vec![(0.0, 0.0)],
            ..tf
        };
        let (img, stats) = r
            .render(
                &cam,
                &transparent,
                &RenderOptions {
                    width: 16,
                    height: 16,
                    ..Default::default()
                },
            )
            .unwrap();
        assert!(img.rgba.iter().all(|p| p[3] == 0.0) && stats.num_samples == 0);
    }

    #[test]
    fn paged_volumes_render_like_dense_ones_with_a_small_pool() {
        use crate::paged_volume::{ArrayBricks, PagedVolume, SampleKind, BRICK_SAMPLES};
        let n = 70;
        let dense = blobs(n);
        assert!(matches!(dense.samples, Samples::U8(_)));
        // The dense volume is brick-major; the brick source reads x-fastest bytes.
        let bytes: Vec<u8> = (0..n * n * n)
            .map(|i| dense.get(i % n, (i / n) % n, i / (n * n)) as u8)
            .collect();
        let dense_r = Renderer::new(dense.clone(), WorldFromVoxel::identity(), 8).unwrap();
        let src = ArrayBricks {
            dims: [n, n, n],
            kind: SampleKind::U8,
            bytes,
            value_map: (0.0, 1.0),
        };
        // 24 bricks of the 27: frames evict and reload.
        let pv = PagedVolume::new(Box::new(src), 24 * BRICK_SAMPLES).unwrap();
        let paged_r = Renderer::new_paged(pv, WorldFromVoxel::identity(), 8).unwrap();
        assert_eq!(paged_r.tree.ranges[0], dense_r.tree.ranges[0]);
        let tf = tf();
        let mut seed = 99;
        let (mut loaded, mut evicted) = (0, 0);
        for view in 0..8 {
            let cam = orbit(
                n,
                360.0 * lcg(&mut seed),
                160.0 * lcg(&mut seed) - 80.0,
                0.8 + 2.0 * lcg(&mut seed),
                view % 3 == 0,
            );
            let kernels = [KernelKind::Scalar, KernelKind::Avx2, KernelKind::Avx512];
            for (accel, kernel) in [true, false]
                .into_iter()
                .flat_map(|a| kernels.map(|k| (a, k)))
                .filter(|(_, k)| k.available())
            {
                let opts = RenderOptions {
                    width: 160,
                    height: 130,
                    threads: 2,
                    accel,
                    kernel: Some(kernel),
                    queue_tiles: 2,
                    // Shading reads samples one voxel either side, across brick faces.
                    shading: (view % 2 == 1).then(Shading::default),
                    ..Default::default()
                };
                // The same kernel on both: the paged read path gives the same corners, so the
                // images are bit-identical.
                let (a, sa) = dense_r.render(&cam, &tf, &opts).unwrap();
                let (b, st) = paged_r.render(&cam, &tf, &opts).unwrap();
                let what = format!("view {view} accel {accel} {}", kernel.name());
                assert_eq!(max_diff(&a, &b), 0.0, "{what}");
                assert_eq!(sa.num_samples, st.num_samples, "{what}");
                assert_eq!(st.kernel, kernel.name(), "{what}");
                loaded += st.bricks_loaded;
                evicted += st.evictions;
            }
        }
        // The pool holds 24 of 27 bricks: frames load and evict.
        assert!(
            loaded > 27 && evicted > 0,
            "{loaded} loaded, {evicted} evicted"
        );
        // The same view again and again: every other frame runs its tiles in the reverse order
        // and starts on the bricks the last one ended with, so frames reload 5–8 bricks (with
        // one order LRU evicts each brick just before it is needed: 18, all the view needs).
        let cam = orbit(n, 30.0, 20.0, 1.0, false);
        let opts = RenderOptions {
            width: 160,
            height: 130,
            threads: 1,
            ..Default::default()
        };
        let loads: Vec<u64> = (0..4)
            .map(|_| paged_r.render(&cam, &tf, &opts).unwrap().1.bricks_loaded)
            .collect();
        assert!(
            loads[1..].iter().all(|&l| l <= 10),
            "bricks loaded per frame: {loads:?}"
        );
        let src = ArrayBricks {
            dims: [n, n, n],
            kind: SampleKind::U8,
            bytes: vec![0; n * n * n],
            value_map: (0.0, 1.0),
        };
        let e = PagedVolume::new(Box::new(src), 1000)
            .unwrap_err()
            .to_string();
        assert!(e.contains("at least 8"), "{e}");
    }
}
