"""Benchmark: integrating augmented points into the panoptic BEV grid, Rust vs NumPy.

A vehicle drives along a curved road (1 m per frame, 10 Hz); every frame is one scan of
130,000 augmented points within 40 m, in the order a spinning LiDAR delivers them (64 rings,
ranges 2.5..40 m, each ring by azimuth). Both sides do the same work per point: LiDAR -> world,
cell index, evidence sums + count (evidential), sums of the given log-odds log(q / (1 - q))
(log-odds-softmax; computed from the logits at association, outside both timings),
the latest measurement by (timestamp, S) (latest).

- Rust: ``MapBuilder.integrate_points`` (the package's per-frame integration, sparse tiles,
  fixed-point sums), all frames into a fresh map. Each timed run starts after the previous
  run's map is freed, as the grid kernel's run (``_core.PanopticGrid.integrate`` alone) does;
  the warm-up run, which no best-of counts, is printed too: the process's first map, in
  memory new to the process (a page fault per 4 KiB page on first use, as in ``uplam map``).
- NumPy: the fastest plain NumPy we found, timed in the same run: dense float64 arrays over
  the drive's bounding box (no hashing, no sparsity: an advantage for NumPy), updated either
  with ``np.add.at`` or with ``np.bincount`` over the frame's window; the faster one counts.

With ``--order shuffled`` every scan's points come in a random order (a solid-state LiDAR, a
merged or voxel-filtered cloud): the grid then sees about one run of consecutive points per
point instead of a few thousand runs per frame.

Usage: python benches/bench_mapping.py [--frames F] [--points N] [--repeats R]
       [--order scan|shuffled] [--json]
Prints one line per measurement; with --json the last line is one JSON object with
points_per_s_rust, points_per_s_numpy, ratio and bytes_per_cell.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace

import numpy as np

from timing import best_time, require
from uplam import UplamConfig, _core
from uplam.geometry import se3_from_se2
from uplam.mapping import AssociationCounts, AugmentedPoints, MapBuilder
from uplam.mapping.quantization import EVIDENCE_FRAC_BITS

K = 4
RES = 0.1
LOG_ODDS_MAX = 16384.0


def make_scan(rng: np.random.Generator, n: int) -> AugmentedPoints:
    rings = 64
    per_ring = n // rings
    r = np.repeat(np.linspace(2.5, 40.0, rings), per_ring) + rng.normal(0, 0.03, per_ring * rings)
    az = np.tile(np.linspace(0, 2 * np.pi, per_ring, endpoint=False), rings)
    az = az + rng.normal(0, 2e-3, az.size)
    pts = np.c_[r * np.cos(az), r * np.sin(az), rng.normal(-1.7, 0.05, az.size)]
    m = pts.shape[0]
    logits = rng.normal(0.0, 2.0, (m, K))
    alpha = (np.logaddexp(0.0, logits) + 1.0).astype(np.float32)
    q = np.exp(logits - logits.max(axis=1, keepdims=True))
    q = q / q.sum(axis=1, keepdims=True)
    return AugmentedPoints(
        points=pts.astype(np.float32),
        alpha=alpha,
        uncertainty=(K / alpha.sum(axis=1)).astype(np.float32),
        instance=np.zeros(m, np.int32),
        log_odds=np.log(q / (1 - q)).astype(np.float32),
        camera=np.zeros(m, np.int16),
        source_index=np.arange(m, dtype=np.int64),
        cameras=("front",),
        counts=AssociationCounts(total=m, associated=m),
    )


def shuffled(aug: AugmentedPoints, rng: np.random.Generator) -> AugmentedPoints:
    """The same points in a random order."""
    p = rng.permutation(aug.num_points)
    return replace(
        aug,
        points=aug.points[p],
        alpha=aug.alpha[p],
        uncertainty=aug.uncertainty[p],
        instance=aug.instance[p],
        log_odds=aug.log_odds[p],
        camera=aug.camera[p],
        source_index=aug.source_index[p],
    )


def path_pose(step: int) -> np.ndarray:
    th = step / 150.0  # a 150 m radius curve, 1 m per frame
    return se3_from_se2(150.0 * np.sin(th), 150.0 * (1 - np.cos(th)), th)


class NumpyGrid:
    """Dense float64 reference over a fixed bounding box (cells ix0.., iy0..).

    Per class 1-D ``np.add.at`` (NumPy >= 2 has a fast path for 1-D add.at, far faster than
    the 2-D form) or ``np.bincount`` over the frame's window; the latest measurement per cell
    via ``np.maximum.at`` of S into a scratch layer.
    """

    def __init__(self, ix0: int, iy0: int, nx: int, ny: int, variant: str) -> None:
        self.ix0, self.iy0, self.nx, self.ny, self.variant = ix0, iy0, nx, ny, variant
        c = nx * ny
        self.count = np.zeros(c, np.int64)
        self.ev = [np.zeros(c) for _ in range(K)]
        self.lo = [np.zeros(c) for _ in range(K)]
        self.latest_alpha = np.zeros((c, K), np.float32)
        self.latest_ts = np.full(c, -np.inf)
        self.latest_s = np.zeros(c)
        self.scratch = np.full(c, -np.inf)

    def integrate(self, aug: AugmentedPoints, pose: np.ndarray, ts: float) -> None:
        p = aug.points.astype(np.float64)
        x = p @ pose[0, :3] + pose[0, 3]
        y = p @ pose[1, :3] + pose[1, 3]
        ix = np.floor(x / RES).astype(np.int64) - self.ix0
        iy = np.floor(y / RES).astype(np.int64) - self.iy0
        flat = iy * self.nx + ix
        lo = np.clip(aug.log_odds.astype(np.float64), -LOG_ODDS_MAX, LOG_ODDS_MAX)
        alpha = aug.alpha.astype(np.float64)
        if self.variant == "add.at":
            np.add.at(self.count, flat, 1)
            for k in range(K):
                np.add.at(self.ev[k], flat, alpha[:, k])
                np.add.at(self.lo[k], flat, lo[:, k])
        else:
            x0, x1, y0, y1 = ix.min(), ix.max() + 1, iy.min(), iy.max() + 1
            w = x1 - x0
            local = (iy - y0) * w + (ix - x0)
            n_local = w * (y1 - y0)
            hit = np.flatnonzero(np.bincount(local, minlength=n_local))
            rows = (hit // w + y0) * self.nx + (hit % w + x0)
            self.count[rows] += np.bincount(local, minlength=n_local)[hit]
            for k in range(K):
                self.ev[k][rows] += np.bincount(local, alpha[:, k], n_local)[hit]
                self.lo[k][rows] += np.bincount(local, lo[:, k], n_local)[hit]
        s = alpha.sum(axis=1)
        np.maximum.at(self.scratch, flat, s)
        win = s == self.scratch[flat]
        self.scratch[flat] = -np.inf
        cells, s_win = flat[win], s[win]
        newer = (ts > self.latest_ts[cells]) | (
            (ts == self.latest_ts[cells]) & (s_win > self.latest_s[cells])
        )
        cells = cells[newer]
        self.latest_alpha[cells] = aug.alpha[win][newer]
        self.latest_ts[cells] = ts
        self.latest_s[cells] = s_win[newer]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--points", type=int, default=130_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--order", choices=("scan", "shuffled"), default="scan")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    pool = [make_scan(rng, args.points) for _ in range(4)]
    if args.order == "shuffled":
        pool = [shuffled(aug, rng) for aug in pool]
    frames = [(pool[i % len(pool)], path_pose(i), 0.1 * i) for i in range(args.frames)]
    n_points = sum(a.num_points for a, _, _ in frames)
    cfg = UplamConfig()

    state = {}

    def rust() -> None:
        # the previous run's map goes first, as the kernel's grid goes when its run returns:
        # both then build in memory the process has used before (page faults aside)
        state.pop("map", None)
        b = MapBuilder(cfg)
        for aug, pose, ts in frames:
            b.integrate_points(aug, pose, ts)
        state["map"] = b.map

    def kernel() -> None:
        g = _core.PanopticGrid(cfg.mapping.resolution_m, cfg.mapping.tile_size_cells, K)
        for aug, pose, ts in frames:
            g.integrate(aug.points, pose, aug.alpha, aug.log_odds, None, ts)

    # a first (warm-up) run gives the drive's window, for the dense NumPy arrays; it is also
    # the process's first map, in memory new to the process (every page faults on first use)
    t_first = best_time(rust, 1, warm_up=False)
    w = state["map"].window()
    runs = {"rust": rust, "kernel": kernel}
    for variant in ("add.at", "bincount"):

        def numpy_run(variant: str = variant) -> None:
            g = NumpyGrid(w.ix0, w.iy0, w.nx, w.ny, variant)
            for aug, pose, ts in frames:
                g.integrate(aug, pose, ts)
            state[variant] = g

        runs[variant] = numpy_run
    # alternate the contenders so that a busy spell of a shared machine hits all of them
    best = {name: float("inf") for name in runs}
    for _ in range(args.repeats):
        for name, fn in runs.items():
            best[name] = min(best[name], best_time(fn, 1, warm_up=False))
    m = state["map"]
    t_rust, t_kernel = best["rust"], best["kernel"]
    t_numpy = {v: best[v] for v in ("add.at", "bincount")}
    best_variant = min(t_numpy, key=t_numpy.get)

    # same work: the reference's per-cell counts equal the map's
    ref = state[best_variant]
    cells = m.cells("evidential", probabilities=False)
    flat = (cells.iy - w.iy0) * w.nx + (cells.ix - w.ix0)
    same = np.array_equal(ref.count[flat], cells.counts) and ref.count.sum() == cells.counts.sum()
    # and the same evidence: each measurement is rounded to half a quantum at most
    raw = m.raw_cells()
    flat_raw = (raw.iy - w.iy0) * w.nx + (raw.ix - w.ix0)
    ev_ref = np.stack([ref.ev[k][flat_raw] for k in range(K)], axis=1)
    quantum = 2.0**-EVIDENCE_FRAC_BITS
    same_evidence = bool(
        np.all(np.abs(raw.evidence * quantum - ev_ref) <= 0.5 * quantum * raw.counts[:, None])
    )

    pps_rust = n_points / t_rust
    pps_numpy = n_points / t_numpy[best_variant]
    threads = os.environ.get("RAYON_NUM_THREADS") or str(os.cpu_count())
    print(
        f"frames {args.frames} x {args.points} points in {args.order} order, {threads} threads, "
        f"load {os.getloadavg()}"
    )
    print(f"rust  MapBuilder.integrate_points  {pps_rust / 1e6:8.2f} M points/s")
    print(f"rust  grid kernel only             {n_points / t_kernel / 1e6:8.2f} M points/s")
    print(f"rust  MapBuilder, first map        {n_points / t_first / 1e6:8.2f} M points/s")
    for variant, t in t_numpy.items():
        print(f"numpy {variant:28s} {n_points / t / 1e6:8.2f} M points/s")
    print(f"ratio (rust / fastest numpy)       {pps_rust / pps_numpy:8.2f}")
    print(
        f"map: {m.num_cells} observed cells, {m.num_tiles} tiles, {m.memory_bytes / 1e6:.1f} MB, "
        f"{m.bytes_per_cell:.1f} bytes per observed cell; counts equal to numpy: {same}, "
        f"evidence sums within rounding of numpy's: {same_evidence}"
    )
    require(same and same_evidence, "the map's counts or evidence sums differ from NumPy's")
    if args.json:
        print(
            json.dumps(
                {
                    "points_per_s_rust": pps_rust,
                    "points_per_s_numpy": pps_numpy,
                    "ratio": pps_rust / pps_numpy,
                    "bytes_per_cell": m.bytes_per_cell,
                    "points_per_s_rust_kernel": n_points / t_kernel,
                    "points_per_s_rust_first_map": n_points / t_first,
                    "numpy_variant": best_variant,
                    "frames": args.frames,
                    "points_per_frame": args.points,
                    "order": args.order,
                    "threads": int(threads),
                    "observed_cells": m.num_cells,
                    "counts_match_numpy": bool(same),
                }
            )
        )


if __name__ == "__main__":
    main()
