"""Mapping metrics on hand-made cases with known answers (SPEC 5)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uplam.classes import PAPER_TAXONOMY, VOID_ID, ClassTaxonomy
from uplam.data import GroundTruthMap, LandmarkTable
from uplam.evaluation import (
    align_to_window,
    calibration_curve,
    evaluate_map,
    match_landmark_centers,
    panoptic_quality,
    semantic_iou,
    uece,
)
from uplam.geometry import GridWindow

SIGN, LIGHT = 2, 3


@dataclass
class Layers:
    classes: np.ndarray
    uncertainty: np.ndarray
    counts: np.ndarray
    instances: np.ndarray


def toy_ground_truth() -> GroundTruthMap:
    """20 x 30 cells: drivable rows 0-9, marking row 10, void above; a sign and a light."""
    win = GridWindow(0, 0, 30, 20, 0.1)
    cls = np.full((20, 30), VOID_ID, np.uint8)
    cls[:10] = 0
    cls[10] = 1
    inst = np.zeros((20, 30), np.int32)
    cls[15:17, 5:11] = SIGN
    inst[15:17, 5:11] = 1
    cls[15:17, 20:24] = LIGHT
    inst[15:17, 20:24] = 2
    table = LandmarkTable([1, 2], [SIGN, LIGHT], [[0.8, 1.6, 2.2], [2.2, 1.6, 5.0]], [1, 1])
    return GroundTruthMap(win, cls, inst, landmarks=table)


def perfect_layers(gt: GroundTruthMap) -> Layers:
    observed = gt.classes != VOID_ID
    return Layers(
        classes=np.where(observed, gt.classes, VOID_ID).astype(np.uint8),
        uncertainty=np.where(observed, 0.0, 1.0).astype(np.float32),
        counts=observed.astype(np.uint32) * 3,
        instances=gt.instances.copy(),
    )


def test_perfect_map_scores_100():
    gt = toy_ground_truth()
    scores = evaluate_map(perfect_layers(gt), gt.window, gt.landmarks, gt, PAPER_TAXONOMY)
    d = scores.to_dict()
    assert d["iou"] == {"drivable": 100.0, "marking": 100.0, "sign": 100.0, "light": 100.0}
    assert d["miou"] == 100.0
    assert d["pq"] == {"sign": 100.0, "light": 100.0}
    assert d["sq"]["sign"] == 100.0 and d["rq"]["light"] == 100.0
    assert d["center_rmse_m"] == {"sign": 0.0, "light": 0.0}
    assert d["uece"] == 0.0  # always right with u = 0


def test_instance_cells_of_another_class_are_not_part_of_the_segment():
    gt = toy_ground_truth()
    layers = perfect_layers(gt)
    layers.classes[15:17, 5:9] = 0  # the aggregator calls 8 of the sign's 12 cells drivable
    d = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY).to_dict()
    # the sign segment is the 4 cells still labelled sign: IoU 4 / 12 <= 0.5, no match
    assert d["pq"]["sign"] == 0.0 and d["rq"]["sign"] == 0.0
    assert d["pq"]["light"] == 100.0
    layers.classes[15:17, 5:7] = SIGN  # 8 of 12 cells: IoU 2 / 3
    d = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY).to_dict()
    assert d["sq"]["sign"] == pytest.approx(100 * 8 / 12) and d["rq"]["sign"] == 100.0


def test_half_wrong_classes():
    gt = toy_ground_truth()
    layers = perfect_layers(gt)
    layers.classes[:5] = 1  # half of the drivable rows predicted as marking
    s = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY).semantic
    assert s.iou[0] == pytest.approx(150 / 300)  # 150 right of 300 drivable
    assert s.iou[1] == pytest.approx(30 / 180)  # 30 right of 150 + 30 marking


def test_false_positive_on_ground_truth_void_counts():
    gt = toy_ground_truth()
    layers = perfect_layers(gt)
    layers.classes[18, :] = 0  # a sidewalk row predicted drivable
    layers.counts[18, :] = 1
    s = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY).semantic
    assert s.iou[0] == pytest.approx(300 / 330)


def test_shifted_instance_loses_the_match():
    gt = toy_ground_truth()
    layers = perfect_layers(gt)
    layers.instances[15:17, 5:11] = 0
    layers.instances[15:17, 9:15] = 1  # shifted by 4 of 6 cells: IoU = 4/20
    pq = panoptic_quality(
        layers.instances, {1: SIGN, 2: LIGHT}, gt.instances, {1: SIGN, 2: LIGHT}, [SIGN, LIGHT]
    )
    assert (pq.tp[SIGN], pq.fp[SIGN], pq.fn[SIGN]) == (0, 1, 1) and pq.pq[SIGN] == 0.0
    layers.instances[15:17, :] = 0
    layers.instances[15:17, 6:12] = 1  # shifted by 1: IoU = 10/14 > 0.5
    pq = panoptic_quality(layers.instances, {1: SIGN}, gt.instances, {1: SIGN, 2: LIGHT}, [SIGN])
    assert pq.tp[SIGN] == 1 and pq.sq[SIGN] == pytest.approx(10 / 14) and pq.rq[SIGN] == 1.0


def test_prediction_on_void_ground_truth_is_ignored_not_false_positive():
    pred = np.zeros((4, 4), np.int32)
    pred[0, :3] = 5
    gt_inst = np.zeros((4, 4), np.int32)
    void = np.zeros((4, 4), bool)
    void[0, :2] = True  # 2 of the 3 predicted cells are unlabelled
    pq = panoptic_quality(pred, {5: SIGN}, gt_inst, {}, [SIGN], void=void)
    assert pq.fp[SIGN] == 0 and np.isnan(pq.pq[SIGN])


def _strip(columns: slice, width: int = 12, instance: int = 1) -> np.ndarray:
    out = np.zeros((2, width), np.int32)
    out[:, columns] = instance
    return out


def test_panoptic_match_needs_iou_strictly_above_one_half():
    gt, pred = _strip(slice(0, 6)), _strip(slice(2, 8))  # IoU 8 / 16
    pq = panoptic_quality(pred, {1: SIGN}, gt, {1: SIGN}, [SIGN])
    assert pq.tp[SIGN] == 0 and pq.fp[SIGN] == 1 and pq.fn[SIGN] == 1


def test_predicted_cells_on_void_are_left_out_of_the_union():
    gt, pred = _strip(slice(0, 6)), _strip(slice(0, 9))
    void = np.zeros(gt.shape, bool)
    void[:, 6:] = True
    pq = panoptic_quality(pred, {1: SIGN}, gt, {1: SIGN}, [SIGN], void=void)
    assert pq.matches[SIGN] == [(1, 1, 1.0)]


def test_unmatched_prediction_exactly_half_on_void_is_a_false_positive():
    pred = _strip(slice(0, 2), width=4, instance=5)
    void = np.zeros(pred.shape, bool)
    void[0, :2] = True  # 2 of its 4 cells
    pq = panoptic_quality(pred, {5: SIGN}, np.zeros_like(pred), {}, [SIGN], void=void)
    assert pq.fp[SIGN] == 1


def test_segment_without_a_landmark_takes_its_majority_class():
    gt = toy_ground_truth()
    layers = perfect_layers(gt)
    layers.instances[layers.instances == 1] = 9  # an id the landmark table does not know
    layers.classes[15, 5] = LIGHT  # its first cell is light, the other 11 sign
    table = LandmarkTable([2], [LIGHT], [[2.2, 1.6, 5.0]], [1])
    d = evaluate_map(layers, gt.window, table, gt, PAPER_TAXONOMY).to_dict()
    assert d["instances"]["sign"]["tp"] == 1


def test_unknown_ground_truth_cells_are_not_evaluated():
    gt = toy_ground_truth()
    known = np.ones(gt.classes.shape, bool)
    known[18:] = False
    gt = GroundTruthMap(gt.window, gt.classes, gt.instances, known=known, landmarks=gt.landmarks)
    layers = perfect_layers(gt)
    layers.classes[18:] = 0  # drivable predicted where the ground truth is unknown
    layers.counts[18:] = 1
    layers.instances[18:, 0:4] = 7  # a sign segment only on unknown cells
    layers.classes[18:, 0:4] = SIGN
    d = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY).to_dict()
    assert d["iou"]["drivable"] == 100.0 and d["iou"]["sign"] == 100.0
    assert d["evaluated_cells"] == int((gt.classes[:18] != VOID_ID).sum())
    assert d["instances"]["sign"] == {"tp": 1, "fp": 0, "fn": 0}


def test_landmark_center_matching():
    gt = LandmarkTable(
        [1, 2, 3], [SIGN, SIGN, LIGHT], [[0, 0, 2], [10, 0, 2], [5, 5, 5]], [1, 1, 1]
    )
    pred = LandmarkTable(
        [7, 8, 9], [SIGN, SIGN, SIGN], [[10.3, 0, 2], [0, 0.4, 2], [50, 0, 2]], [1, 1, 1]
    )
    err = match_landmark_centers(pred, gt, SIGN, gate_m=2.0)
    assert sorted(err.pairs) == [(7, 2), (8, 1)]
    assert err.mae == pytest.approx(0.35) and err.rmse == pytest.approx(np.sqrt((0.09 + 0.16) / 2))
    assert np.isnan(match_landmark_centers(pred, gt, LIGHT).mae)


def test_uece_perfectly_calibrated_and_over_confident():
    rng = np.random.default_rng(0)
    u = np.repeat(np.linspace(0.05, 0.95, 10), 10_000)
    correct = rng.random(u.size) > u  # error rate = u exactly in expectation
    assert uece(u, correct, bins=10) < 0.01
    over = np.full(10_000, 0.05)  # claims 95 % confidence, is right half the time
    right = np.arange(10_000) % 2 == 0
    assert uece(over, right, bins=10) == pytest.approx(0.45)


def test_uece_weights_bins_by_their_cells():
    u = np.array([0.05, 0.05, 0.05, 0.95])
    # bin 0: error 0 vs u 0.05; bin 9: error 0 vs u 0.95; weighted 3/4 and 1/4
    assert uece(u, np.ones(4, bool), bins=10) == pytest.approx((3 * 0.05 + 0.95) / 4)
    curve = calibration_curve(np.array([0.7, 0.6999]), np.array([True, True]), bins=10)
    assert curve.counts[7] == 1 and curve.counts[6] == 1  # floor(u * bins)


def test_uece_edges():
    assert uece(np.array([0.0, 0.0]), np.array([True, True])) == 0.0
    assert uece(np.array([1.0, 1.0]), np.array([False, False])) == 0.0
    assert uece(np.array([1.0]), np.array([True])) == pytest.approx(1.0)
    curve = calibration_curve(np.array([1.0]), np.array([True]), bins=4)
    assert curve.counts.tolist() == [0, 0, 0, 1]
    assert np.isnan(uece(np.zeros(0), np.zeros(0, bool)))
    with pytest.raises(ValueError, match="uncertainty"):
        uece(np.array([1.5]), np.array([True]))


def test_cells_without_a_class_are_left_out_of_the_calibration():
    """Hand-made layers may count a cell that carries no class (VOID_ID): like a "no class"
    pixel of the perception metrics it is in no uncertainty bin (it was scored right)."""
    gt = toy_ground_truth()
    layers = perfect_layers(gt)
    layers.uncertainty[:5] = 0.95  # 150 right cells that claim u = 0.95
    before = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY)
    layers.counts[18, :] = 1  # 30 void-ground-truth cells "observed", class VOID_ID, u = 1
    after = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY)
    assert after.calibration.counts.sum() == before.calibration.counts.sum()
    assert after.to_dict()["uece"] == before.to_dict()["uece"]
    assert after.semantic.miou == before.semantic.miou


def test_empty_classes_are_nan_and_left_out_of_miou():
    pred = np.zeros((3, 3), np.uint8)
    s = semantic_iou(pred, pred, np.ones((3, 3), bool), 4)
    assert s.iou[0] == 1.0 and all(np.isnan(v) for v in s.iou[1:]) and s.miou == 1.0
    assert np.isnan(semantic_iou(pred, pred, np.zeros((3, 3), bool), 4).miou)


@settings(max_examples=50, deadline=None)
@given(st.integers(-5, 5), st.integers(-5, 5))
def test_align_to_window_round_trip(dx, dy):
    a = GridWindow(0, 0, 6, 4, 0.1)
    b = GridWindow(dx, dy, 6, 4, 0.1)
    layer = np.arange(24).reshape(4, 6)
    there = align_to_window(layer, a, b, -1)
    back = align_to_window(there, b, a, -1)
    overlap = back != -1
    np.testing.assert_array_equal(back[overlap], layer[overlap])
    assert overlap.sum() == max(0, 6 - abs(dx)) * max(0, 4 - abs(dy))


def test_map_ground_truth_and_taxonomy_of_other_classes_are_refused():
    gt = toy_ground_truth()
    three = ClassTaxonomy.from_specs(
        [("drivable", (0, 0, 0), False), ("marking", (1, 1, 1), False), ("sign", (2, 2, 2), True)]
    )
    with pytest.raises(ValueError, match="predicted: class id 3 on an evaluated cell"):
        evaluate_map(perfect_layers(gt), gt.window, gt.landmarks, gt, three)
    no_light = perfect_layers(gt)
    no_light.classes[no_light.classes == LIGHT] = 0
    with pytest.raises(ValueError, match="ground_truth: class id 3 on an evaluated cell"):
        evaluate_map(no_light, gt.window, gt.landmarks, gt, three)
    layers = perfect_layers(gt)
    layers.classes[0, 0] = 7
    with pytest.raises(ValueError, match="predicted: class id 7"):
        evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY)
    with_probabilities = ProbabilityLayers(
        **vars(perfect_layers(gt)), probabilities=np.zeros((20, 30, 3), np.float32)
    )
    with pytest.raises(ValueError, match="layers: 3 classes, the taxonomy has 4"):
        evaluate_map(with_probabilities, gt.window, gt.landmarks, gt, PAPER_TAXONOMY)


@dataclass
class ProbabilityLayers(Layers):
    probabilities: np.ndarray


def test_a_map_without_probabilities_of_other_classes_is_refused(tmp_path):
    from mapping_helpers import TinyDriveLoader
    from uplam.evaluation.map_scores import subset_mious
    from uplam.mapping import MapBuilder

    drive = TinyDriveLoader(tmp_path, frames=2)
    builder = MapBuilder()
    for i in range(len(drive)):
        builder.integrate(drive[i], pose_world_vehicle=drive.gt_poses[i])
    pm = builder.map
    layers = pm.layers("evidential", probabilities=False)
    assert layers.probabilities is None and layers.num_classes == 4
    gt = GroundTruthMap(layers.window, layers.classes, np.zeros_like(layers.instances))
    assert evaluate_map(layers, layers.window, pm.landmarks, gt, PAPER_TAXONOMY).miou == 1.0
    # a taxonomy of one more class: every id of the map is in its range, only the map's
    # class count tells (it scored before)
    five = ClassTaxonomy.from_specs(
        [(c.name, c.color, c.is_thing) for c in PAPER_TAXONOMY.classes] + [("x", (1, 2, 3), True)]
    )
    with pytest.raises(ValueError, match=r"layers: 4 classes, the taxonomy has 5 \(drivable"):
        evaluate_map(layers, layers.window, pm.landmarks, gt, five)
    with pytest.raises(ValueError, match="layers: 4 classes, the taxonomy has 5"):
        subset_mious(layers, layers.window, gt, five)
    with pytest.raises(ValueError, match="layers: 4 classes, the taxonomy has 5"):
        evaluate_map(pm.layers("latest"), layers.window, pm.landmarks, gt, five)
