//! One stored array: its shape, inner chunks, shards, chunk order inside shards, and how its axes map
//! back to the field's axes.

use std::path::{Path, PathBuf};

use voxcast_grid::shape::{c_linear, div_ceil, num_elements};
use voxcast_grid::{AxisMap, ChunkOrder};

use crate::dtype::DataType;

/// Most inner chunks voxcast puts in one shard: readers that re-read the index per call (zarr-python,
/// tensorstore) pay 16 bytes per chunk each time.
pub const MAX_CHUNKS_PER_SHARD: u64 = 1 << 20;

#[derive(Debug, Clone, PartialEq)]
pub struct ArraySpec {
    /// Path of the array inside the store group, e.g. `c010` or `data`.
    pub name: String,
    pub dtype: DataType,
    /// Array shape (numpy order).
    pub shape: Vec<u64>,
    /// Inner chunk shape (the supercell).
    pub chunk: Vec<u64>,
    /// Shard shape counted in inner chunks.
    pub shard_chunks: Vec<u64>,
    /// Order of the inner chunks inside each shard file.
    pub order: ChunkOrder,
    /// Per array axis, how its indices map to the field axis of the same position.
    pub maps: Vec<AxisMap>,
    /// The C-CODE label for component arrays.
    pub code: Option<String>,
}

impl ArraySpec {
    pub fn ndim(&self) -> usize {
        self.shape.len()
    }

    pub fn chunk_elements(&self) -> u64 {
        num_elements(&self.chunk)
    }

    pub fn chunk_bytes(&self) -> u64 {
        self.chunk_elements() * self.dtype.size() as u64
    }

    /// Number of inner chunks along each axis of the whole array.
    pub fn chunk_grid(&self) -> Vec<u64> {
        self.shape
            .iter()
            .zip(&self.chunk)
            .map(|(&s, &c)| div_ceil(s, c))
            .collect()
    }

    /// Number of shards along each axis.
    pub fn shard_grid(&self) -> Vec<u64> {
        self.chunk_grid()
            .iter()
            .zip(&self.shard_chunks)
            .map(|(&g, &s)| div_ceil(g, s))
            .collect()
    }

    /// Shard shape in elements (the Zarr `chunk_grid` chunk shape).
    pub fn shard_shape(&self) -> Vec<u64> {
        self.chunk
            .iter()
            .zip(&self.shard_chunks)
            .map(|(&c, &s)| c * s)
            .collect()
    }

    pub fn chunks_per_shard(&self) -> u64 {
        num_elements(&self.shard_chunks)
    }

    /// In-bounds chunks along each axis of the shard at `shard` (edge shards hold fewer).
    pub fn shard_extent(&self, shard: &[u64]) -> Vec<u64> {
        let grid = self.chunk_grid();
        (0..self.ndim())
            .map(|a| {
                let lo = shard[a] * self.shard_chunks[a];
                (grid[a] - lo).min(self.shard_chunks[a])
            })
            .collect()
    }

    /// Size of the shard file at `shard`: its chunks, then its index.
    pub fn shard_file_len(&self, shard: &[u64]) -> u64 {
        num_elements(&self.shard_extent(shard)) * self.chunk_bytes()
            + crate::zarr::shard_index::encoded_len(self.chunks_per_shard())
    }

    /// Path of the shard file at `shard` (Zarr default key encoding, `/` separator).
    pub fn shard_path(&self, root: &Path, shard: &[u64]) -> PathBuf {
        let mut p = root.join(&self.name).join("c");
        for s in shard {
            p.push(s.to_string());
        }
        p
    }

    /// Splits a chunk coordinate into (shard coordinate, C-order index of the chunk inside its shard
    /// over the full shard shape — the shard index position).
    pub fn locate_chunk(&self, chunk: &[u64]) -> (Vec<u64>, u64) {
        let shard: Vec<u64> = chunk
            .iter()
            .zip(&self.shard_chunks)
            .map(|(&c, &s)| c / s)
            .collect();
        let inner: Vec<u64> = chunk
            .iter()
            .zip(&self.shard_chunks)
            .map(|(&c, &s)| c % s)
            .collect();
        (shard, c_linear(&inner, &self.shard_chunks))
    }

    /// Checks internal consistency (shapes line up, order is valid).
    pub fn validate(&self) -> Result<(), String> {
        let n = self.ndim();
        if self.chunk.len() != n || self.shard_chunks.len() != n || self.maps.len() != n {
            return Err(format!(
                "array {}: rank mismatch between shape, chunks, shards and maps",
                self.name
            ));
        }
        if self.chunk.contains(&0) || self.shard_chunks.contains(&0) {
            return Err(format!(
                "array {}: chunk and shard shapes must be positive",
                self.name
            ));
        }
        self.order
            .validate(n)
            .map_err(|e| format!("array {}: {e}", self.name))?;
        if self.chunks_per_shard() > MAX_CHUNKS_PER_SHARD * 4 {
            return Err(format!(
                "array {}: {} chunks per shard is too many",
                self.name,
                self.chunks_per_shard()
            ));
        }
        Ok(())
    }
}
