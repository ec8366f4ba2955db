"""Names and numbers from shared input files (meta.json, configuration files, map headers)
cannot make uplam read or write outside the drive / --out folder, and hostile JSON gives the
file's own format error naming it (cases a hostile-file audit found)."""

from __future__ import annotations

import json
import shutil
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from simulation_support import small_config
from uplam.cli import app
from uplam.config import ConfigError, UplamConfig
from uplam.config.simulation import CameraSimConfig
from uplam.data import Calibration, CameraCalibration
from uplam.data.registry import DataloaderRegistry
from uplam.datasets.folder import DriveFormatError, FolderDataset, write_drive
from uplam.mapping import MapBuilder, MapFormatError, PanopticMap
from uplam.mapping.map_file import HEADER_NAME
from uplam.simulation import SyntheticDrive

K = np.array([[100.0, 0.0, 40.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]])
# one digit more than Python's int() takes from text (0: no limit, then nothing is refused)
HUGE_INT = "9" * (max(sys.get_int_max_str_digits(), 4300) + 1)
HOSTILE_NAMES = [
    "../../outside",
    "..",
    ".",
    "",
    "/tmp/outside",
    "a/b",
    "a\\b",
    "front\x00",
    "front\n",
    "x" * 65,
    "caméra",
    # folders Windows reserves or renames: device names (any case, any extension), a
    # trailing dot, only dots
    "CON",
    "nul",
    "com1.front",
    "LPT9",
    "front.",
    "...",
]


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drive") / "town"
    write_drive(SyntheticDrive(small_config(seed=3, frames=3)), out, source={"generator": "test"})
    return out


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def _copy_with_meta(written: Path, tmp_path: Path, edit) -> Path:
    """A copy of the drive at tmp_path/drive/copy with meta.json edited by ``edit(meta)``."""
    folder = Path(shutil.copytree(written, tmp_path / "drive" / "copy"))
    meta = json.loads((folder / "meta.json").read_text())
    edit(meta)
    (folder / "meta.json").write_text(json.dumps(meta))
    return folder


def _rename_camera(name: str):
    def edit(meta: dict) -> None:
        meta["cameras"] = [name]
        meta["calibration"]["cameras"][0]["name"] = name

    return edit


# --- camera names -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_a_camera_name_must_be_one_safe_path_component(name):
    with pytest.raises(ValueError, match=r"camera name: .* is not a usable name; expected 1 to 64"):
        CameraCalibration(name, K, 80, 60, np.eye(4))
    with pytest.raises(ValueError, match="not a usable name"):
        CameraSimConfig(name=name)


@pytest.mark.parametrize(
    "name", ["front", "image_02", "123", "cam.left-1", "A" * 64, "COM10", "console", ".left"]
)
def test_usual_camera_names_are_kept(name):
    assert CameraCalibration(name, K, 80, 60, np.eye(4)).name == name
    assert CameraSimConfig(name=name).name == name


def test_a_camera_name_must_be_text():
    with pytest.raises(ValueError, match="camera name: expected a name"):
        CameraCalibration.from_dict(
            {"name": 7, "intrinsics": K.tolist(), "width": 80, "height": 60, "T_cam_lidar": []}
        )


def test_simulate_refuses_a_camera_name_leaving_out(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text("simulation:\n  camera:\n    name: ../../../escaped_cam\n")
    before = _files(tmp_path)
    out = tmp_path / "a" / "b" / "out"  # images/../../../escaped_cam would be tmp_path/a/
    result = CliRunner().invoke(
        app, ["simulate", "--config", str(config), "-o", str(out), "--frames", "3"]
    )
    assert result.exit_code == 2, result.output
    assert "c.yaml" in result.output and "simulation.camera.name" in result.output
    assert "not a usable name" in result.output
    assert _files(tmp_path) == before


@pytest.mark.parametrize("name", ["../../outside", "/tmp/outside", "front/../../../outside"])
def test_a_drive_whose_camera_name_leaves_it_is_refused_on_open(written, tmp_path, name):
    folder = _copy_with_meta(written, tmp_path, _rename_camera(name))
    # the files that a traversing name would have read: the drive's own, one folder up
    decoy = tmp_path / "outside"
    shutil.copytree(written / "perception" / "front", decoy)
    for png in (written / "images" / "front").iterdir():
        shutil.copy(png, decoy)
    with pytest.raises(DriveFormatError, match=r"copy/meta\.json: .*camera name: .*usable name"):
        FolderDataset(folder)
    before = _files(tmp_path)
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["map", str(folder), "--out", str(out), "--no-progress"])
    assert result.exit_code != 0
    assert "meta.json" in result.output and "camera name" in result.output
    assert _files(tmp_path) == before


# --- intrinsics -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "edit",
    [
        lambda k: k.__setitem__((2, 2), -1.0),
        lambda k: k.__setitem__((2, 2), 0.0),
        lambda k: k.__setitem__((2, 2), 2.0),
        lambda k: k.__setitem__((2, 0), 1e-3),
        lambda k: k.__setitem__((1, 0), 0.5),
    ],
)
def test_intrinsics_must_be_a_pinhole_matrix(edit):
    bad = K.copy()
    edit(bad)
    with pytest.raises(ValueError, match=r"c\.intrinsics: expected a pinhole K .*0 0 1"):
        CameraCalibration("c", bad, 80, 60, np.eye(4))


@pytest.mark.parametrize("value", [0.0, -100.0, float("nan"), float("inf")])
def test_focal_lengths_must_be_finite_and_positive(value):
    bad = K.copy()
    bad[1, 1] = value
    with pytest.raises(ValueError, match="focal lengths must be finite and > 0"):
        CameraCalibration("c", bad, 80, 60, np.eye(4))


def test_skew_is_accepted_and_projected():
    skewed = K.copy()
    skewed[0, 1] = 2.0
    cam = CameraCalibration("c", skewed, 80, 60, np.eye(4))
    uv, depth = cam.project(np.array([[1.0, 2.0, 4.0]]))
    np.testing.assert_allclose(uv[0], [100.0 * 0.25 + 2.0 * 0.5 + 40.0, 100.0 * 0.5 + 30.0])
    assert depth[0] == 4.0


def test_a_drive_with_a_negative_third_row_is_refused(written, tmp_path):
    def edit(meta: dict) -> None:
        meta["calibration"]["cameras"][0]["intrinsics"][2] = [0, 0, -1]

    folder = _copy_with_meta(written, tmp_path, edit)
    with pytest.raises(DriveFormatError, match=r"meta\.json: .*front\.intrinsics: .*0 0 1"):
        FolderDataset(folder)


# --- JSON -------------------------------------------------------------------------------------


def _raw_meta(written: Path, tmp_path: Path, rewrite) -> Path:
    folder = Path(shutil.copytree(written, tmp_path / "copy"))
    text = (folder / "meta.json").read_text()
    (folder / "meta.json").write_text(rewrite(text))
    return folder


@pytest.mark.parametrize(
    ("rewrite", "needle"),
    [
        (lambda s: s.replace("{", '{"x": ' + "[" * 100_000 + "]" * 100_000 + ",", 1), "deeply"),
        (lambda s: s.replace("{", '{"x": ' + HUGE_INT + ",", 1), "an integer of more than"),
        (lambda s: s.replace("{", '{"num_frames": 5,', 1), "key 'num_frames' is given twice"),
        (lambda s: s.replace('"lidar": {', '"lidar": {"dtype": "float64", ', 1), "'dtype' is"),
    ],
)
def test_hostile_meta_json_is_the_drive_format_error(written, tmp_path, rewrite, needle):
    if "integer" in needle and sys.get_int_max_str_digits() == 0:
        pytest.skip("this Python converts integers of any length (PYTHONINTMAXSTRDIGITS=0)")
    folder = _raw_meta(written, tmp_path, rewrite)
    assert FolderDataset.detect(folder)  # claimed, so that opening says what is wrong
    with pytest.raises(DriveFormatError, match=rf"copy/meta\.json: .*{needle}"):
        DataloaderRegistry.default().open(folder)


def test_the_config_refuses_duplicate_keys_too(tmp_path):
    # the rule meta.json now follows: the YAML loader's
    (tmp_path / "c.yaml").write_text("simulation:\n  seed: 1\n  seed: 2\n")
    with pytest.raises(ConfigError, match="given twice"):
        UplamConfig.from_yaml(tmp_path / "c.yaml")


@pytest.mark.skipif(sys.get_int_max_str_digits() == 0, reason="integers of any length parse")
def test_a_huge_integer_in_a_map_header_names_the_file(tmp_path):
    builder = MapBuilder()
    path = builder.map.save(tmp_path / "map.npz")
    with zipfile.ZipFile(path) as zf:
        members = {i.filename: zf.read(i.filename) for i in zf.infolist()}
    header = members[HEADER_NAME].decode()
    members[HEADER_NAME] = header.replace("{", '{"x": ' + HUGE_INT + ",", 1).encode()
    bad = tmp_path / "huge_int.npz"
    with zipfile.ZipFile(bad, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    digits = sys.get_int_max_str_digits()
    with pytest.raises(MapFormatError, match=rf"huge_int\.npz: header\.json .*{digits} digits"):
        PanopticMap.load(bad)


def test_camera_names_that_differ_only_in_case_are_refused():
    cams = {n: CameraCalibration(n, K, 80, 60, np.eye(4)) for n in ("front", "Front")}
    with pytest.raises(ValueError, match="differ only in case"):
        Calibration(cams)
