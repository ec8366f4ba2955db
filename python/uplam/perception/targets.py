"""Instance targets of the proposal-free head (Panoptic-DeepLab, Cheng et al. 2020).

For every instance of a thing class: its center of mass (c_y, c_x) in pixels; the heatmap target
is the maximum over instances of exp(-((y - c_y)^2 + (x - c_x)^2) / (2 sigma^2)); the offset
target of each of its pixels is (c_y - y, c_x - x) in pixels. Offsets are only supervised on
pixels that belong to a thing instance. No torch here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class InstanceTargets:
    """heatmap (H, W) float32 in [0, 1]; offsets (2, H, W) float32 (dy, dx) pixels;
    offset_mask (H, W) bool (pixels of a thing instance); areas (H, W) int32 area in pixels of
    the instance each pixel belongs to (0 = none)."""

    heatmap: np.ndarray
    offsets: np.ndarray
    offset_mask: np.ndarray
    areas: np.ndarray


def instance_targets(
    classes: np.ndarray,
    instances: np.ndarray,
    thing_ids: Sequence[int],
    sigma: float,
) -> InstanceTargets:
    """Targets from (H, W) class and instance label images.

    An instance is a pair (class, id) with the class a thing class and id > 0, so the same id
    reused by two classes gives two instances. ``sigma`` in pixels.
    """
    if sigma <= 0:
        raise ValueError(f"sigma: expected > 0, got {sigma}")
    h, w = classes.shape
    heat = np.zeros((h, w), np.float32)
    offsets = np.zeros((2, h, w), np.float32)
    mask = np.zeros((h, w), bool)
    areas = np.zeros((h, w), np.int32)
    things = np.isin(classes, np.asarray(list(thing_ids), dtype=classes.dtype))
    things &= instances > 0
    if not things.any():
        return InstanceTargets(heat, offsets, mask, areas)
    ys, xs = np.nonzero(things)
    keys = classes[ys, xs].astype(np.int64) << 32 | instances[ys, xs].astype(np.int64)
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    n = counts.shape[0]
    cy = np.bincount(inverse, weights=ys, minlength=n) / counts
    cx = np.bincount(inverse, weights=xs, minlength=n) / counts
    offsets[0, ys, xs] = (cy[inverse] - ys).astype(np.float32)
    offsets[1, ys, xs] = (cx[inverse] - xs).astype(np.float32)
    mask[ys, xs] = True
    areas[ys, xs] = counts[inverse].astype(np.int32)
    radius = int(np.ceil(3.0 * sigma))
    for y_c, x_c in zip(cy, cx, strict=True):
        y0, y1 = max(0, int(np.floor(y_c)) - radius), min(h, int(np.ceil(y_c)) + radius + 1)
        x0, x1 = max(0, int(np.floor(x_c)) - radius), min(w, int(np.ceil(x_c)) + radius + 1)
        gy = np.exp(-((np.arange(y0, y1) - y_c) ** 2) / (2.0 * sigma**2))
        gx = np.exp(-((np.arange(x0, x1) - x_c) ** 2) / (2.0 * sigma**2))
        np.maximum(heat[y0:y1, x0:x1], np.outer(gy, gx).astype(np.float32), out=heat[y0:y1, x0:x1])
    return InstanceTargets(heat, offsets, mask, areas)
