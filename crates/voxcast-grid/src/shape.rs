//! Shapes and C-order (row-major, last axis fastest) index arithmetic.

/// `ceil(a / b)` for `b > 0`.
#[inline]
pub fn div_ceil(a: u64, b: u64) -> u64 {
    a.div_ceil(b)
}

/// Number of elements of a shape (1 for the 0-D shape). Saturates instead of overflowing.
pub fn num_elements(shape: &[u64]) -> u64 {
    shape.iter().fold(1u64, |acc, &s| acc.saturating_mul(s))
}

/// C-order strides in elements: the last axis has stride 1.
pub fn c_strides(shape: &[u64]) -> Vec<u64> {
    let mut strides = vec![1u64; shape.len()];
    for axis in (0..shape.len().saturating_sub(1)).rev() {
        strides[axis] = strides[axis + 1] * shape[axis + 1];
    }
    strides
}

/// C-order linear index of `coord` in `shape`.
pub fn c_linear(coord: &[u64], shape: &[u64]) -> u64 {
    debug_assert_eq!(coord.len(), shape.len());
    coord
        .iter()
        .zip(shape)
        .fold(0u64, |acc, (&c, &s)| acc * s + c)
}

/// Inverse of [`c_linear`].
pub fn c_unlinear(mut linear: u64, shape: &[u64], out: &mut [u64]) {
    for axis in (0..shape.len()).rev() {
        out[axis] = linear % shape[axis];
        linear /= shape[axis];
    }
}

/// Calls `f` for every coordinate of `shape` in C order.
pub fn for_each_coord(shape: &[u64], mut f: impl FnMut(&[u64])) {
    if shape.contains(&0) {
        return;
    }
    let n = shape.len();
    let mut coord = vec![0u64; n];
    loop {
        f(&coord);
        let mut axis = n;
        loop {
            if axis == 0 {
                return;
            }
            axis -= 1;
            coord[axis] += 1;
            if coord[axis] < shape[axis] {
                break;
            }
            coord[axis] = 0;
        }
    }
}

/// Greatest common divisor.
pub fn gcd(mut a: u64, mut b: u64) -> u64 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}

/// Least common multiple (0 if either is 0).
pub fn lcm(a: u64, b: u64) -> u64 {
    if a == 0 || b == 0 {
        0
    } else {
        a / gcd(a, b) * b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strides_and_linear_roundtrip() {
        let shape = [3u64, 4, 5];
        assert_eq!(c_strides(&shape), vec![20, 5, 1]);
        let mut out = [0u64; 3];
        let mut count = 0;
        for_each_coord(&shape, |c| {
            let l = c_linear(c, &shape);
            assert_eq!(l, count);
            c_unlinear(l, &shape, &mut out);
            assert_eq!(&out, c);
            count += 1;
        });
        assert_eq!(count, 60);
    }

    #[test]
    fn empty_shape_visits_nothing() {
        let mut n = 0;
        for_each_coord(&[3, 0, 2], |_| n += 1);
        assert_eq!(n, 0);
    }

    #[test]
    fn gcd_lcm() {
        assert_eq!(gcd(12, 18), 6);
        assert_eq!(lcm(4, 6), 12);
        assert_eq!(lcm(0, 6), 0);
    }
}
