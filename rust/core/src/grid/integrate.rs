//! The hot loop of map building: locating a frame's points and updating the tiles' records.
//!
//! [`super::PanopticGrid::integrate`] runs three steps:
//!
//! 1. [`locate`], in parallel over chunks of the input, in blocks of [`LOCATE_BLOCK`] points:
//!    a vectorized pass (AVX2 / AVX-512 builds chosen at run time) computes each point's
//!    validity and cell, a scalar pass its tile, local cell or "invalid", and the runs:
//!    consecutive valid points in one tile form a [`Run`]. A LiDAR scan delivers points ring
//!    by ring, so a frame has a few thousand runs for 130,000 points (unordered points: about
//!    one per point).
//! 2. Grouping (in the grid): runs, not points, are grouped by tile, through a table over the
//!    frame's box of tiles (a hash map when that box is large).
//! 3. [`integrate_tile`], in parallel over tiles (each tile owned by one task, no locks): the
//!    tile's points in input order, in batches of [`BATCH`]. While one batch updates its
//!    records, the next batch's records and input rows are found (records created) and
//!    prefetched and its contributions (evidence and log-odds quanta) computed in vectorized
//!    loops, so the cache misses overlap with work.
//!
//! Input arrays are read in runs of consecutive points (no gather by a permutation), and
//! every point updates its record once; the order of updates within a cell is the input
//! order, as the fixed-point sums and the total order of "latest" make the result
//! independent of it anyway.

use super::fastmath::{floor_to_i64, floor_to_i64_small, SMALL_FLOOR_LIMIT};
use super::panoptic::{FrameInput, GridParams, IntegrateStats};
use super::quantize::{quantize_batch, MAX_CELL_COUNT};
use super::record::{replaces, Fixed, Layout, RecordShape};
use super::tile::{InstancesMut, Records, Tile};
use rayon::prelude::*;

/// Marks a point that updates no cell (non-finite or out-of-range values).
pub(super) const INVALID: u32 = u32::MAX;
/// Points per task of [`locate`]; smaller frames are located on the calling thread.
const CHUNK: usize = 8192;
/// Points per batch of the tile update (their records are prefetched together).
pub(super) const BATCH: usize = 64;

/// Evaluate `$body` with `$shape` bound to the compile-time [`Fixed`] shape of `$layout` for
/// K <= 8 (unrolled, bounds-check-free loops), else to the run-time [`Layout`].
macro_rules! with_shape {
    ($layout:expr, $shape:ident => $body:expr) => {{
        let layout: Layout = $layout;
        macro_rules! arm {
            ($k:literal, $w:literal) => {
                match Fixed::<$k, $w>::of(layout) {
                    Some($shape) => $body,
                    None => {
                        let $shape = layout;
                        $body
                    }
                }
            };
        }
        match layout.k {
            1 => arm!(1, 4),
            2 => arm!(2, 6),
            3 => arm!(3, 9),
            4 => arm!(4, 11),
            5 => arm!(5, 14),
            6 => arm!(6, 16),
            7 => arm!(7, 19),
            8 => arm!(8, 21),
            _ => {
                let $shape = layout;
                $body
            }
        }
    }};
}

/// Consecutive valid points `start .. start + len` of a frame, all in tile `(tx, ty)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Run {
    pub tx: i64,
    pub ty: i64,
    pub start: u32,
    pub len: u32,
}

/// Where a frame's points fall: the cell of each point inside its tile (`ly * T + lx`, or
/// [`INVALID`]), the runs in input order, and the number of invalid points.
pub(super) struct Located {
    pub locals: Vec<u32>,
    pub runs: Vec<Run>,
    pub invalid: u64,
}

/// Floor division of cell indices by the tile edge (a shift for powers of two).
#[derive(Clone, Copy)]
struct TileDiv {
    t: i64,
    shift: Option<u32>,
}

impl TileDiv {
    fn new(tile_size: usize) -> Self {
        let t = tile_size as i64;
        TileDiv {
            t,
            shift: tile_size
                .is_power_of_two()
                .then(|| tile_size.trailing_zeros()),
        }
    }

    /// (tile, offset in the tile) of a cell index.
    #[inline(always)]
    fn split(&self, i: i64) -> (i64, i64) {
        match self.shift {
            Some(s) => (i >> s, i & (self.t - 1)),
            None => (i.div_euclid(self.t), i.rem_euclid(self.t)),
        }
    }
}

/// LiDAR -> world x, y and the cell of a point.
#[derive(Clone, Copy)]
struct Locator {
    rows: [[f64; 4]; 2],
    res: f64,
    div: TileDiv,
}

impl Locator {
    /// The locator of a frame with pose `pose_world_lidar` in a grid of `params`.
    fn new(params: &GridParams, pose_world_lidar: &nalgebra::IsometryMatrix3<f64>) -> Self {
        let m = pose_world_lidar.to_homogeneous();
        Locator {
            rows: [
                [m[(0, 0)], m[(0, 1)], m[(0, 2)], m[(0, 3)]],
                [m[(1, 0)], m[(1, 1)], m[(1, 2)], m[(1, 3)]],
            ],
            res: params.resolution,
            div: TileDiv::new(params.tile_size),
        }
    }

    /// (tx, ty, local) of a point, or None for non-finite / out-of-range values.
    #[inline(always)]
    fn cell(&self, p: &[f32], alpha: &[f32], log_odds: &[f32]) -> Option<(i64, i64, u32)> {
        // non-short-circuit tests: one branch per point instead of one per value
        let ok = p.iter().fold(true, |acc, v| acc & v.is_finite())
            & alpha
                .iter()
                .fold(true, |acc, &v| acc & (1.0..=f32::MAX).contains(&v))
            & log_odds.iter().fold(true, |acc, v| acc & v.is_finite());
        if !ok {
            return None;
        }
        let [r0, r1] = &self.rows;
        let (px, py, pz) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let x = ((r0[0] * px + r0[1] * py) + r0[2] * pz) + r0[3];
        let y = ((r1[0] * px + r1[1] * py) + r1[2] * pz) + r1[3];
        let ix = floor_to_i64(x / self.res)?;
        let iy = floor_to_i64(y / self.res)?;
        let (tx, lx) = self.div.split(ix);
        let (ty, ly) = self.div.split(iy);
        Some((tx, ty, (ly * self.div.t + lx) as u32))
    }

    /// Pass 1 of locating a block of at most [`LOCATE_BLOCK`] points: validity and cell
    /// coordinates, in a loop without branches that the compiler vectorizes. The cells equal
    /// those of [`Locator::cell`]: the same products and divisions, and `floor` computed
    /// exactly with float adds for `|x / res| < 2^51`; larger values are marked for
    /// [`Locator::cell`] itself.
    #[inline(always)]
    fn block<S: RecordShape>(
        &self,
        shape: S,
        points: &[f32],
        alpha: &[f32],
        log_odds: &[f32],
        out: &mut BlockCells,
    ) {
        let k = shape.k();
        let [r0, r1] = &self.rows;
        let res = self.res;
        let finite = |v: f32| (v.to_bits() & 0x7FFF_FFFF) < 0x7F80_0000;
        for ((((p, a), q), (ix, iy)), state) in points
            .chunks_exact(3)
            .zip(alpha.chunks_exact(k))
            .zip(log_odds.chunks_exact(k))
            .zip(out.ix.iter_mut().zip(out.iy.iter_mut()))
            .zip(out.state.iter_mut())
        {
            let mut ok = finite(p[0]) & finite(p[1]) & finite(p[2]);
            for c in 0..k {
                ok &= (a[c] >= 1.0) & (a[c] <= f32::MAX) & finite(q[c]);
            }
            let (px, py, pz) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let x = ((r0[0] * px + r0[1] * py) + r0[2] * pz) + r0[3];
            let y = ((r1[0] * px + r1[1] * py) + r1[2] * pz) + r1[3];
            let (qx, qy) = (x / res, y / res);
            let small = (qx.abs() < SMALL_FLOOR_LIMIT) & (qy.abs() < SMALL_FLOOR_LIMIT);
            *ix = floor_to_i64_small(qx);
            *iy = floor_to_i64_small(qy);
            // 0: invalid, 1: cell in ix / iy, 2: valid but far out (the exact scalar path)
            *state = u8::from(ok) << u8::from(!small);
        }
    }

    /// Locate points `first .. first + out.len()`: their cells into `out`, their runs into
    /// `runs`; returns the number of invalid points.
    #[inline(always)]
    fn chunk<S: RecordShape>(
        &self,
        shape: S,
        input: &FrameInput<'_>,
        first: usize,
        out: &mut [u32],
        runs: &mut Vec<Run>,
    ) -> u64 {
        let k = shape.k();
        let mut invalid = 0u64;
        let mut open = false;
        let mut cells = BlockCells::new();
        for (b, out) in out.chunks_mut(LOCATE_BLOCK).enumerate() {
            let start = first + b * LOCATE_BLOCK;
            let end = start + out.len();
            let points = &input.points[3 * start..3 * end];
            let alpha = &input.alpha[k * start..k * end];
            let log_odds = &input.log_odds[k * start..k * end];
            self.block(shape, points, alpha, log_odds, &mut cells);
            for (j, o) in out.iter_mut().enumerate() {
                let cell = match cells.state[j] {
                    1 => {
                        let (tx, lx) = self.div.split(cells.ix[j]);
                        let (ty, ly) = self.div.split(cells.iy[j]);
                        Some((tx, ty, (ly * self.div.t + lx) as u32))
                    }
                    0 => None,
                    _ => self.cell(
                        &points[3 * j..3 * j + 3],
                        &alpha[k * j..k * (j + 1)],
                        &log_odds[k * j..k * (j + 1)],
                    ),
                };
                let Some((tx, ty, local)) = cell else {
                    *o = INVALID;
                    invalid += 1;
                    open = false;
                    continue;
                };
                *o = local;
                match runs.last_mut() {
                    Some(r) if open && r.tx == tx && r.ty == ty => r.len += 1,
                    _ => {
                        runs.push(Run {
                            tx,
                            ty,
                            start: (start + j) as u32,
                            len: 1,
                        });
                        open = true;
                    }
                }
            }
        }
        invalid
    }
}

/// Points per block of [`Locator::block`].
const LOCATE_BLOCK: usize = 256;
/// Pass 1's results for one block: cell coordinates and a state per point.
struct BlockCells {
    ix: [i64; LOCATE_BLOCK],
    iy: [i64; LOCATE_BLOCK],
    state: [u8; LOCATE_BLOCK],
}

impl BlockCells {
    fn new() -> Self {
        BlockCells {
            ix: [0; LOCATE_BLOCK],
            iy: [0; LOCATE_BLOCK],
            state: [0; LOCATE_BLOCK],
        }
    }
}

/// [`Locator::chunk`] for the widest vector unit of this CPU.
fn locate_chunk<S: RecordShape>(
    loc: &Locator,
    shape: S,
    input: &FrameInput<'_>,
    first: usize,
    out: &mut [u32],
    runs: &mut Vec<Run>,
) -> u64 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F (checked above)
            return unsafe { locate_chunk_avx512(loc, shape, input, first, out, runs) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked above)
            return unsafe { locate_chunk_avx2(loc, shape, input, first, out, runs) };
        }
    }
    loc.chunk(shape, input, first, out, runs)
}

/// [`Locator::chunk`] compiled with a target feature (the body is the same; the compiler
/// vectorizes the block pass for the wider unit).
macro_rules! locate_chunk_with_feature {
    ($name:ident, $feature:literal, $doc:literal) => {
        #[doc = $doc]
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $feature)]
        unsafe fn $name<S: RecordShape>(
            loc: &Locator,
            shape: S,
            input: &FrameInput<'_>,
            first: usize,
            out: &mut [u32],
            runs: &mut Vec<Run>,
        ) -> u64 {
            loc.chunk(shape, input, first, out, runs)
        }
    };
}

locate_chunk_with_feature!(
    locate_chunk_avx512,
    "avx512f",
    "[`Locator::chunk`] for AVX-512 (8 float64 per instruction)."
);
locate_chunk_with_feature!(
    locate_chunk_avx2,
    "avx2",
    "[`Locator::chunk`] for AVX2 (4 float64 per instruction instead of 2)."
);

/// Step 1: the cells and runs of a frame's `n` points (`n < 2^32 - 1`, checked by the grid).
pub(super) fn locate(params: &GridParams, input: &FrameInput<'_>, n: usize) -> Located {
    let loc = Locator::new(params, &input.pose_world_lidar);
    let layout = Layout::new(params.num_classes);
    let mut locals = vec![INVALID; n];
    if n <= CHUNK {
        let mut runs = Vec::new();
        let invalid = with_shape!(layout, shape => locate_chunk(&loc, shape, input, 0, &mut locals, &mut runs));
        return Located {
            locals,
            runs,
            invalid,
        };
    }
    let parts: Vec<(Vec<Run>, u64)> = locals
        .par_chunks_mut(CHUNK)
        .enumerate()
        .map(|(c, out)| {
            let mut runs = Vec::new();
            let invalid =
                with_shape!(layout, shape => locate_chunk(&loc, shape, input, c * CHUNK, out, &mut runs));
            (runs, invalid)
        })
        .collect();
    let mut runs: Vec<Run> = Vec::with_capacity(parts.iter().map(|p| p.0.len()).sum());
    let mut invalid = 0;
    for (part, bad) in parts {
        invalid += bad;
        let mut rest = &part[..];
        // a run cut by a chunk boundary continues (runs within a part never do)
        if let (Some(last), Some(r)) = (runs.last_mut(), part.first()) {
            if last.tx == r.tx && last.ty == r.ty && last.start + last.len == r.start {
                last.len += r.len;
                rest = &part[1..];
            }
        }
        runs.extend_from_slice(rest);
    }
    Located {
        locals,
        runs,
        invalid,
    }
}

/// The tile's points: the runs `(start, len)` flattened, in order.
struct TilePoints<'a> {
    runs: std::slice::Iter<'a, (u32, u32)>,
    next: u32,
    end: u32,
}

impl<'a> TilePoints<'a> {
    fn new(runs: &'a [(u32, u32)]) -> Self {
        TilePoints {
            runs: runs.iter(),
            next: 0,
            end: 0,
        }
    }

    /// Fill `idx` with the next points and prefetch their cells in `locals`; returns how
    /// many (0 at the end).
    #[inline]
    fn fill(&mut self, idx: &mut [u32; BATCH], locals: &[u32]) -> usize {
        let mut len = 0;
        while len < BATCH {
            if self.next == self.end {
                match self.runs.next() {
                    Some(&(s, l)) => {
                        self.next = s;
                        self.end = s + l;
                    }
                    None => break,
                }
                continue;
            }
            let take = ((self.end - self.next) as usize).min(BATCH - len);
            // points out of order make runs of one: their cells are then scattered over
            // `locals`, which `resolve` reads next
            if let Some(cells) = locals.get(self.next as usize..self.next as usize + take) {
                prefetch(cells);
            }
            for (d, i) in idx[len..len + take].iter_mut().zip(self.next..) {
                *d = i;
            }
            len += take;
            self.next += take as u32;
        }
        len
    }
}

/// Ask the CPU to start loading every cache line of `rec` (no effect on results).
#[inline(always)]
fn prefetch<T>(rec: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let first = rec.as_ptr().cast::<i8>();
        let bytes = std::mem::size_of_val(rec);
        // one address per 64-byte line from the first byte, and the last byte (a record
        // that does not start on a line boundary reaches one line further)
        let mut offset = 0;
        while offset < bytes {
            // SAFETY: SSE is part of the x86_64 baseline, and a prefetch never faults or
            // changes memory; offset < bytes, so the pointer points into `rec`.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(first.wrapping_add(offset)) };
            offset += 64;
        }
        if bytes > 0 {
            // SAFETY: as above; bytes - 1 is the last byte of `rec`.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(first.wrapping_add(bytes - 1)) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        std::hint::black_box(rec.first());
    }
}

/// One batch of a tile's points: input rows, record slots, and the points' contributions
/// (clamped alpha, evidence and log-odds quanta), `(len, K)` row-major.
struct Batch {
    idx: [u32; BATCH],
    slots: [u32; BATCH],
    len: usize,
    alpha: Vec<f32>,
    log_odds_in: Vec<f32>,
    clamped: Vec<f32>,
    evidence: Vec<u64>,
    log_odds: Vec<i64>,
}

impl Batch {
    fn new(k: usize) -> Self {
        Batch {
            idx: [0; BATCH],
            slots: [0; BATCH],
            len: 0,
            alpha: vec![0.0; BATCH * k],
            log_odds_in: vec![0.0; BATCH * k],
            clamped: vec![0.0; BATCH * k],
            evidence: vec![0; BATCH * k],
            log_odds: vec![0; BATCH * k],
        }
    }
}

/// The frame-wide values every tile task reads.
pub(super) struct Frame<'a, 'b> {
    pub input: &'a FrameInput<'b>,
    pub locals: &'a [u32],
    pub ts_index: u32,
    pub timestamps: &'a [f64],
}

/// Step 3 for one tile: [`integrate_tile_with`] with the record shape fixed at compile time
/// for K <= 8.
pub(super) fn integrate_tile(
    tile: &mut Tile,
    layout: &Layout,
    runs: &[(u32, u32)],
    frame: &Frame<'_, '_>,
    scratch: &mut TileScratch,
) -> IntegrateStats {
    with_shape!(*layout, shape => integrate_tile_with(tile, shape, runs, frame, scratch))
}

/// Find (or create) the record of point `j` of `batch` and prefetch it.
#[inline(always)]
fn resolve<S: RecordShape>(
    tile: &mut Records,
    shape: S,
    batch: &mut Batch,
    j: usize,
    frame: &Frame<'_, '_>,
    stats: &mut IntegrateStats,
) {
    let i = batch.idx[j] as usize;
    let local = frame.locals[i] as usize;
    let (slot, new) = tile.slot_or_insert(shape, local);
    stats.new_cells += u64::from(new);
    prefetch(tile.record(shape, slot));
    // the input rows that `contributions` gathers next: the frame's input has left the
    // cache since locating read it
    let k = shape.k();
    if let (Some(a), Some(q)) = (
        frame.input.alpha.get(k * i..k * (i + 1)),
        frame.input.log_odds.get(k * i..k * (i + 1)),
    ) {
        prefetch(a);
        prefetch(q);
    }
    batch.slots[j] = slot as u32;
}

/// The contributions of `batch`'s points: their input rows gathered, then quantized.
#[inline(always)]
fn contributions(batch: &mut Batch, k: usize, frame: &Frame<'_, '_>) {
    let rows = batch.len * k;
    let (input_alpha, input_log_odds) = (frame.input.alpha, frame.input.log_odds);
    for ((a, q), &i) in batch.alpha[..rows]
        .chunks_exact_mut(k)
        .zip(batch.log_odds_in[..rows].chunks_exact_mut(k))
        .zip(&batch.idx[..batch.len])
    {
        let i = i as usize;
        a.copy_from_slice(&input_alpha[k * i..k * (i + 1)]);
        q.copy_from_slice(&input_log_odds[k * i..k * (i + 1)]);
    }
    quantize_batch(
        &batch.alpha[..rows],
        &batch.log_odds_in[..rows],
        &mut batch.clamped[..rows],
        &mut batch.evidence[..rows],
        &mut batch.log_odds[..rows],
    );
}

/// Point `j` of `batch` updates its record.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn update<S: RecordShape>(
    tile: &mut Records,
    instances: &mut InstancesMut<'_>,
    shape: S,
    batch: &Batch,
    j: usize,
    frame: &Frame<'_, '_>,
    old_alpha: &mut [f32],
    stats: &mut IntegrateStats,
) {
    let k = shape.k();
    let w = shape.words();
    let ts = frame.timestamps[frame.ts_index as usize];
    let a = &batch.clamped[j * k..(j + 1) * k];
    let ev = &batch.evidence[j * k..(j + 1) * k];
    let lo = &batch.log_odds[j * k..(j + 1) * k];
    let rec = &mut tile.record_mut(shape, batch.slots[j] as usize)[..w];
    let count = shape.count(rec);
    if count >= MAX_CELL_COUNT {
        stats.saturated += 1;
        return;
    }
    let mut s_new = 0.0f64;
    for c in 0..k {
        s_new += f64::from(a[c]);
        shape.add_evidence(rec, c, ev[c]);
        shape.add_log_odds(rec, c, lo[c]);
    }
    let old_index = shape.latest_index(rec);
    // a record with count 0 has never been written: this is its first measurement
    let replace = count == 0 || {
        let old_ts = frame.timestamps[old_index as usize];
        if ts != old_ts {
            ts > old_ts
        } else {
            for (c, o) in old_alpha.iter_mut().enumerate() {
                *o = shape.latest_alpha(rec, c);
            }
            let s_old = shape.latest_strength(rec);
            replaces(ts, a, s_new, old_ts, old_alpha, s_old)
        }
    };
    if replace {
        for (c, &ac) in a.iter().enumerate() {
            shape.set_latest_alpha(rec, c, ac);
        }
        shape.set_meta(rec, count + 1, frame.ts_index);
    } else {
        shape.set_meta(rec, count + 1, old_index);
    }
    if let Some(inst) = frame.input.instances {
        let i = batch.idx[j] as usize;
        if inst[i] > 0 {
            instances.add(frame.locals[i] as usize, inst[i]);
        }
    }
    stats.integrated += 1;
}

/// Buffers of the tile update, reused across the tiles one task integrates.
pub(super) struct TileScratch {
    cur: Batch,
    next: Batch,
    old_alpha: Vec<f32>,
}

impl TileScratch {
    pub(super) fn new(k: usize) -> Self {
        TileScratch {
            cur: Batch::new(k),
            next: Batch::new(k),
            old_alpha: vec![0.0; k],
        }
    }
}

/// The update of one tile by its points of the frame (runs in parallel across tiles).
///
/// Two batches are in flight, interleaved point by point so that the record prefetches
/// spread over the work: point `j` of `next` has its record found (or created) and
/// prefetched while point `j` of `cur` updates its record; then `next`'s contributions are
/// computed. Input rows are read in runs of consecutive points, which the hardware
/// prefetcher follows on its own.
fn integrate_tile_with<S: RecordShape>(
    tile: &mut Tile,
    shape: S,
    runs: &[(u32, u32)],
    frame: &Frame<'_, '_>,
    scratch: &mut TileScratch,
) -> IntegrateStats {
    // copy-on-write, once per tile: records still shared with a clone are copied here, the
    // instance list on the frame's first landmark id in the tile (if any)
    let (tile, mut instances) = tile.parts_mut();
    let k = shape.k();
    let mut stats = IntegrateStats::default();
    let mut points = TilePoints::new(runs);
    let TileScratch {
        cur,
        next,
        old_alpha,
    } = scratch;
    cur.len = points.fill(&mut cur.idx, frame.locals);
    for j in 0..cur.len {
        resolve(tile, shape, cur, j, frame, &mut stats);
    }
    contributions(cur, k, frame);
    // batches are full but the last, so cur.len >= next.len
    while cur.len > 0 {
        next.len = points.fill(&mut next.idx, frame.locals);
        for j in 0..cur.len {
            if j < next.len {
                resolve(tile, shape, next, j, frame, &mut stats);
            }
            update(
                tile,
                &mut instances,
                shape,
                cur,
                j,
                frame,
                old_alpha,
                &mut stats,
            );
        }
        contributions(next, k, frame);
        std::mem::swap(cur, next);
    }
    stats
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tile_points_flatten_runs_in_order() {
        let runs = [(3u32, 2u32), (10, 70), (100, 1)];
        let mut pts = TilePoints::new(&runs);
        let mut idx = [0u32; BATCH];
        let mut all = Vec::new();
        loop {
            let n = pts.fill(&mut idx, &[]);
            if n == 0 {
                break;
            }
            assert!(n == BATCH || all.len() + n == 73);
            all.extend_from_slice(&idx[..n]);
        }
        let want: Vec<u32> = (3..5).chain(10..80).chain(100..101).collect();
        assert_eq!(all, want);
    }

    /// Every point located by the blocks as by [`Locator::cell`] one at a time.
    fn assert_blocks_match_scalar(points: &[f32], alpha: &[f32], log_odds: &[f32], pose: [f64; 4]) {
        let k = 2;
        let n = points.len() / 3;
        let params = GridParams::new(0.1, 64, k).unwrap_or_else(|e| panic!("{e}"));
        let rotation = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), pose[3]);
        let input = FrameInput {
            points,
            pose_world_lidar: nalgebra::IsometryMatrix3::from_parts(
                nalgebra::Translation3::new(pose[0], pose[1], pose[2]),
                rotation,
            ),
            alpha,
            log_odds,
            instances: None,
            timestamp: 0.0,
        };
        let loc = locate(&params, &input, n);
        let scalar = Locator::new(&params, &input.pose_world_lidar);
        let mut tiles = vec![None; n];
        for r in &loc.runs {
            for i in r.start..r.start + r.len {
                tiles[i as usize] = Some((r.tx, r.ty));
            }
        }
        let mut invalid = 0;
        for i in 0..n {
            let want = scalar.cell(
                &points[3 * i..3 * i + 3],
                &alpha[k * i..k * (i + 1)],
                &log_odds[k * i..k * (i + 1)],
            );
            invalid += u64::from(want.is_none());
            let got = tiles[i].map(|(tx, ty)| (tx, ty, loc.locals[i]));
            assert_eq!(got, want, "point {i}: {:?}", &points[3 * i..3 * i + 3]);
            if want.is_none() {
                assert_eq!(loc.locals[i], INVALID);
            }
        }
        assert_eq!(loc.invalid, invalid);
        // every build of the block pass this CPU runs (locate() took the widest one)
        if n <= CHUNK {
            type Build = fn(&Locator, &FrameInput<'_>, &mut [u32], &mut Vec<Run>) -> u64;
            let mut builds: Vec<(&str, Build)> =
                vec![("portable", |l, i, o, r| l.chunk(Layout::new(2), i, 0, o, r))];
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2
                    builds.push(("avx2", |l, i, o, r| unsafe {
                        locate_chunk_avx2(l, Layout::new(2), i, 0, o, r)
                    }));
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has AVX-512F
                    builds.push(("avx512", |l, i, o, r| unsafe {
                        locate_chunk_avx512(l, Layout::new(2), i, 0, o, r)
                    }));
                }
            }
            for (name, build) in builds {
                let mut out = vec![0u32; n];
                let mut runs = Vec::new();
                let bad = build(&scalar, &input, &mut out, &mut runs);
                assert_eq!(out, loc.locals, "{name}");
                assert_eq!((runs, bad), (loc.runs.clone(), loc.invalid), "{name}");
            }
        }
    }

    #[test]
    fn blocks_locate_edge_values_like_the_scalar_path() {
        // cell boundaries (x / res near integers), signs, far-out points (|x / res| >= 2^51,
        // the scalar path, and beyond 2^62: invalid), non-finite and out-of-range values
        let xs: Vec<f32> = vec![
            0.0,
            -0.0,
            0.1,
            -0.1,
            0.3,
            -0.3,
            0.7,
            6.4,
            -6.4,
            6.3999996,
            -6.4000006,
            1e-30,
            -1e-30,
            1e14,
            -1e14,
            3e14,
            -3e14,
            5e17,
            -5e17,
            1e30,
            -1e30,
            f32::MAX,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            123.45,
            -98.76,
        ];
        let n = xs.len() * xs.len();
        let mut points = Vec::with_capacity(3 * n);
        for &x in &xs {
            for &y in &xs {
                points.extend_from_slice(&[x, y, 0.5]);
            }
        }
        let mut alpha = vec![2.0f32; 2 * n];
        let mut log_odds = vec![0.5f32; 2 * n];
        alpha[2 * 3] = 0.5;
        alpha[2 * 5 + 1] = f32::NAN;
        alpha[2 * 7] = f32::INFINITY;
        log_odds[2 * 9 + 1] = f32::NEG_INFINITY;
        log_odds[2 * 11] = f32::NAN;
        for pose in [
            [0.0, 0.0, 0.0, 0.0],
            [-3.0, 7.5, 1.0, 0.7],
            [1e13, -1e13, 0.0, -2.0],
        ] {
            assert_blocks_match_scalar(&points, &alpha, &log_odds, pose);
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
        #[test]
        fn blocks_locate_like_the_scalar_path(
            seed_points in proptest::collection::vec(-60.0f32..60.0, 3..3000),
            scale in proptest::sample::select(vec![1.0f32, 1e3, 1e9, 1e16]),
            pose in (-1e4f64..1e4, -1e4f64..1e4, -5.0f64..5.0, -3.2f64..3.2),
            bad in proptest::collection::vec(0usize..4000, 0..20),
        ) {
            let n = seed_points.len() / 3;
            let mut points: Vec<f32> = seed_points[..3 * n].iter().map(|v| v * scale).collect();
            let mut alpha = vec![1.5f32; 2 * n];
            let log_odds = vec![-0.25f32; 2 * n];
            for &b in &bad {
                let i = b % n;
                if b % 2 == 0 {
                    points[3 * i + b % 3] = f32::NAN;
                } else {
                    alpha[2 * i] = 0.0;
                }
            }
            assert_blocks_match_scalar(&points, &alpha, &log_odds, [pose.0, pose.1, pose.2, pose.3]);
        }
    }

    /// Every build of the block pass (portable, AVX2, AVX-512 where the CPU has them) with
    /// `shape` against the scalar rule, point by point.
    fn assert_builds_match_scalar<S: RecordShape>(
        shape: S,
        params: &GridParams,
        input: &FrameInput<'_>,
        n: usize,
    ) {
        let k = shape.k();
        let scalar = Locator::new(params, &input.pose_world_lidar);
        let mut builds: Vec<(&str, Vec<u32>, Vec<Run>, u64)> = Vec::new();
        let mut run = |name: &'static str, f: &dyn Fn(&mut [u32], &mut Vec<Run>) -> u64| {
            let mut out = vec![0u32; n];
            let mut runs = Vec::new();
            let bad = f(&mut out, &mut runs);
            builds.push((name, out, runs, bad));
        };
        run("portable", &|o, r| scalar.chunk(shape, input, 0, o, r));
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2
                run("avx2", &|o, r| unsafe {
                    locate_chunk_avx2(&scalar, shape, input, 0, o, r)
                });
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F
                run("avx512", &|o, r| unsafe {
                    locate_chunk_avx512(&scalar, shape, input, 0, o, r)
                });
            }
        }
        let (_, want_out, want_runs, want_bad) = &builds[0];
        let mut invalid = 0;
        for (i, &local) in want_out.iter().enumerate() {
            let want = scalar.cell(
                &input.points[3 * i..3 * i + 3],
                &input.alpha[k * i..k * (i + 1)],
                &input.log_odds[k * i..k * (i + 1)],
            );
            invalid += u64::from(want.is_none());
            let got = want_runs
                .iter()
                .find(|r| (r.start..r.start + r.len).contains(&(i as u32)))
                .map(|r| (r.tx, r.ty, local));
            assert_eq!(got, want, "k = {k}, point {i}");
        }
        assert_eq!(*want_bad, invalid, "k = {k}");
        assert!(
            invalid > 0 && invalid < n as u64 / 10,
            "k = {k}: {invalid} invalid"
        );
        for (name, out, runs, bad) in &builds[1..] {
            assert_eq!(out, want_out, "k = {k}, {name}");
            assert_eq!((runs, bad), (want_runs, want_bad), "k = {k}, {name}");
        }
    }

    #[test]
    fn every_build_and_record_shape_locates_like_the_scalar_path() {
        // the Fixed<K, W> shapes production dispatches to (K = 1..8) and the run-time Layout
        // (K = 9), each compiled for every vector unit: one answer
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let n = 1500;
        for k in 1..=9 {
            let params = GridParams::new(0.1, 64, k).unwrap_or_else(|e| panic!("{e}"));
            let mut points = Vec::with_capacity(3 * n);
            for i in 0..n {
                // ring-like order with jumps, some far out
                let r = 2.0 + (i % 300) as f32 * 0.13;
                let a = (i as f32) * 0.011 + (next() % 7) as f32;
                let far = if next() % 50 == 0 { 1e15 } else { 1.0 };
                points.extend_from_slice(&[r * a.cos() * far, r * a.sin(), -1.5]);
            }
            let mut alpha = vec![0.0f32; k * n];
            let mut log_odds = vec![0.0f32; k * n];
            for v in alpha.iter_mut() {
                *v = 1.0 + (next() % 1000) as f32 * 0.01;
            }
            for v in log_odds.iter_mut() {
                *v = (next() % 2001) as f32 * 0.01 - 10.0;
            }
            for _ in 0..30 {
                let i = (next() % n as u64) as usize;
                match next() % 5 {
                    0 => points[3 * i + (i % 3)] = f32::NAN,
                    1 => alpha[k * i + (i % k)] = 0.5,
                    2 => alpha[k * i + (i % k)] = f32::INFINITY,
                    3 => log_odds[k * i + (i % k)] = f32::NAN,
                    _ => points[3 * i] = f32::NEG_INFINITY,
                }
            }
            let input = FrameInput {
                points: &points,
                pose_world_lidar: nalgebra::IsometryMatrix3::from_parts(
                    nalgebra::Translation3::new(-31.7, 12.05, 1.7),
                    nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), 0.37),
                ),
                alpha: &alpha,
                log_odds: &log_odds,
                instances: None,
                timestamp: 0.0,
            };
            with_shape!(Layout::new(k), shape => assert_builds_match_scalar(shape, &params, &input, n));
        }
    }

    #[test]
    fn runs_cover_valid_points_and_merge_across_chunks() {
        let params = GridParams::new(1.0, 4, 1).unwrap_or_else(|e| panic!("{e}"));
        // 3 * CHUNK points on a line: x = i / CHUNK m (tiles 0.. by x), one NaN
        let n = 3 * CHUNK;
        let mut points = Vec::with_capacity(3 * n);
        for i in 0..n {
            points.extend_from_slice(&[(i / 100) as f32, 0.5, 0.0]);
        }
        points[3 * 150] = f32::NAN;
        let alpha = vec![2.0f32; n];
        let log_odds = vec![1.0f32; n];
        let input = FrameInput {
            points: &points,
            pose_world_lidar: nalgebra::IsometryMatrix3::identity(),
            alpha: &alpha,
            log_odds: &log_odds,
            instances: None,
            timestamp: 0.0,
        };
        let loc = locate(&params, &input, n);
        assert_eq!(loc.invalid, 1);
        assert_eq!(loc.locals[150], INVALID);
        // tile tx holds x in [4 tx, 4 tx + 4): points 400 tx .. 400 (tx + 1)
        let mut covered = vec![false; n];
        for r in &loc.runs {
            for i in r.start..r.start + r.len {
                let i = i as usize;
                assert!(!covered[i]);
                covered[i] = true;
                assert_eq!(r.tx, (i / 400) as i64);
                assert_eq!(loc.locals[i], ((i / 100) % 4) as u32);
            }
        }
        assert_eq!(covered.iter().filter(|&&c| !c).count(), 1);
        // one run per tile, plus one for the NaN split; none cut at the chunk boundaries
        assert_eq!(loc.runs.len(), n.div_ceil(400) + 1);
    }
}
