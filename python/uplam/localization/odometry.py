"""Simulated odometry (SPEC 5): noisy velocities from ground-truth motion.

For consecutive ground-truth poses ``T_i`` (world <- vehicle) the motion ``T_i^-1 T_{i+1}``
gives the planar increment ``(dx, dy, dyaw)`` in the vehicle frame of frame ``i`` and, with
``dt = t_{i+1} - t_i``, the velocities ``v = (v_x, v_y, v_yaw) = increment / dt``. Each
component gets independent Gaussian noise with ``sigma_i = relative_sigma * |v_i|`` (0.25 by
default, ``OdometryConfig.relative_sigma``); the noisy increment is ``v_noisy * dt``.
Applying the noiseless increments with :func:`uplam.geometry.compose_se2` reproduces the planar
ground-truth trajectory exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uplam._validation import as_seed
from uplam.geometry.poses import relative_pose, se2_from_se3


@dataclass(frozen=True, eq=False)
class Odometry:
    """N - 1 motions between N frames.

    velocities: (N-1, 3) float64 noisy (v_x, v_y, v_yaw) in m/s and rad/s, vehicle frame of
    the earlier frame; true_velocities: (N-1, 3) the noiseless ones; dt: (N-1,) seconds.
    """

    velocities: np.ndarray
    true_velocities: np.ndarray
    dt: np.ndarray

    def __len__(self) -> int:
        return int(self.dt.shape[0])

    @property
    def increments(self) -> np.ndarray:
        """(N-1, 3) noisy (dx, dy, dyaw) = velocities * dt (meters, radians)."""
        return self.velocities * self.dt[:, None]

    @property
    def true_increments(self) -> np.ndarray:
        return self.true_velocities * self.dt[:, None]


def planar_increments(poses: np.ndarray) -> np.ndarray:
    """(N-1, 3) float64 (dx, dy, dyaw) between consecutive (N, 4, 4) poses, each in the
    vehicle frame of the earlier pose (roll and pitch are dropped)."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected shape (N, 4, 4), got {p.shape}")
    if p.shape[0] < 2:
        return np.zeros((0, 3))
    rel = relative_pose(p[:-1], p[1:])
    return se2_from_se3(rel)


def simulate_odometry(
    poses: np.ndarray,
    timestamps: np.ndarray | None = None,
    relative_sigma: float = 0.25,
    seed: int | np.random.Generator = 0,
) -> Odometry:
    """Noisy odometry from (N, 4, 4) ground-truth poses (world <- vehicle).

    timestamps: (N,) seconds, strictly increasing; None (or a non-increasing sequence) uses
    ``dt = 1`` per frame, so that the velocities are per-frame increments. seed: an integer or
    a ``numpy.random.Generator``; the same seed gives the same noise.
    """
    p = np.asarray(poses, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        raise ValueError("poses: contain NaN or inf")
    inc = planar_increments(p)
    n = p.shape[0]
    if relative_sigma < 0 or not np.isfinite(relative_sigma):
        raise ValueError(f"relative_sigma: must be >= 0, got {relative_sigma}")
    dt = np.ones(max(n - 1, 0))
    if timestamps is not None:
        t = np.asarray(timestamps, dtype=np.float64)
        if t.shape != (n,):
            raise ValueError(f"timestamps: expected shape ({n},), got {t.shape}")
        steps = np.diff(t)
        if np.all(np.isfinite(steps)) and np.all(steps > 0):
            dt = steps
    true_v = inc / dt[:, None] if n > 1 else np.zeros((0, 3))
    rng = as_seed(seed, "seed")
    noisy = true_v + rng.normal(size=true_v.shape) * (relative_sigma * np.abs(true_v))
    return Odometry(velocities=noisy, true_velocities=true_v, dt=dt)
