"""Simulated Piper firmware on a python-can bus, speaking the arm's side of the protocol.

It answers the frames the real follower arm answers: motor enable/disable (0x471), mode
(0x151), joint targets (0x155-0x157), gripper (0x159), quick stop and resume (0x150),
limit queries (0x472 -> 0x473) and the firmware query (0x4AF), and streams feedback at
the real rates: 0x2A1-0x2A8 and 0x251-0x256 at 200 Hz, 0x261-0x266 at 40 Hz.

Stamps: each cycle's frames carry the times they would cross a 1 Mbit/s bus, from the cycle's
scheduled start, one frame time apart (never later than now). A real arm keeps its 5 ms
rhythm and the kernel stamps frames on arrival; a firmware thread that the interpreter
delays must not stamp a late cycle "now", or several cycles land within a millisecond and
one cycle's frames spread over the delay.

Motion: each enabled joint follows its (limit-clamped) target with a first-order lag,
rate-limited to speed percent x 3 rad/s. A target beyond a limit is clamped and raises
that joint's angle-limit flag (arm status 4). Disabled joints ignore targets; joints 2
and 3 sag under gravity when unpowered (fast after 0x471 disable or 0x150=2, slowly in
the quick-stop damping state).

Faults for tests and demos, `inject(kind, at_s=None, **params)`, `at_s` on the sim clock
(`clock_s()`, seconds since `start()`; None = now):
- "silence": nothing on the bus any more (bus-off, cable out); commands are not heard.
- "comm_error", joint=N: joint N stops answering: its 0x25N/0x26N frames stop, it
  freezes, 0x2A1 raises its comm-error flag and arm status 5.
- "collision", joint=N: arm status 7, joint N's status bit4, motion stops.
- "quick_stop": as if 0x150=1 arrived.
- "drop", fraction=p: each outgoing frame is lost with probability p.
`clear_faults()` undoes them all (a quick stop needs 0x150=2 and re-enabling, as on the arm).
"""

from __future__ import annotations

import random
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from drivers.piper import codec
from drivers.piper.bus_node import BusNode
from gta_core import clock
from drivers.piper.kinematics import (
    GRIPPER_MAX_M,
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
    MAX_JOINT_SPEED_RAD_S,
    flange_pose,
    rpy_from_rotation,
)

FAULT_KINDS = ("silence", "comm_error", "collision", "quick_stop", "drop")
FIRMWARE_VERSION = b"S-V1.6-3"
_STATUS_ENABLED, _STATUS_COLLISION = 0x40, 0x10
_ARM_NORMAL, _ARM_ESTOP, _ARM_OVER_LIMIT, _ARM_COMM_ERROR, _ARM_COLLISION = 0, 1, 4, 5, 7
_DROP_SAG_RAD_S = 1.0  # unpowered joints 2 and 3 fall
_DAMPED_SAG_RAD_S = 0.05  # quick stop: damping, the arm sinks slowly
GRIPPER_SPEED_M_S = 0.1  # the follower gripper's fastest travel
LAG_S = 0.03  # the joints' first-order lag behind their targets
_REACHED_TOL_RAD = 0.002
FRAME_WIRE_S = 130e-6  # one 8-byte standard frame with stuffing at 1 Mbit/s


@dataclass
class _Faults:
    silent: bool = False
    comm_error_joints: set[int] = field(default_factory=set)
    collision_joints: set[int] = field(default_factory=set)
    drop_fraction: float = 0.0


class SimPiper(BusNode):
    """The arm's firmware in a thread on `channel`; `true_state()` is the ground truth."""

    thread_name = "sim-piper"

    def __init__(
        self,
        channel: str,
        *,
        interface: str = "virtual",
        q0: np.ndarray | None = None,
        gripper0_m: float = 0.0,
        rate_hz: float = codec.FEEDBACK_RATE_HZ,
        low_rate_divider: int = 5,
        lag_s: float = LAG_S,
        seed: int = 0,
        realtime_priority: int | None = None,
    ) -> None:
        super().__init__(channel, interface, realtime_priority)
        self.rate_hz = rate_hz
        self.low_rate_divider = low_rate_divider
        self.lag_s = lag_s
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        q = np.zeros(6) if q0 is None else np.asarray(q0, dtype=float).reshape(6)
        self._q = np.clip(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        self._qd = np.zeros(6)
        self._target = self._q.copy()
        self._enabled = np.zeros(6, dtype=bool)
        self._gripper = float(np.clip(gripper0_m, 0.0, GRIPPER_MAX_M))
        self._gripper_target = self._gripper
        self._gripper_enabled = False
        # Where closing fingers stall on a held object (the simulated cell's scene says), in m.
        self.gripper_stall_m: Callable[[], float | None] | None = None
        self._ctrl_mode = codec.CTRL_MODE_STANDBY
        self._move_mode = codec.MOVE_P
        self._speed_percent = 0
        self._quick_stopped = False
        self._angle_limit_flags = 0
        self._faults = _Faults()
        self._pending: list[tuple[float, str, dict[str, Any]]] = []
        self._t0 = 0.0
        self._wall_minus_monotonic = 0.0
        self._tick = 0
        self.frames_received = 0

    # ------------------------------------------------------------ lifecycle

    def _on_open(self) -> None:
        self._t0 = clock.monotonic()
        self._wall_minus_monotonic = clock.wall_ns() * 1e-9 - self._t0

    # ------------------------------------------------------------ ground truth and faults

    def clock_s(self) -> float:
        """Seconds since `start()`, the clock `inject(at_s=...)` uses."""
        return clock.monotonic() - self._t0

    def true_state(self) -> tuple[np.ndarray, float]:
        """(joint angles rad, gripper opening m), a consistent snapshot."""
        with self._lock:
            return self._q.copy(), self._gripper

    def enabled(self) -> tuple[bool, ...]:
        """Power state of joints 1..6 then the gripper."""
        with self._lock:
            return (*(bool(e) for e in self._enabled), self._gripper_enabled)

    def inject(self, kind: str, at_s: float | None = None, **params: Any) -> None:
        """Schedule a fault (see the module docstring for kinds and parameters)."""
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {kind!r}; known: {', '.join(FAULT_KINDS)}")
        if kind in ("comm_error", "collision"):
            joint = params.get("joint")
            if not (isinstance(joint, int) and 1 <= joint <= 6):
                raise ValueError(f"{kind} needs joint=1..6, got {joint!r}")
        if kind == "drop" and not 0.0 <= float(params.get("fraction", -1.0)) <= 1.0:
            raise ValueError(f"drop needs fraction in [0, 1], got {params.get('fraction')!r}")
        with self._lock:
            self._pending.append((self.clock_s() if at_s is None else at_s, kind, params))

    def clear_faults(self) -> None:
        """Undo every injected fault and forget scheduled ones."""
        with self._lock:
            self._pending.clear()
            self._faults = _Faults()

    # ------------------------------------------------------------ firmware loop

    def _run(self) -> None:
        assert self._bus is not None
        period = 1.0 / self.rate_hz
        deadline = clock.monotonic()
        while self._running.is_set():
            deadline += period
            while True:
                remaining = deadline - clock.monotonic()
                msg = self._bus.recv(timeout=max(remaining, 0.0))
                if msg is not None:
                    self._on_command(msg)
                if remaining <= 0.0:
                    break
            now = clock.monotonic()
            if now - deadline > 10 * period:  # fell far behind (paused process): resynchronise
                deadline = now
            self._cycle(deadline + self._wall_minus_monotonic)

    def step(self, now_ns: int) -> None:
        """One firmware cycle at `now_ns`, for a cell on simulated time (opened with `open()`,
        no thread): the commands that arrived since the last cycle, then the cycle itself."""
        assert self._bus is not None, "open() the firmware's bus first"
        while (msg := self._bus.recv(timeout=0.0)) is not None:
            self._on_command(msg)
        self._cycle(now_ns * 1e-9)

    def _cycle(self, start_s: float) -> None:
        """Faults due, one physics step, and the cycle's feedback on the wire from `start_s`."""
        with self._lock:
            self._apply_due_faults()
            self._step(1.0 / self.rate_hz)
            frames = self._feedback(self._tick % self.low_rate_divider == 0)
        now_s = clock.wall_ns() * 1e-9
        for k, (can_id, data) in enumerate(frames):
            self._send(can_id, data, min(start_s + k * FRAME_WIRE_S, now_s))
        self._tick += 1

    def _apply_due_faults(self) -> None:
        now = self.clock_s()
        due = [p for p in self._pending if p[0] <= now]
        if not due:
            return
        self._pending = [p for p in self._pending if p[0] > now]
        for _, kind, params in due:
            if kind == "silence":
                self._faults.silent = True
            elif kind == "comm_error":
                self._faults.comm_error_joints.add(params["joint"])
            elif kind == "collision":
                self._faults.collision_joints.add(params["joint"])
                self._target = self._q.copy()
            elif kind == "quick_stop":
                self._quick_stop()
            elif kind == "drop":
                self._faults.drop_fraction = float(params["fraction"])

    def _send(self, can_id: int, data: bytes, stamp_s: float | None = None) -> None:
        if self._faults.silent or (
            self._faults.drop_fraction and self._rng.random() < self._faults.drop_fraction
        ):
            return
        self._transmit(can_id, data, stamp_s)

    # ------------------------------------------------------------ commands

    def _on_command(self, msg: can.Message) -> None:
        self.frames_received += 1
        try:
            value = codec.decode_frame(msg.arbitration_id, msg.data)
        except codec.MalformedFrame:
            return  # the firmware ignores frames it cannot parse
        replies: list[tuple[int, bytes]] = []
        with self._lock:
            if self._faults.silent or value is None:
                return
            match value:
                case codec.MotorEnable(motor=motor, enable=enable):
                    joints = range(6) if motor == codec.ALL_MOTORS else [motor - 1]
                    for j in joints:
                        if j + 1 not in self._faults.comm_error_joints:
                            self._enabled[j] = enable
                            if enable:
                                self._target[j] = self._q[j]
                case codec.MotionCtrl2():
                    self._ctrl_mode = value.ctrl_mode
                    self._move_mode = value.move_mode
                    self._speed_percent = min(value.speed_percent, 100)
                case codec.JointPair() if msg.arbitration_id in codec.JOINT_TARGET_IDS:
                    self._set_targets(value)
                case codec.GripperCommand():
                    self._on_gripper(value)
                case codec.MotionCtrl1(stop=codec.STOP_QUICK):
                    self._quick_stop()
                case codec.MotionCtrl1(stop=codec.STOP_RESUME):
                    self._quick_stopped = False
                    self._enabled[:] = False
                    self._gripper_enabled = False
                    self._ctrl_mode = codec.CTRL_MODE_STANDBY
                    self._angle_limit_flags = 0
                case codec.MotorQuery(motor=motor, query=codec.QUERY_ANGLE_SPEED_LIMITS):
                    if 1 <= motor <= 6:
                        replies.append((codec.MOTOR_LIMITS_REPLY, codec.encode_motor_limits(
                            motor, JOINT_UPPER_RAD[motor - 1], JOINT_LOWER_RAD[motor - 1],
                            MAX_JOINT_SPEED_RAD_S,
                        )))
                case codec.FirmwareChunk():
                    text = FIRMWARE_VERSION.ljust(16, b"\x00")
                    replies.extend((codec.FIRMWARE, text[i:i + 8]) for i in range(0, len(text), 8))
        for can_id, data in replies:
            self._send(can_id, data)

    def _accepting_targets(self) -> bool:
        return (
            self._ctrl_mode == codec.CTRL_MODE_CAN
            and self._move_mode == codec.MOVE_J
            and not self._quick_stopped
            and not self._faults.collision_joints
        )

    def _set_targets(self, pair: codec.JointPair) -> None:
        if not self._accepting_targets():
            return
        for k, angle in ((2 * pair.pair, pair.first_rad), (2 * pair.pair + 1, pair.second_rad)):
            if not self._enabled[k] or k + 1 in self._faults.comm_error_joints:
                continue
            clamped = min(max(angle, JOINT_LOWER_RAD[k]), JOINT_UPPER_RAD[k])
            bit = 1 << k
            self._angle_limit_flags = (
                self._angle_limit_flags | bit if clamped != angle else self._angle_limit_flags & ~bit
            )
            self._target[k] = clamped

    def _on_gripper(self, cmd: codec.GripperCommand) -> None:
        if cmd.code in (codec.GRIPPER_DISABLE, codec.GRIPPER_DISABLE_CLEAR):
            self._gripper_enabled = False
        else:
            self._gripper_enabled = True
            if self._ctrl_mode == codec.CTRL_MODE_CAN and not self._quick_stopped:
                self._gripper_target = min(max(cmd.stroke_m, 0.0), GRIPPER_MAX_M)

    def _quick_stop(self) -> None:
        self._quick_stopped = True
        self._target = self._q.copy()

    # ------------------------------------------------------------ physics and feedback

    def _step(self, dt: float) -> None:
        vmax = MAX_JOINT_SPEED_RAD_S * self._speed_percent / 100.0
        frozen = np.array([j + 1 in self._faults.comm_error_joints for j in range(6)])
        driven = self._enabled & ~frozen & (not self._quick_stopped)
        wanted = np.clip((self._target - self._q) / self.lag_s, -vmax, vmax)
        qd = np.where(driven, wanted, 0.0)
        sag = np.zeros(6)
        sag[1:3] = _DAMPED_SAG_RAD_S if self._quick_stopped else _DROP_SAG_RAD_S
        unpowered = ~self._enabled & ~frozen
        sinking = (unpowered | (self._quick_stopped & ~frozen)) & (np.arange(6) >= 1) & (np.arange(6) <= 2)
        # Gravity pulls joints 2 and 3 back toward their folded rest (0).
        qd = np.where(sinking, -np.sign(self._q) * np.minimum(sag, np.abs(self._q) / dt), qd)
        self._qd = qd
        self._q = np.clip(self._q + qd * dt, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        if self._gripper_enabled:
            step = np.clip(self._gripper_target - self._gripper, -GRIPPER_SPEED_M_S * dt, GRIPPER_SPEED_M_S * dt)
            stall = self.gripper_stall_m() if self.gripper_stall_m is not None and step < 0 else None
            self._gripper = float(self._gripper + step) if stall is None else max(self._gripper + step, min(self._gripper, stall))

    def _arm_status(self) -> int:
        if self._quick_stopped:
            return _ARM_ESTOP
        if self._faults.collision_joints:
            return _ARM_COLLISION
        if self._faults.comm_error_joints:
            return _ARM_COMM_ERROR
        if self._angle_limit_flags:
            return _ARM_OVER_LIMIT
        return _ARM_NORMAL

    def _feedback(self, with_low_speed: bool) -> list[tuple[int, bytes]]:
        comm_flags = sum(1 << (j - 1) for j in self._faults.comm_error_joints)
        reached = bool(np.all(np.abs(self._target - self._q) < _REACHED_TOL_RAD))
        status = codec.ArmStatus(
            ctrl_mode=self._ctrl_mode, arm_status=self._arm_status(), mode_feed=self._move_mode,
            teach_status=0, motion_status=0 if reached else 1, trajectory_index=0,
            angle_limit_flags=self._angle_limit_flags, comm_error_flags=comm_flags,
        )
        pose = flange_pose(self._q)
        rpy = rpy_from_rotation(pose[:3, :3])
        x, y, z = pose[:3, 3]
        frames = [
            (codec.ARM_STATUS, codec.encode_arm_status(status)),
            (codec.END_POSE_IDS[0], codec.encode_pose_pair(0, x, y)),
            (codec.END_POSE_IDS[1], codec.encode_pose_pair(1, z, rpy[0])),
            (codec.END_POSE_IDS[2], codec.encode_pose_pair(2, rpy[1], rpy[2])),
        ]
        frames += zip(codec.JOINT_FEEDBACK_IDS, codec.encode_joints(self._q))
        gripper_status = _STATUS_ENABLED if self._gripper_enabled else 0
        frames.append((codec.GRIPPER_FEEDBACK, codec.encode_gripper_feedback(self._gripper, 0.0, gripper_status)))
        for j in range(6):
            if j + 1 in self._faults.comm_error_joints:
                continue
            current = 0.3 + 0.2 * abs(self._qd[j])
            frames.append((codec.MOTOR_HIGH_SPEED_IDS[j], codec.encode_motor_high_speed(
                self._qd[j], current, round(self._q[j] * 1000.0))))
        if with_low_speed:
            for j in range(6):
                if j + 1 in self._faults.comm_error_joints:
                    continue
                motor_status = (_STATUS_ENABLED if self._enabled[j] else 0) | (
                    _STATUS_COLLISION if j + 1 in self._faults.collision_joints else 0
                )
                frames.append((codec.MOTOR_LOW_SPEED_IDS[j], codec.encode_motor_low_speed(
                    24.0, 35, 30, motor_status, 0.25)))
        return frames
