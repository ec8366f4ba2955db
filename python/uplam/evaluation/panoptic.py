"""Panoptic quality (PQ, SQ, RQ) of BEV thing instances (Kirillov et al. 2019).

Rules as in the COCO panoptic evaluation: a predicted and a ground-truth segment of the same
class match when IoU > 0.5 (which makes matches unique); the IoU's union leaves out the
predicted cells that fall on void (unlabelled) ground truth; an unmatched predicted segment
with more than half of its cells on void is ignored rather than counted as a false positive.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PanopticQuality:
    """Per-class PQ, SQ, RQ (fractions; NaN where a class has no segments at all)."""

    pq: dict[int, float]
    sq: dict[int, float]
    rq: dict[int, float]
    tp: dict[int, int]
    fp: dict[int, int]
    fn: dict[int, int]
    matches: dict[int, list[tuple[int, int, float]]]
    """class -> [(predicted id, ground-truth id, IoU)]"""


def _segments(instances: np.ndarray, class_of: Mapping[int, int], class_id: int) -> list[int]:
    ids = np.unique(instances[instances != 0])  # a town's grid is mostly 0: sort the rest only
    return [int(i) for i in ids if class_of.get(int(i)) == class_id]


def panoptic_quality(
    predicted_instances: np.ndarray,
    predicted_class_of: Mapping[int, int],
    gt_instances: np.ndarray,
    gt_class_of: Mapping[int, int],
    thing_ids: Iterable[int],
    void: np.ndarray | None = None,
    gt_ids: Iterable[int] | None = None,
    match_iou: float = 0.5,
) -> PanopticQuality:
    """PQ per thing class.

    predicted_instances, gt_instances: (ny, nx) int ids (0 = none); *_class_of: id -> class id;
    void: (ny, nx) bool, True where the ground truth is unlabelled; gt_ids: the ground-truth
    segments to evaluate (default: all in ``gt_instances``), e.g. only those the drive covered.
    """
    pred = np.asarray(predicted_instances)
    gt = np.asarray(gt_instances)
    if pred.shape != gt.shape:
        raise ValueError(
            f"predicted_instances, gt_instances: shapes differ ({pred.shape}, {gt.shape})"
        )
    void_mask = np.zeros(pred.shape, bool) if void is None else np.asarray(void, dtype=bool)
    if void_mask.shape != pred.shape:
        raise ValueError(f"void: expected shape {pred.shape}, got {void_mask.shape}")
    considered = None if gt_ids is None else {int(i) for i in gt_ids}
    out = PanopticQuality({}, {}, {}, {}, {}, {}, {})
    for k in thing_ids:
        p_ids = _segments(pred, predicted_class_of, k)
        g_ids = [g for g in _segments(gt, gt_class_of, k) if considered is None or g in considered]
        p_area = {p: int(np.count_nonzero(pred == p)) for p in p_ids}
        p_void = {p: int(np.count_nonzero((pred == p) & void_mask)) for p in p_ids}
        g_area = {g: int(np.count_nonzero(gt == g)) for g in g_ids}
        matched_p: set[int] = set()
        matched_g: set[int] = set()
        matches: list[tuple[int, int, float]] = []
        for p in p_ids:
            overlap_ids, overlap_counts = np.unique(gt[pred == p], return_counts=True)
            for g, inter in zip(overlap_ids.tolist(), overlap_counts.tolist(), strict=True):
                if g not in g_area:
                    continue
                union = p_area[p] + g_area[g] - inter - p_void[p]
                iou = inter / union if union > 0 else 0.0
                if iou > match_iou:
                    matches.append((p, g, iou))
                    matched_p.add(p)
                    matched_g.add(g)
        tp = len(matches)
        fp = sum(1 for p in p_ids if p not in matched_p and p_void[p] <= 0.5 * p_area[p])
        fn = sum(1 for g in g_ids if g not in matched_g)
        denom = tp + 0.5 * fp + 0.5 * fn
        iou_sum = sum(m[2] for m in matches)
        out.pq[k] = iou_sum / denom if denom else float("nan")
        out.sq[k] = iou_sum / tp if tp else (0.0 if denom else float("nan"))
        out.rq[k] = tp / denom if denom else float("nan")
        out.tp[k], out.fp[k], out.fn[k] = tp, fp, fn
        out.matches[k] = matches
    return out
