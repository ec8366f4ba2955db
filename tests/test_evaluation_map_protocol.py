"""Which cells and instances the mapping metrics count (docs/evaluation.md), on the toy map
of test_evaluation_mapping."""

from __future__ import annotations

import json

import numpy as np
import pytest

from test_evaluation_mapping import perfect_layers, toy_ground_truth
from uplam.classes import PAPER_TAXONOMY, VOID_ID
from uplam.evaluation import evaluate_map
from uplam.evaluation.instances import footprint_coverage


def test_unobserved_cells_do_not_count():
    gt = toy_ground_truth()
    layers = perfect_layers(gt)
    layers.classes[:5] = 1  # wrong, but never observed: left out
    layers.counts[:5] = 0
    scores = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY)
    assert scores.semantic.iou[0] == 1.0
    assert scores.semantic.evaluated_cells == int(np.count_nonzero(layers.counts))


def test_landmark_far_from_the_observed_cells_is_no_miss():
    gt = toy_ground_truth()
    layers = perfect_layers(gt)
    # the light (columns 20-23) is never observed, nor anything within 1 m (10 cells) of it
    layers.counts[:, 9:] = 0
    layers.instances[:, 9:] = 0
    layers.classes[:, 9:] = VOID_ID
    d = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY).to_dict()
    assert d["instances"]["light"] == {"tp": 0, "fp": 0, "fn": 0}
    assert d["pq"]["light"] is None and d["iou"]["light"] is None
    json.dumps(d)  # undefined values are JSON null, not NaN


def test_over_confident_map_and_calibrated_map():
    gt = toy_ground_truth()
    layers = perfect_layers(gt)
    observed = layers.counts > 0
    layers.classes[:5] = 1  # 150 of 390 observed cells wrong
    layers.uncertainty[observed] = 0.0  # claims to be sure everywhere
    s = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY)
    n = int(np.count_nonzero(observed))
    assert s.uece == pytest.approx(150 / n)
    layers.uncertainty[:5] = 1.0  # the wrong cells say they know nothing
    s = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY)
    assert s.uece == 0.0
    assert s.calibration.counts[-1] == 150 and s.calibration.accuracy[-1] == 0.0


def test_footprint_coverage_of_a_sparse_instance():
    gt = toy_ground_truth()  # the sign: 12 cells (rows 15-16, columns 5-10)
    layers = perfect_layers(gt)
    cov = footprint_coverage(layers.instances, layers.counts, gt.window, gt, 2).to_dict()
    assert cov == {
        "landmarks": 1,
        "median_footprint_cells": 12.0,
        "median_observed_cells": 12.0,
        "median_instance_cells": 12.0,
        "median_best_iou": 1.0,
        "matchable": 1,
    }
    layers.instances[15, 5:11] = 0  # half of the footprint without the instance
    layers.instances[12, 0] = 1  # and one stray cell of the segment elsewhere
    cov = footprint_coverage(layers.instances, layers.counts, gt.window, gt, 2).to_dict()
    assert cov["median_instance_cells"] == 6.0
    assert cov["median_best_iou"] == pytest.approx(6 / 13, abs=1e-4) and cov["matchable"] == 0
    layers.counts[15:17, 5:11] = 0  # footprint never observed: not counted
    assert (
        footprint_coverage(layers.instances, layers.counts, gt.window, gt, 2).to_dict()["landmarks"]
        == 0
    )


def test_subset_mious_separate_cells_seen_once_and_uncertain_cells():
    from uplam.evaluation.map_scores import subset_mious

    gt = toy_ground_truth()
    layers = perfect_layers(gt)
    observed = layers.counts > 0
    layers.counts[observed] = 3
    layers.uncertainty[observed] = 0.1
    layers.classes[:5] = 1  # wrong cells, seen once and uncertain
    layers.counts[:5][observed[:5]] = 1
    layers.uncertainty[:5][observed[:5]] = 0.9
    whole = evaluate_map(layers, gt.window, gt.landmarks, gt, PAPER_TAXONOMY).miou
    seen_twice, confident = subset_mious(layers, gt.window, gt, PAPER_TAXONOMY)
    assert whole < 1.0
    assert seen_twice.name == "count>=2" and confident.name == "u~<0.5"
    n_wrong = int(np.count_nonzero(observed[:5]))
    for sub in (seen_twice, confident):
        assert sub.miou == 1.0  # only the right cells are left
        assert sub.cells == int(observed.sum()) - n_wrong
        assert sub.share == pytest.approx(sub.cells / int(observed.sum()))
    assert seen_twice.to_dict()["miou"] == 100.0
