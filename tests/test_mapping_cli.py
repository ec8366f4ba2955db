"""``uplam map`` end to end with a registered test loader, and the pose sources."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import yaml
from PIL import Image
from typer.testing import CliRunner

from mapping_helpers import TinyDriveLoader
from uplam.cli import app
from uplam.data import registry
from uplam.data.pose_sources import (
    POSE_SOURCES,
    load_pose_file,
    parse_pose_spec,
    resolve_poses,
)
from uplam.geometry import se3_from_se2
from uplam.mapping import PanopticMap


@pytest.fixture
def drive(tmp_path, monkeypatch):
    monkeypatch.setitem(
        registry.BUILTIN_DATALOADERS, "tiny-drive", "mapping_helpers:TinyDriveLoader"
    )
    path = tmp_path / "drive"
    path.mkdir()
    (path / "tiny-drive.marker").touch()
    return path


def test_map_command_writes_everything(drive, tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(
        app,
        [
            "map",
            str(drive),
            "--out",
            str(out),
            "--method",
            "latest",
            "--set",
            "mapping.resolution_m=0.2",
        ],
    )
    assert result.exit_code == 0, result.output
    names = {p.name for p in out.iterdir()}
    assert {
        "map.npz",
        "panoptic.png",
        "uncertainty.png",
        "map_server.png",
        "map_server.yaml",
        "landmarks.csv",
        "frames.csv",
        "config.yaml",
        "summary.json",
    } <= names
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["mapping"]["method"] == "latest" and cfg["mapping"]["resolution_m"] == 0.2
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["landmarks"] == 1
    assert summary["frame_range"] == {"start": 0, "stop": 4}
    pts = summary["points"]
    assert pts["non_finite"] > 0 and pts["total"] == pts["integrated"] + pts["dropped"]
    m = PanopticMap.load(out / "map.npz")
    assert m.resolution == 0.2 and m.num_cells == summary["observed_cells"]
    img = np.asarray(Image.open(out / "panoptic.png"))
    assert img.shape[:2] == m.window().shape
    with (out / "landmarks.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows[0]["class"] == "sign" and int(rows[0]["observations"]) == 4
    with (out / "frames.csv").open() as fh:
        frames = list(csv.DictReader(fh))
    assert len(frames) == 4 and all(int(f["non_finite"]) > 0 for f in frames)


def test_map_command_default_run_dir_and_pose_file(drive, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    poses = np.stack([se3_from_se2(float(i), 0.0, 0.0) for i in range(4)])
    pose_file = tmp_path / "poses.txt"
    np.savetxt(pose_file, poses[:, :3, :].reshape(4, 12))
    result = CliRunner().invoke(
        app, ["map", str(drive), "--poses", f"file:{pose_file}", "--stop", "2"]
    )
    assert result.exit_code == 0, result.output
    latest = tmp_path / "results" / "latest"
    assert (latest / "map.npz").exists()
    assert json.loads((latest / "summary.json").read_text())["frames"] == 2


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--method", "mean"], "method"),
        (["--poses", "nope"], "unknown kind"),
        (["--poses", "file:/does/not/exist.txt"], "not found"),
        (["--perception", "nope:1"], "unknown combination"),
        (["--dataloader", "nope"], "unknown dataloader"),
        (["--set", "mapping.nope=1"], "nope"),
    ],
)
def test_map_command_errors(drive, tmp_path, args, match):
    result = CliRunner().invoke(app, ["map", str(drive), "--out", str(tmp_path / "o"), *args])
    assert result.exit_code == 2
    assert match in result.output


def test_pose_sources(tmp_path):
    ds = TinyDriveLoader(tmp_path, frames=3)
    np.testing.assert_array_equal(resolve_poses("dataset", ds), ds.gt_poses)
    assert set(POSE_SOURCES) >= {"dataset", "file"}
    assert parse_pose_spec("file:C:/x.txt") == ("file", "C:/x.txt")
    npy = tmp_path / "p.npy"
    np.save(npy, ds.gt_poses)
    np.testing.assert_array_equal(resolve_poses(f"file:{npy}", ds), ds.gt_poses)
    txt = tmp_path / "p.txt"
    txt.write_text(
        "# kitti style\n" + "\n".join(" ".join(map(str, p[:3].ravel())) for p in ds.gt_poses)
    )
    np.testing.assert_allclose(load_pose_file(txt), ds.gt_poses)
    full = tmp_path / "p16.txt"
    full.write_text("\n".join(" ".join(map(str, p.ravel())) for p in ds.gt_poses))
    np.testing.assert_allclose(resolve_poses(f"file:{full}", ds), ds.gt_poses)
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(ValueError, match="12 or 16"):
        load_pose_file(bad)
    short = tmp_path / "short.npy"
    np.save(short, ds.gt_poses[:2])
    with pytest.raises(ValueError, match="expected 3 poses"):
        resolve_poses(f"file:{short}", ds)
    skew = ds.gt_poses.copy()
    skew[1, 0, 0] = 2.0
    np.save(short, skew)
    with pytest.raises(ValueError, match="pose 1 is not a rigid"):
        resolve_poses(f"file:{short}", ds)
    seen = {}

    def custom(dataset, argument, run_dir):
        seen.update(argument=argument, run_dir=run_dir)
        return ds.gt_poses

    out = resolve_poses("odo:fast", ds, tmp_path, {"odo": custom})
    assert out.shape == (3, 4, 4) and seen == {"argument": "fast", "run_dir": tmp_path}


def test_dataset_poses_fall_back_to_frame_poses(tmp_path):
    ds = TinyDriveLoader(tmp_path, frames=2)

    class FramePoses:
        def __len__(self):
            return 2

        def __getitem__(self, i):
            f = ds[i]
            f.pose_world_vehicle = ds.gt_poses[i]
            return f

    np.testing.assert_array_equal(resolve_poses("dataset", FramePoses()), ds.gt_poses)

    class NoPoses(FramePoses):
        def __getitem__(self, i):
            return ds[i]

    with pytest.raises(ValueError, match="no gt_poses"):
        resolve_poses("dataset", NoPoses())


def test_map_command_skips_images_of_huge_windows(drive, tmp_path, monkeypatch):
    from uplam.cli import map_cmd

    monkeypatch.setattr(map_cmd, "IMAGE_MAX_CELLS", 10)
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["map", str(drive), "--out", str(out), "--stop", "1"])
    assert result.exit_code == 0, result.output
    assert "skipped the PNG" in result.output
    assert (out / "map.npz").exists() and not (out / "panoptic.png").exists()


def test_map_command_progress_bar_can_be_switched_off(drive, tmp_path):
    args = ["map", str(drive), "--stop", "2"]
    shown = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "a")])
    quiet = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "b"), "--no-progress"])
    assert shown.exit_code == 0 and quiet.exit_code == 0, quiet.output
    assert "mapping:" in shown.output and "mapping:" not in quiet.output
    assert "mapped 2 frames" in quiet.output


def test_map_command_scores_the_map_against_the_drives_ground_truth(drive, tmp_path, monkeypatch):
    from mapping_helpers import TinyDriveLoader
    from uplam.data.ground_truth import GroundTruthMap

    first = CliRunner().invoke(app, ["map", str(drive), "--out", str(tmp_path / "a")])
    assert first.exit_code == 0, first.output
    assert not (tmp_path / "a" / "metrics.json").exists()  # the drive has no ground truth
    # ground truth = the evidential map itself: every score is perfect
    layers = PanopticMap.load(tmp_path / "a" / "map.npz").layers("evidential")
    gt = GroundTruthMap(window=layers.window, classes=layers.classes, instances=layers.instances)
    monkeypatch.setattr(TinyDriveLoader, "gt_map", gt, raising=False)
    out = tmp_path / "b"
    result = CliRunner().invoke(app, ["map", str(drive), "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())["mapping"]
    assert set(metrics) == {"evidential", "log_odds_softmax", "latest"}
    assert metrics["evidential"]["miou"] == 100.0
    assert metrics["evidential"]["iou"]["drivable"] == 100.0
    assert metrics["evidential"]["evaluated_cells"] == int((layers.counts > 0).sum())
    assert "Map vs ground truth" in result.output and "evidential" in result.output
    assert json.loads((out / "summary.json").read_text())["files"]["metrics"] == "metrics.json"


def test_resolve_poses_passes_progress_to_sources_that_take_it(tmp_path):
    ds = TinyDriveLoader(tmp_path)
    seen = []

    def with_bar(dataset, argument, run_dir, *, progress=True):
        seen.append(progress)
        return dataset.gt_poses

    def without_bar(dataset, argument, run_dir):
        seen.append("called")
        return dataset.gt_poses

    sources = {"bar": with_bar, "plain": without_bar}
    resolve_poses("bar", ds, None, sources, progress=False)
    resolve_poses("bar", ds, None, sources)
    resolve_poses("plain", ds, None, sources, progress=False)
    assert seen == [False, True, "called"]


def test_map_command_without_perception_fails_before_computing_poses(drive, tmp_path, monkeypatch):
    from mapping_helpers import TinyDriveLoader
    from uplam.data import pose_sources

    original = TinyDriveLoader.__getitem__

    def no_perception(self, index):
        frame = original(self, index)
        return type(frame)(frame.index, frame.timestamp, frame.points, frame.calibration)

    monkeypatch.setattr(TinyDriveLoader, "__getitem__", no_perception)
    called = []
    monkeypatch.setitem(pose_sources.POSE_SOURCES, "slow", lambda *a: called.append(1))
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["map", str(drive), "--out", str(out), "--poses", "slow"])
    assert result.exit_code != 0 and "no precomputed perception" in result.output
    assert not called and not out.exists()


def _perfect_ground_truth(drive, tmp_path, monkeypatch):
    """Make the tiny drive's ground truth its own evidential map (0.1 m cells)."""
    from mapping_helpers import TinyDriveLoader
    from uplam.data.ground_truth import GroundTruthMap

    first = CliRunner().invoke(app, ["map", str(drive), "--out", str(tmp_path / "gt")])
    assert first.exit_code == 0, first.output
    layers = PanopticMap.load(tmp_path / "gt" / "map.npz").layers("evidential")
    gt = GroundTruthMap(window=layers.window, classes=layers.classes, instances=layers.instances)
    monkeypatch.setattr(TinyDriveLoader, "gt_map", gt, raising=False)


def test_map_command_skips_scores_of_another_resolution_and_removes_stale_ones(
    drive, tmp_path, monkeypatch
):
    _perfect_ground_truth(drive, tmp_path, monkeypatch)
    out = tmp_path / "run"
    scored = CliRunner().invoke(app, ["map", str(drive), "--out", str(out), "--no-progress"])
    assert scored.exit_code == 0 and (out / "metrics.json").exists(), scored.output
    # the same folder, 0.2 m cells: the 0.1 m ground truth cannot score it cell by cell
    args = ["map", str(drive), "--out", str(out), "--set", "mapping.resolution_m=0.2"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "0.2 m differ from the ground truth's 0.1 m" in result.output
    assert not (out / "metrics.json").exists()  # the earlier run's scores are gone
    assert "metrics" not in json.loads((out / "summary.json").read_text())["files"]


def test_map_command_corrupt_ground_truth_fails_before_mapping(drive, tmp_path, monkeypatch):
    from mapping_helpers import TinyDriveLoader

    def broken(self):
        raise ValueError(f"{self.path}/ground_truth/map.npz: not a readable .npz archive")

    monkeypatch.setattr(TinyDriveLoader, "gt_map", property(broken), raising=False)
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["map", str(drive), "--out", str(out)])
    assert result.exit_code == 2
    assert "not a readable .npz archive" in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_map_command_of_a_drive_without_points_writes_an_empty_map(drive, tmp_path, monkeypatch):
    from mapping_helpers import TinyDriveLoader

    _perfect_ground_truth(drive, tmp_path, monkeypatch)
    original = TinyDriveLoader.__getitem__

    def no_points(self, index):
        frame = original(self, index)
        return type(frame)(
            frame.index,
            frame.timestamp,
            frame.points[:0],
            frame.calibration,
            perception=frame.perception,
        )

    monkeypatch.setattr(TinyDriveLoader, "__getitem__", no_points)
    out = tmp_path / "run"
    (out).mkdir()
    (out / "panoptic.png").write_bytes(b"an earlier run's image")
    result = CliRunner().invoke(app, ["map", str(drive), "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "no observed cells; skipped the PNG" in result.output
    assert "no observed cells; skipped the scores" in result.output
    assert PanopticMap.load(out / "map.npz").num_cells == 0
    assert not (out / "panoptic.png").exists()
    assert json.loads((out / "summary.json").read_text())["observed_cells"] == 0


@pytest.mark.parametrize("command", ["map", "localize", "demo"])
def test_an_output_path_that_is_a_file_is_a_clear_error(drive, tmp_path, command):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    extra = {"map": [str(drive)], "localize": [str(drive), "--map", "ground-truth"], "demo": []}
    for out, reason in [(afile, "exists and is not a folder"), (afile / "sub", "cannot create")]:
        result = CliRunner().invoke(app, [command, *extra[command], "--out", str(out)])
        assert result.exit_code == 2, result.output
        assert f"--out: {out}: {reason}" in result.output
        assert "Traceback" not in result.output
    assert afile.read_text() == "not a folder"


def test_refused_runs_leave_no_run_folder_and_keep_latest(drive, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ok = CliRunner().invoke(app, ["map", str(drive), "--no-progress"])
    assert ok.exit_code == 0, ok.output
    before = (tmp_path / "results" / "latest").resolve()
    for args in (["--start", "10"], ["--start", "3", "--stop", "2"], ["--poses", "file:nope.txt"]):
        bad = CliRunner().invoke(app, ["map", str(drive), *args, "--no-progress"])
        assert bad.exit_code == 2 and "error:" in bad.output, bad.output
        assert (tmp_path / "results" / "latest").resolve() == before
    assert len([p for p in (tmp_path / "results").iterdir() if not p.is_symlink()]) == 1
    nested = tmp_path / "new" / "a" / "b"
    bad = CliRunner().invoke(
        app, ["map", str(drive), "--poses", "file:nope.txt", "--out", str(nested)]
    )
    assert bad.exit_code == 2 and not (tmp_path / "new").exists()  # its new parents too
    bad = CliRunner().invoke(app, ["map", str(drive), "--device", "gpu", "--no-progress"])
    assert bad.exit_code == 2 and "--device" in bad.output


def test_map_command_takes_the_ros_export_classes_from_the_configuration(drive, tmp_path):
    def ros_values(out, *sets):
        args = ["map", str(drive), "--out", str(out), "--no-progress"]
        for item in sets:
            args += ["--set", item]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        return set(np.unique(np.asarray(Image.open(out / "map_server.png"))).tolist())

    default = ros_values(tmp_path / "default")
    assert 254 in default  # drivable and marking cells are free
    nothing_free = ros_values(tmp_path / "none", "mapping.ros_export.free_classes=[]")
    assert 254 not in nothing_free and 205 in nothing_free
    bad = CliRunner().invoke(
        app,
        ["map", str(drive), "--out", str(tmp_path / "bad"), "--set",
         "mapping.ros_export.free_classes=[road]"],
    )  # fmt: skip
    assert bad.exit_code == 2 and "unknown class 'road'" in bad.output
    assert not (tmp_path / "bad").exists()
