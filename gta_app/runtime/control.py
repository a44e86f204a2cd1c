"""The fixed-rate control loop: the only writer of arm commands.

Every tick (on the absolute deadlines of its `LoopClock`, `runtime/tick_clock.py`, which
also holds the timing knobs and records each wake-up's lateness) the loop samples the
trajectory being executed at wall-clock "now", passes it through the safety filter and sends
it. A submitted chunk replaces the pending one (latest wins) and is started at the next tick
by blending from what is being executed over `blend_s`, once the chunk being executed has
run for `execute_s` (its execution horizon, as LeRobot's `n_action_steps` and real-time
chunking's; 0: at once); on start and after resume the first chunk eases in from the
measured pose over `ease_in_s` instead. A chunk's first steps are planned from a state its
policy saw, and a policy whose chunks start a little behind the arm undoes, chunk after
chunk, what the last one did: executed for its horizon, each chunk makes its progress. With nothing valid to
execute (no chunk, chunk exhausted, hold requested, watchdog tripped) the loop keeps
commanding the held pose: it never stops sending and never disables the motors.

A task or guidance change (a new epoch) is a planned transition: the loop stops the chunk it
is executing at once and holds its last command until the first chunk of the new epoch
arrives, then eases into it by itself. Nothing latches and no `go` is needed. The wait is
bounded by the transition watchdog (`Watchdogs.transition_limit_s`), which stands in
for the chunk watchdog meanwhile; the other watchdogs run throughout.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from drivers.base import Arm, Camera
from gta_app.runtime.safety import NO_CAUSES, Cause, SafetyFilter, Transition
from gta_app.runtime.tick_clock import LoopClock, period_error_us
from gta_app.runtime.trajectory import Blend, ChunkTrajectory, HoldTrajectory, Trajectory
from gta_core.clock import wall_ns
from gta_core.messages import ActionChunk, ArmState, Event, JointCommand
from gta_core.slots import ReasoningCache, ReasoningPace


@dataclass(frozen=True)
class ChunkInfo:
    """Where the loop is in the chunk it executes."""

    reasoning_version: int
    epoch: int
    source_stamp_ns: int
    length: int
    position: float  # fractional action index now
    start_delay_ms: float  # observation to start of execution: the latency the chunk absorbed


@dataclass(frozen=True)
class TransitionInfo:
    """The loop is holding for the first chunk of `epoch` after a task or guidance change."""

    epoch: int
    waited_s: float
    limit_s: float  # the transition watchdog's limit (0: not watched)


@dataclass(frozen=True)
class ControlStats:
    """A snapshot of the loop's health for the console, the viewer and benchmarks."""

    ticks: int
    missed_deadlines: int
    period_error_us: dict[str, float]  # p50, p90, p99, max: lateness of each wake-up
    holding: bool
    hold_reasons: tuple[str, ...]
    holds: int
    chunks_started: int
    chunks_skipped_epoch: int
    chunks_skipped_past: int
    chunks_rejected: int
    clamped_ticks: int
    active_chunk: ChunkInfo | None
    blending: bool
    errors: int = 0
    histogram: tuple[int, ...] = field(default=(), repr=False)
    transition: TransitionInfo | None = None
    transitions: int = 0


@dataclass(slots=True)
class LoopCounts:
    """What the loop counts as it runs (read by `ControlLoop.stats()`)."""

    ticks: int = 0  # commands sent
    holds: int = 0
    chunks_started: int = 0
    chunks_skipped_epoch: int = 0
    chunks_skipped_past: int = 0
    chunks_rejected: int = 0
    clamped_ticks: int = 0
    errors: int = 0
    transitions: int = 0


class ChunkInbox:
    """The newest submitted chunk (latest wins) and what the chunk watchdog and the epoch
    tracking need of all submissions. Written by the actor, taken by the loop thread."""

    __slots__ = ("pending", "newest_ns", "newest_epoch", "_lock")

    def __init__(self) -> None:
        self.pending: ActionChunk | None = None
        self.newest_ns: int | None = None  # source stamp of the newest chunk submitted
        self.newest_epoch = 0  # highest epoch of any chunk submitted
        self._lock = threading.Lock()  # take-and-clear must not lose a chunk submitted meanwhile

    def put(self, chunk: ActionChunk) -> None:
        with self._lock:
            self.newest_ns = chunk.source_stamp_ns
            self.newest_epoch = max(self.newest_epoch, chunk.epoch)
            self.pending = chunk

    def take(self) -> ActionChunk | None:
        with self._lock:
            chunk, self.pending = self.pending, None
        return chunk


class ControlLoop:
    """Executes action chunks on `arm` at `rate_hz` through `safety`; see the module docstring."""

    def __init__(
        self,
        arm: Arm,
        safety: SafetyFilter,
        *,
        rate_hz: float = 200.0,
        blend_s: float = 0.2,
        ease_in_s: float = 1.0,
        execute_s: float = 0.0,
        spin_s: float = 0.0005,
        realtime_priority: int | None = None,
        gil_switch_interval_s: float | None = None,
        cameras: Sequence[Camera] = (),
        reasoning: ReasoningCache | None = None,
        epoch: Callable[[], int] | None = None,
        on_command: Callable[[JointCommand], None] | None = None,
        on_event: Callable[[Event], None] | None = None,
    ) -> None:
        if rate_hz <= 0 or min(blend_s, ease_in_s, execute_s, spin_s) < 0:
            raise ValueError(
                f"rate_hz must be > 0 and blend_s, ease_in_s, execute_s, spin_s >= 0 "
                f"(got {rate_hz}, {blend_s}, {ease_in_s}, {execute_s}, {spin_s})"
            )
        self._arm, self._safety = arm, safety
        self.blend_s, self.ease_in_s, self.execute_s = blend_s, ease_in_s, execute_s
        self._clock = LoopClock(rate_hz, spin_s=spin_s, realtime_priority=realtime_priority,
                                gil_switch_interval_s=gil_switch_interval_s)
        self._counts = LoopCounts()
        self._inbox = ChunkInbox()
        # What the watchdogs read besides the arm, and where commands and events go.
        self._cameras, self._reasoning, self._epoch = tuple(cameras), reasoning, epoch
        self._on_command, self._on_event = on_command, on_event
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # What is executed: the trajectory sampled each tick, the chunk started in it, the last
        # two commands (swapped each tick, so a tick allocates no array).
        self._active: Trajectory | None = None
        self._chunk: ChunkTrajectory | None = None
        self._chunk_started_ns, self._ease_next, self._max_epoch = 0, True, 0
        self._previous, self._command = np.empty(7), np.empty(7)
        # Why the arm holds: the operator, latched watchdog trips, causes present now, a change of epoch.
        self._holding = False
        self._operator_hold: str | None = None
        self._resume_requested = False
        self._latched: dict[str, Cause] = {}
        self._causes: tuple[Cause, ...] = NO_CAUSES
        self._transition: Transition | None = None
        self._last_error: str | None = None  # the last tick failure reported: a repeat of it is not

    # ---- producer / operator side -------------------------------------------------------

    def submit(self, chunk: ActionChunk) -> None:
        """Offer a chunk; the newest one wins and is considered at the next tick. Never blocks."""
        self._inbox.put(chunk)

    def hold(self, reason: str) -> None:
        """Hold position until `resume()` (the operator's stop)."""
        self._operator_hold = reason
        self._emit("hold", f"holding: {reason}")

    def resume(self) -> bool:
        """Clear operator holds and watchdog trips if no cause is still present.

        Returns False (and says why in an event) while a watchdog or fault condition persists.
        When the loop is not holding there is nothing to resume and nothing changes.
        """
        causes = self._causes
        if causes:
            self._emit("watchdog", "resume refused: " + "; ".join(c.message for c in causes))
            return False
        self._operator_hold = None
        self._resume_requested = True
        return True

    @property
    def holding(self) -> bool:
        return self._holding

    @property
    def ticks(self) -> int:
        """Commands sent so far."""
        return self._counts.ticks

    # ---- lifecycle ----------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("control loop already started")
        self._stop.clear()
        self._clock.tighten()
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """End the thread; the arm keeps the last (held or in-progress) target it was sent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self._clock.relax()

    def _run(self) -> None:
        refused = self._clock.raise_priority()
        if refused is not None:
            self._emit("control", refused)
        self._clock.run(self.step, self._stop)

    # ---- one tick -----------------------------------------------------------------------

    def step(self, now_ns: int) -> None:
        """One control tick at wall time `now_ns` (the thread calls this; tests may too)."""
        try:
            self._step(now_ns)
        except Exception as error:  # a failing send or callback must not end the loop
            self._counts.errors += 1
            message = f"control tick failed: {type(error).__name__}: {error}"
            if message != self._last_error:
                self._last_error = message
                self._emit("fault", message)

    def _step(self, now_ns: int) -> None:
        state = self._arm.state()
        if self._active is None:
            if state is None:
                return  # no pose known yet: nothing safe to command
            self._ease_from(state)
        if self._resume_requested:
            self._resume_requested = False
            if self._holding and not self._causes:
                self._latched.clear()
                if state is not None:
                    self._ease_from(state)
                self._emit("resume", f"resumed; easing in from the measured pose over {self.ease_in_s:g} s")

        transition = self._track_transition(now_ns)
        causes = self._safety.check(now_ns, state, self._frame_stamps(), self._reasoning_pace(), self._inbox.newest_ns,
                                    transition)
        if causes:  # a cause that went away and came back is a new trip, and says so again
            present = {c.key for c in self._causes}
            for cause in causes:
                if cause.key not in present:
                    self._latched[cause.key] = cause
                    self._emit(cause.kind, cause.message)
        self._causes = causes

        if self._latched or self._operator_hold is not None:
            if not self._holding:
                self._enter_hold()
        else:
            self._holding = False
            if self._inbox.pending is not None and self._horizon_done(now_ns):
                pending = self._inbox.take()
                if pending is not None:
                    self._consider(pending, now_ns)
            if self._chunk is not None and now_ns > self._chunk.end_ns:
                self._chunk = None  # exhausted: hold where the trajectory ends (its final target)
                self._active = HoldTrajectory(self._active.settled(now_ns).sample(now_ns))

        active = self._active.settled(now_ns)
        self._active = active
        target = active.sample(now_ns)
        command, rejected = self._safety.limit(target, self._previous, self._clock.period_s, self._command)
        if rejected is not None:
            self._chunk = None
            self._active = HoldTrajectory(self._previous)
            self._emit("fault", rejected)
        elif not np.array_equal(command, target):
            self._counts.clamped_ticks += 1
        self._arm.command(command[:6], float(command[6]))
        self._previous, self._command = command, self._previous
        self._counts.ticks += 1
        if self._on_command is not None:
            self._on_command(JointCommand(stamp_ns=now_ns, q=command[:6].copy(), gripper_m=float(command[6])))

    def _track_transition(self, now_ns: int) -> Transition | None:
        """Begin, follow or end the wait for the current epoch's first chunk."""
        current = self._epoch() if self._epoch is not None else 0
        waiting = self._transition
        if current > self._inbox.newest_epoch:  # no chunk of the current epoch has arrived yet
            if waiting is None or waiting.epoch != current:
                waiting = self._transition = Transition(current, now_ns)
                self._counts.transitions += 1
                if self._chunk is not None or isinstance(self._active, Blend):
                    self._active = HoldTrajectory(self._previous)  # stop the old epoch's motion here
                self._chunk = None
                self._ease_next = True
                limit = self._safety.watchdogs.transition_limit_s
                within = f" (limit {limit:g} s)" if limit else ""
                self._emit("transition", f"epoch {current}: holding until its first chunk arrives{within}")
            return waiting
        if waiting is not None:
            self._transition = None
            waited = (now_ns - waiting.started_ns) / 1e9
            causes = self._hold_causes()
            then = f"the arm stays held ({'; '.join(causes)}): go resumes it once that has cleared" if causes \
                else "easing into it"
            self._emit("transition", f"epoch {waiting.epoch}: first chunk arrived after {waited:.2f} s; {then}")
        return None

    def _ease_from(self, state: ArmState) -> None:
        """Hold the measured pose and let the next chunk start over `ease_in_s`."""
        self._previous[:6] = state.q
        self._previous[6] = state.gripper_m
        self._active = HoldTrajectory(self._previous)
        self._chunk = None
        self._ease_next = True

    def _enter_hold(self) -> None:
        self._holding = True
        self._counts.holds += 1
        self._chunk = None
        self._active = HoldTrajectory(self._previous)

    def _horizon_done(self, now_ns: int) -> bool:
        """Whether a pending chunk may start: nothing is executed from a chunk (before the first,
        after a hold, an exhausted chunk or a new epoch), or the one executed has run `execute_s`."""
        return self._chunk is None or now_ns - self._chunk_started_ns >= self.execute_s * 1e9

    def _consider(self, chunk: ActionChunk, now_ns: int) -> None:
        """Start `chunk` now if it is of the current epoch and still has future actions."""
        current = self._epoch() if self._epoch is not None else 0
        if chunk.epoch < max(current, self._max_epoch):
            self._counts.chunks_skipped_epoch += 1
            return
        if chunk.due_ns(len(chunk.actions) - 1) <= now_ns:
            self._counts.chunks_skipped_past += 1
            return
        if not np.isfinite(chunk.actions).all():
            self._counts.chunks_rejected += 1
            self._emit("fault", f"chunk from reasoning v{chunk.reasoning_version} rejected: non-finite actions")
            return
        try:
            trajectory = ChunkTrajectory(chunk)
        except ValueError as error:
            self._counts.chunks_rejected += 1
            self._emit("fault", f"chunk from reasoning v{chunk.reasoning_version} rejected: {error}")
            return
        duration = self.ease_in_s if self._ease_next else self.blend_s
        self._active = Blend(self._active, trajectory, now_ns, duration)
        self._chunk = trajectory
        self._chunk_started_ns = now_ns
        self._ease_next = False
        self._max_epoch = max(self._max_epoch, chunk.epoch)
        self._counts.chunks_started += 1

    def _hold_causes(self) -> tuple[str, ...]:
        """Why the arm holds, each in its own words: the operator's stop, then every latched trip
        (one whose cause has cleared says that go resumes)."""
        present = {c.key for c in self._causes}
        reasons = tuple(
            c.message if c.key in present else f"{c.message} (cleared: go resumes)" for c in self._latched.values()
        )
        return reasons if self._operator_hold is None else (self._operator_hold, *reasons)

    def _frame_stamps(self) -> list[tuple[str, int]]:
        stamps = []
        for camera in self._cameras:
            frame = camera.latest()
            if frame is not None:
                stamps.append((camera.name, frame.stamp_ns))
        return stamps

    def _reasoning_pace(self) -> ReasoningPace | None:
        return None if self._reasoning is None else self._reasoning.pace()

    def _emit(self, kind: str, message: str) -> None:
        if self._on_event is not None:
            self._on_event(Event(stamp_ns=wall_ns(), kind=kind, message=message))

    # ---- introspection ------------------------------------------------------------------

    def stats(self) -> ControlStats:
        clock, counts = self._clock, self._counts
        histogram = tuple(clock.histogram)
        chunk = self._chunk
        info = None
        if chunk is not None:
            c = chunk.chunk
            info = ChunkInfo(
                c.reasoning_version, c.epoch, c.source_stamp_ns, len(c.actions), chunk.position(wall_ns()),
                (self._chunk_started_ns - c.source_stamp_ns) / 1e6,
            )
        waiting = self._transition
        transition = None if waiting is None else TransitionInfo(
            waiting.epoch, max(0.0, (wall_ns() - waiting.started_ns) / 1e9), self._safety.watchdogs.transition_limit_s)
        return ControlStats(
            ticks=counts.ticks,
            missed_deadlines=clock.missed,
            period_error_us=period_error_us(histogram, clock.max_late_ns),
            holding=self._holding,
            hold_reasons=self._hold_causes(),
            holds=counts.holds,
            chunks_started=counts.chunks_started,
            chunks_skipped_epoch=counts.chunks_skipped_epoch,
            chunks_skipped_past=counts.chunks_skipped_past,
            chunks_rejected=counts.chunks_rejected,
            clamped_ticks=counts.clamped_ticks,
            active_chunk=info,
            blending=isinstance(self._active, Blend),
            errors=counts.errors,
            histogram=histogram,
            transition=transition,
            transitions=counts.transitions,
        )
