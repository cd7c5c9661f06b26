//! The `voxcast._native` extension module: a shim over the `voxcast-py` library crate.

use pyo3::prelude::*;

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    voxcast_py::register(m)
}
