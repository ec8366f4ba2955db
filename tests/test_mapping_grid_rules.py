"""The grid's rules where values tie or reach a limit (SPEC 3 and docs/map-format.md): which
measurement is "latest", which class wins a tie, and where merging stops."""

from __future__ import annotations

import numpy as np
import pytest

from uplam import _core
from uplam.mapping.quantization import MAX_CELL_COUNT

METHODS = ("evidential", "log-odds-softmax", "latest")


def one_cell_grid(alphas: list[list[float]], timestamp: float = 1.0) -> _core.PanopticGrid:
    """Each alpha row is one measurement of the cell at (0.05, 0.05) m, all at ``timestamp``."""
    k = len(alphas[0])
    grid = _core.PanopticGrid(0.1, 8, k)
    for alpha in alphas:
        grid.integrate(
            np.array([[0.05, 0.05, 0.0]], np.float32),
            np.eye(4),
            np.array([alpha], np.float32),
            np.zeros((1, k), np.float32),
            None,
            timestamp,
        )
    return grid


@pytest.mark.parametrize(
    ("a", "b"),
    [
        ([2.0, 1.0], [1.0, 2.0]),  # equal S: the alpha bit pattern decides
        ([1048576.0, 1.0625], [1048576.0, 1.03125]),  # S differs below float32 precision
    ],
)
def test_latest_of_equal_timestamps_does_not_depend_on_the_order(a, b):
    first = one_cell_grid([a, b]).raw()["latest_alpha"]
    second = one_cell_grid([b, a]).raw()["latest_alpha"]
    np.testing.assert_array_equal(first, second)
    np.testing.assert_array_equal(first, [a])


@pytest.mark.parametrize("method", METHODS)
def test_a_tie_between_classes_goes_to_the_smallest_id(method):
    grid = one_cell_grid([[2.0, 2.0, 1.0, 1.0]])
    classes = grid.sparse(method, False)[3]
    assert classes.tolist() == [0]


def _raw_cell(count: int, k: int = 2) -> _core.PanopticGrid:
    return _core.PanopticGrid.from_raw(
        0.1, 8, k,
        np.zeros(1, np.int64), np.zeros(1, np.int64),
        np.array([count], np.uint32),
        np.full((1, k), count * 2**20, np.uint64),  # alpha 1 per measurement
        np.zeros((1, k), np.int64),
        np.ones((1, k), np.float32),
        np.zeros(1), np.zeros(1, np.int32),
    )  # fmt: skip


def test_merge_reaches_the_count_limit_and_stops_beyond_it():
    none = np.zeros(0, np.int32)
    grid = _raw_cell(MAX_CELL_COUNT - 1)
    grid.merge_from(_raw_cell(1), none, none)
    assert grid.raw()["counts"].tolist() == [MAX_CELL_COUNT]
    with pytest.raises(_core.UplamError):
        grid.merge_from(_raw_cell(1), none, none)
    assert grid.raw()["counts"].tolist() == [MAX_CELL_COUNT]  # a refused merge changes nothing
