"""The `gta-app` command line: one Typer app; each command does one job end to end."""

from __future__ import annotations

from pathlib import Path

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


CONFIG_OPTION = typer.Option(None, "--config", "-c", help="Setup TOML (default: the simulated cell, calibration/setups/sim.toml).")


@app.command()
def doctor(config: Path | None = CONFIG_OPTION) -> None:
    """Check Python, torch/CUDA, CAN interfaces, RealSense cameras and the setup file. Changes nothing."""
    from rich.console import Console
    from rich.table import Table

    from gta_app.doctor import run_checks

    findings = run_checks(config)
    table = Table("area", "item", "finding", "", title="gta-app doctor")
    for f in findings:
        table.add_row(f.area, f.item, f.detail, "[green]ok[/]" if f.ok else "[red]problem[/]")
    Console().print(table)
    if not all(f.ok for f in findings):
        raise typer.Exit(1)


def load_setup(path: Path | None, overrides: dict | None = None):
    """The validated setup, or exit code 2 with the one message that says what is wrong."""
    from gta_app.config import ConfigError, load_config

    try:
        return load_config(path, overrides)
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


@app.command()
def inspect(
    file: Path = typer.Argument(..., help="Recording (.mcap), finished or truncated."),
    gap_ms: float = typer.Option(500.0, "--gap-ms", help="Report every gap between messages of a topic above this."),
) -> None:
    """Duration, per-topic counts, rates and gaps, and the episode metadata of a recording."""
    from gta_app.recording.inspect import inspect_recording, print_report
    from gta_app.recording.reader import RecordingError

    try:
        report = inspect_recording(file, gap_threshold_s=gap_ms / 1000.0)
    except (OSError, RecordingError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    print_report(report)


@app.command()
def recover(
    source: Path = typer.Argument(..., help="Truncated recording (.mcap) whose writer died."),
    output: Path = typer.Option(..., "--output", "-o", help="New file to write; never overwritten."),
) -> None:
    """Rebuild a valid, indexed recording from every complete chunk of a truncated one."""
    from gta_app.recording.reader import RecordingError
    from gta_app.recording.reader import recover as recover_file

    try:
        report = recover_file(source, output)
    except (OSError, RecordingError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    cut = report.truncation
    where = "the source was complete" if cut is None else f"cut at byte {cut.offset} of {cut.file_size} ({cut.reason})"
    typer.echo(f"wrote {output}: {report.messages} messages on {len(report.per_topic)} topics, "
               f"{report.metadata} metadata, {report.attachments} attachments; {where}")
