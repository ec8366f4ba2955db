"""The three aggregators against a float64 NumPy reference, and grid properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapping_helpers import reference_aggregate, reference_outputs
from uplam import VOID_ID, UplamConfig
from uplam.data import Calibration, Frame, PerceptionImage
from uplam.geometry import GridWindow, se3_from_se2
from uplam.mapping import AssociationCounts, AugmentedPoints, MapBuilder, PanopticMap
from uplam.mapping.panoptic_map import METHODS


def config(resolution=0.5, tile=8):
    return UplamConfig().with_overrides(
        [f"mapping.resolution_m={resolution}", f"mapping.tile_size_cells={tile}"]
    )


def augmented(rng, n, k=4, spread=6.0, instances=False):
    alpha = (1.0 + rng.gamma(1.0, 3.0, size=(n, k))).astype(np.float32)
    logits = rng.normal(0, 3, size=(n, k))
    q = np.exp(logits - logits.max(axis=1, keepdims=True))
    q = q / q.sum(axis=1, keepdims=True)
    pts = np.c_[rng.uniform(-spread, spread, (n, 2)), rng.uniform(-1, 1, n)].astype(np.float32)
    return AugmentedPoints(
        points=pts,
        alpha=alpha,
        uncertainty=(k / alpha.sum(axis=1)).astype(np.float32),
        instance=np.zeros(n, np.int32),
        log_odds=np.log(q / (1 - q)).astype(np.float32),
        camera=np.zeros(n, np.int16),
        source_index=np.arange(n, dtype=np.int64),
        cameras=("front",),
        counts=AssociationCounts(total=n, associated=n),
    )


def random_frames(rng, n_frames, n_points, equal_times=False):
    frames = []
    for f in range(n_frames):
        pose = se3_from_se2(rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi))
        t = float(rng.integers(0, 3)) if equal_times else 0.1 * f
        frames.append((augmented(rng, n_points), pose, t))
    return frames


def build(frames, cfg=None):
    b = MapBuilder(cfg or config())
    for aug, pose, t in frames:
        b.integrate_points(aug, pose, t)
    return b


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("equal_times", [False, True])
def test_all_aggregators_match_the_reference(seed, equal_times):
    rng = np.random.default_rng(seed)
    frames = random_frames(rng, 5, 300, equal_times)
    m = build(frames).map
    ref = reference_aggregate(
        [(a.points, pose, a.alpha, a.log_odds, t) for a, pose, t in frames], 0.5
    )
    assert m.num_cells == len(ref)
    for method in METHODS:
        cells = m.cells(method)
        keys = list(zip(cells.ix.tolist(), cells.iy.tolist(), strict=True))
        assert set(keys) == set(ref)
        p_ref, c_ref, u_ref = zip(*(reference_outputs(ref[k], method) for k in keys), strict=True)
        np.testing.assert_allclose(cells.probabilities, np.array(p_ref), rtol=1e-5, atol=1e-7)
        np.testing.assert_array_equal(cells.classes, c_ref)
        np.testing.assert_allclose(cells.uncertainty, u_ref, rtol=1e-5, atol=1e-7)
        np.testing.assert_array_equal(cells.counts, [ref[k]["count"] for k in keys])
    raw = m.raw_cells()
    keys = list(zip(raw.ix.tolist(), raw.iy.tolist(), strict=True))
    np.testing.assert_allclose(
        raw.mean_alpha(), [ref[k]["ev"] / ref[k]["count"] for k in keys], rtol=1e-6
    )
    np.testing.assert_allclose(raw.log_odds_sums(), [ref[k]["lo"] for k in keys], atol=1e-6)
    np.testing.assert_array_equal(raw.latest_alpha, [ref[k]["latest_alpha"] for k in keys])
    np.testing.assert_array_equal(raw.latest_timestamp, [ref[k]["latest_ts"] for k in keys])


def test_dense_layers_match_cells_and_mark_unobserved():
    rng = np.random.default_rng(3)
    m = build(random_frames(rng, 3, 200)).map
    w0 = m.window()
    w = GridWindow(w0.ix0 - 3, w0.iy0 - 2, w0.nx + 5, w0.ny + 7, 0.5)
    for method in METHODS:
        layers = m.layers(method, w)
        cells = m.cells(method)
        assert layers.classes.shape == (w.ny, w.nx) and layers.probabilities.shape == (
            w.ny,
            w.nx,
            4,
        )
        rows, cols = cells.iy - w.iy0, cells.ix - w.ix0
        np.testing.assert_array_equal(layers.classes[rows, cols], cells.classes)
        np.testing.assert_array_equal(layers.uncertainty[rows, cols], cells.uncertainty)
        np.testing.assert_array_equal(layers.probabilities[rows, cols], cells.probabilities)
        np.testing.assert_array_equal(layers.counts[rows, cols], cells.counts)
        unobserved = layers.counts == 0
        assert unobserved.sum() == w.nx * w.ny - len(cells)
        assert np.all(layers.classes[unobserved] == VOID_ID)
        assert np.all(layers.uncertainty[unobserved] == 1.0)
        assert np.all(layers.instances[unobserved] == 0)
        np.testing.assert_allclose(layers.probabilities[unobserved], 0.25)
        np.testing.assert_allclose(layers.probabilities.sum(axis=2), 1.0, rtol=1e-5)
        assert layers.uncertainty.min() >= 0 and layers.uncertainty.max() <= 1
    no_p = m.layers("latest", probabilities=False)
    assert no_p.probabilities is None and no_p.window == w0
    # the window of the observed cells: first/last rows and columns hold observations
    full = m.layers()
    assert full.observed[0].any() and full.observed[-1].any()
    assert full.observed[:, 0].any() and full.observed[:, -1].any()


def test_window_resolution_must_match():
    m = build(random_frames(np.random.default_rng(0), 1, 10)).map
    with pytest.raises(ValueError, match="resolution"):
        m.layers("evidential", GridWindow(0, 0, 2, 2, 0.1))
    with pytest.raises(ValueError, match="method"):
        m.layers("mean")


def test_empty_map():
    m = MapBuilder(config()).map
    assert m.num_cells == 0 and m.window().shape == (0, 0)
    assert m.layers().classes.shape == (0, 0) and len(m.cells()) == 0
    assert np.isnan(m.bytes_per_cell)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n_frames=st.integers(1, 6),
    parts=st.integers(2, 3),
    data=st.data(),
)
def test_merge_equals_whole(seed, n_frames, parts, data):
    rng = np.random.default_rng(seed)
    frames = random_frames(rng, n_frames, int(rng.integers(0, 120)), equal_times=True)
    labels = data.draw(st.lists(st.integers(0, parts - 1), min_size=n_frames, max_size=n_frames))
    whole = build(frames).map
    maps = [
        build([f for f, p in zip(frames, labels, strict=True) if p == i]).map for i in range(parts)
    ]
    merged = maps[-1]
    for other in maps[:-1]:
        merged = merged.merge(other)
    assert merged.raw_cells().equals(whole.raw_cells())
    for method in METHODS:
        a, b = merged.cells(method), whole.cells(method)
        np.testing.assert_array_equal(a.probabilities, b.probabilities)
        np.testing.assert_array_equal(a.uncertainty, b.uncertainty)
    # merging leaves its inputs unchanged
    assert (
        maps[0]
        .raw_cells()
        .equals(build([f for f, p in zip(frames, labels, strict=True) if p == 0]).map.raw_cells())
    )


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), every=st.integers(1, 5))
def test_nan_and_inf_points_are_dropped_and_counted(seed, every):
    rng = np.random.default_rng(seed)
    cam_calib, per, pts = _one_camera_scene(rng)
    dirty = pts.copy()
    bad_rows = np.arange(0, len(pts), every)
    dirty[bad_rows, rng.integers(0, 3, bad_rows.size)] = rng.choice(
        [np.nan, np.inf, -np.inf], bad_rows.size
    )
    clean_rows = np.setdiff1d(np.arange(len(pts)), bad_rows)
    a, b = MapBuilder(config()), MapBuilder(config())
    pose = se3_from_se2(1.0, 2.0, 0.3)
    a.integrate(Frame(0, 0.0, pts[clean_rows], cam_calib, perception=per), None, pose)
    rep = b.integrate(Frame(0, 0.0, dirty, cam_calib, perception=per), None, pose)
    assert rep.association.non_finite == bad_rows.size == b.counters.non_finite
    assert b.counters.dropped >= bad_rows.size
    assert a.map.raw_cells().equals(b.map.raw_cells())


def _one_camera_scene(rng):
    from mapping_helpers import camera, random_perception

    cal = Calibration({"front": camera("front")})
    per = {"front": random_perception(rng, cal.cameras["front"])}
    pts = np.c_[rng.uniform(1, 20, 200), rng.uniform(-8, 8, 200), rng.uniform(-2, 2, 200)]
    return cal, per, pts.astype(np.float32)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), t=st.floats(-100, 100))
def test_empty_frame_changes_nothing(seed, t):
    rng = np.random.default_rng(seed)
    cal, per, pts = _one_camera_scene(rng)
    b = MapBuilder(config())
    b.integrate(Frame(0, 0.0, pts, cal, perception=per), None, np.eye(4))
    before = b.map
    rep = b.integrate(
        Frame(1, t, np.zeros((0, 3), np.float32), cal, perception=per), None, np.eye(4)
    )
    assert rep.integrated == 0 and rep.association.total == 0
    after = b.map
    assert after.raw_cells().equals(before.raw_cells())
    np.testing.assert_array_equal(after.timestamps, before.timestamps)
    assert b.counters.frames == 2


def test_snapshot_is_not_changed_by_later_frames():
    rng = np.random.default_rng(5)
    frames = random_frames(rng, 2, 50)
    b = MapBuilder(config())
    b.integrate_points(*frames[0])
    first = b.map
    raw = first.raw_cells()
    b.integrate_points(*frames[1])
    assert first.raw_cells().equals(raw) and b.map.num_cells >= first.num_cells


def test_latest_keeps_the_newest_measurement():
    rng = np.random.default_rng(0)
    b = MapBuilder(config())
    aug = augmented(rng, 1)
    for t, scale in [(2.0, 3.0), (1.0, 5.0), (2.0, 1.0)]:
        a = AugmentedPoints(
            aug.points,
            np.maximum(aug.alpha * np.float32(scale), 1).astype(np.float32),
            aug.uncertainty,
            aug.instance,
            aug.log_odds,
            aug.camera,
            aug.source_index,
            aug.cameras,
            aug.counts,
        )
        b.integrate_points(a, np.eye(4), t)
    raw = b.map.raw_cells()
    # t = 2 twice: the more confident (larger S, scale 3) wins; t = 1 is older
    np.testing.assert_allclose(raw.latest_alpha[0], np.maximum(aug.alpha[0] * 3, 1))
    cell = b.map.cells("latest")
    s = raw.latest_alpha[0].astype(np.float64).sum()
    assert cell.uncertainty[0] == pytest.approx(4 / s, rel=1e-6)


def test_wrong_shapes_raise_value_errors_naming_the_argument():
    from uplam import _core

    g = _core.PanopticGrid(0.1, 8, 4)
    pts = np.zeros((3, 3), np.float32)
    a = np.full((3, 4), 2.0, np.float32)
    with pytest.raises(ValueError, match="points"):
        g.integrate(np.zeros((3, 2), np.float32), np.eye(4), a, a, None, 0.0)
    with pytest.raises(ValueError, match="alpha"):
        g.integrate(pts, np.eye(4), np.zeros((3, 5), np.float32), a, None, 0.0)
    with pytest.raises(ValueError, match="log_odds"):
        g.integrate(pts, np.eye(4), a, a.astype(np.float64), None, 0.0)
    with pytest.raises(ValueError, match="instances"):
        g.integrate(pts, np.eye(4), a, a, np.zeros(2, np.int32), 0.0)
    with pytest.raises(ValueError, match="pose_world_lidar"):
        g.integrate(pts, np.eye(3), a, a, None, 0.0)
    with pytest.raises(ValueError, match="pose_world_lidar"):
        g.integrate(pts, 2 * np.eye(4), a, a, None, 0.0)
    with pytest.raises(ValueError, match="timestamp"):
        g.integrate(pts, np.eye(4), a, a, None, float("nan"))
    with pytest.raises(ValueError, match="method"):
        g.sparse("mean", True)
    with pytest.raises(ValueError, match="resolution"):
        _core.PanopticGrid(0.0, 8, 4)
    with pytest.raises(ValueError, match="window"):
        g.dense("evidential", 0, 0, 1 << 20, 1 << 20, False)
    assert g.num_cells == 0
    b = MapBuilder(config())
    aug = augmented(np.random.default_rng(0), 5, k=3)
    with pytest.raises(ValueError, match="classes"):
        b.integrate_points(aug, np.eye(4), 0.0)
    with pytest.raises(ValueError, match="pose_world_lidar"):
        b.integrate_points(augmented(np.random.default_rng(0), 5), np.ones((4, 4)), 0.0)


def test_frame_without_pose_or_perception_raises():
    cal = Calibration({})
    f = Frame(3, 0.0, np.zeros((1, 3), np.float32), cal)
    b = MapBuilder()
    with pytest.raises(ValueError, match="perception"):
        b.integrate(f)
    per = {"x": PerceptionImage.from_evidence(np.full((2, 2, 4), 2.0, np.float32))}
    with pytest.raises(ValueError, match="pose"):
        b.integrate(f, per)


def test_memory_per_observed_cell_stays_within_budget():
    # a dense 64 x 64-cell block: every allocated record is used
    n = 64 * 64
    ix, iy = np.meshgrid(np.arange(64), np.arange(64))
    pts = np.c_[ix.ravel() * 0.1 + 0.05, iy.ravel() * 0.1 + 0.05, np.zeros(n)].astype(np.float32)
    aug = augmented(np.random.default_rng(0), n)
    aug = AugmentedPoints(
        pts,
        *(
            getattr(aug, f)
            for f in (
                "alpha",
                "uncertainty",
                "instance",
                "log_odds",
                "camera",
                "source_index",
                "cameras",
                "counts",
            )
        ),
    )
    b = MapBuilder()
    b.integrate_points(aug, np.eye(4), 0.0)
    m = b.map
    assert m.num_cells == n and m.num_tiles == 1
    assert 88 <= m.bytes_per_cell <= 96


def test_from_raw_cells_round_trip_and_rejects_bad_values():
    m = build(random_frames(np.random.default_rng(2), 3, 100)).map
    raw = m.raw_cells()
    back = PanopticMap.from_raw_cells(raw, m.taxonomy, m.resolution, m.tile_size)
    assert back.raw_cells().equals(raw)
    bad = {name: np.array(getattr(raw, name)) for name in raw.__dataclass_fields__}
    bad["evidence"][0, 0] = 1  # less than one measurement of alpha >= 1 can give
    with pytest.raises(ValueError, match="evidence"):
        PanopticMap.from_raw_cells(type(raw)(**bad), m.taxonomy, m.resolution, m.tile_size)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(0, 6),
    shapes=st.sampled_from(["points", "alpha", "log_odds", "instances", "pose"]),
    delta=st.integers(1, 3),
    extra_axis=st.booleans(),
)
def test_any_wrong_shape_raises_a_value_error_naming_the_argument(n, shapes, delta, extra_axis):
    from uplam import _core

    g = _core.PanopticGrid(0.1, 8, 4)
    args = {
        "points": np.zeros((n, 3), np.float32),
        "pose": np.eye(4),
        "alpha": np.full((n, 4), 2.0, np.float32),
        "log_odds": np.full((n, 4), -1.1, np.float32),
        "instances": np.zeros(n, np.int32),
    }
    good = args[shapes]
    bad_shape = list(good.shape)
    bad_shape[-1] += delta
    if extra_axis:
        bad_shape.append(1)
    args[shapes] = np.zeros(bad_shape, good.dtype)
    name = "pose_world_lidar" if shapes == "pose" else shapes
    with pytest.raises(ValueError, match=name):
        g.integrate(
            args["points"], args["pose"], args["alpha"], args["log_odds"], args["instances"], 0.0
        )
    assert g.num_cells == 0


def test_confident_measurements_keep_their_log_odds():
    # SPEC 3 adds log(q / (1 - q)) per measurement. As float32 probabilities both of these
    # would round to q = 1 and add the same capped 16.6, a tie; the exact log-odds (27.6 - ln 3
    # against 18.8 - ln 3) let the more confident measurement win, as the formula says.
    from uplam.data.perception_image import softmax_log_odds

    logits = np.array([[13.8, -13.8, -13.8, -13.8], [-13.8, 5.0, -13.8, -13.8]])
    log_odds = softmax_log_odds(logits)
    alpha = (np.logaddexp(0.0, logits) + 1.0).astype(np.float32)
    b = MapBuilder(config())
    for j in range(2):
        aug = AugmentedPoints(
            points=np.full((1, 3), 0.1, np.float32),
            alpha=alpha[j : j + 1],
            uncertainty=(4 / alpha[j : j + 1].sum(axis=1)).astype(np.float32),
            instance=np.zeros(1, np.int32),
            log_odds=log_odds[j : j + 1].astype(np.float32),
            camera=np.zeros(1, np.int16),
            source_index=np.zeros(1, np.int64),
            cameras=("front",),
            counts=AssociationCounts(total=1, associated=1),
        )
        b.integrate_points(aug, np.eye(4), 0.1 * j)
    cell = b.map.cells("log-odds-softmax")
    sums = log_odds.sum(axis=0)
    p = np.exp(sums - sums.max())
    np.testing.assert_allclose(cell.probabilities[0], p / p.sum(), rtol=1e-5, atol=1e-7)
    assert cell.classes[0] == 0 and cell.probabilities[0, 0] > 0.999


def test_log_odds_beyond_the_clamp_are_clamped_not_dropped():
    from uplam.mapping.association import pixel_log_odds
    from uplam.mapping.quantization import LOG_ODDS_MAX

    per = PerceptionImage(
        alpha=np.full((1, 2, 3), 2.0, np.float32),
        instance=np.zeros((1, 2), np.int32),
        valid=np.ones((1, 2), bool),
        logits=np.array([[[1e6, 0.0, 0.0], [800.0, 0.0, 0.0]]], np.float32),
    )
    lo = pixel_log_odds(per, np.array([0, 0]), np.array([0, 1]))
    assert lo.dtype == np.float32
    np.testing.assert_array_equal(lo[0], [LOG_ODDS_MAX, -LOG_ODDS_MAX, -LOG_ODDS_MAX])
    np.testing.assert_allclose(lo[1], [800.0 - np.log(2.0), -800.0, -800.0], rtol=1e-6)
