"""LiDAR-camera association (SPEC 2): parity with a per-point reference, counters, errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapping_helpers import camera, random_perception, random_points, reference_associate
from uplam.data import Calibration, PerceptionImage
from uplam.mapping import associate


def rig(rng, cams=(("front", 0.0), ("left", 1.2), ("back", 3.0))):
    calib = Calibration({n: camera(n, yaw) for n, yaw in cams})
    per = {n: random_perception(rng, calib.cameras[n]) for n, _ in cams}
    return calib, per


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_parity_with_reference(seed):
    rng = np.random.default_rng(seed)
    calib, per = rig(rng)
    pts = random_points(rng, 600)
    aug = associate(pts, per, calib, max_range_m=35.0)
    kept, values, counts = reference_associate(pts, per, calib, 35.0)
    assert aug.counts.to_dict() == counts
    assert min(counts.values()) > 0  # every drop reason occurs
    assert len(set(aug.camera.tolist())) == 3
    np.testing.assert_array_equal(aug.source_index, kept)
    np.testing.assert_array_equal(aug.points, pts[kept, :3])
    alpha = np.array([v[0] for v in values])
    np.testing.assert_allclose(aug.alpha, alpha, rtol=1e-5)
    np.testing.assert_allclose(aug.uncertainty, [v[1] for v in values], rtol=1e-5)
    np.testing.assert_array_equal(aug.instance, [v[2] for v in values])
    np.testing.assert_allclose(aug.log_odds, np.array([v[3] for v in values]), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(aug.camera, [v[4] for v in values])
    vec = aug.as_array()
    assert vec.shape == (len(kept), 3 + 4 + 2)
    np.testing.assert_allclose(vec[:, 7], aug.uncertainty)


@pytest.mark.parametrize("seed", [0, 1])
def test_logits_images_associate_without_converting_the_image(seed):
    """Images made from logits give the same augmented points as images holding alpha, and
    association computes alpha at the projected pixels only."""
    rng = np.random.default_rng(seed)
    calib, per = rig(rng)
    lazy = {
        n: PerceptionImage.from_logits(p.logits, p.instance, valid=p.valid) for n, p in per.items()
    }
    eager = {
        n: PerceptionImage(alpha=p.alpha, instance=p.instance, valid=p.valid, logits=p.logits)
        for n, p in per.items()
    }
    pts = random_points(rng, 600)
    a = associate(pts, lazy, calib, max_range_m=35.0)
    b = associate(pts, eager, calib, max_range_m=35.0)
    assert all(p._alpha is None for p in lazy.values())
    for f in dataclasses.fields(a):
        if isinstance(getattr(a, f.name), np.ndarray):
            np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name))
    assert a.counts == b.counts


def test_lowest_uncertainty_wins_and_void_never_competes():
    calib = Calibration({"a": camera("a"), "b": camera("b")})
    cam = calib.cameras["a"]
    shape = (cam.height, cam.width, 4)
    confident = PerceptionImage.from_evidence(np.full(shape, 9.0, np.float32))
    unsure = PerceptionImage.from_evidence(np.full(shape, 1.5, np.float32))
    pts = np.array([[10.0, 0.0, 0.0]], np.float32)
    assert associate(pts, {"a": unsure, "b": confident}, calib).camera.tolist() == [1]
    assert associate(pts, {"a": confident, "b": unsure}, calib).camera.tolist() == [0]
    # equal u: the first camera of the calibration wins, whatever the dict order
    assert associate(pts, {"b": unsure, "a": unsure}, calib).camera.tolist() == [0]
    void = PerceptionImage.from_evidence(
        np.full(shape, 9.0, np.float32), valid=np.zeros(shape[:2], bool)
    )
    aug = associate(pts, {"a": void, "b": unsure}, calib)
    assert aug.camera.tolist() == [1] and aug.uncertainty[0] == pytest.approx(4 / 6)
    aug = associate(pts, {"a": void}, calib)
    assert aug.num_points == 0 and aug.counts.void == 1


def test_each_drop_reason_is_counted():
    calib = Calibration({"front": camera("front")})
    per = {"front": PerceptionImage.from_evidence(np.full((30, 40, 4), 2.0, np.float32))}
    pts = np.array(
        [
            [10.0, 0.0, 0.0],  # kept
            [np.nan, 0.0, 0.0],  # non-finite
            [0.0, np.inf, 0.0],  # non-finite
            [50.0, 0.0, 0.0],  # beyond 40 m
            [-10.0, 0.0, 0.0],  # behind the camera
            [1.0, 30.0, 0.0],  # in front, outside the image
        ],
        np.float32,
    )
    aug = associate(pts, per, calib)
    assert aug.counts.to_dict() == dict(
        total=6,
        non_finite=2,
        out_of_range=1,
        behind_cameras=1,
        outside_images=1,
        void=0,
        associated=1,
    )
    assert aug.counts.dropped == 5
    assert associate(pts, per, calib, max_range_m=60).counts.associated == 2


def test_boundaries_of_range_and_depth():
    calib = Calibration({"front": camera("front")})
    per = {"front": PerceptionImage.from_evidence(np.full((30, 40, 4), 2.0, np.float32))}
    at_range = associate(np.array([[40.0, 0.0, 0.0]], np.float32), per, calib, max_range_m=40.0)
    assert at_range.counts.associated == 1  # range <= max_range
    on_plane = associate(np.array([[0.0, 5.0, 0.0]], np.float32), per, calib)
    assert on_plane.counts.behind_cameras == 1  # depth must be > 0


def test_empty_scan():
    rng = np.random.default_rng(0)
    calib, per = rig(rng)
    aug = associate(np.zeros((0, 3), np.float32), per, calib)
    assert aug.num_points == 0 and aug.alpha.shape == (0, 4) and aug.counts.total == 0


@pytest.mark.parametrize(
    ("points", "match"),
    [
        (np.zeros((5, 2)), "points_lidar"),
        (np.zeros(5), "points_lidar"),
        (np.array([["a", "b", "c"]]), "points_lidar"),
    ],
)
def test_bad_points_raise(points, match):
    rng = np.random.default_rng(0)
    calib, per = rig(rng)
    with pytest.raises(ValueError, match=match):
        associate(points, per, calib)


def test_bad_perception_raises():
    rng = np.random.default_rng(0)
    calib, per = rig(rng)
    with pytest.raises(ValueError, match="perception"):
        associate(np.zeros((1, 3)), {}, calib)
    with pytest.raises(ValueError, match="nope"):
        associate(np.zeros((1, 3)), {"nope": per["front"]}, calib)
    small = PerceptionImage.from_evidence(np.full((3, 3, 4), 2.0, np.float32))
    with pytest.raises(ValueError, match="image size"):
        associate(np.zeros((1, 3)), {"front": small}, calib)
    with pytest.raises(ValueError, match="max_range_m"):
        associate(np.zeros((1, 3)), per, calib, max_range_m=-1)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(0, 80), bad=st.floats(0.0, 0.9))
def test_counts_partition_the_scan(seed, n, bad):
    rng = np.random.default_rng(seed)
    calib, per = rig(rng)
    pts = random_points(rng, n, bad_fraction=bad)
    c = associate(pts, per, calib).counts
    parts = c.non_finite + c.out_of_range + c.behind_cameras + c.outside_images + c.void
    assert c.total == n and parts + c.associated == n
    assert c.non_finite == int((~np.isfinite(pts[:, :3]).all(axis=1)).sum())


def test_augmented_points_check_and_cast_their_arrays():
    from uplam.mapping import AssociationCounts, AugmentedPoints

    n = 3
    alpha = np.full((n, 4), 2.0)  # float64 is cast to float32
    aug = AugmentedPoints(
        np.zeros((n, 3)),
        alpha,
        np.full(n, 0.5),
        np.zeros(n, np.int64),
        np.full((n, 4), 0.25),
        np.zeros(n),
        np.arange(n),
        ["front"],
        AssociationCounts(total=n, associated=n),
    )
    assert aug.alpha.dtype == np.float32 and aug.instance.dtype == np.int32
    assert not aug.alpha.flags.writeable and alpha.flags.writeable
    assert aug.cameras == ("front",)
    with pytest.raises(ValueError, match="log_odds"):
        AugmentedPoints(
            np.zeros((n, 3)),
            alpha,
            np.full(n, 0.5),
            np.zeros(n, np.int32),
            np.full((n, 3), 0.25),
            np.zeros(n),
            np.arange(n),
            ("front",),
            AssociationCounts(),
        )
    with pytest.raises(ValueError, match="points"):
        AugmentedPoints(
            np.zeros((n, 2)),
            alpha,
            np.full(n, 0.5),
            np.zeros(n, np.int32),
            np.full((n, 4), 0.25),
            np.zeros(n),
            np.arange(n),
            ("front",),
            AssociationCounts(),
        )
