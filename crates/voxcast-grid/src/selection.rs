//! Per-axis selections and their restriction to a stored array.

use crate::component::AxisMap;

/// A numpy-style `start:stop:step` selection along one field axis, normalised: `step ≥ 1`,
/// `start ≤ stop ≤ len`. Negative steps are handled by the caller (read forward, then flip a view).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AxisSelection {
    pub start: u64,
    pub stop: u64,
    pub step: u64,
}

impl AxisSelection {
    pub fn full(len: u64) -> Self {
        AxisSelection {
            start: 0,
            stop: len,
            step: 1,
        }
    }

    pub fn single(index: u64) -> Self {
        AxisSelection {
            start: index,
            stop: index + 1,
            step: 1,
        }
    }

    /// Number of selected indices.
    pub fn len(&self) -> u64 {
        if self.stop <= self.start {
            0
        } else {
            (self.stop - self.start).div_ceil(self.step)
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The selected field indices that `map` holds, as `(array index, output index)` pairs in
    /// increasing order of both.
    pub fn restrict(&self, map: &AxisMap, field_len: u64) -> Vec<(u64, u64)> {
        let mut out = Vec::new();
        let array_len = map.len(field_len);
        match *map {
            AxisMap::Identity => {
                let mut i = self.start;
                let mut o = 0;
                while i < self.stop {
                    out.push((i, o));
                    i += self.step;
                    o += 1;
                }
            }
            AxisMap::Residue { .. } | AxisMap::Offset { .. } => {
                // Walk whichever sequence is shorter: the selection or the array's indices in range.
                let a0 = map.first_at_or_after(self.start);
                let a1 = map.first_at_or_after(self.stop).min(array_len);
                if self.step == 1 || (a1.saturating_sub(a0)) < self.len() {
                    for a in a0..a1 {
                        let i = map.to_field(a);
                        if (i - self.start).is_multiple_of(self.step) {
                            out.push((a, (i - self.start) / self.step));
                        }
                    }
                } else {
                    let mut i = self.start;
                    let mut o = 0;
                    while i < self.stop {
                        if let Some(a) = map.from_field(i) {
                            out.push((a, o));
                        }
                        i += self.step;
                        o += 1;
                    }
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn restrictions_partition_the_selection(n in 1u64..120, k in 2u64..5, start in 0u64..120, len in 0u64..120, step in 1u64..7) {
            let start = start.min(n);
            let stop = (start + len).min(n);
            let sel = AxisSelection { start, stop, step };
            let mut outputs = Vec::new();
            for nonzero in [false, true] {
                let m = AxisMap::Residue { k, nonzero };
                for (a, o) in sel.restrict(&m, n) {
                    prop_assert_eq!(m.to_field(a), start + o * step);
                    outputs.push(o);
                }
            }
            outputs.sort_unstable();
            prop_assert_eq!(outputs, (0..sel.len()).collect::<Vec<_>>());
        }
    }
}
