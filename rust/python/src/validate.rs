//! Boundary checks for numpy arguments: every failure names the argument and the expected shape.

use numpy::{
    Element, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyInt};

use nalgebra::{Matrix3, Vector3};

use crate::errors::{InvalidParameterError, ShapeError};

/// A readonly, C-contiguous numpy array of element type `T`, checked against `expected`.
///
/// `expected` lists the required size of each axis; `None` means any size. `shape_text` is
/// the human form used in messages, e.g. `"(N, 2)"`.
pub fn array<'py, T: Element>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    expected: &[Option<usize>],
    shape_text: &str,
) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    let dtype_name = numpy_dtype_name(std::any::type_name::<T>());
    let untyped = obj.cast::<PyUntypedArray>().map_err(|_| {
        ShapeError::new_err(format!(
            "{name}: expected a numpy array of shape {shape_text} and dtype {dtype_name}, got {}",
            type_label(obj)
        ))
    })?;
    let shape = untyped.shape();
    let shape_ok = shape.len() == expected.len()
        && shape
            .iter()
            .zip(expected)
            .all(|(got, want)| want.is_none_or(|w| w == *got));
    if !shape_ok {
        return Err(ShapeError::new_err(format!(
            "{name}: expected shape {shape_text}, got {shape:?}"
        )));
    }
    let typed = obj.cast::<PyArrayDyn<T>>().map_err(|_| {
        ShapeError::new_err(format!(
            "{name}: expected dtype {dtype_name} for shape {shape_text}, got dtype {}",
            untyped
                .dtype()
                .str()
                .map(|s| s.to_string())
                .unwrap_or_else(|_| "?".to_owned())
        ))
    })?;
    if !typed.is_c_contiguous() {
        return Err(ShapeError::new_err(format!(
            "{name}: expected a C-contiguous array of shape {shape_text} (use numpy.ascontiguousarray)"
        )));
    }
    typed
        .try_readonly()
        .map_err(|e| ShapeError::new_err(format!("{name}: array is not readable ({e})")))
}

/// A (4, 4) float64 rigid transform: its rotation block and translation. The last row must
/// be within 1e-9 of `[0, 0, 0, 1]` and `R R^T` within 1e-5 of the identity with det R > 0
/// (`uplam._validation.as_pose` calls this check through `checked_rigid_pose`).
pub fn rigid_pose(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<(Matrix3<f64>, Vector3<f64>)> {
    let arr = array::<f64>(obj, name, &[Some(4), Some(4)], "(4, 4)")?;
    let v = arr.as_slice()?;
    if !v.iter().all(|x| x.is_finite()) {
        return Err(InvalidParameterError::new_err(format!(
            "{name}: pose contains NaN or inf"
        )));
    }
    let last_row = [v[12], v[13], v[14], v[15] - 1.0];
    if last_row.iter().any(|x| x.abs() > 1e-9) {
        return Err(InvalidParameterError::new_err(format!(
            "{name}: last row of a rigid transform must be [0, 0, 0, 1]"
        )));
    }
    let r = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
    let err = (r * r.transpose() - Matrix3::identity()).abs().max();
    if !(err <= 1e-5 && r.determinant() > 0.0) {
        return Err(InvalidParameterError::new_err(format!(
            "{name}: the 3x3 block is not a rotation matrix (R R^T differs from the identity \
             by {err:.1e}, at most 1e-5 is allowed; det R must be > 0)"
        )));
    }
    Ok((r, Vector3::new(v[3], v[7], v[11])))
}

/// A Python int (or numpy integer) as `T`: anything else, a bool, or a value outside `T`'s
/// range raises `InvalidParameterError` naming the argument (pyo3's own conversion raises
/// an unnamed `OverflowError` for `-1` as `usize`).
pub fn integer<T>(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<T>
where
    T: TryFrom<i128> + IntegerRange,
{
    let refuse = |got: String| {
        InvalidParameterError::new_err(format!(
            "{name}: expected an integer in [{}, {}], got {got}",
            T::LOWEST,
            T::HIGHEST
        ))
    };
    if obj.is_instance_of::<PyBool>() {
        return Err(refuse("a bool".to_owned()));
    }
    let wide = obj.extract::<i128>().map_err(|_| {
        refuse(if obj.is_instance_of::<PyInt>() {
            "an integer beyond 128 bits".to_owned()
        } else {
            type_label(obj)
        })
    })?;
    T::try_from(wide).map_err(|_| refuse(wide.to_string()))
}

/// The range of an integer type, as an error message states it.
pub trait IntegerRange {
    const LOWEST: i128;
    const HIGHEST: i128;
}

macro_rules! integer_range {
    ($($t:ty),*) => {
        $(impl IntegerRange for $t {
            const LOWEST: i128 = <$t>::MIN as i128;
            const HIGHEST: i128 = <$t>::MAX as i128;
        })*
    };
}

integer_range!(u8, u64, usize, i64);

/// numpy's name of a Rust element type, as users write it (`float32`, not `f32`).
fn numpy_dtype_name(rust_name: &str) -> &str {
    match rust_name {
        "f64" => "float64",
        "f32" => "float32",
        "i64" => "int64",
        "i32" => "int32",
        "i16" => "int16",
        "i8" => "int8",
        "u64" => "uint64",
        "u32" => "uint32",
        "u16" => "uint16",
        "u8" => "uint8",
        other => other,
    }
}

fn type_label(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "an unknown object".to_owned())
}
