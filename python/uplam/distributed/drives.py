"""Drives as workers receive them, and their partitions into chunks of frames.

A worker never receives frames: it receives a :class:`DriveSpec` (a path, an importable
dataloader reference ``"module:Class"``, JSON-able loader options, the perception spec and,
where the poses do not come from the dataset itself, the poses of its frames) and opens the
drive itself. :func:`plan_partitions` cuts every drive into chunks of consecutive frames.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from uplam.classes import ClassTaxonomy
from uplam.data.dataset import Dataset, as_time_origin, check_taxonomy, gt_poses, time_origin
from uplam.data.registry import DataloaderRegistry


def loader_reference(loader: object) -> str:
    """``"module:QualifiedName"`` of a loader class, importable in another process."""
    module = getattr(loader, "__module__", None)
    qualname = getattr(loader, "__qualname__", None)
    if not module or not qualname or "<locals>" in qualname:
        raise ValueError(
            f"dataloader {loader!r}: workers import loaders by module and name; define it at "
            "the top level of an importable module"
        )
    return f"{module}:{qualname}"


def import_loader(reference: str) -> Any:
    """The loader class named by ``"module:QualifiedName"``."""
    import importlib

    module_name, sep, qualname = reference.partition(":")
    if not sep or not module_name or not qualname:
        raise ValueError(f"dataloader reference {reference!r}: expected 'module:Class'")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise ImportError(
            f"dataloader {reference!r} could not be imported here ({exc}); every worker needs "
            "uplam and the loader's package installed"
        ) from exc
    for part in qualname.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ImportError(
                f"dataloader {reference!r}: {module_name} has no {qualname}"
            ) from None
    return obj


@dataclass(frozen=True, eq=False)
class DriveSpec:
    """One drive, in the form a worker opens itself.

    path: the drive's folder or file (must be readable at the same path on every worker);
    dataloader: a registered loader name, ``"module:Class"``, or None to guess from the path;
    options: keyword options of the loader (JSON-able); perception: a perception spec
    (``uplam.perception.providers``); device: for network perception; poses: (N, 4, 4) float64
    world <- vehicle for frames ``start .. stop`` (None: the dataset's ``gt_poses``, else each
    frame's ``pose_world_vehicle``); start, stop: the frame range (stop None = all);
    time_origin_s: where the drive's clock starts on the clock common to all drives (seconds,
    e.g. POSIX), for a loader that does not know it (None: the dataset's ``time_origin_s``).
    """

    path: str
    dataloader: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    perception: str = "precomputed"
    device: str = "cpu"
    poses: np.ndarray | None = None
    start: int = 0
    stop: int | None = None
    time_origin_s: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", str(self.path))
        object.__setattr__(self, "time_origin_s", as_time_origin(self.time_origin_s))
        try:
            json.dumps(dict(self.options))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"options: loader options must be JSON-able ({exc})") from exc
        if self.start < 0 or (self.stop is not None and self.stop < self.start):
            raise ValueError(f"start/stop: invalid frame range {self.start}..{self.stop}")
        if self.poses is not None:
            poses = np.ascontiguousarray(self.poses, dtype=np.float64)
            if poses.ndim != 3 or poses.shape[1:] != (4, 4):
                raise ValueError(f"poses: expected shape (N, 4, 4), got {poses.shape}")
            object.__setattr__(self, "poses", poses)

    def resolved(
        self, registry: DataloaderRegistry | None = None, taxonomy: ClassTaxonomy | None = None
    ) -> ResolvedDrive:
        """Resolve the loader to an importable reference, count the frames and fix the time
        origin (opens the drive once here, on the client); with ``taxonomy``, a drive that
        declares other classes is refused."""
        reg = registry if registry is not None else DataloaderRegistry.default()
        path = Path(self.path).expanduser()
        if self.dataloader is not None and ":" in self.dataloader:
            reference = self.dataloader
            loader = import_loader(reference)
        else:
            name = self.dataloader if self.dataloader is not None else reg.guess(path)
            loader = reg.get(name)
            reference = loader_reference(loader)
        dataset = loader(path, **dict(self.options))
        if taxonomy is not None:
            check_taxonomy(dataset, taxonomy, self.path)
        n = len(dataset)
        stop = n if self.stop is None else min(self.stop, n)
        start = min(self.start, stop)
        if self.poses is not None and self.poses.shape[0] != stop - start:
            raise ValueError(
                f"{self.path}: {self.poses.shape[0]} poses given for frames {start}..{stop} "
                f"({stop - start} frames)"
            )
        return ResolvedDrive(
            # absolute, so that workers started elsewhere (another folder) find it too
            path=str(path.resolve()),
            loader=reference,
            options=json.loads(json.dumps(dict(self.options))),
            perception=self.perception,
            device=self.device,
            poses=self.poses,
            start=start,
            stop=stop,
            has_gt_poses=gt_poses(dataset) is not None,
            geo_origin=getattr(dataset, "geo_origin", None),
            time_origin_s=(
                self.time_origin_s if self.time_origin_s is not None else time_origin(dataset)
            ),
        )


@dataclass(frozen=True, eq=False)
class ResolvedDrive:
    """A :class:`DriveSpec` with the loader as ``"module:Class"`` and the frame range fixed."""

    path: str
    loader: str
    options: dict[str, Any]
    perception: str
    device: str
    poses: np.ndarray | None
    start: int
    stop: int
    has_gt_poses: bool
    # (lat, lon, alt) of the drive's world frame when its loader converts GNSS poses (KITTI
    # oxts); such a loader takes an ``origin`` option to use another drive's frame
    geo_origin: tuple[float, float, float] | None = None
    # seconds added to the drive's frame timestamps in the map (the common clock), fixed here
    # on the client so that every chunk of the drive uses the same; None: nothing added
    time_origin_s: float | None = None

    @property
    def num_frames(self) -> int:
        return self.stop - self.start

    def open(self) -> Dataset:
        """Open the drive (in whichever process calls this)."""
        return import_loader(self.loader)(Path(self.path), **self.options)


@dataclass(frozen=True, eq=False)
class Partition:
    """Frames ``start .. stop`` of drive ``drive`` (index into the job's drives): one task.

    index: position in the job's partition order (drives in order, chunks in frame order);
    poses: (stop - start, 4, 4) float64 or None (see :class:`DriveSpec`).
    """

    index: int
    drive: int
    start: int
    stop: int
    source: ResolvedDrive
    poses: np.ndarray | None


def plan_partitions(drives: Sequence[ResolvedDrive], chunk_frames: int) -> list[Partition]:
    """Every drive cut into chunks of at most ``chunk_frames`` consecutive frames, in order."""
    if chunk_frames < 1:
        raise ValueError(f"chunk_frames: must be >= 1, got {chunk_frames}")
    out: list[Partition] = []
    for d, drive in enumerate(drives):
        # each task carries only its own poses
        source = replace(drive, poses=None)
        for a in range(drive.start, drive.stop, chunk_frames):
            b = min(a + chunk_frames, drive.stop)
            poses = None
            if drive.poses is not None:
                poses = drive.poses[a - drive.start : b - drive.start].copy()
            out.append(Partition(len(out), d, a, b, source, poses))
    return out


def share_world_frame(drives: list[ResolvedDrive]) -> list[ResolvedDrive]:
    """The drives with one world frame: drives whose loader converts GNSS poses each put
    their world origin at their own first fix (KITTI's convention), so every such drive is
    reopened with the first one's origin (its ``origin`` loader option), unless an origin is
    already given. Drives of one origin, or without, come back as they are."""
    origins = [d.geo_origin for d in drives if d.geo_origin is not None]
    if len(set(origins)) < 2:
        return drives
    reference = origins[0]
    shared = []
    for d in drives:
        if d.geo_origin is None or d.geo_origin == reference or "origin" in d.options:
            shared.append(d)
            continue
        shared.append(
            replace(d, options={**d.options, "origin": list(reference)}, geo_origin=reference)
        )
    return shared
