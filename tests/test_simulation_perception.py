"""The simulated evidential perception: its error model behaves as documented."""

from __future__ import annotations

import numpy as np
import pytest

from uplam.classes import VOID_ID
from uplam.data import PerceptionImage
from uplam.simulation import SyntheticDrive
from uplam.simulation.materials import DRIVABLE, LIGHT, SIGN, confusable_lut

FRAMES = range(0, 471, 25)


@pytest.fixture(scope="module")
def frames() -> list:
    drive = SyntheticDrive(seed=0)
    out = []
    for i in FRAMES:
        sim = drive.simulate(i, rgb=False)
        depth = np.where(np.isfinite(sim.render.depth), sim.render.depth, np.inf)
        out.append((sim.classes, sim.instances, sim.render.material, depth, sim.perception))
    return out


def test_accuracy_is_lower_where_uncertainty_is_high(frames):
    edges = [0.0, 0.2, 0.6, 1.01]
    n = np.zeros(3)
    ok = np.zeros(3)
    u_right, u_wrong = [], []
    for classes, _, _, _, per in frames:
        pred = per.class_map()
        valid = pred != VOID_ID
        u = per.uncertainty[valid]
        right = pred[valid] == classes[valid]
        b = np.digitize(u, edges) - 1
        np.add.at(n, b, 1)
        np.add.at(ok, b, right)
        u_right.append(u[right])
        u_wrong.append(u[~right])
    acc = ok / n
    mean_right = np.concatenate(u_right).mean()
    mean_wrong = np.concatenate(u_wrong).mean()
    print("pixels per u bin", n.astype(int), "accuracy", np.round(acc, 3))
    print(f"mean u where right {mean_right:.3f}, where wrong {mean_wrong:.3f}")
    assert np.all(n > 1000)
    assert np.all(np.diff(acc) < 0), acc
    assert acc[0] > 0.95 and acc[-1] < 0.3
    assert mean_wrong > mean_right + 0.3


def test_uncertainty_is_calibrated_where_labels_are_unperturbed(frames):
    """Away from confusable pavement and landmarks (whose label perturbations the simulated
    network cannot know), u is the probability that the predicted class is wrong."""
    from scipy import ndimage

    edges = np.array([0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 1.01])
    n, err, us = np.zeros(6), np.zeros(6), np.zeros(6)
    lut = confusable_lut()
    for classes, instances, material, _, per in frames:
        pred = per.class_map()
        near_thing = ndimage.binary_dilation((instances > 0) | (per.instance > 0), iterations=4)
        m = (pred != VOID_ID) & ~lut[material] & ~near_thing
        u = per.uncertainty[m]
        b = np.digitize(u, edges) - 1
        np.add.at(n, b, 1)
        np.add.at(err, b, pred[m] != classes[m])
        np.add.at(us, b, u)
    keep = n > 0
    gap = np.abs(err[keep] / n[keep] - us[keep] / n[keep])
    uece = float(np.sum(n[keep] * gap) / n.sum())
    print("bins", n.astype(int), "mean u", np.round(us / n, 3), "error", np.round(err / n, 3))
    print(f"per-pixel uECE away from perturbed labels: {100 * uece:.2f} %")
    assert keep.sum() >= 5
    assert uece < 0.02
    assert np.all(gap[n[keep] > 5000] < 0.08)


def test_errors_grow_with_distance(frames):
    near_ok = near_n = far_ok = far_n = 0
    for classes, _, _, depth, per in frames:
        pred = per.class_map()
        valid = (pred != VOID_ID) | (classes != VOID_ID)
        hit = pred == classes
        near = valid & (depth < 10)
        far = valid & (depth >= 30) & (depth < 60)
        near_ok += hit[near].sum()
        near_n += near.sum()
        far_ok += hit[far].sum()
        far_n += far.sum()
    assert near_ok / near_n > far_ok / far_n + 0.1


def test_confusable_surfaces_are_sometimes_drivable_with_raised_uncertainty(frames):
    lut = confusable_lut()
    confused = total = 0
    u_confused, u_road = [], []
    for classes, _, material, _, per in frames:
        pred = per.class_map()
        conf = lut[material]
        assert np.all(classes[conf] == VOID_ID)
        confused += np.sum(conf & (pred == DRIVABLE))
        total += conf.sum()
        u = per.uncertainty
        u_confused.append(u[conf & (pred == DRIVABLE)])
        u_road.append(u[(classes == DRIVABLE) & (pred == DRIVABLE)])
    share = confused / total
    assert 0.02 < share < 0.3
    assert np.concatenate(u_confused).mean() > np.concatenate(u_road).mean() + 0.15


def test_landmark_detections_miss_small_ones_and_ids_are_per_frame(frames):
    small_hit = small_n = big_hit = big_n = 0
    leaked = 0
    for classes, instances, _, _, per in frames:
        pred = per.class_map()
        for gt_id in np.unique(instances[instances > 0]):
            mask = instances == gt_id
            found = np.mean(pred[mask] == classes[mask][0]) > 0.5
            if mask.sum() < 40:
                small_n += 1
                small_hit += found
            elif mask.sum() > 100:
                big_n += 1
                big_hit += found
        ids = np.unique(per.instance[per.instance > 0])
        if len(ids):
            # per-frame ids count from 1 (false detections included), not the landmark ids
            assert ids.max() <= len(ids) + 10
            thing = np.isin(pred, [SIGN, LIGHT])
            assert np.all(thing[per.instance > 0])
            leaked += np.sum((per.instance > 0) & (instances == 0))
    assert small_n >= 5 and big_n >= 5
    assert big_hit / big_n > small_hit / small_n
    assert leaked > 0


def test_logits_are_kept_for_the_log_odds_baseline(frames):
    *_, per = frames[1]
    assert per.logits is not None and per.logits.shape == per.alpha.shape
    assert per.num_classes == 4
    q = per.softmax_probabilities()
    np.testing.assert_allclose(q.sum(axis=2), 1.0, rtol=1e-5)
    valid = per.valid
    assert np.all(np.argmax(q, axis=2)[valid] == per.class_map()[valid])
    u = per.uncertainty
    assert np.all((u > 0) & (u <= 1))


def numpy_upsample(coarse, shape, factor):
    """Reference bilinear upsampling: pixel i sits at coarse coordinate i / factor."""
    h, w = shape
    y = np.arange(h) / factor
    x = np.arange(w) / factor
    y0, x0 = np.floor(y).astype(int), np.floor(x).astype(int)
    ay, ax = (y - y0)[:, None, None], (x - x0)[None, :, None]
    c = coarse.astype(np.float64)
    top = c[y0][:, x0] * (1 - ax) + c[y0][:, x0 + 1] * ax
    bottom = c[y0 + 1][:, x0] * (1 - ax) + c[y0 + 1][:, x0 + 1] * ax
    return top * (1 - ay) + bottom * ay


def reference_evidence(scores, dist, noise, presence, f, calib, fc, sn, nd, umin, umax, beta):
    """Plain NumPy version of _core.evidential_logits (float64)."""
    from scipy.special import ndtr

    h, w, c = scores.shape
    k = c - 1
    n = numpy_upsample(noise, (h, w), f)
    pres = numpy_upsample(presence, (h, w), f)
    m = numpy_upsample(calib[:, :, None], (h, w), fc)[:, :, 0]
    sigma = (sn * (1 + dist.astype(np.float64) / nd))[:, :, None]
    x = 2 * (scores + sigma * pres * n) - 1
    win = np.argmax(x, axis=2)
    s_w = np.take_along_axis(scores, win[:, :, None], 2).astype(np.float64)
    p_w = np.take_along_axis(pres, win[:, :, None], 2)
    spread = np.maximum(sigma * np.sqrt(p_w**2 + pres**2), 1e-6)
    terms = ndtr((scores - s_w) / spread)
    np.put_along_axis(terms, win[:, :, None], 0.0, 2)
    u = np.clip(terms.sum(axis=2) * m, umin, umax)
    evidence = k / u - k
    pi = np.exp(beta * (x - np.take_along_axis(x, win[:, :, None], 2)))
    total = pi.sum(axis=2)
    void_share = pi[:, :, k] / total
    norm = np.where(
        win < k, evidence / (total * np.maximum(1 - void_share, 1e-12)), evidence / total
    )
    e = np.maximum(pi[:, :, :k] * norm[:, :, None], 1e-12)
    logits = e + np.log(-np.expm1(-e))
    return logits, u, win


def test_evidential_logits_match_numpy_reference():
    from uplam import _core

    rng = np.random.default_rng(3)
    h, w, c, f, fc = 23, 31, 5, 3, 4
    raw = rng.uniform(0, 1, (h, w, c)) ** 4
    scores = (raw / raw.sum(axis=2, keepdims=True)).astype(np.float32)
    dist = rng.uniform(0, 60, (h, w)).astype(np.float32)
    noise = rng.normal(0, 1, (h // f + 2, w // f + 2, c)).astype(np.float32)
    presence = rng.uniform(0.03, 1, noise.shape).astype(np.float32)
    calib = np.exp(rng.normal(0, 0.3, (h // fc + 2, w // fc + 2))).astype(np.float32)
    args = (scores, dist, noise, presence, f, calib, fc, 0.12, 20.0, 0.005, 0.95, 8.0)
    logits, alpha, winner = _core.evidential_logits(*args)
    ref_logits, ref_u, ref_win = reference_evidence(*args)
    np.testing.assert_array_equal(winner, ref_win)
    np.testing.assert_allclose(logits, ref_logits, rtol=1e-3, atol=1e-2)
    # alpha = softplus(logit) + 1, and the class evidence makes u = K / S the target
    per = PerceptionImage.from_logits(logits)
    np.testing.assert_allclose(alpha, per.alpha, rtol=1e-5)
    valid = winner < 4
    np.testing.assert_allclose(per.uncertainty[valid], ref_u[valid], rtol=2e-3)
    with pytest.raises(ValueError, match="presence"):
        _core.evidential_logits(scores, dist, noise, presence[:2], *args[4:])


def test_confused_pavement_is_less_certain_than_road(frames):
    lut = confusable_lut()
    u_confused, u_road = [], []
    for classes, _, material, _, per in frames:
        pred = per.class_map()
        u = per.uncertainty
        u_confused.append(u[lut[material] & (pred == DRIVABLE)])
        u_road.append(u[(classes == DRIVABLE) & (pred == DRIVABLE)])
    assert np.median(np.concatenate(u_confused)) > 5 * np.median(np.concatenate(u_road))


def test_gaussian_blur_matches_scipy():
    from scipy import ndimage

    from uplam import _core

    img = np.random.default_rng(1).uniform(0, 1, (17, 40, 5)).astype(np.float32)
    ours = _core.gaussian_blur(img, 1.2, 3.0)
    ref = ndimage.gaussian_filter(img, (1.2, 1.2, 0.0), mode="nearest", truncate=3.0)
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def test_absurd_blur_is_refused_not_allocated():
    from uplam import _core
    from uplam.config import UplamConfig

    with pytest.raises(ValueError, match="sigma"):
        _core.gaussian_blur(np.zeros((4, 4, 1), np.float32), 1e12)
    with pytest.raises(ValueError, match="blur_sigma_px"):
        UplamConfig().with_overrides(["simulation.perception.blur_sigma_px=1e12"])


def test_kernels_accept_empty_images():
    from uplam import _core

    assert _core.gaussian_blur(np.zeros((0, 4, 3), np.float32), 1.0).shape == (0, 4, 3)
    logits, _, winner = _core.evidential_logits(
        np.zeros((0, 4, 3), np.float32),
        np.zeros((0, 4), np.float32),
        np.zeros((2, 6, 3), np.float32),
        np.ones((2, 6, 3), np.float32),
        1,
        np.ones((2, 6), np.float32),
        1,
        0.1,
        20.0,
        0.005,
        0.95,
        8.0,
    )
    assert logits.shape == (0, 4, 2) and winner.shape == (0, 4)
    with pytest.raises(ValueError, match="channels"):
        _core.evidential_logits(
            np.zeros((2, 2, 1), np.float32),
            np.zeros((2, 2), np.float32),
            np.zeros((3, 3, 1), np.float32),
            np.ones((3, 3, 1), np.float32),
            1,
            np.ones((3, 3), np.float32),
            1,
            0.1,
            20.0,
            0.005,
            0.95,
            8.0,
        )
