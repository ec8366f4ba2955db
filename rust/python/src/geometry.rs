//! Bindings of `uplam_core::geometry`.

use nalgebra::{Isometry2, Vector2};
use numpy::ndarray::{Array1, Array2};
use numpy::{Element, IntoPyArray, PyArray1, PyArray2, PyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use uplam_core::geometry;

use crate::errors::ShapeError;
use crate::pool::detached;
use crate::validate;

/// transform_points_se2(points, pose) -> (N, 2) float64: target <- source points.
///
/// points: (N, 2) float64 C-contiguous; pose: (x, y, yaw) in meters and radians.
#[pyfunction]
fn transform_points_se2<'py>(
    py: Python<'py>,
    points: &Bound<'py, PyAny>,
    pose: (f64, f64, f64),
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let arr = validate::array::<f64>(points, "points", &[None, Some(2)], "(N, 2)")?;
    let (x, y, yaw) = pose;
    if !(x.is_finite() && y.is_finite() && yaw.is_finite()) {
        return Err(ShapeError::new_err(format!(
            "pose: expected finite (x, y, yaw), got ({x}, {y}, {yaw})"
        )));
    }
    let iso = Isometry2::new(Vector2::new(x, y), yaw);
    let src = arr.as_slice()?;
    let n = src.len() / 2;
    let out = detached(py, || {
        let mut out = vec![0.0; src.len()];
        geometry::transform_points_se2(src, &iso, &mut out).map(|_| out)
    })?;
    let out = Array2::from_shape_vec((n, 2), out)
        .map_err(|e| ShapeError::new_err(format!("points: {e}")))?;
    Ok(out.into_pyarray(py))
}

/// cell_indices(points, resolution) -> (N, 2) int64: floor(coordinate / resolution).
///
/// points: (N, 2) float64 C-contiguous, meters; resolution: meters per cell, > 0.
#[pyfunction]
fn cell_indices<'py>(
    py: Python<'py>,
    points: &Bound<'py, PyAny>,
    resolution: f64,
) -> PyResult<Bound<'py, PyArray2<i64>>> {
    let arr = validate::array::<f64>(points, "points", &[None, Some(2)], "(N, 2)")?;
    let src = arr.as_slice()?;
    let n = src.len() / 2;
    let out = detached(py, || {
        let mut out = vec![0_i64; src.len()];
        geometry::cell_indices(src, resolution, &mut out).map(|_| out)
    })?;
    let out = Array2::from_shape_vec((n, 2), out)
        .map_err(|e| ShapeError::new_err(format!("points: {e}")))?;
    Ok(out.into_pyarray(py))
}

/// Pixels (N, 2) and depths (N,).
type Projection<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>);

/// project_points(points, T_cam_lidar, intrinsics) -> (uv (N, 2) float64, depth (N,) float64)
///
/// points: (N, C >= 3) float32 or float64 C-contiguous, LiDAR frame (meters; columns past z
/// ignored); T_cam_lidar: (4, 4) float64 rigid, camera <- lidar; intrinsics: (3, 3) float64
/// K. NaN pixels for depth <= 0.
#[pyfunction]
fn project_points<'py>(
    py: Python<'py>,
    points: &Bound<'py, PyAny>,
    t_cam_lidar: &Bound<'py, PyAny>,
    intrinsics: &Bound<'py, PyAny>,
) -> PyResult<Projection<'py>> {
    let (r, t) = validate::rigid_pose(t_cam_lidar, "T_cam_lidar")?;
    let k = validate::array::<f64>(intrinsics, "intrinsics", &[Some(3), Some(3)], "(3, 3)")?;
    let k = k.as_slice()?;
    let kk: [f64; 9] = std::array::from_fn(|i| k[i]);
    let rr: [f64; 9] = std::array::from_fn(|i| r[(i / 3, i % 3)]);
    let tt = [t[0], t[1], t[2]];
    if points.cast::<PyArrayDyn<f32>>().is_ok() {
        project_with::<f32>(py, points, &rr, &tt, &kk)
    } else {
        project_with::<f64>(py, points, &rr, &tt, &kk)
    }
}

fn project_with<'py, T: Element + Copy + Into<f64> + Sync>(
    py: Python<'py>,
    points: &Bound<'py, PyAny>,
    rotation: &[f64; 9],
    translation: &[f64; 3],
    intrinsics: &[f64; 9],
) -> PyResult<Projection<'py>> {
    let a = validate::array::<T>(points, "points", &[None, None], "(N, C) with C >= 3")?;
    let (n, c) = (a.shape()[0], a.shape()[1]);
    let src = a.as_slice()?;
    let (uv, depth) = detached(py, || {
        let (mut uv, mut depth) = (vec![0.0; 2 * n], vec![0.0; n]);
        geometry::project_points(
            src,
            c,
            rotation,
            translation,
            intrinsics,
            &mut uv,
            &mut depth,
        )
        .map(|_| (uv, depth))
    })?;
    let uv = Array2::from_shape_vec((n, 2), uv)
        .map_err(|e| ShapeError::new_err(format!("points: {e}")))?;
    Ok((uv.into_pyarray(py), Array1::from(depth).into_pyarray(py)))
}

/// checked_rigid_pose(pose, name) -> (4, 4) float64: a new array holding `pose`, which must
/// be a (4, 4) float64 C-contiguous rigid transform (see `validate::rigid_pose`), with its
/// last row set to exactly [0, 0, 0, 1]. Errors name the argument `name`.
#[pyfunction]
fn checked_rigid_pose<'py>(
    py: Python<'py>,
    pose: &Bound<'py, PyAny>,
    name: &str,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (r, t) = validate::rigid_pose(pose, name)?;
    let mut out = Array2::<f64>::zeros((4, 4));
    for i in 0..3 {
        for j in 0..3 {
            out[[i, j]] = r[(i, j)];
        }
        out[[i, 3]] = t[i];
    }
    out[[3, 3]] = 1.0;
    Ok(out.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(checked_rigid_pose, m)?)?;
    m.add_function(wrap_pyfunction!(project_points, m)?)?;
    m.add_function(wrap_pyfunction!(transform_points_se2, m)?)?;
    m.add_function(wrap_pyfunction!(cell_indices, m)?)?;
    Ok(())
}
