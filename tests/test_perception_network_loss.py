"""Evidential loss of the network against direct NumPy/SciPy formulas; KL annealing; softplus
evidence; u = K / S from the network's K class channels."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.special import digamma, gammaln

torch = pytest.importorskip("torch")

from uplam.perception.loss import (  # noqa: E402
    LossWeights,
    evidence_to_alpha,
    evidential_data_term,
    evidential_loss,
    kl_to_uniform_dirichlet,
    kl_weight,
    panoptic_loss,
)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny tensors: one thread is as fast and does not fight other jobs for the cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def np_alpha(o):
    return np.logaddexp(0.0, o) + 1.0


def np_data_term(alpha, y, form):
    s = alpha.sum(axis=1, keepdims=True)
    if form == "mse":
        p = alpha / s
        return ((y - p) ** 2 + p * (1 - p) / (s + 1)).sum(axis=1)
    if form == "log":
        return (y * (np.log(s) - np.log(alpha))).sum(axis=1)
    return (y * (digamma(s) - digamma(alpha))).sum(axis=1)


def np_kl_uniform(a):
    s = a.sum(axis=1)
    c = a.shape[1]
    return (
        gammaln(s)
        - gammaln(c)
        - gammaln(a).sum(axis=1)
        + ((a - 1) * (digamma(a) - digamma(s)[:, None])).sum(axis=1)
    )


def test_softplus_evidence():
    o = np.linspace(-60, 60, 241)
    a = evidence_to_alpha(torch.tensor(o)).numpy()
    # torch switches to the identity above 20 (error < 2e-9 relative)
    np.testing.assert_allclose(a, np_alpha(o), rtol=1e-9)
    assert np.all(a >= 1.0)
    big = evidence_to_alpha(torch.tensor([1e4], dtype=torch.float32))
    assert torch.isfinite(big).all() and float(big) == pytest.approx(1e4 + 1)


@pytest.mark.parametrize("form", ["mse", "log", "digamma"])
def test_data_term_parity(form):
    rng = np.random.default_rng(0)
    o = rng.normal(0, 3, (200, 5))
    y = np.eye(5)[rng.integers(0, 5, 200)]
    got = evidential_data_term(evidence_to_alpha(torch.tensor(o)), torch.tensor(y), form)
    np.testing.assert_allclose(got.numpy(), np_data_term(np_alpha(o), y, form), rtol=1e-10)
    with pytest.raises(ValueError, match="mse, log or digamma"):
        evidential_data_term(torch.ones(2, 3), torch.ones(2, 3), "nope")


def test_kl_against_scipy_entropy():
    # KL(Dir(a) || Dir(1)) = -H(Dir(a)) - log Gamma(C), an independent route
    rng = np.random.default_rng(1)
    a = rng.uniform(1.0, 20.0, (30, 5))
    got = kl_to_uniform_dirichlet(torch.tensor(a)).numpy()
    ref = np.array([-stats.dirichlet(row).entropy() - gammaln(5) for row in a])
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got, np_kl_uniform(a), rtol=1e-10)
    np.testing.assert_allclose(kl_to_uniform_dirichlet(torch.ones(3, 4, dtype=torch.float64)), 0)


def test_kl_never_penalises_evidence_for_the_true_class():
    o = torch.randn(1, 5, 3, 3, dtype=torch.float64, requires_grad=True)
    target = torch.full((1, 3, 3), 2, dtype=torch.long)
    _, kl = evidential_loss(o, target)
    kl.backward()
    assert torch.all(o.grad[:, 2] == 0)
    assert torch.any(o.grad[:, [0, 1, 3, 4]] != 0)


@pytest.mark.parametrize("form", ["mse", "log"])
def test_evidential_loss_parity_with_ignore_and_weights(form):
    rng = np.random.default_rng(2)
    b, c, h, w = 2, 5, 4, 6
    o = rng.normal(0, 2, (b, c, h, w))
    t = rng.integers(-1, c, (b, h, w))
    pw = rng.uniform(0.5, 3.0, (b, h, w))
    data, kl = evidential_loss(torch.tensor(o), torch.tensor(t), form, torch.tensor(pw))
    flat = o.transpose(0, 2, 3, 1).reshape(-1, c)
    tt, ww = t.ravel(), pw.ravel()
    keep = tt >= 0
    a = np_alpha(flat[keep])
    y = np.eye(c)[tt[keep]]
    ref_data = np.sum(ww[keep] * np_data_term(a, y, form)) / ww[keep].sum()
    ref_kl = np.sum(ww[keep] * np_kl_uniform(y + (1 - y) * a)) / ww[keep].sum()
    assert float(data) == pytest.approx(ref_data, rel=1e-10)
    assert float(kl) == pytest.approx(ref_kl, rel=1e-10)


def test_evidential_loss_bad_input():
    with pytest.raises(ValueError, match="do not match"):
        evidential_loss(torch.zeros(1, 5, 4, 4), torch.zeros(1, 4, 5, dtype=torch.long))
    with pytest.raises(ValueError, match="class index 5"):
        evidential_loss(torch.zeros(1, 5, 2, 2), torch.full((1, 2, 2), 5, dtype=torch.long))
    data, kl = evidential_loss(torch.zeros(1, 5, 2, 2), torch.full((1, 2, 2), -1))
    assert float(data) == 0.0 and float(kl) == 0.0


def test_panoptic_loss_total():
    rng = np.random.default_rng(3)
    b, c, h, w = 1, 5, 5, 5
    out = {
        "semantic": torch.tensor(rng.normal(0, 1, (b, c, h, w))),
        "center": torch.tensor(rng.uniform(0, 1, (b, 1, h, w))),
        "offset": torch.tensor(rng.normal(0, 3, (b, 2, h, w))),
    }
    target = rng.integers(-1, c, (b, h, w))
    mask = rng.random((b, 1, h, w)) < 0.4
    batch = {
        "target": torch.tensor(target),
        "heatmap": torch.tensor(rng.uniform(0, 1, (b, 1, h, w))),
        "offsets": torch.tensor(rng.normal(0, 3, (b, 2, h, w))),
        "offset_mask": torch.tensor(mask),
    }
    weights = LossWeights(kl_max=0.8, kl_anneal_epochs=100, center=200.0, offset=0.01)
    terms = panoptic_loss(out, batch, epoch=25, weights=weights)
    lab = (target >= 0)[:, None]
    ref_c = np.sum(((out["center"] - batch["heatmap"]).numpy() ** 2)[lab]) / lab.sum()
    ref_o = np.sum(np.abs((out["offset"] - batch["offsets"]).numpy()) * mask) / mask.sum()
    assert float(terms["center"]) == pytest.approx(ref_c, rel=1e-10)
    assert float(terms["offset"]) == pytest.approx(ref_o, rel=1e-10)
    assert float(terms["kl_lambda"]) == pytest.approx(0.2)
    expected = terms["evidential"] + 0.2 * terms["kl"] + 200 * ref_c + 0.01 * ref_o
    assert float(terms["total"]) == pytest.approx(float(expected), rel=1e-10)


def test_kl_annealing_schedule():
    assert [kl_weight(e) for e in (0, 25, 50, 100, 101, 160)] == pytest.approx(
        [0.0, 0.2, 0.4, 0.8, 0.8, 0.8]
    )
    assert kl_weight(3, max_weight=1.0, anneal_epochs=10) == pytest.approx(0.3)
    with pytest.raises(ValueError):
        kl_weight(-1)
    with pytest.raises(ValueError):
        kl_weight(1, anneal_epochs=0)


def test_u_is_k_over_s_of_the_class_channels():
    from uplam.perception.inference import RawPrediction

    rng = np.random.default_rng(4)
    logits = rng.normal(0, 3, (6, 7, 5)).astype(np.float32)
    logits[0, 0] = [0, 0, 0, 0, 9]  # void wins: invalid
    per = RawPrediction(
        logits,
        np.zeros((6, 7), np.float32),
        np.zeros((2, 6, 7), np.float32),
        np.zeros((6, 7), np.int32),
    ).perception()
    s = np_alpha(logits[..., :4].astype(np.float64)).sum(axis=2)
    np.testing.assert_allclose(per.uncertainty, 4.0 / s, rtol=1e-6)
    np.testing.assert_array_equal(per.valid, np.argmax(logits, axis=2) != 4)
    assert not per.valid[0, 0]
    assert np.all((per.uncertainty > 0) & (per.uncertainty <= 1))
