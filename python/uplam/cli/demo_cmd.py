"""``uplam demo``: the synthetic drive mapped, evaluated and localized; the paper's tables."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from uplam.cli.filter_notes import FilterNotes
from uplam.cli.options import ConfigFileOption, OverridesOption
from uplam.config import ConfigError, load_config

if TYPE_CHECKING:
    from uplam.demo.pipeline import DemoResult


def demo(
    quick: Annotated[
        bool,
        typer.Option(
            "--quick",
            help="Short drives (demo.quick_frames frames), demo.quick_particles particles and "
            "demo.quick_seeds seeds: every table and file in about a minute.",
        ),
    ] = False,
    seed: Annotated[
        int | None,
        typer.Option("--seed", min=0, help="Town and route seed (simulation.seed)."),
    ] = None,
    config: ConfigFileOption = None,
    overrides: OverridesOption = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Output folder (default: results/<timestamp>/)."),
    ] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
) -> None:
    """Run the whole method on the built-in synthetic drive and report it like the paper.

    Generates the synthetic drive and a second pass through the same town, builds the map
    with all three aggregators, evaluates it, runs the localization ablations over seeds, and
    writes report.md, metrics.json, details.json, figures and the resolved config."""
    from uplam.cli.interrupts import abandon_unfinished
    from uplam.demo import demo_config, print_tables, run_demo, write_outputs
    from uplam.io.results import OutputFolderError, RunFolder, RunStart, check_output_dir

    started = RunStart()  # for run.json: the folder is opened once the results are there

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = demo_config(load_config(config, overrides or []), quick=quick, seed=seed)
    except (ConfigError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from None
    root = cfg.run.results_dir
    try:
        # checked now, created when the results are there: a run stopped before leaves nothing
        check_output_dir(out if out is not None else root)
    except OutputFolderError as exc:
        typer.echo(f"error: --out: {exc}", err=True)
        raise typer.Exit(code=2) from None
    start = time.perf_counter()
    with FilterNotes() as notes:  # printed once below, not once per filter
        result = run_demo(cfg, progress=progress)
    result.timings["total_s"] = round(time.perf_counter() - start, 3)
    command = "uplam " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["demo"] else "uplam demo"
    try:
        folder = RunFolder.open(out, root, started)
    except OutputFolderError as exc:
        typer.echo(f"error: --out: {exc}", err=True)
        raise typer.Exit(code=1) from None
    with abandon_unfinished(folder):
        folder.begin_writing("report.md", "metrics.json", "details.json")
        metrics, details = write_outputs(result, folder.path, quick=quick, command=command)
        folder.complete()
    print_tables(metrics, details)
    for line in _filter_warnings(result, notes):
        typer.echo(f"warning: {line}", err=True)
    typer.echo(f"wrote {folder.path} ({result.timings['total_s']:.1f} s)")


def _filter_warnings(result: DemoResult, notes: FilterNotes) -> list[str]:
    """One line for the localization runs with low-overlap updates (the lost-track figure of
    docs/localization.md; their counts are in details.json), and the filters' other notes,
    each distinct text once."""
    distinct = [k for k, v in result.shared.items() if k == v]
    runs = [(key, run) for key in distinct for run in result.runs[key]]
    low = [(key, run) for key, run in runs if run.stats.low_overlap_updates]
    lines = []
    if low:
        shown = ", ".join(
            f"{key} seed {run.seed}: {run.stats.low_overlap_updates}" for key, run in low[:6]
        )
        more = f" and {len(low) - 6} more" if len(low) > 6 else ""
        threshold = result.config.localization.low_overlap_fraction
        lines.append(
            f"{len(low)} of the {len(runs)} localization runs had frames whose particles compared "
            f"under {threshold:.0%} of the local map with mapped cells (the drive leaving the "
            f"mapped area, or a lost filter; frames per run: {shown}{more}); "
            "details.json has every run's filter counters"
        )
    return lines + notes.lines(1, skip=("low_overlap",))
