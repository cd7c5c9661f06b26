//! Streaming conversion: the field arrives tile by tile (any order), each tile holds whole chunks of
//! every array, and each chunk goes straight to its final offset in its shard file (uncompressed
//! chunks have known offsets, so the shard index is written first). Memory is one tile plus one
//! chunk per thread. The store is built under a temporary name and renamed into place by
//! [`StoreWriter::finish`]; until then no valid store exists at the destination.

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use rayon::prelude::*;
use voxcast_grid::shape::{c_linear, c_strides, for_each_coord, num_elements};

use crate::array_spec::ArraySpec;
use crate::dtype::DataType;
use crate::error::{Result, StoreError};
use crate::layout::{self, LayoutPlan};
use crate::strided::{copy_nd, AxisOffsets};
use crate::zarr::metadata::{array_json, group_json, StoreMeta, FORMAT_VERSION};
use crate::zarr::shard_index::{self, EMPTY};

/// What the caller says about the field besides its data.
#[derive(Debug, Clone)]
pub struct FieldInfo {
    pub shape: Vec<u64>,
    pub dtype: DataType,
    pub dims: Vec<String>,
    pub spacing: Vec<f64>,
    pub origin: Vec<f64>,
    pub source: Option<String>,
}

/// Rank tables by (array, in-bounds shard extent): edge shards have their own.
type RankTables = HashMap<(usize, Vec<u64>), Arc<Vec<u64>>>;

#[derive(Debug)]
pub struct StoreWriter {
    final_path: PathBuf,
    tmp_path: PathBuf,
    info: FieldInfo,
    plan: LayoutPlan,
    tile: Vec<u64>,
    overwrite: bool,
    ranks: Mutex<RankTables>,
    range: Mutex<Option<(f64, f64)>>,
    tiles_done: Mutex<Vec<bool>>,
    finished: bool,
}

/// Swaps the directory entries `a` and `b` in one step (Linux `renameat2(RENAME_EXCHANGE)`);
/// false where the system or filesystem does not offer it (the caller renames twice).
fn exchange(a: &Path, b: &Path) -> bool {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::ffi::OsStrExt;
        let (Ok(ca), Ok(cb)) = (
            std::ffi::CString::new(a.as_os_str().as_bytes()),
            std::ffi::CString::new(b.as_os_str().as_bytes()),
        ) else {
            return false;
        };
        // SAFETY: two valid NUL-terminated paths, relative to the working directory.
        let rc = unsafe {
            libc::renameat2(
                libc::AT_FDCWD,
                ca.as_ptr(),
                libc::AT_FDCWD,
                cb.as_ptr(),
                libc::RENAME_EXCHANGE,
            )
        };
        rc == 0
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = (a, b);
        false
    }
}

/// A store id unique in practice: time, process and address entropy through SipHash.
fn new_store_id() -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    h.write_u128(nanos);
    h.write_u32(std::process::id());
    format!("{:016x}{:08x}", h.finish(), std::process::id())
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    let f = File::create(path).map_err(|e| StoreError::io(path, e))?;
    f.write_all_at(bytes, 0)
        .map_err(|e| StoreError::io(path, e))?;
    f.sync_all().map_err(|e| StoreError::io(path, e))
}

impl StoreWriter {
    /// Starts a store at `path`. Fails if `path` exists and `overwrite` is false.
    pub fn create(
        path: &Path,
        info: FieldInfo,
        plan: LayoutPlan,
        memory_bytes: u64,
        overwrite: bool,
    ) -> Result<StoreWriter> {
        let n = info.shape.len();
        if info.dims.len() != n || info.spacing.len() != n || info.origin.len() != n {
            return Err(StoreError::invalid(format!(
                "dims, spacing and origin need {n} entries for shape {:?}",
                info.shape
            )));
        }
        // Metadata must round-trip through JSON (NaN would become null) and describe a grid.
        if let Some((a, s)) = info
            .spacing
            .iter()
            .enumerate()
            .find(|(_, s)| !(s.is_finite() && **s > 0.0))
        {
            return Err(StoreError::invalid(format!(
                "spacing[{a}] = {s}: a spacing must be finite and > 0"
            )));
        }
        if let Some((a, o)) = info.origin.iter().enumerate().find(|(_, o)| !o.is_finite()) {
            return Err(StoreError::invalid(format!(
                "origin[{a}] = {o}: an origin must be finite"
            )));
        }
        let mut seen = std::collections::HashSet::new();
        if !info
            .dims
            .iter()
            .all(|d| !d.is_empty() && seen.insert(d.clone()))
        {
            return Err(StoreError::invalid(format!(
                "dims {:?} must be distinct, non-empty names",
                info.dims
            )));
        }
        if path.exists() && !overwrite {
            return Err(StoreError::Exists {
                path: path.to_path_buf(),
            });
        }
        let name = path.file_name().ok_or_else(|| {
            StoreError::invalid(format!("{}: not a valid store path", path.display()))
        })?;
        let parent = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !parent.is_dir() {
            return Err(StoreError::NotFound {
                path: parent,
                what: "parent directory of the store".into(),
            });
        }
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let tmp_path = parent.join(format!(
            ".{}.voxcast-tmp-{}-{nanos}",
            name.to_string_lossy(),
            std::process::id()
        ));
        std::fs::create_dir(&tmp_path).map_err(|e| StoreError::io(&tmp_path, e))?;
        // Half the budget for the tile: the source library may hold a copy while it is handed over.
        let tile = layout::tile_shape(&info.shape, info.dtype, &plan.arrays, memory_bytes / 2);
        let tiles: u64 = info
            .shape
            .iter()
            .zip(&tile)
            .map(|(&s, &t)| s.div_ceil(t))
            .product();
        let w = StoreWriter {
            final_path: path.to_path_buf(),
            tmp_path,
            info,
            plan,
            tile,
            overwrite,
            ranks: Mutex::new(HashMap::new()),
            range: Mutex::new(None),
            tiles_done: Mutex::new(vec![false; tiles as usize]),
            finished: false,
        };
        w.create_shards()?;
        Ok(w)
    }

    /// Shape of the tiles [`write_tile`](Self::write_tile) expects (edge tiles are cut by the field).
    pub fn tile_shape(&self) -> &[u64] {
        &self.tile
    }

    pub fn arrays(&self) -> &[ArraySpec] {
        &self.plan.arrays
    }

    fn rank_table(&self, array: usize, extent: &[u64]) -> Arc<Vec<u64>> {
        let key = (array, extent.to_vec());
        let mut g = self.ranks.lock().unwrap_or_else(|p| p.into_inner());
        g.entry(key)
            .or_insert_with(|| Arc::new(self.plan.arrays[array].order.rank_table(extent)))
            .clone()
    }

    fn create_shards(&self) -> Result<()> {
        for (ai, spec) in self.plan.arrays.iter().enumerate() {
            let cb = spec.chunk_bytes();
            let mut result = Ok(());
            for_each_coord(&spec.shard_grid(), |shard| {
                if result.is_err() {
                    return;
                }
                result = (|| {
                    let path = spec.shard_path(&self.tmp_path, shard);
                    if let Some(dir) = path.parent() {
                        std::fs::create_dir_all(dir).map_err(|e| StoreError::io(dir, e))?;
                    }
                    let extent = spec.shard_extent(shard);
                    let ranks = self.rank_table(ai, &extent);
                    let mut entries = vec![(EMPTY, EMPTY); spec.chunks_per_shard() as usize];
                    for_each_coord(&extent, |c| {
                        let rank = ranks[c_linear(c, &extent) as usize];
                        entries[c_linear(c, &spec.shard_chunks) as usize] = (rank * cb, cb);
                    });
                    let data_len = num_elements(&extent) * cb;
                    let f = File::create(&path).map_err(|e| StoreError::io(&path, e))?;
                    f.set_len(data_len).map_err(|e| StoreError::io(&path, e))?;
                    f.write_all_at(&shard_index::encode(&entries), data_len)
                        .map_err(|e| StoreError::io(&path, e))?;
                    Ok(())
                })();
            });
            result?;
        }
        Ok(())
    }

    /// Writes the tile whose first voxel is `origin` (a multiple of the tile shape) and whose shape is
    /// the tile shape cut by the field; `data` is that box in C order, native-endian elements.
    pub fn write_tile(&self, origin: &[u64], data: &[u8]) -> Result<()> {
        let n = self.info.shape.len();
        if origin.len() != n {
            return Err(StoreError::invalid(format!(
                "tile origin {origin:?} must have {n} coordinates"
            )));
        }
        let mut tshape = vec![0u64; n];
        let mut tindex = vec![0u64; n];
        for a in 0..n {
            if !origin[a].is_multiple_of(self.tile[a]) || origin[a] >= self.info.shape[a] {
                return Err(StoreError::invalid(format!(
                    "tile origin {origin:?} is not on the tile grid {:?}",
                    self.tile
                )));
            }
            tshape[a] = self.tile[a].min(self.info.shape[a] - origin[a]);
            tindex[a] = origin[a] / self.tile[a];
        }
        let item = self.info.dtype.size();
        let expect = num_elements(&tshape) as usize * item;
        if data.len() != expect {
            return Err(StoreError::invalid(format!(
                "tile at {origin:?} has {} bytes, expected {expect} for shape {tshape:?} of {}",
                data.len(),
                self.info.dtype.zarr_name()
            )));
        }
        let tgrid: Vec<u64> = self
            .info
            .shape
            .iter()
            .zip(&self.tile)
            .map(|(&s, &t)| s.div_ceil(t))
            .collect();
        let tl = c_linear(&tindex, &tgrid) as usize;

        // Value range, in parallel slices.
        let dtype = self.info.dtype;
        let piece = (1usize << 22) / item * item;
        let r = data
            .par_chunks(piece.max(item))
            .filter_map(|c| dtype.value_range(c))
            .reduce_with(|a, b| (a.0.min(b.0), a.1.max(b.1)));
        if let Some((lo, hi)) = r {
            let mut g = self.range.lock().unwrap_or_else(|p| p.into_inner());
            *g = Some(g.map_or((lo, hi), |(a, b)| (a.min(lo), b.max(hi))));
        }

        let tstrides: Vec<usize> = c_strides(&tshape)
            .iter()
            .map(|&s| s as usize * item)
            .collect();
        for (ai, spec) in self.plan.arrays.iter().enumerate() {
            self.write_array_tile(ai, spec, origin, &tshape, &tstrides, data)?;
        }
        let mut done = self.tiles_done.lock().unwrap_or_else(|p| p.into_inner());
        done[tl] = true;
        Ok(())
    }

    fn write_array_tile(
        &self,
        ai: usize,
        spec: &ArraySpec,
        origin: &[u64],
        tshape: &[u64],
        tstrides: &[usize],
        data: &[u8],
    ) -> Result<()> {
        let n = spec.ndim();
        let item = spec.dtype.size();
        let cb = spec.chunk_bytes();
        // Array-index range of this tile, then the chunks it holds.
        let mut groups: Vec<Vec<u64>> = Vec::with_capacity(n);
        for a in 0..n {
            let m = spec.maps[a];
            let lo = m.first_at_or_after(origin[a]).min(spec.shape[a]);
            let hi = m
                .first_at_or_after(origin[a] + tshape[a])
                .min(spec.shape[a]);
            if lo >= hi {
                return Ok(());
            }
            let c = spec.chunk[a];
            if !lo.is_multiple_of(c) || (!hi.is_multiple_of(c) && hi != spec.shape[a]) {
                return Err(StoreError::invalid(format!(
                    "internal: tile at {origin:?} does not hold whole chunks of {} along axis {a}",
                    spec.name
                )));
            }
            groups.push((lo / c..hi.div_ceil(c)).collect());
        }
        let mut chunks: Vec<Vec<u64>> = Vec::new();
        let gshape: Vec<u64> = groups.iter().map(|g| g.len() as u64).collect();
        for_each_coord(&gshape, |c| {
            chunks.push((0..n).map(|a| groups[a][c[a] as usize]).collect())
        });

        // Open each shard touched once.
        let mut shard_ids: HashMap<Vec<u64>, usize> = HashMap::new();
        let mut files: Vec<(File, PathBuf, Vec<u64>)> = Vec::new();
        let mut located = Vec::with_capacity(chunks.len());
        for ch in &chunks {
            let (shard, _) = spec.locate_chunk(ch);
            let id = match shard_ids.get(&shard) {
                Some(&id) => id,
                None => {
                    let path = spec.shard_path(&self.tmp_path, &shard);
                    let f = OpenOptions::new()
                        .write(true)
                        .open(&path)
                        .map_err(|e| StoreError::io(&path, e))?;
                    files.push((f, path, spec.shard_extent(&shard)));
                    shard_ids.insert(shard.clone(), files.len() - 1);
                    files.len() - 1
                }
            };
            located.push((ch.clone(), shard, id));
        }
        let cstrides: Vec<usize> = c_strides(&spec.chunk)
            .iter()
            .map(|&s| s as usize * item)
            .collect();
        located
            .par_iter()
            .try_for_each(|(ch, shard, id)| -> Result<()> {
                let mut axes = Vec::with_capacity(n);
                for a in 0..n {
                    let m = spec.maps[a];
                    let a0 = ch[a] * spec.chunk[a];
                    let a1 = (a0 + spec.chunk[a]).min(spec.shape[a]);
                    let mut off = AxisOffsets::default();
                    for (local, ai_) in (a0..a1).enumerate() {
                        off.src
                            .push((m.to_field(ai_) - origin[a]) as usize * tstrides[a]);
                        off.dst.push(local * cstrides[a]);
                    }
                    axes.push(off);
                }
                let mut buf = vec![0u8; cb as usize];
                let refs: Vec<&AxisOffsets> = axes.iter().collect();
                if !copy_nd(data, &mut buf, &refs, item) {
                    return Err(StoreError::invalid(format!(
                        "internal: chunk {ch:?} of {} leaves its tile",
                        spec.name
                    )));
                }
                let (file, path, extent) = &files[*id];
                let local: Vec<u64> = ch
                    .iter()
                    .zip(shard)
                    .zip(&spec.shard_chunks)
                    .map(|((&c, &s), &sc)| c - s * sc)
                    .collect();
                let rank = self.rank_table(ai, extent)[c_linear(&local, extent) as usize];
                file.write_all_at(&buf, rank * cb)
                    .map_err(|e| StoreError::io(path, e))
            })
    }

    /// Completes the store: checks every tile arrived, writes metadata, syncs, renames into place.
    pub fn finish(mut self) -> Result<PathBuf> {
        {
            let done = self.tiles_done.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(missing) = done.iter().position(|&d| !d) {
                return Err(StoreError::invalid(format!(
                    "conversion incomplete: tile {missing} of {} was never written",
                    done.len()
                )));
            }
        }
        for spec in &self.plan.arrays {
            let dir = self.tmp_path.join(&spec.name);
            let doc = array_json(spec, &self.info.dims);
            write_file(
                &dir.join("zarr.json"),
                serde_json::to_string_pretty(&doc)
                    .unwrap_or_default()
                    .as_bytes(),
            )?;
            let mut result = Ok(());
            for_each_coord(&spec.shard_grid(), |shard| {
                if result.is_ok() {
                    let p = spec.shard_path(&self.tmp_path, shard);
                    result = File::open(&p)
                        .and_then(|f| f.sync_all())
                        .map_err(|e| StoreError::io(&p, e));
                }
            });
            result?;
        }
        let range = *self.range.lock().unwrap_or_else(|p| p.into_inner());
        let meta = StoreMeta {
            format_version: FORMAT_VERSION,
            dims: self.info.dims.clone(),
            shape: self.info.shape.clone(),
            dtype: self.info.dtype.zarr_name().into(),
            spacing: self.info.spacing.clone(),
            origin: self.info.origin.clone(),
            value_range: range.map(|(a, b)| [a, b]),
            layout: self.plan.description.clone(),
            arrays: self.plan.arrays.iter().map(|a| a.name.clone()).collect(),
            interleave: self.plan.interleave.clone(),
            source: self.info.source.clone(),
            store_id: Some(new_store_id()),
        };
        // The group document is written last: a directory without it is not a store.
        let doc = group_json(&meta);
        write_file(
            &self.tmp_path.join("zarr.json"),
            serde_json::to_string_pretty(&doc)
                .unwrap_or_default()
                .as_bytes(),
        )?;
        let (mut trash, mut exchanged) = (None, false);
        if self.final_path.exists() {
            if !self.overwrite {
                return Err(StoreError::Exists {
                    path: self.final_path.clone(),
                });
            }
            // One atomic exchange where the filesystem has it: readers never find the path
            // missing, and a kill leaves the old store or the new one in place. The old one then
            // sits at the temporary name (unique to this conversion) and is removed.
            if exchange(&self.tmp_path, &self.final_path) {
                trash = Some(self.tmp_path.clone());
                exchanged = true;
            } else {
                let mut name = self.tmp_path.clone().into_os_string();
                name.push(".old");
                let t = PathBuf::from(name);
                std::fs::rename(&self.final_path, &t)
                    .map_err(|e| StoreError::io(&self.final_path, e))?;
                trash = Some(t);
            }
        }
        if !exchanged {
            std::fs::rename(&self.tmp_path, &self.final_path)
                .map_err(|e| StoreError::io(&self.final_path, e))?;
        }
        self.finished = true;
        if let Some(t) = trash {
            let _ = if t.is_dir() {
                std::fs::remove_dir_all(&t)
            } else {
                std::fs::remove_file(&t)
            };
        }
        if let Some(parent) = self.final_path.parent() {
            if let Ok(d) = File::open(if parent.as_os_str().is_empty() {
                Path::new(".")
            } else {
                parent
            }) {
                let _ = d.sync_all();
            }
        }
        Ok(self.final_path.clone())
    }

    /// Abandons the conversion and removes the temporary directory.
    pub fn abort(mut self) {
        self.cleanup();
    }

    fn cleanup(&mut self) {
        if !self.finished {
            let _ = std::fs::remove_dir_all(&self.tmp_path);
            self.finished = true;
        }
    }
}

impl Drop for StoreWriter {
    fn drop(&mut self) {
        self.cleanup();
    }
}
