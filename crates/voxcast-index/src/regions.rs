//! Temporal regions from the spatio-temporal entropy-ratio series (§4.1.1: "a time series will
//! consist of a number of temporal domains during which the ratio can be different").
//!
//! The dissertation picked the regions by hand. Here the series (log ratio, so halving and
//! doubling weigh the same) is split into the piecewise-constant segments minimising
//! Σ squared deviation from each segment's mean + `penalty` per segment (optimal partitioning,
//! O(n²) for n reference steps). The default penalty is the BIC-style 2·σ²·ln n, with σ
//! estimated robustly from the first differences, so noise alone does not make regions.

/// Regions as `[start, end)` index ranges into `ratios` (reference steps), covering it in order.
pub fn segment(ratios: &[f64], penalty: Option<f64>, min_len: usize) -> Vec<(usize, usize)> {
    let n = ratios.len();
    if n == 0 {
        return Vec::new();
    }
    // Finite log ratios; ∞ (constant in time) is clamped to the largest finite value seen.
    let finite_max = ratios
        .iter()
        .copied()
        .filter(|r| r.is_finite() && *r > 0.0)
        .fold(1.0f64, f64::max);
    let x: Vec<f64> = ratios
        .iter()
        .map(|&r| {
            if r.is_finite() && r > 0.0 {
                r.ln()
            } else if r > 0.0 {
                (2.0 * finite_max).ln()
            } else {
                (1e-3f64).ln()
            }
        })
        .collect();
    let pen = penalty.unwrap_or_else(|| {
        let mut d: Vec<f64> = x.windows(2).map(|w| (w[1] - w[0]).abs()).collect();
        d.sort_by(f64::total_cmp);
        // Median absolute first difference → σ (for Gaussian noise, diff sd = √2 σ).
        let mad = if d.is_empty() { 0.0 } else { d[d.len() / 2] };
        let sigma = (mad / 0.6745 / std::f64::consts::SQRT_2).max(1e-3);
        2.0 * sigma * sigma * (n as f64).ln().max(1.0)
    });
    let min_len = min_len.max(1);
    let mut s1 = vec![0.0f64; n + 1];
    let mut s2 = vec![0.0f64; n + 1];
    for (i, &v) in x.iter().enumerate() {
        s1[i + 1] = s1[i] + v;
        s2[i + 1] = s2[i] + v * v;
    }
    let cost = |a: usize, b: usize| {
        let m = (b - a) as f64;
        let s = s1[b] - s1[a];
        (s2[b] - s2[a]) - s * s / m
    };
    let mut best = vec![f64::INFINITY; n + 1];
    let mut prev = vec![0usize; n + 1];
    best[0] = -pen;
    for b in 1..=n {
        for a in 0..b {
            if b - a < min_len && !(a == 0 && b == n) {
                continue;
            }
            let c = best[a] + cost(a, b) + pen;
            if c < best[b] {
                best[b] = c;
                prev[b] = a;
            }
        }
    }
    let mut out = Vec::new();
    let mut b = n;
    while b > 0 {
        let a = prev[b];
        out.push((a, b));
        b = a;
    }
    out.reverse();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_four_regions_of_a_noisy_step_series() {
        // Like Fig. 4.5: ratios 0.5, 1, 3, 4 over four regions, with 5 % noise.
        let mut s = 12345u64;
        let mut noise = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            1.0 + 0.05 * ((s % 2001) as f64 / 1000.0 - 1.0)
        };
        let mut ratios = Vec::new();
        for (level, len) in [(0.5, 30), (1.0, 25), (3.0, 20), (4.0, 25)] {
            ratios.extend((0..len).map(|_| level * noise()));
        }
        let r = segment(&ratios, None, 3);
        assert_eq!(r, vec![(0, 30), (30, 55), (55, 75), (75, 100)]);
    }

    #[test]
    fn constant_series_is_one_region_and_edge_cases() {
        assert_eq!(segment(&[2.0; 50], None, 3), vec![(0, 50)]);
        assert_eq!(segment(&[], None, 3), Vec::<(usize, usize)>::new());
        assert_eq!(segment(&[1.0], None, 3), vec![(0, 1)]);
        let r = segment(
            &[1.0, 1.0, f64::INFINITY, f64::INFINITY, f64::INFINITY],
            None,
            2,
        );
        assert_eq!(r.len(), 2);
    }
}
