"""Simulated Piper firmware, driven with raw frames on a virtual bus (no driver involved)."""

from __future__ import annotations

import sys
import time
import uuid
from collections import Counter
from collections.abc import Iterator

import can
import numpy as np
import pytest
from piper_sdk.piper_msgs.msg_v2 import PiperMessage
from piper_sdk.protocol.protocol_v2.piper_protocol_v2 import C_PiperParserV2

from drivers.piper import codec
from drivers.piper.kinematics import JOINT_LOWER_RAD, JOINT_UPPER_RAD, MAX_JOINT_SPEED_RAD_S, flange_pose
from drivers.piper.sim import SimPiper


class Host:
    """A raw bus on the sim's channel: send commands, collect what the firmware says."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)

    def send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def collect(self, seconds: float) -> list[can.Message]:
        """Frames stamped from now on for `seconds` (older ones queued meanwhile are skipped)."""
        frames, start, end = [], time.time(), time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=left)
            if msg is not None and msg.timestamp >= start:
                frames.append(msg)
        return frames

    def latest(self, can_id: int, seconds: float = 0.1) -> codec.Decoded:
        frames = [m for m in self.collect(seconds) if m.arbitration_id == can_id]
        assert frames, f"no 0x{can_id:03X} within {seconds} s"
        value = codec.decode_frame(can_id, frames[-1].data)
        assert value is not None
        return value

    def enable_and_target(self, q: np.ndarray, speed_percent: int = 100) -> None:
        self.send(codec.MOTOR_ENABLE, codec.encode_motor_enable(codec.ALL_MOTORS, True))
        self.target(q, speed_percent)

    def target(self, q: np.ndarray, speed_percent: int = 100) -> None:
        self.send(codec.MOTION_CTRL_2, codec.encode_motion_ctrl_2(speed_percent))
        for can_id, data in zip(codec.JOINT_TARGET_IDS, codec.encode_joints(q)):
            self.send(can_id, data)


@pytest.fixture()
def rig() -> Iterator[tuple[SimPiper, Host]]:
    channel = f"sim-{uuid.uuid4().hex}"
    sim = SimPiper(channel, q0=np.array([0.0, 0.5, -0.5, 0.0, 0.0, 0.0]))
    host = Host(channel)
    sim.start()
    yield sim, host
    sim.stop()
    host.bus.shutdown()


Q_GOAL = np.array([0.3, 0.9, -0.7, 0.2, -0.3, 0.4])


def settle(sim: SimPiper, q: np.ndarray, gripper_m: float | None = None, timeout: float = 3.0) -> bool:
    """Wait until the simulated arm rests at `q` (and the gripper at `gripper_m`).

    Polling instead of a fixed sleep: on a loaded machine the firmware thread runs late.
    """
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        q_true, gripper_true = sim.true_state()
        if np.max(np.abs(q_true - q)) < 1e-3 and (gripper_m is None or abs(gripper_true - gripper_m) < 1e-4):
            return True
        time.sleep(0.01)
    return False


def test_feedback_streams_at_the_real_rates(rig: tuple[SimPiper, Host]) -> None:
    """Every 5 ms tick sends each 200 Hz id once, every fifth tick adds the 40 Hz ids.

    The schedule is checked exactly (counts relative to 0x2A1); the wall-clock rate only
    loosely, since a loaded 2-core machine can starve the firmware thread.
    """
    _, host = rig
    frames = host.collect(1.0)
    counts = Counter(m.arbitration_id for m in frames)
    ticks = counts[codec.ARM_STATUS]
    span_s = frames[-1].timestamp - frames[0].timestamp
    assert ticks / span_s >= 100.0, (ticks, span_s)
    for can_id in (*codec.END_POSE_IDS, *codec.JOINT_FEEDBACK_IDS, 0x2A8, *codec.MOTOR_HIGH_SPEED_IDS):
        assert abs(counts[can_id] - ticks) <= 1, (hex(can_id), counts[can_id], ticks)
    for can_id in codec.MOTOR_LOW_SPEED_IDS:
        assert abs(counts[can_id] - ticks / 5) <= 1, (hex(can_id), counts[can_id], ticks)


def test_disabled_arm_ignores_targets_and_sags(rig: tuple[SimPiper, Host]) -> None:
    sim, host = rig
    host.target(Q_GOAL)
    time.sleep(0.2)
    q, _ = sim.true_state()
    assert q[0] == 0.0 and q[3] == 0.0  # untouched
    assert q[1] < 0.5  # unpowered joint 2 falls toward rest
    status = host.latest(0x261)
    assert isinstance(status, codec.MotorLowSpeed) and not status.enabled


def test_enabled_arm_follows_targets_at_the_speed_limit(rig: tuple[SimPiper, Host]) -> None:
    sim, host = rig
    host.enable_and_target(np.array([0.0, 0.5, -0.5, 0.0, 0.0, 0.0]))
    time.sleep(0.05)
    start, _ = sim.true_state()
    host.target(np.array([1.0, 0.5, -0.5, 0.0, 0.0, 0.0]), speed_percent=10)
    speeds = [codec.decode_frame(0x251, m.data).speed_rad_s  # type: ignore[union-attr]
              for m in host.collect(0.3) if m.arbitration_id == 0x251]
    q, _ = sim.true_state()
    limit = 0.1 * MAX_JOINT_SPEED_RAD_S
    assert max(speeds) == pytest.approx(limit, abs=1e-3)  # saturated at 10 % of 3 rad/s, never above
    assert 0.0 < q[0] - start[0] < 1.0
    host.target(Q_GOAL)
    assert settle(sim, Q_GOAL), sim.true_state()
    status = host.latest(codec.ARM_STATUS)
    assert isinstance(status, codec.ArmStatus)
    assert (status.ctrl_mode, status.mode_feed, status.motion_status, status.arm_status) == (1, 1, 0, 0)


def test_feedback_reports_true_joints_gripper_and_fk_pose(rig: tuple[SimPiper, Host]) -> None:
    sim, host = rig
    host.enable_and_target(Q_GOAL)
    host.send(codec.GRIPPER_COMMAND, codec.encode_gripper_command(0.04, 1.0, codec.GRIPPER_ENABLE))
    assert settle(sim, Q_GOAL, gripper_m=0.04), sim.true_state()
    frames = host.collect(0.05)
    q_true, gripper_true = sim.true_state()
    values = {m.arbitration_id: codec.decode_frame(m.arbitration_id, m.data) for m in frames}
    q = [values[i].first_rad for i in codec.JOINT_FEEDBACK_IDS]  # type: ignore[union-attr]
    q2 = [values[i].second_rad for i in codec.JOINT_FEEDBACK_IDS]  # type: ignore[union-attr]
    np.testing.assert_allclose([q[0], q2[0], q[1], q2[1], q[2], q2[2]], q_true, atol=1e-4)
    gripper = values[codec.GRIPPER_FEEDBACK]
    assert isinstance(gripper, codec.GripperFeedback) and gripper.enabled
    assert gripper.stroke_m == pytest.approx(gripper_true, abs=1e-5) and gripper_true == pytest.approx(0.04, abs=1e-4)
    xy = values[codec.END_POSE_IDS[0]]
    z = values[codec.END_POSE_IDS[1]]
    np.testing.assert_allclose([xy.first, xy.second, z.first], flange_pose(q_true)[:3, 3], atol=1e-5)  # type: ignore[union-attr]


def test_target_beyond_a_limit_is_clamped_and_flagged(rig: tuple[SimPiper, Host]) -> None:
    sim, host = rig
    goal = Q_GOAL.copy()
    goal[1] = JOINT_UPPER_RAD[1] + 0.5
    host.enable_and_target(goal)
    assert settle(sim, np.clip(goal, JOINT_LOWER_RAD, JOINT_UPPER_RAD)), sim.true_state()
    status = host.latest(codec.ARM_STATUS)
    assert isinstance(status, codec.ArmStatus)
    assert status.angle_limit_flags == 0b10 and status.arm_status == 4


def test_quick_stop_damps_then_resume_drops(rig: tuple[SimPiper, Host]) -> None:
    sim, host = rig
    host.enable_and_target(Q_GOAL)
    assert settle(sim, Q_GOAL), sim.true_state()
    host.send(codec.MOTION_CTRL_1, codec.encode_motion_ctrl_1(codec.STOP_QUICK))
    time.sleep(0.05)
    before, _ = sim.true_state()
    host.target(np.zeros(6))
    time.sleep(0.4)
    after, _ = sim.true_state()
    assert after[0] == before[0]  # targets ignored
    assert 0.0 < before[1] - after[1] < 0.05  # sinks slowly
    assert host.latest(codec.ARM_STATUS).arm_status == 1  # type: ignore[union-attr]
    host.send(codec.MOTION_CTRL_1, codec.encode_motion_ctrl_1(codec.STOP_RESUME))
    end = time.monotonic() + 2.0
    while before[1] - sim.true_state()[0][1] <= 0.2 and time.monotonic() < end:
        time.sleep(0.01)
    assert not any(sim.enabled())
    assert before[1] - sim.true_state()[0][1] > 0.2  # unpowered: drops


def test_limit_and_firmware_queries_are_answered(rig: tuple[SimPiper, Host]) -> None:
    _, host = rig
    host.send(codec.MOTOR_QUERY, codec.encode_motor_query(2, codec.QUERY_ANGLE_SPEED_LIMITS))
    limits = host.latest(codec.MOTOR_LIMITS_REPLY, 0.05)
    assert isinstance(limits, codec.MotorLimits) and limits.motor == 2
    assert limits.max_angle_rad == pytest.approx(JOINT_UPPER_RAD[1], abs=1e-3)
    assert limits.max_speed_rad_s == pytest.approx(3.0)
    host.send(codec.FIRMWARE, codec.FIRMWARE_QUERY)
    text = b"".join(bytes(m.data) for m in host.collect(0.05) if m.arbitration_id == codec.FIRMWARE)
    assert text.startswith(b"S-V1.")


def test_vendor_parser_reads_the_simulated_feedback_like_ours(rig: tuple[SimPiper, Host]) -> None:
    _, host = rig
    host.enable_and_target(Q_GOAL)
    time.sleep(0.3)
    sdk, msg = C_PiperParserV2(), PiperMessage()
    checked = 0
    for frame in host.collect(0.1):
        ours = codec.decode_frame(frame.arbitration_id, frame.data)
        assert sdk.DecodeMessage(frame, msg)
        match ours:
            case codec.JointPair(pair=k):
                fb = msg.arm_joint_feedback
                assert getattr(fb, f"joint_{2 * k + 1}") == round(ours.first_rad * codec.MDEG_PER_RAD)
                assert getattr(fb, f"joint_{2 * k + 2}") == round(ours.second_rad * codec.MDEG_PER_RAD)
            case codec.MotorHighSpeed(joint=j):
                fb = getattr(msg, f"arm_high_spd_feedback_{j}")
                assert (fb.motor_speed, fb.current) == (round(ours.speed_rad_s * 1000), round(ours.current_a * 1000))
            case codec.MotorLowSpeed(joint=j):
                fb = getattr(msg, f"arm_low_spd_feedback_{j}")
                assert (fb.vol, fb.foc_status_code) == (round(ours.voltage_v * 10), ours.status)
            case codec.PosePair(part=0):
                assert msg.arm_end_pose.X_axis == round(ours.first * codec.UM_PER_M)
            case codec.GripperFeedback():
                assert msg.gripper_feedback.grippers_angle == round(ours.stroke_m * codec.UM_PER_M)
        checked += 1
    assert checked > 100


def test_comm_error_silences_one_joint_and_raises_its_flag(rig: tuple[SimPiper, Host]) -> None:
    sim, host = rig
    sim.inject("comm_error", joint=3)
    first = host.latest(codec.ARM_STATUS)
    while first.comm_error_flags == 0:  # type: ignore[union-attr]  # applied on the next tick
        first = host.latest(codec.ARM_STATUS, 0.02)
    counts = Counter(m.arbitration_id for m in host.collect(0.3))
    assert counts[0x253] == 0 and counts[0x263] == 0 and counts[0x252] > 30
    status = host.latest(codec.ARM_STATUS)
    assert status.comm_error_flags == 0b100 and status.arm_status == 5  # type: ignore[union-attr]
    sim.clear_faults()
    assert host.latest(codec.ARM_STATUS).comm_error_flags == 0  # type: ignore[union-attr]


def test_scheduled_silence_and_frame_drops(rig: tuple[SimPiper, Host]) -> None:
    sim, host = rig
    full = len(host.collect(0.5))
    sim.inject("drop", fraction=0.5)
    dropped = len(host.collect(0.5))
    assert 0.35 <= dropped / full <= 0.65, (dropped, full)
    sim.clear_faults()
    injected_at = time.time()
    sim.inject("silence", at_s=sim.clock_s() + 0.2)
    stamps = [m.timestamp for m in host.collect(0.5)]
    assert stamps and injected_at + 0.1 <= max(stamps) <= injected_at + 0.2 + 0.01
    host.enable_and_target(Q_GOAL)  # not heard on a silent bus
    time.sleep(0.1)
    assert not any(sim.enabled()[:6])


def test_inject_rejects_bad_requests(rig: tuple[SimPiper, Host]) -> None:
    sim, _ = rig
    with pytest.raises(ValueError, match="unknown fault kind"):
        sim.inject("meteor")
    with pytest.raises(ValueError, match="joint=1..6"):
        sim.inject("comm_error", joint=9)
    with pytest.raises(ValueError, match="fraction"):
        sim.inject("drop", fraction=1.5)


def test_a_delayed_firmware_thread_keeps_the_bus_rhythm_in_its_stamps() -> None:
    """Held off the interpreter for ~40 ms, the firmware sends the cycles it owes at once; their
    stamps still say when a real arm would have put them on the wire: 5 ms apart, each
    cycle's frames one frame time apart."""
    channel = f"sim-{uuid.uuid4().hex}"
    heard: list[tuple[float, can.Message]] = []
    bus = can.Bus(interface="virtual", channel=channel)
    notifier = can.Notifier(bus, [lambda m: heard.append((time.time(), m))], timeout=0.01)
    interval = sys.getswitchinterval()
    with SimPiper(channel):
        time.sleep(0.1)
        sys.setswitchinterval(0.05)  # this thread keeps the interpreter while it spins
        try:
            spin_until = time.perf_counter() + 0.04
            while time.perf_counter() < spin_until:
                pass
        finally:
            sys.setswitchinterval(interval)
        time.sleep(0.1)
    notifier.stop()
    bus.shutdown()
    status = [(arrived, m.timestamp) for arrived, m in heard if m.arbitration_id == codec.ARM_STATUS]
    assert np.diff([arrived for arrived, _ in status]).max() > 0.02  # the firmware really was held off
    periods = np.diff([stamp for _, stamp in status])
    np.testing.assert_allclose(periods, 0.005, atol=2e-5)
    joints = [m.timestamp for _, m in heard if m.arbitration_id in codec.JOINT_FEEDBACK_IDS]
    spans = np.array(joints[2::3]) - np.array(joints[0::3][:len(joints[2::3])])
    assert spans.max() < 0.001
