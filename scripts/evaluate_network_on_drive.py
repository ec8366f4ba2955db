"""Pixel-level evaluation of a network checkpoint on a drive with camera labels, next to the
drive's own (simulated) perception.

Usage: python scripts/evaluate_network_on_drive.py CHECKPOINT DRIVE [--every N] [--device D]
       [--json OUT]

DRIVE: a ``synthetic-folder`` drive (``uplam simulate --out DRIVE``). For every N-th frame:
pixel IoU per class / mIoU, AUROC of u for wrong class-predicted pixels, pixel uECE
(``uplam.perception.metrics``), and image-level PQ of sign and light instances
(``uplam.evaluation.panoptic_quality`` rules: a match needs IoU > 0.5), for the checkpoint and,
when the drive carries perception, for that perception too. Prints a table; ``--json`` writes
the figures.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from uplam.classes import PAPER_TAXONOMY
from uplam.data.registry import DataloaderRegistry
from uplam.evaluation import panoptic_quality
from uplam.perception.inference import EvidentialSegmenter
from uplam.perception.metrics import SegmentationMeter


class PanopticAccumulator:
    """Sums TP / FP / FN and matched IoU per thing class over images."""

    def __init__(self, thing_ids: tuple[int, ...]) -> None:
        self.thing_ids = thing_ids
        self.tp = dict.fromkeys(thing_ids, 0)
        self.fp = dict.fromkeys(thing_ids, 0)
        self.fn = dict.fromkeys(thing_ids, 0)
        self.iou = dict.fromkeys(thing_ids, 0.0)

    @staticmethod
    def _class_of(instances: np.ndarray, classes: np.ndarray) -> dict[int, int]:
        out = {}
        for i in np.unique(instances):
            if i == 0:
                continue
            vals, counts = np.unique(classes[instances == i], return_counts=True)
            out[int(i)] = int(vals[np.argmax(counts)])
        return out

    def update(
        self,
        pred_inst: np.ndarray,
        pred_cls: np.ndarray,
        gt_inst: np.ndarray,
        gt_cls: np.ndarray,
    ) -> None:
        pq = panoptic_quality(
            pred_inst,
            self._class_of(pred_inst, pred_cls),
            gt_inst,
            self._class_of(gt_inst, gt_cls),
            self.thing_ids,
        )
        for k in self.thing_ids:
            self.tp[k] += pq.tp[k]
            self.fp[k] += pq.fp[k]
            self.fn[k] += pq.fn[k]
            self.iou[k] += sum(m[2] for m in pq.matches[k])

    def summary(self) -> dict[str, dict[str, float | None]]:
        out = {}
        for k in self.thing_ids:
            denom = self.tp[k] + 0.5 * self.fp[k] + 0.5 * self.fn[k]
            out[PAPER_TAXONOMY.names[k]] = {
                "pq": self.iou[k] / denom if denom else None,
                "sq": self.iou[k] / self.tp[k] if self.tp[k] else None,
                "rq": self.tp[k] / denom if denom else None,
                "tp": self.tp[k],
                "fp": self.fp[k],
                "fn": self.fn[k],
            }
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("drive", type=Path)
    parser.add_argument("--every", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    ds = DataloaderRegistry.default().open(args.drive, name="synthetic-folder")
    seg = EvidentialSegmenter.from_checkpoint(args.checkpoint, args.device)
    k = seg.num_classes
    things = seg.taxonomy.thing_ids
    meters = {"network": SegmentationMeter(k), "drive perception": SegmentationMeter(k)}
    pqs = {"network": PanopticAccumulator(things), "drive perception": PanopticAccumulator(things)}
    seen = dict.fromkeys(meters, False)
    t_net = 0.0
    frames = range(0, len(ds), args.every)
    for i in tqdm(frames, desc="evaluate"):
        frame = ds[i]
        for cam in ds.camera_names:
            gt_cls, gt_inst = ds.labels(i, cam)
            t0 = time.perf_counter()
            per = seg.predict([frame.images[cam]])[0]
            t_net += time.perf_counter() - t0
            outputs = {"network": per}
            if cam in frame.perception:
                outputs["drive perception"] = frame.perception[cam]
            for name, p in outputs.items():
                cls = p.class_map()
                meters[name].update(cls, p.uncertainty, gt_cls)
                pqs[name].update(p.instance, cls, gt_inst, gt_cls)
                seen[name] = True
    results = {
        name: {**meters[name].summary(), "panoptic": pqs[name].summary()}
        for name in meters
        if seen[name]
    }
    results["frames"] = len(frames)
    results["network_seconds_per_image"] = t_net / max(1, len(frames) * len(ds.camera_names))
    for name in meters:
        if not seen[name]:
            continue
        r = results[name]
        iou = ", ".join(
            f"{n} {100 * v:.1f}" if v == v else f"{n} n/a"
            for n, v in zip(seg.taxonomy.names, r["iou"], strict=True)
        )
        pq = ", ".join(
            f"{n} {100 * v['pq']:.1f}" if v["pq"] is not None else f"{n} n/a"
            for n, v in r["panoptic"].items()
        )
        print(
            f"{name:17s} mIoU {100 * r['miou']:.1f} % ({iou}); AUROC(u, wrong) "
            f"{r['error_auroc']:.3f}; pixel uECE {100 * r['pixel_uece']:.1f} %; "
            f"error rate {100 * r['error_rate']:.1f} %; PQ {pq}"
        )
    print(f"frames {results['frames']}, network {results['network_seconds_per_image']:.3f} s/image")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
