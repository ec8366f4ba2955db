"""Particle scoring (Rust) against the plain NumPy reference, and its properties."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from localization_reference import VOID, assert_scores_match_reference
from uplam import _core
from uplam.geometry import GridWindow
from uplam.localization import GlobalMap, LocalMap, ScoringOptions, score_particles
from uplam.localization.synthetic import observe_local_map, straight_road_map


def random_scene(seed: int, k: int = 4, res: float = 0.2):
    rng = np.random.default_rng(seed)
    ny, nx = 40, 55
    classes = rng.integers(0, 4, size=(ny, nx)).astype(np.uint8)
    # blobs of void and a few instance ids on the thing classes (2, 3)
    classes[rng.random((ny, nx)) < 0.25] = VOID
    instances = np.where(
        (classes == 2) | (classes == 3), rng.integers(1, 6, size=(ny, nx)), 0
    ).astype(np.int32)
    instances[rng.random((ny, nx)) < 0.05] = 7  # ids also on stuff and void cells
    window = GridWindow(-13, 4, nx, ny, res)
    gmap = GlobalMap(window, classes, instances, num_classes=k)
    m = 400
    gx, gy = np.meshgrid(np.arange(-10, 10), np.arange(-10, 10))
    xy = np.column_stack([(gx.ravel() + 0.5) * res, (gy.ravel() + 0.5) * res])[:m]
    lc = rng.integers(0, 4, size=m).astype(np.uint8)
    lu = rng.random(m).astype(np.float32)
    lu[::17] = 0.0  # exercise the eps clamp
    li = np.where(rng.random(m) < 0.3, rng.integers(1, 5, size=m), 0).astype(np.int32)
    local = LocalMap(xy, lc, lu, li, res)
    cx = (window.ix0 + nx / 2) * res
    cy = (window.iy0 + ny / 2) * res
    particles = np.column_stack(
        [
            cx + rng.normal(0, 2.5, 30),
            cy + rng.normal(0, 2.5, 30),
            rng.uniform(-np.pi, np.pi, 30),
        ]
    )
    particles[0] = [cx, cy, 0.0]
    particles[1] = [cx + 100, cy, 0.0]  # off the map
    return gmap, local, particles


VARIANTS = list(
    itertools.product(
        ["miou", "cosine", "accuracy"],
        [True, False],
        [True, False],
        [True, False],
        ["matched", "observed"],
    )
)


@pytest.mark.parametrize(("metric", "reg", "unc", "inst", "mean"), VARIANTS)
@pytest.mark.parametrize("seed", [0, 1])
def test_every_variant_matches_the_numpy_reference(metric, reg, unc, inst, mean, seed):
    gmap, local, particles = random_scene(seed)
    opts = ScoringOptions(
        metric=metric,
        use_regularizer=reg,
        regularizer_r=7.5,
        use_uncertainty=unc,
        use_instances=inst,
        instance_mean=mean,
    )
    assert_scores_match_reference(gmap, local, particles, opts, 4)


@pytest.mark.parametrize("mean", ["matched", "observed"])
def test_unpacked_labels_of_a_large_taxonomy_match_too(mean):
    # K > 127 cannot use the packed instance flags: every compared cell reads the instance layer
    gmap, local, particles = random_scene(3)
    big = GlobalMap(gmap.window, gmap.classes, gmap.instances, num_classes=130)
    assert big.core_arguments()["flagged"] is False
    opts = ScoringOptions(instance_mean=mean)
    assert_scores_match_reference(big, local, particles, opts, 130)
    packed = score_particles(particles, gmap, local, opts)
    plain = score_particles(particles, big, local, opts)
    np.testing.assert_allclose(packed.instance_scores, plain.instance_scores, atol=1e-12)


def test_aligned_local_map_scores_one_and_beats_shifted_poses():
    gmap = straight_road_map(length_m=40)
    truth = np.array([15.0, -1.75, 0.0])
    local = observe_local_map(gmap, truth, rng=0)
    poses = truth + np.array([[0, 0, 0], [0.0, 0.3, 0], [0.4, 0, 0], [0, 0, 0.03]])
    s = score_particles(poses, gmap, local, ScoringOptions(instance_mean="observed"))
    assert s.class_scores[0] == pytest.approx(1.0)
    assert s.instance_scores[0] == pytest.approx(1.0)
    assert s.log_weights[0] == pytest.approx(np.log(2) + 10.0)
    assert np.all(s.log_weights[1:] < s.log_weights[0])
    assert np.all(s.matched_instances[0] >= 1)


def test_uncertainty_weighting_discounts_uncertain_wrong_cells():
    gmap = straight_road_map(length_m=40)
    truth = np.array([15.0, -1.75, 0.0])
    noisy = observe_local_map(gmap, truth, rng=1, flip_fraction=0.2)
    plain = score_particles(truth[None], gmap, noisy, ScoringOptions(use_uncertainty=False))
    weighted = score_particles(truth[None], gmap, noisy, ScoringOptions(use_uncertainty=True))
    assert weighted.class_scores[0] > plain.class_scores[0]


def test_scores_are_invariant_to_moving_both_maps_by_whole_cells():
    gmap, local, particles = random_scene(5)
    shift = np.array([7, -3])
    w = gmap.window
    moved = GlobalMap(
        GridWindow(w.ix0 + shift[0], w.iy0 + shift[1], w.nx, w.ny, w.resolution),
        gmap.classes,
        gmap.instances,
        4,
    )
    a = score_particles(particles, gmap, local)
    parts = particles + np.array([shift[0] * w.resolution, shift[1] * w.resolution, 0.0])
    b = score_particles(parts, moved, local)
    np.testing.assert_array_equal(a.compared_cells, b.compared_cells)
    np.testing.assert_allclose(a.class_scores, b.class_scores, atol=1e-9)


def test_bad_inputs_raise_clear_errors():
    gmap, local, particles = random_scene(0)
    with pytest.raises(ValueError, match="particles"):
        score_particles(particles[:, :2], gmap, local)
    coarse = LocalMap(local.xy, local.classes, local.uncertainty, local.instances, 0.5)
    with pytest.raises(ValueError, match="resolution"):
        score_particles(particles, gmap, coarse)
    unknown = LocalMap(
        local.xy,
        np.full(len(local), 9, np.uint8),
        local.uncertainty,
        local.instances,
        local.resolution,
    )
    with pytest.raises(ValueError, match="class ids"):
        score_particles(particles, gmap, unknown)
    with pytest.raises(ValueError, match="metric"):
        ScoringOptions(metric="dice")
    with pytest.raises(ValueError, match="uncertainty"):
        LocalMap(local.xy, local.classes, local.uncertainty + 2, local.instances, 0.2)
    with pytest.raises(ValueError, match="xy"):
        LocalMap(
            np.full((3, 2), np.nan),
            np.zeros(3, np.uint8),
            np.zeros(3, np.float32),
            np.zeros(3, np.int32),
            0.2,
        )
    with pytest.raises(ValueError, match="classes"):
        GlobalMap(gmap.window, np.full(gmap.window.shape, 9, np.uint8), gmap.instances, 4)
    with pytest.raises(ValueError, match="instances"):
        GlobalMap(gmap.window, gmap.classes, -np.ones(gmap.window.shape, np.int32), 4)
    # the core's boundary names the argument
    with pytest.raises(ValueError, match="local_classes"):
        _core.score_particles(
            particles,
            gmap.classes,
            None,
            False,
            (0, 0, 0.2),
            local.xy,
            local.classes[:-1],
            local.uncertainty,
            local.instances,
            4,
            "miou",
            10.0,
            True,
            1e-3,
            True,
        )
    with pytest.raises(ValueError, match="metric"):
        _core.score_particles(
            particles,
            gmap.classes,
            None,
            False,
            (0, 0, 0.2),
            local.xy,
            local.classes,
            local.uncertainty,
            local.instances,
            4,
            "nope",
            10.0,
            True,
            1e-3,
            True,
        )


def test_empty_local_map_and_nan_particles_are_handled():
    gmap, _, particles = random_scene(0)
    empty = LocalMap.empty(gmap.resolution)
    s = score_particles(particles, gmap, empty)
    assert np.all(s.compared_cells == 0)
    np.testing.assert_allclose(s.log_weights, np.log(2.0))  # exp(0) + exp(0)
    parts = particles.copy()
    parts[3] = [np.nan, 0.0, 0.0]
    s = score_particles(parts, gmap, observe_local_map(gmap, particles[0], rng=0))
    assert s.log_weights[3] == -np.inf and s.compared_cells[3] == 0


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    metric=st.sampled_from(["miou", "cosine", "accuracy"]),
    unc=st.booleans(),
    mean=st.sampled_from(["matched", "observed"]),
)
def test_scores_stay_in_the_unit_interval(seed, metric, unc, mean):
    gmap, local, particles = random_scene(seed)
    opts = ScoringOptions(metric=metric, use_uncertainty=unc, instance_mean=mean)
    s = score_particles(particles, gmap, local, opts)
    assert np.all((s.class_scores >= 0) & (s.class_scores <= 1))
    assert np.all((s.instance_scores >= 0) & (s.instance_scores <= 1))
    assert np.all(s.compared_cells <= len(local))
    assert not np.any(np.isnan(s.log_weights))
