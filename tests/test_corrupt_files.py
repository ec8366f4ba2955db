"""Damaged or hostile files give the reader's own clear error, quickly and without large
allocations: map files, drive folders, configuration files, KITTI timestamps (cases a fuzzing
audit found leaking zlib / Overflow / Index / Recursion errors or hanging)."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mapping_helpers import save_sign_map
from simulation_support import write_small_drive
from uplam.config import ConfigError, load_config
from uplam.datasets.folder import DriveFormatError, FolderDataset
from uplam.datasets.kitti import parse_timestamps
from uplam.mapping import MapFormatError, PanopticMap
from uplam.mapping.map_file import HEADER_NAME


@pytest.fixture(scope="module")
def map_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_sign_map(tmp_path_factory.mktemp("map") / "map.npz")


def _rewrite(src: Path, dst: Path, header: dict | None = None, extra: dict | None = None) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == HEADER_NAME and header is not None:
                data = json.dumps(header).encode()
            zout.writestr(info.filename, data)
        for name, data in (extra or {}).items():
            zout.writestr(name, data)
    return dst


def test_corrupt_deflate_data_is_a_map_format_error(map_file, tmp_path):
    with zipfile.ZipFile(map_file) as zf:
        member = max(zf.infolist(), key=lambda i: i.compress_size)
    raw = bytearray(map_file.read_bytes())
    local = member.header_offset  # the local header's own name and extra lengths
    start = local + 30 + int.from_bytes(raw[local + 26 : local + 28], "little")
    start += int.from_bytes(raw[local + 28 : local + 30], "little")
    # a flip in the deflated data: an invalid stream (zlib.error) or other bytes, which the
    # member's CRC-32 catches
    for offset in range(start, start + member.compress_size, member.compress_size // 40):
        bad = raw.copy()
        bad[offset] ^= 0x24
        path = tmp_path / "bad.npz"
        path.write_bytes(bytes(bad))
        with pytest.raises(MapFormatError, match=r"bad\.npz: .*(Bad CRC-32|decompressing)"):
            PanopticMap.load(path)


def test_a_header_declaring_huge_arrays_is_refused_before_allocating(map_file, tmp_path):
    with zipfile.ZipFile(map_file) as zf:
        header = json.loads(zf.read(HEADER_NAME))
    cells = 10**12
    header["num_cells"] = cells
    for name, spec in header["arrays"].items():
        if name.startswith("cells/"):
            spec["shape"][0] = cells
    path = _rewrite(map_file, tmp_path / "huge.npz", header)
    with pytest.raises(MapFormatError, match="its shape needs"):
        PanopticMap.load(path)


def test_an_oversized_header_is_not_read(map_file, tmp_path):
    with zipfile.ZipFile(map_file) as zf:
        header = json.loads(zf.read(HEADER_NAME))
    header["padding"] = " " * (17 << 20)  # deflates to a few kB
    path = _rewrite(map_file, tmp_path / "padded.npz", header)
    with pytest.raises(MapFormatError, match="a map header is a few kB"):
        PanopticMap.load(path)


@pytest.mark.parametrize(
    ("field", "value", "needle"),
    [
        ("taxonomy", [{"name": "road", "color": [1, 2], "is_thing": False}], "color must be"),
        ("taxonomy", [{"name": None, "color": [1, 2, 3], "is_thing": False}], "name must be"),
        ("taxonomy", [{"name": "x", "color": [1, 2, 3], "is_thing": "yes"}], "is_thing must be"),
        ("tile_size_cells", 2**63, "tile_size_cells must be 1..1024"),
    ],
)
def test_malformed_header_fields_are_map_format_errors(map_file, tmp_path, field, value, needle):
    with zipfile.ZipFile(map_file) as zf:
        header = json.loads(zf.read(HEADER_NAME))
    header[field] = value
    with pytest.raises(MapFormatError, match=needle):
        PanopticMap.load(_rewrite(map_file, tmp_path / "m.npz", header))


def test_deeply_nested_header_json_is_a_map_format_error(map_file, tmp_path):
    path = tmp_path / "deep.npz"
    with zipfile.ZipFile(map_file) as zin, zipfile.ZipFile(path, "w") as zout:
        for info in zin.infolist():
            data = b"[" * 100_000 if info.filename == HEADER_NAME else zin.read(info.filename)
            zout.writestr(info.filename, data)
    with pytest.raises(MapFormatError, match="not valid JSON"):
        PanopticMap.load(path)


# --- drive folders ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def drive_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_small_drive(tmp_path_factory.mktemp("drive") / "town")


def _copy(drive_folder: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(drive_folder, tmp_path / "copy"))


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda m: m.update(num_frames=float("inf")), "num_frames: expected an integer"),
        (lambda m: m.update(version=True), "unsupported version"),
        (lambda m: m.update(cameras=5), "cameras 5 differ"),
        (lambda m: m["lidar"].update(dtype=["float32"]), "lidar dtype"),
        (lambda m: m["taxonomy"][0].update(color="red"), "color must be"),
    ],
)
def test_malformed_meta_fields_are_drive_format_errors(drive_folder, tmp_path, edit, needle):
    folder = _copy(drive_folder, tmp_path)
    meta = json.loads((folder / "meta.json").read_text())
    edit(meta)
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DriveFormatError, match=needle):
        FolderDataset(folder)


def test_landmark_table_and_ground_truth_values_are_checked(drive_folder, tmp_path):
    folder = _copy(drive_folder, tmp_path)
    table = folder / "ground_truth" / "landmarks.csv"
    good = table.read_text()
    lines = good.splitlines()
    header, first = lines[0].split(","), lines[1].split(",")
    first[header.index("class_id")] = "300"
    table.write_text("\n".join([lines[0], ",".join(first), *lines[2:]]) + "\n")
    with pytest.raises(DriveFormatError, match="invalid landmark table"):
        _ = FolderDataset(folder).gt_map
    table.write_text(good)
    gt_path = folder / "ground_truth" / "map.npz"
    with np.load(gt_path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["classes"] = arrays["classes"].copy()
    arrays["classes"][0, 0] = 7
    np.savez(gt_path, **arrays)
    with pytest.raises(DriveFormatError, match="class id 7, the drive's taxonomy has 4"):
        _ = FolderDataset(folder).gt_map


def test_unused_members_of_a_perception_file_are_not_read(drive_folder, tmp_path, monkeypatch):
    folder = _copy(drive_folder, tmp_path)
    path = next((folder / "perception").rglob("*.npz"))
    with (
        zipfile.ZipFile(path, "a", zipfile.ZIP_DEFLATED) as zf,
        zf.open("junk.npy", "w", force_zip64=True) as member,
    ):
        np.lib.format.write_array(member, np.zeros(50_000_000, np.uint8))
    ds = FolderDataset(folder)
    opened: list[str] = []
    original = zipfile.ZipFile.open

    def recording_open(self, name, *args, **kwargs):
        opened.append(getattr(name, "filename", name))
        return original(self, name, *args, **kwargs)

    monkeypatch.setattr(zipfile.ZipFile, "open", recording_open)
    assert ds.read_perception(0, ds.camera_names[0]) is not None
    assert opened and "junk.npy" not in opened


# --- configuration and KITTI text files -------------------------------------------------------


def test_an_alias_bomb_gives_a_short_message(tmp_path):
    rows = ["x0: &x0 [l, l, l, l, l, l, l, l, l, l]"]
    rows += [f"x{i + 1}: &x{i + 1} [" + ", ".join([f"*x{i}"] * 10) + "]" for i in range(8)]
    (tmp_path / "bomb.yaml").write_text("\n".join(rows) + "\n")
    with pytest.raises(ConfigError) as info:  # the full repr of the values: 5.8 GB
        load_config(tmp_path / "bomb.yaml")
    assert len(str(info.value)) < 5000


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("mapping: " + "[" * 100_000 + "]" * 100_000, "not a usable YAML file"),
        ("mapping:\n  tile_size_cells: " + "9" * 5000, "not a usable YAML file"),
        ("? [a, b]\n: 1\n", "a key must be a name"),
        ("0\n", "expected a mapping at the top level"),
        ("[]\n", "expected a mapping at the top level"),
    ],
)
def test_unusable_yaml_is_a_config_error(tmp_path, text, needle):
    (tmp_path / "c.yaml").write_text(text)
    with pytest.raises(ConfigError, match=needle):
        load_config(tmp_path / "c.yaml")


def test_kitti_timestamp_fractions_are_digits(tmp_path):
    path = tmp_path / "timestamps.txt"
    path.write_text("2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.1e5\n")
    with pytest.raises(ValueError, match="not a KITTI timestamp"):
        parse_timestamps(path)


def test_a_member_with_bytes_after_its_array_is_refused(map_file, tmp_path):
    path = tmp_path / "trailing.npz"
    with zipfile.ZipFile(map_file) as zin, zipfile.ZipFile(path, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == "cells/counts.npy":
                data += b"\x00" * 8  # one more uint32 pair than the header's shape
            zout.writestr(info.filename, data)
    with pytest.raises(MapFormatError, match="member cells/counts has bytes after its array"):
        PanopticMap.load(path)
