//! The bounded hand-off between stage 1 and the stage-2 workers (the Cell mailbox's role).
//!
//! Tiles are produced in Z order into numbered slots; workers claim slot numbers with one atomic
//! increment and wait (spinning briefly, then sleeping in short naps) until their slot is filled.
//! Stage 1, usually far ahead, parks while it is `capacity` tiles ahead of the claims and is
//! unparked by the claim that makes room — a wake-up only when it actually sleeps. A channel
//! behind a mutex cost two futex wake-ups per tile, which on sparse volumes (tiles of a few
//! microseconds) was half the frame; a spinning producer stole a core from the workers.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};
use std::thread::Thread;
use std::time::Duration;

use crate::segment_lists::TileWork;

#[derive(Debug)]
pub struct TileQueue {
    slots: Vec<Mutex<Option<TileWork>>>,
    produced: AtomicUsize,
    claimed: AtomicUsize,
    closed: AtomicBool,
    capacity: usize,
    producer: OnceLock<Thread>,
    producer_parked: AtomicBool,
}

pub(crate) fn pause(round: &mut u32) {
    backoff(round, 128, 128);
}

/// A wait for a tile that another *worker* is producing (in-memory frames, no other threads):
/// spin about 100 µs (a tile's stage 1 takes 3–30 µs), then yield, and sleep only after that. The
/// short spin of [`pause`] put a waiting worker to sleep for 20 µs or more (in practice 50–100) on
/// most waits: aneurism frames 1.13–1.14× their stage-2 busy time, 1.095× with this (fuel
/// 1.15–1.24 → 1.13). Not for waits on the paged stage-1 thread: there a spinning worker takes
/// the core that thread needs (paged frames 45–62 → 72–84 ms).
pub(crate) fn pause_for_worker(round: &mut u32) {
    backoff(round, 4096, 8192);
}

/// Spin while `round < spin`, yield while `round < yield_until`, then sleep 20 µs per round.
fn backoff(round: &mut u32, spin: u32, yield_until: u32) {
    *round += 1;
    if *round < spin {
        std::hint::spin_loop();
    } else if *round < yield_until {
        std::thread::yield_now();
    } else {
        std::thread::sleep(Duration::from_micros(20));
    }
}

impl TileQueue {
    pub fn new(num_tiles: usize, capacity: usize) -> Self {
        Self {
            slots: (0..num_tiles).map(|_| Mutex::new(None)).collect(),
            produced: AtomicUsize::new(0),
            claimed: AtomicUsize::new(0),
            closed: AtomicBool::new(false),
            capacity: capacity.max(1),
            producer: OnceLock::new(),
            producer_parked: AtomicBool::new(false),
        }
    }

    /// Waits until tile `i` may be produced (fewer than `capacity` unclaimed tiles ahead).
    pub fn wait_for_room(&self, i: usize) {
        let mut round = 0;
        while i >= self.claimed.load(Ordering::Acquire) + self.capacity
            && !self.closed.load(Ordering::Acquire)
        {
            pause(&mut round);
        }
    }

    /// Publishes tile `i` (tiles are pushed in order 0, 1, 2, …).
    pub fn push(&self, i: usize, work: TileWork) {
        if let Ok(mut slot) = self.slots[i].lock() {
            *slot = Some(work);
        }
        self.produced.store(i + 1, Ordering::Release);
    }

    /// No more tiles will come (the end, or an error in stage 1).
    pub fn close(&self) {
        self.closed.store(true, Ordering::Release);
    }

    /// Claims the next slot number without waiting for its tile; `None` when all are claimed.
    /// The claimer then takes the tile with [`Self::try_take`] (or produces it first).
    pub fn claim(&self) -> Option<usize> {
        let i = self.claimed.fetch_add(1, Ordering::SeqCst);
        (i < self.slots.len()).then_some(i)
    }

    /// Tile `i` if it has been produced.
    pub fn try_take(&self, i: usize) -> Option<TileWork> {
        if self.produced.load(Ordering::Acquire) <= i {
            return None;
        }
        self.slots[i].lock().ok().and_then(|mut s| s.take())
    }

    /// Whether no more tiles will come.
    pub fn is_closed(&self) -> bool {
        self.closed.load(Ordering::Acquire)
    }

    /// The next unclaimed tile, once produced; `None` when all are taken or the queue closed
    /// before it was produced.
    pub fn pop(&self) -> Option<TileWork> {
        let i = self.claimed.fetch_add(1, Ordering::SeqCst);
        let ahead = self.produced.load(Ordering::SeqCst).saturating_sub(i + 1);
        if ahead <= self.capacity / 2 && self.producer_parked.load(Ordering::SeqCst) {
            if let Some(t) = self.producer.get() {
                t.unpark();
            }
        }
        if i >= self.slots.len() {
            return None;
        }
        let mut round = 0;
        while self.produced.load(Ordering::Acquire) <= i {
            if self.closed.load(Ordering::Acquire) && self.produced.load(Ordering::Acquire) <= i {
                return None;
            }
            pause(&mut round);
        }
        self.slots[i].lock().ok().and_then(|mut s| s.take())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tile(i: usize) -> TileWork {
        TileWork {
            index: i,
            x0: 0,
            y0: 0,
            width: 1,
            height: 1,
            cell: 1,
            cells_per_row: 1,
            cell_offsets: vec![0, 0],
            ranges: Vec::new(),
            hashes: Vec::new(),
            traced_rays: 0,
            bricks: Vec::new(),
        }
    }

    #[test]
    fn every_tile_reaches_exactly_one_worker_and_the_producer_stays_bounded() {
        let n = 5000;
        let q = TileQueue::new(n, 3);
        let max_ahead = AtomicUsize::new(0);
        let seen: Vec<Vec<usize>> = std::thread::scope(|s| {
            let workers: Vec<_> = (0..3)
                .map(|_| {
                    s.spawn(|| {
                        let mut got = Vec::new();
                        while let Some(w) = q.pop() {
                            got.push(w.index);
                        }
                        got
                    })
                })
                .collect();
            for i in 0..n {
                q.wait_for_room(i);
                let ahead = i.saturating_sub(q.claimed.load(Ordering::Acquire));
                max_ahead.fetch_max(ahead, Ordering::Relaxed);
                q.push(i, tile(i));
            }
            q.close();
            workers.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let mut all: Vec<usize> = seen.into_iter().flatten().collect();
        all.sort_unstable();
        assert_eq!(all, (0..n).collect::<Vec<_>>());
        assert!(max_ahead.load(Ordering::Relaxed) < 3);
    }

    #[test]
    fn closing_early_releases_waiting_workers() {
        let q = TileQueue::new(10, 2);
        std::thread::scope(|s| {
            let h = s.spawn(|| {
                let mut n = 0;
                while q.pop().is_some() {
                    n += 1;
                }
                n
            });
            q.push(0, tile(0));
            q.close();
            assert_eq!(h.join().unwrap(), 1);
        });
    }
}
