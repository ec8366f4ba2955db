//! Uncertainty-aware panoptic BEV grid (SPEC 3): sparse tiles, three aggregators in one pass.
//!
//! - [`PanopticGrid`]: tiles of `T x T` cells in a hash map keyed by tile coordinates; only
//!   observed cells own a record (see [`record`] for the layout), so memory grows with the
//!   observed area.
//! - Aggregators ([`Aggregator`]): evidential (sums of alpha and count), log-odds-softmax (sums
//!   of `log(q / (1 - q))`), latest (alpha and timestamp of the latest measurement); all
//!   three are updated by every point, so one pass builds all of them.
//! - Sums are fixed-point integers ([`quantize`]), so merging grids of disjoint frame sets
//!   gives exactly the grid of all frames.

pub mod aggregate;
pub mod fastmath;
mod hash;
mod integrate;
mod panoptic;
pub mod quantize;
pub mod record;
mod tile;

pub use aggregate::{normalized_entropy, Aggregator};
pub use panoptic::{
    CellLayers, FrameInput, GridParams, IntegrateStats, PanopticGrid, RawCells, SparseCells,
    Window, MAX_CLASSES, MAX_TILE_SIZE, MAX_WINDOW_CELLS, VOID_ID,
};
pub use tile::PAGE_RECORDS;

#[cfg(test)]
mod tests;
