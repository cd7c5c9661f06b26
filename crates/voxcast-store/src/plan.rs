//! The read planner's byte-range half: chunk byte ranges sorted in storage order, then merged into
//! large positioned reads. The same function serves real queries and the tuned layout's model, so
//! what the model optimises is exactly what the reader does.

use serde::Serialize;

/// How the reader turns byte ranges into reads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReadPolicy {
    /// Ranges whose gap is at most this many bytes are read as one (the gap is read and discarded).
    pub max_gap: u64,
    /// Longer merged ranges are split so several reads stay in flight (1 MiB: a 10 MB span
    /// becomes ten parallel reads).
    pub max_read: u64,
    /// Reads are widened to multiples of this (4096 for O_DIRECT, 1 for buffered reads).
    pub align: u64,
}

impl Default for ReadPolicy {
    fn default() -> Self {
        ReadPolicy {
            max_gap: 64 << 10,
            max_read: 1 << 20,
            align: 4096,
        }
    }
}

/// One needed chunk's bytes in one file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct ByteRange {
    pub file: usize,
    pub offset: u64,
    pub len: u64,
}

/// One positioned read covering `ranges[first..last]` (indices into the sorted input).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Read {
    pub file: usize,
    pub offset: u64,
    pub len: u64,
    pub first: usize,
    pub last: usize,
}

/// Number of maximal runs of exactly adjacent ranges (same file, next starts where the previous ends).
/// `ranges` must be sorted.
pub fn count_runs(ranges: &[ByteRange]) -> u64 {
    let mut runs = 0;
    let mut prev: Option<&ByteRange> = None;
    for r in ranges {
        match prev {
            Some(p) if p.file == r.file && p.offset + p.len == r.offset => {}
            _ => runs += 1,
        }
        prev = Some(r);
    }
    runs
}

/// Merges sorted `ranges` into reads under `policy`. Reads never split a range; a range longer than
/// `max_read` is one read.
pub fn coalesce(ranges: &[ByteRange], policy: &ReadPolicy) -> Vec<Read> {
    let align = policy.align.max(1);
    let mut reads: Vec<Read> = Vec::new();
    for (i, r) in ranges.iter().enumerate() {
        let lo = r.offset / align * align;
        let hi = (r.offset + r.len).div_ceil(align) * align;
        if let Some(last) = reads.last_mut() {
            let end = last.offset + last.len;
            if last.file == r.file
                && lo <= end + policy.max_gap
                && hi - last.offset <= policy.max_read.max(r.len)
            {
                last.len = last.len.max(hi - last.offset);
                last.last = i + 1;
                continue;
            }
        }
        reads.push(Read {
            file: r.file,
            offset: lo,
            len: hi - lo,
            first: i,
            last: i + 1,
        });
    }
    reads
}

/// One array's share of a query's I/O (the components' contributions, as in Fig. 3.4).
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ArrayIo {
    pub name: String,
    pub bytes_read: u64,
    pub requests: u64,
    pub runs: u64,
    pub chunks: u64,
}

/// Per-query I/O accounting (dissertation §3.2 measures).
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct IoStats {
    /// Bytes transferred from storage (gaps and alignment included).
    pub bytes_read: u64,
    /// Positioned reads issued.
    pub requests: u64,
    /// Maximal runs of contiguous needed chunks (each would be one seek on a disk).
    pub runs: u64,
    /// Bytes of the voxels the query asked for.
    pub payload_bytes: u64,
    /// Bytes of the chunks that hold them (read from storage or the cache).
    pub block_bytes: u64,
    /// Chunks the query needed.
    pub chunks: u64,
    /// Of those, served from the block cache.
    pub cache_hits: u64,
    /// Wall time of the query.
    pub elapsed_secs: f64,
    /// Of that, planning (blocks needed, index look-ups, coalescing) before the first read.
    pub plan_secs: f64,
    /// Per-array breakdown (arrays that were read from storage).
    pub per_array: Vec<ArrayIo>,
    /// The device model's estimate from `bytes_read` and `requests`.
    pub modelled_secs: Option<f64>,
    /// The dissertation's disk model: one seek per run + `block_bytes` at 50 MB/s.
    pub hdd_secs: f64,
}

impl IoStats {
    /// §3.2 contiguity: average blocks per sequential run over blocks needed, i.e. `1 / runs`.
    pub fn contiguity(&self) -> f64 {
        if self.runs == 0 {
            1.0
        } else {
            1.0 / self.runs as f64
        }
    }

    /// §3.2 effectiveness: data needed over data transferred from storage.
    pub fn effectiveness(&self) -> f64 {
        if self.bytes_read == 0 {
            1.0
        } else {
            self.payload_bytes as f64 / self.bytes_read as f64
        }
    }

    /// Effectiveness counted on whole blocks (what Tables 3.1/3.2 analyse): payload over block bytes.
    pub fn block_effectiveness(&self) -> f64 {
        if self.block_bytes == 0 {
            1.0
        } else {
            self.payload_bytes as f64 / self.block_bytes as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn r(file: usize, offset: u64, len: u64) -> ByteRange {
        ByteRange { file, offset, len }
    }

    #[test]
    fn merges_near_ranges_and_keeps_files_apart() {
        let p = ReadPolicy {
            max_gap: 100,
            max_read: 1000,
            align: 1,
        };
        let ranges = vec![
            r(0, 0, 50),
            r(0, 50, 50),
            r(0, 180, 20),
            r(0, 500, 10),
            r(1, 510, 10),
        ];
        assert_eq!(count_runs(&ranges), 4);
        let reads = coalesce(&ranges, &p);
        assert_eq!(reads.len(), 3);
        assert_eq!(
            (reads[0].offset, reads[0].len, reads[0].first, reads[0].last),
            (0, 200, 0, 3)
        );
        assert_eq!((reads[1].offset, reads[1].len), (500, 10));
        assert_eq!(reads[2].file, 1);
    }

    #[test]
    fn splits_at_max_read_and_aligns() {
        let p = ReadPolicy {
            max_gap: 0,
            max_read: 8192,
            align: 4096,
        };
        let ranges: Vec<ByteRange> = (0..4).map(|i| r(0, 100 + i * 4096, 4096)).collect();
        let reads = coalesce(&ranges, &p);
        assert!(reads
            .iter()
            .all(|x| x.offset % 4096 == 0 && x.len % 4096 == 0 && x.len <= 8192 + 4096));
        let covered: usize = reads.iter().map(|x| x.last - x.first).sum();
        assert_eq!(covered, 4);
        for x in &reads {
            for rr in &ranges[x.first..x.last] {
                assert!(rr.offset >= x.offset && rr.offset + rr.len <= x.offset + x.len);
            }
        }
    }

    #[test]
    fn measures() {
        let s = IoStats {
            bytes_read: 400,
            payload_bytes: 100,
            block_bytes: 200,
            runs: 4,
            ..Default::default()
        };
        assert_eq!(s.contiguity(), 0.25);
        assert_eq!(s.effectiveness(), 0.25);
        assert_eq!(s.block_effectiveness(), 0.5);
    }
}
