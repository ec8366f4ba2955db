"""Evidential street perception from two pretrained networks: TwinLiteNet + ESPNetv2.

Perception spec ``twinlitenet:PATH,espnetv2:PATH`` (provider key ``espnetv2+twinlitenet``).
The result has the paper's K = 4 classes (drivable, marking, sign, light) plus void.

Networks (definitions in :mod:`uplam.perception.networks`, weights given by path):

- TwinLiteNet (BDD100K): two binary heads; ``p_da`` = softmax probability of "drivable area
  present", ``p_ll`` = of "lane line present". Input: the RGB image scaled to fit 640x360
  with its aspect ratio kept and zero padding (letterbox; a KITTI image becomes 640x193),
  values in [0, 1].
- ESPNetv2 s = 2.0 (Cityscapes, 20 channels, background last): ``q`` = softmax over the 20
  channels. Input: the image resized to ``espnet_scale`` times its own size, rounded to
  multiples of 16 (1248x368 for KITTI at scale 1), in [0, 1], ImageNet mean/std.

Both networks' logits are resized back to the image size (bilinear) before the softmax.
Why these input sizes: stretching KITTI's 3.3:1 frames to 640x360 or 1024x512 distorts them
1.9x / 1.65x vertically; on the checked KITTI frames the letterbox found more lane lines and
the native ESPNetv2 scale gave the cleanest road and the fewest spurious classes
(docs/real-data.md).

Fusion into five probabilities per pixel (they sum to 1):

- ``P_sign = q[7]`` (traffic sign), ``P_light = q[6]`` (traffic light); the rest is
  ``m = 1 - P_sign - P_light``.
- ground gate ``g = (q[0] + q[1]) / m`` (road + sidewalk: lane lines and curbs lie on the
  ground), road ``r = q[0] / m``.
- ``P_marking = m * p_ll * g``.
- drivable by noisy-OR of the two networks, ``p_drv = 1 - (1 - p_da) * (1 - r)``
  (TwinLiteNet's drivable head is conservative on KITTI, ESPNetv2's road is not), and
  ``P_drivable = m * (1 - p_ll * g) * p_drv``.
- ``P_void = m * (1 - p_ll * g) * (1 - p_drv)``.

Evidence: each class's logit is the log-odds of its probability,
``o_k = log P_k - log(1 - P_k)`` (P clipped to [1e-6, 1 - 1e-6]), and
``alpha_k = softplus(o_k) + 1 = 1 - log(1 - P_k)`` (:mod:`uplam.perception.adapter`), so
u = K / S lies in (0.22, 1]. Pixels whose largest probability is ``P_void`` are void.
Instances: connected components (8-connected) of the sign and of the light pixels, numbered
from 1 over both classes; components under ``min_instance_pixels`` get id 0.

This module imports torch only when a :class:`StreetPerception` is built; the fusion itself
(:func:`fuse_street_probabilities`, :func:`street_perception_image`) is numpy.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from uplam.classes import PAPER_TAXONOMY
from uplam.data.frame import Frame
from uplam.data.perception_image import PerceptionImage
from uplam.perception.adapter import connected_instances, perception_from_group_probabilities

if TYPE_CHECKING:
    import torch

CITYSCAPES_ROAD = 0
CITYSCAPES_SIDEWALK = 1
CITYSCAPES_TRAFFIC_LIGHT = 6
CITYSCAPES_TRAFFIC_SIGN = 7
CITYSCAPES_CHANNELS = 20
TWINLITENET_SIZE = (360, 640)  # (H, W)
ESPNET_MULTIPLE = 16
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DEFAULT_MIN_INSTANCE_PIXELS = 20


def fuse_street_probabilities(
    drivable: np.ndarray, lanes: np.ndarray, cityscapes: np.ndarray
) -> np.ndarray:
    """Combine the two networks' probabilities into (H, W, 5) float64 probabilities of
    drivable, marking, sign, light, void (the formulas of the module docstring).

    drivable, lanes: (H, W) TwinLiteNet ``p_da``, ``p_ll`` in [0, 1];
    cityscapes: (H, W, 20) ESPNetv2 softmax probabilities.
    """
    p_da = np.asarray(drivable, dtype=np.float64)
    p_ll = np.asarray(lanes, dtype=np.float64)
    q = np.asarray(cityscapes, dtype=np.float64)
    if p_da.ndim != 2 or p_ll.shape != p_da.shape:
        raise ValueError(
            f"drivable, lanes: expected two (H, W) arrays, got {p_da.shape}, {p_ll.shape}"
        )
    if q.shape != (*p_da.shape, CITYSCAPES_CHANNELS):
        raise ValueError(
            f"cityscapes: expected shape {(*p_da.shape, CITYSCAPES_CHANNELS)}, got {q.shape}"
        )
    p_sign = q[:, :, CITYSCAPES_TRAFFIC_SIGN]
    p_light = q[:, :, CITYSCAPES_TRAFFIC_LIGHT]
    rest = np.clip(1.0 - p_sign - p_light, 0.0, 1.0)
    safe = np.maximum(rest, 1e-12)
    road = np.clip(q[:, :, CITYSCAPES_ROAD] / safe, 0.0, 1.0)
    ground = np.clip((q[:, :, CITYSCAPES_ROAD] + q[:, :, CITYSCAPES_SIDEWALK]) / safe, 0.0, 1.0)
    marking = np.clip(p_ll, 0.0, 1.0) * ground
    p_drv = 1.0 - (1.0 - np.clip(p_da, 0.0, 1.0)) * (1.0 - road)
    out = np.empty((*p_da.shape, 5), dtype=np.float64)
    out[:, :, 0] = rest * (1.0 - marking) * p_drv
    out[:, :, 1] = rest * marking
    out[:, :, 2] = p_sign
    out[:, :, 3] = p_light
    out[:, :, 4] = rest * (1.0 - marking) * (1.0 - p_drv)
    return out


def street_perception_image(
    probabilities: np.ndarray, min_instance_pixels: int = DEFAULT_MIN_INSTANCE_PIXELS
) -> PerceptionImage:
    """(H, W, 5) fused probabilities -> PerceptionImage with sign/light instance ids."""
    base = perception_from_group_probabilities(probabilities)
    ids = connected_instances(
        base.class_map(), PAPER_TAXONOMY.thing_ids, min_pixels=min_instance_pixels
    )
    return PerceptionImage(alpha=base.alpha, instance=ids, valid=base.valid, logits=base.logits)


class StreetPerception:
    """Provider ``frame -> {camera: PerceptionImage}`` running TwinLiteNet and ESPNetv2.

    twinlitenet, espnetv2: checkpoint paths; device: a torch device name (``"cpu"``,
    ``"cuda"``); espnet_scale: ESPNetv2 input size relative to the image;
    min_instance_pixels: smallest sign/light component that gets an instance id.
    """

    def __init__(
        self,
        twinlitenet: str | Path,
        espnetv2: str | Path,
        device: str = "cpu",
        espnet_scale: float = 1.0,
        min_instance_pixels: int = DEFAULT_MIN_INSTANCE_PIXELS,
    ) -> None:
        import torch

        from uplam.perception.networks.checkpoints import load_espnetv2, load_twinlitenet

        if not espnet_scale > 0:
            raise ValueError(f"espnet_scale: expected > 0, got {espnet_scale}")
        self.device = torch.device(device)
        self.twinlitenet = load_twinlitenet(twinlitenet).to(self.device)
        self.espnetv2 = load_espnetv2(espnetv2).to(self.device)
        self.espnet_scale = float(espnet_scale)
        self.min_instance_pixels = int(min_instance_pixels)
        self._mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)

    def __call__(self, frame: Frame) -> Mapping[str, PerceptionImage]:
        if not frame.images:
            raise ValueError(f"frame {frame.index} has no camera images to run perception on")
        return {name: self.perceive(image) for name, image in frame.images.items()}

    def perceive(self, image: np.ndarray) -> PerceptionImage:
        """(H, W, 3) uint8 RGB -> evidential PerceptionImage (paper classes)."""
        return street_perception_image(self.probabilities(image), self.min_instance_pixels)

    def probabilities(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> (H, W, 5) fused probabilities (see the module docstring)."""
        outputs = self.network_probabilities(image)
        return fuse_street_probabilities(
            outputs["drivable"], outputs["lanes"], outputs["cityscapes"]
        )

    def network_probabilities(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """Each network's own output at image size: ``drivable`` (H, W), ``lanes`` (H, W)
        (TwinLiteNet probabilities of "present") and ``cityscapes`` (H, W, 20)."""
        import torch

        x = _image_tensor(image, self.device)
        with torch.inference_mode():
            da, ll = self._run_twinlitenet(x)
            city = self._run_espnetv2(x)
        return {
            "drivable": torch.softmax(da, dim=1)[0, 1].double().cpu().numpy(),
            "lanes": torch.softmax(ll, dim=1)[0, 1].double().cpu().numpy(),
            "cityscapes": torch.softmax(city, dim=1)[0].permute(1, 2, 0).double().cpu().numpy(),
        }

    def _run_twinlitenet(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        from torch.nn import functional as F  # noqa: N812 (the usual name)

        h, w = x.shape[-2:]
        th, tw = TWINLITENET_SIZE
        scale = min(th / h, tw / w)
        sh, sw = max(1, round(h * scale)), max(1, round(w * scale))
        top, left = (th - sh) // 2, (tw - sw) // 2
        resized = F.interpolate(x, (sh, sw), mode="bilinear", align_corners=False, antialias=True)
        boxed = F.pad(resized, (left, tw - sw - left, top, th - sh - top), value=0.0)
        heads = self.twinlitenet(boxed)
        return tuple(  # type: ignore[return-value]
            F.interpolate(
                z[:, :, top : top + sh, left : left + sw],
                (h, w),
                mode="bilinear",
                align_corners=False,
            )
            for z in heads
        )

    def _run_espnetv2(self, x: torch.Tensor) -> torch.Tensor:
        from torch.nn import functional as F  # noqa: N812 (the usual name)

        h, w = x.shape[-2:]
        size = tuple(
            max(ESPNET_MULTIPLE, round(n * self.espnet_scale / ESPNET_MULTIPLE) * ESPNET_MULTIPLE)
            for n in (h, w)
        )
        resized = F.interpolate(x, size, mode="bilinear", align_corners=False)
        logits = self.espnetv2((resized - self._mean) / self._std)
        return F.interpolate(logits, (h, w), mode="bilinear", align_corners=False)


def _image_tensor(image: np.ndarray, device: Any) -> torch.Tensor:
    import torch

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image: expected (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    t = torch.from_numpy(img.copy()).to(device)  # frame images are read-only
    return t.permute(2, 0, 1)[None].float() / 255.0


def street_provider(args: dict[str, str], device: str) -> StreetPerception:
    """Factory for the perception spec ``twinlitenet:PATH,espnetv2:PATH``."""
    paths = {}
    for kind in ("twinlitenet", "espnetv2"):
        arg = args.get(kind, "")
        if not arg:
            raise ValueError(
                f"perception spec: {kind} needs a checkpoint path, e.g. "
                "twinlitenet:weights/twinlitenet_bdd100k_best.pth,"
                "espnetv2:weights/espnetv2_s2.0_cityscapes_1024x512.pth"
            )
        paths[kind] = Path(arg).expanduser()
    return StreetPerception(paths["twinlitenet"], paths["espnetv2"], device=device)
