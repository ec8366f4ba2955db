"""Benchmark: Rust batch SE(2) transform, floor-to-cell indexing and camera projection vs
plain NumPy.

The projection (association's per-camera step) takes (N, 4) float32 LiDAR points, as scans
come; its NumPy reference is the two matrix products it replaced, ``(p @ R.T + t) @ K.T``, then
the division by the depth. NumPy gives those products to its BLAS, whose threads may keep
spinning after the call: this benchmark measures each call alone, not that after-effect on
the Rust kernels that follow (docs/mapping.md).

Usage: python benches/bench_geometry.py [--points N] [--repeats R] [--json]
Prints one line per kernel and, with --json, a last line with one JSON object.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from timing import alternating_best_times, require
from uplam import _core
from uplam.geometry import cell_indices, transform_points_se2


def numpy_se2(points: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return points @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def numpy_projection(
    points: np.ndarray, T: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    pix = (points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]) @ K.T
    depth = pix[:, 2].copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = pix[:, :2] / depth[:, None]
    uv[depth <= 0] = np.nan
    return uv, depth


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    pts = rng.uniform(-60, 60, size=(args.points, 2))
    scan = rng.uniform(-60, 60, size=(args.points, 4)).astype(np.float32)
    # camera <- lidar of a front camera (lidar x forward -> camera z), KITTI-like intrinsics
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]
    T[:3, 3] = [0.0, -0.08, -0.27]
    K = np.array([[721.5, 0.0, 609.6], [0.0, 721.5, 172.9], [0.0, 0.0, 1.0]])
    results: dict[str, float] = {"points": args.points}
    for name, rust, ref in [
        (
            "transform_se2",
            lambda: transform_points_se2(pts, (1.0, 2.0, 0.3)),
            lambda: numpy_se2(pts, 1.0, 2.0, 0.3),
        ),
        (
            "cell_indices",
            lambda: cell_indices(pts, 0.1),
            lambda: np.floor(pts / 0.1).astype(np.int64),
        ),
        (
            "projection",
            lambda: _core.project_points(scan, T, K),
            lambda: numpy_projection(scan, T, K),
        ),
    ]:
        got, want = rust(), ref()
        require(_same(got, want), f"{name}: Rust and NumPy differ")
        times = alternating_best_times({"rust": rust, "numpy": ref}, args.repeats)
        t_rust, t_numpy = times["rust"], times["numpy"]
        results[f"{name}_points_per_s_rust"] = args.points / t_rust
        results[f"{name}_points_per_s_numpy"] = args.points / t_numpy
        results[f"{name}_ratio"] = t_numpy / t_rust
        print(
            f"{name:14s} rust {args.points / t_rust / 1e6:8.1f} M points/s   "
            f"numpy {args.points / t_numpy / 1e6:8.1f} M points/s   ratio {t_numpy / t_rust:5.2f}"
        )
    if args.json:
        print(json.dumps(results))


def _same(got: object, want: object) -> bool:
    """Equal cells; points and pixels within 1e-9 (relative for pixels), NaN where NaN."""
    if isinstance(got, tuple) and isinstance(want, tuple):
        return all(_same(g, w) for g, w in zip(got, want, strict=True))
    g, w = np.asarray(got), np.asarray(want)
    if g.dtype.kind == "i":
        return bool(np.array_equal(g, w))
    return bool(np.allclose(g, w, rtol=1e-9, atol=1e-9, equal_nan=True))


if __name__ == "__main__":
    main()
