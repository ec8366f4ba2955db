"""Ground-truth BEV panoptic map of a drive (from a simulator or annotations)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uplam._validation import as_array, readonly
from uplam.data.landmarks import LandmarkTable
from uplam.geometry.grid import GridWindow


@dataclass(frozen=True, eq=False)
class GroundTruthMap:
    """Dense ground truth over ``window``.

    classes: (ny, nx) uint8 class ids, ``VOID_ID`` (255) for labelled background (sidewalk,
        buildings, ...); known: (ny, nx) bool, False where the ground truth has no label at all
        (outside the annotated area); instances: (ny, nx) int32, 0 = none, else the landmark id;
        landmarks: ground-truth landmark table (ids match ``instances``).
    """

    window: GridWindow
    classes: np.ndarray
    instances: np.ndarray
    # None (the default) means "all known": __post_init__ replaces it by an all-true mask, so
    # the attribute is always an array
    known: np.ndarray = None  # type: ignore[assignment]
    landmarks: LandmarkTable = field(default_factory=LandmarkTable.empty)

    def __post_init__(self) -> None:
        ny, nx = self.window.shape
        text = f"({ny}, {nx})"
        cls = as_array(self.classes, "classes", (ny, nx), np.uint8, shape_text=text)
        inst = as_array(self.instances, "instances", (ny, nx), np.int32, shape_text=text)
        known = (
            np.ones((ny, nx), dtype=bool)
            if self.known is None
            else as_array(self.known, "known", (ny, nx), np.bool_, shape_text=text)
        )
        object.__setattr__(self, "classes", readonly(cls))
        object.__setattr__(self, "instances", readonly(inst))
        object.__setattr__(self, "known", readonly(known))
