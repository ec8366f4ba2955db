"""uplam._core at its boundary: sizes a caller sets are bounded (an error, never an abort),
the exception classes form one hierarchy, and values the kernels would misread are refused."""

from __future__ import annotations

import os
import re
import signal
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uplam import _core
from uplam._validation import as_pose
from uplam.mapping import MapBuilder
from uplam.mapping.association import AssociationCounts, AugmentedPoints


def _scene() -> _core.SimScene:
    boxes = np.array([[5.0, 0.0, 0.5, 0.5, 0.0, 0.0, 3.0]])
    none = np.zeros(0, np.int32)
    return _core.SimScene(
        boxes, np.zeros(1, np.uint8), np.zeros(1, np.int32), np.zeros(1, np.int32),
        np.zeros((0, 5)), np.zeros(0, np.uint8), none, none,
        np.zeros((4, 4), np.uint8), (0, 0), 1.0, 7,
    )  # fmt: skip


POSE = np.eye(4)
K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 50.0], [0.0, 0.0, 1.0]])


def test_exception_classes_share_one_base():
    for cls in (_core.ShapeError, _core.InvalidParameterError):
        assert issubclass(cls, _core.UplamError) and issubclass(cls, ValueError)
    assert issubclass(_core.UplamError, ValueError)


@pytest.mark.parametrize(
    "call",
    [
        lambda s: s.lidar_scan(POSE, np.zeros(2), 2**63, 0.1, 50.0),
        lambda s: s.lidar_scan(POSE, np.zeros(1), 2**40, 0.1, 50.0),
        lambda s: s.render_camera(POSE, K, 2**20, 2**20, 10.0),
        lambda s: s.render_camera(POSE, K, 2**32, 2**32, 10.0),
    ],
)
def test_ray_counts_are_bounded(call):
    with pytest.raises(_core.InvalidParameterError, match="exceed the limit"):
        call(_scene())


def test_cast_rays_names_the_bad_argument():
    s = _scene()
    with pytest.raises(ValueError, match="t_max"):
        s.cast_rays(np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]), np.array([np.nan]))
    with pytest.raises(ValueError, match="dirs"):
        s.cast_rays(np.zeros((1, 3)), np.array([[np.inf, 0.0, 0.0]]), np.array([1.0]))


def test_dense_export_is_bounded_in_bytes():
    grid = _core.PanopticGrid(0.1, 64, 254)
    with pytest.raises(_core.InvalidParameterError, match="export limit"):
        grid.dense("evidential", 0, 0, 1 << 15, 1 << 15, True)
    probabilities, classes, *_ = grid.dense("evidential", 0, 0, 3, 2, True)
    assert probabilities is not None and probabilities.shape == (2, 3, 254)
    assert classes.shape == (2, 3)


def test_tile_size_is_bounded():
    with pytest.raises(_core.InvalidParameterError, match="tile_size"):
        _core.PanopticGrid(1.0, 4096, 1)
    _core.PanopticGrid(1.0, 1024, 1)


def test_kld_parameters_are_checked():
    with pytest.raises(_core.InvalidParameterError, match="z"):
        _core.kld_required_particles(5, 0.05, float("nan"))
    with pytest.raises(_core.InvalidParameterError, match="z"):
        _core.kld_required_particles(5, 0.05, -100.0)
    assert _core.kld_required_particles(5, 0.05, 0.0) > 0
    with pytest.raises(_core.InvalidParameterError, match="max_particles"):
        _core.kld_sample_size(np.zeros((1, 3)), np.ones(1), 0.5, 0.1, 0.05, 3.0, 1, 2**32, 1)


def test_pose_tolerance_agrees_between_python_and_core():
    pose = np.eye(4)
    pose[3, 3] = 1.0 + 1e-10  # within as_pose's tolerance: accepted by both layers
    builder = MapBuilder()
    augmented = AugmentedPoints(
        points=np.array([[1.0, 0.0, 0.0]], np.float32),
        alpha=np.full((1, 4), 2.0, np.float32),
        uncertainty=np.full(1, 0.5, np.float32),
        instance=np.zeros(1, np.int32),
        log_odds=np.zeros((1, 4), np.float32),
        camera=np.zeros(1, np.int16),
        source_index=np.zeros(1, np.int64),
        cameras=("front",),
        counts=AssociationCounts(),
    )
    report = builder.integrate_points(augmented, pose, 0.0)
    assert report.integrated == 1
    pose[3, 3] = 1.0 + 1e-6
    with pytest.raises(ValueError, match="last row"):
        builder.integrate_points(augmented, pose, 1.0)


def _reference_pose_check(pose: np.ndarray) -> str | None:
    """Plain NumPy: why ``pose`` is not a rigid transform (None when it is)."""
    if not np.all(np.isfinite(pose)):
        return "NaN or inf"
    if np.abs(pose[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        return "last row"
    rot = pose[:3, :3]
    if np.abs(rot @ rot.T - np.eye(3)).max() > 1e-5 or np.linalg.det(rot) <= 0:
        return "not a rotation matrix"
    return None


@settings(max_examples=300, deadline=None)
@given(
    yaw=st.floats(-np.pi, np.pi),
    pitch=st.floats(-np.pi, np.pi),
    translation=st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3),
    noise_exponent=st.integers(-12, -2),
    noise_seed=st.integers(0, 2**32 - 1),
    row_noise=st.sampled_from([0.0, 1e-10, 1e-9, 2e-9, 1e-6]),
    flip=st.booleans(),
)
def test_as_pose_accepts_and_rejects_as_the_numpy_reference(
    yaw, pitch, translation, noise_exponent, noise_seed, row_noise, flip
):
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    rot = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array(
        [[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]
    )
    rng = np.random.default_rng(noise_seed)
    pose = np.eye(4)
    # noise near the 1e-5 tolerance decides: both sides of it are drawn
    pose[:3, :3] = rot + rng.uniform(-1, 1, (3, 3)) * 10.0**noise_exponent
    if flip:
        pose[:3, 2] *= -1  # a reflection: det < 0
    pose[:3, 3] = translation
    pose[3, 3] += row_noise
    reason = _reference_pose_check(pose)
    if reason is None:
        out = as_pose(pose, "pose_x")
        expected = pose.copy()
        expected[3] = [0.0, 0.0, 0.0, 1.0]
        assert out.dtype == np.float64 and out.flags.c_contiguous and out.flags.writeable
        np.testing.assert_array_equal(out, expected)
        assert not np.shares_memory(out, pose)
    else:
        with pytest.raises(ValueError, match=rf"^pose_x: .*{reason}"):
            as_pose(pose, "pose_x")


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (np.eye(3), r"pose_x: expected shape \(4, 4\), got \(3, 3\)"),
        (np.eye(4, dtype=np.float32)[::-1][::-1], None),  # converted, accepted
        (np.eye(4).tolist(), None),
        (np.asfortranarray(np.eye(4)), None),
        (np.eye(8)[::2, ::2], None),  # a strided view
        ([["a"] * 4] * 4, "pose_x: expected numbers"),
        (np.full((4, 4), np.nan), "pose_x: pose contains NaN or inf"),
    ],
)
def test_as_pose_converts_array_likes_and_names_the_argument(value, message):
    if message is None:
        np.testing.assert_array_equal(as_pose(value, "pose_x"), np.eye(4))
    else:
        with pytest.raises(ValueError, match=message):
            as_pose(value, "pose_x")


def test_augmented_points_know_whether_they_hold_instances():
    def points(instance):
        m = len(instance)
        return AugmentedPoints(
            points=np.zeros((m, 3), np.float32),
            alpha=np.full((m, 4), 2.0, np.float32),
            uncertainty=np.full(m, 0.5, np.float32),
            instance=np.asarray(instance, np.int32),
            log_odds=np.zeros((m, 4), np.float32),
            camera=np.zeros(m, np.int16),
            source_index=np.arange(m, dtype=np.int64),
            cameras=("front",),
            counts=AssociationCounts(),
        )

    assert not points([]).has_instances
    assert not points([0, 0, -3]).has_instances
    assert points([0, 7, 0]).has_instances


def test_dtype_errors_use_numpy_names():
    with pytest.raises(_core.ShapeError, match="expected dtype float64"):
        _core.cell_indices(np.zeros((2, 2), np.float32), 0.1)


def _score(**changes):
    labels = np.zeros((20, 30), np.uint8)
    instances = np.zeros((20, 30), np.int32)
    args = dict(
        particles=np.array([[0.5, 0.5, 0.0]]),
        global_labels=_core.pack_global_labels(labels, instances, 2),
        global_instances=instances,
        flagged=True,
        window=(0, 0, 0.1),
        local_xy=np.array([[0.05, 0.05], [1.0, 1.0]]),
        local_classes=np.zeros(2, np.uint8),
        local_uncertainty=np.zeros(2, np.float32),
        local_instances=np.zeros(2, np.int32),
        num_classes=2,
        metric="miou",
        regularizer=10.0,
        use_uncertainty=True,
        uncertainty_eps=1e-3,
        use_instances=True,
    )
    args.update(changes)
    return _core.score_particles(**args)


def test_scoring_refuses_negative_uncertainty_and_ids():
    assert _score()[0].shape == (1,)
    with pytest.raises(_core.InvalidParameterError, match="local_uncertainty"):
        _score(local_uncertainty=np.array([-5.0, 0.0], np.float32))
    with pytest.raises(_core.InvalidParameterError, match="local_instances"):
        _score(local_instances=np.array([-1, 0], np.int32))


def test_a_cell_with_nan_uncertainty_is_dropped_not_weighted():
    labels = np.zeros((4, 4), np.uint8)
    instances = np.zeros((4, 4), np.int32)
    scores = _score(
        global_labels=_core.pack_global_labels(labels, instances, 2),
        global_instances=instances,
        window=(0, 0, 0.5),
        particles=np.array([[0.5, 0.5, 0.0]]),
        local_xy=np.array([[0.25, 0.25], [0.75, 0.25]]),
        local_classes=np.array([0, 1], np.uint8),
        local_uncertainty=np.array([0.5, np.nan], np.float32),
        regularizer=None,
        use_instances=False,
    )
    _, class_score, _, compared, _ = scores
    assert compared.tolist() == [1] and class_score.tolist() == [1.0]


def _shade(**changes):
    args = dict(
        sign_material=1, sign_back_color=[0.0] * 3, light_material=2, lamp_phase=0,
        lamp_radius=0.1, lamp_heights=[0.0] * 3, lamp_colors=[[0.0] * 3] * 3, lamp_dim=0.5,
        sun=[0.0, 0.0, 1.0], ambient=0.3, diffuse=0.7, textures=[(1.0, 1.0, 0)] * 2,
        haze_distance=100.0, sky_color=[0.0] * 3, sky_gradient=(0.0, 0.0),
        exposure=[1.0] * 3, pixel_noise=0.0, noise_seed=0,
    )  # fmt: skip
    args.update(changes)
    return _core.shade_rgb(*([None] * 10), **args)


_WEIGHTS = np.ones(3)
_PARTICLES = np.zeros((3, 3))
_GRID = _core.PanopticGrid(0.1, 64, 4)
_INTEGER_ARGUMENTS = {
    "n": lambda v: _core.resample(_WEIGHTS, v, "systematic", 0),
    "seed": lambda v: _core.resample(_WEIGHTS, 3, "systematic", v),
    "min_particles": lambda v: _core.kld_sample_size(
        _PARTICLES, _WEIGHTS, 0.5, 0.1, 0.05, 2.3, v, 10, 0
    ),
    "max_particles": lambda v: _core.kld_sample_size(
        _PARTICLES, _WEIGHTS, 0.5, 0.1, 0.05, 2.3, 1, v, 0
    ),
    "k": lambda v: _core.kld_required_particles(v, 0.05, 2.3),
    "pcg64 seed": lambda v: _core.pcg64_uniform(v, 3),
    "pcg64 n": lambda v: _core.pcg64_uniform(0, v),
    "num_classes": lambda v: _score(num_classes=v),
    "window[0]": lambda v: _score(window=(v, 0, 0.1)),
    "packing num_classes": lambda v: _core.pack_global_labels(
        np.zeros((2, 2), np.uint8), np.zeros((2, 2), np.int32), v
    ),
    "tile_size": lambda v: _core.PanopticGrid(0.1, v, 4),
    "grid num_classes": lambda v: _core.PanopticGrid(0.1, 64, v),
    "ix0": lambda v: _GRID.dense("evidential", v, 0, 1, 1, False),
    "ny": lambda v: _GRID.dense("evidential", 0, 0, 1, v, False),
    "azimuth_steps": lambda v: _scene().lidar_scan(POSE, np.zeros(1), v, 0.1, 50.0),
    "width": lambda v: _scene().render_camera(POSE, K, v, 2, 10.0),
    "noise_factor": lambda v: _core.evidential_logits(
        None, None, None, None, v, None, 1, 0.0, 1.0, 0.0, 1.0, 1.0
    ),
    "lamp_phase": lambda v: _shade(lamp_phase=v),
    "noise_seed": lambda v: _shade(noise_seed=v),
}


@pytest.mark.parametrize("label", sorted(_INTEGER_ARGUMENTS))
@pytest.mark.parametrize("value", [-(2**63) - 1, 2**64, True, 2.0, 2**200])
def test_integer_arguments_are_checked_by_name(label, value):
    name = label.split()[-1]
    with pytest.raises(_core.InvalidParameterError, match=rf"^{re.escape(name)}[ :].*integer"):
        _INTEGER_ARGUMENTS[label](value)


@pytest.mark.parametrize("name", ["n", "seed", "tile_size", "noise_factor", "width"])
def test_negative_counts_and_seeds_name_the_argument(name):
    with pytest.raises(_core.InvalidParameterError, match=rf"^{name}: .* got -1$"):
        _INTEGER_ARGUMENTS[name](-1)


def test_numpy_integers_are_accepted_as_integers():
    assert _core.resample(_WEIGHTS, np.int32(3), "systematic", np.uint64(7)).shape == (3,)
    assert _GRID.dense("evidential", np.int64(-5), 0, np.uint8(2), 1, False)[1].shape == (1, 2)


def _parallel_core_calls() -> None:
    """One call of each parallel kernel family: grid, label packing, scoring, geometry."""
    rng = np.random.default_rng(0)
    m = 50_000
    grid = _core.PanopticGrid(0.2, 64, 4)
    grid.integrate(
        rng.uniform(-50, 50, (m, 3)).astype(np.float32),
        np.eye(4),
        rng.uniform(1, 5, (m, 4)).astype(np.float32),
        np.zeros((m, 4), np.float32),
        None,
        1.0,
    )
    grid.dense("evidential", -250, -250, 500, 500, False)
    _core.pack_global_labels(
        rng.integers(0, 2, (600, 600)).astype(np.uint8), np.zeros((600, 600), np.int32), 2
    )
    _score(particles=rng.uniform(0, 2, (2000, 3)))
    _core.cell_indices(rng.uniform(-5, 5, (m, 2)), 0.1)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork (POSIX)")
# Python >= 3.12 warns about fork in a process with threads: forking after them is the point
@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")
def test_a_process_forked_after_parallel_calls_can_make_them():
    # rayon's global pool has no threads in a forked child: its first parallel call waited
    # forever (fork is how Python's data loaders and multiprocessing start workers on Linux)
    _parallel_core_calls()
    pid = os.fork()
    if pid == 0:  # the child: exit status 0 once every call returned, 1 if one raised
        code = 1
        try:
            _parallel_core_calls()
            code = 0
        finally:
            os._exit(code)
    deadline = time.monotonic() + 60.0
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail("the forked child's parallel calls did not return within 60 s")
        time.sleep(0.05)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0


_THREAD_PROBE = """
import hashlib, numpy as np
from uplam import _core
rng = np.random.default_rng(4)
grid = _core.PanopticGrid(0.1, 64, 4)
for t in range(3):
    m = 60_000
    grid.integrate(rng.uniform(-40, 40, (m, 3)).astype(np.float32), np.eye(4),
                   rng.uniform(1, 9, (m, 4)).astype(np.float32),
                   rng.normal(0, 3, (m, 4)).astype(np.float32), None, float(t))
digest = hashlib.sha256()
for value in grid.raw().values():
    digest.update(np.ascontiguousarray(value).tobytes())
labels = rng.integers(0, 4, (300, 300)).astype(np.uint8)
packed = _core.pack_global_labels(labels, np.zeros((300, 300), np.int32), 4)
scores = _core.score_particles(
    particles=rng.uniform(2, 28, (3000, 3)), global_labels=packed,
    global_instances=np.zeros((300, 300), np.int32), flagged=True, window=(0, 0, 0.1),
    local_xy=rng.uniform(-1, 1, (500, 2)), local_classes=rng.integers(0, 4, 500).astype(np.uint8),
    local_uncertainty=rng.uniform(0, 1, 500).astype(np.float32),
    local_instances=np.zeros(500, np.int32), num_classes=4, metric="miou", regularizer=10.0,
    use_uncertainty=True, uncertainty_eps=1e-3, use_instances=True)
for value in scores:
    digest.update(np.ascontiguousarray(value).tobytes())
print(digest.hexdigest())
"""


def test_results_do_not_depend_on_the_thread_count():
    import subprocess
    import sys

    digests = set()
    for threads in ("1", "2", "3"):
        env = {**os.environ, "RAYON_NUM_THREADS": threads}
        out = subprocess.run(
            [sys.executable, "-c", _THREAD_PROBE],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
            check=True,
        )
        digests.add(out.stdout.strip())
    assert len(digests) == 1, digests
