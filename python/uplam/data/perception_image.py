"""Per-pixel evidential perception of one camera image (SPEC section 1).

alpha^k = softplus(o^k) + 1 (Dirichlet parameters), S = sum_k alpha^k, p^k = alpha^k / S,
u = K / S in (0, 1] (epistemic uncertainty; stored as u, never 1 - u).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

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


def _alpha_of_logits(logits: np.ndarray) -> np.ndarray:
    """alpha = softplus(o) + 1 in float64, as float32 (SPEC 1), elementwise."""
    return (softplus(logits.astype(np.float64)) + 1.0).astype(np.float32)


# Tolerances of the checks of logits_findings: float16 storage rounds each value by up to
# 2^-11 relative, so K probabilities sum to 1 within K * 2^-12 (0.005 at K = 20).
_SUM_TOLERANCE = 0.02
_MAX_LOG_PROBABILITY = 1e-3


def logits_findings(logits: np.ndarray) -> list[str]:
    """Signs that an (H, W, K) array given as logits holds something else: softmax
    probabilities (every value in [0, 1], each pixel's channels summing to 1) or
    log-probabilities (every value <= 0, each pixel's logsumexp 0). One sentence per finding,
    naming the likely mistake; empty when the array looks like raw logits (or K < 2, where
    the two cannot be told apart). NaN/inf pixels are left out. Costs a few passes over the
    array: meant for one image of a drive, not every frame.
    """
    arr = np.asarray(logits)
    if arr.ndim != 3 or arr.shape[2] < 2 or arr.dtype.kind != "f":
        return []
    flat = arr.reshape(-1, arr.shape[2]).astype(np.float64)
    flat = flat[np.isfinite(flat).all(axis=1)]
    if flat.shape[0] == 0:
        return []
    # softplus evidence is not shift-invariant (softmax is): probabilities or log-softmax
    # stored as logits give a map of wrong confidence, silently
    fix = (
        "uplam needs the raw network logits o before softmax (alpha = softplus(o) + 1, not "
        "shift-invariant); store those as 'logits', or Dirichlet parameters as 'alpha'"
    )
    low, high = float(flat.min()), float(flat.max())
    if low >= 0.0 and high <= 1.0 and np.abs(flat.sum(axis=1) - 1.0).max() <= _SUM_TOLERANCE:
        return [
            "'logits' look like probabilities (softmax output: every value in [0, 1] and each "
            f"pixel's channels sum to 1); {fix}"
        ]
    if high <= _MAX_LOG_PROBABILITY:
        lse = high + np.log(np.exp(flat - high).sum(axis=1))
        if np.abs(lse).max() <= _SUM_TOLERANCE:
            return [
                "'logits' look like log-probabilities (log-softmax output: every value <= 0 "
                f"and each pixel's logsumexp over the channels is 0); {fix}"
            ]
    return []


def _finite_pixels(values: np.ndarray) -> np.ndarray | None:
    """(H, W) bool: pixels whose channels are all finite; None when all pixels are (the
    common case, one pass over the array)."""
    if np.isfinite(values).all():
        return None
    return np.isfinite(values).all(axis=2)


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


@dataclass(frozen=True, eq=False, init=False)
class PerceptionImage:
    """Evidential panoptic perception of one image.

    alpha: (H, W, K) float32 Dirichlet parameters, each >= 1.
    instance: (H, W) int32 instance ids, 0 = none (only thing classes carry ids).
    valid: (H, W) bool; False marks void pixels (none of the K classes: no information) and,
        in an image made by :meth:`from_logits` or :meth:`from_evidence`, pixels whose values
        held NaN or inf (:attr:`non_finite_pixels` counts them).
    logits: optional (H, W, K) float32 raw logits o; kept when known because recovering
        them from float32 alpha loses precision for very negative logits. The log-odds
        baseline uses them when present.

    An image made by :meth:`from_logits` computes ``alpha`` from the logits when it is
    first read; :meth:`alpha_at` gives alpha at some pixels without converting the image
    (association reads a few percent of a camera's pixels).
    """

    # The fields, as `dataclasses.fields`, `replace` and `repr` see them; `alpha` is the
    # property below (its value lives in `_alpha`, None until an image made from logits
    # computes it).
    alpha: np.ndarray
    instance: np.ndarray
    valid: np.ndarray
    logits: np.ndarray | None = None
    # per instance (set with object.__setattr__); a ClassVar to stay out of the fields
    _alpha: ClassVar[np.ndarray | None] = None
    _non_finite_pixels: ClassVar[int] = 0

    def __init__(
        self,
        alpha: np.ndarray,
        instance: np.ndarray,
        valid: np.ndarray,
        logits: np.ndarray | None = None,
    ) -> None:
        arr = as_array(alpha, "alpha", (None, None, None), np.float32, shape_text="(H, W, K)")
        h, w, k = arr.shape
        if k < 1:
            raise ValueError("alpha: expected shape (H, W, K) with K >= 1, got K = 0")
        if not np.all(np.isfinite(arr)) or (arr.size and float(arr.min()) < 1.0):
            raise ValueError("alpha: Dirichlet parameters must be finite and >= 1")
        self._set_pixels(instance, valid, h, w)
        object.__setattr__(self, "_alpha", readonly(arr))
        if logits is not None:
            raw = as_array(logits, "logits", (h, w, k), np.float32, shape_text=f"({h}, {w}, {k})")
            object.__setattr__(self, "logits", readonly(raw))
        else:
            object.__setattr__(self, "logits", None)

    def _set_pixels(self, instance: np.ndarray, valid: np.ndarray, h: int, w: int) -> None:
        """Check and keep the (H, W) instance ids and validity mask."""
        inst = as_array(instance, "instance", (h, w), np.int32, shape_text=f"({h}, {w})")
        if inst.size and int(inst.min()) < 0:
            raise ValueError("instance: ids must be >= 0 (0 = no instance)")
        mask = as_array(valid, "valid", (h, w), np.bool_, shape_text=f"({h}, {w})")
        object.__setattr__(self, "instance", readonly(inst))
        object.__setattr__(self, "valid", readonly(mask))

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
        K class channels only. instance: (H, W) int ids or None (all 0). Pixels with a NaN or
        inf logit (in any channel, the void channel included) become invalid and their
        logits 0; :attr:`non_finite_pixels` counts them.
        """
        raw = as_array(logits, "logits", (None, None, None), np.float32, shape_text="(H, W, K)")
        h, w, _ = raw.shape
        finite = _finite_pixels(raw)
        if finite is not None:
            # a new array: the caller's buffer keeps its values
            raw = np.where(finite[:, :, None], raw, np.float32(0.0))
        # checked before the void channel's argmax is combined with it (a (1, W) mask broadcast)
        mask = (
            np.ones((h, w), dtype=bool)
            if valid is None
            else as_array(valid, "valid", (h, w), np.bool_, shape_text=f"({h}, {w})")
        )
        if finite is not None:
            mask = mask & finite
        if void_channel:
            if raw.shape[2] < 2:
                raise ValueError(
                    "logits: with void_channel=True expected shape (H, W, K + 1), K >= 1"
                )
            mask = mask & (np.argmax(raw, axis=2) != raw.shape[2] - 1)
            raw = raw[:, :, :-1]
        if raw.shape[2] < 1:
            raise ValueError("alpha: expected shape (H, W, K) with K >= 1, got K = 0")
        inst = np.zeros((h, w), np.int32) if instance is None else instance
        # alpha = softplus(o) + 1 of finite float32 logits (non-finite ones are 0 by now) is
        # finite and >= 1: nothing to check, and it is computed when read
        kept = np.ascontiguousarray(raw)
        if np.may_share_memory(kept, logits):
            # alpha is computed later from these values: the caller's buffer must not reach it
            kept = kept.copy()
        out = cls.__new__(cls)
        out._set_pixels(inst, mask, h, w)
        object.__setattr__(out, "logits", readonly(kept))
        object.__setattr__(out, "_alpha", None)
        object.__setattr__(out, "_non_finite_pixels", 0 if finite is None else int((~finite).sum()))
        return out

    @classmethod
    def from_evidence(
        cls,
        alpha: np.ndarray,
        instance: np.ndarray | None = None,
        valid: np.ndarray | None = None,
    ) -> PerceptionImage:
        """From Dirichlet parameters alpha (H, W, K) >= 1 directly. Pixels with a NaN or inf
        alpha (in any channel) become invalid and their alpha 1 (no evidence);
        :attr:`non_finite_pixels` counts them."""
        a = np.asarray(alpha)
        if a.ndim != 3:
            raise ValueError(f"alpha: expected shape (H, W, K), got {a.shape}")
        h, w, _ = a.shape
        inst = np.zeros((h, w), np.int32) if instance is None else instance
        mask = np.ones((h, w), dtype=bool) if valid is None else valid
        finite = _finite_pixels(a) if a.dtype.kind == "f" else None
        if finite is not None:
            # the mask is checked before it is combined (a (1, W) mask would broadcast)
            mask = as_array(mask, "valid", (h, w), np.bool_, shape_text=f"({h}, {w})") & finite
            a = np.where(finite[:, :, None], a, a.dtype.type(1.0))
        out = cls(alpha=a, instance=inst, valid=mask)
        if finite is not None:
            object.__setattr__(out, "_non_finite_pixels", int((~finite).sum()))
        return out

    # derived quantities -------------------------------------------------------------------
    @property  # type: ignore[no-redef]  # the `alpha` field is this property
    def alpha(self) -> np.ndarray:
        """(H, W, K) float32 Dirichlet parameters, read-only."""
        stored = self._alpha
        if stored is None:
            # computed once; two threads may both compute it, with the same values
            stored = readonly(_alpha_of_logits(self._logits()))
            object.__setattr__(self, "_alpha", stored)
        return stored

    def alpha_at(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """alpha at the pixels ``rows, cols``, (M, K) float32: ``alpha[rows, cols]``, from the
        logits of those pixels only when the image's alpha has not been computed."""
        if self._alpha is not None:
            return self._alpha[rows, cols]
        return _alpha_of_logits(self._logits()[rows, cols])

    def _logits(self) -> np.ndarray:
        if self.logits is None:  # an image holds alpha or logits (or both)
            raise RuntimeError("PerceptionImage without alpha or logits")
        return self.logits

    @property
    def non_finite_pixels(self) -> int:
        """Pixels that :meth:`from_logits` / :meth:`from_evidence` found NaN or inf in and made
        invalid (0 for an image made otherwise)."""
        return self._non_finite_pixels

    @property
    def height(self) -> int:
        return int(self.valid.shape[0])

    @property
    def width(self) -> int:
        return int(self.valid.shape[1])

    @property
    def num_classes(self) -> int:
        source = self._alpha if self._alpha is not None else self._logits()
        return int(source.shape[2])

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
