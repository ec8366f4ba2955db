"""A second pass through the same town: ``drive.time_offset_s`` and ``sensor_seed``.

The evaluation localizes on a drive other than the one the map was built from: the same town
and route, sampled at other times, with fresh sensor and perception noise.
"""

from __future__ import annotations

import numpy as np
import pytest

from simulation_support import small_config
from uplam.config.simulation import DriveConfig, SimulationConfig, TownConfig
from uplam.simulation import SyntheticDrive, generate_trajectory, generate_world


@pytest.fixture(scope="module")
def world():
    return generate_world(TownConfig(), 0)


def test_time_offset_of_one_frame_is_the_next_frame(world):
    base = generate_trajectory(world.network, world.approaches, DriveConfig(num_frames=40), 3)
    later = generate_trajectory(
        world.network, world.approaches, DriveConfig(num_frames=40, time_offset_s=0.1), 3
    )
    np.testing.assert_allclose(later.poses[:-1], base.poses[1:], atol=1e-9)
    np.testing.assert_allclose(later.timestamps, base.timestamps)  # timestamps start at 0
    assert later.legs == base.legs


def test_half_frame_offset_lies_between_the_poses(world):
    base = generate_trajectory(world.network, world.approaches, DriveConfig(num_frames=60), 2)
    half = generate_trajectory(
        world.network, world.approaches, DriveConfig(num_frames=60, time_offset_s=0.05), 2
    )
    a, b, m = base.poses[:-1, :2, 3], base.poses[1:, :2, 3], half.poses[:-1, :2, 3]
    moving = np.linalg.norm(b - a, axis=1) > 0.05
    assert moving.sum() > 30
    # on the segment between consecutive base poses (the path is smooth: within 2 cm)
    seg = b - a
    t = np.einsum("ij,ij->i", m - a, seg) / np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-12)
    off = np.linalg.norm(a + t[:, None] * seg - m, axis=1)
    assert np.all((t[moving] > 0.2) & (t[moving] < 0.8))
    assert off[moving].max() < 0.02


def test_zero_offset_and_default_sensor_seed_change_nothing(world):
    a = generate_trajectory(world.network, world.approaches, DriveConfig(num_frames=30), 1)
    b = generate_trajectory(
        world.network, world.approaches, DriveConfig(num_frames=30, time_offset_s=0.0), 1
    )
    assert a.poses.tobytes() == b.poses.tobytes()


def test_sensor_seed_keeps_town_and_route_and_changes_the_noise():
    cfg = small_config(seed=4, frames=3)
    base = SyntheticDrive(cfg)
    same = SyntheticDrive(SimulationConfig.model_validate({**cfg.model_dump(), "sensor_seed": 4}))
    other = SyntheticDrive(SimulationConfig.model_validate({**cfg.model_dump(), "sensor_seed": 9}))
    assert base.sensor_seed == 4 and other.sensor_seed == 9
    assert base.gt_poses.tobytes() == other.gt_poses.tobytes()
    assert np.array_equal(base.gt_map.classes, other.gt_map.classes)
    f0, f_same, f_other = base[1], same[1], other[1]
    assert f0.points.tobytes() == f_same.points.tobytes()
    assert f0.points.tobytes() != f_other.points.tobytes()
    p0, p1 = f0.perception["front"], f_other.perception["front"]
    assert not np.array_equal(p0.alpha, p1.alpha)
    # the same scene: ground-truth labels do not depend on the noise
    assert np.array_equal(base.labels(1, "front")[0], other.labels(1, "front")[0])


def test_a_second_pass_can_reuse_the_town():
    from uplam.config import UplamConfig

    cfg = UplamConfig().with_overrides(["simulation.drive.num_frames=3"])
    first = SyntheticDrive(cfg)
    again = SyntheticDrive(cfg.simulation.model_copy(update={"sensor_seed": 7}), world=first.world)
    fresh = SyntheticDrive(cfg.simulation.model_copy(update={"sensor_seed": 7}))
    assert again.world is first.world
    np.testing.assert_array_equal(again[1].points, fresh[1].points)
    with pytest.raises(ValueError, match="another town or seed"):
        SyntheticDrive(cfg, seed=1, world=first.world)
    with pytest.raises(ValueError, match="expected a World"):
        SyntheticDrive(cfg, world="town")  # type: ignore[arg-type]
