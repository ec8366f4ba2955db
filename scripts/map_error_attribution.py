"""Where the demo map's mIoU goes: the mapping drive with parts of the error model switched off.

An analysis, not a tuning: the demo and every default stay as they are. For each variant the
mapping drive of ``uplam demo --seed SEED`` is simulated with the named perception / association
settings changed, the map is built (all frames, ``MapBuilder.final_map``) and the evidential
layer is scored against the ground truth exactly as the demo scores it (Table III). Two extra
columns score the same map over a subset of its cells: those with at least two measurements,
and those with ``u~ < 0.5``.

Usage: ``python scripts/map_error_attribution.py [--seed 0] [--variants default,range_20m]``.
Prints one markdown row per variant (about one minute each on 2 cores, two for 128 beams).
The ``lidar_os1_*`` variants swap the KITTI-like HDL-64E for the paper's sensor family.
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

from uplam.config import UplamConfig
from uplam.demo import demo_config
from uplam.evaluation.map_scores import evaluate_map, subset_mious
from uplam.mapping import MapBuilder
from uplam.simulation import SyntheticDrive

NO_PERTURBATIONS = {
    "false_detections_per_frame": 0.0,
    "confusion_fraction": [0.0, 0.0, 0.0],
    "landmark_miss_probability": 0.0,
    "leak_px": 0,
}
OUSTER_OS1 = {"fov_up_rad": math.radians(22.5), "fov_down_rad": math.radians(-22.5)}
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "no_false_detections": {"simulation": {"perception": {"false_detections_per_frame": 0.0}}},
    "no_confusion": {"simulation": {"perception": {"confusion_fraction": [0.0, 0.0, 0.0]}}},
    "no_score_noise": {"simulation": {"perception": {"score_noise": 0.0}}},
    "range_20m": {"association": {"max_range_m": 20.0}},
    "no_perturbations": {"simulation": {"perception": NO_PERTURBATIONS}},
    # the paper's sensor family instead of KITTI's HDL-64E (+2.0 .. -24.8 deg): Ouster OS1,
    # +-22.5 deg, 64 or 128 beams (the paper's car has a 128-beam Ouster)
    "lidar_os1_64": {"simulation": {"lidar": OUSTER_OS1}},
    "lidar_os1_128": {"simulation": {"lidar": {**OUSTER_OS1, "beams": 128}}},
}


def _update(data: dict[str, Any], changes: dict[str, Any]) -> None:
    for key, value in changes.items():
        if isinstance(value, dict):
            _update(data[key], value)
        else:
            data[key] = value


def score(seed: int, changes: dict[str, Any]) -> dict[str, Any]:
    """Build the variant's map and score it; IoU values in percent."""
    data = demo_config(UplamConfig(), seed=seed).model_dump(mode="json")
    _update(data, changes)
    cfg = UplamConfig.model_validate(data)
    start = time.perf_counter()
    drive = SyntheticDrive(cfg)
    builder = MapBuilder(cfg)
    for i in range(len(drive)):
        builder.integrate(drive.frame_of(drive.simulate(i, rgb=False)))
    panoptic_map = builder.final_map()
    gt, taxonomy = drive.gt_map, cfg.taxonomy()
    layers = panoptic_map.layers("evidential", probabilities=False)
    scores = evaluate_map(layers, layers.window, panoptic_map.landmarks, gt, taxonomy).to_dict()
    seen_twice, confident = subset_mious(layers, layers.window, gt, taxonomy)
    subsets = {
        "count >= 2": (100.0 * seen_twice.miou, seen_twice.share),
        "u~ < 0.5": (100.0 * confident.miou, confident.share),
    }
    return {
        "iou": scores["iou"],
        "miou": scores["miou"],
        "uece": scores["uece"],
        "sign_pq": scores["pq"]["sign"],
        "subsets": subsets,
        "seconds": time.perf_counter() - start,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0, help="simulation.seed (the town)")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names")
    args = parser.parse_args()
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    print(
        "| variant | drivable | marking | sign | light | mIoU | uECE | sign PQ "
        "| mIoU, count >= 2 (share of cells) | mIoU, u~ < 0.5 (share) | s |"
    )
    print("| --- " * 11 + "|")
    for name in names:
        r = score(args.seed, VARIANTS[name])
        iou = [r["iou"][k] for k in ("drivable", "marking", "sign", "light")]
        cells = " | ".join(f"{v:.1f}" if v is not None else "-" for v in iou)
        (m2, s2), (mu, su) = r["subsets"]["count >= 2"], r["subsets"]["u~ < 0.5"]
        pq = "-" if r["sign_pq"] is None else f"{r['sign_pq']:.1f}"
        print(
            f"| {name} | {cells} | {r['miou']:.1f} | {r['uece']:.1f} | {pq} "
            f"| {m2:.1f} ({100 * s2:.0f} %) | {mu:.1f} ({100 * su:.0f} %) | {r['seconds']:.0f} |",
            flush=True,
        )
    print(f"seed {args.seed}; IoU, mIoU, uECE, PQ in percent; evidential map", flush=True)


if __name__ == "__main__":
    main()
