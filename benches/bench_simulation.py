"""Benchmark: generating the synthetic drive (town, trajectory, LiDAR, camera, perception).

Usage: python benches/bench_simulation.py [--seed S] [--frames N] [--write DIR] [--json]
       python benches/bench_simulation.py --error-model [--seed S] [--step K]

Generates the default demo drive (or its first N frames) in memory, the way ``drive[i]``
does, and prints the time per stage, frames/s and the total. With --write it then writes
the drive folder (``uplam simulate``'s work) and times that too. It also compares the Rust
ray caster (BVH, rayon) with a brute-force NumPy reference on the same rays of the town.
With --json the last line is one JSON object. --error-model instead prints the statistics
of the simulated perception on every K-th frame (docs/simulation.md quotes them).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time

import numpy as np

from timing import alternating_best_times, require
from uplam.simulation import SyntheticDrive


def numpy_cast(
    boxes: np.ndarray, cylinders: np.ndarray, o: np.ndarray, d: np.ndarray
) -> np.ndarray:
    """Nearest hit parameter of each ray against every box, cylinder and the ground."""
    best = np.where(
        (d[:, 2] < 0) & (o[:, 2] > 0), -o[:, 2] / np.where(d[:, 2] == 0, 1, d[:, 2]), np.inf
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        for cx, cy, hx, hy, yaw, z0, z1 in boxes:
            c, s = np.cos(yaw), np.sin(yaw)
            px, py = o[:, 0] - cx, o[:, 1] - cy
            lo_ = np.stack([c * px + s * py, -s * px + c * py, o[:, 2]], 1)
            ld = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
            lo, hi = np.array([-hx, -hy, z0]), np.array([hx, hy, z1])
            t1, t2 = (lo - lo_) / ld, (hi - lo_) / ld
            t_in = np.nanmax(np.minimum(t1, t2), axis=1)
            t_out = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (t_in <= t_out) & (t_in > 1e-9)
            best = np.where(hit & (t_in < best), t_in, best)
        for cx, cy, r, z0, z1 in cylinders:
            ox, oy = o[:, 0] - cx, o[:, 1] - cy
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = ox * d[:, 0] + oy * d[:, 1]
            disc = b * b - a * (ox**2 + oy**2 - r * r)
            t = (-b - np.sqrt(np.maximum(disc, 0))) / a
            z = o[:, 2] + t * d[:, 2]
            hit = (disc >= 0) & (t > 1e-9) & (z >= z0) & (z <= z1)
            best = np.where(hit & (t < best), t, best)
            for zc, side in ((z1, 1.0), (z0, -1.0)):  # the caps, seen from outside
                tc = (zc - o[:, 2]) / d[:, 2]
                x, y = ox + tc * d[:, 0], oy + tc * d[:, 1]
                hit = ((o[:, 2] - zc) * side > 0) & (tc > 1e-9) & (x * x + y * y <= r * r)
                best = np.where(hit & (tc < best), tc, best)
    return best


def error_model(seed: int, step: int) -> None:
    """Accuracy vs u, confusion matrix, IoU, accuracy vs depth, confusion and detections."""
    from uplam.classes import VOID_ID
    from uplam.simulation.materials import confusable_lut

    drive = SyntheticDrive(seed=seed)
    edges = np.array([0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0001])
    n, ok = np.zeros(10), np.zeros(10)
    conf = np.zeros((5, 5), np.int64)
    dedges = [0, 10, 20, 30, 45, 60, 1e12]
    dn, dok = np.zeros(6), np.zeros(6)
    lut = confusable_lut()
    confused = confusable = 0
    u_confused, u_road, u_right, u_wrong, detections = [], [], [], [], []
    frames = range(0, len(drive), step)
    for i in frames:
        sim = drive.simulate(i, rgb=False)
        per = sim.perception
        pred, truth, u = per.class_map(), sim.classes, per.uncertainty
        m = pred != VOID_ID
        b = np.digitize(u[m], edges) - 1
        np.add.at(n, b, 1)
        np.add.at(ok, b, pred[m] == truth[m])
        u_right.append(u[m & (pred == truth)])
        u_wrong.append(u[m & (pred != truth)])
        g = np.where(truth == VOID_ID, 4, truth)
        q = np.where(pred == VOID_ID, 4, pred)
        np.add.at(conf, (g.ravel(), q.ravel()), 1)
        depth = np.where(np.isfinite(sim.render.depth), sim.render.depth, 1e11)
        db = np.digitize(depth[m], dedges) - 1
        np.add.at(dn, db, 1)
        np.add.at(dok, db, pred[m] == truth[m])
        cm = lut[sim.render.material]
        confused += int((cm & (pred == 0)).sum())
        confusable += int(cm.sum())
        u_confused.append(u[cm & (pred == 0)])
        u_road.append(u[(truth == 0) & (pred == 0)])
        for iid in np.unique(sim.instances[sim.instances > 0]):
            mask = sim.instances == iid
            detections.append((mask.sum(), np.mean(pred[mask] == truth[mask][0]) > 0.5))
    print(f"seed {seed}, {len(frames)} frames (every {step}th); pixels predicted as a class:")
    print("| u | pixels | accuracy |\n| --- | --- | --- |")
    for k in range(10):
        hi = min(edges[k + 1], 1.0)
        print(f"| {edges[k]:.1f}-{hi:.1f} | {int(n[k])} | {100 * ok[k] / max(n[k], 1):.1f} % |")
    print(
        f"\nall: accuracy {100 * ok.sum() / n.sum():.1f} %; mean u "
        f"{np.concatenate(u_right).mean():.3f} where right, "
        f"{np.concatenate(u_wrong).mean():.3f} where wrong"
    )
    names = ["drivable", "marking", "sign", "light", "void"]
    print("\n| truth \\ predicted (%) | " + " | ".join(names) + " |\n| --- |" + " --- |" * 5)
    for r in range(5):
        row = " | ".join(f"{100 * conf[r, c] / max(conf[r].sum(), 1):.1f}" for c in range(5))
        print(f"| {names[r]} | {row} |")
    iou = [conf[k, k] / (conf[k].sum() + conf[:, k].sum() - conf[k, k]) for k in range(4)]
    print("\npixel IoU (%): " + ", ".join(f"{names[k]} {100 * iou[k]:.1f}" for k in range(4)))
    parts = []
    for k in range(6):
        hi = "" if dedges[k + 1] > 1e6 else str(int(dedges[k + 1]))
        parts.append(f"{dedges[k]:.0f}-{hi} m {100 * dok[k] / max(dn[k], 1):.1f} %")
    print("accuracy by depth: " + ", ".join(parts))
    print(
        f"confusable pavement predicted drivable: {100 * confused / confusable:.1f} % of its "
        f"pixels, mean u {np.concatenate(u_confused).mean():.2f} "
        f"(true road predicted drivable: {np.concatenate(u_road).mean():.2f})"
    )
    det = np.array(detections, dtype=float)
    for lo, hi in ((0, 40), (40, 150), (150, 1e9)):
        sel = (det[:, 0] >= lo) & (det[:, 0] < hi)
        top = "" if hi > 1e8 else str(int(hi))
        print(
            f"landmarks with {lo:.0f}-{top} visible px: {100 * det[sel, 1].mean():.0f} % "
            f"detected ({int(sel.sum())} views)"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=None, help="default: the whole drive")
    parser.add_argument("--write", default=None, help="also write the drive folder here")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--error-model", action="store_true")
    parser.add_argument("--step", type=int, default=10, help="--error-model: every K-th frame")
    args = parser.parse_args()
    if args.error_model:
        error_model(args.seed, args.step)
        return

    t0 = time.perf_counter()
    drive = SyntheticDrive(seed=args.seed)
    t_setup = time.perf_counter() - t0
    n = len(drive) if args.frames is None else min(args.frames, len(drive))
    stages = {"lidar": 0.0, "camera": 0.0, "rgb": 0.0, "perception": 0.0, "frame": 0.0}
    t1 = time.perf_counter()
    for i in range(n):
        sim = drive.simulate(i)
        tb = time.perf_counter()
        drive[i]  # the cached simulation, wrapped into a Frame
        stages["frame"] += time.perf_counter() - tb
        for key, value in sim.timings.items():
            stages[key] += value
    t_frames = time.perf_counter() - t1
    total = t_setup + t_frames
    results: dict[str, float | int | str] = {
        "frames": n,
        "drive_length_m": round(float(drive.trajectory.distance[n - 1]), 1),
        "setup_s": t_setup,
        "frames_s": t_frames,
        "total_s": total,
        "frames_per_s": n / t_frames,
        "cpu_count": os.cpu_count() or 0,
        "load_avg_1min": os.getloadavg()[0],
    }
    print(
        f"setup (town {len(drive.world.landmarks)} landmarks, trajectory) {t_setup:6.2f} s; "
        f"{n} frames ({results['drive_length_m']} m) in {t_frames:6.2f} s = "
        f"{n / t_frames:5.1f} frames/s; total {total:6.2f} s"
    )
    for key, value in stages.items():
        results[f"{key}_ms_per_frame"] = 1000 * value / n
        print(f"  {key:10s} {1000 * value / n:7.1f} ms/frame")

    if args.write:
        from uplam.datasets.folder import write_drive

        out = args.write
        if os.path.exists(out):
            shutil.rmtree(out)
        tw = time.perf_counter()
        write_drive(drive, out)
        t_write = time.perf_counter() - tw
        size = sum(
            os.path.getsize(os.path.join(r, f)) for r, _, files in os.walk(out) for f in files
        )
        results["write_s"] = t_write
        results["write_mb"] = size / 1e6
        print(f"write {out}: {t_write:6.2f} s, {size / 1e6:7.1f} MB")

    # Rust BVH ray casting vs a brute-force NumPy reference, on camera rays of frame 0
    arrays = drive.world.objects.arrays()
    rng = np.random.default_rng(0)
    pose = drive.gt_poses[0] @ drive.camera.T_vehicle_camera
    k = 4000
    pix = np.column_stack(
        [
            rng.uniform(0, drive.camera.calibration.width, k),
            rng.uniform(0, drive.camera.calibration.height, k),
        ]
    )
    K = drive.camera.intrinsics
    d_cam = np.column_stack(
        [(pix[:, 0] - K[0, 2]) / K[0, 0], (pix[:, 1] - K[1, 2]) / K[1, 1], np.ones(k)]
    )
    dirs = np.ascontiguousarray(d_cam @ pose[:3, :3].T)
    origins = np.ascontiguousarray(np.broadcast_to(pose[:3, 3], dirs.shape))
    limit = np.array([drive.config.camera.max_depth_m])
    rust = drive.world.scene.cast_rays(origins, dirs, limit)["t"]
    ref = numpy_cast(arrays["boxes"], arrays["cylinders"], origins, dirs)
    ref = np.where(ref < limit[0], ref, np.inf)
    agree = float(
        np.mean(np.isclose(rust, ref, rtol=1e-9, atol=1e-9) | (np.isinf(rust) & np.isinf(ref)))
    )
    require(agree == 1.0, f"ray hits agree for {100 * agree:.2f} % of the rays only")
    times = alternating_best_times(
        {
            "rust": lambda: drive.world.scene.cast_rays(origins, dirs, limit),
            "numpy": lambda: numpy_cast(arrays["boxes"], arrays["cylinders"], origins, dirs),
        },
        3,
    )
    t_rust, t_numpy = times["rust"], times["numpy"]
    results.update(
        rays=k,
        primitives=int(len(arrays["boxes"]) + len(arrays["cylinders"])),
        rays_per_s_rust=k / t_rust,
        rays_per_s_numpy=k / t_numpy,
        ray_ratio=t_numpy / t_rust,
        ray_agreement=agree,
    )
    print(
        f"ray casting ({results['primitives']} primitives): "
        f"rust {k / t_rust / 1e6:6.2f} M rays/s   numpy {k / t_numpy / 1e6:8.4f} M rays/s   "
        f"ratio {t_numpy / t_rust:7.1f}   "
        f"agreement {agree:.4f}"
    )
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
