"""Decompression and allocation bombs: shared files whose headers declare far more than the
reader expects (a huge ``.npy`` shape over a few bytes, a member of zeros that deflates a
thousandfold, a Blosc chunk declaring hundreds of megabytes) are refused from their headers,
quickly, naming the file, before the declared arrays are allocated."""

from __future__ import annotations

import io
import json
import math
import shutil
import time
import tracemalloc
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from mapping_helpers import save_sign_map
from simulation_support import write_small_drive
from uplam.datasets.folder import GT_MAX_CELLS, DriveFormatError, FolderDataset
from uplam.io.npz import MemberSpec, NpzError, read_npz
from uplam.mapping import MapFormatError, PanopticMap
from uplam.mapping.map_file import HEADER_NAME

# every bomb below declares more than this; a reader that allocated what it declares fails
BOMB_BYTES = 256 << 20
PEAK_LIMIT = 200 << 20


@contextmanager
def small_and_quick(limit: int = PEAK_LIMIT, seconds: float = 5.0) -> Iterator[None]:
    """Assert that the block allocates (tracemalloc's peak, numpy's arrays included) less than
    ``limit`` bytes and finishes within ``seconds``."""
    start = time.perf_counter()
    tracemalloc.start()
    try:
        yield
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    elapsed = time.perf_counter() - start
    assert peak < limit, f"peak allocation {peak / 2**20:.0f} MiB"
    assert elapsed < seconds, f"took {elapsed:.1f} s"


def _npy_header(dtype: str, shape: tuple[int, ...]) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": shape}
    )
    return buf.getvalue()


def _zeros_member(zf: zipfile.ZipFile, name: str, dtype: str, shape: tuple[int, ...]) -> None:
    """A member holding (honestly) an array of zeros: deflated, it takes ~1/1000 its size."""
    with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
        member.write(_npy_header(dtype, shape))
        left = np.dtype(dtype).itemsize * math.prod(shape)
        chunk = memoryview(bytes(min(left, 16 << 20)))
        while left:
            n = min(left, len(chunk))
            member.write(chunk[:n])
            left -= n


def _header_only_member(zf: zipfile.ZipFile, name: str, dtype: str, shape: tuple[int, ...]):
    """A member whose .npy header declares ``shape`` over 8 bytes of data."""
    zf.writestr(f"{name}.npy", _npy_header(dtype, shape) + bytes(8))


# --- npz members ------------------------------------------------------------------------------


def test_a_huge_shape_over_a_few_bytes_is_refused_from_its_header(tmp_path):
    path = tmp_path / "claims.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        _header_only_member(zf, "x", "<f8", (100_000, 100_000))
    # no expectation given: the member's size in the ZIP directory bounds it
    with small_and_quick(), pytest.raises(NpzError, match=r"claims\.npz: member x declares"):
        read_npz(path)


def test_members_are_checked_against_the_callers_expectation_before_decoding(tmp_path):
    path = tmp_path / "zeros.npz"
    side = math.isqrt(BOMB_BYTES) + 1
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        _zeros_member(zf, "big", "|u1", (side, side))
        np.lib.format.write_array(zf.open("small.npy", "w"), np.arange(6.0).reshape(2, 3))
    assert path.stat().st_size < BOMB_BYTES // 100
    cases = [
        (MemberSpec(max_bytes=1 << 20), r"member big declares shape .* more than the 1048576"),
        (MemberSpec(shape=(None, 10)), r"member big: expected shape \(N, 10\), got"),
        (MemberSpec(kinds="f"), r"member big: expected a float array, got uint8"),
        (MemberSpec(dtype="<i8"), r"member big: expected dtype <i8, got \|u1"),
    ]
    for spec, needle in cases:
        with small_and_quick(), pytest.raises(NpzError, match=rf"zeros\.npz: {needle}"):
            read_npz(path, ["big"], expect={"big": spec})
    # what fits its expectation is read, the other members not at all
    small = read_npz(path, ["small"], expect={"small": MemberSpec(shape=(2, None), kinds="f")})
    np.testing.assert_array_equal(small["small"], np.arange(6.0).reshape(2, 3))


def test_real_members_still_load_exactly(tmp_path):
    rng = np.random.default_rng(1)
    arrays = {
        "f": np.asfortranarray(rng.normal(size=(5, 7)).astype(">f4")),
        "b": rng.random((3, 4)) > 0.5,
        "s": np.array(2.5),
        "e": np.zeros((0, 3), np.int64),
    }
    np.savez_compressed(tmp_path / "real.npz", **arrays)
    back = read_npz(tmp_path / "real.npz")
    for name, arr in arrays.items():
        assert back[name].dtype == arr.dtype and back[name].shape == arr.shape
        np.testing.assert_array_equal(back[name], arr)


def test_object_members_are_never_unpickled(tmp_path):
    path = tmp_path / "objects.npz"
    with zipfile.ZipFile(path, "w") as zf, zf.open("x.npy", "w") as member:
        np.lib.format.write_array(member, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(NpzError, match=r"objects\.npz: member x holds Python objects"):
        read_npz(path)


# --- map files --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def map_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_sign_map(tmp_path_factory.mktemp("map") / "map.npz")


def _map_bomb(map_file: Path, path: Path, cells: int, one_tile: bool) -> Path:
    """``map_file`` with a header claiming ``cells`` cells, its cell arrays that many zeros
    (honest members: their ZIP sizes match), the tile index kept or one tile of all cells."""
    with zipfile.ZipFile(map_file) as zin:
        header = json.loads(zin.read(HEADER_NAME))
        k = header["num_classes"]
        header["num_cells"] = cells
        for name, spec in header["arrays"].items():
            if name.startswith("cells/"):
                spec["shape"] = [cells, k] if len(spec["shape"]) == 2 else [cells]
        tiles = {"tiles/coords": np.zeros((1, 2), np.int64), "tiles/offsets": np.array([0, cells])}
        if one_tile:
            header["num_tiles"] = 1
            for name, arr in tiles.items():
                header["arrays"][name]["shape"] = list(arr.shape)
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zout:
            zout.writestr(HEADER_NAME, json.dumps(header))
            for info in zin.infolist():
                name = info.filename.removesuffix(".npy")
                if name.startswith("cells/"):
                    spec = header["arrays"][name]
                    _zeros_member(zout, name, spec["dtype"], tuple(spec["shape"]))
                elif one_tile and name in tiles:
                    with zout.open(info.filename, "w") as member:
                        np.lib.format.write_array(member, tiles[name])
                elif info.filename != HEADER_NAME:
                    zout.writestr(info.filename, zin.read(info.filename))
    return path


@pytest.mark.parametrize(
    ("one_tile", "needle"),
    [
        (False, r"tiles/offsets do not partition the 3000000 cells"),
        (True, r"tiles/offsets give a tile more than \d+ x \d+ cells"),
    ],
)
def test_a_map_claiming_millions_of_zero_cells_is_refused_from_its_tile_index(
    map_file, tmp_path, one_tile, needle
):
    path = _map_bomb(map_file, tmp_path / "bomb.npz", 3_000_000, one_tile)
    assert path.stat().st_size < BOMB_BYTES // 100  # while the cell arrays declare > BOMB_BYTES
    with small_and_quick(), pytest.raises(MapFormatError, match=rf"bomb\.npz: {needle}"):
        PanopticMap.load(path)


def test_a_map_member_declaring_another_shape_than_the_header_is_refused(map_file, tmp_path):
    path = tmp_path / "shape.npz"
    with zipfile.ZipFile(map_file) as zin, zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for info in zin.infolist():
            if info.filename == "cells/evidence.npy":
                _zeros_member(zf, "cells/evidence", "<u8", (BOMB_BYTES // 8 // 4, 4))
            else:
                zf.writestr(info.filename, zin.read(info.filename))
    with (
        small_and_quick(),
        pytest.raises(MapFormatError, match=r"shape\.npz: member cells/evidence: expected shape"),
    ):
        PanopticMap.load(path)
    # the map itself still loads
    assert PanopticMap.load(map_file).num_cells > 0


# --- drive folders ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def drive_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_small_drive(tmp_path_factory.mktemp("drive") / "town")


def _copy(drive_folder: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(drive_folder, tmp_path / "copy"))


def test_a_perception_bomb_is_refused_from_the_calibrations_image_size(drive_folder, tmp_path):
    folder = _copy(drive_folder, tmp_path)
    ds = FolderDataset(folder)
    cam = ds.camera_names[0]
    h, w = ds.calibration.cameras[cam].height, ds.calibration.cameras[cam].width
    expected = ds.read_perception(0, cam)
    path = folder / "perception" / cam / "000000.npz"
    side = math.isqrt(BOMB_BYTES) + 1
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        _zeros_member(zf, "valid", "|b1", (side, side))
    with (
        small_and_quick(),
        pytest.raises(DriveFormatError, match=rf"000000\.npz: member valid: expected shape \({h}"),
    ):
        ds.read_perception(0, cam)
    # logits declaring a huge class axis over a few bytes, and a huge one honestly
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        _header_only_member(zf, "logits", "<f4", (h, w, 10**9))
    with small_and_quick(), pytest.raises(DriveFormatError, match=r"member logits declares"):
        ds.read_perception(0, cam)
    big_k = BOMB_BYTES // (4 * h * w) + 1
    assert big_k > 2 * ds.taxonomy.num_classes  # beyond the budget: the taxonomy's float64s
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        _zeros_member(zf, "logits", "<f4", (h, w, big_k))
    with small_and_quick(), pytest.raises(DriveFormatError, match=r"bytes expected"):
        ds.read_perception(0, cam)
    # the other frames' files still load
    assert expected is not None and ds.read_perception(1, cam) is not None


def _gt_arrays(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "ground_truth" / "map.npz") as data:
        return {k: data[k] for k in data.files}


def test_a_ground_truth_layer_bomb_is_refused_from_its_window(drive_folder, tmp_path):
    folder = _copy(drive_folder, tmp_path)
    good = _gt_arrays(folder)
    ny, nx = good["classes"].shape
    side = math.isqrt(BOMB_BYTES) + 1
    with zipfile.ZipFile(folder / "ground_truth" / "map.npz", "w", zipfile.ZIP_DEFLATED, 1) as zf:
        for name in ("window", "resolution"):
            with zf.open(f"{name}.npy", "w") as member:
                np.lib.format.write_array(member, good[name])
        _zeros_member(zf, "classes", "|u1", (side, side))
    with (
        small_and_quick(),
        pytest.raises(
            DriveFormatError, match=rf"map\.npz: member classes: expected shape \({ny}, {nx}\)"
        ),
    ):
        _ = FolderDataset(folder).gt_map


def test_a_ground_truth_window_above_the_cap_is_refused_before_allocating(drive_folder, tmp_path):
    folder = _copy(drive_folder, tmp_path)
    good = _gt_arrays(folder)
    side = 1_000_000  # 10^12 cells: 931 GiB for a "known" layer of all True
    assert side * side > GT_MAX_CELLS
    arrays = {
        "window": np.array([0, 0, side, side], np.int64),
        "resolution": good["resolution"],
        "classes": good["classes"],
        "instances": good["instances"],
    }
    np.savez(folder / "ground_truth" / "map.npz", **arrays)
    with (
        small_and_quick(),
        pytest.raises(DriveFormatError, match=rf"map\.npz: .*window of {side} x {side} cells"),
    ):
        _ = FolderDataset(folder).gt_map
    # the drive's own ground truth still loads
    gt = FolderDataset(drive_folder).gt_map
    assert gt is not None and gt.classes.shape == good["classes"].shape


# --- tile stores ------------------------------------------------------------------------------


def test_a_blosc_chunk_bomb_is_refused_from_its_frame_header(map_file, tmp_path):
    pytest.importorskip("zarr")
    from numcodecs import Blosc

    from uplam.distributed import TileStore, TileStoreError, write_map

    panoptic_map = PanopticMap.load(map_file)
    store = write_map(panoptic_map, tmp_path / "map.zarr")
    tx0, ty0 = store.header["origin_tile"]
    tx, ty = (int(v) for v in store.tiles[0])
    chunk = store.path / "counts" / "c" / str(ty - ty0) / str(tx - tx0)
    assert chunk.is_file()
    # a chunk of the right file size whose frame header declares a bomb: refused from the
    # header (the 16-byte Blosc 1 header: nbytes, the decoded size, at bytes 4..8)
    good = chunk.read_bytes()
    chunk.write_bytes(good[:4] + BOMB_BYTES.to_bytes(4, "little") + good[8:])
    with (
        small_and_quick(),
        pytest.raises(
            TileStoreError,
            match=rf"array counts: chunk of tile \({tx}, {ty}\) .*Blosc header declares "
            rf"{BOMB_BYTES} bytes",
        ),
    ):
        TileStore(store.path).load()
    # a whole bomb (256 MB of zeros compressed) is refused from its file size, unread
    codec = Blosc(cname="zstd", clevel=1, shuffle=Blosc.NOSHUFFLE)
    chunk.write_bytes(codec.encode(np.zeros(BOMB_BYTES, np.uint8)))
    assert chunk.stat().st_size < BOMB_BYTES // 100
    with (
        small_and_quick(),
        pytest.raises(
            TileStoreError,
            match=rf"array counts: chunk of tile \({tx}, {ty}\) .*more than a tile chunk can hold",
        ),
    ):
        TileStore(store.path).load()
    # the same store without the bomb reads back the map
    again = write_map(panoptic_map, tmp_path / "again.zarr")
    assert TileStore(again.path).load().raw_cells().equals(panoptic_map.raw_cells())


def test_a_store_header_claiming_more_tiles_than_it_can_hold_is_refused(map_file, tmp_path):
    pytest.importorskip("zarr")
    from uplam.distributed import TileStore, TileStoreError, write_map

    store = write_map(PanopticMap.load(map_file), tmp_path / "map.zarr")
    meta_path = store.path / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["attributes"]["uplam"]["num_tiles"] = 10**9  # its index: 16 GB of coordinates
    meta_path.write_text(json.dumps(meta))
    with small_and_quick(), pytest.raises(TileStoreError, match="header counts disagree"):
        TileStore(store.path)
