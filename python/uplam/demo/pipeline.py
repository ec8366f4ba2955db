"""The computation of ``uplam demo``: two passes through one synthetic town, maps, metrics,
localization variants over seeds.

1. **Mapping drive**: ``SyntheticDrive(config.simulation)``. Every frame is integrated into
   one :class:`~uplam.mapping.MapBuilder` (one pass updates all three aggregators), and every
   ``demo.perception_every``-th frame's perception is scored against its label image
   (Table II).
2. **Mapping metrics** (Table III): :func:`uplam.evaluation.evaluate_map` of each aggregator
   against the drive's ground-truth BEV map.
3. **Localization drive**: the same town and route with fresh sensor noise, sampled
   ``demo.localization_time_offset_s`` later (``uplam.config.demo``). Each frame's local map
   is built once and kept; frames are kept as stubs (no points, no images) so that the
   sensors are simulated once, whatever the number of variants and seeds.
4. **Localization** (Tables IV-VI): every distinct variant configuration
   (:mod:`uplam.demo.variants`) runs :class:`~uplam.localization.Localizer` over all seeds
   (``evaluation.seeds``) in the evidential map of step 1; identical configurations run once.
5. **Particle clouds** (Fig. 1): the ``full`` run of the first seed is replayed with a
   :class:`~uplam.localization.ParticleFilter` seeded as the Localizer documents, to draw its
   particles; the replay is checked to reproduce the run's estimates.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from tqdm.auto import tqdm

from uplam.config.models import UplamConfig
from uplam.data.frame import Frame
from uplam.demo.variants import shared_variants, variant_configs
from uplam.evaluation.instances import footprint_coverage
from uplam.evaluation.map_scores import (
    MapScores,
    SubsetMIoU,
    evaluate_map_with_config,
    subset_mious,
)
from uplam.evaluation.perception import PerceptionEvaluator, PerceptionScores
from uplam.geometry.poses import compose_se2, se2_from_se3
from uplam.localization.filter import ParticleFilter
from uplam.localization.localizer import LocalizationRun, Localizer
from uplam.localization.maps import GlobalMap, LocalMap
from uplam.localization.odometry import simulate_odometry
from uplam.mapping import MapBuilder, PanopticMap, build_local_map
from uplam.simulation import SyntheticDrive

METHODS: dict[str, str] = {
    "evidential": "evidential",
    "log_odds_softmax": "log-odds-softmax",
    "latest": "latest",
}
"""``metrics.json`` key -> aggregation method of :meth:`PanopticMap.layers`."""


def demo_config(
    config: UplamConfig, *, quick: bool = False, seed: int | None = None
) -> UplamConfig:
    """The configuration a demo run uses: ``seed`` as ``simulation.seed`` and, with ``quick``,
    ``demo.quick_frames`` frames per drive, ``demo.quick_particles`` particles and the first
    ``demo.quick_seeds`` of ``evaluation.seeds``. Written to the run folder as it is."""
    data = config.model_dump(mode="json")
    if seed is not None:
        data["simulation"]["seed"] = int(seed)
    if quick:
        d = config.demo
        data["simulation"]["drive"]["num_frames"] = d.quick_frames
        data["localization"]["num_particles"] = d.quick_particles
        data["evaluation"]["seeds"] = list(config.evaluation.seeds[: d.quick_seeds])
    return UplamConfig.model_validate(data)


def localization_drive_config(config: UplamConfig) -> UplamConfig:
    """The second pass: same town and route, ``sensor_seed = seed + offset``, later poses."""
    data = config.model_dump(mode="json")
    sim = data["simulation"]
    sim["sensor_seed"] = int(sim["seed"]) + config.demo.localization_sensor_seed_offset
    sim["drive"]["time_offset_s"] = (
        float(sim["drive"]["time_offset_s"]) + config.demo.localization_time_offset_s
    )
    return UplamConfig.model_validate(data)


@dataclass
class _StubDrive:
    """The localization drive as the Localizer sees it: frames without sensor data (their
    local maps are cached) and the reference poses."""

    frames: list[Frame]
    gt_poses: np.ndarray

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> Frame:
        return self.frames[index]


@dataclass(eq=False)
class DemoResult:
    """Everything a demo run computed.

    config: the resolved configuration; mapping: key of :data:`METHODS` -> scores;
    perception: pixel scores of the mapping drive's perception; instance_coverage: per thing
    class, how the evidential map's instance layer covers the ground-truth footprints;
    mapping_subsets: per aggregator the mIoU over the cells seen at least twice and over
    those with u~ < 0.5 (:func:`uplam.evaluation.map_scores.subset_mious`); runs:
    variant -> one run per seed (shared variants hold the same objects); shared: variant ->
    the variant whose runs it reuses (itself when run on its own); timings: stage -> wall
    seconds.
    """

    config: UplamConfig
    map: PanopticMap
    mapping_drive: SyntheticDrive
    localization_drive: SyntheticDrive
    mapping: dict[str, MapScores]
    perception: PerceptionScores
    runs: dict[str, list[LocalizationRun]]
    shared: dict[str, str]
    localization_poses: np.ndarray
    particle_snapshots: dict[int, np.ndarray]
    replay_max_deviation: float
    instance_coverage: dict[str, dict[str, object]] = field(default_factory=dict)
    mapping_subsets: dict[str, list[SubsetMIoU]] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)


def _stub(frame: Frame) -> Frame:
    return Frame(
        index=frame.index,
        timestamp=frame.timestamp,
        points=np.zeros((0, 4), np.float32),
        calibration=frame.calibration,
        pose_world_vehicle=frame.pose_world_vehicle,
    )


def _timed(timings: dict[str, float], key: str) -> Callable[[], None]:
    start = time.perf_counter()

    def stop() -> None:
        timings[key] = round(time.perf_counter() - start, 3)

    return stop


def run_demo(config: UplamConfig, *, progress: bool = True) -> DemoResult:
    """Run the whole demo with ``config`` (see :func:`demo_config`); nothing is written."""
    timings: dict[str, float] = {}
    taxonomy = config.taxonomy()
    bar = not progress

    stop = _timed(timings, "setup_s")
    mapping_drive = SyntheticDrive(config)
    loc_config = localization_drive_config(config)
    # the same town: its world (and ray-cast scene) is generated once
    localization_drive = SyntheticDrive(loc_config, world=mapping_drive.world)
    stop()

    # 1. mapping drive -> map (all aggregators in one pass) and pixel metrics
    stop = _timed(timings, "mapping_drive_s")
    builder = MapBuilder(config)
    perception_eval = PerceptionEvaluator(
        taxonomy, uece_bins=config.evaluation.uece_bins, match_iou=config.evaluation.pq_match_iou
    )
    every = config.demo.perception_every
    for i in tqdm(range(len(mapping_drive)), desc="mapping drive", unit="frame", disable=bar):
        sim = mapping_drive.simulate(i, rgb=False)
        builder.integrate(mapping_drive.frame_of(sim))
        if i % every == 0 and sim.perception is not None:
            perception_eval.add_perception(sim.perception, sim.classes, sim.instances)
    panoptic_map = builder.final_map()
    stop()

    # 2. mapping metrics per aggregator
    stop = _timed(timings, "mapping_metrics_s")
    gt = mapping_drive.gt_map
    mapping: dict[str, MapScores] = {}
    coverage: dict[str, dict[str, object]] = {}
    subsets: dict[str, list[SubsetMIoU]] = {}
    for key, method in tqdm(METHODS.items(), desc="evaluate maps", unit="map", disable=bar):
        layers = panoptic_map.layers(method, probabilities=False)
        if key == "evidential":
            coverage = {
                taxonomy.names[k]: footprint_coverage(
                    layers.instances, layers.counts, layers.window, gt, k
                ).to_dict()
                for k in taxonomy.thing_ids
            }
        mapping[key] = evaluate_map_with_config(
            layers, layers.window, panoptic_map.landmarks, gt, config
        )
        subsets[key] = subset_mious(layers, layers.window, gt, taxonomy)
    stop()

    # 3. localization drive -> local maps, built once
    stop = _timed(timings, "localization_drive_s")
    method = config.mapping.method
    local_maps: list[LocalMap] = []
    stubs: list[Frame] = []
    for i in tqdm(
        range(len(localization_drive)), desc="localization drive", unit="frame", disable=bar
    ):
        frame = localization_drive.frame_of(localization_drive.simulate(i, rgb=False))
        local_maps.append(LocalMap.from_panoptic_map(build_local_map(frame, None, config), method))
        stubs.append(_stub(frame))
    loc_poses = localization_drive.gt_poses
    drive = _StubDrive(stubs, loc_poses)
    stop()

    # 4. localization variants over seeds; identical configurations run once
    stop = _timed(timings, "localization_s")
    global_map = GlobalMap.from_panoptic_map(panoptic_map, method)
    configs = variant_configs(config.localization)
    shared = shared_variants(configs)
    seeds = list(config.evaluation.seeds)
    runs: dict[str, list[LocalizationRun]] = {}
    distinct = [k for k, v in shared.items() if k == v]
    with tqdm(distinct, desc="localization variants", unit="variant", disable=bar) as variants:
        for key in variants:
            variants.set_postfix_str(f"{key}, {len(seeds)} seeds x {len(drive)} frames")
            cfg = config.model_copy(update={"localization": configs[key]})
            localizer = Localizer(global_map, cfg, local_maps=lambda f: local_maps[f.index])
            runs[key] = localizer.run(drive, seeds=seeds, progress=False)
    for key, source in shared.items():
        runs[key] = runs[source]
    stop()

    # 5. particle clouds of the full method, first seed (replayed)
    stop = _timed(timings, "particle_replay_s")
    full_cfg = config.model_copy(update={"localization": configs["full"]})
    snapshots, deviation = _replay_particles(
        global_map, full_cfg, local_maps, loc_poses, seeds[0], runs["full"][0]
    )
    stop()

    return DemoResult(
        config=config,
        map=panoptic_map,
        mapping_drive=mapping_drive,
        localization_drive=localization_drive,
        mapping=mapping,
        perception=perception_eval.result(),
        runs=runs,
        shared=shared,
        localization_poses=loc_poses,
        particle_snapshots=snapshots,
        replay_max_deviation=deviation,
        instance_coverage=coverage,
        mapping_subsets=subsets,
        timings=timings,
        counts={
            "mapping_frames": len(mapping_drive),
            "localization_frames": len(localization_drive),
            "map_cells": panoptic_map.num_cells,
            "distinct_localization_configs": len(distinct),
            "seeds": len(seeds),
            "particles": config.localization.num_particles,
        },
    )


def _replay_particles(
    global_map: GlobalMap,
    config: UplamConfig,
    local_maps: list[LocalMap],
    reference: np.ndarray,
    seed: int,
    run: LocalizationRun,
) -> tuple[dict[int, np.ndarray], float]:
    """Particle clouds ``{frame: (P, 3)}`` at ``demo.particle_snapshots`` evenly spaced frames
    of the Localizer run ``run``, and the largest |difference| of the replayed estimates from
    the run's (0 when the replay is exact). Seeding as :class:`Localizer` documents it."""
    loc = config.localization
    n = len(local_maps)
    want = set(np.linspace(0, n - 1, min(config.demo.particle_snapshots, n)).round().astype(int))
    gt = se2_from_se3(reference)
    increments = simulate_odometry(
        reference,
        None,
        config.odometry.relative_sigma,
        np.random.default_rng([config.odometry.seed, seed]),
    ).increments
    pf = ParticleFilter(global_map, loc, rng=np.random.default_rng([loc.seed, seed]))
    if loc.init_mode == "uniform":
        pf.initialize_uniform()
    else:
        pf.initialize_gaussian(compose_se2(gt[0], np.asarray(loc.init_offset, np.float64)))
    clouds: dict[int, np.ndarray] = {}
    estimates = np.zeros((n, 3))
    for i in range(n):
        if i > 0:
            pf.predict(increments[i - 1], on_invalid="skip")
        pf.update(local_maps[i])
        estimates[i] = pf.estimate().pose
        if i in want:
            clouds[i] = pf.particles.copy()
        pf.resample()
    deviation = float(np.max(np.abs(estimates - run.estimates))) if n else 0.0
    return clouds, deviation
