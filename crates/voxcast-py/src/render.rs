//! Bindings of `voxcast-render`: a prepared volume handle that renders frames.
//!
//! Copy rules: `NativeRenderer(volume, ...)` copies the numpy volume once into the kernels' sample
//! grid (`u8`, or 16-bit codes for other dtypes) and builds the min/max tree; each `render` call
//! allocates only the output image. The GIL is released while building and rendering.

use numpy::{Element, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use serde_json::Value;
use voxcast_render::camera::{Camera, Projection, WorldFromVoxel};
use voxcast_render::frame::{Refining, RenderOptions, Renderer};
use voxcast_render::kernel::{KernelKind, Shading};
use voxcast_render::paged_volume::PagedVolume;
use voxcast_render::store_bricks::StoreBricks;
use voxcast_render::volume::{Missing, Volume};
use voxcast_render::{RenderError, TransferFunction};

fn to_py(e: RenderError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

fn json_err(what: &str, e: serde_json::Error) -> PyErr {
    PyValueError::new_err(format!("bad {what} JSON: {e}"))
}

fn volume_typed<'py, T: Element + voxcast_render::volume::Element>(
    py: Python<'py>,
    volume: &Bound<'py, PyAny>,
    value_range: Option<(f64, f64)>,
    absent: bool,
) -> PyResult<Volume> {
    let ro: PyReadonlyArrayDyn<'py, T> = volume.extract()?;
    let shape = ro.shape().to_vec();
    let [nz, ny, nx] = shape[..] else {
        return Err(PyValueError::new_err(format!(
            "rendering needs a 3-D volume, got shape {shape:?}"
        )));
    };
    let data = ro
        .as_slice()
        .map_err(|_| PyValueError::new_err("volume must be C-contiguous"))?;
    py.detach(|| Volume::from_slice_with(data, [nx, ny, nz], value_range, absent))
        .map_err(to_py)
}

/// A volume prepared for rendering (samples + world transform + min/max tree).
#[pyclass(module = "voxcast._native")]
#[derive(Debug)]
pub struct NativeRenderer {
    inner: Renderer,
}

fn vec3(v: &Value, what: &str) -> PyResult<[f64; 3]> {
    let a = v.as_array().filter(|a| a.len() == 3).ok_or_else(|| {
        PyValueError::new_err(format!("camera {what} must be three numbers, got {v}"))
    })?;
    let mut out = [0.0; 3];
    for (o, x) in out.iter_mut().zip(a) {
        *o = x.as_f64().ok_or_else(|| {
            PyValueError::new_err(format!("camera {what} must be numbers, got {v}"))
        })?;
    }
    Ok(out)
}

fn parse_camera(json: &str) -> PyResult<Camera> {
    let v: Value = serde_json::from_str(json).map_err(|e| json_err("camera", e))?;
    let projection = match v["projection"].as_str().unwrap_or("perspective") {
        "perspective" => Projection::Perspective {
            fov_y_deg: v["fov_deg"].as_f64().unwrap_or(30.0),
        },
        "orthographic" => Projection::Orthographic {
            height: v["ortho_height"].as_f64().ok_or_else(|| {
                PyValueError::new_err("an orthographic camera needs ortho_height")
            })?,
        },
        other => {
            return Err(PyValueError::new_err(format!(
                "unknown projection {other:?}; expected \"perspective\" or \"orthographic\""
            )))
        }
    };
    Ok(Camera {
        eye: vec3(&v["eye"], "eye")?,
        target: vec3(&v["target"], "target")?,
        up: vec3(&v["up"], "up")?,
        projection,
    })
}

fn parse_options(json: &str) -> PyResult<RenderOptions> {
    let v: Value = serde_json::from_str(json).map_err(|e| json_err("options", e))?;
    let d = RenderOptions::default();
    let get_f = |k: &str, dflt: f64| v[k].as_f64().unwrap_or(dflt);
    let get_b = |k: &str, dflt: bool| v[k].as_bool().unwrap_or(dflt);
    let get_u = |k: &str, dflt: usize| v[k].as_u64().map(|x| x as usize).unwrap_or(dflt);
    let kernel = match v["kernel"].as_str() {
        None | Some("auto") => None,
        Some(s) => Some(KernelKind::parse(s).ok_or_else(|| {
            PyValueError::new_err(format!(
                "unknown kernel {s:?}; expected auto, scalar, avx2 or avx512"
            ))
        })?),
    };
    let shading = if get_b("shading", false) {
        let s = Shading::default();
        Some(Shading {
            ambient: get_f("ambient", s.ambient as f64) as f32,
            diffuse: get_f("diffuse", s.diffuse as f64) as f32,
            specular: get_f("specular", s.specular as f64) as f32,
            shininess: get_f("shininess", s.shininess as f64) as f32,
        })
    } else {
        None
    };
    let mut background = d.background;
    if let Some(b) = v["background"].as_array() {
        if b.len() != 4 {
            return Err(PyValueError::new_err("background must be (r, g, b, a)"));
        }
        for (o, x) in background.iter_mut().zip(b) {
            *o = x
                .as_f64()
                .ok_or_else(|| PyValueError::new_err("background must be numbers"))?
                as f32;
        }
    }
    Ok(RenderOptions {
        width: get_u("width", d.width),
        height: get_u("height", d.height),
        sampling_rate: get_f("sampling_rate", d.sampling_rate),
        accel: get_b("accel", d.accel),
        early_termination: get_f("early_termination", d.early_termination as f64) as f32,
        approximation: get_b("approximation", d.approximation),
        refining: match v["refining"].as_str().unwrap_or("bitmap") {
            "bitmap" => Refining::Bitmap,
            "hash" => Refining::Hash,
            "off" => Refining::Off,
            other => {
                return Err(PyValueError::new_err(format!(
                    "unknown refining {other:?}; expected \"bitmap\", \"hash\" or \"off\""
                )))
            }
        },
        k: v["k"].as_u64().map(|x| x as usize),
        list_leaf: v["list_leaf"].as_u64().map(|x| x as usize),
        merge_gap: None,
        exact_lists: get_b("exact_lists", d.exact_lists),
        threads: get_u("threads", d.threads),
        kernel,
        shading,
        background,
        queue_tiles: get_u("queue_tiles", d.queue_tiles),
        rgba8: false,
    })
}

#[pymethods]
impl NativeRenderer {
    #[new]
    /// `absent`: NaN and infinite samples of float volumes are absent (cells touching one add
    /// nothing) instead of an error.
    #[pyo3(signature = (volume, spacing_xyz, origin_xyz, leaf_size, value_range=None, absent=false))]
    fn new(
        py: Python<'_>,
        volume: &Bound<'_, PyAny>,
        spacing_xyz: [f64; 3],
        origin_xyz: [f64; 3],
        leaf_size: usize,
        value_range: Option<(f64, f64)>,
        absent: bool,
    ) -> PyResult<Self> {
        let arr = volume
            .cast::<PyUntypedArray>()
            .map_err(|_| PyTypeError::new_err("volume must be a numpy array"))?;
        let dtype = arr.dtype().to_string();
        let vol = match dtype.as_str() {
            "uint8" => volume_typed::<u8>(py, volume, value_range, absent)?,
            "uint16" => volume_typed::<u16>(py, volume, value_range, absent)?,
            "int16" => volume_typed::<i16>(py, volume, value_range, absent)?,
            "int8" => volume_typed::<i8>(py, volume, value_range, absent)?,
            "uint32" => volume_typed::<u32>(py, volume, value_range, absent)?,
            "int32" => volume_typed::<i32>(py, volume, value_range, absent)?,
            "float32" => volume_typed::<f32>(py, volume, value_range, absent)?,
            "float64" => volume_typed::<f64>(py, volume, value_range, absent)?,
            other => {
                return Err(PyTypeError::new_err(format!(
                    "cannot render a volume of dtype {other}; use uint8, uint16, int16, int8, uint32, int32, float32 or float64"
                )))
            }
        };
        let wfv = WorldFromVoxel::new(spacing_xyz, origin_xyz).map_err(to_py)?;
        let inner = py
            .detach(|| Renderer::new(vol, wfv, leaf_size))
            .map_err(to_py)?;
        Ok(Self { inner })
    }

    /// Bytes of the sample grid a volume of `shape` (z, y, x) is prepared into (`sample_bytes`:
    /// 1 for uint8 data, 2 for every other dtype).
    #[staticmethod]
    fn prepared_bytes(shape: (usize, usize, usize), sample_bytes: usize) -> PyResult<usize> {
        Volume::prepared_bytes([shape.2, shape.1, shape.0], sample_bytes).ok_or_else(|| {
            PyValueError::new_err(format!(
                "a volume of shape {shape:?} is too large to prepare"
            ))
        })
    }

    /// A renderer over the bricks of an open store, loaded on demand into a pool of
    /// `memory_bytes`; `step` 2 renders it at half resolution (`StoreBricks::with_step`). The
    /// bricks are read as `store` reads (O_DIRECT, I/O backend, queue depth, device profile),
    /// with their own block cache of `cache_bytes` and the profile's merge gap. Missing samples
    /// are rendered as `fill`, or absent with `absent`, or else an error.
    #[staticmethod]
    #[pyo3(signature = (store, fixed, value_range, memory_bytes, cache_bytes, leaf_size, spacing_xyz, origin_xyz, fill=None, step=1, absent=false))]
    #[allow(clippy::too_many_arguments)]
    fn from_store(
        py: Python<'_>,
        store: PyRef<'_, crate::NativeStore>,
        fixed: Option<(usize, f64)>,
        value_range: Option<(f64, f64)>,
        memory_bytes: usize,
        cache_bytes: u64,
        leaf_size: usize,
        spacing_xyz: [f64; 3],
        origin_xyz: [f64; 3],
        fill: Option<f64>,
        step: usize,
        absent: bool,
    ) -> PyResult<Self> {
        let missing = match (fill, absent) {
            (Some(_), true) => {
                return Err(PyValueError::new_err(
                    "missing samples are either filled or absent, not both",
                ))
            }
            (Some(f), false) => Missing::Fill(f),
            (None, true) => Missing::Absent,
            (None, false) => Missing::Error,
        };
        let wfv = WorldFromVoxel::new(spacing_xyz, origin_xyz).map_err(to_py)?;
        let path = store.inner.root().to_path_buf();
        let options = store.inner.options().clone();
        let inner = py
            .detach(|| {
                let src =
                    StoreBricks::open(&path, fixed, value_range, cache_bytes, missing, options)?
                        .with_step(step)?;
                let pv = PagedVolume::new(Box::new(src), memory_bytes)?;
                Renderer::new_paged(pv, wfv, leaf_size)
            })
            .map_err(to_py)?;
        Ok(Self { inner })
    }

    /// How a paged renderer reads its bricks (`"io_uring"` or `"threads"`), None for dense ones.
    #[getter]
    fn io_backend(&self) -> Option<&'static str> {
        self.inner.paged.as_ref().and_then(|p| p.io_backend())
    }

    /// (bricks, slots, pool bytes) for paged renderers, None for dense ones.
    #[getter]
    fn paged_info(&self) -> Option<(usize, usize, usize)> {
        self.inner
            .paged
            .as_ref()
            .map(|p| (p.num_bricks(), p.slots, p.pool_bytes()))
    }

    /// Renders one frame: (image (h, w, 4) uint8 or float32, stats JSON).
    fn render<'py>(
        &self,
        py: Python<'py>,
        camera_json: &str,
        tf_json: &str,
        options_json: &str,
        float_output: bool,
    ) -> PyResult<(Bound<'py, PyAny>, String)> {
        let camera = parse_camera(camera_json)?;
        let tf: TransferFunction =
            serde_json::from_str(tf_json).map_err(|e| json_err("transfer function", e))?;
        let mut opts = parse_options(options_json)?;
        opts.rgba8 = !float_output;
        let (image, stats) = py
            .detach(|| self.inner.render(&camera, &tf, &opts))
            .map_err(to_py)?;
        let shape = [image.height, image.width, 4];
        let arr = if float_output {
            let flat: Vec<f32> = image.rgba.into_flattened();
            numpy::PyArray1::from_vec(py, flat)
                .reshape(shape)?
                .into_any()
        } else {
            numpy::PyArray1::from_vec(py, image.rgba8)
                .reshape(shape)?
                .into_any()
        };
        let stats =
            serde_json::to_string(&stats).map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok((arr, stats))
    }

    /// (nz, ny, nx).
    #[getter]
    fn shape(&self) -> (usize, usize, usize) {
        let d = self.inner.volume.dims;
        (d[2], d[1], d[0])
    }

    #[getter]
    fn leaf_size(&self) -> usize {
        self.inner.tree.leaf_size
    }

    /// (value_offset, value_scale): data value = offset + sample code × scale.
    #[getter]
    fn value_map(&self) -> (f64, f64) {
        (
            self.inner.volume.value_offset,
            self.inner.volume.value_scale,
        )
    }

    /// Largest sample code (255 for u8 samples, 65535 for 16-bit codes).
    #[getter]
    fn sample_max(&self) -> f64 {
        match &self.inner.paged {
            Some(p) => p.sample_max(),
            None => self.inner.volume.sample_max(),
        }
    }

    #[getter]
    fn nbytes(&self) -> usize {
        if let Some(p) = &self.inner.paged {
            return p.pool_bytes();
        }
        match &self.inner.volume.samples {
            voxcast_render::volume::Samples::U8(v) => v.len(),
            voxcast_render::volume::Samples::U16(v) => 2 * v.len(),
        }
    }
}

/// Kernels this CPU runs, fastest first.
#[pyfunction]
fn render_kernels() -> Vec<&'static str> {
    [KernelKind::Avx512, KernelKind::Avx2, KernelKind::Scalar]
        .into_iter()
        .filter(|k| k.available())
        .map(|k| k.name())
        .collect()
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeRenderer>()?;
    m.add_function(wrap_pyfunction!(render_kernels, m)?)?;
    m.add("MAX_IMAGE_EDGE", voxcast_render::frame::MAX_IMAGE_EDGE)?;
    Ok(())
}
