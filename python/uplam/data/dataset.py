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
    :func:`gt_poses` and :func:`gt_map`: ``gt_poses`` ((N, 4, 4) float64 world <- vehicle, or
    None) and ``gt_map`` (:class:`GroundTruthMap` or None).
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
