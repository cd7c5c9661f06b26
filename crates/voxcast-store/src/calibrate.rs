//! `voxcast calibrate`: measures the device once — random 4 KiB reads per second at a few queue
//! depths, and streaming bandwidth — on a scratch file in the directory where stores will live.

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::Path;
use std::time::Instant;

use crate::device_model::DeviceProfile;
use crate::error::{Result, StoreError};
use crate::io::{BufferPool, IoPool, ReadFile};

/// Calibration settings.
#[derive(Debug, Clone)]
pub struct CalibrateOptions {
    /// Scratch file size; larger than any device cache in front of the disk is best.
    pub file_bytes: u64,
    pub depths: Vec<u32>,
    /// Time spent per queue depth.
    pub secs_per_depth: f64,
    /// The queue depth the reader will use.
    pub queue_depth: u32,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        CalibrateOptions {
            file_bytes: 1 << 30,
            depths: vec![1, 4, 8, 16, 32],
            secs_per_depth: 0.5,
            queue_depth: 32,
        }
    }
}

fn drop_from_page_cache(f: &File) {
    use std::os::fd::AsRawFd;
    // SAFETY: a plain syscall on an open descriptor.
    unsafe {
        libc::posix_fadvise(f.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED);
    }
}

fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Runs the calibration in `dir` and returns the profile (the scratch file is removed).
pub fn calibrate(dir: &Path, opts: &CalibrateOptions) -> Result<DeviceProfile> {
    if !dir.is_dir() {
        return Err(StoreError::NotFound {
            path: dir.to_path_buf(),
            what: "calibration directory".into(),
        });
    }
    let path = dir.join(format!(".voxcast-calibrate-{}", std::process::id()));
    let result = run(&path, opts);
    let _ = std::fs::remove_file(&path);
    result.map(|mut p| {
        p.measured_on = Some(dir.display().to_string());
        p
    })
}

fn run(path: &Path, opts: &CalibrateOptions) -> Result<DeviceProfile> {
    let block = 4u64 << 20;
    let size = (opts.file_bytes / block).max(4) * block;
    {
        let f = File::create(path).map_err(|e| StoreError::io(path, e))?;
        let mut buf = vec![0u8; block as usize];
        let mut state = 1u64;
        for (i, b) in buf.iter_mut().enumerate() {
            if i % 8 == 0 {
                state = splitmix(&mut state);
            }
            *b = (state >> ((i % 8) * 8)) as u8;
        }
        let mut off = 0;
        while off < size {
            f.write_all_at(&buf, off)
                .map_err(|e| StoreError::io(path, e))?;
            off += block;
        }
        f.sync_all().map_err(|e| StoreError::io(path, e))?;
        drop_from_page_cache(&f);
    }
    let rf = ReadFile::open(path, true)?;
    let pages = size / 4096;
    let mut reads_per_sec = Vec::new();
    // Random 4 KiB reads through the same pool and par_iter the reader uses, so the per-read
    // cost includes its scheduling overhead, in batches until the time per depth is spent.
    for &qd in &opts.depths {
        let pool = IoPool::new(qd as usize)?;
        let buffers = BufferPool::new(64 << 20);
        let mut state = 0x1234_5678 ^ (u64::from(qd) << 32);
        // Three spells, median: single spells swing by tens of percent on a shared machine.
        let mut spells = Vec::new();
        for _ in 0..3 {
            let mut count = 0u64;
            let t0 = Instant::now();
            while t0.elapsed().as_secs_f64() < opts.secs_per_depth / 3.0 {
                let batch: Vec<u64> = (0..256).map(|_| splitmix(&mut state) % pages).collect();
                pool.pool.install(|| {
                    use rayon::prelude::*;
                    batch.par_iter().try_for_each(|&page| {
                        rf.read_into(buffers.take(4096), page * 4096, path)
                            .map(drop)
                    })
                })?;
                count += batch.len() as u64;
            }
            spells.push(count as f64 / t0.elapsed().as_secs_f64());
        }
        spells.sort_by(f64::total_cmp);
        reads_per_sec.push((qd, spells[1]));
    }
    // Streaming: the reader's own reads (1 MiB, `queue_depth` in flight, through its pool) over
    // the whole file, three passes, median — one pass on a shared machine is too noisy to trust.
    let pool = IoPool::new(opts.queue_depth as usize)?;
    let buffers = BufferPool::new(256 << 20);
    let piece = 1u64 << 20;
    let offsets: Vec<u64> = (0..size / piece).map(|i| i * piece).collect();
    let mut passes = Vec::new();
    for _ in 0..3 {
        let t0 = Instant::now();
        pool.pool.install(|| {
            use rayon::prelude::*;
            offsets.par_iter().try_for_each(|&off| {
                rf.read_into(buffers.take(piece as usize), off, path)
                    .map(drop)
            })
        })?;
        passes.push(size as f64 / t0.elapsed().as_secs_f64());
    }
    passes.sort_by(f64::total_cmp);
    let bandwidth = passes[passes.len() / 2];
    Ok(DeviceProfile {
        source: if rf.direct {
            "calibrated".into()
        } else {
            "calibrated (buffered: O_DIRECT unsupported here)".into()
        },
        bandwidth_bytes_per_sec: bandwidth,
        reads_per_sec,
        queue_depth: opts.queue_depth,
        measured_on: None,
    })
}
