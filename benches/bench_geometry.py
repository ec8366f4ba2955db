"""Benchmark: Rust batch SE(2) transform and floor-to-cell indexing vs plain NumPy.

Usage: python benches/bench_geometry.py [--points N] [--repeats R] [--json]
Prints one line per kernel and, with --json, a last line with one JSON object.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from timing import alternating_best_times, require
from uplam.geometry import cell_indices, transform_points_se2


def numpy_se2(points: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return points @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    pts = np.random.default_rng(0).uniform(-60, 60, size=(args.points, 2))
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
    ]:
        got, want = rust(), ref()
        require(
            np.array_equal(got, want) if got.dtype.kind == "i" else np.allclose(got, want, 0, 1e-9),
            f"{name}: Rust and NumPy differ",
        )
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


if __name__ == "__main__":
    main()
