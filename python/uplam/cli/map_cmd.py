"""``uplam map``: build a panoptic BEV map of a drive and write it with its exports."""

from __future__ import annotations

import csv
import io
import json
import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from uplam.cli.interrupts import abandon_unfinished
from uplam.cli.options import ConfigFileOption, OverridesOption, check_device_name, error_text

METHOD_HELP = "Aggregator of the exported images: evidential, log-odds-softmax or latest."
# Images of larger windows (e.g. a drive across a city at 0.1 m) are skipped with a warning;
# the map file holds everything and PanopticMap.layers exports any sub-window.
IMAGE_MAX_CELLS = 1 << 28
# Below this share of the in-range points in front of a camera inside an image, a drive's
# intrinsics or image size are likely wrong (the built-in drive: about 24 %).
MIN_IN_IMAGE_SHARE = 0.01


def _evaluate_against_ground_truth(
    panoptic_map: Any, ground_truth: Any, cfg: Any, progress: bool = True
) -> dict[str, dict[str, Any]]:
    """Mapping metrics (SPEC 5, as in the demo's Table III) of every aggregator of the map
    against the drive's ground-truth BEV map; keys as in the demo's ``metrics.json``
    (``evidential``, ``log_odds_softmax``, ``latest``), percent and meters."""
    from tqdm import tqdm

    from uplam.evaluation import evaluate_map_with_config
    from uplam.mapping.panoptic_map import METHODS

    scores = {}
    for method in tqdm(METHODS, desc="scoring", unit="map", disable=not progress):
        layers = panoptic_map.layers(method, probabilities=False)
        result = evaluate_map_with_config(
            layers, layers.window, panoptic_map.landmarks, ground_truth, cfg
        )
        scores[method.replace("-", "_")] = result.to_dict()
    return scores


def _why_not_scored(panoptic_map: Any, ground_truth: Any) -> str | None:
    """Why the map is not scored against the drive's ground truth (None: it is, or there is
    no ground truth to score against)."""
    if ground_truth is None:
        return None
    if panoptic_map.num_cells == 0:
        return "the map has no observed cells"
    gt_res = ground_truth.window.resolution
    if abs(panoptic_map.resolution - gt_res) > 1e-9 * gt_res:
        return (
            f"the map's cells of {panoptic_map.resolution:g} m differ from the ground truth's "
            f"{gt_res:g} m (the protocol compares cell by cell)"
        )
    window = panoptic_map.window()
    if window.nx * window.ny > IMAGE_MAX_CELLS:
        return f"the map window is {window.nx} x {window.ny} cells, more than {IMAGE_MAX_CELLS}"
    return None


def _print_scores_table(scores: dict[str, dict[str, Any]], cfg: Any) -> None:
    """The mapping metrics as a rich table on stdout: IoU per class, mIoU, uECE, PQ."""
    from rich.console import Console
    from rich.table import Table

    taxonomy = cfg.taxonomy()
    things = [taxonomy.names[k] for k in taxonomy.thing_ids]

    def pct(value: float | None) -> str:
        return "-" if value is None else f"{value:.1f}"

    table = Table(title="Map vs ground truth (%)", title_justify="left")
    table.add_column("aggregation", no_wrap=True)
    for name in taxonomy.names:
        table.add_column(f"{name} IoU", justify="right", no_wrap=True)
    table.add_column("mIoU", justify="right", no_wrap=True)
    table.add_column("uECE", justify="right", no_wrap=True)
    for name in things:
        table.add_column(f"{name} PQ", justify="right", no_wrap=True)
    for key, entry in scores.items():
        table.add_row(
            key.replace("_", "-"),
            *(pct(entry["iou"][name]) for name in taxonomy.names),
            pct(entry["miou"]),
            pct(entry["uece"]),
            *(pct(entry["pq"][name]) for name in things),
        )
    console = Console()
    console.width = max(console.width, 120)
    console.print(table)


def _fail(message: str, code: int = 2) -> typer.Exit:
    """An ``error:`` line; exit status 2 for refused input, 1 for a run that failed part-way."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=code)


def _landmarks_csv(panoptic_map: Any) -> str:
    table = panoptic_map.landmarks
    names = panoptic_map.taxonomy.names
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["id", "class_id", "class", "x_m", "y_m", "z_m", "observations"])
    for i in range(len(table)):
        c = int(table.class_ids[i])
        x, y, z = (float(v) for v in table.centers[i])
        obs = int(table.observations[i])
        writer.writerow([int(table.ids[i]), c, names[c], f"{x:.4f}", f"{y:.4f}", f"{z:.4f}", obs])
    return buf.getvalue()


def _frames_csv(reports: list[Any]) -> str:
    buf = io.StringIO()
    rows = [r.to_dict() for r in reports]
    if not rows:
        return ""
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


IMAGE_NAMES = ("panoptic.png", "uncertainty.png", "map_server.png", "map_server.yaml")


def _remove_stale(run_dir: Path, names: tuple[str, ...]) -> None:
    """Remove outputs of an earlier run in the same folder that this run does not rewrite, so
    that no file of the folder describes another map."""
    for name in names:
        (run_dir / name).unlink(missing_ok=True)


def _write_map_images(
    panoptic_map: Any,
    run_dir: Path,
    method: str,
    ros: Any,
    empty_cause: str | None = None,
    label: str | None = None,
) -> dict[str, Path]:
    """``panoptic.png``, ``uncertainty.png`` and the ROS map_server pair of ``method`` (``ros``:
    the ``mapping.ros_export`` section); none (an empty dict, and a warning, naming
    ``empty_cause`` when given and starting with ``label``, the drive, when given) when the map
    has no cells or its window exceeds ``IMAGE_MAX_CELLS``."""
    from uplam.mapping.export import export_ros_map, panoptic_image, save_png, uncertainty_image

    window = panoptic_map.window()
    skipped = None
    if panoptic_map.num_cells == 0:
        skipped = "the map has no observed cells"
    elif window.nx * window.ny > IMAGE_MAX_CELLS:
        skipped = (
            f"the map window is {window.nx} x {window.ny} cells, more than {IMAGE_MAX_CELLS} "
            "(export sub-windows with uplam.mapping.export)"
        )
    if skipped is not None:
        _remove_stale(run_dir, IMAGE_NAMES)
        cause = "" if empty_cause is None else f"; likely cause: {empty_cause}"
        where = "" if label is None else f"{label}: "
        typer.echo(
            f"warning: {where}{skipped}; skipped the PNG and map_server exports{cause}", err=True
        )
        return {}
    files = {
        "panoptic_png": save_png(run_dir / "panoptic.png", panoptic_image(panoptic_map, method)),
        "uncertainty_png": save_png(
            run_dir / "uncertainty.png", uncertainty_image(panoptic_map, method)
        ),
    }
    files["ros_png"], files["ros_yaml"] = export_ros_map(
        panoptic_map,
        run_dir / "map_server.yaml",
        method,
        free_classes=ros.free_classes,
        occupied_classes=ros.occupied_classes,
        max_uncertainty=ros.max_uncertainty,
    )
    return files


def window_summary(window: Any) -> dict[str, Any]:
    """A map window as summary.json records it (cells ix0.., iy0.., size, cell edge in m)."""
    return {
        "ix0": window.ix0,
        "iy0": window.iy0,
        "nx": window.nx,
        "ny": window.ny,
        "resolution_m": window.resolution,
    }


def _share(value: float | None) -> float | None:
    return None if value is None else round(value, 6)


def point_shares(counts: Any) -> dict[str, float | None]:
    """The normalized association figures of summary.json, in [0, 1] (None: no denominator):
    ``in_image_of_in_front``, the share of the in-range points in front of a camera that land
    in an image; ``not_void_of_in_image``, the share of those that are associated (not void).
    counts: an :class:`~uplam.mapping.AssociationCounts`."""
    return {
        "in_image_of_in_front": _share(counts.in_image_share),
        "not_void_of_in_image": _share(counts.not_void_share),
    }


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f} %"


def empty_map_cause(counters: Any, max_range_m: float) -> str | None:
    """The likely cause of an empty map, from the point counts of a
    :class:`~uplam.mapping.MappingCounters` (None when the drive has no points)."""
    a = counters.association
    finite = a.total - a.non_finite
    in_range = finite - a.out_of_range
    if a.total == 0:
        return None
    if finite == 0:
        return f"all {a.total:,} points have NaN/inf coordinates"
    if in_range == 0:
        return (
            f"all {finite:,} finite points beyond association.max_range_m {max_range_m:g} m: "
            "are the points in metres?"
        )
    if a.in_front == 0:
        return (
            f"all {in_range:,} in-range points behind every camera: is T_cam_lidar camera <- lidar?"
        )
    if a.in_image == 0:
        return (
            f"none of the {a.in_front:,} in-range points in front of a camera inside an "
            "image: does K match the image size?"
        )
    if a.associated == 0:
        bad = counters.non_finite_pixels
        pixels = f", {bad:,} of them NaN/inf perception" if bad else ""
        return (
            f"all {a.in_image:,} points inside the images are on invalid pixels (void{pixels}): "
            "is the perception's 'valid' mask inverted?"
        )
    if counters.integrated == 0:
        return (
            f"the grid took none of the {a.associated:,} associated points ({counters.invalid:,} "
            f"without a cell, {counters.saturated:,} in full cells): are the poses sensible?"
        )
    return None


def _low_in_image_share(counts: Any) -> str | None:
    """A warning when few of the points in front of a camera land in an image (the map is
    not empty, but the calibration likely wrong)."""
    share = counts.in_image_share
    if share is None or counts.in_image == 0 or share >= MIN_IN_IMAGE_SHARE:
        return None
    return (
        f"only {100 * share:.2g} % of the in-range points in front of a camera land inside an "
        f"image (the built-in drive: about 24 %): does K match the image size, and is "
        "T_cam_lidar camera <- lidar?"
    )


@contextmanager
def _loader_warnings_printed_here() -> Iterator[None]:
    """Keep the loaders' logged warnings off Python's last-resort stderr handler while the
    command runs: it prints them itself as ``warning: DRIVE: ...`` lines. Handlers that the
    user configured still receive them."""
    log = logging.getLogger("uplam.datasets")
    quiet = logging.NullHandler()
    log.addHandler(quiet)
    try:
        yield
    finally:
        log.removeHandler(quiet)


def _write_tables(
    run_dir: Path, landmark_source: Any, frames_csv: str, cfg: Any
) -> dict[str, Path]:
    """``landmarks.csv``, ``frames.csv`` (given as text) and the resolved ``config.yaml`` of a
    map run."""
    from uplam.io import atomic_write_text

    files = {
        "landmarks": run_dir / "landmarks.csv",
        "frames": run_dir / "frames.csv",
        "config": run_dir / "config.yaml",
    }
    atomic_write_text(files["landmarks"], _landmarks_csv(landmark_source))
    atomic_write_text(files["frames"], frames_csv)
    cfg.save_yaml(files["config"])
    return files


def drive_warnings(ds: Any, poses: Any, label: str, frames: int = 1) -> list[str]:
    """The plausibility findings of a drive (:func:`uplam.data.plausibility.check_drive`; poses
    (N, 4, 4) world <- vehicle, or None for the dataset's own; ``frames`` read from its start
    for the image sizes), each printed once on stderr as ``warning: LABEL: message``; returns
    the ``LABEL: message`` lines for the run's summary."""
    from uplam.data.plausibility import check_drive

    lines = [f"{label}: {finding.message}" for finding in check_drive(ds, poses, frames)]
    for line in lines:
        typer.echo(f"warning: {line}", err=True)
    return lines


# Drives of a multi-drive build whose first frame the plausibility checks read (for the image
# sizes): a fleet's drives usually come from one rig, and reading a frame costs about 20 ms a
# drive here (the pose, timestamp and calibration checks of every drive about 5 ms). The
# loaders' perception checks run in the build itself, on every drive (BuildResult.warnings).
FLEET_FRAME_CHECKS = 8


def _fleet_warnings(datasets: list[Path], dataloader: str | None, poses: str) -> list[str]:
    """:func:`drive_warnings` of each drive of a multi-drive build (the first frame read for
    the first FLEET_FRAME_CHECKS drives only), opened here only for the checks, printed and
    returned as ``DRIVE: message`` lines; a drive that cannot be opened is left to the build
    to report (or skip)."""
    from uplam.data.pose_sources import parse_pose_spec, resolve_poses
    from uplam.data.registry import DataloaderRegistry

    registry = DataloaderRegistry.default()
    lines: list[str] = []
    for number, path in enumerate(datasets):
        try:
            kind, _ = parse_pose_spec(poses)
            ds = registry.open(path, name=dataloader)
            # a pose file is cheap to read; odometry (kiss-icp) is computed by the build only
            table = resolve_poses(poses, ds, None, progress=False) if kind == "file" else None
        except Exception:
            continue
        frames = 1 if number < FLEET_FRAME_CHECKS else 0
        lines += drive_warnings(ds, table, str(path), frames)
    return lines


def read_drive_list(source: str) -> list[Path]:
    """The drive paths of a list file (``--drives-from``): one path per line; blank lines and
    lines starting with ``#`` (after spaces) are ignored, spaces around a path are stripped.
    ``-`` reads standard input. A relative path is relative to the list file's folder (to the
    current folder for standard input), so a list travels with the drives it names."""
    import sys

    if source == "-":
        text, base = sys.stdin.read(), None
    else:
        from uplam.io.files import read_text_or_pipe

        list_file = Path(source).expanduser()
        try:
            # a regular file or a pipe (<(find ...)), not a device; a list of a million
            # drives is about 100 MB
            text = read_text_or_pipe(list_file, 1 << 30, "drive list", ValueError)
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"--drives-from: cannot read {source} ({exc})") from None
        except ValueError as exc:
            raise ValueError(f"--drives-from: {exc}") from None
        base = list_file.parent
    paths = []
    for line in text.splitlines():
        entry = line.strip()
        if not entry or entry.startswith("#"):
            continue
        path = Path(entry).expanduser()
        paths.append(path if base is None or path.is_absolute() else base / path)
    return paths


def map_command(
    datasets: Annotated[
        list[Path] | None,
        typer.Argument(
            help="The drive(s): folders or files a dataloader reads; several drives make one "
            "map (more with --drives-from).",
            show_default=False,
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Output folder (default: results/<timestamp>/)."),
    ] = None,
    method: Annotated[str | None, typer.Option("--method", "-m", help=METHOD_HELP)] = None,
    config: ConfigFileOption = None,
    overrides: OverridesOption = None,
    dataloader: Annotated[
        str | None,
        typer.Option("--dataloader", "-d", help="Dataloader name (default: guessed)."),
    ] = None,
    perception: Annotated[
        str,
        typer.Option(
            "--perception",
            "-p",
            help="Perception spec: precomputed, checkpoint:PATH, twinlitenet:P,espnetv2:P.",
        ),
    ] = "precomputed",
    poses: Annotated[
        str,
        typer.Option(
            "--poses",
            help="Pose source: dataset (default), file:PATH or kiss-icp (LiDAR odometry; "
            "the kiss-icp extra of uplam).",
        ),
    ] = "dataset",
    device: Annotated[
        str, typer.Option("--device", help="Device for network perception (cpu, cuda).")
    ] = "cpu",
    start: Annotated[int, typer.Option("--start", min=0, help="First frame.")] = 0,
    stop: Annotated[
        int | None, typer.Option("--stop", min=0, help="Stop before this frame.")
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            help="Build on Dask: 'local' (a local cluster) or a scheduler address "
            "(tcp://host:8786). Needs the dask extra of uplam.",
        ),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers",
            min=1,
            help="Worker processes of --scheduler local (default: CPU count); with an "
            "address, the workers to wait for.",
        ),
    ] = None,
    store: Annotated[
        Path | None,
        typer.Option(
            "--store",
            help="Write the tile store (Zarr, one chunk per tile) here (default with "
            "--scheduler: OUT/map.zarr).",
        ),
    ] = None,
    drives_from: Annotated[
        str | None,
        typer.Option(
            "--drives-from",
            help="Read more drive paths from this file (one per line; lines starting with '#' "
            "are skipped; relative paths relative to the file's folder; '-': standard input), "
            "after the positional ones.",
        ),
    ] = None,
    skip_bad_drives: Annotated[
        bool | None,
        typer.Option(
            "--skip-bad-drives/--no-skip-bad-drives",
            help="Several drives: leave out a drive that cannot be read (truncated or "
            "malformed files, I/O errors) with a warning instead of failing the build "
            "(default: distributed.skip_bad_drives, off). Exit 1 if no drive could be mapped.",
            show_default=False,
        ),
    ] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
) -> None:
    """Build a panoptic BEV map of a drive (all three aggregators).

    Writes map.npz, panoptic.png, uncertainty.png, map_server.png/.yaml, landmarks.csv,
    frames.csv (per-frame point counters), config.yaml and summary.json into the output folder.
    Several drives, --scheduler or --store: the partitioned build of uplam.distributed (see
    docs/scaling.md); with --scheduler (OUT/map.zarr) or --store PATH it also writes the tile
    store. A drive with a ground-truth map is scored (metrics.json) by the single-process
    build only.
    """
    from tqdm import tqdm

    from uplam.config import ConfigError, load_config
    from uplam.data.dataset import (
        check_taxonomy,
        gt_map,
        gt_poses,
        perception_warnings,
        time_origin,
    )
    from uplam.data.pose_sources import parse_pose_spec, resolve_poses
    from uplam.data.registry import DataloaderRegistry
    from uplam.io import OutputFolderError, RunFolder, atomic_write_text
    from uplam.io.results import RunStart
    from uplam.mapping import MapBuilder
    from uplam.perception.providers import resolve_perception

    started = RunStart()  # for run.json
    try:
        cfg = load_config(config, list(overrides or []))
        if method is not None:
            cfg = cfg.with_overrides([f"mapping.method={method}"])
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    datasets = list(datasets or [])
    if drives_from is not None:
        try:
            datasets += read_drive_list(drives_from)
        except ValueError as exc:
            raise _fail(str(exc)) from None
    if not datasets:
        raise _fail("give at least one drive (DATASET... or --drives-from FILE)")
    if len(datasets) > 1 or scheduler is not None or store is not None:
        from uplam.distributed.cli import fleet_map

        try:
            fleet_folder = RunFolder.open(out, cfg.run.results_dir, started)
        except OutputFolderError as exc:
            raise _fail(f"--out: {exc}") from None
        try:
            # the loaders' logged warnings: the build reports them once per drive (its
            # warnings), not Python's last-resort handler once per read
            with abandon_unfinished(fleet_folder), _loader_warnings_printed_here():
                fleet_warnings = _fleet_warnings(datasets, dataloader, poses)
                fleet_map(
                    datasets,
                    run_dir=fleet_folder.path,
                    cfg=cfg,
                    dataloader=dataloader,
                    perception=perception,
                    poses=poses,
                    device=device,
                    start=start,
                    stop=stop,
                    scheduler=scheduler,
                    workers=workers,
                    store=store,
                    progress=progress,
                    skip_bad_drives=skip_bad_drives,
                )
                # fleet_map wrote summary.json (with the build's own warnings, e.g. clocks
                # that overlap); the plausibility warnings join them here
                summary_path = fleet_folder.path / "summary.json"
                fleet_summary = json.loads(summary_path.read_text(encoding="utf-8"))
                fleet_summary["warnings"] = fleet_warnings + list(fleet_summary.get("warnings", []))
                atomic_write_text(summary_path, json.dumps(fleet_summary, indent=2) + "\n")
        except typer.Exit as exc:
            if exc.exit_code:
                fleet_folder.abandon()
            raise
        fleet_folder.complete()
        return
    if workers is not None:
        raise _fail("--workers needs --scheduler (local or a scheduler address)")
    dataset = datasets[0]
    # the first perception file is read here (provider(ds[start])) or in the mapping loop
    with _loader_warnings_printed_here():
        try:
            check_device_name(device)
            ds = DataloaderRegistry.default().open(dataset, name=dataloader)
            check_taxonomy(ds, cfg.taxonomy(), str(dataset))
            # checked here: a loader's malformed time_origin_s is a clear error, no traceback
            origin = time_origin(ds)
            provider = resolve_perception(perception, device)
            check_taxonomy(provider, cfg.taxonomy(), f"--perception {perception}")
            kind, _ = parse_pose_spec(poses)
            if perception == "precomputed" and start < len(ds):
                # fail before a long pose computation (e.g. KISS-ICP) if the drive has none
                provider(ds[start])
            # a corrupt ground truth fails here, not after the map is built and written
            gt = gt_map(ds)
            end = len(ds) if stop is None else min(stop, len(ds))
            if start >= end:
                raise ValueError(
                    f"--start {start} / --stop {stop}: no frames to map ({dataset} has {len(ds)})"
                )
        except (KeyError, ValueError, FileNotFoundError, ImportError) as exc:
            raise _fail(error_text(exc)) from None
    # perception input warnings of the loader (e.g. probabilities stored as logits)
    perception_found = perception_warnings(ds)
    for text in perception_found:
        typer.echo(f"warning: {dataset}: {text}", err=True)

    try:
        folder = RunFolder.open(out, cfg.run.results_dir, started)
    except OutputFolderError as exc:
        raise _fail(f"--out: {exc}") from None
    with abandon_unfinished(folder), _loader_warnings_printed_here():
        run_dir = folder.path
        try:
            if kind == "dataset" and gt_poses(ds) is None:
                pose_table = None  # each frame's own pose, read while mapping
            else:
                pose_table = resolve_poses(poses, ds, run_dir, progress=progress)
        except (ValueError, FileNotFoundError, ImportError) as exc:
            folder.abandon()
            raise _fail(error_text(exc)) from None
        # plausibility of the poses, timestamps and calibration: warnings, not errors; each
        # line of the summary names the drive, as in a multi-drive build
        warnings = drive_warnings(ds, pose_table, str(dataset))
        warnings += [f"{dataset}: {text}" for text in perception_found]

        builder = MapBuilder(cfg, time_origin_s=origin)  # the map on the drive's clock
        t0 = time.perf_counter()
        bar = tqdm(
            range(start, end),
            desc="mapping",
            unit="frame",
            dynamic_ncols=True,
            disable=not progress,
        )
        try:
            for i in bar:
                frame = ds[i]
                pose = pose_table[i] if pose_table is not None else frame.pose_world_vehicle
                if pose is None:
                    raise ValueError(
                        f"frame {i} has no pose_world_vehicle and the dataset no gt_poses; "
                        "pass --poses file:PATH or --poses kiss-icp (LiDAR odometry)"
                    )
                report = builder.integrate(frame, provider(frame), pose)
                bar.set_postfix(points=report.integrated, cells=builder.num_cells, refresh=False)
        except ValueError as exc:
            bar.close()
            folder.abandon()
            text = str(exc) if str(exc).startswith(f"frame {i}") else f"frame {i}: {exc}"
            raise _fail(f"{dataset}: {text}", code=1) from None
        bar.close()
        elapsed = time.perf_counter() - t0
        # perception warnings found in the loop (the first frame was not read before it),
        # then the association figures' own
        for text in perception_warnings(ds)[len(perception_found) :]:
            typer.echo(f"warning: {dataset}: {text}", err=True)
            warnings.append(f"{dataset}: {text}")
        c = builder.counters
        empty_cause = empty_map_cause(c, cfg.association.max_range_m)
        low_share = _low_in_image_share(c.association)
        if low_share is not None:
            typer.echo(f"warning: {dataset}: {low_share}", err=True)
            warnings.append(f"{dataset}: {low_share}")

        panoptic_map = builder.final_map()
        chosen = cfg.mapping.method
        folder.begin_writing("summary.json", "metrics.json")
        files: dict[str, Path] = {"map": panoptic_map.save(run_dir / "map.npz")}
        window = panoptic_map.window()
        if panoptic_map.num_cells or empty_cause is None:
            empty_cause = None
        else:
            warnings.append(f"{dataset}: the map has no observed cells: {empty_cause}")
        files.update(
            _write_map_images(
                panoptic_map,
                run_dir,
                chosen,
                cfg.mapping.ros_export,
                empty_cause=empty_cause,
                label=str(dataset),
            )
        )
        files.update(_write_tables(run_dir, panoptic_map, _frames_csv(builder.reports), cfg))
        scores = None
        unscored = _why_not_scored(panoptic_map, gt)
        if gt is not None and unscored is None:
            scores = _evaluate_against_ground_truth(panoptic_map, gt, cfg, progress)
            files["metrics"] = run_dir / "metrics.json"
            atomic_write_text(files["metrics"], json.dumps({"mapping": scores}, indent=2) + "\n")
        else:
            _remove_stale(run_dir, ("metrics.json",))
            if unscored is not None:
                typer.echo(f"warning: {unscored}; skipped the scores (metrics.json)", err=True)
        summary = {
            "dataset": str(dataset),
            "method": chosen,
            "perception": perception,
            "poses": poses,
            "frames": builder.counters.frames,
            "frame_range": {"start": start, "stop": end},
            "points": builder.counters.to_dict(),
            "point_shares": point_shares(c.association),
            "perception_pixels": {"non_finite": c.non_finite_pixels},
            "observed_cells": panoptic_map.num_cells,
            "tiles": panoptic_map.num_tiles,
            "memory_bytes": panoptic_map.memory_bytes,
            "bytes_per_cell": round(panoptic_map.bytes_per_cell, 2)
            if panoptic_map.num_cells
            else None,
            "landmarks": len(panoptic_map.landmarks),
            "window": window_summary(window),
            "elapsed_s": round(elapsed, 3),
            "files": {k: v.name for k, v in files.items()},
            "warnings": warnings,
        }
        atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
        folder.complete()
        if scores is not None:
            _print_scores_table(scores, cfg)
        bad_pixels = (
            f", {c.non_finite_pixels} NaN/inf perception pixels" if c.non_finite_pixels else ""
        )
        typer.echo(
            f"mapped {c.frames} frames: {c.integrated} points integrated, {c.dropped} dropped "
            f"({c.association.non_finite} non-finite, {c.association.out_of_range} out of range, "
            f"{c.association.behind_cameras} behind cameras, "
            f"{c.association.outside_images} outside images, "
            f"{c.association.void} void{bad_pixels}); "
            f"in an image: {_percent(c.association.in_image_share)} of the in-range points in "
            f"front of a camera, {_percent(c.association.not_void_share)} of those not void; "
            f"{panoptic_map.num_cells} cells, {len(panoptic_map.landmarks)} landmarks -> {run_dir}"
        )
