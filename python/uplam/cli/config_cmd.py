"""``uplam config``: inspect the configuration."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from uplam.cli.options import ConfigFileOption, OverridesOption
from uplam.config import ConfigError, load_config

app = typer.Typer(help="Inspect the configuration.", no_args_is_help=True)


@app.command("dump")
def dump(
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Write to this file instead of stdout.")
    ] = None,
    config: ConfigFileOption = None,
    overrides: OverridesOption = None,
) -> None:
    """Write the full configuration (defaults, then --config, then --set) as YAML."""
    try:
        cfg = load_config(config, overrides or [])
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from None
    if out is None:
        typer.echo(cfg.to_yaml(), nl=False)
    else:
        try:
            cfg.save_yaml(out)
        except OSError as exc:
            where = exc.filename or out
            typer.echo(f"error: --out: {where}: {exc.strerror or exc}", err=True)
            raise typer.Exit(code=2) from None
        typer.echo(f"wrote {out}")
