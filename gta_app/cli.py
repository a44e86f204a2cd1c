"""The `gta-app` command line: one Typer app; each command does one job end to end."""

from __future__ import annotations

import typer

from gta_app import __version__

app = typer.Typer(
    name="gta-app",
    help="Run and steer the GTA-VLA policy on an AgileX Piper arm (or its simulated cell).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"gta-app {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """gta-app: guide, think, act."""
