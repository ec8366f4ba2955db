//! `uplam._core`: thin PyO3 bindings over `uplam-core`.
//!
//! Each submodule validates numpy inputs (shape, dtype, contiguity), releases the GIL around
//! the core call and maps `CoreError` to Python exceptions. No logic lives here.

use pyo3::prelude::*;

mod errors;
mod geometry;
mod localization;
mod mapping;
mod perception;
mod pool;
mod simulation;
mod validate;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    errors::register(m)?;
    geometry::register(m)?;
    simulation::register(m)?;
    localization::register(m)?;
    mapping::register(m)?;
    perception::register(m)?;
    Ok(())
}
