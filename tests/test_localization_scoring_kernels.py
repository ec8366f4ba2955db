"""Parity of the scoring kernel's class-count paths with the plain NumPy reference.

The Rust kernel groups the local cells by class and sums the class counts in registers for up
to 4, 8 and 16 classes, and cell by cell into a banked table above 16 (packed labels up to 127
classes, unpacked beyond). Each path is checked here on local maps large enough that every
class spans several blocks of cells, with instance candidates at every position of a block.
"""

from __future__ import annotations

import numpy as np
import pytest

from localization_reference import VOID, assert_scores_match_reference
from uplam.geometry import GridWindow
from uplam.localization import GlobalMap, LocalMap, ScoringOptions


def large_scene(seed: int, k: int, res: float = 0.25):
    rng = np.random.default_rng(seed)
    ny, nx = 70, 80
    classes = rng.integers(0, k, size=(ny, nx)).astype(np.uint8)
    classes[rng.random((ny, nx)) < 0.2] = VOID
    # instance ids on about a third of the cells (things and stuff), in 2 x 2 blobs
    blobs = (ny // 2, nx // 2)
    blob_ids = rng.integers(1, 40, size=blobs) * (rng.random(blobs) < 0.35)
    instances = np.kron(blob_ids, np.ones((2, 2), np.int64)).astype(np.int32)
    window = GridWindow(-37, -29, nx, ny, res)
    gmap = GlobalMap(window, classes, instances, num_classes=k)
    side = 48  # 2304 local cells: every class of up to 8 spans more than one block of cells
    g = (np.arange(side) - side // 2 + 0.5) * res
    gx, gy = np.meshgrid(g, g)
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    m = len(xy)
    # few classes in most cells, so some classes have long runs and others short ones
    lc = np.where(rng.random(m) < 0.6, rng.integers(0, min(k, 3), m), rng.integers(0, k, m))
    lc = lc.astype(np.uint8)
    lc[rng.random(m) < 0.05] = VOID  # no information: skipped
    lu = rng.random(m).astype(np.float32)
    lu[::23] = 0.0
    li = np.where(rng.random(m) < 0.3, rng.integers(1, 9, size=m), 0).astype(np.int32)
    local = LocalMap(xy, lc, lu, li, res)
    cx = (window.ix0 + nx / 2) * res
    cy = (window.iy0 + ny / 2) * res
    particles = np.column_stack(
        [cx + rng.normal(0, 3.0, 12), cy + rng.normal(0, 3.0, 12), rng.uniform(-np.pi, np.pi, 12)]
    )
    particles[0] = [cx, cy, 0.0]
    particles[1] = [cx + 0.3 * nx * res, cy - 0.3 * ny * res, 0.4]  # partly off the map
    return gmap, local, particles


@pytest.mark.parametrize("k", [3, 4, 6, 8, 12, 16, 20, 130])
@pytest.mark.parametrize(
    ("metric", "unc", "inst", "mean"),
    [
        ("miou", True, True, "matched"),
        ("miou", False, True, "observed"),
        ("cosine", True, False, "matched"),
        ("accuracy", False, False, "matched"),
    ],
)
def test_every_class_count_path_matches_the_reference(k, metric, unc, inst, mean):
    gmap, local, particles = large_scene(k, k)
    assert gmap.core_arguments()["flagged"] is (k <= 127)
    opts = ScoringOptions(
        metric=metric,
        regularizer_r=10.0,
        use_uncertainty=unc,
        use_instances=inst,
        instance_mean=mean,
    )
    got = assert_scores_match_reference(gmap, local, particles, opts, k)
    assert np.all(got.compared_cells[:1] > 1000)  # the aligned particle compares most cells
