"""Tiny generated data for the perception-network tests: a Mapillary Vistas v2.0 folder and an
in-memory drive with camera labels (the interface of the synthetic drive)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from uplam.classes import VOID_ID
from uplam.perception.mapillary import MAPILLARY_V2_LABELS

# a few real v2.0 labels outside SPEC's mapping (all void for us)
OTHER_LABELS = {
    4: ("construction--barrier--curb", "Curb"),
    24: ("construction--flat--sidewalk", "Sidewalk"),
    61: ("nature--sky", "Sky"),
    108: ("object--vehicle--car", "Car"),
}


def _label_names() -> dict[int, tuple[str, str]]:
    return {**MAPILLARY_V2_LABELS, **OTHER_LABELS}


def make_mapillary_v2(
    root: Path, split: str = "training", n_images: int = 2, h: int = 24, w: int = 32
) -> list[dict[str, np.ndarray]]:
    """Write images, v2.0 labels/instances/panoptic PNGs, panoptic_2020.json and
    config_v2.0.json; return per image the expected paper classes and Mapillary segments."""
    rng = np.random.default_rng(7)
    base = root / split
    for sub in ("images", "v2.0/labels", "v2.0/instances", "v2.0/panoptic"):
        (base / sub).mkdir(parents=True, exist_ok=True)
    names = _label_names()
    config = {
        "labels": [
            {"name": names.get(i, (f"void--dummy-{i}", f"Dummy {i}"))[0], "id": i}
            for i in range(124)
        ]
    }
    (root / "config_v2.0.json").write_text(json.dumps(config))
    # category ids deliberately unrelated to label ids: the reader must match by name
    cat_of_label = {lab: 1000 + 7 * j for j, lab in enumerate(sorted(names))}
    categories = [
        {"id": cat_of_label[lab], "name": names[lab][1], "supercategory": names[lab][0]}
        for lab in sorted(names)
    ]
    annotations = []
    expected = []
    for n in range(n_images):
        label = np.full((h, w), 61, np.int64)  # sky
        index = np.zeros((h, w), np.int64)
        label[h // 2 :] = 21  # road
        label[h // 2 :, 2:4] = 24  # sidewalk (void for us)
        label[h // 2 :, 5] = 4  # curb (void under SPEC's id table)
        label[h // 2 :, w // 2] = 36  # solid line
        label[h - 3 :, w // 2 + 3 : w // 2 + 6] = 55  # marking-only dashed
        label[2:6, 2:6], index[2:6, 2:6] = 100, 0  # sign, instance 0 of label 100
        label[2:6, 8:12], index[2:6, 8:12] = 100, 1  # second sign of the same label
        label[7:10, 2:5], index[7:10, 2:5] = 96, 0  # ambiguous sign
        label[2:8, 14:16], index[2:8, 14:16] = 90, 0  # light
        label[2:8, 18:20], index[2:8, 18:20] = 95, 3  # another light
        label[h // 2 + 2 : h // 2 + 6, 20:26], index[h // 2 + 2 : h // 2 + 6, 20:26] = 108, 0
        if n % 2:
            label[10, :] = 61
        stem = f"img{n:03d}"
        image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        Image.fromarray(image).save(base / "images" / f"{stem}.jpg", quality=95)
        Image.fromarray(label.astype(np.uint8), mode="L").convert("P").save(
            base / "v2.0/labels" / f"{stem}.png"
        )
        Image.fromarray((label * 256 + index).astype(np.uint16)).save(
            base / "v2.0/instances" / f"{stem}.png"
        )
        # panoptic: one segment per (label, index); segment id = R + 256 G + 256^2 B
        pairs, seg_index = np.unique(label * 256 + index, return_inverse=True)
        seg_ids = 5 + 300 * np.arange(len(pairs))  # spans more than one byte
        seg = seg_ids[seg_index.reshape(h, w)]
        rgb = np.stack([seg % 256, (seg // 256) % 256, seg // 65536], axis=-1).astype(np.uint8)
        Image.fromarray(rgb).save(base / "v2.0/panoptic" / f"{stem}.png")
        segments = [
            {
                "id": int(seg_ids[j]),
                "category_id": cat_of_label[int(p // 256)],
                "iscrowd": 0,
                "area": int(np.sum(seg_index == j)),
            }
            for j, p in enumerate(pairs)
        ]
        annotations.append(
            {"file_name": f"{stem}.png", "image_id": stem, "segments_info": segments}
        )
        classes = np.full((h, w), VOID_ID, np.uint8)
        classes[label == 21] = 0
        classes[(label >= 35) & (label <= 58)] = 1
        classes[(label >= 96) & (label <= 103)] = 2
        classes[(label >= 90) & (label <= 95)] = 3
        expected.append({"classes": classes, "label": label, "index": index, "image": image})
    panoptic = {"categories": categories, "annotations": annotations, "images": []}
    (base / "v2.0/panoptic/panoptic_2020.json").write_text(json.dumps(panoptic))
    return expected


class FakeDrive:
    """In-memory drive with ``labels(index, camera)`` and ``image(index, camera)``: road (0)
    with a marking line (1), a few signs (2) and lights (3) on a void background; each class
    has its own colour plus noise, so a small network can learn it."""

    camera_names = ("front",)
    palette = np.array([[110, 110, 120], [240, 240, 240], [30, 60, 220], [20, 200, 60]])

    def __init__(self, n: int = 8, h: int = 32, w: int = 48, seed: int = 0) -> None:
        self.n, self.h, self.w, self.seed = n, h, w, seed

    def __len__(self) -> int:
        return self.n

    def _generate(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rng = np.random.default_rng([self.seed, i])
        h, w = self.h, self.w
        cls = np.full((h, w), VOID_ID, np.uint8)
        inst = np.zeros((h, w), np.int32)
        horizon = h // 2 + int(rng.integers(-2, 3))
        cls[horizon:] = 0
        x0 = w // 2 + int(rng.integers(-4, 5))
        cls[horizon:, x0 : x0 + 2] = 1
        for k in range(2):
            y, x = int(rng.integers(1, horizon - 7)), 4 + 20 * k + int(rng.integers(0, 6))
            c = 2 if k == 0 else 3
            hh, ww = (5, 5) if c == 2 else (6, 3)
            cls[y : y + hh, x : x + ww] = c
            inst[y : y + hh, x : x + ww] = k + 1
        img = np.empty((h, w, 3))
        img[:] = rng.uniform(60, 200, 3)
        for c in range(4):
            img[cls == c] = self.palette[c]
        img += rng.normal(0, 10, img.shape)
        return np.clip(img, 0, 255).astype(np.uint8), cls, inst

    def image(self, i: int, camera: str) -> np.ndarray:
        return self._generate(i)[0]

    def labels(self, i: int, camera: str) -> tuple[np.ndarray, np.ndarray]:
        _, cls, inst = self._generate(i)
        return cls, inst
