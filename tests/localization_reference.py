"""Plain NumPy reference of the particle scores (uplam.localization.scoring), written from the
definitions, one particle at a time, for parity tests of the Rust kernel."""

from __future__ import annotations

import math

import numpy as np

from uplam.localization import score_particles

VOID = 255


def reference_scores(
    particles: np.ndarray,
    g_classes: np.ndarray,
    g_instances: np.ndarray,
    ix0: int,
    iy0: int,
    res: float,
    k: int,
    xy: np.ndarray,
    lc: np.ndarray,
    lu: np.ndarray,
    li: np.ndarray,
    metric: str = "miou",
    r: float | None = 10.0,
    use_uncertainty: bool = True,
    eps: float = 1e-3,
    use_instances: bool = True,
    instance_mean: str = "matched",
) -> dict[str, np.ndarray]:
    ny, nx = g_classes.shape
    keep = lc < k
    xy, lc, lu, li = xy[keep], lc[keep].astype(np.int64), lu[keep], li[keep]
    a = (xy[:, 0] / res).astype(np.float32)
    b = (xy[:, 1] / res).astype(np.float32)
    w = 1.0 / np.maximum(lu.astype(np.float64), eps) if use_uncertainty else np.ones(len(lc))
    out: dict[str, list[float]] = {
        "log_w": [],
        "cls": [],
        "inst": [],
        "compared": [],
        "matched": [],
    }
    for px, py, yaw in particles:
        # The kernel's placement: rotation in float32 (cos / sin from the C library, as Rust's
        # f64::cos), the particle's position in cells split into an exact integer part (minus
        # the window origin) and a float32 fraction; the same operations in the same order
        # give the same bits.
        c, s = np.float32(math.cos(yaw)), np.float32(math.sin(yaw))
        ax, ay = px / res, py / res
        fx, fy = np.float32(ax - math.floor(ax)), np.float32(ay - math.floor(ay))
        col = np.floor(c * a - s * b + fx).astype(np.int64) + (math.floor(ax) - ix0)
        row = np.floor(s * a + c * b + fy).astype(np.int64) + (math.floor(ay) - iy0)
        inside = (col >= 0) & (col < nx) & (row >= 0) & (row < ny)
        col, row = np.where(inside, col, 0), np.where(inside, row, 0)
        g = np.where(inside, g_classes[row, col], VOID).astype(np.int64)
        gi = np.where(inside, g_instances[row, col], 0)
        comp = g < k
        gi = np.where(comp, gi, 0)  # instance cells have an informative class
        L = np.bincount(lc[comp], w[comp], minlength=k)
        G = np.bincount(g[comp], w[comp], minlength=k)
        same = comp & (lc == g)
        inter = np.bincount(lc[same], w[same], minlength=k)
        union = L + G - inter
        present = union > 0
        if metric == "miou":
            m_k = float(np.mean(inter[present] / union[present])) if present.any() else 0.0
        elif metric == "cosine":
            den = np.sqrt(L * G)
            vals = np.where(den > 0, inter / np.where(den > 0, den, 1), 0.0)
            m_k = float(np.mean(vals[present])) if present.any() else 0.0
        else:
            m_k = float(inter.sum() / L.sum()) if L.sum() > 0 else 0.0

        ious, observed = [], 0
        if use_instances:
            for lid in np.unique(li[li > 0]):
                mine = inside & (li == lid)
                if mine.any():
                    observed += 1
                voting = mine & comp & (gi > 0) & (lc == g)
                if not voting.any():
                    continue
                ids = np.unique(gi[voting])
                votes = np.array([w[voting & (gi == m)].sum() for m in ids])
                best = ids[np.flatnonzero(votes == votes.max())[0]]
                vote = votes.max()
                s_l = w[mine].sum()
                g_m = w[inside & (gi == best)].sum()
                both = w[mine & (gi == best)].sum()
                ious.append(vote / (s_l + g_m - both))
        matched = len(ious)
        denominator = matched if instance_mean == "matched" else max(observed, matched)
        m_l = float(np.sum(ious) / denominator) if denominator else 0.0
        if r is not None:
            log_w = float(np.logaddexp(r * m_k, r * m_l)) if use_instances else r * m_k
        else:
            total = m_k + m_l if use_instances else m_k
            log_w = math.log(total) if total > 0 else -math.inf
        out["log_w"].append(log_w)
        out["cls"].append(m_k)
        out["inst"].append(m_l if use_instances else 0.0)
        out["compared"].append(int(comp.sum()))
        out["matched"].append(matched if use_instances else 0)
    return {key: np.array(v) for key, v in out.items()}


def assert_scores_match_reference(gmap, local, particles, opts, k):
    """``score_particles`` with ``opts`` equals :func:`reference_scores` on the same scene;
    returns the scores."""
    got = score_particles(particles, gmap, local, opts)
    ref = reference_scores(
        particles,
        gmap.classes,
        gmap.instances,
        gmap.window.ix0,
        gmap.window.iy0,
        gmap.resolution,
        k,
        local.xy,
        local.classes,
        local.uncertainty,
        local.instances,
        metric=opts.metric,
        r=opts.regularizer_r if opts.use_regularizer else None,
        use_uncertainty=opts.use_uncertainty,
        eps=opts.uncertainty_eps,
        use_instances=opts.use_instances,
        instance_mean=opts.instance_mean,
    )
    np.testing.assert_array_equal(got.compared_cells, ref["compared"])
    np.testing.assert_array_equal(got.matched_instances, ref["matched"])
    np.testing.assert_allclose(got.class_scores, ref["cls"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.instance_scores, ref["inst"], rtol=0, atol=1e-9)
    finite = np.isfinite(ref["log_w"])
    np.testing.assert_array_equal(np.isfinite(got.log_weights), finite)
    np.testing.assert_allclose(got.log_weights[finite], ref["log_w"][finite], rtol=1e-12, atol=1e-9)
    return got
