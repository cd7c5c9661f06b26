//! Opening a store and answering hyperslab queries: blocks needed → sorted in storage order →
//! coalesced positioned reads (several in flight) → block cache → scattered into the output.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use rayon::prelude::*;
use voxcast_grid::shape::{c_strides, for_each_coord, num_elements};
use voxcast_grid::{AxisMap, AxisSelection};

use crate::array_spec::ArraySpec;
use crate::cache::{Block, BlockCache};
use crate::device_model::{DeviceProfile, HddModel};
use crate::dtype::DataType;
use crate::error::{Result, StoreError};
use crate::io::{AlignedBuf, BufferPool, IoBackend, IoPool, ReadFile};
use crate::plan::{coalesce, count_runs, ArrayIo, ByteRange, IoStats, ReadPolicy};
use crate::strided::{copy_into_shared, AxisOffsets, SharedOut};
use crate::zarr::metadata::{parse_array, parse_group, StoreMeta};
use crate::zarr::shard_index::{self, EMPTY};

/// How a store is read.
#[derive(Debug, Clone)]
pub struct ReadOptions {
    /// Block cache budget in bytes (0 disables caching).
    pub cache_bytes: u64,
    /// Use O_DIRECT where the filesystem supports it.
    pub direct: bool,
    /// Reads in flight.
    pub queue_depth: usize,
    pub policy: ReadPolicy,
    /// Device model used for `IoStats::modelled_secs`.
    pub profile: DeviceProfile,
    /// How reads are issued (io_uring where available by default).
    pub io: IoBackend,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            cache_bytes: 256 << 20,
            direct: true,
            queue_depth: 32,
            policy: ReadPolicy::default(),
            profile: DeviceProfile::default(),
            io: IoBackend::Auto,
        }
    }
}

#[derive(Debug)]
struct Shard {
    /// `None` for a shard file that does not exist: Zarr reads it as the fill value (its
    /// index is all empty, so no read ever addresses the file).
    file: Option<ReadFile>,
    path: PathBuf,
    index: Vec<(u64, u64)>,
    data_end: u64,
}

impl Shard {
    /// The open file; reads address only chunks the shard's index holds, which a missing
    /// shard has none of.
    fn read_file(&self) -> Result<&ReadFile> {
        self.file.as_ref().ok_or_else(|| {
            StoreError::corrupt(
                &self.path,
                "internal: a read of a shard that does not exist",
            )
        })
    }
}

#[derive(Debug)]
pub struct Store {
    root: PathBuf,
    meta: StoreMeta,
    dtype: DataType,
    arrays: Vec<ArraySpec>,
    shards: Vec<Mutex<HashMap<Vec<u64>, Arc<Shard>>>>,
    cache: BlockCache,
    io: IoPool,
    buffers: Arc<BufferPool>,
    options: ReadOptions,
    last_io: Mutex<IoStats>,
    /// [`Store::identity`] as opened: what this handle's metadata and files belong to.
    identity: String,
    /// The root directory's (device, inode) as opened. A conversion renames a whole new store
    /// into place, so a shard opened later from another directory is detected (see `shard`).
    root_id: (u64, u64),
}

/// Most axes a store may have (fixed-size per-chunk bookkeeping in queries).
pub const MAX_DIMS: usize = 8;

type GroupIdx = [u32; MAX_DIMS];

const NO_MORE: u32 = u32::MAX;

static EMPTY_OFFSETS: AxisOffsets = AxisOffsets {
    src: Vec::new(),
    dst: Vec::new(),
};

/// One needed chunk of one query.
struct Job {
    array: usize,
    /// The query (of a [`Store::read_many`] batch) and further outputs in `extra`.
    query: u32,
    more: u32,
    /// Per-axis indices into the query's chunk groups of this array.
    groups: GroupIdx,
    chunk_key: u64,
    file: usize,
    offset: u64,
    len: u64,
}

/// Per-axis chunk groups of one array for one query: chunk index and the element offsets to copy.
struct AxisGroups {
    groups: Vec<(u64, AxisOffsets)>,
}

fn check_partition(path: &Path, meta: &StoreMeta, arrays: &[ArraySpec]) -> Result<()> {
    let bad = |r: String| StoreError::metadata(path, r);
    let field = num_elements(&meta.shape);
    let mut total = 0u64;
    let mut codes = std::collections::HashSet::new();
    let mut offsets: Vec<(u64, u64, String)> = Vec::new();
    for a in arrays {
        if a.ndim() != meta.shape.len() {
            return Err(bad(format!(
                "array {} has rank {}, the field {}",
                a.name,
                a.ndim(),
                meta.shape.len()
            )));
        }
        for (ax, (m, &n)) in a.maps.iter().zip(&meta.shape).enumerate() {
            if m.len(n) != a.shape[ax] {
                return Err(bad(format!(
                    "array {} has length {} along axis {ax}, its axis map implies {} for the field's {n}",
                    a.name, a.shape[ax], m.len(n)
                )));
            }
        }
        let key: Vec<Option<(u64, u64, u64)>> = a
            .maps
            .iter()
            .map(|m| match *m {
                AxisMap::Identity => None,
                AxisMap::Residue { k, nonzero } => Some((0, k, u64::from(nonzero))),
                AxisMap::Offset { start, len } => Some((1, start, len)),
            })
            .collect();
        // Offset maps (temporal regions) must sit on axis 0 with identity elsewhere, and their
        // ranges must tile that axis.
        if a.maps
            .iter()
            .skip(1)
            .any(|m| matches!(m, AxisMap::Offset { .. }))
        {
            return Err(bad(format!(
                "array {}: offset axis maps are allowed on axis 0 only",
                a.name
            )));
        }
        if let AxisMap::Offset { start, len } = a.maps[0] {
            if a.maps[1..].iter().any(|m| *m != AxisMap::Identity) {
                return Err(bad(format!(
                    "array {}: an offset map on axis 0 needs identity maps on the others",
                    a.name
                )));
            }
            offsets.push((start, len, a.name.clone()));
        }
        if !codes.insert(key) {
            return Err(bad(format!(
                "array {} repeats another array's component",
                a.name
            )));
        }
        total += num_elements(&a.shape);
    }
    if !offsets.is_empty() {
        if offsets.len() != arrays.len() {
            return Err(bad(
                "offset-mapped arrays cannot be mixed with other arrays".into(),
            ));
        }
        offsets.sort();
        let mut next = 0u64;
        for (start, len, name) in &offsets {
            if *start != next {
                return Err(bad(format!(
                    "array {name} starts at index {start} of axis 0, the previous region ends at {next}"
                )));
            }
            next = start + len;
        }
        if next != meta.shape[0] {
            return Err(bad(format!(
                "the regions of axis 0 end at {next}, the axis has {}",
                meta.shape[0]
            )));
        }
    }
    if total != field {
        return Err(bad(format!(
            "the arrays hold {total} voxels, the field has {field}"
        )));
    }
    Ok(())
}

/// In plans reading at least this many bytes, reads covering at least
/// [`PARALLEL_SCATTER_CHUNKS`] chunks scatter them in parallel.
/// (Unit tests take every plan this way, so the round-trip tests cover it.)
const PARALLEL_SCATTER_BYTES: u64 = if cfg!(test) { 1 } else { 128 << 20 };
const PARALLEL_SCATTER_CHUNKS: usize = if cfg!(test) { 2 } else { 16 };

/// (device, inode) of a directory.
fn dir_id(path: &Path) -> Result<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata(path).map_err(|e| StoreError::io(path, e))?;
    Ok((m.dev(), m.ino()))
}

/// A `zarr.json` parsed, its bytes appended to `crc` (the store's identity: the group's, then
/// each array's in the group's order; see [`Store::identity`]).
fn read_metadata(path: &Path, crc: &mut u32) -> Result<serde_json::Value> {
    let bytes = std::fs::read(path).map_err(|e| StoreError::io(path, e))?;
    *crc = crc32c::crc32c_append(*crc, &bytes);
    serde_json::from_slice(&bytes)
        .map_err(|e| StoreError::metadata(path, format!("not valid JSON: {e}")))
}

impl Store {
    pub fn open(root: &Path, options: ReadOptions) -> Result<Store> {
        if cfg!(target_endian = "big") {
            return Err(StoreError::invalid(
                "voxcast reads little-endian stores on little-endian hosts only",
            ));
        }
        if !root.is_dir() {
            return Err(StoreError::NotFound {
                path: root.to_path_buf(),
                what: "voxcast store directory".into(),
            });
        }
        let root_id = dir_id(root)?;
        let gpath = root.join("zarr.json");
        if !gpath.is_file() {
            return Err(StoreError::metadata(
                root,
                "no zarr.json: not a Zarr v3 group (an interrupted conversion leaves none)",
            ));
        }
        let mut crc = 0u32;
        let meta = parse_group(&gpath, &read_metadata(&gpath, &mut crc)?)?;
        let dtype = DataType::parse(&meta.dtype)
            .map_err(|e| StoreError::metadata(&gpath, e.to_string()))?;
        let mut arrays = Vec::new();
        for name in &meta.arrays {
            if name.contains("..") || name.starts_with('/') {
                return Err(StoreError::metadata(
                    &gpath,
                    format!("array path {name:?} leaves the store"),
                ));
            }
            let apath = root.join(name).join("zarr.json");
            let spec = parse_array(&apath, name, &read_metadata(&apath, &mut crc)?)?;
            if spec.dtype != dtype {
                return Err(StoreError::metadata(
                    &apath,
                    format!(
                        "dtype {} differs from the store's {}",
                        spec.dtype.zarr_name(),
                        meta.dtype
                    ),
                ));
            }
            arrays.push(spec);
        }
        if meta.shape.len() > MAX_DIMS {
            return Err(StoreError::metadata(
                &gpath,
                format!(
                    "{} axes: voxcast reads at most {MAX_DIMS}",
                    meta.shape.len()
                ),
            ));
        }
        check_partition(&gpath, &meta, &arrays)?;
        let shards = arrays.iter().map(|_| Mutex::new(HashMap::new())).collect();
        let identity = format!("{crc:08x}");
        // Opened from one version: a store renamed into place while its metadata was read
        // would pair the old group with new arrays.
        if dir_id(root)? != root_id {
            return Err(StoreError::replaced(root));
        }
        Ok(Store {
            root: root.to_path_buf(),
            dtype,
            shards,
            cache: BlockCache::new(options.cache_bytes),
            io: IoPool::with_backend(options.queue_depth, options.io)?,
            // Enough idle buffers for a few queries' reads in flight.
            buffers: BufferPool::new(
                (options.queue_depth * options.policy.max_read as usize * 4).max(64 << 20),
            ),
            arrays,
            meta,
            options,
            last_io: Mutex::new(IoStats::default()),
            identity,
            root_id,
        })
    }

    /// The store's identity: a CRC32C over its group and array metadata (which include the id
    /// each conversion writes), as hex, as they were when this handle opened the store. Files
    /// derived from a store (isosurface indexes, cached min/max trees) record it, so that a
    /// re-converted store at the same path is detected, also by a handle opened before.
    pub fn identity(&self) -> &str {
        &self.identity
    }

    /// Errs with [`StoreError::Replaced`] if the store at this handle's path is no longer the
    /// one it opened (a conversion renamed another into place): files derived from this
    /// handle's data must not be written into the new store.
    pub fn check_not_replaced(&self) -> Result<()> {
        if dir_id(&self.root)? != self.root_id {
            return Err(StoreError::replaced(&self.root));
        }
        Ok(())
    }

    /// A fingerprint of the stored data as the file system sees it: a CRC32C over every data
    /// file of the arrays (path, size, modification time), as hex. Caches derived from the
    /// samples themselves (the renderer's leaf ranges) record it beside [`Store::identity`],
    /// so that data rewritten in place by another Zarr writer is read again instead of
    /// trusted; copying the store without its file times only costs that re-read.
    pub fn data_fingerprint(&self) -> Result<String> {
        let mut entries: Vec<(String, u64, i128)> = Vec::new();
        for a in self.arrays() {
            let dir = self.root().join(&a.name);
            let mut todo = vec![dir.clone()];
            while let Some(d) = todo.pop() {
                let rd = std::fs::read_dir(&d).map_err(|e| StoreError::io(&d, e))?;
                for entry in rd {
                    let entry = entry.map_err(|e| StoreError::io(&d, e))?;
                    let path = entry.path();
                    let meta = entry.metadata().map_err(|e| StoreError::io(&path, e))?;
                    if meta.is_dir() {
                        todo.push(path);
                    } else if path.file_name().is_some_and(|n| n != "zarr.json") {
                        let mtime = meta
                            .modified()
                            .ok()
                            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                            .map_or(0, |d| d.as_nanos() as i128);
                        let rel = path.strip_prefix(self.root()).unwrap_or(&path);
                        entries.push((rel.to_string_lossy().into_owned(), meta.len(), mtime));
                    }
                }
            }
        }
        entries.sort();
        let mut crc = 0u32;
        for (path, len, mtime) in &entries {
            crc = crc32c::crc32c_append(crc, path.as_bytes());
            crc = crc32c::crc32c_append(crc, &len.to_le_bytes());
            crc = crc32c::crc32c_append(crc, &mtime.to_le_bytes());
        }
        Ok(format!("{crc:08x}"))
    }

    pub fn root(&self) -> &Path {
        &self.root
    }
    pub fn meta(&self) -> &StoreMeta {
        &self.meta
    }
    pub fn dtype(&self) -> DataType {
        self.dtype
    }
    pub fn shape(&self) -> &[u64] {
        &self.meta.shape
    }
    pub fn arrays(&self) -> &[ArraySpec] {
        &self.arrays
    }
    pub fn options(&self) -> &ReadOptions {
        &self.options
    }
    pub fn cache(&self) -> &BlockCache {
        &self.cache
    }
    pub fn last_io(&self) -> IoStats {
        self.last_io
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Every shard file of the store (for cache control in benchmarks); shards another writer
    /// left out (fill value) have none.
    pub fn files(&self) -> Vec<PathBuf> {
        let mut out = Vec::new();
        for spec in &self.arrays {
            for_each_coord(&spec.shard_grid(), |s| {
                let path = spec.shard_path(&self.root, s);
                if path.exists() {
                    out.push(path)
                }
            });
        }
        out
    }

    fn shard(&self, array: usize, shard: &[u64]) -> Result<Arc<Shard>> {
        let mut map = self.shards[array].lock().unwrap_or_else(|p| p.into_inner());
        if let Some(s) = map.get(shard) {
            return Ok(s.clone());
        }
        let spec = &self.arrays[array];
        let path = spec.shard_path(&self.root, shard);
        let opened = ReadFile::open(&path, self.options.direct);
        // Shards open lazily: one opened after the store was re-converted at this path would
        // mix the new data into this handle's reads. Checked after the open, so a file from the
        // new directory is always caught (one from the old, opened just before, errs safely).
        self.check_not_replaced()?;
        let cps = spec.chunks_per_shard();
        let s = match opened {
            Ok(file) => self.open_shard(spec, file, path)?,
            // Zarr v3: a missing shard holds the fill value (zarr-python deletes a shard it
            // writes only fill values to).
            Err(StoreError::NotFound { .. }) => Shard {
                file: None,
                path,
                index: vec![(EMPTY, EMPTY); cps as usize],
                data_end: 0,
            },
            Err(e) => return Err(e),
        };
        let s = Arc::new(s);
        map.insert(shard.to_vec(), s.clone());
        Ok(s)
    }

    /// A present shard: its index read and checked against the file.
    fn open_shard(&self, spec: &ArraySpec, file: ReadFile, path: PathBuf) -> Result<Shard> {
        let cps = spec.chunks_per_shard();
        let ilen = shard_index::encoded_len(cps);
        if file.len < ilen {
            return Err(StoreError::corrupt(
                &path,
                format!(
                    "truncated: {} bytes, the shard index alone needs {ilen}",
                    file.len
                ),
            ));
        }
        let data_end = file.len - ilen;
        // The index is read through a buffered handle: O_DIRECT needs aligned offsets.
        let plain = std::fs::File::open(&path).map_err(|e| StoreError::io(&path, e))?;
        let mut raw = vec![0u8; ilen as usize];
        std::os::unix::fs::FileExt::read_exact_at(&plain, &mut raw, data_end)
            .map_err(|e| StoreError::io(&path, e))?;
        let index = shard_index::decode(&raw, cps).map_err(|r| StoreError::corrupt(&path, r))?;
        let cb = spec.chunk_bytes();
        for (i, &(off, len)) in index.iter().enumerate() {
            if (off, len) == (EMPTY, EMPTY) {
                continue;
            }
            if len != cb {
                return Err(StoreError::corrupt(
                    &path,
                    format!("chunk {i} is {len} bytes, uncompressed chunks are {cb}"),
                ));
            }
            if off.checked_add(len).is_none_or(|end| end > data_end) {
                return Err(StoreError::corrupt(
                    &path,
                    format!(
                        "chunk {i} at [{off}, {off}+{len}) lies past the data ({data_end} bytes)"
                    ),
                ));
            }
        }
        Ok(Shard {
            file: Some(file),
            path,
            index,
            data_end,
        })
    }

    /// Reads the hyperslab `sel` (one selection per field axis) into a C-order buffer of shape
    /// `sel[i].len()`. Returns the bytes and the shape; [`Store::last_io`] holds the accounting.
    pub fn read(&self, sel: &[AxisSelection]) -> Result<(Vec<u8>, Vec<u64>)> {
        let shape = self.selection_shape(sel)?;
        let mut out = vec![0u8; num_elements(&shape) as usize * self.dtype.size()];
        self.read_into(sel, &mut out)?;
        Ok((out, shape))
    }

    /// Output shape of `sel`, after checking it against the field.
    pub fn selection_shape(&self, sel: &[AxisSelection]) -> Result<Vec<u64>> {
        let shape = &self.meta.shape;
        let n = shape.len();
        if sel.len() != n {
            return Err(StoreError::invalid(format!(
                "selection has {} axes, the store {n}",
                sel.len()
            )));
        }
        for (a, s) in sel.iter().enumerate() {
            if s.step == 0 || s.start > s.stop || s.stop > shape[a] {
                return Err(StoreError::OutOfRange(format!(
                    "selection {}:{}:{} is outside axis {} ({}) of length {}",
                    s.start, s.stop, s.step, a, self.meta.dims[a], shape[a]
                )));
            }
        }
        Ok(sel.iter().map(AxisSelection::len).collect())
    }

    /// Like [`Store::read`], into `out` (zero-filled, exactly the selection's size in bytes).
    pub fn read_into(&self, sel: &[AxisSelection], out: &mut [u8]) -> Result<()> {
        self.read_many(&mut [(sel, out)])
    }

    /// Step 4 of [`Store::read_many`] through io_uring: the plan's reads from this thread, each
    /// finished as it completes, while the pool scatters the cached blocks. `Ok(false)`, with
    /// nothing done, when the store has no ring or the kernel refuses one more (the caller then
    /// uses the pool).
    fn read_through_ring(
        &self,
        reads: &[crate::plan::Read],
        files: &[Arc<Shard>],
        finish: &(dyn Fn(&crate::plan::Read, AlignedBuf) -> Result<()> + Sync),
        scatter_cached: &(dyn Fn() -> Result<()> + Sync),
    ) -> Result<bool> {
        #[cfg(not(target_os = "linux"))]
        {
            let _ = (reads, files, finish, scatter_cached);
            Ok(false)
        }
        #[cfg(target_os = "linux")]
        {
            let Some(mut lease) = self.io.ring.as_ref().and_then(|r| r.lease()) else {
                return Ok(false);
            };
            let ring_reads: Vec<crate::io_ring::RingRead<'_>> = reads
                .iter()
                .map(|r| {
                    Ok(crate::io_ring::RingRead {
                        file: files[r.file].read_file()?,
                        path: &files[r.file].path,
                        offset: r.offset,
                        len: r.len as usize,
                    })
                })
                .collect::<Result<_>>()?;
            let (read, cached) = self.io.pool.join(
                || {
                    lease.read_all(
                        &ring_reads,
                        &mut |i| self.buffers.take(reads[i].len as usize),
                        &mut |i, buf| finish(&reads[i], buf),
                    )
                },
                scatter_cached,
            );
            read.and(cached).map(|()| true)
        }
    }

    /// The I/O backend reads use: `"io_uring"` or `"threads"`.
    pub fn io_backend(&self) -> &'static str {
        self.io.backend_name()
    }

    /// Several hyperslabs in one plan: the chunks all of them need are read once each, in storage
    /// order, coalesced across queries (an index query's active leaves and their halos), then
    /// scattered into every output that needs them. Outputs must be zero-filled and exactly their
    /// selection's size. [`Store::last_io`] accounts for the whole batch.
    pub fn read_many(&self, queries: &mut [(&[AxisSelection], &mut [u8])]) -> Result<()> {
        let t0 = Instant::now();
        let shape = &self.meta.shape;
        let n = shape.len();
        let item = self.dtype.size();
        let mut stats = IoStats::default();
        let mut all_ostrides: Vec<Vec<usize>> = Vec::with_capacity(queries.len());
        for (sel, out) in queries.iter() {
            let out_shape = self.selection_shape(sel)?;
            let total = num_elements(&out_shape) as usize * item;
            if out.len() != total {
                return Err(StoreError::invalid(format!(
                    "output buffer has {} bytes, the selection needs {total}",
                    out.len()
                )));
            }
            stats.payload_bytes += total as u64;
            all_ostrides.push(
                c_strides(&out_shape)
                    .iter()
                    .map(|&s| s as usize * item)
                    .collect(),
            );
        }
        let multi = queries.len() > 1;

        // 1. Blocks needed, per query and array.
        let use_cache = self.cache.budget() > 0;
        let mut per_query: Vec<Vec<Vec<AxisGroups>>> = Vec::with_capacity(queries.len());
        let mut jobs: Vec<Job> = Vec::new();
        // Further outputs of a job's chunk (multi-query batches only): (next, query, groups).
        let mut extra: Vec<(u32, u32, GroupIdx)> = Vec::new();
        let mut job_of: HashMap<(u32, u64), usize> = HashMap::new();
        let mut cached: Vec<(u32, usize, GroupIdx, Block)> = Vec::new();
        let mut files: Vec<Arc<Shard>> = Vec::new();
        let mut shard_ids: HashMap<(usize, u64), usize> = HashMap::new();
        let mut needed: Vec<(GroupIdx, u64, u64, u64)> = Vec::new(); // groups, chunk key, shard, position
        for (qi, (sel, _)) in queries.iter().enumerate() {
            let ostrides = &all_ostrides[qi];
            let mut per_array: Vec<Vec<AxisGroups>> = Vec::with_capacity(self.arrays.len());
            for (ai, spec) in self.arrays.iter().enumerate() {
                let cstrides: Vec<usize> = c_strides(&spec.chunk)
                    .iter()
                    .map(|&s| s as usize * item)
                    .collect();
                let mut axes = Vec::with_capacity(n);
                for a in 0..n {
                    let pairs = sel[a].restrict(&spec.maps[a], shape[a]);
                    let mut groups: Vec<(u64, AxisOffsets)> = Vec::new();
                    for (arr_i, o) in pairs {
                        let g = arr_i / spec.chunk[a];
                        if groups.last().is_none_or(|(lg, _)| *lg != g) {
                            groups.push((g, AxisOffsets::default()));
                        }
                        if let Some((_, off)) = groups.last_mut() {
                            off.src
                                .push((arr_i - g * spec.chunk[a]) as usize * cstrides[a]);
                            off.dst.push(o as usize * ostrides[a]);
                        }
                    }
                    axes.push(AxisGroups { groups });
                }
                if axes.iter().any(|g| g.groups.is_empty()) {
                    per_array.push(axes);
                    continue;
                }
                let cgrid = spec.chunk_grid();
                let sgrid = spec.shard_grid();
                let cb = spec.chunk_bytes();
                // Enumerate the product of chunk groups with a stack odometer (no per-chunk
                // allocation).
                needed.clear();
                let mut gi: GroupIdx = [0; MAX_DIMS];
                'product: loop {
                    let (mut key, mut shard, mut pos) = (0u64, 0u64, 0u64);
                    for a in 0..n {
                        let c = axes[a].groups[gi[a] as usize].0;
                        key = key * cgrid[a] + c;
                        shard = shard * sgrid[a] + c / spec.shard_chunks[a];
                        pos = pos * spec.shard_chunks[a] + c % spec.shard_chunks[a];
                    }
                    needed.push((gi, key, shard, pos));
                    for a in (0..n).rev() {
                        gi[a] += 1;
                        if (gi[a] as usize) < axes[a].groups.len() {
                            continue 'product;
                        }
                        gi[a] = 0;
                    }
                    break;
                }
                stats.chunks += needed.len() as u64;
                stats.block_bytes += needed.len() as u64 * cb;
                let hits = if use_cache {
                    self.cache.get_many(ai as u32, needed.iter().map(|x| x.1))
                } else {
                    Vec::new()
                };
                for (i, &(groups, key, shard, pos)) in needed.iter().enumerate() {
                    if let Some(Some(b)) = hits.get(i) {
                        stats.cache_hits += 1;
                        cached.push((qi as u32, ai, groups, b.clone()));
                        continue;
                    }
                    if multi {
                        if let Some(&j) = job_of.get(&(ai as u32, key)) {
                            extra.push((jobs[j].more, qi as u32, groups));
                            jobs[j].more = (extra.len() - 1) as u32;
                            continue;
                        }
                    }
                    let fid = match shard_ids.get(&(ai, shard)) {
                        Some(&id) => id,
                        None => {
                            let mut coord = vec![0u64; n];
                            voxcast_grid::shape::c_unlinear(shard, &sgrid, &mut coord);
                            files.push(self.shard(ai, &coord)?);
                            shard_ids.insert((ai, shard), files.len() - 1);
                            files.len() - 1
                        }
                    };
                    let (off, len) = files[fid].index[pos as usize];
                    if (off, len) == (EMPTY, EMPTY) {
                        continue; // fill value: the output is already zero
                    }
                    if multi {
                        job_of.insert((ai as u32, key), jobs.len());
                    }
                    jobs.push(Job {
                        array: ai,
                        query: qi as u32,
                        groups,
                        more: NO_MORE,
                        chunk_key: key,
                        file: fid,
                        offset: off,
                        len,
                    });
                }
                per_array.push(axes);
            }
            per_query.push(per_array);
        }

        // 2. Storage order, 3. coalesced reads.
        jobs.sort_unstable_by_key(|j| (j.file, j.offset));
        let ranges: Vec<ByteRange> = jobs
            .iter()
            .map(|j| ByteRange {
                file: j.file,
                offset: j.offset,
                len: j.len,
            })
            .collect();
        stats.runs = count_runs(&ranges);
        let direct_all = files
            .iter()
            .all(|f| f.file.as_ref().is_none_or(|r| r.direct));
        let mut policy = self.options.policy;
        if !direct_all {
            policy.align = 1;
        }
        let reads = coalesce(&ranges, &policy);
        stats.requests = reads.len() as u64;
        stats.bytes_read = reads.iter().map(|r| r.len).sum();
        for (ai, spec) in self.arrays.iter().enumerate() {
            let mut a = ArrayIo {
                name: spec.name.clone(),
                ..Default::default()
            };
            for r in reads.iter().filter(|r| jobs[r.first].array == ai) {
                a.bytes_read += r.len;
                a.requests += 1;
            }
            a.chunks = jobs.iter().filter(|j| j.array == ai).count() as u64;
            a.runs = count_runs(
                &ranges
                    .iter()
                    .zip(&jobs)
                    .filter(|(_, j)| j.array == ai)
                    .map(|(r, _)| *r)
                    .collect::<Vec<_>>(),
            );
            if a.chunks > 0 {
                stats.per_array.push(a);
            }
        }
        stats.plan_secs = t0.elapsed().as_secs_f64();

        // 4. Read, cache, scatter — in flight together.
        let shared: Vec<SharedOut> = queries
            .iter_mut()
            .map(|(_, out)| SharedOut::new(out))
            .collect();
        let scatter = |query: u32, array: usize, groups: &GroupIdx, bytes: &[u8]| -> Result<()> {
            let mut axes: [&AxisOffsets; MAX_DIMS] = [&EMPTY_OFFSETS; MAX_DIMS];
            let pa = &per_query[query as usize][array];
            for a in 0..n {
                axes[a] = &pa[a].groups[groups[a] as usize].1;
            }
            // SAFETY: every element of one output belongs to exactly one (array, chunk), and each
            // (output, chunk) pair is scattered once, so concurrent scatters write disjoint
            // bytes; the outputs outlive the pool scope below.
            let ok = unsafe { copy_into_shared(bytes, shared[query as usize], &axes[..n], item) };
            if ok {
                Ok(())
            } else {
                Err(StoreError::invalid(format!(
                    "internal: chunk of {} does not fit the query",
                    self.arrays[array].name
                )))
            }
        };
        let parallel_scatter = stats.bytes_read >= PARALLEL_SCATTER_BYTES;
        // A read's chunks: scatter them, and hand them to the cache.
        let finish = |r: &crate::plan::Read, buf: AlignedBuf| -> Result<()> {
            let shard = &files[r.file];
            let buf = Arc::new(buf);
            let one = |j: &Job| -> Result<Option<((u32, u64), Block)>> {
                let start = (j.offset - r.offset) as usize;
                let end = start + j.len as usize;
                if j.offset + j.len > shard.data_end || end > buf.len() {
                    return Err(StoreError::corrupt(
                        &shard.path,
                        "chunk extends past the end of the file",
                    ));
                }
                let bytes = &buf.as_slice()[start..end];
                scatter(j.query, j.array, &j.groups, bytes)?;
                let mut more = j.more;
                while more != NO_MORE {
                    let (next, q, g) = &extra[more as usize];
                    scatter(*q, j.array, g, bytes)?;
                    more = *next;
                }
                if !use_cache {
                    return Ok(None);
                }
                // The cache must charge what a block keeps alive. A block sharing the read's
                // buffer keeps all of it (gap bytes merged into the read, and chunks evicted
                // before it): only the chunk that is most of its read shares it, charged the
                // whole buffer; the others get buffers of their own (a copy, charged exactly).
                let block = if 2 * j.len > r.len {
                    Block {
                        buf: buf.clone(),
                        offset: start,
                        len: j.len as usize,
                        charge: buf.footprint(),
                    }
                } else {
                    let mut own = self.buffers.take(bytes.len());
                    own.as_mut_slice()[..bytes.len()].copy_from_slice(bytes);
                    let charge = own.footprint();
                    Block {
                        buf: Arc::new(own),
                        offset: 0,
                        len: bytes.len(),
                        charge,
                    }
                };
                Ok(Some(((j.array as u32, j.chunk_key), block)))
            };
            let chunks = &jobs[r.first..r.last];
            // The ring reaps completions on one thread: in large plans a read's chunks are
            // scattered by the whole pool (its other reads stay in flight meanwhile), else one
            // core copied a whole-volume read (1 GiB from a component store, warm cache:
            // 2.35–2.8 → 1.9–2.05 s; zorder 0.74–2.6 → 0.61–1.66 s). Not in small plans: the
            // ring thread then reaps late, and cold 1024² slices took 10–20 % longer.
            let fresh: Vec<_> = if parallel_scatter && chunks.len() >= PARALLEL_SCATTER_CHUNKS {
                chunks.par_iter().map(one).collect::<Result<_>>()?
            } else {
                chunks.iter().map(one).collect::<Result<_>>()?
            };
            if use_cache {
                self.cache
                    .insert_many(fresh.into_iter().flatten().collect());
            }
            Ok(())
        };
        let read_one = |r: &crate::plan::Read| -> Result<()> {
            let shard = &files[r.file];
            let buf = shard.read_file()?.read_into(
                self.buffers.take(r.len as usize),
                r.offset,
                &shard.path,
            )?;
            finish(r, buf)
        };
        let scatter_one = |(q, a, g, b): &(_, _, _, Block)| scatter(*q, *a, g, b.bytes());
        let scatter_cached = || cached.par_iter().try_for_each(scatter_one);
        if reads.len() + cached.len() <= 1 {
            // One read: waking the pool costs more than it saves.
            reads.iter().try_for_each(read_one)?;
            cached.iter().try_for_each(scatter_one)?;
        } else if !self.read_through_ring(&reads, &files, &finish, &scatter_cached)? {
            self.io.pool.install(|| -> Result<()> {
                reads.par_iter().try_for_each(read_one)?;
                scatter_cached()
            })?;
        }
        stats.elapsed_secs = t0.elapsed().as_secs_f64();
        stats.modelled_secs = Some(
            self.options
                .profile
                .model_secs(stats.bytes_read, stats.requests),
        );
        let uncached_bytes: u64 = jobs.iter().map(|j| j.len).sum();
        stats.hdd_secs = HddModel::default().model_secs(uncached_bytes, stats.runs);
        *self.last_io.lock().unwrap_or_else(|p| p.into_inner()) = stats;
        Ok(())
    }
}
