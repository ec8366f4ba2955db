"""Uncertainty-aware panoptic particle-filter localization (SPEC 4, 5).

- :class:`GlobalMap`, :class:`LocalMap`: the compared maps as plain arrays;
  :class:`SparseGlobalMap`: a global map kept as its cells, scored in windows around the
  particles (memory grows with the observed cells, not the bounding box);
  :class:`TileStoreGlobalMap`: the same read window by window from a tile store;
- :func:`score_particles`, :class:`ScoringOptions`: the particle weights (Rust);
- :class:`ParticleFilter`: motion update, weights, estimate, resampling, KLD, injection;
- :class:`Localizer`: a whole dataset (local maps from :func:`uplam.mapping.build_local_map`);
- :func:`simulate_odometry`, :mod:`uplam.localization.errors`: the evaluation protocol.
"""

from uplam.localization.ablations import ABLATIONS, ablation_config
from uplam.localization.errors import (
    ErrorSummary,
    FrameErrors,
    SeedAggregate,
    aggregate_over_seeds,
    frame_errors,
    summarize,
)
from uplam.localization.estimate import PoseEstimate, estimate_pose
from uplam.localization.filter import (
    LOW_OVERLAP_FRACTION,
    FilterStats,
    ParticleFilter,
    UpdateInfo,
)
from uplam.localization.localizer import LocalizationRun, Localizer
from uplam.localization.maps import GlobalMap, LocalMap
from uplam.localization.motion import MotionModel
from uplam.localization.odometry import Odometry, planar_increments, simulate_odometry
from uplam.localization.resampling import effective_sample_size, resample_indices
from uplam.localization.scoring import ParticleScores, ScoringOptions, score_particles
from uplam.localization.sparse_map import SparseGlobalMap
from uplam.localization.store_map import TileStoreGlobalMap
from uplam.localization.windowed_map import WindowedGlobalMap

__all__ = [
    "ABLATIONS",
    "LOW_OVERLAP_FRACTION",
    "ErrorSummary",
    "FilterStats",
    "FrameErrors",
    "GlobalMap",
    "LocalMap",
    "LocalizationRun",
    "Localizer",
    "MotionModel",
    "Odometry",
    "ParticleFilter",
    "ParticleScores",
    "PoseEstimate",
    "ScoringOptions",
    "SeedAggregate",
    "SparseGlobalMap",
    "TileStoreGlobalMap",
    "UpdateInfo",
    "WindowedGlobalMap",
    "ablation_config",
    "aggregate_over_seeds",
    "effective_sample_size",
    "estimate_pose",
    "frame_errors",
    "planar_increments",
    "resample_indices",
    "score_particles",
    "simulate_odometry",
    "summarize",
]
