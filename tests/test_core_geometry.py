"""uplam._core geometry kernels: parity with NumPy references and boundary validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from uplam import _core
from uplam.geometry import cell_indices, transform_points_se2

finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
point_arrays = st.integers(0, 300).flatmap(lambda n: arrays(np.float64, (n, 2), elements=finite))


def se2_reference(points: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    return points @ rot.T + np.array([x, y])


@settings(max_examples=200, deadline=None)
@given(point_arrays, finite, finite, st.floats(-10, 10))
def test_transform_se2_matches_numpy(points, x, y, yaw):
    got = transform_points_se2(points, (x, y, yaw))
    np.testing.assert_allclose(got, se2_reference(points, x, y, yaw), rtol=1e-12, atol=1e-9)
    assert got.dtype == np.float64 and got.shape == points.shape


@settings(max_examples=200, deadline=None)
@given(point_arrays, st.floats(0.01, 10.0))
def test_cell_indices_match_numpy_floor(points, resolution):
    got = cell_indices(points, resolution)
    np.testing.assert_array_equal(got, np.floor(points / resolution).astype(np.int64))
    assert got.dtype == np.int64


def test_large_input_uses_parallel_path_identically():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-100, 100, size=(200_000, 2))
    moved = transform_points_se2(pts, (1.0, 2.0, 0.3))
    cells = cell_indices(pts, 0.1)
    # 1000-point pieces stay below the kernels' parallel threshold: bit-identical results
    pieces = np.split(pts, 200)
    serial_moved = np.concatenate([transform_points_se2(p, (1.0, 2.0, 0.3)) for p in pieces])
    np.testing.assert_array_equal(moved, serial_moved)
    np.testing.assert_array_equal(cells, np.concatenate([cell_indices(p, 0.1) for p in pieces]))
    np.testing.assert_allclose(moved, se2_reference(pts, 1.0, 2.0, 0.3), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(cells, np.floor(pts / 0.1).astype(np.int64))


def test_negative_coordinates_floor_not_truncate():
    np.testing.assert_array_equal(cell_indices(np.array([[-0.01, 0.01]]), 0.1), [[-1, 0]])


@pytest.mark.parametrize(
    ("value", "needle"),
    [
        (np.zeros((5, 3)), "points: expected shape (N, 2)"),
        (np.zeros(4), "points: expected shape (N, 2)"),
        (np.zeros((5, 2), dtype=np.float32), "points: expected dtype"),
        (np.zeros((2, 5)).T, "C-contiguous"),
        ([[0.0, 1.0]], "points: expected a numpy array"),
        (None, "points: expected a numpy array"),
    ],
)
def test_raw_core_rejects_bad_arrays_with_named_errors(value, needle):
    for call in (
        lambda: _core.transform_points_se2(value, (0.0, 0.0, 0.0)),
        lambda: _core.cell_indices(value, 0.1),
    ):
        with pytest.raises(ValueError, match=None) as info:
            call()
        assert needle in str(info.value)
        assert isinstance(info.value, _core.ShapeError)


@pytest.mark.parametrize("resolution", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_resolution_raises(resolution):
    with pytest.raises(ValueError, match="resolution"):
        cell_indices(np.zeros((3, 2)), resolution)


def test_non_finite_coordinates_raise_not_panic():
    with pytest.raises(ValueError, match="points"):
        cell_indices(np.array([[0.0, np.nan]]), 0.1)
    with pytest.raises(ValueError, match="points"):
        cell_indices(np.array([[1e300, 0.0]]), 0.1)
    with pytest.raises(ValueError, match="pose"):
        transform_points_se2(np.zeros((1, 2)), (np.nan, 0.0, 0.0))


def test_wrapper_accepts_lists_and_non_contiguous():
    pts = np.arange(12, dtype=np.float32).reshape(6, 2)[::2]
    np.testing.assert_allclose(transform_points_se2(pts, (0, 0, 0)), pts.astype(np.float64))
    np.testing.assert_array_equal(cell_indices([[0.25, -0.25]], 0.5), [[0, -1]])


def test_empty_input():
    assert transform_points_se2(np.zeros((0, 2)), (1, 2, 3)).shape == (0, 2)
    assert cell_indices(np.zeros((0, 2)), 0.1).shape == (0, 2)


def test_wrap_angle_never_returns_plus_pi():
    from uplam.geometry.poses import wrap_angle

    below = np.nextafter(-np.pi, -4.0)
    assert -np.pi <= wrap_angle(below) < np.pi
    values = wrap_angle(np.array([below, np.pi, -np.pi, 3 * np.pi, 0.5]))
    assert np.all((values >= -np.pi) & (values < np.pi))
    np.testing.assert_allclose(values[[1, 2, 3, 4]], [-np.pi, -np.pi, -np.pi, 0.5])


def test_invert_se3_and_grid_window_check_their_arguments():
    from uplam.geometry import GridWindow
    from uplam.geometry.poses import invert_se3

    with pytest.raises(ValueError, match=r"pose: expected shape \(\.\.\., 4, 4\)"):
        invert_se3(np.eye(3))
    with pytest.raises(ValueError, match="nx: expected an integer"):
        GridWindow(ix0=0, iy0=0, nx=1.5, ny=2, resolution=0.1)
    w = GridWindow(ix0=np.int64(-3), iy0=0, nx=np.int32(4), ny=2, resolution=0.1)
    assert type(w.ix0) is int and type(w.nx) is int and w.nx == 4
    with pytest.raises(ValueError, match="exceed int64"):
        GridWindow(ix0=-(2**63), iy0=0, nx=2**64, ny=1, resolution=0.1)
    with pytest.raises(ValueError, match="exceed int64"):
        GridWindow(ix0=0, iy0=2**63 - 2, nx=1, ny=2, resolution=0.1)
