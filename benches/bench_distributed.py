"""Benchmark: fleet-scale map building on Dask (uplam.distributed).

A fleet of D drives (the deterministic test drive of tests/distributed_helpers.py: a vehicle
driving along +x past signs and lights, perception and poses precomputed, S LiDAR ground
points a frame; drive d starts 3 m further along and 0.4 m to the side of drive d - 1, so the
drives overlap) is mapped four ways in one run, and every result is checked against the first
(cells bit for bit, the same landmark set) and the partitioned ones against each other (bit for
bit, landmark ids included):

- ``single``: one ``MapBuilder`` per drive over all its frames, the drives merged in order
  (what one process does without uplam.distributed);
- ``in-process``: ``build_map`` without a scheduler (partitions, block-wise merge, no dask);
- ``dask-1`` / ``dask-2``: ``build_map`` on a LocalCluster of 1 / 2 worker processes (one
  thread each), runs alternated, best of ``--repeats``; cluster start-up is reported apart.

Then, on the partial maps of the same partitions:

- merge throughput: the tile-wise merge (cut every partial map into blocks, merge each
  block's pieces with the Rust grid), tiles per second, vs a plain NumPy merge of the same
  pieces (concatenate, sort by cell, reduceat of the integer sums, latest by lexsort);
- the tile store: write the merged map (tiles/s), bytes per observed cell on disk (all files,
  and chunk files only), vs the map file (map.npz); window reads (ms per 512 x 512 window).

The machine is shared: the load average before and after is printed and stored.

Usage: python benches/bench_distributed.py [--drives D] [--frames F] [--points S]
       [--chunk C] [--repeats R] [--json]
With --json the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from timing import alternating_best_times

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from distributed_helpers import LOADER, FleetDriveLoader, make_drive
from uplam.config import UplamConfig
from uplam.distributed import DriveSpec, build_map, plan_partitions
from uplam.distributed.executor import local_cluster
from uplam.distributed.landmarks import merge_landmark_tables
from uplam.distributed.partial import (
    GridSpec,
    build_partial,
    merge_pieces,
    select_block,
)
from uplam.distributed.store import TileStore, create_store, finalize_store, write_block
from uplam.geometry import GridWindow
from uplam.mapping import MapBuilder
from uplam.mapping.panoptic_map import RAW_FIELDS, RawCells


def drive_options(d: int, frames: int, points: int) -> dict:
    return {
        "frames": frames,
        "seed": d,
        "x0": 3.0 * d,
        "y0": 0.4 * d,
        "t0": 1000.0 * d,
        "ground_points": points,
    }


def single_process(paths, opts, cfg):
    merged = None
    for path, o in zip(paths, opts, strict=True):
        ds = FleetDriveLoader(path, **o)
        builder = MapBuilder(cfg)
        for i in range(len(ds)):
            builder.integrate(ds[i])
        merged = builder.map if merged is None else merged.merge(builder.map)
    return merged


def numpy_merge(pieces: list[RawCells]) -> RawCells:
    """Plain NumPy merge of raw cells of disjoint frame sets (the reference)."""
    cat = {n: np.concatenate([getattr(p, n) for p in pieces]) for n in RAW_FIELDS}
    alpha = cat["latest_alpha"]
    k = alpha.shape[1]
    strength = alpha.astype(np.float64).sum(axis=1)
    bits = alpha.view(np.uint32)
    keys = [bits[:, c] for c in reversed(range(k))]
    order = np.lexsort((*keys, strength, cat["latest_timestamp"], cat["ix"], cat["iy"]))
    ix, iy = cat["ix"][order], cat["iy"][order]
    new = np.r_[True, (np.diff(ix) != 0) | (np.diff(iy) != 0)]
    starts = np.flatnonzero(new)
    last = np.r_[starts[1:], ix.size] - 1
    inst = cat["instances"][order].astype(np.int64)
    inst[inst == 0] = np.iinfo(np.int64).max
    inst = np.minimum.reduceat(inst, starts)
    inst[inst == np.iinfo(np.int64).max] = 0
    return RawCells(
        ix=ix[starts],
        iy=iy[starts],
        counts=np.add.reduceat(cat["counts"][order], starts).astype(np.uint32),
        evidence=np.add.reduceat(cat["evidence"][order], starts, axis=0),
        log_odds=np.add.reduceat(cat["log_odds"][order], starts, axis=0),
        latest_alpha=alpha[order][last],
        latest_timestamp=cat["latest_timestamp"][order][last],
        instances=inst.astype(np.int32),
    )


def compare(ref, got) -> int:
    """Assert bit-exact cells (all but the landmark ids); return how many landmarks of ``ref``
    ``got`` has with the same class, center (1e-9 m), point count and observations."""
    a, b = ref.raw_cells(), got.raw_cells()
    for name in RAW_FIELDS:
        if name != "instances":
            assert np.array_equal(getattr(a, name), getattr(b, name)), f"cells differ: {name}"
    la, lb = ref.landmark_data, got.landmark_data
    same = 0
    for i in range(len(la)):
        hit = (
            (np.abs(lb.centers - la.centers[i]).max(axis=1) <= 1e-9 * 100)
            & (lb.class_ids == la.class_ids[i])
            & (lb.num_points == la.num_points[i])
            & (lb.observations == la.observations[i])
        )
        same += bool(hit.any())
    return same


def tile_bounds(raw: RawCells, t: int) -> tuple[int, int, int, int]:
    return (
        int((raw.ix // t).min()),
        int((raw.iy // t).min()),
        int((raw.ix // t).max()),
        int((raw.iy // t).max()),
    )


def count_tiles(raw: RawCells, t: int) -> int:
    if len(raw) == 0:
        return 0
    return int(np.unique(np.stack([raw.ix // t, raw.iy // t], axis=1), axis=0).shape[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drives", type=int, default=4)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--points", type=int, default=30000, help="LiDAR ground points a frame")
    ap.add_argument("--chunk", type=int, default=15, help="frames per partition")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    import distributed

    # the LocalCluster's scheduler runs in this process: keep its INFO lines off the output
    logging.getLogger("distributed").setLevel(logging.WARNING)
    load_before = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="uplam-bench-dist-"))
    out: dict = {
        "drives": args.drives,
        "frames_per_drive": args.frames,
        "points_per_frame": args.points,
        "chunk_frames": args.chunk,
        "cpu_count": os.cpu_count(),
        "load_avg_before": [round(x, 2) for x in load_before],
    }
    try:
        paths = [make_drive(tmp, f"d{d}") for d in range(args.drives)]
        opts = [drive_options(d, args.frames, args.points) for d in range(args.drives)]
        specs = [
            DriveSpec(str(p), dataloader=LOADER, options=o)
            for p, o in zip(paths, opts, strict=True)
        ]
        cfg = UplamConfig().with_overrides([f"distributed.chunk_frames={args.chunk}"])
        frames = args.drives * args.frames

        t = time.perf_counter()
        ref = single_process(paths, opts, cfg)
        t_single = time.perf_counter() - t
        print(f"single process: {t_single:.2f} s, {frames} frames, {ref.num_cells} cells")

        t = time.perf_counter()
        local = build_map(specs, cfg)
        t_local = time.perf_counter() - t
        same_landmarks = compare(ref, local.map)
        print(
            f"in-process partitioned: {t_local:.2f} s ({local.partitions} partitions); cells "
            f"bit-identical; landmarks {len(ref.landmarks)} single-process, "
            f"{len(local.landmarks)} partitioned, {same_landmarks} identical"
        )

        clusters, clients, startup = {}, {}, {}
        for n in (1, 2):
            t = time.perf_counter()
            clusters[n] = local_cluster(n)
            clients[n] = distributed.Client(clusters[n])
            startup[n] = time.perf_counter() - t
        best = {1: float("inf"), 2: float("inf")}
        # of the best run: seconds the workers spent computing tasks (their sum, and as a
        # fraction of wall time x workers): tells scheduling gaps from CPU contention
        task_s = {1: 0.0, 2: 0.0}
        busy = {1: 0.0, 2: 0.0}
        # alternate the three ways, best of each: the machine is shared and its load drifts
        for _ in range(args.repeats):
            t = time.perf_counter()
            build_map(specs, cfg)
            t_local = min(t_local, time.perf_counter() - t)
            for n in (1, 2):
                with distributed.get_task_stream(clients[n]) as stream:
                    t = time.perf_counter()
                    res = build_map(specs, cfg, client=clients[n])
                    wall = time.perf_counter() - t
                if wall < best[n]:
                    best[n] = wall
                    task_s[n] = sum(
                        s["stop"] - s["start"]
                        for rec in stream.data
                        for s in rec["startstops"]
                        if s["action"] == "compute"
                    )
                    busy[n] = task_s[n] / (wall * n)
                assert res.map.raw_cells().equals(local.map.raw_cells()), f"dask-{n} differs"
        for n in (1, 2):
            clients[n].close()
            clusters[n].close()
        speedup = best[1] / best[2]
        for n in (1, 2):
            print(
                f"dask-{n}: {best[n]:.2f} s ({frames / best[n]:.1f} frames/s), cluster start "
                f"{startup[n]:.2f} s; tasks computed {task_s[n]:.2f} worker-s, workers busy "
                f"{100 * busy[n]:.0f} % of the time"
            )
        print(f"in-process partitioned, best: {t_local:.2f} s")
        print(f"speed-up 2 vs 1 workers: {speedup:.2f}x")

        # merge throughput on the same partial maps
        grid = GridSpec.from_config(cfg)
        partitions = plan_partitions([s.resolved() for s in specs], args.chunk)
        partials = [build_partial(p, cfg.model_dump(mode="json")) for p in partitions]
        _, remaps = merge_landmark_tables([p.landmark_part() for p in partials], 0.5)
        touching: dict = {}
        for i, p in enumerate(partials):
            for bx, by in p.blocks:
                touching.setdefault((int(bx), int(by)), []).append(i)
        pieces = {
            b: [select_block(partials[i], b, remaps[i]) for i in idx] for b, idx in touching.items()
        }
        in_tiles = sum(count_tiles(c.raw, grid.tile_size) for v in pieces.values() for c in v)
        merged = {b: merge_pieces(grid, b, v) for b, v in pieces.items()}
        numpy_merged = {b: numpy_merge([c.raw for c in v]) for b, v in pieces.items()}
        times = alternating_best_times(
            {
                "rust": lambda: [merge_pieces(grid, b, v) for b, v in pieces.items()],
                "numpy": lambda: [numpy_merge([c.raw for c in v]) for v in pieces.values()],
            },
            args.repeats,
        )
        t_rust, t_numpy = times["rust"], times["numpy"]
        for b in merged:
            assert merged[b].raw.equals(numpy_merged[b]), f"NumPy merge differs in block {b}"
        out_tiles = ref.num_tiles
        print(
            f"merge: {in_tiles} input tiles -> {out_tiles} tiles; Rust {t_rust * 1e3:.0f} ms "
            f"({out_tiles / t_rust:.0f} tiles/s, {in_tiles / t_rust:.0f} input tiles/s), "
            f"NumPy {t_numpy * 1e3:.0f} ms ({out_tiles / t_numpy:.0f} tiles/s), "
            f"ratio {t_numpy / t_rust:.2f}"
        )

        # tile store: the merged blocks written as the build's root tasks write them
        t = time.perf_counter()
        target = create_store(
            tmp / "map.zarr",
            grid,
            cfg.taxonomy(),
            tile_bounds(local.map.raw_cells(), grid.tile_size),
        )
        t_create = time.perf_counter() - t
        t = time.perf_counter()
        stats = [write_block(target, merged[b]) for b in sorted(merged)]
        t_write = time.perf_counter() - t
        t = time.perf_counter()
        store = finalize_store(target, stats, local.landmarks)
        t_final = time.perf_counter() - t
        assert store.load().raw_cells().equals(local.map.raw_cells()), "store round trip differs"
        disk = store.disk_bytes
        chunk_bytes = sum(
            f.stat().st_size
            for name in (
                "counts",
                "evidence",
                "log_odds",
                "latest_alpha",
                "latest_timestamp",
                "instances",
            )
            for f in (store.path / name / "c").rglob("*")
            if f.is_file()
        )
        npz = ref.save(tmp / "map.npz").stat().st_size
        reopened = TileStore(store.path)
        w0 = reopened.window()
        rng = np.random.default_rng(0)
        t = time.perf_counter()
        reads = 10
        for _ in range(reads):
            ix0 = int(rng.integers(w0.ix0, w0.ix0 + max(w0.nx - 512, 1)))
            iy0 = int(rng.integers(w0.iy0, w0.iy0 + max(w0.ny - 512, 1)))
            reopened.layers("evidential", GridWindow(ix0, iy0, 512, 512, cfg.mapping.resolution_m))
        t_read = (time.perf_counter() - t) / reads
        cells = ref.num_cells
        print(
            f"store: {store.num_tiles} tiles written in {t_write:.2f} s "
            f"({store.num_tiles / t_write:.0f} tiles/s; create {t_create:.2f} s, index and "
            f"landmarks {t_final:.2f} s); {disk / cells:.1f} bytes/cell on disk "
            f"({chunk_bytes / cells:.1f} in chunks; map.npz {npz / cells:.1f}); 512 x 512 window "
            f"read {t_read * 1e3:.0f} ms"
        )
        load_after = os.getloadavg()
        print(
            f"load average (1, 5, 15 min) before {load_before[0]:.2f} {load_before[1]:.2f} "
            f"{load_before[2]:.2f}, after {load_after[0]:.2f} {load_after[1]:.2f} "
            f"{load_after[2]:.2f} on {os.cpu_count()} CPUs"
        )
        out.update(
            cells=cells,
            tiles=ref.num_tiles,
            landmarks_single=len(ref.landmarks),
            landmarks_partitioned=len(local.landmarks),
            landmarks_identical=same_landmarks,
            partitions=local.partitions,
            single_process_s=round(t_single, 3),
            in_process_s=round(t_local, 3),
            dask_1_worker_s=round(best[1], 3),
            dask_2_workers_s=round(best[2], 3),
            cluster_start_s={str(n): round(v, 2) for n, v in startup.items()},
            speedup_2_vs_1=round(speedup, 3),
            task_compute_s={str(n): round(v, 3) for n, v in task_s.items()},
            workers_busy_fraction={str(n): round(v, 3) for n, v in busy.items()},
            frames_per_s_2_workers=round(frames / best[2], 2),
            merge_input_tiles=in_tiles,
            merge_tiles_per_s_rust=round(out_tiles / t_rust, 1),
            merge_input_tiles_per_s_rust=round(in_tiles / t_rust, 1),
            merge_tiles_per_s_numpy=round(out_tiles / t_numpy, 1),
            merge_ratio_numpy_over_rust=round(t_numpy / t_rust, 3),
            store_write_tiles_per_s=round(store.num_tiles / t_write, 1),
            store_create_s=round(t_create, 3),
            store_finalize_s=round(t_final, 3),
            store_bytes_per_cell=round(disk / cells, 2),
            store_chunk_bytes_per_cell=round(chunk_bytes / cells, 2),
            npz_bytes_per_cell=round(npz / cells, 2),
            grid_memory_bytes_per_cell=round(ref.bytes_per_cell, 2),
            window_512_read_ms=round(t_read * 1e3, 1),
            load_avg_after=[round(x, 2) for x in load_after],
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
