//! The one error type of `uplam-core`.

use thiserror::Error;

/// Every failure the core can report. Bindings map each variant to a Python exception.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CoreError {
    /// An input array or buffer has the wrong length or shape.
    #[error("{name}: expected shape {expected}, got {got}")]
    Shape {
        name: &'static str,
        expected: String,
        got: String,
    },
    /// A scalar parameter is outside its valid range (e.g. a non-positive resolution).
    #[error("{name}: {reason}")]
    InvalidParameter { name: &'static str, reason: String },
    /// A coordinate without a cell: non-finite, or its cell index beyond i64. Printed with
    /// `{:?}`, which writes 1e300 rather than its 301 digits.
    #[error(
        "{name}: coordinate {value:?} m has no cell (non-finite, or floor(coordinate / \
         resolution) beyond int64)"
    )]
    OutOfRange { name: &'static str, value: f64 },
}

pub type Result<T> = std::result::Result<T, CoreError>;

impl CoreError {
    pub fn shape(name: &'static str, expected: impl Into<String>, got: impl Into<String>) -> Self {
        CoreError::Shape {
            name,
            expected: expected.into(),
            got: got.into(),
        }
    }

    pub fn invalid(name: &'static str, reason: impl Into<String>) -> Self {
        CoreError::InvalidParameter {
            name,
            reason: reason.into(),
        }
    }
}
