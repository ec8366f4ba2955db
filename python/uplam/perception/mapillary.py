"""Mapillary Vistas v2.0 reader (the paper's training data), mapped to the paper's classes
(other classes: ``class_ids``, see :func:`mapillary_v2_lut`).

Folder layout of the official download (``<root>`` holds ``config_v2.0.json``)::

    <root>/<split>/images/<key>.jpg                 RGB images
    <root>/<split>/v2.0/labels/<key>.png            8-bit palette PNG, pixel = label id 0..123
    <root>/<split>/v2.0/instances/<key>.png         16-bit PNG, pixel = label id * 256 + index
    <root>/<split>/v2.0/panoptic/<key>.png          RGB PNG, segment id = R + 256 G + 256^2 B
    <root>/<split>/v2.0/panoptic/panoptic_2020.json COCO-panoptic segments per image

with ``<split>`` ``training`` or ``validation`` (``testing`` has no labels). Class mapping of
SPEC 1, by v2.0 label id: drivable = 21 (``construction--flat--road``), marking = 35..58
(``marking--*`` and ``marking-only--*``), light = 90..95 (``object--traffic-light--*``),
sign = 96..103 (``object--traffic-sign--*``), every other label void. Curbs
(``construction--barrier--curb``, 4) are void under this mapping although SPEC's class name
says "markings incl. curbs": the id table of SPEC holds; pass ``extra_ids`` to add them.

Instances come from the 16-bit instance PNGs (``value // 256`` is the label id, ``value % 256``
the instance index within that label), or, where those are absent, from the panoptic PNG and
JSON, whose categories are matched to the v2.0 labels by name (their ids are not the label ids,
so ids are never trusted). Crowd segments keep their class and get no instance id.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image, UnidentifiedImageError

from uplam.classes import PAPER_TAXONOMY, VOID_ID, ClassTaxonomy
from uplam.perception.samples import SegmentationSample

# v2.0 label id -> (machine name, readable name), from config_v2.0.json, for the labels SPEC 1
# maps; every other id is void.
MAPILLARY_V2_LABELS: dict[int, tuple[str, str]] = {
    21: ("construction--flat--road", "Road"),
    35: ("marking--continuous--dashed", "Lane Marking - Dashed Line"),
    36: ("marking--continuous--solid", "Lane Marking - Straight Line"),
    37: ("marking--continuous--zigzag", "Lane Marking - Zigzag Line"),
    38: ("marking--discrete--ambiguous", "Lane Marking - Ambiguous"),
    39: ("marking--discrete--arrow--left", "Lane Marking - Arrow (Left)"),
    40: ("marking--discrete--arrow--other", "Lane Marking - Arrow (Other)"),
    41: ("marking--discrete--arrow--right", "Lane Marking - Arrow (Right)"),
    42: (
        "marking--discrete--arrow--split-left-or-straight",
        "Lane Marking - Arrow (Split Left or Straight)",
    ),
    43: (
        "marking--discrete--arrow--split-right-or-straight",
        "Lane Marking - Arrow (Split Right or Straight)",
    ),
    44: ("marking--discrete--arrow--straight", "Lane Marking - Arrow (Straight)"),
    45: ("marking--discrete--crosswalk-zebra", "Lane Marking - Crosswalk"),
    46: ("marking--discrete--give-way-row", "Lane Marking - Give Way (Row)"),
    47: ("marking--discrete--give-way-single", "Lane Marking - Give Way (Single)"),
    48: ("marking--discrete--hatched--chevron", "Lane Marking - Hatched (Chevron)"),
    49: ("marking--discrete--hatched--diagonal", "Lane Marking - Hatched (Diagonal)"),
    50: ("marking--discrete--other-marking", "Lane Marking - Other"),
    51: ("marking--discrete--stop-line", "Lane Marking - Stop Line"),
    52: ("marking--discrete--symbol--bicycle", "Lane Marking - Symbol (Bicycle)"),
    53: ("marking--discrete--symbol--other", "Lane Marking - Symbol (Other)"),
    54: ("marking--discrete--text", "Lane Marking - Text"),
    55: ("marking-only--continuous--dashed", "Lane Marking (only) - Dashed Line"),
    56: ("marking-only--discrete--crosswalk-zebra", "Lane Marking (only) - Crosswalk"),
    57: ("marking-only--discrete--other-marking", "Lane Marking (only) - Other"),
    58: ("marking-only--discrete--text", "Lane Marking (only) - Test"),
    90: ("object--traffic-light--general-single", "Traffic Light - General (Single)"),
    91: ("object--traffic-light--pedestrians", "Traffic Light - Pedestrians"),
    92: ("object--traffic-light--general-upright", "Traffic Light - General (Upright)"),
    93: ("object--traffic-light--general-horizontal", "Traffic Light - General (Horizontal)"),
    94: ("object--traffic-light--cyclists", "Traffic Light - Cyclists"),
    95: ("object--traffic-light--other", "Traffic Light - Other"),
    96: ("object--traffic-sign--ambiguous", "Traffic Sign - Ambiguous"),
    97: ("object--traffic-sign--back", "Traffic Sign (Back)"),
    98: ("object--traffic-sign--direction-back", "Traffic Sign - Direction (Back)"),
    99: ("object--traffic-sign--direction-front", "Traffic Sign - Direction (Front)"),
    100: ("object--traffic-sign--front", "Traffic Sign (Front)"),
    101: ("object--traffic-sign--information-parking", "Traffic Sign - Parking"),
    102: ("object--traffic-sign--temporary-back", "Traffic Sign - Temporary (Back)"),
    103: ("object--traffic-sign--temporary-front", "Traffic Sign - Temporary (Front)"),
}

# paper class name -> Mapillary v2.0 label ids (SPEC 1)
MAPILLARY_V2_CLASS_IDS: dict[str, tuple[int, ...]] = {
    "drivable": (21,),
    "marking": tuple(range(35, 59)),
    "sign": tuple(range(96, 104)),
    "light": tuple(range(90, 96)),
}

MAPILLARY_V2_NUM_LABELS = 124
SPLITS = ("training", "validation")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
PANOPTIC_JSON = "panoptic_2020.json"

Annotation = Literal["auto", "instances", "panoptic"]


def mapillary_v2_lut(
    taxonomy: ClassTaxonomy = PAPER_TAXONOMY,
    class_ids: Mapping[str, Sequence[int]] = MAPILLARY_V2_CLASS_IDS,
    extra_ids: Mapping[str, Sequence[int]] | None = None,
) -> np.ndarray:
    """(65536,) uint8 lookup table: Mapillary v2.0 label id -> class id of ``taxonomy``.

    ``class_ids`` maps class names to label ids (``extra_ids`` adds ids to it); classes are
    matched by name, so the ids follow the taxonomy's order. It must name every class of the
    taxonomy (a class without training pixels cannot be learned) and no other name
    (ValueError). Every label id not listed maps to ``VOID_ID``; a label id given to two
    classes is refused. The default, :data:`MAPILLARY_V2_CLASS_IDS` (SPEC 1), names the
    paper's four classes (drivable, marking, sign, light), so it covers a taxonomy of exactly
    those names (in any order, with any colors and thing flags) and nothing else: other
    classes need ``class_ids`` naming each of them.
    """
    lut = np.full(65536, VOID_ID, dtype=np.uint8)
    table: dict[str, list[int]] = {k: list(v) for k, v in class_ids.items()}
    for name, ids in (extra_ids or {}).items():
        table.setdefault(name, []).extend(int(i) for i in ids)
    missing = [n for n in taxonomy.names if n not in table]
    unknown = [n for n in table if n not in taxonomy.names]
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"no Mapillary labels for classes {missing}")
        if unknown:
            parts.append(f"labels given to {unknown}, which are not classes of the taxonomy")
        raise ValueError(
            f"class mapping: {'; '.join(parts)} (taxonomy: {', '.join(taxonomy.names)}); "
            "give class_ids naming each class of the taxonomy"
        )
    seen: dict[int, str] = {}
    for name, ids in table.items():
        cls = taxonomy.id_of(name)
        for i in ids:
            if not 0 <= int(i) < 65536:
                raise ValueError(f"class mapping: label id {i} of {name!r} is out of range")
            if int(i) in seen and seen[int(i)] != name:
                raise ValueError(
                    f"class mapping: label id {i} given to both {seen[int(i)]!r} and {name!r}"
                )
            seen[int(i)] = name
            lut[int(i)] = cls
    return lut


def _read_png(path: Path, what: str) -> np.ndarray:
    try:
        with Image.open(path) as img:
            img.load()
            return np.asarray(img)
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} not found: {path}") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"{what} {path} is not a readable image ({exc})") from exc


def read_rgb(path: Path) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB (grey and palette images are converted)."""
    try:
        with Image.open(path) as img:
            return np.asarray(img.convert("RGB"))
    except FileNotFoundError:
        raise FileNotFoundError(f"image not found: {path}") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"image {path} is not a readable image ({exc})") from exc


def _check_config(root: Path) -> None:
    """If ``config_v2.0.json`` is present, check that its names agree with our id table."""
    path = root / "config_v2.0.json"
    if not path.is_file():
        return
    try:
        labels = json.loads(path.read_text(encoding="utf-8"))["labels"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a Mapillary config (expected a 'labels' list)") from exc
    names = [str(lab.get("name", "")) for lab in labels]
    groups = {
        g: {MAPILLARY_V2_LABELS[i][0] for i in ids} for g, ids in MAPILLARY_V2_CLASS_IDS.items()
    }
    for group, ids in MAPILLARY_V2_CLASS_IDS.items():
        for i in ids:
            if i >= len(names) or names[i] not in groups[group]:
                got = names[i] if i < len(names) else "nothing"
                raise ValueError(
                    f"{path}: label {i} is {got!r}, expected a {group} label of Mapillary "
                    "Vistas v2.0; is this the v1.2 config or another dataset?"
                )


class MapillaryVistasV2:
    """Labelled images of one split of Mapillary Vistas v2.0 (a :class:`SampleSource`).

    root: the extracted dataset (holding ``training/`` and ``validation/``).
    split: ``"training"`` or ``"validation"``.
    annotation: ``"instances"`` (16-bit instance PNGs), ``"panoptic"`` (panoptic PNG + JSON) or
        ``"auto"`` (instances where that folder exists, else panoptic).
    taxonomy, class_ids, extra_ids: target classes and the label ids of each; see
        :func:`mapillary_v2_lut` (the default ids cover the paper's classes only).
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "training",
        annotation: Annotation = "auto",
        taxonomy: ClassTaxonomy = PAPER_TAXONOMY,
        extra_ids: Mapping[str, Sequence[int]] | None = None,
        class_ids: Mapping[str, Sequence[int]] = MAPILLARY_V2_CLASS_IDS,
    ) -> None:
        self.root = Path(root)
        if split not in SPLITS:
            raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
        base = self.root / split
        if not self.root.is_dir():
            raise FileNotFoundError(f"Mapillary Vistas root not found: {self.root}")
        if not base.is_dir():
            raise FileNotFoundError(f"Mapillary Vistas split folder not found: {base}")
        _check_config(self.root)
        self.split = split
        self.taxonomy = taxonomy
        self._lut = mapillary_v2_lut(taxonomy, class_ids, extra_ids)
        self._thing_lut = np.isin(self._lut, np.asarray(taxonomy.thing_ids, dtype=np.uint8))
        self._images_dir = base / "images"
        ann = base / "v2.0"
        self._instances_dir = ann / "instances"
        self._panoptic_dir = ann / "panoptic"
        if annotation == "auto":
            annotation = "instances" if self._instances_dir.is_dir() else "panoptic"
        if annotation not in ("instances", "panoptic"):
            raise ValueError(f"annotation: expected auto, instances or panoptic, got {annotation}")
        self.annotation = annotation
        if not self._images_dir.is_dir():
            raise FileNotFoundError(f"Mapillary Vistas images folder not found: {self._images_dir}")
        self._images = sorted(
            p for p in self._images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES
        )
        if not self._images:
            raise ValueError(f"no images (*.jpg) in {self._images_dir}")
        self._segments: dict[str, list[dict]] = {}
        self._category_lut: dict[int, tuple[int, bool]] = {}
        if annotation == "instances":
            if not self._instances_dir.is_dir():
                raise FileNotFoundError(
                    f"Mapillary Vistas instance folder not found: {self._instances_dir}"
                )
        else:
            self._load_panoptic_json()

    # panoptic annotations ---------------------------------------------------------------------
    def _load_panoptic_json(self) -> None:
        path = self._panoptic_dir / PANOPTIC_JSON
        if not path.is_file():
            raise FileNotFoundError(
                f"neither {self._instances_dir} nor the panoptic annotations {path} exist"
            )
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            categories = data["categories"]
            annotations = data["annotations"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(
                f"{path}: not a COCO-panoptic file (needs 'categories' and 'annotations')"
            ) from exc
        by_name: dict[str, int] = {}
        for label_id, (machine, readable) in MAPILLARY_V2_LABELS.items():
            by_name[machine] = label_id
            by_name[readable] = label_id
        matched = 0
        for cat in categories:
            found: int | None = None
            for key in ("supercategory", "name"):
                value = cat.get(key)
                if isinstance(value, str) and value in by_name:
                    found = by_name[value]
                    break
            if found is None:
                self._category_lut[int(cat["id"])] = (VOID_ID, False)
            else:
                matched += 1
                self._category_lut[int(cat["id"])] = (
                    int(self._lut[found]),
                    bool(self._thing_lut[found]),
                )
        if matched == 0:
            raise ValueError(
                f"{path}: no category matches a Mapillary Vistas v2.0 road, marking, sign or "
                "light label by name; is this the v2.0 panoptic file?"
            )
        for ann in annotations:
            stem = Path(str(ann.get("file_name", ann.get("image_id", "")))).stem
            self._segments[stem] = list(ann.get("segments_info", []))

    def _read_panoptic(self, stem: str) -> tuple[np.ndarray, np.ndarray]:
        if stem not in self._segments:
            raise ValueError(f"{self._panoptic_dir / PANOPTIC_JSON}: no annotation of {stem!r}")
        rgb = _read_png(self._panoptic_dir / f"{stem}.png", "panoptic PNG")
        if rgb.ndim != 3 or rgb.shape[2] < 3:
            raise ValueError(f"panoptic PNG of {stem!r}: expected RGB, got shape {rgb.shape}")
        seg = (
            rgb[..., 0].astype(np.int64)
            + 256 * rgb[..., 1].astype(np.int64)
            + 65536 * rgb[..., 2].astype(np.int64)
        )
        classes = np.full(seg.shape, VOID_ID, np.uint8)
        instances = np.zeros(seg.shape, np.int32)
        next_id = 1
        for info in self._segments[stem]:
            cat = int(info["category_id"])
            if cat not in self._category_lut:
                raise ValueError(f"panoptic annotation of {stem!r}: unknown category_id {cat}")
            cls, is_thing = self._category_lut[cat]
            if cls == VOID_ID:
                continue
            mask = seg == int(info["id"])
            classes[mask] = cls
            if is_thing and not info.get("iscrowd", 0) and mask.any():
                instances[mask] = next_id
                next_id += 1
        return classes, instances

    def _read_instances(self, stem: str) -> tuple[np.ndarray, np.ndarray]:
        raw = _read_png(self._instances_dir / f"{stem}.png", "instance PNG")
        if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.integer):
            raise ValueError(
                f"instance PNG of {stem!r}: expected a 16-bit single-channel image, "
                f"got shape {raw.shape} dtype {raw.dtype}"
            )
        value = raw.astype(np.int64)
        if value.size and (value.min() < 0 or value.max() > 65535):
            raise ValueError(f"instance PNG of {stem!r}: values outside 16 bits")
        label = value >> 8
        if label.size and int(label.max()) >= MAPILLARY_V2_NUM_LABELS:
            raise ValueError(
                f"instance PNG of {stem!r}: label id {int(label.max())} >= "
                f"{MAPILLARY_V2_NUM_LABELS}; expected v2.0 label * 256 + instance"
            )
        classes = self._lut[label]
        instances = np.zeros(value.shape, np.int32)
        thing = self._thing_lut[label]
        if thing.any():
            # Each distinct 16-bit value of a thing label is one instance; renumber 1..n.
            _, inverse = np.unique(value[thing], return_inverse=True)
            instances[thing] = inverse.astype(np.int32) + 1
        return classes, instances

    # SampleSource ------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._images)

    def keys(self) -> list[str]:
        """Image keys (file stems) in index order."""
        return [p.stem for p in self._images]

    def __getitem__(self, index: int) -> SegmentationSample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} images")
        path = self._images[index]
        stem = path.stem
        image = read_rgb(path)
        if self.annotation == "instances":
            classes, instances = self._read_instances(stem)
        else:
            classes, instances = self._read_panoptic(stem)
        if classes.shape != image.shape[:2]:
            raise ValueError(
                f"{stem!r}: image is {image.shape[1]}x{image.shape[0]} but its annotation is "
                f"{classes.shape[1]}x{classes.shape[0]}"
            )
        return SegmentationSample(image=image, classes=classes, instances=instances, name=stem)
