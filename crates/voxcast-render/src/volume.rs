//! The kernel's volume: a dense x-fastest grid of `u8` samples or `u16` codes.
//!
//! Only two sample types reach the kernels: `u8` data is kept as is; every other dtype becomes a
//! 16-bit code (`u16` and `i16` exactly, by an offset; floats and wide integers by linear
//! quantisation over their value range, 65,536 levels, finer than the 4,096-entry transfer table
//! can tell apart). `value = value_offset + code * value_scale` maps codes back to data units.
//! The buffer is padded so the kernels may read one 32-bit word at any sample index: that word
//! holds the sample and its +x neighbour (`u16`) or more (`u8`), halving the gathers.

use crate::RenderError;

/// Samples the kernels read past the last one (one 32-bit word at the last index).
pub const PAD_SAMPLES: usize = 4;

#[derive(Debug, Clone)]
pub enum Samples {
    U8(Vec<u8>),
    U16(Vec<u16>),
}

#[derive(Debug, Clone)]
pub struct Volume {
    /// (nx, ny, nz): x fastest, as a C-order numpy array of shape (nz, ny, nx).
    pub dims: [usize; 3],
    pub samples: Samples,
    pub value_offset: f64,
    pub value_scale: f64,
}

/// Element types a volume can be built from.
pub trait Element: Copy + Send + Sync {
    const NAME: &'static str;
    fn to_f64(self) -> f64;
}
macro_rules! element {
    ($t:ty, $n:expr) => {
        impl Element for $t {
            const NAME: &'static str = $n;
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
        }
    };
}
element!(u8, "uint8");
element!(u16, "uint16");
element!(i16, "int16");
element!(i8, "int8");
element!(u32, "uint32");
element!(i32, "int32");
element!(u64, "uint64");
element!(i64, "int64");
element!(f32, "float32");
element!(f64, "float64");

fn check_dims(dims: [usize; 3], len: usize) -> Result<(), RenderError> {
    if dims.iter().any(|&n| n < 2) {
        return Err(RenderError::InvalidArgument(format!(
            "a volume needs at least 2 samples along each axis, got (z, y, x) = ({}, {}, {})",
            dims[2], dims[1], dims[0]
        )));
    }
    let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if n != Some(len) {
        return Err(RenderError::InvalidArgument(format!(
            "volume buffer holds {len} samples, shape (z, y, x) = ({}, {}, {}) needs {n:?}",
            dims[2], dims[1], dims[0]
        )));
    }
    Ok(())
}

impl Volume {
    /// Builds from an x-fastest buffer; `value_range` (data units) fixes the quantisation of
    /// non-`u8` data (computed when `None`). NaN or infinite samples are an error naming the first.
    pub fn from_slice<T: Element>(
        data: &[T],
        dims: [usize; 3],
        value_range: Option<(f64, f64)>,
    ) -> Result<Self, RenderError> {
        check_dims(dims, data.len())?;
        if let Some(i) = data.iter().position(|v| !v.to_f64().is_finite()) {
            let (x, y, z) = (
                i % dims[0],
                (i / dims[0]) % dims[1],
                i / (dims[0] * dims[1]),
            );
            let count = data.iter().filter(|v| !v.to_f64().is_finite()).count();
            return Err(RenderError::InvalidData(format!(
                "volume has {count} NaN or infinite samples, the first at (z, y, x) = ({z}, {y}, {x}); \
                 replace them first (e.g. numpy.nan_to_num)"
            )));
        }
        let mut out = Self {
            dims,
            samples: Samples::U8(Vec::new()),
            value_offset: 0.0,
            value_scale: 1.0,
        };
        match T::NAME {
            "uint8" => {
                let mut v: Vec<u8> = Vec::with_capacity(data.len() + PAD_SAMPLES);
                v.extend(data.iter().map(|x| x.to_f64() as u8));
                v.resize(data.len() + PAD_SAMPLES, 0);
                out.samples = Samples::U8(v);
            }
            "uint16" | "int16" => {
                let offset = if T::NAME == "int16" { 32768.0 } else { 0.0 };
                let mut v: Vec<u16> = Vec::with_capacity(data.len() + PAD_SAMPLES);
                v.extend(data.iter().map(|x| (x.to_f64() + offset) as u16));
                v.resize(data.len() + PAD_SAMPLES, 0);
                out.samples = Samples::U16(v);
                out.value_offset = -offset;
            }
            _ => {
                let (lo, hi) = match value_range {
                    Some(r) => r,
                    None => data
                        .iter()
                        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                            let x = x.to_f64();
                            (a.min(x), b.max(x))
                        }),
                };
                if !(lo.is_finite() && hi.is_finite() && hi >= lo) {
                    return Err(RenderError::InvalidArgument(format!(
                        "bad value range ({lo}, {hi})"
                    )));
                }
                let span = if hi > lo { hi - lo } else { 1.0 };
                let k = 65535.0 / span;
                let mut v: Vec<u16> = Vec::with_capacity(data.len() + PAD_SAMPLES);
                v.extend(
                    data.iter()
                        .map(|x| ((x.to_f64() - lo) * k).round().clamp(0.0, 65535.0) as u16),
                );
                v.resize(data.len() + PAD_SAMPLES, 0);
                out.samples = Samples::U16(v);
                out.value_offset = lo;
                out.value_scale = span / 65535.0;
            }
        }
        Ok(out)
    }

    /// A volume that carries only its dims (the kernel context of paged frames).
    pub fn placeholder(dims: [usize; 3], kind_u16: bool) -> Self {
        let samples = if kind_u16 {
            Samples::U16(Vec::new())
        } else {
            Samples::U8(Vec::new())
        };
        Self {
            dims,
            samples,
            value_offset: 0.0,
            value_scale: 1.0,
        }
    }

    /// Largest sample-domain value.
    pub fn sample_max(&self) -> f64 {
        match self.samples {
            Samples::U8(_) => 255.0,
            Samples::U16(_) => 65535.0,
        }
    }

    pub fn value_of_sample(&self, s: f64) -> f64 {
        self.value_offset + s * self.value_scale
    }

    pub fn num_samples(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize, z: usize) -> f32 {
        let i = x + self.dims[0] * (y + self.dims[1] * z);
        match &self.samples {
            Samples::U8(v) => v[i] as f32,
            Samples::U16(v) => v[i] as f32,
        }
    }

    /// Trilinear sample at a voxel-space point (clamped to the grid); the reference every kernel
    /// must agree with.
    pub fn sample(&self, p: [f32; 3]) -> f32 {
        let mut i = [0usize; 3];
        let mut f = [0f32; 3];
        for a in 0..3 {
            let max_cell = (self.dims[a] - 2) as f32;
            let c = p[a].clamp(0.0, self.dims[a] as f32 - 1.0);
            let fl = c.floor().min(max_cell);
            i[a] = fl as usize;
            f[a] = c - fl;
        }
        let g = |dx: usize, dy: usize, dz: usize| self.get(i[0] + dx, i[1] + dy, i[2] + dz);
        let lx = |dy, dz| g(0, dy, dz) + f[0] * (g(1, dy, dz) - g(0, dy, dz));
        let y0 = lx(0, 0) + f[1] * (lx(1, 0) - lx(0, 0));
        let y1 = lx(0, 1) + f[1] * (lx(1, 1) - lx(0, 1));
        y0 + f[2] * (y1 - y0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions() {
        let d: Vec<f32> = (0..8).map(|i| i as f32 * 0.5 - 1.0).collect();
        let v = Volume::from_slice(&d, [2, 2, 2], None).unwrap();
        assert!(matches!(v.samples, Samples::U16(_)));
        assert!((v.value_of_sample(v.get(1, 1, 1) as f64) - 2.5).abs() < 1e-4);
        let d: Vec<i16> = vec![-32768, -1, 0, 5, 6, 7, 8, 32767];
        let v = Volume::from_slice(&d, [2, 2, 2], None).unwrap();
        assert_eq!(v.value_of_sample(v.get(0, 0, 0) as f64), -32768.0);
        assert_eq!(v.value_of_sample(v.get(1, 0, 0) as f64), -1.0);
        let d: Vec<u8> = (0..8).collect();
        let v = Volume::from_slice(&d, [2, 2, 2], None).unwrap();
        assert_eq!(v.sample([0.5, 0.5, 0.5]), 3.5);
        assert_eq!(v.sample([1.0, 1.0, 1.0]), 7.0);
    }

    #[test]
    fn nan_and_shape_errors() {
        let mut d = vec![0f32; 27];
        d[13] = f32::NAN;
        let e = Volume::from_slice(&d, [3, 3, 3], None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("(z, y, x) = (1, 1, 1)"), "{e}");
        assert!(Volume::from_slice(&[0u8; 4], [4, 1, 1], None)
            .unwrap_err()
            .to_string()
            .contains("at least 2"));
        assert!(Volume::from_slice(&[0u8; 7], [2, 2, 2], None).is_err());
    }
}
