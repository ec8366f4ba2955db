"""The filter run frame by frame as on a vehicle: the lost-track signal (overlap of the
particles' local maps with the mapped cells), ``step(on_invalid=...)`` and ``last_update``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from uplam.config import LocalizationConfig, UplamConfig
from uplam.data import Calibration, Frame
from uplam.geometry import se2_from_se3, se3_from_se2
from uplam.localization import (
    LocalizationRun,
    Localizer,
    LocalMap,
    ParticleFilter,
    UpdateInfo,
    planar_increments,
)
from uplam.localization.synthetic import observe_local_map, straight_road_map

ROAD = straight_road_map(length_m=60)
FRAMES = 30
SPIKE_AT = 10
# 8 m sideways in one frame: the particles land beside the road, most of the local map over
# cells without information (the audit's 50 m spike on a simulated drive did the same).
SPIKE = np.array([0.0, 8.0, 0.0])


def ground_truth(n: int = FRAMES) -> np.ndarray:
    """(n, 3) poses along the road's right lane, 1 m per frame."""
    return np.column_stack([5 + np.arange(n) * 1.0, np.full(n, -1.75), np.zeros(n)])


def observe(pose: np.ndarray, i: int) -> LocalMap:
    return observe_local_map(ROAD, pose, rng=i, flip_fraction=0.05, dropout=0.1)


def config() -> LocalizationConfig:
    return LocalizationConfig(instance_mean="observed")


def run_online(seed: int, spike_at: int | None) -> tuple[ParticleFilter, list[UpdateInfo]]:
    """Step a filter along the road with exact odometry, except a spike at ``spike_at``."""
    gt = ground_truth()
    inc = planar_increments(np.stack([se3_from_se2(*p) for p in gt]))
    pf = ParticleFilter(ROAD, config(), rng=seed)
    pf.initialize_gaussian(gt[0], 0.3, 0.02)
    infos = []
    for i in range(FRAMES):
        delta = None if i == 0 else (SPIKE if i == spike_at else inc[i - 1])
        pf.step(delta, observe(gt[i], i))
        assert pf.last_update is not None
        infos.append(pf.last_update)
    return pf, infos


@pytest.mark.parametrize("seed", [0, 1])
def test_tracking_compares_nearly_the_whole_local_map(seed):
    pf, infos = run_online(seed, spike_at=None)
    assert all(u.status == "ok" for u in infos)
    assert min(u.mean_overlap for u in infos) > 0.9
    assert min(u.best_overlap for u in infos) > 0.9
    assert pf.stats.low_overlap_updates == 0
    assert pf.stats.steps == FRAMES


@pytest.mark.parametrize("seed", [0, 1])
def test_odometry_spike_shows_as_low_overlap_and_is_counted(seed, caplog):
    pf, infos = run_online(seed, spike_at=SPIKE_AT)
    before, after = infos[:SPIKE_AT], infos[SPIKE_AT]
    assert min(u.mean_overlap for u in before) > 0.9
    # the status alone says nothing: the update is "ok", the weights are SPEC 4's
    assert after.status == "ok"
    assert after.mean_overlap < 0.5
    assert after.best_overlap < 0.9
    assert pf.stats.low_overlap_updates >= 1
    assert pf.stats.low_overlap_updates == sum(u.mean_overlap < 0.5 for u in infos)
    assert "local map's cells" in caplog.text and "lost" in caplog.text
    # the estimate is meters off: the figure flags a real failure
    est = pf.estimate().pose
    assert np.hypot(*(est[:2] - ground_truth()[-1, :2])) > 1.0


def test_low_overlap_threshold_is_the_filters_argument():
    start = ground_truth()[0]
    local = observe(start, 0)
    counts = []
    for low in (0.5, 0.0):  # the same particles, the same local map
        pf = ParticleFilter(ROAD, config(), rng=0, low_overlap_fraction=low)
        pf.initialize_gaussian(start + SPIKE, 0.3, 0.02)
        info = pf.update(local)
        assert info.status == "ok" and info.mean_overlap < 0.5
        counts.append(pf.stats.low_overlap_updates)
    assert counts == [1, 0]  # 0 counts none
    # the configuration's threshold is the default
    for low in (0.5, 0.0):
        pf = ParticleFilter(ROAD, config().model_copy(update={"low_overlap_fraction": low}), rng=0)
        pf.initialize_gaussian(start + SPIKE, 0.3, 0.02)
        pf.update(local)
        counts.append(pf.stats.low_overlap_updates)
    assert counts == [1, 0, 1, 0]
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="low_overlap_fraction"):
            ParticleFilter(ROAD, config(), low_overlap_fraction=bad)


def test_overlap_figures_are_the_compared_share_of_the_local_map():
    gt = ground_truth()
    pf = ParticleFilter(ROAD, config(), rng=3)
    pf.initialize_gaussian(gt[0], 2.0, 0.1)
    local = observe(gt[0], 0)
    info = pf.update(local)
    scores = pf.last_scores
    assert scores is not None
    share = scores.compared_cells / len(local)
    best = int(np.argmax(scores.log_weights))
    assert info.best_overlap == pytest.approx(share[best])
    assert info.mean_overlap == pytest.approx(float(np.sum(pf.weights * share)))
    assert info.likelihood_ratio == 1.0  # the averages start at the first scored update


def test_degenerate_updates_report_overlap_honestly():
    pf = ParticleFilter(ROAD, config(), rng=0)
    pf.initialize_gaussian((500.0, 500.0, 0.0), 0.1, 0.0)  # far off the map
    info = pf.update(observe(ground_truth()[0], 0))
    assert info.status == "no_overlap"
    assert info.best_overlap == 0.0 and info.mean_overlap == 0.0
    assert np.isnan(info.likelihood_ratio)  # nothing scored yet
    empty = LocalMap(np.zeros((0, 2)), np.zeros(0, np.uint8), np.zeros(0, np.float32),
                     np.zeros(0, np.int32), ROAD.resolution)  # fmt: skip
    info = pf.update(empty)
    assert info.status == "empty_local_map" and np.isnan(info.mean_overlap)
    assert pf.last_update is info
    assert pf.stats.low_overlap_updates == 0  # counted as no_overlap / empty, not twice
    assert pf.stats.no_overlap_updates == 1 and pf.stats.empty_local_maps == 1


def test_step_skips_invalid_odometry_and_counts_the_step():
    gt = ground_truth()
    pf = ParticleFilter(ROAD, config(), rng=0)
    pf.initialize_gaussian(gt[0], 0.3, 0.02)
    pf.step(None, observe(gt[0], 0))
    est = pf.step([np.nan, 0.0, 0.0], observe(gt[1], 1), on_invalid="skip")
    assert pf.stats.invalid_odometry == 1 and pf.stats.spread_events == 1
    assert pf.stats.steps == 2 and pf.stats.updates == 2 and pf.stats.resamplings == 2
    assert np.all(np.isfinite(est.pose))
    assert pf.last_update is not None and pf.last_update.status == "ok"
    # the default still raises, before anything changes or is counted
    before = pf.particles.copy()
    with pytest.raises(ValueError, match="not finite"):
        pf.step([np.nan, 0.0, 0.0], observe(gt[2], 2))
    np.testing.assert_array_equal(pf.particles, before)
    assert pf.stats.steps == 2 and pf.stats.updates == 2
    with pytest.raises(ValueError, match="on_invalid"):
        pf.step(None, observe(gt[2], 2), on_invalid="ignore")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="on_invalid"):
        pf.predict([np.nan, 0.0, 0.0], on_invalid="Skip")  # type: ignore[arg-type]
    assert pf.stats.steps == 2 and pf.stats.invalid_odometry == 1


def test_last_update_is_the_info_that_update_returned():
    gt = ground_truth()
    inc = planar_increments(np.stack([se3_from_se2(*p) for p in gt[:6]]))
    stepped = ParticleFilter(ROAD, config(), rng=5)
    manual = ParticleFilter(ROAD, config(), rng=5)
    assert stepped.last_update is None
    for pf in (stepped, manual):
        pf.initialize_gaussian(gt[0], 0.5, 0.03)
    for i in range(6):
        local = observe(gt[i], i)
        delta = None if i == 0 else inc[i - 1]
        est = stepped.step(delta, local)
        if delta is not None:
            manual.predict(delta)
        info = manual.update(local)
        assert manual.last_update is info
        manual_est = manual.estimate()
        manual.resample()
        # step() is the four calls: same numbers, and the same info kept
        assert dataclasses.asdict(stepped.last_update) == dataclasses.asdict(info)
        np.testing.assert_array_equal(est.pose, manual_est.pose)
    np.testing.assert_array_equal(stepped.particles, manual.particles)


class RoadDrive:
    """An in-memory drive along the road: frames without sensor data (local maps come from
    the road raster)."""

    name = "online-road"

    def __init__(self, n: int) -> None:
        self.gt_poses = np.stack([se3_from_se2(*p) for p in ground_truth(n)])
        self._calibration = Calibration()

    def __len__(self) -> int:
        return len(self.gt_poses)

    def __getitem__(self, i: int) -> Frame:
        pose = self.gt_poses[i]
        return Frame(i, 0.1 * i, np.zeros((0, 3), np.float32), self._calibration,
                     pose_world_vehicle=pose)  # fmt: skip


def local_map_of(frame: Frame) -> LocalMap:
    return observe(se2_from_se3(frame.pose_world_vehicle), frame.index)


def test_localizer_records_the_overlap_per_frame():
    n = 20
    cfg = UplamConfig()
    cfg.localization.instance_mean = "observed"
    drive = RoadDrive(n)
    inc = planar_increments(drive.gt_poses)
    spiked = inc.copy()
    spiked[SPIKE_AT - 1] = SPIKE  # the increment into frame SPIKE_AT
    loc = Localizer(ROAD, cfg, local_maps=local_map_of)
    good, bad = (
        loc.run(drive, odometry=o, initial_pose=ground_truth(1)[0], progress=False)[0]
        for o in (inc, spiked)
    )
    for run in (good, bad):
        assert isinstance(run, LocalizationRun)
        assert run.mean_overlaps is not None and run.best_overlaps is not None
        assert run.mean_overlaps.shape == (n,) and run.best_overlaps.shape == (n,)
        assert run.stats.steps == n
        assert run.stats.low_overlap_updates == int(np.sum(run.mean_overlaps < 0.5))
    assert good.mean_overlaps is not None and bad.mean_overlaps is not None
    assert good.mean_overlaps.min() > 0.9 and good.stats.low_overlap_updates == 0
    assert bad.mean_overlaps[:SPIKE_AT].min() > 0.9
    assert bad.mean_overlaps[SPIKE_AT] < 0.5 and bad.stats.low_overlap_updates >= 1
