"""Class taxonomy: ids, names, display colours and stuff/thing kind, in one place.

Class ids are the channel indices of the evidence vector: ``0 .. K-1``. Pixels and cells of
none of the classes are *void* (no information) and carry ``VOID_ID`` (255) in uint8 label
images and maps. The default is the paper's taxonomy (K = 4); users with other class sets
build their own :class:`ClassTaxonomy` (in code or via the ``classes`` config section).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

VOID_ID = 255
"""Label of void (no information) in uint8 label images and map layers."""

VOID_COLOR = (0, 0, 0)


@dataclass(frozen=True)
class SemanticClass:
    """One class: ``id`` is its channel index, ``is_thing`` marks instance classes."""

    id: int
    name: str
    color: tuple[int, int, int]
    is_thing: bool = False


@dataclass(frozen=True)
class ClassTaxonomy:
    """An ordered set of K informative classes; ids must be ``0 .. K-1`` in order."""

    classes: tuple[SemanticClass, ...]

    def __post_init__(self) -> None:
        if not self.classes:
            raise ValueError("classes: a taxonomy needs at least one class")
        if len(self.classes) >= VOID_ID:
            raise ValueError(f"classes: at most {VOID_ID - 1} classes fit a uint8 label")
        for expected, cls in enumerate(self.classes):
            if cls.id != expected:
                raise ValueError(
                    f"classes: ids must be 0..K-1 in order, class {cls.name!r} has id {cls.id}"
                )
            if any(not 0 <= c <= 255 for c in cls.color) or len(cls.color) != 3:
                raise ValueError(f"classes: colour of {cls.name!r} must be 3 values in 0..255")
        names = [c.name for c in self.classes]
        if len(set(names)) != len(names):
            raise ValueError(f"classes: names must be unique, got {names}")

    @classmethod
    def from_specs(cls, specs: Iterable[tuple[str, Sequence[int], bool]]) -> ClassTaxonomy:
        """Build from ``(name, (r, g, b), is_thing)`` triples; ids follow the order."""
        return cls(
            tuple(
                SemanticClass(i, name, (int(color[0]), int(color[1]), int(color[2])), bool(thing))
                for i, (name, color, thing) in enumerate(specs)
            )
        )

    @classmethod
    def from_records(cls, records: Iterable[Mapping[str, Any]]) -> ClassTaxonomy:
        """Build from JSON records ``{"name", "color", "is_thing"}`` (as :meth:`to_records`
        writes them; an ``id`` key is ignored: ids follow the order). A record of other
        types (a name that is no text, a colour that is not three integers, an ``is_thing``
        that is not true / false) raises ValueError naming the record; the colour's range is
        the taxonomy's own check."""
        if isinstance(records, str | bytes) or not isinstance(records, Iterable):
            raise ValueError(f"taxonomy: expected a list of class records, got {records!r:.80}")
        specs = []
        for i, r in enumerate(records):
            if not isinstance(r, Mapping):
                raise ValueError(f"taxonomy record {i}: expected an object, got {r!r:.80}")
            name, color, thing = r["name"], r["color"], r["is_thing"]
            if not isinstance(name, str) or not name:
                raise ValueError(f"taxonomy record {i}: name must be non-empty text, got {name!r}")
            if (
                not isinstance(color, list | tuple)
                or len(color) != 3
                or not all(isinstance(c, int) and not isinstance(c, bool) for c in color)
            ):
                raise ValueError(
                    f"taxonomy record {i} ({name}): color must be [r, g, b], three integers, "
                    f"got {color!r:.80}"
                )
            if not isinstance(thing, bool):
                raise ValueError(
                    f"taxonomy record {i} ({name}): is_thing must be true or false, got {thing!r}"
                )
            specs.append((name, color, thing))
        return cls.from_specs(specs)

    def to_records(self, *, with_ids: bool = False) -> list[dict[str, Any]]:
        """JSON-ready records ``{"name", "color", "is_thing"}`` in id order; ``with_ids`` puts
        each class's ``id`` first, for readers of the file."""
        return [
            ({"id": c.id} if with_ids else {})
            | {"name": c.name, "color": list(c.color), "is_thing": c.is_thing}
            for c in self.classes
        ]

    @property
    def num_classes(self) -> int:
        """K, the number of informative classes (void excluded)."""
        return len(self.classes)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.classes)

    @property
    def thing_ids(self) -> tuple[int, ...]:
        """Ids of instance ("thing") classes, e.g. sign and light."""
        return tuple(c.id for c in self.classes if c.is_thing)

    @property
    def stuff_ids(self) -> tuple[int, ...]:
        return tuple(c.id for c in self.classes if not c.is_thing)

    def id_of(self, name: str) -> int:
        for c in self.classes:
            if c.name == name:
                return c.id
        raise KeyError(f"unknown class {name!r}; known: {', '.join(self.names)}")

    def palette(self) -> np.ndarray:
        """(256, 3) uint8 lookup table: class id -> RGB, void (255) -> black."""
        lut = np.zeros((256, 3), dtype=np.uint8)
        lut[:] = VOID_COLOR
        for c in self.classes:
            lut[c.id] = c.color
        return lut

    def colorize(self, labels: np.ndarray) -> np.ndarray:
        """Label image (H, W) uint8 -> RGB image (H, W, 3) uint8 in the class colours."""
        labels = np.asarray(labels)
        if labels.dtype != np.uint8:
            raise ValueError(f"labels: expected dtype uint8, got {labels.dtype}")
        return self.palette()[labels]


PAPER_TAXONOMY = ClassTaxonomy.from_specs(
    [
        ("drivable", (128, 64, 128), False),  # purple
        ("marking", (255, 215, 0), False),  # yellow; road markings incl. curbs
        ("sign", (30, 90, 255), True),  # blue
        ("light", (0, 200, 80), True),  # green
    ]
)
"""The paper's K = 4 classes: drivable, marking (stuff); sign, light (things)."""
