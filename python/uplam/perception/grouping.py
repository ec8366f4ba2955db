"""Grouping thing pixels into instances from the center heatmap and offsets (PyTorch).

As Panoptic-DeepLab (Cheng et al. 2020): centers are the heatmap's local maxima (a max-pool of
``nms_kernel`` keeps a pixel only where it equals the pooled value) above ``center_threshold``,
at most ``max_instances`` of them, strongest first. Each pixel of a thing class votes for the
position (y + dy, x + dx) and joins the nearest center. Unlike Panoptic-DeepLab, which lets the
majority class of a group name it, an instance here never mixes classes: pixels of different
thing classes that join one center form separate instances, so every instance id has exactly
one class. Instances smaller than ``min_instance_pixels`` are dropped (id 0). Ids are 1..n in
order of (class, center strength).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as nnf

from uplam.config.training import InstanceGroupingConfig

_CHUNK = 1 << 18


def find_centers(heatmap: torch.Tensor, config: InstanceGroupingConfig) -> torch.Tensor:
    """(H, W) heatmap -> (N, 2) float (y, x) of the kept peaks, strongest first."""
    h = heatmap[None, None]
    k = config.nms_kernel
    pooled = nnf.max_pool2d(h, kernel_size=k, stride=1, padding=k // 2)
    keep = (h == pooled) & (h > config.center_threshold)
    scores = h[keep]
    if scores.numel() == 0:
        return torch.zeros((0, 2), dtype=heatmap.dtype, device=heatmap.device)
    ys, xs = torch.nonzero(keep[0, 0], as_tuple=True)
    order = torch.argsort(scores, descending=True, stable=True)[: config.max_instances]
    return torch.stack([ys[order], xs[order]], dim=1).to(heatmap.dtype)


def group_instances(
    classes: torch.Tensor,
    heatmap: torch.Tensor,
    offsets: torch.Tensor,
    thing_ids: Sequence[int],
    config: InstanceGroupingConfig,
) -> np.ndarray:
    """Instance ids (H, W) int32 (0 = none).

    classes: (H, W) integer class per pixel (any value outside ``thing_ids`` is not a thing);
    heatmap: (H, W); offsets: (2, H, W) (dy, dx) in pixels of this resolution.
    """
    hgt, wid = classes.shape
    out = np.zeros((hgt, wid), np.int32)
    if not thing_ids:
        return out
    things = torch.zeros_like(classes, dtype=torch.bool)
    for c in thing_ids:
        things |= classes == int(c)
    if not bool(things.any()):
        return out
    centers = find_centers(heatmap, config)
    if centers.shape[0] == 0:
        return out
    ys, xs = torch.nonzero(things, as_tuple=True)
    votes = torch.stack(
        [ys.to(offsets.dtype) + offsets[0, ys, xs], xs.to(offsets.dtype) + offsets[1, ys, xs]],
        dim=1,
    )
    nearest = torch.empty(ys.shape[0], dtype=torch.long, device=classes.device)
    for s in range(0, ys.shape[0], _CHUNK):
        d = torch.cdist(votes[s : s + _CHUNK], centers)
        nearest[s : s + _CHUNK] = d.argmin(dim=1)
    pix_cls = classes[ys, xs].long()
    n_c = centers.shape[0]
    key = pix_cls * n_c + nearest
    uniq, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    keep = counts >= config.min_instance_pixels
    new_ids = torch.zeros(uniq.shape[0], dtype=torch.int32, device=classes.device)
    new_ids[keep] = torch.arange(1, int(keep.sum()) + 1, dtype=torch.int32, device=classes.device)
    ids = new_ids[inverse]
    out[ys.cpu().numpy(), xs.cpu().numpy()] = ids.cpu().numpy()
    return out
