"""Pixel-level perception metrics (Table II) on hand-made images with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uplam.classes import PAPER_TAXONOMY, VOID_ID
from uplam.data import PerceptionImage
from uplam.evaluation.perception import PerceptionEvaluator, _pair_counts

DRIVABLE, MARKING, SIGN, LIGHT = 0, 1, 2, 3


def toy_labels() -> tuple[np.ndarray, np.ndarray]:
    """10 x 20: drivable rows 0-5, marking row 6, background above; a sign and a light."""
    cls = np.full((10, 20), VOID_ID, np.uint8)
    cls[:6] = DRIVABLE
    cls[6] = MARKING
    inst = np.zeros((10, 20), np.int32)
    cls[8:10, 2:8] = SIGN
    inst[8:10, 2:8] = 4
    cls[8:10, 12:16] = LIGHT
    inst[8:10, 12:16] = 9
    return cls, inst


def evaluate(pred, inst, u, gt, gt_inst, void=None):
    ev = PerceptionEvaluator(PAPER_TAXONOMY)
    ev.add(pred, inst, u, gt, gt_inst, void)
    return ev.result()


def test_perfect_prediction_scores_100():
    gt, gi = toy_labels()
    s = evaluate(gt, gi, np.zeros(gt.shape), gt, gi)
    d = s.to_dict()
    assert d["iou"] == {"drivable": 100.0, "marking": 100.0, "sign": 100.0, "light": 100.0}
    assert d["pq"] == d["sq"] == d["rq"] == d["iou"]  # one matched segment per class
    assert d["uece"] == 0.0 and d["uece_bins"] == 10
    assert d["segments"]["sign"] == {"tp": 1, "fp": 0, "fn": 0}
    assert s.pixels == int(np.count_nonzero(gt != VOID_ID))


def test_half_wrong_classes():
    gt, gi = toy_labels()
    pred = gt.copy()
    pred[:3] = MARKING  # half of the drivable rows
    s = evaluate(pred, gi, None, gt, gi)
    assert s.iou[DRIVABLE] == pytest.approx(60 / 120)
    assert s.iou[MARKING] == pytest.approx(20 / 80)
    # stuff segments: drivable IoU 0.5 is not > 0.5: no match
    assert (s.tp[DRIVABLE], s.fp[DRIVABLE], s.fn[DRIVABLE]) == (0, 1, 1)
    assert s.pq[DRIVABLE] == 0.0 and s.sq[DRIVABLE] == 0.0
    assert np.isnan(s.calibration.uece)  # no uncertainty given


def test_shifted_instance_loses_the_match():
    gt, gi = toy_labels()
    pred, inst = gt.copy(), gi.copy()
    pred[8:10, 2:8], inst[8:10, 2:8] = VOID_ID, 0
    pred[8:10, 6:12], inst[8:10, 6:12] = SIGN, 4  # overlap 2 of 6 columns: IoU 4 / 20
    s = evaluate(pred, inst, None, gt, gi)
    assert (s.tp[SIGN], s.fp[SIGN], s.fn[SIGN]) == (0, 1, 1) and s.pq[SIGN] == 0.0
    pred, inst = gt.copy(), gi.copy()
    pred[8:10, 2], inst[8:10, 2] = VOID_ID, 0
    pred[8:10, 8], inst[8:10, 8] = SIGN, 4  # shifted by one: IoU 10 / 14
    s = evaluate(pred, inst, None, gt, gi)
    assert s.tp[SIGN] == 1 and s.sq[SIGN] == pytest.approx(10 / 14) and s.rq[SIGN] == 1.0


def test_void_pixels_are_left_out_and_void_predictions_are_misses():
    gt, gi = toy_labels()
    pred, inst = gt.copy(), gi.copy()
    void = np.zeros(gt.shape, bool)
    void[7, :] = True
    pred[7, :] = DRIVABLE  # on unlabelled pixels: ignored
    s = evaluate(pred, inst, None, gt, gi, void)
    assert s.iou[DRIVABLE] == 1.0 and s.tp[DRIVABLE] == 1 and s.fp[DRIVABLE] == 0
    pred = gt.copy()
    pred[6, :10] = VOID_ID  # "no class" on half of the marking row
    s = evaluate(pred, gi, np.zeros(gt.shape), gt, gi)
    assert s.iou[MARKING] == pytest.approx(0.5)
    assert s.pixels == int(np.count_nonzero(gt != VOID_ID)) - 10  # not in the calibration


def test_spurious_thing_on_background_is_a_false_positive():
    gt, gi = toy_labels()
    pred, inst = gt.copy(), gi.copy()
    pred[7, 0:3], inst[7, 0:3] = LIGHT, 21  # on labelled background
    s = evaluate(pred, inst, None, gt, gi)
    assert (s.tp[LIGHT], s.fp[LIGHT], s.fn[LIGHT]) == (1, 1, 0)
    assert s.rq[LIGHT] == pytest.approx(1 / 1.5)


def test_calibration_perfect_and_over_confident_and_extremes():
    gt, gi = toy_labels()
    right = gt.copy()
    wrong = np.where(gt == DRIVABLE, MARKING, DRIVABLE).astype(np.uint8)
    wrong[gt == VOID_ID] = DRIVABLE
    # u = 1 and always wrong: calibrated; u = 0 and always wrong: uECE = 100 %
    assert evaluate(wrong, gi, np.ones(gt.shape), gt, gi).calibration.uece == 0.0
    assert evaluate(wrong, gi, np.zeros(gt.shape), gt, gi).calibration.uece == pytest.approx(1.0)
    assert evaluate(right, gi, np.zeros(gt.shape), gt, gi).calibration.uece == 0.0
    # over-confident: claims 95 % (u = 0.05), right on half of the pixels
    road = np.zeros((10, 20), np.uint8)
    none = np.zeros((10, 20), np.int32)
    half = np.where(np.arange(200).reshape(10, 20) % 2 == 0, DRIVABLE, MARKING).astype(np.uint8)
    s = evaluate(half, none, np.full(road.shape, 0.05), road, none)
    assert s.calibration.accuracy[0] == 0.5 and s.calibration.uece == pytest.approx(0.45)
    # calibrated: u = 0.5 on the same half-right image
    assert evaluate(half, none, np.full(road.shape, 0.5), road, none).calibration.uece == 0.0


def test_empty_classes_are_null_and_accumulation_over_images():
    gt = np.zeros((4, 4), np.uint8)
    inst = np.zeros((4, 4), np.int32)
    ev = PerceptionEvaluator(PAPER_TAXONOMY)
    ev.add(gt, inst, None, gt, inst)
    pred = gt.copy()
    pred[:2] = MARKING
    ev.add(pred, inst, None, gt, inst)
    s = ev.result()
    assert s.images == 2
    assert s.iou[DRIVABLE] == pytest.approx(24 / 32)  # summed over both images
    assert np.isnan(s.iou[SIGN]) and s.to_dict()["iou"]["sign"] is None
    assert s.miou == pytest.approx((24 / 32 + 0.0) / 2)  # marking: 8 predicted, none right


def test_perception_image_and_bad_inputs():
    gt, gi = toy_labels()
    alpha = np.ones((10, 20, 4), np.float32)
    alpha[..., DRIVABLE] = 50.0
    per = PerceptionImage(alpha=alpha, instance=np.zeros((10, 20), np.int32), valid=gt == DRIVABLE)
    ev = PerceptionEvaluator(PAPER_TAXONOMY)
    ev.add_perception(per, gt, gi)
    s = ev.result()
    assert s.iou[DRIVABLE] == 1.0 and s.iou[MARKING] == 0.0
    ev = PerceptionEvaluator(PAPER_TAXONOMY)
    with pytest.raises(ValueError, match="gt_classes: expected shape"):
        ev.add(gt, gi, None, gt[:5], gi)
    bad = gt.copy()
    bad[0, 0] = 7
    with pytest.raises(ValueError, match="class ids must be < 4"):
        ev.add(bad, gi, None, gt, gi)
    with pytest.raises(ValueError, match="uncertainty"):
        ev.add(gt, gi, np.full(gt.shape, 1.5), gt, gi)
    with pytest.raises(ValueError, match="uece_bins"):
        PerceptionEvaluator(PAPER_TAXONOMY, uece_bins=0)


@settings(max_examples=100, deadline=None)
@given(
    st.integers(0, 2000),
    st.sampled_from([3, 1000, 2**39, 2**62]),
    st.integers(0, 2**32 - 1),
)
def test_pair_counts_equal_the_row_unique(n, high, seed):
    rng = np.random.default_rng(seed)
    a, b = rng.integers(0, high, n), rng.integers(0, high, n)
    pairs, counts = _pair_counts(a, b)
    want_pairs, want_counts = np.unique(
        np.stack([a, b], axis=1).reshape(-1, 2), axis=0, return_counts=True
    )
    np.testing.assert_array_equal(pairs.reshape(-1, 2), want_pairs)
    np.testing.assert_array_equal(counts, want_counts)
