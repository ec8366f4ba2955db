"""Ctrl-C and SIGTERM in the middle of a command: one message, exit status 130 / 143, no
unfinished run folder and no temporary files left, ``results/latest`` on the last complete run,
and a folder that is written again never holds a summary of files it no longer has."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from simulation_support import small_config
from uplam.cli import app
from uplam.datasets.folder import FolderDataset, check_drive_folder, write_drive
from uplam.io.results import RunFolder
from uplam.mapping import MapBuilder, PanopticMap
from uplam.simulation import SyntheticDrive


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("interrupts") / "drive"
    write_drive(SyntheticDrive(small_config(seed=1, frames=4)), path)
    return path


def _interrupt_at_frame(monkeypatch: pytest.MonkeyPatch, index: int) -> None:
    integrate = MapBuilder.integrate

    def integrate_until(self, frame, *args, **kwargs):  # type: ignore[no-untyped-def]
        if frame.index == index:
            raise KeyboardInterrupt
        return integrate(self, frame, *args, **kwargs)

    monkeypatch.setattr(MapBuilder, "integrate", integrate_until)


def _leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.endswith(".tmp") or ".partial" in p.name]


def test_run_folder_links_latest_only_when_complete(tmp_path: Path) -> None:
    first = RunFolder.open(None, tmp_path / "results")
    assert not (tmp_path / "results" / "latest").exists()
    first.complete()
    assert (tmp_path / "results" / "latest").resolve() == first.path.resolve()
    second = RunFolder.open(None, tmp_path / "results")
    (second.path / "map.npz").write_text("half")
    assert second.abandon().startswith("removed the unfinished")
    assert not second.path.exists()
    assert (tmp_path / "results" / "latest").resolve() == first.path.resolve()
    # a folder that existed keeps its files; begin_writing removes the markers only
    mine = tmp_path / "mine"
    mine.mkdir()
    for name in ("summary.json", "metrics.json", "notes.txt"):
        (mine / name).write_text("{}")
    kept = RunFolder.open(mine, tmp_path / "results")
    kept.begin_writing("summary.json", "metrics.json")
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    assert "keeps the files" in kept.abandon() and (mine / "notes.txt").is_file()
    # --out with parents this run created: all of them go
    nested = RunFolder.open(tmp_path / "a" / "b" / "c", tmp_path / "results")
    nested.abandon()
    assert not (tmp_path / "a").exists()


def test_interrupted_map_leaves_no_run_and_latest_on_the_complete_one(
    drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    done = runner.invoke(app, ["map", str(drive), "--no-progress"])
    assert done.exit_code == 0, done.output
    complete = (tmp_path / "results" / "latest").resolve()
    assert (complete / "summary.json").is_file()
    _interrupt_at_frame(monkeypatch, 2)
    result = runner.invoke(app, ["map", str(drive), "--no-progress"])
    assert result.exit_code == 130, result.output
    assert "error: interrupted; removed the unfinished" in result.output
    assert "Traceback" not in result.output
    runs = [p for p in (tmp_path / "results").iterdir() if not p.is_symlink()]
    assert runs == [complete]
    assert (tmp_path / "results" / "latest").resolve() == complete


def test_map_interrupted_while_rewriting_a_folder_leaves_no_stale_summary(
    drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    runner = CliRunner()
    first = runner.invoke(app, ["map", str(drive), "--out", str(out), "--no-progress"])
    assert first.exit_code == 0, first.output
    assert (out / "summary.json").is_file()
    from uplam.cli import map_cmd

    def stop(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    # after map.npz and the images, before the tables and the summary
    monkeypatch.setattr(map_cmd, "_write_tables", stop)
    result = runner.invoke(
        app, ["map", str(drive), "--out", str(out), "--stop", "2", "--no-progress"]
    )
    assert result.exit_code == 130, result.output
    assert f"{out} keeps the files written so far" in result.output
    assert not (out / "summary.json").exists() and not (out / "metrics.json").exists()
    assert PanopticMap.load(out / "map.npz").num_cells > 0  # each file whole: old or new
    assert _leftovers(out) == []


def test_sigterm_cleans_up_like_ctrl_c(drive: Path, tmp_path: Path) -> None:
    """A real SIGTERM, sent by the process to itself while it writes map.npz: the handler of
    ``uplam.cli.main`` turns it into an interrupt, so the temporary file goes and exit is 143."""
    script = f"""
import os, signal, sys
import uplam.io.atomic as atomic
from uplam._console import main

replace = os.replace
def replace_then_term(src, dst):
    if str(dst).endswith("map.npz"):
        os.kill(os.getpid(), signal.SIGTERM)
    replace(src, dst)
atomic.os.replace = replace_then_term
sys.argv = ["uplam", "map", {str(drive)!r}, "--no-progress"]
main()
"""
    proc = subprocess.run(
        [sys.executable, "-c", script],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr
    assert "error: interrupted; removed the unfinished" in proc.stderr
    assert "Traceback" not in proc.stderr
    results = tmp_path / "results"
    assert not results.exists() or [p.name for p in results.iterdir()] == []
    assert _leftovers(tmp_path) == []


def test_interrupted_demo_writes_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import uplam.demo

    def stop(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    monkeypatch.setattr(uplam.demo, "run_demo", stop)
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["demo", "--quick", "--no-progress"])
    assert result.exit_code == 130, result.output
    assert result.output.strip().endswith("error: interrupted")
    assert not (tmp_path / "results").exists()


def test_unfinished_drive_is_named_and_overwritable(drive: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    write_drive(FolderDataset(drive), copy)
    (copy / "meta.json").unlink()  # what an interrupted write leaves: meta.json comes last
    (copy / ".poses.txt.0123abcd.tmp").write_text("half")
    with pytest.raises(FileExistsError, match="an unfinished uplam drive"):
        check_drive_folder(copy)
    assert check_drive_folder(copy, overwrite=True)
    result = CliRunner().invoke(app, ["map", str(copy), "--out", str(tmp_path / "m")])
    assert result.exit_code == 2
    assert "an unfinished drive" in result.output
    write_drive(FolderDataset(drive), copy, overwrite=True)
    assert len(FolderDataset(copy)) == len(FolderDataset(drive))
    assert not list(copy.glob(".*.tmp"))
    assert json.loads((copy / "meta.json").read_text())["num_frames"] == 4


def test_localize_interrupted_while_writing(
    drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runner = CliRunner()
    mapped = runner.invoke(
        app, ["map", str(drive), "--out", str(tmp_path / "map"), "--no-progress"]
    )
    assert mapped.exit_code == 0, mapped.output
    args = ["localize", str(drive), "--map", str(tmp_path / "map"), "--particles", "20"]
    args += ["--seeds", "1", "--no-progress"]
    out = tmp_path / "loc"
    done = runner.invoke(app, [*args, "--out", str(out)])
    assert done.exit_code == 0, done.output
    assert (out / "metrics.json").is_file()
    import uplam.localization.plots as plots

    def stop(*a, **k):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    monkeypatch.setattr(plots, "plot_trajectories_on_map", stop)
    again = runner.invoke(app, [*args, "--out", str(out)])
    assert again.exit_code == 130, again.output
    assert not (out / "metrics.json").exists() and (out / "trajectory_seed0.tum").is_file()
    # into a new timestamped folder: nothing stays, latest unchanged
    monkeypatch.chdir(tmp_path)
    fresh = runner.invoke(app, args)
    assert fresh.exit_code == 130, fresh.output
    assert not (tmp_path / "results").exists() or not any((tmp_path / "results").iterdir())


_SLOW_COMMAND_IMPORT = """
import sys, time

class SlowCommands:
    # stands in for the 0.2 s of imports behind the console script: the commands' module
    def find_spec(self, name, path=None, target=None):
        if name == "uplam.cli.app":
            print("importing", flush=True)
            time.sleep(60)
        return None

sys.meta_path.insert(0, SlowCommands())
from uplam._console import main
sys.argv = ["uplam", "--version"]
main()
"""


def test_ctrl_c_while_the_commands_import_prints_one_line() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_COMMAND_IMPORT],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    assert proc.stdout.readline() == "importing\n"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130
    assert err == "error: interrupted\n"
