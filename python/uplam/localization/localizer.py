"""Localize a whole dataset in a global map: one :class:`ParticleFilter` per seed, stepped in
lockstep so that each frame's local map is built once.

Per frame ``i``: the local map (``uplam.mapping.build_local_map`` of the frame and its
perception, as :class:`LocalMap`, unless a ``local_maps`` callable is given); then for every
seed: predict with the odometry increment ``i-1 -> i`` (frame 0: none), update, estimate,
resample. The initial pose is the dataset's first reference pose (or ``initial_pose``) plus
``localization.init_offset`` in its own frame; ``init_mode = "uniform"`` starts globally.

Odometry: simulated from the reference poses (SPEC 5, ``odometry.relative_sigma``), or given
as increments. Seeds: run ``s`` seeds its filter with ``[localization.seed, s]`` and its
odometry noise with ``[odometry.seed, s]`` (``numpy.random.SeedSequence`` entropy), so runs
differ in both the odometry noise and the particles' own noise, and the same seed repeats a run.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from tqdm.auto import tqdm

from uplam._validation import as_pose
from uplam.config.models import LocalizationConfig, UplamConfig
from uplam.data.dataset import Dataset, check_taxonomy, gt_poses
from uplam.data.frame import Frame
from uplam.data.perception_image import PerceptionImage
from uplam.geometry.poses import compose_se2, se2_from_se3
from uplam.localization.errors import ErrorSummary, FrameErrors, frame_errors, summarize
from uplam.localization.filter import FilterStats, ParticleFilter
from uplam.localization.maps import GlobalMap, LocalMap
from uplam.localization.odometry import Odometry, simulate_odometry
from uplam.localization.windowed_map import WindowedGlobalMap

logger = logging.getLogger(__name__)

LocalMapSource = Callable[[Frame], LocalMap]
PerceptionSource = Callable[[Frame], Mapping[str, PerceptionImage]]


@dataclass(eq=False)
class LocalizationRun:
    """The result of one seed over a dataset of N frames.

    estimates: (N, 3) float64 (x, y, yaw); covariances: (N, 3, 3); timestamps: (N,) seconds;
    ground_truth: (N, 3) or None; errors / summary: per-frame errors and their MAE / RMSE
    (None without ground truth); step_ms: (N,) wall time of each filter step (predict, update,
    estimate, resample; the local map build excluded); particle_counts: (N,) particles after
    each step; statuses: update status per frame; stats: the filter's counters;
    best_overlaps / mean_overlaps: (N,) float64 per frame, the share of the local map's cells
    compared with mapped cells by the best particle / on average over the particles with
    their weights (``UpdateInfo.best_overlap``, ``mean_overlap``; a low share means the scores
    rest on few cells: lost, or off the map); None in a run made without them.
    """

    seed: int
    estimates: np.ndarray
    covariances: np.ndarray
    timestamps: np.ndarray
    ground_truth: np.ndarray | None
    step_ms: np.ndarray
    particle_counts: np.ndarray
    statuses: list[str]
    stats: FilterStats
    errors: FrameErrors | None = None
    summary: ErrorSummary | None = None
    extra: dict[str, object] = field(default_factory=dict)
    best_overlaps: np.ndarray | None = None
    mean_overlaps: np.ndarray | None = None

    def poses(self) -> np.ndarray:
        """(N, 4, 4) float64 estimated poses world <- vehicle (z = 0, no roll / pitch)."""
        n = self.estimates.shape[0]
        out = np.tile(np.eye(4), (n, 1, 1))
        c, s = np.cos(self.estimates[:, 2]), np.sin(self.estimates[:, 2])
        out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
        out[:, 0, 3], out[:, 1, 3] = self.estimates[:, 0], self.estimates[:, 1]
        return out


def check_random_poses(
    global_map: GlobalMap | WindowedGlobalMap, config: LocalizationConfig
) -> None:
    """Raise ValueError when ``config`` places particles on all of the map's cells (uniform
    start, injection) and ``global_map`` cannot list them (a windowed map whose
    ``can_sample_cells`` is False; the maps of uplam all can)."""
    if isinstance(global_map, GlobalMap) or global_map.can_sample_cells:
        return
    wanted = [
        name
        for name, on in (
            ("localization.init_mode=uniform", config.init_mode == "uniform"),
            ("localization.injection.enabled", config.injection.enabled),
        )
        if on
    ]
    if wanted:
        raise ValueError(
            f"{', '.join(wanted)}: random poses on the map need a list of its cells, which "
            f"{type(global_map).__name__} cannot give (can_sample_cells is False); start from "
            "a pose, or use a GlobalMap, SparseGlobalMap or TileStoreGlobalMap"
        )


class Localizer:
    """Runs the particle filter over a dataset.

    global_map: the map to localize in (dense, or a windowed map: :class:`SparseGlobalMap` for
    maps whose bounding box is far larger than their cells, :class:`TileStoreGlobalMap` for a
    tile store; the same results); config: the full
    configuration (``localization``, ``odometry``, ``mapping`` sections); local_maps: optional
    ``frame -> LocalMap`` (default: ``uplam.mapping.build_local_map`` with ``perception``, then
    ``LocalMap.from_panoptic_map(..., config.mapping.method)``); perception: optional
    ``frame -> {camera: PerceptionImage}`` (default: the frame's precomputed perception).
    """

    def __init__(
        self,
        global_map: GlobalMap | WindowedGlobalMap,
        config: UplamConfig | None = None,
        *,
        local_maps: LocalMapSource | None = None,
        perception: PerceptionSource | None = None,
    ) -> None:
        if not isinstance(global_map, (GlobalMap, WindowedGlobalMap)):
            raise ValueError(
                "global_map: expected a uplam.localization.GlobalMap, SparseGlobalMap or "
                "TileStoreGlobalMap"
            )
        if config is not None and not isinstance(config, UplamConfig):
            raise ValueError(
                f"config: expected a UplamConfig (all sections), got {type(config).__name__}"
            )
        self.global_map = global_map
        self.config = config or UplamConfig()
        if global_map.classes_present().size == 0:
            raise ValueError("global_map: has no cell with a class; there is nothing to match")
        taxonomy = self.config.taxonomy()
        if global_map.num_classes != taxonomy.num_classes:
            raise ValueError(
                f"global_map: {global_map.num_classes} classes, the configuration has "
                f"{taxonomy.num_classes} ({', '.join(taxonomy.names)}); use the configuration "
                "the map was built with (e.g. --config with its config.yaml)"
            )
        for name, source in (("local_maps", local_maps), ("perception", perception)):
            if source is not None and not callable(source):
                raise ValueError(
                    f"{name}: expected a callable taking a Frame, got {type(source).__name__}"
                )
        # the filters would refuse it only once the run has started
        check_random_poses(global_map, self.config.localization)
        self._local_maps = local_maps
        self._perception = perception

    def local_map(self, frame: Frame) -> LocalMap:
        """The local map of ``frame`` in the vehicle frame."""
        if self._local_maps is not None:
            return self._local_maps(frame)
        from uplam.mapping import build_local_map  # the mapping stack loads only when used

        per = self._perception(frame) if self._perception is not None else None
        pm = build_local_map(frame, per, self.config)
        return LocalMap.from_panoptic_map(pm, self.config.mapping.method)

    def run(
        self,
        dataset: Dataset,
        seeds: Sequence[int] = (0,),
        *,
        initial_pose: np.ndarray | Sequence[float] | None = None,
        odometry: Odometry | np.ndarray | None = None,
        reference_poses: np.ndarray | None = None,
        progress: bool = True,
    ) -> list[LocalizationRun]:
        """Localize every frame of ``dataset`` once per seed; one :class:`LocalizationRun` each.

        reference_poses: (N, 4, 4) float64 world <- vehicle poses to simulate odometry from and
        to measure errors against; default: the dataset's ``gt_poses`` (for a drive without
        them, e.g. LiDAR-odometry poses; errors are then relative to that reference).
        initial_pose: (x, y, yaw) or (4, 4); default: the first reference pose.
        odometry: an :class:`Odometry` or (N-1, 3) increments used for every seed; default:
        simulated from the reference poses per seed. Raises ValueError when neither the
        dataset nor the arguments provide what is needed.
        """
        n = len(dataset)
        if n == 0:
            raise ValueError("dataset: has no frames")
        check_taxonomy(dataset, self.config.taxonomy(), "dataset")
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError("seeds: need at least one seed")
        if min(seeds) < 0:
            raise ValueError(f"seeds: must be >= 0, got {min(seeds)}")
        loc = self.config.localization
        if reference_poses is None:
            reference = gt_poses(dataset)
        else:
            reference = np.asarray(reference_poses, dtype=np.float64)
            if reference.shape != (n, 4, 4):
                raise ValueError(
                    f"reference_poses: expected shape ({n}, 4, 4), got {reference.shape}"
                )
            for i, pose in enumerate(reference):
                as_pose(pose, f"reference_poses[{i}]")
        gt = se2_from_se3(reference) if reference is not None else None
        increments = self._increments(n, seeds, reference, odometry)
        start = self._initial_pose(initial_pose, gt)
        filters = []
        for s in seeds:
            pf = ParticleFilter(self.global_map, loc, rng=np.random.default_rng([loc.seed, s]))
            if loc.init_mode == "uniform":
                pf.initialize_uniform()
            else:
                if start is None:
                    raise ValueError(
                        "no initial pose: the dataset has no reference poses; pass "
                        "initial_pose or set localization.init_mode=uniform"
                    )
                pf.initialize_gaussian(start)
            filters.append(pf)

        est = np.zeros((len(seeds), n, 3))
        cov = np.zeros((len(seeds), n, 3, 3))
        step_ms = np.zeros((len(seeds), n))
        counts = np.zeros((len(seeds), n), dtype=np.int64)
        overlaps = np.zeros((len(seeds), n, 2))  # best, weighted mean
        statuses: list[list[str]] = [[] for _ in seeds]
        stamps = np.zeros(n)
        # no tqdm object without a bar: constructing one starts tqdm's monitor thread
        frames = tqdm(range(n), desc="localize", unit="frame") if progress else range(n)
        for i in frames:
            frame = dataset[i]
            stamps[i] = frame.timestamp
            local = self.local_map(frame)
            for k, pf in enumerate(filters):
                t0 = time.perf_counter()
                e = pf.step(increments[k][i - 1] if i > 0 else None, local, on_invalid="skip")
                step_ms[k, i] = (time.perf_counter() - t0) * 1e3
                info = pf.last_update
                assert info is not None  # step() always updates
                est[k, i], cov[k, i] = e.pose, e.covariance
                counts[k, i] = pf.num_particles
                statuses[k].append(info.status)
                overlaps[k, i] = info.best_overlap, info.mean_overlap

        runs = []
        for k, s in enumerate(seeds):
            run = LocalizationRun(
                seed=s,
                estimates=est[k],
                covariances=cov[k],
                timestamps=stamps,
                ground_truth=gt,
                step_ms=step_ms[k],
                particle_counts=counts[k],
                statuses=statuses[k],
                stats=filters[k].stats,
                best_overlaps=overlaps[k, :, 0],
                mean_overlaps=overlaps[k, :, 1],
            )
            if gt is not None:
                run.errors = frame_errors(est[k], gt)
                run.summary = summarize(run.errors)
            runs.append(run)
        return runs

    def _increments(
        self,
        n: int,
        seeds: Sequence[int],
        reference: np.ndarray | None,
        odometry: Odometry | np.ndarray | None,
    ) -> list[np.ndarray]:
        if odometry is not None:
            inc = odometry.increments if isinstance(odometry, Odometry) else np.asarray(odometry)
            inc = np.asarray(inc, dtype=np.float64)
            if inc.shape != (n - 1, 3):
                raise ValueError(f"odometry: expected {n - 1} increments (N-1, 3), got {inc.shape}")
            return [inc for _ in seeds]
        if reference is None:
            if n == 1:
                return [np.zeros((0, 3)) for _ in seeds]
            raise ValueError(
                "no odometry: the dataset has no reference poses to simulate it from; pass "
                "odometry increments"
            )
        sigma = self.config.odometry.relative_sigma
        base = self.config.odometry.seed
        return [
            simulate_odometry(reference, None, sigma, np.random.default_rng([base, s])).increments
            for s in seeds
        ]

    def _initial_pose(
        self, initial_pose: np.ndarray | Sequence[float] | None, gt: np.ndarray | None
    ) -> np.ndarray | None:
        if initial_pose is not None:
            p = np.asarray(initial_pose, dtype=np.float64)
            p = se2_from_se3(p) if p.shape == (4, 4) else p
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise ValueError(f"initial_pose: expected finite (x, y, yaw) or (4, 4), got {p}")
        elif gt is not None:
            p = gt[0]
        else:
            return None
        offset = np.asarray(self.config.localization.init_offset, dtype=np.float64)
        return compose_se2(p, offset)
