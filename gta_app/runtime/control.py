"""The fixed-rate control loop: the only writer of arm commands.

Every tick (absolute monotonic deadlines: sleep, then a short spin) the loop samples the
trajectory being executed at wall-clock "now", passes it through the safety filter and sends
it. A submitted chunk replaces the pending one (latest wins) and is started at the next tick
by blending from what is being executed over `blend_s`; on start and after resume the first
chunk eases in from the measured pose over `ease_in_s` instead. With nothing valid to
execute (no chunk, chunk exhausted, hold requested, watchdog tripped) the loop keeps
commanding the held pose: it never stops sending and never disables the motors.

A task or guidance change (a new epoch) is a planned transition: the loop stops the chunk it
is executing at once and holds its last command until the first chunk of the new epoch
arrives, then eases into it by itself. Nothing latches and no `go` is needed. The wait is
bounded by the transition watchdog (`WatchdogConfig.transition_limit_s`), which stands in
for the chunk watchdog meanwhile; the other watchdogs run throughout.

Two process-level knobs tighten the timing when model threads share the cores: a SCHED_FIFO
priority for the loop thread (`realtime_priority`, needs CAP_SYS_NICE or an rtprio limit)
and a shorter GIL switch interval (`gil_switch_interval_s`, process-wide while the loop runs),
which bounds how long a model thread can keep the loop waiting for the interpreter.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from drivers.base import Arm, Camera
from gta_app.runtime.safety import NO_CAUSES, Cause, SafetyFilter, Transition
from gta_app.runtime.trajectory import Blend, ChunkTrajectory, HoldTrajectory, Trajectory
from gta_core.clock import monotonic_ns, wall_ns
from gta_core.messages import ActionChunk, ArmState, Event, JointCommand
from gta_core.slots import ReasoningCache, ReasoningPace

HISTOGRAM_BIN_US = 10
HISTOGRAM_BINS = 2000  # 0..20 ms in 10 us bins, then one overflow bin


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


def histogram_percentile(histogram: Sequence[int], q: float) -> float:
    """The q-quantile (0..1) in microseconds of a 10 us-bin histogram (bin upper edge)."""
    total = sum(histogram)
    if total == 0:
        return 0.0
    rank = q * total
    running = 0
    for i, count in enumerate(histogram):
        running += count
        if running >= rank:
            return float((i + 1) * HISTOGRAM_BIN_US)
    return float(len(histogram) * HISTOGRAM_BIN_US)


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
        spin_s: float = 0.0005,
        realtime_priority: int | None = None,
        gil_switch_interval_s: float | None = None,
        cameras: Sequence[Camera] = (),
        reasoning: ReasoningCache | None = None,
        epoch: Callable[[], int] | None = None,
        on_command: Callable[[JointCommand], None] | None = None,
        on_event: Callable[[Event], None] | None = None,
    ) -> None:
        if rate_hz <= 0 or blend_s < 0 or ease_in_s < 0 or spin_s < 0:
            raise ValueError(
                f"rate_hz must be > 0 and blend_s, ease_in_s, spin_s >= 0 "
                f"(got {rate_hz}, {blend_s}, {ease_in_s}, {spin_s})"
            )
        self._arm = arm
        self._safety = safety
        self.rate_hz = rate_hz
        self.period_s = 1.0 / rate_hz
        self._period_ns = round(1e9 / rate_hz)
        self._spin_ns = round(spin_s * 1e9)
        self._realtime_priority = realtime_priority
        self._gil_switch_interval_s = gil_switch_interval_s
        self._saved_switch_interval: float | None = None
        self.blend_s = blend_s
        self.ease_in_s = ease_in_s
        self._cameras = tuple(cameras)
        self._reasoning = reasoning
        self._epoch = epoch
        self._on_command = on_command
        self._on_event = on_event

        self._pending: ActionChunk | None = None
        self._pending_lock = threading.Lock()  # take-and-clear must not lose a chunk submitted meanwhile
        self._newest_chunk_ns: int | None = None
        self._newest_chunk_epoch = 0  # highest epoch of any chunk submitted
        self._transition: Transition | None = None
        self._transitions = 0
        self._operator_hold: str | None = None
        self._resume_requested = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

        self._active: Trajectory | None = None
        self._chunk: ChunkTrajectory | None = None
        self._chunk_started_ns = 0
        self._ease_next = True
        self._max_epoch = 0
        self._latched: dict[str, Cause] = {}
        self._causes: tuple[Cause, ...] = NO_CAUSES
        self._holding = False
        self._previous = np.empty(7)
        self._command = np.empty(7)
        self._last_error: str | None = None

        self._histogram = [0] * (HISTOGRAM_BINS + 1)
        self._max_late_ns = 0
        self.ticks = 0
        self._missed = 0
        self._holds = 0
        self._started = 0
        self._skipped_epoch = 0
        self._skipped_past = 0
        self._rejected = 0
        self._clamped = 0
        self._errors = 0

    # ---- producer / operator side -------------------------------------------------------

    def submit(self, chunk: ActionChunk) -> None:
        """Offer a chunk; the newest one wins and is considered at the next tick. Never blocks."""
        with self._pending_lock:
            self._newest_chunk_ns = chunk.source_stamp_ns
            self._newest_chunk_epoch = max(self._newest_chunk_epoch, chunk.epoch)
            self._pending = chunk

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

    # ---- lifecycle ----------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("control loop already started")
        self._stop.clear()
        if self._gil_switch_interval_s is not None:
            self._saved_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(self._gil_switch_interval_s)
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """End the thread; the arm keeps the last (held or in-progress) target it was sent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._saved_switch_interval is not None:
            sys.setswitchinterval(self._saved_switch_interval)
            self._saved_switch_interval = None

    def _raise_priority(self) -> None:
        """Ask for SCHED_FIFO on this thread; without the privilege say so and run on."""
        assert self._realtime_priority is not None
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._realtime_priority))
        except OSError as error:
            self._emit(
                "control",
                f"real-time priority {self._realtime_priority} refused ({error.strerror}); running at normal "
                "priority (grant it with CAP_SYS_NICE or an rtprio limit in /etc/security/limits.conf)",
            )

    def _run(self) -> None:
        if self._realtime_priority is not None:
            self._raise_priority()
        period = self._period_ns
        spin = self._spin_ns
        histogram = self._histogram
        top = HISTOGRAM_BINS
        bin_ns = HISTOGRAM_BIN_US * 1000
        sleep = time.sleep
        clock = monotonic_ns
        deadline = clock() + period
        while not self._stop.is_set():
            remaining = deadline - clock()
            if remaining > spin:
                sleep((remaining - spin) * 1e-9)
            now = clock()
            while now < deadline:
                now = clock()
            late = now - deadline
            histogram[min(late // bin_ns, top)] += 1
            if late > self._max_late_ns:
                self._max_late_ns = late
            self.step(wall_ns())
            deadline += period
            behind = clock() - deadline
            if behind > 0:
                skipped = behind // period + 1
                self._missed += skipped
                deadline += skipped * period

    # ---- one tick -----------------------------------------------------------------------

    def step(self, now_ns: int) -> None:
        """One control tick at wall time `now_ns` (the thread calls this; tests may too)."""
        try:
            self._step(now_ns)
        except Exception as error:  # a failing send or callback must not end the loop
            self._errors += 1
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
        causes = self._safety.check(now_ns, state, self._frame_stamps(), self._reasoning_pace(), self._newest_chunk_ns,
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
            if self._pending is not None:
                with self._pending_lock:
                    pending, self._pending = self._pending, None
                if pending is not None:
                    self._consider(pending, now_ns)
            if self._chunk is not None and now_ns > self._chunk.end_ns:
                self._chunk = None  # exhausted: hold where the trajectory ends (its final target)
                self._active = HoldTrajectory(self._active.settled(now_ns).sample(now_ns))

        active = self._active.settled(now_ns)
        self._active = active
        target = active.sample(now_ns)
        command, rejected = self._safety.limit(target, self._previous, self.period_s, self._command)
        if rejected is not None:
            self._chunk = None
            self._active = HoldTrajectory(self._previous)
            self._emit("fault", rejected)
        elif not np.array_equal(command, target):
            self._clamped += 1
        self._arm.command(command[:6], float(command[6]))
        self._previous, self._command = command, self._previous
        self.ticks += 1
        if self._on_command is not None:
            self._on_command(JointCommand(stamp_ns=now_ns, q=command[:6].copy(), gripper_m=float(command[6])))

    def _track_transition(self, now_ns: int) -> Transition | None:
        """Begin, follow or end the wait for the current epoch's first chunk."""
        current = self._epoch() if self._epoch is not None else 0
        waiting = self._transition
        if current > self._newest_chunk_epoch:  # no chunk of the current epoch has arrived yet
            if waiting is None or waiting.epoch != current:
                waiting = self._transition = Transition(current, now_ns)
                self._transitions += 1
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
            held = bool(self._latched) or self._operator_hold is not None
            then = "the arm stays held: type go once the cause is gone" if held else "easing into it"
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
        self._holds += 1
        self._chunk = None
        self._active = HoldTrajectory(self._previous)

    def _consider(self, chunk: ActionChunk, now_ns: int) -> None:
        """Start `chunk` now if it is of the current epoch and still has future actions."""
        current = self._epoch() if self._epoch is not None else 0
        if chunk.epoch < max(current, self._max_epoch):
            self._skipped_epoch += 1
            return
        if chunk.due_ns(len(chunk.actions) - 1) <= now_ns:
            self._skipped_past += 1
            return
        if not np.isfinite(chunk.actions).all():
            self._rejected += 1
            self._emit("fault", f"chunk from reasoning v{chunk.reasoning_version} rejected: non-finite actions")
            return
        try:
            trajectory = ChunkTrajectory(chunk)
        except ValueError as error:
            self._rejected += 1
            self._emit("fault", f"chunk from reasoning v{chunk.reasoning_version} rejected: {error}")
            return
        duration = self.ease_in_s if self._ease_next else self.blend_s
        self._active = Blend(self._active, trajectory, now_ns, duration)
        self._chunk = trajectory
        self._chunk_started_ns = now_ns
        self._ease_next = False
        self._max_epoch = max(self._max_epoch, chunk.epoch)
        self._started += 1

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
        histogram = tuple(self._histogram)
        worst_us = self._max_late_ns / 1000.0  # bins give upper edges; never report above the true worst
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
        present = {c.key for c in self._causes}
        reasons = tuple(
            c.message if c.key in present else f"{c.message} (cleared: go resumes)" for c in self._latched.values()
        )
        if self._operator_hold is not None:
            reasons = (f"operator: {self._operator_hold}",) + reasons
        return ControlStats(
            ticks=self.ticks,
            missed_deadlines=self._missed,
            period_error_us={
                **{f"p{round(q * 100)}": min(histogram_percentile(histogram, q), worst_us) for q in (0.5, 0.9, 0.99)},
                "max": worst_us,
            },
            holding=self._holding,
            hold_reasons=reasons,
            holds=self._holds,
            chunks_started=self._started,
            chunks_skipped_epoch=self._skipped_epoch,
            chunks_skipped_past=self._skipped_past,
            chunks_rejected=self._rejected,
            clamped_ticks=self._clamped,
            active_chunk=info,
            blending=isinstance(self._active, Blend),
            errors=self._errors,
            histogram=histogram,
            transition=transition,
            transitions=self._transitions,
        )
