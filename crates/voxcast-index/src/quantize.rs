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
    // Runs of equal sorted samples (integer data has few distinct values) with the prefix sums
    // at their ends, accumulated sample by sample as a per-sample prefix would be (so the
    // result is the same), then the samples dropped: memory is the runs, not n sums.
    let n = v.len();
    let mut values: Vec<f64> = Vec::new();
    let mut before: Vec<usize> = vec![0]; // samples before run r (before[r]), and n at the end
    let mut sums: Vec<f64> = vec![0.0]; // sum of the samples before run r
    let mut acc = 0.0f64;
    for (i, &x) in v.iter().enumerate() {
        acc += x;
        if i + 1 == n || v[i + 1] != x {
            values.push(x);
            before.push(i + 1);
            sums.push(acc);
        }
    }
    // The sample at sorted position k (the run holding it).
    let at = |k: usize| values[before.partition_point(|&b| b <= k) - 1];
    let mut levels: Vec<f64> = (0..states)
        .map(|i| at(((2 * i + 1) * n / (2 * states)).min(n - 1)))
        .collect();
    drop(v);
    levels.dedup();
    for _ in 0..max_iter {
        let thresholds: Vec<f64> = levels.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect();
        let mut next = Vec::with_capacity(levels.len());
        let mut lo = 0usize; // in runs
        for i in 0..levels.len() {
            let hi = if i < thresholds.len() {
                values.partition_point(|&x| x < thresholds[i])
            } else {
                values.len()
            };
            if before[hi] > before[lo] {
                next.push((sums[hi] - sums[lo]) / (before[hi] - before[lo]) as f64);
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

    /// The per-sample formulation the runs replace (a prefix sum per sorted sample).
    fn lloyd_max_per_sample(samples: &[f64], states: usize, max_iter: usize) -> Vec<f64> {
        let mut v: Vec<f64> = samples.iter().copied().filter(|x| x.is_finite()).collect();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        let mut prefix = vec![0.0f64; n + 1];
        for (i, x) in v.iter().enumerate() {
            prefix[i + 1] = prefix[i] + x;
        }
        let mut levels: Vec<f64> = (0..states)
            .map(|i| v[((2 * i + 1) * n / (2 * states)).min(n - 1)])
            .collect();
        levels.dedup();
        for _ in 0..max_iter {
            let t: Vec<f64> = levels.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect();
            let mut next = Vec::new();
            let mut lo = 0usize;
            for i in 0..levels.len() {
                let hi = if i < t.len() {
                    v.partition_point(|&x| x < t[i])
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
        levels
    }

    #[test]
    fn runs_of_equal_samples_give_the_per_sample_result_bit_for_bit() {
        let mut seed = 7u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            seed >> 33
        };
        for distinct in [1u64, 3, 17, 256, 100_000] {
            let s: Vec<f64> = (0..20_000)
                .map(|_| (next() % distinct) as f64 * 0.37 - 11.0)
                .collect();
            for states in [1, 2, 8, 16] {
                assert_eq!(
                    lloyd_max(&s, states, 200).levels,
                    lloyd_max_per_sample(&s, states, 200),
                    "{distinct} distinct values, {states} states"
                );
            }
        }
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
