"""AgileX Piper driver over python-can: the Arm Protocol on a SocketCAN (or virtual) bus.

A python-can Notifier thread decodes every feedback frame into running accumulators;
`state()` turns them into an immutable ArmState, judging staleness at the time it is
asked (a silent bus sends no frames to react to). Joints (0x2A5-0x2A7) and the end pose
(0x2A2-0x2A4) come three frames to a reading: a state holds only whole readings, each from
one feedback cycle and stamped with its own frames' time (`feedback_cycle`), so no state
carries older joints than the one before it. Host commands heard on the bus (a leader arm's
0x155-0x157 share the joint feedback's layout) are counted, never taken for feedback. `command()` sends one control cycle:
0x151 (CAN, joint mode, speed %), 0x155-0x157, 0x159. `close()` only stops commanding and
releases the bus: it never disables motors, resets (0x150=2) or sets zero.
`listen()` opens the bus for feedback only and sends nothing, for a follower that a
leader arm commands.

Fault vocabulary (ArmState.faults; the runtime holds or stops on any of them):
- "bus_silent": no feedback frame of any kind for longer than `feedback_timeout_s`
  (bus-off, cable out, arm off; SocketCAN reports nothing itself).
- "feedback_stale:0x2A5": one expected feedback id is overdue while others arrive.
- "tx_failed": the latest send() raised (TX queue full, nobody ACKs); cleared by a good send.
- "bus_off", "no_ack", "bus_error": a SocketCAN error frame of that class (bus-off; no node
  acknowledges, e.g. the arm is off; any other controller or protocol error) arrived within
  the last ERROR_FRAME_HOLD_S.
- "joint_comm_error:J<n>", "angle_limit:J<n>": 0x2A1 per-joint flags.
- "arm_status:<name>": 0x2A1 arm status other than normal, e.g. "arm_status:emergency_stop",
  "arm_status:collision", "arm_status:joint_comm_error" (names in ARM_STATUS_NAMES).
- "motor_<condition>:J<n>": 0x261-0x266 driver status bits, condition one of
  undervoltage, motor_overheat, overcurrent, driver_overheat, collision, driver_error, stall.
- "gripper_fault:0x<bits>": 0x2A8 status bits 0-5.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from drivers.base import Arm
from drivers.piper import codec
from drivers.piper.bus_client import BusClient, wait_until
from drivers.piper.feedback_cycle import CycleAssembler
from drivers.piper.kinematics import GRIPPER_MAX_M, JOINT_LOWER_RAD, JOINT_UPPER_RAD, pose_from_xyz_rpy
from gta_core import clock
from gta_core.messages import ArmState, CanFrame, frozen_array

ARM_STATUS_NAMES = {
    1: "emergency_stop", 2: "no_solution", 3: "singularity", 4: "target_over_limit",
    5: "joint_comm_error", 6: "brake_not_released", 7: "collision", 8: "teach_overspeed",
    9: "joint_status_error", 10: "other_error", 11: "teach_record", 12: "teach_execute",
    13: "teach_pause", 14: "controller_overheat", 15: "brake_resistor_overheat",
}
MOTOR_STATUS_BITS = {
    0: "undervoltage", 1: "motor_overheat", 2: "overcurrent", 3: "driver_overheat",
    4: "collision", 5: "driver_error", 7: "stall",
}
HIGH_RATE_IDS = (
    (codec.ARM_STATUS, *codec.END_POSE_IDS, *codec.JOINT_FEEDBACK_IDS, codec.GRIPPER_FEEDBACK)
    + codec.MOTOR_HIGH_SPEED_IDS
)
LOW_RATE_IDS = codec.MOTOR_LOW_SPEED_IDS
LOW_RATE_MIN_TIMEOUT_S = 0.1  # 0x261-0x266 arrive at ~40 Hz
TX_TIMEOUT_S = 0.002
_RATE_ALPHA = 0.05
ERROR_FRAME_HOLD_S = 1.0
# The three frames of one reading leave the arm back to back (~0.4 ms at 1 Mbit/s); cycles
# are 5 ms apart, so half a period keeps two cycles from merging when frames are lost.
CYCLE_SPAN_S = 0.0025
CAN_ERR_ACK, CAN_ERR_BUSOFF = 0x20, 0x40  # error classes in an error frame's id (linux/can/error.h)

HINTS = (
    "check: is the interface up (`ip -details link show {channel}`, bring it up with "
    "`sudo ip link set {channel} type can bitrate 1000000 && sudo ip link set {channel} up`)? "
    "is the bitrate 1 Mbit/s? is the arm powered? is the arm a follower (a leader arm, 0x470 0xFA, "
    "streams no feedback)?"
)


class PiperConnectionError(ConnectionError):
    """The arm could not be brought up; the message says what to check."""


class PiperArm(BusClient):
    """An AgileX Piper on a python-can bus, commanded with absolute joint targets.

    `tap` sees every frame sent (from the commanding thread) and received (from the RX
    thread), so it must be thread-safe and quick, e.g. a bounded queue's put_nowait.
    Joint targets are clipped to the joint limits and the gripper to 0..GRIPPER_MAX_M;
    step and velocity limits belong to the runtime's safety filter. `realtime_priority`: the
    RX thread's SCHED_FIFO priority (see `BusClient`).
    """

    def __init__(
        self,
        interface: str = "socketcan",
        channel: str = "can0",
        *,
        speed_percent: int = 50,
        gripper_effort_nm: float = 1.0,
        tap: Callable[[CanFrame], None] | None = None,
        bitrate: int | None = None,
        feedback_timeout_s: float = 0.05,
        polled: bool = False,
        realtime_priority: int | None = None,
    ) -> None:
        codec.encode_motion_ctrl_2(speed_percent)  # validates the speed percent
        codec.encode_gripper_command(0.0, gripper_effort_nm)  # validates the effort
        if feedback_timeout_s <= 0:
            raise ValueError(f"feedback_timeout_s must be positive, got {feedback_timeout_s}")
        super().__init__(interface, channel, bitrate, polled=polled, realtime_priority=realtime_priority)
        self.speed_percent = speed_percent
        self.gripper_effort_nm = gripper_effort_nm
        self.tap = tap
        self.feedback_timeout_s = feedback_timeout_s
        self._lock = threading.Lock()
        self._reset_feedback()
        self.rx_frames = 0
        self.malformed_frames = 0
        self.unknown_frames = 0
        self.tx_errors = 0
        self.tap_errors = 0
        self.error_frames = 0
        self.commands_heard = 0
        self._tx_failed = False
        self._listen_only = False
        self._motion_ctrl = codec.encode_motion_ctrl_2(speed_percent)

    def _reset_feedback(self) -> None:
        self._q = np.zeros(6)
        self._qd = np.zeros(6)
        self._pose = np.zeros(6)  # x, y, z, rx, ry, rz
        self._gripper = codec.GripperFeedback(0.0, 0.0, 0)
        self._status: codec.ArmStatus | None = None
        self._motor_status = [0] * 6
        self._last_seen: dict[int, int] = {}
        self._period_s: dict[int, float] = {}
        self._q_stamp_ns = 0
        span_ns = int(CYCLE_SPAN_S * 1e9)
        self._joint_cycles = CycleAssembler(span_ns)
        self._pose_cycles = CycleAssembler(span_ns)
        self._firmware = bytearray()
        self._motor_limits: dict[int, codec.MotorLimits] = {}
        self._error_class = 0
        self._error_ns = 0

    # ------------------------------------------------------------ lifecycle

    def connect(self, timeout: float = 5.0) -> None:
        """Open the bus, enable all motors and the gripper, and hold where the arm is."""
        where = self._open()
        try:
            self._bring_up(timeout, where)
        except BaseException:
            self.close()
            raise

    def listen(self, timeout: float = 5.0) -> None:
        """Open the bus and decode the arm's feedback without ever sending a frame.

        For a follower commanded by a leader arm on the same bus (recording demonstrations):
        the host must stay silent, so `command()` and `hold()` raise until `close()`.
        Returns once joint feedback arrived; raises PiperConnectionError if none does.
        """
        where = self._open()
        self._listen_only = True
        if not wait_until(lambda: self.state() is not None, timeout):
            self.close()
            raise PiperConnectionError(
                f"no joint feedback (0x2A5-0x2A7) from a follower Piper on {where} within {timeout:.1f} s; "
                + HINTS.format(channel=self.channel)
            )

    def _open(self) -> str:
        if self._bus is not None:
            raise RuntimeError("PiperArm already connected")
        self._open_bus()
        return self.where

    def _on_bus_open(self) -> None:
        with self._lock:
            self._reset_feedback()

    def _open_error(self, message: str) -> Exception:
        return PiperConnectionError(f"{message}; " + HINTS.format(channel=self.channel))

    def _bring_up(self, timeout: float, where: str) -> None:
        enable_all = codec.encode_motor_enable(codec.ALL_MOTORS, True)
        if not wait_until(self._all_motors_enabled, timeout, lambda: self._send(codec.MOTOR_ENABLE, enable_all)):
            with self._lock:
                heard = bool(self._last_seen)
                missing = [j + 1 for j in range(6) if not self._motor_status[j] & 0x40]
            if not heard:
                raise PiperConnectionError(
                    f"no feedback from the Piper on {where} within {timeout:.1f} s; "
                    + HINTS.format(channel=self.channel)
                )
            raise PiperConnectionError(
                f"the Piper on {where} answers but joints {missing} did not report enabled "
                f"within {timeout:.1f} s; check the emergency stop, the arm's power supply "
                "and its error state (a quick-stopped arm needs a reset first)"
            )
        with self._lock:
            stroke = self._gripper.stroke_m
        effort = self.gripper_effort_nm
        self._send(codec.GRIPPER_COMMAND, codec.encode_gripper_command(stroke, effort, codec.GRIPPER_DISABLE_CLEAR))
        self._send(codec.GRIPPER_COMMAND, codec.encode_gripper_command(stroke, effort, codec.GRIPPER_ENABLE))
        self.hold()

    def _all_motors_enabled(self) -> bool:
        with self._lock:
            return all(
                s & 0x40 and codec.MOTOR_LOW_SPEED_IDS[j] in self._last_seen
                for j, s in enumerate(self._motor_status)
            )

    def close(self) -> None:
        """Stop commanding and release the bus; sends nothing (never disable or reset)."""
        self._close_bus()
        self._listen_only = False

    def __enter__(self) -> PiperArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ commanding

    def command(self, q: np.ndarray, gripper_m: float) -> None:
        """One control cycle to joint targets (rad, clipped to the limits) and gripper (m)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"joint targets must be 6 finite angles in rad, got {q!r}")
        if not np.isfinite(gripper_m):
            raise ValueError(f"gripper target must be finite, got {gripper_m!r}")
        q = np.clip(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        gripper = min(max(float(gripper_m), 0.0), GRIPPER_MAX_M)
        j12, j34, j56 = codec.encode_joints(q)
        grip = codec.encode_gripper_command(gripper, self.gripper_effort_nm, codec.GRIPPER_ENABLE)
        for can_id, data in (
            (codec.MOTION_CTRL_2, self._motion_ctrl),
            (codec.JOINT_TARGET_IDS[0], j12),
            (codec.JOINT_TARGET_IDS[1], j34),
            (codec.JOINT_TARGET_IDS[2], j56),
            (codec.GRIPPER_COMMAND, grip),
        ):
            if not self._send(can_id, data):
                return

    def hold(self) -> None:
        """Command the last measured joints and gripper so the arm stays, powered."""
        with self._lock:
            if not self._q_stamp_ns:
                raise RuntimeError("cannot hold: no joint feedback received yet")
            q, gripper = self._q.copy(), self._gripper.stroke_m
        self.command(q, gripper)

    def query_firmware(self, timeout: float = 1.0) -> str:
        """Ask the arm for its firmware version string (0x4AF)."""
        with self._lock:
            self._firmware.clear()
        self._send(codec.FIRMWARE, codec.FIRMWARE_QUERY)
        deadline = clock.monotonic() + timeout
        text = b""
        while clock.monotonic() < deadline:
            clock.sleep(0.02)
            with self._lock:
                if self._firmware and bytes(self._firmware) == text:
                    break  # nothing new for one poll: the reply is complete
                text = bytes(self._firmware)
        if not text:
            raise TimeoutError(f"no firmware reply (0x4AF) from the Piper on {self.interface}:{self.channel}")
        return text.replace(b"\x00", b"").decode("ascii", errors="replace").strip()

    def query_joint_limits(self, timeout: float = 1.0) -> list[codec.MotorLimits]:
        """Ask motors 1..6 for the angle and speed limits their firmware enforces (0x472 -> 0x473)."""
        with self._lock:
            self._motor_limits.clear()
        for motor in range(1, 7):
            self._send(codec.MOTOR_QUERY, codec.encode_motor_query(motor, codec.QUERY_ANGLE_SPEED_LIMITS))
        deadline = clock.monotonic() + timeout
        while clock.monotonic() < deadline:
            with self._lock:
                if len(self._motor_limits) == 6:
                    return [self._motor_limits[m] for m in range(1, 7)]
            clock.sleep(0.01)
        with self._lock:
            missing = sorted(set(range(1, 7)) - set(self._motor_limits))
        raise TimeoutError(f"no limit reply (0x473) from motors {missing} of the Piper on {self.interface}:{self.channel}")

    def _send(self, can_id: int, data: bytes) -> bool:
        bus = self._bus
        if bus is None:
            raise RuntimeError("PiperArm is not connected")
        if self._listen_only:
            raise RuntimeError(f"PiperArm on {self.interface}:{self.channel} is listening only; it never transmits")
        try:
            bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False), timeout=TX_TIMEOUT_S)
        except (can.CanError, OSError):
            self.tx_errors += 1
            self._tx_failed = True
            return False
        self._tx_failed = False
        if self.tap is not None:
            self._tap(CanFrame(clock.wall_ns(), can_id, bytes(data), "tx"))
        return True

    def _tap(self, frame: CanFrame) -> None:
        """Hand a frame to the tap; a failing consumer costs a count, never feedback or a command."""
        try:
            self.tap(frame)  # type: ignore[misc]
        except Exception:
            self.tap_errors += 1

    # ------------------------------------------------------------ feedback

    def _on_frame(self, msg: can.Message) -> None:
        """Notifier callback: never raises, whatever arrives."""
        stamp_ns = int(msg.timestamp * 1e9)
        data = bytes(msg.data)
        can_id = msg.arbitration_id
        self.rx_frames += 1
        if self.tap is not None:
            self._tap(CanFrame(stamp_ns, can_id, data, "rx"))
        if msg.is_error_frame:
            self.error_frames += 1
            with self._lock:
                self._error_class, self._error_ns = can_id, stamp_ns
            return
        if msg.is_remote_frame:
            return
        if can_id in codec.COMMAND_IDS:
            self.commands_heard += 1
            return
        try:
            value = codec.decode_frame(can_id, data)
        except codec.MalformedFrame:
            self.malformed_frames += 1
            return
        if value is None:
            self.unknown_frames += 1
            return
        with self._lock:
            previous = self._last_seen.get(can_id)
            self._last_seen[can_id] = stamp_ns
            if previous is not None and stamp_ns > previous:
                dt = (stamp_ns - previous) * 1e-9
                period = self._period_s.get(can_id)
                self._period_s[can_id] = dt if period is None else period + _RATE_ALPHA * (dt - period)
            match value:
                case codec.JointPair(pair=k):
                    reading = self._joint_cycles.add(k, stamp_ns, value.first_rad, value.second_rad)
                    if reading is not None:
                        self._q[:] = reading.values
                        self._q_stamp_ns = reading.stamp_ns
                case codec.MotorHighSpeed(joint=j):
                    self._qd[j - 1] = value.speed_rad_s
                case codec.MotorLowSpeed(joint=j):
                    self._motor_status[j - 1] = value.status
                case codec.ArmStatus():
                    self._status = value
                case codec.GripperFeedback():
                    self._gripper = value
                case codec.PosePair(part=k):
                    reading = self._pose_cycles.add(k, stamp_ns, value.first, value.second)
                    if reading is not None:
                        self._pose[:] = reading.values
                case codec.FirmwareChunk():
                    self._firmware += value.data
                case codec.MotorLimits(motor=motor):
                    self._motor_limits[motor] = value

    @property
    def incomplete_cycles(self) -> int:
        """Joint or pose readings discarded because a frame of their cycle was lost or late."""
        with self._lock:
            return self._joint_cycles.incomplete + self._pose_cycles.incomplete

    def state(self) -> ArmState | None:
        """The latest feedback with faults judged now; None before a whole joint reading arrived.
        `stamp_ns` is that reading's time."""
        now_ns = clock.wall_ns()
        with self._lock:
            if not self._q_stamp_ns:
                return None
            status = self._status
            faults = self._faults(now_ns, status)
            return ArmState(
                stamp_ns=self._q_stamp_ns,
                q=frozen_array(self._q),
                gripper_m=self._gripper.stroke_m,
                enabled=(*(bool(s & 0x40) for s in self._motor_status), self._gripper.enabled),
                ctrl_mode=status.ctrl_mode if status else -1,
                arm_status=status.arm_status if status else -1,
                motion_status=status.motion_status if status else 0,
                faults=faults,
                last_seen_ns=dict(self._last_seen),
                rates_hz={i: 1.0 / p for i, p in self._period_s.items() if p > 0},
                joint_velocity=frozen_array(self._qd),
                flange_pose=frozen_array(pose_from_xyz_rpy(self._pose[:3], self._pose[3:])),
            )

    def _faults(self, now_ns: int, status: codec.ArmStatus | None) -> tuple[str, ...]:
        faults: list[str] = []
        timeout_ns = int(self.feedback_timeout_s * 1e9)
        newest = max(self._last_seen.values())
        if now_ns - newest > timeout_ns:
            faults.append("bus_silent")
        else:
            low_timeout_ns = max(timeout_ns, int(LOW_RATE_MIN_TIMEOUT_S * 1e9))
            for ids, limit in ((HIGH_RATE_IDS, timeout_ns), (LOW_RATE_IDS, low_timeout_ns)):
                for can_id in ids:
                    if now_ns - self._last_seen.get(can_id, 0) > limit:
                        faults.append(f"feedback_stale:0x{can_id:03X}")
        if self._tx_failed:
            faults.append("tx_failed")
        if self._error_ns and now_ns - self._error_ns <= ERROR_FRAME_HOLD_S * 1e9:
            if self._error_class & CAN_ERR_BUSOFF:
                faults.append("bus_off")
            elif self._error_class & CAN_ERR_ACK:
                faults.append("no_ack")
            else:
                faults.append("bus_error")
        if status is not None:
            faults += [f"joint_comm_error:J{j + 1}" for j in range(6) if status.comm_error_flags >> j & 1]
            faults += [f"angle_limit:J{j + 1}" for j in range(6) if status.angle_limit_flags >> j & 1]
            if status.arm_status:
                faults.append(f"arm_status:{ARM_STATUS_NAMES.get(status.arm_status, status.arm_status)}")
        for j, motor_status in enumerate(self._motor_status):
            faults += [f"motor_{name}:J{j + 1}" for bit, name in MOTOR_STATUS_BITS.items() if motor_status >> bit & 1]
        if self._gripper.fault_bits:
            faults.append(f"gripper_fault:0x{self._gripper.fault_bits:02X}")
        return tuple(faults)


def state_on_status_frame(arm: Callable[[], Arm], sink: Callable[[Any], Any]) -> Callable[[CanFrame], None]:
    """A CAN tap passing the arm's state on once per feedback cycle, at each arm-status frame
    (0x2A1, 200 Hz) heard: driven by the frames themselves, so a busy machine loses none.
    Only a state newer than the last one passed goes on: after a cycle whose joint frames were
    lost the driver still holds the previous reading, which was already passed.
    `arm` is a callable because the tap is made before the driver that calls it."""
    last_ns = 0

    def tap(frame: CanFrame) -> None:
        nonlocal last_ns
        if frame.arbitration_id == codec.ARM_STATUS and frame.direction == "rx":
            state = arm().state()
            if state is not None and state.stamp_ns > last_ns:
                last_ns = state.stamp_ns
                sink(state)

    return tap
