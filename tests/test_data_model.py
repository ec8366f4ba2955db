"""The shared data model: taxonomy, calibration, perception images, frames, landmarks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from uplam.classes import PAPER_TAXONOMY, VOID_ID, ClassTaxonomy
from uplam.data import (
    Calibration,
    CameraCalibration,
    Frame,
    GroundTruthMap,
    LandmarkTable,
    PerceptionImage,
    inverse_softplus,
    softplus,
)
from uplam.geometry import GridWindow


def camera(name: str = "front", w: int = 8, h: int = 6) -> CameraCalibration:
    K = np.array([[10.0, 0, w / 2], [0, 10.0, h / 2], [0, 0, 1]])
    # camera z forward = lidar x; camera x right = -lidar y; camera y down = -lidar z
    T = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=float)
    return CameraCalibration(name, K, w, h, T)


def test_paper_taxonomy():
    assert PAPER_TAXONOMY.names == ("drivable", "marking", "sign", "light")
    assert PAPER_TAXONOMY.num_classes == 4
    assert PAPER_TAXONOMY.thing_ids == (2, 3)
    labels = np.array([[0, 1], [2, VOID_ID]], dtype=np.uint8)
    rgb = PAPER_TAXONOMY.colorize(labels)
    assert rgb.shape == (2, 2, 3) and tuple(rgb[1, 1]) == (0, 0, 0)
    assert tuple(rgb[0, 0]) == PAPER_TAXONOMY.classes[0].color


def test_custom_taxonomy_validation():
    t = ClassTaxonomy.from_specs([("road", (1, 2, 3), False), ("pole", (4, 5, 6), True)])
    assert t.id_of("pole") == 1
    with pytest.raises(ValueError, match="unique"):
        ClassTaxonomy.from_specs([("a", (0, 0, 0), False), ("a", (0, 0, 0), False)])
    with pytest.raises(KeyError):
        t.id_of("sky")


def test_taxonomy_records_round_trip():
    records = PAPER_TAXONOMY.to_records(with_ids=True)
    assert records[2] == {"id": 2, "name": "sign", "color": [30, 90, 255], "is_thing": True}
    assert ClassTaxonomy.from_records(records) == PAPER_TAXONOMY
    assert "id" not in PAPER_TAXONOMY.to_records()[0]
    assert ClassTaxonomy.from_records(PAPER_TAXONOMY.to_records()) == PAPER_TAXONOMY


def test_projection_of_point_ahead():
    cam = camera()
    uv, depth = cam.project(np.array([[5.0, 0.0, 0.0], [-5.0, 0.0, 0.0]], dtype=np.float32))
    np.testing.assert_allclose(uv[0], [4.0, 3.0])
    assert depth[0] == pytest.approx(5.0) and np.all(np.isnan(uv[1]))


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(0, 300),
    columns=st.sampled_from([3, 4]),
    dtype=st.sampled_from([np.float32, np.float64, np.int16]),
)
def test_projection_matches_the_matrix_product_reference(seed, n, columns, dtype):
    rng = np.random.default_rng(seed)
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    if np.linalg.det(rot) < 0:
        rot[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot, rng.normal(0, 2, 3)
    K = np.array([[rng.uniform(100, 900), 0, 320], [0, rng.uniform(100, 900), 96], [0, 0, 1.0]])
    cam = CameraCalibration("c", K, 640, 192, T)
    pts = rng.normal(0, 20, (n, columns)).astype(dtype)
    uv, depth = cam.project(pts[:, ::-1][:, ::-1])  # a strided view, copied on the way
    # plain NumPy: K (R p + t), then the perspective division
    pix = (pts[:, :3].astype(np.float64) @ rot.T + T[:3, 3]) @ K.T
    ahead = pix[:, 2] > 0.1  # near 0 the depth's rounding would dominate uv
    np.testing.assert_allclose(depth, pix[:, 2], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(uv[ahead], pix[ahead, :2] / pix[ahead, 2:], rtol=1e-9, atol=1e-9)
    assert np.all(np.isnan(uv[depth <= 0]))
    assert uv.shape == (n, 2) and depth.shape == (n,) and uv.dtype == depth.dtype == np.float64


def test_projection_kernel_checks_its_arguments():
    from uplam import _core

    K = np.eye(3)
    with pytest.raises(_core.ShapeError, match="points"):
        _core.project_points(np.zeros((4, 2), np.float32), np.eye(4), K)
    with pytest.raises(_core.ShapeError, match="points: expected a C-contiguous"):
        _core.project_points(np.zeros((4, 6), np.float32)[:, ::2], np.eye(4), K)
    with pytest.raises(_core.ShapeError, match="intrinsics"):
        _core.project_points(np.zeros((4, 3)), np.eye(4), np.eye(2))
    with pytest.raises(ValueError, match="T_cam_lidar: the 3x3 block is not a rotation"):
        _core.project_points(np.zeros((4, 3)), np.diag([2.0, 1, 1, 1]), K)


def test_calibration_round_trip_and_validation():
    cal = Calibration({"front": camera()}, np.eye(4))
    back = Calibration.from_dict(cal.to_dict())
    np.testing.assert_array_equal(back.cameras["front"].intrinsics, cal.cameras["front"].intrinsics)
    with pytest.raises(ValueError, match="T_vehicle_lidar"):
        Calibration({}, np.ones((4, 4)))
    with pytest.raises(ValueError, match="intrinsics"):
        CameraCalibration("c", np.zeros((3, 2)), 4, 4, np.eye(4))


@settings(max_examples=50, deadline=None)
@given(arrays(np.float32, (3, 4, 4), elements=st.floats(-30, 30, width=32)))
def test_perception_from_logits(logits):
    per = PerceptionImage.from_logits(logits)
    expected_alpha = np.logaddexp(0, logits.astype(np.float64)) + 1
    np.testing.assert_allclose(per.alpha, expected_alpha, rtol=1e-6)
    S = expected_alpha.sum(axis=2)
    np.testing.assert_allclose(per.uncertainty, 4 / S, rtol=1e-6)
    assert np.all((per.uncertainty > 0) & (per.uncertainty <= 1))
    np.testing.assert_allclose(per.probabilities.sum(axis=2), 1, rtol=1e-5)
    q = np.exp(logits - logits.max(axis=2, keepdims=True))
    np.testing.assert_allclose(
        per.softmax_probabilities(), q / q.sum(axis=2, keepdims=True), atol=1e-6
    )
    assert per.perception_vectors().shape == (3, 4, 6)


@settings(max_examples=30, deadline=None)
@given(
    arrays(
        np.float32, (5, 6, 3), elements=st.floats(width=32, allow_nan=False, allow_infinity=False)
    ),
    st.integers(0, 2**32 - 1),
)
def test_alpha_of_logits_is_computed_when_read_and_equals_the_eager_one(logits, seed):
    """from_logits keeps the logits; alpha (whole image or some pixels) is softplus(o) + 1
    in float64 as float32, bit for bit, before and after the image's alpha was computed."""
    per = PerceptionImage.from_logits(logits)
    assert per._alpha is None
    assert (per.height, per.width, per.num_classes) == (5, 6, 3)
    rng = np.random.default_rng(seed)
    rows, cols = rng.integers(0, 5, 40), rng.integers(0, 6, 40)
    eager = (np.logaddexp(0, logits.astype(np.float64)) + 1.0).astype(np.float32)
    np.testing.assert_array_equal(per.alpha_at(rows, cols), eager[rows, cols])
    assert per._alpha is None
    np.testing.assert_array_equal(per.alpha, eager)
    assert not per.alpha.flags.writeable and per.alpha is per.alpha
    np.testing.assert_array_equal(per.alpha_at(rows, cols), eager[rows, cols])
    stored = PerceptionImage(
        alpha=eager, instance=np.zeros((5, 6), np.int32), valid=np.ones((5, 6), bool), logits=logits
    )
    np.testing.assert_array_equal(stored.alpha_at(rows, cols), eager[rows, cols])


def test_logits_image_is_independent_of_the_callers_buffer_and_a_dataclass():
    logits = np.zeros((2, 3, 2), np.float32)
    per = PerceptionImage.from_logits(logits)
    logits[:] = np.nan  # the caller reuses its buffer before alpha is read
    np.testing.assert_array_equal(per.alpha, np.full((2, 3, 2), np.float32(1.0 + np.log(2.0))))
    assert [f.name for f in dataclasses.fields(per)] == ["alpha", "instance", "valid", "logits"]
    ids = np.ones((2, 3), np.int32)
    moved = dataclasses.replace(per, instance=ids)
    np.testing.assert_array_equal(moved.instance, ids)
    np.testing.assert_array_equal(moved.alpha, per.alpha)
    with pytest.raises(dataclasses.FrozenInstanceError):
        per.valid = per.valid  # type: ignore[misc]


@pytest.mark.parametrize(
    ("logits", "kwargs", "match"),
    [
        (np.array([[["a", "b"]]]), {}, "logits: expected numbers"),
        (np.zeros((2, 2), np.float32), {}, r"logits: expected shape \(H, W, K\)"),
        (np.full((1, 1, 2), 1e300), {}, "logits: finite values beyond the float32 range"),
        (
            np.zeros((2, 3, 3), np.float32),
            {"void_channel": True, "valid": np.ones((1, 3), bool)},
            r"valid: expected shape \(2, 3\)",
        ),
        (np.zeros((2, 3, 3), np.float32), {"valid": np.full((2, 3), 2)}, "valid: expected bool"),
        (np.zeros((2, 3, 3), np.float32), {"valid": np.full((2, 3), np.nan)}, "valid: expected"),
    ],
)
def test_from_logits_names_what_is_wrong(logits, kwargs, match):
    with pytest.raises(ValueError, match=match):
        PerceptionImage.from_logits(logits, **kwargs)


def test_softmax_log_odds_are_exact_where_float_softmax_saturates():
    from uplam.data.perception_image import softmax_log_odds

    rng = np.random.default_rng(3)
    logits = rng.normal(0, 3, size=(50, 4))
    q = np.exp(logits - logits.max(axis=1, keepdims=True))
    q = q / q.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(softmax_log_odds(logits), np.log(q / (1 - q)), rtol=1e-9)
    # q rounds to 1 (and to 0) here, yet log(q / (1 - q)) = o_k - logsumexp_{j != k} o_j
    big = softmax_log_odds(np.array([800.0, 0.0, 0.0, -5.0]))
    expected_top = 800.0 - np.log(2.0 + np.exp(-5.0))
    np.testing.assert_allclose(big, [expected_top, -800.0, -800.0, -805.0], rtol=1e-12)
    per = PerceptionImage.from_logits(np.array([[[30.0, 0.0, 0.0, 0.0]]], np.float32))
    assert per.softmax_log_odds()[0, 0, 0] == pytest.approx(30.0 - np.log(3.0), rel=1e-9)
    assert np.all(np.isposinf(softmax_log_odds(np.zeros((3, 1)))))  # one class: q = 1


def test_softmax_recovered_from_evidence_alone():
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 3, size=(5, 5, 4)).astype(np.float32)
    from_logits = PerceptionImage.from_logits(logits)
    from_alpha = PerceptionImage.from_evidence(from_logits.alpha)
    np.testing.assert_allclose(
        from_alpha.softmax_probabilities(), from_logits.softmax_probabilities(), atol=1e-4
    )
    np.testing.assert_allclose(
        inverse_softplus(softplus(np.array([-5.0, 0.0, 40.0]))), [-5, 0, 40], atol=1e-9
    )


def test_void_channel_marks_invalid_pixels():
    logits = np.zeros((1, 2, 5), np.float32)
    logits[0, 0, 4] = 9.0  # void wins
    logits[0, 1, 1] = 9.0  # marking wins
    per = PerceptionImage.from_logits(logits, void_channel=True)
    assert per.num_classes == 4
    np.testing.assert_array_equal(per.valid, [[False, True]])
    np.testing.assert_array_equal(per.class_map(), [[VOID_ID, 1]])


def test_perception_validation():
    with pytest.raises(ValueError, match="alpha"):
        PerceptionImage.from_evidence(np.full((2, 2, 4), 0.5))
    with pytest.raises(ValueError, match="instance"):
        PerceptionImage.from_evidence(np.ones((2, 2, 4)), instance=np.zeros((3, 2)))
    # a non-finite pixel is invalid (its points are void) and counted, not a frame error
    logits = np.zeros((1, 2, 4), np.float32)
    logits[0, 0, 2] = np.nan
    per = PerceptionImage.from_logits(logits)
    np.testing.assert_array_equal(per.valid, [[False, True]])
    assert per.non_finite_pixels == 1


def test_frame_validation():
    cal = Calibration({"front": camera()})
    f = Frame(
        0, 0.1, np.zeros((5, 4), np.float64), cal, images={"front": np.zeros((6, 8, 3), np.uint8)}
    )
    assert f.points.dtype == np.float32 and f.num_points == 5
    with pytest.raises(ValueError, match="points"):
        Frame(0, 0.0, np.zeros((5, 2)), cal)
    with pytest.raises(ValueError, match="images"):
        Frame(0, 0.0, np.zeros((5, 3)), cal, images={"front": np.zeros((5, 8, 3), np.uint8)})
    with pytest.raises(ValueError, match="no camera"):
        Frame(0, 0.0, np.zeros((5, 3)), cal, images={"rear": np.zeros((6, 8, 3), np.uint8)})
    with pytest.raises(ValueError, match="pose_world_vehicle"):
        Frame(0, 0.0, np.zeros((5, 3)), cal, pose_world_vehicle=np.eye(3))
    per = PerceptionImage.from_evidence(np.ones((6, 8, 4)))
    assert Frame(0, 0.0, np.zeros((0, 3)), cal, perception={"front": per}).num_points == 0


def test_landmark_table_and_ground_truth():
    t = LandmarkTable([3, 7], [2, 3], [[0, 0, 2], [1, 1, 4]], [5, 9])
    assert len(t) == 2 and len(t.of_class(3)) == 1 and len(LandmarkTable.empty()) == 0
    with pytest.raises(ValueError, match="unique"):
        LandmarkTable([1, 1], [2, 2], np.zeros((2, 3)), [1, 1])
    win = GridWindow(-2, -3, 4, 5, 0.1)
    gt = GroundTruthMap(
        win, np.full((5, 4), VOID_ID, np.uint8), np.zeros((5, 4), np.int32), landmarks=t
    )
    assert gt.known.all()
    with pytest.raises(ValueError, match=r"classes: expected shape \(5, 4\)"):
        GroundTruthMap(win, np.zeros((4, 5), np.uint8), np.zeros((5, 4), np.int32))


def test_grid_window_layout():
    win = GridWindow.covering((-0.25, 0.0), (0.35, 0.45), 0.1)
    assert (win.ix0, win.iy0, win.nx, win.ny) == (-3, 0, 7, 5)
    rows, cols, inside = win.rows_cols(np.array([[-0.25, 0.0], [0.35, 0.45], [5.0, 5.0]]))
    np.testing.assert_array_equal(rows[:2], [0, 4])
    np.testing.assert_array_equal(cols[:2], [0, 6])
    np.testing.assert_array_equal(inside, [True, True, False])
    xs, ys = win.cell_centers()
    assert xs[0] == pytest.approx(-0.25) and ys[-1] == pytest.approx(0.45)


def test_lossy_casts_are_refused_naming_the_argument():
    from uplam._validation import as_array

    assert as_array(np.array([1.0, 2.0]), "ids", (None,), np.int32).dtype == np.int32
    with pytest.raises(ValueError, match=r"classes: values 0\.\.300 do not fit uint8"):
        as_array(np.array([0, 300]), "classes", (None,), np.uint8)
    with pytest.raises(ValueError, match="instances: expected integer values"):
        as_array(np.array([2.9, 1.0]), "instances", (None,), np.int32)
    with pytest.raises(ValueError, match="instances: expected integer values"):
        as_array(np.array([np.nan]), "instances", (None,), np.int32)
    with pytest.raises(ValueError, match="valid: expected booleans"):
        as_array(np.array([0, 2]), "valid", (None,), np.bool_)
    with pytest.raises(ValueError, match="points: finite values beyond the float32 range"):
        as_array(np.array([1e39]), "points", (None,), np.float32)
    assert np.isnan(as_array(np.array([np.nan]), "points", (None,), np.float32)[0])
