"""Labelled images from a drive that carries ground-truth camera labels (the synthetic drive).

A drive qualifies when it implements the protocol of ``uplam.simulation.SyntheticDrive`` and
``uplam.datasets.folder.FolderDataset`` (dataloader ``"synthetic-folder"``):

- ``dataset.labels(index, camera)`` -> the ground-truth class image ((H, W) uint8, class ids
  ``0 .. K-1``, ``VOID_ID`` for background) and instance image ((H, W) integer, 0 = none), as a
  pair ``(classes, instances)`` or as an object with ``.classes`` and ``.instances``;
- the RGB image from ``dataset.image(index, camera)`` or ``dataset.read_image(index, camera)``
  (``FolderDataset``) where the dataset has one of them (cheap: no LiDAR, no perception), else
  from ``dataset[index].images[camera]``.

One sample per (frame, camera), frames in order, cameras in calibration order.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uplam.classes import ClassTaxonomy
from uplam.data.dataset import Dataset
from uplam.perception.samples import SegmentationSample


def _labels_pair(value: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(value, tuple) and len(value) == 2:
        return np.asarray(value[0]), np.asarray(value[1])
    classes = getattr(value, "classes", None)
    instances = getattr(value, "instances", None)
    if classes is None or instances is None:
        raise ValueError(
            f"{where}: expected (classes, instances) or an object with .classes and "
            f".instances, got {type(value).__name__}"
        )
    return np.asarray(classes), np.asarray(instances)


class DriveLabelSource:
    """A :class:`~uplam.perception.samples.SampleSource` over a drive with camera labels.

    dataset: a drive with ``labels(index, camera)`` (see the module docstring).
    cameras: camera names to use (default: all cameras of the first frame's calibration).
    frames: frame indices to use (default: all).
    """

    def __init__(
        self,
        dataset: Dataset,
        cameras: Sequence[str] | None = None,
        frames: Sequence[int] | None = None,
    ) -> None:
        labels = getattr(dataset, "labels", None)
        if not callable(labels):
            raise ValueError(
                f"{type(dataset).__name__} has no labels(index, camera) method: it carries no "
                "ground-truth camera labels to train on (use a synthetic drive or its folder)"
            )
        if len(dataset) == 0:
            raise ValueError("the drive has no frames")
        self.dataset = dataset
        self._labels = labels
        if cameras is None:
            names = getattr(dataset, "camera_names", None)
            cameras = tuple(names) if names else dataset[0].calibration.camera_names
        if not cameras:
            raise ValueError("the drive has no cameras")
        self.cameras = tuple(cameras)
        self.frames = (
            tuple(range(len(dataset))) if frames is None else tuple(int(f) for f in frames)
        )
        self._image = getattr(dataset, "image", None) or getattr(dataset, "read_image", None)

    @property
    def taxonomy(self) -> ClassTaxonomy | None:
        """The classes of the drive's labels when the drive declares them (its ``taxonomy``,
        e.g. a drive folder's meta.json), else None."""
        declared = getattr(self.dataset, "taxonomy", None)
        return declared if isinstance(declared, ClassTaxonomy) else None

    def __len__(self) -> int:
        return len(self.frames) * len(self.cameras)

    def __getitem__(self, index: int) -> SegmentationSample:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        frame = self.frames[index // len(self.cameras)]
        camera = self.cameras[index % len(self.cameras)]
        name = f"{frame:06d}_{camera}"
        if callable(self._image):
            image = self._image(frame, camera)
            if image is None:
                raise ValueError(f"frame {frame} has no image of camera {camera!r}")
            image = np.asarray(image)
        else:
            images = self.dataset[frame].images
            if camera not in images:
                raise ValueError(f"frame {frame} has no image of camera {camera!r}")
            image = images[camera]
        classes, instances = _labels_pair(self._labels(frame, camera), f"labels of {name}")
        return SegmentationSample(image=image, classes=classes, instances=instances, name=name)


def open_synthetic_folder(path: str | Path, **options: Any) -> DriveLabelSource:
    """Open a ``synthetic-folder`` drive (``uplam simulate --out``) as labelled samples."""
    from uplam.data.registry import DataloaderRegistry

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"synthetic drive folder not found: {p}")
    registry = DataloaderRegistry.default()
    if "synthetic-folder" not in registry.names():
        raise ValueError(
            "the 'synthetic-folder' dataloader is not available in this installation "
            "(uplam.datasets.folder); cannot read the synthetic drive"
        )
    return DriveLabelSource(registry.open(p, name="synthetic-folder", **options))
