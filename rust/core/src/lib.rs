//! Pure-Rust core of uplam.
//!
//! Hot loops of the uPLAM method (grid indexing, aggregation, particle map matching,
//! resampling) live here. The crate knows nothing of Python: `uplam-python` wraps it.
//!
//! Conventions: vehicle frame x forward, y left, z up; poses are world <- vehicle;
//! yaw in radians; cell index = floor(coordinate / resolution).

pub mod adapter;
pub mod buffer;
pub mod error;
pub mod geometry;
pub mod grid;
pub mod localization;
pub mod parallel;
pub mod sim;

pub use error::{CoreError, Result};
