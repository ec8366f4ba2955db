//! Bindings of `uplam_core::localization`: particle scoring, label packing, resampling, KLD.

use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use uplam_core::localization::{
    self as loc, ClassMetric, GlobalRaster, InstanceMean, KldOptions, LocalCells, Pcg64,
    ResamplingMethod, ScoringOptions,
};

use crate::errors::{core_err, InvalidParameterError, ShapeError};
use crate::pool::detached;
use crate::validate;

type ScoreArrays<'py> = (
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<u32>>,
    Bound<'py, PyArray1<u32>>,
);

/// score_particles(particles, global_labels, global_instances, flagged, window, local_xy,
/// local_classes, local_uncertainty, local_instances, num_classes, metric, regularizer,
/// use_uncertainty, uncertainty_eps, use_instances)
/// -> (log_weight, class_score, instance_score, compared_cells, matched_instances), each (P,).
///
/// particles: (P, 3) float64 (x, y, yaw), world frame, meters / radians.
/// global_labels: (ny, nx) uint8; global_instances: (ny, nx) int32 or None.
/// window: (ix0, iy0, resolution) of the global raster.
/// local_xy: (M, 2) float64 vehicle-frame cell centers; local_classes (M,) uint8;
/// local_uncertainty (M,) float32; local_instances (M,) int32.
/// metric: "miou" | "cosine" | "accuracy"; regularizer: r or None (plain metric);
/// instance_mean: "matched" (SPEC 4) | "observed".
#[pyfunction]
#[pyo3(signature = (particles, global_labels, global_instances, flagged, window, local_xy,
    local_classes, local_uncertainty, local_instances, num_classes, metric, regularizer,
    use_uncertainty, uncertainty_eps, use_instances, instance_mean="matched"))]
#[allow(clippy::too_many_arguments)]
fn score_particles<'py>(
    py: Python<'py>,
    particles: &Bound<'py, PyAny>,
    global_labels: &Bound<'py, PyAny>,
    global_instances: Option<&Bound<'py, PyAny>>,
    flagged: bool,
    window: (Bound<'py, PyAny>, Bound<'py, PyAny>, f64),
    local_xy: &Bound<'py, PyAny>,
    local_classes: &Bound<'py, PyAny>,
    local_uncertainty: &Bound<'py, PyAny>,
    local_instances: &Bound<'py, PyAny>,
    num_classes: &Bound<'py, PyAny>,
    metric: &str,
    regularizer: Option<f64>,
    use_uncertainty: bool,
    uncertainty_eps: f64,
    use_instances: bool,
    instance_mean: &str,
) -> PyResult<ScoreArrays<'py>> {
    let parts = validate::array::<f64>(particles, "particles", &[None, Some(3)], "(P, 3)")?;
    let labels = validate::array::<u8>(global_labels, "global_labels", &[None, None], "(ny, nx)")?;
    let (ny, nx) = {
        let s = labels.shape();
        (s[0], s[1])
    };
    let shape_text = format!("({ny}, {nx})");
    let inst = global_instances
        .map(|a| validate::array::<i32>(a, "global_instances", &[Some(ny), Some(nx)], &shape_text))
        .transpose()?;
    let xy = validate::array::<f64>(local_xy, "local_xy", &[None, Some(2)], "(M, 2)")?;
    let m = xy.shape()[0];
    let m_text = format!("({m},)");
    let lc = validate::array::<u8>(local_classes, "local_classes", &[Some(m)], &m_text)?;
    let lu = validate::array::<f32>(local_uncertainty, "local_uncertainty", &[Some(m)], &m_text)?;
    let li = validate::array::<i32>(local_instances, "local_instances", &[Some(m)], &m_text)?;
    let opts = ScoringOptions {
        num_classes: validate::integer(num_classes, "num_classes")?,
        metric: ClassMetric::parse(metric).map_err(core_err)?,
        regularizer,
        use_uncertainty,
        uncertainty_eps,
        use_instances,
        instance_mean: InstanceMean::parse(instance_mean).map_err(core_err)?,
    };
    let (ix0, iy0, resolution) = (
        validate::integer::<i64>(&window.0, "window[0] (ix0)")?,
        validate::integer::<i64>(&window.1, "window[1] (iy0)")?,
        window.2,
    );
    let parts = parts.as_slice()?;
    let labels = labels.as_slice()?;
    let inst = match &inst {
        Some(a) => Some(a.as_slice()?),
        None => None,
    };
    let local = LocalCells {
        xy: xy.as_slice()?,
        classes: lc.as_slice()?,
        uncertainty: lu.as_slice()?,
        instances: li.as_slice()?,
    };
    let scores = detached(py, || {
        let global = GlobalRaster::new(labels, inst, flagged, ix0, iy0, nx, ny, resolution)?;
        loc::score_particles(&global, &local, parts, &opts)
    })?;
    Ok((
        Array1::from(scores.log_weight).into_pyarray(py),
        Array1::from(scores.class_score).into_pyarray(py),
        Array1::from(scores.instance_score).into_pyarray(py),
        Array1::from(scores.compared_cells).into_pyarray(py),
        Array1::from(scores.matched_instances).into_pyarray(py),
    ))
}

/// pack_global_labels(classes, instances, num_classes) -> (ny, nx) uint8 packed labels.
///
/// classes: (ny, nx) uint8; instances: (ny, nx) int32. Bit 7 marks informative cells with an
/// instance id > 0; needs num_classes <= 127.
#[pyfunction]
fn pack_global_labels<'py>(
    py: Python<'py>,
    classes: &Bound<'py, PyAny>,
    instances: &Bound<'py, PyAny>,
    num_classes: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray2<u8>>> {
    let num_classes: usize = validate::integer(num_classes, "num_classes")?;
    let c = validate::array::<u8>(classes, "classes", &[None, None], "(ny, nx)")?;
    let (ny, nx) = (c.shape()[0], c.shape()[1]);
    let i = validate::array::<i32>(
        instances,
        "instances",
        &[Some(ny), Some(nx)],
        &format!("({ny}, {nx})"),
    )?;
    let (c, i) = (c.as_slice()?, i.as_slice()?);
    let out = detached(py, || {
        let mut out = vec![0u8; c.len()];
        loc::pack_labels(c, i, num_classes, &mut out).map(|_| out)
    })?;
    let out = Array2::from_shape_vec((ny, nx), out)
        .map_err(|e| ShapeError::new_err(format!("classes: {e}")))?;
    Ok(out.into_pyarray(py))
}

/// resample(weights, n, method, seed) -> (n,) int64 parent indices, ascending.
///
/// weights: (P,) float64, finite, >= 0, positive sum (normalized here);
/// method: "systematic" | "stratified" | "multinomial" | "residual"; seed: u64.
#[pyfunction]
fn resample<'py>(
    py: Python<'py>,
    weights: &Bound<'py, PyAny>,
    n: &Bound<'py, PyAny>,
    method: &str,
    seed: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let n: usize = validate::integer(n, "n")?;
    let seed: u64 = validate::integer(seed, "seed")?;
    let w = validate::array::<f64>(weights, "weights", &[None], "(P,)")?;
    let method = ResamplingMethod::parse(method).map_err(core_err)?;
    let w = w.as_slice()?;
    let idx = py
        .detach(|| loc::resample_indices(w, n, method, &mut Pcg64::new(seed)))
        .map_err(core_err)?;
    let idx: Vec<i64> = idx.into_iter().map(|i| i as i64).collect();
    Ok(Array1::from(idx).into_pyarray(py))
}

/// kld_sample_size(particles, weights, bin_xy, bin_yaw, epsilon, z, min_particles,
/// max_particles, seed) -> (n, occupied_bins).
///
/// particles: (P, 3) float64; weights: (P,) float64. Fox 2003 KLD bound on a sequential
/// multinomial draw, bounded to [min_particles, max_particles].
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn kld_sample_size<'py>(
    py: Python<'py>,
    particles: &Bound<'py, PyAny>,
    weights: &Bound<'py, PyAny>,
    bin_xy: f64,
    bin_yaw: f64,
    epsilon: f64,
    z: f64,
    min_particles: &Bound<'py, PyAny>,
    max_particles: &Bound<'py, PyAny>,
    seed: &Bound<'py, PyAny>,
) -> PyResult<(usize, usize)> {
    let min_particles: usize = validate::integer(min_particles, "min_particles")?;
    let max_particles: usize = validate::integer(max_particles, "max_particles")?;
    let seed: u64 = validate::integer(seed, "seed")?;
    let p = validate::array::<f64>(particles, "particles", &[None, Some(3)], "(P, 3)")?;
    let n = p.shape()[0];
    let w = validate::array::<f64>(weights, "weights", &[Some(n)], &format!("({n},)"))?;
    let opts = KldOptions {
        bin_xy,
        bin_yaw,
        epsilon,
        z,
        min_particles,
        max_particles,
    };
    let (p, w) = (p.as_slice()?, w.as_slice()?);
    py.detach(|| loc::kld_sample_size(p, w, &opts, &mut Pcg64::new(seed)))
        .map_err(core_err)
}

/// kld_required_particles(k, epsilon, z) -> float: Fox 2003's n(k), rounded up.
#[pyfunction]
fn kld_required_particles(k: &Bound<'_, PyAny>, epsilon: f64, z: f64) -> PyResult<f64> {
    let k: usize = validate::integer(k, "k")?;
    loc::check_bound_parameters(epsilon, z).map_err(core_err)?;
    Ok(loc::kld_required_particles(k, epsilon, z))
}

/// pcg64_uniform(seed, n) -> (n,) float64 uniforms in [0, 1) from the core's seeded PCG64.
#[pyfunction]
fn pcg64_uniform<'py>(
    py: Python<'py>,
    seed: &Bound<'py, PyAny>,
    n: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let seed: u64 = validate::integer(seed, "seed")?;
    let n: usize = validate::integer(n, "n")?;
    if n > loc::MAX_DRAWS {
        return Err(InvalidParameterError::new_err(format!(
            "n: at most {} values, got {n}",
            loc::MAX_DRAWS
        )));
    }
    let v: Vec<f64> = py.detach(|| {
        let mut rng = Pcg64::new(seed);
        (0..n).map(|_| rng.next_f64()).collect()
    });
    Ok(PyArray1::from_vec(py, v))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(score_particles, m)?)?;
    m.add_function(wrap_pyfunction!(pack_global_labels, m)?)?;
    m.add_function(wrap_pyfunction!(resample, m)?)?;
    m.add_function(wrap_pyfunction!(kld_sample_size, m)?)?;
    m.add_function(wrap_pyfunction!(kld_required_particles, m)?)?;
    m.add_function(wrap_pyfunction!(pcg64_uniform, m)?)?;
    Ok(())
}
