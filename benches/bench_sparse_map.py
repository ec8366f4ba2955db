"""Benchmark: localizing along a long diagonal drive in a dense GlobalMap vs a SparseGlobalMap.

Usage: python benches/bench_sparse_map.py [--length-m L] [--frames F] [--particles P]
       [--store] [--json]

Scene: a straight road of ``L`` meters (default 3000) at 45 degrees, 14 m of drivable with edge
and dashed lane lines and a 0.6 m sign every 40 m on each side, at 0.1 m cells: the observed
cells are a few percent of the bounding box. Each contender runs in its own process (so that
its peak RSS is its own): build the map (dense: the box raster the localizer used before;
sparse: the cells), then ``F`` filter steps of ``P`` particles (the full method) driving 2 m
per frame from the road's middle, with local maps observed from the map at the true pose.
With ``--store`` a third contender localizes in a tile store of the same map
(``TileStoreGlobalMap``, needs the dask extra), written once beforehand (not timed). The runs
must give identical estimates.

Prints the figures and, with --json, a last line with one JSON object: box_cells,
observed_cells, dense / sparse map bytes, peak RSS above the imports, map build seconds,
mean step milliseconds, and whether the estimates are identical.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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


def status_bytes(field: str) -> int:
    """A memory figure of /proc/self/status (VmRSS, VmHWM), bytes."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    return 0


def reset_peak_rss() -> None:
    """Restart the peak (VmHWM) at the current RSS (Linux >= 4.0), so that the scene's own
    temporaries do not count."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def write_store(path: str, length_m: float) -> None:
    """The road as a tile store: one measurement per cell, alpha 10 for its class, 1 for the
    others (so every aggregator gives the road's classes)."""
    from uplam.classes import PAPER_TAXONOMY
    from uplam.distributed import write_map
    from uplam.mapping import PanopticMap
    from uplam.mapping.landmarks import LandmarkData
    from uplam.mapping.panoptic_map import RawCells
    from uplam.mapping.quantization import EVIDENCE_FRAC_BITS, LOG_ODDS_FRAC_BITS

    ix, iy, classes, instances = road_cells(length_m)
    order = np.lexsort((ix, iy))
    ix, iy, classes, instances = ix[order], iy[order], classes[order], instances[order]
    alpha = np.ones((ix.size, 4), np.float32)
    alpha[np.arange(ix.size), classes] = 10.0
    q = alpha / alpha.sum(axis=1, keepdims=True)
    raw = RawCells(
        ix=ix,
        iy=iy,
        counts=np.ones(ix.size, np.uint32),
        evidence=(alpha.astype(np.float64) * 2.0**EVIDENCE_FRAC_BITS).astype(np.uint64),
        log_odds=np.round(np.log(q / (1 - q)) * 2.0**LOG_ODDS_FRAC_BITS).astype(np.int64),
        latest_alpha=alpha,
        latest_timestamp=np.zeros(ix.size),
        instances=instances,
    )
    ids = np.unique(instances[instances > 0])
    first = np.searchsorted(instances[order := np.argsort(instances, kind="stable")], ids)
    landmarks = LandmarkData(
        ids=ids.astype(np.int64),
        class_ids=np.full(ids.size, 2, np.uint8),
        point_sums=np.column_stack(
            [(ix[order][first] + 0.5) * RES, (iy[order][first] + 0.5) * RES, np.full(ids.size, 2.0)]
        ),
        num_points=np.ones(ids.size, np.int64),
        observations=np.ones(ids.size, np.int64),
    )
    pm = PanopticMap.from_raw_cells(raw, PAPER_TAXONOMY, RES, landmarks=landmarks)
    write_map(pm, path)


def run_one(
    mode: str, length_m: float, frames: int, particles: int, store: str | None = None
) -> dict[str, object]:
    from uplam.config.models import LocalizationConfig
    from uplam.geometry import GridWindow
    from uplam.localization import GlobalMap, ParticleFilter, SparseGlobalMap, TileStoreGlobalMap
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
    base = status_bytes("VmRSS")
    reset_peak_rss()
    t0 = time.perf_counter()
    if mode == "dense":
        cls = np.full(extent.shape, 255, np.uint8)
        inst = np.zeros(extent.shape, np.int32)
        cls[iy - extent.iy0, ix - extent.ix0] = classes
        inst[iy - extent.iy0, ix - extent.ix0] = instances
        gm: GlobalMap | SparseGlobalMap | TileStoreGlobalMap = GlobalMap(extent, cls, inst, 4)
        del cls, inst
        map_bytes = int(gm.classes.nbytes + gm.instances.nbytes + gm._labels.nbytes)
    elif mode == "store":
        gm = TileStoreGlobalMap(str(store))
        map_bytes = 0  # nothing held beyond the tile index and the cached windows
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
    windows = gm.cached_windows() if not isinstance(gm, GlobalMap) else [gm.window]
    peak = status_bytes("VmHWM")
    return {
        "mode": mode,
        "box_cells": int(extent.nx * extent.ny),
        "observed_cells": int(ix.size),
        "map_bytes": map_bytes,
        "largest_window_cells": int(max(w.nx * w.ny for w in windows)),
        "peak_rss_above_start": int(peak - base),
        "build_s": build_s,
        "step_ms_mean": float(np.mean(step_ms[1:])),
        "step_ms_max": float(np.max(step_ms)),
        "final_error_m": float(np.hypot(*(np.array(estimates[-1][:2]) - pose[:2]))),
        "estimates": np.array(estimates).tolist(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--length-m", type=float, default=3000.0)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--store", action="store_true", help="also localize in a tile store")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--mode", choices=["dense", "sparse", "store"], help=argparse.SUPPRESS)
    parser.add_argument("--store-path", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.mode:
        result = run_one(args.mode, args.length_m, args.frames, args.particles, args.store_path)
        print(json.dumps(result))
        return
    results = {}
    with tempfile.TemporaryDirectory() as scratch:
        modes = ["sparse", "dense"]
        store_path = str(Path(scratch) / "road.zarr")
        if args.store:
            t0 = time.perf_counter()
            write_store(store_path, args.length_m)
            print(f"tile store written in {time.perf_counter() - t0:.1f} s (not timed below)")
            modes.append("store")
        for mode in modes:
            cmd = [sys.executable, __file__, "--mode", mode, "--length-m", str(args.length_m)]
            cmd += ["--frames", str(args.frames), "--particles", str(args.particles)]
            cmd += ["--store-path", store_path]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            results[mode] = json.loads(out.strip().splitlines()[-1])
    d, s = results["dense"], results["sparse"]
    identical = all(r["estimates"] == d["estimates"] for r in results.values())
    require(identical, "the windowed maps' estimates differ from the dense map's")
    mb = 1 / 2**20
    print(
        f"road {args.length_m:.0f} m at 45 deg, {RES} m cells: box {d['box_cells']:,} cells, "
        f"observed {d['observed_cells']:,} ({100 * d['observed_cells'] / d['box_cells']:.1f} %)"
    )
    for name, r in results.items():
        peak = r["peak_rss_above_start"] * mb
        print(
            f"{name:>6}: map {r['map_bytes'] * mb:9.1f} MiB, peak RSS +{peak:8.1f} MiB, "
            f"build {r['build_s']:6.2f} s, step {r['step_ms_mean']:6.2f} ms (max "
            f"{r['step_ms_max']:.0f}) "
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
        for name, r in results.items():
            for key in ("map_bytes", "peak_rss_above_start", "build_s", "step_ms_mean"):
                summary[f"{name}_{key}"] = r[key]
        summary["identical"] = identical
        print(json.dumps(summary))


if __name__ == "__main__":
    main()
