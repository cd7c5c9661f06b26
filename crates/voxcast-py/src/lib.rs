//! PyO3 bindings of voxcast: thin handles over the Rust store, writer and calibration. The Python
//! package (`python/voxcast`) wraps these with the documented API; nothing here is public API.
//!
//! Copy rules: `NativeStore.read` allocates one numpy array and the reader scatters into it directly
//! (no intermediate copy); `StoreWriter.write_tile` borrows the caller's C-contiguous array without
//! copying. The GIL is released during I/O.

mod render;

use std::path::PathBuf;

use numpy::{
    Element, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::{
    PyFileExistsError, PyFileNotFoundError, PyIndexError, PyOSError, PyTypeError, PyValueError,
};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use voxcast_grid::AxisSelection;
use voxcast_index::store_index::{plan_regions, IndexKind, RegionSpec, StoreIndex};
use voxcast_iso::cut_to_mesh::{cut_to_mesh, cut_to_whole_mesh, CutOptions, CutStats};
use voxcast_store::calibrate::{calibrate as run_calibration, CalibrateOptions};
use voxcast_store::io::IoBackend;
use voxcast_store::layout::tuned::TunedOptions;
use voxcast_store::layout::{self, LayoutParams, PAGE_BYTES};
use voxcast_store::{
    DataType, DeviceProfile, FieldInfo, ReadOptions, ReadPolicy, Store, StoreError, StoreWriter,
};

pyo3::create_exception!(
    _native,
    VoxcastError,
    pyo3::exceptions::PyException,
    "Base class of voxcast's errors."
);
pyo3::create_exception!(
    _native,
    StoreFormatError,
    VoxcastError,
    "A store's metadata is missing, malformed or inconsistent."
);
pyo3::create_exception!(
    _native,
    CorruptStoreError,
    StoreFormatError,
    "A shard file is truncated or fails its checksum."
);

pyo3::create_exception!(
    _native,
    CorruptIndexError,
    CorruptStoreError,
    "An index file is truncated, malformed or fails its checksum."
);
pyo3::create_exception!(
    _native,
    StoreReplacedError,
    StoreFormatError,
    "The store at a path was replaced (re-converted) after this handle opened it."
);
pyo3::create_exception!(
    _native,
    StaleIndexError,
    StoreFormatError,
    "An index was built for another version of its store."
);

/// Maps each store error once, to the Python exception a user expects.
fn to_py(e: StoreError) -> PyErr {
    let msg = e.to_string();
    match e {
        StoreError::NotFound { .. } => PyFileNotFoundError::new_err(msg),
        StoreError::Exists { .. } => PyFileExistsError::new_err(msg),
        StoreError::Io { .. } => PyOSError::new_err(msg),
        StoreError::Metadata { .. } => StoreFormatError::new_err(msg),
        StoreError::Corrupt { .. } => CorruptStoreError::new_err(msg),
        StoreError::CorruptIndex { .. } => CorruptIndexError::new_err(msg),
        StoreError::StaleIndex { .. } => StaleIndexError::new_err(msg),
        StoreError::Replaced { .. } => StoreReplacedError::new_err(msg),
        StoreError::InvalidArgument(_) => PyValueError::new_err(msg),
        StoreError::OutOfRange(_) => PyIndexError::new_err(msg),
        StoreError::Dtype(_) => PyTypeError::new_err(msg),
    }
}

fn json_err(what: &str, e: serde_json::Error) -> PyErr {
    PyValueError::new_err(format!("{what}: {e}"))
}

pub(crate) fn parse_profile(profile_json: Option<&str>) -> PyResult<DeviceProfile> {
    match profile_json {
        None => Ok(DeviceProfile::default()),
        Some(s) => serde_json::from_str(s).map_err(|e| json_err("device profile", e)),
    }
}

fn parse_layout(spec: &serde_json::Value, ndim: usize) -> PyResult<LayoutParams> {
    let name = spec.get("name").and_then(|v| v.as_str()).unwrap_or("");
    let k = spec.get("k").and_then(|v| v.as_u64()).unwrap_or(2);
    let cell_bytes = spec
        .get("cell_bytes")
        .and_then(|v| v.as_u64())
        .unwrap_or(PAGE_BYTES);
    Ok(match name {
        "lexicographic" => {
            let priority = match spec.get("priority").and_then(|v| v.as_array()) {
                Some(p) => p
                    .iter()
                    .map(|x| x.as_u64().map(|x| x as usize))
                    .collect::<Option<Vec<_>>>()
                    .ok_or_else(|| {
                        PyValueError::new_err(
                            "lexicographic priority must be a list of axis indices",
                        )
                    })?,
                None => (0..ndim).collect(),
            };
            LayoutParams::Lexicographic { priority }
        }
        "zorder" => LayoutParams::Zorder { cell_bytes },
        "component" => LayoutParams::Component { k, cell_bytes },
        "tuned" => {
            let profile = match spec.get("profile") {
                Some(p) if !p.is_null() => {
                    serde_json::from_value(p.clone()).map_err(|e| json_err("device profile", e))?
                }
                _ => DeviceProfile::default(),
            };
            let max_cell_bytes = spec
                .get("max_cell_bytes")
                .and_then(|v| v.as_u64())
                .unwrap_or(8 << 20);
            let k_choices = match spec.get("k_choices").and_then(|v| v.as_array()) {
                Some(ks) => ks
                    .iter()
                    .map(|x| x.as_u64())
                    .collect::<Option<Vec<_>>>()
                    .ok_or_else(|| PyValueError::new_err("k choices must be integers"))?,
                None => vec![k],
            };
            let other_alpha_weight = spec
                .get("other_alpha_weight")
                .and_then(|v| v.as_f64())
                .unwrap_or(voxcast_store::layout::tuned::DEFAULT_OTHER_ALPHA_WEIGHT);
            LayoutParams::Tuned {
                k_choices,
                options: TunedOptions {
                    profile,
                    policy: ReadPolicy::default(),
                    max_cell_bytes,
                    other_alpha_weight,
                },
            }
        }
        "bricks" => {
            let bad = || {
                PyValueError::new_err(
                    "bricks layout needs regions [[start, end, steps], ...] and cell [z, y, x]",
                )
            };
            let regions = match spec.get("regions").and_then(|v| v.as_array()) {
                Some(rs) => rs
                    .iter()
                    .map(|r| {
                        let v: Vec<u64> = r
                            .as_array()?
                            .iter()
                            .map(|x| x.as_u64())
                            .collect::<Option<_>>()?;
                        (v.len() == 3).then(|| layout::bricks::Region {
                            start: v[0],
                            end: v[1],
                            steps: v[2],
                        })
                    })
                    .collect::<Option<Vec<_>>>()
                    .ok_or_else(bad)?,
                None => Vec::new(),
            };
            let cell = spec
                .get("cell")
                .and_then(|v| v.as_array())
                .and_then(|c| c.iter().map(|x| x.as_u64()).collect::<Option<Vec<_>>>())
                .ok_or_else(bad)?;
            let kind = spec
                .get("index_kind")
                .and_then(|v| v.as_str())
                .unwrap_or("ia")
                .to_string();
            LayoutParams::Bricks {
                regions,
                cell,
                kind,
            }
        }
        other => {
            return Err(PyValueError::new_err(format!(
                "unknown layout {other:?}; choose one of {}",
                layout::LAYOUTS.join(", ")
            )))
        }
    })
}

/// An open store (Rust side).
#[pyclass(module = "voxcast._native", frozen)]
struct NativeStore {
    inner: Store,
}

fn selection(sel: Vec<(u64, u64, u64)>) -> Vec<AxisSelection> {
    sel.into_iter()
        .map(|(start, stop, step)| AxisSelection { start, stop, step })
        .collect()
}

fn read_typed<'py, T: Element>(
    py: Python<'py>,
    store: &Store,
    sel: &[AxisSelection],
) -> PyResult<Bound<'py, PyAny>> {
    let shape = store.selection_shape(sel).map_err(to_py)?;
    let dims: Vec<usize> = shape.iter().map(|&s| s as usize).collect();
    let arr = PyArrayDyn::<T>::zeros(py, dims, false);
    {
        // SAFETY: the array was just created here, is C-contiguous and nothing else references it.
        let typed =
            unsafe { arr.as_slice_mut() }.map_err(|e| PyValueError::new_err(e.to_string()))?;
        let len = std::mem::size_of_val(typed);
        // SAFETY: reinterpreting initialised elements as bytes; the reader writes whole elements.
        let bytes = unsafe { std::slice::from_raw_parts_mut(typed.as_mut_ptr() as *mut u8, len) };
        py.detach(|| store.read_into(sel, bytes)).map_err(to_py)?;
    }
    Ok(arr.into_any())
}

#[pymethods]
impl NativeStore {
    #[new]
    #[pyo3(signature = (path, *, cache_bytes, direct, queue_depth, max_gap, max_read, profile_json=None, io="auto"))]
    #[allow(clippy::too_many_arguments)] // a Python constructor's keyword arguments
    fn new(
        path: PathBuf,
        cache_bytes: u64,
        direct: bool,
        queue_depth: usize,
        max_gap: u64,
        max_read: u64,
        profile_json: Option<&str>,
        io: &str,
    ) -> PyResult<Self> {
        let options = ReadOptions {
            io: IoBackend::parse(io).map_err(to_py)?,
            cache_bytes,
            direct,
            queue_depth,
            policy: ReadPolicy {
                max_gap,
                max_read: max_read.max(4096),
                align: 4096,
            },
            // The model prices reads at the depth this reader actually keeps in flight.
            profile: DeviceProfile {
                queue_depth: queue_depth as u32,
                ..parse_profile(profile_json)?
            },
        };
        Ok(NativeStore {
            inner: Store::open(&path, options).map_err(to_py)?,
        })
    }

    /// The I/O backend reads use: "io_uring" or "threads".
    fn io_backend(&self) -> &'static str {
        self.inner.io_backend()
    }

    /// The group's voxcast attributes as JSON.
    fn meta_json(&self) -> String {
        serde_json::to_string(self.inner.meta()).unwrap_or_default()
    }

    /// The arrays (name, shape, chunk, shard, order) as JSON.
    fn arrays_json(&self) -> String {
        let v: Vec<serde_json::Value> = self
            .inner
            .arrays()
            .iter()
            .map(|a| {
                serde_json::json!({
                    "name": a.name, "shape": a.shape, "chunk": a.chunk, "shard_chunks": a.shard_chunks,
                    "order": format!("{:?}", a.order), "code": a.code, "chunk_bytes": a.chunk_bytes(),
                })
            })
            .collect();
        serde_json::Value::Array(v).to_string()
    }

    /// Reads a hyperslab: one `(start, stop, step)` per axis, normalised (step ≥ 1).
    fn read<'py>(&self, py: Python<'py>, sel: Vec<(u64, u64, u64)>) -> PyResult<Bound<'py, PyAny>> {
        let sel = selection(sel);
        let s = &self.inner;
        match s.dtype() {
            DataType::U8 => read_typed::<u8>(py, s, &sel),
            DataType::U16 => read_typed::<u16>(py, s, &sel),
            DataType::I16 => read_typed::<i16>(py, s, &sel),
            DataType::F32 => read_typed::<f32>(py, s, &sel),
            DataType::F64 => read_typed::<f64>(py, s, &sel),
        }
    }

    fn last_io<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let io = self.inner.last_io();
        let d = PyDict::new(py);
        d.set_item("bytes_read", io.bytes_read)?;
        d.set_item("requests", io.requests)?;
        d.set_item("runs", io.runs)?;
        d.set_item("payload_bytes", io.payload_bytes)?;
        d.set_item("block_bytes", io.block_bytes)?;
        d.set_item("chunks", io.chunks)?;
        d.set_item("cache_hits", io.cache_hits)?;
        d.set_item("elapsed_secs", io.elapsed_secs)?;
        d.set_item("plan_secs", io.plan_secs)?;
        let per = pyo3::types::PyList::empty(py);
        for a in &io.per_array {
            let e = PyDict::new(py);
            e.set_item("name", &a.name)?;
            e.set_item("bytes_read", a.bytes_read)?;
            e.set_item("requests", a.requests)?;
            e.set_item("runs", a.runs)?;
            e.set_item("chunks", a.chunks)?;
            per.append(e)?;
        }
        d.set_item("per_array", per)?;
        d.set_item("modelled_secs", io.modelled_secs)?;
        d.set_item("hdd_secs", io.hdd_secs)?;
        d.set_item("contiguity", io.contiguity())?;
        d.set_item("effectiveness", io.effectiveness())?;
        d.set_item("block_effectiveness", io.block_effectiveness())?;
        Ok(d)
    }

    fn clear_cache(&self) {
        self.inner.cache().clear();
    }

    /// `(entries, bytes, budget)` of the block cache.
    fn cache_usage(&self) -> (usize, u64, u64) {
        let (n, b) = self.inner.cache().usage();
        (n, b, self.inner.cache().budget())
    }

    fn files(&self) -> Vec<PathBuf> {
        self.inner.files()
    }

    /// Whether reads bypass the page cache (O_DIRECT), per the options and what the filesystem allows.
    fn direct(&self) -> bool {
        self.inner.options().direct
    }
}

/// Streaming writer (Rust side).
#[pyclass(module = "voxcast._native")]
struct NativeWriter {
    inner: Option<StoreWriter>,
    dtype: DataType,
}

fn take_writer(w: &mut NativeWriter) -> PyResult<StoreWriter> {
    w.inner
        .take()
        .ok_or_else(|| PyValueError::new_err("this writer is already finished or aborted"))
}

fn plan_for(
    shape: &[u64],
    dtype: &str,
    layout_json: &str,
    memory: u64,
) -> PyResult<(DataType, layout::LayoutPlan)> {
    let dtype = DataType::parse(dtype).map_err(to_py)?;
    let spec: serde_json::Value =
        serde_json::from_str(layout_json).map_err(|e| json_err("layout", e))?;
    let params = parse_layout(&spec, shape.len())?;
    let plan = layout::plan(shape, dtype, &params, memory).map_err(to_py)?;
    Ok((dtype, plan))
}

fn write_typed<T: Element + Copy>(
    py: Python<'_>,
    w: &StoreWriter,
    origin: &[u64],
    arr: &Bound<'_, PyAny>,
) -> PyResult<()> {
    let ro: PyReadonlyArrayDyn<'_, T> = arr.extract()?;
    let slice = ro
        .as_slice()
        .map_err(|_| PyValueError::new_err("tile must be a C-contiguous array"))?;
    let len = std::mem::size_of_val(slice);
    // SAFETY: viewing initialised elements as bytes, read-only.
    let bytes = unsafe { std::slice::from_raw_parts(slice.as_ptr() as *const u8, len) };
    py.detach(|| w.write_tile(origin, bytes)).map_err(to_py)
}

#[pymethods]
impl NativeWriter {
    #[new]
    #[pyo3(signature = (path, *, shape, dtype, dims, spacing, origin, layout_json, memory, overwrite, source=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        path: PathBuf,
        shape: Vec<u64>,
        dtype: &str,
        dims: Vec<String>,
        spacing: Vec<f64>,
        origin: Vec<f64>,
        layout_json: &str,
        memory: u64,
        overwrite: bool,
        source: Option<String>,
    ) -> PyResult<Self> {
        let (dtype, plan) = plan_for(&shape, dtype, layout_json, memory)?;
        let info = FieldInfo {
            shape,
            dtype,
            dims,
            spacing,
            origin,
            source,
        };
        let w = StoreWriter::create(&path, info, plan, memory, overwrite).map_err(to_py)?;
        Ok(NativeWriter {
            inner: Some(w),
            dtype,
        })
    }

    #[getter]
    fn tile_shape(&self) -> PyResult<Vec<u64>> {
        Ok(self
            .inner
            .as_ref()
            .ok_or_else(|| PyValueError::new_err("writer closed"))?
            .tile_shape()
            .to_vec())
    }

    fn write_tile(
        &self,
        py: Python<'_>,
        origin: Vec<u64>,
        tile: &Bound<'_, PyAny>,
    ) -> PyResult<()> {
        let w = self
            .inner
            .as_ref()
            .ok_or_else(|| PyValueError::new_err("writer closed"))?;
        let arr = tile
            .cast::<PyUntypedArray>()
            .map_err(|_| PyTypeError::new_err("tile must be a numpy array"))?;
        let want = self.dtype.zarr_name();
        let got = arr.dtype().to_string();
        if got != want {
            return Err(PyTypeError::new_err(format!(
                "tile dtype is {got}, the store holds {want}"
            )));
        }
        match self.dtype {
            DataType::U8 => write_typed::<u8>(py, w, &origin, tile),
            DataType::U16 => write_typed::<u16>(py, w, &origin, tile),
            DataType::I16 => write_typed::<i16>(py, w, &origin, tile),
            DataType::F32 => write_typed::<f32>(py, w, &origin, tile),
            DataType::F64 => write_typed::<f64>(py, w, &origin, tile),
        }
    }

    fn finish(&mut self, py: Python<'_>) -> PyResult<PathBuf> {
        let w = take_writer(self)?;
        py.detach(|| w.finish()).map_err(to_py)
    }

    fn abort(&mut self) {
        if let Some(w) = self.inner.take() {
            w.abort();
        }
    }
}

/// Plans a layout without writing: the layout description and arrays as JSON.
#[pyfunction]
fn plan_layout(shape: Vec<u64>, dtype: &str, layout_json: &str, memory: u64) -> PyResult<String> {
    let (dtype, plan) = plan_for(&shape, dtype, layout_json, memory)?;
    let tile = layout::tile_shape(&shape, dtype, &plan.arrays, memory / 2);
    Ok(serde_json::json!({"description": plan.description, "tile_shape": tile}).to_string())
}

/// Measures the device under `directory`; returns the profile as JSON.
#[pyfunction]
#[pyo3(signature = (directory, *, file_bytes, secs_per_depth, queue_depth))]
fn calibrate(
    py: Python<'_>,
    directory: PathBuf,
    file_bytes: u64,
    secs_per_depth: f64,
    queue_depth: u32,
) -> PyResult<String> {
    let opts = CalibrateOptions {
        file_bytes,
        secs_per_depth,
        queue_depth,
        ..Default::default()
    };
    let p = py
        .detach(|| run_calibration(&directory, &opts))
        .map_err(to_py)?;
    serde_json::to_string(&p).map_err(|e| json_err("profile", e))
}

fn mc_typed<'py, T: Element + voxcast_iso::volume_to_mesh::Sample>(
    py: Python<'py>,
    volume: &Bound<'py, PyAny>,
    level: f32,
    spacing_xyz: [f32; 3],
) -> PyResult<MeshArrays<'py>> {
    let ro: PyReadonlyArrayDyn<'py, T> = volume.extract()?;
    let (shape, data) = volume_of(&ro)?;
    let mesh = py
        .detach(|| voxcast_iso::volume_to_mesh(data, shape, level, spacing_xyz))
        .map_err(PyValueError::new_err)?;
    mesh_to_py(py, mesh)
}

type MeshArrays<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>);

fn mesh_to_py<'py>(py: Python<'py>, mesh: voxcast_iso::Mesh) -> PyResult<MeshArrays<'py>> {
    let n = mesh.vertices.len();
    let m = mesh.faces.len();
    // The vectors move into numpy without a copy.
    let verts = numpy::PyArray1::from_vec(py, mesh.vertices.into_flattened()).reshape([n, 3])?;
    let norms = numpy::PyArray1::from_vec(py, mesh.normals.into_flattened()).reshape([n, 3])?;
    let faces = numpy::PyArray1::from_vec(py, mesh.faces.into_flattened()).reshape([m, 3])?;
    Ok((verts.into_any(), norms.into_any(), faces.into_any()))
}

fn volume_of<'py, T: Element>(
    volume: &'py PyReadonlyArrayDyn<'py, T>,
) -> PyResult<([usize; 3], &'py [T])> {
    let shape = volume.shape().to_vec();
    let [nz, ny, nx] = shape[..] else {
        return Err(PyValueError::new_err(format!(
            "marching cubes needs a 3-D volume, got shape {shape:?}"
        )));
    };
    let data = volume
        .as_slice()
        .map_err(|_| PyValueError::new_err("volume must be C-contiguous"))?;
    Ok(([nz, ny, nx], data))
}

/// Streaming marching cubes (welded across slabs), see `voxcast_iso::MeshStream`.
#[pyclass(module = "voxcast._native")]
struct NativeMeshStream {
    inner: voxcast_iso::MeshStream,
}

fn push_typed<'py, T: Element + voxcast_iso::volume_to_mesh::Sample>(
    py: Python<'py>,
    stream: &mut voxcast_iso::MeshStream,
    volume: &Bound<'py, PyAny>,
    first_plane: usize,
    layers: std::ops::Range<usize>,
) -> PyResult<MeshArrays<'py>> {
    let ro: PyReadonlyArrayDyn<'py, T> = volume.extract()?;
    let (shape, data) = volume_of(&ro)?;
    let mesh = py
        .detach(|| stream.push(data, shape, first_plane, layers))
        .map_err(PyValueError::new_err)?;
    mesh_to_py(py, mesh)
}

#[pymethods]
impl NativeMeshStream {
    #[new]
    fn new(level: f32, spacing_xyz: [f32; 3]) -> PyResult<Self> {
        Ok(NativeMeshStream {
            inner: voxcast_iso::MeshStream::new(level, spacing_xyz)
                .map_err(PyValueError::new_err)?,
        })
    }

    /// Extracts cube layers `layer_start..layer_end` from planes `first_plane..` held in `volume`.
    fn push<'py>(
        &mut self,
        py: Python<'py>,
        volume: &Bound<'py, PyAny>,
        first_plane: usize,
        layer_start: usize,
        layer_end: usize,
    ) -> PyResult<MeshArrays<'py>> {
        let arr = volume
            .cast::<PyUntypedArray>()
            .map_err(|_| PyTypeError::new_err("volume must be a numpy array"))?;
        let layers = layer_start..layer_end;
        match DataType::parse(&arr.dtype().to_string()).map_err(to_py)? {
            DataType::U8 => push_typed::<u8>(py, &mut self.inner, volume, first_plane, layers),
            DataType::U16 => push_typed::<u16>(py, &mut self.inner, volume, first_plane, layers),
            DataType::I16 => push_typed::<i16>(py, &mut self.inner, volume, first_plane, layers),
            DataType::F32 => push_typed::<f32>(py, &mut self.inner, volume, first_plane, layers),
            DataType::F64 => push_typed::<f64>(py, &mut self.inner, volume, first_plane, layers),
        }
    }

    #[getter]
    fn num_vertices(&self) -> usize {
        self.inner.num_vertices()
    }
}

/// A mesh's `(n, 3)` rows as a slice of triples (C-contiguous `(n, 3)` arrays only).
fn triples<'a, T: Element + Copy>(
    a: &'a PyReadonlyArrayDyn<'_, T>,
    what: &str,
) -> PyResult<&'a [[T; 3]]> {
    let shape = a.shape();
    if shape.len() != 2 || shape[1] != 3 {
        return Err(PyValueError::new_err(format!(
            "{what} must have shape (n, 3), got {shape:?}"
        )));
    }
    let flat = a
        .as_slice()
        .map_err(|_| PyValueError::new_err(format!("{what} must be C-contiguous")))?;
    Ok(flat.as_chunks::<3>().0)
}

/// The mesh without the vertices no face uses (their normals too), faces renumbered; `None`
/// when every vertex is used, so nothing is copied. `normals` may be empty.
#[pyfunction]
fn drop_unreferenced<'py>(
    py: Python<'py>,
    vertices: PyReadonlyArrayDyn<'py, f32>,
    normals: PyReadonlyArrayDyn<'py, f32>,
    faces: PyReadonlyArrayDyn<'py, u32>,
) -> PyResult<Option<MeshArrays<'py>>> {
    let v = triples(&vertices, "vertices")?;
    let nm = triples(&normals, "normals")?;
    let f = triples(&faces, "faces")?;
    if !nm.is_empty() && nm.len() != v.len() {
        return Err(PyValueError::new_err(format!(
            "{} normals for {} vertices",
            nm.len(),
            v.len()
        )));
    }
    let new_id = voxcast_iso::volume_to_mesh::used_vertex_ids(v.len(), f)
        .map_err(|i| PyValueError::new_err(format!("a face uses vertex {i} of {}", v.len())))?;
    let Some(new_id) = new_id else {
        return Ok(None);
    };
    let kept = voxcast_iso::volume_to_mesh::kept;
    let mesh = voxcast_iso::Mesh {
        vertices: kept(v, &new_id),
        normals: kept(nm, &new_id),
        faces: f.iter().map(|t| t.map(|i| new_id[i as usize])).collect(),
        edge_keys: Vec::new(),
    };
    mesh_to_py(py, mesh).map(Some)
}

/// Marching cubes on a C-contiguous 3-D numpy volume: (vertices, normals, faces).
#[pyfunction]
fn marching_cubes<'py>(
    py: Python<'py>,
    volume: &Bound<'py, PyAny>,
    level: f32,
    spacing_xyz: [f32; 3],
) -> PyResult<MeshArrays<'py>> {
    let arr = volume
        .cast::<PyUntypedArray>()
        .map_err(|_| PyTypeError::new_err("volume must be a numpy array"))?;
    let dtype = arr.dtype().to_string();
    match DataType::parse(&dtype).map_err(to_py)? {
        DataType::U8 => mc_typed::<u8>(py, volume, level, spacing_xyz),
        DataType::U16 => mc_typed::<u16>(py, volume, level, spacing_xyz),
        DataType::I16 => mc_typed::<i16>(py, volume, level, spacing_xyz),
        DataType::F32 => mc_typed::<f32>(py, volume, level, spacing_xyz),
        DataType::F64 => mc_typed::<f64>(py, volume, level, spacing_xyz),
    }
}

/// Lloyd–Max quantizer of `samples` with `states` levels: (thresholds, levels).
#[pyfunction]
fn lloyd_max(
    samples: PyReadonlyArrayDyn<'_, f64>,
    states: usize,
) -> PyResult<(Vec<f64>, Vec<f64>)> {
    let s = samples
        .as_slice()
        .map_err(|_| PyValueError::new_err("samples must be C-contiguous"))?;
    let q = voxcast_index::quantize::lloyd_max(s, states, 200);
    Ok((q.thresholds, q.levels))
}

/// Entropies `[E_t, E_z, E_y, E_x]` (bits) of a 4-D C-contiguous uint16 array of states.
#[pyfunction]
fn subvolume_entropies(
    states: PyReadonlyArrayDyn<'_, u16>,
    num_states: usize,
) -> PyResult<[f64; 4]> {
    let shape = states.shape().to_vec();
    let [nt, nz, ny, nx] = shape[..] else {
        return Err(PyValueError::new_err(format!(
            "a (t, z, y, x) subvolume is needed, got shape {shape:?}"
        )));
    };
    let s = states
        .as_slice()
        .map_err(|_| PyValueError::new_err("states must be C-contiguous"))?;
    voxcast_index::entropy::subvolume_entropies(s, [nt, nz, ny, nx], num_states)
        .map_err(PyValueError::new_err)
}

/// Temporal regions of a ratio series as (start, end) index pairs.
#[pyfunction]
#[pyo3(signature = (ratios, *, penalty=None, min_len=3))]
fn temporal_regions(ratios: Vec<f64>, penalty: Option<f64>, min_len: usize) -> Vec<(usize, usize)> {
    voxcast_index::regions::segment(&ratios, penalty, min_len)
}

/// The default device profile as JSON.
#[pyfunction]
fn default_profile() -> String {
    serde_json::to_string(&DeviceProfile::default()).unwrap_or_default()
}

/// An isosurface index (Rust side), loaded or just built.
#[pyclass(module = "voxcast._native", frozen)]
struct NativeIndex {
    inner: StoreIndex,
    path: PathBuf,
    size_bytes: u64,
}

#[pymethods]
impl NativeIndex {
    /// kind, path, size, counts, regions and tree depths as JSON.
    fn info_json(&self) -> String {
        let i = &self.inner;
        let regions: Vec<serde_json::Value> = i
            .regions
            .iter()
            .zip(&i.trees)
            .map(|(r, trees)| {
                serde_json::json!({
                    "start": r.start, "end": r.end, "leaf": r.leaf, "ratio": if r.ratio.is_finite() { serde_json::json!(r.ratio) } else { serde_json::Value::Null },
                    "trees": trees.len(),
                    "nodes": trees.iter().map(|t| t.nodes.len()).sum::<usize>(),
                    "depth": trees.iter().map(|t| t.depth()).max().unwrap_or(0),
                })
            })
            .collect();
        // The indexed values' range: the roots' (min, max) (none for an index of no values).
        let (lo, hi) = i
            .trees
            .iter()
            .flatten()
            .filter_map(|t| t.nodes.first())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), n| {
                (lo.min(n.min), hi.max(n.max))
            });
        // JSON has no infinities (serde writes null): they travel as "inf" / "-inf" strings,
        // which Python's float() reads.
        let bound = |v: f32| {
            if v.is_finite() {
                serde_json::json!(v)
            } else {
                serde_json::json!(if v > 0.0 { "inf" } else { "-inf" })
            }
        };
        let value_range = if lo <= hi {
            serde_json::json!([bound(lo), bound(hi)])
        } else {
            serde_json::Value::Null
        };
        serde_json::json!({
            "value_range": value_range,
            "kind": i.kind.name(), "path": self.path, "size_bytes": self.size_bytes,
            "num_nodes": i.num_nodes(), "num_leaves": i.num_leaves(), "shape": i.shape,
            "build_secs": i.build_secs, "regions": regions,
        })
        .to_string()
    }
}

/// `(start, end, leaf shape, ratio)` of one index region, as Python sees it.
type RegionTuple = (u64, u64, [u64; 4], f64);

/// Regions and leaf shapes for an index: `(start, end, [s_t, s_z, s_y, s_x], ratio)` each.
#[pyfunction]
#[pyo3(signature = (kind, shape, leaf, regions, max_steps=64))]
fn plan_index_regions(
    kind: &str,
    shape: [u64; 4],
    leaf: u64,
    regions: Vec<(u64, u64, f64)>,
    max_steps: u64,
) -> PyResult<Vec<RegionTuple>> {
    let kind = IndexKind::parse(kind).map_err(to_py)?;
    let r = plan_regions(kind, &shape, leaf, &regions, max_steps).map_err(to_py)?;
    Ok(r.iter()
        .map(|r| (r.start, r.end, r.leaf, r.ratio))
        .collect())
}

/// Builds and saves an index; `progress(done, total)` is called now and then (leaves).
#[pyfunction]
#[pyo3(signature = (store, kind, regions, memory, progress=None))]
fn build_index(
    py: Python<'_>,
    store: &NativeStore,
    kind: &str,
    regions: Vec<RegionTuple>,
    memory: u64,
    progress: Option<Py<PyAny>>,
) -> PyResult<NativeIndex> {
    let kind = IndexKind::parse(kind).map_err(to_py)?;
    let regions: Vec<RegionSpec> = regions
        .into_iter()
        .map(|(start, end, leaf, ratio)| RegionSpec {
            start,
            end,
            leaf,
            ratio,
        })
        .collect();
    let s = &store.inner;
    let mut callback_error: Option<PyErr> = None;
    let built = py.detach(|| {
        let mut last = std::time::Instant::now();
        let mut report = |done: u64, total: u64| {
            if let Some(cb) = &progress {
                if callback_error.is_none() && (done == total || last.elapsed().as_secs_f64() > 0.1)
                {
                    last = std::time::Instant::now();
                    Python::attach(|py| {
                        if let Err(e) = cb.call1(py, (done, total)) {
                            callback_error = Some(e);
                        }
                    });
                }
            }
        };
        let index = StoreIndex::build(s, kind, regions, memory, &mut report)?;
        let (path, size) = index.save(s)?;
        Ok::<_, StoreError>((index, path, size))
    });
    if let Some(e) = callback_error {
        return Err(e);
    }
    let (inner, path, size_bytes) = built.map_err(to_py)?;
    Ok(NativeIndex {
        inner,
        path,
        size_bytes,
    })
}

/// Loads the index of `kind` saved in the store (checksum and identity checked).
#[pyfunction]
fn load_index(py: Python<'_>, store: &NativeStore, kind: &str) -> PyResult<NativeIndex> {
    let kind = IndexKind::parse(kind).map_err(to_py)?;
    let s = &store.inner;
    let inner = py.detach(|| StoreIndex::load(s, kind)).map_err(to_py)?;
    let path = StoreIndex::path(s.root(), kind);
    let size_bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    Ok(NativeIndex {
        inner,
        path,
        size_bytes,
    })
}

/// The options both cut queries take from their Python arguments.
fn cut_options(
    fetch_depth: usize,
    [min_batch_leaves, max_batch_leaves]: [usize; 2],
    read_only: bool,
    spacing_xyz: [f32; 3],
    origin_xyz: [f32; 3],
) -> CutOptions {
    CutOptions {
        fetch_depth,
        min_batch_leaves,
        max_batch_leaves,
        read_only,
        spacing: spacing_xyz,
        origin: origin_xyz,
        ..Default::default()
    }
}

/// Runs an index-driven isosurface query; `on_batch(vertices, normals, faces, first_vertex)` is
/// called for every batch (with the GIL; the query itself runs without it). Returns the stats.
#[pyfunction]
#[pyo3(signature = (store, index, level, cut, spacing_xyz, origin_xyz, *, fetch_depth=2, min_batch_leaves=256, max_batch_leaves=2048, read_only=false, on_batch=None))]
#[allow(clippy::too_many_arguments)]
fn cut_isosurface<'py>(
    py: Python<'py>,
    store: &NativeStore,
    index: &NativeIndex,
    level: f32,
    cut: Option<(usize, f64)>,
    spacing_xyz: [f32; 3],
    origin_xyz: [f32; 3],
    fetch_depth: usize,
    min_batch_leaves: usize,
    max_batch_leaves: usize,
    read_only: bool,
    on_batch: Option<Py<PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    let batches = [min_batch_leaves, max_batch_leaves];
    let options = cut_options(fetch_depth, batches, read_only, spacing_xyz, origin_xyz);
    let (s, ix) = (&store.inner, &index.inner);
    let mut python = PythonInQuery::default();
    let stats = py.detach(|| {
        cut_to_mesh(s, ix, level, cut, &options, &mut |b| {
            python.run("stopped by the batch callback", |py| {
                let Some(cb) = &on_batch else { return Ok(()) };
                let (v, n, f) = mesh_to_py(py, b.mesh)?;
                cb.call1(py, (v, n, f, b.first_vertex)).map(|_| ())
            })
        })
    });
    cut_stats_to_py(py, &python.finish(stats)?)
}

/// The whole mesh of an index-driven isosurface query as `((vertices, normals, faces), stats)`.
/// Welding appends every batch to one mesh (`cut_to_whole_mesh`), so there is no per-batch
/// handover and no concatenation afterwards (peak memory: the mesh, not twice the mesh).
/// Between batches it checks for signals (Ctrl-C stops it with `KeyboardInterrupt` when called
/// from the main thread).
#[pyfunction]
#[pyo3(signature = (store, index, level, cut, spacing_xyz, origin_xyz, *, fetch_depth=2, min_batch_leaves=256, max_batch_leaves=2048))]
#[allow(clippy::too_many_arguments)]
fn cut_isosurface_mesh<'py>(
    py: Python<'py>,
    store: &NativeStore,
    index: &NativeIndex,
    level: f32,
    cut: Option<(usize, f64)>,
    spacing_xyz: [f32; 3],
    origin_xyz: [f32; 3],
    fetch_depth: usize,
    min_batch_leaves: usize,
    max_batch_leaves: usize,
) -> PyResult<(MeshArrays<'py>, Bound<'py, PyDict>)> {
    let batches = [min_batch_leaves, max_batch_leaves];
    let options = cut_options(fetch_depth, batches, false, spacing_xyz, origin_xyz);
    let (s, ix) = (&store.inner, &index.inner);
    let mut python = PythonInQuery::default();
    let result = py.detach(|| {
        cut_to_whole_mesh(s, ix, level, cut, &options, &mut |_vertices| {
            python.run("interrupted", |py| py.check_signals())
        })
    });
    let (whole, stats) = python.finish(result)?;
    Ok((mesh_to_py(py, whole)?, cut_stats_to_py(py, &stats)?))
}

/// Python code a native query runs from its callbacks (with the GIL, while the query itself
/// runs without): the first Python error stops the query and is the one returned.
#[derive(Default)]
struct PythonInQuery {
    error: Option<PyErr>,
}

impl PythonInQuery {
    /// Runs `f` with the GIL; its error becomes `stopped` for the query and is kept.
    fn run(
        &mut self,
        stopped: &str,
        f: impl FnOnce(Python<'_>) -> PyResult<()>,
    ) -> voxcast_store::Result<()> {
        Python::attach(f).map_err(|e| {
            self.error = Some(e);
            StoreError::invalid(stopped)
        })
    }

    /// The query's result, or the Python error that stopped it.
    fn finish<R>(self, result: voxcast_store::Result<R>) -> PyResult<R> {
        match self.error {
            Some(e) => Err(e),
            None => result.map_err(to_py),
        }
    }
}

fn cut_stats_to_py<'py>(py: Python<'py>, st: &CutStats) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("visited_nodes", st.visited_nodes)?;
    d.set_item("active_leaves", st.active_leaves)?;
    d.set_item("batches", st.batches)?;
    d.set_item("bytes_read", st.bytes_read)?;
    d.set_item("requests", st.requests)?;
    d.set_item("block_bytes", st.block_bytes)?;
    d.set_item("cache_hits", st.cache_hits)?;
    d.set_item("payload_bytes", st.payload_bytes)?;
    d.set_item("traversal_secs", st.traversal_secs)?;
    d.set_item("io_secs", st.io_secs)?;
    d.set_item("mesh_secs", st.mesh_secs)?;
    d.set_item("total_secs", st.total_secs)?;
    d.set_item("vertices", st.vertices)?;
    d.set_item("faces", st.faces)?;
    d.set_item("seam_vertices", st.seam_vertices)?;
    d.set_item("seam_peak_entries", st.seam_peak_entries)?;
    Ok(d)
}

/// Registers the module's contents (called by the `voxcast._native` shim).
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeStore>()?;
    render::register(m)?;
    m.add_class::<NativeWriter>()?;
    m.add_class::<NativeMeshStream>()?;
    m.add_function(wrap_pyfunction!(plan_layout, m)?)?;
    m.add_function(wrap_pyfunction!(calibrate, m)?)?;
    m.add_function(wrap_pyfunction!(default_profile, m)?)?;
    m.add_function(wrap_pyfunction!(marching_cubes, m)?)?;
    m.add_function(wrap_pyfunction!(drop_unreferenced, m)?)?;
    m.add_function(wrap_pyfunction!(lloyd_max, m)?)?;
    m.add_function(wrap_pyfunction!(subvolume_entropies, m)?)?;
    m.add_function(wrap_pyfunction!(temporal_regions, m)?)?;
    m.add("LAYOUTS", layout::LAYOUTS.to_vec())?;
    m.add("VoxcastError", m.py().get_type::<VoxcastError>())?;
    m.add("StoreFormatError", m.py().get_type::<StoreFormatError>())?;
    m.add("CorruptStoreError", m.py().get_type::<CorruptStoreError>())?;
    m.add("CorruptIndexError", m.py().get_type::<CorruptIndexError>())?;
    m.add("StaleIndexError", m.py().get_type::<StaleIndexError>())?;
    m.add(
        "StoreReplacedError",
        m.py().get_type::<StoreReplacedError>(),
    )?;
    m.add_class::<NativeIndex>()?;
    m.add_function(wrap_pyfunction!(plan_index_regions, m)?)?;
    m.add_function(wrap_pyfunction!(build_index, m)?)?;
    m.add_function(wrap_pyfunction!(load_index, m)?)?;
    m.add_function(wrap_pyfunction!(cut_isosurface, m)?)?;
    m.add_function(wrap_pyfunction!(cut_isosurface_mesh, m)?)?;
    Ok(())
}
