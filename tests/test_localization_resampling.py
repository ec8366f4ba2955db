"""Resampling copy counts, determinism, the estimator's circular mean and covariance."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from uplam import _core
from uplam.localization import ParticleFilter, effective_sample_size, estimate_pose
from uplam.localization.resampling import METHODS, resample_indices
from uplam.localization.synthetic import straight_road_map

weights_strategy = st.lists(st.floats(0.0, 1.0), min_size=1, max_size=50).filter(
    lambda w: sum(w) > 1e-6
)


@settings(max_examples=100, deadline=None)
@given(w=weights_strategy, n=st.integers(1, 400), seed=st.integers(0, 2**32))
def test_systematic_counts_are_floor_or_ceil_of_n_w(w, n, seed):
    w = np.array(w)
    idx = resample_indices(w, n, "systematic", np.random.default_rng(seed))
    counts = np.bincount(idx, minlength=len(w))
    expected = n * w / w.sum()
    assert counts.sum() == n
    assert np.all(counts >= np.floor(expected - 1e-9))
    assert np.all(counts <= np.ceil(expected + 1e-9))


@settings(max_examples=100, deadline=None)
@given(w=weights_strategy, n=st.integers(1, 400), seed=st.integers(0, 2**32))
@example(w=[0.7613598614590549, 0.7613598614590549], n=30, seed=0)  # n w_i = 15 - 1 ulp
def test_residual_keeps_floor_n_w_copies(w, n, seed):
    w = np.array(w)
    idx = resample_indices(w, n, "residual", np.random.default_rng(seed))
    counts = np.bincount(idx, minlength=len(w))
    expected = n * w / w.sum()
    assert counts.sum() == n
    assert np.all(counts >= np.floor(expected - 1e-9))
    # at most the residual draws on top of the integer part
    assert np.all(counts - np.floor(expected + 1e-9) <= n - np.floor(expected + 1e-9).sum())


@pytest.mark.parametrize("method", METHODS)
def test_every_method_is_unbiased_and_seeded(method):
    w = np.array([0.05, 0.15, 0.3, 0.5])
    totals = np.zeros(4)
    for seed in range(200):
        idx = resample_indices(w, 100, method, np.random.default_rng(seed))
        assert np.all(np.diff(idx) >= 0)
        totals += np.bincount(idx, minlength=4)
    np.testing.assert_allclose(totals / totals.sum(), w, atol=0.01)
    a = resample_indices(w, 50, method, np.random.default_rng(9))
    b = resample_indices(w, 50, method, np.random.default_rng(9))
    np.testing.assert_array_equal(a, b)


def test_stratified_and_systematic_have_lower_variance_than_multinomial():
    w = np.full(10, 0.1)
    spread = {}
    for method in ("systematic", "stratified", "multinomial"):
        counts = [
            np.bincount(resample_indices(w, 100, method, np.random.default_rng(s)), minlength=10)
            for s in range(100)
        ]
        spread[method] = float(np.var(counts))
    assert spread["systematic"] == 0.0
    assert spread["stratified"] < spread["multinomial"]


def _draws_at(cdf: np.ndarray, positions: np.ndarray) -> np.ndarray:
    return np.minimum(np.searchsorted(cdf, positions, "right"), cdf.size - 1)


def test_systematic_and_stratified_follow_their_definitions():
    w = np.random.default_rng(1).random(30)
    cdf = np.cumsum(w / w.sum())
    cdf[-1] = 1.0
    u = _core.pcg64_uniform(7, 40)
    stratified = _draws_at(cdf, (np.arange(40) + u) / 40)  # one uniform per stratum
    np.testing.assert_array_equal(_core.resample(w, 40, "stratified", 7), stratified)
    systematic = _draws_at(cdf, (np.arange(40) + u[0]) / 40)  # one uniform for all
    np.testing.assert_array_equal(_core.resample(w, 40, "systematic", 7), systematic)


def test_residual_draws_the_remainder_from_the_residual_weights():
    # n w = (0.9, 2.1): 2 copies of particle 1 are fixed, the third draw is particle 0 with
    # probability 0.9 (residuals 0.9 / 0.1), so particle 0 gets 0.9 copies on average
    copies = [
        np.count_nonzero(_core.resample(np.array([0.3, 0.7]), 3, "residual", s) == 0)
        for s in range(400)
    ]
    assert np.mean(copies) == pytest.approx(0.9, abs=0.06)


def test_bad_weights_raise():
    rng = np.random.default_rng(0)
    for bad in ([0.0, 0.0], [1.0, np.nan], [-1.0, 2.0], []):
        with pytest.raises(ValueError, match="weights"):
            resample_indices(np.array(bad, dtype=float), 5, "systematic", rng)
    with pytest.raises(ValueError, match="method"):
        resample_indices(np.ones(3), 5, "roulette", rng)
    with pytest.raises(ValueError, match="method"):
        _core.resample(np.ones(3), 5, "roulette", 0)


def test_filter_weights_are_normalized_after_resampling():
    gmap = straight_road_map(length_m=30)
    pf = ParticleFilter(gmap, rng=0)
    pf.initialize_gaussian((10.0, 0.0, 0.0))
    pf.set_particles(pf.particles, np.linspace(-5, 0, pf.num_particles))
    assert pf.resample()
    assert np.isclose(pf.weights.sum(), 1.0)
    np.testing.assert_allclose(pf.log_weights, -np.log(pf.num_particles))
    assert effective_sample_size(pf.log_weights) == pytest.approx(pf.num_particles)


def test_ess_threshold_skips_resampling_of_even_weights():
    gmap = straight_road_map(length_m=30)
    cfg = ParticleFilter(gmap).config.model_copy(update={"resample_ess_fraction": 0.5})
    pf = ParticleFilter(gmap, cfg, rng=0)
    pf.initialize_gaussian((10.0, 0.0, 0.0))
    assert not pf.resample()  # ESS = N > 0.5 N
    pf.set_particles(pf.particles, np.r_[0.0, np.full(pf.num_particles - 1, -50.0)])
    assert pf.resample()


def test_circular_mean_across_the_seam():
    parts = np.array([[0.0, 0.0, np.pi - 0.1], [2.0, 0.0, -np.pi + 0.1]])
    e = estimate_pose(parts, np.array([0.5, 0.5]), top_fraction=1.0)
    assert abs(abs(e.yaw) - np.pi) < 1e-9  # not 0, the arithmetic mean
    assert e.x == pytest.approx(1.0)
    assert e.covariance[2, 2] == pytest.approx(0.01)  # deviations wrapped: +-0.1
    assert e.covariance[0, 0] == pytest.approx(1.0)
    skewed = estimate_pose(parts, np.array([0.75, 0.25]), top_fraction=1.0)
    assert -np.pi <= skewed.yaw < np.pi
    assert np.isclose(np.cos(skewed.yaw), -1, atol=0.01) and np.sin(skewed.yaw) > 0


def test_estimate_uses_the_top_fraction_by_weight():
    rng = np.random.default_rng(0)
    good = np.column_stack([rng.normal(5, 0.01, 20), rng.normal(1, 0.01, 20), np.zeros(20)])
    bad = np.column_stack([rng.normal(50, 1, 80), rng.normal(-9, 1, 80), np.ones(80)])
    parts = np.vstack([bad, good])
    w = np.r_[np.full(80, 0.001), np.full(20, 1.0)]
    e = estimate_pose(parts, w, top_fraction=0.2)
    assert e.used == 20
    assert e.x == pytest.approx(5, abs=0.01) and e.y == pytest.approx(1, abs=0.01)
    assert abs(e.yaw) < 1e-9
    assert np.all(np.linalg.eigvalsh(e.covariance) >= -1e-15)
    with pytest.raises(ValueError, match="top_fraction"):
        estimate_pose(parts, w, top_fraction=0.0)
    zero = estimate_pose(parts, np.zeros(100), top_fraction=0.2)  # equal weights, no crash
    assert zero.used == 100  # all tied: every particle, not the first 20 by index
    assert zero.x == pytest.approx(parts[:, 0].mean())
    ties = np.r_[np.full(5, 3.0), np.full(95, 1.0)]  # 5 best, then 95 tied at the cut
    assert estimate_pose(parts, ties, top_fraction=0.2).used == 100
    ranked = np.r_[np.full(20, 2.0), np.full(80, 1.0)]
    assert estimate_pose(parts, ranked, top_fraction=0.2).used == 20
    distinct = np.arange(10.0)
    assert estimate_pose(parts[:10], distinct).used == 2  # SPEC 4's default: the best 20 %
    assert estimate_pose(parts[:7], distinct[:7], top_fraction=0.2).used == 2  # ceil(1.4)


def test_kld_sample_size_follows_the_spread():
    tight = np.zeros((500, 3))
    spread = np.column_stack([np.arange(500.0), np.zeros(500), np.zeros(500)])
    w = np.ones(500)
    n_tight, k_tight = _core.kld_sample_size(tight, w, 0.5, 0.17, 0.05, 3.0, 30, 5000, 0)
    n_spread, k_spread = _core.kld_sample_size(spread, w, 0.5, 0.17, 0.05, 3.0, 30, 20000, 0)
    assert (n_tight, k_tight) == (30, 1)
    assert n_spread > 1000 and k_spread > 100
    # stops at the first draw that satisfies Fox's bound for the bins seen so far
    assert n_spread >= _core.kld_required_particles(k_spread, 0.05, 3.0)
    capped, _ = _core.kld_sample_size(spread, w, 0.5, 0.17, 0.05, 3.0, 30, 700, 0)
    assert capped == 700
    with pytest.raises(ValueError, match="min_particles"):
        _core.kld_sample_size(tight, w, 0.5, 0.17, 0.05, 3.0, 50, 10, 0)
    with pytest.raises(ValueError, match="particles: poses must be finite"):
        _core.kld_sample_size(np.full((500, 3), np.nan), w, 0.5, 0.17, 0.05, 3.0, 30, 500, 0)


def test_absurd_draw_counts_are_refused_not_allocated():
    from uplam import _core

    with pytest.raises(ValueError, match="at most 2147483648"):
        _core.resample(np.ones(3), 2**62, "systematic", 0)
    with pytest.raises(ValueError, match="at most 2147483648"):
        _core.pcg64_uniform(0, 2**62)
