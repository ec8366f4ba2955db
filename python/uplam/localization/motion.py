"""Motion update of the particles from an odometry increment.

An increment ``(dx, dy, dyaw)`` is the motion between two frames in the vehicle frame of the
earlier one (meters, radians): the pose moves by ``(dx, dy)`` along its own axes and turns by
``dyaw`` (``uplam.geometry.compose_se2``). Each particle draws its own increment with
independent Gaussian noise per component, ``sigma_i = relative_sigma[i] * |d_i| + floor_i``
(:class:`uplam.config.MotionNoiseConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uplam.config.localization import MotionNoiseConfig
from uplam.geometry.poses import compose_se2


@dataclass(frozen=True)
class MotionModel:
    """relative_sigma: (3,) sigma / |increment| for dx, dy, dyaw; min_sigma_xy_m and
    min_sigma_yaw_rad: per-step floors of sigma."""

    relative_sigma: tuple[float, float, float] = (0.25, 0.25, 0.25)
    min_sigma_xy_m: float = 0.02
    min_sigma_yaw_rad: float = 0.002

    @classmethod
    def from_config(cls, config: MotionNoiseConfig) -> MotionModel:
        sx, sy, syaw = config.relative_sigma
        return cls((sx, sy, syaw), config.min_sigma_xy_m, config.min_sigma_yaw_rad)

    def sigmas(self, delta: np.ndarray) -> np.ndarray:
        """(3,) noise sigma of each component for the increment ``delta``."""
        rel = np.asarray(self.relative_sigma, dtype=np.float64)
        floor = np.array([self.min_sigma_xy_m, self.min_sigma_xy_m, self.min_sigma_yaw_rad])
        return rel * np.abs(delta) + floor

    def apply(
        self, particles: np.ndarray, delta: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """(P, 3) particles moved by ``delta`` (3,) with per-particle noise; a new array."""
        d = np.asarray(delta, dtype=np.float64)
        noisy = d + rng.normal(size=particles.shape) * self.sigmas(d)
        return compose_se2(particles, noisy)
