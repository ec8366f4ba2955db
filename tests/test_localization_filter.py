"""The particle filter end to end on synthetic maps: convergence, kidnapping recovery, KLD,
degenerate inputs, determinism."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from uplam.classes import VOID_ID
from uplam.config import LocalizationConfig
from uplam.geometry import GridWindow, compose_se2, se2_from_se3, se3_from_se2
from uplam.localization import (
    GlobalMap,
    LocalMap,
    ParticleFilter,
    ablation_config,
    frame_errors,
    simulate_odometry,
    summarize,
)
from uplam.localization.synthetic import observe_local_map, straight_road_map

ROAD = straight_road_map(length_m=110)


def drive(n: int, speed_m: float = 1.0, y: float = -1.75) -> np.ndarray:
    return np.column_stack([5 + np.arange(n) * speed_m, np.full(n, y), np.zeros(n)])


def run_filter(gmap, gt, cfg, seed, start, sigma=None, observe=None, odometry_gt=None):
    """Step a filter along ``gt`` (N, 3); odometry simulated from ``odometry_gt`` (default gt)."""
    poses = np.stack([se3_from_se2(*p) for p in (gt if odometry_gt is None else odometry_gt)])
    odo = simulate_odometry(poses, None, 0.25, seed)
    pf = ParticleFilter(gmap, cfg, rng=seed)
    if sigma is None:
        pf.initialize_gaussian(start)
    else:
        pf.initialize_gaussian(start, *sigma)
    estimates, counts = [], []
    for i in range(len(gt)):
        local = (observe or default_observe)(gmap, gt[i], seed, i)
        if i:
            pf.predict(odo.increments[i - 1])
        pf.update(local)
        estimates.append(pf.estimate().pose)
        pf.resample()
        counts.append(pf.num_particles)
    return pf, np.array(estimates), np.array(counts)


def default_observe(gmap, pose, seed, i):
    return observe_local_map(gmap, pose, rng=1000 * seed + i, flip_fraction=0.1, dropout=0.2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_full_method_tracks_within_one_cell_from_1m_3deg_off(seed):
    gt = drive(70)
    cfg = ablation_config("full").model_copy(update={"instance_mean": "observed"})
    start = compose_se2(gt[0], np.array([0.0, 1.0, np.radians(3.0)]))
    _, est, _ = run_filter(ROAD, gt, cfg, seed, start)
    err = frame_errors(est, gt)
    after = slice(20, None)  # a couple of seconds to converge
    assert summarize(err, after).mae["lateral"] < ROAD.resolution
    assert np.percentile(np.abs(err.lateral[after]), 95) < ROAD.resolution
    assert summarize(err, after).mae["translational"] < 0.2
    assert summarize(err, after).mae["yaw"] < 0.5  # degrees


@pytest.mark.parametrize("variant", ["miou", "miou+reg", "miou+reg+unc"])
def test_class_only_variants_track_laterally(variant):
    gt = drive(60)
    start = compose_se2(gt[0], np.array([0.0, 1.0, np.radians(3.0)]))
    _, est, _ = run_filter(ROAD, gt, ablation_config(variant), 0, start)
    err = frame_errors(est, gt)
    assert summarize(err, slice(20, None)).mae["lateral"] < ROAD.resolution


def blob_map() -> GlobalMap:
    """2 m blobs of random classes (20 % void): every pose looks different."""
    rng = np.random.default_rng(0)
    coarse = rng.integers(0, 4, size=(20, 20)).astype(np.uint8)
    coarse[rng.random((20, 20)) < 0.2] = VOID_ID
    classes = np.kron(coarse, np.ones((10, 10), np.uint8))
    return GlobalMap(GridWindow(0, 0, 200, 200, 0.2), classes, np.zeros((200, 200), np.int32), 4)


def kidnapped_drive(n: int = 60, k: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """(truth, odometry source): at frame k the rest of the drive is moved rigidly by 8 m
    sideways and turned by 0.5 rad, which the odometry does not see."""
    odo = np.column_stack([8 + np.arange(n) * 0.4, np.full(n, 12.0), np.zeros(n)])
    poses = np.stack([se3_from_se2(*p) for p in odo])
    moved = se3_from_se2(*(odo[k] + [0.0, 8.0, 0.5])) @ np.linalg.inv(poses[k])
    truth = odo.copy()
    truth[k:] = se2_from_se3(moved @ poses[k:])
    return truth, odo


def observe_blobs(gmap, pose, seed, i):
    return observe_local_map(
        gmap,
        pose,
        forward_m=(-3, 10),
        lateral_m=5,
        rng=1000 * seed + i,
        flip_fraction=0.05,
        dropout=0.2,
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kidnapping_with_injection_recovers(seed):
    # 60 frames after the kidnapping; uniform injection on a 40 m x 40 m map needs a few
    # thousand particles to hit the true pose within a few degrees
    gmap = blob_map()
    truth, odo = kidnapped_drive(n=80)
    base = ablation_config("miou+reg+unc").model_copy(
        update={"num_particles": 2000, "min_overlap": 0.5}
    )
    on = base.model_copy(update={"injection": base.injection.model_copy(update={"enabled": True})})
    pf, est, _ = run_filter(
        gmap, truth, on, seed, truth[0], (0.3, 0.02), observe_blobs, odometry_gt=odo
    )
    err = frame_errors(est, truth).translational
    assert err[19] < 0.2  # tracking before the kidnapping
    assert pf.stats.injected_particles > 0
    assert np.median(err[-10:]) < 0.2
    # without injection the filter stays lost
    _, est_off, _ = run_filter(
        gmap, truth, base, seed, truth[0], (0.3, 0.02), observe_blobs, odometry_gt=odo
    )
    assert np.min(frame_errors(est_off, truth).translational[-10:]) > 3.0


def test_kld_grows_when_uncertain_and_shrinks_when_converged():
    gt = drive(25)
    cfg = ablation_config("miou+reg+unc").model_copy(update={"num_particles": 3000})
    cfg = cfg.model_copy(
        update={"kld": cfg.kld.model_copy(update={"enabled": True, "min_particles": 60})}
    )
    start = compose_se2(gt[0], np.array([0.0, 1.0, np.radians(3.0)]))
    _, est, counts = run_filter(ROAD, gt, cfg, 0, start, (2.0, 0.1))
    assert counts[:3].max() > 5000  # a 2 m / 6 deg cloud fills many bins
    assert counts[-1] < 500  # converged: few bins (the odometry noise still spans several)
    assert np.all((counts >= 60) & (counts <= cfg.kld.max_particles))
    assert abs(frame_errors(est, gt).lateral[-5:]).mean() < 0.1


def test_same_seed_same_numbers():
    gt = drive(8)
    start = compose_se2(gt[0], np.array([0.0, 0.5, 0.02]))
    cfg = LocalizationConfig()
    _, a, _ = run_filter(ROAD, gt, cfg, 4, start)
    _, b, _ = run_filter(ROAD, gt, cfg, 4, start)
    _, c, _ = run_filter(ROAD, gt, cfg, 5, start)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_empty_local_map_keeps_particles_and_is_counted(caplog):
    pf = ParticleFilter(ROAD, rng=0)
    pf.initialize_gaussian((10.0, -1.75, 0.0))
    before = pf.particles.copy(), pf.log_weights.copy()
    with caplog.at_level(logging.WARNING, logger="uplam.localization.filter"):
        info = pf.update(LocalMap.empty(ROAD.resolution))
        pf.update(LocalMap.empty(ROAD.resolution))
    assert info.status == "empty_local_map"
    assert pf.stats.empty_local_maps == 2
    assert sum("empty local map" in r.message for r in caplog.records) == 1  # warned once
    np.testing.assert_array_equal(pf.particles, before[0])
    np.testing.assert_array_equal(pf.log_weights, before[1])
    pf.estimate()
    assert pf.resample()


def test_all_zero_weights_keep_or_spread():
    # plain mIoU with local classes that the map lacks at every particle: all weights 0
    gmap = GlobalMap(
        GridWindow(0, 0, 50, 50, 0.1), np.zeros((50, 50), np.uint8), np.zeros((50, 50), np.int32), 4
    )
    local = LocalMap(
        np.array([[0.05, 0.05], [0.15, 0.05]]),
        np.array([1, 2], np.uint8),
        np.full(2, 0.2, np.float32),
        np.zeros(2, np.int32),
        0.1,
    )
    for policy in ("keep", "spread"):
        cfg = ablation_config("miou").model_copy(update={"degenerate_policy": policy})
        pf = ParticleFilter(gmap, cfg, rng=0)
        pf.initialize_gaussian((2.5, 2.5, 0.0), 0.3, 0.05)
        before = pf.particles.copy()
        info = pf.update(local)
        assert info.status == "degenerate"
        assert pf.stats.degenerate_updates == 1
        assert np.all(np.isfinite(pf.log_weights))
        moved = not np.array_equal(pf.particles, before)
        assert moved == (policy == "spread")
        assert np.isfinite(pf.estimate().x)


def test_map_without_the_seen_classes_is_handled(caplog):
    # the global map holds drivable only; the local map sees markings and signs as well
    drivable = np.where(ROAD.classes == 0, 0, VOID_ID).astype(np.uint8)
    plain = GlobalMap(ROAD.window, drivable, np.zeros_like(ROAD.instances), 4)
    pf = ParticleFilter(plain, rng=0)
    pf.initialize_gaussian((20.0, -1.75, 0.0), 0.3, 0.02)
    with caplog.at_level(logging.WARNING, logger="uplam.localization.filter"):
        info = pf.update(observe_local_map(ROAD, (20.0, -1.75, 0.0), rng=0))
    assert info.status == "ok"
    assert np.all(np.isfinite(pf.log_weights))
    assert any("do not occur in the global map" in r.message for r in caplog.records)


def test_particles_off_the_map_are_no_overlap():
    pf = ParticleFilter(ROAD, rng=0)
    pf.initialize_gaussian((5000.0, 0.0, 0.0), 1.0, 0.1)
    info = pf.update(observe_local_map(ROAD, (20.0, -1.75, 0.0), rng=0))
    assert info.status == "no_overlap" and pf.stats.no_overlap_updates == 1


def test_nan_odometry_raises_or_is_skipped():
    pf = ParticleFilter(ROAD, rng=0)
    pf.initialize_gaussian((10.0, -1.75, 0.0))
    with pytest.raises(ValueError, match="not finite"):
        pf.predict((np.nan, 0.0, 0.0))
    assert not pf.predict((np.nan, 0.0, 0.0), on_invalid="skip")
    assert pf.stats.invalid_odometry == 1
    assert np.all(np.isfinite(pf.particles))
    with pytest.raises(ValueError, match="delta"):
        pf.predict((1.0, 0.0))
    # finite, but it would move the particles beyond the float64 range: invalid too
    with pytest.raises(ValueError, match="beyond the float64 range"):
        pf.predict((1.7e308, 0.0, 0.0))
    assert not pf.predict((1.7e308, 0.0, 0.0), on_invalid="skip")
    assert pf.stats.invalid_odometry == 2 and np.all(np.isfinite(pf.particles))


def test_uninitialized_and_bad_initialization_raise():
    pf = ParticleFilter(ROAD, rng=0)
    with pytest.raises(RuntimeError, match="initialize"):
        pf.update(LocalMap.empty(ROAD.resolution))
    with pytest.raises(ValueError, match="pose"):
        pf.initialize_gaussian((np.nan, 0.0, 0.0))
    with pytest.raises(ValueError, match="region"):
        pf.initialize_uniform((5.0, 1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="global_map"):
        ParticleFilter("map")  # type: ignore[arg-type]
    from uplam.config import UplamConfig

    with pytest.raises(ValueError, match="config: expected the localization section"):
        ParticleFilter(ROAD, UplamConfig())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="num_particles: expected an integer"):
        pf.initialize_gaussian((10.0, -1.75, 0.0), num_particles=2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sigma_xy_m"):
        pf.initialize_gaussian((10.0, -1.75, 0.0), sigma_xy_m=float("nan"))


def test_injection_survives_frames_no_tracked_particle_explains():
    # with the plain mIoU a frame can score every particle -inf (ln 0); the likelihood
    # averages of the injection must stay finite and keep working afterwards
    cfg = ablation_config("miou").model_copy(
        update={"injection": LocalizationConfig().injection.model_copy(update={"enabled": True})}
    )
    pf = ParticleFilter(ROAD, cfg, rng=0)
    pf.initialize_gaussian((20.0, -1.75, 0.0), 0.3, 0.02)
    pf.update(observe_local_map(ROAD, (20.0, -1.75, 0.0), rng=0))
    pf._track_likelihood(np.full(pf.num_particles, -np.inf))
    assert np.isfinite(pf._log_w_slow) and np.isfinite(pf._log_w_fast)
    assert 0.0 < pf.injection_probability() <= cfg.injection.max_fraction


def test_uniform_initialization_covers_the_informative_cells():
    pf = ParticleFilter(ROAD, rng=0)
    pf.initialize_uniform(num_particles=2000)
    rows, cols, inside = ROAD.window.rows_cols(pf.particles[:, :2])
    assert inside.all()
    assert np.all(ROAD.classes[rows, cols] != VOID_ID)
    assert pf.particles[:, 2].min() < -3.0 and pf.particles[:, 2].max() > 3.0
    pf.initialize_uniform((0.0, 10.0, -1.0, 1.0), num_particles=500)
    assert pf.particles[:, 0].min() >= 0 and pf.particles[:, 0].max() <= 10


def test_motion_noise_is_a_quarter_of_the_motion_plus_the_floors():
    from uplam.config.localization import MotionNoiseConfig
    from uplam.localization import MotionModel

    assert tuple(MotionNoiseConfig().relative_sigma) == (0.25, 0.25, 0.25)  # SPEC 5
    model = MotionModel()
    np.testing.assert_allclose(
        model.sigmas(np.array([2.0, -1.0, 0.4])), [0.5 + 0.02, 0.25 + 0.02, 0.1 + 0.002]
    )
