"""SparseGlobalMap: the same scores and filter runs as the dense GlobalMap, windows that hold
every placed cell, memory that follows the cells instead of the bounding box."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uplam.classes import VOID_ID
from uplam.config.models import LocalizationConfig
from uplam.geometry.grid import GridWindow
from uplam.localization import (
    GlobalMap,
    LocalMap,
    ParticleFilter,
    ScoringOptions,
    SparseGlobalMap,
    score_particles,
)
from uplam.localization.synthetic import observe_local_map, straight_road_map


def random_map(seed: int, nx: int = 70, ny: int = 50, ix0: int = -31, iy0: int = 12) -> GlobalMap:
    gen = np.random.default_rng(seed)
    classes = gen.integers(0, 6, (ny, nx)).astype(np.uint8)
    classes[classes >= 4] = VOID_ID
    instances = np.where(gen.random((ny, nx)) < 0.3, gen.integers(1, 4, (ny, nx)), 0)
    window = GridWindow(ix0, iy0, nx, ny, 0.1)
    return GlobalMap(window, classes, instances.astype(np.int32), 4)


def random_local(seed: int, m: int = 400, radius: float = 1.2) -> LocalMap:
    gen = np.random.default_rng(seed)
    xy = gen.uniform(-radius, radius, (m, 2))
    return LocalMap(
        xy,
        gen.integers(0, 4, m).astype(np.uint8),
        gen.uniform(0.01, 1.0, m).astype(np.float32),
        gen.integers(0, 4, m).astype(np.int32),
        0.1,
    )


def scores_through_window(
    sparse: SparseGlobalMap, particles: np.ndarray, local: LocalMap, opts: ScoringOptions
):
    reach = float(np.sqrt(np.max(np.sum(local.xy**2, axis=1))))
    lo, hi = particles[:, :2].min(axis=0), particles[:, :2].max(axis=0)
    window = sparse.window_covering(lo[0] - reach, lo[1] - reach, hi[0] + reach, hi[1] + reach)
    return score_particles(particles, window, local, opts)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    margin=st.sampled_from([0.0, 0.3, 50.0]),
    metric=st.sampled_from(["miou", "cosine", "accuracy"]),
    uncertainty=st.booleans(),
    instances=st.booleans(),
)
def test_scores_equal_the_dense_map(seed, margin, metric, uncertainty, instances):
    dense = random_map(seed)
    sparse = SparseGlobalMap.from_global_map(dense, margin_m=margin)
    gen = np.random.default_rng(seed + 1)
    # particles over the map, some beyond its edge (x in [-3.1, 3.9), y in [1.2, 6.2))
    particles = np.column_stack(
        [gen.uniform(-4.0, 4.5, 60), gen.uniform(0.5, 7.0, 60), gen.uniform(-np.pi, np.pi, 60)]
    )
    local = random_local(seed + 2)
    opts = ScoringOptions(
        metric=metric,
        use_regularizer=True,
        use_uncertainty=uncertainty,
        use_instances=instances,
    )
    a = score_particles(particles, dense, local, opts)
    b = scores_through_window(sparse, particles, local, opts)
    for name in ("log_weights", "class_scores", "instance_scores"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.compared_cells, b.compared_cells)
    np.testing.assert_array_equal(a.matched_instances, b.matched_instances)
    assert np.any(a.compared_cells > 0)


def test_filter_runs_are_identical_to_the_dense_map():
    dense = straight_road_map(length_m=200.0, jitter_m=3.0, seed=4)
    sparse = SparseGlobalMap.from_global_map(dense, margin_m=10.0)
    config = LocalizationConfig()
    runs = []
    for gm in (dense, sparse):
        pf = ParticleFilter(gm, config, rng=5)
        pf.initialize_gaussian((10.0, 0.5, 0.02))
        track = []
        truth = np.array([10.0, 0.0, 0.0])
        for i in range(60):
            if i:
                truth = truth + np.array([2.5, 0.0, 0.0])
                pf.predict((2.5, 0.0, 0.0))
            local = observe_local_map(dense, truth, rng=i, flip_fraction=0.05, dropout=0.2)
            pf.update(local)
            track.append(pf.estimate().pose)
            pf.resample()
        runs.append(np.array(track))
    np.testing.assert_array_equal(runs[0], runs[1])
    # the drive left the first window: the cache holds more than one, each far smaller than
    # the map
    windows = sparse.cached_windows()
    assert len(windows) >= 2
    assert all(w.nx * w.ny < 0.5 * dense.window.nx * dense.window.ny for w in windows)


def test_uniform_initialization_draws_the_same_cells():
    dense = straight_road_map(length_m=60.0)
    sparse = SparseGlobalMap.from_global_map(dense)
    np.testing.assert_array_equal(dense.informative_cells(), sparse.informative_cells())
    np.testing.assert_array_equal(dense.classes_present(), sparse.classes_present())
    a = ParticleFilter(dense, rng=3)
    b = ParticleFilter(sparse, rng=3)
    a.initialize_uniform()
    b.initialize_uniform()
    np.testing.assert_array_equal(a.particles, b.particles)
    # drawn by rank: the filter keeps no list of the map's cells (16 bytes per cell each)
    listed = []
    sparse.informative_cells = lambda: listed.append(1)  # type: ignore[method-assign]
    c = ParticleFilter(sparse, rng=3)
    c.initialize_uniform()
    np.testing.assert_array_equal(c.particles, b.particles)
    assert not listed


def test_windows_are_cached_grown_and_clipped():
    dense = random_map(0, nx=200, ny=100, ix0=0, iy0=0)  # 20 m x 10 m
    sparse = SparseGlobalMap.from_global_map(dense, margin_m=2.0, cached_windows=2)
    w1 = sparse.window_covering(5.0, 4.0, 6.0, 5.0)
    # [49, 61] x [39, 51] grown by 20 cells
    assert (w1.window.ix0, w1.window.iy0, w1.window.nx, w1.window.ny) == (29, 19, 53, 53)
    np.testing.assert_array_equal(w1.classes, dense.classes[19:72, 29:82])
    # the instance ids of cells without a class are never read, and not kept
    known = dense.classes[19:72, 29:82] != VOID_ID
    np.testing.assert_array_equal(w1.instances[known], dense.instances[19:72, 29:82][known])
    assert not np.any(w1.instances[~known])
    assert sparse.window_covering(5.5, 4.5, 6.5, 5.5) is w1  # inside: reused
    w2 = sparse.window_covering(-50.0, -50.0, 0.5, 0.5)  # clipped to the extent's corner
    assert (w2.window.ix0, w2.window.iy0) == (0, 0)
    assert w2.window.nx == w2.window.ny == 27  # cells 0 .. 6 grown by 20
    w3 = sparse.window_covering(100.0, 100.0, 101.0, 101.0)  # beyond the map: its edge
    assert (w3.window.ix0 + w3.window.nx, w3.window.iy0 + w3.window.ny) == (200, 100)
    assert len(sparse.cached_windows()) == 2  # w1 evicted
    assert sparse.window_covering(5.0, 4.0, 6.0, 5.0) is not w1


def test_memory_follows_the_cells_not_the_box():
    # a 1 km diagonal road, 10 m wide, at 0.5 m cells: a box of about 1430 x 1430 cells, 2 %
    # of them observed
    res = 0.5
    t = np.arange(0.0, 1000.0, res / 2)
    offsets = np.arange(-5.0, 5.0, res / 2)
    pts = (t[:, None, None] * np.array([1.0, 1.0]) / np.sqrt(2)) + offsets[
        None, :, None
    ] * np.array([-1.0, 1.0]) / np.sqrt(2)
    cells = np.unique(np.floor(pts.reshape(-1, 2) / res).astype(np.int64), axis=0)
    ix, iy = cells[:, 0], cells[:, 1]
    extent = GridWindow(
        int(ix.min()),
        int(iy.min()),
        int(ix.max() - ix.min() + 1),
        int(iy.max() - iy.min() + 1),
        res,
    )
    sparse = SparseGlobalMap(
        extent, ix, iy, np.zeros(ix.size, np.uint8), np.zeros(ix.size, np.int32), 4, margin_m=20.0
    )
    box_cells = extent.nx * extent.ny
    assert len(sparse) < 0.05 * box_cells
    assert sparse.nbytes <= 13 * len(sparse) + 8 * extent.ny
    assert sparse.nbytes < 0.1 * 5 * box_cells  # the dense map holds 5 bytes per box cell
    w = sparse.window_covering(400.0, 400.0, 402.0, 402.0)
    assert w.window.nx == w.window.ny == 2 + 2 * 40 + 5
    assert int(np.count_nonzero(w.classes != VOID_ID)) > 0


def test_bad_input_raises_clear_errors():
    w = GridWindow(0, 0, 10, 10, 0.1)
    one = np.zeros(1, np.int64)
    with pytest.raises(ValueError, match="extent"):
        SparseGlobalMap("box", one, one, np.zeros(1, np.uint8), np.zeros(1, np.int32), 4)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="outside the extent"):
        SparseGlobalMap(w, one + 10, one, np.zeros(1, np.uint8), np.zeros(1, np.int32), 4)
    with pytest.raises(ValueError, match="more than once"):
        two = np.zeros(2, np.int64)
        SparseGlobalMap(w, two, two, np.zeros(2, np.uint8), np.zeros(2, np.int32), 4)
    with pytest.raises(ValueError, match="class ids"):
        SparseGlobalMap(w, one, one, np.full(1, 7, np.uint8), np.zeros(1, np.int32), 4)
    with pytest.raises(ValueError, match="instances"):
        SparseGlobalMap(w, one, one, np.zeros(1, np.uint8), np.full(1, -2, np.int32), 4)
    with pytest.raises(ValueError, match="iy: expected shape"):
        SparseGlobalMap(w, one, np.zeros(2, np.int64), np.zeros(1, np.uint8), one, 4)
    with pytest.raises(ValueError, match="margin_m"):
        SparseGlobalMap(w, one, one, np.zeros(1, np.uint8), np.zeros(1, np.int32), 4, margin_m=-1)
    sparse = SparseGlobalMap(w, one, one, np.zeros(1, np.uint8), np.zeros(1, np.int32), 4)
    with pytest.raises(ValueError, match="bounds"):
        sparse.window_covering(float("nan"), 0.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="bounds"):
        sparse.window_covering(2.0, 0.0, 1.0, 1.0)
    huge = GridWindow(0, 0, 1 << 20, 1 << 20, 0.1)
    corners = np.array([0, (1 << 20) - 1], np.int64)
    spread = SparseGlobalMap(
        huge, corners, corners, np.zeros(2, np.uint8), np.zeros(2, np.int32), 4
    )
    with pytest.raises(ValueError, match="spread over"):
        spread.window_covering(0.0, 0.0, 104_857.0, 104_857.0)
    with pytest.raises(ValueError, match="SparseGlobalMap or TileStoreGlobalMap"):
        ParticleFilter("map")  # type: ignore[arg-type]


def test_unsorted_cells_are_sorted_and_void_cells_dropped():
    w = GridWindow(-5, -5, 10, 10, 0.1)
    ix = np.array([3, -5, 0, 2], np.int64)
    iy = np.array([-1, 4, -1, 0], np.int64)
    classes = np.array([1, 2, VOID_ID, 0], np.uint8)
    inst = np.array([0, 5, 9, 0], np.int32)
    sparse = SparseGlobalMap(w, ix, iy, classes, inst, 4)
    assert len(sparse) == 3
    np.testing.assert_allclose(
        sparse.informative_cells(), [[0.35, -0.05], [0.25, 0.05], [-0.45, 0.45]]
    )
    full = sparse.window_covering(-1.0, -1.0, 1.0, 1.0)
    assert full.window == w
    assert full.classes[9, 0] == 2 and full.instances[9, 0] == 5
    assert full.classes[4, 5] == VOID_ID and full.instances[4, 5] == 0


def test_overview_pools_the_highest_class_and_reads_only_near_the_path():
    from uplam.localization.plots import map_overview

    dense = random_map(3, nx=64, ny=40, ix0=-20, iy0=8)
    sparse = SparseGlobalMap.from_global_map(dense)
    region = GridWindow(-24, 4, 72, 48, 0.1)  # beyond the map on every side
    near = np.array([[0.0, 2.0]])
    for gm in (dense, sparse):
        np.testing.assert_array_equal(gm.classes_in(region)[4:44, 4:68], dense.classes)
        full, stride = map_overview(gm, region, near, max_side=100, near_m=100.0)
        assert stride == 1
        np.testing.assert_array_equal(full, gm.classes_in(region))
        pooled, stride = map_overview(gm, region, near, max_side=18, near_m=100.0, chunk_cells=8)
        assert stride == 4 and pooled.shape == (12, 18)
        blocks = full.reshape(12, 4, 18, 4).swapaxes(1, 2).reshape(12, 18, 16)
        rank = np.where(blocks == VOID_ID, -1, blocks.astype(int)).max(axis=2)
        np.testing.assert_array_equal(pooled, np.where(rank < 0, VOID_ID, rank))
    # only chunks near the points are read: far ones stay void
    far, _ = map_overview(sparse, region, np.array([[-2.3, 0.5]]), near_m=0.1, chunk_cells=8)
    assert np.count_nonzero(far != VOID_ID) <= 3 * 3 * 64
    assert np.count_nonzero(far != VOID_ID) > 0
    with pytest.raises(ValueError, match="resolution"):
        sparse.classes_in(GridWindow(0, 0, 2, 2, 0.2))


def test_overview_keeps_thing_classes_visible_in_any_class_order():
    from uplam.classes import PAPER_TAXONOMY, ClassTaxonomy
    from uplam.localization.plots import map_overview

    dense = random_map(5, nx=64, ny=40, ix0=-20, iy0=8)
    region = GridWindow(-24, 4, 72, 48, 0.1)
    near = np.array([[0.0, 2.0]])
    full, _ = map_overview(dense, region, near, max_side=100, near_m=100.0)
    blocks = full.reshape(12, 4, 18, 4).swapaxes(1, 2).reshape(12, 18, 16)
    # the paper's taxonomy (things sign 2, light 3 above the stuff): the old rule, highest id
    old = np.where(blocks == VOID_ID, -1, blocks.astype(int)).max(axis=2)
    old = np.where(old < 0, VOID_ID, old)
    paper, _ = map_overview(dense, region, near, max_side=18, near_m=100.0, taxonomy=PAPER_TAXONOMY)
    np.testing.assert_array_equal(paper, old)
    # things first (0 and 2 here), then stuff (1, 3), each by id: a landmark wins its block
    tax = ClassTaxonomy.from_specs([(f"c{i}", (i, i, i), i in (0, 2)) for i in range(4)])
    rank = np.select([blocks == 2, blocks == 0, blocks == 3, blocks == 1], [4, 3, 2, 1], 0)
    best = rank.max(axis=2)
    want = np.choose(best, [VOID_ID, 1, 3, 0, 2]).astype(np.uint8)
    got, _ = map_overview(dense, region, near, max_side=18, near_m=100.0, taxonomy=tax)
    np.testing.assert_array_equal(got, want)
    assert np.any((want == 0) & (old == 3))  # a thing the highest-id rule hid


def test_trajectory_figure_survives_a_run_lost_far_away(tmp_path):
    from uplam.classes import PAPER_TAXONOMY
    from uplam.localization import FilterStats, LocalizationRun
    from uplam.localization.plots import plot_trajectories_on_map

    dense = straight_road_map(length_m=80.0)
    n = 20
    truth = np.column_stack([np.linspace(5, 60, n), np.zeros(n), np.zeros(n)])
    lost = truth.copy()
    lost[-5:, 0] = 1e9  # diverged: far beyond the map
    runs = [
        LocalizationRun(
            seed=s,
            estimates=est,
            covariances=np.zeros((n, 3, 3)),
            timestamps=np.arange(n) * 0.1,
            ground_truth=truth,
            step_ms=np.ones(n),
            particle_counts=np.full(n, 10),
            statuses=["ok"] * n,
            stats=FilterStats(),
        )
        for s, est in ((0, truth + 0.1), (1, lost))
    ]
    for gm in (dense, SparseGlobalMap.from_global_map(dense)):
        out = tmp_path / f"{type(gm).__name__}.png"
        plot_trajectories_on_map(runs, gm, PAPER_TAXONOMY, out, title="road")
        assert out.read_bytes()[:4] == b"\x89PNG"


def test_audit_edge_cases_are_refused_before_allocating():
    one = np.zeros(1, np.int64)
    args = (one, one, np.ones(1, np.uint8), np.zeros(1, np.int32), 4)
    # exactly 2^32 - 1 cells: the scorer refuses it, so the window is never cropped
    edge = SparseGlobalMap(GridWindow(0, 0, 65535, 65537, 0.1), *args, margin_m=0)

    def no_crop(*key):
        raise AssertionError(f"cropped {key}")

    edge._crop = no_crop  # type: ignore[method-assign]
    with pytest.raises(ValueError, match="spread over"):
        edge.window_covering(0.0, 0.0, 1e6, 1e6)
    w = GridWindow(0, 0, 10, 10, 0.1)
    for margin in (True, 1e308, float("inf"), "x"):
        with pytest.raises(ValueError, match="margin_m"):
            SparseGlobalMap(w, *args, margin_m=margin)  # type: ignore[arg-type]
    sparse = SparseGlobalMap(w, *args)
    with pytest.raises(ValueError, match="bounds"):
        sparse.window_covering("a", 0.0, 1.0, 1.0)  # type: ignore[arg-type]


def test_a_local_cell_the_scorer_skips_does_not_grow_the_window():
    dense = straight_road_map(length_m=60.0)
    sparse = SparseGlobalMap.from_global_map(dense, margin_m=1.0)
    local = observe_local_map(dense, (20.0, 0.0, 0.0), rng=0)
    far = LocalMap(
        np.vstack([local.xy, [[3e5, 0.0]]]),  # 3e6 cells out: beyond the scorer's 2^21
        np.append(local.classes, 0).astype(np.uint8),
        np.append(local.uncertainty, 0.1).astype(np.float32),
        np.append(local.instances, 0).astype(np.int32),
        local.resolution,
    )
    pf = ParticleFilter(sparse, rng=0)
    pf.initialize_gaussian((20.0, 0.0, 0.0))
    window = pf._scoring_map(far)
    assert window.window.nx * window.window.ny < 2_000_000
    dense_pf = ParticleFilter(dense, rng=0)
    dense_pf.initialize_gaussian((20.0, 0.0, 0.0))
    pf.update(far)
    dense_pf.update(far)
    np.testing.assert_array_equal(pf.log_weights, dense_pf.log_weights)


def test_reach_and_class_census():
    local = LocalMap(
        np.array([[3.0, 4.0], [-1.0, 0.5], [0.0, -2.0]]),
        np.zeros(3, np.uint8),
        np.full(3, 0.2, np.float32),
        np.zeros(3, np.int32),
        0.1,
    )
    assert local.reach_m() == 5.0
    assert LocalMap.empty(0.1).reach_m() == 0.0
    # the census of a raster larger than one slice (2^22 cells): classes on both sides
    classes = np.full((2100, 2100), VOID_ID, np.uint8)
    classes[0, 0], classes[-1, -1] = 3, 1
    gm = GlobalMap(GridWindow(0, 0, 2100, 2100, 0.1), classes, np.zeros((2100, 2100), np.int32), 4)
    assert gm.classes_present().tolist() == [1, 3]
    assert gm.classes_present() is gm.classes_present()  # computed once


def test_a_dense_map_too_large_to_score_is_refused_before_allocating():
    huge = GridWindow(0, 0, 65536, 65536, 0.1)  # 2^32 cells
    with pytest.raises(ValueError, match="use a SparseGlobalMap"):
        GlobalMap(huge, np.zeros((1, 1), np.uint8), np.zeros((1, 1), np.int32), 4)
