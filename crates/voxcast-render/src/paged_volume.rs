//! Volumes larger than the memory budget: bricks loaded on demand into a fixed pool.
//!
//! The volume is cut into bricks of [`BRICK`]³ cells stored with their shared high faces
//! ([`BRICK_EDGE`]³ samples), so every trilinear sample reads one brick. A pool of `slots` bricks
//! (the memory budget) holds what the frame needs; stage 1 *acquires* the bricks of each tile
//! before handing it to stage 2 (loading the missing ones while the workers sample earlier tiles,
//! the role DMA double-buffering plays on the Cell) and the worker *releases* them after. A brick
//! is evicted only when no queued or running tile holds it: when the frame was planned
//! ([`PagedVolume::plan_frame`], every tile's bricks known up front), the one needed again
//! furthest ahead or never (Belady's rule); otherwise the least recently released.
//!
//! Safety protocol of the pool memory: a slot is written only by the acquiring thread between
//! reserving it (pinned, unpublished) and publishing it in the page table; readers touch only
//! slots of bricks their tile pinned, and the channel that carries the tile orders the write
//! before the reads.

use std::cell::UnsafeCell;
use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::Instant;

use crate::minmax_tree::{strided_box_range, MinMaxTree};
use crate::RenderError;

/// Cells per brick edge.
pub const BRICK: usize = 32;
/// log2 of [`BRICK`] (the SIMD kernels shift cell indices by it).
pub const BRICK_SHIFT: u32 = BRICK.trailing_zeros();
/// Samples per brick edge (cells plus the shared face).
pub const BRICK_EDGE: usize = BRICK + 1;
pub const BRICK_SAMPLES: usize = BRICK_EDGE * BRICK_EDGE * BRICK_EDGE;
const NONE: u32 = u32::MAX;
/// Bricks per read plan while the min/max tree streams the volume.
const TREE_READ_GROUP: usize = 256;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleKind {
    U8,
    U16,
}

impl SampleKind {
    pub fn bytes(self) -> usize {
        match self {
            Self::U8 => 1,
            Self::U16 => 2,
        }
    }
}

/// Where bricks come from (a store, or a test's array). `read_box` fills `out` (x fastest, row
/// length `size[0]`) with the samples of the box `[lo, lo + size)` in the sample domain of
/// `kind()`, little-endian `u16` codes or `u8` values.
pub trait BrickSource: Send + Sync + std::fmt::Debug {
    fn dims(&self) -> [usize; 3];
    fn kind(&self) -> SampleKind;
    /// (offset, scale): data value = offset + sample × scale.
    fn value_map(&self) -> (f64, f64);
    fn read_box(&self, lo: [usize; 3], size: [usize; 3], out: &mut [u8])
        -> Result<(), RenderError>;
    /// The leaf ranges (min, max per leaf of `leaf_size` cells, `count` of them, in the order
    /// [`PagedVolume::build_tree`] makes them) an earlier [`Self::save_leaf_ranges`] kept for
    /// exactly this data, if any: streaming the volume again is then skipped.
    fn load_leaf_ranges(&self, _leaf_size: usize, _count: usize) -> Option<Vec<(u16, u16)>> {
        None
    }
    /// Keeps the leaf ranges for the next renderer of the same data; best effort (a source that
    /// cannot keep them drops them).
    fn save_leaf_ranges(&self, _leaf_size: usize, _leaves: &[(u16, u16)]) {}
    /// Bytes read from the underlying storage so far (a store's chunk reads, merged gaps and
    /// page alignment included): against the bricks' own bytes, the read amplification. 0 for
    /// sources in memory.
    fn bytes_read(&self) -> u64 {
        0
    }
    /// How the source reads its storage (`"io_uring"`, `"threads"`), `None` for sources in
    /// memory.
    fn io_backend(&self) -> Option<&'static str> {
        None
    }
    /// Whether `u16` codes equal to [`crate::volume::ABSENT`] are missing samples (see there).
    fn absent(&self) -> bool {
        false
    }
    /// Several boxes at once (`outs[i]` for `boxes[i]` = (lo, size)); sources that can plan
    /// the reads together override it.
    fn read_boxes(
        &self,
        boxes: &[([usize; 3], [usize; 3])],
        outs: &mut [&mut [u8]],
    ) -> Result<(), RenderError> {
        for (&(lo, size), out) in boxes.iter().zip(outs.iter_mut()) {
            self.read_box(lo, size, out)?;
        }
        Ok(())
    }
}

struct Pool(Box<[UnsafeCell<u8>]>);
// SAFETY: see the module docs: writes and reads of a slot are ordered by the pin protocol and the
// tile channel; no slot is written while any tile that may read it holds a pin.
unsafe impl Sync for Pool {}

/// The bricks one frame will use, tile by tile: with it, eviction is Belady's (the unpinned
/// brick needed again furthest ahead, or never, goes first) instead of least recently released.
#[derive(Debug, Default)]
struct FramePlan {
    /// Per brick the tiles (in acquire order) that use it, and how many of them have acquired.
    uses: HashMap<u32, (Vec<u32>, usize)>,
    /// Unpinned slots by (next use, release order): the top is the victim. Entries go stale
    /// when their slot is pinned again (`gen` tells).
    heap: BinaryHeap<(u32, Reverse<u64>, u32, u64)>,
}

impl FramePlan {
    /// The tile that next uses `brick` (after those that acquired it), `NEVER` if none.
    fn next_use(&self, brick: u32) -> u32 {
        self.uses
            .get(&brick)
            .and_then(|(tiles, done)| tiles.get(*done).copied())
            .unwrap_or(NEVER)
    }
}

/// Next use of a brick no tile of the frame needs (or of a free slot).
const NEVER: u32 = u32::MAX;

#[derive(Debug)]
struct State {
    slot_brick: Vec<u32>,
    pins: Vec<u32>,
    /// Per slot, bumped on every pin from 0 (stales its plan heap entries), and the release
    /// counter ordering its last release.
    gen: Vec<u64>,
    released_at: Vec<u64>,
    releases: u64,
    plan: Option<FramePlan>,
    /// The unpinned slots, never used ones first, then least recently released first: an
    /// intrusive list (`prev`/`next` per slot, `NONE` ends), so that picking a victim and
    /// pinning or releasing a slot are O(1) whatever the pool size (a scan of every slot per
    /// load cost O(slots): 10⁵ slots for a few GiB of pool).
    prev: Vec<u32>,
    next: Vec<u32>,
    head: u32,
    tail: u32,
}

impl State {
    fn new(slots: usize) -> Self {
        let n = slots as u32;
        Self {
            slot_brick: vec![NONE; slots],
            pins: vec![0; slots],
            gen: vec![0; slots],
            released_at: vec![0; slots],
            releases: 0,
            plan: None,
            prev: (0..n).map(|s| if s == 0 { NONE } else { s - 1 }).collect(),
            next: (0..n)
                .map(|s| if s + 1 == n { NONE } else { s + 1 })
                .collect(),
            head: if n == 0 { NONE } else { 0 },
            tail: if n == 0 { NONE } else { n - 1 },
        }
    }

    fn unlink(&mut self, s: u32) {
        let (p, n) = (self.prev[s as usize], self.next[s as usize]);
        match p {
            NONE => self.head = n,
            p => self.next[p as usize] = n,
        }
        match n {
            NONE => self.tail = p,
            n => self.prev[n as usize] = p,
        }
        self.prev[s as usize] = NONE;
        self.next[s as usize] = NONE;
    }

    fn push_back(&mut self, s: u32) {
        self.prev[s as usize] = self.tail;
        self.next[s as usize] = NONE;
        match self.tail {
            NONE => self.head = s,
            t => self.next[t as usize] = s,
        }
        self.tail = s;
    }

    /// Pins slot `s` (taking it off the evictable list on its first pin).
    fn pin(&mut self, s: u32) {
        if self.pins[s as usize] == 0 {
            self.unlink(s);
            self.gen[s as usize] += 1;
        }
        self.pins[s as usize] += 1;
    }

    /// Unpins slot `s` (evictable again, most recently released, on its last unpin).
    fn unpin(&mut self, s: u32) {
        if self.pins[s as usize] > 0 {
            self.pins[s as usize] -= 1;
            if self.pins[s as usize] == 0 {
                self.push_back(s);
                self.releases += 1;
                self.released_at[s as usize] = self.releases;
                self.offer(s);
            }
        }
    }

    /// Puts unpinned slot `s` on the plan's heap, keyed by its brick's next use.
    fn offer(&mut self, s: u32) {
        let (brick, gen, at) = (
            self.slot_brick[s as usize],
            self.gen[s as usize],
            self.released_at[s as usize],
        );
        if let Some(plan) = &mut self.plan {
            let next = if brick == NONE {
                NEVER
            } else {
                plan.next_use(brick)
            };
            plan.heap.push((next, Reverse(at), s, gen));
        }
    }

    /// The slot to load a brick into: with a plan, the unpinned one used again furthest ahead
    /// (never used ones and free ones first, ties least recently released); without, the
    /// least recently released. `None` while every slot is pinned.
    fn victim(&mut self) -> Option<u32> {
        if let Some(plan) = &mut self.plan {
            while let Some((_, _, s, gen)) = plan.heap.pop() {
                if self.pins[s as usize] == 0 && self.gen[s as usize] == gen {
                    return Some(s);
                }
            }
        }
        (self.head != NONE).then_some(self.head)
    }

    /// Starts a frame's plan: the i-th item of `tiles` are the bricks tile `i` will acquire.
    fn set_plan<'t>(&mut self, tiles: impl IntoIterator<Item = &'t [u32]>) {
        let mut uses: HashMap<u32, (Vec<u32>, usize)> = HashMap::new();
        for (i, bricks) in tiles.into_iter().enumerate() {
            for &b in bricks {
                uses.entry(b).or_default().0.push(i as u32);
            }
        }
        self.plan = Some(FramePlan {
            uses,
            heap: BinaryHeap::new(),
        });
        let mut s = self.head;
        while s != NONE {
            self.offer(s);
            s = self.next[s as usize];
        }
    }

    /// Marks `bricks` as acquired by their current tile in the plan.
    fn advance_plan(&mut self, bricks: &[u32]) {
        if let Some(plan) = &mut self.plan {
            for b in bricks {
                if let Some((_, done)) = plan.uses.get_mut(b) {
                    *done += 1;
                }
            }
        }
    }
}

#[derive(Debug, Default, Clone, Copy, serde::Serialize)]
pub struct PoolStats {
    pub bricks_loaded: u64,
    pub bytes_loaded: u64,
    /// [`BrickSource::bytes_read`]: what the source read from storage for them.
    pub source_bytes_read: u64,
    pub load_secs: f64,
    pub evictions: u64,
}

pub struct PagedVolume {
    pub dims: [usize; 3],
    pub brick_dims: [usize; 3],
    pub kind: SampleKind,
    pub value_offset: f64,
    pub value_scale: f64,
    /// [`BrickSource::absent`] (16-bit codes only).
    pub absent: bool,
    pub slots: usize,
    source: Box<dyn BrickSource>,
    pool: Pool,
    table: Vec<AtomicU32>,
    state: Mutex<State>,
    released: Condvar,
    loaded: AtomicU64,
    bytes: AtomicU64,
    evictions: AtomicU64,
    load_nanos: AtomicU64,
    missing: AtomicU64,
}

impl std::fmt::Debug for PagedVolume {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PagedVolume")
            .field("dims", &self.dims)
            .field("brick_dims", &self.brick_dims)
            .field("kind", &self.kind)
            .field("slots", &self.slots)
            .field("source", &self.source)
            .finish_non_exhaustive()
    }
}

impl PagedVolume {
    /// A paged volume whose pool holds at most `memory_bytes` of bricks.
    pub fn new(source: Box<dyn BrickSource>, memory_bytes: usize) -> Result<Self, RenderError> {
        let dims = source.dims();
        if dims.iter().any(|&n| n < 2) {
            return Err(RenderError::InvalidArgument(format!(
                "a volume needs at least 2 samples along each axis, got (x, y, z) = {dims:?}"
            )));
        }
        let brick_dims = dims.map(|n| (n - 1).div_ceil(BRICK));
        let num_bricks = brick_dims.iter().product::<usize>();
        let kind = source.kind();
        let brick_bytes = BRICK_SAMPLES * kind.bytes();
        let slots = (memory_bytes / brick_bytes).min(num_bricks);
        if slots < 8.min(num_bricks) {
            return Err(RenderError::InvalidArgument(format!(
                "memory budget {memory_bytes} bytes holds {slots} bricks of {brick_bytes} bytes; \
                 rendering needs at least 8, and a frame as many as one pixel's ray passes (give \
                 it {} bytes or more)",
                8 * brick_bytes
            )));
        }
        // Pad so a 32-bit read at the last sample of the last slot stays inside.
        let pool_bytes = slots * brick_bytes + 8;
        let pool = Pool((0..pool_bytes).map(|_| UnsafeCell::new(0u8)).collect());
        let (value_offset, value_scale) = source.value_map();
        let absent = source.absent() && kind == SampleKind::U16;
        Ok(Self {
            dims,
            brick_dims,
            kind,
            value_offset,
            value_scale,
            absent,
            slots,
            source,
            pool,
            table: (0..num_bricks).map(|_| AtomicU32::new(NONE)).collect(),
            state: Mutex::new(State::new(slots)),
            released: Condvar::new(),
            loaded: AtomicU64::new(0),
            bytes: AtomicU64::new(0),
            evictions: AtomicU64::new(0),
            load_nanos: AtomicU64::new(0),
            missing: AtomicU64::new(0),
        })
    }

    pub fn sample_max(&self) -> f64 {
        match self.kind {
            SampleKind::U8 => 255.0,
            SampleKind::U16 => 65535.0,
        }
    }

    pub fn value_of_sample(&self, s: f64) -> f64 {
        self.value_offset + s * self.value_scale
    }

    pub fn num_bricks(&self) -> usize {
        self.table.len()
    }

    pub fn pool_bytes(&self) -> usize {
        self.pool.0.len()
    }

    /// [`BrickSource::io_backend`] of the bricks' source.
    pub fn io_backend(&self) -> Option<&'static str> {
        self.source.io_backend()
    }

    pub fn stats(&self) -> PoolStats {
        PoolStats {
            bricks_loaded: self.loaded.load(Ordering::Relaxed),
            bytes_loaded: self.bytes.load(Ordering::Relaxed),
            source_bytes_read: self.source.bytes_read(),
            load_secs: self.load_nanos.load(Ordering::Relaxed) as f64 * 1e-9,
            evictions: self.evictions.load(Ordering::Relaxed),
        }
    }

    fn brick_box(&self, b: usize) -> ([usize; 3], [usize; 3]) {
        let bd = self.brick_dims;
        let c = [b % bd[0], (b / bd[0]) % bd[1], b / (bd[0] * bd[1])];
        let lo = c.map(|v| v * BRICK);
        let size = [0, 1, 2].map(|a| (self.dims[a] - lo[a]).min(BRICK_EDGE));
        (lo, size)
    }

    /// Builds the min/max tree by streaming every brick once through a scratch buffer (the pool
    /// is not used). `leaf_size` must divide [`BRICK`].
    pub fn build_tree(&self, leaf_size: usize) -> Result<MinMaxTree, RenderError> {
        if !BRICK.is_multiple_of(leaf_size) {
            return Err(RenderError::InvalidArgument(format!(
                "paged volumes need a leaf size dividing {BRICK}, got {leaf_size}"
            )));
        }
        let ld = self.dims.map(|n| (n - 1).div_ceil(leaf_size));
        let count = ld[0] * ld[1] * ld[2];
        if let Some(leaves) = self.source.load_leaf_ranges(leaf_size, count) {
            return Ok(MinMaxTree::from_leaves(leaves, ld, leaf_size, self.dims));
        }
        let mut leaves = vec![(u16::MAX, 0u16); count];
        let e = self.kind.bytes();
        let mut buf = vec![0u8; BRICK_SAMPLES * e];
        let per = BRICK / leaf_size;
        // Up to TREE_READ_GROUP consecutive bricks (along x, then y) per read plan: the chunks
        // they share (their faces, and chunks wider than a brick) are read once, and
        // neighbouring chunks coalesce; the scratch stays under 20 MiB. 1024³, warm page cache, a 256 MiB pool:
        // zorder 7.0–8.5 s with a plan per brick, 3.7 s with 64 per plan, 3.4 s with 256
        // (component store 6.4 and 5.8 s; 1,024 per plan gained 0.1–0.3 s more).
        let n = self.num_bricks();
        let mut scratch: Vec<Vec<u8>> = Vec::new();
        for first in (0..n).step_by(TREE_READ_GROUP) {
            let boxes: Vec<([usize; 3], [usize; 3])> = (first..(first + TREE_READ_GROUP).min(n))
                .map(|b| self.brick_box(b))
                .collect();
            scratch.resize_with(boxes.len(), Vec::new);
            for (s, (_, size)) in scratch.iter_mut().zip(&boxes) {
                s.clear();
                s.resize(size.iter().product::<usize>() * e, 0);
            }
            {
                let mut outs: Vec<&mut [u8]> =
                    scratch.iter_mut().map(|s| s.as_mut_slice()).collect();
                self.source.read_boxes(&boxes, &mut outs)?;
            }
            for (b, ((lo, size), bytes)) in (first..).zip(boxes.iter().copied().zip(&scratch)) {
                debug_assert_eq!(self.brick_box(b), (lo, size));
                expand_brick(bytes, size, e, &mut buf);
                let get = |i: usize| -> u16 {
                    match self.kind {
                        SampleKind::U8 => u16::from(buf[i]),
                        SampleKind::U16 => u16::from_le_bytes([buf[2 * i], buf[2 * i + 1]]),
                    }
                };
                let l0 = lo.map(|v| v / leaf_size);
                for lz in 0..per {
                    for ly in 0..per {
                        for lx in 0..per {
                            let l = [l0[0] + lx, l0[1] + ly, l0[2] + lz];
                            if l[0] >= ld[0] || l[1] >= ld[1] || l[2] >= ld[2] {
                                continue;
                            }
                            let s = [lx * leaf_size, ly * leaf_size, lz * leaf_size];
                            let extent = [0, 1, 2]
                                .map(|a| (leaf_size + 1).min(size[a].saturating_sub(s[a])));
                            leaves[l[0] + ld[0] * (l[1] + ld[1] * l[2])] = strided_box_range(
                                get,
                                s[0] + BRICK_EDGE * (s[1] + BRICK_EDGE * s[2]),
                                extent,
                                [BRICK_EDGE, BRICK_EDGE * BRICK_EDGE],
                                self.absent,
                            );
                        }
                    }
                }
            }
        }
        self.source.save_leaf_ranges(leaf_size, &leaves);
        Ok(MinMaxTree::from_leaves(leaves, ld, leaf_size, self.dims))
    }

    /// Pins `bricks` (sorted, distinct), loading the missing ones; blocks while every slot is
    /// pinned by other tiles. Only one thread (stage 1) may call it.
    pub fn acquire(&self, bricks: &[u32]) -> Result<(), RenderError> {
        if bricks.len() > self.slots {
            let brick_bytes = BRICK_SAMPLES * self.kind.bytes();
            return Err(RenderError::InvalidArgument(format!(
                "one tile needs {} bricks but the memory budget holds {}; give it at least {} bytes",
                bricks.len(),
                self.slots,
                2 * bricks.len() * brick_bytes
            )));
        }
        let brick_bytes = BRICK_SAMPLES * self.kind.bytes();
        // Pin the resident bricks and reserve slots (pinned, unpublished) for the missing ones.
        let mut missing: Vec<(u32, usize)> = Vec::new();
        {
            let mut st = self.state.lock().map_err(|_| poisoned())?;
            for &b in bricks {
                let mapped = self.table[b as usize].load(Ordering::Acquire);
                if mapped != NONE {
                    st.pin(mapped);
                    continue;
                }
                // The victim (see `State::victim`); wait while every slot is pinned.
                let slot = loop {
                    match st.victim() {
                        None => st = self.released.wait(st).map_err(|_| poisoned())?,
                        Some(s) => break s,
                    }
                };
                let old = st.slot_brick[slot as usize];
                if old != NONE {
                    self.table[old as usize].store(NONE, Ordering::Release);
                    self.evictions.fetch_add(1, Ordering::Relaxed);
                }
                st.slot_brick[slot as usize] = b;
                st.pin(slot);
                missing.push((b, slot as usize));
            }
            st.advance_plan(bricks);
        }
        // Read the missing bricks in one plan per batch (shared faces read once, neighbouring
        // chunks coalesced), then expand each into its slot and publish it.
        let t0 = Instant::now();
        let e = self.kind.bytes();
        for batch in missing.chunks(64) {
            let boxes: Vec<([usize; 3], [usize; 3])> = batch
                .iter()
                .map(|&(b, _)| self.brick_box(b as usize))
                .collect();
            let mut bufs: Vec<Vec<u8>> = boxes
                .iter()
                .map(|(_, size)| vec![0u8; size.iter().product::<usize>() * e])
                .collect();
            {
                let mut outs: Vec<&mut [u8]> = bufs.iter_mut().map(|b| b.as_mut_slice()).collect();
                self.source.read_boxes(&boxes, &mut outs)?;
            }
            for ((&(b, slot), (_, size)), buf) in batch.iter().zip(&boxes).zip(&bufs) {
                // SAFETY: the slot is reserved (pinned, unpublished): no reader can reach it,
                // and `brick_bytes` bytes from its start lie inside the pool.
                let dst = unsafe {
                    std::slice::from_raw_parts_mut(
                        self.pool.0.as_ptr().add(slot * brick_bytes) as *mut u8,
                        brick_bytes,
                    )
                };
                expand_brick(buf, *size, e, dst);
                self.table[b as usize].store(slot as u32, Ordering::Release);
            }
        }
        self.loaded
            .fetch_add(missing.len() as u64, Ordering::Relaxed);
        self.bytes
            .fetch_add((missing.len() * brick_bytes) as u64, Ordering::Relaxed);
        self.load_nanos
            .fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
        Ok(())
    }

    /// Plans eviction for the frame about to run: the i-th item of `tiles` are the bricks the
    /// frame's i-th [`Self::acquire`] will ask for. Until [`Self::end_plan`], victims are chosen
    /// by next use (Belady's rule), not by release time.
    pub fn plan_frame<'t>(&self, tiles: impl IntoIterator<Item = &'t [u32]>) {
        if let Ok(mut st) = self.state.lock() {
            st.set_plan(tiles);
        }
    }

    /// Back to least-recently-released eviction (the frame's acquires are done).
    pub fn end_plan(&self) {
        if let Ok(mut st) = self.state.lock() {
            st.plan = None;
        }
    }

    /// Unpins bricks a finished tile held.
    pub fn release(&self, bricks: &[u32]) {
        if let Ok(mut st) = self.state.lock() {
            for &b in bricks {
                let s = self.table[b as usize].load(Ordering::Acquire);
                if s != NONE {
                    st.unpin(s);
                }
            }
        }
        self.released.notify_all();
    }

    /// Base pointer and slot of a pinned brick.
    #[inline]
    pub fn slot_of(&self, brick: usize) -> u32 {
        self.table[brick].load(Ordering::Relaxed)
    }

    /// Counts `n` samples whose brick was not resident (a bug if it ever happens).
    pub fn note_missing(&self, n: u64) {
        self.missing.fetch_add(n, Ordering::Relaxed);
    }

    /// Takes the count of non-resident samples since the last call.
    pub fn take_missing(&self) -> u64 {
        self.missing.swap(0, Ordering::Relaxed)
    }

    /// The pool's bytes (read-only view for kernels).
    #[inline]
    pub fn pool_ptr(&self) -> *const u8 {
        self.pool.0.as_ptr() as *const u8
    }
}

/// A box's samples (x fastest, `size`, `e` bytes each) into a zero-padded `BRICK_EDGE`³ slot.
fn expand_brick(src: &[u8], size: [usize; 3], e: usize, dst: &mut [u8]) {
    dst.fill(0);
    let row = size[0] * e;
    for z in 0..size[2] {
        for y in 0..size[1] {
            let s = (y + size[1] * z) * row;
            let d = (y + BRICK_EDGE * z) * BRICK_EDGE * e;
            dst[d..d + row].copy_from_slice(&src[s..s + row]);
        }
    }
}

fn poisoned() -> RenderError {
    RenderError::InvalidData("brick pool lock poisoned by a panicked thread".into())
}

/// A `BrickSource` over an in-memory x-fastest sample buffer (tests, and small arrays).
#[derive(Debug)]
pub struct ArrayBricks {
    pub dims: [usize; 3],
    pub kind: SampleKind,
    pub bytes: Vec<u8>,
    pub value_map: (f64, f64),
}

impl BrickSource for ArrayBricks {
    fn dims(&self) -> [usize; 3] {
        self.dims
    }
    fn kind(&self) -> SampleKind {
        self.kind
    }
    fn value_map(&self) -> (f64, f64) {
        self.value_map
    }
    fn read_box(
        &self,
        lo: [usize; 3],
        size: [usize; 3],
        out: &mut [u8],
    ) -> Result<(), RenderError> {
        let e = self.kind.bytes();
        let row = size[0] * e;
        for z in 0..size[2] {
            for y in 0..size[1] {
                let src = (lo[0] + self.dims[0] * (lo[1] + y + self.dims[1] * (lo[2] + z))) * e;
                let dst = (y + size[1] * z) * row;
                out[dst..dst + row].copy_from_slice(&self.bytes[src..src + row]);
            }
        }
        Ok(())
    }
}

/// The bricks a tile's samples can touch: for every stretch of its merged sample ranges, the
/// bricks overlapping the tile frustum's bounding box over that stretch (plus one voxel for the
/// trilinear neighbours). Perspective: a pixel ray's point at arc length t is `eye + s·d` with `d`
/// the un-normalised image-plane direction (`|d| ≥ 1`) and `s = t / |d|`, so the stretch lies in
/// the convex frustum spanned by the tile's corner directions for s in [t0 / max|d|, t1].
pub fn bricks_for_tile(
    pv: &PagedVolume,
    rays: &crate::camera::RayGen,
    wfv: &crate::camera::WorldFromVoxel,
    step: f64,
    work: &crate::segment_lists::TileWork,
    window_k: [u32; 2],
) -> Vec<u32> {
    use crate::camera::{add, norm, scale};
    let mut spans: Vec<(f64, f64)> = work
        .ranges
        .iter()
        .filter_map(|r| {
            let k0 = r[0].max(window_k[0]);
            let k1 = r[1].min(window_k[1]);
            (k0 <= k1).then_some((k0 as f64 * step, k1 as f64 * step))
        })
        .collect();
    let spans = crate::segment_lists::merge_intervals(&mut spans);
    // The rays of the tile's corner pixels (through pixel centres, as the kernels cast them):
    // every ray of the tile lies in their convex hull, so a tile of one pixel needs only its
    // own ray's bricks (a 1×1 image of a large volume, or a tile piece, `frame::split_to_fit`).
    let (l, r) = (work.x0 as f64 + 0.5, (work.x0 + work.width) as f64 - 0.5);
    let (t, b) = (work.y0 as f64 + 0.5, (work.y0 + work.height) as f64 - 0.5);
    let corners = [(l, t), (r, t), (l, b), (r, b)];
    // Corner ray origins and un-normalised directions (world).
    let mut cr: Vec<([f64; 3], [f64; 3])> = Vec::with_capacity(4);
    for &(px, py) in &corners {
        let u = (2.0 * px / rays.width as f64 - 1.0) * rays.half_width;
        let v = (1.0 - 2.0 * py / rays.height as f64) * rays.half_height;
        if rays.orthographic {
            cr.push((
                add(rays.eye, add(scale(rays.right, u), scale(rays.up, v))),
                rays.forward,
            ));
        } else {
            cr.push((
                rays.eye,
                add(rays.forward, add(scale(rays.right, u), scale(rays.up, v))),
            ));
        }
    }
    let max_len = cr.iter().map(|c| norm(c.1)).fold(1.0, f64::max);
    // Stretches of half a brick: their boxes stay a few bricks wide for a tile's frustum;
    // a single pixel's ray (a piece of a split tile) goes in steps of 2 voxels, so that its
    // bricks are about the ones the ray passes (a diagonal ray's half-brick boxes hold up to 8).
    let chunk_voxels = if work.width * work.height == 1 {
        2.0
    } else {
        BRICK as f64 * 0.5
    };
    let chunk = chunk_voxels * wfv.min_spacing();
    let bd = pv.brick_dims;
    let mut out: Vec<u32> = Vec::new();
    for (t0, t1) in spans {
        let mut a = t0;
        while a <= t1 {
            let b = (a + chunk).min(t1);
            let (s0, s1) = if rays.orthographic {
                (a, b)
            } else {
                (a / max_len, b)
            };
            let mut lo = [f64::INFINITY; 3];
            let mut hi = [f64::NEG_INFINITY; 3];
            for &(o, d) in &cr {
                for s in [s0, s1] {
                    let p = wfv.voxel_from_world_point(add(o, scale(d, s)));
                    for ax in 0..3 {
                        lo[ax] = lo[ax].min(p[ax]);
                        hi[ax] = hi[ax].max(p[ax]);
                    }
                }
            }
            let mut r = [[0usize; 2]; 3];
            let mut empty = false;
            for ax in 0..3 {
                let n = pv.dims[ax];
                let l = (lo[ax] - 1.0).floor().max(0.0);
                let h = (hi[ax] + 1.0).ceil().min((n - 2) as f64);
                if h < l {
                    empty = true;
                    break;
                }
                r[ax] = [l as usize / BRICK, h as usize / BRICK];
            }
            if !empty {
                for z in r[2][0]..=r[2][1].min(bd[2] - 1) {
                    for y in r[1][0]..=r[1][1].min(bd[1] - 1) {
                        for x in r[0][0]..=r[0][1].min(bd[0] - 1) {
                            out.push((x + bd[0] * (y + bd[1] * z)) as u32);
                        }
                    }
                }
            }
            if b >= t1 {
                break;
            }
            a = b;
        }
    }
    out.sort_unstable();
    out.dedup();
    out
}

impl PagedVolume {
    /// Per brick, whether stage 2 can read it when it samples only inside non-empty leaves
    /// (exact bitmap refining): the bricks holding a cell of a non-empty leaf (`occupied`, per
    /// leaf of `leaf_size` cells on a `leaf_dims` grid), and with `shading` those holding a cell
    /// one voxel beyond one (the central differences read samples ±1 voxel away). The tile's
    /// brick list keeps only these: a tile's frustum crosses many bricks whose leaves are all
    /// transparent under the transfer function.
    pub fn bricks_for_leaves(
        &self,
        leaf_size: usize,
        leaf_dims: [usize; 3],
        occupied: &[bool],
        shading: bool,
    ) -> Vec<bool> {
        let bd = self.brick_dims;
        let mut needed = vec![false; self.num_bricks()];
        let grow = usize::from(shading);
        // Cells (inclusive) of leaf `l` along axis `a`: the kernels map a cell to the leaf
        // `cell / leaf_size`, clamped to the last leaf, and cells run to dims − 2.
        let cells = |a: usize, l: usize| -> (usize, usize) {
            let last_cell = self.dims[a].saturating_sub(2);
            let lo = l * leaf_size;
            let hi = if l + 1 == leaf_dims[a] {
                last_cell
            } else {
                ((l + 1) * leaf_size - 1).min(last_cell)
            };
            (lo.saturating_sub(grow), (hi + grow).min(last_cell))
        };
        for (i, _) in occupied.iter().enumerate().filter(|(_, &o)| o) {
            let l = [
                i % leaf_dims[0],
                (i / leaf_dims[0]) % leaf_dims[1],
                i / (leaf_dims[0] * leaf_dims[1]),
            ];
            let r = [0, 1, 2].map(|a| {
                let (lo, hi) = cells(a, l[a]);
                (lo / BRICK, (hi / BRICK).min(bd[a] - 1))
            });
            for z in r[2].0..=r[2].1 {
                for y in r[1].0..=r[1].1 {
                    for x in r[0].0..=r[0].1 {
                        needed[x + bd[0] * (y + bd[1] * z)] = true;
                    }
                }
            }
        }
        needed
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The list as a vector, head first (and checked backwards too).
    fn order(st: &State) -> Vec<u32> {
        let mut out = Vec::new();
        let mut s = st.head;
        while s != NONE {
            out.push(s);
            s = st.next[s as usize];
        }
        let mut back = Vec::new();
        let mut s = st.tail;
        while s != NONE {
            back.push(s);
            s = st.prev[s as usize];
        }
        back.reverse();
        assert_eq!(out, back, "prev and next links disagree");
        out
    }

    /// With a frame plan, eviction keeps the bricks needed again soonest (Belady); without, the
    /// least recently released goes first and the same sequence reloads two bricks.
    #[test]
    fn a_frame_plan_evicts_the_brick_needed_furthest_ahead() {
        let dims = [10 * BRICK + 1, BRICK_EDGE, BRICK_EDGE];
        let tiles: Vec<Vec<u32>> = vec![(0..8).collect(), vec![8], vec![0], vec![9], vec![1]];
        for planned in [true, false] {
            let src = ArrayBricks {
                dims,
                kind: SampleKind::U8,
                bytes: vec![7; dims.iter().product()],
                value_map: (0.0, 1.0),
            };
            let pv = PagedVolume::new(Box::new(src), 8 * BRICK_SAMPLES).unwrap();
            assert_eq!((pv.slots, pv.num_bricks()), (8, 10));
            if planned {
                pv.plan_frame(tiles.iter().map(Vec::as_slice));
            }
            for t in &tiles {
                pv.acquire(t).unwrap();
                pv.release(t);
            }
            pv.end_plan();
            let want = if planned { 10 } else { 12 };
            assert_eq!(pv.stats().bricks_loaded, want, "planned: {planned}");
            // Planned: bricks 0 and 1 stayed; the victims were bricks never used again.
            if planned {
                assert!(pv.slot_of(0) != NONE && pv.slot_of(1) != NONE);
            }
        }
    }

    /// The tree streamed from bricks (read in groups of plans) equals the one built from the
    /// whole array, on dims that are no multiple of a brick and more bricks than one group.
    #[test]
    fn the_streamed_tree_equals_the_dense_one() {
        let dims = [3 * BRICK + 7, 2 * BRICK + 2, 24 * BRICK + 4];
        // A smooth ramp with noise: leaf ranges differ from leaf to leaf.
        let mut seed = 17u64;
        let mut bytes = Vec::with_capacity(dims.iter().product());
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    seed = seed
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    bytes.push(((x / 3 + y / 2 + z / 5) % 200 + (seed >> 61) as usize) as u8);
                }
            }
        }
        let dense = MinMaxTree::build(
            &crate::volume::Volume::from_slice(&bytes, dims, None).unwrap(),
            8,
        );
        let pv = PagedVolume::new(
            Box::new(ArrayBricks {
                dims,
                kind: SampleKind::U8,
                bytes,
                value_map: (0.0, 1.0),
            }),
            8 * BRICK_SAMPLES,
        )
        .unwrap();
        assert!(pv.num_bricks() > TREE_READ_GROUP);
        let streamed = pv.build_tree(8).unwrap();
        assert_eq!(streamed.level_dims, dense.level_dims);
        assert_eq!(streamed.ranges, dense.ranges);
    }

    /// The bricks a frame may read when it samples only inside non-empty leaves: those holding
    /// their cells, and with shading those a voxel beyond (across brick faces).
    #[test]
    fn bricks_for_leaves_hold_the_leaves_cells_and_the_gradients_reach() {
        // 3 × 2 × 1 bricks; 8³ leaves on a 12 × 8 × 4 grid (the last leaf along x holds the
        // cells up to dims − 2 = 93).
        let dims = [3 * BRICK - 1, 2 * BRICK + 1, BRICK + 1];
        let src = ArrayBricks {
            dims,
            kind: SampleKind::U8,
            bytes: vec![0; dims.iter().product()],
            value_map: (0.0, 1.0),
        };
        let pv = PagedVolume::new(Box::new(src), 8 * BRICK_SAMPLES).unwrap();
        assert_eq!(pv.brick_dims, [3, 2, 1]);
        let leaf_dims = [12, 8, 4];
        let leaf = |x: usize, y: usize, z: usize| x + 12 * (y + 8 * z);
        let bricks = |occupied: &[usize], shading: bool| -> Vec<usize> {
            let mut o = vec![false; 12 * 8 * 4];
            for &l in occupied {
                o[l] = true;
            }
            let needed = pv.bricks_for_leaves(8, leaf_dims, &o, shading);
            (0..needed.len()).filter(|&b| needed[b]).collect()
        };
        assert_eq!(bricks(&[], true), Vec::<usize>::new());
        // A leaf inside brick (1, 0, 0), away from its faces: that brick, shaded or not.
        assert_eq!(bricks(&[leaf(5, 1, 1)], false), vec![1]);
        assert_eq!(bricks(&[leaf(5, 1, 1)], true), vec![1]);
        // The last leaf of brick (0, 0, 0) along x and y touches bricks (1, 0, 0), (0, 1, 0)
        // and (1, 1, 0) a voxel away.
        assert_eq!(bricks(&[leaf(3, 3, 0)], false), vec![0]);
        assert_eq!(bricks(&[leaf(3, 3, 0)], true), vec![0, 1, 3, 4]);
        // The last leaf along x (cells 88..=93) lies in the last brick.
        assert_eq!(bricks(&[leaf(11, 0, 0)], true), vec![2]);
    }

    proptest! {
        /// The evictable list against a naive model: unpinned slots, never used ones in slot
        /// order first, then by the time of their last unpin.
        #[test]
        fn evictable_slots_match_a_naive_model(
            slots in 1usize..12,
            ops in proptest::collection::vec((any::<bool>(), 0usize..12), 0..200),
        ) {
            let mut st = State::new(slots);
            let mut pins = vec![0u32; slots];
            let mut model: Vec<u32> = (0..slots as u32).collect();
            for (pin, s) in ops {
                let s = (s % slots) as u32;
                if pin {
                    st.pin(s);
                    if pins[s as usize] == 0 {
                        model.retain(|&m| m != s);
                    }
                    pins[s as usize] += 1;
                } else {
                    st.unpin(s);
                    if pins[s as usize] > 0 {
                        pins[s as usize] -= 1;
                        if pins[s as usize] == 0 {
                            model.push(s);
                        }
                    }
                }
                prop_assert_eq!(order(&st), model.clone());
                prop_assert_eq!(&st.pins, &pins);
            }
        }
    }
}
