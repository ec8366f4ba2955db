"""Configuration of ``uplam demo`` (``demo`` section): the second pass and the quick mode.

The demo builds its map from the drive of ``simulation`` (the mapping drive) and localizes
on a second pass through the same town (the localization drive): the same town and route
(``simulation.seed``), fresh LiDAR / image / perception noise (``sensor_seed`` =
``simulation.seed + localization_sensor_seed_offset``) and poses sampled
``localization_time_offset_s`` later, so that no localization pose equals a mapping pose.
Localization seeds come from ``evaluation.seeds``.
"""

from __future__ import annotations

from pydantic import Field

from uplam.config.base import ConfigModel


class DemoConfig(ConfigModel):
    """``uplam demo``: the localization drive and the reduced settings of ``--quick``."""

    localization_sensor_seed_offset: int = Field(
        1000, ge=1, description="sensor_seed of the second pass = simulation.seed + this"
    )
    localization_time_offset_s: float = Field(
        0.05, ge=0.0, description="second pass sampled this much later (half a 10 Hz frame)"
    )
    perception_every: int = Field(
        1, ge=1, description="pixel metrics (Table II) on every n-th frame of the mapping drive"
    )
    particle_snapshots: int = Field(
        6, ge=1, le=50, description="frames whose particle cloud Fig. 1 draws"
    )
    quick_frames: int = Field(60, ge=5, description="--quick: frames per drive (6 s at 10 Hz)")
    quick_particles: int = Field(50, ge=1, description="--quick: localization.num_particles")
    quick_seeds: int = Field(1, ge=1, description="--quick: the first n of evaluation.seeds")
