//! Particle scoring: place the local panoptic map at each particle's pose and compare it with
//! the global map over the cells that carry information in both (SPEC 4).
//!
//! # Placement
//! A local cell has its center `(x, y)` in the vehicle frame (meters). For a particle
//! `(x_p, y_p, yaw)` the cell lands in global column / row
//!
//! ```text
//! col = floor(cos(yaw) * (x / res) - sin(yaw) * (y / res) + (x_p / res - ix0))
//! row = floor(sin(yaw) * (x / res) + cos(yaw) * (y / res) + (y_p / res - iy0))
//! ```
//!
//! which is `floor(coordinate / resolution) - (ix0, iy0)` of the placed center, evaluated in
//! cell units. `x_p / res` is split into `floor(x_p / res) - ix0` (exact, integer) and its
//! fraction; the rotation and the fraction are computed in f32 (see [`place_block`]), so
//! the cell can differ from the exact one only for centers within ~1e-5 cells of a border.
//! The placement does not depend on the window's origin: two windows of one map place every
//! cell in the same world cell. Local cells more than 2^21 cells from the vehicle along x or y
//! are skipped. Cells outside the window
//! `[0, nx) x [0, ny)` carry no information.
//!
//! # Compared cells and weights
//! A cell is *compared* when its local class is an informative class (`< K`) and the global
//! cell under it is inside the window with class `< K` (`VOID_ID = 255`, or any other value
//! `>= K`, is no information). Each local cell `j` has a weight `w_j = 1 / max(u~_j, eps)`
//! with uncertainty weighting, else `w_j = 1`. All sums below are sums of `w_j` over compared
//! cells, so the union is weighted the same way as the intersection and every IoU lies in
//! `[0, 1]`.
//!
//! # Class metrics (K classes)
//! `L_k` = compared cells of local class k, `G_k` = of global class k, `I_k` = of both,
//! `U_k = L_k + G_k - I_k`.
//! - `miou`: mean of `I_k / U_k` over classes with `U_k > 0`;
//! - `cosine`: mean of `I_k / sqrt(L_k G_k)` over classes with `U_k > 0` (0 where `L_k G_k = 0`):
//!   the cosine similarity of the local and global indicator vectors of class k over the
//!   compared cells, averaged like the mIoU. (Pooled over classes, the cosine of one-hot
//!   vectors over the compared cells would equal the accuracy.)
//! - `accuracy`: `sum_k I_k / sum_k L_k`, the weighted fraction of compared cells whose
//!   classes agree.
//!
//! Each metric is 0 when no cell is compared.
//!
//! # Instances (mIoU_L)
//! For each local instance id `l > 0`, the compared cells of `l` whose global cell has the same
//! class and a global instance id `m > 0` vote for `m` with their weight; the largest vote
//! wins (ties: the smallest `m`). Several local instances may match the same global one.
//! A global instance cell is a cell with an informative class and an id `> 0`. For the matched
//! pair, over the placed local cells inside the window:
//! - `I_lm` = cells of `l` over a cell of `m` with the same class (= the winning vote);
//! - `S_l` = cells of `l` (whatever the global cell under them, void included);
//! - `G_m` = local cells (any class or instance) over a cell of `m`;
//! - `B_lm` = cells of `l` over a cell of `m` (any classes);
//! - `IoU_l = I_lm / (S_l + G_m - B_lm)`.
//!
//! `mIoU_L` = mean over matched local instances, 0 when none matched ([`InstanceMean::Matched`],
//! SPEC 4), or over every local instance with a cell inside the window, unmatched ones counting
//! 0 ([`InstanceMean::Observed`]). The union spans the
//! local map's footprint, not only the compared cells: landmarks usually stand among cells
//! without information (void), and a union restricted to compared cells would give any
//! overlap an IoU of 1. Parts of a global landmark that the local map did not observe do not
//! count against it.
//!
//! # Weight
//! With the regularizer: `w = exp(r m_K) [+ exp(r mIoU_L)]`; without: `w = m_K [+ mIoU_L]`,
//! where `m_K` is the chosen class metric and the bracket is the instance term (when enabled).
//! The kernel returns `ln w` (`-inf` for a zero weight).

use rayon::prelude::*;

use crate::error::{CoreError, Result};

/// No-information class label of uint8 maps.
pub const VOID_ID: u8 = 255;

/// Number of accumulator banks the class counts are spread over, so that runs of cells with
/// the same class pair do not serialize on one memory location.
const BANKS: usize = 8;

/// Local instance slot meaning "no instance".
const NO_INSTANCE: u32 = u32::MAX;

/// Bit 7 of a packed global label: the cell has an instance id (see [`pack_labels`]).
pub const INSTANCE_FLAG: u8 = 0x80;

/// A dense global map over the cells `ix0 <= ix < ix0 + nx`, `iy0 <= iy < iy0 + ny`:
/// row-major `(ny, nx)` labels and, optionally, instance ids (0 = none).
///
/// Labels are class ids (`>= K` = no information). When `flagged`, they are *packed*
/// ([`pack_labels`]): bit 7 marks the cells with an instance id and the class is in bits 0-6
/// (so K <= 127); the instance layer is then read only at flagged cells, which keeps the
/// instance term cheap. Unflagged labels are plain class ids and the instance layer is read at
/// every compared cell.
#[derive(Debug, Clone, Copy)]
pub struct GlobalRaster<'a> {
    labels: &'a [u8],
    instances: Option<&'a [i32]>,
    flagged: bool,
    ix0: i64,
    iy0: i64,
    nx: usize,
    ny: usize,
    resolution: f64,
}

impl<'a> GlobalRaster<'a> {
    /// Check the layer lengths against `(ny, nx)` and the resolution.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        labels: &'a [u8],
        instances: Option<&'a [i32]>,
        flagged: bool,
        ix0: i64,
        iy0: i64,
        nx: usize,
        ny: usize,
        resolution: f64,
    ) -> Result<Self> {
        crate::geometry::check_resolution(resolution)?;
        if nx > 1 << 29 || ny > 1 << 29 {
            return Err(CoreError::invalid(
                "window",
                format!("{ny} x {nx} cells: each side must be at most 2^29 cells"),
            ));
        }
        let cells = nx
            .checked_mul(ny)
            .filter(|c| *c < u32::MAX as usize)
            .ok_or_else(|| {
                CoreError::invalid(
                    "window",
                    format!(
                        "{ny} x {nx} cells: a global map holds fewer than 2^32 - 1 cells; \
                         crop it around the particles"
                    ),
                )
            })?;
        if labels.len() != cells {
            return Err(CoreError::shape(
                "global_labels",
                format!("({ny}, {nx})"),
                format!("{} cells", labels.len()),
            ));
        }
        if let Some(inst) = instances {
            if inst.len() != cells {
                return Err(CoreError::shape(
                    "global_instances",
                    format!("({ny}, {nx})"),
                    format!("{} cells", inst.len()),
                ));
            }
        }
        Ok(Self {
            labels,
            instances,
            flagged,
            ix0,
            iy0,
            nx,
            ny,
            resolution,
        })
    }

    pub fn resolution(&self) -> f64 {
        self.resolution
    }
}

/// Pack class ids and instance ids into flagged labels: `class | INSTANCE_FLAG` where the
/// class is informative (`< num_classes`) and the instance id is `> 0`, the class otherwise.
///
/// Needs `num_classes <= 127` (the class must fit bits 0-6). Labels `>= 128` (e.g. `VOID_ID`)
/// become `VOID_ID`.
pub fn pack_labels(
    classes: &[u8],
    instances: &[i32],
    num_classes: usize,
    out: &mut [u8],
) -> Result<()> {
    if num_classes == 0 || num_classes > 127 {
        return Err(CoreError::invalid(
            "num_classes",
            format!("packed labels need 1..=127 classes, got {num_classes}"),
        ));
    }
    if instances.len() != classes.len() || out.len() != classes.len() {
        return Err(CoreError::shape(
            "instances",
            format!("{} cells like classes", classes.len()),
            format!(
                "{} instance and {} output cells",
                instances.len(),
                out.len()
            ),
        ));
    }
    const CHUNK: usize = 1 << 16;
    classes
        .par_chunks(CHUNK)
        .zip(instances.par_chunks(CHUNK))
        .zip(out.par_chunks_mut(CHUNK))
        .for_each(|((c, i), o)| {
            for ((c, i), o) in c.iter().zip(i).zip(o.iter_mut()) {
                *o = if *c >= INSTANCE_FLAG {
                    VOID_ID
                } else if (*c as usize) < num_classes && *i > 0 {
                    *c | INSTANCE_FLAG
                } else {
                    *c
                };
            }
        });
    Ok(())
}

/// The local map: M cells in the vehicle frame.
///
/// `xy`: flat `(M, 2)` cell centers (meters); `classes`: `(M,)` class ids (`>= K` = no
/// information, skipped); `uncertainty`: `(M,)` u~ in `[0, 1]`; `instances`: `(M,)` ids, 0 = none.
/// Cells with a non-finite center or uncertainty are skipped.
#[derive(Debug, Clone, Copy)]
pub struct LocalCells<'a> {
    pub xy: &'a [f64],
    pub classes: &'a [u8],
    pub uncertainty: &'a [f32],
    pub instances: &'a [i32],
}

impl LocalCells<'_> {
    fn check(&self) -> Result<usize> {
        if !self.xy.len().is_multiple_of(2) {
            return Err(CoreError::shape(
                "local_xy",
                "(M, 2)",
                format!("flat length {}", self.xy.len()),
            ));
        }
        let m = self.xy.len() / 2;
        for (name, len) in [
            ("local_classes", self.classes.len()),
            ("local_uncertainty", self.uncertainty.len()),
            ("local_instances", self.instances.len()),
        ] {
            if len != m {
                return Err(CoreError::shape(
                    name,
                    format!("({m},)"),
                    format!("({len},)"),
                ));
            }
        }
        // NaN uncertainty drops the cell (as non-finite points elsewhere); below 0 is an error.
        if let Some(u) = self.uncertainty.iter().find(|u| **u < 0.0) {
            return Err(CoreError::invalid(
                "local_uncertainty",
                format!("must be >= 0, got {u}"),
            ));
        }
        if let Some(i) = self.instances.iter().find(|i| **i < 0) {
            return Err(CoreError::invalid(
                "local_instances",
                format!("ids must be >= 0 (0 = none), got {i}"),
            ));
        }
        Ok(m)
    }
}

/// The class metric `m_K` of the weight.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClassMetric {
    MeanIoU,
    Cosine,
    Accuracy,
}

impl ClassMetric {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "miou" => Ok(Self::MeanIoU),
            "cosine" => Ok(Self::Cosine),
            "accuracy" => Ok(Self::Accuracy),
            other => Err(CoreError::invalid(
                "metric",
                format!("expected 'miou', 'cosine' or 'accuracy', got {other:?}"),
            )),
        }
    }
}

/// Switches of the weight (the ablations of SPEC 4).
#[derive(Debug, Clone, Copy)]
pub struct ScoringOptions {
    /// K, the number of informative classes (1..=254).
    pub num_classes: usize,
    pub metric: ClassMetric,
    /// `Some(r)`: `w = exp(r m_K) + ...`; `None`: the plain metric.
    pub regularizer: Option<f64>,
    /// Weight every cell by `1 / max(u~, uncertainty_eps)` of the local cell.
    pub use_uncertainty: bool,
    pub uncertainty_eps: f64,
    /// Add the instance term mIoU_L.
    pub use_instances: bool,
    /// Which local instances mIoU_L averages over.
    pub instance_mean: InstanceMean,
}

/// The denominator of mIoU_L.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InstanceMean {
    /// The matched local instances only (SPEC 4: "mean over matched pairs, 0 when none").
    Matched,
    /// Every local instance with a cell inside the window; an unmatched one counts as IoU 0,
    /// so a pose that puts landmarks where the map has none is penalized.
    Observed,
}

impl InstanceMean {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "matched" => Ok(Self::Matched),
            "observed" => Ok(Self::Observed),
            other => Err(CoreError::invalid(
                "instance_mean",
                format!("expected 'matched' or 'observed', got {other:?}"),
            )),
        }
    }
}

impl ScoringOptions {
    fn check(&self) -> Result<()> {
        if self.num_classes == 0 || self.num_classes >= VOID_ID as usize {
            return Err(CoreError::invalid(
                "num_classes",
                format!("must be in 1..=254, got {}", self.num_classes),
            ));
        }
        if let Some(r) = self.regularizer {
            if !(r.is_finite() && r > 0.0) {
                return Err(CoreError::invalid(
                    "regularizer_r",
                    format!("must be a finite number > 0, got {r}"),
                ));
            }
        }
        if !(self.uncertainty_eps.is_finite() && self.uncertainty_eps > 0.0) {
            return Err(CoreError::invalid(
                "uncertainty_eps",
                format!("must be a finite number > 0, got {}", self.uncertainty_eps),
            ));
        }
        Ok(())
    }
}

/// Per-particle results, each of length P.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ParticleScores {
    /// `ln w` (natural log of the weight; `-inf` for a zero weight).
    pub log_weight: Vec<f64>,
    /// The class metric `m_K` in `[0, 1]`.
    pub class_score: Vec<f64>,
    /// mIoU_L in `[0, 1]` (0 without the instance term).
    pub instance_score: Vec<f64>,
    /// Number of compared cells (unweighted).
    pub compared_cells: Vec<u32>,
    /// Number of local instances that found a global match.
    pub matched_instances: Vec<u32>,
}

/// The local cells ready for placement (struct of arrays), grouped by local class (stable: in
/// their input order within a class): coordinates in cell units, weight, offset of its row in
/// the banked confusion table, class, dense instance slot.
///
/// Grouping by class lets the class pass keep one local class per run of cells, so the sums of
/// a run live in registers ([`class_sums`]) instead of being read and written in memory per
/// cell.
struct Prepared {
    a: Vec<f32>,
    b: Vec<f32>,
    w: Vec<f64>,
    row: Vec<u32>,
    class: Vec<u8>,
    slot: Vec<u32>,
    num_slots: usize,
    /// Indices of the cells with a local instance, ascending.
    instance_cells: Vec<u32>,
    /// Cells of local class c are `class_start[c]..class_start[c + 1]` (length K + 1).
    class_start: Vec<usize>,
}

fn prepare(local: &LocalCells<'_>, opts: &ScoringOptions, resolution: f64) -> Result<Prepared> {
    let m = local.check()?;
    let k = opts.num_classes;
    let mut ids: Vec<i32> = Vec::new();
    if opts.use_instances {
        ids = local.instances.iter().copied().filter(|&i| i > 0).collect();
        ids.sort_unstable();
        ids.dedup();
    }
    let kept = |j: usize| {
        let (a, b) = (
            local.xy[2 * j] / resolution,
            local.xy[2 * j + 1] / resolution,
        );
        (local.classes[j] as usize) < k
            && a.abs() <= MAX_LOCAL_CELLS
            && b.abs() <= MAX_LOCAL_CELLS
            && local.uncertainty[j].is_finite()
    };
    // Counting sort by class, stable.
    let mut class_start = vec![0usize; k + 1];
    for j in 0..m {
        if kept(j) {
            class_start[local.classes[j] as usize + 1] += 1;
        }
    }
    for c in 0..k {
        class_start[c + 1] += class_start[c];
    }
    let n = class_start[k];
    let mut order = vec![0u32; n];
    let mut next = class_start.clone();
    for j in 0..m {
        if kept(j) {
            let c = local.classes[j] as usize;
            order[next[c]] = j as u32;
            next[c] += 1;
        }
    }
    let mut p = Prepared {
        a: Vec::with_capacity(n),
        b: Vec::with_capacity(n),
        w: Vec::with_capacity(n),
        row: Vec::with_capacity(n),
        class: Vec::with_capacity(n),
        slot: Vec::with_capacity(n),
        num_slots: ids.len(),
        instance_cells: Vec::new(),
        class_start,
    };
    for &j in &order {
        let j = j as usize;
        let (x, y) = (local.xy[2 * j], local.xy[2 * j + 1]);
        let class = local.classes[j];
        let u = f64::from(local.uncertainty[j]);
        let inst = local.instances[j];
        p.a.push((x / resolution) as f32);
        p.b.push((y / resolution) as f32);
        p.w.push(if opts.use_uncertainty {
            1.0 / u.max(opts.uncertainty_eps)
        } else {
            1.0
        });
        // Cell j accumulates into bank j % BANKS (used by the many-class pass).
        p.row
            .push(((p.class.len() % BANKS) * k * (k + 1) + class as usize * (k + 1)) as u32);
        p.class.push(class);
        p.slot.push(if opts.use_instances && inst > 0 {
            // `ids` holds every positive id, so the search always succeeds.
            ids.binary_search(&inst).map_or(NO_INSTANCE, |s| s as u32)
        } else {
            NO_INSTANCE
        });
    }
    p.instance_cells = (0..p.slot.len() as u32)
        .filter(|&j| p.slot[j as usize] != NO_INSTANCE)
        .collect();
    Ok(p)
}

/// Open-addressing hash table from a u64 key to two f64 sums, cleared in time proportional
/// to its use (the instance sums of one particle).
struct SumTable {
    keys: Vec<u64>,
    sums: Vec<[f64; 2]>,
    used: Vec<u32>,
    mask: usize,
}

impl SumTable {
    const EMPTY: u64 = u64::MAX;

    fn new() -> Self {
        Self {
            keys: vec![Self::EMPTY; 64],
            sums: vec![[0.0; 2]; 64],
            used: Vec::new(),
            mask: 63,
        }
    }

    fn clear(&mut self) {
        for &i in &self.used {
            self.keys[i as usize] = Self::EMPTY;
        }
        self.used.clear();
    }

    #[inline]
    fn slot_of(&self, key: u64) -> usize {
        let mut i = (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 32) as usize & self.mask;
        while self.keys[i] != key && self.keys[i] != Self::EMPTY {
            i = (i + 1) & self.mask;
        }
        i
    }

    fn add(&mut self, key: u64, a: f64, b: f64) {
        if 2 * (self.used.len() + 1) > self.keys.len() {
            self.grow();
        }
        let i = self.slot_of(key);
        if self.keys[i] == Self::EMPTY {
            self.keys[i] = key;
            self.sums[i] = [0.0; 2];
            self.used.push(i as u32);
        }
        self.sums[i][0] += a;
        self.sums[i][1] += b;
    }

    fn get(&self, key: u64) -> [f64; 2] {
        let i = self.slot_of(key);
        if self.keys[i] == key {
            self.sums[i]
        } else {
            [0.0; 2]
        }
    }

    fn grow(&mut self) {
        let entries: Vec<(u64, [f64; 2])> = self
            .used
            .iter()
            .map(|&i| (self.keys[i as usize], self.sums[i as usize]))
            .collect();
        let cap = self.keys.len() * 2;
        self.keys = vec![Self::EMPTY; cap];
        self.sums = vec![[0.0; 2]; cap];
        self.mask = cap - 1;
        self.used.clear();
        for (key, sums) in entries {
            let i = self.slot_of(key);
            self.keys[i] = key;
            self.sums[i] = sums;
            self.used.push(i as u32);
        }
    }

    /// (key, sums) of every entry, in no particular order.
    fn entries(&self) -> impl Iterator<Item = (u64, [f64; 2])> + '_ {
        self.used
            .iter()
            .map(|&i| (self.keys[i as usize], self.sums[i as usize]))
    }
}

/// Sums for one key, added to a [`SumTable`] when the key changes: landmarks are blobs, so
/// consecutive cells mostly share their key and the table sees one add per run.
struct RunSum {
    key: u64,
    sums: [f64; 2],
}

impl RunSum {
    fn new() -> Self {
        Self {
            key: SumTable::EMPTY,
            sums: [0.0; 2],
        }
    }

    #[inline]
    fn add(&mut self, table: &mut SumTable, key: u64, a: f64, b: f64) {
        if key != self.key {
            self.flush(table);
            self.key = key;
        }
        self.sums[0] += a;
        self.sums[1] += b;
    }

    fn flush(&mut self, table: &mut SumTable) {
        if self.key != SumTable::EMPTY {
            table.add(self.key, self.sums[0], self.sums[1]);
        }
        self.key = SumTable::EMPTY;
        self.sums = [0.0; 2];
    }
}

fn pair_key(slot: u32, global: i32) -> u64 {
    (u64::from(slot) << 32) | u64::from(global as u32)
}

/// Per-thread buffers reused across particles.
struct Scratch {
    confusion: Vec<f64>,
    sums: Vec<f64>,
    /// S_l: weight of the compared cells of each local instance slot.
    slot_weight: Vec<f64>,
    /// G_m: weight of the compared cells of each global instance id (in sums[0]).
    global_weight: SumTable,
    /// (slot, m) -> (same-class votes, cells of both).
    pairs: SumTable,
    /// Best match per slot: (votes, global id, cells of both).
    best: Vec<(f64, i32, f64)>,
    global_run: RunSum,
    pair_run: RunSum,
}

impl Scratch {
    fn new(k: usize, slots: usize) -> Self {
        Self {
            confusion: vec![0.0; BANKS * k * (k + 1)],
            sums: vec![0.0; 3 * k],
            slot_weight: vec![0.0; slots],
            global_weight: SumTable::new(),
            pairs: SumTable::new(),
            best: vec![(0.0, 0, 0.0); slots],
            global_run: RunSum::new(),
            pair_run: RunSum::new(),
        }
    }

    fn reset_instances(&mut self) {
        self.slot_weight.fill(0.0);
        self.global_weight.clear();
        self.pairs.clear();
    }
}

#[derive(Debug, Clone, Copy)]
struct OneScore {
    log_weight: f64,
    class_score: f64,
    instance_score: f64,
    compared: u32,
    matched: u32,
}

/// Score every particle (flat `(P, 3)` poses `x, y, yaw`) against the global map, in parallel.
///
/// Particles with a non-finite pose get `ln w = -inf`, zero scores and zero compared cells.
pub fn score_particles(
    global: &GlobalRaster<'_>,
    local: &LocalCells<'_>,
    particles: &[f64],
    opts: &ScoringOptions,
) -> Result<ParticleScores> {
    score_particles_with(global, local, particles, opts, Simd::detect())
}

/// [`score_particles`] with the given vector unit (tests compare them).
fn score_particles_with(
    global: &GlobalRaster<'_>,
    local: &LocalCells<'_>,
    particles: &[f64],
    opts: &ScoringOptions,
    simd: Simd,
) -> Result<ParticleScores> {
    opts.check()?;
    if !particles.len().is_multiple_of(3) {
        return Err(CoreError::shape(
            "particles",
            "(P, 3)",
            format!("flat length {}", particles.len()),
        ));
    }
    if global.flagged && opts.num_classes > 127 {
        return Err(CoreError::invalid(
            "num_classes",
            format!(
                "packed (flagged) global labels hold at most 127 classes, got {}",
                opts.num_classes
            ),
        ));
    }
    let prepared = prepare(local, opts, global.resolution)?;
    let k = opts.num_classes;
    let per_particle: Vec<OneScore> = particles
        .par_chunks_exact(3)
        .map_init(
            || Scratch::new(k, prepared.num_slots),
            |scratch, pose| score_one(global, &prepared, pose, opts, simd, scratch),
        )
        .collect();
    let mut out = ParticleScores {
        log_weight: Vec::with_capacity(per_particle.len()),
        class_score: Vec::with_capacity(per_particle.len()),
        instance_score: Vec::with_capacity(per_particle.len()),
        compared_cells: Vec::with_capacity(per_particle.len()),
        matched_instances: Vec::with_capacity(per_particle.len()),
    };
    for s in per_particle {
        out.log_weight.push(s.log_weight);
        out.class_score.push(s.class_score);
        out.instance_score.push(s.instance_score);
        out.compared_cells.push(s.compared);
        out.matched_instances.push(s.matched);
    }
    Ok(out)
}

fn score_one(
    global: &GlobalRaster<'_>,
    prepared: &Prepared,
    pose: &[f64],
    opts: &ScoringOptions,
    simd: Simd,
    scratch: &mut Scratch,
) -> OneScore {
    let (px, py, yaw) = (pose[0], pose[1], pose[2]);
    debug_assert!(BLOCK <= u16::MAX as usize + 1);
    if !(px.is_finite() && py.is_finite() && yaw.is_finite()) {
        return OneScore {
            log_weight: f64::NEG_INFINITY,
            class_score: 0.0,
            instance_score: 0.0,
            compared: 0,
            matched: 0,
        };
    }
    let (ix, fx) = split_offset(px / global.resolution, global.ix0);
    let (iy, fy) = split_offset(py / global.resolution, global.iy0);
    let placement = Placement {
        cos: yaw.cos() as f32,
        sin: yaw.sin() as f32,
        fx,
        fy,
        ix,
        iy,
        nx: global.nx as i32,
        ny: global.ny as i32,
        simd,
    };
    scratch.confusion.fill(0.0);
    scratch.reset_instances();
    let compared = match (opts.use_instances, global.instances) {
        (true, Some(instances)) => accumulate::<true>(
            global,
            instances,
            prepared,
            &placement,
            opts.num_classes,
            scratch,
        ),
        _ => accumulate::<false>(global, &[], prepared, &placement, opts.num_classes, scratch),
    };
    let class_score = class_metric(
        &scratch.confusion,
        opts.num_classes,
        opts.metric,
        &mut scratch.sums,
    );
    let (instance_score, matched) = if opts.use_instances {
        instance_metric(scratch, opts.instance_mean)
    } else {
        (0.0, 0)
    };
    let log_weight = combine(class_score, instance_score, opts);
    OneScore {
        log_weight,
        class_score,
        instance_score,
        compared,
        matched,
    }
}

struct Placement {
    cos: f32,
    sin: f32,
    /// Fractional and integer parts of the particle's offset in cells, `x_p / res - ix0`.
    fx: f32,
    fy: f32,
    ix: i32,
    iy: i32,
    nx: i32,
    ny: i32,
    simd: Simd,
}

/// Cells placed per block: the index pass over a block is branch-free (vectorizable), the
/// lookup pass then reads the global map.
const BLOCK: usize = 256;
const _: () = assert!(BLOCK.is_multiple_of(BANKS));

/// Flat raster index meaning "outside the window".
const OUTSIDE: u32 = u32::MAX;

/// Local cells farther than this many cells from the vehicle along x or y are skipped (2^21 cells: 210 km
/// at 0.1 m), so that every rotated coordinate stays below 2^22, where [`floor_to_i32`] is
/// exact.
const MAX_LOCAL_CELLS: f64 = 2_097_152.0;

/// Offsets beyond this many cells put every cell outside any window (`GlobalRaster::new`
/// bounds nx and ny by 2^29).
const MAX_OFFSET_CELLS: f64 = 1_073_741_824.0;

/// 1.5 * 2^23: adding it to an f32 in `(-2^22, 2^22)` rounds it to an integer held in the low
/// mantissa bits.
const ROUND_MAGIC_F32: f32 = 12_582_912.0;

/// The particle's offset from the window origin in cells, split into an integer part
/// `floor(a) - origin` (clamped to +-2^30) and the fraction `a - floor(a)` as f32 (0 for a
/// clamped offset), where `a = x_p / res`.
///
/// The fraction is taken of `a` itself, not of `a - origin`: the subtraction can round when
/// the offset is larger than `a` (a window origin on the other side of zero), and a placement
/// that depends on the origin would make two windows of the same map disagree near cell
/// borders. This way a cell lands in the same world cell whatever window holds it.
fn split_offset(a: f64, origin: i64) -> (i32, f32) {
    let limit = MAX_OFFSET_CELLS as i128;
    let whole = a.floor();
    // |whole| < 2^62 converts to i64 exactly and the difference fits i128; anything larger is
    // beyond every window, as is a non-finite coordinate (the callers reject those).
    let offset = if whole.abs() < 4.611_686_018_427_388e18 {
        whole as i64 as i128 - origin as i128
    } else if whole > 0.0 {
        limit + 1
    } else {
        -limit - 1
    };
    if offset.abs() <= limit {
        (offset as i32, (a - whole) as f32)
    } else {
        (offset.clamp(-limit, limit) as i32, 0.0)
    }
}

/// `floor(q)` for `|q| < 2^22`, exactly, with float and bit operations only (so the placement
/// loop vectorizes; a float-to-int cast does not). Other inputs give an unspecified value.
#[inline(always)]
fn floor_to_i32(q: f32) -> i32 {
    let shifted = q + ROUND_MAGIC_F32; // round-to-nearest of q, plus the magic
    let nearest = shifted - ROUND_MAGIC_F32;
    let n = (shifted.to_bits() as i32).wrapping_sub(ROUND_MAGIC_F32.to_bits() as i32);
    n - (nearest > q) as i32
}

/// Place one block of cells: flat raster index of each, `OUTSIDE` when off the window.
///
/// ```text
/// col = floor(cos * a - sin * b + fx) + ix,   row = floor(sin * a + cos * b + fy) + iy
/// ```
///
/// in f32 (`a = x / res`, `b = y / res` rounded to f32; the particle's offset split into its
/// integer part, exact, and the fraction), in this order and without fused multiply-add, so
/// every instruction set gives the same bits. The rotation is exact to ~1e-5 cells for local
/// maps of a few hundred cells.
#[inline(always)]
fn place_block(a: &[f32], b: &[f32], pl: &Placement, out: &mut [u32; BLOCK]) {
    for ((out, &a), &b) in out.iter_mut().zip(a).zip(b) {
        let col = floor_to_i32(pl.cos * a - pl.sin * b + pl.fx).wrapping_add(pl.ix);
        let row = floor_to_i32(pl.sin * a + pl.cos * b + pl.fy).wrapping_add(pl.iy);
        // `&` rather than `&&`: branch-free.
        let inside = (col >= 0) & (col < pl.nx) & (row >= 0) & (row < pl.ny);
        let flat = (row as u32)
            .wrapping_mul(pl.nx as u32)
            .wrapping_add(col as u32);
        *out = if inside { flat } else { OUTSIDE };
    }
}

/// [`place_block`], then the global label under each placed cell (`VOID_ID` outside the
/// window) into `under`. Returns the number of cells.
#[inline(always)]
fn place_and_gather(
    a: &[f32],
    b: &[f32],
    pl: &Placement,
    labels: &[u8],
    idx: &mut [u32; BLOCK],
    under: &mut [u8; BLOCK],
) -> usize {
    place_block(a, b, pl, idx);
    let n = a.len().min(b.len()).min(BLOCK);
    for (g, &flat) in under.iter_mut().zip(&idx[..n]) {
        *g = labels.get(flat as usize).copied().unwrap_or(VOID_ID);
    }
    n
}

/// `place_and_gather` compiled for AVX2 (8 floats per instruction instead of 4).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn place_and_gather_avx2(
    a: &[f32],
    b: &[f32],
    pl: &Placement,
    labels: &[u8],
    idx: &mut [u32; BLOCK],
    under: &mut [u8; BLOCK],
) -> usize {
    place_and_gather(a, b, pl, labels, idx, under)
}

/// `place_and_gather` compiled for AVX-512 (16 floats per instruction).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn place_and_gather_avx512(
    a: &[f32],
    b: &[f32],
    pl: &Placement,
    labels: &[u8],
    idx: &mut [u32; BLOCK],
    under: &mut [u8; BLOCK],
) -> usize {
    place_and_gather(a, b, pl, labels, idx, under)
}

/// The widest vector unit this CPU has, detected once per scoring call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Simd {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Simd {
    /// Every variant this CPU can run, the portable one first.
    #[cfg(test)]
    fn available() -> Vec<Self> {
        let mut all = vec![Self::Baseline];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                all.push(Self::Avx2);
            }
            if Self::detect() == Self::Avx512 {
                all.push(Self::Avx512);
            }
        }
        all
    }

    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
            {
                return Self::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                return Self::Avx2;
            }
        }
        Self::Baseline
    }

    #[inline(always)]
    fn class_pass(
        self,
        under: &[u8; BLOCK],
        w: &[f64],
        labels: LabelCode,
        acc: &mut LaneSums,
        candidates: &mut CandidateMask,
    ) -> u32 {
        match self {
            Self::Baseline => class_pass(under, w, labels, acc, candidates),
            // SAFETY: `detect` returned this variant only after the CPU reported the feature.
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => unsafe { class_pass_avx2(under, w, labels, acc, candidates) },
            // SAFETY: as above (`detect` checks avx512bw too).
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => unsafe { class_pass_avx512(under, w, labels, acc, candidates) },
        }
    }

    #[inline(always)]
    fn place_and_gather(
        self,
        a: &[f32],
        b: &[f32],
        pl: &Placement,
        labels: &[u8],
        idx: &mut [u32; BLOCK],
        under: &mut [u8; BLOCK],
    ) -> usize {
        match self {
            Self::Baseline => place_and_gather(a, b, pl, labels, idx, under),
            // SAFETY: `detect` returned this variant only after the CPU reported the feature.
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => unsafe { place_and_gather_avx2(a, b, pl, labels, idx, under) },
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => unsafe { place_and_gather_avx512(a, b, pl, labels, idx, under) },
        }
    }
}

/// Column of the confusion table per global label: the class, or K for no information;
/// and whether a label marks a cell with an instance id.
fn label_tables(k: usize, flagged: bool) -> ([u8; 256], [bool; 256]) {
    let mut column = [k as u8; 256];
    let mut has_instance = [false; 256];
    for g in 0..256usize {
        let class = if flagged { g & 0x7F } else { g };
        if class < k {
            column[g] = class as u8;
            has_instance[g] = flagged && g >= INSTANCE_FLAG as usize;
        }
    }
    (column, has_instance)
}

/// Up to this many classes the class pass keeps the sums of a block in registers
/// ([`class_sums`], one pass per global class); more classes accumulate cell by cell into the
/// banked confusion table.
const FAST_CLASSES: usize = 16;

/// How global labels code their class: `label & class_mask` is the class (`0x7F` for packed
/// labels, `0xFF` otherwise), no information where it is `>= k`.
#[derive(Debug, Clone, Copy)]
struct LabelCode {
    class_mask: u8,
    flagged: bool,
    k: usize,
}

impl LabelCode {
    /// Whether a global label sends its cell through the instance pass: a flagged label
    /// (packed maps), or any informative label (unpacked maps, whose instance layer is read at
    /// every compared cell). The same as `has_instance[g] || (!flagged && column[g] < k)` of
    /// [`label_tables`], with arithmetic only (so it vectorizes).
    #[inline(always)]
    fn is_candidate(self, g: u8) -> bool {
        if self.flagged {
            (g >= INSTANCE_FLAG) & (((g & !INSTANCE_FLAG) as usize) < self.k)
        } else {
            (g as usize) < self.k
        }
    }
}

/// Bit j of word j / 64: cell j of the block goes through the instance pass.
type CandidateMask = [u64; BLOCK / 64];
const _: () = assert!(BLOCK.is_multiple_of(64));

/// Per-lane partial sums of the class pass: `LANES` sums per global class (see
/// [`class_sums`]), added up once per local class rather than once per block.
type LaneSums = [f64; FAST_CLASSES * 16];

/// Lanes per class of [`LaneSums`] for `k` classes.
fn lanes_per_class(k: usize) -> usize {
    if k <= 8 {
        16
    } else {
        8
    }
}

/// Add the lane sums of each global class `c < k` to `row[c]`.
fn reduce_lane_sums(acc: &LaneSums, k: usize, row: &mut [f64]) {
    let lanes = lanes_per_class(k);
    for (sum, lanes) in row.iter_mut().zip(acc.chunks_exact(lanes)).take(k) {
        *sum += lanes.iter().sum::<f64>();
    }
}

/// The class pass over one block of cells of one local class: per global class c (`c < k <=
/// FAST_CLASSES`), the weights `w_j` of the cells whose global class is c are added to the
/// lane sums of c. `under` are the global labels under the cells.
///
/// The sums stay in registers within a block (a compare and a masked add per class and lane)
/// and in `acc` between blocks, where a per-cell update of the confusion table costs a load
/// and a store per cell.
#[inline(always)]
fn class_sums(under: &[u8], w: &[f64], labels: LabelCode, acc: &mut LaneSums) {
    debug_assert!(labels.k <= FAST_CLASSES);
    match labels.k {
        0..=4 => class_sums_fixed::<4, 16>(under, w, labels, acc),
        5..=8 => class_sums_fixed::<8, 16>(under, w, labels, acc),
        _ => class_sums_fixed::<FAST_CLASSES, 8>(under, w, labels, acc),
    }
}

/// The compared cells (informative global label) among the first `n` of a block, counted, and
/// the instance candidates ([`LabelCode::is_candidate`]) as bits.
#[inline(always)]
fn block_masks(
    under: &[u8; BLOCK],
    n: usize,
    labels: LabelCode,
    candidates: &mut CandidateMask,
) -> u32 {
    let (k, class_mask) = (labels.k, labels.class_mask);
    candidates.fill(0);
    let mut compared = 0u32;
    for (word, chunk) in candidates.iter_mut().zip(under[..n.min(BLOCK)].chunks(64)) {
        let (mut informative, mut candidate) = (0u64, 0u64);
        for (j, &g) in chunk.iter().enumerate() {
            informative |= u64::from(((g & class_mask) as usize) < k) << j;
            candidate |= u64::from(labels.is_candidate(g)) << j;
        }
        compared += informative.count_ones();
        *word = candidate;
    }
    compared
}

/// [`block_masks`] with AVX2 byte compares and `movemask`, 32 labels at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn block_masks_avx2(
    under: &[u8; BLOCK],
    n: usize,
    labels: LabelCode,
    candidates: &mut CandidateMask,
) -> u32 {
    use std::arch::x86_64::{
        __m256i, _mm256_and_si256, _mm256_cmpeq_epi8, _mm256_loadu_si256, _mm256_min_epu8,
        _mm256_movemask_epi8, _mm256_set1_epi8,
    };
    let n = n.min(BLOCK);
    // k is in 1..=254: informative <=> class <= k - 1, as unsigned bytes.
    let last_class = _mm256_set1_epi8((labels.k.clamp(1, 255) - 1) as u8 as i8);
    let class_mask = _mm256_set1_epi8(labels.class_mask as i8);
    let mut compared = 0u32;
    for (word_index, (word, labels64)) in candidates
        .iter_mut()
        .zip(under.chunks_exact(64))
        .enumerate()
    {
        let start = word_index * 64;
        if start >= n {
            *word = 0;
            continue;
        }
        let (mut informative, mut high) = (0u64, 0u64);
        for (half, labels32) in labels64.chunks_exact(32).enumerate() {
            // SAFETY: `labels32` holds 32 bytes; the load is unaligned.
            let v = unsafe { _mm256_loadu_si256(labels32.as_ptr().cast::<__m256i>()) };
            let class = _mm256_and_si256(v, class_mask);
            let ok = _mm256_cmpeq_epi8(_mm256_min_epu8(class, last_class), class);
            informative |= u64::from(_mm256_movemask_epi8(ok) as u32) << (32 * half);
            high |= u64::from(_mm256_movemask_epi8(v) as u32) << (32 * half);
        }
        let valid = if n - start >= 64 {
            u64::MAX
        } else {
            (1u64 << (n - start)) - 1
        };
        informative &= valid;
        compared += informative.count_ones();
        // A flagged label is an instance cell (bit 7 set) with an informative class.
        *word = if labels.flagged {
            informative & high
        } else {
            informative
        };
    }
    compared
}

/// [`class_sums_fixed`] with `KC >= k` classes summed in one pass, `LANES` cells at a time (each
/// class has `LANES / 8` independent vector sums, so the additions do not wait on each other).
/// Classes `>= k` (labels without information) are summed too and then ignored.
#[inline(always)]
fn class_sums_fixed<const KC: usize, const LANES: usize>(
    under: &[u8],
    w: &[f64],
    labels: LabelCode,
    acc_out: &mut LaneSums,
) {
    let class_mask = labels.class_mask;
    let n = under.len().min(w.len());
    let (under, w) = (&under[..n], &w[..n]);
    let mut acc = [[0.0f64; LANES]; KC];
    for (acc, stored) in acc.iter_mut().zip(acc_out.chunks_exact(LANES)) {
        acc.copy_from_slice(stored);
    }
    let mut gc = under.chunks_exact(LANES);
    let mut wc = w.chunks_exact(LANES);
    for (g, w) in (&mut gc).zip(&mut wc) {
        for (c, acc) in acc.iter_mut().enumerate() {
            for ((acc, &g), &w) in acc.iter_mut().zip(g).zip(w) {
                *acc += if g & class_mask == c as u8 { w } else { 0.0 };
            }
        }
    }
    for (&g, &w) in gc.remainder().iter().zip(wc.remainder()) {
        if let Some(acc) = acc.get_mut((g & class_mask) as usize) {
            acc[0] += w;
        }
    }
    for (acc, stored) in acc.iter().zip(acc_out.chunks_exact_mut(LANES)) {
        stored.copy_from_slice(acc);
    }
}

/// The class pass of a block ([`block_masks`] and [`class_sums`]), returning the number of
/// compared cells; portable.
#[inline(always)]
fn class_pass(
    under: &[u8; BLOCK],
    w: &[f64],
    labels: LabelCode,
    acc: &mut LaneSums,
    candidates: &mut CandidateMask,
) -> u32 {
    let n = w.len().min(BLOCK);
    let compared = block_masks(under, n, labels, candidates);
    class_sums(&under[..n], w, labels, acc);
    compared
}

/// `class_pass` compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn class_pass_avx2(
    under: &[u8; BLOCK],
    w: &[f64],
    labels: LabelCode,
    acc: &mut LaneSums,
    candidates: &mut CandidateMask,
) -> u32 {
    let n = w.len().min(BLOCK);
    let compared = block_masks_avx2(under, n, labels, candidates);
    class_sums(&under[..n], w, labels, acc);
    compared
}

/// `class_pass` compiled for AVX-512.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
fn class_pass_avx512(
    under: &[u8; BLOCK],
    w: &[f64],
    labels: LabelCode,
    acc: &mut LaneSums,
    candidates: &mut CandidateMask,
) -> u32 {
    let n = w.len().min(BLOCK);
    let compared = block_masks_avx2(under, n, labels, candidates);
    class_sums(&under[..n], w, labels, acc);
    compared
}

/// The hot loop: place every local cell, look up the global cell, accumulate the weighted
/// confusion table `[bank][local class][global class or K = none]`, and collect the compared
/// cells that touch an instance. Returns the number of compared cells.
///
/// The cells come grouped by local class ([`Prepared`]); each block of a class is placed
/// (vectorized), its global labels are gathered into a buffer, and the class pass and the
/// instance pass read that buffer.
#[inline(always)]
fn accumulate<const INSTANCES: bool>(
    global: &GlobalRaster<'_>,
    instances: &[i32],
    prepared: &Prepared,
    pl: &Placement,
    k: usize,
    scratch: &mut Scratch,
) -> u32 {
    let table = k * (k + 1);
    // `GlobalRaster::new` guarantees nx * ny < u32::MAX: inside indices fit and differ from
    // OUTSIDE.
    let labels = global.labels;
    let flagged = global.flagged;
    let code = LabelCode {
        class_mask: if flagged { !INSTANCE_FLAG } else { u8::MAX },
        flagged,
        k,
    };
    let confusion = &mut scratch.confusion[..BANKS * table];
    // A table lookup rather than a comparison: LLVM turns `if g < k` into a branch, which
    // mispredicts on void cells.
    let (column, has_instance) = label_tables(k, flagged);
    // Without flags every compared cell may carry a global instance.
    let all_candidates = !flagged;
    let mut compared = 0u32;
    let mut idx = [OUTSIDE; BLOCK];
    let mut under_block = [VOID_ID; BLOCK];
    let mut candidates: CandidateMask = [0; BLOCK / 64];
    let mut local_instances = prepared.instance_cells.iter().peekable();
    for c in 0..k {
        let (first, last) = match (prepared.class_start.get(c), prepared.class_start.get(c + 1)) {
            (Some(&first), Some(&last)) => (first, last),
            _ => break,
        };
        let row_start = c * (k + 1);
        let mut lane_sums: LaneSums = [0.0; FAST_CLASSES * 16];
        let mut start = first;
        while start < last {
            let end = (start + BLOCK).min(last);
            let len = pl.simd.place_and_gather(
                &prepared.a[start..end],
                &prepared.b[start..end],
                pl,
                labels,
                &mut idx,
                &mut under_block,
            );
            let weights = &prepared.w[start..end];
            if k <= FAST_CLASSES {
                compared += pl.simd.class_pass(
                    &under_block,
                    weights,
                    code,
                    &mut lane_sums,
                    &mut candidates,
                );
            }
            let under = &under_block[..len];
            if k > FAST_CLASSES {
                let rows = &prepared.row[start..end];
                for ((&g, &row), &w) in under.iter().zip(rows).zip(weights) {
                    let col = column[g as usize] as usize;
                    if let Some(acc) = confusion.get_mut(row as usize + col) {
                        *acc += w;
                    }
                    compared += (col < k) as u32;
                }
                if INSTANCES {
                    block_masks(&under_block, len, code, &mut candidates);
                }
            }
            if INSTANCES {
                let slots = &prepared.slot[start..end];
                let local_classes = &prepared.class[start..end];
                // Global instance cells are rare: most words are 0.
                for (word_index, &word) in candidates.iter().enumerate() {
                    let mut bits = word;
                    while bits != 0 {
                        let j = word_index * 64 + bits.trailing_zeros() as usize;
                        bits &= bits - 1;
                        let (Some(&flat), Some(&g), Some(&w), Some(&slot), Some(&local_class)) = (
                            idx.get(j),
                            under.get(j),
                            weights.get(j),
                            slots.get(j),
                            local_classes.get(j),
                        ) else {
                            continue;
                        };
                        let gi = instances.get(flat as usize).copied().unwrap_or(0);
                        if slot != NO_INSTANCE {
                            if let Some(s) = scratch.slot_weight.get_mut(slot as usize) {
                                *s += w;
                            }
                        }
                        if gi > 0 {
                            scratch.global_run.add(
                                &mut scratch.global_weight,
                                u64::from(gi as u32),
                                w,
                                0.0,
                            );
                            if slot != NO_INSTANCE {
                                let vote = if column[g as usize] == local_class {
                                    w
                                } else {
                                    0.0
                                };
                                scratch.pair_run.add(
                                    &mut scratch.pairs,
                                    pair_key(slot, gi),
                                    vote,
                                    w,
                                );
                            }
                        }
                    }
                }
                // Local instance cells inside the window over a global cell without an
                // instance (informative or not: the instance union covers the local
                // instance's footprint):
                while let Some(&&j) = local_instances.peek() {
                    let j = j as usize;
                    if j >= end {
                        break;
                    }
                    local_instances.next();
                    let (flat, g) = (idx[j - start], under[j - start]);
                    let valid = (column[g as usize] as usize) < k;
                    let handled = has_instance[g as usize] || (all_candidates && valid);
                    if flat != OUTSIDE && !handled {
                        if let Some(s) = scratch.slot_weight.get_mut(prepared.slot[j] as usize) {
                            *s += prepared.w[j];
                        }
                    }
                }
            }
            start = end;
        }
        if k <= FAST_CLASSES {
            // Bank 0 only: the local class's sums are added once.
            reduce_lane_sums(&lane_sums, k, &mut confusion[row_start..row_start + k]);
        }
    }
    if INSTANCES {
        scratch.global_run.flush(&mut scratch.global_weight);
        scratch.pair_run.flush(&mut scratch.pairs);
    }
    compared
}

/// The class metric from the banked confusion table; `sums` is scratch of length `3 K`.
fn class_metric(confusion: &[f64], k: usize, metric: ClassMetric, sums: &mut [f64]) -> f64 {
    let table = k * (k + 1);
    sums.fill(0.0);
    let (local, rest) = sums.split_at_mut(k);
    let (global, inter) = rest.split_at_mut(k);
    for bank in confusion.chunks_exact(table).take(BANKS) {
        for (c, row) in bank.chunks_exact(k + 1).enumerate() {
            // row[k] holds the cells without global information: not compared.
            for (g, v) in row[..k].iter().enumerate() {
                local[c] += v;
                global[g] += v;
            }
            inter[c] += row[c];
        }
    }
    match metric {
        ClassMetric::Accuracy => {
            let total: f64 = local.iter().sum();
            if total > 0.0 {
                (inter.iter().sum::<f64>() / total).clamp(0.0, 1.0)
            } else {
                0.0
            }
        }
        ClassMetric::MeanIoU | ClassMetric::Cosine => {
            let mut sum = 0.0;
            let mut n = 0usize;
            for ((l, g), i) in local.iter().zip(global.iter()).zip(inter.iter()) {
                let union = l + g - i;
                if union > 0.0 {
                    n += 1;
                    sum += if metric == ClassMetric::MeanIoU {
                        i / union
                    } else {
                        let denom = (l * g).sqrt();
                        if denom > 0.0 {
                            i / denom
                        } else {
                            0.0
                        }
                    };
                }
            }
            if n > 0 {
                (sum / n as f64).clamp(0.0, 1.0)
            } else {
                0.0
            }
        }
    }
}

/// mIoU_L and the number of matched local instances, from the instance sums of one particle.
fn instance_metric(scratch: &mut Scratch, mean: InstanceMean) -> (f64, u32) {
    let Scratch {
        slot_weight,
        global_weight,
        pairs,
        best,
        ..
    } = scratch;
    let observed = slot_weight.iter().filter(|s| **s > 0.0).count() as u32;
    if pairs.used.is_empty() {
        return (0.0, 0);
    }
    best.fill((0.0, 0, 0.0));
    for (key, [votes, both]) in pairs.entries() {
        let (slot, m) = ((key >> 32) as usize, key as u32 as i32);
        if let Some(b) = best.get_mut(slot) {
            // Largest vote wins; ties go to the smaller global id (independent of the
            // table's order).
            if votes > b.0 || (votes == b.0 && votes > 0.0 && m < b.1) {
                *b = (votes, m, both);
            }
        }
    }
    let mut iou_sum = 0.0;
    let mut matched = 0u32;
    for (slot, &(votes, m, both)) in best.iter().enumerate() {
        if votes <= 0.0 {
            continue;
        }
        let s_l = slot_weight.get(slot).copied().unwrap_or(0.0);
        let g_m = global_weight.get(u64::from(m as u32))[0];
        let union = s_l + g_m - both;
        if union > 0.0 {
            iou_sum += (votes / union).clamp(0.0, 1.0);
        }
        matched += 1;
    }
    let denominator = match mean {
        InstanceMean::Matched => matched,
        // A matched instance has a compared cell inside the window, so observed >= matched.
        InstanceMean::Observed => observed.max(matched),
    };
    if denominator == 0 {
        (0.0, matched)
    } else {
        ((iou_sum / f64::from(denominator)).clamp(0.0, 1.0), matched)
    }
}

/// `ln w` from the class metric and mIoU_L.
fn combine(class_score: f64, instance_score: f64, opts: &ScoringOptions) -> f64 {
    match (opts.regularizer, opts.use_instances) {
        (Some(r), false) => r * class_score,
        (Some(r), true) => log_add_exp(r * class_score, r * instance_score),
        (None, false) => class_score.ln(),
        (None, true) => (class_score + instance_score).ln(),
    }
}

/// `ln(e^a + e^b)` without overflow.
pub fn log_add_exp(a: f64, b: f64) -> f64 {
    let (hi, lo) = if a >= b { (a, b) } else { (b, a) };
    if hi == f64::NEG_INFINITY {
        return f64::NEG_INFINITY;
    }
    hi + (lo - hi).exp().ln_1p()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn opts(metric: ClassMetric) -> ScoringOptions {
        ScoringOptions {
            num_classes: 4,
            metric,
            regularizer: None,
            use_uncertainty: false,
            uncertainty_eps: 1e-3,
            use_instances: false,
            instance_mean: InstanceMean::Matched,
        }
    }

    /// A 10 x 6 map at 1 m: row 0..2 drivable (0), row 3 marking (1), rest void; a sign (2)
    /// with instance 7 at cells (ix 8, iy 4) and (9, 4).
    fn small_map() -> (Vec<u8>, Vec<i32>) {
        let (nx, ny) = (10, 6);
        let mut classes = vec![VOID_ID; nx * ny];
        let mut inst = vec![0; nx * ny];
        for iy in 0..3 {
            for ix in 0..nx {
                classes[iy * nx + ix] = 0;
            }
        }
        for ix in 0..nx {
            classes[3 * nx + ix] = 1;
        }
        for ix in [8, 9] {
            classes[4 * nx + ix] = 2;
            inst[4 * nx + ix] = 7;
        }
        (classes, inst)
    }

    /// The local map equals the global map's informative cells, centers relative to (0, 0).
    fn local_from(
        classes: &[u8],
        inst: &[i32],
        nx: usize,
    ) -> (Vec<f64>, Vec<u8>, Vec<f32>, Vec<i32>) {
        let mut xy = Vec::new();
        let mut c = Vec::new();
        let mut u = Vec::new();
        let mut li = Vec::new();
        for (i, &cl) in classes.iter().enumerate() {
            if cl != VOID_ID {
                xy.push((i % nx) as f64 + 0.5);
                xy.push((i / nx) as f64 + 0.5);
                c.push(cl);
                u.push(0.5);
                li.push(if inst[i] > 0 { 3 } else { 0 });
            }
        }
        (xy, c, u, li)
    }

    #[test]
    fn perfect_alignment_scores_one() {
        let (classes, inst) = small_map();
        let g = GlobalRaster::new(&classes, Some(&inst), false, 0, 0, 10, 6, 1.0).unwrap();
        let (xy, c, u, li) = local_from(&classes, &inst, 10);
        let local = LocalCells {
            xy: &xy,
            classes: &c,
            uncertainty: &u,
            instances: &li,
        };
        for metric in [
            ClassMetric::MeanIoU,
            ClassMetric::Cosine,
            ClassMetric::Accuracy,
        ] {
            let mut o = opts(metric);
            o.use_instances = true;
            o.use_uncertainty = true;
            let s = score_particles(&g, &local, &[0.0, 0.0, 0.0], &o).unwrap();
            assert!((s.class_score[0] - 1.0).abs() < 1e-12, "{metric:?}");
            assert!((s.instance_score[0] - 1.0).abs() < 1e-12);
            assert_eq!(s.matched_instances[0], 1);
            assert_eq!(s.compared_cells[0], c.len() as u32);
            assert!((s.log_weight[0] - 2.0_f64.ln()).abs() < 1e-12);
        }
    }

    #[test]
    fn shifted_local_map_loses_overlap() {
        let (classes, inst) = small_map();
        let g = GlobalRaster::new(&classes, Some(&inst), false, 0, 0, 10, 6, 1.0).unwrap();
        let (xy, c, u, li) = local_from(&classes, &inst, 10);
        let local = LocalCells {
            xy: &xy,
            classes: &c,
            uncertainty: &u,
            instances: &li,
        };
        let mut o = opts(ClassMetric::MeanIoU);
        o.regularizer = Some(10.0);
        let s = score_particles(&g, &local, &[0.0, 0.0, 0.0, 0.0, 1.0, 0.0], &o).unwrap();
        assert!(s.class_score[1] < s.class_score[0]);
        assert!(s.log_weight[1] < s.log_weight[0]);
        assert!((s.log_weight[0] - 10.0).abs() < 1e-12);
    }

    #[test]
    fn far_away_particle_compares_nothing() {
        let (classes, inst) = small_map();
        let g = GlobalRaster::new(&classes, Some(&inst), false, 0, 0, 10, 6, 1.0).unwrap();
        let (xy, c, u, li) = local_from(&classes, &inst, 10);
        let local = LocalCells {
            xy: &xy,
            classes: &c,
            uncertainty: &u,
            instances: &li,
        };
        let s = score_particles(
            &g,
            &local,
            &[1e6, -1e6, 0.3, f64::NAN, 0.0, 0.0],
            &opts(ClassMetric::MeanIoU),
        )
        .unwrap();
        assert_eq!(s.compared_cells, vec![0, 0]);
        assert_eq!(s.log_weight, vec![f64::NEG_INFINITY, f64::NEG_INFINITY]);
    }

    #[test]
    fn empty_local_map_and_bad_shapes() {
        let (classes, inst) = small_map();
        let g = GlobalRaster::new(&classes, Some(&inst), false, 0, 0, 10, 6, 1.0).unwrap();
        let local = LocalCells {
            xy: &[],
            classes: &[],
            uncertainty: &[],
            instances: &[],
        };
        let mut o = opts(ClassMetric::MeanIoU);
        o.regularizer = Some(10.0);
        let s = score_particles(&g, &local, &[0.0, 0.0, 0.0], &o).unwrap();
        assert_eq!(s.log_weight, vec![0.0]);
        assert!(score_particles(&g, &local, &[0.0, 0.0], &o).is_err());
        assert!(GlobalRaster::new(&classes, None, false, 0, 0, 9, 6, 1.0).is_err());
        assert!(GlobalRaster::new(&classes, Some(&inst[1..]), false, 0, 0, 10, 6, 1.0).is_err());
        assert!(GlobalRaster::new(&classes, None, false, 0, 0, 10, 6, 0.0).is_err());
        let bad = LocalCells {
            xy: &[0.0, 0.0],
            classes: &[0, 1],
            uncertainty: &[0.5],
            instances: &[0],
        };
        assert!(score_particles(&g, &bad, &[0.0, 0.0, 0.0], &o).is_err());
        o.num_classes = 0;
        assert!(score_particles(&g, &local, &[0.0, 0.0, 0.0], &o).is_err());
    }

    #[test]
    fn pack_labels_sets_the_flag_only_on_informative_instance_cells() {
        let classes = [0u8, 2, 2, VOID_ID, 200, 5];
        let inst = [0, 4, 0, 9, 1, 3];
        let mut out = [0u8; 6];
        pack_labels(&classes, &inst, 4, &mut out).unwrap();
        assert_eq!(out, [0, 2 | INSTANCE_FLAG, 2, VOID_ID, VOID_ID, 5]);
        assert!(pack_labels(&classes, &inst, 128, &mut out).is_err());
        assert!(pack_labels(&classes, &inst[1..], 4, &mut out).is_err());
        let g = GlobalRaster::new(&out, Some(&inst), true, 0, 0, 6, 1, 1.0).unwrap();
        let local = LocalCells {
            xy: &[],
            classes: &[],
            uncertainty: &[],
            instances: &[],
        };
        let mut o = opts(ClassMetric::MeanIoU);
        o.num_classes = 200;
        assert!(score_particles(&g, &local, &[0.0, 0.0, 0.0], &o).is_err());
    }

    #[test]
    fn unmatched_instances_count_only_in_the_observed_mean() {
        // Global: a sign (id 7) at ix 8..9, iy 4. Local: the same sign (local id 3) and a
        // second local sign (id 5) over void (row 5 is void in the map).
        let (classes, inst) = small_map();
        let g = GlobalRaster::new(&classes, Some(&inst), false, 0, 0, 10, 6, 1.0).unwrap();
        let (mut xy, mut c, mut u, mut li) = local_from(&classes, &inst, 10);
        xy.extend([3.5, 5.5]);
        c.push(2);
        u.push(0.5);
        li.push(5);
        let local = LocalCells {
            xy: &xy,
            classes: &c,
            uncertainty: &u,
            instances: &li,
        };
        let mut o = opts(ClassMetric::MeanIoU);
        o.use_instances = true;
        let matched = score_particles(&g, &local, &[0.0, 0.0, 0.0], &o).unwrap();
        o.instance_mean = InstanceMean::Observed;
        let observed = score_particles(&g, &local, &[0.0, 0.0, 0.0], &o).unwrap();
        assert_eq!(matched.matched_instances, vec![1]);
        assert!((matched.instance_score[0] - 1.0).abs() < 1e-12);
        assert!((observed.instance_score[0] - 0.5).abs() < 1e-12);
        assert!(InstanceMean::parse("all").is_err());
    }

    #[test]
    fn instance_union_covers_the_local_footprint() {
        // Local sign cells shifted by one cell: one of the two lands on the global sign, the
        // other on void. I = 1, S_l = 2 (void cell included), G_m = 1, B = 1: IoU = 1/2.
        let (classes, inst) = small_map();
        let g = GlobalRaster::new(&classes, Some(&inst), false, 0, 0, 10, 6, 1.0).unwrap();
        let xy = [7.5, 4.5, 8.5, 4.5];
        let local = LocalCells {
            xy: &xy,
            classes: &[2, 2],
            uncertainty: &[0.5, 0.5],
            instances: &[1, 1],
        };
        let mut o = opts(ClassMetric::MeanIoU);
        o.use_instances = true;
        let s = score_particles(&g, &local, &[0.0, 0.0, 0.0], &o).unwrap();
        assert_eq!(s.matched_instances, vec![1]);
        assert!(
            (s.instance_score[0] - 0.5).abs() < 1e-12,
            "{:?}",
            s.instance_score
        );
        assert_eq!(s.compared_cells, vec![1]);
    }

    #[test]
    fn log_add_exp_is_stable() {
        assert!((log_add_exp(1000.0, 1000.0) - (1000.0 + 2f64.ln())).abs() < 1e-9);
        assert_eq!(
            log_add_exp(f64::NEG_INFINITY, f64::NEG_INFINITY),
            f64::NEG_INFINITY
        );
        assert!((log_add_exp(0.0, f64::NEG_INFINITY)).abs() < 1e-15);
    }

    /// Every vector unit gives the same bits: the class sums add in the same order and the
    /// placement has no fused multiply-add. Large enough that classes span several blocks.
    #[test]
    fn every_vector_unit_gives_identical_scores() {
        let mut rng = crate::localization::rng::Pcg64::new(11);
        let (nx, ny) = (90usize, 70usize);
        for k in [3usize, 4, 7, 12, 20, 130] {
            let classes: Vec<u8> = (0..nx * ny)
                .map(|_| {
                    let r = rng.next_below(k as u64 + 2) as u8;
                    if r as usize >= k {
                        VOID_ID
                    } else {
                        r
                    }
                })
                .collect();
            let inst: Vec<i32> = (0..nx * ny)
                .map(|i| {
                    if (i / 3) % 4 == 0 {
                        (i / 9) as i32 % 50
                    } else {
                        0
                    }
                })
                .collect();
            let mut packed = vec![0u8; nx * ny];
            let flagged = k <= 127;
            if flagged {
                pack_labels(&classes, &inst, k, &mut packed).unwrap();
            } else {
                packed.copy_from_slice(&classes);
            }
            let g =
                GlobalRaster::new(&packed, Some(&inst), flagged, -40, -30, nx, ny, 0.3).unwrap();
            let m = 2500;
            let xy: Vec<f64> = (0..m)
                .flat_map(|j| [(j % 50) as f64 * 0.3 - 7.4, (j / 50) as f64 * 0.3 - 7.4])
                .collect();
            let lc: Vec<u8> = (0..m)
                .map(|_| {
                    let r = rng.next_below(2 * k as u64) as usize;
                    r.saturating_sub(k) as u8
                })
                .collect();
            let lu: Vec<f32> = (0..m).map(|_| rng.next_f64() as f32).collect();
            let li: Vec<i32> = (0..m).map(|_| rng.next_below(6) as i32).collect();
            let local = LocalCells {
                xy: &xy,
                classes: &lc,
                uncertainty: &lu,
                instances: &li,
            };
            let particles: Vec<f64> = (0..8)
                .flat_map(|_| {
                    [
                        rng.next_f64() * 10.0 - 6.0,
                        rng.next_f64() * 10.0 - 4.0,
                        rng.next_f64() * 6.0 - 3.0,
                    ]
                })
                .collect();
            for (metric, unc, instances) in [
                (ClassMetric::MeanIoU, true, true),
                (ClassMetric::Cosine, false, true),
                (ClassMetric::Accuracy, true, false),
            ] {
                let mut o = opts(metric);
                o.num_classes = k;
                o.use_uncertainty = unc;
                o.use_instances = instances;
                o.regularizer = Some(10.0);
                let all = Simd::available();
                let reference = score_particles_with(&g, &local, &particles, &o, all[0]).unwrap();
                assert!(reference.compared_cells.iter().any(|&c| c > 1000));
                for &simd in &all[1..] {
                    let s = score_particles_with(&g, &local, &particles, &o, simd).unwrap();
                    assert_eq!(s, reference, "{simd:?}, k = {k}, {metric:?}");
                }
            }
        }
    }

    #[test]
    fn offset_fraction_does_not_depend_on_the_window_origin() {
        // a - origin rounds for these (the offset is larger than a): the fraction must not.
        for &a in &[
            0.1f64,
            123.456_789_012_345,
            -0.3,
            -7.25e-9,
            2.5e7 + 1.0 / 3.0,
            1e15 + 0.5,
        ] {
            let (i0, f0) = split_offset(a, 0);
            for origin in [-3_000_000i64, -17, 1, 999_999] {
                let (i, f) = split_offset(a, origin);
                assert_eq!(f.to_bits(), f0.to_bits(), "a = {a}, origin = {origin}");
                let expected = a.floor() as i64 - origin;
                if expected.abs() <= MAX_OFFSET_CELLS as i64 {
                    assert_eq!(i as i64, expected, "a = {a}, origin = {origin}");
                }
                let _ = i0;
            }
        }
        assert_eq!(split_offset(1e300, 0), (MAX_OFFSET_CELLS as i32, 0.0));
        assert_eq!(split_offset(-1e300, 0), (-(MAX_OFFSET_CELLS as i32), 0.0));
        assert_eq!(
            split_offset(5.5, -(1 << 40)),
            (MAX_OFFSET_CELLS as i32, 0.0)
        );
        assert_eq!(split_offset(5.5, i64::MIN), (MAX_OFFSET_CELLS as i32, 0.0));
        assert_eq!(
            split_offset(-5.5, i64::MAX),
            (-(MAX_OFFSET_CELLS as i32), 0.0)
        );
    }

    /// A window of a map and a smaller window of the same map (another origin) that still holds
    /// every placed cell score every particle bit for bit the same.
    #[test]
    fn a_window_holding_every_placed_cell_scores_the_same() {
        let mut rng = crate::localization::rng::Pcg64::new(7);
        let (nx, ny) = (90usize, 70usize);
        let classes: Vec<u8> = (0..nx * ny)
            .map(|_| match rng.next_below(6) {
                4 | 5 => VOID_ID,
                c => c as u8,
            })
            .collect();
        let inst: Vec<i32> = (0..nx * ny).map(|_| rng.next_below(3) as i32).collect();
        let res = 0.1;
        // the whole map starts at cell (-40, -30): world x in [-4.0, 5.0), y in [-3.0, 4.0)
        let (ix0, iy0) = (-40i64, -30i64);
        let whole = GlobalRaster::new(&classes, Some(&inst), false, ix0, iy0, nx, ny, res).unwrap();
        // local cells within 0.6 m of the vehicle, particles in [0.2, 1.0) x [0.5, 1.3): every
        // placed cell lies in cells [-5, 17) x [-2, 20); the crop is [-7, 19) x [-4, 22)
        let (cx0, cy0, cnx, cny) = (-7i64, -4i64, 26usize, 26usize);
        let mut crop_c = vec![VOID_ID; cnx * cny];
        let mut crop_i = vec![0i32; cnx * cny];
        for r in 0..cny {
            for c in 0..cnx {
                let (gr, gc) = ((cy0 - iy0) as usize + r, (cx0 - ix0) as usize + c);
                crop_c[r * cnx + c] = classes[gr * nx + gc];
                crop_i[r * cnx + c] = inst[gr * nx + gc];
            }
        }
        let crop =
            GlobalRaster::new(&crop_c, Some(&crop_i), false, cx0, cy0, cnx, cny, res).unwrap();
        let m = 300;
        let xy: Vec<f64> = (0..2 * m).map(|_| (rng.next_f64() - 0.5) * 0.84).collect();
        let lc: Vec<u8> = (0..m).map(|_| rng.next_below(4) as u8).collect();
        let lu: Vec<f32> = (0..m).map(|_| rng.next_f64() as f32).collect();
        let li: Vec<i32> = (0..m).map(|_| rng.next_below(3) as i32).collect();
        let local = LocalCells {
            xy: &xy,
            classes: &lc,
            uncertainty: &lu,
            instances: &li,
        };
        let particles: Vec<f64> = (0..500)
            .flat_map(|_| {
                let x = 0.2 + rng.next_f64() * 0.8;
                let y = 0.5 + rng.next_f64() * 0.8;
                [x, y, (rng.next_f64() - 0.5) * 7.0]
            })
            .collect();
        let mut o = opts(ClassMetric::MeanIoU);
        o.use_uncertainty = true;
        o.use_instances = true;
        o.regularizer = Some(10.0);
        let a = score_particles(&whole, &local, &particles, &o).unwrap();
        let b = score_particles(&crop, &local, &particles, &o).unwrap();
        assert!(a.compared_cells.iter().all(|&c| c > 100));
        assert!(a.matched_instances.iter().any(|&c| c > 0));
        assert!(a == b, "the crop scores differently");
    }

    proptest! {
        #[test]
        fn scores_stay_in_unit_interval(seed in 0u64..1000, yaw in -4.0..4.0f64,
                                        x in -3.0..3.0f64, y in -3.0..3.0f64,
                                        unc in any::<bool>(), inst in any::<bool>()) {
            let mut rng = crate::localization::rng::Pcg64::new(seed);
            let (nx, ny) = (12usize, 9usize);
            let classes: Vec<u8> = (0..nx * ny).map(|_| {
                let r = rng.next_below(6) as u8; if r >= 4 { VOID_ID } else { r }
            }).collect();
            let inst_g: Vec<i32> = (0..nx * ny).map(|_| rng.next_below(3) as i32).collect();
            let m = 40;
            let xy: Vec<f64> = (0..2 * m).map(|_| rng.next_f64() * 8.0 - 4.0).collect();
            let lc: Vec<u8> = (0..m).map(|_| rng.next_below(4) as u8).collect();
            let lu: Vec<f32> = (0..m).map(|_| rng.next_f64() as f32).collect();
            let li: Vec<i32> = (0..m).map(|_| rng.next_below(3) as i32).collect();
            let g = GlobalRaster::new(&classes, Some(&inst_g), false, -3, -2, nx, ny, 0.7).unwrap();
            let mut packed = vec![0u8; nx * ny];
            pack_labels(&classes, &inst_g, 4, &mut packed).unwrap();
            let gp = GlobalRaster::new(&packed, Some(&inst_g), true, -3, -2, nx, ny, 0.7).unwrap();
            let local = LocalCells { xy: &xy, classes: &lc, uncertainty: &lu, instances: &li };
            for metric in [ClassMetric::MeanIoU, ClassMetric::Cosine, ClassMetric::Accuracy] {
                let mut o = opts(metric);
                o.use_uncertainty = unc;
                o.use_instances = inst;
                let s = score_particles(&g, &local, &[x, y, yaw], &o).unwrap();
                prop_assert!((0.0..=1.0).contains(&s.class_score[0]));
                prop_assert!((0.0..=1.0).contains(&s.instance_score[0]));
                prop_assert!(s.compared_cells[0] as usize <= m);
                prop_assert!(!s.log_weight[0].is_nan());
                // Packed labels are only a lookup hint: the same scores, up to the order in
                // which the instance sums are added.
                let sp = score_particles(&gp, &local, &[x, y, yaw], &o).unwrap();
                prop_assert_eq!(&s.compared_cells, &sp.compared_cells);
                prop_assert_eq!(&s.matched_instances, &sp.matched_instances);
                prop_assert!((s.class_score[0] - sp.class_score[0]).abs() < 1e-12);
                prop_assert!((s.instance_score[0] - sp.instance_score[0]).abs() < 1e-12);
                prop_assert!((s.log_weight[0] - sp.log_weight[0]).abs() < 1e-12
                             || s.log_weight[0] == sp.log_weight[0]);
            }
        }
    }
}
