"""``SyntheticDrive``: the built-in dataset, a drive through a generated town.

The town and the trajectory are generated when the drive is created (about 2 s); the sensor
data of a frame is simulated when the frame is requested, deterministically: frame i of a
seed is the same whatever was requested before (each frame draws from its own seeded
streams). Everything follows ``SimulationConfig`` (``uplam.config.simulation``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from uplam._validation import sequence_index
from uplam.config.models import UplamConfig
from uplam.config.simulation import SimulationConfig
from uplam.data import Calibration, Frame, GroundTruthMap, LandmarkTable, PerceptionImage
from uplam.simulation.camera import CameraRender, CameraSimulator
from uplam.simulation.lidar import LidarScan, LidarSimulator
from uplam.simulation.perception import PerceptionSimulator
from uplam.simulation.trajectory import Trajectory, generate_trajectory
from uplam.simulation.world import World, generate_world

STREAM_LIDAR = 1
STREAM_RGB = 2
STREAM_PERCEPTION = 3
VISIBILITY_RANGE_M = 40.0
"""Landmark observations count frames where the landmark is visible within this range (the
default LiDAR-camera association range)."""


@dataclass
class SimulatedFrame:
    """Everything simulated for one frame, with the exact per-point and per-pixel truth.

    scan: LiDAR points and the material / landmark id each one hit; render: the camera's
    depth, materials, hit points; classes, instances: ground-truth label images; rgb: (H, W, 3)
    uint8; perception: the simulated network output; timings: seconds per stage.
    """

    index: int
    scan: LidarScan
    render: CameraRender
    classes: np.ndarray
    instances: np.ndarray
    rgb: np.ndarray | None
    perception: PerceptionImage | None
    timings: dict[str, float] = field(default_factory=dict)


def _frame_rng(seed: int, stream: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), stream, int(index)]))


def _resolve(config: SimulationConfig | UplamConfig | None, seed: int | None) -> SimulationConfig:
    if config is None:
        sim = SimulationConfig()
    elif isinstance(config, UplamConfig):
        sim = config.simulation
    elif isinstance(config, SimulationConfig):
        sim = config
    else:
        raise ValueError(
            f"config: expected a SimulationConfig or UplamConfig, got {type(config).__name__}"
        )
    if seed is not None:
        sim = SimulationConfig.model_validate({**sim.model_dump(), "seed": int(seed)})
    return sim


class SyntheticDrive:
    """A drive through a synthetic town (implements the Dataset protocol).

    ``SyntheticDrive(config=None, seed=None, *, world=None)``: config a ``SimulationConfig``
    or a whole ``UplamConfig`` (its ``simulation`` section); ``seed`` overrides
    ``config.seed``; ``world``: the town of another drive with the same ``town`` settings and
    seed (e.g. a second pass), reused instead of generated again (about 1 s).

    - ``len(drive)``, ``drive[i] -> Frame``: LiDAR points (N, 4) float32 x, y, z, intensity
      in the LiDAR frame, ``images[camera]`` (H, W, 3) uint8 RGB, ``perception[camera]``
      simulated evidential logits, the calibration, ``pose_world_vehicle`` (4, 4) float64;
    - ``gt_poses`` (N, 4, 4) float64 world <- vehicle; ``gt_map``: the BEV ground truth;
      ``timestamps`` (N,) float64 s;
    - ``labels(i, camera) -> (classes (H, W) uint8 with VOID_ID, instances (H, W) int32)``;
    - ``simulate(i)`` -> :class:`SimulatedFrame` with the exact per-point truth as well.
    """

    def __init__(
        self,
        config: SimulationConfig | UplamConfig | None = None,
        seed: int | None = None,
        *,
        world: World | None = None,
    ) -> None:
        self.config = _resolve(config, seed)
        if world is None:
            world = generate_world(self.config.town, self.config.seed)
        elif not isinstance(world, World):
            raise ValueError(f"world: expected a World, got {type(world).__name__}")
        elif world.seed != self.config.seed or world.config != self.config.town:
            # a drive of another town would pair its trajectory with the wrong streets
            raise ValueError(
                "world: generated from another town or seed than this drive's configuration "
                f"(world seed {world.seed}, simulation.seed {self.config.seed})"
            )
        self.world: World = world
        self.trajectory: Trajectory = generate_trajectory(
            self.world.network, self.world.approaches, self.config.drive, self.config.seed
        )
        self.lidar = LidarSimulator(self.config.lidar)
        self.camera = CameraSimulator(self.config.camera, self.lidar.T_vehicle_lidar)
        self.calibration = Calibration(
            cameras={self.camera.name: self.camera.calibration},
            T_vehicle_lidar=self.lidar.T_vehicle_lidar,
        )
        self.perception_model = PerceptionSimulator(self.config.perception, self.world)
        self._last: SimulatedFrame | None = None

    def __reduce__(self) -> tuple[type, tuple[SimulationConfig]]:
        # pickles as its configuration: a worker process rebuilds the same town (~2 s), as
        # spawn-based data loaders need (the Rust scene itself does not pickle)
        return (SyntheticDrive, (self.config,))

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def sensor_seed(self) -> int:
        """Seed of the per-frame noise streams (``config.sensor_seed``, else ``config.seed``)."""
        s = self.config.sensor_seed
        return self.config.seed if s is None else int(s)

    def __len__(self) -> int:
        return len(self.trajectory)

    @property
    def gt_poses(self) -> np.ndarray:
        """(N, 4, 4) float64 world <- vehicle (a copy)."""
        return self.trajectory.poses.copy()

    @property
    def timestamps(self) -> np.ndarray:
        """(N,) float64 seconds from the first frame."""
        return self.trajectory.timestamps.copy()

    @property
    def camera_names(self) -> tuple[str, ...]:
        return (self.camera.name,)

    @cached_property
    def gt_map(self) -> GroundTruthMap:
        """BEV ground truth of the town; landmark observations = frames in which each
        landmark is visible (:meth:`landmark_observations`)."""
        table = self.world.landmark_table
        counted = LandmarkTable(
            table.ids, table.class_ids, table.centers, self.landmark_observations()
        )
        return self.world.ground_truth(counted)

    def _index(self, index: int) -> int:
        return sequence_index(index, len(self), "a drive")

    def simulate(self, index: int, *, rgb: bool = True, perception: bool = True) -> SimulatedFrame:
        """Simulate frame ``index`` with its exact truth (the last result is cached)."""
        i = self._index(index)
        last = self._last
        if (
            last is not None
            and last.index == i
            and (last.rgb is not None or not rgb)
            and (last.perception is not None or not perception)
        ):
            return last
        seed = self.sensor_seed
        pose = self.trajectory.poses[i]
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        scan = self.lidar.scan(self.world.scene, pose, _frame_rng(seed, STREAM_LIDAR, i))
        t1 = time.perf_counter()
        render = self.camera.render(self.world.scene, pose)
        classes, instances = self.camera.labels(render)
        t2 = time.perf_counter()
        image = (
            self.camera.rgb(render, self.world, i, _frame_rng(seed, STREAM_RGB, i)) if rgb else None
        )
        t3 = time.perf_counter()
        per = (
            self.perception_model.perceive(
                classes, instances, render, _frame_rng(seed, STREAM_PERCEPTION, i)
            )
            if perception
            else None
        )
        t4 = time.perf_counter()
        timings.update(lidar=t1 - t0, camera=t2 - t1, rgb=t3 - t2, perception=t4 - t3)
        self._last = SimulatedFrame(i, scan, render, classes, instances, image, per, timings)
        return self._last

    def __getitem__(self, index: int) -> Frame:
        return self.frame_of(self.simulate(index))

    def frame_of(self, sim: SimulatedFrame) -> Frame:
        """The :class:`Frame` of a simulated frame (no images when it was simulated with
        ``rgb=False``, no perception with ``perception=False``)."""
        name = self.camera.name
        return Frame(
            index=sim.index,
            timestamp=float(self.trajectory.timestamps[sim.index]),
            points=sim.scan.points,
            calibration=self.calibration,
            images={name: sim.rgb} if sim.rgb is not None else {},
            perception={name: sim.perception} if sim.perception is not None else {},
            pose_world_vehicle=self.trajectory.poses[sim.index],
        )

    def labels(self, index: int, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth label images of ``camera`` at frame ``index``: classes (H, W) uint8
        (``VOID_ID`` for void) and instances (H, W) int32 (landmark ids, 0 = none)."""
        if camera != self.camera.name:
            raise KeyError(f"unknown camera {camera!r}; this drive has {self.camera.name!r}")
        i = self._index(index)
        last = self._last
        if last is not None and last.index == i:
            return last.classes.copy(), last.instances.copy()
        render = self.camera.render(self.world.scene, self.trajectory.poses[i])
        return self.camera.labels(render)

    def landmark_observations(self) -> np.ndarray:
        """(M,) int64 per landmark of the town (table order): the number of frames in which
        it is visible from the camera, i.e. one of five points of its plate or head (center
        and the four points at 80 % of its half extents) projects into the image, is within
        VISIBILITY_RANGE_M of the camera, and is the first surface on the ray from the camera.
        """
        lms = self.world.landmarks
        if not lms:
            return np.zeros(0, dtype=np.int64)
        boxes = np.array([lm.box for lm in lms])
        offsets = np.array([[0.0, 0.0], [0.8, 0.8], [0.8, -0.8], [-0.8, 0.8], [-0.8, -0.8]])
        cx, cy, _, hw, yaw, z0, z1 = boxes.T
        lateral = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
        zc, hz = 0.5 * (z0 + z1), 0.5 * (z1 - z0)
        targets = np.stack(
            [
                np.column_stack(
                    [
                        cx + lateral[:, 0] * hw * a,
                        cy + lateral[:, 1] * hw * a,
                        zc + hz * b,
                    ]
                )
                for a, b in offsets
            ],
            axis=1,
        )  # (M, 5, 3)
        calib = self.camera.calibration
        T_vc = self.camera.T_vehicle_camera
        counts = np.zeros(len(lms), dtype=np.int64)
        ids = np.array([lm.id for lm in lms])
        for pose in self.trajectory.poses:
            T_wc = pose @ T_vc
            origin = T_wc[:3, 3]
            pts = targets.reshape(-1, 3)
            cam = (pts - origin) @ T_wc[:3, :3]
            depth = cam[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = calib.intrinsics[0, 0] * cam[:, 0] / depth + calib.intrinsics[0, 2]
                v = calib.intrinsics[1, 1] * cam[:, 1] / depth + calib.intrinsics[1, 2]
            dist = np.linalg.norm(pts - origin, axis=1)
            cand = (
                (depth > 0)
                & (u >= 0)
                & (u < calib.width)
                & (v >= 0)
                & (v < calib.height)
                & (dist <= VISIBILITY_RANGE_M)
            )
            if not cand.any():
                continue
            sel = np.flatnonzero(cand)
            dirs = np.ascontiguousarray(pts[sel] - origin)
            origins = np.ascontiguousarray(np.broadcast_to(origin, dirs.shape))
            hit = self.world.scene.cast_rays(origins, dirs, np.array([1.0 + 1e-6]))
            owner = np.repeat(np.arange(len(lms)), len(offsets))[sel]
            seen = hit["instance"] == ids[owner]
            counts[np.unique(owner[seen])] += 1
        return counts
