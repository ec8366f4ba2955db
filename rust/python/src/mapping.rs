//! Bindings of `uplam_core::grid`: the panoptic BEV grid as the Python class `PanopticGrid`.
//!
//! Arrays are validated here (shape, dtype, C order) and every core call runs with the GIL
//! released. The Python layer (`uplam.mapping`) wraps this class; use that instead.

use nalgebra::{IsometryMatrix3, Rotation3, Translation3};
use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use uplam_core::grid::{
    Aggregator, CellLayers, FrameInput, GridParams, PanopticGrid, RawCells, Window,
};

use crate::errors::{core_err, InvalidParameterError, ShapeError};
use crate::pool::detached;
use crate::validate;

fn aggregator(method: &str) -> PyResult<Aggregator> {
    Aggregator::from_name(method).ok_or_else(|| {
        InvalidParameterError::new_err(format!(
            "method: expected 'evidential', 'log-odds-softmax' or 'latest', got {method:?}"
        ))
    })
}

fn pose_from(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<IsometryMatrix3<f64>> {
    let (r, t) = validate::rigid_pose(obj, name)?;
    Ok(IsometryMatrix3::from_parts(
        Translation3::from(t),
        Rotation3::from_matrix_unchecked(r),
    ))
}

fn shaped2<T>(v: Vec<T>, rows: usize, cols: usize, name: &str) -> PyResult<Array2<T>> {
    Array2::from_shape_vec((rows, cols), v).map_err(|e| ShapeError::new_err(format!("{name}: {e}")))
}

/// Sparse tiled panoptic BEV grid (uplam-core): evidential, log-odds-softmax and latest
/// aggregators updated in one pass, fixed-point sums, exact merging.
#[pyclass(module = "uplam._core", name = "PanopticGrid")]
#[derive(Clone)]
pub struct PyPanopticGrid {
    inner: PanopticGrid,
}

type LayersTuple<'py> = (
    Option<Bound<'py, PyAny>>,
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
);

fn layers_to_py<'py>(
    py: Python<'py>,
    l: CellLayers,
    shape: &[usize],
    k: usize,
) -> PyResult<LayersTuple<'py>> {
    let probs = if l.probabilities.is_empty() && shape.iter().product::<usize>() > 0 {
        None
    } else {
        let mut full = shape.to_vec();
        full.push(k);
        let arr = numpy::ndarray::ArrayD::from_shape_vec(full, l.probabilities)
            .map_err(|e| ShapeError::new_err(format!("probabilities: {e}")))?;
        Some(arr.into_pyarray(py).into_any())
    };
    let dims = shape.to_vec();
    let reshape = |e: numpy::ndarray::ShapeError| ShapeError::new_err(format!("layers: {e}"));
    Ok((
        probs,
        numpy::ndarray::ArrayD::from_shape_vec(dims.clone(), l.classes)
            .map_err(reshape)?
            .into_pyarray(py)
            .into_any(),
        numpy::ndarray::ArrayD::from_shape_vec(dims.clone(), l.uncertainty)
            .map_err(reshape)?
            .into_pyarray(py)
            .into_any(),
        numpy::ndarray::ArrayD::from_shape_vec(dims.clone(), l.counts)
            .map_err(reshape)?
            .into_pyarray(py)
            .into_any(),
        numpy::ndarray::ArrayD::from_shape_vec(dims, l.instances)
            .map_err(reshape)?
            .into_pyarray(py)
            .into_any(),
    ))
}

#[pymethods]
impl PyPanopticGrid {
    /// PanopticGrid(resolution, tile_size, num_classes): meters per cell, cells per tile edge, K.
    #[new]
    fn new(
        resolution: f64,
        tile_size: &Bound<'_, PyAny>,
        num_classes: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let tile_size = validate::integer(tile_size, "tile_size")?;
        let num_classes = validate::integer(num_classes, "num_classes")?;
        let params = GridParams::new(resolution, tile_size, num_classes).map_err(core_err)?;
        Ok(PyPanopticGrid {
            inner: PanopticGrid::new(params),
        })
    }

    #[getter]
    fn resolution(&self) -> f64 {
        self.inner.params().resolution
    }

    #[getter]
    fn tile_size(&self) -> usize {
        self.inner.params().tile_size
    }

    #[getter]
    fn num_classes(&self) -> usize {
        self.inner.params().num_classes
    }

    #[getter]
    fn num_cells(&self) -> usize {
        self.inner.num_cells()
    }

    #[getter]
    fn num_tiles(&self) -> usize {
        self.inner.num_tiles()
    }

    #[getter]
    fn memory_bytes(&self) -> usize {
        self.inner.memory_bytes()
    }

    /// Distinct timestamps integrated so far (float64, first-seen order).
    fn timestamps<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, self.inner.timestamps())
    }

    /// An independent copy. Tiles are copy-on-write: this takes O(tiles) time and no cell
    /// memory; a tile is copied when either grid first changes it.
    fn copy(&self, py: Python<'_>) -> Self {
        py.detach(|| self.clone())
    }

    /// integrate(points, pose_world_lidar, alpha, log_odds, instances, timestamp) -> dict
    ///
    /// points (N, 3) float32 LiDAR frame; pose_world_lidar (4, 4) float64; alpha (N, K)
    /// float32; log_odds (N, K) float32 log(q / (1 - q)) of the softmax probabilities;
    /// instances (N,) int32 landmark ids or None; timestamp seconds.
    /// Returns counts: integrated, invalid, saturated, new_cells.
    #[pyo3(signature = (points, pose_world_lidar, alpha, log_odds, instances, timestamp))]
    #[allow(clippy::too_many_arguments)]
    fn integrate<'py>(
        &mut self,
        py: Python<'py>,
        points: &Bound<'py, PyAny>,
        pose_world_lidar: &Bound<'py, PyAny>,
        alpha: &Bound<'py, PyAny>,
        log_odds: &Bound<'py, PyAny>,
        instances: Option<&Bound<'py, PyAny>>,
        timestamp: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let k = self.inner.params().num_classes;
        let pts = validate::array::<f32>(points, "points", &[None, Some(3)], "(N, 3)")?;
        let n = pts.shape()[0];
        let ktext = format!("({n}, {k})");
        let a = validate::array::<f32>(alpha, "alpha", &[Some(n), Some(k)], &ktext)?;
        let lo = validate::array::<f32>(log_odds, "log_odds", &[Some(n), Some(k)], &ktext)?;
        let inst = match instances {
            Some(obj) if !obj.is_none() => Some(validate::array::<i32>(
                obj,
                "instances",
                &[Some(n)],
                &format!("({n},)"),
            )?),
            _ => None,
        };
        let pose = pose_from(pose_world_lidar, "pose_world_lidar")?;
        let input = FrameInput {
            points: pts.as_slice()?,
            pose_world_lidar: pose,
            alpha: a.as_slice()?,
            log_odds: lo.as_slice()?,
            instances: match &inst {
                Some(i) => Some(i.as_slice()?),
                None => None,
            },
            timestamp,
        };
        let grid = &mut self.inner;
        let stats = detached(py, || grid.integrate(&input))?;
        let out = PyDict::new(py);
        out.set_item("integrated", stats.integrated)?;
        out.set_item("invalid", stats.invalid)?;
        out.set_item("saturated", stats.saturated)?;
        out.set_item("new_cells", stats.new_cells)?;
        Ok(out)
    }

    /// merge_from(other, remap_from, remap_to): add other's cells in place; other's landmark
    /// id remap_from[i] becomes remap_to[i] ((L,) int32 each).
    fn merge_from<'py>(
        &mut self,
        py: Python<'py>,
        other: &Self,
        remap_from: &Bound<'py, PyAny>,
        remap_to: &Bound<'py, PyAny>,
    ) -> PyResult<()> {
        let pairs = remap_pairs(remap_from, remap_to)?;
        let grid = &mut self.inner;
        let src = &other.inner;
        detached(py, || grid.merge_from(src, &pairs))
    }

    /// remap_instances(remap_from, remap_to): in the instance layer, landmark id
    /// remap_from[i] becomes remap_to[i] ((L,) int32 each).
    fn remap_instances<'py>(
        &mut self,
        py: Python<'py>,
        remap_from: &Bound<'py, PyAny>,
        remap_to: &Bound<'py, PyAny>,
    ) -> PyResult<()> {
        let pairs = remap_pairs(remap_from, remap_to)?;
        let grid = &mut self.inner;
        detached(py, || grid.remap_instances(&pairs))
    }

    /// Inclusive (ix_min, iy_min, ix_max, iy_max) of the observed cells, or None.
    fn bounds(&self, py: Python<'_>) -> PyResult<Option<(i64, i64, i64, i64)>> {
        let grid = &self.inner;
        detached(py, || Ok(grid.bounds()))
    }

    /// dense(method, ix0, iy0, nx, ny, with_probabilities) ->
    /// (probabilities (ny, nx, K) float32 or None, classes uint8, uncertainty float32,
    /// counts uint32, instances int32), each (ny, nx).
    #[allow(clippy::too_many_arguments)]
    fn dense<'py>(
        &self,
        py: Python<'py>,
        method: &str,
        ix0: &Bound<'py, PyAny>,
        iy0: &Bound<'py, PyAny>,
        nx: &Bound<'py, PyAny>,
        ny: &Bound<'py, PyAny>,
        with_probabilities: bool,
    ) -> PyResult<LayersTuple<'py>> {
        let ix0: i64 = validate::integer(ix0, "ix0")?;
        let iy0: i64 = validate::integer(iy0, "iy0")?;
        let nx: usize = validate::integer(nx, "nx")?;
        let ny: usize = validate::integer(ny, "ny")?;
        let m = aggregator(method)?;
        let grid = &self.inner;
        let w = Window { ix0, iy0, nx, ny };
        let layers = detached(py, || grid.dense(m, w, with_probabilities))?;
        let mut out = layers_to_py(py, layers, &[ny, nx], grid.params().num_classes)?;
        if !with_probabilities {
            out.0 = None;
        }
        Ok(out)
    }

    /// sparse(method, with_probabilities) -> (ix, iy, probabilities or None, classes,
    /// uncertainty, counts, instances) of the observed cells sorted by (iy, ix).
    #[allow(clippy::type_complexity)]
    fn sparse<'py>(
        &self,
        py: Python<'py>,
        method: &str,
        with_probabilities: bool,
    ) -> PyResult<(
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Option<Bound<'py, PyAny>>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
    )> {
        let m = aggregator(method)?;
        let grid = &self.inner;
        let cells = detached(py, || Ok(grid.sparse(m, with_probabilities)))?;
        let n = cells.ix.len();
        let ix = Array1::from_vec(cells.ix).into_pyarray(py).into_any();
        let iy = Array1::from_vec(cells.iy).into_pyarray(py).into_any();
        let (p, c, u, cnt, inst) = layers_to_py(py, cells.layers, &[n], grid.params().num_classes)?;
        Ok((
            ix,
            iy,
            if with_probabilities { p } else { None },
            c,
            u,
            cnt,
            inst,
        ))
    }

    /// The full state of the observed cells sorted by (iy, ix): a dict of arrays ix, iy (M,)
    /// int64, counts (M,) uint32, evidence (M, K) uint64, log_odds (M, K) int64,
    /// latest_alpha (M, K) float32, latest_timestamp (M,) float64, instances (M,) int32.
    fn raw<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let grid = &self.inner;
        let k = grid.params().num_classes;
        let raw = detached(py, || Ok(grid.raw()))?;
        let m = raw.ix.len();
        let out = PyDict::new(py);
        out.set_item("ix", Array1::from_vec(raw.ix).into_pyarray(py))?;
        out.set_item("iy", Array1::from_vec(raw.iy).into_pyarray(py))?;
        out.set_item("counts", Array1::from_vec(raw.counts).into_pyarray(py))?;
        out.set_item(
            "evidence",
            shaped2(raw.evidence, m, k, "evidence")?.into_pyarray(py),
        )?;
        out.set_item(
            "log_odds",
            shaped2(raw.log_odds, m, k, "log_odds")?.into_pyarray(py),
        )?;
        out.set_item(
            "latest_alpha",
            shaped2(raw.latest_alpha, m, k, "latest_alpha")?.into_pyarray(py),
        )?;
        out.set_item(
            "latest_timestamp",
            Array1::from_vec(raw.latest_timestamp).into_pyarray(py),
        )?;
        out.set_item(
            "instances",
            Array1::from_vec(raw.instances).into_pyarray(py),
        )?;
        Ok(out)
    }

    /// from_raw(resolution, tile_size, num_classes, ix, iy, counts, evidence, log_odds,
    /// latest_alpha, latest_timestamp, instances) -> PanopticGrid, every value checked.
    #[staticmethod]
    #[allow(clippy::too_many_arguments)]
    fn from_raw<'py>(
        py: Python<'py>,
        resolution: f64,
        tile_size: &Bound<'py, PyAny>,
        num_classes: &Bound<'py, PyAny>,
        ix: &Bound<'py, PyAny>,
        iy: &Bound<'py, PyAny>,
        counts: &Bound<'py, PyAny>,
        evidence: &Bound<'py, PyAny>,
        log_odds: &Bound<'py, PyAny>,
        latest_alpha: &Bound<'py, PyAny>,
        latest_timestamp: &Bound<'py, PyAny>,
        instances: &Bound<'py, PyAny>,
    ) -> PyResult<Self> {
        let tile_size = validate::integer(tile_size, "tile_size")?;
        let num_classes = validate::integer(num_classes, "num_classes")?;
        let params = GridParams::new(resolution, tile_size, num_classes).map_err(core_err)?;
        let k = num_classes;
        let ix = validate::array::<i64>(ix, "ix", &[None], "(M,)")?;
        let m = ix.shape()[0];
        let mt = format!("({m},)");
        let mk = format!("({m}, {k})");
        let iy = validate::array::<i64>(iy, "iy", &[Some(m)], &mt)?;
        let counts = validate::array::<u32>(counts, "counts", &[Some(m)], &mt)?;
        let ev = validate::array::<u64>(evidence, "evidence", &[Some(m), Some(k)], &mk)?;
        let lo = validate::array::<i64>(log_odds, "log_odds", &[Some(m), Some(k)], &mk)?;
        let la = validate::array::<f32>(latest_alpha, "latest_alpha", &[Some(m), Some(k)], &mk)?;
        let lt = validate::array::<f64>(latest_timestamp, "latest_timestamp", &[Some(m)], &mt)?;
        let inst = validate::array::<i32>(instances, "instances", &[Some(m)], &mt)?;
        let raw = RawCells {
            ix: ix.as_slice()?.to_vec(),
            iy: iy.as_slice()?.to_vec(),
            counts: counts.as_slice()?.to_vec(),
            evidence: ev.as_slice()?.to_vec(),
            log_odds: lo.as_slice()?.to_vec(),
            latest_alpha: la.as_slice()?.to_vec(),
            latest_timestamp: lt.as_slice()?.to_vec(),
            instances: inst.as_slice()?.to_vec(),
        };
        let grid = detached(py, || PanopticGrid::from_raw(params, &raw))?;
        Ok(PyPanopticGrid { inner: grid })
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPanopticGrid>()?;
    m.add("GRID_VOID_ID", uplam_core::grid::VOID_ID)?;
    m.add(
        "EVIDENCE_FRAC_BITS",
        uplam_core::grid::quantize::EVIDENCE_FRAC_BITS,
    )?;
    m.add(
        "LOG_ODDS_FRAC_BITS",
        uplam_core::grid::quantize::LOG_ODDS_FRAC_BITS,
    )?;
    m.add("ALPHA_MAX", uplam_core::grid::quantize::ALPHA_MAX)?;
    m.add("LOG_ODDS_MAX", uplam_core::grid::quantize::LOG_ODDS_MAX)?;
    m.add("MAX_CELL_COUNT", uplam_core::grid::quantize::MAX_CELL_COUNT)?;
    Ok(())
}

/// (old, new) landmark id pairs from two (L,) int32 arrays.
fn remap_pairs(
    remap_from: &Bound<'_, PyAny>,
    remap_to: &Bound<'_, PyAny>,
) -> PyResult<Vec<(i32, i32)>> {
    let from = validate::array::<i32>(remap_from, "remap_from", &[None], "(L,)")?;
    let l = from.shape()[0];
    let to = validate::array::<i32>(remap_to, "remap_to", &[Some(l)], &format!("({l},)"))?;
    Ok(from
        .as_slice()?
        .iter()
        .copied()
        .zip(to.as_slice()?.iter().copied())
        .collect())
}
