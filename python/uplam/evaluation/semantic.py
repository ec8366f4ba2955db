"""Per-class IoU and mIoU of a BEV class layer against ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uplam.classes import VOID_ID


@dataclass(frozen=True)
class SemanticIoU:
    """IoU per class (fraction in [0, 1], NaN where a class is absent from both) and mIoU."""

    iou: tuple[float, ...]
    intersection: tuple[int, ...]
    union: tuple[int, ...]
    evaluated_cells: int

    @property
    def miou(self) -> float:
        """Mean over classes present in prediction or ground truth (NaN if none is)."""
        vals = [v for v in self.iou if not np.isnan(v)]
        return float(np.mean(vals)) if vals else float("nan")


def semantic_iou(
    predicted: np.ndarray, ground_truth: np.ndarray, evaluate: np.ndarray, num_classes: int
) -> SemanticIoU:
    """IoU_k = |pred = k and gt = k| / |pred = k or gt = k| over cells where ``evaluate`` holds.

    predicted, ground_truth: (ny, nx) uint8 class ids (``VOID_ID`` = background/void, never a
    class of its own); evaluate: (ny, nx) bool. A predicted class on a ground-truth void cell is
    a false positive of that class. A class id >= num_classes other than ``VOID_ID`` on an
    evaluated cell raises ValueError (map, ground truth and taxonomy of different classes).
    """
    pred = np.asarray(predicted)
    gt = np.asarray(ground_truth)
    mask = np.asarray(evaluate, dtype=bool)
    if pred.shape != gt.shape or pred.shape != mask.shape:
        raise ValueError(
            "predicted, ground_truth, evaluate: shapes differ "
            f"({pred.shape}, {gt.shape}, {mask.shape})"
        )
    p, g = pred[mask], gt[mask]
    for name, ids in (("predicted", p), ("ground_truth", g)):
        stray = ids[(ids >= num_classes) & (ids != VOID_ID)]
        if stray.size:
            raise ValueError(
                f"{name}: class id {int(stray.min())} on an evaluated cell, but there are "
                f"{num_classes} classes (ids 0..{num_classes - 1}, {VOID_ID} = void): "
                "map, ground truth and taxonomy must have the same classes"
            )
    inter, union, iou = [], [], []
    for k in range(num_classes):
        pk, gk = p == k, g == k
        i, u = int(np.count_nonzero(pk & gk)), int(np.count_nonzero(pk | gk))
        inter.append(i)
        union.append(u)
        iou.append(i / u if u else float("nan"))
    return SemanticIoU(tuple(iou), tuple(inter), tuple(union), int(mask.sum()))
