"""Per-pixel evidential perception of one camera image (SPEC section 1).

alpha^k = softplus(o^k) + 1 (Dirichlet parameters), S = sum_k alpha^k, p^k = alpha^k / S,
u = K / S in (0, 1] (epistemic uncertainty; stored as u, never 1 - u).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uplam._validation import as_array, readonly
from uplam.classes import VOID_ID


def softplus(x: np.ndarray) -> np.ndarray:
    """log(1 + exp(x)), stable for large |x|."""
    return np.logaddexp(0.0, x)


def inverse_softplus(y: np.ndarray) -> np.ndarray:
    """The logit o with softplus(o) = y, for y > 0 (y is clamped below at 1e-30)."""
    y = np.maximum(np.asarray(y, dtype=np.float64), 1e-30)
    # log(expm1(y)) = y + log(1 - exp(-y)), which does not overflow for large y.
    return y + np.log(-np.expm1(-y))


def softmax_log_odds(logits: np.ndarray) -> np.ndarray:
    """``log(q^k / (1 - q^k))`` of ``q = softmax(o)`` over the last axis, float64, computed as
    ``o_k - logsumexp_{j != k} o_j``: exact where q itself would round to 0 or 1 (a float32 q
    is 1 once ``1 - q < 2^-25``). With one class, q = 1 and the result is +inf."""
    o = np.asarray(logits, dtype=np.float64)
    k = o.shape[-1]
    if k < 2:
        return np.full(o.shape, np.inf)
    out = np.empty(o.shape, np.float64)
    for c in range(k):
        others = np.concatenate([o[..., :c], o[..., c + 1 :]], axis=-1)
        top = others.max(axis=-1, keepdims=True)
        lse = top[..., 0] + np.log(np.exp(others - top).sum(axis=-1))
        out[..., c] = o[..., c] - lse
    return out


@dataclass(frozen=True, eq=False)
class PerceptionImage:
    """Evidential panoptic perception of one image.

    alpha: (H, W, K) float32 Dirichlet parameters, each >= 1.
    instance: (H, W) int32 instance ids, 0 = none (only thing classes carry ids).
    valid: (H, W) bool; False marks void pixels (none of the K classes: no information).
    logits: optional (H, W, K) float32 raw logits o; kept when known because recovering
        them from float32 alpha loses precision for very negative logits. The log-odds
        baseline uses them when present.
    """

    alpha: np.ndarray
    instance: np.ndarray
    valid: np.ndarray
    logits: np.ndarray | None = None

    def __post_init__(self) -> None:
        alpha = as_array(
            self.alpha, "alpha", (None, None, None), np.float32, shape_text="(H, W, K)"
        )
        h, w, k = alpha.shape
        if k < 1:
            raise ValueError("alpha: expected shape (H, W, K) with K >= 1, got K = 0")
        if not np.all(np.isfinite(alpha)) or (alpha.size and float(alpha.min()) < 1.0):
            raise ValueError("alpha: Dirichlet parameters must be finite and >= 1")
        inst = as_array(self.instance, "instance", (h, w), np.int32, shape_text=f"({h}, {w})")
        if inst.size and int(inst.min()) < 0:
            raise ValueError("instance: ids must be >= 0 (0 = no instance)")
        valid = as_array(self.valid, "valid", (h, w), np.bool_, shape_text=f"({h}, {w})")
        object.__setattr__(self, "alpha", readonly(alpha))
        object.__setattr__(self, "instance", readonly(inst))
        object.__setattr__(self, "valid", readonly(valid))
        if self.logits is not None:
            logits = as_array(
                self.logits, "logits", (h, w, k), np.float32, shape_text=f"({h}, {w}, {k})"
            )
            object.__setattr__(self, "logits", readonly(logits))

    # construction -------------------------------------------------------------------------
    @classmethod
    def from_logits(
        cls,
        logits: np.ndarray,
        instance: np.ndarray | None = None,
        *,
        void_channel: bool = False,
        valid: np.ndarray | None = None,
    ) -> PerceptionImage:
        """From raw network logits.

        logits: (H, W, K) float, or (H, W, K + 1) with ``void_channel=True``, where the last
        channel is void: pixels whose argmax is void become invalid, and alpha comes from the
        K class channels only. instance: (H, W) int ids or None (all 0).
        """
        raw = np.asarray(logits)
        if raw.ndim != 3:
            raise ValueError(f"logits: expected shape (H, W, K), got {raw.shape}")
        raw = raw.astype(np.float32, copy=False)
        if not np.all(np.isfinite(raw)):
            raise ValueError("logits: contains NaN or inf")
        h, w, _ = raw.shape
        mask = np.ones((h, w), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        if void_channel:
            if raw.shape[2] < 2:
                raise ValueError(
                    "logits: with void_channel=True expected shape (H, W, K + 1), K >= 1"
                )
            mask = mask & (np.argmax(raw, axis=2) != raw.shape[2] - 1)
            raw = raw[:, :, :-1]
        alpha = (softplus(raw.astype(np.float64)) + 1.0).astype(np.float32)
        inst = np.zeros((h, w), np.int32) if instance is None else instance
        return cls(alpha=alpha, instance=inst, valid=mask, logits=np.ascontiguousarray(raw))

    @classmethod
    def from_evidence(
        cls,
        alpha: np.ndarray,
        instance: np.ndarray | None = None,
        valid: np.ndarray | None = None,
    ) -> PerceptionImage:
        """From Dirichlet parameters alpha (H, W, K) >= 1 directly."""
        a = np.asarray(alpha)
        if a.ndim != 3:
            raise ValueError(f"alpha: expected shape (H, W, K), got {a.shape}")
        h, w, _ = a.shape
        inst = np.zeros((h, w), np.int32) if instance is None else instance
        mask = np.ones((h, w), dtype=bool) if valid is None else valid
        return cls(alpha=a, instance=inst, valid=mask)

    # derived quantities -------------------------------------------------------------------
    @property
    def height(self) -> int:
        return int(self.alpha.shape[0])

    @property
    def width(self) -> int:
        return int(self.alpha.shape[1])

    @property
    def num_classes(self) -> int:
        return int(self.alpha.shape[2])

    @property
    def strength(self) -> np.ndarray:
        """S = sum_k alpha^k, (H, W) float32."""
        return self.alpha.sum(axis=2, dtype=np.float32)

    @property
    def uncertainty(self) -> np.ndarray:
        """u = K / S, (H, W) float32 in (0, 1]."""
        return (np.float32(self.num_classes) / self.strength).astype(np.float32)

    @property
    def probabilities(self) -> np.ndarray:
        """p^k = alpha^k / S, (H, W, K) float32."""
        return (self.alpha / self.strength[:, :, None]).astype(np.float32)

    def softmax_probabilities(self) -> np.ndarray:
        """q^k = softmax(o)^k, (H, W, K) float32, from the logits (or alpha if none were kept)."""
        o = self.logits_or_recovered()
        o = o - o.max(axis=2, keepdims=True)
        e = np.exp(o)
        return (e / e.sum(axis=2, keepdims=True)).astype(np.float32)

    def logits_or_recovered(
        self, rows: np.ndarray | None = None, cols: np.ndarray | None = None
    ) -> np.ndarray:
        """The logits o, float64: the kept ones, else ``softplus^-1(alpha - 1)``; (H, W, K),
        or (M, K) at the pixels ``rows, cols`` without converting the whole image."""
        at = (slice(None), slice(None)) if rows is None or cols is None else (rows, cols)
        if self.logits is not None:
            return self.logits[at].astype(np.float64)
        return inverse_softplus(self.alpha[at].astype(np.float64) - 1.0)

    def softmax_log_odds(self) -> np.ndarray:
        """``log(q / (1 - q))`` of the softmax probabilities, (H, W, K) float64 (see
        :func:`softmax_log_odds`): what the log-odds baseline adds per measurement."""
        return softmax_log_odds(self.logits_or_recovered())

    def class_map(self) -> np.ndarray:
        """Argmax class per pixel, (H, W) uint8, ``VOID_ID`` where invalid."""
        labels = np.argmax(self.alpha, axis=2).astype(np.uint8)
        labels[~self.valid] = VOID_ID
        return labels

    def perception_vectors(self) -> np.ndarray:
        """(H, W, K + 2) float32: alpha_1..alpha_K, u, l (the paper's perception vector)."""
        return np.concatenate(
            [
                self.alpha,
                self.uncertainty[:, :, None],
                self.instance[:, :, None].astype(np.float32),
            ],
            axis=2,
        )
