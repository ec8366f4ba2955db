"""Trajectory files: TUM (``timestamp tx ty tz qx qy qz qw``), KITTI (12 numbers, the 3 x 4
row-major ``[R | t]`` of world <- vehicle) and NumPy ``.npy`` ((N, 4, 4) float64). Writes are
atomic."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from uplam._validation import decimal_numbers
from uplam.io.atomic import atomic_write, atomic_write_text


def _check(poses: np.ndarray) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected shape (N, 4, 4), got {p.shape}")
    return p


def rotation_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 4) unit quaternions (x, y, z, w), w >= 0."""
    r = np.asarray(rot, dtype=np.float64)
    q = np.empty((r.shape[0], 4))
    for i, m in enumerate(r):
        tr = np.trace(m)
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q[i] = [
                (m[2, 1] - m[1, 2]) / s,
                (m[0, 2] - m[2, 0]) / s,
                (m[1, 0] - m[0, 1]) / s,
                s / 4,
            ]
        else:
            j = int(np.argmax(np.diag(m)))
            a, b = (j + 1) % 3, (j + 2) % 3
            s = 2.0 * np.sqrt(1.0 + m[j, j] - m[a, a] - m[b, b])
            v = np.empty(4)
            v[j] = s / 4
            v[a] = (m[a, j] + m[j, a]) / s
            v[b] = (m[b, j] + m[j, b]) / s
            v[3] = (m[b, a] - m[a, b]) / s
            q[i] = v
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, 3:4] < 0, -q, q)


def tum_text(timestamps: np.ndarray, poses: np.ndarray) -> str:
    p = _check(poses)
    t = np.asarray(timestamps, dtype=np.float64)
    if t.shape != (p.shape[0],):
        raise ValueError(f"timestamps: expected shape ({p.shape[0]},), got {t.shape}")
    q = rotation_to_quaternion(p[:, :3, :3])
    buf = io.StringIO()
    for ti, pi, qi in zip(t, p, q, strict=True):
        x, y, z = pi[:3, 3]
        position = " ".join(f"{_no_negative_zero(v, 6):.6f}" for v in (x, y, z))
        rotation = " ".join(f"{_no_negative_zero(v, 9):.9f}" for v in qi)
        buf.write(f"{ti:.6f} {position} {rotation}\n")
    return buf.getvalue()


def _no_negative_zero(value: float, decimals: int) -> float:
    """``value`` as it prints with ``decimals``, without the sign of a rounded-away -1e-12."""
    return round(float(value), decimals) + 0.0


def kitti_text(poses: np.ndarray) -> str:
    """12 numbers per line (row-major 3 x 4 of world <- vehicle), each the shortest text that
    reads back as the same float64 (the former ``%.9e``, 10 significant digits, lost up to
    0.5 mm at UTM coordinates)."""
    p = _check(poses)
    return "".join(" ".join(repr(float(v) + 0.0) for v in pi[:3].ravel()) + "\n" for pi in p)


def write_tum(path: str | Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    atomic_write_text(Path(path), tum_text(timestamps, poses))


def write_kitti(path: str | Path, poses: np.ndarray) -> None:
    atomic_write_text(Path(path), kitti_text(poses))


def write_npy(path: str | Path, poses: np.ndarray) -> None:
    p = _check(poses)
    with atomic_write(Path(path)) as handle:
        np.save(handle, p, allow_pickle=False)


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (N,), poses (N, 4, 4)) from a TUM file; raises ValueError on bad lines."""
    rows = []
    for n, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        values = line.split()
        if len(values) != 8:
            raise ValueError(f"{path}:{n}: expected 8 numbers (t x y z qx qy qz qw)")
        try:
            rows.append(decimal_numbers(values))
        except ValueError as exc:
            raise ValueError(f"{path}:{n}: {exc}") from None
    data = np.array(rows, dtype=np.float64).reshape(-1, 8)
    x, y, z, w = data[:, 4], data[:, 5], data[:, 6], data[:, 7]
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, 0, 0] = 1 - 2 * (y * y + z * z)
    poses[:, 0, 1] = 2 * (x * y - z * w)
    poses[:, 0, 2] = 2 * (x * z + y * w)
    poses[:, 1, 0] = 2 * (x * y + z * w)
    poses[:, 1, 1] = 1 - 2 * (x * x + z * z)
    poses[:, 1, 2] = 2 * (y * z - x * w)
    poses[:, 2, 0] = 2 * (x * z - y * w)
    poses[:, 2, 1] = 2 * (y * z + x * w)
    poses[:, 2, 2] = 1 - 2 * (x * x + y * y)
    poses[:, :3, 3] = data[:, 1:4]
    return data[:, 0], poses
