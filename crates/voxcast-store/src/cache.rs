//! The block cache (the dissertation's "buffer manager"): decoded chunks by `(array, chunk)` with a
//! byte budget and least-recently-used eviction. Shared by every query of a store.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::sync::{Arc, Mutex};

use crate::io::AlignedBuf;

/// A chunk's bytes: a range of a (shared) read buffer.
#[derive(Debug, Clone)]
pub struct Block {
    pub buf: Arc<AlignedBuf>,
    pub offset: usize,
    pub len: usize,
    /// Bytes of memory the cache charges for this block: all of the buffer it keeps alive
    /// (whole pages), so the budget bounds real memory, not just payload.
    pub charge: usize,
}

impl Block {
    pub fn bytes(&self) -> &[u8] {
        &self.buf.as_slice()[self.offset..self.offset + self.len]
    }
}

pub type BlockKey = (u32, u64);

/// Keys are (array, chunk number): small integers that need mixing, not DoS resistance; SipHash
/// was a visible share of a cut query's CPU time (one lookup per chunk, 10⁵ per query).
#[derive(Default)]
struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        // splitmix64's finaliser: every input bit reaches the bits the table uses.
        let mut z = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(u64::from(b));
        }
    }
    fn write_u32(&mut self, n: u32) {
        self.write_u64(u64::from(n));
    }
    fn write_u64(&mut self, n: u64) {
        self.0 = (self.0.rotate_left(29) ^ n).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    }
}

/// No neighbour in the recency list.
const NIL: u32 = u32::MAX;

#[derive(Debug)]
struct Entry {
    key: BlockKey,
    /// `None` in a free slot.
    block: Option<Block>,
    /// Neighbours in the recency list: `prev` more recent, `next` less recent.
    prev: u32,
    next: u32,
}

/// The cached blocks in a slot vector, linked from most (`head`) to least (`tail`) recently
/// used, so that a lookup, an insertion and an eviction are O(1) and allocate nothing once the
/// slots exist.
#[derive(Debug)]
struct Inner {
    map: HashMap<BlockKey, u32, BuildHasherDefault<KeyHasher>>,
    slots: Vec<Entry>,
    free: Vec<u32>,
    head: u32,
    tail: u32,
    bytes: u64,
}

impl Default for Inner {
    fn default() -> Self {
        Inner {
            map: HashMap::default(),
            slots: Vec::new(),
            free: Vec::new(),
            head: NIL,
            tail: NIL,
            bytes: 0,
        }
    }
}

impl Inner {
    fn entry(&mut self, i: u32) -> &mut Entry {
        &mut self.slots[i as usize]
    }

    fn unlink(&mut self, i: u32) {
        let (prev, next) = {
            let e = self.entry(i);
            (e.prev, e.next)
        };
        if prev == NIL {
            self.head = next;
        } else {
            self.entry(prev).next = next;
        }
        if next == NIL {
            self.tail = prev;
        } else {
            self.entry(next).prev = prev;
        }
    }

    fn push_front(&mut self, i: u32) {
        let head = self.head;
        {
            let e = self.entry(i);
            e.prev = NIL;
            e.next = head;
        }
        if head == NIL {
            self.tail = i;
        } else {
            self.entry(head).prev = i;
        }
        self.head = i;
    }

    /// Looks `key` up and marks it most recently used.
    fn touch(&mut self, key: BlockKey) -> Option<Block> {
        let i = *self.map.get(&key)?;
        if self.head != i {
            self.unlink(i);
            self.push_front(i);
        }
        self.entry(i).block.clone()
    }

    fn remove(&mut self, i: u32) {
        self.unlink(i);
        let e = self.entry(i);
        let (key, block) = (e.key, e.block.take());
        self.map.remove(&key);
        if let Some(b) = block {
            self.bytes -= b.charge as u64;
        }
        self.free.push(i);
    }

    fn insert(&mut self, budget: u64, key: BlockKey, block: Block) {
        if block.charge as u64 > budget {
            return;
        }
        if let Some(&old) = self.map.get(&key) {
            self.remove(old);
        }
        self.bytes += block.charge as u64;
        let entry = Entry {
            key,
            block: Some(block),
            prev: NIL,
            next: NIL,
        };
        let i = match self.free.pop() {
            Some(i) => {
                self.slots[i as usize] = entry;
                i
            }
            None => {
                self.slots.push(entry);
                (self.slots.len() - 1) as u32
            }
        };
        self.map.insert(key, i);
        self.push_front(i);
        while self.bytes > budget && self.tail != NIL {
            let victim = self.tail;
            self.remove(victim);
        }
    }
}

/// Budget counts chunk bytes; a cached chunk keeps its whole read buffer alive, so up to one merge
/// gap (64 KiB by default) per read may be held beyond the budget.
#[derive(Debug)]
pub struct BlockCache {
    inner: Mutex<Inner>,
    budget: u64,
}

impl BlockCache {
    pub fn new(budget_bytes: u64) -> Self {
        BlockCache {
            inner: Mutex::new(Inner::default()),
            budget: budget_bytes,
        }
    }

    pub fn budget(&self) -> u64 {
        self.budget
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A panic while holding the lock cannot leave the maps inconsistent in a harmful way.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn get(&self, key: BlockKey) -> Option<Block> {
        self.lock().touch(key)
    }

    /// Looks up many chunks of one array under one lock.
    pub fn get_many(&self, array: u32, keys: impl Iterator<Item = u64>) -> Vec<Option<Block>> {
        let mut g = self.lock();
        if g.map.is_empty() {
            return Vec::new();
        }
        keys.map(|k| g.touch((array, k))).collect()
    }

    /// Inserts many chunks under one lock.
    pub fn insert_many(&self, blocks: Vec<(BlockKey, Block)>) {
        let mut g = self.lock();
        for (key, block) in blocks {
            g.insert(self.budget, key, block);
        }
    }

    pub fn insert(&self, key: BlockKey, block: Block) {
        self.lock().insert(self.budget, key, block);
    }

    pub fn clear(&self) {
        let mut g = self.lock();
        *g = Inner::default();
    }

    /// `(entries, bytes)` held.
    pub fn usage(&self) -> (usize, u64) {
        let g = self.lock();
        (g.map.len(), g.bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(len: usize) -> Block {
        Block {
            buf: Arc::new(AlignedBuf::new(len)),
            offset: 0,
            len,
            charge: len,
        }
    }

    proptest::proptest! {
        /// Any sequence of inserts and lookups keeps exactly what a naive LRU list keeps.
        #[test]
        fn matches_a_naive_lru(
            budget in 0u64..600,
            ops in proptest::collection::vec((0u8..3, 0u64..12, 1usize..250), 0..200),
        ) {
            let c = BlockCache::new(budget);
            // Most recent last: (key, len).
            let mut model: Vec<((u32, u64), usize)> = Vec::new();
            for (op, k, len) in ops {
                let key = ((k % 2) as u32, k);
                if op == 0 {
                    let got = c.get(key).map(|b| b.len);
                    let pos = model.iter().position(|e| e.0 == key);
                    let want = pos.map(|p| model.remove(p));
                    if let Some(e) = want {
                        model.push(e);
                    }
                    proptest::prop_assert_eq!(got, want.map(|e| e.1));
                } else {
                    c.insert(key, block(len));
                    if len as u64 <= budget {
                        model.retain(|e| e.0 != key);
                        model.push((key, len));
                        while model.iter().map(|e| e.1 as u64).sum::<u64>() > budget {
                            model.remove(0);
                        }
                    }
                }
                let bytes: u64 = model.iter().map(|e| e.1 as u64).sum();
                proptest::prop_assert_eq!(c.usage(), (model.len(), bytes));
            }
        }
    }

    #[test]
    fn evicts_least_recently_used_within_budget() {
        let c = BlockCache::new(300);
        c.insert((0, 1), block(100));
        c.insert((0, 2), block(100));
        c.insert((0, 3), block(100));
        assert!(c.get((0, 1)).is_some()); // 1 is now the most recent
        c.insert((0, 4), block(100));
        assert!(c.get((0, 2)).is_none());
        assert!(c.get((0, 1)).is_some());
        assert_eq!(c.usage(), (3, 300));
        c.insert((0, 5), block(1000)); // larger than the budget: not cached
        assert_eq!(c.usage().1, 300);
        c.clear();
        assert_eq!(c.usage(), (0, 0));
    }
}
