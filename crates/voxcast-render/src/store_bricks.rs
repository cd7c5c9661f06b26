//! Bricks of a voxcast store (a 3-D store, a time step of a 4-D store, or a hyperplane cut),
//! read through the store's block cache and converted to the kernels' sample domain exactly as
//! [`crate::volume::Volume::from_slice`] converts an in-memory array, so a paged frame equals
//! the dense frame of the same data.

use std::path::Path;

use voxcast_grid::AxisSelection;
use voxcast_store::{DataType, ReadOptions, ReadPolicy, Store};

use crate::paged_volume::{BrickSource, SampleKind};
use crate::volume::{Missing, ABSENT};
use crate::RenderError;

#[derive(Debug)]
pub struct StoreBricks {
    store: Store,
    /// Store axis behind volume axis x, y, z.
    axes: [usize; 3],
    /// The fixed store axis and position (4-D stores).
    fixed: Option<(usize, f64)>,
    /// 1 (full resolution) or 2 (half: every other sample of the store, from the second, along
    /// the volume's axes, as `Store.slice(resolution="half")` takes them).
    step: usize,
    dims: [usize; 3],
    kind: SampleKind,
    /// Quantisation range (16-bit codes of floats or interpolated steps).
    range: Option<(f64, f64)>,
    i16_offset: bool,
    /// The value missing (non-finite) samples are rendered as; `None`: they are an error, or
    /// absent with `absent`.
    fill: Option<f64>,
    /// Missing samples become [`ABSENT`] codes (float data and fractional positions only: the
    /// other kinds cannot hold a missing sample).
    absent: bool,
    /// Bytes the store has read for this source (each query's `IoStats::bytes_read`).
    bytes_read: std::sync::atomic::AtomicU64,
    /// [`StoreBricks::data_identity`], found once: the leaf ranges that a missing or stale
    /// file makes the tree stream are saved under the fingerprint of the data they were read
    /// from, and the data files are walked once.
    data_identity: std::sync::OnceLock<Option<String>>,
}

fn store_err(e: voxcast_store::StoreError) -> RenderError {
    RenderError::InvalidData(e.to_string())
}

impl StoreBricks {
    /// Adds the last query's bytes read to [`BrickSource::bytes_read`].
    fn note_read(&self) {
        self.bytes_read.fetch_add(
            self.store.last_io().bytes_read,
            std::sync::atomic::Ordering::Relaxed,
        );
    }

    /// `fixed`: for a 4-D store, the axis held constant and its position (fractional positions
    /// interpolate the two neighbouring planes). `value_range` is needed for float stores and
    /// fractional positions (the store's recorded range).
    ///
    /// `options` are how the store is read (the user's `voxcast.open` choices: O_DIRECT, the
    /// I/O backend, queue depth, device profile), with their block cache budget and merge gap
    /// replaced: the cache is `cache_bytes`, and chunk ranges of a brick read merge across gaps
    /// only up to the profile's break-even gap ([`voxcast_store::DeviceProfile::break_even_gap_bytes`], 21 KB
    /// for the default flash profile), not the store's 64 KiB slicing default: a 33³ brick of a
    /// component store then reads 450 KB in 65 reads instead of 2.1 MB in 14 (its flat cells'
    /// planes lie a few KiB apart) and the demo's out-of-core brain frame takes 216–225 ms
    /// instead of 592 (zorder: 114–124 instead of 140; docs/design/volume-rendering.md).
    pub fn open(
        path: &Path,
        fixed: Option<(usize, f64)>,
        value_range: Option<(f64, f64)>,
        cache_bytes: u64,
        missing: Missing,
        options: ReadOptions,
    ) -> Result<Self, RenderError> {
        let fill = match missing {
            Missing::Fill(f) if !f.is_finite() => {
                return Err(RenderError::InvalidArgument(format!(
                    "the value for missing samples must be finite, got {f}"
                )));
            }
            Missing::Fill(f) => Some(f),
            _ => None,
        };
        let max_gap = options
            .profile
            .break_even_gap_bytes(ReadPolicy::default().max_gap);
        let store = Store::open(
            path,
            ReadOptions {
                cache_bytes,
                policy: ReadPolicy {
                    max_gap,
                    ..options.policy
                },
                ..options
            },
        )
        .map_err(store_err)?;
        let shape: Vec<usize> = store.shape().iter().map(|&s| s as usize).collect();
        let rest: Vec<usize> = match (shape.len(), fixed) {
            (3, None) => vec![0, 1, 2],
            (4, Some((a, at))) => {
                if a > 3 {
                    return Err(RenderError::InvalidArgument(format!(
                        "axis {a} is not one of the store's 4"
                    )));
                }
                if !(at.is_finite() && at >= 0.0 && at <= (shape[a] - 1) as f64) {
                    return Err(RenderError::InvalidArgument(format!(
                        "position {at} is outside axis {a}, whose grid values run 0..{}",
                        shape[a] - 1
                    )));
                }
                (0..4).filter(|&x| x != a).collect()
            }
            (3, Some(_)) => {
                return Err(RenderError::InvalidArgument(
                    "a 3-D store has no axis to fix".into(),
                ))
            }
            (4, None) => {
                return Err(RenderError::InvalidArgument(
                    "a 4-D store needs a time step or a cut to render".into(),
                ))
            }
            (n, _) => {
                return Err(RenderError::InvalidArgument(format!(
                    "can only render 3-D or 4-D stores, not {n}-D"
                )))
            }
        };
        let axes = [rest[2], rest[1], rest[0]];
        let dims = axes.map(|a| shape[a]);
        let fractional = fixed.is_some_and(|(_, at)| at.fract() != 0.0);
        let dtype = store.dtype();
        let (kind, range, i16_offset) = match dtype {
            DataType::U8 if !fractional => (SampleKind::U8, None, false),
            DataType::U16 if !fractional => (SampleKind::U16, None, false),
            DataType::I16 if !fractional => (SampleKind::U16, None, true),
            _ => {
                let r = value_range.ok_or_else(|| {
                    RenderError::InvalidArgument(
                        "rendering this store out of core needs its value range (float data or a fractional position)".into(),
                    )
                })?;
                (SampleKind::U16, Some(r), false)
            }
        };
        if let Some((lo, hi)) = range {
            crate::volume::check_value_range(lo, hi)?;
        }
        let absent = missing == Missing::Absent && range.is_some();
        // The quantisation range holds the fill value too.
        let range = match (range, fill) {
            (Some((lo, hi)), Some(f)) => Some((lo.min(f), hi.max(f))),
            (r, _) => r,
        };
        Ok(Self {
            store,
            axes,
            fixed,
            step: 1,
            dims,
            kind,
            range,
            i16_offset,
            fill,
            absent,
            bytes_read: std::sync::atomic::AtomicU64::new(0),
            data_identity: std::sync::OnceLock::new(),
        })
    }
}

impl StoreBricks {
    /// The same source at half resolution (`step` 2): the volume of the store's samples 1, 3,
    /// 5, … along each of the volume's axes (the fixed axis of a 4-D store keeps its position).
    /// A component-layout store keeps those samples in one of its components, so bricks read
    /// an eighth of the data in a few large reads; `step` 1 is full resolution.
    pub fn with_step(mut self, step: usize) -> Result<Self, RenderError> {
        match step {
            1 => return Ok(self),
            2 => {}
            _ => {
                return Err(RenderError::InvalidArgument(format!(
                    "the resolution step must be 1 (full) or 2 (half), got {step}"
                )))
            }
        }
        let shape = self.store.shape();
        let dims = self
            .axes
            .map(|a| (shape[a] as usize).saturating_sub(step - 1).div_ceil(step));
        if dims.iter().any(|&n| n < 2) {
            let full = self.axes.map(|a| shape[a]);
            return Err(RenderError::InvalidArgument(format!(
                "a volume of (x, y, z) = {full:?} samples has {dims:?} at half resolution; \
                 rendering needs at least 2 along each axis"
            )));
        }
        self.step = step;
        self.dims = dims;
        Ok(self)
    }
}

/// Leaf-range files: magic, then the store identity and its data fingerprint (8 hex digits
/// each), leaf size (u32), volume dims (3 × u64), leaf count (u64), the (min, max) pairs (u16
/// each), all little-endian, and a CRC32C of everything before it. The fingerprint (data files'
/// sizes and times) makes data rewritten by another Zarr writer count as new data.
const LEAF_RANGES_MAGIC: &[u8; 8] = b"VXLRG002";

impl StoreBricks {
    /// Where the leaf ranges of this very volume (store, fixed axis and position, sample
    /// domain) and leaf size are kept: `STORE/render/leaf-ranges-L-KEY.bin`.
    /// Whether this volume's leaf ranges are worth keeping: 3-D stores and whole steps or grid
    /// planes of 4-D ones (a file per fractional position would pile up, each used once).
    fn keeps_leaf_ranges(&self) -> bool {
        self.fixed.is_none_or(|(_, at)| at.fract() == 0.0)
    }

    fn leaf_ranges_path(&self, leaf_size: usize) -> std::path::PathBuf {
        let what = format!(
            "{:?}|{:?}|{:?}|{:?}|{}|{:?}{}",
            self.axes,
            self.fixed,
            self.range,
            self.kind,
            self.i16_offset,
            self.fill,
            // Full-resolution keys stay what they were, so existing files remain valid.
            if self.step == 1 {
                String::new()
            } else {
                format!("|step {}", self.step)
            },
        ) + if self.absent { "|absent" } else { "" };
        let key = crc32c::crc32c(what.as_bytes());
        self.store
            .root()
            .join("render")
            .join(format!("leaf-ranges-{leaf_size}-{key:08x}.bin"))
    }

    /// The store identity and its data fingerprint, as the leaf-range files record them.
    fn data_identity(&self) -> Option<String> {
        self.data_identity
            .get_or_init(|| {
                Some(self.store.identity().to_string() + &self.store.data_fingerprint().ok()?)
            })
            .clone()
    }

    fn leaf_ranges_header(&self, identity: &str, leaf_size: usize, count: usize) -> Vec<u8> {
        let mut h = Vec::with_capacity(8 + 16 + 4 + 24 + 8);
        h.extend_from_slice(LEAF_RANGES_MAGIC);
        h.extend_from_slice(identity.as_bytes());
        h.extend_from_slice(&(leaf_size as u32).to_le_bytes());
        for d in self.dims {
            h.extend_from_slice(&(d as u64).to_le_bytes());
        }
        h.extend_from_slice(&(count as u64).to_le_bytes());
        h
    }
}

impl BrickSource for StoreBricks {
    fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// A file another renderer of this volume wrote, when it is intact and its store identity is
    /// the store's (a re-converted store, a damaged or foreign file: `None`, and the tree is
    /// streamed again).
    fn load_leaf_ranges(&self, leaf_size: usize, count: usize) -> Option<Vec<(u16, u16)>> {
        if !self.keeps_leaf_ranges() {
            return None;
        }
        let identity = self.data_identity()?;
        let bytes = std::fs::read(self.leaf_ranges_path(leaf_size)).ok()?;
        let head = self.leaf_ranges_header(&identity, leaf_size, count);
        let body = head.len() + 4 * count;
        if bytes.len() != body + 4 || bytes[..head.len()] != head[..] {
            return None;
        }
        let crc = u32::from_le_bytes(bytes[body..].try_into().ok()?);
        if crc32c::crc32c(&bytes[..body]) != crc {
            return None;
        }
        Some(
            bytes[head.len()..body]
                .chunks_exact(4)
                .map(|c| {
                    (
                        u16::from_le_bytes([c[0], c[1]]),
                        u16::from_le_bytes([c[2], c[3]]),
                    )
                })
                .collect(),
        )
    }

    /// Written beside the store's data under a temporary name and renamed; a store that cannot
    /// be written to (read-only media, permissions) just keeps none.
    fn save_leaf_ranges(&self, leaf_size: usize, leaves: &[(u16, u16)]) {
        // Not into a store renamed into place since this handle opened its path.
        if !self.keeps_leaf_ranges() || self.store.check_not_replaced().is_err() {
            return;
        }
        let Some(identity) = self.data_identity() else {
            return;
        };
        let mut bytes = self.leaf_ranges_header(&identity, leaf_size, leaves.len());
        bytes.reserve(4 * leaves.len() + 4);
        for &(lo, hi) in leaves {
            bytes.extend_from_slice(&lo.to_le_bytes());
            bytes.extend_from_slice(&hi.to_le_bytes());
        }
        let crc = crc32c::crc32c(&bytes);
        bytes.extend_from_slice(&crc.to_le_bytes());
        // Best effort: a store that cannot be written to keeps none.
        let _ = voxcast_store::io::write_file_atomic(&self.leaf_ranges_path(leaf_size), &bytes);
    }

    fn bytes_read(&self) -> u64 {
        self.bytes_read.load(std::sync::atomic::Ordering::Relaxed)
    }

    fn io_backend(&self) -> Option<&'static str> {
        Some(self.store.io_backend())
    }

    fn kind(&self) -> SampleKind {
        self.kind
    }

    fn absent(&self) -> bool {
        self.absent
    }

    fn value_map(&self) -> (f64, f64) {
        let top = self.top_code();
        match (self.range, self.i16_offset) {
            (Some((lo, hi)), _) => (lo, if hi > lo { (hi - lo) / top } else { 1.0 / top }),
            (None, true) => (-32768.0, 1.0),
            (None, false) => (0.0, 1.0),
        }
    }

    fn read_box(
        &self,
        lo: [usize; 3],
        size: [usize; 3],
        out: &mut [u8],
    ) -> Result<(), RenderError> {
        let (sel, planes, w) = self.selection(lo, size);
        let mut bytes =
            vec![0u8; size.iter().product::<usize>() * planes * self.store.dtype().size()];
        self.store.read_into(&sel, &mut bytes).map_err(store_err)?;
        self.note_read();
        self.convert(lo, size, planes, w, &bytes, out)
    }

    /// All boxes in one read plan: chunks shared between them (their common faces) are read
    /// once, and neighbouring chunks coalesce into larger reads.
    fn read_boxes(
        &self,
        boxes: &[([usize; 3], [usize; 3])],
        outs: &mut [&mut [u8]],
    ) -> Result<(), RenderError> {
        let item = self.store.dtype().size();
        let plans: Vec<(Vec<AxisSelection>, usize, f64)> = boxes
            .iter()
            .map(|&(lo, size)| self.selection(lo, size))
            .collect();
        let mut bufs: Vec<Vec<u8>> = boxes
            .iter()
            .zip(&plans)
            .map(|(&(_, size), p)| vec![0u8; size.iter().product::<usize>() * p.1 * item])
            .collect();
        {
            let mut queries: Vec<(&[AxisSelection], &mut [u8])> = plans
                .iter()
                .zip(bufs.iter_mut())
                .map(|(p, b)| (p.0.as_slice(), b.as_mut_slice()))
                .collect();
            self.store.read_many(&mut queries).map_err(store_err)?;
            self.note_read();
        }
        for (((&(lo, size), p), b), out) in boxes.iter().zip(&plans).zip(&bufs).zip(outs.iter_mut())
        {
            self.convert(lo, size, p.1, p.2, b, out)?;
        }
        Ok(())
    }
}

impl StoreBricks {
    /// The code of the range's top value: 65,535, or one less where [`ABSENT`] marks missing
    /// samples (as [`crate::volume::Volume::from_slice_with`] quantises).
    fn top_code(&self) -> f64 {
        if self.absent {
            f64::from(ABSENT - 1)
        } else {
            65535.0
        }
    }

    /// The store selection of a box, its number of planes along the fixed axis (2 for a
    /// fractional position) and the interpolation weight of the second.
    fn selection(&self, lo: [usize; 3], size: [usize; 3]) -> (Vec<AxisSelection>, usize, f64) {
        let n = self.store.shape().len();
        let mut sel = vec![
            AxisSelection {
                start: 0,
                stop: 1,
                step: 1
            };
            n
        ];
        // Volume sample i is store sample (step - 1) + step · i.
        let (first, step) = (self.step as u64 - 1, self.step as u64);
        for v in 0..3 {
            let a = self.axes[v];
            sel[a] = AxisSelection {
                start: first + step * lo[v] as u64,
                stop: first + step * (lo[v] + size[v] - 1) as u64 + 1,
                step,
            };
        }
        let mut planes = 1;
        let mut w = 0.0;
        if let Some((a, at)) = self.fixed {
            let f = at.floor();
            w = at - f;
            planes = if w > 0.0 { 2 } else { 1 };
            sel[a] = AxisSelection {
                start: f as u64,
                stop: f as u64 + planes as u64,
                step: 1,
            };
        }
        (sel, planes, w)
    }

    /// The store index (numpy order) of sample `i` (x fastest) of the box at `lo` of `size`:
    /// what an error about that sample names (the first plane of a fractional position).
    fn store_index(&self, lo: [usize; 3], size: [usize; 3], i: usize) -> Vec<u64> {
        let v = [
            lo[0] + i % size[0],
            lo[1] + (i / size[0]) % size[1],
            lo[2] + i / (size[0] * size[1]),
        ];
        let mut at = vec![0u64; self.store.shape().len()];
        for (a, &axis) in self.axes.iter().enumerate() {
            at[axis] = (self.step - 1 + self.step * v[a]) as u64;
        }
        if let Some((axis, pos)) = self.fixed {
            at[axis] = pos.floor() as u64;
        }
        at
    }

    /// Store-order bytes of a box (times `planes`) → samples of the kernels' domain in `out`.
    fn convert(
        &self,
        lo: [usize; 3],
        size: [usize; 3],
        planes: usize,
        w: f64,
        bytes: &[u8],
        out: &mut [u8],
    ) -> Result<(), RenderError> {
        let count = size[0] * size[1] * size[2];
        let Some((vlo, vhi)) = self.range else {
            // Integer samples as stored (`open` quantises every fractional position, so here
            // there is one plane): copied, no detour through f32.
            match (self.kind, self.i16_offset) {
                (SampleKind::U8, _) => out[..count].copy_from_slice(&bytes[..count]),
                (SampleKind::U16, offset) => {
                    for (o, b) in out[..2 * count]
                        .chunks_exact_mut(2)
                        .zip(bytes.chunks_exact(2))
                    {
                        let b = [b[0], b[1]];
                        let c = if offset {
                            (i32::from(i16::from_ne_bytes(b)) + 32768) as u16
                        } else {
                            u16::from_ne_bytes(b)
                        };
                        o.copy_from_slice(&c.to_le_bytes());
                    }
                }
            }
            return Ok(());
        };
        // Quantised to 16-bit codes over the value range (floats, interpolated planes).
        // The remaining axes keep their store order, so output index i (x fastest) splits into
        // the part over axes before the fixed one and the part over axes after it; plane p of
        // the store-order buffer sits between them: i_before · (planes · n_after) + p · n_after
        // + i_after.
        let n_after: usize = match self.fixed {
            Some((a, _)) => (0..3)
                .filter(|&v| self.axes[v] > a)
                .map(|v| size[v])
                .product(),
            None => count,
        };
        let plane_of = |i: usize| -> (usize, usize) {
            let (before, after) = (i / n_after, i % n_after);
            let first = before * planes * n_after + after;
            (first, first + (planes - 1) * n_after)
        };
        let dtype = self.store.dtype();
        let mut vals: Vec<f32> = Vec::with_capacity(bytes.len() / dtype.size());
        dtype.extend_f32(bytes, &mut vals);
        let span = if vhi > vlo { vhi - vlo } else { 1.0 };
        let top = self.top_code();
        for i in 0..count {
            let v = if planes == 2 {
                let (e0, e1) = plane_of(i);
                // Same arithmetic as the dense path (float32 interpolation).
                (((1.0 - w) as f32) * vals[e0] + (w as f32) * vals[e1]) as f64
            } else {
                // One plane: the buffer's store order is already x fastest.
                vals[i] as f64
            };
            let v = match (v.is_finite(), self.fill) {
                (true, _) => v,
                (false, Some(f)) => f,
                (false, None) if self.absent => {
                    out[2 * i..2 * i + 2].copy_from_slice(&ABSENT.to_le_bytes());
                    continue;
                }
                (false, None) => {
                    return Err(RenderError::InvalidData(format!(
                        "the store holds NaN or infinite values, one at index {:?} (numpy \
                         order); leave them out with nan=\"transparent\" (--nan transparent) \
                         or render them as a value with nan=VALUE",
                        self.store_index(lo, size, i)
                    )))
                }
            };
            let c = ((v - vlo) * (top / span)).round().clamp(0.0, top) as u16;
            out[2 * i..2 * i + 2].copy_from_slice(&c.to_le_bytes());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;
    use voxcast_store::layout::{self, LayoutParams};
    use voxcast_store::{DeviceProfile, FieldInfo, StoreWriter};

    /// A `uint8` store of `shape` (z, y, x) in one tile, unit spacing.
    fn write_store(path: &Path, shape: [u64; 3], layout: &LayoutParams, data: &[u8]) -> PathBuf {
        let plan = layout::plan(&shape, DataType::U8, layout, 1 << 30).unwrap();
        let info = FieldInfo {
            shape: shape.to_vec(),
            dtype: DataType::U8,
            dims: ["z", "y", "x"].map(String::from).to_vec(),
            spacing: vec![1.0; 3],
            origin: vec![0.0; 3],
            source: None,
        };
        let w = StoreWriter::create(path, info, plan, 1 << 30, true).unwrap();
        assert_eq!(
            w.tile_shape(),
            shape.as_slice(),
            "one tile holds the whole field"
        );
        w.write_tile(&[0, 0, 0], data).unwrap();
        w.finish().unwrap()
    }

    /// A component store whose flat cells' planes lie a few KiB apart, so how far a brick read
    /// merges across gaps decides how many bytes it reads.
    fn component_store(dir: &Path) -> PathBuf {
        let data: Vec<u8> = (0..40 * 256 * 384u64)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        let layout = LayoutParams::Component {
            k: 2,
            cell_bytes: 4096,
        };
        write_store(&dir.join("c.zarr"), [40, 256, 384], &layout, &data)
    }

    /// The test field's value at store position (z, y, x) (what `component_store` wrote).
    fn field(z: usize, y: usize, x: usize) -> u8 {
        let i = ((z * 256 + y) * 384 + x) as u64;
        (i.wrapping_mul(2_654_435_761) >> 13) as u8
    }

    /// The first sample (x, y, z in the box) of a half-resolution box at `lo` of `size` that
    /// is not the field's sample 2 i + 1, if any.
    fn first_not_odd(out: &[u8], lo: [usize; 3], size: [usize; 3]) -> Option<[usize; 3]> {
        let mut i = 0;
        for z in 0..size[2] {
            for y in 0..size[1] {
                for x in 0..size[0] {
                    let at = [lo[0] + x, lo[1] + y, lo[2] + z].map(|v| 2 * v + 1);
                    if out[i] != field(at[2], at[1], at[0]) {
                        return Some([x, y, z]);
                    }
                    i += 1;
                }
            }
        }
        None
    }

    #[test]
    fn half_resolution_bricks_are_the_odd_samples_read_from_one_component() {
        let dir = tempfile::tempdir().unwrap();
        let path = component_store(dir.path());
        let open =
            || StoreBricks::open(&path, None, None, 0, Missing::Error, ReadOptions::default());
        let half = open().unwrap().with_step(2).unwrap();
        assert_eq!(half.dims(), [192, 128, 20]);
        let (lo, size) = ([37, 5, 2], [33, 33, 18]);
        let mut out = vec![0u8; size.iter().product()];
        half.read_box(lo, size, &mut out).unwrap();
        assert_eq!(first_not_odd(&out, lo, size), None);
        // Only the all-odd component holds them: its chunks and nothing else are read.
        let io = half.store.last_io();
        assert_eq!(io.per_array.len(), 1, "{:?}", io.per_array);
        assert_eq!(io.per_array[0].name, "c111");
        // The same box at full resolution reads every component, many times the bytes.
        let full = open().unwrap();
        full.read_box([74, 10, 4], [65, 65, 35], &mut vec![0u8; 65 * 65 * 35])
            .unwrap();
        assert!(full.bytes_read() > 4 * half.bytes_read());
        for bad in [0, 3] {
            assert!(open().unwrap().with_step(bad).is_err());
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]
        /// Any box of the half-resolution volume holds the store's samples 2 i + 1 (the
        /// Python tests read zorder stores too).
        #[test]
        fn half_resolution_boxes_are_the_odd_samples(
            lo in (0usize..150, 0usize..100, 0usize..16),
            size in (1usize..34, 1usize..34, 1usize..5),
        ) {
            let path = HALF_STORE.with(|p| p.clone());
            let half = StoreBricks::open(&path, None, None, 1 << 20, Missing::Error, ReadOptions::default())
                .unwrap()
                .with_step(2)
                .unwrap();
            let dims = half.dims();
            let lo = [lo.0, lo.1, lo.2];
            let size = [size.0, size.1, size.2];
            let size: [usize; 3] = std::array::from_fn(|a| size[a].min(dims[a] - lo[a]));
            let mut out = vec![0u8; size.iter().product()];
            half.read_box(lo, size, &mut out).unwrap();
            proptest::prop_assert_eq!(first_not_odd(&out, lo, size), None);
        }
    }

    thread_local! {
        /// One component store for every case (kept for the test process's life).
        static HALF_STORE: PathBuf = {
            let dir = Box::leak(Box::new(tempfile::tempdir().unwrap()));
            component_store(dir.path())
        };
    }

    #[test]
    fn half_resolution_needs_two_samples_per_axis() {
        let dir = tempfile::tempdir().unwrap();
        let path = write_store(
            &dir.path().join("thin.zarr"),
            [3, 64, 64],
            &LayoutParams::Zorder { cell_bytes: 4096 },
            &[7u8; 3 * 64 * 64],
        );
        let src = StoreBricks::open(&path, None, None, 0, Missing::Error, ReadOptions::default())
            .unwrap();
        let err = src.with_step(2).unwrap_err().to_string();
        assert!(
            err.contains("half resolution") && err.contains("[32, 32, 1]"),
            "{err}"
        );
    }

    #[test]
    fn brick_reads_merge_gaps_up_to_the_profiles_break_even_gap() {
        let dir = tempfile::tempdir().unwrap();
        let path = component_store(dir.path());
        let read = |profile: DeviceProfile| {
            let options = ReadOptions {
                profile,
                ..ReadOptions::default()
            };
            let src = StoreBricks::open(&path, None, None, 0, Missing::Error, options).unwrap();
            let mut out = vec![0u8; 33 * 33 * 33];
            src.read_box([100, 60, 3], [33, 33, 33], &mut out).unwrap();
            assert_eq!(src.bytes_read(), src.store.last_io().bytes_read);
            (out, src.bytes_read())
        };
        let with_rate = |reads_per_sec: f64| DeviceProfile {
            reads_per_sec: vec![(1, reads_per_sec)],
            ..DeviceProfile::default()
        };
        // The default flash profile (21 KB), a slow-seeking disk (MBs: every gap merges) and a
        // device whose reads cost nothing (only touching ranges merge).
        let (flash, flash_bytes) = read(DeviceProfile::default());
        let (seeking, seeking_bytes) = read(with_rate(100.0));
        let (free, free_bytes) = read(with_rate(1e15));
        assert_eq!(flash, seeking);
        assert_eq!(flash, free);
        assert!(
            free_bytes < flash_bytes && flash_bytes < seeking_bytes,
            "{free_bytes} {flash_bytes} {seeking_bytes}"
        );
    }
}
