//! Positioned reads: O_DIRECT where the filesystem allows it (no readahead pulling extra bytes, no
//! page cache), several reads in flight on a dedicated pool.

use std::fs::{File, OpenOptions};
use std::os::unix::fs::{FileExt, OpenOptionsExt};
use std::path::Path;
use std::sync::Arc;

use crate::error::{Result, StoreError};

/// A read buffer whose data starts on a 4 KiB boundary (O_DIRECT needs aligned memory). Buffers
/// taken from a [`BufferPool`] go back to it when dropped, so steady reading does not fault in
/// fresh pages for every query.
#[derive(Debug)]
pub struct AlignedBuf {
    storage: Vec<u8>,
    start: usize,
    len: usize,
    pool: Option<Arc<BufferPool>>,
}

pub const ALIGN: usize = 4096;

impl AlignedBuf {
    /// A zeroed buffer outside any pool.
    pub fn new(len: usize) -> Self {
        Self::from_storage(vec![0u8; len + ALIGN], len, None)
    }

    fn from_storage(storage: Vec<u8>, len: usize, pool: Option<Arc<BufferPool>>) -> Self {
        let addr = storage.as_ptr() as usize;
        let start = (ALIGN - addr % ALIGN) % ALIGN;
        AlignedBuf {
            storage,
            start,
            len,
            pool,
        }
    }

    pub fn as_slice(&self) -> &[u8] {
        &self.storage[self.start..self.start + self.len]
    }

    pub fn as_mut_slice(&mut self) -> &mut [u8] {
        &mut self.storage[self.start..self.start + self.len]
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl Drop for AlignedBuf {
    fn drop(&mut self) {
        if let Some(pool) = self.pool.take() {
            pool.put(std::mem::take(&mut self.storage));
        }
    }
}

/// Recycles read buffers by power-of-two size class, holding at most `max_bytes` idle.
#[derive(Debug)]
pub struct BufferPool {
    free: std::sync::Mutex<Vec<Vec<u8>>>,
    max_bytes: usize,
}

impl BufferPool {
    pub fn new(max_bytes: usize) -> Arc<Self> {
        Arc::new(BufferPool {
            free: std::sync::Mutex::new(Vec::new()),
            max_bytes,
        })
    }

    fn class(len: usize) -> usize {
        (len + ALIGN).next_power_of_two().max(64 << 10)
    }

    /// A buffer of `len` bytes; its contents are unspecified (callers overwrite them).
    pub fn take(self: &Arc<Self>, len: usize) -> AlignedBuf {
        let class = Self::class(len);
        let reused = {
            let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
            free.iter()
                .position(|v| v.len() == class)
                .map(|i| free.swap_remove(i))
        };
        let storage = reused.unwrap_or_else(|| vec![0u8; class]);
        AlignedBuf::from_storage(storage, len, Some(self.clone()))
    }

    fn put(&self, storage: Vec<u8>) {
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        let held: usize = free.iter().map(Vec::len).sum();
        if held + storage.len() <= self.max_bytes {
            free.push(storage);
        }
    }
}

/// A shard file opened for reading.
#[derive(Debug)]
pub struct ReadFile {
    pub file: File,
    pub direct: bool,
    pub len: u64,
}

impl ReadFile {
    /// Opens `path`, with O_DIRECT when `direct` and the filesystem supports it.
    pub fn open(path: &Path, direct: bool) -> Result<ReadFile> {
        if direct {
            if let Ok(file) = OpenOptions::new()
                .read(true)
                .custom_flags(libc::O_DIRECT)
                .open(path)
            {
                let len = file.metadata().map_err(|e| StoreError::io(path, e))?.len();
                return Ok(ReadFile {
                    file,
                    direct: true,
                    len,
                });
            }
        }
        let file = File::open(path).map_err(|e| StoreError::io(path, e))?;
        let len = file.metadata().map_err(|e| StoreError::io(path, e))?.len();
        Ok(ReadFile {
            file,
            direct: false,
            len,
        })
    }

    /// Reads `[offset, offset + len)` into an aligned buffer; bytes past the end of the file read as 0
    /// (only alignment padding may fall there: the planner checked every chunk lies inside the file).
    pub fn read_at(&self, offset: u64, len: usize, path: &Path) -> Result<AlignedBuf> {
        self.read_into(AlignedBuf::new(len), offset, path)
    }

    /// Reads `[offset, offset + buf.len())` into `buf` (a pooled buffer); the tail past the end of
    /// the file is zeroed.
    pub fn read_into(&self, mut buf: AlignedBuf, offset: u64, path: &Path) -> Result<AlignedBuf> {
        let len = buf.len();
        let mut done = 0usize;
        let dst = buf.as_mut_slice();
        while done < len {
            match self.file.read_at(&mut dst[done..], offset + done as u64) {
                Ok(0) => break,
                Ok(n) => done += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(StoreError::io(path, e)),
            }
        }
        dst[done..].fill(0);
        Ok(buf)
    }
}

/// The reader's thread pool: `queue_depth` reads in flight.
#[derive(Debug, Clone)]
pub struct IoPool {
    pub pool: Arc<rayon::ThreadPool>,
    pub queue_depth: usize,
}

impl IoPool {
    pub fn new(queue_depth: usize) -> Result<IoPool> {
        let queue_depth = queue_depth.clamp(1, 256);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(queue_depth)
            .thread_name(|i| format!("voxcast-io-{i}"))
            .build()
            .map_err(|e| {
                StoreError::invalid(format!("cannot start {queue_depth} I/O threads: {e}"))
            })?;
        Ok(IoPool {
            pool: Arc::new(pool),
            queue_depth,
        })
    }
}
