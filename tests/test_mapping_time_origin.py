"""One clock for "latest" across drives: ``time_origin_s`` (Dataset, drive folders, KITTI),
the map's timestamps on that clock in every build path, and the warning for drives whose map
times overlap."""

from __future__ import annotations

import json
import shutil
import warnings
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from simulation_support import small_config
from uplam.cli import app
from uplam.data.dataset import time_origin
from uplam.datasets.folder import DriveFormatError, FolderDataset, write_drive
from uplam.datasets.kitti import KittiRawDataset, read_timestamps
from uplam.distributed import ClockOverlapWarning, DriveSpec, build_map
from uplam.distributed.build import overlapping
from uplam.mapping import MapBuilder, PanopticMap
from uplam.simulation.export import write_synthetic_drive

DAY_S = 86_400.0
# 2011-09-26 (a KITTI day) as POSIX seconds: what a real origin looks like in float64
DAY1 = 1_317_000_000.0
FRAMES = 20


@pytest.fixture(scope="module")
def two_days(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two passes of one route, both clocks starting at 0 (no time_origin_s): "day 1" and
    "day 2" (fresh sensor noise, poses sampled between day 1's)."""
    root = tmp_path_factory.mktemp("days")
    cfg = small_config(0, frames=FRAMES)
    second = cfg.model_copy(
        update={
            "sensor_seed": 1,
            "drive": cfg.drive.model_copy(update={"time_offset_s": 0.05}),
        }
    )
    d1 = write_synthetic_drive(cfg, root / "day1", labels=False)
    d2 = write_synthetic_drive(second, root / "day2", labels=False)
    return d1, d2


def with_origin(drive: Path, out: Path, origin: float | None) -> Path:
    """``drive`` under another name whose meta.json has ``time_origin_s = origin`` (the
    other entries are links to the drive's)."""
    out.mkdir(parents=True)
    for entry in drive.iterdir():
        if entry.name != "meta.json":
            (out / entry.name).symlink_to(entry)
    meta = json.loads((drive / "meta.json").read_text())
    meta.pop("time_origin_s", None)
    if origin is not None:
        meta["time_origin_s"] = origin
    (out / "meta.json").write_text(json.dumps(meta))
    return out


@pytest.fixture(scope="module")
def clocked(two_days: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory):
    """The two days with their clocks' starts a day apart in meta.json."""
    root = tmp_path_factory.mktemp("clocked")
    d1, d2 = two_days
    return with_origin(d1, root / "day1", DAY1), with_origin(d2, root / "day2", DAY1 + DAY_S)


def build(path: Path) -> PanopticMap:
    """The drive's map through the Python API (the builder takes the drive's origin)."""
    ds = FolderDataset(path)
    builder = MapBuilder.for_dataset(ds)
    for i in range(len(ds)):
        builder.integrate(ds[i])
    return builder.map


def cells(m: PanopticMap) -> dict[tuple[int, int], tuple[float, bytes]]:
    """(ix, iy) -> (latest timestamp, latest alpha's bytes)."""
    raw = m.raw_cells()
    return {
        (int(x), int(y)): (float(t), a.tobytes())
        for x, y, t, a in zip(raw.ix, raw.iy, raw.latest_timestamp, raw.latest_alpha, strict=True)
    }


def later_drive_wins(merged: PanopticMap, day1: PanopticMap, day2: PanopticMap) -> None:
    """Merged "latest": day 2's wherever day 2 observed, day 1's elsewhere."""
    got, first, second = cells(merged), cells(day1), cells(day2)
    assert set(got) == set(first) | set(second)
    assert set(first) & set(second), "the two days share no cell: the test would prove nothing"
    for key, value in got.items():
        assert value == (second[key] if key in second else first[key]), key


def test_builder_stores_times_on_the_drives_clock_and_reports_them_drive_relative(clocked):
    ds = FolderDataset(clocked[1])
    assert time_origin(ds) == DAY1 + DAY_S
    builder = MapBuilder.for_dataset(ds)
    for i in range(len(ds)):
        builder.integrate(ds[i])
    assert [r.timestamp for r in builder.reports] == pytest.approx(ds.timestamps.tolist())
    stamps = builder.map.raw_cells().latest_timestamp
    # float64 at ~1.3e9 s: ulp 2.4e-7 s, far below the 0.1 s between frames
    rel = stamps - (DAY1 + DAY_S)
    assert np.abs(rel[:, None] - ds.timestamps[None, :]).min(axis=1).max() < 1e-6
    assert ds[3].timestamp == pytest.approx(0.3)  # frames stay drive-relative
    with pytest.raises(ValueError, match="time_origin_s"):
        MapBuilder(time_origin_s=float("nan"))


def test_merged_latest_keeps_the_later_drive_with_origins_and_not_without(two_days, clocked):
    day1, day2 = build(clocked[0]), build(clocked[1])
    later_drive_wins(day1.merge(day2), day1, day2)
    later_drive_wins(day2.merge(day1), day1, day2)  # any merge order
    # the finding this fixes: both clocks from 0, day 1 keeps cells day 2 observed
    plain1, plain2 = build(two_days[0]), build(two_days[1])
    got, second = cells(plain1.merge(plain2)), cells(plain2)
    kept_day1 = sum(got[k] != v for k, v in second.items())
    assert kept_day1 > 0.05 * len(second)


def test_every_cli_build_path_puts_the_drives_on_their_clocks(clocked, tmp_path):
    pytest.importorskip("zarr")
    pytest.importorskip("distributed")
    from uplam.distributed import TileStore

    day1, day2 = build(clocked[0]), build(clocked[1])
    reference = cells(day1.merge(day2))
    runner = CliRunner()
    drives = [str(p) for p in clocked]
    chunks = ["--set", "distributed.chunk_frames=7", "--no-progress"]
    # one drive, this process
    out = tmp_path / "single"
    result = runner.invoke(app, ["map", drives[1], "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert cells(PanopticMap.load(out / "map.npz")) == cells(day2)
    frames = (out / "frames.csv").read_text().splitlines()
    assert float(frames[2].split(",")[1]) == pytest.approx(0.1)  # drive-relative
    runs = {
        "in-process": [],
        "store": ["--store", str(tmp_path / "store.zarr")],
        "local": ["--scheduler", "local", "--workers", "1"],
    }
    for name, extra in runs.items():
        out = tmp_path / name
        result = runner.invoke(app, ["map", *drives, "--out", str(out), *chunks, *extra])
        assert result.exit_code == 0, (name, result.output)
        assert "overlapping map times" not in result.output, name
        assert json.loads((out / "summary.json").read_text())["warnings"] == [], name
        assert cells(PanopticMap.load(out / "map.npz")) == reference, name
    assert cells(TileStore(tmp_path / "store.zarr").load()) == reference
    assert cells(TileStore(tmp_path / "local" / "map.zarr").load()) == reference


def test_drive_spec_gives_an_origin_to_a_drive_without_one(two_days, clocked):
    reference = cells(build(clocked[0]).merge(build(clocked[1])))
    specs = [
        DriveSpec(str(two_days[0]), time_origin_s=DAY1),
        DriveSpec(str(two_days[1]), time_origin_s=DAY1 + DAY_S),
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ClockOverlapWarning)
        result = build_map(specs)
    assert result.warnings == ()
    assert result.map is not None and cells(result.map) == reference
    with pytest.raises(ValueError, match="time_origin_s"):
        DriveSpec(str(two_days[0]), time_origin_s="tomorrow")  # type: ignore[arg-type]


def test_drives_without_one_clock_are_warned_of_once(two_days, tmp_path):
    with pytest.warns(ClockOverlapWarning) as caught:
        result = build_map([str(p) for p in two_days])
    assert len(caught) == 1 and result.warnings == (str(caught[0].message),)
    text = result.warnings[0]
    assert str(two_days[0]) in text and str(two_days[1]) in text
    assert "0.000..1.900 s" in text and '"latest"' in text and "time_origin_s" in text
    assert "2 of them state no clock start" in text and "\n" not in text
    assert caught[0].filename == __file__  # points at the caller of build_map
    # origins stated but overlapping (two cars at the same time): legitimate, no warning
    specs = [DriveSpec(str(p), time_origin_s=DAY1) for p in two_days]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ClockOverlapWarning)
        assert build_map(specs).warnings == ()
    # the CLI: one warning line, and the same text in summary.json
    out = tmp_path / "run"
    args = ["map", *map(str, two_days), "--out", str(out), "--no-progress"]
    args += ["--set", "distributed.chunk_frames=6"]
    run = CliRunner().invoke(app, args)
    assert run.exit_code == 0, run.output
    lines = [line for line in run.output.splitlines() if "overlapping map times" in line]
    assert len(lines) == 1 and lines[0].startswith(
        "warning: drives over one area with overlapping map times"
    )
    assert json.loads((out / "summary.json").read_text())["warnings"] == [text]


def test_chunks_and_frame_ranges_of_one_drive_share_its_clock(two_days):
    from uplam.config import UplamConfig

    cfg = UplamConfig().with_overrides(["distributed.chunk_frames=3"])
    path = str(two_days[0])
    with warnings.catch_warnings():
        warnings.simplefilter("error", ClockOverlapWarning)
        one = build_map([path], cfg)
        split = build_map([DriveSpec(path, stop=8), DriveSpec(path, start=8)], cfg)
    assert one.warnings == split.warnings == ()
    assert one.map is not None and split.map is not None
    assert cells(one.map) == cells(split.map)


def test_overlapping_finds_every_interval_that_meets_another():
    assert overlapping({}) == []
    assert overlapping({0: (0.0, 1.0), 1: (2.0, 3.0)}) == []
    assert overlapping({0: (0.0, 1.0), 1: (1.0, 3.0)}) == [0, 1]  # a shared instant
    # 2 meets 1 only; 0 (the longest) meets nobody after it begins... except 1
    ranges = {0: (0.0, 5.0), 1: (4.0, 4.5), 2: (4.2, 9.0), 3: (9.5, 10.0)}
    assert overlapping(ranges) == [0, 1, 2]
    rng = np.random.default_rng(0)
    for _ in range(50):
        lo = rng.uniform(0, 20, 8)
        ranges = {i: (float(a), float(a + rng.uniform(0, 3))) for i, a in enumerate(lo)}
        brute = sorted(
            i
            for i, (a, b) in ranges.items()
            if any(j != i and a <= d and c <= b for j, (c, d) in ranges.items())
        )
        assert overlapping(ranges) == brute


# drive folders: the meta.json key -----------------------------------------------------------
class _Clocked:
    """The first frames of a drive with a stated clock start (what write_drive reads)."""

    def __init__(self, ds: FolderDataset, n: int, origin: float) -> None:
        self.ds, self.n, self.time_origin_s = ds, n, origin
        self.taxonomy = ds.taxonomy

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        if not 0 <= i < self.n:
            raise IndexError(i)
        return self.ds[i]


def test_folder_writer_round_trips_the_origin_and_refuses_bad_ones(two_days, tmp_path):
    ds = FolderDataset(two_days[0])
    assert ds.time_origin_s is None  # the simulator states no clock
    origin = DAY1 + 0.123456789
    out = write_drive(_Clocked(ds, 2, origin), tmp_path / "copy", labels=False)
    assert json.loads((out / "meta.json").read_text())["time_origin_s"] == origin
    copy = FolderDataset(out)
    assert copy.time_origin_s == origin and time_origin(copy) == origin
    # writing the copy again keeps it (a drive folder is a Dataset with time_origin_s)
    again = write_drive(copy, tmp_path / "again", labels=False)
    assert FolderDataset(again).time_origin_s == origin
    assert "time_origin_s" not in json.loads((two_days[0] / "meta.json").read_text())
    for bad in ("yesterday", float("nan"), True):
        meta = json.loads((out / "meta.json").read_text())
        meta["time_origin_s"] = bad
        (out / "meta.json").write_text(json.dumps(meta))
        with pytest.raises(DriveFormatError, match=r"meta\.json: time_origin_s"):
            FolderDataset(out)


# KITTI: the first timestamps.txt line as POSIX seconds ----------------------------------------
KITTI_DATE = "kitti_raw/2011_09_26"
KITTI_DRIVE = "2011_09_26_drive_sfnd_sync"


def test_kitti_timestamps_give_the_posix_time_of_the_first_line(tmp_path):
    f = tmp_path / "timestamps.txt"
    f.write_text("2011-09-26 13:02:25.123456789\n2011-09-26 13:02:25.223456789\n")
    rel, origin = read_timestamps(f)
    utc = datetime(2011, 9, 26, 13, 2, 25, tzinfo=timezone.utc).timestamp()
    assert origin == pytest.approx(utc + 0.123456789, abs=1e-6)
    assert rel == pytest.approx([0.0, 0.1], abs=1e-9)
    f.write_text("")
    assert read_timestamps(f)[1] is None


def test_kitti_drive_of_shared_data_reads_its_clock(shared_dir, tmp_path):
    """The drive in ../shared has no timestamps.txt (so no origin); the same scans and images
    with a KITTI timestamps.txt beside them get its first line as the origin."""
    date_dir = shared_dir / "data" / KITTI_DATE
    if not (date_dir / KITTI_DRIVE).is_dir():
        pytest.skip(f"{date_dir / KITTI_DRIVE} is absent (docs/real-data.md)")
    real = KittiRawDataset(date_dir / KITTI_DRIVE)
    assert real.timestamp_source == "assumed 10 Hz" and real.time_origin_s is None
    date = tmp_path / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        date.mkdir(exist_ok=True)
        shutil.copy(date_dir / name, date / name)
    for sub, ext in (("velodyne_points/data", ".bin"), ("image_02/data", ".png")):
        (drive / sub).mkdir(parents=True)
        for src in sorted((date_dir / KITTI_DRIVE / sub).glob(f"*{ext}"))[:3]:
            (drive / sub / src.name).symlink_to(src)
    lines = [f"2011-09-26 13:02:{25 + i}.{i * 103_456_789:09d}" for i in range(3)]
    (drive / "velodyne_points" / "timestamps.txt").write_text("\n".join(lines) + "\n")
    ds = KittiRawDataset(drive)
    utc = datetime(2011, 9, 26, 13, 2, 25, tzinfo=timezone.utc).timestamp()
    assert time_origin(ds) == pytest.approx(utc, abs=1e-6)
    assert ds.timestamps == pytest.approx([0.0, 1.103456789, 2.206913578], abs=1e-9)
    assert ds[1].timestamp == pytest.approx(1.103456789, abs=1e-9)


def test_a_loaders_malformed_origin_is_a_clear_error(two_days, tmp_path, monkeypatch):
    # a third-party loader may set anything: uplam map names it, without a traceback
    init = FolderDataset.__init__

    def with_bad_origin(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.time_origin_s = "yesterday"

    monkeypatch.setattr(FolderDataset, "__init__", with_bad_origin)
    out = tmp_path / "run"
    run = CliRunner().invoke(app, ["map", str(two_days[0]), "--out", str(out), "--no-progress"])
    assert run.exit_code == 2, run.output
    assert "time_origin_s: expected seconds" in run.output
    assert "Traceback" not in run.output and not out.exists()


def test_overlap_in_time_and_area_matches_all_pairs():
    rng = np.random.default_rng(7)
    for _ in range(60):
        n = int(rng.integers(0, 12))
        lo = rng.integers(0, 6, n).astype(float)
        ranges = {k: (lo[k], lo[k] + rng.integers(0, 3)) for k in range(n)}
        boxes = {}
        for k in range(n):
            if rng.random() < 0.9:  # some drives observed nothing
                x, y = rng.integers(-5, 5, 2)
                boxes[k] = (
                    int(x),
                    int(y),
                    int(x + rng.integers(0, 3)),
                    int(y + rng.integers(0, 3)),
                )

        def meet(a, b, ranges=ranges, boxes=boxes):
            (la, ha), (lb, hb) = ranges[a], ranges[b]
            ba, bb = boxes[a], boxes[b]
            return (
                la <= hb
                and lb <= ha
                and ba[0] <= bb[2]
                and bb[0] <= ba[2]
                and ba[1] <= bb[3]
                and bb[1] <= ba[3]
            )

        brute = sorted(a for a in boxes if any(meet(a, b) for b in boxes if b != a))
        assert overlapping(ranges, boxes) == brute


def test_drives_over_other_areas_are_not_warned_of(two_days, tmp_path):
    # the same two recordings, the second moved 5 km east: no cell in common, no warning
    far = tmp_path / "far"
    shutil.copytree(two_days[1], far)
    poses = (
        np.loadtxt(far / "poses.txt").reshape(-1, 3, 4) if (far / "poses.txt").exists() else None
    )
    if poses is None:
        pytest.skip("the fixture's drive has no poses.txt")
    poses[:, 0, 3] += 5000.0
    np.savetxt(far / "poses.txt", poses.reshape(-1, 12))
    with warnings.catch_warnings():
        warnings.simplefilter("error", ClockOverlapWarning)
        assert build_map([str(two_days[0]), str(far)]).warnings == ()
