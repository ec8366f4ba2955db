"""Building maps frame by frame: association, landmarks, and the Rust grid update.

Per frame: (1) :func:`associate` the scan with the perception; (2) move the associated points
LiDAR -> vehicle (``calibration.T_vehicle_lidar``) -> world (``pose_world_vehicle``);
(3) extract, filter and track landmarks; (4) one pass of the Rust grid updates all three
aggregators and the instance layer. Every frame returns a :class:`FrameReport`; the builder
keeps the totals in :attr:`MapBuilder.counters`.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np

from uplam import _core
from uplam._validation import as_pose
from uplam.config import UplamConfig
from uplam.data.dataset import Dataset, as_time_origin, time_origin
from uplam.data.frame import Frame
from uplam.data.perception_image import PerceptionImage
from uplam.mapping.association import AssociationCounts, AugmentedPoints, associate
from uplam.mapping.landmarks import (
    LandmarkAccumulator,
    LandmarkTracker,
    extract_instances,
    transform_xyz,
)
from uplam.mapping.panoptic_map import PanopticMap


@dataclass(frozen=True)
class FrameReport:
    """What one frame contributed.

    association: per-category point counts (:class:`AssociationCounts`); integrated: points
    that updated a cell; invalid: associated points the grid rejected (no cell index within
    int64 at the world position, or non-finite values);
    saturated: points dropped because their cell was full; new_cells: cells observed for the
    first time; instances: landmark instances kept after filtering; instances_dropped:
    instances with too few points after outlier rejection; non_finite_pixels: perception
    pixels (all cameras) made invalid for NaN/inf values (pixels, not points: the points on
    them count as ``association.void``).
    """

    index: int
    timestamp: float
    association: AssociationCounts
    integrated: int = 0
    invalid: int = 0
    saturated: int = 0
    new_cells: int = 0
    instances: int = 0
    instances_dropped: int = 0
    non_finite_pixels: int = 0

    def to_dict(self) -> dict[str, float | int]:
        out: dict[str, float | int] = {"index": self.index, "timestamp": self.timestamp}
        out.update(self.association.to_dict())
        for f in fields(self):
            if f.name not in ("index", "timestamp", "association"):
                out[f.name] = int(getattr(self, f.name))
        return out


@dataclass(frozen=True)
class MappingCounters:
    """Totals over the integrated frames (same meaning as :class:`FrameReport`; ``to_dict``
    holds the point counts, not ``non_finite_pixels``)."""

    frames: int = 0
    association: AssociationCounts = field(default_factory=AssociationCounts)
    integrated: int = 0
    invalid: int = 0
    saturated: int = 0
    instances: int = 0
    instances_dropped: int = 0
    non_finite_pixels: int = 0

    @property
    def non_finite(self) -> int:
        """Points dropped for NaN/inf coordinates."""
        return self.association.non_finite

    @property
    def dropped(self) -> int:
        """Every point that did not update a cell."""
        return self.association.dropped + self.invalid + self.saturated

    def add(self, r: FrameReport) -> MappingCounters:
        return MappingCounters(
            frames=self.frames + 1,
            association=self.association + r.association,
            integrated=self.integrated + r.integrated,
            invalid=self.invalid + r.invalid,
            saturated=self.saturated + r.saturated,
            instances=self.instances + r.instances,
            instances_dropped=self.instances_dropped + r.instances_dropped,
            non_finite_pixels=self.non_finite_pixels + r.non_finite_pixels,
        )

    def to_dict(self) -> dict[str, int]:
        out = {"frames": self.frames, **self.association.to_dict()}
        out.update(
            integrated=self.integrated,
            invalid=self.invalid,
            saturated=self.saturated,
            dropped=self.dropped,
            instances=self.instances,
            instances_dropped=self.instances_dropped,
        )
        return out


class MapBuilder:
    """Integrates frames into a :class:`PanopticMap` with all three aggregators.

    config: grid resolution and tile size (``mapping``), association range (``association``),
    landmark filtering and tracking (``landmarks``), classes; defaults of SPEC when None.
    time_origin_s: where the drive's clock starts on a clock common to all drives (seconds,
    e.g. POSIX time; the dataset's ``time_origin_s``, see :func:`uplam.data.dataset.time_origin`
    and :meth:`for_dataset`). The map stores ``time_origin_s + frame.timestamp`` as each
    measurement's time, which is what "latest" compares when maps of several drives are
    merged; None (the default) stores the drive-relative timestamps as they are (one drive, or
    drives already on one clock). Float64 keeps POSIX seconds to ~2.4e-7 s. The frame reports
    (:attr:`reports`) keep the drive-relative timestamps.
    One builder may be used from several threads: frames are associated in parallel, their
    map updates and :attr:`map` snapshots take turns (one lock per builder).
    """

    def __init__(
        self, config: UplamConfig | None = None, *, time_origin_s: float | None = None
    ) -> None:
        if config is not None and not isinstance(config, UplamConfig):
            raise ValueError(
                f"config: expected a uplam.config.UplamConfig (the whole configuration, not "
                f"one section), got {type(config).__name__}"
            )
        self._time_origin_s = as_time_origin(time_origin_s)
        self.config = config if config is not None else UplamConfig()
        self.taxonomy = self.config.taxonomy()
        m = self.config.mapping
        self._grid = _core.PanopticGrid(
            float(m.resolution_m), int(m.tile_size_cells), self.taxonomy.num_classes
        )
        lm = self.config.landmarks
        self._tracker = LandmarkTracker(lm.track_radius_m)
        self._landmarks = LandmarkAccumulator()
        self._counters = MappingCounters()
        self._shared = False
        # the grid is borrowed mutably while it integrates (GIL released): a second
        # integrate, or a snapshot that shares the grid, must wait for it
        self._lock = threading.Lock()
        self.reports: list[FrameReport] = []
        """One :class:`FrameReport` per integrated frame, in order."""

    @classmethod
    def for_dataset(cls, dataset: Dataset, config: UplamConfig | None = None) -> MapBuilder:
        """A builder for the frames of ``dataset``: its ``time_origin_s`` (None when it has
        none) puts the map's timestamps on the common clock."""
        return cls(config, time_origin_s=time_origin(dataset))

    @property
    def time_origin_s(self) -> float | None:
        """Seconds added to each frame's timestamp in the map (None: nothing added)."""
        return self._time_origin_s

    @property
    def counters(self) -> MappingCounters:
        """Totals over all frames so far (e.g. ``counters.non_finite`` NaN/inf points)."""
        return self._counters

    @property
    def tracker(self) -> LandmarkTracker:
        """The landmark tracker (read its :attr:`LandmarkTracker.previous`; do not update it)."""
        return self._tracker

    @property
    def num_cells(self) -> int:
        """Observed cells so far (without taking a snapshot)."""
        with self._lock:
            return int(self._grid.num_cells)

    @property
    def map(self) -> PanopticMap:
        """The map so far: a snapshot that later :meth:`integrate` calls do not change.

        Taking it copies nothing; the snapshot and the builder share the grid's tiles
        (copy-on-write), so a snapshot costs memory only for the tiles that later frames
        change."""
        with self._lock:
            self._shared = True
            return PanopticMap(
                self._grid,
                self.taxonomy,
                self._landmarks.data(),
                track_radius_m=self.config.landmarks.track_radius_m,
            )

    def final_map(self) -> PanopticMap:
        """The map of the drive as ``uplam map`` and ``uplam demo`` write it: :attr:`map` with
        its landmarks consolidated (:meth:`PanopticMap.consolidate_landmarks`) when
        ``config.landmarks.consolidate`` (the default). :attr:`map` keeps the tracker's ids,
        which :meth:`integrate` continues from. The two share the tiles whose landmark ids
        consolidation leaves as they are (copy-on-write), so keeping the builder alive beside
        the final map costs little more memory than the map itself."""
        snapshot = self.map
        return snapshot.consolidate_landmarks() if self.config.landmarks.consolidate else snapshot

    def integrate(
        self,
        frame: Frame,
        perception: Mapping[str, PerceptionImage] | None = None,
        pose_world_vehicle: np.ndarray | None = None,
    ) -> FrameReport:
        """Add one frame.

        perception: camera -> PerceptionImage (default ``frame.perception``);
        pose_world_vehicle: (4, 4) float64 world <- vehicle (default
        ``frame.pose_world_vehicle``). Raises ValueError when either is missing.
        """
        if not isinstance(frame, Frame):
            raise ValueError("frame: expected a uplam.data.Frame")
        per = frame.perception if perception is None else perception
        if not per:
            raise ValueError(
                f"frame {frame.index}: no perception (the frame carries none and none was "
                "given); compute it first, e.g. with uplam.perception.providers"
            )
        pose = frame.pose_world_vehicle if pose_world_vehicle is None else pose_world_vehicle
        if pose is None:
            raise ValueError(
                f"frame {frame.index}: no pose (frame.pose_world_vehicle is None); pass "
                "pose_world_vehicle"
            )
        pose = as_pose(pose, "pose_world_vehicle")
        augmented = associate(
            frame.points, per, frame.calibration, self.config.association.max_range_m
        )
        pose_world_lidar = pose @ frame.calibration.T_vehicle_lidar
        return self.integrate_points(
            augmented, pose_world_lidar, frame.timestamp, frame_index=frame.index
        )

    def integrate_points(
        self,
        augmented: AugmentedPoints,
        pose_world_lidar: np.ndarray,
        timestamp: float,
        *,
        frame_index: int = -1,
    ) -> FrameReport:
        """Add already associated points (LiDAR frame) with their world <- lidar pose.

        The lower-level half of :meth:`integrate`, e.g. for points associated elsewhere.
        timestamp: drive-relative seconds, as ``Frame.timestamp`` (the map stores it plus
        :attr:`time_origin_s`).
        """
        if not isinstance(augmented, AugmentedPoints):
            raise ValueError("augmented: expected AugmentedPoints (see uplam.mapping.associate)")
        if augmented.num_classes != self.taxonomy.num_classes:
            raise ValueError(
                f"augmented: {augmented.num_classes} classes, the map has "
                f"{self.taxonomy.num_classes} ({', '.join(self.taxonomy.names)})"
            )
        pose = as_pose(pose_world_lidar, "pose_world_lidar")
        ts = float(timestamp)
        if not np.isfinite(ts):
            raise ValueError(f"timestamp: must be finite seconds, got {timestamp}")
        map_ts = ts if self._time_origin_s is None else self._time_origin_s + ts
        if not np.isfinite(map_ts):
            raise ValueError(
                f"timestamp: {ts} s after time_origin_s {self._time_origin_s} s is not finite"
            )
        report = FrameReport(
            index=int(frame_index),
            timestamp=ts,
            association=augmented.counts,
            non_finite_pixels=augmented.non_finite_pixels,
        )
        with self._lock:
            if augmented.num_points == 0:
                # nothing observed: the map and the tracker stay as they are
                self._record(report)
                return report
            if self._shared:
                self._grid = self._grid.copy()
                self._shared = False
            ids, kept, dropped = self._landmark_ids(augmented, pose)
            stats = self._grid.integrate(
                augmented.points,
                pose,
                augmented.alpha,
                augmented.log_odds,
                ids,
                map_ts,
            )
            report = FrameReport(
                index=report.index,
                timestamp=ts,
                association=augmented.counts,
                integrated=int(stats["integrated"]),
                invalid=int(stats["invalid"]),
                saturated=int(stats["saturated"]),
                new_cells=int(stats["new_cells"]),
                instances=kept,
                instances_dropped=dropped,
                non_finite_pixels=augmented.non_finite_pixels,
            )
            self._record(report)
            return report

    def _record(self, report: FrameReport) -> None:
        self._counters = self._counters.add(report)
        self.reports.append(report)

    def _landmark_ids(
        self, augmented: AugmentedPoints, pose_world_lidar: np.ndarray
    ) -> tuple[np.ndarray | None, int, int]:
        """Per point landmark id (M,) int32 (0 = none) or None when the frame has no kept
        instance, and the kept and dropped instance counts."""
        things = self.taxonomy.thing_ids
        if not things or not augmented.has_instances:
            self._tracker.update([])
            return None, 0, 0
        candidates = (augmented.instance > 0) & np.isin(
            np.argmax(augmented.alpha, axis=1), np.asarray(things, dtype=np.int64)
        )
        if not candidates.any():
            self._tracker.update([])
            return None, 0, 0
        lm = self.config.landmarks
        instances = extract_instances(
            augmented, pose_world_lidar, things, mad_factor=lm.mad_factor, min_points=lm.min_points
        )
        groups = np.unique(
            np.stack([augmented.camera[candidates], augmented.instance[candidates]], axis=1),
            axis=0,
        ).shape[0]
        track_ids = self._tracker.update(instances)
        if track_ids.size and int(track_ids.max()) > np.iinfo(np.int32).max:
            raise ValueError("landmark ids exceed int32, the instance layer's type")
        if not instances:
            return None, 0, groups
        ids = np.zeros(augmented.num_points, np.int32)
        for inst, tid in zip(instances, track_ids, strict=True):
            ids[inst.point_index] = tid
            world = transform_xyz(pose_world_lidar, augmented.points[inst.point_index])
            self._landmarks.add(int(tid), inst.class_id, world.sum(axis=0), inst.num_points)
        return ids, len(instances), groups - len(instances)


def build_local_map(
    frame: Frame,
    perception: Mapping[str, PerceptionImage] | None = None,
    config: UplamConfig | None = None,
) -> PanopticMap:
    """A map of one frame in the vehicle frame (pose = identity), e.g. for localization.

    Cells are indexed from vehicle coordinates (x forward, y left); landmark ids are 1..n
    for the frame's instances.
    """
    builder = MapBuilder(config)
    builder.integrate(frame, perception, pose_world_vehicle=np.eye(4))
    return builder.map
