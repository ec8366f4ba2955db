"""Inputs that are no regular file (a FIFO, a symbolic link to /dev/zero) or a sparse file far
above its kind's size: every reader refuses them quickly, naming the file, instead of
waiting for a FIFO's writer forever or reading until memory runs out (uplam.io.files)."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import tracemalloc
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from mapping_helpers import sign_scene
from simulation_support import small_config
from uplam.config import ConfigError, UplamConfig, load_config
from uplam.data import Frame
from uplam.datasets.folder import DriveFormatError, FolderDataset, write_drive
from uplam.datasets.kitti import parse_timestamps, read_calib_file, read_velodyne_scan
from uplam.geometry import se3_from_se2
from uplam.io.files import open_regular, read_regular_bytes, read_regular_text
from uplam.mapping import MapBuilder, MapFormatError
from uplam.mapping.map_file import load_map
from uplam.simulation import SyntheticDrive

pytestmark = pytest.mark.skipif(
    not hasattr(os, "mkfifo") or not Path("/dev/zero").exists(),
    reason="needs POSIX FIFOs and /dev/zero",
)

GUARD_S = 30.0  # a reader that has not ended by then hangs (an open FIFO waits forever)
QUICK_S = 10.0  # what a refusal may take on a loaded machine (it takes milliseconds)
KINDS = {"fifo": "a FIFO", "zero": "a character device"}


def _make_special(path: Path, kind: str) -> None:
    """Replace ``path`` by a FIFO or by a symbolic link to /dev/zero."""
    path.unlink(missing_ok=True)
    if kind == "fifo":
        os.mkfifo(path)
    else:
        path.symlink_to("/dev/zero")


def _make_sparse(path: Path, size: int) -> None:
    path.unlink(missing_ok=True)
    with open(path, "wb") as f:
        f.truncate(size)


@contextlib.contextmanager
def _memory_cap(extra: int) -> Iterator[None]:
    """Cap the process's heap at its current size + ``extra`` bytes (Linux), so that a reader
    that reads /dev/zero after all fails with MemoryError instead of filling the machine."""
    try:
        import resource

        status = Path("/proc/self/status").read_text()
        vm_data = int(re.search(r"VmData:\s+(\d+) kB", status).group(1)) * 1024  # type: ignore[union-attr]
        soft, hard = resource.getrlimit(resource.RLIMIT_DATA)
    except (ImportError, OSError, AttributeError):
        yield
        return
    cap = vm_data + extra
    lowered = cap if soft == resource.RLIM_INFINITY else min(cap, soft)
    resource.setrlimit(resource.RLIMIT_DATA, (lowered, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_DATA, (soft, hard))


def _outcome(call: Callable[[], object], fifo: Path | None = None) -> tuple[BaseException, float]:
    """What ``call`` raised and the seconds it took, run in a thread: a call still running
    after GUARD_S fails the test (then a writer opens ``fifo`` once, so the thread ends)."""
    caught: list[BaseException] = []

    def run() -> None:
        try:
            call()
        except BaseException as exc:  # handed to the test
            caught.append(exc)

    start = time.monotonic()
    with _memory_cap(1 << 30):
        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        thread.join(GUARD_S)
    elapsed = time.monotonic() - start
    if thread.is_alive():
        if fifo is not None:
            with contextlib.suppress(OSError):
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        pytest.fail(f"still reading after {GUARD_S:.0f} s (blocked on a FIFO?)")
    assert caught, "the reader accepted it"
    return caught[0], elapsed


def _assert_refused(
    call: Callable[[], object], path: Path, kind: str, error: type[BaseException]
) -> None:
    exc, elapsed = _outcome(call, path if kind == "fifo" else None)
    assert isinstance(exc, error), repr(exc)
    assert re.search(re.escape(str(path)) + r": not a regular file \(" + KINDS[kind], str(exc)), (
        str(exc)
    )
    assert elapsed < QUICK_S


def _assert_refused_unread(
    call: Callable[[], object], error: type[BaseException], needle: str
) -> None:
    """``call`` raises ``error`` saying ``needle`` quickly, without allocating the file."""
    tracemalloc.start()
    try:
        exc, elapsed = _outcome(call)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert isinstance(exc, error) and needle in str(exc), repr(exc)
    assert elapsed < QUICK_S and peak < 64 * 2**20, (elapsed, peak)


# --- drive folders ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def drive_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drive") / "town"
    write_drive(SyntheticDrive(small_config(seed=3, frames=2)), out, source={"generator": "test"})
    return out


@pytest.fixture
def drive(drive_folder: Path, tmp_path: Path) -> Path:
    """A fresh copy per test (tests replace its files)."""
    return Path(shutil.copytree(drive_folder, tmp_path / "town"))


DRIVE_READS: dict[str, Callable[[Path], object]] = {
    "meta.json": FolderDataset,
    "timestamps.txt": FolderDataset,
    "poses.txt": FolderDataset,
    "lidar/000000.bin": FolderDataset,
    "images/front/000000.png": lambda d: FolderDataset(d).read_image(0, "front"),
    "perception/front/000000.npz": lambda d: FolderDataset(d).read_perception(0, "front"),
    "labels/front/000000.png": lambda d: FolderDataset(d).labels(0, "front"),
    "instances/front/000000.png": lambda d: FolderDataset(d).labels(0, "front"),
    "ground_truth/map.npz": lambda d: FolderDataset(d).gt_map,
    "ground_truth/landmarks.csv": lambda d: FolderDataset(d).gt_map,
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("name", DRIVE_READS)
def test_a_special_file_in_a_drive_is_refused(drive: Path, name: str, kind: str) -> None:
    path = drive / name
    assert path.is_file()  # the fixture has it: the refusal is of the replacement
    _make_special(path, kind)
    _assert_refused(lambda: DRIVE_READS[name](drive), path, kind, DriveFormatError)


def test_a_fifo_image_stops_uplam_map_with_the_reason(drive: Path, tmp_path: Path) -> None:
    path = drive / "images" / "front" / "000000.png"
    _make_special(path, "fifo")
    try:
        result = subprocess.run(
            [sys.executable, "-m", "uplam", "map", str(drive), "--out", str(tmp_path / "m")],
            capture_output=True,
            text=True,
            timeout=GUARD_S,
        )
    finally:
        with contextlib.suppress(OSError):  # a hung reader (killed by timeout) never opened it
            os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
    output = result.stdout + result.stderr
    assert result.returncode == 2, output
    assert f"{path}: not a regular file (a FIFO)" in output
    assert "Traceback" not in output


def test_sparse_drive_files_above_their_limits_are_not_read(drive: Path) -> None:
    scan = drive / "lidar" / "000001.bin"
    _make_sparse(scan, 8 * 2**30)
    ds = FolderDataset(drive)  # the scans are read lazily
    _assert_refused_unread(lambda: ds.read_points(1), DriveFormatError, "more than a LiDAR scan")
    _make_sparse(drive / "timestamps.txt", 8 * 2**30)
    _assert_refused_unread(
        lambda: FolderDataset(drive), DriveFormatError, "timestamps.txt: 8.0 GiB"
    )


def test_symbolic_links_to_regular_files_are_read(drive: Path, tmp_path: Path) -> None:
    before = FolderDataset(drive)
    for name in ("timestamps.txt", "lidar/000000.bin", "images/front/000000.png"):
        target = tmp_path / Path(name).name
        shutil.move(drive / name, target)
        (drive / name).symlink_to(target)
    after = FolderDataset(drive)
    np.testing.assert_array_equal(after.timestamps, before.timestamps)
    np.testing.assert_array_equal(after.read_points(0), before.read_points(0))
    np.testing.assert_array_equal(after.read_image(0, "front"), before.read_image(0, "front"))


# --- map files, tile stores, configurations, checkpoints, KITTI --------------------------------


@pytest.fixture(scope="module")
def saved_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    builder = MapBuilder()
    for i in range(3):
        calib, per, pts = sign_scene(rng)
        builder.integrate(
            Frame(i, 0.1 * i, pts, calib, perception={"front": per}),
            None,
            se3_from_se2(0.2 * i, 0.1, 0.05),
        )
    return builder.map.save(tmp_path_factory.mktemp("map") / "map.npz")


@pytest.mark.parametrize("kind", KINDS)
def test_a_special_map_file_is_refused(tmp_path: Path, kind: str) -> None:
    path = tmp_path / "map.npz"
    _make_special(path, kind)
    _assert_refused(lambda: load_map(path), path, kind, MapFormatError)


def test_a_sparse_map_file_above_the_limit_is_not_read(saved_map: Path, tmp_path: Path) -> None:
    assert load_map(saved_map).num_cells > 0
    path = tmp_path / "huge.npz"
    _make_sparse(path, 100 * 2**30)
    _assert_refused_unread(lambda: load_map(path), MapFormatError, "more than a map file")


@pytest.mark.parametrize("kind", KINDS)
def test_a_special_tile_store_chunk_is_refused(saved_map: Path, tmp_path: Path, kind: str) -> None:
    pytest.importorskip("zarr")
    from uplam.distributed import TileStore, TileStoreError, write_map

    store = write_map(load_map(saved_map), tmp_path / "map.zarr")
    chunk = next(p for p in sorted((store.path / "counts" / "c").rglob("*")) if p.is_file())
    _make_special(chunk, kind)
    _assert_refused(lambda: TileStore(store.path).load(), chunk, kind, TileStoreError)


def test_a_device_as_config_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "config.yaml"
    _make_special(path, "zero")
    _assert_refused(lambda: load_config(path), path, "zero", ConfigError)


def test_a_config_or_drive_list_from_a_pipe_is_read(tmp_path: Path) -> None:
    # --config <(...) / --drives-from <(find ...): process substitution gives a pipe, which
    # the command line's own files may be (files inside shared data may not)
    import threading

    from uplam.cli.map_cmd import read_drive_list

    for name, text in (("config.yaml", "mapping:\n  resolution_m: 0.2\n"), ("list", "a\nb\n")):
        pipe = tmp_path / name
        os.mkfifo(pipe)

        def write(pipe: Path = pipe, text: str = text) -> None:
            with open(pipe, "w", encoding="utf-8") as handle:
                handle.write(text)

        writer = threading.Thread(target=write, daemon=True)
        writer.start()
        if name == "list":
            assert read_drive_list(str(pipe)) == [tmp_path / "a", tmp_path / "b"]
        else:
            assert load_config(pipe).mapping.resolution_m == 0.2
        writer.join(GUARD_S)
        assert not writer.is_alive()


def test_a_config_file_of_hundreds_of_megabytes_is_not_read(tmp_path: Path) -> None:
    path = tmp_path / "config.yaml"
    _make_sparse(path, 200 * 2**20)
    _assert_refused_unread(lambda: load_config(path), ConfigError, "more than a config file")
    real = tmp_path / "real.yaml"
    UplamConfig().save_yaml(real)
    path.unlink()
    path.symlink_to(real)
    assert load_config(path) == UplamConfig()


@pytest.mark.parametrize("kind", KINDS)
def test_a_special_checkpoint_is_refused(tmp_path: Path, kind: str) -> None:
    pytest.importorskip("torch")
    pytest.importorskip("safetensors")
    from uplam.perception.checkpoint import CheckpointError, load_checkpoint

    path = tmp_path / "m.safetensors"
    _make_special(path, kind)
    _assert_refused(lambda: load_checkpoint(path), path, kind, CheckpointError)


def test_a_checkpoint_header_is_checked_before_the_tensors_are_read(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    pytest.importorskip("safetensors")
    from uplam.perception.checkpoint import CheckpointError, load_checkpoint

    sparse = tmp_path / "sparse.safetensors"
    _make_sparse(sparse, 2 * 2**30)  # header length 0: no JSON header
    _assert_refused_unread(lambda: load_checkpoint(sparse), CheckpointError, "header is not valid")
    claims = tmp_path / "claims.safetensors"
    claims.write_bytes((10**9).to_bytes(8, "little") + b"{}")
    _assert_refused_unread(lambda: load_checkpoint(claims), CheckpointError, "claims 1,000,000,000")
    short = tmp_path / "short.safetensors"
    header = b'{"w":{"dtype":"F32","shape":[1000],"data_offsets":[0,4000]}}'
    short.write_bytes(len(header).to_bytes(8, "little") + header + bytes(40))
    _assert_refused_unread(lambda: load_checkpoint(short), CheckpointError, "tensors end at byte")
    huge = tmp_path / "huge.safetensors"
    header = b'{"n": ' + b"7" * 5000 + b"}"  # more digits than int() converts
    huge.write_bytes(len(header).to_bytes(8, "little") + header)
    with pytest.raises(CheckpointError, match=r"huge\.safetensors: .*header is not valid JSON"):
        load_checkpoint(huge)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    "read", [read_velodyne_scan, read_calib_file, parse_timestamps], ids=lambda f: f.__name__
)
def test_special_kitti_files_are_refused(
    tmp_path: Path, read: Callable[[Path], object], kind: str
) -> None:
    path = tmp_path / "file"
    _make_special(path, kind)
    _assert_refused(lambda: read(path), path, kind, ValueError)


# --- the helper itself ------------------------------------------------------------------------


def test_the_helper_reads_regular_files_up_to_the_limit(tmp_path: Path) -> None:
    path = tmp_path / "f.bin"
    path.write_bytes(b"x" * 100)
    assert read_regular_bytes(path, 100, "test file") == b"x" * 100
    with pytest.raises(ConfigError, match=r"f\.bin: 100 bytes, more than a test file can hold"):
        read_regular_bytes(path, 99, "test file", ConfigError)
    with pytest.raises(IsADirectoryError):
        open_regular(tmp_path, 100, "test file")
    with pytest.raises(FileNotFoundError):
        open_regular(tmp_path / "missing", 100, "test file")
    # a file whose size fstat reports as 0 (procfs) is read to its end
    if Path("/proc/self/status").exists():
        assert "VmRSS" in read_regular_text("/proc/self/status", 2**20, "status file")
        with pytest.raises(ValueError, match="more than a status file"):
            read_regular_text("/proc/self/status", 10, "status file")
