//! Positioned reads: O_DIRECT where the filesystem allows it (no readahead pulling extra bytes, no
//! page cache), several reads in flight on a dedicated pool.

use std::fs::{File, OpenOptions};
use std::os::unix::fs::{FileExt, OpenOptionsExt};
use std::path::Path;
use std::sync::Arc;

use crate::error::{Result, StoreError};

/// Writes `bytes` to `path` whole or not at all: a temporary name of its own beside it (one per
/// writer, so threads or processes writing the same file at once never share one), synced, then
/// renamed over `path`; the parent directory is created. Readers see the old file or the new
/// one. Files derived from a store (indexes, cached leaf ranges) are written this way.
pub fn write_file_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    use std::sync::atomic::{AtomicU64, Ordering};
    static WRITERS: AtomicU64 = AtomicU64::new(0);
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| StoreError::io(dir, e))?;
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let tmp = dir.join(format!(
        ".{name}.{}.{}.tmp",
        std::process::id(),
        WRITERS.fetch_add(1, Ordering::Relaxed)
    ));
    let written = (|| -> std::io::Result<()> {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    written.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        StoreError::io(path, e)
    })
}

/// Zeroed memory starting on a 4 KiB boundary, its size a multiple of 4 KiB (what O_DIRECT
/// needs), allocated exactly: no alignment slack, so a one-page read holds one page.
struct Pages {
    ptr: std::ptr::NonNull<u8>,
    layout: std::alloc::Layout,
}

// SAFETY: `Pages` owns its allocation exclusively (like a `Box<[u8]>`).
unsafe impl Send for Pages {}
// SAFETY: shared access is read-only through `&self`.
unsafe impl Sync for Pages {}

impl Pages {
    /// At least `len` bytes (one page for `len` = 0).
    fn zeroed(len: usize) -> Pages {
        let bytes = len.max(1).div_ceil(ALIGN) * ALIGN;
        // Read sizes are bounded by the planner's `max_read`, far below isize::MAX.
        let layout = std::alloc::Layout::from_size_align(bytes, ALIGN)
            .unwrap_or_else(|_| std::alloc::handle_alloc_error(std::alloc::Layout::new::<u8>()));
        // SAFETY: the layout has a non-zero size.
        let raw = unsafe { std::alloc::alloc_zeroed(layout) };
        let Some(ptr) = std::ptr::NonNull::new(raw) else {
            std::alloc::handle_alloc_error(layout)
        };
        Pages { ptr, layout }
    }

    fn bytes(&self) -> usize {
        self.layout.size()
    }

    fn as_slice(&self) -> &[u8] {
        // SAFETY: `ptr` points to `bytes()` initialised (zeroed, then written) bytes we own.
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.bytes()) }
    }

    fn as_mut_slice(&mut self) -> &mut [u8] {
        // SAFETY: as above, and `&mut self` makes the access exclusive.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.as_ptr(), self.bytes()) }
    }
}

impl Drop for Pages {
    fn drop(&mut self) {
        // SAFETY: allocated in `zeroed` with this very layout.
        unsafe { std::alloc::dealloc(self.ptr.as_ptr(), self.layout) }
    }
}

impl std::fmt::Debug for Pages {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Pages({} bytes)", self.bytes())
    }
}

/// A read buffer whose data starts on a 4 KiB boundary (O_DIRECT needs aligned memory). Buffers
/// taken from a [`BufferPool`] go back to it when dropped, so steady reading does not fault in
/// fresh pages for every query.
#[derive(Debug)]
pub struct AlignedBuf {
    storage: Option<Pages>,
    len: usize,
    pool: Option<Arc<BufferPool>>,
}

pub const ALIGN: usize = 4096;

impl AlignedBuf {
    /// A zeroed buffer outside any pool.
    pub fn new(len: usize) -> Self {
        AlignedBuf {
            storage: Some(Pages::zeroed(len)),
            len,
            pool: None,
        }
    }

    pub fn as_slice(&self) -> &[u8] {
        match &self.storage {
            Some(p) => &p.as_slice()[..self.len],
            None => &[],
        }
    }

    pub fn as_mut_slice(&mut self) -> &mut [u8] {
        match &mut self.storage {
            Some(p) => &mut p.as_mut_slice()[..self.len],
            None => &mut [],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Bytes of memory this buffer holds (its length rounded up to its size class): what a
    /// cache holding it must charge.
    pub fn footprint(&self) -> usize {
        self.storage.as_ref().map_or(0, |p| p.bytes())
    }
}

impl Drop for AlignedBuf {
    fn drop(&mut self) {
        if let (Some(pool), Some(pages)) = (self.pool.take(), self.storage.take()) {
            pool.put(pages);
        }
    }
}

/// Recycles read buffers by size class (whole pages up to 64 KiB, powers of two above),
/// holding at most `max_bytes` idle.
#[derive(Debug)]
pub struct BufferPool {
    /// Idle buffers per size class, and their total bytes.
    free: std::sync::Mutex<(Vec<Vec<Pages>>, usize)>,
    max_bytes: usize,
}

impl BufferPool {
    pub fn new(max_bytes: usize) -> Arc<Self> {
        Arc::new(BufferPool {
            free: std::sync::Mutex::new((Vec::new(), 0)),
            max_bytes,
        })
    }

    /// Size class of a buffer of `len` bytes: pages up to 16 of them (a one-page read holds
    /// one page), then powers of two.
    fn class(len: usize) -> usize {
        let pages = len.max(1).div_ceil(ALIGN);
        if pages <= 16 {
            pages * ALIGN
        } else {
            pages.next_power_of_two() * ALIGN
        }
    }

    fn slot(class: usize) -> usize {
        let pages = class / ALIGN;
        if pages <= 16 {
            pages - 1
        } else {
            11 + pages.trailing_zeros() as usize // 32 pages -> 16, 64 -> 17, ...
        }
    }

    /// A buffer of `len` bytes; its contents are unspecified (callers overwrite them).
    pub fn take(self: &Arc<Self>, len: usize) -> AlignedBuf {
        let class = Self::class(len);
        let slot = Self::slot(class);
        let reused = {
            let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
            let (lists, held) = &mut *free;
            let got = lists.get_mut(slot).and_then(Vec::pop);
            if let Some(p) = &got {
                *held -= p.bytes();
            }
            got
        };
        AlignedBuf {
            storage: Some(reused.unwrap_or_else(|| Pages::zeroed(class))),
            len,
            pool: Some(self.clone()),
        }
    }

    fn put(&self, pages: Pages) {
        let slot = Self::slot(pages.bytes());
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        let (lists, held) = &mut *free;
        if *held + pages.bytes() <= self.max_bytes {
            if lists.len() <= slot {
                lists.resize_with(slot + 1, Vec::new);
            }
            *held += pages.bytes();
            lists[slot].push(pages);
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

/// How a store's reads are issued.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum IoBackend {
    /// io_uring where the kernel allows it, else the thread pool.
    #[default]
    Auto,
    /// `queue_depth` threads, one `pread` each.
    Threads,
    /// io_uring only (an error where the kernel refuses it).
    Uring,
}

impl IoBackend {
    pub fn parse(name: &str) -> Result<IoBackend> {
        match name {
            "auto" => Ok(IoBackend::Auto),
            "threads" => Ok(IoBackend::Threads),
            "io_uring" => Ok(IoBackend::Uring),
            other => Err(StoreError::invalid(format!(
                "unknown I/O backend {other:?}: choose \"auto\", \"threads\" or \"io_uring\""
            ))),
        }
    }
}

/// The reader's thread pool (`queue_depth` reads in flight), and the io_uring that replaces it
/// for whole read plans where the kernel allows one.
#[derive(Debug, Clone)]
pub struct IoPool {
    pub pool: Arc<rayon::ThreadPool>,
    pub queue_depth: usize,
    #[cfg(target_os = "linux")]
    pub ring: Option<Arc<crate::io_ring::ReadRing>>,
}

impl IoPool {
    pub fn new(queue_depth: usize) -> Result<IoPool> {
        Self::with_backend(queue_depth, IoBackend::Threads)
    }

    pub fn with_backend(queue_depth: usize, backend: IoBackend) -> Result<IoPool> {
        let queue_depth = queue_depth.clamp(1, 256);
        #[cfg(target_os = "linux")]
        let ring = match backend {
            IoBackend::Threads => None,
            IoBackend::Auto => crate::io_ring::ReadRing::new(queue_depth).map(Arc::new),
            IoBackend::Uring => Some(Arc::new(
                crate::io_ring::ReadRing::new(queue_depth).ok_or_else(|| {
                    StoreError::invalid("io_uring is not available on this system")
                })?,
            )),
        };
        #[cfg(not(target_os = "linux"))]
        if backend == IoBackend::Uring {
            return Err(StoreError::invalid("io_uring is only available on Linux"));
        }
        #[cfg(target_os = "linux")]
        let with_ring = ring.is_some();
        #[cfg(not(target_os = "linux"))]
        let with_ring = false;
        // With rings the pool only scatters cached blocks (and reads where the kernel refuses
        // one more ring): a few threads do.
        let threads = if with_ring {
            queue_depth.min(4)
        } else {
            queue_depth
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("voxcast-io-{i}"))
            .build()
            .map_err(|e| StoreError::invalid(format!("cannot start {threads} I/O threads: {e}")))?;
        Ok(IoPool {
            pool: Arc::new(pool),
            queue_depth,
            #[cfg(target_os = "linux")]
            ring,
        })
    }

    /// The backend in use: `"io_uring"` or `"threads"`.
    pub fn backend_name(&self) -> &'static str {
        #[cfg(target_os = "linux")]
        if self.ring.is_some() {
            return "io_uring";
        }
        "threads"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_classes_are_whole_pages_then_powers_of_two() {
        let cases = [
            (0, 4096),
            (1, 4096),
            (4096, 4096),
            (4097, 8192),
            (16 * 4096, 16 * 4096),
            (16 * 4096 + 1, 32 * 4096),
            (32 * 4096, 32 * 4096),
            (33 * 4096, 64 * 4096),
        ];
        for (len, class) in cases {
            assert_eq!(BufferPool::class(len), class, "len {len}");
        }
        // Distinct classes get distinct slots, in order.
        let classes: Vec<usize> = (1..=16)
            .map(|p| p * ALIGN)
            .chain((5..12).map(|k| (1 << k) * ALIGN))
            .collect();
        let slots: Vec<usize> = classes.iter().map(|&c| BufferPool::slot(c)).collect();
        assert!(slots.windows(2).all(|w| w[1] == w[0] + 1), "{slots:?}");
        assert_eq!(slots[0], 0);
    }

    #[test]
    fn buffers_are_aligned_exact_and_recycled_within_the_budget() {
        let pool = BufferPool::new(3 * 4096);
        let a = pool.take(4096);
        assert_eq!(a.as_slice().as_ptr() as usize % ALIGN, 0);
        assert_eq!(a.footprint(), 4096, "a one-page read holds one page");
        let ptr = a.as_slice().as_ptr();
        drop(a);
        let b = pool.take(100);
        assert_eq!(b.as_slice().as_ptr(), ptr, "the idle page is reused");
        assert_eq!(b.len(), 100);
        // Four pages idle would exceed the 3-page budget: the last one is freed.
        let bufs: Vec<AlignedBuf> = (0..4).map(|_| pool.take(4096)).collect();
        drop(bufs);
        drop(b);
        let held = pool.free.lock().expect("lock").1;
        assert!(held <= 3 * 4096, "{held} bytes idle");
        let big = AlignedBuf::new(5 * 4096 + 1);
        assert_eq!(big.footprint(), 6 * 4096);
        assert!(big.as_slice().iter().all(|&x| x == 0));
    }
}
