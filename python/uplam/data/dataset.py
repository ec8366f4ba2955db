"""The Dataset protocol every loader implements, and accessors for its optional parts."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, runtime_checkable

import numpy as np

from uplam.classes import ClassTaxonomy
from uplam.data.frame import Frame
from uplam.data.ground_truth import GroundTruthMap


@runtime_checkable
class Dataset(Protocol):
    """A drive: an indexable sequence of :class:`Frame`.

    Required: ``__len__`` and ``__getitem__(index) -> Frame``. Optional attributes, read with
    :func:`gt_poses`, :func:`gt_map` and :func:`time_origin`: ``gt_poses`` ((N, 4, 4) float64
    world <- vehicle, or None), ``gt_map`` (:class:`GroundTruthMap` or None) and
    ``time_origin_s`` (where the drive's clock starts on a clock common to all drives, e.g.
    POSIX seconds: frame ``i`` happened at ``time_origin_s + frame.timestamp``; None when
    unknown).
    """

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Frame: ...


def gt_poses(dataset: Dataset) -> np.ndarray | None:
    """The dataset's reference poses as (N, 4, 4) float64, or None if it has none."""
    poses = getattr(dataset, "gt_poses", None)
    if poses is None:
        return None
    arr = np.asarray(poses, dtype=np.float64)
    if arr.shape != (len(dataset), 4, 4):
        raise ValueError(f"gt_poses: expected shape ({len(dataset)}, 4, 4), got {arr.shape}")
    return arr


def gt_map(dataset: Dataset) -> GroundTruthMap | None:
    """The dataset's ground-truth BEV map, or None."""
    value = getattr(dataset, "gt_map", None)
    if value is not None and not isinstance(value, GroundTruthMap):
        raise ValueError("gt_map: expected a GroundTruthMap or None")
    return value


def time_origin(dataset: Dataset) -> float | None:
    """The dataset's ``time_origin_s`` (seconds on a clock common to all drives, e.g. POSIX
    time, at which its drive-relative ``Frame.timestamp`` 0 lies), or None when it has none.
    Raises ValueError for a value that is not a finite number."""
    return as_time_origin(getattr(dataset, "time_origin_s", None))


def perception_warnings(dataset: object) -> list[str]:
    """What the dataset's loader found about its perception input so far (e.g.
    ``FolderDataset.perception_warnings``: probabilities stored as logits), one line each;
    empty for a loader that keeps no such list."""
    found = getattr(dataset, "perception_warnings", None)
    return [str(w) for w in found] if isinstance(found, list) else []


def as_time_origin(value: object, what: str = "time_origin_s") -> float | None:
    """``value`` as float seconds, or None for None; ValueError naming ``what`` when it is
    not a finite number."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{what}: expected seconds (a number) or None, got {type(value).__name__}")
    origin = float(value)
    if not np.isfinite(origin):
        raise ValueError(f"{what}: must be finite seconds, got {value!r}")
    return origin


def check_taxonomy(declaring: object, taxonomy: ClassTaxonomy, source: str) -> None:
    """Raise ValueError naming ``source`` when ``declaring`` (a dataset, e.g. a drive folder
    with its meta.json, or a perception provider, e.g. a network checkpoint) declares classes
    (a ``taxonomy`` attribute) other than ``taxonomy``, by name and order: its perception
    channels would be read as the wrong classes."""
    declared = getattr(declaring, "taxonomy", None)
    if isinstance(declared, ClassTaxonomy) and declared.names != taxonomy.names:
        raise ValueError(
            f"{source}: its classes ({', '.join(declared.names)}) differ from the "
            f"configuration's ({', '.join(taxonomy.names)}); set the configuration's taxonomy "
            "to match"
        )


def iter_frames(dataset: Dataset, start: int = 0, stop: int | None = None) -> Iterator[Frame]:
    """Frames ``start .. stop - 1`` in order."""
    end = len(dataset) if stop is None else min(stop, len(dataset))
    for i in range(start, end):
        yield dataset[i]
