"""SE(2)/SE(3) pose helpers.

Poses are 4x4 float64 homogeneous transforms ``T_a_b`` mapping points of frame b into frame a
(e.g. ``pose_world_vehicle``). SE(2) poses are ``(x, y, yaw)`` in meters and radians. Batched
variants accept ``(..., 4, 4)`` stacks.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap radians into [-pi, pi)."""
    wrapped = (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi
    # (x + pi) % 2pi can round up to 2pi for x just below -pi
    wrapped = np.where(wrapped >= np.pi, wrapped - 2.0 * np.pi, wrapped)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def yaw_of(pose: np.ndarray) -> np.ndarray | float:
    """Yaw (rotation about z, radians) of a (..., 4, 4) or (..., 3, 3) pose."""
    p = np.asarray(pose, dtype=np.float64)
    yaw = np.arctan2(p[..., 1, 0], p[..., 0, 0])
    return float(yaw) if np.ndim(yaw) == 0 else yaw


def se3_from_se2(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    """(4, 4) float64 pose of a planar (x, y, yaw) at height z."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
    T[0, 3], T[1, 3], T[2, 3] = x, y, z
    return T


def se2_from_se3(pose: np.ndarray) -> np.ndarray:
    """(..., 3) float64 (x, y, yaw) of a (..., 4, 4) pose (roll and pitch are dropped)."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape[-2:] != (4, 4):
        raise ValueError(f"pose: expected shape (..., 4, 4), got {p.shape}")
    return np.stack([p[..., 0, 3], p[..., 1, 3], np.arctan2(p[..., 1, 0], p[..., 0, 0])], axis=-1)


def se2_matrix(x: float, y: float, yaw: float) -> np.ndarray:
    """(3, 3) float64 homogeneous matrix of an SE(2) pose."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def compose_se2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a (+) b for (..., 3) arrays of (x, y, yaw): apply b in a's frame."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def invert_se3(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (..., 4, 4) transform (uses R^T, not a general inverse)."""
    p = np.asarray(pose, dtype=np.float64)
    if p.ndim < 2 or p.shape[-2:] != (4, 4):
        raise ValueError(f"pose: expected shape (..., 4, 4), got {p.shape}")
    inv = np.zeros_like(p)
    rt = np.swapaxes(p[..., :3, :3], -1, -2)
    inv[..., :3, :3] = rt
    inv[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, p[..., :3, 3])
    inv[..., 3, 3] = 1.0
    return inv


def relative_pose(pose_world_a: np.ndarray, pose_world_b: np.ndarray) -> np.ndarray:
    """T_a_b = T_world_a^-1 T_world_b: the motion from a to b, expressed in a's frame."""
    return invert_se3(pose_world_a) @ np.asarray(pose_world_b, dtype=np.float64)


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3+) points; returns (N, 3) float64."""
    p = np.asarray(pose, dtype=np.float64)
    pts = np.asarray(points)
    if p.shape != (4, 4):
        raise ValueError(f"pose: expected shape (4, 4), got {p.shape}")
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points: expected shape (N, 3+), got {pts.shape}")
    # einsum, not matmul: numpy gives (N, 3) @ (3, 3) to BLAS, whose threads then spin beside
    # the Rust pool (docs/mapping.md)
    return np.einsum("nj,ij->ni", pts[:, :3].astype(np.float64, copy=False), p[:3, :3]) + p[:3, 3]
