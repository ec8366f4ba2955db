"""Benchmark: particle scoring in Rust vs a vectorized NumPy reference, and filter steps.

Usage: python benches/bench_localization.py [--particles P] [--cells M] [--repeats R] [--quick]
       [--json]

Scene: an 80 m x 80 m global map at 0.1 m (1 m blobs: 55 % drivable, 30 % marking, 12 % void,
2 % sign and 1 % light, each sign / light blob an instance); a local map of M cells (default
30,000: a square around the vehicle, 5 % of the classes flipped, random u~, local instance
ids); P particles within
+-1 m / +-0.05 rad of the true pose. Weight: the full method (miou, regularizer, uncertainty,
instances). A cell match is one local cell placed and compared for one particle.

Prints the figures and, with --json, a last line with one JSON object: cell_matches_per_s_rust,
cell_matches_per_s_numpy, ratio, step_ms_p100, step_ms_p1000, plus the growth tables.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable

import numpy as np

from timing import alternating_best_times, best_time, require
from uplam.classes import VOID_ID
from uplam.geometry import GridWindow
from uplam.localization import GlobalMap, LocalMap, ParticleFilter, ScoringOptions, score_particles

RES = 0.1
K = 4


def cpu_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Mean process CPU time (all threads) of one call: less sensitive to a busy machine
    than wall time."""
    fn()
    t0 = time.process_time()
    for _ in range(repeats):
        fn()
    return (time.process_time() - t0) / repeats


def make_global(rng: np.random.Generator) -> GlobalMap:
    # 1 m blobs: 55 % drivable, 30 % marking, 12 % void, 2 % sign, 1 % light
    coarse = rng.choice([0, 1, VOID_ID, 2, 3], p=[0.55, 0.30, 0.12, 0.02, 0.01], size=(80, 80))
    coarse = coarse.astype(np.uint8)
    classes = np.kron(coarse, np.ones((10, 10), np.uint8))
    ids = np.kron(np.arange(1, 6401, dtype=np.int32).reshape(80, 80), np.ones((10, 10), np.int32))
    instances = np.where((classes == 2) | (classes == 3), ids, 0).astype(np.int32)
    return GlobalMap(GridWindow(0, 0, 800, 800, RES), classes, instances, K)


def make_local(
    gmap: GlobalMap, cells: int, rng: np.random.Generator
) -> tuple[LocalMap, np.ndarray]:
    truth = np.array([40.0, 40.0, 0.0])
    side = int(np.ceil(np.sqrt(cells)))
    g = (np.arange(side) - side // 2 + 0.5) * RES
    gx, gy = np.meshgrid(g, g)
    xy = np.column_stack([gx.ravel(), gy.ravel()])[:cells]
    rows, cols, _ = gmap.window.rows_cols(xy + truth[:2])
    lc = gmap.classes[rows, cols].copy()
    lc[lc == VOID_ID] = 0  # every local cell carries a class
    flip = rng.random(cells) < 0.05
    lc[flip] = (lc[flip] + 1) % K
    gi = gmap.instances[rows, cols]
    ids = np.unique(gi[gi > 0])
    li = np.where((gi > 0) & ((lc == 2) | (lc == 3)), np.searchsorted(ids, gi) + 1, 0)
    lu = np.where(flip, rng.uniform(0.6, 1.0, cells), rng.uniform(0.05, 0.3, cells))
    return LocalMap(xy, lc, lu.astype(np.float32), li.astype(np.int32), RES), truth


def numpy_scores(
    particles: np.ndarray,
    gmap: GlobalMap,
    local: LocalMap,
    r: float = 10.0,
    eps: float = 1e-3,
    chunk: int = 25,
) -> np.ndarray:
    """Vectorized NumPy ln w of the full method (mIoU_K, regularizer, 1/u~, mIoU_L matched)."""
    ny, nx = gmap.window.shape
    ix0, iy0 = gmap.window.ix0, gmap.window.iy0
    a = (local.xy[:, 0] / RES).astype(np.float32)
    b = (local.xy[:, 1] / RES).astype(np.float32)
    lc = local.classes.astype(np.int64)
    w = 1.0 / np.maximum(local.uncertainty.astype(np.float64), eps)
    ids_l = np.unique(local.instances[local.instances > 0])
    slot = np.where(local.instances > 0, np.searchsorted(ids_l, local.instances), -1)
    n_slots = len(ids_l)
    ids_g = np.unique(gmap.instances[gmap.instances > 0])
    g_flat_cls = gmap.classes.ravel().astype(np.int64)
    g_flat_inst = np.searchsorted(ids_g, gmap.instances.ravel()).astype(np.int64)  # dense id
    g_has_inst = (gmap.instances.ravel() > 0) & (g_flat_cls < K)
    out = np.empty(len(particles))
    for start in range(0, len(particles), chunk):
        p = particles[start : start + chunk]
        # the kernel's placement: f32 rotation, offset split into integer and f32 fraction
        c = np.cos(p[:, 2:3]).astype(np.float32)
        s = np.sin(p[:, 2:3]).astype(np.float32)
        ox, oy = p[:, 0:1] / RES - ix0, p[:, 1:2] / RES - iy0
        fx, fy = (ox - np.floor(ox)).astype(np.float32), (oy - np.floor(oy)).astype(np.float32)
        col = np.floor(c * a - s * b + fx).astype(np.int64) + np.floor(ox).astype(np.int64)
        row = np.floor(s * a + c * b + fy).astype(np.int64) + np.floor(oy).astype(np.int64)
        inside = (col >= 0) & (col < nx) & (row >= 0) & (row < ny)
        flat = np.where(inside, row * nx + col, 0)
        g = np.where(inside, g_flat_cls[flat], VOID_ID)
        col = np.minimum(g, K)
        pc = len(p)
        pid = np.arange(pc)[:, None]
        conf = np.bincount(
            (pid * K * (K + 1) + lc * (K + 1) + col).ravel(),
            np.broadcast_to(w, g.shape).ravel(),
            minlength=pc * K * (K + 1),
        ).reshape(pc, K, K + 1)[:, :, :K]
        loc_k, glob_k = conf.sum(2), conf.sum(1)
        inter = np.einsum("pkk->pk", conf)
        union = loc_k + glob_k - inter
        present = union > 0
        iou = np.where(present, inter / np.where(present, union, 1), 0)
        miou_k = np.where(present.any(1), iou.sum(1) / np.maximum(present.sum(1), 1), 0)
        # instances
        has_g = inside & g_has_inst[flat]
        gd = g_flat_inst[flat]
        ww = np.broadcast_to(w, g.shape)
        has_l = inside & (slot >= 0)
        sl = np.broadcast_to(slot, g.shape)
        s_l = np.bincount((pid * n_slots + sl)[has_l], ww[has_l], minlength=pc * n_slots)
        n_g = len(ids_g)
        g_m = np.bincount((pid * n_g + gd)[has_g], ww[has_g], minlength=pc * n_g)
        both_mask = has_l & has_g
        key = ((pid * n_slots + sl) * n_g + gd)[both_mask]
        both = np.bincount(key, ww[both_mask], minlength=pc * n_slots * n_g)
        same = (g == lc)[both_mask]
        votes = np.bincount(key[same], ww[both_mask][same], minlength=pc * n_slots * n_g)
        votes = votes.reshape(pc * n_slots, n_g)
        best = votes.argmax(1)
        vbest = votes[np.arange(pc * n_slots), best]
        bbest = both.reshape(pc * n_slots, n_g)[np.arange(pc * n_slots), best]
        gbest = g_m.reshape(pc, n_g)[np.repeat(np.arange(pc), n_slots), best]
        matched = vbest > 0
        iou_l = np.where(matched, vbest / np.maximum(s_l + gbest - bbest, 1e-300), 0)
        matched = matched.reshape(pc, n_slots)
        iou_l = iou_l.reshape(pc, n_slots)
        n_m = matched.sum(1)
        miou_l = np.where(n_m > 0, iou_l.sum(1) / np.maximum(n_m, 1), 0)
        out[start : start + chunk] = np.logaddexp(r * miou_k, r * miou_l)
    return out


def step_ms(
    gmap: GlobalMap, local: LocalMap, truth: np.ndarray, particles: int, repeats: int
) -> float:
    pf = ParticleFilter(gmap, rng=0)
    pf.initialize_gaussian(truth, 0.5, 0.03, num_particles=particles)
    delta = np.array([0.5, 0.0, 0.0])

    def one() -> None:
        pf.step(delta, local)

    return best_time(one, repeats) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--cells", type=int, default=30_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="skip the growth tables")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    gmap = make_global(rng)
    local, truth = make_local(gmap, args.cells, rng)
    particles = truth + rng.uniform([-1, -1, -0.05], [1, 1, 0.05], size=(args.particles, 3))
    opts = ScoringOptions()  # the full method
    matches = args.particles * len(local)
    rust = score_particles(particles, gmap, local, opts).log_weights
    ref = numpy_scores(particles, gmap, local)
    max_diff = float(np.max(np.abs(rust - ref)))
    require(max_diff <= 1e-9, f"log weights differ by {max_diff:.3g}")
    class_only = ScoringOptions(use_instances=False)
    times = alternating_best_times(
        {
            "rust": lambda: score_particles(particles, gmap, local, opts),
            "numpy": lambda: numpy_scores(particles, gmap, local),
            "class": lambda: score_particles(particles, gmap, local, class_only),
        },
        args.repeats,
    )
    t_rust, t_numpy, t_class = times["rust"], times["numpy"], times["class"]
    cpu_rust = cpu_seconds(lambda: score_particles(particles, gmap, local, opts), args.repeats)
    cpu_numpy = cpu_seconds(lambda: numpy_scores(particles, gmap, local), args.repeats)
    threads = int(os.environ.get("RAYON_NUM_THREADS", os.cpu_count() or 1))
    print(
        f"scene: {len(local)} local cells, {args.particles} particles, "
        f"global {gmap.window.nx} x {gmap.window.ny} cells, {threads} threads, "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    print(
        f"scoring (full)   rust {matches / t_rust / 1e6:8.1f} M cell matches/s   "
        f"numpy {matches / t_numpy / 1e6:6.1f} M/s   ratio {t_numpy / t_rust:6.1f}   "
        f"max |ln w diff| {max_diff:.2e}"
    )
    print(f"scoring (no instances) rust {matches / t_class / 1e6:8.1f} M cell matches/s")
    print(
        f"per CPU-second (all threads): rust {matches / cpu_rust / 1e6:.1f} M, "
        f"numpy {matches / cpu_numpy / 1e6:.1f} M, ratio {cpu_numpy / cpu_rust:.1f}"
    )

    results: dict[str, object] = {
        "cell_matches_per_s_rust": matches / t_rust,
        "cell_matches_per_s_numpy": matches / t_numpy,
        "ratio": t_numpy / t_rust,
        "cell_matches_per_s_rust_no_instances": matches / t_class,
        "max_abs_log_weight_diff": max_diff,
        "cell_matches_per_cpu_s_rust": matches / cpu_rust,
        "cell_matches_per_cpu_s_numpy": matches / cpu_numpy,
        "local_cells": len(local),
        "particles": args.particles,
        "threads": threads,
        "load_average_1min": os.getloadavg()[0],
    }
    results["step_ms_p100"] = step_ms(gmap, local, truth, 100, args.repeats * 4)
    results["step_ms_p1000"] = step_ms(gmap, local, truth, 1000, args.repeats)
    print(
        f"filter step (predict, update, estimate, resample; {len(local)} cells): "
        f"P=100 {results['step_ms_p100']:.2f} ms   P=1000 {results['step_ms_p1000']:.2f} ms"
    )
    if not args.quick:
        by_p = {}
        for p in (100, 300, 1000, 3000, 10_000):
            by_p[p] = step_ms(gmap, local, truth, p, max(2, args.repeats // (1 + p // 3000)))
        print(
            f"step ms vs particles ({len(local)} cells): "
            + "  ".join(f"P={p}: {t:.2f}" for p, t in by_p.items())
        )
        by_m = {}
        for m in (5_000, 10_000, 30_000, 60_000, 120_000):
            lm, tr = make_local(gmap, m, np.random.default_rng(1))
            by_m[m] = step_ms(gmap, lm, tr, 100, args.repeats * 2)
        print(
            "step ms vs local cells (P=100): "
            + "  ".join(f"M={m}: {t:.2f}" for m, t in by_m.items())
        )
        results["step_ms_by_particles"] = by_p
        results["step_ms_by_local_cells_p100"] = by_m
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
