"""One episode: wiring and lifecycle of everything `gta-app run` starts.

Start in dependency order (the source checked and the viewer opened; the policy loaded and
warmed up before anything live; then the recording, the cell and its pumps, the workers, the
control loop and the console), supervise until the duration ends, the operator quits or a
stop signal arrives, then stop in reverse. Whatever happens, the arm is left holding (never
disabled) and the recording is closed with its `episode_end` event.

The recorder, the viewer, the console and any probe are `Subscriber`s: the session hands one
fan-out of them to every producer, so each message is delivered once to all of them.

SIGINT (Ctrl-C), SIGTERM (`kill`, systemd) and SIGHUP (a closed terminal or SSH session) all
stop the same way; the exit code says which: 128 + the signal number (130, 143, 129).
"""

from __future__ import annotations

import dataclasses
import functools
import gc
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import torch

from drivers.camera import FRAMES_KEPT
from drivers.piper.description import PiperDescription
from drivers.piper.kinematics import PiperModel, inverse_kinematics
from drivers.sim.layout import Layout
from gta_app.config import AppConfig, ConfigError
from gta_app.guidance import GuidanceError, clean_task
from gta_app.guidance_json import parsed_guidance
from gta_app.policy.contract import RuntimePolicy
from gta_app.policy.prompt import directive, directive_holder
from gta_app.recording.subscriber import RecorderSubscriber
from gta_app.recording.topics import ROLLOUT_KIND
from gta_app.recording.writer import Recorder, default_recording_path
from gta_app.runtime.cell import Cell, SimFault, hardware_cell, replay_cell, sim_cell
from gta_app.runtime.console import Console, Status, Terminal, collect_status, print_line
from gta_app.runtime.control import ControlLoop, ControlStats
from gta_app.runtime.pumps import FramePump, StatePump, StateTap
from gta_app.runtime.safety import SafetyFilter, Watchdogs, safety_limits
from gta_app.runtime.stop_signals import STOP_SIGNALS, SIGNAL_EXIT, SIGNAL_WHAT, raise_stop, set_signals, signal_of
from gta_app.runtime.workers import ActorWorker, ReasonerWorker
from gta_app.scene import scene_layout
from gta_core import clock
from gta_core.clock import monotonic, wall_ns
from gta_core.exit_codes import (
    EXIT_FAILED,
    EXIT_HARDWARE,
    EXIT_OK,
    EXIT_RECORDING,
    EXIT_USAGE,
)
from gta_core.messages import Event, Guidance, GuidanceEvent
from gta_core.names import CAMERA_FREEZE, CAMERA_ROLES, PRIMARY, WORKER_FAULTS
from gta_core.slots import ReasoningCache
from gta_core.subscribers import Subscriber, Subscribers

if TYPE_CHECKING:
    from gta_app.policy.policy import Policy
    from gta_app.runtime.web.listener import WebListener
    from gta_app.viewer.sink import Viewer

FIRST_FRAME_TIMEOUT_S = 5.0
SUPERVISE_S = 0.05  # how often the session looks at the duration, the recording and the cell
HOLD_SETTLE_S = 0.1  # ticks of holding before the control loop ends, so the last command is the hold


class HardwareUnreachable(RuntimeError):
    """The arm or a camera could not be brought up at start (exit code 3)."""


@dataclass(frozen=True)
class RunOptions:
    """What `gta-app run` was asked to do, beyond the setup file."""

    task: str
    source: str = "sim"  # sim | replay | hardware
    replay: Path | None = None
    duration_s: float | None = None
    record: bool = True
    record_path: Path | None = None
    viewer: str | None = None
    guidance: Guidance = Guidance()
    guidance_flags: str | None = None  # the up-front flags as typed, for /operator/guidance
    seed: int = 0
    faults: tuple[SimFault, ...] = ()
    layout: Layout | None = None  # the simulated scene (default: the layout of `seed`)
    web_console: WebListener | None = None  # `--console web`: serve the page there beside the terminal


def safety_filter(config: AppConfig) -> SafetyFilter:
    return SafetyFilter(safety_limits(config.limits), Watchdogs.from_config(config.watchdog))


def actor_ik(config: AppConfig) -> Callable[[np.ndarray, np.ndarray], np.ndarray | None]:
    """IK for ee6d chunks with the arm's own kinematics (`arm.fk_variant`): the poses the model
    predicts are in the frame the arm reports its flange in."""
    return functools.partial(inverse_kinematics, variant=config.arm.fk_variant)


def control_summary(stats: ControlStats) -> str:
    """The control loop's timing over the episode, for its last event."""
    pe = stats.period_error_us
    return (f"control loop: {stats.ticks} ticks, wake-up lateness p50 {pe['p50'] / 1e3:.2f} / p99 {pe['p99'] / 1e3:.2f}"
            f" / max {pe['max'] / 1e3:.2f} ms, {stats.missed_deadlines} deadlines missed")


def load_policy(config: AppConfig, seed: int, say: Callable[[str], None]) -> Policy:
    """The configured checkpoint, or the built-in tiny model with a loud note."""
    from gta_app.policy.policy import Policy  # lazy: transformers takes seconds to import

    p = config.policy
    dtype = None if p.dtype == "auto" else getattr(torch, p.dtype)
    if p.checkpoint is None:
        say("NOTE: no --checkpoint given: using the built-in tiny random model. Its actions are MEANINGLESS.")
        return Policy.tiny(seed, reasoner_device=p.reasoner_device, actor_device=p.actor_device, dtype=dtype,
                           speculative=p.speculative, image_size=p.image_size, image_filter=p.image_filter,
                           cuda_graphs=p.cuda_graphs, arm=PiperModel())
    if p.base_model is None:
        raise ConfigError("--checkpoint needs --base-model: the local Qwen3-VL directory with its tokenizer and preprocessor")
    return Policy.load(p.checkpoint, p.base_model, reasoner_device=p.reasoner_device,
                       actor_device=p.actor_device, dtype=dtype, seed=seed, speculative=p.speculative,
                       domain_id=p.domain_id, image_size=p.image_size, image_filter=p.image_filter,
                       cuda_graphs=p.cuda_graphs, arm=PiperModel())


def warm_up(policy: RuntimePolicy, image_size: tuple[int, int], task: str) -> None:
    """One reason + act on a blank view, so first-call costs (lazy imports, allocator growth,
    kernel selection) are paid before the arm and cameras are live."""
    from gta_app.policy.policy import warm_up_inputs  # lazy: transformers takes seconds to import

    primary, wrist, state = warm_up_inputs(image_size, PiperModel().rest_q)
    reasoning = policy.reason(primary, directive(task, Guidance(), image_size), version=0)
    policy.act(wrist, state, reasoning, primary_frame=primary)


class Session:
    """Runs one episode; `run()` returns the process exit code."""

    reads_console = True  # operator lines come from stdin (on simulated time: only from `console.handle_line`)

    def __init__(self, config: AppConfig, options: RunOptions, *, stdin: IO[Any] | None = None,
                 stdout: IO[str] | None = None, policy: RuntimePolicy | None = None) -> None:
        """`policy`: one to run instead of the setup's checkpoint (e.g. the evaluation's
        scripted expert)."""
        self.config = config
        self._given_policy = policy
        self.options = options
        self._stdin = stdin if stdin is not None else sys.stdin
        self._stdout = stdout if stdout is not None else sys.stdout
        self.terminal = Terminal(self._stdout)
        self._subscribers = Subscribers([self.terminal])
        self._quit = threading.Event()
        self._teardown: list[Callable[[], None]] = []
        self.recording_path: Path | None = None
        self.recording_failed = False  # the recording did not close cleanly: the run failed
        self.source_failed = False  # the replayed recording could not be read to its end
        self._supervising = False
        self._ended = False  # an episode_end event was sent
        self._started_s: float | None = None  # when the episode started (monotonic clock)

        primary = config.cameras["primary"]
        self.directives = directive_holder(options.task, options.guidance, image_size=(primary.width, primary.height))
        self.cache = ReasoningCache()
        # What `_start` brings up, in its order; None until then (or when a start failed first).
        self.viewer: Viewer | None = None
        self.policy: RuntimePolicy  # set by `_load_policy`: the setup's checkpoint or the one given
        self.recorder: Recorder | None = None
        self.cell: Cell | None = None
        self._pumps: list[FramePump] = []  # one per camera, once the cell runs
        self.control: ControlLoop | None = None
        self.reasoner: ReasonerWorker | None = None
        self.actor: ActorWorker | None = None

    def subscribe(self, subscriber: Subscriber) -> None:
        """Feed `subscriber` everything the episode produces (before `run`, for a whole episode)."""
        self._subscribers.subscribe(subscriber)

    def event(self, kind: str, message: str) -> None:
        if kind == "episode_end":
            self._ended = True
        self._subscribers.on_event(Event(wall_ns(), kind, message))

    # ---- lifecycle --------------------------------------------------------------------------

    def run(self) -> int:
        code = EXIT_OK
        stopped_by: signal.Signals | None = None
        failure: str | None = None
        installed = set_signals(raise_stop, (signal.SIGTERM, signal.SIGHUP))
        try:
            self._start()
            stopped_by = self._supervise()
        except KeyboardInterrupt as exc:
            stopped_by = signal_of(exc)
        except HardwareUnreachable as exc:
            print_line(f"error: {exc}", sys.stderr)
            code, failure = EXIT_HARDWARE, str(exc)
        except ConfigError as exc:
            print_line(f"error: {exc}", sys.stderr)
            code, failure = EXIT_USAGE, str(exc)
        finally:
            previous = set_signals(self._interrupt_during_stop, STOP_SIGNALS)
            try:
                self._stop(stopped_by, failure)
            finally:
                set_signals(None, previous)
                set_signals(None, installed)
        if code == EXIT_OK and self.recording_failed:
            return EXIT_RECORDING
        if code == EXIT_OK and self.source_failed:
            return EXIT_FAILED
        return SIGNAL_EXIT[stopped_by] if stopped_by is not None and code == EXIT_OK else code

    def _interrupt_during_stop(self, signum: int, frame: Any) -> None:
        print_line("still stopping: the arm is being left holding and the recording closed", sys.stderr)

    def _start(self) -> None:
        """Each step in turn; `_stop` undoes what was started, in reverse."""
        self._check_source()
        self._open_viewer()
        self._load_policy()
        self._warm_up_policy()
        self._open_recording()
        self.event("policy", f"checkpoint {self.policy.checkpoint_id}, action mode {self.policy.action_mode}")
        self._start_cell()
        self._start_pumps()
        self.control = self._control_loop()
        # The workers warm up (on CUDA: capture their graphs) on their own threads before the
        # control loop starts, so nothing is commanded or watched while the GIL is busy.
        self.start_workers()
        self._start_control()
        self._start_console()
        self._record_flags()
        self._begin_episode()

    def _check_source(self) -> None:
        """What can be checked of the source before anything loads."""
        opts = self.options
        if opts.replay is not None:
            self._check_replay(opts.replay)
        if opts.source == "sim":
            _ = self.sim_layout  # a seed or [scene.random] that cannot be laid out fails before anything loads

    def _load_policy(self) -> None:
        """The policy, checked against the task and the cameras. It loads before anything live
        starts: loading holds the GIL for seconds, which would starve the CAN and camera threads
        and trip every watchdog. It also loads before the recording opens, so a bad checkpoint
        leaves no file behind."""
        from gta_app.policy.checkpoint import CheckpointError  # lazy: transformers takes seconds to import

        config, opts, given = self.config, self.options, self._given_policy
        self.terminal.say(f"policy: {given.checkpoint_id}" if given is not None
                          else f"loading the policy ({config.policy.checkpoint or 'built-in tiny model'}) ...")
        try:
            clean_task(opts.task, "--task")
        except GuidanceError as exc:
            raise ConfigError(str(exc)) from None
        try:
            self.policy = given if given is not None else load_policy(config, opts.seed, self.terminal.say)
            self.policy.check_image_size(*self._image_size())
        except (CheckpointError, OSError) as exc:
            raise ConfigError(str(exc)) from exc
        problem = self.policy.instruction_problem(self.directives.current().instruction, self._image_size())
        if problem is not None:
            raise ConfigError(f"--task: {problem}")

    def _warm_up_policy(self) -> None:
        warm_up(self.policy, self._image_size(), self.options.task)
        # The loaded model leaves ~400k tracked objects: a full collection later would hold the
        # GIL for ~0.2 s and stall every thread at once. Freeze them out of the collector.
        gc.collect()
        gc.freeze()

    def _start_cell(self) -> None:
        """Bring the arm and the cameras up, adopt what the devices say of themselves and
        record the camera models."""
        try:
            self.cell = self.build_cell()
            self.cell.start()
        except (ConnectionError, TimeoutError, OSError, RuntimeError) as exc:
            raise HardwareUnreachable(str(exc)) from exc
        self._teardown.append(self.cell.stop)
        self._adopt_camera_intrinsics()
        if self.recorder is not None:
            for model in self.cell.models.values():
                self.recorder.record_calibration(model)

    def _start_pumps(self) -> None:
        """The cell's frames and states to the subscribers: on a live bus the states come from
        the CAN frames the cell already taps, a replayed arm is polled."""
        cell, subscribers = self.cell, self._subscribers
        assert cell is not None
        self._pumps = self._frame_pumps()
        pumps: list[FramePump | StatePump] = [*self._pumps]
        if cell.kind == "replay":
            pumps.append(StatePump(cell.arm, subscribers.on_state, self.config.control.rate_hz))
        else:
            subscribers.subscribe(StateTap(lambda: cell.arm, subscribers.on_state))
        self._teardown.append(self._report_missed)  # runs once every pump has stopped
        for pump in pumps:
            pump.start()
            self._teardown.append(pump.stop)

    def missed_frames(self) -> dict[str, int]:
        """Each camera's frames that never reached the subscribers so far (where any did not)."""
        return {pump.camera.name: pump.missed for pump in self._pumps if pump.missed}

    def _report_missed(self) -> None:
        """Say how many of each camera's frames never reached the subscribers."""
        for camera, missed in self.missed_frames().items():
            self.event("drop", f"camera {camera}: {missed} frames not recorded or shown "
                               f"(their pump fell more than {FRAMES_KEPT} frames behind)")

    def _frame_pumps(self) -> list[FramePump]:
        assert self.cell is not None
        return [FramePump(camera, self._subscribers.on_frame) for camera in self.cell.cameras.values()]

    def _control_loop(self) -> ControlLoop:
        assert self.cell is not None
        control = self.config.control
        return ControlLoop(
            self.cell.arm, safety_filter(self.config),
            rate_hz=control.rate_hz, blend_s=control.blend_s, ease_in_s=control.ease_in_s, execute_s=control.execute_s,
            realtime_priority=control.fifo_priority,
            gil_switch_interval_s=control.gil_switch_interval_s,
            cameras=list(self.cell.cameras.values()), reasoning=self.cache,
            epoch=lambda: self.directives.epoch, on_command=self._subscribers.on_command,
            on_event=self._subscribers.on_event,
        )

    def _start_control(self) -> None:
        assert self.control is not None
        self.control.start()
        self._teardown.append(self.control.stop)

    def _begin_episode(self) -> None:
        """Mark the start and time the simulated faults the workers do not inject themselves."""
        assert self.cell is not None
        self._started_s = monotonic()
        self.event("episode_start", f"task {self.options.task!r} on the {self.cell.kind} cell")
        for fault in self.options.faults:
            if fault.kind not in WORKER_FAULTS:
                self._schedule(fault.at_s, functools.partial(self._inject, fault))

    def _schedule(self, after_s: float, action: Callable[[], None]) -> None:
        """Run `action` `after_s` from now (cancelled if the session stops first)."""
        timer = threading.Timer(after_s, action)
        timer.daemon = True
        timer.start()
        self._teardown.append(timer.cancel)

    def _check_replay(self, path: Path) -> None:
        # lazy: only a replay reads a recording
        from gta_app.recording.reader import RecordingError
        from gta_app.recording.replay import check_replayable

        try:
            check_replayable(path, CAMERA_ROLES)
        except (OSError, RecordingError) as exc:
            raise ConfigError(f"--replay: {exc}") from exc

    def _adopt_camera_intrinsics(self) -> None:
        """Wait for each camera's first frame; where the device reports its own intrinsics
        (RealSense, a recording), they replace the setup file's. Primary frames of another
        size than the setup's are refused: the policy was checked, and the instruction is
        written, for the setup's."""
        assert self.cell is not None
        for name, camera in self.cell.cameras.items():
            frame = camera.wait_newer(0, FIRST_FRAME_TIMEOUT_S)
            if frame is None:
                raise HardwareUnreachable(f"camera {name}: no frame within {FIRST_FRAME_TIMEOUT_S:g} s of starting")
            if name == PRIMARY and frame.size != self._image_size():
                (w, h), (sw, sh) = frame.size, self._image_size()
                source = "the recording's" if self.cell.kind == "replay" else "its"
                raise ConfigError(f"camera {name}: {source} frames are {w}x{h} but the setup's are {sw}x{sh}; "
                                  f"set cameras.{name}.width = {w} and cameras.{name}.height = {h}")
            model = self.cell.models[name]
            if frame.intrinsics is not None and frame.intrinsics != model.intrinsics:
                self.cell.models[name] = dataclasses.replace(model, intrinsics=frame.intrinsics)
                k = frame.intrinsics
                self.event("calibration", f"camera {name}: intrinsics from the device "
                                          f"(fx {k.fx:.1f}, fy {k.fy:.1f}, cx {k.cx:.1f}, cy {k.cy:.1f})")

    def _inject(self, fault: SimFault) -> None:
        assert self.cell is not None
        self.cell.inject(fault)
        where = f" ({fault.camera})" if fault.kind == CAMERA_FREEZE else ""
        self.event("sim_fault", f"injected {fault.kind}{where} at {fault.at_s:g} s")

    def _open_recording(self) -> None:
        config, opts = self.config, self.options
        if not opts.record:
            return
        path = opts.record_path or default_recording_path(config.recording.directory, opts.task)
        metadata = self._metadata()
        try:
            self.recorder = Recorder(path, metadata, flush_interval_s=config.recording.flush_interval_s,
                                     jpeg_quality=config.recording.jpeg_quality, queue_size=config.recording.queue_size,
                                     robot=PiperDescription(config.arm.fk_variant))
        except (FileExistsError, OSError) as exc:
            raise ConfigError(f"cannot record to {path}: {exc}") from exc
        self.recording_path = path
        self._subscribers.subscribe(RecorderSubscriber(self.recorder, self._image_size()))
        self.terminal.say(f"recording to {path}")

    def _metadata(self) -> dict[str, Any]:
        """The recording's `episode` metadata."""
        config, opts = self.config, self.options
        return {
            "task": opts.task,
            "kind": ROLLOUT_KIND,
            "source": opts.source,
            "replay_of": str(opts.replay) if opts.replay else "",
            "config": config.model_dump(mode="json"),
            "checkpoint": (self.policy.checkpoint_id if self._given_policy is not None
                           else str(config.policy.checkpoint or "built-in tiny model")),
            "checkpoint_id": self.policy.checkpoint_id,
            "action_mode": self.policy.action_mode,
            "image_geometry": self.policy.geometry.as_metadata(),
            "execution": self.policy.execution,
            "timing": {"mode": "real"},
            "seed": opts.seed,
            "layout": self.sim_layout.as_metadata() if opts.source == "sim" else None,
            "serials": {name: cam.serial for name, cam in config.cameras.items()},
        }

    def _open_viewer(self) -> None:
        # lazy: rerun (a quarter second) loads when an episode starts, not with this module
        from gta_app.viewer.process import ViewerError
        from gta_app.viewer.sink import Viewer, ViewerSubscriber

        sink = self.options.viewer or self.config.viewer.sink
        try:
            self.viewer = Viewer(sink)
        except ViewerError as exc:
            raise ConfigError(f"viewer: {exc}") from exc
        if self.viewer.url:
            self.terminal.say(f"viewer: {self.viewer.url}")
        self._teardown.append(self.viewer.close)
        if self.viewer.enabled:
            self._subscribers.subscribe(ViewerSubscriber(self.viewer))

    def build_cell(self) -> Cell:
        """The cell of `options.source`. A hook: it runs once the policy is loaded, warmed up and
        frozen out of the collector and before anything live starts; simulated time builds its
        stepped cell here, a benchmark looks at the process first."""
        opts = self.options
        if opts.source == "sim":
            return sim_cell(self.config, tap=self._subscribers.on_can, on_event=self._subscribers.on_event,
                            seed=opts.seed, layout=self.sim_layout)
        if opts.source == "replay":
            assert opts.replay is not None
            return replay_cell(self.config, opts.replay)
        return hardware_cell(self.config, tap=self._subscribers.on_can, on_event=self._subscribers.on_event)

    @functools.cached_property
    def sim_layout(self) -> Layout:
        return self.options.layout or scene_layout(self.config, self.options.seed)

    def _image_size(self) -> tuple[int, int]:
        return self.directives.image_size

    def start_workers(self) -> None:
        """Each worker warms up on its own thread; the control loop starts once both are ready.

        One capture at a time (policy.CAPTURE_LOCK), the actor's first: then no reasoner work,
        its priming thought included, runs while the actor captures, and the actor waits idle
        for the first reasoning while the reasoner captures.

        A hook: simulated time steps the workers instead of threading them; an override that
        starts none sets `reasoner` and `actor` to what the console's status asks `stats()` of."""
        reasoner, actor = self._make_workers()
        for worker in (actor, reasoner):
            worker.start()
            self._teardown.append(worker.stop)
            worker.ready.wait()
        gc.collect()  # what the captures left behind, out of the collector too
        gc.freeze()

    def _make_workers(self) -> tuple[ReasonerWorker, ActorWorker]:
        assert self.cell is not None and self.control is not None
        crash = {f.kind: f.at_s for f in self.options.faults if f.kind in WORKER_FAULTS}
        p = self.config.policy
        self.reasoner = ReasonerWorker(
            self.policy, self.cell.cameras["primary"], self.directives, self.cache,
            on_reasoning=self._subscribers.on_reasoning, on_event=self._subscribers.on_event,
            num_threads=p.torch_threads,
            device=p.reasoner_device, crash_at_s=crash.get("reasoner-crash"),
            warm_up=lambda: self.policy.prepare_reasoner(self._image_size(), self.options.task),
            prime_s=FIRST_FRAME_TIMEOUT_S if self.policy.speculative else None,
        )
        ik = actor_ik(self.config) if self.policy.action_mode == "ee6d" else None
        self.actor = ActorWorker(
            self.policy, self.cell.cameras["wrist"], self.cell.arm, self.cache, self.control,
            epoch=lambda: self.directives.epoch, steps=p.flow_steps, ik=ik,
            gripper_open_m=self.config.limits.gripper_max_m, on_chunk=self._subscribers.on_chunk,
            on_event=self._subscribers.on_event,
            num_threads=p.torch_threads, device=p.actor_device, crash_at_s=crash.get("actor-crash"),
            primary_camera=self.cell.cameras["primary"] if self.policy.needs_primary_frame else None,
            warm_up=lambda: self.policy.prepare_actor(self._image_size(), steps=p.flow_steps),
            anchor_s=self.config.control.anchor_s,
        )
        self.policy.on_note = functools.partial(self.event, "policy")  # recompiles or fallbacks mid-run
        return self.reasoner, self.actor

    def _start_console(self) -> None:
        control, reasoner, actor = self.control, self.reasoner, self.actor
        assert control is not None and reasoner is not None and actor is not None

        def status() -> Status:
            return collect_status(self.directives, self.cache, control.stats, reasoner.stats, actor.stats,
                                  lambda: self._started_s, self.missed_frames)

        console = Console(
            self._stdin, self._stdout, self.directives,
            on_guidance_event=self._subscribers.on_guidance, on_hold=control.hold, on_resume=control.resume,
            on_quit=self._quit.set,
            status=status,
            check_instruction=lambda instruction: self.policy.instruction_problem(instruction, self._image_size()),
            transition_s=safety_filter(self.config).watchdogs.transition_limit_s,
        )
        self.terminal.console = console
        console.start(read=self.reads_console)
        self._teardown.append(console.stop)
        if self.options.web_console is not None:
            self._start_web_console(self.options.web_console, console, status)

    def _start_web_console(self, listener: WebListener, console: Console, status: Callable[[], Status]) -> None:
        """The browser console beside the terminal one: the same lines, through `console`."""
        from gta_app.runtime.web.server import WebConsole  # lazy: uvicorn loads only for --console web

        web = WebConsole(listener, console, self.directives, status)
        self._subscribers.subscribe(web.feed)
        try:
            web.start()
        except RuntimeError as exc:
            raise ConfigError(f"--console web: {exc}") from exc
        self._teardown.append(web.stop)
        self.terminal.say(f"web console: {web.url}")

    def _record_flags(self) -> None:
        """Up-front guidance flags are recorded like a typed line that was applied."""
        opts = self.options
        if opts.guidance_flags is None:
            return
        instruction = self.directives.current().instruction
        self._subscribers.on_guidance(GuidanceEvent(wall_ns(), opts.guidance_flags, parsed_guidance(opts.guidance),
                                                    True, None, instruction))
        self.terminal.say(f"guidance from flags: {instruction}")

    def _supervise(self) -> signal.Signals | None:
        """Wait for the end of the episode; the stop signal when one ended it."""
        deadline = None if self.options.duration_s is None else monotonic() + self.options.duration_s
        self._supervising = True
        try:
            while not self._wait(SUPERVISE_S):
                if deadline is not None and monotonic() >= deadline:
                    self.event("episode_end", f"duration of {self.options.duration_s:g} s reached")
                    return None
                if self.recorder is not None and self.recorder.error is not None:
                    self.event("fault", f"recording failed: {self.recorder.error}; stopping the episode")
                    return None
                ended = self.cell.ended() if self.cell is not None else None
                if ended is not None:
                    reason, self.source_failed = ended
                    self.event("fault" if self.source_failed else "episode_end", reason)
                    return None
        except KeyboardInterrupt as exc:
            signum = signal_of(exc)
            self.event("episode_end", f"interrupted ({SIGNAL_WHAT[signum]})")
            return signum
        self.event("episode_end", "operator quit")
        return None

    def _wait(self, seconds: float) -> bool:
        """Wait up to `seconds` for the operator to quit; whether they did."""
        return self._quit.wait(seconds)

    def _stop(self, stopped_by: signal.Signals | None, failure: str | None = None) -> None:
        """Reverse order of start; every step runs even if an earlier one fails."""
        if self.recorder is not None and not self._ended:  # e.g. a signal before supervising began
            why = (f"interrupted ({SIGNAL_WHAT[stopped_by]})" if stopped_by is not None
                   else f"failed: {failure}" if failure else "stopped")
            self.event("episode_end", why if self._supervising else f"{why} while starting")
        if self.control is not None:
            self.control.hold("episode ending")
            clock.sleep(HOLD_SETTLE_S)
            if self.control.ticks:
                self.event("control", control_summary(self.control.stats()))
        while self._teardown:
            step = self._teardown.pop()
            try:
                step()
            except Exception as exc:
                print_line(f"warning: while stopping, {getattr(step, '__qualname__', step)} failed: {exc}", sys.stderr)
        if self.recorder is not None:
            try:
                self.recorder.close()
            except Exception as exc:
                self.recording_failed = True
                print_line(f"error: the recording {self.recording_path} did not close cleanly: {exc}; "
                       f"run `gta-app recover` on it", sys.stderr)
            else:
                stats = self.recorder.stats()
                print_line(f"recorded {sum(stats.written.values())} messages to {self.recording_path}"
                       + (f" ({stats.total_dropped} dropped)" if stats.total_dropped else ""), self._stdout)

