"""``uplam simulate``: generate a synthetic town drive and write it as an uplam-drive folder."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Annotated

import typer

from uplam.cli.options import ConfigFileOption, OverridesOption, os_error_text
from uplam.config import ConfigError, load_config

LONG_DRIVE_M = 2000.0
PARALLEL_MIN_FRAMES = 100


def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder to write the drive into.")],
    seed: Annotated[
        int | None, typer.Option("--seed", help="Seed of the town, drive and noise.")
    ] = None,
    frames: Annotated[
        int | None, typer.Option("--frames", min=1, help="Exactly this many frames.")
    ] = None,
    long: Annotated[
        bool, typer.Option("--long", help=f"A {LONG_DRIVE_M:.0f} m drive instead of the demo.")
    ] = False,
    config: ConfigFileOption = None,
    overrides: OverridesOption = None,
    perception: Annotated[
        bool, typer.Option("--perception/--no-perception", help="Write simulated perception.")
    ] = True,
    labels: Annotated[
        bool, typer.Option("--labels/--no-labels", help="Write ground-truth label images.")
    ] = True,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an existing drive in --out.")
    ] = False,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers", min=1, help="Processes generating frames (default: CPUs, max 4)."
        ),
    ] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
) -> None:
    """Generate the synthetic town drive (the built-in dataset) and write it to --out.

    The folder holds LiDAR scans, RGB images, simulated evidential perception, label images,
    ground-truth poses and the ground-truth BEV map (docs/dataset-format.md); open it with
    the 'synthetic-folder' dataloader.
    """
    from tqdm import tqdm

    from uplam.datasets.folder import check_drive_folder
    from uplam.simulation import SyntheticDrive
    from uplam.simulation.export import write_synthetic_drive

    try:
        cfg = load_config(config, overrides or [])
        updates: dict[str, object] = {}
        if seed is not None:
            updates["simulation.seed"] = seed
        if frames is not None:
            updates["simulation.drive.num_frames"] = frames
        if long:
            updates["simulation.drive.length_m"] = LONG_DRIVE_M
        cfg = cfg.with_overrides([f"{k}={v}" for k, v in updates.items()])
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from None
    from uplam.classes import PAPER_TAXONOMY

    if cfg.taxonomy().names != PAPER_TAXONOMY.names:
        # the drive would declare the simulator's classes, not the configuration's
        typer.echo(
            "error: taxonomy: the simulator labels the paper's classes ("
            f"{', '.join(PAPER_TAXONOMY.names)}); the configuration has "
            f"{', '.join(cfg.taxonomy().names)}",
            err=True,
        )
        raise typer.Exit(code=2)
    try:
        out = out.expanduser()  # --out=~/drive reaches no shell expansion
        check_drive_folder(out, overwrite=overwrite)  # before the town is generated
    except (FileExistsError, OSError) as exc:
        typer.echo(f"error: --out: {exc}", err=True)
        raise typer.Exit(code=2) from None
    t0 = time.perf_counter()
    try:
        drive = SyntheticDrive(cfg.simulation)
    except ValueError as exc:
        typer.echo(f"error: cannot generate this town: {exc}", err=True)
        raise typer.Exit(code=2) from None
    sim = cfg.simulation
    typer.echo(
        f"town seed {sim.seed}: {len(drive.world.network.roads)} roads, "
        f"{len(drive.world.network.intersections)} intersections, "
        f"{len(drive.world.landmarks)} landmarks; drive {drive.trajectory.length_m:.0f} m, "
        f"{len(drive)} frames"
    )
    if workers is not None:
        n_workers = workers
    else:
        # starting a worker costs seconds (imports, town): worth it only for longer drives
        n_workers = min(os.cpu_count() or 1, 4) if len(drive) >= PARALLEL_MIN_FRAMES else 1
    try:
        with tqdm(total=len(drive), desc="simulate", unit="frame", disable=not progress) as bar:
            write_synthetic_drive(
                sim,
                out,
                workers=n_workers,
                perception=perception,
                labels=labels,
                overwrite=overwrite,
                progress=lambda _: bar.update(1),
                drive=drive,
            )
    except (FileExistsError, NotADirectoryError, PermissionError) as exc:
        typer.echo(f"error: --out: {exc}", err=True)
        raise typer.Exit(code=2) from None
    except KeyboardInterrupt as exc:
        unfinished = Path(out).is_dir() and any(Path(out).iterdir())
        note = f"{out} is an unfinished drive (no meta.json); --overwrite replaces it"
        raise type(exc)(*([note] if unfinished else [])) from None
    except OSError as exc:  # a full disk
        typer.echo(
            f"error: {os_error_text(exc)}; {out} is an unfinished drive (no "
            "meta.json): --overwrite replaces it",
            err=True,
        )
        raise typer.Exit(code=1) from None
    cfg.save_yaml(Path(out) / "config.yaml")
    typer.echo(f"wrote {out} ({len(drive)} frames) in {time.perf_counter() - t0:.1f} s")
