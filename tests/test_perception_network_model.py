"""Network, training, checkpoints, inference, provider and CLI of the perception network, on tiny
inputs (CPU, seconds)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from network_fixtures import FakeDrive, make_mapillary_v2

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

import uplam  # noqa: E402
from uplam.classes import PAPER_TAXONOMY, VOID_ID, ClassTaxonomy  # noqa: E402
from uplam.config.training import InstanceGroupingConfig, NetworkConfig  # noqa: E402
from uplam.data import Calibration, CameraCalibration, Frame  # noqa: E402
from uplam.perception.checkpoint import (  # noqa: E402
    CheckpointError,
    CheckpointMeta,
    load_checkpoint,
    save_checkpoint,
)
from uplam.perception.grouping import group_instances  # noqa: E402
from uplam.perception.inference import EvidentialSegmenter, resolve_device  # noqa: E402
from uplam.perception.loss import LossWeights, panoptic_loss  # noqa: E402
from uplam.perception.model import EvidentialPanopticNet  # noqa: E402
from uplam.perception.synthetic_source import DriveLabelSource  # noqa: E402
from uplam.perception.training import TrainingSamples, _collate, train  # noqa: E402


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny tensors: one thread is as fast and does not fight other jobs for the cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


TINY = NetworkConfig(
    base_width=8, max_width=16, num_stages=3, blocks_per_stage=1, decoder_width=16, head_width=8
)
TINY_SET = [
    "training.network.base_width=8",
    "training.network.max_width=16",
    "training.network.num_stages=3",
    "training.network.decoder_width=16",
    "training.network.head_width=8",
]


def tiny_config(*extra):
    return uplam.load_config(
        None,
        [
            *TINY_SET,
            "training.crop_height=32",
            "training.crop_width=32",
            "training.batch_size=2",
            "training.center_sigma_px=2",
            "training.val_fraction=0",
            "training.cache_samples=true",
            "training.learning_rate=0.02",
            *extra,
        ],
    )


def tiny_model(seed=0):
    torch.manual_seed(seed)
    return EvidentialPanopticNet(4, TINY)


@pytest.mark.parametrize("decoder_stride", [4, 2])
def test_forward_shapes_and_bad_input(decoder_stride):
    torch.manual_seed(0)
    model = EvidentialPanopticNet(4, TINY.model_copy(update={"decoder_stride": decoder_stride}))
    model.eval()
    with torch.no_grad():
        out = model(torch.zeros(2, 3, 21, 30))
    assert out["semantic"].shape == (2, 5, 21, 30)
    assert out["center"].shape == (2, 1, 21, 30) and out["offset"].shape == (2, 2, 21, 30)
    assert float(out["center"].min()) >= 0 and float(out["center"].max()) <= 1
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        model(torch.zeros(1, 21, 30, 3))


def test_overfitting_one_tiny_batch_drives_the_loss_down():
    cfg = tiny_config()
    samples = TrainingSamples(DriveLabelSource(FakeDrive(2)), cfg.training, PAPER_TAXONOMY)
    batch = _collate([samples[0], samples[1]])
    x = (batch["image"].permute(0, 3, 1, 2).float() / 255.0 - 0.45) / 0.25
    model = tiny_model()
    opt = torch.optim.SGD(model.parameters(), lr=0.05, momentum=0.9)
    weights = LossWeights(kl_max=0.0)
    losses = []
    for _ in range(40):
        terms = panoptic_loss(model(x), batch, epoch=0, weights=weights)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        losses.append(float(terms["total"].detach()))
    assert losses[-1] < 0.5 * losses[0], losses


def _meta():
    cfg = tiny_config()
    return CheckpointMeta.from_training(PAPER_TAXONOMY, cfg.training, epoch=3, step=12)


def test_checkpoint_round_trip_is_bit_exact(tmp_path):
    model = tiny_model()
    model.train()
    model(torch.randn(2, 3, 16, 16))  # move the batch-norm statistics off their defaults
    path = save_checkpoint(tmp_path / "m.safetensors", model, _meta())
    loaded, meta = load_checkpoint(path)
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
    assert meta.epoch == 3 and meta.global_step == 12 and meta.taxonomy == PAPER_TAXONOMY
    assert meta.network == TINY
    model.eval()
    x = torch.randn(1, 3, 16, 16)
    assert torch.equal(model(x)["semantic"], loaded(x)["semantic"])


def test_corrupt_checkpoints_raise_clear_errors(tmp_path):
    path = save_checkpoint(tmp_path / "m.safetensors", tiny_model(), _meta())
    raw = path.read_bytes()
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "missing.safetensors")
    cases = {
        "truncated": raw[: len(raw) // 2],
        "garbage": b"\x00\x01garbage" * 10,
        "flipped": raw[:-5] + bytes([raw[-5] ^ 0xFF]) + raw[-4:],
    }
    for name, data in cases.items():
        (tmp_path / f"{name}.safetensors").write_bytes(data)
        with pytest.raises(CheckpointError):
            load_checkpoint(tmp_path / f"{name}.safetensors")
    with pytest.raises(CheckpointError, match="checksum"):
        load_checkpoint(tmp_path / "flipped.safetensors")
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, tmp_path / "plain.safetensors")
    with pytest.raises(CheckpointError, match="without uplam metadata"):
        load_checkpoint(tmp_path / "plain.safetensors")
    with pytest.raises(CheckpointError, match="is a folder"):
        load_checkpoint(tmp_path)
    # weights of another network shape than the metadata says
    meta = _meta()
    meta.network = NetworkConfig(base_width=8, max_width=16, num_stages=3, decoder_width=24)
    save_checkpoint(tmp_path / "other.safetensors", tiny_model(), meta)
    with pytest.raises(CheckpointError, match="needs"):
        load_checkpoint(tmp_path / "other.safetensors")
    # metadata describing the largest network the configuration allows (several GB): refused
    # from the shapes alone, on the meta device, before any of it is allocated
    meta.network = NetworkConfig(base_width=512, max_width=2048, num_stages=6, blocks_per_stage=8)
    save_checkpoint(tmp_path / "huge.safetensors", tiny_model(), meta)
    with pytest.raises(CheckpointError, match=r"needs|do not fit"):
        load_checkpoint(tmp_path / "huge.safetensors")
    # a checkpoint must carry its checksum: without it a flipped weight would load
    from safetensors import safe_open

    with safe_open(path, "pt") as handle:
        header = json.loads(handle.metadata()["uplam"])
        tensors = {k: handle.get_tensor(k) for k in handle.keys()}  # noqa: SIM118
    del header["tensors_sha256"]
    save_file(tensors, tmp_path / "unchecked.safetensors", metadata={"uplam": json.dumps(header)})
    with pytest.raises(CheckpointError, match="without its tensors_sha256"):
        load_checkpoint(tmp_path / "unchecked.safetensors")


def test_training_resume_reproduces_an_uninterrupted_run(tmp_path):
    src = DriveLabelSource(FakeDrive(4))
    full = train(tiny_config("training.epochs=2"), src, tmp_path / "a", progress=False)
    train(tiny_config("training.epochs=1"), src, tmp_path / "b", progress=False)
    resumed = train(
        tiny_config("training.epochs=2"),
        src,
        tmp_path / "c",
        resume=tmp_path / "b/checkpoints/last.safetensors",
        progress=False,
    )
    a, _ = load_checkpoint(full.last_checkpoint)
    c, meta = load_checkpoint(resumed.last_checkpoint)
    assert meta.epoch == 2
    for k, v in a.state_dict().items():
        assert torch.equal(v, c.state_dict()[k]), k
    lines = [json.loads(x) for x in (tmp_path / "a/metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [0, 1]
    assert (tmp_path / "a/checkpoints/epoch-0002.safetensors").is_file()
    assert (tmp_path / "a/config.yaml").is_file()


def test_training_records_annealing_and_validation(tmp_path):
    cfg = tiny_config(
        "training.epochs=3",
        "training.kl_anneal_epochs=2",
        "training.val_every_epochs=2",
        "training.lr_milestones=[2]",
    )
    res = train(
        cfg,
        DriveLabelSource(FakeDrive(4)),
        tmp_path,
        DriveLabelSource(FakeDrive(2, seed=9)),
        progress=False,
    )
    assert [r["kl_lambda"] for r in res.history] == pytest.approx([0.0, 0.4, 0.8])
    assert [r["lr"] for r in res.history] == pytest.approx([0.02, 0.02, 0.002])
    assert "val" not in res.history[0] and "val" in res.history[1] and "val" in res.history[2]
    val = res.history[-1]["val"]
    assert 0 <= val["miou"] <= 1 and val["images"] == 2
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["epochs_completed"] == 3


def test_class_weights_enter_the_pixel_weights(tmp_path):
    cfg = tiny_config(
        "training.class_weights=[1, 2, 3, 4, 0.5]", "training.small_instance_weight=1"
    )
    samples = TrainingSamples(DriveLabelSource(FakeDrive(1)), cfg.training, PAPER_TAXONOMY)
    item = samples[0]
    labelled = item["target"] >= 0
    expected = np.array([1, 2, 3, 4, 0.5], np.float32)[item["target"][labelled]]
    np.testing.assert_array_equal(item["pixel_weight"][labelled], expected)
    bad = tiny_config("training.class_weights=[1, 2]")
    with pytest.raises(ValueError, match="expected 5 values"):
        train(bad, DriveLabelSource(FakeDrive(2)), tmp_path, progress=False)


def _checkpoint(tmp_path, image_scale=1.0):
    meta = _meta()
    meta.image_scale = image_scale
    model = tiny_model()
    return save_checkpoint(tmp_path / "m.safetensors", model, meta)


def test_segmenter_batched_inference(tmp_path):
    seg = EvidentialSegmenter.from_checkpoint(_checkpoint(tmp_path, image_scale=0.5), "cpu")
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, s, dtype=np.uint8) for s in [(20, 30, 3), (17, 9, 3), (20, 30, 3)]]
    per = seg.predict(imgs, batch_size=2)
    assert [(p.height, p.width) for p in per] == [(20, 30), (17, 9), (20, 30)]
    assert all(p.num_classes == 4 for p in per)
    single = seg.predict([imgs[2]])[0]
    np.testing.assert_allclose(per[2].alpha, single.alpha, rtol=1e-5)
    with pytest.raises(ValueError, match="dtype uint8"):
        seg.predict([imgs[0].astype(np.float32)])
    with pytest.raises(ValueError, match="channels first"):
        seg.predict([np.zeros((3, 20, 30), np.uint8)])
    with pytest.raises(ValueError, match="cpu or cuda"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA"):
            resolve_device("cuda")


def test_grouping_is_class_consistent():
    h, w = 12, 24
    classes = torch.full((h, w), 4)  # void
    classes[2:8, 1:9] = 2  # sign around center (4, 4)
    classes[2:8, 13:21] = 2  # sign around center (4, 16)
    classes[6:8, 5:8] = 3  # light pixels voting for the first center
    classes[11, 23] = 3  # a lone light pixel: below min_instance_pixels
    heat = torch.zeros(h, w)
    heat[4, 4], heat[4, 16] = 0.9, 0.8
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    cy = torch.full((h, w), 4.0)
    cx = torch.where(xs < 12, 4.0, 16.0)
    offsets = torch.stack([cy - ys, cx - xs]).float()
    inst = group_instances(classes, heat, offsets, (2, 3), InstanceGroupingConfig())
    sign_a, sign_b, light = inst[3, 2], inst[3, 15], inst[7, 6]
    assert len({sign_a, sign_b, light}) == 3 and 0 not in {sign_a, sign_b, light}
    assert np.all(inst[classes.numpy() == 4] == 0) and inst[11, 23] == 0
    assert np.all(inst[2:6, 1:9] == sign_a)
    empty = group_instances(classes, torch.zeros(h, w), offsets, (2, 3), InstanceGroupingConfig())
    assert not empty.any()


def _frame(images):
    cam = CameraCalibration("front", np.diag([30.0, 30.0, 1.0]), 48, 32, np.eye(4))
    return Frame(0, 0.0, np.zeros((0, 3), np.float32), Calibration({"front": cam}), images)


def test_checkpoint_perception_provider(tmp_path):
    from uplam.perception.providers import resolve_perception

    path = _checkpoint(tmp_path)
    provider = resolve_perception(f"checkpoint:{path}", "cpu")
    img = FakeDrive(1).image(0, "front")
    out = provider(_frame({"front": img}))
    assert set(out) == {"front"}
    assert (out["front"].height, out["front"].width) == (32, 48)
    with pytest.raises(ValueError, match="no camera images"):
        provider(_frame({}))
    with pytest.raises(ValueError, match="needs a path"):
        resolve_perception("checkpoint", "cpu")
    with pytest.raises(FileNotFoundError):
        resolve_perception(f"checkpoint:{tmp_path / 'nope.safetensors'}", "cpu")


def test_train_and_infer_cli_on_mapillary_fixture(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from uplam.cli.app import app

    data = tmp_path / "mvd"
    make_mapillary_v2(data, "training", n_images=2)
    make_mapillary_v2(data, "validation", n_images=1)
    runner = CliRunner()
    sets = [
        *TINY_SET,
        "training.epochs=1",
        "training.crop_height=16",
        "training.crop_width=16",
        "training.batch_size=2",
        "training.center_sigma_px=2",
    ]
    args = ["train", "--data", str(data), "--format", "mapillary-v2", "--out", str(tmp_path / "r")]
    for s in sets:
        args += ["--set", s]
    res = runner.invoke(app, [*args, "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "validation: mIoU" in res.output
    ckpt = tmp_path / "r/latest/checkpoints/last.safetensors"
    assert ckpt.is_file()
    # resuming through OUT/latest: the path is read before the new run moves latest
    more = [a.replace("training.epochs=1", "training.epochs=2") for a in args]
    res = runner.invoke(app, [*more, "--resume", str(ckpt), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "trained 2 epochs" in res.output, res.output
    runs = sorted(p.name for p in (tmp_path / "r").iterdir())
    res = runner.invoke(app, [*args, "--resume", str(tmp_path / "nope.safetensors")])
    assert res.exit_code == 2 and "--resume: checkpoint not found" in res.output
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == runs  # no empty run folder
    res = runner.invoke(
        app,
        [
            "infer",
            str(data / "validation/images"),
            "--checkpoint",
            str(ckpt),
            "--out",
            str(tmp_path / "i"),
            "--no-progress",
        ],
    )
    assert res.exit_code == 0, res.output
    out = tmp_path / "i/latest"
    with np.load(out / "img000.npz", allow_pickle=False) as d:
        assert d["alpha"].shape == (24, 32, 4) and d["logits"].shape == (24, 32, 5)
        assert set(np.unique(d["classes"])) <= {0, 1, 2, 3, VOID_ID}
    assert (out / "img000_uncertainty.png").is_file()
    assert json.loads((out / "index.json").read_text())["images"][0]["image"].endswith(".jpg")
    # interrupted after the first image: that prediction stays, index.json lists it
    import uplam.perception.prediction_io as prediction_io

    save = prediction_io.save_prediction
    saved = []

    def save_once(*a, **k):
        if saved:
            raise KeyboardInterrupt
        saved.append(1)
        return save(*a, **k)

    monkeypatch.setattr(prediction_io, "save_prediction", save_once)
    infer = ["infer", str(data / "validation/images"), str(data / "training/images")]
    infer += ["--checkpoint", str(ckpt)]
    res = runner.invoke(app, [*infer, "--batch-size", "1", "--out", str(tmp_path / "k")])
    assert res.exit_code == 130 and "error: interrupted; 1 of" in res.output, res.output
    index = json.loads((tmp_path / "k/latest/index.json").read_text())
    assert index["interrupted"] is True and len(index["images"]) == 1
    monkeypatch.undo()
    # bad input: unknown format, missing data, corrupt checkpoint
    res = runner.invoke(app, ["train", "--data", str(data), "--format", "coco", "--out", "x"])
    assert res.exit_code == 2 and "expected one of" in res.output
    res = runner.invoke(app, [*args[:2], str(tmp_path / "none"), *args[3:], "--no-progress"])
    assert res.exit_code == 2 and "not found" in res.output
    (tmp_path / "bad.safetensors").write_bytes(b"junk")
    res = runner.invoke(
        app,
        [
            "infer",
            str(data / "validation/images"),
            "--checkpoint",
            str(tmp_path / "bad.safetensors"),
            "--out",
            str(tmp_path / "j"),
        ],
    )
    assert res.exit_code == 2 and "safetensors" in res.output
    assert not (tmp_path / "j").exists()  # no run folder for a run that never started


def test_mapping_runs_on_the_network_perception(tmp_path):
    from mapping_helpers import camera, random_points
    from uplam.mapping import MapBuilder
    from uplam.perception.providers import resolve_perception

    provider = resolve_perception(f"checkpoint:{_checkpoint(tmp_path)}", "cpu")
    cam = camera("front")
    rng = np.random.default_rng(0)
    frame = Frame(
        0,
        0.0,
        random_points(rng, 2000, bad_fraction=0.0),
        Calibration({"front": cam}),
        {"front": rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8)},
        pose_world_vehicle=np.eye(4),
    )
    builder = MapBuilder()
    report = builder.integrate(frame, provider(frame))
    assert report.integrated + builder.counters.association.void > 0
    assert builder.map.taxonomy == PAPER_TAXONOMY


def test_checkpoint_metadata_needs_three_normalization_values():
    data = _meta().to_json()
    assert CheckpointMeta.from_json(data, "m").normalize_mean == _meta().normalize_mean
    data["normalize_std"] = [0.2, 0.2]
    with pytest.raises(CheckpointError, match=r"normalize_std: expected 3 values"):
        CheckpointMeta.from_json(data, "m")
    for key, value, match in [
        ("normalize_std", [0.2, 0.0, 0.2], "normalize_std: every value must be > 0"),
        ("image_scale", -1.0, "image_scale: must be > 0"),
    ]:
        bad = {**_meta().to_json(), key: value}
        with pytest.raises(CheckpointError, match=match):
            CheckpointMeta.from_json(bad, "m")


def test_a_checkpoint_of_other_classes_is_refused_by_uplam_map(tmp_path):
    from uplam.data.dataset import check_taxonomy
    from uplam.perception.inference import CheckpointPerception

    seg = EvidentialSegmenter.from_checkpoint(_checkpoint(tmp_path), "cpu")
    provider = CheckpointPerception(seg)
    assert provider.taxonomy == seg.meta.taxonomy
    check_taxonomy(provider, seg.meta.taxonomy, "--perception checkpoint:x")  # same: fine
    swapped = seg.meta.taxonomy.to_records()
    swapped[0]["name"], swapped[1]["name"] = swapped[1]["name"], swapped[0]["name"]
    other = ClassTaxonomy.from_records(swapped)
    with pytest.raises(ValueError, match="--perception checkpoint:x: its classes"):
        check_taxonomy(provider, other, "--perception checkpoint:x")


NINE_CLASSES = "classes:\n" + "".join(
    f"  - {{name: k{i}, color: [{10 * i}, 20, 30], is_thing: {str(i < 2).lower()}}}\n"
    for i in range(9)
)


def test_train_cli_refuses_classes_the_mapillary_mapping_does_not_cover(tmp_path):
    from typer.testing import CliRunner

    from uplam.cli.app import app

    data = tmp_path / "mvd"
    make_mapillary_v2(data, "training", n_images=1)
    cfg = tmp_path / "nine.yaml"
    cfg.write_text(NINE_CLASSES)
    out = tmp_path / "r"
    args = ["train", "--data", str(data), "--format", "mapillary-v2", "--out", str(out)]
    res = CliRunner().invoke(app, [*args, "--config", str(cfg), "--no-progress"])
    assert res.exit_code == 2, res.output
    errors = [line for line in res.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "the paper's classes (drivable, marking, sign, light)" in errors[0]
    assert "class_ids=" in errors[0] and "k0, k1" in errors[0]
    assert not out.exists()  # no run folder


def test_train_refuses_a_source_of_other_classes(tmp_path):
    from uplam.perception.mapillary import MapillaryVistasV2

    make_mapillary_v2(tmp_path / "mvd", "training", n_images=1)
    config = uplam.UplamConfig.model_validate(
        {"classes": [{"name": f"k{i}", "color": [i, 0, 0]} for i in range(9)]}
    )
    with pytest.raises(ValueError, match=r"train_source: its classes \(drivable.*differ from"):
        train(config, MapillaryVistasV2(tmp_path / "mvd"), tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_train_cli_compares_a_synthetic_drives_classes_with_the_configuration(tmp_path):
    import shutil

    from typer.testing import CliRunner

    from simulation_support import small_config
    from uplam.cli.app import app
    from uplam.datasets.folder import write_drive
    from uplam.simulation import SyntheticDrive

    drive = write_drive(SyntheticDrive(small_config(seed=1, frames=2)), tmp_path / "drive")
    nine = tmp_path / "drive9"
    shutil.copytree(drive, nine)
    meta = json.loads((nine / "meta.json").read_text())
    meta["taxonomy"] = [
        {"name": f"k{i}", "color": [10 * i, 20, 30], "is_thing": i < 2} for i in range(9)
    ]
    (nine / "meta.json").write_text(json.dumps(meta))
    cfg = tmp_path / "nine.yaml"
    cfg.write_text(NINE_CLASSES)
    runner = CliRunner()
    for data, config in ((drive, ["--config", str(cfg)]), (nine, [])):
        out = tmp_path / f"r_{data.name}"
        args = ["train", "--data", str(data), "--format", "synthetic", "--out", str(out)]
        res = runner.invoke(app, [*args, *config, "--no-progress"])
        assert res.exit_code == 2, res.output
        errors = [line for line in res.output.splitlines() if line.startswith("error:")]
        assert len(errors) == 1, res.output
        assert f"{data}: its classes (" in errors[0]
        assert "differ from the configuration's" in errors[0]
        assert not out.exists()  # no run folder
    # a validation drive is compared too
    out = tmp_path / "r_val"
    args = ["train", "--data", str(drive), "--val-data", str(nine), "--format", "synthetic"]
    res = runner.invoke(app, [*args, "--out", str(out), "--no-progress"])
    assert res.exit_code == 2 and f"{nine}: its classes (k0" in res.output, res.output
    assert not out.exists()
