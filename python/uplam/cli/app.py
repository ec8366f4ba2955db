"""Root of the ``uplam`` CLI."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Annotated, Any

import typer

from uplam import __version__
from uplam.cli import (
    config_cmd,
    demo_cmd,
    infer_cmd,
    localize_cmd,
    map_cmd,
    simulate_cmd,
    train_cmd,
)
from uplam.cli.interrupts import exit_status, handle_sigterm, interruptible

app = typer.Typer(
    name="uplam",
    help="Uncertainty-aware panoptic BEV mapping and particle-filter localization (uPLAM).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def reflowed_help(docstring: str | None) -> str | None:
    """A command's docstring with each paragraph on one line, so that ``--help`` wraps it
    at the terminal's width (typer's rich help keeps the source's line breaks)."""
    if docstring is None:
        return None
    paragraphs = inspect.cleandoc(docstring).split("\n\n")
    return "\n\n".join(" ".join(p.split()) for p in paragraphs)


def _add_command(name: str, command: Callable[..., Any]) -> None:
    app.command(name, help=reflowed_help(command.__doc__))(interruptible(command))


app.add_typer(config_cmd.app, name="config")
_add_command("simulate", simulate_cmd.simulate)
_add_command("localize", localize_cmd.localize)
_add_command("map", map_cmd.map_command)
_add_command("demo", demo_cmd.demo)
_add_command("train", train_cmd.train)
_add_command("infer", infer_cmd.infer)


def _version_callback(value: bool) -> None:
    if not value:
        return
    try:
        from uplam import _core
    except ImportError as exc:
        typer.echo(
            f"uplam {__version__}: the compiled extension uplam._core does not import ({exc}).\n"
            "Reinstall the package (pip install --force-reinstall uplam, or from a source tree: "
            "pip install -e .) so that the Rust extension is built for this Python.",
            err=True,
        )
        raise typer.Exit(code=1) from None
    if _core.__version__ != __version__:
        typer.echo(
            f"uplam {__version__}: the compiled extension {_core.__file__} is version "
            f"{_core.__version__}, built from another source; reinstall the package "
            "(pip install -e . in a source tree).",
            err=True,
        )
        raise typer.Exit(code=1)
    typer.echo(f"uplam {__version__} (core {_core.__version__}, extension {_core.__file__})")
    raise typer.Exit()


@app.callback()
def root(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            callback=_version_callback,
            is_eager=True,
            help="Print the version and check the compiled extension.",
        ),
    ] = False,
) -> None:
    """uplam: maps with per-cell uncertainty, landmarks and particle-filter localization."""


def main() -> None:
    handle_sigterm()
    try:
        app()
    except KeyboardInterrupt as exc:  # while typer builds the commands, before any runs
        typer.echo("error: interrupted", err=True)
        raise SystemExit(exit_status(exc)) from None
