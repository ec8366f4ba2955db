"""Pixel-level perception metrics against label images (the paper's Table II): IoU, PQ, SQ, RQ
per class, and the uECE of the per-pixel uncertainty u = K / S.

Accumulated over images (dataset-level, as the COCO / Cityscapes evaluations do): IoU_k sums
intersections and unions of all images; PQ sums the matched IoUs and the TP / FP / FN counts
of all images.

Segments (Kirillov et al. 2019, COCO panoptic rules):

- a *stuff* class forms one segment per image: all its pixels;
- a *thing* class forms one segment per (instance id, class): the pixels with that instance id
  predicted (or labelled) as that class. Thing pixels with instance id 0 belong to no segment;
- a predicted and a ground-truth segment of the same class match when IoU > ``match_iou``
  (0.5, which makes matches unique); the union leaves out predicted pixels on ``void``
  (unlabelled) ground truth; an unmatched predicted segment with more than half of its pixels
  on void is ignored, not counted as a false positive.

Ground-truth ``VOID_ID`` is *labelled* background (sky, buildings, sidewalk: none of the K
classes): a class predicted there is a false positive, as in the BEV metrics. Only pixels in
the optional ``void`` mask are unlabelled. A pixel predicted ``VOID_ID`` (the network's "no
class") predicts no class: it is never a true or false positive, and calibration (uECE) is
measured over the pixels that predict a class (correct = the class equals the label).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uplam.classes import VOID_ID, ClassTaxonomy
from uplam.data.perception_image import PerceptionImage
from uplam.evaluation.calibration import CalibrationCurve

_INSTANCE_SHIFT = 8
"""Segment code = (instance id << 8) | class + 1; 0 = no segment (classes < 255)."""


@dataclass(frozen=True)
class PerceptionScores:
    """Per-class IoU, PQ, SQ, RQ (fractions; NaN where a class never occurs) and the pixel
    calibration; ``images`` evaluated, ``pixels`` that predicted a class."""

    taxonomy: ClassTaxonomy
    iou: tuple[float, ...]
    pq: tuple[float, ...]
    sq: tuple[float, ...]
    rq: tuple[float, ...]
    tp: tuple[int, ...]
    fp: tuple[int, ...]
    fn: tuple[int, ...]
    calibration: CalibrationCurve
    images: int
    pixels: int

    @property
    def miou(self) -> float:
        vals = [v for v in self.iou if not np.isnan(v)]
        return float(np.mean(vals)) if vals else float("nan")

    def to_dict(self) -> dict[str, Any]:
        """IoU / PQ / SQ / RQ / uECE in percent, per class name."""
        names = self.taxonomy.names

        def pct(v: float) -> float | None:
            return None if np.isnan(v) else round(100.0 * float(v), 4)

        def per_class(values: tuple[float, ...]) -> dict[str, float | None]:
            return {names[k]: pct(values[k]) for k in range(len(names))}

        return {
            "iou": per_class(self.iou),
            "miou": pct(self.miou),
            "pq": per_class(self.pq),
            "sq": per_class(self.sq),
            "rq": per_class(self.rq),
            "uece": pct(self.calibration.uece),
            "uece_bins": self.calibration.num_bins,
            "segments": {
                names[k]: {"tp": self.tp[k], "fp": self.fp[k], "fn": self.fn[k]}
                for k in range(len(names))
            },
            "images": self.images,
            "pixels": self.pixels,
        }


def _segment_codes(classes: np.ndarray, instances: np.ndarray, things: np.ndarray) -> np.ndarray:
    """(H, W) int64 segment code per pixel (0 = none), see ``_INSTANCE_SHIFT``."""
    cls = classes.astype(np.int64)
    codes = np.where(classes == VOID_ID, 0, cls + 1)
    is_thing = things[np.minimum(cls, things.shape[0] - 1)] & (classes != VOID_ID)
    inst = instances.astype(np.int64)
    return np.where(is_thing, np.where(inst > 0, (inst << _INSTANCE_SHIFT) | (cls + 1), 0), codes)


def _pair_counts(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct (a, b) pairs of two (N,) int64 arrays of codes >= 0, sorted as rows, and
    their counts: ``np.unique(np.stack([a, b], 1), axis=0, return_counts=True)``. One int64
    key a * base + b sorts about a hundred times faster than rows; when the key could
    overflow, rows."""
    if a.size == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    base = int(b.max()) + 1
    if int(a.max()) >= (np.iinfo(np.int64).max - base) // base:
        return np.unique(np.stack([a, b], axis=1), axis=0, return_counts=True)
    keys, counts = np.unique(a * base + b, return_counts=True)
    return np.stack([keys // base, keys % base], axis=1), counts


@dataclass
class PerceptionEvaluator:
    """Accumulates :class:`PerceptionScores` over images; :meth:`add` one image at a time."""

    taxonomy: ClassTaxonomy
    uece_bins: int = 10
    match_iou: float = 0.5
    _inter: np.ndarray = field(init=False, repr=False)
    _union: np.ndarray = field(init=False, repr=False)
    _iou_sum: np.ndarray = field(init=False, repr=False)
    _tp: np.ndarray = field(init=False, repr=False)
    _fp: np.ndarray = field(init=False, repr=False)
    _fn: np.ndarray = field(init=False, repr=False)
    _calib_counts: np.ndarray = field(init=False, repr=False)
    _calib_u: np.ndarray = field(init=False, repr=False)
    _calib_correct: np.ndarray = field(init=False, repr=False)
    _images: int = field(init=False, default=0, repr=False)

    def __post_init__(self) -> None:
        if self.uece_bins < 1:
            raise ValueError(f"uece_bins: expected >= 1, got {self.uece_bins}")
        if not 0.0 < self.match_iou < 1.0:
            raise ValueError(f"match_iou: expected in (0, 1), got {self.match_iou}")
        k = self.taxonomy.num_classes
        self._inter = np.zeros(k, np.int64)
        self._union = np.zeros(k, np.int64)
        self._iou_sum = np.zeros(k)
        self._tp = np.zeros(k, np.int64)
        self._fp = np.zeros(k, np.int64)
        self._fn = np.zeros(k, np.int64)
        self._calib_counts = np.zeros(self.uece_bins, np.int64)
        self._calib_u = np.zeros(self.uece_bins)
        self._calib_correct = np.zeros(self.uece_bins)
        self._things = np.zeros(k, bool)
        self._things[list(self.taxonomy.thing_ids)] = True

    def add_perception(
        self,
        perception: PerceptionImage,
        gt_classes: np.ndarray,
        gt_instances: np.ndarray,
        void: np.ndarray | None = None,
    ) -> None:
        """Score one :class:`PerceptionImage` (argmax classes, instance ids, u = K / S)."""
        self.add(
            perception.class_map(),
            perception.instance,
            perception.uncertainty,
            gt_classes,
            gt_instances,
            void,
        )

    def add(
        self,
        classes: np.ndarray,
        instances: np.ndarray,
        uncertainty: np.ndarray | None,
        gt_classes: np.ndarray,
        gt_instances: np.ndarray,
        void: np.ndarray | None = None,
    ) -> None:
        """One image: predicted ``classes`` (H, W) uint8 (``VOID_ID`` = no class),
        ``instances`` (H, W) int (0 = none), ``uncertainty`` (H, W) u in [0, 1] or None (no
        calibration for this image); ground truth ``gt_classes`` (H, W) uint8 (``VOID_ID`` =
        labelled background), ``gt_instances`` (H, W) int; ``void`` (H, W) bool: unlabelled
        pixels, left out of everything."""
        pred = np.asarray(classes)
        shape = pred.shape
        arrays = {"instances": instances, "gt_classes": gt_classes, "gt_instances": gt_instances}
        if uncertainty is not None:
            arrays["uncertainty"] = uncertainty
        if void is not None:
            arrays["void"] = void
        for name, arr in arrays.items():
            if np.shape(arr) != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {np.shape(arr)}")
        if pred.ndim != 2:
            raise ValueError(f"classes: expected shape (H, W), got {shape}")
        k = self.taxonomy.num_classes
        gt = np.asarray(gt_classes)
        for name, arr in (("classes", pred), ("gt_classes", gt)):
            bad = (arr >= k) & (arr != VOID_ID)
            if np.any(bad):
                raise ValueError(f"{name}: class ids must be < {k} or VOID_ID ({VOID_ID})")
        inst_p = np.asarray(instances)
        inst_g = np.asarray(gt_instances)
        if np.any(inst_p < 0) or np.any(inst_g < 0):
            raise ValueError("instances, gt_instances: ids must be >= 0 (0 = none)")
        labelled = np.ones(shape, bool) if void is None else ~np.asarray(void, dtype=bool)

        # semantic IoU over labelled pixels
        p, g = pred[labelled], gt[labelled]
        for c in range(k):
            pc, gc = p == c, g == c
            self._inter[c] += int(np.count_nonzero(pc & gc))
            self._union[c] += int(np.count_nonzero(pc | gc))

        # calibration over labelled pixels that predict a class
        if uncertainty is not None:
            u = np.asarray(uncertainty, dtype=np.float64)
            has_class = labelled & (pred != VOID_ID)
            uu = u[has_class]
            if uu.size and (not np.all(np.isfinite(uu)) or uu.min() < 0.0 or uu.max() > 1.0):
                raise ValueError("uncertainty: values must be finite and in [0, 1]")
            correct = pred[has_class] == gt[has_class]
            idx = np.minimum((uu * self.uece_bins).astype(np.int64), self.uece_bins - 1)
            self._calib_counts += np.bincount(idx, minlength=self.uece_bins)
            self._calib_u += np.bincount(idx, weights=uu, minlength=self.uece_bins)
            self._calib_correct += np.bincount(
                idx, weights=correct.astype(np.float64), minlength=self.uece_bins
            )

        self._panoptic(pred, inst_p, gt, inst_g, labelled)
        self._images += 1

    def _panoptic(
        self,
        pred: np.ndarray,
        inst_p: np.ndarray,
        gt: np.ndarray,
        inst_g: np.ndarray,
        labelled: np.ndarray,
    ) -> None:
        pc = _segment_codes(pred, inst_p, self._things).ravel()
        gc = np.where(labelled, _segment_codes(gt, inst_g, self._things), 0).ravel()
        void = ~labelled.ravel()
        p_ids, p_area = np.unique(pc, return_counts=True)
        p_void_ids, p_void_area = np.unique(pc[void], return_counts=True)
        g_ids, g_area = np.unique(gc, return_counts=True)
        pred_area = dict(zip(p_ids.tolist(), p_area.tolist(), strict=True))
        pred_void = dict(zip(p_void_ids.tolist(), p_void_area.tolist(), strict=True))
        gt_area = dict(zip(g_ids.tolist(), g_area.tolist(), strict=True))
        both = (pc > 0) & (gc > 0)
        pairs, inter = _pair_counts(pc[both], gc[both])
        mask = (1 << _INSTANCE_SHIFT) - 1
        matched_p: set[int] = set()
        matched_g: set[int] = set()
        for (ps, gs), n in zip(pairs.tolist(), inter.tolist(), strict=True):
            if (ps & mask) != (gs & mask):
                continue  # different classes never match
            union = pred_area[ps] - pred_void.get(ps, 0) + gt_area[gs] - n
            iou = n / union if union > 0 else 0.0
            if iou > self.match_iou:
                c = (ps & mask) - 1
                self._tp[c] += 1
                self._iou_sum[c] += iou
                matched_p.add(ps)
                matched_g.add(gs)
        for ps, area in pred_area.items():
            if ps == 0 or ps in matched_p:
                continue
            if pred_void.get(ps, 0) > 0.5 * area:
                continue  # mostly on unlabelled pixels: ignored (COCO)
            self._fp[(ps & mask) - 1] += 1
        for gs in gt_area:
            if gs != 0 and gs not in matched_g:
                self._fn[(gs & mask) - 1] += 1

    def result(self) -> PerceptionScores:
        """The scores over every image added so far."""
        k = self.taxonomy.num_classes
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = np.where(self._union > 0, self._inter / np.maximum(self._union, 1), np.nan)
        denom = self._tp + 0.5 * self._fp + 0.5 * self._fn
        pq = np.where(denom > 0, self._iou_sum / np.maximum(denom, 1e-300), np.nan)
        sq = np.where(
            self._tp > 0, self._iou_sum / np.maximum(self._tp, 1), np.where(denom > 0, 0.0, np.nan)
        )
        rq = np.where(denom > 0, self._tp / np.maximum(denom, 1e-300), np.nan)
        n = int(self._calib_counts.sum())
        with np.errstate(invalid="ignore", divide="ignore"):
            counts = self._calib_counts
            mean_u = np.where(counts > 0, self._calib_u / np.maximum(counts, 1), np.nan)
            acc = np.where(counts > 0, self._calib_correct / np.maximum(counts, 1), np.nan)
        if n:
            gap = np.abs((1.0 - acc) - mean_u)
            value = float(np.sum(np.where(counts > 0, counts / n * gap, 0.0)))
        else:
            value = float("nan")
        curve = CalibrationCurve(
            np.linspace(0.0, 1.0, self.uece_bins + 1), counts.copy(), mean_u, acc, value
        )

        def tup(a: np.ndarray) -> tuple[float, ...]:
            return tuple(float(v) for v in a[:k])

        return PerceptionScores(
            taxonomy=self.taxonomy,
            iou=tup(iou),
            pq=tup(pq),
            sq=tup(sq),
            rq=tup(rq),
            tp=tuple(int(v) for v in self._tp),
            fp=tuple(int(v) for v in self._fp),
            fn=tuple(int(v) for v in self._fn),
            calibration=curve,
            images=self._images,
            pixels=n,
        )
