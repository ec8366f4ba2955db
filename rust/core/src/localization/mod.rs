//! Particle-filter localization kernels (SPEC 4): particle scoring against a global panoptic
//! raster, resampling, KLD-adaptive resampling.
//!
//! Poses are SE(2) `(x, y, yaw)` in meters and radians, world <- vehicle, stored as flat
//! row-major `(P, 3)` float64 buffers. The orchestration of the filter (motion model, weight
//! bookkeeping in log space, estimate) lives in Python (`uplam.localization`) and calls these
//! kernels with the GIL released.

pub mod kld;
pub mod resampling;
pub mod rng;
pub mod scoring;

pub use kld::{check_bound_parameters, kld_required_particles, kld_sample_size, KldOptions};
pub use resampling::{copy_counts, resample_indices, ResamplingMethod, MAX_DRAWS};
pub use rng::Pcg64;
pub use scoring::{
    pack_labels, score_particles, ClassMetric, GlobalRaster, InstanceMean, LocalCells,
    ParticleScores, ScoringOptions, INSTANCE_FLAG, VOID_ID,
};
