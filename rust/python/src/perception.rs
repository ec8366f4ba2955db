//! Bindings of `uplam_core::adapter` (the logits adapter's per-pixel group sums).

use numpy::ndarray::Array3;
use numpy::{Element, IntoPyArray, PyArray3, PyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use uplam_core::adapter;

use crate::errors::ShapeError;
use crate::pool::detached;
use crate::validate;

fn run<'py, T: Element + Copy + Into<f64> + Sync>(
    py: Python<'py>,
    logits: &Bound<'py, PyAny>,
    group: &[i32],
    num_classes: usize,
    evidence: bool,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let c = group.len();
    let a = validate::array::<T>(
        logits,
        "logits",
        &[None, None, Some(c)],
        &format!("(H, W, {c})"),
    )?;
    let (h, w) = (a.shape()[0], a.shape()[1]);
    let src = a.as_slice()?;
    let k1 = num_classes + 1;
    let out = detached(py, || {
        let mut out = vec![0.0; h * w * k1];
        if evidence {
            adapter::group_evidence(src, group, num_classes, &mut out)
        } else {
            adapter::group_probabilities(src, group, num_classes, &mut out)
        }
        .map(|_| out)
    })?;
    let out = Array3::from_shape_vec((h, w, k1), out)
        .map_err(|e| ShapeError::new_err(format!("logits: {e}")))?;
    Ok(out.into_pyarray(py))
}

fn dispatch<'py>(
    py: Python<'py>,
    logits: &Bound<'py, PyAny>,
    group: &Bound<'py, PyAny>,
    num_classes: &Bound<'py, PyAny>,
    evidence: bool,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let num_classes: usize = validate::integer(num_classes, "num_classes")?;
    let g = validate::array::<i32>(group, "group", &[None], "(C,)")?;
    let g = g.as_slice()?.to_vec();
    if logits.cast::<PyArrayDyn<f32>>().is_ok() {
        run::<f32>(py, logits, &g, num_classes, evidence)
    } else {
        run::<f64>(py, logits, &g, num_classes, evidence)
    }
}

/// group_probabilities(logits, group, num_classes) -> (H, W, K + 1) float64
///
/// logits: (H, W, C) float32 or float64 C-contiguous, finite; group: (C,) int32 class of each
/// channel (-1: void); the softmax over C summed per class, void = clamp(1 - sum, 0, 1) last.
#[pyfunction]
fn group_probabilities<'py>(
    py: Python<'py>,
    logits: &Bound<'py, PyAny>,
    group: &Bound<'py, PyAny>,
    num_classes: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    dispatch(py, logits, group, num_classes, false)
}

/// group_evidence(logits, group, num_classes) -> (H, W, K + 1) float64
///
/// softplus(logits) summed per class, the void channels' sum last (arguments as for
/// group_probabilities).
#[pyfunction]
fn group_evidence<'py>(
    py: Python<'py>,
    logits: &Bound<'py, PyAny>,
    group: &Bound<'py, PyAny>,
    num_classes: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    dispatch(py, logits, group, num_classes, true)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(group_probabilities, m)?)?;
    m.add_function(wrap_pyfunction!(group_evidence, m)?)?;
    Ok(())
}
