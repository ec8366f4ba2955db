"""Pixel metrics of the segmentation network: mIoU and error-vs-uncertainty (AUROC, uECE).

Conventions (the same as :func:`uplam.evaluation.semantic_iou` for maps):

- IoU_k = |pred = k and gt = k| / |pred = k or gt = k| over labelled pixels (``IGNORE_ID``
  excluded); void is never a class of its own, so a class predicted on a void pixel is a false
  positive of that class. mIoU averages over classes present in prediction or ground truth.
- Error detection: over the pixels the network labels with one of the K classes (the pixels
  mapping will use), "wrong" = the ground truth differs (another class, or void); the score is
  the uncertainty u = K / S. AUROC = P(u of a wrong pixel > u of a right one), ties counted
  half; 0.5 is chance, 1.0 perfect. The streaming version bins u into ``bins`` equal-width
  bins of [0, 1] (exact up to ties within a bin; 10 000 bins by default).
- Pixel uECE of u over the same pixels: :func:`uplam.evaluation.calibration_curve`.
"""

from __future__ import annotations

import numpy as np

from uplam.classes import VOID_ID
from uplam.perception.samples import IGNORE_ID


def auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` for separating ``positive`` from the rest.

    Mann-Whitney form with ties counted half. NaN when either group is empty.
    """
    s = np.asarray(scores, dtype=np.float64).ravel()
    pos = np.asarray(positive, dtype=bool).ravel()
    if s.shape != pos.shape:
        raise ValueError(f"scores, positive: lengths differ ({s.shape[0]} vs {pos.shape[0]})")
    n_pos = int(pos.sum())
    n_neg = int(pos.size - n_pos)
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    sorted_s = s[order]
    # average ranks (1-based) over runs of equal scores
    _, start, counts = np.unique(sorted_s, return_index=True, return_counts=True)
    avg_rank = start + (counts + 1) / 2.0
    ranks = np.empty(s.size, np.float64)
    ranks[order] = np.repeat(avg_rank, counts)
    rank_sum = float(ranks[pos].sum())
    return (rank_sum - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg)


class SegmentationMeter:
    """Accumulates a confusion matrix and binned uncertainty histograms over images.

    num_classes: K. bins: histogram bins of u on [0, 1] for the streaming AUROC.
    """

    def __init__(self, num_classes: int, bins: int = 10_000) -> None:
        if num_classes < 1:
            raise ValueError(f"num_classes: expected >= 1, got {num_classes}")
        self.num_classes = int(num_classes)
        self.bins = int(bins)
        # rows: ground truth 0..K-1, K = void; columns: prediction 0..K-1, K = void
        self.confusion = np.zeros((num_classes + 1, num_classes + 1), np.int64)
        self.wrong_hist = np.zeros(self.bins, np.int64)
        self.right_hist = np.zeros(self.bins, np.int64)
        self.sum_u = np.zeros(self.bins, np.float64)

    def _index(self, labels: np.ndarray) -> np.ndarray:
        idx = labels.astype(np.int64)
        idx[labels == VOID_ID] = self.num_classes
        return idx

    def update(self, predicted: np.ndarray, uncertainty: np.ndarray, truth: np.ndarray) -> None:
        """predicted: (H, W) uint8 class ids or ``VOID_ID``; uncertainty: (H, W) u in (0, 1];
        truth: (H, W) uint8 class ids, ``VOID_ID`` or ``IGNORE_ID``."""
        pred = np.asarray(predicted)
        gt = np.asarray(truth)
        u = np.asarray(uncertainty, dtype=np.float64)
        if pred.shape != gt.shape or u.shape != gt.shape:
            raise ValueError(
                f"predicted, uncertainty, truth: shapes differ ({pred.shape}, {u.shape}, "
                f"{gt.shape})"
            )
        keep = gt != IGNORE_ID
        bad_gt = keep & (gt >= self.num_classes) & (gt != VOID_ID)
        bad_pred = (pred >= self.num_classes) & (pred != VOID_ID)
        if bad_gt.any() or bad_pred.any():
            raise ValueError(f"labels outside 0..{self.num_classes - 1} and VOID_ID")
        p = self._index(pred[keep])
        g = self._index(gt[keep])
        k1 = self.num_classes + 1
        self.confusion += np.bincount(g * k1 + p, minlength=k1 * k1).reshape(k1, k1)
        valid = p < self.num_classes
        uu = np.clip(u[keep][valid], 0.0, 1.0)
        wrong = p[valid] != g[valid]
        b = np.minimum((uu * self.bins).astype(np.int64), self.bins - 1)
        self.wrong_hist += np.bincount(b[wrong], minlength=self.bins)
        self.right_hist += np.bincount(b[~wrong], minlength=self.bins)
        self.sum_u += np.bincount(b, weights=uu, minlength=self.bins)

    # results -----------------------------------------------------------------------------------
    def iou(self) -> np.ndarray:
        """(K,) IoU per class, NaN for classes absent from prediction and ground truth."""
        k = self.num_classes
        tp = np.diag(self.confusion)[:k].astype(np.float64)
        gt = self.confusion[:k, :].sum(axis=1).astype(np.float64)
        pr = self.confusion[:, :k].sum(axis=0).astype(np.float64)
        union = gt + pr - tp
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(union > 0, tp / union, np.nan)

    def miou(self) -> float:
        vals = self.iou()
        vals = vals[~np.isnan(vals)]
        return float(vals.mean()) if vals.size else float("nan")

    def pixel_accuracy(self) -> float:
        """Fraction of labelled pixels whose prediction (incl. void) equals the ground truth."""
        total = self.confusion.sum()
        return float(np.trace(self.confusion) / total) if total else float("nan")

    def error_auroc(self) -> float:
        """AUROC of u for detecting wrong pixels among class-predicted pixels (binned)."""
        n_w, n_r = int(self.wrong_hist.sum()), int(self.right_hist.sum())
        if n_w == 0 or n_r == 0:
            return float("nan")
        right_below = np.concatenate([[0], np.cumsum(self.right_hist)[:-1]])
        pairs = float(np.sum(self.wrong_hist * (right_below + 0.5 * self.right_hist)))
        return pairs / (n_w * n_r)

    def error_rate(self) -> float:
        """Fraction of class-predicted pixels that are wrong."""
        n_w, n_r = int(self.wrong_hist.sum()), int(self.right_hist.sum())
        return n_w / (n_w + n_r) if n_w + n_r else float("nan")

    def uece(self, bins: int = 10) -> float:
        """Pixel uECE of u (fraction): sum_b |B_b|/n * |error_b - mean u_b| over ``bins``
        equal-width bins of [0, 1], from the fine histogram (``self.bins`` must be a multiple)."""
        if self.bins % bins:
            raise ValueError(f"bins: {self.bins} histogram bins are not a multiple of {bins}")
        f = self.bins // bins
        wrong = self.wrong_hist.reshape(bins, f).sum(axis=1)
        count = wrong + self.right_hist.reshape(bins, f).sum(axis=1)
        su = self.sum_u.reshape(bins, f).sum(axis=1)
        n = int(count.sum())
        if n == 0:
            return float("nan")
        with np.errstate(invalid="ignore", divide="ignore"):
            gap = np.abs(wrong / count - su / count)
        return float(np.sum(np.where(count > 0, count / n * gap, 0.0)))

    def summary(self) -> dict[str, float | list[float]]:
        return {
            "miou": self.miou(),
            "iou": [float(v) for v in self.iou()],
            "pixel_accuracy": self.pixel_accuracy(),
            "error_auroc": self.error_auroc(),
            "error_rate": self.error_rate(),
            "pixel_uece": self.uece(),
        }
