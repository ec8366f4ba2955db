"""Benchmark: localizing along a long diagonal drive in a dense GlobalMap vs a SparseGlobalMap.

Usage: python benches/bench_sparse_map.py [--length-m L] [--frames F] [--particles P] [--json]

Scene: a straight road of ``L`` meters (default 3000) at 45 degrees, 14 m of drivable with edge
and dashed lane lines and a 0.6 m sign every 40 m on each side, at 0.1 m cells: the observed
cells are a few percent of the bounding box. Each contender runs in its own process (so that
its peak RSS is its own): build the map (dense: the box raster the localizer used before;
sparse: the cells), then ``F`` filter steps of ``P`` particles (the full method) driving 2 m
per frame from the road's middle, with local maps observed from the map at the true pose.
The two runs must give identical estimates.

Prints the figures and, with --json, a last line with one JSON object: box_cells,
observed_cells, dense / sparse map bytes, peak RSS above the imports, map build seconds,
mean step milliseconds, and whether the estimates are identical.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

from timing import require

RES = 0.1
HALF_ROAD_M = 7.0
HALF_BAND_M = 10.0  # observed: the road and 3 m beside it
SQRT2 = np.sqrt(2.0)


def road_cells(length_m: float):
    """Cells of the diagonal road with a class: ix, iy (int64), classes (uint8), instances."""
    from uplam.classes import VOID_ID

    n_rows = int(np.ceil(length_m / SQRT2 / RES))
    width = int(np.ceil(HALF_BAND_M * SQRT2 / RES))
    iy = np.repeat(np.arange(n_rows, dtype=np.int64), 2 * width + 1)
    ix = iy + np.tile(np.arange(-width, width + 1, dtype=np.int64), n_rows)
    x, y = (ix + 0.5) * RES, (iy + 0.5) * RES
    along, lateral = (x + y) / SQRT2, (y - x) / SQRT2
    classes = np.full(ix.size, VOID_ID, np.uint8)
    road = np.abs(lateral) <= HALF_ROAD_M
    classes[road] = 0
    edge = road & (np.abs(lateral) >= HALF_ROAD_M - 0.15)
    dashed = road & (np.mod(along, 9.0) < 3.0)
    for line in (-3.5, 0.0, 3.5):
        edge |= dashed & (np.abs(lateral - line) <= 0.075)
    classes[edge] = 1
    instances = np.zeros(ix.size, np.int32)
    sign = np.abs(np.abs(lateral) - 8.5) <= 0.3
    slot = np.round((along - 20.0) / 40.0)
    sign &= np.abs(along - (20.0 + 40.0 * slot)) <= 0.3
    classes[sign] = 2
    instances[sign] = (2 * slot[sign] + (lateral[sign] > 0) + 1).astype(np.int32)
    keep = classes != VOID_ID
    return ix[keep], iy[keep], classes[keep], instances[keep]


def rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def run_one(mode: str, length_m: float, frames: int, particles: int) -> dict[str, object]:
    from uplam.config.models import LocalizationConfig
    from uplam.geometry import GridWindow
    from uplam.localization import GlobalMap, ParticleFilter, SparseGlobalMap
    from uplam.localization.synthetic import observe_local_map

    ix, iy, classes, instances = road_cells(length_m)
    extent = GridWindow(
        int(ix.min()),
        int(iy.min()),
        int(ix.max() - ix.min() + 1),
        int(iy.max() - iy.min() + 1),
        RES,
    )
    # the local maps come from windows of a separate sparse map, the same in both runs
    observer = SparseGlobalMap(extent, ix, iy, classes, instances, 4, margin_m=60.0)
    base = rss_bytes()
    t0 = time.perf_counter()
    if mode == "dense":
        cls = np.full(extent.shape, 255, np.uint8)
        inst = np.zeros(extent.shape, np.int32)
        cls[iy - extent.iy0, ix - extent.ix0] = classes
        inst[iy - extent.iy0, ix - extent.ix0] = instances
        gm: GlobalMap | SparseGlobalMap = GlobalMap(extent, cls, inst, 4)
        del cls, inst
        map_bytes = int(gm.classes.nbytes + gm.instances.nbytes + gm._labels.nbytes)
    else:
        gm = SparseGlobalMap(extent, ix, iy, classes, instances, 4)
        map_bytes = gm.nbytes
    build_s = time.perf_counter() - t0
    pf = ParticleFilter(gm, LocalizationConfig(num_particles=particles), rng=1)
    start = length_m / 2 - frames  # 2 m per frame, centered on the middle of the road
    pose = np.array([start / SQRT2, start / SQRT2, np.pi / 4])
    pf.initialize_gaussian(pose)
    step = np.array([2.0, 0.0, 0.0])
    estimates, step_ms = [], []
    for i in range(frames):
        if i:
            pose = pose + np.array([2.0 / SQRT2, 2.0 / SQRT2, 0.0])
        window = observer.window_covering(pose[0] - 30, pose[1] - 30, pose[0] + 30, pose[1] + 30)
        local = observe_local_map(window, pose, rng=i, flip_fraction=0.05, dropout=0.3)
        t1 = time.perf_counter()
        if i:
            pf.predict(step * 1.03)
        pf.update(local)
        estimates.append(pf.estimate().pose)
        pf.resample()
        step_ms.append((time.perf_counter() - t1) * 1e3)
    windows = gm.cached_windows() if isinstance(gm, SparseGlobalMap) else [gm.window]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {
        "mode": mode,
        "box_cells": int(extent.nx * extent.ny),
        "observed_cells": int(ix.size),
        "map_bytes": map_bytes,
        "largest_window_cells": int(max(w.nx * w.ny for w in windows)),
        "peak_rss_above_start": int(peak - base),
        "build_s": build_s,
        "step_ms_mean": float(np.mean(step_ms[1:])),
        "final_error_m": float(np.hypot(*(np.array(estimates[-1][:2]) - pose[:2]))),
        "estimates": np.array(estimates).tolist(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--length-m", type=float, default=3000.0)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--mode", choices=["dense", "sparse"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.mode:
        print(json.dumps(run_one(args.mode, args.length_m, args.frames, args.particles)))
        return
    results = {}
    for mode in ("sparse", "dense"):
        cmd = [sys.executable, __file__, "--mode", mode, "--length-m", str(args.length_m)]
        cmd += ["--frames", str(args.frames), "--particles", str(args.particles)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        results[mode] = json.loads(out.strip().splitlines()[-1])
    d, s = results["dense"], results["sparse"]
    identical = d["estimates"] == s["estimates"]
    require(identical, "the sparse map's estimates differ from the dense map's")
    mb = 1 / 2**20
    print(
        f"road {args.length_m:.0f} m at 45 deg, {RES} m cells: box {d['box_cells']:,} cells, "
        f"observed {d['observed_cells']:,} ({100 * d['observed_cells'] / d['box_cells']:.1f} %)"
    )
    for name, r in (("dense", d), ("sparse", s)):
        peak = r["peak_rss_above_start"] * mb
        print(
            f"{name:>6}: map {r['map_bytes'] * mb:9.1f} MiB, peak RSS +{peak:8.1f} MiB, "
            f"build {r['build_s']:6.2f} s, step {r['step_ms_mean']:6.2f} ms "
            f"({args.particles} particles), largest window {r['largest_window_cells']:,} cells, "
            f"final error {r['final_error_m']:.2f} m"
        )
    print(
        f"sparse / dense: map bytes {s['map_bytes'] / d['map_bytes']:.4f}, peak RSS "
        f"{s['peak_rss_above_start'] / d['peak_rss_above_start']:.4f}, step time "
        f"{s['step_ms_mean'] / d['step_ms_mean']:.3f}; estimates identical: {identical}"
    )
    if args.json:
        summary = {k: v for k, v in d.items() if k in ("box_cells", "observed_cells")}
        for name, r in (("dense", d), ("sparse", s)):
            for key in ("map_bytes", "peak_rss_above_start", "build_s", "step_ms_mean"):
                summary[f"{name}_{key}"] = r[key]
        summary["identical"] = identical
        print(json.dumps(summary))


if __name__ == "__main__":
    main()
