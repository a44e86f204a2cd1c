"""The `gta-app` command line: one Typer app; each command does one job end to end."""

# Each command imports its work inside itself: torch, cv2, rerun, the drivers and the policy
# load only for the command that runs, so `gta-app --help` and `run --help` start at once.

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from typer.core import TyperGroup

from gta_app import __version__
from gta_app.console_commands import HELP_TEXT
from gta_app.lerobot_format import LeRobotUnavailable
from gta_app.runtime.stop_signals import SIGNAL_EXIT, SIGNAL_WHAT, StopSignal, raise_stop, set_signals
from gta_core.exit_codes import EXIT_FAILED, EXIT_HARDWARE, EXIT_INTERRUPTED, EXIT_RECORDING, EXIT_USAGE, SUMMARY
from gta_core.names import CELL_FAULTS, PRIMARY

if TYPE_CHECKING:
    from gta_app.config import AppConfig
    from gta_app.runtime.web.listener import WebListener

class OneLineErrors(TyperGroup):
    """Argument errors as one line like every other error (`error: ...`, exit 2), not a box."""

    def main(self, *args, standalone_mode: bool = True, **kwargs):  # type: ignore[override]
        try:
            result = super().main(*args, standalone_mode=False, **kwargs)
            code = result if isinstance(result, int) else 0
        except typer.TyperException as exc:  # the parser's usage errors
            ctx = getattr(exc, "ctx", None)
            message = exc.format_message()
            if ctx is not None and message == ctx.get_help():  # `gta-app` alone: the help is the answer
                typer.echo(message, err=True)
            else:
                where = f" (see {ctx.command_path} --help)" if ctx is not None else ""
                typer.echo(f"error: {message[:1].lower()}{message[1:].rstrip('.')}{where}", err=True)
            code = exc.exit_code
        except typer.Abort:
            typer.echo("error: input ended before an answer was given", err=True)
            code = EXIT_FAILED
        if standalone_mode:
            sys.exit(code)
        return code


app = typer.Typer(
    name="gta-app",
    help="Run and steer the GTA-VLA policy on an AgileX Piper arm (or its simulated cell).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain help: wrapped to the terminal, nothing cut
    cls=OneLineErrors,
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


TRAIN_LOG_EVERY_S = 10.0  # seconds between the plain progress lines `train` writes when stdout is no terminal
QUIET_RANK_EXIT_DELAY_S = 3.0  # how long a rank other than 0 waits before exiting on an error rank 0 reports
CONFIG_OPTION = typer.Option(None, "--config", "-c", help="Setup TOML (default: the simulated cell, calibration/setups/sim.toml).")
SET_OPTION = typer.Option([], "--set", metavar="KEY=VALUE", help="Override a setup value, e.g. control.rate_hz=100.")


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
        raise typer.Exit(EXIT_FAILED)


def load_setup(path: Path | None, overrides: dict | None = None):
    """The validated setup, or exit code 2 with the one message that says what is wrong."""
    from gta_app.config import ConfigError, load_config

    try:
        return load_config(path, overrides)
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_USAGE) from None


@app.command()
def inspect(
    file: Path = typer.Argument(..., help="Recording (.mcap), finished or truncated."),
    gap_ms: float = typer.Option(500.0, "--gap-ms", help="Report every gap between messages of a topic above this."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Also print the episode metadata (the whole setup)."),
    as_json: bool = typer.Option(False, "--json", help="Print everything found as one JSON object instead."),
) -> None:
    """What happened (task, source, start, duration, how it ended, events, rates against the setup's), then
    per-topic counts, rates and gaps of a recording."""
    from gta_app.recording.inspect import inspect_recording, print_report, report_json
    from gta_app.recording.reader import RecordingError

    try:
        report = inspect_recording(file, gap_threshold_s=gap_ms / 1000.0)
    except (OSError, RecordingError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_USAGE) from None
    if as_json:
        typer.echo(json.dumps(report_json(report), indent=2))
    else:
        print_report(report, verbose=verbose)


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
        raise typer.Exit(EXIT_USAGE) from None
    cut = report.truncation
    where = "nothing was cut off" if cut is None else f"cut at byte {cut.offset} of {cut.file_size} ({cut.reason})"
    skipped = "".join(f"; skipped the corrupt chunk at byte {c.offset} ({c.reason})" for c in report.skipped)
    typer.echo(f"wrote {output}: {report.messages} messages on {len(report.per_topic)} topics, "
               f"{report.metadata} metadata, {report.attachments} attachments; {where}{skipped}")


def _run_help() -> str:
    """`run --help`: what it does, the console's commands and the exit codes (plain strings:
    the console itself is not imported to print help)."""
    commands = "\n".join(f"  {line}" for line in HELP_TEXT.splitlines())
    codes = "\n".join(f"  {code:<12}{what}" for code, what in SUMMARY)
    return ("Run one episode: reason, act and record, steered by typed guidance on stdin.\n\n"
            f"\b\nWhile it runs, type one command per line:\n{commands}\n\n\b\nExit codes:\n{codes}")


@app.command(help=_run_help())
def run(
    task: str | None = typer.Option(None, "--task", "-t", help="What the robot should do, e.g. \"pick the red cup\" (required but with --replay, which takes the recording's)."),
    config: Path | None = CONFIG_OPTION,
    sim: bool = typer.Option(False, "--sim/--no-sim", show_default=False, help="Run on the simulated cell (simulated Piper on a virtual CAN bus, rendered cameras)."),
    replay: Path | None = typer.Option(None, "--replay", help="Run the whole app on a recording through the replay drivers."),
    checkpoint: Path | None = typer.Option(None, "--checkpoint", help="GTA-VLA checkpoint directory (default: on the simulated cell the shipped simulated-cell checkpoint, else the built-in tiny model)."),
    base_model: Path | None = typer.Option(None, "--base-model", help="Local Qwen3-VL base-model directory (tokenizer, preprocessor)."),
    tiny: bool = typer.Option(False, "--tiny", help="Run the built-in tiny random model (meaningless actions: for tests of the pipeline)."),
    duration: float | None = typer.Option(None, "--duration", min=0.1, help="End the episode cleanly after this many seconds."),
    record: Path | None = typer.Option(None, "--record", help="Recording path (default: recordings/<time>_<task>.mcap)."),
    no_record: bool = typer.Option(False, "--no-record", help="Do not record this episode."),
    viewer: str | None = typer.Option(None, "--viewer", help="none | spawn | web | PATH.rrd (default: the setup's viewer.sink)."),
    point: str | None = typer.Option(None, "--point", help="Affordance point X,Y in primary-image pixels."),
    box: str | None = typer.Option(None, "--box", help="Pick box X1,Y1,X2,Y2 in primary-image pixels."),
    place_box: str | None = typer.Option(None, "--place-box", help="Place box X1,Y1,X2,Y2 in primary-image pixels."),
    trace: str | None = typer.Option(None, "--trace", help="Gripper path \"X,Y;X,Y;...\" in primary-image pixels."),
    object_phrase: str | None = typer.Option(None, "--object", help="The phrase in the task that --box/--point refer to."),
    place_phrase: str | None = typer.Option(None, "--place", help="The phrase in the task that --place-box refers to."),
    seed: int | None = typer.Option(None, "--seed", help="Seed of the flow-matching noise and the simulated cell's layout (default: the setup's policy.seed)."),
    sim_fault: list[str] = typer.Option([], "--sim-fault", metavar="KIND@S", help="KIND[:CAMERA]@SECONDS: can-silence, camera-freeze[:primary|:wrist], reasoner-crash, actor-crash."),
    reasoner_device: str | None = typer.Option(None, "--reasoner-device", help="cpu, cuda:0, ... (default: the setup's)."),
    actor_device: str | None = typer.Option(None, "--actor-device", help="cpu, cuda:0, cuda:1, ... (default: the setup's)."),
    overrides: list[str] = SET_OPTION,
    console: str = typer.Option("terminal", "--console", help="terminal | web: web also serves a page with the live views to steer by pointer (click, drag, draw), beside the terminal console; `run` only, not `record`."),
    console_bind: str | None = typer.Option(None, "--console-bind", help="Address the web console listens on (default 127.0.0.1, loopback; any other is reachable from elsewhere, with a warning)."),
    console_port: int | None = typer.Option(None, "--console-port", min=0, max=65535, help="Port of the web console (default: a free one)."),
) -> None:
    """Run one episode: reason, act and record, steered by typed guidance on stdin (type `help`) or in a browser (--console web)."""
    from gta_app.config import ConfigError, parse_override
    from gta_app.guidance import GuidanceError, guidance_from_flags
    from gta_app.runtime.cell import parse_sim_fault
    from gta_app.runtime.session import RunOptions, Session
    from gta_app.sim_policy import with_sim_policy, without_checkpoint

    if sim and replay is not None:
        _usage("--sim and --replay exclude each other")
    if record is not None and no_record:
        _usage("--record and --no-record exclude each other")
    if replay is not None and not replay.is_file():
        _usage(f"--replay {replay}: no such recording")
    task = _task(task if task is not None else _recorded_task(replay))
    if tiny and checkpoint is not None:
        _usage("--tiny and --checkpoint exclude each other")
    try:
        values = dict(parse_override(text) for text in overrides)
        faults = tuple(parse_sim_fault(text) for text in sim_fault)
    except ConfigError as exc:
        _usage(str(exc))
    policy_flags = {"policy.checkpoint": checkpoint and str(checkpoint), "policy.base_model": base_model and str(base_model),
                    "policy.reasoner_device": reasoner_device, "policy.actor_device": actor_device, "policy.seed": seed}
    values |= {key: value for key, value in policy_flags.items() if value is not None}  # a flag not given keeps --set's
    setup = load_setup(config, values)
    source = "replay" if replay is not None else "sim" if sim or setup.arm.driver == "sim" else "hardware"
    if tiny:
        setup = without_checkpoint(setup)
    elif source == "sim":
        setup = with_sim_policy(setup)
    if faults and any(f.kind in CELL_FAULTS for f in faults) and source != "sim":
        _usage("--sim-fault can-silence/camera-freeze need the simulated cell (--sim)")
    primary = setup.cameras[PRIMARY]
    flags = {"point": point, "box": box, "place_box": place_box, "trace": trace,
             "object_phrase": object_phrase, "place_phrase": place_phrase}
    try:
        guidance = guidance_from_flags((primary.width, primary.height), task=task, **flags)
    except GuidanceError as exc:
        _usage(str(exc))
    typed = " ".join(f"--{k.replace('_phrase', '').replace('_', '-')} {v}" for k, v in flags.items() if v is not None)
    listener = _web_listener(console, console_bind, console_port)
    options = RunOptions(
        task=task, source=source, replay=replay, duration_s=duration, record=not no_record, record_path=record,
        viewer=viewer, guidance=guidance, guidance_flags=typed or None, seed=setup.policy.seed, faults=faults,
        web_console=listener,
    )
    try:
        code = Session(setup, options).run()
    finally:
        if listener is not None:
            listener.close()
    raise typer.Exit(code)


def _web_listener(console: str, bind: str | None, port: int | None) -> WebListener | None:
    """The bound socket of `--console web` (None for the terminal alone), or exit 2 saying why not."""
    from gta_app.runtime.web.listener import LOOPBACK, WebListener

    if console not in ("terminal", "web"):
        _usage(f"--console {console!r}: use terminal or web")
    if console == "terminal":
        if bind is not None or port is not None:
            _usage("--console-bind and --console-port need --console web")
        return None
    host = bind or LOOPBACK
    try:
        listener = WebListener.bind(host, port or 0)
    except OSError as exc:
        _usage(f"--console web: cannot listen on {host} port {port or 0}: {exc.strerror or exc}")
    if not listener.loopback:
        typer.echo(f"warning: the web console listens on {host}, not on loopback: whoever reaches port "
                   f"{listener.port} there with the page's URL can move the arm, and plain HTTP carries the URL's "
                   "token in the clear (an SSH tunnel to 127.0.0.1 does not)", err=True)
    return listener


def _usage(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(EXIT_USAGE)


def _recorded_task(replay: Path | None) -> str:
    """The task of the recording `--replay` names, when no --task is given; exit 2 without one."""
    from gta_app.recording.reader import RecordingError, open_recording

    if replay is None:
        _usage("--task is required (with --replay FILE the recording's task is taken)")
    try:
        with open_recording(replay) as recording:
            task = recording.metadata.get("task", "")
    except (OSError, RecordingError) as exc:
        _usage(f"--replay: {exc}")
    if not task.strip():
        _usage(f"--replay {replay}: the recording names no task; pass --task")
    return task


def _task(text: str) -> str:
    """--task stripped, or exit 2 when it is empty or holds a prompt token (the console's rule)."""
    from gta_app.guidance import GuidanceError, clean_task

    try:
        return clean_task(text, "--task")
    except GuidanceError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


@app.command()
def replay(
    file: Path = typer.Argument(..., help="Recording (.mcap), finished or truncated."),
    viewer: str | None = typer.Option(None, "--viewer", help="spawn | web | PATH.rrd (default: spawn when a display exists)."),
    speed: float | None = typer.Option(None, "--speed", min=0.0, help="Playback speed factor; 0 plays as fast as possible (default: 1 into a viewer, 0 into a PATH.rrd)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing PATH.rrd."),
) -> None:
    """Play a recording into the rerun viewer (at its recorded pace; into a file as fast as it can, with a
    progress bar): images, CoT overlays, guidance, joints, events."""
    from gta_app.recording.reader import RecordingError, open_recording
    from gta_app.viewer.playback import play
    from gta_app.viewer.process import ViewerError, has_display
    from gta_app.viewer.sink import Viewer

    if viewer is None:
        if not has_display():
            _usage("no display here for a viewer window: pass --viewer web or --viewer PATH.rrd")
        viewer = "spawn"
    if viewer == "none":
        _usage("--viewer none would show nothing; use spawn, web or PATH.rrd")
    to_file = viewer.endswith(".rrd")
    if to_file and Path(viewer).exists() and not force:
        _usage(f"--viewer {viewer} exists; pass --force to overwrite it, or name another file")
    speed = (0.0 if to_file else 1.0) if speed is None else speed
    try:
        recording = open_recording(file)
    except (OSError, RecordingError) as exc:
        _usage(str(exc))
    with recording:
        cut = recording.truncation
        if cut is not None:
            typer.echo(f"warning: {file} is truncated at byte {cut.offset} of {cut.file_size} ({cut.reason}); "
                       "playing what is readable", err=True)
        try:
            sink = Viewer(viewer, recording_name=file.name, lossless=True)
        except ViewerError as exc:
            _usage(str(exc))
        try:
            with _replay_progress(recording, enabled=to_file) as progress:
                report = play(recording, sink, speed=speed, progress=progress)
            sink.flush()
            if report.stopped:
                typer.echo(f"warning: reading stopped early ({report.stopped}); played what came before", err=True)
            counts = ", ".join(f"{topic} {n}" for topic, n in sorted(report.per_topic.items()))
            typer.echo(f"replayed {report.messages} messages in {report.wall_s:.1f} s into {viewer}: {counts}")
            if viewer == "web":
                typer.echo(f"serving {sink.url}; press Ctrl-C to stop")
                while True:
                    time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            sink.close()


@contextlib.contextmanager
def _replay_progress(recording, *, enabled: bool):
    """A progress bar over the recording's time span on a terminal's stderr, told each played
    message's log time; None when not `enabled` or off a terminal."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    start, end = recording.start_ns, recording.end_ns
    console = Console(stderr=True)
    if not enabled or start is None or end is None or not console.is_terminal:
        yield None
        return
    columns = (TextColumn("replaying"), BarColumn(), TextColumn("{task.completed:.1f} of {task.total:.1f} s"),
               TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task("replay", total=max((end - start) / 1e9, 1e-9))
        yield lambda stamp_ns: bar.update(task, completed=(stamp_ns - start) / 1e9)


@app.command()
def record(
    task: str = typer.Option(..., "--task", "-t", help="The task being demonstrated, e.g. \"pick up the red cup\"."),
    config: Path | None = CONFIG_OPTION,
    sim: bool = typer.Option(False, "--sim/--no-sim", show_default=False, help="Record in the simulated cell, a scripted expert playing the leader arm."),
    episodes: int = typer.Option(1, "--episodes", "-n", min=1, help="How many episodes to keep."),
    duration: float = typer.Option(30.0, "--duration", min=0.5, help="Seconds per episode (Ctrl-C ends one early)."),
    output_dir: Path | None = typer.Option(None, "--output-dir", "-o", help="Where episodes land (default: the setup's recording.directory)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the simulated cell: take k is laid out by seed + k - 1."),
    overrides: list[str] = SET_OPTION,
) -> None:
    """Record teleoperated demonstrations: a Piper leader arm drives the follower, the app only listens.

    After each episode type keep, discard, redo or quit (one word per line; `task TEXT` changes the task)."""
    from drivers.piper.arm import PiperConnectionError
    from drivers.piper.description import PiperDescription
    from drivers.piper.leader import LeaderSilentError
    from gta_app.config import ConfigError, parse_override
    from gta_app.demonstrations import DemonstrationError, EpisodeSink, RecordOptions, demonstration_cell, run_session
    from gta_app.recording.writer import RecorderError

    task = _task(task)
    try:
        values = dict(parse_override(text) for text in overrides)
    except ConfigError as exc:
        _usage(str(exc))
    setup = load_setup(config, values)
    if output_dir is not None and output_dir.exists() and not output_dir.is_dir():
        _usage(f"--output-dir {output_dir} is a file, not a folder")
    sink = EpisodeSink()
    try:
        cell, takes = demonstration_cell(setup, sink, sim=sim or setup.arm.driver == "sim", seed=seed)
        takes.check_task(task)
    except (ConfigError, ValueError) as exc:
        _usage(str(exc))
    except RuntimeError as exc:  # a camera library that cannot load
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_FAILED) from None
    rec = setup.recording
    options = RecordOptions(
        output_dir=output_dir or rec.directory, duration_s=duration, jpeg_quality=rec.jpeg_quality,
        flush_interval_s=rec.flush_interval_s, queue_size=rec.queue_size,
        metadata={"config": setup.model_dump(mode="json"), "seed": seed,
                  "serials": {name: cam.serial for name, cam in setup.cameras.items()}},
        robot=PiperDescription(setup.arm.fk_variant),
    )
    try:
        cell.start()
    except (PiperConnectionError, LeaderSilentError, ConnectionError, RuntimeError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_HARDWARE) from None
    installed = set_signals(raise_stop, (signal.SIGTERM, signal.SIGHUP))
    try:
        run_session(cell, takes, sink, task=task, episodes=episodes, options=options,
                    lines=iter(sys.stdin.readline, ""), say=typer.echo)
    except StopSignal as exc:
        typer.echo(f"stopped by {SIGNAL_WHAT[exc.signum]}: every episode recorded so far is closed and kept",
                   err=True)
        raise typer.Exit(SIGNAL_EXIT[exc.signum]) from None
    except (DemonstrationError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_FAILED) from None
    except RecorderError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_RECORDING) from None
    finally:
        set_signals(None, installed)
        cell.stop()


@app.command()
def export(
    recordings: list[Path] = typer.Argument(..., help="Recordings (.mcap) to export, one episode each."),
    format: str = typer.Option("gta-hdf5", "--format", "-f", help="gta-hdf5: the GTA-VLA piper_joint HDF5 layout; "
                               "lerobot: a LeRobotDataset v3 (needs the lerobot extra)."),
    output: Path = typer.Option(..., "--output", "-o", help="Directory for the episode files, meta and statistics."),
    compression: str = typer.Option("gzip", "--compression", help="gta-hdf5 image storage: gzip (any HDF5 reader), lzf (faster, h5py), none."),
    resize_short_side: int | None = typer.Option(
        None, "--resize-short-side", help="Train on views resized to NxN (bilinear; the meta's resize_short_side). "
        "Default: as recorded (640x480, 300 tokens), which is what gta-app feeds a checkpoint that records no size."),
    include_rollouts: bool = typer.Option(False, "--include-rollouts", help="Also export policy rollouts (`run` recordings), not only demonstrations."),
) -> None:
    """Export demonstrations for fine-tuning: 30 Hz HDF5 episodes plus the meta and q01/q99 statistics."""
    from gta_app.export import FORMATS, ExportError, export_gta_hdf5
    from gta_app.recording.reader import RecordingError

    if format == "lerobot":
        _export_lerobot(recordings, output, include_rollouts=include_rollouts, resize_short_side=resize_short_side)
        return
    if format not in FORMATS:
        _usage(f"--format {format!r}: supported formats: {', '.join((*FORMATS, 'lerobot'))}")
    try:
        report = export_gta_hdf5(recordings, output, compression=compression, resize_short_side=resize_short_side,
                                 include_rollouts=include_rollouts)
    except (ExportError, RecordingError, OSError) as exc:
        _usage(str(exc))
    for episode in report.episodes:
        kind = "" if episode.rollout_of is None else f" (a policy rollout of checkpoint {episode.rollout_of})"
        cot = ", chains of thought from the simulator" if episode.annotated else ""
        typer.echo(f"wrote {episode.output}: {episode.frames} frames at 30 Hz, {episode.instruction!r}{kind}{cot}")
        if episode.warning:
            typer.echo(f"warning: {episode.warning}", err=True)
    frames = report.joint_norm_stats["num_frames"]
    typer.echo(f"wrote {report.meta} and {report.stats}: joint_norm_stats over {frames} frames of "
               f"{len(report.episodes)} episode(s), in rad and m (/joint_states holds deg and m)")
    if resize_short_side is not None:
        typer.echo(f"views train at {resize_short_side}x{resize_short_side} (bilinear): train writes that into each "
                   "checkpoint, and run feeds it so")
    typer.echo(f"train on it: gta-app train {output} -o RUN")


def _export_lerobot(recordings: list[Path], output: Path, *, include_rollouts: bool, resize_short_side: int | None) -> None:
    from gta_app.export import ExportError
    from gta_app.export_lerobot import export_lerobot
    from gta_app.recording.reader import RecordingError

    if resize_short_side is not None:
        _usage("--resize-short-side is for --format gta-hdf5: a LeRobot dataset keeps the recorded image size")
    try:
        report = export_lerobot(recordings, output, include_rollouts=include_rollouts)
    except (ExportError, LeRobotUnavailable, RecordingError, OSError) as exc:
        _usage(str(exc))
    for episode in report.episodes:
        kind = "" if episode.rollout_of is None else f" (a policy rollout of checkpoint {episode.rollout_of})"
        tasks = "; ".join(map(repr, episode.tasks))
        typer.echo(f"episode {episode.index} from {episode.source}: {episode.frames} frames at {report.fps} fps, {tasks}{kind}")
    typer.echo(f"wrote the LeRobot dataset {report.root} ({report.repo_id!r}); load it with "
               f"LeRobotDataset({report.repo_id!r}, root={str(report.root)!r}) or train on it with gta-app train {report.root}")


@app.command()
def train(
    data: list[Path] = typer.Argument(None, help="`gta-app export` directories (or their piper_joint_meta.json) or local "
                                    "LeRobot v3 dataset directories to train on."),
    layouts: int | None = typer.Option(None, "--layouts", help="Instead of DATA: pretrain the reasoner alone (CoT only) on N "
                                       "layouts of the simulated cell, rendered offline with guidance and look-alikes."),
    sim_demos: int | None = typer.Option(None, "--sim-demos", help="Instead of DATA: train on N demonstrations of the "
                                         "simulated cell's scripted expert, planned and rendered offline (look-alikes, "
                                         "guidance, corrections part-way)."),
    output: Path = typer.Option(..., "--output", "-o", help="Run directory: base-model/, ckpt-<step>/ and train.json."),
    steps: int = typer.Option(3000, "--steps", help="Optimizer steps in all (with --resume: up to this many)."),
    batch_size: int = typer.Option(4, "--batch-size", help="Samples per step."),
    lr: float = typer.Option(1e-3, "--lr", help="Peak learning rate (AdamW; linear warm-up, cosine decay to a tenth)."),
    save_every: int = typer.Option(500, "--save-every", help="Write a checkpoint every N steps (and at the end)."),
    seed: int = typer.Option(0, "--seed", help="Seeds the initial weights, sample order, augmentation and noise."),
    resize_short_side: int | None = typer.Option(
        None, "--resize-short-side", help="Train on views resized to NxN (bilinear; recorded in the checkpoint). "
        "Default: the export meta's resize_short_side."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in DIR from its newest checkpoint."),
    decoded_cot: float = typer.Option(0.0, "--decoded-cot", min=0.0, max=1.0, help="Scheduled sampling: on this share "
                                      "of the action samples the head reads the reasoner's own greedy CoT, as at run "
                                      "time, instead of the true one."),
    init: Path | None = typer.Option(None, "--init", help="Start from the weights of another run's checkpoint (RUN/ckpt-N, "
                                     "e.g. of --layouts pretraining); the config and statistics stay this run's."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when present), cpu or cuda."),
    threads: int | None = typer.Option(None, "--threads", help="CPU threads for torch (default: torch's; 1 is "
                                        "fastest on a machine shared with other work)."),
    lerobot_map: list[str] = typer.Option([], "--lerobot-map", help="LeRobot datasets: ROLE=VALUE, repeatable: "
                                          "primary=FEATURE, wrist=FEATURE (the cameras), state=FEATURE (6 joints and "
                                          "the gripper), units=JOINT,GRIPPER (rad|deg,m|mm; default: the feature's "
                                          "units, else rad,m). Defaults: `export --format lerobot`'s names."),
    config: Path | None = CONFIG_OPTION,
) -> None:
    """Train the policy on exported demonstrations: CoT cross-entropy plus flow matching, as the reference does.
    Under `torchrun --nproc-per-node N -m gta_app train ...` it trains data-parallel (--batch-size is the global batch)."""
    import torch
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from gta_app.policy.checkpoint import CheckpointError
    from gta_app.training.data import DataError, TrainingData
    from gta_app.training.distributed import LaunchError, from_environment
    from gta_app.training.layouts import LayoutData
    from gta_app.training.lerobot_data import LeRobotKeys
    from gta_app.training.loop import NUM_ACTIONS, RUN_FILE, TrainError, TrainSettings, check_run_dir, train as train_run
    from gta_app.training.sim_demos import SimDemoData

    try:
        ranks = from_environment()
    except LaunchError as exc:
        _usage(str(exc))

    def usage(message: str) -> None:
        """Rank 0 says what is wrong (every rank finds the same); the others exit with the same code a
        moment later, as torchrun stops every process once one has exited."""
        if ranks.writer:
            _usage(message)
        time.sleep(QUIET_RANK_EXIT_DELAY_S)
        raise typer.Exit(EXIT_USAGE)

    if [bool(data), layouts is not None, sim_demos is not None].count(True) != 1:
        usage("give DATA (exports or LeRobot datasets), --layouts N or --sim-demos N, one of the three")
    if min(steps, batch_size, save_every, *(n for n in (layouts, sim_demos) if n is not None)) < 1 or not lr > 0:
        usage("--steps, --batch-size, --save-every, --layouts, --sim-demos and --lr must be positive")
    if output.exists() and (output / RUN_FILE).is_file() != resume:
        usage(f"{output} holds a run: pass --resume to continue it, or choose another -o" if not resume
               else f"{output} holds no run to resume")
    if threads is not None:
        if threads < 1:
            usage("--threads must be at least 1")
        torch.set_num_threads(threads)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = ranks.device(device)
    except LaunchError as exc:
        _usage(f"rank {ranks.rank}: {exc}")  # this rank's own device: every rank says it
    try:
        dataset: TrainingData | LayoutData | SimDemoData
        if layouts is not None:
            dataset = LayoutData(load_setup(config, {}), layouts, NUM_ACTIONS)
        elif sim_demos is not None:
            dataset = SimDemoData(load_setup(config, {}), sim_demos, NUM_ACTIONS)
        else:
            dataset = TrainingData(data, num_actions=NUM_ACTIONS, lerobot_keys=LeRobotKeys.parse(lerobot_map))
        settings = TrainSettings(steps=steps, batch_size=batch_size, lr=lr, save_every=save_every, seed=seed,
                                 decoded_cot=decoded_cot,
                                 init=None if init is None else str(init.resolve()))
        side = resize_short_side if resize_short_side is not None else dataset.resize_short_side
        ranks.check_batch(batch_size, len(dataset))
        check_run_dir(output, dataset, settings, side)
        processes = f" on {ranks.world} processes" if ranks.world > 1 else ""
        cot = "" if dataset.has_cot else " (no chains of thought: actions only, use_cot_training off)"
        what = (f"{len(dataset)} rendered layouts (the reasoner alone, CoT only)" if isinstance(dataset, LayoutData)
                else f"{len(dataset)} samples of {len(dataset.episodes)} episode(s){cot}")
        if ranks.writer:
            typer.echo(f"training on {what}, {device}{processes}")
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("loss {task.fields[loss]} (cot {task.fields[cot]}, action {task.fields[action]})"),
                   TextColumn("{task.fields[rate]} steps/s"), TimeRemainingColumn())
        interactive = sys.stdout.isatty()  # a log file gets a plain line every TRAIN_LOG_EVERY_S instead
        printed_at: list[float] = []  # when the last plain line was written
        ranks.start(device)
        with Progress(*columns, disable=not interactive or not ranks.writer) as progress:
            bar = progress.add_task("train", total=steps, loss="-", cot="-", action="-", rate="-")

            def on_step(p) -> None:
                if not ranks.writer:
                    return
                task = progress.tasks[0]
                if task.completed == 0 and p.step > 1:  # resumed: the rate counts from here
                    progress.reset(bar, total=steps, completed=p.step - 1)
                rate = f"{task.speed:.2f}" if task.speed else "-"
                progress.update(bar, completed=p.step, loss=f"{p.losses['loss']:.3f}", cot=f"{p.losses['cot_loss']:.3f}",
                                action=f"{p.losses['action_loss']:.3f}", rate=rate)
                due = not printed_at or time.monotonic() - printed_at[-1] >= TRAIN_LOG_EVERY_S or p.step == steps
                if not interactive and due:
                    printed_at[:] = [time.monotonic()]
                    typer.echo(f"step {p.step}/{steps}: loss {p.losses['loss']:.3f} (cot {p.losses['cot_loss']:.3f}, "
                               f"action {p.losses['action_loss']:.3f}), {rate} steps/s")

            last = train_run(dataset, output, settings, resize_short_side=side, device=device, on_step=on_step,
                             ranks=ranks)
    except (DataError, TrainError, CheckpointError, OSError, LaunchError, LeRobotUnavailable) as exc:
        usage(str(exc))
    finally:
        ranks.stop()
    if ranks.writer:
        typer.echo(f"wrote {last}; run it with --checkpoint {last} --base-model {output / 'base-model'}")


@app.command("eval")
def eval_command(
    scenario: str = typer.Option("default", "--scenario", help="default | pick-each | two-red-cups."),
    episodes: int = typer.Option(10, "--episodes", "-n", min=1, help="Episodes per policy, on seeds S .. S+N-1."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the first episode's layout."),
    guidance: str = typer.Option("none", "--guidance", help="none | box | point | trace (on the intended object, up front) | typed-box (typed on the console mid-episode)."),
    policy: list[str] = typer.Option([], "--policy", help="checkpoint | tiny | expert, one row each (repeat it); default: checkpoint."),
    checkpoint: Path | None = typer.Option(None, "--checkpoint", help="GTA-VLA checkpoint directory (default: the shipped simulated-cell checkpoint)."),
    base_model: Path | None = typer.Option(None, "--base-model", help="Local Qwen3-VL base-model directory."),
    duration: float = typer.Option(30.0, "--duration", min=0.5, help="Longest episode, seconds (it ends at once when judged)."),
    typed_at: float = typer.Option(3.0, "--typed-at", min=0.0, help="With --guidance typed-box: seconds into the episode."),
    timing: str = typer.Option("simulated", "--timing", help="simulated (the same answer on any machine, models paced by --latency) | real (the whole app on the wall clock)."),
    jobs: int = typer.Option(1, "--jobs", "-j", help="On simulated time: episodes run side by side, each in a process of its own (e.g. the number of cores)."),
    latency: list[str] = typer.Option([], "--latency", help="On simulated time: when each model's result appears, reasoner=S,actor=S, paper (0.5 and 0.1 s, the default) or measured:RECORDING (a real run's medians); repeat it for a row each."),
    offline: bool = typer.Option(False, "--offline", help="No session: one thought per layout's rendered primary view, its pick box scored against the truth, unguided and with each guidance kind on a twin (the checkpoint row only; --scenario, --guidance and the timing options do not apply)."),
    json_path: Path | None = typer.Option(None, "--json", help="Write the results here (default: OUTPUT_DIR/eval.json)."),
    output_dir: Path | None = typer.Option(None, "--output-dir", "-o", help="Recordings, logs, contact sheets (default: recording.directory/eval-<time>-<scenario>)."),
    config: Path | None = CONFIG_OPTION,
    overrides: list[str] = SET_OPTION,
) -> None:
    """Evaluate policies on seeded simulated layouts: N episodes of the whole app each, judged from the simulator's truth."""
    from rich.console import Console

    from gta_app.config import ConfigError, parse_override
    from gta_app.eval.evaluation import Timing, evaluate, row_name
    from gta_app.eval.report import results_json, results_table, write_json
    from gta_app.eval.scenarios import GUIDANCE_MODES, SCENARIOS
    from gta_app.eval.sheet import contact_sheet
    from gta_app.runtime.simulated import Latency, parse_latency

    if scenario not in SCENARIOS:
        _usage(f"--scenario {scenario!r}: scenarios are {', '.join(SCENARIOS)}")
    if guidance not in GUIDANCE_MODES:
        _usage(f"--guidance {guidance!r}: use one of {', '.join(GUIDANCE_MODES)}")
    policies = policy or ["checkpoint"]
    try:
        values = dict(parse_override(text) for text in overrides)
        latencies = tuple(parse_latency(text) for text in latency)
        timings = Timing(timing, latencies or ((Latency(),) if timing == "simulated" else ()))
    except ConfigError as exc:
        _usage(str(exc))
    values |= {k: str(v) for k, v in (("policy.checkpoint", checkpoint), ("policy.base_model", base_model)) if v is not None}
    setup = load_setup(config, values)
    if offline:
        if policies != ["checkpoint"]:
            _usage("--offline scores a checkpoint's thoughts: leave out --policy")
        _offline_eval(setup, episodes, seed, json_path or (output_dir / "eval.json" if output_dir else None))
        return
    folder = output_dir or setup.recording.directory / f"eval-{time.strftime('%Y%m%d-%H%M%S')}-{scenario}"
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        _usage(f"--output-dir {folder} is not an empty folder; the episodes' recordings need one")
    try:
        rows, interrupted = evaluate(setup, scenario=scenario, episodes=episodes, seed=seed, guidance=guidance,
                                     policies=policies, duration_s=duration, typed_at_s=typed_at, output_dir=folder,
                                     say=typer.echo, timing=timings, jobs=jobs)
    except ConfigError as exc:
        _usage(str(exc))
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        raise typer.Exit(EXIT_INTERRUPTED) from None
    if not rows:
        raise typer.Exit(EXIT_INTERRUPTED)
    for row in rows:
        contact_sheet(row, folder / f"{row_name(row.policy, row.latency, len(timings.rows()))}-contact-sheet.png")
    target = json_path or folder / "eval.json"
    write_json(target, results_json(scenario, guidance, seed, rows))
    Console().print(results_table(scenario, guidance, rows))
    typer.echo(f"recordings and contact sheets in {folder}; results in {target}")
    if interrupted:
        raise typer.Exit(EXIT_INTERRUPTED)


def _offline_eval(setup: AppConfig, episodes: int, seed: int, json_path: Path | None) -> None:
    """`eval --offline`: the grounding check, its figures printed and written as JSON."""
    from rich.console import Console

    from gta_app.config import ConfigError
    from gta_app.eval.evaluation import load_models
    from gta_app.eval.offline import offline_check, offline_summary, offline_table
    from gta_app.eval.report import write_json
    from gta_app.sim_policy import with_sim_policy

    setup = with_sim_policy(setup)
    try:
        policy = load_models(setup, ["checkpoint"], seed, typer.echo)["checkpoint"]
        thoughts = offline_check(setup, policy, episodes=episodes, seed=seed, say=typer.echo)
    except ConfigError as exc:
        _usage(str(exc))
    summary = offline_summary(thoughts)
    Console().print(offline_table(summary, checkpoint=str(setup.policy.checkpoint)))
    target = json_path or setup.recording.directory / f"eval-{time.strftime('%Y%m%d-%H%M%S')}-offline.json"
    write_json(target, {"seed": seed, "episodes": episodes, "checkpoint": str(setup.policy.checkpoint),
                        "offline": summary, "thoughts": [t.as_json() for t in thoughts]})
    typer.echo(f"results in {target}")


def entry() -> None:
    """The console script: the command runs, then the process ends without native teardown.

    Every command has closed its recordings and released the arm by the time it returns;
    what is left is torch's library teardown, which alone takes seconds on a busy machine
    and would make Ctrl-C feel hung.
    """
    try:
        app(prog_name="gta-app")
        code = 0
    except SystemExit as done:
        code = done.code if isinstance(done.code, int) else 0 if done.code is None else 1
        if isinstance(done.code, str):
            print(done.code, file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


@app.command()
def calibrate(
    camera: str | None = typer.Option(None, "--camera", help="Required (but for --board-image): primary (eye-to-hand: board on the flange) or wrist (eye-in-hand: board on the table)."),
    config: Path | None = CONFIG_OPTION,
    output: Path | None = typer.Option(None, "--output", "-o", help="Write a calibrated copy of the setup here (a new file) instead of updating --config (default for the shipped setup: ./sim-calibrated.toml)."),
    sim: bool = typer.Option(False, "--sim/--no-sim", show_default=False, help="Calibrate in the simulated cell, whatever the setup's drivers (a simulated setup, as the shipped one, always does); the board is drawn into its camera views."),
    views: int = typer.Option(12, "--views", "-n", min=5, max=40, help="How many views to capture."),
    poses: str = typer.Option("auto", "--poses", help="auto: the arm drives itself through planned poses; teach: you move it by hand."),
    yes: bool = typer.Option(False, "--yes", "-y", help="Do not ask before each automatic move (needed when stdin is not a terminal; the simulated cell never asks)."),
    max_speed: float = typer.Option(0.3, "--max-speed", min=0.05, max=1.5, help="Joint speed limit of automatic moves, rad/s."),
    squares: str = typer.Option("7x5", "--squares", help="Board squares, across x down."),
    square_mm: float = typer.Option(35.0, "--square-mm", help="Measured side of a printed square, mm."),
    marker_mm: float = typer.Option(26.0, "--marker-mm", help="Measured side of a printed marker, mm."),
    dictionary: str = typer.Option("DICT_4X4_50", "--dictionary", help="ArUco dictionary of the markers."),
    legacy_pattern: bool = typer.Option(False, "--legacy-pattern", help="The board was made by OpenCV < 4.6 (or a generator that follows it)."),
    board_image: Path | None = typer.Option(None, "--board-image", help="Only write the board as a PNG that prints at true size (300 dpi), then exit."),
) -> None:
    """Find a camera's pose by hand-eye calibration from views of a ChArUco board, and write it into
    the setup (cameras.<name>.calibration, with the date and residuals), or a calibrated copy of it."""
    from calibration.capture import MotionError
    from calibration.handeye import CalibrationError
    from drivers.piper.arm import PiperConnectionError
    from gta_app.calibrate import TerminalOperator, board_spec, calibration_request, plan_line, report, run_calibration
    from gta_app.config import ConfigError

    try:
        spec = board_spec(squares, square_mm, marker_mm, dictionary, legacy_pattern)
    except ConfigError as exc:
        _usage(str(exc))
    if board_image is not None:
        _write_board_image(board_image, spec)
        return
    setup = load_setup(config)
    try:
        request = calibration_request(setup, spec, camera=camera, config=config, output=output, sim=sim, views=views,
                                      poses=poses, max_speed=max_speed, asks=not yes, interactive=sys.stdin.isatty())
    except ConfigError as exc:
        _usage(str(exc))
    typer.echo(plan_line(request))
    try:
        result, model = run_calibration(request, setup, TerminalOperator(yes or request.sim))
    except PiperConnectionError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(EXIT_HARDWARE) from None
    except (CalibrationError, MotionError, RuntimeError) as exc:
        typer.echo(f"error: {exc or type(exc).__name__}; nothing was written", err=True)
        raise typer.Exit(EXIT_FAILED) from None
    for line in report(result, model, request):
        typer.echo(line)


def _write_board_image(path: Path, spec) -> None:
    """`calibrate --board-image`: the board as a PNG that prints at true size."""
    from calibration.charuco import write_printable

    try:
        width_mm, height_mm = write_printable(path, spec)
    except (OSError, ValueError) as exc:
        _usage(f"--board-image {path}: {exc}")
    typer.echo(f"wrote {path}: {spec.describe()}; it prints "
               f"{width_mm:.0f} x {height_mm:.0f} mm at 100 %: measure a printed square and pass --square-mm")
