"""Particle weights: the local map placed at each particle's pose, compared with the global map
(SPEC 4). The work is done in Rust (``uplam._core.score_particles``, parallel over particles,
GIL released); this module holds the options and the typed result.

Definitions (sums are over *compared* cells: the local cell has a class and the global cell
under it, at ``floor(coordinate / resolution)``, is inside the window with a class; each cell
counts with weight ``w_j = 1 / max(u~_j, eps)`` of the local cell when ``use_uncertainty``,
else 1, in the intersection and in the union alike, so every IoU stays in [0, 1]):

- ``L_k``, ``G_k``, ``I_k``: weight of compared cells of class k in the local map, in the
  global map, in both; ``U_k = L_k + G_k - I_k``.
- ``miou`` = mean of ``I_k / U_k`` over classes with ``U_k > 0``; ``cosine`` = mean of
  ``I_k / sqrt(L_k G_k)`` over the same classes (the cosine similarity of the two class-k
  indicator vectors; pooled over classes it would equal the accuracy); ``accuracy`` =
  ``sum_k I_k / sum_k L_k``. Each is 0 when nothing is compared.
- Instances: each local instance ``l`` is matched to the global id ``m > 0`` with the largest
  vote, a vote being the weight of a compared cell of ``l`` whose global cell has the same
  class and id ``m`` (ties: smallest ``m``; several local instances may match one global).
  ``IoU_l = I / U`` with ``I`` = the winning vote and ``U`` = weight of compared cells of ``l``
  or ``m`` over the local map's footprint (``S_l``: every placed cell of ``l`` inside the
  window, void global cells included; ``G_m``: every placed local cell over a cell of ``m``).
  ``mIoU_L`` = mean over the matched local instances, 0 when none is matched
  (``instance_mean="matched"``, SPEC 4), or over every local instance inside the window
  (``"observed"``).
- Weight: ``w = exp(r m_K) + exp(r mIoU_L)`` (the full method), ``exp(r m_K)`` without the
  instance term, ``m_K (+ mIoU_L)`` without the regularizer. Scores are returned as ``ln w``.

Placement: column = ``floor(cos(yaw) x / res - sin(yaw) y / res + x_p / res - ix0)`` and
likewise for the row, i.e. the floor of the placed center's coordinate over the resolution,
evaluated in cell units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from uplam import _core
from uplam.config.models import LocalizationConfig
from uplam.localization.maps import GlobalMap, LocalMap

Metric = Literal["miou", "cosine", "accuracy"]


@dataclass(frozen=True)
class ScoringOptions:
    """Switches of the particle weight (the ablations of SPEC 4).

    metric: the class metric m_K; use_regularizer: ``exp(r m)`` instead of ``m``;
    regularizer_r: r; use_uncertainty: weight cells by ``1 / max(u~, uncertainty_eps)``;
    use_instances: add the instance term mIoU_L; instance_mean: ``"matched"`` averages
    mIoU_L over the matched local instances (SPEC 4), ``"observed"`` over every local instance
    with a cell inside the global window (unmatched ones count 0); min_overlap: a particle
    that compares fewer than this fraction of the local map's cells scores as if nothing
    matched (all metrics 0). 0 (the default, SPEC 4) judges a particle on whatever it
    compares; for global localization and kidnapping recovery, poses that put the local map
    mostly over cells without information otherwise win on a handful of matching cells.
    """

    metric: Metric = "miou"
    use_regularizer: bool = True
    regularizer_r: float = 10.0
    use_uncertainty: bool = True
    uncertainty_eps: float = 1e-3
    use_instances: bool = True
    instance_mean: Literal["matched", "observed"] = "matched"
    min_overlap: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_overlap <= 1.0:
            raise ValueError(f"min_overlap: must be in [0, 1], got {self.min_overlap}")
        if self.instance_mean not in ("matched", "observed"):
            raise ValueError(
                f"instance_mean: expected matched or observed, got {self.instance_mean!r}"
            )
        if self.metric not in ("miou", "cosine", "accuracy"):
            raise ValueError(f"metric: expected miou, cosine or accuracy, got {self.metric!r}")
        if not (np.isfinite(self.regularizer_r) and self.regularizer_r > 0):
            raise ValueError(f"regularizer_r: must be > 0, got {self.regularizer_r}")
        if not (np.isfinite(self.uncertainty_eps) and self.uncertainty_eps > 0):
            raise ValueError(f"uncertainty_eps: must be > 0, got {self.uncertainty_eps}")

    @classmethod
    def from_config(cls, config: LocalizationConfig) -> ScoringOptions:
        return cls(
            metric=config.weight_metric,
            use_regularizer=config.use_regularizer,
            regularizer_r=config.regularizer_r,
            use_uncertainty=config.use_uncertainty,
            uncertainty_eps=config.uncertainty_eps,
            use_instances=config.use_instances,
            instance_mean=config.instance_mean,
            min_overlap=config.min_overlap,
        )


@dataclass(frozen=True, eq=False)
class ParticleScores:
    """Per particle (P,): log_weights ``ln w`` (-inf for a zero weight) float64, class_scores
    m_K float64, instance_scores mIoU_L float64, compared_cells uint32, matched_instances
    uint32."""

    log_weights: np.ndarray
    class_scores: np.ndarray
    instance_scores: np.ndarray
    compared_cells: np.ndarray
    matched_instances: np.ndarray


def score_particles(
    particles: np.ndarray,
    global_map: GlobalMap,
    local_map: LocalMap,
    options: ScoringOptions | None = None,
) -> ParticleScores:
    """Score (P, 3) float64 particles (x, y, yaw; world frame, meters / radians).

    A particle with a non-finite pose gets ``ln w = -inf``. Raises ValueError when the maps'
    resolutions differ or the local map holds class ids the global map's taxonomy lacks.
    """
    opts = options or ScoringOptions()
    parts = np.ascontiguousarray(particles, dtype=np.float64)
    if parts.ndim != 2 or parts.shape[1] != 3:
        raise ValueError(f"particles: expected shape (P, 3), got {parts.shape}")
    local_map.check_against(global_map)
    log_w, cls_s, inst_s, compared, matched = _core.score_particles(
        particles=parts,
        local_xy=local_map.xy,
        local_classes=local_map.classes,
        local_uncertainty=local_map.uncertainty,
        local_instances=local_map.instances,
        metric=opts.metric,
        regularizer=opts.regularizer_r if opts.use_regularizer else None,
        use_uncertainty=opts.use_uncertainty,
        uncertainty_eps=opts.uncertainty_eps,
        use_instances=opts.use_instances,
        instance_mean=opts.instance_mean,
        **global_map.core_arguments(),
    )
    if opts.min_overlap > 0 and len(local_map):
        thin = compared < opts.min_overlap * len(local_map)
        if np.any(thin):
            log_w = log_w.copy()
            log_w[thin] = _log_weight_of_nothing(opts)
            cls_s = np.where(thin, 0.0, cls_s)
            inst_s = np.where(thin, 0.0, inst_s)
    return ParticleScores(log_w, cls_s, inst_s, compared, matched)


def _log_weight_of_nothing(opts: ScoringOptions) -> float:
    """ln w when every metric is 0."""
    if not opts.use_regularizer:
        return -np.inf
    return float(np.log(2.0)) if opts.use_instances else 0.0
