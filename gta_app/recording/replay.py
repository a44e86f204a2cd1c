"""Cameras and an arm served from a recording, behind the same Protocols as the hardware.

Replayed frames and states keep their recorded timing relative to the start of the
recording (scaled by `speed`), and their stamps are moved onto the current wall clock so
watchdogs downstream see fresh data; the recorded stamp of a frame stays retrievable.
Drivers built on one `ReplayClock` start together, so cameras and arm stay in sync.
"""

from __future__ import annotations

import bisect
import collections
import itertools
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from drivers.camera import StreamEnded, ThreadedCamera
from drivers.piper.kinematics import GRIPPER_MAX_M, JOINT_LOWER_RAD, JOINT_UPPER_RAD, MAX_JOINT_SPEED_RAD_S
from gta_app.recording import payloads
from gta_app.recording.reader import RecordedMessage, Recording, RecordingError, open_recording
from gta_core import names
from gta_core.clock import monotonic_ns, wall_ns
from gta_core.messages import ArmState, Frame, Intrinsics, JointCommand, frozen_array


class ReplayClock:
    """Maps recording time to now: recording time advances `speed` times as fast as the wall.

    The first driver to start fixes the origin; every later one reuses it.
    """

    def __init__(self, speed: float = 1.0) -> None:
        if not speed > 0:
            raise ValueError(f"replay speed must be positive, got {speed}")
        self.speed = float(speed)
        self._lock = threading.Lock()
        self._origin: tuple[int, int, int] | None = None  # (recording ns, wall ns, monotonic ns)

    def start(self, recording_start_ns: int) -> None:
        with self._lock:
            if self._origin is None:
                self._origin = (int(recording_start_ns), wall_ns(), monotonic_ns())

    @property
    def started(self) -> bool:
        return self._origin is not None

    def _require(self) -> tuple[int, int, int]:
        if self._origin is None:
            raise RuntimeError("the replay clock has not been started")
        return self._origin

    def now_ns(self) -> int:
        """The recording time that is due now."""
        rec0, _, mono0 = self._require()
        return rec0 + round((monotonic_ns() - mono0) * self.speed)

    def wall_ns_for(self, recording_ns: int) -> int:
        """The wall-clock stamp at which a recorded instant is replayed."""
        rec0, wall0, _ = self._require()
        return wall0 + round((recording_ns - rec0) / self.speed)

    def seconds_until(self, recording_ns: int) -> float:
        rec0, _, mono0 = self._require()
        due_mono = mono0 + (recording_ns - rec0) / self.speed
        return (due_mono - monotonic_ns()) / 1e9


def check_replayable(path: str | Path, cameras: Iterable[str]) -> None:
    """Raise RecordingError unless `path` is a gta-app recording with frames of every camera
    and readable arm states (the arm loads them all when it connects): checked before
    anything starts, so a bad file leaves nothing behind."""
    with open_recording(path) as recording:
        for topic in (*(names.image_topic(camera) for camera in cameras), names.ROBOT_STATE):
            if next(recording.messages(topic, decode=False), None) is None:
                raise RecordingError(f"{path} has no messages on {topic}: nothing to replay")
        for _ in recording.messages(names.ROBOT_STATE, decode=False):
            pass


def _clock(clock: ReplayClock | None, speed: float) -> ReplayClock:
    if clock is None:
        return ReplayClock(speed)
    if speed != 1.0 and speed != clock.speed:
        raise ValueError(f"speed {speed} conflicts with the shared clock's speed {clock.speed}")
    return clock


class ReplayCamera(ThreadedCamera):
    """Serves one recorded camera's frames at their recorded pace, on its own thread."""

    thread_name = "replay-camera:{name}"
    join_timeout_s = None

    def __init__(
        self,
        path: str | Path,
        camera: str = "primary",
        *,
        speed: float = 1.0,
        loop: bool = False,
        clock: ReplayClock | None = None,
    ) -> None:
        super().__init__(camera)
        self.path = Path(path)
        self.loop = loop
        self.clock = _clock(clock, speed)
        self._topic = names.image_topic(camera)
        self._recorded_stamps: collections.OrderedDict[int, int] = collections.OrderedDict()
        self._recording: Recording | None = None
        self._frames: Iterator[Frame] = iter(())
        self.finished = threading.Event()  # set when a non-looping replay has served its last frame
        self.error: BaseException | None = None

    def start(self) -> None:
        """Open the recording and start serving it; a started camera is left as it is."""
        if self._thread is None:
            super().start()

    def _open(self) -> None:
        recording = open_recording(self.path)
        try:
            intrinsics = recording.intrinsics(self.name)
            messages = recording.messages(self._topic)
            first = next(messages, None)
            if first is None:
                raise ValueError(f"{self.path} has no frames on {self._topic} (topics: {', '.join(recording.topics)})")
            assert recording.start_ns is not None
            self.clock.start(recording.start_ns)
        except BaseException:
            recording.close()
            raise
        self._recording = recording
        self._frames = self._serve(recording, intrinsics, first, messages)

    def _read(self) -> Frame | None:
        try:
            return next(self._frames)
        except StopIteration:
            raise StreamEnded from None
        except BaseException as exc:  # noqa: BLE001 - surfaced through .error
            self.error = exc
            raise StreamEnded from None

    def _ended(self) -> None:
        if self._recording is not None:
            self._recording.close()
            self._recording = None
        self.finished.set()

    def _serve(self, recording: Recording, intrinsics: Intrinsics | None, first: RecordedMessage,
               messages: Iterator[RecordedMessage]) -> Iterator[Frame]:
        """The frames, each when it is due; ends with the recording (unless looping) or a stop."""
        period = None
        offset = 0  # recording-time shift of the current loop
        while not self._stop.is_set():
            first_ns = last_ns = first.log_time_ns
            interval = 0
            for message in itertools.chain((first,), messages):
                if self._stop.is_set():
                    return
                interval, last_ns = message.log_time_ns - last_ns, message.log_time_ns
                due = message.log_time_ns + offset
                if self._stop.wait(max(0.0, self.clock.seconds_until(due))):
                    return
                seq = self._next_seq()
                frame = payloads.decode_frame(
                    message.data, self.name, seq, stamp_ns=self.clock.wall_ns_for(due), intrinsics=intrinsics
                )
                self._recorded_stamps[seq] = message.log_time_ns
                if len(self._recorded_stamps) > 1024:
                    self._recorded_stamps.popitem(last=False)
                yield frame
            if not self.loop:
                return
            # One loop lasts from the first frame to one frame interval after the last.
            period = period or (last_ns - first_ns) + max(interval, 1)
            offset += period
            messages = recording.messages(self._topic)
            first = next(messages)

    def recorded_stamp_ns(self, frame: Frame) -> int | None:
        """The stamp `frame` carried in the recording (recent frames only)."""
        return self._recorded_stamps.get(frame.seq)


class ReplayArm:
    """Serves recorded arm states, and keeps every command it is sent.

    With `follow_commands=True` it instead moves like a simulated arm from the first
    recorded state toward the commanded targets: a first-order lag of `lag_s`, joint speed
    capped at `max_joint_speed` rad/s and the gripper at `max_gripper_speed` m/s.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        follow_commands: bool = False,
        speed: float = 1.0,
        clock: ReplayClock | None = None,
        lag_s: float = 0.03,
        max_joint_speed: float = MAX_JOINT_SPEED_RAD_S,
        max_gripper_speed: float = 0.1,
    ) -> None:
        self.path = Path(path)
        self.follow_commands = follow_commands
        self.clock = _clock(clock, speed)
        self.lag_s = lag_s
        self.max_joint_speed = max_joint_speed
        self.max_gripper_speed = max_gripper_speed
        self._lock = threading.Lock()
        self._commands: list[JointCommand] = []
        self._stamps: list[int] = []
        self._values = np.zeros((0, 7))
        self._connected = False
        self._sim: np.ndarray | None = None  # follow mode: current joints + gripper
        self._target: np.ndarray | None = None
        self._sim_mono_ns = 0

    def connect(self, timeout: float = 5.0) -> None:
        with open_recording(self.path) as recording:
            states = list(recording.states())
            start_ns = recording.start_ns
        if not states:
            raise ValueError(f"{self.path} has no arm states on {names.ROBOT_STATE}")
        self._stamps = [s.stamp_ns for s in states]
        self._values = np.array([np.append(s.q, s.gripper_m) for s in states])
        self._velocities = [s.joint_velocity for s in states]
        assert start_ns is not None
        self.clock.start(start_ns)
        with self._lock:
            self._sim = self._values[0].copy()
            self._target = self._sim.copy()
            self._sim_mono_ns = monotonic_ns()
            self._connected = True

    def _advance(self) -> None:
        """Integrate the follow-mode arm up to now, in steps of at most 5 ms."""
        now = monotonic_ns()
        remaining = (now - self._sim_mono_ns) / 1e9
        self._sim_mono_ns = now
        vmax = np.append(np.full(6, self.max_joint_speed), self.max_gripper_speed)
        step = min(0.005, self.lag_s / 2)
        while remaining > 0:
            dt = min(remaining, step)
            rate = np.clip((self._target - self._sim) / self.lag_s, -vmax, vmax)
            self._sim = self._sim + rate * dt
            remaining -= dt

    def state(self) -> ArmState | None:
        if not self._connected:
            return None
        with self._lock:
            if self.follow_commands:
                self._advance()
                values, stamp, velocity = self._sim.copy(), wall_ns(), None
            else:
                index = bisect.bisect_right(self._stamps, self.clock.now_ns()) - 1
                if index < 0:
                    return None
                values, velocity = self._values[index], self._velocities[index]
                stamp = self.clock.wall_ns_for(self._stamps[index])
        return ArmState(
            stamp_ns=stamp,
            q=frozen_array(values[:6]),
            gripper_m=float(values[6]),
            enabled=(True,) * 7,
            ctrl_mode=0,
            arm_status=0,
            joint_velocity=velocity,
        )

    def command(self, q: np.ndarray, gripper_m: float) -> None:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (6,) or not np.all(np.isfinite(q)) or not np.isfinite(gripper_m):
            raise ValueError(f"a command needs 6 finite joint angles and a finite gripper opening, got {q!r}, {gripper_m!r}")
        if not self._connected:
            raise RuntimeError("ReplayArm.command before connect()")
        command = JointCommand(stamp_ns=wall_ns(), q=frozen_array(q), gripper_m=float(gripper_m))
        with self._lock:
            self._commands.append(command)
            if self.follow_commands:
                self._advance()
                target = np.append(np.clip(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD), np.clip(gripper_m, 0.0, GRIPPER_MAX_M))
                self._target = target

    def hold(self) -> None:
        state = self.state()
        if state is not None:
            self.command(state.q, state.gripper_m)

    @property
    def commands(self) -> tuple[JointCommand, ...]:
        """Every command received, oldest first."""
        with self._lock:
            return tuple(self._commands)

    def close(self) -> None:
        self._connected = False
