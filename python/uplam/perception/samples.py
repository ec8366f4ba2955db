"""Labelled training images: one RGB image with its class and instance label images.

Readers (:mod:`uplam.perception.mapillary`, :mod:`uplam.perception.synthetic_source`) turn a
dataset into a :class:`SampleSource`, an indexable sequence of :class:`SegmentationSample`;
the training code only sees that protocol. No torch here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from uplam.classes import VOID_ID

IGNORE_ID = 254
"""Label of pixels without any label (e.g. padding added by augmentation): no loss, no metric.

Distinct from ``VOID_ID`` (255), which is a real answer ("none of the K classes") that the
network learns as its (K+1)-th class.
"""


def check_rgb_image(image: object, name: str = "image") -> np.ndarray:
    """``image`` as a C-contiguous (H, W, 3) uint8 RGB array, or a ``ValueError`` that says
    what is wrong (dtype, channels-first layout, alpha channel, grey image)."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        hint = (
            " (floats in [0, 1]? multiply by 255 and cast with .astype(np.uint8))"
            if np.issubdtype(arr.dtype, np.floating)
            else ""
        )
        raise ValueError(f"{name}: expected dtype uint8 RGB, got {arr.dtype}{hint}")
    if arr.ndim == 2:
        raise ValueError(
            f"{name}: expected shape (H, W, 3) RGB, got a grey image {arr.shape}; "
            "stack it to three channels"
        )
    if arr.ndim != 3:
        raise ValueError(f"{name}: expected shape (H, W, 3), got {arr.shape}")
    if arr.shape[2] != 3:
        if arr.shape[0] in (3, 4) and arr.shape[2] not in (3, 4):
            raise ValueError(
                f"{name}: expected channels last (H, W, 3), got channels first {arr.shape}; "
                "use image.transpose(1, 2, 0)"
            )
        if arr.shape[2] == 4:
            raise ValueError(
                f"{name}: expected 3 channels (RGB), got 4 (RGBA?) in {arr.shape}; "
                "drop the alpha channel with image[..., :3]"
            )
        raise ValueError(f"{name}: expected shape (H, W, 3), got {arr.shape}")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name}: empty image {arr.shape}")
    return np.ascontiguousarray(arr)


@dataclass(frozen=True, eq=False)
class SegmentationSample:
    """One labelled image.

    image: (H, W, 3) uint8 RGB.
    classes: (H, W) uint8 class ids ``0 .. K-1``, ``VOID_ID`` for void (none of the classes),
        ``IGNORE_ID`` for unlabelled pixels.
    instances: (H, W) int32 instance ids, 0 = none; only pixels of thing classes count.
    name: an identifier for messages and file names (e.g. the image's stem).
    """

    image: np.ndarray
    classes: np.ndarray
    instances: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        image = check_rgb_image(self.image, f"{self.name or 'sample'}.image")
        h, w = image.shape[:2]
        classes = np.asarray(self.classes)
        if classes.shape != (h, w):
            raise ValueError(
                f"{self.name or 'sample'}.classes: expected shape ({h}, {w}), got {classes.shape}"
            )
        if classes.dtype != np.uint8:
            raise ValueError(
                f"{self.name or 'sample'}.classes: expected dtype uint8, got {classes.dtype}"
            )
        instances = np.asarray(self.instances)
        if instances.shape != (h, w):
            raise ValueError(
                f"{self.name or 'sample'}.instances: expected shape ({h}, {w}), "
                f"got {instances.shape}"
            )
        if not np.issubdtype(instances.dtype, np.integer):
            raise ValueError(
                f"{self.name or 'sample'}.instances: expected an integer dtype, "
                f"got {instances.dtype}"
            )
        instances = instances.astype(np.int32, copy=False)
        if instances.size and int(instances.min()) < 0:
            raise ValueError(f"{self.name or 'sample'}.instances: ids must be >= 0")
        object.__setattr__(self, "image", image)
        object.__setattr__(self, "classes", np.ascontiguousarray(classes))
        object.__setattr__(self, "instances", np.ascontiguousarray(instances))

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    def check_classes(self, num_classes: int) -> None:
        """Raise if a label is neither a class id ``< num_classes``, void nor ignore."""
        bad = (
            (self.classes >= num_classes) & (self.classes != VOID_ID) & (self.classes != IGNORE_ID)
        )
        if np.any(bad):
            values = np.unique(self.classes[bad])[:8].tolist()
            raise ValueError(
                f"{self.name or 'sample'}.classes: labels {values} are not class ids "
                f"0..{num_classes - 1}, VOID_ID ({VOID_ID}) or IGNORE_ID ({IGNORE_ID})"
            )


@runtime_checkable
class SampleSource(Protocol):
    """An indexable sequence of labelled images."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> SegmentationSample: ...


class SubsetSource:
    """The samples of ``source`` at ``indices``, in that order."""

    def __init__(self, source: SampleSource, indices: Sequence[int]) -> None:
        self._source = source
        self._indices = [int(i) for i in indices]
        n = len(source)
        for i in self._indices:
            if not 0 <= i < n:
                raise IndexError(f"indices: {i} is outside 0..{n - 1}")

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, index: int) -> SegmentationSample:
        return self._source[self._indices[index]]


def split_trailing(source: SampleSource, fraction: float) -> tuple[SubsetSource, SubsetSource]:
    """Split into (head, tail) with the trailing ``fraction`` of samples as the tail.

    A contiguous tail (rather than a random subset) keeps neighbouring frames of a drive, which
    look almost alike, out of each other's split. At least one sample stays in the head.
    """
    n = len(source)
    if n == 0:
        raise ValueError("cannot split an empty dataset")
    n_tail = min(round(n * fraction), n - 1)
    return SubsetSource(source, range(n - n_tail)), SubsetSource(source, range(n - n_tail, n))
