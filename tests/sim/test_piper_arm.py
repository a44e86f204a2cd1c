"""PiperArm against the simulated firmware on a virtual bus, with a raw listener as witness."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

import can
import numpy as np
import pytest
from can_witness import Witness
from polling import wait_until

from drivers.base import Arm
from drivers.piper import codec
from drivers.piper.arm import PiperArm, PiperConnectionError
from drivers.piper.kinematics import JOINT_LOWER_RAD, JOINT_UPPER_RAD
from drivers.piper.sim import SimPiper
from gta_core.messages import ArmState, CanFrame

Q_START = np.array([0.0, 0.6, -0.6, 0.0, 0.2, 0.0])


@dataclass
class Rig:
    sim: SimPiper
    arm: PiperArm
    witness: Witness
    tapped: list[CanFrame]


@pytest.fixture()
def rig() -> Iterator[Rig]:
    channel = f"arm-{uuid.uuid4().hex}"
    sim = SimPiper(channel, q0=Q_START)
    witness = Witness(channel)
    tapped: list[CanFrame] = []
    arm = PiperArm("virtual", channel, speed_percent=100, tap=tapped.append)
    sim.start()
    arm.connect(timeout=2.0)
    yield Rig(sim, arm, witness, tapped)
    arm.close()
    sim.stop()
    witness.close()


def faults(arm: PiperArm) -> tuple[str, ...]:
    state = arm.state()
    assert state is not None
    return state.faults


def test_connect_enables_everything_and_holds_where_it_is(rig: Rig) -> None:
    assert isinstance(rig.arm, Arm)
    state = wait_until(lambda: (s := rig.arm.state()) is not None and s.all_enabled and s.ctrl_mode == 1
                     and not s.faults and s)
    assert isinstance(state, ArmState), rig.arm.state()
    np.testing.assert_allclose(state.q, Q_START, atol=0.02)
    np.testing.assert_allclose(rig.sim.true_state()[0], Q_START, atol=0.02)
    assert set(state.last_seen_ns) >= {0x2A1, 0x2A5, 0x2A8, 0x251, 0x261}
    assert state.flange_pose is not None and state.joint_velocity is not None
    # Bring-up order on the wire: enable all, gripper clear-error, gripper enable, then a hold cycle.
    assert wait_until(lambda: sum(m.arbitration_id == codec.GRIPPER_COMMAND for m in rig.witness.sent_by_host()) >= 3)
    sent = [(m.arbitration_id, bytes(m.data)) for m in rig.witness.sent_by_host()]
    assert sent[0] == (codec.MOTOR_ENABLE, codec.encode_motor_enable(7, True))
    codes = [data[6] for can_id, data in sent if can_id == codec.GRIPPER_COMMAND]
    assert codes[:3] == [codec.GRIPPER_DISABLE_CLEAR, codec.GRIPPER_ENABLE, codec.GRIPPER_ENABLE]


def test_follows_a_trajectory_within_limits(rig: Rig) -> None:
    period = 0.005
    states: list[ArmState] = []
    start = time.monotonic()
    tick = 0
    while (t := time.monotonic() - start) < 1.2:
        q = Q_START + np.array([0.4, 0.3, -0.3, 0.5, 0.3, 0.6]) * np.sin(2 * np.pi * 0.5 * t)
        q[2] = 0.2  # beyond joint 3's upper limit (0): the driver clips it
        rig.arm.command(q, 0.05)
        state = rig.arm.state()
        assert state is not None
        states.append(state)
        tick += 1
        time.sleep(max(0.0, start + tick * period - time.monotonic()))
    goal = Q_START + np.array([0.2, 0.1, 0.0, -0.2, 0.1, 0.3])

    def converged() -> ArmState | None:
        rig.arm.command(goal, 0.03)
        state = rig.arm.state()
        done = state is not None and np.max(np.abs(state.q - goal)) < 2e-3 and abs(state.gripper_m - 0.03) < 1e-3
        return state if done else None

    assert wait_until(converged, timeout=3.0, poll=period), rig.arm.state()
    for state in states:
        assert np.all(state.q >= JOINT_LOWER_RAD - 1e-6) and np.all(state.q <= JOINT_UPPER_RAD + 1e-6)
        assert not any(f.startswith("angle_limit") for f in state.faults)
    sent_j3 = [codec.decode_frame(0x156, m.data).first_rad for m in rig.witness.sent_by_host()  # type: ignore[union-attr]
               if m.arbitration_id == 0x156]
    assert max(sent_j3) <= JOINT_UPPER_RAD[2]


def test_bus_silence_is_reported_once_feedback_is_50_ms_old(rig: Rig) -> None:
    """Every state() taken more than 50 ms after the last frame says "bus_silent", none before.

    Judged per call against the clock around it, so a consumer polling at 200 Hz learns of
    silence within ~55 ms however loaded the machine is.
    """
    rig.sim.inject("silence")
    seen_silent = 0
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        before = time.time_ns()
        state = rig.arm.state()
        after = time.time_ns()
        assert state is not None
        age_ms_low = (before - max(state.last_seen_ns.values())) / 1e6
        age_ms_high = (after - max(state.last_seen_ns.values())) / 1e6
        if "bus_silent" in state.faults:
            seen_silent += 1
            assert age_ms_high > 50.0
        else:
            assert age_ms_low <= 50.0
        time.sleep(0.001)
    assert seen_silent > 0


def test_joint_comm_error_is_reported(rig: Rig) -> None:
    rig.sim.inject("comm_error", joint=3)
    reported = wait_until(lambda: {"joint_comm_error:J3", "arm_status:joint_comm_error", "feedback_stale:0x253"}
                        <= set(faults(rig.arm)))
    assert reported, faults(rig.arm)


def test_quick_stop_and_collision_are_reported(rig: Rig) -> None:
    rig.sim.inject("collision", joint=2)
    assert wait_until(lambda: {"arm_status:collision", "motor_collision:J2"} <= set(faults(rig.arm)))
    rig.sim.clear_faults()
    rig.sim.inject("quick_stop")
    assert wait_until(lambda: "arm_status:emergency_stop" in faults(rig.arm))


def test_tap_sees_tx_and_rx_frames_as_on_the_wire(rig: Rig) -> None:
    rig.tapped.clear()
    t0 = time.time()
    rig.arm.command(Q_START, 0.01)
    time.sleep(0.05)
    tapped = list(rig.tapped)
    tx = [(f.arbitration_id, f.data) for f in tapped if f.direction == "tx"]
    assert [i for i, _ in tx] == [0x151, 0x155, 0x156, 0x157, 0x159]
    assert wait_until(lambda: [(m.arbitration_id, bytes(m.data)) for m in rig.witness.sent_by_host(since=t0)] == tx)
    rx = [f for f in tapped if f.direction == "rx"]
    assert {0x2A1, 0x2A5, 0x2A6, 0x2A7, 0x2A8, 0x251} <= {f.arbitration_id for f in rx}

    def unmatched() -> list[CanFrame]:
        on_wire = {(m.arbitration_id, int(m.timestamp * 1e9)): bytes(m.data) for m in list(rig.witness.frames)}
        return [f for f in rx if on_wire.get((f.arbitration_id, f.stamp_ns)) != f.data]

    assert wait_until(lambda: not unmatched(), timeout=2.0, poll=0.02), unmatched()[:3]


def test_a_failing_tap_costs_a_count_not_feedback_or_commands(rig: Rig) -> None:
    def broken(frame: CanFrame) -> None:
        raise OSError("recorder disk full")

    rig.arm.tap = broken
    t0 = time.time()
    rig.arm.command(Q_START, 0.01)
    assert wait_until(lambda: [m.arbitration_id for m in rig.witness.sent_by_host(since=t0)]
                    == [0x151, 0x155, 0x156, 0x157, 0x159])
    before = rig.arm.state()
    time.sleep(0.05)
    after = rig.arm.state()
    assert before is not None and after is not None and after.stamp_ns > before.stamp_ns
    assert rig.arm.tap_errors > 5


def test_close_sends_no_disable_reset_or_zeroing(rig: Rig) -> None:
    for _ in range(20):
        rig.arm.command(Q_START, 0.02)
        time.sleep(0.005)
    rig.arm.close()
    count = len(rig.witness.sent_by_host())
    time.sleep(0.1)
    host = rig.witness.sent_by_host()
    assert len(host) == count  # nothing after close
    for m in host:
        data = bytes(m.data)
        assert not (m.arbitration_id == codec.MOTOR_ENABLE and data[1] == 1), "disable sent"
        assert not (m.arbitration_id == codec.MOTION_CTRL_1 and data[0] == codec.STOP_RESUME), "reset sent"
        assert not (m.arbitration_id == codec.GRIPPER_COMMAND and data[7] == codec.GRIPPER_SET_ZERO), "set-zero sent"
        assert m.arbitration_id not in (0x474, 0x475, 0x470)
    assert all(rig.sim.enabled())
    rig.arm.close()  # twice is fine


def test_hold_commands_the_measured_position(rig: Rig) -> None:
    t0 = time.time()
    rig.arm.hold()
    time.sleep(0.02)
    state = rig.arm.state()
    assert state is not None
    sent = {m.arbitration_id: bytes(m.data) for m in rig.witness.sent_by_host(since=t0)}
    for can_id, data in zip(codec.JOINT_TARGET_IDS, codec.encode_joints(state.q)):
        got = codec.decode_frame(can_id, sent[can_id])
        want = codec.decode_frame(can_id, data)
        assert got.first_rad == pytest.approx(want.first_rad, abs=1e-3)  # type: ignore[union-attr]


def test_bad_and_unknown_frames_never_stop_feedback(rig: Rig) -> None:
    intruder = can.Bus(interface="virtual", channel=rig.sim.channel)
    try:
        for data, can_id in ((b"\x01\x02", 0x2A5), (bytes(8), 0x123), (b"", 0x261)):
            intruder.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        assert wait_until(lambda: rig.arm.malformed_frames >= 2 and rig.arm.unknown_frames >= 1)
        before = rig.arm.state()
        time.sleep(0.05)
        after = rig.arm.state()
        assert before is not None and after is not None and after.stamp_ns > before.stamp_ns
    finally:
        intruder.shutdown()


@pytest.mark.parametrize(("error_class", "fault"), [(0x40, "bus_off"), (0x20, "no_ack"), (0x08, "bus_error")])
def test_socketcan_error_frames_are_reported(rig: Rig, error_class: int, fault: str) -> None:
    controller = can.Bus(interface="virtual", channel=rig.sim.channel)
    try:
        controller.send(can.Message(arbitration_id=error_class, is_error_frame=True, is_extended_id=False,
                                    data=bytes(8)))
        assert wait_until(lambda: fault in faults(rig.arm))
        assert rig.arm.error_frames == 1
        state = rig.arm.state()
        assert state is not None and error_class not in state.last_seen_ns
    finally:
        controller.shutdown()


def test_tx_failure_is_counted_and_reported(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    bus = rig.arm._bus
    assert bus is not None

    def refuse(msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Transmit buffer full")

    monkeypatch.setattr(bus, "send", refuse)
    rig.arm.command(Q_START, 0.0)
    assert rig.arm.tx_errors == 1 and "tx_failed" in faults(rig.arm)
    monkeypatch.undo()
    rig.arm.command(Q_START, 0.0)
    assert "tx_failed" not in faults(rig.arm)


def test_bad_commands_are_rejected_and_send_nothing(rig: Rig) -> None:
    t0 = time.time()
    with pytest.raises(ValueError, match="6 finite"):
        rig.arm.command(np.array([0.0, np.nan, 0, 0, 0, 0]), 0.0)
    with pytest.raises(ValueError, match="6 finite"):
        rig.arm.command(np.zeros(5), 0.0)
    with pytest.raises(ValueError, match="gripper"):
        rig.arm.command(np.zeros(6), float("inf"))
    time.sleep(0.02)
    assert rig.witness.sent_by_host(since=t0) == []


def test_firmware_and_limit_queries(rig: Rig) -> None:
    assert rig.arm.query_firmware().startswith("S-V1.")
    limits = rig.arm.query_joint_limits()
    assert [m.motor for m in limits] == [1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose([m.max_angle_rad for m in limits], JOINT_UPPER_RAD, atol=1e-3)
    np.testing.assert_allclose([m.min_angle_rad for m in limits], JOINT_LOWER_RAD, atol=1e-3)
    rig.sim.inject("silence")
    time.sleep(0.02)  # the firmware applies faults on its next 5 ms tick
    with pytest.raises(TimeoutError, match=r"motors \[1, 2, 3, 4, 5, 6\]"):
        rig.arm.query_joint_limits(timeout=0.1)


def test_connect_without_firmware_times_out_with_what_to_check() -> None:
    channel = f"empty-{uuid.uuid4().hex}"
    arm = PiperArm("virtual", channel)
    t0 = time.monotonic()
    with pytest.raises(PiperConnectionError) as info:
        arm.connect(timeout=0.3)
    assert time.monotonic() - t0 < 1.0
    text = str(info.value)
    for hint in ("no feedback", "interface up", "1 Mbit/s", "powered", "leader"):
        assert hint in text
    assert arm._bus is None  # released, so a retry can open it again


def test_connect_reports_joints_that_do_not_enable() -> None:
    channel = f"stuck-{uuid.uuid4().hex}"
    with SimPiper(channel) as sim:
        sim.inject("comm_error", joint=5)
        with pytest.raises(PiperConnectionError, match=r"joints \[5\] did not report enabled"):
            PiperArm("virtual", channel).connect(timeout=0.3)


def test_unopenable_interface_says_so() -> None:
    with pytest.raises(PiperConnectionError, match="cannot open CAN bus"):
        PiperArm("no_such_interface", "can9").connect(timeout=0.1)


def test_constructor_validates_settings() -> None:
    with pytest.raises(ValueError, match="speed percent"):
        PiperArm("virtual", "x", speed_percent=150)
    with pytest.raises(ValueError, match="gripper effort"):
        PiperArm("virtual", "x", gripper_effort_nm=7.0)


def test_state_is_none_before_any_feedback() -> None:
    assert PiperArm("virtual", "unused").state() is None
