//! The panoptic BEV grid: sparse tiles in a hash map, all three aggregators in one pass.
//!
//! Points move LiDAR -> world with one rigid transform; a point's cell is
//! `floor(world x / resolution), floor(world y / resolution)`, with the world coordinates
//! evaluated as `((r0 * px + r1 * py) + r2 * pz) + t` in float64 (the NumPy references use
//! the same order, so cell assignment is reproducible bit for bit).
//!
//! Integration of one frame ([`super::integrate`]): (1) in parallel, every point's tile and
//! cell, or "invalid", and the runs of consecutive points in one tile; (2) a counting sort of
//! the runs by tile; (3) in parallel over tiles (each tile is owned by one task, so no locks),
//! every point updates its cell's record: evidence and log-odds sums (fixed point, see
//! [`super::quantize`]), count, latest measurement, landmark id.
//!
//! A frame is applied all or nothing with respect to errors: bad arguments are reported before
//! any cell changes. Bad values inside the arrays (non-finite coordinates, alpha < 1,
//! non-finite log-odds) only skip their point, which is counted as invalid.

use nalgebra::IsometryMatrix3;
use rayon::prelude::*;

use super::aggregate::{cell_output, Aggregator};
use super::hash::FxHashMap;
use super::integrate::{integrate_tile, locate, Frame, Run, TileScratch, INVALID};
use super::quantize::{
    quantize_evidence, quantize_log_odds, ALPHA_MAX, LOG_ODDS_MAX, MAX_CELL_COUNT,
};
use super::record::{replaces, Layout, RecordShape};
use super::tile::Tile;
use crate::buffer::try_filled;
use crate::error::{CoreError, Result};
use crate::geometry::check_resolution;

/// Label of unobserved cells in the class layer (as `uplam.classes.VOID_ID`).
pub const VOID_ID: u8 = 255;
/// Largest number of classes (ids 0..K-1 must leave `VOID_ID` free).
pub const MAX_CLASSES: usize = 254;
/// Largest tile edge in cells (as `mapping.tile_size_cells`): a touched tile's slot index
/// costs 4 MiB at this size.
pub const MAX_TILE_SIZE: usize = 1024;
/// Largest dense window (cells) one export may allocate.
pub const MAX_WINDOW_CELLS: usize = 1 << 30;
/// Largest dense export in bytes (all layers together).
pub const MAX_WINDOW_BYTES: usize = 1 << 34;

/// Grid geometry and class count.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridParams {
    /// Cell edge, meters.
    pub resolution: f64,
    /// Tile edge, cells.
    pub tile_size: usize,
    /// K, the number of classes.
    pub num_classes: usize,
}

impl GridParams {
    pub fn new(resolution: f64, tile_size: usize, num_classes: usize) -> Result<Self> {
        check_resolution(resolution)?;
        if !(1..=MAX_TILE_SIZE).contains(&tile_size) {
            return Err(CoreError::invalid(
                "tile_size",
                format!("must be 1..={MAX_TILE_SIZE} cells, got {tile_size}"),
            ));
        }
        if !(1..=MAX_CLASSES).contains(&num_classes) {
            return Err(CoreError::invalid(
                "num_classes",
                format!("must be 1..={MAX_CLASSES}, got {num_classes}"),
            ));
        }
        Ok(GridParams {
            resolution,
            tile_size,
            num_classes,
        })
    }
}

/// One frame's augmented points.
pub struct FrameInput<'a> {
    /// (N, 3) float32 x, y, z in the LiDAR frame, flat row-major.
    pub points: &'a [f32],
    /// world <- lidar.
    pub pose_world_lidar: IsometryMatrix3<f64>,
    /// (N, K) float32 Dirichlet parameters (>= 1), flat row-major.
    pub alpha: &'a [f32],
    /// (N, K) float32 log-odds `log(q / (1 - q))` of the softmax probabilities q, for the
    /// log-odds aggregator, flat row-major (clamped to `LOG_ODDS_MAX` in magnitude).
    pub log_odds: &'a [f32],
    /// (N,) landmark id per point (0 = none), or None.
    pub instances: Option<&'a [i32]>,
    /// Seconds; the "latest" aggregator keeps the measurement with the largest timestamp.
    pub timestamp: f64,
}

/// What one integration did with its points.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct IntegrateStats {
    /// Points that updated a cell.
    pub integrated: u64,
    /// Points skipped for non-finite or out-of-range values.
    pub invalid: u64,
    /// Points skipped because their cell already holds `MAX_CELL_COUNT` measurements.
    pub saturated: u64,
    /// Cells observed for the first time.
    pub new_cells: u64,
}

impl IntegrateStats {
    fn add(self, o: Self) -> Self {
        IntegrateStats {
            integrated: self.integrated + o.integrated,
            invalid: self.invalid + o.invalid,
            saturated: self.saturated + o.saturated,
            new_cells: self.new_cells + o.new_cells,
        }
    }
}

/// A rectangle of cells: `ix0 <= ix < ix0 + nx`, `iy0 <= iy < iy0 + ny`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub ix0: i64,
    pub iy0: i64,
    pub nx: usize,
    pub ny: usize,
}

/// Per-cell outputs of one aggregator, for a dense window (row-major `(ny, nx)`, row =
/// `iy - iy0`) or a list of cells. `probabilities` is `(cells, K)` or empty when not asked for.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CellLayers {
    pub probabilities: Vec<f32>,
    pub classes: Vec<u8>,
    pub uncertainty: Vec<f32>,
    pub counts: Vec<u32>,
    pub instances: Vec<i32>,
}

/// Observed cells with their outputs, sorted by (iy, ix).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SparseCells {
    pub ix: Vec<i64>,
    pub iy: Vec<i64>,
    pub layers: CellLayers,
}

/// The complete state of every observed cell, sorted by (iy, ix): what map files store.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RawCells {
    pub ix: Vec<i64>,
    pub iy: Vec<i64>,
    pub counts: Vec<u32>,
    /// (M, K) evidence sums, quanta of alpha (`2^-20`).
    pub evidence: Vec<u64>,
    /// (M, K) log-odds sums, quanta of `2^-24`.
    pub log_odds: Vec<i64>,
    /// (M, K) alpha of each cell's latest measurement.
    pub latest_alpha: Vec<f32>,
    /// (M,) timestamp of each cell's latest measurement, seconds.
    pub latest_timestamp: Vec<f64>,
    /// (M,) landmark id, 0 = none.
    pub instances: Vec<i32>,
}

/// The grid.
///
/// Tiles are copy-on-write, in two parts: a tile's records and its instance list each sit
/// behind their own reference. Cloning a grid clones two references per tile (O(tiles), no
/// cell is copied), and a part is copied only when one of the grids holding it changes it
/// ([`std::sync::Arc::make_mut`], once per changed part per tile per call). A clone
/// therefore costs memory in proportion to the tiles written after it, not to the whole
/// map, and renaming landmark ids copies only the instance lists that change, not the
/// records.
#[derive(Clone, Debug)]
pub struct PanopticGrid {
    params: GridParams,
    layout: Layout,
    tiles: Vec<Tile>,
    /// Sum of `Tile::len` over `tiles`, kept by every path that adds cells.
    num_cells: usize,
    tile_lookup: FxHashMap<(i64, i64), u32>,
    timestamps: Vec<f64>,
    timestamp_lookup: FxHashMap<u64, u32>,
}

fn timestamp_key(t: f64) -> u64 {
    // -0.0 and +0.0 are the same instant
    (t + 0.0).to_bits()
}

impl PanopticGrid {
    pub fn new(params: GridParams) -> Self {
        PanopticGrid {
            layout: Layout::new(params.num_classes),
            params,
            tiles: Vec::new(),
            num_cells: 0,
            tile_lookup: FxHashMap::default(),
            timestamps: Vec::new(),
            timestamp_lookup: FxHashMap::default(),
        }
    }

    pub fn params(&self) -> GridParams {
        self.params
    }

    /// Number of observed cells (a running count, O(1)).
    pub fn num_cells(&self) -> usize {
        self.num_cells
    }

    pub fn num_tiles(&self) -> usize {
        self.tiles.len()
    }

    /// Tiles whose records and instance list are both the same allocations in both grids,
    /// at the same index (copy-on-write tests).
    #[cfg(test)]
    pub(super) fn tiles_shared_with(&self, other: &PanopticGrid) -> usize {
        self.tiles
            .iter()
            .zip(&other.tiles)
            .filter(|(a, b)| a.shares(b) == (true, true))
            .count()
    }

    /// Tiles whose records are the same allocation in both grids, at the same index, their
    /// instance lists shared or not (copy-on-write tests).
    #[cfg(test)]
    pub(super) fn records_shared_with(&self, other: &PanopticGrid) -> usize {
        self.tiles
            .iter()
            .zip(&other.tiles)
            .filter(|(a, b)| a.shares(b).0)
            .count()
    }

    /// The cell count summed over the tiles, which the running count must equal (tests).
    #[cfg(test)]
    pub(super) fn num_cells_summed(&self) -> usize {
        self.tiles.iter().map(|t| t.len()).sum()
    }

    /// Distinct timestamps of the measurements integrated so far, in first-seen order.
    pub fn timestamps(&self) -> &[f64] {
        &self.timestamps
    }

    /// Bytes of everything the grid holds: tiles (slot indexes, record pages, instance lists),
    /// the tile hash map and the timestamp table. Hash maps count `capacity * (entry + 1)`,
    /// the control byte per bucket of the SwissTable layout.
    ///
    /// A tile's part (records or instance list) shared with another grid (a clone not yet
    /// written to, see [`PanopticGrid`]) is counted in full in every grid that holds it, so
    /// this is the memory the grid would own alone; the sum over grids that share parts
    /// exceeds what the process allocated.
    pub fn memory_bytes(&self) -> usize {
        let tiles: usize = self.tiles.iter().map(|t| t.heap_bytes(&self.layout)).sum();
        std::mem::size_of::<Self>()
            + tiles
            + self.tiles.capacity() * std::mem::size_of::<Tile>()
            + self.tile_lookup.capacity() * (std::mem::size_of::<((i64, i64), u32)>() + 1)
            + self.timestamps.capacity() * 8
            + self.timestamp_lookup.capacity() * (std::mem::size_of::<(u64, u32)>() + 1)
    }

    fn register_timestamp(&mut self, t: f64) -> Result<u32> {
        if !t.is_finite() {
            return Err(CoreError::invalid(
                "timestamp",
                format!("must be finite seconds, got {t}"),
            ));
        }
        let key = timestamp_key(t);
        if let Some(&i) = self.timestamp_lookup.get(&key) {
            return Ok(i);
        }
        let i = u32::try_from(self.timestamps.len())
            .map_err(|_| CoreError::invalid("timestamp", "more than 2^32 distinct timestamps"))?;
        self.timestamps.push(t + 0.0);
        self.timestamp_lookup.insert(key, i);
        Ok(i)
    }

    fn tile_index_or_insert(&mut self, tx: i64, ty: i64) -> usize {
        let cells = self.params.tile_size * self.params.tile_size;
        let next = self.tiles.len() as u32;
        let idx = *self.tile_lookup.entry((tx, ty)).or_insert(next);
        if idx == next {
            self.tiles.push(Tile::new(tx, ty, cells));
        }
        idx as usize
    }

    fn check_input(&self, input: &FrameInput<'_>) -> Result<usize> {
        let k = self.params.num_classes;
        if !input.points.len().is_multiple_of(3) {
            return Err(CoreError::shape(
                "points",
                "(N, 3)",
                format!("flat length {}", input.points.len()),
            ));
        }
        let n = input.points.len() / 3;
        if n >= INVALID as usize {
            return Err(CoreError::shape(
                "points",
                "(N, 3) with N < 2^32 - 1 per call",
                format!("N = {n}"),
            ));
        }
        for (name, arr) in [("alpha", input.alpha), ("log_odds", input.log_odds)] {
            if arr.len() != n * k {
                return Err(CoreError::shape(
                    name,
                    format!("({n}, {k})"),
                    format!("flat length {}", arr.len()),
                ));
            }
        }
        if let Some(inst) = input.instances {
            if inst.len() != n {
                return Err(CoreError::shape(
                    "instances",
                    format!("({n},)"),
                    format!("length {}", inst.len()),
                ));
            }
            if let Some(bad) = inst.iter().find(|&&v| v < 0) {
                return Err(CoreError::invalid(
                    "instances",
                    format!("landmark ids must be >= 0 (0 = none), got {bad}"),
                ));
            }
        }
        if !input.timestamp.is_finite() {
            return Err(CoreError::invalid(
                "timestamp",
                format!("must be finite seconds, got {}", input.timestamp),
            ));
        }
        let m = input.pose_world_lidar.to_homogeneous();
        if !m.iter().all(|v| v.is_finite()) {
            return Err(CoreError::invalid(
                "pose_world_lidar",
                "contains NaN or inf",
            ));
        }
        Ok(n)
    }

    /// Add one frame of augmented points to every aggregator.
    pub fn integrate(&mut self, input: &FrameInput<'_>) -> Result<IntegrateStats> {
        let n = self.check_input(input)?;
        if n == 0 {
            return Ok(IntegrateStats::default());
        }
        // (1) cells and runs of consecutive points in one tile
        let located = locate(&self.params, input, n);
        let invalid = located.invalid;

        // (2) runs grouped by tile (a counting sort, stable: input order within a tile)
        let (group_of, group_tiles, group_sizes) = group_runs(&located.runs);
        if group_tiles.is_empty() {
            return Ok(IntegrateStats {
                invalid,
                ..IntegrateStats::default()
            });
        }
        let mut offsets = Vec::with_capacity(group_sizes.len() + 1);
        offsets.push(0usize);
        for s in &group_sizes {
            offsets.push(offsets.last().copied().unwrap_or(0) + *s as usize);
        }
        let mut cursor = offsets[..group_sizes.len()].to_vec();
        let mut order = vec![(0u32, 0u32); located.runs.len()];
        for (run, &g) in located.runs.iter().zip(&group_of) {
            let c = &mut cursor[g as usize];
            order[*c] = (run.start, run.len);
            *c += 1;
        }

        let ts_index = self.register_timestamp(input.timestamp)?;
        // (tile index, group) of the frame's tiles, sorted by tile index: borrowing them costs
        // in proportion to the frame's tiles, not the map's
        let mut frame_tiles: Vec<(usize, usize)> = group_tiles
            .iter()
            .enumerate()
            .map(|(g, &(tx, ty))| (self.tile_index_or_insert(tx, ty), g))
            .collect();
        frame_tiles.sort_unstable();

        // (3) update the cells, one task per tile
        let layout = self.layout;
        let frame = Frame {
            input,
            locals: &located.locals,
            ts_index,
            timestamps: &self.timestamps,
        };
        let order = &order;
        let offsets = &offsets;
        let indices: Vec<usize> = frame_tiles.iter().map(|&(ti, _)| ti).collect();
        let mut work: Vec<(&mut Tile, &[PointRun])> = disjoint_mut(&mut self.tiles, &indices)
            .into_iter()
            .zip(&frame_tiles)
            .map(|(tile, &(_, g))| (tile, &order[offsets[g]..offsets[g + 1]]))
            .collect();
        // the tiles with the most points first: the pool's last tasks are then small ones
        work.sort_by_cached_key(|(_, runs)| {
            std::cmp::Reverse(runs.iter().map(|&(_, len)| u64::from(len)).sum::<u64>())
        });
        let (stats, added) = work
            .into_par_iter()
            .map_init(
                || TileScratch::new(layout.k),
                |scratch, (tile, runs)| {
                    // copy-on-write, once per tile and part (see integrate_tile)
                    let before = tile.len();
                    let stats = integrate_tile(tile, &layout, runs, &frame, scratch);
                    (stats, tile.len() - before)
                },
            )
            .reduce(
                || (IntegrateStats::default(), 0),
                |a, b| (a.0.add(b.0), a.1 + b.1),
            );
        self.num_cells += added;
        Ok(IntegrateStats { invalid, ..stats })
    }

    fn check_compatible(&self, other: &PanopticGrid) -> Result<()> {
        let (a, b) = (self.params, other.params);
        if a.resolution.to_bits() != b.resolution.to_bits()
            || a.tile_size != b.tile_size
            || a.num_classes != b.num_classes
        {
            return Err(CoreError::invalid(
                "other",
                format!(
                    "grids differ (resolution {} vs {} m, tile size {} vs {}, classes {} vs {})",
                    a.resolution,
                    b.resolution,
                    a.tile_size,
                    b.tile_size,
                    a.num_classes,
                    b.num_classes
                ),
            ));
        }
        Ok(())
    }

    /// Add every cell of `other` to this grid: sums and counts add, the latest measurement is
    /// the later one (same total order as integration), landmark ids of `other` are first
    /// renamed with `remap` (pairs `(old, new)`; ids not listed keep their value) and a cell
    /// keeps the smallest id. The result is the grid of the union of both frame sets.
    ///
    /// Fails without changing this grid when the grids are incompatible, `remap` is malformed
    /// or a merged cell would exceed `MAX_CELL_COUNT` measurements.
    pub fn merge_from(&mut self, other: &PanopticGrid, remap: &[(i32, i32)]) -> Result<()> {
        self.check_compatible(other)?;
        let remap = sorted_remap(remap)?;
        let layout = self.layout;
        // read-only pre-check, so that a failure leaves this grid unchanged
        let overflow = other.tiles.par_iter().find_map_any(|src| {
            let dst = &self.tiles[*self.tile_lookup.get(&(src.tx, src.ty))? as usize];
            src.cells().find_map(|(local, s)| {
                let d = dst.slot(local)?;
                let total = u64::from(layout.count(src.record(layout, s)))
                    + u64::from(layout.count(dst.record(layout, d)));
                (total > u64::from(MAX_CELL_COUNT)).then_some((src.tx, src.ty, local))
            })
        });
        if let Some((tx, ty, local)) = overflow {
            let t = self.params.tile_size as i64;
            return Err(CoreError::invalid(
                "other",
                format!(
                    "cell ({}, {}) would hold more than {MAX_CELL_COUNT} measurements",
                    tx * t + local as i64 % t,
                    ty * t + local as i64 / t
                ),
            ));
        }
        let ts_map: Vec<u32> = other
            .timestamps
            .iter()
            .map(|&t| self.register_timestamp(t))
            .collect::<Result<_>>()?;
        // (destination tile, source tile), sorted by destination
        let mut pairs: Vec<(usize, usize)> = other
            .tiles
            .iter()
            .enumerate()
            .map(|(si, src)| (self.tile_index_or_insert(src.tx, src.ty), si))
            .collect();
        pairs.sort_unstable();
        let indices: Vec<usize> = pairs.iter().map(|&(di, _)| di).collect();
        let timestamps = &self.timestamps;
        let ts_map = &ts_map;
        let remap = &remap;
        let work: Vec<(&mut Tile, &Tile)> = disjoint_mut(&mut self.tiles, &indices)
            .into_iter()
            .zip(&pairs)
            .map(|(dst, &(_, si))| (dst, &other.tiles[si]))
            .collect();
        let added: usize = work
            .into_par_iter()
            .map(|(dst, src)| {
                // copy-on-write, once per tile and part (see merge_tile)
                let before = dst.len();
                merge_tile(dst, src, &layout, ts_map, timestamps, remap);
                dst.len() - before
            })
            .sum();
        self.num_cells += added;
        Ok(())
    }

    /// Rename landmark ids in the instance layer with `remap` (pairs `(old, new)`; ids not
    /// listed keep their value), e.g. after the landmark table was consolidated. A cell keeps
    /// one id, so renaming several ids to one never needs a choice. Fails without changing
    /// the grid when `remap` is malformed.
    ///
    /// Only the instance lists of tiles that hold a renamed id are written, so on a clone
    /// (copy-on-write) this copies those lists, and neither the tiles' records nor the map.
    pub fn remap_instances(&mut self, remap: &[(i32, i32)]) -> Result<()> {
        let remap = sorted_remap(remap)?;
        if remap.is_empty() {
            return Ok(());
        }
        let remap = &remap;
        self.tiles.par_iter_mut().for_each(|tile| {
            // read first: a list whose ids all stay is neither written nor copied
            let changes = tile
                .instances()
                .iter()
                .any(|&(_, id)| remap_id(remap, id) != id);
            if changes {
                tile.instances_mut().rename(|id| remap_id(remap, id));
            }
        });
        Ok(())
    }

    /// Inclusive bounding box `(ix_min, iy_min, ix_max, iy_max)` of the observed cells.
    pub fn bounds(&self) -> Option<(i64, i64, i64, i64)> {
        let t = self.params.tile_size as i64;
        self.tiles
            .par_iter()
            .filter_map(|tile| {
                let mut b: Option<(i64, i64, i64, i64)> = None;
                for (local, _) in tile.cells() {
                    let ix = tile.tx * t + local as i64 % t;
                    let iy = tile.ty * t + local as i64 / t;
                    b = Some(match b {
                        None => (ix, iy, ix, iy),
                        Some((a, c, d, e)) => (a.min(ix), c.min(iy), d.max(ix), e.max(iy)),
                    });
                }
                b
            })
            .reduce_with(|a, b| (a.0.min(b.0), a.1.min(b.1), a.2.max(b.2), a.3.max(b.3)))
    }

    /// Dense layers of `method` over `window`. Unobserved cells: uniform probabilities 1/K,
    /// class `VOID_ID`, uncertainty 1, count 0, instance 0.
    pub fn dense(
        &self,
        method: Aggregator,
        window: Window,
        with_probabilities: bool,
    ) -> Result<CellLayers> {
        let k = self.params.num_classes;
        let cells = window
            .nx
            .checked_mul(window.ny)
            .filter(|&c| c <= MAX_WINDOW_CELLS)
            .ok_or_else(|| {
                CoreError::invalid(
                    "window",
                    format!(
                        "{} x {} cells exceed the export limit of {MAX_WINDOW_CELLS} cells",
                        window.nx, window.ny
                    ),
                )
            })?;
        // class u8 + uncertainty f32 + count u32 + instance i32 (+ K f32 probabilities)
        let bytes_per_cell = 13 + if with_probabilities { 4 * k } else { 0 };
        if cells.saturating_mul(bytes_per_cell) > MAX_WINDOW_BYTES {
            return Err(CoreError::invalid(
                "window",
                format!(
                    "{} x {} cells of {bytes_per_cell} bytes exceed the export limit of \
                     {MAX_WINDOW_BYTES} bytes",
                    window.nx, window.ny
                ),
            ));
        }
        let ends = (
            i64::try_from(window.nx)
                .ok()
                .and_then(|nx| window.ix0.checked_add(nx)),
            i64::try_from(window.ny)
                .ok()
                .and_then(|ny| window.iy0.checked_add(ny)),
        );
        if ends.0.is_none() || ends.1.is_none() {
            return Err(CoreError::invalid("window", "cell indices overflow int64"));
        }
        let mut out = CellLayers {
            probabilities: if with_probabilities {
                try_filled("window", 1.0 / k as f32, cells * k)?
            } else {
                Vec::new()
            },
            classes: try_filled("window", VOID_ID, cells)?,
            uncertainty: try_filled("window", 1.0, cells)?,
            counts: try_filled("window", 0, cells)?,
            instances: try_filled("window", 0, cells)?,
        };
        if cells == 0 {
            return Ok(out);
        }
        let nx = window.nx;
        let fill = |r: usize,
                    classes: &mut [u8],
                    unc: &mut [f32],
                    counts: &mut [u32],
                    inst: &mut [i32],
                    probs: Option<&mut [f32]>| {
            self.fill_row(method, window, r, classes, unc, counts, inst, probs);
        };
        if with_probabilities {
            out.probabilities
                .par_chunks_mut(nx * k)
                .zip(out.classes.par_chunks_mut(nx))
                .zip(out.uncertainty.par_chunks_mut(nx))
                .zip(out.counts.par_chunks_mut(nx))
                .zip(out.instances.par_chunks_mut(nx))
                .enumerate()
                .for_each(|(r, ((((p, c), u), n), i))| fill(r, c, u, n, i, Some(p)));
        } else {
            out.classes
                .par_chunks_mut(nx)
                .zip(out.uncertainty.par_chunks_mut(nx))
                .zip(out.counts.par_chunks_mut(nx))
                .zip(out.instances.par_chunks_mut(nx))
                .enumerate()
                .for_each(|(r, (((c, u), n), i))| fill(r, c, u, n, i, None));
        }
        Ok(out)
    }

    #[allow(clippy::too_many_arguments)]
    fn fill_row(
        &self,
        method: Aggregator,
        window: Window,
        r: usize,
        classes: &mut [u8],
        unc: &mut [f32],
        counts: &mut [u32],
        inst: &mut [i32],
        mut probs: Option<&mut [f32]>,
    ) {
        let k = self.params.num_classes;
        let t = self.params.tile_size as i64;
        let iy = window.iy0 + r as i64;
        let (ty, ly) = (iy.div_euclid(t), iy.rem_euclid(t));
        let mut scratch = vec![0.0f64; k];
        let mut pbuf = vec![0.0f32; k];
        let mut x = 0usize;
        while x < window.nx {
            let ix = window.ix0 + x as i64;
            let (tx, lx) = (ix.div_euclid(t), ix.rem_euclid(t));
            let span = ((t - lx) as usize).min(window.nx - x);
            if let Some(&ti) = self.tile_lookup.get(&(tx, ty)) {
                let tile = &self.tiles[ti as usize];
                for j in 0..span {
                    let local = (ly * t + lx) as usize + j;
                    let Some(slot) = tile.slot(local) else {
                        continue;
                    };
                    let rec = tile.record(self.layout, slot);
                    let col = x + j;
                    let (c, u) = cell_output(method, &self.layout, rec, &mut pbuf, &mut scratch);
                    classes[col] = c;
                    unc[col] = u;
                    counts[col] = self.layout.count(rec);
                    inst[col] = tile.instance(local);
                    if let Some(p) = probs.as_deref_mut() {
                        p[col * k..(col + 1) * k].copy_from_slice(&pbuf);
                    }
                }
            }
            x += span;
        }
    }

    /// (iy, ix, tile, slot) of every observed cell, sorted by (iy, ix).
    fn sorted_cells(&self) -> Vec<(i64, i64, u32, u32)> {
        let t = self.params.tile_size as i64;
        let mut cells: Vec<(i64, i64, u32, u32)> = self
            .tiles
            .par_iter()
            .enumerate()
            .flat_map_iter(|(ti, tile)| {
                tile.cells().map(move |(local, slot)| {
                    (
                        tile.ty * t + local as i64 / t,
                        tile.tx * t + local as i64 % t,
                        ti as u32,
                        slot as u32,
                    )
                })
            })
            .collect();
        cells.par_sort_unstable();
        cells
    }

    /// Outputs of `method` for every observed cell, sorted by (iy, ix).
    pub fn sparse(&self, method: Aggregator, with_probabilities: bool) -> SparseCells {
        let k = self.params.num_classes;
        let t = self.params.tile_size as i64;
        let order = self.sorted_cells();
        let m = order.len();
        let layout = &self.layout;
        let rows: Vec<(u8, f32, u32, i32, Vec<f32>)> = order
            .par_iter()
            .map_init(
                || vec![0.0f64; k],
                |scratch, &(iy, ix, ti, slot)| {
                    let tile = &self.tiles[ti as usize];
                    let rec = tile.record(layout, slot as usize);
                    let mut p = vec![0.0f32; k];
                    let (c, u) = cell_output(method, layout, rec, &mut p, scratch);
                    let local = (iy.rem_euclid(t) * t + ix.rem_euclid(t)) as usize;
                    (c, u, layout.count(rec), tile.instance(local), p)
                },
            )
            .collect();
        let mut out = SparseCells {
            ix: order.iter().map(|c| c.1).collect(),
            iy: order.iter().map(|c| c.0).collect(),
            layers: CellLayers {
                probabilities: Vec::with_capacity(if with_probabilities { m * k } else { 0 }),
                classes: Vec::with_capacity(m),
                uncertainty: Vec::with_capacity(m),
                counts: Vec::with_capacity(m),
                instances: Vec::with_capacity(m),
            },
        };
        for (c, u, n, i, p) in rows {
            out.layers.classes.push(c);
            out.layers.uncertainty.push(u);
            out.layers.counts.push(n);
            out.layers.instances.push(i);
            if with_probabilities {
                out.layers.probabilities.extend_from_slice(&p);
            }
        }
        out
    }

    /// The full state of every observed cell, sorted by (iy, ix).
    pub fn raw(&self) -> RawCells {
        let k = self.params.num_classes;
        let t = self.params.tile_size as i64;
        let layout = &self.layout;
        let order = self.sorted_cells();
        let m = order.len();
        let mut raw = RawCells {
            ix: Vec::with_capacity(m),
            iy: Vec::with_capacity(m),
            counts: Vec::with_capacity(m),
            evidence: Vec::with_capacity(m * k),
            log_odds: Vec::with_capacity(m * k),
            latest_alpha: Vec::with_capacity(m * k),
            latest_timestamp: Vec::with_capacity(m),
            instances: Vec::with_capacity(m),
        };
        for &(iy, ix, ti, slot) in &order {
            let tile = &self.tiles[ti as usize];
            let rec = tile.record(layout, slot as usize);
            raw.ix.push(ix);
            raw.iy.push(iy);
            raw.counts.push(layout.count(rec));
            for c in 0..k {
                raw.evidence.push(layout.evidence(rec, c));
                raw.log_odds.push(layout.log_odds(rec, c));
                raw.latest_alpha.push(layout.latest_alpha(rec, c));
            }
            raw.latest_timestamp
                .push(self.timestamps[layout.latest_index(rec) as usize]);
            let local = (iy.rem_euclid(t) * t + ix.rem_euclid(t)) as usize;
            raw.instances.push(tile.instance(local));
        }
        raw
    }

    /// Rebuild a grid from [`RawCells`] (e.g. read from a map file), checking every value:
    /// shapes, counts in `1..=MAX_CELL_COUNT`, sums within what `count` measurements can
    /// produce, finite latest values, ids >= 0, no cell twice.
    pub fn from_raw(params: GridParams, raw: &RawCells) -> Result<Self> {
        let k = params.num_classes;
        let m = raw.ix.len();
        let per_cell = [
            ("iy", raw.iy.len()),
            ("counts", raw.counts.len()),
            ("latest_timestamp", raw.latest_timestamp.len()),
            ("instances", raw.instances.len()),
        ];
        for (name, len) in per_cell {
            if len != m {
                return Err(CoreError::shape(
                    name,
                    format!("({m},)"),
                    format!("length {len}"),
                ));
            }
        }
        let per_class = [
            ("evidence", raw.evidence.len()),
            ("log_odds", raw.log_odds.len()),
            ("latest_alpha", raw.latest_alpha.len()),
        ];
        for (name, len) in per_class {
            if len != m * k {
                return Err(CoreError::shape(
                    name,
                    format!("({m}, {k})"),
                    format!("flat length {len}"),
                ));
            }
        }
        let max_lo = quantize_log_odds(LOG_ODDS_MAX).unsigned_abs();
        let unit = quantize_evidence(1.0);
        let max_ev = quantize_evidence(ALPHA_MAX);
        for i in 0..m {
            let n = raw.counts[i];
            if n == 0 || n > MAX_CELL_COUNT {
                return Err(CoreError::invalid(
                    "counts",
                    format!("cell {i}: count must be 1..={MAX_CELL_COUNT}, got {n}"),
                ));
            }
            let n = u64::from(n);
            for c in 0..k {
                let ev = raw.evidence[i * k + c];
                if ev < n * unit || ev > n * max_ev {
                    return Err(CoreError::invalid(
                        "evidence",
                        format!("cell {i}: sum {ev} is impossible for {n} measurements"),
                    ));
                }
                if raw.log_odds[i * k + c].unsigned_abs() > n * max_lo {
                    return Err(CoreError::invalid(
                        "log_odds",
                        format!("cell {i}: sum exceeds what {n} measurements can give"),
                    ));
                }
                let a = raw.latest_alpha[i * k + c];
                if !(a.is_finite() && (1.0..=ALPHA_MAX).contains(&a)) {
                    return Err(CoreError::invalid(
                        "latest_alpha",
                        format!("cell {i}: alpha must be in [1, {ALPHA_MAX}], got {a}"),
                    ));
                }
            }
            if raw.instances[i] < 0 {
                return Err(CoreError::invalid(
                    "instances",
                    format!("cell {i}: landmark id must be >= 0"),
                ));
            }
        }
        let mut grid = PanopticGrid::new(params);
        let t = params.tile_size as i64;
        let layout = grid.layout;
        for i in 0..m {
            let ts = grid.register_timestamp(raw.latest_timestamp[i])?;
            let (ix, iy) = (raw.ix[i], raw.iy[i]);
            let ti = grid.tile_index_or_insert(ix.div_euclid(t), iy.div_euclid(t));
            let local = (iy.rem_euclid(t) * t + ix.rem_euclid(t)) as usize;
            // the grid is new, so no tile is shared and this never copies
            let tile = &mut grid.tiles[ti];
            let records = tile.records_mut();
            let (slot, new) = records.slot_or_insert(layout, local);
            if !new {
                return Err(CoreError::invalid(
                    "ix",
                    format!("cell ({ix}, {iy}) appears twice"),
                ));
            }
            grid.num_cells += 1;
            let rec = records.record_mut(layout, slot);
            for c in 0..k {
                layout.add_evidence(rec, c, raw.evidence[i * k + c]);
                layout.add_log_odds(rec, c, raw.log_odds[i * k + c]);
                layout.set_latest_alpha(rec, c, raw.latest_alpha[i * k + c]);
            }
            layout.set_meta(rec, raw.counts[i], ts);
            if raw.instances[i] > 0 {
                tile.instances_mut().add(local, raw.instances[i]);
            }
        }
        Ok(grid)
    }
}

/// A run of a tile's points: (first point, number of points).
type PointRun = (u32, u32);

/// Mutable references to `items[i]` for the strictly increasing indices `indices` (all in
/// range), in `O(indices.len())`: the slice iterator skips ahead in constant time.
fn disjoint_mut<'a, T>(items: &'a mut [T], indices: &[usize]) -> Vec<&'a mut T> {
    let mut out = Vec::with_capacity(indices.len());
    let mut rest = items.iter_mut();
    let mut next = 0usize;
    for &i in indices {
        // strictly increasing, so i >= next; an index out of range ends the list
        let Some(item) = i.checked_sub(next).and_then(|skip| rest.nth(skip)) else {
            break;
        };
        out.push(item);
        next = i + 1;
    }
    // the callers pass distinct tiles, sorted: every index found
    debug_assert_eq!(out.len(), indices.len());
    out
}

/// `remap` sorted by old id, checked: every old id once, all ids > 0.
fn sorted_remap(remap: &[(i32, i32)]) -> Result<Vec<(i32, i32)>> {
    let mut remap = remap.to_vec();
    remap.sort_unstable();
    for w in remap.windows(2) {
        if w[0].0 == w[1].0 {
            return Err(CoreError::invalid(
                "remap",
                format!("landmark id {} is renamed twice", w[0].0),
            ));
        }
    }
    if let Some(bad) = remap.iter().find(|(a, b)| *a <= 0 || *b <= 0) {
        return Err(CoreError::invalid(
            "remap",
            format!("landmark ids must be > 0, got {bad:?}"),
        ));
    }
    Ok(remap)
}

fn remap_id(remap: &[(i32, i32)], id: i32) -> i32 {
    match remap.binary_search_by_key(&id, |e| e.0) {
        Ok(i) => remap[i].1,
        Err(_) => id,
    }
}

/// Add the cells of `src` (another grid's tile at the same place) into `dst`: its records
/// are opened for writing (copied if shared) once, its instance list only when `src` has
/// landmark ids.
fn merge_tile(
    dst: &mut Tile,
    src: &Tile,
    layout: &Layout,
    ts_map: &[u32],
    timestamps: &[f64],
    remap: &[(i32, i32)],
) {
    let k = layout.k;
    let mut a_src = vec![0.0f32; k];
    let mut a_dst = vec![0.0f32; k];
    let records = dst.records_mut();
    for (local, s) in src.cells() {
        let srec = src.record(layout, s);
        let src_ts_index = ts_map[layout.latest_index(srec) as usize];
        let (d, new) = records.slot_or_insert(layout, local);
        let drec = records.record_mut(layout, d);
        if new {
            drec.copy_from_slice(srec);
            layout.set_meta(drec, layout.count(srec), src_ts_index);
            continue;
        }
        for c in 0..k {
            layout.add_evidence(drec, c, layout.evidence(srec, c));
            layout.add_log_odds(drec, c, layout.log_odds(srec, c));
            a_src[c] = layout.latest_alpha(srec, c);
            a_dst[c] = layout.latest_alpha(drec, c);
        }
        let count = layout.count(drec) + layout.count(srec);
        let dst_ts_index = layout.latest_index(drec);
        let take_src = replaces(
            timestamps[src_ts_index as usize],
            &a_src,
            layout.latest_strength(srec),
            timestamps[dst_ts_index as usize],
            &a_dst,
            layout.latest_strength(drec),
        );
        if take_src {
            for (c, &v) in a_src.iter().enumerate() {
                layout.set_latest_alpha(drec, c, v);
            }
            layout.set_meta(drec, count, src_ts_index);
        } else {
            layout.set_meta(drec, count, dst_ts_index);
        }
    }
    if !src.instances().is_empty() {
        let instances = dst.instances_mut();
        for &(local, id) in src.instances() {
            instances.add(local as usize, remap_id(remap, id));
        }
    }
}

/// Runs grouped by tile: the group of every run (groups numbered in order of first
/// appearance), each group's tile and its number of runs.
type RunGroups = (Vec<u32>, Vec<(i64, i64)>, Vec<u32>);

/// [`RunGroups`] of a frame's runs. A frame's tiles lie in a small box around the vehicle,
/// so a table over that box replaces the hash lookups (one per run: unordered points make
/// about one run per point) unless the box is large next to the number of runs.
pub(super) fn group_runs(runs: &[Run]) -> RunGroups {
    let (mut x0, mut x1, mut y0, mut y1) = (i64::MAX, i64::MIN, i64::MAX, i64::MIN);
    for r in runs {
        x0 = x0.min(r.tx);
        x1 = x1.max(r.tx);
        y0 = y0.min(r.ty);
        y1 = y1.max(r.ty);
    }
    let width = i128::from(x1) - i128::from(x0) + 1;
    let boxed = width * (i128::from(y1) - i128::from(y0) + 1);
    let table_limit = (4 * runs.len()).max(1 << 12) as i128;
    if !runs.is_empty() && boxed <= table_limit {
        group_runs_in_box(runs, (x0, y0), width as usize, boxed as usize)
    } else {
        group_runs_hashed(runs)
    }
}

/// [`group_runs`] with a table over the box of `cells` tiles, `width` wide, from `origin`
/// (every run's tile must lie in it).
pub(super) fn group_runs_in_box(
    runs: &[Run],
    origin: (i64, i64),
    width: usize,
    cells: usize,
) -> RunGroups {
    let mut group_of = Vec::with_capacity(runs.len());
    let mut group_tiles: Vec<(i64, i64)> = Vec::new();
    let mut group_sizes: Vec<u32> = Vec::new();
    let mut table = vec![u32::MAX; cells];
    for r in runs {
        // inside the box: 0 <= r.tx - x0 < width and 0 <= r.ty - y0
        let cell = (r.ty - origin.1) as usize * width + (r.tx - origin.0) as usize;
        let slot = &mut table[cell];
        if *slot == u32::MAX {
            *slot = group_tiles.len() as u32;
            group_tiles.push((r.tx, r.ty));
            group_sizes.push(0);
        }
        group_of.push(*slot);
        group_sizes[*slot as usize] += 1;
    }
    (group_of, group_tiles, group_sizes)
}

/// [`group_runs`] with a hash map of the tiles (any spread).
pub(super) fn group_runs_hashed(runs: &[Run]) -> RunGroups {
    let mut group_of = Vec::with_capacity(runs.len());
    let mut group_tiles: Vec<(i64, i64)> = Vec::new();
    let mut group_sizes: Vec<u32> = Vec::new();
    let mut group_lookup: FxHashMap<(i64, i64), u32> = FxHashMap::default();
    let mut last: Option<((i64, i64), u32)> = None;
    for run in runs {
        let tk = (run.tx, run.ty);
        let g = match last {
            Some((lk, lg)) if lk == tk => lg,
            _ => {
                let next = group_tiles.len() as u32;
                let g = *group_lookup.entry(tk).or_insert(next);
                if g == next {
                    group_tiles.push(tk);
                    group_sizes.push(0);
                }
                last = Some((tk, g));
                g
            }
        };
        group_of.push(g);
        group_sizes[g as usize] += 1;
    }
    (group_of, group_tiles, group_sizes)
}
