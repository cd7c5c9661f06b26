//! The kernel's volume: a dense grid of `u8` samples or `u16` codes, stored brick-major.
//!
//! Only two sample types reach the kernels: `u8` data is kept as is; every other dtype becomes a
//! 16-bit code (`u16` and `i16` exactly, by an offset; floats and wide integers by linear
//! quantisation over their value range, 65,536 levels, finer than the 4,096-entry transfer table
//! can tell apart). `value = value_offset + code * value_scale` maps codes back to data units.
//!
//! **Layout.** The cells are cut into bricks of [`BRICK_CELLS`]³ (the brick pool's shape); each
//! brick stores its [`BRICK_SAMPLES_EDGE`]³ samples (its cells' far faces too, shared with the
//! next brick) x fastest, and bricks follow each other every [`Volume::brick_stride`] elements in
//! x-fastest brick order. So a cell's 8 corners always lie in one brick, 33 and 1,089 elements
//! apart instead of a row and a slice of the whole volume: the kernels' lanes, which skipping,
//! refills and terminations spread to different depths, share cache lines again (kernel-only
//! AVX-512 frames 12–25 % faster than with the x-fastest layout on the render benchmark's
//! denser data sets; docs/design/volume-rendering.md). It costs 1.1× the samples' memory where
//! the cells fill whole bricks (257³; 256³ too), more where last bricks are mostly empty (the MRI
//! brain 316×370×301: 1.23×, 258³: 1.52×; small grids up to 3.4×, 66³: 0.97 MB); an axis
//! thinner than a brick is stored only as thick as it is. Renderers check it against their
//! memory budget (`Volume::prepared_bytes`). The stride leaves room for the kernels' one 32-bit
//! read at any corner (the sample and its +x neighbour, `u16`, or more, `u8`) and is rounded up
//! to a cache line.

use crate::RenderError;

/// Cells per brick edge.
pub const BRICK_CELLS: usize = 32;
/// `log2(BRICK_CELLS)`.
pub const BRICK_CELLS_SHIFT: u32 = BRICK_CELLS.trailing_zeros();
/// Samples per brick edge: the cells and their far faces (fewer along an axis thinner than a
/// brick, see [`Volume::brick_edge`]).
pub const BRICK_SAMPLES_EDGE: usize = BRICK_CELLS + 1;

/// The 16-bit code of a missing (NaN or infinite) sample in a volume that renders missing
/// samples as absent ([`Volume::absent`]); finite values then take codes `0..ABSENT`. A
/// trilinear sample with an absent corner is itself absent: every kernel leaves it out, as
/// marching cubes leaves out cubes with a missing corner.
pub const ABSENT: u16 = u16::MAX;

/// What becomes of missing (NaN or infinite) samples of float data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Missing {
    /// They are an error naming one.
    Error,
    /// They are rendered as this (finite) value.
    Fill(f64),
    /// They are absent: cells touching one add nothing to a ray ([`ABSENT`]).
    Absent,
}

#[derive(Debug, Clone)]
pub enum Samples {
    U8(Vec<u8>),
    U16(Vec<u16>),
}

#[derive(Debug, Clone)]
pub struct Volume {
    /// (nx, ny, nz), as a C-order numpy array of shape (nz, ny, nx).
    pub dims: [usize; 3],
    /// Bricks per axis: `ceil((n - 1) / BRICK_CELLS)`.
    pub brick_dims: [usize; 3],
    /// Samples per brick edge: `min(BRICK_SAMPLES_EDGE, n)` (a grid thinner than a brick along
    /// an axis is one brick that thick, so a slab of a few slices is not padded to 33).
    pub brick_edge: [usize; 3],
    /// Elements from one brick to the next: the brick's samples and 4 more (the kernels' 32-bit
    /// read at its last corner), rounded up to a cache line.
    pub brick_stride: usize,
    /// Brick-major (see the module docs): `num_bricks() * brick_stride` elements.
    pub samples: Samples,
    pub value_offset: f64,
    pub value_scale: f64,
    /// 16-bit codes equal to [`ABSENT`] are missing samples (see there); finite values are
    /// quantised to `0..ABSENT`. Only float data has missing samples.
    pub absent: bool,
}

/// Element types a volume can be built from.
pub trait Element: Copy + Send + Sync {
    const NAME: &'static str;
    fn to_f64(self) -> f64;
    /// Whether values of the type can be NaN or infinite.
    const FLOAT: bool = false;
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
impl Element for f32 {
    const NAME: &'static str = "float32";
    const FLOAT: bool = true;
    #[inline]
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
}
impl Element for f64 {
    const NAME: &'static str = "float64";
    const FLOAT: bool = true;
    #[inline]
    fn to_f64(self) -> f64 {
        self
    }
}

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

/// A quantisation range: finite, ordered, and with a finite span (±1.7e308 data would quantise
/// every sample to one code and render as that).
pub fn check_value_range(lo: f64, hi: f64) -> Result<(), RenderError> {
    if !(lo.is_finite() && hi.is_finite() && hi >= lo) {
        return Err(RenderError::InvalidArgument(format!(
            "bad value range ({lo}, {hi})"
        )));
    }
    if !(hi - lo).is_finite() {
        return Err(RenderError::InvalidArgument(format!(
            "the value range ({lo:e}, {hi:e}) spans more than a float64 holds; rescale the data"
        )));
    }
    Ok(())
}

fn brick_dims_of(dims: [usize; 3]) -> [usize; 3] {
    dims.map(|n| n.saturating_sub(1).div_ceil(BRICK_CELLS).max(1))
}

fn brick_edge_of(dims: [usize; 3]) -> [usize; 3] {
    dims.map(|n| n.clamp(1, BRICK_SAMPLES_EDGE))
}

fn brick_stride_of(dims: [usize; 3]) -> usize {
    let e = brick_edge_of(dims);
    (e[0] * e[1] * e[2] + 4).next_multiple_of(64)
}

impl Volume {
    /// Bytes [`Volume::from_slice`] allocates for a grid of `dims` with `sample_bytes`-byte
    /// samples (1 for `u8`, 2 for 16-bit codes); `None` on overflow.
    pub fn prepared_bytes(dims: [usize; 3], sample_bytes: usize) -> Option<usize> {
        brick_dims_of(dims)
            .iter()
            .try_fold(brick_stride_of(dims) * sample_bytes, |a, &n| {
                a.checked_mul(n)
            })
    }

    /// Builds from an x-fastest buffer; `value_range` (data units) fixes the quantisation of
    /// non-`u8` data (computed when `None`). NaN or infinite samples are an error naming the first.
    pub fn from_slice<T: Element>(
        data: &[T],
        dims: [usize; 3],
        value_range: Option<(f64, f64)>,
    ) -> Result<Self, RenderError> {
        Self::from_slice_with(data, dims, value_range, false)
    }

    /// [`Volume::from_slice`]; with `absent`, missing samples of float data become [`ABSENT`]
    /// codes instead of an error (the value range, when computed, is the finite values'), and
    /// finite values are quantised to `0..ABSENT`. Data that cannot be NaN ignores `absent`.
    pub fn from_slice_with<T: Element>(
        data: &[T],
        dims: [usize; 3],
        value_range: Option<(f64, f64)>,
        absent: bool,
    ) -> Result<Self, RenderError> {
        check_dims(dims, data.len())?;
        let absent = absent && T::FLOAT;
        if absent {
            return Self::from_floats_absent(data, dims, value_range);
        }
        if let Some(i) = data.iter().position(|v| !v.to_f64().is_finite()) {
            let (x, y, z) = (
                i % dims[0],
                (i / dims[0]) % dims[1],
                i / (dims[0] * dims[1]),
            );
            let count = data.iter().filter(|v| !v.to_f64().is_finite()).count();
            return Err(RenderError::InvalidData(format!(
                "volume has {count} NaN or infinite samples, the first at (z, y, x) = ({z}, {y}, {x}); \
                 leave them out with nan=\"transparent\" (--nan transparent), render them as a \
                 value with nan=VALUE, or replace them first (numpy.nan_to_num)"
            )));
        }
        let mut out = Self::without_samples(dims, Samples::U8(Vec::new()), 0.0, 1.0, false);
        match T::NAME {
            "uint8" => {
                out.samples = Samples::U8(out.brick_major(data, |x| x.to_f64() as u8));
            }
            "uint16" | "int16" => {
                let offset = if T::NAME == "int16" { 32768.0 } else { 0.0 };
                out.samples = Samples::U16(out.brick_major(data, |x| (x.to_f64() + offset) as u16));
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
                check_value_range(lo, hi)?;
                let span = if hi > lo { hi - lo } else { 1.0 };
                let k = 65535.0 / span;
                out.samples = Samples::U16(out.brick_major(data, |x| {
                    ((x.to_f64() - lo) * k).round().clamp(0.0, 65535.0) as u16
                }));
                out.value_offset = lo;
                out.value_scale = span / 65535.0;
            }
        }
        Ok(out)
    }

    /// Float data with missing samples as [`ABSENT`] codes (see [`Volume::from_slice_with`]).
    fn from_floats_absent<T: Element>(
        data: &[T],
        dims: [usize; 3],
        value_range: Option<(f64, f64)>,
    ) -> Result<Self, RenderError> {
        let (lo, hi) = match value_range {
            Some(r) => r,
            None => {
                let r = data
                    .iter()
                    .map(|x| x.to_f64())
                    .filter(|x| x.is_finite())
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                        (a.min(x), b.max(x))
                    });
                // No finite sample at all: any range; every sample is absent.
                if r.0 > r.1 {
                    (0.0, 1.0)
                } else {
                    r
                }
            }
        };
        check_value_range(lo, hi)?;
        let span = if hi > lo { hi - lo } else { 1.0 };
        let top = f64::from(ABSENT - 1);
        let k = top / span;
        let mut out = Self::without_samples(dims, Samples::U8(Vec::new()), lo, span / top, true);
        out.samples = Samples::U16(out.brick_major(data, |x| {
            let v = x.to_f64();
            if v.is_finite() {
                ((v - lo) * k).round().clamp(0.0, top) as u16
            } else {
                ABSENT
            }
        }));
        Ok(out)
    }

    /// The brick-major copy of an x-fastest buffer of `self.dims`, each sample converted once per
    /// brick holding it. Brick samples past the grid's far faces (partial last bricks) repeat the
    /// face, so they hold valid values although no cell reads them.
    fn brick_major<T: Copy + Sync, U: Copy + Default + Send>(
        &self,
        data: &[T],
        conv: impl Fn(T) -> U + Sync,
    ) -> Vec<U> {
        let d = self.dims;
        let bd = self.brick_dims;
        let e = self.brick_edge;
        let (row_y, row_z) = (self.row_y(), self.row_z());
        let stride = self.brick_stride;
        let mut out = vec![U::default(); self.num_bricks() * stride];
        let fill = |b: usize, brick: &mut [U]| {
            let (bx, by, bz) = (b % bd[0], (b / bd[0]) % bd[1], b / (bd[0] * bd[1]));
            let x0 = bx * BRICK_CELLS;
            let nx = (d[0] - x0).min(e[0]);
            for lz in 0..e[2] {
                let z = (bz * BRICK_CELLS + lz).min(d[2] - 1);
                for ly in 0..e[1] {
                    let y = (by * BRICK_CELLS + ly).min(d[1] - 1);
                    let src = &data[x0 + d[0] * (y + d[1] * z)..][..nx];
                    let dst = &mut brick[ly * row_y + lz * row_z..][..e[0]];
                    for (o, &v) in dst.iter_mut().zip(src) {
                        *o = conv(v);
                    }
                    let last = dst[nx - 1];
                    dst[nx..].iter_mut().for_each(|o| *o = last);
                }
            }
        };
        // Bricks are independent: split them over the cores.
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let per = self.num_bricks().div_ceil(threads).max(1);
        std::thread::scope(|s| {
            for (ci, chunk) in out.chunks_mut(per * stride).enumerate() {
                let fill = &fill;
                s.spawn(move || {
                    for (j, brick) in chunk.chunks_exact_mut(stride).enumerate() {
                        fill(ci * per + j, brick);
                    }
                });
            }
        });
        out
    }

    /// A volume that carries only its dims (the kernel context of paged frames).
    pub fn placeholder(dims: [usize; 3], kind_u16: bool, absent: bool) -> Self {
        let samples = if kind_u16 {
            Samples::U16(Vec::new())
        } else {
            Samples::U8(Vec::new())
        };
        Self::without_samples(dims, samples, 0.0, 1.0, absent && kind_u16)
    }

    /// The grid geometry of `dims` with `samples` (filled by the caller) and their value map.
    fn without_samples(
        dims: [usize; 3],
        samples: Samples,
        value_offset: f64,
        value_scale: f64,
        absent: bool,
    ) -> Self {
        Self {
            dims,
            brick_dims: brick_dims_of(dims),
            brick_edge: brick_edge_of(dims),
            brick_stride: brick_stride_of(dims),
            samples,
            value_offset,
            value_scale,
            absent,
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

    pub fn num_bricks(&self) -> usize {
        self.brick_dims.iter().product()
    }

    /// Elements from a sample to its +y neighbour within a brick.
    #[inline]
    pub fn row_y(&self) -> usize {
        self.brick_edge[0]
    }

    /// Elements from a sample to its +z neighbour within a brick.
    #[inline]
    pub fn row_z(&self) -> usize {
        self.brick_edge[0] * self.brick_edge[1]
    }

    /// Element index of the first corner of `cell` (each axis ≤ n - 2): its other corners are
    /// at `+ {0, 1} + {0, row_y()} + {0, row_z()}`.
    #[inline]
    pub fn cell_base(&self, cell: [usize; 3]) -> usize {
        let b = cell.map(|c| c >> BRICK_CELLS_SHIFT);
        let l = cell.map(|c| c & (BRICK_CELLS - 1));
        let bd = self.brick_dims;
        (b[0] + bd[0] * (b[1] + bd[1] * b[2])) * self.brick_stride
            + l[0]
            + self.row_y() * l[1]
            + self.row_z() * l[2]
    }

    /// Element index of sample (x, y, z) (one of the bricks holding it).
    #[inline]
    pub fn index(&self, x: usize, y: usize, z: usize) -> usize {
        let bd = self.brick_dims;
        let split = |i: usize, n: usize| {
            let b = (i >> BRICK_CELLS_SHIFT).min(n - 1);
            (b, i - b * BRICK_CELLS)
        };
        let (bx, lx) = split(x, bd[0]);
        let (by, ly) = split(y, bd[1]);
        let (bz, lz) = split(z, bd[2]);
        (bx + bd[0] * (by + bd[1] * bz)) * self.brick_stride
            + lx
            + self.row_y() * ly
            + self.row_z() * lz
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize, z: usize) -> f32 {
        let i = self.index(x, y, z);
        match &self.samples {
            Samples::U8(v) => v[i] as f32,
            Samples::U16(v) => v[i] as f32,
        }
    }

    /// Trilinear sample at a voxel-space point (clamped to the grid); the reference every kernel
    /// must agree with. NaN where the cell has an [`ABSENT`] corner ([`Volume::absent`]).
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
        if self.absent && (0..8).any(|c| g(c & 1, c >> 1 & 1, c >> 2 & 1) == f32::from(ABSENT)) {
            return f32::NAN;
        }
        let lerp = crate::kernel::scalar::lerp;
        let lx = |dy, dz| lerp(g(0, dy, dz), g(1, dy, dz), f[0]);
        let y0 = lerp(lx(0, 0), lx(1, 0), f[1]);
        let y1 = lerp(lx(0, 1), lx(1, 1), f[1]);
        lerp(y0, y1, f[2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_samples_become_absent_codes() {
        let mut d = vec![0.0f32, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, f32::NAN];
        assert!(Volume::from_slice(&d, [2, 2, 2], None).is_err());
        let v = Volume::from_slice_with(&d, [2, 2, 2], None, true).unwrap();
        assert!(v.absent);
        // The range is the finite values' (0..6), over codes 0..ABSENT - 1.
        assert_eq!(v.get(0, 0, 0), 0.0);
        assert_eq!(v.get(0, 1, 1), f32::from(ABSENT - 1));
        assert_eq!(v.get(1, 1, 1), f32::from(ABSENT));
        assert!((v.value_of_sample(f64::from(ABSENT - 1)) - 6.0).abs() < 1e-9);
        assert!(v.sample([0.5, 0.5, 0.5]).is_nan());
        // Data that cannot be NaN ignores `absent`; so does float data without missing samples
        // apart from its coding.
        let u = Volume::from_slice_with(&[7u8; 8], [2, 2, 2], None, true).unwrap();
        assert!(!u.absent && u.get(1, 1, 1) == 7.0);
        d[7] = 7.0;
        let f = Volume::from_slice_with(&d, [2, 2, 2], None, true).unwrap();
        assert!(f.absent && f.sample([0.5, 0.5, 0.5]).is_finite());
        // Only missing samples: every sample absent, no error.
        let n = Volume::from_slice_with(&[f64::NAN; 8], [2, 2, 2], None, true).unwrap();
        assert!(n.sample([0.2, 0.7, 0.1]).is_nan());
    }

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

    /// Every sample reads back through `get`, and every cell's 8 corners
    /// sit at `cell_base` + the brick offsets, on grids with full and partial last bricks.
    #[test]
    fn brick_major_layout() {
        for dims in [
            [2, 2, 2],
            [9, 9, 9],
            [33, 2, 9],
            [40, 3, 34],
            [5, 66, 2],
            [34, 33, 35],
        ] {
            let n = dims[0] * dims[1] * dims[2];
            let data: Vec<u16> = (0..n).map(|i| (i * 7919 % 65521) as u16).collect();
            let v = Volume::from_slice(&data, dims, None).unwrap();
            let Samples::U16(buf) = &v.samples else {
                panic!("u16 data keeps u16 codes")
            };
            assert_eq!(buf.len(), v.num_bricks() * v.brick_stride);
            assert_eq!(Volume::prepared_bytes(dims, 2), Some(2 * buf.len()));
            let at = |x: usize, y: usize, z: usize| data[x + dims[0] * (y + dims[1] * z)];
            for z in 0..dims[2] {
                for y in 0..dims[1] {
                    for x in 0..dims[0] {
                        assert_eq!(
                            v.get(x, y, z),
                            f32::from(at(x, y, z)),
                            "{dims:?} ({x}, {y}, {z})"
                        );
                    }
                }
            }
            for z in 0..dims[2] - 1 {
                for y in 0..dims[1] - 1 {
                    for x in 0..dims[0] - 1 {
                        let b = v.cell_base([x, y, z]);
                        for (dz, dy, dx) in (0..8).map(|c| (c >> 2, (c >> 1) & 1, c & 1)) {
                            let o = dx + v.row_y() * dy + v.row_z() * dz;
                            assert_eq!(buf[b + o], at(x + dx, y + dy, z + dz), "{dims:?}");
                        }
                    }
                }
            }
        }
    }

    /// Bricks cost 1.1× the samples where the cells fill whole bricks, also for slabs thinner
    /// than a brick; a partial last brick per axis adds up to 15 % per axis at 258 samples.
    #[test]
    fn prepared_memory_stays_near_the_samples() {
        for (dims, bound) in [
            ([257, 257, 257], 1.1),
            ([2049, 2049, 3], 1.1),
            ([1025, 7, 897], 1.1),
            ([301, 370, 316], 1.25),
            ([258, 258, 258], 1.55),
        ] {
            let samples = dims[0] * dims[1] * dims[2];
            let bytes = Volume::prepared_bytes(dims, 1).unwrap();
            assert!(
                bytes as f64 <= bound * samples as f64,
                "{dims:?}: {bytes} for {samples}"
            );
        }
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
