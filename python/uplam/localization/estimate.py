"""The pose estimate of a weighted particle set (SPEC 4): the weighted mean of the particles
with the largest weights (the top 20 % by default), yaw by circular mean, plus covariance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uplam.geometry.poses import se3_from_se2, wrap_angle


@dataclass(frozen=True)
class PoseEstimate:
    """x, y (meters, world) and yaw (radians, in [-pi, pi)); covariance: (3, 3) float64 of
    (x, y, yaw) over the particles used, yaw deviations wrapped around the mean; used: how
    many particles entered the estimate."""

    x: float
    y: float
    yaw: float
    covariance: np.ndarray
    used: int

    @property
    def pose(self) -> np.ndarray:
        """(3,) float64 (x, y, yaw)."""
        return np.array([self.x, self.y, self.yaw])

    def matrix(self) -> np.ndarray:
        """(4, 4) float64 world <- vehicle at z = 0."""
        return se3_from_se2(self.x, self.y, self.yaw)


def estimate_pose(
    particles: np.ndarray, weights: np.ndarray, top_fraction: float = 0.2
) -> PoseEstimate:
    """Estimate from (P, 3) particles and (P,) non-negative weights.

    Takes the ``ceil(top_fraction * P)`` particles with the largest weights (at least one),
    and every particle tied with the last of them (equal weights, e.g. a frame without
    information, take all particles), renormalizes their weights (equal weights if they sum to 0)
    and returns the weighted mean of x and y, the circular mean
    ``atan2(sum w sin yaw, sum w cos yaw)`` of yaw, and the weighted covariance
    ``sum w d d^T`` with ``d = (x - x_mean, y - y_mean, wrap(yaw - yaw_mean))``.
    """
    parts = np.asarray(particles, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if parts.ndim != 2 or parts.shape[1] != 3 or parts.shape[0] == 0:
        raise ValueError(f"particles: expected shape (P, 3) with P >= 1, got {parts.shape}")
    if w.shape != (parts.shape[0],):
        raise ValueError(f"weights: expected shape ({parts.shape[0]},), got {w.shape}")
    if not (0 < top_fraction <= 1):
        raise ValueError(f"top_fraction: must be in (0, 1], got {top_fraction}")
    w = np.where(np.isfinite(w) & (w > 0), w, 0.0)
    count = max(1, int(np.ceil(top_fraction * parts.shape[0] - 1e-9)))
    ranked = np.argsort(-w, kind="stable")
    # particles tied with the last one in are in too: equal weights give no reason to prefer
    # an index (after resampling the low indices are copies of a few parents)
    cut = w[ranked[count - 1]]
    order = ranked[w[ranked] >= cut]
    count = int(order.size)
    sel, ws = parts[order], w[order]
    total = ws.sum()
    ws = ws / total if total > 0 else np.full(count, 1.0 / count)
    x = float(ws @ sel[:, 0])
    y = float(ws @ sel[:, 1])
    yaw = float(np.arctan2(ws @ np.sin(sel[:, 2]), ws @ np.cos(sel[:, 2])))
    d = np.column_stack([sel[:, 0] - x, sel[:, 1] - y, wrap_angle(sel[:, 2] - yaw)])
    cov = (d * ws[:, None]).T @ d
    return PoseEstimate(x, y, float(wrap_angle(yaw)), cov, count)
