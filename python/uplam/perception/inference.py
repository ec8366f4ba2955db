"""Batched inference with a trained checkpoint, on CPU or CUDA (the ``torch`` extra).

:class:`EvidentialSegmenter` turns (H, W, 3) uint8 RGB images into
:class:`~uplam.data.PerceptionImage` objects at the images' own size: each image is resized by
the checkpoint's ``image_scale`` (bilinear, antialiased), normalized, run through the network;
the logits, center heatmap and offsets are resized back to the input size (offsets rescaled to
input pixels), thing pixels are grouped into instances at that size, and
``PerceptionImage.from_logits(logits (H, W, K + 1), instance, void_channel=True)`` gives
alpha = softplus(o) + 1 of the K class channels, u = K / S, and invalid void pixels.

:func:`checkpoint_provider` is the perception provider ``checkpoint:PATH`` of
:mod:`uplam.perception.providers`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as nnf

from uplam.classes import ClassTaxonomy
from uplam.data.frame import Frame
from uplam.data.perception_image import PerceptionImage
from uplam.perception.checkpoint import CheckpointMeta, load_checkpoint
from uplam.perception.grouping import group_instances
from uplam.perception.metrics import SegmentationMeter
from uplam.perception.model import EvidentialPanopticNet
from uplam.perception.samples import SampleSource, check_rgb_image


def resolve_device(device: str | torch.device) -> torch.device:
    """``"cpu"``, ``"cuda"`` or ``"cuda:N"`` as a torch device; a clear error where CUDA is
    requested but not available."""
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise ValueError(f"device: expected cpu or cuda, got {device!r}") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device: expected cpu or cuda, got {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(
            "device 'cuda' requested but torch sees no CUDA device "
            f"(torch {torch.__version__}); use --device cpu"
        )
    return dev


def network_input_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """Size of the network input for an image of ``height`` x ``width`` at ``scale``."""
    return max(1, round(height * scale)), max(1, round(width * scale))


@dataclass(frozen=True)
class RawPrediction:
    """Network outputs of one image at its own size: logits (H, W, K + 1) float32 (void last),
    heatmap (H, W) float32, offsets (2, H, W) float32 (dy, dx) pixels, instance (H, W) int32."""

    logits: np.ndarray
    heatmap: np.ndarray
    offsets: np.ndarray
    instance: np.ndarray

    def perception(self) -> PerceptionImage:
        return PerceptionImage.from_logits(self.logits, self.instance, void_channel=True)


class EvidentialSegmenter:
    """A loaded network ready for inference.

    model: the network (moved to ``device``, eval mode); meta: its checkpoint metadata.
    """

    def __init__(
        self, model: EvidentialPanopticNet, meta: CheckpointMeta, device: str | torch.device = "cpu"
    ) -> None:
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.meta = meta
        self._mean = torch.tensor(meta.normalize_mean, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(meta.normalize_std, device=self.device).view(1, 3, 1, 1)

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, device: str | torch.device = "cpu"
    ) -> EvidentialSegmenter:
        dev = resolve_device(device)
        model, meta = load_checkpoint(path, dev)
        return cls(model, meta, dev)

    @property
    def taxonomy(self) -> ClassTaxonomy:
        return self.meta.taxonomy

    @property
    def num_classes(self) -> int:
        return self.meta.taxonomy.num_classes

    def normalize(self, batch_uint8: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 on the device -> (B, 3, H, W) float32 normalized."""
        x = batch_uint8.permute(0, 3, 1, 2).float().div_(255.0)
        return (x - self._mean) / self._std

    @torch.no_grad()
    def _run(self, images: Sequence[np.ndarray], group: bool = True) -> list[RawPrediction]:
        h, w = images[0].shape[:2]
        x = torch.from_numpy(np.stack(images)).to(self.device)
        x = self.normalize(x)
        nh, nw = network_input_size(h, w, self.meta.image_scale)
        if (nh, nw) != (h, w):
            x = nnf.interpolate(
                x, size=(nh, nw), mode="bilinear", align_corners=False, antialias=True
            )
        out = self.model(x)
        if (nh, nw) != (h, w):
            out = {
                k: nnf.interpolate(v, size=(h, w), mode="bilinear", align_corners=False)
                for k, v in out.items()
            }
            scale = torch.tensor([h / nh, w / nw], device=self.device).view(1, 2, 1, 1)
            out["offset"] = out["offset"] * scale
        classes = out["semantic"].argmax(dim=1)  # index K = void, never a thing
        results = []
        for i in range(x.shape[0]):
            inst = (
                group_instances(
                    classes[i],
                    out["center"][i, 0],
                    out["offset"][i],
                    self.taxonomy.thing_ids,
                    self.meta.grouping,
                )
                if group
                else np.zeros((h, w), np.int32)
            )
            results.append(
                RawPrediction(
                    logits=out["semantic"][i].permute(1, 2, 0).contiguous().cpu().numpy(),
                    heatmap=out["center"][i, 0].cpu().numpy(),
                    offsets=out["offset"][i].cpu().numpy(),
                    instance=inst,
                )
            )
        return results

    def predict_raw(
        self, images: Sequence[np.ndarray], batch_size: int = 4, group: bool = True
    ) -> list[RawPrediction]:
        """Raw outputs per image, in input order. Images of equal size share batches of at most
        ``batch_size``; each image is (H, W, 3) uint8 RGB (checked, with a clear error).
        ``group=False`` skips instance grouping (all instance ids 0)."""
        if batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
        checked = [check_rgb_image(img, f"images[{i}]") for i, img in enumerate(images)]
        by_size: dict[tuple[int, int], list[int]] = {}
        for i, img in enumerate(checked):
            by_size.setdefault(img.shape[:2], []).append(i)
        results: list[RawPrediction | None] = [None] * len(checked)
        for indices in by_size.values():
            for s in range(0, len(indices), batch_size):
                chunk = indices[s : s + batch_size]
                preds = self._run([checked[j] for j in chunk], group)
                for i, r in zip(chunk, preds, strict=True):
                    results[i] = r
        return [r for r in results if r is not None]

    def predict(self, images: Sequence[np.ndarray], batch_size: int = 4) -> list[PerceptionImage]:
        """One :class:`PerceptionImage` per image, at the image's size, in input order."""
        return [r.perception() for r in self.predict_raw(images, batch_size)]


def evaluate_segmentation(
    segmenter: EvidentialSegmenter,
    source: SampleSource,
    max_images: int | None = None,
    progress: bool = False,
) -> dict[str, float | list[float] | int]:
    """Pixel metrics of :mod:`uplam.perception.metrics` over ``source`` at the labels' size.

    Returns ``miou``, ``iou`` (per class), ``pixel_accuracy``, ``error_auroc`` (AUROC of u
    for wrong class-predicted pixels), ``error_rate``, ``pixel_uece`` (fractions) and
    ``images``.
    """
    from tqdm.auto import tqdm

    n = len(source) if max_images is None else min(len(source), max_images)
    meter = SegmentationMeter(segmenter.num_classes)
    for i in tqdm(range(n), desc="validate", leave=False, disable=not progress):
        sample = source[i]
        sample.check_classes(segmenter.num_classes)
        raw = segmenter.predict_raw([sample.image], group=False)[0]
        per = raw.perception()
        meter.update(per.class_map(), per.uncertainty, sample.classes)
    result: dict[str, float | list[float] | int] = dict(meter.summary())
    result["images"] = n
    return result


class CheckpointPerception:
    """Perception provider: runs the network on every camera image of a frame."""

    def __init__(self, segmenter: EvidentialSegmenter, batch_size: int = 4) -> None:
        self.segmenter = segmenter
        self.batch_size = batch_size

    @property
    def taxonomy(self) -> ClassTaxonomy:
        """The classes of the network's channels (the checkpoint's), which a map must share."""
        return self.segmenter.meta.taxonomy

    def __call__(self, frame: Frame) -> Mapping[str, PerceptionImage]:
        if not frame.images:
            raise ValueError(
                f"frame {frame.index} has no camera images for the network checkpoint to run on"
            )
        names = list(frame.images)
        preds = self.segmenter.predict([frame.images[n] for n in names], self.batch_size)
        return dict(zip(names, preds, strict=True))


def checkpoint_provider(args: dict[str, str], device: str) -> CheckpointPerception:
    """Factory of the perception spec ``checkpoint:PATH``."""
    path = args.get("checkpoint", "")
    if not path:
        raise ValueError("perception spec 'checkpoint' needs a path: checkpoint:PATH")
    return CheckpointPerception(EvidentialSegmenter.from_checkpoint(path, device))
