//! Entropy per dimension (dissertation eqs. 4.1–4.6) of sampled subvolumes of quantized values.
//!
//! A subvolume is a C-order block of states with shape `(t, z, y, x)`. The entropy along a
//! spatial axis is the Shannon entropy (bits) of the states on each line parallel to that axis,
//! averaged over the lines (eqs. 4.1–4.3); along t it is the entropy of each voxel's time series,
//! averaged over voxels (eqs. 4.4–4.6). The spatio-temporal entropy ratio is the mean of the
//! spatial entropies over the temporal one.

/// Shannon entropy in bits of a histogram.
pub fn entropy_of_counts(counts: &[u32]) -> f64 {
    let total: u64 = counts.iter().map(|&c| u64::from(c)).sum();
    if total == 0 {
        return 0.0;
    }
    let t = total as f64;
    counts
        .iter()
        .filter(|&&c| c > 0)
        .map(|&c| {
            let p = f64::from(c) / t;
            -p * p.log2()
        })
        .sum()
}

/// Mean entropy of the lines of `states` (shape `(nt, nz, ny, nx)`) along `axis` (0 = t … 3 = x).
pub fn line_entropy(
    states: &[u16],
    shape: [usize; 4],
    axis: usize,
    num_states: usize,
) -> Result<f64, String> {
    let n: usize = shape.iter().product();
    if states.len() != n || axis > 3 {
        return Err(format!(
            "{} states do not fill a subvolume of shape {shape:?} (axis {axis})",
            states.len()
        ));
    }
    let len = shape[axis];
    if len <= 1 || n == 0 {
        return Ok(0.0);
    }
    let stride: usize = shape[axis + 1..].iter().product();
    let mut counts = vec![0u32; num_states.max(1)];
    let mut sum = 0.0;
    let mut lines = 0usize;
    for start in 0..n {
        // `start` is the first element of a line when its coordinate along `axis` is 0.
        if !(start / stride).is_multiple_of(len) {
            continue;
        }
        counts.iter_mut().for_each(|c| *c = 0);
        for i in 0..len {
            let s = usize::from(states[start + i * stride]).min(counts.len() - 1);
            counts[s] += 1;
        }
        sum += entropy_of_counts(&counts);
        lines += 1;
    }
    Ok(sum / lines as f64)
}

/// Entropies of one subvolume: `[E_t, E_z, E_y, E_x]`.
pub fn subvolume_entropies(
    states: &[u16],
    shape: [usize; 4],
    num_states: usize,
) -> Result<[f64; 4], String> {
    let mut e = [0.0; 4];
    for (axis, slot) in e.iter_mut().enumerate() {
        *slot = line_entropy(states, shape, axis, num_states)?;
    }
    Ok(e)
}

/// Spatio-temporal entropy ratio from averaged entropies `[E_t, E_z, E_y, E_x]`: mean spatial
/// entropy over temporal entropy (∞ for a field constant in time, 1 when both are 0).
pub fn spatio_temporal_ratio(e: [f64; 4]) -> f64 {
    let spatial = (e[1] + e[2] + e[3]) / 3.0;
    match (spatial > 0.0, e[0] > 0.0) {
        (_, true) => spatial / e[0],
        (true, false) => f64::INFINITY,
        (false, false) => 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entropy_of_uniform_and_constant() {
        assert_eq!(entropy_of_counts(&[5, 5, 5, 5]), 2.0);
        assert_eq!(entropy_of_counts(&[9, 0, 0]), 0.0);
        assert_eq!(entropy_of_counts(&[]), 0.0);
    }

    #[test]
    fn constant_in_time_varying_in_x() {
        // (t, z, y, x) = (4, 2, 2, 4): value = x, so E_x = 2 bits, E_t = E_y = E_z = 0.
        let shape = [4, 2, 2, 4];
        let states: Vec<u16> = (0..64).map(|i| (i % 4) as u16).collect();
        let e = subvolume_entropies(&states, shape, 4).unwrap();
        assert_eq!(e, [0.0, 0.0, 0.0, 2.0]);
        assert_eq!(spatio_temporal_ratio(e), f64::INFINITY);
    }

    #[test]
    fn mismatched_shape_is_an_error() {
        assert!(subvolume_entropies(&[0; 5], [1, 1, 2, 2], 2).is_err());
    }

    #[test]
    fn varying_in_time_only() {
        // value = t (4 steps): E_t = 2 bits, spatial 0, ratio 0.
        let shape = [4, 3, 3, 3];
        let states: Vec<u16> = (0..108).map(|i| (i / 27) as u16).collect();
        let e = subvolume_entropies(&states, shape, 4).unwrap();
        assert_eq!(e, [2.0, 0.0, 0.0, 0.0]);
        assert_eq!(spatio_temporal_ratio(e), 0.0);
    }
}
