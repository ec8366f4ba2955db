"""Seeded, spatially smooth Gaussian noise fields."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def coarse_noise(
    rng: np.random.Generator, shape: tuple[int, int], channels: int, correlation_px: float
) -> tuple[np.ndarray, int]:
    """Smooth unit-variance noise on a grid coarser than ``shape`` by the returned factor.

    White noise on a grid coarser by ``f = max(1, correlation_px // 2)`` (size
    ``(H // f + 2, W // f + 2, channels)``) is smoothed with a Gaussian of
    ``correlation_px / f`` coarse pixels and scaled to unit variance (a 2-D Gaussian filter of
    width sigma leaves white noise a variance of 1 / (4 pi sigma^2)). Returns (field, f);
    :func:`upsample_linear` brings it to full size.
    """
    h, w = shape
    factor = max(1, int(correlation_px // 2))
    hc, wc = h // factor + 2, w // factor + 2
    sigma = correlation_px / factor
    white = rng.standard_normal((hc, wc, channels), dtype=np.float32)
    smooth = ndimage.gaussian_filter(white, (sigma, sigma, 0.0), mode="wrap")
    smooth *= np.float32(np.sqrt(4.0 * np.pi) * sigma)
    return smooth, factor


def smooth_noise(
    rng: np.random.Generator, shape: tuple[int, int], channels: int, correlation_px: float
) -> np.ndarray:
    """(H, W, channels) float32 noise, about unit variance, correlated over ``correlation_px``
    (:func:`coarse_noise`, upsampled bilinearly). Deterministic for a generator state."""
    smooth, factor = coarse_noise(rng, shape, channels, correlation_px)
    if factor == 1:
        return np.ascontiguousarray(smooth[: shape[0], : shape[1]])
    return upsample_linear(smooth, shape, factor)


def subsample(image: np.ndarray, factor: int, shape: tuple[int, int]) -> np.ndarray:
    """(H, W, C) -> every factor-th pixel (block centers), edge-padded to ``shape``."""
    start = factor // 2
    sub = image[start::factor, start::factor]
    hb, wb = min(sub.shape[0], shape[0]), min(sub.shape[1], shape[1])
    sub = sub[:hb, :wb]
    return np.pad(sub, ((0, shape[0] - hb), (0, shape[1] - wb), (0, 0)), mode="edge")


def upsample_linear(coarse: np.ndarray, shape: tuple[int, int], factor: int) -> np.ndarray:
    """Bilinear upsampling of (hc, wc, C) float32 to (H, W, C): output pixel i sits at coarse
    coordinate i / factor; needs hc >= H / factor + 1 and wc >= W / factor + 1."""
    h, w = shape
    hc, wc, c = coarse.shape
    if (hc - 1) * factor < h or (wc - 1) * factor < w:
        raise ValueError(f"coarse: {coarse.shape} is too small for {shape} at factor {factor}")
    a = (np.arange(factor, dtype=np.float32) / factor)[None, :, None, None]
    rows = coarse[:-1, None] * (1.0 - a)
    rows += coarse[1:, None] * a
    rows = rows.reshape((hc - 1) * factor, wc, c)[:h]
    b = a.reshape(1, 1, factor, 1)
    out = rows[:, :-1, None] * (1.0 - b)
    out += rows[:, 1:, None] * b
    return out.reshape(h, (wc - 1) * factor, c)[:, :w]
