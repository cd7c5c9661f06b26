//! The device model the tuned layout optimises and every query reports against:
//! `time ≈ bytes / bandwidth + reads / reads_per_sec(queue depth)` (see shared/notes on this disk).

use serde::{Deserialize, Serialize};

/// Measured (or default) characteristics of the storage device holding a store.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DeviceProfile {
    /// Where the numbers come from: `"calibrated"` or `"default"`.
    pub source: String,
    /// Sequential read bandwidth with large reads, bytes per second.
    pub bandwidth_bytes_per_sec: f64,
    /// `(queue depth, random 4 KiB reads per second at that depth)`, increasing depth.
    pub reads_per_sec: Vec<(u32, f64)>,
    /// The queue depth the reader uses (reads in flight).
    pub queue_depth: u32,
    /// Path the calibration was measured on, if any.
    #[serde(default)]
    pub measured_on: Option<String>,
}

impl Default for DeviceProfile {
    /// The figures `voxcast calibrate` measured on this project's reference machine (fast flash
    /// behind KVM, 2 vCPUs): 4 KiB O_DIRECT at depth 1 ≈ 37 µs, ≈ 10 µs per read with 32 in
    /// flight, ≈ 2.2 GB/s streaming.
    fn default() -> Self {
        DeviceProfile {
            source: "default".into(),
            bandwidth_bytes_per_sec: 2.2e9,
            reads_per_sec: vec![
                (1, 27_000.0),
                (4, 62_000.0),
                (8, 87_000.0),
                (16, 102_000.0),
                (32, 103_000.0),
            ],
            queue_depth: 32,
            measured_on: None,
        }
    }
}

impl DeviceProfile {
    /// Reads per second at queue depth `qd`, interpolated linearly between measured depths.
    pub fn iops_at(&self, qd: u32) -> f64 {
        let pts = &self.reads_per_sec;
        match pts.len() {
            0 => 10_000.0,
            _ => {
                if qd <= pts[0].0 {
                    return pts[0].1;
                }
                for w in pts.windows(2) {
                    let ((q0, r0), (q1, r1)) = (w[0], w[1]);
                    if qd <= q1 {
                        let t = f64::from(qd - q0) / f64::from((q1 - q0).max(1));
                        return r0 + t * (r1 - r0);
                    }
                }
                pts[pts.len() - 1].1
            }
        }
    }

    /// Modelled seconds for `reads` positioned reads moving `bytes` in total.
    pub fn model_secs(&self, bytes: u64, reads: u64) -> f64 {
        bytes as f64 / self.bandwidth_bytes_per_sec + reads as f64 / self.iops_at(self.queue_depth)
    }

    /// The gap below which reading two ranges as one costs less than a second read: the bytes
    /// the device streams in one read's time (`bandwidth / iops` at the profile's queue depth;
    /// the default flash profile: 21 KB, an HDD's: about a megabyte). At most 16 MiB; a profile
    /// without a usable bandwidth or rate gives `fallback`.
    pub fn break_even_gap_bytes(&self, fallback: u64) -> u64 {
        let gap = self.bandwidth_bytes_per_sec / self.iops_at(self.queue_depth);
        if gap.is_finite() && gap >= 0.0 {
            (gap as u64).min(16 << 20)
        } else {
            fallback
        }
    }
}

/// The dissertation's disk: one seek per contiguous run plus transfer (8 ms, 50 MB/s by default).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HddModel {
    pub seek_secs: f64,
    pub bandwidth_bytes_per_sec: f64,
}

impl Default for HddModel {
    fn default() -> Self {
        HddModel {
            seek_secs: 8e-3,
            bandwidth_bytes_per_sec: 50e6,
        }
    }
}

impl HddModel {
    pub fn model_secs(&self, bytes: u64, runs: u64) -> f64 {
        runs as f64 * self.seek_secs + bytes as f64 / self.bandwidth_bytes_per_sec
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_iops() {
        let p = DeviceProfile::default();
        assert_eq!(p.iops_at(1), 27_000.0);
        assert!((p.iops_at(6) - 74_500.0).abs() < 1e-6);
        assert_eq!(p.iops_at(64), 103_000.0);
        let t = p.model_secs(2_200_000, 103);
        assert!((t - 0.002).abs() < 1e-9);
    }

    #[test]
    fn break_even_gap_is_one_reads_worth_of_streaming() {
        let p = DeviceProfile::default();
        // 2.2 GB/s over 103,000 reads/s at queue depth 32.
        assert_eq!(p.break_even_gap_bytes(0), 21_359);
        let gap = p.break_even_gap_bytes(0);
        assert!(p.model_secs(2 * 4096 + gap, 1) <= p.model_secs(2 * 4096, 2) + 1e-12);
        assert!(p.model_secs(2 * 4096 + gap + 64, 1) > p.model_secs(2 * 4096, 2));
        let hdd = DeviceProfile {
            bandwidth_bytes_per_sec: 150e6,
            reads_per_sec: vec![(1, 120.0)],
            ..DeviceProfile::default()
        };
        assert_eq!(hdd.break_even_gap_bytes(0), 1_250_000);
        let broken = DeviceProfile {
            bandwidth_bytes_per_sec: f64::NAN,
            ..DeviceProfile::default()
        };
        assert_eq!(broken.break_even_gap_bytes(65_536), 65_536);
        let glacial = DeviceProfile {
            reads_per_sec: vec![(1, 1e-3)],
            ..DeviceProfile::default()
        };
        assert_eq!(glacial.break_even_gap_bytes(0), 16 << 20);
        let no_reads = DeviceProfile {
            reads_per_sec: vec![(1, 0.0)],
            ..DeviceProfile::default()
        };
        assert_eq!(no_reads.break_even_gap_bytes(65_536), 65_536);
    }
}
