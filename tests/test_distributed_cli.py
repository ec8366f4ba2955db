"""``uplam map DATASET... [--scheduler local --workers N] [--store PATH]`` end to end."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from distributed_helpers import FleetDriveLoader, assert_same_map, make_drive, reference_map
from uplam.cli import app
from uplam.config import UplamConfig
from uplam.data import registry
from uplam.mapping import PanopticMap

OPTS_B = {"frames": 10, "seed": 1, "x0": 4.0, "y0": 0.4, "t0": 100.0}


class DriveB(FleetDriveLoader):
    """The second test drive under its own name (the CLI passes no loader options)."""

    name = "fleet-drive-b"

    def __init__(self, path, **options):
        super().__init__(path, **{**OPTS_B, **options})

    @classmethod
    def detect(cls, path):
        return (path / "drive-b.marker").exists()


class BrokenDrive(FleetDriveLoader):
    """A drive whose frame 9 cannot be read (a truncated file), under its own name."""

    name = "fleet-drive-broken"

    def __init__(self, path, **options):
        super().__init__(path, **{"frames": 12, "broken_at": 9, **options})

    @classmethod
    def detect(cls, path):
        return (path / "broken.marker").exists()


@pytest.fixture
def drives(tmp_path, monkeypatch):
    monkeypatch.setitem(
        registry.BUILTIN_DATALOADERS, "fleet-drive", "distributed_helpers:FleetDriveLoader"
    )
    monkeypatch.setitem(
        registry.BUILTIN_DATALOADERS, "fleet-drive-b", "test_distributed_cli:DriveB"
    )
    monkeypatch.setitem(
        registry.BUILTIN_DATALOADERS, "fleet-drive-broken", "test_distributed_cli:BrokenDrive"
    )
    a = make_drive(tmp_path, "a")
    b = tmp_path / "b"
    b.mkdir()
    (b / "drive-b.marker").touch()
    return a, b


def _reference(drives, cfg):
    a, b = drives
    return reference_map([FleetDriveLoader(a, frames=24), DriveB(b)], cfg)


def test_two_drives_in_process(drives, tmp_path):
    out = tmp_path / "run"
    args = ["map", *map(str, drives), "--out", str(out), "--set", "distributed.chunk_frames=6"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    names = {p.name for p in out.iterdir()}
    assert {"map.npz", "panoptic.png", "landmarks.csv", "frames.csv", "summary.json"} <= names
    assert "map.zarr" not in names  # no scheduler, no --store: nothing needs zarr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scheduler"] == "in-process" and summary["partitions"] == 4 + 2
    assert summary["frames"] == 34
    cfg = UplamConfig()
    assert_same_map(_reference(drives, cfg), PanopticMap.load(out / "map.npz"))
    with (out / "frames.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["drive"]) for r in rows] == [0] * 24 + [1] * 10
    # the drive's path as given, as the last column (the columns before it unchanged)
    assert list(rows[0])[:3] == ["drive", "index", "timestamp"]
    assert list(rows[0])[-1] == "drive_path"
    assert [r["drive_path"] for r in rows] == [str(drives[0])] * 24 + [str(drives[1])] * 10


@pytest.mark.slow
def test_local_scheduler_two_workers(drives, tmp_path):
    pytest.importorskip("distributed")
    pytest.importorskip("zarr")
    from uplam.distributed import TileStore

    out = tmp_path / "run"
    args = [
        "map",
        *map(str, drives),
        "--out",
        str(out),
        "--scheduler",
        "local",
        "--workers",
        "2",
        "--set",
        "distributed.chunk_frames=8",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["workers"] == 2 and summary["files"]["store"] == "map.zarr"
    assert summary["store_bytes_per_cell"] > 0
    ref = _reference(drives, UplamConfig())
    assert_same_map(ref, TileStore(out / "map.zarr").load())
    assert_same_map(ref, PanopticMap.load(out / "map.npz"))


def test_store_without_scheduler(drives, tmp_path):
    pytest.importorskip("zarr")
    from uplam.distributed import TileStore

    a, _ = drives
    out = tmp_path / "run"
    store = tmp_path / "elsewhere.zarr"
    result = CliRunner().invoke(app, ["map", str(a), "--out", str(out), "--store", str(store)])
    assert result.exit_code == 0, result.output
    ref = reference_map([FleetDriveLoader(a, frames=24)], UplamConfig())
    assert_same_map(ref, TileStore(store).load(), same_ids=True)
    # a store outside the run folder is recorded by its absolute path
    summary = json.loads((out / "summary.json").read_text())
    assert summary["files"]["store"] == str(store.resolve())
    # the store path exists now: a second run refuses to overwrite it
    again = CliRunner().invoke(app, ["map", str(a), "--out", str(out), "--store", str(store)])
    assert again.exit_code == 2 and "already exists" in again.output


def test_single_drive_path_is_unchanged(drives, tmp_path):
    a, _ = drives
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["map", str(a), "--out", str(out)])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert "scheduler" not in summary and summary["frames"] == 24
    ref = reference_map([FleetDriveLoader(a, frames=24)], UplamConfig())
    assert PanopticMap.load(out / "map.npz").raw_cells().equals(ref.raw_cells())


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--workers", "2"], "--workers needs --scheduler"),
        (["--scheduler", "nowhere"], "scheduler"),
        (["--poses", "file:/x.txt"], "one drive's poses"),
        (["--poses", "kiss-icp"], "would not share a world frame"),
        (["--perception", "nope:1"], "unknown combination"),
        (["--dataloader", "nope"], "unknown dataloader"),
    ],
)
def test_errors(drives, tmp_path, extra, match):
    if "--scheduler" in extra:
        pytest.importorskip("distributed")
        pytest.importorskip("zarr")  # a run on a scheduler writes a tile store
    args = ["map", *map(str, drives), "--out", str(tmp_path / "o"), *extra]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    assert match in result.output


def test_missing_poses_fail_clearly(tmp_path, monkeypatch):
    monkeypatch.setitem(
        registry.BUILTIN_DATALOADERS, "tiny-drive", "mapping_helpers:TinyDriveLoader"
    )
    from mapping_helpers import TinyDriveLoader

    path, other = tmp_path / "tiny", tmp_path / "tiny2"
    for folder in (path, other):
        folder.mkdir()
        (folder / "tiny-drive.marker").touch()
    assert TinyDriveLoader(path).gt_poses is not None
    # TinyDrive frames carry no pose; with gt_poses taken away there is none at all
    monkeypatch.setattr(TinyDriveLoader, "__init__", _no_gt_poses_init(TinyDriveLoader.__init__))
    result = CliRunner().invoke(app, ["map", str(path), str(other), "--out", str(tmp_path / "o")])
    # found by the build's tasks, as the single-drive path finds it in its frame loop: exit 1
    assert result.exit_code == 1
    assert "no pose_world_vehicle" in result.output
    twice = CliRunner().invoke(app, ["map", str(path), str(path), "--out", str(tmp_path / "o")])
    assert twice.exit_code == 2 and "would be counted twice" in twice.output
    np.testing.assert_equal(TinyDriveLoader(path).gt_poses, None)


def _no_gt_poses_init(init):
    def patched(self, path, frames=4):
        init(self, path, frames)
        self.gt_poses = None

    return patched


def test_build_scratch_is_per_build_and_a_drive_may_be_cut_into_ranges(drives, tmp_path):
    pytest.importorskip("zarr")
    from uplam.distributed import DriveSpec, TileStore, build_map

    a, _ = drives
    store = tmp_path / "s.zarr"
    mine = tmp_path / "s.zarr.partials"  # a user's folder of the old scratch name
    mine.mkdir()
    (mine / "keep.txt").write_text("mine")
    halves = [DriveSpec(str(a), start=0, stop=10), DriveSpec(str(a), start=10)]
    build_map(halves, UplamConfig(), store=store)
    assert (mine / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir() if "partials" in p.name) == [mine.name]
    ref = reference_map([FleetDriveLoader(a, frames=24)], UplamConfig()).raw_cells()
    got = TileStore(store).load().raw_cells()
    # two ranges are two drives to the landmark fold (no track continues across them), so
    # landmark ids may differ from the whole drive's; every sum and count is the same
    for name in ("ix", "iy", "counts", "evidence", "log_odds", "latest_alpha"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name))
    with pytest.raises(ValueError, match="overlap"):
        build_map([DriveSpec(str(a), stop=12), DriveSpec(str(a), start=11)], UplamConfig())


def test_a_drive_with_other_classes_is_refused(drives, tmp_path, monkeypatch):
    from uplam.classes import ClassTaxonomy
    from uplam.config import UplamConfig as Config

    a, b = drives
    names = list(Config().taxonomy().names)
    swapped = Config().taxonomy().to_records()
    swapped[0]["name"], swapped[1]["name"] = names[1], names[0]
    monkeypatch.setattr(
        FleetDriveLoader, "taxonomy", ClassTaxonomy.from_records(swapped), raising=False
    )
    for args in ([str(a)], [str(a), str(b)]):
        result = CliRunner().invoke(app, ["map", *args, "--out", str(tmp_path / "o")])
        assert result.exit_code == 2, result.output
        assert f"its classes ({names[1]}, {names[0]}" in result.output


def test_the_run_folders_own_store_is_replaced_on_a_rerun(drives, tmp_path):
    pytest.importorskip("distributed")
    pytest.importorskip("zarr")
    a, b = drives
    args = ["map", str(a), str(b), "--out", str(tmp_path / "o"), "--scheduler", "local"]
    args += ["--workers", "1", "--no-progress"]
    first = CliRunner().invoke(app, args)
    second = CliRunner().invoke(app, args)
    assert first.exit_code == 0 and second.exit_code == 0, second.output
    from uplam.distributed import TileStore

    assert TileStore(tmp_path / "o" / "map.zarr").num_cells > 0
    # the new store was built beside the old one and renamed into place: nothing else is left
    hidden = [p.name for p in (tmp_path / "o").iterdir() if p.name.startswith(".")]
    assert hidden == [] and not list((tmp_path / "o").glob("*partials*"))


def test_an_in_process_rerun_removes_the_folders_old_store(drives, tmp_path):
    pytest.importorskip("zarr")
    a, b = drives
    out = tmp_path / "o"
    with_store = CliRunner().invoke(
        app, ["map", str(a), "--out", str(out), "--store", str(out / "map.zarr"), "--no-progress"]
    )
    assert with_store.exit_code == 0 and (out / "map.zarr").is_dir(), with_store.output
    (out / "notes").mkdir()
    rerun = CliRunner().invoke(app, ["map", str(a), str(b), "--out", str(out), "--no-progress"])
    assert rerun.exit_code == 0, rerun.output
    assert not (out / "map.zarr").exists()  # it described the earlier map
    assert (out / "notes").is_dir()


def test_an_error_that_ends_in_a_quote_keeps_it(drives, tmp_path, monkeypatch):
    # the messages were stripped of quotes at both ends (meant for a KeyError's)
    import uplam.distributed.build as build_module

    def refuse(*args, **kwargs):
        raise ImportError("the tile store needs zarr (>= 3.1.3): pip install 'uplam[dask]'")

    monkeypatch.setattr(build_module, "build_map", refuse)
    a, b = drives
    result = CliRunner().invoke(app, ["map", str(a), str(b), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert result.output.strip().endswith("pip install 'uplam[dask]'"), result.output


# interrupted and failed builds ------------------------------------------------------------


def _in_process_scheduler(monkeypatch):
    """``--scheduler local`` without a cluster: the build's tasks run in this process (so a
    patched function of the build is the one they call), the CLI takes its scheduler path."""
    from contextlib import nullcontext

    import uplam.distributed.build as build_module
    from uplam.distributed.executor import LocalExecutor

    monkeypatch.setattr(
        build_module, "connect", lambda *args, **kwargs: nullcontext(LocalExecutor())
    )


def _raise(exc):
    def fail(*args, **kwargs):
        raise exc

    return fail


def _leftovers(folder):
    """Temporary folders of a build (the new store, the old one set aside, the scratch)."""
    return sorted(
        p.name for p in folder.iterdir() if p.name.startswith(".") or "partials" in p.name
    )


@pytest.mark.parametrize("step", ["merge_and_write", "finalize_store"])
@pytest.mark.parametrize("exc", [KeyboardInterrupt(), OSError("No space left on device")])
def test_a_rerun_that_does_not_finish_keeps_the_run_folders_store(
    drives, tmp_path, monkeypatch, step, exc
):
    pytest.importorskip("zarr")
    import uplam.distributed.store as store_module
    from uplam.distributed import TileStore

    _in_process_scheduler(monkeypatch)
    a, b = drives
    out = tmp_path / "o"
    opts = ["--out", str(out), "--scheduler", "local", "--no-progress"]
    first = CliRunner().invoke(app, ["map", str(a), *opts])
    assert first.exit_code == 0, first.output
    old_cells = TileStore(out / "map.zarr").load().raw_cells()
    old_summary = (out / "summary.json").read_text()
    with monkeypatch.context() as m:
        m.setattr(store_module, step, _raise(exc))
        broken = CliRunner().invoke(app, ["map", str(a), str(b), *opts])
    assert broken.exit_code != 0
    if isinstance(exc, OSError):
        assert broken.exit_code == 1 and "No space left" in broken.output  # part-way
    # the earlier store is untouched and still the one the run folder's files describe
    assert TileStore(out / "map.zarr").load().raw_cells().equals(old_cells)
    assert (out / "summary.json").read_text() == old_summary
    assert _leftovers(out) == []
    # a rerun that finishes replaces it and leaves nothing behind
    again = CliRunner().invoke(app, ["map", str(a), str(b), *opts])
    assert again.exit_code == 0, again.output
    assert _leftovers(out) == []
    ref = _reference(drives, UplamConfig())
    assert_same_map(ref, TileStore(out / "map.zarr").load())
    summary = json.loads((out / "summary.json").read_text())
    assert summary["files"]["store"] == "map.zarr" and summary["observed_cells"] == ref.num_cells
    assert summary["store_bytes"] > 0


def test_the_run_folders_map_zarr_is_replaced_only_if_it_is_a_tile_store(
    drives, tmp_path, monkeypatch
):
    pytest.importorskip("zarr")
    _in_process_scheduler(monkeypatch)
    a, _ = drives
    out = tmp_path / "o"
    (out / "map.zarr").mkdir(parents=True)
    (out / "map.zarr" / "mine.txt").write_text("mine")
    result = CliRunner().invoke(app, ["map", str(a), "--out", str(out), "--scheduler", "local"])
    assert result.exit_code == 2 and "not a uplam tile store" in result.output
    assert (out / "map.zarr" / "mine.txt").read_text() == "mine"
    assert _leftovers(out) == []


def test_an_interrupted_store_build_removes_the_store_it_created(drives, tmp_path, monkeypatch):
    pytest.importorskip("zarr")
    import uplam.distributed.store as store_module

    a, _ = drives
    store = tmp_path / "x.zarr"
    args = ["map", str(a), "--out", str(tmp_path / "o"), "--store", str(store), "--no-progress"]
    with monkeypatch.context() as m:
        m.setattr(store_module, "finalize_store", _raise(KeyboardInterrupt()))
        result = CliRunner().invoke(app, args)
    assert result.exit_code != 0
    assert not store.exists() and _leftovers(tmp_path) == []
    # then the same command runs (nothing is in its way)
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0, again.output
    assert _leftovers(tmp_path) == []


def test_an_unfinished_store_is_named_as_such_and_kept(drives, tmp_path):
    pytest.importorskip("zarr")
    from uplam.distributed.partial import GridSpec
    from uplam.distributed.store import create_store

    a, _ = drives
    cfg = UplamConfig()
    store = tmp_path / "x.zarr"  # as a build killed outright (SIGKILL) leaves it
    create_store(store, GridSpec.from_config(cfg), cfg.taxonomy(), None)
    args = ["map", str(a), "--out", str(tmp_path / "o"), "--store", str(store)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    assert f"--store: {store} is an unfinished tile store (an interrupted build?)" in result.output
    assert (store / "zarr.json").is_file()  # a user's path is never deleted


def test_build_map_keeps_an_overwritten_store_it_did_not_finish(drives, tmp_path, monkeypatch):
    """Only a store at a path that did not exist is removed on failure: an existing path given
    with overwrite=True stays (incomplete, refused on open)."""
    pytest.importorskip("zarr")
    import uplam.distributed.store as store_module
    from uplam.distributed import TileStoreError, build_map
    from uplam.distributed.store import TileStore

    a, _ = drives
    store = tmp_path / "x.zarr"
    build_map([str(a)], UplamConfig(), store=store)
    monkeypatch.setattr(store_module, "finalize_store", _raise(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        build_map([str(a)], UplamConfig(), store=store, overwrite=True)
    with pytest.raises(TileStoreError, match="incomplete"):
        TileStore(store)
    assert _leftovers(tmp_path) == []
    with pytest.raises(KeyboardInterrupt):
        build_map([str(a)], UplamConfig(), store=tmp_path / "new.zarr")
    assert not (tmp_path / "new.zarr").exists() and _leftovers(tmp_path) == []


def test_an_interrupt_on_a_local_cluster_keeps_the_run_folders_store(drives, tmp_path, monkeypatch):
    """As above with the workers in their own processes: the client is interrupted after they
    wrote every block; the cluster closes, the new store is removed, the old one stays."""
    pytest.importorskip("distributed")
    pytest.importorskip("zarr")
    import uplam.distributed.store as store_module
    from uplam.distributed import TileStore

    a, b = drives
    out = tmp_path / "o"
    opts = ["--out", str(out), "--scheduler", "local", "--workers", "1", "--no-progress"]
    first = CliRunner().invoke(app, ["map", str(a), *opts])
    assert first.exit_code == 0, first.output
    old_cells = TileStore(out / "map.zarr").load().raw_cells()
    monkeypatch.setattr(store_module, "finalize_store", _raise(KeyboardInterrupt()))
    broken = CliRunner().invoke(app, ["map", str(a), str(b), *opts])
    assert broken.exit_code != 0
    assert TileStore(out / "map.zarr").load().raw_cells().equals(old_cells)
    assert _leftovers(out) == []


def test_a_rerun_leaves_no_summary_of_another_map(drives, tmp_path):
    """A single-drive run's metrics.json (the partitioned build does not score) and the old
    summary go before the rerun writes: the folder then describes the new map only."""
    a, b = drives
    out = tmp_path / "o"
    single = CliRunner().invoke(app, ["map", str(a), "--out", str(out), "--no-progress"])
    assert single.exit_code == 0, single.output
    (out / "metrics.json").write_text('{"mapping": "of the single drive"}\n')
    rerun = CliRunner().invoke(app, ["map", str(a), str(b), "--out", str(out), "--no-progress"])
    assert rerun.exit_code == 0, rerun.output
    assert not (out / "metrics.json").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["datasets"] == [str(a), str(b)]


def test_a_rerun_removes_what_a_killed_build_left_on_this_machine(drives, tmp_path, monkeypatch):
    """A build killed by SIGKILL (or the out-of-memory killer) cannot clean up its new store and
    scratch; the next build into the folder removes them when their process is gone, and only
    then (another machine's build, or one still running, keeps its folders)."""
    pytest.importorskip("zarr")
    import subprocess
    import sys

    from uplam.distributed import cli as fleet_cli

    _in_process_scheduler(monkeypatch)
    a, b = drives
    out = tmp_path / "o"
    opts = ["--out", str(out), "--scheduler", "local", "--no-progress"]
    assert CliRunner().invoke(app, ["map", str(a), *opts]).exit_code == 0
    done = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        check=True,
        capture_output=True,
        text=True,
    )
    dead = int(done.stdout)  # a process that has ended
    tag = fleet_cli._host_tag()
    killed = out / f".map.zarr.new-{tag}-{dead}-0123abcd"
    scratch = out / f".map.zarr.new-{tag}-{dead}-0123abcd.partials-89abcdef"
    running = out / f".map.zarr.new-{tag}-{os.getpid()}-0123abcd"
    elsewhere = out / f".map.zarr.new-{'0' * 8 if tag != '0' * 8 else '1' * 8}-{dead}-0123abcd"
    set_aside = out / f".map.zarr.old-{tag}-{dead}-0123abcd"
    for folder in (killed, scratch, running, elsewhere, set_aside):
        folder.mkdir()
        (folder / "zarr.json").write_text("{}")
    again = CliRunner().invoke(app, ["map", str(a), str(b), *opts])
    assert again.exit_code == 0, again.output
    assert not killed.exists() and not scratch.exists()
    assert running.is_dir() and elsewhere.is_dir() and set_aside.is_dir()


def _broken_drive(root):
    bad = root / "bad"
    bad.mkdir(parents=True)
    (bad / "broken.marker").touch()
    return bad


def test_partial_maps_go_to_files_in_the_run_folder(drives, tmp_path, monkeypatch):
    import uplam.distributed.partial as partial_mod
    from uplam.distributed import DriveSpec, build_map

    written = []
    original = partial_mod.write_partial_file

    def spy(partial, path):
        written.append(Path(path))
        return original(partial, path)

    monkeypatch.setattr(partial_mod, "write_partial_file", spy)
    out = tmp_path / "run"
    args = ["map", *map(str, drives), "--out", str(out), "--set", "distributed.chunk_frames=6"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    # one file per partition, in a hidden folder of the run folder, removed at the end
    assert len(written) == 6
    assert all(p.parent.parent.parent == out for p in written), written
    assert all(p.parent.parent.name.startswith(".partials.new-") for p in written)
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]
    # bit-identical to the build that keeps the partial maps in memory
    cfg = UplamConfig().with_overrides(["distributed.chunk_frames=6"])
    in_memory = build_map([DriveSpec(str(d)) for d in drives], cfg).map
    got = PanopticMap.load(out / "map.npz")
    ra, rb = in_memory.raw_cells(), got.raw_cells()
    for name in ra.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(ra, name), getattr(rb, name), err_msg=name)


@pytest.mark.parametrize("with_store", [False, True], ids=["in-process", "store"])
def test_skip_bad_drives(drives, tmp_path, with_store):
    if with_store:
        pytest.importorskip("zarr")
    a, b = drives
    bad = _broken_drive(tmp_path)
    out = tmp_path / "run"
    args = ["map", str(a), str(bad), str(b), "--out", str(out), "--no-progress"]
    args += ["--set", "distributed.chunk_frames=6"]
    if with_store:
        args += ["--store", str(tmp_path / "m.zarr")]
    # without the option the build fails part-way, as before
    failed = CliRunner().invoke(app, args)
    assert failed.exit_code == 1 and "test fault" in failed.output, failed.output
    result = CliRunner().invoke(app, [*args, "--skip-bad-drives"])
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.output.splitlines() if line.startswith("warning:")]
    assert warnings == [
        f"warning: skipped drive {bad}: {bad}/lidar/000009.bin: truncated (test fault)"
    ]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped_drives"] == [
        {"drive": 1, "path": str(bad), "reason": f"{bad}/lidar/000009.bin: truncated (test fault)"}
    ]
    assert summary["frames"] == 34
    assert_same_map(_reference(drives, UplamConfig()), PanopticMap.load(out / "map.npz"))
    with (out / "frames.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["drive"]) for r in rows] == [0] * 24 + [2] * 10
    assert {r["drive_path"] for r in rows} == {str(a), str(b)}
    # every drive bad: nothing to map, exit 1
    other = _broken_drive(tmp_path / "more")
    none = CliRunner().invoke(
        app,
        ["map", str(bad), str(other), "--out", str(tmp_path / "none"), "--skip-bad-drives"],
    )
    assert none.exit_code == 1, none.output
    assert "every drive was skipped" in none.output


def test_drives_from_a_list_file_and_stdin(drives, tmp_path, monkeypatch):
    a, b = drives
    listing = tmp_path / "lists" / "drives.txt"
    listing.parent.mkdir()
    # relative paths are relative to the list file's folder
    listing.write_text(f"# the fleet\n\n  ../{b.name}  \n   # {a}\n")
    out = tmp_path / "run"
    result = CliRunner().invoke(
        app, ["map", str(a), "--drives-from", str(listing), "--out", str(out), "--no-progress"]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["datasets"] == [str(a), str(listing.parent / ".." / b.name)]
    assert summary["frames"] == 34
    # '-' reads standard input, relative paths from the current folder
    monkeypatch.chdir(tmp_path)
    out2 = tmp_path / "run2"
    result = CliRunner().invoke(
        app,
        ["map", "--drives-from", "-", "--out", str(out2), "--no-progress"],
        input=f"{a.name}\n# comment\n{b}\n",
    )
    assert result.exit_code == 0, result.output
    assert json.loads((out2 / "summary.json").read_text())["datasets"] == [a.name, str(b)]
    assert_same_map(_reference(drives, UplamConfig()), PanopticMap.load(out2 / "map.npz"))
    # no drive at all, or an unreadable list: refused
    empty = CliRunner().invoke(app, ["map", "--drives-from", "-"], input="# none\n")
    assert empty.exit_code == 2 and "at least one drive" in empty.output
    missing = CliRunner().invoke(app, ["map", "--drives-from", str(tmp_path / "nope.txt")])
    assert missing.exit_code == 2 and "--drives-from: cannot read" in missing.output
