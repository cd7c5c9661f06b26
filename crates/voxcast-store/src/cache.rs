//! The block cache (the dissertation's "buffer manager"): decoded chunks by `(array, chunk)` with a
//! byte budget and least-recently-used eviction. Shared by every query of a store.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

use crate::io::AlignedBuf;

/// A chunk's bytes: a range of a (shared) read buffer.
#[derive(Debug, Clone)]
pub struct Block {
    pub buf: Arc<AlignedBuf>,
    pub offset: usize,
    pub len: usize,
}

impl Block {
    pub fn bytes(&self) -> &[u8] {
        &self.buf.as_slice()[self.offset..self.offset + self.len]
    }
}

pub type BlockKey = (u32, u64);

#[derive(Debug, Default)]
struct Inner {
    map: HashMap<BlockKey, (Block, u64)>,
    lru: BTreeMap<u64, BlockKey>,
    tick: u64,
    bytes: u64,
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
        Self::touch(&mut self.lock(), key)
    }

    /// Looks `key` up and marks it most recently used.
    fn touch(inner: &mut Inner, key: BlockKey) -> Option<Block> {
        inner.tick += 1;
        let tick = inner.tick;
        let (block, t) = inner.map.get_mut(&key)?;
        inner.lru.remove(t);
        *t = tick;
        inner.lru.insert(tick, key);
        Some(block.clone())
    }

    /// Looks up many chunks of one array under one lock.
    pub fn get_many(&self, array: u32, keys: impl Iterator<Item = u64>) -> Vec<Option<Block>> {
        let mut g = self.lock();
        let inner = &mut *g;
        if inner.map.is_empty() {
            return Vec::new();
        }
        keys.map(|k| Self::touch(inner, (array, k))).collect()
    }

    /// Inserts many chunks under one lock.
    pub fn insert_many(&self, blocks: Vec<(BlockKey, Block)>) {
        let mut g = self.lock();
        for (key, block) in blocks {
            Self::insert_locked(&mut g, self.budget, key, block);
        }
    }

    pub fn insert(&self, key: BlockKey, block: Block) {
        let mut g = self.lock();
        Self::insert_locked(&mut g, self.budget, key, block);
    }

    fn insert_locked(inner: &mut Inner, budget: u64, key: BlockKey, block: Block) {
        if block.len as u64 > budget {
            return;
        }
        inner.tick += 1;
        let tick = inner.tick;
        if let Some((old, t)) = inner.map.remove(&key) {
            inner.lru.remove(&t);
            inner.bytes -= old.len as u64;
        }
        inner.bytes += block.len as u64;
        inner.map.insert(key, (block, tick));
        inner.lru.insert(tick, key);
        while inner.bytes > budget {
            let Some((_, victim)) = inner.lru.pop_first() else {
                break;
            };
            if let Some((b, _)) = inner.map.remove(&victim) {
                inner.bytes -= b.len as u64;
            }
        }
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
