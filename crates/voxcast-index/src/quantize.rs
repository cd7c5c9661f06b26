//! Lloyd–Max quantization: decision thresholds and reconstruction levels that minimise the mean
//! squared error of the samples given (Lloyd's algorithm on the empirical distribution).

/// A scalar quantizer: `thresholds[i]` separates state `i` from `i + 1`.
#[derive(Debug, Clone, PartialEq)]
pub struct Quantizer {
    pub thresholds: Vec<f64>,
    pub levels: Vec<f64>,
}

impl Quantizer {
    /// The state of `v` (NaN goes to state 0).
    pub fn state(&self, v: f64) -> usize {
        self.thresholds.partition_point(|&t| v >= t)
    }

    pub fn num_states(&self) -> usize {
        self.levels.len()
    }
}

/// Lloyd–Max quantizer with `states` levels for `samples` (NaN ignored). Starts from the
/// empirical quantiles and iterates until the levels stop moving (or `max_iter`).
pub fn lloyd_max(samples: &[f64], states: usize, max_iter: usize) -> Quantizer {
    let mut v: Vec<f64> = samples.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    let states = states.max(1);
    if v.is_empty() {
        return Quantizer {
            thresholds: Vec::new(),
            levels: vec![0.0],
        };
    }
    // Prefix sums for O(log n) centroids of any interval of the sorted samples.
    let mut prefix = vec![0.0f64; v.len() + 1];
    for (i, x) in v.iter().enumerate() {
        prefix[i + 1] = prefix[i] + x;
    }
    let n = v.len();
    let mut levels: Vec<f64> = (0..states)
        .map(|i| v[((2 * i + 1) * n / (2 * states)).min(n - 1)])
        .collect();
    levels.dedup();
    for _ in 0..max_iter {
        let thresholds: Vec<f64> = levels.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect();
        let mut next = Vec::with_capacity(levels.len());
        let mut lo = 0usize;
        for i in 0..levels.len() {
            let hi = if i < thresholds.len() {
                v.partition_point(|&x| x < thresholds[i])
            } else {
                n
            };
            if hi > lo {
                next.push((prefix[hi] - prefix[lo]) / (hi - lo) as f64);
            }
            lo = hi;
        }
        next.dedup();
        let moved = next.len() != levels.len()
            || next
                .iter()
                .zip(&levels)
                .any(|(a, b)| (a - b).abs() > 1e-12 * (1.0 + b.abs()));
        levels = next;
        if !moved {
            break;
        }
    }
    let thresholds = levels.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect();
    Quantizer { thresholds, levels }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_clusters_get_two_levels_at_their_means() {
        let mut s: Vec<f64> = (0..100).map(|i| f64::from(i) * 0.001).collect();
        s.extend((0..100).map(|i| 10.0 + f64::from(i) * 0.001));
        let q = lloyd_max(&s, 2, 100);
        assert_eq!(q.num_states(), 2);
        assert!((q.levels[0] - 0.0495).abs() < 1e-9 && (q.levels[1] - 10.0495).abs() < 1e-9);
        assert_eq!(q.state(0.01), 0);
        assert_eq!(q.state(9.0), 1);
        assert_eq!(q.state(f64::NAN), 0);
    }

    #[test]
    fn constant_and_empty_inputs() {
        assert_eq!(lloyd_max(&[3.0; 10], 8, 50).num_states(), 1);
        assert_eq!(lloyd_max(&[], 8, 50).num_states(), 1);
    }

    #[test]
    fn uniform_samples_give_near_uniform_levels() {
        let s: Vec<f64> = (0..10_000).map(|i| f64::from(i) / 10_000.0).collect();
        let q = lloyd_max(&s, 4, 200);
        for (l, want) in q.levels.iter().zip([0.125, 0.375, 0.625, 0.875]) {
            assert!((l - want).abs() < 1e-3, "{l} vs {want}");
        }
    }
}
