"""The particle filter of SPEC 4: motion update, map-matching weights, estimate, resampling.

State: (x, y, yaw) per particle in the map plane (meters, radians), world <- vehicle, with
normalized log weights. One step, as in the paper:

1. ``predict(delta)``: move every particle by the odometry increment with its own noise
   (:class:`~uplam.localization.motion.MotionModel`);
2. ``update(local_map)``: ``log w += ln score`` (scores from Rust,
   :func:`~uplam.localization.scoring.score_particles`), then normalize in log space;
3. ``estimate()``: weighted mean of the top ``top_fraction`` particles (before resampling, so
   the weights still discriminate);
4. ``resample()``: when ESS <= ``resample_ess_fraction`` * N (default 1.0: every step), with
   the configured method; weights become uniform.

Beyond the paper (both off by default): KLD-adaptive particle count
(:class:`~uplam.config.KldConfig`: the number drawn at each resampling follows Fox 2003, within
[min, max]) and random-particle injection (:class:`~uplam.config.InjectionConfig`, augmented
MCL) for recovery from kidnapping.

Degenerate inputs never crash: an empty local map, an update in which no particle compares a
single cell, or weights that are all zero / NaN leave the particles and weights as they were
(``degenerate_policy = "spread"`` also adds extra noise); each case is counted in
:class:`FilterStats` and logged. Non-finite odometry raises ValueError, or with
``on_invalid="skip"`` is counted and replaced by a zero increment with the spread noise.

Lost-track signal: a score is computed over the cells a particle *compares* (SPEC 4), so a
particle that puts the local map almost entirely off the mapped cells can score as well as a
tracking one on a handful of agreeing cells. Each :class:`UpdateInfo` therefore carries the
overlap (compared cells / local-map cells) of the best particle and its weighted mean over
the particles, and ``w_fast / w_slow``; updates whose weighted mean overlap is below
``low_overlap_fraction`` are counted (``FilterStats.low_overlap_updates``).

Random numbers come from one ``numpy.random.Generator`` (seeded from the config's ``seed``
unless one is passed); the Rust resampling draws from a PCG64 seeded from it, so the same seed
gives the same numbers.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from uplam import _core
from uplam._validation import as_integer, as_seed
from uplam.config.models import LocalizationConfig
from uplam.geometry.poses import wrap_angle
from uplam.localization.estimate import PoseEstimate, estimate_pose
from uplam.localization.maps import GlobalMap, LocalMap
from uplam.localization.motion import MotionModel
from uplam.localization.resampling import (
    draw_seed,
    effective_sample_size,
    normalized_weights,
    resample_indices,
)
from uplam.localization.scoring import ParticleScores, ScoringOptions, score_particles
from uplam.localization.windowed_map import WindowedGlobalMap

logger = logging.getLogger(__name__)

UpdateStatus = Literal["ok", "empty_local_map", "no_overlap", "degenerate"]
OnInvalid = Literal["raise", "skip"]

LOW_OVERLAP_FRACTION = LocalizationConfig().low_overlap_fraction
"""Default ``localization.low_overlap_fraction`` (0.5): an update whose particles compare, in
the weighted mean, less than half of the local map's cells with mapped cells is counted as
``low_overlap_updates``. Tracking inside the mapped area compares most of them (0.75-0.997 on
a simulated 60-frame drive in its own map); the share drops when the filter has left the map
(lost) or the vehicle has (an unmapped stretch, a local map reaching past the map's edge). A
filter lost *inside* the map (a few meters off along a road) keeps a high overlap: there, only
lower scores tell."""


@dataclass
class FilterStats:
    """Counters of one filter's life (all start at 0). ``steps`` counts full cycles run by
    :meth:`ParticleFilter.step` or the :class:`~uplam.localization.Localizer`; ``updates``,
    ``resamplings`` count those calls however they were made. ``low_overlap_updates`` counts
    the ``"ok"`` updates whose ``UpdateInfo.mean_overlap`` is below the filter's
    ``low_overlap_fraction`` (an update without any overlap is a ``no_overlap_updates``)."""

    steps: int = 0
    updates: int = 0
    resamplings: int = 0
    empty_local_maps: int = 0
    no_overlap_updates: int = 0
    degenerate_updates: int = 0
    nan_scores: int = 0
    low_overlap_updates: int = 0
    invalid_odometry: int = 0
    spread_events: int = 0
    injected_particles: int = 0

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(frozen=True)
class UpdateInfo:
    """What one weight update did: status, the effective sample size after it, the best
    particle's ``ln w`` and its class and instance scores (NaN when not scored).

    How much the scores can be trusted (fractions in [0, 1]): ``best_overlap``, the share of
    the local map's cells that the best particle compares with mapped cells (the scores are
    computed over those cells only, so a best class score of 1.0 on 0.1 % of the local map
    means nothing), and ``mean_overlap``, the same share averaged over the particles with
    their weights after the update. Both are 0.0 for ``"no_overlap"`` and NaN for
    ``"empty_local_map"`` and ``"degenerate"``. ``likelihood_ratio`` is ``w_fast / w_slow``
    (the exponential averages of the mean particle likelihood that drive random-particle
    injection, tracked whether injection is on or not): above 1 while the likelihood rises
    (a converging filter), below 1 when the frames have been explained worse for a while; a
    sudden loss need not lower it (docs/localization.md); NaN before the first scored update.
    """

    status: UpdateStatus
    ess: float
    best_log_weight: float
    best_class_score: float
    best_instance_score: float
    best_overlap: float = float("nan")
    mean_overlap: float = float("nan")
    likelihood_ratio: float = float("nan")


class ParticleFilter:
    """Monte-Carlo localization in a :class:`GlobalMap` or a windowed map
    (:class:`SparseGlobalMap`, :class:`TileStoreGlobalMap`).

    global_map: the map to localize in (a windowed map is scored through dense windows around
    the particles, with the same scores); config: the ``localization`` section (defaults of
    SPEC 4); rng: a ``numpy.random.Generator`` or an integer seed (default: ``config.seed``);
    low_overlap_fraction: an ``"ok"`` update whose weighted mean overlap
    (``UpdateInfo.mean_overlap``) is below it counts as ``stats.low_overlap_updates``
    (default: ``config.low_overlap_fraction``, 0.5; 0 counts none). It only counts: the weights
    are those of SPEC 4 whatever it is (``config.min_overlap`` is what changes the scores).
    Initialize with :meth:`initialize_gaussian` or :meth:`initialize_uniform` before stepping.
    ``last_update`` is the :class:`UpdateInfo` of the latest :meth:`update` (None before).
    """

    def __init__(
        self,
        global_map: GlobalMap | WindowedGlobalMap,
        config: LocalizationConfig | None = None,
        rng: np.random.Generator | int | None = None,
        *,
        low_overlap_fraction: float | None = None,
    ) -> None:
        if not isinstance(global_map, (GlobalMap, WindowedGlobalMap)):
            raise ValueError(
                "global_map: expected a uplam.localization.GlobalMap, SparseGlobalMap or "
                "TileStoreGlobalMap"
            )
        if config is not None and not isinstance(config, LocalizationConfig):
            raise ValueError(
                "config: expected the localization section (UplamConfig().localization), "
                f"got {type(config).__name__}"
            )
        self.config = config or LocalizationConfig()
        low = float(
            self.config.low_overlap_fraction
            if low_overlap_fraction is None
            else low_overlap_fraction
        )
        if not 0.0 <= low <= 1.0:  # also refuses NaN
            raise ValueError(f"low_overlap_fraction: must be in [0, 1], got {low_overlap_fraction}")
        self.low_overlap_fraction = low
        if self.config.injection.enabled and not _can_sample_cells(global_map):
            raise ValueError(
                "localization.injection: random particles are drawn from the map's cells, "
                f"which {type(global_map).__name__} cannot list (can_sample_cells is False); "
                "turn injection off or use a GlobalMap, SparseGlobalMap or TileStoreGlobalMap"
            )
        self.global_map = global_map
        self.options = ScoringOptions.from_config(self.config)
        self.motion = MotionModel.from_config(self.config.motion)
        self.rng = as_seed(self.config.seed if rng is None else rng, "rng")
        self.particles = np.zeros((0, 3))
        self.log_weights = np.zeros(0)
        self.stats = FilterStats()
        self.last_scores: ParticleScores | None = None
        self.last_update: UpdateInfo | None = None
        self._log_w_slow: float | None = None
        self._log_w_fast: float | None = None
        self._informative: np.ndarray | None = None
        self._injected: np.ndarray | None = None  # (P,) bool: injected at the last resampling
        self._warned: set[str] = set()

    # state ----------------------------------------------------------------------------------
    @property
    def num_particles(self) -> int:
        return int(self.particles.shape[0])

    @property
    def weights(self) -> np.ndarray:
        """(P,) normalized weights."""
        return normalized_weights(self.log_weights)

    def effective_sample_size(self) -> float:
        return effective_sample_size(self.log_weights)

    def set_particles(self, particles: np.ndarray, log_weights: np.ndarray | None = None) -> None:
        """Replace the particle set: (P, 3) float64 poses, optional (P,) log weights."""
        parts = np.array(particles, dtype=np.float64)
        if parts.ndim != 2 or parts.shape[1] != 3 or parts.shape[0] == 0:
            raise ValueError(f"particles: expected shape (P, 3) with P >= 1, got {parts.shape}")
        if not np.all(np.isfinite(parts)):
            raise ValueError("particles: contain NaN or inf")
        parts[:, 2] = wrap_angle(parts[:, 2])
        if log_weights is None:
            lw = np.full(parts.shape[0], -np.log(parts.shape[0]))
        else:
            lw = np.array(log_weights, dtype=np.float64)
            if lw.shape != (parts.shape[0],):
                raise ValueError(f"log_weights: expected shape ({parts.shape[0]},), got {lw.shape}")
            top = np.max(lw)
            if not np.isfinite(top):
                raise ValueError("log_weights: no finite weight")
            lw = lw - (top + np.log(np.sum(np.exp(lw - top))))
        self.particles, self.log_weights = parts, lw
        self._injected = None

    def initialize_gaussian(
        self,
        pose: tuple[float, float, float] | np.ndarray,
        sigma_xy_m: float | None = None,
        sigma_yaw_rad: float | None = None,
        num_particles: int | None = None,
    ) -> None:
        """Particles ~ N(pose, diag(sigma_xy^2, sigma_xy^2, sigma_yaw^2)) (defaults: config)."""
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"pose: expected finite (x, y, yaw), got {pose!r}")
        n = self._count(num_particles)
        sxy = self.config.init_sigma_xy_m if sigma_xy_m is None else float(sigma_xy_m)
        syaw = self.config.init_sigma_yaw_rad if sigma_yaw_rad is None else float(sigma_yaw_rad)
        if not (np.isfinite(sxy) and sxy >= 0 and np.isfinite(syaw) and syaw >= 0):
            raise ValueError(
                f"sigma_xy_m, sigma_yaw_rad: must be finite and >= 0, got {sxy}, {syaw}"
            )
        noise = self.rng.normal(size=(n, 3)) * np.array([sxy, sxy, syaw])
        self.set_particles(p + noise)
        self._reset_recovery()

    def initialize_uniform(
        self,
        region: tuple[float, float, float, float] | None = None,
        num_particles: int | None = None,
    ) -> None:
        """Global localization: positions uniform on the informative cells of the map
        (``region=None``) or uniform in the box ``(x_min, x_max, y_min, y_max)`` (meters);
        yaw uniform in [-pi, pi)."""
        n = self._count(num_particles)
        if region is None:
            self.set_particles(self._random_map_poses(n))
        else:
            x0, x1, y0, y1 = (float(v) for v in region)
            if not (np.isfinite([x0, x1, y0, y1]).all() and x0 <= x1 and y0 <= y1):
                raise ValueError(
                    f"region: expected finite x_min <= x_max, y_min <= y_max, got {region}"
                )
            xs = self.rng.uniform(x0, x1, n)
            ys = self.rng.uniform(y0, y1, n)
            self.set_particles(np.column_stack([xs, ys, self.rng.uniform(-np.pi, np.pi, n)]))
        self._reset_recovery()

    def _count(self, num_particles: int | None) -> int:
        if num_particles is None:
            return self.config.num_particles
        return as_integer(num_particles, "num_particles", minimum=1)

    def _require_particles(self) -> None:
        if self.num_particles == 0:
            raise RuntimeError(
                "the filter has no particles: call initialize_gaussian or initialize_uniform first"
            )

    def _reset_recovery(self) -> None:
        self._log_w_slow = None
        self._log_w_fast = None

    # motion ---------------------------------------------------------------------------------
    def predict(
        self, delta: np.ndarray | tuple[float, float, float], *, on_invalid: OnInvalid = "raise"
    ) -> bool:
        """Move the particles by the odometry increment ``delta = (dx, dy, dyaw)`` (vehicle
        frame of the previous pose; meters, radians) with per-particle noise.

        A non-finite increment (or one that would move particles beyond the float64 range)
        raises ValueError, or with ``on_invalid="skip"`` is counted
        (``stats.invalid_odometry``) and the particles only get the spread noise. Returns
        False when the increment was invalid.
        """
        _check_on_invalid(on_invalid)
        self._require_particles()
        d = np.asarray(delta, dtype=np.float64)
        if d.shape != (3,):
            raise ValueError(f"delta: expected (dx, dy, dyaw), got shape {d.shape}")
        if not np.all(np.isfinite(d)):
            return self._invalid_odometry(
                f"odometry increment is not finite: {d.tolist()}", on_invalid
            )
        with np.errstate(over="ignore", invalid="ignore"):  # checked just below
            moved = self.motion.apply(self.particles, d, self.rng)
        if not np.all(np.isfinite(moved)):
            reason = f"odometry increment {d.tolist()} moves particles beyond the float64 range"
            return self._invalid_odometry(reason, on_invalid)
        self.particles = moved
        return True

    def _invalid_odometry(self, reason: str, on_invalid: str) -> bool:
        """Raise, or with ``on_invalid="skip"`` count it and only spread the particles."""
        if on_invalid != "skip":
            raise ValueError(f"delta: {reason}")
        self.stats.invalid_odometry += 1
        self._note("invalid_odometry", f"{reason}: particles only spread")
        self._spread()
        return False

    def _spread(self) -> None:
        sigma = np.array(
            [
                self.config.spread_sigma_xy_m,
                self.config.spread_sigma_xy_m,
                self.config.spread_sigma_yaw_rad,
            ]
        )
        moved = self.particles + self.rng.normal(size=self.particles.shape) * sigma
        moved[:, 2] = wrap_angle(moved[:, 2])
        self.particles = moved
        self.stats.spread_events += 1

    # measurement ----------------------------------------------------------------------------
    def update(self, local_map: LocalMap) -> UpdateInfo:
        """Multiply the weights by the map-matching score of ``local_map`` (in log space); the
        returned info is also kept as ``last_update``."""
        info = self._update(local_map)
        self.last_update = info
        return info

    def _update(self, local_map: LocalMap) -> UpdateInfo:
        self._require_particles()
        if not isinstance(local_map, LocalMap):
            raise ValueError("local_map: expected a uplam.localization.LocalMap")
        self.stats.updates += 1
        if len(local_map) == 0:
            self.stats.empty_local_maps += 1
            self._note("empty_local_map", "empty local map: weights kept")
            return self._degenerate("empty_local_map")
        missing = np.setdiff1d(local_map.classes_present(), self.global_map.classes_present())
        if missing.size:
            self._note(
                "missing_classes",
                f"local map classes {missing.tolist()} do not occur in the global map; "
                "they only lower every particle's score",
            )
        scores = score_particles(
            self.particles, self._scoring_map(local_map), local_map, self.options
        )
        self.last_scores = scores
        ll = np.array(scores.log_weights, dtype=np.float64)
        nan = np.isnan(ll)
        if np.any(nan):
            self.stats.nan_scores += int(nan.sum())
            ll[nan] = -np.inf
        if not np.any(scores.compared_cells > 0):
            self.stats.no_overlap_updates += 1
            self._note("no_overlap", "no particle overlaps the global map: weights kept")
            return self._degenerate("no_overlap", overlap=0.0)
        new = self.log_weights + ll
        top = np.max(new)
        if not np.isfinite(top):
            self.stats.degenerate_updates += 1
            self._note("degenerate", "all particle weights are zero: weights kept")
            return self._degenerate("degenerate")
        self.log_weights = new - (top + np.log(np.sum(np.exp(new - top))))
        tracked = ll if self._injected is None or self._injected.all() else ll[~self._injected]
        self._track_likelihood(tracked)
        best = int(np.argmax(ll))
        overlap = scores.compared_cells / float(len(local_map))
        mean_overlap = float(np.sum(self.weights * overlap))
        if mean_overlap < self.low_overlap_fraction:
            self.stats.low_overlap_updates += 1
            self._note(
                "low_overlap",
                f"the particles compare {100 * mean_overlap:.1f} % of the local map's cells "
                f"(weighted mean, below low_overlap_fraction {self.low_overlap_fraction}): "
                "the filter is likely lost, or the vehicle is outside the mapped area",
            )
        return UpdateInfo(
            "ok",
            self.effective_sample_size(),
            float(ll[best]),
            float(scores.class_scores[best]),
            float(scores.instance_scores[best]),
            best_overlap=float(overlap[best]),
            mean_overlap=mean_overlap,
            likelihood_ratio=self._likelihood_ratio(),
        )

    def _degenerate(self, status: UpdateStatus, overlap: float = float("nan")) -> UpdateInfo:
        if self.config.degenerate_policy == "spread":
            self._spread()
        nan = float("nan")
        return UpdateInfo(
            status,
            self.effective_sample_size(),
            nan,
            nan,
            nan,
            best_overlap=overlap,
            mean_overlap=overlap,
            likelihood_ratio=self._likelihood_ratio(),
        )

    def _likelihood_ratio(self) -> float:
        """``w_fast / w_slow``; NaN before the averages start."""
        if self._log_w_slow is None or self._log_w_fast is None:
            return float("nan")
        with np.errstate(invalid="ignore"):  # -inf - -inf: nothing explained either way
            return float(np.exp(self._log_w_fast - self._log_w_slow))

    def _track_likelihood(self, ll: np.ndarray) -> None:
        """Exponential averages of the mean likelihood (log space), for injection.

        The mean is over the particles that were not injected at the last resampling: random
        particles score low, and counting them would keep the injection going by itself once
        it has started."""
        top = np.max(ll)
        if np.isfinite(top):
            log_mean = float(top + np.log(np.mean(np.exp(ll - top))))
        elif self._log_w_slow is None:
            return  # nothing to start the averages from yet
        else:
            log_mean = -np.inf  # no tracked particle explains the frame: mean likelihood 0
        if self._log_w_slow is None or self._log_w_fast is None:
            # Start both at the first measurement: no injection until the likelihood drops.
            self._log_w_slow = self._log_w_fast = log_mean
            return
        inj = self.config.injection
        self._log_w_slow = _log_ema(self._log_w_slow, log_mean, inj.alpha_slow)
        self._log_w_fast = _log_ema(self._log_w_fast, log_mean, inj.alpha_fast)

    def injection_probability(self) -> float:
        """``min(max_fraction, max(0, 1 - w_fast / w_slow))``; 0 when injection is off."""
        inj = self.config.injection
        if not inj.enabled or self._log_w_slow is None or self._log_w_fast is None:
            return 0.0
        ratio = float(np.exp(self._log_w_fast - self._log_w_slow))
        return float(min(inj.max_fraction, max(0.0, 1.0 - ratio)))

    # estimate and resampling ----------------------------------------------------------------
    def estimate(self) -> PoseEstimate:
        """Weighted mean of the top ``top_fraction`` particles (circular yaw), covariance."""
        self._require_particles()
        return estimate_pose(self.particles, self.weights, self.config.top_fraction)

    def resample(self, force: bool = False) -> bool:
        """Resample when ESS <= ``resample_ess_fraction`` * N (or ``force``); returns whether
        it did. KLD (if on) sets the new count; injection (if on) replaces a share of the
        drawn particles by random poses on the map."""
        self._require_particles()
        n = self.num_particles
        ess = self.effective_sample_size()
        if not force and ess > self.config.resample_ess_fraction * n * (1 + 1e-9):
            return False
        weights = self.weights
        if not np.all(np.isfinite(weights)):
            return False
        total = n
        kld = self.config.kld
        if kld.enabled:
            total, _ = _core.kld_sample_size(
                self.particles,
                weights,
                kld.bin_xy_m,
                kld.bin_yaw_rad,
                kld.epsilon,
                kld.z,
                kld.min_particles,
                kld.max_particles,
                draw_seed(self.rng),
            )
        inject = 0
        p_inject = self.injection_probability()
        if p_inject > 0 and self._num_informative() > 0:
            inject = int(self.rng.binomial(total, p_inject))
        idx = resample_indices(weights, total - inject, self.config.resampling, self.rng)
        parts = self.particles[idx]
        injected = np.zeros(total, dtype=bool)
        if inject:
            parts = np.vstack([parts, self._random_map_poses(inject)])
            injected[total - inject :] = True
            self.stats.injected_particles += inject
        self.particles = parts
        self.log_weights = np.full(total, -np.log(total))
        self._injected = injected
        self.stats.resamplings += 1
        return True

    def step(
        self,
        delta: np.ndarray | tuple[float, float, float] | None,
        local_map: LocalMap,
        *,
        on_invalid: OnInvalid = "raise",
    ) -> PoseEstimate:
        """predict (unless ``delta`` is None), update, estimate, resample; the estimate.

        on_invalid: as in :meth:`predict` (``"skip"``: a non-finite increment is counted and
        the step goes on with the spread noise; ``"raise"``: ValueError, nothing changed and
        the step not counted). The update's :class:`UpdateInfo` is ``last_update``.
        """
        _check_on_invalid(on_invalid)
        if delta is not None:
            self.predict(delta, on_invalid=on_invalid)
        self.update(local_map)
        estimate = self.estimate()
        self.resample()
        self.stats.steps += 1
        return estimate

    # helpers --------------------------------------------------------------------------------
    def _scoring_map(self, local_map: LocalMap) -> GlobalMap:
        """The dense map to score in: the global map itself, or a window of a sparse one that
        holds every cell the local map can land on from any particle."""
        if isinstance(self.global_map, GlobalMap):
            return self.global_map
        reach = local_map.reach_m()
        finite = self.particles[np.all(np.isfinite(self.particles), axis=1)]
        if finite.shape[0] == 0:  # every particle scores -inf; any window does
            finite = np.zeros((1, 3))
        lo, hi = finite[:, :2].min(axis=0), finite[:, :2].max(axis=0)
        return self.global_map.window_covering(
            lo[0] - reach, lo[1] - reach, hi[0] + reach, hi[1] + reach
        )

    def _by_rank(self) -> WindowedGlobalMap | None:
        """The map when it finds informative cells by rank (a tile store, a sparse map), else
        None."""
        m = self.global_map
        return m if isinstance(m, WindowedGlobalMap) and m.centers_by_rank else None

    def _informative_cells(self) -> np.ndarray:
        if self._informative is None:
            self._informative = self.global_map.informative_cells()
        return self._informative

    def _num_informative(self) -> int:
        m = self._by_rank()
        if m is not None:
            return m.num_informative_cells()
        return int(self._informative_cells().shape[0])

    def _centers_of(self, ranks: np.ndarray) -> np.ndarray:
        m = self._by_rank()
        if m is not None:
            return m.informative_centers(ranks)
        return self._informative_cells()[ranks]

    def _random_map_poses(self, n: int) -> np.ndarray:
        """n poses uniform on the informative cells of the map, yaw uniform in [-pi, pi).

        Draws a rank among the N informative cells (sorted by (iy, ix)) per pose, then a
        position uniform in its cell and a yaw: the map lists the centers of the drawn ranks
        (a dense map from its list of all cells, kept by the filter; a sparse map from its
        sorted cell keys; a tile store from its census of observed cells per tile row)."""
        count = self._num_informative()
        if count == 0:
            raise ValueError("the global map has no informative cell to place particles on")
        pick = self._centers_of(self.rng.integers(0, count, n))
        r = self.global_map.resolution
        xy = pick + self.rng.uniform(-0.5 * r, 0.5 * r, size=(n, 2))
        return np.column_stack([xy, self.rng.uniform(-np.pi, np.pi, n)])

    def _note(self, kind: str, message: str) -> None:
        # The first occurrence of each kind is a warning, repeats are debug messages: a long
        # drive through an unmapped stretch must not flood the log.
        if kind in self._warned:
            logger.debug(message)
        else:
            self._warned.add(kind)
            logger.warning(
                "%s (further occurrences are counted in FilterStats)",
                message,
                extra={"filter_note": kind},
            )


def _check_on_invalid(on_invalid: str) -> None:
    if on_invalid not in ("raise", "skip"):
        raise ValueError(f"on_invalid: expected 'raise' or 'skip', got {on_invalid!r}")


def _can_sample_cells(global_map: GlobalMap | WindowedGlobalMap) -> bool:
    return isinstance(global_map, GlobalMap) or global_map.can_sample_cells


def _log_ema(log_avg: float, log_value: float, alpha: float) -> float:
    """ln((1 - alpha) e^log_avg + alpha e^log_value)."""
    return float(np.logaddexp(np.log1p(-alpha) + log_avg, np.log(alpha) + log_value))
