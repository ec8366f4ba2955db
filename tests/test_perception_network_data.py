"""Data side of the perception network (no torch needed): Mapillary Vistas v2.0 reader and class
mapping, drive labels, augmentation, instance targets, pixel metrics, prediction files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from network_fixtures import FakeDrive, make_mapillary_v2
from uplam.classes import PAPER_TAXONOMY, VOID_ID
from uplam.data.perception_image import PerceptionImage
from uplam.evaluation import semantic_iou
from uplam.perception.augment import random_scale_crop_flip, resize_sample
from uplam.perception.mapillary import MapillaryVistasV2, mapillary_v2_lut
from uplam.perception.metrics import SegmentationMeter, auroc
from uplam.perception.prediction_io import load_prediction, save_prediction
from uplam.perception.samples import (
    IGNORE_ID,
    SegmentationSample,
    check_rgb_image,
    split_trailing,
)
from uplam.perception.synthetic_source import DriveLabelSource
from uplam.perception.targets import instance_targets

# --- Mapillary Vistas v2.0 ---------------------------------------------------------------------


def test_class_mapping_follows_spec_ids():
    lut = mapillary_v2_lut()
    assert lut[21] == PAPER_TAXONOMY.id_of("drivable")
    assert all(lut[i] == PAPER_TAXONOMY.id_of("marking") for i in range(35, 59))
    assert all(lut[i] == PAPER_TAXONOMY.id_of("light") for i in range(90, 96))
    assert all(lut[i] == PAPER_TAXONOMY.id_of("sign") for i in range(96, 104))
    mapped = {21, *range(35, 59), *range(90, 104)}
    assert all(lut[i] == VOID_ID for i in range(124) if i not in mapped)
    # curbs can be added explicitly
    assert mapillary_v2_lut(extra_ids={"marking": [4]})[4] == PAPER_TAXONOMY.id_of("marking")
    with pytest.raises(ValueError, match="given to both"):
        mapillary_v2_lut(extra_ids={"sign": [21]})


def test_class_mapping_is_by_name_and_refuses_classes_it_does_not_cover(tmp_path):
    from uplam.classes import ClassTaxonomy

    # the paper's names in another order: the ids follow the taxonomy
    names = ("light", "sign", "marking", "drivable")
    reordered = ClassTaxonomy.from_specs([(n, (i, i, i), i < 2) for i, n in enumerate(names)])
    lut = mapillary_v2_lut(reordered)
    assert lut[21] == 3 and lut[40] == 2 and lut[100] == 1 and lut[92] == 0
    custom = ClassTaxonomy.from_specs([("road", (1, 1, 1), False), ("sign", (2, 2, 2), True)])
    with pytest.raises(ValueError, match=r"no Mapillary labels for classes \['road'\]"):
        mapillary_v2_lut(custom)  # the default ids name drivable, marking, light: refused
    with pytest.raises(ValueError, match=r"\['marking'\], which are not classes"):
        mapillary_v2_lut(custom, {"road": [21], "sign": [100], "marking": [40]})
    ids = {"road": [21], "sign": list(range(96, 104))}
    lut = mapillary_v2_lut(custom, ids)
    assert lut[21] == 0 and lut[100] == 1 and lut[40] == VOID_ID
    expected = make_mapillary_v2(tmp_path)
    ds = MapillaryVistasV2(tmp_path, taxonomy=custom, class_ids=ids)
    assert ds.taxonomy == custom
    paper = expected[0]["classes"]
    want = np.where(
        paper == PAPER_TAXONOMY.id_of("drivable"),
        0,
        np.where(paper == PAPER_TAXONOMY.id_of("sign"), 1, VOID_ID),
    )
    np.testing.assert_array_equal(ds[0].classes, want)


@pytest.mark.parametrize("annotation", ["instances", "panoptic"])
def test_mapillary_reader_on_v2_layout(tmp_path, annotation):
    expected = make_mapillary_v2(tmp_path)
    ds = MapillaryVistasV2(tmp_path, "training", annotation=annotation)
    assert len(ds) == 2 and ds.keys() == ["img000", "img001"]
    for i, exp in enumerate(expected):
        s = ds[i]
        assert s.image.shape == (24, 32, 3) and s.image.dtype == np.uint8
        np.testing.assert_array_equal(s.classes, exp["classes"])
        # every sign/light object is one instance; car, road, sky carry none
        thing = np.isin(exp["label"], [*range(90, 104)])
        assert np.all(s.instances[~thing] == 0) and np.all(s.instances[thing] > 0)
        objects = np.unique(exp["label"][thing] * 256 + exp["index"][thing])
        assert len(np.unique(s.instances[thing])) == len(objects) == 5
        for obj in objects:
            ids = np.unique(s.instances[(exp["label"] * 256 + exp["index"]) == obj])
            assert len(ids) == 1


def test_mapillary_auto_prefers_instances_and_both_routes_agree(tmp_path):
    make_mapillary_v2(tmp_path)
    a = MapillaryVistasV2(tmp_path, annotation="auto")
    assert a.annotation == "instances"
    b = MapillaryVistasV2(tmp_path, annotation="panoptic")
    np.testing.assert_array_equal(a[0].classes, b[0].classes)
    # same partition into instances (ids may be numbered differently)
    pairs = set(zip(a[0].instances.ravel().tolist(), b[0].instances.ravel().tolist(), strict=True))
    assert len(pairs) == len(np.unique(a[0].instances))


def test_mapillary_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="root not found"):
        MapillaryVistasV2(tmp_path / "nope")
    make_mapillary_v2(tmp_path)
    with pytest.raises(FileNotFoundError, match="split folder"):
        MapillaryVistasV2(tmp_path, "validation")
    with pytest.raises(ValueError, match="split"):
        MapillaryVistasV2(tmp_path, "testing")
    ds = MapillaryVistasV2(tmp_path)
    inst = tmp_path / "training/v2.0/instances/img001.png"
    inst.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="not a readable image"):
        ds[1]
    inst.unlink()
    with pytest.raises(FileNotFoundError, match="instance PNG not found"):
        ds[1]
    Image.fromarray(np.zeros((5, 5), np.uint16)).save(inst)
    with pytest.raises(ValueError, match="annotation is 5x5"):
        ds[1]
    # a v1.2-style config is refused
    cfg = json.loads((tmp_path / "config_v2.0.json").read_text())
    cfg["labels"][21]["name"] = "construction--flat--sidewalk"
    (tmp_path / "config_v2.0.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="label 21"):
        MapillaryVistasV2(tmp_path)


def test_mapillary_panoptic_without_v2_names_is_refused(tmp_path):
    make_mapillary_v2(tmp_path)
    path = tmp_path / "training/v2.0/panoptic/panoptic_2020.json"
    data = json.loads(path.read_text())
    for c in data["categories"]:
        c["name"] = c["supercategory"] = f"x{c['id']}"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="no category matches"):
        MapillaryVistasV2(tmp_path, annotation="panoptic")


# --- drive labels (synthetic drive interface) ---------------------------------------------------


def test_drive_label_source():
    drive = FakeDrive(n=3)
    src = DriveLabelSource(drive)
    assert len(src) == 3
    s = src[2]
    assert s.name == "000002_front" and s.image.shape == (32, 48, 3)
    np.testing.assert_array_equal(s.classes, drive.labels(2, "front")[0])
    with pytest.raises(IndexError):
        src[3]
    with pytest.raises(ValueError, match="no labels"):
        DriveLabelSource([1, 2, 3])  # type: ignore[arg-type]
    head, tail = split_trailing(src, 0.34)
    assert len(head) == 2 and len(tail) == 1 and tail[0].name == "000002_front"


# --- bad input ---------------------------------------------------------------------------------


def test_rgb_image_checks_name_the_problem():
    img = np.zeros((4, 5, 3), np.uint8)
    assert check_rgb_image(img).shape == (4, 5, 3)
    with pytest.raises(ValueError, match=r"dtype uint8.*multiply by 255"):
        check_rgb_image(img.astype(np.float32))
    with pytest.raises(ValueError, match="channels first"):
        check_rgb_image(np.zeros((3, 4, 5), np.uint8))
    with pytest.raises(ValueError, match="RGBA"):
        check_rgb_image(np.zeros((4, 5, 4), np.uint8))
    with pytest.raises(ValueError, match="grey image"):
        check_rgb_image(np.zeros((4, 5), np.uint8))
    with pytest.raises(ValueError, match=r"classes: expected shape \(4, 5\)"):
        SegmentationSample(img, np.zeros((5, 4), np.uint8), np.zeros((4, 5), np.int32))
    s = SegmentationSample(img, np.full((4, 5), 7, np.uint8), np.zeros((4, 5), np.int32))
    with pytest.raises(ValueError, match="not class ids"):
        s.check_classes(4)


# --- augmentation ------------------------------------------------------------------------------


def _sample(h=20, w=30):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    cls = rng.integers(0, 4, (h, w)).astype(np.uint8)
    ins = (np.arange(h * w).reshape(h, w) % 5).astype(np.int32)
    return SegmentationSample(img, cls, ins, "s")


def test_augmentation_is_seeded_and_keeps_labels_aligned():
    s = _sample()
    a = random_scale_crop_flip(s, np.random.default_rng(3), (16, 16), (0.5, 2.0))
    b = random_scale_crop_flip(s, np.random.default_rng(3), (16, 16), (0.5, 2.0))
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.classes, b.classes)
    assert a.image.shape == (16, 16, 3) and a.classes.shape == (16, 16)
    # scale 1, a crop of the full size: a plain (maybe flipped) copy
    for seed in range(6):
        c = random_scale_crop_flip(s, np.random.default_rng(seed), (20, 30), (1.0, 1.0))
        flipped = not np.array_equal(c.classes, s.classes)
        ref_cls = s.classes[:, ::-1] if flipped else s.classes
        ref_img = s.image[:, ::-1] if flipped else s.image
        np.testing.assert_array_equal(c.classes, ref_cls)
        np.testing.assert_array_equal(c.image, ref_img)
    # a crop larger than the image: padding is ignored, labels keep their values
    big = random_scale_crop_flip(s, np.random.default_rng(1), (40, 50), (1.0, 1.0), hflip=False)
    assert np.sum(big.classes != IGNORE_ID) == 20 * 30
    assert set(np.unique(big.classes)) <= {0, 1, 2, 3, IGNORE_ID}
    # nearest-neighbour labels never invent values
    half = resize_sample(s, 0.5)
    assert half.classes.shape == (10, 15) and set(np.unique(half.classes)) <= {0, 1, 2, 3}
    assert set(np.unique(half.instances)) <= set(range(5))


# --- instance targets --------------------------------------------------------------------------


def test_instance_targets_center_of_mass_and_offsets():
    cls = np.full((20, 20), VOID_ID, np.uint8)
    ins = np.zeros((20, 20), np.int32)
    cls[2:5, 3:8], ins[2:5, 3:8] = 2, 1  # center (3, 5)
    cls[10:14, 10:12], ins[10:14, 10:12] = 3, 1  # same id, other class: another instance
    cls[15:18, 0:3] = 0  # stuff with an id is not an instance
    ins[15:18, 0:3] = 9
    t = instance_targets(cls, ins, PAPER_TAXONOMY.thing_ids, sigma=2.0)
    assert t.heatmap[3, 5] == pytest.approx(1.0)
    assert t.heatmap[11, 10] == pytest.approx(np.exp(-(0.5**2 + 0.5**2) / 8.0), rel=1e-6)
    assert t.offset_mask.sum() == 15 + 8
    np.testing.assert_allclose(t.offsets[:, 2, 3], [1.0, 2.0])
    np.testing.assert_allclose(t.offsets[:, 13, 11], [11.5 - 13, 10.5 - 11])
    assert t.areas[2, 3] == 15 and t.areas[12, 10] == 8 and t.areas[16, 1] == 0
    assert not t.offset_mask[16, 1] and t.heatmap.max() <= 1.0


# --- metrics -----------------------------------------------------------------------------------


def _pairwise_auroc(scores, positive):
    p, n = scores[positive], scores[~positive]
    diff = p[:, None] - n[None, :]
    return (np.sum(diff > 0) + 0.5 * np.sum(diff == 0)) / (len(p) * len(n))


def test_auroc_matches_pairwise_reference():
    rng = np.random.default_rng(1)
    for _ in range(5):
        s = np.round(rng.random(300), 2)  # ties
        pos = rng.random(300) < 0.3
        assert auroc(s, pos) == pytest.approx(_pairwise_auroc(s, pos), abs=1e-12)
    assert np.isnan(auroc(np.ones(3), np.zeros(3, bool)))


def test_segmentation_meter_against_pixel_counts_and_the_metric_functions():
    rng = np.random.default_rng(2)
    k = 4
    meter = SegmentationMeter(k)
    preds, gts, us = [], [], []
    for _ in range(3):
        gt = rng.choice([0, 1, 2, 3, VOID_ID, IGNORE_ID], (12, 15)).astype(np.uint8)
        pred = rng.choice([0, 1, 2, 3, VOID_ID], (12, 15)).astype(np.uint8)
        u = rng.random((12, 15)).astype(np.float32)
        meter.update(pred, u, gt)
        preds.append(pred), gts.append(gt), us.append(u)
    pred, gt, u = np.concatenate(preds), np.concatenate(gts), np.concatenate(us)
    # IoU counted here from the pixels, independent of uplam.evaluation
    scored = gt != IGNORE_ID
    iou = []
    for c in range(k):
        hit, truth = pred[scored] == c, gt[scored] == c
        union = np.count_nonzero(hit | truth)
        iou.append(np.count_nonzero(hit & truth) / union if union else np.nan)
    np.testing.assert_allclose(meter.iou(), iou)
    assert meter.miou() == pytest.approx(np.nanmean(iou))
    assert meter.miou() == pytest.approx(semantic_iou(pred, gt, scored, k).miou)
    sel = (gt != IGNORE_ID) & (pred != VOID_ID)
    wrong = pred[sel] != gt[sel]
    assert meter.error_auroc() == pytest.approx(auroc(u[sel], wrong), abs=1e-3)
    assert meter.error_rate() == pytest.approx(wrong.mean())
    from uplam.evaluation import uece

    assert meter.uece(10) == pytest.approx(uece(u[sel], ~wrong, 10), abs=1e-9)


# --- prediction files ---------------------------------------------------------------------------


def test_prediction_files_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 2, (6, 7, 5)).astype(np.float32)
    inst = np.zeros((6, 7), np.int32)
    inst[1:3, 1:3] = 4
    per = PerceptionImage.from_logits(logits, inst, void_channel=True)
    img = rng.integers(0, 256, (6, 7, 3), dtype=np.uint8)
    paths = save_prediction(tmp_path, "x", per, PAPER_TAXONOMY, logits, img)
    assert {p.name for p in paths} == {
        "x.npz",
        "x_classes.png",
        "x_uncertainty.png",
        "x_instances.png",
        "x_overlay.png",
    }
    back = load_prediction(tmp_path / "x.npz")
    np.testing.assert_array_equal(back.alpha, per.alpha)
    np.testing.assert_array_equal(back.valid, per.valid)
    np.testing.assert_array_equal(back.instance, inst)
    with np.load(tmp_path / "x.npz", allow_pickle=False) as data:
        np.testing.assert_array_equal(data["uncertainty"], per.uncertainty)
        np.testing.assert_array_equal(data["classes"], per.class_map())
        assert list(data["class_names"]) == list(PAPER_TAXONOMY.names)
    assert np.asarray(Image.open(tmp_path / "x_uncertainty.png")).shape == (6, 7, 3)
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a readable"):
        load_prediction(tmp_path / "bad.npz")


def test_nothing_outside_the_network_modules_imports_torch():
    import subprocess
    import sys

    code = (
        "import sys, uplam, uplam.perception, uplam.perception.providers, uplam.cli.app, "
        "uplam.perception.mapillary, uplam.perception.metrics, uplam.perception.prediction_io, "
        "uplam.perception.synthetic_source, uplam.perception.augment, uplam.config; "
        "uplam.load_config(); print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
