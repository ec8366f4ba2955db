//! Core calls without the GIL, in this process's rayon pool.
//!
//! rayon's global pool does not survive `fork`: a child process forked after any parallel
//! call (Python data loaders and `multiprocessing` fork by default on Linux) would wait
//! forever at its first one. `uplam_core::parallel::install` runs the work in a pool owned by
//! the current process; every binding whose core call uses rayon goes through [`detached`]
//! (the others release the GIL with `py.detach` alone).

use pyo3::prelude::*;
use uplam_core::{parallel, CoreError};

use crate::errors::core_err;

/// `work` with the GIL released, in this process's pool; a `CoreError` becomes the matching
/// Python exception.
pub fn detached<T: Send>(
    py: Python<'_>,
    work: impl FnOnce() -> Result<T, CoreError> + Send,
) -> PyResult<T> {
    py.detach(|| parallel::install(work).and_then(|r| r))
        .map_err(core_err)
}
