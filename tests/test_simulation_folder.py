"""The uplam-drive folder format: round trip, registry, CLI, and clear errors on bad files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from simulation_support import small_config
from uplam.classes import PAPER_TAXONOMY
from uplam.cli import app
from uplam.data import gt_map, gt_poses
from uplam.data.registry import DataloaderRegistry
from uplam.datasets.folder import DriveFormatError, FolderDataset, write_drive
from uplam.simulation import SyntheticDrive


@pytest.fixture(scope="module")
def drive() -> SyntheticDrive:
    return SyntheticDrive(small_config(seed=3, frames=3))


@pytest.fixture(scope="module")
def written(drive, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("drive") / "town"
    write_drive(drive, out, source={"generator": "test"})
    return out


def fresh_copy(written: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(written, dst)
    return dst


def test_round_trip(drive, written):
    ds = FolderDataset(written)
    assert len(ds) == len(drive)
    np.testing.assert_array_equal(gt_poses(ds), drive.gt_poses)
    np.testing.assert_array_equal(ds.timestamps, drive.timestamps)
    assert ds.calibration.to_dict() == drive.calibration.to_dict()
    for i in range(len(drive)):
        a, b = drive[i], ds[i]
        assert a.points.tobytes() == b.points.tobytes()
        np.testing.assert_array_equal(a.images["front"], b.images["front"])
        pa, pb = a.perception["front"], b.perception["front"]
        np.testing.assert_array_equal(pa.valid, pb.valid)
        np.testing.assert_array_equal(pa.instance, pb.instance)
        # logits are stored as float16: 3 significant digits
        np.testing.assert_allclose(pb.logits, pa.logits, rtol=1e-3, atol=2e-3)
        np.testing.assert_allclose(pb.alpha, pa.alpha, rtol=2e-3, atol=2e-3)
        np.testing.assert_array_equal(a.pose_world_vehicle, b.pose_world_vehicle)
        la, lb = drive.labels(i, "front"), ds.labels(i, "front")
        np.testing.assert_array_equal(la[0], lb[0])
        np.testing.assert_array_equal(la[1], lb[1])
    ga, gb = drive.gt_map, gt_map(ds)
    assert ga.window == gb.window
    np.testing.assert_array_equal(ga.classes, gb.classes)
    np.testing.assert_array_equal(ga.instances, gb.instances)
    np.testing.assert_array_equal(ga.known, gb.known)
    np.testing.assert_array_equal(ga.landmarks.ids, gb.landmarks.ids)
    np.testing.assert_array_equal(ga.landmarks.centers, gb.landmarks.centers)
    np.testing.assert_array_equal(ga.landmarks.observations, gb.landmarks.observations)


def test_same_seed_same_files(drive, written, tmp_path):
    again = write_drive(
        SyntheticDrive(small_config(seed=3, frames=3)),
        tmp_path / "again",
        source={"generator": "test"},
    )
    for path in sorted(p for p in written.rglob("*") if p.is_file()):
        rel = path.relative_to(written)
        assert (again / rel).read_bytes() == path.read_bytes(), rel


def test_registry_detects_and_opens(written, tmp_path):
    reg = DataloaderRegistry.default()
    assert reg.guess(written) == "synthetic-folder"
    ds = reg.open(written)
    assert isinstance(ds, FolderDataset) and len(ds) == 3
    assert not FolderDataset.detect(tmp_path)
    # without perception files the frames simply have none
    assert FolderDataset(written, load_perception=False)[0].perception == {}


def test_write_refuses_foreign_folders(drive, written, tmp_path):
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not an uplam drive"):
        write_drive(drive, tmp_path / "foreign")
    copy = fresh_copy(written, tmp_path)
    with pytest.raises(FileExistsError, match="overwrite"):
        write_drive(drive, copy)
    write_drive(drive, copy, overwrite=True)
    assert len(FolderDataset(copy)) == 3


def test_truncated_scan_is_a_clear_error(written, tmp_path):
    copy = fresh_copy(written, tmp_path)
    scan = copy / "lidar" / "000001.bin"
    scan.write_bytes(scan.read_bytes()[:-6])
    ds = FolderDataset(copy)
    ds[0]
    with pytest.raises(DriveFormatError, match=r"000001\.bin.*truncated"):
        ds[1]


def test_lidar_dtype_is_honoured_or_refused(written, tmp_path):
    copy = fresh_copy(written, tmp_path)
    before = FolderDataset(copy)[1].points
    meta = json.loads((copy / "meta.json").read_text())
    for scan in (copy / "lidar").glob("*.bin"):
        scan.write_bytes(np.frombuffer(scan.read_bytes(), np.float32).astype(np.float64).tobytes())
    (copy / "meta.json").write_text(
        json.dumps({**meta, "lidar": {**meta["lidar"], "dtype": "float64"}})
    )
    np.testing.assert_array_equal(FolderDataset(copy)[1].points, before)
    (copy / "meta.json").write_text(
        json.dumps({**meta, "lidar": {**meta["lidar"], "dtype": "int16"}})
    )
    with pytest.raises(DriveFormatError, match="lidar dtype 'int16' is not supported"):
        FolderDataset(copy)


def test_missing_scan_is_reported_on_open(written, tmp_path):
    copy = fresh_copy(written, tmp_path)
    (copy / "lidar" / "000002.bin").unlink()
    with pytest.raises(DriveFormatError, match=r"1 of 3 scans are missing.*000002"):
        FolderDataset(copy)


@pytest.mark.parametrize(
    ("relative", "content", "match"),
    [
        ("images/front/000000.png", b"\x89PNG\r\n\x1a\n garbage", "not a readable PNG"),
        ("perception/front/000000.npz", b"PK\x03\x04 broken", "not a readable .npz"),
        ("perception/front/000000.npz", b"plain text", r"not a readable \.npz archive \(not a ZIP"),
        ("labels/front/000000.png", b"", "not a readable PNG"),
    ],
)
def test_corrupt_files_raise_clear_errors(written, tmp_path, relative, content, match):
    copy = fresh_copy(written, tmp_path)
    (copy / relative).write_bytes(content)
    ds = FolderDataset(copy)
    with pytest.raises(DriveFormatError, match=match):
        ds[0]
        ds.labels(0, "front")


def test_bad_meta_and_poses(written, tmp_path):
    copy = fresh_copy(written, tmp_path)
    meta = json.loads((copy / "meta.json").read_text())
    (copy / "meta.json").write_text("{not json")
    with pytest.raises(DriveFormatError, match="not valid JSON"):
        FolderDataset(copy)
    (copy / "meta.json").write_text(json.dumps({**meta, "version": 99}))
    with pytest.raises(DriveFormatError, match="unsupported version"):
        FolderDataset(copy)
    (copy / "meta.json").write_text(json.dumps(meta))
    lines = (copy / "poses.txt").read_text().splitlines()
    (copy / "poses.txt").write_text("\n".join([*lines[:-1], "1 2 3"]) + "\n")
    with pytest.raises(DriveFormatError, match=r"poses\.txt: line 3: expected 12 numbers"):
        FolderDataset(copy)
    (copy / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DriveFormatError, match="expected 3 lines"):
        FolderDataset(copy)
    (copy / "meta.json").unlink()
    # a drive without meta.json (written last) is an interrupted write, and says so
    with pytest.raises(DriveFormatError, match=r"an unfinished drive \(its meta\.json"):
        FolderDataset(copy)
    assert FolderDataset.detect(copy)
    (copy / "notes.txt").write_text("mine")  # not a drive's entry: not claimed
    assert not FolderDataset.detect(copy)
    with pytest.raises(DriveFormatError, match=r"meta\.json: file is missing"):
        FolderDataset(copy)


def test_perception_with_wrong_shape(written, tmp_path):
    copy = fresh_copy(written, tmp_path)
    np.savez(copy / "perception" / "front" / "000000.npz", logits=np.zeros((3, 3, 4), np.float16))
    with pytest.raises(DriveFormatError, match="logits: expected shape"):
        FolderDataset(copy)[0]


def test_cli_simulate(tmp_path):
    out = tmp_path / "cli"
    result = CliRunner().invoke(
        app,
        [
            "simulate",
            "--out",
            str(out),
            "--seed",
            "5",
            "--frames",
            "2",
            "--set",
            "simulation.town.grid_y=2",
            "--set",
            "simulation.camera.width=160",
            "--set",
            "simulation.camera.height=64",
            "--set",
            "simulation.lidar.beams=16",
        ],
    )
    assert result.exit_code == 0, result.output
    ds = FolderDataset(out)
    assert len(ds) == 2 and ds.meta["source"]["config"]["seed"] == 5
    assert ds[1].images["front"].shape == (64, 160, 3)
    assert (out / "config.yaml").exists()
    assert "simulate:" in result.output  # the progress bar (stderr)
    # refused (the folder exists) after the bar would have opened at 0 %
    again = CliRunner().invoke(
        app, ["simulate", "--out", str(out), "--frames", "2", "--no-progress"]
    )
    assert "simulate:" not in again.output
    assert again.exit_code == 2 and "overwrite" in again.output
    bad = CliRunner().invoke(app, ["simulate", "--out", str(out), "--set", "simulation.nope=1"])
    assert bad.exit_code == 2 and "unknown key" in bad.output


def test_parallel_export_writes_the_same_bytes(written, tmp_path):
    from uplam.simulation.export import write_synthetic_drive

    seen: list[int] = []
    out = write_synthetic_drive(
        small_config(seed=3, frames=3), tmp_path / "par", workers=2, progress=seen.append
    )
    assert sorted(seen) == [0, 1, 2]

    def files(root):
        return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())

    assert files(out) == files(written)
    for path in sorted(p for p in written.rglob("*") if p.is_file()):
        rel = path.relative_to(written)
        if rel.name == "meta.json":
            continue  # the source field differs (the test wrote source={"generator": "test"})
        assert (out / rel).read_bytes() == path.read_bytes(), rel
    meta = json.loads((out / "meta.json").read_text())
    assert meta["source"]["config"]["seed"] == 3


def test_synthetic_dataloader_from_yaml(tmp_path):
    path = tmp_path / "sim.yaml"
    small_config(seed=2, frames=2).save_yaml(path)
    reg = DataloaderRegistry.default()
    ds = reg.open(path, name="synthetic")
    assert isinstance(ds, SyntheticDrive) and len(ds) == 2 and ds.seed == 2
    assert reg.open(path, name="synthetic", seed=7).seed == 7
    with pytest.raises(ValueError, match="could not guess"):
        reg.guess(path)  # a YAML file is never taken for a drive by guessing


def _edit_meta(copy: Path, edit) -> None:
    meta = json.loads((copy / "meta.json").read_text())
    edit(meta)
    (copy / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda m: m["lidar"].update(frame="vehicle"), "lidar frame 'vehicle' is not supported"),
        (lambda m: m.update(cameras=["front", "rear"]), "differ from the calibrated cameras"),
        (
            lambda m: m["calibration"]["cameras"].append(m["calibration"]["cameras"][0]),
            "'front' listed twice",
        ),
        (
            lambda m: m["calibration"]["cameras"][0].update(width=640.5),
            "width must be a whole number",
        ),
    ],
)
def test_meta_fields_that_would_be_misread_are_refused(written, tmp_path, edit, match):
    copy = fresh_copy(written, tmp_path)
    _edit_meta(copy, edit)
    with pytest.raises(DriveFormatError, match=match):
        FolderDataset(copy)


def _rewrite_perception(copy: Path, **changes: np.ndarray) -> None:
    path = copy / "perception" / "front" / "000001.npz"
    with np.load(path) as npz:
        arrays = dict(npz)
    arrays.update(changes)
    np.savez(path, **arrays)


@pytest.mark.parametrize(
    ("key", "make", "match"),
    [
        ("instance", lambda a: np.full(a.shape, 0.5, np.float32), "instance: expected integer"),
        ("instance", lambda a: np.full(a.shape, 2**40, np.int64), "instance: values"),
        ("valid", lambda a: np.full(a.shape, -1, np.int8), "valid: expected booleans"),
        ("logits", lambda a: a.astype(np.int32), "logits: expected a float array"),
        ("logits", lambda a: np.concatenate([a, a[..., :1]], axis=2), "5 channels"),
    ],
)
def test_perception_values_are_not_cast_silently(written, tmp_path, key, make, match):
    copy = fresh_copy(written, tmp_path)
    with np.load(copy / "perception" / "front" / "000001.npz") as npz:
        reference = npz["logits"][..., 0] if key != "logits" else npz["logits"]
    _rewrite_perception(copy, **{key: make(reference)})
    with pytest.raises(DriveFormatError, match=match):
        FolderDataset(copy)[1]


def test_poses_and_timestamps_errors_name_the_line(written, tmp_path):
    copy = fresh_copy(written, tmp_path)
    lines = (copy / "poses.txt").read_text().splitlines()
    values = lines[1].split()
    values[1] = repr(float(values[1]) + 1e-3)  # r12: no longer a rotation
    (copy / "poses.txt").write_text("\n".join([lines[0], " ".join(values), *lines[2:]]) + "\n")
    with pytest.raises(DriveFormatError, match=r"poses\.txt: line 2: .*not a rotation"):
        FolderDataset(copy)
    shutil.copy(written / "poses.txt", copy / "poses.txt")
    stamps = (copy / "timestamps.txt").read_text().splitlines()
    (copy / "timestamps.txt").write_text("\n".join([stamps[0], stamps[0], stamps[2]]) + "\n")
    with pytest.raises(DriveFormatError, match=r"timestamps\.txt: line 2: timestamps must"):
        FolderDataset(copy)


def test_broken_meta_is_claimed_so_the_error_is_precise(written, tmp_path):
    copy = fresh_copy(written, tmp_path)
    (copy / "meta.json").write_text("{not json")
    assert FolderDataset.detect(copy)
    with pytest.raises(DriveFormatError, match="not valid JSON"):
        DataloaderRegistry.default().open(copy)


def test_missing_perception_of_one_camera_stops_mapping(written, tmp_path):
    copy = fresh_copy(written, tmp_path)
    (copy / "perception" / "front" / "000001.npz").unlink()
    result = CliRunner().invoke(
        app, ["map", str(copy), "--out", str(tmp_path / "m"), "--no-progress"]
    )
    assert result.exit_code != 0
    assert "frame 1" in result.output and "no precomputed perception" in result.output


def test_simulate_refuses_a_taxonomy_it_does_not_label(tmp_path):
    from typer.testing import CliRunner

    from uplam.cli import app

    cfg = tmp_path / "tax.yaml"
    cfg.write_text(
        "classes:\n"
        "  - {name: road, color: [128, 64, 128]}\n"
        "  - {name: marking, color: [255, 215, 0]}\n"
        "  - {name: sign, color: [30, 90, 255], is_thing: true}\n"
        "  - {name: light, color: [0, 200, 80], is_thing: true}\n"
    )
    out = tmp_path / "drive"
    r = CliRunner().invoke(
        app, ["simulate", "--out", str(out), "--frames", "2", "--config", str(cfg)]
    )
    assert r.exit_code == 2, r.output
    assert "the simulator labels the paper's classes" in r.output
    assert not out.exists()


class _MoreClasses:
    """A drive of ``taxonomy`` (its ``taxonomy`` attribute): the frames of ``base`` with
    perception logits padded to ``channels`` (default: one per class) by very unlikely
    channels; frame ``odd`` (if any) keeps ``base``'s channel count."""

    def __init__(self, base, taxonomy, channels=None, odd=None):
        self.base, self.taxonomy, self.odd = base, taxonomy, odd
        self.channels = taxonomy.num_classes if channels is None else channels

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        from dataclasses import replace

        from uplam.data import PerceptionImage

        frame = self.base[i]
        if i == self.odd:
            return frame
        perception = {}
        for cam, per in frame.perception.items():
            h, w, k = per.logits.shape
            pad = np.full((h, w, self.channels - k), -8.0, np.float32)
            logits = np.concatenate([per.logits, pad], axis=-1)
            perception[cam] = PerceptionImage.from_logits(logits, per.instance, valid=per.valid)
        return replace(frame, perception=perception)


def _taxonomy(k, things=(0,)):
    from uplam.classes import ClassTaxonomy

    return ClassTaxonomy.from_specs([(f"k{i}", (10 * i, 20, 30), i in things) for i in range(k)])


def test_write_drive_keeps_the_datasets_own_taxonomy(written, tmp_path):
    # a rewrite of a drive of other classes (K = 9, and K = 4 of other names and thing flags)
    # declares the drive's classes, not the paper's
    nine = write_drive(_MoreClasses(FolderDataset(written), _taxonomy(9)), tmp_path / "nine")
    back = FolderDataset(nine)
    assert back.taxonomy == _taxonomy(9)
    assert back[0].perception["front"].alpha.shape[-1] == 9
    again = write_drive(back, tmp_path / "again")
    assert FolderDataset(again).taxonomy == _taxonomy(9)
    assert FolderDataset(again)[2].perception["front"].alpha.shape[-1] == 9

    four = fresh_copy(written, tmp_path)
    meta = json.loads((four / "meta.json").read_text())
    meta["taxonomy"] = _taxonomy(4, things=(1, 3)).to_records()
    (four / "meta.json").write_text(json.dumps(meta))
    out = write_drive(FolderDataset(four), tmp_path / "four")
    assert FolderDataset(out).taxonomy == _taxonomy(4, things=(1, 3))
    # an explicit taxonomy still wins; a dataset without one gets the paper's
    named = write_drive(FolderDataset(four), tmp_path / "named", taxonomy=PAPER_TAXONOMY)
    assert FolderDataset(named).taxonomy == PAPER_TAXONOMY
    assert FolderDataset(written).taxonomy == PAPER_TAXONOMY


def test_write_drive_refuses_perception_of_other_classes(written, tmp_path):
    ds = FolderDataset(written)
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=r"frame 0, camera 'front'.* 4 class channels.* 9 classes"):
        write_drive(ds, out, taxonomy=_taxonomy(9))
    assert not out.exists()  # refused before anything is written
    # an existing drive is not replaced by a refused rewrite
    copy = fresh_copy(written, tmp_path)
    with pytest.raises(ValueError, match="frame 0"):
        write_drive(_MoreClasses(ds, PAPER_TAXONOMY, channels=5), copy, overwrite=True)
    assert FolderDataset(copy).taxonomy == PAPER_TAXONOMY and len(FolderDataset(copy)) == 3
    # a later frame of other channels stops the write before meta.json: an unfinished drive
    odd = tmp_path / "odd"
    with pytest.raises(ValueError, match=r"frame 1, camera 'front'.* 4 class channels.* 9"):
        write_drive(_MoreClasses(ds, _taxonomy(9), odd=1), odd)
    assert not (odd / "meta.json").exists()
    # without perception the channels are not checked (no perception file is written)
    plain = write_drive(ds, tmp_path / "plain", perception=False, taxonomy=_taxonomy(9))
    assert FolderDataset(plain).taxonomy == _taxonomy(9)


class _StrayClassIds:
    """``base`` with label class id 7 in frame 1's labels (``labels=True``) or in the ground
    truth map (``labels=False``): ids that the paper's 4 classes do not have."""

    def __init__(self, base, labels):
        self.base, self.in_labels = base, labels
        self.calibration = base.calibration

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        return self.base[i]

    @property
    def gt_poses(self):
        return self.base.gt_poses

    @property
    def gt_map(self):
        from dataclasses import replace

        truth = self.base.gt_map
        if self.in_labels:
            return truth
        classes = truth.classes.copy()
        classes.flat[0] = 7
        return replace(truth, classes=classes)

    def labels(self, index, camera):
        classes, instances = self.base.labels(index, camera)
        if self.in_labels and index == 1:
            classes = classes.copy()
            classes[0, 0] = 7
        return classes, instances


def test_write_drive_refuses_label_and_ground_truth_ids_beyond_the_taxonomy(written, tmp_path):
    ds = FolderDataset(written)
    assert ds.gt_map is not None
    with pytest.raises(
        ValueError, match=r"frame 1, camera 'front': labels: class id 7.* 4 classes"
    ):
        write_drive(_StrayClassIds(ds, labels=True), tmp_path / "a")
    assert not (tmp_path / "a" / "meta.json").exists()
    with pytest.raises(ValueError, match=r"ground truth map: class id 7.* 4 classes"):
        write_drive(_StrayClassIds(ds, labels=False), tmp_path / "b")
    assert not (tmp_path / "b" / "meta.json").exists()
    # the same ids are classes of a larger taxonomy
    wide = write_drive(
        _StrayClassIds(ds, labels=True), tmp_path / "c", perception=False, taxonomy=_taxonomy(9)
    )
    assert FolderDataset(wide).labels(1, "front")[0][0, 0] == 7
