"""How well predicted instance segments cover the ground-truth landmark footprints: a
diagnostic next to PQ (which only counts matches at IoU > 0.5)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from uplam.data.ground_truth import GroundTruthMap
from uplam.evaluation.windows import align_to_window
from uplam.geometry.grid import GridWindow


@dataclass(frozen=True)
class FootprintCoverage:
    """Per ground-truth landmark of one class whose footprint has an observed cell:
    ``footprint_cells``, ``observed_cells`` (cells of the footprint the map observed),
    ``instance_cells`` (footprint cells carrying any predicted instance id) and ``best_iou``
    (largest IoU of one predicted segment with the footprint), each (n,)."""

    footprint_cells: np.ndarray
    observed_cells: np.ndarray
    instance_cells: np.ndarray
    best_iou: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        """Medians over the landmarks (cells; IoU as a fraction) and the landmark count."""

        def median(a: np.ndarray) -> float | None:
            return round(float(np.median(a)), 4) if a.size else None

        return {
            "landmarks": int(self.footprint_cells.size),
            "median_footprint_cells": median(self.footprint_cells),
            "median_observed_cells": median(self.observed_cells),
            "median_instance_cells": median(self.instance_cells),
            "median_best_iou": median(self.best_iou),
            "matchable": int(np.count_nonzero(self.best_iou > 0.5)),
        }


def footprint_coverage(
    instances: np.ndarray,
    counts: np.ndarray,
    window: GridWindow,
    ground_truth: GroundTruthMap,
    class_id: int,
) -> FootprintCoverage:
    """Coverage of every ground-truth landmark of ``class_id`` by a map's instance layer.

    instances: (ny, nx) int32 predicted instance ids (0 = none), counts: (ny, nx)
    observations, both over ``window`` (same resolution as the ground truth).
    """
    gw = ground_truth.window
    inst = align_to_window(np.asarray(instances), window, gw, 0)
    observed = align_to_window(np.asarray(counts), window, gw, 0) > 0
    table = ground_truth.landmarks
    ids = [int(i) for i, c in zip(table.ids, table.class_ids, strict=True) if int(c) == class_id]
    gt_inst = ground_truth.instances
    boxes = ndimage.find_objects(gt_inst)
    rows: list[tuple[int, int, int, float]] = []
    for lid in ids:
        if lid < 1 or lid > len(boxes) or boxes[lid - 1] is None:
            continue
        box = boxes[lid - 1]
        foot = gt_inst[box] == lid
        seen = int(np.count_nonzero(foot & observed[box]))
        if seen == 0:
            continue
        pred = inst[box]
        under = pred[foot]
        best = 0.0
        for pid in np.unique(under[under > 0]):
            seg = inst == pid  # the whole segment, also outside the footprint's box
            inter = int(np.count_nonzero(under == pid))
            best = max(best, inter / (int(foot.sum()) + int(seg.sum()) - inter))
        rows.append((int(foot.sum()), seen, int(np.count_nonzero(under > 0)), best))
    arr = np.array(rows, dtype=np.float64).reshape(-1, 4)
    return FootprintCoverage(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3])
