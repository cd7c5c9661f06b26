//! C-CODE components (dissertation §3.1).
//!
//! For a parameter `k ≥ 2`, every grid point gets one bit per axis: `b_j = 0` if `i_j mod k == 0`,
//! else `1`. Points sharing a C-CODE form a component; each component is itself a dense n-D grid
//! (a Zarr array in the store). Along an axis with bit 0 the component holds the field indices
//! `0, k, 2k, …`; along an axis with bit 1 it holds the others, `1..k-1, k+1..2k-1, …`, in order.
//! For `k = 2` the all-zero component is exactly the field decimated by two, `field[::2, ::2, …]`.

/// One bit per axis (numpy axis order); bit set means `i mod k != 0` along that axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ComponentCode {
    pub bits: u32,
    pub ndim: usize,
}

/// The dissertation's component types, by `p`, the number of zero bits (slicing types that need it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ComponentType {
    /// p = 0: needed by no slicing at α ≡ 0 mod k.
    I,
    /// p = 1: needed exclusively by slicing along the one zero-bit axis.
    II,
    /// 2 ≤ p ≤ n−1.
    III,
    /// p = n: needed by every slicing type.
    IV,
}

impl ComponentCode {
    /// All `2^ndim` codes, in increasing numeric order.
    pub fn all(ndim: usize) -> impl Iterator<Item = ComponentCode> {
        (0..(1u32 << ndim)).map(move |bits| ComponentCode { bits, ndim })
    }

    /// Bit of `axis` (true = `i mod k != 0`).
    pub fn bit(&self, axis: usize) -> bool {
        (self.bits >> axis) & 1 == 1
    }

    /// Axes whose bit is 0: the slicing types that need this component.
    pub fn zero_axes(&self) -> Vec<usize> {
        (0..self.ndim).filter(|&a| !self.bit(a)).collect()
    }

    /// Number of zero bits.
    pub fn p(&self) -> usize {
        self.ndim - self.bits.count_ones() as usize
    }

    pub fn kind(&self) -> ComponentType {
        match self.p() {
            0 => ComponentType::I,
            1 => ComponentType::II,
            p if p == self.ndim => ComponentType::IV,
            _ => ComponentType::III,
        }
    }

    /// The code as a bit string in axis order, e.g. `"010"`: used as the array name `c010`.
    pub fn label(&self) -> String {
        (0..self.ndim)
            .map(|a| if self.bit(a) { '1' } else { '0' })
            .collect()
    }

    /// Parses [`ComponentCode::label`].
    pub fn from_label(label: &str) -> Option<ComponentCode> {
        let mut bits = 0u32;
        for (axis, ch) in label.chars().enumerate() {
            match ch {
                '0' => {}
                '1' => bits |= 1 << axis,
                _ => return None,
            }
        }
        Some(ComponentCode {
            bits,
            ndim: label.len(),
        })
    }

    /// Per-axis maps of this component for parameter `k`.
    pub fn axis_maps(&self, k: u64) -> Vec<AxisMap> {
        (0..self.ndim)
            .map(|a| AxisMap::Residue {
                k,
                nonzero: self.bit(a),
            })
            .collect()
    }
}

/// How one axis of a stored array maps to the field's axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AxisMap {
    /// Array index == field index.
    Identity,
    /// Component axis for parameter `k`: `nonzero == false` holds `i ≡ 0 mod k`, else the rest.
    Residue { k: u64, nonzero: bool },
    /// The field indices `start .. start + len` (a temporal region of the `bricks` layout).
    Offset { start: u64, len: u64 },
}

impl AxisMap {
    /// Length of the array axis for a field axis of length `n`.
    pub fn len(&self, n: u64) -> u64 {
        match *self {
            AxisMap::Identity => n,
            AxisMap::Residue { k, nonzero: false } => n.div_ceil(k),
            AxisMap::Residue { k, nonzero: true } => n - n.div_ceil(k),
            AxisMap::Offset { start, len } => len.min(n.saturating_sub(start)),
        }
    }

    /// Field index of array index `a`.
    #[inline]
    pub fn to_field(&self, a: u64) -> u64 {
        match *self {
            AxisMap::Identity => a,
            AxisMap::Residue { k, nonzero: false } => a * k,
            AxisMap::Residue { k, nonzero: true } => (a / (k - 1)) * k + 1 + a % (k - 1),
            AxisMap::Offset { start, .. } => start + a,
        }
    }

    /// Array index of field index `i`, or `None` when `i` belongs to another component.
    #[inline]
    pub fn from_field(&self, i: u64) -> Option<u64> {
        match *self {
            AxisMap::Identity => Some(i),
            AxisMap::Offset { start, len } => (i >= start && i - start < len).then(|| i - start),
            AxisMap::Residue { k, nonzero } => {
                let r = i % k;
                match (nonzero, r == 0) {
                    (false, true) => Some(i / k),
                    (true, false) => Some((i / k) * (k - 1) + r - 1),
                    _ => None,
                }
            }
        }
    }

    /// The smallest array index whose field index is `≥ i` (the array length if none).
    pub fn first_at_or_after(&self, i: u64) -> u64 {
        match *self {
            AxisMap::Identity => i,
            AxisMap::Offset { start, len } => i.saturating_sub(start).min(len),
            AxisMap::Residue { k, nonzero: false } => i.div_ceil(k),
            AxisMap::Residue { k, nonzero: true } => {
                let (q, r) = (i / k, i % k);
                if r == 0 {
                    q * (k - 1)
                } else {
                    q * (k - 1) + r - 1
                }
            }
        }
    }

    /// Field extent `[lo, hi)` covered by array indices `[a0, a1)` (`a1 > a0`).
    pub fn field_span(&self, a0: u64, a1: u64) -> (u64, u64) {
        (self.to_field(a0), self.to_field(a1 - 1) + 1)
    }

    /// The field-coordinate period that array chunks of `chunk` elements align to: tiles whose bounds
    /// are multiples of it contain whole chunks. `chunk` must be a multiple of `k−1` on nonzero axes.
    pub fn field_alignment(&self, chunk: u64) -> u64 {
        match *self {
            // Whole chunks need the region to start on a multiple of `chunk` (the bricks planner
            // guarantees it).
            AxisMap::Identity | AxisMap::Offset { .. } => chunk,
            AxisMap::Residue { k, nonzero: false } => chunk * k,
            AxisMap::Residue { k, nonzero: true } => chunk / (k - 1) * k,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn paper_example_code() {
        // The 3-D grid point (3,2,5) has C-CODE 101 for k = 2.
        let p = [3u64, 2, 5];
        let bits: Vec<bool> = p.iter().map(|&i| i % 2 != 0).collect();
        let code = ComponentCode {
            bits: bits
                .iter()
                .enumerate()
                .map(|(a, &b)| u32::from(b) << a)
                .sum(),
            ndim: 3,
        };
        assert_eq!(code.label(), "101");
        assert_eq!(code.zero_axes(), vec![1]);
        assert_eq!(code.kind(), ComponentType::II);
        assert_eq!(ComponentCode::from_label("101"), Some(code));
    }

    #[test]
    fn types_count_like_the_paper() {
        let kinds: Vec<ComponentType> = ComponentCode::all(3).map(|c| c.kind()).collect();
        assert_eq!(kinds.iter().filter(|&&t| t == ComponentType::IV).count(), 1);
        assert_eq!(kinds.iter().filter(|&&t| t == ComponentType::II).count(), 3);
        assert_eq!(
            kinds.iter().filter(|&&t| t == ComponentType::III).count(),
            3
        );
        assert_eq!(kinds.iter().filter(|&&t| t == ComponentType::I).count(), 1);
    }

    #[test]
    fn k2_zero_component_is_decimation() {
        let m = AxisMap::Residue {
            k: 2,
            nonzero: false,
        };
        assert_eq!(m.len(7), 4);
        assert_eq!(
            (0..4).map(|a| m.to_field(a)).collect::<Vec<_>>(),
            vec![0, 2, 4, 6]
        );
        let o = AxisMap::Residue {
            k: 2,
            nonzero: true,
        };
        assert_eq!(o.len(7), 3);
        assert_eq!(
            (0..3).map(|a| o.to_field(a)).collect::<Vec<_>>(),
            vec![1, 3, 5]
        );
    }

    #[test]
    fn offset_maps_hold_their_range() {
        let m = AxisMap::Offset { start: 8, len: 5 };
        assert_eq!(m.len(20), 5);
        assert_eq!(m.len(10), 2);
        assert_eq!(m.to_field(0), 8);
        assert_eq!(m.from_field(7), None);
        assert_eq!(m.from_field(12), Some(4));
        assert_eq!(m.from_field(13), None);
        assert_eq!(m.first_at_or_after(3), 0);
        assert_eq!(m.first_at_or_after(10), 2);
        assert_eq!(m.first_at_or_after(30), 5);
    }

    proptest! {
        #[test]
        fn residue_maps_partition_the_axis(n in 1u64..200, k in 2u64..7) {
            let zero = AxisMap::Residue { k, nonzero: false };
            let one = AxisMap::Residue { k, nonzero: true };
            prop_assert_eq!(zero.len(n) + one.len(n), n);
            let mut hit = vec![0u8; n as usize];
            for m in [zero, one] {
                let mut prev = None;
                for a in 0..m.len(n) {
                    let i = m.to_field(a);
                    prop_assert!(i < n);
                    prop_assert_eq!(m.from_field(i), Some(a));
                    if let Some(p) = prev { prop_assert!(i > p); }
                    prev = Some(i);
                    hit[i as usize] += 1;
                }
            }
            prop_assert!(hit.iter().all(|&h| h == 1));
            for i in 0..n {
                for m in [zero, one] {
                    let a = m.first_at_or_after(i);
                    if a < m.len(n) { prop_assert!(m.to_field(a) >= i); }
                    if a > 0 { prop_assert!(m.to_field(a - 1) < i); }
                }
            }
        }

        #[test]
        fn alignment_contains_whole_chunks(k in 2u64..6, mult in 1u64..5, nonzero in proptest::bool::ANY) {
            let m = AxisMap::Residue { k, nonzero };
            let chunk = if nonzero { (k - 1) * mult } else { mult };
            let period = m.field_alignment(chunk);
            // chunk g covers array [g*chunk, (g+1)*chunk) which must lie in field tile [g*period, (g+1)*period)
            for g in 0..4u64 {
                let (lo, hi) = m.field_span(g * chunk, (g + 1) * chunk);
                prop_assert!(lo >= g * period && hi <= (g + 1) * period);
            }
        }
    }
}
