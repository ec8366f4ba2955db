"""Seeded augmentation of labelled images: random rescale, crop and horizontal flip.

Images are resampled bilinearly (Pillow, antialiased when shrinking), label images with nearest
neighbour so that no new labels appear. Every random draw comes from the ``rng`` passed in, so
the same generator state gives the same sample.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from uplam.perception.samples import IGNORE_ID, SegmentationSample


def scaled_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """(round(height * scale), round(width * scale)), at least 1 x 1."""
    return max(1, round(height * scale)), max(1, round(width * scale))


def resize_image(image: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (h, w, 3) uint8, bilinear."""
    h, w = size_hw
    if image.shape[:2] == (h, w):
        return image
    return np.asarray(Image.fromarray(image).resize((w, h), Image.Resampling.BILINEAR))


def resize_labels(labels: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8 or int32 label image -> (h, w), nearest neighbour, same dtype."""
    h, w = size_hw
    if labels.shape == (h, w):
        return labels
    if labels.dtype == np.uint8:
        return np.asarray(Image.fromarray(labels).resize((w, h), Image.Resampling.NEAREST))
    as_int = np.ascontiguousarray(labels, dtype=np.int32)
    out = np.asarray(Image.fromarray(as_int, mode="I").resize((w, h), Image.Resampling.NEAREST))
    return out.astype(labels.dtype, copy=False)


def resize_sample(sample: SegmentationSample, scale: float) -> SegmentationSample:
    """The sample resized by ``scale`` (image bilinear, labels nearest)."""
    if scale == 1.0:
        return sample
    size = scaled_size(sample.height, sample.width, scale)
    return SegmentationSample(
        image=resize_image(sample.image, size),
        classes=resize_labels(sample.classes, size),
        instances=resize_labels(sample.instances, size),
        name=sample.name,
    )


def random_scale_crop_flip(
    sample: SegmentationSample,
    rng: np.random.Generator,
    crop_hw: tuple[int, int],
    scale_range: tuple[float, float] = (0.5, 2.0),
    hflip: bool = True,
) -> SegmentationSample:
    """Rescale by s ~ U(scale_range), take a random ``crop_hw`` window, flip with p = 0.5.

    Where the rescaled image is smaller than the crop, the window extends past it: those pixels
    get image value 0 and label ``IGNORE_ID`` (no loss). The output is always ``crop_hw``.
    """
    ch, cw = int(crop_hw[0]), int(crop_hw[1])
    if ch < 1 or cw < 1:
        raise ValueError(f"crop_hw: expected positive sizes, got {crop_hw}")
    lo, hi = float(scale_range[0]), float(scale_range[1])
    s = float(rng.uniform(lo, hi)) if hi > lo else lo
    size = scaled_size(sample.height, sample.width, s)
    image = resize_image(sample.image, size)
    classes = resize_labels(sample.classes, size)
    instances = resize_labels(sample.instances, size)
    h, w = size
    # A window offset in [min(0, h - ch), max(0, h - ch)]: inside the image when it is larger,
    # a random placement of the image inside the window when it is smaller.
    y0 = int(rng.integers(min(0, h - ch), max(0, h - ch) + 1))
    x0 = int(rng.integers(min(0, w - cw), max(0, w - cw) + 1))
    out_img = np.zeros((ch, cw, 3), np.uint8)
    out_cls = np.full((ch, cw), IGNORE_ID, np.uint8)
    out_ins = np.zeros((ch, cw), np.int32)
    sy0, sx0 = max(y0, 0), max(x0, 0)
    sy1, sx1 = min(y0 + ch, h), min(x0 + cw, w)
    dy0, dx0 = sy0 - y0, sx0 - x0
    dy1, dx1 = dy0 + (sy1 - sy0), dx0 + (sx1 - sx0)
    out_img[dy0:dy1, dx0:dx1] = image[sy0:sy1, sx0:sx1]
    out_cls[dy0:dy1, dx0:dx1] = classes[sy0:sy1, sx0:sx1]
    out_ins[dy0:dy1, dx0:dx1] = instances[sy0:sy1, sx0:sx1]
    if hflip and rng.random() < 0.5:
        out_img = out_img[:, ::-1]
        out_cls = out_cls[:, ::-1]
        out_ins = out_ins[:, ::-1]
    return SegmentationSample(
        image=np.ascontiguousarray(out_img),
        classes=np.ascontiguousarray(out_cls),
        instances=np.ascontiguousarray(out_ins),
        name=sample.name,
    )
