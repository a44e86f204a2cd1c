"""Recording teleoperated demonstrations: a leader arm commands the follower, the app listens.

With a Piper leader/follower pair on one bus, the leader streams the follower's control
cycle and the follower executes it and streams feedback. The app records what it hears and
never transmits: the follower driver runs `listen()`, the leader listener has no send path.
Each episode is one MCAP file (the recorder's default name in the output directory) with
both cameras, the follower's measured state (/robot/state, and its flange pose on /tf), the
leader's commands (/robot/command), every raw CAN frame (/can/rx) and the events, under
episode metadata of kind "demonstration" with that episode's task.

Between episodes the console reads one word per line (it works over a pipe):
`keep`, `discard` (the file is removed), `redo` (removed, and the same task is recorded
again), `quit` (keep this one and stop), `task TEXT` (the task of the next episodes).
End of input counts as `quit`. Typing the decision is also the operator's "ready": the
next episode starts right after it, so reset the scene first.

In the simulated cell a scripted expert plays the leader (drivers.sim_expert) and picks up
the scene object the task names (and, for "... next to the NAME" or "... beside the NAME",
puts it down on a free spot beside that object), so the whole path runs without hardware. Each take is set
out anew from the seed (take k: the layout of seed + k - 1, with the task's object in it)
and its layout goes into the episode metadata.
"""

from __future__ import annotations

import dataclasses
import re
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import Camera
from drivers.camera_model import CameraModel
from drivers.piper.arm import PiperArm, state_on_status_frame
from drivers.piper.leader import PiperLeader
from gta_app.config import AppConfig, ConfigError
from gta_app.recording.writer import Recorder, default_recording_path
from gta_app.runtime.cell import camera_models, realsense_cameras, scene_layout, scene_objects, staged
from gta_app.runtime.pumps import FramePump
from gta_app.runtime.stop_signals import SIGNAL_WHAT, StopSignal, signal_of
from gta_core import names
from gta_core.clock import wall_ns
from gta_core.messages import ArmState, CanFrame, Event, JointCommand

DEMONSTRATION_KIND = "demonstration"
DECISIONS = ("keep", "discard", "redo", "quit")
PROMPT = "keep / discard / redo / quit, or task TEXT for the next episodes"
HEALTH_PERIOD_S = 0.1
LEADER_STALE_S = 0.25


class DemonstrationError(RuntimeError):
    """The demonstration session cannot go on; the message says why."""


def place_anchor(task: str, names: Sequence[str]) -> str | None:
    """The object a task puts its object down next to ("... and put it next to the blue cup",
    "... beside the green block"), the longest name that fits; None for a task that only picks."""
    text = " ".join(task.lower().split())
    found = [n for n in names if re.search(rf"\b(?:next to|beside) the {re.escape(n.lower())}(?![\w-])", text)]
    return max(found, key=len) if found else None


def target_object(task: str, names: Sequence[str]) -> str:
    """The scene object a task picks: the longest object name found in it as whole words
    ("pick up the second red cup" names "second red cup", not "red cup"), not counting the
    one it is put down next to."""
    text = " ".join(task.lower().split())
    anchor = place_anchor(task, names)
    if anchor is not None:
        text = re.sub(rf"\b(?:next to|beside) the {re.escape(anchor.lower())}(?![\w-])", " ", text)
    found = [n for n in names if re.search(rf"(?<![\w-]){re.escape(n.lower())}(?![\w-])", text)]
    if not found:
        raise ValueError(f"task {task!r} names no object of the simulated scene; objects: {', '.join(names)}")
    return max(found, key=len)


class EpisodeSink:
    """Routes what the cell hears (CAN frames, follower states, leader commands, events) into
    the recorder of the episode being recorded, and drops it between episodes. Called from
    driver threads."""

    def __init__(self) -> None:
        self.recorder: Recorder | None = None
        self.events: list[Event] = []
        self.states = 0

    def follower_tap(self, follower: Callable[[], PiperArm]) -> Callable[[CanFrame], None]:
        """A PiperArm tap recording the follower's state once per feedback cycle."""
        return state_on_status_frame(follower, self.state)

    def state(self, state: ArmState | None) -> None:
        recorder = self.recorder
        if recorder is None or state is None:
            return
        self.states += recorder.record_state(state)
        if state.flange_pose is not None:
            recorder.record_transform(names.BASE_FRAME, names.FLANGE_FRAME, state.flange_pose, state.stamp_ns)

    def can(self, frame: CanFrame) -> None:
        recorder = self.recorder
        if recorder is not None:
            recorder.record_can(frame)

    def command(self, command: JointCommand) -> None:
        recorder = self.recorder
        if recorder is not None:
            recorder.record_command(command)

    def event(self, event: Event) -> None:
        recorder = self.recorder
        if recorder is not None:
            self.events.append(event)
            recorder.record_event(event)


@dataclass
class DemonstrationCell:
    """A follower to listen to, the leader's command stream, the cameras and their models."""

    follower: PiperArm
    leader: PiperLeader
    cameras: dict[str, Camera]
    models: dict[str, CameraModel]
    kind: str  # "sim" or "hardware"
    where: str  # interface:channel
    start: Callable[[], None]
    stop: Callable[[], None]
    check_task: Callable[[str], None] = lambda task: None  # raises ValueError for a task the cell cannot do
    set_scene: Callable[[str, int], dict[str, Any]] = lambda task, index: {}  # sim: lay out take `index`; its metadata
    begin_episode: Callable[[str], None] = lambda task: None  # sim: reset the scene, the expert starts
    still_demonstrating: Callable[[], bool] = lambda: False


def sim_demonstration_cell(config: AppConfig, sink: EpisodeSink, *, seed: int = 0) -> DemonstrationCell:
    """The simulated cell with the scripted expert as the leader arm on its virtual bus."""
    from drivers.sim_cell import SimCell
    from drivers.sim_expert import SimExpert, plan_pick
    from drivers.sim_layout import spots_beside
    from drivers.sim_scene import TABLE_EXTENT_M

    first = scene_layout(config, seed)
    models = camera_models(config)
    sim = SimCell(
        models, first.objects, table_height_m=config.scene.table_height_m, on_event=sink.event, seed=seed,
        appearance=first.appearance, q0=np.array(first.start_q_rad),
        tap=sink.follower_tap(lambda: sim.arm),
        fps={name: float(cam.fps) for name, cam in config.cameras.items()},
        speed_percent=config.arm.speed_percent, gripper_effort_nm=config.arm.gripper_effort_nm,
        fk_variant=config.arm.fk_variant,
    )
    expert = SimExpert(
        sim.channel, sim.scene, sim.firmware.true_state, speed_percent=config.arm.speed_percent,
        gripper_effort_nm=config.arm.gripper_effort_nm, fk_variant=config.arm.fk_variant,
    )
    leader = PiperLeader("virtual", sim.channel, tap=sink.can, on_command=sink.command)
    timeout = config.arm.connect_timeout_s
    start, stop = staged([
        (lambda: sim.start(connect_timeout=timeout, listen_only=True), sim.stop),
        (expert.start, expert.stop),
        (lambda: leader.start(timeout=timeout), leader.close),
    ])
    names = [o.name for o in scene_objects(config)]

    def check_task(task: str) -> None:
        target = target_object(task, names)
        if place_anchor(task, names) == target:
            raise ValueError(f"task {task!r} puts the {target} next to itself")

    place: dict[str, tuple[float, float] | None] = {}

    def set_scene(task: str, index: int) -> dict[str, Any]:
        """Take `index` (from 1) is laid out by seed + index - 1, always with the task's objects;
        its start pose is where the arm is (the first take's is the drawn one)."""
        target, anchor = target_object(task, names), place_anchor(task, names)
        layout = scene_layout(config, seed + index - 1, include=(target,) + ((anchor,) if anchor else ()))
        sim.scene.relayout(layout.objects, layout.appearance)
        q_now = np.array(sim.firmware.true_state()[0])
        start = tuple(float(q) for q in q_now)
        metadata: dict[str, Any] = {"layout": dataclasses.replace(layout, start_q_rad=start).as_metadata()}
        place[task] = None if anchor is None else reachable_spot(layout, target, anchor, q_now)
        if anchor is not None:
            metadata["place"] = {"next_to": anchor, "x_m": place[task][0], "y_m": place[task][1]}
        return metadata

    def reachable_spot(layout: Any, target: str, anchor: str, q_now: np.ndarray) -> tuple[float, float]:
        random = config.scene.random
        area = (random.area_x_m, random.area_y_m) if random is not None else TABLE_EXTENT_M
        obj = layout.named(target)
        for spot in spots_beside(layout.named(anchor), obj, layout.objects, gap_m=random.min_gap_m if random else 0.04,
                                 area=area):
            try:
                plan_pick(obj, config.scene.table_height_m, q_now, config.arm.fk_variant, place_at=spot)
            except ValueError:
                continue
            return spot
        raise ValueError(f"no free spot next to the {anchor} that the arm reaches with the {target}")

    def begin_episode(task: str) -> None:
        expert.demonstrate(target_object(task, names), place_at=place.get(task))

    return DemonstrationCell(
        follower=sim.arm, leader=leader, cameras=dict(sim.cameras), models=models, kind="sim",
        where=f"virtual:{sim.channel}", start=start, stop=stop,
        check_task=check_task, set_scene=set_scene,
        begin_episode=begin_episode, still_demonstrating=expert.busy,
    )


def hardware_demonstration_cell(config: AppConfig, sink: EpisodeSink) -> DemonstrationCell:
    """The follower Piper and the leader arm on the setup's CAN bus, and the RealSense cameras."""
    if config.arm.driver != "piper":
        raise ConfigError(f"[arm] driver is {config.arm.driver!r}: without --sim the setup must use driver = \"piper\"")
    arm = config.arm
    follower = PiperArm(interface=arm.interface, channel=arm.channel, speed_percent=arm.speed_percent,
                        gripper_effort_nm=arm.gripper_effort_nm, tap=sink.follower_tap(lambda: follower))
    leader = PiperLeader(arm.interface, arm.channel, tap=sink.can, on_command=sink.command)
    cameras = realsense_cameras(config, sink.event)
    start, stop = staged([
        (lambda: follower.listen(timeout=arm.connect_timeout_s), follower.close),
        (lambda: leader.start(timeout=arm.connect_timeout_s), leader.close),
        *((camera.start, camera.stop) for camera in cameras.values()),
    ])
    return DemonstrationCell(follower, leader, cameras, camera_models(config), "hardware",
                             f"{arm.interface}:{arm.channel}", start, stop)


class _HealthWatch:
    """Events when the follower's faults change or the leader falls silent or comes back."""

    def __init__(self, cell: DemonstrationCell, sink: EpisodeSink) -> None:
        self.cell, self.sink = cell, sink
        self.faults: tuple[str, ...] = ()
        self.leader_silent = False

    def check(self) -> None:
        state = self.cell.follower.state()
        faults = () if state is None else state.faults
        if faults != self.faults:
            self.faults = faults
            self.sink.event(Event(wall_ns(), "fault" if faults else "resume",
                                  f"follower faults: {', '.join(faults)}" if faults else "follower faults cleared"))
        command = self.cell.leader.latest()
        silent = command is None or wall_ns() - command.stamp_ns > LEADER_STALE_S * 1e9
        if silent != self.leader_silent:
            self.leader_silent = silent
            self.sink.event(Event(wall_ns(), "fault" if silent else "resume",
                                  f"leader arm silent for over {LEADER_STALE_S:g} s" if silent else "leader arm streaming again"))


@dataclass
class Episode:
    """One recorded episode, before the operator's decision."""

    path: Path
    task: str
    duration_s: float
    states: int
    frames: int
    dropped: int
    events: list[Event] = field(default_factory=list)

    @property
    def succeeded(self) -> bool:
        return any(e.kind == "success" for e in self.events)


@dataclass(frozen=True)
class RecordOptions:
    """What every episode of a session shares."""

    output_dir: Path
    duration_s: float
    jpeg_quality: int = 85
    flush_interval_s: float = 1.0
    queue_size: int = 50_000
    metadata: dict[str, Any] = field(default_factory=dict)


def record_episode(cell: DemonstrationCell, sink: EpisodeSink, task: str, index: int, options: RecordOptions) -> Episode:
    """Record one episode of `task` for `options.duration_s` (Ctrl-C ends it early)."""
    path = default_recording_path(options.output_dir, task)
    metadata = {
        **options.metadata, "task": task, "kind": DEMONSTRATION_KIND, "episode": index, "source": cell.kind,
        "bus": cell.where, "duration_s": options.duration_s,
    }
    try:
        metadata |= cell.set_scene(task, index)
    except ValueError as exc:
        raise DemonstrationError(f"cannot record {task!r}: {exc}") from None
    recorder = Recorder(path, metadata, jpeg_quality=options.jpeg_quality, flush_interval_s=options.flush_interval_s,
                        queue_size=options.queue_size, cameras=tuple(cell.cameras))
    for model in cell.models.values():
        recorder.record_calibration(model)
    pumps = [FramePump(camera, recorder.record_frame) for camera in cell.cameras.values()]
    health = _HealthWatch(cell, sink)
    sink.events = []
    sink.states = 0
    sink.recorder = recorder
    started = time.monotonic()
    reason = f"duration of {options.duration_s:g} s reached"
    stopped: StopSignal | None = None
    try:
        sink.event(Event(wall_ns(), "episode_start", f"demonstration {index}: {task!r} on the {cell.kind} cell"))
        for pump in pumps:
            pump.start()
        try:
            cell.begin_episode(task)
        except ValueError as exc:
            raise DemonstrationError(f"cannot record {task!r}: {exc}") from None
        try:
            while (left := options.duration_s - (time.monotonic() - started)) > 0:
                time.sleep(min(left, HEALTH_PERIOD_S))
                health.check()
        except KeyboardInterrupt as exc:  # Ctrl-C ends the take; SIGTERM and SIGHUP also the session
            reason = f"ended early ({SIGNAL_WHAT[signal_of(exc)]})"
            stopped = exc if isinstance(exc, StopSignal) else None
        if cell.still_demonstrating():
            reason += "; the scripted demonstration was still running"
        sink.event(Event(wall_ns(), "episode_end", reason))
        if stopped is not None:
            raise stopped  # after the recording is closed below, with its end event
    except DemonstrationError:
        _close(pumps, sink, recorder)
        path.unlink(missing_ok=True)
        raise
    finally:
        _close(pumps, sink, recorder)
    return Episode(path, task, time.monotonic() - started, sink.states, sum(p.frames for p in pumps),
                   recorder.stats().total_dropped, list(sink.events))


def _close(pumps: Sequence[FramePump], sink: EpisodeSink, recorder: Recorder) -> None:
    """Stop feeding the recorder and finish its file; idempotent."""
    sink.recorder = None
    for pump in pumps:
        pump.stop()
    recorder.close()


def remove_episode(episode: Episode) -> None:
    """A discarded episode leaves no trace."""
    episode.path.unlink(missing_ok=True)


def run_session(
    cell: DemonstrationCell,
    sink: EpisodeSink,
    *,
    task: str,
    episodes: int,
    options: RecordOptions,
    lines: Iterator[str],
    say: Callable[[str], None],
) -> list[Path]:
    """Record until `episodes` are kept or the operator quits; returns the kept files.
    `lines` are the operator's console lines (a closed console counts as quit)."""
    cell.check_task(task)
    kept: list[Path] = []
    attempt = 0
    next_task = task
    episode_task = task
    while len(kept) < episodes:
        attempt += 1
        say(f"episode {len(kept) + 1}/{episodes} (take {attempt}): {episode_task!r}, recording {options.duration_s:g} s ...")
        episode = record_episode(cell, sink, episode_task, attempt, options)
        outcome = "lifted the object" if episode.succeeded else "no success event" if cell.kind == "sim" else ""
        say(f"recorded {episode.path.name}: {episode.duration_s:.1f} s, {episode.states} states, {episode.frames} frames"
            + (f", {outcome}" if outcome else "")
            + (f"; WARNING: the recorder dropped {episode.dropped} messages (see its /events)" if episode.dropped else ""))
        decision, next_task = _decide(cell, next_task, lines, say)
        if decision == "redo":
            remove_episode(episode)
            say(f"removed {episode.path.name}; recording {episode_task!r} again")
            continue
        if decision == "discard":
            remove_episode(episode)
            say(f"removed {episode.path.name}")
        else:
            kept.append(episode.path)
            say(f"kept {episode.path}")
        if decision == "quit":
            break
        episode_task = next_task
    say(f"{len(kept)} demonstration(s) kept in {options.output_dir}")
    return kept


def _decide(cell: DemonstrationCell, next_task: str, lines: Iterator[str], say: Callable[[str], None]) -> tuple[str, str]:
    """Read console lines until a decision; `task TEXT` lines change the next task."""
    while True:
        say(PROMPT)
        try:
            line = next(lines)
        except (StopIteration, KeyboardInterrupt) as exc:
            if isinstance(exc, StopSignal):
                raise
            say("console closed: keeping this episode and stopping")
            return "quit", next_task
        word, _, rest = line.strip().partition(" ")
        word = word.lower()
        if word in DECISIONS and not rest.strip():
            return word, next_task
        if word == "task":
            text = rest.strip()
            if not text:
                say("task needs the new task text, e.g. task pick up the blue cup")
                continue
            try:
                cell.check_task(text)
            except ValueError as exc:
                say(f"task unchanged: {exc}")
                continue
            next_task = text
            say(f"next episodes: {next_task!r}")
            continue
        if word:
            say(f"unknown command {line.strip()!r}; type keep, discard, redo, quit or task TEXT")
