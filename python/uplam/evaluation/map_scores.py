"""All mapping metrics of SPEC 5 for one map against a ground-truth BEV map.

Evaluated cells: observed in the map (count > 0) and known in the ground truth. Ground-truth
void (``VOID_ID``, labelled background such as sidewalks) is part of that set, so a class
predicted there is a false positive; ground-truth cells the map never observed are not counted
(mapping coverage is a separate question from mapping accuracy). Thing instances (PQ) are
compared on the ground-truth window; a ground-truth instance is evaluated when one of its cells
lies within ``ceil(coverage_margin_m / resolution)`` cells of an evaluated cell along each axis
(a square: the margin along the axes, up to 1.41 times it diagonally), so landmarks the drive
never came near do not count as misses. uECE and the calibration curve cover the evaluated
cells that carry a class. Landmark centers are matched one-to-one per class within
``center_gate_m``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from scipy import ndimage

from uplam.classes import VOID_ID, ClassTaxonomy
from uplam.data.ground_truth import GroundTruthMap
from uplam.data.landmarks import LandmarkTable
from uplam.evaluation.calibration import CalibrationCurve, calibration_curve
from uplam.evaluation.landmarks import LandmarkCenterErrors, match_landmark_centers
from uplam.evaluation.panoptic import PanopticQuality, panoptic_quality
from uplam.evaluation.semantic import SemanticIoU, semantic_iou
from uplam.evaluation.windows import align_to_window
from uplam.geometry.grid import GridWindow

if TYPE_CHECKING:
    from uplam.config import UplamConfig


class MapLayersLike(Protocol):
    """Dense layers of a map over a window (see ``PanopticMap.layers``); read-only."""

    @property
    def classes(self) -> np.ndarray: ...
    @property
    def uncertainty(self) -> np.ndarray: ...
    @property
    def counts(self) -> np.ndarray: ...
    @property
    def instances(self) -> np.ndarray: ...


@dataclass(frozen=True)
class MapScores:
    """Every mapping metric; fractions internally, percent in :meth:`to_dict`."""

    taxonomy: ClassTaxonomy
    semantic: SemanticIoU
    panoptic: PanopticQuality
    centers: dict[int, LandmarkCenterErrors]
    calibration: CalibrationCurve

    @property
    def miou(self) -> float:
        return self.semantic.miou

    @property
    def uece(self) -> float:
        return self.calibration.uece

    def to_dict(self) -> dict[str, Any]:
        """The ``metrics.json`` mapping entry: IoU/PQ/SQ/RQ/uECE in percent, centers in meters."""
        names = self.taxonomy.names
        things = self.taxonomy.thing_ids

        def pct(v: float) -> float | None:
            return None if np.isnan(v) else round(100.0 * float(v), 4)

        def meters(v: float) -> float | None:
            return None if np.isnan(v) else round(float(v), 4)

        return {
            "iou": {names[k]: pct(self.semantic.iou[k]) for k in range(len(names))},
            "miou": pct(self.semantic.miou),
            "pq": {names[k]: pct(self.panoptic.pq[k]) for k in things},
            "sq": {names[k]: pct(self.panoptic.sq[k]) for k in things},
            "rq": {names[k]: pct(self.panoptic.rq[k]) for k in things},
            "center_rmse_m": {names[k]: meters(self.centers[k].rmse) for k in things},
            "center_mae_m": {names[k]: meters(self.centers[k].mae) for k in things},
            "uece": pct(self.calibration.uece),
            "uece_bins": self.calibration.num_bins,
            "calibration_curve": {
                "bin_edges": [round(float(e), 6) for e in self.calibration.bin_edges],
                "counts": [int(n) for n in self.calibration.counts],
                "mean_uncertainty": [
                    None if np.isnan(v) else round(float(v), 6)
                    for v in self.calibration.mean_uncertainty
                ],
                "accuracy": [
                    None if np.isnan(v) else round(float(v), 6) for v in self.calibration.accuracy
                ],
            },
            "evaluated_cells": self.semantic.evaluated_cells,
            "instances": {
                names[k]: {
                    "tp": self.panoptic.tp[k],
                    "fp": self.panoptic.fp[k],
                    "fn": self.panoptic.fn[k],
                }
                for k in things
            },
        }


def _class_of_segments(
    instances: np.ndarray, classes: np.ndarray, table: LandmarkTable
) -> dict[int, int]:
    """Instance id -> class: from the landmark table, else the majority class of its cells."""
    known = {int(i): int(c) for i, c in zip(table.ids, table.class_ids, strict=True)}
    out: dict[int, int] = {}
    # the cells of some instance: a few hundred of a town's millions
    segment_cells = np.asarray(instances) != 0
    ids = np.asarray(instances)[segment_cells]
    segment_classes = np.asarray(classes)[segment_cells]
    for seg in np.unique(ids):
        seg = int(seg)
        if seg in known:
            out[seg] = known[seg]
            continue
        cls = segment_classes[ids == seg]
        cls = cls[cls != VOID_ID]
        if cls.size:
            out[seg] = int(np.bincount(cls).argmax())
    return out


def _panoptic_instances(
    instances: np.ndarray, classes: np.ndarray, class_of: Mapping[int, int]
) -> np.ndarray:
    """The instance layer of a panoptic map: a cell belongs to instance i only where its class
    is i's class (Kirillov et al.: a segment is the cells of one (class, instance) pair), so a
    landmark's cells that the aggregator labels otherwise are no part of it."""
    out = np.asarray(instances).copy()
    cells = out > 0
    ids, inverse = np.unique(out[cells], return_inverse=True)
    wanted = np.array([class_of.get(int(i), -1) for i in ids], dtype=np.int64)[inverse]
    values = out[cells]
    values[np.asarray(classes)[cells].astype(np.int64) != wanted] = 0
    out[cells] = values
    return out


def _on_ground_truth(
    layers: MapLayersLike, window: GridWindow, ground_truth: GroundTruthMap
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A map's classes, counts and uncertainty over the ground truth's window (unobserved
    outside the map's window), and the evaluated cells: observed in the map and known in the
    ground truth."""
    gw = ground_truth.window
    classes = align_to_window(layers.classes, window, gw, VOID_ID)
    counts = align_to_window(layers.counts, window, gw, 0)
    uncertainty = align_to_window(layers.uncertainty, window, gw, 1.0)
    return classes, counts, uncertainty, (counts > 0) & ground_truth.known


def check_layer_classes(layers: MapLayersLike, taxonomy: ClassTaxonomy) -> None:
    """Raise ValueError when ``layers`` state a class count other than ``taxonomy``'s: their
    ``num_classes`` (``PanopticMap.layers`` and the tile store's set it, with or without
    probabilities), else the last axis of their ``probabilities``. Layers that state neither
    pass."""
    stated = getattr(layers, "num_classes", None)
    probabilities = getattr(layers, "probabilities", None)
    if stated is None and probabilities is not None:
        stated = probabilities.shape[-1]
    if stated is not None and int(stated) != taxonomy.num_classes:
        raise ValueError(
            f"layers: {int(stated)} classes, the taxonomy has {taxonomy.num_classes} "
            f"({', '.join(taxonomy.names)})"
        )


def evaluate_map(
    layers: MapLayersLike,
    window: GridWindow,
    landmarks: LandmarkTable,
    ground_truth: GroundTruthMap,
    taxonomy: ClassTaxonomy,
    *,
    uece_bins: int = 10,
    match_iou: float = 0.5,
    coverage_margin_m: float = 1.0,
    center_gate_m: float = 2.0,
) -> MapScores:
    """Score one map's layers (over ``window``) against ``ground_truth``.

    The layers, the ground truth and ``taxonomy`` must have the same classes. What is checked
    (ValueError): layers that state their class count, as ``PanopticMap.layers`` does with or
    without probabilities (``num_classes``, else the last axis of ``probabilities``), must
    state ``taxonomy``'s (:func:`check_layer_classes`); and on the evaluated cells every class
    id, of the layers and of the ground truth, must be below ``taxonomy.num_classes`` or be
    ``VOID_ID`` (:func:`~uplam.evaluation.semantic.semantic_iou`). Hand-made layers that state
    no class count are checked by those ids alone, which cannot tell a taxonomy of more
    classes than the map's (nor a ground truth of fewer).
    """
    check_layer_classes(layers, taxonomy)
    gw = ground_truth.window
    classes, _, uncertainty, evaluate = _on_ground_truth(layers, window, ground_truth)
    instances = align_to_window(layers.instances, window, gw, 0)

    semantic = semantic_iou(classes, ground_truth.classes, evaluate, taxonomy.num_classes)

    # calibration over the cells that carry a class (an observed cell always does; hand-made
    # layers may hold VOID_ID), as the per-pixel evaluator leaves "no class" pixels out
    calibrated = evaluate & (classes != VOID_ID)
    correct = classes[calibrated] == ground_truth.classes[calibrated]
    u = np.clip(uncertainty[calibrated].astype(np.float64), 0.0, 1.0)
    curve = calibration_curve(u, correct, uece_bins)

    radius = max(0, int(np.ceil(coverage_margin_m / gw.resolution)))
    covered = evaluate
    if radius:
        # a binary dilation by a (2r + 1)^2 square, as a separable maximum filter: the same
        # cells, about 20 times faster on a town-sized window
        grown = ndimage.maximum_filter(evaluate.view(np.uint8), 2 * radius + 1, mode="constant")
        covered = grown.astype(bool)
    gt_ids = np.unique(ground_truth.instances[covered & (ground_truth.instances > 0)])
    class_of = _class_of_segments(instances, classes, landmarks)
    gt_class_of = _class_of_segments(
        ground_truth.instances, ground_truth.classes, ground_truth.landmarks
    )
    panoptic = panoptic_quality(
        _panoptic_instances(instances, classes, class_of),
        class_of,
        _panoptic_instances(ground_truth.instances, ground_truth.classes, gt_class_of),
        gt_class_of,
        taxonomy.thing_ids,
        void=~ground_truth.known,
        gt_ids=gt_ids.tolist(),
        match_iou=match_iou,
    )
    centers = {
        k: match_landmark_centers(landmarks, ground_truth.landmarks, k, center_gate_m)
        for k in taxonomy.thing_ids
    }
    return MapScores(taxonomy, semantic, panoptic, centers, curve)


@dataclass(frozen=True)
class SubsetMIoU:
    """mIoU (fraction) over the evaluated cells that pass a filter, and their share."""

    name: str
    miou: float
    cells: int
    share: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "miou": None if np.isnan(self.miou) else round(100.0 * self.miou, 4),
            "cells": self.cells,
            "share": round(self.share, 6),
        }


def evaluate_map_with_config(
    layers: MapLayersLike,
    window: GridWindow,
    landmarks: LandmarkTable,
    ground_truth: GroundTruthMap,
    config: UplamConfig,
) -> MapScores:
    """:func:`evaluate_map` with the taxonomy and the protocol settings of ``config``
    (``evaluation.uece_bins``, ``evaluation.pq_match_iou``): what ``uplam demo`` and
    ``uplam map`` report."""
    return evaluate_map(
        layers,
        window,
        landmarks,
        ground_truth,
        config.taxonomy(),
        uece_bins=config.evaluation.uece_bins,
        match_iou=config.evaluation.pq_match_iou,
    )


def subset_mious(
    layers: MapLayersLike,
    window: GridWindow,
    ground_truth: GroundTruthMap,
    taxonomy: ClassTaxonomy,
    *,
    min_count: int = 2,
    max_uncertainty: float = 0.5,
) -> list[SubsetMIoU]:
    """The map's mIoU over two subsets of the evaluated cells: those with at least
    ``min_count`` measurements, and those with ``u~ < max_uncertainty``.

    A diagnostic, not a SPEC 5 metric: it says whether the errors of a map sit in the cells
    it saw once or marked uncertain (share = subset cells / evaluated cells). The classes are
    checked as by :func:`evaluate_map`.
    """
    check_layer_classes(layers, taxonomy)
    classes, counts, uncertainty, evaluate = _on_ground_truth(layers, window, ground_truth)
    total = int(evaluate.sum())
    out = []
    for name, keep in (
        (f"count>={min_count}", counts >= min_count),
        (f"u~<{max_uncertainty:g}", uncertainty < max_uncertainty),
    ):
        sub = semantic_iou(classes, ground_truth.classes, evaluate & keep, taxonomy.num_classes)
        share = sub.evaluated_cells / total if total else 0.0
        out.append(SubsetMIoU(name, sub.miou, sub.evaluated_cells, share))
    return out
