"""Evaluation against ground truth (SPEC 5): map IoU, PQ, landmark centers, uECE."""

from uplam.evaluation.calibration import CalibrationCurve, calibration_curve, uece
from uplam.evaluation.landmarks import LandmarkCenterErrors, match_landmark_centers
from uplam.evaluation.map_scores import (
    MapLayersLike,
    MapScores,
    evaluate_map,
    evaluate_map_with_config,
)
from uplam.evaluation.panoptic import PanopticQuality, panoptic_quality
from uplam.evaluation.semantic import SemanticIoU, semantic_iou
from uplam.evaluation.windows import align_to_window

__all__ = [
    "CalibrationCurve",
    "LandmarkCenterErrors",
    "MapLayersLike",
    "MapScores",
    "PanopticQuality",
    "SemanticIoU",
    "align_to_window",
    "calibration_curve",
    "evaluate_map",
    "evaluate_map_with_config",
    "match_landmark_centers",
    "panoptic_quality",
    "semantic_iou",
    "uece",
]
