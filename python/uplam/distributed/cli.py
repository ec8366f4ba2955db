"""``uplam map DATASET... [--scheduler local|ADDRESS --workers N] [--store PATH]``: the
multi-drive / distributed path of ``uplam map`` (the single-drive, single-process path stays in
:mod:`uplam.cli.map_cmd`).

Outputs in the run folder: ``map.zarr`` (the tile store; with a scheduler or ``--store``),
``map.npz`` and the image exports when the map has at most ``NPZ_MAX_CELLS`` cells (larger
maps are queried window by window from the store), ``landmarks.csv``, ``frames.csv`` (one row
per frame, with a first column ``drive``, the index in ``summary.json``'s ``datasets``, and a
last column ``drive_path``), ``config.yaml`` and ``summary.json`` (with ``skipped_drives``,
and ``warnings``: e.g. drives whose map times overlap).

In this process without a store, the partial maps go to files in a hidden folder of the run
folder (``.partials.new-*``, removed at the end; one a killed build left is removed by the next
build on this machine), not into memory; with a store they go beside it.

A rerun into the same folder builds its ``map.zarr`` in a hidden folder beside the old one
(``.map.zarr.new-*``) and puts it in place only once it is complete: a build that fails or is
interrupted leaves the earlier store (and the files describing it) as they were; what a build
killed outright left there is removed by the next one (:func:`_remove_killed_builds`).
``--store`` names a new path; an existing one is refused, never replaced.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import shutil
import socket
import uuid
import warnings
from pathlib import Path
from typing import Any

import typer

from uplam.config import UplamConfig

# ~3 GiB of grid in memory at ~92 bytes per cell; larger maps stay in the store only
NPZ_MAX_CELLS = 1 << 25


def _fail(message: str, code: int = 2) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=code)


def _message(exc: BaseException) -> str:
    """The error's text: a KeyError's without the quotes ``str`` puts around it (the text of
    other errors may end in a quote of its own, as in pip install 'uplam[dask]')."""
    if isinstance(exc, KeyError) and len(exc.args) == 1:
        return str(exc.args[0])
    return str(exc)


def _store_header(path: Path) -> dict[str, Any] | None:
    """The ``uplam`` attribute of the tile store at ``path`` (complete or not), or None when
    ``path`` is not a uplam tile store (missing, another kind of folder, unreadable)."""
    from uplam.distributed.store import STORE_FORMAT

    try:
        header = json.loads((path / "zarr.json").read_text(encoding="utf-8"))["attributes"]
        header = header["uplam"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if isinstance(header, dict) and header.get("format") == STORE_FORMAT:
        return header
    return None


def _remove_stale_store(path: Path) -> None:
    """An earlier run's tile store in the run folder, which this run did not rewrite: removed,
    so that the folder holds one map. Only a folder that is a uplam tile store is touched."""
    if _store_header(path) is not None:
        shutil.rmtree(path)


def _refuse_existing_store(path: Path) -> None:
    """``--store PATH`` names a new folder: an existing one is never replaced (an unfinished
    tile store, which an interrupted build leaves when it cannot remove it, named as such)."""
    if not (path.exists() or path.is_symlink()):
        return
    header = _store_header(path)
    if header is not None and header.get("complete") is not True:
        raise _fail(
            f"--store: {path} is an unfinished tile store (an interrupted build?); remove it "
            "or choose another path"
        )
    raise _fail(f"--store: {path} already exists; remove it or choose another path")


def _replaceable(path: Path) -> bool:
    """Whether the run folder's ``map.zarr`` may be replaced: nothing there, or a folder
    that is a uplam tile store (never a link, never anything else)."""
    if not (path.exists() or path.is_symlink()):
        return True
    return not path.is_symlink() and _store_header(path) is not None


def _host_tag() -> str:
    """8 hex digits naming this machine in the names of a build's temporary folders."""
    return hashlib.sha256(socket.gethostname().encode("utf-8")).hexdigest()[:8]


def _new_store_path(final: Path) -> Path:
    """A hidden folder beside ``final``, unique to this build, for the new store until it is
    complete (``final``, an earlier run's store, stays as it is until then). Its name holds
    this machine's tag and this process's id, for :func:`_remove_killed_builds`."""
    tag = f"{_host_tag()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    return final.with_name(f".{final.name}.new-{tag}")


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True  # someone else's process, or no such pid on this system: keep its files
    return True


def _remove_killed_builds(final: Path) -> list[Path]:
    """Remove the new stores (and their scratch folders) of earlier builds into this run
    folder whose process was killed before it could clean up (SIGKILL, out of memory): those
    named for this machine whose process is gone. A build on another machine, or one still
    running here, keeps its folders; a store set aside (``.old-``) is never touched."""
    pattern = re.compile(rf"^\.{re.escape(final.name)}\.new-([0-9a-f]{{8}})-(\d+)-[0-9a-f]{{8}}")
    removed = []
    for entry in sorted(final.parent.iterdir()) if final.parent.is_dir() else []:
        m = pattern.match(entry.name)
        if m and m.group(1) == _host_tag() and not _process_alive(int(m.group(2))):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
    return removed


def _put_in_place(new: Path, final: Path) -> None:
    """Replace ``final`` (an earlier run's tile store, or nothing) by the complete store
    ``new``: the old one is renamed aside, the new one renamed to ``final``, then the old one
    deleted. Anything at ``final`` that is not a uplam tile store is left alone (refused)."""
    if not _replaceable(final):
        raise FileExistsError(f"{final}: not a uplam tile store; remove it or choose another --out")
    old = None
    if final.exists():
        old = new.with_name(new.name.replace(".new-", ".old-", 1))
        final.rename(old)
    try:
        new.rename(final)
    except BaseException:
        if old is not None and not final.exists():
            old.rename(final)  # the earlier store back in place
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def fleet_map(
    datasets: list[Path],
    *,
    run_dir: Path,
    cfg: UplamConfig,
    dataloader: str | None,
    perception: str,
    poses: str,
    device: str,
    start: int,
    stop: int | None,
    scheduler: str | None,
    workers: int | None,
    store: Path | None,
    progress: bool = True,
    skip_bad_drives: bool | None = None,
) -> None:
    """Build one map of ``datasets`` and write the run folder (see the module docstring)."""
    from uplam.cli.map_cmd import (
        IMAGE_NAMES,
        _remove_stale,
        _write_map_images,
        _write_tables,
        point_shares,
        window_summary,
    )
    from uplam.data.dataset import check_taxonomy
    from uplam.data.pose_sources import parse_pose_spec, resolve_poses
    from uplam.data.registry import DataloaderRegistry
    from uplam.distributed.build import ClockOverlapWarning, build_map, failed_part_way
    from uplam.distributed.drives import DriveSpec
    from uplam.io import atomic_write_text
    from uplam.io.results import RUN_RECORD
    from uplam.mapping import AssociationCounts
    from uplam.perception.providers import resolve_perception

    if workers is not None and scheduler is None:
        raise _fail("--workers needs --scheduler (local or a scheduler address)")
    registry = DataloaderRegistry.default()
    try:
        # fail here, before any worker starts
        check_taxonomy(
            resolve_perception(perception, device), cfg.taxonomy(), f"--perception {perception}"
        )
        kind, _ = parse_pose_spec(poses)
        if kind == "file" and len(datasets) > 1:
            raise ValueError("--poses file:PATH names one drive's poses; give one dataset")
        if kind == "kiss-icp" and len(datasets) > 1:
            raise ValueError(
                "--poses kiss-icp starts each drive's odometry at its own first frame, so "
                "several drives would not share a world frame; map them one at a time, or "
                "use poses in one world frame (the drives' own, --poses dataset)"
            )
        specs = []
        for d, path in enumerate(datasets):
            table = None
            if kind != "dataset":
                ds = registry.open(path, name=dataloader)
                n = len(ds)
                end = n if stop is None else min(stop, n)
                table = resolve_poses(poses, ds, run_dir / f"drive{d}", progress=progress)
                table = table[min(start, end) : end]
            specs.append(
                DriveSpec(
                    str(path),
                    dataloader=dataloader,
                    perception=perception,
                    device=device,
                    poses=table,
                    start=start,
                    stop=stop,
                )
            )
    except (KeyError, ValueError, FileNotFoundError, ImportError) as exc:
        raise _fail(_message(exc)) from None

    store_path = None if store is None else Path(store).expanduser()
    final_path = None
    if store_path is not None:
        _refuse_existing_store(Path(store_path))
    elif scheduler is not None:
        # the run folder's own store: a rerun replaces it, but only once the new one is
        # complete (built beside it; a failed or interrupted build leaves the old one as it is)
        final_path = run_dir / "map.zarr"
        if not _replaceable(final_path):
            raise _fail(f"{final_path}: not a uplam tile store; remove it or choose another --out")
        _remove_killed_builds(final_path)
        store_path = _new_store_path(final_path)
    partials_dir = None
    if store_path is None and scheduler is None:
        # in this process without a store: the partial maps go to files in the run folder
        # (a hidden folder of this build, removed at the end), not into memory; a build with
        # a store keeps them beside it
        partials_dir = _new_store_path(run_dir / "partials")
        _remove_killed_builds(run_dir / "partials")
    try:
        try:
            if partials_dir is not None:
                partials_dir.mkdir()
            with warnings.catch_warnings():
                # echoed below as one "warning:" line, and kept in summary.json
                warnings.simplefilter("ignore", ClockOverlapWarning)
                result = build_map(
                    specs,
                    cfg,
                    scheduler=scheduler,
                    workers=workers,
                    store=store_path,
                    registry=registry,
                    progress=progress,
                    partials_dir=partials_dir,
                    skip_bad_drives=skip_bad_drives,
                )
            # before the folder's first new file: an earlier run's summary (and a single-drive
            # run's metrics.json, which this build does not write) would describe other files
            for marker in ("summary.json", "metrics.json", RUN_RECORD):
                (run_dir / marker).unlink(missing_ok=True)
            if final_path is not None and store_path is not None:
                _put_in_place(Path(store_path), final_path)
        except BaseException:
            if final_path is not None and store_path is not None:
                shutil.rmtree(store_path, ignore_errors=True)
            raise
        finally:
            if partials_dir is not None:
                shutil.rmtree(partials_dir, ignore_errors=True)
    except (KeyError, ValueError, FileNotFoundError, FileExistsError, ImportError, OSError) as exc:
        # refused before the work (2), or failed while the tasks ran (1)
        raise _fail(_message(exc), code=1 if failed_part_way(exc) else 2) from None
    for skipped in result.skipped:
        typer.echo(f"warning: skipped drive {skipped.path}: {skipped.reason}", err=True)
    for note in result.warnings:
        typer.echo(f"warning: {note}", err=True)
    if final_path is not None and result.store is not None:
        from uplam.distributed.store import TileStore

        # the build's store object reads the folder it was built in: open the final one
        result = dataclasses.replace(result, store=TileStore(final_path))

    files: dict[str, Path] = {}
    if result.store is None:
        _remove_stale_store(run_dir / "map.zarr")
    if result.store is not None:
        files["store"] = Path(result.store.path)
    built = result.store if result.store is not None else result.map
    if built is None:  # build_map returns one of the two
        raise _fail("the build returned neither a map nor a tile store")
    num_cells = built.num_cells
    panoptic_map = None
    if num_cells <= NPZ_MAX_CELLS:
        panoptic_map = result.open_map()
        files["map"] = panoptic_map.save(run_dir / "map.npz")
        files.update(
            _write_map_images(panoptic_map, run_dir, cfg.mapping.method, cfg.mapping.ros_export)
        )
    else:
        _remove_stale(run_dir, (*IMAGE_NAMES, "map.npz"))
        typer.echo(
            f"note: {num_cells} cells (> {NPZ_MAX_CELLS}): no map.npz or images; query the "
            "tile store window by window (uplam.distributed.TileStore); 'uplam localize "
            f"--map {run_dir}' localizes in it",
            err=True,
        )
    landmark_source: Any = panoptic_map if panoptic_map is not None else result.store
    frames_csv = _frames_csv(result.reports, [str(p) for p in datasets])
    files.update(_write_tables(run_dir, landmark_source, frames_csv, cfg))
    window = built.window()
    summary: dict[str, Any] = {
        "datasets": [str(p) for p in datasets],
        # drives left out by --skip-bad-drives (index into datasets, path, why)
        "skipped_drives": [
            {"drive": s.drive, "path": s.path, "reason": s.reason} for s in result.skipped
        ],
        # what the build warned of (e.g. drives whose map times overlap: no common clock)
        "warnings": list(result.warnings),
        "method": cfg.mapping.method,
        "perception": perception,
        "poses": poses,
        "scheduler": scheduler or "in-process",
        "workers": result.workers,
        "partitions": result.partitions,
        "blocks": result.blocks,
        "frames": result.counters.get("frames", 0),
        "points": result.counters,
        # the normalized association figures of a single-drive summary, over all drives
        "point_shares": point_shares(
            AssociationCounts(
                **{
                    f.name: int(result.counters.get(f.name, 0))
                    for f in dataclasses.fields(AssociationCounts)
                }
            )
        ),
        "perception_pixels": {"non_finite": int(result.counters.get("non_finite_pixels", 0))},
        "observed_cells": num_cells,
        "tiles": built.num_tiles,
        "landmarks": len(result.landmarks),
        "window": window_summary(window),
        "elapsed_s": {k: round(v, 3) for k, v in result.timings_s.items()},
        # names inside the run folder; a store elsewhere (--store) by its absolute path
        "files": {
            k: v.name if v.resolve().parent == run_dir.resolve() else str(v.resolve())
            for k, v in files.items()
        },
    }
    if result.store is not None:
        disk = result.store.disk_bytes
        summary["store_bytes"] = disk
        summary["store_bytes_per_cell"] = round(disk / num_cells, 2) if num_cells else None
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    c = result.counters
    left_out = f" ({len(result.skipped)} skipped)" if result.skipped else ""
    typer.echo(
        f"mapped {c.get('frames', 0)} frames of {len(datasets) - len(result.skipped)} "
        f"drive(s){left_out} in "
        f"{result.partitions} partitions on {result.workers} worker(s): "
        f"{c.get('integrated', 0)} points integrated, {c.get('dropped', 0)} dropped; "
        f"{num_cells} cells, {len(result.landmarks)} landmarks -> {run_dir}"
    )


def _frames_csv(columns: dict[str, Any], paths: list[str] | None = None) -> str:
    """One CSV row per frame from the report columns; with ``paths`` (the drives as given),
    a last column ``drive_path``: the path of the row's ``drive``."""
    import csv
    import io

    if not columns:
        return ""
    names = list(columns)
    values = [columns[n].tolist() for n in names]
    if paths is not None and "drive" in columns:
        names.append("drive_path")
        values.append([paths[d] for d in values[names.index("drive")]])
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(names)
    writer.writerows(zip(*values, strict=True))
    return buf.getvalue()
