"""Perception input that looks wrong (probabilities or log-softmax stored as logits), NaN/inf
perception pixels, and the normalized association figures and empty-map causes of
``uplam map``, on a tiny drive of ``uplam simulate``."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from uplam.cli import app
from uplam.data import PerceptionImage
from uplam.data.perception_image import logits_findings
from uplam.datasets.folder import FolderDataset
from uplam.mapping import AssociationCounts, MapBuilder


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-frame drive with a small camera and a sparse LiDAR (read-only: tests copy it)."""
    out = tmp_path_factory.mktemp("sim") / "drive"
    result = CliRunner().invoke(
        app,
        [
            "simulate",
            "--out",
            str(out),
            "--frames",
            "2",
            "--no-progress",
            "--set",
            "simulation.camera.width=160",
            "--set",
            "simulation.camera.height=64",
            "--set",
            "simulation.lidar.beams=16",
        ],
    )
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture
def drive(simulated: Path, tmp_path: Path) -> Path:
    """A copy of the simulated drive that the test may change."""
    return Path(shutil.copytree(simulated, tmp_path / "drive"))


def _perception_files(drive: Path) -> list[Path]:
    return sorted((drive / "perception").glob("*/*.npz"))


def _rewrite_logits(drive: Path, change) -> None:
    for path in _perception_files(drive):
        with np.load(path) as npz:
            arrays = dict(npz)
        arrays["logits"] = change(arrays["logits"].astype(np.float64)).astype(np.float16)
        np.savez(path, **arrays)


def _log_softmax(logits: np.ndarray) -> np.ndarray:
    top = logits.max(axis=2, keepdims=True)
    return logits - top - np.log(np.exp(logits - top).sum(axis=2, keepdims=True))


def _map(drive: Path, out: Path, *extra: str):
    result = CliRunner().invoke(
        app, ["map", str(drive), "--out", str(out), "--no-progress", *extra]
    )
    assert result.exit_code == 0, result.output
    return result, json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize(
    ("change", "looks_like"),
    [
        (lambda o: np.exp(_log_softmax(o)), "probabilities"),
        (_log_softmax, "log-probabilities"),
    ],
)
def test_normalized_outputs_stored_as_logits_are_reported_once(drive, tmp_path, change, looks_like):
    _rewrite_logits(drive, change)
    result, summary = _map(drive, tmp_path / "run")
    first = _perception_files(drive)[0].relative_to(drive).as_posix()
    expected = f"warning: {drive}: {first}: 'logits' look like {looks_like} "
    lines = [line for line in result.stderr.splitlines() if "'logits' look like" in line]
    assert len(lines) == 1 and lines[0].startswith(expected), result.stderr
    assert summary["warnings"] == [lines[0].removeprefix("warning: ")]
    # the loader checks the first logits it reads, once; from_logits itself does not warn
    ds = FolderDataset(drive)
    for i in range(len(ds)):
        ds[i]
    assert len(ds.perception_warnings) == 1 and looks_like in ds.perception_warnings[0]


def test_a_multi_drive_build_reports_each_drives_perception_warning_once(
    drive, simulated, tmp_path
):
    _rewrite_logits(drive, lambda o: np.exp(_log_softmax(o)))
    (drive / "lidar" / "000000.bin").write_bytes(b"\0" * 16)  # another recording, one point
    out = tmp_path / "fleet"
    # one partition per frame: each reads the drive anew, the build reports it once
    args = ["--out", str(out), "--no-progress", "--set", "distributed.chunk_frames=1"]
    result = CliRunner().invoke(app, ["map", str(simulated), str(drive), *args])
    assert result.exit_code == 0, result.output
    lines = [line for line in result.stderr.splitlines() if "'logits' look like" in line]
    assert len(lines) == 1 and lines[0].startswith(f"warning: {drive}: "), result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert lines[0].removeprefix("warning: ") in summary["warnings"]


def test_real_logits_give_no_warning(simulated, tmp_path):
    for path in _perception_files(simulated):
        with np.load(path) as npz:
            assert logits_findings(npz["logits"]) == []
    result, summary = _map(simulated, tmp_path / "run")
    assert summary["warnings"] == [] and "warning" not in result.stderr


def test_findings_of_arrays():
    rng = np.random.default_rng(0)
    logits = rng.normal(0.0, 3.0, (8, 9, 4))
    assert logits_findings(logits) == []
    probs = np.exp(_log_softmax(logits))
    assert "probabilities" in logits_findings(probs)[0]
    assert "log-probabilities" in logits_findings(_log_softmax(logits))[0]
    # all in [0, 1] but not summing to 1, and all <= 0 but not normalized: plain logits
    assert logits_findings(probs * 0.5) == [] and logits_findings(_log_softmax(logits) - 1) == []
    assert logits_findings(probs[:, :, :1]) == []  # one class: cannot be told apart
    with_nan = probs.copy()
    with_nan[0, 0, 0] = np.nan
    assert "probabilities" in logits_findings(with_nan)[0]  # NaN pixels are left out


def test_non_finite_pixels_are_invalid_and_counted():
    logits = np.zeros((3, 4, 2), np.float32)
    logits[1, 2, 0] = np.nan
    logits[0, 0, 1] = -np.inf
    per = PerceptionImage.from_logits(logits)
    assert per.non_finite_pixels == 2
    assert not per.valid[1, 2] and not per.valid[0, 0] and per.valid.sum() == 10
    assert np.isfinite(per.alpha).all() and np.isnan(logits[1, 2, 0])  # input untouched
    # a NaN in the void channel counts too; the caller's valid mask still applies
    void = np.zeros((3, 4, 1), np.float32)
    void[1, 1, 0] = np.nan
    voided = PerceptionImage.from_logits(
        np.concatenate([logits, void], axis=2), void_channel=True, valid=np.eye(3, 4, dtype=bool)
    )
    assert voided.non_finite_pixels == 3 and voided.num_classes == 2
    assert voided.valid.tolist() == (np.eye(3, 4) * [[0], [0], [1]]).astype(bool).tolist()
    alpha = np.full((3, 4, 2), 2.0)
    alpha[2, 3, 1] = np.inf
    ev = PerceptionImage.from_evidence(alpha)
    assert ev.non_finite_pixels == 1 and not ev.valid[2, 3] and ev.valid.sum() == 11
    assert PerceptionImage.from_evidence(np.full((3, 4, 2), 2.0)).non_finite_pixels == 0
    # wrong shapes and types are still errors
    with pytest.raises(ValueError, match="logits: expected shape"):
        PerceptionImage.from_logits(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="valid: expected shape"):
        PerceptionImage.from_evidence(alpha, valid=np.ones((1, 4), bool))


def _pixels_of_points(points: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
    uv, depth = camera.project(points[:, :3].astype(np.float64))
    with np.errstate(invalid="ignore"):
        inside = (
            (depth > 0)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] < camera.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < camera.height)
        )
    rows = np.where(inside, np.floor(np.where(inside, uv[:, 1], 0)), -1).astype(np.int64)
    cols = np.where(inside, np.floor(np.where(inside, uv[:, 0], 0)), -1).astype(np.int64)
    return rows, cols


def test_a_nan_pixel_loses_only_its_points(drive, tmp_path):
    ds = FolderDataset(drive)
    frame = ds[0]
    (name,) = frame.perception  # the simulated drive has one camera
    per = frame.perception[name]
    rows, cols = _pixels_of_points(frame.points, frame.calibration.cameras[name])
    in_range = np.linalg.norm(frame.points[:, :3], axis=1) <= 40.0
    hit = (rows >= 0) & in_range
    hit &= per.valid[np.maximum(rows, 0), np.maximum(cols, 0)]
    # the valid pixel that most associated points land on
    pixels, counts = np.unique(np.stack([rows[hit], cols[hit]], axis=1), axis=0, return_counts=True)
    row, col = pixels[int(np.argmax(counts))]
    on_pixel = int(counts.max())
    assert on_pixel >= 1

    clean = MapBuilder().integrate(frame, pose_world_vehicle=np.eye(4))
    path = drive / "perception" / name / "000000.npz"
    with np.load(path) as npz:
        arrays = dict(npz)
    arrays["logits"][row, col, 0] = np.nan
    np.savez(path, **arrays)
    broken = FolderDataset(drive)[0]
    assert broken.perception[name].non_finite_pixels == 1
    builder = MapBuilder()
    report = builder.integrate(broken, pose_world_vehicle=np.eye(4))
    assert report.integrated == clean.integrated - on_pixel
    assert report.association.void == clean.association.void + on_pixel
    assert report.non_finite_pixels == 1 and builder.counters.non_finite_pixels == 1

    result, summary = _map(drive, tmp_path / "run")
    assert summary["perception_pixels"] == {"non_finite": 1}
    assert "1 NaN/inf perception pixels" in result.stdout
    with (tmp_path / "run" / "frames.csv").open() as fh:
        assert [int(r["non_finite_pixels"]) for r in csv.DictReader(fh)] == [1, 0]


def test_shares_match_the_counts(simulated, tmp_path):
    result, summary = _map(simulated, tmp_path / "run")
    p = summary["points"]
    in_front = p["total"] - p["non_finite"] - p["out_of_range"] - p["behind_cameras"]
    in_image = p["void"] + p["associated"]
    shares = summary["point_shares"]
    assert shares["in_image_of_in_front"] == pytest.approx(in_image / in_front, abs=1e-6)
    assert shares["not_void_of_in_image"] == pytest.approx(p["associated"] / in_image, abs=1e-6)
    assert 0.01 < shares["in_image_of_in_front"] < 1 and 0 < shares["not_void_of_in_image"] < 1
    assert summary["perception_pixels"] == {"non_finite": 0}
    assert f"{100 * in_image / in_front:.1f} % of the in-range points in front" in result.stdout

    # a multi-drive build gives the same figures over its drives (here the drive twice)
    copy = tmp_path / "copy"
    shutil.copytree(simulated, copy)
    (copy / "lidar" / "000000.bin").write_bytes(b"\0" * 16)  # another recording, one point
    out = tmp_path / "fleet"
    run = CliRunner().invoke(
        app, ["map", str(simulated), str(copy), "--out", str(out), "--no-progress"]
    )
    assert run.exit_code == 0, run.output
    fleet = json.loads((out / "summary.json").read_text())
    f = fleet["points"]
    in_front = f["total"] - f["non_finite"] - f["out_of_range"] - f["behind_cameras"]
    in_image = f["void"] + f["associated"]
    assert f["total"] > p["total"]
    assert fleet["point_shares"]["in_image_of_in_front"] == pytest.approx(
        in_image / in_front, abs=1e-6
    )
    assert fleet["perception_pixels"] == {"non_finite": 0}


def _edit_meta(drive: Path, change) -> None:
    meta = json.loads((drive / "meta.json").read_text())
    for cam in meta["calibration"]["cameras"]:
        change(cam)
    (drive / "meta.json").write_text(json.dumps(meta))


def _in_millimetres(drive: Path) -> None:
    meta = json.loads((drive / "meta.json").read_text())
    columns = len(meta["lidar"]["columns"])
    for path in sorted((drive / "lidar").glob("*.bin")):
        pts = np.fromfile(path, np.float32).reshape(-1, columns)
        pts[:, :3] *= 1000.0
        pts.tofile(path)


def _camera_behind(cam: dict) -> None:
    cam["T_cam_lidar"][2][3] -= 1000.0  # every point within range is behind the camera


def _principal_point_off_image(cam: dict) -> None:
    cam["intrinsics"][0][2] += 1e5


@pytest.mark.parametrize(
    ("break_drive", "cause"),
    [
        (
            _in_millimetres,
            "finite points beyond association.max_range_m 40 m: are the points in metres?",
        ),
        (
            lambda d: _edit_meta(d, _camera_behind),
            "in-range points behind every camera: is T_cam_lidar camera <- lidar?",
        ),
        (
            lambda d: _edit_meta(d, _principal_point_off_image),
            "in front of a camera inside an image: does K match the image size?",
        ),
    ],
)
def test_an_empty_map_says_why(drive, tmp_path, break_drive, cause):
    break_drive(drive)
    result, summary = _map(drive, tmp_path / "run")
    assert summary["observed_cells"] == 0
    (line,) = [ln for ln in result.stderr.splitlines() if "map_server exports" in ln]
    assert line.startswith(f"warning: {drive}: the map has no observed cells; skipped the PNG")
    assert "; likely cause: " in line and line.endswith(cause)
    assert any(cause in w for w in summary["warnings"])


def test_few_points_in_the_images_warn():
    from uplam.cli.map_cmd import _low_in_image_share, empty_map_cause
    from uplam.mapping.builder import MappingCounters

    few = AssociationCounts(total=10_000, outside_images=9_950, void=20, associated=30)
    assert few.in_image_share == pytest.approx(0.005)
    assert "0.5 % of the in-range points in front of a camera" in _low_in_image_share(few)
    good = AssociationCounts(total=1000, behind_cameras=500, outside_images=380, associated=120)
    assert _low_in_image_share(good) is None
    void = MappingCounters(frames=1, association=AssociationCounts(total=5, void=5))
    assert "invalid pixels" in empty_map_cause(void, 40.0)
    assert empty_map_cause(MappingCounters(frames=1), 40.0) is None
