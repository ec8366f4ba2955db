"""The numpy logit adapter and the street fusion (no torch, no shared data)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uplam.classes import PAPER_TAXONOMY, VOID_ID
from uplam.perception.adapter import (
    ClassMapping,
    adapt_logits,
    connected_instances,
    group_probabilities,
    softmax,
)
from uplam.perception.street import fuse_street_probabilities, street_perception_image

CITYSCAPES = ClassMapping.from_names(
    PAPER_TAXONOMY, {"drivable": [0], "sign": [7], "light": [6]}, num_source_channels=20
)


def _reference_softmax_alpha(logits: np.ndarray, groups: list[list[int]], eps: float = 1e-6):
    """Plain per-pixel reference: group probabilities -> alpha = 1 - log(1 - P), void rule."""
    h, w, _ = logits.shape
    k = len(groups)
    alpha = np.ones((h, w, k))
    valid = np.zeros((h, w), bool)
    for i in range(h):
        for j in range(w):
            o = logits[i, j].astype(np.float64)
            q = np.exp(o - o.max())
            q /= q.sum()
            p = [sum(q[c] for c in g) for g in groups]
            p_void = max(0.0, 1.0 - sum(p))
            for c, pc in enumerate(p):
                pc = min(max(pc, eps), 1 - eps)
                alpha[i, j, c] = 1.0 - np.log(1.0 - pc)
            valid[i, j] = max(p) >= p_void  # ties go to the class (argmax picks the first)
    return alpha, valid


def test_softmax_mode_matches_a_plain_reference() -> None:
    rng = np.random.default_rng(3)
    logits = rng.normal(scale=4.0, size=(6, 7, 20)).astype(np.float32)
    logits[0, 0, 0] = 30.0  # confidently road
    logits[1, 1, 7] = 30.0  # confidently sign
    per = adapt_logits(logits, CITYSCAPES)
    ref_alpha, ref_valid = _reference_softmax_alpha(logits, [[0], [], [7], [6]])
    assert per.alpha == pytest.approx(ref_alpha, rel=1e-5)
    np.testing.assert_array_equal(per.valid, ref_valid)
    assert per.class_map()[0, 0] == 0 and per.class_map()[1, 1] == 2
    # no channel for marking: its alpha stays at the floor 1 - log(1 - eps)
    assert per.alpha[:, :, 1] == pytest.approx(1.0 - np.log1p(-1e-6))
    assert per.alpha[0, 0, 0] == pytest.approx(1.0 - np.log(1e-6), rel=1e-5)  # capped evidence
    # the kept logits are the log-odds, so softplus(o) + 1 reproduces alpha
    assert np.logaddexp(0, per.logits) + 1 == pytest.approx(per.alpha, rel=1e-5)
    # a shift of all logits changes nothing in softmax mode
    shifted = adapt_logits(logits + 17.0, CITYSCAPES)
    assert shifted.alpha == pytest.approx(per.alpha, rel=1e-5)


def test_channels_first_and_group_sums() -> None:
    rng = np.random.default_rng(4)
    logits = rng.normal(size=(20, 3, 5))
    a = adapt_logits(logits, CITYSCAPES, channels_first=True)
    b = adapt_logits(np.moveaxis(logits, 0, -1), CITYSCAPES)
    assert a.alpha == pytest.approx(b.alpha)
    mapping = ClassMapping(((0, 1), (2,)), num_source_channels=4)
    q = np.full((1, 1, 4), 0.25)
    assert group_probabilities(q, mapping)[0, 0] == pytest.approx([0.5, 0.25, 0.25])


def test_evidential_mode_sums_softplus_evidence() -> None:
    rng = np.random.default_rng(5)
    logits = rng.normal(scale=3.0, size=(4, 4, 5))
    mapping = ClassMapping(((0, 1), (2,)), num_source_channels=5)  # 3, 4 are void
    per = adapt_logits(logits, mapping, mode="evidential")
    sp = np.logaddexp(0, logits)
    e = np.stack([sp[..., 0] + sp[..., 1], sp[..., 2], sp[..., 3] + sp[..., 4]], axis=-1)
    assert per.alpha == pytest.approx(e[..., :2] + 1.0, rel=1e-5)
    np.testing.assert_array_equal(per.valid, e.argmax(axis=-1) != 2)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    channels=st.integers(1, 24),
    scale=st.sampled_from([0.01, 1.0, 5.0, 40.0, 300.0]),
    dtype=st.sampled_from([np.float32, np.float64]),
)
def test_group_kernels_match_the_numpy_formulas(seed, channels, scale, dtype) -> None:
    from uplam import _core

    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 6))
    classes = rng.integers(-1, k, channels)  # -1: void
    groups = tuple(tuple(int(c) for c in np.flatnonzero(classes == j)) for j in range(k))
    mapping = ClassMapping(groups, num_source_channels=channels)
    np.testing.assert_array_equal(mapping.channel_classes(), classes)
    logits = (rng.normal(size=(5, 7, channels)) * scale).astype(dtype)
    got = _core.group_probabilities(logits, mapping.channel_classes(), k)
    want = group_probabilities(softmax(logits, axis=2), mapping)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    evidence = np.logaddexp(0.0, logits.astype(np.float64))
    want_evidence = np.zeros((5, 7, k + 1))
    for c in range(channels):
        want_evidence[:, :, classes[c] if classes[c] >= 0 else k] += evidence[:, :, c]
    got_evidence = _core.group_evidence(logits, mapping.channel_classes(), k)
    np.testing.assert_allclose(got_evidence, want_evidence, rtol=1e-12, atol=1e-300)


def test_group_kernels_check_their_arguments() -> None:
    from uplam import _core

    group = np.array([0, -1, 1], np.int32)
    with pytest.raises(_core.ShapeError, match="logits"):
        _core.group_probabilities(np.zeros((2, 2, 4), np.float32), group, 2)
    with pytest.raises(_core.ShapeError, match="logits: expected a C-contiguous"):
        _core.group_evidence(np.zeros((2, 2, 6), np.float32)[:, :, ::2], group, 2)
    with pytest.raises(ValueError, match="group"):
        _core.group_evidence(np.zeros((2, 2, 3), np.float32), np.array([0, 2, 1], np.int32), 2)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_adapter_outputs_are_valid_dirichlets(seed: int) -> None:
    rng = np.random.default_rng(seed)
    logits = rng.normal(scale=rng.uniform(0.1, 30), size=(3, 4, 20))
    per = adapt_logits(logits, CITYSCAPES)
    assert np.all(per.alpha >= 1.0) and np.all(np.isfinite(per.alpha))
    u = per.uncertainty
    assert np.all((u > 0) & (u <= 1.0))


def test_mapping_errors() -> None:
    with pytest.raises(ValueError, match="mapped to classes"):
        ClassMapping(((0,), (0,)), num_source_channels=3)
    with pytest.raises(ValueError, match="outside"):
        ClassMapping(((5,),), num_source_channels=3)
    with pytest.raises(ValueError, match="unknown classes"):
        ClassMapping.from_names(PAPER_TAXONOMY, {"tree": [1]}, 3)
    with pytest.raises(ValueError, match=r"expected shape \(H, W, 20\)"):
        adapt_logits(np.zeros((2, 2, 19)), CITYSCAPES)
    with pytest.raises(ValueError, match="NaN"):
        adapt_logits(np.full((2, 2, 20), np.nan), CITYSCAPES)
    with pytest.raises(ValueError, match="mode"):
        adapt_logits(np.zeros((2, 2, 20)), CITYSCAPES, mode="sigmoid")  # type: ignore[arg-type]
    assert CITYSCAPES.void_channels == tuple(c for c in range(20) if c not in (0, 6, 7))


def test_connected_instances() -> None:
    cm = np.full((6, 8), VOID_ID, np.uint8)
    cm[0:2, 0:2] = 2  # sign blob, 4 px
    cm[2, 2] = 2  # diagonal neighbour: same blob with 8-connectivity
    cm[4:6, 6:8] = 2  # second sign blob
    cm[0:3, 5:7] = 3  # light blob, 6 px
    cm[5, 0] = 3  # single light pixel
    ids = connected_instances(cm, (2, 3))
    assert ids.dtype == np.int32
    assert len({ids[0, 0], ids[2, 2]}) == 1 and ids[0, 0] > 0
    assert len(np.unique(ids[ids > 0])) == 4
    assert np.all(ids[cm == VOID_ID] == 0)
    four = connected_instances(cm, (2, 3), connectivity=4)
    assert four[2, 2] != four[0, 0]
    big = connected_instances(cm, (2, 3), min_pixels=6)  # the sign blobs have 5 and 4 px
    assert big[5, 0] == 0 and big[0, 0] == 0 and big[0, 5] > 0
    assert set(np.unique(big)) == {0, 1}


def test_street_fusion_formulas() -> None:
    q = np.full((1, 4, 20), 0.0)
    q[0, 0, 0] = 1.0  # ESPNetv2 road
    q[0, 1, 7] = 0.8  # sign
    q[0, 1, 10] = 0.2
    q[0, 2, 1] = 0.5  # sidewalk/building
    q[0, 2, 2] = 0.5
    q[0, 3, 10] = 1.0  # sky
    p_da = np.array([[0.0, 0.0, 0.5, 0.9]])
    p_ll = np.array([[0.7, 0.0, 0.4, 0.9]])
    P = fuse_street_probabilities(p_da, p_ll, q)
    assert P.sum(axis=2) == pytest.approx(np.ones((1, 4)))
    assert P[0, 0] == pytest.approx([0.3, 0.7, 0, 0, 0])  # marking on the road
    assert P[0, 1] == pytest.approx([0, 0, 0.8, 0, 0.2])
    # half ground: marking 0.4 * 0.5; drivable by TwinLiteNet only (road r = 0)
    assert P[0, 2] == pytest.approx([0.8 * 0.5, 0.2, 0, 0, 0.8 * 0.5])
    # sky: lanes gated off by the ground gate, TwinLiteNet's drivable still counts
    assert P[0, 3] == pytest.approx([0.9, 0, 0, 0, 0.1])
    per = street_perception_image(P, min_instance_pixels=1)
    np.testing.assert_array_equal(per.class_map()[0], [1, 2, 0, 0])
    assert per.instance[0, 1] == 1 and per.instance[0, 0] == 0
    with pytest.raises(ValueError, match="cityscapes"):
        fuse_street_probabilities(p_da, p_ll, q[..., :19])


def test_loader_adapter_fusion_and_odometry_do_not_import_torch() -> None:
    import subprocess
    import sys

    code = (
        "import sys, uplam.datasets.kitti, uplam.perception.adapter, uplam.perception.street, "
        "uplam.odometry.kiss_icp_odometry, uplam.perception.networks; "
        "sys.exit(1 if 'torch' in sys.modules else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
