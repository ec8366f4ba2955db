"""Atomic writes, run folders and the dataloader registry."""

from __future__ import annotations

import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest

from uplam.data import Calibration, CameraCalibration, Frame, PerceptionImage
from uplam.data.registry import DataloaderRegistry
from uplam.io import atomic_write, atomic_write_text, create_run_dir


def test_failed_atomic_write_keeps_old_file(tmp_path):
    target = tmp_path / "a.txt"
    atomic_write_text(target, "old")
    with pytest.raises(RuntimeError), atomic_write(target) as fh:
        fh.write(b"partial")
        raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_atomic_write_uses_default_file_mode(tmp_path):
    import os

    target = tmp_path / "m.txt"
    atomic_write_text(target, "x")
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert os.stat(target).st_mode & 0o777 == os.stat(plain).st_mode & 0o777


def test_atomic_write_leaves_the_process_umask_alone(tmp_path, monkeypatch):
    # reading the umask means setting it: another thread's file created meanwhile got 0666
    import os

    def refuse(mask: int) -> int:
        raise AssertionError("os.umask called")

    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    monkeypatch.setattr(os, "umask", refuse)
    atomic_write_text(tmp_path / "new.txt", "x")
    assert os.stat(tmp_path / "new.txt").st_mode & 0o777 == os.stat(plain).st_mode & 0o777
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new.txt", "plain.txt"]


def test_atomic_write_follows_links_and_keeps_permissions(tmp_path):
    import os

    real = tmp_path / "real.txt"
    real.write_text("old")
    os.chmod(real, 0o600)
    link = tmp_path / "link.txt"
    link.symlink_to(real)
    atomic_write_text(link, "new")
    assert link.is_symlink() and real.read_text() == "new"
    assert os.stat(real).st_mode & 0o777 == 0o600


def test_a_failed_run_gives_its_folder_and_latest_back(tmp_path):
    from uplam.io import discard_run_dir

    first = create_run_dir(tmp_path, datetime(2026, 1, 2, 3, 4, 5))
    (first / "map.npz").write_text("x")
    failed = create_run_dir(tmp_path, datetime(2026, 1, 2, 3, 4, 9))
    assert (tmp_path / "latest").resolve() == failed.resolve()
    discard_run_dir(failed)
    assert not failed.exists() and (tmp_path / "latest").resolve() == first.resolve()
    discard_run_dir(first)  # not empty: kept
    assert first.exists()


def test_run_dir_and_latest_link(tmp_path):
    now = datetime(2026, 1, 2, 3, 4, 5)
    a = create_run_dir(tmp_path, now)
    b = create_run_dir(tmp_path, now)
    assert a.name == "2026-01-02_03-04-05" and b.name == "2026-01-02_03-04-05_1"
    assert (tmp_path / "latest").resolve() == b.resolve()


class TinyLoader:
    name = "tiny"

    def __init__(self, path: Path, frames: int = 2) -> None:
        self.path, self.frames = path, frames

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (path / "tiny.marker").exists()

    def __len__(self) -> int:
        return self.frames

    def __getitem__(self, index: int) -> Frame:
        if not 0 <= index < self.frames:
            raise IndexError(index)
        return Frame(index, 0.1 * index, np.zeros((0, 3), np.float32), Calibration())


def test_registry_guess_and_open(tmp_path):
    reg = DataloaderRegistry()
    reg.register("tiny", TinyLoader)
    reg.register("lazy", "tests_not_a_module:Nope")
    (tmp_path / "tiny.marker").touch()
    assert reg.guess(tmp_path) == "tiny"
    ds = reg.open(tmp_path, frames=3)
    assert len(ds) == 3 and ds[2].timestamp == pytest.approx(0.2)
    with pytest.raises(KeyError, match="available"):
        reg.get("nope")
    with pytest.raises(ImportError, match="lazy"):
        reg.get("lazy")
    with pytest.raises(ValueError, match="could not guess"):
        reg.guess(tmp_path / "..")
    with pytest.raises(FileNotFoundError):
        reg.guess(tmp_path / "missing")


def test_default_registry_lists_builtins():
    assert isinstance(DataloaderRegistry.default().names(), list)


def test_perception_spec_resolution():
    from uplam.perception.providers import (
        PrecomputedPerception,
        parse_perception_spec,
        resolve_perception,
    )

    assert parse_perception_spec("twinlitenet:/a/b.pth,espnetv2:C:/x") == {
        "twinlitenet": "/a/b.pth",
        "espnetv2": "C:/x",
    }
    assert isinstance(resolve_perception("precomputed"), PrecomputedPerception)
    with pytest.raises(ValueError, match="unknown combination"):
        resolve_perception("nope:1")
    with pytest.raises(ValueError, match="twice"):
        parse_perception_spec("a:1,a:2")
    seen = {}
    table = {"a+b": lambda args, device: seen.update(args=args, device=device) or "provider"}
    assert resolve_perception("b:2,a:1", "cuda", table) == "provider"
    assert seen == {"args": {"a": "1", "b": "2"}, "device": "cuda"}
    frame = Frame(0, 0.0, np.zeros((0, 3), np.float32), Calibration())
    with pytest.raises(ValueError, match="no precomputed perception"):
        PrecomputedPerception()(frame)
    cams = {
        name: CameraCalibration(name, np.diag([100.0, 100.0, 1.0]), 8, 4, np.eye(4))
        for name in ("left", "right")
    }
    per = PerceptionImage.from_evidence(np.ones((4, 8, 4), np.float32))
    frame = Frame(0, 0.0, np.zeros((0, 3), np.float32), Calibration(cams), perception={"left": per})
    with pytest.raises(ValueError, match="no precomputed perception of camera 'right'"):
        PrecomputedPerception()(frame)


def test_a_complete_run_folder_says_what_produced_it(tmp_path, monkeypatch):
    import json
    import sys

    from uplam import __version__, _core
    from uplam.io import RunFolder

    monkeypatch.setattr(sys, "argv", ["/usr/bin/uplam", "map", "drive", "--out", "x"])
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    folder = RunFolder.open(tmp_path / "out", tmp_path / "results")
    folder.begin_writing("summary.json")
    assert not (folder.path / "run.json").exists()
    folder.complete()
    record = json.loads((folder.path / "run.json").read_text())
    assert record["command"] == ["uplam", "map", "drive", "--out", "x"]
    assert record["uplam_version"] == __version__ and record["core_version"] == _core.__version__
    assert record["threads"]["OMP_NUM_THREADS"] == "3"
    started = datetime.fromisoformat(record["started_utc"])
    finished = datetime.fromisoformat(record["finished_utc"])
    assert started.utcoffset() is not None and started <= finished
    assert record["elapsed_s"] >= 0
    # a rerun into the folder removes the earlier run's record before its first file, so a
    # run stopped part way leaves none
    again = RunFolder.open(tmp_path / "out", tmp_path / "results")
    again.begin_writing("summary.json")
    assert not (folder.path / "run.json").exists()
    # a new results/<timestamp>/ run gets one too, and becomes latest only then; its start is
    # the command's (given), not when the folder was opened
    from uplam.io.results import RunStart

    began = RunStart(datetime(2026, 1, 2, 3, 4, 5, tzinfo=timezone.utc), time.monotonic() - 60)
    run = RunFolder.open(None, tmp_path / "results", began)
    run.complete()
    late = json.loads((tmp_path / "results" / "latest" / "run.json").read_text())
    assert late["started_utc"] == "2026-01-02T03:04:05+00:00" and late["elapsed_s"] >= 60
