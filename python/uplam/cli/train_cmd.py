"""``uplam train``: train the evidential panoptic network (needs the ``torch`` extra).

torch is imported only when the command runs, so the CLI starts without it.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from uplam.cli.options import ConfigFileOption, OverridesOption, os_error_text, refused
from uplam.config import ConfigError, load_config

if TYPE_CHECKING:
    from uplam.classes import ClassTaxonomy


def _needs_torch() -> None:
    try:
        import safetensors  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        typer.echo(
            f"error: uplam train needs the torch extra ({exc}); pip install 'uplam[torch]'",
            err=True,
        )
        raise typer.Exit(code=2) from None


def _check_mapillary_classes(taxonomy: ClassTaxonomy) -> None:
    """Refuse (status 2) a configuration whose classes the built-in Mapillary mapping does not
    cover: the command has no way to map Mapillary labels to other classes."""
    from uplam.perception.mapillary import MAPILLARY_V2_CLASS_IDS, mapillary_v2_lut

    try:
        mapillary_v2_lut(taxonomy)
    except ValueError:
        typer.echo(
            "error: --format mapillary-v2 maps Mapillary labels to the paper's classes ("
            f"{', '.join(MAPILLARY_V2_CLASS_IDS)}) only, by name; the configuration's classes "
            f"are {', '.join(taxonomy.names)}. For other classes train from Python: "
            "uplam.perception.training.train(config, MapillaryVistasV2(root, "
            "taxonomy=config.taxonomy(), class_ids={class name: [label ids]}), run_dir) "
            "(uplam.perception.mapillary; docs/perception-network.md)",
            err=True,
        )
        raise typer.Exit(code=2) from None


def train(
    data: Annotated[Path, typer.Option("--data", help="Training data folder.")],
    fmt: Annotated[
        str,
        typer.Option(
            "--format",
            help="mapillary-v2 (Mapillary Vistas v2.0 root) or synthetic (a synthetic-folder "
            "drive written by uplam simulate).",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Results root: runs go to OUT/<timestamp>.")],
    val_data: Annotated[
        Path | None,
        typer.Option(
            "--val-data",
            help="Validation data in the same format (default: mapillary-v2 uses its "
            "validation split; synthetic holds out the trailing training.val_fraction).",
        ),
    ] = None,
    config: ConfigFileOption = None,
    overrides: OverridesOption = None,
    device: Annotated[str, typer.Option("--device", help="cpu or cuda.")] = "cpu",
    resume: Annotated[
        Path | None,
        typer.Option("--resume", help="Continue from this checkpoint (with its .train file)."),
    ] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
) -> None:
    """Train the evidential panoptic segmentation network and write checkpoints."""
    try:
        cfg = load_config(config, overrides or [])
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from None
    _needs_torch()
    from uplam.data.dataset import check_taxonomy
    from uplam.io import create_run_dir, discard_run_dir
    from uplam.perception.inference import resolve_device
    from uplam.perception.training import FORMATS, open_training_source
    from uplam.perception.training import train as run_training

    if fmt not in FORMATS:
        typer.echo(f"error: --format: expected one of {', '.join(FORMATS)}, got {fmt!r}", err=True)
        raise typer.Exit(code=2)
    taxonomy = cfg.taxonomy()
    if fmt == "mapillary-v2":
        _check_mapillary_classes(taxonomy)
    try:
        source = open_training_source(data, fmt, "training", taxonomy)
        check_taxonomy(source, taxonomy, str(data))
        if val_data is not None:
            val = open_training_source(val_data, fmt, "validation", taxonomy)
            check_taxonomy(val, taxonomy, str(val_data))
        elif fmt == "mapillary-v2" and (data / "validation").is_dir():
            val = open_training_source(data, fmt, "validation", taxonomy)
        else:
            val = None
        if resume is not None:
            if not resume.is_file():
                raise FileNotFoundError(f"--resume: checkpoint not found: {resume}")
            # resolved before the new run folder moves OUT/latest away from the resumed run
            resume = resume.resolve()
        resolve_device(device)  # a bad or missing device fails before the run folder
        run_dir = create_run_dir(out)
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        raise refused(exc) from None
    typer.echo(f"run folder: {run_dir}")
    try:
        result = run_training(
            cfg, source, run_dir, val_source=val, device=device, resume=resume, progress=progress
        )
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        discard_run_dir(run_dir)
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=1) from None
    except OSError as exc:  # a full disk while writing a checkpoint
        discard_run_dir(run_dir)  # only if it is still empty
        typer.echo(f"error: {os_error_text(exc)}", err=True)
        raise typer.Exit(code=1) from None
    except KeyboardInterrupt as exc:
        # the run folder stays: its checkpoints resume the training
        discard_run_dir(run_dir)  # only if it is still empty
        resumable = run_dir / "checkpoints" / "last.safetensors"
        note = f"resume with uplam train ... --resume {resumable}" if resumable.is_file() else ""
        raise type(exc)(*([note] if note else [])) from None
    last = result.history[-1] if result.history else {}
    val_metrics = last.get("val", {}) if isinstance(last, dict) else {}
    typer.echo(
        f"trained {result.epochs_completed} epochs in {result.elapsed_s:.0f} s; "
        f"checkpoint {result.last_checkpoint}"
    )
    if val_metrics:
        typer.echo(
            f"validation: mIoU {val_metrics.get('miou')}, AUROC(u, wrong pixels) "
            f"{val_metrics.get('error_auroc')}, pixel uECE {val_metrics.get('pixel_uece')}"
        )
