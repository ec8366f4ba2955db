"""Simulated odometry (SPEC 5) and the localization error metrics."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uplam.geometry import compose_se2, se2_from_se3, se3_from_se2
from uplam.localization import (
    aggregate_over_seeds,
    frame_errors,
    planar_increments,
    simulate_odometry,
    summarize,
)


def curvy_poses(n: int = 50) -> np.ndarray:
    t = np.arange(n) * 0.1
    yaw = 0.3 * np.sin(t)
    x = np.cumsum(np.cos(yaw)) * 0.8
    y = np.cumsum(np.sin(yaw)) * 0.8
    return np.stack([se3_from_se2(a, b, c) for a, b, c in zip(x, y, yaw, strict=True)])


def test_noiseless_increments_reproduce_the_trajectory():
    poses = curvy_poses()
    odo = simulate_odometry(poses, np.arange(50) * 0.1, relative_sigma=0.0)
    p = se2_from_se3(poses[0])
    for i, d in enumerate(odo.increments):
        p = compose_se2(p, d)
        np.testing.assert_allclose(p, se2_from_se3(poses[i + 1]), atol=1e-9)
    np.testing.assert_allclose(odo.velocities, odo.true_velocities)
    np.testing.assert_allclose(odo.dt, 0.1)
    np.testing.assert_allclose(odo.true_velocities[:, 0], odo.true_increments[:, 0] / 0.1)


def test_noise_is_proportional_to_each_velocity_and_seeded():
    poses = curvy_poses(400)
    a = simulate_odometry(poses, None, 0.25, seed=3)
    b = simulate_odometry(poses, None, 0.25, seed=3)
    c = simulate_odometry(poses, None, 0.25, seed=4)
    np.testing.assert_array_equal(a.velocities, b.velocities)
    assert not np.array_equal(a.velocities, c.velocities)
    z = (a.velocities - a.true_velocities) / (0.25 * np.abs(a.true_velocities))
    assert abs(z.std() - 1.0) < 0.05 and abs(z.mean()) < 0.05
    # a component without motion gets no noise (sigma = 0.25 |v| = 0)
    straight = np.stack([se3_from_se2(float(i), 0.0, 0.0) for i in range(10)])
    s = simulate_odometry(straight, None, 0.25, seed=0)
    np.testing.assert_array_equal(s.velocities[:, 1:], 0.0)


def test_odometry_bad_inputs():
    poses = curvy_poses(5)
    bad = poses.copy()
    bad[2, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        simulate_odometry(bad)
    with pytest.raises(ValueError, match="timestamps"):
        simulate_odometry(poses, np.arange(3.0))
    with pytest.raises(ValueError, match="poses"):
        planar_increments(np.zeros((3, 3, 3)))
    assert len(simulate_odometry(poses[:1])) == 0
    # non-increasing timestamps fall back to dt = 1 (velocities = increments)
    same = simulate_odometry(poses, np.zeros(5), 0.0)
    np.testing.assert_allclose(same.velocities, same.increments)


def test_lateral_and_longitudinal_in_the_heading_frame():
    gt = np.array([[0.0, 0.0, np.pi / 2], [10.0, 5.0, 0.0], [0.0, 0.0, np.pi - 0.01]])
    est = np.array([[0.3, 1.0, np.pi / 2 + 0.1], [10.0, 4.8, -0.2], [0.0, 0.0, -np.pi + 0.01]])
    e = frame_errors(est, gt)
    # heading +y: moving 1 m along +y is longitudinal, +0.3 m along x is to the right
    np.testing.assert_allclose(e.longitudinal[0], 1.0, atol=1e-12)
    np.testing.assert_allclose(e.lateral[0], -0.3, atol=1e-12)
    np.testing.assert_allclose(e.lateral[1], -0.2, atol=1e-12)
    np.testing.assert_allclose(e.translational, [np.hypot(0.3, 1.0), 0.2, 0.0], atol=1e-12)
    np.testing.assert_allclose(e.yaw, np.degrees([0.1, -0.2, 0.02]), atol=1e-9)  # wrapped


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 10_000))
def test_errors_are_invariant_to_a_common_rigid_motion(seed):
    rng = np.random.default_rng(seed)
    gt = np.column_stack([rng.normal(0, 10, (20, 2)), rng.uniform(-np.pi, np.pi, 20)])
    est = gt + rng.normal(0, [0.3, 0.3, 0.05], (20, 3))
    motion = np.array([rng.normal(0, 50), rng.normal(0, 50), rng.uniform(-np.pi, np.pi)])
    a = frame_errors(est, gt)
    b = frame_errors(compose_se2(motion, est), compose_se2(motion, gt))
    for name in ("lateral", "longitudinal", "translational", "yaw"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-8)
    np.testing.assert_allclose(a.lateral**2 + a.longitudinal**2, a.translational**2, atol=1e-9)


def test_mae_rmse_and_seed_aggregate():
    gt = np.zeros((4, 3))
    est = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 3.0, 0.0], [0.0, -3.0, 0.0]])
    s = summarize(frame_errors(est, gt))
    assert s.mae["lateral"] == pytest.approx(2.0)
    assert s.rmse["lateral"] == pytest.approx(np.sqrt(5.0))
    assert s.mae["longitudinal"] == 0.0 and s.frames == 4
    partial = summarize(frame_errors(est, gt), slice(2, None))
    assert partial.mae["lateral"] == pytest.approx(3.0) and partial.frames == 2
    agg = aggregate_over_seeds([s, partial])
    assert agg.mean["mae"]["lateral"] == pytest.approx(2.5)
    assert agg.std["mae"]["lateral"] == pytest.approx(np.std([2.0, 3.0], ddof=1))
    assert aggregate_over_seeds([s]).std["rmse"]["yaw"] == 0.0
    assert set(agg.to_dict()) == {"mean", "std", "seeds"}
    with pytest.raises(ValueError, match="at least one"):
        aggregate_over_seeds([])


def test_error_inputs_and_csv():
    gt = se3_from_se2(1.0, 2.0, 0.5)[None].repeat(3, axis=0)
    e = frame_errors(gt, gt)  # (N, 4, 4) accepted
    assert np.all(e.translational == 0)
    rows = list(csv.reader(io.StringIO(e.to_csv_text(np.array([0.0, 0.1, 0.2])))))
    assert rows[0] == [
        "frame",
        "timestamp",
        "lateral_m",
        "longitudinal_m",
        "translational_m",
        "yaw_deg",
    ]
    assert len(rows) == 4 and float(rows[2][1]) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="differ"):
        frame_errors(np.zeros((2, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        frame_errors(np.full((2, 3), np.nan), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="component"):
        e.component("vertical")
