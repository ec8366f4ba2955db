"""What the commands do when the file system says no: a full disk while writing, a folder that
cannot be written in, a file that cannot be read, ``latest`` as a text file, ``~`` in paths.
One ``error:`` line, never a traceback; a failed run leaves no run folder of its own and no
temporary file, and a file it was replacing stays whole."""

from __future__ import annotations

import errno
import hashlib
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from simulation_support import small_config
from uplam.cli import app
from uplam.datasets.folder import DriveFormatError, FolderDataset, write_drive
from uplam.io import npz
from uplam.io.results import RunFolder, follow_latest
from uplam.mapping.map_file import MapFormatError, read_header
from uplam.simulation import SyntheticDrive


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("io_failures") / "drive"
    write_drive(SyntheticDrive(small_config(seed=2, frames=3)), path)
    return path


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _disk_full_on(monkeypatch: pytest.MonkeyPatch, suffix: str) -> None:
    """Writes of files ending in ``suffix`` fail as on a full disk (in their temporary file)."""
    import uplam.io.atomic as atomic

    real = atomic.atomic_write

    def full(path, *args, **kwargs):  # type: ignore[no-untyped-def]
        if str(path).endswith(suffix):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(atomic, "atomic_write", full)
    import uplam.mapping.map_file as map_file

    monkeypatch.setattr(map_file, "atomic_write", full)


def test_a_full_disk_ends_map_with_one_line_and_keeps_the_old_map(
    drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runner = CliRunner()
    out = tmp_path / "out"
    assert (
        runner.invoke(app, ["map", str(drive), "--out", str(out), "--no-progress"]).exit_code == 0
    )
    before = _digest(out / "map.npz")
    monkeypatch.chdir(tmp_path)
    _disk_full_on(monkeypatch, "map.npz")
    again = runner.invoke(app, ["map", str(drive), "--out", str(out), "--no-progress"])
    assert again.exit_code == 1, again.output
    assert "error: No space left on device" in again.output and "Traceback" not in again.output
    assert _digest(out / "map.npz") == before  # the old map, whole
    assert not (out / "summary.json").exists()  # it described files this run was replacing
    fresh = runner.invoke(app, ["map", str(drive), "--no-progress"])
    assert fresh.exit_code == 1 and "removed the unfinished" in fresh.output, fresh.output
    assert not (tmp_path / "results").exists() or not any((tmp_path / "results").iterdir())
    assert not [p for p in tmp_path.rglob("*.tmp")]


def test_a_folder_that_cannot_be_written_in_is_refused_before_the_work(
    drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import uplam.io.results as results

    locked = tmp_path / "locked"
    locked.mkdir()
    # root writes anywhere, so the test asks os.access as a user without permission would
    real = os.access
    monkeypatch.setattr(
        results.os,
        "access",
        lambda p, mode, **kw: (
            False if Path(p) == locked and mode & os.W_OK else real(p, mode, **kw)
        ),
    )
    runner = CliRunner()
    for args in (
        ["map", str(drive), "--out", str(locked)],
        ["demo", "--quick", "--out", str(locked)],
        ["simulate", "--frames", "2", "--out", str(locked)],
    ):
        result = runner.invoke(app, [*args, "--no-progress"])
        assert result.exit_code == 2, (args, result.output)
        assert "no permission to write in this folder" in result.output, result.output
    assert list(locked.iterdir()) == []
    broken = tmp_path / "broken"
    broken.symlink_to(tmp_path / "nowhere")
    result = runner.invoke(app, ["map", str(drive), "--out", str(broken)])
    assert result.exit_code == 2 and "a broken symbolic link" in result.output, result.output


def test_unreadable_files_are_named_with_the_reason(
    drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ds = FolderDataset(drive)
    target = drive / "lidar" / "000001.bin"
    real_open = open

    def denied(path, *a, **k):  # type: ignore[no-untyped-def]
        if Path(path) == target:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
        return real_open(path, *a, **k)

    with monkeypatch.context() as m:
        # uplam.io.files opens through builtins.open (with an O_NONBLOCK opener)
        m.setattr("builtins.open", denied)
        with pytest.raises(DriveFormatError, match=r"000001\.bin: cannot be read \(Permission"):
            ds.read_points(1)
        result = CliRunner().invoke(app, ["map", str(drive), "--out", str(tmp_path / "m")])
        assert result.exit_code == 1 and "frame 1" in result.output, result.output
        assert "cannot be read (Permission denied)" in result.output
        assert not (tmp_path / "m").exists()
    # a path that opens as no file at all: the reason, not "not a ZIP file"
    folder = tmp_path / "x.npz"
    folder.mkdir()
    with pytest.raises(npz.NpzError, match="cannot be read"):
        npz.check_readable(folder, npz.NpzError)
    with pytest.raises(MapFormatError, match="cannot be read"):
        npz.check_readable(folder, MapFormatError)
    # read_header of a real map that cannot be opened
    m = tmp_path / "map.npz"
    m.write_bytes(b"PK")
    real_open = open

    def no_open(path, *a, **k):  # type: ignore[no-untyped-def]
        if Path(path) == m:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
        return real_open(path, *a, **k)

    monkeypatch.setattr("builtins.open", no_open)
    with pytest.raises(MapFormatError, match=r"cannot be read \(Permission denied\)"):
        read_header(m)


def test_latest_as_a_text_file_is_followed(
    drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Where links cannot be made, ``latest`` is a text file naming the run: ``--map
    results/latest`` still finds the map."""

    def no_links(self: Path, *args: object, **kwargs: object) -> None:
        raise OSError(errno.EPERM, "symbolic links are not supported here")

    monkeypatch.setattr(Path, "symlink_to", no_links)
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    assert runner.invoke(app, ["map", str(drive), "--no-progress"]).exit_code == 0
    latest = tmp_path / "results" / "latest"
    assert latest.is_file() and not latest.is_symlink()
    run = follow_latest(latest)
    assert run.is_dir() and (run / "map.npz").is_file()
    result = runner.invoke(
        app,
        [
            *("localize", str(drive), "--map", "results/latest", "--particles", "20"),
            *("--seeds", "1", "--out", str(tmp_path / "loc"), "--no-progress"),
        ],
    )
    assert result.exit_code == 0, result.output
    # a text file elsewhere, or one that names no run folder, is taken as it is
    assert follow_latest(tmp_path / "loc" / "metrics.json") == tmp_path / "loc" / "metrics.json"
    latest.write_text("../../etc\n")
    assert follow_latest(latest) == latest


def test_a_tilde_in_out_is_the_home_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    folder = RunFolder.open("~/runs/a", "results")
    assert folder.path == tmp_path / "home" / "runs" / "a" and folder.path.is_dir()
    assert not (tmp_path / "~").exists()
    folder.abandon()
    assert not (tmp_path / "home").exists()  # what it created, up to the first existing parent


def test_a_tilde_in_drive_paths_of_several_drives(
    drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil

    home = tmp_path / "home"
    home.mkdir()
    shutil.copytree(drive, home / "d1")
    # another recording: a copy of the same drive would be refused as that drive twice
    write_drive(SyntheticDrive(small_config(seed=3, frames=3)), home / "d2")
    monkeypatch.setenv("HOME", str(home))
    result = CliRunner().invoke(
        app, ["map", "~/d1", "~/d2", "--out", "~/both", "--no-progress"], catch_exceptions=False
    )
    assert result.exit_code == 0, result.output
    assert (home / "both" / "summary.json").is_file()
