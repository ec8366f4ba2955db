"""The vehicle's drive: 10 Hz, on the road, within speed and acceleration limits."""

from __future__ import annotations

import numpy as np
import pytest

from uplam.classes import VOID_ID
from uplam.config.simulation import DriveConfig, TownConfig
from uplam.geometry import yaw_of
from uplam.simulation import generate_trajectory, generate_world


@pytest.fixture(scope="module")
def world():
    return generate_world(TownConfig(), 0)


@pytest.fixture(scope="module")
def demo(world):
    return generate_trajectory(world.network, world.approaches, DriveConfig(), 0)


def test_demo_drive_length_and_rate(demo):
    assert len(demo) >= 300
    assert demo.length_m == pytest.approx(300.0, abs=2.0)
    np.testing.assert_allclose(np.diff(demo.timestamps), 0.1)


def test_poses_are_planar_rigid_and_on_the_road(world, demo):
    poses = demo.poses
    np.testing.assert_allclose(poses[:, 2, 3], 0.0)
    np.testing.assert_allclose(
        poses[:, :3, :3] @ np.swapaxes(poses[:, :3, :3], 1, 2),
        np.eye(3)[None].repeat(len(poses), 0),
        atol=1e-12,
    )
    gt = world.ground_truth()
    rows, cols, inside = gt.window.rows_cols(poses[:, :2, 3])
    assert inside.all()
    # the rear axle center is always on the carriageway (drivable or a marking on it)
    assert np.all(gt.classes[rows, cols] != VOID_ID)


def test_speed_and_acceleration_limits(demo):
    cfg = DriveConfig()
    step = np.linalg.norm(np.diff(demo.poses[:, :2, 3], axis=0), axis=1)
    speed = step / 0.1
    assert speed.max() <= cfg.speed_limit_mps + 1e-6
    accel = np.diff(speed) / 0.1
    # finite differences of sampled positions: allow a little slack
    assert accel.max() <= cfg.max_accel_mps2 * 1.1
    assert accel.min() >= -cfg.max_decel_mps2 * 1.1
    yaw = np.unwrap(yaw_of(demo.poses))
    lateral = np.abs(np.diff(yaw) / 0.1) * speed
    assert lateral.max() <= cfg.max_lateral_accel_mps2 * 1.15
    # urban speeds: mostly moving, at most 50 km/h
    assert 4.0 < np.mean(speed) < 13.9


def test_long_drive_turns_at_intersections(world):
    long = generate_trajectory(world.network, world.approaches, DriveConfig(length_m=2000.0), 1)
    assert long.length_m >= 2000.0 - 1.0
    yaw = np.unwrap(yaw_of(long.poses))
    # heading changes of about 90 deg within 5 s happen (turns at junctions)
    window = 50
    turns = np.abs(yaw[window:] - yaw[:-window])
    assert turns.max() > np.deg2rad(70)
    visited = {leg.road for leg in long.legs}
    assert len(visited) >= 5


def test_exact_frame_count_and_determinism(world):
    a = generate_trajectory(world.network, world.approaches, DriveConfig(num_frames=123), 5)
    b = generate_trajectory(world.network, world.approaches, DriveConfig(num_frames=123), 5)
    c = generate_trajectory(world.network, world.approaches, DriveConfig(num_frames=123), 6)
    assert len(a) == 123
    assert a.poses.tobytes() == b.poses.tobytes()
    assert not np.allclose(a.poses[-1], c.poses[-1])
