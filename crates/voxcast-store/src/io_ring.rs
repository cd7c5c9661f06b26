//! Positioned reads through io_uring: a whole read plan submitted from one thread with
//! `depth` reads in flight.
//!
//! Why: on a virtualised flash disk a 4 KiB O_DIRECT read is cheap for the device but not for
//! the CPU when each one is a `pread` on its own thread — a syscall, a device notification, an
//! interrupt and a thread wake-up per read (measured here: 11–12 µs of CPU per read with 32
//! threads, 4 µs through the ring at the same wall time). Time-cut queries issue 10⁴ such reads,
//! and the CPU they burn is taken from triangulation. The ring batches submissions (one
//! notification per batch) and reaps completions on the submitting thread, so nothing sleeps
//! or spins per read.
//!
//! Safety rule: a buffer handed to the kernel stays owned here until its completion has been
//! reaped; every exit path (errors included) first drains the reads in flight.

use std::os::unix::io::AsRawFd;
use std::path::Path;
use std::sync::Mutex;

use io_uring::{opcode, types, IoUring};

use crate::error::{Result, StoreError};
use crate::io::{AlignedBuf, ReadFile};

/// One read of a plan.
#[derive(Debug, Clone, Copy)]
pub struct RingRead<'a> {
    pub file: &'a ReadFile,
    pub path: &'a Path,
    pub offset: u64,
    pub len: usize,
}

/// io_uring instances for a store's reads: one per plan in progress, kept idle for the next
/// (queries from several threads each get their own; a ring is a few pages of shared memory).
pub struct ReadRing {
    idle: Mutex<Vec<IoUring>>,
    depth: usize,
}

impl std::fmt::Debug for ReadRing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReadRing")
            .field("depth", &self.depth)
            .finish_non_exhaustive()
    }
}

/// Idle rings kept for reuse.
const MAX_IDLE_RINGS: usize = 4;

impl ReadRing {
    /// Rings with `depth` reads in flight, or `None` where the kernel refuses io_uring (old
    /// kernels, seccomp filters, `kernel.io_uring_disabled`).
    pub fn new(depth: usize) -> Option<ReadRing> {
        let depth = depth.clamp(1, 256);
        let first = Self::make(depth)?;
        Some(ReadRing {
            idle: Mutex::new(vec![first]),
            depth,
        })
    }

    fn make(depth: usize) -> Option<IoUring> {
        IoUring::new((depth as u32).next_power_of_two()).ok()
    }

    /// A ring for one plan (an idle one, or a new one); `None` when every idle ring is in use
    /// and the kernel refuses another. It goes back to the idle list when dropped.
    pub fn lease(&self) -> Option<RingLease<'_>> {
        let idle = self.idle.lock().unwrap_or_else(|p| p.into_inner()).pop();
        let ring = idle.or_else(|| Self::make(self.depth))?;
        Some(RingLease {
            owner: self,
            ring: Some(ring),
            broken: false,
        })
    }
}

/// One ring, held for the plans of one caller.
pub struct RingLease<'a> {
    owner: &'a ReadRing,
    ring: Option<IoUring>,
    /// The ring itself failed while reads were in flight: it must not be reused.
    broken: bool,
}

impl std::fmt::Debug for RingLease<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RingLease")
            .field("broken", &self.broken)
            .finish_non_exhaustive()
    }
}

impl Drop for RingLease<'_> {
    fn drop(&mut self) {
        if let (Some(ring), false) = (self.ring.take(), self.broken) {
            let mut idle = self.owner.idle.lock().unwrap_or_else(|p| p.into_inner());
            if idle.len() < MAX_IDLE_RINGS {
                idle.push(ring);
            }
        }
    }
}

impl RingLease<'_> {
    /// Reads every request (buffers from `take(i)`), calling `done(i, buffer)` on this thread as
    /// each completes, in completion order; bytes past the end of a file read as 0.
    pub fn read_all(
        &mut self,
        reads: &[RingRead<'_>],
        take: &mut dyn FnMut(usize) -> AlignedBuf,
        done: &mut dyn FnMut(usize, AlignedBuf) -> Result<()>,
    ) -> Result<()> {
        let Some(ring) = self.ring.as_mut() else {
            return Err(StoreError::invalid(
                "internal: io_uring lease without a ring",
            ));
        };
        let mut flight = InFlight {
            ring,
            bufs: (0..reads.len()).map(|_| None).collect(),
            count: 0,
            broken: false,
        };
        let result = run(&mut flight, reads, self.owner.depth, take, done);
        flight.drain();
        self.broken |= flight.broken;
        result
    }
}

/// Reads in flight: their buffers, indexed by the request they belong to.
struct InFlight<'r> {
    ring: &'r mut IoUring,
    bufs: Vec<Option<AlignedBuf>>,
    count: usize,
    /// Set when the ring itself failed while reads were in flight.
    broken: bool,
}

impl InFlight<'_> {
    /// Queues reads from `next` on until `depth` are in flight; returns the next to queue.
    fn fill(
        &mut self,
        reads: &[RingRead<'_>],
        mut next: usize,
        depth: usize,
        take: &mut dyn FnMut(usize) -> AlignedBuf,
    ) -> Result<usize> {
        while self.count < depth && next < reads.len() {
            let r = &reads[next];
            let len = u32::try_from(r.len).map_err(|_| {
                StoreError::invalid(format!("read of {} bytes is too large", r.len))
            })?;
            let mut buf = take(next);
            let sqe = opcode::Read::new(
                types::Fd(r.file.file.as_raw_fd()),
                buf.as_mut_slice().as_mut_ptr(),
                len,
            )
            .offset(r.offset)
            .build()
            .user_data(next as u64);
            // SAFETY: the buffer is kept in `self.bufs` until this entry's completion is reaped
            // (`InFlight` drains on every exit), and the file outlives the plan.
            if unsafe { self.ring.submission().push(&sqe) }.is_err() {
                break; // submission queue full: submit what is there first
            }
            self.bufs[next] = Some(buf);
            self.count += 1;
            next += 1;
        }
        Ok(next)
    }

    /// Moves every completion out of the ring into `out` as (request, result, buffer): once
    /// reaped, a buffer is the kernel's no longer. Stray completions (of no read in flight) are
    /// skipped and reported by the return value.
    fn reap(&mut self, out: &mut Vec<(usize, i32, AlignedBuf)>) -> bool {
        let mut stray = false;
        for c in self.ring.completion() {
            let i = c.user_data() as usize;
            match self.bufs.get_mut(i).and_then(Option::take) {
                Some(buf) => {
                    self.count -= 1;
                    out.push((i, c.result(), buf));
                }
                None => stray = true,
            }
        }
        stray
    }

    /// Waits for every read in flight (their buffers must outlive the kernel's use of them).
    fn drain(&mut self) {
        let mut reaped = Vec::new();
        while self.count > 0 {
            if let Err(e) = self.ring.submit_and_wait(1) {
                if e.raw_os_error() == Some(libc::EINTR) {
                    continue;
                }
                // The ring itself failed: the kernel may still own buffers; leak them rather
                // than free memory it could write to.
                for b in self.bufs.iter_mut() {
                    if let Some(b) = b.take() {
                        std::mem::forget(b);
                    }
                }
                self.count = 0;
                self.broken = true;
                return;
            }
            self.reap(&mut reaped);
            reaped.clear();
        }
    }
}

impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        self.drain();
    }
}

/// The plan's loop: fill the queue, wait for one completion, reap, refill before finishing
/// what came back (the device stays busy while this thread copies).
fn run(
    flight: &mut InFlight<'_>,
    reads: &[RingRead<'_>],
    depth: usize,
    take: &mut dyn FnMut(usize) -> AlignedBuf,
    done: &mut dyn FnMut(usize, AlignedBuf) -> Result<()>,
) -> Result<()> {
    let mut next = 0usize;
    let mut finished = 0usize;
    let mut ready: Vec<(usize, i32, AlignedBuf)> = Vec::with_capacity(depth);
    while finished < reads.len() {
        next = flight.fill(reads, next, depth, take)?;
        match flight.ring.submit_and_wait(1) {
            Ok(_) => {}
            Err(e) if e.raw_os_error() == Some(libc::EINTR) => continue,
            Err(e) => return Err(StoreError::io(reads[0].path, e)),
        }
        if flight.reap(&mut ready) {
            return Err(StoreError::invalid("internal: unknown io_uring completion"));
        }
        next = flight.fill(reads, next, depth, take)?;
        match flight.ring.submit() {
            Ok(_) => {}
            Err(e) if e.raw_os_error() == Some(libc::EINTR) => {}
            Err(e) => return Err(StoreError::io(reads[0].path, e)),
        }
        for (i, res, mut buf) in ready.drain(..) {
            let r = &reads[i];
            if res < 0 {
                let errno = -res;
                if errno != libc::EINTR && errno != libc::EAGAIN {
                    return Err(StoreError::io(
                        r.path,
                        std::io::Error::from_raw_os_error(errno),
                    ));
                }
                // Interrupted: read it the plain way.
                buf = r.file.read_into(buf, r.offset, r.path)?;
            } else {
                let got = res as usize;
                if got < r.len {
                    if r.offset + got as u64 >= r.file.len {
                        buf.as_mut_slice()[got..].fill(0); // past the end of the file
                    } else {
                        // A short read inside the file: read it again the plain way.
                        buf = r.file.read_into(buf, r.offset, r.path)?;
                    }
                }
            }
            finished += 1;
            done(i, buf)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn file_with(bytes: &[u8]) -> tempfile::NamedTempFile {
        let mut f = tempfile::NamedTempFile::new().expect("temp file");
        f.write_all(bytes).expect("write");
        f.flush().expect("flush");
        f
    }

    /// One 4 KiB read per page index.
    fn page_reads<'a>(
        file: &'a ReadFile,
        path: &'a Path,
        pages: impl Iterator<Item = u64>,
    ) -> Vec<RingRead<'a>> {
        pages
            .map(|p| RingRead {
                file,
                path,
                offset: p * 4096,
                len: 4096,
            })
            .collect()
    }

    #[test]
    fn reads_every_range_with_zero_tail() {
        let Some(ring) = ReadRing::new(4) else {
            eprintln!("io_uring refused by this kernel: nothing to test");
            return;
        };
        // Not a multiple of 4 KiB: the last read runs past the end.
        let data: Vec<u8> = (0..(5 * 4096 + 123)).map(|i| (i * 7 % 251) as u8).collect();
        let tmp = file_with(&data);
        for direct in [false, true] {
            let rf = ReadFile::open(tmp.path(), direct).expect("open");
            let reads = page_reads(&rf, tmp.path(), (0..6).rev());
            let mut seen = vec![false; reads.len()];
            let ok = ring
                .lease()
                .expect("a ring")
                .read_all(
                    &reads,
                    &mut |i| AlignedBuf::new(reads[i].len),
                    &mut |i, buf| {
                        let off = reads[i].offset as usize;
                        let want: Vec<u8> = (off..off + 4096)
                            .map(|k| data.get(k).copied().unwrap_or(0))
                            .collect();
                        assert_eq!(buf.as_slice(), &want[..], "read {i} (direct {direct})");
                        seen[i] = true;
                        Ok(())
                    },
                )
                .map(|()| true)
                .expect("read_all");
            assert!(ok);
            assert!(seen.iter().all(|&s| s));
        }
    }

    #[test]
    fn an_error_in_the_callback_drains_and_returns() {
        let Some(ring) = ReadRing::new(8) else {
            return;
        };
        let data = vec![1u8; 64 * 4096];
        let tmp = file_with(&data);
        let rf = ReadFile::open(tmp.path(), false).expect("open");
        let reads = page_reads(&rf, tmp.path(), 0..64);
        let mut calls = 0;
        let err = ring
            .lease()
            .expect("a ring")
            .read_all(&reads, &mut |_| AlignedBuf::new(4096), &mut |_, _| {
                calls += 1;
                if calls == 3 {
                    Err(StoreError::invalid("stop here"))
                } else {
                    Ok(())
                }
            })
            .expect_err("the callback's error comes back");
        assert!(err.to_string().contains("stop here"), "{err}");
        // The ring is usable again (nothing left in flight).
        let mut n = 0;
        assert!(ring
            .lease()
            .expect("the ring is back")
            .read_all(&reads[..5], &mut |_| AlignedBuf::new(4096), &mut |_, b| {
                assert!(b.as_slice().iter().all(|&x| x == 1));
                n += 1;
                Ok(())
            })
            .map(|()| true)
            .expect("second plan"));
        assert_eq!(n, 5);
    }

    #[test]
    fn plans_on_several_threads_each_get_a_ring() {
        let Some(ring) = ReadRing::new(4) else {
            return;
        };
        let data: Vec<u8> = (0..(32 * 4096)).map(|i| (i % 253) as u8).collect();
        let tmp = file_with(&data);
        let rf = ReadFile::open(tmp.path(), false).expect("open");
        let reads = page_reads(&rf, tmp.path(), 0..32);
        std::thread::scope(|s| {
            for _ in 0..3 {
                s.spawn(|| {
                    for _ in 0..20 {
                        let mut n = 0;
                        let mut lease = ring.lease().expect("another ring could be made");
                        lease
                            .read_all(&reads, &mut |_| AlignedBuf::new(4096), &mut |i, b| {
                                let off = i * 4096;
                                assert_eq!(b.as_slice(), &data[off..off + 4096]);
                                n += 1;
                                Ok(())
                            })
                            .expect("plan");
                        assert_eq!(n, 32);
                    }
                });
            }
        });
        let idle = ring.idle.lock().expect("lock").len();
        assert!((1..=MAX_IDLE_RINGS).contains(&idle), "{idle} idle rings");
    }
}
