"""Sub-sections of the particle-filter configuration (``localization.motion``, ``.kld``,
``.injection``); the section itself is :class:`uplam.config.models.LocalizationConfig`.

Units are in the field names (``_m`` meters, ``_rad`` radians).
"""

from __future__ import annotations

from pydantic import Field, model_validator

from uplam.config.base import ConfigModel


class MotionNoiseConfig(ConfigModel):
    """Per-particle noise of the motion update.

    Each particle moves by the odometry increment ``(dx, dy, dyaw)`` (vehicle frame of the
    previous pose) plus Gaussian noise with ``sigma_i = relative_sigma[i] * |d_i| + floor_i``
    per component, the floor being ``min_sigma_xy_m`` for dx and dy and ``min_sigma_yaw_rad``
    for dyaw. ``relative_sigma = 0.25`` is the noise of SPEC 5 (the paper randomizes every
    particle's motion with the odometry's noise). The floors are beyond the paper: without them,
    a drive with zero lateral and angular motion would never diffuse the particles sideways or
    in yaw; set them to 0 for the paper's model.
    """

    relative_sigma: tuple[float, float, float] = Field(
        (0.25, 0.25, 0.25), description="sigma / |increment| for dx, dy, dyaw"
    )
    min_sigma_xy_m: float = Field(0.02, ge=0, description="per-step floor of sigma (dx, dy)")
    min_sigma_yaw_rad: float = Field(0.002, ge=0, description="per-step floor of sigma (dyaw)")

    @model_validator(mode="after")
    def _non_negative(self) -> MotionNoiseConfig:
        if any(not (s >= 0) for s in self.relative_sigma):
            raise ValueError(f"relative_sigma: must be >= 0, got {self.relative_sigma}")
        return self


class KldConfig(ConfigModel):
    """KLD-adaptive particle count (Fox 2003); off by default (the paper keeps N fixed)."""

    enabled: bool = False
    epsilon: float = Field(0.05, gt=0, description="bound on the KL distance")
    z: float = Field(3.0, gt=0, description="upper standard-normal quantile (3: delta ~ 0.13 %)")
    bin_xy_m: float = Field(0.5, gt=0, description="histogram bin edge in x and y")
    bin_yaw_rad: float = Field(0.1745, gt=0, description="histogram bin width in yaw (10 deg)")
    min_particles: int = Field(50, ge=1)
    max_particles: int = Field(10_000, ge=1)

    @model_validator(mode="after")
    def _bounds(self) -> KldConfig:
        if self.min_particles > self.max_particles:
            raise ValueError(
                f"min_particles ({self.min_particles}) > max_particles ({self.max_particles})"
            )
        return self


class InjectionConfig(ConfigModel):
    """Random-particle injection (augmented MCL, Thrun et al. 2005, table 8.3); off by default.

    ``w_slow`` and ``w_fast`` are exponential averages of the mean particle likelihood; at each
    resampling a particle is replaced by a uniformly random pose on the informative cells of
    the global map with probability ``min(max_fraction, max(0, 1 - w_fast / w_slow))``.
    """

    enabled: bool = False
    alpha_slow: float = Field(0.01, gt=0, le=1)
    alpha_fast: float = Field(0.2, gt=0, le=1)
    max_fraction: float = Field(0.5, ge=0, le=1, description="cap on the injected share")

    @model_validator(mode="after")
    def _ordered(self) -> InjectionConfig:
        if self.alpha_slow >= self.alpha_fast:
            raise ValueError(
                f"alpha_slow ({self.alpha_slow}) must be < alpha_fast ({self.alpha_fast})"
            )
        return self
