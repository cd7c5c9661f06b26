//! Element types a store may hold, with their Zarr v3 names.

use crate::error::{Result, StoreError};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DataType {
    U8,
    U16,
    I16,
    F32,
    F64,
}

impl DataType {
    pub const ALL: [DataType; 5] = [
        DataType::U8,
        DataType::U16,
        DataType::I16,
        DataType::F32,
        DataType::F64,
    ];

    /// The Zarr v3 `data_type` name (also numpy's dtype name).
    pub fn zarr_name(self) -> &'static str {
        match self {
            DataType::U8 => "uint8",
            DataType::U16 => "uint16",
            DataType::I16 => "int16",
            DataType::F32 => "float32",
            DataType::F64 => "float64",
        }
    }

    pub fn parse(name: &str) -> Result<DataType> {
        DataType::ALL.into_iter().find(|d| d.zarr_name() == name).ok_or_else(|| {
            StoreError::Dtype(format!(
                "unsupported dtype {name:?}: voxcast stores uint8, uint16, int16, float32 or float64"
            ))
        })
    }

    pub fn size(self) -> usize {
        match self {
            DataType::U8 => 1,
            DataType::U16 | DataType::I16 => 2,
            DataType::F32 => 4,
            DataType::F64 => 8,
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, DataType::F32 | DataType::F64)
    }

    /// Appends the elements of `bytes` (native-endian, this type) to `out` as f32 (f64 rounds).
    pub fn extend_f32(self, bytes: &[u8], out: &mut Vec<f32>) {
        fn conv<const N: usize>(bytes: &[u8], out: &mut Vec<f32>, f: impl Fn([u8; N]) -> f32) {
            out.extend(bytes.chunks_exact(N).map(|c| {
                let mut a = [0u8; N];
                a.copy_from_slice(c);
                f(a)
            }));
        }
        match self {
            DataType::U8 => out.extend(bytes.iter().map(|&b| f32::from(b))),
            DataType::U16 => conv::<2>(bytes, out, |a| f32::from(u16::from_ne_bytes(a))),
            DataType::I16 => conv::<2>(bytes, out, |a| f32::from(i16::from_ne_bytes(a))),
            DataType::F32 => conv::<4>(bytes, out, f32::from_ne_bytes),
            DataType::F64 => conv::<8>(bytes, out, |a| f64::from_ne_bytes(a) as f32),
        }
    }

    /// `(min, max)` of the finite values of `bytes` (native-endian elements of this type): NaN
    /// and ±inf ignored; `None` if no finite or integer value was seen.
    pub fn value_range(self, bytes: &[u8]) -> Option<(f64, f64)> {
        fn fold<const N: usize>(bytes: &[u8], conv: impl Fn([u8; N]) -> f64) -> Option<(f64, f64)> {
            let mut lo = f64::INFINITY;
            let mut hi = f64::NEG_INFINITY;
            for c in bytes.chunks_exact(N) {
                let mut a = [0u8; N];
                a.copy_from_slice(c);
                let v = conv(a);
                // The range of the finite samples: NaN and ±inf (missing data, overflow) would
                // make it useless, and ±inf is not valid JSON in the store's metadata.
                if !v.is_finite() {
                    continue;
                }
                if v < lo {
                    lo = v;
                }
                if v > hi {
                    hi = v;
                }
            }
            (lo <= hi).then_some((lo, hi))
        }
        match self {
            DataType::U8 => {
                let lo = bytes.iter().copied().min()?;
                let hi = bytes.iter().copied().max()?;
                Some((f64::from(lo), f64::from(hi)))
            }
            DataType::U16 => fold::<2>(bytes, |a| f64::from(u16::from_ne_bytes(a))),
            DataType::I16 => fold::<2>(bytes, |a| f64::from(i16::from_ne_bytes(a))),
            DataType::F32 => fold::<4>(bytes, |a| f64::from(f32::from_ne_bytes(a))),
            DataType::F64 => fold::<8>(bytes, f64::from_ne_bytes),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_roundtrip_and_reject_unknown() {
        for d in DataType::ALL {
            assert_eq!(DataType::parse(d.zarr_name()).ok(), Some(d));
        }
        assert!(DataType::parse("int64").is_err());
    }

    #[test]
    fn value_range_ignores_nan_and_infinities() {
        let v: Vec<u8> = [
            1.0f32,
            f32::NAN,
            -3.0,
            f32::INFINITY,
            2.5,
            f32::NEG_INFINITY,
        ]
        .iter()
        .flat_map(|x| x.to_ne_bytes())
        .collect();
        assert_eq!(DataType::F32.value_range(&v), Some((-3.0, 2.5)));
        let all_nan: Vec<u8> = [f32::NAN; 3].iter().flat_map(|x| x.to_ne_bytes()).collect();
        assert_eq!(DataType::F32.value_range(&all_nan), None);
        let inf: Vec<u8> = [f64::INFINITY, 7.0]
            .iter()
            .flat_map(|x| x.to_ne_bytes())
            .collect();
        assert_eq!(DataType::F64.value_range(&inf), Some((7.0, 7.0)));
        assert_eq!(
            DataType::I16.value_range(&[0xff, 0xff, 5, 0]),
            Some((-1.0, 5.0))
        );
    }
}
