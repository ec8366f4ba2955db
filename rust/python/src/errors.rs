//! Mapping of `CoreError` to Python exceptions.
//!
//! `UplamError` is the base of both and derives from `ValueError` (every core error is a
//! problem with an argument), so callers may catch either.

use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use uplam_core::CoreError;

create_exception!(
    _core,
    UplamError,
    PyValueError,
    "Base class of errors raised by uplam._core."
);
create_exception!(
    _core,
    ShapeError,
    UplamError,
    "An array argument has the wrong shape, dtype or memory layout."
);
create_exception!(
    _core,
    InvalidParameterError,
    UplamError,
    "A scalar argument is outside its valid range."
);

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("UplamError", py.get_type::<UplamError>())?;
    m.add("ShapeError", py.get_type::<ShapeError>())?;
    m.add(
        "InvalidParameterError",
        py.get_type::<InvalidParameterError>(),
    )?;
    Ok(())
}

/// Convert a core error into the matching Python exception.
pub fn core_err(err: CoreError) -> PyErr {
    let msg = err.to_string();
    match err {
        CoreError::Shape { .. } => ShapeError::new_err(msg),
        CoreError::InvalidParameter { .. } | CoreError::OutOfRange { .. } => {
            InvalidParameterError::new_err(msg)
        }
    }
}
